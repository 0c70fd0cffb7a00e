"""The sampled-data engine compiled with numba, for sweeps: metrics only, no time series.

It runs what :func:`visform.sim.sampled.simulate_sampled_batch` runs for the geometric
detector model (the projection, seeded pixel noise, quantization, dropout bursts, latency,
:func:`visform.control.loop.loop_step` with its three laws, the lost-ball modes and the
limits, exact unicycle arcs on the same :func:`~visform.sim.sampled.frame_schedule`) and
measures on the fly, at the output times, what :meth:`visform.results.SimulationResult.metrics`
measures on the stored arrays. Runs are independent and go in parallel over the cores.

This is a second transcription of the numpy code, kept for speed (about 20x less time per
run on one core, ``make bench``): the numpy engine stays the readable reference that a robot
and every other simulator run, and ``tests/test_compiled.py`` checks the two give the same
metrics on heterogeneous batches that exercise every law, lost-ball mode, limit and edge: to
1e-9 for followers that keep their funnel, to 1e-6 where the loop is at a discontinuity that
multiplies last-bit differences (the two differ in the last bits of exp/sin and in the order
of sums). A last-bit difference can also move a quantized pixel across a rounding boundary;
such a run then takes another, equally valid path (docs/sweep.md). Change one, change the
other. Each function names the numpy function it transcribes.
"""

from __future__ import annotations

import numpy as np

from visform import funnel
from visform.camera import Q_MIN
from visform.control.loop import LAWS, LoopParams
from visform.control.ppc import PROJECTION_LAYER, XI_MARGIN
from visform.control.sampled import N_SUBSTEPS
from visform.formation import Formation
from visform.geometry import Array

try:
    import numba

    HAVE_NUMBA = True
except ImportError:  # pragma: no cover
    HAVE_NUMBA = False

# per-follower parameter columns of the packed (B, F, NP) array
_COLUMNS = ("s_star0", "s_star1", "C_lo0", "C_lo1", "C_hi0", "C_hi1", "rho_inf0", "rho_inf1", "decay0", "decay1",
            "eps_offset0", "eps_offset1", "k1_0", "k1_1", "k2_0", "k2_1", "gamma", "h_sign", "lam_lo", "lam_hi",
            "law", "on_lost", "max_lost", "ibvs_gain", "lam_ibvs", "lam_hat0", "v_max", "omega_max", "a_max",
            "alpha_max", "kappa", "beta", "meas_var0", "meas_var1", "drift_psd", "lam_psd", "height",
            "floor0", "floor1")
(S0, S1, CL0, CL1, CH0, CH1, RI0, RI1, DC0, DC1, EO0, EO1, K10, K11, K20, K21, GAMMA, HS, LLO, LHI, LAW, ONLOST,
 MAXLOST, IBVS, LIBVS, LAM0, VMAX, WMAX, AMAX, ALMAX, KAPPA, BETA, MV0, MV1, DPSD, LPSD, HGT, FL0,
 FL1) = range(len(_COLUMNS))

METRICS = ("fov_violated", "max_funnel_ratio", "max_paper_funnel_ratio", "steady_state_error_px", "settling_time_s",
           "max_error_px", "lambda_hat_final", "formation_error_final_m", "funnel_clamped_samples",
           "funnel_clamped_frames", "lost_frames", "saturated_frames", "peak_abs_v", "peak_abs_omega")
(M_FOV, M_RATIO, M_PRATIO, M_STEADY, M_SETTLE, M_MAXERR, M_LAM, M_FERR, M_CLS, M_CLF, M_LOST, M_SAT, M_PV,
 M_PW) = range(len(METRICS))


def pack(loop: LoopParams, height: Array) -> Array:
    """The per-follower parameters of a batch as one (B, F, NP) float array (columns :data:`_COLUMNS`)."""
    ppc, sp, lim = loop.ppc, loop.sampled, loop.limits
    for name in ("s_star", "C_lo", "C_hi", "rho_inf", "decay", "h_sign", "lam_lo", "lam_hi"):
        if not np.array_equal(getattr(ppc, name), getattr(sp, name)):
            raise ValueError(f"the compiled engine needs the sampled law's {name} equal to the paper law's")
    cols = [ppc.s_star, ppc.C_lo, ppc.C_hi, ppc.rho_inf, ppc.decay, ppc.eps_offset, ppc.k1, ppc.k2, ppc.gamma,
            ppc.h_sign, ppc.lam_lo, ppc.lam_hi, loop.law, loop.on_lost, loop.max_lost, loop.ibvs_gain, loop.lam_ibvs,
            loop.lam_hat0, lim.v_max, lim.omega_max, lim.a_max, lim.alpha_max, sp.kappa, sp.funnel_margin,
            sp.meas_var, sp.drift_psd, sp.lam_psd, height, funnel.rho_floor(ppc.rho_inf, ppc.C_lo, ppc.C_hi)]
    shape = np.shape(ppc.h_sign)
    out = np.concatenate([np.asarray(c, float).reshape(shape + (-1,)) for c in cols], axis=-1)
    assert out.shape[-1] == len(_COLUMNS)
    return np.ascontiguousarray(out)


# ---------------------------------------------------------------- the law, per follower
def _solve(p, q, r0, r1, hs):  # pragma: no cover - compiled
    """camera.interaction_solve: ``G(s)^-1 r`` with the q guard."""
    if abs(q) < Q_MIN:
        q = hs * Q_MIN
    return ((1.0 + p * p) * r1 - p * q * r0) / (q * q), r0 - (p / q) * r1


def _project(a_signed, hs, lo, hi):  # pragma: no cover - compiled
    """ppc.project_lam_hat."""
    a = hs * a_signed
    if np.isfinite(a):
        a = min(max(a, lo), hi)
    else:
        a = lo
    return hs * a


def _ppc(P, j, s0, s1, d0, d1, lam_hat):  # pragma: no cover - compiled
    """ppc.ppc_law for one follower, the decay factors of (17) given: (v, omega, rate, clamped)."""
    e0 = s0 - P[j, S0]
    e1 = s1 - P[j, S1]
    if not ((e0 >= -P[j, CL0]) and (e0 <= P[j, CH0]) and (e1 >= -P[j, CL1]) and (e1 <= P[j, CH1])):
        return 0.0, 0.0, 0.0, False
    lo0, hi0, lo1, hi1 = P[j, CL0], P[j, CH0], P[j, CL1], P[j, CH1]
    rho0, rho1 = _rho(P, j, d0, d1)
    xi0 = e0 / rho0
    xi1 = e1 / rho1
    m0 = XI_MARGIN * (lo0 + hi0)
    m1 = XI_MARGIN * (lo1 + hi1)
    c0 = min(max(xi0, m0 - lo0), hi0 - m0)
    c1 = min(max(xi1, m1 - lo1), hi1 - m1)
    clamped = (c0 != xi0) or (c1 != xi1)
    eps0 = np.log((c0 + lo0) / (hi0 - c0)) - P[j, EO0]
    eps1 = np.log((c1 + lo1) / (hi1 - c1)) - P[j, EO1]
    J0 = (hi0 + lo0) / ((c0 + lo0) * (hi0 - c0) * rho0)
    J1 = (hi1 + lo1) / ((c1 + lo1) * (hi1 - c1) * rho1)
    u0 = -(P[j, K10] / J0 + P[j, K20] * J0) * eps0
    u1 = -(P[j, K11] / J1 + P[j, K21] * J1) * eps1
    hs = P[j, HS]
    p = P[j, S0] + e0
    qs = P[j, S1] + e1
    vbar, wbar = _solve(p, qs, u0, u1, hs)
    q = hs * Q_MIN if abs(qs) < Q_MIN else qs
    lam = _project(lam_hat, hs, P[j, LLO], P[j, LHI])
    v = vbar / lam
    rate = P[j, GAMMA] * (eps0 * J0 * (p * q) + eps1 * J1 * q * q) * v
    a = hs * lam
    dist = a - P[j, LLO] if hs * rate < 0 else P[j, LHI] - a
    scale = min(max(dist / (PROJECTION_LAYER * (P[j, LHI] - P[j, LLO])), 0.0), 1.0)
    return v, wbar, rate * scale, clamped


def _row_times(m, C, j):  # pragma: no cover - compiled
    """The row vector m (a 5-tuple) times C[j] (5 x 5), as a 5-tuple."""
    a0 = a1 = a2 = a3 = a4 = 0.0
    for k in range(5):
        mk = m[k]
        a0 += mk * C[j, k, 0]
        a1 += mk * C[j, k, 1]
        a2 += mk * C[j, k, 2]
        a3 += mk * C[j, k, 3]
        a4 += mk * C[j, k, 4]
    return (a0, a1, a2, a3, a4)


def _dot(a, b):  # pragma: no cover - compiled
    return a[0] * b[0] + a[1] * b[1] + a[2] * b[2] + a[3] * b[3] + a[4] * b[4]


def _predict(P, j, X, C, v, w, T):  # pragma: no cover - compiled
    """sampled.predict in place on X[j] (5,) and C[j] (5, 5), the command (v, w) held over T.

    The Jacobian of (14) has nonzero rows 0 and 1 only, so the transition F keeps rows
    2..4 of the identity; only its rows 0 and 1 (M) are formed. Local scalars and tuples
    throughout: the compiler keeps them in registers, which it cannot do for arrays that
    might overlap.
    """
    h = T / N_SUBSTEPS
    m00, m01, m02, m03, m04 = 1.0, 0.0, 0.0, 0.0, 0.0  # M = rows 0, 1 of F, starting at the identity
    m10, m11, m12, m13, m14 = 0.0, 1.0, 0.0, 0.0, 0.0
    p, q, dp, dq, lam = X[j, 0], X[j, 1], X[j, 2], X[j, 3], X[j, 4]
    lv = lam * v
    for _ in range(N_SUBSTEPS):
        # M <- (I + h A) M with A the Jacobian of (14): rows 0, 1 are
        # [q lv + 2 p w, p lv + p w, 1, 0, p q v] and [q w, 2 q lv + p w, 0, 1, q^2 v]
        b00 = h * (q * lv + 2 * p * w)
        b01 = h * (p * lv + p * w)
        b10 = h * (q * w)
        b11 = h * (2 * q * lv + p * w)
        m00, m10 = m00 + b00 * m00 + b01 * m10, m10 + b10 * m00 + b11 * m10
        m01, m11 = m01 + b00 * m01 + b01 * m11, m11 + b10 * m01 + b11 * m11
        m02, m12 = m02 + b00 * m02 + b01 * m12 + h, m12 + b10 * m02 + b11 * m12
        m03, m13 = m03 + b00 * m03 + b01 * m13, m13 + b10 * m03 + b11 * m13 + h
        m04, m14 = m04 + b00 * m04 + b01 * m14 + h * (p * q * v), m14 + b10 * m04 + b11 * m14 + h * (q * q * v)
        pq = p * q
        p, q = p + h * (pq * lv + (1 + p * p) * w + dp), q + h * (q * q * lv + pq * w + dq)
    X[j, 0] = p
    X[j, 1] = q
    # C <- F C F^T + Q, F = [M; 0 I]: rows 0, 1 of F C are M C, rows 2..4 those of C; then
    # columns 0, 1 of (F C) F^T are (F C) M^T, columns 2..4 those of F C (so C[2:, 2:] stays)
    M0 = (m00, m01, m02, m03, m04)
    M1 = (m10, m11, m12, m13, m14)
    fc0 = _row_times(M0, C, j)
    fc1 = _row_times(M1, C, j)
    C[j, 0, 0], C[j, 0, 1], C[j, 0, 2], C[j, 0, 3], C[j, 0, 4] = _dot(fc0, M0), _dot(fc0, M1), fc0[2], fc0[3], fc0[4]
    C[j, 1, 0], C[j, 1, 1], C[j, 1, 2], C[j, 1, 3], C[j, 1, 4] = _dot(fc1, M0), _dot(fc1, M1), fc1[2], fc1[3], fc1[4]
    for r in range(2, 5):
        row = (C[j, r, 0], C[j, r, 1], C[j, r, 2], C[j, r, 3], C[j, r, 4])
        C[j, r, 0] = _dot(row, M0)
        C[j, r, 1] = _dot(row, M1)
    qd = P[j, DPSD] * T
    C[j, 2, 2] += qd
    C[j, 3, 3] += qd
    C[j, 0, 0] += qd * T * T / 3
    C[j, 1, 1] += qd * T * T / 3
    C[j, 0, 2] += qd * T / 2
    C[j, 2, 0] += qd * T / 2
    C[j, 1, 3] += qd * T / 2
    C[j, 3, 1] += qd * T / 2
    C[j, 4, 4] += P[j, LPSD] * T


def _predict_mean(x, v, w, T):  # pragma: no cover - compiled
    """The mean part of :func:`_predict` (the substeps of (14) on x only)."""
    h = T / N_SUBSTEPS
    for _ in range(N_SUBSTEPS):
        p, q = x[0], x[1]
        lv = x[4] * v
        pq = p * q
        x0 = x[0] + h * (pq * lv + (1 + p * p) * w + x[2])
        x1 = x[1] + h * (q * q * lv + pq * w + x[3])
        x[0] = x0
        x[1] = x1


def _update(P, j, X, C, z0, z1, valid):  # pragma: no cover - compiled
    """sampled.update in place on X[j], C[j], then lam kept in its projection set (scalars, as :func:`_predict`)."""
    if valid:
        s00 = C[j, 0, 0] + P[j, MV0]
        s01 = C[j, 0, 1]
        s10 = C[j, 1, 0]
        s11 = C[j, 1, 1] + P[j, MV1]
        det = s00 * s11 - s01 * s10
        i00, i01, i10, i11 = s11 / det, -s01 / det, -s10 / det, s00 / det
        # K = C[:, :2] S^-1 (5 x 2), and the rows 0, 1 of C before the update
        c0 = (C[j, 0, 0], C[j, 1, 0], C[j, 2, 0], C[j, 3, 0], C[j, 4, 0])
        c1 = (C[j, 0, 1], C[j, 1, 1], C[j, 2, 1], C[j, 3, 1], C[j, 4, 1])
        K0 = (c0[0] * i00 + c1[0] * i10, c0[1] * i00 + c1[1] * i10, c0[2] * i00 + c1[2] * i10,
              c0[3] * i00 + c1[3] * i10, c0[4] * i00 + c1[4] * i10)
        K1 = (c0[0] * i01 + c1[0] * i11, c0[1] * i01 + c1[1] * i11, c0[2] * i01 + c1[2] * i11,
              c0[3] * i01 + c1[3] * i11, c0[4] * i01 + c1[4] * i11)
        R0 = (C[j, 0, 0], C[j, 0, 1], C[j, 0, 2], C[j, 0, 3], C[j, 0, 4])
        R1 = (C[j, 1, 0], C[j, 1, 1], C[j, 1, 2], C[j, 1, 3], C[j, 1, 4])
        n0 = z0 - X[j, 0]
        n1 = z1 - X[j, 1]
        for r in range(5):
            X[j, r] += K0[r] * n0 + K1[r] * n1
        # C - K C[:2, :], symmetrized
        for r in range(5):
            for c in range(r, 5):
                d_rc = C[j, r, c] - (K0[r] * R0[c] + K1[r] * R1[c])
                d_cr = C[j, c, r] - (K0[c] * R0[r] + K1[c] * R1[r])
                C[j, r, c] = 0.5 * (d_rc + d_cr)
                C[j, c, r] = C[j, r, c]
    hs = P[j, HS]
    X[j, 4] = hs * min(max(hs * X[j, 4], P[j, LLO]), P[j, LHI])


def _decay(P, j, t):  # pragma: no cover - compiled
    """``e^{-l t}`` per coordinate, the factor of (17) and (S1) (one exp when l is the same on both)."""
    d0 = np.exp(-P[j, DC0] * t)
    return d0, (d0 if P[j, DC1] == P[j, DC0] else np.exp(-P[j, DC1] * t))


def _decay_differs(P, j):  # pragma: no cover - compiled
    """Follower j's l is not follower j - 1's (so :func:`_decay` of j - 1 cannot be reused)."""
    return P[j, DC0] != P[j - 1, DC0] or P[j, DC1] != P[j - 1, DC1]


def _side(P, j, d0, d1):  # pragma: no cover - compiled
    """funnel.per_side_bounds (S1) from the decay factors: (lo0, lo1, hi0, hi1)."""
    return (-((P[j, CL0] - P[j, RI0]) * d0 + P[j, RI0]), -((P[j, CL1] - P[j, RI1]) * d1 + P[j, RI1]),
            (P[j, CH0] - P[j, RI0]) * d0 + P[j, RI0], (P[j, CH1] - P[j, RI1]) * d1 + P[j, RI1])


def _rho(P, j, d0, d1):  # pragma: no cover - compiled
    """funnel.performance (17) from the decay factors: (rho0, rho1); the floors r come packed (funnel.rho_floor)."""
    r0, r1 = P[j, FL0], P[j, FL1]
    return (1.0 - r0) * d0 + r0, (1.0 - r1) * d1 + r1


def _paper_funnel(P, j, d0, d1):  # pragma: no cover - compiled
    """(16)-(17) from the decay factors: (lo0, lo1, hi0, hi1)."""
    rho0, rho1 = _rho(P, j, d0, d1)
    return -P[j, CL0] * rho0, -P[j, CL1] * rho1, P[j, CH0] * rho0, P[j, CH1] * rho1


def _command(P, j, x, C44, d0, d1, T):  # pragma: no cover - compiled
    """sampled.command (S4)-(S6) with sampled.contraction_needed (S5); ``C44`` the variance of lam,
    ``d0, d1`` the decay factors at the next frame's time (:func:`_decay` at t + T)."""
    lo0, lo1, hi0, hi1 = _side(P, j, d0, d1)
    e0 = x[0] - P[j, S0]
    e1 = x[1] - P[j, S1]
    kap = P[j, KAPPA]
    b0 = -lo0 if e0 < 0 else hi0
    b1 = -lo1 if e1 < 0 else hi1
    need0 = 1.0 - P[j, BETA] * b0 / abs(e0) if abs(e0) > 0 else 0.0
    need1 = 1.0 - P[j, BETA] * b1 / abs(e1) if abs(e1) > 0 else 0.0
    k0 = min(max(kap, need0), 1.0)
    k1 = min(max(kap, need1), 1.0)
    hs = P[j, HS]
    vb_fb, w_fb = _solve(x[0], x[1], -(k0 / T) * e0, -(k1 / T) * e1, hs)
    vb_ff, w_ff = _solve(x[0], x[1], -x[2], -x[3], hs)
    a = hs * x[4]
    lam_hat = hs * min(max(a, P[j, LLO]), P[j, LHI])
    cautious = a + np.sqrt(max(C44, 0.0))
    lam_c = hs * min(max(cautious, P[j, LLO]), P[j, LHI])
    return vb_fb / lam_c + vb_ff / lam_hat, w_fb + w_ff


def _clip(x, lo, hi):  # pragma: no cover - compiled
    return min(max(x, lo), hi)


def _saturate(P, j, v, w, pv, pw, dt):  # pragma: no cover - compiled
    """loop.saturate: (v, w, saturated)."""
    v = v if np.isfinite(v) else 0.0
    w = w if np.isfinite(w) else 0.0
    fv = P[j, VMAX] / abs(v) if abs(v) > 0 else np.inf
    fw = P[j, WMAX] / abs(w) if abs(w) > 0 else np.inf
    f = min(1.0, min(fv, fw))
    ov, ow = v * f, w * f
    dt = dt if np.isfinite(dt) else 0.0
    ov = _clip(ov, pv - P[j, AMAX] * dt, pv + P[j, AMAX] * dt)
    ow = _clip(ow, pw - P[j, ALMAX] * dt, pw + P[j, ALMAX] * dt)
    ov = _clip(ov, -P[j, VMAX], P[j, VMAX])
    ow = _clip(ow, -P[j, WMAX], P[j, WMAX])
    sat = (abs(ov - v) > 1e-12 * (1 + abs(v))) or (abs(ow - w) > 1e-12 * (1 + abs(w)))
    return ov, ow, sat


# ---------------------------------------------------------------- the plant
def _arc(x, y, th, c, s, v, w, dt, sh, ch):  # pragma: no cover - compiled
    """geometry.unicycle_arc with (c, s) = (cos, sin) of the heading carried by rotation: the new (x, y, th, c, s).

    ``chord = v dt sin(h)/h`` along ``theta + h``, ``h = w dt / 2``, with ``sh, ch = sin h, cos h``
    given (:func:`_half_turn`); the heading's cosine and sine turn by ``2h`` through the
    angle-sum formulas, so the camera needs no trigonometry.
    """
    half = 0.5 * w * dt
    if half == 0.0:
        return x + v * dt * c, y + v * dt * s, th, c, s
    chord = v * dt * (sh / half)
    cm = c * ch - s * sh  # cos, sin of theta + h
    sm = s * ch + c * sh
    return x + chord * cm, y + chord * sm, th + w * dt, cm * ch - sm * sh, sm * ch + cm * sh


def _half_turn(trig, i, w, dt):  # pragma: no cover - compiled
    """``sin h, cos h`` of robot i's half turn ``h = w dt / 2``, kept in ``trig[i] = (h, sin h, cos h)``:
    the pieces of a frame mostly share their length, and the command is held over them."""
    half = 0.5 * w * dt
    if half != trig[i, 0]:
        trig[i, 0] = half
        trig[i, 1] = np.sin(half)
        trig[i, 2] = np.cos(half)
    return trig[i, 1], trig[i, 2]


def _relative(lx, ly, fx, fy, c, s):  # pragma: no cover - compiled
    """geometry.relative_pose (2), (4): the leader's (x_lf, y_lf) in the follower's frame (c, s of its heading)."""
    dx = lx - fx
    dy = ly - fy
    return c * dx + s * dy, -s * dx + c * dy


def _sees(xr, p, q, fov):  # pragma: no cover - compiled
    """camera.visible: in front of the camera and inside the image; ``fov`` = (p_min, p_max, q_min, q_max)."""
    return (xr > 0) and (p >= fov[0]) and (p <= fov[1]) and (q >= fov[2]) and (q <= fov[3])


# ---------------------------------------------------------------- one run
def _workspace(F, N, L):  # pragma: no cover - compiled
    """The state of one run (LoopState, the plant, the detector's buffers), allocated outside :func:`_run`."""
    return (np.empty((N, 3)), np.empty((N, 2)), np.empty((N, 2)), np.empty(F), np.empty(F), np.empty(F),
            np.empty((F, 2)), np.empty(F, np.int64), np.empty((F, 2)), np.empty((F, 5)), np.empty((F, 5, 5)),
            np.empty(F, np.bool_), np.empty((F, L + 1, 2)), np.empty((F, L + 1, 2)), np.empty(F, np.int64),
            np.empty(F), np.empty(F, np.bool_), np.empty(F, np.int64), np.empty(5), np.empty((N, 3)))


def _run(prm, poses0, fol, lead, driven, cam, fov, T, latency, quantize, start, seg_dt, seg_drv, seg_rec, t_out,
         tail, noise, unif, noise_px, burst_len, p_start, out,
         poses, heading, u, t_prev, lam_hat, rate_prev, cmd, lost, s_last, X, C, started, hist, ring, bursts,
         lam_out, clamped, last_above, xv, trig):  # pragma: no cover - compiled
    """One formation through every frame; writes its metrics (F, len(METRICS)) into ``out``.

    Compiled without numba's reference counting (it allocates nothing: :func:`_workspace`
    does), so that the inlined helpers cost no atomic operations on the arrays they are given.
    """
    F = fol.shape[0]
    N = poses0.shape[0]
    n_frames = start.shape[0] - 1
    L = latency
    for i in range(N):
        for c in range(3):
            poses[i, c] = poses0[i, c]
        heading[i, 0] = np.cos(poses[i, 2])  # cos and sin of each robot's theta, carried along the arcs
        heading[i, 1] = np.sin(poses[i, 2])
        u[i, 0] = 0.0
        u[i, 1] = 0.0
        trig[i, 0] = 0.0  # h = 0: sin 0, cos 0
        trig[i, 1] = 0.0
        trig[i, 2] = 1.0
    fv = (fov[0, 0], fov[0, 1], fov[1, 0], fov[1, 1])
    # loop state (control.loop.initial_state), per follower
    for j in range(F):
        t_prev[j] = np.nan
        lam_hat[j] = _project(prm[j, LAM0], prm[j, HS], prm[j, LLO], prm[j, LHI])
        rate_prev[j] = 0.0
        lost[j] = 0
        started[j] = False
        bursts[j] = 0
        lam_out[j] = 0.0
        clamped[j] = False
        last_above[j] = -1
        for c in range(2):
            cmd[j, c] = 0.0
            s_last[j, c] = np.nan
            for r in range(L + 1):
                hist[j, r, c] = 0.0
                ring[j, r, c] = np.nan  # the measurement buffer of the latency
        for r in range(5):
            X[j, r] = 0.0
            for c in range(5):
                C[j, r, c] = 1.0 if r == c else 0.0
        # metrics accumulators
        for m in range(out.shape[1]):
            out[j, m] = 0.0
        out[j, M_RATIO] = -np.inf
        out[j, M_PRATIO] = -np.inf
        out[j, M_MAXERR] = -np.inf
    n_tail = 0
    for i in range(tail.shape[0]):
        n_tail += tail[i]
    fx, fy, cx, cy = cam[0], cam[1], cam[2], cam[3]
    for k in range(n_frames):
        t = k * T
        slot = k % (L + 1)  # this frame's measurement; the one taken L frames ago is the oldest
        oldest = (slot + 1) % (L + 1)
        for j in range(F):
            # ---- camera and detector (sim.sampled) ----
            a, f = lead[j], fol[j]
            xr, yr = _relative(poses[a, 0], poses[a, 1], poses[f, 0], poses[f, 1], heading[f, 0], heading[f, 1])
            p = -yr / xr
            q = prm[j, HGT] / xr
            if j == 0 or _decay_differs(prm, j):  # followers mostly share l: one exp per frame
                d0, d1 = _decay(prm, j, t)
                n0, n1 = _decay(prm, j, t + T)
            seen = _sees(xr, p, q, fv)
            if not seen:
                p = 0.0
                q = 0.0
            m0 = p * fx + cx + noise[k, j, 0] * noise_px
            m1 = q * fy + cy + noise[k, j, 1] * noise_px
            if quantize:
                m0 = np.rint(m0)
                m1 = np.rint(m1)
            if bursts[j] == 0 and unif[k, j] < p_start:
                bursts[j] = burst_len
            dropped = bursts[j] > 0
            bursts[j] = max(bursts[j] - 1, 0)
            if seen and not dropped:
                ring[j, slot, 0] = (m0 - cx) / fx
                ring[j, slot, 1] = (m1 - cy) / fy
            else:
                ring[j, slot, 0] = np.nan
                ring[j, slot, 1] = np.nan
            if k >= L:
                z0 = ring[j, oldest, 0]
                z1 = ring[j, oldest, 1]
            else:
                z0 = np.nan
                z1 = np.nan
            # ---- controller (control.loop.loop_step) ----
            law = int(prm[j, LAW])
            hs = prm[j, HS]
            e0 = z0 - prm[j, S0]
            e1 = z1 - prm[j, S1]
            valid = (e0 >= -prm[j, CL0]) and (e0 <= prm[j, CH0]) and (e1 >= -prm[j, CL1]) and (e1 <= prm[j, CH1])
            lost[j] = 0 if valid else lost[j] + 1
            within = lost[j] <= prm[j, MAXLOST]
            ov, ow = 0.0, 0.0
            cl = False
            lo_ = 0.0
            gap = t - t_prev[j] if np.isfinite(t_prev[j]) else 0.0
            lh = _project(lam_hat[j] + gap * rate_prev[j], hs, prm[j, LLO], prm[j, LHI])
            lam_pred = prm[j, LIBVS] if law == 2 else lh
            sp0, sp1 = s_last[j, 0], s_last[j, 1]
            lv = lam_pred * cmd[j, 0]
            pq = sp0 * sp1
            c0 = sp0 + gap * (pq * lv + (1 + sp0 * sp0) * cmd[j, 1])
            c1 = sp1 + gap * (sp1 * sp1 * lv + pq * cmd[j, 1])
            su0 = z0 if valid else c0
            su1 = z1 if valid else c1
            if valid:
                s_last[j, 0] = z0
                s_last[j, 1] = z1
            elif law != 1:
                s_last[j, 0] = c0
                s_last[j, 1] = c1
            rate = 0.0
            if law == 0:
                ov, ow, r, cl = _ppc(prm, j, su0, su1, d0, d1, lh)
                rate = r if valid else 0.0
                lo_ = lh
            elif law == 2:
                vb, ow = _solve(su0, su1, -prm[j, IBVS] * (su0 - prm[j, S0]), -prm[j, IBVS] * (su1 - prm[j, S1]), hs)
                ov = vb / prm[j, LIBVS]
                lo_ = prm[j, LIBVS]
            else:
                _predict(prm, j, X, C, hist[j, 0, 0], hist[j, 0, 1], T)
                if valid and not started[j]:
                    X[j, 0] = z0
                    X[j, 1] = z1
                    X[j, 2] = 0.0
                    X[j, 3] = 0.0
                    X[j, 4] = prm[j, LAM0]
                    for r in range(5):
                        for cc in range(5):
                            C[j, r, cc] = 0.0
                    C[j, 0, 0] = max(prm[j, MV0], prm[j, MV1])
                    C[j, 1, 1] = C[j, 0, 0]
                    C[j, 2, 2] = 0.25
                    C[j, 3, 3] = 0.25
                    C[j, 4, 4] = ((prm[j, LHI] - prm[j, LLO]) / 2) ** 2
                _update(prm, j, X, C, z0 if valid else 0.0, z1 if valid else 0.0, valid and started[j])
                started[j] = started[j] or valid
                # to the present: F keeps the lam row of the identity, so of the covariance
                # only lam's variance is used, and it grows by the process noise alone
                for r in range(5):
                    xv[r] = X[j, r]
                for jj in range(1, L + 1):
                    _predict_mean(xv, hist[j, jj, 0], hist[j, jj, 1], T)
                if started[j]:
                    ov, ow = _command(prm, j, xv, C[j, 4, 4] + L * prm[j, LPSD] * T, n0, n1, T)
                lo_ = xv[4]
                slo0, slo1, shi0, shi1 = _side(prm, j, d0, d1)
                ee0 = xv[0] - prm[j, S0]
                ee1 = xv[1] - prm[j, S1]
                cl = ((ee0 <= slo0) or (ee0 >= shi0) or (ee1 <= slo1) or (ee1 >= shi1)) and started[j]
            if not valid:
                mode = int(prm[j, ONLOST])
                if not within or mode == 0:
                    ov, ow = 0.0, 0.0
                elif mode == 1:
                    ov, ow = cmd[j, 0], cmd[j, 1]
            nv, nw, sat = _saturate(prm, j, ov, ow, cmd[j, 0], cmd[j, 1], T)
            for jj in range(L):
                hist[j, jj, 0] = hist[j, jj + 1, 0]
                hist[j, jj, 1] = hist[j, jj + 1, 1]
            hist[j, L, 0] = nv
            hist[j, L, 1] = nw
            cmd[j, 0] = nv
            cmd[j, 1] = nw
            t_prev[j] = t
            lam_hat[j] = lh
            rate_prev[j] = rate
            lam_out[j] = lo_
            clamped[j] = cl
            out[j, M_LOST] += 0.0 if valid else 1.0
            out[j, M_SAT] += 1.0 if sat else 0.0
            out[j, M_CLF] += 1.0 if cl else 0.0
        # ---- hold the command, move exactly, record the true state ----
        for j in range(F):
            u[fol[j], 0] = cmd[j, 0]
            u[fol[j], 1] = cmd[j, 1]
        for e in range(start[k], start[k + 1]):
            dt = seg_dt[e]
            if dt > 0:
                for d in range(driven.shape[0]):
                    u[driven[d], 0] = seg_drv[e, d, 0]
                    u[driven[d], 1] = seg_drv[e, d, 1]
                for i in range(N):
                    sh, ch = _half_turn(trig, i, u[i, 1], dt)
                    poses[i, 0], poses[i, 1], poses[i, 2], heading[i, 0], heading[i, 1] = _arc(
                        poses[i, 0], poses[i, 1], poses[i, 2], heading[i, 0], heading[i, 1], u[i, 0], u[i, 1], dt,
                        sh, ch)
            rec = seg_rec[e]
            if rec < 0:
                continue
            # ---- SimulationResult.metrics, one output sample at a time ----
            tr = t_out[rec]
            for j in range(F):
                a, f = lead[j], fol[j]
                xr, yr = _relative(poses[a, 0], poses[a, 1], poses[f, 0], poses[f, 1], heading[f, 0], heading[f, 1])
                p = -yr / xr
                q = prm[j, HGT] / xr
                e0 = p - prm[j, S0]
                e1 = q - prm[j, S1]
                if not _sees(xr, p, q, fv):
                    out[j, M_FOV] = 1.0
                if j == 0 or _decay_differs(prm, j):
                    d0, d1 = _decay(prm, j, tr)
                plo0, plo1, phi0, phi1 = _paper_funnel(prm, j, d0, d1)
                if int(prm[j, LAW]) == 1:
                    lo0, lo1, hi0, hi1 = _side(prm, j, d0, d1)
                else:
                    lo0, lo1, hi0, hi1 = plo0, plo1, phi0, phi1
                # results.funnel_ratio on the law's funnel and on the paper's
                out[j, M_RATIO] = _nanmax(_nanmax(out[j, M_RATIO], e0 / hi0 if e0 >= 0 else e0 / lo0),
                                          e1 / hi1 if e1 >= 0 else e1 / lo1)
                out[j, M_PRATIO] = _nanmax(_nanmax(out[j, M_PRATIO], e0 / phi0 if e0 >= 0 else e0 / plo0),
                                           e1 / phi1 if e1 >= 0 else e1 / plo1)
                err = np.sqrt((e0 * fx) ** 2 + (e1 * fy) ** 2)
                out[j, M_MAXERR] = _nanmax(out[j, M_MAXERR], err)
                if tail[rec]:
                    out[j, M_STEADY] += err / n_tail
                if err > 2.0 * max(prm[j, RI0] * fx, prm[j, RI1] * fy):
                    last_above[j] = rec
                out[j, M_CLS] += 1.0 if clamped[j] else 0.0
                out[j, M_PV] = max(out[j, M_PV], abs(cmd[j, 0]))
                out[j, M_PW] = max(out[j, M_PW], abs(cmd[j, 1]))
                if rec == t_out.shape[0] - 1:
                    out[j, M_LAM] = lam_out[j]
                    xd = prm[j, HGT] / prm[j, S1]  # camera.desired_position
                    out[j, M_FERR] = np.sqrt((xr - xd) ** 2 + (yr + prm[j, S0] * xd) ** 2)
    for j in range(F):
        n_out = t_out.shape[0]
        if last_above[j] < 0:
            out[j, M_SETTLE] = t_out[0]
        elif last_above[j] == n_out - 1:
            out[j, M_SETTLE] = np.nan
        else:
            out[j, M_SETTLE] = t_out[last_above[j] + 1]


def _nanmax(a, b):  # pragma: no cover - compiled
    """np.max: NaN wins."""
    if np.isnan(a) or np.isnan(b):
        return np.nan
    return max(a, b)


def _batch(prm, poses0, fol, lead, driven, cam, fov, T, latency, quantize, start, seg_dt, seg_drv, seg_rec, t_out,
           tail, noise, unif, noise_px, burst_len, p_start, out):  # pragma: no cover - compiled
    F, N = fol.shape[0], poses0.shape[1]
    for b in numba.prange(prm.shape[0]):
        ws = _workspace(F, N, latency)
        _run(prm[b], poses0[b], fol, lead, driven, cam, fov, T, latency, quantize, start, seg_dt, seg_drv, seg_rec,
             t_out, tail, noise[b], unif[b], noise_px[b], burst_len[b], p_start[b], out[b], *ws)


if HAVE_NUMBA:
    # fused multiply-adds, reciprocal multiplication for division, no signed zeros: about 10 % less
    # time (measured A/B); no 'nnan'/'ninf', so the NaN and infinity checks of the edges stay exact
    _jit = dict(error_model="numpy", cache=True, fastmath={"contract", "arcp", "nsz"})
    # _run and its helpers (inlined by numba itself) run without reference counting: with it, every
    # array handed to a helper costs two atomic operations (measured: a third of the run time)
    for _name in ("_solve", "_project", "_ppc", "_row_times", "_dot", "_predict", "_predict_mean", "_update", "_decay",
                  "_decay_differs", "_side", "_rho", "_paper_funnel", "_command", "_clip", "_saturate", "_arc",
                  "_half_turn", "_relative", "_sees", "_nanmax"):
        globals()[_name] = numba.njit(inline="always", _nrt=False, **_jit)(globals()[_name])
    _run = numba.njit(_nrt=False, **_jit)(_run)
    _workspace = numba.njit(**_jit)(_workspace)
    _batch = numba.njit(parallel=True, **_jit)(_batch)


_SCHEDULES: dict = {}


def _metrics(formation: Formation, prm: Array, latency: int, poses0: Array, duration: float, frame_rate_hz: float,
             output_rate_hz: float, noise: Array, unif: Array, meas, parallel: bool = True) -> Array:
    """Metrics (B, F, len(:data:`METRICS`)) of B runs; ``noise`` (B, frames, F, 2), ``unif`` (B, frames, F)."""
    if not HAVE_NUMBA:
        raise ImportError("the compiled engine needs numba: pip install 'visform[vision]'")
    from visform.sim.continuous import output_times
    from visform.sim.sampled import frame_schedule

    profiles = tuple((p.times.tobytes(), p.values.tobytes()) for p in formation.profiles)
    key = (duration, frame_rate_hz, output_rate_hz, profiles)
    if key not in _SCHEDULES:  # the same for every chunk of a sweep
        t_out = output_times(duration, output_rate_hz)
        _SCHEDULES.clear()
        _SCHEDULES[key] = (t_out, frame_schedule(formation, duration, frame_rate_hz, t_out))
    t_out, sched = _SCHEDULES[key]
    tail = t_out >= t_out[-1] - 0.1 * (t_out[-1] - t_out[0]) - 1e-12
    B, F = prm.shape[:2]
    cam = formation.camera
    out = np.empty((B, F, len(METRICS)))
    vec = lambda a, dtype: np.ascontiguousarray(np.broadcast_to(np.asarray(a, dtype), (B,)))  # noqa: E731
    shared = (formation.followers.astype(np.int64), formation.leaders_of_followers.astype(np.int64),
              formation.driven.astype(np.int64), np.array([cam.fx, cam.fy, cam.cx, cam.cy], float),
              np.ascontiguousarray(cam.fov()), 1.0 / frame_rate_hz, int(latency), bool(meas.quantize),
              sched.start.astype(np.int64), sched.dt.astype(float), np.ascontiguousarray(sched.driven, float),
              sched.record.astype(np.int64), t_out, tail)
    prm, poses0 = np.ascontiguousarray(prm), np.ascontiguousarray(poses0, float)
    noise, unif = np.ascontiguousarray(noise, float), np.ascontiguousarray(unif, float)
    noise_px = vec(meas.noise_px, float)
    burst = vec(meas.dropout_burst_frames, np.int64)
    p_start = vec(meas.burst_start_prob(), float)
    if parallel:
        _batch(prm, poses0, *shared, noise, unif, noise_px, burst, p_start, out)
    else:
        for b in range(B):
            _run(prm[b], poses0[b], *shared, noise[b], unif[b], noise_px[b], burst[b], p_start[b], out[b],
                 *_workspace(F, poses0.shape[1], int(latency)))
    return out


def follower_metrics(scenarios, rngs, poses0=None, parallel: bool = True) -> list[dict[str, dict]]:
    """``SimulationResult.metrics()["followers"]`` of sampled-mode scenarios run in one compiled batch.

    The scenarios must share :func:`visform.sim.batch_key` and use the geometric detector
    model; ``rngs`` holds one Generator per run (drawn as the numpy engine draws them) and
    ``poses0`` (B, N, 3), if given, replaces the scenarios' start poses. A scenario object
    given several times (a sweep's runs that differ only in their start) is packed once.
    ``parallel``: the runs go over all cores (numba threads); else one after the other.
    """
    from visform.sim import batch_key
    from visform.sim.sampled import MeasurementModel, draw_noise, n_frames_of

    if len({batch_key(s) for s in {id(s): s for s in scenarios}.values()}) > 1:
        raise ValueError("scenarios in one batch must share the tree, timing, latency and measurement kind")
    s0 = scenarios[0]
    sp = s0.spec
    if sp.sim.mode != "sampled" or sp.measurement.source != "geometric":
        raise ValueError("the compiled engine runs sampled-mode scenarios with source = 'geometric'")
    packed: dict[int, tuple] = {}
    for s in scenarios:
        if id(s) not in packed:
            lp = s.loop_params()
            packed[id(s)] = (pack(lp, s.formation.height), tuple(LAWS[i] for i in lp.law), lp.latency)
    prm = np.stack([packed[id(s)][0] for s in scenarios])
    fm = s0.formation
    F = len(fm.followers)
    n_frames = n_frames_of(sp.duration, sp.sim.frame_rate_hz)
    B = len(scenarios)
    noise, unif = np.empty((B, n_frames, F, 2)), np.empty((B, n_frames, F))
    for b, r in enumerate(rngs):
        draw_noise(r, n_frames, F, out=(noise[b], unif[b]))
    meas = MeasurementModel(np.array([s.spec.measurement.noise_px for s in scenarios]), sp.measurement.quantize,
                            np.array([s.spec.measurement.dropout_prob for s in scenarios]),
                            np.array([s.spec.measurement.dropout_burst_frames for s in scenarios]))
    poses0 = np.stack([s.poses0 for s in scenarios]) if poses0 is None else np.asarray(poses0, float)
    out = _metrics(fm, prm, packed[id(s0)][2], poses0, sp.duration, sp.sim.frame_rate_hz, sp.sim.output_rate_hz,
                   noise, unif, meas, parallel)
    results = []
    for b, s in enumerate(scenarios):
        laws = packed[id(s)][1]
        h = s.formation.height
        rows = {}
        for j, name in enumerate(fm.follower_names):
            m = dict(zip(METRICS, out[b, j].tolist()))
            rows[name] = {
                "leader": fm.names[fm.leaders_of_followers[j]],
                "fov_violated": bool(m["fov_violated"]),
                "law": laws[j],
                "max_funnel_ratio": m["max_funnel_ratio"],
                "max_paper_funnel_ratio": m["max_paper_funnel_ratio"],
                "steady_state_error_px": m["steady_state_error_px"],
                "settling_time_s": None if np.isnan(m["settling_time_s"]) else m["settling_time_s"],
                "max_error_px": m["max_error_px"],
                "lambda_hat_final": m["lambda_hat_final"],
                "lambda_true": float(1.0 / h[j]),
                "formation_error_final_m": m["formation_error_final_m"],
                "funnel_clamped_samples": int(m["funnel_clamped_samples"]),
                "funnel_clamped_frames": int(m["funnel_clamped_frames"]),
                "lost_frames": int(m["lost_frames"]),
                "saturated_fraction": m["saturated_frames"] / n_frames,
                "peak_abs_v": m["peak_abs_v"],
                "peak_abs_omega": m["peak_abs_omega"],
            }
        results.append(rows)
    return results


__all__ = ["HAVE_NUMBA", "METRICS", "follower_metrics", "pack"]
