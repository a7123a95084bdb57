"""LQR gain design in reference-local coordinates, in JAX (jit, vmap and grad compose)."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np

from . import _checks
from ._linalg import solve_lyapunov
from ._jit import jit

# The matrix-sign iteration with determinant scaling converges quadratically once it
# is in its basin. On the towing-tank Hamiltonians, with b̂ perturbed by up to ±66 %
# (the Fig. 4 quadrature nodes), it reaches 1e-10 in at most 7 steps; 16 leave a wide
# margin, and a converged iterate is a fixed point, so extra steps are harmless.
_SIGN_STEPS = 16
# One Newton-Kleinman step (quadratic) polishes the sign-function solution: on 40 random
# systems the gain error against control.lqr drops from 7e-9 to 7e-12 relative. Each
# step is a 36x36 Kronecker solve, the dearest part of the design under vmap.
_NEWTON_STEPS = 1


def local_open_loop(damping, input_matrix, velocity):
    """Reference-local open loop ``A = [[a, 0], [I₃, S_ν(ν_r)ᵀ]]``, ``B = [b; 0]``.

    This is (27) with the feedback removed: the plant the LQR of Section V is designed on.

    **Arguments:** ``damping`` (3, 3), ``input_matrix`` (3, m), ``velocity`` (3,).

    **Returns:** ``(A, B)`` with shapes (6, 6) and (6, m).
    """
    dtype = jnp.result_type(damping, input_matrix, velocity)
    top = jnp.concatenate([damping, jnp.zeros((3, 3), dtype)], axis=-1)
    bottom = jnp.concatenate([jnp.eye(3, dtype=dtype), s_nu(velocity).T], axis=-1)
    a = jnp.concatenate([top, bottom], axis=-2).astype(dtype)
    b = jnp.concatenate([input_matrix, jnp.zeros_like(input_matrix)], axis=-2).astype(dtype)
    return a, b


def s_nu(velocity):
    """``S_ν(ν_r) = [[0, -r, 0], [r, 0, 0], [-v, u, 0]]`` of (29), for ``velocity = [u, v, r]``.

    Works on a leading batch of velocities: ``(..., 3) -> (..., 3, 3)``.
    """
    u, v, r = velocity[..., 0], velocity[..., 1], velocity[..., 2]
    z = jnp.zeros_like(u)
    return jnp.stack(
        [jnp.stack([z, -r, z], -1), jnp.stack([r, z, z], -1), jnp.stack([-v, u, z], -1)], -2
    )


def _care_solve(a, b, q, r):
    """Stabilising solution of ``aᵀx + x a - x b r⁻¹ bᵀ x + q = 0`` (no derivative rule)."""
    n = a.shape[-1]
    dtype = a.dtype
    g = b @ jnp.linalg.solve(r, b.T)
    ham = jnp.block([[a, -g], [-q, -a.T]])
    eye2 = jnp.eye(2 * n, dtype=dtype)

    def sign_step(_, z):
        # One LU gives both the inverse and the determinant scaling |det z|^(-1/2n)
        # (Byers 1987), which speeds up the first steps.
        lu, piv = jax.scipy.linalg.lu_factor(z)
        zi = jax.scipy.linalg.lu_solve((lu, piv), eye2)
        logdet = jnp.sum(jnp.log(jnp.abs(jnp.diagonal(lu))))
        c = jnp.exp(-logdet / (2 * n))
        c = jnp.where(jnp.isfinite(c), c, 1.0)
        return 0.5 * (c * z + zi / c)

    w = jax.lax.fori_loop(0, _SIGN_STEPS, sign_step, ham)
    # The stable invariant subspace [I; x] satisfies (w + I)[I; x] = 0.
    lhs = jnp.concatenate([w[:n, n:], w[n:, n:] + eye2[n:, n:]], axis=0)
    rhs = -jnp.concatenate([w[:n, :n] + eye2[:n, :n], w[n:, :n]], axis=0)
    x = jnp.linalg.solve(lhs.T @ lhs, lhs.T @ rhs)
    x = 0.5 * (x + x.T)

    def newton_step(_, x):
        k = jnp.linalg.solve(r, b.T @ x)
        ac = a - b @ k
        x = solve_lyapunov(ac.T, q + k.T @ r @ k)
        return 0.5 * (x + x.T)

    return jax.lax.fori_loop(0, _NEWTON_STEPS, newton_step, x)


@jax.custom_jvp
def solve_care(a, b, q, r):
    """Stabilising solution ``X`` of the continuous algebraic Riccati equation.

    ``aᵀX + X a − X b r⁻¹ bᵀ X + q = 0``, found by the matrix-sign function of the
    Hamiltonian and polished by Newton–Kleinman steps. Equivalent to
    ``scipy.linalg.solve_continuous_are(a, b, q, r)``. Derivatives are implicit: the
    tangent solves a Lyapunov equation in the closed loop, so no iteration is
    differentiated.
    """
    return _care_solve(a, b, q, r)


@solve_care.defjvp
def _solve_care_jvp(primals, tangents):
    a, b, q, r = primals
    da, db, dq, dr = tangents
    x = solve_care(a, b, q, r)
    rinv_bt = jnp.linalg.solve(r, b.T)
    ac = a - b @ (rinv_bt @ x)
    dg = db @ rinv_bt + rinv_bt.T @ db.T - rinv_bt.T @ dr @ rinv_bt
    c = da.T @ x + x @ da - x @ dg @ x + dq
    dx = solve_lyapunov(ac.T, 0.5 * (c + c.T))
    return x, 0.5 * (dx + dx.T)


def design_gains(damping, input_matrix, Q, R, design_velocity):
    """LQR gain ``K = [K_ν | K_η0]`` for the reference-local open loop at one velocity.

    The open loop is ``A = [[a, 0], [I₃, S_ν(ν_r)ᵀ]]``, ``B = [b; 0]`` (27), (29) with the
    feedback removed; ``K = R⁻¹BᵀX`` with ``X`` the stabilising solution of the CARE.
    The control law is ``τ = −K e₀`` (11)-(12). Equivalent to ``control.lqr(A, B, Q, R)[0]``.

    Written in JAX: it is jittable, vmappable (gains per quadrature node) and
    differentiable (implicitly, through the Riccati equation).

    **Arguments:**

    - ``damping``: a, shape (3, 3).
    - ``input_matrix``: b, shape (3, m).
    - ``Q``: state weight, shape (6, 6), symmetric positive semi-definite.
    - ``R``: input weight, shape (m, m), symmetric positive definite.
    - ``design_velocity``: ν_r = [u, v, r] the gain is designed at, shape (3,).

    **Returns:** ``K``, shape (m, 6).

    Raises ``ValueError`` on wrong shapes, and (where values are concrete) when the pair
    is not stabilisable so that no stabilising solution exists.
    """
    damping = _checks.as_float_array(damping, "damping", (3, 3))
    input_matrix = _checks.as_float_array(input_matrix, "input_matrix", (3, None))
    m = input_matrix.shape[-1]
    Q = _checks.as_float_array(Q, "Q", (6, 6))
    R = _checks.as_float_array(R, "R", (m, m))
    design_velocity = _checks.as_float_array(design_velocity, "design_velocity", (3,))
    dtype = jnp.result_type(damping, input_matrix, Q, R, design_velocity)
    if _checks.is_concrete(Q, R):
        _checks.check_symmetric_psd(Q, "Q")
        _checks.check_symmetric_psd(R, "R", definite=True)
    k, a, b = _design(damping.astype(dtype), input_matrix.astype(dtype), Q.astype(dtype),
                      R.astype(dtype), design_velocity.astype(dtype))
    if _checks.is_concrete(k):
        kn = np.asarray(k)
        closed = np.asarray(a) - np.asarray(b) @ kn
        if not np.all(np.isfinite(kn)) or np.max(np.linalg.eigvals(closed).real) >= 0:
            raise ValueError(
                "design_gains: no stabilising LQR gain exists for this (damping, "
                "input_matrix, Q, R, design_velocity); the reference-local pair (A, B) "
                "must be stabilisable and (A, Q) detectable."
            )
    return k


@jit
def _design(damping, input_matrix, Q, R, design_velocity):
    """The design of :func:`design_gains` as one compiled program: ``(K, A, B)``.

    Called with concrete values and dispatched one operation at a time (each compiled on
    its own), the same steps made the first ``towing_tank()`` in a process take 5.6 s
    here, against 4.1 s now (both with JAX's own start-up, about 1 s). Under a
    transformation this becomes part of the caller's program.
    """
    a, b = local_open_loop(damping, input_matrix, design_velocity)
    x = solve_care(a, b, Q, R)
    return jnp.linalg.solve(R, b.T @ x), a, b
