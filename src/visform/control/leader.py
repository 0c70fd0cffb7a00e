"""The leader as a robot: its image drift (L1), how fast that drift can change (L2), and a set-membership
observer of it (L3)-(L4), derived in docs/certified.md, section 2a ("The leader").

The certified law bounds the leader's term of the image kinematics (23) by a box of ``u = w / h``, ``w`` the
leader's velocity in the follower's axes (x forward, y left), instead of by the leader's speed in every
direction. A leader is a unicycle: its speed changes at most at ``A`` (``[bounds] leader_accel``) plus the
jumps ``J`` of a stepped profile or of a rate-limited follower's held commands, its heading at most at ``Omega``
(``[bounds] leader_turn_rate``), so in the follower's axes, which turn at the follower's ``omega``,

    u' = lam b - omega (-u_y, u_x),    |b| <= sqrt(A^2 + (V Omega)^2)                                     (L2)

and ``|u_i(t) - u_i(t')| <= rho(|t - t'|) = |t - t'| (lam_hi |b| + |omega| lam_hi V) + lam_hi J``. The observer
(:func:`observe_k`) bounds ``u`` at the last capture from the boxes of the feature at the last ``N_OBS + 1``
captures (the measurement's ``z +- n`` intersected with the last capture's box carried a frame,
:func:`visform.control.certified.observe_capture_k`) and the follower's own moves between them: every window of
``m`` frames gives a box (L3), their intersection with the last frame's box carried a frame (L4) is the estimate.
Every step is an interval enclosure, so the estimate contains the true ``u`` whenever the declared bounds hold.

Scalar kernels on one follower's :data:`~visform.control.records.PARAMS` record and its state.
"""

from __future__ import annotations

import math

from visform.control.intervals import div_range_k, outward_k, prod_range_k, sq_range_k
from visform.control.records import N_OBS
from visform.jit import kernel

# N_OBS: the frames of boxes the observer keeps (records.state_dtype): windows of 1 to N_OBS frames
__all__ = ["N_OBS", "span_frames"]


@kernel
def prior_u_k(prm) -> tuple[float, float, float, float]:
    """The box ``(ux_lo, ux_hi, uy_lo, uy_hi)`` of ``u = w / h`` that the leader's speed bound alone gives:
    ``|u| <= lam_hi V`` per component."""
    r = prm["lam_hi"] * prm["leader_speed"]
    return -r, r, -r, r


@kernel
def drift_range_k(prm, plo: float, phi: float, qlo: float, qhi: float, ub) -> tuple[float, float, float, float]:
    """The range of the leader's term of (23) over the feature box ``[plo, phi] x [qlo, qhi]``, for ``u = w / h`` in
    the box ``ub = (ux_lo, ux_hi, uy_lo, uy_hi)``: ``(dp_lo, dp_hi, dq_lo, dq_hi)`` with

        d_p = -(q u_y + p q u_x),    d_q = -q^2 u_x                                                       (L1)

    (``p = -y/x``, ``q = h/x``: differentiate (13) with the leader moving at ``w``), intersected with the speed
    bound's ``|d_p| <= lam_hi V |q| sqrt(1 + p^2)``, ``|d_q| <= lam_hi V q^2`` (any heading). Isotone in the box
    and in ``ub``; with ``ub`` the prior (:func:`prior_u_k`) it is the speed bound alone, symmetric."""
    p2_lo, p2_hi = sq_range_k(plo, phi)
    q2_lo, q2_hi = sq_range_k(qlo, qhi)
    qa = max(abs(qlo), abs(qhi))
    lv = prm["lam_hi"] * prm["leader_speed"]
    dp, dq = lv * qa * math.sqrt(1.0 + p2_hi), lv * q2_hi
    if not (math.isfinite(dp) and math.isfinite(dq)):
        return -math.inf, math.inf, -math.inf, math.inf
    pq_lo, pq_hi = prod_range_k(plo, phi, qlo, qhi)
    a_lo, a_hi = prod_range_k(qlo, qhi, ub[2], ub[3])
    b_lo, b_hi = prod_range_k(pq_lo, pq_hi, ub[0], ub[1])
    c_lo, c_hi = prod_range_k(q2_lo, q2_hi, ub[0], ub[1])
    return max(-dp, -(a_hi + b_hi)), min(dp, -(a_lo + b_lo)), max(-dq, -c_hi), min(dq, -c_lo)


@kernel
def growth_rates_k(prm, wm: float) -> tuple[float, float]:
    """(L2)'s ``rho(tau) = s tau + j``: ``(s, j)``, the rate ``s = lam_hi |b| + wm lam_hi V`` with
    ``|b| <= sqrt(A^2 + (V Omega)^2)`` (the leader's acceleration along and across its heading, its nonholonomic
    constraint) and the follower turning at most at ``wm``, and the jump ``j = lam_hi J``."""
    lam, V = prm["lam_hi"], prm["leader_speed"]
    b = math.sqrt(prm["leader_accel"] ** 2 + (V * prm["leader_turn_rate"]) ** 2)
    return lam * b + wm * lam * V, lam * prm["leader_jump"]


@kernel
def growth_k(prm, tau: float, wm: float) -> float:
    """``rho(tau)`` of (L2): how far a component of ``u`` can move in ``tau`` seconds while the follower turns at
    most at ``wm`` (inf when the leader's acceleration or turn rate is unbounded)."""
    rate, jump = growth_rates_k(prm, wm)
    r = tau * rate + jump
    return r + outward_k(r) if math.isfinite(r) else math.inf


def span_frames(latency: int) -> int:
    """The frames over which the observer assumes at most one jump ``J`` of the leader's speed (the windows of
    (L3), the latency and the certificate's two frames, and one more): what a profile's ``speed_jump`` is taken
    over (:meth:`visform.scenario.Scenario.leader_motion`)."""
    return N_OBS + int(latency) + 3


@kernel
def grown_k(prm, ub, r: float) -> tuple[float, float, float, float]:
    """The box ``ub`` widened by ``r`` per component, inside the prior (:func:`prior_u_k`)."""
    pr = prior_u_k(prm)
    return (max(ub[0] - r, pr[0]), min(ub[1] + r, pr[1]), max(ub[2] - r, pr[2]), min(ub[3] + r, pr[3]))


@kernel
def observer_on_k(prm) -> bool:
    """The leader's motion is bounded (finite speed, acceleration and turn rate): the observer can narrow ``u``."""
    return math.isfinite(growth_k(prm, prm["frame_period"], prm["omega_max"])) and math.isfinite(
        prm["lam_hi"] * prm["leader_speed"])


@kernel
def u_now_k(prm, st, tau: float) -> tuple[float, float, float, float]:
    """A box of ``u`` for every time within ``tau`` of the last observed capture (the capture of this frame's
    measurement, ``latency`` frames ago, once the observer has run on it): the observer's estimate ``st["ubox"]``
    widened by ``rho(tau)`` at the follower's full turn rate; the prior without an estimate."""
    if st["obs_n"] == 0 or not observer_on_k(prm):
        return prior_u_k(prm)
    return grown_k(prm, (st["ubox"][0], st["ubox"][1], st["ubox"][2], st["ubox"][3]),
                   growth_k(prm, tau, prm["omega_max"]))


@kernel
def reset_k(prm, st) -> None:
    """Forget the observer's window (no box, or a declared bound broke): ``u`` back to the prior."""
    st["obs_n"] = 0
    pr = prior_u_k(prm)
    for c in range(4):
        st["ubox"][c] = pr[c]


@kernel
def record_k(st, box, own, enc, wm: float) -> None:
    """A frame into the observer's window: the box ``(p_lo, p_hi, q_lo, q_hi)`` of the feature at the frame's capture
    time, the last frame's own
    move ``own`` and enclosure ``enc`` (``(p_lo, p_hi, q_lo, q_hi)``, :class:`~visform.control.certified.Carried`'s)
    and the follower's turn-rate bound ``wm`` over it. A frame whose box did not come from the last one's starts a
    new window: :func:`reset_k` first (its ``own``, ``enc`` are then never read)."""
    ob, oo, oe, ow = st["obs_box"], st["obs_own"], st["obs_enc"], st["obs_wm"]
    M = oo.shape[0]
    for j in range(M):
        for c in range(4):
            ob[j, c] = ob[j + 1, c]
            if j < M - 1:
                oo[j, c], oe[j, c] = oo[j + 1, c], oe[j + 1, c]
        if j < M - 1:
            ow[j] = ow[j + 1]
    ob[M, 0], ob[M, 1], ob[M, 2], ob[M, 3] = box[0], box[1], box[2], box[3]
    for c in range(4):
        oo[M - 1, c], oe[M - 1, c] = own[c], enc[c]
    ow[M - 1] = wm
    st["obs_n"] = min(st["obs_n"] + 1, M + 1)


@kernel
def window_k(prm, st, m: int, ux, uy) -> tuple[float, float, float, float]:
    """(L3): the box of ``u`` at the last capture from the window of the last ``m`` frames, intersected with
    ``ux, uy`` (ranges). Over the window, ``s_k - s_{k-m} - own moves = int D(s) u dt`` with ``D = -[[pq, q],
    [q^2, 0]]`` of (L1); ``int D(s(t)) dt = m T Dbar``, ``Dbar`` in ``D``'s ranges over the frames' enclosures, and
    ``|int D (u - u_k)| <= |D|max int rho``. The ``q`` row gives ``u_x``, then the ``p`` row ``u_y``."""
    ob, oo, oe, ow = st["obs_box"], st["obs_own"], st["obs_enc"], st["obs_wm"]
    M = oo.shape[0]
    y0lo, y0hi = ob[M, 0] - ob[M - m, 1], ob[M, 1] - ob[M - m, 0]
    y1lo, y1hi = ob[M, 2] - ob[M - m, 3], ob[M, 3] - ob[M - m, 2]
    e0, e1, e2, e3, wm = math.inf, -math.inf, math.inf, -math.inf, 0.0
    for j in range(M - m, M):
        y0lo, y0hi, y1lo, y1hi = y0lo - oo[j, 1], y0hi - oo[j, 0], y1lo - oo[j, 3], y1hi - oo[j, 2]
        e0, e1, e2, e3 = min(e0, oe[j, 0]), max(e1, oe[j, 1]), min(e2, oe[j, 2]), max(e3, oe[j, 3])
        wm = max(wm, ow[j])
    mT = m * prm["frame_period"]
    rate, jump = growth_rates_k(prm, wm)
    rbar = 0.5 * mT * mT * rate + mT * jump  # int_0^{mT} rho
    pq_lo, pq_hi = prod_range_k(e0, e1, e2, e3)
    q2_lo, q2_hi = sq_range_k(e2, e3)
    qa = max(abs(e2), abs(e3))
    err0 = (max(abs(pq_lo), abs(pq_hi)) + qa) * rbar
    err1 = q2_hi * rbar
    err0 += outward_k(err0) + outward_k(abs(y0lo) + abs(y0hi))
    err1 += outward_k(err1) + outward_k(abs(y1lo) + abs(y1hi))
    # the q row: -mean(q^2) u_x in (Y_q +- err_q) / mT
    xlo, xhi = div_range_k(-(y1hi + err1) / mT, -(y1lo - err1) / mT, q2_lo, q2_hi)
    xlo, xhi = max(xlo, ux[0]), min(xhi, ux[1])
    # the p row: -mean(pq) u_x - mean(q) u_y in (Y_p +- err_p) / mT
    a_lo, a_hi = prod_range_k(pq_lo, pq_hi, xlo, xhi)
    ylo, yhi = div_range_k(-(y0hi + err0) / mT - a_hi, -(y0lo - err0) / mT - a_lo, e2, e3)
    return xlo, xhi, max(ylo, uy[0]), min(yhi, uy[1])


@kernel
def observe_k(prm, st) -> bool:
    """(L4): the observer's box of ``u`` at the last capture into ``st["ubox"]``: the last frame's box carried a
    frame (``rho(T)``), intersected with every window of (L3) the kept frames allow. False when the intersection
    is empty (a declared bound on the leader does not hold): the observer is reset to the prior."""
    n = st["obs_n"]
    if not observer_on_k(prm) or n <= 1:
        if n <= 1:
            pr = prior_u_k(prm)
            for c in range(4):
                st["ubox"][c] = pr[c]
        return True
    M = st["obs_own"].shape[0]
    u = grown_k(prm, (st["ubox"][0], st["ubox"][1], st["ubox"][2], st["ubox"][3]),
                growth_k(prm, prm["frame_period"], st["obs_wm"][M - 1]))
    for m in range(1, n):
        w = window_k(prm, st, m, (u[0], u[1]), (u[2], u[3]))
        u = (w[0], w[1], w[2], w[3])
        if not (u[0] <= u[1] and u[2] <= u[3]):
            reset_k(prm, st)
            return False
    for c in range(4):
        st["ubox"][c] = u[c]
    return True
