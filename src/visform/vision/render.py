"""A fast, dependency-light renderer of what a follower's pinhole camera sees.

The ball is drawn from the exact image of a sphere: the cone of rays tangent to a
sphere of radius R centred at P (camera frame) is ``d^T (P P^T - (|P|^2 - R^2) I) d = 0``,
a conic; in pixels ``C = K^-T (P P^T - (|P|^2 - R^2) I) K^-1``. Each pixel's coverage is
``clip(0.5 + F / |grad F|, 0, 1)`` with ``F = u^T C u`` (first-order signed distance to the
silhouette, in pixels), so edges are anti-aliased to sub-pixel accuracy. Inside, Lambert
shading of the true surface normal. Behind it: a sky gradient and a checkered floor seen in
true perspective from the follower's pose, optional coloured distractor spheres, Gaussian
blur and sensor noise (from a seeded bank).

Pixel convention (as :class:`visform.camera.Camera`): the image spans ``[0, width] x [0, height]``,
pixel ``(row i, column j)`` covers ``[j, j+1] x [i, i+1]``, its centre is ``(j + 0.5, i + 0.5)``.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from visform.camera import Camera
from visform.geometry import Array
from visform.vision import require_cv2

ORANGE = (255, 110, 20)
DISTRACTOR_COLORS = ((40, 90, 230), (40, 170, 60), (200, 200, 210), (150, 60, 170))


@dataclass(frozen=True)
class Sphere:
    center: tuple[float, float, float]  # camera frame (X right, Y down, Z forward), m
    radius: float  # m
    color: tuple[int, int, int] = ORANGE


def sphere_conic(camera: Camera, center: Array, radius: float) -> Array:
    """The 3x3 pixel conic of a sphere's image; ``u^T C u > 0`` inside (with the ball in front)."""
    P = np.asarray(center, float)
    C = np.outer(P, P) - (P @ P - radius**2) * np.eye(3)
    Kinv = np.array([[1 / camera.fx, 0, -camera.cx / camera.fx], [0, 1 / camera.fy, -camera.cy / camera.fy], [0, 0, 1]])
    return Kinv.T @ C @ Kinv


def conic_value(C: Array, m: Array, n: Array) -> tuple[Array, Array, Array]:
    """``F = u^T C u`` at pixels ``u = (m, n, 1)`` and its gradient ``(dF/dm, dF/dn)`` (broadcast)."""
    gm = 2 * (C[0, 0] * m + C[0, 1] * n + C[0, 2])
    gn = 2 * (C[0, 1] * m + C[1, 1] * n + C[1, 2])
    return 0.5 * (gm * m + gn * n) + C[0, 2] * m + C[1, 2] * n + C[2, 2], gm, gn


def conic_bbox(C: Array) -> tuple[float, float, float, float] | None:
    """``(m0, m1, n0, n1)``: bounding box of an ellipse conic (from its dual), None if not an ellipse."""
    try:
        D = np.linalg.inv(C)
    except np.linalg.LinAlgError:
        return None
    if D[2, 2] == 0:
        return None
    D = D / D[2, 2]
    dm = D[0, 2] ** 2 - D[0, 0]
    dn = D[1, 2] ** 2 - D[1, 1]
    if dm < 0 or dn < 0:
        return None
    return D[0, 2] - np.sqrt(dm), D[0, 2] + np.sqrt(dm), D[1, 2] - np.sqrt(dn), D[1, 2] + np.sqrt(dn)


def conic_center(C: Array) -> Array:
    """Centre ``(m, n)`` of the ellipse of a conic: ``-A^-1 b`` with ``A = C[:2, :2]``, ``b = C[:2, 2]``."""
    return -np.linalg.solve(C[:2, :2], C[:2, 2])


@dataclass
class Renderer:
    """Renders RGB frames (H, W, 3) uint8 of the scene in front of a follower's camera."""

    camera: Camera
    noise_sigma: float = 2.0  # sensor noise, grey levels
    blur_sigma_px: float = 0.0
    camera_height: float = 0.25  # optical centre above the floor, m
    checker_m: float = 0.5
    light: tuple[float, float, float] = (0.35, -1.0, -0.6)  # towards the light, camera frame
    seed: int = 0
    _bank: tuple | None = field(default=None, repr=False)
    _rays: tuple | None = field(default=None, repr=False)

    def __post_init__(self) -> None:
        cv2 = require_cv2()
        cam = self.camera
        rng = np.random.default_rng(self.seed)
        self._rng = rng
        pad = 64
        if self.noise_sigma > 0:
            noise = rng.normal(0, self.noise_sigma, (cam.height + pad, cam.width + pad, 3))
            self._bank = (np.clip(noise, 0, 255).astype(np.uint8), np.clip(-noise, 0, 255).astype(np.uint8))
        # the horizon (y = 0) is the row through cy: sky above, floor below
        self._row0 = int(np.clip(np.ceil(cam.cy), 0, cam.height))
        y = (np.arange(cam.height) + 0.5 - cam.cy) / cam.fy
        sky = np.clip(0.6 + 0.4 * (-y), 0.4, 1.0)[:, None] * np.array([140, 175, 210])
        self._sky = np.ascontiguousarray(np.broadcast_to(sky[: self._row0, None, :], (self._row0, cam.width, 3))
                                         .astype(np.uint8))
        # one period of the checker, 100 texels per metre, tiled by BORDER_WRAP
        self._ppm = 100.0 / self.checker_m
        n = 200
        ii, jj = np.meshgrid(np.arange(n), np.arange(n), indexing="ij")
        check = ((ii // 100) + (jj // 100)) % 2
        tex = np.where(check[..., None], 150.0, 95.0) * np.array([1.0, 0.97, 0.92])
        self._tex = cv2.GaussianBlur(tex.astype(np.uint8), (0, 0), 1.0)
        # far away the floor fades to a uniform grey (no moire): weights by row
        yf = np.maximum(y[self._row0:], 1e-6)
        fade = np.clip(self.camera_height / yf / 15.0, 0, 1).astype(np.float32)
        nf = cam.height - self._row0
        # the floor is drawn at a quarter of the resolution, then resized (about 16x cheaper)
        self._half = ((cam.width + 3) // 4, (nf + 3) // 4)
        fade = fade[::4][: self._half[1]]
        self._fade = (np.ascontiguousarray(np.broadcast_to((1 - fade)[:, None], self._half[::-1])),
                      np.ascontiguousarray(np.broadcast_to(fade[:, None], self._half[::-1])))
        self._fog = np.full(self._half[::-1] + (3,), (120, 116, 110), np.uint8)
        L = np.asarray(self.light, float)
        self._L = L / np.linalg.norm(L)

    # ---- background ----
    def background(self, pose: Array | None) -> Array:
        """Sky above the horizon, a checkered floor below seen from ``pose`` (x, y, theta), uint8 (H, W, 3)."""
        cv2 = require_cv2()
        cam = self.camera
        px, py, th = (0.0, 0.0, 0.0) if pose is None else pose
        c, s = np.cos(th), np.sin(th)
        # floor point (wx, wy) -> camera frame [X, Y, Z] = [s dx - c dy, h_c, c dx + s dy], (10)
        A = np.array([[s, -c, -s * px + c * py], [0, 0, self.camera_height], [c, s, -c * px - s * py]])
        K = np.array([[cam.fx / 4, 0, (cam.cx - 2.0) / 4], [0, cam.fy / 4, (cam.cy - 2.0 - self._row0) / 4], [0, 0, 1]])
        S = np.diag([1 / self._ppm, 1 / self._ppm, 1.0])
        H = K @ A @ S
        nf = cam.height - self._row0
        img = np.empty((cam.height, cam.width, 3), np.uint8)
        img[: self._row0] = self._sky
        if nf > 0:
            floor = cv2.warpPerspective(self._tex, H, self._half, flags=cv2.INTER_LINEAR, borderMode=cv2.BORDER_WRAP)
            floor = cv2.blendLinear(floor, self._fog, self._fade[0], self._fade[1])
            img[self._row0:] = cv2.resize(floor, (cam.width, nf), interpolation=cv2.INTER_LINEAR)
        return img

    # ---- spheres ----
    def draw_sphere(self, img: Array, s: Sphere) -> None:
        """Composite one sphere (in front of the camera) into the uint8 image, in place."""
        cam = self.camera
        P = np.asarray(s.center, float)
        if P[2] <= s.radius:
            return
        C = sphere_conic(cam, P, s.radius)
        box = conic_bbox(C)
        if box is None:
            return
        m0, m1, n0, n1 = box
        j0, j1 = max(int(np.floor(m0)) - 2, 0), min(int(np.ceil(m1)) + 2, cam.width)
        i0, i1 = max(int(np.floor(n0)) - 2, 0), min(int(np.ceil(n1)) + 2, cam.height)
        if j0 >= j1 or i0 >= i1:
            return
        # a row and a column of pixel centres, broadcast
        mm = (np.arange(j0, j1) + 0.5)[None, :]
        nn = (np.arange(i0, i1) + 0.5)[:, None]
        F, gm, gn = conic_value(C, mm, nn)
        alpha = np.clip(0.5 + F / np.sqrt(gm * gm + gn * gn + 1e-24), 0.0, 1.0)
        # Lambert shading of the visible surface point along each ray
        dx = (mm - cam.cx) / cam.fx
        dy = (nn - cam.cy) / cam.fy
        a = dx * dx + dy * dy + 1
        b = dx * P[0] + dy * P[1] + P[2]
        tt = (b - np.sqrt(np.maximum(b * b - a * (P @ P - s.radius**2), 0.0))) / a
        L = self._L / s.radius
        ndotl = (tt * dx - P[0]) * L[0] + (tt * dy - P[1]) * L[1] + (tt - P[2]) * L[2]
        shade = 0.45 + 0.55 * np.clip(ndotl, 0.0, 1.0)
        color = shade[..., None] * np.asarray(s.color, np.float32)
        patch = img[i0:i1, j0:j1].astype(np.float32)
        img[i0:i1, j0:j1] = np.clip(patch + alpha[..., None] * (color - patch) + 0.5, 0, 255).astype(np.uint8)

    def render(self, spheres: list[Sphere], pose: Array | None = None) -> Array:
        """The frame: background from ``pose``, the spheres far to near, blur, noise."""
        cv2 = require_cv2()
        img = self.background(pose)
        for s in sorted(spheres, key=lambda s: -np.linalg.norm(s.center)):
            self.draw_sphere(img, s)
        if self.blur_sigma_px > 0:
            img = cv2.GaussianBlur(img, (0, 0), self.blur_sigma_px)
        out = img
        if self._bank is not None:
            h, w = out.shape[:2]
            oi, oj = self._rng.integers(0, 64, 2)
            out = cv2.add(out, self._bank[0][oi:oi + h, oj:oj + w])
            out = cv2.subtract(out, self._bank[1][oi:oi + h, oj:oj + w])
        return out
