"""The velocity loop's response, identified from a step: the ``[limits] velocity_lag_s`` the certified law
declares (docs/certified.md, section 6).

:func:`fit_first_order_lag` fits ``y(t) = y_inf (1 - exp(-(t - t0) / tau))`` to a logged step response (scipy's
least squares); :func:`mujoco_step_response` logs one from the MuJoCo plant (extra ``mujoco``): a follower of a
scenario given a step in ``v`` or ``omega`` from rest, its chassis velocity measured from its poses.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from scipy.optimize import curve_fit

from visform.geometry import Array


@dataclass(frozen=True)
class LagFit:
    tau: float  # s
    gain: float  # y_inf / the step
    delay: float  # s, dead time before the response starts
    rms: float  # residual of the fit, in the response's units
    peak_error: float  # largest residual


def lag_response(t: Array, step: float, tau: float, gain: float = 1.0, delay: float = 0.0) -> Array:
    """The fitting model: a first-order lag's response to ``step`` from rest with a gain and a dead time,
    ``gain step (1 - exp(-(t - delay)/tau))``, 0 before ``delay`` (``tau = 0``: the step itself)."""
    r = np.clip(np.asarray(t, float) - delay, 0.0, None)
    return gain * step * -np.expm1(-r / max(tau, 1e-12))


def fit_first_order_lag(t: Array, y: Array, step: float) -> LagFit:
    """Fit ``y(t) = g step (1 - exp(-(t - d)/tau))`` for ``t >= d`` (0 before) to a step response."""
    t, y = np.asarray(t, float), np.asarray(y, float)
    if t.shape != y.shape or t.size < 5 or not np.isfinite(t).all() or not np.isfinite(y).all():
        raise ValueError("a step response needs t and y of the same length (at least 5 finite samples)")
    if step == 0:
        raise ValueError("the step must be nonzero")

    def model(tt, tau, gain, delay):
        return lag_response(tt, step, tau, gain, delay)

    p0 = (max((t[-1] - t[0]) / 10, 1e-3), 1.0, 0.0)
    bounds = ([1e-6, 0.0, 0.0], [10 * (t[-1] - t[0]) + 1, 10.0, t[-1] - t[0]])
    (tau, gain, delay), _ = curve_fit(model, t - t[0], y, p0=p0, bounds=bounds, maxfev=20000)
    res = y - model(t - t[0], tau, gain, delay)
    return LagFit(float(tau), float(gain), float(delay), float(np.sqrt(np.mean(res**2))), float(np.abs(res).max()))


def mujoco_step_response(scenario, follower: int = 0, v: float = 0.0, omega: float = 0.0, duration: float = 1.0,
                         dt: float = 0.004) -> tuple[Array, Array, Array]:
    """The follower's chassis velocity ``(t, v, omega)`` after a step command ``(v, omega)`` from rest, every
    other robot at rest, on the MuJoCo plant of ``scenario`` (its start poses and ball)."""
    from visform.sim.mujoco_plant import MujocoPlant

    fm = scenario.formation
    plant = MujocoPlant(fm, scenario.poses0, scenario.spec.measurement.ball_radius, scene=scenario.scene())
    f = int(fm.followers[follower])
    u = np.zeros((len(fm.names), 2))
    u[f] = v, omega
    n = int(round(duration / dt))
    poses = [plant.poses()[f]]
    for _ in range(n):
        plant.advance(u, dt)
        poses.append(plant.poses()[f])
    P = np.array(poses)
    d = np.diff(P, axis=0)
    th = np.unwrap(P[:, 2])
    turn = np.diff(th) / dt
    mid = th[:-1] + 0.5 * turn * dt  # the heading half-way through each step
    speed = (d[:, 0] * np.cos(mid) + d[:, 1] * np.sin(mid)) / dt
    t = (np.arange(n) + 0.5) * dt
    return t, speed, turn


def declared_mean(t: Array, step: float, tau: float) -> Array:
    """The declared lag's velocity after ``step`` from rest, averaged over each sample ``[t - dt/2, t + dt/2]`` (what
    :func:`mujoco_step_response` measures, a difference of poses): from the law's own model of the lag,
    ``int_0^t u_a = a step`` with :func:`visform.control.certified.lag_mean_k` (a midpoint value instead is off
    by up to ~1 % of the step for tau = 8 ms at dt = 4 ms)."""
    from visform.control.certified import lag_mean_k
    from visform.jit import batch

    t = np.asarray(t, float)
    dt = float(t[1] - t[0]) if t.size > 1 else 0.0
    integral = batch(lag_mean_k, 2)
    a1, _ = integral(np.maximum(t + 0.5 * dt, 0.0), tau)  # 0 before the step (a dead time shifts t below 0)
    a0, _ = integral(np.maximum(t - 0.5 * dt, 0.0), tau)
    return step * (a1 - a0) / dt


@dataclass(frozen=True)
class StepLog:
    """A step-response log: the commands ``(t_cmd, v_cmd, omega_cmd)`` (each held until the next) and the measured
    velocities ``(t, v, omega)`` (s, m/s, rad/s)."""

    t_cmd: Array
    v_cmd: Array
    omega_cmd: Array
    t: Array
    v: Array
    omega: Array


@dataclass(frozen=True)
class StepFit:
    """One step's first-order-plus-dead-time fit (V1) and its standard errors (scipy's covariance, scaled by the
    residual)."""

    channel: int  # 0: v, 1: omega
    step: float  # the command's jump
    gain: float
    dead_time: float  # s
    tau: float  # s
    rms: float  # the residual, per unit of the step
    se: tuple[float, float, float]  # standard errors of gain, dead time, tau
    dt: float = 0.0  # the log's sample period (median), s


CSV_COLUMNS = ("t", "v_cmd", "omega_cmd", "v", "omega")
SETTLE_S = 0.05  # the baseline before a step: the mean response over this long before it


def read_csv_log(path) -> StepLog:
    """A CSV log with the header ``t, v_cmd, omega_cmd, v, omega`` (s, the commands sent, the velocities measured),
    one row per sample."""
    import csv

    with open(path, newline="", encoding="utf-8") as f:
        rows = list(csv.DictReader(f))
    missing = [c for c in CSV_COLUMNS if not rows or c not in rows[0]]
    if missing:
        raise ValueError(f"{path}: a step log needs the columns {', '.join(CSV_COLUMNS)} "
                         f"(missing: {', '.join(missing)})")
    a = {c: np.array([float(r[c]) for r in rows]) for c in CSV_COLUMNS}
    return StepLog(a["t"], a["v_cmd"], a["omega_cmd"], a["t"], a["v"], a["omega"])


def fit_step(t: Array, y: Array, step: float, channel: int = 0) -> StepFit:
    """Fit (V1)'s step response ``y(t) = g step (1 - exp(-(t - d)/tau))`` (0 before ``d``; ``t`` from the step) by
    scipy's least squares."""
    t, y = np.asarray(t, float), np.asarray(y, float)
    span = float(t[-1])

    def model(tt, gain, delay, tau):
        return lag_response(tt, step, tau, gain, delay)

    p0 = (1.0, 0.0, max(span / 10, 1e-3))
    (gain, delay, tau), cov = curve_fit(model, t, y, p0=p0, bounds=([1e-3, 0.0, 1e-6], [10.0, span, 10 * span + 1]),
                                        maxfev=20000)
    se = np.sqrt(np.clip(np.diag(cov), 0, None)) if np.isfinite(cov).all() else np.full(3, np.inf)
    res = y - model(t, gain, delay, tau)
    return StepFit(channel, float(step), float(gain), float(delay), float(tau),
                   float(np.sqrt(np.mean(res**2)) / abs(step)), (float(se[0]), float(se[1]), float(se[2])),
                   float(np.median(np.diff(t))) if t.size > 1 else 0.0)


def step_fits(log: StepLog, min_step: float = 1e-6) -> list[StepFit]:
    """Every step of the log's commands (a change held for at least 5 samples of the response), per channel, fitted
    from the response's level just before it (the mean over :data:`SETTLE_S`)."""
    fits = []
    for c, (u, y) in enumerate(((log.v_cmd, log.v), (log.omega_cmd, log.omega))):
        u, y = np.asarray(u, float), np.asarray(y, float)
        changes = [i for i in range(1, len(u)) if abs(u[i] - u[i - 1]) > min_step]
        if abs(u[0]) > min_step:
            changes = [0, *changes]
        ends = [*changes[1:], len(u)]
        for i, e in zip(changes, ends, strict=True):
            t0 = log.t_cmd[i]
            t1 = log.t_cmd[e] if e < len(u) else math.inf
            seg = (log.t >= t0) & (log.t < t1)
            if seg.sum() < 5:
                continue
            before = (log.t < t0) & (log.t >= t0 - SETTLE_S)
            y0 = float(y[before].mean()) if before.any() else 0.0
            step = float(u[i] - (u[i - 1] if i > 0 else 0.0))
            fits.append(fit_step(log.t[seg] - t0, y[seg] - y0, step, c))
    return fits


def interval_of(fits: list[StepFit], sigmas: float = 3.0):
    """The interval model (:class:`visform.control.velocity_loop.VelocityLoop`): per channel the hull over the
    steps' fits, each widened by ``sigmas`` standard errors (which scale with the fit's residual) and by the
    model's own error: the relative residual times the gain and the time constant, half a sample period on the dead
    time (the dead time's kink makes the standard errors alone too small: measured on synthetic logs, the truth
    fell outside 3 of them once in about 18 logs). A channel without a step is the ideal loop. Gains kept > 0, dead
    times and time constants >= 0."""
    from visform.control.velocity_loop import VelocityLoop

    names = ("gain", "dead_time", "tau")
    ideal = {"gain": (1.0, 1.0), "dead_time": (0.0, 0.0), "tau": (0.0, 0.0)}
    per = {k: [ideal[k], ideal[k]] for k in names}  # [channel] intervals of each parameter
    for c in range(2):
        mine = [f for f in fits if f.channel == c]
        for k, name in enumerate(names):
            if mine:
                lo = min(getattr(f, name) - sigmas * f.se[k] - _model_error(f, k) for f in mine)
                hi = max(getattr(f, name) + sigmas * f.se[k] + _model_error(f, k) for f in mine)
                per[name][c] = (max(lo, 1e-3 if k == 0 else 0.0), hi)
    g, d, tau = per["gain"], per["dead_time"], per["tau"]
    return VelocityLoop(gain=(g[0], g[1]), dead_time=(d[0], d[1]), tau=(tau[0], tau[1]))


def _model_error(f: StepFit, k: int) -> float:
    """The widening of :func:`interval_of` beyond the standard errors, parameter ``k`` (gain, dead time, tau)."""
    return (f.rms * f.gain, 0.5 * f.dt, f.rms * f.tau)[k]


def largest_steps(scenario) -> tuple[float, float]:
    """The largest command step from rest the scenario's law sends in one frame, per channel: the speed limit
    (0.5 m/s, 1.5 rad/s where none is declared), or with a rate limit ``a_max T`` (``alpha_max T``), which a
    rate-limited law never exceeds: a staircase of such steps is what the plant sees, so those are the steps its
    velocity loop is identified and checked on (a larger step can saturate the motors, which the law never asks)."""
    lim, T = scenario.spec.limits, 1.0 / scenario.spec.sim.frame_rate_hz
    tops = [lim.v_max or 0.5, lim.omega_max or 1.5]
    for c, rate in enumerate((lim.a_max, lim.alpha_max)):
        if rate is not None:
            tops[c] = min(tops[c], rate * T)
    return tops[0], tops[1]


def mujoco_fits(scenario, follower: int = 0, shares=(0.25, 0.5, 1.0)) -> list[StepFit]:
    """The MuJoCo plant's step responses from rest (``shares`` of :func:`largest_steps`,
    :func:`mujoco_step_response`), fitted."""
    tops = largest_steps(scenario)
    fits = []
    for c, name in enumerate(("v", "omega")):
        for share in shares:
            step = share * tops[c]
            t, sp, tu = mujoco_step_response(scenario, follower, **{name: step})
            fits.append(fit_step(t, (sp, tu)[c], step, c))
    return fits


def loop_toml(loop, fits: list[StepFit], sigmas: float) -> str:
    """The ``[limits]`` table to paste, with the steps it comes from as comments."""
    rnd = lambda pair: [round(float(pair[0]), 4), round(float(pair[1]), 4)]  # noqa: E731
    lines = [f"# identified from {len(fits)} steps: the hull of the per-step fits, widened by {sigmas:g} standard "
             "errors and the fits' residuals"]
    for f in fits:
        lines.append(f"#   {'v' if f.channel == 0 else 'omega'} step {f.step:+.3g}: gain {f.gain:.3f}, dead time "
                     f"{1e3 * f.dead_time:.1f} ms, tau {1e3 * f.tau:.1f} ms, residual {100 * f.rms:.1f} % rms")
    table = (f"gain = [{rnd(loop.gain[0])}, {rnd(loop.gain[1])}], "
             f"dead_time_s = [{rnd(loop.dead_time[0])}, {rnd(loop.dead_time[1])}], "
             f"tau_s = [{rnd(loop.tau[0])}, {rnd(loop.tau[1])}]")
    return "\n".join([*lines, "[limits]", f"velocity_loop = {{ {table} }}", ""])


PLANT_TOLERANCE = 0.02  # largest departure from the declared model's envelope, as a fraction of the step


def envelope(t: Array, step: float, gain, dead_time, tau) -> tuple[Array, Array]:
    """The band of (V1)'s step responses from rest over every member of the intervals ``gain``, ``dead_time``,
    ``tau`` (each ``(lo, hi)``), averaged over each sample as :func:`declared_mean`: a step response from rest grows
    with the gain and falls with the dead time and the lag, so the band's edges are the two extreme members."""
    t = np.asarray(t, float)
    slow = gain[0] * declared_mean(t - dead_time[1], step, tau[1])
    fast = gain[1] * declared_mean(t - dead_time[0], step, tau[0])
    return np.minimum(slow, fast), np.maximum(slow, fast)


def plant_check(scenario, follower: int = 0) -> list[str]:
    """The MuJoCo plant against the velocity loop the scenario declares (``limits.velocity_lag_s`` or
    ``limits.velocity_loop``): step responses in ``v`` and ``omega`` (half of :func:`largest_steps`) from rest;
    where they leave the declared model's band of responses (:func:`envelope`), one line each (empty: none)."""
    lim = scenario.spec.limits
    key = "limits.velocity_loop" if lim.velocity_loop is not None else "limits.velocity_lag_s"
    g, d, tau = lim.loop().arrays()
    problems = []
    tops = largest_steps(scenario)
    for c, (name, step) in enumerate((("v", 0.5 * tops[0]), ("omega", 0.5 * tops[1]))):
        t, sp, tu = mujoco_step_response(scenario, follower, **{name: step})
        y = (sp, tu)[c]
        lo, hi = envelope(t, step, g[c], d[c], tau[c])
        worst = float(np.maximum(lo - y, y - hi).max() / abs(step))
        if worst > PLANT_TOLERANCE:
            fit = fit_step(t, y, step, c)
            problems.append(
                f"{key}: MuJoCo's {name} step response leaves the declared model (gain {g[c].tolist()}, dead time "
                f"{d[c].tolist()} s, tau {tau[c].tolist()} s) by up to {100 * worst:.0f} % of the step; its best fit: "
                f"tau = {fit.tau:.3g} s, gain {fit.gain:.3f}, dead time {1e3 * fit.dead_time:.0f} ms, residual "
                f"{100 * fit.rms:.0f} % rms (visform identify gives an interval model)")
    return problems


__all__ = ["CSV_COLUMNS", "LagFit", "StepFit", "StepLog", "declared_mean", "envelope", "fit_first_order_lag",
           "fit_step",
           "interval_of", "lag_response", "largest_steps", "loop_toml", "mujoco_fits", "mujoco_step_response",
           "plant_check", "read_csv_log", "step_fits"]
