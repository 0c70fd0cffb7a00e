"""The adaptive prescribed-performance IBVS law of the paper, eqs. (20)-(27).

One batch-first implementation serves the continuous simulator, a hand-written
robot loop (:class:`visform.control.Follower`) and any batch of followers:
parameters are arrays whose leading axes are the batch, ending in 2 (p, q) for
per-coordinate quantities.

Edges, handled in the law itself so a robot gets the same behaviour:

* a non-finite measurement or time, or a measurement outside the image: the
  command is (0, 0), the adaptation rate 0, and ``valid`` is False in the
  diagnostics (the robot loop treats it as a lost ball); a negative time is
  taken as 0, where the funnel starts;
* ``xi`` outside the open funnel ``(-C_lo, C_hi)``, where (22) is a log of a
  negative number: ``xi`` is clamped to a point ``XI_MARGIN (C_lo + C_hi)``
  inside the edge, so eps and J are large but finite, and ``clamped`` is set;
* ``|q|`` below ``Q_MIN`` (G singular, det G = -q^2): q is replaced by
  ``sgn(h) Q_MIN`` in G^-1 and g;
* ``lam_hat`` is used projected onto ``1/h_max <= sgn(h) lam_hat <= 1/h_min``.

The projection of (27) switches the adaptation off exactly at the bound, which
makes the closed loop's right-hand side discontinuous; a stiff integrator then
stalls with steps of 1e-8 s while lam_hat sits on the bound (as it does in
Fig. 5). The law therefore scales an outward rate by ``dist / layer`` within a
boundary layer of width ``PROJECTION_LAYER (1/h_min - 1/h_max)`` inside the
bound: a Lipschitz projection (docs/errata.md) that keeps lam_hat in the set and
the term ``(gamma eps^T J g v - lam_hat') lam_tilde <= 0`` of the proof whenever
the true ``|1/h|`` lies outside that thin layer. ``PROJECTION_LAYER = 0`` gives (27).
"""

from __future__ import annotations

from typing import NamedTuple

import numpy as np
from numpy.typing import ArrayLike

from visform import funnel
from visform.camera import guard_q, interaction_solve
from visform.geometry import Array

XI_MARGIN = 1e-9
PROJECTION_LAYER = 1e-4


class LawParams(NamedTuple):
    """Parameters of (25)-(27) for a batch of followers.

    Per-coordinate fields have shape (..., 2); ``gamma``, ``h_sign``, ``lam_lo``,
    ``lam_hi`` have shape (...).
    """

    s_star: Array  # desired normalized feature (p*, q*)
    C_lo: Array  # (18)-(19)
    C_hi: Array
    rho_inf: Array  # steady-state bound, normalized units, per coordinate
    decay: Array  # l of (17), per coordinate
    eps_offset: Array  # 0 ("paper") or ln(C_lo/C_hi) ("centered")
    k1: Array  # diag of K1
    k2: Array  # diag of K2
    gamma: Array  # adaptation gain of (27)
    h_sign: Array  # sgn(h), known (Assumption 3)
    lam_lo: Array  # 1/h_max
    lam_hi: Array  # 1/h_min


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


def make_params(
    s_star: ArrayLike,
    fov: ArrayLike,
    *,
    k1: ArrayLike,
    k2: ArrayLike,
    gamma: ArrayLike,
    rho_inf: ArrayLike,
    decay: ArrayLike,
    height_bounds: ArrayLike,
    h_sign: ArrayLike,
    transform: str | list[str] = "paper",
) -> LawParams:
    """Build :class:`LawParams` from the scenario-level quantities (broadcast over the batch)."""
    s_star = np.asarray(s_star, float)
    batch = s_star.shape[:-1]
    C_lo, C_hi = funnel.funnel_constants(s_star, fov)
    offsets = funnel.transform_offset(C_lo, C_hi, transform)
    hb = np.broadcast_to(np.asarray(height_bounds, float), batch + (2,))
    per2 = lambda a: np.broadcast_to(np.asarray(a, float), batch + (2,)).copy()  # noqa: E731
    per1 = lambda a: np.broadcast_to(np.asarray(a, float), batch).copy()  # noqa: E731
    return LawParams(
        s_star=s_star.copy(),
        C_lo=C_lo,
        C_hi=C_hi,
        rho_inf=per2(rho_inf),
        decay=per2(np.asarray(decay, float)[..., None]),
        eps_offset=offsets,
        k1=per2(k1),
        k2=per2(k2),
        gamma=per1(gamma),
        h_sign=per1(np.sign(h_sign)),
        lam_lo=1.0 / hb[..., 1],
        lam_hi=1.0 / hb[..., 0],
    )


def project_lam_hat(params: LawParams, lam_hat: ArrayLike) -> Array:
    """Projection set of (27): ``1/h_max <= sgn(h) lam_hat <= 1/h_min`` (a non-finite estimate -> 1/h_max)."""
    a = params.h_sign * np.asarray(lam_hat, float)
    a = np.where(np.isfinite(a), np.minimum(np.maximum(a, params.lam_lo), params.lam_hi), params.lam_lo)
    return params.h_sign * a


def ppc_law(params: LawParams, s: ArrayLike, t: ArrayLike, lam_hat: ArrayLike) -> LawOutput:
    """The adaptive law (25)-(27) at measurement ``s`` (..., 2), time ``t`` (...), estimate ``lam_hat`` (...).

    ``[v, omega] = [vbar / lam_hat, wbar]`` (25) with
    ``[vbar, wbar] = -G^-1 (J^-1 K1 + K2 J) eps`` (26), J the corrected
    derivative of (22); ``lam_hat' = gamma eps^T J g v`` (27) with ``g = [pq, q^2]``,
    zeroed where it would leave the projection set.
    """
    P = params
    s = np.asarray(s, float)
    t = np.asarray(t, float)
    e = s - P.s_star
    # a measurement is used only when finite and inside the image (-C_lo <= e <= C_hi, (18)-(19));
    # NaN fails both comparisons
    valid = ((e >= -P.C_lo) & (e <= P.C_hi)).all(axis=-1) & np.isfinite(t)
    e = np.where(valid[..., None], e, 0.0)
    s = P.s_star + e
    t = np.where(valid, np.maximum(t, 0.0), 0.0)  # the funnel starts at t = 0

    rho = funnel.performance(t, P.rho_inf, P.C_lo, P.C_hi, P.decay)
    xi = e / rho
    margin = XI_MARGIN * (P.C_lo + P.C_hi)
    xi_c = np.minimum(np.maximum(xi, margin - P.C_lo), P.C_hi - margin)
    clamped = (xi_c != xi).any(axis=-1)
    eps = funnel.inverse_transform(xi_c, P.C_lo, P.C_hi, P.eps_offset)
    J = funnel.jacobian(xi_c, rho, P.C_lo, P.C_hi)
    u = -(P.k1 / J + P.k2 * J) * eps  # (J^-1 K1 + K2 J) eps, J diagonal

    # a visible ball has q of the sign of h; near q = 0 (the horizon) G is singular
    vbar, wbar = interaction_solve(s, u, P.h_sign)
    p = s[..., 0]
    q = guard_q(s[..., 1], P.h_sign)  # as inside interaction_solve, for g = [pq, q^2]
    pq = p * q

    lam = project_lam_hat(P, lam_hat)
    v = vbar / lam
    omega = wbar
    EJ = eps * J
    rate = P.gamma * (EJ[..., 0] * pq + EJ[..., 1] * q * q) * v  # gamma eps^T J g v, g = [pq, q^2]
    a = P.h_sign * lam
    # distance to the bound the rate pushes towards, in units of the boundary layer
    dist = np.where(P.h_sign * rate < 0, a - P.lam_lo, P.lam_hi - a)
    if PROJECTION_LAYER > 0:
        scale = np.minimum(np.maximum(dist / (PROJECTION_LAYER * (P.lam_hi - P.lam_lo)), 0.0), 1.0)
    else:
        scale = dist > 0
    rate = np.where(valid, rate * scale, 0.0)
    v = np.where(valid, v, 0.0)
    omega = np.where(valid, omega, 0.0)
    lower, upper = funnel.bounds(rho, P.C_lo, P.C_hi)
    diag = Diagnostics(e, xi, eps, J, rho, lower, upper, lam, clamped, valid)
    return LawOutput(v, omega, rate, diag)
