"""Vehicle models: the Otter USV (a VehicleModel) against its nonlinear Monte Carlo, and
its cost per plan against the linear towing tank.

    python benchmarks/vehicle_models.py            # 2·10⁴ paths, 4096 plans (~3 min)
    python benchmarks/vehicle_models.py --quick    # 2000 paths, 64 plans (tests)

Writes ``benchmarks/results/vehicle_models.json``:

- ``fidelity``: on a turn at the Otter's cruise (1.5 m/s, 20 s straight, 10 s at
  0.15 rad/s, 20 s straight), per linearisation (``reference``, ``mean``, ``sigma``),
  the largest relative error of the cross-track std over 0 < t <= 50 s against the
  sample std of the nonlinear paths, the largest cross-track mean error (m), and
  P_pass of a wall along the outside of the turn against the paths' pass fraction (with
  its standard error); at the default noise and at ten times it.
- ``cost``: final-time ``propagate`` per plan on the same random batch of 4-maneuver
  plans, for the towing tank (linear ``Vehicle``), the Otter with fixed gains, with
  gains designed exactly per trim (``scheduled=True``) and with gains interpolated from a
  table designed once per model (``scheduled="table"``), interleaved, as medians; and the
  ratios to the tank and to the Otter's linearisation at cruise written as a linear
  ``Vehicle`` (the same plans and stiffness, so the same number of doublings).
- ``gain_table``: the table's design time (first, compiling, and again), its gains
  against the exact per-trim design on the cost batch's trims, and on the turn: the
  cross-track std of the table-scheduled Otter against the exactly scheduled one, and
  against 2·10⁴ nonlinear paths of itself (``sigma``).
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time

import numpy as np

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
from _common import environment, setup_jax  # noqa: E402
from fidelity import interleaved  # noqa: E402


def main(argv=None):
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--quick", action="store_true", help="small sizes, for the tests")
    parser.add_argument("--paths", type=int, default=20_000)
    parser.add_argument("--batch", type=int, default=4096)
    parser.add_argument("--repeat", type=int, default=7)
    parser.add_argument("--skip-fidelity", action="store_true",
                        help="only the cost and the gain table (for a timing rerun)")
    parser.add_argument("--out", default=os.path.join(os.path.dirname(os.path.abspath(
        __file__)), "results", "vehicle_models.json"))
    args = parser.parse_args(argv)
    jax, jnp, dtype = setup_jax("float64")
    import uncertainty_jax as uj
    from uncertainty_jax import _model as uj_model

    paths = 2000 if args.quick else args.paths
    batch = 64 if args.quick else args.batch
    turn = uj.Plan(jnp.array([[1.5, 0.0, 0.0], [1.5, 0.0, 0.15], [1.5, 0.0, 0.0]]),
                   jnp.array([20.0, 10.0, 20.0]))
    times = np.linspace(0.0, 50.0, 501)
    # A wall along the outside of the turn, tangent where the mean path swings out.
    th = -np.pi / 2 + 1.45
    along = np.array([-np.sin(th), np.cos(th)])
    fidelity = {}
    cases = () if args.skip_fidelity else (("default noise", None, 0.7),
                                            ("10x noise", 1e-3, 0.85))
    for label, noise, offset in cases:
        model = uj.otter(noise=noise)
        at = np.array([30.0, 10.0]) + (10.0 + offset) * np.array([np.cos(th), np.sin(th)])
        wall = [uj.Segment(at - 3 * along, at + 3 * along)]
        samples = uj.simulate(model, turn, times, jax.random.key(5), paths, dt=0.01)
        mean, cov = (np.asarray(x) for x in samples.statistics())
        frac = float(samples.pass_fraction(wall))
        rows = {}
        for lin in ("reference", "mean", "sigma"):
            m = uj.propagate(model, turn, times, linearization=lin)
            rel = np.sqrt(np.asarray(m.cov)[1:, 4, 4] / cov[1:, 4, 4]) - 1
            rows[lin] = {
                "std_rel_error_max": float(np.max(np.abs(rel))),
                "mean_error_max_m": float(np.max(np.abs(np.asarray(m.mean)[:, 4] - mean[:, 4]))),
                "p_pass": float(uj.pass_probability(model, turn, wall, linearization=lin)),
            }
        fidelity[label] = {"noise": None if noise is None else noise, "wall_offset_m": offset,
                           "paths": paths, "mc_pass_fraction": frac,
                           "mc_standard_error": float(np.sqrt(frac * (1 - frac) / paths)),
                           "std_standard_error_rel": float(1 / np.sqrt(2 * (paths - 1))),
                           "linearizations": rows}
        print(label, json.dumps(fidelity[label], indent=1))

    rng = np.random.default_rng(0)

    def plans(speed, rate):
        vel = np.stack([np.full((batch, 4), speed), np.zeros((batch, 4)),
                        rng.uniform(-rate, rate, (batch, 4))], -1)
        return uj.Plan(jnp.asarray(vel), jnp.asarray(rng.uniform(2.0, 10.0, (batch, 4))))

    tank_plans, otter_plans = plans(0.3, 0.3), plans(1.5, 0.2)
    tank, fixed, scheduled = uj.towing_tank(), uj.otter(), uj.otter(scheduled=True)
    start = time.perf_counter()
    table = uj.otter(scheduled="table")
    first = time.perf_counter() - start
    start = time.perf_counter()
    uj.otter(scheduled="table")
    again = time.perf_counter() - start
    t_tank = tank_plans.total_duration[:, None]
    t_otter = otter_plans.total_duration[:, None]
    # The Otter's own linearisation at cruise as a linear Vehicle: the same plans and the
    # same stiffness (so the same doublings) as the model, without the model's per-trim
    # work; the tank's A₀ is slower and needs two doublings fewer.
    cruise = uj_model.trim_jit(fixed, jnp.asarray([[1.5, 0.0, 0.0]]))
    b = cruise.b[0]
    b_inv = jnp.zeros((2, 3), b.dtype).at[:, jnp.array([0, 2])].set(
        jnp.linalg.inv(b[jnp.array([0, 2])]))
    linear = uj.Vehicle(cruise.a_nu[0], b, fixed.noise, fixed.gains, b_inv)
    fns = {
        "tank": lambda: uj.propagate(tank, tank_plans, t_tank).cov,
        "otter_linearised": lambda: uj.propagate(linear, otter_plans, t_otter).cov,
        "otter_fixed": lambda: uj.propagate(fixed, otter_plans, t_otter).cov,
        "otter_scheduled": lambda: uj.propagate(scheduled, otter_plans, t_otter).cov,
        "otter_table": lambda: uj.propagate(table, otter_plans, t_otter).cov,
    }
    med = interleaved(fns, 2 if args.quick else args.repeat)
    cost = {k: {"us_per_plan": 1e6 * v / batch, "ratio_to_tank": v / med["tank"],
                "ratio_to_linearised": v / med["otter_linearised"]}
            for k, v in med.items()}
    print(json.dumps(cost, indent=1))

    trims = otter_plans.velocities.reshape((-1, 3))
    g_exact = np.asarray(uj_model.trim_jit(scheduled, trims).gains)
    g_table = np.asarray(uj_model.trim_jit(table, trims).gains)
    std = {k: np.sqrt(np.asarray(uj.propagate(v, turn, times, linearization="sigma").cov)
                      [1:, 4, 4]) for k, v in (("exact", scheduled), ("table", table))}
    samples = uj.simulate(table, turn, times, jax.random.key(6), paths, dt=0.01)
    mc_std = np.sqrt(np.asarray(samples.statistics()[1])[1:, 4, 4])
    gain_table = {
        "nodes": int(np.prod(table.gain_table.shape[:3])),
        "design_first_call_s": first, "design_again_s": again,
        "gain_rel_error_max": float(np.max(np.abs(g_table - g_exact)) / np.max(np.abs(g_exact))),
        "turn_std_rel_diff_to_exact_max": float(np.max(np.abs(std["table"] / std["exact"] - 1))),
        "turn_std_rel_error_to_own_mc_max": float(np.max(np.abs(std["table"] / mc_std - 1))),
        "paths": paths,
    }
    print(json.dumps(gain_table, indent=1))
    out = {"environment": environment(dtype), "batch": batch, "fidelity": fidelity,
           "cost": cost, "gain_table": gain_table}
    os.makedirs(os.path.dirname(args.out), exist_ok=True)
    with open(args.out, "w") as fh:
        json.dump(out, fh, indent=1)
    return out


if __name__ == "__main__":
    main()
