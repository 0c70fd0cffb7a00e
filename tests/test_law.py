"""The adaptive law (25)-(27) against an independent transcription, the closed-loop identity (28),
and its behaviour at the edges (never NaN or infinite)."""

import math
import sys
from pathlib import Path

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

import reference
from visform import funnel
from visform.camera import Camera, image_kinematics
from visform.control import Follower, make_params, ppc_law

CAM = Camera(616.0, 616.0, 320.0, 240.0, 640, 480)
sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "benchmarks"))  # lean_law: the benchmark-only law path


def params_for(s_star, h, transform="paper", **kw):
    base = dict(k1=[0.05, 0.08], k2=[0.005, 0.002], gamma=0.5, rho_inf=5 / CAM.focal, decay=2.0,
                height_bounds=[0.05, 1.0], funnel_kind="paper")
    base.update(kw)
    return make_params(np.asarray(s_star, float), CAM.fov(), h_sign=np.sign(h), transform=transform, **base)


def random_case(rng, n):
    """Random heights and desired features inside the paper camera's image."""
    h = rng.choice([-1, 1], n) * rng.uniform(0.1, 0.9, n)
    s_star = np.column_stack([rng.uniform(-0.45, 0.45, n), np.sign(h) * rng.uniform(0.05, 0.35, n)])
    return h, s_star


def inside(rng, P, rho, frac):
    """Random image errors strictly inside the funnel, up to ``frac`` of its width on each side."""
    u = rng.uniform(-frac, frac, P.C_lo.shape)
    return np.where(u < 0, u * P.C_lo, u * P.C_hi) * rho


@pytest.mark.parametrize("funnel_kind", ["paper", "horizon"])
@pytest.mark.parametrize("kind", ["paper", "centered"])
def test_law_equals_an_independent_scalar_transcription(kind, funnel_kind):
    rng = np.random.default_rng(7)
    n = 300
    h, s_star = random_case(rng, n)
    P = params_for(s_star, h, kind, funnel_kind=funnel_kind)
    t = rng.uniform(0, 3, n)
    rho = funnel.performance(t, P.rho_inf, P.C_lo, P.C_hi, P.decay)
    lo, hi = P.C_lo * rho, P.C_hi * rho  # the funnel's sides, (16)
    if funnel_kind == "horizon":  # the side towards q = 0 at most |q*| away (docs/errata.md, 7)
        near = np.abs(s_star[:, 1])
        hi[:, 1] = np.where(h < 0, np.minimum(hi[:, 1], near), hi[:, 1])
        lo[:, 1] = np.where(h > 0, np.minimum(lo[:, 1], near), lo[:, 1])
    u = rng.uniform(-0.95, 0.95, lo.shape)
    s = s_star + np.where(u < 0, u * lo, u * hi)
    lam = np.sign(h) * rng.uniform(1.0, 20.0, n)
    out = ppc_law(P, s, t, lam)
    clipped = 0
    for i in range(n):
        bound = abs(s_star[i, 1]) if funnel_kind == "horizon" else None
        clipped += bound is not None and bound < (P.C_hi[i, 1] if h[i] < 0 else P.C_lo[i, 1]) * rho[i, 1]
        v, w, rate = reference.law(s[i], s_star[i], t[i], lam[i], P.C_lo[i], P.C_hi[i], P.rho_inf[i], 2.0,
                                   [0.05, 0.08], [0.005, 0.002], 0.5, np.sign(h[i]), 1.0, 20.0, kind == "centered",
                                   horizon=bound)
        assert math.isclose(out.v[i], v, rel_tol=1e-9, abs_tol=1e-12)
        assert math.isclose(out.omega[i], w, rel_tol=1e-9, abs_tol=1e-12)
        assert math.isclose(out.lam_hat_rate[i], rate, rel_tol=1e-9, abs_tol=1e-12)
    assert funnel_kind == "paper" or clipped > 30  # the horizon bound was active in many cases


def test_closed_loop_satisfies_eq28_with_a_static_leader():
    # With the law's command in (14), eps' = -K1 eps - J K2 J eps + lam_tilde J g v + J delta (28)
    rng = np.random.default_rng(8)
    n = 200
    h, s_star = random_case(rng, n)
    P = params_for(s_star, h)
    t = rng.uniform(0, 3, n)
    rho = funnel.performance(t, P.rho_inf, P.C_lo, P.C_hi, P.decay)
    s = s_star + inside(rng, P, rho, 0.9)
    lam_hat = np.sign(h) * rng.uniform(1.0, 20.0, n)
    out = ppc_law(P, s, t, lam_hat)
    d = out.diag
    e_dot = image_kinematics(s, h, out.v, out.omega, 0.0, 0.0)
    rate = funnel.performance_rate(t, P.rho_inf, P.C_lo, P.C_hi, P.decay)
    eps_dot = d.J * (e_dot + funnel.delta(d.xi, rate))
    g = np.column_stack([s[:, 0] * s[:, 1], s[:, 1] ** 2])
    lam_tilde = 1 / h - d.lam_hat
    expected = -P.k1 * d.eps - d.J * P.k2 * d.J * d.eps + (lam_tilde * out.v)[:, None] * d.J * g \
        + d.J * funnel.delta(d.xi, rate)
    np.testing.assert_allclose(eps_dot, expected, rtol=1e-8, atol=1e-8)


def test_batch_equals_one_at_a_time():
    rng = np.random.default_rng(9)
    h, s_star = random_case(rng, 10)
    P = params_for(s_star, h)
    s = s_star + rng.normal(0, 0.01, (10, 2))
    lam = np.sign(h) * 2.0
    full = ppc_law(P, s, 0.3, lam)
    for i in range(10):
        Pi = P[i]
        one = ppc_law(Pi, s[i], 0.3, lam[i])
        assert one.v == full.v[i] and one.omega == full.omega[i] and one.lam_hat_rate == full.lam_hat_rate[i]


finite = st.floats(allow_nan=True, allow_infinity=True, width=64)


@settings(max_examples=300, deadline=None)
@given(p=finite, q=finite, t=finite, lam=finite)
def test_commands_are_finite_whatever_the_law_is_fed(p, q, t, lam):
    P = params_for(np.array([[0.25, -0.3375]]), np.array([-0.27]))
    out = ppc_law(P, np.array([[p, q]]), np.array([t]), np.array([lam]))
    assert np.isfinite(out.v).all() and np.isfinite(out.omega).all() and np.isfinite(out.lam_hat_rate).all()
    if not (np.isfinite([p, q, t]).all()):
        assert not out.diag.valid[0] and out.v[0] == 0 and out.omega[0] == 0


def test_edges_are_flagged_out_of_funnel_and_q_zero():
    P = params_for(np.array([0.25, -0.3375]), -0.27)
    out = ppc_law(P, np.array([0.45, -0.3375]), 5.0, -1.0)  # in the image, far outside the funnel at t = 5
    assert out.diag.valid and out.diag.clamped and np.isfinite([out.v, out.omega]).all()
    assert out.v != 0  # it still steers (towards s*), with a finite command
    out = ppc_law(P, np.array([0.9, -0.3375]), 5.0, -1.0)  # outside the image: treated as not seen
    assert not out.diag.valid and (out.v, out.omega) == (0.0, 0.0)
    out = ppc_law(P, np.array([0.25, 0.0]), 0.0, -1.0)  # q = 0: G singular
    assert np.isfinite([out.v, out.omega]).all()


def test_projection_keeps_lam_hat_in_its_set():
    P = params_for(np.array([0.25, -0.3375]), -0.27)
    # sgn(h) lam_hat at its lower bound 1/h_max = 1: an outward rate is cut to zero
    s = np.array([0.30, -0.30])
    out = ppc_law(P, s, 0.0, -1.0)
    raw = reference.law(s, [0.25, -0.3375], 0.0, -1.0, P.C_lo, P.C_hi, P.rho_inf, 2.0, [0.05, 0.08],
                        [0.005, 0.002], 0.5, -1.0, 1.0, 20.0)[2]
    ref_interior = reference.law(s, [0.25, -0.3375], 0.0, -2.0, P.C_lo, P.C_hi, P.rho_inf, 2.0, [0.05, 0.08],
                                 [0.005, 0.002], 0.5, -1.0, 1.0, 20.0)[2]
    assert out.lam_hat_rate == raw  # both zero if outward, both equal if inward
    assert ref_interior != 0
    # an estimate outside the set is used projected
    assert ppc_law(P, s, 0.0, -50.0).diag.lam_hat == -20.0
    assert ppc_law(P, s, 0.0, +3.0).diag.lam_hat == -1.0


def test_follower_wrapper_in_a_hand_written_loop_converges_on_a_static_leader():
    # A robot loop at 1 kHz on the true geometry: the image error enters the funnel's end.
    from visform.camera import feature
    from visform.geometry import relative_pose, unicycle_arc

    ctrl = Follower.from_desired_position(CAM, (0.8, -0.2), h=-0.27, frame_rate_hz=1000.0, latency_frames=0,
                                          law="paper", on_lost="stop", transform="paper", v_max=10.0, omega_max=10.0)
    leader, me = np.zeros(3), np.array([-0.9, 0.3, 0.1])
    dt = 1e-3
    for k in range(6000):
        t = k * dt
        s = feature(relative_pose(leader, me), -0.27)
        v, w, diag = ctrl.update(CAM.to_pixel(s), t)
        assert diag.valid and not diag.clamped
        assert np.less(diag.lower, diag.e).all() and np.less(diag.e, diag.upper).all()
        me = unicycle_arc(me, v, w, dt)
    assert np.linalg.norm(np.multiply(diag.e, CAM.focal)) < 5.0
    v, w, diag = ctrl.update(None, 6.0)  # ball not seen: stop, flagged
    assert (v, w) == (0.0, 0.0) and not diag.valid


def test_the_lean_batch_law_with_shared_records_equals_the_law():
    # ppc_commands: K records shared by n followers (kind), v, omega and the rate only; the same kernel
    from lean_law import ppc_commands

    rng = np.random.default_rng(21)
    h, s_star = random_case(rng, 5)
    sets = params_for(s_star, h, "centered", funnel_kind="horizon")
    kind = rng.integers(0, 5, 30_000)
    P = sets[kind]
    s = P.s_star + rng.normal(0, 0.03, (30_000, 2))
    s[::97] = np.nan
    lam = P.h_sign * rng.uniform(1, 20, 30_000)
    ref = ppc_law(P, s, 0.4, lam)
    v, w, r = ppc_commands(sets, s, 0.4, lam, kind=kind)
    # one time for all: two passes around numpy's logarithm, which may differ from libm's in the last bit
    for got, want in ((v, ref.v), (w, ref.omega), (r, ref.lam_hat_rate)):
        np.testing.assert_allclose(got, want, rtol=1e-12, atol=1e-15)
    assert (v[~ref.diag.valid] == 0).all()
    v, w, r = ppc_commands(sets, s, np.full(30_000, 0.4), lam, kind=kind)  # a time per follower: ppc_k itself
    assert (v == ref.v).all() and (w == ref.omega).all() and (r == ref.lam_hat_rate).all()
    assert ref.diag.clamped.any() and (~ref.diag.valid).any()
    with pytest.raises(ValueError, match="kind"):
        ppc_commands(sets, s, 0.4, lam, kind=np.full(30_000, 5))


def test_the_lean_law_gives_the_same_bits_per_follower_and_per_run_of_one_record():
    # followers laid out record by record take the loop per run (vectorized), shuffled ones the loop per
    # follower: the same kernels, so the same bits in either order; both within 1e-12 of ppc_k (libm's log)
    from lean_law import RUNS_FROM, ppc_commands, runs_at_most

    rng = np.random.default_rng(22)
    h, s_star = random_case(rng, 3)
    sets = params_for(s_star, h, "paper", funnel_kind="horizon")
    n = 3 * 20_000
    kind = np.repeat(np.arange(3), n // 3)  # runs of 20,000: the loop per run
    P = sets[kind]
    s = P.s_star + rng.normal(0, 0.03, (n, 2))
    s[::89] = np.nan
    s[5::101] = 10.0  # outside the image
    lam = P.h_sign * rng.uniform(1, 20, n)
    runs = ppc_commands(sets, s, 0.7, lam, kind=kind)
    order = rng.permutation(n)  # runs of about one: the loop per follower
    assert runs_at_most(kind, n // RUNS_FROM) and not runs_at_most(kind[order], n // RUNS_FROM)  # both loops run
    assert runs_at_most(kind, 3) and not runs_at_most(kind, 2) and runs_at_most(kind[:0], 0)
    each = ppc_commands(sets, s[order], 0.7, lam[order], kind=kind[order])
    ref = ppc_law(P, s, 0.7, lam)
    for a, b, want in zip(runs, each, (ref.v, ref.omega, ref.lam_hat_rate)):
        assert np.array_equal(a[order], b)
        np.testing.assert_allclose(a, want, rtol=1e-12, atol=1e-15)
    assert (runs[0][~ref.diag.valid] == 0).all() and (~ref.diag.valid).sum() > 800
    assert np.isfinite(np.concatenate(runs)).all()


def test_the_lean_law_near_the_centered_set_point_agrees_to_an_ulp_of_the_logarithm():
    # near s*, the centered eps (22) is log(arg) - log(L/U) of two nearly equal numbers: numpy's log and libm's,
    # an ulp apart, then differ by about 2e-16 in eps, which the gains carry into the command. Relative agreement
    # is lost there (the command is ~1e-6); the absolute difference stays near 1e-14 (helper's hostile case: 1.8e-14)
    from lean_law import ppc_commands

    rng = np.random.default_rng(23)
    h, s_star = random_case(rng, 4)
    sets = params_for(s_star, h, "centered", funnel_kind="horizon")
    n = 4 * 12_500
    kind = np.repeat(np.arange(4), n // 4)
    P = sets[kind]
    s = P.s_star + rng.normal(0, 1e-9, (n, 2))
    lam = P.h_sign * rng.uniform(1, 20, n)
    ref = ppc_law(P, s, 5.0, lam)
    for got, want in zip(ppc_commands(sets, s, 5.0, lam, kind=kind), (ref.v, ref.omega, ref.lam_hat_rate)):
        np.testing.assert_allclose(got, want, rtol=1e-12, atol=1e-13)
    assert np.abs(ref.v).max() < 1e-4  # the premise: commands near zero, where only the absolute bound holds


def test_ppc_commands_refuses_inputs_of_the_wrong_shape_naming_them():
    from lean_law import ppc_commands

    rng = np.random.default_rng(24)
    h, s_star = random_case(rng, 2)
    sets = params_for(s_star, h)
    s = np.tile(sets.s_star, (20, 1))
    for kw, name in ((dict(s=s.T), "s"), (dict(s=s[:, :1]), "s"), (dict(t=np.zeros(7)), "t"),
                     (dict(kind=np.zeros(40) + 0.9), "kind"), (dict(kind=np.zeros(39, int)), "kind")):
        args = dict(params=sets, s=s, t=0.5, lam_hat=1.0, kind=np.arange(40) % 2) | kw
        with pytest.raises(ValueError, match=f"^{name}"):
            ppc_commands(**args)
    assert np.isfinite(np.concatenate(ppc_commands(sets, s, np.full(40, 0.5), 1.0, kind=np.arange(40) % 2))).all()
