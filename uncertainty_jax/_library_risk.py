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

The risk grid is the ``M·n + 1`` step ends; the time integral is the trapezoid rule on
it (uneven where the trims' durations differ). With equal durations it is the grid of
:func:`pass_probability` (which then also steps the same times, up to the zero-length
steps it inserts at maneuver ends).
"""

from __future__ import annotations

import functools
from typing import NamedTuple

import jax
import jax.numpy as jnp

from ._dynamics import error_dynamics, hurwitz
from ._extended import GridSchedule, moment_checks, scan_events
from ._jit import jit
from ._linalg import congruence, mv, unpack_sym
from ._moments import RESULTS, result_code
from ._plan import arc, compose, start_poses
from ._risk import risk_on_grid
from ._transition import transition


class StepTables(NamedTuple):
    """Per-trim tables for ``n`` equal steps per maneuver (leading axis: the L trims)."""

    trims: object          # :class:`._dynamics.Trim`, the trims' closed loop
    a0: jax.Array          # (L, 6, 6)
    d: jax.Array           # (L, 6)
    h: jax.Array           # (L,) step length T_l / n
    phi: jax.Array         # (L + 1, 6, 6) Φ_h, and the idle row (I)
    g: jax.Array           # (L + 1, 6, 6) ∫₀^h e^{A₀s} ds (0 for idle)
    q: jax.Array           # (L + 1, 6, 6) Q_h (0 for idle)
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
    phi, g, q, ok = transition(a0, None, w, h, squarings, integral=True)
    eye = jnp.eye(6, dtype=a0.dtype)[None]
    zero = jnp.zeros_like(eye)
    k = jnp.arange(1, steps + 1, dtype=h.dtype)
    arcs = arc(velocities[:, None, :], h[:, None] * k)
    usable = trims.ok & (hurwitz(a0) if checks_trims else jnp.ones_like(trims.ok))
    return StepTables(trims, a0, d, h, jnp.concatenate([phi, eye]),
                      jnp.concatenate([g, zero]), jnp.concatenate([q, zero]), arcs,
                      jnp.broadcast_to(ok, h.shape), usable)


def sequence_moments(vehicle, tables, velocities, seq, mean0, cov0, linearization):
    """One sequence ``seq`` (M,) of trim indices: the moments at the ``M·n + 1`` step
    ends, ``(mean, cov, reference, nu_r, weights, result)``, with the reference velocity
    at each time (left limits at boundaries) and the trapezoid weights."""
    num, n = seq.shape[0], tables.arcs.shape[1]
    vel = velocities[seq]
    idx = jnp.repeat(jnp.arange(num), n)              # maneuver of each step
    k = jnp.tile(jnp.arange(n), num)                  # step within its maneuver
    trim_of = seq[idx]
    h = tables.h[trim_of]
    jumps = jnp.concatenate([vel[1:] - vel[:-1], jnp.zeros((1, 3), vel.dtype)])
    jumps = jnp.concatenate([jumps, jnp.zeros_like(jumps)], axis=-1)
    jump = (k == n - 1) & (idx < num - 1)
    events = num * n
    if linearization == "reference":
        def step(carry, x):
            m, cov = carry
            f, jmp, j = x
            m = mv(tables.phi[f], m) + mv(tables.g[f], tables.d[f]) - jnp.where(
                jmp, jumps[j], 0.0)
            cov = congruence(tables.phi[f], cov) + tables.q[f]
            return (m, cov), (m, cov)

        _, (means, covs) = jax.lax.scan(step, (mean0, cov0), (trim_of, jump, idx))
    else:
        sched = GridSchedule(idx, trim_of, h, jump, jnp.arange(events),
                             jnp.arange(num) * n + n - 1, jnp.concatenate([idx[:1], idx]),
                             None, tables.phi, tables.q, tables.g, jumps,
                             jnp.asarray(tables.h.shape[0]), jnp.asarray(True))
        means, covs, deltas = scan_events(vehicle, tables.trims.at(seq), tables.a0[seq],
                                          tables.d[seq], vel, sched, mean0, cov0,
                                          linearization == "sigma")
        means, covs = means + deltas, unpack_sym(covs, 6)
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
    return mean, cov, reference, nu_r, weights, result_code(*checks)


_BLOCK = 64  # sequences per block of the compiled loop, as in _risk._pass_rows


@functools.partial(jit, static_argnames=("estimator", "log_failure", "linearization"))
def library_pass(vehicle, tables, velocities, seq, mean0, cov0, obstacles, *, estimator,
                 log_failure, linearization):
    """P_pass (or ``log(1 − P_pass)``) of sequences (N, M), NaN where invalid."""
    def one(s):
        mean, cov, reference, nu_r, weights, result = sequence_moments(
            vehicle, tables, velocities, s, mean0, cov0, linearization)
        risk = risk_on_grid(mean, cov, reference, nu_r, weights, obstacles, estimator,
                            log_failure, about_mean=linearization != "reference")
        return jnp.where(result == RESULTS.successful, risk, jnp.nan)

    size = seq.shape[0]
    if size <= _BLOCK:
        return jax.vmap(one)(seq)
    pad = -size % _BLOCK
    rows = jnp.concatenate([seq, jnp.repeat(seq[-1:], pad, 0)]) if pad else seq
    return jax.lax.map(one, rows, batch_size=_BLOCK)[:size]


def steps_per_maneuver(num_times, num_maneuvers) -> int:
    """``n = ⌈(num_times − 1)/M⌉``: at least ``num_times`` grid times in all."""
    return int(-(-(int(num_times) - 1) // int(num_maneuvers)))
