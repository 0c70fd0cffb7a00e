"""ROS 1 (rospy) follower node, the same behaviour as the ROS 2 one (extra ``ros1``; rospy and the
message packages come from Debian's packages: ``python3-rospy python3-sensor-msgs ...``, docs/ros.md).

Node ``visform_follower`` in namespace ``/R`` unless ``__ns:=`` or ``ROS_NAMESPACE`` says otherwise;
remap as usual (``camera/image_raw:=/usb_cam/image_raw``). Subscribes ``camera/image_raw``,
``camera/image_raw/compressed``, ``camera/camera_info``; publishes per image ``cmd_vel``
(geometry_msgs/Twist), ``cmd_vel_stamped`` (TwistStamped, the image's stamp), ``visform_state``
(visform_msgs/VisformState, its class generated at run time from the shipped .msg) and
``/diagnostics`` at 1 Hz. Private parameters ``~image_timeout`` (s, 0.25: then zero commands at
frame rate) and ``~use_camera_info`` (true). SIGINT/SIGTERM: a zero command, then shutdown.
"""

from __future__ import annotations

import os
import signal
import threading
import time
from collections import deque

from visform.ros import require, state_msg_text
from visform.ros.core import (
    FollowerCore,
    camera_from_info,
    decode_compressed,
    decode_image,
    diagnostic,
    diagnostic_values,
    warm_up,
)

ROS1_HINT = "rospy comes from Debian's packages: apt-get install python3-rospy python3-sensor-msgs " \
            "python3-geometry-msgs python3-diagnostic-msgs python3-genpy (then `make ros`, docs/ros.md)"

ROS1_HEADER = "uint32 seq\ntime stamp\nstring frame_id\n"


def _rospy():
    return require("rospy", "ros1", ROS1_HINT)


def state_class():
    """visform_msgs/VisformState as a genpy message class, generated from ``msg/VisformState.msg``."""
    require("genpy", "ros1", ROS1_HINT)
    from genpy.dynamic import generate_dynamic  # pyright: ignore[reportMissingImports]

    text = state_msg_text() + "\n" + "=" * 80 + "\nMSG: std_msgs/Header\n" + ROS1_HEADER
    return generate_dynamic("visform_msgs/VisformState", text)["visform_msgs/VisformState"]


class _Follower:
    """The follower's state and callbacks (rospy calls them from its threads; one lock)."""

    def __init__(self, rospy, scenario, robot: str, argv: list[str]) -> None:
        from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus, KeyValue  # pyright: ignore[reportMissingImports]
        from geometry_msgs.msg import Twist, TwistStamped  # pyright: ignore[reportMissingImports]

        # the message classes the callbacks make, bound once (not imported per frame)
        self.Twist, self.TwistStamped = Twist, TwistStamped
        self.DiagnosticArray, self.DiagnosticStatus, self.KeyValue = DiagnosticArray, DiagnosticStatus, KeyValue
        self.step_s: deque[float] = deque(maxlen=500)  # image in to cmd_vel out, s (the diagnostics)
        self.rospy, self.robot = rospy, robot
        warm_up(scenario, robot)
        self.core = FollowerCore(scenario, robot)
        self.State = state_class()
        rospy.init_node("visform_follower", argv=["visform", *argv], disable_signals=True)
        self.image_timeout = float(rospy.get_param("~image_timeout", 0.25))
        self.use_info = bool(rospy.get_param("~use_camera_info", True))
        self.pub_cmd = rospy.Publisher("cmd_vel", Twist, queue_size=10)
        self.pub_st = rospy.Publisher("cmd_vel_stamped", TwistStamped, queue_size=10)
        self.pub_state = rospy.Publisher("visform_state", self.State, queue_size=10)
        self.pub_diag = rospy.Publisher("/diagnostics", DiagnosticArray, queue_size=10)
        self.lock = threading.Lock()
        self.last, self.timed_out, self.state, self.error = time.monotonic(), False, None, None

    def publish_cmd(self, v: float, w: float, stamp=None) -> None:
        tw = self.Twist()
        tw.linear.x, tw.angular.z = float(v), float(w)
        self.pub_cmd.publish(tw)
        ts = self.TwistStamped()
        ts.header.stamp = stamp if stamp is not None else self.rospy.Time.now()
        ts.header.frame_id = self.robot
        ts.twist = tw
        self.pub_st.publish(ts)

    def step(self, decode, header) -> None:
        with self.lock:
            t_in = time.perf_counter()
            self.last = time.monotonic()
            self.timed_out = False
            try:
                v, w, s = self.core.step_image(decode(), header.stamp.to_sec())
                self.error = None
            except ValueError as exc:
                self.error = str(exc)
                self.rospy.logerr_throttle(1.0, f"image rejected: {exc}")
                v, w, s = 0.0, 0.0, None
            self.last = time.monotonic()
            self.publish_cmd(v, w, header.stamp)
            self.step_s.append(time.perf_counter() - t_in)
            if s is not None:
                self.state = s
                m = self.State()
                m.header = header
                for k, val in s.items():
                    setattr(m, k, val)
                self.pub_state.publish(m)

    def on_info(self, msg) -> None:
        if self.use_info:
            cam = camera_from_info(msg.K, msg.width, msg.height, msg.D, msg.distortion_model)
            with self.lock:
                try:
                    if self.core.set_camera(cam):
                        self.rospy.loginfo(f"camera intrinsics from camera_info: {cam}")
                except ValueError as exc:
                    self.rospy.logerr(f"camera_info rejected: {exc}")

    def on_tick(self, _event) -> None:
        with self.lock:
            if time.monotonic() - self.last > self.image_timeout:
                if not self.timed_out:
                    self.rospy.logwarn(f"no image for {self.image_timeout:g} s: zero command")
                self.timed_out = True
                self.publish_cmd(0.0, 0.0)

    def on_diag(self, _event) -> None:
        with self.lock:
            s, st = self.state, self.DiagnosticStatus(name=f"visform: {self.robot}", hardware_id=self.robot)
            level, st.message = diagnostic(s, self.timed_out, self.error, self.image_timeout)
            st.level = getattr(self.DiagnosticStatus, level)
            st.values = [self.KeyValue(key=k, value=v) for k, v in diagnostic_values(self.core, s, self.step_s)]
        arr = self.DiagnosticArray(status=[st])
        arr.header.stamp = self.rospy.Time.now()
        self.pub_diag.publish(arr)

    def subscribe(self) -> None:
        from sensor_msgs.msg import CameraInfo, CompressedImage, Image  # pyright: ignore[reportMissingImports]

        rospy = self.rospy
        big = 1 << 24  # rospy's receive buffer: a whole image, so that frames do not queue behind each other
        rospy.Subscriber("camera/image_raw", Image, lambda m: self.step(
            lambda: decode_image(m.encoding, m.height, m.width, m.step, m.data), m.header), queue_size=1,
            buff_size=big, tcp_nodelay=True)
        rospy.Subscriber("camera/image_raw/compressed", CompressedImage, lambda m: self.step(
            lambda: decode_compressed(m.data), m.header), queue_size=1, buff_size=big, tcp_nodelay=True)
        rospy.Subscriber("camera/camera_info", CameraInfo, self.on_info, queue_size=1)
        rospy.Timer(rospy.Duration(self.core.frame_period), self.on_tick)
        rospy.Timer(rospy.Duration(1.0), self.on_diag)


def run_follower(scenario, robot: str, argv: list[str] | None = None) -> None:
    """``visform ros1 follower``: run until SIGINT/SIGTERM or rospy shutdown."""
    argv = list(argv or [])
    # rospy takes its namespace from ROS_NAMESPACE (or the process's own __ns:=) when it is imported
    ns = [a.split(":=", 1)[1] for a in argv if a.startswith("__ns:=")]
    if ns:
        os.environ["ROS_NAMESPACE"] = ns[-1]
    elif not os.environ.get("ROS_NAMESPACE"):
        os.environ["ROS_NAMESPACE"] = f"/{robot}"
    rospy = _rospy()
    node = _Follower(rospy, scenario, robot, argv)
    node.subscribe()
    core = node.core
    rospy.loginfo(f"visform follower {robot} (leader {core.leader}, law {core.law}) on {rospy.get_namespace()}")
    stop = threading.Event()
    for sig in (signal.SIGINT, signal.SIGTERM):
        signal.signal(sig, lambda *_: stop.set())
    while not stop.is_set() and not rospy.is_shutdown():
        stop.wait(0.05)
    with node.lock:
        for _ in range(3):
            node.publish_cmd(0.0, 0.0)
            time.sleep(0.01)
    rospy.loginfo("shutdown: zero command sent")
    time.sleep(0.1)
    rospy.signal_shutdown("visform follower stopped")
