"""The estimators of P_pass: one family, one signature.

Each estimator turns the Gaussian position process of one plan on its time grid (the
moments ``m`` (K, 4), ``p`` (K, 4, 4) of ``(p, ṗ)``, :func:`._crossings.position_moments`)
and the obstacles into ``P_pass``, or ``log(1 − P_pass)`` with ``log_failure``:

    estimator(m, p, weights, obstacles, log_failure) -> ()

``weights`` (K,) are the time grid's quadrature weights. :data:`ESTIMATORS` maps the
names that :func:`pass_probability` accepts to instances:

- ``"rice"`` (default, :class:`Crossings`): Rice's formula for the expected number of
  crossings of an edge, counted within the edge's span and in one direction only:

      ν = Σ_edges ∫ f_{s(t)}(0) E[(κ ṡ)⁺ 1{τ(t) ∈ [0, L]} | s(t) = 0] dt

  with ``s`` the signed distance to the edge's line, ``τ`` the position along it, and
  ``κ`` the counted direction. For a region: into it. A region met in one place is
  crossed at most once per path (a path that crosses comes back the other way), so
  ``P_fail = ν`` there — Rice's upper bound ``P(N >= 1) <= E[N]``, attained — continued
  smoothly past ``ν = 0.9``. Obstacles are taken as independent:
  ``P_pass = P(start outside) · Π_obstacles (1 − ν_o)``.

  A wall is touched from either side, and a path can reach its far side around an end
  without touching it (a short wall inside a turn), or touch it, come back and touch it
  again (a long wall alongside). So for a wall ``ν`` counts *first* touches, from a
  balance of the touched paths on each side of its line
  (:func:`._crossings.segment_first_crossings`).
- ``"poisson"`` (:class:`Crossings` with ``poisson=True``): the classical out-crossing
  approximation of structural reliability (O. Ditlevsen & H. O. Madsen, *Structural
  Reliability Methods*, 1996, ch. 15): the counted crossings form a Poisson stream,
  ``P_pass = P(start outside) · exp(−Σ ν)``. It overstates ``P_pass`` by about ``ν²/2``
  for a single encounter.
- ``"marginal"`` (:class:`WorstInstant`): ``1 − max_t P(p(t) ∈ region)``, the worst
  instant alone. An upper bound on ``P_pass`` for regions; it ignores that the path has
  many instants.
- ``"union"`` (:class:`UnionBound`): ``1 − Σ_t P(p(t) ∈ region)`` over the time grid
  (Boole), a lower bound that degrades as the grid is refined, since neighbouring
  instants are almost the same event.

The crossing estimators are capped by the worst instant, computed with the cheap exit
bound ``P(p ∉ region) <= Σ_k P(beyond edge k)``: that is what brings a mean path straight
through an obstacle (where ``ν → 1`` carries no gradient) to ``P ≈ 0``, with a gradient
that points out.

**Regions for the per-time estimators.** A region is itself. A wall has no area; its
region is the square behind it (side = its length) as seen from the paths' side
(:func:`._crossings.wall_region`), and it caps the crossing estimate only where the mean
path itself has hit the wall.

**One program for all the obstacles of a kind.** The walls of a list are evaluated
together (``vmap`` over their stacked ends), and so are the regions: all their edges in
one call of the crossing rate, grouped by vertex count and summed per region
(:class:`Regions`, :func:`group_obstacles`). A program's size, and its compile time,
then grow little with the number of obstacles (``benchmarks/README.md``).

A new estimator subclasses :class:`Estimator`, implements :meth:`Estimator.estimate`
(or the split :meth:`~Estimator.per_time`, :meth:`~Estimator.at_start`,
:meth:`~Estimator.per_path`, whose per-time work sequences with a common prefix then
share), and is added to :data:`ESTIMATORS`.
"""

from __future__ import annotations

import abc
import math
from typing import NamedTuple

import jax
import jax.numpy as jnp

from ._batching import vmap_rows
from ._crossings import (LOCKED, RESOLVED, edge_rates, log_beyond_lines, log_exit_bound,
                         region_probability, segment_first_crossings, segment_terms,
                         side_inputs, side_machine, wall_region, wall_squares)
from ._obstacles import edges
from ._special import log1mexp


class Estimator(abc.ABC):
    """``estimator(m, p, weights, obstacles, log_failure)``: ``P_pass`` of one plan, or
    ``log(1 − P_pass)``, from the moments of ``(p, ṗ)`` on its time grid (see the module
    docstring). Instances are stateless and hashable (they are looked up by name inside
    compiled programs).

    An estimator is split in two, so that plans that share a beginning can share its
    work (:mod:`._library_risk`): :meth:`per_time`, what each instant alone gives
    (arrays with the times on their leading axis, so that the instants of several
    pieces of a plan are concatenated along it), and :meth:`per_path`, which combines
    them along one plan. The default split keeps ``m`` and ``p`` as they are and does
    all the work per path."""

    def __call__(self, m, p, weights, obstacles, log_failure, k3=None):
        """``m`` (K, 4), ``p`` (K, 4, 4), ``weights`` (K,), ``obstacles`` (list of
        :class:`Obstacle`), ``log_failure`` (static bool), ``k3`` (K, 4, 4, 4) the
        third cumulants of ``(p, ṗ)`` or None (a Gaussian law) → ()."""
        groups = group_obstacles(obstacles)
        return self.per_path(self.per_time(m, p, groups, k3),
                             self.at_start(m[:1], p[:1], groups), weights, groups,
                             log_failure)

    def per_time(self, m, p, groups, k3=None):
        """The instants' own terms, from ``m`` (K, 4), ``p`` (K, 4, 4) (and the third
        cumulants ``k3``, for the estimators that use them) and the obstacles as
        :func:`group_obstacles` gives them: a pytree of (K, ...) arrays."""
        return m, p

    def at_start(self, m0, p0, groups):
        """Terms of the first instant alone (``m0`` (1, 4), ``p0`` (1, 4, 4))."""
        return ()

    def per_path(self, terms, start, weights, groups, log_failure):
        """The estimate from the instants' terms along the plan, ``weights`` (K,)."""
        m, p = terms
        return self.estimate(m, p, weights, groups, log_failure)

    def estimate(self, m, p, weights, groups, log_failure):
        """The estimate from the moments, for estimators without a split of their own."""
        raise NotImplementedError(f"{type(self).__name__} implements neither estimate "
                                  "nor per_path")


class Crossings(Estimator):
    """Rice's expected first crossings per obstacle, combined as mutually exclusive
    crossings (``P_fail = ν``) or, with ``poisson``, as a Poisson stream; capped by the
    worst instant.

    Per time (:meth:`per_time`): the crossing intensities of every edge, and the terms
    of the caps; per path (:meth:`per_path`): a wall's side along the mean path and its
    balance of touched paths, the time integrals and the caps' least value."""

    def __init__(self, poisson: bool = False):
        self.poisson = bool(poisson)

    def per_time(self, m, p, groups, k3=None):
        m_pos, p_pos = m[:, :2], p[:, :2, :2]
        walls, regions = groups
        out = {}
        if walls is not None:
            def wall(a, u, n, length):
                rates, s_plus, s_minus = segment_terms(m, p, a, u, n, length, k3)
                sign, clear, outside = side_inputs(m, p, a, u, n, length)
                caps = [log_exit_bound(m_pos, p_pos, v)
                        for v in wall_squares(a, u, n, length)]
                return rates, s_plus, s_minus, sign, clear, outside, jnp.stack(caps, -1)

            # (W, K, ...) → (K, W, ...): the times lead.
            out["walls"] = jax.tree.map(lambda x: jnp.moveaxis(x, 0, 1),
                                        vmap_rows(wall)(*walls))
        if regions is not None:
            # Every region's edges in one program: crossings counted inwards, and the
            # exit bound's terms (summed per region in per_path, ``regions.sum_log``).
            a, u, n, length = regions.edges
            k, e = m.shape[0], a.shape[0]
            rates = edge_rates(m, p, a, jnp.broadcast_to(u[:, None], (e, k, 2)),
                               jnp.broadcast_to(n[:, None], (e, k, 2)), length,
                               -jnp.ones((e, k), m.dtype), k3)  # (E, K)
            out["regions"] = (rates.T, log_beyond_lines(m_pos, p_pos, a, n))  # (K, E)
        return out

    def at_start(self, m0, p0, groups):
        regions = groups[1]
        if regions is None:
            return ()
        return regions.probability(m0[:, :2], p0[:, :2, :2])

    def per_path(self, terms, start, weights, groups, log_failure):
        walls, regions = groups
        dtype = weights.dtype
        log_w = jnp.log(weights)
        log_nu = []   # log ν per obstacle, walls then regions
        capping = []  # the worst instant's log P(outside), per kind of obstacle
        if walls is not None:
            def wall(rates, s_plus, s_minus, sign, clear, outside, caps):
                side, mode = side_machine(sign, clear, outside)
                # Only where the mean path has hit the wall is being behind it a sure
                # failure.
                cap = jnp.where(mode == LOCKED, jnp.where(side > 0, caps[:, 0], caps[:, 1]),
                                0.0)
                return segment_first_crossings(rates, s_plus, s_minus, weights), cap

            rates, caps = vmap_rows(wall)(*jax.tree.map(lambda x: jnp.moveaxis(x, 1, 0),
                                                        terms["walls"]))  # (W, K) each
            log_nu.append(jax.scipy.special.logsumexp(rates + log_w, axis=-1))
            capping.append(jnp.min(caps))
        q0 = jnp.zeros((), dtype)
        if regions is not None:
            rates, beyond = terms["regions"]
            log_nu.append(regions.sum_log(rates.T + log_w, True))
            capping.append(jnp.min(regions.sum_log(beyond.T, False)))
            q0, log_start = _combine_regions(*start)
        log_nu = jnp.concatenate(log_nu)  # per obstacle
        nu = jnp.exp(log_nu)
        log_pass = -jnp.sum(nu) if self.poisson else jnp.sum(_log_exclusive(nu))
        if regions is not None:  # P(start outside every region)
            q0, log_start = q0[0], log_start[0]
            log_pass = log_pass + log_start
        # Cap with the worst instant, which bounds P_pass from above: P(outside all) <=
        # P(outside each). This is what brings a mean path straight through an obstacle
        # to P ≈ 0, with a gradient pointing out.
        log_pass = jnp.minimum(log_pass, jnp.minimum(jnp.min(jnp.stack(capping)), 0.0))
        if not log_failure:
            return jnp.exp(log_pass)
        # log(1 − P): from log P where it is not tiny, else from ν and q₀ directly.
        tiny = log_pass > -1e-8
        direct = jnp.logaddexp(jax.scipy.special.logsumexp(log_nu), _safe_log(q0))
        return jnp.where(tiny, direct, log1mexp(jnp.minimum(log_pass, -1e-8)))

    def __eq__(self, other):
        return type(other) is type(self) and other.poisson == self.poisson

    def __hash__(self):
        return hash((type(self), self.poisson))


class _PerTime(Estimator):
    """Estimators of the instants alone: P(p(t) in some region) per time."""

    def estimate(self, m, p, weights, groups, log_failure):
        m_pos, p_pos = m[:, :2], p[:, :2, :2]
        walls, regions = groups
        q, lo = [], []  # (obstacles, K) each
        if walls is not None:
            def wall(a, u, n, length):
                verts, _ = wall_region(m, p, a, u, n, length)
                return region_probability(m_pos, p_pos, verts)

            q_w, lo_w = vmap_rows(wall)(*walls)
            q.append(q_w)
            lo.append(lo_w)
        if regions is not None:
            q_r, lo_r = regions.probability(m_pos, p_pos)
            q.append(q_r)
            lo.append(lo_r)
        q_t, log_out = _combine_regions(jnp.concatenate(q), jnp.concatenate(lo))
        return self.combine(q_t, log_out, log_failure)

    @abc.abstractmethod
    def combine(self, q_t, log_out, log_failure):
        """From ``q_t`` = P(p(t) in some region) and ``log P(in none)``, (K,) each."""

    def __eq__(self, other):
        return type(other) is type(self)

    def __hash__(self):
        return hash(type(self))


class WorstInstant(_PerTime):
    """``1 − max_t P(p(t) ∈ region)``."""

    def combine(self, q_t, log_out, log_failure):
        log_marginal = jnp.min(log_out)
        return log1mexp(log_marginal) if log_failure else jnp.exp(log_marginal)


class UnionBound(_PerTime):
    """``1 − Σ_t P(p(t) ∈ region)`` over the grid (Boole)."""

    def combine(self, q_t, log_out, log_failure):
        fail = jnp.minimum(jnp.sum(q_t), 1.0)
        return _safe_log(fail) if log_failure else 1.0 - fail


#: The estimators by the names :func:`pass_probability` accepts.
ESTIMATORS = {"rice": Crossings(), "poisson": Crossings(poisson=True),
              "marginal": WorstInstant(), "union": UnionBound()}


def check_estimator(estimator) -> str:
    """Raise ``ValueError`` naming the valid choices unless ``estimator`` is one."""
    if not isinstance(estimator, str) or estimator not in ESTIMATORS:
        raise ValueError(f"estimator must be one of {tuple(ESTIMATORS)}, got {estimator!r}")
    return estimator


class Regions(NamedTuple):
    """The regions of an obstacle list, stacked so that each computation is traced once
    for all of them (a program's size, and its compile time, then grow little with the
    number of regions), grouped by their vertex count V: for each count, the regions'
    vertices (R_V, V, 2); and every edge, group by group, region by region."""

    edges: tuple      # (a, u, n, length): (E, 2) or (E,), E = Σ R_V·V
    vertices: tuple   # per vertex count: (R_V, V, 2), CCW

    def sum_log(self, x, over_time):
        """Per region, ``log Σ exp(x)`` over its edges, ``x`` (E, K) per edge (in the
        order of ``edges``) and time: (R,) summed over the times too (``over_time``),
        else (R, K). The regions come in group order (the estimators only sum, multiply
        or take the least of their results)."""
        out, start = [], 0
        for verts in self.vertices:
            r, v = verts.shape[:2]
            part = x[start:start + r * v].reshape((r, v) + x.shape[1:])
            out.append(jax.scipy.special.logsumexp(part, axis=(1, 2) if over_time else 1))
            start += r * v
        return jnp.concatenate(out)

    def probability(self, m, p):
        """:func:`._crossings.region_probability` of every region at every time of
        ``m`` (K, 2), ``p`` (K, 2, 2): ``(q, log P(outside))``, (R, K) each, in group
        order."""
        def one(verts):
            return region_probability(m, p, jnp.broadcast_to(verts, m.shape[:1] + verts.shape))

        parts = [vmap_rows(one)(v) for v in self.vertices]
        return (jnp.concatenate([x for x, _ in parts]),
                jnp.concatenate([x for _, x in parts]))


def group_obstacles(obstacles):
    """``(walls, regions)``: the walls' ``(a, u, n, length)`` stacked along a leading
    axis (or None), and the regions as :class:`Regions` (or None)."""
    walls = [tuple(x[0] for x in edges(ob)) for ob in obstacles if not ob.closed]
    walls = tuple(jnp.stack(x) for x in zip(*walls)) if walls else None
    closed = [ob for ob in obstacles if ob.closed]
    if not closed:
        return walls, None
    boundaries = [ob.boundary() for ob in closed]
    # Grouped by vertex count, stably: each group's edges are then one (R_V·V)-block.
    order = sorted(range(len(closed)), key=lambda i: boundaries[i].shape[0])
    parts = [edges(closed[i]) for i in order]
    counts = sorted({b.shape[0] for b in boundaries})
    vertices = tuple(jnp.stack([boundaries[i] for i in order if boundaries[i].shape[0] == v])
                     for v in counts)
    return walls, Regions(tuple(jnp.concatenate(x) for x in zip(*parts)), vertices)


def _combine_regions(q, lo):
    """Per time, from ``q`` = P(p(t) in each region) and log P(outside it), (R, K): P(p(t)
    in some region) (regions are taken as disjoint), and log P(p(t) in none), from the
    exit bounds where that is below resolution."""
    q_t = jnp.minimum(jnp.sum(q, axis=0), 1.0)
    resolved = q_t < 1.0 - RESOLVED
    deep = jnp.min(lo, axis=0)
    return q_t, jnp.where(resolved, jnp.log1p(-jnp.where(resolved, q_t, 0.0)), deep)


def _safe_log(x):
    pos = x > 0
    return jnp.where(pos, jnp.log(jnp.where(pos, x, 1.0)), -jnp.inf)


def _log_exclusive(nu):
    """log P(no crossing) when crossings of one obstacle are mutually exclusive, so that
    ``P_fail = ν`` (Rice's bound, attained): ``log(1 − ν)``, continued for ``ν > 0.9``
    by a matching exponential tail so that it stays finite, positive and decreasing."""
    knee = 0.9
    head = jnp.log1p(-jnp.minimum(nu, knee))
    tail = math.log(1.0 - knee) - (nu - knee) / (1.0 - knee)
    return jnp.where(nu <= knee, head, tail)
