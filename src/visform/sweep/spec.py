"""A sweep file: its schema (strict, as a scenario's), the :class:`Sweep` it describes, and its fingerprint.

Every key is checked before the first run: the base scenario at every grid point, and every ``[random]``
key with a value drawn from its distribution (a typo in a key is found here, not per run).
"""

from __future__ import annotations

import hashlib
import itertools
import json
from dataclasses import dataclass
from functools import cached_property
from pathlib import Path
from typing import Annotated, Any, Literal

import numpy as np
import tomli_w
from pydantic import BaseModel, ConfigDict, Field, Strict, ValidationError, model_validator

from visform import scenario as scn
from visform._compat import tomllib
from visform.scenario.overrides import check_key
from visform.scenario.schema import SimConfig, did_you_mean, loc_str
from visform.sweep.seeding import draw_value

ENGINES = ("auto", "metrics", "recorded")
# "metrics": many runs advanced together, measured as they go, no time series kept (visform.sim.batch);
# "recorded": each run recorded as `visform run` records it, then measured (visform.sim.simulate_batch).
# The names before issue 20 are still read: both engines ran the same compiled loop, so they said nothing.
ENGINE_ALIASES = {"compiled": "metrics", "numpy": "recorded"}


def engine_name(name: str) -> str:
    """An engine's name, an old one (:data:`ENGINE_ALIASES`) read as its new one."""
    return ENGINE_ALIASES.get(name, name)
Fin = Annotated[float, Strict()]
NonNeg = Annotated[float, Strict(), Field(ge=0)]
Value = Any  # a grid or choice value: whatever the scenario key takes (checked against the scenario)


class _Model(BaseModel):
    model_config = ConfigDict(extra="forbid", frozen=True, strict=True, allow_inf_nan=False)


Pos = Annotated[float, Strict(), Field(gt=0)]


class PathSpec(_Model):
    """A driven leader's random path (a ``velocity`` table, :func:`visform.sweep.seeding.draw_path`): speeds in
    ``speed = [lo, hi]`` (m/s), each held ``hold_s = [lo, hi]`` (s, uniform), stepping by at most ``speed_step``
    (m/s), turn rates uniform in ``+-turn_rate`` (rad/s), to ``duration`` (s). The certified law's leader bounds
    then follow from the table (docs/certified.md, section 2a) unless the base declares them."""

    duration: Pos
    speed: Annotated[tuple[NonNeg, NonNeg], Strict(False)]
    speed_step: NonNeg
    turn_rate: NonNeg
    hold_s: Annotated[tuple[Pos, Pos], Strict(False)]

    @model_validator(mode="after")
    def _ordered(self) -> PathSpec:
        for k in ("speed", "hold_s"):
            lo, hi = getattr(self, k)
            if not lo <= hi:
                raise ValueError(f"{k} = [lo, hi] needs lo <= hi, got {[lo, hi]}")
        return self


class Distribution(_Model):
    """One of ``uniform = [lo, hi]``, ``normal = [mu, sigma]``, ``choice = [...]``, ``perturb = a | [a, ...]``,
    ``path = {...}`` (:class:`PathSpec`, for a driven robot's ``velocity``)."""

    uniform: Annotated[tuple[Fin, Fin], Strict(False)] | None = None
    normal: Annotated[tuple[Fin, NonNeg], Strict(False)] | None = None
    choice: Annotated[list[Value], Field(min_length=1)] | None = None
    perturb: NonNeg | Annotated[list[NonNeg], Field(min_length=1)] | None = None
    path: PathSpec | None = None

    @model_validator(mode="after")
    def _one(self) -> Distribution:
        given = [k for k in type(self).model_fields if getattr(self, k) is not None]
        if len(given) != 1:
            raise ValueError("give exactly one of uniform = [lo, hi], normal = [mu, sigma], choice = [...], "
                             f"perturb = [a, ...], path = {{...}} (got {', '.join(given) or 'none'})")
        if self.uniform is not None and not self.uniform[0] <= self.uniform[1]:
            raise ValueError(f"uniform = [lo, hi] needs lo <= hi, got {list(self.uniform)}")
        return self

    @property
    def kind(self) -> str:
        return next(k for k in type(self).model_fields if getattr(self, k) is not None)

    @property
    def arg(self) -> Any:
        a = getattr(self, self.kind)
        return a.model_dump() if isinstance(a, BaseModel) else a  # a path as plain data (the manifest is JSON)


class SweepFile(_Model):
    name: Annotated[str, Field(min_length=1)]
    base: Annotated[str, Field(min_length=1)]
    runs: Annotated[int, Field(ge=1, le=100_000_000)] = 1
    seed: Annotated[int, Field(ge=0)] = 0
    chunk_size: Annotated[int, Field(ge=1, le=1_000_000)] = 64
    engine: Literal["auto", "metrics", "recorded", "compiled", "numpy"] = "auto"  # the last two: old names
    certify: bool = False  # add each follower's offline verdict (visform certify) per run: columns certified, ...
    grid: dict[str, Annotated[list[Value], Field(min_length=1)]] = {}
    random: dict[str, Distribution] = {}


@dataclass(frozen=True)
class Sweep:
    name: str
    base_text: str  # the base scenario's TOML
    base_dir: Path
    runs: int
    seed: int
    chunk_size: int
    grid: dict[str, list]
    random: dict[str, dict]
    engine: str = "auto"  # "auto": "metrics" where it runs the scenario, else "recorded"; or either
    certify: bool = False  # each run's offline certificate per follower (``certified``, ``certify_reason``)

    @cached_property
    def grid_points(self) -> list[dict[str, Any]]:
        keys = list(self.grid)
        return [dict(zip(keys, vals)) for vals in itertools.product(*(self.grid[k] for k in keys))] or [{}]

    @property
    def total(self) -> int:
        return len(self.grid_points) * self.runs

    def chunks(self) -> list[tuple[int, int]]:
        """``(first, stop)`` run indices of each chunk; a chunk never spans two grid points."""
        out = []
        for g in range(len(self.grid_points)):
            for a in range(0, self.runs, self.chunk_size):
                out.append((g * self.runs + a, g * self.runs + min(a + self.chunk_size, self.runs)))
        return out

    def manifest(self) -> dict[str, Any]:
        """What fixes the sweep's rows (the file's values and the parsed base scenario), as JSON data."""
        m = {"name": self.name, "runs": self.runs, "seed": self.seed, "chunk_size": self.chunk_size,
             "engine": self.engine, "grid": self.grid, "random": self.random,
             "base": tomllib.loads(self.base_text)}
        if self.certify:  # only when set: the fingerprints of sweeps without it stay as they were
            m["certify"] = True
        return m

    @cached_property
    def fingerprint(self) -> str:
        """sha256 of :meth:`manifest` as canonical JSON: equal for sweeps whose rows are equal (comments,
        key order and the file's location do not count)."""
        text = json.dumps(self.manifest(), sort_keys=True, separators=(",", ":"), default=str)
        return hashlib.sha256(text.encode()).hexdigest()

    @classmethod
    def from_manifest(cls, m: dict[str, Any], base_dir: Path) -> Sweep:
        return cls(m["name"], tomli_w.dumps(m["base"]), Path(base_dir), m["runs"], m["seed"], m["chunk_size"],
                   m["grid"], m["random"], engine_name(m["engine"]), bool(m.get("certify", False)))


def _spec(d: dict[str, Any]) -> SweepFile:
    try:
        return SweepFile.model_validate(d)
    except ValidationError as exc:
        problems = []
        for e in exc.errors():
            msg, loc = e["msg"].removeprefix("Value error, "), e["loc"]
            last = str(loc[-1]) if loc else ""
            if loc[0] == "random" and len(loc) >= 2 and e["type"] in ("extra_forbidden", "model_type", "dict_type"):
                hint = did_you_mean(last, list(Distribution.model_fields)) if len(loc) > 2 else ""
                problems.append((loc_str(loc[:2]), "give one of uniform = [lo, hi], normal = [mu, sigma], "
                                 f"choice = [...], perturb = [a, ...], path = {{...}}{hint}"))
                continue
            if e["type"] == "extra_forbidden":
                model = Distribution if len(loc) > 1 and loc[0] == "random" else SweepFile
                msg = "unknown key in a sweep file" + did_you_mean(last, list(model.model_fields))
            elif e["type"] in ("float_type", "int_type", "string_type", "list_type"):
                msg += f", got {type(e['input']).__name__} {e['input']!r}"[:120]
            problems.append((loc_str(e["loc"]), msg))
        raise scn.ScenarioError(problems) from None


def load_sweep(path: str | Path, engine: str | None = None) -> Sweep:
    """Read a sweep file; errors name the key (as scenario errors do). ``engine`` overrides the file's."""
    path = Path(path)
    try:
        d = tomllib.loads(scn.read_text(path, "sweep"))
    except tomllib.TOMLDecodeError as exc:
        raise scn.ScenarioError([("", f"sweep {path} is not valid TOML: {exc}")]) from None
    f = _spec(d)
    try:
        scn.plain_name(f.name)
    except ValueError as exc:
        raise scn.ScenarioError([("name", str(exc))]) from None
    if engine is not None and engine_name(engine) not in ENGINES:
        raise scn.ScenarioError([("engine", f"must be one of {', '.join(ENGINES)}, got {engine!r}")])
    engine = engine_name(engine or f.engine)
    base = (path.parent / f.base).resolve()
    try:
        text = scn.inline_calibration(scn.read_text(base, "base scenario"), base.parent)  # its camera file's values
    except scn.ScenarioError as exc:
        raise scn.ScenarioError([("base", exc.problems[0][1])]) from None
    for k in (*f.grid, *f.random):
        where = f"{'grid' if k in f.grid else 'random'}.{k}"
        if k != k.strip():
            raise scn.ScenarioError([(where, "a key with spaces around it (write it without them)")])
        try:
            check_key(k, "")
        except scn.ScenarioError as exc:
            raise scn.ScenarioError([(where, exc.problems[0][1])]) from None
    if both := sorted(set(f.grid) & set(f.random)):
        raise scn.ScenarioError([(f"random.{both[0]}", "also in [grid]: a key is swept in one of them")])
    sw = Sweep(f.name, text, base.parent, f.runs, f.seed, f.chunk_size, {k: list(v) for k, v in f.grid.items()},
               {k: {v.kind: v.arg} for k, v in f.random.items()}, engine, f.certify)
    check_sweep(sw)
    return sw


def _fail(where: str, exc: scn.ScenarioError) -> scn.ScenarioError:
    return scn.ScenarioError([(where, "; ".join(f"{f}: {r}" if f else r for f, r in exc.problems))])


def check_sweep(sw: Sweep) -> None:
    """Every grid point and every ``[random]`` key (with a value drawn for it) against the base scenario,
    before the first run; raises :class:`~visform.scenario.ScenarioError` naming the sweep key and the scenario's
    reason."""
    try:
        base_data = tomllib.loads(sw.base_text)
    except tomllib.TOMLDecodeError as exc:
        raise scn.ScenarioError([("base", f"not valid TOML: {exc}")]) from None
    first = None
    for point in sw.grid_points:
        # the mode first: a continuous run would be refused for its sampled-only keys (law, limits) instead
        mode = point.get("sim.mode", base_data.get("sim", {}).get("mode", SimConfig.model_fields["mode"].default))
        if mode != "sampled":
            where = "grid: sim.mode" if "sim.mode" in point else "base"
            raise scn.ScenarioError([(where, "a sweep runs sampled-mode scenarios: set [sim] mode = \"sampled\" "
                                      "(and a frame rate)")])
        try:
            s = scn.from_dict(scn.apply_overrides(base_data, [f"{k}={scn.toml_value(v)}" for k, v in point.items()]),
                              start=False)
        except scn.ScenarioError as exc:
            where = "base" if not point else "grid: " + ", ".join(f"{k} = {v!r}" for k, v in point.items())
            raise _fail(where, exc) from None
        first = first or s
    data0 = scn.apply_overrides(base_data, [f"{k}={scn.toml_value(v)}" for k, v in sw.grid_points[0].items()])
    rng = np.random.default_rng(0)
    for key, dist in sw.random.items():
        try:
            value = draw_value(key, dist, data0, rng)
            scn.from_dict(scn.apply_overrides(data0, [f"{key}={scn.toml_value(value)}"]), start=False)
        except scn.ScenarioError as exc:
            raise _fail(f"random.{key}", exc) from None
    if sw.engine == "metrics":
        assert first is not None  # a sweep has at least one grid point
        if first.spec.measurement.source != "geometric":
            raise scn.ScenarioError([("engine", "'metrics' runs sampled-mode scenarios with source = 'geometric'; "
                                      "use 'auto' or 'recorded'")])
