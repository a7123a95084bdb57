"""The nonlinear closed loop, and its drift in reference-local coordinates.

This is the model the Monte Carlo integrates (:func:`closed_loop_drift`, global frame)
and the one the extended propagation linearises (:func:`local_drift`, by forward mode),
so that both follow one definition of the plant and the controller.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp

from ._linalg import mv


def closed_loop_drift(vehicle, trim, nu_r, pose_r, state):
    """Drift of (1)-(2) under controller (11)-(12), (36), (42), in the global frame.

    ``state = [ν, η]`` (6,); ``trim`` the maneuver's :class:`._dynamics.Trim` (one
    maneuver: ``trim.at(j)``); ``nu_r`` (3,) and ``pose_r`` (3,) are the reference
    velocity and pose at that instant. The plant is ``ν̇ = f(ν, τ)`` (``aν + bτ`` for a
    :class:`Vehicle`), ``η̇ = J(ψ)ν`` with the true rotation, and
    ``τ = τ_r − K_ν(ν − ν_r) − K_η0 J(ψ_r)ᵀ(η − η_r)``, ``τ_r = −b̂_inv â ν_r`` for a
    :class:`Vehicle`; a model with ``input_limits`` saturates ``τ`` there.
    """
    nu, eta = state[:3], state[3:]
    # Products as broadcast-reduces (``_linalg.mv``) and rotations written out: under
    # vmap a batched ``@`` of these tiny matrices is one library call per matrix on XLA's
    # CPU backend, and this drift is evaluated at every step of every path or plan.
    return _drift(vehicle, trim, nu_r, nu, eta, _rotate(-pose_r[2], eta - pose_r))


def _drift(vehicle, trim, nu_r, nu, eta, e_local):
    """:func:`closed_loop_drift` given the pose error in the reference's frame,
    ``e_local = J(ψ_r)ᵀ(η − η_r)``."""
    k = trim.gains
    tau = -mv(k[:, :3], nu - nu_r) - mv(k[:, 3:], e_local) + trim.tau
    nu_dot = vehicle.body(nu, vehicle.saturate(tau))
    return jnp.concatenate([nu_dot, _rotate(eta[2], nu)])


def _rotate(psi, x):
    """``J(ψ) x`` of (2) for one 3-vector (each element of ``x`` sliced once: this is
    traced dozens of times in the extended scan's step)."""
    c, s = jnp.cos(psi), jnp.sin(psi)
    x0, x1 = x[0], x[1]
    return jnp.stack([c * x0 - s * x1, s * x0 + c * x1, x[2]])


def local_drift(vehicle, trim, nu_r, e):
    """``F`` of ``ė₀ = F(e₀) + w``: the exact (nonlinear) reference-local error dynamics of
    one maneuver, from :func:`closed_loop_drift`.

    The local error ``e₀ = [ν − ν_r, J(ψ_r)ᵀ(η − η_r)]`` obeys, with ``dJ(ψ_r)ᵀ/dt =
    −r_r E J(ψ_r)ᵀ`` (``E`` the generator of planar rotations),

        ν̇_e = f_ν,       ε̇ = J(ψ_r)ᵀ(f_η − η̇_r) − r_r E ε,

    and the frame is invariant, so ``F`` is evaluated with the reference at the origin
    (``η_r = 0``). ``F`` does not depend on time within a maneuver. Its Jacobian at
    ``e₀ = 0`` is the paper's ``A₀`` (27) and ``F(0) = d`` (39), (43).

    **Arguments:** ``vehicle`` (unbatched), ``trim`` (one maneuver's), ``nu_r`` (3,),
    ``e`` (6,). **Returns:** (6,).
    """
    # closed_loop_drift with the reference at the origin, where J(ψ_r)ᵀ(η − η_r) = η.
    eps = e[3:]
    f = _drift(vehicle, trim, nu_r, nu_r + e[:3], eps, eps)
    rotating = nu_r[2] * jnp.stack([-eps[1], eps[0], jnp.zeros_like(eps[0])])
    return jnp.concatenate([f[:3], f[3:] - nu_r - rotating])


def local_jacobian_t(vehicle, trim, nu_r, e):
    """``(∂F/∂e₀)ᵀ`` at ``e`` (6, 6), by forward-mode autodiff of :func:`local_drift`,
    in the layout forward mode makes it: row ``i`` is the derivative along ``e_i``. (The
    extended step needs the transpose anyway; taken as ``jax.jacfwd``'s columns, XLA
    repeated the transpose inside each product that used it.)"""
    basis = jnp.eye(e.shape[-1], dtype=e.dtype)
    return jax.vmap(lambda v: jax.jvp(lambda x: local_drift(vehicle, trim, nu_r, x), (e,),
                                      (v,))[1])(basis)


#: The error states that the velocity over ground depends on (:func:`local_velocity`):
#: ``u_e, v_e, ψ_e``.
VELOCITY_STATES = (0, 1, 5)

#: Those that the position error and the velocity over ground depend on: all but the
#: yaw rate. The extended propagation returns the third moments of these only
#: (:func:`risk_block`), which are all that the position's cumulants take
#: (:func:`._crossings.position_cumulants`).
RISK_STATES = (0, 1, 3, 4, 5)


def risk_block(kappa):
    """The block of the third moments ``kappa`` (..., 6, 6, 6) on the states
    :data:`RISK_STATES`: (..., 5, 5, 5) (as slices, not a gather: it runs inside the
    extended scan)."""
    for axis in (-3, -2, -1):
        kappa = jnp.concatenate([jax.lax.slice_in_dim(kappa, 0, 2, axis=axis),
                                 jax.lax.slice_in_dim(kappa, 3, 6, axis=axis)], axis)
    return kappa


def local_velocity(nu_r, e):
    """The vehicle's velocity over ground in the reference frame, ``R(ψ_e)(ν_r + ν_e)``
    restricted to x, y (2,); the global velocity is ``J(ψ_r)`` times it."""
    return ground_velocity(nu_r, velocity_states(e))


def velocity_states(e):
    """``e``'s states :data:`VELOCITY_STATES` (..., 3) (as slices, not a gather)."""
    return jnp.concatenate([e[..., i:i + 1] for i in VELOCITY_STATES], -1)


def ground_velocity(nu_r, q):
    """:func:`local_velocity` as a function of the states it depends on,
    ``q = (u_e, v_e, ψ_e)`` (:data:`VELOCITY_STATES`)."""
    c, s = jnp.cos(q[2]), jnp.sin(q[2])
    u, v = nu_r[0] + q[0], nu_r[1] + q[1]
    return jnp.stack([c * u - s * v, s * u + c * v])


def velocity_jacobian(nu_r, e):
    """``∂v/∂e`` at ``e`` (2, 6): the Jacobian of the velocity over ground
    (:func:`local_velocity`), forward mode in the three states it depends on."""
    jac = jax.jacfwd(ground_velocity, argnums=1)(nu_r, velocity_states(e))  # (2, 3)
    zero = jnp.zeros_like(jac[:, 0])
    return jnp.stack([jac[:, VELOCITY_STATES.index(i)] if i in VELOCITY_STATES else zero
                      for i in range(6)], -1)  # columns as slices, not a scatter
