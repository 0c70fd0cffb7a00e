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
