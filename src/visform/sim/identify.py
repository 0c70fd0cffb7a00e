"""The velocity loop's interval model (V1)-(V1'), identified from step responses: the ``[limits] velocity_loop``
``visform identify`` prints (docs/certified.md, section 7).

:func:`fit_step` fits ``y(t) = g step (1 - exp(-(t - d) / tau))`` to one step (scipy's least squares);
:func:`step_fits` finds the steps of a log (CSV, a ROS 2 bag), :func:`mujoco_fits` steps the MuJoCo plant
(:func:`cruise_step`, extra ``mujoco``), :func:`interval_of` makes the interval and its disturbance, and
:func:`plant_check` tries the declared model on steps no fit saw.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, replace

import numpy as np
from scipy.optimize import curve_fit

from visform.geometry import Array


def lag_response(t: Array, step: float, tau: float, gain: float = 1.0, delay: float = 0.0) -> Array:
    """The fitting model: a first-order lag's response to ``step`` from rest with a gain and a dead time,
    ``gain step (1 - exp(-(t - delay)/tau))``, 0 before ``delay`` (``tau = 0``: the step itself)."""
    r = np.clip(np.asarray(t, float) - delay, 0.0, None)
    return gain * step * -np.expm1(-r / max(tau, 1e-12))


def mujoco_step_response(scenario, follower: int = 0, v: float = 0.0, omega: float = 0.0, duration: float = 1.0,
                         dt: float = 0.004, base: tuple[float, float] = (0.0, 0.0),
                         settle: float = 0.0) -> tuple[Array, Array, Array]:
    """The follower's chassis velocity ``(t, v, omega)`` after a step command ``(v, omega)``, every other robot at
    rest, on the MuJoCo plant of ``scenario`` (its start poses and ball): from rest, or with ``base`` held for
    ``settle`` s first (logged at ``t < 0``; the step then goes from ``base`` to ``base + (v, omega)`` at 0)."""
    from visform.sim.mujoco_plant import MujocoPlant

    fm = scenario.formation
    plant = MujocoPlant(fm, scenario.poses0, scenario.spec.measurement.ball_radius, scene=scenario.scene())
    f = int(fm.followers[follower])
    u = np.zeros((len(fm.names), 2))
    u[f] = base
    m, n = int(round(settle / dt)), int(round(duration / dt))
    poses = [plant.poses()[f].copy()]
    for i in range(m + n):
        if i == m:
            u[f] = base[0] + v, base[1] + omega
        plant.advance(u, dt)
        poses.append(plant.poses()[f].copy())
    P = np.array(poses)
    d = np.diff(P, axis=0)
    th = np.unwrap(P[:, 2])
    turn = np.diff(th) / dt
    mid = th[:-1] + 0.5 * turn * dt  # the heading half-way through each step
    speed = (d[:, 0] * np.cos(mid) + d[:, 1] * np.sin(mid)) / dt
    t = (np.arange(-m, n) + 0.5) * dt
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
    peak: float = 0.0  # the largest residual, in the response's units (m/s, rad/s): (V1')'s disturbance seen
    base: float = 0.0  # the command the step started from (a cruise; 0: from rest)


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
    if t.shape != y.shape or t.size < 5 or not np.isfinite(t).all() or not np.isfinite(y).all():
        raise ValueError("a step response needs t and y of the same length (at least 5 finite samples)")
    if step == 0:
        raise ValueError("the step must be nonzero")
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
                   float(np.median(np.diff(t))) if t.size > 1 else 0.0, float(np.abs(res).max()))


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


DISTURBANCE_MARGIN = 1.5  # (V1')'s disturbance: this times the largest residual of the steps' own fits


def interval_of(fits: list[StepFit], sigmas: float = 3.0):
    """The interval model (:class:`visform.control.velocity_loop.VelocityLoop`): per channel the hull over the
    steps' fits, each widened by ``sigmas`` standard errors (which scale with the fit's residual) and by the
    model's own error: the relative residual times the gain and the time constant, half a sample period on the dead
    time (the dead time's kink makes the standard errors alone too small: measured on synthetic logs, the truth
    fell outside 3 of them once in about 18 logs). A channel without a step is the ideal loop. Gains kept > 0, dead
    times and time constants >= 0.

    (V1')'s disturbance: each step's response is its own fit's member (inside the hull) plus its residual, so
    ``delta`` is the largest residual of the channel's fits (absolute: a plant's chatter does not scale with the
    step), times :data:`DISTURBANCE_MARGIN` for inputs the log does not hold (:func:`plant_check` tries held-out
    steps)."""
    from visform.control.velocity_loop import VelocityLoop

    names = ("gain", "dead_time", "tau")
    ideal = {"gain": (1.0, 1.0), "dead_time": (0.0, 0.0), "tau": (0.0, 0.0)}
    per = {k: [ideal[k], ideal[k]] for k in names}  # [channel] intervals of each parameter
    delta = [0.0, 0.0]
    for c in range(2):
        mine = [f for f in fits if f.channel == c]
        delta[c] = DISTURBANCE_MARGIN * max((f.peak for f in mine), default=0.0)
        for k, name in enumerate(names):
            if mine:
                lo = min(getattr(f, name) - sigmas * _se(f, k) - _model_error(f, k) for f in mine)
                hi = max(getattr(f, name) + sigmas * _se(f, k) + _model_error(f, k) for f in mine)
                per[name][c] = (max(lo, 1e-3 if k == 0 else 0.0), hi)
    g, d, tau = per["gain"], per["dead_time"], per["tau"]
    return VelocityLoop(gain=(g[0], g[1]), dead_time=(d[0], d[1]), tau=(tau[0], tau[1]),
                        disturbance=(delta[0], delta[1]))


def _se(f: StepFit, k: int) -> float:
    """A fit's standard error of parameter ``k``, at most a third of: a tenth of the gain, a sample period of dead
    time, the larger of the time constant and a sample period (three of them, the default ``sigmas``, that much): a
    step whose lag is below a sample (a reversal through zero
    on MuJoCo) leaves the dead time and the lag unidentifiable apart, and scipy's covariance then says hundreds of
    seconds."""
    cap = (0.1 * f.gain, f.dt, max(f.tau, f.dt))[k] / 3.0
    return min(f.se[k], cap) if math.isfinite(f.se[k]) else cap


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


#: the steps :func:`mujoco_fits` fits: (share of :func:`largest_steps`, cruise as a share of the speed limit); from a
#: cruise the loop is faster than from rest (no breakaway dead time) and overshoots, so both are in the hull
FITTED = ((0.25, 0.0), (0.5, 0.0), (1.0, 0.0), (1.0, 0.5), (-1.0, 0.5))
CRUISE_SETTLE_S = 0.5  # a cruise is held this long before its step (MuJoCo's loop settles in about 0.1 s)


def cruise_step(scenario, follower: int, c: int, share: float,
                cruise: float) -> tuple[Array, Array, float, float, Array]:
    """One step of channel ``c`` on the MuJoCo plant (:func:`mujoco_step_response`): ``share`` of
    :func:`largest_steps` from a cruise at ``cruise`` of the speed limit (0: from rest): ``(t, y, step, u0, before)``,
    ``t`` from the step, ``y`` the channel's velocity after it, ``u0`` the cruise's command, ``before`` the velocity
    over the :data:`SETTLE_S` before the step (empty from rest)."""
    lim = scenario.spec.limits
    step = share * largest_steps(scenario)[c]
    base = [0.0, 0.0]
    base[c] = cruise * ((lim.v_max or 0.5), (lim.omega_max or 1.5))[c]
    t, sp, tu = mujoco_step_response(scenario, follower, **{("v", "omega")[c]: step}, base=(base[0], base[1]),
                                     settle=CRUISE_SETTLE_S if cruise else 0.0)
    after = t >= 0
    return t[after], (sp, tu)[c][after], step, base[c], (sp, tu)[c][(t < 0) & (t >= -SETTLE_S)]


def mujoco_fits(scenario, follower: int = 0, steps=FITTED) -> list[StepFit]:
    """The MuJoCo plant's step responses (``steps``: :data:`FITTED`, :func:`cruise_step`), fitted from the level
    before each step (the mean over :data:`SETTLE_S`)."""
    fits = []
    for c in range(2):
        for share, cruise in steps:
            t, y, step, u0, before = cruise_step(scenario, follower, c, share, cruise)
            fit = fit_step(t, y - (float(before.mean()) if before.size else 0.0), step, c)
            fits.append(replace(fit, base=u0))
    return fits


def _ceil2(x: float) -> float:
    """``x`` rounded up to two significant digits (a printed disturbance is never below the identified one)."""
    if not x > 0:
        return 0.0
    e = math.floor(math.log10(x)) - 1
    return float(f"{math.ceil(x / 10.0**e) * 10.0**e:.2g}")


def loop_toml(loop, fits: list[StepFit], sigmas: float) -> str:
    """The ``[limits]`` table to paste, with the steps it comes from as comments."""
    rnd = lambda pair: [round(float(pair[0]), 4), round(float(pair[1]), 4)]  # noqa: E731
    lines = [f"# identified from {len(fits)} steps: the hull of the per-step fits, widened by {sigmas:g} standard "
             f"errors and the fits' residuals; disturbance {DISTURBANCE_MARGIN:g} x the largest residual"]
    for f in fits:
        start = f" from {f.base:g}" if f.base else ""
        lines.append(f"#   {'v' if f.channel == 0 else 'omega'} step {f.step:+.3g}{start}: gain {f.gain:.3f}, "
                     f"dead time {1e3 * f.dead_time:.1f} ms, tau {1e3 * f.tau:.1f} ms, residual {100 * f.rms:.1f} "
                     f"% rms, largest {f.peak:.2g}")
    table = (f"gain = [{rnd(loop.gain[0])}, {rnd(loop.gain[1])}], "
             f"dead_time_s = [{rnd(loop.dead_time[0])}, {rnd(loop.dead_time[1])}], "
             f"tau_s = [{rnd(loop.tau[0])}, {rnd(loop.tau[1])}], "
             f"disturbance = [{_ceil2(loop.disturbance[0])}, {_ceil2(loop.disturbance[1])}]")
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


HELD_OUT = ((0.75, 0.0), (-0.75, 0.75), (0.5, 0.25))  # plant_check's steps, none of FITTED (as FITTED's pairs)


def plant_check(scenario, follower: int = 0) -> list[str]:
    """The MuJoCo plant against the velocity loop the scenario declares (``limits.velocity_lag_s`` or
    ``limits.velocity_loop``) on steps :func:`mujoco_fits` does not fit (:data:`HELD_OUT`): from rest, 3/4 of
    :func:`largest_steps`, and the whole of it from a cruise at half the speed limit (measured from the level
    the cruise is reached). Where a response leaves the declared model's band of responses (:func:`envelope`, from
    the cruise the members' levels ``g u0`` added, widened by (V1')'s disturbance) by more than
    :data:`PLANT_TOLERANCE` of the step, one line each (empty: none)."""
    lim = scenario.spec.limits
    key = "limits.velocity_loop" if lim.velocity_loop is not None else "limits.velocity_lag_s"
    loop = lim.loop()
    g, d, tau = loop.arrays()
    problems = []
    for c, name in enumerate(("v", "omega")):
        for share, cruise in HELD_OUT:
            t, y, step, u0, _ = cruise_step(scenario, follower, c, share, cruise)
            # a member from the cruise: g u0 plus its step response; the band over the gains, and (V1')'s
            # disturbance
            lo, hi = envelope(t, step, g[c], d[c], tau[c])
            lo, hi = lo + min(g[c, 0] * u0, g[c, 1] * u0), hi + max(g[c, 0] * u0, g[c, 1] * u0)
            widen = loop.disturbance[c]
            worst = float(np.maximum(lo - widen - y, y - hi - widen).max() / abs(step))
            if worst > PLANT_TOLERANCE:
                fit = fit_step(t, y - (g[c].mean() * u0), step, c)
                where = f"from a cruise at {u0:g}" if cruise else "from rest"
                problems.append(
                    f"{key}: MuJoCo's {name} step response ({step:+.3g} {where}) leaves the declared model (gain "
                    f"{g[c].tolist()}, dead time {d[c].tolist()} s, tau {tau[c].tolist()} s, disturbance "
                    f"{loop.disturbance[c]:g}) by up to {100 * worst:.0f} % of the step; its best fit: tau = "
                    f"{fit.tau:.3g} s, gain {fit.gain:.3f}, dead time {1e3 * fit.dead_time:.0f} ms, residual "
                    f"{100 * fit.rms:.0f} % rms (visform identify gives an interval model)")
    return problems


__all__ = ["CSV_COLUMNS", "StepFit", "StepLog", "declared_mean", "envelope", "fit_step",
           "cruise_step", "interval_of", "lag_response", "largest_steps", "loop_toml", "mujoco_fits",
           "mujoco_step_response",
           "plant_check", "read_csv_log", "step_fits"]
