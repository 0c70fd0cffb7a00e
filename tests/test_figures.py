"""The figures: a violation put in by hand is found and marked, grids wrap, legends sit outside the data."""

import numpy as np
import pytest

from paths import ROOT
from visform import figures
from visform import scenario as scn
from visform.results import SimulationResult

FIG8 = ROOT / "scenarios" / "figure_eight_tree.toml"


def synthetic(t_violation=6.7, follower=4, factor=2.0, z=False):
    """A result on the figure-eight tree's formation whose arrays are made by hand: every follower sits at its
    desired feature inside a constant funnel of +-5 px, except ``follower``, whose e_p jumps to ``factor`` times
    the upper bound from ``t_violation`` on."""
    s = scn.load(FIG8)
    fm = s.formation
    t = np.round(np.arange(0, 10.0 + 1e-9, 0.01), 10)
    T, F, N = len(t), len(fm.followers), len(fm.names)
    f = np.asarray(fm.camera.focal)
    upper = np.broadcast_to(5.0 / f, (T, F, 2)).copy()
    lower = -upper
    e = np.zeros((T, F, 2))
    e[t >= t_violation, follower, 0] = factor * upper[0, follower, 0]
    rel, s0 = fm.observe(s.poses0)
    res = SimulationResult(
        name="synthetic", formation=fm, t=t, poses=np.broadcast_to(s.poses0, (T, N, 3)).copy(),
        rel=np.broadcast_to(rel, (T, F, 3)).copy(), s=np.asarray(fm.params.s_star) + e, e=e, lower=lower,
        upper=upper, lam_hat=np.broadcast_to(1 / fm.height, (T, F)).copy(), v=np.zeros((T, N)),
        omega=np.zeros((T, N)), clamped=np.zeros((T, F), bool))
    if z:
        res.z = res.s + 0.5 / f
        res.valid = np.ones((T, F), bool)
        res.valid[300:330, 1] = False
        res.z[~res.valid] = np.nan
    return res


def test_first_violation_is_the_sample_put_in():
    res = synthetic()
    ratio, first = figures.violations(res)
    want = int(np.flatnonzero(res.t >= 6.7)[0])
    assert first[4] == want and res.t[first[4]] == pytest.approx(6.7)
    assert (first[np.arange(7) != 4] == -1).all()
    assert ratio[want, 4, 0] == pytest.approx(2.0)


def _texts(fig):
    out = [t.get_text() for t in fig.texts]
    for sf in fig.subfigs:
        out += [t.get_text() for t in sf.texts]
    return out


def test_image_errors_are_in_pixels_one_cell_per_follower_and_mark_the_violation():
    res = synthetic()
    fig = figures.image_errors(res)
    cells = [sf for sf in fig.subfigs if sf.get_visible()]
    assert len(cells) == 7  # one per follower; 4 in a row, the grid wraps to a second row
    assert len(fig.subfigs) == 8
    w, h = fig.get_size_inches() * 100
    assert w <= 1600 and h <= 1000  # natural size at 100 dpi fits a screen
    marked = [t for t in _texts(fig) if "leaves its funnel" in t]
    assert len(marked) == 1 and "R6" in marked[0] and "t = 6.70 s" in marked[0] and "2.00" in marked[0]
    # pixels: the funnel line of the violating follower's e_p sits at +5 px, its error at 10 px
    ax = cells[4].axes[0]
    ys = [ln.get_ydata() for ln in ax.get_lines() if len(ln.get_ydata()) == len(res.t)]
    assert any(np.allclose(y, 5.0) for y in ys) and any(np.isclose(np.max(y), 10.0) for y in ys)
    # symmetric-log ticks: 0 and decades, none inside the linear part (there their labels overlapped)
    lin = ax.yaxis.get_transform().linthresh
    for a in (c for sf in cells for c in sf.axes):
        ticks = [v for v in a.get_yticks() if a.get_ylim()[0] <= v <= a.get_ylim()[1]]
        assert 0.0 in ticks and all(v == 0 or abs(v) >= lin for v in ticks)
    figures.plt.close(fig)


def _overlaps(a, b):
    return not (a.x1 <= b.x0 or b.x1 <= a.x0 or a.y1 <= b.y0 or b.y1 <= a.y0)


@pytest.mark.parametrize("name", ["fig_trajectories", "fig_formation_error", "fig_lambda_hat", "fig_image_errors",
                                  "fig_funnel_ratio", "fig_commands", "fig_measured"])
def test_legends_sit_outside_the_data(name):
    res = synthetic(z=True)
    fig = figures.FIGURES[name](res)
    fig.canvas.draw()
    r = fig.canvas.get_renderer()
    legends = list(fig.legends) + [a.get_legend() for a in fig.get_axes() if a.get_legend()]
    assert legends
    for leg in legends:
        box = leg.get_window_extent(r)
        for ax in fig.get_axes():
            assert not _overlaps(box, ax.get_window_extent(r)), (name, ax.get_title())
    figures.plt.close(fig)


def test_commands_draw_the_limits_given():
    res = synthetic()
    fig = figures.commands(res, {"v_max": 1.5, "omega_max": 2.0})
    levels = {round(float(ln.get_ydata()[0]), 6) for ax in fig.axes for ln in ax.get_lines()
              if len(ln.get_ydata()) == 2 and ln.get_ydata()[0] == ln.get_ydata()[1]}
    assert {1.5, -1.5, 2.0, -2.0} <= levels
    figures.plt.close(fig)


def test_save_all_writes_what_the_result_has(tmp_path):
    res = synthetic()
    paths = figures.save_all(res, tmp_path)
    assert "fig_measured" not in paths  # no measured feature in a continuous-style result
    assert set(paths) == set(figures.FIGURES) - {"fig_measured"}
    for p in paths.values():
        assert p.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    res.z = res.s.copy()
    paths = figures.save_all(res, tmp_path / "z")
    assert paths["fig_measured"].exists()
    assert res.plot(tmp_path / "plot").keys() == paths.keys()  # SimulationResult.plot keeps its entry point


def test_measured_shades_the_lost_frames():
    res = synthetic(z=True)
    fig = figures.measured(res)
    titles = _texts(fig)
    assert "R3: 30 lost samples" in titles and "R2: 0 lost samples" in titles
    figures.plt.close(fig)


def test_figure_eight_tree_run_has_a_follower_out_of_its_funnel():
    """The shipped case the figures are for: at 30 Hz with one frame of latency a follower leaves its funnel."""
    from visform.sim import simulate

    res = simulate(scn.load(FIG8))
    _, first = figures.violations(res)
    m = res.metrics()["followers"]
    assert (first >= 0).any()
    assert all(not f["fov_violated"] for f in m.values())
    assert max(f["max_funnel_ratio"] for f in m.values()) > 1.5
