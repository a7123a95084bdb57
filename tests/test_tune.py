"""tune_plan: from an infeasible start to a feasible, shorter plan."""

import numpy as np
import pytest

import uncertainty_jax as uj


@pytest.mark.slow
def test_tunes_the_paper_plan_past_a_wall(tank, paper):
    wall = uj.Segment([4.455, 0.0], [4.455, 2.5])
    goal = np.array([1.315, 3.957])  # where plan (48) ends
    p0 = float(uj.pass_probability(tank, paper, [wall]))
    assert 0.75 < p0 < 0.9  # infeasible start for min_pass = 0.95
    tuned, info = uj.tune_plan(tank, paper, [wall], goal, 0.2, 0.95, steps=150)
    assert info["feasible"]
    # Constraints hold on the result, checked independently of the optimiser's history.
    assert float(uj.pass_probability(tank, tuned, [wall])) >= 0.95
    end = uj.propagate(tank, tuned, tuned.total_duration[None]).reference[0, :2]
    assert np.linalg.norm(np.asarray(end) - goal) <= 0.2 + 1e-9
    vel, dur = np.asarray(tuned.velocities), np.asarray(tuned.durations)
    assert np.all((vel[:, 0] >= 0.05) & (vel[:, 0] <= 0.5))
    assert np.all(np.abs(vel[:, 2]) <= 0.4) and np.all((dur >= 0.5) & (dur <= 30))
    # The objective improved, and the history is recorded.
    assert float(tuned.total_duration) < 30.0 - 1.0
    assert info["objective"].shape == info["p_pass"].shape == (150,)
    assert info["p_pass"][0] < 0.95 and info["objective"][0] == pytest.approx(30.0)


def test_bad_input(tank, paper):
    wall = uj.Segment([4.455, 0.0], [4.455, 2.5])
    with pytest.raises(ValueError, match="min_pass"):
        uj.tune_plan(tank, paper, [wall], [1.0, 4.0], 0.2, 1.0)
    with pytest.raises(ValueError, match="min_pass"):
        uj.tune_plan(tank, paper, [wall], [1.0, 4.0], 0.2, 0.0)
    with pytest.raises(ValueError, match="goal must have shape"):
        uj.tune_plan(tank, paper, [wall], [1.0, 4.0, 0.0], 0.2, 0.9)
    with pytest.raises(ValueError, match="goal_tolerance"):
        uj.tune_plan(tank, paper, [wall], [1.0, 4.0], -1.0, 0.9)
