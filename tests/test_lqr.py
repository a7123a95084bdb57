import control
import jax
import jax.numpy as jnp
import numpy as np
import pytest
from jax.test_util import check_grads

import uncertainty_jax as uj
from uncertainty_jax._lqr import local_open_loop, solve_care


def rel(x, ref):
    return np.max(np.abs(np.asarray(x) - ref)) / np.max(np.abs(ref))


def test_towing_tank_gains_match_control_lqr():
    a = np.diag([-0.0357, -0.3, -0.286])
    b = np.array([[0.0636, 0], [0, 0.05], [0, -0.156]])
    k = uj.design_gains(a, b, np.eye(6), 0.01 * np.eye(2), np.array([0.3, 0.0, 0.0]))
    big_a, big_b = local_open_loop(jnp.asarray(a), jnp.asarray(b), jnp.array([0.3, 0.0, 0.0]))
    k_ref, _, _ = control.lqr(np.asarray(big_a), np.asarray(big_b), np.eye(6), 0.01 * np.eye(2))
    assert rel(k, k_ref) < 1e-8
    # NOTES.md quotes K ≈ [[19.8, 0, 0, 10, 0, 0], [0, −25.5, −23.7, 0, −10, −17.7]].
    np.testing.assert_allclose(np.asarray(k)[[0, 0, 1, 1, 1, 1], [0, 3, 1, 2, 4, 5]],
                               [19.8, 10, -25.5, -23.7, -10, -17.7], atol=0.06)


@pytest.mark.parametrize("seed", range(6))
def test_random_systems_match_control_lqr(seed):
    rng = np.random.default_rng(seed)
    m = [1, 2, 3][seed % 3]
    a = rng.standard_normal((3, 3))  # may be unstable: the LQR must still stabilise it
    b = rng.standard_normal((3, m))
    lq = rng.standard_normal((6, 6))
    q = lq @ lq.T + 0.1 * np.eye(6)
    lr = rng.standard_normal((m, m))
    r = lr @ lr.T + 0.5 * np.eye(m)
    vel = np.array([rng.uniform(0.1, 1.0), rng.uniform(-0.2, 0.2), rng.uniform(-0.5, 0.5)])
    big_a, big_b = local_open_loop(jnp.asarray(a), jnp.asarray(b), jnp.asarray(vel))
    try:
        k_ref, _, _ = control.lqr(np.asarray(big_a), np.asarray(big_b), q, r)
    except Exception:  # not stabilisable: python-control refuses too
        with pytest.raises(ValueError, match="stabilising"):
            uj.design_gains(a, b, q, r, vel)
        return
    k = uj.design_gains(a, b, q, r, vel)
    assert rel(k, k_ref) < 1e-8


def test_vmap_jit_and_gradients():
    a = np.diag([-0.0357, -0.3, -0.286])
    b = np.array([[0.0636, 0], [0, 0.05], [0, -0.156]])
    scales = jnp.array([0.8, 1.0, 1.2])

    def gains(s):
        return uj.design_gains(a, b * s, jnp.eye(6),
                               0.01 * jnp.eye(2), jnp.array([0.3, 0.0, 0.0]))

    batched = jax.jit(jax.vmap(gains))(scales)
    for i, s in enumerate(np.asarray(scales)):
        big_a, big_b = local_open_loop(jnp.asarray(a), jnp.asarray(b * s), jnp.array([0.3, 0, 0.]))
        k_ref, _, _ = control.lqr(np.asarray(big_a), np.asarray(big_b), np.eye(6), 0.01 * np.eye(2))
        assert rel(batched[i], k_ref) < 1e-8
    # Implicit derivative of the Riccati solution against finite differences.
    check_grads(gains, (1.1,), order=1, modes=["fwd", "rev"], atol=1e-5, rtol=1e-5)
    big_a, big_b = local_open_loop(jnp.asarray(a), jnp.asarray(b), jnp.array([0.3, 0.0, 0.1]))
    check_grads(lambda aa, bb: solve_care(aa, bb, jnp.eye(6), 0.01 * jnp.eye(2)),
                (big_a, big_b), order=1, modes=["fwd", "rev"], atol=1e-4, rtol=1e-4)


def test_bad_input():
    a = np.diag([-0.0357, -0.3, -0.286])
    b = np.array([[0.0636, 0], [0, 0.05], [0, -0.156]])
    v = np.array([0.3, 0.0, 0.0])
    with pytest.raises(ValueError, match="damping must have shape"):
        uj.design_gains(np.eye(4), b, np.eye(6), 0.01 * np.eye(2), v)
    with pytest.raises(ValueError, match="R must have shape"):
        uj.design_gains(a, b, np.eye(6), np.eye(3), v)
    with pytest.raises(ValueError, match="Q must be positive semi-definite"):
        uj.design_gains(a, b, -np.eye(6), 0.01 * np.eye(2), v)
    with pytest.raises(ValueError, match="R must be positive definite"):
        uj.design_gains(a, b, np.eye(6), np.zeros((2, 2)), v)
    with pytest.raises(ValueError, match="stabilising"):
        uj.design_gains(a, np.zeros((3, 2)), np.eye(6), 0.01 * np.eye(2), v)
