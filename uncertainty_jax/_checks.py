"""Input validation shared by the public constructors and functions.

Shape and dtype problems raise at construction or trace time. Value problems (NaN,
negative durations, noise that is not PSD, ...) raise eagerly when the values are
concrete; under a JAX transformation they cannot be inspected, and the propagator
reports them through the ``result`` code (``valid``) of its result instead.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np


def is_concrete(*xs) -> bool:
    """True when none of ``xs`` is a tracer, so values can be inspected on the host."""
    return not any(isinstance(x, jax.core.Tracer) for x in xs)


def is_arraylike(x) -> bool:
    return isinstance(x, (jax.Array, np.ndarray, np.generic, float, int, list, tuple))


def as_float_array(x, name: str, trailing: tuple, *, batch: bool = False):
    """Convert ``x`` to a floating JAX array and check its trailing shape.

    ``trailing`` lists the required trailing dimensions; ``None`` accepts any size.
    With ``batch=True`` leading batch axes are allowed, otherwise the rank must match.
    """
    try:
        arr = jnp.asarray(x)
    except TypeError as err:
        raise TypeError(f"{name} must be an array of numbers, got {type(x).__name__}") from err
    if not (jnp.issubdtype(arr.dtype, jnp.floating) or jnp.issubdtype(arr.dtype, jnp.integer)
            or arr.dtype == jnp.bool_):
        raise TypeError(f"{name} must be a real floating array, got dtype {arr.dtype}")
    if not jnp.issubdtype(arr.dtype, jnp.floating):
        arr = arr.astype(jnp.result_type(float))
    want = "(" + ", ".join("n" if d is None else str(d) for d in trailing) + ")"
    if batch:
        want = "(..., " + want[1:] if trailing else "(...)"
    ok = arr.ndim >= len(trailing) if batch else arr.ndim == len(trailing)
    if ok:
        tail = arr.shape[arr.ndim - len(trailing):]
        ok = all(d is None or d == s for d, s in zip(trailing, tail))
    if not ok:
        raise ValueError(f"{name} must have shape {want}, got {tuple(arr.shape)}")
    return arr


def check_finite(x, name: str) -> None:
    if is_concrete(x) and not np.all(np.isfinite(np.asarray(x))):
        raise ValueError(f"{name} contains NaN or infinite values")


def check_symmetric_psd(x, name: str, *, definite: bool = False) -> None:
    """Raise unless every matrix in ``x`` (..., n, n) is symmetric positive (semi-)definite.

    Tolerances scale with the dtype's epsilon and the matrix norm, so that a matrix
    assembled in floating point (e.g. ``L @ L.T``) passes.
    """
    if not is_concrete(x):
        return
    a = np.asarray(x, dtype=np.float64)
    check_finite(a, name)
    eps = float(jnp.finfo(jnp.asarray(x).dtype).eps)
    scale = max(float(np.max(np.abs(a), initial=0.0)), np.finfo(np.float64).tiny)
    if np.max(np.abs(a - np.swapaxes(a, -1, -2)), initial=0.0) > 100 * eps * scale:
        raise ValueError(f"{name} must be symmetric")
    lam_min = float(np.min(np.linalg.eigvalsh(0.5 * (a + np.swapaxes(a, -1, -2)))))
    if definite and lam_min <= 0:
        raise ValueError(f"{name} must be positive definite (smallest eigenvalue {lam_min:.3g})")
    if lam_min < -100 * eps * scale:
        raise ValueError(
            f"{name} must be positive semi-definite (smallest eigenvalue {lam_min:.3g})"
        )


def register_validated_pytree(cls, fields, meta=()):
    """Register a frozen dataclass whose ``__post_init__`` validates user input as a pytree.

    Flattening yields ``fields`` as leaves and ``meta`` (hashable, static) as auxiliary
    data. Unflattening bypasses ``__init__``: JAX rebuilds containers from leaves it
    produced itself (tracers, placeholders, results of a jitted function), which need no
    second validation.
    """

    def flatten(obj):
        children = tuple(getattr(obj, f) for f in fields)
        keys = tuple(jax.tree_util.GetAttrKey(f) for f in fields)
        return tuple(zip(keys, children)), tuple(getattr(obj, f) for f in meta)

    def unflatten(aux, children):
        obj = object.__new__(cls)
        for name, value in zip(fields, children):
            object.__setattr__(obj, name, value)
        for name, value in zip(meta, aux):
            object.__setattr__(obj, name, value)
        return obj

    jax.tree_util.register_pytree_with_keys(cls, flatten, unflatten)
    return cls
