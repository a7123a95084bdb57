"""Monte Carlo of the nonlinear closed loop: the ground truth the closed form is judged by."""

from __future__ import annotations

import dataclasses
import functools

import jax
import jax.numpy as jnp
import numpy as np

from . import _checks
from ._nonlinear import closed_loop_drift
from ._obstacles import polyline_hits
from ._plan import Plan, arc, compose, rotation, start_poses
from ._dynamics import dtype_of
from ._model import check_vehicle, warn_trims
from ._jit import jit


@functools.partial(jax.tree_util.register_dataclass, data_fields=["local", "pose"],
                   meta_fields=[])
@dataclasses.dataclass(frozen=True)
class Samples:
    """Simulated paths at the requested times.

    - ``local``: reference-local errors ``e₀ = [ν − ν_r, J(ψ_r)ᵀ(η − η_r)]``, (S, K, 6),
      ordered like :attr:`Moments.mean` (index 4 is the cross-track error).
    - ``pose``: the vehicle's global pose ``η = [X, Y, ψ]``, (S, K, 3).
    """

    local: jax.Array
    pose: jax.Array

    def pass_fraction(self, obstacles) -> jax.Array:
        """Fraction of the simulated paths that touch no obstacle: the Monte Carlo
        counterpart of :func:`pass_probability`.

        Each path is the polyline through its poses at the simulated ``times`` (so
        simulate on a fine grid, e.g. every ``dt``), checked with the same edge geometry
        as the analytic estimators; a path starting inside a polygon touches it.
        """
        return 1.0 - jnp.mean(polyline_hits(self.pose[..., :2], obstacles))

    def statistics(self):
        """Sample mean (K, 6) and covariance (K, 6, 6) of the local errors."""
        mean = jnp.mean(self.local, axis=0)
        dev = self.local - mean
        n = self.local.shape[0]
        cov = jnp.einsum("ski,skj->kij", dev, dev) / max(n - 1, 1)
        return mean, cov


def _schedule(durations, times, dt):
    """Step sizes covering [0, T] with steps <= dt that land exactly on every maneuver
    boundary and every output time; which step ends at which output; which maneuver each
    step is in."""
    ends = np.cumsum(durations)
    total = float(ends[-1])
    knots = [np.linspace(0.0, total, int(np.ceil(total / dt)) + 1), ends, times, [0.0]]
    grid = np.unique(np.clip(np.concatenate(knots), 0.0, total))
    # Merge knots closer than a rounding error.
    keep = np.concatenate([[True], np.diff(grid) > 1e-12 * max(total, 1.0)])
    grid = grid[keep]
    steps = np.diff(grid)
    mid = 0.5 * (grid[:-1] + grid[1:])
    maneuver = np.minimum(np.searchsorted(ends, mid, side="left"), len(durations) - 1)
    # Output k is read after the step ending nearest to it (index into the states after
    # each step; -1 means the initial state).
    at = np.array([int(np.argmin(np.abs(grid - t))) - 1 for t in times])
    return steps, maneuver, at


@functools.partial(jit, static_argnames=("slots",))
def _simulate_chunk(vehicle, velocities, pose0, starts, steps, maneuver, step_start, slot,
                    keys, initial, slots):
    # A symmetric square root of W_ν: valid for any PSD noise, singular included.
    lam, vec = jnp.linalg.eigh(vehicle.noise)
    root = vec * jnp.sqrt(jnp.maximum(lam, 0.0))
    trims = vehicle.trim(velocities)

    def reference(m, t):
        return velocities[m], compose(pose0[m], arc(velocities[m], t - starts[m]))

    def one(key, x0):
        def step(carry, inp):
            x, buf = carry
            h, m, t0, k, out = inp
            nu_r0, pose_r0 = reference(m, t0)
            nu_r1, pose_r1 = reference(m, t0 + h)
            dw = jnp.sqrt(h) * (root @ jax.random.normal(k, (3,), steps.dtype))
            noise = jnp.concatenate([dw, jnp.zeros(3, steps.dtype)])
            # Stochastic Heun (predictor-corrector) for additive noise.
            trim = trims.at(m)
            f0 = closed_loop_drift(vehicle, trim, nu_r0, pose_r0, x)
            pred = x + h * f0 + noise
            f1 = closed_loop_drift(vehicle, trim, nu_r1, pose_r1, pred)
            x = x + 0.5 * h * (f0 + f1) + noise
            # Only the states at output times are kept (slot == slots is dropped), so
            # memory is samples × outputs, not samples × steps.
            return (x, buf.at[out].set(x, mode="drop")), None

        keys = jax.random.split(key, steps.shape[0])
        buf = jnp.broadcast_to(x0, (slots, x0.shape[0]))
        (_, buf), _ = jax.lax.scan(step, (x0, buf), (steps, maneuver, step_start, keys, slot))
        return buf

    return jax.vmap(one, in_axes=(0, None))(keys, initial)


def simulate(vehicle, plan: Plan, times, key, num_samples: int, dt: float = 0.01,
             *, chunk_size: int = 4096) -> Samples:
    """Monte Carlo of the **nonlinear** closed loop (1)-(2), (11)-(12), (36), (42).

    The plant uses the true rotation ``J(ψ)`` and the controller feeds back the error in
    reference-local coordinates, ``τ = −K_ν(ν − ν_r) − K_η0 J(ψ_r)ᵀ(η − η_r) − b̂_inv â ν_r``.
    Process noise is white with intensity ``W_ν``, discretised exactly for its
    increments (``√h · L ξ``, ``LLᵀ = W_ν``); the drift is integrated by stochastic Heun
    (weak order 2 for additive noise). Steps are at most ``dt`` and land exactly on every
    maneuver boundary and output time. The vehicle starts on the reference.

    **Arguments:**

    - ``vehicle``: an unbatched :class:`Vehicle` or :class:`VehicleModel` (its plant
      ``ν̇ = f(ν, τ; θ)``, with ``τ`` saturated at the model's ``input_limits``);
      ``plan``: one (unbatched) :class:`Plan`.
    - ``times``: (K,) seconds in [0, plan duration]. On a boundary the local error is taken
      against the maneuver that ends there, as in :func:`propagate`.
    - ``key``: a ``jax.random`` key; ``num_samples`` >= 1; ``dt`` > 0, at most the shortest
      maneuver of positive duration.
    - ``chunk_size``: samples per compiled batch, bounding memory (10⁵ samples run as
      chunks). Each path has its own key, split from ``key``: the paths do not depend on
      the chunking.

    **Returns:** :class:`Samples` with ``local`` (S, K, 6) and ``pose`` (S, K, 3).
    """
    check_vehicle(vehicle, "simulate", unbatched=True)
    if not isinstance(plan, Plan) or plan.batch_shape != ():
        raise TypeError("plan must be one (unbatched) uncertainty_jax.Plan")
    if isinstance(num_samples, bool) or not isinstance(num_samples, (int, np.integer)) \
            or num_samples < 1:
        raise ValueError(f"num_samples must be a positive int, got {num_samples!r}")
    dur = np.asarray(plan.durations, np.float64)
    positive = dur[dur > 0]
    if positive.size == 0:
        raise ValueError("the plan has zero total duration")
    if not np.isfinite(dt) or dt <= 0 or dt > positive.min():
        raise ValueError(f"dt must be > 0 and at most the shortest maneuver "
                         f"({positive.min():.6g} s), got {dt!r}")
    times = np.asarray(_checks.as_float_array(times, "times", (None,)), np.float64)
    if times.size == 0 or np.any(~np.isfinite(times)) or times.min() < 0 \
            or times.max() > dur.sum() * (1 + 1e-12):
        raise ValueError(f"times must be finite and lie in [0, {dur.sum():.6g}]")

    dtype = dtype_of(vehicle, plan.velocities)
    warn_trims(vehicle, plan, lambda: np.ones((), bool), "simulate")
    vel = jnp.asarray(plan.velocities, dtype)
    steps, maneuver, at = _schedule(dur, times, float(dt))
    starts = np.cumsum(dur) - dur
    step_start = np.concatenate([[0.0], np.cumsum(steps)[:-1]])
    pose0 = start_poses(vel, jnp.asarray(dur, dtype))
    # Output k is the state after step at[k] (-1: the initial state); each distinct step
    # gets one slot of the per-sample buffer.
    distinct = np.unique(at)
    slot = np.full(steps.shape[0], distinct.size)
    slot[distinct[distinct >= 0]] = np.nonzero(distinct >= 0)[0]
    gather = np.searchsorted(distinct, at)
    args = (vehicle, vel, pose0, jnp.asarray(starts, dtype), jnp.asarray(steps, dtype),
            jnp.asarray(maneuver), jnp.asarray(step_start, dtype), jnp.asarray(slot))
    initial = jnp.concatenate([vel[0], jnp.zeros(3, dtype)])
    local, poses = [], []
    # One key per path, so that the paths do not depend on how they are chunked.
    keys = jax.random.split(key, num_samples)
    # Reference at the output times (left limits on boundaries, as in propagate).
    ends = np.cumsum(dur)
    idx = np.minimum(np.searchsorted(ends, times, side="left"), len(dur) - 1)
    nu_r = vel[idx]
    pose_r = compose(pose0[idx], arc(vel[idx], jnp.asarray(times - starts[idx], dtype)))
    j_rt = jnp.swapaxes(rotation(pose_r[:, 2]), -1, -2)
    for lo in range(0, num_samples, chunk_size):
        xs = _simulate_chunk(*args, keys[lo:lo + chunk_size], initial,
                             int(distinct.size))[:, gather]
        nu_e = xs[..., :3] - nu_r
        eta_e = jnp.einsum("kij,skj->ski", j_rt, xs[..., 3:] - pose_r)
        local.append(jnp.concatenate([nu_e, eta_e], -1))
        poses.append(xs[..., 3:])
    return Samples(jnp.concatenate(local), jnp.concatenate(poses))
