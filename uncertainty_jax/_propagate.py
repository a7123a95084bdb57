"""Mean and covariance of the path-following error along a plan, at any times."""

from __future__ import annotations

import functools

import jax
import jax.numpy as jnp
import numpy as np

from . import _checks
from ._batching import (flat, flat_inputs, grid_squarings, host_squarings, steps_for,
                        time_mode, vmap_rows)
from ._dynamics import dtype_of, error_dynamics, trim_checks
from ._extended import MEAN_STEP, check_linearization, moments_at
from ._linalg import congruence, mv, pack_sym, unpack_sym
from ._moments import RESULTS, Moments, result_code
from ._plan import Plan, arc, compose, start_poses
from ._transition import DEFAULT_SQUARINGS, transition
from ._model import check_vehicle, trimmed_plans, warn_trims
from ._jit import jit


def _take(table, idx):
    """``table[idx]`` along axis 0. For the few rows of a per-maneuver table a one-hot
    sum is one fused elementwise loop, much faster on CPU than XLA's gather."""
    rows = table.shape[0]
    if rows > 8:
        return table[idx]
    onehot = jnp.asarray(idx)[..., None] == jnp.arange(rows)
    onehot = onehot.reshape(onehot.shape + (1,) * (table.ndim - 1))
    # where, not a product: a non-finite row must not leak into the others.
    return jnp.sum(jnp.where(onehot, table, 0.0), axis=onehot.ndim - table.ndim)


def propagate_one(vehicle, velocities, durations, times, mean0, cov0, squarings, mode):
    """One plan: velocities (M, 3), durations (M,), times (K,); see :func:`propagate`.

    ``mode`` (static) says what the host knows of ``times``: ``"uniform"`` (increasing and
    evenly spaced), ``"sorted"`` (non-decreasing) or ``"general"`` (any order).
    """
    s_full, s_step = squarings
    trims = vehicle.trim(velocities)
    a0, d, w = error_dynamics(vehicle, velocities, trims)
    dtype = a0.dtype
    num = durations.shape[0]
    ends = jnp.cumsum(durations)
    starts = ends - durations
    total = ends[-1]
    tol = 8 * jnp.finfo(dtype).eps * jnp.maximum(total, 1.0)
    inputs_ok = (
        jnp.all(jnp.isfinite(velocities)) & jnp.all(jnp.isfinite(durations))
        & jnp.all(durations >= 0) & jnp.all(jnp.isfinite(times))
        & jnp.all(times >= -tol) & jnp.all(times <= total + tol)
    )

    # Whole maneuvers, chained with the transition rule (44)-(45): the position error and
    # the covariance are continuous, the velocity error jumps by −Δν_r. Only the start of
    # each maneuver is needed, so the last maneuver's whole-span operator is never formed.
    phi, g, q, ok_full = transition(a0[:-1], d[:-1], w, durations[:-1], s_full)

    # Output times, in increasing order. A time on a boundary belongs to the maneuver
    # that ends there (left limit); each time is reached from the previous one when both
    # lie in the same maneuver, else from the start of its maneuver, so every step is
    # short and the per-maneuver operators are never recomputed for long spans.
    order = jnp.argsort(times) if mode == "general" else None
    ts = times if order is None else times[order]
    # compare_all: one fused comparison for the few maneuver ends, no search loop.
    idx = jnp.clip(jnp.searchsorted(ends, ts, side="left", method="compare_all"), 0, num - 1)
    tau = jnp.clip(ts - starts[idx], 0.0, durations[idx])
    same = jnp.concatenate([jnp.zeros((1,), bool), idx[1:] == idx[:-1]])
    if mode == "uniform":
        # Evenly spaced times: every step inside a maneuver has the same length, so two
        # operators per maneuver serve all K times (one for the spacing, one for the
        # first time after the maneuver's start).
        first = jnp.zeros((num,), dtype).at[idx].add(jnp.where(same, 0.0, tau))
        spacing = jnp.full((num,), ts[-1] - ts[0], dtype) / (ts.shape[0] - 1)
        both = transition(jnp.concatenate([a0, a0]), jnp.concatenate([d, d]), w,
                          jnp.concatenate([spacing, first]), s_step)
        step_ops = tuple(x[:num] for x in both[:3])
        first_ops = tuple(x[num:] for x in both[:3])
        ok_step = both[3]
    else:
        since_prev = jnp.concatenate([ts[:1], ts[1:] - ts[:-1]])
        step = jnp.where(same, jnp.minimum(since_prev, tau), tau)
        step_ops = transition(_take(a0, idx), _take(d, idx), w, step, s_step)
        ok_step = step_ops[3]
        step_ops = step_ops[:3]

    # Invalid inputs poison the initial state, so that every output is NaN without a
    # pass over the (K, 6, 6) outputs.
    ops_ok = jnp.all(ok_full) & jnp.all(ok_step)
    ok = inputs_ok & ops_ok
    mean0 = jnp.where(ok, mean0, jnp.nan)
    cov0 = jnp.where(ok, cov0, jnp.nan)

    jumps = velocities[1:] - velocities[:-1]
    jumps = jnp.concatenate([jumps, jnp.zeros_like(jumps)], axis=-1)

    def across(carry, op):
        mean, cov = carry
        phi_m, g_m, q_m, jump_m = op
        end = (mv(phi_m, mean) + g_m - jump_m, congruence(phi_m, cov) + q_m)
        return end, end

    _, (later_mean, later_cov) = jax.lax.scan(across, (mean0, cov0), (phi, g, q, jumps))
    start_mean = jnp.concatenate([mean0[None], later_mean])
    start_cov = jnp.concatenate([cov0[None], later_cov])

    if mode == "uniform":
        # The first time in each maneuver, reached from the maneuver's start.
        phi_f, g_f, q_f = first_ops
        fresh_mean = mv(phi_f, start_mean) + g_f
        fresh_cov = congruence(phi_f, start_cov) + q_f

        def along(carry, x):
            same_k, idx_k = x
            phi_t, g_t, q_t = (_take(op, idx_k) for op in step_ops)
            mean = jnp.where(same_k, mv(phi_t, carry[0]) + g_t, _take(fresh_mean, idx_k))
            cov = jnp.where(same_k, congruence(phi_t, carry[1]) + q_t,
                            _take(fresh_cov, idx_k))
            return (mean, cov), (mean, pack_sym(cov))

        xs = (same, idx)
    else:
        def along(carry, x):
            same_k, idx_k, phi_t, g_t, q_t = x
            mean = jnp.where(same_k, carry[0], _take(start_mean, idx_k))
            cov = jnp.where(same_k, carry[1], _take(start_cov, idx_k))
            out = (mv(phi_t, mean) + g_t, congruence(phi_t, cov) + q_t)
            return out, (out[0], pack_sym(out[1]))

        xs = (same, idx) + step_ops
    # The scan stacks its outputs time-major and XLA then moves them plan-major: the
    # covariances travel as their 21 upper-triangle entries, not 36, and are unpacked
    # once at the end (the time path is bound by this data movement).
    _, (mean, cov) = jax.lax.scan(along, (mean0, cov0), xs)
    cov = unpack_sym(cov, cov0.shape[-1])
    if order is not None:
        inverse = jnp.argsort(order)
        mean, cov, idx, tau = mean[inverse], cov[inverse], idx[inverse], tau[inverse]

    pose0 = start_poses(velocities, durations)
    reference = compose(_take(pose0, idx), arc(_take(velocities, idx), tau))
    reference = jnp.where(ok, reference, jnp.nan)
    # A covariance entry overflows only with a diagonal one (|Σᵢⱼ|² <= ΣᵢᵢΣⱼⱼ), so the
    # diagonal and the mean suffice to detect overflow.
    finite = (jnp.all(jnp.isfinite(mean))
              & jnp.all(jnp.isfinite(jnp.diagonal(cov, axis1=-2, axis2=-1))))
    result = result_code((inputs_ok, RESULTS.invalid_input),
                         (ops_ok, RESULTS.too_few_squarings),
                         *trim_checks(vehicle, a0, trims, durations),
                         (finite, RESULTS.nonfinite))
    return Moments(mean, cov, reference, result)


@functools.partial(jit, static_argnames=("squarings", "vehicle_batched", "mode"))
def _propagate_flat(vehicle, velocities, durations, times, mean0, cov0, squarings,
                    vehicle_batched, mode="general"):
    in_axes = (0 if vehicle_batched else None, 0, 0, 0, 0, 0, None, None)
    fn = vmap_rows(propagate_one, in_axes=in_axes)
    return fn(vehicle, velocities, durations, times, mean0, cov0, squarings, mode)


def propagate(vehicle, plan: Plan, times, initial_mean=None, initial_cov=None,
              *, squarings: int | None = None, linearization: str = "reference",
              num_steps: int | None = None) -> Moments:
    """Mean and covariance of the tracking error at ``times``, in closed form.

    Per maneuver the reference-local error obeys ``ė₀ = A₀e₀ + d + w`` (40) with constant
    coefficients (27), (39), (43), so (transition operators, see ``_transition``)

    - mean (30), (41): ``ē₀(t) = e^{A₀τ} ē₀(t₀) + ∫₀^τ e^{A₀s} ds · d``;
    - covariance (32): ``Σ₀(t) = e^{A₀τ} Σ₀(t₀) e^{A₀ᵀτ} + ∫₀^τ e^{A₀s} W e^{A₀ᵀs} ds``;
    - between maneuvers (44)-(45): ``ν_e⁺ = ν_e⁻ − (ν_r⁺ − ν_r⁻)``, position error and
      covariance unchanged;
    - global frame (23)-(24): ``ē = J_r ē₀``, ``Σ = J_r Σ₀ J_rᵀ``.

    **Times on a boundary.** A time exactly at the end of maneuver j returns the moments
    at the end of maneuver j, before the transition jump (the left limit); any later time
    is past the jump. ``t = 0`` returns the initial moments, and the plan's end time the
    moments at the end of its last maneuver of positive duration (padding is inert).

    **Arguments:**

    - ``vehicle``: a :class:`Vehicle` or :class:`VehicleModel` (leading batch axes
      broadcast with the plan's).
    - ``plan``: a :class:`Plan`, batch shape ``P``.
    - ``times``: seconds from the plan's start, shape (..., K), broadcast against ``P``;
      any order, each within ``[0, plan duration]``.
    - ``initial_mean``: ``ē₀(0)`` relative to the first maneuver's reference, (..., 6);
      default zero.
    - ``initial_cov``: ``Σ₀(0)``, (..., 6, 6), symmetric PSD; default zero.
    - ``squarings``: static number of doublings for every operator. By default it is
      chosen from the data when the values are concrete, and is 24 under a
      transformation (jit/grad of a caller), which covers ``‖A₀‖₁·τ <= 2·10⁶``.
    - ``linearization``: ``"reference"`` (default), the paper's closed form above,
      linearised about ``e₀ = 0``; or ``"mean"``, linearised about the nonlinear mean
      path (``ṁ = F(m)``, ``Σ̇ = A(m)Σ + ΣA(m)ᵀ + W``, and the mean ``m + δ`` with the
      curvature correction ``δ̇ = A(m)δ + ½ tr(∂²F(m)Σ)``, see ``_extended``), which
      follows the real vehicle in turns and is what :func:`pass_probability` uses by
      default; or
      ``"sigma"``, the same with the Jacobian averaged over the unscented points of the
      current covariance (statistical linearisation, ``E[∂F/∂e]``), for plants whose
      damping is quadratic (a :class:`VehicleModel` such as :func:`otter`), where the
      Jacobian at the mean misses the damping that the spread itself brings.
    - ``num_steps``: for ``"mean"`` and ``"sigma"``, the internal grid ``linspace(0, T, num_steps)`` the
      mean path is stepped on (static). By default steps of at most 0.1 s when the
      durations are concrete, else 301.

    **Returns:** :class:`Moments`.

    The numerical core is one jitted, vmapped XLA program for the whole batch; this
    function composes with ``jax.jit``, ``jax.vmap``, ``jax.grad`` and ``jax.jacfwd``.
    Invalid values raise ``ValueError`` here when they are concrete; under a
    transformation they set ``valid = False`` (and NaN) in the result.
    """
    check_vehicle(vehicle, "propagate")
    if not isinstance(plan, Plan):
        raise TypeError(f"plan must be a uncertainty_jax.Plan, got {type(plan).__name__}")
    times = _checks.as_float_array(times, "times", (None,), batch=True)
    num_times = times.shape[-1]
    if num_times < 1:
        raise ValueError("times must hold at least one time, got shape "
                         f"{tuple(times.shape)}")
    dtype = dtype_of(vehicle, plan.velocities, plan.durations, times)
    if initial_mean is None:
        initial_mean = jnp.zeros((6,), dtype)
    if initial_cov is None:
        initial_cov = jnp.zeros((6, 6), dtype)
    mean0 = _checks.as_float_array(initial_mean, "initial_mean", (6,), batch=True)
    cov0 = _checks.as_float_array(initial_cov, "initial_cov", (6, 6), batch=True)
    dtype = jnp.result_type(dtype, mean0, cov0)
    _checks.check_finite(mean0, "initial_mean")
    _checks.check_symmetric_psd(cov0, "initial_cov")

    vehicle_batch = vehicle.batch_shape
    vehicle.check_batch()
    try:
        batch = tuple(np.broadcast_shapes(plan.batch_shape, times.shape[:-1],
                                          mean0.shape[:-1], cov0.shape[:-2], vehicle_batch))
    except ValueError:
        raise ValueError(
            "batch shapes do not broadcast: plan " f"{plan.batch_shape}, times "
            f"{tuple(times.shape[:-1])}, initial_mean {tuple(mean0.shape[:-1])}, "
            f"initial_cov {tuple(cov0.shape[:-2])}, vehicle {vehicle_batch}"
        ) from None

    if _checks.is_concrete(times, plan.durations):
        total = np.asarray(plan.durations, np.float64).sum(-1)
        t = np.asarray(times, np.float64)
        _checks.check_finite(t, "times")
        tol = 8 * float(jnp.finfo(dtype).eps) * np.maximum(total, 1.0)[..., None]
        if np.any(t < -tol) or np.any(t > total[..., None] + tol):
            raise ValueError(
                f"times must lie in [0, plan duration]; got times in [{t.min():.6g}, "
                f"{t.max():.6g}] for plan durations in [{total.min():.6g}, {total.max():.6g}]"
            )
    check_linearization(linearization)
    if linearization != "reference":
        num_steps = steps_for(plan, num_steps, MEAN_STEP)
        if squarings is None:
            found = grid_squarings(vehicle, plan, num_steps)
            squarings = DEFAULT_SQUARINGS if found is None else found[1]
        elif not (isinstance(squarings, int) and squarings >= 0):
            raise ValueError(f"squarings must be a non-negative int or None, got "
                             f"{squarings!r}")
        out = _extended_batched(vehicle, plan.velocities, plan.durations, times, mean0,
                                cov0, squarings=int(squarings), batch=batch,
                                dtype=jnp.dtype(dtype), num_steps=num_steps,
                                statistical=linearization == "sigma")
        warn_trims(vehicle, plan, lambda: out.result != RESULTS.successful, "propagate")
        return out
    mode = time_mode(times)
    if not (squarings is None or (isinstance(squarings, int) and squarings >= 0)):
        raise ValueError(f"squarings must be a non-negative int or None, got {squarings!r}")
    core, feedback = vehicle, None
    concrete = _checks.is_concrete(*jax.tree.leaves(vehicle), plan.velocities,
                                   plan.durations, times)
    if concrete and vehicle.checks_trims and not vehicle_batch:
        # A model's trims, their tests and the bound on A₀ in one program, once: the
        # propagation reads them rather than finding the trims a second time.
        core, feedback = trimmed_plans(vehicle, plan.velocities)
    if squarings is None:
        if concrete:
            squarings = host_squarings(vehicle, plan.velocities, plan.durations, times,
                                       feedback)
        else:
            squarings = (DEFAULT_SQUARINGS, DEFAULT_SQUARINGS)
    else:
        squarings = (squarings, squarings)

    out = _propagate_batched(core, plan.velocities, plan.durations, times, mean0, cov0,
                             squarings=squarings, batch=batch, dtype=jnp.dtype(dtype),
                             mode=mode)
    warn_trims(vehicle, plan, lambda: out.result != RESULTS.successful, "propagate")
    return out


@functools.partial(jit, static_argnames=("squarings", "batch", "dtype", "num_steps",
                                             "statistical"))
def _extended_batched(vehicle, velocities, durations, times, mean0, cov0, *, squarings,
                      batch, dtype, num_steps, statistical=False):
    """:func:`_extended.moments_at` over the flattened batch, as one program."""
    vehicle, vehicle_batched, vel, dur, mean0, cov0 = flat_inputs(
        vehicle, velocities, durations, mean0, cov0, batch, dtype)
    flat_times = flat(times, times.shape[-1:], batch, dtype)
    in_axes = (0 if vehicle_batched else None, 0, 0, 0, 0, 0)
    mean, cov, reference, result = vmap_rows(
        lambda *a: moments_at(*a, num_steps, squarings, statistical), in_axes=in_axes)(
        vehicle, vel, dur, flat_times, mean0, cov0)
    # Invalid runs are NaN throughout.
    ok = result == RESULTS.successful
    mean = jnp.where(ok[:, None, None], mean, jnp.nan)
    cov = jnp.where(ok[:, None, None, None], cov, jnp.nan)
    out = Moments(mean, cov, jnp.where(ok[:, None, None], reference, jnp.nan), result)
    return jax.tree_util.tree_map(lambda x: x.reshape(batch + x.shape[1:]), out)


@functools.partial(jit, static_argnames=("squarings", "batch", "dtype", "mode"))
def _propagate_batched(vehicle, velocities, durations, times, mean0, cov0, *, squarings,
                       batch, dtype, mode):
    """Broadcast everything to ``batch``, flatten it, run the vmapped core, unflatten.
    All inside one jit, so that a call costs one dispatch whatever the batch shape."""
    vehicle, vehicle_batched, vel, dur, mean0, cov0 = flat_inputs(
        vehicle, velocities, durations, mean0, cov0, batch, dtype)
    out = _propagate_flat(vehicle, vel, dur, flat(times, times.shape[-1:], batch, dtype),
                          mean0, cov0, squarings, vehicle_batched, mode)
    return jax.tree_util.tree_map(lambda x: x.reshape(batch + x.shape[1:]), out)
