"""The literature's sampled-data baselines, as laws of the one per-frame controller (docs/baselines.md).

Both act per image coordinate on a desired image velocity ``r = (r_p, r_q)`` (normalized units/s),
mapped to the follower's command by ``[lam_c v, omega] = G(s)^-1 r`` (23) (:func:`visform.camera.solve_k`),
as the paper's law and the IBVS baseline do:

* :func:`funnel_sd_k`, ``law = "funnel_sd"``: sampled-data funnel control (L. Lanza, D. Dennstaedt,
  K. Worthmann, P. Schmitz, G. D. Sen, S. Trenn, M. Schaller, "Sampled-data funnel control and its use
  for safe continual learning", Systems & Control Letters, arXiv 2303.00523), relative degree one, on
  the paper law's funnel (16)-(19) (:func:`visform.control.ppc.law_bounds_k`); ``lam_c`` the bound of
  the projection set that moves the feature least (``|lam_c| = 1/h_min``);
* :func:`cbf_k`, ``law = "cbf"``: the IBVS baseline (:func:`visform.control.loop.ibvs_k`, the true h)
  filtered by a sampled-data control barrier function that keeps the ball in the image (after
  A. Breeden, K. Garg, D. Panagou, "Control barrier functions in sampled-data systems", IEEE L-CSS 6,
  2022, arXiv 2103.03677: the CBF condition tightened by the motion possible over one sample).
  The one-follower QP has a closed form (a clip per coordinate).

Kernels of plain floats and the :data:`~visform.control.records.PARAMS` record (:mod:`visform.jit`).
"""

from __future__ import annotations

import math

import numpy as np

from visform.camera import own_rate_k, solve_k
from visform.control.ppc import clip_k, decay_k, law_bounds_k
from visform.control.records import LOOP_DEFAULTS, Law
from visform.jit import kernel

SD_THRESHOLD = LOOP_DEFAULTS.sd_threshold  # default activation threshold lambda of funnel_sd (the one set of defaults)
CBF_ALPHA = LOOP_DEFAULTS.cbf_alpha  # default cbf_alpha, 1/s


@kernel
def sd_lam_k(prm) -> float:
    """The 1/h funnel_sd divides by: the bound of the projection set ``1/h_max <= sgn(h) lam <= 1/h_min``
    with the largest ``|lam|`` (the smallest v, so the v-channel moves the feature by ``lam/lam_c <= 1`` of r)."""
    return prm["h_sign"] * prm["lam_hi"]


@kernel
def sd_rate_k(e: float, lower: float, upper: float, threshold: float, beta: float, gain: float) -> float:
    """Sampled-data funnel control per coordinate (arXiv 2303.00523, the relative-degree-one law, docs/baselines.md 1).

    With ``psi`` the funnel's side the error is on (``upper`` for ``e >= 0``, ``-lower`` else) and
    ``w = e / psi``: the safety branch ``r = -beta e/|e|`` (bang-bang in the sign of e, the scalar form of
    ``-beta e/||e||``) held over the sample when ``|w| >= threshold``, and inside the safe region the nominal
    controller ``-gain e`` limited to ``|r| <= beta`` (the place of the paper's learning controller).
    """
    psi = upper if e >= 0 else -lower
    w = e / psi if psi > 0 else math.inf
    if abs(w) >= threshold:
        return -beta if e > 0 else (beta if e < 0 else 0.0)
    return clip_k(-gain * e, -beta, beta)


@kernel
def funnel_sd_k(prm, s0: float, s1: float, t: float) -> tuple[float, float, bool]:
    """``law = "funnel_sd"`` at feature ``(s0, s1)``, time t: ``(v, omega, outside_funnel)``."""
    d0, d1 = decay_k(prm, t)
    lo0, lo1, hi0, hi1 = law_bounds_k(prm, d0, d1)
    e0 = s0 - prm["s_star"][0]
    e1 = s1 - prm["s_star"][1]
    g = prm["ibvs_gain"]
    r0 = sd_rate_k(e0, lo0, hi0, prm["sd_threshold"], prm["sd_beta"][0], g)
    r1 = sd_rate_k(e1, lo1, hi1, prm["sd_threshold"], prm["sd_beta"][1], g)
    vbar, omega = solve_k(s0, s1, r0, r1, prm["h_sign"])
    outside = e0 <= lo0 or e0 >= hi0 or e1 <= lo1 or e1 >= hi1
    return vbar / sd_lam_k(prm), omega, outside


@kernel
def cbf_bounds_k(
    b_lo: float, b_hi: float, alpha: float, reach: float, drift: float, horizon: float
) -> tuple[float, float]:
    """The sampled-data CBF constraints on one coordinate's commanded image velocity r (docs/baselines.md 2).

    Barriers ``b_hi = C_hi - e`` and ``b_lo = e + C_lo`` (the image edges (18)-(19)), ``e' = r + d`` with
    ``|d| <= drift``; over the ``horizon`` until the next command acts, each barrier falls by at most
    ``(reach + drift) horizon``. Requiring ``b' >= -alpha b`` at every point of that interval gives
    ``r <= alpha (b_hi - (reach + drift) horizon) - drift`` and
    ``r >= -(alpha (b_lo - (reach + drift) horizon) - drift)``.
    """
    nu = (reach + drift) * horizon
    return -(alpha * (b_lo - nu) - drift), alpha * (b_hi - nu) - drift


@kernel
def cbf_filter_k(r: float, lo: float, hi: float) -> tuple[float, bool]:
    """The QP ``min (r' - r)^2`` s.t. ``lo <= r' <= hi`` in closed form: ``(r', active)``; an empty set
    (both edges too close) gives the middle of the two bounds (the least violation of both)."""
    if lo > hi:
        return 0.5 * (lo + hi), True
    c = clip_k(r, lo, hi)
    return c, c != r


@kernel
def cbf_k(prm, s0: float, s1: float, horizon: float) -> tuple[float, float, bool]:
    """``law = "cbf"``: IBVS ``r = -k e`` filtered by :func:`cbf_bounds_k` and :func:`cbf_filter_k`:
    ``(v, omega, active)``.

    ``horizon``: the time until the next command acts, ``(1 + latency) T`` per frame, 0 in continuous time
    (the plain CBF condition). The reach of the follower's own motion at this feature is
    ``|G_i1| |lam| v_max + |G_i2| omega_max`` (14), with the true 1/h the IBVS baseline is given; without
    both limits there is no bound on it, and the nominal command's ``|r_i|`` stands in.
    """
    e0 = s0 - prm["s_star"][0]
    e1 = s1 - prm["s_star"][1]
    g = prm["ibvs_gain"]
    lam = prm["lam_ibvs"]
    n0, n1 = -g * e0, -g * e1
    if math.isfinite(prm["v_max"]) and math.isfinite(prm["omega_max"]):
        a0, a1 = own_rate_k(s0, s1, abs(lam) * prm["v_max"], 0.0)
        b0, b1 = own_rate_k(s0, s1, 0.0, prm["omega_max"])
        reach0, reach1 = abs(a0) + abs(b0), abs(a1) + abs(b1)
    else:
        reach0, reach1 = abs(n0), abs(n1)
    al = prm["cbf_alpha"]
    lo0, hi0 = cbf_bounds_k(e0 + prm["C_lo"][0], prm["C_hi"][0] - e0, al, reach0, prm["drift_bound"][0], horizon)
    lo1, hi1 = cbf_bounds_k(e1 + prm["C_lo"][1], prm["C_hi"][1] - e1, al, reach1, prm["drift_bound"][1], horizon)
    r0, act0 = cbf_filter_k(n0, lo0, hi0)
    r1, act1 = cbf_filter_k(n1, lo1, hi1)
    vbar, omega = solve_k(s0, s1, r0, r1, prm["h_sign"])
    return vbar / lam, omega, act0 or act1


@kernel
def cbf_horizon_k(prm) -> float:
    """The time until a command computed at a capture stops acting: ``(1 + latency) T``."""
    return (1.0 + prm["latency"]) * prm["frame_period"]


@kernel
def coast_lam_k(prm, lam_hat: float) -> float:
    """The 1/h a law's coasting prediction (and the detector's gate) uses: the true one for ibvs and cbf,
    ``lam_c`` for funnel_sd, the estimate otherwise."""
    law = prm["law"]
    if law == Law.IBVS or law == Law.CBF:
        return prm["lam_ibvs"]
    if law == Law.FUNNEL_SD:
        return sd_lam_k(prm)
    return lam_hat


def default_sd_beta(params: np.ndarray, threshold) -> np.ndarray:
    """funnel_sd's ``beta`` (2 per record) from its feasibility condition (docs/baselines.md 1): over the
    ``1 + latency`` frames before a new command acts the feature moves at most ``(beta + drift) (1 + L) T``,
    which must stay below the margin ``(1 - lambda) psi_min`` between threshold and funnel at steady state;
    beta is the largest value that condition allows with no drift (the drift must then be paid from it)."""
    P = np.asarray(params)
    psi_min = np.minimum(P["C_lo"], P["C_hi"]) * P["rho_floor"]
    psi_min[..., 1] = np.minimum(psi_min[..., 1], P["hor_bound"])  # the horizon-safe side (inf: none)
    horizon = (1.0 + P["latency"]) * P["frame_period"]
    speed = (1.0 - np.asarray(threshold, float))[..., None] * psi_min / horizon[..., None]
    return speed


def funnel_sd_conditions(params: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """funnel_sd's feasibility (docs/baselines.md 1), per record and coordinate: ``(beta_needed, beta_allowed)``.

    Needed, so that the safety branch moves the error inwards faster than the funnel closes and the
    drift pushes it out, with the v-channel's gain ``lam / lam_c >= lam_lo / lam_hi`` (the least the
    true 1/h can give): ``beta (lam_lo / lam_hi) >= drift + max |psi'|``, ``max |psi'| = l (1 - rho_floor) max(C)``.
    Allowed by the sampling time (:func:`default_sd_beta`): ``beta <= (1 - lambda) psi_min / ((1 + L) T) - drift``.
    The law's funnel guarantee is claimed only where ``beta_needed <= sd_beta <= beta_allowed``; these are
    necessary, and sufficient only at ``p = 0``, where the plant's gain ``G diag(a, 1) G^-1`` on r
    (``a = lam / lam_c``) is ``diag(1, a)``; elsewhere it couples the coordinates (docs/baselines.md 1).
    """
    P = np.asarray(params)
    drift = P["drift_bound"]
    psi_dot = P["decay"] * (1 - P["rho_floor"]) * np.maximum(P["C_lo"], P["C_hi"])
    needed = (drift + psi_dot) / (P["lam_lo"] / P["lam_hi"])[..., None]
    allowed = default_sd_beta(P, P["sd_threshold"]) - drift
    return needed, allowed


__all__ = [
    "funnel_sd_conditions",
    "CBF_ALPHA",
    "SD_THRESHOLD",
    "cbf_bounds_k",
    "cbf_filter_k",
    "cbf_horizon_k",
    "cbf_k",
    "coast_lam_k",
    "default_sd_beta",
    "funnel_sd_k",
    "sd_lam_k",
    "sd_rate_k",
]
