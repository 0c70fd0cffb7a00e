"""Monte Carlo sweeps: a base scenario, grids and distributions over its keys, results to Parquet.

A sweep file (TOML)::

    name = "frame_rate"
    base = "../scenarios/paper_fig5_50hz.toml"   # relative to the sweep file
    runs = 100                                   # random draws per grid point
    seed = 0
    chunk_size = 50                              # runs per task and per Parquet part
    engine = "auto"                              # "metrics" (no time series; sampled + geometric), "recorded", or auto
    certify = false                              # true: each follower run's offline verdict (visform certify):
                                                 # columns certified, certify_fails_at_s, certify_reason

    [grid]                                       # every combination
    "sim.frame_rate_hz" = [15.0, 30.0, 50.0, 100.0]
    "controller.law" = ["paper", "sampled"]

    [random]                                     # drawn per run
    "robots[1].pose" = { perturb = [0.1, 0.1, 0.05] }   # base + U(-a, a) per component
    "robots[1].height" = { uniform = [-0.3, -0.24] }    # also: normal = [mu, sigma], choice = [...]
    "robots[0].velocity" = { path = { duration = 20.0, speed = [0.05, 0.45], speed_step = 0.05,
                                      turn_rate = 0.6, hold_s = [0.2, 0.6] } }   # a driven robot's random table

A key is a scenario key as ``--set`` takes it, written without spaces around it, in ``[grid]`` or in
``[random]``, not both; each is checked against the base scenario before the first run.

Run ``i`` gets ``SeedSequence(seed).spawn(n)[i]``: one child for its parameters, one for its
simulation, so the numbers do not depend on the chunking, the backend or the number of
workers (:mod:`.seeding`). A chunk's runs that share a batch key go through one engine call: the
metrics engine (``visform.sim.batch``, measured as they go, no time series) where it runs the scenario, else the
recorded engine (``visform.sim.simulate_batch``, each run recorded as ``visform run`` records it) (:mod:`.runs`);
where they run: :mod:`.backends`.
Each chunk is written to ``DIR/parts/part-NNNNN.parquet`` atomically; ``--resume`` skips the parts that
exist, after checking ``DIR/sweep.json``'s fingerprint (:mod:`.store`). ``DIR/results.parquet`` is one row
per run and follower: the sampled parameters, the metrics of metrics.json, the ``engine`` and ``status``
(``ok`` or the reason the drawn scenario was refused). Summaries: :mod:`.summary`.
"""

from __future__ import annotations

from visform import scenario as scn
from visform.sweep.backends import run_sweep
from visform.sweep.runs import (
    METRIC_KEYS,
    dry_run,
    estimate_seconds,
    refuse_bad_starts,
    run_chunk,
    run_scenario,
    run_scenario_of,
)
from visform.sweep.seeding import draw_run, draw_value
from visform.sweep.spec import ENGINES, Sweep, check_sweep, load_sweep
from visform.sweep.store import gather, load_dir, prepare_dir, read_manifest
from visform.sweep.summary import headline, headline_words, plot_summary, soundness, summarize

__all__ = [
    "ENGINES", "METRIC_KEYS", "Sweep", "check_sweep", "draw_run", "draw_value", "dry_run", "estimate_seconds",
    "gather", "headline", "headline_words", "load_dir", "load_sweep", "plot_summary", "prepare_dir",
    "read_manifest", "refuse_bad_starts", "run_chunk", "run_scenario", "run_scenario_of", "run_sweep", "scn",
    "soundness", "summarize",
]
