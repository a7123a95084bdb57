"""Moments linearised about the nonlinear mean path (an extended, EKF-style propagation).

The paper linearises the error dynamics about the reference, ``e₀ = 0``. In a turn the
mean error is not small (the towing tank's mean heading error reaches 0.23 rad in plan
(48)), and that linearisation then misplaces the mean path and the covariance. Here
instead, per maneuver, with ``F`` the exact local drift (:func:`._nonlinear.local_drift`),
``A(e) = ∂F/∂e`` by forward-mode autodiff:

    ṁ = F(m),        Σ̇ = A(m) Σ + Σ A(m)ᵀ + W,            cf. (32), (40)
    δ̇ = A(m) δ + ½ tr(∂²F(m) Σ),       E[e₀] ≈ m + δ

``m`` follows the noise-free nonlinear closed loop, the covariance is propagated with the
Jacobian along it, and ``δ`` is the shift of the mean that the spread itself causes
through the drift's curvature (``E[F(e)] ≈ F(m) + ½ tr(∂²F Σ)``). These are the first two
orders of the small-noise expansion about the noise-free path (the linear-noise
approximation with its mean correction; N. G. van Kampen, *Stochastic Processes in
Physics and Chemistry*, ch. X; R. Grima, J. Chem. Phys. 133, 035101, 2010). Taking the
Jacobian at ``m + δ`` instead (the second-order filter's mean fed back) measured
worse against the nonlinear Monte Carlo: the cross-track std 1.16 % off on plan (48),
against 0.86 % with the Jacobian along ``m`` (``benchmarks/README.md``).

The transition rule (44)-(45) between maneuvers is exact for the nonlinear loop too
(``δ`` and ``Σ`` do not jump). At ``m ≡ 0`` (a straight plan without model error) the
covariance is the paper's exactly; the mean is not, by ``δ``: the heading's spread alone
shortens the progress (``cos ψ_e < 1``), by about ``½ u_r Σ_ψψ`` per second before the
feedback.

**Discretisation**, on a grid of steps of length ``h``, each step within one maneuver
(of constant ``A₀``, ``d``), exact for the linear part and stiffly stable:

- mean, exponential Heun: with ``N(e) = F(e) − A₀e − d``, ``Φ = e^{A₀h}`` and
  ``G = ∫₀^h e^{A₀s} ds``, ``m* = Φm + G(d + N(m))`` and
  ``m⁺ = Φm + G(d + ½(N(m) + N(m*)))``;
- covariance, splitting ``A(m) = A₀ + ΔA``: the exact reference-linear flow
  ``Σ ← ΦΣΦᵀ + Q`` (the operators of ``_transition``) and ``Σ ← BΣBᵀ`` with
  ``B = e^{hΔA(m_mid)}`` (a third-order series; ``‖hΔA‖`` is small), in alternating
  order from step to step, so that every pair of steps is a symmetric composition; the
  partial step to a requested time (:func:`moments_at`) is a Strang step;
- the correction ``δ``, split the same way (``δ ← BΦδ + BGc`` or ``ΦBδ + Gc``), with
  ``c = ½ tr(∂²F Σ)`` by central differences (:func:`curvature_drift`) once per pair of
  steps, at the point between them (the midpoint rule over the pair); in the partial
  step at the step's midpoint, with the mean of its two covariances.

All are second order in ``h``: on plan (48) with 0.1 s steps the cross-track std is
within 3·10⁻⁴ (relative) of ``solve_ivp`` on the ODEs above, 4·10⁻⁵ at 0.05 s (tests).
"""

from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp

from ._dynamics import error_dynamics, trim_checks
from ._linalg import (congruence, mm, mt, mtv, mv, pack_sym, sym,
                      transposed_sandwich, unpack_sym)
from ._moments import RESULTS, result_code
from ._nonlinear import local_drift, local_jacobian_t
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
    phi: jax.Array         # (4M + 1, 6, 6) e^{A₀h} per (kind, maneuver), and idle
    q: jax.Array           # (4M + 1, 6, 6) the noise integral over h
    g: jax.Array           # (4M + 1, 6, 6) ∫₀^h e^{A₀s} ds
    jumps: jax.Array       # (M, 6) the jump −Δν_r after each maneuver (zero after the last)
    idle: jax.Array        # () the table row of zero length
    ok: jax.Array          # () the operators are within their doublings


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
    # One more row of zero length: the inert step that pads the events to pairs.
    lengths = jnp.append(lengths.reshape(-1), 0.0)
    phi_h, g_h, q_h, ok_ops = transition(jnp.concatenate([jnp.tile(a0, (4, 1, 1)), a0[:1]]),
                                         None, w, 0.5 * lengths, squarings, integral=True)
    jumps = jnp.concatenate([velocities[1:] - velocities[:-1], jnp.zeros((1, 3), dtype)])
    jumps = jnp.concatenate([jumps, jnp.zeros_like(jumps)], axis=-1)
    place, boundary = inverse[: num_times - 1], inverse[num_times - 1:]
    out_idx = jnp.concatenate([jnp.zeros((1,), idx.dtype), idx[place]])
    return GridSchedule(idx, kind * num + idx, h, right_b & (idx < num - 1),
                        place, boundary, out_idx, grid, mm(phi_h, phi_h),
                        congruence(phi_h, q_h) + q_h, g_h + mm(phi_h, g_h), jumps,
                        jnp.asarray(4 * num), jnp.all(ok_ops))


def mean_step(vehicle, trims, a0, d, velocities, sched, m, j, f, h, cov=None):
    """One step of the noise-free path, and the linearisation along it; see the module
    docstring.

    Returns ``(m⁺, Bᵀ, m_mid)``: the new point of the path (before any jump); the
    transpose of ``B = e^{hΔA}`` with ``ΔA = A − A₀``, the factor that the linearised
    error's flow adds to the reference-linear one; and the step's midpoint.
    ``A`` is the Jacobian at ``m_mid``; given the covariance ``cov``
    (``linearization="sigma"``), it is the statistical linearisation ``E[∂F/∂e]`` over
    ``N(m_mid, Σ)`` (which by Stein's lemma makes ``E[F(e)(e − m)ᵀ] = E[∂F/∂e] Σ`` in
    the covariance equation), by the unscented points of :func:`sigma_points`.
    """
    a, dj, nu, trim = a0[j], d[j], velocities[j], trims.at(j)
    lin = mv(sched.phi[f], m)
    gg = sched.g[f]

    def n(e):
        return local_drift(vehicle, trim, nu, e) - mv(a, e) - dj

    n0 = n(m)
    pred = lin + mv(gg, dj + n0)
    new = lin + mv(gg, dj + 0.5 * (n0 + n(pred)))
    mid = 0.5 * (m + new)
    if cov is None:
        jac = local_jacobian_t(vehicle, trim, nu, mid)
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


def cholesky_psd(s):
    """Lower Cholesky factor of a symmetric PSD (6, 6) matrix, written out (a batched
    LAPACK call per matrix is slow on XLA's CPU backend); pivots at or below rounding
    give a zero column, with zero derivative."""
    n = s.shape[-1]
    eps = jnp.finfo(s.dtype).eps
    scale = jnp.max(jnp.abs(jnp.diagonal(s)))
    cols = []
    for j in range(n):
        d = s[j, j] - sum(cols[k][j] ** 2 for k in range(j)) if j else s[j, j]
        ok = d > 64 * eps * scale
        root = jnp.sqrt(jnp.where(ok, d, 1.0))
        rest = s[:, j] - sum(cols[k] * cols[k][j] for k in range(j)) if j else s[:, j]
        col = jnp.where(ok, rest / root, 0.0)
        col = jnp.where(jnp.arange(n) > j, col, 0.0).at[j].set(jnp.where(ok, root, 0.0))
        cols.append(col)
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
    means, covs, deltas = scan_events(vehicle, trims, a0, d, velocities, sched, mean0, cov0,
                                      statistical)
    return sched, (a0, d, w, trims), checks, late, mean0, cov0, means, covs, deltas


def scan_events(vehicle, trims, a0, d, velocities, sched, mean0, cov0, statistical,
                delta0=None):
    """The mean path, covariance and correction ``δ`` after every event of ``sched``
    (after its jump, if any): (E, 6), (E, 21) packed, (E, 6), from ``δ = delta0`` (zero
    by default) at the start. ``trims``, ``a0``, ``d``,
    ``velocities`` are per maneuver (``sched.idx`` indexes them); ``sched.op_index``
    indexes the operator tables ``sched.phi``, ``sched.q``, ``sched.g``, whose row
    ``sched.idle`` is a step of zero length. Any schedule of this form serves: a plan's
    (:func:`grid_schedule`) or a maneuver library's, built from operators computed once
    per trim (:mod:`._library_risk`)."""

    def one(carry, x):
        m, cov = carry
        j, f, h, jump, b_first = x
        new, b_t, _ = mean_step(vehicle, trims, a0, d, velocities, sched, m, j, f, h,
                                cov if statistical else None)
        # B after the linear flow, ``B(ΦΣΦᵀ + Q)Bᵀ``, or before it, ``Φ(BΣBᵀ)Φᵀ + Q``:
        # one expression with the factors chosen by ``b_first``, so that the step is
        # traced (and compiled) once for both. Only the triangles are stored
        # (pack_sym), so the products are not symmetrised.
        phi_t, q = mt(sched.phi[f]), sched.q[f]
        first, second = jnp.where(b_first, b_t, phi_t), jnp.where(b_first, phi_t, b_t)
        cov = (transposed_sandwich(second, transposed_sandwich(first, cov)
                                   + jnp.where(b_first, 0.0, q)) + jnp.where(b_first, q, 0.0))
        new = new - jnp.where(jump, sched.jumps[j], 0.0)
        return (new, cov), (new, cov, b_t)

    def pair(carry, x):
        # Two steps, the correction B after the linear flow, then before it: a
        # symmetric composition, second order like Strang's, at 2/3 of its products.
        m, cov, dl = carry
        x1, x2 = jax.tree.map(lambda v: v[0], x), jax.tree.map(lambda v: v[1], x)
        _, (ms, covs, bs) = jax.lax.scan(one, (m, cov), x + (jnp.array([False, True]),))
        (m1, m2), (cov1, cov2), (b1, b2) = ms, covs, bs
        # δ̇ = A(m)δ + c, split as the covariance is, with c at the pair's midpoint (the
        # midpoint rule over the two steps: second order, at one evaluation per pair).
        c = curvature_drift(vehicle, trims, velocities, x2[0], m1, cov1, cov1)
        f1, f2 = x1[1], x2[1]
        dl1 = mtv(b1, mv(sched.phi[f1], dl) + mv(sched.g[f1], c))
        dl2 = mv(sched.phi[f2], mtv(b2, dl1)) + mv(sched.g[f2], c)
        return (m2, cov2, dl2), (jnp.stack([m1, m2]),
                                 jnp.stack([pack_sym(cov1), pack_sym(cov2)]),
                                 jnp.stack([dl1, dl2]))

    xs = (sched.idx, sched.op_index, sched.h, sched.jump)
    events = sched.h.shape[0]
    if events % 2:  # pad with an inert step: zero length, no jump
        xs = (jnp.append(xs[0], xs[0][-1]), jnp.append(xs[1], sched.idle),
              jnp.append(xs[2], 0.0), jnp.append(xs[3], False))
    xs = jax.tree.map(lambda v: v.reshape((-1, 2) + v.shape[1:]), xs)
    delta0 = jnp.zeros_like(mean0) if delta0 is None else delta0
    _, (means, covs, deltas) = jax.lax.scan(pair, (mean0, cov0, delta0), xs)
    means = means.reshape((-1, 6))[:events]
    covs = covs.reshape((-1, covs.shape[-1]))[:events]
    deltas = deltas.reshape((-1, 6))[:events]
    return means, covs, deltas


def grid_moments(vehicle, velocities, durations, num_times, mean0, cov0, squarings,
                 statistical=False):
    """One plan: moments on ``linspace(0, T, num_times)``, linearised about the mean.

    **Arguments:** ``vehicle`` (unbatched), ``velocities`` (M, 3), ``durations`` (M,),
    ``num_times`` K (static), ``mean0`` (6,), ``cov0`` (6, 6), ``squarings`` (static,
    doublings for the half-spacing operators), ``statistical`` (static: the sigma-point
    linearisation of :func:`mean_step`).

    **Returns:** ``(mean (K, 6), cov (K, 6, 6), reference (K, 3), idx (K,),
    result ())``, ``result`` a :class:`RESULTS` code;
    ``idx`` is the maneuver of each time (left limits on boundaries, as in
    :func:`propagate`).
    """
    sched, _, checks, late, mean0, cov0, means, covs, deltas = _run(
        vehicle, velocities, durations, num_times, mean0, cov0, squarings, statistical)
    mean = jnp.concatenate([mean0[None], (means + deltas)[sched.place]])
    cov = jnp.concatenate([cov0[None], unpack_sym(covs[sched.place], 6)])
    reference = reference_at(velocities, durations, sched.out_idx, sched.grid)
    return mean, cov, reference, sched.out_idx, result_code(*checks, *late,
                                                            *moment_checks(mean, cov))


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
    :mod:`._nodes`."""
    sched, (_, _, _, trims), checks, late, mean0, cov0, means, covs, deltas = _run(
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
    return times, mean, cov, reference, idx, ((mean_left, idx_left, rate_left), rate), \
        result_code(*checks, *late, *moment_checks(mean, cov))


def moments_at(vehicle, velocities, durations, times, mean0, cov0, num_steps, squarings,
               statistical=False):
    """One plan: moments linearised about the mean at any ``times`` (K,), any order.

    The mean path and covariance are stepped on the internal grid
    ``linspace(0, T, num_steps)`` (with the maneuver ends), and each requested time is
    reached by one more, partial step from the last grid time or maneuver start before
    it, in its own maneuver (left limits on boundaries, as in :func:`propagate`).

    **Returns:** ``(mean (K, 6), cov (K, 6, 6), reference (K, 3), result ())``.
    """
    sched, (a0, d, w, trims), checks, late, mean0, cov0, means, covs, deltas = _run(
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
    h = times - base_t  # >= 0 by the choice of base; unclipped, for exact derivatives
    phi_h, g_h, q_h, ok_ops = transition(a0[idx], None, w, 0.5 * h, squarings,
                                         integral=True)
    tables = sched._replace(phi=mm(phi_h, phi_h), g=g_h + mm(phi_h, g_h))
    rows = jnp.arange(times.shape[0])
    new, b_t, mid = jax.vmap(lambda m_, j, f, h_, c_: mean_step(
        vehicle, trims, a0, d, velocities, tables, m_, j, f, h_,
        c_ if statistical else None))(m, idx, rows, h, cov)
    cov_new = flow_cov(phi_h, b_t, q_h, cov)
    c = jax.vmap(lambda j, mid_, ca, cb: curvature_drift(vehicle, trims, velocities, j, mid_,
                                                         ca, cb))(idx, mid, cov, cov_new)
    half = mv(g_h, c)  # Strang, as flow_cov: half a step, B, half a step
    dl = mv(phi_h, mtv(b_t, mv(phi_h, dl) + half)) + half
    new, cov = new + dl, cov_new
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
