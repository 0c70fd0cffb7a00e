"""The adaptive prescribed-performance IBVS law of the paper, eqs. (20)-(27).

:func:`ppc_k` is the law for one follower, a scalar kernel (:mod:`visform.jit`) on the
follower's :data:`~visform.control.records.PARAMS` record; the per-frame controller
(:mod:`visform.control.loop`), the continuous simulator's right-hand side and the batch-first
:func:`ppc_law` all call it.

Edges, handled in the law itself so a robot gets the same behaviour:

* a non-finite measurement or time, or a measurement outside the image: the command is (0, 0), the adaptation
  rate 0, and ``valid`` is False in the diagnostics (the robot loop treats it as a lost ball); a negative time
  is taken as 0, where the funnel starts;
* ``xi`` outside the open funnel ``(-C_lo, C_hi)``, where (22) is a log of a negative number: ``xi`` is clamped
  to a point ``XI_MARGIN (C_lo + C_hi)`` inside the edge, so eps and J are large but finite, ``clamped`` set;
* ``|q|`` below ``Q_MIN`` (G singular, det G = -q^2): q is replaced by ``sgn(h) Q_MIN`` in G^-1 and g;
* ``lam_hat`` is used projected onto ``1/h_max <= sgn(h) lam_hat <= 1/h_min``.

The projection of (27) switches the adaptation off exactly at the bound: the closed loop's right-hand side is
discontinuous, and a stiff integrator stalls (steps of 1e-8 s) while lam_hat sits on the bound, as in Fig. 5. The
law scales an outward rate by ``dist / layer`` within a boundary layer of width
``PROJECTION_LAYER (1/h_min - 1/h_max)`` inside the bound: a Lipschitz projection (docs/errata.md) that keeps
lam_hat in the set and the proof's term ``(gamma eps^T J g v - lam_hat') lam_tilde <= 0`` whenever
the true ``|1/h|`` lies outside that thin layer. ``PROJECTION_LAYER = 0`` gives (27).
"""

from __future__ import annotations

import math
from typing import NamedTuple

import numpy as np
from numpy.typing import ArrayLike

from visform import funnel
from visform.camera import guard_q_k, solve_k
from visform.control.records import LOOP_DEFAULTS, PARAMS, Law, OnLost
from visform.geometry import Array
from visform.jit import kernel, prange

XI_MARGIN = 1e-9
PROJECTION_LAYER = 1e-4


@kernel
def clip_k(x: float, lo: float, hi: float) -> float:
    """``x`` limited to ``[lo, hi]`` (NaN stays NaN)."""
    return lo if x < lo else (hi if x > hi else x)


@kernel
def project_k(prm, lam_hat: float) -> float:
    """Projection set of (27): ``1/h_max <= sgn(h) lam_hat <= 1/h_min`` (a non-finite estimate -> 1/h_max)."""
    hs = prm["h_sign"]
    a = hs * lam_hat
    a = clip_k(a, prm["lam_lo"], prm["lam_hi"]) if math.isfinite(a) else prm["lam_lo"]
    return hs * a


@kernel
def in_image_k(prm, s0: float, s1: float) -> bool:
    """A measurement inside the image, ``-C_lo <= s - s* <= C_hi`` (18)-(19); False for NaN."""
    e0 = s0 - prm["s_star"][0]
    e1 = s1 - prm["s_star"][1]
    return -prm["C_lo"][0] <= e0 <= prm["C_hi"][0] and -prm["C_lo"][1] <= e1 <= prm["C_hi"][1]


@kernel
def decay_k(prm, t: float) -> tuple[float, float]:
    """The decay factors ``e^{-l_k t}`` of (17) and (S1) per coordinate (one exponential when l is the same)."""
    d0 = math.exp(-prm["decay"][0] * t)
    return d0, (d0 if prm["decay"][1] == prm["decay"][0] else math.exp(-prm["decay"][1] * t))


@kernel
def horizon_clip_k(prm, lower_q: float, upper_q: float) -> tuple[float, float]:
    """The horizon-safe funnel (docs/errata.md, 7): the side of q's funnel that faces the horizon line
    q = 0 (the upper side when h < 0, the lower when h > 0) bounded by ``|q*| - m``, so that
    ``sgn(h) q`` stays positive and G(s) invertible. A no-op with ``hor_bound = inf`` (the paper's funnel)."""
    b = prm["hor_bound"]
    if prm["h_sign"] < 0:
        return lower_q, min(upper_q, b)
    return max(lower_q, -b), upper_q


@kernel
def law_bounds_k(prm, d0: float, d1: float) -> tuple[float, float, float, float]:
    """The paper law's funnel at decay factors ``d0, d1``: (16)-(19) with (17), the horizon side of q
    bounded (:func:`horizon_clip_k`): ``(lower_p, lower_q, upper_p, upper_q)``."""
    lo0, hi0 = funnel.bounds_k(funnel.rho_d(d0, prm["rho_floor"][0]), prm["C_lo"][0], prm["C_hi"][0])
    lo1, hi1 = funnel.bounds_k(funnel.rho_d(d1, prm["rho_floor"][1]), prm["C_lo"][1], prm["C_hi"][1])
    lo1, hi1 = horizon_clip_k(prm, lo1, hi1)
    return lo0, lo1, hi0, hi1


@kernel
def funnel_at_k(prm, t: float) -> tuple[float, float, float, float, float, float, float, float]:
    """The part of (25)-(27) that depends on the record and the time alone: ``rho`` of (17) per coordinate,
    the funnel (16) with the horizon bound (:func:`law_bounds_k`) and the transformation's offsets (0 for
    the paper's, ``ln(L/U)`` for the centered one): ``(rho0, rho1, lo0, lo1, hi0, hi1, off0, off1)``."""
    d0, d1 = decay_k(prm, t)
    lo0, lo1, hi0, hi1 = law_bounds_k(prm, d0, d1)
    off0 = math.log(-lo0 / hi0) if prm["centered"] else 0.0
    off1 = math.log(-lo1 / hi1) if prm["centered"] else 0.0
    return (funnel.rho_d(d0, prm["rho_floor"][0]), funnel.rho_d(d1, prm["rho_floor"][1]), lo0, lo1, hi0, hi1,
            off0, off1)


@kernel
def clamped_k(e: float, lower: float, upper: float) -> tuple[float, bool]:
    """The error clamped ``XI_MARGIN (L + U)`` inside the open funnel ``lower < e < upper``: ``(e_c, clamped)``."""
    L = -lower
    m = XI_MARGIN * (L + upper)
    c = clip_k(e, m - L, upper - m)
    return c, c != e


@kernel(inline=True)
def command_from_eps_k(prm, s0: float, s1: float, lam_hat: float, c0: float, c1: float, eps0: float, eps1: float,
                       lo0: float, lo1: float, hi0: float, hi1: float):
    """(25)-(27) from the transformed errors ``eps`` (22) at the clamped errors ``c``: ``(v, omega, rate, J0, J1,
    lam)`` with J of (22) (corrected, docs/errata.md section 1), ``[vbar, wbar] = -G^-1 (J^-1 K1 + K2 J) eps`` (26),
    ``v = vbar / lam_hat`` (25) and ``lam_hat' = gamma eps^T J g v`` (27), ``g = [pq, q^2]``, scaled down in
    the projection's boundary layer."""
    J0 = funnel.jacobian_k(c0, 1.0, -lo0, hi0)
    J1 = funnel.jacobian_k(c1, 1.0, -lo1, hi1)
    u0 = -(prm["k1"][0] / J0 + prm["k2"][0] * J0) * eps0  # (J^-1 K1 + K2 J) eps, J diagonal
    u1 = -(prm["k1"][1] / J1 + prm["k2"][1] * J1) * eps1
    hs = prm["h_sign"]
    vbar, wbar = solve_k(s0, s1, u0, u1, hs)  # a visible ball has q of the sign of h
    q = guard_q_k(s1, hs)  # as inside solve_k, for g = [pq, q^2]
    lam = project_k(prm, lam_hat)
    v = vbar / lam
    rate = prm["gamma"] * (eps0 * J0 * (s0 * q) + eps1 * J1 * q * q) * v  # gamma eps^T J g v
    a = hs * lam
    # distance to the bound the rate pushes towards, in units of the boundary layer
    dist = a - prm["lam_lo"] if hs * rate < 0 else prm["lam_hi"] - a
    if PROJECTION_LAYER > 0:
        scale = clip_k(dist / (PROJECTION_LAYER * (prm["lam_hi"] - prm["lam_lo"])), 0.0, 1.0)
    else:
        scale = 1.0 if dist > 0 else 0.0
    return v, wbar, rate * scale, J0, J1, lam


class LawResult(NamedTuple):
    """What :func:`ppc_k` computed for one follower, pairs per image coordinate (numba lowers it as a tuple)."""

    v: float  # the command (25)
    omega: float
    rate: float  # lam_hat' of (27), after the projection
    clamped: bool  # xi was outside the funnel
    valid: bool  # the measurement was finite and in the image, the time finite
    e: tuple[float, float]  # the image error (15)
    xi: tuple[float, float]  # e / rho, before clamping
    eps: tuple[float, float]  # the transformed error (22)
    J: tuple[float, float]  # d eps / d e
    rho: tuple[float, float]  # the performance function (17)
    lam: float  # the estimate used (projected)


@kernel
def ppc_k(prm, s0: float, s1: float, t: float, lam_hat: float) -> LawResult:
    """The adaptive law (25)-(27) for one follower at measurement ``(s0, s1)``, time ``t``, estimate ``lam_hat``.

    The funnel (:func:`funnel_at_k`), (22) (:func:`visform.funnel.eps_k`) of the clamped error (:func:`clamped_k`),
    then :func:`command_from_eps_k`: the :class:`LawResult`."""
    valid = in_image_k(prm, s0, s1) and math.isfinite(t)
    if not valid:
        s0 = prm["s_star"][0]
        s1 = prm["s_star"][1]
        t = 0.0
    t = max(t, 0.0)  # the funnel starts at t = 0
    e0 = s0 - prm["s_star"][0]
    e1 = s1 - prm["s_star"][1]
    rho0, rho1, lo0, lo1, hi0, hi1, off0, off1 = funnel_at_k(prm, t)
    c0, cl0 = clamped_k(e0, lo0, hi0)
    c1, cl1 = clamped_k(e1, lo1, hi1)
    eps0 = funnel.eps_k(c0, -lo0, hi0, off0)  # (22)
    eps1 = funnel.eps_k(c1, -lo1, hi1, off1)
    v, wbar, rate, J0, J1, lam = command_from_eps_k(prm, s0, s1, lam_hat, c0, c1, eps0, eps1, lo0, lo1, hi0, hi1)
    if not valid:
        v, wbar, rate = 0.0, 0.0, 0.0
    return LawResult(v, wbar, rate, cl0 or cl1, valid, (e0, e1), (e0 / rho0, e1 / rho1), (eps0, eps1), (J0, J1),
                     (rho0, rho1), lam)


# ppc_law's columns: v, omega, rate, the diagnostics' pairs (e, xi, eps, J, rho), lam, the funnel (lower, upper)
(O_V, O_W, O_RATE, O_E, O_XI, O_EPS, O_J, O_RHO, O_LAM, O_LOWER, O_UPPER) = (0, 1, 2, 3, 5, 7, 9, 11, 13, 14, 16)
N_OUT = 18
PARALLEL_FROM = 20_000  # followers: below, starting the threads costs more than it saves


@kernel
def _ppc_into(prm, s, t, lam_hat, out, flags, i):
    r = ppc_k(prm[i], s[i, 0], s[i, 1], t[i], lam_hat[i])
    o = out[i]
    o[O_V], o[O_W], o[O_RATE], flags[i, 0], flags[i, 1], o[O_LAM] = r.v, r.omega, r.rate, r.clamped, r.valid, r.lam
    for k, pair in ((O_E, r.e), (O_XI, r.xi), (O_EPS, r.eps), (O_J, r.J), (O_RHO, r.rho)):
        o[k], o[k + 1] = pair
    d0, d1 = decay_k(prm[i], max(t[i], 0.0) if math.isfinite(t[i]) and r.valid else 0.0)
    o[O_LOWER], o[O_LOWER + 1], o[O_UPPER], o[O_UPPER + 1] = law_bounds_k(prm[i], d0, d1)


@kernel
def _ppc_many(prm, s, t, lam_hat, out, flags):
    for i in range(prm.shape[0]):
        _ppc_into(prm, s, t, lam_hat, out, flags, i)


@kernel(parallel=True)
def _ppc_many_parallel(prm, s, t, lam_hat, out, flags):
    for i in prange(prm.shape[0]):
        _ppc_into(prm, s, t, lam_hat, out, flags, i)


class Diagnostics(NamedTuple):
    """What the law computed on the way to the command (shapes as the inputs)."""

    e: Array  # image error (15)
    xi: Array  # e / rho, before clamping
    eps: Array  # transformed error (22)
    J: Array  # d eps / d e
    rho: Array  # performance function (17)
    lower: Array  # -C_lo rho (16)
    upper: Array  # C_hi rho (16)
    lam_hat: Array  # estimate used (projected)
    clamped: Array  # bool (...,): xi was outside the funnel
    valid: Array  # bool (...,): measurement finite


class LawOutput(NamedTuple):
    v: Array
    omega: Array
    lam_hat_rate: Array  # right-hand side of (27), after projection
    diag: Diagnostics


def ppc_law(params: np.ndarray, s: ArrayLike, t: ArrayLike, lam_hat: ArrayLike) -> LawOutput:
    """:func:`ppc_k` batch-first: records ``params`` (...), measurement ``s`` (..., 2), ``t``, ``lam_hat`` (...)."""
    params = np.asarray(params)
    s = np.asarray(s, float)
    shape = np.broadcast_shapes(params.shape, s.shape[:-1], np.shape(t), np.shape(lam_hat))
    flat = lambda a, tail=(): np.ascontiguousarray(np.broadcast_to(a, shape + tail)).reshape((-1,) + tail)  # noqa: E731
    P = flat(params)
    out = np.empty((P.shape[0], N_OUT))
    flags = np.empty((P.shape[0], 2), bool)
    with np.errstate(all="ignore"):
        many = _ppc_many_parallel if P.shape[0] >= PARALLEL_FROM else _ppc_many
        many(P, flat(s, (2,)), flat(np.asarray(t, float)), flat(np.asarray(lam_hat, float)), out, flags)
    out = out.reshape(shape + (N_OUT,))
    flags = flags.reshape(shape + (2,))
    pair = lambda k: out[..., k:k + 2]  # noqa: E731
    diag = Diagnostics(pair(O_E), pair(O_XI), pair(O_EPS), pair(O_J), pair(O_RHO), pair(O_LOWER), pair(O_UPPER),
                       out[..., O_LAM], flags[..., 0], flags[..., 1])
    return LawOutput(out[..., O_V], out[..., O_W], out[..., O_RATE], diag)


def project_lam_hat(params: np.ndarray, lam_hat: ArrayLike) -> Array:
    """:func:`project_k` batch-first."""
    hs = np.asarray(params["h_sign"], float)
    a = hs * np.asarray(lam_hat, float)
    a = np.where(np.isfinite(a), np.clip(a, params["lam_lo"], params["lam_hi"]), params["lam_lo"])
    return hs * a


def make_params(s_star: ArrayLike, fov: ArrayLike, *, k1: ArrayLike, k2: ArrayLike, gamma: ArrayLike,
                rho_inf: ArrayLike, decay: ArrayLike, height_bounds: ArrayLike, h_sign: ArrayLike,
                transform: str | ArrayLike = "paper", funnel_kind: str | ArrayLike = "horizon",
                horizon_margin: ArrayLike = 0.0) -> np.recarray:
    """:data:`PARAMS` records (the paper's law; loop fields at their defaults) from scenario-level quantities.

    Arguments broadcast over the batch ``s_star.shape[:-1]``; per-coordinate ones end in 2.
    ``funnel_kind``: ``"horizon"`` (default) bounds the side of q's funnel that faces the horizon by
    ``|q*| - horizon_margin`` (normalized; docs/errata.md, 7), ``"paper"`` is (16)-(19) as printed.
    """
    s_star = np.asarray(s_star, float)
    batch = s_star.shape[:-1]
    C_lo, C_hi = funnel.funnel_constants(s_star, fov)
    hb = np.broadcast_to(np.asarray(height_bounds, float), batch + (2,))
    P = np.zeros(batch, PARAMS).view(np.recarray)
    P.s_star, P.C_lo, P.C_hi = s_star, C_lo, C_hi
    P.rho_inf = np.broadcast_to(np.asarray(rho_inf, float), batch + (2,))
    P.rho_floor = funnel.rho_floor(P.rho_inf, C_lo, C_hi)
    P.decay = np.broadcast_to(np.asarray(decay, float)[..., None], batch + (2,))
    funnel.transform_offset(C_lo, C_hi, transform)  # checks the names
    P.centered = np.broadcast_to(np.asarray(transform) == "centered", batch)
    kinds = np.broadcast_to(np.asarray(funnel_kind), batch)
    if not np.isin(kinds, ("horizon", "paper")).all():
        raise ValueError(f"funnel must be 'horizon' or 'paper', got {sorted(set(kinds.ravel().tolist()))}")
    P.hor_bound = np.where(kinds == "horizon", np.abs(s_star[..., 1]) - np.asarray(horizon_margin, float), np.inf)
    P.k1, P.k2, P.gamma = k1, k2, gamma
    P.h_sign = np.sign(h_sign)
    P.lam_lo, P.lam_hi = 1.0 / hb[..., 1], 1.0 / hb[..., 0]
    d = LOOP_DEFAULTS  # the loop's fields: the one set of defaults (control.loop.make_loop_params sets them)
    P.law, P.on_lost, P.max_lost, P.latency, P.frame_period = Law[d.law.upper()], OnLost[d.on_lost.upper()], \
        d.max_lost_frames, 0, 0.02
    P.lam_hat0, P.ibvs_gain, P.lam_ibvs = P.h_sign * P.lam_lo, d.ibvs_gain, np.nan
    P.v_max = P.omega_max = P.a_max = P.alpha_max = np.inf
    P.funnel_margin = 0.8
    return P
