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


def _random_world(rng):
    """A scenario's world with distractors of every shape, and random poses of its robots near the follower's view."""
    from visform.vision.scene import World

    s = _with_distractors("paper_case1_hw", ["measurement.source='rendered'"])
    fm = s.formation
    cfg = s.scene()
    extra = (cfg.distractors[0].model_copy(update={"shape": "cylinder", "size": (0.04, 0.3), "position": (0.8, -0.3)}),)
    cfg = cfg.model_copy(update={"distractors": cfg.distractors + extra})
    world = World(fm, cfg, 0.04)
    poses = np.array(s.poses0, float)
    poses[:, :2] += rng.uniform(-0.6, 0.6, (len(poses), 2))
    poses[:, 2] += rng.uniform(-0.8, 0.8, len(poses))
    return world, poses


def _same(a, b) -> bool:
    if isinstance(a, np.ndarray) or isinstance(b, np.ndarray):
        return np.array_equal(np.asarray(a), np.asarray(b), equal_nan=True)
    if isinstance(a, (tuple, list)):
        return type(a) is type(b) and len(a) == len(b) and all(_same(x, y) for x, y in zip(a, b))
    return a == b or (a != a and b != b)


def test_the_lean_draw_planning_is_the_numpy_forms():
    """camera_view and Renderer.items against the forms they replaced (tests/vision_reference.py: one Thing at a time,
    numpy's pixel arithmetic), on random poses of a scene with every shape, bit for bit: the same objects (camera
    frame), painter's order, boxes and draws (a sphere's conic, a rod's ends and width, a solid's box)."""
    from visform.vision.scene import camera_view
    from vision_reference import camera_objects_ref, painter_order_ref, segment_draw_ref, solid_box_ref, sphere_box_ref

    seed = secrets.randbits(32)
    rng = np.random.default_rng(seed)
    drawn = {"Sphere": 0, "Segment": 0, "Solid": 0}
    for k in range(60):
        world, poses = _random_world(rng)
        cam = world.camera
        rend = Renderer(cam, seed=k, camera_height=world.camera_height)
        things = world.things(poses)
        viewer = int(rng.integers(len(poses)))
        view = camera_view(world, poses[viewer], things, viewer=viewer)
        ref, src = camera_objects_ref(world, poses[viewer], things, viewer=viewer)
        assert [t is u for t, u in zip(view.sources, src)] == [True] * len(src) == [True] * len(view.sources), seed
        for o, r in zip(view.objects, ref):
            assert type(o) is type(r) and all(_same(getattr(o, f), getattr(r, f)) for f in o.__dataclass_fields__), \
                f"seed {seed}: scene {k}, {type(o).__name__}"
        items = rend.items(view.objects)
        kept = {id(it.obj) for it in items}
        assert [id(it.obj) for it in items] == [id(o) for o in painter_order_ref(view.objects) if id(o) in kept], \
            f"seed {seed}: scene {k}, painter's order"
        for it in items:
            o = it.obj
            drawn[type(o).__name__] += 1
            if isinstance(o, Sphere):
                box, C = sphere_box_ref(cam, o)
                assert it.box == box and np.array_equal(it.ops[0].args[0], C), f"seed {seed}: scene {k}, sphere"
            elif isinstance(o, Segment):
                box, args = segment_draw_ref(cam, o)
                assert it.box == box and _same(it.ops[0].args, args), f"seed {seed}: scene {k}, rod"
            else:
                assert it.box == solid_box_ref(cam, o), f"seed {seed}: scene {k}, solid"
    assert min(drawn.values()) > 0, drawn


def test_the_lean_refinement_is_the_numpy_form():
    """BallDetector._refine against the form it replaced (tests/vision_reference.py: numpy's circle fit, unit rays and
    residual) on rendered balls of random sizes and places (some cut by the image's edge, some with a box touching
    them), from coarse circles off by up to 3 px: every field of every Detection the same, bit for bit."""
    from visform.vision.detect import BallDetector
    from vision_reference import refine_ref

    seed = secrets.randbits(32)
    rng = np.random.default_rng(seed)
    cam = Camera(616.0, 616.0, 320.0, 240.0, 640, 480)
    found = 0
    for k in range(80):
        rend = Renderer(cam, noise_sigma=float(rng.uniform(0, 4)), seed=k)
        P = np.array([rng.uniform(-0.5, 0.5), rng.uniform(-0.35, 0.35), 1.0]) * rng.uniform(0.4, 3.0)
        objs = [Sphere(tuple(P), float(rng.uniform(0.02, 0.08)))]
        if k % 3 == 0:
            V = P + 0.05 + np.column_stack([np.arange(8) & 1, (np.arange(8) >> 1) & 1, (np.arange(8) >> 2) & 1]) * 0.06
            objs.append(Solid(V, box_faces(), (255, 110, 20)))
        img = rend.render_scene(objs, (0.0, 0.0, 0.0))
        m, n = cam.to_pixel(P[:2] / P[2])
        r = 616.0 * objs[0].radius / np.sqrt(P @ P - objs[0].radius ** 2)
        det = BallDetector(cam)
        gm, gn, r0 = m - 0.5 + rng.uniform(-3, 3), n - 0.5 + rng.uniform(-3, 3), r * rng.uniform(0.85, 1.15)
        got, want = det._refine(img, gm, gn, r0, np.pi * r0 * r0), refine_ref(det, img, gm, gn, r0, np.pi * r0 * r0)
        if want is None:
            assert not got.found, f"seed {seed}: ball {k}"
            continue
        found += 1
        fields = (tuple(got.center.tolist()), got.radius, got.confidence, tuple(got.center_fit.tolist()), got.residual,
                  got.sphere_like)
        assert _same(fields, want), f"seed {seed}: ball {k}: {fields} != {want}"
    assert found > 40


def test_the_noise_bank_is_numpys_clipping():
    """kernels.noise_bank against numpy's clip and cast, at sigmas up to past the uint8 range."""
    from visform.vision import kernels

    seed = secrets.randbits(32)
    rng = np.random.default_rng(seed)
    for sigma in (0.5, 2.0, 40.0, 400.0):
        noise = rng.normal(0, sigma, (37, 53, 3))
        pos, neg = kernels.noise_bank(noise)
        assert np.array_equal(pos, np.clip(noise, 0, 255).astype(np.uint8)), f"seed {seed}: sigma {sigma}"
        assert np.array_equal(neg, np.clip(-noise, 0, 255).astype(np.uint8)), f"seed {seed}: sigma {sigma}"
