"""The extension points: the obstacle interface (Circle, and a user's own shape), the
estimator family, and the result codes."""

import dataclasses
import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import uncertainty_jax as uj
from uncertainty_jax._estimators import ESTIMATORS, Crossings, Estimator
from uncertainty_jax._obstacles import edges


def circumscribed(center, radius, sides):
    """The regular polygon whose edges touch the circle, written out with numpy."""
    angle = (2 * np.arange(sides) + 1) * np.pi / sides
    reach = radius / np.cos(np.pi / sides)
    return np.asarray(center) + reach * np.stack([np.cos(angle), np.sin(angle)], -1)


def test_circle_is_its_circumscribed_polygon():
    circle = uj.Circle([2.0, 2.9], 0.2, num_sides=24)
    verts = np.asarray(circle.boundary())
    np.testing.assert_allclose(verts, circumscribed([2.0, 2.9], 0.2, 24), atol=1e-14)
    # Every edge is tangent to the circle: its line is at distance r from the centre,
    # and its midpoint is the point of tangency.
    mid = 0.5 * (verts + np.roll(verts, -1, 0))
    np.testing.assert_allclose(np.linalg.norm(mid - [2.0, 2.9], axis=-1), 0.2, rtol=1e-13)
    area = 0.5 * np.sum(verts[:, 0] * np.roll(verts[:, 1], -1)
                        - np.roll(verts[:, 0], -1) * verts[:, 1])
    assert area > math.pi * 0.2**2  # counter-clockwise, and it contains the disc
    a, u, n, length = (np.asarray(x) for x in edges(circle))
    np.testing.assert_allclose(np.sum((np.array([2.0, 2.9]) - a) * n, -1), -0.2,
                               rtol=1e-12)  # outward normals, tangent edges


def test_circle_refuses_bad_input():
    with pytest.raises(ValueError, match="radius must be positive"):
        uj.Circle([0.0, 0.0], 0.0)
    with pytest.raises(ValueError, match="radius contains NaN"):
        uj.Circle([0.0, 0.0], np.nan)
    with pytest.raises(ValueError, match=r"center must have shape \(2\)"):
        uj.Circle([0.0, 0.0, 1.0], 1.0)
    with pytest.raises(ValueError, match=r"radius must have shape \(\)"):
        uj.Circle([0.0, 0.0], [1.0, 2.0])
    with pytest.raises(ValueError, match="num_sides must be an int >= 3"):
        uj.Circle([0.0, 0.0], 1.0, num_sides=2)
    with pytest.raises(ValueError, match="num_sides must be an int >= 3"):
        uj.Circle([0.0, 0.0], 1.0, num_sides=8.5)


def test_circle_is_a_pytree_with_a_static_side_count():
    circle = uj.Circle([1.0, 2.0], 0.5, num_sides=12)
    leaves, treedef = jax.tree.flatten(circle)
    assert len(leaves) == 2
    again = jax.tree.unflatten(treedef, leaves)
    assert again.num_sides == 12 and again.closed
    moved = jax.jit(lambda c: c.boundary())(circle)
    np.testing.assert_allclose(moved, circumscribed([1.0, 2.0], 0.5, 12), atol=1e-14)


@jax.tree_util.register_dataclass
@dataclasses.dataclass(frozen=True)
class Diamond(uj.Obstacle):
    """A user's own shape, written against the interface alone (not in the library)."""

    center: jax.Array
    half_width: jax.Array
    closed = True

    def boundary(self):
        c, h = jnp.asarray(self.center), jnp.asarray(self.half_width)
        return c + h * jnp.array([[1.0, 0.0], [0.0, 1.0], [-1.0, 0.0], [0.0, -1.0]])


def test_a_new_obstacle_type_needs_only_the_interface():
    veh, plan = uj.towing_tank(), uj.paper_plan()
    diamond = Diamond(jnp.array([4.7, 1.0]), jnp.array(0.25))
    same = uj.Polygon([[4.95, 1.0], [4.7, 1.25], [4.45, 1.0], [4.7, 0.75]])
    np.testing.assert_allclose(uj.pass_probability(veh, plan, [diamond]),
                               uj.pass_probability(veh, plan, [same]), rtol=1e-12)
    # The Monte Carlo counting uses the same interface.
    runs = uj.simulate(veh, plan, np.linspace(0, 30, 301), jax.random.key(0), 64, dt=0.1)
    assert float(runs.pass_fraction([diamond])) == float(runs.pass_fraction([same]))
    with pytest.raises(TypeError, match=r"obstacles\[0\] must be an uncertainty_jax.Obstacle"):
        uj.pass_probability(veh, plan, [object()])


def test_plots_draw_any_obstacle(tmp_path):
    matplotlib = pytest.importorskip("matplotlib")
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    veh, plan = uj.towing_tank(), uj.paper_plan()
    times = np.linspace(0, 30, 61)
    obstacles = [uj.Segment([4.48, 0.0], [4.48, 2.5]), uj.Circle([2.0, 2.9], 0.2),
                 Diamond(jnp.array([4.7, 1.0]), jnp.array(0.25))]
    fig = uj.plot_corridor(uj.propagate(veh, plan, times), times, obstacles=obstacles)
    ax = fig.axes[0]
    assert len(ax.patches) == 2  # the two regions are filled; the wall is a line
    fig.savefig(tmp_path / "corridor.png", dpi=60)
    plt.close(fig)
    assert (tmp_path / "corridor.png").stat().st_size > 5_000
    with pytest.raises(ValueError, match="times must have shape"):
        uj.plot_corridor(uj.propagate(veh, plan, times), times[:-1])


def test_estimators_are_one_family():
    assert set(ESTIMATORS) == {"rice", "poisson", "marginal", "union"}
    assert all(isinstance(e, Estimator) for e in ESTIMATORS.values())
    assert ESTIMATORS["poisson"] == Crossings(poisson=True) != ESTIMATORS["rice"]
    assert hash(ESTIMATORS["poisson"]) == hash(Crossings(poisson=True))
    with pytest.raises(ValueError, match=r"estimator must be one of \('rice', 'poisson', "
                                         r"'marginal', 'union'\)"):
        uj.pass_probability(uj.towing_tank(), uj.paper_plan(),
                            [uj.Segment([4.48, 0.0], [4.48, 2.5])], estimator="exact")


def test_result_codes_summarise_to_valid():
    assert [r.name for r in uj.RESULTS] == ["successful", "invalid_input",
                                          "too_few_squarings", "nonfinite",
                                          "heading_out_of_range", "unstable",
                                          "trim_infeasible"]
    m = uj.Moments(jnp.zeros((2, 1, 6)), jnp.zeros((2, 1, 6, 6)), jnp.zeros((2, 1, 3)),
                   jnp.array([0, 3], jnp.int32))
    np.testing.assert_array_equal(m.valid, [True, False])
    assert len(jax.tree.leaves(m)) == 4


@pytest.mark.slow
def test_circle_against_nonlinear_monte_carlo():
    """P_pass of a disc near the turn, against paths of the nonlinear plant counted
    against the exact disc (numpy: distance from the centre to each piece of path)."""
    veh, plan = uj.towing_tank(), uj.paper_plan()
    center, radius = np.array([4.75, 1.1]), 0.25
    p = float(uj.pass_probability(veh, plan, [uj.Circle(center, radius)]))
    same = uj.Polygon(circumscribed(center, radius, 32))
    np.testing.assert_allclose(p, uj.pass_probability(veh, plan, [same]), rtol=1e-12)
    n = 16_000
    times = np.linspace(0, 30, 601)
    pose = np.asarray(uj.simulate(veh, plan, times, jax.random.key(3), n, dt=0.01).pose)
    a, b = pose[:, :-1, :2], pose[:, 1:, :2]
    d = b - a
    t = np.clip(np.sum((center - a) * d, -1) / np.maximum(np.sum(d * d, -1), 1e-30), 0, 1)
    gap = np.linalg.norm(a + t[..., None] * d - center, axis=-1)
    mc = 1.0 - np.mean(np.any(gap <= radius, axis=-1))
    se = math.sqrt(mc * (1 - mc) / n)
    assert 0.3 < mc < 0.97, mc  # an informative case
    # The circumscribed polygon is on the safe side by at most 0.5 % of the radius.
    assert abs(p - mc) < 0.01 + 3 * se, (p, mc, se)
    # Differentiable in the circle: a larger disc is harder to pass.
    g = jax.grad(lambda r: uj.pass_probability(veh, plan, [uj.Circle(center, r)]))(radius)
    fd = (float(uj.pass_probability(veh, plan, [uj.Circle(center, radius + 1e-4)]))
          - float(uj.pass_probability(veh, plan, [uj.Circle(center, radius - 1e-4)]))) / 2e-4
    assert float(g) < 0 and abs(float(g) - fd) < 1e-4 * max(1.0, abs(fd))
