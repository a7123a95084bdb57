"""ManeuverLibrary: precomputed trims, plans by composition, against propagate."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import uncertainty_jax as uj


@pytest.fixture
def library(tank):
    rng = np.random.default_rng(3)
    vel = np.stack([rng.uniform(0.1, 0.5, 6), rng.uniform(-0.05, 0.05, 6),
                    rng.uniform(-0.3, 0.3, 6)], -1)
    return uj.ManeuverLibrary(tank, vel, rng.uniform(2, 12, 6))


def test_compositions_equal_propagate_on_the_equivalent_plan(tank, library):
    seqs = library.enumerate(3)
    assert seqs.shape == (216, 3)
    out = library.propagate(seqs)
    plans = library.plan(seqs)
    ref = uj.propagate(tank, plans, plans.total_duration[:, None])
    for field in ("mean", "cov", "mean_global", "cov_global", "reference"):
        a, b = np.asarray(getattr(out, field)), np.asarray(getattr(ref, field))
        assert a.shape == b.shape
        np.testing.assert_allclose(a, b, rtol=1e-9, atol=1e-9 * np.abs(b).max())
    assert bool(np.all(out.valid))


@pytest.mark.slow
def test_batch_shapes_and_times(tank, library):
    seqs = library.sample(jax.random.key(0), 12, 4).reshape(3, 4, 4)
    out = library.propagate(seqs)
    assert out.cov.shape == (3, 4, 1, 6, 6)
    times = np.array([1.0, 5.0])
    np.testing.assert_allclose(library.propagate(seqs, times).cov,
                               uj.propagate(tank, library.plan(seqs), times).cov, rtol=1e-12)
    jitted = jax.jit(library.propagate)(jnp.asarray(seqs))
    np.testing.assert_allclose(jitted.cov, out.cov, rtol=1e-12)


def test_bad_input(tank, library):
    with pytest.raises(ValueError, match=r"in \[0, 5\]"):
        library.propagate(np.array([[0, 6, 1]]))
    with pytest.raises(ValueError, match=r"in \[0, 5\]"):
        library.plan(np.array([[-1, 0]]))
    with pytest.raises(TypeError, match="integer"):
        library.propagate(np.array([[0.0, 1.0]]))
    with pytest.raises(ValueError, match="empty"):
        uj.ManeuverLibrary(tank, np.zeros((0, 3)), np.zeros((0,)))
    with pytest.raises(ValueError, match="> 0"):
        uj.ManeuverLibrary(tank, np.zeros((2, 3)), np.array([1.0, 0.0]))
    with pytest.raises(ValueError, match="num_maneuvers"):
        library.enumerate(0)


def test_top_k_seeds_the_tuner(tank):
    trims = np.array([[0.3, 0.0, r] for r in (-0.2, 0.0, 0.2)])
    library = uj.ManeuverLibrary(tank, trims, np.full(3, 4.0))
    seqs = library.enumerate(2)
    scores = np.array([0.1, 0.9, np.nan, 0.5, 0.9, 0.2, 0.0, 0.7, 0.3])
    starts, idx = library.top_k(seqs, scores, 3)
    np.testing.assert_array_equal(idx, [1, 4, 7])  # ties: the earlier first; NaN last
    assert starts.batch_shape == (3,)
    np.testing.assert_array_equal(starts.velocities, trims[seqs[idx]])
    with pytest.raises(ValueError, match=r"k must be an int in \[1, 9\]"):
        library.top_k(seqs, scores, 10)
    with pytest.raises(ValueError, match="scores must have shape"):
        library.top_k(seqs, scores[:-1], 2)


# -- P_pass from the per-trim step tables ------------------------------------------------

OBSTACLES = [uj.Segment([0.5, -0.15], [1.8, -0.15]),
             uj.Polygon([[2.3, 2.3], [3.2, 2.45], [2.3, 2.7]])]


@pytest.fixture
def uneven(tank):
    trims = np.array([[0.3, 0, 0], [0.3, 0, 0.2], [0.25, 0, -0.2], [0.35, 0, 0.1]])
    return uj.ManeuverLibrary(tank, trims, np.array([4.0, 6.0, 5.0, 7.0]))


def _on_library_grid(tank, library, seq, num_times, linearization):
    """The library's P_pass rebuilt from `propagate` at the library's grid times (each
    maneuver in n equal steps) and the estimator on those moments, trapezoid weights."""
    from uncertainty_jax._obstacles import cast_obstacles
    from uncertainty_jax._risk import _risk_one_jit

    m = seq.shape[0]
    n = -(-(num_times - 1) // m)
    dur = np.asarray(library.durations)[seq]
    steps = np.repeat(dur / n, n)
    times = np.concatenate([[0.0], np.cumsum(steps)])
    plan = library.plan(seq)
    mo = uj.propagate(tank, plan, times, linearization=linearization)
    maneuver = np.concatenate([[0], np.repeat(np.arange(m), n)])  # left limits
    nu_r = np.asarray(plan.velocities)[maneuver]
    weights = 0.5 * (np.concatenate([[0.0], steps]) + np.concatenate([steps, [0.0]]))
    obstacles = cast_obstacles(OBSTACLES, jnp.float64)
    return float(_risk_one_jit(mo.mean, mo.cov, mo.reference, jnp.asarray(nu_r),
                               jnp.asarray(weights), obstacles, estimator="rice",
                               log_failure=False,
                               about_mean=linearization != "reference"))


@pytest.mark.parametrize("linearization", [pytest.param("reference", marks=pytest.mark.slow),
                                           "sigma"])
def test_pass_probability_from_step_tables_equals_propagate_on_its_grid(tank, uneven,
                                                                          linearization):
    # Durations 4-7 s, so the grid is uneven; 61 times: 20 steps per maneuver. About the
    # mean path with sigma points, not with the default closure: the reference rebuilds
    # the risk from `propagate`'s moments, which carry no third cumulants, and the
    # default's rates take them (the Edgeworth law); the tree and the fine grid below
    # check the default.
    seqs = np.array([[0, 1, 2], [3, 3, 0], [0, 2, 1], [1, 0, 3]])
    got = np.asarray(uneven.pass_probability(seqs, OBSTACLES, num_times=61,
                                             linearization=linearization,
                                             placement="uniform"))
    want = np.array([_on_library_grid(tank, uneven, s, 61, linearization) for s in seqs])
    assert np.all((want > 0.5) & (want < 0.999)), want  # the obstacles are in play
    # The closed form is exact at any time; the extended propagation's partial steps to
    # requested times differ from stepping the grid at second order in the step.
    tol = 1e-9 if linearization == "reference" else 2e-3
    np.testing.assert_allclose(got, want, atol=tol)
    assert len(uneven._tables) == 1  # the step tables of n = 20, computed once
    uneven.pass_probability(seqs[:2], OBSTACLES, num_times=61, placement="uniform")
    assert len(uneven._tables) == 1


def _scored(library, seqs, obstacles, num_times, path, nodes=None, **kw):
    """The library's sequences scored through their shared prefixes (``path="tree"``,
    ``_library_risk.tree_pass``) or each alone (``"alone"``: the scan over all of a
    sequence's steps and the estimator on its whole grid, ``library_pass``); on the
    grid of ``num_times`` (``nodes=None``), or with ``num_times`` as the knots and
    ``nodes`` placed instants per maneuver."""
    from uncertainty_jax._library_risk import library_pass, steps_per_maneuver, tree_pass
    from uncertainty_jax._obstacles import cast_obstacles

    library.pass_probability(seqs[:1], obstacles, num_times=num_times,
                             placement="uniform")  # the tables
    tables = library._tables[steps_per_maneuver(num_times, seqs.shape[-1])]
    mean0 = jnp.asarray(kw.pop("initial_mean", np.zeros(6)), jnp.float64)
    cov0 = jnp.asarray(kw.pop("initial_cov", np.zeros((6, 6))), jnp.float64)
    kw = dict(dict(estimator="rice", log_failure=False, linearization="mean"), nodes=nodes,
              **kw)
    fn = tree_pass if path == "tree" else library_pass
    return np.asarray(fn(library.vehicle, tables, jnp.asarray(library.velocities),
                         seqs if path == "tree" else jnp.asarray(seqs), mean0, cov0,
                         cast_obstacles(obstacles, jnp.float64), **kw))


@pytest.mark.parametrize("estimator,linearization,log_failure", [
    ("rice", "mean", False),
    pytest.param("rice", "reference", True, marks=pytest.mark.slow),
    pytest.param("poisson", "mean", True, marks=pytest.mark.slow),
    pytest.param("marginal", "sigma", False, marks=pytest.mark.slow),
    pytest.param("union", "mean", False, marks=pytest.mark.slow)])
def test_pass_probability_through_shared_prefixes_equals_each_sequence_alone(
        tank, uneven, estimator, linearization, log_failure):
    # The distinct prefixes of the sequences scored once each (_library_risk.tree_pass):
    # in any order, with repeats, and a start of its own.
    rng = np.random.default_rng(7)
    seqs = np.concatenate([uneven.enumerate(3)[rng.permutation(64)[:40]],
                           np.array([[1, 1, 1], [1, 1, 1], [3, 0, 2]])])
    obstacles = OBSTACLES + [uj.Circle([1.2, 1.6], 0.3)]
    kw = dict(estimator=estimator, linearization=linearization, log_failure=log_failure,
              initial_mean=np.array([0.01, 0.0, 0.0, -0.05, 0.04, 0.02]),
              initial_cov=1e-4 * np.eye(6))
    # 20 steps per maneuver, then 21: with an odd number the extended step's pairs stay
    # within each maneuver both ways (an inert step pads each maneuver of a sequence
    # alone).
    for num_times in (61, 64):
        got = _scored(uneven, seqs, obstacles, num_times, "tree", **kw)
        want = _scored(uneven, seqs, obstacles, num_times, "alone", **kw)
        assert np.all(np.isfinite(want)) and np.ptp(want) > 0.1, want  # obstacles count
        np.testing.assert_allclose(got, want, rtol=1e-10, atol=1e-12)
    # The method takes either path (here the tree's, which saves work: 128 prefixes
    # against 129 maneuvers), with the same values.
    public = uneven.pass_probability(seqs, obstacles, num_times=64, placement="uniform",
                                     **{k: v for k, v in kw.items()})
    np.testing.assert_allclose(np.asarray(public), want, rtol=1e-10, atol=1e-12)
    # The placed instants (the default): 31 knots, 15 instants per maneuver, the same
    # both ways, and what the method gives.
    got = _scored(uneven, seqs, obstacles, 31, "tree", nodes=15, **kw)
    want = _scored(uneven, seqs, obstacles, 31, "alone", nodes=15, **kw)
    assert np.all(np.isfinite(want)) and np.ptp(want) > 0.1, want
    np.testing.assert_allclose(got, want, rtol=1e-10, atol=1e-12)
    public = uneven.pass_probability(seqs, obstacles, num_times=45, num_steps=31, **kw)
    np.testing.assert_allclose(np.asarray(public), want, rtol=1e-10, atol=1e-12)
    # Invalid moments (a mean heading error past π/2 at the start) give NaN.
    bad = dict(kw, initial_mean=np.array([0.0, 0.0, 0.0, 0.0, 0.0, 2.0]))
    if linearization != "reference":
        assert np.all(np.isnan(_scored(uneven, seqs, obstacles, 61, "tree", **bad)))
        assert np.all(np.isnan(_scored(uneven, seqs, obstacles, 31, "alone", nodes=15,
                                       **bad)))


@pytest.mark.slow
def test_pass_probability_equal_durations_is_the_plans_grid(tank):
    # With equal durations the library's grid is linspace(0, T, num_times): the same as
    # pass_probability's (which adds zero-length steps at the maneuver ends).
    trims = np.array([[u, 0.0, r] for u in (0.2, 0.4) for r in (-0.25, 0.0, 0.25)])
    library = uj.ManeuverLibrary(tank, trims, np.full(6, 5.0))
    seqs = library.enumerate(3)
    obstacles = [uj.Segment([3.0, 0.3], [3.0, 2.5]), OBSTACLES[1]]
    got = np.asarray(library.pass_probability(seqs, obstacles, placement="uniform"))
    want = np.asarray(uj.pass_probability(tank, library.plan(seqs), obstacles,
                                          placement="uniform"))
    assert np.ptp(want) > 0.5
    np.testing.assert_allclose(got, want, atol=1e-4)
    # Chunks (the last padded) equal one call; batch axes are kept. (Chunks of 100, like
    # the 216, go through their prefixes.)
    chunked = library.pass_probability(seqs.reshape(6, 36, 3), obstacles, chunk_size=100,
                                       placement="uniform")
    assert chunked.shape == (6, 36)
    np.testing.assert_allclose(np.asarray(chunked).ravel(), got, rtol=1e-12)
    # Derivatives with respect to an obstacle, against central differences.
    near = seqs[np.flatnonzero((got > 0.2) & (got < 0.98))[:4]]
    assert near.shape == (4, 3)

    def total(y):
        wall = uj.Segment(jnp.stack([3.0, y]), jnp.stack([3.0, 2.5]))
        return jnp.sum(library.pass_probability(near, [wall, OBSTACLES[1]],
                                                placement="uniform"))

    fd = (total(0.3 + 1e-5) - total(0.3 - 1e-5)) / 2e-5
    np.testing.assert_allclose(jax.grad(total)(0.3), fd, rtol=1e-5)
    # float32 library.
    tank32 = jax.tree.map(lambda y: jnp.asarray(y, jnp.float32), tank)
    lib32 = uj.ManeuverLibrary(tank32, trims.astype(np.float32), np.full(6, 5.0, np.float32))
    p32 = np.asarray(lib32.pass_probability(seqs[:20], obstacles, placement="uniform"))
    assert p32.dtype == np.float32
    np.testing.assert_allclose(p32, got[:20], atol=3e-3)


def test_pass_probability_placed_instants_follow_a_fine_grid(tank):
    # The default: each maneuver's own instants, placed by its encounters, against an
    # even grid of 1201 times through pass_probability (nothing shared with the library's
    # tables, prefixes or pieces).
    trims = np.array([[u, 0.0, r] for u in (0.2, 0.4) for r in (-0.25, 0.0, 0.25)])
    library = uj.ManeuverLibrary(tank, trims, np.full(6, 5.0))
    seqs = library.enumerate(3)
    obstacles = [uj.Segment([3.0, 0.3], [3.0, 2.5]), OBSTACLES[1]]
    got = np.asarray(library.pass_probability(seqs, obstacles))
    fine = np.asarray(uj.pass_probability(tank, library.plan(seqs), obstacles,
                                          placement="uniform", num_times=1201))
    assert np.ptp(fine) > 0.5
    # 3.0e-3 at most (sequence 161; pass_probability's own placed instants 1.4e-3 there):
    # a maneuver's instants cannot gather where another maneuver's encounter is.
    np.testing.assert_allclose(got, fine, atol=4e-3)
    assert np.quantile(np.abs(got - fine), 0.95) < 5e-4
    # Each sequence alone (under jit: no prefixes to find) gives the same values.
    alone = jax.jit(lambda s: library.pass_probability(s, obstacles))(jnp.asarray(seqs[:8]))
    np.testing.assert_allclose(np.asarray(alone), got[:8], rtol=1e-10, atol=1e-12)


@pytest.mark.slow
def test_pass_probability_placed_instants_derivatives_and_float32(tank):
    trims = np.array([[u, 0.0, r] for u in (0.2, 0.4) for r in (-0.25, 0.0, 0.25)])
    library = uj.ManeuverLibrary(tank, trims, np.full(6, 5.0))
    seqs = library.enumerate(3)
    obstacles = [uj.Segment([3.0, 0.3], [3.0, 2.5]), OBSTACLES[1]]
    got = np.asarray(library.pass_probability(seqs, obstacles))
    # Derivatives with respect to an obstacle, the instants' motion included.
    near = seqs[np.flatnonzero((got > 0.2) & (got < 0.98))[:4]]
    assert near.shape == (4, 3)

    def total(y):
        wall = uj.Segment(jnp.stack([3.0, y]), jnp.stack([3.0, 2.5]))
        return jnp.sum(library.pass_probability(near, [wall, OBSTACLES[1]]))

    fd = (total(0.3 + 1e-5) - total(0.3 - 1e-5)) / 2e-5
    np.testing.assert_allclose(jax.grad(total)(0.3), fd, rtol=1e-5)
    # float32.
    tank32 = jax.tree.map(lambda y: jnp.asarray(y, jnp.float32), tank)
    lib32 = uj.ManeuverLibrary(tank32, trims.astype(np.float32), np.full(6, 5.0, np.float32))
    p32 = np.asarray(lib32.pass_probability(seqs[:20], obstacles))
    assert p32.dtype == np.float32
    np.testing.assert_allclose(p32, got[:20], atol=3e-3)


def test_pass_probability_bad_input(library):
    seqs = np.array([[0, 1]])
    with pytest.raises(ValueError, match="estimator"):
        library.pass_probability(seqs, OBSTACLES, estimator="nope")
    with pytest.raises(ValueError, match="linearization"):
        library.pass_probability(seqs, OBSTACLES, linearization="nope")
    with pytest.raises(ValueError, match="num_times"):
        library.pass_probability(seqs, OBSTACLES, num_times=2)
    with pytest.raises(ValueError, match="chunk_size"):
        library.pass_probability(seqs, OBSTACLES, chunk_size=0)
    with pytest.raises(ValueError, match="placement must be one of"):
        library.pass_probability(seqs, OBSTACLES, placement="even")
    with pytest.raises(ValueError, match="num_steps"):
        library.pass_probability(seqs, OBSTACLES, num_steps=2)
    with pytest.raises(ValueError, match="num_steps applies"):
        library.pass_probability(seqs, OBSTACLES, num_steps=51, placement="uniform")
    with pytest.raises(ValueError, match="initial_cov"):
        library.pass_probability(seqs, OBSTACLES, initial_cov=np.eye(3))
    with pytest.raises(ValueError, match=r"in \[0, 5\]"):
        library.pass_probability(np.array([[0, 9]]), OBSTACLES)
