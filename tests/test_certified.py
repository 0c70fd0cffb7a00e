"""The certified law (C1)-(C3) and the offline certificate (docs/certified.md).

References: the lag's integrals by numerical quadrature, the 2-D projection by scipy's SLSQP, the
enclosure (C2) against trajectories of (23) integrated by scipy (the paper's image kinematics written
out here, with the leader term and a first-order velocity lag), and whole runs of the simulator.
"""

from __future__ import annotations

import json
import math

import numpy as np
import pytest
from scipy.integrate import quad, solve_ivp
from scipy.optimize import minimize

from paths import ROOT
from visform import scenario as scn
from visform.control import certified as cl
from visform.control.proof import certify
from visform.control.records import Law
from visform.sim import simulate

pytestmark = pytest.mark.xdist_group("certified")

CASE1 = "scenarios/paper_case1_50hz.toml"
TIGHT = "controller.height_bounds=[0.25,0.3]"  # the true h is 0.27 m
# a case the offline proof proves (docs/certified.md, section 5): h to +-10 %, a slow funnel (the transient's
# corners and the horizon are not reachable before the funnel has left them), one frame of latency, 0.5 px noise
# truncated at its declared bound
PROVED = [TIGHT, "controller.decay=0.05", "controller.horizon_margin_px=100", "sim.latency_frames=1",
          "measurement.noise_px=0.5", "measurement.noise_max_px=1.5"]


@pytest.mark.parametrize("tau", [0.0, 0.01, 0.05, 0.3])
def test_lag_split_by_quadrature(tau):
    T = 0.02
    a, b, phi = cl.lag_split_k(T, tau)
    if tau == 0:
        assert (a, b, phi) == (T, 0.0, 0.0)
        return
    # u(t) = u_c + (u_0 - u_c) e^{-t/tau}: int_0^T u = a u_c + b u_0
    u_c, u_0 = 0.7, -0.3
    num = quad(lambda t: u_c + (u_0 - u_c) * math.exp(-t / tau), 0, T)[0]
    assert a * u_c + b * u_0 == pytest.approx(num, rel=1e-10)
    # phi: the largest gap between int_0^t and its chord, per unit |u_0 - u_c|
    ts = np.linspace(0, T, 20001)
    gap = tau * (1 - np.exp(-ts / tau)) - ts / T * tau * (1 - math.exp(-T / tau))
    assert phi == pytest.approx(gap.max(), rel=1e-6)


def test_closest_point_against_slsqp():
    rng = np.random.default_rng(3)
    lp = np.zeros((12, 3))
    checked = 0
    for _ in range(200):
        n_f = 6
        lp[:n_f, :2] = rng.normal(size=(n_f, 2))
        lp[:n_f, 2] = rng.uniform(-0.2, 1.0, n_f)
        v0, w0 = rng.uniform(-3, 3, 2)
        box = (-1.0, 1.0, -2.0, 2.0)
        n = n_f
        for a0, a1, c in ((1, 0, box[1]), (-1, 0, -box[0]), (0, 1, box[3]), (0, -1, -box[2])):
            lp[n] = a0, a1, c
            n += 1
        v, w, feas = cl.closest_k(lp, n_f, n, v0, w0, 1.0, 2.0, *box)
        cons = [{"type": "ineq", "fun": (lambda x, i=i: lp[i, 2] - lp[i, 0] * x[0] - lp[i, 1] * x[1])}
                for i in range(n)]
        ref = minimize(lambda x: (x[0] - v0) ** 2 + ((x[1] - w0) / 2.0) ** 2, [0.0, 0.0], constraints=cons,
                       method="SLSQP", options={"ftol": 1e-12, "maxiter": 500})
        ref_ok = ref.success and max(lp[i, 0] * ref.x[0] + lp[i, 1] * ref.x[1] - lp[i, 2] for i in range(n)) < 1e-7
        if feas:
            assert max(lp[i, 0] * v + lp[i, 1] * w - lp[i, 2] for i in range(n)) < 1e-9
        if ref_ok:
            assert feas
            assert (v - v0) ** 2 + ((w - w0) / 2) ** 2 <= ref.fun + 1e-7
            checked += 1
    assert checked > 50


def _case_records(sets=(TIGHT,), **fields):
    s = scn.load(CASE1, ["controller.law=\"certified\"", *sets])
    prm = np.array(s.loop_params(), copy=True)
    for k, v in fields.items():
        prm[k] = v
    return s, prm


def _rhs(t, y, lam, v_c, w_c, tau, vl, th_rate, th0):
    """(23) with the follower's velocity lagged: y = [p, q, v_a, w_a]; the leader at speed vl turning
    its relative heading at th_rate."""
    p, q, va, wa = y
    th = th0 + th_rate * t
    f0 = -q * math.sin(th) - p * q * math.cos(th)
    f1 = -q * q * math.cos(th)
    dp = p * q * lam * va + (1 + p * p) * wa + lam * f0 * vl
    dq = q * q * lam * va + p * q * wa + lam * f1 * vl
    dva = (v_c - va) / tau[0] if tau[0] > 0 else 0.0
    dwa = (w_c - wa) / tau[1] if tau[1] > 0 else 0.0
    return [dp, dq, dva, dwa]


@pytest.mark.parametrize("lag", [(0.0, 0.0), (0.05, 0.08)])
def test_enclosure_contains_true_trajectories(lag):
    """(C2): every trajectory from the box, for any 1/h in its interval, any leader heading and speed up to the
    bound and the lag, stays in (E - s*) + (t/T) Lin +- R, and ends inside the propagated box."""
    _, prm = _case_records(loop_tau=np.array([[lag[0], lag[0]], [lag[1], lag[1]]]), leader_speed=0.4)
    p = prm[0]
    T = p["frame_period"]
    rng = np.random.default_rng(5)
    for trial in range(40):
        c = p["s_star"] + rng.uniform(-0.05, 0.05, 2)
        half = rng.uniform(0.0, 0.01, 2)
        box = np.array([[c[0] - half[0], c[0] + half[0]], [c[1] - half[1], c[1] + half[1]]])
        v_c, w_c = rng.uniform(-p["v_max"], p["v_max"]), rng.uniform(-p["omega_max"], p["omega_max"])
        va0 = rng.uniform(-p["v_max"], p["v_max"]) if lag[0] > 0 else v_c
        wa0 = rng.uniform(-p["omega_max"], p["omega_max"]) if lag[1] > 0 else w_c
        vm, wm = max(abs(v_c), abs(va0)), max(abs(w_c), abs(wa0))
        lag_t = cl.lag_splits_k(p)
        ok, g00, g01, g10, g11, R0, R1 = cl.frame_reach_k(p, box[0, 0], box[0, 1], box[1, 0], box[1, 1], vm, wm,
                                                          abs(va0 - v_c) * lag_t[2], abs(wa0 - w_c) * lag_t[5], lag_t)
        assert ok
        end = box.copy()
        hist, uah = np.array([[v_c, w_c]]), np.array([[[va0, va0], [wa0, wa0]]])
        assert cl.propagate_box_k(p, end, hist, uah, 0, np.array([v_c, w_c]), lag_t, cl.prior_u_k(p))
        for _ in range(6):
            s0 = rng.uniform(box[:, 0], box[:, 1])
            lam = p["h_sign"] * rng.uniform(p["lam_lo"], p["lam_hi"])
            vl = rng.uniform(0, p["leader_speed"])
            sol = solve_ivp(_rhs, (0, T), [s0[0], s0[1], va0, wa0], rtol=1e-10, atol=1e-12, dense_output=True,
                            args=(lam, v_c, w_c, lag, vl, rng.uniform(-3, 3), rng.uniform(-math.pi, math.pi)))
            for tt in np.linspace(0, T, 21):
                s = sol.sol(tt)[:2]
                lin0 = cl.lin_k(g00, g01, lam, v_c, w_c, va0, wa0, lag_t) * tt / T
                lin1 = cl.lin_k(g10, g11, lam, v_c, w_c, va0, wa0, lag_t) * tt / T
                assert box[0, 0] + lin0 - R0 - 1e-12 <= s[0] <= box[0, 1] + lin0 + R0 + 1e-12, (trial, tt)
                assert box[1, 0] + lin1 - R1 - 1e-12 <= s[1] <= box[1, 1] + lin1 + R1 + 1e-12, (trial, tt)
            s_end = sol.y[:2, -1]
            assert end[0, 0] <= s_end[0] <= end[0, 1] and end[1, 0] <= s_end[1] <= end[1, 1]


def _run(sets):
    s = scn.load(CASE1, ["controller.law=\"certified\"", *sets])
    return simulate(s).metrics()["followers"]["follower"]


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_proved_run_keeps_its_certificate_and_funnel(seed):
    """A case the offline proof proves: every frame certified at run time, inside the funnel, latency 1, 0.5 px noise
    truncated at its declared bound (the default bound: noise_max_px), on three noise seeds."""
    (v,) = certify(scn.load(CASE1, PROVED), analyse=False)
    assert v.holds, v.reason
    assert v.cells > 0 and v.smallest_cell_px is not None
    m = _run(PROVED + [f"sim.seed={seed}"])
    # every frame from the first measurement on certified: the frame of latency before it has no box (counted
    # uncertified and unmeasured; the offline proof's step 1 covers it)
    assert m["uncertified_frames"] == m["unmeasured_frames"] == 1 and m["inconsistent_frames"] == 0
    assert m["certified_from_s"] == pytest.approx(1 / 50)
    assert m["max_funnel_ratio"] < 1 and not m["fov_violated"]


def test_the_proof_fails_where_the_funnel_is_not_viable_and_names_the_cell():
    """The same case with the default funnel (decay 0.3, no horizon margin): a follower turning at full speed can
    take the ball to the image's edge within a few frames, where no command keeps it in the shrinking funnel, so the
    proof stops there and says so, with the cell (the online law may still certify every frame it meets)."""
    (v,) = certify(scn.load(CASE1, [TIGHT]), analyse=False)
    assert not v.holds and v.failed_cell is not None and "no certified command" in v.reason
    lo, hi = v.failed_cell["frames"]
    assert v.fails_at_s == pytest.approx(lo / 50)


def test_wrong_declared_bound_is_detected():
    """The leader moves at 0.3 m/s where 0 was declared: the measurements leave the predicted box."""
    m = _run([TIGHT, "robots[0].velocity=[0.3, 0.0]", "bounds.leader_speed=0.0"])
    assert m["inconsistent_frames"] > 0


def test_wide_h_interval_is_not_certified_and_says_why():
    (v,) = certify(scn.load(CASE1, PROVED[1:]))  # the proved case with h in the default [0.05, 1]
    assert not v.holds
    assert any("height_bounds" in b for b in v.breaks)
    # at run time (the leader on a circle, h anywhere in [0.05, 1]): frames without a certificate send the
    # sampled law's command, counted
    s = scn.load("scenarios/paper_case2_50hz.toml", ["controller.law=\"certified\""])
    m = simulate(s).metrics()["followers"]["follower"]
    assert m["uncertified_frames"] > 100 and m["max_funnel_ratio"] < 1


def test_figure_eight_tree_at_30hz_is_refused_with_a_frame_period():
    (v, *_) = certify(scn.load("scenarios/figure_eight_tree.toml", [TIGHT]))
    assert not v.holds and v.reason
    assert v.max_frame_period_s is None or v.max_frame_period_s < 1 / 30  # None: not even at T / 64


def test_cli_certify_json_and_exit_status():
    from typer.testing import CliRunner

    from visform.cli import app

    runner = CliRunner()
    ok = runner.invoke(app, ["certify", CASE1, *[a for x in PROVED for a in ("--set", x)], "--json"])
    assert ok.exit_code == 0, ok.output
    data = json.loads(ok.stdout)
    assert data["followers"][0]["holds"] is True and data["followers"][0]["max_latency_frames"] >= 1
    bad = runner.invoke(app, ["certify", CASE1])
    assert bad.exit_code == 1 and "not certified" in bad.stdout
    cont = runner.invoke(app, ["certify", "scenarios/paper_fig5.toml"])
    assert cont.exit_code == 2 and "sampled" in cont.output
    chk = runner.invoke(app, ["check", CASE1, *[a for x in PROVED for a in ("--set", x)]])
    assert "certificate: proved for every follower" in chk.stdout


def test_follower_api_certified():
    from visform import Camera, Follower

    cam = Camera(616, 616, 320, 240, 640, 480)
    with pytest.raises(ValueError, match="leader_speed"):
        Follower.from_desired_pixel(cam, (320, 55), h_sign=-1, law="certified", v_max=0.5, omega_max=1.5,
                                    frame_rate_hz=50.0, latency_frames=0)
    f = Follower.from_desired_pixel(cam, (320, 55), h_sign=-1, law="certified", v_max=0.5, omega_max=1.5,
                                    frame_rate_hz=50.0, latency_frames=0,
                                    leader_speed=0.0, height_bounds=(0.25, 0.3), noise_px=0.5)
    v, w, info = f.update((330.0, 80.0), 0.0)
    assert info.certified is True and math.isfinite(v) and math.isfinite(w)
    for k, bad in enumerate([(math.nan, 1.0), (1e300, -1e300), None]):
        v, w, info = f.update(bad, 0.02 * (k + 1))
        assert math.isfinite(v) and math.isfinite(w) and abs(v) <= 0.5 and abs(w) <= 1.5
    assert f.params.law[0] == Law.CERTIFIED


def test_lag_fit_recovers_a_known_response():
    from visform.sim.identify import fit_step

    t = np.linspace(0, 0.5, 200)
    y = 0.3 * 0.95 * -np.expm1(-np.clip(t - 0.01, 0, None) / 0.04) + np.random.default_rng(0).normal(0, 1e-4, t.size)
    fit = fit_step(t, y, 0.3)
    assert fit.tau == pytest.approx(0.04, rel=0.02) and fit.gain == pytest.approx(0.95, rel=0.01)
    assert fit.dead_time == pytest.approx(0.01, abs=1e-3) and fit.rms * 0.3 < 1e-3  # rms per unit of the step
    with pytest.raises(ValueError):
        fit_step(t[:3], y[:3], 0.3)
    with pytest.raises(ValueError):
        fit_step(t, np.where(t > 0.2, np.nan, y), 0.3)
    with pytest.raises(ValueError):
        fit_step(t, y, 0.0)


def test_mujoco_plant_is_checked_against_the_declared_velocity_loop():
    """scenarios/mujoco_certified.toml: visform certify checks MuJoCo's step responses against the declared velocity
    loop beforehand, on steps identify does not fit (identify.HELD_OUT). The old first-order lag is broken by far
    (46 % of the step); the identified interval without its disturbance (V1') is left by more than the tolerance
    (the loop overshoots from a cruise, docs/certified.md section 7): refused, naming the key and the plant; with it
    (what the file declares) the plant check passes and the proof runs. (The kinematic plant, which runs a member
    of the declared model, has nothing to say either.)"""
    pytest.importorskip("mujoco")
    text = (ROOT / "scenarios" / "mujoco_certified.toml").read_text()
    line = next(x for x in text.splitlines() if x.startswith("velocity_loop ="))
    (old,) = certify(scn.loads(text.replace(line, "velocity_lag_s = [0.06, 0.008]")))
    assert not old.holds and "limits.velocity_lag_s" in old.reason and "MuJoCo" in old.reason
    calm = line.split(", disturbance")[0] + " }"
    assert "disturbance" in line and "disturbance" not in calm
    (nod,) = certify(scn.loads(text.replace(line, calm)))
    assert not nod.holds and "limits.velocity_loop" in nod.reason and "MuJoCo" in nod.reason
    (v,) = certify(scn.load("scenarios/mujoco_certified.toml"))
    assert "MuJoCo" not in v.reason and v.cells > 0, v.reason
    # with visform's kinematic plant (which follows the declared lag) the plant check has nothing to say and the
    # proof runs (it does not prove this one: with a lag the start velocity is free in its cells, and at full speed
    # the transient leaves the funnel's reach; the old grid check said "certified" here, without a proof)
    (k,) = certify(scn.load("scenarios/mujoco_certified.toml", ['measurement.source="geometric"']))
    assert "MuJoCo" not in k.reason and k.cells > 0


@pytest.mark.parametrize("tau", [0.0, 0.008, 0.05])
def test_declared_lag_averaged_over_each_sample_by_quadrature(tau):
    # what plant_check compares a measured (pose-difference) step response with: the declared lag's mean over
    # each sample; a plant that follows the declared lag exactly departs from it by nothing, not by the ~1 % a
    # midpoint value gives at tau = 8 ms
    from visform.sim.identify import PLANT_TOLERANCE, declared_mean

    dt, step = 0.004, 0.25
    t = (np.arange(100) + 0.5) * dt
    got = declared_mean(t, step, tau)
    u = (lambda s: step) if tau == 0 else (lambda s: step * -math.expm1(-s / tau))
    want = np.array([quad(u, a - 0.5 * dt, a + 0.5 * dt)[0] / dt for a in t])
    np.testing.assert_allclose(got, want, rtol=1e-9, atol=1e-12)
    if tau == 0.008:  # a fast loop: where the sample's midpoint misleads most
        midpoint = step * -np.expm1(-t / tau)
        assert np.abs(midpoint - want).max() / step > 0.3 * PLANT_TOLERANCE  # the bias the mean removes
