"""Videos of a run: what each follower's camera sees, and the formation from above (MP4, imageio-ffmpeg).

Frames are drawn from a :class:`visform.results.SimulationResult` (the true state at the
output rate): the camera view is rendered with :class:`visform.vision.render.Renderer`,
the ball found by :class:`visform.vision.detect.BallDetector` and marked, the law's funnel
drawn as the box ``s* + [lower, upper]`` around the desired point, and the image edge.
Each file is written to a temporary name and renamed when complete.
"""

from __future__ import annotations

import os
import tempfile
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np

from visform.camera import camera_point
from visform.vision import require_cv2
from visform.vision.detect import NOT_FOUND, BallDetector, Detection
from visform.vision.measure import AMBIGUOUS, OCCLUDED, WRONG, SceneMeasurement
from visform.vision.render import Renderer, Sphere

if TYPE_CHECKING:
    from visform.results import SimulationResult


def _writer_module():
    try:
        import imageio.v2 as imageio
    except ImportError as exc:  # pragma: no cover - depends on the environment
        raise ImportError("videos need imageio and imageio-ffmpeg: pip install 'visform[vision]'") from exc
    return imageio


def write_mp4(path: Path, frames, fps: float, on_frame=None) -> Path:
    """Write RGB frames to an H.264 MP4 atomically (temporary file, then rename); ``on_frame()`` after each."""
    imageio = _writer_module()
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.stem}.", suffix=".mp4")
    os.close(fd)
    try:
        with imageio.get_writer(
            tmp, format="FFMPEG", fps=fps, codec="libx264", quality=7, macro_block_size=1, pixelformat="yuv420p"
        ) as w:
            for f in frames:
                w.append_data(f)  # pyright: ignore[reportAttributeAccessIssue]  (imageio's writer, typed as its base)
                if on_frame is not None:
                    on_frame()
        os.replace(tmp, path)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise
    return path


def sample_indices(res: SimulationResult, fps: float) -> np.ndarray:
    """Output-sample indices nearest to a frame clock at ``fps``."""
    times = np.arange(0.0, res.t[-1] + 1e-9, 1.0 / fps)
    return np.unique(np.clip(np.searchsorted(res.t, times), 0, len(res.t) - 1))


def _funnel_box(cv2, img, cam, s_star, lower, upper) -> None:
    """The law's funnel around the desired feature, drawn as a box (red) into ``img``."""
    lo, hi = cam.to_pixel(s_star + lower), cam.to_pixel(s_star + upper)
    cv2.rectangle(img, (int(round(lo[0])), int(round(lo[1]))), (int(round(hi[0])), int(round(hi[1]))), (255, 40, 40),
                  1, cv2.LINE_AA)


def camera_frames(res: SimulationResult, follower: int, fps: float = 25.0, ball_radius: float = 0.04):
    """Annotated camera-view frames (RGB uint8) of follower ``follower`` (index among followers)."""
    cv2 = require_cv2()

    fm = res.formation
    cam = fm.camera
    rend = Renderer(cam, seed=follower)
    det = BallDetector(cam)
    s_star = fm.params.s_star[follower]
    star_px = cam.to_pixel(s_star)
    fi = fm.followers[follower]
    P = camera_point(res.rel[:, follower], fm.height[follower])
    for k in sample_indices(res, fps):
        img = rend.render([Sphere(tuple(P[k]), ball_radius)] if P[k, 2] > ball_radius else [], res.poses[k, fi])
        img = np.ascontiguousarray(img)
        _funnel_box(cv2, img, cam, s_star, res.lower[k, follower], res.upper[k, follower])
        cv2.rectangle(img, (0, 0), (cam.width - 1, cam.height - 1), (255, 255, 255), 2)
        cv2.drawMarker(img, (int(round(star_px[0])), int(round(star_px[1]))), (255, 255, 0), cv2.MARKER_CROSS, 12, 1)
        d = det.detect(img)
        if d.found:
            c = (int(round(d.center[0])), int(round(d.center[1])))
            cv2.circle(img, c, int(round(d.radius)), (0, 255, 0), 1, cv2.LINE_AA)
            cv2.drawMarker(img, c, (0, 255, 0), cv2.MARKER_TILTED_CROSS, 8, 1)
        text = f"{fm.follower_names[follower]}  t = {res.t[k]:5.2f} s  e = {res.pixel_error()[k, follower]:6.2f} px"
        cv2.putText(img, text, (8, 20), cv2.FONT_HERSHEY_SIMPLEX, 0.5, (255, 255, 255), 1, cv2.LINE_AA)
        yield img


CHOSEN, OTHER_BALL, NOT_A_BALL, OUTSIDE_GATE = (0, 255, 0), (255, 230, 0), (255, 40, 40), (170, 170, 170)


def annotate_candidates(img, detector, det, truth=None) -> None:
    """Mark the detector's view of one frame in place (RGB uint8): the chosen ball (green circle and
    cross), the other sphere-like candidates (yellow circles: other balls, rejected by the gate), the
    blobs of the ball's colour that are not spheres (red boxes: boxes, cylinders), the blobs outside
    the gate that were not examined (grey), and the true image of the leader's ball (magenta dot)."""
    cv2 = require_cv2()

    def ip(p):
        return int(round(p[0] - 0.5)), int(round(p[1] - 0.5))

    for m, n, r in getattr(detector, "outside_gate", []):
        cv2.circle(img, ip((m, n)), max(int(round(r)), 2), OUTSIDE_GATE, 1, cv2.LINE_8)
    for c in getattr(detector, "candidates", []):
        if det.found and np.allclose(c.center, det.center):
            continue
        r = max(int(round(c.radius)), 2)
        if c.sphere_like:
            cv2.circle(img, ip(c.center), r, OTHER_BALL, 1, cv2.LINE_8)
        else:
            x, y = ip(c.center_fit)
            cv2.rectangle(img, (x - r, y - r), (x + r, y + r), NOT_A_BALL, 1, cv2.LINE_8)
    if det.found:
        cv2.circle(img, ip(det.center), max(int(round(det.radius)), 2), CHOSEN, 2, cv2.LINE_AA)
        cv2.drawMarker(img, ip(det.center), CHOSEN, cv2.MARKER_TILTED_CROSS, 10, 1)
    if truth is not None and np.isfinite(truth).all():
        cv2.circle(img, ip(truth), 2, (255, 0, 255), -1, cv2.LINE_AA)


def scene_camera_frames(
    res: SimulationResult,
    follower: int,
    scene=None,
    fps: float = 25.0,
    ball_radius: float = 0.04,
    image_noise: float = 2.0,
):
    """Annotated frames of follower ``follower``'s view of the whole scene (every robot, ball and
    distractor), with the gated detector's candidates marked (:func:`annotate_candidates`), the law's
    funnel box, the desired point and the frame's flags (wrong target, ambiguous, occluded)."""
    cv2 = require_cv2()

    fm = res.formation
    cam = fm.camera
    src = SceneMeasurement(fm, cam, scene, ball_radius, np.random.default_rng(follower), image_noise=image_noise)
    src.keep_images = True
    j = follower
    s_star = fm.params.s_star[j]
    star_px = cam.to_pixel(s_star)
    nF = len(fm.followers)
    predicted = np.full((nF, 2), np.nan)
    for k in sample_indices(res, fps):
        pix, flags = src.measure(res.poses[k], predicted)
        predicted = np.where(np.isfinite(pix), cam.normalize(pix), np.nan)  # the last detection as the prediction
        img = np.ascontiguousarray(src.last_images[j])
        # every candidate of the frame (the tracked detector examines only the gate): a full search to draw
        ann = BallDetector(cam, ball_color=src.detectors[j].ball_color, tracking=False)
        ann.candidates = ann.candidates_in(img, 0, 0, cam.width, cam.height)
        _funnel_box(cv2, img, cam, s_star, res.lower[k, j], res.upper[k, j])
        cv2.drawMarker(img, (int(round(star_px[0])), int(round(star_px[1]))), (255, 255, 0), cv2.MARKER_CROSS, 12, 1)

        det = (
            Detection(True, pix[j], float(src.trackers[j].radius), 1.0, pix[j])
            if np.isfinite(pix[j]).all()
            else NOT_FOUND
        )
        annotate_candidates(img, ann, det, src.last_truth[j])
        tags = [
            name
            for bit, name in ((WRONG, "WRONG TARGET"), (AMBIGUOUS, "ambiguous"), (OCCLUDED, "occluded"))
            if flags[j] & bit
        ]
        text = f"{fm.follower_names[j]}  t = {res.t[k]:5.2f} s  {' '.join(tags)}"
        cv2.putText(img, text, (8, 20), cv2.FONT_HERSHEY_SIMPLEX, 0.5, (255, 255, 255), 1, cv2.LINE_AA)
        yield img


def formation_frames(res: SimulationResult, fps: float = 25.0, size: tuple[int, int] = (800, 500)):
    """Top-down frames of the formation: trails, robots, leader-follower links."""
    cv2 = require_cv2()
    fm = res.formation
    W, H = size
    xy = res.poses[..., :2]
    lo, hi = xy.reshape(-1, 2).min(0) - 0.5, xy.reshape(-1, 2).max(0) + 0.5
    scale = min((W - 40) / max(hi[0] - lo[0], 1e-6), (H - 60) / max(hi[1] - lo[1], 1e-6))

    def px(p):
        return int(20 + (p[0] - lo[0]) * scale), int(H - 20 - (p[1] - lo[1]) * scale)

    colors = [(31, 119, 180), (255, 127, 14), (44, 160, 44), (214, 39, 40), (148, 103, 189), (140, 86, 75)]
    for k in sample_indices(res, fps):
        img = np.full((H, W, 3), 255, np.uint8)
        for i in range(len(fm.names)):
            pts = np.array([px(p) for p in xy[: k + 1 : 4, i]], np.int32)
            if len(pts) > 1:
                cv2.polylines(img, [pts], False, colors[i % len(colors)], 1, cv2.LINE_AA)
        for f, l in zip(fm.followers, fm.leaders_of_followers):
            cv2.line(img, px(xy[k, l]), px(xy[k, f]), (150, 150, 150), 1, cv2.LINE_AA)
        for i, name in enumerate(fm.names):
            x, y, th = res.poses[k, i]
            tri = np.array([[0.15, 0], [-0.09, 0.075], [-0.09, -0.075]])
            c, s = np.cos(th), np.sin(th)
            pts = np.array([px((x + c * a - s * b, y + s * a + c * b)) for a, b in tri], np.int32)
            cv2.fillConvexPoly(img, pts, colors[i % len(colors)], cv2.LINE_AA)
            cv2.putText(
                img, name, (pts[0][0] + 4, pts[0][1] - 4), cv2.FONT_HERSHEY_SIMPLEX, 0.4, (0, 0, 0), 1, cv2.LINE_AA
            )
        cv2.putText(img, f"t = {res.t[k]:5.2f} s", (10, 20), cv2.FONT_HERSHEY_SIMPLEX, 0.6, (0, 0, 0), 1, cv2.LINE_AA)
        yield img


def save_videos(
    res: SimulationResult, out_dir: Path, fps: float = 25.0, ball_radius: float = 0.04, scene=None, progress=None
) -> dict[str, Path]:
    """``camera_NAME.mp4`` for every follower and ``formation.mp4`` into ``out_dir``. With ``scene`` (a
    :class:`visform.vision.scene.SceneConfig`) the camera views show the whole scene
    (:func:`scene_camera_frames`), else only the follower's leader's ball (:func:`camera_frames`).
    ``progress(fraction)`` is called as the frames are written."""
    out = {}
    total = (len(res.formation.follower_names) + 1) * len(sample_indices(res, fps))
    done = [0]

    def tick() -> None:
        done[0] += 1
        if progress is not None:
            progress(done[0] / total)

    for j, name in enumerate(res.formation.follower_names):
        frames = (
            camera_frames(res, j, fps, ball_radius)
            if scene is None
            else scene_camera_frames(res, j, scene, fps, ball_radius)
        )
        out[f"camera_{name}"] = write_mp4(Path(out_dir) / f"camera_{name}.mp4", frames, fps, tick)
    out["formation"] = write_mp4(Path(out_dir) / "formation.mp4", formation_frames(res, fps), fps, tick)
    return out
