"""Sampled-data mode and the per-frame controller: convergence to continuous time, edges, the pinned rows."""

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from paths import ROOT
from visform import Camera
from visform import scenario as scn
from visform.control import Follower
from visform.control.loop import LAWS, initial_state, loop_step, make_loop_params
from visform.control.ppc import make_params
from visform.sim import simulate

SC = ROOT / "scenarios"
CAM = Camera(616.0, 616.0, 320.0, 240.0, 640, 480)


def run(name, *sets):
    return simulate(scn.load(SC / f"{name}.toml", list(sets))).metrics()["followers"]


def test_sampled_mode_converges_to_continuous_as_the_frame_rate_grows():
    # The paper's law, exact measurements, no latency, first 1.5 s of Fig. 5 (before the loop gets
    # too stiff for a 1 kHz zero-order hold: docs/sampled.md). The gap shrinks like 1/rate.
    s = scn.load(SC / "paper_fig5.toml", ["duration=1.5"])
    cont = simulate(s)
    gaps = []
    for hz in (100, 300, 1000):
        r = simulate(scn.load(SC / "paper_fig5.toml", ["duration=1.5", "sim.mode='sampled'", f"sim.frame_rate_hz={hz}"]))
        gaps.append(np.abs((r.s - cont.s) * CAM.focal).max())
    assert gaps[0] > 2.5 * gaps[1] > 2.5 * 2.5 * gaps[2]
    assert gaps[2] < 0.15  # px, at 1 kHz


def make_loop(law, n, rng, **kw):
    h = rng.choice([-1, 1], n) * rng.uniform(0.1, 0.9, n)
    s_star = np.column_stack([rng.uniform(-0.45, 0.45, n), np.sign(h) * rng.uniform(0.05, 0.35, n)])
    ppc = make_params(s_star, CAM.fov(), k1=[0.05, 0.08], k2=[0.005, 0.002], gamma=0.5, rho_inf=5 / CAM.focal,
                      decay=2.0, height_bounds=[0.05, 1.0], h_sign=np.sign(h))
    return make_loop_params(ppc, CAM.focal, frame_period=0.02, law=law, lam_true=1 / h, **kw)


wild = st.one_of(st.floats(allow_nan=True, allow_infinity=True), st.sampled_from([0.0, -0.0, 1e300, -1e300, 1e-300]))


@settings(max_examples=150, deadline=None)
@given(law=st.sampled_from(LAWS), z=st.lists(wild, min_size=2, max_size=2), t=wild, steps=st.integers(1, 4),
       prev=st.lists(wild, min_size=2, max_size=2), on_lost=st.sampled_from(["stop", "hold", "coast"]))
def test_commands_are_finite_and_inside_the_limits_whatever_the_loop_is_fed(law, z, t, steps, prev, on_lost):
    rng = np.random.default_rng(0)
    P = make_loop(law, 1, rng, v_max=0.5, omega_max=1.5, a_max=2.0, alpha_max=6.0, latency_frames=1,
                  on_lost=on_lost)
    state = initial_state(P)
    state["cmd"] = np.clip(np.nan_to_num(np.array([prev])), -0.5, 0.5)
    for k in range(steps):
        cmd, state, info = loop_step(P, state, np.array([z]), np.array([t]))
        assert np.isfinite(cmd).all()
        assert abs(cmd[0, 0]) <= 0.5 and abs(cmd[0, 1]) <= 1.5


@pytest.mark.parametrize("law", LAWS)
def test_a_large_random_batch_gives_finite_commands_inside_the_limits(law):
    # 10^5 random measurements, times and states in one batch (10^6 in `make bench`)
    rng = np.random.default_rng(11)
    n = 100_000
    P = make_loop(law, n, rng, v_max=0.5, omega_max=1.5, latency_frames=1)
    state = initial_state(P)
    kinds = rng.integers(0, 6, n)
    z = rng.uniform(-0.6, 0.6, (n, 2))
    z[kinds == 0] = np.nan
    z[kinds == 1] = np.inf
    z[kinds == 2] *= 1e200
    z[kinds == 3, 1] = 0.0  # q = 0: G singular
    z[kinds == 4] = P.s_star[kinds == 4] + rng.normal(0, 0.05, (np.sum(kinds == 4), 2))  # often outside the funnel
    t = rng.choice([0.0, 0.5, 5.0, 1e9, np.nan, -3.0], n)
    for _ in range(3):
        cmd, state, info = loop_step(P, state, z, t)
        assert np.isfinite(cmd).all()
        assert (np.abs(cmd[:, 0]) <= 0.5).all() and (np.abs(cmd[:, 1]) <= 1.5).all()
    assert not info.valid[kinds <= 1].any()


def frames(ctrl, zs, t0=0.0, T=0.02):
    out = []
    for k, z in enumerate(zs):
        v, w, info = ctrl.update(z, t0 + k * T, normalized=True)
        out.append((v, w, info))
    return out


@pytest.mark.parametrize("law", ["paper", "sampled"])
def test_lost_ball_stop_hold_coast_and_reacquisition(law):
    s_star = np.array([0.25, -0.3375])
    z = s_star + np.array([0.05, 0.02])
    kw = dict(h_sign=-1, law=law, frame_rate_hz=50.0, latency_frames=0, max_lost_frames=3, v_max=5.0, omega_max=5.0)
    seen = [z] * 5
    res = {}
    for mode in ("stop", "hold", "coast"):
        ctrl = Follower.from_desired_feature(CAM, s_star, on_lost=mode, **kw)
        res[mode] = frames(ctrl, seen + [None] * 5 + [z, z])
    last = res["hold"][4][:2]
    assert last != (0.0, 0.0)
    for k in range(5, 8):  # within max_lost_frames
        assert res["stop"][k][:2] == (0.0, 0.0)
        assert res["hold"][k][:2] == last
        assert res["coast"][k][:2] != (0.0, 0.0) and not res["coast"][k][2].valid
    for mode in res:  # past max_lost_frames: stop
        assert res[mode][8][:2] == (0.0, 0.0) and res[mode][9][2].lost == 5
    for mode in res:  # re-acquired
        assert res[mode][10][2].valid and res[mode][10][2].lost == 0 and res[mode][11][:2] != (0.0, 0.0)


def test_non_finite_and_out_of_image_measurements_count_as_lost():
    ctrl = Follower.from_desired_feature(CAM, [0.25, -0.3375], h_sign=-1, law="sampled", on_lost="stop", v_max=5.0,
                                         omega_max=5.0, frame_rate_hz=50.0, latency_frames=0)
    for k, z in enumerate(([np.nan, 0.1], [np.inf, -0.2], [0.9, -0.3], [0.2, -0.5])):
        v, w, info = ctrl.update(z, 0.1 + 0.02 * k, normalized=True)
        assert not info.valid and (v, w) == (0.0, 0.0)
    assert info.lost == 4


def test_limits_hold_in_the_simulated_loop_and_acceleration_is_rate_limited():
    r = simulate(scn.load(SC / "paper_fig5_50hz.toml", ["duration=2.0", "limits.a_max=4.0", "limits.alpha_max=8.0",
                                                         "controller.law='paper'"]))
    fol = r.formation.followers
    assert np.abs(r.v[:, fol]).max() <= 3.0 + 1e-12 and np.abs(r.omega[:, fol]).max() <= 3.0 + 1e-12
    # commands change once per frame (every second output sample): at most a_max T
    dv = np.abs(np.diff(r.v[::2, fol], axis=0))
    assert dv.max() <= 4.0 * 0.02 + 1e-9


def test_same_seed_same_numbers_other_seed_other_numbers():
    a = simulate(scn.load(SC / "paper_case1_50hz.toml", ["duration=3.0"])).to_csv()
    b = simulate(scn.load(SC / "paper_case1_50hz.toml", ["duration=3.0"])).to_csv()
    c = simulate(scn.load(SC / "paper_case1_50hz.toml", ["duration=3.0", "sim.seed=1"])).to_csv()
    assert a == b and a != c


# ---- the pinned rows of docs/sampled.md ----

ROWS = {
    "case1_50hz": ("paper_case1_50hz", []),
    "case2_50hz": ("paper_case2_50hz", []),
    "case2_50hz_dropout": ("paper_case2_50hz", ["measurement.dropout_prob=0.05", "measurement.dropout_burst_frames=3"]),
    "fig5_30hz": ("paper_fig5_30hz", []),
    "fig5_50hz": ("paper_fig5_50hz", []),
}


@pytest.mark.parametrize("row", list(ROWS))
def test_the_sampled_law_keeps_its_funnel_and_the_image(row):
    name, sets = ROWS[row]
    m = run(name, *sets, "controller.law='sampled'")
    for f, fm in m.items():
        assert fm["max_funnel_ratio"] < 1, (f, fm["max_funnel_ratio"])
        assert not fm["fov_violated"], f
        # steady state within rho_inf_px (5, 10, 15 px) of the paper's hardware results at least
        assert fm["steady_state_error_px"] < 2.0, f
    if "dropout" in row:
        frames = 60.0 * 50
        lost = np.mean([fm["lost_frames"] for fm in m.values()]) / frames
        assert 0.03 < lost < 0.07  # 5 % of the frames lost in the long run


def test_the_paper_law_leaves_its_funnel_at_30hz():
    # Regression test of the finding (docs/errata.md section 8, docs/sampled.md): not to be 'fixed' away silently.
    m = run("paper_fig5_30hz", "controller.law='paper'")
    assert max(fm["max_funnel_ratio"] for fm in m.values()) > 1.5


def test_the_batched_engine_reproduces_the_scalar_runs():
    # four runs of Fig. 5 at 50 Hz that differ in seed, noise, dropouts, h, gains, law and start
    from visform.sim import simulate_batch

    sets = [
        [],
        ["sim.seed=3", "measurement.noise_px=1.0", "measurement.dropout_prob=0.1", "measurement.dropout_burst_frames=3"],
        ["sim.seed=5", "robots[1].height=-0.3", "controller.k1=[0.1, 0.1]", "controller.law='paper'"],
        ["sim.seed=7", "robots[2].pose=[-1.0, -0.3, 0.0]", "controller.law='ibvs'", "measurement.dropout_prob=0.05"],
    ]
    scns = [scn.load(SC / "paper_fig5_50hz.toml", ["duration=2.0"] + s) for s in sets]
    batch = simulate_batch(scns)
    for s, b in zip(scns, batch):
        one = simulate(s)
        np.testing.assert_allclose(b.poses, one.poses, rtol=0, atol=1e-9)
        np.testing.assert_allclose(b.lam_hat, one.lam_hat, rtol=0, atol=1e-9)
        assert b.metrics()["followers"]["R4"]["lost_frames"] == one.metrics()["followers"]["R4"]["lost_frames"]


@pytest.mark.parametrize("case, paper_px", [(1, 8.0), (2, 14.0)])
def test_the_papers_hardware_cases_with_the_limits_that_reproduce_them(case, paper_px):
    # docs/sampled.md, section 6: the omega channel's small-signal gain g = k1 + k2 J^2, J = (C_hi + C_lo) /
    # (C_lo C_hi rho) at e = 0 on the funnel's floor rho = rho_inf / max C, written out here from (17)-(22)
    s = scn.load(SC / f"paper_case{case}_hw.toml")
    c = s.spec.controller
    p_star = s.formation.params.s_star[0, 0]
    C_lo, C_hi = p_star + 320 / 616, 320 / 616 - p_star
    rho = c.rho_inf_px / 616 / max(C_lo, C_hi)
    J = (C_hi + C_lo) / (C_lo * C_hi * rho)
    g = c.k1[0] + c.k2[0] * J**2
    assert g / s.spec.sim.frame_rate_hz > 5  # g T = 7.0 (case 1), 7.7 (case 2): linearly unstable at 50 Hz
    for seed in range(3):
        m = simulate(scn.load(SC / f"paper_case{case}_hw.toml", [f"sim.seed={seed}"])).metrics()["followers"]["follower"]
        assert not m["fov_violated"] and m["max_funnel_ratio"] < 1, m  # the saturated relay stays inside
        assert m["steady_state_error_px"] < paper_px  # the paper's hardware: about 8 px and 14 px
        assert m["saturated_fraction"] > 0.8  # chatter: the commands sit on their limits
    wide = simulate(scn.load(SC / f"paper_case{case}_hw.toml", ["limits.omega_max=1.5", "limits.v_max=0.5",
                                                                 "limits.a_max=1e9", "limits.alpha_max=1e9"]))
    assert wide.metrics()["followers"]["follower"]["max_funnel_ratio"] > 2  # the limits the *_50hz files use
