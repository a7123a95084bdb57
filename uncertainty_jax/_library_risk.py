"""P_pass of a maneuver library's sequences, from sub-step operators computed once per trim.

:func:`pass_probability` puts every plan on the even grid ``linspace(0, T, K)`` of its own
duration, so the steps next to maneuver boundaries, and with them the step operators
``(Φ_h, ∫₀^h e^{A₀s} ds, Q_h)`` of (30), (32), (41), depend on the plan. A
:class:`ManeuverLibrary` instead cuts every maneuver into the same number ``n`` of equal
steps, ``h_l = T_l / n`` for trim ``l``, so that

- the trims (feedforward, gains, Jacobians: for a :class:`VehicleModel` a Gauss–Newton
  solve and, with scheduled gains, a Riccati equation each), the error dynamics
  ``A₀, d`` (27), (39), (43) and the step operators are computed once per trim and ``n``;
- a sequence ``(l₁, …, l_M)`` is the scan of :func:`._extended.scan_events` (or, with
  ``linearization="reference"``, of the closed form ``ē ← Φē + g − Δν_r``,
  ``Σ ← ΦΣΦᵀ + Q``, (44)-(45)) over its ``M·n`` steps, each step reading its trim's row
  of the tables: no matrix exponential and no trim per sequence;
- the reference poses on the grid are each trim's precomputed arcs ``arc(ν_l, k h_l)``
  composed with the maneuver's start pose (5).

**The instants.** By default (``nodes``, :func:`nodes_per_maneuver`) every maneuver has
instants of its own: its ``n + 1`` step ends are the knots of :mod:`._nodes`, and its
instants are placed among them by its own encounters and interpolated
(:func:`._nodes.nodes_process` on the maneuver alone), with the trapezoid weights of
the maneuver. A maneuver end is then an instant twice, as the left limit of one maneuver
and the right limit of the next (the velocity jumps there), each with its side's half
weight. The instants of a maneuver depend only on its prefix, so they are shared as
its moments are; what is lost against :func:`pass_probability`'s placement is that a
plan's instants cannot gather in the one maneuver where its encounter is
(``benchmarks/README.md``, "planner.py").

With ``nodes=None`` the risk grid is the ``M·n + 1`` step ends; the time integral is the
trapezoid rule on it (uneven where the trims' durations differ). With equal durations it
is the grid of :func:`pass_probability` with ``placement="uniform"`` (which then also
steps the same times, up to the zero-length steps it inserts at maneuver ends).

**Shared prefixes** (:func:`tree_pass`). On this grid a maneuver's moments, and every
term that the estimator takes from one instant alone (the crossing intensities, the
caps' exit bounds: :meth:`._estimators.Estimator.per_time`), depend only on the trims
up to it. So sequences with a common beginning share that work: the distinct prefixes
of the sequences form a tree (:func:`prefix_tree`), each node one maneuver continued
from its parent's end state, and each sequence then only gathers its nodes' terms and
combines them along its path (a wall's side and its balance of touched paths, the
time integrals, the caps: :meth:`._estimators.Estimator.per_path`). For all ``L^M``
sequences that is ``L + L² + … + L^M`` maneuvers instead of ``M·L^M``. With placed
instants, a prefix's terms are those of its maneuver's own instants.
:func:`library_pass` scores each sequence alone (the scan over all its steps); the
library takes it for sequences given under a trace, whose prefixes cannot be found on
the host.
"""

from __future__ import annotations

import functools
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from . import _checks
from ._crossings import position_moments, velocity_slope
from ._dynamics import error_dynamics, hurwitz
from ._estimators import ESTIMATORS, group_obstacles
from ._extended import (CORRECTION_SIZE, MAX_HEADING_ERROR, GridSchedule, moment_checks,
                        scan_events, step_operators)
from ._jit import jit
from ._linalg import congruence, mm, mv, unpack_sym
from ._moments import RESULTS, result_code
from ._nodes import nodes_process, secant_slopes
from ._nonlinear import local_drift, risk_block
from ._plan import arc, compose, start_poses
from ._risk import risk_on_grid


class StepTables(NamedTuple):
    """Per-trim tables for ``n`` equal steps per maneuver (leading axis: the L trims)."""

    trims: object          # :class:`._dynamics.Trim`, the trims' closed loop
    a0: jax.Array          # (L, 6, 6)
    d: jax.Array           # (L, 6)
    h: jax.Array           # (L,) step length T_l / n
    phi: jax.Array         # (L + 1, 6, 6) Φ_h, and the idle row (I)
    g: jax.Array           # (L + 1, 6, 6) ∫₀^h e^{A₀s} ds (0 for idle)
    q: jax.Array           # (L + 1, 6, 6) Q_h (0 for idle)
    phi_half: jax.Array    # (L + 1, 6, 6) Φ, G, Q over h/2 (the extended step's Strang
    g_half: jax.Array      #   halves), and the idle row's I, 0, 0
    q_half: jax.Array
    phi_sub: jax.Array     # (L + 1, 6, 6) Φ over h/S (S = MEAN_SUBSTEPS), and I
    g_sub: jax.Array       # (L + 1, 6, 6) ∫₀^{h/S} e^{A₀s} ds, and 0
    arcs: jax.Array        # (L, n, 3) the reference pose after k = 1..n steps, local
    ok: jax.Array          # (L,) the operators are within their doublings
    usable: jax.Array      # (L,) the trim can be held and its loop is Hurwitz


@functools.partial(jit, static_argnames=("steps", "squarings", "checks_trims"))
def step_tables(vehicle, velocities, durations, *, steps, squarings, checks_trims):
    """:class:`StepTables` of a library's trims (``velocities`` (L, 3), ``durations``
    (L,)) for ``steps`` equal steps per maneuver."""
    trims = vehicle.trim(velocities)
    a0, d, w = error_dynamics(vehicle, velocities, trims)
    h = durations / steps
    # The half step's operators (and the mean's sub-steps'), doubled to the step.
    phi_h, g_h, q_h, phi_s, g_s, ok = step_operators(a0, w, h, squarings)
    phi, g, q = mm(phi_h, phi_h), g_h + mm(phi_h, g_h), congruence(phi_h, q_h) + q_h
    eye = jnp.eye(6, dtype=a0.dtype)[None]
    zero = jnp.zeros_like(eye)
    k = jnp.arange(1, steps + 1, dtype=h.dtype)
    arcs = arc(velocities[:, None, :], h[:, None] * k)
    usable = trims.ok & (hurwitz(a0) if checks_trims else jnp.ones_like(trims.ok))
    return StepTables(trims, a0, d, h, jnp.concatenate([phi, eye]),
                      jnp.concatenate([g, zero]), jnp.concatenate([q, zero]),
                      jnp.concatenate([phi_h, eye]), jnp.concatenate([g_h, zero]),
                      jnp.concatenate([q_h, zero]),
                      jnp.concatenate([phi_s, eye]), jnp.concatenate([g_s, zero]), arcs,
                      jnp.broadcast_to(ok, h.shape), usable)


def sequence_moments(vehicle, tables, velocities, seq, mean0, cov0, linearization):
    """One sequence ``seq`` (M,) of trim indices: the moments at the ``M·n + 1`` step
    ends, ``(mean, cov, reference, nu_r, weights, kappa, result)``, with the reference
    velocity at each time (left limits at boundaries), the trapezoid weights and the
    third central moments (None about the reference, which carries none)."""
    num, n = seq.shape[0], tables.arcs.shape[1]
    vel = velocities[seq]
    idx = jnp.repeat(jnp.arange(num), n)              # maneuver of each step
    k = jnp.tile(jnp.arange(n), num)                  # step within its maneuver
    trim_of = seq[idx]
    h = tables.h[trim_of]
    jumps = jnp.concatenate([vel[1:] - vel[:-1], jnp.zeros((1, 3), vel.dtype)])
    jumps = jnp.concatenate([jumps, jnp.zeros_like(jumps)], axis=-1)
    jump = (k == n - 1) & (idx < num - 1)
    if linearization == "reference":
        def step(carry, x):
            m, cov = carry
            f, jmp, j = x
            m = mv(tables.phi[f], m) + mv(tables.g[f], tables.d[f]) - jnp.where(
                jmp, jumps[j], 0.0)
            cov = congruence(tables.phi[f], cov) + tables.q[f]
            return (m, cov), (m, cov)

        _, (means, covs) = jax.lax.scan(step, (mean0, cov0), (trim_of, jump, idx))
        kappa = None
    else:
        # With an odd n, an inert step after each maneuver (its jump moved onto it), so
        # that the extended step's pairs stay within maneuvers, as in tree_pass.
        pad = n % 2
        n_e = n + pad
        idx_e = jnp.repeat(jnp.arange(num), n_e)
        real = np.tile(np.arange(n_e), num) < n
        idle = tables.h.shape[0]
        trim_e = jnp.where(real, seq[idx_e], idle)
        h_e = jnp.where(real, tables.h[seq[idx_e]], 0.0)
        jump_e = (jnp.tile(jnp.arange(n_e), num) == n_e - 1) & (idx_e < num - 1)
        sched = GridSchedule(idx_e, trim_e, h_e, jump_e, jnp.arange(num * n_e),
                             jnp.arange(num) * n_e + n_e - 1,
                             jnp.concatenate([idx[:1], idx]), None, tables.phi_half,
                             tables.q_half, tables.g_half, jumps, jnp.asarray(idle), jnp.asarray(True),
                             tables.phi_sub, tables.g_sub)
        means, covs, deltas, _, _, kappas = scan_events(
            vehicle, tables.trims.at(seq), tables.a0[seq], tables.d[seq], vel, sched, mean0,
            cov0, linearization == "sigma")
        keep = np.flatnonzero(real)
        means, covs = means[keep] + deltas[keep], unpack_sym(covs[keep], 6)
        kappa = jnp.concatenate([jnp.zeros((1, 5, 5, 5), mean0.dtype), kappas[keep]])
        if pad:  # the jumps followed the inert steps: the kept states are before them
            jump = jnp.zeros_like(jump)
    # The scans' states are after each step's jump; a maneuver's last grid time is its
    # left limit (as in :func:`propagate`), before the jump.
    means = means + jnp.where(jump[:, None], jumps[idx], 0.0)
    mean = jnp.concatenate([mean0[None], means])
    cov = jnp.concatenate([cov0[None], covs])
    starts = start_poses(vel, tables.h[seq] * n)
    reference = jnp.concatenate([jnp.zeros((1, 3), vel.dtype),
                                 compose(starts[idx], tables.arcs[trim_of, k])])
    nu_r = vel[jnp.concatenate([idx[:1], idx])]
    weights = 0.5 * (jnp.concatenate([jnp.zeros((1,), h.dtype), h])
                     + jnp.concatenate([h, jnp.zeros((1,), h.dtype)]))
    checks = [(jnp.all(tables.ok[seq]), RESULTS.too_few_squarings),
              (jnp.all(tables.usable[seq]), RESULTS.trim_infeasible)]
    if linearization == "reference":
        checks = checks + [moment_checks(mean, cov)[0]]
    else:
        checks = checks + list(moment_checks(mean, cov))
    return mean, cov, reference, nu_r, weights, kappa, result_code(*checks)


_BLOCK = 64  # sequences per block of the compiled loop, as in _risk._pass_rows


@functools.partial(jit, static_argnames=("estimator", "log_failure", "linearization",
                                         "nodes"))
def library_pass(vehicle, tables, velocities, seq, mean0, cov0, obstacles, *, estimator,
                 log_failure, linearization, nodes=None):
    """P_pass (or ``log(1 − P_pass)``) of sequences (N, M), NaN where invalid, each
    alone: on the grid of its step ends (``nodes=None``), or on ``nodes`` instants per
    maneuver placed by its encounters, maneuver by maneuver as :func:`tree_pass` does."""
    if nodes is None:
        def one(s):
            mean, cov, reference, nu_r, weights, kappa, result = sequence_moments(
                vehicle, tables, velocities, s, mean0, cov0, linearization)
            risk = risk_on_grid(mean, cov, reference, nu_r, weights, obstacles, estimator,
                                log_failure, about_mean=linearization != "reference",
                                kappa=kappa if linearization == "mean" else None)
            return jnp.where(result == RESULTS.successful, risk, jnp.nan)

        return _rows(one, seq)
    groups = group_obstacles(obstacles)
    dtype = mean0.dtype

    def placed(s):
        def maneuver(state, x):
            l, prev_l = x
            end, terms, start, finite, heading = _piece(
                vehicle, tables, velocities, groups, l, prev_l, *state,
                estimator=estimator, linearization=linearization, nodes=nodes)
            return end, (terms, start, finite, heading)

        state = (mean0, cov0, jnp.zeros((CORRECTION_SIZE,), dtype), jnp.zeros((3,), dtype))
        _, (path, start, finite, heading) = jax.lax.scan(
            maneuver, state, (s, jnp.concatenate([s[:1], s[:-1]])))
        return _combine(tables, path, jax.tree.map(lambda x: x[0], start),
                        jnp.all(finite), jnp.all(heading), s, groups, estimator=estimator,
                        log_failure=log_failure, linearization=linearization, nodes=nodes)

    return _rows(placed, seq)


def steps_per_maneuver(num_times, num_maneuvers) -> int:
    """``n = ⌈(num_times − 1)/M⌉``: at least ``num_times`` grid times in all."""
    return int(-(-(int(num_times) - 1) // int(num_maneuvers)))


def nodes_per_maneuver(num_times, num_maneuvers) -> int:
    """``⌈num_times/M⌉``, at least 3: at least ``num_times`` placed instants in all."""
    return max(3, int(-(-int(num_times) // int(num_maneuvers))))


# ---------------------------------------------------------------------------------------
# Sequences that share a beginning share its work.


class PrefixTree(NamedTuple):
    """The distinct prefixes of a set of sequences (N, M), level by level (host arrays;
    level ``k`` holds the prefixes of length ``k + 1``)."""

    parent: tuple   # per level, (U_k,): the prefix's own prefix, in level k − 1
    trim: tuple     # per level, (U_k,): its last trim
    index: tuple    # per level, (N,): each sequence's prefix of that length


def prefix_tree(seq, num_trims: int) -> PrefixTree:
    """:class:`PrefixTree` of concrete sequences ``seq`` (N, M) of trim indices."""
    seq = np.asarray(seq)
    size, depth = seq.shape
    parents, trims, index = [], [], []
    prev = np.zeros((size,), np.int64)  # level −1: the one empty prefix
    for k in range(depth):
        keys, inverse = np.unique(np.stack([prev, seq[:, k]], 1), axis=0, return_inverse=True)
        inverse = inverse.reshape(-1)
        parents.append(keys[:, 0])
        trims.append(keys[:, 1])
        index.append(inverse)
        prev = inverse
    return PrefixTree(tuple(parents), tuple(trims), tuple(index))


def _whole_blocks(count: int, block: int) -> int:
    """``count`` rounded up to a whole number of ``block``."""
    return -(-count // block) * block


def _padded(count: int) -> int:
    """The rows :func:`_rows` computes for ``count``: beyond one block, a whole number
    of blocks."""
    return count if count <= _BLOCK else _whole_blocks(count, _BLOCK)


def _rows(fn, *xs):
    """``vmap(fn)`` over the leading axis; beyond one block, in blocks of ``_BLOCK``
    (``lax.map``), the rows padded with copies of the last to a whole number of blocks
    (a remainder would be a second, separately compiled copy of the block's program)."""
    size = jax.tree.leaves(xs)[0].shape[0]
    if size <= _BLOCK:
        return jax.vmap(fn)(*xs)
    pad = _padded(size) - size
    if pad:
        xs = jax.tree.map(lambda x: jnp.concatenate([x, jnp.repeat(x[-1:], pad, 0)]), xs)
    return jax.tree.map(lambda y: y[:size],
                        jax.lax.map(lambda x: fn(*x), xs, batch_size=_BLOCK))


def maneuver_piece(vehicle, tables, velocities, trim, mean, cov, delta, pose,
                   linearization):
    """One maneuver of trim ``trim`` from the state at its start (after the transition
    jump): the moments after each of its ``n`` steps, ``(mean (n, 6), cov (n, 6, 6))``
    (the mean with its correction ``δ``), the reference poses (n, 3), and the state at
    its end ``(mean, cov, [δ, κ])`` before any jump, and the third central moments after
    each step on the risk states (n, 5, 5, 5) (None about the reference): the steps of
    :func:`sequence_moments` for one maneuver."""
    n = tables.arcs.shape[1]
    if linearization == "reference":
        def step(carry, _):
            m, c = carry
            m = mv(tables.phi[trim], m) + mv(tables.g[trim], tables.d[trim])
            c = congruence(tables.phi[trim], c) + tables.q[trim]
            return (m, c), (m, c)

        (m_end, c_end), (means, covs) = jax.lax.scan(step, (mean, cov), None, length=n)
        end = (m_end, c_end, delta)
        kappas = None
    else:
        zeros = jnp.zeros((n,), jnp.int32)
        sched = GridSchedule(zeros, jnp.full((n,), trim), jnp.full((n,), tables.h[trim]),
                             jnp.zeros((n,), bool), jnp.arange(n), jnp.asarray([n - 1]),
                             jnp.zeros((n + 1,), jnp.int32), None, tables.phi_half,
                             tables.q_half, tables.g_half, jnp.zeros((1, 6), mean.dtype),
                             jnp.asarray(tables.h.shape[0]), jnp.asarray(True),
                             tables.phi_sub, tables.g_sub)
        means, packed, deltas, corr_end, _, kappas = scan_events(
            vehicle, tables.trims.at(trim[None]), tables.a0[trim][None],
            tables.d[trim][None], velocities[trim][None], sched, mean, cov,
            linearization == "sigma", delta0=delta)
        covs = unpack_sym(packed, 6)
        end = (means[-1], covs[-1], corr_end)
        means = means + deltas
    reference = compose(pose, tables.arcs[trim])
    return means, covs, reference, end, kappas


#: Prefixes per call of the compiled program of one maneuver (:func:`_pieces`): every
#: level of a tree goes through it in blocks of this many, so that one program serves
#: all levels (and all libraries of a vehicle, grid and obstacle list).
PIECE_BLOCK = 32


def _piece(vehicle, tables, velocities, groups, l, prev_l, m, c, dl, pose, *, estimator,
           linearization, nodes):
    """One prefix: its parent's state (mean, cov, δ, end pose) continued by one maneuver
    of trim ``l`` after trim ``prev_l`` (``l`` itself at a plan's start: no jump).
    Returns the state at the end, the estimator's per-time terms, its start terms, and
    the validity flags (finite, heading).

    The terms are taken on the maneuver's ``n + 1`` step ends (its start, after the
    jump, then its steps; ``nodes=None``), or on ``nodes`` instants placed within the
    maneuver by its own encounters (:func:`._nodes.nodes_process` on its step ends as
    knots), then with their trapezoid weights: ``(terms, weights (nodes,))``."""
    est = ESTIMATORS[estimator]
    about_mean = linearization != "reference"
    jitter = jnp.finfo(m.dtype).eps ** 1.5
    m = m.at[:3].add(velocities[prev_l] - velocities[l])  # the jump (44) into it
    means, covs, reference, end, kappas = maneuver_piece(vehicle, tables, velocities, l, m,
                                                         c, dl, pose, linearization)
    means = jnp.concatenate([(m + dl[:6])[None], means])
    covs = jnp.concatenate([c[None], covs])
    reference = jnp.concatenate([pose[None], reference])
    nu_r = jnp.broadcast_to(velocities[l], reference.shape)
    k3 = ()  # the third cumulants of (p, ṗ), with the "mean" linearisation's moments
    if linearization == "mean":
        kappas = jnp.concatenate([risk_block(dl[6:].reshape(1, 6, 6, 6)), kappas])
        mp, pp, k3 = position_moments(means, covs, reference, nu_r, jitter, about_mean,
                                      kappas)
        k3 = (k3,)
    else:
        mp, pp = position_moments(means, covs, reference, nu_r, jitter, about_mean)
    finite = (jnp.all(jnp.isfinite(means))
              & jnp.all(jnp.isfinite(jnp.diagonal(covs, axis1=-2, axis2=-1))))
    heading = jnp.all(jnp.abs(means[:, 5]) < MAX_HEADING_ERROR)
    start = est.at_start(mp[:1], pp[:1], groups)
    if nodes is None:
        terms = est.per_time(mp, pp, groups, *k3)
    else:
        knots = tables.h[l] * jnp.arange(means.shape[0], dtype=m.dtype)
        if about_mean:  # one maneuver: the same from either side at every knot
            rate = jax.vmap(lambda e: local_drift(vehicle, tables.trims.at(l), velocities[l],
                                                  e))(means)
            accel = velocity_slope(means, rate, reference, nu_r)
            accel = jnp.stack([accel, accel], 1)
        else:
            accel = secant_slopes(knots, mp[:, 2:])
        mn, pn, weights, *k3 = nodes_process(knots, mp, pp, accel, groups, nodes, *k3)
        terms = (est.per_time(mn, pn, groups, *k3), weights)
    return (*end, reference[-1]), terms, start, finite, heading


@functools.partial(jit, static_argnames=("estimator", "linearization", "nodes"))
def _pieces(vehicle, tables, velocities, trim, prev_trim, state, obstacles, *, estimator,
            linearization, nodes=None):
    """A block of prefixes (:func:`_piece`), ``trim``, ``prev_trim`` (B,), ``state``
    (B, ...)."""
    groups = group_obstacles(obstacles)

    def node(l, prev_l, m, c, dl, pose):
        return _piece(vehicle, tables, velocities, groups, l, prev_l, m, c, dl, pose,
                      estimator=estimator, linearization=linearization, nodes=nodes)

    return jax.vmap(node)(trim, prev_trim, *state)


def _combine(tables, path, start, ok_finite, ok_heading, s, groups, *, estimator,
             log_failure, linearization, nodes):
    """One sequence ``s``'s P_pass (or ``log(1 − P_pass)``), NaN where invalid, from the
    per-time terms of its maneuvers: on the step ends (``nodes=None``; (M, n + 1, ...),
    a maneuver's start left out after the first, being its predecessor's end as its left
    limit), or on each maneuver's placed instants ((terms, weights), (M, nodes, ...):
    every maneuver's own, both limits kept at a maneuver end, each with its side's
    trapezoid weight)."""
    est = ESTIMATORS[estimator]
    dtype = tables.h.dtype
    if nodes is None:
        n = tables.arcs.shape[1]
        terms = jax.tree.map(lambda x: jnp.concatenate([x[0], x[1:, 1:].reshape(
            (-1,) + x.shape[2:])]), path)
        steps = jnp.repeat(tables.h[s], n)
        weights = 0.5 * (jnp.concatenate([jnp.zeros((1,), dtype), steps])
                         + jnp.concatenate([steps, jnp.zeros((1,), dtype)]))
    else:
        terms, weights = jax.tree.map(lambda x: x.reshape((-1,) + x.shape[2:]), path)
    checks = [(jnp.all(tables.ok[s]), RESULTS.too_few_squarings),
              (jnp.all(tables.usable[s]), RESULTS.trim_infeasible),
              (ok_finite, RESULTS.nonfinite)]
    if linearization != "reference":
        checks.append((ok_heading, RESULTS.heading_out_of_range))
    risk = est.per_path(terms, start, weights, groups, log_failure)
    return jnp.where(result_code(*checks) == RESULTS.successful, risk, jnp.nan)


@functools.partial(jit, static_argnames=("estimator", "log_failure", "linearization",
                                         "nodes"))
def _paths(tables, terms, start, finite, heading, seq, index, obstacles, *, estimator,
           log_failure, linearization, nodes=None):
    """Each sequence's P_pass (or ``log(1 − P_pass)``) from its prefixes' per-time terms
    (per level, (U_k, ...); ``index`` (N, M) its prefix in each level), NaN where
    invalid (:func:`_combine`)."""
    groups = group_obstacles(obstacles)

    def one(s, where):
        path = jax.tree.map(lambda *xs: jnp.stack(xs),
                            *[jax.tree.map(lambda x: x[where[k]], lv)
                              for k, lv in enumerate(terms)])
        ok_finite = jnp.all(jnp.stack([f[where[k]] for k, f in enumerate(finite)]))
        ok_heading = jnp.all(jnp.stack([h[where[k]] for k, h in enumerate(heading)]))
        return _combine(tables, path, jax.tree.map(lambda x: x[where[0]], start),
                        ok_finite, ok_heading, s, groups, estimator=estimator,
                        log_failure=log_failure, linearization=linearization, nodes=nodes)

    return _rows(one, seq, index)


def score_sequences(vehicle, tables, velocities, seq, mean0, cov0, obstacles, **kw):
    """P_pass of concrete sequences ``seq`` (N, M) by :func:`tree_pass` where sharing
    their prefixes saves work, else by :func:`library_pass` (each alone): the tree's
    maneuvers, padded to whole blocks of :data:`PIECE_BLOCK`, against ``M·N`` padded
    to whole blocks of ``_BLOCK`` (a prefix and a sequence's maneuver cost about the
    same). Small batches that share little (a few sampled sequences) go alone."""
    seq = np.asarray(seq)
    size, depth = seq.shape
    tree = prefix_tree(seq, velocities.shape[0])
    shared = sum(_whole_blocks(p.shape[0], PIECE_BLOCK) for p in tree.parent)
    alone = depth * _padded(size)
    if shared < alone:
        return tree_pass(vehicle, tables, velocities, seq, mean0, cov0, obstacles, tree=tree,
                         **kw)
    return library_pass(vehicle, tables, velocities, jnp.asarray(seq), mean0, cov0,
                        obstacles, **kw)


def tree_pass(vehicle, tables, velocities, seq, mean0, cov0, obstacles, *, estimator,
              log_failure, linearization, nodes=None, tree=None):
    """P_pass (or ``log(1 − P_pass)``) of concrete sequences ``seq`` (N, M), NaN where
    invalid, with the work per time done once per distinct prefix: the moments, the
    position process and the estimator's per-time terms
    (:meth:`._estimators.Estimator.per_time`) of maneuver ``k`` depend only on the first
    ``k`` trims. For all ``L^M`` sequences that is ``L + L² + … + L^M`` maneuvers
    instead of ``M·L^M``. The tree's levels go through one compiled program of a
    maneuver, :data:`PIECE_BLOCK` prefixes at a time (:func:`_pieces`); each sequence
    then gathers its prefixes' terms, and the estimator combines them along it
    (:meth:`._estimators.Estimator.per_path`, :func:`_paths`).

    Equal to :func:`library_pass` to rounding."""
    seq = np.asarray(seq)
    size = seq.shape[0]
    tree = prefix_tree(seq, velocities.shape[0]) if tree is None else tree
    kw = dict(estimator=estimator, linearization=linearization, nodes=nodes)
    dtype = mean0.dtype
    # The parents' states are gathered on the host (one program then serves every
    # level: its inputs are one block's, whatever the level's size).
    # (Under a trace, e.g. a derivative with respect to the obstacles, with jax.numpy.)
    xp = np if _checks.is_concrete(mean0, cov0, *jax.tree.leaves((vehicle, obstacles))) \
        else jnp
    state = tuple(xp.asarray(x)[None] for x in (mean0, cov0,
                                                 jnp.zeros((CORRECTION_SIZE,), dtype),
                                                 jnp.zeros((3,), dtype)))
    terms, starts, finite, heading = [], None, [], []
    for k, (parent, trim) in enumerate(zip(tree.parent, tree.trim)):
        prev = trim if k == 0 else tree.trim[k - 1][parent]
        count = parent.shape[0]
        take = np.minimum(np.arange(_whole_blocks(count, PIECE_BLOCK)), count - 1)
        outs = []
        for lo in range(0, take.shape[0], PIECE_BLOCK):
            rows = take[lo:lo + PIECE_BLOCK]
            outs.append(_pieces(vehicle, tables, velocities, trim[rows], prev[rows],
                                tuple(x[parent[rows]] for x in state), obstacles, **kw))
        # Each level's terms padded to a size that depends only on N, M and L, so that
        # chunks of one size share the program of the paths.
        bound = min(size, velocities.shape[0] ** (k + 1))
        take = np.minimum(np.arange(bound), count - 1)
        out = jax.tree.map(lambda *xs: xp.concatenate([xp.asarray(x) for x in xs])[take],
                           *outs)
        state = out[0]
        terms.append(out[1])
        finite.append(out[3])
        heading.append(out[4])
        if k == 0:
            starts = out[2]
    return _paths(tables, terms, starts, finite, heading, jnp.asarray(seq),
                  jnp.asarray(np.stack(tree.index, -1)), obstacles, log_failure=log_failure,
                  **kw)
