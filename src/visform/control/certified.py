"""The certified sampled law (``law = "certified"``), derived in docs/certified.md.

The sampled law's filter and command (S2)-(S6) give a *nominal* command; this module turns it
into one whose worst case is inside the funnel, from bounds the user declares: the interval of h,
the leader's speed, the latency, a hard bound on the measurement error, the actuator limits and
the velocity loop's first-order lag.

* (C1) A set-membership estimate: a box that contains the true feature at the present frame, the
  measurement's box ``z +- n`` (``n`` the declared error bound) carried from its capture time to
  the present through the commands sent since (:func:`propagate_box_k`), intersected with the
  previous frame's box carried one frame (:func:`frame_reach_k` gives both). An empty
  intersection means a declared bound is wrong: counted (``inconsistent``), the measurement's
  box kept.
* (C2) A validated one-frame enclosure: for a box ``E`` of the feature at ``t_k`` and any
  command ``u`` in the limits, every trajectory of (14) with ``1/h`` in its interval, any leader
  heading and speed up to the bound, and the velocity loop's lag, satisfies for ``t`` in the frame

      e(t) in (E - s*) + (t/T) Lin(u, lam) + [-R, R]                                      (C2)

  with ``Lin`` linear in ``u`` and in ``lam``, and ``R`` independent of ``u``
  (:func:`frame_reach_k`).
* (C3) The certificate: a command is certified when, for both ends of the ``1/h`` interval,
  the end box widened by ``2 R`` lies in the funnel at ``t_{k+2}`` (so the next frame's start
  condition holds), and the frame's start condition ``E - s* +- R`` in the funnel at ``t_{k+1}``
  holds. Those are half-planes in ``(v, omega)``: the law sends the certified command closest to
  the nominal one (:func:`closest_k`, exact in 2-D), else (``uncertified``, counted) the nominal command
  itself: the frame is then the sampled law's.

Scalar kernels on one follower's :data:`~visform.control.records.PARAMS` record and its state.
"""

from __future__ import annotations

import math

from visform.control.ppc import decay_k
from visform.control.sampled import sampled_funnel_d
from visform.jit import kernel

# flags a frame of the certified law leaves in the state record ("flags")
UNCERTIFIED = 1  # no command met (C3) (or no box yet): the nominal command was sent
INCONSISTENT = 2  # the measurement's box missed the prediction: a declared bound does not hold
UNMEASURED = 4  # before the first valid measurement: no box, so no certificate (counted as UNCERTIFIED too)
N_ROWS = 12  # half-planes of (C3): 2 coordinates x 2 sides x 2 ends of 1/h, and the limits' 4
ENCLOSURE_ITERATIONS = 30
TRUST = (1.0, 0.25, 0.0625)  # the trust regions of the limits' box certify_k tries, largest first


@kernel
def lag_split_k(T: float, tau: float) -> tuple[float, float, float]:
    """A first-order lag ``u_a' = (u_c - u_a) / tau`` over a frame: ``(a, b, phi)`` with
    ``int_0^T u_a = a u_c + b u_a(0)`` and ``phi`` the largest gap between ``int_0^t u_a`` and its chord
    ``(t/T) int_0^T u_a``, per unit of ``|u_a(0) - u_c|`` (docs/certified.md, C2). ``tau = 0``: ``(T, 0, 0)``."""
    a, b = lag_mean_k(T, tau)
    if not tau > 0:
        return a, b, 0.0
    ts = -tau * math.log(b / T)  # where the gap's derivative e^{-t/tau} - b/T vanishes
    phi = -tau * math.expm1(-ts / tau) - (ts / T) * b
    return a, b, max(phi, 0.0)


@kernel
def lag_mean_k(T: float, tau: float) -> tuple[float, float]:
    """``(a, b)`` of :func:`lag_split_k` alone: ``int_0^T u_a = a u_c + b u_a(0)`` (the plant's substeps need no
    more). ``tau = 0``: ``(T, 0)``."""
    if not tau > 0:
        return T, 0.0
    b = -tau * math.expm1(-T / tau)  # tau (1 - e^{-T/tau})
    return T - b, b


@kernel
def lag_splits_k(prm) -> tuple[float, float, float, float, float, float]:
    """:func:`lag_split_k` of both channels at the record's frame period, ``(av, bv, phv, aw, bw, phw)``: a frame's
    kernels take it once (with a lag, each split costs three transcendental calls)."""
    T = prm["frame_period"]
    av, bv, phv = lag_split_k(T, prm["lag"][0])
    aw, bw, phw = lag_split_k(T, prm["lag"][1])
    return av, bv, phv, aw, bw, phw


@kernel
def lag_end_k(T: float, tau: float, u_c: float, u_a: float) -> float:
    """The lagged velocity at the end of a frame with ``u_c`` held, from ``u_a`` at its start."""
    if not tau > 0:
        return u_c
    return u_c + (u_a - u_c) * math.exp(-T / tau)


@kernel
def sq_range_k(lo: float, hi: float) -> tuple[float, float]:
    """The range of ``x^2`` for ``x`` in ``[lo, hi]``."""
    a, b = lo * lo, hi * hi
    return (0.0 if lo <= 0.0 <= hi else min(a, b)), max(a, b)


@kernel
def prod_range_k(alo: float, ahi: float, blo: float, bhi: float) -> tuple[float, float]:
    """The range of ``x y`` for ``x`` in ``[alo, ahi]``, ``y`` in ``[blo, bhi]``."""
    c1, c2, c3, c4 = alo * blo, alo * bhi, ahi * blo, ahi * bhi
    return min(min(c1, c2), min(c3, c4)), max(max(c1, c2), max(c3, c4))


@kernel
def rates_k(prm, plo: float, phi: float, qlo: float, qhi: float, vm: float, wm: float):
    """Over the feature box ``[plo, phi] x [qlo, qhi]``: the ranges of ``pq``, ``p^2``, ``q^2`` (G of (23)),
    and the largest feature speed per coordinate with ``|v| <= vm``, ``|omega| <= wm``, ``|1/h| <= lam_hi``
    and the leader's image drift ``|lam f v_l|`` of (23) at its speed bound, any heading."""
    pq_lo, pq_hi = prod_range_k(plo, phi, qlo, qhi)
    p2_lo, p2_hi = sq_range_k(plo, phi)
    q2_lo, q2_hi = sq_range_k(qlo, qhi)
    lam = prm["lam_hi"]
    pq = max(abs(pq_lo), abs(pq_hi))
    qa = max(abs(qlo), abs(qhi))
    m0 = pq * lam * vm + (1.0 + p2_hi) * wm + lam * prm["leader_speed"] * qa * math.sqrt(1.0 + p2_hi)
    m1 = q2_hi * lam * vm + pq * wm + lam * prm["leader_speed"] * q2_hi
    return pq_lo, pq_hi, p2_lo, p2_hi, q2_lo, q2_hi, m0, m1


@kernel
def frame_reach_k(prm, box, va0: float, wa0: float, vm: float, wm: float, dv: float, dw: float, lag):
    """(C2) for the feature box ``box`` (2, 2) (``[coordinate, lo/hi]``) at a frame's start.

    ``va0, wa0``: the velocity at the start (after the lag), ``vm, wm``: bounds on ``|v|, |omega|``
    over the frame, ``dv, dw``: bounds on ``|u_a(0) - u_c|``, ``lag``: :func:`lag_splits_k`. Returns
    ``(ok, g00, g01, g10, g11, R0, R1)``: ``G`` at the box's centre and the remainder ``R`` of (C2) per
    coordinate. ``ok`` is False when no enclosure of the frame was found that stays on the camera's side of the
    horizon (then nothing is certified). The a-priori enclosure ``B = E + [-r, r]`` is valid once
    ``T max_B |s'| <= r`` (Picard-Lindeloef): ``r`` is grown until it is.
    """
    T = prm["frame_period"]
    hs = prm["h_sign"]
    plo, phi, qlo, qhi = box[0, 0], box[0, 1], box[1, 0], box[1, 1]
    out = rates_k(prm, plo, phi, qlo, qhi, vm, wm)
    r0, r1 = 1.05 * T * out[6] + 1e-12, 1.05 * T * out[7] + 1e-12
    ok = False
    for _ in range(ENCLOSURE_ITERATIONS):
        out = rates_k(prm, plo - r0, phi + r0, qlo - r1, qhi + r1, vm, wm)
        n0, n1 = T * out[6], T * out[7]
        if n0 <= r0 and n1 <= r1:
            ok = True
            break
        r0, r1 = 1.5 * n0 + 1e-12, 1.5 * n1 + 1e-12
    qb_lo, qb_hi = qlo - r1, qhi + r1
    if not (ok and hs * qb_lo > 0 and hs * qb_hi > 0 and math.isfinite(r0 + r1)):
        return False, 0.0, 0.0, 0.0, 0.0, math.inf, math.inf
    pq_lo, pq_hi, p2_lo, p2_hi, q2_lo, q2_hi = out[0], out[1], out[2], out[3], out[4], out[5]
    pc, qc = 0.5 * (plo + phi), 0.5 * (qlo + qhi)
    g00, g01, g10, g11 = pc * qc, 1.0 + pc * pc, qc * qc, pc * qc
    rad00 = max(pq_hi - g00, g00 - pq_lo)
    rad01 = max(1.0 + p2_hi - g01, g01 - 1.0 - p2_lo)
    rad10 = max(q2_hi - g10, g10 - q2_lo)
    lam = prm["lam_hi"]
    vl = prm["leader_speed"]
    qa = max(abs(qb_lo), abs(qb_hi))
    phv, phw = lag[2], lag[5]
    R0 = (T * (rad00 * lam * vm + rad01 * wm + lam * vl * qa * math.sqrt(1.0 + p2_hi))
          + abs(g00) * lam * dv * phv + g01 * dw * phw)
    R1 = (T * (rad10 * lam * vm + rad00 * wm + lam * vl * q2_hi)
          + g10 * lam * dv * phv + abs(g11) * dw * phw)
    return True, g00, g01, g10, g11, R0, R1


@kernel
def lin_k(g0: float, g1: float, lam: float, v: float, w: float, va0: float, wa0: float, lag) -> float:
    """``Lin`` of (C2) for one coordinate (``g0, g1`` its row of G): the feature's move over the frame
    with ``(v, omega)`` held, 1/h = ``lam``, the lag's share from the start velocity ``(va0, wa0)``
    (``lag``: :func:`lag_splits_k`)."""
    return g0 * lam * (lag[0] * v + lag[1] * va0) + g1 * (lag[3] * w + lag[4] * wa0)


@kernel
def velocity_bounds_k(prm, va0: float, wa0: float, v_prev: float, w_prev: float, trust: float):
    """The box of this frame's command (the speed limits times ``trust`` in (0, 1], and the rate limits from the last
    command) and, from it, the bounds (C2) needs: ``(ok, vlo, vhi, wlo, whi, vm, wm, dv, dw)`` (``ok`` False: the box
    is empty, the rate limits keep the command out of the trust region). Without a lag the velocity is the command,
    so ``vm`` bounds the command; with one it also bounds the velocity the frame starts with."""
    T = prm["frame_period"]
    vlo = max(-trust * prm["v_max"], v_prev - prm["a_max"] * T)
    vhi = min(trust * prm["v_max"], v_prev + prm["a_max"] * T)
    wlo = max(-trust * prm["omega_max"], w_prev - prm["alpha_max"] * T)
    whi = min(trust * prm["omega_max"], w_prev + prm["alpha_max"] * T)
    ok = vlo <= vhi and wlo <= whi
    vm = max(abs(vlo), abs(vhi))
    wm = max(abs(wlo), abs(whi))
    if prm["lag"][0] > 0:
        vm = max(vm, abs(va0))
    if prm["lag"][1] > 0:
        wm = max(wm, abs(wa0))
    dv = max(abs(va0 - vlo), abs(va0 - vhi))
    dw = max(abs(wa0 - wlo), abs(wa0 - whi))
    return ok, vlo, vhi, wlo, whi, vm, wm, dv, dw


@kernel
def propagate_box_k(prm, box, v: float, w: float, va0: float, wa0: float) -> bool:
    """The box of the feature one frame on with ``(v, omega)`` held (C1): ``box + Lin +- R`` over the
    interval of 1/h, in place. False (box left as it was) when (C2) finds no enclosure."""
    dv = abs(va0 - v)
    dw = abs(wa0 - w)
    lag = lag_splits_k(prm)
    ok, g00, g01, g10, g11, R0, R1 = frame_reach_k(prm, box, va0, wa0, max(abs(v), abs(va0)),
                                                   max(abs(w), abs(wa0)), dv, dw, lag)
    if not ok:
        return False
    hs = prm["h_sign"]
    la, lb = hs * prm["lam_lo"], hs * prm["lam_hi"]
    a0, b0 = lin_k(g00, g01, la, v, w, va0, wa0, lag), lin_k(g00, g01, lb, v, w, va0, wa0, lag)
    a1, b1 = lin_k(g10, g11, la, v, w, va0, wa0, lag), lin_k(g10, g11, lb, v, w, va0, wa0, lag)
    box[0, 0] += min(a0, b0) - R0
    box[0, 1] += max(a0, b0) + R0
    box[1, 0] += min(a1, b1) - R1
    box[1, 1] += max(a1, b1) + R1
    return True


@kernel
def _row(lp, n: int, a0: float, a1: float, c: float) -> int:
    """Append the half-plane ``a0 v + a1 omega <= c`` (skipped when it constrains nothing)."""
    if math.isinf(c) and c > 0:
        return n
    lp[n, 0], lp[n, 1], lp[n, 2] = a0, a1, c
    return n + 1


@kernel
def _violation(lp, n_f: int, v: float, w: float) -> float:
    """The largest violation of the first ``n_f`` rows (the funnel's) at ``(v, omega)``."""
    worst = -math.inf
    for i in range(n_f):
        worst = max(worst, lp[i, 0] * v + lp[i, 1] * w - lp[i, 2])
    return worst


@kernel
def closest_k(lp, n_f: int, n: int, v0: float, w0: float, sv: float, sw: float,
              vlo: float, vhi: float, wlo: float, whi: float) -> tuple[float, float, bool]:
    """The point of ``{rows 0..n_f-1 hold} and [vlo, vhi] x [wlo, whi]`` closest to ``(v0, w0)`` in the metric
    ``(dv/sv)^2 + (dw/sw)^2``: ``(v, omega, True)``; when that set is empty, the point of the box with the smallest
    largest violation among the candidates, ``(v, omega, False)``.

    In 2-D the closest point is the nominal one, a projection onto one constraint line, or a vertex of two:
    every candidate (clipped into the box) is tried, ``n`` rows (the funnel's ``n_f`` then the box's).
    """
    tol = 1e-12
    best_d, bv, bw = math.inf, 0.0, 0.0
    fb_viol, fv, fw = math.inf, 0.0, 0.0
    n_c = 1 + n + n * (n - 1) // 2
    for c in range(n_c):
        if c == 0:
            v, w = v0, w0
        elif c <= n:
            i = c - 1
            a0, a1, cc = lp[i, 0], lp[i, 1], lp[i, 2]
            den = a0 * a0 * sv * sv + a1 * a1 * sw * sw
            if not den > 0:
                continue
            step = (cc - a0 * v0 - a1 * w0) / den
            v, w = v0 + sv * sv * a0 * step, w0 + sw * sw * a1 * step
        else:
            k = c - 1 - n  # the k-th pair (i, j), i < j
            i = 0
            while k >= n - 1 - i:
                k -= n - 1 - i
                i += 1
            j = i + 1 + k
            det = lp[i, 0] * lp[j, 1] - lp[i, 1] * lp[j, 0]
            if not abs(det) > 1e-300:
                continue
            v = (lp[i, 2] * lp[j, 1] - lp[i, 1] * lp[j, 2]) / det
            w = (lp[i, 0] * lp[j, 2] - lp[i, 2] * lp[j, 0]) / det
        if not (math.isfinite(v) and math.isfinite(w)):
            continue
        v = min(max(v, vlo), vhi)
        w = min(max(w, wlo), whi)
        viol = _violation(lp, n_f, v, w)
        if viol <= tol * (1.0 + abs(v) + abs(w)):
            d = ((v - v0) / sv) ** 2 + ((w - w0) / sw) ** 2
            if d < best_d:
                best_d, bv, bw = d, v, w
        elif viol < fb_viol:
            fb_viol, fv, fw = viol, v, w
    if best_d < math.inf:
        return bv, bw, True
    return fv, fw, False


@kernel
def _funnel_rows(prm, lp, n: int, box, g00: float, g01: float, g10: float, g11: float, R0: float, R1: float,
                 margin: float, va0: float, wa0: float, lo0: float, lo1: float, hi0: float, hi1: float, lag) -> int:
    """The 8 half-planes of (C3): for both ends of 1/h and both coordinates, ``(E - s*) + Lin +- margin R``
    inside ``[lo, hi]`` (``lag``: :func:`lag_splits_k`)."""
    av, bv, aw, bw = lag[0], lag[1], lag[3], lag[4]
    hs = prm["h_sign"]
    e0lo, e0hi = box[0, 0] - prm["s_star"][0], box[0, 1] - prm["s_star"][0]
    e1lo, e1hi = box[1, 0] - prm["s_star"][1], box[1, 1] - prm["s_star"][1]
    for end in range(2):
        lam = hs * (prm["lam_lo"] if end == 0 else prm["lam_hi"])
        # coordinate 0: a . u + k0
        a0, a1, k0 = g00 * lam * av, g01 * aw, g00 * lam * bv * va0 + g01 * bw * wa0
        n = _row(lp, n, a0, a1, hi0 - margin * R0 - e0hi - k0)
        n = _row(lp, n, -a0, -a1, e0lo + k0 - margin * R0 - lo0)
        a0, a1, k1 = g10 * lam * av, g11 * aw, g10 * lam * bv * va0 + g11 * bw * wa0
        n = _row(lp, n, a0, a1, hi1 - margin * R1 - e1hi - k1)
        n = _row(lp, n, -a0, -a1, e1lo + k1 - margin * R1 - lo1)
    return n


@kernel
def start_ok_k(prm, box, R0: float, R1: float, lo0: float, lo1: float, hi0: float, hi1: float) -> bool:
    """A frame's start condition (C3): ``E - s* +- R`` inside the funnel ``[lo, hi]`` at the frame's end (the
    funnel does not grow, so then inside it all through the frame, whatever the command)."""
    return (box[0, 0] - prm["s_star"][0] - R0 >= lo0 and box[0, 1] - prm["s_star"][0] + R0 <= hi0
            and box[1, 0] - prm["s_star"][1] - R1 >= lo1 and box[1, 1] - prm["s_star"][1] + R1 <= hi1)


@kernel
def certify_k(prm, st, t: float, v_nom: float, w_nom: float) -> tuple[float, float, int]:
    """(C3) on the box ``st["box"]`` at time ``t``: the certified command closest to ``(v_nom, w_nom)`` and the
    frame's flags (0, or UNCERTIFIED with the nominal command), on the funnel (S1) with its horizon bound.

    The remainder R of (C2) grows with the speeds the frame may command, so the whole limits' box is tried first
    and then the trust regions ``TRUST`` of it (a smaller R, less authority): the first feasible one is taken.
    A certified command keeps this frame inside the funnel and the next frame's start condition (margin 2 R
    at ``t + 2 T``). Without one the nominal command goes out unchanged: a command that only keeps this frame
    safe (tried once) steered the followers of Fig. 5 far from their targets, frame after frame.
    """
    T = prm["frame_period"]
    box, lp = st["box"], st["lp"]
    va0, wa0 = st["ua"][0], st["ua"][1]
    sv = prm["v_max"] if math.isfinite(prm["v_max"]) else 1.0
    sw = prm["omega_max"] if math.isfinite(prm["omega_max"]) else 1.0
    d0, d1 = decay_k(prm, t + T)
    lo0, lo1, hi0, hi1 = sampled_funnel_d(prm, d0, d1)
    e0, e1 = decay_k(prm, t + 2 * T)
    nlo0, nlo1, nhi0, nhi1 = sampled_funnel_d(prm, e0, e1)
    lag = lag_splits_k(prm)
    for it in range(len(TRUST)):
        ok, vlo, vhi, wlo, whi, vm, wm, dv, dw = velocity_bounds_k(prm, va0, wa0, st["cmd"][0], st["cmd"][1], TRUST[it])
        if not ok:
            continue
        ok, g00, g01, g10, g11, R0, R1 = frame_reach_k(prm, box, va0, wa0, vm, wm, dv, dw, lag)
        if not (ok and start_ok_k(prm, box, R0, R1, lo0, lo1, hi0, hi1)):
            continue
        n_f = _funnel_rows(prm, lp, 0, box, g00, g01, g10, g11, R0, R1, 2.0, va0, wa0, nlo0, nlo1, nhi0, nhi1, lag)
        n = _row(lp, n_f, 1.0, 0.0, vhi)
        n = _row(lp, n, -1.0, 0.0, -vlo)
        n = _row(lp, n, 0.0, 1.0, whi)
        n = _row(lp, n, 0.0, -1.0, -wlo)
        v, w, feasible = closest_k(lp, n_f, n, v_nom, w_nom, sv, sw, vlo, vhi, wlo, whi)
        if feasible:
            return v, w, 0
    return v_nom, w_nom, UNCERTIFIED  # no certificate: the nominal (sampled law's) command


@kernel
def box_update_k(prm, st, z0: float, z1: float, valid: bool) -> int:
    """(C1) at a frame: the box of the present feature from the last one carried a frame and the
    measurement's box carried from its capture (``latency`` frames ago), and the present velocity after
    the lag, in the state record. Returns INCONSISTENT when the two boxes do not meet, else 0."""
    T = prm["frame_period"]
    box, m, hist, uah = st["box"], st["mbox"], st["hist"], st["ua_hist"]
    L = hist.shape[0] - 1
    have = st["box_on"] and propagate_box_k(prm, box, hist[L, 0], hist[L, 1], uah[L, 0], uah[L, 1])
    st["ua"][0] = lag_end_k(T, prm["lag"][0], hist[L, 0], uah[L, 0])
    st["ua"][1] = lag_end_k(T, prm["lag"][1], hist[L, 1], uah[L, 1])
    flags = 0
    if valid:
        m[0, 0], m[0, 1] = z0 - prm["noise_bound"][0], z0 + prm["noise_bound"][0]
        m[1, 0], m[1, 1] = z1 - prm["noise_bound"][1], z1 + prm["noise_bound"][1]
        carried = True
        for j in range(1, L + 1):
            carried = carried and propagate_box_k(prm, m, hist[j, 0], hist[j, 1], uah[j, 0], uah[j, 1])
        if carried:
            if have:
                lo0, hi0 = max(box[0, 0], m[0, 0]), min(box[0, 1], m[0, 1])
                lo1, hi1 = max(box[1, 0], m[1, 0]), min(box[1, 1], m[1, 1])
                if lo0 <= hi0 and lo1 <= hi1:
                    m[0, 0], m[0, 1], m[1, 0], m[1, 1] = lo0, hi0, lo1, hi1
                else:
                    flags = INCONSISTENT
            for r in range(2):
                box[r, 0], box[r, 1] = m[r, 0], m[r, 1]
            have = True
    st["box_on"] = have
    return flags
