"""`visform check` predicts the failures the issue found silent, each warning with the number to change
(visform.scenario.predict; docs/report.md, "What check predicts")."""

import copy
import re

import numpy as np
import pytest
import tomli_w
from scipy.integrate import solve_ivp
from typer.testing import CliRunner

from visform import report as rp
from visform import scenario as scn
from visform._compat import tomllib
from visform.cli import app
from visform.scenario import predict

runner = CliRunner()

# a column L -> F1 -> F2 on a 1 m circle (v 0.5 m/s, omega 0.5 rad/s), each follower 0.8 m behind its leader
COLUMN = {
    "name": "column_circle", "duration": 20.0,
    "sim": {"mode": "sampled", "frame_rate_hz": 30.0, "latency_frames": 1, "output_rate_hz": 30.0},
    "limits": {"v_max": 1.5, "omega_max": 2.0},
    "controller": {"law": "sampled", "rho_inf_px": 5.0},
    "robots": [
        {"name": "L", "pose": [0.0, 0.0, 0.0], "velocity": [0.5, 0.5]},
        {"name": "F1", "leader": "L", "pose": [-0.8, 0.0, 0.0], "height": 0.2, "desired_position": [0.8, 0.0]},
        {"name": "F2", "leader": "F1", "pose": [-1.6, 0.0, 0.0], "height": 0.2, "desired_position": [0.8, 0.0]},
    ],
}


def scenario(**changes) -> scn.Scenario:
    d = copy.deepcopy(COLUMN)
    for path, value in changes.items():
        scn.set_key(d, path.replace("__", "."), value)
    return scn.from_dict(d)


def numbers(text: str) -> list[float]:
    return [float(x) for x in re.findall(r"-?\d+\.?\d*(?:e-?\d+)?", text)]


def test_infeasible_column_on_a_circle_names_f2_and_the_distance():
    s = scenario()
    warns = predict.formation_problems(s)
    # the derivation's closed form: F1 on the circle of radius sqrt(R^2 - x1^2) = 0.6 m, shorter than F2's 0.8 m
    assert [f for f, _ in warns] == ["robots[2]"], warns
    reason = warns[0][1]
    assert reason.startswith("infeasible formation") and "F2" in reason and "F1" in reason
    assert "below 0.6 m" in reason and "t = " in reason
    # with F2 at 0.55 m (< 0.6 m) the column can be driven: no warning
    assert predict.formation_problems(scenario(**{"robots[2]__desired_position": [0.55, 0.0]})) == []
    assert any(f == "robots[2]" for f, _ in scn.warnings(s))  # check prints it


def test_steady_state_against_the_closed_form_and_an_independent_integration():
    """F1's steady state on the circle: sin(theta) = omega x* / v, v1 = v cos(theta) (y* = 0); and the commands of
    steady_state, integrated with both unicycles by solve_ivp, keep the leader at (x*, y*) in F1's frame."""
    rng = np.random.default_rng(seed := int(np.random.SeedSequence().entropy % 2**32))
    v, xs, ys = rng.uniform(0.3, 1.0), rng.uniform(0.6, 1.0), rng.uniform(-0.25, 0.25)  # the ball in the image
    w = rng.uniform(-0.8, 0.8) * v / xs  # a turn radius longer than x*: an equilibrium exists
    d = copy.deepcopy(COLUMN)
    d["duration"] = 80.0  # theta settles with the time constant x* / (v cos theta), under 6 s here
    d["robots"] = d["robots"][:2]
    d["robots"][0]["velocity"] = [v, w]
    d["robots"][1].update(pose=[-xs, -ys, 0.0], desired_position=[xs, ys])
    s = scn.from_dict(d)
    ss = predict.steady_state(s)
    th = np.arcsin(w * xs / v)
    assert ss.v[-1, 0] == pytest.approx(v * np.cos(th) + w * ys, abs=1e-3), seed
    assert ss.omega[-1, 0] == pytest.approx(w, abs=1e-3), seed

    def rhs(t, z):  # leader and follower unicycles; the follower driven by the interpolated steady state
        k = min(int(t / (ss.t[1] - ss.t[0])), len(ss.t) - 1)
        vf, wf = ss.v[k, 0], ss.omega[k, 0]
        return [v * np.cos(z[2]), v * np.sin(z[2]), w, vf * np.cos(z[5]), vf * np.sin(z[5]), wf]

    sol = solve_ivp(rhs, (0, 10.0), [0, 0, 0, -xs, -ys, 0], max_step=ss.t[1] - ss.t[0], rtol=1e-8)
    L, F = sol.y[:3, -1], sol.y[3:, -1]
    c, sn = np.cos(F[2]), np.sin(F[2])
    rel = [c * (L[0] - F[0]) + sn * (L[1] - F[1]), -sn * (L[0] - F[0]) + c * (L[1] - F[1])]
    assert rel == pytest.approx([xs, ys], abs=0.02), seed


def test_the_infeasible_column_shows_red_in_the_report(tmp_path):
    out = tmp_path / "run"
    path = tmp_path / "column.toml"
    path.write_text(tomli_w.dumps(COLUMN))
    r = runner.invoke(app, ["run", str(path), "--out", str(out), "--no-figures"])
    assert r.exit_code == 0, r.output
    assert "infeasible formation" in r.output  # the warning, before the run
    page = rp.run_report(out)
    verdicts = dict((f, c) for c, f in re.findall(r'<tr class="(\w+)" data-follower="(\w+)"', page))
    assert verdicts["F2"] == "fov" and verdicts["F1"] != "fov", verdicts
    assert "infeasible formation (visform check)" in page


def test_leader_at_95_percent_of_v_max():
    s = scenario(**{"robots[0]__velocity": [0.95, 0.0], "limits__v_max": 1.0})
    warns = dict(predict.leader_speed_problems(s))
    reason = warns["robots[0].velocity"]
    assert "95 %" in reason and "0.9 m/s" in reason and "1.06 m/s" in reason  # 0.9 v_max; 0.95 / 0.9
    # its followers need 95 % of v_max on the straight: the steady state says so too
    assert any("v_max" in f and "95 %" in w for f, w in predict.formation_problems(s))
    assert predict.leader_speed_problems(scenario(**{"robots[0]__velocity": [0.85, 0.0],
                                                    "limits__v_max": 1.0})) == []


def test_noise_against_the_funnel_floor():
    s = scenario(**{"measurement__noise_px": 2.0, "robots[0]__velocity": [0.5, 0.0]})
    warns = predict.noise_problems(s)
    assert len(warns) == 2 and {f for f, _ in warns} == {"controller.rho_inf_px"}
    assert "rho_inf_px >= 8 px" in warns[0][1]  # 4 sigma of 2 px
    assert "1.25 px" in warns[0][1]  # the noise a 5 px floor holds: 5 / 4
    quant = predict.noise_floor_px(scenario(**{"measurement__noise_px": 2.0, "measurement__quantize": True}), False)
    assert quant == pytest.approx(4 * np.sqrt(4 + 1 / 12))
    assert predict.noise_problems(scenario(**{"measurement__noise_px": 1.0})) == []  # 4 px < 5 px


def test_frame_rate_against_the_leaders_image_motion():
    s = scenario(**{"robots[0]__velocity": [[0.0, 0.5, 0.0], [2.0, 1.0, 0.0]], "sim__frame_rate_hz": 10.0,
                    "sim__latency_frames": 2})
    warns = predict.frame_rate_problems(s)
    assert warns and all(f == "sim.frame_rate_hz" for f, _ in warns)
    # a 0.5 m/s step seen by F1 at x* = 0.8 m for 3 frames of 0.1 s: 616 0.5 0.3 / 0.8 = 115.5 px
    assert numbers(warns[0][1].split("up to ")[1])[0] == pytest.approx(616 * 0.5 * 0.3 / 0.8, rel=0.02)
    rate = numbers(warns[0][1].split("frame_rate_hz to ")[1])[0]
    # at that rate the step's shift (616 0.5 tau / 0.8 with tau = 3 / rate) is half the floor, 2.5 px
    assert 616 * 0.5 * 3 / rate / 0.8 == pytest.approx(2.5, rel=0.05)


@pytest.mark.parametrize("name", ["certificate_proved", "certificate_soundness", "leader_observer", "mujoco_certified",
                                  "occlusion", "paper_case1", "paper_case1_50hz", "paper_case1_hw", "paper_case2",
                                  "paper_case2_50hz", "paper_case2_hw", "paper_fig5", "paper_fig5_30hz",
                                  "paper_fig5_50hz"])
def test_shipped_scenarios_that_run_fine_get_no_prediction(scenarios_dir, name):
    assert predict.problems(scn.load(scenarios_dir / f"{name}.toml")) == []


def test_the_shipped_scenarios_that_warn(scenarios_dir):
    """figure_eight_tree: R8's leader R4 turns tighter than R8's 1 m (R8 leaves its funnel, ratio 1.53, docs/report.md),
    and the leader's turns move each ball more than half the 5 px floor in two frames (6 of 7 leave their funnel);
    orange_column: F2 sees its grand-leader's ball at t = 0 (it chased it in every frame before the size gate)."""
    fig8 = predict.problems(scn.load(scenarios_dir / "figure_eight_tree.toml"))
    assert [f for f, w in fig8 if "infeasible" in w] == ["robots[7]"]
    assert {f for f, _ in fig8} == {"robots[7]", "sim.frame_rate_hz"}
    orange = predict.problems(scn.load(scenarios_dir / "orange_column.toml"))
    assert [f for f, _ in orange] == ["robots[0].ball_color"]


def test_an_echelon_on_the_figure_eight_reverses_and_spins_as_predicted(tmp_path, scenarios_dir):
    """A scenario the predictions were not tuned on: four followers in an echelon (each 0.8 m behind and 0.4 m to the
    left of its leader, y* != 0, a chain four deep) behind figure_eight_tree's leader. check says C (third) reverses
    and D (fourth) has no steady state (its heading spins against C's); the simulated run (the law, not the ideal
    steady state) shows both: C's and D's speed goes negative and D's heading turns more than half a turn against
    C's. (The run keeps D's ball: the warning names the ideal formation's failure, not a lost ball.)"""
    base = tomllib.loads((scenarios_dir / "figure_eight_tree.toml").read_text())
    c, sn = np.cos(0.7854), np.sin(0.7854)
    robots, prev = [base["robots"][0]], "R1"
    for k, name in enumerate("ABCD", start=1):  # start poses on the desired ones, along R1's heading
        x, y = 0.8 * k, 0.4 * k
        robots.append({"name": name, "leader": prev, "pose": [-x * c - y * sn, -x * sn + y * c, 0.7854],
                       "height": 0.3, "desired_position": [0.8, 0.4]})
        prev = name
    d = {**base, "robots": robots}
    warns = predict.formation_problems(scn.from_dict(d))
    assert [f for f, _ in warns] == ["robots[3]", "robots[4]"], warns
    assert "reverses" in warns[0][1] and warns[1][1].startswith("infeasible formation")
    path, out = tmp_path / "echelon.toml", tmp_path / "run"
    path.write_text(tomli_w.dumps(d))
    r = runner.invoke(app, ["run", str(path), "--out", str(out), "--no-figures"])
    assert r.exit_code == 0, r.output
    ts = np.genfromtxt(out / "timeseries.csv", delimiter=",", names=True)
    assert ts["Cv"].min() < 0 and ts["Dv"].min() < 0
    assert np.ptp(np.unwrap(ts["Dtheta"]) - np.unwrap(ts["Ctheta"])) > np.pi


def test_a_same_colour_ball_seen_through_a_barrel_lens(scenarios_dir):
    """orange_column with F2 turned 0.5 rad left: L's ball's pinhole pixel is past the right edge (m > 640), but a
    barrel lens (plumb_bob k1 = -0.3) draws it inside the raw image, where the detector can find it: warned with the
    lens, not without. The raw pixel by hand: m_raw = cx + (m - cx) (1 + k1 r^2), r^2 = x^2 + y^2 of the normalized
    pinhole point."""
    d = tomllib.loads((scenarios_dir / "orange_column.toml").read_text())
    d["robots"][2]["pose"] = [0.0, 0.0, 0.5]
    assert predict.same_colour_problems(scn.from_dict(d)) == []  # outside the pinhole image
    d["camera"] = {"distortion_model": "plumb_bob", "distortion": [-0.3, 0.0, 0.0, 0.0, 0.0]}
    warns = predict.same_colour_problems(scn.from_dict(d))
    assert [f for f, _ in warns] == ["robots[0].ball_color"], warns
    m, n = numbers(warns[0][1].split(" at (")[1])[:2]
    x, y = (m - 320.0) / 616.0, (n - 240.0) / 616.0
    assert m > 640 and 0 <= 320.0 + 616.0 * x * (1 - 0.3 * (x * x + y * y)) <= 640


def test_zero_dynamics_holds_the_leader_still_in_eq_5():
    """zero_dynamics' (v, omega) put into visform.geometry.relative_kinematics (eq. (5)) give x' = y' = 0 and its
    theta', on fresh random leaders, angles and desired positions."""
    from visform.geometry import relative_kinematics

    rng = np.random.default_rng(seed := int(np.random.SeedSequence().entropy % 2**32))
    vl, wl, th = rng.uniform(-1, 1, 50), rng.uniform(-2, 2, 50), rng.uniform(-np.pi, np.pi, 50)
    xs, ys = rng.uniform(0.2, 2.0, 50), rng.uniform(-1.0, 1.0, 50)
    v, w, dth = predict.zero_dynamics(vl, wl, th, xs, ys)
    d = relative_kinematics(np.stack([xs, ys, th], -1), vl, wl, v, w)
    assert np.allclose(d[:, :2], 0.0, atol=1e-12) and np.allclose(d[:, 2], dth, atol=1e-12), seed
