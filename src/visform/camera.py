"""Pinhole camera, normalized image coordinates, field of view and the ball's
image, eqs. (6)-(14) and (23).

Conventions (the paper's, Fig. 3): the optical axis is the follower's x axis;
the camera frame is ``[X, Y, Z] = [-y_lf, h, x_lf]`` (10), so ``p = X/Z`` grows to
the image right and ``q = Y/Z`` grows downwards. ``h`` is the height of the ball
*below* the optical centre (``h < 0``: ball above the camera). The image spans
``0 <= m <= width`` and ``0 <= n <= height`` pixels (7).

Pixel centres: visform's pixel column j covers ``[j, j + 1]`` and has its centre at ``m = j + 0.5``; ROS
(camera_info, calibration files) and OpenCV put it at ``j``. So visform's ``cx`` is ROS's ``cx + 0.5`` (the ROS
default ``cx = 319.5`` of a 640 px image is visform's ``320.0``, the image centre), and every pixel handed to OpenCV
is ``m - 0.5`` (:meth:`Camera.opencv_matrix`, :func:`camera_from_ros`, :func:`ros_intrinsics`).

Lens distortion (docs/vision.md, "Cameras"): a :class:`Camera` may carry ROS camera_info's ``distortion_model`` and
``D``: ``"plumb_bob"`` (k1, k2, p1, p2[, k3]) and ``"rational_polynomial"`` (k1, k2, p1, p2, k3, k4, k5, k6), OpenCV's
standard model, or ``"equidistant"`` (fisheye k1..k4). The controller works in the ideal pinhole image of ``fx, fy,
cx, cy``; :meth:`Camera.undistort` takes a raw image's pixel there and :meth:`Camera.distort` back, by OpenCV's
functions (extra ``vision``, imported when a camera has a non-zero ``D``).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, replace
from typing import Any, NamedTuple

import numpy as np
from numpy.typing import ArrayLike

from visform.geometry import Array
from visform.jit import batch, kernel

#: ROS camera_info's distortion models (``distortion_model``) and the numbers of coefficients each takes
DISTORTION_MODELS: dict[str, tuple[int, ...]] = {
    "none": (0,), "plumb_bob": (4, 5), "rational_polynomial": (8,), "equidistant": (4,)}
#: OpenCV's undistortPoints iterations: until the step is below 1e-12 (normalized) or 100 steps; its default (5
#: steps) leaves 0.01-0.1 px at a 640 x 480 image's corners for k1 = -0.28
UNDISTORT_CRITERIA = (3, 100, 1e-12)  # cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS


def require_cv2() -> Any:  # Any: OpenCV's bindings have partial type information
    """Import OpenCV or say which extra installs it."""
    try:
        import cv2
    except ImportError as exc:  # pragma: no cover - depends on the environment
        raise ImportError("visform.vision and distorted cameras need OpenCV: pip install 'visform[vision]'") from exc
    return cv2


def distortion_problem(model: str, coefficients: tuple[float, ...]) -> str | None:
    """Why a distortion model and its coefficients cannot be used (None: they can)."""
    if model not in DISTORTION_MODELS:
        names = ", ".join(DISTORTION_MODELS)
        return f"distortion_model must be one of {names} (ROS camera_info's names), got {model!r}"
    want = DISTORTION_MODELS[model]
    if model == "none" and not any(coefficients):
        return None
    if len(coefficients) not in want:
        return (f"{model} takes {' or '.join(map(str, want))} coefficients "
                f"({'none' if model == 'none' else 'D'}), got {len(coefficients)}")
    if not all(math.isfinite(c) for c in coefficients):
        return f"the distortion coefficients must be finite, got {list(coefficients)}"
    return None


@dataclass(frozen=True)
class Camera:
    """Intrinsics ``fx = alpha_m``, ``fy = alpha_n``, ``cx = m0``, ``cy = n0`` (6), image size in px; the lens'
    ``distortion_model`` and coefficients ``distortion`` (ROS camera_info's ``D``; "none": a pinhole camera).

    ``cx, cy`` are in visform's pixel convention (pixel centres at ``j + 0.5``: ROS's ``cx + 0.5``)."""

    fx: float
    fy: float
    cx: float
    cy: float
    width: int
    height: int
    distortion_model: str = "none"
    distortion: tuple[float, ...] = ()

    def __post_init__(self) -> None:
        problem = distortion_problem(self.distortion_model, tuple(self.distortion))
        if problem:
            raise ValueError(problem)
        object.__setattr__(self, "distortion", tuple(float(c) for c in self.distortion))

    @property
    def distorted(self) -> bool:
        """Whether the lens distorts (a model with a non-zero coefficient)."""
        return self.distortion_model != "none" and any(c != 0.0 for c in self.distortion)

    def pinhole(self) -> Camera:
        """The ideal pinhole camera of the same intrinsics (no distortion): the image the controller works in."""
        return replace(self, distortion_model="none", distortion=()) if self.distortion_model != "none" else self

    def opencv_matrix(self) -> Array:
        """``K`` (3, 3) in OpenCV's (and ROS's) pixel convention: the principal point ``(cx - 0.5, cy - 0.5)``."""
        return np.array([[self.fx, 0.0, self.cx - 0.5], [0.0, self.fy, self.cy - 0.5], [0.0, 0.0, 1.0]])

    def undistort(self, pixel: ArrayLike) -> Array:
        """Raw image pixels (..., 2) to the ideal pinhole image's (the lens' distortion removed): OpenCV's
        ``undistortPoints`` (``fisheye.undistortPoints`` for "equidistant") iterated to 1e-12; the pixels
        themselves (a copy) for an undistorted camera. NaN stays NaN."""
        pixel = np.array(pixel, dtype=float)
        if not self.distorted:
            return pixel
        return self._through_lens(pixel, inverse=True)

    def distort(self, pixel: ArrayLike) -> Array:
        """The ideal pinhole image's pixels (..., 2) to the raw image's: OpenCV's ``projectPoints`` of the rays
        (``fisheye.distortPoints`` for "equidistant"); the pixels themselves (a copy) for an undistorted camera."""
        pixel = np.array(pixel, dtype=float)
        if not self.distorted:
            return pixel
        return self._through_lens(pixel, inverse=False)

    def _through_lens(self, pixel: Array, inverse: bool) -> Array:
        cv2 = require_cv2()
        out = np.full(pixel.shape, np.nan)
        flat, res = pixel.reshape(-1, 2), out.reshape(-1, 2)
        ok = np.isfinite(flat).all(axis=1)
        if not ok.any():
            return out
        K, D = self.opencv_matrix(), np.array(self.distortion, float)
        fisheye = self.distortion_model == "equidistant"
        if inverse:  # OpenCV's coordinates: pixel centres at integers
            pts = (flat[ok] - 0.5).reshape(-1, 1, 2)
            crit = (UNDISTORT_CRITERIA[0], UNDISTORT_CRITERIA[1], UNDISTORT_CRITERIA[2])
            if fisheye:
                u = cv2.fisheye.undistortPoints(pts, K, D, R=np.eye(3), P=K, criteria=crit)
            else:
                u = cv2.undistortPoints(pts, K, D, R=None, P=K, criteria=crit)
            res[ok] = u.reshape(-1, 2) + 0.5
        else:
            s = (flat[ok] - np.array([self.cx, self.cy])) / self.focal  # normalized rays (8)
            if fisheye:
                d = cv2.fisheye.distortPoints(s.reshape(-1, 1, 2), K, D)
            else:
                rays = np.column_stack([s, np.ones(len(s))])
                d, _ = cv2.projectPoints(rays, np.zeros(3), np.zeros(3), K, D)
            res[ok] = d.reshape(-1, 2) + 0.5
        return out

    def raw_bounds(self, samples: int = 64) -> Array:
        """``[[m_lo, m_hi], [n_lo, n_hi]]``: the box (ideal pinhole pixels) around the raw image's undistorted
        border (what a distorted camera sees; the image box itself for a pinhole camera)."""
        W, H = float(self.width), float(self.height)
        t = np.linspace(0.0, 1.0, samples)
        o, one = np.zeros_like(t), np.ones_like(t)
        border = np.concatenate([np.column_stack([t * W, o]), np.column_stack([t * W, one * H]),
                                 np.column_stack([o, t * H]), np.column_stack([one * W, t * H])])
        u = self.undistort(border)
        u = u[np.isfinite(u).all(axis=1)]
        return np.stack([u.min(axis=0), u.max(axis=0)], axis=-1)

    @property
    def focal(self) -> Array:
        """``(alpha_m, alpha_n)`` as an array, for per-coordinate pixel scaling."""
        return np.array([self.fx, self.fy])

    def normalize(self, pixel: ArrayLike) -> Array:
        """Pixel ``(m, n)`` to normalized ``(p, q)``, eq. (8)."""
        pixel = np.asarray(pixel, dtype=float)
        return (pixel - np.array([self.cx, self.cy])) / self.focal

    def to_pixel(self, s: ArrayLike) -> Array:
        """Normalized ``(p, q)`` to pixel ``(m, n)``, eq. (6)."""
        s = np.asarray(s, dtype=float)
        return s * self.focal + np.array([self.cx, self.cy])

    def fov(self) -> Array:
        """Field-of-view box in normalized coordinates, eq. (9): ``[[p_min, p_max], [q_min, q_max]]``."""
        lo = self.normalize([0.0, 0.0])
        hi = self.normalize([float(self.width), float(self.height)])
        return np.stack([lo, hi], axis=-1)


def camera_point(rel: ArrayLike, h: ArrayLike) -> Array:
    """The ball in the camera frame, eq. (10): ``[X, Y, Z] = [-y_lf, h, x_lf]``."""
    rel = np.asarray(rel, dtype=float)
    h = np.asarray(h, dtype=float)
    return np.stack(np.broadcast_arrays(-rel[..., 1], h, rel[..., 0]), axis=-1)


Q_MIN = 1e-6  # |q| below this is the horizon line, where G is singular


# ---------------------------------------------------------------- scalar kernels
@kernel
def feature_k(x_lf: float, y_lf: float, h: float) -> tuple[float, float]:
    """Normalized feature of the ball, eqs. (8), (10), (13): ``p = -y_lf/x_lf``, ``q = h/x_lf``."""
    return -y_lf / x_lf, h / x_lf


@kernel
def visible_k(x_lf: float, p: float, q: float, p_min: float, p_max: float, q_min: float, q_max: float) -> bool:
    """The ball in front of the camera and its image inside the box (7)/(9)."""
    return x_lf > 0 and p_min <= p <= p_max and q_min <= q <= q_max


@kernel
def guard_q_k(q: float, q_sign: float) -> float:
    """q away from the horizon line: ``|q| < Q_MIN`` (G singular, Assumption 3) becomes ``q_sign Q_MIN``."""
    return q_sign * Q_MIN if abs(q) < Q_MIN else q


@kernel
def solve_k(p: float, q: float, r0: float, r1: float, q_sign: float) -> tuple[float, float]:
    """``[a, b] = G(s)^-1 r`` of (23) in closed form (``det G = -q^2``), q guarded by :func:`guard_q_k`."""
    q = guard_q_k(q, q_sign)
    return ((1.0 + p * p) * r1 - p * q * r0) / (q * q), r0 - (p / q) * r1


@kernel
def own_rate_k(p: float, q: float, lam_v: float, omega: float) -> tuple[float, float]:
    """``G(s) [lam v, omega]`` of (14)/(23): the feature velocity the follower's own motion causes."""
    pq = p * q
    return pq * lam_v + (1.0 + p * p) * omega, q * q * lam_v + pq * omega


# ---------------------------------------------------------------- batch-first forms
_feature = batch(feature_k, 2)
_visible = batch(visible_k)
_solve = batch(solve_k, 2)
_own_rate = batch(own_rate_k, 2)


def feature(rel: ArrayLike, h: ArrayLike) -> Array:
    """:func:`feature_k` for relative poses (..., 3) and heights (...): (..., 2).

    Only meaningful in front of the camera (``x_lf > 0``); :func:`visible` tells.
    """
    rel = np.asarray(rel, dtype=float)
    return np.stack(_feature(rel[..., 0], rel[..., 1], h), -1)


def visible(rel: ArrayLike, s: ArrayLike, fov: ArrayLike) -> Array:
    """:func:`visible_k`: True where the ball is in front of the camera and its image inside the box."""
    rel, s, fov = (np.asarray(a, dtype=float) for a in (rel, s, fov))
    return _visible(rel[..., 0], s[..., 0], s[..., 1], fov[..., 0, 0], fov[..., 0, 1], fov[..., 1, 0],
                    fov[..., 1, 1]).astype(bool)


def desired_feature(position: ArrayLike, h: ArrayLike) -> Array:
    """Desired feature ``s*`` of a desired leader position ``r_lf^d = (x_d, y_d)``: :func:`feature_k`."""
    position = np.asarray(position, dtype=float)
    return np.stack(_feature(position[..., 0], position[..., 1], h), -1)


def desired_position(s_star: ArrayLike, h: ArrayLike) -> Array:
    """Inverse of :func:`desired_feature`: ``x_d = h/q*``, ``y_d = -p* x_d``."""
    s_star = np.asarray(s_star, dtype=float)
    x = np.asarray(h, dtype=float) / s_star[..., 1]
    return np.stack(np.broadcast_arrays(x, -s_star[..., 0] * x), -1)


def interaction_matrix(s: ArrayLike) -> Array:
    """``G = [[pq, 1 + p^2], [q^2, pq]]`` of eq. (23), shape (..., 2, 2)."""
    s = np.asarray(s, dtype=float)
    p, q = s[..., 0], s[..., 1]
    pq = p * q
    return np.stack([np.stack([pq, 1 + p * p], -1), np.stack([q * q, pq], -1)], -2)


def interaction_solve(s: ArrayLike, r: ArrayLike, q_sign: ArrayLike) -> tuple[Array, Array]:
    """:func:`solve_k`, batch-first: ``G(s)^-1 r`` for s, r (..., 2)."""
    s, r = np.asarray(s, float), np.asarray(r, float)
    return _solve(s[..., 0], s[..., 1], r[..., 0], r[..., 1], q_sign)


def own_motion_rate(s: ArrayLike, lam_v: ArrayLike, omega: ArrayLike) -> Array:
    """:func:`own_rate_k`, batch-first: (..., 2)."""
    s = np.asarray(s, float)
    return np.stack(_own_rate(s[..., 0], s[..., 1], lam_v, omega), -1)


def leader_term(s: ArrayLike, theta_lf: ArrayLike) -> Array:
    """``f = [-q sin th_lf - pq cos th_lf, -q^2 cos th_lf]`` of eq. (23)."""
    s = np.asarray(s, dtype=float)
    p, q = s[..., 0], s[..., 1]
    c, sn = np.cos(theta_lf), np.sin(theta_lf)
    return np.stack([-q * sn - p * q * c, -q * q * c], -1)


def image_kinematics(
    s: ArrayLike, h: ArrayLike, v_f: ArrayLike, omega_f: ArrayLike, theta_lf: ArrayLike, v_l: ArrayLike
) -> Array:
    """Feature velocity, eq. (14) = (23): ``s' = G [v_f/h, omega_f] + f v_l / h``."""
    lam = 1.0 / np.asarray(h, dtype=float)
    own = own_motion_rate(s, lam * np.asarray(v_f, float), np.asarray(omega_f, float))
    return own + (lam * np.asarray(v_l, float))[..., None] * leader_term(s, theta_lf)


# ---------------------------------------------------------------- ROS's camera_info and calibration files
class RosIntrinsics(NamedTuple):
    """A camera as sensor_msgs/CameraInfo holds it (ROS's pixel convention): row-major ``K`` (9), ``D``, ``R`` (9),
    ``P`` (12), the ``distortion_model``."""

    K: list[float]
    D: list[float]
    R: list[float]
    P: list[float]
    distortion_model: str


def camera_from_ros(K: ArrayLike, width: int, height: int, D: ArrayLike = (), distortion_model: str = "",
                    P: ArrayLike | None = None, rectified: bool = False) -> Camera:
    """The camera of a CameraInfo (or a calibration file): row-major ``K`` (ROS 1 ``K``, ROS 2 ``k``), ``D``, its
    ``distortion_model`` ("" or an empty/zero ``D``: none), the image size; the principal point moved to visform's
    pixel centres (``cx + 0.5``, ``cy + 0.5``). ``rectified``: the images are rectified (``image_rect``), so the
    camera is ``P``'s pinhole, without distortion."""
    K = [float(k) for k in np.asarray(K, float).ravel()]
    if rectified:
        if P is None or len(np.ravel(P)) != 12:
            raise ValueError("rectified images: P (3 x 4) gives their camera, got none")
        p = [float(v) for v in np.asarray(P, float).ravel()]
        return Camera(p[0], p[5], p[2] + 0.5, p[6] + 0.5, int(width), int(height))
    if len(K) != 9:
        raise ValueError(f"K: 9 numbers (3 x 3, row-major), got {len(K)}")
    d = tuple(float(c) for c in np.asarray(D, float).ravel())
    model = distortion_model or "none"
    if model == "none" or not any(d):
        model, d = "none", ()
    return Camera(K[0], K[4], K[2] + 0.5, K[5] + 0.5, int(width), int(height), model, d)


def ros_intrinsics(camera: Camera) -> RosIntrinsics:
    """:func:`camera_from_ros`'s inverse: ``K``, ``D``, ``R = I``, ``P = [K | 0]`` in ROS's pixel convention (a
    pinhole camera: "plumb_bob" with five zeros, what ROS drivers publish)."""
    c = camera
    cx, cy = c.cx - 0.5, c.cy - 0.5
    model, D = (c.distortion_model, list(c.distortion)) if c.distortion_model != "none" else ("plumb_bob", [0.0] * 5)
    eye = [1.0, 0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 1.0]
    return RosIntrinsics([c.fx, 0.0, cx, 0.0, c.fy, cy, 0.0, 0.0, 1.0], D, eye,
                         [c.fx, 0.0, cx, 0.0, 0.0, c.fy, cy, 0.0, 0.0, 0.0, 1.0, 0.0], model)


def _matrix(data: dict, key: str, rows: int, cols: int) -> list[float]:
    """A ``{rows, cols, data}`` entry of a calibration file; ValueError naming the key."""
    m = data.get(key)
    if not isinstance(m, dict):
        raise ValueError(f"{key}: a table {{rows, cols, data}} is needed, got {type(m).__name__}")
    r, c, d = m.get("rows"), m.get("cols"), m.get("data")
    if key == "distortion_coefficients":
        rows, cols = 1, len(d) if isinstance(d, list) else -1
    if r != rows or c != cols:
        raise ValueError(f"{key}: must be {rows} x {cols}, got rows = {r!r}, cols = {c!r}")
    if not isinstance(d, list) or len(d) != rows * cols:
        raise ValueError(f"{key}.data: a list of {rows * cols} numbers is needed, got {d!r}"[:160])
    bad = [x for x in d if isinstance(x, bool) or not isinstance(x, (int, float)) or not math.isfinite(x)]
    if bad:
        raise ValueError(f"{key}.data: finite numbers only, got {bad[0]!r}")
    return [float(x) for x in d]


def parse_calibration(text: str) -> Camera:
    """The camera of a ROS camera calibration YAML (what ``camera_calibration`` and camera_info_manager write:
    ``image_width``, ``image_height``, ``camera_name``, ``camera_matrix``, ``distortion_model``,
    ``distortion_coefficients``, ``rectification_matrix``, ``projection_matrix``), by :func:`camera_from_ros`.
    ValueError naming the key and the reason."""
    try:
        import yaml
    except ImportError as exc:  # pragma: no cover - a core dependency
        raise ImportError("reading a calibration file needs PyYAML: pip install pyyaml") from exc
    try:
        data = yaml.safe_load(text)
    except yaml.YAMLError as exc:
        raise ValueError(f"not valid YAML: {exc}".replace("\n", " ")) from None
    if not isinstance(data, dict):
        raise ValueError(f"a calibration file is a YAML mapping, got {type(data).__name__}")
    size = []
    for key in ("image_width", "image_height"):
        v = data.get(key)
        if isinstance(v, bool) or not isinstance(v, int) or v <= 0:
            raise ValueError(f"{key}: a positive integer is needed, got {v!r}")
        size.append(v)
    K = _matrix(data, "camera_matrix", 3, 3)
    if K[0] <= 0 or K[4] <= 0 or K[1] != 0 or K[3] != 0 or K[6:] != [0.0, 0.0, 1.0]:
        raise ValueError(f"camera_matrix: must be [[fx, 0, cx], [0, fy, cy], [0, 0, 1]] with fx, fy > 0, got {K}")
    model = data.get("distortion_model", "plumb_bob")
    if not isinstance(model, str):
        raise ValueError(f"distortion_model: a name is needed, got {model!r}")
    D = _matrix(data, "distortion_coefficients", 1, 0) if "distortion_coefficients" in data else []
    for key, r, c in (("rectification_matrix", 3, 3), ("projection_matrix", 3, 4)):
        if key in data:
            _matrix(data, key, r, c)
    if model not in DISTORTION_MODELS:
        raise ValueError(f"distortion_model: {distortion_problem(model, ())}")
    problem = distortion_problem(model, tuple(D)) if any(D) else None
    if problem:
        raise ValueError(f"distortion_coefficients: {problem}")
    return camera_from_ros(K, size[0], size[1], D, model)


def calibration_yaml(camera: Camera, name: str = "camera") -> str:
    """A ROS camera calibration YAML of the camera (:func:`parse_calibration` reads it back)."""
    r = ros_intrinsics(camera)

    def block(key: str, rows: int, cols: int, data: list[float]) -> str:
        return f"{key}:\n  rows: {rows}\n  cols: {cols}\n  data: [{', '.join(repr(float(x)) for x in data)}]\n"

    return (f"image_width: {camera.width}\nimage_height: {camera.height}\ncamera_name: {name}\n"
            + block("camera_matrix", 3, 3, r.K) + f"distortion_model: {r.distortion_model}\n"
            + block("distortion_coefficients", 1, len(r.D), r.D) + block("rectification_matrix", 3, 3, r.R)
            + block("projection_matrix", 3, 4, r.P))
