"""The extended propagation (linearised about the nonlinear mean path), against an
independent numpy/solve_ivp integration of its ODEs, the paper's closed form where they
must agree, and the nonlinear Monte Carlo where they must not."""

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from conftest import fully_actuated

import uncertainty_jax as uj
from _reference import a0_d_w, ekf_ode_moments, local_drift_np
from uncertainty_jax._dynamics import error_dynamics
from uncertainty_jax._nonlinear import local_drift, local_jacobian_t


@pytest.mark.parametrize("make", [uj.towing_tank, fully_actuated,
                                  lambda: uj.towing_tank_estimated(jnp.array([1.0, -0.5, 0.3]))],
                         ids=["tank", "fully actuated", "model error"])
def test_drift_linearises_to_the_papers_coefficients(make):
    """At e₀ = 0 the autodiff Jacobian of the nonlinear drift is A₀ (27) and the drift is
    d (39), (43); away from 0 the drift is the hand-written one."""
    veh = make()
    vel = jnp.array([0.3, 0.02, 0.2])
    a0, d, _ = error_dynamics(veh, vel)
    zero = jnp.zeros(6)
    trim = veh.trim(vel)
    np.testing.assert_allclose(local_jacobian_t(veh, trim, vel, zero).T, a0, atol=1e-12)
    np.testing.assert_allclose(local_drift(veh, trim, vel, zero), d, atol=1e-14)
    ref_a0, ref_d, _ = a0_d_w(veh, np.asarray(vel))
    np.testing.assert_allclose(a0, ref_a0, atol=1e-12)
    e = np.array([0.05, -0.03, 0.02, 0.1, -0.2, 0.4])
    np.testing.assert_allclose(local_drift(veh, trim, vel, jnp.asarray(e)),
                               local_drift_np(veh, vel, e), atol=1e-13)
    # The transposed Jacobian the extended step uses, against central differences of the
    # numpy drift.
    step = 1e-6
    fd = np.stack([(local_drift_np(veh, vel, e + step * ei)
                    - local_drift_np(veh, vel, e - step * ei)) / (2 * step)
                   for ei in np.eye(6)])  # row i: ∂F/∂e_i
    np.testing.assert_allclose(local_jacobian_t(veh, trim, vel, jnp.asarray(e)), fd, atol=1e-8)


def test_matches_the_moment_odes_integrated_independently(tank, paper):
    """Against solve_ivp (DOP853, rtol 1e-10) on the moment ODEs of the module docstring
    (third-moment closure; the reference takes ∂²F and ∂³F by hand): the second-order
    steps on 0.1 s agree to ~6e-5 m in the mean and ~5e-4 in the std. The mean converges
    at second order; the std to within 3e-4 of the ODEs, the share of the library's
    differences at one σ against the exact derivatives."""
    times = np.linspace(0.0, 30.0, 121)
    ref_m, ref_c = ekf_ode_moments(tank, paper.velocities, paper.durations, times)
    out = uj.propagate(tank, paper, times, linearization="mean")
    assert bool(out.valid)
    np.testing.assert_allclose(out.mean, ref_m, atol=1e-4)

    def std(c):
        return np.sqrt(np.diagonal(np.asarray(c)[1:], axis1=1, axis2=2))

    np.testing.assert_allclose(std(out.cov), std(ref_c), rtol=1e-3)
    # Times in any order, off the internal grid; a 4x finer grid is 16x closer (order 2).
    perm = np.random.default_rng(0).permutation(times.size)
    fine = uj.propagate(tank, paper, times[perm], linearization="mean", num_steps=1201)
    inv = np.argsort(perm)
    e_coarse = np.abs(np.asarray(out.mean) - ref_m).max()
    e_fine = np.abs(np.asarray(fine.mean[inv]) - ref_m).max()
    assert e_fine < e_coarse / 10, (e_coarse, e_fine)
    np.testing.assert_allclose(std(fine.cov[inv]), std(ref_c), rtol=5e-4)


def test_the_closure_on_a_straight_plan_and_its_small_noise_limit(tank):
    """A straight plan at one speed, without model error, keeps m ≡ 0, where both
    linearisations are the same. The covariance is then the closed form's plus the
    third-moment closure's share, which the ODEs have (3.8 % of the along-track std
    here: products of two error states, ψ_e·v_e, force it) and which vanishes with the
    noise, in proportion to W; the steps converge to the ODEs at second order, across
    maneuver ends and zero-duration padding. The mean differs from the closed form by the
    curvature correction δ alone (cos ψ_e < 1 shortens the progress by about
    ½ u_r Σ_ψψ per second); without noise δ = 0 and the moments are the closed form's."""
    plan = uj.Plan([[0.3, 0.0, 0.0], [0.3, 0.0, 0.0], [0.3, 0.0, 0.0]], [4.0, 3.3, 0.0])
    times = np.array([0.0, 1.234, 4.0, 4.0001, 7.3])

    def std(c):
        return np.sqrt(np.diagonal(np.asarray(c)[1:], axis1=1, axis2=2))

    effects = []
    for scale in (1.0, 0.01):
        vehicle = dataclasses.replace(tank, noise=tank.noise * scale)
        exact = uj.propagate(vehicle, plan, times)
        ext = uj.propagate(vehicle, plan, times, linearization="mean", num_steps=17)
        finer = uj.propagate(vehicle, plan, times, linearization="mean", num_steps=65)
        np.testing.assert_allclose(ext.reference, exact.reference, atol=1e-12)
        ref_m, ref_c = ekf_ode_moments(vehicle, plan.velocities, plan.durations, times)
        effect = np.abs(std(exact.cov) / std(ref_c) - 1).max()
        err = np.abs(std(ext.cov) / std(ref_c) - 1).max()
        err_finer = np.abs(std(finer.cov) / std(ref_c) - 1).max()
        assert err < 0.3 * effect and err_finer < err / 10, (effect, err, err_finer)
        shift = np.asarray(ext.mean - exact.mean)
        assert np.abs(shift).max() > 1e-4 * scale  # the correction is there, and it is δ
        m_err = np.abs(np.asarray(ext.mean) - ref_m).max()
        assert m_err < 5e-5 * scale
        assert np.abs(np.asarray(finer.mean) - ref_m).max() < m_err / 10, m_err
        effects.append(effect)
    assert effects[0] > 0.03 and effects[1] == pytest.approx(0.01 * effects[0], rel=0.1)
    quiet = dataclasses.replace(tank, noise=jnp.zeros((3, 3)))
    for field in ("mean", "cov"):
        np.testing.assert_allclose(getattr(uj.propagate(quiet, plan, times, linearization="mean",
                                                        num_steps=17), field),
                                   getattr(uj.propagate(quiet, plan, times), field), atol=1e-12)


@pytest.mark.slow
def test_batches_jit_and_derivatives(tank, paper):
    vel = np.stack([paper.velocities] * 3)
    dur = np.asarray(paper.durations) * np.array([[1.0], [0.83], [1.17]])
    times = dur.sum(-1, keepdims=True) * np.array([0.2, 0.55, 0.9])
    out = uj.propagate(tank, uj.Plan(vel, dur), times, linearization="mean", num_steps=201)
    for i in range(3):
        one = uj.propagate(tank, uj.Plan(vel[i], dur[i]), times[i], linearization="mean",
                           num_steps=201)
        np.testing.assert_allclose(out.cov[i], one.cov, rtol=1e-12, atol=1e-15)
    jitted = jax.jit(lambda d: uj.propagate(tank, uj.Plan(vel, d), times,
                                            linearization="mean", num_steps=201).cov)(dur)
    np.testing.assert_allclose(jitted, out.cov, rtol=1e-12, atol=1e-15)

    def var(d):
        return uj.propagate(tank, uj.Plan(paper.velocities, d), [24.33], linearization="mean",
                            num_steps=301).cov[0, 4, 4]

    d0 = jnp.asarray([10.02, 9.97, 10.01])  # grid times off the maneuver ends
    g = np.asarray(jax.grad(var)(d0))
    h = 1e-5
    fd = [(float(var(d0.at[i].add(h))) - float(var(d0.at[i].add(-h)))) / (2 * h)
          for i in range(3)]
    np.testing.assert_allclose(g, fd, rtol=1e-4, atol=1e-8)
    gv = jax.grad(lambda v: uj.propagate(tank, uj.Plan(v, d0), [24.33], linearization="mean",
                                         num_steps=301).mean[0, 4])(paper.velocities)
    assert np.all(np.isfinite(gv)) and abs(float(gv[1, 2])) > 0


def test_float32(tank, paper):
    times = np.linspace(0.0, 30.0, 31)
    f32 = lambda t: jax.tree.map(lambda x: jnp.asarray(x, jnp.float32), t)  # noqa: E731
    p64 = uj.propagate(tank, paper, times, linearization="mean")
    p32 = uj.propagate(f32(tank), f32(paper), times.astype(np.float32),
                       linearization="mean")
    assert p32.cov.dtype == jnp.float32
    np.testing.assert_allclose(p32.cross_track_std[1:], p64.cross_track_std[1:], rtol=1e-3)
    np.testing.assert_allclose(p32.mean[:, 4], p64.mean[:, 4], atol=1e-4)


def test_bad_input_and_a_vehicle_that_cannot_follow(tank, paper):
    with pytest.raises(ValueError, match=r"linearization must be one of \('mean', 'sigma', 'reference'\)"):
        uj.propagate(tank, paper, [1.0], linearization="ekf")
    with pytest.raises(ValueError, match="linearization must be one of"):
        uj.pass_probability(tank, paper, [uj.Segment([4.48, 0.0], [4.48, 2.5])],
                            linearization="about")
    with pytest.raises(ValueError, match="num_steps"):
        uj.propagate(tank, paper, [1.0], linearization="mean", num_steps=2)
    # A yaw rate the rudder cannot hold: the mean heading error leaves ±π/2, where the
    # model of a vehicle following its reference no longer holds. Flagged, never a number.
    spin = uj.Plan([[0.3, 0.0, 0.0], [0.3, 0.0, 4.0]], [2.0, 6.0])
    out = uj.propagate(tank, spin, [1.0], linearization="mean")  # flagged from the grid
    assert not bool(out.valid) and np.all(np.isnan(out.mean))
    assert int(out.result) == uj.RESULTS.heading_out_of_range
    p = uj.pass_probability(tank, spin, [uj.Segment([4.0, 0.0], [4.0, 1.0])])
    assert np.isnan(float(p))


@pytest.mark.slow
def test_follows_the_nonlinear_plant_in_the_turn(tank, paper):
    """Against the nonlinear Monte Carlo, in and after the turn of plan (48): the mean
    path within 3 mm (the paper's linearisation is 10-15 mm off), the cross-track std
    within 2 % (noise-driven nonlinearity leaves ~1.3 %), both closer than the paper's."""
    times = np.linspace(12.0, 26.0, 15)
    n = 10000
    runs = uj.simulate(tank, paper, times, jax.random.key(11), n, dt=0.01)
    mc_mean, mc_cov = (np.asarray(x) for x in runs.statistics())
    ext = uj.propagate(tank, paper, times, linearization="mean")
    ref = uj.propagate(tank, paper, times)
    se = np.sqrt(mc_cov[:, 4, 4] / n)
    err_ext = np.abs(np.asarray(ext.mean[:, 4]) - mc_mean[:, 4])
    err_ref = np.abs(np.asarray(ref.mean[:, 4]) - mc_mean[:, 4])
    assert np.all(err_ext < 0.003 + 4 * se), err_ext
    assert err_ref.max() > 0.01 and err_ext.max() < 0.3 * err_ref.max()
    std_mc = np.sqrt(mc_cov[:, 4, 4])
    rel_ext = np.abs(np.asarray(ext.cross_track_std) / std_mc - 1)
    rel_ref = np.abs(np.asarray(ref.cross_track_std) / std_mc - 1)
    # The std's own sampling error is 1/sqrt(2n) = 0.7 % relative.
    assert rel_ext.max() < 0.02 + 4 / np.sqrt(2 * n), rel_ext
    assert rel_ext.max() < rel_ref.max()


@pytest.mark.slow
def test_pass_probability_follows_the_nonlinear_plant(tank, paper):
    """The Table I wall: the default (extended) P_pass is within 0.01 of the nonlinear
    Monte Carlo (plus its sampling error), where the paper's linearisation is ~0.05 low."""
    wall = uj.Segment([4.45, 1.0], [4.45, 3.4])
    n = 20000
    runs = uj.simulate(tank, paper, np.linspace(0.0, 30.0, 1501), jax.random.key(12), n,
                       dt=0.01)
    frac = float(runs.pass_fraction([wall]))
    se = np.sqrt(frac * (1 - frac) / n)
    p = float(uj.pass_probability(tank, paper, [wall]))
    p_ref = float(uj.pass_probability(tank, paper, [wall], linearization="reference"))
    assert abs(p - frac) < 0.01 + 3 * se, (p, frac, se)
    assert frac - p_ref > 0.03


@pytest.mark.parametrize("name", ["tank", "fully actuated", "otter"])
def test_closure_terms_against_independent_derivatives(name):
    """The pieces of the third-moment closure (``_extended``), each against a reference
    that does not share its code: the drift's Hessian by its differences against
    central second differences of the hand-written numpy drift (a :class:`Vehicle`), and
    (the Otter, whose every state couples) against the documented differences written
    out pair by pair and, loosely, ``jax.hessian`` (its cross-flow drag's curvature
    varies within the steps); the PSD Cholesky factor against numpy's (full rank) and as
    a square root with zero columns (rank deficient); the curvature drift's slope
    against central differences of its value."""
    from uncertainty_jax._extended import (HESSIAN_FLOOR, cholesky_psd,
                                           curvature_and_slope, curvature_drift,
                                           drift_hessian)

    veh = {"tank": uj.towing_tank, "fully actuated": fully_actuated, "otter": uj.otter}[name]()
    if name == "otter":
        vel = jnp.array([[1.5, 0.0, 0.0], [1.4, 0.0, 0.12]])
        e = np.array([0.08, -0.05, 0.02, 0.3, -0.4, 0.2])
    else:
        vel = jnp.array([[0.3, 0.02, 0.2], [0.25, 0.0, -0.1]])
        e = np.array([0.05, -0.03, 0.02, 0.1, -0.2, 0.4])
    trims = veh.trim(vel)
    eye = np.eye(6)
    # At a vanishing spread the steps are HESSIAN_FLOOR = 1e-3: truncation O(1e-6).
    tiny = 1e-14 * jnp.eye(6)
    hess = np.asarray(jax.jit(lambda x, c: drift_hessian(veh, trims, vel, 1, x, c))(
        jnp.asarray(e), tiny))
    if name == "otter":
        drift = jax.jit(jax.vmap(lambda x: local_drift(veh, trims.at(1), vel[1], x)))
        step = np.sqrt(np.diagonal(np.asarray(tiny)) + HESSIAN_FLOOR**2)
        pts, where = [e], {}
        for a in range(6):
            for b in range(a, 6):
                for sign in (1, -1):
                    where[a, b, sign] = len(pts)
                    pts.append(e + sign * (step[a] * eye[a] + (step[b] * eye[b] if b != a
                                                                 else 0.0)))
        f = np.asarray(drift(jnp.asarray(np.array(pts))))
        ref = np.empty((6, 6, 6))
        for a in range(6):
            for b in range(6):
                lo, hi = min(a, b), max(a, b)
                pa = f[where[a, a, 1]] + f[where[a, a, -1]] - 2 * f[0]
                if a == b:
                    ref[:, a, b] = pa / step[a] ** 2
                else:
                    pb = f[where[b, b, 1]] + f[where[b, b, -1]] - 2 * f[0]
                    ref[:, a, b] = (f[where[lo, hi, 1]] + f[where[lo, hi, -1]] - 2 * f[0]
                                    - pa - pb) / (2 * step[a] * step[b])
        exact = np.asarray(jax.jit(jax.hessian(
            lambda x: local_drift(veh, trims.at(1), vel[1], x)))(jnp.asarray(e)))
        np.testing.assert_allclose(hess, exact, atol=0.03 * np.max(np.abs(exact)))
        np.testing.assert_allclose(hess, ref, rtol=1e-9, atol=1e-9 * np.max(np.abs(ref)))
    else:
        h = 1e-4
        fd = lambda x: local_drift_np(veh, np.asarray(vel[1]), x)  # noqa: E731
        ref = np.empty((6, 6, 6))
        for a in range(6):
            for b in range(6):
                pa, pb = h * eye[a], h * eye[b]
                ref[:, a, b] = (fd(e + pa + pb) - fd(e + pa - pb) - fd(e - pa + pb)
                                + fd(e - pa - pb)) / (4 * h * h)
        np.testing.assert_allclose(hess, ref, atol=2e-5 * max(1.0, np.max(np.abs(ref))))
    assert np.max(np.abs(ref)) > 0.05  # the kinematics' curvature at least
    np.testing.assert_array_equal(hess, np.swapaxes(hess, 1, 2))

    rng = np.random.default_rng(3)
    factor = jax.jit(cholesky_psd)
    for rank in (6, 3):
        a = rng.normal(size=(6, rank))
        s = 1e-3 * a @ a.T
        lower = np.asarray(factor(jnp.asarray(s)))
        assert np.all(np.triu(lower, 1) == 0.0)
        np.testing.assert_allclose(lower @ lower.T, s, atol=1e-15)
        if rank == 6:
            np.testing.assert_allclose(lower, np.linalg.cholesky(s), rtol=1e-10, atol=1e-15)
        else:
            assert np.sum(np.all(lower == 0.0, axis=0)) == 6 - rank

    a = rng.normal(size=(6, 6))
    cov = jnp.asarray(1e-3 * (a @ a.T + np.eye(6)) / 6)
    mid = jnp.asarray(e)
    c, slope_t = jax.jit(lambda m: curvature_and_slope(veh, trims, vel, 1, m, cov))(mid)
    value = jax.jit(jax.vmap(lambda m: curvature_drift(veh, trims, vel, 1, m, cov, cov)))
    np.testing.assert_allclose(c, value(mid[None])[0], rtol=1e-13, atol=1e-16)
    h = 1e-6
    plus, minus = value(mid + h * jnp.eye(6)), value(mid - h * jnp.eye(6))
    fd = (np.asarray(plus) - np.asarray(minus)) / (2 * h)  # row i: ∂c/∂m_i
    np.testing.assert_allclose(slope_t, fd, atol=1e-6 * max(1.0, np.max(np.abs(fd))))


def test_principal_root_derivative_rule():
    """The sigma points' square root (``_extended.principal_root``): its derivative rule
    against central differences of an unscented average (which does not depend on the
    signs ``eigh`` gives the axes), and finite where ``eigh``'s own rule is not: at Σ = 0
    (the plan's start) and at repeated eigenvalues."""
    from uncertainty_jax._extended import principal_root, sigma_points

    rng = np.random.default_rng(0)
    a = rng.normal(size=(6, 6))
    cov = 0.1 * a @ a.T
    mean = rng.normal(size=6)
    t = rng.normal(size=(6, 6))
    t = t + t.T

    def average(c):
        pts = sigma_points(mean, c)
        f = jnp.stack([jnp.sin(pts[:, 0]) * pts[:, 1], jnp.cos(pts[:, 5]) * pts[:, 3] ** 2,
                       jnp.exp(0.3 * pts[:, 2]) * pts[:, 4]], -1)
        return jnp.mean(f, axis=0)

    _, tangent = jax.jvp(average, (cov,), (t,))
    h = 1e-5
    fd = (average(cov + h * t) - average(cov - h * t)) / (2 * h)
    np.testing.assert_allclose(tangent, fd, rtol=1e-6, atol=1e-9)
    cotangent = jax.grad(lambda c: average(c)[1])(cov)
    assert float(jnp.sum(cotangent * t)) == pytest.approx(float(tangent[1]), rel=1e-12)
    for c, dc in ((jnp.zeros((6, 6)), jnp.zeros((6, 6))), (0.2 * jnp.eye(6), t)):
        _, d_root = jax.jvp(principal_root, (c,), (dc,))
        assert bool(jnp.all(jnp.isfinite(d_root)))
    _, d_root = jax.jvp(principal_root, (jnp.zeros((6, 6)),), (jnp.zeros((6, 6)),))
    assert float(jnp.max(jnp.abs(d_root))) == 0.0


@pytest.mark.slow
def test_sigma_linearization_derivatives_by_forward_mode(tank, paper):
    """``jax.jacfwd`` of ``propagate(..., linearization="sigma")`` (NaN before the rule
    above) equals ``jax.jacrev`` and central differences."""
    total = float(paper.total_duration)

    def moments(vel):
        out = uj.propagate(tank, uj.Plan(vel, paper.durations),
                           jnp.array([0.6 * total, total]), linearization="sigma")
        return jnp.concatenate([out.mean.ravel(), out.cov.ravel()])

    x = jnp.asarray(paper.velocities)
    fwd, rev = jax.jacfwd(moments)(x), jax.jacrev(moments)(x)
    assert bool(jnp.all(jnp.isfinite(fwd)))
    np.testing.assert_allclose(fwd, rev, rtol=1e-9, atol=1e-12 * float(jnp.max(jnp.abs(rev))))
    d = jnp.asarray(np.random.default_rng(1).normal(size=x.shape)) * jnp.array([1.0, 0.0, 1.0])
    h = 1e-6
    fd = (moments(x + h * d) - moments(x - h * d)) / (2 * h)
    np.testing.assert_allclose(jnp.tensordot(fwd, d, 2), fd, rtol=1e-5,
                               atol=1e-7 * float(jnp.max(jnp.abs(fd))))


def test_sigma_points_match_their_moment_odes_integrated_independently(tank, paper):
    """``linearization="sigma"`` against solve_ivp on ṁ = F(m), Σ̇ = ĀΣ + ΣĀᵀ + W with Ā
    the numpy average of central-difference Jacobians over the unscented points of Σ;
    and it differs from ``"mean"`` by more than that (the comparison can fail)."""
    times = np.linspace(0.0, 30.0, 31)
    ref_m, ref_c = ekf_ode_moments(tank, paper.velocities, paper.durations, times,
                                   rtol=1e-8, atol=1e-12, sigma=True)
    out = uj.propagate(tank, paper, times, linearization="sigma")
    mean = uj.propagate(tank, paper, times, linearization="mean")
    assert bool(out.valid)
    np.testing.assert_allclose(out.mean, ref_m, atol=1e-4)
    idx = [3, 4, 5]
    std, ref_std = np.sqrt(out.cov[1:, idx, idx]), np.sqrt(ref_c[1:, idx, idx])
    np.testing.assert_allclose(std, ref_std, rtol=1e-3)
    gap = np.max(np.abs(np.sqrt(mean.cov[1:, idx, idx]) / ref_std - 1))
    assert gap > 1e-2, gap
