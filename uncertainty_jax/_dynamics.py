"""Per-maneuver error dynamics in reference-local coordinates (paper §III.B, §IV).

Every vehicle (the linear :class:`Vehicle`, a nonlinear :class:`VehicleModel`) answers
two questions, and everything downstream (closed form, extended propagation, Monte
Carlo, libraries) is built on the answers only:

- ``vehicle.trim(velocities)``: per maneuver, the controller's feedforward and gains and
  the plant's linearisation at that trim (:class:`Trim`);
- ``vehicle.body(nu, tau)``: the deterministic body dynamics ``ν̇ = f(ν, τ)`` of the true
  plant (the noise ``W_ν`` is ``vehicle.noise``).
"""

from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp

from ._linalg import mm
from ._lqr import s_nu
from ._moments import RESULTS


class Trim(NamedTuple):
    """What the closed loop is at each maneuver's trim ``ν_r`` (leading axes: maneuvers).

    - ``tau``: the feedforward ``τ_r`` (..., m), held by the controller (36), (42);
    - ``gains``: ``K = [K_ν | K_η0]``, (m, 6) when fixed, (..., m, 6) when scheduled;
    - ``a_nu``, ``b``: ``∂f/∂ν`` and ``∂f/∂τ`` of the true plant at ``(ν_r, τ_r)``,
      (3, 3) and (3, m), or with the maneuver axes where they depend on the trim;
    - ``d_nu``: the forcing ``f(ν_r, τ_r)`` (..., 3): what the feedforward leaves
      unbalanced, from underactuation (39) and from the controller's model error (43);
    - ``ok``: (...,) bool, the actuators can hold the trim (always true for a
      :class:`Vehicle`);
    - ``stable``: (...,) bool, the closed loop ``A₀`` is Hurwitz there, where it was
      already tested (:func:`._model.trimmed_plans`); ``None`` otherwise, and
      :func:`trim_checks` tests it.
    """

    tau: jax.Array
    gains: jax.Array
    a_nu: jax.Array
    b: jax.Array
    d_nu: jax.Array
    ok: jax.Array
    stable: jax.Array | None = None

    def at(self, j):
        """The trim of maneuver ``j`` (for a one-axis table of maneuvers)."""
        pick = lambda x, core: x[j] if x.ndim > core else x  # noqa: E731
        return Trim(self.tau[j], pick(self.gains, 2), pick(self.a_nu, 2), pick(self.b, 2),
                    self.d_nu[j], self.ok[j],
                    None if self.stable is None else self.stable[j])


def dtype_of(vehicle, *more):
    """The floating dtype of a vehicle's leaves combined with ``more``."""
    leaves = [x for x in jax.tree.leaves(vehicle)
              if jnp.issubdtype(jnp.asarray(x).dtype, jnp.floating)]
    return jnp.result_type(*leaves, *more)


def error_dynamics(vehicle, velocities, trim=None):
    """Constant coefficients of ``ė₀ = A₀ e₀ + d + w`` for each maneuver (27), (40), (43).

    - ``A₀ = [[∂f/∂ν − (∂f/∂τ) K_ν, −(∂f/∂τ) K_η0], [I₃, S_ν(ν_r)ᵀ]]`` (27)-(29); for the
      linear plant ``∂f/∂ν = a`` and ``∂f/∂τ = b``;
    - ``d = [f(ν_r, τ_r) ; 0]``, for the linear plant ``(a − b b̂_inv â) ν_r`` (39), (43);
    - ``W = blockdiag(W_ν, 0)`` (31).

    **Arguments:** ``vehicle`` (unbatched :class:`Vehicle` or :class:`VehicleModel`),
    ``velocities`` (..., 3); ``trim``, its :meth:`trim` at ``velocities`` if already
    computed.

    **Returns:** ``(A₀, d, W)`` with shapes (..., 6, 6), (..., 6) and (6, 6).
    """
    dtype = dtype_of(vehicle, velocities)
    velocities = velocities.astype(dtype)
    if trim is None:
        trim = vehicle.trim(velocities)
    a = trim.a_nu.astype(dtype)
    b = trim.b.astype(dtype)
    k = trim.gains.astype(dtype)
    bk = mm(b, k)  # fused, not one library call per maneuver (see _linalg)
    top = jnp.concatenate([a - bk[..., :3], -bk[..., 3:]], axis=-1)  # (..., 3, 6)
    batch = velocities.shape[:-1]
    top = jnp.broadcast_to(top, batch + (3, 6))
    eye = jnp.broadcast_to(jnp.eye(3, dtype=dtype), batch + (3, 3))
    bottom = jnp.concatenate([eye, jnp.swapaxes(s_nu(velocities), -1, -2)], axis=-1)
    a0 = jnp.concatenate([top, bottom], axis=-2)
    d_nu = trim.d_nu.astype(dtype)
    d = jnp.concatenate([d_nu, jnp.zeros_like(d_nu)], axis=-1)
    w = jnp.zeros((6, 6), dtype).at[:3, :3].set(vehicle.noise.astype(dtype))
    return a0, d, w


def hurwitz(a0):
    """True where ``A₀`` (..., n, n) is Hurwitz.

    Without an eigensolver (JAX has one on CPU only): the characteristic polynomial by
    Faddeev–LeVerrier, then the Routh–Hurwitz test (all first-column entries positive).
    Marginal cases (a zero in the first column) count as not stable.
    """
    n = a0.shape[-1]
    eye = jnp.eye(n, dtype=a0.dtype)
    # Faddeev–LeVerrier: M_1 = I, c_1 = −tr A; M_k = A M_{k−1} + c_{k−1} I and
    # c_k = −tr(A M_k)/k. The product A M_k serves both c_k and M_{k+1}, and the last
    # trace needs no product (tr(A M) = Σ A ∘ Mᵀ): four products for n = 6.
    coeffs = [jnp.ones(a0.shape[:-2], a0.dtype), -jnp.trace(a0, axis1=-2, axis2=-1)]
    am = a0  # A M_1
    for k in range(2, n + 1):
        m_k = am + coeffs[-1][..., None, None] * eye
        if k < n:
            am = mm(a0, m_k)
            tr = jnp.trace(am, axis1=-2, axis2=-1)
        else:
            tr = jnp.sum(a0 * jnp.swapaxes(m_k, -1, -2), axis=(-2, -1))
        coeffs.append(-tr / k)
    # Routh array, row by row; each row keeps its length by zero padding.
    top = coeffs[0::2]
    low = coeffs[1::2] + [jnp.zeros_like(coeffs[0])] * (len(coeffs[0::2]) - len(coeffs[1::2]))
    ok = jnp.ones(a0.shape[:-2], bool)
    rows = [top, low]
    for _ in range(n - 1):
        r0, r1 = rows[-2], rows[-1]
        ok = ok & (r1[0] > 0)
        safe = jnp.where(r1[0] > 0, r1[0], 1.0)
        nxt = [(r1[0] * r0[j + 1] - r0[0] * r1[j + 1]) / safe for j in range(len(r0) - 1)]
        rows.append(nxt + [jnp.zeros_like(coeffs[0])])
    ok = ok & (rows[-1][0] > 0) & (rows[0][0] > 0)
    return ok & jnp.all(jnp.stack([jnp.isfinite(c) for c in coeffs]), axis=0)


def trim_checks(vehicle, a0, trim, durations):
    """The result checks that a vehicle's trims add, as ``(ok, RESULTS member)`` pairs
    over one plan's maneuvers (zero-duration padding is exempt): none for the linear
    :class:`Vehicle` (whose stability :func:`propagate_uncertain` checks per node), the
    closed loop's stability and the trim's feasibility for a :class:`VehicleModel`.
    Callers place them before the moments' own checks: they are the cause."""
    if not vehicle.checks_trims:
        return []
    used = durations > 0
    stable = hurwitz(a0) if trim.stable is None else trim.stable
    return [(jnp.all(stable | ~used), RESULTS.unstable),
            (jnp.all(trim.ok | ~used), RESULTS.trim_infeasible)]
