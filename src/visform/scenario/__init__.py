"""Scenario files (TOML): schema, validation and the objects they describe.

Pydantic checks the structure (unknown keys, strict types, signs, finite numbers) where the file enters
(:mod:`.schema`); :func:`check` then checks what needs the whole scenario (:mod:`.checks`): the tree, the
geometry, Assumptions 2 and 3, and names the field of every problem. ``--set`` keys: :mod:`.overrides`.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import tomli_w

from visform._compat import tomllib
from visform.scenario.checks import MAX_SAMPLES, check, start_problems, start_visible, warnings
from visform.scenario.model import Scenario
from visform.scenario.overrides import apply_overrides, get_key, key_path, parse_value, set_key, toml_value
from visform.scenario.schema import (
    CameraConfig,
    ControllerConfig,
    ControllerOverride,
    LimitsConfig,
    MeasurementConfig,
    OverrideError,
    RobotConfig,
    ScenarioError,
    ScenarioFile,
    SimConfig,
    did_you_mean,
    plain_name,
    validate,
    validate_model,
)

__all__ = [
    "MAX_SAMPLES", "CameraConfig", "ControllerConfig", "ControllerOverride", "LimitsConfig", "MeasurementConfig",
    "OverrideError", "RobotConfig", "Scenario", "ScenarioError", "ScenarioFile", "SimConfig", "apply_overrides",
    "check", "did_you_mean", "from_dict", "get_key", "inline_calibration", "key_path", "load", "loads", "parse_value",
    "plain_name", "read_text", "resolve_paths", "set_key", "start_problems", "start_visible", "toml_value", "validate",
    "warnings", "with_overrides",
]


def read_text(path: str | Path, what: str = "scenario") -> str:
    """The text of a file, as UTF-8; raises :class:`ScenarioError` saying why it cannot be read."""
    path = Path(path)
    try:
        return path.read_bytes().decode("utf-8")
    except IsADirectoryError:
        raise ScenarioError([("", f"cannot read {what} {path}: it is a folder")]) from None
    except OSError as exc:
        raise ScenarioError([("", f"cannot read {what} {path}: {exc.strerror}")]) from None
    except UnicodeDecodeError as exc:
        raise ScenarioError([("", f"{what} {path} is not UTF-8 text (byte {exc.start})")]) from None


def load(path: str | Path, overrides: list[str] | None = None) -> Scenario:
    """Read and validate a scenario file; raises :class:`ScenarioError` naming the field.

    ``overrides`` are ``KEY=VALUE`` strings applied first (see :func:`apply_overrides`).
    """
    return loads(read_text(path), overrides, base_dir=Path(path).parent)


def loads(text: str, overrides: list[str] | None = None, base_dir: str | Path | None = None) -> Scenario:
    """A scenario from its TOML text; ``base_dir``: the folder relative file names in it are relative to
    (``[camera] calibration``; None: the working directory)."""
    try:
        data = tomllib.loads(text)
    except tomllib.TOMLDecodeError as exc:
        raise ScenarioError([("", f"not valid TOML: {exc}")]) from None
    return from_dict(resolve_paths(apply_overrides(data, overrides or []), base_dir))


def inline_calibration(text: str, base_dir: str | Path) -> str:
    """A scenario's text with ``[camera] calibration`` replaced by the file's values (a sweep keeps its base's text,
    which runs elsewhere); the text itself when it names no file or is not TOML (its parse reports that)."""
    try:
        data = tomllib.loads(text)
    except tomllib.TOMLDecodeError:
        return text
    cam = data.get("camera")
    if not isinstance(cam, dict) or "calibration" not in cam:
        return text
    spec = validate_model(CameraConfig, resolve_paths(data, base_dir)["camera"])
    return tomli_w.dumps({**data, "camera": spec.values()})


def resolve_paths(data: Any, base_dir: str | Path | None) -> Any:
    """``data`` (a parsed scenario) with ``[camera] calibration`` made absolute against ``base_dir``."""
    cam = data.get("camera") if isinstance(data, dict) else None
    if base_dir is None or not isinstance(cam, dict) or not isinstance(cam.get("calibration"), str):
        return data
    path = Path(cam["calibration"]).expanduser()
    if not path.is_absolute() and cam["calibration"]:
        path = Path(base_dir) / path
    return {**data, "camera": {**cam, "calibration": str(path)}}


def from_dict(data: dict[str, Any], *, start: bool = True) -> Scenario:
    """Validate a scenario given as a dict (the parsed TOML); ``start`` as in :func:`check`."""
    return check(validate(data), start=start)


def with_overrides(s: Scenario, **controller: Any) -> Scenario:
    """The scenario ``s`` with ``[controller]`` keys replaced for every follower (e.g. transform), validated again."""
    d = s.spec.model_dump(mode="json", exclude_none=True)
    d["controller"].update(controller)
    for r in d["robots"]:
        for k in controller:
            r.get("controller", {}).pop(k, None)
    return from_dict(d)
