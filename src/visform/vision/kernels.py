"""The detector's and the renderer's hot steps, each written once as a loop kernel (:mod:`visform.jit`):
compiled by numba, plain Python with ``NUMBA_DISABLE_JIT=1``.

:func:`edge_points` (step 3 of :mod:`visform.vision.detect`), :func:`sphere_fit` (step 4),
:func:`composite_sphere` (the renderer's sphere) and :func:`floor_quarter` (the renderer's floor).
``tests/test_vision.py`` and ``tests/test_scene.py`` check them against independent references: vectorized
numpy forms of steps 3 and the sphere's compositing kept in ``tests/vision_reference.py``, and scipy's least
squares for step 4 (with outliers to drop); the floor's windows against the whole floor.
"""

from __future__ import annotations

import numpy as np

from visform.jit import kernel

N_LEVEL = 8  # samples (2 px) at each end of a ray for the inside and outside levels
STEP = 0.25  # px between samples along a ray
MIN_CONTRAST = 20.0


@kernel
def cramer3(a, b_, c, d, e, f, g, h, i, x, y, z):
    """The solution of ``[[a, b_, c], [d, e, f], [g, h, i]] u = (x, y, z)`` by Cramer's rule (inf/NaN if singular)."""
    det = a * (e * i - f * h) - b_ * (d * i - f * g) + c * (d * h - e * g)
    return (
        (x * (e * i - f * h) - b_ * (y * i - f * z) + c * (y * h - e * z)) / det,
        (a * (y * i - f * z) - x * (d * i - f * g) + c * (d * z - y * g)) / det,
        (a * (e * z - y * h) - b_ * (d * z - y * g) + x * (d * h - e * g)) / det,
    )


@kernel
def solve3(A, b):
    """:func:`cramer3` of a 3x3 system ``A u = b`` given as arrays."""
    return cramer3(A[0, 0], A[0, 1], A[0, 2], A[1, 0], A[1, 1], A[1, 2], A[2, 0], A[2, 1], A[2, 2], b[0], b[1], b[2])


@kernel(allocates=True)
def unit_rays(m, n, fx, fy, cx, cy):
    """The unit rays (3, K) through pixels ``(m, n)`` (K,): ``d / |d|`` with ``d = ((m - cx) / fx, (n - cy) / fy, 1)``,
    ``|d|`` summed in the order of numpy's ``linalg.norm(d, axis=0)``."""
    d = np.empty((3, len(m)))
    for k in range(len(m)):
        d0 = (m[k] - cx) / fx
        d1 = (n[k] - cy) / fy
        norm = np.sqrt(d0 * d0 + d1 * d1 + 1.0)
        d[0, k], d[1, k], d[2, k] = d0 / norm, d1 / norm, 1.0 / norm
    return d


@kernel(allocates=True)
def sphere_fit(m, n, fx, fy, cx, cy, p, q, c, iterations):
    """Gauss-Newton for the image of a sphere (see ``detect.fit_sphere_image``); returns (p, q, c, inliers)."""
    d0 = (m - cx) / fx
    d1 = (n - cy) / fy
    norm = np.sqrt(d0 * d0 + d1 * d1 + 1.0)
    d0, d1, d2 = d0 / norm, d1 / norm, 1.0 / norm
    f = 0.5 * (fx + fy)
    keep = np.ones(len(m), np.bool_)
    for it in range(iterations):
        k = np.sqrt(p * p + q * q + 1.0)
        w0, w1, w2 = p / k, q / k, 1.0 / k
        dw = d0 * w0 + d1 * w1 + d2 * w2
        if it == 1:  # outliers (occlusion, a distractor's edge) out once the fit is close
            r = (dw - c) * (f / np.sqrt(max(1.0 - c * c, 1e-12)))
            med = np.median(r)
            mad = np.median(np.abs(r - med)) + 1e-3
            keep = np.abs(r - med) < 3.0 * 1.4826 * mad + 0.05
            if keep.sum() < 6:
                keep = np.ones(len(m), np.bool_)
        Jp = ((d0 - w0 * dw) / k)[keep]
        Jq = ((d1 - w1 * dw) / k)[keep]
        res = (dw - c)[keep]
        # normal equations of [Jp, Jq, -1] step = -res
        a11, a12, a13 = (Jp * Jp).sum(), (Jp * Jq).sum(), -Jp.sum()
        a22, a23, a33 = (Jq * Jq).sum(), -Jq.sum(), float(len(res))
        b1, b2, b3 = -(Jp * res).sum(), -(Jq * res).sum(), res.sum()
        s1, s2, s3 = cramer3(a11, a12, a13, a12, a22, a23, a13, a23, a33, b1, b2, b3)
        p, q, c = p + s1, q + s2, min(max(c + s3, -1.0), 1.0 - 1e-12)
        if abs(s1) + abs(s2) < 1e-10:
            break
    return p, q, c, keep



@kernel(allocates=True)
def edge_points(contrast, gm, gn, r_first, nk, dirs, W, H, ox, oy):
    """Sub-pixel silhouette points along rays (frame coordinates) and which rays gave one.

    ``contrast`` is the R - B channel of a crop at offset ``(ox, oy)``; rays start at
    ``(gm, gn)`` and are sampled at ``r_first + STEP k``, ``k < nk`` (bilinear, replicated borders). A ray's edge
    is its last crossing, downwards, of the level half-way between its first and last ``N_LEVEL`` samples.
    """
    nr = dirs.shape[0]
    Hc, Wc = contrast.shape
    ex = np.full(nr, np.nan)
    ey = np.full(nr, np.nan)
    ok = np.zeros(nr, np.bool_)
    prof = np.empty(nk)
    for k in range(nr):
        dx, dy = dirs[k, 0], dirs[k, 1]
        for i in range(nk):
            rr = r_first + STEP * i
            x = min(max(gm - ox + dx * rr, 0.0), Wc - 1.0)
            y = min(max(gn - oy + dy * rr, 0.0), Hc - 1.0)
            x0 = min(int(np.floor(x)), Wc - 2) if Wc > 1 else 0
            y0 = min(int(np.floor(y)), Hc - 2) if Hc > 1 else 0
            fx, fy = x - x0, y - y0
            x1, y1 = min(x0 + 1, Wc - 1), min(y0 + 1, Hc - 1)
            prof[i] = (contrast[y0, x0] * (1 - fx) + contrast[y0, x1] * fx) * (1 - fy) + (
                contrast[y1, x0] * (1 - fx) + contrast[y1, x1] * fx
            ) * fy
        inside = 0.0
        outside = 0.0
        for i in range(N_LEVEL):
            inside += prof[i]
            outside += prof[nk - N_LEVEL + i]
        inside /= N_LEVEL
        outside /= N_LEVEL
        level = 0.5 * (inside + outside)
        last = -1
        for i in range(nk - 1):
            if prof[i] > level and not prof[i + 1] > level:
                last = i
        xe = gm + dx * (r_first + STEP * (nk - 1))  # the ray's last sample, frame coordinates
        ye = gn + dy * (r_first + STEP * (nk - 1))
        if last < 0 or not inside - outside > MIN_CONTRAST or xe < 0 or xe > W - 1 or ye < 0 or ye > H - 1:
            continue
        p0, p1 = prof[last], prof[last + 1]
        if p0 == p1:
            continue
        r = r_first + STEP * last + (p0 - level) / (p0 - p1) * STEP
        ex[k] = gm + dx * r
        ey[k] = gn + dy * r
        ok[k] = ex[k] > 1.0 and ex[k] < W - 2.0 and ey[k] > 1.0 and ey[k] < H - 2.0
    return ex, ey, ok


@kernel
def composite_sphere(img, C, P, R, L, color, fx, fy, cx, cy, i0, i1, j0, j1):
    """Composite a sphere's image into ``img[i0:i1, j0:j1]`` (uint8 RGB) in place (the renderer's step).

    Coverage ``clip(0.5 + F / |grad F|, 0, 1)`` of the conic ``F = u^T C u`` at the pixel centres (a
    first-order signed distance to the silhouette, px), Lambert shading ``0.45 + 0.55 max(n . L, 0)`` of
    the surface point the pixel's ray meets first (``L`` a unit vector towards the light).
    """
    PP = P[0] * P[0] + P[1] * P[1] + P[2] * P[2] - R * R
    for i in range(i0, i1):
        n = i + 0.5
        dy = (n - cy) / fy
        for j in range(j0, j1):
            m = j + 0.5
            gm = 2 * (C[0, 0] * m + C[0, 1] * n + C[0, 2])
            gn = 2 * (C[0, 1] * m + C[1, 1] * n + C[1, 2])
            F = 0.5 * (gm * m + gn * n) + C[0, 2] * m + C[1, 2] * n + C[2, 2]
            alpha = min(max(0.5 + F / np.sqrt(gm * gm + gn * gn + 1e-24), 0.0), 1.0)
            if alpha <= 0.0:
                continue
            dx = (m - cx) / fx
            a = dx * dx + dy * dy + 1
            b = dx * P[0] + dy * P[1] + P[2]
            tt = (b - np.sqrt(max(b * b - a * PP, 0.0))) / a
            ndotl = ((tt * dx - P[0]) * L[0] + (tt * dy - P[1]) * L[1] + (tt - P[2]) * L[2]) / R
            shade = 0.45 + 0.55 * min(max(ndotl, 0.0), 1.0)
            for c in range(3):
                v = img[i, j, c] + alpha * (shade * color[c] - img[i, j, c]) + 0.5
                img[i, j, c] = np.uint8(min(max(v, 0.0), 255.0))


@kernel
def image_extent(V, fx, fy, cx, cy):
    """The extent ``(m_min, m_max, n_min, n_max)`` of the images ``(fx X / Z + cx - 0.5, fy Y / Z + cy - 0.5)`` of
    points ``V`` (K, 3) in front of the camera (OpenCV's coordinates: pixel centres at integers)."""
    m0, m1, n0, n1 = np.inf, -np.inf, np.inf, -np.inf
    for k in range(V.shape[0]):
        m = fx * V[k, 0] / V[k, 2] + cx - 0.5
        n = fy * V[k, 1] / V[k, 2] + cy - 0.5
        m0, m1, n0, n1 = min(m0, m), max(m1, m), min(n0, n), max(n1, n)
    return m0, m1, n0, n1


@kernel(allocates=True)
def camera_frame(x, y, c, s, hc, d):
    """World points ``d`` (K, 3) in the camera frame of a robot at ``(x, y)`` heading ``(cos, sin) = (c, s)``, its
    camera ``hc`` above the floor (10): ``[s dx - c dy, hc - z, c dx + s dy]``."""
    out = np.empty((d.shape[0], 3))
    for k in range(d.shape[0]):
        dx, dy = d[k, 0] - x, d[k, 1] - y
        out[k, 0] = s * dx - c * dy
        out[k, 1] = hc - d[k, 2]
        out[k, 2] = c * dx + s * dy
    return out


@kernel(allocates=True)
def noise_bank(noise):
    """The sensor noise's bank: ``clip(noise, 0, 255)`` and ``clip(-noise, 0, 255)`` as uint8 (truncated, as numpy's
    ``astype``); compiled, each in one pass (whole-array forms: as fast as numpy's without the JIT)."""
    pos = np.minimum(np.maximum(noise, 0.0), 255.0).astype(np.uint8)
    neg = np.minimum(np.maximum(-noise, 0.0), 255.0).astype(np.uint8)
    return pos, neg


@kernel
def floor_quarter(out, Hinv, tex, fade, fog, a0, b0):
    """The floor at quarter resolution: ``out[b, a]`` (uint8 RGB) is quarter pixel ``(a0 + a, b0 + b)`` of the floor
    (the renderer's step).

    The quarter pixel's centre maps to the texture by the homography ``Hinv`` (quarter pixels to texels, centres at
    integers both), sampled bilinearly with the texture wrapped (one period, square), then blended towards the fog
    colour by the row's ``fade`` (1: fog only, the texture not sampled). Each value is a function of its own
    quarter pixel alone: any window gives the same numbers as the whole floor.
    """
    nb, na = out.shape[0], out.shape[1]
    nt = tex.shape[0]
    inv = 1.0 / nt
    for b in range(nb):
        B = b0 + b
        f = fade[B]
        for a in range(na):
            A = a0 + a
            iw = 1.0 / (Hinv[2, 0] * A + Hinv[2, 1] * B + Hinv[2, 2])
            u = (Hinv[0, 0] * A + Hinv[0, 1] * B + Hinv[0, 2]) * iw
            v = (Hinv[1, 0] * A + Hinv[1, 1] * B + Hinv[1, 2]) * iw
            if f >= 1.0 or not (abs(u) < 1e9 and abs(v) < 1e9):
                for c in range(3):
                    out[b, a, c] = np.uint8(fog[c] + 0.5)
                continue
            u -= nt * np.floor(u * inv)  # wrapped into [0, nt]
            v -= nt * np.floor(v * inv)
            iu, iv = min(int(u), nt - 1), min(int(v), nt - 1)
            tu, tv = u - iu, v - iv
            ju, jv = iu + 1 if iu + 1 < nt else 0, iv + 1 if iv + 1 < nt else 0
            for c in range(3):
                t = (tex[iv, iu, c] * (1.0 - tu) + tex[iv, ju, c] * tu) * (1.0 - tv) + (
                    tex[jv, iu, c] * (1.0 - tu) + tex[jv, ju, c] * tu
                ) * tv
                out[b, a, c] = np.uint8(min(max(t * (1.0 - f) + fog[c] * f + 0.5, 0.0), 255.0))


SPHERE, BOX, CYLINDER = 0, 1, 2  # the shapes of :func:`ray_hit`


@kernel
def ray_hit(shape, c, size, yaw, o, d):
    """Distance along the unit ray ``o + t d`` (world frame) to the first hit of an object, inf if missed: a sphere
    (``SPHERE``, centre ``c``, radius ``size[0]``), a box (``BOX``: centre, sides ``size``, turned by ``yaw``) or a
    vertical cylinder (``CYLINDER``: ``c`` its bottom disc's centre, radius ``size[0]``, height ``size[1]``)."""
    o0, o1, o2 = o[0] - c[0], o[1] - c[1], o[2] - c[2]
    if shape == SPHERE:
        b = d[0] * o0 + d[1] * o1 + d[2] * o2
        disc = b * b - (o0 * o0 + o1 * o1 + o2 * o2 - size[0] * size[0])
        t = -b - np.sqrt(max(disc, 0.0))
        return t if disc >= 0 and t > 0 else np.inf
    if shape == BOX:  # slabs in the box's frame
        cy, sy = np.cos(yaw), np.sin(yaw)
        ol = (cy * o0 + sy * o1, -sy * o0 + cy * o1, o2)
        dl = (cy * d[0] + sy * d[1], -sy * d[0] + cy * d[1], d[2])
        lo, hi = -np.inf, np.inf
        for k in range(3):
            h = size[k] / 2
            if dl[k] == 0.0:
                if ol[k] < -h or ol[k] > h:
                    return np.inf
                continue
            t1, t2 = (-h - ol[k]) / dl[k], (h - ol[k]) / dl[k]
            lo, hi = max(lo, min(t1, t2)), min(hi, max(t1, t2))
        return lo if hi >= lo and lo > 0 else np.inf
    r, h = size[0], size[1]
    a = d[0] * d[0] + d[1] * d[1]
    b = d[0] * o0 + d[1] * o1
    disc = b * b - a * (o0 * o0 + o1 * o1 - r * r)
    t = np.inf
    if disc >= 0 and a > 0:
        ts = (-b - np.sqrt(disc)) / a
        zs = o2 + ts * d[2]
        if ts > 0 and 0 <= zs <= h:
            t = ts
    if d[2] != 0.0:
        for zc in (0.0, h):
            tc = (zc - o2) / d[2]
            xc, yc = o0 + tc * d[0], o1 + tc * d[1]
            if tc > 0 and xc * xc + yc * yc <= r * r:
                t = min(t, tc)
    return t


@kernel
def may_enter_cone(A, B, r, w, alpha):
    """Whether a cylinder of radius ``r`` around the segment ``A B`` (3,) can reach into the cone of half-angle
    ``alpha`` around the unit ``w`` (apex at the origin), conservatively (``scene.segment_may_enter_cone``)."""
    D0, D1, D2 = B[0] - A[0], B[1] - A[1], B[2] - A[2]
    aw, dw = A[0] * w[0] + A[1] * w[1] + A[2] * w[2], D0 * w[0] + D1 * w[1] + D2 * w[2]
    qa = D0 * D0 + D1 * D1 + D2 * D2 - dw * dw
    qb = A[0] * D0 + A[1] * D1 + A[2] * D2 - aw * dw
    s = min(max(-qb / qa, 0.0), 1.0) if qa > 1e-15 else 0.0
    X0, X1, X2 = A[0] + s * D0, A[1] + s * D1, A[2] + s * D2
    xw = X0 * w[0] + X1 * w[1] + X2 * w[2]
    d = np.sqrt(max(X0 * X0 + X1 * X1 + X2 * X2 - xw * xw, 0.0))
    far = max(np.sqrt(A[0] * A[0] + A[1] * A[1] + A[2] * A[2]), np.sqrt(B[0] * B[0] + B[1] * B[1] + B[2] * B[2])) + r
    return d - r <= np.sin(min(alpha + 1e-9, 0.5 * np.pi)) * far * (1 + 1e-9) + 1e-12


@kernel
def to_camera(pose, hc, p, cam):
    """World point ``p`` (3,) into ``cam`` (3,), the camera frame (10) of a robot at ``pose`` (x, y, theta), cameras
    ``hc`` high."""
    c, s = np.cos(pose[2]), np.sin(pose[2])
    dx, dy = p[0] - pose[0], p[1] - pose[1]
    cam[0], cam[1], cam[2] = s * dx - c * dy, hc - p[2], c * dx + s * dy


@kernel(allocates=True)
def near_cone(pose, hc, w, alpha, dist, shape, c, size):
    """Whether an object (as :func:`ray_hit`'s) may hide part of the ball seen in the cone (``w``, ``alpha``) at
    ``dist``: its bounding sphere reaches into the cone and not wholly behind the ball; a cylinder's own cylinder
    tested against the cone (:func:`may_enter_cone`)."""
    q = np.empty(3)
    m = np.empty(3)
    m[0], m[1], m[2] = c[0], c[1], c[2]
    if shape == SPHERE:
        rho = size[0]
    elif shape == BOX:
        rho = 0.5 * np.sqrt(size[0] * size[0] + size[1] * size[1] + size[2] * size[2])
    else:
        rho = np.sqrt(size[0] * size[0] + 0.25 * size[1] * size[1])
        m[2] += size[1] / 2
    to_camera(pose, hc, m, q)
    dq = np.sqrt(q[0] * q[0] + q[1] * q[1] + q[2] * q[2])
    ang = np.arccos(min(max((q[0] * w[0] + q[1] * w[1] + q[2] * w[2]) / max(dq, 1e-12), -1.0), 1.0))
    reach = np.arcsin(min(max(rho / max(dq, 1e-12), 0.0), 1.0)) if dq > rho else np.pi
    if not (ang <= alpha + reach + 1e-9 and dq - rho < dist):
        return False
    if shape != CYLINDER:
        return True
    A, B = np.empty(3), np.empty(3)
    to_camera(pose, hc, c, A)
    m[2] = c[2] + size[1]
    to_camera(pose, hc, m, B)
    return may_enter_cone(A, B, size[0], w, alpha)


@kernel(allocates=True)
def occluded(pose, hc, ball, R, shapes, centers, sizes, yaws, n_rays):
    """Fraction of the ball (centre ``ball``, radius ``R``, world frame) hidden from the camera of the robot at ``pose``
    by the objects ``shapes``, ``centers``, ``sizes``, ``yaws`` (:func:`ray_hit`'s): rays through its centre and three
    rings (0.35, 0.65, 0.92 of its angular radius, ``n_rays // 3`` each) hit something before the ball."""
    P = np.empty(3)
    to_camera(pose, hc, ball, P)
    dist = np.sqrt(P[0] * P[0] + P[1] * P[1] + P[2] * P[2])
    if P[2] <= 0 or dist <= R or len(shapes) == 0:
        return 0.0
    w = P / dist
    alpha = np.arcsin(R / dist)
    near = np.zeros(len(shapes), np.bool_)
    for j in range(len(shapes)):
        near[j] = near_cone(pose, hc, w, alpha, dist, shapes[j], centers[j], sizes[j])
    if not near.any():
        return 0.0
    e1 = 1.0 if abs(w[1]) < 0.9 else 0.0
    u = np.array([w[1] * 0.0 - w[2] * e1, w[2] * (1.0 - e1) - w[0] * 0.0, w[0] * e1 - w[1] * (1.0 - e1)])
    u /= np.sqrt(u[0] * u[0] + u[1] * u[1] + u[2] * u[2])
    v = np.array([w[1] * u[2] - w[2] * u[1], w[2] * u[0] - w[0] * u[2], w[0] * u[1] - w[1] * u[0]])
    c, s = np.cos(pose[2]), np.sin(pose[2])
    o = np.array([pose[0], pose[1], hc])
    k = n_rays // 3
    ray, d, bsz = np.empty(3), np.empty(3), np.array([R, 0.0, 0.0])
    hidden = 0
    for i in range(1 + 3 * k):
        if i == 0:
            ray[:] = w
        else:
            a = (0.35, 0.65, 0.92)[(i - 1) // k] * alpha
            ang = ((i - 1) % k) * (2 * np.pi / k)
            ca, sa = np.cos(ang), np.sin(ang)
            for x in range(3):
                ray[x] = np.cos(a) * w[x] + np.sin(a) * (ca * u[x] + sa * v[x])
        d[0], d[1], d[2] = s * ray[0] + c * ray[2], -c * ray[0] + s * ray[2], -ray[1]
        t_ball = ray_hit(SPHERE, ball, bsz, 0.0, o, d)
        for j in range(len(shapes)):
            if near[j] and ray_hit(shapes[j], centers[j], sizes[j], yaws[j], o, d) < t_ball - 1e-9:
                hidden += 1
                break
    return hidden / (1 + 3 * k)
