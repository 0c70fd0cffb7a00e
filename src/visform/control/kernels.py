"""A compiled (numba) kernel of the paper's law (25)-(27) for large batches.

The same equations as :func:`visform.control.ppc.ppc_law`, edges included (validity, the
clamp of xi, the q guard, the Lipschitz projection), as one loop over followers run in
parallel; ``tests/test_law.py`` checks it equal to the numpy reference to 1e-12. It returns
the command and the adaptation rate only (no diagnostics). Needs numba (the ``vision`` extra
brings it); :data:`HAVE_NUMBA` says whether it is there.

Large batches are mostly many copies of a few followers (a sweep runs the same formation
from many starts), so the kernel takes the parameters as K *sets* and, per follower, the
index of its set: a follower-step then reads its state (s, lam_hat) and one small index,
not ~250 bytes of parameters. With one time for the whole batch (lock-step), the
performance function (17) is evaluated once per set, not once per follower.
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

_FASTMATH = {"contract", "arcp", "afn"}


def _rho(rho_inf, lo, hi, decay, t):  # pragma: no cover - compiled
    """(17) for one coordinate."""
    r = rho_inf / max(lo, hi)
    return (1.0 - r) * np.exp(-decay * t) + r


def _kernel(s_star, C_lo, C_hi, rho_inf, decay, eps_offset, k1, k2, gamma, h_sign, lam_lo, lam_hi,
            kind, s, t, lam_hat, v_out, w_out, rate_out):  # pragma: no cover - compiled
    K = s_star.shape[0]
    n = s.shape[0]
    shared = t.shape[0] == 1
    rho_set = np.empty((K, 2))
    if shared:  # one time for the batch: (17) once per parameter set
        t0 = max(t[0], 0.0)
        for k in range(K):
            for c in range(2):
                rho_set[k, c] = _rho(rho_inf[k, c], C_lo[k, c], C_hi[k, c], decay[k, c], t0)
    for i in numba.prange(n):
        k = kind[i]
        ti = t[0] if shared else t[i]
        lo0, hi0, lo1, hi1 = C_lo[k, 0], C_hi[k, 0], C_lo[k, 1], C_hi[k, 1]
        e0 = s[i, 0] - s_star[k, 0]
        e1 = s[i, 1] - s_star[k, 1]
        if not ((e0 >= -lo0) and (e0 <= hi0) and (e1 >= -lo1) and (e1 <= hi1) and np.isfinite(ti)):
            v_out[i] = 0.0
            w_out[i] = 0.0
            rate_out[i] = 0.0
            continue
        if shared:
            r0, r1 = rho_set[k, 0], rho_set[k, 1]
        else:
            ti = max(ti, 0.0)
            r0 = _rho(rho_inf[k, 0], lo0, hi0, decay[k, 0], ti)
            r1 = _rho(rho_inf[k, 1], lo1, hi1, decay[k, 1], ti)
        # the clamp of xi, (22) and the corrected J, per coordinate
        m0 = XI_MARGIN * (lo0 + hi0)
        m1 = XI_MARGIN * (lo1 + hi1)
        xi0 = min(max(e0 / r0, m0 - lo0), hi0 - m0)
        xi1 = min(max(e1 / r1, m1 - lo1), hi1 - m1)
        a0, b0, a1, b1 = xi0 + lo0, hi0 - xi0, xi1 + lo1, hi1 - xi1
        eps0 = np.log(a0 / b0) - eps_offset[k, 0]
        eps1 = np.log(a1 / b1) - eps_offset[k, 1]
        J0 = (hi0 + lo0) / (a0 * b0 * r0)
        J1 = (hi1 + lo1) / (a1 * b1 * r1)
        u0 = -(k1[k, 0] / J0 + k2[k, 0] * J0) * eps0
        u1 = -(k1[k, 1] / J1 + k2[k, 1] * J1) * eps1
        p = s_star[k, 0] + e0
        q = s_star[k, 1] + e1
        hs = h_sign[k]
        if abs(q) < Q_MIN:
            q = hs * Q_MIN
        vbar = ((1.0 + p * p) * u1 - p * q * u0) / (q * q)  # G^-1 u, (26)
        wbar = u0 - (p / q) * u1
        lo, hi = lam_lo[k], lam_hi[k]
        a = hs * lam_hat[i]
        a = min(max(a, lo), hi) if np.isfinite(a) else lo
        v = vbar / (hs * a)  # (25)
        rate = gamma[k] * (eps0 * J0 * p * q + eps1 * J1 * q * q) * v  # (27)
        dist = a - lo if hs * rate < 0 else hi - a
        v_out[i] = v
        w_out[i] = wbar
        rate_out[i] = rate * min(max(dist / (PROJECTION_LAYER * (hi - lo)), 0.0), 1.0)


if HAVE_NUMBA:
    _rho = numba.njit(inline="always", error_model="numpy", fastmath=_FASTMATH)(_rho)
    _compiled = numba.njit(parallel=True, cache=True, error_model="numpy", fastmath=_FASTMATH)(_kernel)


def ppc_law_compiled(params: LawParams, s, t, lam_hat, kind=None):
    """``(v, omega, lam_hat_rate)`` of :func:`visform.control.ppc.ppc_law` for a flat batch of n followers.

    ``kind=None``: ``params`` are per follower (leading axis n, or broadcast to it).
    ``kind`` (n,) ints: ``params`` are K sets (leading axis K) and follower i uses set ``kind[i]``.
    ``t`` is one time for the whole batch or one per follower.
    """
    if not HAVE_NUMBA:
        raise ImportError("the compiled law needs numba: pip install 'visform[vision]'")
    s = np.ascontiguousarray(s, float)
    n = s.shape[0]
    t = np.asarray(t, float)
    t = t.reshape(1) if t.size == 1 else np.ascontiguousarray(np.broadcast_to(t, (n,)))
    lam_hat = np.ascontiguousarray(np.broadcast_to(np.asarray(lam_hat, float), (n,)))
    if kind is None:
        K, kind = n, np.arange(n, dtype=np.intp)
    else:
        kind = np.ascontiguousarray(kind, np.intp)
        K = int(np.shape(params.h_sign)[0]) if np.ndim(params.h_sign) else 1
        if kind.shape != (n,) or (kind.size and (kind.min() < 0 or kind.max() >= K)):
            raise ValueError(f"kind must hold {n} indices in [0, {K})")
    P = [np.ascontiguousarray(np.broadcast_to(a, (K,) + np.shape(a)[-1:] if np.ndim(a) > 1 else (K,)), float)
         for a in params]
    v, w, r = np.empty(n), np.empty(n), np.empty(n)
    _compiled(*P, kind, s, t, lam_hat, v, w, r)
    return v, w, r
