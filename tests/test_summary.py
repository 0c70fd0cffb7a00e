"""`visform check`: a summary by default (under 60 lines for a 40 s scenario with a velocity table), --full the rest."""

from typer.testing import CliRunner

from paths import ROOT
from visform._compat import tomllib
from visform.cli import app

runner = CliRunner()
FIG8 = ROOT / "scenarios" / "figure_eight_tree.toml"


def check(*args):
    r = runner.invoke(app, ["check", *map(str, args)])
    assert r.exit_code == 0, r.output
    return r.stdout  # the warnings go to stderr (and into the summary's own list)


def test_the_figure_eight_tree_is_a_40_s_scenario_with_a_velocity_table():
    d = tomllib.loads(FIG8.read_text())
    assert d["duration"] == 40.0
    followers = [r for r in d["robots"] if "leader" in r]
    assert len(followers) == 7
    table = d["robots"][0]["velocity"]
    assert len(table) > 50 and table[0][0] == 0
    by = {r["name"]: r.get("leader") for r in d["robots"]}

    def depth(n):
        return 0 if by[n] is None else 1 + depth(by[n])

    assert max(depth(n) for n in by) == 3
    assert d["camera"]["width"] == 1280 and d["camera"]["height"] == 720
    assert (d["camera"]["cx"], d["camera"]["cy"]) != (640, 360)
    assert d["sim"]["frame_rate_hz"] == 30 and d["sim"]["latency_frames"] == 1
    assert d["measurement"]["noise_px"] == 0.5 and d["controller"]["law"] == "sampled"
    assert (d["limits"]["v_max"], d["limits"]["omega_max"]) == (1.5, 2.0)


def test_check_prints_a_summary_under_60_lines():
    text = check(FIG8)
    lines = text.splitlines()
    assert len(lines) < 60
    full = check(FIG8, "--full")
    assert len(full.splitlines()) > 100  # the velocity table, one item per line: what the summary leaves out
    assert tomllib.loads(full)["name"] == "figure_eight_tree"
    assert "frame period 33.3 ms" in text and "certificate" in text
    # the tree, drawn: R8 under R4 under R2 under R1
    tree = [ln for ln in lines if ln.strip().startswith(("R", "├", "└", "│"))]
    assert any(ln.lstrip().startswith("R1") for ln in tree)
    assert any("└─ R8" in ln and ln.index("R8") > 8 for ln in tree)


def _row(text, name):
    return next(ln for ln in text.splitlines() if ln.startswith(f"{name} "))


def test_desired_pixel_and_funnels_from_the_file():
    """Independently of the code: m* = cx + fx * (-y/x), n* = cy + fy * h/x from desired_position = (x, y);
    the funnel at t = 0 spans the image, [-m*, W - m*] and [-n*, H - n*], except on q's side towards the
    horizon n = cy, which the horizon-safe funnel bounds by |n* - cy| (docs/errata.md, 7); the sampled law's
    funnel ends at +-rho_inf_px."""
    d = tomllib.loads(FIG8.read_text())
    cam = d["camera"]
    text = check(FIG8)
    for r in d["robots"]:
        if "leader" not in r:
            continue
        x, y = r["desired_position"]
        m = cam["cx"] + cam["fx"] * (-y / x)
        n = cam["cy"] + cam["fy"] * r["height"] / x
        row = _row(text, r["name"])
        assert f"({m:.1f}, {n:.1f})" in row
        lo, hi = -n, cam["height"] - n
        if r["height"] < 0:  # the ball above the camera: the horizon lies below it in the image
            hi = min(hi, cam["cy"] - n)
        else:
            lo = max(lo, cam["cy"] - n)
        assert f"[{-m:.0f}, {cam['width'] - m:.0f}] | [{lo:.0f}, {hi:.0f}]" in row
        assert "[-5.00, 5.00] | [-5.00, 5.00]" in row


def test_paper_funnel_ends_at_c_rho_inf_over_max_c():
    """Fig. 5's R2 (paper law): (p*, q*) px = (474, 32.1) in 640x480, rho_inf 5 px; (17) ends at C rho_inf / max C
    per side: m in [-5, 5 * 166/474], n in [-5 * 32.1/447.9, 5]."""
    text = check(ROOT / "scenarios" / "paper_fig5.toml")
    row = _row(text, "R2")
    m, n = 320 + 616 * 0.25, 240 - 616 * 0.27 / 0.8
    assert f"[-5.00, {5 * (640 - m) / m:.2f}] | [-{5 * n / (480 - n):.2f}, 5.00]" in row


def test_warnings():
    text = check(ROOT / "scenarios" / "paper_fig5_30hz.toml", "--set", "controller.law=paper", "--set",
                 "limits.v_max=0.5")
    assert "law 'paper' (a continuous-time design) at 30 Hz" in text
    assert "R1 drives at up to 1 m/s, faster than the followers' v_max = 0.5" in text
    assert check(ROOT / "scenarios" / "leader_observer.toml").count("warnings: none") == 1
    # the figure-eight tree: only what visform.scenario.predict finds (6 of its 7 followers leave their funnel)
    fig8 = check(FIG8).split("warnings:")[1].splitlines()
    warned = [ln for ln in fig8 if ln.startswith("  - ")]
    assert len(warned) == 2, warned
    assert warned[0].startswith("  - robots[7]: infeasible formation") and "sim.frame_rate_hz" in warned[1]


def test_check_still_refuses_a_bad_file(tmp_path):
    bad = tmp_path / "bad.toml"
    bad.write_text(FIG8.read_text().replace('desired_position = [1, -0.4]', 'desired_position = [-1, -0.4]', 1))
    r = runner.invoke(app, ["check", str(bad)])
    assert r.exit_code == 2 and "robots[1].desired_position" in r.output
