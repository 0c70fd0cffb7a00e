"""A compiled (numba) kernel of the paper's law (25)-(27) for large batches.

The same equations as :func:`visform.control.ppc.ppc_law`, edges included (validity, the
clamp of xi, the q guard, the Lipschitz projection), as one loop over followers run in
parallel; ``tests/test_law.py`` checks it equal to the numpy reference to 1e-12. It returns
the command and the adaptation rate only (no diagnostics). Needs numba (the ``vision`` extra
brings it); :data:`HAVE_NUMBA` says whether it is there.
"""

from __future__ import annotations

import numpy as np

from visform.camera import Q_MIN
from visform.control.ppc import PROJECTION_LAYER, XI_MARGIN, LawParams

try:
    import numba

    HAVE_NUMBA = True
except ImportError:  # pragma: no cover
    HAVE_NUMBA = False


def _coordinate(e, lo, hi, rho_inf, decay, offset, t):  # pragma: no cover - compiled
    """(17), the clamp of xi, (22) and the corrected J for one image coordinate."""
    r = rho_inf / max(lo, hi)
    rho = (1.0 - r) * np.exp(-decay * t) + r
    xi = e / rho
    m = XI_MARGIN * (lo + hi)
    xi = min(max(xi, m - lo), hi - m)
    return np.log((xi + lo) / (hi - xi)) - offset, (hi + lo) / ((xi + lo) * (hi - xi) * rho)


def _kernel(s_star, C_lo, C_hi, rho_inf, decay, eps_offset, k1, k2, gamma, h_sign, lam_lo, lam_hi,
            s, t, lam_hat, v_out, w_out, rate_out):  # pragma: no cover - compiled
    n = s.shape[0]
    for i in numba.prange(n):
        ti = t[i]
        e0 = s[i, 0] - s_star[i, 0]
        e1 = s[i, 1] - s_star[i, 1]
        valid = (e0 >= -C_lo[i, 0]) and (e0 <= C_hi[i, 0]) and (e1 >= -C_lo[i, 1]) and (e1 <= C_hi[i, 1]) \
            and np.isfinite(ti)
        if not valid:
            v_out[i] = 0.0
            w_out[i] = 0.0
            rate_out[i] = 0.0
            continue
        if ti < 0.0:
            ti = 0.0
        eps0, J0 = _coordinate(e0, C_lo[i, 0], C_hi[i, 0], rho_inf[i, 0], decay[i, 0], eps_offset[i, 0], ti)
        eps1, J1 = _coordinate(e1, C_lo[i, 1], C_hi[i, 1], rho_inf[i, 1], decay[i, 1], eps_offset[i, 1], ti)
        u0 = -(k1[i, 0] / J0 + k2[i, 0] * J0) * eps0
        u1 = -(k1[i, 1] / J1 + k2[i, 1] * J1) * eps1
        p = s_star[i, 0] + e0
        q = s_star[i, 1] + e1
        if abs(q) < Q_MIN:
            q = h_sign[i] * Q_MIN
        vbar = ((1.0 + p * p) * u1 - p * q * u0) / (q * q)  # G^-1 u, (26)
        wbar = u0 - (p / q) * u1
        a = h_sign[i] * lam_hat[i]
        if not np.isfinite(a):
            a = lam_lo[i]
        a = min(max(a, lam_lo[i]), lam_hi[i])
        lam = h_sign[i] * a
        v = vbar / lam  # (25)
        rate = gamma[i] * (eps0 * J0 * p * q + eps1 * J1 * q * q) * v  # (27)
        dist = a - lam_lo[i] if h_sign[i] * rate < 0 else lam_hi[i] - a
        scale = min(max(dist / (PROJECTION_LAYER * (lam_hi[i] - lam_lo[i])), 0.0), 1.0)
        v_out[i] = v
        w_out[i] = wbar
        rate_out[i] = rate * scale


if HAVE_NUMBA:
    _coordinate = numba.njit(inline="always", error_model="numpy", fastmath={"contract", "arcp", "afn"})(_coordinate)
    _compiled = numba.njit(parallel=True, cache=True, error_model="numpy", fastmath={"contract", "arcp", "afn"})(_kernel)


def ppc_law_compiled(params: LawParams, s, t, lam_hat):
    """``(v, omega, lam_hat_rate)`` of :func:`visform.control.ppc.ppc_law` for a flat batch (n, ...)."""
    if not HAVE_NUMBA:
        raise ImportError("the compiled law needs numba: pip install 'visform[vision]'")
    s = np.ascontiguousarray(s, float)
    n = s.shape[0]
    t = np.ascontiguousarray(np.broadcast_to(np.asarray(t, float), (n,)))
    lam_hat = np.ascontiguousarray(np.broadcast_to(np.asarray(lam_hat, float), (n,)))
    P = [np.ascontiguousarray(np.broadcast_to(a, (n,) + np.shape(a)[-1:] if np.ndim(a) > 1 else (n,)), float)
         for a in params]
    v, w, r = np.empty(n), np.empty(n), np.empty(n)
    _compiled(*P, s, t, lam_hat, v, w, r)
    return v, w, r
