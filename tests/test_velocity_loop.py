"""The velocity loop's interval model (control/velocity_loop.py, docs/certified.md, section 7).

References: the model (V1) integrated by scipy (solve_ivp, with the dead time's switch as a segment boundary),
the paper's image kinematics (23) written out here with it, brute-force grids; adversaries: every extreme of the
interval and scipy's optimizers searching the member (gain, dead time, lag) and the velocities for the worst
case. Fresh random examples every run, the seed in the assertion message.
"""

from __future__ import annotations

import itertools
import math

import numpy as np
import pytest
from scipy.integrate import solve_ivp
from scipy.optimize import differential_evolution

from visform import scenario as scn
from visform.control import certified as cl
from visform.control import velocity_loop as vl
from visform.scenario.schema import ScenarioError

pytestmark = pytest.mark.xdist_group("certified")

CASE1 = "scenarios/paper_case1_50hz.toml"
T = 0.02


def _seed() -> int:
    return int(np.random.SeedSequence().entropy % 2**32)


def _member_response(g, d, tau, u, up, a0, ts):
    """(V1) by scipy: ``u_a(t)`` and ``int_0^t u_a`` at the times ``ts`` (in [0, T]), the delayed command ``up``
    before ``d`` and ``u`` after, from ``a0``."""
    def seg(t0, t1, target, y0):
        if tau > 0:
            return solve_ivp(lambda t, y: [(g * target - y[0]) / tau, y[0]], (t0, t1), y0, method="Radau",
                             rtol=1e-11, atol=1e-14, dense_output=True)  # Radau: a short tau is stiff
        return None

    out_v, out_i = np.empty(len(ts)), np.empty(len(ts))
    if tau > 0:
        s1 = seg(0.0, d, up, [a0, 0.0]) if d > 0 else None
        y_d = s1.y[:, -1] if s1 is not None else np.array([a0, 0.0])
        s2 = seg(d, T, u, list(y_d))
        for i, t in enumerate(ts):
            y = s1.sol(t) if (s1 is not None and t <= d) else s2.sol(max(t, d))
            out_v[i], out_i[i] = y
    else:
        for i, t in enumerate(ts):
            out_v[i] = g * (up if t < d else u)
            out_i[i] = g * (up * min(t, d) + u * max(t - d, 0.0))
    return out_v, out_i


def _random_interval(rng):
    glo = rng.uniform(0.8, 1.0)
    dlo, dhi = np.sort(rng.uniform(0, 0.95 * T, 2)) if rng.random() < 0.7 else (0.0, 0.0)
    tlo, thi = np.sort(rng.uniform(0, 0.15, 2)) if rng.random() < 0.8 else (0.0, 0.0)
    if rng.random() < 0.3:
        tlo = 0.0
    return (glo, glo + rng.uniform(0, 0.25)), (float(dlo), float(dhi)), (float(tlo), float(thi))


def test_the_chord_gap_is_unimodal_and_its_supremum_is_found():
    c = np.logspace(-3, 2, 4001)
    psi = np.array([vl.lag_gap_k(1.0, x) for x in c])
    top = int(np.argmax(psi))
    assert (np.diff(psi[:top + 1]) > 0).all() and (np.diff(psi[top:]) < 0).all()
    assert c[top] == pytest.approx(vl.GAP_ARGMAX, rel=2e-3)
    rng = np.random.default_rng(seed := _seed())
    for _ in range(200):
        lo, hi = np.sort(rng.uniform(0, 0.2, 2))
        grid = max(vl.lag_gap_k(T, x) for x in np.linspace(lo, hi, 501))
        assert vl.gap_sup_k(T, lo, hi) >= grid * (1 - 1e-12), f"seed {seed}"


@pytest.mark.parametrize("tau", [0.0, 0.008, 0.05, 0.3])
def test_an_exact_lag_is_the_old_model_bit_for_bit(tau):
    a, b, ph, kg, kd, e_lo, e_hi, th = vl.loop_split_k(T, 1.0, 1.0, 0.0, tau, tau)
    assert (a, b, ph) == cl.lag_split_k(T, tau) and kg == 0.0 and kd == 0.0 and th == 1.0
    lo, hi = vl.end_range_k(1.0, 1.0, e_lo, e_hi, th, 0.3, 0.3, -0.2, -0.2, 0.7, 0.7)
    assert lo == hi == cl.lag_end_k(T, tau, -0.2, 0.3)


def _deviation(g, d, tau, u, up, a0, split, n=201):
    """The largest ``|int_0^t u_a - (t/T)(A u + B a0)|`` over the frame of one member (a grid of ``n`` and the
    switch)."""
    A, B = split[0], split[1]
    ts = np.unique(np.concatenate([np.linspace(0, T, n), [d]]))
    _, integral = _member_response(g, d, tau, u, up, a0, ts)
    return float(np.abs(integral - ts / T * (A * u + B * a0)).max())


def _bounds(g, d, tau, u, a, p):
    """One channel's split over a frame for the intervals ``g, d, tau``, and its (V2) remainder and (V3) end range
    for commands in ``u``, start velocities in ``a`` and previous commands in ``p`` (each ``(lo, hi)``)."""
    split = vl.loop_split_k(T, g[0], g[1], d[1], tau[0], tau[1])
    _, _, ph, kg, kd, e_lo, e_hi, th = split
    bound = vl.remainder_k(g[0], g[1], kg, ph, kd, u[0], u[1], a[0], a[1], p[0], p[1])
    end = vl.end_range_k(g[0], g[1], e_lo, e_hi, th, a[0], a[1], u[0], u[1], p[0], p[1])
    return split, bound, end


def test_remainder_and_end_range_hold_for_random_members():
    """(V2) and (V3) against (V1) integrated by scipy, for random intervals and members, commands and start velocities
    (the command ranges of width 0 and wider)."""
    seed = _seed()
    rng = np.random.default_rng(seed)
    for trial in range(50):
        (glo, ghi), (dlo, dhi), (tlo, thi) = _random_interval(rng)
        u_lo, u_hi = np.sort(rng.uniform(-1, 1, 2))
        a_lo, a_hi = np.sort(rng.uniform(-1.2, 1.2, 2))
        p_lo, p_hi = np.sort(rng.uniform(-1, 1, 2))
        split, bound, end = _bounds((glo, ghi), (dlo, dhi), (tlo, thi), (u_lo, u_hi), (a_lo, a_hi), (p_lo, p_hi))
        for _ in range(4):
            g, d, tau = rng.uniform(glo, ghi), rng.uniform(dlo, dhi), rng.uniform(tlo, thi)
            u, a0, up = rng.uniform(u_lo, u_hi), rng.uniform(a_lo, a_hi), rng.uniform(p_lo, p_hi)
            msg = f"seed {seed}, trial {trial}: g {g}, d {d}, tau {tau}"
            assert _deviation(g, d, tau, u, up, a0, split) <= bound + 1e-12, msg
            v_end, _ = _member_response(g, d, tau, u, up, a0, [T])
            assert end[0] - 1e-12 <= v_end[0] <= end[1] + 1e-12, msg


@pytest.mark.slow
def test_an_adversary_over_the_member_finds_no_violation():
    """The worst member and velocities, searched by differential evolution (and every corner of the interval) on
    the margin of (V2) and (V3): it stays >= 0."""
    seed = _seed()
    rng = np.random.default_rng(seed)
    for trial in range(4):
        (glo, ghi), (dlo, dhi), (tlo, thi) = _random_interval(rng)
        split, bound, end = _bounds((glo, ghi), (dlo, dhi), (tlo, thi), (-1, 1), (-1, 1), (-1, 1))
        box = [(glo, ghi), (dlo, dhi + 1e-15), (tlo, thi + 1e-15), (-1, 1), (-1, 1), (-1, 1)]

        def margin(x):
            g, d, tau, u, up, a0 = x
            v_end, _ = _member_response(g, d, tau, u, up, a0, [T])
            return min(bound - _deviation(g, d, tau, u, up, a0, split, 41), v_end[0] - end[0], end[1] - v_end[0])

        corners = [margin(c) for c in itertools.product(*[(lo, hi) for lo, hi in box])]
        res = differential_evolution(margin, box, maxiter=8, popsize=6, seed=int(rng.integers(2**31)), tol=1e-10,
                                     polish=False)
        assert min(min(corners), res.fun) >= -1e-12, f"seed {seed}, trial {trial}: {res.x}"


def _rhs(t, y, lam, g, tau, target, vl_speed, th_rate, th0, dist=None):
    """(23) with each channel's velocity (V1) towards ``g target``: y = [p, q, v_a, w_a] (a channel without a lag
    is ``g target`` itself)."""
    p, q, va, wa = y
    va_, wa_ = (va if tau[0] > 0 else g[0] * target[0]), (wa if tau[1] > 0 else g[1] * target[1])
    if dist is not None:  # (V1'): the robot's velocity within delta of the member's
        ev, ew = dist(t)
        va_, wa_ = va_ + ev, wa_ + ew
    th = th0 + th_rate * t
    f0 = -q * math.sin(th) - p * q * math.cos(th)
    f1 = -q * q * math.cos(th)
    dp = p * q * lam * va_ + (1 + p * p) * wa_ + lam * f0 * vl_speed
    dq = q * q * lam * va_ + p * q * wa_ + lam * f1 * vl_speed
    dva = (g[0] * target[0] - va) / tau[0] if tau[0] > 0 else 0.0
    dwa = (g[1] * target[1] - wa) / tau[1] if tau[1] > 0 else 0.0
    return [dp, dq, dva, dwa]


def _frame(y0, lam, member, u, up, leader, ts, dist=None):
    """One frame of (23) + (V1) by scipy, the dead times' switches as segment boundaries: the feature at ``ts`` and
    the velocities at the frame's end."""
    g, d, tau = member[:, 0], member[:, 1], member[:, 2]
    cuts = sorted({0.0, T, *[x for x in d if 0 < x < T]})
    y, out, t_all = np.array(y0, float), {}, np.asarray(ts)
    for t0, t1 in itertools.pairwise(cuts):
        target = [u[c] if t0 >= d[c] else up[c] for c in range(2)]
        sol = solve_ivp(_rhs, (t0, t1), y, method="Radau", rtol=1e-10, atol=1e-13, dense_output=True,
                        args=(lam, g, tau, target, *leader, dist))
        for i, t in enumerate(t_all):
            if t0 <= t <= t1:
                out[i] = sol.sol(t)[:2]
        y = sol.y[:, -1]
    v_end = [y[2 + c] if tau[c] > 0 else g[c] * u[c] for c in range(2)]
    return np.array([out[i] for i in range(len(t_all))]), v_end


def _loop_records(rng, interval=None, delta=(0.0, 0.0), leader_speed=0.4):
    (gv, dv, tv), (gw, dw, tw) = interval or (_random_interval(rng), _random_interval(rng))
    table = (f"{{gain = [[{gv[0]}, {gv[1]}], [{gw[0]}, {gw[1]}]], dead_time_s = [[{dv[0]}, {dv[1]}], [{dw[0]}, "
             f"{dw[1]}]], tau_s = [[{tv[0]}, {tv[1]}], [{tw[0]}, {tw[1]}]], disturbance = [{delta[0]}, {delta[1]}]}}")
    s = scn.load(CASE1, ["controller.law=\"certified\"", "controller.height_bounds=[0.25,0.3]",
                         f"bounds.leader_speed={leader_speed}", f"limits.velocity_loop={table}"])
    return np.asarray(s.loop_params())[0]


def _check_frame(p, rng, member, msg, dist=None, half=None, bounds=None) -> float:
    """(C2) and (C1)'s carry of one frame against (23) + (V1) for one member: a random box, command, previous
    command, start velocity range (and a start velocity in it), 1/h and leader; ``dist`` (V1')'s disturbance
    ``t -> (e_v, e_w)``; ``bounds`` the records whose bounds are checked (default ``p``, which the plant follows).
    Asserts containment unless ``bounds`` is given; returns the largest excess over the tube (<= 0: contained)."""
    c = p["s_star"] + rng.uniform(-0.05, 0.05, 2)
    half = rng.uniform(0.0, 0.01, 2) if half is None else half
    q = p if bounds is None else bounds
    box = np.array([[c[0] - half[0], c[0] + half[0]], [c[1] - half[1], c[1] + half[1]]])
    lim = np.array([p["v_max"], p["omega_max"]])
    u, up = rng.uniform(-lim, lim), rng.uniform(-lim, lim)
    ua = np.sort(rng.uniform(-lim * p["loop_gain"][:, 1], lim * p["loop_gain"][:, 1], (2, 2)), axis=0).T  # [c, lo/hi]
    a0 = rng.uniform(ua[:, 0], ua[:, 1])
    lag_t = cl.lag_splits_k(q)
    hist, uah = np.array([u]), ua[None].copy()
    vel = cl._frame_ranges(hist, uah, 0, up)
    vm, wm, dv, dw = cl.speeds_k(q, vel, lag_t)
    ok, g00, g01, g10, g11, R0, R1 = cl.frame_reach_k(q, box[0, 0], box[0, 1], box[1, 0], box[1, 1], vm, wm, dv, dw,
                                                      lag_t)
    assert ok, msg
    end = box.copy()
    assert cl.propagate_box_k(q, end, hist, uah, 0, up, lag_t, cl.prior_u_k(q)), msg
    end_v = cl.end_ranges_k(q, lag_t, vel)
    ts = np.linspace(0, T, 11)
    worst = -math.inf
    for _ in range(3):
        s0 = rng.uniform(box[:, 0], box[:, 1])
        lam = p["h_sign"] * rng.uniform(p["lam_lo"], p["lam_hi"])
        leader = (rng.uniform(0, p["leader_speed"]), rng.uniform(-3, 3), rng.uniform(-math.pi, math.pi))
        s, v_end = _frame([s0[0], s0[1], a0[0], a0[1]], lam, member, u, up, leader, ts, dist)
        for i, tt in enumerate(ts):
            lin0 = cl.lin_k(g00, g01, lam, u[0], u[1], a0[0], a0[1], lag_t) * tt / T
            lin1 = cl.lin_k(g10, g11, lam, u[0], u[1], a0[0], a0[1], lag_t) * tt / T
            worst = max(worst, box[0, 0] + lin0 - R0 - s[i, 0], s[i, 0] - box[0, 1] - lin0 - R0,
                        box[1, 0] + lin1 - R1 - s[i, 1], s[i, 1] - box[1, 1] - lin1 - R1)
            if bounds is None:
                assert box[0, 0] + lin0 - R0 - 1e-12 <= s[i, 0] <= box[0, 1] + lin0 + R0 + 1e-12, (msg, tt)
                assert box[1, 0] + lin1 - R1 - 1e-12 <= s[i, 1] <= box[1, 1] + lin1 + R1 + 1e-12, (msg, tt)
        if bounds is None:
            assert end[0, 0] <= s[-1, 0] <= end[0, 1] and end[1, 0] <= s[-1, 1] <= end[1, 1], msg
            assert end_v[0] - 1e-12 <= v_end[0] <= end_v[1] + 1e-12 and end_v[2] - 1e-12 <= v_end[1] <= end_v[3] + 1e-12
    return worst


def test_enclosure_contains_the_trajectories_of_every_member():
    """(C2) and the carried box for random intervals, random members (gain, dead time, lag per channel), boxes, 1/h,
    leader headings and turn rates: (23) + (V1) integrated by scipy stays in the tube and ends in the box."""
    seed = _seed()
    rng = np.random.default_rng(seed)
    for trial in range(25):
        p = _loop_records(rng)
        g, d, tau = p["loop_gain"], p["loop_dead_time"], p["loop_tau"]
        member = np.stack([rng.uniform(x[:, 0], x[:, 1]) for x in (g, d, tau)], -1)
        _check_frame(p, rng, member, f"seed {seed}, trial {trial}, member {member.tolist()}")


def _disturbance(rng, delta):
    """An admissible (V1') disturbance ``t -> (e_v, e_w)``, ``|e| <= delta``: a constant at a bound, or a chatter
    (a random frequency up to 5 cycles a frame, random phase)."""
    if rng.random() < 0.5:
        sign = rng.choice([-1.0, 1.0], 2)
        return lambda t: (sign[0] * delta[0], sign[1] * delta[1])
    f, ph = rng.uniform(0.5, 5.0, 2) * 2 * math.pi / T, rng.uniform(-math.pi, math.pi, 2)
    return lambda t: (delta[0] * math.cos(f[0] * t + ph[0]), delta[1] * math.cos(f[1] * t + ph[1]))


def test_enclosure_contains_every_member_with_a_disturbance():
    """(V1'): the robot's velocity a member's plus any ``e(t)`` with ``|e| <= delta`` (constant at the bound, or a
    chatter): (23) + (V1') by scipy stays in (C2)'s tube and ends in the carried box, for random intervals and
    disturbances of up to 0.05 m/s and 0.3 rad/s. And the bound is not idle: with a static leader, one exact member
    and a point box, the same disturbances leave the tube that ignores them (``disturbance = 0``) in some frame."""
    seed = _seed()
    rng = np.random.default_rng(seed)
    for trial in range(20):
        delta = (float(rng.uniform(0, 0.05)), float(rng.uniform(0, 0.3)))
        p = _loop_records(rng, delta=delta)
        g, d, tau = p["loop_gain"], p["loop_dead_time"], p["loop_tau"]
        member = np.stack([rng.uniform(x[:, 0], x[:, 1]) for x in (g, d, tau)], -1)
        _check_frame(p, rng, member, f"seed {seed}, trial {trial}, delta {delta}", dist=_disturbance(rng, delta))
    exact = (((1.0, 1.0), (0.0, 0.0), (0.02, 0.02)), ((1.0, 1.0), (0.0, 0.0), (0.0, 0.0)))
    delta = (0.05, 0.3)
    p = _loop_records(rng, exact, delta=delta, leader_speed=0.0)
    blind = _loop_records(rng, exact, leader_speed=0.0)
    member = np.array([[1.0, 0.0, 0.02], [1.0, 0.0, 0.0]])
    excess = []
    for trial in range(6):
        sign = rng.choice([-1.0, 1.0], 2)
        dist = lambda t, s=sign: (s[0] * delta[0], s[1] * delta[1])  # noqa: E731
        assert _check_frame(p, rng, member, f"seed {seed}, sharp {trial}", dist=dist, half=np.zeros(2)) <= 1e-12
        excess.append(_check_frame(p, rng, member, "", dist=dist, half=np.zeros(2), bounds=blind))
    assert max(excess) > 0, f"seed {seed}: the disturbance never left the tube that ignores it: {excess}"


def test_enclosure_holds_at_every_extreme_member():
    """The adversary's grid: every combination of the interval's ends (gain, dead time, lag) on both channels."""
    seed = _seed()
    rng = np.random.default_rng(seed)
    p = _loop_records(rng, (((0.9, 1.1), (0.0, 0.015), (0.02, 0.08)), ((0.92, 1.0), (0.0, 0.018), (0.0, 0.01))))
    g, d, tau = p["loop_gain"], p["loop_dead_time"], p["loop_tau"]
    for ends in itertools.product((0, 1), repeat=6):
        member = np.array([[g[c, ends[3 * c]], d[c, ends[3 * c + 1]], tau[c, ends[3 * c + 2]]] for c in range(2)])
        _check_frame(p, rng, member, f"seed {seed}, member {member.tolist()}")


def test_the_kernels_are_isotone_in_the_intervals():
    """A wider interval (gain, dead time, lag) gives a larger remainder, speeds, R, carried box and end range: what
    holds for the declared model holds for every model inside it (the offline proof's cells)."""
    seed = _seed()
    rng = np.random.default_rng(seed)
    for trial in range(100):
        outer = (_random_interval(rng), _random_interval(rng))
        inner = tuple(tuple(tuple(np.sort(rng.uniform(lo, hi, 2))) for lo, hi in ch) for ch in outer)
        po, pi = _loop_records(rng, outer), _loop_records(rng, inner)
        pi["lam_lo"], pi["lam_hi"] = po["lam_lo"], po["lam_hi"]
        lo, li = cl.lag_splits_k(po), cl.lag_splits_k(pi)
        vel = (-0.3, 0.4, -0.5, 0.5, -1.0, 0.2, -1.5, 1.5, 0.1, 0.2, -0.4, 0.0)
        so, si = cl.speeds_k(po, vel, lo), cl.speeds_k(pi, vel, li)
        msg = f"seed {seed}, trial {trial}"
        # the nominal members differ: the inner Lin is inside the outer Lin +- its extra remainder, checked via
        # the carried boxes, which hold both
        assert all(a <= b + 1e-15 for a, b in zip(si[:2], so[:2], strict=True)), msg
        box = (po["s_star"][0] - 0.01, po["s_star"][0] + 0.01, po["s_star"][1] - 0.01, po["s_star"][1] + 0.01)
        bo, bi = cl.propagate_k(po, *box, vel, lo, cl.prior_u_k(po)), cl.propagate_k(pi, *box, vel, li, cl.prior_u_k(pi))
        assert bo[0] and bi[0], msg
        assert bo[1] <= bi[1] and bi[2] <= bo[2] and bo[3] <= bi[3] and bi[4] <= bo[4], msg
        eo, ei = cl.end_ranges_k(po, lo, vel), cl.end_ranges_k(pi, li, vel)
        assert eo[0] <= ei[0] and ei[1] <= eo[1] and eo[2] <= ei[2] and ei[3] <= eo[3], msg


def test_the_scenario_file_declares_the_model_and_names_the_field():
    table = "{gain = [[0.93, 1.0], [0.94, 1.0]], dead_time_s = [[0.0, 0.015], [0.0, 0.01]], tau_s = [[0.04, 0.07], [0.0, 0.01]]}"
    s = scn.load(CASE1, [f"limits.velocity_loop={table}"])
    p = np.asarray(s.loop_params())[0]
    assert p["loop_gain"].tolist() == [[0.93, 1.0], [0.94, 1.0]] and p["loop_dead_time"][0, 1] == 0.015
    assert p["plant_loop"].tolist() == [[0.93, 0.015, 0.07], [0.94, 0.01, 0.01]]  # "worst", the default
    lag = np.asarray(scn.load(CASE1, ["limits.velocity_lag_s=[0.05, 0.01]"]).loop_params())[0]
    assert lag["loop_gain"].tolist() == [[1, 1], [1, 1]] and lag["loop_tau"].tolist() == [[0.05, 0.05], [0.01, 0.01]]
    bad = {
        "limits.velocity_lag_s=[0.05, 0.01]": "not both",
        "limits.velocity_loop={gain = [[1.1, 1.0], [1.0, 1.0]]}": "lo <= hi",
        "limits.velocity_loop={gain = [[0.0, 1.0], [1.0, 1.0]]}": "> 0",
        "limits.velocity_loop={dead_time_s = [[0.0, 0.03], [0.0, 0.0]]}": "below a frame period",
    }
    for extra, reason in bad.items():
        sets = [f"limits.velocity_loop={table}", extra] if "lag_s" in extra else [extra]
        with pytest.raises(ScenarioError) as err:
            scn.load(CASE1, ["sim.mode='sampled'", *sets])
        assert "limits" in str(err.value) and reason in str(err.value), str(err.value)


def test_random_members_are_inside_the_interval_and_differ_per_run():
    table = "{gain = [[0.9, 1.0], [0.94, 1.1]], dead_time_s = [[0.0, 0.015], [0.0, 0.01]], tau_s = [[0.04, 0.07], [0.0, 0.01]]}"
    loop = vl.VelocityLoop(((0.9, 1.0), (0.94, 1.1)), ((0.0, 0.015), (0.0, 0.01)), ((0.04, 0.07), (0.0, 0.01)))
    members = []
    for i in range(20):
        s = scn.load(CASE1, [f"limits.velocity_loop={table}", "sim.velocity_loop_member='random'",
                             f"sim.spawn_key=[{i}, 1]"])
        m = np.asarray(s.loop_params())[0]["plant_loop"]
        assert loop.contains(m)
        assert (m == np.asarray(s.loop_params())[0]["plant_loop"]).all()  # the same run, the same member
        members.append(m)
    assert len({m.tobytes() for m in members}) == 20


def test_the_kinematic_plant_runs_the_member():
    """The plant's velocity after a step in the command, against (V1)'s closed form, for a member with a gain, a dead
    time and a lag."""
    from visform.sim.plant import KinematicPlant

    s = scn.load(CASE1, ["sim.velocity_loop_member={gain = [0.9, 1.05], dead_time_s = [0.012, 0.004], "
                         "tau_s = [0.05, 0.0]}"])
    prm = np.asarray(s.loop_params())
    plant = KinematicPlant(prm, s.formation.followers, s.poses0)
    f = int(s.formation.followers[0])
    u = np.zeros((len(s.poses0), 2))
    u[f] = 0.4, 0.8
    t, got = 0.0, []
    for _ in range(10):
        for piece in (0.007, 0.013):  # two pieces a frame, as the frame loop's output samples cut them
            plant.advance(u, piece)
            t += piece
            got.append((t, *plant.state()["velocity"][f]))
    for t, v, w in got:
        v_ref = 0.9 * 0.4 * -math.expm1(-max(t - 0.012, 0.0) / 0.05)
        w_ref = 1.05 * 0.8 if t > 0.004 else 0.0
        assert v == pytest.approx(v_ref, abs=1e-12) and w == pytest.approx(w_ref, abs=1e-12), t


def test_the_kinematic_plant_runs_the_disturbance():
    """(V1')'s member in the plant: "worst" adds ``-delta`` to the member's velocity (here the ideal loop: the robot
    drives ``v - delta_v`` on an arc of ``omega - delta_w``), "nominal" nothing, "random" a constant within the
    bounds per follower; the plant's ``velocity`` stays the member's."""
    from visform.sim.plant import KinematicPlant

    table = "{disturbance = [0.03, 0.2]}"
    for which, off in (("worst", (-0.03, -0.2)), ("nominal", (0.0, 0.0))):
        s = scn.load(CASE1, [f"limits.velocity_loop={table}", f"sim.velocity_loop_member='{which}'"])
        prm = np.asarray(s.loop_params())
        assert prm[0]["plant_offset"].tolist() == pytest.approx(list(off))
        plant = KinematicPlant(prm, s.formation.followers, s.poses0)
        f = int(s.formation.followers[0])
        x0, y0, th0 = s.poses0[f]
        u = np.zeros((len(s.poses0), 2))
        u[f] = 0.4, 0.8
        for _ in range(25):
            plant.advance(u, 0.02)
        v, w = 0.4 + off[0], 0.8 + off[1]
        th = th0 + w * 0.5
        want = (x0 + v / w * (math.sin(th) - math.sin(th0)), y0 - v / w * (math.cos(th) - math.cos(th0)), th)
        assert plant.poses()[f].tolist() == pytest.approx(list(want), abs=1e-9), which
        assert plant.state()["velocity"][f].tolist() == pytest.approx([0.4, 0.8])
    r = scn.load(CASE1, [f"limits.velocity_loop={table}", "sim.velocity_loop_member='random'", "sim.spawn_key=[3, 1]"])
    off = np.asarray(r.loop_params())["plant_offset"]
    assert (np.abs(off) <= [0.03, 0.2]).all() and (off != 0).all()
    with pytest.raises(ScenarioError) as err:
        scn.load(CASE1, ["limits.velocity_loop={disturbance = [-0.01, 0.0]}"])
    assert "limits.velocity_loop.disturbance" in str(err.value)
