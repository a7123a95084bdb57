"""Time nodes placed by the encounters: where the risk's integrand lives.

The estimators integrate per-time terms over the plan (``_estimators``). On an even grid
most of the nodes fall where the vehicle is far from every obstacle and the integrand is
nil, and the few near an obstacle are too sparse for its crossings: on the fidelity
scenarios an even grid of 101 times was off by up to 0.011 in P_pass, against 0.0006 at
301. Two measurements decide the scheme here (``benchmarks/README.md``):

- the moments are smooth between maneuver ends, so that moments stepped on a coarse
  grid (the *knots*, ``num_steps``) and interpolated to finer times are within 0.0004 of
  the fine grid's P_pass at 101 knots; the quadrature needs the fine times, the
  moments do not;
- so the nodes of the quadrature (``num_times`` of them) are placed where the
  integrand is, with a density that equidistributes

      ρ(t) = Σ_edges g_e(t)^{1/3},   g_e = φ(z_e) (σ_ṡ/σ_s) W_e,            (N1)

  ``z_e`` the mean's distance to the edge's line in standard deviations ``σ_s``,
  ``σ_ṡ`` the root mean square of the velocity across it, and ``W_e = exp(−½ (d/σ_τ)²)``
  for a mean ``d`` past the nearer end of the edge's span (1 within it; a wall's span
  extended by its length and 3σ_τ at either end, where paths round its ends and change
  side, which its first-touch balance counts); ``g_e`` is, up to its conditioning, the
  crossing rate of the edge. The exponent 1/3 is the
  trapezoid rule's (the node density that minimises its error goes as ``|f''|^{1/3}``);
  against 1 and 1/2 it was 2–9× more accurate at 41–61 nodes on the fidelity
  scenarios. A density from the mean's distance to the segment alone, with no account
  of its line beyond the ends, starved the first-touch balance of the paths that cross
  the line just before an end (0.029 off at 41 nodes and 0.008 at 101 on the fidelity
  benchmark's wall X = 4.45 m, where an even 41-time grid was 0.001 off). A share
  ``FLOOR`` of the nodes stays evenly spread, so that every part of the plan is seen and
  the nodes are strictly increasing.

The density is evaluated at the knots and halfway between them (the midpoints from the
interpolated moments; a few operations per point and edge, no special function), and
the nodes are its quantiles. Everything is differentiable: the derivative of P_pass includes
the nodes' motion, so that it is the exact derivative of the value computed (finite
differences agree).

Interpolation between knots (:func:`interpolate`): cubic Hermite for the position mean
(its derivative is the velocity mean), the position variances (their derivatives are
``2 cov(p, ṗ)``) and the velocity mean (its derivative from the drift at the knot,
:func:`._crossings.velocity_slope`), linear for the velocity's variances and for the
correlation matrix; the covariance is rebuilt as ``D C D``, positive semi-definite by
construction (interpolating the covariance entrywise is not, near the start where it
grows from zero). The velocity mean was linear at first: after a maneuver end, where
the controller's transient turns the velocity within a second, it was 5 mm/s off
between knots 0.24 s apart, and P_pass 0.0065 off (a 6-maneuver plan of 4 s maneuvers,
the mean path through a wall); the Hermite step takes it to the fine grid's.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np


#: Share of the nodes spread evenly over the plan.
FLOOR = 0.3
#: Exponent of the edges' crossing-rate proxy in the node density (N1).
EXPONENT = 1.0 / 3.0
#: The placements that :func:`pass_probability` accepts.
PLACEMENTS = ("adaptive", "uniform")
#: Default numbers of nodes per placement, and of knots (adaptive).
DEFAULT_NODES = {"adaptive": 121, "uniform": 301}
DEFAULT_STEPS = 101


def check_placement(placement) -> str:
    """Raise ``ValueError`` naming the valid choices unless ``placement`` is one."""
    if not isinstance(placement, str) or placement not in PLACEMENTS:
        raise ValueError(f"placement must be one of {PLACEMENTS}, got {placement!r}")
    return placement


def check_instants(placement, num_times, num_steps, defaults=DEFAULT_NODES):
    """The checks of the ``placement``, ``num_steps`` options (``ValueError`` naming the
    argument), and ``(num_times, num_steps)`` with their defaults filled in (the number
    of instants per placement from ``defaults``; ``num_times`` itself is checked with
    the other risk options)."""
    check_placement(placement)
    if num_steps is not None and placement == "uniform":
        raise ValueError("num_steps applies to placement='adaptive' only; the uniform "
                         "grid steps the moments at its num_times instants")
    num_times = defaults[placement] if num_times is None else num_times
    num_steps = DEFAULT_STEPS if num_steps is None else num_steps
    if isinstance(num_steps, bool) or not isinstance(num_steps, (int, np.integer)) \
            or num_steps < 3:
        raise ValueError(f"num_steps must be an int >= 3, got {num_steps!r}")
    return num_times, num_steps


def _interval(knots, t):
    """Index of the knot interval of each time and the fraction into it; zero-length
    intervals (a grid time on a maneuver end) are never chosen inside (right side)."""
    i = jnp.clip(jnp.searchsorted(knots, t, side="right", method="scan_unrolled") - 1, 0,
                 knots.shape[0] - 2)
    h = knots[i + 1] - knots[i]
    s = jnp.where(h > 0, (t - knots[i]) / jnp.where(h > 0, h, 1.0), 0.0)
    return i, jnp.clip(s, 0.0, 1.0), h


def interpolate(knots, m, p, accel, t):
    """The position process ``(m (K, 4), p (K, 4, 4))`` at times ``t`` (K,) from its
    values at the knots (E,), (E, 4), (E, 4, 4), and the velocity mean's rate of change
    there from the left and from the right ``accel`` (E, 2, 2); see the module
    docstring."""
    return _blend(m, p, accel, *_interval(knots, t))


def _blend(m, p, accel, i, s, h):
    """:func:`interpolate` in knot interval ``i`` at fraction ``s`` of its length ``h``:
    one cubic Hermite over the stacked Hermite quantities and one linear blend over the
    rest, each a single gather and a weighted sum (a small program)."""
    var = jnp.diagonal(p, axis1=-2, axis2=-1)
    sd = jnp.sqrt(var)  # > 0: the position process carries a jitter
    corr = (p / (sd[:, :, None] * sd[:, None, :])).reshape(-1, 16)
    cubic = jnp.concatenate([m[:, :2], var[:, :2], m[:, 2:]], -1)
    slope = jnp.concatenate([m[:, 2:], 2.0 * p[:, :2, 2:].diagonal(axis1=-2, axis2=-1)], -1)
    linear = jnp.concatenate([var[:, 2:], corr], -1)
    s2, s3 = s * s, s * s * s
    c = jnp.stack([2 * s3 - 3 * s2 + 1, (s3 - 2 * s2 + s) * h, -2 * s3 + 3 * s2,
                   (s3 - s2) * h], -1)[:, :, None]
    # The interval's slopes: from the right at its start, from the left at its end.
    start = jnp.concatenate([slope, accel[:, 1]], -1)
    stop = jnp.concatenate([slope, accel[:, 0]], -1)
    pair = jnp.stack([cubic[i], start[i], cubic[i + 1], stop[i + 1]], 1)  # (K, 4, 6)
    herm = jnp.sum(c * pair, 1)
    w = s[:, None]
    lin = linear[i] * (1 - w) + linear[i + 1] * w
    mean = jnp.concatenate([herm[:, :2], herm[:, 4:]], -1)
    var_t = jnp.concatenate([herm[:, 2:4], lin[:, :2]], -1)
    sd_t = jnp.sqrt(jnp.maximum(var_t, jnp.min(var, axis=0)))
    return mean, lin[:, 2:].reshape(-1, 4, 4) * sd_t[:, :, None] * sd_t[:, None, :]


def secant_slopes(t, y):
    """Slopes from the left and from the right at the knots ``t`` (E,) of values
    ``y`` (E, D), (E, 2, D): the secants of the intervals before and after (the one
    secant at either end; a zero-length interval's slopes are 0, and never used, since
    no time falls inside it). With these the Hermite step between two knots is the
    linear interpolant."""
    h = t[1:] - t[:-1]
    live = h > 0
    sec = jnp.where(live[:, None], (y[1:] - y[:-1]) / jnp.where(live, h, 1.0)[:, None], 0.0)
    before = jnp.concatenate([sec[:1], sec])
    after = jnp.concatenate([sec, sec[-1:]])
    return jnp.stack([before, after], 1)


def trapezoid(t):
    """Trapezoid weights of the nodes ``t`` (K,), increasing."""
    d = jnp.diff(t)
    zero = jnp.zeros((1,), t.dtype)
    return 0.5 * (jnp.concatenate([d, zero]) + jnp.concatenate([zero, d]))


def _log_rates(m, p, a, u, n, length, extend):
    """log g_e of (N1) at every time (K,) for edges (E, ...): (K, E); the span's
    probability ``W_e`` is taken as its Gaussian tail beyond the nearer end only,
    ``−½ (d/σ_τ)²`` at a distance ``d`` past it (no special function)."""
    rel = m[:, None, :2] - a
    s = jnp.sum(rel * n, -1)
    tau = jnp.sum(rel * u, -1)

    def quad(x, block):
        return jnp.einsum("ei,kij,ej->ke", x, block, x)

    vs = quad(n, p[:, :2, :2])
    vt = quad(n, p[:, 2:, 2:]) + jnp.sum(m[:, None, 2:] * n, -1) ** 2
    vtau = quad(u, p[:, :2, :2])
    ext = extend * (length + 3.0 * jnp.sqrt(vtau))
    past = jnp.maximum(jnp.maximum(-ext - tau, tau - length - ext), 0.0)
    return -0.5 * (s**2 / vs + past**2 / vtau) + 0.5 * (jnp.log(vt) - jnp.log(vs))


def place(knots, m, p, accel, groups, num_nodes):
    """``num_nodes`` node times in ``[0, T]`` (increasing, both ends included), the
    quantiles of the density (N1) mixed with an even share ``FLOOR``."""
    walls, regions = groups
    dtype = m.dtype
    total = knots[-1]
    # The density at the knots and halfway between them, interleaved.
    e = knots.shape[0]
    i = jnp.arange(e - 1)
    h = knots[1:] - knots[:-1]
    mh, ph = _blend(m, p, accel, i, jnp.full((e - 1,), 0.5, dtype), h)

    def weave(x, mid):
        return jnp.concatenate([jnp.stack([x[:-1], mid], 1).reshape((-1,) + x.shape[1:]),
                                x[-1:]])

    pilot = weave(knots, knots[:-1] + 0.5 * h)
    mp, pp = weave(m, mh), weave(p, ph)
    logs = []
    if walls is not None:
        logs.append(_log_rates(mp, pp, *walls, 1.0))
    if regions is not None:
        logs.append(_log_rates(mp, pp, *regions.edges, 0.0))
    # Scaled by its largest value (the quantiles do not depend on the scale): far from
    # every edge the density is e^{-400} or less, and the quotient rule's mass² of the
    # normalisation below underflowed to 0, which made the instants' derivative NaN.
    log_rho = EXPONENT * jnp.concatenate(logs, -1)
    top = jax.lax.stop_gradient(jnp.max(log_rho))
    rho = jnp.sum(jnp.exp(log_rho - jnp.where(jnp.isfinite(top), top, 0.0)), -1)
    cum = jnp.concatenate([jnp.zeros((1,), dtype),
                           jnp.cumsum(0.5 * (rho[1:] + rho[:-1]) * jnp.diff(pilot))])
    even = pilot / total
    mass = cum[-1]
    ok = mass > jnp.finfo(dtype).tiny
    mix = jnp.where(ok, (1.0 - FLOOR) * cum / jnp.where(ok, mass, 1.0) + FLOOR * even,
                    even)
    q = jnp.linspace(0.0, 1.0, num_nodes, dtype=dtype)
    j = jnp.clip(jnp.searchsorted(mix, q, side="right", method="scan_unrolled") - 1, 0,
                 pilot.shape[0] - 2)
    frac = (q - mix[j]) / (mix[j + 1] - mix[j])  # > 0: the even share
    t = pilot[j] + jnp.clip(frac, 0.0, 1.0) * (pilot[j + 1] - pilot[j])
    return t.at[0].set(0.0).at[-1].set(total)


def nodes_process(knots, m, p, accel, groups, num_nodes, k3=None):
    """The position process on ``num_nodes`` nodes placed by :func:`place`, with their
    trapezoid weights: ``(m (K, 4), p (K, 4, 4), weights (K,))``; given the third
    cumulants at the knots ``k3`` (E, 4, 4, 4), also theirs at the nodes
    (:func:`interpolate_cumulants`)."""
    t = place(knots, m, p, accel, groups, num_nodes)
    mn, pn = interpolate(knots, m, p, accel, t)
    if k3 is None:
        return mn, pn, trapezoid(t)
    return mn, pn, trapezoid(t), interpolate_cumulants(knots, p, k3, pn, t)


def interpolate_cumulants(knots, p, k3, p_t, t):
    """Third cumulants (K, 4, 4, 4) at times ``t`` (K,): standardised by the standard
    deviations at the knots (``p`` (E, 4, 4), ``k3`` (E, 4, 4, 4)), interpolated
    linearly, and scaled by those at the times (``p_t`` (K, 4, 4)). The standardised
    cumulants (skewnesses) vary slowly where the cumulants themselves grow from zero
    with the spread."""
    i, s, _ = _interval(knots, t)
    sd = jnp.sqrt(jnp.diagonal(p, axis1=-2, axis2=-1))
    scale = sd[:, :, None, None] * sd[:, None, :, None] * sd[:, None, None, :]
    z = k3 / scale
    w = s[:, None, None, None]
    z_t = z[i] * (1 - w) + z[i + 1] * w
    sd_t = jnp.sqrt(jnp.diagonal(p_t, axis1=-2, axis2=-1))
    return z_t * sd_t[:, :, None, None] * sd_t[:, None, :, None] * sd_t[:, None, None, :]

