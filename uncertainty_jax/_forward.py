"""Reverse mode by forward mode: the gradient of a scalar function of few inputs whose
program is long (a scan over hundreds of steps, then special functions).

Reverse mode through such a program (``jax.grad``) linearises every step, stores its
residuals, and traces and compiles a transposed copy of it. Forward mode with one
tangent per input, batched, needs none of that: the tangents run beside the primal.
For a scalar ``f`` of ``n`` inputs (:func:`value_and_gradient`)

    ∇f = [∂f/∂x · e₁, …, ∂f/∂x · eₙ]          (``jax.jvp`` along the unit vectors)

and a JVP rule built on it returns the tangent ``∇f · t``, linear in ``t`` by
construction: ``jax.grad`` then transposes only that dot product (``∇f`` is computed
from the primals, in the forward pass), while ``jax.jvp``, ``jax.jacfwd`` and higher
derivatives still work. :func:`._risk.pass_probability` is differentiated this way for a
single plan. The price is paid where few derivatives are wanted (one ``jax.jvp`` along a
single direction costs ``n`` tangents) and in batches: vmapped over plans, reverse mode
amortises its overheads and forward mode hardly does (``benchmarks/README.md``).
"""

from __future__ import annotations

import math

import jax
import jax.numpy as jnp
from jax.custom_derivatives import SymbolicZero


def live_leaves(primals, tangents) -> tuple[bool, ...]:
    """Per leaf of ``primals``: whether it is differentiated (a floating leaf whose
    tangent, in a ``symbolic_zeros`` JVP rule, is not a symbolic zero)."""
    leaves, tree = jax.tree.flatten(primals)
    return tuple(not isinstance(t, SymbolicZero) and jnp.issubdtype(x.dtype, jnp.inexact)
                 for x, t in zip(leaves, tree.flatten_up_to(tangents)))


def _flat_live(args, live):
    """The ``live`` leaves of ``args`` raveled into one vector, and the function that
    puts such a vector back in their places."""
    leaves, tree = jax.tree.flatten(args)
    picked = [i for i, flag in enumerate(live) if flag]
    dtype = jnp.result_type(*(leaves[i] for i in picked))
    x0 = jnp.concatenate([jnp.ravel(leaves[i]).astype(dtype) for i in picked])

    def rebuild(x):
        new, start = list(leaves), 0
        for i in picked:
            size = math.prod(leaves[i].shape)
            new[i] = x[start:start + size].reshape(leaves[i].shape).astype(leaves[i].dtype)
            start += size
        return tree.unflatten(new)

    return x0, rebuild


def value_and_jacobian(fun, args, live):
    """``fun(*args)`` (a pytree of arrays) and its Jacobian with respect to the leaves of
    ``args`` flagged in ``live`` (:func:`live_leaves`), raveled and concatenated in leaf
    order: ``(value, jac)`` with each leaf of ``jac`` of shape ``(n,) + its value's``,
    by ``jax.jvp`` along each unit vector (batched)."""
    x0, rebuild = _flat_live(args, live)
    return jax.vmap(lambda e: jax.jvp(lambda x: fun(*rebuild(x)), (x0,), (e,)),
                    out_axes=(None, 0))(jnp.eye(x0.shape[0], dtype=x0.dtype))


def value_and_gradient(fun, args, live, method="forward"):
    """``fun(*args)`` (a scalar) and its gradient with respect to the leaves of ``args``
    flagged in ``live`` (:func:`live_leaves`), raveled and concatenated in leaf order:
    ``(value, grad (n,))``. ``method``: ``"forward"`` (:func:`value_and_jacobian`) or
    ``"reverse"`` (``jax.value_and_grad``)."""
    if method != "reverse":
        return value_and_jacobian(fun, args, live)
    x0, rebuild = _flat_live(args, live)
    return jax.value_and_grad(lambda x: fun(*rebuild(x)))(x0)
