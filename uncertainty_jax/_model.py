"""Vehicles defined by nonlinear body dynamics ``ν̇ = f(ν, τ; θ) + w``, linearised by autodiff.

The paper's closed form needs, per maneuver, constant coefficients ``A₀``, ``d``, ``W``
(27), (39), (43). It derives them for the linear plant ``ν̇ = aν + bτ``, but the same
assumptions (constant-velocity trims, linear feedback in reference-local coordinates)
hold for any smooth plant once it is linearised about each trim ``ν_r``:

- **feedforward** ``τ_r``: least squares on the actuated directions ``P`` of the
  controller's model ``f̂``, ``τ_r = argmin_τ ‖P f̂(ν_r, τ; θ̂)‖²`` (Gauss–Newton, exact
  in one step when ``f`` is affine in ``τ``). For the linear plant with ``P`` the rows
  that ``b̂_inv`` inverts this is ``τ_r = −b̂_inv â ν_r`` (36), (42);
- **forcing** ``d = [f(ν_r, τ_r; θ); 0]``: what the feedforward leaves unbalanced in the
  unactuated directions (39) and through the controller's model error (43);
- **Jacobians** ``∂f/∂ν``, ``∂f/∂τ`` at ``(ν_r, τ_r; θ)`` by ``jax.jacfwd``, in place of
  ``a`` and ``b`` in ``A₀`` (27);
- **gains**: one fixed ``K`` as in the paper, or scheduled: designed per trim by the LQR
  of :func:`design_gains` on the controller model's Jacobians at that trim, inside the
  same jitted, vmapped program; or, as a scheduled controller is built on board, designed
  once at the nodes of a grid of trims (``gain_grid``) and interpolated multilinearly
  between them, so that a plan pays no Riccati solve.

Everything is JAX, so it is jitted, batched over plans and differentiable in the plan
and in ``θ``. :func:`otter` is a published small craft written this way.
"""

from __future__ import annotations

import dataclasses
import functools
import warnings
from typing import Any, Callable

import jax
import jax.numpy as jnp
import numpy as np

from . import _checks
from ._dynamics import Trim, dtype_of, error_dynamics, hurwitz
from ._linalg import mv
from ._lqr import local_open_loop, solve_care
from ._vehicle import Vehicle
from ._jit import jit

#: Gauss–Newton steps of the trim's least squares (one is exact for an affine ``f``).
TRIM_STEPS = 4

_DATA = ["params", "noise", "gains", "Q", "R", "control_params", "input_limits",
         "gain_table"]
_META = ["dynamics", "num_inputs", "actuated", "name", "gain_grid"]


@functools.partial(_checks.register_validated_pytree, fields=_DATA, meta=_META)
@dataclasses.dataclass(frozen=True)
class VehicleModel:
    """A planar vehicle given by its body dynamics ``ν̇ = f(ν, τ; θ) + w`` (3-DOF).

    The kinematics are ``η̇ = J(ψ)ν`` (2) as for :class:`Vehicle`, and the controller is
    the paper's: ``τ = τ_r − K_ν ν_e − K_η0 J(ψ_r)ᵀ η_e`` (11)-(12) with the trim
    feedforward ``τ_r`` of each maneuver (see the module docstring).

    **Fields:**

    - ``dynamics``: ``f(nu, tau, params) -> nu_dot``, a JAX function of ``nu`` (3,),
      ``tau`` (m,) and the pytree ``params``, returning (3,). Static: use one function
      object (not a fresh lambda per model) so that compiled programs are shared.
    - ``params``: ``θ``, the true plant's parameters (any pytree of arrays).
    - ``noise``: ``W_ν``, (3, 3), symmetric positive semi-definite.
    - ``num_inputs``: m, the length of ``τ``.
    - ``actuated``: the directions of ``ν̇`` (indices into ``[u, v, r]``) that the
      feedforward holds; the others are the unactuated ones whose residual is the forcing
      ``d``. Default: all three (fully actuated, m = 3 needed to hold them all).
    - ``gains``: a fixed ``K`` (m, 6), as in the paper; or ``None`` to schedule the gains:
      the LQR of :func:`design_gains` with weights ``Q`` (6, 6) and ``R`` (m, m) on the
      controller model's Jacobians at each trim.
    - ``control_params``: ``θ̂``, the controller's model of the plant, used for the
      feedforward and the scheduled gains; default ``params`` (no model error).
    - ``input_limits``: ``(low, high)``, each (m,), or ``None``. A trim whose ``τ_r``
      lies outside is infeasible; :func:`simulate` saturates ``τ`` there.
    - ``name``: used in messages.
    - ``gain_grid``: with ``gains=None``, ``(u_nodes, v_nodes, r_nodes)``, each a strictly
      increasing sequence of one or more trim velocities: the scheduled gains are designed
      once, when the model is made, at every node of this grid (the LQR above, on ``θ̂``),
      stored in ``gain_table`` (n_u, n_v, n_r, m, 6), and interpolated multilinearly in
      ``ν_r`` at each trim, held constant beyond the grid's edges. A plan then costs
      little more than with fixed gains (1.1× measured on the Otter); the design's cost
      is paid once per model (and is differentiated, if the model is built inside a
      transformation of ``θ̂``).
      ``dataclasses.replace`` designs the table again for the new fields. Default
      ``None``: designed exactly at each trim.

    Leading batch axes on every array leaf (as from ``jax.vmap`` of a factory, one model
    per quadrature node) are batch axes of the model; ``noise`` says what they are.

    Every public function that takes a :class:`Vehicle` takes a model. A trim the
    actuators cannot hold sets ``RESULTS.trim_infeasible`` for that plan, and a closed
    loop that is not Hurwitz at a trim ``RESULTS.unstable``; where the values are concrete
    a warning names the maneuver.
    """

    dynamics: Callable
    params: Any
    noise: jax.Array
    num_inputs: int
    actuated: tuple | None = None
    gains: jax.Array | None = None
    Q: jax.Array | None = None
    R: jax.Array | None = None
    control_params: Any = None
    input_limits: tuple | None = None
    name: str = "VehicleModel"
    gain_grid: tuple | None = None
    gain_table: jax.Array | None = dataclasses.field(default=None, init=False, repr=False)

    #: Models add the trim's feasibility and stability to the result checks.
    checks_trims = True

    def __post_init__(self):
        name = self.name
        if not isinstance(name, str):
            raise TypeError(f"VehicleModel: name must be a str, got {type(name).__name__}")
        if not callable(self.dynamics):
            raise TypeError(f"VehicleModel {name!r}: dynamics must be callable "
                            f"f(nu, tau, params), got {type(self.dynamics).__name__}")
        m = self.num_inputs
        if isinstance(m, bool) or not isinstance(m, (int, np.integer)) or not 1 <= m <= 3:
            raise ValueError(f"VehicleModel {name!r}: num_inputs must be an int in [1, 3], "
                             f"got {m!r}")
        object.__setattr__(self, "num_inputs", int(m))
        act = tuple(range(3)) if self.actuated is None else self.actuated
        try:
            act = tuple(sorted(int(i) for i in act))
        except (TypeError, ValueError):
            raise ValueError(f"VehicleModel {name!r}: actuated must be indices into "
                             f"[u, v, r], got {self.actuated!r}") from None
        if not act or len(set(act)) != len(act) or not all(0 <= i <= 2 for i in act):
            raise ValueError(f"VehicleModel {name!r}: actuated must be distinct indices in "
                             f"{{0, 1, 2}}, got {self.actuated!r}")
        object.__setattr__(self, "actuated", act)
        if self.control_params is None:
            object.__setattr__(self, "control_params", self.params)
        if self.gain_grid is not None:
            object.__setattr__(self, "gain_grid", _check_grid(self.gain_grid, name))
            if self.gains is not None:
                raise ValueError(f"VehicleModel {name!r}: gain_grid schedules designed gains;"
                                 " give gains=None with Q and R, not fixed gains")
        self._validate()
        if self.gain_grid is not None:
            if self.batch_shape:
                raise ValueError(f"VehicleModel {name!r}: a gain_grid is designed for one "
                                 "model; build a batch of models under jax.vmap of a factory")
            object.__setattr__(self, "gain_table", _design_table(self))

    def _validate(self):
        name, m = self.name, self.num_inputs
        if not _checks.is_arraylike(self.noise):
            return  # made under a transformation (a vmapped factory): checked there
        noise = _checks.as_float_array(self.noise, "noise", (3, 3), batch=True)
        _checks.check_symmetric_psd(noise, "noise")
        object.__setattr__(self, "noise", noise)
        batch = noise.shape[:-2]
        if self.gains is None:
            if self.Q is None or self.R is None:
                raise ValueError(f"VehicleModel {name!r}: give fixed gains (m, 6), or Q "
                                 "(6, 6) and R (m, m) to schedule them per trim")
            q = _checks.as_float_array(self.Q, "Q", (6, 6), batch=True)
            r = _checks.as_float_array(self.R, "R", (m, m), batch=True)
            _checks.check_symmetric_psd(q, "Q")
            _checks.check_symmetric_psd(r, "R", definite=True)
            object.__setattr__(self, "Q", q)
            object.__setattr__(self, "R", r)
        else:
            k = _checks.as_float_array(self.gains, "gains", (m, 6), batch=True)
            _checks.check_finite(k, "gains")
            object.__setattr__(self, "gains", k)
        if self.input_limits is not None:
            try:
                lo, hi = self.input_limits
            except (TypeError, ValueError):
                raise ValueError(f"VehicleModel {name!r}: input_limits must be (low, high)"
                                 f", got {self.input_limits!r}") from None
            lo = _checks.as_float_array(lo, "input_limits[0]", (m,), batch=True)
            hi = _checks.as_float_array(hi, "input_limits[1]", (m,), batch=True)
            if _checks.is_concrete(lo, hi) and not np.all(np.asarray(lo) < np.asarray(hi)):
                raise ValueError(f"VehicleModel {name!r}: input_limits need low < high")
            object.__setattr__(self, "input_limits", (lo, hi))
        if batch:
            return  # batched models come from vmap of a checked factory
        self._check_dynamics()

    def _check_dynamics(self):
        name, m = self.name, self.num_inputs
        dtype = jnp.result_type(float)
        for label, params in (("params", self.params), ("control_params", self.control_params)):
            try:
                out = jax.eval_shape(self.dynamics, jax.ShapeDtypeStruct((3,), dtype),
                                     jax.ShapeDtypeStruct((m,), dtype), params)
            except Exception as err:  # any failure to trace is the user's function's
                raise TypeError(f"VehicleModel {name!r}: dynamics(nu (3,), tau ({m},), "
                                f"{label}) cannot be traced by JAX: "
                                f"{type(err).__name__}: {err}") from err
            if not hasattr(out, "shape") or tuple(out.shape) != (3,) \
                    or not jnp.issubdtype(out.dtype, jnp.floating):
                got = (tuple(out.shape), str(out.dtype)) if hasattr(out, "shape") \
                    else type(out).__name__
                raise ValueError(f"VehicleModel {name!r}: dynamics must return nu_dot as "
                                 f"a floating array of shape (3,), got {got}")

    @property
    def scheduled(self) -> bool:
        """True when the gains are designed per trim (``gains=None``), exactly or from
        the table on ``gain_grid``."""
        return self.gains is None

    @property
    def batch_shape(self) -> tuple:
        """The leading (batch) axes of the model's arrays."""
        return tuple(self.noise.shape[:-2])

    def check_batch(self):
        """Raise ``ValueError`` unless every array leaf has the batch axes of ``noise``."""
        batch = self.batch_shape
        for path, leaf in jax.tree_util.tree_leaves_with_path(self):
            if tuple(jnp.shape(leaf)[:len(batch)]) != batch:
                raise ValueError(f"VehicleModel {self.name!r}: every array must share the "
                                 f"batch axes {batch} of noise; "
                                 f"{jax.tree_util.keystr(path)} has shape {jnp.shape(leaf)}")

    def body(self, nu, tau):
        """The true plant's body dynamics without noise, ``f(ν, τ; θ)``."""
        return self.dynamics(nu, tau, self.params)

    def saturate(self, tau):
        """``τ`` clipped to ``input_limits`` (if any): what the actuators deliver."""
        if self.input_limits is None:
            return tau
        return jnp.clip(tau, self.input_limits[0], self.input_limits[1])

    def trim(self, velocities) -> Trim:
        """The closed loop at the trims ``velocities`` (..., 3) (unbatched model): see
        the module docstring and :class:`._dynamics.Trim`."""
        flat = velocities.reshape((-1, 3))
        trim = jax.vmap(self._trim_one)(flat)
        return jax.tree.map(lambda x: x.reshape(velocities.shape[:-1] + x.shape[1:]), trim)

    def _trim_one(self, nu_r):
        dtype = nu_r.dtype

        def held(tau):  # the actuated directions of the controller's model
            out = self.dynamics(nu_r, tau, self.control_params)
            # Static slices rather than a gather (the indices are static).
            return jnp.stack([out[i] for i in self.actuated])

        tau = jnp.zeros((self.num_inputs,), dtype)
        # Gauss–Newton (a chord method, keeping the first step's pinv, was measured
        # cheaper but converges only linearly where f is not affine in τ, and the
        # residual test below would then mark reachable trims infeasible).
        for _ in range(TRIM_STEPS):
            tau = tau - mv(jnp.linalg.pinv(jax.jacfwd(held)(tau)), held(tau))
        scale = 1.0 + jnp.max(jnp.abs(self.dynamics(nu_r, jnp.zeros_like(tau),
                                                    self.control_params)))
        ok = jnp.max(jnp.abs(held(tau))) <= jnp.sqrt(jnp.finfo(dtype).eps) * scale
        if self.input_limits is not None:
            ok = ok & jnp.all(tau >= self.input_limits[0]) & jnp.all(tau <= self.input_limits[1])
        if self.gain_table is not None:
            gains = interpolate_gains(self.gain_grid, self.gain_table.astype(dtype), nu_r)
        elif self.scheduled:
            a_hat, b_hat = jax.jacfwd(self.dynamics, argnums=(0, 1))(nu_r, tau,
                                                                    self.control_params)
            a, b = local_open_loop(a_hat, b_hat, nu_r)
            q, r = self.Q.astype(dtype), self.R.astype(dtype)
            gains = jnp.linalg.solve(r, b.T @ solve_care(a, b, q, r))
        else:
            gains = self.gains.astype(dtype)
        a_nu, b_nu = jax.jacfwd(self.dynamics, argnums=(0, 1))(nu_r, tau, self.params)
        return Trim(tau, gains, a_nu, b_nu, self.dynamics(nu_r, tau, self.params), ok)

    def feedback_bound(self, velocities) -> float:
        """Host bound on the column sums of the feedback rows of ``A₀`` over the trims
        ``velocities`` (..., 3) (concrete values): sizes the matrix exponentials."""
        vel = jnp.asarray(velocities).reshape((-1, 3))
        return float(_feedback_bound(self, vel))

    @classmethod
    def from_vehicle(cls, vehicle, *, actuated=None, name="linear"):
        """The linear :class:`Vehicle` ``ν̇ = aν + bτ`` written as a model.

        The controller's model is ``(â, b̂)`` with ``b̂`` the true ``b`` (a :class:`Vehicle`
        stores ``b̂_inv``, not ``b̂``); ``actuated`` defaults to the directions that
        ``b̂_inv`` inverts (its nonzero columns), so that the feedforward is
        ``−b̂_inv â ν_r`` whenever ``b̂_inv`` inverts those rows of ``b``.
        """
        if vehicle.batch_shape:
            raise ValueError("from_vehicle needs an unbatched Vehicle")
        if actuated is None:
            used = np.any(np.asarray(vehicle.feedforward_inverse) != 0, axis=0)
            actuated = tuple(int(i) for i in np.nonzero(used)[0])
        params = {"a": vehicle.damping, "b": vehicle.input_matrix}
        control = {"a": vehicle.model_damping, "b": vehicle.input_matrix}
        return cls(linear_dynamics, params, vehicle.noise, vehicle.num_inputs,
                   actuated=actuated, gains=vehicle.gains, control_params=control, name=name)


def _check_grid(grid, name):
    """``gain_grid`` as three tuples of floats, each strictly increasing (static data)."""
    try:
        axes = tuple(tuple(float(x) for x in np.asarray(axis, dtype=float).reshape(-1))
                     for axis in grid)
    except (TypeError, ValueError):  # TracerArrayConversionError is a TypeError
        raise ValueError(f"VehicleModel {name!r}: gain_grid must be (u_nodes, v_nodes, "
                         f"r_nodes) of concrete numbers, got {grid!r}") from None
    if len(axes) != 3 or any(len(a) == 0 for a in axes):
        raise ValueError(f"VehicleModel {name!r}: gain_grid must be three non-empty "
                         f"sequences (u_nodes, v_nodes, r_nodes), got {grid!r}")
    for label, a in zip("uvr", axes):
        if not np.all(np.isfinite(a)) or np.any(np.diff(a) <= 0):
            raise ValueError(f"VehicleModel {name!r}: gain_grid's {label} nodes must be "
                             f"finite and strictly increasing, got {list(a)}")
    return axes


def _design_table(model):
    """The LQR gains at every node of ``model.gain_grid``: (n_u, n_v, n_r, m, 6)."""
    exact = object.__new__(VehicleModel)
    for f in dataclasses.fields(VehicleModel):
        object.__setattr__(exact, f.name, getattr(model, f.name))
    object.__setattr__(exact, "gain_grid", None)
    dtype = dtype_of(model.control_params, float)
    nodes = jnp.stack(jnp.meshgrid(*(jnp.asarray(a, dtype) for a in model.gain_grid),
                                   indexing="ij"), axis=-1)
    table = trim_jit(exact, nodes).gains
    if _checks.is_concrete(table) and not np.all(np.isfinite(np.asarray(table))):
        bad = np.argwhere(~np.all(np.isfinite(np.asarray(table)), axis=(-2, -1)))[0]
        node = np.asarray(nodes)[tuple(bad)]
        raise ValueError(f"VehicleModel {model.name!r}: no LQR gain at the gain_grid node "
                         f"ν_r = {np.array2string(node, precision=4)} (the linearised pair "
                         "is not stabilisable there); move the grid inside the envelope")
    return table


def interpolate_gains(grid, table, nu_r):
    """Multilinear interpolation of ``table`` (n_u, n_v, n_r, ...) on ``grid`` at ``ν_r``
    (3,), holding the edge values beyond the grid (as a scheduled controller clamps its
    scheduling variables).

    Written as hat-function weights on every node contracted with the table (one matrix
    product over a batch of trims) rather than as gathers: XLA fuses gathers into the
    gains' consumers and redoes them for every element of every product.
    """
    weights = None
    for axis, nodes in enumerate(grid):
        at = np.asarray(nodes)
        if at.size == 1:
            w = jnp.ones((1,), nu_r.dtype)
        else:
            x = jnp.clip(nu_r[axis], at[0], at[-1])
            gaps = np.diff(at)
            left = np.concatenate([[np.inf], gaps])  # width of the interval below a node
            right = np.concatenate([gaps, [np.inf]])  # and above it
            dx = x - jnp.asarray(at, nu_r.dtype)
            w = jnp.maximum(0.0, 1.0 - jnp.where(dx >= 0, dx / right, -dx / left))
        weights = w if weights is None else (weights[..., None] * w).reshape(-1)
    flat = table.reshape((weights.shape[0], -1))
    return (weights @ flat).reshape(table.shape[3:])


def linear_dynamics(nu, tau, params):
    """``ν̇ = a ν + b τ`` with ``params = {"a": (3, 3), "b": (3, m)}`` (1)."""
    return mv(params["a"], nu) + mv(params["b"], tau)


def _feedback_column_sums(a0):
    """The largest column sum of ``|A₀|``'s feedback rows (the first three)."""
    return jnp.max(jnp.sum(jnp.abs(a0[..., :3, :]), -2), initial=0.0)


@jit
def _feedback_bound(model, velocities):
    def rows(one):
        return _feedback_column_sums(error_dynamics(one, velocities)[0])

    batch = model.batch_shape
    if not batch:
        return rows(model)
    size = int(np.prod(batch))
    flat = jax.tree.map(lambda x: x.reshape((size,) + x.shape[len(batch):]), model)
    return jnp.max(jax.lax.map(rows, flat))


@jax.tree_util.register_dataclass
@dataclasses.dataclass(frozen=True)
class TrimmedPlans:
    """A :class:`VehicleModel` with its trims already found, for one batch of plans.

    The closed form's host path (concrete values) finds every trim once, tests it
    (Hurwitz, feasibility) and bounds ``A₀`` for the doublings, all in one program
    (:func:`trimmed_plans`); the propagation then reads the trims instead of finding them
    again, and does no stability test of its own. ``trims`` has the plans' batch axes
    and then the maneuvers'; ``noise``, the model's, the plans' batch axes.
    """

    trims: Trim
    noise: jax.Array

    checks_trims = True

    @property
    def batch_shape(self) -> tuple:
        return self.trims.ok.shape[:-1]

    def check_batch(self):
        pass

    def trim(self, velocities) -> Trim:
        """The stored trims (of the plan whose ``velocities`` these are)."""
        return self.trims


@jit
def _trimmed(model, velocities):
    trim = model.trim(velocities)
    a0, _, _ = error_dynamics(model, velocities, trim)
    bound = _feedback_column_sums(a0)
    gains = jnp.broadcast_to(trim.gains, velocities.shape[:-1] + trim.gains.shape[-2:])
    return trim._replace(gains=gains, stable=hurwitz(a0)), bound


def trimmed_plans(model, velocities):
    """``(TrimmedPlans, feedback bound)`` for an unbatched model at the concrete
    ``velocities`` (P..., M, 3): see :class:`TrimmedPlans` and
    :meth:`VehicleModel.feedback_bound`."""
    velocities = jnp.asarray(velocities, dtype_of(model, velocities))
    trims, bound = _trimmed(model, velocities)
    noise = jnp.broadcast_to(model.noise, velocities.shape[:-2] + model.noise.shape)
    return TrimmedPlans(trims, noise), float(bound)


def check_vehicle(vehicle, where, *, unbatched=False):
    """Raise ``TypeError`` unless ``vehicle`` is a :class:`Vehicle` or a
    :class:`VehicleModel` (unbatched where asked)."""
    if not isinstance(vehicle, (Vehicle, VehicleModel)):
        raise TypeError(f"{where}: vehicle must be a uncertainty_jax.Vehicle or "
                        f"VehicleModel, got {type(vehicle).__name__}")
    if unbatched and vehicle.batch_shape:
        raise TypeError(f"{where}: vehicle must be one (unbatched) Vehicle or "
                        f"VehicleModel, got batch shape {vehicle.batch_shape}")


@jit
def trim_jit(model, velocities):
    """``model.trim(velocities)`` as one compiled program (for host-side callers)."""
    return model.trim(velocities)


@jit
def _trim_report(model, velocities):
    trim = model.trim(velocities)
    a0, _, _ = error_dynamics(model, velocities, trim)
    return trim.ok, hurwitz(a0), trim.tau


def warn_trims(vehicle, plan, failed, where):
    """Warn, naming the plan and maneuver, where a model's trim cannot be held or its
    closed loop is not Hurwitz, among the plans that ``failed()`` marks (host, concrete
    values only; the result codes say the same under ``jit``). ``failed`` is called only
    for a model, so that a linear :class:`Vehicle` pays nothing."""
    if not vehicle.checks_trims or vehicle.batch_shape:
        return
    failed = failed()
    leaves = (failed, plan.velocities, plan.durations, *jax.tree.leaves(vehicle))
    if not _checks.is_concrete(*leaves):
        return
    failed = np.asarray(failed)
    if not failed.any():
        return
    m = plan.num_maneuvers
    vel = np.broadcast_to(np.asarray(plan.velocities), failed.shape + (m, 3))[failed]
    dur = np.broadcast_to(np.asarray(plan.durations), failed.shape + (m,))[failed]
    where_idx = np.argwhere(failed)
    ok, stable, tau = (np.asarray(x) for x in _trim_report(vehicle, jnp.asarray(vel)))
    bad = (~ok | ~stable) & (dur > 0)
    rows = np.nonzero(bad.any(-1))[0]
    if rows.size == 0:
        return
    i = rows[0]
    j = int(np.nonzero(bad[i])[0][0])
    plan_idx = tuple(int(v) for v in where_idx[i])
    why = ("the actuators cannot hold it (feedforward "
           f"{np.array2string(tau[i, j], precision=4)}"
           + (f", limits {np.asarray(vehicle.input_limits[0]).tolist()} to "
              f"{np.asarray(vehicle.input_limits[1]).tolist()}" if vehicle.input_limits else "")
           + "; RESULTS.trim_infeasible)") if not ok[i, j] else \
        "its closed loop is not Hurwitz (RESULTS.unstable)"
    more = f"; {rows.size} plans in all" if rows.size > 1 else ""
    warnings.warn(f"{where}: VehicleModel {vehicle.name!r}, plan {plan_idx}, maneuver {j} "
                  f"(ν_r = {np.array2string(vel[i, j], precision=4)}): {why}; that plan "
                  f"is marked invalid{more}", RuntimeWarning, stacklevel=3)
