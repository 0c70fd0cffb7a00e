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

A camera with lens distortion (:attr:`visform.camera.Camera.distorted`): the search, the tracking and the circle fit
work in the raw image; the edge points are undistorted (:meth:`visform.camera.Camera.undistort`) before the sphere
fit, so the sphere's image is exact in the ideal pinhole image, and :attr:`Detection.center` is that image's pixel
(what the controller reads). Undistorting the edge points rather than the fitted centre: the lens bends the
silhouette unevenly across a ball, which moves a centre fitted in the raw image off the true one by up to tenths of
a pixel near the image's corners. Predictions (``predicted``) are in the pinhole image too.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Any, NamedTuple, Protocol

import numpy as np

from visform.camera import Camera
from visform.geometry import Array
from visform.vision import kernels, require_cv2

N_RAYS = 64


class Pixels(Protocol):
    """What the detector reads of a frame (H, W, 3) uint8 RGB: its shape and windows ``rgb[i0:i1, j0:j1]``. An array,
    or a :class:`visform.vision.render.Frame`, which renders the windows read (the same pixels as the whole frame)."""

    @property
    def shape(self) -> tuple[int, ...]: ...

    def __getitem__(self, key: Any, /) -> Array: ...


class Detection(NamedTuple):
    found: bool
    center: Array  # (m, n) px: the image of the ball's centre (corrected with a camera), NaN if not found
    radius: float  # px, of the fitted circle
    confidence: float  # 0..1
    center_fit: Array  # (m, n) px: the centre of the fitted circle, before the perspective correction
    residual: float = float("nan")  # px: 80th percentile of |silhouette point - fitted sphere image| (inliers)
    sphere_like: bool = True  # passed the shape test (residual, inliers)
    ambiguous: bool = False  # another sphere-like candidate passed the gate too


NOT_FOUND = Detection(False, np.array([np.nan, np.nan]), float("nan"), 0.0, np.array([np.nan, np.nan]))


def rgb_to_hsv(rgb) -> tuple[int, int, int]:
    """One RGB colour (0-255) in OpenCV's HSV (H 0-179, S and V 0-255)."""
    cv2 = require_cv2()
    h, s, v = cv2.cvtColor(np.array([[rgb]], np.uint8), cv2.COLOR_RGB2HSV)[0, 0]
    return int(h), int(s), int(v)


HUE_HALF_WIDTH = 8  # OpenCV hue units (2 degrees each)


def color_ranges(rgb) -> tuple[tuple[tuple[int, int, int], tuple[int, int, int]], ...]:
    """HSV thresholds of a ball's colour: hue +- 8 (16 degrees, wrapping at red), saturation at least
    half the ball's (and 60), value at least 0.3 of it (and 40, the shadowed side). One or two ranges."""
    h, sat, val = rgb_to_hsv(rgb)
    if sat < 80 or val < 60:
        raise ValueError(
            f"ball_color {tuple(rgb)}: too grey or dark to find by colour (HSV {h}, {sat}, {val}; "
            "needs S >= 80, V >= 60)"
        )
    s_lo, v_lo = max(60, sat // 2), max(40, int(0.3 * val))
    lo, hi = h - HUE_HALF_WIDTH, h + HUE_HALF_WIDTH
    if lo < 0:
        return ((0, s_lo, v_lo), (hi, 255, 255)), ((180 + lo, s_lo, v_lo), (179, 255, 255))
    if hi > 179:
        return ((lo, s_lo, v_lo), (179, 255, 255)), ((0, s_lo, v_lo), (hi - 180, 255, 255))
    return (((lo, s_lo, v_lo), (hi, 255, 255)),)


def contrast_weights(rgb) -> Array:
    """Weights (3,) of the colour-contrast channel ``w . rgb`` of a ball's colour: its chroma direction,
    scaled so that the ball against grey gives about its R - B for the paper's orange."""
    c = np.asarray(rgb, float)
    d = c - c.mean()
    return d / np.linalg.norm(d) * np.sqrt(2.0)


def _median(x: Array) -> float:
    k = len(x) // 2
    return float(np.partition(x, k)[k])


def _solve3(A: Array, b: Array) -> tuple[float, float, float]:
    """Solve a 3x3 system by Cramer's rule (numpy's solve costs ~50 us here); lstsq if singular."""
    with np.errstate(divide="ignore", invalid="ignore"):
        x = kernels.solve3(A, b)
    if math.isfinite(x[0]) and math.isfinite(x[1]) and math.isfinite(x[2]):
        return x
    u = np.linalg.lstsq(A, b, rcond=None)[0]
    return float(u[0]), float(u[1]), float(u[2])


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


def fit_sphere_image(
    camera: Camera, m: Array, n: Array, center0: Array, radius0: float, iterations: int = 3
) -> tuple[Array, float, Array]:
    """Fit the exact image of a sphere to silhouette points (pixels); returns (centre px, alpha, inliers).

    The silhouette of a sphere is the cone of rays at the angle ``alpha`` (its angular
    radius) around the direction ``w`` of its centre: ``d_i . w = cos(alpha)`` for unit rays
    ``d_i``. Gauss-Newton on ``(p, q, c = cos alpha)`` with ``w ~ (p, q, 1)`` on the residual
    ``(d_i . w - c) f / sin(alpha)`` (about pixels), outliers out at 3 MADs. The image of the
    centre is ``(p, q)`` itself: no radius of the ball is needed, and the outward shift of the
    ellipse's centre never enters.
    """
    fx, fy, cx, cy = float(camera.fx), float(camera.fy), float(camera.cx), float(camera.cy)
    f = 0.5 * (fx + fy)
    p, q, c, keep = kernels.sphere_fit(
        np.ascontiguousarray(m, float), np.ascontiguousarray(n, float), fx, fy, cx, cy, (float(center0[0]) - cx) / fx,
        (float(center0[1]) - cy) / fy, float(np.cos(np.arctan(radius0 / f))), int(iterations))
    return np.array([p * fx + cx, q * fy + cy]), float(np.arccos(c)), keep


def sphere_image_residual(camera: Camera, m: Array, n: Array, center: Array, alpha: float) -> Array:
    """Distance (px, about) of silhouette points to the image of a sphere with centre image ``center`` and
    angular radius ``alpha``: ``(d . w - cos alpha) f / sin alpha`` (the residual of :func:`fit_sphere_image`)."""
    d = kernels.unit_rays(np.ascontiguousarray(m, float), np.ascontiguousarray(n, float), float(camera.fx),
                          float(camera.fy), float(camera.cx), float(camera.cy))
    s = camera.normalize(center)
    w = np.array([s[0], s[1], 1.0]) / np.sqrt(s @ s + 1.0)
    f = 0.5 * (camera.fx + camera.fy)
    return (w @ d - np.cos(alpha)) * f / max(np.sin(alpha), 1e-12)


@dataclass
class BallDetector:
    """Finds the ball in RGB frames; keep one per camera (tracking state)."""

    camera: Camera | None = None  # needed for the perspective correction
    method: str = "contour"  # or "hough"
    hsv_lo: tuple[int, int, int] = (5, 120, 70)  # OpenCV HSV, H in 0..179: orange
    hsv_hi: tuple[int, int, int] = (25, 255, 255)
    min_area_px: float = 20.0
    tracking: bool = True
    ball_color: tuple[int, int, int] | None = (
        None  # RGB: thresholds and contrast derived from it (else hsv_lo/hi, R - B)
    )
    gate_px: float = 40.0  # a candidate must lie within gate_px + radius / 2 of the predicted position
    gate_radius_ratio: float = 1.15  # ... and its radius within this factor of the predicted radius
    max_candidates: int = 8
    min_split_radius_px: float = 6.0  # a blob that is not a sphere is searched for balls at least this big
    _last: tuple[float, float, float] | None = field(default=None, repr=False)

    def __post_init__(self) -> None:
        if self.method not in ("contour", "hough"):
            raise ValueError(f"method must be 'contour' or 'hough', got {self.method!r}")
        if self.ball_color is not None:
            self._ranges = color_ranges(self.ball_color)
            self._w = contrast_weights(self.ball_color)
        else:
            self._ranges = ((tuple(self.hsv_lo), tuple(self.hsv_hi)),)
            self._w = None  # R - B
        self.candidates: list[Detection] = []  # of the last full or window search (for the video)
        self.outside_gate: list[tuple[float, float, float]] = []  # blobs not refined: (m, n, r) coarse
        self._gate_now = self.gate_px
        self._ratio_now = self.gate_radius_ratio
        cv2 = require_cv2()
        self._kernel = cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (3, 3))
        ang = np.linspace(0, 2 * np.pi, N_RAYS, endpoint=False)
        self._dirs = np.column_stack([np.cos(ang), np.sin(ang)])

    def reset(self) -> None:
        self._last = None

    def detect(
        self,
        rgb: Pixels,
        predicted: Array | None = None,
        predicted_radius: float | None = None,
        gate: bool = True,
        gate_px: float | None = None,
        radius_ratio: float | None = None,
    ) -> Detection:
        """Detect the ball in one frame (H, W, 3) uint8 RGB; ``predicted`` and the centre found
        (:attr:`Detection.center`) in the ideal pinhole image (the raw image's pixels without distortion).

        Candidates are the blobs of the ball's colour whose silhouette is the image of a sphere
        (:meth:`shape_ok`). With ``predicted`` (m, n) px (and ``predicted_radius``), only those
        within the gate count: ``|c - predicted| <= gate_px + r / 2`` and the radius within
        ``gate_radius_ratio`` of the predicted one; of several the nearest to the prediction is
        taken and the detection marked ``ambiguous``. Without a prediction the tracked last
        detection serves as one (with ``tracking``); without either, the largest candidate is
        taken (``ambiguous`` when there are several). ``gate_px`` overrides the field for this call
        (``inf``: take the candidate nearest ``predicted`` wherever it is, as when acquiring), ``radius_ratio``
        ``gate_radius_ratio``. With a distorted camera the search works in the raw image (``predicted`` distorted
        there, the centre undistorted back; ``candidates`` and :attr:`Detection.center_fit` stay raw).
        """
        self._gate_now = self.gate_px if gate_px is None else float(gate_px)
        self._ratio_now = self.gate_radius_ratio if radius_ratio is None else float(radius_ratio)
        cam = self.camera
        if cam is None or not cam.distorted:
            return self._detect_raw(rgb, predicted, predicted_radius, gate)
        if predicted is not None:
            predicted = cam.distort(predicted)
        det = self._detect_raw(rgb, predicted, predicted_radius, gate)
        return det._replace(center=cam.undistort(det.center)) if det.found else det

    def _detect_raw(self, rgb: Pixels, predicted: Array | None, predicted_radius: float | None, gate: bool
                    ) -> Detection:
        """:meth:`detect` in the raw image's pixels (``predicted`` and the centre: with a distorted camera the
        raw image of the sphere's centre), under the gate :meth:`detect` set."""
        H, W = rgb.shape[:2]
        if predicted is not None and not np.isfinite(predicted).all():
            predicted = None
        if predicted is None and self.tracking and self._last is not None:
            predicted, predicted_radius = np.array(self._last[:2]), self._last[2]
        if predicted_radius is not None and not np.isfinite(predicted_radius):
            predicted_radius = None
        if self.method == "hough":
            det = self._detect_in(rgb, 0, 0, W, H)
            return det
        self.candidates = []
        if self.tracking and self._last is not None:
            det = self._track(rgb, self._last, predicted, predicted_radius, gate)
            if det is not None:
                return det
        cands = self.candidates_in(rgb, 0, 0, W, H, predicted if gate else None)
        self.candidates = cands
        det = self.choose(cands, predicted if gate else None, predicted_radius if gate else None)
        self._last = (*det.center_fit, det.radius) if det.found else None
        return det

    def _track(self, rgb: Pixels, last: tuple, predicted, predicted_radius, gate: bool) -> Detection | None:
        """The tracked ball: first the edge search around the last circle ``last`` itself (no segmentation), moved
        to the prediction; else the candidates of a window around it. None when neither finds it."""
        H, W = rgb.shape[:2]
        m, n, r = last
        if predicted is not None:
            m, n = predicted
            r = predicted_radius or r
        det = self._refine_near(rgb, m, n, r)
        if (
            det.found
            and det.sphere_like
            and det.confidence > 0.8
            and abs(det.radius - r) < 0.2 * r + 2
            and (not gate or self._in_gate(det, predicted, predicted_radius))
        ):
            self._last = (*det.center_fit, det.radius)
            return det
        half = 2.0 * r + 12 + (min(self._gate_now, 100.0) if gate else 0.0)
        j0, j1 = max(int(m - half), 0), min(int(m + half) + 1, W)
        i0, i1 = max(int(n - half), 0), min(int(n + half) + 1, H)
        if j1 - j0 > 8 and i1 - i0 > 8:
            cands = self.candidates_in(rgb, j0, i0, j1, i1, predicted if gate else None)
            det = self.choose(
                [c for c in cands if self._inside_window(c, j0, i0, j1, i1, W, H)],
                predicted if gate else None,
                predicted_radius if gate else None,
            )
            if det.found:
                self.candidates = cands
                self._last = (*det.center_fit, det.radius)
                return det
        return None

    def _refine_near(self, rgb: Pixels, m: float, n: float, r: float) -> Detection:
        """The edge search around the circle (m, n, r) px; where it finds the ball moved by more than 2 px, again
        from there."""
        det = self._refine(rgb, m - 0.5, n - 0.5, r, np.pi * r * r)
        if det.found and np.hypot(*(det.center_fit - (m, n))) > 2.0:  # moved: search again from there
            m2, n2 = det.center_fit
            det = self._refine(rgb, m2 - 0.5, n2 - 0.5, det.radius, np.pi * det.radius**2)
        return det

    def _in_gate(self, det: Detection, predicted, predicted_radius) -> bool:
        if predicted is None:
            return True
        if np.hypot(*(det.center - predicted)) > self._gate_now + 0.5 * det.radius:
            return False
        if predicted_radius is not None:
            q = det.radius / max(predicted_radius, 1e-9)
            ratio = self._ratio_now
            if not (1 / ratio <= q <= ratio):
                return False
        return True

    def choose(self, cands: list[Detection], predicted=None, predicted_radius=None) -> Detection:
        """The candidate taken: sphere-like, in the gate, nearest the prediction (largest without one);
        ``ambiguous`` when more than one passed."""
        ok = [c for c in cands if c.sphere_like and self._in_gate(c, predicted, predicted_radius)]
        if not ok:
            return NOT_FOUND
        if predicted is not None:
            best = min(ok, key=lambda c: float(np.hypot(*(c.center - predicted))))
        else:
            best = max(ok, key=lambda c: c.radius)
        return best._replace(ambiguous=len(ok) > 1)

    @staticmethod
    def _inside_window(det: Detection, j0, i0, j1, i1, W, H) -> bool:
        # the whole circle lies in the window (or the window reaches the image edge there)
        m, n = det.center_fit
        r = det.radius + 2
        return (
            (m - r >= j0 or j0 == 0)
            and (m + r <= j1 or j1 == W)
            and (n - r >= i0 or i0 == 0)
            and (n + r <= i1 or i1 == H)
        )

    def _mask(self, rgb_small: Array) -> Array:
        cv2 = require_cv2()
        hsv = cv2.cvtColor(rgb_small, cv2.COLOR_RGB2HSV)
        mask = None
        for lo, hi in self._ranges:
            m = cv2.inRange(hsv, lo, hi)
            mask = m if mask is None else cv2.bitwise_or(mask, m)
        assert mask is not None  # a colour has one or two ranges
        return mask

    def _detect_in(self, rgb: Pixels, j0: int, i0: int, j1: int, i1: int) -> Detection:
        """The chosen candidate of a window, without a gate (the largest sphere-like blob)."""
        if self.method == "hough":
            return self._hough(self._mask(rgb[i0:i1, j0:j1]), j0, i0)
        return self.choose(self.candidates_in(rgb, j0, i0, j1, i1))

    def candidates_in(
        self, rgb: Pixels, j0: int, i0: int, j1: int, i1: int, near: Array | None = None
    ) -> list[Detection]:
        """Every blob of the ball's colour in the window, refined and shape-tested (largest first).

        With ``near`` (the gate's centre), blobs that cannot reach the gate are not refined: their
        coarse circles go to ``outside_gate`` (m, n, r) instead."""
        cv2 = require_cv2()
        roi = rgb[i0:i1, j0:j1]
        # the coarse search runs at half resolution on large windows (4x fewer pixels)
        scale = 2 if roi.shape[0] * roi.shape[1] > 40_000 else 1
        small = (
            cv2.resize(roi, (roi.shape[1] // 2, roi.shape[0] // 2), interpolation=cv2.INTER_NEAREST)
            if scale > 1
            else roi
        )
        mask = cv2.morphologyEx(self._mask(small), cv2.MORPH_OPEN, self._kernel)
        contours, _ = cv2.findContours(mask, cv2.RETR_EXTERNAL, cv2.CHAIN_APPROX_NONE)
        blobs = sorted(((cv2.contourArea(c) * scale * scale, c) for c in contours), key=lambda x: -x[0])
        H, W = rgb.shape[:2]
        out = []
        self.outside_gate = []
        for area, best in blobs[: self.max_candidates]:
            if area < self.min_area_px:
                break
            if near is not None and np.isfinite(self._gate_now):
                x, y, w, h = cv2.boundingRect(best)
                lo = np.array([x, y], float) * scale + [j0, i0]
                hi = lo + np.array([w, h]) * scale
                gap = np.maximum(np.maximum(lo - near, near - hi), 0.0)
                if np.hypot(*gap) > self._gate_now + 2.0:  # no part of the blob inside the gate
                    self.outside_gate.append((*(0.5 * (lo + hi)), 0.25 * float(w + h) * scale))
                    continue
            # coarse circle: algebraic fit to the contour points off the frame border (a cut ball
            # keeps its true radius), in frame coordinates
            pts = best[:, 0, :].astype(float) * scale + [j0, i0]
            inner = (
                (pts[:, 0] > scale) & (pts[:, 0] < W - 1 - scale) & (pts[:, 1] > scale) & (pts[:, 1] < H - 1 - scale)
            )
            if inner.sum() >= 5:
                cm, cn, r0, _ = fit_circle(pts[inner, 0], pts[inner, 1], iterations=0)
            else:
                (cm, cn), r0 = cv2.minEnclosingCircle(pts.astype(np.float32))
            if not np.isfinite([cm, cn, r0]).all() or r0 > 2 * max(H, W):
                continue
            det = self._refine(rgb, cm, cn, max(r0 + 0.5 * (scale - 1), 2.0), area)
            if det.found and det.sphere_like and not 0.6 <= area / self._disc_area_in_frame(det, W, H) <= 1.6:
                det = det._replace(sphere_like=False)  # the blob does not fill the fitted disc
            if det.found:
                out.append(det)
            if not (det.found and det.sphere_like) and r0 >= 4:
                out.extend(self._split(rgb, mask, best, scale, j0, i0))
        return out

    _DISC = None

    @classmethod
    def _disc_area_in_frame(cls, det: Detection, W: int, H: int) -> float:
        """The area (px^2) of the fitted disc that lies inside the frame (256 sample points)."""
        if cls._DISC is None:
            g = (np.arange(16) + 0.5) / 8 - 1
            gx, gy = np.meshgrid(g, g)
            inside = gx**2 + gy**2 <= 1
            cls._DISC = np.column_stack([gx[inside], gy[inside]])
        p = det.center_fit + det.radius * cls._DISC
        f = np.mean((p[:, 0] >= 0) & (p[:, 0] <= W) & (p[:, 1] >= 0) & (p[:, 1] <= H))
        return max(np.pi * det.radius**2 * f, 1e-9)

    def _split(
        self, rgb: Pixels, mask: Array, contour: Array, scale: int, j0: int, i0: int, n: int = 3
    ) -> list[Detection]:
        """Sphere-like parts of a blob that is not one (a ball touching a box or another ball in the
        image): the blob's largest inscribed circles (the ``n`` highest local maxima of its distance
        transform), each refined and shape-tested, its radius within 25 % of the inscribed one."""
        cv2 = require_cv2()
        x, y, w, h = cv2.boundingRect(contour)
        blob = np.zeros((h + 2, w + 2), np.uint8)
        cv2.drawContours(blob, [contour - [x - 1, y - 1]], -1, 255, -1)
        blob &= np.pad(mask[y : y + h, x : x + w], 1)
        dist = cv2.distanceTransform(blob, cv2.DIST_L2, 5)
        peaks = (dist >= cv2.dilate(dist, np.ones((5, 5), np.uint8))) & (dist * scale >= self.min_split_radius_px)
        py, px = np.nonzero(peaks)
        order = np.argsort(-dist[py, px])
        out: list[Detection] = []
        tried: list[tuple] = []  # (m, n, r) px of the circles tried
        for k in order:
            if len(out) >= n or len(tried) >= 2 * n:
                break
            r_in = float(dist[py[k], px[k]]) * scale
            cm, cn = (px[k] + x - 1) * scale + j0 + 0.5 * (scale - 1), (py[k] + y - 1) * scale + i0 + 0.5 * (scale - 1)
            if any(np.hypot(cm - a, cn - b) < r for a, b, r in tried):
                continue  # inside a circle already tried
            tried.append((cm, cn, r_in))
            det = self._refine(rgb, cm, cn, r_in, np.pi * r_in**2)
            if det.found and det.sphere_like and abs(det.radius - r_in) < 0.25 * r_in + 2 and det.confidence >= 0.5:
                out.append(det)
        return out

    def _contrast(self, crop: Array) -> Array:
        cv2 = require_cv2()
        if self._w is None:
            return cv2.subtract(crop[..., 0], crop[..., 2], dtype=cv2.CV_64F)  # R - B
        return cv2.transform(crop.astype(np.float64), self._w.reshape(1, 3))

    def _refine(self, rgb: Pixels, gm, gn, r0, area) -> Detection:
        """Sub-pixel edge points along rays, circle fit, perspective correction, shape test (steps 3-5).

        ``(gm, gn, r0)``: the coarse circle in frame coordinates (pixel centres at integers).
        """
        H, W = rgb.shape[:2]
        band = 5.0 + 0.1 * r0  # how far the coarse radius may be off
        reach = r0 + band + 2.0
        c0, c1 = max(int(gm - reach), 0), min(int(gm + reach) + 2, W)
        r0_, r1_ = max(int(gn - reach), 0), min(int(gn + reach) + 2, H)
        if c1 - c0 < 3 or r1_ - r0_ < 3:
            return NOT_FOUND
        contrast = self._contrast(rgb[r0_:r1_, c0:c1])
        r_first = max(r0 - band, 0.5)
        nk = math.ceil((r0 + band - r_first) / kernels.STEP)
        ex, ey, ok = kernels.edge_points(contrast, float(gm), float(gn), float(r_first), nk, self._dirs, int(W), int(H),
                                         int(c0), int(r0_))
        n_ok = int(np.count_nonzero(ok))
        if n_ok < 8:
            return NOT_FOUND
        x, y = ex[ok], ey[ok]
        xc, yc, r, inl = fit_circle(x, y, iterations=0 if self.camera is not None else 5)
        if not (math.isfinite(xc) and math.isfinite(yc) and math.isfinite(r)) or r <= 0:
            return NOT_FOUND
        center_fit = np.array([xc + 0.5, yc + 0.5])  # to the camera's pixel convention
        center = center_fit
        if self.camera is not None:
            cam = self.camera
            m, n = x + 0.5, y + 0.5
            c0 = center_fit
            if cam.distorted:  # the sphere's image is exact in the ideal pinhole image (the module's docstring)
                u = cam.undistort(np.column_stack([np.concatenate([m, c0[:1]]), np.concatenate([n, c0[1:]])]))
                m, n, c0 = u[:-1, 0], u[:-1, 1], u[-1]
            center, alpha, inl = fit_sphere_image(cam, m, n, c0, r)
            res = sphere_image_residual(cam, m, n, center, alpha)
            if cam.distorted:
                center = cam.distort(center)  # back to the raw image, where the detector works (detect undistorts)
        else:
            res = np.hypot(x - xc, y - yc) - r
        if not (math.isfinite(center[0]) and math.isfinite(center[1])):
            return NOT_FOUND
        ri = np.abs(res[inl])
        k = int(0.8 * (len(ri) - 1))
        resid = float(np.partition(ri, k)[k]) if len(ri) >= 3 else float("inf")
        inl_frac = float(np.count_nonzero(inl) / len(inl))
        conf = float(n_ok / N_RAYS) * inl_frac * min(1.0, area / (np.pi * r * r) + 0.2)
        return Detection(True, center, r, min(max(conf, 0.0), 1.0), center_fit, resid,
                         self.shape_ok(resid, r, inl_frac, n_ok))

    @staticmethod
    def shape_ok(residual: float, radius: float, inlier_fraction: float, n_points: int) -> bool:
        """The silhouette is the image of a sphere: the 80th percentile of the inlying edge points' distance
        to the fitted sphere image within 0.4 px + 1 % of the radius, with 60 % of the points and at
        least 12 inliers, and a radius of 4 px at least.

        A box or a cylinder of the ball's size leaves its edge points spread over several per cent of
        the radius off any sphere image (a square's corners: 29 % of the fitted radius), too evenly for
        the 3-MAD rejection to remove them; a ball's edge points scatter by the sensor noise (about
        0.1 px), and where it touches another blob of its colour in the image the points on that side
        are outliers (up to 40 %)."""
        return (
            n_points * inlier_fraction >= 12
            and inlier_fraction >= 0.6
            and radius >= 4.0
            and residual <= 0.4 + 0.01 * radius
        )

    def _hough(self, mask: Array, j0: int, i0: int) -> Detection:
        cv2 = require_cv2()
        blur = cv2.GaussianBlur(mask, (9, 9), 2)
        circles = cv2.HoughCircles(
            blur, cv2.HOUGH_GRADIENT, dp=1, minDist=20, param1=100, param2=15, minRadius=4, maxRadius=200
        )
        if circles is None:
            return NOT_FOUND
        m, n, r = circles[0, 0]
        c = np.array([m + j0 + 0.5, n + i0 + 0.5])
        return Detection(True, c, float(r), 1.0, c)
