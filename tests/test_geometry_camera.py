"""Models (1)-(14) against finite differences of the true geometry and the paper's numbers."""

import numpy as np
import pytest
from scipy.integrate import solve_ivp

from visform.camera import Camera, desired_feature, desired_position, feature, image_kinematics, visible
from visform.geometry import relative_kinematics, relative_pose, unicycle_arc, unicycle_rhs

CAM = Camera(616.0, 616.0, 320.0, 240.0, 640, 480)


def random_pairs(rng, n):
    follower = np.column_stack([rng.uniform(-2, 2, n), rng.uniform(-2, 2, n), rng.uniform(-np.pi, np.pi, n)])
    # the leader 0.5-3 m in front of the follower, within +-40 degrees
    rng_ = rng.uniform(0.5, 3.0, n)
    bearing = rng.uniform(-0.7, 0.7, n) + follower[:, 2]
    leader = np.column_stack([follower[:, 0] + rng_ * np.cos(bearing), follower[:, 1] + rng_ * np.sin(bearing),
                              rng.uniform(-np.pi, np.pi, n)])
    return leader, follower


def test_unicycle_arc_is_the_exact_solution_of_eq1():
    rng = np.random.default_rng(1)
    for _ in range(20):
        pose = rng.uniform(-1, 1, 3)
        v, w = rng.uniform(-1, 1), rng.choice([0.0, 1e-12, rng.uniform(-3, 3)])
        sol = solve_ivp(lambda t, y: unicycle_rhs(y, v, w), (0, 0.7), pose, rtol=1e-12, atol=1e-12)
        np.testing.assert_allclose(unicycle_arc(pose, v, w, 0.7), sol.y[:, -1], atol=1e-9)


def test_relative_kinematics_eq5_matches_finite_differences():
    rng = np.random.default_rng(2)
    leader, follower = random_pairs(rng, 200)
    vl, wl, vf, wf = (rng.uniform(-1, 1, 200) for _ in range(4))
    dt = 1e-5
    rp = relative_pose(unicycle_arc(leader, vl, wl, dt), unicycle_arc(follower, vf, wf, dt))
    rm = relative_pose(unicycle_arc(leader, vl, wl, -dt), unicycle_arc(follower, vf, wf, -dt))
    fd = (rp - rm) / (2 * dt)
    model = relative_kinematics(relative_pose(leader, follower), vl, wl, vf, wf)
    np.testing.assert_allclose(model, fd, rtol=1e-6, atol=1e-9)


def test_image_kinematics_eq14_matches_finite_differences_of_the_true_geometry():
    rng = np.random.default_rng(3)
    n = 500
    leader, follower = random_pairs(rng, n)
    h = rng.choice([-1, 1], n) * rng.uniform(0.05, 1.0, n)
    vl, wl, vf, wf = (rng.uniform(-1.5, 1.5, n) for _ in range(4))
    dt = 1e-5
    sp = feature(relative_pose(unicycle_arc(leader, vl, wl, dt), unicycle_arc(follower, vf, wf, dt)), h)
    sm = feature(relative_pose(unicycle_arc(leader, vl, wl, -dt), unicycle_arc(follower, vf, wf, -dt)), h)
    fd = (sp - sm) / (2 * dt)
    rel = relative_pose(leader, follower)
    model = image_kinematics(feature(rel, h), h, vf, wf, rel[:, 2], vl)
    relerr = np.linalg.norm(model - fd, axis=1) / np.linalg.norm(fd, axis=1)
    assert relerr.max() < 1e-6


def test_camera_normalization_and_fov_of_the_paper_camera():
    assert np.allclose(CAM.normalize(CAM.to_pixel([0.3, -0.2])), [0.3, -0.2])
    assert np.allclose(CAM.normalize([320, 240]), [0, 0])
    fov = CAM.fov()
    assert np.allclose(fov, [[-320 / 616, 320 / 616], [-240 / 616, 240 / 616]])


def test_desired_features_of_fig5_match_the_paper():
    # Section IV-A: r_12 = r_24 = (0.8, -0.2), r_13 = r_35 = (0.8, 0.2); h = -0.27, -0.27, 0.27, 0.27
    r = np.array([[0.8, -0.2], [0.8, 0.2], [0.8, -0.2], [0.8, 0.2]])
    h = np.array([-0.27, -0.27, 0.27, 0.27])
    s = desired_feature(r, h)
    np.testing.assert_allclose(s, [[0.25, -0.34], [-0.25, -0.34], [0.25, 0.34], [-0.25, 0.34]], atol=0.0026)
    np.testing.assert_allclose(desired_position(s, h), r)
    # experiments: (0, -0.3) at (0.9, 0) and (-0.3, -0.3) at (0.9, 0.27) with h = -0.27
    np.testing.assert_allclose(desired_feature([[0.9, 0.0], [0.9, 0.27]], -0.27), [[0, -0.3], [-0.3, -0.3]])


@pytest.mark.parametrize("rel,ok", [((1.0, 0.0, 0.0), True), ((-1.0, 0.0, 0.0), False), ((1.0, 0.6, 0.0), False),
                                    ((0.5, 0.0, 0.0), False)])
def test_visible_checks_the_image_box_and_the_front_of_the_camera(rel, ok):
    rel = np.array(rel)
    assert bool(visible(rel, feature(rel, -0.27), CAM.fov())) is ok


def test_closed_form_G_inverse_equals_a_linear_solve():
    from visform.camera import interaction_matrix, interaction_solve

    rng = np.random.default_rng(10)
    s = np.column_stack([rng.uniform(-0.5, 0.5, 300), rng.choice([-1, 1], 300) * rng.uniform(0.05, 0.4, 300)])
    r = rng.normal(size=(300, 2))
    a, b = interaction_solve(s, r, np.sign(s[:, 1]))
    np.testing.assert_allclose(np.column_stack([a, b]), np.linalg.solve(interaction_matrix(s), r[..., None])[..., 0],
                               rtol=1e-10)
    assert np.isfinite(interaction_solve(np.array([0.2, 0.0]), np.array([1.0, 1.0]), -1.0)).all()
