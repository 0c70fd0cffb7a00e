"""Where the repository's files are, for the tests (``pythonpath = ["tests"]`` puts this folder on the path)."""

from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
SCENARIOS = ROOT / "scenarios"
SWEEPS = ROOT / "sweeps"
DOCS = ROOT / "docs"
SRC = ROOT / "src" / "visform"
