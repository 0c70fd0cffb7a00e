"""Continuous-time simulation of a whole formation with a stiff-capable scipy integrator.

The state is every robot's pose and every follower's ``lam_hat``; the right-hand side
(:func:`rhs_k`, compiled) is (1) for the robots with each follower's law
(:func:`visform.control.loop.continuous_law_k`: the paper's (25)-(27) or the IBVS baseline,
within the speed limits) on the true feature of its leader's ball. Forward Euler is not an
option: near the end of the funnel the loop gain is about ``K2 J^2``, thousands per second for
Fig. 5 (docs/errata.md section 8), so the default is LSODA, which switches to BDF when the problem
turns stiff.
"""

from __future__ import annotations

import math
import time
import warnings
from collections.abc import Callable

import numpy as np
from numpy.typing import ArrayLike
from scipy import integrate

from visform.camera import feature_k
from visform.control.loop import LAWS, continuous_law_k, law_funnel
from visform.control.ppc import project_lam_hat
from visform.formation import Formation
from visform.geometry import Array, relative_k, unicycle_rhs_k
from visform.jit import kernel
from visform.results import SimulationResult

METHODS = ("LSODA", "Radau", "BDF", "RK45", "DOP853")
MAX_STEPS_PER_SECOND = 200_000  # of simulated time, for scipy's OdeSolver classes (LSODA: odeint's mxstep)

Progress = Callable[[float], None]


def output_times(duration: float, output_rate_hz: float) -> Array:
    """Output sample times ``0, 1/rate, ...`` up to and including ``duration`` (to 1e-9 s)."""
    n = int(np.floor(duration * output_rate_hz + 1e-9))
    t = np.arange(n + 1) / output_rate_hz
    if duration - t[-1] > 1e-9:
        t = np.append(t, duration)
    return t


@kernel
def rhs_k(prm, h, fol, lead, u, t: float, y, dy) -> None:
    """``y' = F(t, y)`` for ``y = [poses (N*3), lam_hat (F)]``; ``u`` (N, 2) holds the driven robots' commands
    (the followers' are written into it)."""
    n = u.shape[0]
    for j in range(fol.shape[0]):
        a, f = lead[j], fol[j]
        th = y[3 * f + 2]
        x, yl = relative_k(y[3 * a], y[3 * a + 1], y[3 * f], y[3 * f + 1], math.cos(th), math.sin(th))
        p, q = feature_k(x, yl, h[j])
        u[f, 0], u[f, 1], dy[3 * n + j], _ = continuous_law_k(prm[j], p, q, t, y[3 * n + j])
    for i in range(n):
        dy[3 * i], dy[3 * i + 1], dy[3 * i + 2] = unicycle_rhs_k(y[3 * i + 2], u[i, 0], u[i, 1])


@kernel
def commands_k(prm, t, s, lam_hat, out) -> None:
    """:func:`continuous_law_k` on output samples: s (T, F, 2), lam_hat (T, F) -> out (T, F, 3) (v, omega, clamped)."""
    for i in range(t.shape[0]):
        for j in range(prm.shape[0]):
            v, w, _, c = continuous_law_k(prm[j], s[i, j, 0], s[i, j, 1], t[i], lam_hat[i, j])
            out[i, j, 0], out[i, j, 1], out[i, j, 2] = v, w, 1.0 if c else 0.0


def formation_rhs(formation: Formation, driven_velocity: ArrayLike) -> Callable[[float, Array], Array]:
    """``y' = F(t, y)`` of :func:`rhs_k` for the formation; ``driven_velocity`` (R, 2) constant between breakpoints."""
    n = len(formation.names)
    fol = formation.followers.astype(np.int64)
    lead = formation.leaders_of_followers.astype(np.int64)
    prm = np.asarray(formation.params).view(np.ndarray)
    h = np.ascontiguousarray(formation.height, float)
    u = np.zeros((n, 2))
    u[formation.driven] = np.asarray(driven_velocity, float).reshape(-1, 2)

    def rhs(t: float, y: Array) -> Array:
        dy = np.empty_like(y)
        rhs_k(prm, h, fol, lead, u, t, y, dy)
        return dy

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
    with np.errstate(all="ignore"):
        for a, b in zip(edges[:-1], edges[1:], strict=False):
            rhs = formation_rhs(formation, formation.driven_velocity(0.5 * (a + b)))
            if method == "LSODA":
                y, k, counts = _lsoda_segment(rhs, a, b, y, t_out, Y, k, rtol, atol)
            else:
                y, k, counts = _solver_segment(getattr(integrate, method), rhs, a, b, y, t_out, Y, k, rtol, atol)
            nfev, njev, nsteps = nfev + counts[0], njev + counts[1], nsteps + counts[2]
            if progress is not None:
                progress(b / duration)
    Y[k:] = y
    wall = time.perf_counter() - wall0
    poses = Y[:, : 3 * n].reshape(len(t_out), n, 3)
    info = {"mode": "continuous", "method": method, "rtol": rtol, "atol": atol,
            "nfev": int(nfev), "njev": int(njev), "steps": int(nsteps), "wall_s": wall}
    return evaluate(formation, t_out, poses, Y[:, 3 * n :], name=name, info=info)


def _lsoda_segment(rhs, a: float, b: float, y: Array, t_out: Array, Y: Array, k: int, rtol: float, atol: float):
    """LSODA (ODEPACK, through ``scipy.integrate.odeint``: its step loop in Fortran) from a to b, the output
    samples inside written into Y from row k; returns ``(y(b), next row, (nfev, njev, steps))``."""
    idx = np.flatnonzero((t_out > a + 1e-12) & (t_out <= b + 1e-12))
    ts = np.concatenate([[a], t_out[idx]] + ([[b]] if not len(idx) or abs(t_out[idx[-1]] - b) > 1e-12 else []))
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", integrate.ODEintWarning)  # the failure is raised below, with its time
        sol, info = integrate.odeint(rhs, y, ts, rtol=rtol, atol=atol, tfirst=True, full_output=True, mxstep=20000)
    if info["message"] != "Integration successful.":
        tc = np.asarray(info["tcur"], float)
        tc = tc[(tc >= a) & (tc <= b)]  # the entries after the failure are not set
        reached = float(tc.max()) if tc.size else a
        raise RuntimeError(f"integrator LSODA failed at t = {reached:.6g} s: {info['message']}")
    Y[idx] = sol[1:1 + len(idx)]
    return sol[-1], (idx[-1] + 1 if len(idx) else k), (int(info["nfe"][-1]), int(info["nje"][-1]),
                                                         int(info["nst"][-1]))


def _solver_segment(Solver, rhs, a: float, b: float, y: Array, t_out: Array, Y: Array, k: int, rtol: float,
                    atol: float):
    """One of scipy's ``OdeSolver`` classes (Radau, BDF, RK45, DOP853) from a to b, as :func:`_lsoda_segment`."""
    solver = Solver(rhs, a, y, b, rtol=rtol, atol=atol)
    steps = 0
    budget = MAX_STEPS_PER_SECOND * max(b - a, 1.0)
    while solver.status == "running":
        msg = solver.step()
        if solver.status == "failed":
            raise RuntimeError(f"integrator {Solver.__name__} failed at t = {solver.t:.6g} s: {msg}")
        steps += 1
        if steps > budget:  # as odeint's mxstep: a stalled stiff run says so instead of running for hours
            raise RuntimeError(f"integrator {Solver.__name__} failed at t = {solver.t:.6g} s: more than "
                               f"{budget:.0f} steps (the closed loop stalls: steps of {solver.step_size:.3g} s)")
        hi = np.searchsorted(t_out, solver.t, side="right")
        if hi > k:
            Y[k:hi] = solver.dense_output()(t_out[k:hi]).T
            k = hi
    return solver.y, k, (solver.nfev, getattr(solver, "njev", 0), steps)


def evaluate(
    formation: Formation, t: Array, poses: Array, lam_hat: Array, *, name: str, info: dict
) -> SimulationResult:
    """Recompute, on output samples, the commands and diagnostics the law gave in continuous time."""
    rel, s = formation.observe(poses)
    prm = np.asarray(formation.params).view(np.ndarray)
    out = np.empty(s.shape[:-1] + (3,))
    with np.errstate(all="ignore"):
        commands_k(prm, t, np.ascontiguousarray(s), np.ascontiguousarray(lam_hat), out)
    n = len(formation.names)
    v = np.empty((len(t), n))
    omega = np.empty((len(t), n))
    u = np.stack([formation.driven_velocity(ti) for ti in t]) if len(formation.driven) else np.zeros((len(t), 0, 2))
    v[:, formation.driven], omega[:, formation.driven] = u[..., 0], u[..., 1]
    v[:, formation.followers], omega[:, formation.followers] = out[..., 0], out[..., 1]
    lower, upper = law_funnel(prm, t[:, None])

    return SimulationResult(
        name=name, formation=formation, t=t, poses=poses, rel=rel, s=s, e=s - formation.params.s_star,
        lower=lower, upper=upper, lam_hat=project_lam_hat(formation.params, lam_hat), v=v, omega=omega,
        clamped=out[..., 2] > 0, info=info, laws=tuple(LAWS[i] for i in prm["law"]), loop=prm,
    )
