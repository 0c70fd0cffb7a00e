"""Continuous-time reproduction: Fig. 5, the steady-state bias, integrators, the funnel invariant."""

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from scipy.integrate import solve_ivp

import reference
from visform import funnel
from visform import scenario as scn
from visform.geometry import unicycle_arc
from visform.sim import simulate, simulate_continuous


@pytest.fixture(scope="module")
def fig5(request):
    from paths import ROOT

    s = scn.load(ROOT / "scenarios" / "paper_fig5.toml")
    return s, simulate(s)


def test_fig5_stays_in_its_funnel_and_reaches_about_3px(fig5):
    s, res = fig5
    m = res.metrics()["followers"]
    err = res.pixel_error()
    late = res.t >= 2.5
    for j, name in enumerate(s.formation.follower_names):
        assert m[name]["max_funnel_ratio"] < 1, name
        assert not m[name]["fov_violated"], name
        assert err[late, j].max() < 8.0, name  # the V formation at about t = 2 s (Fig. 5(a))
        # "about 0.005 (3 pixels)" in section IV-A
        assert 2.5 < m[name]["steady_state_error_px"] < 3.5, name
        assert m[name]["formation_error_final_m"] < 0.02
    # lambda_hat bounded (Fig. 5(c)): inside the projection set
    P = s.formation.params
    a = P.h_sign * res.lam_hat
    assert (a >= P.lam_lo - 1e-12).all() and (a <= P.lam_hi + 1e-12).all()


def test_fig5_with_the_centered_transform_has_no_bias(fig5):
    s, _ = fig5
    res = simulate(scn.with_overrides(s, transform="centered"))
    for name, m in res.metrics()["followers"].items():
        assert m["max_funnel_ratio"] < 1 and not m["fov_violated"]
        assert m["steady_state_error_px"] < 0.5, name


def static_leader(s_star, h, decay=2.0, rho_inf_px=5.0, transform="paper", duration=12.0):
    # the follower starts 1.3 desired distances behind, 0.1 rad off
    xd = h / s_star[1]
    d = {
        "name": "static", "duration": duration,
        "controller": {"rho_inf_px": rho_inf_px, "decay": decay, "transform": transform},
        "robots": [
            {"name": "L", "pose": [0.0, 0.0, 0.0], "velocity": [0.0, 0.0]},
            {"name": "F", "leader": "L", "pose": [-1.3 * xd, 0.0, 0.1], "height": h,
             "desired_feature": list(s_star)},
        ],
    }
    return scn.from_dict(d)


@pytest.mark.parametrize("s_star,h", [((0.25, -0.3375), -0.27), ((-0.25, 0.3375), 0.27), ((0.1, -0.2), -0.5),
                                      ((-0.4, 0.1), 0.15)])
def test_steady_state_bias_of_the_paper_transform_matches_the_derivation(s_star, h):
    s = static_leader(s_star, h)
    res = simulate(s)
    # the derivation (docs/errata.md 2), from the paper camera's numbers: the image spans
    # p in +-320/616, q in +-240/616; C_lo = s* - s_min, C_hi = s_max - s* (18)-(19); rho_inf = 5/616
    s_star = np.asarray(s_star)
    half = np.array([320.0, 240.0]) / 616.0
    C_lo, C_hi = s_star + half, half - s_star
    expected = (5.0 / 616.0) * (C_hi - C_lo) / (2.0 * np.maximum(C_lo, C_hi))
    e_end = res.e[-1, 0]
    np.testing.assert_allclose(e_end, expected, rtol=1e-3, atol=1e-7)
    # and the centered transform removes it
    res_c = simulate(scn.with_overrides(s, transform="centered"))
    assert np.abs(res_c.e[-1, 0]).max() < 1e-3 * np.abs(expected).max()


def test_integrators_agree_on_fig5(fig5):
    s, res = fig5
    other = simulate_continuous(s.formation, s.poses0, s.lam_hat0, s.spec.duration, method="Radau")
    assert np.abs(other.pixel_error() - res.pixel_error()).max() < 0.01
    assert np.abs(other.poses - res.poses).max() < 1e-4


def test_simulator_matches_an_independent_pure_python_integration(fig5):
    # The plant and law transcribed independently (tests/reference.py), adaptation off in both
    # (the exact projection of (27) is discontinuous, which the reference integrator cannot step across).
    s, _ = fig5
    fm = s.formation
    P = fm.params.copy()
    P.gamma = 0.0
    P.hor_bound = np.inf  # the paper's funnel (18)-(19), as the reference
    fm0 = type(fm)(fm.names, fm.leader, fm.camera, P, fm.height, fm.profiles)
    ours = simulate_continuous(fm0, s.poses0, s.lam_hat0, 4.0)
    consts = [(P.C_lo[j], P.C_hi[j], P.rho_inf[j], 2.0, P.k1[j], P.k2[j], 0.0, P.h_sign[j], P.lam_lo[j], P.lam_hi[j])
              for j in range(4)]
    y0 = np.concatenate([s.poses0.ravel(), s.lam_hat0])
    ref = solve_ivp(lambda t, y: reference.plant_rhs(y, t, list(fm.leader), fm.height, P.s_star, consts,
                                                     {0: (1.0, 0.0)}),
                    (0, 4.0), y0, method="LSODA", rtol=1e-9, atol=1e-11, t_eval=ours.t)
    assert ref.success
    np.testing.assert_allclose(ref.y[:15].T.reshape(-1, 5, 3), ours.poses, atol=2e-5)


def test_driven_robot_follows_its_piecewise_profile_exactly():
    d = {
        "name": "pw", "duration": 3.0,
        "robots": [
            {"name": "L", "pose": [0.0, 0.0, 0.0], "velocity": [[0.0, 0.5, 0.0], [1.0, 0.3, 0.6], [2.2, 0.2, -0.4]]},
            {"name": "F", "leader": "L", "pose": [-1.0, 0.0, 0.0], "height": -0.27, "desired_position": [0.9, 0.0]},
        ],
    }
    res = simulate(scn.from_dict(d))
    p = unicycle_arc(unicycle_arc(unicycle_arc(np.zeros(3), 0.5, 0.0, 1.0), 0.3, 0.6, 1.2), 0.2, -0.4, 0.8)
    np.testing.assert_allclose(res.poses[-1, 0], p, atol=1e-6)
    assert res.metrics()["followers"]["F"]["max_funnel_ratio"] < 1


# ---- property: from any valid start, the funnel and the image hold in continuous time ----

@st.composite
def valid_scenarios(draw):
    u = lambda lo, hi: draw(st.floats(lo, hi, allow_nan=False))  # noqa: E731
    width, height = draw(st.sampled_from([(640, 480), (1280, 720), (320, 240)]))
    f = u(300.0, 900.0)
    cam = {"fx": f, "fy": f * u(0.9, 1.1), "cx": width / 2 + u(-20, 20), "cy": height / 2 + u(-20, 20),
           "width": width, "height": height}
    from visform.camera import Camera

    fov = Camera(**cam).fov()
    robots = [{"name": "R0", "pose": [0.0, 0.0, u(-3.2, 3.2)], "velocity": [u(-0.3, 1.0), u(-0.4, 0.4)]}]
    n_followers = draw(st.integers(1, 3))
    for i in range(1, n_followers + 1):
        leader = robots[draw(st.integers(0, i - 1))]
        h = draw(st.sampled_from([-1, 1])) * u(0.1, 0.6)

        def point(margin):
            p = u(fov[0, 0] * margin, fov[0, 1] * margin)
            qlo, qhi = (0.05, fov[1, 1] * margin) if h > 0 else (fov[1, 0] * margin, -0.05)
            return p, u(qlo, qhi)

        p_star, q_star = point(0.8)
        p0, q0 = point(0.85)
        x0 = h / q0
        th_f = leader["pose"][2] + u(-0.5, 0.5)
        rx, ry = x0, -p0 * x0  # leader in the follower frame
        lx, ly = leader["pose"][:2]
        c, s = np.cos(th_f), np.sin(th_f)
        pose = [lx - (c * rx - s * ry), ly - (s * rx + c * ry), th_f]
        robots.append({"name": f"R{i}", "leader": leader["name"], "pose": pose, "height": h,
                       "desired_feature": [p_star, q_star],
                       "controller": {"k1": [u(0.02, 0.2), u(0.02, 0.2)], "k2": [u(0.001, 0.02), u(0.001, 0.02)],
                                      "decay": u(0.3, 3.0), "rho_inf_px": u(3.0, 15.0),
                                      "transform": draw(st.sampled_from(["paper", "centered"]))}})
    return {"name": "prop", "duration": 4.0, "camera": cam, "robots": robots}


def _never_leaves(d):
    try:
        s = scn.from_dict(d)
    except scn.ScenarioError as exc:  # the generator only makes valid scenarios
        raise AssertionError(f"generated scenario refused: {exc}") from exc
    res = simulate(s)
    for name, m in res.metrics()["followers"].items():
        assert not m["fov_violated"], name
        assert m["max_funnel_ratio"] < 1, (name, m["max_funnel_ratio"])


@settings(max_examples=30, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(valid_scenarios())
def test_random_valid_scenarios_never_leave_the_funnel_or_the_image(d):
    _never_leaves(d)


@pytest.mark.slow
@settings(max_examples=200, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(valid_scenarios())
def test_random_valid_scenarios_never_leave_the_funnel_or_the_image_slow(d):
    _never_leaves(d)


# ---- property: a funnel across the horizon (docs/errata.md, 7) ----

@st.composite
def horizon_scenarios(draw):
    """Admissible scenarios (Assumptions 1-3) whose funnel on q contains the horizon q = 0: the principal
    point inside the image and q* near the horizon, starts anywhere in view, a moving, turning leader.

    Every follower follows the driven robot, whose speed is bounded (Assumption 1). A follower's follower
    is not admissible in general: its leader moves as fast as the law commands, which nothing bounds
    (drawn: q* = -0.016 puts a follower 32 m behind its leader, and its own follower's integration stalls)."""
    u = lambda lo, hi: draw(st.floats(lo, hi, allow_nan=False))  # noqa: E731
    width, height = draw(st.sampled_from([(640, 480), (1280, 720), (320, 240)]))
    f = u(300.0, 900.0)
    cam = {"fx": f, "fy": f * u(0.9, 1.1), "cx": width * u(0.3, 0.7), "cy": height * u(0.3, 0.7),
           "width": width, "height": height}
    from visform.camera import Camera

    fov = Camera(**cam).fov()
    robots = [{"name": "R0", "pose": [0.0, 0.0, u(-3.2, 3.2)], "velocity": [u(0.0, 0.5), u(-0.2, 0.2)]}]
    for i in range(1, draw(st.integers(1, 3)) + 1):
        leader = robots[0]
        h = draw(st.sampled_from([-1, 1])) * u(0.05, 0.6)
        edge = fov[1, 1] if h > 0 else -fov[1, 0]  # the image's edge on the ball's side of the horizon
        q_star = np.sign(h) * u(0.02, 0.3) * edge
        p_star = u(fov[0, 0] * 0.8, fov[0, 1] * 0.8)
        q0 = np.sign(h) * u(0.05, 0.9) * edge
        p0 = u(fov[0, 0] * 0.9, fov[0, 1] * 0.9)
        x0 = h / q0
        th_f = leader["pose"][2] + u(-0.5, 0.5)
        rx, ry = x0, -p0 * x0  # leader in the follower frame
        lx, ly = leader["pose"][:2]
        c, s = np.cos(th_f), np.sin(th_f)
        robots.append({"name": f"R{i}", "leader": leader["name"], "pose": [lx - (c * rx - s * ry), ly - (s * rx + c * ry),
                                                                           th_f],
                       "height": h, "desired_feature": [p_star, q_star],
                       "controller": {"k1": [u(0.02, 0.2), u(0.02, 0.2)], "k2": [u(0.001, 0.02), u(0.001, 0.02)],
                                      "decay": u(0.3, 3.0), "rho_inf_px": u(0.2, 0.5) * abs(q_star) * cam["fy"],
                                      "transform": draw(st.sampled_from(["paper", "centered"]))}})
    return {"name": "horizon", "duration": 3.0, "camera": cam, "robots": robots}


def _stays_on_its_side_of_the_horizon(d):
    s = scn.from_dict(d)
    fm = s.formation
    assert ((fm.params.s_star[:, 1] > -fm.params.C_lo[:, 1]) & (fm.params.s_star[:, 1] < fm.params.C_hi[:, 1])).all()
    res = simulate(s)  # finishes: no integrator failure
    side = res.s[..., 1] * np.sign(fm.height)
    assert (side > 0).all(), side.min(axis=0)  # sgn(h) q > 0: G(s) invertible all along
    assert np.isfinite(res.v).all() and np.isfinite(res.omega).all()
    for name, m in res.metrics()["followers"].items():
        assert not m["fov_violated"], name
        assert m["max_funnel_ratio"] < 1, (name, m["max_funnel_ratio"])


@settings(max_examples=200, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(horizon_scenarios())
def test_a_funnel_across_the_horizon_keeps_the_ball_on_its_side(d):
    # continuous time, the paper's law with the horizon-safe funnel (docs/errata.md, 7). Not covered: the
    # sampled law (it can overshoot where 1/h is far from its estimate) and followers of followers whose
    # speed nothing bounds (docs/errata.md, 7)
    _stays_on_its_side_of_the_horizon(d)


# ---- the same scenarios on a robot loop (docs/sampled.md, S7; docs/certified.md) ----
# Fresh examples every run, in CI as locally (tests/conftest.py: no derandomize, no example database in CI): a
# failure prints its scenario and the @reproduce_failure blob (print_blob). `make test` runs HORIZON_FAST examples
# each, `make test-slow` the *_slow twins with HORIZON_SLOW.
HORIZON_FAST, HORIZON_SLOW = 150, 2000
HORIZON_HZ = 50.0  # the robot loop: 50 Hz, no latency, exact pixels (15 Hz, latency, other cameras: docs/sampled.md)
_horizon = dict(deadline=None, suppress_health_check=[HealthCheck.too_slow], print_blob=True)


def _robot_loop(d, law: str, limits: dict | None, height_bounds=None) -> dict:
    """A horizon scenario on the robot loop with ``law``, the drawn gains dropped (the sampled laws have none)."""
    d = dict(d, sim={"mode": "sampled", "frame_rate_hz": HORIZON_HZ}, controller={"law": law})
    if limits is not None:
        d["limits"] = limits
    d["robots"] = [dict(r, controller={k: v for k, v in r["controller"].items() if k in ("decay", "rho_inf_px")})
                   if "controller" in r else r for r in d["robots"]]
    for r, hb in zip(d["robots"][1:], height_bounds or []):
        if hb is not None:
            r["controller"]["height_bounds"] = hb
    return d


@st.composite
def sampled_horizon_scenarios(draw):
    """``(scenario dict, inside)``: a horizon scenario on the robot loop with the sampled law and limits drawn
    against its precondition (docs/sampled.md, S7): ``v_max T (1 + L) <= min(x0, x*) / 3`` for every follower
    (``scenario.checks.sampled_speed_bound``). Inside (``inside``, 3 draws in 5): ``v_max`` a fraction in
    [0.05, 1] of the largest the precondition allows, its boundary included; outside: 1.05 to 30 times that, or
    no limits. ``omega_max`` in [0.5, 10] rad/s or none: the precondition does not bound it."""
    from visform.scenario.checks import sampled_speed_bound

    d = draw(horizon_scenarios())
    bound = float(sampled_speed_bound(scn.from_dict(_robot_loop(d, "sampled", None))).min())
    kind = draw(st.sampled_from(["inside", "inside", "inside", "outside", "unlimited"]))
    if kind == "unlimited":
        return _robot_loop(d, "sampled", None), False
    frac = draw(st.one_of(st.just(1.0), st.floats(0.05, 1.0))) if kind == "inside" else draw(st.floats(1.05, 30.0))
    limits = {"v_max": frac * bound}
    omega_max = draw(st.one_of(st.none(), st.floats(0.5, 10.0)))
    if omega_max is not None:
        limits["omega_max"] = omega_max
    return _robot_loop(d, "sampled", limits), kind == "inside"


def _runs_to_the_end(s):
    """The run finishes with finite commands; ``(result, sgn(h) q)``."""
    res = simulate(s)
    assert np.isfinite(res.v).all() and np.isfinite(res.omega).all()
    return res, res.s[..., 1] * np.sign(s.formation.height)


def _sampled_on_its_side_of_the_horizon(d, inside: bool):
    # the sampled law's claim (docs/sampled.md, S7): where its precondition holds, the ball stays in view with
    # sgn(h) q > 0; where it does not, visform check / run warn on limits.v_max and the run still finishes with
    # finite commands (no claim on the ball: it is lost in about 2.5 % of the followers run without limits)
    s = scn.from_dict(d)
    # the S7 warning (check's others on limits.v_max, e.g. a leader faster than its follower, are not its subject)
    warned = [f for f, r in scn.warnings(s) if f == "limits.v_max" and "sampled law's precondition" in r]
    assert warned == ([] if inside else ["limits.v_max"])
    res, side = _runs_to_the_end(s)
    if inside:
        assert (side > 0).all(), side.min(axis=0)
        for name, m in res.metrics()["followers"].items():
            assert not m["fov_violated"], name


@settings(max_examples=HORIZON_FAST, **_horizon)
@given(sampled_horizon_scenarios())
def test_a_funnel_across_the_horizon_with_the_sampled_law(case):
    _sampled_on_its_side_of_the_horizon(*case)


@pytest.mark.slow
@settings(max_examples=HORIZON_SLOW, **_horizon)
@given(sampled_horizon_scenarios())
def test_a_funnel_across_the_horizon_with_the_sampled_law_slow(case):
    _sampled_on_its_side_of_the_horizon(*case)


def test_the_sampled_laws_precondition_is_checked_and_names_the_number_to_change(scenarios_dir):
    # docs/sampled.md, S7: v_max T (1 + L) <= min(x0, x*) / 3 for law = "sampled"; every shipped scenario meets it
    for f in sorted(scenarios_dir.glob("*.toml")):
        assert "limits.v_max" not in {k for k, _ in scn.warnings(scn.load(f))}, f.name
    fig5 = scenarios_dir / "paper_fig5_50hz.toml"
    [(_, msg)] = [w for w in scn.warnings(scn.load(fig5, ["sim.frame_rate_hz=15"])) if w[0] == "limits.v_max"]
    assert "R2's min(x0, x*) = 0.8 m" in msg  # 3 m/s x 2 frames of 1/15 s = 0.4 m, half of it
    assert "lower v_max to 2 m/s or raise sim.frame_rate_hz to 22.5 Hz" in msg
    [(_, msg)] = [w for w in scn.warnings(scn.load(fig5, ["limits={}"])) if w[0] == "limits.v_max"]
    assert "without a speed limit" in msg and "set v_max <= 6.67 m/s" in msg
    assert "limits.v_max" not in {k for k, _ in scn.warnings(scn.load(fig5, ["limits={}", "controller.law='ibvs'"]))}


@st.composite
def certified_horizon_scenarios(draw):
    """A horizon scenario on the robot loop with the certified law, limits 2 m/s and 3 rad/s, and per follower the
    default h interval [0.05, 1] or one around its true h (``|h| / a, |h| b``, a, b in [1.05, 2]): with the default
    about one follower in five runs certified all through, with a narrow interval about two in five."""
    d = draw(horizon_scenarios())
    hbs = []
    for r in d["robots"][1:]:
        narrow = draw(st.booleans())
        hbs.append([abs(r["height"]) / draw(st.floats(1.05, 2.0)), abs(r["height"]) * draw(st.floats(1.05, 2.0))]
                   if narrow else None)
    return _robot_loop(d, "certified", {"v_max": 2.0, "omega_max": 3.0}, hbs)


def _certified_keeps_what_it_certifies(d):
    # the certified law's claim (docs/certified.md): a follower whose every frame was certified stayed in its funnel
    # and kept the ball (sgn(h) q > 0); any run finishes with finite commands. With uncertified frames nothing more
    # is claimed (the nominal sampled command is sent there; the issue drew one starting 0.27 m from a ball at
    # 64 degrees that lost it)
    s = scn.from_dict(d)
    res, side = _runs_to_the_end(s)
    metrics = res.metrics()["followers"]
    for j, name in enumerate(s.formation.follower_names):
        m = metrics[name]
        if m["uncertified_frames"] == 0:
            assert not m["fov_violated"] and m["max_funnel_ratio"] < 1, (name, m["max_funnel_ratio"])
            assert (side[:, j] > 0).all(), (name, side[:, j].min())


@settings(max_examples=HORIZON_FAST, **_horizon)
@given(certified_horizon_scenarios())
def test_a_funnel_across_the_horizon_with_the_certified_law(d):
    _certified_keeps_what_it_certifies(d)


@pytest.mark.slow
@settings(max_examples=HORIZON_SLOW, **_horizon)
@given(certified_horizon_scenarios())
def test_a_funnel_across_the_horizon_with_the_certified_law_slow(d):
    _certified_keeps_what_it_certifies(d)


def test_the_horizon_counterexample_runs_to_the_end_with_the_horizon_safe_funnel():
    # docs/errata.md, 6-7: the scenario the slow property test drew; R1's funnel on q contains q = 0
    import importlib.util

    from paths import ROOT

    spec = importlib.util.spec_from_file_location("cx", ROOT / "tests" / "data" / "horizon_counterexample.py")
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    s = scn.from_dict(mod.SCENARIO)
    res = simulate(s)
    side = res.s[..., 1] * np.sign(s.formation.height)
    assert side.min() > 0.03  # measured 0.036 (R1), 0.068, 0.081
    for name, m in res.metrics()["followers"].items():
        assert not m["fov_violated"] and m["max_funnel_ratio"] < 0.6, (name, m)  # measured 0.44-0.49
    assert np.isfinite(res.v).all() and np.abs(res.v).max() < 100


def test_a_funnel_across_the_horizon_breaks_the_papers_strict_funnel():
    # Found by the slow property test (docs/errata.md, 6): R1's funnel on q contains q = 0 (its
    # q* = 0.056 is nearer the horizon than the image's edge), q is driven towards it, G(s) becomes
    # singular (det G = -q^2), v grows without bound and every integrator stops. Pinned so that a
    # fix shows here; the simulator says where it stopped instead of returning garbage.
    import importlib.util

    from paths import ROOT

    spec = importlib.util.spec_from_file_location("cx", ROOT / "tests" / "data" / "horizon_counterexample.py")
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    s = scn.from_dict({**mod.SCENARIO, "controller": {"funnel": "paper"}})  # the strict (18)-(19) of the paper
    r1 = s.formation.params
    assert r1.s_star[0, 1] - 0.0 < r1.C_lo[0, 1]  # the horizon lies inside R1's funnel on q
    with pytest.raises(RuntimeError, match=r"integrator LSODA failed at t = "):
        simulate(s)


def test_the_papers_funnel_in_the_result_is_the_one_its_metric_measures_against():
    # the horizon-safe funnel differs from (16)-(19) while it is active (t < 0.38 s on Fig. 5): the result's
    # paper_lower/upper (figures) and max_paper_funnel_ratio (metrics) must both be the strict (16)-(19)
    from paths import ROOT
    from visform.funnel import funnel_ratio

    res = simulate(scn.load(ROOT / "scenarios" / "paper_fig5_50hz.toml", ["duration=1.0"]))
    rho = funnel.performance(res.t[:, None], res.formation.params.rho_inf, res.formation.params.C_lo,
                             res.formation.params.C_hi, res.formation.params.decay)
    np.testing.assert_allclose(res.paper_upper, res.formation.params.C_hi * rho, rtol=1e-12)  # (16), written out
    np.testing.assert_allclose(res.paper_lower, -res.formation.params.C_lo * rho, rtol=1e-12)
    m = res.metrics()["followers"]
    for j, name in enumerate(res.formation.follower_names):
        want = np.max(funnel_ratio(res.e[:, j], res.paper_lower[:, j], res.paper_upper[:, j]))
        assert m[name]["max_paper_funnel_ratio"] == pytest.approx(want, rel=1e-12)
