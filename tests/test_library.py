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
def test_batch_shapes_times_and_risk(tank, library):
    seqs = library.sample(jax.random.key(0), 12, 4).reshape(3, 4, 4)
    out = library.propagate(seqs)
    assert out.cov.shape == (3, 4, 1, 6, 6)
    times = np.array([1.0, 5.0])
    np.testing.assert_allclose(library.propagate(seqs, times).cov,
                               uj.propagate(tank, library.plan(seqs), times).cov, rtol=1e-12)
    wall = uj.Segment([1.5, -1.0], [1.5, 1.0])
    np.testing.assert_allclose(library.pass_probability(seqs, [wall]),
                               uj.pass_probability(tank, library.plan(seqs), [wall]),
                               rtol=1e-12)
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
