"""Continuous-time simulation of a whole formation with a stiff-capable scipy integrator.

The state is every robot's pose and every follower's ``lam_hat``; the right-hand
side is (1) for the robots with the law (25)-(27) evaluated, vectorized over all
followers at once, on the true feature of each leader's ball. Forward Euler is not
an option: near the end of the funnel the loop gain is about ``K2 J^2``, thousands
per second for Fig. 5 (NOTES.md section 3), so the default is LSODA, which switches
to BDF when the problem turns stiff.
"""

from __future__ import annotations

import time
from collections.abc import Callable

import numpy as np
from numpy.typing import ArrayLike
from scipy import integrate

from visform.control.ppc import ppc_law, project_lam_hat
from visform.formation import Formation
from visform.geometry import Array, unicycle_rhs
from visform.results import SimulationResult

METHODS = ("LSODA", "Radau", "BDF", "RK45", "DOP853")

Progress = Callable[[float], None]


def output_times(duration: float, output_rate_hz: float) -> Array:
    """Output sample times ``0, 1/rate, ...`` up to and including ``duration`` (to 1e-9 s)."""
    n = int(np.floor(duration * output_rate_hz + 1e-9))
    t = np.arange(n + 1) / output_rate_hz
    if duration - t[-1] > 1e-9:
        t = np.append(t, duration)
    return t


def formation_rhs(formation: Formation, driven_velocity: ArrayLike) -> Callable[[float, Array], Array]:
    """``y' = F(t, y)`` for ``y = [poses (N*3), lam_hat (F)]``, vectorized over followers.

    ``driven_velocity`` (R, 2) is the driven robots' command, constant between breakpoints.
    """
    n = len(formation.names)
    fol = formation.followers
    params = formation.params
    v = np.zeros(n)
    omega = np.zeros(n)
    u = np.asarray(driven_velocity, float).reshape(-1, 2)
    v[formation.driven], omega[formation.driven] = u[:, 0], u[:, 1]

    def rhs(t: float, y: Array) -> Array:
        poses = y[: 3 * n].reshape(n, 3)
        _, s = formation.observe(poses)
        out = ppc_law(params, s, t, y[3 * n :])
        v[fol], omega[fol] = out.v, out.omega
        return np.concatenate([unicycle_rhs(poses, v, omega).ravel(), out.lam_hat_rate])

    return rhs


def simulate_continuous(
    formation: Formation,
    poses0: ArrayLike,
    lam_hat0: ArrayLike,
    duration: float,
    *,
    output_rate_hz: float = 100.0,
    method: str = "LSODA",
    rtol: float = 1e-7,
    atol: float = 1e-9,
    name: str = "",
    progress: Progress | None = None,
) -> SimulationResult:
    """Integrate the closed loop from ``poses0`` (N, 3), ``lam_hat0`` (F,) over ``[0, duration]``.

    The integrator restarts at every jump of a driven robot's velocity profile.
    ``progress`` is called with the fraction of simulated time done.
    """
    if method not in METHODS:
        raise ValueError(f"method must be one of {METHODS}, got {method!r}")
    n = len(formation.names)
    poses0 = np.asarray(poses0, float).reshape(n, 3)
    lam0 = project_lam_hat(formation.params, lam_hat0)
    y = np.concatenate([poses0.ravel(), lam0])
    t_out = output_times(duration, output_rate_hz)
    Y = np.empty((len(t_out), y.size))
    Y[0] = y
    k = 1
    nfev = njev = nsteps = 0
    wall0 = time.perf_counter()
    edges = np.concatenate([[0.0], formation.breakpoints(duration), [duration]])
    Solver = getattr(integrate, method)
    for a, b in zip(edges[:-1], edges[1:]):
        rhs = formation_rhs(formation, formation.driven_velocity(0.5 * (a + b)))
        solver = Solver(rhs, a, y, b, rtol=rtol, atol=atol)
        while solver.status == "running":
            msg = solver.step()
            if solver.status == "failed":
                raise RuntimeError(f"integrator {method} failed at t = {solver.t:.6g} s: {msg}")
            nsteps += 1
            hi = np.searchsorted(t_out, solver.t, side="right")
            if hi > k:
                Y[k:hi] = solver.dense_output()(t_out[k:hi]).T
                k = hi
            if progress is not None:
                progress(solver.t / duration)
        y = solver.y
        nfev += solver.nfev
        njev += getattr(solver, "njev", 0)
    Y[k:] = y
    wall = time.perf_counter() - wall0
    poses = Y[:, : 3 * n].reshape(len(t_out), n, 3)
    info = {"mode": "continuous", "method": method, "rtol": rtol, "atol": atol,
            "nfev": int(nfev), "njev": int(njev), "steps": int(nsteps), "wall_s": wall}
    return evaluate(formation, t_out, poses, Y[:, 3 * n :], name=name, info=info)


def evaluate(
    formation: Formation, t: Array, poses: Array, lam_hat: Array, *, name: str, info: dict
) -> SimulationResult:
    """Recompute, on output samples, the commands and diagnostics the law gave in continuous time."""
    rel, s = formation.observe(poses)
    out = ppc_law(formation.params, s, t[:, None], lam_hat)
    n = len(formation.names)
    v = np.empty((len(t), n))
    omega = np.empty((len(t), n))
    u = np.stack([formation.driven_velocity(ti) for ti in t]) if len(formation.driven) else np.zeros((len(t), 0, 2))
    v[:, formation.driven], omega[:, formation.driven] = u[..., 0], u[..., 1]
    v[:, formation.followers], omega[:, formation.followers] = out.v, out.omega
    d = out.diag
    return SimulationResult(
        name=name, formation=formation, t=t, poses=poses, rel=rel, s=s, e=d.e,
        lower=d.lower, upper=d.upper, lam_hat=d.lam_hat, v=v, omega=omega,
        clamped=d.clamped, info=info,
    )
