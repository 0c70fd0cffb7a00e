"""Synthetic camera frames with known truth, for testing and benchmarking detectors."""

from __future__ import annotations

from typing import NamedTuple

import numpy as np

from visform.camera import Camera
from visform.geometry import Array
from visform.vision.render import DISTRACTOR_COLORS, Renderer, Sphere, conic_value, sphere_conic


class Frame(NamedTuple):
    image: Array  # (H, W, 3) uint8 RGB
    truth: Array  # (m, n) px: the image of the ball's centre, NaN without a ball
    radius_px: float  # apparent radius (NaN without a ball)
    visible_fraction: float  # of the ball's image inside the frame (0 without a ball)


def visible_fraction(camera: Camera, center: Array, radius: float, margin: int = 200) -> float:
    """Fraction of a sphere's image (its conic) that falls inside the frame, by pixel counting."""
    C = sphere_conic(camera, center, radius)
    m = np.arange(-margin, camera.width + margin) + 0.5
    n = np.arange(-margin, camera.height + margin) + 0.5
    mm, nn = np.meshgrid(m, n)
    inside = conic_value(C, mm, nn)[0] > 0
    total = inside.sum()
    if total == 0:
        return 0.0
    box = (mm > 0) & (mm < camera.width) & (nn > 0) & (nn < camera.height)
    return float((inside & box).sum() / total)


def random_frames(camera: Camera, rng: np.random.Generator, n: int, *, ball: bool = True,
                  radius_px: tuple[float, float] = (6.0, 60.0), ball_radius: float = 0.04,
                  max_distractors: int = 2, renderer: Renderer | None = None) -> list[Frame]:
    """Frames with a ball of random apparent radius anywhere (partly outside too), distractors, noise."""
    rend = renderer or Renderer(camera, noise_sigma=2.0, seed=int(rng.integers(1 << 31)))
    out = []
    for _ in range(n):
        spheres = []
        truth, r_px, vis = np.array([np.nan, np.nan]), float("nan"), 0.0
        if ball:
            r_px = rng.uniform(*radius_px)
            m = rng.uniform(-0.3 * r_px, camera.width + 0.3 * r_px)
            nn = rng.uniform(-0.3 * r_px, camera.height + 0.3 * r_px)
            s = camera.normalize([m, nn])
            d = np.array([s[0], s[1], 1.0])
            dist = ball_radius * np.sqrt(1 + (0.5 * (camera.fx + camera.fy) / r_px) ** 2 / (d @ d))
            P = d / np.linalg.norm(d) * dist
            truth = camera.to_pixel(P[:2] / P[2])
            vis = visible_fraction(camera, P, ball_radius)
            spheres.append(Sphere(tuple(P), ball_radius))
        for _ in range(int(rng.integers(0, max_distractors + 1))):
            z = rng.uniform(0.6, 3.0)
            x, y = rng.uniform(-0.5, 0.5) * z, rng.uniform(-0.35, 0.35) * z
            spheres.append(Sphere((x, y, z), rng.uniform(0.03, 0.08), DISTRACTOR_COLORS[int(rng.integers(len(DISTRACTOR_COLORS)))]))
        pose = rng.uniform([-5, -5, -3], [5, 5, 3])
        out.append(Frame(rend.render(spheres, pose), truth, r_px, vis))
    return out
