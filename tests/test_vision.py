"""The detector on rendered frames with known truth; the renderer's geometry."""

import math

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
    from paths import ROOT
    from visform import scenario as scn
    from visform.sim import simulate

    path = ROOT / "scenarios" / "paper_case2_50hz.toml"
    geo = simulate(scn.load(path)).metrics()["followers"]["follower"]
    ren = simulate(scn.load(path, ["measurement.source='rendered'"])).metrics()["followers"]["follower"]
    assert ren["max_funnel_ratio"] < 1 and not ren["fov_violated"]
    assert abs(ren["steady_state_error_px"] - geo["steady_state_error_px"]) < 1.0


def test_camera_video_shows_the_ball_inside_the_drawn_funnel_box(tmp_path):
    import imageio.v3 as iio

    from paths import ROOT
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
    n_ok = n_frames = 0
    for f in random_frames(CAM, rng, 40):
        contrast = cv2.subtract(f.image[..., 0], f.image[..., 2], dtype=cv2.CV_64F)
        gm, gn = f.truth - 0.5 + rng.normal(0, 1.0, 2)  # rays from near the ball's centre
        r0 = max(f.radius_px - 6.0, 0.5)
        nk = 48 + int(0.8 * f.radius_px)
        # as the detector calls it: a crop around the coarse circle, at its offset in the frame (every third frame
        # the whole frame), rays in frame coordinates
        reach = r0 + 0.5 * nk + 2.0
        c0, c1 = max(int(gm - reach), 0), min(int(gm + reach) + 2, 640)
        r0_, r1_ = max(int(gn - reach), 0), min(int(gn + reach) + 2, 480)
        crop = (contrast, 0, 0) if n_frames % 3 == 0 else (np.ascontiguousarray(contrast[r0_:r1_, c0:c1]), c0, r0_)
        n_frames += 1
        args = (crop[0], gm, gn, r0, nk, det._dirs, 640, 480, crop[1], crop[2])
        a, b = edge_points_ref(*args), kernels.edge_points(*args)
        assert (a[2] == b[2]).all()
        n_ok += a[2].sum()
        np.testing.assert_allclose(a[0][a[2]], b[0][b[2]], atol=1e-9)
        np.testing.assert_allclose(a[1][a[2]], b[1][b[2]], atol=1e-9)
    assert n_ok > 40 * 64 * 0.5  # most rays found an edge: the comparison is not vacuous


def test_sphere_fit_against_least_squares_with_outliers():
    # step 4 against an independent fit: silhouette rays of a known sphere (a cone about its direction w with
    # cos(half-angle) c), 0.01 px of noise, 6 of 60 points moved 8-20 px (a distractor's edge). The kernel must
    # drop exactly those and land on scipy's least squares of d . w(p, q) - c over the others
    from scipy.optimize import least_squares

    from visform.vision import kernels

    rng = np.random.default_rng(9)
    fx, fy, cx, cy = 616.0, 610.0, 330.0, 236.0
    for trial in range(5):
        p_t, q_t, c_t = rng.uniform(-0.4, 0.4), rng.uniform(-0.3, 0.3), math.cos(rng.uniform(0.02, 0.08))
        w = np.array([p_t, q_t, 1.0]) / math.sqrt(p_t**2 + q_t**2 + 1)
        e1 = np.cross(w, [0.0, 1.0, 0.0])
        e1 /= np.linalg.norm(e1)
        e2 = np.cross(w, e1)
        phi = rng.uniform(0, 2 * np.pi, 60)
        d = c_t * w + math.sqrt(1 - c_t**2) * (np.cos(phi)[:, None] * e1 + np.sin(phi)[:, None] * e2)
        m = fx * d[:, 0] / d[:, 2] + cx + rng.normal(0, 0.01, 60)
        n = fy * d[:, 1] / d[:, 2] + cy + rng.normal(0, 0.01, 60)
        bad = np.zeros(60, bool)
        bad[rng.choice(60, 6, replace=False)] = True
        out = rng.uniform(8, 20, 6)
        m[bad] += out * np.cos(phi[bad])
        n[bad] += out * np.sin(phi[bad])
        # an inexact start (as the detector's circle gives)
        p0, q0, c0 = p_t + 0.01, q_t - 0.01, math.cos(math.acos(c_t) * 1.1)
        p, q, c, keep = kernels.sphere_fit(m, n, fx, fy, cx, cy, p0, q0, c0, 8)
        assert (keep == ~bad).all(), trial
        ray = np.stack([(m - cx) / fx, (n - cy) / fy, np.ones(60)], axis=1)
        ray /= np.linalg.norm(ray, axis=1, keepdims=True)

        def resid(x, r=ray[~bad]):
            k = math.sqrt(x[0] ** 2 + x[1] ** 2 + 1)
            return r @ np.array([x[0], x[1], 1.0]) / k - x[2]

        ref = least_squares(resid, [p0, q0, c0], xtol=1e-15, ftol=1e-15, gtol=1e-15).x
        np.testing.assert_allclose([p, q, c], ref, atol=1e-9)
        np.testing.assert_allclose([p, q], [p_t, q_t], atol=1e-4)  # and near the truth: 0.01 px of noise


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
