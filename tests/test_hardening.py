"""Issue 13, one test (or a few) per numbered item: every input refused or honoured, every output whole.

Each test failed on the main branch before the issue was done (the item number is in its name).
"""

import json
import math
import os
import stat
import subprocess
import sys
import warnings

import pytest
from typer.testing import CliRunner

from paths import ROOT
from visform import scenario as scn
from visform._compat import tomllib
from visform.cli import app

runner = CliRunner()
FIG5 = ROOT / "scenarios" / "paper_fig5.toml"
FIG5_50 = ROOT / "scenarios" / "paper_fig5_50hz.toml"
CASE1_50 = ROOT / "scenarios" / "paper_case1_50hz.toml"


def refused(overrides, path=FIG5):
    with pytest.raises(scn.ScenarioError) as exc:
        scn.load(path, overrides)
    return exc.value


def cli(*args):
    r = runner.invoke(app, [str(a) for a in args])
    assert r.exception is None or isinstance(r.exception, SystemExit), f"traceback: {r.exception!r}"
    return r


# ---- 3: strict types, no inf/NaN, strict JSON ------------------------------------------------------

@pytest.mark.parametrize("override, field", [
    ("duration=inf", "duration"), ("sim.frame_rate_hz=inf", "sim.frame_rate_hz"),
    ("sim.output_rate_hz=inf", "sim.output_rate_hz"), ("measurement.noise_px=inf", "measurement.noise_px"),
    ("controller.decay=inf", "controller.decay"), ("controller.k1=[inf, 0.08]", "controller.k1[0]"),
    ("controller.gamma=nan", "controller.gamma"), ("robots[0].velocity=[nan, 0.0]", "robots[0].velocity[0]"),
    ("robots[0].velocity=[[0.0, 1.0, 0.0], [nan, 1.0, 0.0]]", "robots[0].velocity[1][0]"),
    ("robots[1].pose=[-inf, 0.0, 0.0]", "robots[1].pose[0]"),
    ('measurement.quantize="yes"', "measurement.quantize"), ('camera.width="1280"', "camera.width"),
    ("controller.k1=[true, 0.08]", "controller.k1[0]"), ("sim.latency_frames=true", "sim.latency_frames"),
    ("sim.latency_frames=1.0", "sim.latency_frames"), ('controller.gamma="0.5"', "controller.gamma"),
])
def test_non_finite_numbers_and_lax_types_are_refused_by_field(override, field):
    e = refused([override])
    assert [f for f, _ in e.problems] == [field], e.problems


def test_a_run_too_big_for_memory_is_refused_before_it_starts():
    e = refused(["sim.output_rate_hz=1e9"])
    assert e.problems[0][0] == "sim.output_rate_hz" and "output samples" in e.problems[0][1]


def test_strict_json_has_no_bare_nan():
    from visform.files import json_dumps_strict

    text = json_dumps_strict({"a": float("nan"), "b": [1.0, float("inf"), -float("inf")], "c": {"d": 2.5}})
    assert json.loads(text) == {"a": None, "b": [1.0, None, None], "c": {"d": 2.5}}
    assert "NaN" not in text and "Infinity" not in text


def test_a_fractional_run_count_is_refused(tmp_path):
    from visform import sweep as sw

    p = tmp_path / "s.toml"
    p.write_text(f'name = "s"\nbase = "{CASE1_50}"\nruns = 2.7\n')
    with pytest.raises(scn.ScenarioError, match=r"^runs: Input should be a valid integer"):
        sw.load_sweep(p)


# ---- 4: fingerprint, --force, [random] keys checked first ---------------------------------------------

SWEEP = 'name = "s"\nbase = "{base}"\nruns = {runs}\nchunk_size = 2\n[random]\n"duration" = {{ choice = [0.3] }}\n'


def _sweep(tmp_path, runs=2, extra=""):
    p = tmp_path / "s.toml"
    p.write_text(SWEEP.format(base=CASE1_50, runs=runs) + extra)
    return p


def test_resume_refuses_another_sweep_and_parts_are_kept_without_force(tmp_path):
    pytest.importorskip("pyarrow")
    out = tmp_path / "out"
    assert cli("sweep", _sweep(tmp_path), "--out", out, "--workers", 1).exit_code == 0
    parts = sorted((out / "parts").iterdir())
    r = cli("sweep", _sweep(tmp_path), "--out", out, "--workers", 1)
    assert r.exit_code == 2 and "--force" in r.output and sorted((out / "parts").iterdir()) == parts
    r = cli("sweep", _sweep(tmp_path, runs=3), "--out", out, "--resume", "--workers", 1)
    assert r.exit_code == 2 and "another sweep" in r.output
    r = cli("sweep", _sweep(tmp_path, runs=3), "--out", out, "--force", "--workers", 1)
    assert r.exit_code == 0, r.output
    import pyarrow.parquet as pq

    assert pq.read_table(out / "results.parquet").num_rows == 3


def test_a_random_key_with_a_typo_is_refused_before_the_first_run(tmp_path):
    from visform import sweep as sw

    p = _sweep(tmp_path, extra='"controler.gamma" = { uniform = [0.1, 0.5] }\n')
    with pytest.raises(scn.ScenarioError) as exc:
        sw.load_sweep(p)
    assert str(exc.value).startswith("random.controler.gamma: controler: unknown key (did you mean 'controller'?)")


def test_the_fingerprint_ignores_comments_but_not_values(tmp_path):
    from visform import sweep as sw

    a = sw.load_sweep(_sweep(tmp_path)).fingerprint
    p = _sweep(tmp_path)
    p.write_text("# a comment\n" + p.read_text())
    assert sw.load_sweep(p).fingerprint == a
    assert sw.load_sweep(_sweep(tmp_path, runs=3)).fingerprint != a


# ---- 6: names are plain ------------------------------------------------------------------------------

@pytest.mark.parametrize("name", ["../../escaped", "/tmp/abs", "a/b", "..", ".hidden", "", "x" * 101])
def test_a_scenario_name_that_is_a_path_is_refused(name, tmp_path):
    e = refused([f"name={json.dumps(name)}"])
    assert e.problems[0][0] == "name"
    r = cli("run", FIG5, "--set", f"name={json.dumps(name)}", "--no-figures")
    assert r.exit_code == 2 and not (tmp_path.parent / "escaped").exists()


def test_a_robot_name_with_a_separator_is_refused():
    assert refused(['robots[0].name="R/1"']).problems[0][0] == "robots[0].name"


# ---- 7: the umask is respected -----------------------------------------------------------------------

@pytest.mark.parametrize("mask", [0o022, 0o027])
def test_run_files_get_the_umask_mode(tmp_path, mask):
    old = os.umask(mask)
    try:
        r = cli("run", CASE1_50, "--out", tmp_path / "o", "--set", "duration=0.5")
    finally:
        os.umask(old)
    assert r.exit_code == 0, r.output
    for p in (tmp_path / "o").iterdir():
        assert stat.S_IMODE(p.stat().st_mode) == 0o666 & ~mask, p


def test_atomic_write_respects_the_umask(tmp_path):
    from visform.files import atomic_write

    old = os.umask(0o022)
    try:
        atomic_write(tmp_path / "x.txt", "x")
    finally:
        os.umask(old)
    assert stat.S_IMODE((tmp_path / "x.txt").stat().st_mode) == 0o644


# ---- 8: a run folder is whole --------------------------------------------------------------------------

def test_a_rerun_replaces_the_folder_whole(tmp_path):
    out = tmp_path / "o"
    assert cli("run", CASE1_50, "--out", out, "--set", "duration=0.5").exit_code == 0
    assert list(out.glob("fig_*.png"))
    assert cli("run", CASE1_50, "--out", out, "--set", "duration=0.5", "--no-figures").exit_code == 0
    assert not list(out.glob("fig_*.png")), "the old figures must not sit next to the new metrics"
    assert sorted(p.name for p in tmp_path.iterdir()) == ["o"]  # no partial sibling left


def test_a_folder_that_is_not_a_run_is_never_replaced(tmp_path):
    (tmp_path / "mine.txt").write_text("precious")
    r = cli("run", CASE1_50, "--out", tmp_path, "--set", "duration=0.5")
    assert r.exit_code == 2 and "not a visform output folder" in r.output
    assert (tmp_path / "mine.txt").read_text() == "precious"


def test_an_error_while_writing_leaves_no_folder(tmp_path, monkeypatch):
    from visform import files

    def boom(*a, **k):
        raise KeyboardInterrupt

    monkeypatch.setattr(files, "_swap_in", boom)
    with pytest.raises(KeyboardInterrupt):
        with files.whole_dir(tmp_path / "o") as tmp:
            (tmp / "metrics.json").write_text("{}")
    assert list(tmp_path.iterdir()) == []


# ---- 10: errors, not tracebacks, before simulating --------------------------------------------------------

def test_output_paths_that_cannot_be_folders_are_refused(tmp_path):
    f = tmp_path / "f"
    f.write_text("")
    for target, msg in ((f, "is not a folder"), (f / "x", "is a file"), ("/dev/null", "is not a folder")):
        r = cli("run", FIG5, "--out", target)
        assert r.exit_code == 2 and msg in r.output, r.output
        assert "simulated" not in r.output


@pytest.mark.skipif(os.geteuid() == 0, reason="root writes into read-only folders")
def test_a_read_only_folder_is_refused(tmp_path):
    ro = tmp_path / "ro"
    ro.mkdir(mode=0o555)
    r = cli("run", FIG5, "--out", ro / "x")
    assert r.exit_code == 2 and "permission denied" in r.output


def test_a_non_utf8_scenario_is_an_error(tmp_path):
    p = tmp_path / "bad.toml"
    p.write_bytes(b'name = "\xff"\n')
    r = cli("check", p)
    assert r.exit_code == 2 and "not UTF-8" in r.output


def test_mujoco_with_an_off_centre_camera_is_accepted_by_check():
    # MuJoCo's cameras take any principal point (visform.sim.mujoco_plant.camera_xml; tests/test_camera_calibration.py
    # measures where MuJoCo draws the ball)
    s = scn.load(CASE1_50, ['measurement.source="mujoco"', "camera.cx=300.0", "camera.fy=600.0"])
    assert (s.formation.camera.cx, s.formation.camera.fy) == (300.0, 600.0)


@pytest.mark.parametrize("body, field", [
    ('runs = "4"', "runs"), ("seed = -1", "seed"), ("runs = 2.7", "runs"),
    ('[grid]\n"duration" = [1.0, inf]', "grid"), ('[random]\n"duration" = { uniform = [0.1] }', "random.duration"),
    ('[random]\n"robots[7].pose" = { perturb = [0.1, 0.1, 0.1] }', "random.robots[7].pose"),
    ('[random]\n"duration" = { normal = [1.0, nan] }', "random.duration.normal[1]"),
    ('[random]\n"robots[1].pose" = { perturb = [0.1] }', "random.robots[1].pose"),
])
def test_bad_sweep_files_name_the_key(tmp_path, body, field):
    p = tmp_path / "s.toml"
    p.write_text(f'name = "s"\nbase = "{CASE1_50}"\n{body}\n')
    r = cli("sweep", p, "--out", tmp_path / "o")
    assert r.exit_code == 2 and f"error in {p}: {field}" in r.output.replace("\n", ""), r.output
    assert not (tmp_path / "o").exists()


def test_negative_workers_are_refused(tmp_path):
    r = cli("sweep", _sweep(tmp_path), "--workers", -2, "--out", tmp_path / "o")
    assert r.exit_code == 2 and "--workers" in r.output and not (tmp_path / "o").exists()


# ---- 11: brackets survive -----------------------------------------------------------------------------------

def test_brackets_in_help_and_messages_are_printed(tmp_path):
    assert "[controller] transform" in " ".join(cli("run", "--help").output.split())
    p = tmp_path / "s.toml"
    d = tomllib.loads(CASE1_50.read_text())
    del d["robots"][0]["velocity"]
    import tomli_w

    p.write_text(tomli_w.dumps(d))
    r = subprocess.run([sys.executable, "-m", "visform.cli", "check", str(p)], capture_output=True, text=True)
    assert r.returncode == 2 and "[v, omega]" in r.stderr and "[[t, v, omega], ...]" in r.stderr, r.stderr


# ---- 12: messages that blame the right thing ----------------------------------------------------------------

def test_messages_name_the_field_once_and_suggest():
    assert refused(["camera.cx=nan"]).problems[0][0] == "camera.cx"
    assert refused(["camera.fx=inf"]).problems[0][0] == "camera.fx"
    e = refused(["controller.height_bounds=[1.0, 0.5]"])
    assert [f for f, _ in e.problems].count("controller.height_bounds") == 1
    assert "did you mean 'k1'?" in str(refused(["controller.k11=0.1"]))
    assert "did you mean 'R1'?" in str(refused(['robots[1].leader="R11"']))


def test_a_bad_set_names_the_option_not_the_file():
    r = cli("run", FIG5, "--set", "robots[9].pose=[0, 0, 0]")
    assert r.exit_code == 2 and "error in --set: robots[9].pose: no list item 9" in r.output
    assert "paper_fig5.toml" not in r.output


# ---- 13: no RuntimeWarning ---------------------------------------------------------------------------------

@pytest.mark.parametrize("override", ["robots[1].pose=[1e308, -1e308, 0.0]", "camera.fx=1e-300",
                                      "controller.rho_inf_px=1e308", "robots[1].desired_position=[1e-308, 0.0]"])
def test_extreme_numbers_are_checked_without_runtime_warnings(override):
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        try:
            scn.load(FIG5, [override])
        except scn.ScenarioError:
            pass


# ---- 14: what users expect ----------------------------------------------------------------------------------

def test_version_check_set_and_compare_transform(tmp_path):
    from importlib.metadata import version

    assert cli("--version").output.strip() == f"visform {version('visform')}"
    r = cli("check", CASE1_50, "--set", "sim.frame_rate_hz=30", "--full")
    assert r.exit_code == 0 and tomllib.loads(r.stdout)["sim"]["frame_rate_hz"] == 30.0
    r = cli("compare", CASE1_50, "--laws", "paper", "--transform", "centered", "--set", "duration=0.5",
            "--out", tmp_path / "c")
    assert r.exit_code == 0, r.output
    resolved = tomllib.loads((tmp_path / "c" / "paper" / "scenario.resolved.toml").read_text())
    assert resolved["robots"][1]["controller"]["transform"] == "centered"


def test_shipped_scenarios_by_name_list_and_copy(tmp_path, monkeypatch):
    from visform import sweep as sw

    monkeypatch.chdir(tmp_path)
    r = cli("check", "paper_fig5", "--full")
    assert r.exit_code == 0 and tomllib.loads(r.stdout)["name"] == "paper_fig5"
    listed = cli("list").output
    for p in (*(ROOT / "scenarios").glob("*.toml"), *(ROOT / "sweeps").glob("*.toml")):
        assert p.stem in listed
    r = cli("copy", "frame_rate", "mine")
    assert r.exit_code == 0, r.output
    assert sw.load_sweep(tmp_path / "mine" / "frame_rate.toml").total == 2400  # its base came along
    assert cli("copy", "frame_rate", "mine").exit_code == 2  # no silent overwrite
    r = cli("run", "paper_fig6")
    assert r.exit_code == 2 and "did you mean 'paper_fig5'?" in r.output


def test_dry_run_rerun_numeric_poses_and_engine_column(tmp_path):
    pq = pytest.importorskip("pyarrow.parquet")
    p = _sweep(tmp_path, runs=4, extra='"robots[1].pose" = { perturb = [0.02, 0.02, 0.02] }\n')
    r = cli("sweep", p, "--dry-run", "--out", tmp_path / "o")
    assert r.exit_code == 0 and "4 runs" in r.output and "estimated" in r.output
    assert not (tmp_path / "o").exists()
    assert cli("sweep", p, "--out", tmp_path / "o", "--workers", 1).exit_code == 0
    t = pq.read_table(tmp_path / "o" / "results.parquet")
    import pyarrow as pa

    assert t.schema.field("param.robots[1].pose").type == pa.list_(pa.float64())
    assert set(t.column("engine").to_pylist()) <= {"metrics", "recorded"}
    r = cli("sweep", tmp_path / "o", "--rerun", 2)
    assert r.exit_code == 0, r.output
    m = json.loads((tmp_path / "o" / "rerun-2" / "metrics.json").read_text())
    resolved = tomllib.loads((tmp_path / "o" / "rerun-2" / "scenario.resolved.toml").read_text())
    row = [x for x in t.to_pylist() if x["run"] == 2][0]
    assert resolved["robots"][1]["pose"] == pytest.approx(row["param.robots[1].pose"])
    assert m["duration"] == pytest.approx(0.3)


def test_make_demo_installs_the_core_only():
    text = (ROOT / "Makefile").read_text()
    demo = text.split("\ndemo:", 1)[1].split("\n\n", 1)[0]
    stamp = demo.split()[0]
    recipe = text.split(f"\n{stamp.replace('$(DEMO_STAMP)', '$(DEMO_STAMP)')}:", 1)[1].split("\n\n", 1)[0]
    assert "pip install" in recipe and "-e ." in recipe and "[" not in recipe.split("pip install", 1)[1]


# ---- 15: warnings, not silence ----------------------------------------------------------------------------------

def test_warnings_for_ignored_keys_long_latency_and_a_cut_disc():
    s = scn.load(FIG5, ["sim.frame_rate_hz=30", "measurement.noise_px=1.0"])
    assert {f for f, _ in scn.warnings(s)} == {"sim.frame_rate_hz", "measurement.noise_px"}
    s = scn.load(CASE1_50, ["sim.latency_frames=50", "duration=0.5"])
    assert [f for f, _ in scn.warnings(s)] == ["sim.latency_frames"]
    # a 0.3 m ball 0.9 m ahead is a disc of radius 616 * 0.3 / 0.9 = 205 px around the desired pixel:
    # it crosses the edge of a 640 x 480 image
    s = scn.load(CASE1_50, ['measurement.source="rendered"', "measurement.ball_radius=0.3"])
    assert [f for f, _ in scn.warnings(s)] == ["robots[1]"]
    assert scn.warnings(scn.load(CASE1_50, ['measurement.source="rendered"'])) == []
    r = cli("check", FIG5, "--set", "sim.frame_rate_hz=30")
    assert "warning: sim.frame_rate_hz" in r.output


def test_metrics_stay_finite_in_a_short_run(tmp_path):
    r = cli("run", CASE1_50, "--out", tmp_path / "o", "--set", "duration=0.5", "--no-figures")
    assert r.exit_code == 0
    m = json.loads((tmp_path / "o" / "metrics.json").read_text())
    for f in m["followers"].values():  # strict JSON writes a non-finite metric as null: none may be null here
        for k in ("max_funnel_ratio", "max_paper_funnel_ratio", "steady_state_error_px", "max_error_px",
                  "lambda_hat_final", "formation_error_final_m", "peak_abs_v", "peak_abs_omega"):
            assert isinstance(f[k], float) and math.isfinite(f[k]), (k, f[k])
