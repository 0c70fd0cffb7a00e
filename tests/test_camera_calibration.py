"""A real camera: lens distortion (plumb_bob, rational_polynomial, equidistant), the pixel-centre convention at the
boundary with ROS and OpenCV, ROS calibration files, the lens in the rendered and MuJoCo images, the mount.

Reference values: the distortion models' closed forms as ROS's camera_info documents them (written here, not
OpenCV's code), the exact pinhole projection of the ball's centre, and hand-made calibration files."""

import copy
import math
import shutil

import numpy as np
import pytest

from paths import ROOT, SCENARIOS
from visform import scenario as scn
from visform.camera import Camera, calibration_yaml, camera_from_ros, desired_feature, parse_calibration, ros_intrinsics

cv2 = pytest.importorskip("cv2")

DATA = ROOT / "tests" / "data"
PB = (-0.28, 0.07, 0.0002, -0.0003, 0.0)  # a wide webcam's barrel lens
RATIONAL = (-0.25, 0.05, 0.0004, -0.0002, 0.01, 0.02, -0.01, 0.003)
FISHEYE = (-0.02, 0.01, -0.005, 0.001)
LENSES = {"plumb_bob": (616.0, PB), "rational_polynomial": (616.0, RATIONAL), "equidistant": (450.0, FISHEYE)}


def lens(model: str) -> Camera:
    f, D = LENSES[model]
    return Camera(f, f * 1.01, 321.3, 238.6, 640, 480, model, D)


def fresh_rng():
    seed = int(np.random.SeedSequence().entropy % (1 << 32))
    return seed, np.random.default_rng(seed)


def model_distort(cam: Camera, s: np.ndarray) -> np.ndarray:
    """The raw pixel (visform's convention) of normalized rays s (n, 2): the model's closed form (ROS camera_info /
    OpenCV documentation), then K with ROS's principal point ``cx - 0.5`` and visform's ``+ 0.5`` back."""
    x, y = s[:, 0], s[:, 1]
    r2 = x * x + y * y
    D = cam.distortion
    if cam.distortion_model == "equidistant":
        r = np.sqrt(r2)
        th = np.arctan(r)
        k1, k2, k3, k4 = D
        thd = th * (1 + k1 * th**2 + k2 * th**4 + k3 * th**6 + k4 * th**8)
        scale = np.where(r > 0, thd / np.maximum(r, 1e-300), 1.0)
        xd, yd = x * scale, y * scale
    else:
        k1, k2, p1, p2, k3 = D[:5]
        k4, k5, k6 = D[5:] if len(D) == 8 else (0.0, 0.0, 0.0)
        radial = (1 + k1 * r2 + k2 * r2**2 + k3 * r2**3) / (1 + k4 * r2 + k5 * r2**2 + k6 * r2**3)
        xd = x * radial + 2 * p1 * x * y + p2 * (r2 + 2 * x * x)
        yd = y * radial + p1 * (r2 + 2 * y * y) + 2 * p2 * x * y
    u_ros = cam.fx * xd + (cam.cx - 0.5)
    v_ros = cam.fy * yd + (cam.cy - 0.5)
    return np.column_stack([u_ros + 0.5, v_ros + 0.5])


# ---------------------------------------------------------------- the lens models
@pytest.mark.parametrize("model", list(LENSES))
def test_distort_is_the_models_closed_form_and_undistort_inverts_it(model):
    seed, rng = fresh_rng()
    cam = lens(model)
    # rays whose raw image is inside the image (and a margin beyond it)
    raw = rng.uniform([-20.0, -20.0], [660.0, 500.0], (400, 2))
    ideal = cam.undistort(raw)
    s = cam.pinhole().normalize(ideal)
    np.testing.assert_allclose(model_distort(cam, s), raw, atol=1e-6, err_msg=f"seed {seed}")
    np.testing.assert_allclose(cam.distort(ideal), raw, atol=1e-6, err_msg=f"seed {seed}")
    # and from the ideal side: random rays in the field of view
    s2 = rng.uniform(-0.45, 0.45, (400, 2))
    d = cam.distort(cam.pinhole().to_pixel(s2))
    np.testing.assert_allclose(d, model_distort(cam, s2), atol=1e-6, err_msg=f"seed {seed}")
    np.testing.assert_allclose(cam.normalize(cam.undistort(d)), s2, atol=1e-9, err_msg=f"seed {seed}")


def test_the_distortion_is_large_where_it_matters_and_the_identity_without_a_lens():
    cam = lens("plumb_bob")
    corner = cam.undistort([[0.5, 0.5]])[0]
    assert np.hypot(*(corner - 0.5)) > 40  # k1 = -0.28: a corner pixel is 40+ px off the pinhole's
    pin = Camera(616.0, 616.0, 320.0, 240.0, 640, 480)
    pts = np.array([[1.0, 2.0], [np.nan, 3.0]])
    np.testing.assert_array_equal(pin.undistort(pts), pts)
    zero = Camera(616.0, 616.0, 320.0, 240.0, 640, 480, "plumb_bob", (0.0,) * 5)
    assert not zero.distorted and zero.undistort([[5.0, 6.0]]).tolist() == [[5.0, 6.0]]
    nan = cam.undistort([[np.nan, 1.0], [320.0, 240.0]])
    assert np.isnan(nan[0]).all() and np.isfinite(nan[1]).all()


@pytest.mark.parametrize("model, D, why", [
    ("plumb_bob", (0.1, 0.2, 0.3), "takes 4 or 5"),
    ("equidistant", PB, "takes 4"),
    ("fisheye", FISHEYE, "must be one of"),
    ("none", (0.1,), "takes 0"),
])
def test_a_camera_refuses_a_model_with_the_wrong_coefficients(model, D, why):
    with pytest.raises(ValueError, match=why):
        Camera(616.0, 616.0, 320.0, 240.0, 640, 480, model, D)


# ---------------------------------------------------------------- the pixel-centre convention
def test_ros_principal_point_319_5_is_visforms_image_centre_and_back():
    K = [616.0, 0.0, 319.5, 0.0, 616.0, 239.5, 0.0, 0.0, 1.0]
    cam = camera_from_ros(K, 640, 480, [0.0] * 5, "plumb_bob")
    assert (cam.cx, cam.cy) == (320.0, 240.0) and not cam.distorted
    r = ros_intrinsics(cam)
    assert r.K == K and r.P[2] == 319.5 and r.P[6] == 239.5 and r.D == [0.0] * 5 and r.distortion_model == "plumb_bob"
    lensed = camera_from_ros(K, 640, 480, PB, "plumb_bob")
    assert lensed.distortion == PB and ros_intrinsics(lensed).D == list(PB)
    # the optical axis: OpenCV puts it at its principal point 319.5, visform at pixel 320.0 (the centre of 640 px)
    axis, _ = cv2.projectPoints(np.array([[0.0, 0.0, 1.0]]), np.zeros(3), np.zeros(3), lensed.opencv_matrix(),
                                np.array(PB))
    assert axis.ravel().tolist() == [319.5, 239.5]
    assert lensed.distort([[320.0, 240.0]]).tolist() == [[320.0, 240.0]]
    rect = camera_from_ros(K, 640, 480, PB, "plumb_bob", P=[500.0, 0, 300.5, 0, 0, 510.0, 200.5, 0, 0, 0, 1, 0],
                           rectified=True)
    assert (rect.fx, rect.fy, rect.cx, rect.cy, rect.distorted) == (500.0, 510.0, 301.0, 201.0, False)


def test_mujoco_takes_the_ros_default_calibration_and_any_principal_point():
    from visform.vision import require_mujoco

    require_mujoco()  # offscreen by EGL
    from visform.sim.mujoco_plant import MujocoPlant
    from visform.vision.detect import BallDetector

    for cam in (camera_from_ros([616.0, 0, 319.5, 0, 616.0, 239.5, 0, 0, 1], 640, 480),
                Camera(600.0, 630.0, 301.25, 251.5, 640, 480), lens("plumb_bob")):  # and through a lens
        d = with_camera(dict(fx=cam.fx, fy=cam.fy, cx=cam.cx, cy=cam.cy, width=cam.width, height=cam.height,
                             distortion_model=cam.distortion_model, distortion=list(cam.distortion)))
        d["measurement"] = {"source": "mujoco"}
        d["sim"] = {"mode": "sampled", "frame_rate_hz": 30.0}
        s = scn.from_dict(d)
        plant = MujocoPlant(s.formation, s.poses0, 0.04, scene=s.scene())
        img = plant.render("F")
        P = plant.ball_in_camera("F", "L")
        truth = cam.to_pixel(P[:2] / P[2])
        det = BallDetector(cam, tracking=False).detect(img)
        assert det.found and np.hypot(*(det.center - truth)) < 0.3, (cam, det.center, truth)
        if cam.distorted:  # the raw image is MuJoCo's pinhole canvas through the lens: the ball is where D puts it
            assert np.hypot(*(det.center_fit - cam.distort(truth))) < 1.0 < np.hypot(*(cam.distort(truth) - truth))


# ---------------------------------------------------------------- calibration files
def test_a_ros_calibration_yaml_is_read_with_the_convention_converted():
    cam = parse_calibration((DATA / "ros_calibration.yaml").read_text())
    assert (cam.fx, cam.fy, cam.cx, cam.cy, cam.width, cam.height) == (612.3841, 611.9215, 320.0, 240.0, 640, 480)
    assert cam.distortion_model == "plumb_bob" and cam.distortion == (-0.281574, 0.071294, 0.000213, -0.000319, 0.0)
    for model in LENSES:  # what visform writes, it reads back
        assert parse_calibration(calibration_yaml(lens(model))) == lens(model)


def scenario_with(tmp_path, camera_toml: str, yaml_text: str | None = None, sub: str = "cal") -> scn.Scenario:
    (tmp_path / sub).mkdir(exist_ok=True)
    if yaml_text is not None:
        (tmp_path / sub / "cam.yaml").write_text(yaml_text)
    text = (SCENARIOS / "paper_case1.toml").read_text()
    start = text.index("[camera]")
    end = text.index("\n[", start + 1)
    path = tmp_path / "s.toml"
    path.write_text(text[:start] + "[camera]\n" + camera_toml + text[end:])
    return scn.load(path)


def test_calibration_key_reads_the_file_relative_to_the_scenario(tmp_path):
    s = scenario_with(tmp_path, 'calibration = "cal/cam.yaml"\n', (DATA / "ros_calibration.yaml").read_text())
    cam = s.formation.camera
    assert (cam.fx, cam.cx, cam.distortion[0]) == (612.3841, 320.0, -0.281574)
    # keys beside it replace the file's; the resolved scenario holds the values, not the file's name
    s2 = scenario_with(tmp_path, 'calibration = "cal/cam.yaml"\nfx = 600.0\n')
    assert s2.formation.camera.fx == 600.0 and s2.formation.camera.fy == 611.9215
    res = s.resolved()["camera"]
    assert "calibration" not in res and res["cx"] == 320.0 and res["distortion"][0] == -0.281574
    assert scn.from_dict(s.resolved()).formation.camera == cam
    # the shipped scenario that uses one
    assert scn.load(SCENARIOS / "turtlebot_v.toml").formation.camera.distortion[0] == -0.28


GOOD = (DATA / "ros_calibration.yaml").read_text()


@pytest.mark.parametrize("edit, words", [
    (lambda t: t.replace("image_width: 640", "image_width: -640"), ["image_width", "positive integer"]),
    (lambda t: t.replace("image_height: 480\n", ""), ["image_height", "positive integer"]),
    (lambda t: t.replace("  rows: 3\n  cols: 3\n  data: [612", "  rows: 2\n  cols: 3\n  data: [612"),
     ["camera_matrix", "3 x 3"]),
    (lambda t: t.replace("0, 319.5, 0,", "0, cx, 0,"), ["camera_matrix.data", "finite numbers"]),
    (lambda t: t.replace("[612.3841, 0, 319.5, 0, 611.9215, 239.5, 0, 0, 1]", "[612.3841, 0, 319.5]"),
     ["camera_matrix.data", "9 numbers"]),
    (lambda t: t.replace("distortion_model: plumb_bob", "distortion_model: fisheye"), ["distortion_model", "one of"]),
    (lambda t: t.replace("distortion_model: plumb_bob", "distortion_model: equidistant"),
     ["distortion_coefficients", "equidistant takes 4"]),
    (lambda t: t.replace("  cols: 5\n", "  cols: 4\n"), ["distortion_coefficients", "1 x 5"]),
    (lambda t: t.replace("camera_matrix:", "camera_matrix: [unclosed\nx:"), ["not valid YAML"]),
    (lambda t: "- 1\n- 2\n", ["a YAML mapping"]),
    (lambda t: t.replace("0, 0, 1]\ndistortion", "0, 2, 1]\ndistortion"), ["camera_matrix", "[0, 0, 1]"]),
])
def test_a_malformed_calibration_file_is_refused_naming_the_key(tmp_path, edit, words):
    with pytest.raises(scn.ScenarioError) as exc:
        scenario_with(tmp_path, 'calibration = "cal/cam.yaml"\n', edit(GOOD))
    msg = str(exc.value)
    assert "camera" in msg and "calibration" in msg and "cam.yaml" in msg, msg
    for w in words:
        assert w in msg, msg


def test_a_missing_calibration_file_and_bad_lens_keys_are_refused(tmp_path):
    with pytest.raises(scn.ScenarioError, match=r"camera.*calibration: cannot read .*nope.yaml"):
        scenario_with(tmp_path, 'calibration = "nope.yaml"\n')
    with pytest.raises(scn.ScenarioError, match=r"camera.*distortion: plumb_bob takes 4 or 5"):
        scenario_with(tmp_path, 'distortion_model = "plumb_bob"\ndistortion = [0.1, 0.2]\n')
    with pytest.raises(scn.ScenarioError, match=r"camera.distortion_model"):
        scenario_with(tmp_path, 'distortion_model = "fisheye"\n')


# ---------------------------------------------------------------- the desired pixel
BASE = {
    "name": "v", "duration": 2.0,
    "camera": {"fx": 616.0, "fy": 616.0, "cx": 320.0, "cy": 240.0, "width": 640, "height": 480},
    "robots": [
        {"name": "L", "pose": [0.0, 0.0, 0.0], "velocity": [0.15, 0.0]},
        {"name": "F", "leader": "L", "pose": [-0.8, 0.3, 0.0], "height": -0.15, "desired_position": [0.8, -0.3]},
    ],
}


def with_camera(camera: dict, robots=None) -> dict:
    d = copy.deepcopy(BASE)
    d["camera"] = camera
    if robots is not None:
        d["robots"] = robots
    return d


def test_the_desired_pixel_of_a_v_formation_is_undistorted():
    seed, rng = fresh_rng()
    cam = lens("plumb_bob")
    cam_keys = dict(fx=cam.fx, fy=cam.fy, cx=cam.cx, cy=cam.cy, width=640, height=480, distortion_model="plumb_bob",
                    distortion=list(PB))
    robots = [{"name": "L", "pose": [0.0, 0.0, 0.0], "velocity": [0.15, 0.0]}]
    want = []
    # a V: one follower each side, 0.7-0.9 m behind, 0.25-0.33 m aside (the ball inside the pinhole image's box, which
    # the checks and the geometric source take as the field of view: docs/vision.md, "Cameras")
    for k, side in enumerate((1.0, -1.0)):
        pos = np.array([rng.uniform(0.7, 0.9), side * rng.uniform(0.25, 0.33)])
        s_star = desired_feature(pos, -0.15)
        raw = model_distort(cam, s_star[None])[0]  # where the user sees the ball in the raw image
        moved = np.hypot(*(raw - cam.to_pixel(s_star)))
        assert moved > 5.0, f"seed {seed}: the lens moves the desired pixel by {moved:.1f} px (> the 5 px funnel)"
        robots.append({"name": f"F{k}", "leader": "L", "pose": [-pos[0], -pos[1], 0.0], "height": -0.15,
                       "desired_feature_px": raw.tolist()})
        want.append(s_star)
    s = scn.from_dict(with_camera(cam_keys, robots))
    np.testing.assert_allclose(s.formation.params.s_star, want, atol=1e-9, err_msg=f"seed {seed}")
    pin = scn.from_dict(with_camera({k: v for k, v in cam_keys.items() if "distortion" not in k}, robots))
    off = np.hypot(*((pin.formation.params.s_star - np.array(want)) * cam.focal).T)
    assert (off > 5.0).all()  # the pinhole reading of the same pixels: the error the issue reported


# ---------------------------------------------------------------- the lens in the images
def ball_in_sky(cam: Camera, rng, z_range):
    """A ball (radius 0.04 m) whose raw image lies inside the image and above the horizon (the sky behind it: the
    issue's cameras 0.10 m above the floor see the balls above the horizon), its exact centre image."""
    Z = rng.uniform(*z_range)
    r = cam.fx * 0.04 / Z
    raw = rng.uniform([r + 8, r + 8], [cam.width - r - 8, cam.cy - r - 8])
    s = cam.normalize(cam.undistort(raw))
    return np.array([s[0] * Z, s[1] * Z, Z]), cam.to_pixel(s)


def test_rendered_images_through_a_k1_minus_0_28_lens_give_the_undistorted_truth_within_0_1_px():
    from visform.vision.detect import BallDetector
    from visform.vision.render import Renderer, Sphere

    seed, rng = fresh_rng()
    cam = lens("plumb_bob")
    rend = Renderer(cam, noise_sigma=2.0, seed=seed)
    errs, centre_only, ignored = [], [], []
    # the adversary's places first: the raw image's corners above the horizon, where the lens bends most, for the
    # nearest and the farthest ball; then random ones. Balls of 20-40 px (a 4 cm ball 0.6-1.2 m away)
    corners = []
    for Z in (0.6, 1.2):
        r = cam.fx * 0.04 / Z
        for m in (r + 8, cam.width - r - 8):
            for n in (r + 8, cam.cy - r - 8):
                s = cam.normalize(cam.undistort([m, n]))
                corners.append((np.array([s[0] * Z, s[1] * Z, Z]), cam.to_pixel(s)))
    for k in range(38):
        P, truth = corners[k] if k < len(corners) else ball_in_sky(cam, rng, (0.6, 1.2))
        img = rend.render([Sphere(tuple(P), 0.04)])
        det = BallDetector(cam, tracking=False).detect(img)
        raw = BallDetector(cam.pinhole(), tracking=False).detect(img)  # the lens ignored (its shape test may fail)
        assert det.found, f"seed {seed}"
        errs.append(np.hypot(*(det.center - truth)))
        if raw.found:
            centre_only.append(np.hypot(*(cam.undistort(raw.center) - truth)))
        ignored.append(np.hypot(*(raw.center - truth)) if raw.found else np.inf)
    assert max(errs) <= 0.1, f"seed {seed}: {max(errs):.3f} px"
    assert np.median(errs) <= 0.05, f"seed {seed}"
    assert np.median(ignored) > 2.0  # what dropping D costs
    assert max(centre_only) > max(errs)  # the raw fit's centre undistorted: worse than the edge points'


def test_a_fisheye_lens_in_the_rendered_images():
    # the equidistant model's periphery packs more degrees into a pixel: the detector's raw error (tenths of a pixel
    # on a 15 px ball) grows by the lens' magnification when undistorted, so the bound here is 0.2 px
    from visform.vision.detect import BallDetector
    from visform.vision.render import Renderer, Sphere

    seed, rng = fresh_rng()
    cam = lens("equidistant")
    rend = Renderer(cam, noise_sigma=2.0, seed=seed)
    errs = []
    for _ in range(20):
        P, truth = ball_in_sky(cam, rng, (0.5, 1.0))
        det = BallDetector(cam, tracking=False).detect(rend.render([Sphere(tuple(P), 0.04)]))
        assert det.found, f"seed {seed}"
        errs.append(np.hypot(*(det.center - truth)))
    assert max(errs) <= 0.2 and np.median(errs) <= 0.08, f"seed {seed}: {errs}"


def test_a_lens_frame_renders_the_windows_read_as_the_whole_frame():
    from visform.vision.render import Renderer, Sphere

    cam = lens("plumb_bob")
    rend = Renderer(cam, noise_sigma=2.0, seed=3)
    balls = [Sphere((0.3, -0.2, 1.2), 0.04), Sphere((-0.5, -0.1, 1.5), 0.04, (40, 90, 230))]
    rend._rng = np.random.default_rng(9)
    whole = np.array(rend.render_scene(balls, np.zeros(3)))
    rend._rng = np.random.default_rng(9)
    frame = rend.frame(balls, np.zeros(3))
    for box in ((180, 260, 420, 520), (200, 240, 440, 500), (170, 250, 400, 470)):
        i0, i1, j0, j1 = box
        assert np.array_equal(frame[i0:i1, j0:j1], whole[i0:i1, j0:j1])
    assert frame.rendered_px < whole.shape[0] * whole.shape[1]
    # the raw image is not the pinhole image: the floor's horizon row is straight, the rest bent
    pin = np.array(Renderer(cam.pinhole(), noise_sigma=0.0).render_scene(balls, np.zeros(3)))
    assert np.abs(pin.astype(int) - np.array(Renderer(cam, noise_sigma=0.0).render_scene(balls, np.zeros(3)))).max() > 50


def test_the_follower_node_takes_d_from_camera_info():
    from visform.ros.core import FollowerCore, camera_from_info
    from visform.vision.render import Renderer, Sphere

    seed, rng = fresh_rng()
    s = scn.from_dict(copy.deepcopy(BASE))
    core = FollowerCore(s, "F")
    info_cam = camera_from_info([616.0, 0, 320.8, 0, 622.16, 238.1, 0, 0, 1], 640, 480, list(PB), "plumb_bob")
    assert core.set_camera(info_cam) and core.camera == info_cam and core.camera.cx == 321.3
    P, truth = ball_in_sky(info_cam, rng, (0.7, 1.2))
    img = Renderer(info_cam, noise_sigma=2.0, seed=seed).render([Sphere(tuple(P), 0.04)])
    _, _, state = core.step_image(img, 1.7e9)
    assert np.hypot(*(np.array(state["pixel"]) - truth)) <= 0.1, f"seed {seed}"


# ---------------------------------------------------------------- the mount
def test_the_mount_height_and_offset_move_the_rendered_camera():
    from visform.vision.measure import SceneMeasurement

    d = with_camera({"mount_height": 0.10, "mount_offset": [0.05, -0.02]})
    s = scn.from_dict(d)
    sc = s.scene()
    assert sc.camera_height == 0.10 and sc.camera_offset == (0.05, -0.02)
    m = SceneMeasurement(s.formation, s.formation.camera, sc, 0.04, np.random.default_rng(0))
    poses = np.array([[0.3, 0.1, 0.2], [-0.6, 0.35, 0.15]])
    m.measure(poses, np.full((1, 2), np.nan))
    # by hand: the camera 5 cm ahead and 2 cm to the right of F's centre, 0.10 m up; the ball 0.25 m up on L
    x, y, th = poses[1]
    c, sn = math.cos(th), math.sin(th)
    cam_xy = np.array([x + 0.05 * c + 0.02 * sn, y + 0.05 * sn - 0.02 * c])
    dx, dy = poses[0, :2] - cam_xy
    X, Y, Z = sn * dx - c * dy, 0.10 - 0.25, c * dx + sn * dy
    np.testing.assert_allclose(m.last_truth[0], s.formation.camera.to_pixel([X / Z, Y / Z]), atol=1e-9)


def test_shipped_scenario_copies_out_with_its_calibration(tmp_path):
    from visform.shipped import copy_out

    files = copy_out("turtlebot_v", tmp_path)
    assert sorted(p.name for p in files) == ["turtlebot_camera.yaml", "turtlebot_v.toml"]
    assert scn.load(tmp_path / "turtlebot_v.toml").formation.camera.distortion == PB
    shutil.rmtree(tmp_path)


def test_software_in_the_loop_through_a_lens_with_epoch_stamps_is_visform_run():
    # the follower nodes' logic fed the SIL's distorted images with ROS clock stamps (1.7e9 s): the same run as
    # visform run of the scenario (measured: equal to the last bit), inside its funnel
    from visform.ros.core import FollowerCore, SilPlant
    from visform.sim.scenarios import simulate

    s = scn.load(SCENARIOS / "turtlebot_v.toml", ["duration=2.0"])
    assert s.formation.camera.distorted and s.spec.measurement.source == "rendered"
    plant = SilPlant(s)
    cores = [FollowerCore(s, r) for r in s.formation.follower_names]
    queue = [np.zeros((len(cores), 2)) for _ in range(int(s.loop_params().latency[0]))]
    while not plant.done:
        imgs = plant.images()
        queue.append(np.array([core.step_image(img, 1.7e9 + plant.t())[:2] for core, img in zip(cores, imgs)]))
        plant.advance(queue.pop(0))
    sil, ref = plant.result(), simulate(s)
    for k in ("poses", "s", "v", "omega"):
        np.testing.assert_allclose(getattr(sil, k), getattr(ref, k), rtol=0, atol=1e-9, err_msg=k)
    for name in s.formation.follower_names:
        assert sil.metrics()["followers"][name]["max_funnel_ratio"] < 1.0


def test_a_sweep_over_a_calibrated_base_carries_the_files_values(tmp_path):
    from visform.sweep.spec import load_sweep

    shutil.copy(SCENARIOS / "turtlebot_v.toml", tmp_path / "base.toml")
    shutil.copy(SCENARIOS / "turtlebot_camera.yaml", tmp_path / "turtlebot_camera.yaml")
    (tmp_path / "sw.toml").write_text('name = "sw"\nbase = "base.toml"\nruns = 1\n[grid]\n"sim.seed" = [0, 1]\n')
    sw = load_sweep(tmp_path / "sw.toml")
    (tmp_path / "turtlebot_camera.yaml").unlink()  # the sweep runs from its base's text alone
    cam = scn.loads(sw.base_text).formation.camera
    assert "calibration" not in sw.base_text and cam.distortion == PB and cam.cx == 320.0
