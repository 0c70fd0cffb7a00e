"""Funnel (16)-(22): J and delta against finite differences of (22), the transforms, the bias."""

import numpy as np
import pytest

from visform import funnel

TRANSFORMS = ["paper", "centered"]


def random_funnel(rng, n=400):
    C_lo = rng.uniform(0.02, 0.9, (n, 2))
    C_hi = rng.uniform(0.02, 0.9, (n, 2))
    rho = rng.uniform(0.01, 1.0, (n, 2))
    xi = rng.uniform(-0.999, 0.999, (n, 2))
    xi = np.where(xi < 0, xi * C_lo, xi * C_hi)
    return C_lo, C_hi, rho, xi


@pytest.mark.parametrize("kind", TRANSFORMS)
def test_J_is_the_derivative_of_eq22_with_respect_to_e(kind):
    rng = np.random.default_rng(4)
    C_lo, C_hi, rho, xi = random_funnel(rng)
    off = funnel.transform_offset(C_lo, C_hi, kind)
    e = xi * rho
    de = 1e-7 * rho * np.minimum(C_lo, C_hi)
    fd = (funnel.inverse_transform((e + de) / rho, C_lo, C_hi, off)
          - funnel.inverse_transform((e - de) / rho, C_lo, C_hi, off)) / (2 * de)
    J = funnel.jacobian(xi, rho, C_lo, C_hi)
    np.testing.assert_allclose(J, fd, rtol=1e-5)
    assert (J > 0).all()


def test_the_printed_J_of_the_paper_is_wrong_where_C_hi_is_below_C_lo():
    # docs/errata.md section 1: (C_hi - C_lo) in the numerator changes sign; the derivative does not.
    C_lo, C_hi, rho, xi = np.array([0.769]), np.array([0.269]), np.array([0.5]), np.array([0.0])
    printed = (C_hi - C_lo) / ((xi + C_lo) * (C_hi - xi) * rho)
    assert printed[0] < 0 < funnel.jacobian(xi, rho, C_lo, C_hi)[0]


@pytest.mark.parametrize("kind", TRANSFORMS)
def test_delta_gives_the_time_derivative_of_eps_at_fixed_e(kind):
    # eps' = J (e' + delta) (24): at fixed e, d eps/dt = J delta with delta = -rho' xi
    rng = np.random.default_rng(5)
    n = 300
    C_lo = rng.uniform(0.05, 0.9, (n, 2))
    C_hi = rng.uniform(0.05, 0.9, (n, 2))
    rho_inf = rng.uniform(0.001, 0.02, (n, 2))
    l = rng.uniform(0.1, 3.0, (n, 2))
    t = rng.uniform(0.0, 3.0, n)
    rho = funnel.performance(t, rho_inf, C_lo, C_hi, l)
    u = rng.uniform(-0.9, 0.9, (n, 2))
    e = np.where(u < 0, u * C_lo, u * C_hi) * rho
    off = funnel.transform_offset(C_lo, C_hi, kind)
    dt = 1e-6

    def eps_at(tt):
        return funnel.inverse_transform(e / funnel.performance(tt, rho_inf, C_lo, C_hi, l), C_lo, C_hi, off)

    fd = (eps_at(t + dt) - eps_at(t - dt)) / (2 * dt)
    xi = e / rho
    rate = funnel.performance_rate(t, rho_inf, C_lo, C_hi, l)
    model = funnel.jacobian(xi, rho, C_lo, C_hi) * funnel.delta(xi, rate)
    np.testing.assert_allclose(model, fd, rtol=1e-5, atol=1e-8)


def test_performance_function_eq17():
    C_lo, C_hi = np.array([0.77, 0.05]), np.array([0.27, 0.73])
    rho_inf = np.array([0.0081, 0.0081])
    l = np.array([2.0, 2.0])
    assert np.allclose(funnel.performance(0.0, rho_inf, C_lo, C_hi, l), 1.0)
    assert np.allclose(funnel.performance(50.0, rho_inf, C_lo, C_hi, l), rho_inf / np.maximum(C_lo, C_hi))
    t, dt = 0.7, 1e-6
    fd = (funnel.performance(t + dt, rho_inf, C_lo, C_hi, l) - funnel.performance(t - dt, rho_inf, C_lo, C_hi, l)) / (2 * dt)
    np.testing.assert_allclose(funnel.performance_rate(t, rho_inf, C_lo, C_hi, l), fd, rtol=1e-7)


@pytest.mark.parametrize("kind", TRANSFORMS)
def test_transform_and_inverse_are_inverse_bijections_onto_the_funnel(kind):
    rng = np.random.default_rng(6)
    C_lo, C_hi, _, xi = random_funnel(rng)
    off = funnel.transform_offset(C_lo, C_hi, kind)
    eps = funnel.inverse_transform(xi, C_lo, C_hi, off)
    np.testing.assert_allclose(funnel.transform(eps, C_lo, C_hi, off), xi, atol=1e-12)
    big = funnel.transform(np.array([[-800.0, 800.0]]), C_lo[:1], C_hi[:1], off[:1])
    np.testing.assert_allclose(big, [[-C_lo[0, 0], C_hi[0, 1]]])


def test_T0_is_the_bias_for_paper_and_zero_for_centered():
    C_lo, C_hi = np.array([0.769, 0.052]), np.array([0.269, 0.727])
    T0 = funnel.transform(0.0, C_lo, C_hi, funnel.transform_offset(C_lo, C_hi, "paper"))
    np.testing.assert_allclose(T0, (C_hi - C_lo) / 2)
    Tc0 = funnel.transform(0.0, C_lo, C_hi, funnel.transform_offset(C_lo, C_hi, "centered"))
    np.testing.assert_allclose(Tc0, 0.0, atol=1e-15)
    # the bias (docs/errata.md section 2): rho_inf (C_hi - C_lo) / (2 max C); for Fig. 5 R2 about 2.8 px in all
    rho_inf = 5 / 616
    b = funnel.steady_state_bias(rho_inf, C_lo, C_hi) * 616
    assert 2.7 < np.hypot(*b) < 2.9
