import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(Path(__file__).parent))


@pytest.fixture
def scenarios_dir() -> Path:
    return ROOT / "scenarios"


PAPER_CAMERA = dict(fx=616.0, fy=616.0, cx=320.0, cy=240.0, width=640, height=480)

# CI runs the property tests derandomized (the same examples every run); locally they explore.
import os  # noqa: E402

from hypothesis import settings  # noqa: E402

settings.register_profile("ci", derandomize=True, print_blob=True)
if os.environ.get("CI"):
    settings.load_profile("ci")
