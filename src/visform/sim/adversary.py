"""A worst-case driver of the certified law's per-frame kernel (issue 19; docs/adversary.md).

The certified law's claim (docs/certified.md, section 2): if the declared bounds hold, a follower whose frames are
all certified (from its first measurement on) stays inside its funnel, and so inside the image, at *all* times,
between frames too. This module searches, within the bounds, for a run that breaks it.

**The run** (:func:`simulate`, one compiled kernel): one leader-follower pair. The follower is a unicycle with the
camera on its axle, starting at the origin with heading 0; the leader's ball sits where the true start feature
``s0`` and the true ``h`` put it (``x = h / q0``, ``y = -p0 x``). Every frame ``k`` at ``t = k T``:

1. the camera captures the true feature (the exact projection (10), (13) of the relative pose); the detector's
   error is the adversary's, within ``+-noise_bound`` per coordinate, the measurement clipped to the true image
   (which keeps the error within the bound); a ball out of the true image or behind the camera is not seen;
2. the law gets the measurement captured ``latency`` frames earlier (NaN before the first) and the present time,
   through :func:`visform.control.loop.step_k`, which limits its command itself; the frame's flags are read from
   the state (``st["flags"]``);
3. the frame is integrated in ``n_sub`` substeps: the follower's velocity loop is the first-order lag per channel
   (exact: :func:`visform.control.certified.lag_mean_k` over each substep, the arc of that mean velocity), the
   leader moves at the adversary's velocity (``|v_l| <= leader_speed``, any heading, re-chosen every substep;
   with the leader's acceleration and turn rate bounded, a unicycle that turns and speeds up towards it as fast
   as they allow, :func:`_bounded_leader_k`),
   and after each substep the true feature is measured against the law's funnel
   (:func:`visform.control.loop.law_funnel_k` at that time) and against the true image.

**The adversary's choices** (:class:`Choices`): once per run the true ``|1/h|`` (anywhere in its interval, the
ends included); per frame the leader's mode (``PUSH`` the ball along a fixed image direction, ``GREEDY`` towards
the funnel edge nearest in ratio, ``HEADING`` a fixed world heading, ``COUNTER`` against the image motion the
follower's own velocity causes) with its angle and speed, and the detector's error (``FIXED`` a given fraction of
the bound per coordinate, ``HIDE`` the true error shrunk by the full bound, ``EXAGGERATE`` it grown).

**What is the claim about** (:class:`RunResult`): the times from the first measurement's frame ``t_L`` to the start
of the first uncertified frame at or after ``L`` (the whole run when every frame from ``L`` on is certified):
``covered_ratio`` / ``covered_image_ratio``. A *violation* is a run whose frames from ``L`` on are all certified
and whose covered funnel ratio reaches 1 or whose ball leaves the true image; a *prefix violation* the same on a
run with uncertified frames, before the first of them (the certificate's induction covers that stretch too).

**The search** (:func:`worst_case`): restarts (the constant strategies of :func:`structured_choices`, then random
piecewise-constant choices, from one segment to one every few frames), then hill climbing from the best few
(:func:`mutate`: one frame range's leader or detector choices redrawn, signs flipped, angles nudged, everything
shifted in time, the true h moved), all randomness from the Generator given, the budget counted in runs. The
objective (:func:`default_objective`) is the covered worst case, and past 1 the share of certified frames, so that
a climb that found a violation before an uncertified frame goes on towards one with every frame certified.
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any, NamedTuple

import numpy as np

from visform import funnel
from visform.camera import feature_k, own_rate_k
from visform.control.certified import INCONSISTENT, UNCERTIFIED, lag_mean_k, set_cert_margins_k
from visform.control.loop import init_state_k, initial_state, law_funnel_k, step_k
from visform.control.records import Law
from visform.geometry import arc_k, relative_k
from visform.jit import kernel

# the leader's modes, per frame
PUSH, GREEDY, HEADING, COUNTER = range(4)
LEAD_MODES = ("push", "greedy", "heading", "counter")
# the detector's modes, per frame
FIXED, HIDE, EXAGGERATE = range(3)
NOISE_MODES = ("fixed", "hide", "exaggerate")
# columns of a run's per-frame record
(F_T, F_P, F_Q, F_ZP, F_ZQ, F_V, F_W, F_FLAGS, F_RATIO, F_IMAGE) = range(10)
N_FRAME_COLS = 10
# columns of a run's result row
(R_WORST, R_WORST_IMG, R_COV, R_COV_IMG, R_T_COV, R_LEFT, R_LEFT_COV, R_FIRST_UNC, R_N_UNC, R_N_INC, R_N_LOST,
 R_T_WORST, R_PRE) = range(13)
N_RES = 13


# ---------------------------------------------------------------- the compiled run
@kernel
def _image_ratio_k(img, s0: float, s1: float, x: float, p: float, q: float) -> float:
    """The true feature against the true image ``img = (p_min, p_max, q_min, q_max)``, as a funnel ratio around
    ``s*``: >= 1 outside (behind the camera: inf)."""
    if not (x > 0) or not (math.isfinite(p) and math.isfinite(q)):
        return math.inf
    e0, e1 = p - s0, q - s1
    return max(funnel.ratio_k(e0, img[0] - s0, img[1] - s0), funnel.ratio_k(e1, img[2] - s1, img[3] - s1))


@kernel
def _leader_velocity_k(lead, x: float, y: float, h: float, e, r, own, heading) -> tuple[float, float]:
    """The leader's world velocity over a substep: ``lead = (mode, angle, speed)``, ``speed`` in the direction its
    mode asks for.

    ``x, y`` the leader in the follower's frame, ``e`` the true image error, ``r`` its funnel ratio per coordinate,
    ``own`` the image velocity of the follower's own motion, ``heading`` the cosine and sine of the follower's heading
    (all pairs). A leader velocity ``(a, b)`` in the follower's frame moves the feature (``p = -y/x``, ``q = h/x``) at
    ``p' = (y a / x - b) / x``, ``q' = -h a / x^2``: an image direction ``w`` is pushed along fastest by the velocity
    along ``((w0 y - w1 h) / x^2, -w0 / x)``.
    """
    mode, ang, speed = lead
    e0, e1 = e
    r0, r1 = r
    own0, own1 = own
    c, s = heading
    if not speed > 0:
        return 0.0, 0.0
    if mode == HEADING or not x > 0:
        return speed * math.cos(ang), speed * math.sin(ang)
    if mode == PUSH:
        w0, w1 = math.cos(ang), math.sin(ang)
    else:
        w0, w1 = 0.0, 0.0
        if mode == COUNTER:
            n = math.sqrt(own0 * own0 + own1 * own1)
            if n > 0:
                w0, w1 = -own0 / n, -own1 / n
        if w0 == 0.0 and w1 == 0.0:  # GREEDY (and COUNTER with the follower at rest)
            if r0 >= r1:
                w0 = 1.0 if e0 >= 0 else -1.0
            else:
                w1 = 1.0 if e1 >= 0 else -1.0
    ga = (w0 * y - w1 * h) / (x * x)
    gb = -w0 / x
    n = math.sqrt(ga * ga + gb * gb)
    if not n > 0:
        return 0.0, 0.0
    a, b = speed * ga / n, speed * gb / n
    return c * a - s * b, s * a + c * b


class Setup(NamedTuple):
    """What every run of a batch shares (:class:`World` as numbers): the true image ``(p_min, p_max, q_min, q_max)``,
    the true start feature, the leader's speed bound, the detector's bound and the lag per coordinate or channel,
    the latency, the substeps per frame."""

    img: np.ndarray
    s0: tuple[float, float]
    speed: float
    motion: tuple[float, float]  # the leader's acceleration (m/s^2) and turn-rate (rad/s) bounds; inf: free
    noise: tuple[float, float]
    velocity_lag: tuple[float, float]
    latency: int
    n_sub: int


class Plan(NamedTuple):
    """The :class:`Choices` of a batch of runs as arrays (leading axis B)."""

    lam: np.ndarray  # (B,) the true |1/h|
    lead_mode: np.ndarray  # (B, n)
    lead_angle: np.ndarray
    lead_speed: np.ndarray
    noise_mode: np.ndarray
    noise: np.ndarray  # (B, n, 2)


class Kin(NamedTuple):
    """The pair's motion in a run, and what the camera would see."""

    fx: float  # the follower's pose
    fy: float
    fth: float
    lx: float  # the leader's position
    ly: float
    uav: float  # the follower's velocities (the lag's output)
    uaw: float
    c: float  # cos and sin of fth
    sn: float
    x: float  # the leader in the follower's frame
    y: float
    pp: float  # the true feature (NaN behind the camera)
    qq: float
    r0: float  # its funnel ratios
    r1: float
    lsp: float  # the leader's signed speed and heading (a unicycle, when its motion is bounded)
    lth: float
    lon: bool  # its velocity has been set (the first substep chooses it freely)


class Stats(NamedTuple):
    """A run's result as it goes (the ``R_*`` columns)."""

    worst: float
    worst_img: float
    cov: float
    cov_img: float
    pre: float
    t_cov: float
    t_worst: float
    left: bool
    left_cov: bool
    first_unc: int
    n_unc: int
    n_inc: int
    n_lost: int


@kernel
def _sight_k(p, img, h: float, lx: float, ly: float, fx: float, fy: float, c: float, sn: float, t: float):
    """The leader seen from the follower at time ``t``: ``(x, y, p, q, r0, r1, image ratio)`` (the funnel's)."""
    sp, sq = p["s_star"][0], p["s_star"][1]
    x, y = relative_k(lx, ly, fx, fy, c, sn)
    pp, qq, r0, r1 = math.nan, math.nan, math.inf, math.inf
    if x > 0:
        pp, qq = feature_k(x, y, h)
    lo0, lo1, hi0, hi1 = law_funnel_k(p, t)
    if x > 0:
        r0, r1 = funnel.ratio_k(pp - sp, lo0, hi0), funnel.ratio_k(qq - sq, lo1, hi1)
    return x, y, pp, qq, r0, r1, _image_ratio_k(img, sp, sq, x, pp, qq)


@kernel
def _camera_k(p, setup, ring, k: int, kin, mode: int, frac) -> tuple[float, float, bool]:
    """Frame ``k``'s camera: the true feature with the adversary's detector error (its ``mode``, ``frac`` of the bound
    for ``FIXED``) clipped to the true image, into the ring; the measurement of L frames ago ``(z0, z1, lost)``."""
    img, L = setup.img, setup.latency
    nb0, nb1 = setup.noise
    pp, qq = kin.pp, kin.qq
    e0, e1 = pp - p["s_star"][0], qq - p["s_star"][1]
    seen = kin.x > 0 and img[0] <= pp <= img[1] and img[2] <= qq <= img[3]
    if mode == HIDE:
        n0 = -nb0 if e0 >= 0 else nb0
        n1 = -nb1 if e1 >= 0 else nb1
    elif mode == EXAGGERATE:
        n0 = nb0 if e0 >= 0 else -nb0
        n1 = nb1 if e1 >= 0 else -nb1
    else:
        n0, n1 = frac[0] * nb0, frac[1] * nb1
    slot = k % (L + 1)
    if seen:
        ring[slot, 0] = min(max(pp + n0, img[0]), img[1])
        ring[slot, 1] = min(max(qq + n1, img[2]), img[3])
    else:
        ring[slot, 0], ring[slot, 1] = math.nan, math.nan
    if k < L:
        return math.nan, math.nan, False
    z0, z1 = ring[(k + 1) % (L + 1), 0], ring[(k + 1) % (L + 1), 1]
    return z0, z1, not (math.isfinite(z0) and math.isfinite(z1))


@kernel
def _bounded_leader_k(kin, vx: float, vy: float, motion, dt: float) -> tuple[float, float, float, float]:
    """The leader as a unicycle within its bounds ``motion = (accel, turn rate)``: the velocity ``(vx, vy)`` the
    adversary asks for, reached as far as a substep ``dt`` allows from the present speed and heading (forwards or
    backwards, whichever turns less): ``(vx, vy, speed, heading)``. Free (the first substep, or no bounds): the
    velocity asked for."""
    want = math.sqrt(vx * vx + vy * vy)
    th = math.atan2(vy, vx) if want > 0 else kin.lth
    if not kin.lon or not (math.isfinite(motion[0]) and math.isfinite(motion[1])):
        return vx, vy, want, th
    d = (th - kin.lth + math.pi) % (2 * math.pi) - math.pi
    sgn = 1.0
    if abs(d) > 0.5 * math.pi:  # backwards turns less
        d, sgn = d - math.copysign(math.pi, d), -1.0
    heading = kin.lth + min(max(d, -motion[1] * dt), motion[1] * dt)
    speed = min(max(sgn * want, kin.lsp - motion[0] * dt), kin.lsp + motion[0] * dt)
    return speed * math.cos(heading), speed * math.sin(heading), speed, heading


@kernel
def _substep_k(p, img, kin, lead, cmd, lam_abs: float, lagc, dt: float, ts: float, motion):
    """One substep to time ``ts``: the follower on the arc of its lagged velocity's exact mean over it
    (``lagc``: :func:`visform.control.certified.lag_mean_k` and the decay per channel), the leader at the velocity its
    ``lead`` asks for, within its ``motion`` bounds (:func:`_bounded_leader_k`); ``(Kin, image ratio)`` at its
    end."""
    sp, sq = p["s_star"][0], p["s_star"][1]
    h, lam = p["h_sign"] / lam_abs, p["h_sign"] * lam_abs
    av, bv, aw, bw, ev, ew = lagc
    v, w = cmd
    k = kin
    own = own_rate_k(k.pp, k.qq, lam * k.uav, k.uaw)
    vx, vy = _leader_velocity_k(lead, k.x, k.y, h, (k.pp - sp, k.qq - sq), (k.r0, k.r1), own, (k.c, k.sn))
    vx, vy, lsp, lth = _bounded_leader_k(k, vx, vy, motion, dt)
    mv = (av * v + bv * k.uav) / dt
    mw = (aw * w + bw * k.uaw) / dt
    uav = v + (k.uav - v) * ev
    uaw = w + (k.uaw - w) * ew
    fx, fy, fth = arc_k(k.fx, k.fy, k.fth, mv, mw, dt)
    lx = k.lx + vx * dt
    ly = k.ly + vy * dt
    c, sn = math.cos(fth), math.sin(fth)
    x, y, pp, qq, r0, r1, ri = _sight_k(p, img, h, lx, ly, fx, fy, c, sn, ts)
    return Kin(fx, fy, fth, lx, ly, uav, uaw, c, sn, x, y, pp, qq, r0, r1, lsp, lth, True), ri


@kernel
def _track_k(st, rr: float, ri: float, ts: float, covered: bool, before: bool):
    """The run's :class:`Stats` after a substep with funnel ratio ``rr`` and image ratio ``ri`` at ``ts``: covered
    (from L to the first uncertified frame) or ``before`` the first measurement."""
    worst, t_worst = (rr, ts) if rr > st.worst else (st.worst, st.t_worst)
    out_img = ri >= 1.0
    t_cov, cov, cov_img, left_cov, pre = st.t_cov, st.cov, st.cov_img, st.left_cov, st.pre
    if covered:
        if max(rr, ri) > max(cov, cov_img):
            t_cov = ts
        cov, cov_img = max(cov, rr), max(cov_img, ri)
        left_cov = left_cov or out_img
    elif before:
        pre = max(pre, rr)
    return Stats(worst, max(st.worst_img, ri), cov, cov_img, pre, t_cov, t_worst, st.left or out_img, left_cov,
                 st.first_unc, st.n_unc, st.n_inc, st.n_lost)


@kernel
def _count_k(st, k: int, L: int, flags: int, lost: bool):
    """The run's :class:`Stats` after frame ``k``'s step: its uncertified (from L on), inconsistent, lost frames."""
    first_unc, n_unc = st.first_unc, st.n_unc
    if k >= L and (flags & UNCERTIFIED) != 0:
        n_unc += 1
        if first_unc < 0:
            first_unc = k
    return Stats(st.worst, st.worst_img, st.cov, st.cov_img, st.pre, st.t_cov, st.t_worst, st.left, st.left_cov,
                 first_unc, n_unc, st.n_inc + (1 if (flags & INCONSISTENT) != 0 else 0), st.n_lost + (1 if lost else 0))


@kernel
def _start_k(p, setup, lam_abs: float):
    """A run at ``t = 0``: the follower at the origin, heading 0, at rest; the leader where the true start feature
    and the true h put it. ``(Kin, Stats)``."""
    h = p["h_sign"] / lam_abs
    sp, sq = p["s_star"][0], p["s_star"][1]
    lx = h / setup.s0[1]
    ly = -setup.s0[0] * lx
    x, y = relative_k(lx, ly, 0.0, 0.0, 1.0, 0.0)
    pp, qq = feature_k(x, y, h)  # in front of the camera (sgn(h) q0 > 0)
    lo0, lo1, hi0, hi1 = law_funnel_k(p, 0.0)
    r0, r1 = funnel.ratio_k(pp - sp, lo0, hi0), funnel.ratio_k(qq - sq, lo1, hi1)
    ri = _image_ratio_k(setup.img, sp, sq, x, pp, qq)
    kin = Kin(0.0, 0.0, 0.0, lx, ly, 0.0, 0.0, 1.0, 0.0, x, y, pp, qq, r0, r1, 0.0, 0.0, False)
    return kin, Stats(max(r0, r1), ri, -math.inf, -math.inf, max(r0, r1), math.nan, 0.0, ri >= 1.0, False, -1, 0, 0, 0)


@kernel
def _store_result_k(res, st) -> None:
    res[R_WORST], res[R_WORST_IMG], res[R_COV], res[R_COV_IMG], res[R_T_COV] = (st.worst, st.worst_img, st.cov,
                                                                                 st.cov_img, st.t_cov)
    res[R_LEFT], res[R_LEFT_COV] = 1.0 if st.left else 0.0, 1.0 if st.left_cov else 0.0
    res[R_FIRST_UNC], res[R_N_UNC], res[R_N_INC], res[R_N_LOST] = st.first_unc, st.n_unc, st.n_inc, st.n_lost
    res[R_T_WORST], res[R_PRE] = st.t_worst, st.pre


@kernel
def _run_k(p, s, setup, plan, b: int, ring, frames, res) -> None:
    """Run ``b`` of the ``plan`` (module docstring): the law's record ``p`` and state ``s`` (re-initialized)."""
    lam_abs = plan.lam[b]
    init_state_k(p, s)
    T = p["frame_period"]
    L = setup.latency
    dt = T / setup.n_sub
    av, bv = lag_mean_k(dt, setup.velocity_lag[0])
    aw, bw = lag_mean_k(dt, setup.velocity_lag[1])
    ev = math.exp(-dt / setup.velocity_lag[0]) if setup.velocity_lag[0] > 0 else 0.0
    ew = math.exp(-dt / setup.velocity_lag[1]) if setup.velocity_lag[1] > 0 else 0.0
    lagc = (av, bv, aw, bw, ev, ew)
    for r in range(L + 1):
        ring[r, 0], ring[r, 1] = math.nan, math.nan
    kin, stats = _start_k(p, setup, lam_abs)
    for k in range(plan.lead_mode.shape[1]):
        t = k * T
        z0, z1, lost = _camera_k(p, setup, ring, k, kin, plan.noise_mode[b, k], plan.noise[b, k])  # 1. the camera
        step = step_k(p, s, z0, z1, t)  # 2. the law
        flags = s["flags"]
        stats = _count_k(stats, k, L, flags, lost)
        covered = k >= L and stats.first_unc < 0
        frames[k, F_T], frames[k, F_P], frames[k, F_Q] = t, kin.pp, kin.qq
        frames[k, F_ZP], frames[k, F_ZQ], frames[k, F_V], frames[k, F_W] = z0, z1, step.v, step.omega
        frames[k, F_FLAGS] = flags
        lead = (plan.lead_mode[b, k], plan.lead_angle[b, k], setup.speed * plan.lead_speed[b, k])
        fr, fi = -math.inf, -math.inf
        for i in range(setup.n_sub):  # 3. the frame, in substeps
            ts = t + (i + 1) * dt
            kin, ri = _substep_k(p, setup.img, kin, lead, (step.v, step.omega), lam_abs, lagc, dt, ts, setup.motion)
            rr = max(kin.r0, kin.r1)
            fr, fi = max(fr, rr), max(fi, ri)
            stats = _track_k(stats, rr, ri, ts, covered, k < L)
        frames[k, F_RATIO], frames[k, F_IMAGE] = fr, fi
    _store_result_k(res, stats)


@kernel
def _runs_k(prm, st, setup, plan, ring, frames, results) -> None:
    """Runs (module docstring), one per candidate of the :class:`Plan` (leading axis B): the law's record ``prm[0]``
    and state ``st[0]`` (re-initialized for each), the :class:`Setup`, ``ring`` (L + 1, 2) scratch; ``results``
    (B, N_RES) is written, ``frames`` (n, N_FRAME_COLS) with the last run's frames. One kernel, not a loop over a
    kernel of one run: each compiled kernel that calls the law links and optimizes its code again (seconds per
    latency)."""
    for b in range(plan.lam.shape[0]):
        _run_k(prm[0], st[0], setup, plan, b, ring, frames, results[b])


# ---------------------------------------------------------------- what the world is, what the adversary chooses
@dataclass(frozen=True)
class World:
    """What is true (the declared bounds by default; a mutant's world breaks one of them).

    ``image``: the true image ``(p_min, p_max, q_min, q_max)`` in normalized coordinates; ``noise_bound``: the
    detector's error bound per coordinate (normalized); ``leader_speed`` (m/s); ``leader_motion``: the leader's
    acceleration (m/s^2) and turn-rate (rad/s) bounds (inf: it turns and changes speed at will; docs/certified.md,
    section 2a); ``lam_range``: the interval of ``|1/h|``; ``velocity_lag``: the plant's velocity lag (s, per
    channel); ``latency`` (frames)."""

    image: tuple[float, float, float, float]
    noise_bound: tuple[float, float]
    leader_speed: float
    leader_motion: tuple[float, float]
    lam_range: tuple[float, float]
    velocity_lag: tuple[float, float]
    latency: int

    @classmethod
    def declared(cls, params: np.ndarray, **changes) -> World:
        """The world the law's record declares (its image from ``s* -+ C``), with ``changes`` (fields of World)."""
        p = np.asarray(params).reshape(-1)[0]
        if not ((p["loop_gain"] == 1.0).all() and (p["loop_dead_time"] == 0.0).all()
                and (p["loop_tau"][:, 0] == p["loop_tau"][:, 1]).all()):
            raise ValueError("the adversary's plant is an exact first-order lag (limits.velocity_lag_s): it does "
                             "not search a velocity loop's interval of gains, dead times or time constants")
        s, lo, hi = p["s_star"], p["C_lo"], p["C_hi"]
        w: dict[str, Any] = dict(
            image=(float(s[0] - lo[0]), float(s[0] + hi[0]), float(s[1] - lo[1]), float(s[1] + hi[1])),
            noise_bound=(float(p["noise_bound"][0]), float(p["noise_bound"][1])),
            leader_speed=float(p["leader_speed"]),
            leader_motion=(float(p["leader_accel"]), float(p["leader_turn_rate"])),
            lam_range=(float(p["lam_lo"]), float(p["lam_hi"])),
            velocity_lag=(float(p["loop_tau"][0, 0]), float(p["loop_tau"][1, 0])), latency=int(p["latency"]))
        w.update(changes)
        return cls(**w)


@dataclass
class Choices:
    """One run's adversarial choices: the true ``|1/h|`` and, per frame, the leader's mode (:data:`LEAD_MODES`),
    angle (rad: an image direction for ``push``, a world heading for ``heading``) and speed (a fraction of the
    world's bound), and the detector's mode (:data:`NOISE_MODES`) and, for ``fixed``, its error as a fraction of the
    bound per coordinate (in [-1, 1])."""

    lam: float
    lead_mode: np.ndarray
    lead_angle: np.ndarray
    lead_speed: np.ndarray
    noise_mode: np.ndarray
    noise: np.ndarray

    @property
    def n_frames(self) -> int:
        return int(self.lead_mode.shape[0])

    def copy(self) -> Choices:
        return Choices(self.lam, self.lead_mode.copy(), self.lead_angle.copy(), self.lead_speed.copy(),
                       self.noise_mode.copy(), self.noise.copy())

    @classmethod
    def constant(cls, n: int, lam: float, lead_mode: int = GREEDY, lead_angle: float = 0.0, lead_speed: float = 1.0,
                 noise_mode: int = FIXED, noise=(0.0, 0.0)) -> Choices:
        """The same choices in every one of ``n`` frames."""
        return cls(float(lam), np.full(n, lead_mode, np.int64), np.full(n, float(lead_angle)),
                   np.full(n, float(lead_speed)), np.full(n, noise_mode, np.int64),
                   np.tile(np.asarray(noise, float), (n, 1)))

    @classmethod
    def from_segments(cls, lam: float, segments: list[dict]) -> Choices:
        """The choices :meth:`segments` printed (a reproducer from an assertion message)."""
        n = max(int(g["frames"][1]) for g in segments)
        ch = cls.constant(n, lam)
        for g in segments:
            a, e = int(g["frames"][0]), int(g["frames"][1])
            ch.lead_mode[a:e] = LEAD_MODES.index(g["lead"])
            ch.lead_angle[a:e], ch.lead_speed[a:e] = g["angle"], g["speed"]
            ch.noise_mode[a:e] = NOISE_MODES.index(g["noise"])
            ch.noise[a:e] = g["noise_fraction"]
        return ch

    def segments(self) -> list[dict]:
        """The choices as runs of equal frames (a readable reproducer): ``[{"frames": [a, b), ...}, ...]``."""
        keys = np.column_stack([self.lead_mode, self.lead_angle, self.lead_speed, self.noise_mode, self.noise])
        out, a = [], 0
        for k in range(1, self.n_frames + 1):
            if k == self.n_frames or not np.array_equal(keys[k], keys[a]):
                out.append({"frames": [a, k], "lead": LEAD_MODES[int(self.lead_mode[a])],
                            "angle": float(self.lead_angle[a]), "speed": float(self.lead_speed[a]),
                            "noise": NOISE_MODES[int(self.noise_mode[a])],
                            "noise_fraction": [float(self.noise[a, 0]), float(self.noise[a, 1])]})
                a = k
        return out


class RunResult(NamedTuple):
    """One run (module docstring). Ratios are the true feature's on the law's funnel (>= 1: outside) and on the
    true image (>= 1: out of the image), over every substep."""

    score: float  # what the search maximizes (:func:`default_objective`)
    worst_ratio: float  # over the whole run
    worst_image_ratio: float
    covered_ratio: float  # from t_L to the first uncertified frame at or after L (the whole run if none)
    covered_image_ratio: float
    covered_worst_time: float  # s, where the covered maximum is
    worst_time: float  # s, where the whole run's funnel maximum is
    before_first_ratio: float  # during the frames before the first measurement (not the online claim's)
    left_image: bool  # anywhere in the run
    left_image_covered: bool
    all_certified: bool  # every frame from L on (flags & UNCERTIFIED == 0)
    first_uncertified: int  # frame, -1: none
    uncertified_frames: int  # from L on
    inconsistent_frames: int
    lost_frames: int  # from L on, no measurement
    violation: bool  # all certified, and the covered ratio >= 1 or the ball out of the true image
    prefix_violation: bool  # the same before the first uncertified frame of a run that has one
    choices: Choices
    frames: np.ndarray | None = None  # (n, N_FRAME_COLS), with record=True


def default_objective(r: RunResult) -> float:
    """The covered worst case (funnel or true image, the larger) while it is below 1; once a run reaches 1 there,
    ``2 + the fraction of frames from L on that are certified`` (3 and above: a violation with every frame
    certified), so that a climb that has found a prefix violation goes on towards one that is certified throughout."""
    c = max(r.covered_ratio, r.covered_image_ratio)
    if not math.isfinite(c) and c < 0:
        return -1.0
    if c < 1.0:
        return c
    cert = 1.0 - r.uncertified_frames / max(r.choices.n_frames, 1)
    return 2.0 + cert + 0.01 * min(c - 1.0, 1.0)


# ---------------------------------------------------------------- running
_COMPILED: set = set()  # the state layouts (latencies) whose kernel this process has compiled or loaded


def _compile_lock():
    """:func:`visform.jit.cache_lock` (numba's cache is not safe for concurrent writes of different specializations,
    :func:`visform.sweep.backends.warm_up`: two test workers may compile two latencies at once); a no-op without
    ``filelock`` (the ray extra)."""
    import contextlib

    try:
        from visform.jit import cache_lock

        return cache_lock()
    except ImportError:
        return contextlib.nullcontext()


class _Runner:
    """The arrays of one (params, s0, world) and the batch call of the kernel."""

    def __init__(self, params: np.ndarray, s0, world: World | None, n_sub: int):
        prm = np.ascontiguousarray(np.asarray(params).reshape(-1)[:1])
        if int(prm["law"][0]) != Law.CERTIFIED:
            raise ValueError("the adversary drives the certified law: give a record with law = 'certified'")
        if not np.isfinite(prm["frame_period"][0]) or prm["frame_period"][0] <= 0:
            raise ValueError("frame_period must be > 0")
        self.prm = np.array(prm, copy=True)
        self.world = World.declared(self.prm) if world is None else world
        w = self.world
        self.s0 = np.asarray(s0, float).reshape(2)
        if not (self.prm["h_sign"][0] * self.s0[1] > 0):
            raise ValueError("s0 must be on the camera's side of the horizon (sgn(h) q0 > 0)")
        self.st = initial_state(self.prm)
        self.L = int(w.latency)
        self.n_sub = int(n_sub)
        self.img = np.asarray(w.image, float)
        self.ring = np.empty((self.L + 1, 2))

    def run(self, cands: list[Choices], record: bool = False) -> tuple[np.ndarray, np.ndarray | None]:
        n = cands[0].n_frames
        w = self.world
        plan = Plan(np.array([c.lam for c in cands], float),
                    np.ascontiguousarray(np.stack([c.lead_mode for c in cands]).astype(np.int64)),
                    np.ascontiguousarray(np.stack([c.lead_angle for c in cands]).astype(float)),
                    np.ascontiguousarray(np.stack([c.lead_speed for c in cands]).astype(float)),
                    np.ascontiguousarray(np.stack([c.noise_mode for c in cands]).astype(np.int64)),
                    np.ascontiguousarray(np.stack([c.noise for c in cands]).astype(float)))
        frames = np.empty((n, N_FRAME_COLS))
        res = np.empty((len(cands), N_RES))
        setup = Setup(self.img, (float(self.s0[0]), float(self.s0[1])), float(w.leader_speed),
                      (float(w.leader_motion[0]), float(w.leader_motion[1])),
                      (float(w.noise_bound[0]), float(w.noise_bound[1])),
                      (float(w.velocity_lag[0]), float(w.velocity_lag[1])), self.L, self.n_sub)
        args = (self.prm, self.st, setup, plan, self.ring, frames, res)
        key = self.st.dtype
        with np.errstate(all="ignore"):
            if key in _COMPILED:
                _runs_k(*args)
            else:  # the first call of a specialization (a latency) in this process: compiled or loaded under the lock
                with _compile_lock():
                    _runs_k(*args)
                _COMPILED.add(key)
        return res, (frames if record else None)

    def result(self, row: np.ndarray, ch: Choices, objective: Callable, frames=None) -> RunResult:
        n = ch.n_frames
        first = int(row[R_FIRST_UNC])
        all_cert = first < 0
        cov_bad = row[R_COV] >= 1.0 or row[R_LEFT_COV] > 0
        r = RunResult(0.0, float(row[R_WORST]), float(row[R_WORST_IMG]), float(row[R_COV]), float(row[R_COV_IMG]),
                      float(row[R_T_COV]), float(row[R_T_WORST]), float(row[R_PRE]), bool(row[R_LEFT] > 0),
                      bool(row[R_LEFT_COV] > 0), all_cert, first, int(row[R_N_UNC]), int(row[R_N_INC]),
                      int(row[R_N_LOST]), bool(all_cert and cov_bad and n > self.L),
                      bool((not all_cert) and cov_bad), ch, frames)
        return r._replace(score=float(objective(r)))


def simulate(params: np.ndarray, s0, choices: Choices, world: World | None = None, n_sub: int = 24,
             record: bool = True, objective: Callable | None = None) -> RunResult:
    """One run of the certified law (``params``: its PARAMS record, law ``certified``) from the true start feature
    ``s0`` under ``choices`` in ``world`` (default: the declared one); ``record``: the per-frame table too
    (columns ``F_*``: time, true feature at capture, measurement given, command, flags, the frame's worst funnel
    and image ratios)."""
    run = _Runner(params, s0, world, n_sub)
    res, frames = run.run([choices], record)
    return run.result(res[0], choices, objective or default_objective, frames)


# ---------------------------------------------------------------- the search
def _segments(n: int, rng: np.random.Generator) -> np.ndarray:
    """Random boundaries ``0 = b0 < b1 < ... = n`` of piecewise-constant choices."""
    k = int(rng.choice([1, 1, 2, 3, 4, 6, 8, 12, 16, 24, 48]))
    k = max(1, min(k, n))
    inner = np.sort(rng.choice(np.arange(1, n), size=k - 1, replace=False)) if k > 1 and n > 1 else np.array([], int)
    return np.concatenate([[0], inner, [n]]).astype(int)


def _draw_lam(world: World, rng: np.random.Generator) -> float:
    lo, hi = world.lam_range
    u = rng.random()
    return float(lo if u < 0.4 else hi if u < 0.8 else rng.uniform(lo, hi))


def _draw_lead(rng: np.random.Generator) -> tuple[int, float, float]:
    mode = int(rng.choice(4, p=[0.35, 0.3, 0.1, 0.25]))
    speed = 1.0 if rng.random() < 0.85 else float(rng.random())
    return mode, float(rng.uniform(-math.pi, math.pi)), speed


def _draw_noise(rng: np.random.Generator) -> tuple[int, np.ndarray]:
    mode = int(rng.choice(3, p=[0.5, 0.25, 0.25]))
    nz = rng.choice([-1.0, 1.0], 2) if rng.random() < 0.8 else rng.uniform(-1, 1, 2)
    return mode, nz


def random_choices(n: int, world: World, rng: np.random.Generator) -> Choices:
    """A random structured candidate: the leader's and the detector's choices piecewise constant on their own random
    segments (from one segment to one every few frames), ``|1/h|`` at an end of its interval (80 %) or inside it."""
    ch = Choices.constant(n, _draw_lam(world, rng))
    b = _segments(n, rng)
    for a, e in zip(b[:-1], b[1:]):
        ch.lead_mode[a:e], ch.lead_angle[a:e], ch.lead_speed[a:e] = _draw_lead(rng)
    b = _segments(n, rng)
    for a, e in zip(b[:-1], b[1:]):
        ch.noise_mode[a:e], ch.noise[a:e] = _draw_noise(rng)
    return ch


def structured_choices(n: int, world: World) -> list[Choices]:
    """The constant strategies, both ends of the h interval first: every leader mode but ``heading`` at full speed
    (``push`` along the four image axes) with each detector mode (``fixed`` at the four sign patterns)."""
    out = []
    lo, hi = world.lam_range
    leads = [(GREEDY, 0.0), (COUNTER, 0.0)] + [(PUSH, a * math.pi / 2) for a in range(4)]
    noises = [(HIDE, (0.0, 0.0)), (EXAGGERATE, (0.0, 0.0))]
    noises += [(FIXED, (a, b)) for a in (-1.0, 1.0) for b in (-1.0, 1.0)]
    for lead, ang in leads:
        for mode, nz in noises:
            for lam in (lo, hi):
                out.append(Choices.constant(n, lam, lead, ang, 1.0, mode, nz))
    return out


def mutate(ch: Choices, world: World, rng: np.random.Generator) -> Choices:
    """A neighbour of ``ch``: one frame range's leader or detector choices redrawn (constant over it), their signs
    flipped or angles nudged, all choices shifted in time, or the true h moved (the other end, or anywhere)."""
    out = ch.copy()
    n = ch.n_frames
    op = rng.random()
    length = int(min(n, max(1, rng.geometric(1.0 / max(2.0, n / 8)))))
    a = int(rng.integers(0, n - length + 1))
    e = a + length
    if op < 0.08:
        lo, hi = world.lam_range
        out.lam = float(hi if out.lam == lo else lo) if rng.random() < 0.7 else float(rng.uniform(lo, hi))
    elif op < 0.4:
        out.lead_mode[a:e], out.lead_angle[a:e], out.lead_speed[a:e] = _draw_lead(rng)
    elif op < 0.55:
        out.lead_angle[a:e] += rng.normal(0.0, 0.4)
    elif op < 0.78:
        out.noise_mode[a:e], out.noise[a:e] = _draw_noise(rng)
    elif op < 0.88:  # everything shifted in time by up to `length` frames (the first or last frame's choices repeated)
        d = int(rng.integers(1, length + 1)) * (1 if rng.random() < 0.5 else -1)
        idx = np.clip(np.arange(n) - d, 0, n - 1)
        out = Choices(out.lam, out.lead_mode[idx], out.lead_angle[idx], out.lead_speed[idx], out.noise_mode[idx],
                      out.noise[idx])
    else:
        out.noise_mode[a:e] = FIXED
        out.noise[a:e] = np.where(rng.random(2) < 0.5, -1.0, 1.0) * np.sign(out.noise[a:e] + 1e-300)
    return out


@dataclass
class Result:
    """What :func:`worst_case` found. ``best``: the run of the highest score; ``worst_certified``: of the runs whose
    frames from L on were all certified, the one of the largest covered ratio (None: no such run);
    ``violation``: the worst violation (every frame certified, funnel ratio >= 1 or the ball out of the true image;
    None: none found); ``prefix_violation``: the same before a first uncertified frame. Counts over every run."""

    best: RunResult
    worst_certified: RunResult | None
    violation: RunResult | None
    prefix_violation: RunResult | None
    runs: int
    certified_runs: int
    violations: int
    prefix_violations: int
    inconsistent_runs: int
    elapsed_s: float
    world: World
    n_frames: int
    n_sub: int
    history: list[float] = field(default_factory=list)  # the best score after each batch

    @property
    def runs_per_s(self) -> float:
        return self.runs / self.elapsed_s if self.elapsed_s > 0 else math.inf

    @property
    def worst_certified_ratio(self) -> float:
        """The largest covered ratio (funnel or true image) of any run with every frame certified (-inf: none)."""
        r = self.worst_certified
        return -math.inf if r is None else max(r.covered_ratio, r.covered_image_ratio)

    def summary(self) -> str:
        b = self.best
        return (f"{self.runs} runs ({self.runs_per_s:.0f}/s), {self.certified_runs} all certified, "
                f"{self.violations} violations, {self.prefix_violations} prefix violations, "
                f"{self.inconsistent_runs} with inconsistent frames; worst certified covered ratio "
                f"{self.worst_certified_ratio:.3f}; best score {b.score:.3f} (covered {b.covered_ratio:.3f}, "
                f"image {b.covered_image_ratio:.3f}, uncertified {b.uncertified_frames})")


def default_duration(params: np.ndarray, cap_s: float = 10.0) -> float:
    """Until every side of the law's funnel is within 5 % of its floor, and half a second on it (at most ``cap_s``)."""
    p = np.asarray(params).reshape(-1)[0]
    C = np.concatenate([p["C_lo"], p["C_hi"]])
    rho = np.concatenate([p["rho_inf"]] * 2)
    lam = np.concatenate([p["decay"]] * 2)
    t = np.log(np.maximum(C - rho, 1e-300) / (0.05 * rho)) / lam
    return float(min(max(float(np.max(np.where(C > rho, t, 0.0))), 0.0) + 0.5, cap_s))


def worst_case(params: np.ndarray, s0, budget: int, rng: np.random.Generator, *, duration: float | None = None,
               n_frames: int | None = None, world: World | None = None, n_sub: int = 24, batch: int = 8,
               random_fraction: float = 0.4, climbers: int = 4, objective: Callable | None = None,
               seeds: list[Choices] | None = None, structured: bool = True) -> Result:
    """Search for the worst run of the certified law (``params``, law ``certified``) from the true start feature
    ``s0`` within ``world`` (default: the bounds the record declares): ``budget`` runs, all randomness from ``rng``.

    ``random_fraction`` of the budget goes to random restarts (:func:`random_choices`; ``seeds``, candidates of the
    caller's, first), the rest to hill climbing from the best ``climbers`` of them (``batch`` neighbours of a climber
    per step, :func:`mutate`; the best replaces it when not worse). ``objective`` (default :func:`default_objective`)
    maps a :class:`RunResult` to what is maximized. The run lasts ``n_frames`` frames, or ``duration`` s
    (default :func:`default_duration`).
    """
    objective = objective or default_objective
    run = _Runner(params, s0, world, n_sub)
    w = run.world
    T = float(run.prm["frame_period"][0])
    if n_frames is None:
        n_frames = int(math.ceil((default_duration(run.prm) if duration is None else duration) / T))
    n = max(int(n_frames), 1)
    budget = max(int(budget), 1)
    t0 = time.perf_counter()
    search = _Search(run, objective)
    n_random = max(1, min(budget, int(round(random_fraction * budget))))
    pool = _restarts(search, n, w, rng, n_random, batch, seeds, structured)
    _climb(search, pool, w, rng, budget, batch, climbers)
    st, keep = search.stats, search.keep
    return Result(search.best, keep["wc"], keep["viol"], keep["pviol"], st["runs"], st["cert"], st["viol"],
                  st["pviol"], st["inc"], time.perf_counter() - t0, w, n, run.n_sub, search.history)


class _Search:
    """A search's counts and best runs (the best score, the worst all-certified run, the worst violation and prefix
    violation), kept as the runs are evaluated."""

    def __init__(self, run: _Runner, objective: Callable):
        self.run, self.objective = run, objective
        self.stats = dict(runs=0, cert=0, viol=0, pviol=0, inc=0)
        self.keep: dict[str, RunResult | None] = dict(best=None, wc=None, viol=None, pviol=None)
        self.history: list[float] = []  # the best score after each batch

    def evaluate(self, cands: list[Choices]) -> list[RunResult]:
        res, _ = self.run.run(cands)
        out = [self._tally(self.run.result(row, ch, self.objective)) for row, ch in zip(res, cands)]
        self.history.append(self.best.score)
        return out

    @property
    def best(self) -> RunResult:
        """The run of the highest score so far (once a run was evaluated)."""
        best = self.keep["best"]
        if best is None:
            raise RuntimeError("the search has evaluated no run yet")
        return best

    def _tally(self, r: RunResult) -> RunResult:
        st, keep = self.stats, self.keep
        st["runs"] += 1
        st["cert"] += r.all_certified
        st["viol"] += r.violation
        st["pviol"] += r.prefix_violation
        st["inc"] += r.inconsistent_frames > 0
        if keep["best"] is None or r.score > keep["best"].score:
            keep["best"] = r
        c = max(r.covered_ratio, r.covered_image_ratio)
        for key, counts in (("wc", r.all_certified), ("viol", r.violation), ("pviol", r.prefix_violation)):
            kept = keep[key]
            if counts and (kept is None or c > max(kept.covered_ratio, kept.covered_image_ratio)):
                keep[key] = r
        return r


def _restarts(search: _Search, n: int, w: World, rng: np.random.Generator, n_random: int, batch: int,
              seeds: list[Choices] | None, structured: bool) -> list[RunResult]:
    """Step 1 of :func:`worst_case`: ``n_random`` restarts, the caller's ``seeds`` first, then (``structured``) at
    most half of them :func:`structured_choices` in a random order, then :func:`random_choices`."""
    pool: list[RunResult] = []
    pending = [c for c in (seeds or []) if c.n_frames == n]
    if structured:
        extra = structured_choices(n, w)
        pending += [extra[i] for i in rng.permutation(len(extra))[:max(1, n_random // 2)]]
    pending = pending[:n_random]
    while len(pool) < n_random:
        m = min(batch, n_random - len(pool))
        cands = pending[:m]
        pending = pending[m:]
        cands += [random_choices(n, w, rng) for _ in range(m - len(cands))]
        pool += search.evaluate(cands)
    return pool


def _climb(search: _Search, pool: list[RunResult], w: World, rng: np.random.Generator, budget: int, batch: int,
           climbers: int) -> None:
    """Step 2 of :func:`worst_case`: hill climbing from the best ``climbers`` of the ``pool`` until the ``budget``
    is spent, ``batch`` neighbours (:func:`mutate`) of a climber per step, the best replacing it when not worse."""
    pool.sort(key=lambda r: r.score, reverse=True)
    inc = pool[:max(1, climbers)]
    i = 0
    while search.stats["runs"] < budget:
        j = i % len(inc)
        m = min(batch, budget - search.stats["runs"])
        got = search.evaluate([mutate(inc[j].choices, w, rng) for _ in range(m)])
        top = max(got, key=lambda r: r.score)
        if top.score >= inc[j].score:
            inc[j] = top
        i += 1


def from_scenario(scenario, follower: int = 0) -> tuple[np.ndarray, np.ndarray, float]:
    """A follower of a sampled-mode :class:`visform.scenario.Scenario`, as the adversary takes it: its loop record
    (law ``certified`` whatever the scenario's), its true start feature and the scenario's duration."""
    prm = np.array(np.asarray(scenario.loop_params())[follower:follower + 1], copy=True)
    prm["law"] = Law.CERTIFIED
    set_cert_margins_k(prm)  # the certified law's own margin (0 in another law's record)
    _, s0 = scenario.formation.observe(scenario.poses0)
    return prm, np.asarray(s0[follower], float), float(scenario.spec.duration)


__all__ = ["COUNTER", "EXAGGERATE", "FIXED", "GREEDY", "HEADING", "HIDE", "LEAD_MODES", "NOISE_MODES", "PUSH",
           "Choices", "Result", "RunResult", "World", "default_duration", "default_objective", "from_scenario",
           "mutate", "random_choices", "simulate", "structured_choices", "worst_case"]
