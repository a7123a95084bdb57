"""Motion plans made of trim maneuvers, and their exact reference trajectory."""

from __future__ import annotations

import dataclasses
import functools

import jax
import jax.numpy as jnp
import numpy as np

from . import _checks


@functools.partial(_checks.register_validated_pytree, fields=["velocities", "durations"])
@dataclasses.dataclass(frozen=True)
class Plan:
    """A sequence of constant-velocity (trim) maneuvers; leading axes batch plans.

    **Fields:**

    - ``velocities``: reference body velocities ``ν_r = [u_r, v_r, r_r]`` per maneuver,
      shape (..., M, 3).
    - ``durations``: seconds, shape (..., M), each >= 0. Zero-duration maneuvers are
      exact no-ops (``e^{A₀·0} = I``), so ragged batches are padded with them at the end.

    The leading (batch) axes of the two fields broadcast against each other. The
    reference starts at the origin heading along +X.
    """

    velocities: jax.Array
    durations: jax.Array

    def __post_init__(self):
        if not all(_checks.is_arraylike(v) and not isinstance(v, int)
                   for v in (self.velocities, self.durations)):
            return
        vel = _checks.as_float_array(self.velocities, "velocities", (None, 3), batch=True)
        dur = _checks.as_float_array(self.durations, "durations", (None,), batch=True)
        if vel.shape[-2] != dur.shape[-1]:
            raise ValueError(
                f"velocities and durations disagree on the number of maneuvers: "
                f"velocities has shape {tuple(vel.shape)} (M={vel.shape[-2]}), durations "
                f"has shape {tuple(dur.shape)} (M={dur.shape[-1]})"
            )
        if vel.shape[-2] < 1:
            raise ValueError("a plan needs at least one maneuver (M >= 1)")
        try:
            np.broadcast_shapes(vel.shape[:-2], dur.shape[:-1])
        except ValueError:
            raise ValueError(
                f"the batch axes of velocities {tuple(vel.shape[:-2])} and durations "
                f"{tuple(dur.shape[:-1])} do not broadcast"
            ) from None
        _checks.check_finite(vel, "velocities")
        if _checks.is_concrete(dur):
            d = np.asarray(dur)
            if not np.all(np.isfinite(d)):
                raise ValueError("durations contains NaN or infinite values")
            if np.any(d < 0):
                raise ValueError(f"durations must be >= 0, got minimum {d.min():.6g}")
        object.__setattr__(self, "velocities", vel)
        object.__setattr__(self, "durations", dur)

    @property
    def batch_shape(self) -> tuple:
        return tuple(np.broadcast_shapes(self.velocities.shape[:-2], self.durations.shape[:-1]))

    @property
    def num_maneuvers(self) -> int:
        return self.durations.shape[-1]

    @property
    def total_duration(self) -> jax.Array:
        """Plan duration in seconds, shape (...)."""
        return jnp.sum(self.durations, axis=-1)


def paper_plan() -> Plan:
    """Plan (48): straight, turn at 0.25 rad/s, straight; 10 s each at 0.3 m/s."""
    return Plan(
        jnp.asarray([[0.3, 0.0, 0.0], [0.3, 0.0, 0.25], [0.3, 0.0, 0.0]]),
        jnp.asarray([10.0, 10.0, 10.0]),
    )


def rotation(psi):
    """``J(ψ)`` of (2): rotation about z, shape (..., 3, 3)."""
    c, s = jnp.cos(psi), jnp.sin(psi)
    z, o = jnp.zeros_like(psi), jnp.ones_like(psi)
    return jnp.stack(
        [jnp.stack([c, -s, z], -1), jnp.stack([s, c, z], -1), jnp.stack([z, z, o], -1)], -2
    )


def _sinc(x):
    # Unnormalised sin(x)/x; jnp.sinc carries an exact derivative rule at 0.
    return jnp.sinc(x / jnp.pi)


def arc(velocity, tau):
    """Pose reached from the origin, heading 0, after ``tau`` seconds at ``velocity``.

    Integrates ``η̇ = J(ψ) ν_r`` (5) in closed form: a straight line when ``r = 0``,
    a circular arc otherwise, written with ``sin(x)/x`` so that it is smooth (and
    differentiable) through ``r = 0``.

    **Arguments:** ``velocity`` (..., 3), ``tau`` (...). **Returns:** pose (..., 3).
    """
    u, v, r = velocity[..., 0], velocity[..., 1], velocity[..., 2]
    x = r * tau
    s = tau * _sinc(x)  # sin(rτ)/r
    c = tau * 0.5 * x * _sinc(0.5 * x) ** 2  # (1 − cos rτ)/r
    return jnp.stack([u * s - v * c, u * c + v * s, x], axis=-1)


def compose(pose, local):
    """Pose ``local`` expressed in the frame of ``pose``, mapped to the global frame."""
    c, s = jnp.cos(pose[..., 2]), jnp.sin(pose[..., 2])
    return jnp.stack(
        [
            pose[..., 0] + c * local[..., 0] - s * local[..., 1],
            pose[..., 1] + s * local[..., 0] + c * local[..., 1],
            pose[..., 2] + local[..., 2],
        ],
        axis=-1,
    )


def start_poses(velocities, durations):
    """Reference pose at the start of every maneuver, shape (..., M, 3).

    Headings are a cumulative sum of ``r_r T``; positions a cumulative sum of each arc's
    chord rotated by the heading at its start. No integration and no loop.
    """
    ends_local = arc(velocities, durations)  # (..., M, 3) chord of each maneuver
    psi0 = jnp.cumsum(ends_local[..., 2], axis=-1) - ends_local[..., 2]
    c, s = jnp.cos(psi0), jnp.sin(psi0)
    dx = c * ends_local[..., 0] - s * ends_local[..., 1]
    dy = s * ends_local[..., 0] + c * ends_local[..., 1]
    x0 = jnp.cumsum(dx, axis=-1) - dx
    y0 = jnp.cumsum(dy, axis=-1) - dy
    return jnp.stack([x0, y0, psi0], axis=-1)
