"""Issue 19: one time base and honest counters.

* ``t`` is the present frame's time (when the command computed from the frame goes out); the pixel was captured
  ``latency_frames`` frames earlier. ``Follower.update(z, t=...)`` and ``update(z, capture_time=...)`` are the two
  ways of saying it, and a hand-written loop of either gives the simulator's commands, bit for bit.
* With ``law = "certified"`` every frame from the first command on is certified or counted: the frames before the
  first valid measurement are uncertified *and* unmeasured; ``certified_from_s`` is the time from which every
  frame was certified. The counts are checked against a count by hand of the per-frame flags.
"""

from __future__ import annotations

import math

import numpy as np
import pytest

from paths import ROOT
from visform import Camera, Follower
from visform import scenario as scn
from visform.control.loop import initial_state
from visform.sim import batch, simulate

pytestmark = pytest.mark.xdist_group("certified")

SC = ROOT / "scenarios"
CAM = Camera(616.0, 616.0, 320.0, 240.0, 640, 480)
CERT = ["controller.law=\"certified\"", "measurement.noise_max_px=1.5"]
# 32 Hz: the frame period 1/32 s is a power of two, so capture + L T and the simulator's k T are the same floats
# output samples at 64 Hz: sample 2k + 1 lies inside frame k (one at a frame's start time is the previous frame's end)
EXACT = ["sim.frame_rate_hz=32.0", "sim.output_rate_hz=64.0", "duration=3.0"]


def _follower(s: scn.Scenario, j: int = 0) -> Follower:
    """The follower j of scenario s with the scenario's own controller record (as the ROS node builds it)."""
    params = s.loop_params()[j:j + 1].copy()
    return Follower(s.formation.camera, params, initial_state(params), 1.0 / s.spec.sim.frame_rate_hz)


def test_update_takes_exactly_one_of_t_and_capture_time():
    f = Follower.from_desired_pixel(CAM, (474.0, 32.1), h_sign=-1, law="sampled", frame_rate_hz=50.0,
                                    latency_frames=1, v_max=0.5, omega_max=1.5)
    for kw in ({}, {"t": 0.0, "capture_time": 0.0}):
        with pytest.raises(ValueError, match="t .*capture_time"):
            f.update((470.0, 40.0), **kw)
    with pytest.raises(ValueError, match="both"):
        f.update((470.0, 40.0), 0.02, capture_time=0.0)
    with pytest.raises(ValueError, match="neither"):
        f.update((470.0, 40.0))


@pytest.mark.parametrize("scenario, sets", [
    # certified throughout once measured: the 2 frames of latency alone are uncertified (and unmeasured)
    ("paper_case1_50hz", ["controller.height_bounds=[0.25,0.3]", "sim.latency_frames=2"]),
    # h in [0.05, 1], a moving leader, dropouts: uncertified frames after the first measurement too
    ("paper_case2_50hz", ["sim.latency_frames=1", "measurement.dropout_prob=0.1", "measurement.dropout_burst_frames=4"]),
    # ... and the first frames dropped: more unmeasured frames than the latency
    ("paper_case2_50hz", ["sim.latency_frames=1", "sim.seed=2", "measurement.dropout_prob=0.2",
                          "measurement.dropout_burst_frames=3"]),
])
def test_capture_time_and_present_time_loops_give_the_simulators_commands_and_counts(scenario, sets):
    s = scn.load(SC / f"{scenario}.toml", [*CERT, *EXACT, *sets])
    res = simulate(s)
    m = res.metrics()["followers"]["follower"]
    T, L = 1.0 / 32.0, s.spec.sim.latency_frames
    n = res.counters["frames"]
    mid = slice(1, 2 * n, 2)  # the output samples in the middle of the frames
    assert np.array_equal(res.t[mid], (np.arange(n) + 0.5) * T)
    z = res.z[mid, 0]  # what the controller was given at frame k (captured at frame k - L; NaN: nothing)
    f_now, f_cap = _follower(s), _follower(s)
    cmd_now, cmd_cap, valid, certified, measured = [], [], [], [], []
    assert not np.isfinite(z[:L]).any()  # the simulator's latency buffer: nothing for the first L frames
    for k in range(n):
        zk = None if not np.isfinite(z[k]).all() else (float(z[k, 0]), float(z[k, 1]))
        v, w, info = f_now.update(zk, k * T, normalized=True)  # t: the present frame's time
        cmd_now.append((v, w))
        valid.append(info.valid)
        certified.append(info.certified)
        measured.append(info.measured)
        if k >= L:  # its capture, L frames earlier: the first capture's call steps the L empty frames before it
            v, w, info_c = f_cap.update(zk, capture_time=(k - L) * T, normalized=True)
            cmd_cap.append((v, w))
            assert info_c == info
    fol = s.formation.followers[0]
    sim_cmd = np.stack([res.v[mid, fol], res.omega[mid, fol]], axis=1)
    assert np.array_equal(np.array(cmd_cap), np.array(cmd_now)[L:])
    assert np.array_equal(np.array(cmd_now), sim_cmd)  # bit for bit
    # the counts by hand from the per-frame flags
    valid, certified, measured = np.array(valid), np.array(certified), np.array(measured)
    assert measured.dtype == bool and certified.dtype == bool
    first = int(np.argmax(valid))  # the first valid measurement
    assert valid.any() and not measured[:first].any() and measured[first:].all()
    assert m["unmeasured_frames"] == int((~measured).sum()) == first >= L
    assert m["uncertified_frames"] == int((~certified).sum())
    assert not certified[~measured].any()  # an unmeasured frame is never certified
    bad = np.flatnonzero(~certified)
    expected = float((bad[-1] + 1 if bad.size else 0) * T) if certified[-1] else None
    assert m["certified_from_s"] == expected
    if "sim.seed=2" in sets:
        assert first > L
    elif scenario == "paper_case1_50hz":
        assert m["uncertified_frames"] == m["unmeasured_frames"] == L and m["certified_from_s"] == L * T
    else:
        assert m["uncertified_frames"] > m["unmeasured_frames"]
    # the sweep engine counts the same
    (got,) = batch.follower_metrics([s], [np.random.default_rng(s.spec.sim.seed)])
    for k in ("uncertified_frames", "unmeasured_frames", "certified_from_s", "inconsistent_frames"):
        assert got["follower"][k] == m[k], k


def test_a_follower_that_never_measures_reports_every_frame_uncertified_and_unmeasured():
    # 1e9 px of noise: no pixel ever lands inside the image, so no measurement is ever valid
    s = scn.load(SC / "paper_case1_50hz.toml", [*CERT[:1], "duration=1.0", "measurement.noise_px=1e9",
                                                "bounds.noise_px=1.5"])
    res = simulate(s)
    m = res.metrics()["followers"]["follower"]
    n = res.counters["frames"]
    assert n == 50 and m["lost_frames"] == n
    assert m["uncertified_frames"] == n and m["unmeasured_frames"] == n
    assert m["certified_from_s"] is None
    (got,) = batch.follower_metrics([s], [np.random.default_rng(s.spec.sim.seed)])
    assert {k: got["follower"][k] for k in ("uncertified_frames", "unmeasured_frames", "certified_from_s")} == {
        "uncertified_frames": n, "unmeasured_frames": n, "certified_from_s": None}
    # and a robot loop's Follower, fed nothing, flags every frame
    f = _follower(s)
    for k in range(20):
        v, w, info = f.update(None if k % 2 else (math.nan, math.nan), capture_time=k * 0.02)
        assert (v, w) == (0.0, 0.0) and info.certified is False and info.measured is False


def test_other_laws_have_no_certificate_to_report():
    s = scn.load(SC / "paper_case1_50hz.toml", ["duration=0.5"])  # the sampled law
    m = simulate(s).metrics()["followers"]["follower"]
    assert m["uncertified_frames"] == 0 and m["unmeasured_frames"] == 0 and m["certified_from_s"] is None
    f = _follower(s)
    info = f.update((400.0, 100.0), capture_time=0.0)[2]
    assert info.certified is None and info.measured is None
