"""A compiled (numba) kernel of the paper's law (25)-(27) for large batches.

The same equations as :func:`visform.control.ppc.ppc_law`, edges included (validity, the
clamp of xi, the q guard, the Lipschitz projection); ``tests/test_law.py`` checks it equal to
the numpy reference to 1e-12. It returns the command and the adaptation rate only (no
diagnostics). Needs numba (the ``vision`` extra brings it); :data:`HAVE_NUMBA` says whether
it is there.

Large batches are mostly many copies of a few followers (a sweep runs the same formation
from many starts), so the kernel takes the parameters as K *sets* and, per follower, the
index of its set: a follower-step then reads its state (s, lam_hat) and one small index,
not ~250 bytes of parameters. With one time for the whole batch (lock-step), the
performance function (17) is evaluated once per set, not once per follower.

The two logarithms of (22) are most of a step's cost when taken one at a time (numba calls
libm's scalar ``log``; it vectorizes it only with Intel's SVML, which pip's llvmlite cannot
use). So a block of followers goes in three passes: a parallel loop up to the arguments of
the logarithms, numpy's SIMD ``log`` on the block, a parallel loop from there to the command.
Blocks are small enough to stay in the cache.
"""

from __future__ import annotations

import numpy as np

from visform import funnel
from visform.camera import Q_MIN
from visform.control.ppc import PROJECTION_LAYER, XI_MARGIN, LawParams

try:
    import numba

    HAVE_NUMBA = True
except ImportError:  # pragma: no cover
    HAVE_NUMBA = False

_FASTMATH = {"contract", "arcp", "afn"}
BLOCK = 1 << 16  # followers per block: its buffers (6 doubles each, 3 MiB) stay in the cache


def _rho(rho_inf, lo, hi, decay, t):  # pragma: no cover - compiled
    """(17) for one coordinate."""
    r = rho_inf / max(lo, hi)
    return (1.0 - r) * np.exp(-decay * t) + r


def _to_logs(C_lo, C_hi, rho_inf, decay, s_star, kind, s, t, rho_set, buf, arg):  # pragma: no cover - compiled
    """Pass 1: validity, (17), the clamped xi; ``arg`` gets the arguments of the logarithms of (22).

    ``buf[i] = (xi0, xi1, rho0, rho1)``, xi0 NaN where the measurement (or the time) is not valid.
    """
    shared = t.shape[0] == 1
    for i in numba.prange(s.shape[0]):
        k = kind[i]
        ti = t[0] if shared else t[i]
        lo0, hi0, lo1, hi1 = C_lo[k, 0], C_hi[k, 0], C_lo[k, 1], C_hi[k, 1]
        e0 = s[i, 0] - s_star[k, 0]
        e1 = s[i, 1] - s_star[k, 1]
        if not ((e0 >= -lo0) and (e0 <= hi0) and (e1 >= -lo1) and (e1 <= hi1) and np.isfinite(ti)):
            buf[i, 0] = np.nan
            arg[i, 0] = 1.0
            arg[i, 1] = 1.0
            continue
        if shared:
            r0, r1 = rho_set[k, 0], rho_set[k, 1]
        else:
            ti = max(ti, 0.0)
            r0 = _rho(rho_inf[k, 0], lo0, hi0, decay[k, 0], ti)
            r1 = _rho(rho_inf[k, 1], lo1, hi1, decay[k, 1], ti)
        m0 = XI_MARGIN * (lo0 + hi0)
        m1 = XI_MARGIN * (lo1 + hi1)
        xi0 = min(max(e0 / r0, m0 - lo0), hi0 - m0)
        xi1 = min(max(e1 / r1, m1 - lo1), hi1 - m1)
        buf[i, 0], buf[i, 1], buf[i, 2], buf[i, 3] = xi0, xi1, r0, r1
        arg[i, 0] = (xi0 + lo0) / (hi0 - xi0)
        arg[i, 1] = (xi1 + lo1) / (hi1 - xi1)


def _from_logs(C_lo, C_hi, s_star, eps_offset, k1, k2, gamma, h_sign, lam_lo, lam_hi, kind, s, lam_hat, buf, logs,
               v_out, w_out, rate_out):  # pragma: no cover - compiled
    """Pass 3: from the logarithms to (25)-(27): eps, the corrected J, G^-1, v, omega and the projected rate.

    Written without branches (the invalid are zeroed at the end), so that the compiler can
    run several followers per instruction; four divisions a follower.
    """
    for i in numba.prange(buf.shape[0]):
        k = kind[i]
        xi0, xi1, r0, r1 = buf[i, 0], buf[i, 1], buf[i, 2], buf[i, 3]
        valid = not np.isnan(xi0)
        lo0, hi0, lo1, hi1 = C_lo[k, 0], C_hi[k, 0], C_lo[k, 1], C_hi[k, 1]
        eps0 = logs[i, 0] - eps_offset[k, 0]
        eps1 = logs[i, 1] - eps_offset[k, 1]
        D0 = (xi0 + lo0) * (hi0 - xi0) * r0 / (hi0 + lo0)  # 1 / J, the corrected J of (22)
        D1 = (xi1 + lo1) * (hi1 - xi1) * r1 / (hi1 + lo1)
        J0 = 1.0 / D0
        J1 = 1.0 / D1
        u0 = -(k1[k, 0] * D0 + k2[k, 0] * J0) * eps0
        u1 = -(k1[k, 1] * D1 + k2[k, 1] * J1) * eps1
        p = s_star[k, 0] + (s[i, 0] - s_star[k, 0])  # s* + e, as ppc_law writes it
        q = s_star[k, 1] + (s[i, 1] - s_star[k, 1])
        hs = h_sign[k]
        q = hs * Q_MIN if abs(q) < Q_MIN else q
        iq = 1.0 / q
        vbar = ((1.0 + p * p) * u1 - p * q * u0) * (iq * iq)  # G^-1 u, (26)
        wbar = u0 - (p * iq) * u1
        lo, hi = lam_lo[k], lam_hi[k]
        a = hs * lam_hat[i]
        a = min(max(a, lo), hi) if np.isfinite(a) else lo
        v = vbar / (hs * a)  # (25)
        rate = gamma[k] * (eps0 * J0 * p * q + eps1 * J1 * q * q) * v  # (27)
        dist = a - lo if hs * rate < 0 else hi - a
        scale = min(max(dist / (PROJECTION_LAYER * (hi - lo)), 0.0), 1.0)
        v_out[i] = v if valid else 0.0
        w_out[i] = wbar if valid else 0.0
        rate_out[i] = rate * scale if valid else 0.0


if HAVE_NUMBA:
    _rho = numba.njit(inline="always", error_model="numpy", fastmath=_FASTMATH)(_rho)
    _to_logs = numba.njit(parallel=True, cache=True, error_model="numpy", fastmath=_FASTMATH)(_to_logs)
    _from_logs = numba.njit(parallel=True, cache=True, error_model="numpy", fastmath=_FASTMATH)(_from_logs)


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
    P = LawParams(*(np.ascontiguousarray(np.broadcast_to(a, (K,) + np.shape(a)[-1:] if np.ndim(a) > 1 else (K,)), float)
                    for a in params))
    rho_set = np.zeros((K, 2))
    if t.shape[0] == 1 and np.isfinite(t[0]):  # one time for the batch: (17) once per parameter set
        rho_set = funnel.performance(max(t[0], 0.0), P.rho_inf, P.C_lo, P.C_hi, P.decay)
    v, w, r = np.empty(n), np.empty(n), np.empty(n)
    buf, arg = np.empty((min(n, BLOCK), 4)), np.empty((min(n, BLOCK), 2))
    for a in range(0, n, BLOCK):
        b = min(a + BLOCK, n)
        m = b - a
        tb = t if t.shape[0] == 1 else t[a:b]
        _to_logs(P.C_lo, P.C_hi, P.rho_inf, P.decay, P.s_star, kind[a:b], s[a:b], tb, rho_set, buf[:m], arg[:m])
        np.log(arg[:m], out=arg[:m])  # numpy's SIMD logarithm, the same as ppc_law's
        _from_logs(P.C_lo, P.C_hi, P.s_star, P.eps_offset, P.k1, P.k2, P.gamma, P.h_sign, P.lam_lo, P.lam_hi,
                   kind[a:b], s[a:b], lam_hat[a:b], buf[:m], arg[:m], v[a:b], w[a:b], r[a:b])
    return v, w, r
