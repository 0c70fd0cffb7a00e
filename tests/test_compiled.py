"""The compiled sampled-data engine (sim/compiled.py) against the numpy engine, the reference."""

import numpy as np
import pytest

from conftest import ROOT
from visform import scenario as scn
from visform.sim import compiled, simulate_batch

pytestmark = pytest.mark.skipif(not compiled.HAVE_NUMBA, reason="numba not installed: only the numpy engine exists")

SC = ROOT / "scenarios"
# the leader turns at times that are not frame times: the arcs split at the profile's breakpoints
TURNING = "robots[0].velocity=[[0.0, 0.8, 0.0], [1.013, 0.8, 0.4], [2.207, 0.6, -0.3]]"

# runs that differ in seed, noise, dropouts (bursts), h, gains, transform, law (per follower too),
# lost-ball mode, limits, start: every branch of loop_step and of the detector model
RUNS = [
    [],
    ["sim.seed=1", "measurement.noise_px=0.2", "robots[3].pose=[-1.7, 0.5, 0.05]"],
    ["sim.seed=2", "controller.bandwidth=6.0", "measurement.dropout_prob=0.02", "robots[2].controller.decay=3.0"],
    ["sim.seed=3", "measurement.noise_px=1.5", "measurement.dropout_prob=0.2", "measurement.dropout_burst_frames=4",
     "controller.on_lost='coast'", "controller.max_lost_frames=2"],
    ["sim.seed=5", "robots[1].height=-0.3", "controller.k1=[0.1, 0.1]", "controller.law='paper'",
     "controller.transform='centered'", "measurement.dropout_prob=0.1", "controller.on_lost='stop'"],
    ["sim.seed=7", "robots[2].pose=[-1.0, -0.3, 0.0]", "controller.law='ibvs'", "measurement.dropout_prob=0.05"],
    ["sim.seed=9", "robots[3].controller.law='paper'", "robots[4].controller.law='ibvs'", "limits.a_max=2.0",
     "limits.alpha_max=5.0", "controller.bandwidth=9.0", "controller.drift_psd=0.1"],
    ["sim.seed=11", "controller.law='paper'", "controller.gamma=5.0", "robots[1].lambda_hat0=-10.0",
     "limits.v_max=0.8", "measurement.dropout_prob=0.3", "measurement.dropout_burst_frames=2",
     "controller.on_lost='coast'"],
]


def scenarios(*common):
    return [scn.load(SC / "paper_fig5_50hz.toml", ["duration=3.0", TURNING, *common, *r]) for r in RUNS]


@pytest.mark.parametrize("common", [[], ["sim.latency_frames=0", "measurement.quantize=false"],
                                    ["sim.latency_frames=2", "sim.output_rate_hz=47.0"]])
def test_the_compiled_engine_gives_the_numpy_engines_metrics(common):
    scns = scenarios(*common)
    ref = [r.metrics()["followers"] for r in simulate_batch(scns)]
    got = compiled.follower_metrics(scns, [np.random.default_rng(s.spec.sim.seed) for s in scns])
    lost = clamped = saturated = strict = 0
    for r, g in zip(ref, got):
        assert r.keys() == g.keys()
        for name in r:
            assert r[name].keys() == g[name].keys()
            # The engines differ in the last bits of exp/log/sin (numpy's SIMD versions vs libm) and in the
            # order of sums. A follower that keeps its funnel agrees to 1e-9. One that leaves it is in a
            # regime that multiplies such differences (the paper's law at its funnel's edge has
            # J ~ 1 / XI_MARGIN = 1e9; FOV losses and dropouts switch modes): there, to 1e-6.
            kept = r[name]["max_funnel_ratio"] < 1 and not r[name]["funnel_clamped_frames"]
            tol = 1e-9 if kept else 1e-6
            strict += kept
            for k, want in r[name].items():
                have = g[name][k]
                if isinstance(want, (str, bool, type(None))) or isinstance(want, int):
                    assert have == want, (name, k)
                else:
                    np.testing.assert_allclose(have, want, rtol=tol, atol=tol, err_msg=f"{name} {k}")
            lost += r[name]["lost_frames"]
            clamped += r[name]["funnel_clamped_frames"]
            saturated += r[name]["saturated_fraction"] > 0
    assert lost and clamped and saturated  # the edges were exercised
    assert strict >= 6
    assert {m["law"] for r in ref for m in r.values()} == {"paper", "sampled", "ibvs"}


def test_start_poses_replace_the_scenarios_and_one_scenario_runs_many_starts():
    s = scn.load(SC / "paper_fig5_50hz.toml", ["duration=1.0"])
    rng = np.random.default_rng(0)
    poses = s.poses0 + rng.uniform(-0.03, 0.03, (3,) + s.poses0.shape)
    moved = [scn.load(SC / "paper_fig5_50hz.toml",
                      ["duration=1.0"] + [f"robots[{i}].pose={list(map(float, p[i]))}" for i in range(len(p))])
             for p in poses]
    ref = [r.metrics()["followers"] for r in simulate_batch(moved, rngs=[np.random.default_rng(i) for i in range(3)])]
    got = compiled.follower_metrics([s] * 3, [np.random.default_rng(i) for i in range(3)], poses0=poses)
    for r, g in zip(ref, got):
        for name in r:
            np.testing.assert_allclose(g[name]["max_funnel_ratio"], r[name]["max_funnel_ratio"], rtol=1e-9)
            np.testing.assert_allclose(g[name]["steady_state_error_px"], r[name]["steady_state_error_px"], rtol=1e-9)
    assert got[0] != got[1]


def test_the_compiled_engine_refuses_what_it_does_not_run():
    s = scn.load(SC / "paper_fig5_50hz.toml", ["duration=0.5"])
    with pytest.raises(ValueError, match="share"):
        compiled.follower_metrics([s, scn.load(SC / "paper_fig5_50hz.toml", ["duration=0.4"])],
                                  [np.random.default_rng(0)] * 2)
    with pytest.raises(ValueError, match="geometric"):
        compiled.follower_metrics([scn.load(SC / "paper_fig5_50hz.toml", ["measurement.source='rendered'"])],
                                  [np.random.default_rng(0)])
