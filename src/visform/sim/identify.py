"""The velocity loop's response, identified from a step: the ``[limits] velocity_lag_s`` the certified law
declares (docs/certified.md, section 6).

:func:`fit_first_order_lag` fits ``y(t) = y_inf (1 - exp(-(t - t0) / tau))`` to a logged step response (scipy's
least squares); :func:`mujoco_step_response` logs one from the MuJoCo plant (extra ``mujoco``): a follower of a
scenario given a step in ``v`` or ``omega`` from rest, its chassis velocity measured from its poses.
"""

from __future__ import annotations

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
    a1, _ = integral(t + 0.5 * dt, tau)
    a0, _ = integral(t - 0.5 * dt, tau)
    return step * (a1 - a0) / dt


PLANT_TOLERANCE = 0.02  # largest departure from the declared lag, as a fraction of the step, the check accepts


def plant_check(scenario, follower: int = 0) -> list[str]:
    """The MuJoCo plant against the velocity loop the scenario declares (``limits.velocity_lag_s``): step responses
    in ``v`` and ``omega`` (half the limits, which it needs) from rest; what breaks the declared first-order lag, one
    line each (empty: none). The certified law has no allowance for a velocity loop other than the declared one."""
    lim = scenario.spec.limits
    tau = lim.velocity_lag_s
    problems = []
    for c, (name, step) in enumerate((("v", 0.5 * lim.v_max), ("omega", 0.5 * lim.omega_max))):
        t, sp, tu = mujoco_step_response(scenario, follower, **{name: step})
        y = (sp, tu)[c]
        declared = declared_mean(t, step, tau[c])
        worst = float(np.abs(y - declared).max() / abs(step))
        if worst > PLANT_TOLERANCE:
            fit = fit_first_order_lag(t, y, step)
            problems.append(
                f"limits.velocity_lag_s: MuJoCo's {name} step response departs from the declared lag "
                f"(tau = {tau[c]:g} s) by up to {100 * worst:.0f} % of the step; its best first-order fit: "
                f"tau = {fit.tau:.3g} s, gain {fit.gain:.3f}, dead time {1e3 * fit.delay:.0f} ms, residual "
                f"{100 * fit.rms / abs(step):.0f} % rms")
    return problems


__all__ = ["LagFit", "declared_mean", "fit_first_order_lag", "lag_response", "mujoco_step_response", "plant_check"]
