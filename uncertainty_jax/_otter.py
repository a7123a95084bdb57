"""A published small craft as a :class:`VehicleModel`: the Otter USV in the horizontal plane.

Maritime Robotics' Otter is a 2 m catamaran with two fixed propellers (port and
starboard), so surge and yaw are actuated and sway is not. The model is the 3-DOF
(surge, sway, yaw) reduction of the 6-DOF model in

- [F21] T. I. Fossen, *Handbook of Marine Craft Hydrodynamics and Motion Control*, 2nd
  ed., Wiley, 2021 (Ch. 3 rigid-body kinetics and ``C_RB``, Ch. 6 added mass, damping
  and cross-flow drag);
- [PVS] T. I. Fossen, Python Vehicle Simulator, ``vehicles/otter.py`` and
  ``lib/gnc.py`` (``cybergalactic/PythonVehicleSimulator``), which gives the Otter's
  numbers.

The numbers are taken from [PVS]; the equations are written here from [F21]. In the
horizontal plane (``w = p = q = 0``, no current):

    M ν̇ = τ − C_RB(ν)ν − C_A(ν)ν − D ν − d_NL(ν) + τ_cf(ν) + w

with ``τ = [T₁ + T₂, 0, l (T₁ − T₂)]`` from the two propeller thrusts ``T₁`` (port) and
``T₂`` (starboard) at lever arm ``l``; these thrusts are the model's two inputs.
"""

from __future__ import annotations

import jax.numpy as jnp
import numpy as np

from ._model import VehicleModel, trim_jit

#: Gravity (m/s²) and water density (kg/m³) of [PVS] ``otter.py``.
_G, _RHO = 9.81, 1025.0
#: Strips of the cross-flow drag integral ([F21] §6.7; [PVS] ``crossFlowDrag`` uses 20).
_STRIPS = 20
#: The published example's surge force, 120 N ([PVS] ``otter.__init__``, ``tau_X``): the
#: craft's cruise, about 1.5 m/s; the default gains are designed there.
CRUISE_SPEED = 1.5


def otter_parameters() -> dict:
    """The Otter's horizontal-plane parameters, each derived from [PVS] ``otter.py``:

    - masses: hull 55 kg, payload 25 kg at ``r_p = (0, 0, −0.35)`` m, hull CG at
      ``(0.2, 0, −0.2)`` m, so ``m = 80`` kg with ``x_g = 0.1375`` m;
    - yaw inertia about the CG (the published ``I_g``): ``55 (L/4)² + 55 x_g²`` =
      14.79 kg m², with L = 2.0 m; about the origin ``I_z + m x_g²`` ([F21] (3.44));
    - added mass ("best practice" in [PVS]): ``X_u̇ = −0.1·55``, ``Y_v̇ = −1.5·55``,
      ``N_ṙ = −1.7 I_z``; the Munk moment in yaw is neglected, as in [PVS];
    - linear damping: ``X_u = −24.4 g / U_max`` with ``U_max = 6`` knots (the bollard
      pull of 24.4 kgf at top speed), ``Y_v = 0``, ``N_r = −M₆₆ / T_yaw`` with
      ``T_yaw = 1`` s; quadratic yaw damping ``10 |N_r| |r| r``;
    - **one addition of ours**, ``Y_v = −2 (½ ρ_w T C_d L) · 0.1`` (about −40 N s/m): the
      cross-flow drag's equivalent linear damping at a sway speed of 0.1 m/s. The
      published ``Y_v = 0`` leaves the sway momentum plus ``(m − X_u̇) u ψ`` conserved in
      the straight-line linearisation (no sway force depends on ``v`` or ``ψ`` to first
      order, and the propellers give none), so no feedback can stabilise it, the LQR
      does not exist, and the closed form's variance would grow without bound where the
      real craft's cross-flow drag holds it;
    - cross-flow drag by strip theory, ``½ ρ_w T C_d`` per metre with
      ``ρ_w = 1026`` kg/m³ ([PVS] ``gnc.crossFlowDrag``), draft
      ``T = (m / ρ) / (2 C_b B_p L)`` with ``C_b = 0.4`` and pontoon beam
      ``B_p = 0.25`` m, and Hoerner's 2-D coefficient ``C_d`` at ``B_p / 2T = 0.64``,
      interpolated between the points (0.5585, 1.0836) and (0.6464, 0.9986) of the
      curve as digitised in [PVS] ``gnc.Hoerner``;
    - propellers at ``y = ∓0.395`` m; thrust limits per propeller
      ``0.5 · 24.4 g`` N ahead and ``0.5 · 13.6 g`` N astern (from the published
      ``n_max``, ``n_min`` and bollard coefficients).

    **Returns:** a dict of floats (and the mass matrix ``M``, (3, 3)), the ``params``
    of :func:`otter_dynamics`.
    """
    m_hull, m_pay, length = 55.0, 25.0, 2.0
    mass = m_hull + m_pay
    x_g = (m_hull * 0.2 + m_pay * 0.0) / mass
    iz = m_hull * (0.25 * length) ** 2 + m_hull * x_g ** 2
    x_ud, y_vd, n_rd = -0.1 * m_hull, -1.5 * m_hull, -1.7 * iz
    mass_matrix = np.array([[mass - x_ud, 0.0, 0.0],
                            [0.0, mass - y_vd, mass * x_g],
                            [0.0, mass * x_g, iz + mass * x_g ** 2 - n_rd]])
    u_max = 6 * 0.5144
    x_u = -24.4 * _G / u_max
    n_r = -mass_matrix[2, 2] / 1.0
    draft = (mass / _RHO) / (2 * 0.4 * 0.25 * length)
    ratio = 0.25 / (2 * draft)
    c_d = np.interp(ratio, [0.5585, 0.6464], [1.0836, 0.9986])
    crossflow = 0.5 * 1026.0 * draft * c_d
    return {
        "mass_matrix": mass_matrix,
        "mass": mass, "x_g": x_g,
        "added_mass_surge": -x_ud, "added_mass_sway": -y_vd,
        "surge_damping": -x_u, "yaw_damping": -n_r, "yaw_damping_quadratic": -10.0 * n_r,
        "sway_damping": 2.0 * crossflow * length * 0.1,
        "crossflow": crossflow, "length": length,
        "arm": 0.395,
        "thrust_ahead": 0.5 * 24.4 * _G, "thrust_astern": 0.5 * 13.6 * _G,
    }


def otter_dynamics(nu, tau, params):
    """``ν̇ = M⁻¹(τ − C_RB(ν)ν − C_A(ν)ν − Dν − d_NL(ν) + τ_cf(ν))`` for ``ν = [u, v, r]``
    and ``τ = [T₁, T₂]`` (N); see the module docstring and :func:`otter_parameters`.

    - ``C_RB(ν)ν = [−m(v + x_g r) r, m u r, m x_g u r]`` ([F21] (6.99), origin at the CO);
    - ``C_A(ν)ν = [Y_v̇ v r, −X_u̇ u r, 0]`` (Munk moment neglected);
    - ``Dν + d_NL = [−X_u u, −Y_v v, −N_r r + 10|N_r||r| r]``;
    - ``τ_cf = −½ρ T C_d ∫ [1, x] |v + x r|(v + x r) dx`` over the length, by the midpoint
      rule on 20 strips.
    """
    p = params
    u, v, r = nu[0], nu[1], nu[2]
    m, x_g = p["mass"], p["x_g"]
    x = p["length"] * ((jnp.arange(_STRIPS, dtype=nu.dtype) + 0.5) / _STRIPS - 0.5)
    flow = v + x * r
    drag = -p["crossflow"] * jnp.abs(flow) * flow * (p["length"] / _STRIPS)
    force = jnp.stack([
        tau[0] + tau[1] + m * (v + x_g * r) * r + p["added_mass_sway"] * v * r
        - p["surge_damping"] * u,
        -m * u * r - p["added_mass_surge"] * u * r - p["sway_damping"] * v + jnp.sum(drag),
        p["arm"] * (tau[0] - tau[1]) - m * x_g * u * r - p["yaw_damping"] * r
        - p["yaw_damping_quadratic"] * jnp.abs(r) * r + jnp.sum(x * drag),
    ])
    return _solve3(p["mass_matrix"], force)


def _solve3(a, b):
    """``a⁻¹ b`` for one 3×3 system by Cramer's rule (no LU call per path and step)."""
    c0, c1, c2 = a[:, 0], a[:, 1], a[:, 2]
    det = jnp.dot(c0, jnp.cross(c1, c2))
    return jnp.stack([jnp.dot(b, jnp.cross(c1, c2)), jnp.dot(c0, jnp.cross(b, c2)),
                      jnp.dot(c0, jnp.cross(c1, b))]) / det


#: The default ``gain_grid`` of ``otter(scheduled="table")``: surge 0.25–3.0 m/s every
#: 0.25 m/s (the craft's top speed is about 3 m/s), no sway, yaw rate ±0.5 rad/s every
#: 0.1 rad/s; 132 nodes.
OTTER_GAIN_GRID = (tuple(0.25 * np.arange(1, 13)), (0.0,), tuple(0.1 * np.arange(-5, 6)))


def otter(noise=None, *, scheduled: bool | str = False, Q=None, R=None,
          design_speed: float = CRUISE_SPEED, gain_grid=None) -> VehicleModel:
    """The Otter USV (horizontal plane) under the paper's full-state feedback.

    - Plant: :func:`otter_dynamics` with :func:`otter_parameters`; inputs the two
      propeller thrusts (N), saturated at their published limits; surge and yaw are
      actuated, sway is not (its trim residual is the forcing ``d``).
    - ``noise``: ``W_ν`` (a scalar multiplies ``diag(1, 1, 0.1)``, or a 3×3 matrix);
      default ``10⁻⁴ diag(1, 1, 0.1)`` (white-noise intensities of the accelerations,
      m²/s³ and rad²/s³; a cross-track std of about 4 cm at 1.5 m/s). This disturbance
      level is this library's choice, not a published figure; at ten times it the
      quadratic drag makes the spread itself a damping that even ``"sigma"`` captures
      only to about 5 % (``benchmarks/README.md``).
    - Gains: LQR with Bryson's weights (default ``Q = diag(1/0.1², 1/0.1², 1/0.05²,
      1/0.5², 1/0.5², 1/0.1²)`` on ``[u, v, r, x, y, ψ]`` errors, ``R = I₂/50²`` on the
      thrusts); fixed, designed at ``design_speed`` straight ahead (default 1.5 m/s,
      the published example's cruise); with ``scheduled=True`` designed exactly at
      each trim (one Riccati solve per maneuver and plan); with ``scheduled="table"``
      designed once at the nodes of ``gain_grid`` (default ``OTTER_GAIN_GRID``: 12 speeds
      0.25–3 m/s, no sway, 11 yaw rates within ±0.5 rad/s) and
      interpolated between them, as an on-board scheduler does (a plan then costs about
      1.1× what it costs with fixed gains; see :class:`VehicleModel`).
    """
    if scheduled not in (False, True, "table"):
        raise ValueError(f"otter: scheduled must be False, True or 'table', got {scheduled!r}")
    if gain_grid is not None and scheduled != "table":
        raise ValueError("otter: gain_grid needs scheduled='table'")
    params = {k: jnp.asarray(v) for k, v in otter_parameters().items()}
    if noise is None:
        noise = 1e-4
    noise = jnp.asarray(noise, dtype=params["mass"].dtype)
    if noise.ndim == 0:
        noise = noise * jnp.diag(jnp.asarray([1.0, 1.0, 0.1], noise.dtype))
    q = jnp.diag(1.0 / jnp.asarray([0.1, 0.1, 0.05, 0.5, 0.5, 0.1]) ** 2) if Q is None \
        else jnp.asarray(Q)
    r = jnp.eye(2) / 50.0 ** 2 if R is None else jnp.asarray(R)
    limits = (jnp.full((2,), -params["thrust_astern"]), jnp.full((2,), params["thrust_ahead"]))
    if scheduled == "table":
        return VehicleModel(otter_dynamics, params, noise, 2, actuated=(0, 2), Q=q, R=r,
                            input_limits=limits, name="otter",
                            gain_grid=OTTER_GAIN_GRID if gain_grid is None else gain_grid)
    model = VehicleModel(otter_dynamics, params, noise, 2, actuated=(0, 2), Q=q, R=r,
                         input_limits=limits, name="otter")
    if scheduled:
        return model
    # The scheduled design at the design trim is the fixed gain (compiled: eagerly, the
    # Riccati iteration alone takes seconds of op-by-op dispatch).
    gains = trim_jit(model, jnp.asarray([design_speed, 0.0, 0.0], params["mass"].dtype)).gains
    return VehicleModel(otter_dynamics, params, noise, 2, actuated=(0, 2), gains=gains,
                        Q=q, R=r, input_limits=limits, name="otter")
