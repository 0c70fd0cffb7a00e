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

if TYPE_CHECKING:
    from visform.results import SimulationResult


def _writer_module():
    try:
        import imageio.v2 as imageio
    except ImportError as exc:  # pragma: no cover - depends on the environment
        raise ImportError("videos need imageio and imageio-ffmpeg: pip install 'visform[vision]'") from exc
    return imageio


def write_mp4(path: Path, frames, fps: float) -> Path:
    """Write RGB frames to an H.264 MP4 atomically (temporary file, then rename)."""
    imageio = _writer_module()
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.stem}.", suffix=".mp4")
    os.close(fd)
    try:
        with imageio.get_writer(tmp, format="FFMPEG", fps=fps, codec="libx264", quality=7,
                                macro_block_size=1, pixelformat="yuv420p") as w:
            for f in frames:
                w.append_data(f)
        os.replace(tmp, path)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise
    return path


def sample_indices(res: "SimulationResult", fps: float) -> np.ndarray:
    """Output-sample indices nearest to a frame clock at ``fps``."""
    times = np.arange(0.0, res.t[-1] + 1e-9, 1.0 / fps)
    return np.unique(np.clip(np.searchsorted(res.t, times), 0, len(res.t) - 1))


def camera_frames(res: "SimulationResult", follower: int, fps: float = 25.0, ball_radius: float = 0.04):
    """Annotated camera-view frames (RGB uint8) of follower ``follower`` (index among followers)."""
    cv2 = require_cv2()
    from visform.vision.detect import BallDetector
    from visform.vision.render import Renderer, Sphere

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
        lo = cam.to_pixel(s_star + res.lower[k, follower])
        hi = cam.to_pixel(s_star + res.upper[k, follower])
        cv2.rectangle(img, (int(round(lo[0])), int(round(lo[1]))), (int(round(hi[0])), int(round(hi[1]))),
                      (255, 40, 40), 1, cv2.LINE_AA)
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


def formation_frames(res: "SimulationResult", fps: float = 25.0, size: tuple[int, int] = (800, 500)):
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
            cv2.putText(img, name, (pts[0][0] + 4, pts[0][1] - 4), cv2.FONT_HERSHEY_SIMPLEX, 0.4, (0, 0, 0), 1, cv2.LINE_AA)
        cv2.putText(img, f"t = {res.t[k]:5.2f} s", (10, 20), cv2.FONT_HERSHEY_SIMPLEX, 0.6, (0, 0, 0), 1, cv2.LINE_AA)
        yield img


def save_videos(res: "SimulationResult", out_dir: Path, fps: float = 25.0, ball_radius: float = 0.04) -> dict[str, Path]:
    """``camera_NAME.mp4`` for every follower and ``formation.mp4`` into ``out_dir``."""
    out = {}
    for j, name in enumerate(res.formation.follower_names):
        out[f"camera_{name}"] = write_mp4(Path(out_dir) / f"camera_{name}.mp4",
                                          camera_frames(res, j, fps, ball_radius), fps)
    out["formation"] = write_mp4(Path(out_dir) / "formation.mp4", formation_frames(res, fps), fps)
    return out
