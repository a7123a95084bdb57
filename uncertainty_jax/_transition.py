"""Transition operators of one maneuver: the exact solution of the moment ODEs.

For ``ė₀ = A₀ e₀ + d + w`` held for ``τ`` seconds, the mean and covariance map as

    ē₀(τ) = Φ ē₀(0) + g,          Σ₀(τ) = Φ Σ₀(0) Φᵀ + Q,                      (30), (41), (32)

with ``Φ = e^{A₀τ}``, ``g = ∫₀^τ e^{A₀s} ds · d`` and ``Q = ∫₀^τ e^{A₀s} W e^{A₀ᵀs} ds``.

The paper evaluates ``Q`` as ``Y₂Y₁⁻¹`` (33)-(35), and the mean with ``A₀⁻¹`` (41); a
one-shot Van Loan exponential is the other textbook route. All three lose every digit
when a closed-loop eigenvalue λ and the duration make ``|λ|τ`` large (the exponential of
``−A₀`` overflows the cancellation), and ``A₀⁻¹`` need not exist. Here instead:

1. **Scale.** ``h = τ / 2^s`` with ``‖A₀‖₁ h ≤ θ``.
2. **Taylor at h.** ``Ψ_h = e^{A₀h} − I``, ``g_h`` and ``Q_h`` from their series
   ``Σ (A₀h)^k/(k+1)!`` and ``Σ h^{k+1}/(k+1)! L^k(W)`` with ``L(X) = A₀X + XA₀ᵀ``,
   by Horner's rule. No division by anything. The ``Q`` series contracts like
   ``‖L h‖ <= 2θ`` and the other like ``θ``, so each gets its own degree (12 and 10 in
   float64).
3. **Double.** ``s`` times, with ``Φ = I + Ψ``:
   ``Q ← Q + Φ Q Φᵀ``, ``g ← g + Φ g``, ``Ψ ← 2Ψ + Ψ²``.
   These are the semigroup identities for ``2h``; every term is bounded (``Q`` only adds
   positive semi-definite terms), so stiff closed loops stay accurate. Unstable ones grow
   as they truly do. Carrying ``Ψ = Φ − I`` instead of ``Φ`` keeps full relative
   accuracy for small ``h``, so doubling more often than needed costs time, not accuracy.

The number of doublings ``s`` is static (one compiled program per value); the
propagator picks it from the data when values are concrete.
"""

from __future__ import annotations

import math

import jax
import jax.numpy as jnp
import numpy as np

from ._linalg import mm, mt, mv, sym

#: Bound on ‖A₀h‖₁ after scaling. The Q series contracts like ‖2A₀h‖₁ = 1/4.
THETA = 0.125
#: Used when the data cannot be inspected (inside a user's jit/grad): covers
#: ‖A₀‖₁·τ up to THETA·2²⁴ ≈ 2·10⁶, e.g. |λ| = 10⁴ s⁻¹ for 200 s.
DEFAULT_SQUARINGS = 24


def taylor_degree(dtype, *, contraction: float = 2.0) -> int:
    """Series degree m with truncation ``(cθ)^m/(m+1)!`` below the dtype's epsilon.

    ``contraction`` c is 2 for the ``Q`` series (``‖L‖ <= 2‖A₀‖``) and 1 for the series
    of ``Ψ`` and ``g``, which therefore needs a lower degree.
    """
    eps = float(jnp.finfo(dtype).eps)
    m = 1
    while (contraction * THETA) ** m / math.factorial(m + 1) > eps / 8:
        m += 1
    return m


def squarings_for(norm_times_tau) -> int:
    """Doublings needed so that ``‖A₀‖₁ τ / 2^s ≤ θ``, for a host-side bound."""
    x = float(norm_times_tau)
    if not np.isfinite(x) or x <= THETA:
        return 0
    return int(math.ceil(math.log2(x / THETA)))


def norm1(a):
    """Induced 1-norm (largest column sum), over leading batch axes."""
    return jnp.max(jnp.sum(jnp.abs(a), axis=-2), axis=-1)


def transition(a, d, w, tau, squarings: int, *, integral: bool = False):
    """``(Φ, g, Q)`` of one maneuver held for ``tau`` seconds; see the module docstring.

    Equivalent to ``scipy.linalg.expm`` of the augmented matrices ``[[A₀, d], [0, 0]]τ``
    (for ``Φ`` and ``g``) and ``[[−A₀, W], [0, A₀ᵀ]]τ`` (Van Loan, for ``Q``), but stable
    for stiff and long maneuvers.

    **Arguments:**

    - ``a``: ``A₀``, shape (..., n, n).
    - ``d``: constant forcing, shape (..., n).
    - ``w``: noise intensity ``W``, shape (..., n, n), symmetric PSD.
    - ``tau``: durations >= 0, shape (...).
    - ``squarings``: static number of doublings ``s``.
    - ``integral``: return the matrix ``G = ∫₀^τ e^{A₀s} ds`` (..., n, n) in place of
      ``g = G d`` (``d`` is then unused). The extended propagation needs ``G`` to apply
      the integral to a forcing that changes along the path.

    **Returns:** ``(Φ, g, Q, ok)``; shapes (..., n, n), (..., n), (..., n, n), (...).
    ``ok`` is False where ``‖A₀‖₁ τ`` exceeds what ``squarings`` covers.
    """
    n = a.shape[-1]
    dtype = a.dtype
    m_q = taylor_degree(dtype)
    m_p = taylor_degree(dtype, contraction=1.0)
    eye = jnp.eye(n, dtype=dtype)
    h = (tau / 2.0**squarings)[..., None, None]
    ah = a * h
    w = jnp.broadcast_to(w, a.shape)
    # Loops rather than Python unrolling: XLA compiles them once and, on CPU, runs them
    # faster than the unrolled chain (whose fusions recompute shared operands).

    def horner_q(i, r):
        # R = Σ_{k<m_q} h^k/(k+1)! L^k(W), Q = h R, with L(X) = A₀X + (A₀X)ᵀ for
        # symmetric X.
        ar = mm(ah, r)
        return w + (ar + mt(ar)) / (m_q - i).astype(dtype)

    def horner_p(i, p):
        # P = Σ_{k<m_p} (A₀h)^k/(k+1)!, so Ψ = A₀h P and g = h P d.
        return eye + mm(ah, p) / (m_p - i).astype(dtype)

    r = jax.lax.fori_loop(0, m_q - 1, horner_q, w)
    p = jax.lax.fori_loop(0, m_p - 1, horner_p, jnp.broadcast_to(eye, a.shape))
    psi = mm(ah, p)
    g = h * p if integral else h[..., 0] * mv(p, d)
    q = h * r
    apply = mm if integral else mv

    def double(_, state):
        psi, g, q = state
        phi = eye + psi
        # Q is symmetrised once, after the loop: the skew part that rounding adds per
        # doubling stays at the level of ε‖Q‖, and a transpose-and-add per doubling would
        # be one more fusion in the loop.
        return 2.0 * psi + mm(psi, psi), g + apply(phi, g), q + mm(mm(phi, q), mt(phi))

    # Rematerialised under reverse-mode AD: the backward pass keeps only (Ψ, g, Q) per
    # doubling and recomputes its products instead of storing every intermediate.
    psi, g, q = jax.lax.fori_loop(0, squarings, jax.checkpoint(double), (psi, g, q))
    ok = norm1(a) * tau <= THETA * 2.0**squarings * (1 + 1e-6)
    return eye + psi, g, sym(q), ok
