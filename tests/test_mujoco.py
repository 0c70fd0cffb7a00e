"""MuJoCo: the robots on wheels, the camera images MuJoCo's, the sampled law in the loop."""

import os

import numpy as np
import pytest

os.environ.setdefault("MUJOCO_GL", "egl")  # offscreen, before mujoco is imported (Mesa's software EGL)
pytest.importorskip("mujoco", reason="the mujoco extra (installed by make test)")
pytest.importorskip("cv2", reason="the vision extra (installed by make test)")

from paths import ROOT  # noqa: E402
from visform import scenario as scn  # noqa: E402
from visform.sim import simulate  # noqa: E402
from visform.sim.mujoco_plant import MujocoPlant  # noqa: E402
from visform.vision.detect import BallDetector  # noqa: E402

CASE1 = ROOT / "scenarios" / "paper_case1_50hz.toml"


def test_mujoco_camera_sees_the_ball_where_the_pinhole_model_puts_it():
    s = scn.load(CASE1)
    plant = MujocoPlant(s.formation, s.poses0, 0.04)
    rel, sf = s.formation.observe(plant.poses())
    d = BallDetector(s.formation.camera).detect(plant.render("follower"))
    assert d.found and np.hypot(*(d.center - s.formation.camera.to_pixel(sf[0]))) < 1.0


def test_wheels_realize_unicycle_commands_in_steady_state():
    s = scn.load(CASE1)
    plant = MujocoPlant(s.formation, s.poses0, 0.04)
    plant.advance(np.array([[0.0, 0.0], [0.3, 0.0]]), 1.0)  # accelerate
    p0 = plant.poses()[1]
    plant.advance(np.array([[0.0, 0.0], [0.3, 0.0]]), 1.0)
    assert abs(plant.poses()[1, 0] - p0[0] - 0.3) < 0.03


def test_mujoco_run_of_paper_case1_converges():
    res = simulate(scn.load(CASE1, ["measurement.source='mujoco'", "duration=12.0"]))
    m = res.metrics()["followers"]["follower"]
    # converges: the ball kept in view, the goal reached (wheel dynamics and a chassis that rocks on
    # its casters leave a few px of jitter: docs/vision.md)
    assert not m["fov_violated"]
    assert res.pixel_error()[-100:, 0].max() < 20.0  # within 2 rho_inf_px of the goal at the end
    assert m["formation_error_final_m"] < 0.1


def test_detector_on_mujoco_frames_with_orange_red_and_yellow_clutter():
    # frames rendered by MuJoCo (not by visform's renderer): a ball and 0-3 orange, red or yellow boxes and
    # cylinders on the floor beside it; scored where the ball is fully visible (MuJoCo's segmentation)
    from visform import Camera
    from visform.vision.synthetic import mujoco_clutter_frames

    cam = Camera(616.0, 616.0, 320.0, 240.0, 640, 480)
    frames = mujoco_clutter_frames(cam, np.random.default_rng(50), 60)
    empty = mujoco_clutter_frames(cam, np.random.default_rng(51), 20, ball=False, max_distractors=3)
    scored = [f for f in frames if f.visible_fraction == 1.0]
    assert len(scored) >= 50
    out = {}
    for name, det in [("ours", BallDetector(cam, tracking=False)), ("hough", BallDetector(cam, method="hough", tracking=False))]:
        errs, wrong = [], 0
        for f in scored:
            d = det.detect(f.image)
            if d.found:
                e = np.hypot(*(d.center - f.truth))
                if e > max(2.0, 0.5 * f.radius_px):  # another object taken for the ball
                    wrong += 1
                else:
                    errs.append(e)
        out[name] = (len(errs) / len(scored), wrong, np.median(errs), sum(det.detect(f.image).found for f in empty))
    found, wrong, median, false_pos = out["ours"]
    assert found >= 0.97 and wrong == 0 and false_pos == 0 and median <= 0.3
    assert out["hough"][2] >= 3 * median  # the paper's Hough circles, same frames


def test_mujoco_scene_every_robot_and_distractor_and_the_leaders_ball_found():
    # Fig. 5's five robots in one model, each with its body and ball, a box and a cylinder of the balls'
    # colour on the floor; every camera sees the others: R4 sees R1's ball besides its leader R2's
    from visform.vision.measure import SceneMeasurement
    from visform.vision.scene import DistractorConfig, SceneConfig

    s = scn.load(ROOT / "scenarios" / "paper_fig5_50hz.toml")
    scene = SceneConfig(distractors=(DistractorConfig(shape="box", size=(0.1, 0.1, 0.1), position=(0.2, 0.55), yaw=0.5),
                                     DistractorConfig(shape="cylinder", size=(0.05, 0.12), position=(0.5, 0.4))))
    plant = MujocoPlant(s.formation, s.poses0, 0.04, scene=scene)
    src = SceneMeasurement(s.formation, s.formation.camera, scene, 0.04, np.random.default_rng(0), plant=plant)
    pix, flags = src.measure(plant.poses(), np.full((4, 2), np.nan))
    assert (flags & 1 == 0).all() and np.isfinite(pix).all()
    assert (np.hypot(*(pix - src.last_truth).T) < 0.5).all()
    r4 = src.detectors[2]  # R4's detector: its leader R2's ball, R1's ball, the box and the cylinder
    assert sum(c.sphere_like for c in r4.candidates) == 2 and sum(not c.sphere_like for c in r4.candidates) >= 1
    assert [src.last_sources[j] for j in range(4)] == [("ball", 0), ("ball", 0), ("ball", 1), ("ball", 2)]
