"""The per-frame controller of a robot: law, lost ball, actuator limits.

:func:`step_k` is what runs once per camera frame for one follower, on a robot (through
:class:`visform.control.Follower`), in every simulator and in the sweep engine:

1. the measurement is *valid* when finite and inside the image (else: lost, counted);
2. the follower's law (:class:`~visform.control.records.Law`: the paper's (25)-(27), the sampled
   law of docs/sampled.md, or the IBVS baseline with the true h and no funnel) gives a command;
3. a lost ball is handled by ``on_lost`` (:class:`~visform.control.records.OnLost`): ``stop``
   (zero command), ``hold`` (repeat the last command) or ``coast`` (run the law on the predicted
   feature), the last two for at most ``max_lost`` frames, then stop; the next valid
   measurement re-acquires;
4. the command is limited (:func:`saturate_k`): scaled down uniformly to ``|v| <= v_max``,
   ``|omega| <= omega_max`` (which keeps its direction in the image), then rate-limited to the
   accelerations over the frame period ``T`` (never a clock difference); any non-finite value
   becomes 0. Commands are always finite and inside the limits.

Time: ``t`` is the *present* frame's time, the time at which the command computed from this frame
goes out (non-finite or negative: 0, where the funnel starts); the measurement it is given was
captured ``latency`` frames earlier, at ``t - latency T`` (``latency`` = ``latency_frames``). The
simulators pass ``t = k T`` at frame k with the measurement of frame ``k - latency``; a robot loop that
has capture stamps passes ``capture + latency T`` (:meth:`visform.control.Follower.update` does it with
``capture_time=``). The sampled law predicts from the capture to ``t``, the certified law checks the
funnel at ``t + T`` and ``t + 2 T``. The paper law's estimate is integrated over ``t - t_prev`` limited to
``[0, MAX_GAP_FRAMES T]``, so a clock jump cannot move it (or a coasting prediction) far.

:func:`loop_step` is the batch-first, pure form (a copy of the state in, the new state out).
"""

from __future__ import annotations

import math
from typing import NamedTuple

import numpy as np
from numpy.typing import ArrayLike

from visform import funnel
from visform.camera import own_rate_k, solve_k
from visform.control import baselines as bl
from visform.control import certified as cl
from visform.control import leader as ld
from visform.control import records as rec
from visform.control import sampled as sl
from visform.control.ppc import clip_k, decay_k, in_image_k, law_bounds_k, ppc_k, project_k
from visform.control.records import PARAMS, Law, OnLost, index_of, names, state_dtype
from visform.control.sampled import N_X, X_DP, X_DQ, X_LAM, X_P, X_Q
from visform.control.velocity_loop import VelocityLoop
from visform.geometry import Array
from visform.jit import kernel

LAWS = names(Law)
ON_LOST = names(OnLost)
MAX_GAP_FRAMES = 10.0


@kernel
def filtered_k(law: int) -> bool:
    """The law runs the sampled law's filter (S2)-(S3) and funnel (S1): ``sampled``, and ``certified`` on top of it."""
    return law == Law.SAMPLED or law == Law.CERTIFIED


@kernel
def paper_funnel_d(prm, d0: float, d1: float) -> tuple[float, float, float, float]:
    """The paper's funnel (16)-(19) with (17) as printed (no horizon bound), from the decay factors:
    ``(lower_p, lower_q, upper_p, upper_q)``."""
    lo0, hi0 = funnel.bounds_k(funnel.rho_d(d0, prm["rho_floor"][0]), prm["C_lo"][0], prm["C_hi"][0])
    lo1, hi1 = funnel.bounds_k(funnel.rho_d(d1, prm["rho_floor"][1]), prm["C_lo"][1], prm["C_hi"][1])
    return lo0, lo1, hi0, hi1


@kernel
def law_funnel_d(prm, d0: float, d1: float) -> tuple[float, float, float, float]:
    """The funnel the follower's law uses, from the decay factors: ``(lower_p, lower_q, upper_p, upper_q)``.

    (16)-(19) with (17) for ``paper`` and ``ibvs`` (which has none of its own), (S1) for ``sampled``,
    the horizon side of q bounded in both (:func:`visform.control.ppc.horizon_clip_k`).
    """
    if filtered_k(prm["law"]):
        return sl.sampled_funnel_d(prm, d0, d1)
    return law_bounds_k(prm, d0, d1)


@kernel
def law_funnel_k(prm, t: float) -> tuple[float, float, float, float]:
    """:func:`law_funnel_d` at time t."""
    d0, d1 = decay_k(prm, t)
    return law_funnel_d(prm, d0, d1)


@kernel
def scale_to_limits_k(prm, v: float, omega: float) -> tuple[float, float]:
    """A command scaled down uniformly to ``|v| <= v_max``, ``|omega| <= omega_max`` (its direction in the
    image kept); a non-finite value becomes 0."""
    v = v if math.isfinite(v) else 0.0
    omega = omega if math.isfinite(omega) else 0.0
    fv = prm["v_max"] / abs(v) if abs(v) > 0 else math.inf
    fw = prm["omega_max"] / abs(omega) if abs(omega) > 0 else math.inf
    f = min(1.0, min(fv, fw))
    return v * f, omega * f


@kernel
def saturate_k(prm, v: float, omega: float, v_prev: float, omega_prev: float) -> tuple[float, float, bool]:
    """Limit a command: :func:`scale_to_limits_k`, then the acceleration limits over one frame period."""
    sv, sw = scale_to_limits_k(prm, v, omega)
    T = prm["frame_period"]
    ov = clip_k(sv, v_prev - prm["a_max"] * T, v_prev + prm["a_max"] * T)
    ow = clip_k(sw, omega_prev - prm["alpha_max"] * T, omega_prev + prm["alpha_max"] * T)
    ov = clip_k(ov, -prm["v_max"], prm["v_max"])  # inside the limits whatever the arithmetic did
    ow = clip_k(ow, -prm["omega_max"], prm["omega_max"])
    v = v if math.isfinite(v) else 0.0
    omega = omega if math.isfinite(omega) else 0.0
    sat = abs(ov - v) > 1e-12 * (1 + abs(v)) or abs(ow - omega) > 1e-12 * (1 + abs(omega))
    return ov, ow, sat


@kernel
def ibvs_k(prm, s0: float, s1: float) -> tuple[float, float]:
    """Classic IBVS: ``[v/h, omega] = -G^-1 k e`` with the true h, no funnel (the baseline)."""
    g = prm["ibvs_gain"]
    vbar, omega = solve_k(s0, s1, -g * (s0 - prm["s_star"][0]), -g * (s1 - prm["s_star"][1]), prm["h_sign"])
    return vbar / prm["lam_ibvs"], omega


class Step(NamedTuple):
    """What :func:`step_k` decided in one frame of one follower (numba lowers it as a tuple; read it by name).

    Its fields, in this order, are also the first columns of a frame's info in the simulators (``STEP_COLUMNS``).
    """

    v: float  # the command sent
    omega: float
    valid: bool  # the measurement was used
    saturated: bool  # the command was limited
    clamped: bool  # the law's error was outside its funnel
    lam_hat: float  # the law's estimate of 1/h
    s_p: float  # the feature the law acted on (normalized)
    s_q: float
    v_raw: float  # the law's command before the limits
    omega_raw: float


# the columns of a Step stored as a row of numbers (store_step_k): its fields' order
STEP_COLUMNS = Step._fields
N_STEP = len(STEP_COLUMNS)
(I_V, I_W, I_VALID, I_SAT, I_CLAMPED, I_LAM, I_SP, I_SQ, I_VRAW, I_WRAW) = range(N_STEP)


@kernel(inline=True)
def store_step_k(out, i: int, r) -> None:
    """The Step ``r`` into ``out[i, :N_STEP]`` (booleans as 0 and 1), in the order of :data:`STEP_COLUMNS`."""
    out[i, I_V], out[i, I_W], out[i, I_VALID], out[i, I_SAT] = r.v, r.omega, r.valid, r.saturated
    out[i, I_CLAMPED], out[i, I_LAM], out[i, I_SP], out[i, I_SQ] = r.clamped, r.lam_hat, r.s_p, r.s_q
    out[i, I_VRAW], out[i, I_WRAW] = r.v_raw, r.omega_raw


@kernel
def continuous_law_k(prm, s0: float, s1: float, t: float, lam_hat: float) -> tuple[float, float, float, bool]:
    """The follower's law in continuous time on the true feature: ``(v, omega, lam_hat', clamped)``.

    The paper's law (25)-(27) or the IBVS baseline (zero command when the ball is out of the image),
    the command scaled to the speed limits (:func:`scale_to_limits_k`). The sampled law and the
    acceleration limits have no continuous-time form (the scenario checks refuse them there).
    """
    law = prm["law"]
    if law == Law.IBVS or law == Law.CBF or law == Law.FUNNEL_SD:
        v, omega, clamped = 0.0, 0.0, False
        if in_image_k(prm, s0, s1):
            if law == Law.IBVS:
                v, omega = ibvs_k(prm, s0, s1)
            elif law == Law.CBF:  # the plain CBF condition: no sample to cover
                v, omega, clamped = bl.cbf_k(prm, s0, s1, 0.0)
            else:  # the relay of the sampled funnel law; the scenario checks refuse it in continuous mode
                v, omega, clamped = bl.funnel_sd_k(prm, s0, s1, max(t, 0.0) if math.isfinite(t) else 0.0)
        rate = 0.0
    else:
        law_out = ppc_k(prm, s0, s1, t, lam_hat)
        v, omega, rate, clamped = law_out.v, law_out.omega, law_out.rate, law_out.clamped
    v, omega = scale_to_limits_k(prm, v, omega)
    return v, omega, rate, clamped


@kernel
def init_state_k(prm, st) -> None:
    """The state of a follower before its first frame."""
    st["t_prev"] = math.nan
    st["lam_hat"] = project_k(prm, prm["lam_hat0"])
    st["rate_prev"] = 0.0
    st["lost"] = 0
    st["started"] = False
    st["box_on"] = False
    st["flags"] = 0
    ld.reset_k(prm, st)
    for c in range(2):
        st["cmd"][c] = 0.0
        st["cmd_before"][c] = 0.0
        st["ua"][c, 0], st["ua"][c, 1] = 0.0, 0.0
        st["s_last"][c] = math.nan
        for r in range(st["hist"].shape[0]):
            st["hist"][r, c] = 0.0
            st["ua_hist"][r, c, 0], st["ua_hist"][r, c, 1] = 0.0, 0.0
    for r in range(N_X):
        st["x"][r] = 0.0
        st["x_now"][r] = 0.0
        for c in range(N_X):
            st["P"][r, c] = 1.0 if r == c else 0.0


@kernel(inline=True)
def _filter_start(prm, x, P, z0: float, z1: float) -> None:
    """The sampled law's filter (re-)initialized at a first valid measurement ``z``: no drift, ``lam_hat0``."""
    x[X_P], x[X_Q], x[X_DP], x[X_DQ], x[X_LAM] = z0, z1, 0.0, 0.0, prm["lam_hat0"]
    for r in range(N_X):
        for c in range(N_X):
            P[r, c] = 0.0
    P[X_P, X_P] = P[X_Q, X_Q] = max(prm["meas_var"][0], prm["meas_var"][1])
    P[X_DP, X_DP] = P[X_DQ, X_DQ] = 0.25  # drift: up to ~0.5/s in normalized units
    half = (prm["lam_hi"] - prm["lam_lo"]) / 2
    P[X_LAM, X_LAM] = half * half


@kernel
def _sampled_law(prm, st, z0: float, z1: float, valid: bool, t: float):
    """(S2)-(S6) on this frame: the filter at the capture time, predicted to the present; (v, omega, clamped)."""
    x, P, hist = st["x"], st["P"], st["hist"]
    T = prm["frame_period"]
    sl.predict_k(prm, x, P, hist[0, 0], hist[0, 1], T)  # to the capture time, with the command active then
    if valid and not st["started"]:  # (re-)initialized at the first valid measurement
        _filter_start(prm, x, P, z0, z1)
    elif valid and st["started"]:
        sl.update_k(prm, x, P, z0, z1)
    x[X_LAM] = sl.lam_in_set_k(prm, x[X_LAM])
    st["started"] = st["started"] or valid
    # to the present: F keeps lam's row of the identity, so of the covariance only lam's
    # variance is needed, and it grows by the process noise alone
    now = st["x_now"]
    for r in range(N_X):
        now[r] = x[r]
    L = hist.shape[0] - 1
    for j in range(1, L + 1):
        sl.predict_mean_k(now, hist[j, 0], hist[j, 1], T)
    v, omega, clamped = 0.0, 0.0, False
    if st["started"]:
        v, omega = sl.command_k(prm, now, P[X_LAM, X_LAM] + L * prm["lam_psd"] * T, t)
        d0, d1 = decay_k(prm, t)
        lo0, lo1, hi0, hi1 = law_funnel_d(prm, d0, d1)
        e0 = now[X_P] - prm["s_star"][0]
        e1 = now[X_Q] - prm["s_star"][1]
        clamped = e0 <= lo0 or e0 >= hi0 or e1 <= lo1 or e1 >= hi1
    return v, omega, clamped


@kernel
def _certified_law(prm, st, z0: float, z1: float, valid: bool, t: float):
    """(C1)-(C3) on this frame: the sampled law's command as the nominal one, then the certified command
    closest to it; ``st["flags"]`` says how it went. Every frame is certified or flagged: without a box (before
    the first measurement, or when (C2) found no enclosure) the nominal command goes out, ``UNCERTIFIED``, and
    before the first valid measurement (none of the filter's yet, this frame's included) also ``UNMEASURED``."""
    v, omega, clamped = _sampled_law(prm, st, z0, z1, valid, t)
    flags = cl.box_update_k(prm, st, z0, z1, valid)
    if st["box_on"]:
        v, omega, f = cl.certify_k(prm, st, t, v, omega)
        flags |= f
    else:
        flags |= cl.UNCERTIFIED
        if not st["started"]:
            flags |= cl.UNMEASURED
    st["flags"] = flags
    return v, omega, clamped


@kernel(inline=True)
def _estimate(prm, st, t: float) -> tuple[float, float]:
    """The time since the last frame (limited to ``[0, MAX_GAP_FRAMES T]``) and the paper law's lam_hat moved
    over it by Euler, projected exactly: ``(gap, lam_hat)``."""
    gap = clip_k(t - st["t_prev"], 0.0, MAX_GAP_FRAMES * prm["frame_period"]) if math.isfinite(st["t_prev"]) else 0.0
    return gap, project_k(prm, st["lam_hat"] + gap * st["rate_prev"])


@kernel(inline=True)
def _acted_feature(prm, st, z0: float, z1: float, valid: bool, gap: float, lam_hat: float) -> tuple[float, float]:
    """The feature the unfiltered laws act on: the measurement, or when lost (coasting paper / ibvs) the last
    measurement moved by (14) with the last command over ``gap``, no leader term; kept in ``st["s_last"]``."""
    s_last = st["s_last"]
    lam_pred = bl.coast_lam_k(prm, lam_hat)
    r0, r1 = own_rate_k(s_last[0], s_last[1], lam_pred * st["cmd"][0], st["cmd"][1])
    c0, c1 = s_last[0] + gap * r0, s_last[1] + gap * r1
    s0, s1 = (z0, z1) if valid else (c0, c1)
    if valid:
        s_last[0], s_last[1] = z0, z1
    elif not filtered_k(prm["law"]):
        s_last[0], s_last[1] = c0, c1
    return s0, s1


@kernel(inline=True)
def _law_command(prm, st, s0: float, s1: float, z0: float, z1: float, valid: bool, t: float, lam_hat: float):
    """The follower's law on this frame (:class:`~visform.control.records.Law`): ``(v, omega, rate, clamped, lam,
    s0, s1)``, the command, the paper law's adaptation rate, whether its error was outside its funnel, its
    estimate of 1/h and the feature it acted on (the filtered laws: their present estimate)."""
    law = prm["law"]
    v, omega, rate, clamped, lam_out = 0.0, 0.0, 0.0, False, 0.0
    if law == Law.PAPER:
        law_out = ppc_k(prm, s0, s1, t, lam_hat)
        v, omega, clamped, lam_out = law_out.v, law_out.omega, law_out.clamped, lam_hat
        rate = law_out.rate if valid else 0.0
    elif law == Law.IBVS:
        v, omega = ibvs_k(prm, s0, s1)
        lam_out = prm["lam_ibvs"]
    elif law == Law.FUNNEL_SD:
        v, omega, clamped = bl.funnel_sd_k(prm, s0, s1, t)
        lam_out = bl.sd_lam_k(prm)
    elif law == Law.CBF:
        v, omega, clamped = bl.cbf_k(prm, s0, s1, bl.cbf_horizon_k(prm))  # clamped: the filter changed the IBVS command
        lam_out = prm["lam_ibvs"]
    else:
        if law == Law.SAMPLED:
            v, omega, clamped = _sampled_law(prm, st, z0, z1, valid, t)
        else:
            v, omega, clamped = _certified_law(prm, st, z0, z1, valid, t)
        now = st["x_now"]
        s0, s1, lam_out = now[X_P], now[X_Q], now[X_LAM]
    return v, omega, rate, clamped, lam_out, s0, s1


@kernel(inline=True)
def _on_lost(prm, st, v: float, omega: float, valid: bool, within: bool) -> tuple[float, float]:
    """A lost ball's command (``on_lost``, for at most ``max_lost`` frames: ``within``); the certified law carries
    its box through lost frames and keeps its own command."""
    if not valid and prm["law"] != Law.CERTIFIED:
        mode = prm["on_lost"]
        if not within or mode == OnLost.STOP:
            return 0.0, 0.0
        if mode == OnLost.HOLD:
            return st["cmd"][0], st["cmd"][1]
    return v, omega


@kernel(inline=True)
def _push_command(st, v: float, omega: float) -> None:
    """The command sent this frame into the state: the command history (oldest first, the ranges of the velocity
    loop's output with it, the command shifted out in ``cmd_before``) and ``st["cmd"]``."""
    hist, uah = st["hist"], st["ua_hist"]
    last = hist.shape[0] - 1
    st["cmd_before"][0], st["cmd_before"][1] = hist[0, 0], hist[0, 1]
    for j in range(last):
        hist[j, 0], hist[j, 1] = hist[j + 1, 0], hist[j + 1, 1]
        for c in range(2):
            uah[j, c, 0], uah[j, c, 1] = uah[j + 1, c, 0], uah[j + 1, c, 1]
    hist[last, 0], hist[last, 1] = v, omega
    for c in range(2):
        uah[last, c, 0], uah[last, c, 1] = st["ua"][c, 0], st["ua"][c, 1]
    st["cmd"][0], st["cmd"][1] = v, omega


@kernel
def step_k(prm, st, z0: float, z1: float, t: float) -> Step:
    """One camera frame of one follower at the present time ``t`` (when its command goes out): the measurement
    ``(z0, z1)`` (normalized, NaN when not detected) captured ``latency`` frames earlier, at ``t - latency T``.

    Updates the state record ``st`` in place; returns the :class:`Step`: the command sent, whether the
    measurement was used, whether the command was limited, whether the law's error was outside its funnel, its
    estimate of 1/h, the feature it acted on, and the command before the limits.
    """
    t = max(t, 0.0) if math.isfinite(t) else 0.0
    if prm["law"] == Law.CERTIFIED:  # a detector's error within its bound may put z just outside the image
        z0, z1 = cl.image_clip_k(prm, z0, z1)  # (docs/certified.md)
    valid = in_image_k(prm, z0, z1)
    st["lost"] = 0 if valid else st["lost"] + 1
    within = st["lost"] <= prm["max_lost"]
    gap, lam_hat = _estimate(prm, st, t)
    s0, s1 = _acted_feature(prm, st, z0, z1, valid, gap, lam_hat)
    v, omega, rate, clamped, lam_out, s0, s1 = _law_command(prm, st, s0, s1, z0, z1, valid, t, lam_hat)
    v, omega = _on_lost(prm, st, v, omega, valid, within)
    nv, nw, sat = saturate_k(prm, v, omega, st["cmd"][0], st["cmd"][1])
    _push_command(st, nv, nw)
    st["t_prev"] = t
    st["lam_hat"] = lam_hat
    st["rate_prev"] = rate
    return Step(nv, nw, valid, sat, clamped, lam_out, s0, s1, v, omega)


@kernel
def predicted_next_k(prm, st) -> tuple[float, float]:
    """Where the follower's law expects the ball at the next frame's capture (NaN: no estimate): the
    detector's gate. Sampled law: its filter through the commands held since the last capture (S3);
    paper and ibvs: the last measurement moved by (14) with the last command over one frame."""
    T = prm["frame_period"]
    if filtered_k(prm["law"]):
        if not st["started"]:
            return math.nan, math.nan
        now = st["x_now"]  # scratch: step_k refills it from x each frame
        for r in range(N_X):
            now[r] = st["x"][r]
        for j in range(st["hist"].shape[0]):
            sl.predict_mean_k(now, st["hist"][j, 0], st["hist"][j, 1], T)
        return now[X_P], now[X_Q]
    lam = bl.coast_lam_k(prm, st["lam_hat"])
    s = st["s_last"]
    r0, r1 = own_rate_k(s[0], s[1], lam * st["cmd"][0], st["cmd"][1])
    return s[0] + T * r0, s[1] + T * r1


@kernel
def predicted_many_k(prm, st, out) -> None:
    """:func:`predicted_next_k` of every follower into ``out`` (F, 2)."""
    for j in range(prm.shape[0]):
        out[j, 0], out[j, 1] = predicted_next_k(prm[j], st[j])


# loop_step's columns: a Step, the frames lost, the law's funnel (lower_p, lower_q, upper_p, upper_q)
(C_LOST, C_LO_P, C_LO_Q, C_HI_P, C_HI_Q) = range(N_STEP, N_STEP + 5)
N_STEP_COLS = N_STEP + 5


@kernel
def _step_many(prm, st, z, t, out) -> None:
    for i in range(prm.shape[0]):
        store_step_k(out, i, step_k(prm[i], st[i], z[i, 0], z[i, 1], t[i]))
        out[i, C_LOST] = st[i]["lost"]
        lo0, lo1, hi0, hi1 = law_funnel_k(prm[i], max(t[i], 0.0) if math.isfinite(t[i]) else 0.0)
        out[i, C_LO_P], out[i, C_LO_Q], out[i, C_HI_P], out[i, C_HI_Q] = lo0, lo1, hi0, hi1


@kernel
def _init_many(prm, st) -> None:
    for i in range(prm.shape[0]):
        init_state_k(prm[i], st[i])


class StepInfo(NamedTuple):
    valid: Array  # measurement used
    saturated: Array  # the command was limited
    clamped: Array  # the law's error was outside its funnel
    lam_hat: Array  # the law's estimate of 1/h
    s_hat: Array  # (..., 2) the feature the law acted on
    e: Array  # (..., 2) s_hat - s*
    lower: Array  # (..., 2) the law's funnel at t ((17) for paper and ibvs, (S1) for sampled)
    upper: Array
    lost: Array  # consecutive frames without a valid measurement
    cmd_raw: Array  # (..., 2) the law's command before the limits


def make_loop_params(
    ppc: np.ndarray,
    focal: Array,
    *,
    frame_period: float,
    law: str | Array = rec.LOOP_DEFAULTS.law,
    lam_hat0: Array | float | None = None,
    lam_true: Array | float | None = None,
    on_lost: str | Array = rec.LOOP_DEFAULTS.on_lost,
    max_lost_frames: int | Array = rec.LOOP_DEFAULTS.max_lost_frames,
    v_max: float | Array | None = None,
    omega_max: float | Array | None = None,
    a_max: float | Array | None = None,
    alpha_max: float | Array | None = None,
    latency_frames: int = 0,
    bandwidth: float | Array | None = None,
    noise_px: float | Array = 0.5,
    quantize: bool = False,
    drift_psd: float | Array = rec.LOOP_DEFAULTS.drift_psd,
    ibvs_gain: float | Array = rec.LOOP_DEFAULTS.ibvs_gain,
    funnel_margin: float = 0.8,
    sd_threshold: float | Array = rec.LOOP_DEFAULTS.sd_threshold,
    sd_beta: Array | None = None,
    cbf_alpha: float | Array = rec.LOOP_DEFAULTS.cbf_alpha,
    drift_bound: Array | float = 0.0,
    velocity_lag: Array | float = 0.0, velocity_loop: VelocityLoop | None = None, plant_loop: Array | str = "worst",
    plant_offset: Array | None = None,
    leader_speed: float | Array | None = None,
    leader_motion: rec.LeaderMotion = rec.LeaderMotion(),
    noise_bound_px: float | Array | None = None,
) -> np.recarray:
    """The records of :func:`visform.control.ppc.make_params` with the per-frame loop's fields set.

    Names or arrays of names broadcast over the batch; the defaults are the scenario files' ``[controller]`` ones
    (``LOOP_DEFAULTS``). ``bandwidth`` (rad/s) of the sampled law defaults to ``max(4, 3 l)``; ``noise_px`` is what
    its filter assumes (plus 1/12 px^2 with ``quantize``, at least 0.1 px). ``lam_true`` (the true 1/h): the laws
    that need the true h (``LAW_INFO``). The baselines of docs/baselines.md: ``sd_threshold`` (in (0, 1)) and
    ``sd_beta`` ((..., 2), normalized units/s; default :func:`visform.control.baselines.default_sd_beta`) of
    ``funnel_sd``, ``cbf_alpha`` (1/s, > 0) of ``cbf``, ``drift_bound`` ((..., 2), normalized units/s) of both.
    The certified law's leader (docs/certified.md, section 2a): ``leader_speed`` (m/s, None: unbounded) and
    ``leader_motion`` (:class:`visform.control.records.LeaderMotion`) bound it. The velocity loop: :func:`_loop_fields`.
    """
    P = np.array(ppc, copy=True).view(np.recarray)
    shape = P.shape
    full = lambda x: np.broadcast_to(np.asarray(np.inf if x is None else x, float), shape)  # noqa: E731
    P.law = np.broadcast_to(index_of(Law, law), shape)
    _check_true_h(P, lam_true)
    P.frame_period = frame_period
    _sampled_fields(P, focal, frame_period, bandwidth, noise_px, quantize, drift_psd, funnel_margin)
    P.lam_hat0 = P.lam_hat0 if lam_hat0 is None else full(lam_hat0)
    P.ibvs_gain, P.lam_ibvs = full(ibvs_gain), full(np.nan if lam_true is None else lam_true)
    P.on_lost = np.broadcast_to(index_of(OnLost, on_lost), shape)
    P.max_lost = np.broadcast_to(np.asarray(max_lost_frames, np.int64), shape)
    P.v_max, P.omega_max, P.a_max, P.alpha_max = full(v_max), full(omega_max), full(a_max), full(alpha_max)
    P.latency = int(latency_frames)
    _baseline_fields(P, sd_threshold, sd_beta, cbf_alpha, drift_bound)
    _loop_fields(P, velocity_lag, velocity_loop, plant_loop, plant_offset)
    _leader_fields(P, leader_speed, leader_motion)
    _certified_fields(P, focal, noise_bound_px, noise_px, quantize)
    return P


def _sampled_fields(P: np.recarray, focal, frame_period, bandwidth, noise_px, quantize, drift_psd,
                    funnel_margin) -> None:
    """The sampled law's fields (S1)-(S6): its bandwidth, its filter's noises, its funnel margin."""
    full = lambda x: np.broadcast_to(np.asarray(np.inf if x is None else x, float), P.shape)  # noqa: E731
    bw = sl.default_bandwidth(P.decay[..., 0]) if bandwidth is None else full(bandwidth)
    var_px = np.maximum(full(noise_px) ** 2 + (1 / 12 if quantize else 0.0), 0.1**2)
    P.kappa = sl.contraction(bw, frame_period)
    P.funnel_margin = funnel_margin
    P.meas_var = var_px[..., None] / np.asarray(focal, float) ** 2
    P.drift_psd = full(drift_psd)
    P.lam_psd = 1e-2


def _baseline_fields(P: np.recarray, sd_threshold, sd_beta, cbf_alpha, drift_bound) -> None:
    """The fields of the literature's baselines (docs/baselines.md), checked."""
    shape = P.shape
    thr = np.broadcast_to(np.asarray(sd_threshold, float), shape)
    if not ((thr > 0) & (thr < 1)).all():
        raise ValueError(f"sd_threshold must be in (0, 1), got {sorted(set(thr.ravel().tolist()))}")
    P.sd_threshold = thr
    beta = bl.default_sd_beta(P, thr) if sd_beta is None else np.broadcast_to(np.asarray(sd_beta, float), shape + (2,))
    if not (np.isfinite(beta) & (beta > 0)).all():
        raise ValueError("sd_beta must be finite and > 0 (normalized units/s)")
    P.sd_beta = beta
    alpha = np.broadcast_to(np.asarray(cbf_alpha, float), shape)
    if not (np.isfinite(alpha) & (alpha > 0)).all():
        raise ValueError("cbf_alpha must be finite and > 0 (1/s)")
    P.cbf_alpha = alpha
    drift = np.broadcast_to(np.asarray(drift_bound, float), shape + (2,))
    if not (np.isfinite(drift) & (drift >= 0)).all():
        raise ValueError("drift_bound must be finite and >= 0 (normalized units/s)")
    P.drift_bound = drift


def _check_true_h(P: np.recarray, lam_true) -> None:
    """The laws that need the true h (:data:`visform.control.records.LAW_INFO`) are given it."""
    if rec.law_mask(P.law, "needs_true_h").any() and lam_true is None:
        laws = " and ".join(repr(x) for x in rec.law_names(needs_true_h=True))
        raise ValueError(f"laws {laws} are the baselines with the true h: give lam_true = 1/h")


def _leader_fields(P: np.recarray, leader_speed, motion: rec.LeaderMotion) -> None:
    """The certified law's bounds on the leader's motion (docs/certified.md, section 2a), checked."""
    full = lambda x: np.broadcast_to(np.asarray(np.inf if x is None else x, float), P.shape)  # noqa: E731
    for name, value, unit in (("leader_speed", leader_speed, "m/s"), ("leader_accel", motion.accel, "m/s^2"),
                              ("leader_turn_rate", motion.turn_rate, "rad/s"), ("leader_jump", motion.jump, "m/s")):
        x = full(value)
        if (np.isnan(x) | (x < 0)).any():
            raise ValueError(f"{name} must be >= 0 ({unit})")
        setattr(P, name, x)


def _loop_fields(P: np.recarray, velocity_lag, velocity_loop: VelocityLoop | None, plant_loop, plant_offset) -> None:
    """The velocity loop's interval model (control/velocity_loop.py; without ``velocity_loop``, ``velocity_lag`` (s,
    per channel) is the exact lag, its one member) and the member the kinematic plant runs (``plant_loop``: a name of
    :meth:`VelocityLoop.member`, or a (..., 2, 3) array ``[channel, (gain, dead time, tau)]``), checked."""
    shape = P.shape
    T = np.asarray(P.frame_period)[..., None]
    if velocity_loop is None:
        lag = np.broadcast_to(np.asarray(velocity_lag, float), shape + (2,))
        if not (np.isfinite(lag) & (lag >= 0)).all():
            raise ValueError("velocity_lag must be finite and >= 0 (s)")
        P.loop_gain, P.loop_dead_time, P.loop_tau = 1.0, 0.0, np.stack([lag, lag], -1)
        P.loop_disturbance = 0.0
        exact = np.stack([np.ones_like(lag), np.zeros_like(lag), lag], -1)
        member = exact if isinstance(plant_loop, str) else np.asarray(plant_loop, float)
    else:
        g, d, tau = velocity_loop.arrays()
        if (d[:, 1] >= T).any():
            raise ValueError(f"velocity_loop.dead_time: the longest dead time must be below a frame period "
                             f"({float(T.min()):g} s), got {d[:, 1].max():g} s")
        P.loop_gain, P.loop_dead_time, P.loop_tau = g, d, tau
        P.loop_disturbance = np.asarray(velocity_loop.disturbance, float)
        member = velocity_loop.member(plant_loop) if isinstance(plant_loop, str) else np.asarray(plant_loop, float)
    member = np.broadcast_to(member, shape + (2, 3))
    if not (np.isfinite(member).all() and (member[..., 0] > 0).all() and (member[..., 1:] >= 0).all()):
        raise ValueError("plant_loop: gains > 0, dead times and time constants >= 0 and finite")
    if (member[..., 1] >= T).any():
        raise ValueError("plant_loop: the dead time must be below a frame period")
    P.plant_loop = member
    _offset_field(P, velocity_loop, plant_loop, plant_offset)


def _offset_field(P: np.recarray, velocity_loop: VelocityLoop | None, plant_loop, plant_offset) -> None:
    """(V1')'s disturbance the kinematic plant adds (``plant_offset`` (..., 2), else the named member's
    :meth:`VelocityLoop.offset`, else none), checked: within the declared ``disturbance``."""
    delta = np.zeros(2) if velocity_loop is None else np.asarray(velocity_loop.disturbance, float)
    if plant_offset is None:
        plant_offset = (velocity_loop.offset(plant_loop) if velocity_loop is not None and isinstance(plant_loop, str)
                        and plant_loop != "random" else np.zeros(2))
    off = np.broadcast_to(np.asarray(plant_offset, float), P.shape + (2,))
    if not (np.isfinite(off).all() and (np.abs(off) <= delta).all()):
        raise ValueError(f"plant_offset: must be finite and within the declared disturbance {delta.tolist()}")
    P.plant_offset = off


def _certified_fields(P: np.recarray, focal, noise_bound_px, noise_px, quantize) -> None:
    """The certified law's declared bounds (docs/certified.md), checked."""
    shape = P.shape
    full = lambda x: np.broadcast_to(np.asarray(np.inf if x is None else x, float), shape)  # noqa: E731
    nb = 4.0 * full(noise_px) if noise_bound_px is None else full(noise_bound_px)
    if (np.isnan(nb) | (nb < 0)).any():
        raise ValueError("noise_bound_px must be >= 0 (px)")
    P.noise_bound = (nb + (0.5 if quantize else 0.0))[..., None] / np.asarray(focal, float)
    lim = rec.law_mask(P.law, "needs_limits")
    if lim.any() and not (np.isfinite(P.v_max[lim]).all() and np.isfinite(P.omega_max[lim]).all()):
        laws = " and ".join(repr(x) for x in rec.law_names(needs_limits=True))
        raise ValueError(f"law {laws} needs finite v_max and omega_max (its worst case is bounded by them)")
    if rec.law_mask(P.law, "certifies").any():
        cl.set_cert_margins_k(np.asarray(P).reshape(-1))


def initial_state(params: np.ndarray) -> np.ndarray:
    """The state records (same shape as ``params``) before the first frame."""
    params = np.asarray(params)
    latency = int(params["latency"].max()) if params.size else 0
    if params.size and (params["latency"] != latency).any():
        raise ValueError("followers stepped together share one latency")
    st = np.zeros(params.shape, state_dtype(latency))
    _init_many(params.reshape(-1), st.reshape(-1))
    return st


def loop_step(params: np.ndarray, state: np.ndarray, z: ArrayLike, t: ArrayLike) -> tuple[Array, np.ndarray, StepInfo]:
    """:func:`step_k` for a batch: measurements ``z`` (..., 2, NaN when not detected) at the present times ``t``
    (when the commands go out; each measurement was captured ``latency`` frames earlier, at ``t - latency T``).

    Pure: returns ``(cmd (..., 2), new state, StepInfo)``, the state given is not changed.
    """
    params = np.asarray(params)
    shape = params.shape
    st = np.array(state, copy=True)
    zz = np.ascontiguousarray(np.broadcast_to(np.asarray(z, float), shape + (2,))).reshape(-1, 2)
    tt = np.ascontiguousarray(np.broadcast_to(np.asarray(t, float), shape)).reshape(-1)
    out = np.empty((zz.shape[0], N_STEP_COLS))
    with np.errstate(all="ignore"):
        _step_many(params.reshape(-1), st.reshape(-1), zz, tt, out)
    out = out.reshape(shape + (N_STEP_COLS,))
    s_hat = out[..., I_SP:I_SQ + 1]
    info = StepInfo(out[..., I_VALID] > 0, out[..., I_SAT] > 0, out[..., I_CLAMPED] > 0, out[..., I_LAM], s_hat,
                    s_hat - params["s_star"], out[..., C_LO_P:C_LO_Q + 1], out[..., C_HI_P:C_HI_Q + 1],
                    out[..., C_LOST].astype(int), out[..., I_VRAW:I_WRAW + 1])
    return out[..., I_V:I_W + 1], st, info


@kernel
def _funnel_many(prm, t, out) -> None:
    for i in range(prm.shape[0]):
        out[i, 0], out[i, 1], out[i, 2], out[i, 3] = law_funnel_k(prm[i], t[i])


@kernel
def _paper_funnel_many(prm, t, out) -> None:
    for i in range(prm.shape[0]):
        d0, d1 = decay_k(prm[i], t[i])
        out[i, 0], out[i, 1], out[i, 2], out[i, 3] = paper_funnel_d(prm[i], d0, d1)


def paper_funnel(params: np.ndarray, t: ArrayLike) -> tuple[Array, Array]:
    """:func:`paper_funnel_d` batch-first: the paper's (16)-(19) as printed, ``(lower, upper)`` (..., 2)."""
    return _funnel_batch(_paper_funnel_many, params, t)


def law_funnel(params: np.ndarray, t: ArrayLike) -> tuple[Array, Array]:
    """:func:`law_funnel_k` batch-first: ``(lower, upper)`` (..., 2) of records (...) at times ``t``."""
    return _funnel_batch(_funnel_many, params, t)


def _funnel_batch(many, params: np.ndarray, t: ArrayLike) -> tuple[Array, Array]:
    params = np.asarray(params)
    t = np.asarray(t, float)
    shape = np.broadcast_shapes(params.shape, t.shape)
    out = np.empty((int(np.prod(shape)), 4))
    many(np.ascontiguousarray(np.broadcast_to(params, shape)).reshape(-1),
         np.ascontiguousarray(np.broadcast_to(t, shape)).reshape(-1), out)
    out = out.reshape(shape + (4,))
    return out[..., 0:2], out[..., 2:4]


__all__ = ["LAWS", "ON_LOST", "PARAMS", "STEP_COLUMNS", "Step", "StepInfo", "initial_state", "law_funnel", "loop_step",
           "make_loop_params", "paper_funnel", "step_k", "store_step_k"]
