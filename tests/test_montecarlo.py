import jax
import numpy as np
import pytest

import uncertainty_jax as uj
from conftest import fully_actuated


def numpy_rk4(vehicle, plan, times, dt):
    """Independent deterministic simulator (no noise) of the nonlinear closed loop,
    classical RK4 in numpy, with the reference integrated alongside (not closed form)."""
    a, b = np.asarray(vehicle.damping), np.asarray(vehicle.input_matrix)
    k, binv = np.asarray(vehicle.gains), np.asarray(vehicle.feedforward_inverse)
    ahat = np.asarray(vehicle.model_damping)
    vel, dur = np.asarray(plan.velocities), np.asarray(plan.durations)

    def rot(psi):
        c, s = np.cos(psi), np.sin(psi)
        return np.array([[c, -s, 0], [s, c, 0], [0, 0, 1.0]])

    def f(x, nu_r):
        nu, eta, eta_r = x[:3], x[3:6], x[6:]
        e = rot(eta_r[2]).T @ (eta - eta_r)
        tau = -k[:, :3] @ (nu - nu_r) - k[:, 3:] @ e - binv @ ahat @ nu_r
        return np.concatenate([a @ nu + b @ tau, rot(eta[2]) @ nu, rot(eta_r[2]) @ nu_r])

    x = np.concatenate([vel[0], np.zeros(6)])
    out, t = {}, 0.0
    marks = sorted(set(np.round(times, 9)))
    for m, (nu_r, d) in enumerate(zip(vel, dur)):
        n = max(1, int(round(d / dt)))
        h = d / n
        for i in range(n):
            for tm in marks:
                if abs(t - tm) < 1e-9 and tm not in out and (m == 0 or i > 0):
                    out[tm] = x.copy()
            k1 = f(x, nu_r); k2 = f(x + h / 2 * k1, nu_r)
            k3 = f(x + h / 2 * k2, nu_r); k4 = f(x + h * k3, nu_r)
            x = x + h / 6 * (k1 + 2 * k2 + 2 * k3 + k4)
            t += h
        for tm in marks:  # left limit at the end of this maneuver
            if abs(t - tm) < 1e-9 and tm not in out:
                out[tm] = x.copy()
    return np.array([out[np.round(tm, 9)][3:6] for tm in times])


def noiseless(veh):
    return uj.Vehicle(veh.damping, veh.input_matrix, 0 * veh.noise, veh.gains,
                      veh.feedforward_inverse, veh.model_damping)


def test_noiseless_paths_match_numpy_rk4_and_converge_with_dt(tank, paper):
    veh = noiseless(tank)
    times = np.array([5.0, 10.0, 14.5, 20.0, 30.0])
    ref = numpy_rk4(veh, paper, times, 1e-3)
    errs = []
    for dt in [0.1, 0.05]:
        s = uj.simulate(veh, paper, times, jax.random.key(0), 1, dt=dt)
        errs.append(np.max(np.abs(np.asarray(s.pose[0]) - ref)))
    assert errs[1] < 1e-4
    # Heun is second order: halving dt cuts the error by about four.
    assert errs[1] < errs[0] / 3


def test_small_noise_statistics_match_the_closed_form():
    """Linear regime: exact feedforward (d = 0), one turning maneuver (no transition
    kick), small noise. The mean error stays zero and the linearisation is exact to
    first order, so the sample moments must match propagate within statistical bounds."""
    veh = fully_actuated(seed=2, noise_scale=1e-6)
    veh = uj.Vehicle(veh.damping, veh.input_matrix, veh.noise, veh.gains,
                     np.linalg.inv(np.asarray(veh.input_matrix)))  # b̂_inv = b⁻¹, â = a
    plan = uj.Plan([[0.4, 0.0, 0.2]], [8.0])
    times = np.array([2.0, 4.0, 6.0, 8.0])
    n = 8000
    s = uj.simulate(veh, plan, times, jax.random.key(1), n, dt=0.02)
    ref = uj.propagate(veh, plan, times)
    local = np.asarray(s.local)
    var = local.var(0)
    var_ref = np.asarray(ref.cov).diagonal(axis1=-2, axis2=-1)
    # Sample variance: relative standard error √(2/n) ≈ 1.6 %; 5 standard errors.
    assert np.max(np.abs(var / var_ref - 1)) < 5 * np.sqrt(2 / n)
    # Mean: zero within 5 standard errors.
    assert np.all(np.abs(local.mean(0)) < 5 * np.sqrt(var_ref / n))
    # The full covariance too: off-diagonal terms within 5 standard errors of a sample
    # covariance, √((σᵢ²σⱼ² + σᵢⱼ²)/n).
    cov = np.einsum("ski,skj->kij", local - local.mean(0), local - local.mean(0)) / n
    cov_ref = np.asarray(ref.cov)
    se = np.sqrt((var_ref[:, :, None] * var_ref[:, None, :] + cov_ref**2) / n)
    assert np.all(np.abs(cov - cov_ref) < 5 * se)


def test_paper_plan_cross_track_std_within_a_few_percent(tank, paper):
    times = np.array([8.0, 15.0, 25.0, 30.0])
    s = uj.simulate(tank, paper, times, jax.random.key(2), 3000, dt=0.05)
    std = np.asarray(s.local[..., 4]).std(0)
    ref = np.asarray(uj.propagate(tank, paper, times).cross_track_std)
    # The method's own linearisation plus 1.3 % sampling error (NOTES.md: a few percent).
    assert np.max(np.abs(std / ref - 1)) < 0.06
    assert s.pose.shape == (3000, 4, 3)


def test_chunks_equal_one_batch(tank, paper):
    times = [5.0, 30.0]
    a = uj.simulate(tank, paper, times, jax.random.key(3), 10, dt=0.1, chunk_size=4)
    b = uj.simulate(tank, paper, times, jax.random.key(3), 10, dt=0.1)
    assert a.local.shape == (10, 2, 6) and a.pose.shape == (10, 2, 3)
    np.testing.assert_allclose(a.local, b.local, rtol=1e-12, atol=1e-15)
    np.testing.assert_allclose(a.pose, b.pose, rtol=1e-12, atol=1e-15)
    assert float(np.std(np.asarray(a.local[:, 1, 4]))) > 0  # the paths differ


def test_bad_input(tank, paper):
    key = jax.random.key(0)
    with pytest.raises(ValueError, match="num_samples must be a positive int"):
        uj.simulate(tank, paper, [1.0], key, 0)
    with pytest.raises(ValueError, match="dt must be > 0"):
        uj.simulate(tank, paper, [1.0], key, 5, dt=0.0)
    with pytest.raises(ValueError, match="at most the shortest maneuver"):
        uj.simulate(tank, paper, [1.0], key, 5, dt=11.0)
    with pytest.raises(ValueError, match="times must be finite and lie in"):
        uj.simulate(tank, paper, [31.0], key, 5)
    with pytest.raises(TypeError, match="unbatched"):
        uj.simulate(tank, uj.Plan(np.zeros((2, 3, 3)), np.ones((2, 3))), [1.0], key, 5)
