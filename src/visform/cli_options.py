"""The options that several ``visform`` commands share (Typer), in one place: ``visform.cli`` and
``visform.ros.cli`` both take them from here."""

from __future__ import annotations

from pathlib import Path
from typing import Annotated, Optional

import typer

SetOption = Annotated[
    Optional[list[str]],
    typer.Option("--set", help="Override a scenario key, KEY=VALUE (TOML value), e.g. sim.frame_rate_hz=30. "
                 "Repeatable."),
]
ScenarioArg = Annotated[Path, typer.Argument(help="Scenario file (TOML), or the name of a shipped one (visform list).")]
