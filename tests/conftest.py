from pathlib import Path

import pytest

from paths import SCENARIOS


@pytest.fixture
def scenarios_dir() -> Path:
    return SCENARIOS


PAPER_CAMERA = dict(fx=616.0, fy=616.0, cx=320.0, cy=240.0, width=640, height=480)

# The property tests draw fresh examples on every run, in CI as locally (no derandomize: a fixed set of examples
# hides what fresh ones find, docs/sampled.md S7). CI keeps no example database (a clean clone has none to replay,
# and a failure must not depend on one); a failure prints its falsifying example and the @reproduce_failure blob.
import os  # noqa: E402

from hypothesis import settings  # noqa: E402

settings.register_profile("ci", database=None, print_blob=True)
if os.environ.get("CI"):
    settings.load_profile("ci")
