"""A fast start (issue 24): the help of every command loads none of the heavy libraries (numpy included).

Structural, not timed: each case runs in a fresh interpreter and reads ``sys.modules`` after it. The times
themselves are in ``make bench`` (benchmarks/startup.py).
"""

from __future__ import annotations

import json
import subprocess
import sys

import pytest

HEAVY = ("numpy", "numba", "llvmlite", "matplotlib", "pyarrow", "scipy", "cv2", "mujoco", "ray", "visform.sim",
         "visform.scenario", "visform.camera", "visform.jit")

PROBE = """
import json, sys
argv = json.loads(sys.argv[1])
if argv is None:
    import visform.cli
else:
    sys.argv = ["visform", *argv]
    from visform.cli import app
    try:
        app()
    except SystemExit as exc:
        assert exc.code in (0, None), exc.code
print(json.dumps(sorted(m for m in sys.modules)))
"""


def loaded(argv: list[str] | None) -> set[str]:
    """The modules a fresh interpreter holds after importing visform.cli (``argv`` None) or running ``visform ARGV``."""
    r = subprocess.run([sys.executable, "-c", PROBE, json.dumps(argv)], capture_output=True, text=True, timeout=120)
    assert r.returncode == 0, r.stderr
    return set(json.loads(r.stdout.strip().splitlines()[-1]))


@pytest.mark.parametrize("argv", [None, ["--help"], ["run", "--help"], ["check", "--help"], ["sweep", "--help"],
                                  ["compare", "--help"], ["ros2", "--help"], ["ros2", "sim", "--help"]])
def test_the_help_imports_no_heavy_library(argv):
    mods = loaded(argv)
    heavy = sorted(m for m in mods if m.split(".")[0] in HEAVY or any(m == h or m.startswith(h + ".") for h in HEAVY))
    assert heavy == [], f"visform {' '.join(argv or ['(import visform.cli)'])} loaded {heavy}"


def test_the_probe_sees_a_heavy_import():
    """The probe can fail: ``visform check`` of a scenario loads the kernels (numba)."""
    r = subprocess.run([sys.executable, "-c", PROBE, json.dumps(["check", "paper_fig5"])], capture_output=True,
                       text=True, timeout=300)
    assert "numba" in set(json.loads(r.stdout.strip().splitlines()[-1]))


def test_the_package_names_still_resolve():
    """``visform.Camera``, ``visform.Follower`` and ``visform.control``'s names, imported on first use."""
    import visform
    import visform.control as control
    from visform.camera import Camera
    from visform.control.follower import Follower
    from visform.control.records import OnLost

    assert visform.Camera is Camera and visform.Follower is Follower
    assert control.Follower is Follower and control.OnLost is OnLost
    with pytest.raises(AttributeError):
        _ = visform.NoSuchName  # pyright: ignore[reportAttributeAccessIssue]
