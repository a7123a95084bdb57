"""The propagators' result type, :class:`Moments`, and the codes that say why a result
is not to be trusted (:class:`RESULTS`, after lineax's)."""

from __future__ import annotations

import dataclasses
import enum
import functools

import jax
import jax.numpy as jnp

MOMENT_FIELDS = ["mean", "cov", "reference", "result"]


class RESULTS(enum.IntEnum):
    """Why a result is invalid; ``Moments.result`` holds one per batch entry, and
    ``Moments.valid`` is ``result == RESULTS.successful``. Where several checks fail the
    first in this order is reported, except that a model's unstable or infeasible trim
    (a cause) is reported before the non-finite or out-of-range moments it leads to.

    - ``successful`` (0).
    - ``invalid_input`` (1): a value that could only be seen at run time (under ``jit``):
      a NaN or infinite velocity, duration, time or initial moment, a negative duration,
      or a time outside ``[0, plan duration]``. Every field is NaN.
    - ``too_few_squarings`` (2): the static number of doublings does not cover some
      operator's ``‖A₀‖₁ τ`` (pass a larger ``squarings``). Every field is NaN.
    - ``nonfinite`` (3): the moments overflowed (an unstable closed loop over a long
      plan); the closed form keeps the overflowed values (inf or NaN), the extended
      propagation (``linearization="mean"``) sets every field NaN.
    - ``heading_out_of_range`` (4): with ``linearization="mean"``, the mean heading
      error left ±π/2 somewhere on the internal grid: the vehicle no longer follows its
      reference. Every field is NaN.
    - ``unstable`` (5): (:class:`UncertainMoments`) some parameter node's closed loop is
      not Hurwitz, so the aggregate variance grows without bound; (:class:`VehicleModel`)
      the closed loop is not Hurwitz at some maneuver's trim.
    - ``trim_infeasible`` (6): (:class:`VehicleModel`) the actuators cannot hold some
      maneuver's trim: its feedforward leaves the actuated directions unbalanced, or
      lies outside the model's ``input_limits``.
    """

    successful = 0
    invalid_input = 1
    too_few_squarings = 2
    nonfinite = 3
    heading_out_of_range = 4
    unstable = 5
    trim_infeasible = 6


def result_code(*checks):
    """The code of the first failed check: ``checks`` are ``(ok, RESULTS member)`` pairs
    in priority order, ``ok`` boolean arrays that broadcast together. int32."""
    code = jnp.zeros((), jnp.int32)
    for ok, member in reversed(checks):
        code = jnp.where(ok, code, jnp.int32(member))
    return code


def first_failure(results, axis):
    """The highest-priority (lowest non-zero) code along ``axis``; 0 where none failed."""
    none = jnp.int32(len(RESULTS))
    worst = jnp.min(jnp.where(results == 0, none, results), axis=axis)
    return jnp.where(worst == none, 0, worst).astype(jnp.int32)


@functools.partial(jax.tree_util.register_dataclass, data_fields=MOMENT_FIELDS,
                   meta_fields=[])
@dataclasses.dataclass(frozen=True)
class Moments:
    """Error statistics at the requested times; a pytree.

    **Fields** (``...`` is the broadcast batch shape, K the number of times):

    - ``mean``: ``ē₀``, reference-local, (..., K, 6), ordered
      ``[u_e, v_e, r_e, x_e, y_e, ψ_e]``; ``y_e`` (index 4) is the cross-track error.
    - ``cov``: ``Σ₀``, (..., K, 6, 6).
    - ``reference``: the exact reference pose ``η_r = [X, Y, ψ]``, (..., K, 3).
    - ``result``: (...) int32, a :class:`RESULTS` code: 0 where the moments can be
      trusted, else which check failed (invalid run-time input, too few doublings,
      overflow, a mean heading error past ±π/2).

    **Derived** (computed on access):

    - ``valid``: (...) bool, ``result == RESULTS.successful``.
    - ``mean_global``: ``ē = J_r ē₀``, (..., K, 6) (23).
    - ``cov_global``: ``Σ = J_r Σ₀ J_rᵀ``, (..., K, 6, 6) (24).
    - ``cross_track_std``: ``sqrt(Σ₀[4, 4])``, (..., K).

    The global-frame fields are not stored: one rotation of two rows and columns is
    cheap, and storing a second (..., K, 6, 6) array would double the memory that
    :func:`propagate` writes, which bounds its speed with many output times.
    """

    mean: jax.Array
    cov: jax.Array
    reference: jax.Array
    result: jax.Array

    @property
    def valid(self) -> jax.Array:
        """``result == RESULTS.successful``, (...) bool."""
        return self.result == RESULTS.successful

    @property
    def mean_global(self) -> jax.Array:
        """``ē = J_r ē₀`` (23), (..., K, 6)."""
        return rotate_position_block(self.mean, self.reference[..., 2], matrix=False)

    @property
    def cov_global(self) -> jax.Array:
        """``Σ = J_r Σ₀ J_rᵀ`` (24), (..., K, 6, 6)."""
        return rotate_position_block(self.cov, self.reference[..., 2], matrix=True)

    @property
    def cross_track_std(self) -> jax.Array:
        """Standard deviation of the cross-track error ``y_e``, (..., K)."""
        return jnp.sqrt(jnp.maximum(self.cov[..., 4, 4], 0.0))


def rotate_position_block(x, psi, *, matrix: bool):
    """Apply ``J_r = blockdiag(I₃, J(ψ))`` (23): only indices 3, 4 rotate."""
    c, s = jnp.cos(psi), jnp.sin(psi)
    if not matrix:
        x3, x4 = x[..., 3], x[..., 4]
        return x.at[..., 3].set(c * x3 - s * x4).at[..., 4].set(s * x3 + c * x4)
    c, s = c[..., None], s[..., None]
    r3, r4 = x[..., 3, :], x[..., 4, :]
    x = x.at[..., 3, :].set(c * r3 - s * r4).at[..., 4, :].set(s * r3 + c * r4)
    c3, c4 = x[..., :, 3], x[..., :, 4]
    return x.at[..., :, 3].set(c * c3 - s * c4).at[..., :, 4].set(s * c3 + c * c4)
