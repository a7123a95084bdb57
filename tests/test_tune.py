"""tune_plan / tune_plans: a converged local optimum, constraints re-checked with the
public functions, and every start of a batch tuned; bad and infeasible input."""

import threading

import numpy as np
import pytest

import uncertainty_jax as uj
from uncertainty_jax._batching import _NoBar

WALL = uj.Segment([4.455, 0.0], [4.455, 2.5])
GOAL = np.array([1.315, 3.957])  # where plan (48) ends


def _end(tank, plan):
    return np.asarray(uj.propagate(tank, plan, plan.total_duration[None]).reference[0])


@pytest.mark.slow
def test_tunes_the_paper_plan_to_a_local_optimum(tank, paper):
    p0 = float(uj.pass_probability(tank, paper, [WALL]))
    assert 0.75 < p0 < 0.9  # infeasible start for min_pass = 0.95
    tuned, info = uj.tune_plan(tank, paper, [WALL], GOAL, 0.2, 0.95)
    assert info["feasible"] and info["converged"] and info["kkt_residual"] < 1e-4
    # Constraints hold on the result, checked independently of the optimiser.
    assert float(uj.pass_probability(tank, tuned, [WALL])) >= 0.95 - 1e-3
    dist = np.linalg.norm(_end(tank, tuned)[:2] - GOAL)
    assert dist <= 0.2 * (1 + 1e-3)
    # The goal constraint is active at the optimum: it sits on its bound.
    assert dist == pytest.approx(0.2, abs=1e-4)
    vel, dur = np.asarray(tuned.velocities), np.asarray(tuned.durations)
    assert np.all((vel[:, 0] >= 0.05) & (vel[:, 0] <= 0.5))
    assert np.all(np.abs(vel[:, 2]) <= 0.4) and np.all((dur >= 0.5) & (dur <= 30))
    assert info["objective"] == pytest.approx(float(tuned.total_duration))
    assert float(tuned.total_duration) < 0.5 * 30.0
    # Local optimality, checked by another method: scipy's trust-constr started at the
    # result on the same problem written with the public functions finds nothing better.
    import jax
    import jax.numpy as jnp
    from scipy.optimize import NonlinearConstraint, minimize

    sway = paper.velocities[:, 1]

    def constraints(x):
        x = x.reshape(3, 3)
        plan = uj.Plan(jnp.stack([x[:, 0], sway, x[:, 1]], -1), x[:, 2])
        lf = uj.pass_probability(tank, plan, [WALL], num_times=151, log_failure=True)
        end = uj.propagate(tank, plan, plan.total_duration[None]).reference[0, :2]
        return jnp.stack([lf - np.log1p(-0.95), jnp.sum((end - GOAL) ** 2) - 0.04])

    x0 = np.stack([vel[:, 0], vel[:, 2], dur], -1).ravel()
    ends = []
    for radius in (0.1, 0.01):
        res = minimize(lambda x: x.reshape(3, 3)[:, 2].sum(), x0, method="trust-constr",
                       jac=lambda x: np.tile([0.0, 0.0, 1.0], 3),
                       bounds=[(0.05, 0.5), (-0.4, 0.4), (0.5, 30.0)] * 3,
                       constraints=[NonlinearConstraint(
                           jax.jit(constraints), -np.inf, 0.0,
                           jac=jax.jit(jax.jacrev(constraints)))],
                       options={"maxiter": 1000, "xtol": 1e-10, "initial_tr_radius": radius})
        if res.constr_violation <= 1e-6:
            ends.append(res.x.reshape(3, 3)[:, 2].sum())
    # Only a feasible end point is a counterexample, so at least one of the two first
    # radii must end feasible: after 100 iterations trust-constr stopped infeasible (its
    # end 0.6 m from the goal, 0.2 m allowed), which made the comparison void; with the
    # Edgeworth law of the rates (2026-12-21) and its default first radius (1) it stopped
    # after 1000 iterations 0.385 infeasible, with 0.1 feasible at 9.62 s (the tuned
    # plan: 8.94 s; SLSQP from it stays there). From a result on the goal's bound by
    # +6·10⁻¹⁶ (2026-12-25), 0.1 stopped 1.1·10⁻³ infeasible and 0.01 feasible at 9.73 s.
    assert ends, "trust-constr ended infeasible from both first radii"
    assert min(ends) >= float(tuned.total_duration) * (1 - 2e-3)


@pytest.mark.slow
def test_a_start_through_an_obstacle_is_steered_out(tank):
    """A straight start whose mean path runs through a box (P_pass 0.009): the risk
    constraint on the logit of the failure probability still has a gradient there
    (on log(1 − P_pass) SLSQP stopped at the start, 'Inequality constraints
    incompatible'). The result is feasible when re-checked with the public functions,
    converged, and within 2 % of the benchmark's best time for this problem (7.7629 s,
    32 starts; trust-constr multi-start 7.7630 s)."""
    box = uj.Polygon([[1.8, -0.35], [2.3, -0.35], [2.3, 0.25], [1.8, 0.25]])
    start = uj.Plan([[0.3, 0.0, 0.0]] * 3, [4.5, 4.5, 4.5])
    assert float(uj.pass_probability(tank, start, [box], num_times=151)) < 0.01
    tuned, info = uj.tune_plan(tank, start, [box], [4.0, 0.0], 0.15, 0.95)
    assert info["feasible"] and info["converged"], info["message"]
    assert float(uj.pass_probability(tank, tuned, [box], num_times=151)) >= 0.95 - 1e-3
    assert np.linalg.norm(_end(tank, tuned)[:2] - [4.0, 0.0]) <= 0.15 * (1 + 1e-3)
    assert info["objective"] <= 1.02 * 7.7629


@pytest.mark.slow
def test_an_infeasible_start_is_restored_before_it_is_tuned(tank, paper):
    """The paper plan past a wall and a triangle inside its turn (the tuning benchmark's
    two-obstacle scenario): the start is infeasible (P_pass 0.857 against 0.9). Tuned
    from it by SLSQP alone, the first steps crossed the whole box and the result was a
    loop at full yaw rate (24.65 s, 2.76x the optimum, or 51.57 s). Restored first, it
    reaches the benchmark's best time for this problem (8.9425 s, trust-constr
    multi-start and 7 starts of tune_plans) within 2 %, converged, and its constraints
    hold when re-checked with the public functions."""
    tri = uj.Polygon([[3.55, 0.9], [4.12, 1.2], [3.55, 1.5]])
    assert 0.8 < float(uj.pass_probability(tank, paper, [WALL, tri], num_times=151)) < 0.9
    tuned, info = uj.tune_plan(tank, paper, [WALL, tri], GOAL, 0.2, 0.9)
    assert info["feasible"] and info["converged"], info["message"]
    assert info["objective"] <= 1.02 * 8.9425
    assert float(uj.pass_probability(tank, tuned, [WALL, tri], num_times=151)) >= 0.9 - 1e-3
    assert np.linalg.norm(_end(tank, tuned)[:2] - GOAL) <= 0.2 * (1 + 1e-3)
    # The restoration's iterates come first in the history: P_pass rises to feasible
    # within them, and the goal, met at the start, stays close (no jump across the box).
    p_hist = np.asarray(info["history"]["p_pass"])
    first = int(np.argmax(p_hist >= 0.9))
    assert 0 < first <= 10
    assert np.max(np.asarray(info["history"]["goal_distance"][:first + 1])) < 0.5


@pytest.mark.slow
def test_the_programs_jacobian_by_either_mode_and_by_central_differences(tank, paper,
                                                                       monkeypatch):
    """The tuner's program differentiates the risk by forward mode through the moments for
    one row and by reverse mode for a batch: both Jacobians of the constraints agree with
    each other and with central differences of the constraints' values, near the README
    scenario's start (P_pass 0.86: the risk's gradient is far from zero). Its durations
    are moved off 10 s: with 10, 10, 10 and 151 even times two times fall on the
    maneuvers' ends, where the trapezoid rule's value has a kink in the durations (the
    integrand's slope changes there) and the derivative is one-sided (checked: 1.3·10⁻⁴
    from central differences on the first duration's, 20x on the others')."""
    from uncertainty_jax import _tune

    calls = []
    original = _tune._single_start_programs

    def spy(key, z, consts, static, sway, t0):
        calls.append((z, consts, static, sway, t0))
        return original(key, z, consts, static, sway, t0)

    monkeypatch.setattr(_tune, "_single_start_programs", spy)
    start = uj.Plan(paper.velocities, np.array([10.03, 9.97, 10.01]))
    uj.tune_plan(tank, start, [WALL], GOAL, 0.2, 0.95, steps=1)
    z, consts, static, sway, t0 = calls[0]
    assert z.shape[0] == 1
    programs = original(("test",), z, consts, static, sway, t0)

    def forward(zz):  # the single start's two programs: forward mode through the moments
        return [np.asarray(v) for v in _tune._run_single(programs, zz, consts, sway, t0)]

    def reverse(zz):  # the batch's program, every row the same start: reverse mode
        rows = zz.shape[0]
        return [np.asarray(v) for v in _tune._evaluate(
            zz, sway=np.repeat(sway, rows, 0), t0=np.repeat(t0, rows), **consts, **static)]

    fwd = forward(z)
    rev = reverse(np.repeat(z, 2, 0))
    c, jac = fwd[2][0], fwd[3][0]
    assert np.all(np.isfinite(c)) and np.all(np.isfinite(jac))
    np.testing.assert_allclose(rev[3][1], jac, rtol=1e-9, atol=1e-9 * np.abs(jac).max())
    np.testing.assert_allclose(rev[2][1], c, rtol=1e-12)
    eps = 1e-5
    steps = np.eye(z.shape[1]) * eps
    numeric = ((reverse(z + steps)[2] - reverse(z - steps)[2]) / (2 * eps)).T
    np.testing.assert_allclose(jac, numeric, rtol=1e-4, atol=1e-6 * np.abs(jac).max())


def test_tunes_past_other_obstacles_share_the_moments_program(tank, paper, monkeypatch):
    """A single start's two programs: the moments' (with their tangents) does not see the
    obstacles, so a tune past other obstacles of the same plan shape reuses it and
    compiles only the estimator's; its result is bit for bit that of a tune that
    compiled both afresh. The estimator's program goes without LLVM optimisation only
    where it is small (edges times instants)."""
    from uncertainty_jax import _tune

    monkeypatch.setattr(_tune, "_TANGENTS", {})
    monkeypatch.setattr(_tune, "_SINGLE_START", {})
    box = uj.Polygon([[3.6, 0.9], [4.2, 0.9], [4.2, 1.5], [3.6, 1.5]])
    uj.tune_plan(tank, paper, [WALL], GOAL, 0.2, 0.95, steps=2)
    shared, info = uj.tune_plan(tank, paper, [box], GOAL, 0.2, 0.95, steps=2)
    assert len(_tune._TANGENTS) == 1 and len(_tune._SINGLE_START) == 2
    _tune._TANGENTS.clear()
    _tune._SINGLE_START.clear()
    fresh, again = uj.tune_plan(tank, paper, [box], GOAL, 0.2, 0.95, steps=2)
    np.testing.assert_array_equal(np.asarray(fresh.velocities), np.asarray(shared.velocities))
    np.testing.assert_array_equal(np.asarray(fresh.durations), np.asarray(shared.durations))
    assert again["p_pass"] == info["p_pass"] and np.isfinite(info["p_pass"])
    assert _tune._edge_instants([WALL], 151) == 151
    assert _tune._edge_instants([box, uj.Circle([0.0, 0.0], 1.0)], 10) == (4 + 32) * 10
    assert _tune._edge_instants([box, WALL], 151) <= _tune.QUICK_FINISH_WORK
    assert _tune._edge_instants([uj.Circle([0.0, 0.0], 1.0)], 151) > _tune.QUICK_FINISH_WORK


def test_on_a_cpu_a_batchs_rows_are_the_single_tunes(tank, paper):
    """On a CPU every start of a small batch goes alone through the single start's
    programs (``_tune.rows_batched``): each result is exactly that of :func:`tune_plan`
    from it."""
    import jax

    from uncertainty_jax import _tune

    if jax.default_backend() != "cpu":
        pytest.skip("the rows alone are a CPU's way")
    assert not _tune.rows_batched(2) and _tune.rows_batched(_tune.WORKERS * _tune.MAX_ROWS)
    vel, dur = np.asarray(paper.velocities), np.asarray(paper.durations)
    starts = uj.Plan(np.stack([vel, vel * np.array([1.1, 1.0, 0.9])]), np.stack([dur, dur * 0.8]))
    tuned, info = uj.tune_plans(tank, starts, [WALL], GOAL, 0.2, 0.95, steps=3)
    for b in range(2):
        one, one_info = uj.tune_plan(tank, uj.Plan(starts.velocities[b], starts.durations[b]),
                                     [WALL], GOAL, 0.2, 0.95, steps=3)
        np.testing.assert_array_equal(np.asarray(tuned.velocities[b]),
                                      np.asarray(one.velocities))
        np.testing.assert_array_equal(np.asarray(tuned.durations[b]), np.asarray(one.durations))
        assert info["iterations"][b] == one_info["iterations"]
        assert info["p_pass"][b] == one_info["p_pass"]


@pytest.mark.slow
@pytest.mark.parametrize("batched", [False, True], ids=["rows alone", "batched rows"])
def test_many_starts_in_one_call_and_an_infeasible_goal(tank, paper, batched, monkeypatch):
    """Both ways of answering a round: the rows alone through the single start's programs
    (a CPU's), and the batched program (an accelerator's, forced here)."""
    from uncertainty_jax import _tune

    monkeypatch.setattr(_tune, "rows_batched", lambda count: batched)
    vel = np.asarray(paper.velocities)
    starts = uj.Plan(np.stack([vel, vel * np.array([1.1, 1.0, 0.9])]),
                     np.stack([np.asarray(paper.durations), np.asarray(paper.durations) * 0.8]))
    tuned, info = uj.tune_plans(tank, starts, [WALL], GOAL, 0.2, 0.95)
    assert tuned.batch_shape == (2,) and info["objective"].shape == (2,)
    assert len(info["history"]) == 2 and info["best"] in (0, 1)
    best = info["best"]
    assert info["feasible"][best]
    assert info["objective"][best] == min(o for o, f in zip(info["objective"],
                                                            info["feasible"]) if f)
    # The lockstep batch against a plain loop of single tunes from the same starts. The
    # batched program's rows agree with the single one's to rounding, not bit for bit, and
    # SLSQP amplifies rounding along the optimum's flat directions (the durations of
    # equally short plans differ), so the comparison is of the optimal times.
    for b in range(2):
        one, one_info = uj.tune_plan(tank, uj.Plan(starts.velocities[b], starts.durations[b]),
                                     [WALL], GOAL, 0.2, 0.95)
        assert one_info["converged"] and info["converged"][b]
        assert info["objective"][b] == pytest.approx(one_info["objective"], rel=1e-6)
        assert float(tuned.total_duration[b]) == pytest.approx(info["objective"][b])
        if not batched:  # the same programs as the single tune's: the same plan, exactly
            np.testing.assert_array_equal(np.asarray(tuned.durations[b]),
                                          np.asarray(one.durations))
    # 45 m away at most 0.5 m/s for 3 x 30 s: unreachable. The least-violating plan comes
    # back, flagged, finite, within its bounds; nothing raises.
    far, far_info = uj.tune_plan(tank, paper, [WALL], [60.0, 0.0], 0.2, 0.95, steps=40)
    assert not far_info["feasible"] and not far_info["converged"]
    assert far_info["violation"] > 0 and np.isfinite(far_info["objective"])
    assert np.all(np.isfinite(np.asarray(far.durations)))
    assert np.all(np.asarray(far.velocities)[:, 0] <= 0.5 + 1e-12)


@pytest.mark.slow
def test_many_starts_in_float32(tank, paper):
    """The lockstep batch in float32: every row finite, the best feasible when re-checked
    in float64 with the public functions, and its time that of the float64 optimum."""
    import jax
    import jax.numpy as jnp
    f32 = lambda x: jax.tree.map(lambda y: jnp.asarray(y, jnp.float32), x)  # noqa: E731
    vel, dur = np.asarray(paper.velocities), np.asarray(paper.durations)
    starts = uj.Plan(np.stack([vel, vel * np.array([1.1, 1.0, 0.9])]), np.stack([dur, dur * 0.8]))
    tuned, info = uj.tune_plans(f32(tank), f32(starts), [WALL], GOAL, 0.2, 0.95)
    assert tuned.velocities.dtype == jnp.float32 and tuned.durations.dtype == jnp.float32
    assert np.all(np.isfinite(np.asarray(tuned.velocities)))
    assert np.all(np.isfinite(np.asarray(info["objective"])))
    best = info["best"]
    assert info["feasible"][best]
    plan = uj.Plan(np.asarray(tuned.velocities[best], np.float64),
                   np.asarray(tuned.durations[best], np.float64))
    assert float(uj.pass_probability(tank, plan, [WALL])) >= 0.95 - 2e-3
    assert np.linalg.norm(_end(tank, plan)[:2] - GOAL) <= 0.2 * (1 + 2e-3)
    one, one_info = uj.tune_plan(tank, uj.Plan(starts.velocities[best], starts.durations[best]),
                                 [WALL], GOAL, 0.2, 0.95)
    assert one_info["converged"]
    assert info["objective"][best] == pytest.approx(one_info["objective"], rel=5e-3)


def test_bad_input(tank, paper):
    with pytest.raises(ValueError, match="min_pass"):
        uj.tune_plan(tank, paper, [WALL], [1.0, 4.0], 0.2, 1.0)
    with pytest.raises(ValueError, match="min_pass"):
        uj.tune_plan(tank, paper, [WALL], [1.0, 4.0], 0.2, 0.0)
    with pytest.raises(ValueError, match="goal must have shape"):
        uj.tune_plan(tank, paper, [WALL], [1.0, 4.0, 0.0], 0.2, 0.9)
    with pytest.raises(ValueError, match="goal_tolerance"):
        uj.tune_plan(tank, paper, [WALL], [1.0, 4.0], -1.0, 0.9)
    with pytest.raises(ValueError, match="speed_bounds must be"):
        uj.tune_plan(tank, paper, [WALL], [1.0, 4.0], 0.2, 0.9, speed_bounds=())
    with pytest.raises(ValueError, match="yaw_rate_bounds must be"):
        uj.tune_plan(tank, paper, [WALL], [1.0, 4.0], 0.2, 0.9, yaw_rate_bounds=(0.3, 0.3))
    with pytest.raises(ValueError, match="duration_bounds must be positive"):
        uj.tune_plan(tank, paper, [WALL], [1.0, 4.0], 0.2, 0.9, duration_bounds=(0.0, 5.0))
    with pytest.raises(ValueError, match="heading_tolerance"):
        uj.tune_plan(tank, paper, [WALL], [1.0, 4.0], 0.2, 0.9, goal_heading=1.0,
                     heading_tolerance=0.0)
    with pytest.raises(ValueError, match="steps"):
        uj.tune_plan(tank, paper, [WALL], [1.0, 4.0], 0.2, 0.9, steps=0)
    with pytest.raises(TypeError, match="plans must be"):
        uj.tune_plans(tank, paper, [WALL], [1.0, 4.0], 0.2, 0.9)
    with pytest.raises(TypeError, match="prune must be"):
        uj.tune_plans(tank, uj.Plan(paper.velocities[None], paper.durations[None]), [WALL],
                      [1.0, 4.0], 0.2, 0.9, prune="yes")
    with pytest.raises(TypeError, match="plan must be one"):
        uj.tune_plan(tank, uj.Plan(paper.velocities[None], paper.durations[None]), [WALL],
                     [1.0, 4.0], 0.2, 0.9)


def test_kkt_residual_over_the_gradients_near_a_kink():
    """minimise −z₁ subject to |z₀ − ½| + z₁ − ½ <= 0 (a kink at the optimum (½, ½)):
    no single gradient of the constraint balances the objective's there, the two sides'
    gradients do (the ε-subdifferential's); a point that is not stationary stays so
    whatever gradients are offered."""
    from uncertainty_jax._tune import KKT_TOLERANCE, _kkt_residual

    def evaluate(z):
        c = abs(z[0] - 0.5) + z[1] - 0.5
        jac = np.array([[1.0 if z[0] >= 0.5 else -1.0, 1.0]])
        return -z[1], np.array([0.0, -1.0]), np.array([c]), jac, 0.0, np.zeros(3)

    opt = np.array([0.5, 0.5])
    left = np.array([[-1.0, 1.0]])  # the gradient just left of the kink
    assert _kkt_residual(evaluate, opt) == pytest.approx(0.5)
    assert _kkt_residual(evaluate, opt, [left]) < 1e-12 < KKT_TOLERANCE
    # On the constraint off the kink, its one gradient there does not balance (the
    # tuner offers only gradients within KKT_RADIUS, none from across a kink here).
    edge = np.array([0.7, 0.3])
    assert _kkt_residual(evaluate, edge) == pytest.approx(0.5)
    # Inactive constraint: the objective's gradient alone, whatever is offered.
    inside = np.array([0.5, 0.4])
    assert _kkt_residual(evaluate, inside, [left]) == pytest.approx(0.6)


def _bowl(z):
    """minimise z₂ subject to (z₀ − ½)² + (z₁ − ½)² + 0.3 − z₂ <= 0 (optimum (½, ½, 0.3)),
    as ``_solve``'s ``evaluate``; P_pass ≈ 1 and the end on the goal, so that every
    iterate is judged feasible by those and the constraint is SLSQP's."""
    c = (z[0] - 0.5) ** 2 + (z[1] - 0.5) ** 2 + 0.3 - z[2]
    jac = np.array([[2 * (z[0] - 0.5), 2 * (z[1] - 0.5), -1.0]])
    return z[2], np.array([0.0, 0.0, 1.0]), np.array([c]), jac, -50.0, np.zeros(3)


def _wavy_bowl(z):
    """:func:`_bowl` with a ripple on its constraint: SLSQP needs 15 iterations to meet
    its own test from (0.05, 0.95, 1)."""
    f, g, c, jac, lf, end = _bowl(z)
    s0, s1, c0, c1 = np.sin(6 * z[0]), np.sin(6 * z[1]), np.cos(6 * z[0]), np.cos(6 * z[1])
    return f, g, c + 0.05 * s0 * s1, jac + np.array([[0.3 * c0 * s1, 0.3 * s0 * c1, 0.0]]), \
        lf, end


def _solve_bowl(evaluate=_bowl, z0=(0.2, 0.8, 0.9), steps=100):
    from scipy.optimize import minimize

    from uncertainty_jax._tune import _solve
    return _solve(minimize, evaluate, np.array(z0), steps, np.zeros(3), np.ones(3),
                  np.zeros(1), np.zeros(2), 1.0, 0.5, None, None)


def test_solve_ends_at_the_first_iterate_within_the_kkt_tolerance():
    """The tune ends at a feasible iterate whose KKT residual is within KKT_TOLERANCE:
    there it is at the analytic optimum, in fewer iterations than SLSQP needs to meet
    its own test (run alone on the same functions, the reference)."""
    from scipy.optimize import minimize

    from uncertainty_jax._tune import KKT_TOLERANCE, OBJECTIVE_SCALE

    out = _solve_bowl()
    assert out["message"].startswith("converged") and out["converged"]
    assert out["kkt_residual"] <= KKT_TOLERANCE
    np.testing.assert_allclose(out["durations"], [0.3], atol=1e-4)
    np.testing.assert_allclose(out["velocities"][0, [0, 2]], [0.5, 0.5], atol=1e-3)
    alone = minimize(lambda z: OBJECTIVE_SCALE * _bowl(z)[0], np.array([0.2, 0.8, 0.9]),
                     jac=lambda z: OBJECTIVE_SCALE * _bowl(z)[1], method="SLSQP",
                     bounds=[(0, 1)] * 3, options={"ftol": 1e-10 * OBJECTIVE_SCALE},
                     constraints=[{"type": "ineq", "fun": lambda z: -_bowl(z)[2],
                                   "jac": lambda z: -_bowl(z)[3]}])
    assert alone.success and out["iterations"] <= alone.nit
    np.testing.assert_allclose(alone.x, [0.5, 0.5, 0.3], atol=1e-6)


def test_solve_ends_after_acceptable_iterates_and_says_not_converged(monkeypatch):
    """Where the KKT residual stays above KKT_TOLERANCE but within ACCEPTABLE_KKT (as
    SLSQP's line search stalls at a kink), the tune ends after ACCEPTABLE_ITERATIONS
    successive feasible iterates, with that message, and is not reported converged."""
    from uncertainty_jax import _tune

    stalled = 0.5 * (_tune.KKT_TOLERANCE + _tune.ACCEPTABLE_KKT)
    monkeypatch.setattr(_tune, "_kkt_residual", lambda *a, **k: stalled)
    out = _solve_bowl(_wavy_bowl, (0.05, 0.95, 1.0))
    assert out["message"].startswith("acceptable")
    assert out["iterations"] == _tune.ACCEPTABLE_ITERATIONS
    assert out["feasible"] and not out["converged"] and out["kkt_residual"] == stalled
    # A residual above the acceptable level never ends it early: SLSQP's own test does.
    monkeypatch.setattr(_tune, "_kkt_residual", lambda *a, **k: 2 * _tune.ACCEPTABLE_KKT)
    out = _solve_bowl(_wavy_bowl, (0.05, 0.95, 1.0))
    assert not out["message"].startswith(("acceptable", "converged"))
    assert out["iterations"] > _tune.ACCEPTABLE_ITERATIONS


class _Recorder:
    """A fake batched program: answers every row with ``(2 z, Σ z)`` and records the
    starts and points of each batched call."""

    def __init__(self, fail_on_call=None):
        self.calls, self.fail_on_call = [], fail_on_call

    def __call__(self, z, starts):
        self.calls.append((np.array(starts), np.array(z)))
        if self.fail_on_call == len(self.calls):
            raise FloatingPointError("program failed")
        return 2.0 * z, z.sum(-1)


def test_lockstep_batches_the_starts_requests():
    from uncertainty_jax._tune import _Lockstep

    count = 5
    program = _Recorder()

    def solve(b, evaluate):
        # Start b asks for b + 1 points, each twice (the second from the cache).
        out = []
        for k in range(b + 1):
            z = np.array([b, k], float)
            out.append(evaluate(z))
            assert evaluate(z) is out[-1]
        return out

    results = _Lockstep(program, count, _NoBar()).run(solve)
    for b, answers in enumerate(results):
        for k, (twice, total) in enumerate(answers):
            np.testing.assert_array_equal(twice, [2 * b, 2 * k])
            assert total == b + k
    # One batched call per round: as many as the longest start's requests, each with
    # the newest point of every start still running, in the order of the starts.
    assert len(program.calls) == count
    for k, (starts, z) in enumerate(program.calls):
        np.testing.assert_array_equal(starts, np.arange(k, count))
        np.testing.assert_array_equal(z, [[b, k] for b in range(k, count)])


def test_lockstep_sends_the_stragglers_row_by_row():
    from uncertainty_jax._tune import _Lockstep

    count = 4
    batch, single = _Recorder(), []

    def one(z, b):
        single.append((b, np.array(z)))
        return 2.0 * z, z.sum(-1)

    def solve(b, evaluate):
        # Start b asks for 3 + 4 b points: the last ones run alone.
        return [evaluate(np.array([b, k], float)) for k in range(3 + 4 * b)]

    results = _Lockstep(batch, count, _NoBar(), one, tail=1).run(solve)
    for b, answers in enumerate(results):
        for k, (twice, total) in enumerate(answers):
            np.testing.assert_array_equal(twice, [2 * b, 2 * k])
            assert total == b + k
    # Batched while two or more starts ask, then only the last start, row by row.
    assert len(batch.calls) == 11 and len(single) == 4
    assert all(b == 3 and z.shape == (1, 2) for b, z in single)


def test_lockstep_maps_the_stragglers_over_a_thread_pool():
    from concurrent.futures import ThreadPoolExecutor

    from uncertainty_jax._tune import _Lockstep

    count, mapped, threads = 4, [], set()

    def one(z, b):
        threads.add(threading.current_thread().name)
        return 2.0 * z, z.sum(-1)

    def solve(b, evaluate):
        return [evaluate(np.array([b, k], float)) for k in range(3 + 2 * (b >= 2) * 4)]

    with ThreadPoolExecutor(2, thread_name_prefix="pool") as pool:
        def map_fn(fn, items):
            items = list(items)
            mapped.append(len(items))
            return pool.map(fn, items)

        results = _Lockstep(_Recorder(), count, _NoBar(), one, tail=2,
                            map_fn=map_fn).run(solve)
    for b, answers in enumerate(results):
        for k, (twice, total) in enumerate(answers):
            np.testing.assert_array_equal(twice, [2 * b, 2 * k])
            assert total == b + k
    # Starts 2 and 3 outlive the others by 8 requests: 8 rounds of 2 rows, each mapped.
    assert mapped == [2] * 8
    assert threads and all(name.startswith("pool") for name in threads)

def test_lockstep_prunes_to_the_best_scores():
    """Successive halving: after the rounds of the schedule only the starts of least
    score go on; the others' next request raises _Pruned in their thread (once), and
    the batched calls carry only the starts kept."""
    from uncertainty_jax._tune import _Lockstep, _Pruned

    count = 6
    program = _Recorder()
    # Start b's k-th answer scores |b − 2| + 10/(k + 1): start 2 best, then 1 and 3, ...
    asked = [0] * count

    def score(answer, b):
        return abs(b - 2) + 10.0 / asked[b]

    def solve(b, evaluate):
        try:
            for k in range(12):
                asked[b] = k + 1
                evaluate(np.array([b, k], float))
        except _Pruned:
            return ("pruned", asked[b])
        return ("done", asked[b])

    lockstep = _Lockstep(program, count, _NoBar(), prune=[(2, 3), (4, 1)], score=score)
    results = lockstep.run(solve)
    # After round 2: 2, then 1 and 3 (a tie, broken by the index); after round 4: 2.
    assert results[2] == ("done", 12)
    assert results[1] == ("pruned", 5) and results[3] == ("pruned", 5)
    for b in (0, 4, 5):
        assert results[b] == ("pruned", 3)
    assert lockstep.pruned_at == {0: 2, 4: 2, 5: 2, 1: 4, 3: 4}
    assert [list(s) for s, _ in program.calls[:2]] == [list(range(count))] * 2
    assert [list(s) for s, _ in program.calls[2:4]] == [[1, 2, 3]] * 2
    assert all(list(s) == [2] for s, _ in program.calls[4:]) and len(program.calls) == 12


@pytest.mark.parametrize("where", ["start", "program"])
def test_lockstep_stops_every_start_on_an_error(where):
    from uncertainty_jax._tune import _Lockstep

    program = _Recorder(fail_on_call=3 if where == "program" else None)

    def solve(b, evaluate):
        for k in range(10):
            if where == "start" and b == 1 and k == 2:
                raise ArithmeticError("start failed")
            evaluate(np.array([b, k], float))
        return b

    error = ArithmeticError if where == "start" else FloatingPointError
    with pytest.raises(error, match="failed"):
        _Lockstep(program, 4, _NoBar()).run(solve)
    assert len(program.calls) <= 3  # nobody went on after the error
