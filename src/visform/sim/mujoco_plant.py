"""MuJoCo physics for the sampled loop (``[measurement] source = "mujoco"``, extra ``mujoco``).

Every robot is a two-wheeled differential-drive body (:class:`RobotModel`: a chassis resting on its two
wheels and a rear ball caster, the wheels on hinge joints driven by torque-limited velocity servos, the
casters frictionless, a front anti-tip caster just above the floor) on a checkered floor, with the visual
body of :class:`visform.vision.scene.World` (a box, a mast, a camera head); every robot carries
its ball (the scene's colour, orange by default), every follower a camera with the scenario's
intrinsics, and the scene's distractors stand on the floor. The cameras see each other. A unicycle
command ``(v, omega)`` is mapped to wheel speeds ``(v -+ omega b/2) / r``; what the robot
then does (wheel slip, actuator lag, the chassis pitching) is MuJoCo's. Images are rendered
offscreen (``MUJOCO_GL=egl`` by default; Mesa's software renderer works).

Heights: the ball of leader L is at ``z_cam - h`` above the floor for each of its followers
(camera height ``z_cam``, h of (10) positive when the ball is below the camera), so every
pair's h must agree with one ball height per leader.
"""

from __future__ import annotations

from typing import NamedTuple

import numpy as np

from visform.camera import Camera
from visform.formation import Formation
from visform.geometry import Array
from visform.sim.engine import set_heading_k
from visform.vision import require_cv2, require_mujoco
from visform.vision.render import LENS_INTERPOLATION, lens_for
from visform.vision.scene import SceneConfig, World, ball_heights, camera_height_for

__all__ = ["ROBOT", "TIMESTEP", "MujocoPlant", "RobotModel", "ball_heights", "camera_height_for", "import_mujoco",
           "model_xml"]

WHEEL_RADIUS = 0.035
WHEEL_BASE = 0.18
TIMESTEP = 0.002


import_mujoco = require_mujoco  # the plant's name for it (offscreen rendering by EGL; ImportError naming the extra)


def _rgba(color) -> str:
    return " ".join(f"{c / 255:.4f}" for c in color) + " 1"


def _visual_geom(t, origin_z: float = 0.0, name: str = "") -> str:
    """An MJCF geom (visual only: no contacts, no mass to speak of) for a scene Thing, z shifted by ``-origin_z``."""
    x, y, z = t.center
    nm = f' name="{name}"' if name else ""
    common = f'rgba="{_rgba(t.color)}" contype="0" conaffinity="0" mass="0.0001"'
    if t.shape == "sphere":
        return f'<geom{nm} type="sphere" size="{t.size[0]}" pos="{x} {y} {z - origin_z}" {common}/>'
    if t.shape == "box":
        l, w, h = t.size
        return (
            f'<geom{nm} type="box" size="{l / 2} {w / 2} {h / 2}" pos="{x} {y} {z - origin_z}" '
            f'euler="0 0 {np.degrees(t.yaw)}" {common}/>'
        )
    r, h = t.size
    return f'<geom{nm} type="cylinder" size="{r} {h / 2}" pos="{x} {y} {z + h / 2 - origin_z}" {common}/>'


class RobotModel(NamedTuple):
    """The physical robot every body is (SI units; docs/plants.md, "The MuJoCo model"): a TurtleBot-like
    differential drive, two driven wheels on the axle (the body's origin, ``WHEEL_RADIUS`` above the floor,
    ``WHEEL_BASE`` apart), a rear ball caster on the floor and a front anti-tip caster just above it.

    - ``chassis_mass`` at ``com`` (from the axle's midpoint: 2 cm behind it, a quarter of the way to the rear
      caster; a TurtleBot3 Burger's base sits 40 % of the way to its caster), ``chassis_inertia`` the principal
      moments of the chassis box (0.18 x 0.14 x 0.05 m, 2 kg): the robot rests on three points (two wheels, the
      rear caster), so it stands level and does not rock. Full braking torque tips it forward onto the front
      caster (``caster_gap`` above the floor: 2.3 degrees), where it slides; with the centre 3 cm back it would not
      tip, but full torque from backward motion would then lift the wheels (the moment about the rear caster: the
      motors' reaction and the inertia against the weight's lever of 4.5 cm).
    - the casters are frictionless ball casters (a contact with only a normal force, ``condim = 1``, taking
      precedence over the floor's friction): a free-rolling ball carries weight and no tangential force.
    - each wheel: ``wheel_mass``; its collision shape is a sphere of the wheel's radius (a single contact point, as
      a tyre's narrow patch: a cylinder touches the floor along its two rims, which scrub in a turn), drawn as a
      cylinder; ``wheel_friction`` rubber on a floor; ``wheel_armature`` the gear motor's rotor inertia seen at the
      wheel (a rotor of 1.6e-7 kg m^2 behind an 80:1 gearbox: J N^2 = 1e-3 kg m^2), ``wheel_damping`` its viscous
      friction (N m s/rad).
    - each wheel's motor: a velocity servo of gain ``kv`` (N m s/rad), torque up to ``torque`` (N m), wheel speed
      command up to ``wheel_speed`` (rad/s)."""

    chassis_mass: float = 2.0
    com: tuple[float, float, float] = (-0.02, 0.0, 0.03)
    chassis_inertia: tuple[float, float, float] = (0.0037, 0.0058, 0.0087)
    wheel_mass: float = 0.15
    wheel_friction: float = 1.0
    wheel_armature: float = 1e-3
    wheel_damping: float = 1e-3
    caster_x: tuple[float, float] = (-0.075, 0.075)  # rear, front (m, from the axle)
    caster_gap: tuple[float, float] = (0.0, 0.003)  # each caster's bottom above the floor at rest (m)
    caster_radius: float = 0.015
    kv: float = 0.5
    torque: float = 0.25
    wheel_speed: float = 60.0


ROBOT = RobotModel()


def _wheel(name: str, side: str, y: float, m: RobotModel) -> str:
    """A driven wheel: its hinge (armature, damping), a collision sphere of radius ``WHEEL_RADIUS`` (hidden, group
    3), the visual cylinder."""
    return (
        f'<body name="{name}_w{side}" pos="0 {y} 0"><joint name="{name}_j{side}" type="hinge" axis="0 1 0" '
        f'damping="{m.wheel_damping}" armature="{m.wheel_armature}"/>'
        f'<geom type="sphere" size="{WHEEL_RADIUS}" friction="{m.wheel_friction} 0.01 0.0001" mass="{m.wheel_mass}" '
        f'group="3" rgba=".1 .1 .1 0"/>'
        f'<geom type="cylinder" size="{WHEEL_RADIUS} 0.012" euler="90 0 0" contype="0" conaffinity="0" mass="0" '
        f'rgba=".1 .1 .1 1"/></body>'
    )


def camera_xml(camera: Camera) -> str:
    """The intrinsics of an MJCF camera: MuJoCo's ``resolution``, ``focalpixel`` and ``principalpixel`` (the principal
    point's offset from the image centre, ``(W/2 - cx, H/2 - cy)``: MuJoCo's images put visform's ``cx`` there,
    pixel centres at ``j + 0.5``; tests/test_camera_calibration.py measures it), on a sensor of 10 um pixels."""
    c = camera
    return (f'resolution="{c.width} {c.height}" focalpixel="{c.fx!r} {c.fy!r}" '
            f'principalpixel="{c.width / 2 - c.cx!r} {c.height / 2 - c.cy!r}" sensorsize="{c.width * 1e-5!r} '
            f'{c.height * 1e-5!r}"')


def _robot_body(i: int, name: str, pose: Array, parts_at_origin, camera_height: float | None, intrinsics: str,
                m: RobotModel = ROBOT, offset: tuple[float, float] = (0.0, 0.0)) -> str:
    """The MJCF body of robot ``name`` at ``pose``: chassis (``m``'s mass, centre and inertia), casters, two driven
    wheels, its visual parts (``parts_at_origin``, scene Things built at the origin), and with ``camera_height`` its
    camera."""
    x, y, th = pose
    cx, cy, cz = m.com
    parts = [
        f'<body name="{name}" pos="{x} {y} {WHEEL_RADIUS}" euler="0 0 {np.degrees(th)}">',
        "<freejoint/>",
        f'<inertial pos="{cx} {cy} {cz}" mass="{m.chassis_mass}" diaginertia="{" ".join(map(str, m.chassis_inertia))}"'
        "/>",
        '<geom type="box" size="0.09 0.07 0.025" pos="0 0 0.03" rgba=".25 .25 .3 1"/>',
    ]
    for xc, gap in zip(m.caster_x, m.caster_gap):
        zc = m.caster_radius + gap - WHEEL_RADIUS
        parts.append(f'<geom type="sphere" size="{m.caster_radius}" pos="{xc} 0 {zc:.6g}" condim="1" priority="1"/>')
    parts += [_wheel(name, side, yy, m) for side, yy in (("l", WHEEL_BASE / 2), ("r", -WHEEL_BASE / 2))]
    for t in parts_at_origin:
        parts.append(_visual_geom(t, WHEEL_RADIUS, f"{name}_ball" if t.kind == "ball" else ""))
    if camera_height is not None:
        parts.append(
            f'<camera name="{name}_cam" pos="{offset[0]} {offset[1]} {camera_height - WHEEL_RADIUS}" '
            f'xyaxes="0 -1 0 0 0 1" {intrinsics}/>'
        )
    parts.append("</body>")
    return "\n".join(parts)


def model_xml(
    formation: Formation,
    poses0: Array,
    camera: Camera,
    ball_radius: float,
    camera_height: float | None = None,
    scene=None,
    robot: RobotModel = ROBOT,
    timestep: float = TIMESTEP,
) -> str:
    """The MJCF of the formation at its initial poses: every robot with its body and ball (the scene's
    colours), every follower's camera, the scene's distractors (:class:`visform.vision.scene.SceneConfig`); every
    robot the physical ``robot``, MuJoCo's time step ``timestep`` (s). A distorted camera renders its pinhole
    canvas (:func:`visform.vision.render.lens_for`), which :meth:`MujocoPlant.render` takes through the lens."""
    pinhole = lens_for(camera).canvas if camera.distorted else camera
    world = World(formation, scene or SceneConfig(), ball_radius, camera_height)
    camera_height = world.camera_height
    for l, zb in world.ball_z.items():
        if zb - ball_radius <= 0:
            raise ValueError(f"the ball of {formation.names[l]!r} would be below the floor (z = {zb:g} m)")
    followers = set(int(i) for i in formation.followers)
    # every robot's visual parts, built at the origin, in its body frame (origin at the wheel axis)
    at_origin = world.things(np.zeros((len(formation.names), 3)))
    bodies = [_robot_body(i, name, poses0[i], [t for t in at_origin if t.owner == i],
                          camera_height if i in followers else None, camera_xml(pinhole), robot,
                          world.config.camera_offset)
              for i, name in enumerate(formation.names)]
    distractors = "\n".join(_visual_geom(t, 0.0, f"distractor{t.index}") for t in world.distractors)
    acts = "\n".join(
        f'<velocity name="{n}_a{s}" joint="{n}_j{s}" kv="{robot.kv}" ctrlrange="-{robot.wheel_speed} '
        f'{robot.wheel_speed}" forcerange="-{robot.torque} {robot.torque}"/>'
        for n in formation.names
        for s in "lr"
    )
    return f"""<mujoco model="visform">
<option timestep="{timestep}" integrator="implicitfast"/>
<visual><global offwidth="{pinhole.width}" offheight="{pinhole.height}"/><quality shadowsize="0"/>
<headlight ambient=".45 .45 .45" diffuse=".6 .6 .6"/></visual>
<asset><texture name="grid" type="2d" builtin="checker" rgb1=".59 .57 .55" rgb2=".37 .36 .35" width="512" height="512"/>
<texture name="sky" type="skybox" builtin="gradient" rgb1=".55 .69 .82" rgb2=".35 .45 .6" width="64" height="64"/>
<material name="grid" texture="grid" texrepeat="50 50"/></asset>
<worldbody><geom name="floor" type="plane" size="50 50 0.1" material="grid" friction="1 0.01 0.0001"/>
{chr(10).join(bodies)}
{distractors}
</worldbody>
<actuator>{acts}</actuator>
</mujoco>"""


class MujocoPlant:
    """The robots in MuJoCo (a :class:`visform.sim.plant.Plant`): set unicycle commands, advance, read poses and
    MuJoCo's state, render a follower's camera. :meth:`place` puts the robots at given poses instead (MuJoCo's
    renderer for another plant's robots: ``[sim] plant = "kinematic"`` with ``[measurement] source = "mujoco"``).

    The physics keeps the time it is given: :meth:`advance` steps ``timestep`` (``TIMESTEP``) until MuJoCo's time is
    the sum of the pieces held, to the nearest step (a piece of 3.3 ms, at 30 Hz, is not rounded up to 4 ms each
    time), in one ``mj_step`` call per piece; the poses are read once per piece, into a new array (a caller may keep
    it). MuJoCo's renderer is made on the first :meth:`render` (never for the geometric and rendered sources). Every
    robot is ``robot`` (:class:`RobotModel`)."""

    def __init__(
        self, formation: Formation, poses0: Array, ball_radius: float, camera_height: float | None = None, scene=None,
        robot: RobotModel = ROBOT, timestep: float = TIMESTEP,
    ):
        mujoco = import_mujoco()
        self._mj = mujoco
        self.formation = formation
        cam = formation.camera
        self.camera_height = camera_height or getattr(scene, "camera_height", None) or camera_height_for(
            formation, ball_radius)
        self.model = mujoco.MjModel.from_xml_string(
            model_xml(formation, np.asarray(poses0, float), cam, ball_radius, self.camera_height, scene, robot,
                      timestep))
        self.robot, self.timestep = robot, float(timestep)
        self.data = mujoco.MjData(self.model)
        mujoco.mj_forward(self.model, self.data)
        self._bodies = np.array([self.model.body(n).id for n in formation.names], np.intp)
        self._ctrl = self.data.ctrl.reshape(len(formation.names), 2)  # a view: (left, right) per robot
        self._ids: dict[tuple[str, str], int] = {}  # geom and camera ids by (kind, name)
        self._held = 0.0  # the time held so far (s), which MuJoCo's steps follow
        self._steps = 0
        self._renderer = None
        self._read()

    def _read(self) -> None:
        """The poses and headings of the state now, into new arrays."""
        R = self.data.xmat[self._bodies]  # (N, 9) rows of the chassis' rotation
        poses = np.empty((len(self._bodies), 3))
        poses[:, :2] = self.data.xpos[self._bodies, :2]
        poses[:, 2] = np.arctan2(R[:, 3], R[:, 0])
        heading = np.empty((len(self._bodies), 2))
        set_heading_k(poses, heading)
        self._poses, self._heading = poses, heading

    def _id(self, kind: str, name: str) -> int:
        key = (kind, name)
        if key not in self._ids:
            self._ids[key] = int(self.model.geom(name).id if kind == "geom" else self.model.camera(name).id)
        return self._ids[key]

    def poses(self) -> Array:
        """(N, 3) ``x, y, theta`` of every robot's chassis."""
        return self._poses

    def heading(self) -> Array:
        """(N, 2) the cosine and sine of every robot's heading."""
        return self._heading

    def state(self) -> dict:
        """MuJoCo's state: time, joint positions and velocities, actuator controls (copies)."""
        d = self.data
        return {"time": float(d.time), "qpos": d.qpos.copy(), "qvel": d.qvel.copy(), "ctrl": d.ctrl.copy()}

    def place(self, poses: Array) -> None:
        """Every robot's chassis at ``poses`` (N, 3), upright at its initial height, at rest (no physics step)."""
        for i, name in enumerate(self.formation.names):
            adr = self.model.jnt_qposadr[self.model.body(name).jntadr[0]]
            x, y, th = poses[i]
            self.data.qpos[adr:adr + 7] = (x, y, self.model.qpos0[adr + 2], np.cos(th / 2), 0.0, 0.0, np.sin(th / 2))
        self.data.qvel[:] = 0.0
        self._mj.mj_forward(self.model, self.data)
        self._read()

    def advance(self, u: Array, dt: float) -> None:
        """Hold wheel speeds for unicycle commands ``u`` (N, 2) during ``dt`` s of physics."""
        v, w = u[:, 0], u[:, 1]
        self._ctrl[:, 0] = (v - w * WHEEL_BASE / 2) / WHEEL_RADIUS
        self._ctrl[:, 1] = (v + w * WHEEL_BASE / 2) / WHEEL_RADIUS
        self._held += max(float(dt), 0.0)
        n = int(round(self._held / self.timestep)) - self._steps
        if n > 0:
            self._mj.mj_step(self.model, self.data, nstep=n)
            self._steps += n
            self._read()

    def ball_in_camera(self, follower_name: str, leader_name: str) -> Array:
        """The leader's ball centre in the follower's camera frame of (10) (X right, Y down, Z forward),
        from MuJoCo's state (the chassis' pitch and roll included)."""
        b = self.data.geom_xpos[self._id("geom", f"{leader_name}_ball")]
        c = self._id("camera", f"{follower_name}_cam")
        R = self.data.cam_xmat[c].reshape(3, 3)  # columns: camera x (right), y (up), z (backwards)
        p = R.T @ (b - self.data.cam_xpos[c])
        return np.array([p[0], -p[1], -p[2]])

    def render(self, follower_name: str) -> Array:
        """The RGB image of a follower's camera (H, W, 3) uint8 (a distorted camera's: MuJoCo's image of the pinhole
        canvas through the lens, :class:`visform.vision.render.Lens`)."""
        cam = self.formation.camera
        lens = lens_for(cam) if cam.distorted else None
        if self._renderer is None:
            size = cam if lens is None else lens.canvas
            self._renderer = self._mj.Renderer(self.model, size.height, size.width)
        self._renderer.update_scene(self.data, camera=self._id("camera", f"{follower_name}_cam"))
        img = self._renderer.render()
        if lens is None:
            return img
        cv2 = require_cv2()
        return cv2.remap(img, lens.map_x, lens.map_y, LENS_INTERPOLATION, borderMode=cv2.BORDER_CONSTANT)
