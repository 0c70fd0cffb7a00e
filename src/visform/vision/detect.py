"""Detecting the leader's coloured ball in an RGB frame, to sub-pixel accuracy (OpenCV).

Default method (``"contour"``):

1. colour segmentation in HSV (``cv2.inRange``), cleaned by a morphological opening;
2. the largest external contour, above a minimum area, gives a coarse centre and radius;
3. sub-pixel edge points: along 64 rays from the coarse centre, the crossing of the
   half-way level of a colour-contrast channel (R - B) between just inside and just
   outside the coarse circle; rays whose crossing lies at the image border (the ball cut
   by the edge) or far from the coarse circle (occlusion) are dropped;
4. a circle fit to the edge points (algebraic, then geometric Gauss-Newton with outliers
   rejected at 3 median absolute deviations);
5. the perspective correction: a sphere off the optical axis images as an ellipse whose
   centre lies outwards of the image of the sphere's centre (the paper's feature). With the
   camera known, the detector fits the exact image of a sphere (a cone of rays of angular
   radius alpha around the centre's direction) to the edge points and reports the image of
   the centre (:func:`fit_sphere_image`); a circle fit would also be biased on large balls
   cut by the image edge.

``method = "hough"`` is the paper's Hough-circle detector (``cv2.HoughCircles`` on the
blurred colour mask), kept as the reference it replaces. With ``tracking`` the search
starts in a window around the last detection and falls back to the full frame.

Pixel coordinates follow :class:`visform.camera.Camera`: the image spans ``[0, W] x [0, H]``,
pixel column j has its centre at ``m = j + 0.5``.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import NamedTuple

import numpy as np

from visform.camera import Camera
from visform.geometry import Array
from visform.vision import kernels, require_cv2

N_RAYS = 64


class Detection(NamedTuple):
    found: bool
    center: Array  # (m, n) px: the image of the ball's centre (corrected with a camera), NaN if not found
    radius: float  # px, of the fitted circle
    confidence: float  # 0..1
    center_fit: Array  # (m, n) px: the centre of the fitted circle, before the perspective correction


NOT_FOUND = Detection(False, np.array([np.nan, np.nan]), float("nan"), 0.0, np.array([np.nan, np.nan]))


def _median(x: Array) -> float:
    k = len(x) // 2
    return float(np.partition(x, k)[k])


def _solve3(A: Array, b: Array) -> Array:
    """Solve a 3x3 system by Cramer's rule (numpy's solve costs ~50 us here); lstsq if singular."""
    with np.errstate(divide="ignore", invalid="ignore"):
        x = np.array(kernels._cramer3(*A.ravel().tolist(), *b.tolist()))
    return x if np.isfinite(x).all() else np.linalg.lstsq(A, b, rcond=None)[0]


def fit_circle(x: Array, y: Array, iterations: int = 5) -> tuple[float, float, float, Array]:
    """Least-squares circle through points: algebraic (Kasa) start, geometric Gauss-Newton, MAD outliers out.

    Returns ``(xc, yc, r, inliers)``.
    """
    A = np.column_stack([x, y, np.ones_like(x)])
    b = x * x + y * y
    sol = _solve3(A.T @ A, A.T @ b)
    xc, yc = sol[0] / 2, sol[1] / 2
    r = np.sqrt(max(sol[2] + xc * xc + yc * yc, 1e-12))
    keep = np.ones(len(x), bool)
    for it in range(iterations):
        dx, dy = x - xc, y - yc
        d = np.hypot(dx, dy)
        res = d - r
        if it >= 1:
            mad = _median(np.abs(res[keep] - _median(res[keep]))) + 1e-3
            keep = np.abs(res) < 3.0 * 1.4826 * mad + 0.05
            if keep.sum() < 6:
                keep[:] = True
        dk = np.maximum(d[keep], 1e-9)
        Jm = np.column_stack([-dx[keep] / dk, -dy[keep] / dk, -np.ones(keep.sum())])
        step = _solve3(Jm.T @ Jm, -(Jm.T @ res[keep]))
        xc, yc, r = xc + step[0], yc + step[1], r + step[2]
    return float(xc), float(yc), float(abs(r)), keep


def fit_sphere_image(camera: Camera, m: Array, n: Array, center0: Array, radius0: float,
                     iterations: int = 3) -> tuple[Array, float, Array]:
    """Fit the exact image of a sphere to silhouette points (pixels); returns (centre px, alpha, inliers).

    The silhouette of a sphere is the cone of rays at the angle ``alpha`` (its angular
    radius) around the direction ``w`` of its centre: ``d_i . w = cos(alpha)`` for unit rays
    ``d_i``. Gauss-Newton on ``(p, q, c = cos alpha)`` with ``w ~ (p, q, 1)`` on the residual
    ``(d_i . w - c) f / sin(alpha)`` (about pixels), outliers out at 3 MADs. The image of the
    centre is ``(p, q)`` itself: no radius of the ball is needed, and the outward shift of the
    ellipse's centre never enters.
    """
    f = 0.5 * (camera.fx + camera.fy)
    s0 = camera.normalize(center0)
    p, q, c, keep = kernels.sphere_fit(m, n, camera.fx, camera.fy, camera.cx, camera.cy, s0[0], s0[1],
                                       np.cos(np.arctan(radius0 / f)), iterations)
    return camera.to_pixel([p, q]), float(np.arccos(c)), keep


@dataclass
class BallDetector:
    """Finds the ball in RGB frames; keep one per camera (tracking state)."""

    camera: Camera | None = None  # needed for the perspective correction
    method: str = "contour"  # or "hough"
    hsv_lo: tuple[int, int, int] = (5, 120, 70)  # OpenCV HSV, H in 0..179: orange
    hsv_hi: tuple[int, int, int] = (25, 255, 255)
    min_area_px: float = 20.0
    tracking: bool = True
    _last: tuple[float, float, float] | None = field(default=None, repr=False)

    def __post_init__(self) -> None:
        if self.method not in ("contour", "hough"):
            raise ValueError(f"method must be 'contour' or 'hough', got {self.method!r}")
        cv2 = require_cv2()
        self._kernel = cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (3, 3))
        ang = np.linspace(0, 2 * np.pi, N_RAYS, endpoint=False)
        self._dirs = np.column_stack([np.cos(ang), np.sin(ang)])

    def reset(self) -> None:
        self._last = None

    def detect(self, rgb: Array) -> Detection:
        """Detect the ball in one frame (H, W, 3) uint8 RGB."""
        H, W = rgb.shape[:2]
        if self.tracking and self._last is not None and self.method == "contour":
            # first try the edge search around the last circle itself (no segmentation)
            m, n, r = self._last
            det = self._refine(rgb, m - 0.5, n - 0.5, r, np.pi * r * r)
            if det.found and np.hypot(*(det.center_fit - (m, n))) > 1.0:  # moved: search again from there
                m2, n2 = det.center_fit
                det = self._refine(rgb, m2 - 0.5, n2 - 0.5, det.radius, np.pi * det.radius**2)
            if det.found and det.confidence > 0.8 and abs(det.radius - r) < 0.2 * r + 2:
                self._last = (*det.center_fit, det.radius)
                return det
            half = 2.0 * r + 12
            j0, j1 = max(int(m - half), 0), min(int(m + half) + 1, W)
            i0, i1 = max(int(n - half), 0), min(int(n + half) + 1, H)
            if j1 - j0 > 8 and i1 - i0 > 8:
                det = self._detect_in(rgb, j0, i0, j1, i1)
                if det.found and self._inside_window(det, j0, i0, j1, i1, W, H):
                    self._last = (*det.center_fit, det.radius)
                    return det
        det = self._detect_in(rgb, 0, 0, W, H)
        self._last = (*det.center_fit, det.radius) if det.found else None
        return det

    @staticmethod
    def _inside_window(det: Detection, j0, i0, j1, i1, W, H) -> bool:
        # the whole circle lies in the window (or the window reaches the image edge there)
        m, n = det.center_fit
        r = det.radius + 2
        return ((m - r >= j0 or j0 == 0) and (m + r <= j1 or j1 == W)
                and (n - r >= i0 or i0 == 0) and (n + r <= i1 or i1 == H))

    def _detect_in(self, rgb: Array, j0: int, i0: int, j1: int, i1: int) -> Detection:
        cv2 = require_cv2()
        roi = rgb[i0:i1, j0:j1]
        # the coarse search runs at half resolution on large windows (4x fewer pixels)
        scale = 2 if roi.shape[0] * roi.shape[1] > 40_000 else 1
        small = cv2.resize(roi, (roi.shape[1] // 2, roi.shape[0] // 2), interpolation=cv2.INTER_NEAREST) if scale > 1 else roi
        hsv = cv2.cvtColor(small, cv2.COLOR_RGB2HSV)
        mask = cv2.inRange(hsv, self.hsv_lo, self.hsv_hi)
        mask = cv2.morphologyEx(mask, cv2.MORPH_OPEN, self._kernel)
        if self.method == "hough":
            return self._hough(cv2.inRange(cv2.cvtColor(roi, cv2.COLOR_RGB2HSV), self.hsv_lo, self.hsv_hi), j0, i0)
        contours, _ = cv2.findContours(mask, cv2.RETR_EXTERNAL, cv2.CHAIN_APPROX_NONE)
        best, area = None, 0.0
        for c in contours:
            a = cv2.contourArea(c)
            if a > area:
                best, area = c, a
        area *= scale * scale
        if best is None or area < self.min_area_px:
            return NOT_FOUND
        # coarse circle: algebraic fit to the contour points off the frame border (a cut ball
        # keeps its true radius), in frame coordinates
        pts = best[:, 0, :].astype(float) * scale + [j0, i0]
        H, W = rgb.shape[:2]
        inner = (pts[:, 0] > scale) & (pts[:, 0] < W - 1 - scale) & (pts[:, 1] > scale) & (pts[:, 1] < H - 1 - scale)
        if inner.sum() >= 5:
            cm, cn, r0, _ = fit_circle(pts[inner, 0], pts[inner, 1], iterations=0)
        else:
            (cm, cn), r0 = cv2.minEnclosingCircle(pts.astype(np.float32))
        if not np.isfinite([cm, cn, r0]).all() or r0 > 2 * max(H, W):
            return NOT_FOUND
        return self._refine(rgb, cm, cn, max(r0 + 0.5 * (scale - 1), 2.0), area)

    def _refine(self, rgb, gm, gn, r0, area) -> Detection:
        """Sub-pixel edge points along rays, circle fit, perspective correction (steps 3-5).

        ``(gm, gn, r0)``: the coarse circle in frame coordinates (pixel centres at integers).
        """
        cv2 = require_cv2()
        H, W = rgb.shape[:2]
        band = 5.0 + 0.1 * r0  # how far the coarse radius may be off
        reach = r0 + band + 2.0
        c0, c1 = max(int(gm - reach), 0), min(int(gm + reach) + 2, W)
        r0_, r1_ = max(int(gn - reach), 0), min(int(gn + reach) + 2, H)
        if c1 - c0 < 3 or r1_ - r0_ < 3:
            return NOT_FOUND
        crop = rgb[r0_:r1_, c0:c1]
        contrast = cv2.subtract(crop[..., 0], crop[..., 2], dtype=cv2.CV_64F)  # R - B
        r_first = max(r0 - band, 0.5)
        nk = int(np.ceil((r0 + band - r_first) / kernels.STEP))
        ex, ey, ok = kernels.edge_points(contrast, gm, gn, r_first, nk, self._dirs, W, H, c0, r0_)
        if ok.sum() < 8:
            return NOT_FOUND
        xc, yc, r, inl = fit_circle(ex[ok], ey[ok], iterations=0 if self.camera is not None else 5)
        if not np.isfinite([xc, yc, r]).all() or r <= 0:
            return NOT_FOUND
        center_fit = np.array([xc + 0.5, yc + 0.5])  # to the camera's pixel convention
        center = center_fit
        if self.camera is not None:
            center, _, inl = fit_sphere_image(self.camera, ex[ok] + 0.5, ey[ok] + 0.5, center_fit, r)
        conf = float(ok.sum() / N_RAYS) * float(inl.mean()) * min(1.0, area / (np.pi * r * r) + 0.2)
        return Detection(True, center, r, float(np.clip(conf, 0, 1)), center_fit)

    def _hough(self, mask: Array, j0: int, i0: int) -> Detection:
        cv2 = require_cv2()
        blur = cv2.GaussianBlur(mask, (9, 9), 2)
        circles = cv2.HoughCircles(blur, cv2.HOUGH_GRADIENT, dp=1, minDist=20, param1=100, param2=15,
                                   minRadius=4, maxRadius=200)
        if circles is None:
            return NOT_FOUND
        m, n, r = circles[0, 0]
        c = np.array([m + j0 + 0.5, n + i0 + 0.5])
        return Detection(True, c, float(r), 1.0, c)
