"""Obstacles and pass probability, against Monte Carlo of the linearised model (numpy,
tests/_reference.py) and of the nonlinear plant."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import uncertainty_jax as uj
from _reference import linear_pass_mc
from uncertainty_jax._obstacles import polyline_hits

WALL = ("segment", [4.48, 0.0], [4.48, 2.5])  # beyond the turn of plan (48)
SQUARE = ("polygon", [[4.5, 0.6], [4.9, 0.6], [4.9, 1.6], [4.5, 1.6]])
TIP = ("segment", [3.3, -1.0], [3.3, -0.2])  # the path sweeps past its upper end


def lib(ob):
    return uj.Segment(ob[1], ob[2]) if ob[0] == "segment" else uj.Polygon(ob[1])


# -- geometry ------------------------------------------------------------------------

def test_obstacles_refuse_bad_input():
    with pytest.raises(ValueError, match="at least 3 vertices"):
        uj.Polygon([[0, 0], [1, 0]])
    with pytest.raises(ValueError, match="distinct ends"):
        uj.Segment([1.0, 2.0], [1.0, 2.0])
    with pytest.raises(ValueError, match="NaN"):
        uj.Segment([np.nan, 0.0], [1.0, 0.0])
    with pytest.raises(ValueError, match="NaN"):
        uj.Polygon([[0, 0], [1, np.nan], [0, 1]])
    with pytest.raises(ValueError, match="non-zero area"):
        uj.Polygon([[0, 0], [1, 1], [2, 2]])  # degenerate: collinear
    with pytest.raises(ValueError, match="convex"):
        uj.Polygon([[0, 0], [2, 0], [0.5, 0.5], [0, 2]])
    with pytest.raises(ValueError, match=r"start must have shape \(2\)"):
        uj.Segment([0.0, 0.0, 0.0], [1.0, 0.0])
    with pytest.raises(TypeError, match="obstacles"):
        uj.pass_probability(uj.towing_tank(), uj.paper_plan(), [])
    with pytest.raises(TypeError, match=r"obstacles\[1\]"):
        uj.pass_probability(uj.towing_tank(), uj.paper_plan(), [lib(WALL), "wall"])


def test_polygon_orientation_is_normalised():
    ccw = uj.Polygon(SQUARE[1])
    cw = uj.Polygon(SQUARE[1][::-1])
    area = lambda v: 0.5 * np.sum(v[:, 0] * np.roll(v[:, 1], -1)  # noqa: E731
                                  - np.roll(v[:, 0], -1) * v[:, 1])
    assert area(np.asarray(cw.vertices)) > 0
    veh, plan = uj.towing_tank(), uj.paper_plan()
    np.testing.assert_allclose(uj.pass_probability(veh, plan, [cw]),
                               uj.pass_probability(veh, plan, [ccw]), rtol=1e-12)


def test_polyline_hits_edge_cases():
    wall = uj.Segment([1.0, 0.0], [1.0, 2.0])
    # Tangent: the path touches the segment's end point, and runs along the segment.
    touch_end = jnp.array([[0.0, 2.0], [1.0, 2.0], [2.0, 3.0]])
    along = jnp.array([[1.0, -1.0], [1.0, 0.5], [1.0, 3.0]])
    miss = jnp.array([[0.0, 2.1], [2.0, 2.1]])
    cross = jnp.array([[0.0, 1.0], [2.0, 1.0]])
    assert bool(polyline_hits(touch_end, [wall]))
    assert bool(polyline_hits(along, [wall]))
    assert not bool(polyline_hits(miss, [wall]))
    assert bool(polyline_hits(cross, [wall]))
    square = uj.Polygon([[0, 0], [1, 0], [1, 1], [0, 1]])
    inside = jnp.array([[0.5, 0.5], [0.6, 0.6]])  # never crosses an edge
    assert bool(polyline_hits(inside, [square]))
    assert not bool(polyline_hits(jnp.array([[2.0, 2.0], [3.0, 2.0]]), [square]))



@pytest.mark.parametrize("dtype", [jnp.float64, jnp.float32])
def test_ndtri_derivative_rule(dtype):
    # Its own JVP rule (1/φ(Φ⁻¹(p)), 0 where clipped) against scipy's ndtri and central
    # differences of it, from the far lower tail to the upper one.
    from scipy.special import ndtri
    from uncertainty_jax._special import ndtri_clipped

    info = jnp.finfo(dtype)
    p = np.array([1e-300, 1e-30, 1e-8, 0.01, 0.3, 0.5, 0.9, 0.999] if dtype == jnp.float64
                 else [1e-30, 1e-6, 0.01, 0.3, 0.5, 0.9, 0.999])
    z, dz = jax.vmap(jax.value_and_grad(ndtri_clipped))(jnp.asarray(p, dtype))
    rtol = 1e-12 if dtype == jnp.float64 else 2e-5
    np.testing.assert_allclose(np.asarray(z, np.float64), ndtri(p), rtol=rtol)
    step = 1e-6 * np.minimum(p, 1 - p)
    fd = (ndtri(p + step) - ndtri(p - step)) / (2 * step)
    np.testing.assert_allclose(np.asarray(dz, np.float64), fd, rtol=1e-6 if rtol < 1e-9
                               else 1e-3)
    # Clipped at both ends: finite values, zero derivative.
    edge = jnp.asarray([0.0, 1.0, -0.5], dtype)
    z, dz = jax.vmap(jax.value_and_grad(ndtri_clipped))(edge)
    assert np.all(np.isfinite(np.asarray(z))) and np.all(np.asarray(dz) == 0.0)
    np.testing.assert_allclose(float(z[0]), ndtri(float(info.tiny)), rtol=rtol)

# -- against Monte Carlo of the linearised model ---------------------------------------

@pytest.mark.slow
@pytest.mark.parametrize("obstacle", [WALL, SQUARE, TIP], ids=["wall", "square", "tip"])
def test_rice_matches_linear_model_monte_carlo(tank, paper, obstacle):
    frac, se = linear_pass_mc(tank, paper.velocities, paper.durations, [obstacle],
                              20000, 0.02, seed=7)
    # The linearised model is these estimators' exact target: the paper's linearisation.
    est = {e: float(uj.pass_probability(tank, paper, [lib(obstacle)], estimator=e,
                                        linearization="reference"))
           for e in ("rice", "poisson", "marginal", "union")}
    assert 0.8 < frac < 0.97  # the scenario is informative
    assert abs(est["rice"] - frac) < 0.01 + 4 * se, (est, frac, se)
    assert abs(est["poisson"] - frac) < 0.02 + 4 * se
    # Boole's inequality over the grid is far below; the worst instant is above.
    assert est["union"] < frac - 0.1
    if obstacle[0] == "polygon":  # for a polygon the worst instant is an upper bound
        assert est["marginal"] > frac - 4 * se


@pytest.mark.slow
def test_start_inside_a_polygon_has_zero_pass_probability(tank, paper):
    start = uj.Polygon([[-1.0, -0.5], [1.0, -0.5], [1.0, 0.5], [-1.0, 0.5]])
    for est in ("rice", "poisson", "marginal", "union"):
        assert float(uj.pass_probability(tank, paper, [start], estimator=est)) == 0.0


# Obstacles near plan (48), none of them met by the mean path, so that no worst-instant
# cap binds: walls beyond the turn and beyond the last leg, a triangle inside the turn,
# a disc (a 32-gon) and a box beside the first leg.
SPREAD = [uj.Segment([4.48, 0.0], [4.48, 2.5]),
          uj.Polygon([[3.55, 0.9], [4.12, 1.2], [3.55, 1.5]]),
          uj.Segment([0.0, 4.4], [2.5, 4.4]), uj.Circle([1.0, 3.0], 0.3),
          uj.Polygon([[1.0, -0.45], [1.6, -0.45], [1.6, -0.25], [1.0, -0.25]])]


def test_obstacle_lists_combine_as_their_members(tank, paper):
    # The estimators treat the walls and the regions of a list together (stacked, one
    # program for all); against each obstacle alone: Rice's P_pass is the product of the
    # members' (obstacles are taken as independent), in any order, and the union bound's
    # failure is the sum of the members'.
    mom = uj.propagate(tank, paper, np.linspace(0.0, float(paper.total_duration), 101),
                       linearization="mean")  # the estimators' default linearisation
    single = [float(uj.pass_probability_from_moments(mom, paper, [ob])) for ob in SPREAD]
    assert all(0.9 < x < 1.0 for x in single[:2])
    for obs in (SPREAD, SPREAD[::-1]):
        np.testing.assert_allclose(float(uj.pass_probability_from_moments(mom, paper, obs)),
                                   np.prod(single), rtol=1e-13)
    # Other obstacles of the same kinds and shapes reuse the compiled program.
    from uncertainty_jax._risk import _risk_one_jit

    programs = _risk_one_jit._cache_size()
    moved = jax.tree.map(lambda x: x + 0.05, SPREAD)
    assert float(uj.pass_probability_from_moments(mom, paper, moved)) != np.prod(single)
    assert _risk_one_jit._cache_size() == programs
    regions = [ob for ob in SPREAD if ob.closed]
    fail = [1.0 - float(uj.pass_probability_from_moments(mom, paper, [ob], estimator="union"))
            for ob in regions]
    assert min(fail) > 1e-8
    np.testing.assert_allclose(
        1.0 - float(uj.pass_probability_from_moments(mom, paper, regions, estimator="union")),
        sum(fail), rtol=1e-12)


@pytest.mark.slow
def test_obstacle_list_gradients_are_their_members(tank, paper):
    # log P_pass of a list is the sum of its members' (above), so its gradient with
    # respect to each obstacle's parameters is that obstacle's alone: on a grid that
    # does not depend on the obstacles (adaptive nodes gather by all of them).
    def log_pass(obs):
        return jnp.log(uj.pass_probability(tank, paper, obs, num_times=101,
                                           placement="uniform"))

    whole = jax.grad(log_pass)(SPREAD)
    for i, ob in enumerate(SPREAD):
        alone = jax.grad(log_pass)([ob])[0]
        for a, b in zip(jax.tree.leaves(whole[i]), jax.tree.leaves(alone)):
            np.testing.assert_allclose(a, b, rtol=1e-9, atol=1e-12)


def test_wall_tangent_to_the_mean_path(tank, paper):
    # The mean path reaches x ≈ 4.367 in the turn; a wall there is grazed by half the
    # paths at that instant and by more over the whole encounter.
    wall = ("segment", [4.367, 0.0], [4.367, 2.5])
    frac, se = linear_pass_mc(tank, paper.velocities, paper.durations, [wall], 10000,
                              0.02, seed=3)
    p = float(uj.pass_probability(tank, paper, [lib(wall)], linearization="reference"))
    assert 0.0 < p < 0.5 and 0.0 < frac < 0.5
    assert abs(p - frac) < 0.03 + 4 * se


@pytest.mark.slow
def test_grid_convergence(tank, paper):
    fine = float(uj.pass_probability(tank, paper, [lib(TIP)], num_times=1201,
                                     placement="uniform"))
    coarse = uj.pass_probability(tank, paper, [lib(TIP)], num_times=301, placement="uniform")
    assert abs(float(coarse) - fine) < 2e-3
    # The default: 81 nodes placed by the encounter among 101 knots, as close.
    assert abs(float(uj.pass_probability(tank, paper, [lib(TIP)])) - fine) < 2e-3


def test_knot_interpolation_follows_the_fine_grid_and_stays_positive(tank, paper):
    """The position process interpolated between the 101 knots (``_nodes.interpolate``)
    against the moments stepped on a fine even grid at the same times."""
    from uncertainty_jax import _nodes, _risk

    vel, dur = jnp.asarray(paper.velocities), jnp.asarray(paper.durations)
    zero, zeros = jnp.zeros(6), jnp.zeros((6, 6))
    (knots, m_k, p_k, a_k, k_k), ok = jax.jit(_risk._knot_process, static_argnums=(5, 6, 7))(
        tank, vel, dur, zero, zeros, (10, 6), 101, "mean")
    (m_f, p_f, _, k_f), ok_f = jax.jit(_risk.grid_process, static_argnums=(5, 6, 7))(
        tank, vel, dur, zero, zeros, (10, 4), 1201, "mean")
    assert int(ok) == int(ok_f) == 0
    times = jnp.linspace(0.0, float(jnp.sum(dur)), 1201)
    m_i, p_i = jax.jit(_nodes.interpolate)(knots, m_k, p_k, a_k, times)
    # Within a millimetre (the spread is 5-10 cm): mostly the coarser steps' own error.
    assert float(jnp.max(jnp.abs(m_i[:, :2] - m_f[:, :2]))) < 1e-3
    # The velocity's mean within 0.5 mm/s, through the controller's transients after the
    # maneuver ends (Hermite, with the drift's slope).
    assert float(jnp.max(jnp.abs(m_i[:, 2:] - m_f[:, 2:]))) < 5e-4
    sd_i = np.sqrt(np.diagonal(np.asarray(p_i), axis1=1, axis2=2))
    sd_f = np.sqrt(np.diagonal(np.asarray(p_f), axis1=1, axis2=2))
    late = np.asarray(times) > 2.0  # past the start, where the spread grows from zero
    np.testing.assert_allclose(sd_i[late, :2], sd_f[late, :2], rtol=5e-3)
    np.testing.assert_allclose(sd_i[late, 2:], sd_f[late, 2:], rtol=2e-2)
    # Positive semi-definite everywhere, the start included (an entrywise interpolation
    # of the covariance is not).
    eig = np.linalg.eigvalsh(np.asarray(p_i))
    assert np.all(eig[:, 0] >= -1e-12 * eig[:, -1])
    # The third cumulants, in units of the standard deviations (the largest 0.37 here).
    k_i = np.asarray(_nodes.interpolate_cumulants(knots, p_k, k_k, p_i, times))
    def skew(k, sd):
        return k / (sd[:, :, None, None] * sd[:, None, :, None] * sd[:, None, None, :])
    err = np.abs(skew(k_i, sd_i) - skew(np.asarray(k_f), sd_f))[late]
    assert np.max(err) < 0.03


def test_nodes_gather_where_the_mean_path_meets_the_obstacle(tank, paper):
    from uncertainty_jax import _nodes, _risk
    from uncertainty_jax._estimators import group_obstacles
    from uncertainty_jax._obstacles import cast_obstacles

    vel, dur = jnp.asarray(paper.velocities), jnp.asarray(paper.durations)
    (knots, m_k, p_k, a_k, *_), _ = jax.jit(_risk._knot_process, static_argnums=(5, 6, 7))(
        tank, vel, dur, jnp.zeros(6), jnp.zeros((6, 6)), (10, 6), 101, "mean")
    total = float(jnp.sum(dur))
    for ob, window in ((WALL, (15.0, 20.0)), (TIP, (4.0, 14.0))):
        groups = group_obstacles(cast_obstacles([lib(ob)], jnp.float64))
        t = np.asarray(jax.jit(_nodes.place, static_argnums=5)(knots, m_k, p_k, a_k, groups,
                                                               81))
        assert t[0] == 0.0 and t[-1] == total and np.all(np.diff(t) > 0)
        inside = np.mean((t > window[0]) & (t < window[1]))
        assert inside > 2 * (window[1] - window[0]) / total, (ob, inside)
        # Every part of the plan keeps nodes: the even share (FLOOR).
        assert np.max(np.diff(t)) <= total / (_nodes.FLOOR * 80) + 1e-9
    # The weights are the trapezoid rule's: they integrate 1 and t exactly.
    w = np.asarray(_nodes.trapezoid(jnp.asarray(t)))
    assert np.sum(w) == pytest.approx(total, rel=1e-14)
    assert np.sum(w * t) == pytest.approx(total**2 / 2, rel=1e-14)


@pytest.mark.parametrize("linearization", ["mean",
                                           pytest.param("reference", marks=pytest.mark.slow)])
def test_adaptive_nodes_match_a_fine_even_grid(tank, paper, linearization):
    """On the Table I wall, a square beside it and the swept tip: the default placed nodes
    against 1201 even times (the moments stepped at each), to 2·10⁻³ in P_pass and in
    log(1 − P_pass)'s scale."""
    for obs in ([lib(WALL)], [lib(WALL), lib(SQUARE)], [lib(TIP)]):
        kw = dict(linearization=linearization)
        fine = float(uj.pass_probability(tank, paper, obs, placement="uniform",
                                         num_times=1201, **kw))
        got = float(uj.pass_probability(tank, paper, obs, **kw))
        assert abs(got - fine) < 2e-3, (obs, got, fine)


# -- transforms, batching, dtypes -------------------------------------------------------

@pytest.mark.slow
def test_batched_equals_loop_and_composes_with_jit_and_vmap(tank):
    rng = np.random.default_rng(0)
    vel = np.asarray(uj.paper_plan().velocities) * rng.uniform(0.9, 1.1, (2, 3, 1, 1))
    dur = np.full((2, 3, 3), 10.0)
    plans = uj.Plan(vel, dur)
    obs = [lib(WALL), lib(SQUARE)]
    out = uj.pass_probability(tank, plans, obs)
    assert out.shape == (2, 3)
    loop = np.array([[float(uj.pass_probability(tank, uj.Plan(vel[i, j], dur[i, j]), obs))
                      for j in range(3)] for i in range(2)])
    np.testing.assert_allclose(out, loop, rtol=1e-10)
    jitted = jax.jit(lambda v: uj.pass_probability(tank, uj.Plan(v, dur), obs))(vel)
    np.testing.assert_allclose(jitted, out, rtol=1e-10)
    mapped = jax.vmap(lambda v: uj.pass_probability(tank, uj.Plan(v, dur[0, 0]), obs))(
        vel.reshape(6, 3, 3))
    np.testing.assert_allclose(mapped.reshape(2, 3), out, rtol=1e-10)


@pytest.mark.slow
def test_blocked_forward_pass_equals_single_plans_and_forward_mode_matches_fd(tank, paper):
    # 70 plans: one full block of the forward pass (64) and 6 more, padded to a block.
    rng = np.random.default_rng(3)
    vel = np.asarray(paper.velocities) * rng.uniform(0.95, 1.05, (70, 3, 1))
    dur = np.broadcast_to(np.asarray(paper.durations), (70, 3))
    obs = [lib(WALL), lib(SQUARE)]
    out = uj.pass_probability(tank, uj.Plan(vel, dur), obs)
    single = jax.jit(lambda v, d: uj.pass_probability(tank, uj.Plan(v, d), obs))
    loop = np.array([float(single(vel[i], dur[i])) for i in range(70)])
    np.testing.assert_allclose(out, loop, rtol=1e-10, atol=1e-14)
    # Forward mode (the blocked pass defines its derivative through the plain vmap).
    direction = rng.standard_normal((3, 3)) * np.array([1.0, 0.0, 1.0])
    f = lambda v: uj.pass_probability(tank, uj.Plan(v, paper.durations), obs)  # noqa: E731
    _, tangent = jax.jvp(f, (jnp.asarray(paper.velocities),), (jnp.asarray(direction),))
    h = 1e-5
    v0 = np.asarray(paper.velocities)
    fd = (float(f(v0 + h * direction)) - float(f(v0 - h * direction))) / (2 * h)
    assert abs(float(tangent) - fd) <= 1e-5 * max(1.0, abs(fd))


def test_adaptive_blocks_with_padding_equal_single_plans(paper, monkeypatch):
    # The adaptive pass's nested blocks, shrunk so that 23 plans make 3 process blocks of
    # 2 estimator blocks of 4 (one padded plan per block, the last block 5), with a
    # vehicle batched along the plans: each plan's P_pass is that of its own call.
    from uncertainty_jax import _risk
    monkeypatch.setattr(_risk, "_BLOCK", 4)
    monkeypatch.setattr(_risk, "PROCESS_BLOCK", 8)
    n = 23
    rng = np.random.default_rng(5)
    vel = np.asarray(paper.velocities) * rng.uniform(0.95, 1.05, (n, 3, 1))
    dur = np.asarray(paper.durations) * rng.uniform(0.9, 1.1, (n, 3))
    nodes = rng.standard_normal((n, 3))
    vehicles = jax.vmap(lambda x: uj.towing_tank_estimated(x, 0.1, 1e-3))(nodes)
    assert vehicles.batch_shape == (n,)
    obs = [lib(WALL), lib(SQUARE)]
    out = np.asarray(uj.pass_probability(vehicles, uj.Plan(vel, dur), obs))
    single = jax.jit(lambda x, v, d: uj.pass_probability(
        uj.towing_tank_estimated(x, 0.1, 1e-3), uj.Plan(v, d), obs))
    loop = np.array([float(single(nodes[i], vel[i], dur[i])) for i in range(n)])
    assert np.ptp(out) > 0.5  # a spread of risks, not all near certain
    np.testing.assert_allclose(out, loop, rtol=1e-10, atol=1e-14)


@pytest.mark.slow
def test_float32_agrees_with_float64(tank, paper):
    f32 = lambda x: jax.tree.map(lambda y: jnp.asarray(y, jnp.float32), x)  # noqa: E731
    for ob in (WALL, SQUARE, TIP):
        p64 = uj.pass_probability(tank, paper, [lib(ob)])
        p32 = uj.pass_probability(f32(tank), f32(paper), [f32(lib(ob))])
        assert p32.dtype == jnp.float32
        assert abs(float(p32) - float(p64)) < 1e-4


def _fd(f, x, h=1e-5):
    x = np.asarray(x, float)
    g = np.zeros_like(x)
    for i in np.ndindex(x.shape):
        e = np.zeros_like(x)
        e[i] = h
        g[i] = (float(f(x + e)) - float(f(x - e))) / (2 * h)
    return g


@pytest.mark.slow
def test_gradients_match_finite_differences(tank, paper):
    # Durations off the round numbers: where a risk-grid time falls exactly on a maneuver
    # end, the extended propagation's grid steps split differently on either side, and
    # its derivative is one-sided there (a kink of the discretisation's size).
    paper = uj.Plan(paper.velocities, jnp.asarray([10.02, 9.97, 10.01]))
    obs = [lib(WALL), lib(SQUARE)]
    f_vel = lambda v: uj.pass_probability(tank, uj.Plan(v, paper.durations), obs)  # noqa
    f_dur = lambda d: uj.pass_probability(tank, uj.Plan(paper.velocities, d), obs)  # noqa
    g_vel = np.asarray(jax.grad(f_vel)(paper.velocities))
    g_dur = np.asarray(jax.grad(f_dur)(paper.durations))
    np.testing.assert_allclose(g_vel, _fd(f_vel, paper.velocities), rtol=1e-4, atol=1e-6)
    np.testing.assert_allclose(g_dur, _fd(f_dur, paper.durations), rtol=1e-4, atol=1e-6)
    assert g_vel[1, 0] < 0  # a faster turn swings wider, towards the wall


@pytest.mark.slow
@pytest.mark.parametrize("x, regime", [(3.9, "hit"), (4.48, "mid"), (6.0, "far")])
def test_gradients_are_finite_and_well_signed(tank, paper, x, regime):
    """Moving the wall away raises P_pass (lowers log P_fail) in every regime, even
    where P ≈ 0 (the mean path runs through the wall) or P ≈ 1."""
    def prob(x, **kw):
        return uj.pass_probability(tank, paper, [uj.Segment(jnp.stack([x, 0.0]),
                                                            jnp.stack([x, 2.5]))], **kw)
    x = jnp.asarray(x)
    p = float(prob(x))
    g = float(jax.grad(prob)(x))
    g_log = float(jax.grad(lambda x: prob(x, log_failure=True))(x))
    assert np.isfinite(g) and np.isfinite(g_log)
    assert g_log < 0
    if regime == "hit":
        assert p < 1e-4 and g > 0
    elif regime == "mid":
        assert 0.5 < p < 0.95 and g > 0
    else:
        assert p > 1 - 1e-12 and g >= 0


def test_derivative_far_from_every_edge_is_finite(tank):
    """A plan whose corridor passes ~50σ from the wall (log P_fail ≈ −1400, found by the
    tuning test's reference optimiser): the instants' density is e^{-470} or less
    there, and the derivative of its normalisation (mass² in the quotient rule)
    underflowed to NaN. It is finite, and the log-failure's slope in the last
    maneuver's duration matches central differences."""
    vel = jnp.array([[0.5, 0.0, 0.4], [0.5, 0.0, -1.3e-6], [0.5, 0.0, 3.06e-5]])
    wall = [uj.Segment([4.455, 0.0], [4.455, 2.5])]

    def log_fail(dur):
        return uj.pass_probability(tank, uj.Plan(vel, dur), wall, log_failure=True)

    dur = jnp.array([3.867, 4.557, 0.518])
    assert float(log_fail(dur)) < -1000
    g = np.asarray(jax.grad(log_fail)(dur))
    assert np.all(np.isfinite(g)), g
    step = 1e-5
    fd = (float(log_fail(dur.at[2].add(step))) - float(log_fail(dur.at[2].add(-step)))) / (2 * step)
    assert g[2] == pytest.approx(fd, rel=1e-3)


# -- the nonlinear plant -----------------------------------------------------------------

@pytest.mark.slow
def test_monte_carlo_counting_agrees_where_the_plant_is_near_linear(tank):
    """On a straight plan the mean error is ~0 and the heading error small, so the
    nonlinear plant is close to its linearisation: the fraction of simulated paths that
    touch nothing (shared edge geometry) agrees with the estimate."""
    plan = uj.Plan([[0.3, 0.0, 0.0]], [12.0])
    wall = uj.Segment([1.0, 0.22], [3.5, 0.22])  # alongside, 2σ away
    p = float(uj.pass_probability(tank, plan, [wall]))
    s = uj.simulate(tank, plan, np.linspace(0, 12, 241), jax.random.key(5), 4000, dt=0.02)
    frac = float(s.pass_fraction([wall]))
    se = np.sqrt(frac * (1 - frac) / 4000)
    assert 0.6 < p < 0.98
    assert abs(frac - p) < 0.02 + 4 * se, (frac, p)
    lin, lin_se = linear_pass_mc(tank, plan.velocities, plan.durations,
                                 [("segment", [1.0, 0.22], [3.5, 0.22])], 8000, 0.02, seed=4)
    assert abs(lin - p) < 0.01 + 4 * lin_se, (lin, p)


def test_bad_arguments(tank, paper):
    with pytest.raises(ValueError, match="estimator"):
        uj.pass_probability(tank, paper, [lib(WALL)], estimator="worst")
    with pytest.raises(ValueError, match="num_times"):
        uj.pass_probability(tank, paper, [lib(WALL)], num_times=2)
    with pytest.raises(ValueError, match="placement must be one of"):
        uj.pass_probability(tank, paper, [lib(WALL)], placement="even")
    with pytest.raises(ValueError, match="num_steps must be an int >= 3"):
        uj.pass_probability(tank, paper, [lib(WALL)], num_steps=2)
    with pytest.raises(ValueError, match="num_steps applies to placement='adaptive'"):
        uj.pass_probability(tank, paper, [lib(WALL)], placement="uniform", num_steps=101)
    with pytest.raises(TypeError, match="vehicle"):
        uj.pass_probability(paper, paper, [lib(WALL)])
    with pytest.raises(ValueError, match="positive total duration"):
        uj.pass_probability(tank, uj.Plan(paper.velocities, jnp.zeros(3)), [lib(WALL)])


@pytest.mark.slow
def test_chunked_path_equals_one_call(tank):
    rng = np.random.default_rng(1)
    vel = np.asarray(uj.paper_plan().velocities) * rng.uniform(0.9, 1.1, (2, 9, 1, 1))
    plans = uj.Plan(vel, np.full((2, 9, 3), 10.0))
    obs = [lib(WALL)]
    whole = uj.pass_probability(tank, plans, obs, num_times=51)
    chunked = uj.pass_probability(tank, plans, obs, num_times=51, chunk_size=4,
                                  progress=True)
    assert chunked.shape == (2, 9)
    np.testing.assert_allclose(chunked, whole, rtol=1e-12)
    with pytest.raises(ValueError, match="chunk_size"):
        uj.pass_probability(tank, plans, obs, chunk_size=0)


# -- derivatives by forward mode ----------------------------------------------------------

def test_value_and_gradient_by_forward_mode_against_reverse_mode():
    from uncertainty_jax._forward import value_and_gradient

    def f(a, pair):
        b, c = pair
        return jnp.sum(jnp.sin(a) * b[0]) + jnp.prod(c) + jnp.sum(a.astype(jnp.float32)) ** 2

    args = (jnp.array([0.3, -1.2]), (jnp.array([2.0, 5.0]), jnp.array([1.5, -0.5], jnp.float32)))
    value, grad = value_and_gradient(f, args, (True, False, True))
    g_a, (_, g_c) = jax.grad(f, argnums=(0, 1))(*args)
    assert float(value) == pytest.approx(float(f(*args)), rel=1e-6)
    np.testing.assert_allclose(grad, np.concatenate([g_a, g_c]), rtol=1e-6)
    assert grad.dtype == jnp.float64  # the leaves' common type


def _forward_mode_case(tank, paper, plans=None):
    """A weighted sum of P_pass over ``plans`` perturbed copies of plan (48) (one plan,
    unbatched, by default), differentiable in the plans, the wall's position and the
    initial covariance."""
    rng = np.random.default_rng(5)
    vel = np.asarray(paper.velocities) * rng.uniform(0.97, 1.03, (plans or 1, 3, 1))
    dur = np.asarray([[10.02, 9.97, 10.01], [9.9, 10.05, 10.1]])[:plans or 1]
    weights = np.array([1.0, 0.5])[:plans or 1]
    if plans is None:
        vel, dur, weights = vel[0], dur[0], weights[0]
    cov0 = np.diag([1e-4, 1e-4, 1e-5, 1e-3, 1e-3, 1e-4])

    def total(vel, dur, x, c0):
        wall = uj.Segment(jnp.stack([x, 0.0]), jnp.stack([x, 2.5]))
        p = uj.pass_probability(tank, uj.Plan(vel, dur), [wall, lib(SQUARE)], num_times=61,
                                initial_cov=c0)
        return jnp.sum(p * weights)

    args = (jnp.asarray(vel), jnp.asarray(dur), jnp.asarray(4.48), jnp.asarray(cov0))
    return total, args, rng


def _check_against_central_differences(total, args, rng):
    grads = jax.grad(total, argnums=(0, 1, 2, 3))(*args)
    # Central differences along one random direction in all four inputs at once.
    dirs = [rng.standard_normal(np.shape(a)) for a in args]
    dirs[0][..., 1] = 0.0  # no sway
    dirs[3] = 1e-4 * (dirs[3] + dirs[3].T)
    # The placed instants make P_pass piecewise smooth: its slope jumps where an instant
    # crosses a knot or a pilot point of the density (by 3.5e-4 relative at one, which
    # lies 6e-6 from the two-plan case's point along its direction since the Strang step
    # of 2026-12-18; h = 1e-5 straddled it). This step keeps clear of it.
    h = 1e-6
    plus = total(*(a + h * d for a, d in zip(args, dirs)))
    minus = total(*(a - h * d for a, d in zip(args, dirs)))
    fd = float(plus - minus) / (2 * h)
    along = sum(float(jnp.sum(g * d)) for g, d in zip(grads, dirs))
    assert along == pytest.approx(fd, rel=1e-5, abs=1e-8)
    return grads


def test_pass_probability_derivatives_by_forward_mode(tank, paper):
    """The JVP rule of ``pass_differentiable`` for one plan (its gradient by forward mode
    through the moments and reverse mode through the estimator, then ``∇P · t``) against
    central differences, with the plan, the wall and the initial covariance all
    differentiated; and ``jax.jvp`` through the rule."""
    total, args, rng = _forward_mode_case(tank, paper)
    grads = _check_against_central_differences(total, args, rng)
    _, tangent = jax.jvp(lambda x: total(args[0], args[1], x, args[3]), (args[2],),
                         (jnp.asarray(1.0),))
    assert float(tangent) == pytest.approx(float(grads[2]), rel=1e-10)


@pytest.mark.slow
def test_forward_mode_derivatives_equal_reverse_mode(tank, paper):
    """The same gradients by plain reverse mode (the rule's method past
    MAX_FORWARD_INPUTS); ``vmap`` over the single-plan ``grad``; and a batch of two
    plans, which the rule differentiates by reverse mode, against central differences."""
    import uncertainty_jax._risk as risk

    total, args, _ = _forward_mode_case(tank, paper)
    grads = jax.grad(total, argnums=(0, 1, 2, 3))(*args)
    saved = risk.MAX_FORWARD_INPUTS
    try:
        risk.MAX_FORWARD_INPUTS = 0
        reverse = jax.grad(total, argnums=(0, 1, 2, 3))(*args)
    finally:
        risk.MAX_FORWARD_INPUTS = saved
    for g, r in zip(grads, reverse):
        np.testing.assert_allclose(g, r, rtol=1e-9, atol=1e-12)
    batch_total, batch_args, rng = _forward_mode_case(tank, paper, plans=2)
    batch_grads = _check_against_central_differences(batch_total, batch_args, rng)
    np.testing.assert_allclose(batch_grads[0][0], grads[0], rtol=1e-9, atol=1e-12)
    per_plan = jax.vmap(jax.grad(lambda v, d: total(v, d, args[2], args[3])))(
        batch_args[0], batch_args[1])
    np.testing.assert_allclose(per_plan[0], grads[0], rtol=1e-9, atol=1e-12)
    np.testing.assert_allclose(per_plan[1], 2.0 * batch_grads[0][1], rtol=1e-9, atol=1e-12)


@pytest.mark.slow
def test_sigma_linearization_gradient_is_finite_and_matches_differences(tank, paper):
    """``linearization="sigma"`` (sigma points from ``eigh`` of a covariance that starts
    at zero, where ``eigh``'s own derivative rule gave NaN in forward mode) against
    central differences, by the rule's forward mode and by reverse mode."""
    import uncertainty_jax._risk as risk

    obs = [lib(WALL), uj.Circle([4.7, 1.0], 0.2)]
    dur = jnp.asarray([10.02, 9.97, 10.01])

    def f(vel):
        return uj.pass_probability(tank, uj.Plan(vel, dur), obs, num_times=61,
                                   linearization="sigma")

    g = np.asarray(jax.grad(f)(paper.velocities))
    assert np.all(np.isfinite(g))
    saved = risk.MAX_FORWARD_INPUTS
    try:
        risk.MAX_FORWARD_INPUTS = 0
        np.testing.assert_allclose(jax.grad(f)(paper.velocities), g, rtol=1e-9, atol=1e-12)
    finally:
        risk.MAX_FORWARD_INPUTS = saved
    d = np.array([[1.0, 0.0, 0.5], [-0.5, 0.0, 1.0], [0.3, 0.0, -0.2]])
    h = 1e-5
    fd = float(f(paper.velocities + h * d) - f(paper.velocities - h * d)) / (2 * h)
    assert float(np.sum(g * d)) == pytest.approx(fd, rel=1e-5, abs=1e-8)
