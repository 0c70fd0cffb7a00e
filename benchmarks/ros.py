"""Latency of the ROS 2 follower node: image in to cmd_vel out, at 50 Hz, the node on one core.

``bench_ros_latency()`` renders frames of paper_case2_50hz, starts the follower node
(``visform ros2 follower``, pinned with ``taskset`` to one core) and a publisher (on another core)
in a loopback-only network namespace over Fast DDS; the publisher sends one sensor_msgs/Image
(640 x 480 rgb8) every 20 ms and times each until the node's answer (cmd_vel_stamped, sent with
cmd_vel) arrives: a round trip, an upper bound on image-in to cmd_vel-out. The node itself reports
(in its diagnostics) the time from its image callback to cmd_vel published. The baseline, in the
same minutes: the same round trip through an echo node that does nothing (the transport alone).
It also times the node's step (decode, detect, control) in this process. Needs ``make ros``
(.venv-ros2) and root for ``unshare -n``. ``python benchmarks/ros.py`` runs it alone.
"""

from __future__ import annotations

import json
import os
import random
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
ROS2_PY = ROOT / ".venv-ros2" / "bin" / "python"
SCENARIO = ROOT / "scenarios" / "paper_case2_50hz.toml"


def _frames(n: int, T: float) -> np.ndarray:
    from visform import scenario as scn
    from visform.ros.core import SilPlant

    s = scn.load(SCENARIO, [f"duration={n * T}", 'measurement.source="rendered"'])
    plant = SilPlant(s)  # a closed loop without middleware gives a realistic image sequence
    from visform.ros.core import FollowerCore

    core = FollowerCore(s, "follower")
    frames, prev = [], np.zeros(2)
    while not plant.done:
        img = plant.images()[0]
        frames.append(img)
        v, w, _ = core.step_image(img, plant.t())
        plant.advance(prev[None])
        prev = np.array([v, w])
    return np.stack(frames)


def _core_step_ms(frames: np.ndarray) -> np.ndarray:
    from visform import scenario as scn
    from visform.ros.core import FollowerCore, decode_image

    core = FollowerCore(scn.load(SCENARIO), "follower")
    out = []
    for k, img in enumerate(frames):
        data = img.tobytes()
        t0 = time.perf_counter()
        core.step_image(decode_image("rgb8", 480, 640, 1920, data), k * 0.02)
        out.append(time.perf_counter() - t0)
    return 1e3 * np.array(out)


def _echo() -> None:
    """The baseline node: answers each Image with a TwistStamped of its stamp at once (transport only)."""
    import rclpy
    from geometry_msgs.msg import TwistStamped
    from rclpy.node import Node
    from rclpy.qos import QoSProfile, ReliabilityPolicy
    from sensor_msgs.msg import Image

    rclpy.init()
    n = Node("visform_bench_echo", namespace="/follower")
    pub = n.create_publisher(TwistStamped, "cmd_vel_stamped", 10)

    def on_image(m):
        out = TwistStamped()
        out.header = m.header
        pub.publish(out)
    qos = QoSProfile(depth=10, reliability=ReliabilityPolicy.RELIABLE)
    n.create_subscription(Image, "camera/image_raw", on_image, qos)
    try:
        rclpy.spin(n)
    except Exception:  # noqa: BLE001 - the benchmark ends it with SIGTERM
        pass


def _publisher(frames_path: str, out_path: str, rate_hz: float, fifo: bool = False, echo: bool = False) -> None:
    """Runs in .venv-ros2 inside the namespace: the node on core 0, this process on core 1
    (``fifo``: both under SCHED_FIFO priority 10, as a robot's control loop would run)."""
    import rclpy
    from diagnostic_msgs.msg import DiagnosticArray
    from geometry_msgs.msg import TwistStamped
    from rclpy.node import Node
    from sensor_msgs.msg import Image

    frames = np.load(frames_path)["frames"]
    os.sched_setaffinity(0, {1 % os.cpu_count()})
    if fifo:
        os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(10))
    rt = ["chrt", "-f", "10"] if fifo else []
    what = ([__file__, "--echo"] if echo else
            ["-m", "visform.cli", "ros2", "follower", str(SCENARIO), "--robot", "follower",
             "--ros-args", "-p", "image_qos:=reliable", "--log-level", "warn"])  # reliable: the numbers before
    node = subprocess.Popen([*rt, "taskset", "-c", "0", sys.executable, *what],
                            env={**os.environ, "OMP_NUM_THREADS": "1", "OPENBLAS_NUM_THREADS": "1"})
    rclpy.init()
    n = Node("visform_bench_publisher")
    pub = n.create_publisher(Image, "/follower/camera/image_raw", 10)
    sent, got = {}, {}

    def on_reply(m):
        got[m.header.stamp.sec * 1_000_000_000 + m.header.stamp.nanosec] = time.perf_counter()
    n.create_subscription(TwistStamped, "/follower/cmd_vel_stamped", on_reply, 50)
    diag: dict = {}
    n.create_subscription(DiagnosticArray, "/diagnostics",
                          lambda m: diag.update({kv.key: kv.value for st in m.status for kv in st.values}), 10)
    try:
        deadline = time.monotonic() + 60
        while pub.get_subscription_count() == 0 or n.count_publishers("/follower/cmd_vel_stamped") == 0:
            rclpy.spin_once(n, timeout_sec=0.05)
            assert time.monotonic() < deadline and node.poll() is None, "the follower node did not come up"
        time.sleep(0.5)
        period = 1.0 / rate_hz
        t_next = time.perf_counter()
        for k, img in enumerate(frames):
            msg = Image(height=480, width=640, encoding="rgb8", step=1920)
            msg.data = img.tobytes()
            ns = k * int(round(period * 1e9))
            msg.header.stamp.sec, msg.header.stamp.nanosec = ns // 1_000_000_000, ns % 1_000_000_000
            while time.perf_counter() < t_next:
                rclpy.spin_once(n, timeout_sec=max(0.0, t_next - time.perf_counter()))
            sent[ns] = time.perf_counter()
            pub.publish(msg)
            t_next += period
        w0 = time.monotonic()
        while len(got) < len(sent) and time.monotonic() - w0 < 2:
            rclpy.spin_once(n, timeout_sec=0.01)
        lat = [got[k] - sent[k] for k in sent if k in got]
        diag.clear()
        w0 = time.monotonic()
        while not echo and "step_ms_median" not in diag and time.monotonic() - w0 < 3:  # the node's own timing
            rclpy.spin_once(n, timeout_sec=0.05)
        Path(out_path).write_text(json.dumps({"latency_s": lat, "sent": len(sent), "answered": len(lat),
                                              "node": {k: v for k, v in diag.items() if k.startswith("step_ms")}}))
    finally:
        node.terminate()
        node.wait(10)
        n.destroy_node()
        rclpy.try_shutdown()


def bench_ros_latency(n_frames: int = 500, rate_hz: float = 50.0, fifo: bool = False,
                      echo: bool = False) -> dict | None:
    """Print and return the node's latency (median, p99, ms) at ``rate_hz``; None when ROS 2 is missing.

    ``fifo``: run the node and the publisher under SCHED_FIFO (root), so that other work on the
    machine does not delay them: what a robot's control loop would do."""
    who = "baseline: an echo node (no visform), image in -> TwistStamped out" if echo else \
        "ROS 2 follower node, image in -> cmd_vel out"
    print(f"{who}, {rate_hz:g} Hz, 640 x 480 rgb8, node on one core{', SCHED_FIFO' if fifo else ''}:")
    if not ROS2_PY.exists():
        print("  skipped: no .venv-ros2 (make ros)")
        return None
    frames = _frames(n_frames, 1.0 / rate_hz)
    step = _core_step_ms(frames[:100])
    with tempfile.TemporaryDirectory() as d:
        np.savez(Path(d) / "frames.npz", frames=frames)
        env = {**os.environ, "ROS_DOMAIN_ID": str(random.randint(1, 100)), "ROS_AUTOMATIC_DISCOVERY_RANGE": "LOCALHOST"}
        env.pop("_ROS_WHEELS_BOOTSTRAP_COMPLETE", None)
        cmd = ["unshare", "-n", "sh", "-c", 'ip link set lo up && exec "$@"', "sh", str(ROS2_PY), __file__,
               "--publisher", str(Path(d) / "frames.npz"), str(Path(d) / "out.json"), str(rate_hz),
               str(int(fifo)), str(int(echo))]
        r = subprocess.run(cmd, env=env, capture_output=True, text=True, timeout=300)
        if r.returncode != 0 or not (Path(d) / "out.json").exists():
            print(f"  failed: {r.stderr[-2000:]}")
            return None
        res = json.loads((Path(d) / "out.json").read_text())
    lat = 1e3 * np.array(res["latency_s"])
    print(f"  first 10 frames (discovery, first calls): {np.array2string(lat[:10], precision=1)} ms")
    lat = lat[rate_hz.__int__():]  # after one second of warm-up
    out = {"median_ms": float(np.median(lat)), "p90_ms": float(np.percentile(lat, 90)),
           "p99_ms": float(np.percentile(lat, 99)), "max_ms": float(lat.max()), "load_avg": os.getloadavg()[0],
           "answered": res["answered"], "sent": res["sent"],
           "step_median_ms": float(np.median(step)), "step_p99_ms": float(np.percentile(step, 99))}
    print(f"  round trip over Fast DDS (upper bound): median {out['median_ms']:.2f} ms, p90 {out['p90_ms']:.2f} ms, "
          f"p99 {out['p99_ms']:.2f} ms, "
          f"max {out['max_ms']:.2f} ms ({res['answered']}/{res['sent']} frames answered); "
          f"{100 * out['p99_ms'] / (1e3 / rate_hz):.0f}% of a frame at p99")
    if res.get("node"):
        nd = res["node"]
        out.update(node_median_ms=float(nd["step_ms_median"]), node_p99_ms=float(nd["step_ms_p99"]))
        print(f"  inside the node, image callback to cmd_vel published (its diagnostics, last {nd['step_ms_frames']} "
              f"frames): median {out['node_median_ms']:.2f} ms, p99 {out['node_p99_ms']:.2f} ms")
    print(f"  the node's step alone (decode, detect, control), this process: median {out['step_median_ms']:.2f} ms, "
          f"p99 {out['step_p99_ms']:.2f} ms (load average {out['load_avg']:.1f} on {os.cpu_count()} cores)")
    return out


def bench_ros() -> None:
    """What ``make bench`` runs: the node and the transport-only baseline, in the same minutes."""
    bench_ros_latency()
    bench_ros_latency(echo=True)


if __name__ == "__main__":
    if sys.argv[1:2] == ["--publisher"]:
        _publisher(sys.argv[2], sys.argv[3], float(sys.argv[4]), sys.argv[5] == "1", sys.argv[6] == "1")
    elif sys.argv[1:2] == ["--echo"]:
        _echo()
    else:
        bench_ros()
