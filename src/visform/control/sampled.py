"""visform's sampled-data law (``law = "sampled"``), derived in docs/sampled.md.

It keeps the paper's information pattern (own image, own commands, no leader
velocity, no communication, 1/h adapted online) and is designed for a loop that
runs once per camera frame with the command held in between:

* an extended Kalman filter on ``x = [p, q, d_p, d_q, lam]`` with the model (14)
  discretized over the frame (S2): ``d`` is the image drift the leader's unknown
  motion causes (``lam f v_l`` of (23)), ``lam = 1/h`` the unknown inverse height;
* latency compensation: the filter is updated with the delayed measurement at the
  time it was taken, then predicted to the present with the commands sent since (S3);
* a per-frame contraction of the predicted error towards zero with the drift fed
  forward (S4): ``G(s) [lam v, omega] = -(kappa / T) e - d``, ``kappa = 1 - exp(-w_c T)``
  chosen from the frame period ``T`` and a closed-loop bandwidth ``w_c``;
* the per-side funnel (S1) of :func:`visform.funnel.per_side_bounds` as its
  performance specification.

All functions are batch-first: leading axes are the batch of followers.
"""

from __future__ import annotations

from typing import NamedTuple

import numpy as np

from visform import funnel
from visform.camera import interaction_solve, own_motion_rate
from visform.geometry import Array

N_SUBSTEPS = 4  # Euler substeps of (14) inside one frame for the filter's prediction


class SampledParams(NamedTuple):
    s_star: Array  # (..., 2)
    C_lo: Array  # (..., 2) distances to the image edges (18)-(19)
    C_hi: Array
    rho_inf: Array  # (..., 2) steady-state half-width of the per-side funnel (S1)
    decay: Array  # (..., 2) l of (S1)
    kappa: Array  # (...,) per-frame contraction of the error
    funnel_margin: Array  # (...,) beta: the next predicted error is kept within beta times the funnel
    h_sign: Array  # (...,)
    lam_lo: Array  # (...,) 1/h_max
    lam_hi: Array  # (...,) 1/h_min
    meas_var: Array  # (..., 2) measurement noise variance (normalized units^2)
    drift_psd: Array  # (...,) random-walk intensity of d (normalized units^2 / s^3)
    lam_psd: Array  # (...,) random-walk intensity of lam (1/m^2 / s)


class FilterState(NamedTuple):
    x: Array  # (..., 5) [p, q, d_p, d_q, lam] at the time of the last measurement
    P: Array  # (..., 5, 5)


def feature_rate(x: Array, v: Array, omega: Array) -> Array:
    """``s' = G(s) [lam v, omega] + d``, eqs. (14)/(23) with the leader term as a drift d."""
    return own_motion_rate(x[..., :2], x[..., 4] * v, omega) + x[..., 2:4]


def predict(fs: FilterState, params: SampledParams, v: Array, omega: Array, T: Array) -> FilterState:
    """EKF time update over one frame of length ``T`` with ``(v, omega)`` held (S2)."""
    x, P = fs
    h = np.asarray(T, float) / N_SUBSTEPS  # (...,) or scalar
    n = x.shape[:-1]
    F = np.broadcast_to(np.eye(5), n + (5, 5)).copy()
    for _ in range(N_SUBSTEPS):
        p, q, lam = x[..., 0], x[..., 1], x[..., 4]
        lv = lam * v
        A = np.zeros(n + (5, 5))
        A[..., 0, 0] = q * lv + 2 * p * omega
        A[..., 0, 1] = p * lv + p * omega
        A[..., 0, 2] = 1.0
        A[..., 0, 4] = p * q * v
        A[..., 1, 0] = q * omega
        A[..., 1, 1] = 2 * q * lv + p * omega
        A[..., 1, 3] = 1.0
        A[..., 1, 4] = q * q * v
        step = np.eye(5) + h[..., None, None] * A
        F = step @ F
        x = x.copy()
        x[..., :2] = x[..., :2] + h[..., None] * feature_rate(x, v, omega)
    Tt = np.asarray(T, float)
    Q = np.zeros(n + (5, 5))
    # white-noise jerk on the drift: d is a random walk, integrated into s
    qd = params.drift_psd * Tt
    Q[..., 2, 2] = Q[..., 3, 3] = qd
    Q[..., 0, 0] = Q[..., 1, 1] = qd * Tt * Tt / 3
    Q[..., 0, 2] = Q[..., 2, 0] = Q[..., 1, 3] = Q[..., 3, 1] = qd * Tt / 2
    Q[..., 4, 4] = params.lam_psd * Tt
    P = F @ P @ np.swapaxes(F, -1, -2) + Q
    return FilterState(x, P)


def update(fs: FilterState, params: SampledParams, z: Array, valid: Array) -> FilterState:
    """EKF measurement update with ``z = s + noise`` where ``valid`` (S2); lam kept in its projection set."""
    x, P = fs
    S = P[..., :2, :2] + params.meas_var[..., :, None] * np.eye(2)
    K = P[..., :, :2] @ np.linalg.inv(S)  # (..., 5, 2)
    innov = np.where(valid[..., None], z - x[..., :2], 0.0)
    x_new = x + np.einsum("...ij,...j->...i", K, innov)
    P_new = P - K @ P[..., :2, :]
    P_new = 0.5 * (P_new + np.swapaxes(P_new, -1, -2))
    x = np.where(valid[..., None], x_new, x)
    P = np.where(valid[..., None, None], P_new, P)
    a = np.minimum(np.maximum(params.h_sign * x[..., 4], params.lam_lo), params.lam_hi)
    x = x.copy()
    x[..., 4] = params.h_sign * a
    return FilterState(x, P)


def contraction_needed(params: SampledParams, e: Array, t_next: Array) -> Array:
    """Per-coordinate contraction that brings ``e`` within ``beta`` of the per-side funnel at ``t_next`` (S5).

    ``kappa_k = max(kappa, 1 - beta b_k(t_next) / |e_k|)``, capped at 1 (dead-beat):
    the gain grows as the error nears the funnel, the discrete-time counterpart of
    the transformation (22) whose gain J grows at the funnel's edge.
    """
    lo, hi = funnel.per_side_bounds(t_next, params.rho_inf, params.C_lo, params.C_hi, params.decay)
    b = np.where(e < 0, -lo, hi)
    with np.errstate(divide="ignore", invalid="ignore"):
        need = np.where(np.abs(e) > 0, 1.0 - params.funnel_margin[..., None] * b / np.abs(e), 0.0)
    return np.minimum(np.maximum(params.kappa[..., None], need), 1.0)


def command(params: SampledParams, fs: FilterState, t: Array, T: Array) -> tuple[Array, Array]:
    """(S4): ``[vbar, omega] = G(s)^-1 (-(kappa/T) e - d)``, ``v = vbar / lam_c``, on the present estimate at t.

    The feedback part uses ``lam_c = sgn(h) (|lam_hat| + sigma_lam)`` (cautious certainty
    equivalence, S6): while 1/h is uncertain the law assumes the larger |1/h| of its
    one-sigma band, i.e. a stronger image response to v, and so moves less; the
    feedforward part uses ``lam_hat``, so that the drift is cancelled in full.
    """
    x = fs.x
    s = x[..., :2]
    e = s - params.s_star
    T = np.asarray(T, float)
    kappa = contraction_needed(params, e, np.asarray(t, float) + T)
    r_fb = -(kappa / T[..., None]) * e  # feedback: contract the error
    r_ff = -x[..., 2:4]  # feedforward: cancel the leader's drift
    vb_fb, w_fb = interaction_solve(s, r_fb, params.h_sign)
    vb_ff, w_ff = interaction_solve(s, r_ff, params.h_sign)
    a = params.h_sign * x[..., 4]
    lam_hat = params.h_sign * np.minimum(np.maximum(a, params.lam_lo), params.lam_hi)
    cautious = a + np.sqrt(np.maximum(fs.P[..., 4, 4], 0.0))
    lam_c = params.h_sign * np.minimum(np.maximum(cautious, params.lam_lo), params.lam_hi)
    return vb_fb / lam_c + vb_ff / lam_hat, w_fb + w_ff


def default_bandwidth(decay: Array) -> Array:
    """The closed-loop bandwidth w_c (rad/s) when none is given: ``max(4, 3 l)``, three times the funnel's decay."""
    return np.maximum(4.0, 3.0 * np.asarray(decay, float))


def contraction(bandwidth: Array, T: Array) -> Array:
    """``kappa = 1 - exp(-w_c T)``: the per-frame factor of an error decaying at ``w_c`` (S4)."""
    return 1.0 - np.exp(-np.asarray(bandwidth, float) * np.asarray(T, float))

