"""The detector on rendered frames with known truth; the renderer's geometry."""

import numpy as np
import pytest

cv2 = pytest.importorskip("cv2", reason="the vision extra is installed by make test")

from visform import Camera  # noqa: E402
from visform.vision.detect import BallDetector, fit_sphere_image  # noqa: E402
from visform.vision.render import Renderer, Sphere, conic_center, sphere_conic  # noqa: E402
from visform.vision.synthetic import random_frames  # noqa: E402

CAM = Camera(616.0, 616.0, 320.0, 240.0, 640, 480)


@pytest.fixture(scope="module")
def ball_frames():
    return random_frames(CAM, np.random.default_rng(20), 700)


def errors(frames, det):
    errs, found, n = [], 0, 0
    for f in frames:
        if f.visible_fraction < 0.5:
            continue
        n += 1
        d = det.detect(f.image)
        if d.found:
            found += 1
            errs.append(np.hypot(*(d.center - f.truth)))
    return np.array(errs), found / n


def test_default_detector_accuracy_and_rate_on_rendered_frames(ball_frames):
    errs, rate = errors(ball_frames, BallDetector(CAM, tracking=False))
    assert np.median(errs) <= 0.1
    assert np.percentile(errs, 99) <= 0.5
    assert rate >= 0.995


def test_the_hough_reference_is_far_less_precise(ball_frames):
    errs, _ = errors(ball_frames, BallDetector(CAM, method="hough", tracking=False))
    ours, _ = errors(ball_frames, BallDetector(CAM, tracking=False))
    assert np.median(errs) > 5 * np.median(ours)


def test_no_false_positives_without_the_ball():
    frames = random_frames(CAM, np.random.default_rng(21), 1000, ball=False, max_distractors=3)
    det = BallDetector(CAM, tracking=False)
    assert sum(det.detect(f.image).found for f in frames) == 0


def test_tracking_gives_the_same_answer_as_a_full_search():
    rend = Renderer(CAM, seed=4)
    track, full = BallDetector(CAM, tracking=True), BallDetector(CAM, tracking=False)
    for k in range(60):
        img = rend.render([Sphere((0.3 - 0.01 * k, -0.2 + 0.004 * k, 0.9 + 0.01 * k), 0.04)], (0.0, 0.0, 0.1 * k))
        a, b = track.detect(img), full.detect(img)
        assert a.found and b.found
        assert np.hypot(*(a.center - b.center)) < 0.05


def test_the_image_of_a_sphere_is_an_ellipse_centred_outwards_of_its_centre():
    # about 0.9 px near the image edge for the paper's camera and a 4 cm ball at 0.9 m (issue text)
    P = np.array([0.5, 0.0, 0.9]) * 0.9 / np.linalg.norm([0.5, 0.0, 0.9])
    C = sphere_conic(CAM, P, 0.04)
    shift = conic_center(C) - CAM.to_pixel(P[:2] / P[2])
    assert 0.6 < shift[0] < 1.2 and abs(shift[1]) < 1e-9
    # the sphere-image fit recovers the centre's image from exact silhouette points
    ang = np.linspace(0, 2 * np.pi, 64, endpoint=False)
    D = np.linalg.inv(C)  # dual conic: points of the ellipse from its parametrization
    c = conic_center(C)
    A = C[:2, :2] / (c @ C[:2, :2] @ c - C[2, 2])
    w, V = np.linalg.eigh(A)
    pts = c + (V @ (np.stack([np.cos(ang), np.sin(ang)]) / np.sqrt(np.abs(w))[:, None])).T
    assert np.allclose([p @ C[:2, :2] @ p + 2 * C[:2, 2] @ p + C[2, 2] for p in pts], 0, atol=1e-6 * abs(D[2, 2]) + 1e-9)
    center, _, _ = fit_sphere_image(CAM, pts[:, 0], pts[:, 1], c, 25.0)
    np.testing.assert_allclose(center, CAM.to_pixel(P[:2] / P[2]), atol=1e-6)


def test_renderer_is_deterministic_and_draws_the_ball_where_the_camera_projects_it():
    a = Renderer(CAM, seed=1).render([Sphere((0.1, -0.2, 1.0), 0.05)], (0.0, 0.0, 0.0))
    b = Renderer(CAM, seed=1).render([Sphere((0.1, -0.2, 1.0), 0.05)], (0.0, 0.0, 0.0))
    assert (a == b).all()
    m, n = CAM.to_pixel([0.1, -0.2])
    assert a[int(n), int(m), 0] > 150 and a[int(n), int(m), 2] < 80  # orange at the centre's image


def test_closed_loop_from_rendered_pixels_matches_the_geometric_run():
    # paper_case2_50hz: the camera image is rendered and the ball detected in it, every frame
    from conftest import ROOT
    from visform import scenario as scn
    from visform.sim import simulate

    path = ROOT / "scenarios" / "paper_case2_50hz.toml"
    geo = simulate(scn.load(path)).metrics()["followers"]["follower"]
    ren = simulate(scn.load(path, ["measurement.source='rendered'"])).metrics()["followers"]["follower"]
    assert ren["max_funnel_ratio"] < 1 and not ren["fov_violated"]
    assert abs(ren["steady_state_error_px"] - geo["steady_state_error_px"]) < 1.0


def test_camera_video_shows_the_ball_inside_the_drawn_funnel_box(tmp_path):
    import imageio.v3 as iio

    from conftest import ROOT
    from visform import scenario as scn
    from visform.sim import simulate
    from visform.vision.video import camera_frames, save_videos

    res = simulate(scn.load(ROOT / "scenarios" / "paper_case2_50hz.toml", ["duration=4.0"]))
    det = BallDetector(CAM)
    fm = res.formation
    # every drawn frame: the detected ball centre inside the box s* + [lower, upper]
    from visform.vision.video import sample_indices

    for k, img in zip(sample_indices(res, 25.0), camera_frames(res, 0, 25.0)):
        d = det.detect(img)
        assert d.found
        lo = CAM.to_pixel(fm.params.s_star[0] + res.lower[k, 0])
        hi = CAM.to_pixel(fm.params.s_star[0] + res.upper[k, 0])
        assert (lo - 1 <= d.center).all() and (d.center <= hi + 1).all()
    files = save_videos(res, tmp_path)
    frames = iio.imread(files["camera_follower"], index=None)
    assert frames.shape[1:] == (480, 640, 3) and len(frames) == len(sample_indices(res, 25.0))
    assert [p.name for p in tmp_path.iterdir() if p.name.startswith(".")] == []


def test_compiled_kernels_equal_the_numpy_reference():
    from visform.vision import kernels
    from vision_reference import edge_points_ref

    rng = np.random.default_rng(22)
    det = BallDetector(CAM)
    n_ok = 0
    for f in random_frames(CAM, rng, 40):
        contrast = cv2.subtract(f.image[..., 0], f.image[..., 2], dtype=cv2.CV_64F)
        gm, gn = f.truth - 0.5 + rng.normal(0, 1.0, 2)  # rays from near the ball's centre
        r0 = max(f.radius_px - 6.0, 0.5)
        args = (contrast, gm, gn, r0, 48 + int(0.8 * f.radius_px), det._dirs, 640, 480, 0, 0)
        a, b = edge_points_ref(*args), kernels.edge_points(*args)
        assert (a[2] == b[2]).all()
        n_ok += a[2].sum()
        np.testing.assert_allclose(a[0][a[2]], b[0][b[2]], atol=1e-9)
        np.testing.assert_allclose(a[1][a[2]], b[1][b[2]], atol=1e-9)
    assert n_ok > 40 * 64 * 0.5  # most rays found an edge: the comparison is not vacuous
    ang = np.linspace(0, 6.0, 50)
    m, n = 300 + 30 * np.cos(ang) + rng.normal(0, 0.2, 50), 200 + 31 * np.sin(ang) + rng.normal(0, 0.2, 50)
    args = (m, n, 616.0, 616.0, 320.0, 240.0, -0.03, -0.06, 0.998, 4)
    ra, rb = kernels.sphere_fit.py_func(*args), kernels.sphere_fit(*args)  # plain Python and compiled
    np.testing.assert_allclose(ra[:3], rb[:3], atol=1e-12)
    assert (ra[3] == rb[3]).all()


def test_degenerate_edge_points_do_not_raise():
    # three identical points: the normal equations are singular; the detector must not crash
    from visform.vision.detect import fit_circle

    x = np.array([1.0, 1.0, 1.0, 1.0])
    out = fit_circle(x, x, iterations=0)
    assert len(out) == 4
    det = BallDetector(CAM)
    flat = np.zeros((480, 640, 3), np.uint8)
    flat[100:102, 100:400] = (255, 110, 20)  # a thin orange line, not a ball
    assert np.isfinite(det.detect(flat).confidence)
