"""The MuJoCo plant as a plant of the frame loop (issue 21, item 3): its physics keeps the schedule's time, one
``mj_step`` call per piece is the same physics as step by step, with the geometric source it agrees with the
kinematic plant where the physics should (a static leader, 0.3 m/s), and a sweep on it is its runs."""

from __future__ import annotations

import os

os.environ.setdefault("MUJOCO_GL", "egl")  # offscreen, before mujoco is imported (Mesa's software EGL)

import numpy as np  # noqa: E402
import pytest  # noqa: E402

from paths import ROOT  # noqa: E402
from visform import scenario as scn  # noqa: E402
from visform.sim import simulate  # noqa: E402
from visform.vision.scene import segment_may_enter_cone  # noqa: E402

CASE1 = ROOT / "scenarios" / "paper_case1_hw.toml"  # a static leader, 50 Hz, limits 0.3 m/s and 0.3 rad/s


def _plant(s: scn.Scenario):
    pytest.importorskip("mujoco", reason="the mujoco extra (installed by make test)")
    from visform.sim.mujoco_plant import MujocoPlant

    return MujocoPlant(s.formation, s.poses0, 0.04)


def test_physics_keeps_the_time_held(seed=None):
    """Pieces of any length (30 Hz frames cut at 100 Hz outputs give 3.3 ms ones): MuJoCo's time stays within half a
    step of the time held, however many pieces (rounding each piece to whole steps drifts by up to 0.7 ms a piece)."""
    from visform.sim.mujoco_plant import TIMESTEP

    seed = np.random.SeedSequence().entropy if seed is None else seed
    rng = np.random.default_rng(seed)
    plant = _plant(scn.load(CASE1))
    held = 0.0
    for dt in rng.choice([1 / 300, 1 / 150, 0.01, 0.0011, 0.0], 400):
        plant.advance(np.array([[0.0, 0.0], [0.1, 0.1]]), float(dt))
        held += float(dt)
        assert abs(plant.data.time - held) <= 0.5 * TIMESTEP + 1e-9, f"seed {seed}"


def test_one_call_per_piece_is_the_stepped_physics():
    """advance(u, 0.1) (one mj_step call of 50 steps) and ten advance(u, 0.01): the same state, bit for bit; the
    poses returned before an advance keep their values (the plant reads new arrays)."""
    s = scn.load(CASE1)
    a, b = _plant(s), _plant(s)
    u = np.array([[0.0, 0.0], [0.25, -0.2]])
    before = a.poses()
    kept = before.copy()
    a.advance(u, 0.1)
    for _ in range(10):
        b.advance(u, 0.01)
    np.testing.assert_array_equal(a.data.qpos, b.data.qpos)
    np.testing.assert_array_equal(a.poses(), b.poses())
    np.testing.assert_array_equal(before, kept)
    assert np.abs(a.poses()[1] - kept[1]).max() > 0.005  # it moved


def test_mujoco_with_the_geometric_source_agrees_with_the_kinematic_plant():
    """paper_case1_hw for 6 s, the paper's law, on MuJoCo's physics measured by the detector model and on the exact
    unicycle: the wheels' velocity loop (a lag of about 60 ms in v, a steady gain of 0.93-0.97) moves the follower
    behind the kinematic one by at most v_max x 0.1 s = 3 cm (plus the chassis' rocking), the formation ends within
    2 cm and 0.02 rad, the funnel ratio within 0.05."""
    pytest.importorskip("mujoco", reason="the mujoco extra (installed by make test)")
    sets = ["duration=6.0", "sim.output_rate_hz=50.0"]
    kin = simulate(scn.load(CASE1, sets))
    mj = simulate(scn.load(CASE1, [*sets, "sim.plant='mujoco'"]))
    assert mj.info["plant"] == "mujoco" and mj.info["source"] == "geometric"
    d = np.abs(mj.poses - kin.poses)
    assert 0.0 < d[..., :2].max() < 0.05 and d[..., 2].max() < 0.05
    assert d[-1, :, :2].max() < 0.02 and d[-1, :, 2].max() < 0.02
    rk = kin.metrics()["followers"]["follower"]["max_funnel_ratio"]
    rm = mj.metrics()["followers"]["follower"]["max_funnel_ratio"]
    assert abs(rk - rm) < 0.05 and rm < 1


def test_a_mujoco_sweep_is_its_runs(tmp_path):
    """A sweep on the MuJoCo plant (geometric source, the recorded engine): the same rows in one chunk or two, and
    each row is ``visform run`` of the row's scenario (its seed and spawn_key in it)."""
    pytest.importorskip("mujoco", reason="the mujoco extra (installed by make test)")
    pytest.importorskip("pyarrow", reason="the sweep extra (installed by make test)")
    from visform import sweep as sw

    base = CASE1.read_text().replace('mode = "sampled"', 'mode = "sampled"\nplant = "mujoco"')
    base = base.replace("duration = 30.0", "duration = 1.5")
    (tmp_path / "base.toml").write_text(base)
    (tmp_path / "sweep.toml").write_text(
        'name = "mj"\nbase = "base.toml"\nruns = 2\nseed = 5\n[grid]\n"controller.law" = ["sampled", "certified"]\n'
        '[random]\n"robots[1].pose" = { perturb = [0.05, 0.05, 0.03] }\n"measurement.noise_px" = { uniform = [0.2, 0.8] }\n')
    spec = sw.load_sweep(tmp_path / "sweep.toml")
    whole = sw.run_chunk(spec, 0, 4, parallel=False)
    parts = [sw.run_chunk(spec, a, b, parallel=False) for a, b in ((0, 1), (1, 4))]
    assert set(whole["engine"]) == {"recorded"} and set(whole["status"]) == {"ok"}
    for k, col in whole.items():
        assert col == parts[0][k] + parts[1][k], k
    for i in range(4):
        s, _ = sw.run_scenario(spec, i)
        m = simulate(s).metrics()["followers"]["follower"]
        assert s.spec.sim.plant == "mujoco"
        assert whole["max_funnel_ratio"][i] == m["max_funnel_ratio"]
        assert whole["steady_state_error_px"][i] == m["steady_state_error_px"]


def test_segment_cone_test_is_conservative(seed=None):
    """segment_may_enter_cone against an adversary: random cylinders and cones, and for every 'cannot enter' the
    point of the cylinder nearest the cone's axis in angle, searched over the segment and around it: never inside."""
    seed = np.random.SeedSequence().entropy if seed is None else seed
    rng = np.random.default_rng(seed)
    rejected = 0
    for _ in range(300):
        w = rng.normal(size=3)
        w /= np.linalg.norm(w)
        alpha = rng.uniform(0.005, 0.4)
        A = rng.normal(size=3) * rng.uniform(0.2, 3.0)
        B = A + rng.normal(size=3) * rng.uniform(0.0, 1.0)
        r = rng.uniform(0.0, 0.1)
        if segment_may_enter_cone(A, B, r, w, alpha):
            continue
        rejected += 1
        s = np.linspace(0, 1, 201)[:, None]
        axis = A + s * (B - A)
        # the worst point of each disc around the axis: towards the cone's axis (the perpendicular foot)
        foot = (axis @ w)[:, None] * w - axis
        n = np.linalg.norm(foot, axis=1, keepdims=True)
        worst = axis + r * np.divide(foot, n, out=np.zeros_like(foot), where=n > 0)
        d = rng.normal(size=(2000, 3))
        inside = A + rng.uniform(0, 1, (2000, 1)) * (B - A) + r * d / np.linalg.norm(d, axis=1, keepdims=True) * (
            rng.uniform(0, 1, (2000, 1)) ** (1 / 3))  # points of the cylinder's axis' r-neighbourhood
        pts = np.concatenate([worst, inside])
        cosang = pts @ w / np.linalg.norm(pts, axis=1)
        assert (cosang < np.cos(alpha)).all(), f"seed {seed}"
    assert rejected > 30, f"seed {seed}: the test rejects almost nothing ({rejected})"
