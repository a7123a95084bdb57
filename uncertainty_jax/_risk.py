"""Probability that the path touches no obstacle over the whole plan.

The linearised model makes the vehicle's global position a Gaussian process
``p(t) = r(t) + J(ψ_r) e_xy(t)`` (23), and, because the position rows of (25) carry no
noise, it is mean-square differentiable with ``ṗ = J(ψ_r) R(ψ_e)(ν_r + ν_e)_xy`` (2),
linearised about the reference,

    ṗ ≈ J(ψ_r) [ν_r + ν_e + ψ_e (−v_r, u_r)]_xy                       (from (2), (29))

or about the mean error (``linearization="mean"``, with the moments of ``_extended``),
so at each time ``(p, ṗ)`` is jointly Gaussian, with mean and covariance linear in the
moments ``ē₀, Σ₀``.

Estimators (``estimator=``):

- ``"rice"`` (default): Rice's formula for the expected number of crossings of an edge
  (S. O. Rice, *Mathematical analysis of random noise*, Bell Syst. Tech. J. 23-24,
  1944-45; H. Cramér & M. R. Leadbetter, *Stationary and Related Stochastic Processes*,
  1967, ch. 10, for the non-stationary form), counted within the edge's span and in
  one direction only:

      ν = Σ_edges ∫ f_{s(t)}(0) E[(κ ṡ)⁺ 1{τ(t) ∈ [0, L]} | s(t) = 0] dt

  with ``s`` the signed distance to the edge's line, ``τ`` the position along it, and
  ``κ`` the counted direction. For a polygon: into it. An obstacle met in one place is
  crossed at most once per path (a path that crosses comes back the other way), so
  ``P_fail = ν`` there — Rice's upper bound ``P(N >= 1) <= E[N]``, attained — continued
  smoothly past ``ν = 0.9``. Obstacles are taken as independent:
  ``P_pass = P(start outside) · Π_obstacles (1 − ν_o)``.

  A wall is touched from either side, and a path can reach its far side around an end
  without touching it (a short wall inside a turn), or touch it, come back and touch it
  again (a long wall alongside). So for a wall ``ν`` counts *first* touches, from a
  balance of the untouched paths on each side of its line, ``U±`` (``U± = P(s ≷ 0)``
  at the start, :func:`_segment_first_crossings`): per time, the Rice intensities of the
  crossings of the line through the wall (touches) and around it (changes of side), in
  each direction, times the untouched share ``U±/P(s ≷ 0)`` of the side they leave.
- ``"poisson"``: the classical out-crossing approximation of structural reliability
  (O. Ditlevsen & H. O. Madsen, *Structural Reliability Methods*, 1996, ch. 15): the
  counted crossings form a Poisson stream, ``P_pass = P(start outside) · exp(−Σ ν)``.
  Better when a path has many independent chances (a long wall close alongside); it
  overstates ``P_pass`` by about ``ν²/2`` for a single encounter.
- ``"marginal"``: ``1 − max_t P(p(t) ∈ region)``, the worst instant alone. An upper
  bound on ``P_pass`` for polygons; it ignores that the path has many instants.
- ``"union"``: ``1 − Σ_t P(p(t) ∈ region)`` over the time grid (Boole), a lower bound
  that degrades as the grid is refined, since neighbouring instants are almost the same
  event.

The crossing estimators are capped by the worst instant, computed with the cheap exit
bound ``P(p ∉ polygon) <= Σ_k P(beyond edge k)``: that is what brings a mean path straight
through an obstacle (where ``ν → 1`` carries no gradient) to ``P ≈ 0``, with a gradient
that points out. ``benchmarks/pass_accuracy.py`` measures all four against Monte Carlo
of the linearised model; the table is in ``benchmarks/README.md``.

**Regions for the per-time estimators.** A polygon's region is the polygon. A segment
has no area; its region is the square behind it (side = its length) as seen from the
paths' side, and it caps the crossing estimate only where the mean path itself has hit
the wall.
"""

from __future__ import annotations

import functools
import math

import jax
import jax.numpy as jnp
import numpy as np
from jax.scipy.special import log_ndtr

from . import _checks
from ._linalg import mm, mt, mv
from ._special import leggauss01, log1mexp, log_h, log_ndtr_diff, ndtr, ndtri_clipped
from ._extended import check_linearization, grid_moments
from ._nonlinear import local_velocity
from ._obstacles import Segment, check_obstacles, edges
from ._plan import Plan
from ._propagate import _flat_inputs, _host_squarings, _propagate_one
from ._transition import DEFAULT_SQUARINGS
from ._vehicle import Vehicle

ESTIMATORS = ("rice", "poisson", "marginal", "union")
_TAU_NODES = 4     # Gauss-Legendre nodes over the edge span (in probability space)
_CHORD_NODES = 12  # Gauss-Legendre nodes per piece of a region's whitened extent
_CLIP = 36.0       # standard deviations at which far tails are clipped
_TWO_PI = 2.0 * math.pi
_RESOLVED = 1e-6   # below this P(outside), the per-time estimators use the exit bound


def _position_moments(mean, cov, reference, nu_r, jitter, about_mean=False):
    """Mean (K, 4) and covariance (K, 4, 4) of ``(p, ṗ)`` in the global frame.

    The position ``p = r + J(ψ_r) e_xy`` is linear in the local error. The velocity
    ``ṗ = J(ψ_r) R(ψ_e)(ν_r + ν_e)_xy`` is linearised: about the reference, ``e₀ = 0``
    (the paper's model, ``ṗ ≈ J(ψ_r)[ν_r + ν_e + ψ_e (−v_r, u_r)]_xy``), or, with
    ``about_mean``, about the mean error (the extended propagation).
    """
    c, s = jnp.cos(reference[:, 2]), jnp.sin(reference[:, 2])
    rot = jnp.stack([jnp.stack([c, -s], -1), jnp.stack([s, c], -1)], -2)  # (K, 2, 2)
    zero = jnp.zeros_like(c)
    one = jnp.ones_like(c)
    u_r, v_r = nu_r[:, 0], nu_r[:, 1]
    # Local selectors: position = e[3:5]; velocity = ν_e[:2] + ψ_e (−v_r, u_r).
    sel_p = jnp.stack([jnp.stack([zero, zero, zero, one, zero, zero], -1),
                       jnp.stack([zero, zero, zero, zero, one, zero], -1)], -2)
    if about_mean:
        vel = jax.vmap(local_velocity)(nu_r, mean)
        sel_v = jax.vmap(jax.jacfwd(local_velocity, argnums=1))(nu_r, mean)
    else:
        vel = nu_r[:, :2]
        sel_v = jnp.stack([jnp.stack([one, zero, zero, zero, zero, -v_r], -1),
                           jnp.stack([zero, one, zero, zero, zero, u_r], -1)], -2)
    # Products as fused broadcast-reduces (``_linalg``): a batched ``@`` of these tiny
    # matrices is one library call per matrix on XLA's CPU backend.
    h = jnp.concatenate([mm(rot, sel_p), mm(rot, sel_v)], axis=-2)  # (K, 4, 6)
    if about_mean:
        m = jnp.concatenate([reference[:, :2] + mv(h[:, :2], mean), mv(rot, vel)], -1)
    else:
        m = jnp.concatenate([reference[:, :2], mv(rot, vel)], -1) + mv(h, mean)
    p = mm(mm(h, cov), mt(h))
    p = 0.5 * (p + jnp.swapaxes(p, -1, -2)) + jitter * jnp.eye(4, dtype=p.dtype)
    return m, p


def _log_crossing_rate(m, p, a, u, n, length, kappa):
    """log of the Rice intensity of crossings of one edge, per time: (K,).

    ``m`` (K, 4), ``p`` (K, 4, 4): moments of ``(p, ṗ)``; the edge: start ``a`` (2,),
    direction ``u`` and normal ``n`` ((2,) or per time (K, 2)), ``length``; ``kappa``
    (K,) = ±1, the counted sign of ``ṡ = n·ṗ``; or (K, D), several directions at once,
    sharing the conditioning and the nodes, for a result (K, D).
    """
    u, n = jnp.broadcast_to(u, m[:, :2].shape), jnp.broadcast_to(n, m[:, :2].shape)
    zeros = jnp.zeros_like(n)
    rows = jnp.stack([jnp.concatenate([n, zeros], -1), jnp.concatenate([u, zeros], -1),
                      jnp.concatenate([zeros, n], -1)], -2)  # (K, 3, 4): s, τ, ṡ
    offset = jnp.stack([jnp.sum(n * a, -1), jnp.sum(u * a, -1), jnp.zeros_like(n[:, 0])], -1)
    mu = mv(rows, m) - offset
    c = mm(mm(rows, p), mt(rows))  # (K, 3, 3)
    vs = c[:, 0, 0]
    log_density = -0.5 * mu[:, 0] ** 2 / vs - 0.5 * jnp.log(_TWO_PI * vs)
    # Condition (τ, ṡ) on s = 0.
    gain = c[:, 1:, 0] / vs[:, None]
    m2 = mu[:, 1:] - gain * mu[:, :1]
    c2 = c[:, 1:, 1:] - gain[:, :, None] * c[:, None, 0, 1:]
    tiny = jnp.finfo(m.dtype).tiny
    vt = jnp.maximum(c2[:, 0, 0], tiny)
    st = jnp.sqrt(vt)
    lo_z, hi_z = -m2[:, 0] / st, (length - m2[:, 0]) / st
    log_mass = log_ndtr_diff(lo_z, hi_z)
    # Nodes spread by probability over the part of the span the point can reach.
    flip = lo_z + hi_z > 0
    lo, hi = jnp.where(flip, -hi_z, lo_z), jnp.where(flip, -lo_z, hi_z)
    lo, hi = jnp.clip(lo, -_CLIP, _CLIP), jnp.clip(hi, -_CLIP, _CLIP)
    x, w = leggauss01(_TAU_NODES, m.dtype)
    plo, phi = ndtr(lo), ndtr(hi)
    zeta = ndtri_clipped(plo[:, None] + (phi - plo)[:, None] * x)
    zeta = jnp.where(flip[:, None], -zeta, zeta)
    # ṡ | (s = 0, τ): Gaussian, linear in ζ = (τ − m_τ)/σ_τ.
    md = m2[:, 1:] + (c2[:, 0, 1] / st)[:, None] * zeta
    vd = jnp.maximum(c2[:, 1, 1] - c2[:, 0, 1] ** 2 / vt, tiny)
    sd = jnp.sqrt(vd)[:, None]
    if kappa.ndim == 2:
        md, sd = md[:, None, :], sd[:, None, :]
        log_density, log_mass = log_density[:, None], log_mass[:, None]
    log_e = jnp.log(sd) + log_h(kappa[..., None] * md / sd)
    log_avg = jax.scipy.special.logsumexp(log_e + jnp.log(w), axis=-1)
    return log_density + log_mass + log_avg


def _region_probability(m, p, vertices):
    """P(p ∈ convex polygon) for p ~ N(m, P), and log P(p ∉ polygon): (K,) each.
    ``vertices`` (K, V, 2), CCW.

    Exact up to quadrature: in whitened coordinates ``z = L⁻¹(p − m)`` the polygon is
    still convex and CCW, its vertical chords are Φ-differences, and the integral over
    ``z₁`` is split at the vertices so that each piece is smooth (Gauss-Legendre).
    """
    l11 = jnp.sqrt(p[:, 0, 0])
    l21 = p[:, 1, 0] / l11
    l22 = jnp.sqrt(jnp.maximum(p[:, 1, 1] - l21**2, jnp.finfo(m.dtype).tiny))
    d = vertices - m[:, None, :]
    z1 = d[..., 0] / l11[:, None]
    z2 = (d[..., 1] - l21[:, None] * z1) / l22[:, None]
    e1 = jnp.roll(z1, -1, axis=-1) - z1
    e2 = jnp.roll(z2, -1, axis=-1) - z2
    # Integrate over u = Φ(z₁), split at the vertices: exact for a constant chord.
    brk = ndtr(jnp.sort(z1, axis=-1))
    x, w = leggauss01(_CHORD_NODES, m.dtype)
    width = brk[:, 1:] - brk[:, :-1]  # (K, V-1)
    t = ndtri_clipped(brk[:, :-1, None] + width[..., None] * x)  # (K, V-1, n) nodes in z₁
    # Edge k, CCW: inside is cross(e, z − v) >= 0, i.e. e1 (z₂ − v₂) >= e2 (z₁ − v₁).
    scale = jnp.maximum(jnp.abs(e1), jnp.abs(e2))
    steep = jnp.abs(e1) <= 1e-9 * scale  # vertical in z: bounds z₁ only (in the extent)
    safe = jnp.where(steep, 1.0, e1)
    line = z2[:, None, None, :] + (e2 / safe)[:, None, None, :] * (
        t[..., None] - z1[:, None, None, :])
    big = jnp.asarray(1e30, m.dtype)
    is_lower = ((e1 > 0) & ~steep)[:, None, None, :]
    is_upper = ((e1 < 0) & ~steep)[:, None, None, :]
    lower = jnp.max(jnp.where(is_lower, line, -big), axis=-1)
    upper = jnp.min(jnp.where(is_upper, line, big), axis=-1)
    chord = jnp.maximum(ndtr(upper) - ndtr(lower), 0.0)
    q = jnp.minimum(jnp.sum(width * jnp.sum(w * chord, axis=-1), axis=-1), 1.0)
    # log P(outside). Where the quadrature resolves it, log(1 − q); deep inside, the
    # exit bound (tight there), so that the gradient still points out of the region.
    resolved = q < 1.0 - _RESOLVED
    log_out = jnp.where(resolved, jnp.log1p(-jnp.where(resolved, q, 0.0)),
                        _log_exit_bound(m, p, vertices))
    return q, jnp.minimum(log_out, 0.0)


def _log_exit_bound(m, p, vertices):
    """log Σₖ P(p beyond edge k's line) >= log P(p ∉ polygon): an upper bound (Boole),
    tight deep inside. Cheap: one ``log Φ`` per edge. (K,)"""
    edge = jnp.roll(vertices, -1, axis=-2) - vertices
    normal = jnp.stack([edge[..., 1], -edge[..., 0]], -1)  # outward for CCW
    normal = normal / jnp.linalg.norm(normal, axis=-1, keepdims=True)
    sigma = jnp.sqrt(jnp.sum(mv(p[:, None], normal) * normal, -1))
    depth = jnp.sum(normal * (vertices - m[:, None, :]), -1) / sigma
    return jax.scipy.special.logsumexp(log_ndtr(-depth), axis=-1)


_FREE, _PENDING, _LOCKED = 0, 1, 2


def _segment_side(m, p, a, u, n, length):
    """The side of a segment that crossings are counted *away* from (+1: the normal's
    side), and where the mean path has hit it; per time, not differentiated.

    A state machine along the mean path ``μ_s`` (signed distance to the line):

    - free: the side is the mean's side;
    - when the mean crosses the line outside the span (around an end), the old side is
      kept until the mean is clearly (3σ) on the new side, so that the paths sweeping
      past the end are counted in the sweep's direction (pending);
    - when it crosses inside the span the mean path hits the segment: the old side is
      kept, and the segment's region counts for the worst-instant cap (locked), until
      the mean comes back.
    """
    rel = m[:, :2] - a
    s = jnp.sum(rel * n, -1)
    tau = jnp.sum(rel * u, -1)
    sigma = jnp.sqrt(jnp.sum(mv(p[:, :2, :2], n) * n, -1))
    clear = jnp.abs(s) >= 3.0 * sigma
    sign = jnp.where(s >= 0, 1.0, -1.0)
    outside = (tau < 0) | (tau > length)

    def step(carry, x):
        side, mode, prev = carry
        sign_k, clear_k, outside_k = x
        crossed = sign_k != prev
        away = crossed & (sign_k != side)
        back = sign_k == side
        new_mode = jnp.where(away, jnp.where(outside_k, _PENDING, _LOCKED), mode)
        new_mode = jnp.where((mode != _FREE) & back, _FREE, new_mode)
        settle = (new_mode == _PENDING) & clear_k & (sign_k != side)
        new_mode = jnp.where(settle, _FREE, new_mode)
        new_side = jnp.where(new_mode == _FREE, sign_k, side)
        return (new_side, new_mode, sign_k), (new_side, new_mode)

    init = (sign[0], jnp.asarray(_FREE), sign[0])
    _, (side, mode) = jax.lax.scan(step, init, (sign, clear, outside))
    return jax.lax.stop_gradient(side.astype(m.dtype)), mode


def _segment_first_crossings(m, p, a, u, n, length, weights):
    """log of the per-time rate of first touches of a wall, by a balance of the paths
    that have touched nothing on either side of its line (per time, (K,)).

    ``U±`` (untouched, on the ± side) change by the crossings of the line: through the
    wall (a touch: removed) or around its ends (a change of side). Of the paths that
    cross at a time, the untouched share is taken as ``U±/S±`` with ``S± = P(s ≷ 0)``
    (mixing within a side). Returns ``log(first touches_k / w_k)``.
    """
    k = m.shape[0]
    dtype = m.dtype
    reach = 1e6 * (length + 1.0)
    # The wall, and the line before and after it; both directions at once.
    starts = jnp.stack([a, a - reach * u, a + length * u])
    lengths = jnp.stack([length, reach, reach])
    kappas = jnp.broadcast_to(jnp.asarray([1.0, -1.0], dtype), (3, k, 2))
    rates = _edge_rates(m, p, starts, jnp.broadcast_to(u, (3, k, 2)),
                        jnp.broadcast_to(n, (3, k, 2)), lengths, kappas)  # (3, K, 2)
    rates = jnp.moveaxis(rates, -1, 1).reshape(6, k)  # span ±, before ±, after ±
    h = jnp.exp(rates + jnp.log(weights))
    span_up, span_down = h[0], h[1]        # − → + and + → − through the wall
    out_up, out_down = h[2] + h[4], h[3] + h[5]
    s_mean = jnp.sum((m[:, :2] - a) * n, -1)
    sigma = jnp.sqrt(jnp.sum(mv(p[:, :2, :2], n) * n, -1))
    s_plus, s_minus = ndtr(s_mean / sigma), ndtr(-s_mean / sigma)
    tiny = jnp.finfo(dtype).tiny

    def share(untouched, side):
        # U/S, 1 where the side is (all but) empty. The double where, and a threshold
        # whose square is still a normal number, keep the derivative −U/S² finite.
        empty = side < 1e3 * jnp.sqrt(tiny)
        return jnp.where(empty, 1.0, jnp.clip(untouched / jnp.where(empty, 1.0, side),
                                              0.0, 1.0))

    def step(carry, x):
        u_plus, u_minus = carry
        sp, sm, up, dn, oup, odn = x
        r_plus, r_minus = share(u_plus, sp), share(u_minus, sm)
        u_plus = jnp.maximum(u_plus - r_plus * (dn + odn) + r_minus * oup, 0.0)
        u_minus = jnp.maximum(u_minus - r_minus * (up + oup) + r_plus * odn, 0.0)
        return (u_plus, u_minus), (r_plus, r_minus)

    init = (s_plus[0], s_minus[0])
    _, (r_plus, r_minus) = jax.lax.scan(step, init, (s_plus, s_minus, span_up, span_down,
                                                     out_up, out_down))
    # In log space, so that a far wall's tiny rates stay exact (log_failure).
    log_r_plus = jnp.log(jnp.maximum(r_plus, tiny))
    log_r_minus = jnp.log(jnp.maximum(r_minus, tiny))
    return jnp.logaddexp(log_r_plus + rates[1], log_r_minus + rates[0])


def _edge_rates(m, p, a, u, n, length, kappa):
    """:func:`_log_crossing_rate` of several edges (leading axis), as one vmapped
    program: (E, K)."""
    return jax.vmap(_log_crossing_rate, in_axes=(None, None, 0, 0, 0, 0, 0))(
        m, p, a, u, n, length, kappa)


def _risk_one(mean, cov, reference, nu_r, weights, obstacles, estimator, log_failure,
              about_mean=False):
    dtype = mean.dtype
    jitter = jnp.finfo(dtype).eps ** 1.5
    m, p = _position_moments(mean, cov, reference, nu_r, jitter, about_mean)
    m_pos, p_pos = m[:, :2], p[:, :2, :2]
    per_time = estimator in ("marginal", "union")
    log_rates, region, capping, start = [], [], [], []
    for ob in obstacles:
        a, u, n, length = edges(ob)
        if isinstance(ob, Segment):
            a, u, n, length = a[0], u[0], n[0], length[0]
            side, mode = _segment_side(m, p, a, u, n, length)
            # The square behind the wall, as seen from the side ``side``.
            back = -side[:, None] * length * n
            end = a + length * u
            corners = [jnp.broadcast_to(a, back.shape), a + back, end + back,
                       jnp.broadcast_to(end, back.shape)]
            plus = jnp.stack(corners, -2)
            minus = jnp.stack([corners[0], corners[3], corners[2], corners[1]], -2)
            verts = jnp.where((side > 0)[:, None, None], plus, minus)  # CCW either way
            if per_time:
                region.append(_region_probability(m_pos, p_pos, verts))
                continue
            # First touches, from the balance of untouched paths on either side.
            log_rates.append([_segment_first_crossings(m, p, a, u, n, length, weights)])
            # Only where the mean path has hit the wall is being behind it a sure failure.
            capping.append(jnp.where(mode == _LOCKED,
                                     _log_exit_bound(m_pos, p_pos, verts), 0.0))
        else:
            verts = jnp.broadcast_to(ob.vertices, (m.shape[0],) + ob.vertices.shape)
            if per_time:
                region.append(_region_probability(m_pos, p_pos, verts))
                continue
            inward = -jnp.ones(m.shape[0], dtype)
            e = a.shape[0]
            log_rates.append(list(_edge_rates(
                m, p, a, jnp.broadcast_to(u[:, None], (e,) + m[:, :2].shape),
                jnp.broadcast_to(n[:, None], (e,) + m[:, :2].shape), length,
                jnp.broadcast_to(inward, (e,) + inward.shape))))
            capping.append(_log_exit_bound(m_pos, p_pos, verts))
            start.append(_region_probability(m_pos[:1], p_pos[:1], verts[:1]))
    if per_time:
        q_t, log_out = _combine_regions(region)
        if estimator == "union":
            fail = jnp.minimum(jnp.sum(q_t), 1.0)
            return _safe_log(fail) if log_failure else 1.0 - fail
        log_marginal = jnp.min(log_out)
        return log1mexp(log_marginal) if log_failure else jnp.exp(log_marginal)
    # The worst instant bounds P_pass from above: P(outside all) <= P(outside each).
    log_cap = jnp.minimum(jnp.min(jnp.stack(capping)), 0.0)
    log_w = jnp.log(weights)
    log_nu = jnp.stack([jax.scipy.special.logsumexp(jnp.stack(r) + log_w)
                        for r in log_rates])  # per obstacle
    nu = jnp.exp(log_nu)
    if estimator == "poisson":
        log_pass = -jnp.sum(nu)
    else:
        log_pass = jnp.sum(_log_exclusive(nu))
    q0 = jnp.zeros((), dtype)
    if start:  # P(start outside every polygon)
        q0, log_start = _combine_regions(start)
        q0, log_start = q0[0], log_start[0]
        log_pass = log_pass + log_start
    # The worst instant is an upper bound on P_pass: cap with it (this is what brings a
    # mean path straight through an obstacle to P ≈ 0, with a gradient pointing out).
    log_pass = jnp.minimum(log_pass, log_cap)
    if not log_failure:
        return jnp.exp(log_pass)
    # log(1 − P): from log P where it is not tiny, else from ν and q₀ directly.
    tiny = log_pass > -1e-8
    direct = jnp.logaddexp(jax.scipy.special.logsumexp(log_nu), _safe_log(q0))
    return jnp.where(tiny, direct, log1mexp(jnp.minimum(log_pass, -1e-8)))


def _combine_regions(region):
    """Per time: P(p(t) in some region) (regions are taken as disjoint), and
    log P(p(t) in none), from the exit bounds where that is below resolution."""
    q_t = jnp.minimum(sum(q for q, _ in region), 1.0)
    resolved = q_t < 1.0 - _RESOLVED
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


def _grid_inputs(velocities, durations, num_times):
    """For one plan on ``linspace(0, T, num_times)``: the times, the reference velocity
    at each (left limit on boundaries, as in :func:`propagate`) and the trapezoid
    weights."""
    total = jnp.sum(durations)
    times = jnp.linspace(0.0, 1.0, num_times, dtype=durations.dtype) * total
    idx = jnp.searchsorted(jnp.cumsum(durations), times, side="left", method="compare_all")
    nu_r = velocities[jnp.clip(idx, 0, durations.shape[0] - 1)]
    trap = jnp.ones((num_times,), durations.dtype).at[0].set(0.5).at[-1].set(0.5)
    return times, nu_r, trap * total / (num_times - 1)


_BLOCK = 64  # plans per block of the forward pass (see _pass_rows)


def _pass_one(vehicle, velocities, durations, mean0, cov0, obstacles, squarings, num_times,
              estimator, log_failure, linearization):
    """One plan: the moments on the risk grid, then :func:`_risk_one`."""
    times, nu_r, weights = _grid_inputs(velocities, durations, num_times)
    about_mean = linearization == "mean"
    if about_mean:
        mean, cov, reference, idx, valid = grid_moments(vehicle, velocities, durations,
                                                        num_times, mean0, cov0, squarings[1])
        nu_r = velocities[idx]  # the maneuvers the moments were stepped in
    else:
        moments = _propagate_one(vehicle, velocities, durations, times, mean0, cov0,
                                 squarings, "uniform")
        mean, cov, reference, valid = moments.mean, moments.cov, moments.reference, \
            moments.valid
    risk = _risk_one(mean, cov, reference, nu_r, weights, obstacles, estimator, log_failure,
                     about_mean=about_mean)
    return jnp.where(valid, risk, jnp.nan)


def _pass_vmapped(vehicle, velocities, durations, mean0, cov0, obstacles, vehicle_batched,
                  squarings, num_times, estimator, log_failure, linearization):
    in_axes = (0 if vehicle_batched else None, 0, 0, 0, 0, None)
    return jax.vmap(lambda *a: _pass_one(*a, squarings, num_times, estimator, log_failure,
                                         linearization),
                    in_axes=in_axes)(vehicle, velocities, durations, mean0, cov0, obstacles)


@functools.partial(jax.custom_jvp, nondiff_argnums=(6, 7, 8, 9, 10, 11))
def _pass_rows(vehicle, velocities, durations, mean0, cov0, obstacles, vehicle_batched,
               squarings, num_times, estimator, log_failure, linearization):
    """:func:`_pass_one` over the leading (plan) axis of the flattened batch.

    The forward pass runs in blocks of ``_BLOCK`` plans (``lax.map``): the moments on the
    grid, (block, times, 6, 6), and the per-time crossing intermediates, (block, edges,
    times, nodes), then stay in cache instead of passing through memory between fusions.
    Derivatives go through the plain ``vmap`` (the JVP rule below): reverse mode through
    the blocked loop would stack its residuals per block.
    """
    block = max(1, min(velocities.shape[0], _BLOCK))
    rows = (velocities, durations, mean0, cov0) + ((vehicle,) if vehicle_batched else ())

    def one(xs):
        veh = xs[4] if vehicle_batched else vehicle
        return _pass_one(veh, *xs[:4], obstacles, squarings, num_times, estimator,
                         log_failure, linearization)

    return jax.lax.map(one, rows, batch_size=block)


@_pass_rows.defjvp
def _pass_rows_jvp(vehicle_batched, squarings, num_times, estimator, log_failure,
                   linearization, primals, tangents):
    return jax.jvp(lambda *args: _pass_vmapped(*args, vehicle_batched, squarings, num_times,
                                               estimator, log_failure, linearization),
                   primals, tangents)


@functools.partial(jax.jit, static_argnames=("squarings", "batch", "dtype", "num_times",
                                             "estimator", "log_failure", "linearization"))
def _pass_batched(vehicle, velocities, durations, mean0, cov0, obstacles, *, squarings,
                  batch, dtype, num_times, estimator, log_failure, linearization="mean"):
    vehicle, vehicle_batched, *rows = _flat_inputs(vehicle, velocities, durations, mean0,
                                                   cov0, batch, dtype)
    risk = _pass_rows(vehicle, *rows, obstacles, vehicle_batched, squarings, num_times,
                      estimator, log_failure, linearization)
    return risk.reshape(batch)


def pass_probability(vehicle: Vehicle, plan: Plan, obstacles, *, estimator: str = "rice",
                     num_times: int = 301, initial_mean=None, initial_cov=None,
                     log_failure: bool = False, chunk_size: int = 4096,
                     progress: bool | None = None, linearization: str = "mean"):
    """Probability that the vehicle's path touches no obstacle over the whole plan.

    The moments on an even grid of ``num_times`` instants over each plan's duration give
    the Gaussian position process; the estimators are described in
    :mod:`uncertainty_jax._risk` (and in the README): ``"rice"`` (default, continuous-time
    crossings), ``"poisson"``, ``"marginal"`` (worst instant) and ``"union"`` (union bound
    over the grid).

    The moments are those of :func:`propagate` with the same ``linearization``:
    ``"mean"`` (default) linearises the nonlinear closed loop about its mean path
    (:mod:`uncertainty_jax._extended`), which follows the real vehicle in turns;
    ``"reference"`` is the paper's closed form about the reference (Table I).

    **Arguments:**

    - ``vehicle``: a :class:`Vehicle` (its batch axes broadcast with the plan's).
    - ``plan``: a :class:`Plan`, batch shape ``P``. The reference starts at the origin.
    - ``obstacles``: a list of :class:`Segment` / :class:`Polygon` (global frame).
    - ``estimator``: one of ``"rice"``, ``"marginal"``, ``"union"``.
    - ``num_times``: grid size (>= 3) for the time integral / the instants.
    - ``initial_mean``, ``initial_cov``: as in :func:`propagate`.
    - ``log_failure``: return ``log(1 − P_pass)`` instead, accurate where ``P_pass ≈ 1``
      (use it as a risk objective for tuning).
    - ``chunk_size``: with concrete inputs, batches larger than this are processed in
      chunks of this many plans (one compiled program; memory stays bounded, about
      ``chunk_size · num_times`` kB). Under ``jit`` the whole batch is one program.
    - ``progress``: show a tqdm bar over the chunks; by default only when there are 8 or
      more of them.
    - ``linearization``: ``"mean"`` or ``"reference"``, as above.

    **Returns:** ``P_pass`` of shape ``P`` (NaN where the moments are invalid, including
    a mean heading error past ±π/2 under ``"mean"``). A start
    inside a polygon gives 0. Differentiable with respect to the plan (velocities and
    durations), the vehicle and the obstacles; jittable and vmappable.
    """
    if not isinstance(vehicle, Vehicle):
        raise TypeError(f"vehicle must be a uncertainty_jax.Vehicle, got {type(vehicle).__name__}")
    if not isinstance(plan, Plan):
        raise TypeError(f"plan must be a uncertainty_jax.Plan, got {type(plan).__name__}")
    obstacles = check_obstacles(obstacles)
    if estimator not in ESTIMATORS:
        raise ValueError(f"estimator must be one of {ESTIMATORS}, got {estimator!r}")
    check_linearization(linearization)
    if isinstance(num_times, bool) or not isinstance(num_times, (int, np.integer)) \
            or num_times < 3:
        raise ValueError(f"num_times must be an int >= 3, got {num_times!r}")
    dtype = jnp.result_type(vehicle.damping, vehicle.gains, plan.velocities, plan.durations,
                            *[leaf for ob in obstacles for leaf in jax.tree.leaves(ob)])
    mean0 = jnp.zeros((6,), dtype) if initial_mean is None else initial_mean
    cov0 = jnp.zeros((6, 6), dtype) if initial_cov is None else initial_cov
    mean0 = _checks.as_float_array(mean0, "initial_mean", (6,), batch=True)
    cov0 = _checks.as_float_array(cov0, "initial_cov", (6, 6), batch=True)
    _checks.check_finite(mean0, "initial_mean")
    _checks.check_symmetric_psd(cov0, "initial_cov")
    vehicle_batch = tuple(vehicle.damping.shape[:-2])
    try:
        batch = tuple(np.broadcast_shapes(plan.batch_shape, mean0.shape[:-1],
                                          cov0.shape[:-2], vehicle_batch))
    except ValueError:
        raise ValueError(f"batch shapes do not broadcast: plan {plan.batch_shape}, "
                         f"initial_mean {tuple(mean0.shape[:-1])}, initial_cov "
                         f"{tuple(cov0.shape[:-2])}, vehicle {vehicle_batch}") from None
    if _checks.is_concrete(plan.durations):
        total = np.asarray(plan.total_duration, np.float64)
        if np.any(total <= 0):
            raise ValueError("every plan needs a positive total duration")
    leaves = (vehicle.damping, vehicle.input_matrix, vehicle.gains, plan.velocities,
              plan.durations)
    if _checks.is_concrete(*leaves):
        step = np.asarray(plan.total_duration, np.float64)[..., None] / (num_times - 1)
        squarings = _host_squarings(vehicle, plan.velocities, plan.durations,
                                    np.broadcast_to(step, step.shape[:-1] + (2,)))
    else:
        squarings = (DEFAULT_SQUARINGS, DEFAULT_SQUARINGS)
    obstacles = [jax.tree.map(lambda x: jnp.asarray(x, dtype), ob) for ob in obstacles]
    kwargs = dict(squarings=squarings, dtype=jnp.dtype(dtype), num_times=int(num_times),
                  estimator=estimator, log_failure=bool(log_failure),
                  linearization=linearization)
    size = int(np.prod(batch, dtype=np.int64))
    if isinstance(chunk_size, bool) or not isinstance(chunk_size, (int, np.integer)) \
            or chunk_size < 1:
        raise ValueError(f"chunk_size must be a positive int, got {chunk_size!r}")
    leaves = (plan.velocities, plan.durations, mean0, cov0) + tuple(jax.tree.leaves(vehicle))
    if size <= chunk_size or not _checks.is_concrete(*leaves):
        return _pass_batched(vehicle, plan.velocities, plan.durations, mean0, cov0,
                             obstacles, batch=batch, **kwargs)
    return _pass_chunked(vehicle, plan, mean0, cov0, obstacles, batch, int(chunk_size),
                         progress, kwargs)


def _pass_chunked(vehicle, plan, mean0, cov0, obstacles, batch, chunk, progress, kwargs):
    """The batch, flattened, in chunks of ``chunk`` plans (the last one padded, so that
    one compiled program serves all); results gathered on the host."""
    from tqdm.auto import tqdm

    size = int(np.prod(batch, dtype=np.int64))
    vehicle_batched = vehicle.damping.ndim > 2

    def flat(x, tail):
        return np.broadcast_to(np.asarray(x), batch + tail).reshape((size,) + tail)

    m = plan.num_maneuvers
    parts = [flat(plan.velocities, (m, 3)), flat(plan.durations, (m,)), flat(mean0, (6,)),
             flat(cov0, (6, 6))]
    if vehicle_batched:
        vleaves, vdef = jax.tree.flatten(vehicle)
        vparts = [flat(x, x.shape[-2:]) for x in vleaves]
    count = -(-size // chunk)
    out = np.empty((size,), np.dtype(kwargs["dtype"]))
    show = count >= 8 if progress is None else bool(progress)
    for c in tqdm(range(count), desc="pass_probability", unit="chunk", disable=not show):
        lo, hi = c * chunk, min((c + 1) * chunk, size)
        take = np.minimum(np.arange(lo, lo + chunk), size - 1)  # pad with the last plan
        veh = jax.tree.unflatten(vdef, [x[take] for x in vparts]) if vehicle_batched \
            else vehicle
        res = _pass_batched(veh, *(p[take] for p in parts), obstacles, batch=(chunk,),
                            **kwargs)
        out[lo:hi] = np.asarray(res)[: hi - lo]
    return jnp.asarray(out.reshape(batch))


def pass_probability_from_moments(moments, plan: Plan, obstacles, *, estimator="rice",
                                  linearization="mean"):
    """The estimators of :func:`pass_probability` applied to given moments, e.g. the
    sample moments of a Monte Carlo run ("P_pass from statistics" in Table I).

    ``moments``: a :class:`Moments`-like object for one plan with ``mean`` (K, 6),
    ``cov`` (K, 6, 6) and ``reference`` (K, 3) on the even grid
    ``linspace(0, plan duration, K)``, K >= 3. ``linearization`` says about which point
    the velocity over ground ``J(ψ)ν`` is linearised: the mean error (``"mean"``, right
    for sample moments and for the extended propagation) or the reference
    (``"reference"``, the paper's model).
    """
    obstacles = check_obstacles(obstacles)
    if estimator not in ESTIMATORS:
        raise ValueError(f"estimator must be one of {ESTIMATORS}, got {estimator!r}")
    check_linearization(linearization)
    mean = jnp.asarray(moments.mean)
    k = mean.shape[-2]
    if mean.ndim != 2 or k < 3 or plan.batch_shape != ():
        raise ValueError("moments must be for one plan on an even grid of K >= 3 times")
    dtype = mean.dtype
    _, nu_r, weights = _grid_inputs(jnp.asarray(plan.velocities, dtype),
                                    jnp.asarray(plan.durations, dtype), k)
    obstacles = [jax.tree.map(lambda x: jnp.asarray(x, dtype), ob) for ob in obstacles]
    return _risk_one_jit(mean, jnp.asarray(moments.cov, dtype),
                         jnp.asarray(moments.reference, dtype), nu_r, weights, obstacles,
                         estimator=estimator, log_failure=False,
                         about_mean=linearization == "mean")


_risk_one_jit = jax.jit(_risk_one, static_argnames=("estimator", "log_failure",
                                                    "about_mean"))
