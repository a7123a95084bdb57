"""The vehicle: true plant (1)-(2) and its linear full-state feedback controller."""

from __future__ import annotations

import dataclasses
import functools

import jax
import jax.numpy as jnp
import numpy as np

from . import _checks
from ._dynamics import Trim
from ._linalg import mv
from ._lqr import design_gains

_FIELDS = ["damping", "input_matrix", "noise", "gains", "feedforward_inverse", "model_damping"]


@functools.partial(_checks.register_validated_pytree, fields=_FIELDS)
@dataclasses.dataclass(frozen=True)
class Vehicle:
    """A planar vehicle under linear full-state feedback (paper §II).

    True plant (1): ``ν̇ = a ν + b τ + w_ν`` with white noise of intensity ``W_ν``.
    Controller (11)-(12), (36), (42):
    ``τ = −K_ν ν_e − K_η0 J(ψ_r)ᵀ η_e − b̂_inv â ν_r``.

    **Fields** (leading batch axes are allowed, e.g. one vehicle per quadrature node):

    - ``damping``: true a, shape (3, 3).
    - ``input_matrix``: true b, shape (3, m); m < 3 is an underactuated vehicle (§IV.A).
    - ``noise``: ``W_ν``, shape (3, 3), symmetric positive semi-definite.
    - ``gains``: ``K = [K_ν | K_η0]``, shape (m, 6), designed in reference-local
      coordinates (see :func:`design_gains`).
    - ``feedforward_inverse``: ``b̂_inv``, shape (m, 3), (36).
    - ``model_damping``: the controller's ``â``, shape (3, 3); defaults to ``damping``
      (no model error). A different ``â`` or ``b̂_inv`` gives the forcing of (43).

    It is a pytree whose six fields are leaves, so it passes through ``jit``/``vmap``.
    """

    damping: jax.Array
    input_matrix: jax.Array
    noise: jax.Array
    gains: jax.Array
    feedforward_inverse: jax.Array
    model_damping: jax.Array | None = None

    def __post_init__(self):
        values = [getattr(self, f) for f in _FIELDS[:-1]]
        if self.model_damping is None:
            object.__setattr__(self, "model_damping", self.damping)
        # Only numeric inputs are converted and checked (JAX's own rebuilds bypass this).
        if not all(_checks.is_arraylike(v) and not isinstance(v, int) for v in values):
            return
        cvt = functools.partial(_checks.as_float_array, batch=True)
        b = cvt(self.input_matrix, "input_matrix", (3, None))
        m = b.shape[-1]
        if m < 1:
            raise ValueError("input_matrix must have at least one column, got shape (3, 0)")
        fields = {
            "damping": cvt(self.damping, "damping", (3, 3)),
            "input_matrix": b,
            "noise": cvt(self.noise, "noise", (3, 3)),
            "gains": cvt(self.gains, "gains", (m, 6)),
            "feedforward_inverse": cvt(self.feedforward_inverse, "feedforward_inverse", (m, 3)),
            "model_damping": cvt(self.model_damping, "model_damping", (3, 3)),
        }
        for name, value in fields.items():
            object.__setattr__(self, name, value)
            _checks.check_finite(value, name)
        _checks.check_symmetric_psd(fields["noise"], "noise")

    #: The linear plant needs no per-trim checks (see :func:`._dynamics.trim_checks`).
    checks_trims = False

    @property
    def num_inputs(self) -> int:
        """m, the number of control inputs."""
        return self.input_matrix.shape[-1]

    @property
    def batch_shape(self) -> tuple:
        """The leading (batch) axes of the fields, e.g. one vehicle per quadrature node."""
        return tuple(self.damping.shape[:-2])

    def check_batch(self):
        """Raise ``ValueError`` unless every field has the same batch axes."""
        batch = self.batch_shape
        for name in ("input_matrix", "noise", "gains", "feedforward_inverse", "model_damping"):
            if tuple(getattr(self, name).shape[:-2]) != batch:
                raise ValueError(
                    f"vehicle fields must share one batch shape: damping has {batch}, "
                    f"{name} has {tuple(getattr(self, name).shape[:-2])}")

    def body(self, nu, tau):
        """The plant's body dynamics without noise, ``ν̇ = a ν + b τ`` (1)."""
        return mv(self.damping, nu) + mv(self.input_matrix, tau)

    def feedback_bound(self, velocities) -> float:
        """Host bound on the column sums of the feedback rows ``[a − bK_ν, −bK_η0]`` of
        ``A₀`` (concrete values; the same at every trim): sizes the matrix exponentials."""
        k = np.asarray(self.gains, np.float64)
        b = np.asarray(self.input_matrix, np.float64)
        a = np.asarray(self.damping, np.float64)
        top = np.concatenate([a - b @ k[..., :, :3], -b @ k[..., :, 3:]], axis=-1)
        return float(np.max(np.abs(top).sum(-2), initial=0.0))

    def saturate(self, tau):
        """The actuators' limits on ``τ``: none for the linear plant."""
        return tau

    def trim(self, velocities) -> Trim:
        """The closed loop at the trims ``velocities`` (..., 3) (unbatched vehicle):
        feedforward ``τ_r = −b̂_inv â ν_r`` (36), (42), the fixed gains, ``(a, b)`` and the
        forcing ``(a − b b̂_inv â) ν_r`` (39), (43); see :class:`._dynamics.Trim`."""
        b_inv, a_hat = self.feedforward_inverse, self.model_damping
        tau = -mv(b_inv, mv(a_hat, velocities))
        mismatch = self.damping - self.input_matrix @ (b_inv @ a_hat)
        return Trim(tau, self.gains, self.damping, self.input_matrix,
                    velocities @ mismatch.T, jnp.ones(velocities.shape[:-1], bool))


def towing_tank(noise=None) -> Vehicle:
    """The underactuated towing-tank vehicle of Section V, with its LQR gains.

    - ``a = diag(−0.0357, −0.3, −0.286)``; ``b = [[0.0636, 0], [0, 0.05], [0, −0.156]]``
      (throttle and rudder; sway unactuated) (46).
    - ``W_ν = 10⁻³ I₃`` unless ``noise`` is given (a scalar multiplies I₃, or a 3×3 matrix).
    - ``K``: LQR with ``Q = I₆``, ``R = 0.01 I₂`` at ``ν_r = [0.3, 0, 0]``.
    - ``b_inv`` (47): the inverses of the first and third rows of b,
      ``[[1/0.0636, 0, 0], [0, 0, −1/0.156]]`` (the paper prints these rounded, 15.7 and −6.42).
    """
    a = jnp.diag(jnp.asarray([-0.0357, -0.3, -0.286]))
    b = jnp.asarray([[0.0636, 0.0], [0.0, 0.05], [0.0, -0.156]])
    if noise is None:
        noise = 1e-3
    noise = jnp.asarray(noise, dtype=a.dtype)
    if noise.ndim == 0:
        noise = noise * jnp.eye(3, dtype=a.dtype)
    gains = design_gains(a, b, jnp.eye(6), 0.01 * jnp.eye(2), jnp.asarray([0.3, 0.0, 0.0]))
    b_inv = jnp.asarray([[1.0 / 0.0636, 0.0, 0.0], [0.0, 0.0, -1.0 / 0.156]])
    return Vehicle(a, b, noise, gains, b_inv)


def towing_tank_estimated(node, relative_std=0.2, noise=1e-5) -> Vehicle:
    """The towing-tank vehicle with its controller designed on an estimated plant (Fig. 4).

    The three nonzero entries of b̂ are ``b_ij (1 + relative_std · node_k)``, so a
    standard-normal ``node`` (shape (3,)) gives ``b̂_ij ~ N(b_ij, (relative_std · b_ij)²)``
    as in §V. The controller (LQR gains, ``b̂_inv``) is designed on (a, b̂); the true plant
    stays (a, b). ``noise`` is ``W_ν = noise · I₃`` (10⁻⁵ in Fig. 4).

    Written in JAX, for use as ``make_vehicle`` in :func:`propagate_uncertain`.
    """
    node = jnp.asarray(node)
    a = jnp.diag(jnp.asarray([-0.0357, -0.3, -0.286], node.dtype))
    b = jnp.asarray([[0.0636, 0.0], [0.0, 0.05], [0.0, -0.156]], node.dtype)
    scale = 1.0 + relative_std * node
    b_hat = b.at[0, 0].multiply(scale[0]).at[1, 1].multiply(scale[1]).at[2, 1].multiply(scale[2])
    gains = design_gains(a, b_hat, jnp.eye(6, dtype=node.dtype),
                         0.01 * jnp.eye(2, dtype=node.dtype),
                         jnp.asarray([0.3, 0.0, 0.0], node.dtype))
    b_inv = jnp.zeros((2, 3), node.dtype).at[0, 0].set(1.0 / b_hat[0, 0]).at[1, 2].set(
        1.0 / b_hat[2, 1])
    return Vehicle(a, b, noise * jnp.eye(3, dtype=node.dtype), gains, b_inv)
