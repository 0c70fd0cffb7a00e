"""Issue 22, a robot API that is safe by default: the sampled law unless told otherwise, the camera's timing
required, ``Follower.from_scenario`` the controller of ``visform run``, and ``update``'s stamps: any epoch, a
duplicate or backwards stamp steps nothing, a gap steps its missing frames as lost.

Exactness: at 32 Hz the frame period 1/32 s is a power of two, so ``1.7e9 + k T`` and ``k T`` are exact floats and
the time bases of two loops are the same bits; elsewhere a stamp of 1.7e9 s is rounded to its ulp, 2**-22 s."""

from __future__ import annotations

import math

import numpy as np
import pytest

from visform import Camera, Follower, shipped
from visform import scenario as scn
from visform.control.loop import law_funnel
from visform.control.records import Law
from visform.sim import simulate

CAM = Camera(616.0, 616.0, 320.0, 240.0, 640, 480)
EPOCH = 1.7e9  # what a ROS clock (or time.time()) gives
T32 = 1.0 / 32.0


def _follower(law: str = "sampled", rate: float = 32.0, latency: int = 1, **kw) -> Follower:
    extra = dict(leader_speed=0.3, height_bounds=(0.2, 0.35)) if law == "certified" else {}
    return Follower.from_desired_pixel(CAM, (474.0, 32.1), h_sign=-1, law=law, frame_rate_hz=rate,
                                       latency_frames=latency, v_max=0.5, omega_max=1.5, a_max=3.0, noise_px=0.5,
                                       **extra, **kw)


def _pixels(seed: int, n: int) -> list:
    """A ball wandering near the desired pixel, with some frames not found (None)."""
    rng = np.random.default_rng(seed)
    walk = np.array([445.0, 55.0]) + np.cumsum(rng.normal(0, 1.5, (n, 2)), axis=0)
    return [None if rng.random() < 0.1 else (float(m), float(q)) for m, q in walk]


def _eq(a, b) -> bool:
    """Two results (or infos) equal, NaN equal to NaN (a lost ball's feature before the filter starts)."""
    if isinstance(a, tuple) and isinstance(b, tuple):
        return len(a) == len(b) and all(_eq(x, y) for x, y in zip(a, b))
    if isinstance(a, float) and isinstance(b, float) and math.isnan(a):
        return math.isnan(b)
    return a == b and type(a) is type(b)


def _same_state(a: np.ndarray, b: np.ndarray) -> bool:
    """Field by field (a structured copy need not copy the padding), NaN equal to NaN."""
    return all(np.array_equal(a[k], b[k], equal_nan=True) for k in a.dtype.names)


def _seed() -> int:
    seed = int(np.random.SeedSequence().entropy % 2**32)
    print(f"seed {seed}")  # shown on failure
    return seed


@pytest.mark.parametrize("law", ["sampled", "paper", "certified"])
@pytest.mark.parametrize("how", ["t", "capture_time"])
def test_epoch_stamps_give_the_commands_of_stamps_from_zero(law, how):
    seed = _seed()
    zs = _pixels(seed, 80)
    a, b = _follower(law), _follower(law)
    for k, z in enumerate(zs):
        ra = a.update(z, **{how: EPOCH + k * T32})
        rb = b.update(z, **{how: k * T32})
        assert _eq(ra, rb), (seed, k)  # bit for bit: the same time base (32 Hz: exact stamps)
        assert not (ra[2].duplicate or ra[2].backwards or ra[2].skipped)
    assert _same_state(a.state, b.state)
    # the funnel did not collapse at the first frame (the law's time is not 1.7e9 s): still wider than at 60 s
    f = _follower(law)
    lower = f.update(zs[0] or (445.0, 55.0), **{how: EPOCH})[2].lower
    lo60, _ = law_funnel(f.params, 60.0)
    assert lower[0] < lo60[0, 0] - 0.1


def test_epoch_stamps_at_30_hz_lose_only_the_stamps_own_rounding():
    # 1/30 s is not a float: 1.7e9 + k/30 is rounded to 2**-22 s. The Follower adds no error of its own: it gives
    # bit for bit the commands of the stamps' exact offsets from the first, which are within that rounding of k/30
    zs = _pixels(_seed(), 90)
    T = 1.0 / 30.0
    stamps = [EPOCH + k * T for k in range(len(zs))]
    offsets = [s - stamps[0] for s in stamps]  # exact (Sterbenz: within a factor 2 of each other)
    assert max(abs(o - k * T) for k, o in enumerate(offsets)) <= 2.0 ** -22
    a, b, c = _follower(rate=30.0), _follower(rate=30.0), _follower(rate=30.0)
    cmd_a, cmd_c = [], []
    for z, s, o, k in zip(zs, stamps, offsets, range(len(zs))):
        ra = a.update(z, capture_time=s)
        assert _eq(ra, b.update(z, capture_time=o))
        cmd_a.append(ra[:2])
        cmd_c.append(c.update(z, capture_time=k * T)[:2])
    # against k / 30: the law's time moved by 2**-22 s at most; measured up to 1.4e-7 over 120 seeds, allowed 1e-6
    # (m/s, rad/s)
    assert np.max(np.abs(np.subtract(cmd_a, cmd_c))) < 1e-6


def _twins(law: str, zs: list, capture: bool = False) -> tuple[Follower, Follower, tuple]:
    """Two followers of ``law`` fed the same ``zs``, frame ``k`` stamped ``EPOCH + k T32`` (a capture stamp with
    ``capture``, else ``t``); and the last result."""
    a, twin = _follower(law), _follower(law)
    key = "capture_time" if capture else "t"
    prev: tuple = ()
    for k, z in enumerate(zs):
        prev = a.update(z, **{key: EPOCH + k * T32})
        twin.update(z, **{key: EPOCH + k * T32})
    return a, twin, prev


@pytest.mark.parametrize("law", ["sampled", "paper", "certified"])
@pytest.mark.parametrize("early", [0.0, 0.3])
def test_a_duplicate_stamp_steps_nothing_and_returns_the_previous_command_flagged(law, early):
    zs = _pixels(_seed(), 30)
    a, twin, prev = _twins(law, zs[:20], capture=True)
    saved = a.state.copy()
    # the same frame again (equal stamp, or less than half a period later), with another measurement
    v, w, info = a.update((400.0, 90.0), capture_time=EPOCH + (19 + early) * T32)
    assert (v, w) == prev[:2] and info.duplicate and not info.backwards
    assert _eq(info._replace(duplicate=False), prev[2])
    assert _same_state(a.state, saved)  # the filter did not step
    for k, z in enumerate(zs[20:], 20):  # and the run goes on as if it had not come
        assert _eq(a.update(z, capture_time=EPOCH + k * T32), twin.update(z, capture_time=EPOCH + k * T32))


@pytest.mark.parametrize("law", ["sampled", "paper", "certified"])
def test_a_backwards_stamp_is_flagged_and_ignored(law):
    zs = _pixels(_seed(), 30)
    a, twin, prev = _twins(law, zs[:20])
    saved = a.state.copy()
    for back in (19 - 0.6, 5, 19 - 1e-3, -1e6):  # (1e-9 T: below a 1.7e9 s stamp's resolution)
        v, w, info = a.update(zs[0], t=EPOCH + back * T32)
        assert (v, w) == prev[:2] and info.backwards and not info.duplicate and info.skipped == 0
        assert _same_state(a.state, saved)
    for k, z in enumerate(zs[20:], 20):
        assert _eq(a.update(z, t=EPOCH + k * T32), twin.update(z, t=EPOCH + k * T32))


@pytest.mark.parametrize("law", ["sampled", "paper", "certified"])
@pytest.mark.parametrize("periods, skipped", [(2, 1), (2.4, 1), (2.6, 2), (5, 4), (1.4, 0)])
def test_a_gap_counts_its_missing_frames_as_lost_as_if_given_none(law, periods, skipped):
    zs = _pixels(_seed(), 40)
    a, b, _ = _twins(law, zs[:20], capture=True)
    for i in range(1, skipped + 1):  # b is told each missing frame was not found
        lost = b.update(None, capture_time=EPOCH + (19 + i) * T32)[2]
        assert lost.lost >= i
    va, wa, ia = a.update((450.0, 60.0), capture_time=EPOCH + (19 + periods) * T32)
    vb, wb, ib = b.update((450.0, 60.0), capture_time=EPOCH + (19 + skipped + 1) * T32)
    assert ia.skipped == skipped and not ia.duplicate and not ia.backwards
    if periods == int(periods):  # on the grid: the same times, so the same bits
        assert _eq((va, wa, ia._replace(skipped=0)), (vb, wb, ib)) and _same_state(a.state, b.state)
    else:  # this frame's own time is its stamp's (jitter moves the funnel a little, not the frames counted)
        assert abs(va - vb) < 1e-2 and abs(wa - wb) < 5e-2
    # a lost frame after the gap: the counter counts the missing frames too
    info = a.update(None, capture_time=EPOCH + (19 + periods + 1) * T32)[2]
    assert info.lost == 1 and info.skipped == 0
    c = _follower(law)
    c.update((445.0, 55.0), t=0.0)
    assert c.update(None, t=(skipped + 1) * T32)[2].lost == skipped + 1


def _stamp_kinds(f: Follower, stamps) -> tuple[int, int, int]:
    """The duplicates, backwards stamps and skipped frames ``f`` counts over ``stamps`` (a ball always found)."""
    dup = back = skipped = 0
    for s in stamps:
        info = f.update((450.0, 60.0), capture_time=float(s))[2]
        dup, back, skipped = dup + info.duplicate, back + info.backwards, skipped + info.skipped
    return dup, back, skipped


def test_stamp_jitter_within_a_quarter_period_and_a_camera_off_its_declared_rate_count_no_false_frames():
    # each stamp is placed against the previous one's, not against a grid: a 29.97 Hz camera declared at 30 Hz
    # accumulates no drift over 10 minutes (18000 frames, epoch stamps), and jitter |j_k| <= a T keeps neighbours
    # r T + j_k - j_(k-1) in (T / 2, 3 T / 2) when r + 2 a < 3 / 2 and r - 2 a > 1 / 2 (r = 30 / 29.97 = 1.001:
    # a < 0.2495; at 0.2499 every other pair is 1.5008 T apart, a gap). The adversary: alternating signs at the
    # bound (the widest neighbour spread), and fresh uniform jitter
    T = 1.0 / 30.0
    rng = np.random.default_rng(_seed())
    k = np.arange(18000)
    epoch = float(np.floor(1.7e9 + 1e6 * rng.random()))  # a time.time_ns() / 1e9 stamp
    for jit in (0.249 * (-1.0) ** k, rng.uniform(-0.249, 0.249, k.size)):
        stamps = epoch + k / 29.97 + jit * T
        assert _stamp_kinds(_follower(rate=30.0), stamps) == (0, 0, 0)
    # where it stops holding: alternating jitter of 0.26 T puts every other neighbour pair 0.48 T apart (a
    # duplicate, its measurement dropped) and the next 1.52 T apart (a frame counted as lost that was not)
    dup, back, skipped = _stamp_kinds(_follower(rate=30.0), epoch + k[:300] / 30.0 + 0.26 * (-1.0) ** k[:300] * T)
    assert back == 0 and dup > 100 and skipped > 100


def test_a_very_long_gap_restarts_the_controller():
    from visform.control.follower import RESTART_AFTER_FRAMES

    zs = _pixels(_seed(), 10)
    a, fresh = _follower(), _follower()
    for k, z in enumerate(zs):
        a.update(z, capture_time=k * T32)
    later = (len(zs) + RESTART_AFTER_FRAMES + 5) * T32
    got = a.update(zs[0], capture_time=later)
    assert got[2].restarted and got[2].skipped > RESTART_AFTER_FRAMES
    assert got[:2] == fresh.update(zs[0], capture_time=0.0)[:2]


def test_the_first_capture_steps_the_latency_frames_before_it_as_the_simulator_does():
    # the node's old convention, now update's: the first image is acted on at t = L T, after L empty frames
    zs = _pixels(_seed(), 30)
    for L in (0, 1, 3):
        a, b = _follower(latency=L), _follower(latency=L)
        for i in range(L):
            b.update(None, t=i * T32)
        for k, z in enumerate(zs):
            assert _eq(a.update(z, capture_time=EPOCH + k * T32), b.update(z, t=(k + L) * T32))


def test_the_camera_timing_is_required_and_named():
    kw = dict(h_sign=-1, v_max=0.5, omega_max=1.5)
    with pytest.raises(ValueError, match="^frame_rate_hz: required"):
        Follower.from_desired_pixel(CAM, (474.0, 32.1), latency_frames=1, **kw)
    with pytest.raises(ValueError, match="^latency_frames: required"):
        Follower.from_desired_pixel(CAM, (474.0, 32.1), frame_rate_hz=30.0, **kw)
    with pytest.raises(ValueError, match="^frame_rate_hz"):
        Follower.from_desired_position(CAM, (0.8, -0.2), h=-0.27, v_max=0.5, omega_max=1.5)


def test_the_default_law_is_the_sampled_one_and_the_papers_is_selectable():
    kw = dict(h_sign=-1, v_max=0.5, omega_max=1.5, frame_rate_hz=30.0, latency_frames=1)
    assert Follower.from_desired_pixel(CAM, (474.0, 32.1), **kw).params.law[0] == Law.SAMPLED
    assert Follower.from_desired_pixel(CAM, (474.0, 32.1), law="paper", **kw).params.law[0] == Law.PAPER


# ------------------------------------------------------------------ from_scenario on every shipped scenario

SHORT = ["duration=2.0"]


def _sampled_sets(name: str) -> list[str]:
    """2 s of the scenario (1 s of MuJoCo's: its start alone is ~5 s), a continuous one run at camera rate."""
    s = scn.load(shipped.resolve(name), SHORT)
    short = ["duration=1.0"] if s.spec.measurement.source == "mujoco" else SHORT
    return short + ([] if s.spec.sim.mode == "sampled" else ['sim.mode="sampled"'])


def test_from_scenario_refuses_a_continuous_scenario_and_a_robot_that_is_not_a_follower():
    continuous = [n for n in shipped.names("scenarios") if scn.load(shipped.resolve(n)).spec.sim.mode != "sampled"]
    assert continuous  # paper_case1, paper_case2, paper_fig5
    for name in continuous:
        with pytest.raises(ValueError, match="^sim.mode"):
            Follower.from_scenario(name, "follower")
    with pytest.raises(ValueError, match="^robot: no robot named 'R9'"):
        Follower.from_scenario("paper_fig5_30hz", "R9")
    with pytest.raises(ValueError, match="^robot: 'R1' has no leader"):
        Follower.from_scenario("paper_fig5_30hz", "R1")


@pytest.mark.parametrize("name", shipped.names("scenarios"))
def test_from_scenario_gives_frame_for_frame_the_commands_of_visform_run(name):
    sets = _sampled_sets(name)
    s = scn.load(shipped.resolve(name), sets)
    fr = s.spec.sim.frame_rate_hz
    # output samples at twice the frame rate: sample 2k + 1 lies inside frame k (its command held)
    res = simulate(scn.load(shipped.resolve(name), [*sets, f"sim.output_rate_hz={2 * fr!r}"]))
    n, T, L = res.counters["frames"], 1.0 / fr, s.spec.sim.latency_frames
    mid = slice(1, 2 * n, 2)
    assert np.allclose(res.t[mid], (np.arange(n) + 0.5) * T, rtol=0, atol=1e-9)
    for j, robot in enumerate(s.formation.follower_names):
        fol = s.formation.followers[j]
        z = res.z[mid, j]  # what the controller was given at frame k: the capture of frame k - L (NaN: nothing)
        run = np.stack([res.v[mid, fol], res.omega[mid, fol]], axis=1)
        # the present time k T, as the simulator: bit for bit
        a = Follower.from_scenario(shipped.resolve(name), robot, sets)
        got = [a.update(None if not np.isfinite(zk).all() else zk, t=k * T, normalized=True)[:2]
               for k, zk in enumerate(z)]
        assert np.array_equal(np.array(got), run), (name, robot)
        # a robot's loop: capture stamps in the ROS epoch; the first capture is frame 0's, acted on at frame L
        b, ref = Follower.from_scenario(s, robot), Follower.from_scenario(s, robot)
        zz = [None if not np.isfinite(zk).all() else zk for zk in z]
        got = [b.update(zk, capture_time=EPOCH + c * T, normalized=True)[:2] for c, zk in enumerate(zz[L:])]
        # the time base by its definition, computed here: frame k's time is (stamp - first stamp) + L T, the L
        # frames before the first capture empty, at 0, T, ...
        times = [k * T for k in range(L)] + [((EPOCH + c * T) - EPOCH) + L * T for c in range(n - L)]
        assert max(abs(x - k * T) for k, x in enumerate(times)) <= 2.0 ** -22  # a 1.7e9 s stamp's rounding
        want = [ref.update(zk, t=x, normalized=True)[:2] for zk, x in zip(zz, times)][L:]
        assert got == want, (name, robot)
        # against visform run: the stamps' rounding moves the law's time by up to 2**-22 s; measured 2.7e-6 at most
        # (paper_fig5 under the paper's law, whose loop gain near its funnel's end is ~1e4 /s), 1e-7 elsewhere
        np.testing.assert_allclose(np.array(got), run[L:], rtol=0, atol=1e-5, err_msg=f"{name} {robot}")
        assert np.abs(run).max() > 0  # the follower moved


def test_the_ros_node_core_calls_the_robot_api():
    from visform.ros.core import FollowerCore

    s = scn.load(shipped.resolve("paper_case2_50hz"), SHORT)
    core, mine = FollowerCore(s, "follower"), Follower.from_scenario(s, "follower")
    T = 1.0 / s.spec.sim.frame_rate_hz
    stamps = [EPOCH + k * T for k in range(60)]
    stamps[30] = stamps[29]  # a duplicate
    stamps[40:] = [x + 2 * T for x in stamps[40:]]  # a gap of 2 frames
    for pix, stamp in zip(_pixels(_seed(), 60), stamps):
        v, w, state = core.step_pixel(pix, stamp)
        assert (v, w) == mine.update(pix, capture_time=stamp)[:2]
    assert _same_state(core.follower.state, mine.state) and core.follower.gate() == mine.gate()
