"""Per-maneuver error dynamics in reference-local coordinates (paper §III.B, §IV)."""

from __future__ import annotations

import jax.numpy as jnp

from ._lqr import s_nu


def error_dynamics(vehicle, velocities):
    """Constant coefficients of ``ė₀ = A₀ e₀ + d + w`` for each maneuver (27), (40), (43).

    - ``A₀ = [[a − b K_ν, −b K_η0], [I₃, S_ν(ν_r)ᵀ]]`` (27)-(29);
    - ``d = [(a − b b̂_inv â) ν_r ; 0]``, the forcing from underactuation (39) and from the
      controller's model error (43);
    - ``W = blockdiag(W_ν, 0)`` (31).

    **Arguments:** ``vehicle`` (unbatched :class:`Vehicle`), ``velocities`` (..., 3).

    **Returns:** ``(A₀, d, W)`` with shapes (..., 6, 6), (..., 6) and (6, 6).
    """
    dtype = jnp.result_type(vehicle.damping, vehicle.input_matrix, vehicle.gains,
                            vehicle.noise, vehicle.feedforward_inverse,
                            vehicle.model_damping, velocities)
    a = vehicle.damping.astype(dtype)
    b = vehicle.input_matrix.astype(dtype)
    k = vehicle.gains.astype(dtype)
    velocities = velocities.astype(dtype)
    top = jnp.concatenate([a - b @ k[:, :3], -b @ k[:, 3:]], axis=-1)  # (3, 6)
    batch = velocities.shape[:-1]
    top = jnp.broadcast_to(top, batch + (3, 6))
    eye = jnp.broadcast_to(jnp.eye(3, dtype=dtype), batch + (3, 3))
    bottom = jnp.concatenate([eye, jnp.swapaxes(s_nu(velocities), -1, -2)], axis=-1)
    a0 = jnp.concatenate([top, bottom], axis=-2)
    mismatch = a - b @ (vehicle.feedforward_inverse.astype(dtype)
                        @ vehicle.model_damping.astype(dtype))
    d_nu = velocities @ mismatch.T
    d = jnp.concatenate([d_nu, jnp.zeros_like(d_nu)], axis=-1)
    w = jnp.zeros((6, 6), dtype).at[:3, :3].set(vehicle.noise.astype(dtype))
    return a0, d, w
