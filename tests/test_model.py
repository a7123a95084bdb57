"""Vehicles given by nonlinear body dynamics (VehicleModel, otter): against the linear
Vehicle they generalise, finite differences, scipy's least squares, python-control's
LQR, and the nonlinear Monte Carlo of the same model."""

import dataclasses
import warnings

import control
import jax
import jax.numpy as jnp
import numpy as np
import pytest
from conftest import fully_actuated
from scipy.optimize import least_squares

import uncertainty_jax as uj
from uncertainty_jax._dynamics import error_dynamics
from uncertainty_jax._lqr import local_open_loop
from uncertainty_jax._nonlinear import local_drift, local_jacobian_t

TURN = uj.Plan(jnp.array([[1.5, 0.0, 0.0], [1.5, 0.0, 0.15], [1.5, 0.0, 0.0]]),
               jnp.array([20.0, 10.0, 20.0]))


def _f_np(nu, tau, params):
    """The Otter's dynamics evaluated point by point (float64 numpy in, numpy out)."""
    return np.asarray(uj.otter_dynamics(jnp.asarray(nu), jnp.asarray(tau), params))


def _jac_fd(fun, x, h=1e-6):
    return np.stack([(fun(x + h * e) - fun(x - h * e)) / (2 * h) for e in np.eye(x.size)],
                    -1)


def _model_error_vehicle():
    """A towing tank whose controller has a damping model error (â ≠ a) but inverts the
    true b's actuated rows, so that it is exactly a linear model."""
    v = uj.towing_tank()
    return dataclasses.replace(v, model_damping=v.damping * 1.3)


@pytest.mark.parametrize("make", [uj.towing_tank,
                                  pytest.param(fully_actuated, marks=pytest.mark.slow),
                                  pytest.param(_model_error_vehicle, marks=pytest.mark.slow)],
                         ids=["tank", "fully actuated", "model error"])
def test_linear_model_reproduces_the_vehicle(make, paper):
    """The Vehicle written as f = aν + bτ gives today's results to 1e-12: closed form,
    extended propagation, P_pass, the library and the Monte Carlo paths."""
    veh = make()
    if make is fully_actuated:  # its b̂_inv is deliberately imperfect: use the exact one
        veh = dataclasses.replace(veh, feedforward_inverse=jnp.linalg.inv(veh.input_matrix))
    model = uj.VehicleModel.from_vehicle(veh)
    times = jnp.linspace(0.0, 30.0, 31)
    for lin in ("reference", "mean"):
        a, b = uj.propagate(veh, paper, times, linearization=lin), \
            uj.propagate(model, paper, times, linearization=lin)
        np.testing.assert_allclose(b.mean, a.mean, atol=1e-12)
        np.testing.assert_allclose(b.cov, a.cov, atol=1e-12)
        assert np.all(b.valid)
    wall = uj.Segment([4.45, 1.0], [4.45, 3.4])
    np.testing.assert_allclose(uj.pass_probability(model, paper, [wall], num_times=101),
                               uj.pass_probability(veh, paper, [wall], num_times=101),
                               atol=1e-12)
    lib_v = uj.ManeuverLibrary(veh, paper.velocities, paper.durations)
    lib_m = uj.ManeuverLibrary(model, paper.velocities, paper.durations)
    seq = jnp.array([[0, 1, 2], [2, 1, 0]])
    np.testing.assert_allclose(lib_m.propagate(seq).cov, lib_v.propagate(seq).cov, atol=1e-12)
    key = jax.random.key(0)
    s_v = uj.simulate(veh, paper, times, key, 64)
    s_m = uj.simulate(model, paper, times, key, 64)
    np.testing.assert_allclose(s_m.local, s_v.local, atol=1e-12)


def test_otter_linearisation_against_finite_differences():
    """A₀ and d from the model (jacfwd at the trim) against central differences of the
    dynamics and an independent trim by scipy's least_squares; A₀ is also the Jacobian of
    the nonlinear local drift at 0."""
    model = uj.otter()
    params = model.params
    for nu_r in ([1.5, 0.0, 0.0], [1.2, 0.0, 0.15], [0.8, 0.05, -0.2]):
        nu_r = np.array(nu_r)
        trim = model.trim(jnp.asarray(nu_r))
        fit = least_squares(lambda t: _f_np(nu_r, t, params)[[0, 2]], np.zeros(2),
                            xtol=1e-14, ftol=1e-14, gtol=1e-14)
        np.testing.assert_allclose(trim.tau, fit.x, rtol=1e-8)
        assert bool(trim.ok)
        a_nu = _jac_fd(lambda n: _f_np(n, fit.x, params), nu_r)
        b_nu = _jac_fd(lambda t: _f_np(nu_r, t, params), fit.x)
        k = np.asarray(model.gains)
        top = np.concatenate([a_nu - b_nu @ k[:, :3], -b_nu @ k[:, 3:]], -1)
        a0, d, _ = error_dynamics(model, jnp.asarray(nu_r))
        # (central differences straddle the kinks of |r|r and |v + xr| at r = v = 0)
        np.testing.assert_allclose(a0[:3], top, rtol=1e-5, atol=1e-4)
        np.testing.assert_allclose(d[:3], _f_np(nu_r, fit.x, params), atol=1e-10)
        np.testing.assert_allclose(np.asarray(d)[[0, 2]], 0.0, atol=1e-10)  # held rows
        jac_t = local_jacobian_t(model, trim, jnp.asarray(nu_r), jnp.zeros(6))
        np.testing.assert_allclose(jac_t.T, a0, atol=1e-10)
        np.testing.assert_allclose(local_drift(model, trim, jnp.asarray(nu_r), jnp.zeros(6)),
                                   d, atol=1e-12)


def test_scheduled_gains_are_python_controls_lqr_at_each_trim():
    model = uj.otter(scheduled=True)
    vel = np.array([[1.5, 0.0, 0.0], [1.0, 0.0, 0.2], [2.0, 0.0, -0.1]])
    trims = model.trim(jnp.asarray(vel))
    for i, nu_r in enumerate(vel):
        tau = np.asarray(trims.tau[i])
        a_nu = _jac_fd(lambda n: _f_np(n, tau, model.params), nu_r)
        b_nu = _jac_fd(lambda t: _f_np(nu_r, t, model.params), tau)
        a, b = (np.asarray(x) for x in local_open_loop(jnp.asarray(a_nu), jnp.asarray(b_nu),
                                                     jnp.asarray(nu_r)))
        k, _, _ = control.lqr(a, b, np.asarray(model.Q), np.asarray(model.R))
        np.testing.assert_allclose(trims.gains[i], k, rtol=1e-5, atol=1e-5 * np.abs(k).max())
    # The fixed default is the scheduled design at the cruise trim.
    np.testing.assert_allclose(uj.otter().gains, trims.gains[0], rtol=1e-10)


SMALL_GRID = ((1.0, 1.5, 2.0), (0.0,), (-0.2, 0.0, 0.2))


def test_gain_table_is_the_lqr_at_its_nodes_interpolated_between_them():
    """scheduled='table': at the grid's nodes the gains are the exact per-trim design; in
    between, scipy's RegularGridInterpolator of the table; beyond the edges, the edge's;
    and dataclasses.replace designs the table again for a new controller model."""
    from scipy.interpolate import RegularGridInterpolator

    from uncertainty_jax._model import trim_jit

    exact = uj.otter(scheduled=True)
    table = uj.otter(scheduled="table", gain_grid=SMALL_GRID)
    assert table.scheduled and table.gain_table.shape == (3, 1, 3, 2, 6)
    nodes = np.stack(np.meshgrid(*SMALL_GRID, indexing="ij"), -1).reshape(-1, 3)
    rng = np.random.default_rng(3)
    inside = np.stack([rng.uniform(1.0, 2.0, 20), np.zeros(20), rng.uniform(-0.2, 0.2, 20)], -1)
    beyond = np.array([[3.0, 0.0, 0.5], [0.5, 0.0, -0.4]])
    vel = jnp.asarray(np.concatenate([nodes, inside, beyond]))
    want, got = (np.asarray(trim_jit(m, vel).gains) for m in (exact, table))
    np.testing.assert_allclose(got[:9], want[:9], rtol=1e-10, atol=1e-12)
    ref = RegularGridInterpolator((np.array(SMALL_GRID[0]), np.array(SMALL_GRID[2])),
                                  np.asarray(table.gain_table)[:, 0])(inside[:, [0, 2]])
    np.testing.assert_allclose(got[9:29], ref, rtol=1e-12, atol=1e-12)
    # Interpolation on this grid stays within a few percent of the exact design.
    assert np.max(np.abs(got[9:29] - want[9:29])) < 0.05 * np.max(np.abs(want[9:29]))
    np.testing.assert_allclose(got[29:], np.asarray(table.gain_table)[[2, 0], 0, [2, 0]],
                               rtol=1e-12)
    # A replaced controller model gets its own table.
    slower = {**table.control_params, "surge_damping": 2.0 * table.control_params["surge_damping"]}
    other = dataclasses.replace(table, control_params=slower)
    fresh = uj.VehicleModel(uj.otter_dynamics, table.params, table.noise, 2, actuated=(0, 2),
                            Q=table.Q, R=table.R, control_params=slower,
                            gain_grid=SMALL_GRID)
    assert not np.allclose(other.gain_table, table.gain_table)
    np.testing.assert_allclose(other.gain_table, fresh.gain_table, rtol=1e-12)


@pytest.mark.slow
def test_gain_table_is_differentiable_in_the_controller_model():
    """Built inside jax.grad, the table is designed on the traced θ̂ (the Riccati
    solution's implicit derivative): the gradient of a final-time variance matches
    central differences."""
    base = uj.otter()

    def final_var(damping):
        control = {**base.params, "surge_damping": damping}
        model = uj.VehicleModel(uj.otter_dynamics, base.params, base.noise, 2,
                                actuated=(0, 2), Q=base.Q, R=base.R, control_params=control,
                                gain_grid=SMALL_GRID)
        return uj.propagate(model, TURN, jnp.array([50.0])).cov[0, 4, 4]

    x0 = float(base.params["surge_damping"])
    g = float(jax.grad(final_var)(x0))
    h = 1e-4 * x0
    fd = (float(final_var(x0 + h)) - float(final_var(x0 - h))) / (2 * h)
    assert g != 0.0
    np.testing.assert_allclose(g, fd, rtol=2e-4)  # the differences' truncation: 3e-5


@pytest.mark.slow
def test_model_is_jittable_vmappable_and_differentiable_in_plan_and_parameters():
    model = uj.otter()
    # A wall tangent to the outside of the turn, where the mean path swings out 0.68 m.
    th = -np.pi / 2 + 1.45
    at = np.array([30.0, 10.0]) + 10.68 * np.array([np.cos(th), np.sin(th)])
    along = np.array([-np.sin(th), np.cos(th)])
    wall = uj.Segment(at - 2 * along, at + 2 * along)

    def p_pass(scale, surge):
        vel = TURN.velocities.at[1, 2].multiply(scale).at[:, 0].set(surge)
        return uj.pass_probability(model, uj.Plan(vel, TURN.durations), [wall],
                                   linearization="sigma", num_times=101)

    def p_param(damping):
        m = dataclasses.replace(model, params={**model.params, "surge_damping": damping})
        return uj.pass_probability(m, TURN, [wall], num_times=101)

    p0 = float(p_pass(1.0, 1.5))
    assert 0.05 < p0 < 0.95
    np.testing.assert_allclose(jax.jit(p_pass)(1.0, 1.5), p0, rtol=1e-10)
    g = jax.grad(p_pass, argnums=(0, 1))(1.0, 1.5)
    # 1e-6: the placed instants make P_pass piecewise smooth (its slope jumps where an
    # instant crosses a knot), and in the surge its higher derivatives are large; since
    # the Strang step a kink lies 9e-6 from this point and h = 1e-5 was 1.4e-4 off the
    # gradient, h = 1e-6 4e-7 and h = 1e-7 5e-9 (2026-12-18).
    h = 1e-6
    fd = [(p_pass(1.0 + h, 1.5) - p_pass(1.0 - h, 1.5)) / (2 * h),
          (p_pass(1.0, 1.5 + h) - p_pass(1.0, 1.5 - h)) / (2 * h)]
    np.testing.assert_allclose(g, fd, rtol=1e-4, atol=1e-7)
    d0 = float(model.params["surge_damping"])
    g_theta = jax.grad(p_param)(d0)
    fd_theta = (p_param(d0 * (1 + h)) - p_param(d0 * (1 - h))) / (2 * h * d0)
    np.testing.assert_allclose(g_theta, fd_theta, rtol=1e-4, atol=1e-8)
    # A batch of plans is one vmapped program and equals the plans one by one.
    vel = jnp.stack([TURN.velocities, TURN.velocities.at[1, 2].set(-0.15)])
    batch = uj.propagate(model, uj.Plan(vel, TURN.durations), jnp.array([25.0, 50.0]))
    one = uj.propagate(model, uj.Plan(vel[1], TURN.durations), jnp.array([25.0, 50.0]))
    np.testing.assert_allclose(batch.cov[1], one.cov, rtol=1e-10)


def test_float32_model():
    model = jax.tree.map(lambda x: jnp.asarray(x, jnp.float32), uj.otter())
    plan = jax.tree.map(lambda x: jnp.asarray(x, jnp.float32), TURN)
    times = jnp.linspace(0, 50, 11, dtype=jnp.float32)
    ref = uj.propagate(uj.otter(), TURN, times, linearization="mean")
    for lin in ("reference", "mean"):
        m = uj.propagate(model, plan, times, linearization=lin)
        assert m.cov.dtype == jnp.float32 and np.all(m.valid)
    np.testing.assert_allclose(m.cov[1:, 4, 4], ref.cov[1:, 4, 4], rtol=2e-3)


def test_bad_models_are_named():
    noise = np.eye(3) * 1e-4
    with pytest.raises(ValueError, match="'bad shape'.*shape \\(3,\\)"):
        uj.VehicleModel(lambda nu, tau, p: jnp.zeros(2), {}, noise, 2, actuated=(0, 2),
                        gains=np.zeros((2, 6)), name="bad shape")

    def untraceable(nu, tau, p):
        return jnp.asarray(np.asarray(nu) * 2.0)  # numpy on a tracer

    with pytest.raises(TypeError, match="'host'.*cannot be traced"):
        uj.VehicleModel(untraceable, {}, noise, 2, actuated=(0, 2), gains=np.zeros((2, 6)),
                        name="host")
    with pytest.raises(ValueError, match="give fixed gains"):
        uj.VehicleModel(uj.otter_dynamics, uj.otter().params, noise, 2, actuated=(0, 2))
    with pytest.raises(ValueError, match="actuated"):
        uj.VehicleModel(uj.otter_dynamics, uj.otter().params, noise, 2, actuated=(0, 5),
                        gains=np.zeros((2, 6)))
    with pytest.raises(ValueError, match="gains must have shape"):
        uj.VehicleModel(uj.otter_dynamics, uj.otter().params, noise, 2, actuated=(0, 2),
                        gains=np.zeros((3, 6)))
    params = uj.otter().params
    with pytest.raises(ValueError, match="gain_grid schedules designed gains"):
        uj.VehicleModel(uj.otter_dynamics, params, noise, 2, actuated=(0, 2),
                        gains=np.zeros((2, 6)), gain_grid=SMALL_GRID)
    with pytest.raises(ValueError, match="'grid'.*r nodes must be finite and strictly"):
        uj.VehicleModel(uj.otter_dynamics, params, noise, 2, actuated=(0, 2), Q=np.eye(6),
                        R=np.eye(2), gain_grid=((1.0,), (0.0,), (0.1, 0.1)), name="grid")
    with pytest.raises(ValueError, match="three non-empty"):
        uj.VehicleModel(uj.otter_dynamics, params, noise, 2, actuated=(0, 2), Q=np.eye(6),
                        R=np.eye(2), gain_grid=((1.0,), (0.0,)))
    with pytest.raises(ValueError, match="scheduled must be False, True or 'table'"):
        uj.otter(scheduled="yes")
    with pytest.raises(ValueError, match="gain_grid needs scheduled='table'"):
        uj.otter(scheduled=True, gain_grid=SMALL_GRID)
    with pytest.raises(TypeError, match="simulate: vehicle must be"):
        uj.simulate(object(), TURN, [0.0], jax.random.key(0), 1)


def test_trims_the_actuators_cannot_hold_are_reported():
    """3.5 m/s needs more thrust than the Otter's propellers give: a warning names the
    maneuver, the result is trim_infeasible and P_pass is NaN; the other plan is fine."""
    model = uj.otter()
    fast = TURN.velocities.at[2, 0].set(3.5)
    plans = uj.Plan(jnp.stack([TURN.velocities, fast]), TURN.durations)
    with pytest.warns(RuntimeWarning, match=r"'otter', plan \(1,\), maneuver 2.*cannot hold"):
        m = uj.propagate(model, plans, jnp.array([50.0]))
    assert m.result.tolist() == [0, uj.RESULTS.trim_infeasible]
    with pytest.warns(RuntimeWarning, match="maneuver 2"):
        p = uj.pass_probability(model, plans, [uj.Segment([0.0, 9.0], [1.0, 9.0])])
    assert np.isfinite(p[0]) and np.isnan(p[1])
    with pytest.warns(RuntimeWarning, match="cannot hold trims \\[1\\]"):
        lib = uj.ManeuverLibrary(model, jnp.array([[1.5, 0, 0], [3.5, 0, 0]]),
                                 jnp.array([5.0, 5.0]))
    assert lib.propagate(jnp.array([[0, 0], [0, 1]])).result.tolist() == [
        0, uj.RESULTS.trim_infeasible]
    # Unstable closed loop at a trim (the gains' sign flipped): reported as unstable.
    flipped = dataclasses.replace(model, gains=-model.gains)
    with pytest.warns(RuntimeWarning, match="not Hurwitz"):
        m = uj.propagate(flipped, TURN, jnp.array([50.0]))
    assert int(m.result) == uj.RESULTS.unstable
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        assert bool(uj.propagate(model, TURN, jnp.array([50.0])).valid)


def test_trims_found_once_on_the_host_equal_the_traced_path():
    """With concrete values, propagate finds a model's trims, tests them and bounds A₀ in
    one program and then reads them (TrimmedPlans); under jit it finds and tests them
    inside the propagation. Both give the same moments and result codes: a feasible
    plan, an infeasible trim and a closed loop that is not Hurwitz."""
    model = uj.otter()
    fast = TURN.velocities.at[2, 0].set(3.5)
    plans = uj.Plan(jnp.stack([TURN.velocities, fast, TURN.velocities]), TURN.durations)
    times = jnp.array([[0.0, 17.0, 50.0]] * 3)
    traced = jax.jit(lambda m, p, t: uj.propagate(m, p, t, squarings=12))
    for vehicle in (model, dataclasses.replace(model, gains=-model.gains)):
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", RuntimeWarning)
            host = uj.propagate(vehicle, plans, times, squarings=12)
        ref = traced(vehicle, plans, times)
        np.testing.assert_array_equal(host.result, ref.result)
        ok = np.asarray(ref.result) == 0
        np.testing.assert_allclose(host.cov[ok], ref.cov[ok], rtol=1e-12, atol=1e-15)
        np.testing.assert_allclose(host.mean[ok], ref.mean[ok], rtol=1e-12, atol=1e-15)
        if vehicle is model:
            assert host.result.tolist() == [0, uj.RESULTS.trim_infeasible, 0]
    assert host.result.tolist() == [uj.RESULTS.unstable] * 3  # the flipped gains


@pytest.mark.slow
def test_every_public_function_takes_a_model():
    model = uj.otter()
    wall = [uj.Segment([10.0, 8.0], [60.0, 8.0])]
    lib = uj.ManeuverLibrary(model, jnp.array([[1.5, 0, 0], [1.5, 0, 0.15]]),
                             jnp.array([10.0, 10.0]))
    seq = lib.enumerate(2)
    np.testing.assert_allclose(lib.propagate(seq).cov[:, -1],
                               uj.propagate(model, lib.plan(seq), jnp.array([20.0])).cov[:, -1],
                               rtol=1e-9, atol=1e-14)
    assert np.all(np.isfinite(lib.pass_probability(seq, wall)))
    # Through shared prefixes as each alone, with a trim the actuators cannot hold (NaN).
    from uncertainty_jax._library_risk import library_pass, steps_per_maneuver, tree_pass
    from uncertainty_jax._obstacles import cast_obstacles

    with pytest.warns(RuntimeWarning, match="cannot hold trims \\[2\\]"):
        lib3 = uj.ManeuverLibrary(model, jnp.array([[1.5, 0, 0], [1.5, 0, 0.15],
                                                    [3.5, 0, 0]]), jnp.array([10.0] * 3))
    seq3 = lib3.enumerate(2)
    lib3.pass_probability(seq3[:1], wall, placement="uniform")  # its step tables
    args = (model, lib3._tables[steps_per_maneuver(301, 2)], lib3.velocities)
    rest = (jnp.zeros(6), jnp.zeros((6, 6)), cast_obstacles(wall, jnp.float64))
    kw = dict(estimator="rice", log_failure=False, linearization="mean")
    shared = np.asarray(tree_pass(*args, seq3, *rest, **kw))
    alone = np.asarray(library_pass(*args, jnp.asarray(seq3), *rest, **kw))
    np.testing.assert_array_equal(np.isnan(shared), np.any(seq3 == 2, axis=-1))
    np.testing.assert_allclose(shared, alone, rtol=1e-10)

    def perturbed(node):
        base = uj.otter()
        params = {**base.params, "surge_damping": base.params["surge_damping"]
                  * (1 + 0.1 * node[0])}
        return dataclasses.replace(base, params=params, control_params=base.params)

    nodes, weights = uj.gauss_hermite(1, 3)
    um = uj.propagate_uncertain(perturbed, nodes, weights, TURN, jnp.array([25.0, 50.0]))
    assert np.all(um.valid)
    plan, info = uj.tune_plan(model, uj.Plan(jnp.array([[1.0, 0.0, 0.0]]), jnp.array([10.0])),
                              [uj.Segment([5.0, 5.0], [15.0, 5.0])], goal=[20.0, 0.0], goal_tolerance=0.5, min_pass=0.9,
                              speed_bounds=(0.5, 2.0), duration_bounds=(1.0, 40.0), steps=50,
                              num_times=31)
    assert info["feasible"]
    # 19.5 m (the goal tolerance is active) at the 2 m/s bound.
    np.testing.assert_allclose(float(plan.total_duration), 9.75, rtol=1e-3)


@pytest.mark.slow
def test_otter_turn_against_nonlinear_monte_carlo(scheduled=False):
    """The issue's target: on a turn at the Otter's cruise speed, the sigma-point
    propagation's cross-track std within 3 % of 2·10⁴ nonlinear paths at all times and its
    mean within 5 mm; and so, since the third-moment closure, is the default (the
    Jacobian at the mean, with the drift's curvature: the quadratic drag's damping by the
    spread, which the Jacobian alone missed by ~10 %). P_pass of a wall alongside the
    turn within 0.01 + 2σ of the paths' count. (The gain-table Otter against its own
    paths: ``test_vehicle_models_benchmark_quick``.)"""
    model = uj.otter(scheduled=scheduled)
    times = np.linspace(0.0, 50.0, 501)
    n = 20_000
    samples = uj.simulate(model, TURN, times, jax.random.key(11), n, dt=0.01)
    mean, cov = samples.statistics()
    sig = uj.propagate(model, TURN, times, linearization="sigma")
    rel = np.sqrt(sig.cov[1:, 4, 4] / cov[1:, 4, 4]) - 1
    assert np.max(np.abs(rel)) < 0.03, np.max(np.abs(rel))
    assert np.max(np.abs(sig.mean[:, 4] - mean[:, 4])) < 5e-3
    at_mean = uj.propagate(model, TURN, times, linearization="mean")
    assert np.max(np.abs(np.sqrt(at_mean.cov[1:, 4, 4] / cov[1:, 4, 4]) - 1)) < 0.03
    assert np.max(np.abs(at_mean.mean[:, 4] - mean[:, 4])) < 5e-3
    # The reference's turn centre is (0 + 20·1.5, 10); the path swings outward (−y side).
    wall = uj.Segment([30.0, -0.05], [45.0, -0.05])
    # At the default 101 knots (0.5 s apart on this 50 s plan, ‖A₀‖₁h ≈ 10): before the
    # mean's sub-steps and the Strang step at every knot (_extended) this needed 501.
    p = float(uj.pass_probability(model, TURN, [wall], linearization="sigma"))
    p_mean = float(uj.pass_probability(model, TURN, [wall]))
    frac = float(samples.pass_fraction([wall]))
    se = np.sqrt(frac * (1 - frac) / n)
    assert 0.05 < frac < 0.95
    assert abs(p - frac) < 0.01 + 2 * se, (p, frac, se)
    assert abs(p_mean - frac) < 0.01 + 2 * se, (p_mean, frac, se)


def test_hurwitz_test_against_numpy_eigenvalues():
    """The closed-loop stability test (characteristic polynomial and Routh array, no
    eigensolver) against numpy's eigenvalues, away from the imaginary axis."""
    from uncertainty_jax._dynamics import hurwitz

    rng = np.random.default_rng(0)
    a = rng.normal(size=(4000, 6, 6)) - rng.uniform(0.0, 3.0, (4000, 1, 1)) * np.eye(6)
    top = np.max(np.linalg.eigvals(a).real, -1)
    clear = np.abs(top) > 1e-6
    assert 0.2 < np.mean(top < 0) < 0.8
    np.testing.assert_array_equal(np.asarray(hurwitz(jnp.asarray(a)))[clear], (top < 0)[clear])
