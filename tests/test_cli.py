"""The command line as a user runs it: files written, metrics present, bad input refused in one line."""

import csv
import json
import subprocess
import sys

import pytest
from typer.testing import CliRunner

from visform._compat import tomllib
from visform.cli import app

runner = CliRunner()


@pytest.fixture(scope="module")
def fig5_run(tmp_path_factory):
    from paths import ROOT

    out = tmp_path_factory.mktemp("run") / "fig5"
    result = runner.invoke(app, ["run", str(ROOT / "scenarios" / "paper_fig5.toml"), "--out", str(out)])
    assert result.exit_code == 0, result.output
    return out, result.output


def test_run_writes_the_run_directory(fig5_run):
    out, text = fig5_run
    names = sorted(p.name for p in out.iterdir())
    assert names == sorted([".visform", "metrics.json", "timeseries.csv", "scenario.resolved.toml",
                            "fig_trajectories.png", "fig_formation_error.png", "fig_lambda_hat.png",
                            "fig_image_errors.png", "fig_funnel_ratio.png", "fig_commands.png"])
    for p in out.glob("*.png"):
        assert p.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    assert str(out / "fig_trajectories.png") in text.replace("\n", "")


def test_metrics_json_has_the_documented_fields(fig5_run):
    out, _ = fig5_run
    m = json.loads((out / "metrics.json").read_text())
    assert m["scenario"] == "paper_fig5"
    assert set(m["followers"]) == {"R2", "R3", "R4", "R5"}
    for f in m["followers"].values():
        for key in ("fov_violated", "max_funnel_ratio", "steady_state_error_px", "settling_time_s",
                    "lambda_hat_final", "formation_error_final_m"):
            assert key in f
        assert f["fov_violated"] is False and f["max_funnel_ratio"] < 1


def test_timeseries_csv_has_a_row_per_output_sample_and_the_columns(fig5_run):
    out, _ = fig5_run
    with open(out / "timeseries.csv") as fh:
        rows = list(csv.reader(fh))
    header = rows[0]
    assert len(rows) - 1 == 1001  # 10 s at 100 Hz, both ends
    for col in ("t", "R2.x", "R2.y", "R2.theta", "R2.e_p", "R2.e_q", "R2.lower_p", "R2.upper_p", "R2.lower_q",
                "R2.upper_q", "R2.lambda_hat", "R2.v", "R2.omega"):
        assert col in header
    assert float(rows[-1][0]) == pytest.approx(10.0)


def test_resolved_scenario_reruns_to_the_same_numbers(fig5_run, tmp_path):
    out, _ = fig5_run
    resolved = out / "scenario.resolved.toml"
    tomllib.loads(resolved.read_text())
    result = runner.invoke(app, ["run", str(resolved), "--out", str(tmp_path), "--no-figures"])
    assert result.exit_code == 0, result.output
    assert (tmp_path / "timeseries.csv").read_bytes() == (out / "timeseries.csv").read_bytes()


def test_bad_scenario_exits_nonzero_with_one_line_naming_the_field(tmp_path):
    bad = tmp_path / "bad.toml"
    bad.write_text('name = "x"\nduration = 1.0\n[[robots]]\nname = "A"\nvelocity = [1.0, 0.0]\n'
                   '[[robots]]\nname = "B"\nleader = "C"\nheight = -0.27\ndesired_position = [0.8, 0.0]\n')
    proc = subprocess.run([sys.executable, "-m", "visform.cli", "run", str(bad), "--out", str(tmp_path / "o")],
                          capture_output=True, text=True)
    assert proc.returncode == 2
    lines = [ln for ln in proc.stderr.splitlines() if ln.strip()]
    assert len(lines) == 1 and "robots[1].leader: no robot named 'C'" in lines[0]
    assert not (tmp_path / "o").exists()


def test_help_explains_itself():
    r = runner.invoke(app, ["--help"])
    assert r.exit_code == 0 and "run" in r.output and "scenario" in r.output.lower()
    r = runner.invoke(app, ["run", "--help"])
    assert r.exit_code == 0 and "--out" in r.output


def test_interrupted_write_leaves_no_half_file(tmp_path, monkeypatch):
    from visform import files, results

    target = tmp_path / "metrics.json"
    target.write_text("old")

    def boom(*a, **k):
        raise KeyboardInterrupt

    monkeypatch.setattr(files.os, "replace", boom)
    with pytest.raises(KeyboardInterrupt):
        results.atomic_write(target, "new" * 1000)
    assert target.read_text() == "old"
    assert list(tmp_path.iterdir()) == [target]


def test_compare_runs_each_law_with_the_same_seed_and_writes_the_table(tmp_path):
    import csv as _csv

    from paths import ROOT

    out = tmp_path / "cmp"
    r = runner.invoke(app, ["compare", str(ROOT / "scenarios" / "paper_case1_50hz.toml"), "--laws", "paper,sampled,ibvs",
                            "--out", str(out), "--set", "duration=3.0"])
    assert r.exit_code == 0, r.output
    for law in ("paper", "sampled", "ibvs"):
        m = json.loads((out / law / "metrics.json").read_text())
        assert m["followers"]["follower"]["law"] == law
    rows = list(_csv.DictReader(open(out / "compare.csv")))
    assert [x["law"] for x in rows] == ["paper", "sampled", "ibvs"]
    for col in ("fov_violated", "max_funnel_ratio", "max_paper_funnel_ratio", "settling_time_s",
                "steady_state_error_px", "peak_abs_v", "peak_abs_omega", "saturated_fraction", "lost_frames"):
        assert col in rows[0]
    assert "| sampled | follower |" in (out / "compare.md").read_text()
    assert "sampled" in r.output and "funnel ratio" in r.output
    bad = runner.invoke(app, ["compare", str(ROOT / "scenarios" / "paper_case1_50hz.toml"), "--laws", "pid"])
    assert bad.exit_code == 2


def test_compare_all_in_continuous_time_runs_the_laws_with_a_continuous_form_and_names_the_others(
        tmp_path, scenarios_dir):
    # compare --laws all used to ask a continuous scenario for the certified law, which the checks refuse: both
    # read the law table now (control.records.LAW_INFO)
    from visform.control.records import law_names

    out = tmp_path / "all"
    r = runner.invoke(app, ["compare", str(scenarios_dir / "paper_case1.toml"), "--laws", "all", "--set",
                            "duration=0.5", "--out", str(out)])
    assert r.exit_code == 0, r.output
    assert sorted(p.name for p in out.iterdir() if p.is_dir()) == sorted(law_names(continuous=True))
    assert law_names(continuous=True) == ("paper", "ibvs", "cbf")
    for law in law_names(continuous=False):  # sampled, funnel_sd, certified: each named, with the reason
        assert f"--laws all leaves out {law}: '{law}' is a sampled-data law" in r.output
    help_text = runner.invoke(app, ["compare", "--help"]).output
    assert all(law in help_text for law in law_names())  # every law, certified included, from the table


def test_compare_in_continuous_time_runs_each_law_for_what_it_is(tmp_path):
    # issue 13, item 1: continuous mode used to run the paper's law under every label
    from paths import ROOT

    r = runner.invoke(app, ["compare", str(ROOT / "scenarios" / "paper_case1.toml"), "--set", "duration=3.0",
                            "--out", str(tmp_path / "c")])
    assert r.exit_code == 0, r.output
    got = {law: json.loads((tmp_path / "c" / law / "metrics.json").read_text())["followers"]["follower"]
           for law in ("paper", "ibvs")}
    assert got["paper"]["law"] == "paper" and got["ibvs"]["law"] == "ibvs"
    assert got["paper"]["peak_abs_v"] != got["ibvs"]["peak_abs_v"]
    assert not (tmp_path / "c" / "sampled").exists()  # the sampled law has no continuous form: not in the default
    r = runner.invoke(app, ["run", str(ROOT / "scenarios" / "paper_fig5.toml"), "--set", "limits.v_max=0.1",
                            "--set", "duration=1.0", "--no-figures", "--out", str(tmp_path / "r")])
    assert r.exit_code == 0, r.output
    m = json.loads((tmp_path / "r" / "metrics.json").read_text())["followers"]
    assert max(f["peak_abs_v"] for f in m.values()) <= 0.1 + 1e-12  # the limit holds in continuous time
