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
from visform.vision import kernels, require_cv2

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


@dataclass(frozen=True)
class Solid:
    """A convex polyhedron in the camera frame: vertices (V, 3); faces as index arrays, one (nf, k)
    array per face size k."""

    vertices: Array
    faces: tuple[Array, ...]
    color: tuple[int, int, int]
    prism: bool = False  # faces[0] the sides, faces[1] the caps: the sides drawn as one silhouette

    @property
    def center(self) -> Array:
        return self.vertices.mean(axis=0)


@dataclass(frozen=True)
class Segment:
    """A thin rod (a mast) in the camera frame, from ``a`` to ``b`` (3,), of ``radius`` m: drawn as an
    anti-aliased line as wide as its image."""

    a: Array
    b: Array
    radius: float
    color: tuple[int, int, int]

    @property
    def center(self) -> Array:
        return 0.5 * (self.a + self.b)


_BOX_FACES = (np.array([(0, 2, 6, 4), (1, 3, 7, 5), (0, 1, 5, 4), (2, 3, 7, 6), (0, 1, 3, 2), (4, 5, 7, 6)]),)


def box_faces() -> tuple[Array, ...]:
    """Faces of the box whose vertex k has the signs of bits (x: 1, y: 2, z: 4) of k."""
    return _BOX_FACES


_CYL: dict[int, tuple[Array, ...]] = {}


def cylinder_faces(n: int) -> tuple[Array, ...]:
    """Faces of a prism with bottom ring vertices 0..n-1 and top ring n..2n-1: n quads, two n-gons."""
    if n not in _CYL:
        k = np.arange(n)
        _CYL[n] = (np.column_stack([k, (k + 1) % n, n + (k + 1) % n, n + k]), np.stack([k, n + k]))
    return _CYL[n]


NEAR = 0.02  # m: solids are clipped at Z = NEAR


def clip_near(poly: Array, near: float = NEAR) -> Array:
    """Clip a convex polygon (K, 3), camera frame, to ``Z >= near`` (Sutherland-Hodgman, one plane)."""
    inside = poly[:, 2] >= near
    if inside.all():
        return poly
    out = []
    K = len(poly)
    for k in range(K):
        a, b = poly[k], poly[(k + 1) % K]
        if a[2] >= near:
            out.append(a)
        if (a[2] >= near) != (b[2] >= near):
            t = (near - a[2]) / (b[2] - a[2])
            out.append(a + t * (b - a))
    return np.array(out) if out else np.zeros((0, 3))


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
        self._sky = np.ascontiguousarray(
            np.broadcast_to(sky[: self._row0, None, :], (self._row0, cam.width, 3)).astype(np.uint8)
        )
        # one period of the checker, 100 texels per metre, tiled by BORDER_WRAP
        self._ppm = 100.0 / self.checker_m
        n = 200
        ii, jj = np.meshgrid(np.arange(n), np.arange(n), indexing="ij")
        check = ((ii // 100) + (jj // 100)) % 2
        tex = np.where(check[..., None], 150.0, 95.0) * np.array([1.0, 0.97, 0.92])
        self._tex = cv2.GaussianBlur(tex.astype(np.uint8), (0, 0), 1.0)
        # far away the floor fades to a uniform grey (no moire): weights by row
        yf = np.maximum(y[self._row0 :], 1e-6)
        fade = np.clip(self.camera_height / yf / 15.0, 0, 1).astype(np.float32)
        nf = cam.height - self._row0
        # the floor is drawn at a quarter of the resolution, then resized (about 16x cheaper)
        self._half = ((cam.width + 3) // 4, (nf + 3) // 4)
        fade = fade[::4][: self._half[1]]
        self._fade = (
            np.ascontiguousarray(np.broadcast_to((1 - fade)[:, None], self._half[::-1])),
            np.ascontiguousarray(np.broadcast_to(fade[:, None], self._half[::-1])),
        )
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
            img[self._row0 :] = cv2.resize(floor, (cam.width, nf), interpolation=cv2.INTER_LINEAR)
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
        kernels.composite_sphere(img, np.ascontiguousarray(C, float), np.ascontiguousarray(P, float), float(s.radius),
                                 np.ascontiguousarray(self._L, float), np.asarray(s.color, float), float(cam.fx),
                                 float(cam.fy), float(cam.cx), float(cam.cy), i0, i1, j0, j1)

    def draw_solid(self, img: Array, s: Solid) -> None:
        """Composite a convex solid into the image in place: its front faces, Lambert-shaded, anti-aliased."""
        cv2 = require_cv2()
        cam = self.camera
        V = np.asarray(s.vertices, float)
        if (V[:, 2] < NEAR).all():
            return
        all_front = (V[:, 2] >= NEAR).all()
        if all_front:  # pixel m -> OpenCV's coordinate m - 0.5 (pixel centres at integers), 4 fractional bits
            uv = np.column_stack([cam.fx * V[:, 0] / V[:, 2] + cam.cx - 0.5, cam.fy * V[:, 1] / V[:, 2] + cam.cy - 0.5])
            lo, hi = uv.min(axis=0), uv.max(axis=0)
            if hi[0] < -1 or hi[1] < -1 or lo[0] > cam.width or lo[1] > cam.height:
                return  # outside the image
            UV = np.round(np.clip(uv, -1e5, 1e5) * 16).astype(np.int32)
        c0 = V.mean(axis=0)
        col = np.asarray(s.color, float)
        for g, F in enumerate(s.faces):
            P = V[F]  # (nf, k, 3)
            a, b = P[:, 1] - P[:, 0], P[:, 2] - P[:, 0]
            n = np.column_stack(
                [
                    a[:, 1] * b[:, 2] - a[:, 2] * b[:, 1],
                    a[:, 2] * b[:, 0] - a[:, 0] * b[:, 2],
                    a[:, 0] * b[:, 1] - a[:, 1] * b[:, 0],
                ]
            )
            mid = P.sum(axis=1) / P.shape[1]
            n *= np.sign(np.einsum("ij,ij->i", n, mid - c0))[:, None]  # outwards
            front = np.einsum("ij,ij->i", n, P[:, 0]) < 0  # facing the camera (at the origin)
            shade = 0.45 + 0.55 * np.maximum(n @ self._L / (np.linalg.norm(n, axis=1) + 1e-300), 0.0)
            if s.prism and g == 0 and all_front:
                # a prism's sides: their silhouette, the convex hull of all vertices, in one fill
                # (caps drawn after), shaded as the side that faces the camera most
                k = np.argmin(
                    np.einsum("ij,ij->i", n, P[:, 0]) / (np.linalg.norm(n, axis=1) * np.linalg.norm(P[:, 0], axis=1))
                )
                cv2.fillConvexPoly(img, cv2.convexHull(UV), (shade[k] * col).tolist(), cv2.LINE_AA, 4)
                continue
            for f in np.flatnonzero(front):
                color = (shade[f] * col).tolist()
                if all_front:
                    pts = UV[F[f]]
                else:
                    Q = clip_near(P[f])
                    if len(Q) < 3:
                        continue
                    uv = np.column_stack(
                        [cam.fx * Q[:, 0] / Q[:, 2] + cam.cx - 0.5, cam.fy * Q[:, 1] / Q[:, 2] + cam.cy - 0.5]
                    )
                    pts = np.round(np.clip(uv, -1e5, 1e5) * 16).astype(np.int32)
                cv2.fillConvexPoly(img, pts, color, cv2.LINE_AA, 4)

    def draw_marker(self, img: Array, corners: Array, pattern: Array) -> None:
        """Composite a flat square marker in place: ``pattern`` (k, k) uint8 warped onto the image of its
        corners ``corners`` (4, 3, camera frame, in the pattern's order: top-left, top-right, bottom-right,
        bottom-left), with a white margin of a quarter of its side around it (as printed)."""
        cv2 = require_cv2()
        cam = self.camera
        P = np.asarray(corners, float)
        if (P[:, 2] < NEAR).any():
            return
        k = pattern.shape[0]
        m = k // 4
        tex = cv2.copyMakeBorder(pattern, m, m, m, m, cv2.BORDER_CONSTANT, value=255)
        c = P.mean(axis=0)
        outer = c + (P - c) * (k + 2 * m) / k  # the white margin's corners
        uv = np.column_stack(
            [cam.fx * outer[:, 0] / outer[:, 2] + cam.cx - 0.5, cam.fy * outer[:, 1] / outer[:, 2] + cam.cy - 0.5]
        ).astype(np.float32)
        n = tex.shape[0]
        src = np.array([[-0.5, -0.5], [n - 0.5, -0.5], [n - 0.5, n - 0.5], [-0.5, n - 0.5]], np.float32)
        H = cv2.getPerspectiveTransform(src, uv)
        h, w = img.shape[:2]
        warped = cv2.warpPerspective(tex, H, (w, h), flags=cv2.INTER_LINEAR)
        alpha = cv2.warpPerspective(np.full_like(tex, 255), H, (w, h), flags=cv2.INTER_LINEAR)
        a = alpha.astype(np.float32)[..., None] / 255.0
        img[:] = np.clip(img * (1 - a) + warped[..., None].astype(np.float32) * 0.9 * a + 0.5, 0, 255).astype(np.uint8)

    def draw_segment(self, img: Array, s: Segment) -> None:
        """Composite a thin rod into the image in place (clipped at Z = NEAR), its width its image's."""
        cv2 = require_cv2()
        cam = self.camera
        P = clip_near(np.array([s.a, s.b, s.b]))  # a degenerate triangle: the clipped segment's ends
        if len(P) < 2:
            return
        a, b = P[0], P[-1] if np.abs(P[-1] - P[0]).sum() > 0 else P[1]
        z = max(min(a[2], b[2]), NEAR)
        width = max(int(round(2 * s.radius * 0.5 * (cam.fx + cam.fy) / z)), 1)
        pa = (cam.fx * a[0] / a[2] + cam.cx - 0.5, cam.fy * a[1] / a[2] + cam.cy - 0.5)
        pb = (cam.fx * b[0] / b[2] + cam.cx - 0.5, cam.fy * b[1] / b[2] + cam.cy - 0.5)
        pa, pb = np.clip(pa, -1e5, 1e5), np.clip(pb, -1e5, 1e5)
        cv2.line(
            img,
            tuple(np.round(pa * 16).astype(int).tolist()),
            tuple(np.round(pb * 16).astype(int).tolist()),
            (0.8 * np.asarray(s.color, float)).tolist(),
            width,
            cv2.LINE_AA,
            4,
        )

    def render(self, spheres: list[Sphere], pose: Array | None = None) -> Array:
        """The frame: background from ``pose``, the spheres far to near, blur, noise."""
        return self.render_scene(spheres, pose)

    def render_scene(self, objects: list, pose: Array | None = None) -> Array:
        """The frame of a whole scene: background from ``pose``, spheres and convex solids (camera frame)
        drawn far to near (painter's order by the distance to each object's centre: exact for convex
        objects that do not interpenetrate and are not long compared with their gaps), blur, noise."""
        cv2 = require_cv2()
        img = self.background(pose)
        for o in sorted(objects, key=lambda o: -float(np.linalg.norm(o.center))):
            if isinstance(o, Sphere):
                self.draw_sphere(img, o)
            elif isinstance(o, Segment):
                self.draw_segment(img, o)
            else:
                self.draw_solid(img, o)
        if self.blur_sigma_px > 0:
            img = cv2.GaussianBlur(img, (0, 0), self.blur_sigma_px)
        out = img
        if self._bank is not None:
            h, w = out.shape[:2]
            oi, oj = self._rng.integers(0, 64, 2)
            out = cv2.add(out, self._bank[0][oi : oi + h, oj : oj + w])
            out = cv2.subtract(out, self._bank[1][oi : oi + h, oj : oj + w])
        return out
