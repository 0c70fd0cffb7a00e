"""Scenario files (TOML): schema, validation and the objects they describe.

Pydantic checks the structure (unknown keys, strict types, signs, finite numbers) where the file enters
(:mod:`.schema`); :func:`check` then checks what needs the whole scenario (:mod:`.checks`): the tree, the
geometry, Assumptions 2 and 3, and names the field of every problem. ``--set`` keys: :mod:`.overrides`.
"""

from __future__ import annotations

from dataclasses import replace
from pathlib import Path
from typing import Any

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
)
from visform.sim.plant import plant_kind

__all__ = [
    "MAX_SAMPLES", "CameraConfig", "ControllerConfig", "ControllerOverride", "LimitsConfig", "MeasurementConfig",
    "OverrideError", "RobotConfig", "Scenario", "ScenarioError", "ScenarioFile", "SimConfig", "apply_overrides",
    "check", "did_you_mean", "from_dict", "get_key", "key_path", "load", "loads", "parse_value", "plain_name",
    "read_text", "set_key", "start_problems", "start_visible", "toml_value", "validate", "warnings",
    "with_overrides", "with_plant_loop",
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
    return loads(read_text(path), overrides)


def loads(text: str, overrides: list[str] | None = None) -> Scenario:
    try:
        data = tomllib.loads(text)
    except tomllib.TOMLDecodeError as exc:
        raise ScenarioError([("", f"not valid TOML: {exc}")]) from None
    return from_dict(apply_overrides(data, overrides or []))


def from_dict(data: dict[str, Any], *, start: bool = True) -> Scenario:
    """Validate a scenario given as a dict (the parsed TOML); ``start`` as in :func:`check`. On MuJoCo's plant
    without a declared velocity loop: :func:`with_plant_loop`."""
    return with_plant_loop(check(validate(data), start=start), start=start)


def with_plant_loop(s: Scenario, *, start: bool = True) -> Scenario:
    """``s`` on MuJoCo's plant with neither ``limits.velocity_loop`` nor ``limits.velocity_lag_s``: ``s`` with the
    interval model ``visform identify`` fits to that plant (:func:`visform.sim.identify.mujoco_fits`, docs/certified.md
    section 7) as its ``[limits] velocity_loop``, and ``identified_loop`` set (``check``'s warnings say so). Identified
    once per process for a plant (the limits, the frame rate, the ball and the robots' heights); without the mujoco
    extra, ``s`` itself (the run then says which extra to install)."""
    lim = s.spec.limits
    if (lim.velocity_loop is not None or lim.velocity_lag_s is not None
            or plant_kind(s.spec.sim.plant, s.spec.measurement.source) != "mujoco"):
        return s
    try:
        import mujoco  # noqa: F401
    except ImportError:
        return s
    key = (lim.model_dump_json(), s.spec.sim.frame_rate_hz, s.spec.measurement.ball_radius,
           tuple(float(h) for h in s.formation.height), len(s.formation.names))
    if key not in _IDENTIFIED:
        from visform.sim.identify import interval_of, mujoco_fits

        _IDENTIFIED[key] = interval_of(mujoco_fits(s))
    d = s.spec.model_dump(mode="json", exclude_none=True)
    d.setdefault("limits", {})["velocity_loop"] = _IDENTIFIED[key].as_toml()
    return replace(check(validate(d), start=start), identified_loop=True)


_IDENTIFIED: dict[tuple, Any] = {}  # with_plant_loop's models, per plant


def with_overrides(s: Scenario, **controller: Any) -> Scenario:
    """The scenario ``s`` with ``[controller]`` keys replaced for every follower (e.g. transform), validated again."""
    d = s.spec.model_dump(mode="json", exclude_none=True)
    d["controller"].update(controller)
    for r in d["robots"]:
        for k in controller:
            r.get("controller", {}).pop(k, None)
    return from_dict(d)
