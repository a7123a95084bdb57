"""How a batch reaches the compiled kernels: broadcasting and flattening the plan batch
to one leading axis, and the static choices the host makes from concrete inputs (the
number of doublings, what it knows of the output times, the internal grid size).

Static choices are part of the compiled program's key, so they are rounded (even
doubling counts) to let similar batches share one program.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np

from . import _checks
from ._transition import squarings_for


def flat(x, tail, batch, dtype):
    """``x`` as ``dtype`` (if floating; flags keep theirs), broadcast to ``batch + tail``
    and flattened to (size,) + tail."""
    size = int(np.prod(batch, dtype=np.int64))
    if jnp.issubdtype(x.dtype, jnp.floating):
        x = x.astype(dtype)
    return jnp.broadcast_to(x, batch + tail).reshape((size,) + tail)


def flat_inputs(vehicle, velocities, durations, mean0, cov0, batch, dtype):
    """The plan-batch inputs broadcast to ``batch`` and flattened to one leading axis;
    the vehicle only where it has batch axes of its own. Returns
    ``(vehicle, vehicle_batched, velocities, durations, mean0, cov0)``."""
    core = len(vehicle.batch_shape)
    vehicle_batched = core > 0
    if vehicle_batched:
        vehicle = jax.tree_util.tree_map(lambda x: flat(x, x.shape[core:], batch, dtype),
                                         vehicle)
    m = velocities.shape[-2]
    return (vehicle, vehicle_batched, flat(velocities, (m, 3), batch, dtype),
            flat(durations, (m,), batch, dtype), flat(mean0, (6,), batch, dtype),
            flat(cov0, (6, 6), batch, dtype))


def vmap_rows(fn, in_axes=0):
    """``jax.vmap(fn, in_axes)`` over leading axes, except that a batch of one row calls
    ``fn`` on that row directly and adds the axis back: the same values (to rounding:
    XLA may fuse the two programs differently), traced without the batching interpreter
    (which halved the tracing of the tuner's first call, 19.3 to 9.9 s, and cut that of
    a first P_pass from 3.9 to 1.6 s, measured). ``in_axes``: 0 or None per argument,
    as in ``jax.vmap``."""
    def call(*args):
        axes = in_axes if isinstance(in_axes, (tuple, list)) else (in_axes,) * len(args)
        sizes = {x.shape[0] for a, ax in zip(args, axes) if ax == 0
                 for x in jax.tree.leaves(a)}
        if sizes != {1}:
            return jax.vmap(fn, in_axes=tuple(axes))(*args)
        rows = [jax.tree.map(lambda x: x[0], a) if ax == 0 else a
                for a, ax in zip(args, axes)]
        return jax.tree.map(lambda x: x[None], fn(*rows))

    return call


def host_squarings(vehicle, velocities, durations, times, feedback=None):
    """Doublings needed for the whole-maneuver and the between-times operators, from a
    bound on ``‖A₀‖₁`` and the longest maneuver and gap between times. ``feedback``: the
    vehicle's ``feedback_bound(velocities)``, where the caller already has it."""
    # ‖A₀‖₁ <= largest column sum of the feedback rows + that of [I₃, S_νᵀ] (29).
    vel = np.abs(np.asarray(velocities, np.float64))
    speed = np.max(vel.sum(-1), initial=0.0)
    if feedback is None:
        feedback = vehicle.feedback_bound(velocities)
    bound = feedback + max(1.0, speed)
    dur = np.asarray(durations, np.float64)
    longest = float(np.max(dur, initial=0.0))
    ts = np.sort(np.asarray(times, np.float64), axis=-1)
    gap = np.concatenate([ts[..., :1], np.diff(ts, axis=-1)], axis=-1)
    step = min(longest, float(np.max(gap, initial=0.0)))
    # Round up to an even count so that similar batches share one compiled program.
    even = lambda s: s + (s % 2)  # noqa: E731
    return even(squarings_for(bound * longest)), even(squarings_for(bound * step))


def grid_squarings(vehicle, plan, num_times):
    """:func:`host_squarings` for the even grid ``linspace(0, T, num_times)`` of every
    plan, or ``None`` where the values are traced."""
    if not _checks.is_concrete(*jax.tree.leaves(vehicle), plan.velocities, plan.durations):
        return None
    step = np.asarray(plan.durations, np.float64).sum(-1)[..., None] / (num_times - 1)
    return host_squarings(vehicle, plan.velocities, plan.durations,
                          np.broadcast_to(step, step.shape[:-1] + (2,)))


def is_uniform_grid(times) -> bool:
    """Host check: every row of ``times`` is increasing and evenly spaced (K >= 3)."""
    t = np.asarray(times, np.float64)
    if t.shape[-1] < 3:
        return False
    gaps = np.diff(t, axis=-1)
    spacing = (t[..., -1] - t[..., 0]) / (t.shape[-1] - 1)
    if np.any(spacing <= 0):
        return False
    # Steps equal to a few ulps of the times: linspace and arange grids pass.
    tol = 64 * np.finfo(np.asarray(times).dtype).eps * np.maximum(np.abs(t).max(-1), 1.0)
    return bool(np.all(np.abs(gaps - spacing[..., None]) <= tol[..., None]))


def time_mode(times) -> str:
    """What the host can tell of ``times``: "uniform", "sorted" or "general" (traced)."""
    if times.shape[-1] == 1:
        return "sorted"  # one time per plan, e.g. the final time, even under jit
    if not _checks.is_concrete(times):
        return "general"
    if is_uniform_grid(times):
        return "uniform"
    t = np.asarray(times)
    return "sorted" if bool(np.all(np.diff(t, axis=-1) >= 0)) else "general"


def steps_for(plan, num_steps, longest_step):
    """The static size of the extended propagation's internal grid: ``num_steps`` when
    given (an int >= 3), else steps of at most ``longest_step`` seconds over the longest
    plan when the durations are concrete, else 301."""
    if num_steps is None:
        if not _checks.is_concrete(plan.durations):
            return 301
        longest = float(np.max(np.asarray(plan.durations, np.float64).sum(-1), initial=0.0))
        return max(3, int(np.ceil(longest / longest_step)) + 1)
    if isinstance(num_steps, bool) or not isinstance(num_steps, (int, np.integer)) \
            or num_steps < 3:
        raise ValueError(f"num_steps must be an int >= 3 or None, got {num_steps!r}")
    return int(num_steps)


def in_chunks(size, chunk, progress, evaluate, dtype):
    """``evaluate(take)`` over the rows ``[0, size)`` in chunks of ``chunk`` indices
    ``take`` (the last chunk padded with the last row, so that one compiled program
    serves all), gathered on the host into a (size,) array of ``dtype``; a tqdm bar when
    ``progress`` (by default for 8 chunks or more)."""
    count = -(-size // chunk)
    out = np.empty((size,), np.dtype(dtype))
    show = count >= 8 if progress is None else bool(progress)
    for c in with_progress(range(count), show, desc="pass_probability", unit="chunk"):
        lo, hi = c * chunk, min((c + 1) * chunk, size)
        take = np.minimum(np.arange(lo, lo + chunk), size - 1)
        out[lo:hi] = np.asarray(evaluate(take))[: hi - lo]
    return out


def with_progress(items, show, **kwargs):
    """``items`` with a tqdm bar over the host loop when ``show``. tqdm is imported only
    then: in a notebook without ipywidgets its import alone prints a warning."""
    if not show:
        return items
    from tqdm.auto import tqdm

    return tqdm(items, **kwargs)


class _NoBar:
    def update(self, n=1):
        pass

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        return False


def progress_bar(total, show, **kwargs):
    """A tqdm bar of ``total`` steps to ``update`` by hand (a context manager), or one
    that shows nothing when not ``show``; tqdm imported only then, as in
    :func:`with_progress`."""
    if not show:
        return _NoBar()
    from tqdm.auto import tqdm

    return tqdm(total=total, **kwargs)
