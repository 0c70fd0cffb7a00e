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


# ---- the renderer's draw planning and the detector's refinement as numpy computed them before their lean forms
# (visform 0.x, vision/scene.py camera_objects, vision/render.py items, vision/detect.py _refine): the lean forms must
# give the same numbers, bit for bit (tests/test_roi.py)


def world_to_camera_ref(world, pose, points):
    x, y, th = pose
    c, s = np.cos(th), np.sin(th)
    d = np.asarray(points, float)
    dx, dy = d[..., 0] - x, d[..., 1] - y
    return np.stack([s * dx - c * dy, world.camera_height - d[..., 2], c * dx + s * dy], axis=-1)


def _corners_ref(t):
    if t.shape == "box":
        l, w, h = t.size
        k = np.arange(8)
        local = np.column_stack(
            [np.where(k & 1, l / 2, -l / 2), np.where(k & 2, w / 2, -w / 2), np.where(k & 4, h / 2, -h / 2)])
        c, s = np.cos(t.yaw), np.sin(t.yaw)
        return t.center + local @ np.array([[c, s, 0], [-s, c, 0], [0, 0, 1]])
    r, h = t.size
    n = 8 if t.kind == "mast" else 24
    ang = np.linspace(0, 2 * np.pi, n, endpoint=False)
    ring = np.column_stack([r * np.cos(ang), r * np.sin(ang), np.zeros(n)])
    return t.center + np.concatenate([ring, ring + [0, 0, h]])


def camera_objects_ref(world, pose, things, viewer=None):
    """The objects in the camera frame of a robot at ``pose``, one Thing at a time, and the Things they came from."""
    from visform.vision.render import Segment, Solid, Sphere, box_faces, cylinder_faces

    objs, src = [], []
    cam = world.camera
    lo, hi = cam.normalize([0.0, 0.0]), cam.normalize([float(cam.width), float(cam.height)])
    planes = np.array([[1, 0, -lo[0]], [-1, 0, hi[0]], [0, 1, -lo[1]], [0, -1, hi[1]]], float)
    planes /= np.linalg.norm(planes, axis=1)[:, None]
    C = np.array([t.center if t.shape != "cylinder" else t.center + [0.0, 0.0, t.size[1] / 2] for t in things])
    rho = np.array([t.size[0] if t.shape == "sphere" else 0.5 * float(np.linalg.norm(t.size)) if t.shape == "box"
                    else float(np.hypot(t.size[0], t.size[1] / 2)) for t in things])
    P = world_to_camera_ref(world, pose, C)
    keep = (P[:, 2] + rho >= 0.02) & ~(P @ planes.T < -rho[:, None]).any(axis=1)
    for t, k in zip(things, keep):
        if not k or (viewer is not None and t.owner == viewer):
            continue
        if t.kind == "mast":
            a = world_to_camera_ref(world, pose, t.center)
            b = world_to_camera_ref(world, pose, t.center + [0.0, 0.0, t.size[1]])
            objs.append(Segment(a, b, t.size[0], t.color))
        elif t.shape == "sphere":
            Pt = world_to_camera_ref(world, pose, t.center)
            if Pt[2] <= t.size[0]:
                continue
            objs.append(Sphere(tuple(Pt), t.size[0], t.color))
        else:
            V = world_to_camera_ref(world, pose, _corners_ref(t))
            if (V[:, 2] <= 0).all():
                continue
            objs.append(Solid(V, box_faces(), t.color) if t.shape == "box"
                        else Solid(V, cylinder_faces(24), t.color, prism=True))
        src.append(t)
    return objs, src


def _box_ref(cam, lo_m, hi_m, lo_n, hi_n, margin):
    W, H = cam.width, cam.height
    j0 = int(min(max(np.floor(lo_m - margin), 0), W))
    j1 = int(min(max(np.ceil(hi_m + margin) + 1, 0), W))
    i0 = int(min(max(np.floor(lo_n - margin), 0), H))
    i1 = int(min(max(np.ceil(hi_n + margin) + 1, 0), H))
    return i0, i1, j0, j1


def sphere_box_ref(cam, s):
    """A sphere's draw's box (None: no draw) and conic, numpy's forms."""
    P = np.asarray(s.center, float)
    if P[2] <= s.radius:
        return None
    C = np.outer(P, P) - (P @ P - s.radius**2) * np.eye(3)
    Kinv = np.array([[1 / cam.fx, 0, -cam.cx / cam.fx], [0, 1 / cam.fy, -cam.cy / cam.fy], [0, 0, 1]])
    C = Kinv.T @ C @ Kinv
    D = np.linalg.inv(C)
    D = D / D[2, 2]
    dm, dn = D[0, 2] ** 2 - D[0, 0], D[1, 2] ** 2 - D[1, 1]
    if dm < 0 or dn < 0:
        return None
    m0, m1, n0, n1 = D[0, 2] - np.sqrt(dm), D[0, 2] + np.sqrt(dm), D[1, 2] - np.sqrt(dn), D[1, 2] + np.sqrt(dn)
    j0, j1 = max(int(np.floor(m0)) - 2, 0), min(int(np.ceil(m1)) + 2, cam.width)
    i0, i1 = max(int(np.floor(n0)) - 2, 0), min(int(np.ceil(n1)) + 2, cam.height)
    return None if j0 >= j1 or i0 >= i1 else ((i0, i1, j0, j1), C)


def segment_draw_ref(cam, s):
    """A rod's line: (box, (ends in 1/16 px, colour, width)), None: no draw."""
    from visform.vision.render import NEAR, clip_near

    P = clip_near(np.array([s.a, s.b, s.b]))
    if len(P) < 2:
        return None
    a, b = P[0], P[-1] if np.abs(P[-1] - P[0]).sum() > 0 else P[1]
    z = max(min(a[2], b[2]), NEAR)
    width = max(int(round(2 * s.radius * 0.5 * (cam.fx + cam.fy) / z)), 1)
    pa = (cam.fx * a[0] / a[2] + cam.cx - 0.5, cam.fy * a[1] / a[2] + cam.cy - 0.5)
    pb = (cam.fx * b[0] / b[2] + cam.cx - 0.5, cam.fy * b[1] / b[2] + cam.cy - 0.5)
    pa, pb = np.round(np.clip(pa, -1e5, 1e5) * 16).astype(int), np.round(np.clip(pb, -1e5, 1e5) * 16).astype(int)
    lo, hi = np.minimum(pa, pb) / 16.0, np.maximum(pa, pb) / 16.0
    box = _box_ref(cam, lo[0], hi[0], lo[1], hi[1], 0.5 * width + 3.0)
    return box, (tuple(pa.tolist()), tuple(pb.tolist()), (0.8 * np.asarray(s.color, float)).tolist(), width)


def solid_box_ref(cam, o):
    from visform.vision.render import NEAR

    V = np.asarray(o.vertices, float)
    if (V[:, 2] < NEAR).all():
        return (0, 0, 0, 0)
    if not (V[:, 2] >= NEAR).all():
        return (0, cam.height, 0, cam.width)
    m = cam.fx * V[:, 0] / V[:, 2] + cam.cx - 0.5
    n = cam.fy * V[:, 1] / V[:, 2] + cam.cy - 0.5
    return _box_ref(cam, float(m.min()), float(m.max()), float(n.min()), float(n.max()), 3.0)


def painter_order_ref(objects):
    return sorted(objects, key=lambda o: -float(np.linalg.norm(o.center)))


def _solve3_ref(A, b):
    from visform.vision import kernels

    with np.errstate(divide="ignore", invalid="ignore"):
        x = np.array(kernels.cramer3(*A.ravel().tolist(), *b.tolist()))
    return x if np.isfinite(x).all() else np.linalg.lstsq(A, b, rcond=None)[0]


def refine_ref(det, rgb, gm, gn, r0, area):
    """BallDetector._refine with a camera (steps 3-5): the Detection's fields as a tuple, None if not found."""
    from visform.vision import kernels

    cam = det.camera
    H, W = rgb.shape[:2]
    band = 5.0 + 0.1 * r0
    reach = r0 + band + 2.0
    c0, c1 = max(int(gm - reach), 0), min(int(gm + reach) + 2, W)
    r0_, r1_ = max(int(gn - reach), 0), min(int(gn + reach) + 2, H)
    if c1 - c0 < 3 or r1_ - r0_ < 3:
        return None
    contrast = det._contrast(rgb[r0_:r1_, c0:c1])
    r_first = max(r0 - band, 0.5)
    nk = int(np.ceil((r0 + band - r_first) / kernels.STEP))
    ex, ey, ok = kernels.edge_points(contrast, float(gm), float(gn), float(r_first), nk, det._dirs, int(W), int(H),
                                     int(c0), int(r0_))
    if ok.sum() < 8:
        return None
    x, y = ex[ok], ey[ok]
    A = np.column_stack([x, y, np.ones_like(x)])
    sol = _solve3_ref(A.T @ A, A.T @ (x * x + y * y))
    xc, yc = sol[0] / 2, sol[1] / 2
    r = float(abs(np.sqrt(max(sol[2] + xc * xc + yc * yc, 1e-12))))
    xc, yc = float(xc), float(yc)
    if not np.isfinite([xc, yc, r]).all() or r <= 0:
        return None
    center_fit = np.array([xc + 0.5, yc + 0.5])
    f = 0.5 * (cam.fx + cam.fy)
    s0 = cam.normalize(center_fit)
    p, q, c, inl = kernels.sphere_fit(ex[ok] + 0.5, ey[ok] + 0.5, float(cam.fx), float(cam.fy), float(cam.cx),
                                      float(cam.cy), float(s0[0]), float(s0[1]), float(np.cos(np.arctan(r / f))), 3)
    center, alpha = cam.to_pixel([p, q]), float(np.arccos(c))
    d = np.stack([(ex[ok] + 0.5 - cam.cx) / cam.fx, (ey[ok] + 0.5 - cam.cy) / cam.fy, np.ones(len(x))])
    d /= np.linalg.norm(d, axis=0)
    s = cam.normalize(center)
    w = np.array([s[0], s[1], 1.0]) / np.sqrt(s @ s + 1.0)
    res = (w @ d - np.cos(alpha)) * f / max(np.sin(alpha), 1e-12)
    if not np.isfinite(center).all():
        return None
    ri = np.abs(res[inl])
    k = int(0.8 * (len(ri) - 1))
    resid = float(np.partition(ri, k)[k]) if len(ri) >= 3 else float("inf")
    conf = float(ok.sum() / 64) * float(inl.mean()) * min(1.0, area / (np.pi * r * r) + 0.2)
    return (tuple(center.tolist()), r, float(np.clip(conf, 0, 1)), tuple(center_fit.tolist()), resid,
            det.shape_ok(resid, r, float(inl.mean()), int(ok.sum())))
