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
  balance of the untouched paths on each side of its line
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

A new estimator subclasses :class:`Estimator` and is added to :data:`ESTIMATORS`.
"""

from __future__ import annotations

import abc
import math

import jax
import jax.numpy as jnp

from ._crossings import (LOCKED, RESOLVED, edge_rates, log_exit_bound, region_probability,
                         segment_first_crossings, wall_region)
from ._obstacles import edges
from ._special import log1mexp


class Estimator(abc.ABC):
    """``estimator(m, p, weights, obstacles, log_failure)``: ``P_pass`` of one plan, or
    ``log(1 − P_pass)``, from the moments of ``(p, ṗ)`` on its time grid (see the module
    docstring). Instances are stateless and hashable (they are looked up by name inside
    compiled programs)."""

    @abc.abstractmethod
    def __call__(self, m, p, weights, obstacles, log_failure):
        """``m`` (K, 4), ``p`` (K, 4, 4), ``weights`` (K,), ``obstacles`` (list of
        :class:`Obstacle`), ``log_failure`` (static bool) → ()."""


class Crossings(Estimator):
    """Rice's expected first crossings per obstacle, combined as mutually exclusive
    crossings (``P_fail = ν``) or, with ``poisson``, as a Poisson stream; capped by the
    worst instant."""

    def __init__(self, poisson: bool = False):
        self.poisson = bool(poisson)

    def __call__(self, m, p, weights, obstacles, log_failure):
        m_pos, p_pos = m[:, :2], p[:, :2, :2]
        log_rates, capping, start = [], [], []
        for ob in obstacles:
            a, u, n, length = edges(ob)
            if not ob.closed:
                a, u, n, length = a[0], u[0], n[0], length[0]
                verts, mode = wall_region(m, p, a, u, n, length)
                log_rates.append(segment_first_crossings(m, p, a, u, n, length, weights)[None])
                # Only where the mean path has hit the wall is being behind it a sure
                # failure.
                capping.append(jnp.where(mode == LOCKED, log_exit_bound(m_pos, p_pos, verts),
                                         0.0))
                continue
            verts = _broadcast_region(ob, m)
            k, e = m.shape[0], a.shape[0]
            log_rates.append(edge_rates(
                m, p, a, jnp.broadcast_to(u[:, None], (e, k, 2)),
                jnp.broadcast_to(n[:, None], (e, k, 2)), length,
                -jnp.ones((e, k), m.dtype)))  # counted inwards
            capping.append(log_exit_bound(m_pos, p_pos, verts))
            start.append(region_probability(m_pos[:1], p_pos[:1], verts[:1]))
        # The worst instant bounds P_pass from above: P(outside all) <= P(outside each).
        log_cap = jnp.minimum(jnp.min(jnp.stack(capping)), 0.0)
        log_w = jnp.log(weights)
        log_nu = jnp.stack([jax.scipy.special.logsumexp(r + log_w)
                            for r in log_rates])  # per obstacle
        nu = jnp.exp(log_nu)
        log_pass = -jnp.sum(nu) if self.poisson else jnp.sum(_log_exclusive(nu))
        q0 = jnp.zeros((), m.dtype)
        if start:  # P(start outside every region)
            q0, log_start = _combine_regions(start)
            q0, log_start = q0[0], log_start[0]
            log_pass = log_pass + log_start
        # Cap with the worst instant (this is what brings a mean path straight through an
        # obstacle to P ≈ 0, with a gradient pointing out).
        log_pass = jnp.minimum(log_pass, log_cap)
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

    def __call__(self, m, p, weights, obstacles, log_failure):
        m_pos, p_pos = m[:, :2], p[:, :2, :2]
        region = []
        for ob in obstacles:
            if ob.closed:
                verts = _broadcast_region(ob, m)
            else:
                a, u, n, length = (x[0] for x in edges(ob))
                verts, _ = wall_region(m, p, a, u, n, length)
            region.append(region_probability(m_pos, p_pos, verts))
        q_t, log_out = _combine_regions(region)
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


def _broadcast_region(ob, m):
    verts = ob.boundary()
    return jnp.broadcast_to(verts, (m.shape[0],) + verts.shape)


def _combine_regions(region):
    """Per time: P(p(t) in some region) (regions are taken as disjoint), and
    log P(p(t) in none), from the exit bounds where that is below resolution."""
    q_t = jnp.minimum(sum(q for q, _ in region), 1.0)
    resolved = q_t < 1.0 - RESOLVED
    deep = jnp.min(jnp.stack([lo for _, lo in region]), axis=0)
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
