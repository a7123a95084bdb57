"""Gradient-based plan tuning: the shortest plan that reaches the goal and passes safely.

The problem, in the box-normalised variables ``z = (x − lo)/(hi − lo) ∈ [0, 1]^{3M}``
(``x`` the surge speed, yaw rate and duration of each maneuver; sway stays as given):

    minimise   T(z)/T₀ = Σ durations / T₀
    subject to c_pass    = logit(1 − P_pass) − logit(1 − min_pass)      <= 0
               c_goal    = (‖end − goal‖² − tol²) / tol²                <= 0
               c_heading = (1 − cos(ψ_end − ψ_goal)) / (1 − cos tolψ) − 1 <= 0  (optional)
               0 <= z <= 1

``P_pass`` is :func:`pass_probability` with ``log_failure=True`` (accurate where
``P_pass ≈ 1``), ``logit(q) = log(q/(1 − q))`` (with ``P_pass`` floored at
``LOGIT_FLOOR``, and ``log(1 − P_pass)`` at ``FAILURE_FLOOR``, below which the
constraint is flat), the end pose the exact reference's. The logit is ``log(1 − P_pass)``
near ``P_pass = 1`` and ``−log P_pass`` near 0, where ``log(1 − P_pass)`` is flat: a
start whose mean path runs through an obstacle is still steered out. The constraints
and their Jacobians come from jitted programs: for a large batch, one program vmapped
over the starts, the risk's gradient by reverse mode (:func:`_evaluate`,
:func:`rows_batched`); for a single start (and each row of a small batch on a CPU),
forward mode through the moments and reverse mode through the estimator, as two
programs compiled side by side (:func:`_tangents`, :func:`_finish`: a shorter first
call; the first shared by tunes past other obstacles, the second compiled without LLVM
optimisation where it is small, :func:`_compile_single_start`); forward mode through
the closed-form end pose; scipy's SLSQP (Kraft's sequential least squares QP) solves
the problem on the host from each start, on the objective scaled by
``OBJECTIVE_SCALE`` (its Hessian estimate starts at I, so that its first step spans a
tenth of the box, not all of it). An infeasible start is first restored: L-BFGS-B on
its squared violation ``Σ max(c + margin, 0)²`` until that is zero, a margin inside the
constraints (or for at most ``RESTORATION_STEPS``); its line search only lets the
violation fall, so the start is moved into the feasible region by descent instead of
being thrown across the box. SLSQP is ended at the first feasible iterate within the
KKT tolerance that ``converged`` reports, or at IPOPT's "acceptable" level held for 10
iterates (:func:`_solve`): its own test, on the change in the objective and the
constraints' violation, was rarely met at P_pass's kinks, where it stalled.

The starts run in lockstep: each start's SLSQP runs in its own host thread, and its
requests for the constraints at a new point wait until every start still running has
asked (or finished); then they are all answered: by one batched call of the program,
or (on a CPU, for fewer starts than fill its cores with batches) row by row through the
single start's programs on a thread pool (:func:`rows_batched`). So ``B`` starts cost
one compilation and as many rounds as the longest start asks for points. On this
2-core CPU a row of the 8-row batch cost most of a single start's call (16 against
19 ms), so a large batch is made affordable by successive halving instead (``prune``):
after 6 and 12 rounds only the best quarter, then the best two, of the starts go on.
"""

from __future__ import annotations

import functools
import os
import threading
from concurrent.futures import ThreadPoolExecutor

import jax
import jax.numpy as jnp
import numpy as np

from . import _checks
from ._batching import host_squarings, progress_bar, vmap_rows
from ._obstacles import cast_obstacles, check_obstacles
from ._plan import Plan, arc, compose, start_poses
from ._risk import grid_process, pass_batched, split_finish, split_tangents
from ._dynamics import dtype_of
from ._model import check_vehicle
from ._jit import QUICK_COMPILE_OPTIONS, jit

#: Slack on the constraints when a result is called feasible: P_pass may fall short of
#: ``min_pass`` by this much, the goal distance may exceed its tolerance by this fraction.
FEASIBILITY_SLACK = 1e-3
#: A feasible result is reported converged (a local optimum) when the projected gradient
#: of the Lagrangian (in the normalised variables, objective T/T₀) is below this.
KKT_TOLERANCE = 1e-4
#: ... measured over the gradients at the iterates within this distance (∞-norm, in the
#: normalised variables) of the result (:func:`_kkt_residual`: kinks of P_pass).
KKT_RADIUS = 1e-4
#: SLSQP is also ended after this many successive feasible iterates whose KKT residual
#: is within ACCEPTABLE_KKT (IPOPT's ``acceptable_iter`` and ``acceptable_tol``): at a
#: kink of P_pass its line search can stall for dozens of iterations short of
#: KKT_TOLERANCE. Such a result is not reported converged unless it is within that.
ACCEPTABLE_ITERATIONS = 10
ACCEPTABLE_KKT = 1e-3
#: Rows of the largest batched program: a round's requests beyond it go through it in
#: chunks, so every batch of this many starts or more shares one compiled program.
MAX_ROWS = 8
#: Threads that evaluate a round's chunks of rows (and its stragglers) at once: the cores.
WORKERS = os.cpu_count() or 1
#: Successive halving (``prune``): by default for batches of at least this many starts;
#: after PRUNE_ROUNDS[i] rounds only the best PRUNE_KEEP[i] of the starts (a fraction
#: below 1 of the batch, or a number) go on, ranked by their best point's total time
#: plus PRUNE_PENALTY mean start times per unit of scaled constraint violation.
PRUNE_MIN_STARTS = 8
PRUNE_ROUNDS = (6, 12)
PRUNE_KEEP = (0.25, 2)
PRUNE_PENALTY = 1.0
#: SLSQP minimises OBJECTIVE_SCALE · T/T₀: its Hessian estimate starts at I, so its first
#: step is the scaled gradient (a tenth of the box in the durations, not all of it).
OBJECTIVE_SCALE = 0.1
#: An infeasible start is first restored (:func:`_solve`): L-BFGS-B on the squared
#: violation Σ max(c + RESTORATION_MARGIN, 0)², at most RESTORATION_STEPS iterations,
#: counted within ``steps``; the margin (in the constraints' scaled units) ends it
#: strictly inside.
RESTORATION_STEPS = 50
RESTORATION_MARGIN = 0.05
#: P_pass below this counts as this in the risk constraint's logit (finite gradients).
LOGIT_FLOOR = 1e-12
#: log P_fail below this counts as this (no gradient): the log of a tiny failure
#: probability falls like −d²/2σ² with the corridor's distance d from the obstacles, and
#: SLSQP's linearisation of a constraint satisfied by thousands of nats still blocked its
#: steps (an Otter tune stopped at 16.8 s after 50 iterations, the optimum 9.75 s).
FAILURE_FLOOR = -50.0


def _prune_schedule(count):
    """``(round, keep)`` pairs of the default successive halving for ``count`` starts."""
    out = []
    for rnd, keep in zip(PRUNE_ROUNDS, PRUNE_KEEP):
        k = int(np.ceil(keep * count)) if keep < 1 else int(keep)
        out.append((rnd, max(min(k, count), 1)))
    return out


def _end_pose(velocities, durations):
    pose0 = start_poses(velocities, durations)
    return compose(pose0[-1], arc(velocities[-1], durations[-1]))


def _unpack(z, lo, hi, sway):
    x = lo + (hi - lo) * z.reshape(sway.shape[0], 3)
    return jnp.stack([x[:, 0], sway, x[:, 1]], -1), x[:, 2]


def _zeros(dtype):
    return jnp.zeros(6, dtype), jnp.zeros((6, 6), dtype)


def _log_fail(z, vehicle, obstacles, lo, hi, sway, squarings, num_times):
    """log(1 − P_pass) of one row's plan (the even grid of ``num_times``)."""
    vel, dur = _unpack(z, lo, hi, sway)
    return pass_batched(vehicle, vel, dur, *_zeros(z.dtype), obstacles, squarings=squarings,
                        batch=(), dtype=jnp.dtype(z.dtype), num_times=num_times,
                        estimator="rice", log_failure=True)


@functools.partial(jit, static_argnames=("squarings", "num_times", "has_heading"))
def _evaluate(z, vehicle, obstacles, goal, heading, lo, hi, sway, t0, logit_allowed, tol2,
              heading_scale, *, squarings, num_times, has_heading):
    """:func:`_evaluate_one` over the starts, the risk's gradient by reverse mode: ``z``
    (B, 3M), ``sway`` (B, M), ``t0`` (B,); every output gains the leading axis B (one
    row without the batching interpreter, :func:`._batching.vmap_rows`). The program of
    a batch (:func:`_tangents` and :func:`_finish` are a single start's)."""
    def one(zz, ss, tt):
        risk = jax.value_and_grad(_log_fail)(zz, vehicle, obstacles, lo, hi, ss, squarings,
                                             num_times)
        return _evaluate_one(zz, risk, goal, heading, lo, hi, ss, tt, logit_allowed, tol2,
                             heading_scale, has_heading=has_heading)

    return vmap_rows(one)(z, sway, t0)


@functools.partial(jit, static_argnames=("squarings", "num_times"))
def _tangents(z, vehicle, lo, hi, sway, *, squarings, num_times):
    """A single start's first program: its position process on the even grid and the
    process's Jacobian in ``z``, by forward mode (``_risk.split_tangents``); ``z`` (1, 3M),
    ``sway`` (1, M), every output with the leading axis 1."""
    def one(zz, ss):
        def process(x):
            return grid_process(vehicle, *_unpack(x, lo, hi, ss), *_zeros(x.dtype),
                                squarings, num_times, "mean")

        return split_tangents(process, (zz,), (True,))

    return vmap_rows(one)(z, sway)


@functools.partial(jit, static_argnames=("num_times", "has_heading"))
def _finish(z, tangents, obstacles, goal, heading, lo, hi, sway, t0, logit_allowed, tol2,
            heading_scale, *, num_times, has_heading):
    """A single start's second program: from :func:`_tangents`' output, the estimator's
    value and gradient by reverse mode (``_risk.split_finish``), then
    :func:`_evaluate_one`. Two programs, not one, so that XLA compiles them side by side
    (:func:`_single_start_programs`)."""
    live = (False,) * len(jax.tree.leaves(obstacles))

    def one(zz, tg, ss, tt):
        risk = split_finish(tg, obstacles, live, num_times=num_times, estimator="rice",
                            log_failure=True, placement="uniform")
        return _evaluate_one(zz, risk, goal, heading, lo, hi, ss, tt, logit_allowed, tol2,
                             heading_scale, has_heading=has_heading)

    return vmap_rows(one)(z, tangents, sway, t0)


def rows_batched(count: int) -> bool:
    """Whether :func:`tune_plans` answers the rounds of ``count`` starts through the
    batched program (:func:`_evaluate`, the rows vmapped, in chunks of ``MAX_ROWS``), as
    on an accelerator; otherwise (a CPU, with fewer than ``WORKERS * MAX_ROWS`` starts)
    every row goes alone through the single start's two programs (:func:`_tangents`,
    :func:`_finish`), ``WORKERS`` rows at once on a thread pool.

    XLA:CPU runs each of these small programs on one core, so a round of the batched
    program keeps every core busy only with at least ``WORKERS`` chunks. Measured on this
    project's 2-core CPU (``benchmarks/README.md``, 2026-12-25): 7 starts of three
    ``benchmarks/tuning.py`` scenarios, the rows alone against batched, first calls 18.7,
    24.9, 27.5 s against 42.9, 48.0, 60.2 s, later calls 9.6, 15.8, 14.5 s against 14.4,
    18.2, 36.9 s; but 32 starts of the README problem (pruned), 6.3× one start's time
    alone against 2.7× batched."""
    return jax.default_backend() != "cpu" or count >= WORKERS * MAX_ROWS


#: Compiled single-start programs, ``(tangents, finish)``, by :func:`_shape_key` (the
#: shapes whose one-row programs this process has; its lock keeps threads from compiling
#: one twice).
_SINGLE_START = {}
_SINGLE_START_LOCK = threading.Lock()

#: Compiled :func:`_tangents` programs with their outputs' shapes, by
#: :func:`_abstract_key` of their arguments: the moments do not see the obstacles, the
#: goal or the heading, so tunes that differ only there share the program.
_TANGENTS = {}


#: The most edge-instants (the obstacles' edges times the grid's instants) for which
#: the single start's estimator program is compiled without LLVM optimisation
#: (:func:`_compile_single_start`): a wall (1 edge), a box or a wall and a triangle (4)
#: at 151 instants are below it, a disc (32) is not.
QUICK_FINISH_WORK = 2000


def _edge_instants(obstacles, num_times):
    """The obstacles' edges (a wall's one, a region's sides) times ``num_times``."""
    edges = sum(1 if not ob.closed else jax.eval_shape(ob.boundary).shape[0]
                for ob in obstacles)
    return edges * num_times


def _abstract_key(*trees):
    """The tree structure, shapes and dtypes of ``trees``: what a program is traced for."""
    leaves, tree = jax.tree.flatten(trees)
    return tree, tuple((np.shape(x), np.asarray(x).dtype.str) for x in leaves)


def _single_start_programs(key, z, consts, static, sway, t0):
    """The compiled ``(tangents, finish)`` programs of a single start for the shapes of
    ``key``, made on first use by :func:`_compile_single_start`."""
    with _SINGLE_START_LOCK:
        if key not in _SINGLE_START:
            _SINGLE_START[key] = _compile_single_start(z, consts, static, sway, t0)
    return _SINGLE_START[key]


def _compile_single_start(z, consts, static, sway, t0):
    """Both single-start programs, pipelined on two threads: :func:`_tangents` is traced
    and lowered (unless :data:`_TANGENTS` has it), then compiled on a worker while this
    thread traces and lowers :func:`_finish`, which is then compiled beside it (XLA
    releases the GIL).

    Where the estimator is small (at most :data:`QUICK_FINISH_WORK` edge-instants, the
    obstacles' edges times the grid's), :func:`_finish` is compiled with
    :data:`._jit.QUICK_COMPILE_OPTIONS`, without LLVM optimisation: it then compiles in
    2.2-2.6 s against 4.2-6.4 s and runs in 6-7 ms against 2-3 ms of a call's 20-30 ms
    (a wall or a box at 151 times; ``benchmarks/README.md``). A larger one keeps the
    full optimisation (a disc, a 32-gon: 31 against 8-10 ms a call, which a tune's
    100-200 calls do not repay). :func:`_tangents`, most of a call's time, always keeps
    it."""
    c = consts
    args = (z, c["vehicle"], c["lo"], c["hi"], sway)
    statics = dict(squarings=static["squarings"], num_times=static["num_times"])
    tangents_key = (_abstract_key(args), tuple(sorted(statics.items())))
    cached = tangents_key in _TANGENTS
    with ThreadPoolExecutor(max_workers=2, thread_name_prefix="tune-compile") as pool:
        if cached:
            first, out_info = _TANGENTS[tangents_key]
        else:
            lowered = _tangents.lower(*args, **statics)
            first, out_info = pool.submit(lowered.compile), lowered.out_info
        second = _finish.lower(z, out_info, c["obstacles"], c["goal"], c["heading"],
                               c["lo"], c["hi"], sway, t0, c["logit_allowed"], c["tol2"],
                               c["heading_scale"], num_times=static["num_times"],
                               has_heading=static["has_heading"])
        quick = _edge_instants(c["obstacles"], static["num_times"]) <= QUICK_FINISH_WORK
        second = (pool.submit(second.compile, compiler_options=QUICK_COMPILE_OPTIONS)
                  if quick else pool.submit(second.compile))
        if not cached:
            first = first.result()
            _TANGENTS[tangents_key] = first, out_info
        return first, second.result()


def _run_single(programs, z, consts, sway, t0):
    """One row through the compiled single-start programs: :func:`_evaluate`'s outputs."""
    tangents, finish = programs
    c = consts
    tg = tangents(z, c["vehicle"], c["lo"], c["hi"], sway)
    return finish(z, tg, c["obstacles"], c["goal"], c["heading"], c["lo"], c["hi"], sway,
                  t0, c["logit_allowed"], c["tol2"], c["heading_scale"])


def _evaluate_one(z, risk, goal, heading, lo, hi, sway, t0, logit_allowed, tol2,
                  heading_scale, *, has_heading):
    """``(objective, its gradient, constraints (C,), their Jacobian (C, 3M), log_fail,
    end pose (3,))`` of one row, from ``risk = (log(1 − P_pass), its gradient in z)``."""
    lf, g_lf = risk

    def geometry(zz):
        vel, dur = _unpack(zz, lo, hi, sway)
        end = _end_pose(vel, dur)
        gap = end[:2] - goal
        rows = [(jnp.sum(gap**2) - tol2) / tol2]
        if has_heading:
            rows.append((1.0 - jnp.cos(end[2] - heading)) / heading_scale - 1.0)
        return jnp.stack(rows)

    # A plan whose moments are invalid (NaN) counts as failing for sure, with no gradient:
    # the optimiser is steered back by the other iterates, never handed a NaN.
    bad = ~jnp.isfinite(lf)
    lf = jnp.where(bad, 0.0, lf)
    g_lf = jnp.where(bad | ~jnp.isfinite(g_lf) | (lf < FAILURE_FLOOR), 0.0, g_lf)
    lf = jnp.maximum(lf, FAILURE_FLOOR)
    # The risk constraint on the logit of the failure probability, log((1 − P)/P): it is
    # log(1 − P) where P_pass ≈ 1 (accurate there, from log_failure), and −log P where
    # P_pass ≈ 0, whose gradient ∇P/P still steers a plan whose mean path runs through
    # an obstacle (log(1 − P) is flat there, and SLSQP's first steps went astray).
    p = jnp.maximum(-jnp.expm1(lf), LOGIT_FLOOR)
    c = jnp.concatenate([jnp.stack([lf - jnp.log(p) - logit_allowed]), geometry(z)])
    jac = jnp.concatenate([(g_lf / p)[None], jax.jacfwd(geometry)(z)])
    objective = lambda zz: jnp.sum(_unpack(zz, lo, hi, sway)[1]) / t0  # noqa: E731
    f, g_f = jax.value_and_grad(objective)(z)
    return f, g_f, c, jac, lf, _end_pose(*_unpack(z, lo, hi, sway))


def tune_plan(vehicle, plan: Plan, obstacles, goal, goal_tolerance: float,
              min_pass: float, *, goal_heading=None, heading_tolerance: float = 0.1,
              speed_bounds=(0.05, 0.5), yaw_rate_bounds=(-0.4, 0.4),
              duration_bounds=(0.5, 30.0), steps: int = 300, num_times: int = 151,
              progress: bool | None = None):
    """Minimise a plan's total time subject to ``P_pass >= min_pass`` and its reference
    ending within ``goal_tolerance`` of ``goal`` (and, optionally, within
    ``heading_tolerance`` of ``goal_heading``), from one start: see :func:`tune_plans`,
    whose arguments it takes with ``plan`` unbatched.

    **Returns:** ``(tuned_plan, info)``, the entries of :func:`tune_plans`' ``info`` for
    this one start (scalars and per-iteration histories).
    """
    if not isinstance(plan, Plan) or plan.batch_shape != ():
        raise TypeError("plan must be one (unbatched) uncertainty_jax.Plan")
    plans, info = tune_plans(vehicle, Plan(plan.velocities[None], plan.durations[None]),
                             obstacles, goal, goal_tolerance, min_pass,
                             goal_heading=goal_heading, heading_tolerance=heading_tolerance,
                             speed_bounds=speed_bounds, yaw_rate_bounds=yaw_rate_bounds,
                             duration_bounds=duration_bounds, steps=steps,
                             num_times=num_times, progress=progress)
    one = {k: v[0] for k, v in info.items() if k != "best"}
    return Plan(plans.velocities[0], plans.durations[0]), one


def tune_plans(vehicle, plans: Plan, obstacles, goal, goal_tolerance: float,
               min_pass: float, *, goal_heading=None, heading_tolerance: float = 0.1,
               speed_bounds=(0.05, 0.5), yaw_rate_bounds=(-0.4, 0.4),
               duration_bounds=(0.5, 30.0), steps: int = 300, num_times: int = 151,
               prune: bool | None = None, progress: bool | None = None):
    """Tune many starting plans: each to a local optimum of the problem in the module
    docstring (SLSQP on the jitted constraint program); every result, and the best.

    The starts run in lockstep (module docstring): their requests are answered once
    per round. On a CPU, with fewer than ``WORKERS * MAX_ROWS`` starts, every row goes
    alone through the single start's two programs, compiled once (per obstacle list's
    shape) for all the starts, ``WORKERS`` rows at a time on a thread pool; otherwise
    through one compiled program, vmapped over the starts padded to a power of two of at
    most ``MAX_ROWS`` (1, 2, 4 or 8 rows; each size compiles once per obstacle list's
    shape), in chunks of its rows for larger batches (:func:`rows_batched`, with the
    measurements). A batch is cheaper than a loop of :func:`tune_plan` by what the
    threads or the vectorised rows gain; what makes a large batch affordable is
    ``prune``.

    **Pruning** (successive halving: K. Jamieson & A. Talwalkar, *Non-stochastic best arm
    identification and hyperparameter optimization*, AISTATS 2016). After
    ``PRUNE_ROUNDS`` rounds (6 and 12), only the best quarter of the starts, then the
    best two, go on, ranked by the best point each has been answered: its total time plus
    ``PRUNE_PENALTY`` mean start times per unit of scaled constraint violation. A pruned
    start returns its best iterate so far, with ``pruned = True`` and ``converged =
    False``. The best start may be among the pruned ones if its first 6 rounds ranked
    it low; ``prune=False`` runs every start to its own end.

    **Arguments:**

    - ``vehicle``: one (unbatched) :class:`Vehicle` or :class:`VehicleModel`.
    - ``plans``: a :class:`Plan` of batch shape ``(B,)``, the starts (e.g. the top-k of a
      :class:`ManeuverLibrary` evaluation), all with the same number of maneuvers.
    - ``obstacles``: a list of :class:`Obstacle`; ``goal`` (2,) metres;
      ``goal_tolerance`` > 0 metres; ``min_pass`` in (0, 1).
    - ``goal_heading``: the end heading in radians, or None (default: free), within
      ``heading_tolerance`` (radians, in (0, π)).
    - ``speed_bounds``, ``yaw_rate_bounds``, ``duration_bounds``: ``(low, high)``; they
      hold exactly for every returned plan (durations > 0).
    - ``steps``: at most this many iterations per start (an infeasible start's
      restoration, then SLSQP's; module docstring); ``num_times``: the risk's
      time grid; ``prune``: successive halving of the starts (above; default: for
      ``PRUNE_MIN_STARTS`` = 8 starts or more); ``progress``: a tqdm bar over the starts
      (default: 8 or more).

    **Returns:** ``(tuned, info)``: ``tuned`` a :class:`Plan` (B,) and ``info`` a dict of
    arrays over the starts:

    - ``objective`` (total time), ``p_pass``, ``goal_distance``, ``heading_error``;
    - ``feasible``: ``P_pass >= min_pass − 10⁻³``, the goal within ``goal_tolerance``
      (+0.1 %) and, if asked, the heading within its tolerance;
    - ``converged``: the result is feasible and the projected gradient of the
      Lagrangian, ``kkt_residual``, is below ``KKT_TOLERANCE`` (whatever the reason
      for stopping, in ``message``: at an optimum SLSQP often reports a failed line
      search); its multipliers are fitted over the constraints' gradients at the result
      and at the iterates within ``KKT_RADIUS`` of it (P_pass has kinks:
      :func:`_kkt_residual`);
    - ``violation``: the largest scaled constraint violation (0 where feasible);
      ``message``: why the start stopped: ``"converged: ..."`` at the first feasible
      iterate within ``KKT_TOLERANCE``; ``"acceptable: ..."`` after
      ``ACCEPTABLE_ITERATIONS`` successive feasible iterates within ``ACCEPTABLE_KKT``
      (not converged unless within ``KKT_TOLERANCE``; SLSQP had stalled at a kink);
      otherwise SLSQP's own reason; ``iterations`` (the restoration's included);
      ``pruned``: the start
      was ended by ``prune`` (then not converged, with its best iterate);
    - ``history``: per start, a dict of per-iteration lists ``objective``, ``p_pass``,
      ``goal_distance``;
    - ``best``: the index of the feasible start of least time (of least violation if
      none is feasible).

    A start that cannot be made feasible returns its least-violating iterate with
    ``feasible = False``; nothing raises mid-optimisation and nothing is NaN.
    """
    from scipy.optimize import minimize

    check_vehicle(vehicle, "tune_plans", unbatched=True)
    if not isinstance(plans, Plan) or len(plans.batch_shape) != 1 or plans.batch_shape[0] < 1:
        raise TypeError("plans must be an uncertainty_jax.Plan of batch shape (B,), B >= 1")
    obstacles = check_obstacles(obstacles)
    goal = _checks.as_float_array(goal, "goal", (2,))
    _checks.check_finite(goal, "goal")
    if not (np.isfinite(goal_tolerance) and goal_tolerance > 0):
        raise ValueError(f"goal_tolerance must be > 0, got {goal_tolerance!r}")
    if not (0.0 < float(min_pass) < 1.0):
        raise ValueError(f"min_pass must lie in (0, 1), got {min_pass!r}")
    has_heading = goal_heading is not None
    if has_heading:
        goal_heading = float(goal_heading)
        if not np.isfinite(goal_heading):
            raise ValueError(f"goal_heading must be finite or None, got {goal_heading!r}")
        if not (0.0 < float(heading_tolerance) < np.pi):
            raise ValueError(f"heading_tolerance must lie in (0, π), got "
                             f"{heading_tolerance!r}")
    bounds = {}
    for name, pair in (("speed_bounds", speed_bounds), ("yaw_rate_bounds", yaw_rate_bounds),
                       ("duration_bounds", duration_bounds)):
        try:
            lo_, hi_ = (float(v) for v in pair)
        except (TypeError, ValueError):
            raise ValueError(f"{name} must be (low, high), got {pair!r}") from None
        if not (np.isfinite(lo_) and np.isfinite(hi_) and lo_ < hi_):
            raise ValueError(f"{name} must be (low, high) with low < high, got {pair!r}")
        bounds[name] = (lo_, hi_)
    if bounds["duration_bounds"][0] <= 0:
        raise ValueError("duration_bounds must be positive")
    if isinstance(steps, bool) or not isinstance(steps, (int, np.integer)) or steps < 1:
        raise ValueError(f"steps must be a positive int, got {steps!r}")
    if isinstance(num_times, bool) or not isinstance(num_times, (int, np.integer)) \
            or num_times < 3:
        raise ValueError(f"num_times must be an int >= 3, got {num_times!r}")
    if prune is not None and not isinstance(prune, (bool, np.bool_)):
        raise TypeError(f"prune must be True, False or None, got {prune!r}")

    dtype = dtype_of(vehicle, plans.velocities)
    vel0 = np.asarray(plans.velocities, np.float64)
    dur0 = np.asarray(plans.durations, np.float64)
    count, m = dur0.shape
    sway = vel0[:, :, 1]
    lo = np.array([bounds["speed_bounds"][0], bounds["yaw_rate_bounds"][0],
                   bounds["duration_bounds"][0]])
    hi = np.array([bounds["speed_bounds"][1], bounds["yaw_rate_bounds"][1],
                   bounds["duration_bounds"][1]])
    # One static number of doublings for every plan within the bounds.
    extreme = np.array([[hi[0], float(np.max(np.abs(sway), initial=0.0)),
                         max(abs(lo[1]), abs(hi[1]))]] * m)
    squarings = host_squarings(vehicle, extreme, np.full(m, hi[2]),
                               np.array([hi[2] * m / (num_times - 1)] * 2))
    obstacles = cast_obstacles(obstacles, dtype)
    logit_allowed = float(np.log1p(-float(min_pass)) - np.log(float(min_pass)))
    tol2 = float(goal_tolerance) ** 2
    heading_scale = float(1.0 - np.cos(heading_tolerance)) if has_heading else 1.0
    as_dtype = lambda x: jnp.asarray(x, dtype)  # noqa: E731
    consts = dict(vehicle=vehicle, obstacles=obstacles, goal=as_dtype(goal),
                  heading=as_dtype(goal_heading if has_heading else 0.0),
                  lo=as_dtype(lo), hi=as_dtype(hi), logit_allowed=as_dtype(logit_allowed),
                  tol2=as_dtype(tol2), heading_scale=as_dtype(heading_scale))
    static = dict(squarings=squarings, num_times=int(num_times), has_heading=has_heading)

    x0 = np.clip(np.stack([vel0[:, :, 0], vel0[:, :, 2], dur0], -1), lo, hi)  # (B, M, 3)
    t0 = np.sum(x0[:, :, 2], -1)
    z0 = ((x0 - lo) / (hi - lo)).reshape(count, -1)
    # Rows of the batched program: a power of two (so that nearby numbers of starts share
    # one compiled program), at most MAX_ROWS; a round's requests go through it in chunks,
    # the last one padded with copies of its first row.
    rows = min(MAX_ROWS, 1 << (count - 1).bit_length())

    def run_program(z, idx):
        if idx.shape[0] == 1:
            zz, ss, tt = as_dtype(z), as_dtype(sway[idx]), as_dtype(t0[idx])
            programs = _single_start_programs(shape_key, zz, consts, static, ss, tt)
            out = _run_single(programs, zz, consts, ss, tt)
        else:
            out = _evaluate(as_dtype(z), sway=as_dtype(sway[idx]), t0=as_dtype(t0[idx]),
                            **consts, **static)
        return [np.asarray(v, np.float64) for v in out]

    compiled = [False]  # the batched program has run (so threads will not compile it)

    def evaluate_chunk(zz, idx):
        n = idx.shape[0]
        out = run_program(np.concatenate([zz, np.repeat(zz[:1], rows - n, 0)]),
                          np.concatenate([idx, np.repeat(idx[:1], rows - n)]))
        compiled[0] = True
        return [v[:n] for v in out]

    def evaluate_rows(z, starts):
        # A round's chunks run on the worker threads, one per core (XLA:CPU runs each
        # of these small programs on one core).
        chunks = [(z[i:i + rows], starts[i:i + rows]) for i in range(0, len(starts), rows)]
        parts = list((pool.map if compiled[0] and len(chunks) > 1 else map)(
            lambda c: evaluate_chunk(*c), chunks))
        return tuple(np.concatenate(vs) for vs in zip(*parts))

    def evaluate_one(z, b):
        return tuple(run_program(z, np.array([b])))

    def score(answer, b):
        # Successive halving ranks the starts by their best point so far: its total time
        # with the scaled constraint violation as a penalty in units of the mean start's
        # time (an exact-penalty merit).
        f, _, c, *_ = answer
        return float(f) * t0[b] + PRUNE_PENALTY * t_scale * max(0.0, float(np.max(c)))

    t_scale = float(np.mean(t0))
    schedule = _prune_schedule(count) if (count >= PRUNE_MIN_STARTS if prune is None
                                          else bool(prune)) else ()
    # Stragglers go row by row through the one-row program only where this process has
    # compiled it (a tune of the same shape ran before): compiling it for them costs more
    # than it saves within one call (benchmarks/README.md).
    shape_key = _shape_key(consts, static, m)
    tail = max(1, rows // 4) if rows >= 4 and shape_key in _SINGLE_START else 0
    if not rows_batched(count):
        tail = count  # every round row by row
    show = count >= 8 if progress is None else bool(progress)
    with progress_bar(count, show, desc="tune_plans", unit="start") as bar, \
            ThreadPoolExecutor(max_workers=WORKERS, thread_name_prefix="tune_plans-eval") \
            as pool:
        lockstep = _Lockstep(evaluate_rows, count, bar, evaluate_one, tail, schedule, score,
                             map_fn=pool.map)
        results = lockstep.run(
            lambda b, evaluate: _solve(minimize, evaluate, z0[b], steps, lo, hi, sway[b],
                                       goal, float(goal_tolerance), float(min_pass),
                                       goal_heading, heading_tolerance))
    vel = np.stack([r["velocities"] for r in results])
    dur = np.stack([r["durations"] for r in results])
    keys = ("objective", "p_pass", "goal_distance", "heading_error", "feasible", "converged",
            "violation", "kkt_residual", "iterations", "pruned")
    info = {k: np.asarray([r[k] for r in results]) for k in keys}
    info["message"] = [r["message"] for r in results]
    info["history"] = [r["history"] for r in results]
    score = np.where(info["feasible"], info["objective"], np.inf)
    info["best"] = int(np.argmin(score)) if np.isfinite(score).any() \
        else int(np.argmin(info["violation"]))
    return Plan(jnp.asarray(vel, dtype), jnp.asarray(dur, dtype)), info


def _shape_key(consts, static, num_maneuvers):
    """What decides which compiled program a tune runs, short of its number of rows."""
    return _abstract_key(consts), tuple(sorted(static.items())), num_maneuvers


class _Lockstep:
    """Run ``solve(b, evaluate)`` for every start ``b`` in its own thread, answering the
    starts' ``evaluate(z)`` requests together in batched calls of ``evaluate_rows``.

    A round is made once every start still running has asked for a point:
    ``evaluate_rows(z, starts)`` with the asked points ``z`` (n, ·) of the starts
    ``starts`` (n,) in increasing order, returning a tuple of arrays with leading axis n.
    Each start sees the values the program gives its row, which do not depend on the
    other rows' points. Once at most ``tail`` starts are left, their rows go one by one
    through ``evaluate_one(z, b)`` (the one-row program), mapped with ``map_fn`` (a
    thread pool's ``map`` runs them on several cores), so that a start that needs many
    more iterations than the others does not keep the whole batch running; its values
    then differ from the batch's by rounding, and when that happens depends on when the
    others finish.

    **Pruning** (successive halving; K. Jamieson & A. Talwalkar, AISTATS 2016): after
    the rounds of ``prune`` (a sequence of ``(round, keep)``), only the ``keep`` starts
    of least ``score`` (the least, over the points each was answered, of
    ``score(answer, b)``) still running go on; the next request of each other one raises
    :class:`_Pruned` in its thread, for ``solve`` to end that start with what it has.

    An error in a start or in the program stops every start and is raised on the calling
    thread.
    """

    def __init__(self, evaluate_rows, count, bar, evaluate_one=None, tail=0, prune=(),
                 score=None, map_fn=map):
        self._evaluate_rows = evaluate_rows
        self._map = map_fn
        self._evaluate_one = evaluate_one
        self._tail = tail
        self._prune = sorted(prune)
        self._score_of = score
        self._score = np.full(count, np.inf)
        self._count = count
        self._bar = bar
        self._cond = threading.Condition()
        self._asked = {}    # start -> the point it waits on
        self._answers = {}  # start -> the program's outputs for its row
        self._running = set(range(count))
        self._failed = None
        self.rounds = 0
        self.pruned_at = {}  # start -> the round after which it was pruned

    def _ask(self, b, z):
        with self._cond:
            if b in self.pruned_at:
                raise _Pruned
            self._asked[b] = np.array(z, np.float64)
            self._cond.notify_all()
            self._cond.wait_for(lambda: b in self._answers or self._failed is not None)
            if b not in self._answers:
                raise _Stopped
            return self._answers.pop(b)

    def _apply_pruning(self):
        """Called with the lock held, after a round."""
        while self._prune and self.rounds >= self._prune[0][0]:
            _, keep = self._prune.pop(0)
            alive = sorted(self._running, key=lambda b: (self._score[b], b))
            for b in alive[max(int(keep), 1):]:
                # Its next request raises; until then it is not waited for.
                self.pruned_at[b] = self.rounds
                self._running.discard(b)

    def run(self, solve):
        results = [None] * self._count

        def work(b):
            try:
                results[b] = solve(b, _cached(lambda z: self._ask(b, z)))
            except _Stopped:
                pass
            except BaseException as exc:
                with self._cond:
                    self._failed = self._failed or exc
            finally:
                with self._cond:
                    self._running.discard(b)
                    self._cond.notify_all()
                self._bar.update(1)

        threads = [threading.Thread(target=work, args=(b,), daemon=True,
                                    name=f"tune_plans-{b}") for b in range(self._count)]
        for t in threads:
            t.start()
        try:
            while True:
                with self._cond:
                    self._cond.wait_for(lambda: self._failed is not None
                                        or set(self._asked) >= self._running)
                    if self._failed is not None or not self._running:
                        break
                    asked = {b: self._asked.pop(b) for b in sorted(self._running)}
                starts = np.fromiter(asked, int, len(asked))
                z = np.stack([asked[b] for b in starts])
                if self._evaluate_one is not None and len(asked) <= self._tail:
                    # A few stragglers: one row each costs less than the whole batch.
                    outs = self._map(lambda i: self._evaluate_one(z[i:i + 1], starts[i]),
                                     range(len(starts)))
                    answers = {b: tuple(v[0] for v in out) for b, out in zip(starts, outs)}
                else:
                    out = self._evaluate_rows(z, starts)
                    answers = {b: tuple(v[i] for v in out) for i, b in enumerate(starts)}
                with self._cond:
                    self.rounds += 1
                    if self._score_of is not None:
                        for b, ans in answers.items():
                            self._score[b] = min(self._score[b], self._score_of(ans, b))
                    self._answers.update(answers)
                    self._apply_pruning()
                    self._cond.notify_all()
        except BaseException as exc:  # the program failed, or the user interrupted
            with self._cond:
                self._failed = self._failed or exc
                self._cond.notify_all()
            raise
        finally:
            for t in threads:
                t.join()
        if self._failed is not None:
            raise self._failed
        return results


class _Stopped(Exception):
    """Raised in a start's thread when the lockstep stops on an error elsewhere."""


class _Pruned(Exception):
    """Raised in a start's thread when the lockstep's pruning has ended that start."""


class _Converged(Exception):
    """Raised by SLSQP's callback in :func:`_solve` at a feasible iterate ``z`` that ends
    the tune (its KKT residual within ``KKT_TOLERANCE``, or the acceptable level held)."""

    def __init__(self, z, message):
        super().__init__(message)
        self.z, self.message = z, message


def _cached(fn):
    """``fn(z)`` as numpy, remembered for the last ``z``: SLSQP asks for the objective,
    the constraints and their Jacobians at the same point in separate calls."""
    last = {}

    def get(z):
        key = np.asarray(z, np.float64).tobytes()
        if key not in last:
            last.clear()
            last[key] = tuple(np.asarray(v, np.float64) for v in fn(np.asarray(z)))
        return last[key]

    return get


def _solve(minimize, evaluate, z0, steps, lo, hi, sway, goal, tol, min_pass, goal_heading,
           heading_tolerance):
    """SLSQP from ``z0``; the returned point is its result if feasible, else the best
    feasible iterate, else the least-violating one."""
    n = z0.size
    seen = []  # (z, constraints, log_fail, end pose) of every iterate, from the program
    jacobians = []  # the constraints' Jacobian at each of them

    def record(z):
        _, _, c, jac, lf, end = evaluate(z)
        seen.append((np.array(z, np.float64), c.copy(), float(lf), end.copy()))
        jacobians.append(jac.copy())

    def residual_at(z):
        # The KKT residual at z, over the constraints' Jacobians there and at the
        # iterates within KKT_RADIUS of it (:func:`_kkt_residual`).
        near = [j for it, j in zip(seen, jacobians)
                if np.max(np.abs(it[0] - z)) <= KKT_RADIUS]
        return _kkt_residual(evaluate, z, near)

    def judge(z, c, lf, end):
        x = lo + (hi - lo) * z.reshape(-1, 3)
        vel = np.stack([x[:, 0], sway, x[:, 1]], -1)
        dur = x[:, 2]
        p_pass = float(-np.expm1(lf))
        dist = float(np.hypot(*(end[:2] - np.asarray(goal))))
        heading_error = float(np.abs(np.angle(np.exp(1j * (end[2] - goal_heading))))) \
            if goal_heading is not None else 0.0
        ok = p_pass >= min_pass - FEASIBILITY_SLACK and dist <= tol * (1 + FEASIBILITY_SLACK)
        if goal_heading is not None:
            ok = ok and heading_error <= heading_tolerance * (1 + FEASIBILITY_SLACK)
        violation = max(0.0, float(np.max(c)))
        return dict(velocities=vel, durations=dur, objective=float(np.sum(dur)),
                    p_pass=p_pass, goal_distance=dist, heading_error=heading_error,
                    feasible=bool(ok), violation=0.0 if ok else violation)

    record(z0)
    constraints = [{"type": "ineq", "fun": lambda z: -evaluate(z)[2],
                    "jac": lambda z: -evaluate(z)[3]}]
    bounds = [(0.0, 1.0)] * n
    try:
        start, used = z0, 0
        if not judge(*seen[0])["feasible"] and steps > 1:
            # Restoration: an infeasible start first goes downhill on its squared
            # violation, Σ max(c + margin, 0)², by L-BFGS-B (a line search on every
            # step, so the violation only falls). SLSQP from the start itself, or on
            # min ‖z − z0‖² subject to the constraints, took steps across the whole box
            # (the linearised risk asks for a large change) and ended in far worse
            # basins: loops of 16-20 s at full yaw rate (benchmarks/README.md).
            def violation(z):
                _, _, c, jac, _, _ = evaluate(z)
                over = np.maximum(c + RESTORATION_MARGIN, 0.0)
                return float(over @ over), 2.0 * (jac.T @ over)

            pre = minimize(violation, z0, jac=True, bounds=bounds, method="L-BFGS-B",
                           callback=record,
                           options={"maxiter": min(RESTORATION_STEPS, steps - 1),
                                    "gtol": 1e-12, "ftol": 1e-14})
            start, used = np.clip(np.asarray(pre.x, np.float64), 0.0, 1.0), int(pre.nit)
        # The objective enters SLSQP scaled by OBJECTIVE_SCALE: its Hessian estimate
        # starts at I, so its first step is the scaled gradient, a tenth of the box
        # rather than all of it (module docstring).
        scale = OBJECTIVE_SCALE
        residuals = []  # the KKT residual at each SLSQP iterate (∞ where infeasible)

        def check(z):
            # SLSQP's own test (|Δf| and the constraints' violation both below ftol) is
            # rarely met where P_pass has kinks: it went on for 50-70 iterations, with
            # the objective unchanged to 5 digits (benchmarks/README.md). So it is ended
            # at a feasible iterate whose KKT residual is within KKT_TOLERANCE (the
            # test ``converged`` reports), or after ACCEPTABLE_ITERATIONS successive
            # feasible iterates within ACCEPTABLE_KKT (IPOPT's "acceptable" level).
            record(z)
            here = seen[-1]
            residual = residual_at(here[0]) if judge(*here)["feasible"] else np.inf
            residuals.append(residual)
            if residual <= KKT_TOLERANCE:
                raise _Converged(here[0], "converged: a feasible iterate's KKT residual "
                                          "is within KKT_TOLERANCE")
            recent = residuals[-ACCEPTABLE_ITERATIONS:]
            if len(recent) == ACCEPTABLE_ITERATIONS and max(recent) <= ACCEPTABLE_KKT:
                raise _Converged(here[0], f"acceptable: {ACCEPTABLE_ITERATIONS} successive "
                                          "feasible iterates within ACCEPTABLE_KKT")

        try:
            res = minimize(lambda z: scale * float(evaluate(z)[0]), start,
                           jac=lambda z: scale * evaluate(z)[1], bounds=bounds,
                           method="SLSQP", callback=check, constraints=constraints,
                           options={"maxiter": max(int(steps) - used, 1),
                                    "ftol": 1e-10 * scale})
            res_x, message, nit = res.x, str(res.message), int(res.nit)
        except _Converged as stop:
            res_x, message, nit = stop.z, stop.message, len(residuals)
        nit += used
        final = np.clip(np.asarray(res_x, np.float64), 0.0, 1.0)
        record(final)
    except _Pruned:
        final = None

    def best_iterate():
        cands = [judge(*it) for it in seen]
        feas = [c for c in cands if c["feasible"]]
        return min(feas, key=lambda c: c["objective"]) if feas \
            else min(cands, key=lambda c: c["violation"])

    history = lambda its: {k: [judge(*it)[k] for it in its]  # noqa: E731
                           for k in ("objective", "p_pass", "goal_distance")}
    if final is None:  # pruned: its best iterate so far, not judged for convergence
        out = best_iterate()
        out.update(kkt_residual=np.inf, converged=False, pruned=True,
                   message="pruned: ranked below the starts kept (successive halving)",
                   iterations=len(seen) - 1, history=history(seen))
        return out
    out = judge(*seen[-1])
    z_out = final
    if not out["feasible"]:
        out, z_out = best_iterate(), None
    try:
        out["kkt_residual"] = residual_at(z_out) if z_out is not None else np.inf
    except _Pruned:  # pruned after SLSQP had stopped: its result, not judged
        out["kkt_residual"] = np.inf
    # Converged is judged by the KKT residual, not by SLSQP's exit: at an optimum SLSQP
    # often ends with "Positive directional derivative for linesearch" (rounding defeats
    # its line search there), and the batch's rows differ from a single start's by rounding.
    out["converged"] = bool(out["feasible"] and out["kkt_residual"] <= KKT_TOLERANCE)
    out["message"] = message
    out["iterations"] = nit
    out["pruned"] = False
    out["history"] = history(seen[:-1])
    return out


def _kkt_residual(evaluate, z, nearby=(), active=1e-3, edge=1e-9):
    """The projected gradient of the Lagrangian at ``z``, ``‖z − Π(z − ∇L)‖∞``, with
    non-negative multipliers of the (nearly) active constraints fitted by NNLS on the
    coordinates off their bounds.

    ``nearby``: the constraints' Jacobians at iterates within ``KKT_RADIUS`` of ``z``.
    Each active constraint's multiplier then spreads over its gradients there too, so
    the stationarity measured is that of the ε-subdifferential (the convex hull of the
    gradients within ε; J. V. Burke, A. S. Lewis & M. L. Overton, *A robust gradient
    sampling algorithm for nonsmooth, nonconvex optimization*, SIAM J. Optim. 2005): P_pass
    has kinks where the nearest edge of a polygon changes (a circle's 32 sides), and an
    optimum on one has no single gradient that balances."""
    from scipy.optimize import nnls

    _, g_f, c, jac, _, _ = evaluate(z)
    act = c >= -active
    free = (z > edge) & (z < 1.0 - edge)
    grad = g_f.copy()
    if act.any() and free.any():
        cols = np.concatenate([jac[act]] + [j[act] for j in nearby])  # (K, n)
        lam, _ = nnls(cols[:, free].T, -g_f[free])
        grad = g_f + cols.T @ lam
    return float(np.max(np.abs(z - np.clip(z - grad, 0.0, 1.0))))
