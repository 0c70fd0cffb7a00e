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
    unicycle: the wheels' velocity loop (at 0.15 m/s a dead time of about 7 ms and a lag of about 18 ms, a steady
    gain of 0.99-1.0: docs/plants.md) moves the follower behind the kinematic one by at most v_max x 0.05 s = 1.5 cm
    (bound: 2 cm; the model before issue 21's fix, rocking on its casters, was 3.9 cm off), the formation ends within
    1 cm and 0.01 rad, the funnel ratio within 0.02."""
    pytest.importorskip("mujoco", reason="the mujoco extra (installed by make test)")
    sets = ["duration=6.0", "sim.output_rate_hz=50.0"]
    kin = simulate(scn.load(CASE1, sets))
    mj = simulate(scn.load(CASE1, [*sets, "sim.plant='mujoco'"]))
    assert mj.info["plant"] == "mujoco" and mj.info["source"] == "geometric"
    d = np.abs(mj.poses - kin.poses)
    assert 0.0 < d[..., :2].max() < 0.02 and d[..., 2].max() < 0.01
    assert d[-1, :, :2].max() < 0.01 and d[-1, :, 2].max() < 0.01
    rk = kin.metrics()["followers"]["follower"]["max_funnel_ratio"]
    rm = mj.metrics()["followers"]["follower"]["max_funnel_ratio"]
    assert abs(rk - rm) < 0.02 and rm < 1


def _alone(timestep=None):
    """paper_case1_hw's follower alone on the floor (its leader 30 m away, nothing to run into) at the origin, heading
    +x, MuJoCo's time step ``timestep`` (the plant's by default)."""
    pytest.importorskip("mujoco", reason="the mujoco extra (installed by make test)")
    from visform.sim.mujoco_plant import TIMESTEP, MujocoPlant

    s = scn.load(CASE1)
    poses = np.array([[0.0, 30.0, 0.0], [0.0, 0.0, 0.0]])
    return MujocoPlant(s.formation, poses, 0.04, timestep=timestep or TIMESTEP)


def _drive(plant, commands, dt: float):
    """Hold the follower's ``commands`` (K, 2) for ``dt`` each: its speed and turn rate over each piece (from the
    chassis' poses: the displacement along the mid-piece heading), the chassis' pitch (deg) and whether both wheels
    touched the floor at the end of each piece."""
    m, d = plant.model, plant.data
    body, wheels = m.body("follower").id, {m.body(f"follower_w{x}").id for x in "lr"}
    P, pitch, grip = [plant.poses()[1].copy()], [], []
    for c in commands:
        plant.advance(np.array([[0.0, 0.0], c]), dt)
        P.append(plant.poses()[1].copy())
        pitch.append(np.degrees(np.arcsin(-d.xmat[body][6])))
        touching = {int(m.geom_bodyid[g]) for con in d.contact[:d.ncon] for g in (con.geom1, con.geom2)}
        grip.append(wheels <= touching)
    P = np.array(P)
    th = np.unwrap(P[:, 2])
    turn = np.diff(th)
    mid = th[:-1] + turn / 2
    step = np.diff(P[:, :2], axis=0)
    speed = (step[:, 0] * np.cos(mid) + step[:, 1] * np.sin(mid)) / dt
    return speed, turn / dt, np.array(pitch), np.array(grip)


def test_the_robot_drives_at_its_command_without_stalls(seed=None):
    """Issue 21: Fig. 5's leader at 1 m/s stalled on MuJoCo about once a second (its casters took the floor's
    friction, MuJoCo combining a pair's by the larger, and it tripped over the front one). Straight at 1 m/s for
    5 s, measured every 20 ms frame: from 0.5 s on (1 m/s takes 0.3 s at the motors' 3.6 m/s^2) the speed is within
    1 % of the command (the loaded tyre's rolling radius and the servo's droop: 0.7 %), both wheels on the floor in
    every frame, the chassis within 0.5 degrees of level, the path straight within 1 mm. Then random constant
    commands (|v| + |omega| b/2 <= 1.8 m/s, under the wheels' 2.1 m/s): the realized speed within 3 % and the turn
    rate within 4 % of the command in steady state (a turn needs the wheels to slip a little: the centre of mass is off the axle),
    both wheels gripping."""
    seed = np.random.SeedSequence().entropy if seed is None else seed
    rng = np.random.default_rng(seed)
    speed, turn, pitch, grip = _drive(_alone(), np.tile([1.0, 0.0], (250, 1)), 0.02)
    assert np.abs(speed[25:] - 1.0).max() < 0.01, speed[25:].min()
    assert grip.all() and np.abs(pitch).max() < 0.5 and np.abs(turn).max() < 1e-3
    for _ in range(4):
        w = rng.uniform(-3.0, 3.0)
        v = rng.choice([-1, 1]) * rng.uniform(0.2, 1.8 - abs(w) * 0.09)
        speed, turn, pitch, grip = _drive(_alone(), np.tile([v, w], (75, 1)), 0.02)
        assert grip.all(), f"seed {seed}: ({v:.3f}, {w:.3f})"
        # the turn rate's steady gain is 0.97-0.98 driving backwards (docs/plants.md): 4 %
        assert abs(speed[40:].mean() / v - 1) < 0.03 and abs(turn[40:].mean() / w - 1) < 0.04, f"seed {seed}"
        assert np.ptp(speed[40:]) < 0.01 and np.ptp(turn[40:]) < 0.02, f"seed {seed}: steady, not chattering"


def test_the_time_step_is_converged():
    """MuJoCo's 2 ms step against 0.5 ms: steps from rest in v and omega (small ones, 0.15, and mid-range, 0.5 m/s
    and 1 rad/s, and both at once), the speed and turn rate over each 10 ms piece (a 100 Hz output's). From 20 ms on
    the 2 ms response is within 3 % of the step in v and 5 % in omega; over the first two pieces it is later by
    about one step (the implicit step's own delay: up to 25 % of a 10 ms piece's mean on a 5 ms turn-rate lag). The
    model before issue 21's fix departed by 15-108 % (a chatter of the chassis on its casters, servo against
    contact)."""
    for u in ((0.15, 0.0), (0.0, 0.15), (0.5, 0.0), (0.0, 1.0), (0.5, 1.0)):
        cmd = np.tile(u, (100, 1))
        coarse = np.stack(_drive(_alone(0.002), cmd, 0.01)[:2], 1)
        fine = np.stack(_drive(_alone(0.0005), cmd, 0.01)[:2], 1)
        err = np.abs(coarse - fine)
        for c, bound in ((0, 0.03), (1, 0.05)):
            if u[c]:
                assert err[2:, c].max() < bound * u[c], (u, c, err[2:, c].max() / u[c])
                assert err[:, c].max() < 0.25 * u[c], (u, c, err[:, c].max() / u[c])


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
