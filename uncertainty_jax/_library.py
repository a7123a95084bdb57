"""A library of trim maneuvers: operators computed once, plans scored by composition.

Maneuver-based planners (Frazzoli, Dahleh & Feron 2005, the paper's ref. [2]) build plans
as sequences of a few trims. Every trim ``l`` has a fixed ``(ν_r, T)``, so its transition
operators ``(Φ_l, g_l, Q_l)`` of (30), (32), (41) are the same in every plan. A candidate
sequence ``(l₁, …, l_M)`` then costs only the compositions (44)-(45):

    ē₀ ← Φ_l ē₀ + g_l − Δν_r,      Σ₀ ← Φ_l Σ₀ Φ_lᵀ + Q_l,

with no matrix exponential per plan. Its P_pass (:meth:`ManeuverLibrary.pass_probability`)
steps every maneuver in equal sub-steps whose operators are likewise computed once per
trim (:mod:`._library_risk`).
"""

from __future__ import annotations

import dataclasses
import functools
import itertools
import warnings

import jax
import jax.numpy as jnp
import numpy as np

from . import _checks
from ._batching import host_squarings, in_chunks
from ._dynamics import dtype_of, error_dynamics, hurwitz
from ._library_risk import (library_pass, nodes_per_maneuver, score_sequences, step_tables,
                            steps_per_maneuver)
from ._linalg import congruence, mv
from ._moments import RESULTS, Moments, result_code
from ._nodes import check_instants
from ._obstacles import cast_obstacles
from ._plan import Plan, arc, compose
from ._propagate import propagate
from ._risk import check_risk_arguments
from ._transition import transition
from ._model import check_vehicle
from ._jit import jit


@dataclasses.dataclass(frozen=True, eq=False)
class ManeuverLibrary:
    """L trim maneuvers of one vehicle, with their transition operators precomputed.

    **Arguments:**

    - ``vehicle``: an unbatched :class:`Vehicle` or :class:`VehicleModel` (a model's
      trims, and scheduled gains, are computed once per trim).
    - ``velocities``: (L, 3) reference velocities ``ν_r`` of the trims.
    - ``durations``: (L,) positive durations in seconds.

    Sequences of trim indices, shape (..., M), stand for the plans
    ``Plan(velocities[seq], durations[seq])`` (see :meth:`plan`).
    """

    vehicle: object
    velocities: jax.Array
    durations: jax.Array

    def __post_init__(self):
        check_vehicle(self.vehicle, "ManeuverLibrary", unbatched=True)
        vel = _checks.as_float_array(self.velocities, "velocities", (None, 3))
        dur = _checks.as_float_array(self.durations, "durations", (None,))
        if vel.shape[0] == 0:
            raise ValueError("a ManeuverLibrary needs at least one trim (L >= 1), got an "
                             "empty one")
        if vel.shape[0] != dur.shape[0]:
            raise ValueError(f"velocities has {vel.shape[0]} trims but durations has "
                             f"{dur.shape[0]}")
        _checks.check_finite(vel, "velocities")
        _checks.check_finite(dur, "durations")
        if _checks.is_concrete(dur) and np.any(np.asarray(dur) <= 0):
            raise ValueError("trim durations must be > 0")
        object.__setattr__(self, "velocities", vel)
        object.__setattr__(self, "durations", dur)
        squarings = host_squarings(self.vehicle, vel, dur, dur[:, None])[0]
        ops = _trim_operators(self.vehicle, vel, dur, squarings)
        object.__setattr__(self, "_ops", ops)
        object.__setattr__(self, "_squarings", squarings)
        object.__setattr__(self, "_tables", {})  # pass_probability's, per n
        if self.vehicle.checks_trims and _checks.is_concrete(ops["held"]):
            bad = np.nonzero(~np.asarray(ops["held"]) | ~np.asarray(ops["stable"]))[0]
            if bad.size:
                warnings.warn(
                    f"ManeuverLibrary: VehicleModel {self.vehicle.name!r} cannot hold trims "
                    f"{bad.tolist()} (or its closed loop is not Hurwitz there); sequences "
                    "that use them are marked invalid", RuntimeWarning, stacklevel=3)

    @property
    def size(self) -> int:
        """L, the number of trims."""
        return int(self.velocities.shape[0])

    def _check(self, sequences):
        seq = jnp.asarray(sequences)
        if not jnp.issubdtype(seq.dtype, jnp.integer):
            raise TypeError(f"sequences must be integer trim indices, got dtype {seq.dtype}")
        if seq.ndim < 1 or seq.shape[-1] < 1:
            raise ValueError(f"sequences must have shape (..., M) with M >= 1, got "
                             f"{tuple(seq.shape)}")
        if _checks.is_concrete(seq) and seq.size:
            lo, hi = int(seq.min()), int(seq.max())
            if lo < 0 or hi >= self.size:
                raise ValueError(f"sequence indices must lie in [0, {self.size - 1}] for a "
                                 f"library of {self.size} trims; got [{lo}, {hi}]")
        return seq

    def plan(self, sequences) -> Plan:
        """The :class:`Plan` that sequences (..., M) stand for."""
        seq = self._check(sequences)
        return Plan(self.velocities[seq], self.durations[seq])

    def enumerate(self, num_maneuvers: int) -> np.ndarray:
        """All ``L^M`` sequences of ``num_maneuvers`` trims, shape (L^M, M)."""
        if not isinstance(num_maneuvers, (int, np.integer)) or num_maneuvers < 1:
            raise ValueError(f"num_maneuvers must be a positive int, got {num_maneuvers!r}")
        return np.array(list(itertools.product(range(self.size), repeat=num_maneuvers)),
                        dtype=np.int32).reshape(-1, num_maneuvers)

    def sample(self, key, num: int, num_maneuvers: int) -> jax.Array:
        """``num`` sequences drawn uniformly (with replacement), shape (num, M)."""
        return jax.random.randint(key, (num, num_maneuvers), 0, self.size)

    def top_k(self, sequences, scores, k: int):
        """The ``k`` sequences of highest ``scores`` (ties: the earlier first), as the
        starts of :func:`tune_plans`: ``(Plan of batch (k,), their indices (k,))``.

        ``sequences`` (N, M), ``scores`` (N,) with NaN counting as lowest, ``k`` in
        [1, N].
        """
        seq = self._check(sequences)
        if seq.ndim != 2:
            raise ValueError(f"sequences must have shape (N, M), got {tuple(seq.shape)}")
        score = np.asarray(scores, np.float64)
        if score.shape != (seq.shape[0],):
            raise ValueError(f"scores must have shape ({seq.shape[0]},), got {score.shape}")
        if isinstance(k, bool) or not isinstance(k, (int, np.integer)) \
                or not 1 <= k <= seq.shape[0]:
            raise ValueError(f"k must be an int in [1, {seq.shape[0]}] (the number of "
                             f"sequences), got {k!r}")
        order = np.argsort(-np.where(np.isnan(score), -np.inf, score), kind="stable")[:k]
        return self.plan(seq[order]), order

    def propagate(self, sequences, times=None) -> Moments:
        """Moments along the plans that ``sequences`` (..., M) stand for.

        With ``times=None``: the moments at the end of each plan (K = 1), by composition
        of the precomputed operators only. With ``times``: the same as :func:`propagate`
        on :meth:`plan` (the operators to times inside a maneuver depend on the time, so
        that path computes them per plan).
        """
        seq = self._check(sequences)
        if times is not None:
            return propagate(self.vehicle, self.plan(seq), times)
        return _compose_final(self._ops, self.velocities, seq)

    def pass_probability(self, sequences, obstacles, *, estimator: str = "rice",
                         num_times: int | None = None, initial_mean=None, initial_cov=None,
                         log_failure: bool = False, chunk_size: int = 4096,
                         progress: bool | None = None, linearization: str = "mean",
                         placement: str = "adaptive", num_steps: int | None = None):
        """P_pass of the plans that ``sequences`` (..., M) stand for, from operators
        computed once per trim (:mod:`uncertainty_jax._library_risk`).

        The arguments are those of :func:`pass_probability`, with these differences:

        - the moments: every maneuver is cut into ``n`` equal steps (``T_l / n`` for
          trim ``l``), ``n = ⌈(num_steps − 1)/M⌉`` (adaptive, ``num_steps`` 101 by
          default) or ``⌈(num_times − 1)/M⌉`` (uniform). The step tables are computed
          on the first call for each ``n`` and kept;
        - the instants, ``placement="adaptive"`` (default): each maneuver has
          ``⌈num_times/M⌉`` instants of its own (``num_times`` 121 by default), placed
          within it by its encounters (:mod:`uncertainty_jax._nodes`, with the
          maneuver's step ends as knots), both limits kept at a maneuver end, each with
          the trapezoid weight of its side. A plan's instants cannot move between its
          maneuvers, as :func:`pass_probability`'s do, so that sequences with a common
          beginning can share them;
        - ``placement="uniform"``: the ``M·n + 1`` step ends, evenly spaced where the
          trims' durations are equal (then the grid of :func:`pass_probability` with
          ``placement="uniform"``), and the trapezoid rule on them;
        - ``initial_mean`` (6,) and ``initial_cov`` (6, 6) are shared by all sequences.

        Sequences that begin alike share the work of their common maneuvers: each
        distinct prefix is propagated, and the estimator's per-time terms taken on it,
        once (:func:`._library_risk.tree_pass`), where that saves work
        (:func:`._library_risk.score_sequences`). Sequences given as a traced array (under
        ``jax.jit``) are scored each alone, which gives the same values to rounding.

        **Returns:** shape ``sequences.shape[:-1]``; NaN where the moments are invalid
        or a trim cannot be held. Differentiable with respect to the obstacles.
        """
        seq = self._check(sequences)
        num_times, num_steps = check_instants(placement, num_times, num_steps)
        obstacles = check_risk_arguments(obstacles, estimator, linearization, num_times,
                                         chunk_size)
        dtype = dtype_of(self.vehicle, self.velocities, self.durations)
        velocities = self.velocities.astype(dtype)
        mean0 = jnp.zeros((6,), dtype) if initial_mean is None else initial_mean
        cov0 = jnp.zeros((6, 6), dtype) if initial_cov is None else initial_cov
        mean0 = _checks.as_float_array(mean0, "initial_mean", (6,)).astype(dtype)
        cov0 = _checks.as_float_array(cov0, "initial_cov", (6, 6)).astype(dtype)
        _checks.check_finite(mean0, "initial_mean")
        _checks.check_symmetric_psd(cov0, "initial_cov")
        num = seq.shape[-1]
        if placement == "uniform":
            steps, nodes = steps_per_maneuver(num_times, num), None
        else:
            steps, nodes = steps_per_maneuver(num_steps, num), nodes_per_maneuver(num_times,
                                                                                  num)
        if steps not in self._tables:
            self._tables[steps] = step_tables(
                self.vehicle, velocities, self.durations.astype(dtype), steps=steps,
                squarings=self._squarings, checks_trims=bool(self.vehicle.checks_trims))
        tables = self._tables[steps]
        obstacles = cast_obstacles(obstacles, dtype)
        batch = seq.shape[:-1]
        flat = seq.reshape((-1, seq.shape[-1]))
        size = flat.shape[0]
        kwargs = dict(estimator=estimator, log_failure=bool(log_failure),
                      linearization=linearization, nodes=nodes)
        if not _checks.is_concrete(flat):  # traced: no prefixes to find on the host
            out = library_pass(self.vehicle, tables, velocities, flat, mean0, cov0,
                               obstacles, **kwargs)
            return out.reshape(batch)
        host = np.asarray(flat)

        def score(rows):
            return score_sequences(self.vehicle, tables, velocities, rows, mean0, cov0,
                                   obstacles, **kwargs)

        if size <= chunk_size:
            return score(host).reshape(batch)
        out = in_chunks(size, chunk_size, progress, lambda take: score(host[take]), dtype)
        return jnp.asarray(out.reshape(batch))


@functools.partial(jit, static_argnames="squarings")
def _trim_operators(vehicle, velocities, durations, squarings):
    trims = vehicle.trim(velocities)
    a0, d, w = error_dynamics(vehicle, velocities, trims)
    phi, g, q, ok = transition(a0, d, w, durations, squarings)
    chord = arc(velocities, durations)  # each trim's displacement in its start frame
    return {"phi": phi, "g": g, "q": q, "chord": chord, "ok": ok, "held": trims.ok,
            "stable": hurwitz(a0) if vehicle.checks_trims else jnp.ones_like(trims.ok)}


@jit
def _compose_final(ops, velocities, seq):
    batch = seq.shape[:-1]
    flat = seq.reshape(-1, seq.shape[-1])

    def one(s):
        vel = velocities[s]
        jumps = jnp.concatenate([vel[1:] - vel[:-1], jnp.zeros((1, 3), vel.dtype)], 0)
        jumps = jnp.concatenate([jumps, jnp.zeros_like(jumps)], -1)

        def step(carry, x):
            mean, cov, pose = carry
            idx, jump = x
            mean = mv(ops["phi"][idx], mean) + ops["g"][idx] - jump
            cov = congruence(ops["phi"][idx], cov) + ops["q"][idx]
            return (mean, cov, compose(pose, ops["chord"][idx])), None

        dtype = ops["g"].dtype
        init = (jnp.zeros((6,), dtype), jnp.zeros((6, 6), dtype), jnp.zeros((3,), dtype))
        # The last maneuver's jump is not applied: the end is the left limit.
        (mean, cov, pose), _ = jax.lax.scan(step, init, (s, jumps))
        finite = jnp.all(jnp.isfinite(mean)) & jnp.all(jnp.isfinite(jnp.diagonal(cov)))
        result = result_code((jnp.all(ops["ok"][s]), RESULTS.too_few_squarings),
                             (jnp.all(ops["stable"][s]), RESULTS.unstable),
                             (jnp.all(ops["held"][s]), RESULTS.trim_infeasible),
                             (finite, RESULTS.nonfinite))
        return mean, cov, pose, result

    mean, cov, pose, result = jax.vmap(one)(flat)
    ok = result != RESULTS.too_few_squarings
    poison = lambda x: jnp.where(ok.reshape((-1,) + (1,) * (x.ndim - 1)), x, jnp.nan)  # noqa
    shape = lambda x: poison(x).reshape(batch + (1,) + x.shape[1:])  # noqa: E731
    return Moments(shape(mean), shape(cov), shape(pose), result.reshape(batch))
