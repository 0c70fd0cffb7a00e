"""`visform report` for a run, a comparison and a sweep, rendered in headless Chromium with no network.

Each page must show no console error, fetch no resource (figures and videos are data URIs),
have a row for every follower, and not be blank. On CI (``CI=true``) Chromium must be there:
the test fails instead of skipping.
"""

import json
import os
import re
import shlex
from pathlib import Path

import numpy as np
import pytest
from typer.testing import CliRunner

from browser import can_unshare, chromium, render
from paths import ROOT
from visform import report as rp
from visform._compat import tomllib
from visform.cli import app
from visform.sweep.summary import wilson_interval

runner = CliRunner()
FIG8 = ROOT / "scenarios" / "figure_eight_tree.toml"
FOLLOWERS8 = ["R2", "R3", "R4", "R5", "R6", "R7", "R8"]


def need_chromium():
    if chromium() is None:
        if os.environ.get("CI") == "true":
            pytest.fail("chromium is not installed: .ci/run installs Debian's chromium before `make test`")
        pytest.skip("chromium is not installed (apt-get install -y chromium)")


def invoke(args):
    result = runner.invoke(app, [str(a) for a in args])
    assert result.exit_code == 0, result.output
    return result.output


@pytest.fixture(scope="module")
def run_dir(tmp_path_factory):
    """The figure-eight tree run with its report, and a short camera video beside it."""
    from visform.vision.video import write_mp4

    out = tmp_path_factory.mktemp("report") / "fig8"
    invoke(["run", FIG8, "--out", out])
    frames = [np.full((48, 64, 3), 40 * k % 255, np.uint8) for k in range(8)]
    write_mp4(out / "camera_R2.mp4", frames, fps=8)
    invoke(["report", out])
    return out


@pytest.fixture(scope="module")
def compare_dir(tmp_path_factory):
    out = tmp_path_factory.mktemp("report") / "fig5-compare"
    invoke(["compare", ROOT / "scenarios" / "paper_fig5_30hz.toml", "--laws", "sampled,ibvs", "--out", out, "--report"])
    return out


@pytest.fixture(scope="module")
def sweep_dir(tmp_path_factory):
    d = tmp_path_factory.mktemp("report")
    sweep = d / "tiny.toml"
    sweep.write_text(f"""name = "tiny"
base = "{(ROOT / 'scenarios' / 'paper_fig5_30hz.toml').as_posix()}"
runs = 6
seed = 0
chunk_size = 6
engine = "numpy"
[grid]
"controller.law" = ["paper", "sampled"]
[random]
"robots[1].pose" = {{ perturb = [0.05, 0.05, 0.05] }}
"robots[2].height" = {{ uniform = [-0.3, -0.24] }}
""")
    out = d / "tiny-sweep"
    invoke(["sweep", sweep, "--out", out, "--workers", "1", "--report"])
    return out, sweep


# ---- the page, statically ---------------------------------------------------------------
URL = re.compile(r"""(?:src|href|action|poster)\s*=\s*["']?\s*(?:https?:)?//""", re.I)


@pytest.mark.parametrize("which", ["run", "compare", "sweep"])
def test_report_is_self_contained(which, run_dir, compare_dir, sweep_dir):
    folder = {"run": run_dir, "compare": compare_dir, "sweep": sweep_dir[0]}[which]
    text = (folder / "report.html").read_text()
    assert not URL.search(text), "the page names a network resource"
    assert "url(" not in text and "@import" not in text
    srcs = re.findall(r'\ssrc="([^"]{0,30})', text)
    assert srcs and all(s.startswith("data:") for s in srcs), srcs[:5]


def test_run_report_embeds_every_figure_the_video_and_the_scenario(run_dir):
    text = (run_dir / "report.html").read_text()
    for png in run_dir.glob("fig_*.png"):
        assert f'alt="{png.stem}"' in text
    assert text.count("data:video/mp4;base64,") == 1
    assert "<details><summary>Scenario (scenario.resolved.toml)</summary>" in text
    # the scenario is shown whole (escaped), collapsed
    import html

    assert html.escape((run_dir / "scenario.resolved.toml").read_text()) in text


def test_run_report_verdicts_follow_the_metrics(run_dir):
    """Each follower's row class is the verdict the metrics give: ratio >= 1 out of the funnel, FOV lost or a formation
    check finds infeasible (R8's leader R4 turns tighter than R8's 1 m, docs/report.md) red, else ok."""
    m = json.loads((run_dir / "metrics.json").read_text())["followers"]
    text = (run_dir / "report.html").read_text()
    rows = {f: c for c, f in re.findall(r'<tr class="(\w+)" data-follower="(\w+)"', text)}
    assert sorted(rows) == sorted(m)
    bad = rp.infeasible_followers(run_dir)
    assert list(bad) == ["R8"]
    for name, fm in m.items():
        want = ("fov" if fm["fov_violated"] or name in bad
                else ("funnel" if fm["max_funnel_ratio"] >= 1 else "ok"))
        assert rows[name] == want
    assert "funnel" in rows.values(), "the figure-eight case has a follower that leaves its funnel"


# ---- the page, in a browser -------------------------------------------------------------
def _not_blank(png: Path):
    import matplotlib.image as mpimg

    img = mpimg.imread(png)[..., :3]
    ink = (img.min(axis=-1) < 0.9).mean()  # fraction of pixels that are not (near) white
    colours = len(np.unique((img.reshape(-1, 3) * 255).astype(np.uint8), axis=0))
    return ink, colours, float(img.std())


@pytest.mark.parametrize("which", ["run", "compare", "sweep"])
def test_report_renders_in_chromium(which, run_dir, compare_dir, sweep_dir, tmp_path):
    need_chromium()
    if os.environ.get("CI") == "true":
        assert can_unshare(), "CI runs as root: unshare -n must work"
    folder = {"run": run_dir, "compare": compare_dir, "sweep": sweep_dir[0]}[which]
    if which == "run":
        followers = FOLLOWERS8
    else:
        followers = ["R2", "R3", "R4", "R5"]
    shot = tmp_path / f"{which}.png"
    r = render(folder / "report.html", shot)
    assert r.console == [], r.console
    assert r.resources == [], r.resources
    for name in followers:
        assert re.search(rf'<tr class="\w+" data-follower="{name}">', r.dom), name
    ink, colours, std = _not_blank(shot)
    assert ink > 0.05 and colours > 50 and std > 0.05, (ink, colours, std)


def test_the_browser_check_sees_errors_and_fetches(tmp_path):
    """The harness itself: a page with an uncaught error and a remote image is caught on both counts."""
    need_chromium()
    page = tmp_path / "bad.html"
    page.write_text('<!DOCTYPE html><html><head></head><body><h1>bad</h1>'
                    '<img src="http://192.0.2.1/x.png"><script>throw new Error("deliberate")</script></body></html>')
    r = render(page, tmp_path / "bad.png")
    assert any("deliberate" in c for c in r.console)
    assert r.resources == ["http://192.0.2.1/x.png"]
    ink, _, _ = _not_blank(tmp_path / "bad.png")
    assert ink < 0.05  # an almost empty page reads as blank


# ---- the sweep page's content -----------------------------------------------------------
def test_wilson_interval_against_published_values():
    # Wilson (1927) / Newcombe (1998), 95 %: 0/10 -> [0, 0.2775], 5/10 -> [0.2366, 0.7634], 81/263 -> [0.2553, 0.3662]
    assert wilson_interval(0, 10) == pytest.approx((0.0, 0.2775), abs=1e-4)
    assert wilson_interval(5, 10) == pytest.approx((0.2366, 0.7634), abs=1e-4)
    assert wilson_interval(81, 263) == pytest.approx((0.2553, 0.3662), abs=1e-4)
    assert all(np.isnan(wilson_interval(0, 0)))


def test_sweep_report_reruns_reproduce_the_drawn_parameters(sweep_dir):
    """Each worst run's `visform run BASE --set ...` loads a scenario with that run's parameters from the Parquet."""
    import pyarrow.parquet as pq

    from visform import scenario as scn

    folder, sweep = sweep_dir
    text = (folder / "report.html").read_text()
    import html

    cmds = [html.unescape(c) for c in re.findall(r"<code>(visform run [^<]*)</code>", text)]
    assert 1 <= len(cmds) <= rp.WORST_RUNS
    rows = re.findall(r'<tr class="\w+" data-follower="\w+"><td class="l">(\d+)</td><td class="l">(\d+)</td>', text)
    table = pq.read_table(folder / "results.parquet").to_pylist()
    assert len(rows) == len(cmds)
    for (run, row), cmd in zip(rows, cmds):
        args = shlex.split(cmd)
        assert args[:2] == ["visform", "run"] and Path(args[2]) == ROOT / "scenarios" / "paper_fig5_30hz.toml"
        sets = [a for k, a in zip(args, args[1:]) if k == "--set"]
        rec = table[int(row)]
        assert rec["run"] == int(run)
        s = scn.load(args[2], sets)
        d = s.spec.model_dump(mode="json")
        for key, value in rec.items():
            if key.startswith("param."):
                got = scn.get_key(d, key[len("param."):])
                want = json.loads(value) if isinstance(value, str) and value.startswith("[") else value
                assert got == pytest.approx(want) if not isinstance(want, str) else got == want, key
        assert f"visform sweep {folder} --rerun {row}" in html.unescape(text)


def test_sweep_report_has_a_violation_plot_per_swept_key(sweep_dir):
    folder, _ = sweep_dir
    summary = json.loads((folder / "summary.json").read_text())
    keys = set(r["parameter"] for r in summary)
    text = (folder / "report.html").read_text()
    for k in keys:
        assert f'alt="violation rate against {k}"' in text


def test_sweep_report_without_the_sweep_file_says_what_base_is(sweep_dir, tmp_path):
    folder, _ = sweep_dir
    out = tmp_path / "r.html"
    invoke(["report", folder, "--out", out])
    text = out.read_text()
    assert "visform run BASE.toml --set" in text and "pass <code>--sweep FILE</code>" in text


def test_report_of_a_folder_that_is_none_of_the_three(tmp_path):
    result = runner.invoke(app, ["report", str(tmp_path)])
    assert result.exit_code == 2
    assert "neither a run (metrics.json)" in result.output


def test_verdicts():
    assert rp.verdict(True, 0.5)[0] == "fov"
    assert rp.verdict(False, 1.0)[0] == "funnel"
    assert rp.verdict("False", "0.999")[0] == "ok"
    assert rp.verdict(None, None)[0] == "refused"


def test_resolved_scenario_in_the_report_parses(run_dir):
    import html

    text = (run_dir / "report.html").read_text()
    m = re.search(r"<summary>Scenario \(scenario.resolved.toml\)</summary><pre>(.*?)</pre>", text, re.S)
    assert tomllib.loads(html.unescape(m.group(1)))["name"] == "figure_eight_tree"
