"""`visform compare`'s recommendation, the chatter metric and the split sweep headline (issue 23).

The chatter is checked against a count made here on the recorded commands (SimulationResult's v, omega at an output
rate equal to the frame rate: sample k + 1 holds frame k's command); the recommendation on scenarios whose answer is
known by construction (the paper's law leaves its funnel at 50 Hz where the sampled law stays inside; the certified
law runs the sampled law's commands with a certificate on all but its first frames) and against its rule on random
tables; the sweep's headline and certified fraction against counts taken by hand from results.parquet.
"""

import csv
import math

import numpy as np
import pytest
from typer.testing import CliRunner

from paths import SCENARIOS
from visform import scenario as scn
from visform.cli import app
from visform.report import FORMATION_TIE_M, recommend, standing
from visform.sim import simulate

runner = CliRunner()


def chatter_by_hand(res, j: int, a_max: float, alpha_max: float) -> tuple[float, float, float]:
    """Rate-limited fraction and RMS dv, domega per frame of follower j from its recorded commands (output rate =
    frame rate): frame k's command is the sample at t = (k + 1) T; the first frame's change is from rest."""
    n, T = res.info["frames"], 1.0 / res.info["frame_rate_hz"]
    f = res.formation.followers[j]
    v, w = res.v[1:n + 1, f], res.omega[1:n + 1, f]
    assert len(v) == n
    dv, dw = np.diff(v, prepend=0.0), np.diff(w, prepend=0.0)
    at = (np.abs(dv) >= a_max * T * (1 - 1e-9)) | (np.abs(dw) >= alpha_max * T * (1 - 1e-9))
    return float(at.mean()), float(np.sqrt(np.mean(dv ** 2))), float(np.sqrt(np.mean(dw ** 2)))


def test_chatter_equals_a_count_on_the_recorded_commands():
    seed = int(np.random.SeedSequence().entropy % 2**32)
    rng = np.random.default_rng(seed)
    hit = []
    for case in range(4):
        fr = float(rng.choice([30.0, 40.0, 50.0]))
        a_max, alpha_max = float(rng.uniform(0.3, 3.0)), float(rng.uniform(0.5, 8.0))
        limits = [f"limits.a_max={a_max}"] + ([f"limits.alpha_max={alpha_max}"] if case % 2 else [])
        sets = ["duration=2.0", f"sim.frame_rate_hz={fr}", f"sim.output_rate_hz={fr}",
                f"sim.latency_frames={int(rng.integers(0, 3))}", f"measurement.noise_px={rng.uniform(0, 1.5)}",
                f"sim.seed={int(rng.integers(1 << 30))}", *limits]
        res = simulate(scn.load(SCENARIOS / "paper_fig5_50hz.toml", sets))
        for j, (name, m) in enumerate(res.metrics()["followers"].items()):
            frac, rv, rw = chatter_by_hand(res, j, a_max, alpha_max if case % 2 else math.inf)
            where = f"seed {seed}, case {case}, {name}: {sets}"
            assert m["rate_limited_fraction"] == frac, where  # whole frames: exact
            assert m["rms_dv_per_frame"] == pytest.approx(rv, rel=1e-12, abs=1e-15), where
            assert m["rms_domega_per_frame"] == pytest.approx(rw, rel=1e-12, abs=1e-15), where
            hit.append(frac)
    assert 0 < max(hit) and min(hit) < 1  # the limits were reached, and not in every frame


def test_chatter_is_per_frame_whatever_the_output_rate_and_none_without_rate_limits():
    sets = ["duration=2.0", "limits.a_max=1.0", "measurement.noise_px=0.5"]
    at_frames = simulate(scn.load(SCENARIOS / "paper_case1_50hz.toml", [*sets, "sim.output_rate_hz=50"]))
    other = simulate(scn.load(SCENARIOS / "paper_case1_50hz.toml", [*sets, "sim.output_rate_hz=37"]))
    a, b = at_frames.metrics()["followers"]["follower"], other.metrics()["followers"]["follower"]
    assert a["rate_limited_fraction"] > 0.05
    for k in ("rate_limited_fraction", "rms_dv_per_frame", "rms_domega_per_frame"):
        assert b[k] == pytest.approx(a[k], rel=1e-9), k
    free = simulate(scn.load(SCENARIOS / "paper_case1_50hz.toml", ["duration=2.0"])).metrics()["followers"]
    assert free["follower"]["rate_limited_fraction"] is None  # no rate limit declared
    assert free["follower"]["rms_dv_per_frame"] > 0


def compare(tmp_path, scenario, laws, *sets):
    out = tmp_path / "cmp"
    args = ["compare", str(scenario), "--laws", laws, "--out", str(out)]
    r = runner.invoke(app, args + [x for s in sets for x in ("--set", s)])
    assert r.exit_code == 0, r.output
    return r.output, list(csv.DictReader(open(out / "compare.csv"))), (out / "compare.md").read_text()


def test_compare_recommends_the_sampled_law_where_the_paper_law_leaves_its_funnel(tmp_path):
    # paper_case1_50hz: the paper's law leaves its funnel at t = 15.9 s with the ball in view (docs/sampled.md,
    # section 4: ratio 2.84), the sampled law stays inside (0.415): inside the funnel decides
    text, rows, md = compare(tmp_path, SCENARIOS / "paper_case1_50hz.toml", "paper,sampled")
    by = {r["law"]: r for r in rows}
    assert float(by["paper"]["max_funnel_ratio"]) >= 1 and by["paper"]["fov_violated"] == "False"
    assert float(by["sampled"]["max_funnel_ratio"]) < 1
    for col in ("uncertified_frames", "formation_error_final_m", "rate_limited_fraction", "rms_dv_per_frame",
                "rms_domega_per_frame", "saturated_fraction"):
        assert col in rows[0], col
    assert by["paper"]["uncertified_frames"] == "" and by["paper"]["frames"] == "1500"  # no certificate: all
    line = "recommended for this scenario: sampled (decided by inside the funnel"
    assert line in " ".join(text.split()) and line in md
    assert recommend(rows[::-1]).law == "sampled"  # the order of the laws does not matter


def test_compare_recommends_the_certified_law_where_both_stay_inside(tmp_path):
    # the certified law sends the sampled law's commands with a certificate from its first measurement on: the same
    # run (same ratios and formation error), fewer uncertified frames than the sampled law's all
    text, rows, md = compare(tmp_path, SCENARIOS / "certificate_proved.toml", "sampled,certified", "duration=4.0")
    by = {r["law"]: r for r in rows}
    assert by["sampled"]["max_funnel_ratio"] == by["certified"]["max_funnel_ratio"]
    assert 0 < int(by["certified"]["uncertified_frames"]) < int(by["certified"]["frames"]) == 200
    assert "decided by certified" in md and "| no cert. |" in md
    assert "recommended for this scenario: certified" in " ".join(text.split())


def random_rows(rng, laws):
    """A comparison's rows (compare.csv's strings) with ties on purpose: few distinct values per column."""
    rows = []
    for law in laws:
        for f in range(int(rng.integers(1, 4))):
            lost = rng.random() < 0.2
            rows.append({
                "law": law, "follower": f"F{f}", "frames": "500",
                "fov_violated": str(bool(lost)),
                "max_funnel_ratio": str(rng.choice([0.3, 0.9, 1.2, 4.0])),
                "wrong_target_frames": str(int(rng.random() < 0.1) * 7),
                "uncertified_frames": str(int(rng.choice([0, 3, 40]))) if law == "certified" else "",
                "formation_error_final_m": "" if lost else str(rng.choice([0.001, 0.004, 0.02, 0.3])),
                "rate_limited_fraction": str(rng.choice([0.0, 0.1, 0.5])),
                "rms_dv_per_frame": str(rng.choice([0.01, 0.02])), "rms_domega_per_frame": str(rng.choice([0.1, 0.2])),
            })
    return rows


def test_the_recommendation_follows_its_rule_on_random_tables():
    # the rule's four steps as properties of the chosen law, on 2000 random tables with many ties
    seed = int(np.random.SeedSequence().entropy % 2**32)
    rng = np.random.default_rng(seed)
    names = ["paper", "sampled", "ibvs", "certified", "cbf"]
    for trial in range(2000):
        laws = list(rng.permutation(names)[: int(rng.integers(1, 6))])
        rows = random_rows(rng, laws)
        rec = recommend(rows)
        st = {law: standing(law, [r for r in rows if r["law"] == law]) for law in laws}
        where = f"seed {seed}, trial {trial}: {rows}"
        for law, s in st.items():  # the standing read by hand
            mine = [r for r in rows if r["law"] == law]
            assert s.inside == all(r["fov_violated"] == "False" and float(r["max_funnel_ratio"]) < 1
                                   and r["wrong_target_frames"] == "0" for r in mine), where
            assert s.uncertified == (sum(int(r["uncertified_frames"]) for r in mine) if law == "certified"
                                     else 500 * len(mine)), where
            ferr = [float(r["formation_error_final_m"]) if r["formation_error_final_m"] else np.inf for r in mine]
            assert s.formation_error_m == max(ferr), where  # the worst follower's; a lost ball: inf
            assert s.chatter == tuple(max(float(r[k]) for r in mine) for k in (
                "rate_limited_fraction", "rms_dv_per_frame", "rms_domega_per_frame")), where
        pool = [x for x in laws if st[x].inside] or laws
        assert rec.law in pool, where
        pool = [x for x in pool if st[x].uncertified == min(st[y].uncertified for y in pool)]
        assert rec.law in pool, where
        best = min(st[x].formation_error_m for x in pool)
        pool = [x for x in pool if st[x].formation_error_m <= best + FORMATION_TIE_M]
        assert rec.law in pool, where
        assert all(st[rec.law].chatter <= st[x].chatter for x in pool), where
        smooth = [x for x in pool if st[x].chatter == st[rec.law].chatter]
        assert rec.law == smooth[0], where  # a full tie: the first listed


SWEEP = """
name = "headline"
base = "{base}"
runs = {runs}
seed = 2
chunk_size = 8
certify = true

[grid]
{grid}

[random]
"robots[1].pose" = {{ perturb = [0.05, 0.05, 0.02] }}
"""


def sweep(tmp_path, name, base, runs, grid):
    path = tmp_path / f"{name}.toml"
    path.write_text(SWEEP.format(base=base, runs=runs, grid=grid))
    out = tmp_path / name
    r = runner.invoke(app, ["sweep", str(path), "--out", str(out), "--workers", "1"])
    assert r.exit_code == 0, r.output
    pq = pytest.importorskip("pyarrow.parquet", reason="the sweep extra (installed by make test)")
    rows = [x for x in pq.read_table(out / "results.parquet").to_pylist() if x["status"] == "ok"]
    return path, out, " ".join(r.output.split()), rows


def test_a_sweep_headline_splits_lost_ball_from_left_funnel(tmp_path):
    # paper_case1_50hz for two laws: the paper's leaves its funnel with the ball kept (at 15.9 s from its own start,
    # docs/sampled.md section 4), the sampled law stays inside; the headline says which is which
    pytest.importorskip("pyarrow.parquet", reason="the sweep extra (installed by make test)")
    from visform import sweep as sw

    path, out, text, rows = sweep(tmp_path, "split", SCENARIOS / "paper_case1_50hz.toml", 3,
                                  '"controller.law" = ["paper", "sampled"]')
    n = len(rows)
    lost = sum(x["fov_violated"] for x in rows)
    left = sum((not x["fov_violated"]) and x["max_funnel_ratio"] >= 1 for x in rows)
    paper = [x for x in rows if x["law"] == "paper"]
    assert lost == 0 and left == len(paper) >= 2  # by construction: every paper run left, none lost the ball
    errs = [x["formation_error_final_m"] for x in rows]
    assert max(errs) < 0.1  # and every run ends near its formation: a violation is not a failure to get there
    h = sw.headline(out / "results.parquet")
    assert (h["fov_lost"], h["funnel_left"], h["inside"], h["follower_runs"]) == (lost, left, n - left, n)
    assert h["formation_error_m_max"] == max(errs) and h["formation_error_m_median"] == np.median(errs)
    pct = lambda k: f"{100 * k / n:.3g} %"  # noqa: E731
    words = (f"{n} follower runs: lost the ball in 0 (0 %), left the funnel with the ball kept in {left} ({pct(left)}), "
             f"inside the funnel in {n - left} ({pct(n - left)}); final formation error median {np.median(errs):.3g} m")
    assert words in text and words in (out / "summary.md").read_text()
    cells = {c["value"]: c for c in sw.summarize(out / "results.parquet", sw.load_sweep(path))
             if c["parameter"] == "controller.law"}
    for law, c in cells.items():
        mine = [x for x in rows if x["law"] == law]
        assert c["fov_lost_rate"] + c["funnel_left_rate"] == c["violation_rate"]
        assert c["funnel_left"] == sum(x["max_funnel_ratio"] >= 1 for x in mine)
        assert c["formation_error_m_median"] == np.median([x["formation_error_final_m"] for x in mine])
    assert {c["funnel_left_rate"] for c in cells.values()} == {0.0, 1.0}


def test_a_certify_sweep_of_another_law_has_its_certified_fractions(tmp_path):
    # certificate_proved with the sampled law at 30 and 50 Hz: the certified law does not run, yet every follower run
    # carries the certificate's verdict for its scenario (holds at 50 Hz, not at 30 Hz): the cells' fractions are the
    # verdicts' means (they were NaN in every row: counted over the certified law's rows alone)
    from visform import sweep as sw

    path, out, text, rows = sweep(tmp_path, "cert", SCENARIOS / "certificate_proved.toml", 2,
                                  '"controller.law" = ["sampled"]\n"sim.frame_rate_hz" = [30.0, 50.0]\n'
                                  '"duration" = [2.0]')
    cells = [c for c in sw.summarize(out / "results.parquet", sw.load_sweep(path))
             if c["parameter"] == "sim.frame_rate_hz"]
    assert len(cells) == 2
    for c in cells:
        mine = [x for x in rows if x["param.sim.frame_rate_hz"] == float(c["value"])]
        assert c["certified_fraction"] == pytest.approx(np.mean([x["certified"] for x in mine]))
    assert {c["certified_fraction"] for c in cells} == {0.0, 1.0}  # both verdicts, by the rate
    assert "the certified law did not run" in text and "holds for 2 of 4 follower runs" in text


def test_compare_help_lists_every_law_certified_included():
    from visform.control.laws import law_names

    text = " ".join(runner.invoke(app, ["compare", "--help"]).output.split())
    assert all(law in text for law in law_names()) and "certified (with its uncertified frames)" in text


def test_commands_given_from_outside_count_the_same_chatter_as_the_laws_own():
    # the ROS simulator holds commands from outside (FrameLoop.commanded): given the commands a run's own controllers
    # sent, frame by frame, its chatter counts equal that run's
    from visform.sim import engine
    from visform.sim.scenarios import frame_loop

    s = scn.load(SCENARIOS / "paper_fig5_50hz.toml", ["duration=1.0", "limits.a_max=1.5", "limits.alpha_max=4.0"])
    own, outside = frame_loop(s), frame_loop(s)
    while not own.done:
        cmd = own.control(own.measure()).copy()
        own.hold(cmd)
        outside.hold(outside.commanded(cmd))
    cols = [engine.C_RATE_LIMITED, engine.C_DV2, engine.C_DW2]
    a, b = own.recording().counts[:, cols], outside.recording().counts[:, cols]
    np.testing.assert_array_equal(a, b)
    assert a[:, 0].min() > 0  # the limits were reached
