"""The certificate's soundness sweep (sweeps/certificate_soundness.toml) on a few dozen runs: the offline verdict
per follower run (certify = true), its summary, and the CLI's soundness.json (docs/certified.md, section 5)."""

import dataclasses
import json
import math

import numpy as np
import pytest

from visform._compat import tomllib

pq = pytest.importorskip("pyarrow.parquet", reason="the sweep extra (installed by make test)")

from typer.testing import CliRunner  # noqa: E402

from paths import ROOT  # noqa: E402
from visform import sweep as sw  # noqa: E402
from visform.cli import app  # noqa: E402
from visform.control.proof import certify  # noqa: E402

SHIPPED = ROOT / "sweeps" / "certificate_soundness.toml"
PROVED = ROOT / "sweeps" / "certificate_proved.toml"  # around a case the proof proves: both kinds of verdict


def small(tmp_path, runs=24, duration=4.0, certify=True, shipped=SHIPPED):
    """The shipped soundness sweep with fewer and shorter runs (the same draws otherwise), edited as TOML (a
    changed shipped file cannot silently leave 10,000 runs of 20 s here)."""
    import tomli_w

    d = tomllib.loads(shipped.read_text())
    d.update(runs=runs, chunk_size=12, certify=certify, base=str((shipped.parent / d["base"]).resolve()))
    d["random"]["duration"] = {"choice": [duration]}
    p = tmp_path / "soundness.toml"
    p.write_text(tomli_w.dumps(d))
    return p


def test_the_shipped_soundness_sweep_draws_inside_its_declared_bounds():
    spec = sw.load_sweep(SHIPPED)
    assert spec.certify and spec.total >= 10_000
    base = tomllib.loads(spec.base_text)
    hmin, hmax = base["controller"]["height_bounds"]
    assert base["controller"]["law"] == "certified"
    vmax = base["bounds"]["leader_speed"]
    for i in range(0, spec.total, 97):
        p, _ = sw.draw_run(spec, i, base)
        assert 10 <= p["sim.frame_rate_hz"] <= 100 and p["sim.latency_frames"] in (0, 1, 2)
        assert 0 <= p["measurement.noise_px"] <= 1
        assert hmin <= abs(p["robots[1].height"]) <= hmax
        v, _omega = p["robots[0].velocity"]
        assert 0 <= v <= vmax + 1e-12
    # without certify the manifest (and so the fingerprint of an existing sweep folder) is as before
    assert "certify" not in dataclasses.replace(spec, certify=False).manifest()
    assert spec.manifest()["certify"] is True


def test_soundness_columns_summary_and_cli(tmp_path):
    path = small(tmp_path, shipped=PROVED)
    out = tmp_path / "o"
    r = CliRunner().invoke(app, ["sweep", str(path), "--out", str(out), "--workers", "1"])
    assert r.exit_code == 0, r.output
    assert "offline proof:" in r.output
    t = pq.read_table(out / "results.parquet")
    for c in ("certified", "certify_fails_at_s", "certify_reason", "uncertified_frames", "inconsistent_frames",
              "unmeasured_frames", "certified_from_s"):
        assert c in t.column_names, c
    rows = [x for x in t.to_pylist() if x["status"] == "ok"]
    assert len(rows) >= 20
    for x in rows:  # no dropouts: the frames before the first measurement are the latency's, counted uncertified
        assert x["unmeasured_frames"] == x["param.sim.latency_frames"] <= x["uncertified_frames"]
    verdicts = [x["certified"] for x in rows]
    assert all(isinstance(v, bool) for v in verdicts)
    for x in rows:  # a verdict's reason and failure time only where it does not hold
        assert (x["certify_reason"] == "") == x["certified"]
        assert x["certify_fails_at_s"] is None or not x["certified"]
    # the column is the verdict of the run's own scenario (rerun through the sweep's run_scenario)
    spec = sw.load_sweep(path)
    for x in rows[:3]:
        s, _ = sw.run_scenario(spec, x["run"])
        assert certify(s, analyse=False)[0].holds == x["certified"]
    sound = json.loads((out / "soundness.json").read_text())
    from visform.files import json_dumps_strict

    assert sound == json.loads(json_dumps_strict(sw.soundness(out / "results.parquet")))  # NaN written as null
    n_cert = sum(verdicts)
    assert 0 < n_cert < len(rows)  # the premise: both kinds of verdict, so the counts below are not vacuous
    assert sound["certified"] == n_cert and sound["follower_runs"] == len(rows)
    assert sound["uncertified"] == len(rows) - n_cert
    assert math.isclose(sound["certified_fraction"], n_cert / len(rows))
    viol = [x["fov_violated"] or x["max_funnel_ratio"] >= 1 for x in rows]
    assert sound["violations_certified"] == sum(v and c for v, c in zip(viol, verdicts))
    assert sound["violations_certified"] == 0, [x for x, v, c in zip(rows, viol, verdicts) if v and c]
    z2 = 1.959964**2  # 0 of n: the 95 % Wilson upper bound is z^2 / (n + z^2)
    assert math.isclose(sound["violation_rate_certified_upper95"], z2 / (n_cert + z2), rel_tol=1e-12)
    # the online law's frames without a certificate from its first measurement on (the unmeasured ones before it
    # are the offline certificate's step 1)
    assert sound["certified_with_uncertified_frames"] == sum(
        c and x["uncertified_frames"] - x["unmeasured_frames"] > 0 for x, c in zip(rows, verdicts))
    summary = json.loads((out / "summary.json").read_text())
    assert {"certified_fraction", "violations_certified", "violation_rate_uncertified",
            "zero_uncertified_fraction"} <= set(summary[0])
    lat = [s for s in summary if s["parameter"] == "sim.latency_frames"]
    assert sorted(s["value"] for s in lat) == ["0", "1", "2"]
    assert sum(s["followers"] for s in lat) == len(rows)
    assert np.isclose(sum(s["certified_fraction"] * s["followers"] for s in lat), n_cert)
    assert "certified_fraction" in (out / "summary.md").read_text()


def test_warm_up_compiles_one_run_of_each_latency_before_the_pool(tmp_path):
    """Before the worker pool starts, the driver runs one (not refused) run of each latency the sweep draws, so
    that the workers only read numba's cache (concurrent compiles of different specializations corrupt it)."""
    from visform.sweep.backends import warm_up

    spec = sw.load_sweep(small(tmp_path, runs=24))
    base = tomllib.loads(spec.base_text)
    ran = warm_up(spec, list(range(len(spec.chunks()))))
    latencies = [sw.draw_run(spec, i, base)[0]["sim.latency_frames"] for i in ran]
    assert sorted(latencies) == [0, 1, 2]  # one compiled run per latency, none refused
    assert all(sw.run_chunk(spec, i, i + 1, parallel=False)["status"][0] == "ok" for i in ran)


def test_warm_up_compiles_one_run_of_each_latency_and_source_the_sweep_draws(tmp_path):
    # the source chooses the engine (rendered: the recording path), so its kernels too: one run per combination
    import tomli_w

    from visform.sweep.backends import warm_up

    d = tomllib.loads(small(tmp_path, runs=36, duration=1.0).read_text())
    d["random"]["measurement.source"] = {"choice": ["geometric", "rendered"]}
    (tmp_path / "two_sources.toml").write_text(tomli_w.dumps(d))
    spec = sw.load_sweep(tmp_path / "two_sources.toml")
    base = tomllib.loads(spec.base_text)
    combo = lambda i: (sw.draw_run(spec, i, base)[0]["sim.latency_frames"],  # noqa: E731
                       sw.draw_run(spec, i, base)[0]["measurement.source"])
    drawn = {combo(i) for i in range(spec.total)}
    assert len(drawn) == 6  # the premise: every latency with both sources
    ran = warm_up(spec, list(range(len(spec.chunks()))))
    assert sorted(combo(i) for i in ran) == sorted(drawn)


def test_soundness_needs_the_certified_column(tmp_path):
    res = sw.run_sweep(sw.load_sweep(small(tmp_path, runs=2, duration=1.0, certify=False)), tmp_path / "o",
                       workers=1)
    assert "certified" not in pq.read_schema(res).names
    with pytest.raises(ValueError, match="certify = true"):
        sw.soundness(res)


# ---- the compiled kernels' on-disk cache across processes (visform.jit._stable_record_mangling) --------------

MANGLE = """
import sys
import numba, numpy as np
from numba.core import itanium_mangler as im
import visform.jit  # noqa: F401
for k in range(int(sys.argv[1])):  # other record types first: numba's per-process type codes move
    numba.from_dtype(np.dtype([("x%d" % k, "f8")]))
from visform.control.records import state_dtype
print(" ".join(im.mangle_type_or_value(numba.from_dtype(state_dtype(L))) for L in (0, 1, 2)))
"""


def test_record_types_mangle_by_layout_in_every_process(tmp_path):
    """A kernel specialized on the state record of latency L has one symbol name in every process, and
    another than for any other latency: what keeps specializations compiled in different processes (sweep
    workers) apart when a later process loads them from the on-disk cache."""
    import os
    import subprocess
    import sys

    env = {**os.environ, "NUMBA_CACHE_DIR": str(tmp_path / "cache")}
    names = [subprocess.run([sys.executable, "-c", MANGLE, str(shift)], capture_output=True, text=True, env=env,
                            check=True).stdout.split() for shift in (0, 3)]
    assert names[0] == names[1]
    assert len(set(names[0])) == 3


SEQUENCE = """
import dataclasses, sys
from visform import sweep as sw
spec = dataclasses.replace(sw.load_sweep(sys.argv[1]), certify=False)
print(" ".join(repr(sw.run_chunk(spec, int(i), int(i) + 1, parallel=False)["max_funnel_ratio"][0]) for i in sys.argv[2:]))
"""


@pytest.mark.slow
def test_a_run_gives_the_same_numbers_whatever_ran_before_it_in_the_process(tmp_path):
    """Specializations for latencies 1, 2, 0 compiled in three processes (a fresh cache), then loaded together
    by a fourth: each run as in the process that compiled it (before the fix, run 251 of the soundness sweep gave
    a funnel ratio of 4.47 after run 250 instead of 0.398)."""
    import os
    import subprocess
    import sys

    from visform._compat import tomllib

    spec = sw.load_sweep(SHIPPED)
    base = tomllib.loads(spec.base_text)
    lat = {i: sw.draw_run(spec, i, base)[0]["sim.latency_frames"] for i in range(250, 262)}
    runs = [next(i for i in lat if lat[i] == L) for L in (1, 2, 0)]
    env = {**os.environ, "NUMBA_CACHE_DIR": str(tmp_path / "cache")}

    def ratios(*idx):
        out = subprocess.run([sys.executable, "-c", SEQUENCE, str(SHIPPED), *map(str, idx)], capture_output=True,
                             text=True, env=env, check=True).stdout.split()
        return [float(x) for x in out]

    alone = [ratios(i)[0] for i in runs]  # each compiles its latency's specialization
    assert ratios(runs[2], runs[1], runs[0], runs[1]) == [alone[2], alone[1], alone[0], alone[1]]


def test_the_summary_counts_the_certificate_over_the_certified_law_alone(tmp_path):
    # a grid of two laws with certify = true: the paper law's cells get no online certificate columns (its rows have
    # no uncertified frames to count: 'every frame certified' would be vacuous there) but the offline verdict's
    # fraction (the certified law's guarantee for each run's scenario, whatever law runs it); the certified law's
    # cells get all of them, and they equal the same counts taken by hand from results.parquet
    import tomli_w

    d = tomllib.loads(small(tmp_path, runs=6, duration=1.0).read_text())
    d["grid"] = {"controller.law": ["paper", "certified"]}
    (tmp_path / "two_laws.toml").write_text(tomli_w.dumps(d))
    spec = sw.load_sweep(tmp_path / "two_laws.toml")
    res = sw.run_sweep(spec, tmp_path / "o", workers=1)
    rows = [x for x in pq.read_table(res).to_pylist() if x["status"] == "ok"]
    assert {x["law"] for x in rows} == {"paper", "certified"}  # the law column, written in every sweep
    cells = {r["value"]: r for r in sw.summarize(res, spec) if r["parameter"] == "controller.law"}
    assert np.isnan(cells["paper"]["zero_uncertified_fraction"]) and np.isnan(cells["paper"]["violations_certified"])
    assert cells["paper"]["certified_fraction"] == pytest.approx(
        np.mean([x["certified"] for x in rows if x["law"] == "paper"]))
    mine = [x for x in rows if x["law"] == "certified"]
    c = cells["certified"]
    assert c["certified_fraction"] == pytest.approx(np.mean([x["certified"] for x in mine]))
    # every frame certified from the first measurement on (the latency's frames before it are unmeasured)
    assert c["zero_uncertified_fraction"] == pytest.approx(
        np.mean([x["uncertified_frames"] - x["unmeasured_frames"] == 0 for x in mine]))
    assert c["violations"] == sum(x["fov_violated"] or x["max_funnel_ratio"] >= 1 for x in mine)
