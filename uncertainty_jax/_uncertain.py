"""Plant-parameter uncertainty: moments averaged over quadrature nodes (§IV.B)."""

from __future__ import annotations

import dataclasses
import functools
import warnings

import jax
import jax.numpy as jnp
import numpy as np

from . import _checks
from ._dynamics import error_dynamics, hurwitz
from ._moments import MOMENT_FIELDS, RESULTS, Moments, first_failure
from ._propagate import propagate
from ._model import VehicleModel
from ._vehicle import Vehicle
from ._jit import jit


@functools.partial(jax.tree_util.register_dataclass,
                   data_fields=MOMENT_FIELDS + ["stable"], meta_fields=[])
@dataclasses.dataclass(frozen=True)
class UncertainMoments(Moments):
    """Moments averaged over parameter nodes: the fields of :class:`Moments`, plus
    ``stable`` (N, ...): whether each node's closed loop is Hurwitz on every maneuver.

    ``result`` (...) is the first failure over the nodes (see :class:`RESULTS`), and
    ``RESULTS.unstable`` where every node is valid but some is not stable: an unstable
    node's variance grows without bound, so the aggregate is reported, never trusted
    silently (``valid`` is False). The moments are still the full weighted aggregate.
    """

    stable: jax.Array


def _total(weights, mean, cov):
    """Law of total covariance over axis 0: ``E[Σ] + Cov[ē]`` and ``E[ē]``."""
    w = weights.reshape(weights.shape + (1,) * (mean.ndim - 1))
    m = jnp.sum(w * mean, axis=0)
    dev = mean - m
    c = jnp.sum(w[..., None] * (cov + dev[..., :, None] * dev[..., None, :]), axis=0)
    return m, 0.5 * (c + jnp.swapaxes(c, -1, -2))


def _hurwitz(vehicle, velocities):
    """True where every maneuver's A₀ is Hurwitz (see :func:`._dynamics.hurwitz`)."""
    a0, _, _ = error_dynamics(vehicle, velocities)
    return jnp.all(hurwitz(a0), axis=-1)


@functools.lru_cache(maxsize=64)
def _vehicles_for(make_vehicle, dim, dtype):
    """One checked, compiled, vmapped ``make_vehicle`` per function object and node type."""
    shape = jax.eval_shape(make_vehicle, jax.ShapeDtypeStruct((dim,), dtype))
    if not isinstance(shape, (Vehicle, VehicleModel)):
        raise TypeError("make_vehicle must return a uncertainty_jax.Vehicle or "
                        f"VehicleModel, got {type(shape).__name__}")
    if shape.batch_shape:
        raise ValueError("make_vehicle must return an unbatched vehicle (noise (3, 3)), "
                         f"got batch shape {shape.batch_shape}")
    return jit(jax.vmap(make_vehicle))


_stability = jit(jax.vmap(_hurwitz, in_axes=(0, None)))
_aggregate = jit(_total)


def propagate_uncertain(make_vehicle, nodes, weights, plan, times, initial_mean=None,
                        initial_cov=None):
    """Error moments under process noise **and** plant-parameter uncertainty (§IV.B).

    Each node ``z_i`` gives a vehicle ``make_vehicle(z_i)`` (typically the true plant with
    a controller designed on an estimated plant (â, b̂) by :func:`design_gains`, and its
    own ``b̂_inv``). Its moments ``(ē_i, Σ_i)`` come from :func:`propagate`, and they are
    combined by the law of total covariance:

        ē = Σ_i w_i ē_i,        Σ = Σ_i w_i (Σ_i + (ē_i − ē)(ē_i − ē)ᵀ).

    The same holds in the global frame. The nodes are vmapped, and so is the plan batch,
    in one call: the work is (nodes × plans).

    **Arguments:**

    - ``make_vehicle``: a JAX function from one node, shape (dim,), to a :class:`Vehicle`.
    - ``nodes``: (N, dim); ``weights``: (N,), summing to 1 (see :func:`gauss_hermite`
      and the other rules).
    - ``plan``, ``times``, ``initial_mean``, ``initial_cov``: as for :func:`propagate`.

    **Returns:** :class:`UncertainMoments`, batch shape that of the plan and times
    (the node axis is summed out); ``stable`` has shape (N, ...).

    Differentiable with respect to the plan. Where values are concrete, a warning names
    the nodes whose closed loop is unstable. ``make_vehicle`` is compiled once per
    function object: define it once rather than as a fresh lambda per call.
    """
    nodes = _checks.as_float_array(nodes, "nodes", (None, None))
    num = nodes.shape[0]
    weights = _checks.as_float_array(weights, "weights", (num,))
    if num < 1:
        raise ValueError("nodes must hold at least one node, got shape (0, dim)")
    if _checks.is_concrete(weights):
        w = np.asarray(weights, np.float64)
        _checks.check_finite(w, "weights")
        if abs(w.sum() - 1.0) > 1e-6:
            raise ValueError(f"weights must sum to 1, got {w.sum():.8g}")
    _checks.check_finite(nodes, "nodes")
    if not callable(make_vehicle):
        raise TypeError(f"make_vehicle must be callable, got {type(make_vehicle).__name__}")
    vehicles = _vehicles_for(make_vehicle, nodes.shape[1], jnp.dtype(nodes.dtype))(nodes)
    batch = tuple(np.broadcast_shapes(plan.batch_shape, np.shape(times)[:-1]))
    # Node axis first, then one axis per plan-batch axis: broadcasting gives N × plans.
    lift = lambda x: x.reshape(x.shape[:1] + (1,) * len(batch) + x.shape[1:])  # noqa: E731
    per_node = propagate(jax.tree_util.tree_map(lift, vehicles), plan, times,
                         initial_mean, initial_cov)
    m = plan.num_maneuvers
    velocities = jnp.broadcast_to(plan.velocities, plan.batch_shape + (m, 3)).reshape(-1, m, 3)
    stable = _stability(vehicles, velocities)
    pad = (1,) * (len(batch) - len(plan.batch_shape))
    stable = jnp.broadcast_to(stable.reshape((num,) + pad + plan.batch_shape), (num,) + batch)
    mean, cov = _aggregate(weights, per_node.mean, per_node.cov)
    result = first_failure(per_node.result, axis=0)
    result = jnp.where((result == RESULTS.successful) & ~jnp.all(stable, axis=0),
                       jnp.int32(RESULTS.unstable), result)
    if _checks.is_concrete(stable):
        bad = np.nonzero(~np.asarray(stable).reshape(num, -1).all(-1))[0]
        if bad.size:
            warnings.warn(
                f"propagate_uncertain: the closed loop is unstable at {bad.size} of {num} "
                f"nodes (indices {bad[:10].tolist()}{' ...' if bad.size > 10 else ''}); "
                "their variance grows without bound and the aggregate is marked invalid",
                RuntimeWarning, stacklevel=2)
    # The reference does not depend on the vehicle, so the global-frame aggregate is the
    # rotation of the local one (J_r is the same at every node), derived on access.
    return UncertainMoments(mean, cov, per_node.reference[0], result, stable)
