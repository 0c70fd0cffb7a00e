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
* the per-side funnel (S1) of :func:`visform.funnel.side_bound_k` as its
  performance specification.

Scalar kernels on one follower's :data:`~visform.control.records.PARAMS` record and on the
filter's mean ``x`` (5,) and covariance ``P`` (5, 5) (fields of its state record), in place.
"""

from __future__ import annotations

import math

import numpy as np

from visform import funnel
from visform.camera import guard_q_k, own_rate_k, solve_k
from visform.control.ppc import clip_k, decay_k, horizon_clip_k
from visform.geometry import Array
from visform.jit import kernel

# the filter's state x (5,): the feature, the leader's image drift d, lam = 1/h (indices of x and of P's rows)
X_P, X_Q, X_DP, X_DQ, X_LAM = range(5)
N_X = 5
N_SUBSTEPS = 4  # Euler substeps of (14) inside one frame for the filter's prediction


@kernel
def predict_mean_k(x, v: float, omega: float, T: float) -> None:
    """The mean of the time update (S2): ``N_SUBSTEPS`` Euler steps of ``s' = G(s) [lam v, omega] + d`` (14)."""
    h = T / N_SUBSTEPS
    for _ in range(N_SUBSTEPS):
        r0, r1 = own_rate_k(x[X_P], x[X_Q], x[X_LAM] * v, omega)
        x[X_P], x[X_Q] = x[X_P] + h * (r0 + x[X_DP]), x[X_Q] + h * (r1 + x[X_DQ])


@kernel
def _row_times(m0, m1, m2, m3, m4, P, r: int) -> float:
    """Row vector ``m`` times column ``r`` of ``P``."""
    return m0 * P[0, r] + m1 * P[1, r] + m2 * P[2, r] + m3 * P[3, r] + m4 * P[4, r]


@kernel
def predict_k(prm, x, P, v: float, omega: float, T: float) -> None:
    """EKF time update over one frame of length ``T`` with ``(v, omega)`` held (S2), in place.

    The Jacobian A of (14) has nonzero rows 0 and 1 only, so the transition ``F = prod (I + h A)``
    keeps rows 2..4 of the identity; only its rows 0 and 1 (``M``) are formed, on scalars.
    ``P <- F P F^T + Q``, Q of a white-noise jerk on the drift and a random walk of lam.
    """
    h = T / N_SUBSTEPS
    m00, m01, m02, m03, m04 = 1.0, 0.0, 0.0, 0.0, 0.0
    m10, m11, m12, m13, m14 = 0.0, 1.0, 0.0, 0.0, 0.0
    p, q, lam = x[X_P], x[X_Q], x[X_LAM]
    lv = lam * v
    for _ in range(N_SUBSTEPS):
        # rows 0, 1 of A: [q lv + 2 p w, p lv + p w, 1, 0, p q v] and [q w, 2 q lv + p w, 0, 1, q^2 v]
        b00 = h * (q * lv + 2 * p * omega)
        b01 = h * (p * lv + p * omega)
        b10 = h * (q * omega)
        b11 = h * (2 * q * lv + p * omega)
        m00, m10 = m00 + b00 * m00 + b01 * m10, m10 + b10 * m00 + b11 * m10
        m01, m11 = m01 + b00 * m01 + b01 * m11, m11 + b10 * m01 + b11 * m11
        m02, m12 = m02 + b00 * m02 + b01 * m12 + h, m12 + b10 * m02 + b11 * m12
        m03, m13 = m03 + b00 * m03 + b01 * m13, m13 + b10 * m03 + b11 * m13 + h
        m04, m14 = m04 + b00 * m04 + b01 * m14 + h * (p * q * v), m14 + b10 * m04 + b11 * m14 + h * (q * q * v)
        r0, r1 = own_rate_k(p, q, lv, omega)
        p, q = p + h * (r0 + x[X_DP]), q + h * (r1 + x[X_DQ])
    x[X_P] = p
    x[X_Q] = q
    # rows 0, 1 of F P are M P; then columns 0, 1 of (F P) F^T are (F P) M^T (P[2:, 2:] stays)
    a0 = (_row_times(m00, m01, m02, m03, m04, P, 0), _row_times(m00, m01, m02, m03, m04, P, 1),
          _row_times(m00, m01, m02, m03, m04, P, 2), _row_times(m00, m01, m02, m03, m04, P, 3),
          _row_times(m00, m01, m02, m03, m04, P, 4))
    a1 = (_row_times(m10, m11, m12, m13, m14, P, 0), _row_times(m10, m11, m12, m13, m14, P, 1),
          _row_times(m10, m11, m12, m13, m14, P, 2), _row_times(m10, m11, m12, m13, m14, P, 3),
          _row_times(m10, m11, m12, m13, m14, P, 4))
    for r in range(2, N_X):
        c0 = P[r, 0] * m00 + P[r, 1] * m01 + P[r, 2] * m02 + P[r, 3] * m03 + P[r, 4] * m04
        c1 = P[r, 0] * m10 + P[r, 1] * m11 + P[r, 2] * m12 + P[r, 3] * m13 + P[r, 4] * m14
        P[r, 0] = c0
        P[r, 1] = c1
    P[0, 0] = a0[0] * m00 + a0[1] * m01 + a0[2] * m02 + a0[3] * m03 + a0[4] * m04
    P[0, 1] = a0[0] * m10 + a0[1] * m11 + a0[2] * m12 + a0[3] * m13 + a0[4] * m14
    P[1, 0] = a1[0] * m00 + a1[1] * m01 + a1[2] * m02 + a1[3] * m03 + a1[4] * m04
    P[1, 1] = a1[0] * m10 + a1[1] * m11 + a1[2] * m12 + a1[3] * m13 + a1[4] * m14
    for c in range(2, N_X):
        P[0, c] = a0[c]
        P[1, c] = a1[c]
    qd = prm["drift_psd"] * T
    P[2, 2] += qd
    P[3, 3] += qd
    P[0, 0] += qd * T * T / 3
    P[1, 1] += qd * T * T / 3
    P[0, 2] += qd * T / 2
    P[2, 0] += qd * T / 2
    P[1, 3] += qd * T / 2
    P[3, 1] += qd * T / 2
    P[4, 4] += prm["lam_psd"] * T


@kernel
def update_k(prm, x, P, z0: float, z1: float) -> None:
    """EKF measurement update with ``z = s + noise`` (S2), in place (symmetrized covariance)."""
    s00 = P[0, 0] + prm["meas_var"][0]
    s01 = P[0, 1]
    s10 = P[1, 0]
    s11 = P[1, 1] + prm["meas_var"][1]
    det = s00 * s11 - s01 * s10
    i00, i01, i10, i11 = s11 / det, -s01 / det, -s10 / det, s00 / det
    n0 = z0 - x[X_P]
    n1 = z1 - x[X_Q]
    # K = P[:, :2] S^-1, and rows 0, 1 of P before the update (tuples: registers, no allocation)
    k0 = (P[0, 0] * i00 + P[0, 1] * i10, P[1, 0] * i00 + P[1, 1] * i10, P[2, 0] * i00 + P[2, 1] * i10,
          P[3, 0] * i00 + P[3, 1] * i10, P[4, 0] * i00 + P[4, 1] * i10)
    k1 = (P[0, 0] * i01 + P[0, 1] * i11, P[1, 0] * i01 + P[1, 1] * i11, P[2, 0] * i01 + P[2, 1] * i11,
          P[3, 0] * i01 + P[3, 1] * i11, P[4, 0] * i01 + P[4, 1] * i11)
    r0 = (P[0, 0], P[0, 1], P[0, 2], P[0, 3], P[0, 4])
    r1 = (P[1, 0], P[1, 1], P[1, 2], P[1, 3], P[1, 4])
    for r in range(N_X):
        x[r] += k0[r] * n0 + k1[r] * n1
    for r in range(N_X):
        for c in range(r, N_X):
            d_rc = P[r, c] - (k0[r] * r0[c] + k1[r] * r1[c])
            d_cr = P[c, r] - (k0[c] * r0[r] + k1[c] * r1[r])
            P[r, c] = 0.5 * (d_rc + d_cr)
            P[c, r] = P[r, c]


@kernel
def lam_in_set_k(prm, lam: float) -> float:
    """lam kept in the projection set ``[1/h_max, 1/h_min]`` (times sgn h) after each update (S2)."""
    hs = prm["h_sign"]
    return hs * clip_k(hs * lam, prm["lam_lo"], prm["lam_hi"])


@kernel
def sampled_funnel_d(prm, d0: float, d1: float) -> tuple[float, float, float, float]:
    """The per-side funnel (S1) from the decay factors, the horizon side of q bounded
    (:func:`visform.control.ppc.horizon_clip_k`): ``(lower_p, lower_q, upper_p, upper_q)``."""
    lo1, hi1 = horizon_clip_k(prm, -funnel.side_bound_d(d1, prm["C_lo"][1], prm["rho_inf"][1]),
                              funnel.side_bound_d(d1, prm["C_hi"][1], prm["rho_inf"][1]))
    return (-funnel.side_bound_d(d0, prm["C_lo"][0], prm["rho_inf"][0]), lo1,
            funnel.side_bound_d(d0, prm["C_hi"][0], prm["rho_inf"][0]), hi1)


@kernel
def contraction_needed_k(prm, e: float, k: int, d_next: float) -> float:
    """Contraction of coordinate k that brings ``e`` within ``beta`` (the record's ``funnel_margin``) of the per-side
    funnel at the next frame (S5) (``d_next`` its decay factor there).

    ``kappa_k = max(kappa, 1 - beta b_k(t_next) / |e_k|)``, capped at 1 (dead-beat):
    the gain grows as the error nears the funnel, the discrete-time counterpart of
    the transformation (22) whose gain J grows at the funnel's edge.
    """
    C = prm["C_lo"][k] if e < 0 else prm["C_hi"][k]
    b = funnel.side_bound_d(d_next, C, prm["rho_inf"][k])
    if k == 1 and (e < 0) == (prm["h_sign"] > 0):  # the side that faces the horizon (docs/errata.md, 7)
        b = min(b, prm["hor_bound"])
    need = 1.0 - prm["funnel_margin"] * b / abs(e) if abs(e) > 0 else 0.0
    return min(max(prm["kappa"], need), 1.0)


@kernel
def command_k(prm, x, var_lam: float, t: float) -> tuple[float, float]:
    """(S4): ``[vbar, omega] = G(s)^-1 (-(kappa/T) e - d)``, ``v = vbar / lam_c``, on the present estimate ``x``.

    The feedback part uses ``lam_c = sgn(h) (|lam_hat| + sigma_lam)`` (cautious certainty
    equivalence, (S6); ``var_lam`` the variance of lam): while 1/h is uncertain the law assumes
    the larger |1/h| of its one-sigma band, i.e. a stronger image response to v, and so moves
    less; the feedforward part uses ``lam_hat``, so that the drift is cancelled in full, within what a leader
    at the declared speed bound (``leader_speed``) can cause. ``v`` is planned inside ``v_max`` and ``omega`` for
    that ``v``; the law's claims need the speed limit of its precondition (S7, ``scenario.checks``).
    """
    T = prm["frame_period"]
    e0 = x[X_P] - prm["s_star"][0]
    e1 = x[X_Q] - prm["s_star"][1]
    d0, d1 = decay_k(prm, t + T)
    k0 = contraction_needed_k(prm, e0, 0, d0)
    k1 = contraction_needed_k(prm, e1, 1, d1)
    hs = prm["h_sign"]
    vb_fb, w_fb = solve_k(x[X_P], x[X_Q], -(k0 / T) * e0, -(k1 / T) * e1, hs)  # feedback: contract the error
    vb_ff, w_ff = solve_k(x[X_P], x[X_Q], -x[X_DP], -x[X_DQ], hs)  # feedforward: cancel the leader's drift
    a = hs * x[X_LAM]
    lam_hat = hs * clip_k(a, prm["lam_lo"], prm["lam_hi"])
    lam_c = hs * clip_k(a + math.sqrt(max(var_lam, 0.0)), prm["lam_lo"], prm["lam_hi"])
    # a leader at speed <= V needs v_ff = v_l (cos th - p sin th), omega_ff = lam v_l q sin th (23): no more
    # (an estimated drift that absorbed a wrong 1/h would otherwise ask for any speed, S6)
    V = prm["leader_speed"]
    v_ff_max = V * math.sqrt(1.0 + x[X_P] * x[X_P])
    v_ff = clip_k(vb_ff / lam_hat, -v_ff_max, v_ff_max)
    w_ff = clip_k(w_ff, -prm["lam_hi"] * V * abs(x[X_Q]), prm["lam_hi"] * V * abs(x[X_Q]))
    # the speed the robot will get (S6): a v past v_max would be scaled down with omega (loop.scale_to_limits_k), so
    # that a slow robot also turned slowly and lost a ball far to the side while it crept towards it
    v = clip_k(vb_fb / lam_c + v_ff, -prm["v_max"], prm["v_max"])
    # omega of G^-1 cancels the p-motion of the vbar it assumed; v moves the image by lam_hat v instead (the
    # cautious part, the bounded feedforward, the speed limit): omega cancels that one, so p still goes where (S4)
    # sends it
    p, q = x[X_P], guard_q_k(x[X_Q], hs)
    w = w_fb + w_ff + p * q * (vb_fb + vb_ff - lam_hat * v) / (1.0 + p * p)
    return v, w


def default_bandwidth(decay: Array) -> Array:
    """The closed-loop bandwidth w_c (rad/s) when none is given: ``max(4, 3 l)``, three times the funnel's decay."""
    return np.maximum(4.0, 3.0 * np.asarray(decay, float))


def contraction(bandwidth: Array, T: Array) -> Array:
    """``kappa = 1 - exp(-w_c T)``: the per-frame factor of an error decaying at ``w_c`` (S4)."""
    return 1.0 - np.exp(-np.asarray(bandwidth, float) * np.asarray(T, float))
