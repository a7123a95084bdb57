import itertools
import math

import jax
import numpy as np
import pytest

import uncertainty_jax as uj


def normal_moment(k):
    """E[z^k] for z ~ N(0, 1): (k−1)!! for even k, 0 for odd."""
    return 0.0 if k % 2 else float(math.prod(range(k - 1, 0, -2)))


def integrate(nodes, weights, powers):
    nodes, weights = np.asarray(nodes), np.asarray(weights)
    return float(np.sum(weights * np.prod(nodes ** np.asarray(powers), axis=1)))


def exact(powers):
    return math.prod(normal_moment(k) for k in powers)


@pytest.mark.parametrize("order,dim", [(1, 1), (3, 1), (2, 2), (3, 3), (4, 2)])
def test_gauss_hermite_exact_to_its_degree(order, dim):
    nodes, weights = uj.gauss_hermite(order, dim)
    assert nodes.shape == (order**dim, dim) and weights.shape == (order**dim,)
    assert abs(float(weights.sum()) - 1) < 1e-14
    for powers in itertools.product(range(2 * order), repeat=dim):
        assert abs(integrate(nodes, weights, powers) - exact(powers)) < 1e-11 * max(1, exact(powers))
    # Degree 2·order is not integrated exactly (the rule is no better than claimed).
    powers = (2 * order,) + (0,) * (dim - 1)
    assert abs(integrate(nodes, weights, powers) - exact(powers)) > 1e-3


@pytest.mark.parametrize("level,dim", [(1, 3), (2, 3), (3, 3), (4, 2), (3, 5)])
def test_sparse_grid_exact_to_total_degree(level, dim):
    nodes, weights = uj.sparse_grid(level, dim)
    assert abs(float(weights.sum()) - 1) < 1e-13
    for powers in itertools.product(range(2 * level), repeat=dim):
        if sum(powers) <= 2 * level - 1:
            assert abs(integrate(nodes, weights, powers) - exact(powers)) < 1e-10 * max(1, exact(powers))
    if dim >= 3 and level >= 3:  # fewer points than the full grid of the same order
        assert nodes.shape[0] < level**dim


def test_unscented_exact_to_degree_three_and_fourth_moments():
    for dim in [1, 2, 3, 6]:
        nodes, weights = uj.unscented(dim)
        assert nodes.shape == (2 * dim + 1, dim)
        for powers in itertools.product(range(4), repeat=dim):
            if sum(powers) <= 3:
                assert abs(integrate(nodes, weights, powers) - exact(powers)) < 1e-12
        p4 = (4,) + (0,) * (dim - 1)
        assert abs(integrate(nodes, weights, p4) - 3.0) < 1e-12  # κ = 3 − dim
    nodes, weights = uj.unscented(3, kappa=0.0)
    assert float(weights[0]) == 0.0


def test_monte_carlo_shape_and_statistics():
    nodes, weights = uj.monte_carlo(jax.random.key(0), 20000, 3)
    assert nodes.shape == (20000, 3) and abs(float(weights.sum()) - 1) < 1e-12
    # Mean within 5 standard errors (1/√N), covariance within 5 standard errors (√2/√N).
    assert np.max(np.abs(np.asarray(nodes).mean(0))) < 5 / np.sqrt(20000)
    assert np.max(np.abs(np.cov(np.asarray(nodes).T) - np.eye(3))) < 5 * np.sqrt(2 / 20000)


def test_normal_nodes_map_gives_the_target_moments():
    mean = np.array([1.0, -2.0, 0.5])
    l = np.array([[0.5, 0, 0], [0.2, 0.3, 0], [-0.1, 0.4, 0.2]])
    z, w = uj.gauss_hermite(2, 3)
    x = np.asarray(uj.normal_nodes(z, mean, l))
    w = np.asarray(w)
    m = w @ x
    c = (w[:, None] * (x - m)).T @ (x - m)
    np.testing.assert_allclose(m, mean, atol=1e-14)
    np.testing.assert_allclose(c, l @ l.T, atol=1e-14)
    xd = np.asarray(uj.normal_nodes(z, mean, np.array([0.1, 0.2, 0.3])))
    np.testing.assert_allclose(xd, mean + np.asarray(z) * [0.1, 0.2, 0.3])


def test_bad_input():
    with pytest.raises(ValueError, match="order must be >= 1"):
        uj.gauss_hermite(0, 3)
    with pytest.raises(ValueError, match="dim must be >= 1"):
        uj.gauss_hermite(3, 0)
    with pytest.raises(TypeError, match="order must be an int"):
        uj.gauss_hermite(2.5, 3)
    with pytest.raises(ValueError, match="level must be >= 1"):
        uj.sparse_grid(0, 2)
    with pytest.raises(ValueError, match="dim \\+ kappa must be > 0"):
        uj.unscented(2, kappa=-3.0)
    with pytest.raises(ValueError, match="num must be >= 1"):
        uj.monte_carlo(jax.random.key(0), 0, 2)
    with pytest.raises(ValueError, match="normal_nodes"):
        uj.normal_nodes(np.zeros((4, 3)), np.zeros(2), np.eye(3))
