"""The rendered source renders only the windows its detector reads (visform.vision.render.Frame): a window's pixels
are those of the whole frame, bit for bit, so a run is the same run as with whole frames (sources.whole_frames);
videos and bags get whole frames."""

import os
import secrets

import numpy as np
import pytest

pytest.importorskip("cv2")

from paths import ROOT  # noqa: E402
from visform import scenario as scn  # noqa: E402
from visform.camera import Camera  # noqa: E402
from visform.sim import simulate  # noqa: E402
from visform.sim.sources import whole_frames  # noqa: E402
from visform.vision import render  # noqa: E402
from visform.vision.render import Frame, Renderer, Segment, Solid, Sphere, box_faces, cylinder_faces  # noqa: E402


def _random_objects(rng, n):
    """Spheres, boxes, prisms and rods in front of the camera, some across the near plane or the image's edge."""
    objs = []
    for _ in range(n):
        c = np.array([rng.uniform(-0.8, 0.8), rng.uniform(-0.5, 0.5), rng.uniform(-0.1, 2.5)])
        kind = rng.integers(4)
        color = tuple(int(x) for x in rng.integers(0, 256, 3))
        if kind == 0:
            objs.append(Sphere(tuple(c), float(rng.uniform(0.01, 0.15)), color))
        elif kind == 1:
            k = np.arange(8)
            half = rng.uniform(0.02, 0.3, 3)
            V = c + np.column_stack([np.where(k & 1, 1, -1), np.where(k & 2, 1, -1), np.where(k & 4, 1, -1)]) * half
            objs.append(Solid(V, box_faces(), color))
        elif kind == 2:
            n_seg = 8
            ang = np.linspace(0, 2 * np.pi, n_seg, endpoint=False)
            r, h = rng.uniform(0.01, 0.1), rng.uniform(0.05, 0.4)
            ring = np.column_stack([r * np.cos(ang), np.zeros(n_seg), r * np.sin(ang)])
            objs.append(Solid(np.concatenate([c + ring, c + ring - [0, h, 0]]), cylinder_faces(n_seg), color, prism=True))
        else:
            objs.append(Segment(c, c + rng.uniform(-0.5, 0.5, 3), float(rng.uniform(0.003, 0.02)), color))
    return objs


@pytest.mark.parametrize("size,blur", [((640, 480, 320.0, 240.0), 0.0), ((642, 363, 300.5, 150.3), 0.0),
                                       ((640, 480, 320.0, 240.0), 1.2)])
def test_a_frames_windows_are_the_whole_frames_pixels(size, blur):
    """Random scenes (objects across the near plane and the image's edges), random windows one after another, and
    windows that hug an object's box: every window read equals the whole frame there, bit for bit."""
    seed = secrets.randbits(32)
    rng = np.random.default_rng(seed)
    W, H, cx, cy = size
    cam = Camera(616.0, 616.0, cx, cy, W, H)
    checked = 0
    for k in range(12):
        rend_whole = Renderer(cam, noise_sigma=2.0, blur_sigma_px=blur, seed=k)
        rend_win = Renderer(cam, noise_sigma=2.0, blur_sigma_px=blur, seed=k)
        objs = _random_objects(rng, int(rng.integers(1, 7)))
        pose = np.array([rng.uniform(-2, 2), rng.uniform(-2, 2), rng.uniform(-np.pi, np.pi)])
        whole = rend_whole.render_scene(objs, pose)
        fr = rend_win.frame(objs, pose)
        boxes = [it.box for it in fr.items]
        for w in range(8):
            if boxes and w % 2:
                i0, i1, j0, j1 = boxes[int(rng.integers(len(boxes)))]
                i0, j0 = i0 + int(rng.integers(-3, 4)), j0 + int(rng.integers(-3, 4))
                i1, j1 = i0 + int(rng.integers(1, 12)), j0 + int(rng.integers(1, 12))
            else:
                i0, j0 = int(rng.integers(-5, H)), int(rng.integers(-5, W))
                i1, j1 = i0 + int(rng.integers(1, 60)), j0 + int(rng.integers(1, 60))
            i0, j0 = max(i0, 0), max(j0, 0)
            got = fr[i0:i1, j0:j1]
            assert np.array_equal(got, whole[i0:i1, j0:j1]), f"seed {seed}: scene {k}, window {(i0, i1, j0, j1)}"
            checked += got.size
        assert np.array_equal(np.asarray(fr), whole), f"seed {seed}: scene {k}, the whole frame"
    assert checked > 0


def test_the_floors_windows_are_the_whole_floor():
    """The background alone at every window of a grid of sizes and offsets (the quarter grid's phases, the
    horizon's row, the image's edges), from random poses."""
    seed = secrets.randbits(32)
    rng = np.random.default_rng(seed)
    cam = Camera(500.0, 520.0, 331.7, 201.2, 645, 401)
    rend = Renderer(cam, noise_sigma=0.0)
    for _ in range(5):
        pose = np.array([rng.uniform(-5, 5), rng.uniform(-5, 5), rng.uniform(-np.pi, np.pi)])
        whole = rend.background(pose)
        Hinv = rend.floor_map(pose)
        for i0 in (0, 1, 2, 3, 5, 197, 200, 201, 202, 203, 250, 398):
            for j0 in (0, 1, 2, 3, 7, 320, 641):
                for n in (1, 2, 5, 9):
                    img = np.zeros_like(whole)
                    box = (i0, min(i0 + n, 401), j0, min(j0 + n, 645))
                    rend.background_into(img, Hinv, box)
                    assert np.array_equal(img[box[0]:box[1], box[2]:box[3]], whole[box[0]:box[1], box[2]:box[3]]), \
                        f"seed {seed}: pose {pose}, box {box}"


def _with_distractors(name, overrides):
    text = (ROOT / "scenarios" / f"{name}.toml").read_text()
    text += """
[[distractors]]
shape = "sphere"
size = [0.05]
position = [0.35, -0.12]
z = 0.5

[[distractors]]
shape = "box"
size = [0.12, 0.12, 0.12]
position = [0.3, 0.25]
yaw = 0.4
"""
    return scn.loads(text, overrides)


def _runs(s):
    """The run with windows and with whole frames, and the frames of the first."""
    rendered = []
    frame = Renderer.frame

    def counting(self, *a, **k):
        fr = frame(self, *a, **k)
        rendered.append(fr)
        return fr

    render.Renderer.frame = counting
    try:
        a = simulate(s)
    finally:
        render.Renderer.frame = frame
    with whole_frames():
        b = simulate(s)
    return a, b, rendered


CASES = {
    "pair": ("paper_case1_hw", ["measurement.source='rendered'", "duration=2.0"]),
    "pair on MuJoCo": ("paper_case1_hw", ["measurement.source='rendered'", "duration=1.0", "sim.plant='mujoco'"]),
    "occlusion, lost and reacquired": ("occlusion", ["duration=4.5"]),
    "distractors": ("distractors", ["measurement.source='rendered'", "duration=2.0"]),
    "image edge": ("paper_case1_hw", ["measurement.source='rendered'", "duration=2.0",
                                      "robots[1].desired_feature=[-0.5, -0.3]", "robots[1].pose=[-1.0, -0.5, 0.0]"]),
}


@pytest.mark.parametrize("case", list(CASES))
def test_a_run_with_windows_is_the_run_with_whole_frames(case):
    name, overrides = CASES[case]
    if "sim.plant='mujoco'" in overrides:
        pytest.importorskip("mujoco")
        os.environ.setdefault("MUJOCO_GL", "egl")
    s = _with_distractors("paper_case1_hw", overrides) if name == "distractors" else scn.load(
        ROOT / "scenarios" / f"{name}.toml", overrides)
    a, b, frames = _runs(s)
    px = np.array([fr.rendered_px for fr in frames])
    for k in ("poses", "z", "lam_hat", "v", "omega", "cmd_raw"):
        assert np.array_equal(getattr(a, k), getattr(b, k), equal_nan=True), k
    for k, v in a.counters.items():
        assert np.array_equal(np.asarray(v), np.asarray(b.counters[k]), equal_nan=True), k
    cam = s.formation.camera
    whole = cam.width * cam.height
    assert np.median(px) < 0.1 * whole  # the windows were what was rendered, mostly
    z = a.z[:, 0]
    if case == "occlusion, lost and reacquired":
        lost = ~np.isfinite(z).all(axis=1)
        assert lost.any() and np.isfinite(z[-1]).all()  # lost, then found again
        assert a.counters["occluded"][0] > 0
        assert (px >= whole).sum() >= 2  # the first frame and a reacquisition rendered whole
    if case == "distractors":  # the orange sphere and box are in view, near the ball
        assert any(isinstance(it.obj, Sphere) and it.obj.radius == 0.05 for fr in frames for it in fr.items)
        assert any(isinstance(it.obj, Solid) and it.obj.color == (255, 110, 20) for fr in frames for it in fr.items)
    if case == "image edge":  # the ball's image is cut by the image's edge
        m = cam.to_pixel(z[np.isfinite(z).all(axis=1)])[:, 0]
        assert m.min() < 20 and np.isfinite(z).all(axis=1).mean() > 0.5


def test_videos_and_bags_get_whole_frames():
    """keep_images (the videos' source) and images() (bags, the ROS simulator) give whole arrays, those of
    whole-frame rendering with the same renderer seed."""
    from visform.sim import scene_source
    from visform.vision.measure import SceneMeasurement

    s = scn.load(ROOT / "scenarios" / "occlusion.toml", ["duration=0.2"])
    fm = s.formation
    poses = s.poses0
    predicted = np.full((len(fm.followers), 2), np.nan)
    kept = SceneMeasurement(fm, fm.camera, s.scene(), 0.04, np.random.default_rng(3))
    kept.keep_images = True
    ref = SceneMeasurement(fm, fm.camera, s.scene(), 0.04, np.random.default_rng(3), roi=False)
    for _ in range(3):
        kept.measure(poses, predicted)
        imgs = ref.images(poses)
        for j, img in enumerate(imgs):
            assert isinstance(img, np.ndarray) and img.shape == (fm.camera.height, fm.camera.width, 3)
            assert isinstance(kept.last_images[j], np.ndarray)
            assert np.array_equal(kept.last_images[j], img)
    src = scene_source(s)  # what a bag's images are rendered by (visform.ros.bag.follower_images)
    things = src.world.things(poses)
    img = src.image(0, poses, things)
    assert isinstance(img, np.ndarray) and not isinstance(img, Frame) and img.shape == (480, 640, 3)
    from visform.vision.video import scene_camera_frames

    res = simulate(s)
    for frame in scene_camera_frames(res, 0, s.scene(), fps=25.0):  # visform run --video's camera views
        assert isinstance(frame, np.ndarray) and frame.shape == (480, 640, 3)
