"""Independent vectorized numpy forms of visform.vision.kernels' loop kernels (the references of
tests/test_vision.py and tests/test_scene.py): the same equations, written with whole-array operations."""

from __future__ import annotations

import numpy as np

# the detector's constants, written out (a changed constant in visform.vision.kernels must show as a difference)
STEP = 0.25  # px between samples along a ray
N_LEVEL = 8  # samples at each end of a ray for the inside and outside levels
MIN_CONTRAST = 20.0


def _bilinear_ref(img: np.ndarray, x: np.ndarray, y: np.ndarray) -> np.ndarray:
    """Bilinear interpolation with replicated borders (pixel centres at integer coordinates)."""
    H, W = img.shape
    x = np.clip(x, 0.0, W - 1.0)
    y = np.clip(y, 0.0, H - 1.0)
    x0 = np.minimum(np.floor(x).astype(np.int64), W - 2) if W > 1 else np.zeros(x.shape, np.int64)
    y0 = np.minimum(np.floor(y).astype(np.int64), H - 2) if H > 1 else np.zeros(y.shape, np.int64)
    fx, fy = x - x0, y - y0
    x1, y1 = np.minimum(x0 + 1, W - 1), np.minimum(y0 + 1, H - 1)
    return (img[y0, x0] * (1 - fx) + img[y0, x1] * fx) * (1 - fy) + (img[y1, x0] * (1 - fx) + img[y1, x1] * fx) * fy


def edge_points_ref(contrast, gm, gn, r_first, nk, dirs, W, H, ox, oy):
    """Sub-pixel silhouette points along rays (frame coordinates) and which rays gave one.

    ``contrast`` is the R - B channel of a crop at offset ``(ox, oy)``; rays start at
    ``(gm, gn)`` and are sampled at ``r_first + STEP k``, ``k < nk``. A ray's edge is its last
    crossing, downwards, of the level half-way between its first and last ``N_LEVEL`` samples.
    """
    radii = r_first + STEP * np.arange(nk)
    xs = gm - ox + dirs[:, :1] * radii
    ys = gn - oy + dirs[:, 1:] * radii
    prof = _bilinear_ref(contrast, xs, ys)
    inside = prof[:, :N_LEVEL].mean(axis=1)
    outside = prof[:, -N_LEVEL:].mean(axis=1)
    level = 0.5 * (inside + outside)
    above = prof > level[:, None]
    cross = above[:, :-1] & ~above[:, 1:]
    has = cross.any(axis=1)
    last = cross.shape[1] - 1 - np.argmax(cross[:, ::-1], axis=1)
    rows = np.arange(len(dirs))
    p0, p1 = prof[rows, last], prof[rows, last + 1]
    with np.errstate(divide="ignore", invalid="ignore"):
        r = radii[last] + (p0 - level) / (p0 - p1) * STEP
        ex = gm + dirs[:, 0] * r
        ey = gn + dirs[:, 1] * r
    off = (xs[:, -1] + ox < 0) | (xs[:, -1] + ox > W - 1) | (ys[:, -1] + oy < 0) | (ys[:, -1] + oy > H - 1)
    ok = has & (inside - outside > MIN_CONTRAST) & ~off & np.isfinite(r)
    ok &= (ex > 1.0) & (ex < W - 2.0) & (ey > 1.0) & (ey < H - 2.0)
    return ex, ey, ok


def composite_sphere_ref(img, C, P, R, L, color, fx, fy, cx, cy, i0, i1, j0, j1):
    """Composite a sphere's image into ``img[i0:i1, j0:j1]`` (uint8 RGB) in place (the renderer's step).

    Coverage ``clip(0.5 + F / |grad F|, 0, 1)`` of the conic ``F = u^T C u`` at the pixel centres (a
    first-order signed distance to the silhouette, px), Lambert shading ``0.45 + 0.55 max(n . L, 0)`` of
    the surface point the pixel's ray meets first (``L`` a unit vector towards the light).
    """
    mm = (np.arange(j0, j1) + 0.5)[None, :]
    nn = (np.arange(i0, i1) + 0.5)[:, None]
    gm = 2 * (C[0, 0] * mm + C[0, 1] * nn + C[0, 2])
    gn = 2 * (C[0, 1] * mm + C[1, 1] * nn + C[1, 2])
    F = 0.5 * (gm * mm + gn * nn) + C[0, 2] * mm + C[1, 2] * nn + C[2, 2]
    alpha = np.clip(0.5 + F / np.sqrt(gm * gm + gn * gn + 1e-24), 0.0, 1.0)
    dx = (mm - cx) / fx
    dy = (nn - cy) / fy
    a = dx * dx + dy * dy + 1
    b = dx * P[0] + dy * P[1] + P[2]
    tt = (b - np.sqrt(np.maximum(b * b - a * (P[0] * P[0] + P[1] * P[1] + P[2] * P[2] - R * R), 0.0))) / a
    ndotl = ((tt * dx - P[0]) * L[0] + (tt * dy - P[1]) * L[1] + (tt - P[2]) * L[2]) / R
    shade = 0.45 + 0.55 * np.clip(ndotl, 0.0, 1.0)
    patch = img[i0:i1, j0:j1].astype(np.float64)
    col = shade[..., None] * color
    img[i0:i1, j0:j1] = np.clip(patch + alpha[..., None] * (col - patch) + 0.5, 0, 255).astype(np.uint8)


def occluded_fraction_ref(world, poses, viewer, target, things, n_rays=48):
    """The occluded fraction as numpy computed it before the kernel (visform 0.x, scene.World.occluded_fraction): the
    bounding-sphere cull, every ray against every near object with scene.ray_hits."""
    from visform.vision.scene import bounding_spheres, ray_hits, segment_may_enter_cone

    pose = np.asarray(poses, float)[viewer]
    P = world.to_camera(pose, target.center)
    dist = np.linalg.norm(P)
    R = target.size[0]
    if P[2] <= 0 or dist <= R:
        return 0.0
    w = P / dist
    alpha = np.arcsin(R / dist)
    others = [th for th in things if th is not target and th.owner != viewer]
    if not others:
        return 0.0
    C, rho = bounding_spheres(others)
    Q = world.to_camera(pose, C)
    dq = np.linalg.norm(Q, axis=1)
    with np.errstate(invalid="ignore", divide="ignore"):
        ang = np.arccos(np.clip(Q @ w / np.maximum(dq, 1e-12), -1.0, 1.0))
        reach = np.where(dq > rho, np.arcsin(np.clip(rho / np.maximum(dq, 1e-12), 0.0, 1.0)), np.pi)
    near = (ang <= alpha + reach + 1e-9) & (dq - rho < dist)
    for j in np.flatnonzero(near):
        t = others[j]
        if t.shape == "cylinder":
            A, B = world.to_camera(pose, t.center), world.to_camera(pose, t.center + [0.0, 0.0, t.size[1]])
            near[j] = segment_may_enter_cone(A, B, t.size[0], w, alpha)
    if not near.any():
        return 0.0
    u = np.cross(w, [0.0, 1.0, 0.0] if abs(w[1]) < 0.9 else [1.0, 0.0, 0.0])
    u /= np.linalg.norm(u)
    v = np.cross(w, u)
    k = n_rays // 3
    ang = np.linspace(0, 2 * np.pi, k, endpoint=False)
    cos_a, sin_a = np.cos(ang)[:, None], np.sin(ang)[:, None]
    rays = [w[None]]
    for frac in (0.35, 0.65, 0.92):
        a = frac * alpha
        rays.append(np.cos(a) * w + np.sin(a) * (cos_a * u + sin_a * v))
    rays = np.concatenate(rays)
    o, dirs = world.ray_to_world(pose, rays)
    t_ball = ray_hits(target, o, dirs)
    hidden = np.zeros(len(rays), bool)
    for th, k in zip(others, near):
        if k:
            hidden |= ray_hits(th, o, dirs) < t_ball - 1e-9
    return float(hidden.mean())
