"""Scenario files: the shipped ones load; every refused case names its field and the reason."""

import copy

import pytest

from visform import scenario as scn
from visform._compat import tomllib

BASE = {
    "name": "t",
    "duration": 2.0,
    "camera": {"fx": 616.0, "fy": 616.0, "cx": 320.0, "cy": 240.0, "width": 640, "height": 480},
    "controller": {"k1": [0.05, 0.08], "k2": [0.005, 0.002], "gamma": 0.5, "rho_inf_px": 5.0, "decay": 2.0,
                   "height_bounds": [0.05, 1.0], "transform": "paper"},
    "robots": [
        {"name": "R1", "pose": [0.0, 0.0, 0.0], "velocity": [1.0, 0.0]},
        {"name": "R2", "leader": "R1", "pose": [-0.9, 0.3, 0.1], "height": -0.27, "desired_position": [0.8, -0.2]},
        {"name": "R3", "leader": "R2", "pose": [-1.7, 0.5, 0.0], "height": 0.27, "desired_position": [0.8, -0.2]},
    ],
}


def with_(fn):
    d = copy.deepcopy(BASE)
    fn(d)
    return d


def refused(d) -> str:
    with pytest.raises(scn.ScenarioError) as exc:
        scn.from_dict(d)
    return str(exc.value)


@pytest.mark.parametrize("name", ["paper_fig5", "paper_case1", "paper_case2"])
def test_shipped_scenarios_load(scenarios_dir, name):
    s = scn.load(scenarios_dir / f"{name}.toml")
    assert s.name == name
    # the resolved file is a complete, loadable scenario with the same meaning
    again = scn.loads(s.resolved_toml())
    assert again.resolved() == s.resolved()
    assert (again.formation.params.s_star == s.formation.params.s_star).all()


def test_base_is_valid_and_defaults_are_filled():
    s = scn.from_dict(BASE)
    assert s.formation.follower_names == ["R2", "R3"]
    r = s.resolved()
    assert r["sim"]["output_rate_hz"] == 100.0 and r["sim"]["mode"] == "continuous"
    assert r["robots"][1]["lambda_hat0"] == -1.0  # sgn(h) / h_max
    assert r["robots"][2]["controller"]["transform"] == "paper"
    tomllib.loads(s.resolved_toml())


CASES = [
    ("unknown top-level key", lambda d: d.update(speed=3), "speed: unknown key"),
    ("unknown nested key", lambda d: d["controller"].update(k3=[1, 1]), "controller.k3: unknown key"),
    ("unknown robot key", lambda d: d["robots"][1].update(colour="red"), "robots[1].colour: unknown key"),
    ("missing leader", lambda d: d["robots"][2].update(leader="R9"), "robots[2].leader: no robot named 'R9'"),
    ("cycle", lambda d: d["robots"][0].update(leader="R3", velocity=None) or d["robots"][0].pop("velocity"),
     "robots[0].leader: the leaders form a cycle"),
    ("two leaders", lambda d: d["robots"][2].update(leader=["R1", "R2"]), "robots[2].leader: a robot follows exactly one leader"),
    ("two entries, two leaders", lambda d: d["robots"].append(dict(d["robots"][2], leader="R1")),
     "robots[3].name: duplicate robot name 'R3'"),
    ("desired feature outside image", lambda d: d["robots"][1].update(desired_position=[0.8, -0.6]),
     "robots[1].desired_position: the ball would be outside the image (p = 0.75 > p_max = 0.5195)"),
    ("desired pixel outside image", lambda d: d["robots"][1].pop("desired_position") and
     d["robots"][1].update(desired_feature_px=[700.0, 30.0]), "robots[1].desired_feature_px: the ball would be outside the image"),
    ("desired feature behind", lambda d: d["robots"][1].pop("desired_position") and
     d["robots"][1].update(desired_feature=[0.1, 0.3]), "robots[1].desired_feature: q* = 0.3 must be non-zero with the sign of h"),
    ("rho_inf too large", lambda d: d["controller"].update(rho_inf_px=500.0),
     "controller.rho_inf_px: rho_inf = 0.8117 is not smaller than the funnel it bounds"),
    ("rho_inf too large, override", lambda d: d["robots"][2].update(controller={"rho_inf_px": 500.0}),
     "robots[2].controller.rho_inf_px: rho_inf"),
    ("height bounds reversed", lambda d: d["controller"].update(height_bounds=[1.0, 0.05]),
     "controller.height_bounds: need 0 < min < max"),
    ("height bounds zero", lambda d: d["controller"].update(height_bounds=[0.0, 1.0]),
     "controller.height_bounds: need 0 < min < max"),
    ("|h| outside bounds", lambda d: d["robots"][1].update(height=-1.5, desired_position=[4.0, -1.0]),
     "robots[1].height: |h| = 1.5 is outside height_bounds"),
    ("h zero", lambda d: d["robots"][1].update(height=0.0), "robots[1].height: h = 0"),
    ("lambda_hat0 outside projection", lambda d: d["robots"][1].update(lambda_hat0=-50.0),
     "robots[1].lambda_hat0: sgn(h) lambda_hat0 = 50 is outside the projection set"),
    ("lambda_hat0 wrong sign", lambda d: d["robots"][1].update(lambda_hat0=2.0), "robots[1].lambda_hat0"),
    ("ball outside image at start", lambda d: d["robots"][1].update(pose=[-0.9, 0.3, 1.2]),
     "robots[1].pose: the ball is outside the image at t = 0"),
    ("ball behind camera at start", lambda d: d["robots"][1].update(pose=[0.9, 0.3, 0.0]),
     "robots[1].pose: the leader R1 is behind the camera at t = 0"),
    ("negative gain", lambda d: d["controller"].update(k1=[0.05, -0.1]), "controller.k1[1]: Input should be greater than 0"),
    ("zero gamma", lambda d: d["controller"].update(gamma=0.0), "controller.gamma: Input should be greater than 0"),
    ("negative gain override", lambda d: d["robots"][1].update(controller={"k2": [0.0, 1.0]}),
     "robots[1].controller.k2[0]: Input should be greater than 0"),
    ("zero duration", lambda d: d.update(duration=0.0), "duration: Input should be greater than 0"),
    ("negative focal", lambda d: d["camera"].update(fx=-616.0), "camera.fx: Input should be greater than 0"),
    ("zero width", lambda d: d["camera"].update(width=0), "camera.width: Input should be greater than 0"),
    ("driven robot without velocity", lambda d: d["robots"][0].pop("velocity"), "robots[0].velocity: a robot without a leader"),
    ("follower with velocity", lambda d: d["robots"][1].update(velocity=[1.0, 0.0]), "robots[1].velocity: a follower's velocity"),
    ("follower without height", lambda d: d["robots"][1].pop("height"), "robots[1].height: a follower needs"),
    ("two desired keys", lambda d: d["robots"][1].update(desired_feature=[0.2, -0.3]),
     "robots[1].desired_position: give exactly one of"),
    ("bad transform", lambda d: d["controller"].update(transform="wide"), "controller.transform: Input should be 'paper' or 'centered'"),
    ("bad velocity table", lambda d: d["robots"][0].update(velocity=[[0.0, 1.0, 0.0], [0.0, 1.0, 0.1]]),
     "robots[0].velocity: the times of a velocity table must increase strictly"),
]


@pytest.mark.parametrize("label,mutate,message", CASES, ids=[c[0] for c in CASES])
def test_refused_scenarios_name_the_field_and_the_reason(label, mutate, message):
    assert message in refused(with_(mutate))


def test_toml_syntax_errors_are_reported():
    with pytest.raises(scn.ScenarioError, match="not valid TOML"):
        scn.loads("name = \n")


def test_piecewise_velocity_table_is_accepted():
    s = scn.from_dict(with_(lambda d: d["robots"][0].update(velocity=[[0.0, 1.0, 0.0], [1.5, 0.5, 0.3]])))
    assert list(s.formation.breakpoints(2.0)) == [1.5]


@pytest.mark.parametrize("mode", ["continuous", "sampled"])
@pytest.mark.parametrize("limits", [False, True])
def test_each_law_loads_where_its_row_of_the_law_table_says(mode, limits):
    # control.records.LAW_INFO is what the checks, the CLI and the builders read: a law without a continuous form is
    # refused in continuous mode, one that needs the limits without them, each naming controller.law
    from visform.control.records import LAW_INFO

    for info in LAW_INFO.values():
        def mutate(d, info=info):
            d["controller"]["law"] = info.name
            d["sim"] = {"mode": mode}
            if limits:
                d["limits"] = {"v_max": 0.5, "omega_max": 1.5}
        d = with_(mutate)
        if (mode == "sampled" or info.continuous) and (limits or not info.needs_limits):
            assert scn.from_dict(d).controllers[0].law == info.name
        else:
            assert "controller.law: '" + info.name in refused(d)


def test_the_law_table_is_the_schema_the_enum_and_the_kernels():
    from visform.control.loop import LAWS, filtered_k
    from visform.control.records import LAW_INFO, Law, law_info, law_names

    assert law_names() == LAWS == scn.ControllerConfig.model_fields["law"].annotation.__args__
    assert tuple(LAW_INFO) == tuple(sorted(Law, key=int))
    for law, info in LAW_INFO.items():
        assert info.name == law.name.lower() and law_info(info.name) is info is law_info(int(law))
        assert bool(filtered_k(int(law))) == info.filtered  # the kernels branch on the values themselves
    assert law_names(continuous=True) == ("paper", "ibvs", "cbf")
    assert law_names(needs_true_h=True) == ("ibvs", "cbf") and law_names(needs_limits=True) == ("certified",)
    # the laws that need the true h are given it (make_loop_params refuses them without) and coast with it
    import numpy as np

    from visform.camera import Camera
    from visform.control.baselines import coast_lam_k
    from visform.control.loop import make_loop_params
    from visform.control.ppc import make_params

    cam = Camera(616.0, 616.0, 320.0, 240.0, 640, 480)
    ppc = make_params([0.25, -0.3375], cam.fov(), k1=[0.05, 0.08], k2=[0.005, 0.002], gamma=0.5,
                      rho_inf=5 / cam.focal, decay=2.0, height_bounds=[0.05, 1.0], h_sign=-1.0)[None]
    for info in LAW_INFO.values():
        kw = dict(frame_period=0.02, law=info.name, v_max=0.5, omega_max=1.5)
        if info.needs_true_h:
            with pytest.raises(ValueError, match="lam_true"):
                make_loop_params(ppc, cam.focal, **kw)
        P = np.asarray(make_loop_params(ppc, cam.focal, lam_true=-3.7, **kw))
        assert (coast_lam_k(P[0], -1.5) == -3.7) == info.needs_true_h
    with pytest.raises(ValueError, match="law must be one of"):
        law_info("pid")
    with pytest.raises(ValueError, match="law must be one of"):
        law_info(len(Law))


def test_the_continuous_refusal_names_the_laws_that_have_a_continuous_form():
    msg = refused(with_(lambda d: d["controller"].update(law="sampled")))
    assert ("controller.law: 'sampled' is a sampled-data law: set [sim] mode = \"sampled\" (and a frame rate), or "
            "law = \"paper\", \"ibvs\" or \"cbf\"") in msg
