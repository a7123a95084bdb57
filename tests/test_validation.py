"""Bad input gets a clear error naming the argument."""

import jax
import numpy as np
import pytest

import uncertainty_jax as uj


def test_plan_errors():
    with pytest.raises(ValueError, match="velocities must have shape"):
        uj.Plan(np.zeros((3, 2)), np.ones(3))
    with pytest.raises(ValueError, match="disagree on the number of maneuvers"):
        uj.Plan(np.zeros((3, 3)), np.ones(2))
    with pytest.raises(ValueError, match="durations must be >= 0"):
        uj.Plan(np.zeros((2, 3)), [1.0, -1.0])
    with pytest.raises(ValueError, match="durations contains NaN"):
        uj.Plan(np.zeros((2, 3)), [1.0, np.inf])
    with pytest.raises(ValueError, match="velocities contains NaN"):
        uj.Plan([[np.nan, 0, 0]], [1.0])
    with pytest.raises(ValueError, match="do not broadcast"):
        uj.Plan(np.zeros((4, 2, 3)), np.ones((3, 2)))
    with pytest.raises(ValueError, match="at least one maneuver"):
        uj.Plan(np.zeros((0, 3)), np.ones(0))
    with pytest.raises(TypeError, match="velocities must be"):
        uj.Plan(np.zeros((2, 3), complex), np.ones(2))


def test_vehicle_errors(tank):
    kw = dict(damping=tank.damping, input_matrix=tank.input_matrix, noise=tank.noise,
              gains=tank.gains, feedforward_inverse=tank.feedforward_inverse)
    with pytest.raises(ValueError, match="gains must have shape"):
        uj.Vehicle(**{**kw, "gains": np.zeros((2, 5))})
    with pytest.raises(ValueError, match="feedforward_inverse must have shape"):
        uj.Vehicle(**{**kw, "feedforward_inverse": np.zeros((3, 3))})
    with pytest.raises(ValueError, match="noise must be symmetric"):
        uj.Vehicle(**{**kw, "noise": np.array([[1, 0.5, 0], [0, 1, 0], [0, 0, 1.0]])})
    with pytest.raises(ValueError, match="noise must be positive semi-definite"):
        uj.Vehicle(**{**kw, "noise": -np.eye(3)})
    with pytest.raises(ValueError, match="damping must have shape"):
        uj.Vehicle(**{**kw, "damping": np.eye(2)})
    with pytest.raises(ValueError, match="gains contains NaN"):
        uj.Vehicle(**{**kw, "gains": np.full((2, 6), np.nan)})


def test_propagate_errors(tank, paper):
    with pytest.raises(ValueError, match=r"times must lie in \[0, plan duration\]"):
        uj.propagate(tank, paper, [0.0, 30.5])
    with pytest.raises(ValueError, match=r"times must lie in \[0, plan duration\]"):
        uj.propagate(tank, paper, [-1.0])
    with pytest.raises(ValueError, match="times contains NaN"):
        uj.propagate(tank, paper, [np.nan])
    with pytest.raises(ValueError, match="times must have shape"):
        uj.propagate(tank, paper, 3.0)
    with pytest.raises(ValueError, match="at least one time"):
        uj.propagate(tank, paper, np.zeros(0))
    with pytest.raises(ValueError, match="initial_cov must be symmetric"):
        uj.propagate(tank, paper, [1.0], initial_cov=np.triu(np.ones((6, 6))))
    with pytest.raises(ValueError, match="initial_mean must have shape"):
        uj.propagate(tank, paper, [1.0], initial_mean=np.zeros(3))
    with pytest.raises(ValueError, match="batch shapes do not broadcast"):
        uj.propagate(tank, uj.Plan(np.zeros((4, 2, 3)), np.ones((4, 2))), np.ones((3, 1)))
    with pytest.raises(TypeError, match="vehicle must be"):
        uj.propagate({"a": 1}, paper, [1.0])
    with pytest.raises(TypeError, match="plan must be"):
        uj.propagate(tank, (paper.velocities, paper.durations), [1.0])
    with pytest.raises(ValueError, match="squarings must be"):
        uj.propagate(tank, paper, [1.0], squarings=-1)


def test_too_few_squarings_is_flagged(tank, paper):
    out = uj.propagate(tank, paper, [30.0], squarings=0)
    assert not bool(out.valid) and int(out.result) == uj.RESULTS.too_few_squarings
    assert np.all(np.isnan(np.asarray(out.cov)))
    # The priority order: invalid input is reported before too few doublings.
    both = jax.jit(lambda d: uj.propagate(tank, uj.Plan(paper.velocities, d), [30.0],
                                          squarings=0))(paper.durations.at[0].set(np.nan))
    assert int(both.result) == uj.RESULTS.invalid_input
