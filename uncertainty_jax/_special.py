"""Special functions of the Gaussian, in forms that stay accurate in the far tails.

The risk estimators evaluate these millions of times per batch, on arguments from deep
inside an obstacle's shadow (probabilities of 10⁻³⁰⁰) to far outside it, so each is
written for accuracy in log space or with an asymptotic branch, and for cost (one
``erfc`` per ``Φ``).
"""

from __future__ import annotations

import math

import jax
import jax.numpy as jnp
import numpy as np
from jax.scipy.special import log_ndtr, ndtri

_TWO_PI = 2.0 * math.pi
_SQRT_2PI = math.sqrt(_TWO_PI)
_HALF_LOG_2PI = 0.5 * math.log(_TWO_PI)
_INV_SQRT2 = 1.0 / math.sqrt(2.0)


def leggauss01(n, dtype):
    """Gauss-Legendre nodes and weights on [0, 1]."""
    x, w = np.polynomial.legendre.leggauss(n)
    return jnp.asarray(0.5 * (x + 1.0), dtype), jnp.asarray(0.5 * w, dtype)


def ndtr(x):
    """Φ(x) = erfc(−x/√2)/2: the accuracy of ``jax.scipy.special.ndtr`` (relative in the
    lower tail, absolute above) from one ``erfc``, without its selects."""
    return 0.5 * jax.lax.erfc(-x * _INV_SQRT2)


def log1mexp(x):
    """log(1 − eˣ) for x < 0, accurate at both ends (Mächler 2012)."""
    x = jnp.minimum(x, -jnp.finfo(x.dtype).tiny)
    return jnp.where(x > -0.6931471805599453, jnp.log(-jnp.expm1(x)),
                     jnp.log1p(-jnp.exp(jnp.minimum(x, -0.6931471805599453))))


def log_ndtr_diff(a, b):
    """log(Φ(b) − Φ(a)) for a <= b, computed in the lower tail (reflected if needed)."""
    flip = a + b > 0
    lo, hi = jnp.where(flip, -b, a), jnp.where(flip, -a, b)
    lhi = log_ndtr(hi)
    return lhi + log1mexp(log_ndtr(lo) - lhi)


def log_h(z):
    """log E[(X + z)⁺] for X ~ N(0, 1), i.e. log(φ(z) + zΦ(z)); asymptotic below −8."""
    zd = jnp.maximum(z, -8.0)
    direct = jnp.log(jnp.exp(-0.5 * zd**2) / _SQRT_2PI + zd * ndtr(zd))
    za = jnp.minimum(z, -8.0)
    iz2 = 1.0 / za**2
    series = iz2 * (1.0 - 3.0 * iz2 * (1.0 - 5.0 * iz2 * (1.0 - 7.0 * iz2)))
    asym = -0.5 * za**2 - _HALF_LOG_2PI + jnp.log(series)
    return jnp.where(z > -8.0, direct, asym)


def ndtr_over_h(z):
    """``Φ(z) / E[(X + z)⁺]`` for X ~ N(0, 1), i.e. ``Φ/(φ + zΦ)``, with the branches of
    :func:`log_h` (the same ``Φ(z)`` and ``φ(z)`` above −8, which a compiled program
    computes once for both; below, the ratio of the two asymptotic series,
    ``|z| (1 − z⁻² + 3z⁻⁴ − 15z⁻⁶)/(1 − 3z⁻² + 15z⁻⁴ − 105z⁻⁶)``)."""
    zd = jnp.maximum(z, -8.0)
    cdf = ndtr(zd)
    direct = cdf / (jnp.exp(-0.5 * zd**2) / _SQRT_2PI + zd * cdf)
    za = jnp.minimum(z, -8.0)
    iz2 = 1.0 / za**2
    num = 1.0 - iz2 * (1.0 - 3.0 * iz2 * (1.0 - 5.0 * iz2))
    den = 1.0 - 3.0 * iz2 * (1.0 - 5.0 * iz2 * (1.0 - 7.0 * iz2))
    return jnp.where(z > -8.0, direct, -za * num / den)


@jax.custom_jvp
def ndtri_clipped(p):
    """Φ⁻¹(p) with ``p`` clipped into the open unit interval (finite at 0 and 1).

    Its derivative is ``1/φ(Φ⁻¹(p))`` inside the interval and 0 where clipped (a rule of
    its own: differentiating ``ndtri``'s rational approximations instead put about as much
    code into a gradient program as the function itself)."""
    info = jnp.finfo(p.dtype)
    return ndtri(jnp.clip(p, info.tiny, 1.0 - info.epsneg))


@ndtri_clipped.defjvp
def _ndtri_clipped_jvp(primals, tangents):
    (p,), (dp,) = primals, tangents
    z = ndtri_clipped(p)
    info = jnp.finfo(p.dtype)
    inside = (p > info.tiny) & (p < 1.0 - info.epsneg)
    slope = jnp.where(inside, _SQRT_2PI * jnp.exp(0.5 * jnp.where(inside, z, 0.0) ** 2), 0.0)
    return z, slope * dp
