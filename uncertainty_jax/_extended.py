"""Moments linearised about the nonlinear mean path (an extended, EKF-style propagation),
with the third central moments that the drift's curvature makes (a Gaussian closure at
fourth order).

The paper linearises the error dynamics about the reference, ``e₀ = 0``. In a turn the
mean error is not small (the towing tank's mean heading error reaches 0.23 rad in plan
(48)), and that linearisation then misplaces the mean path and the covariance. Here
instead, per maneuver, with ``F`` the exact local drift (:func:`._nonlinear.local_drift`),
``A(e) = ∂F/∂e`` by forward-mode autodiff, ``H = ∂²F/∂e²`` and ``μ = m + δ`` the mean:

    ṁ = F(m),        δ̇ = A(μ) δ + c,     c = ½ tr(∂²F(μ) Σ),        cf. (32), (40)
    Σ̇ = (A(μ) + D) Σ + Σ (A(μ) + D)ᵀ + W + G + Gᵀ,
        D = ½ ∂³F(μ) : Σ,      G_ib = ½ H_ide(μ) κ_deb,
    κ̇_abc = Sym₃(A_ad κ_dbc + H_ade Σ_db Σ_ec),           E[e₀] = μ = m + δ

``m`` follows the noise-free nonlinear closed loop, and ``δ`` is the shift of the mean
that the spread itself causes through the drift's curvature (``E[F(e)] ≈ F(μ) +
½ tr(∂²F Σ)``). The covariance is linearised about the mean, with two terms of the next
order in the noise: the cubic part of the drift (the expected Jacobian ``E[∂F/∂e] ≈ A +
½ ∂³F : Σ``) and the third central moments ``κ = E[xxx]`` (``x = e₀ − μ``), which the
quadratic part of the drift makes of a Gaussian spread, and which feed back into the
covariance through the same curvature. Fourth cumulants are left out (moments closed as
Gaussian's at fourth order), so the equations are consistent to fourth order in the
noise's amplitude (the small-noise expansion; N. G. van Kampen, *Stochastic Processes
in Physics and Chemistry*, ch. X; the cumulant-neglect closure, e.g. R. Grima, J. Chem.
Phys. 136, 154105, 2012). Without ``κ`` and ``D`` (the mean correction alone, before
2026-12-18) the along-track std was up to 7 % short of the nonlinear Monte Carlo on a
straight leg of the 0.35 rad/s plan, where the mean error is zero and the linearisation
is the paper's: the products of two error states (``ψ_e·v_e`` in the kinematics) force
it, which a Gaussian closure of the covariance alone cannot see (third moments of a
Gaussian vanish). With them, within 1.3 % on every state of the benchmark's plans
(``benchmarks/README.md``, ``fidelity.py``). At ``W → 0`` all three corrections vanish
(in proportion to ``W``) and the moments are the noise-free path's linearisation.

The transition rule (44)-(45) between maneuvers is exact for the nonlinear loop too
(``δ``, ``Σ`` and ``κ`` do not jump). At ``m ≡ 0`` (a straight plan without model
error) the covariance is the paper's plus the closure's share, which the ODEs have; the
mean is not the paper's either, by ``δ``: the heading's spread alone shortens the
progress (``cos ψ_e < 1``), by about ``½ u_r Σ_ψψ`` per second before the feedback.
``linearization="sigma"`` takes the statistical linearisation for ``A`` instead, about
``m``, without ``κ`` and ``D``.

**Discretisation**, on a grid of steps of length ``h``, each step within one maneuver
(of constant ``A₀``, ``d``), exact for the linear part and stiffly stable:

- mean, exponential Heun on ``MEAN_SUBSTEPS`` sub-steps of length ``k = h/S``: with
  ``N(e) = F(e) − A₀e − d``, ``Φ = e^{A₀k}`` and ``G = ∫₀^k e^{A₀s} ds``,
  ``m* = Φm + G(d + N(m))`` and ``m⁺ = Φm + G(d + ½(N(m) + N(m*)))``, the step's
  midpoint after half of them (the sub-steps resolve a fast loop's transient after a
  maneuver end, which one step of a coarse grid did not);
- covariance, splitting ``A(m) = A₀ + ΔA``: the exact reference-linear flow over half
  a step, ``Σ ← Φ½ΣΦ½ᵀ + Q½`` (the operators of ``_transition`` over ``h/2``), then
  ``Σ ← BΣBᵀ`` with ``B = e^{hΔA}``, ``ΔA = A(m_mid + δ) − A₀`` (a third-order series;
  ``‖hΔA‖`` is small), then the other half: a Strang step at every event. (The steps
  used to alternate ``B`` after and before a whole step's flow, a symmetric composition
  over each pair at two products fewer; but every other knot then carried the first-order
  error of one Lie step, which a stiff loop makes large: the Otter's surge-velocity std
  was ±6.7 % off at alternate knots 0.5 s apart, and P_pass of a wall alongside its turn
  0.012 low. The moments at every knot are used, by the interpolation of ``_nodes``.)
- the correction ``δ``, split the same way (``δ ← Φ½B(Φ½δ + G½c) + G½c``), with
  ``c = ½ tr(∂²F Σ)`` once per pair of steps, at the point between them (the midpoint
  rule over the pair): about the mean, from the closure's ``c`` at its group's middle
  to first order in the mean and the covariance (``c + Dᵀ Δμ + ½ H : ΔΣ``); under
  ``"sigma"``, by central differences there (:func:`curvature_drift`); in the partial
  step at the step's midpoint, with the mean of its two covariances;
- the closure, once per group of ``GROUP`` steps at its middle event, about
  ``μ = m + δ`` (``δ`` at the group's start; in the steps, the Jacobian too;
  extrapolating ``δ`` to the midpoint by its last rate measured no different) with
  that point's covariance: ``c`` and ``D = ∂c/∂μ`` (central differences of the drift
  along a Cholesky factor of ``Σ``, :func:`curvature_drift`, and of its Jacobian,
  forward mode), the Hessian by central differences at one standard deviation along
  each state (:func:`drift_hessian`); ``κ`` carried by each step's flow with that
  source by the trapezoid rule, and the covariance's source ``DΣ + G`` (+ transposes)
  by the midpoint rule, carried to the later events by their steps' flows
  (:func:`scan_events`); in the partial step to a requested time, the covariance's
  source at its group's rate, and ``κ`` left as it is. The group is a pair
  (:data:`GROUP`). Once per four steps was tried (2026-12-24): the propagation took 0.73
  of the time (755 against 1038 µs/plan, 256 plans at 101 steps, this 2-core CPU) and
  P_pass moved by at most 10⁻⁴ on the fidelity benchmark, but ``κ`` at the paper plan's
  turn entry was 7.2 % (of its largest entry) off the ODEs' at 0.25 s steps against
  2.7 % in pairs, and where a fast loop's transient after a maneuver end is about one
  step long the closure sampled once per four steps missed it: the Otter's wall at 501
  knots 0.8741 against 0.8712 in pairs and converged.

All are second order in ``h``: on plan (48) with 0.1 s steps the cross-track std is
within 3·10⁻⁴ (relative) of ``solve_ivp`` on the ODEs above, 4·10⁻⁵ at 0.05 s (tests).
"""

from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from ._dynamics import error_dynamics, trim_checks
from ._linalg import (congruence, mm, mt, mtv, mv, pack_sym, sym,
                      transposed_sandwich, unpack_sym)
from ._moments import RESULTS, result_code
from ._nonlinear import local_drift, local_jacobian_t, risk_block
from ._plan import arc, compose, start_poses
from ._transition import transition

#: Beyond this mean heading error the small-angle picture of a vehicle following its
#: reference no longer holds (it is facing sideways); the moments are flagged invalid.
MAX_HEADING_ERROR = 0.5 * jnp.pi

#: Longest step (seconds) of the default internal grid; the error is second order in it
#: (see above).
MEAN_STEP = 0.1

#: The linearisations that :func:`propagate` and :func:`pass_probability` accept.
LINEARIZATIONS = ("mean", "sigma", "reference")


def check_linearization(linearization) -> str:
    """Raise ``ValueError`` naming the valid choices unless ``linearization`` is one."""
    if not isinstance(linearization, str) or linearization not in LINEARIZATIONS:
        raise ValueError(f"linearization must be one of {LINEARIZATIONS}, got "
                         f"{linearization!r}")
    return linearization


# Kinds of grid interval, by whether its ends are output times or maneuver boundaries.
_SPACING, _FIRST, _LAST, _WHOLE = 0, 1, 2, 3


class GridSchedule(NamedTuple):
    """The steps of one plan's grid ``linspace(0, T, K)`` merged with its maneuver ends
    (E = K − 1 + M events), and the per-maneuver operators they use."""

    idx: jax.Array         # (E,) maneuver of each step
    op_index: jax.Array    # (E,) row of the operator tables
    h: jax.Array           # (E,) step length
    jump: jax.Array        # (E,) bool: a transition (44)-(45) follows the step
    place: jax.Array       # (K − 1,) the event that ends at each grid time after 0
    boundary: jax.Array    # (M,) the event that ends at each maneuver's end
    out_idx: jax.Array     # (K,) maneuver of each grid time (left limits)
    grid: jax.Array        # (K,) the grid times
    phi: jax.Array         # (4M + 1, 6, 6) e^{A₀h/2} per (kind, maneuver), and idle
    q: jax.Array           # (4M + 1, 6, 6) the noise integral over h/2
    g: jax.Array           # (4M + 1, 6, 6) ∫₀^{h/2} e^{A₀s} ds (the Strang halves)
    jumps: jax.Array       # (M, 6) the jump −Δν_r after each maneuver (zero after the last)
    idle: jax.Array        # () the table row of zero length
    ok: jax.Array          # () the operators are within their doublings
    phi_sub: jax.Array     # (4M + 1, 6, 6) e^{A₀h/S}, S = MEAN_SUBSTEPS: the mean's sub-steps
    g_sub: jax.Array       # (4M + 1, 6, 6) ∫₀^{h/S} e^{A₀s} ds


def grid_schedule(a0, w, velocities, durations, num_times, squarings):
    """The events and operators of :class:`GridSchedule` for one plan."""
    dtype = a0.dtype
    num = durations.shape[0]
    ends = jnp.cumsum(durations)
    total = ends[-1]
    grid = jnp.linspace(0.0, 1.0, num_times, dtype=dtype) * total
    spacing = total / (num_times - 1)

    # Events: every output time after 0 and every maneuver end, in time order; on ties
    # the output comes first (left limit), then the transition jump.
    # Both lists are sorted, so each event's place is its rank in the merge: the events
    # of its own list before it, and those of the other list strictly before it (grid
    # times) or at or before it (ends). That is the stable argsort of the concatenation,
    # without a sort (two sorts of 300 events per plan were a tenth of this function).
    # Unsorted ends (negative durations) are flagged invalid by ``input_ok``.
    t_event = jnp.concatenate([grid[1:], ends])
    is_grid = jnp.concatenate([jnp.ones((num_times - 1,), bool), jnp.zeros((num,), bool)])
    inverse = jnp.concatenate([
        jnp.arange(num_times - 1) + jnp.sum(ends[None, :] < grid[1:, None], axis=-1),
        jnp.arange(num) + jnp.sum(grid[None, 1:] <= ends[:, None], axis=-1)])
    inverse = jnp.clip(inverse, 0, num_times + num - 2)
    order = jnp.zeros_like(inverse).at[inverse].set(jnp.arange(num_times - 1 + num))
    t_sorted, grid_sorted = t_event[order], is_grid[order]
    # Sorted, so no step is negative; no clipping either, whose derivative at a tie (a
    # grid time on a maneuver end) would be halved.
    h = t_sorted - jnp.concatenate([jnp.zeros((1,), dtype), t_sorted[:-1]])
    right_b = ~grid_sorted
    left_b = jnp.concatenate([jnp.zeros((1,), bool), right_b[:-1]])
    grid_idx = jnp.clip(jnp.searchsorted(ends, t_sorted, side="left", method="compare_all"),
                        0, num - 1)
    idx = jnp.where(grid_sorted, grid_idx, order - (num_times - 1))
    kind = jnp.where(left_b, jnp.where(right_b, _WHOLE, _FIRST),
                     jnp.where(right_b, _LAST, _SPACING))
    # Step lengths per (kind, maneuver): the spacing, and the partial steps next to the
    # boundaries (each at most once per maneuver).
    lengths = jnp.zeros((4, num), dtype).at[_SPACING].set(spacing)
    lengths = lengths.at[jnp.where(kind > 0, kind, 4), idx].set(h, mode="drop")
    # One more row of zero length: the inert step that pads the events to groups.
    lengths = jnp.append(lengths.reshape(-1), 0.0)
    phi_h, g_h, q_h, phi_s, g_s, ok_ops = step_operators(
        jnp.concatenate([jnp.tile(a0, (4, 1, 1)), a0[:1]]), w, lengths, squarings)
    jumps = jnp.concatenate([velocities[1:] - velocities[:-1], jnp.zeros((1, 3), dtype)])
    jumps = jnp.concatenate([jumps, jnp.zeros_like(jumps)], axis=-1)
    place, boundary = inverse[: num_times - 1], inverse[num_times - 1:]
    out_idx = jnp.concatenate([jnp.zeros((1,), idx.dtype), idx[place]])
    return GridSchedule(idx, kind * num + idx, h, right_b & (idx < num - 1),
                        place, boundary, out_idx, grid, phi_h, q_h, g_h, jumps,
                        jnp.asarray(4 * num), jnp.all(ok_ops), phi_s, g_s)


#: Sub-steps of the mean path per step (a power of 2; exponential Heun on each, with
#: the operators over ``h/S``). A fast closed loop's transient after a maneuver end is
#: over within one step of a coarse grid (the Otter's fastest modes, −17 and −8 s⁻¹,
#: against knots 0.5 s apart on its 50 s turn), where one Heun step of the remainder
#: ``N`` misplaced the mean path: its cross-track mean was 9 mm off that of 0.025 s
#: steps, P_pass of a wall alongside its turn 0.009 above the converged value at the
#: default 101 knots (0.0044 with 4 sub-steps, 0.0045 with 16: the rest was the
#: covariance's; see ``benchmarks/README.md``). The sub-steps cost drift evaluations
#: only.
MEAN_SUBSTEPS = 4


def step_operators(a, w, lengths, squarings):
    """The operators of steps of ``lengths`` (N,) under ``a`` (N, 6, 6): ``(Φ, G, Q)``
    over half of each (the Strang halves; :func:`._transition.transition`, whose
    doublings ``squarings`` cover the half), ``(Φ, G)`` over ``1/MEAN_SUBSTEPS`` of each
    (the mean's sub-steps), and the operators' ``ok``. The sub-step's are computed, and
    doubled to the half."""
    phi, g, q, ok = transition(a, None, w, lengths / MEAN_SUBSTEPS, squarings,
                               integral=True)
    phi_s, g_s = phi, g
    for _ in range(MEAN_SUBSTEPS.bit_length() - 2):
        phi, g, q = mm(phi, phi), g + mm(phi, g), congruence(phi, q) + q
    return phi, g, q, phi_s, g_s, ok


def mean_step(vehicle, trims, a0, d, velocities, sched, m, j, f, h, cov=None, shift=None):
    """One step of the noise-free path, and the linearisation along it; see the module
    docstring.

    Returns ``(m⁺, Bᵀ, m_mid)``: the new point of the path (before any jump), by
    ``MEAN_SUBSTEPS`` exponential Heun sub-steps (operators ``sched.phi_sub``,
    ``sched.g_sub``); the transpose of ``B = e^{hΔA}`` with ``ΔA = A − A₀``, the factor
    that the linearised error's flow adds to the reference-linear one; and the path at
    the step's midpoint (after half of the sub-steps).
    ``A`` is the Jacobian at ``m_mid + shift`` (the mean, with the correction ``δ`` as
    ``shift``); given the covariance ``cov``
    (``linearization="sigma"``), it is the statistical linearisation ``E[∂F/∂e]`` over
    ``N(m_mid, Σ)`` (which by Stein's lemma makes ``E[F(e)(e − m)ᵀ] = E[∂F/∂e] Σ`` in
    the covariance equation), by the unscented points of :func:`sigma_points`.
    """
    a, dj, nu, trim = a0[j], d[j], velocities[j], trims.at(j)
    phi, gg = sched.phi_sub[f], sched.g_sub[f]

    def n(e):
        return local_drift(vehicle, trim, nu, e) - mv(a, e) - dj

    def heun(_, x):
        lin = mv(phi, x)
        n0 = n(x)
        pred = lin + mv(gg, dj + n0)
        return lin + mv(gg, dj + 0.5 * (n0 + n(pred)))

    def sub_step(i, carry):  # one loop, the midpoint kept on the way: one body to compile
        x = heun(i, carry[0])
        return x, jnp.where(i == MEAN_SUBSTEPS // 2 - 1, x, carry[1])

    new, mid = jax.lax.fori_loop(0, MEAN_SUBSTEPS, sub_step, (m, m))
    if cov is None:
        jac = local_jacobian_t(vehicle, trim, nu, mid if shift is None else mid + shift)
    else:
        jac = jnp.mean(jax.vmap(lambda e: local_jacobian_t(vehicle, trim, nu, e))(
            sigma_points(mid, cov)), axis=0)
    # Bᵀ, from the transposed Jacobian as forward mode makes it (rows ∂F/∂e_i): the
    # series in Aᵀ is the transposed series, and the products that use B read it in
    # this layout without a transpose (which XLA otherwise repeated inside each).
    x = h * (jac - mt(a))
    x2 = mm(x, x)
    return new, jnp.eye(6, dtype=m.dtype) + x + 0.5 * x2 + mm(x2, x) / 6.0, mid


#: Step of the central differences of :func:`curvature_drift`, in standard deviations:
#: √3 makes them exact for the fourth-order term of a Gaussian along each axis
#: (M. Nørgaard, N. K. Poulsen, O. Ravn, Automatica 36, 2000, the divided-difference
#: filter).
CURVATURE_STEP = 3.0 ** 0.5


def curvature_drift(vehicle, trims, velocities, j, mid, cov_a, cov_b):
    """``c ≈ ½ tr(∂²F(m) Σ)`` (6,): central second differences of the drift along the
    columns ``lᵢ`` of a Cholesky factor of ``Σ``, the mean of the step's two covariances,

        c = Σᵢ (F(m + k lᵢ) + F(m − k lᵢ) − 2F(m)) / (2k²),     k = √3,

    equal to the Hessian's trace for a smooth drift to fourth order, and well defined
    for drifts whose curvature jumps (quadratic drag ``|v|v`` at ``v = 0``, where the
    Hessian's sign would follow the rounding of ``v``)."""
    trim, nu = trims.at(j), velocities[j]
    lower = cholesky_psd(0.5 * (cov_a + cov_b))
    steps = CURVATURE_STEP * mt(lower)  # rows: k lᵢ
    pts = jnp.concatenate([mid + steps, mid - steps])
    f = jax.vmap(lambda e: local_drift(vehicle, trim, nu, e))(pts)
    f0 = local_drift(vehicle, trim, nu, mid)
    return (jnp.sum(f, axis=0) - 2 * mid.shape[-1] * f0) / (2 * CURVATURE_STEP**2)


def curvature_and_slope(vehicle, trims, velocities, j, mid, cov):
    """``c`` of :func:`curvature_drift` at ``mid`` (6,), and its derivative in ``mid``
    transposed, rows ``∂c/∂mᵢ`` (6, 6): the same differences of the Jacobian, so
    ``∂c/∂m ≈ ½ ∂³F : Σ``, the change of the expected Jacobian ``E[∂F/∂e]`` with the
    spread (the cubic term of the drift in the covariance's equation)."""
    def c_of(x):
        return curvature_drift(vehicle, trims, velocities, j, x, cov, cov)

    basis = jnp.eye(6, dtype=mid.dtype)
    # ``c`` is the JVP's primal, unbatched (traced once, not a second time on its own).
    return jax.vmap(lambda v: jax.jvp(c_of, (mid,), (v,)), out_axes=(None, 0))(basis)


#: Steps of the differences of :func:`drift_hessian`, in standard deviations of each
#: state (so that they average a curvature that jumps, as :func:`curvature_drift` does),
#: with a floor in the states' own units where a state has no spread yet.
HESSIAN_STEP = 1.0
HESSIAN_FLOOR = 1e-3


def _hessian_points():
    """Offsets of the differences of :func:`drift_hessian` in units of each state's step:
    the centre, ±eₐ for each axis, and ±(eₐ + e_b) for each pair a < b."""
    eye = np.eye(6)
    pts = [np.zeros(6)] + [sgn * eye[a] for a in range(6) for sgn in (1, -1)]
    pairs = [(a, b) for a in range(6) for b in range(a + 1, 6)]
    for a, b in pairs:
        pts += [eye[a] + eye[b], -eye[a] - eye[b]]
    return np.asarray(pts), pairs


def drift_hessian(vehicle, trims, velocities, j, mid, cov):
    """``∂²F/∂e²`` at ``mid``, (6, 6, 6) with the output first, by central differences
    of the drift with steps ``sₐ = HESSIAN_STEP·(Σₐₐ + HESSIAN_FLOOR²)^½`` along each
    state (43 evaluations), with ``F(±ₐ)`` for ``F(m ± sₐeₐ)``::

        H[:, a, a] = (F(+ₐ) + F(−ₐ) − 2F(m)) / sₐ²
        H[:, a, b] = (F(m + sₐeₐ + s_b e_b) + F(m − sₐeₐ − s_b e_b)
                      − F(+ₐ) − F(−ₐ) − F(+_b) − F(−_b) + 2F(m)) / (2 sₐ s_b)

    both second order in the steps. Exact for a quadratic drift; for drag ``|v|v`` at
    ``v = 0`` it is 0 (the kink averaged), not the sign of ``v``'s rounding."""
    trim, nu = trims.at(j), velocities[j]
    offsets, pairs = _hessian_points()
    step = HESSIAN_STEP * jnp.sqrt(jnp.diagonal(cov) + HESSIAN_FLOOR**2)
    pts = mid + jnp.asarray(offsets, mid.dtype) * step
    f = jax.vmap(lambda e: local_drift(vehicle, trim, nu, e))(pts)  # (43, 6)
    f0, axes, cross = f[0], f[1:13].reshape(6, 2, 6), f[13:].reshape(len(pairs), 2, 6)
    sums = axes[:, 0] + axes[:, 1] - 2 * f0  # (6, 6): [a, out], sₐ² H[:, a, a]
    diag = sums / step[:, None] ** 2
    # The pairs run a = 0, b = 1..5; a = 1, b = 2..5; ...: each a's block of rows is
    # contiguous, so the pairs' a- and b-terms are blocks of slices (no gather), and the
    # off-diagonal entries are computed in one (15, 6) array.
    first = lambda x: jnp.concatenate([jnp.broadcast_to(x[a:a + 1], (5 - a,) + x.shape[1:])  # noqa: E731
                                       for a in range(5)])
    second = lambda x: jnp.concatenate([x[a + 1:] for a in range(5)])  # noqa: E731
    off = ((cross[:, 0] + cross[:, 1] - 2 * f0 - first(sums) - second(sums))
           / (2 * first(step) * second(step))[:, None])  # (15, 6): [pair, out]
    # Assembled as U + Uᵀ + diag, U the strict upper triangle (its rows zero-padded
    # slices of ``off``), not by scatters, which were loops on XLA's CPU backend (about
    # 8 % of the position process's time in a profile): [a, b, out], then out first.
    starts = np.cumsum([0] + [5 - a for a in range(5)])
    upper = jnp.stack([jnp.concatenate([jnp.zeros((a + 1, 6), off.dtype),
                                        off[starts[a]:starts[a + 1]]]) for a in range(5)]
                      + [jnp.zeros((6, 6), off.dtype)])
    eye = jnp.eye(6, dtype=off.dtype)
    full = upper + jnp.swapaxes(upper, 0, 1) + eye[:, :, None] * diag[:, None, :]
    return jnp.moveaxis(full, -1, 0)


#: Size of the correction state carried along the extended scan: the mean's correction
#: ``δ`` (6) and the third central moments ``κ`` (6·6·6, flattened).
CORRECTION_SIZE = 6 + 216

#: Steps per evaluation of the closure in :func:`scan_events` (even): the closure's
#: terms (the drift's Hessian, the curvature drift's slope, the third moments' source)
#: are taken at the middle event of each group of this many steps, and ``c`` of the
#: mean's correction at each pair's from them. Four was tried (2026-12-24, see the
#: module docstring) and not kept. The maneuver library pads each maneuver's steps to
#: an even number so that groups stay within maneuvers (``_library_risk``): a larger
#: group needs that padding to follow.
GROUP = 2


def flow3(p_t, k):
    """``κ ← P ⊗ P ⊗ P κ`` (each index of the third moments carried by the flow ``P``),
    given ``Pᵀ`` (6, 6); as broadcast-reduces (see :mod:`._linalg`)."""
    k = jnp.sum(p_t[..., :, :, None, None] * k[..., :, None, :, :], axis=-4)  # [a, j, k]
    k = jnp.sum(k[..., :, :, None, :] * p_t[..., None, :, :, None], axis=-3)  # [a, b, k]
    return jnp.sum(k[..., :, :, :, None] * p_t[..., None, None, :, :], axis=-2)


def third_moment_source(hess, cov):
    """``d κ/dt``'s source from the drift's curvature, ``Sym₃(Hₐ_de Σ_db Σ_ec)``: the
    third central moments that the quadratic part of the drift makes of a Gaussian
    spread (the fourth moments closed as Gaussian's)."""
    t = jnp.sum(hess[..., :, :, None, :] * cov[..., None, :, :, None], axis=-3)  # [a, b, e]
    s = jnp.sum(t[..., :, :, :, None] * cov[..., None, None, :, :], axis=-2)
    return s + jnp.swapaxes(s, -3, -2) + jnp.swapaxes(s, -3, -1)


def third_moment_drift(hess, kappa):
    """``½ H_ide κ_deb`` (6, 6): the covariance's rate from the third moments through
    the drift's curvature."""
    return 0.5 * mm(hess.reshape(hess.shape[:-2] + (36,)), kappa.reshape(kappa.shape[:-3] + (36, 6)))


def cholesky_psd(s):
    """Lower Cholesky factor of a symmetric PSD (6, 6) matrix, written out (a batched
    LAPACK call per matrix is slow on XLA's CPU backend); pivots at or below rounding
    give a zero column, with zero derivative."""
    n = s.shape[-1]
    eps = jnp.finfo(s.dtype).eps
    scale = jnp.max(jnp.abs(jnp.diagonal(s)))
    index = jnp.arange(n)
    cols = []
    for j in range(n):
        # The column's remainder s[:, j] − Σ_{k<j} lₖ lₖ[j]; its j-th entry is the pivot.
        if j:
            done = jnp.stack(cols, axis=-1)  # (n, j)
            rest = s[:, j] - mv(done, done[j])
        else:
            rest = s[:, j]
        d = rest[j]
        ok = d > 64 * eps * scale
        root = jnp.sqrt(jnp.where(ok, d, 1.0))
        col = jnp.where(index > j, rest / root, jnp.where(index == j, root, 0.0))
        cols.append(jnp.where(ok, col, 0.0))
    return jnp.stack(cols, axis=-1)


def sigma_points(mean, cov):
    """The 2n unscented points ``mean ± √(n λ_i) v_i`` of ``N(mean, cov)`` (n = 6), on
    the principal axes ``(λ_i, v_i)`` of ``cov``. (Any square root gives a rule exact
    for cubic drifts; for drag ``|v|v`` the principal axes measured closest to Monte
    Carlo on :func:`otter`, a Cholesky factor up to twice as far.)"""
    root = principal_root(0.5 * (cov + cov.T))
    return jnp.concatenate([mean + root, mean - root])


@jax.custom_jvp
def principal_root(cov):
    """Rows ``√(n λ_i) v_i``, the principal axes of a symmetric PSD ``cov`` (n, n)
    scaled by the square roots of ``n`` times their eigenvalues.

    Its derivative is the first-order perturbation of the eigenpairs,
    ``dλ_i = v_iᵀ dΣ v_i`` and ``dv_i = Σ_{j≠i} v_j (v_jᵀ dΣ v_i)/(λ_i − λ_j)``, except
    where it does not exist: pairs of (all but) equal eigenvalues, whose axes ``eigh``
    chooses arbitrarily, are held fixed (their terms left out), and an axis of zero
    eigenvalue keeps zero length to first order. ``jax.numpy.linalg.eigh``'s own rule
    divides by the gaps there, and at the plan's start (``Σ = 0``, all eigenvalues
    equal) forward mode gave ``0 · ∞ = NaN`` everywhere after. Both exceptions are exact
    for a zero tangent, which is what the start's covariance has unless the initial
    covariance itself is differentiated.
    """
    return _principal_root(cov)[0]


def _principal_root(cov):
    n = cov.shape[-1]
    lam, vec = jnp.linalg.eigh(cov)
    lam = jnp.maximum(lam, 0.0)
    length = jnp.sqrt(n * lam)
    return mt(vec * length), (lam, vec, length)


@principal_root.defjvp
def _principal_root_jvp(primals, tangents):
    (cov,), (dcov,) = primals, tangents
    n = cov.shape[-1]
    root, (lam, vec, length) = _principal_root(cov)
    resolved = 64 * jnp.finfo(cov.dtype).eps * jnp.max(lam) + jnp.finfo(cov.dtype).tiny
    d = mm(mt(vec), mm(dcov, vec))  # vᵢᵀ dΣ vⱼ
    gap = lam[None, :] - lam[:, None]  # [j, i]: λ_i − λ_j
    apart = jnp.abs(gap) > resolved
    dvec = mm(vec, jnp.where(apart, d / jnp.where(apart, gap, 1.0), 0.0))
    positive = lam > resolved
    dlength = jnp.where(positive, n * jnp.diagonal(d) / (2.0 * jnp.where(positive, length,
                                                                           1.0)), 0.0)
    return root, mt(dvec * length + vec * dlength)


def flow_cov(ph, b_t, qh, cov):
    """``Σ ← Φ_{h/2} B (Φ_{h/2} Σ Φ_{h/2}ᵀ + Q_{h/2}) Bᵀ Φ_{h/2}ᵀ + Q_{h/2}`` (Strang),
    given ``Bᵀ``."""
    return congruence(ph, sym(transposed_sandwich(b_t, congruence(ph, cov) + qh))) + qh


def _run(vehicle, velocities, durations, num_times, mean0, cov0, squarings, statistical):
    """The scan over a plan's grid events: the mean and covariance after every event
    (after its jump, if any), (E, 6) and (E, 21) packed; with the schedule."""
    trims = vehicle.trim(velocities)
    a0, d, w = error_dynamics(vehicle, velocities, trims)
    sched = grid_schedule(a0, w, velocities, durations, num_times, squarings)
    checks = [(input_ok(velocities, durations), RESULTS.invalid_input),
              (sched.ok, RESULTS.too_few_squarings)]
    late = trim_checks(vehicle, a0, trims, durations)
    ok = checks[0][0] & checks[1][0]
    mean0 = jnp.where(ok, mean0, jnp.nan)
    cov0 = jnp.where(ok, cov0, jnp.nan)
    means, covs, deltas, _, rates, kappas = scan_events(
        vehicle, trims, a0, d, velocities, sched, mean0, cov0, statistical)
    return sched, (a0, d, w, trims), checks, late, mean0, cov0, means, covs, (deltas, rates,
                                                                              kappas)


def scan_events(vehicle, trims, a0, d, velocities, sched, mean0, cov0, statistical,
                delta0=None):
    """The mean path, covariance and correction ``δ`` after every event of ``sched``
    (after its jump, if any): (E, 6), (E, 21) packed, (E, 6), the correction state
    at the end, ``[δ, κ]`` (CORRECTION_SIZE,), from ``delta0`` (zero by default) at the
    start, the closure's covariance rates (E, 21) packed, and the third central moments
    ``κ`` after every event, its block on the states that the position and the
    velocity over ground depend on (E, 5, 5, 5) (:func:`._nonlinear.risk_block`; zero
    for ``statistical``), which the risk's Edgeworth law takes
    (:func:`._crossings.position_cumulants`). ``trims``, ``a0``, ``d``,
    ``velocities`` are per maneuver (``sched.idx`` indexes them); ``sched.op_index``
    indexes the operator tables ``sched.phi``, ``sched.q``, ``sched.g``, whose row
    ``sched.idle`` is a step of zero length. Any schedule of this form serves: a plan's
    (:func:`grid_schedule`) or a maneuver library's, built from operators computed once
    per trim (:mod:`._library_risk`). The closure is taken once per ``GROUP`` steps."""
    closure = not statistical
    group = GROUP

    def one(carry, x):
        m, cov, dl = carry
        j, f, h, jump = x
        new, b_t, _ = mean_step(vehicle, trims, a0, d, velocities, sched, m, j, f, h,
                                cov if statistical else None, dl if closure else None)
        # A Strang step, half the linear flow, B, half the linear flow:
        # ``Φ½ B (Φ½ΣΦ½ᵀ + Q½) Bᵀ Φ½ᵀ + Q½``. Only the triangles are stored (pack_sym),
        # so the products are not symmetrised.
        ph_t, qh = mt(sched.phi[f]), sched.q[f]
        cov = transposed_sandwich(ph_t, transposed_sandwich(
            b_t, transposed_sandwich(ph_t, cov) + qh)) + qh
        new = new - jnp.where(jump, sched.jumps[j], 0.0)
        return (new, cov, dl), (new, cov, b_t, mm(mm(ph_t, b_t), ph_t))

    def group_step(carry, x):
        # ``group`` steps, each a Strang step (second order at every event, not only at
        # the group's end; see the module docstring), with the closure once per group,
        # at its middle event (after ``group // 2`` steps).
        m, cov, corr = carry
        dl, kappa = corr[:6], corr[6:].reshape(6, 6, 6)
        _, (ms, covs, bs, flows) = jax.lax.scan(one, (m, cov, dl), x)
        j, f, h = x[0], x[1], x[2]
        mid = group // 2 - 1  # the middle event's row
        lengths = jnp.cumsum(h)  # from the group's start to each event
        if closure:
            # At the middle event, about the mean m + δ: the slope of the curvature
            # drift (the cubic term), the drift's Hessian, the third moments' source;
            # κ carried by each step's flow with that source (trapezoid rule per step),
            # and the covariance's source from the cubic term and from κ (midpoint rule,
            # carried to the later events by their steps' flows).
            mu, cov_mu = ms[mid] + dl, covs[mid]
            c_mu, slope_t = curvature_and_slope(vehicle, trims, velocities, j[mid + 1], mu,
                                                cov_mu)
            hess = drift_hessian(vehicle, trims, velocities, j[mid + 1], mu, covs[mid])
            src3 = third_moment_source(hess, covs[mid])
            k_now, k_out = kappa, []
            for i in range(group):
                half = 0.5 * h[i] * src3
                k_now = flow3(flows[i], k_now + half) + half
                k_out.append(k_now)
            g = third_moment_drift(hess, 0.5 * (kappa + k_now))
            rate = mm(mt(slope_t), covs[mid]) + g
            rate = rate + mt(rate)
            source, out = rate, []
            for i in range(group):
                if i > mid:
                    source = transposed_sandwich(flows[i], source)
                out.append(covs[i] + lengths[i] * source)
            covs = jnp.stack(out)
            kappas_out = risk_block(jnp.stack(k_out))
            kappa = k_now
            packed_rate = pack_sym(rate)
        else:
            packed_rate = jnp.zeros((21,), m.dtype)

        def strang(delta, b_t, f, c):  # as the covariance: half the flow, B, half the flow
            half = mv(sched.g[f], c)
            return mv(sched.phi[f], mtv(b_t, mv(sched.phi[f], delta) + half)) + half

        # δ̇ = A(m)δ + c, split as the covariance is, with c once per pair of steps at
        # the point between them (the midpoint rule over the pair: second order, at one
        # evaluation per pair), about the mean m + δ (δ at the pair's start) unless
        # ``statistical``.
        dls, dl_now = [], dl
        for i in range(0, group, 2):
            if closure:
                # c at the pair's midpoint to first order from the group's middle, in
                # the mean and the covariance: ``c = ½ tr(HΣ)`` with ``∂c/∂μ`` the
                # slope above (the pairs' own differences of the drift were an eighth
                # of the extended propagation's cost).
                c = (c_mu + mtv(slope_t, ms[i] + dl_now - mu)
                     + 0.5 * jnp.sum(hess * (covs[i] - cov_mu), axis=(-2, -1)))
            else:
                c = curvature_drift(vehicle, trims, velocities, j[i + 1], ms[i], covs[i],
                                    covs[i])
            for k in (i, i + 1):
                dl_now = strang(dl_now, bs[k], f[k], c)
                dls.append(dl_now)
        corr = jnp.concatenate([dl_now, kappa.reshape(-1)])
        if not closure:
            kappas_out = jnp.zeros((group, 5, 5, 5), m.dtype)
        return (ms[-1], covs[-1], corr), (ms, pack_sym(covs), jnp.stack(dls),
                                          jnp.broadcast_to(packed_rate, (group, 21)),
                                          kappas_out)

    xs = (sched.idx, sched.op_index, sched.h, sched.jump)
    events = sched.h.shape[0]
    pad = -events % group
    if pad:  # pad with inert steps: zero length, no jump
        xs = (jnp.concatenate([xs[0], jnp.repeat(xs[0][-1:], pad)]),
              jnp.concatenate([xs[1], jnp.repeat(sched.idle[None], pad)]),
              jnp.concatenate([xs[2], jnp.zeros((pad,), xs[2].dtype)]),
              jnp.concatenate([xs[3], jnp.zeros((pad,), bool)]))
    xs = jax.tree.map(lambda v: v.reshape((-1, group) + v.shape[1:]), xs)
    if delta0 is None:
        delta0 = jnp.zeros((CORRECTION_SIZE,), mean0.dtype)
    # The carry tied (by an exact zero) to the plan, so that under forward mode and vmap
    # its tangents are nonzero and batched from the start: JAX's scan rules then find
    # the carries' pattern at the first trace of the body instead of retracing it (and
    # the scans nested in it) until the pattern is stable. Measured, the README tune's
    # first call: tracing 6.2-7.1 s against 7.7-8.9 s; the first ``jax.grad`` of P_pass
    # 5.6-5.8 against 7.9-9.9 s (fresh processes, alternating).
    tie = 0.0 * (jnp.sum(velocities) + jnp.sum(sched.h))
    (_, _, corr_end), (means, covs, deltas, rates, kappas) = jax.lax.scan(
        group_step, (mean0 + tie, cov0 + tie, delta0 + tie), xs)
    kappas = kappas.reshape((-1, 5, 5, 5))[:events]
    means = means.reshape((-1, 6))[:events]
    covs = covs.reshape((-1, covs.shape[-1]))[:events]
    deltas = deltas.reshape((-1, 6))[:events]
    rates = rates.reshape((-1, rates.shape[-1]))[:events]
    return means, covs, deltas, corr_end, rates, kappas


def grid_moments(vehicle, velocities, durations, num_times, mean0, cov0, squarings,
                 statistical=False):
    """One plan: moments on ``linspace(0, T, num_times)``, linearised about the mean.

    **Arguments:** ``vehicle`` (unbatched), ``velocities`` (M, 3), ``durations`` (M,),
    ``num_times`` K (static), ``mean0`` (6,), ``cov0`` (6, 6), ``squarings`` (static,
    doublings for the half-spacing operators), ``statistical`` (static: the sigma-point
    linearisation of :func:`mean_step`).

    **Returns:** ``(mean (K, 6), cov (K, 6, 6), reference (K, 3), idx (K,),
    kappa (K, 5, 5, 5), result ())``, ``result`` a :class:`RESULTS` code;
    ``idx`` is the maneuver of each time (left limits on boundaries, as in
    :func:`propagate`), ``kappa`` the third central moments on the states that the
    position depends on (:func:`._nonlinear.risk_block`; zero for ``statistical``,
    which carries none).
    """
    sched, _, checks, late, mean0, cov0, means, covs, (deltas, _, kappas) = _run(
        vehicle, velocities, durations, num_times, mean0, cov0, squarings, statistical)
    mean = jnp.concatenate([mean0[None], (means + deltas)[sched.place]])
    cov = jnp.concatenate([cov0[None], unpack_sym(covs[sched.place], 6)])
    kappa = jnp.concatenate([jnp.zeros((1, 5, 5, 5), mean.dtype), kappas[sched.place]])
    reference = reference_at(velocities, durations, sched.out_idx, sched.grid)
    return mean, cov, reference, sched.out_idx, kappa, result_code(
        *checks, *late, *moment_checks(mean, cov))


def knot_moments(vehicle, velocities, durations, num_steps, mean0, cov0, squarings,
                 statistical=False):
    """One plan: moments linearised about the mean at the knots of its grid, the times
    ``linspace(0, T, num_steps)`` merged with the maneuver ends (right limits there:
    after the transition jump), for interpolation (:mod:`._nodes`).

    **Returns:** ``(times (E,), mean (E, 6), cov (E, 6, 6), reference (E, 3), idx (E,),
    limits, result ())``, E = ``num_steps + M − 1`` (the plan's end once),
    non-decreasing times, ``idx`` the maneuver each knot's state is in; ``limits`` the
    mean's rate to first order, the drift ``F(ē)``, from the left and from the right of
    each knot (they differ at maneuver ends, where the state jumps and the dynamics
    change): ``((mean, idx, rate) left, rate right)``, for the velocity's slopes in
    :mod:`._nodes`; ``kappa`` (E, 5, 5, 5) the third central moments on the states
    that the position depends on (:func:`._nonlinear.risk_block`; zero for
    ``statistical``), returned before ``result``."""
    sched, (_, _, _, trims), checks, late, mean0, cov0, means, covs, (deltas, _, kappas) = _run(
        vehicle, velocities, durations, num_steps, mean0, cov0, squarings, statistical)
    # Every event but the last, which is the plan's end a second time (the last
    # maneuver's end, after the grid's last time).
    times = jnp.concatenate([jnp.zeros((1,), sched.h.dtype), jnp.cumsum(sched.h)[:-1]])
    mean = jnp.concatenate([mean0[None], (means + deltas)[:-1]])
    cov = jnp.concatenate([cov0[None], unpack_sym(covs[:-1], 6)])
    idx = jnp.concatenate([jnp.zeros((1,), sched.idx.dtype),
                           (sched.idx + sched.jump.astype(sched.idx.dtype))[:-1]])
    reference = reference_at(velocities, durations, idx, times)
    # The left limits: before the jump, in the maneuver before, at the maneuver ends.
    is_end = jnp.concatenate([jnp.zeros((1,), bool), sched.jump[:-1]])
    idx_left = jnp.concatenate([jnp.zeros((1,), sched.idx.dtype), sched.idx[:-1]])
    mean_left = mean + jnp.where(is_end[:, None], sched.jumps[idx_left], 0.0)

    def drift(j, e):
        return local_drift(vehicle, trims.at(j), velocities[j], e)

    rate = jax.vmap(drift)(idx, mean)
    rate_left = jax.vmap(drift)(idx_left, mean_left)
    kappa = jnp.concatenate([jnp.zeros((1, 5, 5, 5), mean.dtype), kappas[:-1]])
    return times, mean, cov, reference, idx, ((mean_left, idx_left, rate_left), rate), \
        kappa, result_code(*checks, *late, *moment_checks(mean, cov))


def moments_at(vehicle, velocities, durations, times, mean0, cov0, num_steps, squarings,
               statistical=False):
    """One plan: moments linearised about the mean at any ``times`` (K,), any order.

    The mean path and covariance are stepped on the internal grid
    ``linspace(0, T, num_steps)`` (with the maneuver ends), and each requested time is
    reached by one more, partial step from the last grid time or maneuver start before
    it, in its own maneuver (left limits on boundaries, as in :func:`propagate`).

    **Returns:** ``(mean (K, 6), cov (K, 6, 6), reference (K, 3), result ())``.
    """
    sched, (a0, d, w, trims), checks, late, mean0, cov0, means, covs, (deltas, rates, _) = _run(
        vehicle, velocities, durations, num_steps, mean0, cov0, squarings, statistical)
    num = durations.shape[0]
    ends = jnp.cumsum(durations)
    starts = ends - durations
    idx = jnp.clip(jnp.searchsorted(ends, times, side="left", method="compare_all"), 0,
                   num - 1)
    spacing = ends[-1] / (num_steps - 1)
    # The last grid time at or before t; a grid time on the maneuver's start belongs to
    # the maneuver before (left limit), so the start itself (after its jump) is used.
    k = jnp.clip(jnp.floor(times / spacing), 0, num_steps - 1).astype(jnp.int32)
    k = jnp.where(sched.grid[k] > times, k - 1, k)
    from_grid = sched.grid[k] > starts[idx]
    # States after each event; event e ends grid time place[k − 1], or boundary idx − 1.
    event = jnp.where(from_grid, sched.place[jnp.maximum(k - 1, 0)],
                      sched.boundary[jnp.maximum(idx - 1, 0)])
    at_origin = jnp.where(from_grid, k == 0, idx == 0)
    base_t = jnp.where(from_grid, sched.grid[k], starts[idx])
    m = jnp.where(at_origin[:, None], mean0, means[event])
    cov = jnp.where(at_origin[:, None, None], cov0, unpack_sym(covs[event], 6))
    dl = jnp.where(at_origin[:, None], 0.0, deltas[event])
    closure_rate = jnp.where(at_origin[:, None, None], 0.0, unpack_sym(rates[event], 6))
    h = times - base_t  # >= 0 by the choice of base; unclipped, for exact derivatives
    phi_h, g_h, q_h, phi_s, g_s, ok_ops = step_operators(a0[idx], w, h, squarings)
    tables = sched._replace(phi_sub=phi_s, g_sub=g_s)
    rows = jnp.arange(times.shape[0])
    new, b_t, mid = jax.vmap(lambda m_, j, f, h_, c_, dl_: mean_step(
        vehicle, trims, a0, d, velocities, tables, m_, j, f, h_,
        c_ if statistical else None, None if statistical else dl_))(m, idx, rows, h, cov, dl)
    cov_new = flow_cov(phi_h, b_t, q_h, cov)
    point = mid if statistical else mid + dl
    c = jax.vmap(lambda j, mid_, ca, cb: curvature_drift(vehicle, trims, velocities, j, mid_,
                                                         ca, cb))(idx, point, cov, cov_new)
    half = mv(g_h, c)  # Strang, as flow_cov: half a step, B, half a step
    dl = mv(phi_h, mtv(b_t, mv(phi_h, dl) + half)) + half
    # The closure's covariance source over the partial step, at its group's rate.
    new, cov = new + dl, cov_new + h[:, None, None] * closure_rate
    # The heading check covers the whole internal grid, not only the requested times.
    finite, heading = moment_checks(new, cov)
    heading = (heading[0] & jnp.all(jnp.abs((means + deltas)[:, 5]) < MAX_HEADING_ERROR),
               heading[1])
    reference = reference_at(velocities, durations, idx, times)
    return new, cov, reference, result_code(
        *checks, (jnp.all(ok_ops), RESULTS.too_few_squarings), *late, finite, heading)


def input_ok(velocities, durations):
    """Run-time validity of a plan's values (concrete values are checked eagerly)."""
    return (jnp.all(jnp.isfinite(velocities)) & jnp.all(jnp.isfinite(durations))
            & jnp.all(durations >= 0))


def moment_checks(mean, cov):
    """``(ok, RESULTS member)`` pairs: finite moments, and a mean heading error within
    ±π/2 (see MAX_HEADING_ERROR)."""
    heading_ok = jnp.all(jnp.abs(mean[..., 5]) < MAX_HEADING_ERROR)
    finite = jnp.all(jnp.isfinite(mean)) & jnp.all(jnp.isfinite(
        jnp.diagonal(cov, axis1=-2, axis2=-1)))
    return (finite, RESULTS.nonfinite), (heading_ok, RESULTS.heading_out_of_range)


def reference_at(velocities, durations, idx, times):
    """The exact reference pose at ``times`` (K,) in maneuvers ``idx`` (K,): (K, 3)."""
    starts = jnp.cumsum(durations) - durations
    tau = jnp.clip(times - starts[idx], 0.0, durations[idx])
    return compose(start_poses(velocities, durations)[idx], arc(velocities[idx], tau))
