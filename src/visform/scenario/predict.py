"""``visform check``'s warnings that predict a failure before the run, each with the number to change
(docs/report.md, "What check predicts"): the formation's steady state along the leader's path against the followers'
limits, every driven leader's speed headroom, the funnel's floor against the measurement's noise, the frame rate
against the leader's unpredicted image motion, and balls of the leader's colour in a follower's view at t = 0.

Each is a pure function of the validated :class:`visform.scenario.model.Scenario`; :func:`problems` gathers them as
``(field, reason)`` pairs for :func:`visform.scenario.checks.warnings`.
"""

from __future__ import annotations

from typing import NamedTuple

import numpy as np

from visform.camera import desired_position
from visform.control.records import law_info
from visform.geometry import Array, relative_pose
from visform.scenario.model import Scenario

Problems = list[tuple[str, str]]

#: a follower needing more than this fraction of v_max or omega_max in the steady state (or a leader driving faster)
#: is warned about: the rest is what it has to correct its transients and the noise with
HEADROOM = 0.9
#: the funnel's floor must hold the measurement's noise this many standard deviations wide (k of rho_inf >= k sigma):
#: a Gaussian frame outside +-4 sigma on a coordinate has probability 6.3e-5 (ndtri)
NOISE_SIGMAS = 4.0
#: the leader's unpredicted image motion over the latency may take this fraction of the funnel's floor (the rest is
#: the noise's)
MOTION_SHARE = 0.5
MAX_STEPS = 5_000  # the steady state's integration steps (the step grows on long runs: zero dynamics' x* / v ~ 1 s)


class SteadyState(NamedTuple):
    """The ideal formation along the leader's path: every follower's feature held at s* exactly (zero dynamics)."""

    t: Array  # (K,)
    v: Array  # (K, F) the speed each follower needs
    omega: Array  # (K, F) its turn rate
    bearing: Array  # (K, F) theta = theta_leader - theta_follower
    spins: Array  # (F,) bool: no equilibrium of theta somewhere (the leader turns tighter than x*)


class _Need(NamedTuple):
    """A follower's steady state near or above one limit."""

    need: float  # the largest |v| or |omega| it needs
    name: str
    k: int  # the first sample above the headroom
    limit: float
    unit: str


def _order(s: Scenario) -> list[int]:
    """The followers (indices j) leaders first."""
    fm = s.formation
    pos = {int(i): j for j, i in enumerate(fm.followers)}
    depth = []
    for i in fm.followers:
        d, k = 0, int(fm.leader[int(i)])
        while k in pos:
            d, k = d + 1, int(fm.leader[k])
        depth.append(d)
    return sorted(range(len(depth)), key=lambda j: depth[j])


def zero_dynamics(v_l, w_l, theta, x_star, y_star):
    """A follower whose leader stays at ``(x*, y*)`` in its frame, from the relative kinematics of (2)-(5)
    (``x' = v_l cos theta - v + omega y``, ``y' = v_l sin theta - omega x``, ``theta' = omega_l - omega``) with
    ``x' = y' = 0``: ``omega = v_l sin(theta) / x*``, ``v = v_l cos(theta) + omega y*``; returns ``(v, omega,
    theta')``. Its equilibrium ``sin theta = omega_l x* / v_l`` exists only while ``|omega_l x*| <= v_l``: a leader
    turning on a radius ``v_l / omega_l`` shorter than ``x*`` makes theta spin and ``v`` change sign."""
    w = v_l * np.sin(theta) / x_star
    return v_l * np.cos(theta) + w * y_star, w, w_l - w


def steady_state(s: Scenario) -> SteadyState:
    """:func:`zero_dynamics` of every follower along the driven robots' profiles over the run (RK4, step
    ``min(20 ms, frame period)``), theta from the start poses; a following leader's need is its followers' path."""
    fm, spec = s.formation, s.spec
    dt = min(0.02, 1.0 / spec.sim.frame_rate_hz) if spec.sim.mode == "sampled" else 0.02
    dt = max(dt, spec.duration / MAX_STEPS)
    t = np.arange(0.0, spec.duration + 0.5 * dt, dt)
    xs, ys = desired_position(fm.params.s_star, fm.height).T  # (10): x* = h / q*, y* = -p* x*
    F = len(fm.followers)
    pos = {int(i): j for j, i in enumerate(fm.followers)}
    driven = {int(i): k for k, i in enumerate(fm.driven)}
    order = _order(s)
    lead = [int(x) for x in fm.leaders_of_followers]
    rel = relative_pose(s.poses0[fm.leader[fm.followers]], s.poses0[fm.followers])
    theta = np.arctan2(np.sin(rel[:, 2]), np.cos(rel[:, 2]))

    def rhs(tk: float, th: Array) -> tuple[Array, Array, Array]:
        v, w, dth = np.zeros(F), np.zeros(F), np.zeros(F)
        for j in order:
            a = lead[j]
            vl, wl = fm.profiles[driven[a]].at(tk) if a in driven else (v[pos[a]], w[pos[a]])
            v[j], w[j], dth[j] = zero_dynamics(vl, wl, th[j], xs[j], ys[j])
        return v, w, dth

    V, W, TH = np.zeros((len(t), F)), np.zeros((len(t), F)), np.zeros((len(t), F))
    for k, tk in enumerate(t):
        V[k], W[k], d1 = rhs(tk, theta)
        TH[k] = theta
        d2 = rhs(tk + dt / 2, theta + dt / 2 * d1)[2]
        d3 = rhs(tk + dt / 2, theta + dt / 2 * d2)[2]
        d4 = rhs(tk + dt, theta + dt * d3)[2]
        theta = theta + dt / 6 * (d1 + 2 * d2 + 2 * d3 + d4)
    spins = np.ptp(TH, axis=0) > np.pi  # a half turn against the leader's heading: no equilibrium held
    return SteadyState(t, V, W, TH, spins)


def _leader_vw(s: Scenario, ss: SteadyState, j: int) -> tuple[Array, Array]:
    """(K,), (K,): follower j's leader's speed and turn rate along :func:`steady_state`'s path (a following
    leader's: its steady state's)."""
    fm = s.formation
    a = int(fm.leaders_of_followers[j])
    pos = {int(i): jj for jj, i in enumerate(fm.followers)}
    if a in pos:
        return ss.v[:, pos[a]], ss.omega[:, pos[a]]
    vw = fm.profiles[[int(i) for i in fm.driven].index(a)].at(ss.t)
    return vw[:, 0], vw[:, 1]


def _spin_words(s: Scenario, j: int, ss: SteadyState) -> str:
    """Why follower j has no steady state: its leader's turn radius against x*, where it is first shorter."""
    fm = s.formation
    xs = float(desired_position(fm.params.s_star[j], fm.height[j])[0])  # (10): x* = h / q*
    vl, wl = _leader_vw(s, ss, j)
    tight = np.abs(wl) * xs > np.abs(vl)
    k = int(np.argmax(tight)) if tight.any() else int(np.argmax(np.abs(ss.bearing[:, j] - ss.bearing[0, j])))
    moving = np.abs(vl[k:]) >= 0.5 * np.median(np.abs(vl[k:]))  # a near-stop's radius is no path to set
    with np.errstate(divide="ignore"):
        radius = float(np.min(np.abs(vl[k:] / wl[k:])[moving], initial=np.inf))  # the tightest turn from then on
    name, lead, i = fm.names[int(fm.followers[j])], fm.names[int(fm.leaders_of_followers[j])], int(fm.followers[j])
    return (f"infeasible formation: from t = {ss.t[k]:.2f} s {name}'s leader {lead} turns on a radius v / omega = "
            f"{abs(vl[k] / wl[k]) if wl[k] else np.inf:.3g} m (down to {radius:.3g} m later), shorter than the "
            f"distance x* = {xs:.3g} m {name} holds it at: no steady state, its "
            f"heading turns {np.ptp(ss.bearing[:, j]):.3g} rad against the leader's and it needs v down to "
            f"{ss.v[:, j].min():.3g} m/s (it spirals and reverses); set its desired distance below {radius:.3g} m "
            f"(robots[{i}].desired_position) or the leader's turn radius above {xs:.3g} m "
            f"(|omega| <= v / {xs:.3g} m: {abs(vl[k]) / xs:.3g} rad/s at v = {abs(vl[k]):.3g} m/s)")


def formation_problems(s: Scenario, ss: SteadyState | None = None) -> Problems:
    """Per follower: the formation's steady state (:func:`steady_state`) infeasible (no equilibrium, a reversal, or
    above ``v_max``/``omega_max``) or within :data:`HEADROOM` of the limits; the first time and the value to set."""
    fm, lim = s.formation, s.spec.limits
    ss = steady_state(s) if ss is None else ss
    out: Problems = []
    tight: dict[str, list[_Need]] = {}  # limit -> (need, follower, first sample, ...)
    for j, i in enumerate(fm.followers):
        f, name = f"robots[{int(i)}]", fm.names[int(i)]
        v, w = ss.v[:, j], ss.omega[:, j]
        if ss.spins[j]:
            out.append((f, _spin_words(s, j, ss)))
            continue
        vl = _leader_vw(s, ss, j)[0]
        back = (1 - HEADROOM) * (lim.v_max if lim.v_max is not None else float(np.abs(vl).max(initial=0.0)))
        if v.min() < -back:
            k = int(np.argmax(v < -back))
            out.append((f, f"{name}'s steady state along its leader's path reverses: v = {v.min():.3g} m/s from t = "
                        f"{ss.t[k]:.2f} s (it is on the inside of a turn tighter than its offset y* allows); move it "
                        f"nearer its leader's path (robots[{int(i)}].desired_position)"))
        for key, need, limit, unit in (("v_max", np.abs(v), lim.v_max, "m/s"),
                                       ("omega_max", np.abs(w), lim.omega_max, "rad/s")):
            if limit is not None and need.max() > HEADROOM * limit:
                tight.setdefault(key, []).append(_Need(float(need.max()), name,
                                                       int(np.argmax(need > HEADROOM * limit)), float(limit), unit))
    for key, rows in tight.items():  # above the limit: one warning each (red in the report); below: one in all
        above = sorted((n for n in rows if n.need > n.limit), reverse=True)
        near = sorted((n for n in rows if n.need <= n.limit), reverse=True)
        out += [(f"limits.{key}", _limit_words(key, n, ss, [])) for n in above]
        if near:
            out.append((f"limits.{key}", _limit_words(key, near[0], ss, [n.name for n in near[1:]])))
    return out


def _limit_words(key: str, row: _Need, ss: SteadyState, others: list[str]) -> str:
    worst, name, k, limit, unit = row.need, row.name, row.k, row.limit, row.unit
    return (f"{'infeasible formation' if worst > limit else 'little headroom'}: {name}'s steady state along its "
            f"leader's path needs {key[:-4]} = {worst:.3g} {unit} ({100 * worst / limit:.0f} % of {key} = {limit:g}) "
            f"from t = {ss.t[k]:.2f} s" + (f" (also {', '.join(others)})" if others else "")
            + f"; raise {key} to {worst / HEADROOM:.3g} {unit} or slow the leader by "
            f"{100 * (1 - HEADROOM * limit / worst):.0f} %")


def infeasible_followers(s: Scenario) -> dict[str, str]:
    """Follower name -> the reason its formation cannot be driven (:func:`formation_problems`' infeasible ones)."""
    names = s.formation.follower_names
    out = {}
    for field, reason in formation_problems(s):
        if reason.startswith("infeasible"):
            who = next((n for n in names if f" {n}'s " in f" {reason}"), field)
            out[who] = reason
    return out


def leader_speed_problems(s: Scenario) -> Problems:
    """Every driven leader's largest speed against its followers' ``v_max``, above :data:`HEADROOM` of it (a follower
    that fell behind has the rest to catch up with); above 100 % :mod:`visform.scenario_summary` warns."""
    fm, vmax = s.formation, s.spec.limits.v_max
    if vmax is None:
        return []
    out: Problems = []
    led = {int(a) for a in fm.leaders_of_followers}
    for i, p in zip(fm.driven, fm.profiles):
        top = float(np.abs(p.values[:, 0]).max(initial=0.0))
        if int(i) in led and HEADROOM * vmax < top <= vmax:
            out.append((f"robots[{int(i)}].velocity", f"{fm.names[int(i)]} drives at up to {top:g} m/s, "
                        f"{100 * top / vmax:.0f} % of its followers' v_max = {vmax:g} m/s: a follower behind it has "
                        f"{vmax - top:.3g} m/s to catch up with; lower its speed to {HEADROOM * vmax:.3g} m/s or raise "
                        f"limits.v_max to {top / HEADROOM:.3g} m/s"))
    return out


def noise_floor_px(s: Scenario, certifies: bool) -> float:
    """The smallest funnel floor (px) for the declared measurement: ``k sigma`` with ``sigma^2 = noise_px^2 + 1/12``
    (quantization's uniform half pixel) and ``k`` :data:`NOISE_SIGMAS`; for a certifying law also the detector's
    hard bound plus quantization's 0.5 px (:meth:`Scenario.noise_bound_px`), which it must fit."""
    m = s.spec.measurement
    sigma = float(np.sqrt(m.noise_px**2 + (1 / 12 if m.quantize else 0.0)))
    floor = NOISE_SIGMAS * sigma
    if certifies:
        floor = max(floor, s.noise_bound_px() + (0.5 if m.quantize else 0.0))
    return floor


def noise_problems(s: Scenario) -> Problems:
    """Per follower (sampled, geometric source: the one that applies noise_px): ``rho_inf_px`` below
    :func:`noise_floor_px`."""
    spec = s.spec
    if spec.sim.mode != "sampled" or spec.measurement.source != "geometric" or not (
            spec.measurement.noise_px or spec.measurement.quantize):
        return []
    out: Problems = []
    m = spec.measurement
    for j, (i, c) in enumerate(zip(s.formation.followers, s.controllers)):
        cert = law_info(c.law).certifies
        need = noise_floor_px(s, cert)
        if c.rho_inf_px < need:
            over = spec.robots[int(i)].controller
            own = over is not None and over.rho_inf_px is not None
            key = f"robots[{int(i)}].controller.rho_inf_px" if own else "controller.rho_inf_px"
            why = (f"{NOISE_SIGMAS:g} sigma of noise_px = {m.noise_px:g} px" + (" with quantization's 1/12 px^2"
                   if m.quantize else "") + (" and the detector's hard bound" if cert else ""))
            name = s.formation.follower_names[j]
            out.append((key, f"{name}: the funnel's floor {c.rho_inf_px:g} px is narrower than {why}"
                        f" ({need:.3g} px): noisy frames cross it and the law clamps; set rho_inf_px >= "
                        f"{need:.3g} px or lower the noise to {m.noise_px * c.rho_inf_px / need:.3g} px"))
    return out


def _leader_velocity(s: Scenario, ss: SteadyState, j: int) -> Array:
    """(K, 2) follower j's leader's velocity in the world frame along :func:`steady_state`'s path (a following
    leader's: the steady state's), its heading from the start pose and the integrated turn rate."""
    a = int(s.formation.leaders_of_followers[j])
    v, w = _leader_vw(s, ss, j)
    dt = ss.t[1] - ss.t[0] if len(ss.t) > 1 else 0.0
    psi = s.poses0[a, 2] + np.concatenate([[0.0], np.cumsum(w[:-1]) * dt])
    return np.column_stack([v * np.cos(psi), v * np.sin(psi)])


def motion_shift_px(s: Scenario, ss: SteadyState, j: int, tau: float, V: Array | None = None) -> float:
    """The image shift (px) of follower j's leader's ball that its law cannot foresee over ``tau`` s: the leader's
    velocity changes by at most ``D(tau) = max_t |V(t + tau) - V(t)|`` within it (a step, an acceleration, a turn
    rotating V), which moves the ball by at most ``D tau`` sideways or in depth, ``f D tau / x*`` px ((10)).
    ``V``: :func:`_leader_velocity` where already computed."""
    V = _leader_velocity(s, ss, j) if V is None else V
    dt = ss.t[1] - ss.t[0] if len(ss.t) > 1 else tau
    n = max(int(round(tau / dt)), 1)
    D = float(np.hypot(*(V[n:] - V[:-n]).T).max(initial=0.0)) if len(V) > n else 0.0
    fm = s.formation
    xs = float(desired_position(fm.params.s_star[j], fm.height[j])[0])  # (10): x* = h / q*
    return max(fm.camera.fx, fm.camera.fy) * D * tau / xs


def frame_rate_problems(s: Scenario, ss: SteadyState | None = None) -> Problems:
    """Per follower (sampled): :func:`motion_shift_px` over the ``1 + L`` frames before a command answers a frame,
    against :data:`MOTION_SHARE` of the funnel's floor; the frame rate at which it would fit."""
    spec = s.spec
    if spec.sim.mode != "sampled":
        return []
    ss = steady_state(s) if ss is None else ss
    L, rate = spec.sim.latency_frames, spec.sim.frame_rate_hz
    over = []  # (name, shift px, budget px, the frame rate that fits)
    for j, c in enumerate(s.controllers):
        budget, V = MOTION_SHARE * c.rho_inf_px, _leader_velocity(s, ss, j)
        shift = motion_shift_px(s, ss, j, (1 + L) / rate, V)
        if shift > budget:
            over.append((s.formation.follower_names[j], shift, budget, _rate_that_fits(s, ss, j, budget, V)))
    if not over:
        return []
    name, shift, budget, need = max(over, key=lambda x: x[3])
    others = "" if len(over) == 1 else f" (also {', '.join(x[0] for x in over if x[0] != name)})"
    return [("sim.frame_rate_hz", f"{name}{others}: its leader's motion moves the ball up to {shift:.3g} px in the "
             f"{1 + L} frame(s) before a command answers ({rate:g} Hz, latency {L}), more than half the funnel's "
             f"floor ({budget:.3g} of {2 * budget:g} px): raise frame_rate_hz to {need:.3g} Hz"
             + ("" if L == 0 else " or lower latency_frames") + f" or rho_inf_px to {2 * shift:.3g} px")]


def _rate_that_fits(s: Scenario, ss: SteadyState, j: int, budget: float, V: Array) -> float:
    """The frame rate (Hz) at which :func:`motion_shift_px` over ``1 + L`` frames is ``budget`` (bisection: the shift
    falls with the rate); inf where even 10 kHz does not fit. ``V``: :func:`_leader_velocity`."""
    L = s.spec.sim.latency_frames
    lo, hi = s.spec.sim.frame_rate_hz, 1e4
    if motion_shift_px(s, ss, j, (1 + L) / hi, V) > budget:
        return float("inf")
    for _ in range(40):
        mid = float(np.sqrt(lo * hi))
        lo, hi = (mid, hi) if motion_shift_px(s, ss, j, (1 + L) / mid, V) > budget else (lo, mid)
    return hi


def same_colour_problems(s: Scenario) -> Problems:
    """Rendered and MuJoCo sources: the balls of a follower's leader's colour, other than the leader's, in its image
    at t = 0 (it may acquire one of them), with their image radius against the leader's expected one."""
    from visform.vision.measure import ACQUIRE_RADIUS_RATIO, ball_image, expected_radius_px
    from visform.vision.scene import World

    spec, fm = s.spec, s.formation
    if spec.sim.mode != "sampled" or spec.measurement.source not in ("rendered", "mujoco"):
        return []
    R = spec.measurement.ball_radius
    world = World(fm, s.scene(), R)
    cam = fm.camera
    out: Problems = []
    for j, (i, a) in enumerate(zip(fm.followers, fm.leaders_of_followers)):
        i, a = int(i), int(a)
        r_star = expected_radius_px(cam, fm.params.s_star[j], fm.height[j], R)
        for k in sorted(world.ball_z):
            if k in (i, a) or world.colors[k] != world.colors[a]:
                continue
            P = world.to_camera(s.poses0[i], np.array([[*s.poses0[k, :2], world.ball_z[k]]]))[0]
            (m, n), r, seen = ball_image(cam, P, R)  # as the simulator's truth has it (a distorted lens included)
            if not seen:
                continue
            size = ("the acquisition gate's size test rejects it" if not 1 / ACQUIRE_RADIUS_RATIO <= r / r_star
                    <= ACQUIRE_RADIUS_RATIO else "the acquisition gate's size test cannot tell them apart")
            out.append((f"robots[{k}].ball_color", f"{fm.names[i]} sees {fm.names[k]}'s ball, of its leader "
                        f"{fm.names[a]}'s colour {world.colors[a]}, at ({m:.0f}, {n:.0f}) px at t = 0 (radius "
                        f"{r:.1f} px, its leader's expected {r_star:.1f} px: {size}); it may take it for its "
                        f"leader's: give {fm.names[k]} (or {fm.names[a]}) another robots[].ball_color, or move "
                        f"{fm.names[k]} out of {fm.names[i]}'s view (robots[{k}].pose)"))
    return out


def problems(s: Scenario) -> Problems:
    """Every prediction of this module, as :func:`visform.scenario.checks.warnings` lists them (extreme but valid
    numbers overflow quietly, as in :func:`visform.scenario.checks.check`)."""
    with np.errstate(all="ignore"):
        ss = steady_state(s)
        return (formation_problems(s, ss) + leader_speed_problems(s) + noise_problems(s)
                + frame_rate_problems(s, ss) + same_colour_problems(s))
