"""Sweeps of sampled-mode runs with the geometric detector model: metrics only, in parallel.

The runs go through :func:`visform.sim.engine.run_batch_k`, the same compiled loop that
``visform run`` records from (:func:`visform.sim.frames.simulate_sampled_batch`), without the
time series: a sweep row and ``visform run`` of its scenario give the same metrics, bit for bit.
"""

from __future__ import annotations

import numpy as np

from visform.control.loop import LAWS, initial_state
from visform.jit import JIT
from visform.sim.metrics import ACC, follower_rows

_SCHEDULES: dict = {}


def _shared(formation, duration: float, frame_rate_hz: float, output_rate_hz: float) -> dict:
    """The schedule and tree arrays of a sweep's scenario, built once per sweep (not per chunk)."""
    from visform.sim.frames import shared_arrays as build

    profiles = tuple((p.times.tobytes(), p.values.tobytes()) for p in formation.profiles)
    key = (formation.names, tuple(formation.leader.tolist()), duration, frame_rate_hz, output_rate_hz, profiles)
    if key not in _SCHEDULES:
        _SCHEDULES.clear()
        _SCHEDULES[key] = build(formation, duration, frame_rate_hz, output_rate_hz)
    return _SCHEDULES[key]


def follower_metrics(scenarios, rngs, poses0=None, parallel: bool = True) -> list[dict[str, dict]]:
    """``SimulationResult.metrics()["followers"]`` of sampled-mode scenarios, without recording them.

    The scenarios must share :func:`visform.sim.batch_key` and use the geometric detector model;
    ``rngs`` holds one Generator per run (drawn as :func:`visform.sim.frames.simulate_sampled_batch`
    draws them) and ``poses0`` (B, N, 3), if given, replaces the scenarios' start poses. A scenario
    object given several times (a sweep's runs that differ only in their start) is packed once.
    ``parallel``: the runs go over all cores (numba threads); else one after the other.
    """
    from visform.sim import batch_key
    from visform.sim.engine import N_COUNTS, Draws, Sensor, run_batch_k, run_serial_k
    from visform.sim.frames import MeasurementModel, counter_dict, draw_noise, n_frames_of, truncate_noise

    distinct = {id(s): s for s in scenarios}
    if len({batch_key(s) for s in distinct.values()}) > 1:
        raise ValueError("scenarios in one batch must share the tree, timing, latency and measurement kind")
    s0 = scenarios[0]
    sp = s0.spec
    if sp.sim.mode != "sampled" or sp.measurement.source != "geometric" or sp.sim.plant not in (None, "kinematic"):
        raise ValueError("the metrics engine runs sampled-mode scenarios with source = 'geometric', plant kinematic")
    packed = {k: np.asarray(s.loop_params()) for k, s in distinct.items()}
    prm = np.stack([packed[id(s)] for s in scenarios])
    fm = s0.formation
    sh = _shared(fm, sp.duration, sp.sim.frame_rate_hz, sp.sim.output_rate_hz)
    B, F = prm.shape
    n_frames = n_frames_of(sp.duration, sp.sim.frame_rate_hz)
    noise, unif = np.empty((B, n_frames, F, 2)), np.empty((B, n_frames, F))
    for b, r in enumerate(rngs):
        draw_noise(r, n_frames, F, out=(noise[b], unif[b]))
    meas = [s.spec.measurement for s in scenarios]
    noise_px = np.array([m.noise_px for m in meas], float)
    truncate_noise(noise, noise_px, np.array([np.inf if m.noise_max_px is None else m.noise_max_px for m in meas]))
    burst = np.array([m.dropout_burst_frames for m in meas], np.int64)
    p_start = np.asarray(MeasurementModel(dropout_prob=np.array([m.dropout_prob for m in meas]),
                                          dropout_burst_frames=burst).burst_start_prob(), float)
    poses0 = np.stack([s.poses0 for s in scenarios]) if poses0 is None else np.asarray(poses0, float)
    h = np.stack([s.formation.height for s in scenarios]).astype(float)
    st = initial_state(prm)
    acc = np.zeros((B, F), ACC)
    counts = np.zeros((B, F, N_COUNTS))
    poses0 = np.ascontiguousarray(poses0)
    sensor = Sensor(sh["cam"], sh["fov"], bool(sp.measurement.quantize), noise_px, burst, p_start)
    with np.errstate(all="ignore"):
        runs = run_batch_k if parallel and JIT else run_serial_k
        runs(prm, st, h, poses0, sh["tree"], sh["timeline"], sensor, Draws(noise, unif), acc, counts)
    names = fm.follower_names
    leaders = [fm.names[i] for i in fm.leaders_of_followers]
    out = []
    for b in range(B):
        c = counter_dict(counts[b], n_frames, prm[b])
        out.append(follower_rows(acc[b], sh["t_out"], names, leaders, [LAWS[i] for i in prm[b]["law"]],
                                 1.0 / h[b], c))
    return out


__all__ = ["follower_metrics"]
