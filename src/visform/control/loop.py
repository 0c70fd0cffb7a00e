"""The per-frame controller of a robot: law, lost ball, actuator limits (batch-first).

:func:`loop_step` is what runs once per camera frame, on a robot (through
:class:`visform.control.Follower`) and in the sampled-data simulator alike:

1. the measurement is *valid* when finite and inside the image (else: lost, counted);
2. the law of each follower (``"paper"`` (25)-(27), ``"sampled"`` (docs/sampled.md),
   ``"ibvs"``: the classic baseline with the true h and no funnel) gives a command;
3. a lost ball is handled by ``on_lost``: ``stop`` (zero command), ``hold`` (repeat the
   last command) or ``coast`` (run the law on the predicted feature), the last two
   for at most ``max_lost_frames`` frames, then stop; the next valid measurement
   re-acquires;
4. the command is limited: scaled down uniformly to ``|v| <= v_max``, ``|omega| <= omega_max``
   (which keeps its direction in the image), then rate-limited to the accelerations;
   any non-finite value becomes 0. Commands are always finite and inside the limits.
"""

from __future__ import annotations

from typing import NamedTuple

import numpy as np

from visform import funnel
from visform.control import sampled as sl
from visform.camera import interaction_solve
from visform.control.ppc import LawParams, ppc_law, project_lam_hat
from visform.geometry import Array

LAWS = ("paper", "sampled", "ibvs")
ON_LOST = ("stop", "hold", "coast")


class Limits(NamedTuple):
    v_max: Array  # (...,) inf where unlimited
    omega_max: Array
    a_max: Array  # linear acceleration, m/s^2
    alpha_max: Array  # angular acceleration, rad/s^2


class LoopParams(NamedTuple):
    law: Array  # (...,) int index into LAWS
    ppc: LawParams
    sampled: sl.SampledParams
    ibvs_gain: Array  # (...,) 1/s
    lam_ibvs: Array  # (...,) the true 1/h the IBVS baseline is given
    lam_hat0: Array  # (...,) initial estimate of 1/h
    on_lost: Array  # (...,) int index into ON_LOST
    max_lost: Array  # (...,) int
    limits: Limits
    latency: int  # frames between capture and use, known to the controller


class LoopState(NamedTuple):
    t_prev: Array  # (...,) time of the previous step (nan before the first)
    lam_hat: Array  # (...,) the paper law's estimate
    rate_prev: Array  # (...,) its adaptation rate at the previous step
    cmd: Array  # (..., 2) the last command sent
    lost: Array  # (...,) int: consecutive frames without a valid measurement
    s_last: Array  # (..., 2) last valid measurement (paper / ibvs coasting)
    filt: sl.FilterState  # sampled law: estimate at the time of the last processed measurement
    started: Array  # (...,) bool: the filter has been initialized
    hist: Array  # (..., latency + 1, 2) the commands of the last latency + 1 frames, oldest first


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


def law_funnel(ppc: LawParams, law: Array, t: Array) -> tuple[Array, Array]:
    """The funnel each follower's law uses at times ``t`` (..., broadcast against the batch).

    (16)-(19) with (17) for ``paper`` and ``ibvs`` (which has none of its own), the per-side
    funnel (S1) for ``sampled``.
    """
    t = np.asarray(t, float)
    rho = funnel.performance(t, ppc.rho_inf, ppc.C_lo, ppc.C_hi, ppc.decay)
    lower, upper = funnel.bounds(rho, ppc.C_lo, ppc.C_hi)
    side = (np.asarray(law) == 1)[..., None]
    if side.any():
        lo, hi = funnel.per_side_bounds(t, ppc.rho_inf, ppc.C_lo, ppc.C_hi, ppc.decay)
        lower, upper = np.where(side, lo, lower), np.where(side, hi, upper)
    return lower, upper


def make_loop_params(
    ppc: LawParams,
    focal: Array,
    *,
    frame_period: float,
    law: str | Array = "paper",
    lam_hat0: Array | float | None = None,
    lam_true: Array | float | None = None,
    on_lost: str | Array = "hold",
    max_lost_frames: int | Array = 25,
    v_max: float | Array | None = None,
    omega_max: float | Array | None = None,
    a_max: float | Array | None = None,
    alpha_max: float | Array | None = None,
    latency_frames: int = 0,
    bandwidth: float | Array | None = None,
    noise_px: float | Array = 0.5,
    quantize: bool = False,
    drift_psd: float | Array = 0.01,
    ibvs_gain: float | Array = 2.0,
    funnel_margin: float = 0.8,
) -> LoopParams:
    """Per-frame controller parameters for the batch of ``ppc`` (names or arrays of names broadcast).

    ``bandwidth`` (rad/s) of the sampled law defaults to ``max(4, 3 l)``; ``noise_px`` is
    what its filter assumes (plus 1/12 px^2 with ``quantize``, at least 0.1 px).
    ``lam_true`` (the true 1/h) is needed by the IBVS baseline only.
    """
    shape = ppc.h_sign.shape
    full = lambda x: np.broadcast_to(np.asarray(np.inf if x is None else x, float), shape).copy()  # noqa: E731
    index = lambda names, table: np.broadcast_to(  # noqa: E731
        np.vectorize(table.index, otypes=[int])(np.asarray(names)), shape).copy()
    laws = index(law, LAWS)
    if (laws == 2).any() and lam_true is None:
        raise ValueError("law 'ibvs' is the baseline with the true h: give lam_true = 1/h")
    decay = ppc.decay[..., 0]
    bw = sl.default_bandwidth(decay) if bandwidth is None else full(bandwidth)
    var_px = np.maximum(full(noise_px) ** 2 + (1 / 12 if quantize else 0.0), 0.1**2)
    sp = sl.SampledParams(
        s_star=ppc.s_star, C_lo=ppc.C_lo, C_hi=ppc.C_hi, rho_inf=ppc.rho_inf, decay=ppc.decay,
        kappa=sl.contraction(bw, frame_period), funnel_margin=full(funnel_margin),
        h_sign=ppc.h_sign, lam_lo=ppc.lam_lo, lam_hi=ppc.lam_hi,
        meas_var=var_px[..., None] / np.asarray(focal, float) ** 2,
        drift_psd=full(drift_psd), lam_psd=full(1e-2),
    )
    lam0 = ppc.h_sign * ppc.lam_lo if lam_hat0 is None else full(lam_hat0)
    return LoopParams(
        law=laws, ppc=ppc, sampled=sp, ibvs_gain=full(ibvs_gain),
        lam_ibvs=full(np.nan if lam_true is None else lam_true), lam_hat0=lam0,
        on_lost=index(on_lost, ON_LOST), max_lost=np.broadcast_to(np.asarray(max_lost_frames, int), shape).copy(),
        limits=Limits(full(v_max), full(omega_max), full(a_max), full(alpha_max)), latency=int(latency_frames),
    )


def initial_state(params: LoopParams) -> LoopState:
    shape = params.law.shape
    nan2 = np.full(shape + (2,), np.nan)
    x = np.zeros(shape + (5,))
    return LoopState(
        t_prev=np.full(shape, np.nan),
        lam_hat=project_lam_hat(params.ppc, params.lam_hat0),
        rate_prev=np.zeros(shape),
        cmd=np.zeros(shape + (2,)),
        lost=np.zeros(shape, int),
        s_last=nan2,
        filt=sl.FilterState(x, np.broadcast_to(np.eye(5), shape + (5, 5)).copy()),
        started=np.zeros(shape, bool),
        hist=np.zeros(shape + (params.latency + 1, 2)),
    )


def saturate(cmd: Array, prev: Array, limits: Limits, dt: Array) -> tuple[Array, Array]:
    """Limit a command: uniform scaling to the speed limits, then the acceleration limits."""
    cmd = np.where(np.isfinite(cmd), cmd, 0.0)
    v, w = cmd[..., 0], cmd[..., 1]
    with np.errstate(divide="ignore", invalid="ignore"):
        f = np.minimum(1.0, np.minimum(np.where(np.abs(v) > 0, limits.v_max / np.abs(v), np.inf),
                                       np.where(np.abs(w) > 0, limits.omega_max / np.abs(w), np.inf)))
    v, w = v * f, w * f
    dt = np.where(np.isfinite(dt), dt, 0.0)
    v = np.clip(v, prev[..., 0] - limits.a_max * dt, prev[..., 0] + limits.a_max * dt)
    w = np.clip(w, prev[..., 1] - limits.alpha_max * dt, prev[..., 1] + limits.alpha_max * dt)
    out = np.stack([v, w], -1)
    # inside the limits whatever the arithmetic did
    out = np.clip(out, -np.stack([limits.v_max, limits.omega_max], -1), np.stack([limits.v_max, limits.omega_max], -1))
    sat = (np.abs(out - cmd) > 1e-12 * (1 + np.abs(cmd))).any(-1)
    return out, sat


def _ibvs(params: LoopParams, s: Array) -> Array:
    """Classic IBVS: ``[v/h, omega] = -G^-1 k e`` with the true h, no funnel (the baseline)."""
    u = -params.ibvs_gain[..., None] * (s - params.ppc.s_star)
    vbar, omega = interaction_solve(s, u, params.ppc.h_sign)
    return np.stack([vbar / params.lam_ibvs, omega], -1)


def loop_step(params: LoopParams, state: LoopState, z: Array, t: Array, dt: Array) -> tuple[Array, LoopState, StepInfo]:
    """One camera frame: measurement ``z`` (..., 2, NaN when not detected) at time ``t``; ``dt`` the frame period."""
    P = params
    z = np.asarray(z, float)
    t = np.broadcast_to(np.asarray(t, float), P.law.shape)
    t = np.where(np.isfinite(t), np.maximum(t, 0.0), 0.0)  # the funnel starts at t = 0
    dt = np.broadcast_to(np.asarray(dt, float), P.law.shape)
    e = z - P.ppc.s_star
    valid = ((e >= -P.ppc.C_lo) & (e <= P.ppc.C_hi)).all(-1)
    lost = np.where(valid, 0, state.lost + 1)
    within = lost <= P.max_lost
    law = P.law
    out = np.zeros(P.law.shape + (2,))
    clamped = np.zeros(P.law.shape, bool)
    lam_out = np.zeros(P.law.shape)
    s_hat = np.where(valid[..., None], z, np.nan)

    # ---- paper law (25)-(27): lam_hat by Euler over the frame, exact projection ----
    gap = np.where(np.isfinite(state.t_prev), t - state.t_prev, 0.0)
    lam_hat = project_lam_hat(P.ppc, state.lam_hat + gap * state.rate_prev)
    # coasting paper / ibvs: the last measurement moved by (14) with the last command, no leader term
    lam_pred = np.where(law == 2, P.lam_ibvs, lam_hat)
    x_pred = np.concatenate([state.s_last, np.zeros_like(state.s_last), lam_pred[..., None]], -1)
    with np.errstate(invalid="ignore", over="ignore"):  # s_last is NaN before the first measurement
        s_coast = state.s_last + gap[..., None] * sl.feature_rate(x_pred, state.cmd[..., 0], state.cmd[..., 1])
    s_use = np.where(valid[..., None], z, s_coast)
    s_last = np.where(valid[..., None], z, np.where((law != 1)[..., None], s_coast, state.s_last))
    rate = np.zeros(P.law.shape)
    if (law == 0).any():
        o = ppc_law(P.ppc, s_use, t, lam_hat)
        pick = law == 0
        out = np.where(pick[..., None], np.stack([o.v, o.omega], -1), out)
        clamped = np.where(pick, o.diag.clamped, clamped)
        rate = np.where(pick & valid, o.lam_hat_rate, 0.0)
        lam_out = np.where(pick, lam_hat, lam_out)
    if (law == 2).any():
        pick = law == 2
        out = np.where(pick[..., None], _ibvs(P, s_use), out)
        lam_out = np.where(pick, P.lam_ibvs, lam_out)
    s_hat = np.where((law != 1)[..., None], s_use, s_hat)

    # ---- sampled law: filter at the capture time, then predicted to now ----
    filt, started, hist = state.filt, state.started, state.hist
    if (law == 1).any():
        sp = P.sampled
        # the commands that drive the filter; a follower on another law does not drive its (unused) filter
        drive = np.where((law == 1)[..., None, None], hist, 0.0)
        # time update to the capture time of z with the command that was active then
        filt = sl.predict(filt, sp, drive[..., 0, 0], drive[..., 0, 1], dt)
        # (re-)initialize where the first valid measurement arrives
        fresh = valid & ~started
        x0 = np.concatenate([np.where(np.isfinite(z), z, 0.0), np.zeros_like(z), P.lam_hat0[..., None]], -1)
        P0 = np.zeros(P.law.shape + (5, 5))
        P0[..., 0, 0] = P0[..., 1, 1] = np.max(sp.meas_var, -1)
        P0[..., 2, 2] = P0[..., 3, 3] = 0.25  # drift: up to ~0.5/s in normalized units
        P0[..., 4, 4] = ((sp.lam_hi - sp.lam_lo) / 2) ** 2
        filt = sl.FilterState(np.where(fresh[..., None], x0, filt.x), np.where(fresh[..., None, None], P0, filt.P))
        filt = sl.update(filt, sp, np.where(valid[..., None], z, 0.0), valid & started)
        started = started | valid
        # predict to the present with the commands sent since the capture
        now = filt
        for j in range(1, P.latency + 1):
            now = sl.predict(now, sp, drive[..., j, 0], drive[..., j, 1], dt)
        v, w = sl.command(sp, now, t, dt)
        pick = law == 1
        out = np.where(pick[..., None], np.where(started[..., None], np.stack([v, w], -1), 0.0), out)
        s_hat = np.where(pick[..., None], now.x[..., :2], s_hat)
        lam_out = np.where(pick, now.x[..., 4], lam_out)
        lo, hi = law_funnel(P.ppc, law, t)
        e_hat = now.x[..., :2] - P.ppc.s_star
        clamped = np.where(pick, ((e_hat <= lo) | (e_hat >= hi)).any(-1) & started, clamped)

    # ---- lost ball ----
    mode = P.on_lost
    lost_cmd = np.where((mode == 1)[..., None], state.cmd, np.where((mode == 2)[..., None], out, 0.0))
    lost_cmd = np.where(within[..., None], lost_cmd, 0.0)
    out = np.where(valid[..., None], out, lost_cmd)
    cmd, sat = saturate(out, state.cmd, P.limits, dt)
    hist = np.concatenate([hist[..., 1:, :], cmd[..., None, :]], axis=-2)
    new = LoopState(t, lam_hat, rate, cmd, lost, s_last, filt, started, hist)
    lower, upper = law_funnel(P.ppc, law, t)
    info = StepInfo(valid, sat, clamped, lam_out, s_hat, s_hat - P.ppc.s_star, lower, upper, lost)
    return cmd, new, info
