import control
import jax
import jax.numpy as jnp
import numpy as np

import uncertainty_jax as uj
from _reference import a0_d_w, expm_loop_final, ode_moments, y2y1_cov
from conftest import fully_actuated

EPS64 = float(jnp.finfo(jnp.float64).eps)


def rel_err(x, ref):
    x, ref = np.asarray(x), np.asarray(ref)
    return np.max(np.abs(x - ref)) / np.max(np.abs(ref))


def check_against_ode(vehicle, plan, times, mean0=None, cov0=None, tol=1e-8):
    out = uj.propagate(vehicle, plan, times, mean0, cov0)
    assert bool(out.valid)
    m_ref, c_ref = ode_moments(vehicle, plan.velocities, plan.durations, times, mean0, cov0)
    # solve_ivp at rtol 1e-11 is the weaker side of this comparison; 1e-8 leaves room
    # for its error accumulated over a few hundred steps.
    assert rel_err(out.mean, m_ref) < tol
    assert rel_err(out.cov, c_ref) < tol
    return out


def test_paper_plan_matches_ode(tank, paper):
    times = np.linspace(0.0, 30.0, 61)
    check_against_ode(tank, paper, times)


def test_fully_actuated_coupled_correlated_with_initial_moments():
    veh = fully_actuated(seed=3)
    plan = uj.Plan([[0.4, 0.05, 0.0], [0.5, -0.02, 0.3], [0.3, 0.0, -0.2], [0.45, 0.0, 0.1]],
                   [4.0, 7.5, 3.0, 6.0])
    rng = np.random.default_rng(7)
    l = rng.standard_normal((6, 6))
    mean0 = 0.1 * rng.standard_normal(6)
    cov0 = 1e-2 * (l @ l.T)
    times = np.sort(rng.uniform(0, 20.5, 40))
    out = check_against_ode(veh, plan, times, mean0, cov0)
    assert np.all(np.abs(np.asarray(out.mean)) > 0)  # forcing and initial mean both act


def stiff_vehicle():
    """Fully actuated with fast LQR poles: eigenvalues down to about −30 s⁻¹."""
    a = -np.diag([0.04, 0.3, 0.3])
    b = np.eye(3)
    k = uj.design_gains(a, b, 1e3 * np.eye(6), 1.0 * np.eye(3), np.array([0.3, 0.0, 0.0]))
    return uj.Vehicle(a, b, 1e-3 * np.eye(3), k, np.eye(3))


def test_stiff_long_maneuvers_match_ode_and_lyapunov():
    veh = stiff_vehicle()
    a0, d, w = a0_d_w(veh, [0.3, 0.0, 0.1])
    lam = np.linalg.eigvals(a0)
    assert lam.real.min() < -8  # the regime where the paper's forms fail (NOTES.md)
    # |λ| T is in the thousands over a 300 s maneuver.
    plan = uj.Plan([[0.3, 0.0, 0.1], [0.3, 0.0, 0.0]], [300.0, 10.0])
    times = np.array([0.0, 0.5, 5.0, 150.0, 300.0, 300.5, 310.0])
    out = check_against_ode(veh, plan, times)
    # At the end of a long maneuver the covariance is the Lyapunov steady state.
    steady = control.lyap(a0, w)
    assert rel_err(out.cov[4], steady) < 1e-10
    # Covariances stay symmetric PSD.
    assert np.min(np.linalg.eigvalsh(np.asarray(out.cov[1:]))) > -1e-12


def test_paper_forms_fail_where_ours_holds():
    """Documents the trap: Y₂Y₁⁻¹ (35) is wrong for λ ≈ −30, T = 10 s, ours is not."""
    veh = stiff_vehicle()
    a0, d, w = a0_d_w(veh, [0.3, 0.0, 0.0])
    steady = control.lyap(a0, w)
    ours = uj.propagate(veh, uj.Plan([[0.3, 0.0, 0.0]], [10.0]), [10.0]).cov[0]
    assert rel_err(ours, steady) < 1e-9
    # Y₁ is numerically singular here: numpy <= 2.4 inverts it into a wrong finite
    # number, numpy 2.5 raises. Either way the paper's form fails.
    try:
        paper = y2y1_cov(a0, w, np.zeros((6, 6)), 10.0)
    except np.linalg.LinAlgError:
        return
    assert not rel_err(paper, steady) < 1e-3


def test_y2y1_form_where_well_conditioned(tank):
    a0, d, w = a0_d_w(tank, [0.3, 0.0, 0.25])
    rng = np.random.default_rng(2)
    l = rng.standard_normal((6, 6))
    cov0 = 1e-3 * l @ l.T
    for tau in [0.1, 0.5, 1.0]:
        ref = y2y1_cov(a0, w, cov0, tau)
        out = uj.propagate(tank, uj.Plan([[0.3, 0.0, 0.25]], [1.0]), [tau], initial_cov=cov0)
        assert rel_err(out.cov[0], ref) < 1e-11


def test_unstable_closed_loop_grows_and_is_reported():
    veh = fully_actuated(seed=1)
    unstable = uj.Vehicle(veh.damping, veh.input_matrix, veh.noise, -0.5 * veh.gains,
                          veh.feedforward_inverse, veh.model_damping)
    a0, _, _ = a0_d_w(unstable, [0.4, 0.0, 0.1])
    assert np.linalg.eigvals(a0).real.max() > 0.1
    plan = uj.Plan([[0.4, 0.0, 0.1], [0.3, 0.0, 0.0]], [8.0, 6.0])
    times = np.linspace(0, 14, 15)
    out = check_against_ode(unstable, plan, times, tol=1e-7)
    var = np.asarray(out.cov[:, 4, 4])
    assert var[-1] > 100 * var[2]
    assert int(out.result) == uj.RESULTS.successful
    # Long enough, the moments overflow: reported, with the overflowed values kept.
    long = uj.propagate(unstable, uj.Plan(plan.velocities, [8.0, 4000.0]), [4008.0])
    assert int(long.result) == uj.RESULTS.nonfinite and not bool(long.valid)
    assert not np.all(np.isfinite(np.asarray(long.cov)))


def test_final_time_matches_expm_loop(tank):
    rng = np.random.default_rng(0)
    for _ in range(5):
        vel = np.stack([rng.uniform(0.1, 0.5, 3), rng.uniform(-0.05, 0.05, 3),
                        rng.uniform(-0.3, 0.3, 3)], -1)
        # Van Loan's exponential of −A₀ loses digits like e^{|λ|T}; keep T short enough
        # (|λ|T < 5) for scipy's expm to be an exact reference.
        dur = rng.uniform(0.2, 1.5, 3)
        m_ref, c_ref = expm_loop_final(tank, vel, dur)
        out = uj.propagate(tank, uj.Plan(vel, dur), [dur.sum()])
        assert rel_err(out.mean[0], m_ref) < 1e3 * EPS64
        assert rel_err(out.cov[0], c_ref) < 1e3 * EPS64


def test_boundary_times_are_left_limits(tank, paper):
    out = uj.propagate(tank, paper, [10.0, 10.0 + 1e-9, 30.0])
    # Across the boundary the position error and covariance are continuous, the
    # velocity error jumps by −Δν_r = −[0, 0, 0.25] (44)-(45).
    jump = np.asarray(out.mean[1] - out.mean[0])
    assert abs(jump[2] + 0.25) < 1e-6
    assert np.max(np.abs(jump[3:])) < 1e-8
    assert rel_err(out.cov[1], out.cov[0]) < 1e-7


def test_zero_duration_padding_is_inert(tank, paper):
    ref = uj.propagate(tank, paper, np.linspace(0, 30, 13))
    padded = uj.Plan(jnp.concatenate([paper.velocities, jnp.array([[1.0, 0.5, -0.3]] * 2)]),
                     jnp.concatenate([paper.durations, jnp.zeros(2)]))
    out = uj.propagate(tank, padded, np.linspace(0, 30, 13))
    for a, b in [(out.mean, ref.mean), (out.cov, ref.cov), (out.reference, ref.reference)]:
        np.testing.assert_allclose(np.asarray(a), np.asarray(b), rtol=0, atol=1e-15)
    # An inner zero-duration maneuver composes its two jumps into one.
    split = uj.Plan([[0.3, 0, 0], [2.0, 0.1, 0.4], [0.3, 0, 0.25], [0.3, 0, 0]], [10, 0, 10, 10])
    out = uj.propagate(tank, split, [25.0])
    assert rel_err(out.cov, uj.propagate(tank, paper, [25.0]).cov) < 1e-13
    assert rel_err(out.mean, uj.propagate(tank, paper, [25.0]).mean) < 1e-13


def test_unsorted_times(tank, paper):
    t = np.array([25.0, 3.0, 17.0, 0.0, 30.0, 9.5])
    out = uj.propagate(tank, paper, t)
    order = np.argsort(t)
    srt = uj.propagate(tank, paper, t[order])
    np.testing.assert_allclose(np.asarray(out.cov)[order], np.asarray(srt.cov), atol=1e-15)


def test_global_frame(tank, paper):
    out = uj.propagate(tank, paper, np.linspace(0, 30, 7))
    for k in range(7):
        psi = float(out.reference[k, 2])
        jr = np.eye(6)
        jr[3:, 3:] = [[np.cos(psi), -np.sin(psi), 0], [np.sin(psi), np.cos(psi), 0], [0, 0, 1]]
        np.testing.assert_allclose(np.asarray(out.mean_global[k]), jr @ np.asarray(out.mean[k]),
                                   atol=1e-15)
        np.testing.assert_allclose(np.asarray(out.cov_global[k]),
                                   jr @ np.asarray(out.cov[k]) @ jr.T, atol=1e-15)


def test_reference_pose_matches_ode(paper, tank):
    from scipy.integrate import solve_ivp

    def rhs(t, eta):
        j = min(int(t // 10), 2)
        u, v, r = np.asarray(paper.velocities[j])
        c, s = np.cos(eta[2]), np.sin(eta[2])
        return [c * u - s * v, s * u + c * v, r]

    t = np.linspace(0, 30, 31)
    sol = solve_ivp(rhs, (0, 30), [0, 0, 0], t_eval=t, rtol=1e-12, atol=1e-12, max_step=0.05)
    out = uj.propagate(tank, paper, t)
    np.testing.assert_allclose(np.asarray(out.reference), sol.y.T, atol=1e-9)


def test_batch_broadcasting(tank):
    rng = np.random.default_rng(4)
    vel = np.stack([rng.uniform(0.1, 0.5, (4, 2, 3)), np.zeros((4, 2, 3)),
                    rng.uniform(-0.3, 0.3, (4, 2, 3))], -1)
    dur = rng.uniform(2, 5, (4, 2, 3))
    times = np.linspace(0, 6, 5)
    out = uj.propagate(tank, uj.Plan(vel, dur), times)
    assert out.mean.shape == (4, 2, 5, 6) and out.cov.shape == (4, 2, 5, 6, 6)
    assert out.reference.shape == (4, 2, 5, 3) and out.valid.shape == (4, 2)
    one = uj.propagate(tank, uj.Plan(vel[2, 1], dur[2, 1]), times)
    np.testing.assert_allclose(np.asarray(out.cov[2, 1]), np.asarray(one.cov), atol=1e-16)
    # Per-plan times broadcast too.
    per = uj.propagate(tank, uj.Plan(vel, dur), np.broadcast_to(times, (4, 2, 5)))
    np.testing.assert_allclose(np.asarray(per.cov), np.asarray(out.cov), atol=1e-16)


def test_float32_cross_track_std(paper):
    t = np.linspace(0, 30, 31)
    ref = uj.propagate(uj.towing_tank(), paper, t).cross_track_std
    v32 = jax.tree_util.tree_map(lambda x: x.astype(jnp.float32), uj.towing_tank())
    p32 = jax.tree_util.tree_map(lambda x: x.astype(jnp.float32), paper)
    out = uj.propagate(v32, p32, t.astype(np.float32))
    assert out.cov.dtype == jnp.float32
    std = np.asarray(out.cross_track_std)
    assert np.max(np.abs(std[1:] - ref[1:]) / ref[1:]) < 1e-3


def test_uniform_grid_path_equals_general_path(tank):
    """Evenly spaced times take a cheaper path (two operators per maneuver), sorted times
    skip the sort; both must agree with the general per-time path, also on shuffled
    times."""
    from uncertainty_jax._propagate import _propagate_flat
    rng = np.random.default_rng(5)
    vel = np.stack([rng.uniform(0.1, 0.5, (6, 4)), rng.uniform(-0.05, 0.05, (6, 4)),
                    rng.uniform(-0.3, 0.3, (6, 4))], -1)
    dur = rng.uniform(0.5, 6, (6, 4))
    dur[2, 1] = 0.0  # an inner zero-duration maneuver
    times = np.linspace(0, 1, 37) * dur.sum(-1, keepdims=True)
    args = (tank, jnp.asarray(vel), jnp.asarray(dur), jnp.asarray(times),
            jnp.zeros((6, 6)), jnp.zeros((6, 6, 6)), (12, 8), False)
    general = _propagate_flat(*args, mode="general")
    for mode in ("uniform", "sorted"):
        fast = _propagate_flat(*args, mode=mode)
        assert bool(np.all(fast.valid))
        for a, b in [(fast.mean, general.mean), (fast.cov, general.cov),
                     (fast.reference, general.reference)]:
            assert rel_err(a, b) < 1e-12
    perm = rng.permutation(times.shape[-1])
    shuffled = _propagate_flat(*args[:3], jnp.asarray(times[:, perm]), *args[4:],
                               mode="general")
    assert rel_err(shuffled.cov, general.cov[:, perm]) < 1e-12
    assert rel_err(shuffled.reference, general.reference[:, perm]) < 1e-12
    # The public function picks the uniform path for such times and matches the ODE.
    out = uj.propagate(tank, uj.Plan(vel[0], dur[0]), times[0])
    m_ref, c_ref = ode_moments(tank, vel[0], dur[0], times[0])
    assert rel_err(out.cov, c_ref) < 1e-8 and rel_err(out.mean, m_ref) < 1e-8


def test_batched_vehicles_broadcast_against_plans(tank, paper):
    """A Vehicle with a leading axis (e.g. one per quadrature node) pairs with the plan
    batch; each slice equals its own unbatched call."""
    noises = np.stack([1e-3 * np.eye(3), 4e-3 * np.eye(3)])
    vehicles = uj.Vehicle(
        np.broadcast_to(tank.damping, (2, 3, 3)), np.broadcast_to(tank.input_matrix, (2, 3, 2)),
        noises, np.broadcast_to(tank.gains, (2, 2, 6)),
        np.broadcast_to(tank.feedforward_inverse, (2, 2, 3)))
    times = np.linspace(0, 30, 7)
    out = uj.propagate(vehicles, paper, times)
    assert out.cov.shape == (2, 7, 6, 6)
    for i in range(2):
        one = uj.Vehicle(tank.damping, tank.input_matrix, noises[i], tank.gains,
                         tank.feedforward_inverse)
        ref = uj.propagate(one, paper, times)
        np.testing.assert_allclose(np.asarray(out.cov[i]), np.asarray(ref.cov), atol=1e-16)
    # Doubling the noise intensity scales the covariance by 4 from zero initial moments.
    assert rel_err(out.cov[1], 4 * np.asarray(out.cov[0])) < 1e-12


def test_small_products_against_numpy():
    """The unsymmetrised products of the extended step against numpy's matmul."""
    from uncertainty_jax._linalg import mtv, transposed_sandwich
    rng = np.random.default_rng(4)
    b, s = rng.normal(size=(5, 6, 6)), rng.normal(size=(5, 6, 6))
    v = rng.normal(size=(5, 6))
    np.testing.assert_allclose(mtv(jnp.asarray(np.swapaxes(b, -1, -2)), jnp.asarray(v)),
                               np.einsum("kij,kj->ki", b, v), rtol=1e-12, atol=1e-12)
    ref = b @ s @ np.swapaxes(b, -1, -2)
    np.testing.assert_allclose(transposed_sandwich(jnp.asarray(np.swapaxes(b, -1, -2)),
                                                   jnp.asarray(s)), ref, rtol=1e-12,
                               atol=1e-12)


def test_packed_symmetric_round_trip_and_exact_symmetry(tank, paper):
    """The time path carries covariances as their upper triangle; the unpacked result is
    exactly symmetric and equals the input."""
    from uncertainty_jax._linalg import pack_sym, unpack_sym
    rng = np.random.default_rng(3)
    x = rng.normal(size=(4, 7, 6, 6))
    x = x + np.swapaxes(x, -1, -2)
    v = pack_sym(jnp.asarray(x))
    assert v.shape == (4, 7, 21)
    np.testing.assert_array_equal(np.asarray(unpack_sym(v, 6)), x)
    out = uj.propagate(tank, paper, np.linspace(0.0, 30.0, 31))
    cov = np.asarray(out.cov)
    np.testing.assert_array_equal(cov, np.swapaxes(cov, -1, -2))
