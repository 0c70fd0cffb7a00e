"""Monte Carlo sweeps: a base scenario, grids and distributions over its keys, results to Parquet.

A sweep file (TOML)::

    name = "frame_rate"
    base = "../scenarios/paper_fig5_50hz.toml"   # relative to the sweep file
    runs = 100                                   # random draws per grid point
    seed = 0
    chunk_size = 50                              # runs per task and per Parquet part
    engine = "auto"                              # "compiled" (numba, sampled + geometric), "numpy", or auto

    [grid]                                       # every combination
    "sim.frame_rate_hz" = [15.0, 30.0, 50.0, 100.0]
    "controller.law" = ["paper", "sampled"]

    [random]                                     # drawn per run
    "robots[1].pose" = { perturb = [0.1, 0.1, 0.05] }   # base + U(-a, a) per component
    "robots[1].height" = { uniform = [-0.3, -0.24] }    # also: normal = [mu, sigma], choice = [...]

Run ``i`` gets ``SeedSequence(seed).spawn(n)[i]``: one child for its parameters, one for its
simulation, so the numbers do not depend on the chunking, the backend or the number of
workers. A chunk's runs that share a batch key go through one engine call: the compiled
engine (``visform.sim.compiled``, metrics only) where it runs the scenario, else the numpy
engine (``visform.sim.simulate_batch``, the reference); docs/sweep.md says how they agree. Each chunk is written to ``DIR/parts/part-NNNNN.parquet`` atomically; ``--resume``
skips the parts that exist, so an interrupted sweep finishes with no lost and no duplicated
rows. ``DIR/results.parquet`` is one row per run and follower: the sampled parameters, the
metrics of metrics.json, and ``status`` (``ok`` or the reason the drawn scenario was refused).
"""

from __future__ import annotations

import dataclasses
import gc
import itertools
import json
import os
import re
import tomllib
from collections.abc import Callable
from concurrent.futures import FIRST_COMPLETED, ProcessPoolExecutor, wait
from dataclasses import dataclass
from functools import cached_property
from pathlib import Path
from typing import Any

import numpy as np

from visform import scenario as scn
from visform.geometry import Array

ENGINES = ("auto", "compiled", "numpy")
METRIC_KEYS = ("fov_violated", "max_funnel_ratio", "max_paper_funnel_ratio", "steady_state_error_px",
               "settling_time_s", "lambda_hat_final", "formation_error_final_m", "saturated_fraction",
               "lost_frames", "funnel_clamped_frames", "peak_abs_v", "peak_abs_omega")


def _require_pyarrow():
    try:
        import pyarrow as pa
        import pyarrow.parquet as pq
    except ImportError as exc:  # pragma: no cover
        raise ImportError("sweeps write Parquet: pip install 'visform[sweep]'") from exc
    return pa, pq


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
    engine: str = "auto"  # "auto": compiled where it runs the scenario, else numpy; or "compiled", "numpy"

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


def load_sweep(path: str | Path, engine: str | None = None) -> Sweep:
    """Read a sweep file; errors name the key (as scenario errors do). ``engine`` overrides the file's."""
    path = Path(path)
    try:
        d = tomllib.loads(path.read_text())
    except (OSError, tomllib.TOMLDecodeError) as exc:
        raise scn.ScenarioError([("", f"cannot read sweep {path}: {exc}")]) from exc
    known = {"name", "base", "runs", "seed", "chunk_size", "grid", "random", "engine"}
    for k in d:
        if k not in known:
            raise scn.ScenarioError([(k, "unknown key in a sweep file")])
    for k in ("name", "base"):
        if k not in d:
            raise scn.ScenarioError([(k, "missing")])
    base = (path.parent / d["base"]).resolve()
    try:
        text = base.read_text()
    except OSError as exc:
        raise scn.ScenarioError([("base", f"cannot read {base}: {exc.strerror}")]) from exc
    runs, chunk = int(d.get("runs", 1)), int(d.get("chunk_size", 64))
    if runs < 1 or chunk < 1:
        raise scn.ScenarioError([("runs" if runs < 1 else "chunk_size", "must be >= 1")])
    grid = d.get("grid", {})
    for k, v in grid.items():
        if not isinstance(v, list) or not v:
            raise scn.ScenarioError([(f"grid.{k}", "a grid is a non-empty list of values")])
    rand = d.get("random", {})
    for k, v in rand.items():
        if not isinstance(v, dict) or len(v) != 1 or next(iter(v)) not in ("uniform", "normal", "choice", "perturb"):
            raise scn.ScenarioError([(f"random.{k}", "give one of uniform = [lo, hi], normal = [mu, sigma], "
                                      "choice = [...], perturb = [a, ...]")])
    engine = engine or d.get("engine", "auto")
    if engine not in ENGINES:
        raise scn.ScenarioError([("engine", f"must be one of {', '.join(ENGINES)}, got {engine!r}")])
    sw = Sweep(d["name"], text, base.parent, runs, int(d.get("seed", 0)), chunk, grid, rand, engine)
    first = scn.loads(text, [f"{k}={_toml(v)}" for k, v in sw.grid_points[0].items()])  # the base must be valid
    if first.spec.sim.mode != "sampled":
        raise scn.ScenarioError([("base", "a sweep runs sampled-mode scenarios: set [sim] mode = \"sampled\" "
                                  "(and a frame rate) in the base scenario")])
    if engine == "compiled":
        from visform.sim import compiled

        if not compiled.HAVE_NUMBA:
            raise scn.ScenarioError([("engine", "'compiled' needs numba: pip install 'visform[vision]'")])
        if first.spec.sim.mode != "sampled" or first.spec.measurement.source != "geometric":
            raise scn.ScenarioError([("engine", "'compiled' runs sampled-mode scenarios with source = 'geometric'; "
                                      "use 'auto' or 'numpy'")])
    return sw


def _toml(v: Any) -> str:
    import tomli_w

    return tomli_w.dumps({"v": v}).split("=", 1)[1].strip()


def draw_run(sweep: Sweep, index: int, base_data: dict) -> tuple[dict[str, Any], np.random.Generator]:
    """The parameters of run ``index`` and the Generator of its simulation."""
    # the index-th child of SeedSequence(seed) (= SeedSequence(seed).spawn(n)[index]) has two children of
    # its own, one for the parameters and one for the simulation: spawn keys (index, 0) and (index, 1)
    rng = np.random.default_rng(np.random.SeedSequence(sweep.seed, spawn_key=(index, 0)))
    params: dict[str, Any] = dict(sweep.grid_points[index // sweep.runs])
    for key, dist in sweep.random.items():
        kind, arg = next(iter(dist.items()))
        if kind == "uniform":
            params[key] = float(rng.uniform(arg[0], arg[1]))
        elif kind == "normal":
            params[key] = float(rng.normal(arg[0], arg[1]))
        elif kind == "choice":
            params[key] = arg[int(rng.integers(len(arg)))]
        else:  # perturb
            base = np.asarray(scn.get_key(base_data, key), float)
            params[key] = (base + rng.uniform(-1, 1, base.shape) * np.asarray(arg, float)).tolist()
    return params, np.random.default_rng(np.random.SeedSequence(sweep.seed, spawn_key=(index, 1)))


_POSE_KEY = re.compile(r"^robots\[(\d+)\]\.pose$")


def _scenario(base_data: dict, params: dict[str, Any], cache: dict) -> tuple[scn.Scenario, Array, bool]:
    """The validated scenario of one run's parameters, its start poses (N, 3), and whether those
    still need :func:`_refuse_bad_starts`; raises ScenarioError.

    Start poses (``robots[i].pose``) are what random sweeps vary most, and they change nothing
    but ``poses0`` and Assumption 2: the scenario of the other keys is validated once per chunk
    (``cache``, without its start) and the starts of the chunk's runs are checked together.
    Anything else goes through the full validation.
    """
    poses = {int(m.group(1)): v for k, v in params.items() if (m := _POSE_KEY.match(k))}
    other = {k: v for k, v in params.items() if not _POSE_KEY.match(k)}
    key = json.dumps(other, sort_keys=True, default=str)
    s = cache.get(key)
    if s is None:
        try:
            s = scn.from_dict(scn.apply_overrides(base_data, [f"{k}={_toml(v)}" for k, v in other.items()]),
                              start=not poses)
        except scn.ScenarioError as exc:
            s = exc
        cache[key] = s
    if isinstance(s, scn.ScenarioError):
        raise s
    p0 = s.poses0.copy()
    for i, v in poses.items():
        a = np.asarray(v, float) if isinstance(v, (list, tuple)) else None
        if i >= len(p0) or a is None or a.shape != (3,):  # unusual: let the full validation say what is wrong
            s = scn.from_dict(scn.apply_overrides(base_data, [f"{k}={_toml(v)}" for k, v in params.items()]))
            return s, s.poses0, False
        p0[i] = a
    return s, p0, bool(poses)


def _refuse_bad_starts(s: scn.Scenario, poses0: Array) -> list[list[tuple[str, str]]]:
    """Assumption 2 for B starts (B, N, 3) of scenario ``s``, at once: per start, its problems ([]: none)."""
    fm = s.formation
    fol, lead = fm.followers, fm.leaders_of_followers
    fov = fm.camera.fov()
    ok = scn.start_visible(poses0[:, lead], poses0[:, fol], fm.height, fov)[2].all(-1)
    fields, names = [f"robots[{i}]" for i in fol], [fm.names[i] for i in lead]
    return [[] if good else scn.start_problems(fields, names, p[lead], p[fol], fm.height, fov)
            for p, good in zip(poses0, ok)]


def _use_compiled(sweep: Sweep, s: scn.Scenario) -> bool:
    """Whether the compiled engine runs ``s``: ``"auto"`` where it can (sampled, geometric, numba there);
    ``"compiled"`` always (it refuses, with the reason, what it cannot run)."""
    if sweep.engine != "auto":
        return sweep.engine == "compiled"
    from visform.sim import compiled

    return compiled.HAVE_NUMBA and s.spec.measurement.source == "geometric" and s.spec.sim.mode == "sampled"


def run_chunk(sweep: Sweep, first: int, stop: int, parallel: bool = True) -> dict[str, list]:
    """Simulate runs ``first..stop-1`` (lock-step batches of runs that share a batch key); their rows as columns.

    ``parallel``: the compiled engine spreads the runs over the cores (one worker, no pool).
    """
    gc_was_on = gc.isenabled()
    gc.disable()  # the chunk's many small dicts would trigger collections that find nothing to free
    try:
        return _run_chunk(sweep, first, stop, parallel)
    finally:
        if gc_was_on:
            gc.enable()


def _run_chunk(sweep: Sweep, first: int, stop: int, parallel: bool) -> dict[str, list]:
    from visform.sim import batch_key, compiled, simulate_batch

    base_data = tomllib.loads(sweep.base_text)
    rows: dict[int, list[dict[str, Any]]] = {}
    groups: dict[tuple, list] = {}
    cache: dict = {}
    unchecked: dict[int, list] = {}
    for i in range(first, stop):
        params, rng = draw_run(sweep, i, base_data)
        flat = {f"param.{k}": json.dumps(v) if isinstance(v, list) else v for k, v in params.items()}
        try:
            s, poses0, check = _scenario(base_data, params, cache)
        except scn.ScenarioError as exc:
            rows[i] = [{"run": i, "follower": "", "status": f"refused: {exc}", **flat}]
            continue
        item = (i, flat, s, poses0, rng)
        if check:
            unchecked.setdefault(id(s), []).append(item)
        else:
            groups.setdefault(batch_key(s), []).append(item)
    for items in unchecked.values():
        s = items[0][2]
        for item, problems in zip(items, _refuse_bad_starts(s, np.stack([it[3] for it in items]))):
            if problems:
                i, flat = item[:2]
                rows[i] = [{"run": i, "follower": "", "status": f"refused: {scn.ScenarioError(problems)}", **flat}]
            else:
                groups.setdefault(batch_key(s), []).append(item)
    for items in groups.values():
        scns, rngs, poses0 = [it[2] for it in items], [it[4] for it in items], np.stack([it[3] for it in items])
        if _use_compiled(sweep, scns[0]):
            metrics = compiled.follower_metrics(scns, rngs, poses0=poses0, parallel=parallel)
        else:
            # the run's start poses (its spec keeps the base's: the engine reads poses0 only)
            runs = [dataclasses.replace(s, poses0=p) for s, p in zip(scns, poses0)]
            metrics = [r.metrics()["followers"] for r in simulate_batch(runs, rngs=rngs)]
        for (i, flat, *_), m in zip(items, metrics):
            rows[i] = [{"run": i, "follower": fname, "status": "ok", **flat, **{k: fm[k] for k in METRIC_KEYS}}
                       for fname, fm in m.items()]
    ordered = [r for i in sorted(rows) for r in rows[i]]
    cols: dict[str, list] = {}
    params = sorted({k for r in ordered for k in r if k.startswith("param.")})
    keys = ["run", "follower", "status"] + params + list(METRIC_KEYS)
    for k in keys:
        cols[k] = [r.get(k, None) for r in ordered]
    return cols


def _worker_chunk(sweep: Sweep, first: int, stop: int, part: Path | None = None) -> dict[str, list] | int:
    """:func:`run_chunk` in a worker process (local pool or Ray task): serial, the processes share the cores.

    Serial also because the pool forks: a forked child must not enter OpenMP (numba's
    parallel loops) when its parent has, or it may hang. With ``part`` (local pool: one file
    system) the worker writes the part itself and returns its row count; else the rows.
    """
    cols = run_chunk(sweep, first, stop, parallel=False)
    return cols if part is None else _write_part(part, cols)


def _write_part(path: Path, cols: dict[str, list]) -> int:
    pa, pq = _require_pyarrow()
    table = pa.table(cols)
    tmp = path.with_name(f".{path.name}.tmp")
    pq.write_table(table, tmp)
    os.replace(tmp, path)
    return table.num_rows


def _part(out: Path, k: int) -> Path:
    return out / "parts" / f"part-{k:05d}.parquet"


def run_sweep(sweep: Sweep, out: Path, *, resume: bool = False, backend: str = "local", workers: int | None = None,
              address: str | None = None, progress: Callable[[int, int], None] | None = None) -> Path:
    """Run every chunk not already written, then gather ``results.parquet``; returns its path."""
    out = Path(out)
    (out / "parts").mkdir(parents=True, exist_ok=True)
    chunks = sweep.chunks()
    if not resume:
        for p in (out / "parts").glob("part-*.parquet"):
            p.unlink()
    todo = [k for k in range(len(chunks)) if not _part(out, k).exists()]
    done = len(chunks) - len(todo)
    if progress:
        progress(done, len(chunks))
    if backend == "local":
        workers = workers or os.cpu_count() or 1
        if workers == 1:
            for k in todo:
                _write_part(_part(out, k), run_chunk(sweep, *chunks[k]))
                done += 1
                if progress:
                    progress(done, len(chunks))
        else:
            # the workers write their parts (atomically); at most two chunks per worker in flight
            with ProcessPoolExecutor(max_workers=workers) as ex:
                queue, futs = list(todo), {}
                while queue or futs:
                    while queue and len(futs) < 2 * workers:
                        k = queue.pop(0)
                        futs[ex.submit(_worker_chunk, sweep, *chunks[k], _part(out, k))] = k
                    finished, _ = wait(futs, return_when=FIRST_COMPLETED)
                    for f in finished:
                        futs.pop(f)
                        f.result()  # the part is written (or the worker's error is raised here)
                        done += 1
                        if progress:
                            progress(done, len(chunks))
    elif backend == "ray":
        try:
            import ray
        except ImportError as exc:
            raise ImportError("backend 'ray' needs Ray: pip install 'visform[ray]'") from exc
        ray.init(address=address, ignore_reinit_error=True, log_to_driver=False)
        remote = ray.remote(_worker_chunk)
        pending = {remote.remote(sweep, *chunks[k]): k for k in todo}
        while pending:
            ready, _ = ray.wait(list(pending), num_returns=1)
            for r in ready:
                _write_part(_part(out, pending.pop(r)), ray.get(r))
                done += 1
                if progress:
                    progress(done, len(chunks))
    else:
        raise ValueError(f"backend must be 'local' or 'ray', got {backend!r}")
    return gather(out, len(chunks))


def gather(out: Path, n_parts: int) -> Path:
    """Concatenate the parts (in run order) into ``results.parquet``, atomically, one part in memory at a time."""
    pa, pq = _require_pyarrow()
    parts = [_part(out, k) for k in range(n_parts)]
    # one schema for all: a part of refused runs only has null metric columns
    schema = pa.unify_schemas([pq.read_schema(p) for p in parts], promote_options="default")
    dest = out / "results.parquet"
    tmp = dest.with_name(".results.parquet.tmp")
    with pq.ParquetWriter(tmp, schema) as writer:
        for p in parts:
            t = pq.read_table(p)
            for name in schema.names:
                if name not in t.column_names:
                    t = t.append_column(name, pa.nulls(len(t), schema.field(name).type))
            writer.write_table(t.select(schema.names).cast(schema))
    os.replace(tmp, dest)
    return dest


def summarize(results: Path, sweep: Sweep) -> list[dict[str, Any]]:
    """Violation rate (FOV lost or funnel ratio >= 1) and steady-state error against each swept key.

    Reads only the columns it needs, as arrays (a 100,000-run sweep has 400,000 rows).
    """
    _, pq = _require_pyarrow()
    keys = list(sweep.grid) + [k for k, d in sweep.random.items() if "perturb" not in d]
    names = ["run", "status", "fov_violated", "max_funnel_ratio", "steady_state_error_px"] + [f"param.{k}" for k in keys]
    t = pq.read_table(results, columns=names)

    def column(name: str, fill=None) -> np.ndarray:
        c = t.column(name)
        if fill is not None:
            c = c.fill_null(fill)
        return c.to_numpy(zero_copy_only=False)

    ok = column("status") == "ok"
    viol = column("fov_violated", False).astype(bool) | (column("max_funnel_ratio", 0.0).astype(float) >= 1)
    sse = column("steady_state_error_px", float("nan")).astype(float)
    run = column("run")
    rows = []

    def add(parameter: str, value: str, sel: np.ndarray) -> None:
        s = sel & ok
        rows.append({"parameter": parameter, "value": value, "runs": int(len(np.unique(run[sel]))),
                     "followers": int(s.sum()), "violation_rate": float(viol[s].mean()) if s.any() else float("nan"),
                     "steady_state_error_px_median": float(np.nanmedian(sse[s])) if s.any() else float("nan"),
                     "refused": int((sel & ~ok).sum())})

    params = {k: column(f"param.{k}") for k in keys}
    for key in keys:
        col = params[key]
        values = sweep.grid.get(key) or sweep.random.get(key, {}).get("choice")
        if values is not None:  # categorical: one group per value
            for v in values:
                add(key, str(v), col == v)
        else:
            x = col.astype(float)
            edges = np.quantile(x, [0, 0.25, 0.5, 0.75, 1.0])
            for a, b in zip(edges[:-1], edges[1:]):
                add(key, f"[{a:.3g}, {b:.3g}]", (x >= a) & (x <= b))
    # the grid's joint cells, for two-key grids (frame rate x law)
    if len(sweep.grid) == 2:
        k1, k2 = list(sweep.grid)
        for v1, v2 in itertools.product(sweep.grid[k1], sweep.grid[k2]):
            add(f"{k1} x {k2}", f"{v1} x {v2}", (params[k1] == v1) & (params[k2] == v2))
    return rows


def plot_summary(rows: list[dict[str, Any]], out: Path) -> list[Path]:
    """One PNG per swept key: violation rate and median steady-state error per value."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from visform.results import atomic_write

    paths = []
    for key in dict.fromkeys(r["parameter"] for r in rows):
        sub = [r for r in rows if r["parameter"] == key]
        fig, (a1, a2) = plt.subplots(1, 2, figsize=(9, 3.5))
        labels = [r["value"] for r in sub]
        a1.bar(labels, [r["violation_rate"] for r in sub], color="tab:red")
        a1.set_ylabel("violation rate")
        a1.set_ylim(0, 1)
        a2.bar(labels, [r["steady_state_error_px_median"] for r in sub], color="tab:blue")
        a2.set_ylabel("median steady-state error (px)")
        a2.set_yscale("log")
        for a in (a1, a2):
            a.tick_params(axis="x", rotation=30, labelsize=7)
            a.set_xlabel(key)
        fig.tight_layout()
        import io

        buf = io.BytesIO()
        fig.savefig(buf, format="png", dpi=110)
        plt.close(fig)
        p = out / f"summary_{''.join(c if c.isalnum() else '_' for c in key)}.png"
        atomic_write(p, buf.getvalue())
        paths.append(p)
    return paths
