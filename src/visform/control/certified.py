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
from typing import NamedTuple

from visform.control.ppc import decay_k
from visform.control.records import Law
from visform.control.sampled import sampled_funnel_d
from visform.control.velocity_loop import end_range_k, loop_split_k, remainder_k
from visform.jit import kernel

LAW_CERTIFIED = int(Law.CERTIFIED)

# flags a frame of the certified law leaves in the state record ("flags")
UNCERTIFIED = 1  # no command met (C3) (or no box yet): the nominal command was sent
INCONSISTENT = 2  # the measurement's box missed the prediction: a declared bound does not hold
UNMEASURED = 4  # before the first valid measurement: no box, so no certificate (counted as UNCERTIFIED too)
N_ROWS = 12  # half-planes of (C3): 2 coordinates x 2 sides x 2 ends of 1/h, and the limits' 4
RHO0, GAMMA, J_MAX = 1e-15, 1.25, 200  # the ladder of enclosure radii (enclosure_k): 1e-15 to ~2e4 normalized units
CLOSEST_TOL = 1e-12  # a row is met by closest_k's candidate up to CLOSEST_TOL (1 + |v| + |omega|)
ROUND_REL, ROUND_ABS = 1e-9, 1e-13  # outward rounding of every bound (outward_k)
# the trust regions of the limits' box certify_box_k tries, in order: (share of v_max, share of omega_max)
TRUST = ((1.0, 1.0), (1.0, 0.25), (0.25, 1.0), (0.25, 0.25), (0.0625, 0.0625))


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
def lag_splits_k(prm):
    """The velocity loop's interval model over a frame, both channels
    (:func:`visform.control.velocity_loop.loop_split_k` at the record's frame period):
    ``(av, bv, phv, aw, bw, phw, kgv, kdv, elv, ehv, thv, kgw, kdw, elw, ehw, thw)``; ``int_0^T u_a = a u_c +
    b u_a(0)`` of the nominal member, ``ph`` the chord gap's factor of (V2), ``kg, kd`` the gain's and the dead
    time's, ``el, eh, th`` those of the end velocity (V3). A frame's kernels take it once (with a lag, each channel
    costs a few transcendental calls). The exact lag ``velocity_lag_s``: its ``(a, b, phi)``."""
    T = prm["frame_period"]
    g, d, tau = prm["loop_gain"], prm["loop_dead_time"], prm["loop_tau"]
    av, bv, phv, kgv, kdv, elv, ehv, thv = loop_split_k(T, g[0, 0], g[0, 1], d[0, 1], tau[0, 0], tau[0, 1])
    aw, bw, phw, kgw, kdw, elw, ehw, thw = loop_split_k(T, g[1, 0], g[1, 1], d[1, 1], tau[1, 0], tau[1, 1])
    return av, bv, phv, aw, bw, phw, kgv, kdv, elv, ehv, thv, kgw, kdw, elw, ehw, thw


@kernel
def end_ranges_k(prm, lag, vel) -> tuple[float, float, float, float]:
    """(V3) of both channels: the range of the velocity at a frame's end, every member, for the ranges ``vel`` of
    :func:`speeds_k` (commands, start velocities, previous commands): ``(va_lo, va_hi, wa_lo, wa_hi)``."""
    g = prm["loop_gain"]
    v0, v1 = end_range_k(g[0, 0], g[0, 1], lag[8], lag[9], lag[10], vel[2], vel[3], vel[0], vel[1], vel[8], vel[9])
    w0, w1 = end_range_k(g[1, 0], g[1, 1], lag[13], lag[14], lag[15], vel[6], vel[7], vel[4], vel[5], vel[10],
                         vel[11])
    return v0, v1, w0, w1


@kernel
def lag_end_k(T: float, tau: float, u_c: float, u_a: float) -> float:
    """The lagged velocity at the end of a frame with ``u_c`` held, from ``u_a`` at its start."""
    if not tau > 0:
        return u_c
    return u_c + (u_a - u_c) * math.exp(-T / tau)


@kernel
def outward_k(x: float) -> float:
    """The margin by which a computed bound of size ``|x|`` is widened outward (docs/certified.md, section 2,
    "Floating point"): ``ROUND_ABS + ROUND_REL |x|``, far above the rounding of the few dozen operations behind it."""
    return ROUND_ABS + ROUND_REL * abs(x)


@kernel
def sq_range_k(lo: float, hi: float) -> tuple[float, float]:
    """The range of ``x^2`` for ``x`` in ``[lo, hi]``."""
    a, b = lo * lo, hi * hi
    return (0.0 if lo <= 0.0 <= hi else min(a, b)), max(a, b)


@kernel
def prod_range_k(alo: float, ahi: float, blo: float, bhi: float) -> tuple[float, float]:
    """The range of ``x y`` for ``x`` between ``alo`` and ``ahi``, ``y`` between ``blo`` and ``bhi`` (either order)."""
    c1, c2, c3, c4 = alo * blo, alo * bhi, ahi * blo, ahi * bhi
    return min(min(c1, c2), min(c3, c4)), max(max(c1, c2), max(c3, c4))


class Rates(NamedTuple):
    """What :func:`rates_k` bounds over a feature box (numba lowers it as a tuple)."""

    pq_lo: float  # the range of p q
    pq_hi: float
    p2_lo: float  # of p^2
    p2_hi: float
    q2_lo: float  # of q^2
    q2_hi: float
    speed_p: float  # the largest feature speed per coordinate
    speed_q: float


@kernel
def rates_k(prm, plo: float, phi: float, qlo: float, qhi: float, vm: float, wm: float) -> Rates:
    """Over the feature box ``[plo, phi] x [qlo, qhi]``: the ranges of ``pq``, ``p^2``, ``q^2`` (G of (23)),
    and the largest feature speed per coordinate with ``|v| <= vm``, ``|omega| <= wm``, ``|1/h| <= lam_hi``
    and the leader's image drift ``|lam f v_l|`` of (23) at its speed bound, any heading. Every output is
    inclusion-isotone: a larger box or larger speeds give ranges that contain these."""
    pq_lo, pq_hi = prod_range_k(plo, phi, qlo, qhi)
    p2_lo, p2_hi = sq_range_k(plo, phi)
    q2_lo, q2_hi = sq_range_k(qlo, qhi)
    lam = prm["lam_hi"]
    pq = max(abs(pq_lo), abs(pq_hi))
    qa = max(abs(qlo), abs(qhi))
    m0 = pq * lam * vm + (1.0 + p2_hi) * wm + lam * prm["leader_speed"] * qa * math.sqrt(1.0 + p2_hi)
    m1 = q2_hi * lam * vm + pq * wm + lam * prm["leader_speed"] * q2_hi
    return Rates(pq_lo, pq_hi, p2_lo, p2_hi, q2_lo, q2_hi, m0, m1)


@kernel
def enclosure_k(prm, plo: float, phi: float, qlo: float, qhi: float, vm: float, wm: float):
    """The a-priori enclosure ``B = E + [-r, r]`` of a frame (C2): ``(ok, r0, r1)``.

    ``r`` is the smallest rung ``rho_j w`` of a fixed ladder (``rho_j = RHO0 GAMMA^j``; ``w`` the record's feature
    speeds on the funnel's floor at full speed, normalized) with ``T max_B |s'| <= r`` (Picard-Lindeloef: a solution
    that starts in ``E`` cannot leave ``B`` within ``T``) and ``B`` on the camera's side of the horizon; ``ok`` False
    when there is none. Because the ladder does not depend on ``E`` and the condition only gets harder for a
    larger box or larger speeds, ``r`` is isotone: ``E`` inside ``E'`` gives ``r(E) <= r(E')`` (section 4 needs it).
    """
    T = prm["frame_period"]
    hs = prm["h_sign"]
    s0, s1 = prm["s_star"][0], prm["s_star"][1]
    fl = cert_funnel_k(prm, math.inf)  # the weights: the feature's speeds at full speed on the funnel's floor
    im = rates_k(prm, s0 + fl[0], s0 + fl[2], s1 + fl[1], s1 + fl[3], prm["v_max"], prm["omega_max"])
    top = max(im.speed_p, im.speed_q)
    w0, w1 = 1.0, 1.0
    if math.isfinite(top) and top > 0:
        w0, w1 = max(im.speed_p / top, 1e-3), max(im.speed_q / top, 1e-3)
    own = rates_k(prm, plo, phi, qlo, qhi, vm, wm)
    need = max(T * own.speed_p / w0, T * own.speed_q / w1)  # every rung below need is too small (B contains E)
    if not math.isfinite(need):
        return False, math.inf, math.inf
    j = 0
    if need > RHO0:
        j = max(0, int(math.floor(math.log(need / RHO0) / math.log(GAMMA))) - 1)
    while j <= J_MAX:
        rho = RHO0 * GAMMA ** float(j)  # a float power: numba and CPython agree to the bit (an int power did not)
        r0, r1 = rho * w0, rho * w1
        if not (hs * (qlo - r1) > 0 and hs * (qhi + r1) > 0):
            break  # B reaches the horizon; every larger rung does too
        rates = rates_k(prm, plo - r0, phi + r0, qlo - r1, qhi + r1, vm, wm)
        if T * rates.speed_p <= r0 and T * rates.speed_q <= r1:
            return True, r0, r1
        j += 1
    return False, math.inf, math.inf


@kernel
def frame_reach_k(prm, plo: float, phi: float, qlo: float, qhi: float, vm: float, wm: float, dv: float, dw: float,
                  lag):
    """(C2) for the feature box ``[plo, phi] x [qlo, qhi]`` at a frame's start.

    ``vm, wm``: bounds on ``|v_a|, |omega_a|`` over the frame, ``dv, dw``: the velocity loop's remainder (V2) per
    channel (:func:`speeds_k`), ``lag``: :func:`lag_splits_k`.
    Returns ``(ok, g00, g01, g10, g11, R0, R1)``: the reference ``G_ref``, the middle of
    ``G``'s interval over the enclosure ``B`` (:func:`enclosure_k`), and the remainder ``R`` of (C2) per coordinate,
    widened outward (:func:`outward_k`). ``ok`` False: no enclosure on the camera's side of the horizon.

    With ``G_rad`` the half-width of ``G``'s interval over ``B`` and ``|G|_B`` its largest magnitude there,
    ``R_i = T (G_rad_i0 lam_2 vm + G_rad_i1 wm + D_i(B)) + |G|_B,i0 lam_2 dv + |G|_B,i1 dw``. Built from
    the interval of ``G`` over ``B`` (not ``G`` at a point), the rows of (C3) are isotone in the box
    (docs/certified.md, section 4): what holds for a box holds for every box inside it.
    """
    ok, r0, r1 = enclosure_k(prm, plo, phi, qlo, qhi, vm, wm)
    if not ok:
        return False, 0.0, 0.0, 0.0, 0.0, math.inf, math.inf
    T = prm["frame_period"]
    qb_lo, qb_hi = qlo - r1, qhi + r1
    pq_lo, pq_hi, p2_lo, p2_hi, q2_lo, q2_hi, _, _ = rates_k(prm, plo - r0, phi + r0, qb_lo, qb_hi, vm, wm)
    g00, g01, g10 = 0.5 * (pq_lo + pq_hi), 1.0 + 0.5 * (p2_lo + p2_hi), 0.5 * (q2_lo + q2_hi)
    rad00, rad01, rad10 = 0.5 * (pq_hi - pq_lo), 0.5 * (p2_hi - p2_lo), 0.5 * (q2_hi - q2_lo)
    a00, a01, a10 = max(abs(pq_lo), abs(pq_hi)), 1.0 + p2_hi, q2_hi
    lam = prm["lam_hi"]
    vl = prm["leader_speed"]
    qa = max(abs(qb_lo), abs(qb_hi))
    R0 = (T * (rad00 * lam * vm + rad01 * wm + lam * vl * qa * math.sqrt(1.0 + p2_hi))
          + a00 * lam * dv + a01 * dw)
    R1 = (T * (rad10 * lam * vm + rad00 * wm + lam * vl * q2_hi)
          + a10 * lam * dv + a00 * dw)
    if not math.isfinite(R0 + R1):
        return False, 0.0, 0.0, 0.0, 0.0, math.inf, math.inf
    R0 += outward_k(R0) + outward_k(abs(plo) + abs(phi))
    R1 += outward_k(R1) + outward_k(abs(qlo) + abs(qhi))
    return True, g00, g01, g10, g00, R0, R1


@kernel
def lin_k(g0: float, g1: float, lam: float, v: float, w: float, va0: float, wa0: float, lag) -> float:
    """``Lin`` of (C2) for one coordinate (``g0, g1`` its row of ``G_ref``): the feature's move over the frame
    with ``(v, omega)`` held, 1/h = ``lam``, the lag's share from the start velocity ``(va0, wa0)``
    (``lag``: :func:`lag_splits_k`)."""
    return g0 * lam * (lag[0] * v + lag[1] * va0) + g1 * (lag[3] * w + lag[4] * wa0)


@kernel
def lin_range_k(prm, g0: float, g1: float, vel, lag) -> tuple[float, float]:
    """The range of :func:`lin_k` over both ends of 1/h's interval and the velocity ranges ``vel`` =
    ``(v_lo, v_hi, va_lo, va_hi, w_lo, w_hi, wa_lo, wa_hi)`` (commands and start velocities): ``lin_k`` is linear in
    each, so its range is a sum of products of ranges."""
    hs = prm["h_sign"]
    xlo, xhi = lag[0] * vel[0] + lag[1] * vel[2], lag[0] * vel[1] + lag[1] * vel[3]
    plo, phi = prod_range_k(hs * prm["lam_lo"], hs * prm["lam_hi"], xlo, xhi)
    ylo, yhi = lag[3] * vel[4] + lag[4] * vel[6], lag[3] * vel[5] + lag[4] * vel[7]
    a, b = g0 * plo, g0 * phi
    c, d = g1 * ylo, g1 * yhi
    return min(a, b) + min(c, d), max(a, b) + max(c, d)


@kernel
def _channel_speed(prm, c: int, u_lo: float, u_hi: float, a_lo: float, a_hi: float, p_lo: float,
                   p_hi: float) -> float:
    """A bound on one channel's ``|u_a|`` over a frame, every member: between the start velocity and the gains times
    this frame's and (with a dead time) the previous frame's command (a first-order lag stays in their hull)."""
    g_hi = prm["loop_gain"][c, 1]
    m = g_hi * max(abs(u_lo), abs(u_hi))
    if prm["loop_tau"][c, 1] > 0:
        m = max(m, max(abs(a_lo), abs(a_hi)))
    if prm["loop_dead_time"][c, 1] > 0:
        m = max(m, g_hi * max(abs(p_lo), abs(p_hi)))
    return m


@kernel
def speeds_k(prm, vel, lag) -> tuple[float, float, float, float]:
    """``(vm, wm, dv, dw)`` of (C2) for the velocity ranges ``vel = (v_lo, v_hi, va_lo, va_hi, w_lo, w_hi, wa_lo,
    wa_hi, vp_lo, vp_hi, wp_lo, wp_hi)`` (this frame's commands, the start velocities, the previous frame's
    commands): ``vm, wm`` bound the velocities over the frame, ``dv, dw`` the velocity loop's remainder (V2)
    (``lag``: :func:`lag_splits_k`; the exact lag: ``phi max|u_a(0) - u_c|``)."""
    vm = _channel_speed(prm, 0, vel[0], vel[1], vel[2], vel[3], vel[8], vel[9])
    wm = _channel_speed(prm, 1, vel[4], vel[5], vel[6], vel[7], vel[10], vel[11])
    g = prm["loop_gain"]
    dv = remainder_k(g[0, 0], g[0, 1], lag[6], lag[2], lag[7], vel[0], vel[1], vel[2], vel[3], vel[8], vel[9])
    dw = remainder_k(g[1, 0], g[1, 1], lag[11], lag[5], lag[12], vel[4], vel[5], vel[6], vel[7], vel[10], vel[11])
    return vm, wm, dv, dw


@kernel
def propagate_k(prm, b0: float, b1: float, b2: float, b3: float, vel, lag):
    """(C1)'s one frame on: the box ``[b0, b1] x [b2, b3]`` carried over a frame by (C2) for every command, start
    velocity and previous command in the ranges ``vel`` (as :func:`speeds_k`; a sent command is a range of width 0),
    every member of the velocity loop's interval and every 1/h: ``(ok, lo_p, hi_p, lo_q, hi_q)``, widened outward.
    ``ok`` False when (C2) finds no enclosure."""
    vm, wm, dv, dw = speeds_k(prm, vel, lag)
    ok, g00, g01, g10, g11, R0, R1 = frame_reach_k(prm, b0, b1, b2, b3, vm, wm, dv, dw, lag)
    if not ok:
        return False, b0, b1, b2, b3
    lo0, hi0 = lin_range_k(prm, g00, g01, vel, lag)
    lo1, hi1 = lin_range_k(prm, g10, g11, vel, lag)
    n0, n1 = b0 + lo0 - R0, b1 + hi0 + R0
    n2, n3 = b2 + lo1 - R1, b3 + hi1 + R1
    return (True, n0 - outward_k(n0) - outward_k(lo0), n1 + outward_k(n1) + outward_k(hi0),
            n2 - outward_k(n2) - outward_k(lo1), n3 + outward_k(n3) + outward_k(hi1))


@kernel
def _frame_ranges(hist, uah, j: int, before):
    """The ranges of :func:`speeds_k` of the history's frame ``j``: its command, the range of its start velocity,
    the command before it (``before``: the one before ``hist[0]``)."""
    pv, pw = (hist[j - 1, 0], hist[j - 1, 1]) if j > 0 else (before[0], before[1])
    v, w = hist[j, 0], hist[j, 1]
    return (v, v, uah[j, 0, 0], uah[j, 0, 1], w, w, uah[j, 1, 0], uah[j, 1, 1], pv, pv, pw, pw)


@kernel
def propagate_box_k(prm, box, hist, uah, j: int, before, lag) -> bool:
    """:func:`propagate_k` of the box array ``box`` (2, 2) over the history's frame ``j`` (the law's ``hist``,
    ``ua_hist``, ``cmd_before``: :func:`_frame_ranges`), in place (``lag``: :func:`lag_splits_k`, taken once a frame
    by the caller). False (box left as it was) when (C2) finds no enclosure."""
    ok, a, b, c, d = propagate_k(prm, box[0, 0], box[0, 1], box[1, 0], box[1, 1], _frame_ranges(hist, uah, j, before),
                                 lag)
    if ok:
        box[0, 0], box[0, 1], box[1, 0], box[1, 1] = a, b, c, d
    return ok


@kernel
def velocity_bounds_k(prm, vel, trust, lag):
    """This frame's command box and the bounds (C2) needs, for start velocities and last commands in ranges:
    ``vel = (va_lo, va_hi, wa_lo, wa_hi, vp_lo, vp_hi, wp_lo, wp_hi)`` (the law: ranges of width 0).

    Returns ``(ok, vlo, vhi, wlo, whi, vm, wm, dv, dw)``: the command box ``[vlo, vhi] x [wlo, whi]`` common to every
    last command in the range (the speed limits times ``trust = (share of v_max, share of omega_max)``, each in
    (0, 1], the rate limits from the last command),
    and ``vm, wm, dv, dw`` of :func:`speeds_k` over the union of their boxes (the last commands the previous
    frame's). ``ok`` False: the box is empty (the
    rate limits keep the command out of the trust region)."""
    T = prm["frame_period"]
    vx, wx, a, al = trust[0] * prm["v_max"], trust[1] * prm["omega_max"], prm["a_max"] * T, prm["alpha_max"] * T
    vlo, vhi = max(-vx, vel[5] - a), min(vx, vel[4] + a)
    wlo, whi = max(-wx, vel[7] - al), min(wx, vel[6] + al)
    ok = vlo <= vhi and wlo <= whi
    union = (max(-vx, vel[4] - a), min(vx, vel[5] + a), vel[0], vel[1],
             max(-wx, vel[6] - al), min(wx, vel[7] + al), vel[2], vel[3], vel[4], vel[5], vel[6], vel[7])
    vm, wm, dv, dw = speeds_k(prm, union, lag)
    return ok, vlo, vhi, wlo, whi, vm, wm, dv, dw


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
    tol = CLOSEST_TOL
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
def _share_range(g0: float, g1: float, vel, lag) -> tuple[float, float]:
    """The range of the start velocity's share of ``Lin`` (``g0 b_v v_a(0) + g1 b_w omega_a(0)``, ``g0`` including
    1/h) over the start velocities ``vel = (va_lo, va_hi, wa_lo, wa_hi, ...)``."""
    a, b = g0 * lag[1] * vel[0], g0 * lag[1] * vel[1]
    c, d = g1 * lag[4] * vel[2], g1 * lag[4] * vel[3]
    return min(a, b) + min(c, d), max(a, b) + max(c, d)


@kernel
def _funnel_rows(prm, lp, box, g00: float, g01: float, g10: float, g11: float, M0: float, M1: float, vel, fn,
                 lag) -> int:
    """The 8 half-planes of (C3) into ``lp``: for both ends of 1/h and both coordinates, the frame's end box
    ``(E - s*) + Lin +- M`` inside the funnel ``fn = (lo_p, lo_q, hi_p, hi_q)``, for every start velocity in the
    ranges ``vel`` (as :func:`velocity_bounds_k`), each row tightened outward (:func:`outward_k`)."""
    av, aw = lag[0], lag[3]
    hs = prm["h_sign"]
    e0lo, e0hi = box[0] - prm["s_star"][0], box[1] - prm["s_star"][0]
    e1lo, e1hi = box[2] - prm["s_star"][1], box[3] - prm["s_star"][1]
    n = 0
    for end in range(2):
        lam = hs * (prm["lam_lo"] if end == 0 else prm["lam_hi"])
        klo, khi = _share_range(g00 * lam, g01, vel, lag)
        a0, a1 = g00 * lam * av, g01 * aw
        n = _row(lp, n, a0, a1, fn[2] - M0 - e0hi - khi - outward_k(abs(fn[2]) + abs(e0hi) + abs(khi)))
        n = _row(lp, n, -a0, -a1, e0lo + klo - M0 - fn[0] - outward_k(abs(fn[0]) + abs(e0lo) + abs(klo)))
        klo, khi = _share_range(g10 * lam, g11, vel, lag)
        a0, a1 = g10 * lam * av, g11 * aw
        n = _row(lp, n, a0, a1, fn[3] - M1 - e1hi - khi - outward_k(abs(fn[3]) + abs(e1hi) + abs(khi)))
        n = _row(lp, n, -a0, -a1, e1lo + klo - M1 - fn[1] - outward_k(abs(fn[1]) + abs(e1lo) + abs(klo)))
    return n


@kernel
def start_ok_k(prm, box, R0: float, R1: float, fn) -> bool:
    """A frame's start condition (C3): ``E - s* +- R`` inside the funnel ``fn = (lo_p, lo_q, hi_p, hi_q)`` at the
    frame's end (the funnel never grows, so then inside it all through the frame, whatever the command)."""
    return (box[0] - prm["s_star"][0] - R0 >= fn[0] and box[1] - prm["s_star"][0] + R0 <= fn[2]
            and box[2] - prm["s_star"][1] - R1 >= fn[1] and box[3] - prm["s_star"][1] + R1 <= fn[3])


@kernel
def cert_funnel_k(prm, t: float) -> tuple[float, float, float, float]:
    """The funnel (C3) certifies against at time ``t``: (S1) with its horizon bound (:func:`sampled_funnel_d`),
    which lies inside the image and never grows (:func:`visform.funnel.side_bound_d`); ``t = inf``: its floor."""
    if math.isinf(t):
        return sampled_funnel_d(prm, 0.0, 0.0)
    d0, d1 = decay_k(prm, t)
    return sampled_funnel_d(prm, d0, d1)


@kernel
def certify_box_k(prm, lp, box, f1, f2, vel, v_nom: float, w_nom: float, check_start: bool):
    """(C3) for the feature box ``box = (lo_p, hi_p, lo_q, hi_q)`` at a frame's start, start velocities and last
    commands in the ranges ``vel`` (:func:`velocity_bounds_k`; the law: ranges of width 0), the funnels ``f1`` at
    the frame's end and ``f2`` a frame later: ``(v, omega, certified)``, the certified command closest to the
    nominal one, or the nominal one and False.

    For each trust region ``TRUST`` of the limits' box (a smaller one has a smaller ``R``), largest first:
    * the start condition ``E - s* +- R`` inside ``f1`` (skipped with ``check_start`` False: the previous frame's
      certificate implies it, docs/certified.md, section 2);
    * ``H``, the box the frame can end in for any command of the region (:func:`propagate_k`), and ``N``, the
      remainder (C2) of any frame that starts inside ``H`` at any speed within the limits: it bounds the next
      frame's ``R``; at least the record's ``cert_margin`` (:func:`cert_margin_k`);
    * the rows: ``(E - s*) + Lin +- (R + N)`` inside ``f2`` for both ends of 1/h, with the region's box: the frame
      ends inside the funnel, the next frame's start condition holds whatever its command, and the next box lies
      at least ``cert_margin`` inside the funnel (what the offline proof builds on).
    The first region with a feasible command gives it (:func:`closest_k`).
    """
    lag = lag_splits_k(prm)
    sv = prm["v_max"] if math.isfinite(prm["v_max"]) else 1.0
    sw = prm["omega_max"] if math.isfinite(prm["omega_max"]) else 1.0
    for it in range(len(TRUST)):
        ok, vlo, vhi, wlo, whi, vm, wm, dv, dw = velocity_bounds_k(prm, vel, TRUST[it], lag)
        if not ok:
            continue
        ok, g00, g01, g10, g11, R0, R1 = frame_reach_k(prm, box[0], box[1], box[2], box[3], vm, wm, dv, dw, lag)
        if not ok or (check_start and not start_ok_k(prm, box, R0, R1, f1)):
            continue
        cmd = (vlo, vhi, vel[0], vel[1], wlo, whi, vel[2], vel[3], vel[4], vel[5], vel[6], vel[7])
        ok, h0, h1, h2, h3 = propagate_k(prm, box[0], box[1], box[2], box[3], cmd, lag)
        if not ok:
            continue
        # the next frame: its last command in this region's box, its start velocity in the range (V3) of this
        # frame's end over every member, trust at most 1
        ua = end_ranges_k(prm, lag, cmd)
        _, _, _, _, _, nvm, nwm, ndv, ndw = velocity_bounds_k(prm, (ua[0], ua[1], ua[2], ua[3], vlo, vhi, wlo, whi),
                                                               (1.0, 1.0), lag)
        ok, _, _, _, _, N0, N1 = frame_reach_k(prm, h0, h1, h2, h3, nvm, nwm, ndv, ndw, lag)
        if not ok:
            continue
        N0, N1 = max(N0, prm["cert_margin"][0]), max(N1, prm["cert_margin"][1])
        n_f = _funnel_rows(prm, lp, box, g00, g01, g10, g11, R0 + N0, R1 + N1, vel, f2, lag)
        tol = CLOSEST_TOL * (1.0 + max(abs(vlo), abs(vhi)) + max(abs(wlo), abs(whi)))
        for i in range(n_f):  # what closest_k accepts as met is met
            lp[i, 2] -= tol
        n = _row(lp, n_f, 1.0, 0.0, vhi)
        n = _row(lp, n, -1.0, 0.0, -vlo)
        n = _row(lp, n, 0.0, 1.0, whi)
        n = _row(lp, n, 0.0, -1.0, -wlo)
        v, w, feasible = closest_k(lp, n_f, n, v_nom, w_nom, sv, sw, vlo, vhi, wlo, whi)
        if feasible:
            return v, w, True
    return v_nom, w_nom, False


@kernel
def width_k(prm, rect, L: int, m0: float, m1: float) -> tuple[float, float]:
    """``W``: a bound on the half-width of the measurement's box ``z +- n`` carried through ``L`` frames (at any
    command and start velocity within the limits, every 1/h) when the true feature at the present frame lies in
    ``rect = (lo_p, hi_p, lo_q, hi_q)``. The box ``j`` frames after the capture contains the true feature then,
    at most ``(L - j) T m`` from the present one (``m`` the feature's largest speed), so it lies in ``rect`` widened
    by that and twice its own half-width: per frame the growth (1/h's spread of ``Lin``, and ``R``) over that box
    bounds every member's (isotone). ``inf`` when a frame has no enclosure."""
    T = prm["frame_period"]
    lag = lag_splits_k(prm)
    vx, wx = prm["v_max"], prm["omega_max"]
    gv, gw = prm["loop_gain"][0, 1] * vx, prm["loop_gain"][1, 1] * wx  # the velocity loops' largest outputs
    vm, wm, dv, dw = speeds_k(prm, (-vx, vx, -gv, gv, -wx, wx, -gw, gw, -vx, vx, -wx, wx), lag)
    spread = 0.5 * (prm["lam_hi"] - prm["lam_lo"]) * T * vm  # |G_i0| |lam_2 - lam_1| |int v_a| / 2 per |G_i0|
    # the law widens the measurement's box by outward_k of its edges (|z +- n| at most the image's extent E plus n)
    # and each carried box by outward_k of its edges and of Lin: bounded here by the image's extent and a frame's move
    E = max(max(abs(prm["s_star"][0] - prm["C_lo"][0]), abs(prm["s_star"][0] + prm["C_hi"][0])),
            max(abs(prm["s_star"][1] - prm["C_lo"][1]), abs(prm["s_star"][1] + prm["C_hi"][1])))
    w0 = prm["noise_bound"][0] + outward_k(E + prm["noise_bound"][0])
    w1 = prm["noise_bound"][1] + outward_k(E + prm["noise_bound"][1])
    for j in range(L):
        d0, d1 = (L - j) * T * m0 + 2 * w0, (L - j) * T * m1 + 2 * w1
        box = (rect[0] - d0, rect[1] + d0, rect[2] - d1, rect[3] + d1)
        ok, r0, r1 = enclosure_k(prm, box[0], box[1], box[2], box[3], vm, wm)
        ok2, _, _, _, _, R0, R1 = frame_reach_k(prm, box[0], box[1], box[2], box[3], vm, wm, dv, dw, lag)
        if not (ok and ok2):
            return math.inf, math.inf
        rates = rates_k(prm, box[0] - r0, box[1] + r0, box[2] - r1, box[3] + r1, vm, wm)
        w0 += max(abs(rates.pq_lo), abs(rates.pq_hi)) * spread + R0 + 2 * outward_k(E + d0 + T * m0)
        w1 += rates.q2_hi * spread + R1 + 2 * outward_k(E + d1 + T * m1)
    return w0, w1


@kernel
def feature_speeds_k(prm) -> tuple[float, float]:
    """The feature's largest speed per coordinate anywhere in the funnel at ``t = 0`` (which holds every later one),
    at full speed and the leader's speed bound: how far the feature can get from ``s(0)`` in a time."""
    f = cert_funnel_k(prm, 0.0)
    sp, sq = prm["s_star"][0], prm["s_star"][1]
    rates = rates_k(prm, sp + f[0], sp + f[2], sq + f[1], sq + f[3], prm["v_max"], prm["omega_max"])
    return rates.speed_p, rates.speed_q


@kernel
def set_cert_margins_k(P) -> None:
    """Each certified record's ``cert_margin`` (:func:`cert_margin_k` for the box width of :func:`width_k` at the
    target); 0 for the other laws."""
    for i in range(P.shape[0]):
        P[i]["cert_margin"][0], P[i]["cert_margin"][1] = 0.0, 0.0
        if P[i]["law"] == LAW_CERTIFIED and math.isfinite(P[i]["v_max"]) and math.isfinite(P[i]["omega_max"]):
            m0, m1 = feature_speeds_k(P[i])
            sp, sq = P[i]["s_star"][0], P[i]["s_star"][1]
            W0, W1 = width_k(P[i], (sp, sp, sq, sq), P[i]["latency"], m0, m1)
            if math.isfinite(W0 + W1):
                P[i]["cert_margin"][0], P[i]["cert_margin"][1] = cert_margin_k(P[i], m0, m1, W0, W1)


@kernel
def cert_margin_k(prm, m0: float, m1: float, W0: float, W1: float) -> tuple[float, float]:
    """The record's ``cert_margin``: the ``N`` of :func:`certify_box_k` for a box of half-width ``(W0, W1)`` at the
    target, from rest, at full speed (the margin a frame keeps in the steady state). (C3) keeps at least this
    much from the funnel a frame on whatever the box, so that the offline proof may take every reachable box that
    far inside (docs/certified.md, section 4). 0 when there is no enclosure."""
    sp, sq = prm["s_star"][0], prm["s_star"][1]
    lag = lag_splits_k(prm)
    zero = (0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0)
    ok, vlo, vhi, wlo, whi, vm, wm, dv, dw = velocity_bounds_k(prm, zero, (1.0, 1.0), lag)
    cmd = (vlo, vhi, 0.0, 0.0, wlo, whi, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0)
    ok2, h0, h1, h2, h3 = propagate_k(prm, sp - W0, sp + W0, sq - W1, sq + W1, cmd, lag)
    if not (ok and ok2):
        return 0.0, 0.0
    # the next frame's start velocity in the range (V3) from rest towards this command; its last command this one
    ua = end_ranges_k(prm, lag, cmd)
    _, _, _, _, _, nvm, nwm, ndv, ndw = velocity_bounds_k(prm, (ua[0], ua[1], ua[2], ua[3], vlo, vhi, wlo, whi),
                                                           (1.0, 1.0), lag)
    ok, _, _, _, _, N0, N1 = frame_reach_k(prm, h0, h1, h2, h3, nvm, nwm, ndv, ndw, lag)
    return (N0, N1) if ok else (0.0, 0.0)


@kernel
def certify_k(prm, st, t: float, v_nom: float, w_nom: float) -> tuple[float, float, int]:
    """(C3) on the law's box ``st["box"]`` at the present frame's time ``t``: the certified command closest to
    ``(v_nom, w_nom)`` and the frame's flags (0, or UNCERTIFIED with the nominal command) (:func:`certify_box_k`
    with the law's start velocity and last command, the funnels at ``t + T`` and ``t + 2 T``).

    Without a certified command the nominal command goes out unchanged: a command that only keeps this frame
    safe (tried once) steered the followers of Fig. 5 far from their targets, frame after frame.
    """
    T = prm["frame_period"]
    b = st["box"]
    ua, cmd = st["ua"], st["cmd"]
    vel = (ua[0, 0], ua[0, 1], ua[1, 0], ua[1, 1], cmd[0], cmd[0], cmd[1], cmd[1])
    v, w, ok = certify_box_k(prm, st["lp"], (b[0, 0], b[0, 1], b[1, 0], b[1, 1]), cert_funnel_k(prm, t + T),
                             cert_funnel_k(prm, t + 2 * T), vel, v_nom, w_nom, True)
    return v, w, (0 if ok else UNCERTIFIED)


@kernel
def image_clip_k(prm, z0: float, z1: float) -> tuple[float, float]:
    """A measurement outside the image by no more than the declared error bound, clipped onto the image's edge (else
    unchanged): the ball is in the image, so the clipped pixel is no farther from it than the measured one, and the
    measurement's box still holds it; discarded as outside the image, the frame would have had no measurement (the
    offline proof assumes one every frame)."""
    lo0, hi0 = prm["s_star"][0] - prm["C_lo"][0], prm["s_star"][0] + prm["C_hi"][0]
    lo1, hi1 = prm["s_star"][1] - prm["C_lo"][1], prm["s_star"][1] + prm["C_hi"][1]
    n0, n1 = prm["noise_bound"][0], prm["noise_bound"][1]
    if lo0 - n0 <= z0 <= hi0 + n0 and lo1 - n1 <= z1 <= hi1 + n1:  # False for NaN
        return min(max(z0, lo0), hi0), min(max(z1, lo1), hi1)
    return z0, z1


@kernel
def box_update_k(prm, st, z0: float, z1: float, valid: bool) -> int:
    """(C1) at a frame: the box of the present feature from the last one carried a frame and the
    measurement's box carried from its capture (``latency`` frames ago), and the range of the present velocity
    (V3), in the state record. Returns INCONSISTENT when the two boxes do not meet (beyond the outward
    rounding of both, :func:`outward_k`), else 0."""
    box, m, hist, uah, before = st["box"], st["mbox"], st["hist"], st["ua_hist"], st["cmd_before"]
    L = hist.shape[0] - 1
    lag = lag_splits_k(prm)  # once a frame: with a lag, a few transcendental calls per channel
    have = st["box_on"] and propagate_box_k(prm, box, hist, uah, L, before, lag)
    st["ua"][0, 0], st["ua"][0, 1], st["ua"][1, 0], st["ua"][1, 1] = end_ranges_k(
        prm, lag, _frame_ranges(hist, uah, L, before))
    flags = 0
    if valid:
        m[0, 0], m[0, 1] = z0 - prm["noise_bound"][0], z0 + prm["noise_bound"][0]
        m[1, 0], m[1, 1] = z1 - prm["noise_bound"][1], z1 + prm["noise_bound"][1]
        for r in range(2):
            m[r, 0] -= outward_k(m[r, 0])
            m[r, 1] += outward_k(m[r, 1])
        carried = True
        for j in range(1, L + 1):
            carried = carried and propagate_box_k(prm, m, hist, uah, j, before, lag)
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
