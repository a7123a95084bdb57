import control
import jax
import jax.numpy as jnp
import numpy as np
import pytest
from jax.test_util import check_grads

import uncertainty_jax as uj
from _reference import expm_loop_final, ode_moments

A = np.diag([-0.0357, -0.3, -0.286])
B = np.array([[0.0636, 0.0], [0.0, 0.05], [0.0, -0.156]])


def reference_vehicle(z, noise=1e-5):
    """The Fig. 4 node built in numpy, with gains from control.lqr."""
    bh = B.copy()
    bh[0, 0] *= 1 + 0.2 * z[0]
    bh[1, 1] *= 1 + 0.2 * z[1]
    bh[2, 1] *= 1 + 0.2 * z[2]
    big_a = np.block([[A, np.zeros((3, 3))], [np.eye(3), np.zeros((3, 3))]])
    s_nu = np.array([[0, 0, 0], [0, 0, 0], [0, 0.3, 0]])  # S_ν([0.3, 0, 0]) of (29)
    big_a[3:, 3:] = s_nu.T
    big_b = np.vstack([bh, np.zeros((3, 2))])
    k, _, _ = control.lqr(big_a, big_b, np.eye(6), 0.01 * np.eye(2))
    b_inv = np.array([[1 / bh[0, 0], 0, 0], [0, 0, 1 / bh[2, 1]]])
    return uj.Vehicle(A, B, noise * np.eye(3), k, b_inv)


def loop_aggregate(nodes, weights, velocities, durations):
    means, covs = [], []
    for z in np.asarray(nodes):
        m, c = expm_loop_final(reference_vehicle(z), velocities, durations)
        means.append(m)
        covs.append(c)
    means, covs, w = np.array(means), np.array(covs), np.asarray(weights)
    mean = w @ means
    dev = means - mean
    cov = np.einsum("n,nij->ij", w, covs) + np.einsum("n,ni,nj->ij", w, dev, dev)
    return mean, cov


def rel(x, ref):
    return np.max(np.abs(np.asarray(x) - ref)) / np.max(np.abs(ref))


def test_aggregate_equals_python_loop_with_control_lqr():
    # Short maneuvers keep scipy's Van Loan expm an exact reference (|λ|T small).
    vel = np.array([[0.3, 0.0, 0.0], [0.3, 0.0, 0.25], [0.3, 0.0, 0.0]])
    dur = np.array([1.0, 1.5, 1.0])
    for rule in [uj.gauss_hermite(2, 3), uj.sparse_grid(2, 3), uj.unscented(3)]:
        nodes, weights = rule
        out = uj.propagate_uncertain(uj.towing_tank_estimated, nodes, weights,
                                     uj.Plan(vel, dur), [3.5])
        m_ref, c_ref = loop_aggregate(nodes, weights, vel, dur)
        assert bool(out.valid) and out.stable.shape == (nodes.shape[0],)
        assert rel(out.mean[0], m_ref) < 1e-9
        assert rel(out.cov[0], c_ref) < 1e-9


@pytest.mark.slow
def test_extreme_nodes_are_accurate():
    """The corners of the order-6 grid put b̂ at ±66 % of nominal: stiff, very different
    closed loops. Each must still match solve_ivp over the 30 s paper plan."""
    nodes, _ = uj.gauss_hermite(6, 3)
    nodes = np.asarray(nodes)
    corners = nodes[np.all(np.abs(nodes) == np.abs(nodes).max(), axis=1)]
    assert corners.shape == (8, 3)
    plan = uj.paper_plan()
    times = np.array([5.0, 15.0, 30.0])
    out = uj.propagate_uncertain(uj.towing_tank_estimated, corners, np.full(8, 1 / 8), plan,
                                 times)
    assert bool(out.valid) and bool(np.all(out.stable))
    for z in corners[:3]:
        veh = reference_vehicle(z)
        m_ref, c_ref = ode_moments(veh, plan.velocities, plan.durations, times)
        one = uj.propagate(uj.towing_tank_estimated(z), plan, times)
        assert rel(one.cov, c_ref) < 1e-7 and rel(one.mean, m_ref) < 1e-7


@pytest.mark.slow
def test_convergence_with_order():
    plan = uj.paper_plan()
    std = []
    for n in range(1, 7):
        nodes, weights = uj.gauss_hermite(n, 3)
        out = uj.propagate_uncertain(uj.towing_tank_estimated, nodes, weights, plan, [30.0])
        assert bool(out.valid)
        std.append(float(out.cross_track_std[0]))
    err = np.abs(np.array(std[:-1]) - std[-1])
    # Fig. 4: converged by n = 3 (27 nodes).
    assert err[2] < 1e-3 * std[-1]
    assert err[4] < err[1] < err[0]
    # The parameter error adds variance on top of the process noise alone (n = 1 is the
    # nominal controller).
    assert std[-1] > std[0]


@pytest.mark.slow
def test_nodes_times_plans_and_gradient():
    rng = np.random.default_rng(3)
    vel = np.stack([rng.uniform(0.2, 0.4, (3, 3)), np.zeros((3, 3)),
                    rng.uniform(-0.2, 0.2, (3, 3))], -1)
    dur = rng.uniform(3, 8, (3, 3))
    nodes, weights = uj.gauss_hermite(2, 3)
    batch = uj.propagate_uncertain(uj.towing_tank_estimated, nodes, weights,
                                   uj.Plan(vel, dur), [9.0])
    assert batch.cov.shape == (3, 1, 6, 6) and batch.stable.shape == (8, 3)
    for i in range(3):
        one = uj.propagate_uncertain(uj.towing_tank_estimated, nodes, weights,
                                     uj.Plan(vel[i], dur[i]), [9.0])
        np.testing.assert_allclose(np.asarray(batch.cov[i]), np.asarray(one.cov), rtol=1e-12,
                                   atol=1e-18)

    def final_std(durations):
        out = uj.propagate_uncertain(uj.towing_tank_estimated, nodes, weights,
                                     uj.Plan(vel[0], durations), [9.0])
        return out.cross_track_std[0]

    check_grads(final_std, (jnp.asarray(dur[0]),), order=1, modes=["fwd", "rev"],
                atol=1e-6, rtol=1e-6)


def flippy(z):
    """Nodes with z₀ < −1.5 get destabilising (sign-flipped) gains."""
    veh = uj.towing_tank_estimated(z)
    sign = jnp.where(z[0] < -1.5, -1.0, 1.0)
    return uj.Vehicle(veh.damping, veh.input_matrix, veh.noise, sign * veh.gains,
                      veh.feedforward_inverse)


def test_unstable_nodes_are_reported():
    nodes, weights = uj.gauss_hermite(4, 3)
    expected = np.asarray(nodes)[:, 0] >= -1.5
    with pytest.warns(RuntimeWarning, match="unstable at 16 of 64 nodes"):
        out = uj.propagate_uncertain(flippy, nodes, weights, uj.paper_plan(), [30.0])
    np.testing.assert_array_equal(np.asarray(out.stable), expected)
    assert not bool(out.valid) and int(out.result) == uj.RESULTS.unstable
    # Independent check of the flag: eigenvalues of A₀ for one flagged node.
    from _reference import a0_d_w
    bad = flippy(jnp.asarray(nodes[0]))
    lam = np.linalg.eigvals(a0_d_w(bad, [0.3, 0.0, 0.25])[0])
    assert lam.real.max() > 0


def test_bad_input():
    nodes, weights = uj.gauss_hermite(2, 3)
    plan = uj.paper_plan()
    with pytest.raises(ValueError, match="weights must sum to 1"):
        uj.propagate_uncertain(uj.towing_tank_estimated, nodes, 2 * weights, plan, [1.0])
    with pytest.raises(ValueError, match="nodes must have shape"):
        uj.propagate_uncertain(uj.towing_tank_estimated, nodes[0], weights, plan, [1.0])
    with pytest.raises(ValueError, match="weights must have shape"):
        uj.propagate_uncertain(uj.towing_tank_estimated, nodes, weights[:3], plan, [1.0])
    with pytest.raises(TypeError, match="must return a uncertainty_jax.Vehicle"):
        uj.propagate_uncertain(lambda z: z, nodes, weights, plan, [1.0])
    with pytest.raises(TypeError, match="make_vehicle must be callable"):
        uj.propagate_uncertain(3, nodes, weights, plan, [1.0])


@pytest.mark.slow
def test_float32_runs_and_agrees():
    nodes, weights = uj.gauss_hermite(3, 3)
    ref = uj.propagate_uncertain(uj.towing_tank_estimated, nodes, weights, uj.paper_plan(),
                                 [30.0])
    plan32 = jax.tree_util.tree_map(lambda x: x.astype(jnp.float32), uj.paper_plan())
    out = uj.propagate_uncertain(uj.towing_tank_estimated, nodes.astype(jnp.float32),
                                 weights.astype(jnp.float32), plan32,
                                 np.array([30.0], np.float32))
    assert out.cov.dtype == jnp.float32 and bool(out.valid)
    std, std_ref = float(out.cross_track_std[0]), float(ref.cross_track_std[0])
    assert abs(std - std_ref) < 1e-3 * std_ref
