"""Issue 13, items 2 and 16: ``Follower`` refuses what the loader refuses (a ValueError naming the argument), and
whatever ``update`` is fed, its command is finite, inside the limits and inside the per-frame rate limit."""

import math
import pickle

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from visform import Camera, Follower

CAM = Camera(616.0, 616.0, 320.0, 240.0, 640, 480)
GOOD = dict(h_sign=-1, v_max=0.5, omega_max=1.5, a_max=2.0, alpha_max=6.0, frame_rate_hz=50.0, latency_frames=0)
TIMING = dict(frame_rate_hz=50.0, latency_frames=1)

wild = st.one_of(st.floats(allow_nan=True, allow_infinity=True), st.sampled_from([0.0, -0.0, 1e300, -1e300, 1e-300]),
                 st.integers(-10**6, 10**6))
# a stamp: any finite number of seconds (a non-finite one is refused: test_a_stamp_that_is_not_a_finite_number...)
stamps = st.one_of(st.floats(allow_nan=False, allow_infinity=False), st.sampled_from([0.0, -0.0, 1e300, -1e300]),
                   st.integers(-10**6, 10**6))
anything = st.one_of(wild, st.none(), st.booleans(), st.text(max_size=3), st.lists(wild, max_size=3),
                     st.tuples(wild), st.tuples(wild, wild, wild))


@pytest.mark.parametrize("key, value", [
    ("frame_rate_hz", -50.0), ("frame_rate_hz", 0.0), ("frame_rate_hz", math.inf), ("frame_rate_hz", math.nan),
    ("v_max", -1.0), ("omega_max", 0.0), ("v_max", None), ("a_max", -2.0), ("h_sign", 0), ("h_sign", math.nan),
    ("law", "bogus"), ("transform", "x"), ("funnel", "x"), ("k1", (0.1, -0.1)), ("k1", (True, 0.08)),
    ("height_bounds", (1.0, 0.5)), ("latency_frames", True), ("latency_frames", 1.5), ("rho_inf_px", 1e9),
])
def test_construction_refuses_what_the_loader_refuses_naming_the_argument(key, value):
    with pytest.raises(ValueError, match=key.split("_")[0]):
        Follower.from_desired_pixel(CAM, (474.0, 32.1), **{**GOOD, key: value})


@pytest.mark.parametrize("pixel", [(700.0, 32.1), (474.0, 500.0), (474.0, 300.0), (math.nan, 32.1)])
def test_a_desired_pixel_outside_the_image_or_across_the_horizon_is_refused(pixel):
    with pytest.raises(ValueError, match="desired feature"):
        Follower.from_desired_pixel(CAM, pixel, **GOOD)


@settings(max_examples=150, deadline=None)
@given(law=st.sampled_from(["paper", "sampled", "ibvs"]), frames=st.lists(st.tuples(anything, stamps), min_size=1,
                                                                           max_size=8))
def test_update_gives_a_finite_command_inside_the_limits_and_the_rate_limit_whatever_it_is_fed(law, frames):
    ctrl = Follower.from_desired_pixel(CAM, (474.0, 32.1), law=law, lam_true=-3.7, **GOOD)
    prev = (0.0, 0.0)
    for z, t in frames:
        v, w, info = ctrl.update(z, t)
        assert type(v) is float and type(w) is float and type(info.lam_hat) is float
        assert math.isfinite(v) and math.isfinite(w)
        assert abs(v) <= 0.5 and abs(w) <= 1.5
        # the rate limits use the frame period, never a clock difference: one frame's change per frame stepped
        # (a gap's missing frames are stepped; a restart starts from the zero command; an ignored stamp: none)
        n = 0 if info.duplicate or info.backwards else 1 + info.skipped
        if info.restarted:
            prev, n = (0.0, 0.0), 1
        assert abs(v - prev[0]) <= n * 2.0 / 50 + 1e-12 and abs(w - prev[1]) <= n * 6.0 / 50 + 1e-12
        prev = (v, w)


@pytest.mark.parametrize("bad", [math.nan, math.inf, -math.inf, "now", None, (0.0,)])
def test_a_stamp_that_is_not_a_finite_number_is_refused_naming_it_and_changes_nothing(bad):
    ctrl = Follower.from_desired_pixel(CAM, (474.0, 32.1), **GOOD)
    ctrl.update((470.0, 40.0), 0.0)
    saved = ctrl.state.copy()
    key = "capture_time"
    with pytest.raises(ValueError, match=key if bad is not None else "exactly one"):
        ctrl.update((470.0, 40.0), capture_time=bad)
    if bad is not None:
        with pytest.raises(ValueError, match="^t: "):
            ctrl.update((470.0, 40.0), bad)
    assert all(np.array_equal(ctrl.state[k], saved[k], equal_nan=True) for k in saved.dtype.names)


def test_a_scalar_or_a_short_tuple_is_not_a_pixel():
    ctrl = Follower.from_desired_pixel(CAM, (474.0, 32.1), **GOOD)
    for k, z in enumerate((5.0, (430.0,), (430.0, 20.0, 1.0), "ab", np.array([[430.0, 20.0]]))):
        info = ctrl.update(z, 0.02 * k)[2]
        assert not info.valid and info.lost == k + 1 and not info.duplicate


def test_the_defaults_are_the_safe_ones():
    from visform.control.records import Law

    ctrl = Follower.from_desired_pixel(CAM, (474.0, 32.1), h_sign=-1, v_max=0.5, omega_max=1.5, **TIMING)
    assert ctrl.params.centered[0] == 1  # no steady-state bias unless the paper's transform is asked for
    assert ctrl.params.law[0] == Law.SAMPLED  # the paper's law is unstable at camera rate (docs/sampled.md)
    with pytest.raises(TypeError):
        Follower.from_desired_pixel(CAM, (474.0, 32.1), h_sign=-1, **TIMING)  # the limits are required


@pytest.mark.parametrize("law", ["paper", "sampled", "certified"])
def test_a_restored_state_copy_replays_the_same_commands_and_a_foreign_state_is_refused(law):
    # update() runs the compiled step without numba's dispatch, resolved for the state array it holds; a new
    # state array (a saved copy put back) is checked and resolved again, so replaying from it gives the same bits
    extra = dict(leader_speed=0.5, height_bounds=(0.25, 0.3)) if law == "certified" else {}
    ctrl = Follower.from_desired_pixel(CAM, (474.0, 32.1), h_sign=-1, law=law, latency_frames=1, v_max=0.5,
                                       omega_max=1.5, noise_px=0.5, frame_rate_hz=50.0, **extra)
    other = Follower.from_desired_pixel(CAM, (474.0, 32.1), h_sign=-1, law=law, latency_frames=1, v_max=0.5,
                                        omega_max=1.5, noise_px=0.5, frame_rate_hz=50.0, **extra)
    rng = np.random.default_rng(3)
    zs = [tuple(z) for z in np.array([440.0, 60.0]) + rng.normal(0, 2.0, (40, 2))]
    for k, z in enumerate(zs[:20]):
        ctrl.update(z, 0.02 * k)
        other.update(z, 0.02 * k)
    saved = ctrl.state.copy()
    first = [ctrl.update(z, 0.02 * (20 + k))[:2] for k, z in enumerate(zs[20:])]
    ctrl.state = saved.copy()
    again = [ctrl.update(z, 0.02 * (20 + k))[:2] for k, z in enumerate(zs[20:])]
    twin = [other.update(z, 0.02 * (20 + k))[:2] for k, z in enumerate(zs[20:])]
    assert first == again == twin and any(v != 0 for v, _ in first)
    ctrl.state = saved.copy()
    revived = pickle.loads(pickle.dumps(ctrl))  # a controller moved to another process (its state with it)
    assert [revived.update(z, 0.02 * (20 + k))[:2] for k, z in enumerate(zs[20:])] == first
    wrong = Follower.from_desired_pixel(CAM, (474.0, 32.1), h_sign=-1, law=law, latency_frames=3, v_max=0.5,
                                        omega_max=1.5, frame_rate_hz=50.0, **extra).state  # another latency: another record layout
    for bad in (wrong, saved[["t_prev"]], np.concatenate([saved, saved]), saved.view(np.uint8), "state"):
        ctrl.state = bad
        with pytest.raises(ValueError, match="state"):
            ctrl.update(zs[0], 1.0)
    # the same array reshaped or retyped in place (the compiled step would read it as the old layout: a crash)
    ctrl.state = saved.copy()
    ctrl.update(zs[0], 1.0)
    ctrl.state.shape = (1,) * 8
    with pytest.raises(ValueError, match="state"):
        ctrl.update(zs[0], 1.02)
    ctrl.state = saved.copy()
    ctrl.update(zs[0], 1.0)
    ctrl.state.dtype = np.dtype([("other", "f8", (saved.dtype.itemsize // 8,))])
    with pytest.raises(ValueError, match="state"):
        ctrl.update(zs[0], 1.02)
    ctrl.state = saved.copy()
    ctrl.update(zs[0], 1.0)
    ctrl.state.flags.writeable = False  # made read-only in place: the step would write it anyway
    with pytest.raises(ValueError, match="state"):
        ctrl.update(zs[0], 1.02)


def test_replaced_params_take_effect_and_wrong_ones_are_refused():
    # update reads a compiled copy of the records: replacing params must refresh it (it was silently ignored)
    ctrl = Follower.from_desired_pixel(CAM, (474.0, 32.1), h_sign=-1, v_max=0.5, omega_max=1.5, law="paper",
                                    frame_rate_hz=50.0, latency_frames=0)
    v, _, _ = ctrl.update((300.0, 100.0), 0.1)
    assert v == pytest.approx(0.5, rel=1e-15)  # far from the target: saturated at v_max (scaled: to an ulp)
    slow = ctrl.params.copy()
    slow.v_max = 0.05
    ctrl.params = slow
    v, _, _ = ctrl.update((300.0, 100.0), 0.12)
    assert v == pytest.approx(0.05, rel=1e-15)
    for bad in (np.concatenate([slow, slow]), np.zeros(1, [("v_max", "f8")]), "params"):
        with pytest.raises(ValueError, match="params"):
            ctrl.params = bad
        assert ctrl.params is slow  # refused: nothing changed
    assert ctrl.update((300.0, 100.0), 0.14)[0] == pytest.approx(0.05, rel=1e-15)


@pytest.mark.parametrize("key, value", [
    ("max_lost_frames", -1), ("max_lost_frames", 2.5), ("on_lost", "wait"), ("ibvs_gain", 0.0), ("bandwidth", -4.0),
    ("drift_psd", math.inf), ("sd_threshold", 1.0), ("cbf_alpha", "5"), ("k1", (0.1, -0.1)), ("law", "pid"),
])
def test_construction_refuses_what_a_scenario_file_refuses_with_the_same_validator_and_words(key, value):
    # Follower's scenario keys go through the scenario files' validator (visform.scenario.schema): the same reason,
    # named by the keyword instead of the [controller] key
    from visform import scenario as scn

    d = {"name": "t", "duration": 1.0, "controller": {key: value},
         "robots": [{"name": "a", "velocity": [0.0, 0.0]},
                    {"name": "b", "leader": "a", "height": -0.27, "desired_position": [0.8, 0.0]}]}
    with pytest.raises(scn.ScenarioError) as in_file:
        scn.from_dict(d)
    with pytest.raises(ValueError) as given:
        Follower.from_desired_pixel(CAM, (474.0, 32.1), **{**GOOD, key: value})
    assert str(in_file.value) == "controller." + str(given.value) and str(given.value).startswith(key)


def test_the_defaults_are_the_scenario_files_but_the_transform():
    import inspect

    from visform.control.records import OnLost
    from visform.scenario import ControllerConfig, SimConfig

    c, sig = ControllerConfig(), inspect.signature(Follower.from_desired_feature).parameters
    for k in ("k1", "k2", "gamma", "rho_inf_px", "decay", "height_bounds", "funnel"):
        assert sig[k].default == getattr(c, k)
    # on purpose: a robot wants no steady-state bias, and a law that is stable at camera rate (docs/sampled.md);
    # the camera's timing is the robot's, never the scenario files' defaults
    assert sig["transform"].default == "centered" != c.transform
    assert sig["law"].default == "sampled" != c.law
    assert sig["frame_rate_hz"].default is None and sig["latency_frames"].default is None
    assert SimConfig().frame_rate_hz == 50.0
    p = Follower.from_desired_pixel(CAM, (474.0, 32.1), h_sign=-1, v_max=0.5, omega_max=1.5, **TIMING).params[0]
    assert (p.max_lost, p.on_lost, p.ibvs_gain, p.drift_psd, p.sd_threshold, p.cbf_alpha) == (
        c.max_lost_frames, OnLost[c.on_lost.upper()], c.ibvs_gain, c.drift_psd, c.sd_threshold, c.cbf_alpha)
