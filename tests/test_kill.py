"""Kill tests (issue 13, items 8 and 9): a killed ``visform run`` never leaves a folder a reader takes as
complete, and a killed sweep driver leaves no worker behind."""

import json
import os
import signal
import subprocess
import sys
import time

import numpy as np
import pytest

from paths import ROOT

FILES = {".visform", "metrics.json", "timeseries.csv", "scenario.resolved.toml", "fig_trajectories.png",
         "fig_formation_error.png", "fig_lambda_hat.png", "fig_image_errors.png", "fig_funnel_ratio.png",
         "fig_commands.png"}


def complete(out):
    """What a reader sees: no folder, or a whole one (every file, metrics.json readable)."""
    if not out.exists():
        return None
    names = {p.name for p in out.iterdir()}
    assert names == FILES, f"a partial folder at {out}: {sorted(names)}"
    return json.loads((out / "metrics.json").read_text())["scenario"]


def test_killing_visform_run_at_random_times_never_leaves_a_partial_folder(tmp_path):
    out = tmp_path / "o"
    cmd = [sys.executable, "-m", "visform.cli", "run", str(ROOT / "scenarios" / "paper_case1.toml"),
           "--out", str(out), "--set", "duration=2.0"]
    t0 = time.perf_counter()
    subprocess.run(cmd, check=True, capture_output=True)  # a complete folder to be replaced
    full = time.perf_counter() - t0
    assert complete(out) == "paper_case1"
    rng = np.random.default_rng(13)
    # the kill times spread over the whole run: start-up, simulation, figures, the final rename
    for k, sig in enumerate([signal.SIGTERM, signal.SIGKILL] * 3):
        if k == 4:  # the last two
            subprocess.run(["rm", "-rf", str(out)], check=True)  # and without an earlier folder
        proc = subprocess.Popen(cmd, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
        time.sleep(rng.uniform(0.3, 1.1) * full)
        proc.send_signal(sig)
        proc.wait(timeout=60)
        got = complete(out)
        assert got in (None, "paper_case1")
        if k < 4:
            assert got == "paper_case1", "the earlier complete folder must survive a killed rerun"
        leftovers = [p.name for p in tmp_path.iterdir() if p.name != "o"]
        if sig == signal.SIGTERM:
            # a SIGTERMed run leaves nothing of its own; a SIGKILLed one before it may have left its hidden
            # partial sibling, which only the next run that reaches the writing removes (a SIGTERM during
            # start-up ends the process before that)
            own = [p for p in leftovers if f".partial-{proc.pid}-" in p]
            assert own == [], f"SIGTERM cleans up: {leftovers}"
            assert all(p.startswith(".o.partial-") for p in leftovers), leftovers
    # a kill -9 leaves at most a hidden partial sibling; the next run into the folder removes it
    subprocess.run(cmd, check=True, capture_output=True)
    assert complete(out) == "paper_case1"
    assert [p.name for p in tmp_path.iterdir()] == ["o"]


def _children(pid):
    out = []
    for d in os.listdir("/proc"):
        if d.isdigit():
            try:
                with open(f"/proc/{d}/stat") as fh:
                    fields = fh.read().rsplit(")", 1)[1].split()
            except OSError:
                continue
            if int(fields[1]) == pid:
                out.append(int(d))
    return out


def _alive(pid):
    try:
        with open(f"/proc/{pid}/stat") as fh:
            return fh.read().rsplit(")", 1)[1].split()[0] != "Z"
    except OSError:
        return False


@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="reads /proc")
def test_kill_9_of_the_sweep_driver_leaves_no_worker(tmp_path):
    pytest.importorskip("pyarrow")
    p = tmp_path / "s.toml"
    p.write_text(f'name = "k"\nbase = "{ROOT / "scenarios" / "paper_case1_50hz.toml"}"\nruns = 40\nchunk_size = 1\n'
                 'engine = "numpy"\n[random]\n"duration" = { choice = [3.0] }\n')
    out = tmp_path / "o"
    proc = subprocess.Popen([sys.executable, "-m", "visform.cli", "sweep", str(p), "--out", str(out), "--workers", "2"],
                            stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    deadline = time.time() + 120
    while time.time() < deadline and not list((out / "parts").glob("part-*.parquet")):
        time.sleep(0.05)
    workers = _children(proc.pid)
    assert len(workers) >= 2, "the pool's workers are running"
    proc.kill()
    proc.wait()
    deadline = time.time() + 5
    while time.time() < deadline and any(_alive(w) for w in workers):
        time.sleep(0.1)
    alive = [w for w in workers if _alive(w)]
    for w in alive:  # do not leave them running whatever the verdict
        os.kill(w, signal.SIGKILL)
    assert alive == [], "workers outlived their driver"
