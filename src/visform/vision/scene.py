"""The whole scene in every camera: every robot (body, mast, ball), distractor objects, true visibility.

Configuration (pydantic, validated where a scenario enters): :class:`DistractorConfig` for an
object on the floor (a box, a vertical cylinder or a sphere, any colour), :data:`RGB` for a
ball's colour, :class:`SceneConfig` for what a scenario adds to the robots (``ball_color``
per robot, ``[[distractors]]``). Geometry (plain numpy, no validation): :class:`World` turns
the robots' poses into the objects of the scene, in the world and in any follower's camera
frame, and :func:`ray_hits` / :meth:`World.occluded_fraction` give the geometric truth of what
hides what (independent of any renderer).

Heights: a robot's camera is ``camera_height`` above the floor; the ball of leader L is at
``camera_height - h`` for its followers (h of (10), positive below the camera), as in
:func:`ball_heights`; a robot nobody follows carries its ball at the
median height of the others. The camera frame is that of (10): ``[X, Y, Z] = [-y_lf, z_cam - z, x_lf]``.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Annotated, Literal, NamedTuple

import numpy as np
from pydantic import BaseModel, ConfigDict, Field, field_validator, model_validator

from visform.formation import Formation
from visform.geometry import Array
from visform.vision import kernels

ORANGE = (255, 110, 20)  # the paper's orange ball

Channel = Annotated[int, Field(ge=0, le=255)]
RGB = tuple[Channel, Channel, Channel]  # 0-255 each

# the robot's simple body (m): a chassis box on the floor, a mast, a camera head
CHASSIS = (0.18, 0.14, 0.12)  # length, width, height
MAST_RADIUS = 0.008
HEAD = (0.05, 0.08, 0.06)  # the camera housing, behind the optical centre
BODY_COLOR = (70, 70, 80)
MAST_COLOR = (150, 150, 150)


class _Model(BaseModel):
    model_config = ConfigDict(extra="forbid", frozen=True)


class DistractorConfig(_Model):
    """An object on the floor that is not a robot: ``[[distractors]]`` in a scenario."""

    shape: Literal["box", "cylinder", "sphere"]
    # box: (length, width, height); cylinder: (radius, height); sphere: (radius,), m
    size: tuple[Annotated[float, Field(gt=0)], ...]
    position: tuple[float, float]  # world x, y of its centre (m)
    yaw: float = 0.0  # rad, boxes
    z: Annotated[float, Field(ge=0)] = 0.0  # height of its bottom above the floor (m)
    color: RGB = ORANGE

    @model_validator(mode="after")
    def _size_fits_shape(self) -> DistractorConfig:
        want = {"box": 3, "cylinder": 2, "sphere": 1}[self.shape]
        if len(self.size) != want:
            names = {"box": "(length, width, height)", "cylinder": "(radius, height)", "sphere": "(radius,)"}
            raise ValueError(f"size: a {self.shape} needs {want} values {names[self.shape]}, got {len(self.size)}")
        return self


class SceneConfig(_Model):
    """What the scene adds to the formation: ball colours per robot, distractors, the robots' bodies."""

    ball_color: dict[str, RGB] = {}  # robot name -> colour; absent robots: ORANGE
    distractors: tuple[DistractorConfig, ...] = ()
    camera_height: Annotated[float, Field(gt=0)] | None = None  # None: camera_height_for
    camera_offset: tuple[float, float] = (0.0, 0.0)  # the optical centre's (forward, left) offset on the robot, m
    bodies: bool = True  # draw every robot's chassis, mast and camera head (robots occlude balls)
    every_robot_has_a_ball: bool = True  # also the robots nobody follows

    @field_validator("ball_color")
    @classmethod
    def _names(cls, v):
        for k in v:
            if not k:
                raise ValueError("ball_color: empty robot name")
        return v


@dataclass(frozen=True)
class Thing:
    """One object of the scene (world frame). ``kind``: ball, chassis, mast, head or distractor."""

    kind: str
    shape: str  # sphere, box, cylinder
    owner: int  # robot index (-1: a distractor)
    index: int  # distractor index (-1 for robots' parts)
    center: Array  # sphere: centre; box: centre; cylinder: centre of its bottom disc (3,)
    size: tuple[float, ...]  # sphere (r,), box (l, w, h), cylinder (r, h)
    yaw: float
    color: tuple[int, int, int]


def rgb(color: tuple[int, ...]) -> tuple[int, int, int]:
    """A colour (r, g, b), 0-255 each, as a :class:`Thing` holds it."""
    r, g, b = color
    return (r, g, b)


_RHO: dict[tuple[str, tuple[float, ...]], float] = {}


def _bounding_radius(shape: str, size: tuple[float, ...]) -> float:
    key = (shape, size)
    if key not in _RHO:
        _RHO[key] = (size[0] if shape == "sphere" else 0.5 * float(np.linalg.norm(size)) if shape == "box"
                     else float(np.hypot(size[0], size[1] / 2)))
    return _RHO[key]


def bounding_spheres(things) -> tuple[np.ndarray, np.ndarray]:
    """Centres (n, 3) and radii (n,) of spheres that contain each object (a cylinder's centre at mid-height)."""
    C = np.array([t.center if t.shape != "cylinder" else t.center + [0.0, 0.0, t.size[1] / 2] for t in things])
    rho = np.array([_bounding_radius(t.shape, t.size) for t in things])
    return C, rho


def ball_heights(formation: Formation, camera_height: float) -> dict[int, float]:
    """Height of each leader's ball above the floor; ValueError when the pairs' h disagree."""
    z: dict[int, float] = {}
    for _f, l, h in zip(formation.followers, formation.leaders_of_followers, formation.height, strict=False):
        want = camera_height - h
        if int(l) in z and abs(z[int(l)] - want) > 1e-9:
            raise ValueError(
                f"robot {formation.names[l]!r} would need two ball heights ({z[int(l)]:g}, {want:g} m) "
                "for its followers' h; MuJoCo has one ball per leader"
            )
        z[int(l)] = want
    return z


def camera_height_for(formation: Formation, ball_radius: float, minimum: float = 0.35) -> float:
    """The cameras' height above the floor: ``minimum``, raised so that every ball below a camera
    clears the robots' chassis (top 0.12 m) by 2 cm."""
    h = np.asarray(formation.height, float)
    need = float(h.max()) + ball_radius + CHASSIS[2] + 0.02 if h.size else 0.0
    return max(minimum, need)


def ball_heights_all(formation: Formation, camera_height: float, every_robot: bool = True) -> dict[int, float]:
    """Ball height above the floor of every robot: its followers' h, else the median of the others."""
    z = ball_heights(formation, camera_height)
    if every_robot:
        default = float(np.median(list(z.values()))) if z else camera_height
        for i in range(len(formation.names)):
            z.setdefault(i, default)
    return z


class World:
    """The objects of the scene as functions of the robots' poses (N, 3)."""

    def __init__(
        self, formation: Formation, config: SceneConfig, ball_radius: float, camera_height: float | None = None
    ):
        self.camera = formation.camera
        names = list(formation.names)
        for k in config.ball_color:
            if k not in names:
                raise ValueError(f"ball_color: no robot named {k!r} (robots: {', '.join(names)})")
        self.formation = formation
        self.config = config
        self.ball_radius = float(ball_radius)
        self.camera_height = float(camera_height or config.camera_height or camera_height_for(formation, ball_radius))
        self.ball_z = ball_heights_all(formation, self.camera_height, config.every_robot_has_a_ball)
        self.colors = [rgb(config.ball_color.get(n, ORANGE)) for n in names]
        self.has_camera = set(int(i) for i in formation.followers)
        self.distractors = [
            Thing(
                "distractor",
                d.shape,
                -1,
                k,
                np.array(
                    [
                        d.position[0],
                        d.position[1],
                        d.z
                        + (d.size[0] if d.shape == "sphere" else 0.0)
                        + (d.size[2] / 2 if d.shape == "box" else 0.0),
                    ]
                ),
                tuple(d.size),
                d.yaw,
                rgb(d.color),
            )
            for k, d in enumerate(config.distractors)
        ]
        self._parts: dict[int, tuple[float | None, tuple[tuple[float, float], ...], float | None]] = {}

    def parts(self, i: int) -> tuple[float | None, tuple[tuple[float, float], ...], float | None]:
        """Robot i's parts above its chassis, the same at every pose: its ball's height (None: no ball), its mast's
        pieces ``(bottom, length)`` and its camera head's height (None: no camera). Computed once per robot."""
        cache = self._parts
        if i not in cache:
            R, top = self.ball_radius, CHASSIS[2]
            zb = self.ball_z.get(i)
            zc = self.camera_height if i in self.has_camera else None
            # the mast from the chassis up to the ball and the camera head, never through the ball or
            # the head (nothing at the optical centre: MuJoCo cannot hide a robot's parts from its own camera)
            holes = ([] if zb is None else [(zb - R, zb + R)]) + (
                [] if zc is None else [(zc - HEAD[2] / 2, zc + HEAD[2] / 2)]
            )
            end = max(h[0] for h in holes) if holes else top
            mast = tuple((lo, hi - lo) for lo, hi in _subtract((top, end), holes) if hi - lo > 1e-3)
            cache[i] = (zb, mast, zc)
        return cache[i]

    def things(self, poses: Array) -> list[Thing]:
        """Every object at the poses (N, 3): balls, bodies, then distractors."""
        out = []
        R = self.ball_radius
        bodies = self.config.bodies
        for i, (x, y, th) in enumerate(np.asarray(poses, float)):
            zb, mast, zc = self.parts(i)
            if zb is not None:
                out.append(Thing("ball", "sphere", i, -1, np.array([x, y, zb]), (R,), 0.0, self.colors[i]))
            if not bodies:
                continue
            out.append(Thing("chassis", "box", i, -1, np.array([x, y, CHASSIS[2] / 2]), CHASSIS, th, BODY_COLOR))
            for lo, length in mast:
                out.append(Thing("mast", "cylinder", i, -1, np.array([x, y, lo]), (MAST_RADIUS, length), 0.0,
                                 MAST_COLOR))
            if zc is not None:  # the head sits behind the optical centre (never in its own camera's view)
                c, s = np.cos(th), np.sin(th)
                ox, oy = self.config.camera_offset
                off = ox - HEAD[0] / 2 - 0.005
                out.append(Thing("head", "box", i, -1, np.array([x + c * off - s * oy, y + s * off + c * oy, zc]), HEAD,
                                 th, BODY_COLOR))
        out.extend(self.distractors)
        return out

    def camera_pose(self, pose: Array) -> Array:
        """Where a robot at ``pose`` (x, y, theta) has its camera: ``pose`` moved by ``camera_offset`` (forward, left)
        in its own frame (``pose`` itself without an offset)."""
        ox, oy = self.config.camera_offset
        if ox == 0.0 and oy == 0.0:
            return pose
        x, y, th = pose
        c, s = np.cos(th), np.sin(th)
        return np.array([x + c * ox - s * oy, y + s * ox + c * oy, th])

    def to_camera(self, pose: Array, points: Array) -> Array:
        """World points (..., 3) into the camera frame (10) of a camera at ``pose`` (a robot's :meth:`camera_pose`)."""
        x, y, th = pose
        c, s = np.cos(th), np.sin(th)
        d = np.asarray(points, float)
        if d.ndim == 2 and d.shape[1] == 3:  # the common case, compiled: the same arithmetic
            return kernels.camera_frame(float(x), float(y), float(c), float(s), float(self.camera_height),
                                        np.ascontiguousarray(d))
        dx, dy = d[..., 0] - x, d[..., 1] - y
        return np.stack([s * dx - c * dy, self.camera_height - d[..., 2], c * dx + s * dy], axis=-1)

    def ray_to_world(self, pose: Array, rays: Array) -> tuple[Array, Array]:
        """Camera-frame ray directions (K, 3) of a camera at ``pose`` to a world origin (3,) and world directions
        (K, 3)."""
        x, y, th = pose
        c, s = np.cos(th), np.sin(th)
        X, Y, Z = rays[:, 0], rays[:, 1], rays[:, 2]
        # inverse of to_camera: dx = s X + c Z, dy = -c X + s Y... (rotation transpose)
        d = np.stack([s * X + c * Z, -c * X + s * Z, -Y], axis=-1)
        return np.array([x, y, self.camera_height]), d

    def occluded_fraction(
        self, poses: Array, viewer: int, target: Thing, things: list[Thing] | None = None, n_rays: int = 48
    ) -> float:
        """Fraction of the target ball's silhouette, seen from robot ``viewer``, hidden by other objects.

        Rays through the ball's image (its centre and three rings inside the cone of angular
        radius alpha) are cast against every other object (exact ray-sphere, ray-box and
        ray-cylinder intersections); a ray is hidden when something is hit before the ball. Only objects whose
        bounding sphere reaches into the ball's cone, and not wholly behind the ball, are tested (a mast: its own
        cylinder against the cone); most frames have none (:func:`visform.vision.kernels.occluded`).
        """
        things = self.things(poses) if things is None else things
        pose = np.ascontiguousarray(self.camera_pose(np.asarray(poses, float)[viewer]), float)
        shapes, C, S, Y = pack([th for th in things if th is not target and th.owner != viewer])
        return float(kernels.occluded(pose, self.camera_height, np.asarray(target.center, float), float(target.size[0]),
                                      shapes, C, S, Y, int(n_rays)))


_SHAPES = {"sphere": kernels.SPHERE, "box": kernels.BOX, "cylinder": kernels.CYLINDER}


def pack(things: list[Thing]) -> tuple[Array, Array, Array, Array]:
    """Objects as :func:`visform.vision.kernels.ray_hit` takes them: shapes (n,), centres (n, 3), sizes (n, 3: padded
    with zeros), yaws (n,)."""
    n = len(things)
    shapes, C, S, Y = np.empty(n, np.int64), np.empty((n, 3)), np.zeros((n, 3)), np.empty(n)
    for k, t in enumerate(things):
        shapes[k], C[k], Y[k] = _SHAPES[t.shape], t.center, t.yaw
        S[k, : len(t.size)] = t.size
    return shapes, C, S, Y


def segment_may_enter_cone(A: Array, B: Array, r: float, w: Array, alpha: float) -> bool:
    """Whether a cylinder of radius ``r`` around the segment ``A B`` can reach into the cone of half-angle ``alpha``
    around the unit ``w`` (apex at the origin), conservatively (False only when it cannot).

    A point X makes ``sin angle(X, w) = dist(X, line w) / |X|``; in the cylinder ``dist >= d - r`` with ``d`` the
    segment's least distance to the line (a quadratic in the segment's parameter, its minimum clipped to [0, 1]) and
    ``|X| <= max(|A|, |B|) + r``: when ``d - r > sin(alpha) (max(|A|, |B|) + r)`` no point is inside the cone."""
    return bool(kernels.may_enter_cone(np.asarray(A, float), np.asarray(B, float), float(r), np.asarray(w, float),
                                       float(alpha)))


def _subtract(interval: tuple[float, float], holes: list[tuple[float, float]]) -> list[tuple[float, float]]:
    """The parts of ``interval`` outside every hole."""
    parts = [interval]
    for a, b in holes:
        parts = [q for lo, hi in parts for q in ((lo, min(hi, a)), (max(lo, b), hi)) if q[1] > q[0]]
    return parts


def ray_hits(thing: Thing, o: Array, d: Array) -> Array:
    """Distance along unit rays ``o + t d`` (d: (K, 3)) to the first hit of the object, inf if missed."""
    d = np.asarray(d, float)
    inf = np.full(len(d), np.inf)
    if thing.shape == "sphere":
        oc = o - thing.center
        b = d @ oc
        disc = b * b - (oc @ oc - thing.size[0] ** 2)
        t = -b - np.sqrt(np.maximum(disc, 0))
        return np.where((disc >= 0) & (t > 0), t, inf)
    if thing.shape == "box":
        c, s = np.cos(thing.yaw), np.sin(thing.yaw)
        Rt = np.array([[c, s, 0], [-s, c, 0], [0, 0, 1]])  # world -> box frame
        ol = Rt @ (o - thing.center)
        dl = d @ Rt.T
        half = np.asarray(thing.size) / 2
        with np.errstate(divide="ignore", invalid="ignore"):
            t1 = (-half - ol) / dl
            t2 = (half - ol) / dl
        t1 = np.where(np.isnan(t1), -np.inf, t1)
        t2 = np.where(np.isnan(t2), np.inf, t2)
        tmin = np.minimum(t1, t2).max(axis=1)
        tmax = np.maximum(t1, t2).min(axis=1)
        return np.where((tmax >= tmin) & (tmin > 0), tmin, inf)
    # vertical cylinder: bottom centre, radius r, height h
    r, h = thing.size
    oc = o - thing.center
    a = d[:, 0] ** 2 + d[:, 1] ** 2
    b = d[:, 0] * oc[0] + d[:, 1] * oc[1]
    cc = oc[0] ** 2 + oc[1] ** 2 - r * r
    disc = b * b - a * cc
    with np.errstate(divide="ignore", invalid="ignore"):
        ts = (-b - np.sqrt(np.maximum(disc, 0))) / a
    zs = oc[2] + ts * d[:, 2]
    side = np.where((disc >= 0) & (a > 0) & (ts > 0) & (zs >= 0) & (zs <= h), ts, np.inf)
    caps = np.full(len(d), np.inf)
    for zc in (0.0, h):
        with np.errstate(divide="ignore", invalid="ignore"):
            tc = (zc - oc[2]) / d[:, 2]
            xc, yc = oc[0] + tc * d[:, 0], oc[1] + tc * d[:, 1]
        caps = np.minimum(caps, np.where((tc > 0) & (xc * xc + yc * yc <= r * r), tc, np.inf))
    return np.minimum(side, caps)


N_SEGMENTS = 24  # a cylinder is drawn as a 24-sided prism (a mast: 8)


_LOCAL: dict[tuple[float, ...], Array] = {}


def _box_corners(t: Thing) -> Array:
    if t.size not in _LOCAL:  # the corners about the centre, unrotated (once per size)
        l, w, h = t.size
        k = np.arange(8)
        _LOCAL[t.size] = np.column_stack(
            [np.where(k & 1, l / 2, -l / 2), np.where(k & 2, w / 2, -w / 2), np.where(k & 4, h / 2, -h / 2)]
        )
    c, s = np.cos(t.yaw), np.sin(t.yaw)
    return t.center + _LOCAL[t.size] @ np.array([[c, s, 0], [-s, c, 0], [0, 0, 1]])


def _segments(t: Thing) -> int:
    return 8 if t.kind == "mast" else N_SEGMENTS


class CameraView(NamedTuple):
    """The scene in one robot's camera: the objects drawn (:class:`~visform.vision.render.Sphere`,
    :class:`~visform.vision.render.Solid`, :class:`~visform.vision.render.Segment`, camera frame), the Things they
    came from, and every Thing's bounding centre in the camera frame (n, 3: :func:`bounding_spheres`' centres, a
    cylinder's at mid-height), what the culling and :meth:`visform.vision.measure.SceneMeasurement.source_of` read."""

    objects: list
    sources: list[Thing]
    centers: Array


_PLANES: dict[object, Array] = {}


def _side_planes(cam) -> Array:
    """The unit normals (4, 3) of the camera's four side planes (into the view), once per camera (a distorted
    camera's: around what its raw image sees, :meth:`visform.camera.Camera.raw_bounds`)."""
    if cam not in _PLANES:
        lo, hi = cam.normalize([0.0, 0.0]), cam.normalize([float(cam.width), float(cam.height)])
        if cam.distorted:
            box = cam.raw_bounds()
            lo = cam.normalize(np.minimum(box[:, 0], 0.0) - 2.0)
            hi = cam.normalize(np.maximum(box[:, 1], [cam.width, cam.height]) + 2.0)
        planes = np.array([[1, 0, -lo[0]], [-1, 0, hi[0]], [0, 1, -lo[1]], [0, -1, hi[1]]], float)
        _PLANES[cam] = planes / np.linalg.norm(planes, axis=1)[:, None]
    return _PLANES[cam]


_RINGS: dict[tuple[float, float, int], Array] = {}


def _cylinder_offsets(r: float, h: float, n: int) -> Array:
    """A prism's vertices (2 n, 3) about its bottom centre: the ring of radius r at 0 and at h (once per size)."""
    key = (r, h, n)
    if key not in _RINGS:
        ang = np.linspace(0, 2 * np.pi, n, endpoint=False)
        ring = np.column_stack([r * np.cos(ang), r * np.sin(ang), np.zeros(n)])
        _RINGS[key] = np.concatenate([ring, ring + [0, 0, h]])
    return _RINGS[key]


def camera_objects(world: World, pose: Array, things: list[Thing], viewer: int | None = None):
    """The objects as :class:`~visform.vision.render.Sphere` / :class:`~visform.vision.render.Solid` in the
    camera frame of a robot at ``pose`` (the viewer's own parts left out), and the Things they came from."""
    view = camera_view(world, pose, things, viewer)
    return view.objects, view.sources


def camera_view(world: World, pose: Array, things: list[Thing], viewer: int | None = None) -> CameraView:
    """The scene in the camera of a robot at ``pose`` (:class:`CameraView`; the viewer's own parts left out): objects
    culled by their bounding spheres (behind the camera or outside a side plane), every point of those kept taken
    into the camera frame at once."""
    from visform.vision.render import Segment, Solid, Sphere, box_faces, cylinder_faces

    cam = getattr(world, "camera", None)
    if not things:
        return CameraView([], [], np.zeros((0, 3)))
    C, rho = bounding_spheres(things)
    P = world.to_camera(pose, C)
    keep = [True] * len(things)
    if cam is not None:
        keep = ((P[:, 2] + rho >= 0.02) & ~(P @ _side_planes(cam).T < -rho[:, None]).any(axis=1)).tolist()
    kept, points = [], []
    for k, (t, ok) in enumerate(zip(things, keep)):
        if not ok or (viewer is not None and t.owner == viewer):
            continue
        if t.kind == "mast":
            points.append(np.stack([t.center, t.center + [0.0, 0.0, t.size[1]]]))
        elif t.shape == "sphere":
            if P[k, 2] <= t.size[0]:  # P[k]: the sphere's centre in the camera frame
                continue
            points.append(None)
        elif t.shape == "box":
            points.append(_box_corners(t))
        else:
            points.append(t.center + _cylinder_offsets(t.size[0], t.size[1], _segments(t)))
        kept.append(k)
    if not kept:
        return CameraView([], [], P)
    solids = [p for p in points if p is not None]
    V = world.to_camera(pose, np.concatenate(solids)) if solids else P[:0]
    objs, src, at = [], [], 0
    for k, p in zip(kept, points):
        t = things[k]
        if p is None:
            objs.append(Sphere(tuple(P[k]), t.size[0], t.color))
            src.append(t)
            continue
        Vk, at = V[at : at + len(p)], at + len(p)
        if t.kind == "mast":
            objs.append(Segment(Vk[0], Vk[1], t.size[0], t.color))
        elif (Vk[:, 2] <= 0).all():
            continue
        elif t.shape == "box":
            objs.append(Solid(Vk, box_faces(), t.color))
        else:
            objs.append(Solid(Vk, cylinder_faces(_segments(t)), t.color, prism=True))
        src.append(t)
    return CameraView(objs, src, P)
