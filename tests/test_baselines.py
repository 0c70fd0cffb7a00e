"""The literature's sampled-data baselines (control/baselines.py, docs/baselines.md): funnel_sd and cbf.

The reference commands are transcribed here from the papers' formulas with the math module and
numpy's 2x2 solve (not the kernels); the closed-loop checks assert what the papers guarantee
(the ball in the image) and record the rest (funnel ratios, steady errors) in docs/baselines.md.
"""

import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from paths import ROOT
from test_sampled import CAM, make_loop, wild
from visform import scenario as scn
from visform.control.loop import LAWS, initial_state, loop_step, make_loop_params
from visform.control.records import OnLost, names
from visform.sim import batch, simulate

SC = ROOT / "scenarios"


class WithLaw:
    """A loaded scenario whose followers run ``law`` (scenario.py's ``controller.law`` does not list the
    baselines yet): the same object otherwise, its ``loop_params`` rebuilt with the law and keywords."""

    def __init__(self, s, law, **kw):
        self._s, self._law, self._kw = s, law, kw

    def __getattr__(self, k):
        return getattr(self._s, k)

    def loop_params(self):
        P = self._s.loop_params()
        fm, sp = self._s.formation, self._s.spec
        return make_loop_params(P, fm.camera.focal, frame_period=1 / sp.sim.frame_rate_hz, law=self._law,
                                lam_hat0=P.lam_hat0, lam_true=P.lam_ibvs,
                                on_lost=np.array(names(OnLost))[P.on_lost], max_lost_frames=P.max_lost,
                                v_max=sp.limits.v_max, omega_max=sp.limits.omega_max, a_max=sp.limits.a_max,
                                alpha_max=sp.limits.alpha_max, latency_frames=sp.sim.latency_frames,
                                ibvs_gain=P.ibvs_gain, **self._kw)


def load(name, law, *sets, **kw):
    return WithLaw(scn.load(SC / f"{name}.toml", ["controller.law='ibvs'", *sets]), law, **kw)


def g_inv(p, q, r):
    """[a, b] = G(s)^-1 r, G = [[pq, 1 + p^2], [q^2, pq]] (14)/(23), by numpy's solve."""
    return np.linalg.solve(np.array([[p * q, 1 + p * p], [q * q, p * q]]), np.asarray(r, float))


def paper_funnel(P, t):
    """(16)-(19) with (17): rho = (1 - rho_inf/max C) e^{-l t} + rho_inf/max C, bounds -C_lo rho, C_hi rho;
    the horizon side of q (upper for h < 0) limited to |q*| - m (docs/errata.md 7)."""
    lo, hi = [], []
    for c in range(2):
        floor = P.rho_inf[c] / max(P.C_lo[c], P.C_hi[c])
        rho = (1 - floor) * math.exp(-P.decay[c] * t) + floor
        lo.append(-P.C_lo[c] * rho)
        hi.append(P.C_hi[c] * rho)
    if P.h_sign < 0:
        hi[1] = min(hi[1], P.hor_bound)
    else:
        lo[1] = max(lo[1], -P.hor_bound)
    return lo, hi


def one_follower(law, rng, **kw):
    P = make_loop(law, 1, rng, latency_frames=0, **kw)
    return P


def first_command(P, z, t):
    cmd, _, info = loop_step(P, initial_state(P), np.array([z]), np.array([t]))
    return info.cmd_raw[0], info


@pytest.mark.parametrize("seed", range(40))
def test_funnel_sd_is_the_papers_sample_and_hold_law(seed):
    # Lanza et al. (arXiv 2303.00523), relative degree one, per coordinate: w = e / psi on the funnel side
    # of e; |w| >= lambda: r = -beta e/|e| held over the sample; else the nominal -k e limited to beta;
    # then [lam_c v, omega] = G^-1 r with lam_c = sgn(h)/h_min
    rng = np.random.default_rng(seed)
    P = one_follower("funnel_sd", rng, sd_threshold=rng.uniform(0.2, 0.9), sd_beta=rng.uniform(0.01, 1.0, 2),
                     ibvs_gain=rng.uniform(0.5, 5.0))
    t = rng.uniform(0, 5)
    lo, hi = paper_funnel(P[0], t)
    z = P.s_star[0] + rng.uniform(0.9 * np.array(lo), 0.9 * np.array(hi)) * rng.choice([0.3, 1.0, 1.5])
    z[1] = np.sign(P.h_sign[0]) * max(abs(z[1]), 0.02)
    z = P.s_star[0] + np.clip(z - P.s_star[0], -0.999 * P.C_lo[0], 0.999 * P.C_hi[0])  # the law runs in the image
    r = []
    for c in range(2):
        e = z[c] - P.s_star[0][c]
        psi = hi[c] if e >= 0 else -lo[c]
        beta = P.sd_beta[0][c]
        r.append(-beta * math.copysign(1, e) if abs(e / psi) >= P.sd_threshold[0]
                 else min(max(-P.ibvs_gain[0] * e, -beta), beta))
    a, b = g_inv(z[0], z[1], r)
    got, info = first_command(P, z, t)
    np.testing.assert_allclose(got, [a / (P.h_sign[0] * P.lam_hi[0]), b], rtol=1e-9, atol=1e-12)
    e = z - P.s_star[0]
    assert info.clamped[0] == bool(((e <= lo) | (e >= hi)).any())


@pytest.mark.parametrize("seed", range(40))
def test_cbf_is_the_closed_form_of_the_sampled_data_cbf_qp(seed):
    # Breeden, Garg, Panagou (L-CSS 2022): b' >= -alpha b over the whole sample; barriers b = C_hi - e, e + C_lo,
    # e' = r + d, |d| <= D; a barrier falls at most (R + D) (1 + L) T until the next command acts, R the reach of
    # the follower's own motion |G_i1| |lam| v_max + |G_i2| omega_max; QP min |r - r_ibvs|^2 over the box
    rng = np.random.default_rng(100 + seed)
    L = int(rng.integers(0, 3))
    P = make_loop("cbf", 1, rng, latency_frames=L, cbf_alpha=rng.uniform(0.5, 20), drift_bound=rng.uniform(0, 0.2, 2),
                  v_max=rng.uniform(0.2, 2), omega_max=rng.uniform(0.3, 3), ibvs_gain=rng.uniform(0.5, 5))
    p0 = P[0]
    z = p0.s_star + rng.uniform(-p0.C_lo, p0.C_hi) * 0.999
    z[1] = np.sign(p0.h_sign) * max(abs(z[1]), 0.02)
    z = p0.s_star + np.clip(z - p0.s_star, -0.999 * p0.C_lo, 0.999 * p0.C_hi)
    p, q = z
    G = np.array([[p * q, 1 + p * p], [q * q, p * q]])
    R = np.abs(G[:, 0]) * abs(p0.lam_ibvs) * p0.v_max + np.abs(G[:, 1]) * p0.omega_max
    e = z - p0.s_star
    nu = (R + p0.drift_bound) * (1 + L) * p0.frame_period
    up = p0.cbf_alpha * (p0.C_hi - e - nu) - p0.drift_bound
    low = -(p0.cbf_alpha * (e + p0.C_lo - nu) - p0.drift_bound)
    r = np.where(low > up, (low + up) / 2, np.clip(-p0.ibvs_gain * e, low, up))
    a, b = g_inv(p, q, r)
    st = initial_state(P)
    _, _, info = loop_step(P, st, np.array([z]), np.array([0.3]))
    np.testing.assert_allclose(info.cmd_raw[0], [a / p0.lam_ibvs, b], rtol=1e-9, atol=1e-12)


def test_cbf_is_ibvs_where_no_barrier_is_near():
    rng = np.random.default_rng(7)
    P = make_loop("cbf", 200, rng, v_max=0.5, omega_max=1.5)
    z = P.s_star + rng.normal(0, 2 / CAM.focal, (200, 2))  # within a few px of s*, far from the edges
    cmd, _, info = loop_step(P, initial_state(P), z, 0.5)
    Pi = P.copy()
    Pi.law = LAWS.index("ibvs")
    ref, _, _ = loop_step(Pi, initial_state(Pi), z, 0.5)
    assert not info.clamped.any()
    np.testing.assert_array_equal(cmd, ref)


@settings(max_examples=150, deadline=None)
@given(law=st.sampled_from(["funnel_sd", "cbf"]), z=st.lists(wild, min_size=2, max_size=2), t=wild,
       steps=st.integers(1, 4), prev=st.lists(wild, min_size=2, max_size=2),
       on_lost=st.sampled_from(["stop", "hold", "coast"]))
def test_baseline_commands_are_finite_and_inside_the_limits_whatever_they_are_fed(law, z, t, steps, prev, on_lost):
    P = make_loop(law, 1, np.random.default_rng(0), v_max=0.5, omega_max=1.5, a_max=2.0, alpha_max=6.0,
                  latency_frames=1, on_lost=on_lost)
    state = initial_state(P)
    state["cmd"] = np.clip(np.nan_to_num(np.array([prev])), -0.5, 0.5)
    for _ in range(steps):
        cmd, state, _ = loop_step(P, state, np.array([z]), np.array([t]))
        assert np.isfinite(cmd).all()
        assert abs(cmd[0, 0]) <= 0.5 and abs(cmd[0, 1]) <= 1.5


@pytest.mark.parametrize("law", ["funnel_sd", "cbf"])
def test_a_large_random_batch_of_baselines_gives_finite_commands_inside_the_limits(law):
    rng = np.random.default_rng(3)
    n = 20_000
    P = make_loop(law, n, rng, v_max=0.5, omega_max=1.5, latency_frames=1)
    z = rng.uniform(-0.6, 0.6, (n, 2))
    z[::5, 1] = 0.0  # q = 0: G singular
    z[1::5] *= 1e200
    cmd, _, _ = loop_step(P, initial_state(P), z, rng.choice([0.0, 0.5, 1e9, np.nan], n))
    assert np.isfinite(cmd).all() and (np.abs(cmd[:, 0]) <= 0.5).all() and (np.abs(cmd[:, 1]) <= 1.5).all()


def test_bad_baseline_parameters_are_refused_by_name():
    rng = np.random.default_rng(0)
    for kw, field in [({"sd_threshold": 1.0}, "sd_threshold"), ({"sd_beta": [0.1, -1.0]}, "sd_beta"),
                      ({"cbf_alpha": 0.0}, "cbf_alpha"), ({"drift_bound": np.nan}, "drift_bound")]:
        with pytest.raises(ValueError, match=field):
            make_loop("funnel_sd", 2, rng, **kw)
    with pytest.raises(ValueError, match="lam_true"):
        make_loop_params(make_loop("paper", 1, rng), CAM.focal, frame_period=0.02, law="cbf")


# Measured in docs/baselines.md; asserted: what the papers guarantee. The CBF keeps the ball in the image
# (its forward invariance); funnel_sd's funnel guarantee needs its feasibility condition
# (beta lam_lo/lam_hi > drift + |psi'|), which fails on these scenarios (docs/baselines.md 1): its
# funnel ratio is a finding, not asserted; the ball stays in view there too.
@pytest.mark.parametrize("name", ["paper_case2_50hz", "paper_fig5_50hz"])
@pytest.mark.parametrize("law", ["funnel_sd", "cbf"])
def test_the_baselines_keep_the_ball_in_view_on_the_papers_cases(name, law):
    m = simulate(load(name, law)).metrics()["followers"]
    for f, fm in m.items():
        assert fm["law"] == law
        assert not fm["fov_violated"], (f, fm)
        # never lost but for the first `latency` frames, before the first measurement arrives
        assert fm["lost_frames"] <= scn.load(SC / f"{name}.toml").spec.sim.latency_frames, (f, fm)
        assert np.isfinite(fm["steady_state_error_px"])


def test_the_sweep_engine_gives_the_recorded_runs_metrics_for_the_baselines_exactly():
    sets = ["duration=3.0", "sim.seed=4", "measurement.dropout_prob=0.05", "limits.a_max=3.0"]
    laws = [["funnel_sd"] * 4, ["cbf"] * 4, ["funnel_sd", "cbf", "ibvs", "paper"]]
    scns = [load("paper_fig5_50hz", np.array(lw), *sets, drift_bound=0.01) for lw in laws]
    ref = [simulate(s).metrics()["followers"] for s in scns]
    got = batch.follower_metrics(scns, [np.random.default_rng(s.spec.sim.seed) for s in scns])
    for r, g in zip(ref, got):
        assert r.keys() == g.keys()
        for name in r:
            assert r[name].keys() == g[name].keys()
            for k in r[name]:
                a, b = r[name][k], g[name][k]
                assert a == b or (a != a and b != b), (name, k, a, b)
    assert {m["law"] for r in ref for m in r.values()} == {"funnel_sd", "cbf", "ibvs", "paper"}


FEASIBLE = ["robots[0].velocity=[0.0, 0.0]", "controller.height_bounds=[0.25, 0.3]", "controller.rho_inf_px=40",
            "controller.decay=0.05", "measurement.quantize=false", "sim.latency_frames=0", "measurement.noise_px=0.1"]


def test_funnel_sd_conditions_by_hand():
    from visform.control.baselines import funnel_sd_conditions

    P = load("paper_case2_50hz", "funnel_sd", drift_bound=[0.01, 0.02]).loop_params()[0]
    need, allow = funnel_sd_conditions(P)
    for c in range(2):
        floor = P.rho_inf[c] / max(P.C_lo[c], P.C_hi[c])
        psi_dot0 = P.decay[c] * (1 - floor) * max(P.C_lo[c], P.C_hi[c])  # |psi'| at t = 0, where it is largest
        psi_min = min(min(P.C_lo[c], P.C_hi[c]) * floor, P.hor_bound if c == 1 else np.inf)  # horizon side absolute
        assert need[c] == pytest.approx((P.drift_bound[c] + psi_dot0) * P.lam_hi / P.lam_lo)
        assert allow[c] == pytest.approx((1 - P.sd_threshold) * psi_min / (2 * 0.02) - P.drift_bound[c])


@pytest.mark.parametrize("name", ["paper_case2_50hz", "paper_fig5_50hz"])
def test_funnel_sd_is_infeasible_on_the_papers_cases(name):
    # why it leaves its funnel there (docs/baselines.md): no beta satisfies both conditions
    from visform.control.baselines import funnel_sd_conditions

    need, allow = funnel_sd_conditions(load(name, "funnel_sd").loop_params())
    assert (need > allow).any(axis=-1).all()


def test_funnel_sd_keeps_its_funnel_where_its_conditions_hold():
    # the paper's guarantee: beta_needed <= beta <= beta_allowed gives e inside the funnel at all times
    from visform.control.baselines import funnel_sd_conditions

    s = load("paper_case2_50hz", "funnel_sd", *FEASIBLE)
    P = s.loop_params()
    need, allow = funnel_sd_conditions(P)
    assert (need <= P.sd_beta).all() and (P.sd_beta <= allow + 1e-15).all()
    for f, fm in simulate(s).metrics()["followers"].items():
        assert fm["max_funnel_ratio"] < 1, (f, fm)
        assert not fm["fov_violated"]


@pytest.mark.parametrize("turn", ["[0.4, 1.0]", "[0.5, -1.2]"])
def test_the_cbf_keeps_the_ball_in_view_where_ibvs_loses_it(turn):
    # a leader turning faster than IBVS follows: IBVS loses the ball; the CBF with the leader's image
    # drift declared (drift_bound) keeps it, at the cost of its error (its barrier is the image, not a funnel)
    sets = ["duration=20", f"robots[0].velocity={turn}"]
    ibvs = simulate(scn.load(SC / "paper_case2_50hz.toml", ["controller.law='ibvs'", *sets])).metrics()["followers"]
    cbf = simulate(load("paper_case2_50hz", "cbf", *sets, drift_bound=0.3)).metrics()["followers"]
    assert ibvs["follower"]["fov_violated"] and ibvs["follower"]["lost_frames"] > 100
    assert not cbf["follower"]["fov_violated"] and cbf["follower"]["lost_frames"] <= 1
    assert cbf["follower"]["funnel_clamped_frames"] > 100  # the filter was what kept it
