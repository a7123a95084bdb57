"""The position process of a plan, and its crossings of obstacle edges.

The linearised model makes the vehicle's global position a Gaussian process
``p(t) = r(t) + J(ψ_r) e_xy(t)`` (23), and, because the position rows of (25) carry no
noise, it is mean-square differentiable with ``ṗ = J(ψ_r) R(ψ_e)(ν_r + ν_e)_xy`` (2),
linearised about the reference,

    ṗ ≈ J(ψ_r) [ν_r + ν_e + ψ_e (−v_r, u_r)]_xy                       (from (2), (29))

or about the mean error (``linearization="mean"``, with the moments of ``_extended``),
so at each time ``(p, ṗ)`` is jointly Gaussian, with mean and covariance linear in the
moments ``ē₀, Σ₀`` (:func:`position_moments`). This module holds what the estimators
(``_estimators``) compute from it, per time:

- :func:`log_crossing_rate`: Rice's intensity of crossings of an edge within its span,
  in a counted direction (S. O. Rice, *Mathematical analysis of random noise*, Bell Syst.
  Tech. J. 23-24, 1944-45; H. Cramér & M. R. Leadbetter, *Stationary and Related
  Stochastic Processes*, 1967, ch. 10, for the non-stationary form); with the
  ``"mean"`` moments, under the one-term Edgeworth law that their third cumulants give
  (:func:`position_cumulants`). In a tight turn the vehicle lags its reference more
  often than it leads it (``cos ψ_e < 1``), so the position's law is skewed (skewnesses
  of 0.4 at the turn's entry on the fidelity benchmark's 0.35 rad/s plan), and a
  Gaussian law's rates were 17 % short of the paths' own crossings of a box inside
  the turn, fed the paths' exact mean and covariance (``benchmarks/README.md``,
  ``fidelity_tails.py``); under the series, with the propagated cumulants, within 2 %;
- :func:`segment_first_crossings`: a wall's first touches, from a balance of the
  touched paths on either side of its line;
- :func:`region_probability`, :func:`log_exit_bound` (:func:`log_beyond_lines`): the
  probability of being inside a convex region, and a cheap bound on that of being
  outside;
- :func:`segment_side`, :func:`wall_region`: the side a wall is seen from along the mean
  path, and the square behind it that stands for its region.
"""

from __future__ import annotations

import math

import jax
import jax.numpy as jnp
from jax.scipy.special import log_ndtr

from ._linalg import contract3, contract3_distinct, mm, mt, mv
from ._nonlinear import (RISK_STATES, ground_velocity, local_velocity, velocity_jacobian,
                         velocity_states)
from ._special import (leggauss01, log_h, log_ndtr_diff, ndtr, ndtr_over_h,
                       ndtri_clipped)

TAU_NODES = 4      # Gauss-Legendre nodes over the edge span (in probability space)
CHORD_NODES = 12   # Gauss-Legendre nodes per piece of a region's whitened extent
CLIP = 36.0        # standard deviations at which far tails are clipped
RESOLVED = 1e-6    # below this P(outside), the per-time estimators use the exit bound
_TWO_PI = 2.0 * math.pi


def position_moments(mean, cov, reference, nu_r, jitter, about_mean=False, kappa=None):
    """Mean (K, 4) and covariance (K, 4, 4) of ``(p, ṗ)`` in the global frame; with the
    error's third central moments on the states ``RISK_STATES``, ``kappa``
    (K, 5, 5, 5) (``about_mean`` only; :func:`._nonlinear.risk_block`), also the third
    cumulants of ``(p, ṗ)`` (K, 4, 4, 4) (:func:`position_cumulants`).

    The position ``p = r + J(ψ_r) e_xy`` is linear in the local error. The velocity
    ``ṗ = J(ψ_r) R(ψ_e)(ν_r + ν_e)_xy`` is linearised: about the reference, ``e₀ = 0``
    (the paper's model, ``ṗ ≈ J(ψ_r)[ν_r + ν_e + ψ_e (−v_r, u_r)]_xy``), or, with
    ``about_mean``, about the mean error (the extended propagation), its mean then taken
    to second order, ``v(ē) + ½ tr(∂²v Σ)`` (the Hessian by autodiff), as the extended
    propagation takes the drift's (:func:`._extended.curvature_drift`). With the first
    order alone the velocity's mean was not the derivative of the position's: the
    crossings of a line then did not add up to the change of ``P(s > 0)`` (0.008 short
    on the paper plan's wall X = 4.45 m, 10⁻³ with the second order; 7·10⁻⁶ about the
    reference, where the process is linear).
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
        # E[v(e)] to second order, v(ē) + ½ tr(∂²v Σ) (see above), in the states that
        # v depends on (the Hessian's full (K, 2, 6, 6) was mostly zeros, built by pad
        # fusions: about 8 % of the position process in a trace).
        q = velocity_states(mean)
        cov_q = velocity_states(mt(velocity_states(cov)))  # (K, 3, 3)
        hess = jax.vmap(jax.hessian(ground_velocity, argnums=1))(nu_r, q)  # (K, 2, 3, 3)
        vel = jax.vmap(ground_velocity)(nu_r, q) + 0.5 * jnp.sum(hess * cov_q[:, None],
                                                                 axis=(-2, -1))
        sel_v = jax.vmap(velocity_jacobian)(nu_r, mean)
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
    hs = mm(h, cov)
    p = mm(hs, mt(h))
    p = 0.5 * (p + jnp.swapaxes(p, -1, -2)) + jitter * jnp.eye(4, dtype=p.dtype)
    if kappa is None:
        return m, p
    # (K, 2, 3, 3): ∂²ṗ/∂e² in VELOCITY_STATES (the position is linear in the error)
    curv = mm(rot, hess.reshape(hess.shape[0], 2, 9)).reshape(hess.shape)
    return m, p, position_cumulants(h, hs, curv, kappa)


def position_cumulants(h, hs, curv, kappa):
    """Third cumulants of ``y = (p, ṗ)`` (K, 4, 4, 4), from those of the error,
    ``κ = E[xxx]``, ``x = e₀ − μ``, to the order the moments carry them.

    With ``y ≈ y(μ) + h x + ½ xᵀ Cₐ x`` (``h`` (K, 4, 6) the Jacobian, ``Cₐ`` the Hessian
    of component ``a``, zero for the position's rows, ``curv`` (K, 2, 3, 3) the
    velocity's, in the states it depends on, :data:`._nonlinear.VELOCITY_STATES`) and
    ``x`` Gaussian at second order (``Σ``; ``hs = hΣ``),

        κ_y[a, b, c] = (h ⊗ h ⊗ h κ)_abc + T_c,ab + T_b,ac + T_a,bc,   T_c = (hΣ) C_c (hΣ)ᵀ,

    the second part the skewness that the velocity's curvature in the heading error
    makes of a Gaussian spread (``cum(hₐx, h_b x, ½ xᵀC_c x)``), the first what the
    drift's curvature has made of it along the plan (:mod:`._extended`), from its
    block on the states that ``y`` depends on, ``kappa`` (K, 5, 5, 5)
    (:func:`._nonlinear.risk_block`; ``h`` is zero in the yaw rate's column).
    """
    hs = velocity_states(hs)
    u = jnp.sum(hs[:, None, :, :, None] * curv[:, :, None, :, :], axis=-2)  # [c, a, j]
    t = jnp.sum(u[:, :, :, None, :] * hs[:, None, None, :, :], axis=-1)  # [c, a, b]
    t = jnp.concatenate([jnp.zeros_like(t), t], axis=1)  # T_c = 0 for the position
    h = jnp.stack([h[..., i] for i in RISK_STATES], -1)
    return contract3(h, kappa) + jnp.moveaxis(t, 1, 3) + jnp.swapaxes(t, 1, 2) + t


def velocity_slope(mean, rate, reference, nu_r):
    """The rate of change of the velocity's mean ``d/dt E[ṗ]`` (K, 2), to first order,
    from the mean error ``mean`` (K, 6) and its rate ``rate`` (K, 6):
    ``ṗ = J(ψ_r) v(ν_r, e)``, so ``p̈ = J(ψ_r)(r_r E v + (∂v/∂e) ė)``, with ``E`` the
    generator of planar rotations (the velocities' Hermite slopes in :mod:`._nodes`)."""
    vel = jax.vmap(local_velocity)(nu_r, mean)
    jac = jax.vmap(velocity_jacobian)(nu_r, mean)
    turn = nu_r[:, 2:3] * jnp.stack([-vel[:, 1], vel[:, 0]], -1)
    c, s = jnp.cos(reference[:, 2]), jnp.sin(reference[:, 2])
    rot = jnp.stack([jnp.stack([c, -s], -1), jnp.stack([s, c], -1)], -2)
    return mv(rot, turn + mv(jac, rate))


def log_crossing_rate(m, p, a, u, n, length, kappa, k3=None):
    """log of the Rice intensity of crossings of one edge, per time: (K,).

    ``m`` (K, 4), ``p`` (K, 4, 4): moments of ``(p, ṗ)``; the edge: start ``a`` (2,),
    direction ``u`` and normal ``n`` ((2,) or per time (K, 2)), ``length``; ``kappa``
    (K,) = ±1, the counted sign of ``ṡ = n·ṗ``; or (K, D), several directions at once,
    sharing the conditioning and the nodes, for a result (K, D).

    With the third cumulants ``k3`` (K, 4, 4, 4) of ``(p, ṗ)``, the joint law of
    ``x = (s, τ, ṡ)`` is the one-term Edgeworth series about the Gaussian,

        f(x) = φ_C(x − μ) (1 + ⅙ κ̃_abc He_abc(w)),   w = L⁻¹(x − μ),            (R2)

    ``L`` the Cholesky factor of ``C`` (the conditioning below), ``κ̃`` the whitened
    third cumulants and ``He_abc(w) = w_a w_b w_c − w_a δ_bc − w_b δ_ac − w_c δ_ab``
    (O. E. Barndorff-Nielsen & D. R. Cox, *Asymptotic Techniques for Use in
    Statistics*, 1989, ch. 6); see :func:`_skew_factor` for how it enters.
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
    lo, hi = jnp.clip(lo, -CLIP, CLIP), jnp.clip(hi, -CLIP, CLIP)
    x, w = leggauss01(TAU_NODES, m.dtype)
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
    if k3 is not None:
        skew = contract3_distinct(mm(_whitening(vs, gain, c2, vt, vd), rows), k3)
        sign = kappa[..., None]
        t = sign * md / sd
        if kappa.ndim == 2:
            zeta_, w1 = zeta[:, None], (-mu[:, 0] / jnp.sqrt(vs))[:, None, None]
            skew = skew[:, None]
        else:
            zeta_, w1 = zeta, (-mu[:, 0] / jnp.sqrt(vs))[:, None]
        r = _skew_ratio(skew, w1, zeta_, sign, t)
        share = jax.nn.softmax(log_e + jnp.log(w), axis=-1)
        return log_density + log_mass + log_avg + _skew_factor(jnp.sum(share * r, -1))
    return log_density + log_mass + log_avg


#: The Edgeworth factor of a rate at which :func:`_skew_factor` turns from ``1 + r`` to
#: its positive continuation.
SKEW_FLOOR = 0.1

#: Largest magnitude of a whitened third cumulant (a skewness) that (R2) takes: beyond
#: it the one-term series has no meaning (and a degenerate conditional law, whose
#: variance is at its floor, would make it overflow).
MAX_SKEW = 2.0


def _whitening(vs, gain, c2, vt, vd):
    """``L⁻¹`` (K, 3, 3) of the conditioning in :func:`log_crossing_rate`:
    ``w₁ = (s − μ_s)/σ_s``, ``w₂`` the standardised ``τ`` given ``s``, ``w₃`` that of
    ``ṡ`` given ``(s, τ)``, each linear in ``x − μ``."""
    zero = jnp.zeros_like(vs)
    st, sd = jnp.sqrt(vt), jnp.sqrt(vd)
    beta = c2[:, 0, 1] / vt
    g_t, g_d = gain[:, 0], gain[:, 1]
    return jnp.stack([jnp.stack([1.0 / jnp.sqrt(vs), zero, zero], -1),
                      jnp.stack([-g_t / st, 1.0 / st, zero], -1),
                      jnp.stack([(beta * g_t - g_d) / sd, -beta / sd, 1.0 / sd], -1)], -2)


def _skew_ratio(skew, w1, zeta, sign, t):
    """``E[(σṡ)⁺ ⅙ κ̃·He(w)] / E[(σṡ)⁺]`` at each node of the span, given ``s = 0``
    and ``τ`` (:func:`log_crossing_rate`, (R2)): ``w = (w₁, ζ, σv)`` with ``σ`` the
    counted sign and ``v`` the counted velocity's standardised deviation, so that the
    correction is a cubic ``A₀ + A₁v + A₂v² + A₃v³`` in ``v`` and its weighted means
    are closed: with ``M₀ = tΦ(t) + φ(t)`` (``t`` the counted velocity's standardised
    conditional mean), ``E[(t + v)⁺ vⁿ]/M₀`` is ``1, Φ/M₀, 1 + φ/M₀, 3Φ/M₀ − tφ/M₀``.
    ``skew``: the whitened cumulants' distinct entries (..., 10), in the order of
    :data:`._linalg.DISTINCT3`."""
    k = jnp.clip(skew, -MAX_SKEW, MAX_SKEW)
    k111, k112, k122, k222, k113, k123, k223, k133, k233, k333 = (
        k[..., i] for i in range(10))
    b1 = k111 + k122 + k133
    b2 = k112 + k222 + k233
    b3 = k113 + k223 + k333
    k111, k112, k122, k222, k113, k123, k223, k133, k233, k333, b1, b2, b3 = (
        x[..., None] for x in (k111, k112, k122, k222, k113, k123, k223, k133, k233,
                               k333, b1, b2, b3))
    aaa = w1**3 * k111 + 3 * w1**2 * zeta * k112 + 3 * w1 * zeta**2 * k122 + zeta**3 * k222
    aa3 = w1**2 * k113 + 2 * w1 * zeta * k123 + zeta**2 * k223
    a33 = w1 * k133 + zeta * k233
    a0 = aaa - 3 * (b1 * w1 + b2 * zeta)
    a1 = 3 * sign * (aa3 - b3)
    a2 = 3 * a33
    a3 = sign * k333
    ratio_cdf = ndtr_over_h(t)
    ratio_pdf = 1.0 - t * ratio_cdf  # φ/M₀, from M₀ = tΦ + φ
    return (a0 + a1 * ratio_cdf + a2 * (1.0 + ratio_pdf)
            + a3 * (3.0 * ratio_cdf - t * ratio_pdf)) / 6.0


def _skew_factor(r):
    """log of the Edgeworth factor ``1 + r`` of a crossing rate (:func:`log_crossing_rate`,
    ``r`` its mean correction over the span), kept positive and within the series'
    reach: ``1 + r`` for ``SKEW_FLOOR − 1 <= r <= 1``, continued below by
    ``f₀²/(f₀ + r₀ − r)`` (``r₀ = SKEW_FLOOR − 1``, ``f₀ = SKEW_FLOOR``: towards 0 as
    ``1/|r|``) and above by ``2 + log r``, both with matching slopes.

    Deep in a tail the one-term series is not accurate pointwise: where the mean path
    runs about 3σ from an edge's line (the fidelity benchmark's tight box) it makes the
    rate negative at some instants and too large at others, and only their sum over
    the encounter is right (the crossings of a line add up to the change of
    ``P(s > 0)``, which the series keeps). A rate cannot be negative in log space; the
    floor close to 0 takes as little from that balance as it can. Far out (tens of σ,
    where ``log_failure`` still reads the rates) ``r`` grows as the cube of the
    distance; the continuations change the log-rate only by ``log |r|`` there, so that
    the Gaussian tail's ``−z²/2`` still leads (an exponential continuation below,
    ``f₀ e^{(r − r₀)/f₀}``, would put ``−10|r|``, a cubic, into the log-rate)."""
    low, high = r < SKEW_FLOOR - 1.0, r > 1.0
    r_low = jnp.where(low, r, SKEW_FLOOR - 1.0)
    r_high = jnp.where(high, r, 1.0)
    r_mid = jnp.where(low | high, 0.0, r)
    return jnp.where(low, 2.0 * math.log(SKEW_FLOOR) - jnp.log(2.0 * SKEW_FLOOR - 1.0 - r_low),
                     jnp.where(high, jnp.log(2.0 + jnp.log(r_high)), jnp.log1p(r_mid)))


def region_probability(m, p, vertices):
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
    x, w = leggauss01(CHORD_NODES, m.dtype)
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
    resolved = q < 1.0 - RESOLVED
    log_out = jnp.where(resolved, jnp.log1p(-jnp.where(resolved, q, 0.0)),
                        log_exit_bound(m, p, vertices))
    return q, jnp.minimum(log_out, 0.0)


def log_exit_bound(m, p, vertices):
    """log Σₖ P(p beyond edge k's line) >= log P(p ∉ polygon): an upper bound (Boole),
    tight deep inside. Cheap: one ``log Φ`` per edge. (K,)"""
    edge = jnp.roll(vertices, -1, axis=-2) - vertices
    normal = jnp.stack([edge[..., 1], -edge[..., 0]], -1)  # outward for CCW
    normal = normal / jnp.linalg.norm(normal, axis=-1, keepdims=True)
    return jax.scipy.special.logsumexp(log_beyond_lines(m, p, vertices, normal), axis=-1)


def log_beyond_lines(m, p, a, n):
    """log P(p beyond each line), ``log Φ(−n·(a − m)/σ)`` with ``σ² = nᵀPn``: the
    terms of :func:`log_exit_bound`. ``m`` (K, 2), ``p`` (K, 2, 2); each line through
    ``a`` with unit normal ``n`` (pointing to the side counted), (K, E, 2) or (E, 2)
    shared by all times; returns (K, E)."""
    a, n = jnp.broadcast_to(a, m.shape[:1] + a.shape[-2:]), \
        jnp.broadcast_to(n, m.shape[:1] + n.shape[-2:])
    sigma = jnp.sqrt(jnp.sum(mv(p[:, None], n) * n, -1))
    depth = jnp.sum(n * (a - m[:, None, :]), -1) / sigma
    return log_ndtr(-depth)


FREE, PENDING, LOCKED = 0, 1, 2  # segment_side modes


def segment_side(m, p, a, u, n, length):
    """The side of a segment that crossings are counted *away* from (+1: the normal's
    side), and where the mean path has hit it; per time, not differentiated
    (:func:`side_inputs`, then :func:`side_machine`)."""
    return side_machine(*side_inputs(m, p, a, u, n, length))


def side_inputs(m, p, a, u, n, length):
    """What :func:`side_machine` reads at each time: the sign of the mean's signed
    distance ``μ_s`` to the segment's line, whether it is clear of it (``|μ_s| >= 3σ``),
    and whether the mean is beyond the span's ends: (K,) each."""
    rel = m[:, :2] - a
    s = jnp.sum(rel * n, -1)
    tau = jnp.sum(rel * u, -1)
    sigma = jnp.sqrt(jnp.sum(mv(p[:, :2, :2], n) * n, -1))
    return jnp.where(s >= 0, 1.0, -1.0).astype(m.dtype), jnp.abs(s) >= 3.0 * sigma, \
        (tau < 0) | (tau > length)


def side_machine(sign, clear, outside):
    """The side and mode of :func:`segment_side` along the mean path, from
    :func:`side_inputs`. A state machine over the times:

    - free: the side is the mean's side;
    - when the mean crosses the line outside the span (around an end), the old side is
      kept until the mean is clearly (3σ) on the new side, so that the paths sweeping
      past the end are counted in the sweep's direction (pending);
    - when it crosses inside the span the mean path hits the segment: the old side is
      kept, and the segment's region counts for the worst-instant cap (locked), until
      the mean comes back.
    """
    def step(carry, x):
        side, mode, prev = carry
        sign_k, clear_k, outside_k = x
        crossed = sign_k != prev
        away = crossed & (sign_k != side)
        back = sign_k == side
        new_mode = jnp.where(away, jnp.where(outside_k, PENDING, LOCKED), mode)
        new_mode = jnp.where((mode != FREE) & back, FREE, new_mode)
        settle = (new_mode == PENDING) & clear_k & (sign_k != side)
        new_mode = jnp.where(settle, FREE, new_mode)
        new_side = jnp.where(new_mode == FREE, sign_k, side)
        return (new_side, new_mode, sign_k), (new_side, new_mode)

    init = (sign[0], jnp.asarray(FREE), sign[0])
    _, (side, mode) = jax.lax.scan(step, init, (sign, clear, outside))
    return jax.lax.stop_gradient(side), mode


def segment_terms(m, p, a, u, n, length, k3=None):
    """The per-time inputs of :func:`segment_first_crossings`: ``(rates (K, 6), s_plus,
    s_minus (K,))``, the log Rice intensities of crossings through the wall and through
    its line before and after it, each in both directions (span ±, before ±, after ±),
    and ``S± = P(s ≷ 0)``."""
    k = m.shape[0]
    dtype = m.dtype
    reach = 1e6 * (length + 1.0)
    # The wall, and the line before and after it; both directions at once.
    # The three share their line (``n``, ``u``) and so the conditioning on ``s = 0``
    # and the whitened cumulants: vmapped over the starts and lengths alone, those are
    # computed once (the estimator 764 against 826 µs/plan, 256 plans, a wall and a
    # triangle, where the wall's three each had their own).
    starts = jnp.stack([a, a - reach * u, a + length * u])
    lengths = jnp.stack([length, reach, reach])
    kappas = jnp.broadcast_to(jnp.asarray([1.0, -1.0], dtype), (k, 2))
    rates = jax.vmap(log_crossing_rate, in_axes=(None, None, 0, None, None, 0, None, None))(
        m, p, starts, u, n, lengths, kappas, k3)  # (3, K, 2)
    rates = jnp.moveaxis(rates, 0, 1).reshape(k, 6)  # span ±, before ±, after ±
    s_mean = jnp.sum((m[:, :2] - a) * n, -1)
    sigma = jnp.sqrt(jnp.sum(mv(p[:, :2, :2], n) * n, -1))
    return rates, ndtr(s_mean / sigma), ndtr(-s_mean / sigma)


def segment_first_crossings(rates, s_plus, s_minus, weights):
    """log of the per-time rate of first touches of a wall, by a balance of the paths
    that have touched it on either side of its line (per time, (K,)), from
    :func:`segment_terms`.

    ``T±`` (touched, on the ± side) grow by the crossings through the wall (every path
    that crosses it is touched, and on the far side after) and move with the crossings
    of the line around its ends (a change of side). Of the paths that cross at a time,
    the touched share is taken as ``T±/S±`` with ``S± = P(s ≷ 0)`` (mixing within a
    side), and the untouched ``1 − T±/S±``; the first touches are the crossings through
    the wall of untouched paths. Returns ``log(first touches_k / w_k)``.

    The balance is kept of the touched paths, not of the untouched ones
    (``U± = S± − T±``): then it is exact however coarse the nodes, until the first touch.
    A balance of ``U±`` integrates the line's crossings and compares them with ``S±``,
    which is exact at each node; on coarse nodes the difference, the quadrature error
    of crossings far from the wall, reads as touched paths. It was 0.12 in ν (P_pass
    0.058 optimistic) for a mean path that runs along the wall's line 2.5 m past its end
    before it meets the wall, on 81 placed instants (0.018 on 1201 even times).
    """
    dtype = rates.dtype
    h = jnp.exp(rates + jnp.log(weights)[:, None]).T
    span_up, span_down = h[0], h[1]        # − → + and + → − through the wall
    out_up, out_down = h[2] + h[4], h[3] + h[5]
    tiny = jnp.finfo(dtype).tiny

    def untouched(touched, side):
        # 1 − T/S, 1 where the side is (all but) empty. The double where, and a threshold
        # whose square is still a normal number, keep the derivative T/S² finite.
        empty = side < 1e3 * jnp.sqrt(tiny)
        return jnp.where(empty, 1.0, jnp.clip(1.0 - touched / jnp.where(empty, 1.0, side),
                                              0.0, 1.0))

    def update(t_plus, t_minus, r_plus, r_minus, up, dn, oup, odn):
        return (jnp.maximum(t_plus + up - (1.0 - r_plus) * (dn + odn)
                            + (1.0 - r_minus) * oup, 0.0),
                jnp.maximum(t_minus + dn - (1.0 - r_minus) * (up + oup)
                            + (1.0 - r_plus) * odn, 0.0))

    def step(carry, x):
        # Explicit midpoint over the node's share of time: the shares at the start give
        # a predictor, the shares halfway the update (second order in the spacing; the
        # shares at the start alone, first order, were 0.006 off on a short wall whose
        # two ends the mean passes at 301 times, and 0.0001 at 1201).
        t_plus, t_minus = carry
        sp, sm, up, dn, oup, odn = x
        p_plus, p_minus = update(t_plus, t_minus, untouched(t_plus, sp),
                                 untouched(t_minus, sm), up, dn, oup, odn)
        r_plus = untouched(0.5 * (t_plus + p_plus), sp)
        r_minus = untouched(0.5 * (t_minus + p_minus), sm)
        t_plus, t_minus = update(t_plus, t_minus, r_plus, r_minus, up, dn, oup, odn)
        return (t_plus, t_minus), (r_plus, r_minus)

    init = (jnp.zeros_like(s_plus[0]), jnp.zeros_like(s_minus[0]))
    _, (r_plus, r_minus) = jax.lax.scan(step, init, (s_plus, s_minus, span_up, span_down,
                                                     out_up, out_down))
    # In log space, so that a far wall's tiny rates stay exact (log_failure).
    log_r_plus = jnp.log(jnp.maximum(r_plus, tiny))
    log_r_minus = jnp.log(jnp.maximum(r_minus, tiny))
    return jnp.logaddexp(log_r_plus + rates[:, 1], log_r_minus + rates[:, 0])


def edge_rates(m, p, a, u, n, length, kappa, k3=None):
    """:func:`log_crossing_rate` of several edges (leading axis), as one vmapped
    program: (E, K)."""
    return jax.vmap(log_crossing_rate, in_axes=(None, None, 0, 0, 0, 0, 0, None))(
        m, p, a, u, n, length, kappa, k3)


def wall_region(m, p, a, u, n, length):
    """The region that stands for a wall in the per-time estimators and the worst-instant
    cap: the square behind it (side = its length) as seen from the side
    :func:`segment_side` follows, (K, 4, 2) CCW; with that function's modes (K,)."""
    side, mode = segment_side(m, p, a, u, n, length)
    plus, minus = wall_squares(a, u, n, length)
    return jnp.where((side > 0)[:, None, None], plus, minus), mode


def wall_squares(a, u, n, length):
    """The squares behind a wall seen from its normal's side (+1) and from the other
    (−1): (4, 2) each, CCW."""
    end = a + length * u
    back = -length * n
    plus = jnp.stack([a, a + back, end + back, end])
    minus = jnp.stack([a, end, end - back, a - back])
    return plus, minus
