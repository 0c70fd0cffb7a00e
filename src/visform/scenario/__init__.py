"""Scenario files (TOML): schema, validation and the objects they describe.

Pydantic checks the structure (unknown keys, strict types, signs, finite numbers) where the file enters
(:mod:`.schema`); :func:`check` then checks what needs the whole scenario (:mod:`.checks`): the tree, the
geometry, Assumptions 2 and 3, and names the field of every problem. ``--set`` keys: :mod:`.overrides`.
"""

from __future__ import annotations

from dataclasses import replace
from pathlib import Path
from typing import Any

import numpy as np
import tomli_w

from visform._compat import tomllib
from visform.control.records import law_info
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
from visform.sim.plant import plant_kind

__all__ = [
    "MAX_SAMPLES", "CameraConfig", "ControllerConfig", "ControllerOverride", "LimitsConfig", "MeasurementConfig",
    "OverrideError", "RobotConfig", "Scenario", "ScenarioError", "ScenarioFile", "SimConfig", "apply_overrides",
    "check", "did_you_mean", "from_dict", "get_key", "inline_calibration", "key_path", "load", "loads", "parse_value",
    "plain_name", "read_text", "resolve_paths", "set_key", "start_problems", "start_visible", "toml_value", "validate",
    "warnings", "with_overrides", "with_plant_loop",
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
    """Validate a scenario given as a dict (the parsed TOML); ``start`` as in :func:`check`. On MuJoCo's plant
    without a declared velocity loop: :func:`with_plant_loop`."""
    return with_plant_loop(check(validate(data), start=start), start=start)


def with_plant_loop(s: Scenario, *, start: bool = True) -> Scenario:
    """``s`` on MuJoCo's plant with a certified law and neither ``limits.velocity_loop`` nor
    ``limits.velocity_lag_s``: ``s`` with the interval model ``visform identify`` fits to that plant
    (:func:`visform.sim.identify.mujoco_fits`, docs/certified.md section 7) as its ``[limits] velocity_loop``, and
    ``loop_note`` saying so (``check``'s warnings print it); where that model is not one the law takes (a dead time
    of a frame or more), ``s`` itself and the note says why. Identified once per process for a plant (the limits,
    the frame rate, the ball and the robots' heights); without the mujoco extra, ``s`` itself (the run then says
    which extra to install). Other laws do not read the loop: nothing is identified for them."""
    lim = s.spec.limits
    if (lim.velocity_loop is not None or lim.velocity_lag_s is not None
            or plant_kind(s.spec.sim.plant, s.spec.measurement.source) != "mujoco"
            or not any(law_info(c.law).certifies for c in s.controllers)):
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
    loop = _IDENTIFIED[key]
    d = s.spec.model_dump(mode="json", exclude_none=True)
    d.setdefault("limits", {})["velocity_loop"] = loop.as_toml()
    r = lambda x: np.round(np.asarray(x, float), 4).tolist()  # noqa: E731
    table = (f"gain {r(loop.gain)}, dead_time_s {r(loop.dead_time)}, tau_s {r(loop.tau)}, disturbance "
             f"{r(loop.disturbance)}")
    try:
        out = check(validate(d), start=start)
    except ScenarioError as exc:
        return replace(s, loop_note=f"none declared on MuJoCo's plant, and the one `visform identify` fits to it "
                                    f"({table}) is not one the certified law takes: {exc}; the law assumes the ideal "
                                    "loop (declare a_max and alpha_max: smaller steps keep the motors off their "
                                    "torque limit)")
    return replace(out, loop_note=f"none declared on MuJoCo's plant: the interval model `visform identify` fits to "
                                  f"it is used ({table}); `visform identify SCENARIO` prints it to paste into "
                                  "[limits]")


_IDENTIFIED: dict[tuple, Any] = {}  # with_plant_loop's models, per plant


def with_overrides(s: Scenario, **controller: Any) -> Scenario:
    """The scenario ``s`` with ``[controller]`` keys replaced for every follower (e.g. transform), validated again."""
    d = s.spec.model_dump(mode="json", exclude_none=True)
    d["controller"].update(controller)
    for r in d["robots"]:
        for k in controller:
            r.get("controller", {}).pop(k, None)
    return from_dict(d)
