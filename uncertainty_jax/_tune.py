"""Gradient-based plan tuning: shortest plan that reaches the goal and passes safely."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np

from . import _checks
from ._obstacles import check_obstacles
from ._plan import Plan, arc, compose, start_poses
from ._batching import host_squarings
from ._risk import pass_batched
from ._vehicle import Vehicle


def _end_position(velocities, durations):
    pose0 = start_poses(velocities, durations)
    return compose(pose0[-1], arc(velocities[-1], durations[-1]))[:2]


def tune_plan(vehicle: Vehicle, plan: Plan, obstacles, goal, goal_tolerance: float,
              min_pass: float, *, speed_bounds=(0.05, 0.5), yaw_rate_bounds=(-0.4, 0.4),
              duration_bounds=(0.5, 30.0), steps: int = 300, learning_rate: float = 0.01,
              penalty: float = 10.0, num_times: int = 151, progress: bool | None = None):
    """Minimise a plan's total time subject to ``P_pass >= min_pass`` and its reference
    ending within ``goal_tolerance`` of ``goal``, by gradient (optax Adam).

    **Method.** The decision variables are the surge speeds ``u_r``, yaw rates ``r_r``
    and durations of every maneuver (sway ``v_r`` is kept as given). The constraints are
    scaled to

    - ``c_pass = log(1 − P_pass) − log(1 − min_pass) <= 0`` (:func:`pass_probability`
      with ``log_failure=True``, accurate where ``P_pass ≈ 1``);
    - ``c_goal = (‖end − goal‖² − tol²) / tol² <= 0``;

    and handled by an **augmented Lagrangian** (Powell–Hestenes–Rockafellar form for
    inequalities): Adam steps on
    ``T/T₀ + Σ [max(0, λ + μc)² − λ²] / (2μ)``, with the multipliers updated as
    ``λ ← max(0, λ + μc)`` every 25 steps (when Adam's moments are also reset, so that
    the steep early penalty does not damp the later steps). Bounds on speed, yaw rate and duration are
    enforced exactly: Adam works on the box-normalised variables, clipped to [0, 1]
    after every step. The returned plan is the
    feasible iterate of least time, or the last iterate if none was feasible
    (``info["feasible"]`` says which).

    **Arguments:** ``vehicle`` (unbatched), ``plan`` (unbatched, the start), ``obstacles``
    (list of :class:`Segment` / :class:`Polygon`), ``goal`` (2,) in metres,
    ``goal_tolerance`` > 0, ``min_pass`` in (0, 1); the bounds as ``(low, high)``;
    ``steps`` of Adam at ``learning_rate``; ``penalty`` μ; ``num_times`` for the risk's
    time grid; ``progress`` shows a tqdm bar (default: when ``steps`` >= 1000).

    **Returns:** ``(tuned_plan, info)``; ``info`` holds per-step arrays ``objective``
    (total time), ``p_pass``, ``goal_distance``, ``c_pass``, ``c_goal``, and
    ``feasible``, ``best_step``.
    """
    import optax

    if not isinstance(vehicle, Vehicle) or vehicle.damping.ndim != 2:
        raise TypeError("vehicle must be one (unbatched) uncertainty_jax.Vehicle")
    if not isinstance(plan, Plan) or plan.batch_shape != ():
        raise TypeError("plan must be one (unbatched) uncertainty_jax.Plan")
    obstacles = check_obstacles(obstacles)
    goal = _checks.as_float_array(goal, "goal", (2,))
    _checks.check_finite(goal, "goal")
    if not (np.isfinite(goal_tolerance) and goal_tolerance > 0):
        raise ValueError(f"goal_tolerance must be > 0, got {goal_tolerance!r}")
    if not (0.0 < float(min_pass) < 1.0):
        raise ValueError(f"min_pass must lie in (0, 1), got {min_pass!r}")
    for name, (lo, hi) in (("speed_bounds", speed_bounds), ("yaw_rate_bounds",
                           yaw_rate_bounds), ("duration_bounds", duration_bounds)):
        if not lo < hi:
            raise ValueError(f"{name} must be (low, high) with low < high, got {(lo, hi)}")
    if duration_bounds[0] <= 0:
        raise ValueError("duration_bounds must be positive")
    if not isinstance(steps, (int, np.integer)) or steps < 1:
        raise ValueError(f"steps must be a positive int, got {steps!r}")

    dtype = jnp.result_type(vehicle.damping, plan.velocities)
    vel0 = jnp.asarray(plan.velocities, dtype)
    dur0 = jnp.asarray(plan.durations, dtype)
    sway = vel0[:, 1]
    lo = jnp.asarray([speed_bounds[0], yaw_rate_bounds[0], duration_bounds[0]], dtype)
    hi = jnp.asarray([speed_bounds[1], yaw_rate_bounds[1], duration_bounds[1]], dtype)
    x0 = jnp.clip(jnp.stack([vel0[:, 0], vel0[:, 2], dur0], -1), lo, hi)  # (M, 3)
    t0 = float(jnp.sum(dur0))
    # One static number of doublings for every plan within the bounds.
    m = plan.num_maneuvers
    extreme = np.array([[speed_bounds[1], float(np.max(np.abs(np.asarray(sway)))),
                         max(abs(yaw_rate_bounds[0]), abs(yaw_rate_bounds[1]))]] * m)
    squarings = host_squarings(vehicle, extreme, np.full(m, duration_bounds[1]),
                                np.array([duration_bounds[1] * m / (num_times - 1)] * 2))
    obstacles = [jax.tree.map(lambda x: jnp.asarray(x, dtype), ob) for ob in obstacles]
    log_allowed = float(np.log1p(-min_pass))
    tol2 = float(goal_tolerance) ** 2

    # Adam works on box-normalised variables z = (x − lo) / (hi − lo) ∈ [0, 1]^(M×3).
    def unpack(z):
        x = lo + (hi - lo) * z
        return jnp.stack([x[:, 0], sway, x[:, 1]], -1), x[:, 2]

    def constraints(x):
        vel, dur = unpack(x)
        log_fail = pass_batched(vehicle, vel, dur, jnp.zeros(6, dtype),
                                 jnp.zeros((6, 6), dtype), obstacles, squarings=squarings,
                                 batch=(), dtype=jnp.dtype(dtype), num_times=num_times,
                                 estimator="rice", log_failure=True)
        gap = _end_position(vel, dur) - goal
        return jnp.stack([log_fail - log_allowed, (jnp.sum(gap**2) - tol2) / tol2]), log_fail

    def lagrangian(x, lam):
        c, log_fail = constraints(x)
        aug = (jnp.maximum(0.0, lam + penalty * c) ** 2 - lam**2) / (2 * penalty)
        return jnp.sum(unpack(x)[1]) / t0 + jnp.sum(aug), (c, log_fail)

    opt = optax.adam(learning_rate, b2=0.99)

    @jax.jit
    def step(x, state, lam):
        (_, (c, log_fail)), grad = jax.value_and_grad(lagrangian, has_aux=True)(x, lam)
        grad = jnp.where(jnp.isfinite(grad), grad, 0.0)
        updates, state = opt.update(grad, state, x)
        x_new = jnp.clip(optax.apply_updates(x, updates), 0.0, 1.0)
        return x_new, state, c, log_fail

    x = (x0 - lo) / (hi - lo)
    state = opt.init(x)
    lam = jnp.zeros(2, dtype)
    hist = {k: [] for k in ("objective", "p_pass", "goal_distance", "c_pass", "c_goal")}
    best, best_time, best_step = None, np.inf, -1
    show = steps >= 1000 if progress is None else progress
    bar = None
    if show:
        from tqdm.auto import tqdm

        bar = tqdm(total=steps, desc="tune_plan")
    for k in range(steps):
        x_prev = x
        x, state, c, log_fail = step(x, state, lam)
        c = np.asarray(c)
        total = float(jnp.sum(unpack(x_prev)[1]))
        dist = float(jnp.linalg.norm(_end_position(*unpack(x_prev)) - goal))
        hist["objective"].append(total)
        hist["p_pass"].append(float(-np.expm1(float(log_fail))))
        hist["goal_distance"].append(dist)
        hist["c_pass"].append(float(c[0]))
        hist["c_goal"].append(float(c[1]))
        if np.all(c <= 0) and total < best_time:
            best, best_time, best_step = x_prev, total, k
        if (k + 1) % 25 == 0:  # outer iteration: multipliers, fresh Adam moments
            lam = jnp.maximum(0.0, lam + penalty * jnp.asarray(c, dtype))
            state = opt.init(x)
        if bar is not None:
            bar.update(1)
    if bar is not None:
        bar.close()
    feasible = best is not None
    vel, dur = unpack(best if feasible else x)
    info = {k: np.asarray(v) for k, v in hist.items()}
    info.update(feasible=feasible, best_step=best_step)
    return Plan(vel, dur), info
