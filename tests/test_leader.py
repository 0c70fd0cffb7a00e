"""The leader model (L1)-(L2) and the certified law's observer of it (L3)-(L4), docs/certified.md section 2a.

References are independent: (L1) against finite differences of the camera's projection (13) of a moving
leader; the observer against the true leader velocity of simulated runs whose leaders move within the declared
bounds, on fresh random paths every run (the seed is printed on failure).
"""

from __future__ import annotations

import math

import numpy as np
import pytest

from visform import scenario as scn
from visform.camera import feature_k
from visform.control import leader as ld
from visform.control.records import PARAMS
from visform.sim import scenarios as ss

pytestmark = pytest.mark.xdist_group("certified")


def _prm(lam_hi=4.0, V=0.5, A=1.0, Om=0.5, J=0.0, T=0.02):
    p = np.zeros(1, PARAMS)[0]
    p["lam_hi"], p["leader_speed"], p["leader_accel"], p["leader_turn_rate"] = lam_hi, V, A, Om
    p["leader_jump"], p["frame_period"] = J, T
    return p


def test_drift_matches_the_projection_of_a_moving_leader():
    """(L1): the feature's rate from the leader's motion alone equals d/dt of (13) for the leader moved by ``w``
    (follower at rest), and lies in drift_range_k's range for any box holding the feature and ``u``."""
    rng = np.random.default_rng()
    seed = int(rng.integers(2**31))
    rng = np.random.default_rng(seed)
    for _ in range(200):
        x, y, h = rng.uniform(0.5, 3.0), rng.uniform(-1.0, 1.0), rng.choice([-1, 1]) * rng.uniform(0.1, 0.5)
        w = rng.uniform(-1.0, 1.0, 2)
        dt = 1e-6
        p0, q0 = feature_k(x - w[0] * dt, y - w[1] * dt, h)
        p1, q1 = feature_k(x + w[0] * dt, y + w[1] * dt, h)
        fd = np.array([p1 - p0, q1 - q0]) / (2 * dt)
        p, q = feature_k(x, y, h)
        u = w / h
        assert fd == pytest.approx([-(q * u[1] + p * q * u[0]), -q * q * u[0]], rel=1e-6, abs=1e-9), seed
        prm = _prm(lam_hi=1 / abs(h) * 1.01, V=float(np.hypot(*w)) * 1.01)
        ep, eq = rng.uniform(0, 0.05, 2)
        eu = rng.uniform(0, 0.5, 2)
        d = ld.drift_range_k(prm, p - ep, p + ep, q - eq, q + eq, (u[0] - eu[0], u[0] + eu[0], u[1] - eu[1],
                                                                  u[1] + eu[1]))
        assert d[0] <= fd[0] <= d[1] and d[2] <= fd[1] <= d[3], seed


def test_drift_range_is_isotone_and_the_prior_is_the_speed_bound():
    rng = np.random.default_rng()
    seed = int(rng.integers(2**31))
    rng = np.random.default_rng(seed)
    prm = _prm(lam_hi=5.0, V=0.4)
    for _ in range(500):
        box = np.sort(rng.uniform(-0.5, 0.5, 2)).tolist() + np.sort(rng.uniform(0.05, 0.5, 2)).tolist()
        ub = np.sort(rng.uniform(-2, 2, 2)).tolist() + np.sort(rng.uniform(-2, 2, 2)).tolist()
        sub_box = [box[0] + rng.uniform(0, 1) * (box[1] - box[0]) / 2, box[1] - rng.uniform(0, 1) * (box[1] - box[0]) / 2,
                   box[2] + rng.uniform(0, 1) * (box[3] - box[2]) / 2, box[3] - rng.uniform(0, 1) * (box[3] - box[2]) / 2]
        sub_ub = [ub[0] + rng.uniform(0, 1) * (ub[1] - ub[0]) / 2, ub[1] - rng.uniform(0, 1) * (ub[1] - ub[0]) / 2,
                  ub[2] + rng.uniform(0, 1) * (ub[3] - ub[2]) / 2, ub[3] - rng.uniform(0, 1) * (ub[3] - ub[2]) / 2]
        big = ld.drift_range_k(prm, *box, tuple(ub))
        small = ld.drift_range_k(prm, *sub_box, tuple(sub_ub))
        assert big[0] <= small[0] and small[1] <= big[1] and big[2] <= small[2] and small[3] <= big[3], seed
    # with the prior, the speed bound alone: |d_p| <= lam V |q| sqrt(1 + p^2), |d_q| <= lam V q^2
    d = ld.drift_range_k(prm, 0.1, 0.3, 0.2, 0.4, ld.prior_u_k(prm))
    lv = 5.0 * 0.4
    assert d == pytest.approx((-lv * 0.4 * math.sqrt(1 + 0.09), lv * 0.4 * math.sqrt(1 + 0.09),
                               -lv * 0.16, lv * 0.16), rel=1e-12)


def test_growth_bounds_random_leader_paths():
    """(L2): a unicycle leader within (V, A, Omega) and at most one jump J of its speed (a stepped profile, a held
    command), seen from a follower turning at most at wm, changes u = w / h by at most rho(tau) per component over
    any tau (integrated exactly on a fine grid). Half the paths jump by the whole J: a rho without the jump fails."""
    rng = np.random.default_rng()
    seed = int(rng.integers(2**31))
    rng = np.random.default_rng(seed)
    V, A, Om, wm, h, J = 0.8, 1.5, 1.2, 0.9, 0.27, 0.15
    prm = _prm(lam_hi=1 / h, V=V, A=A, Om=Om, J=J)
    dt, n = 1e-3, 600
    for path in range(20):
        v, th, thf = rng.uniform(0, V), rng.uniform(-np.pi, np.pi), 0.0
        k_jump = int(rng.integers(n)) if path % 2 else -1
        us = []
        for k in range(n):
            us.append(np.array([math.cos(th - thf), math.sin(th - thf)]) * v / h)
            if k == k_jump:
                v = v - J if v > V / 2 else v + J
            v = min(max(v + rng.choice([-A, A]) * dt, 0.0), V)
            th += rng.choice([-Om, Om]) * dt
            thf += rng.choice([-wm, wm]) * dt
        us = np.array(us)
        for lag in (10, 50, 200, 599):
            worst = np.abs(us[lag:] - us[:-lag]).max()
            assert worst <= ld.growth_k(prm, lag * dt, wm) + 1e-9, seed


def _loop(text: str):
    s = scn.loads(text)
    return s, ss.frame_loop(s)


def _scenario(rng, latency: int, rate: float, hostile: bool) -> str:
    """A driven leader on a random stepped path (speed steps <= 0.05 m/s every 0.2-0.6 s, turn rate <= 0.6 rad/s)
    with a certified follower F1 and, behind it, a certified F2 (whose leader F1 is bounded by its own limits).
    ``hostile``: no noise, h known to 1 %, and a leader that swerves (turn rates at +-1.5 rad/s, flipped every
    0.1-0.3 s, speed steps of 0.1 m/s): the observer's error terms (L2), not the boxes, decide."""
    t, rows, v = 0.0, [], 0.3
    while t < 6.0:
        w = rng.choice([-1.5, 1.5]) if hostile else rng.uniform(-0.6, 0.6)
        rows.append(f"[{t:.3f}, {v:.4f}, {w:.4f}]")
        v = float(np.clip(v + rng.uniform(-0.1, 0.1) if hostile else v + rng.uniform(-0.05, 0.05), 0.05, 0.45))
        t += rng.uniform(0.1, 0.3) if hostile else rng.uniform(0.2, 0.6)
    noise = "noise_px = 0.0\nnoise_max_px = 0.0\nquantize = false" if hostile else (
        "noise_px = 0.5\nnoise_max_px = 1.5\nquantize = true")
    hb = "[0.268, 0.272]" if hostile else "[0.22, 0.32]"
    return f"""
name = "leader_observer"
duration = 6.0
[sim]
mode = "sampled"
frame_rate_hz = {rate}
latency_frames = {latency}
seed = {int(rng.integers(1000))}
[measurement]
{noise}
[limits]
v_max = 0.8
omega_max = 1.5
a_max = 2.0
alpha_max = 6.0
[controller]
law = "certified"
rho_inf_px = 15.0
decay = 0.5
height_bounds = {hb}
[[robots]]
name = "L"
pose = [0.0, 0.0, 0.0]
velocity = [{", ".join(rows)}]
[[robots]]
name = "F1"
leader = "L"
pose = [-1.0, -0.1, 0.0]
height = -0.27
desired_position = [1.0, 0.0]
[[robots]]
name = "F2"
leader = "F1"
pose = [-2.0, 0.1, 0.0]
height = 0.27
desired_position = [1.0, 0.0]
"""


def _elsewhere(text: str) -> str:
    """The scenario on what it was not tuned on: a 1280x720 camera with an off-centre principal point, a third
    follower (a depth-3 tree), 1 px noise truncated at a 2 px bound."""
    text = text.replace("[controller]", "[camera]\nfx = 900.0\nfy = 900.0\ncx = 660.0\ncy = 330.0\nwidth = 1280\n"
                        "height = 720\n[controller]")
    text = text.replace("noise_max_px = 1.5", "noise_max_px = 2.0").replace("noise_px = 0.5", "noise_px = 1.0")
    return text + ('\n[[robots]]\nname = "F3"\nleader = "F2"\npose = [-3.0, 0.0, 0.0]\nheight = -0.27\n'
                   'desired_position = [1.0, 0.0]\n')


@pytest.mark.parametrize(("latency", "rate", "hostile", "elsewhere"),
                         [(0, 50.0, False, False), (1, 30.0, False, False), (2, 50.0, False, False),
                          (0, 50.0, True, False), (1, 30.0, True, False), (2, 10.0, False, True),
                          (1, 15.0, True, True)])
def test_observer_holds_the_true_leader_velocity(latency, rate, hostile, elsewhere):
    """Every frame, the observer's box holds the true ``u = w / h`` at the frame's capture time (the velocity the
    leader moved with just before it; L1-L4), for a driven leader on a fresh random path and for a following
    leader bounded by its own limits, also on another camera, a deeper tree, more noise and 10-15 Hz
    (:func:`_elsewhere`); and it narrows ``u`` well inside the prior on most frames."""
    rng = np.random.default_rng()
    seed = int(rng.integers(2**31))
    text = _scenario(np.random.default_rng(seed), latency, rate, hostile)
    s, fl = _loop(_elsewhere(text) if elsewhere else text)
    fm = s.formation
    F = len(fm.followers)
    true_u = []  # per frame, per follower: u at the frame's time, from the velocity held over the last frame
    checked, narrow = 0, 0
    while not fl.done:
        poses, vel = fl.plant.poses().copy(), fl.u.copy()
        u_now = np.zeros((F, 2))
        for i in range(F):
            lead, fol = fm.leaders_of_followers[i], fm.followers[i]
            v, th = vel[lead, 0], poses[lead, 2]
            c, sn = math.cos(poses[fol, 2]), math.sin(poses[fol, 2])
            wx, wy = v * math.cos(th), v * math.sin(th)
            u_now[i] = np.array([c * wx + sn * wy, -sn * wx + c * wy]) / fm.height[i]
        true_u.append(u_now)
        cmd = fl.control(fl.measure())
        k = len(true_u) - 1
        if fl.k >= 1 and k - latency >= 1:
            u_cap = true_u[k - latency]
            for i in range(F):
                st = fl.st[i]
                if st["obs_n"] > 1:
                    ub = st["ubox"]
                    tol = 1e-9
                    assert ub[0] - tol <= u_cap[i, 0] <= ub[1] + tol and ub[2] - tol <= u_cap[i, 1] <= ub[3] + tol, (
                        seed, k, i, ub, u_cap[i])
                    checked += 1
                    prior = ld.prior_u_k(fl.prm[i])
                    narrow += (ub[1] - ub[0]) < 0.7 * (prior[1] - prior[0])
        fl.hold(cmd)
    assert checked > 0.8 * F * len(true_u), seed
    # narrowing is not soundness: at 10 Hz with two frames of latency the leader moves too much between frames and
    # the box is narrowed in about a fifth of the frames (measured 32 of 171); at 15 Hz and up, in most of them
    assert narrow > (0.1 if rate < 15 else 0.5) * checked, (seed, narrow, checked)


def _soundness_runs(n: int, seed: int):
    """``n`` random runs of :func:`_scenario` (a third hostile, latency 0-2, 30-100 Hz): per follower run, whether
    every frame from the first measurement was certified online, whether it violated (left its funnel or lost the
    ball), and its inconsistent frames."""
    from visform.sim import simulate

    rng = np.random.default_rng(seed)
    rows = []
    for _ in range(n):
        text = _scenario(rng, int(rng.integers(3)), float(rng.uniform(30, 100)), bool(rng.uniform() < 1 / 3))
        res = simulate(scn.loads(text))
        for f in res.metrics()["followers"].values():
            certified = f["certified_from_s"] is not None and f["uncertified_frames"] == f["unmeasured_frames"]
            violated = f["max_funnel_ratio"] >= 1.0 or f["fov_violated"] or f["lost_at_s"] is not None
            rows.append((certified, violated, f["inconsistent_frames"]))
    return rows


@pytest.mark.slow
def test_online_certificate_is_sound_with_moving_leaders():
    """The online certificate with the observer, on 150 fresh random runs (300 follower runs): no follower whose
    every frame was certified leaves its funnel, and no frame finds a declared bound broken."""
    seed = int(np.random.default_rng().integers(2**31))
    rows = _soundness_runs(150, seed)
    assert not any(c and v for c, v, _ in rows), seed
    assert sum(i for _, _, i in rows) == 0, seed
