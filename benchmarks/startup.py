"""Start-up times of the command line (issue 24): ``visform --help``, ``visform run --help``, ``visform check``
and a short ``visform run``, each the median of several fresh processes, against the interpreter's own start
and the import of the CLI's libraries (Typer and Rich) measured in the same run.

``bench_startup()`` prints the numbers and returns them; ``make bench`` calls it (from benchmarks/run.py).
Alone: ``.venv/bin/python benchmarks/startup.py``. Where the time goes: ``python -X importtime -c
"from visform.cli import app; app()" --help``.
"""

from __future__ import annotations

import resource
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
CLI = "from visform.cli import app; app()"  # what the console script `visform` runs


def _cpu() -> float:
    r = resource.getrusage(resource.RUSAGE_CHILDREN)
    return r.ru_utime + r.ru_stime


def _median_wall(argv: list[str], repeat: int) -> tuple[float, float]:
    """Medians of wall and CPU seconds of ``repeat`` fresh processes (CPU: what a loaded machine disturbs less)."""
    wall, cpu = [], []
    for _ in range(repeat):
        c0, t0 = _cpu(), time.perf_counter()
        subprocess.run(argv, check=True, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
        wall.append(time.perf_counter() - t0)
        cpu.append(_cpu() - c0)
    return statistics.median(wall), statistics.median(cpu)


def bench_startup(repeat: int = 7, report=print) -> dict:
    """Medians of ``repeat`` fresh processes (wall and CPU s): the floor (Python, and Python importing Typer and Rich), the
    help pages, ``check`` of the paper's Fig. 5 and ``run`` of 1 s of it at 50 Hz (no figures)."""
    py = sys.executable
    fig5 = str(ROOT / "scenarios" / "paper_fig5.toml")
    _median_wall([py, "-c", CLI, "check", fig5], 1)  # the kernels' cache warm (a first process may compile)
    with tempfile.TemporaryDirectory() as d:
        cases = {
            "python -c pass": [py, "-c", "pass"],
            "import typer, rich": [py, "-c", "import typer, rich.console, rich.progress"],
            "visform --help": [py, "-c", CLI, "--help"],
            "visform run --help": [py, "-c", CLI, "run", "--help"],
            "visform check paper_fig5": [py, "-c", CLI, "check", fig5],
            "visform run paper_fig5_50hz (1 s, --no-figures)": [
                py, "-c", CLI, "run", str(ROOT / "scenarios" / "paper_fig5_50hz.toml"), "--set", "duration=1.0",
                "--no-figures", "--out", str(Path(d) / "run")],
        }
        got = {name: _median_wall(argv, repeat) for name, argv in cases.items()}
    report(f"start-up, median of {repeat} fresh processes (goal: help and check under 0.3 s):")
    for name, (t, c) in got.items():
        report(f"  {name:48s} {t:6.3f} s wall, {c:6.3f} s CPU  ({t / got['python -c pass'][0]:5.1f}x python's own start)")
    return got


if __name__ == "__main__":
    bench_startup()
