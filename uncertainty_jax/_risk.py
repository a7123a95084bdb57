"""P_pass over batches of plans: the driver.

Per plan, the moments on an even grid of the plan's duration (the closed form of
``_propagate`` or the extended propagation of ``_extended``), the Gaussian position
process from them (``_crossings``), and an estimator (``_estimators``); over the batch,
blocks of plans in one compiled program, chunks on the host for very large batches, and
a JVP rule (:data:`pass_differentiable`) that computes each plan's gradient in a program
of its own and returns ``∇P · t``.
"""

from __future__ import annotations

import functools
import math

import jax
import jax.numpy as jnp
import numpy as np

from . import _checks
from ._batching import flat_inputs, grid_squarings, in_chunks, vmap_rows
from ._crossings import position_moments, velocity_slope
from ._estimators import ESTIMATORS, check_estimator, group_obstacles
from ._extended import check_linearization, grid_moments, knot_moments
from ._forward import live_leaves, value_and_gradient, value_and_jacobian
from ._moments import RESULTS
from ._nodes import check_instants, nodes_process, secant_slopes
from ._obstacles import cast_obstacles, check_obstacles
from ._plan import Plan
from ._propagate import propagate_one
from ._transition import DEFAULT_SQUARINGS
from ._dynamics import dtype_of
from ._model import check_vehicle, warn_trims
from ._jit import jit


def risk_on_grid(mean, cov, reference, nu_r, weights, obstacles, estimator, log_failure,
                 about_mean=False, kappa=None):
    """One plan's P_pass (or log(1 − P_pass)) from its moments on the time grid (and
    the error's third central moments ``kappa``, for the Edgeworth law of the rates)."""
    jitter = jnp.finfo(mean.dtype).eps ** 1.5
    if kappa is None:
        m, p = position_moments(mean, cov, reference, nu_r, jitter, about_mean)
        return ESTIMATORS[estimator](m, p, weights, obstacles, log_failure)
    m, p, k3 = position_moments(mean, cov, reference, nu_r, jitter, about_mean, kappa)
    return ESTIMATORS[estimator](m, p, weights, obstacles, log_failure, k3)


def _grid_inputs(velocities, durations, num_times):
    """For one plan on ``linspace(0, T, num_times)``: the times, the reference velocity
    at each (left limit on boundaries, as in :func:`propagate`) and the trapezoid
    weights."""
    total = jnp.sum(durations)
    times = jnp.linspace(0.0, 1.0, num_times, dtype=durations.dtype) * total
    idx = jnp.searchsorted(jnp.cumsum(durations), times, side="left", method="compare_all")
    nu_r = velocities[jnp.clip(idx, 0, durations.shape[0] - 1)]
    trap = jnp.ones((num_times,), durations.dtype).at[0].set(0.5).at[-1].set(0.5)
    return times, nu_r, trap * total / (num_times - 1)


_BLOCK = 64  # plans per block of the forward pass (see _pass_rows)

#: Most plans per block of the adaptive placement's position process (see
#: :func:`_pass_rows`), a whole number of ``_BLOCK``.
PROCESS_BLOCK = 256


def grid_process(vehicle, velocities, durations, mean0, cov0, squarings, num_times,
                  linearization):
    """One plan's position process on the even risk grid: ``((m (K, 4), p (K, 4, 4),
    weights (K,)[, k3 (K, 4, 4, 4)]), result ())`` (:func:`._crossings.position_moments`
    of the moments; ``k3``, the third cumulants, with ``linearization="mean"``, whose
    moments carry them)."""
    times, nu_r, weights = _grid_inputs(velocities, durations, num_times)
    about_mean = linearization != "reference"
    kappa = None
    if about_mean:
        mean, cov, reference, idx, kappa, result = grid_moments(
            vehicle, velocities, durations, num_times, mean0, cov0, squarings[1],
            linearization == "sigma")
        nu_r = velocities[idx]  # the maneuvers the moments were stepped in
    else:
        moments = propagate_one(vehicle, velocities, durations, times, mean0, cov0,
                                squarings, "uniform")
        mean, cov, reference, result = moments.mean, moments.cov, moments.reference, \
            moments.result
    jitter = jnp.finfo(mean.dtype).eps ** 1.5
    if linearization != "mean":
        m, p = position_moments(mean, cov, reference, nu_r, jitter, about_mean)
        return (m, p, weights), result
    m, p, k3 = position_moments(mean, cov, reference, nu_r, jitter, about_mean, kappa)
    return (m, p, weights, k3), result


def _knot_process(vehicle, velocities, durations, mean0, cov0, squarings, num_steps,
                  linearization):
    """One plan's position process at the knots of :mod:`._nodes` (the even grid of
    ``num_steps`` times merged with the maneuver ends): ``((times (E,), m (E, 4),
    p (E, 4, 4), slope (E, 2, 2)[, k3 (E, 4, 4, 4)]), result ())``, ``slope`` the
    velocity mean's rate of change from the left and from the right of each knot
    (:func:`._crossings.velocity_slope` of the drift, about the mean; about the
    reference the knot intervals' secants, so that the velocity is interpolated
    linearly there); ``k3`` the third cumulants, as in :func:`grid_process`."""
    about_mean = linearization != "reference"
    if about_mean:
        times, mean, cov, reference, idx, limits, kappa, result = knot_moments(
            vehicle, velocities, durations, num_steps, mean0, cov0, squarings[1],
            linearization == "sigma")
    else:
        # The closed form at the grid times and the maneuver ends (left limits there).
        grid = jnp.linspace(0.0, 1.0, num_steps, dtype=durations.dtype) * jnp.sum(durations)
        times = jnp.sort(jnp.concatenate([grid, jnp.cumsum(durations)[:-1]]))
        moments = propagate_one(vehicle, velocities, durations, times, mean0, cov0,
                                squarings, "sorted")
        mean, cov, reference, result = moments.mean, moments.cov, moments.reference, \
            moments.result
        idx = jnp.clip(jnp.searchsorted(jnp.cumsum(durations), times, side="left",
                                        method="compare_all"), 0, durations.shape[0] - 1)
    jitter = jnp.finfo(mean.dtype).eps ** 1.5
    if linearization == "mean":
        m, p, k3 = position_moments(mean, cov, reference, velocities[idx], jitter,
                                    about_mean, kappa)
    else:
        m, p = position_moments(mean, cov, reference, velocities[idx], jitter, about_mean)
    if about_mean:
        (mean_left, idx_left, rate_left), rate = limits
        slope = jnp.stack([velocity_slope(mean_left, rate_left, reference,
                                          velocities[idx_left]),
                           velocity_slope(mean, rate, reference, velocities[idx])], 1)
    else:
        slope = secant_slopes(times, m[:, 2:])
    if linearization == "mean":
        return (times, m, p, slope, k3), result
    return (times, m, p, slope), result


def _process(placement):
    """The plan's part of the pipeline: the position process on the grid (uniform) or
    at the knots (adaptive)."""
    return grid_process if placement == "uniform" else _knot_process


def _estimate(parts, obstacles, placement, num_times, estimator, log_failure):
    """The obstacles' part: the estimator on the grid, or on nodes placed among the
    knots by the encounters (:func:`._nodes.nodes_process`)."""
    if placement == "uniform":
        m, p, weights, *k3 = parts
    else:
        m, p, weights, *k3 = nodes_process(*parts[:4], group_obstacles(obstacles),
                                           num_times, *parts[4:])
    return ESTIMATORS[estimator](m, p, weights, obstacles, log_failure, *k3)


def _pass_one(vehicle, velocities, durations, mean0, cov0, obstacles, squarings, num_times,
              estimator, log_failure, linearization, placement, num_steps):
    """One plan: the position process, then the estimator (as :func:`risk_on_grid`); NaN
    where the moments are invalid."""
    size = num_times if placement == "uniform" else num_steps
    parts, result = _process(placement)(vehicle, velocities, durations, mean0, cov0,
                                        squarings, size, linearization)
    risk = _estimate(parts, obstacles, placement, num_times, estimator, log_failure)
    return jnp.where(result == RESULTS.successful, risk, jnp.nan)


def split_value_and_gradient(process, primals, live, obstacles, live_obstacles, *,
                             num_times, estimator, log_failure, placement):
    """A plan's risk and its gradient, split at the position process: forward mode
    through the moments (few inputs, a long scan: one tangent per input beside the
    primal, :func:`._forward.value_and_jacobian`), reverse mode through the node
    placement and the estimator (many outputs of the moments, few of it: its cost stays
    that of the forward pass however many edges the obstacles have).

    ``process(*primals) -> (parts, result)`` is the plan's part of the pipeline
    (:func:`_process`, with the plan computed from ``primals`` as the caller likes);
    ``live`` flags its differentiated leaves of ``primals``, ``live_obstacles`` those of
    ``obstacles``. Returns ``(risk, gradient)``: NaN risk where ``result`` is not
    successful, the gradient raveled in leaf order, ``primals``' then ``obstacles'``.
    The two halves are :func:`split_tangents` and :func:`split_finish` (which can be
    compiled as two programs).
    """
    return split_finish(split_tangents(process, primals, live), obstacles, live_obstacles,
                        num_times=num_times, estimator=estimator, log_failure=log_failure,
                        placement=placement)


def split_tangents(process, primals, live):
    """The forward half of :func:`split_value_and_gradient`: ``(parts, result, d_parts)``,
    the position process, its result code (a float) and the parts' Jacobians (one row
    per differentiated input; None where nothing is)."""
    def floated(*args):
        parts, result = process(*args)
        return parts, result.astype(parts[0].dtype)  # a float, so that jvp carries it

    if any(live):
        (parts, result), (d_parts, _) = value_and_jacobian(floated, primals, live)
        return parts, result, d_parts
    parts, result = floated(*primals)
    return parts, result, None


def split_finish(tangents, obstacles, live_obstacles, *, num_times, estimator,
                 log_failure, placement):
    """The reverse half of :func:`split_value_and_gradient`, from :func:`split_tangents`'
    output: ``(risk, gradient)``."""
    parts, result, d_parts = tangents
    count = len(parts)
    risk, g = value_and_gradient(
        lambda *a: _estimate(a[:count], a[count], placement, num_times, estimator,
                             log_failure),
        (*parts, obstacles), (True,) * count + tuple(live_obstacles), "reverse")
    sizes = [x.size for x in parts]
    grads = []
    if d_parts is not None:
        g_parts = g[:sum(sizes)]
        d_flat = jnp.concatenate([d.reshape(d.shape[0], -1) for d in d_parts], axis=-1)
        grads.append(d_flat @ g_parts)
    grads.append(g[sum(sizes):])
    ok = result == RESULTS.successful
    return jnp.where(ok, risk, jnp.nan), jnp.concatenate(grads)


def _pass_one_split_gradient(args, live, squarings, num_times, estimator, log_failure,
                             linearization, placement, num_steps):
    """One plan's risk and its gradient over the ``live`` leaves of ``args`` (as
    :func:`._forward.value_and_gradient`), by :func:`split_value_and_gradient`."""
    n_plan = len(jax.tree.leaves(args[:5]))
    size = num_times if placement == "uniform" else num_steps

    def process(*plan_args):
        return _process(placement)(*plan_args, squarings, size, linearization)

    return split_value_and_gradient(process, args[:5], live[:n_plan], args[5],
                                    live[n_plan:], num_times=num_times,
                                    estimator=estimator, log_failure=log_failure,
                                    placement=placement)


def _pass_vmapped(vehicle, velocities, durations, mean0, cov0, obstacles, vehicle_batched,
                  squarings, num_times, estimator, log_failure, linearization, placement,
                  num_steps):
    in_axes = (0 if vehicle_batched else None, 0, 0, 0, 0, None)
    return vmap_rows(lambda *a: _pass_one(*a, squarings, num_times, estimator, log_failure,
                                          linearization, placement, num_steps),
                     in_axes=in_axes)(vehicle, velocities, durations, mean0, cov0, obstacles)


@functools.partial(jax.custom_jvp, nondiff_argnums=(6, 7, 8, 9, 10, 11, 12, 13))
def _pass_rows(vehicle, velocities, durations, mean0, cov0, obstacles, vehicle_batched,
               squarings, num_times, estimator, log_failure, linearization, placement,
               num_steps):
    """:func:`_pass_one` over the leading (plan) axis of the flattened batch.

    The forward pass runs in blocks of ``_BLOCK`` plans (``lax.map``): the moments on the
    grid, (block, times, 6, 6), and the per-time crossing intermediates, (block, edges,
    times, nodes), then stay in cache instead of passing through memory between fusions.
    The adaptive placement's position process, a scan of some hundred small steps, runs
    in wider blocks of up to :data:`PROCESS_BLOCK` plans, each step's fixed cost shared
    by more plans, and its estimator within them in blocks of ``_BLOCK``. (Measured,
    1024 plans, a wall and a triangle, paired in one process, this 2-core CPU: 0.83 to
    0.87 of the time of blocks of 64 for both; one ``vmap`` of the whole batch 0.92 to
    1.02, blocks of 128 0.90 to 0.97.)
    Derivatives go through the plain ``vmap`` (the JVP rule below): reverse mode through
    the blocked loop would stack its residuals per block.

    The batch is padded (with copies of its last plan) to a whole number of blocks: a
    remainder would be a second, separately compiled copy of the block's program, and
    compilation is most of a first call's time.
    """
    size = velocities.shape[0]
    rows = (velocities, durations, mean0, cov0) + ((vehicle,) if vehicle_batched else ())
    if placement == "uniform":
        block = max(1, min(size, _BLOCK))
        pad = -size % block
    else:
        # ``outer`` blocks of ``inner`` estimator blocks of ``each`` plans, as even as
        # that allows: fewer than one padded plan per estimator block.
        outer = -(-size // PROCESS_BLOCK)
        inner = -(-size // (outer * _BLOCK))
        each = -(-size // (outer * inner))
        block = inner * each
        pad = outer * block - size
    if pad:
        rows = jax.tree.map(lambda x: jnp.concatenate([x, jnp.repeat(x[-1:], pad, 0)]), rows)

    if placement == "uniform":
        def one(xs):
            veh = xs[4] if vehicle_batched else vehicle
            return _pass_one(veh, *xs[:4], obstacles, squarings, num_times, estimator,
                             log_failure, linearization, placement, num_steps)

        return jax.lax.map(one, rows, batch_size=block)[:size]

    def whole(xs):
        veh = xs[4] if vehicle_batched else vehicle
        in_axes = (0 if vehicle_batched else None, 0, 0, 0, 0)
        parts, result = jax.vmap(
            lambda *a: _knot_process(*a, squarings, num_steps, linearization),
            in_axes=in_axes)(veh, *xs[:4])
        risk = jax.lax.map(lambda p: _estimate(p, obstacles, placement, num_times,
                                               estimator, log_failure),
                           parts, batch_size=each)
        return jnp.where(result == RESULTS.successful, risk, jnp.nan)

    blocks = jax.tree.map(lambda x: x.reshape((outer, block) + x.shape[1:]), rows)
    return jax.lax.map(whole, blocks).reshape(-1)[:size]


@_pass_rows.defjvp
def _pass_rows_jvp(vehicle_batched, squarings, num_times, estimator, log_failure,
                   linearization, placement, num_steps, primals, tangents):
    return jax.jvp(lambda *args: _pass_vmapped(*args, vehicle_batched, squarings, num_times,
                                               estimator, log_failure, linearization,
                                               placement, num_steps),
                   primals, tangents)


@functools.partial(jit, static_argnames=("squarings", "batch", "dtype", "num_times",
                                             "estimator", "log_failure", "linearization",
                                             "placement", "num_steps"))
def pass_batched(vehicle, velocities, durations, mean0, cov0, obstacles, *, squarings,
                  batch, dtype, num_times, estimator, log_failure, linearization="mean",
                  placement="uniform", num_steps=0):
    """P_pass of a batch (:func:`_pass_one` per plan); ``placement="uniform"`` is the
    even grid of ``num_times`` (``num_steps`` unused), ``"adaptive"`` ``num_times`` nodes
    among the knots of ``num_steps`` (:mod:`._nodes`)."""
    vehicle, vehicle_batched, *rows = flat_inputs(vehicle, velocities, durations, mean0,
                                                  cov0, batch, dtype)
    args = (vehicle, *rows, obstacles, vehicle_batched, squarings, num_times, estimator,
            log_failure, linearization, placement, num_steps)
    # A batch that fits one block is the plain vmap: no loop, and no custom JVP whose
    # rule would trace the whole program a second time under differentiation.
    risk = _pass_vmapped(*args) if rows[0].shape[0] <= _BLOCK else _pass_rows(*args)
    return risk.reshape(batch)


#: The derivative rule of :func:`pass_differentiable` takes forward mode for batches of
#: up to this many plans, each with at most MAX_FORWARD_INPUTS differentiated numbers
#: (4 per maneuver for a plan, more with a vehicle's or obstacles' parameters), and
#: reverse mode otherwise. Measured (plan (48), the Table I wall, 2-core CPU): one
#: plan's gradient program traced, lowered and compiled in 9.3 against 11.6 s by reverse
#: mode and ran 1.6× longer (20.8 against 13.1 ms); a first eager ``jax.grad`` took 0.61×
#: the time of before. At 4 plans and more, forward mode ran twice as slow per plan
#: (``benchmarks/README.md``).
FORWARD_MAX_PLANS = 1
MAX_FORWARD_INPUTS = 64


@functools.partial(jit, static_argnames=("live", "method", "squarings", "batch", "dtype",
                                             "num_times", "estimator", "log_failure",
                                             "linearization", "placement", "num_steps"))
def pass_gradient_batched(vehicle, velocities, durations, mean0, cov0, obstacles, *, live,
                          method, squarings, batch, dtype, num_times, estimator,
                          log_failure, linearization, placement="uniform", num_steps=0):
    """:func:`pass_batched`, and each plan's gradient with respect to its own inputs
    (its rows of the broadcast batch, and the shared vehicle and obstacles) that ``live``
    flags: ``(risk batch, gradient batch + (n,))``, the gradient raveled in the leaf
    order of ``(vehicle, velocities, durations, mean0, cov0, obstacles)``. ``method``:
    ``"forward"`` (:func:`_pass_one_split_gradient` per plan) or ``"reverse"`` (the
    gradient of the batch's sum through the plain ``vmap``, as the blocked loop of
    :func:`_pass_rows` would stack its residuals per block)."""
    vehicle, vehicle_batched, *rows = flat_inputs(vehicle, velocities, durations, mean0,
                                                  cov0, batch, dtype)
    size = rows[0].shape[0]
    if method == "forward":
        def one(veh, *xs):
            return _pass_one_split_gradient((veh, *xs, obstacles), live, squarings,
                                            num_times, estimator, log_failure,
                                            linearization, placement, num_steps)

        in_axes = (0 if vehicle_batched else None, 0, 0, 0, 0)
        risk, grad = vmap_rows(one, in_axes=in_axes)(vehicle, *rows)
        return risk.reshape(batch), grad.reshape(batch + grad.shape[-1:])
    # Reverse mode: the gradient of the batch's sum, in which each plan's rows reach its
    # own risk only; the differentiated shared leaves (the vehicle's, the obstacles')
    # are given one copy per plan, so that their gradient is per plan too.
    args = (vehicle, *rows, obstacles)
    leaves, tree = jax.tree.flatten(args)
    n_vehicle = len(jax.tree.leaves(vehicle))
    per_plan = [vehicle_batched if i < n_vehicle else i < n_vehicle + 4
                for i in range(len(leaves))]
    leaves = [x if own or not flag else jnp.broadcast_to(x, (size,) + x.shape)
              for x, own, flag in zip(leaves, per_plan, live)]
    axes = tree.unflatten([0 if own or flag else None for own, flag in zip(per_plan, live)])
    picked = [i for i, flag in enumerate(live) if flag]

    def total(values):
        new = list(leaves)
        for i, value in zip(picked, values):
            new[i] = value
        risk = jax.vmap(lambda *a: _pass_one(*a, squarings, num_times, estimator,
                                             log_failure, linearization, placement,
                                             num_steps),
                        in_axes=axes)(*tree.unflatten(new))
        return jnp.sum(risk), risk

    grads, risk = jax.grad(total, has_aux=True)([leaves[i] for i in picked])
    grad = jnp.concatenate([g.reshape(size, -1).astype(risk.dtype) for g in grads], axis=-1)
    return risk.reshape(batch), grad.reshape(batch + grad.shape[-1:])


def _pass_value(vehicle, velocities, durations, mean0, cov0, obstacles, options):
    return pass_batched(vehicle, velocities, durations, mean0, cov0, obstacles,
                        **dict(options))


pass_differentiable = jax.custom_jvp(_pass_value, nondiff_argnums=(6,))
pass_differentiable.__doc__ = """:func:`pass_batched` (its keyword options as the
sorted items ``options``), with the derivative rule below.

The JVP rule computes each plan's gradient with respect to the differentiated inputs
(those whose tangents are not symbolic zeros) in one compiled program,
:func:`pass_gradient_batched`, and returns ``∇P · t``: ``jax.grad`` then transposes
only that product. Under an eager ``jax.grad`` the rule's primals are concrete, so that
program is compiled on its own, with :mod:`._jit`'s options (the loop emitters, which
halve its compile), where before the whole differentiated program took the plain
``jax.jit``'s. A single plan's gradient is taken by forward mode, whose program traces
and compiles faster than reverse mode's; batches take reverse mode
(:data:`FORWARD_MAX_PLANS`)."""


def _pass_jvp(options, primals, tangents):
    live = live_leaves(primals, tangents)
    kw = dict(options)
    vehicle = primals[0]
    core = len(vehicle.batch_shape)
    batch = kw["batch"]
    m = primals[1].shape[-2]
    # The numbers of one plan in each leaf: the vehicle's own (past its batch axes) and
    # the plan's rows; the obstacles are shared.
    # (``np.shape``: a vehicle's parameters may be Python numbers.)
    tails = ([np.shape(x)[core:] for x in jax.tree.leaves(vehicle)]
             + [(m, 3), (m,), (6,), (6, 6)]
             + [np.shape(x) for x in jax.tree.leaves(primals[5])])
    count = sum(math.prod(t) for t, flag in zip(tails, live) if flag)
    if count == 0:
        value = _pass_value(*primals, options)
        return value, jnp.zeros_like(value)
    size = math.prod(batch)
    method = ("forward" if size <= FORWARD_MAX_PLANS and count <= MAX_FORWARD_INPUTS
              else "reverse")
    value, grad = pass_gradient_batched(*primals, live=live, method=method, **kw)
    dtype = kw["dtype"]
    parts = []
    leaves, tree = jax.tree.flatten(primals)
    for leaf, t, tail, flag in zip(leaves, tree.flatten_up_to(tangents), tails, live):
        if flag:
            shared = np.ndim(leaf) == len(tail)  # no batch axes of its own
            full = tail if shared else batch + tail
            t = jnp.broadcast_to(jnp.asarray(t, dtype), full).reshape((-1,))
            parts.append(jnp.broadcast_to(t, (size, t.shape[0])) if shared
                         else t.reshape(size, -1))
    t_flat = jnp.concatenate(parts, axis=-1).reshape(batch + (count,))
    return value, jnp.sum(grad * t_flat, axis=-1)


pass_differentiable.defjvp(_pass_jvp, symbolic_zeros=True)


def pass_probability(vehicle, plan: Plan, obstacles, *, estimator: str = "rice",
                     num_times: int | None = None, initial_mean=None, initial_cov=None,
                     log_failure: bool = False, chunk_size: int = 4096,
                     progress: bool | None = None, linearization: str = "mean",
                     placement: str = "adaptive", num_steps: int | None = None):
    """Probability that the vehicle's path touches no obstacle over the whole plan.

    The moments give the Gaussian position process at ``num_times`` instants, placed
    where the obstacles are (``placement="adaptive"``, default: the moments stepped on
    an even grid of ``num_steps`` times and interpolated, the instants placed by the
    mean path's encounters with the obstacles' edges, :mod:`uncertainty_jax._nodes`) or
    on an even grid (``"uniform"``: the moments at every instant). The estimators are
    described in
    :mod:`uncertainty_jax._estimators` (and in the README): ``"rice"`` (default,
    continuous-time crossings), ``"poisson"``, ``"marginal"`` (worst instant) and
    ``"union"`` (union bound over the grid).

    The moments are those of :func:`propagate` with the same ``linearization``:
    ``"mean"`` (default) linearises the nonlinear closed loop about its mean path
    (:mod:`uncertainty_jax._extended`), which follows the real vehicle in turns;
    ``"reference"`` is the paper's closed form about the reference (Table I). The
    ``"mean"`` moments carry third central moments, and with them the crossing rates
    are those of the one-term Edgeworth series of the position's law, skewed in turns
    (:func:`._crossings.log_crossing_rate`, (R2)); the other two carry none, and their
    law is Gaussian.

    **Arguments:**

    - ``vehicle``: a :class:`Vehicle` or :class:`VehicleModel` (its batch axes broadcast
      with the plan's).
    - ``plan``: a :class:`Plan`, batch shape ``P``. The reference starts at the origin.
    - ``obstacles``: a list of :class:`Obstacle` (:class:`Segment`, :class:`Polygon`,
      :class:`Circle`; global frame).
    - ``estimator``: one of ``"rice"``, ``"poisson"``, ``"marginal"``, ``"union"``.
    - ``num_times``: number of instants (>= 3) for the time integral; by default 121
      (adaptive) or 301 (uniform).
    - ``placement``: ``"adaptive"`` or ``"uniform"``, as above. The union bound sums over
      the instants, so its value depends on where they are.
    - ``num_steps``: adaptive only, the moments' even grid (>= 3; default 101). The
      error of the stepped moments grows with ``‖A₀‖₁·T/num_steps``: on the Otter's
      50 s turn (knots 0.5 s apart, ‖A₀‖₁h ≈ 10) P_pass of a wall along the turn is
      0.8685 at 101 against 0.8712 at 501 and a nonlinear Monte Carlo of
      0.8771 ± 0.0023 (``benchmarks/README.md``); a faster loop or a longer plan needs
      more.
    - ``initial_mean``, ``initial_cov``: as in :func:`propagate`.
    - ``log_failure``: return ``log(1 − P_pass)`` instead, accurate where ``P_pass ≈ 1``
      (use it as a risk objective for tuning).
    - ``chunk_size``: with concrete inputs, batches larger than this are processed in
      chunks of this many plans (one compiled program; memory stays bounded, about
      ``chunk_size · (num_times + 2 num_steps)`` kB). Under ``jit`` the whole batch is
      one program.
    - ``progress``: show a tqdm bar over the chunks; by default only when there are 8 or
      more of them.
    - ``linearization``: ``"mean"``, ``"sigma"`` (see :func:`propagate`) or
      ``"reference"``, as above.

    **Returns:** ``P_pass`` of shape ``P`` (NaN where the moments are invalid, including
    a mean heading error past ±π/2 under ``"mean"``). A start
    inside a polygon gives 0. Differentiable with respect to the plan (velocities and
    durations), the vehicle and the obstacles; jittable and vmappable.
    """
    check_vehicle(vehicle, "pass_probability")
    if not isinstance(plan, Plan):
        raise TypeError(f"plan must be a uncertainty_jax.Plan, got {type(plan).__name__}")
    num_times, num_steps = check_instants(placement, num_times, num_steps)
    obstacles = check_risk_arguments(obstacles, estimator, linearization, num_times,
                                     chunk_size)
    dtype = dtype_of(vehicle, plan.velocities, plan.durations,
                     *[leaf for ob in obstacles for leaf in jax.tree.leaves(ob)])
    mean0 = jnp.zeros((6,), dtype) if initial_mean is None else initial_mean
    cov0 = jnp.zeros((6, 6), dtype) if initial_cov is None else initial_cov
    mean0 = _checks.as_float_array(mean0, "initial_mean", (6,), batch=True)
    cov0 = _checks.as_float_array(cov0, "initial_cov", (6, 6), batch=True)
    _checks.check_finite(mean0, "initial_mean")
    _checks.check_symmetric_psd(cov0, "initial_cov")
    vehicle_batch = vehicle.batch_shape
    try:
        batch = tuple(np.broadcast_shapes(plan.batch_shape, mean0.shape[:-1],
                                          cov0.shape[:-2], vehicle_batch))
    except ValueError:
        raise ValueError(f"batch shapes do not broadcast: plan {plan.batch_shape}, "
                         f"initial_mean {tuple(mean0.shape[:-1])}, initial_cov "
                         f"{tuple(cov0.shape[:-2])}, vehicle {vehicle_batch}") from None
    if _checks.is_concrete(plan.durations):
        total = np.asarray(plan.durations, np.float64).sum(-1)
        if np.any(total <= 0):
            raise ValueError("every plan needs a positive total duration")
    steps = num_times if placement == "uniform" else num_steps
    squarings = grid_squarings(vehicle, plan, steps) or (DEFAULT_SQUARINGS,
                                                         DEFAULT_SQUARINGS)
    obstacles = cast_obstacles(obstacles, dtype)
    kwargs = dict(squarings=squarings, dtype=jnp.dtype(dtype), num_times=int(num_times),
                  estimator=estimator, log_failure=bool(log_failure),
                  linearization=linearization, placement=placement,
                  num_steps=int(num_steps) if placement == "adaptive" else 0)
    size = int(np.prod(batch, dtype=np.int64))
    leaves = (plan.velocities, plan.durations, mean0, cov0) + tuple(jax.tree.leaves(vehicle))
    if size <= chunk_size or not _checks.is_concrete(*leaves):
        out = pass_differentiable(vehicle, plan.velocities, plan.durations, mean0, cov0,
                                  obstacles, tuple(sorted(dict(kwargs, batch=batch).items())))
    else:
        out = _pass_chunked(vehicle, plan, mean0, cov0, obstacles, batch, int(chunk_size),
                            progress, kwargs)
    warn_trims(vehicle, plan, lambda: ~jnp.isfinite(out), "pass_probability")
    return out


def check_risk_arguments(obstacles, estimator, linearization, num_times, chunk_size):
    """The checks of :func:`pass_probability`'s options (``ValueError`` naming the
    argument); returns the checked obstacles."""
    obstacles = check_obstacles(obstacles)
    check_estimator(estimator)
    check_linearization(linearization)
    if isinstance(num_times, bool) or not isinstance(num_times, (int, np.integer)) \
            or num_times < 3:
        raise ValueError(f"num_times must be an int >= 3, got {num_times!r}")
    if isinstance(chunk_size, bool) or not isinstance(chunk_size, (int, np.integer)) \
            or chunk_size < 1:
        raise ValueError(f"chunk_size must be a positive int, got {chunk_size!r}")
    return obstacles


def _pass_chunked(vehicle, plan, mean0, cov0, obstacles, batch, chunk, progress, kwargs):
    """The batch, flattened, in chunks of ``chunk`` plans (the last one padded, so that
    one compiled program serves all); results gathered on the host."""
    size = int(np.prod(batch, dtype=np.int64))
    core = len(vehicle.batch_shape)
    vehicle_batched = core > 0

    def flat(x, tail):
        return np.broadcast_to(np.asarray(x), batch + tail).reshape((size,) + tail)

    m = plan.num_maneuvers
    parts = [flat(plan.velocities, (m, 3)), flat(plan.durations, (m,)), flat(mean0, (6,)),
             flat(cov0, (6, 6))]
    if vehicle_batched:
        vleaves, vdef = jax.tree.flatten(vehicle)
        vparts = [flat(x, x.shape[core:]) for x in vleaves]
    def evaluate(take):
        veh = jax.tree.unflatten(vdef, [x[take] for x in vparts]) if vehicle_batched \
            else vehicle
        return pass_batched(veh, *(p[take] for p in parts), obstacles, batch=(chunk,),
                            **kwargs)

    out = in_chunks(size, chunk, progress, evaluate, kwargs["dtype"])
    return jnp.asarray(out.reshape(batch))


def pass_probability_from_moments(moments, plan: Plan, obstacles, *, estimator="rice",
                                  linearization="mean"):
    """The estimators of :func:`pass_probability` applied to given moments, e.g. the
    sample moments of a Monte Carlo run ("P_pass from statistics" in Table I).

    ``moments``: a :class:`Moments`-like object for one plan with ``mean`` (K, 6),
    ``cov`` (K, 6, 6) and ``reference`` (K, 3) on the even grid
    ``linspace(0, plan duration, K)``, K >= 3. ``linearization`` says about which point
    the velocity over ground ``J(ψ)ν`` is linearised: the mean error (``"mean"``, right
    for sample moments and for the extended propagation) or the reference
    (``"reference"``, the paper's model). Moments without third cumulants: the law of
    the crossing rates is Gaussian here (:func:`pass_probability`'s default takes the
    third cumulants its moments carry).
    """
    obstacles = check_obstacles(obstacles)
    check_estimator(estimator)
    check_linearization(linearization)
    mean = jnp.asarray(moments.mean)
    k = mean.shape[-2]
    if mean.ndim != 2 or k < 3 or plan.batch_shape != ():
        raise ValueError("moments must be for one plan on an even grid of K >= 3 times")
    dtype = mean.dtype
    _, nu_r, weights = _grid_inputs(jnp.asarray(plan.velocities, dtype),
                                    jnp.asarray(plan.durations, dtype), k)
    obstacles = cast_obstacles(obstacles, dtype)
    return _risk_one_jit(mean, jnp.asarray(moments.cov, dtype),
                         jnp.asarray(moments.reference, dtype), nu_r, weights, obstacles,
                         estimator=estimator, log_failure=False,
                         about_mean=linearization != "reference")


_risk_one_jit = jit(risk_on_grid, static_argnames=("estimator", "log_failure",
                                                "about_mean"))
