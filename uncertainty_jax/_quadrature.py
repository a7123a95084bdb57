"""Quadrature rules for expectations over normally distributed plant parameters (§IV.B).

Every rule returns ``(nodes, weights)`` for the standard normal ``N(0, I_dim)``:
``nodes`` has shape (N, dim) and ``weights`` shape (N,), summing to 1, so that
``E[f(z)] ≈ Σ_i weights[i] f(nodes[i])``. They are drop-in replacements for each other.
For ``N(μ, Σ)`` map the nodes with :func:`normal_nodes` (``x = μ + L z``, ``Σ = L Lᵀ``).
"""

from __future__ import annotations

import itertools
import math

import jax
import jax.numpy as jnp
import numpy as np


def _check_int(value, name, minimum=1):
    if isinstance(value, bool) or not isinstance(value, (int, np.integer)):
        raise TypeError(f"{name} must be an int, got {type(value).__name__}")
    if value < minimum:
        raise ValueError(f"{name} must be >= {minimum}, got {value}")
    return int(value)


def _gh_1d(order):
    """Probabilists' Gauss–Hermite rule with ``order`` points, weights summing to 1."""
    x, w = np.polynomial.hermite_e.hermegauss(order)
    return x, w / w.sum()


def _as_jax(nodes, weights):
    return jnp.asarray(nodes), jnp.asarray(weights)


def gauss_hermite(order: int, dim: int):
    """Full tensor-grid Gauss–Hermite rule for ``N(0, I_dim)``, as in the paper's Fig. 4.

    ``order**dim`` points; exact for polynomials of degree <= ``2·order − 1`` in each
    coordinate. The 1-D rule is ``numpy.polynomial.hermite_e.hermegauss``.

    **Returns:** ``nodes`` (order**dim, dim), ``weights`` (order**dim,), summing to 1.
    """
    order = _check_int(order, "order")
    dim = _check_int(dim, "dim")
    x, w = _gh_1d(order)
    nodes = np.array(list(itertools.product(x, repeat=dim)), dtype=np.float64)
    weights = np.array([np.prod(c) for c in itertools.product(w, repeat=dim)])
    return _as_jax(nodes.reshape(-1, dim), weights)


def sparse_grid(level: int, dim: int):
    """Smolyak sparse grid built on Gauss–Hermite rules, for ``N(0, I_dim)``.

    The combination technique: ``Σ_{level ≤ |i| ≤ level+dim−1} (−1)^{level+dim−1−|i|}
    C(dim−1, level+dim−1−|i|) ⊗_k U^{i_k}`` with ``U^i`` the i-point 1-D rule; equal nodes
    are merged. Exact for polynomials of total degree <= ``2·level − 1``, with far fewer
    points than the full grid of the same order once ``dim`` grows. Some weights are
    negative.

    **Returns:** ``nodes`` (N, dim), ``weights`` (N,), summing to 1.
    """
    level = _check_int(level, "level")
    dim = _check_int(dim, "dim")
    q = level + dim - 1
    acc: dict = {}
    for idx in itertools.product(range(1, level + 1), repeat=dim):
        total = sum(idx)
        if not level <= total <= q:
            continue
        coef = (-1) ** (q - total) * math.comb(dim - 1, q - total)
        rules = [_gh_1d(i) for i in idx]
        for combo in itertools.product(*[range(len(r[0])) for r in rules]):
            point = tuple(round(float(rules[k][0][j]), 14) for k, j in enumerate(combo))
            weight = coef * np.prod([rules[k][1][j] for k, j in enumerate(combo)])
            acc[point] = acc.get(point, 0.0) + weight
    points = [(p, w) for p, w in acc.items() if abs(w) > 1e-15]
    nodes = np.array([p for p, _ in points], dtype=np.float64).reshape(-1, dim)
    weights = np.array([w for _, w in points])
    return _as_jax(nodes, weights / weights.sum())


def unscented(dim: int, kappa: float | None = None):
    """The (2·dim+1)-point unscented / symmetric cubature rule for ``N(0, I_dim)``.

    Points ``0`` and ``±√(dim+κ) e_i`` with weights ``κ/(dim+κ)`` and ``1/(2(dim+κ))``
    (Julier & Uhlmann). Exact to degree 3; the default ``κ = 3 − dim`` also matches each
    coordinate's fourth moment. ``κ = 0`` is the spherical cubature rule (centre weight 0).

    **Returns:** ``nodes`` (2·dim+1, dim), ``weights`` (2·dim+1,), summing to 1.
    """
    dim = _check_int(dim, "dim")
    kappa = 3.0 - dim if kappa is None else float(kappa)
    if not dim + kappa > 0:
        raise ValueError(f"unscented: dim + kappa must be > 0, got dim={dim}, kappa={kappa}")
    scale = math.sqrt(dim + kappa)
    eye = np.eye(dim)
    nodes = np.concatenate([np.zeros((1, dim)), scale * eye, -scale * eye])
    weights = np.concatenate([[kappa / (dim + kappa)], np.full(2 * dim, 0.5 / (dim + kappa))])
    return _as_jax(nodes, weights)


def monte_carlo(key, num: int, dim: int):
    """``num`` independent standard-normal samples with equal weights ``1/num``.

    **Arguments:** ``key`` a ``jax.random`` key. **Returns:** ``nodes`` (num, dim),
    ``weights`` (num,).
    """
    num = _check_int(num, "num")
    dim = _check_int(dim, "dim")
    nodes = jax.random.normal(key, (num, dim))
    return nodes, jnp.full((num,), 1.0 / num, nodes.dtype)


def normal_nodes(nodes, mean, chol):
    """Map standard-normal nodes to ``N(mean, chol cholᵀ)``: ``x = mean + chol z``.

    Weights are unchanged. ``chol`` is any square root of the covariance (for example
    ``numpy.linalg.cholesky(Σ)``); a vector is read as the diagonal (independent
    parameters with those standard deviations).

    **Arguments:** ``nodes`` (N, dim), ``mean`` (dim,), ``chol`` (dim, dim) or (dim,).
    **Returns:** (N, dim).
    """
    nodes = jnp.asarray(nodes)
    mean = jnp.asarray(mean)
    chol = jnp.asarray(chol)
    dim = nodes.shape[-1]
    if nodes.ndim != 2 or mean.shape != (dim,) or chol.shape not in ((dim,), (dim, dim)):
        raise ValueError(
            f"normal_nodes: expected nodes (N, dim), mean (dim,), chol (dim, dim) or (dim,); "
            f"got {tuple(nodes.shape)}, {tuple(mean.shape)}, {tuple(chol.shape)}"
        )
    if chol.ndim == 1:
        return mean + nodes * chol
    return mean + nodes @ chol.T
