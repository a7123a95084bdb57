"""P_pass on instants placed by the encounters (``placement="adaptive"``) against even grids.

Two parts, both with the default (extended) moments and the Rice estimator:

- accuracy: on the 13 scenarios of the fidelity benchmark (``_fidelity_scenarios``),
  each configuration against an even grid of 1201 times (the moments stepped at each),
  the discretisation's reference; ``u301`` is the even grid that was the default before;
- accuracy on many plans: 1000 plans sampled from ``planner.py``'s random library,
  against its wall and square, each configuration's largest and 99th-percentile error
  against 1201 even times;
- cost: random plans (``--batch``) against the Table I wall and a triangle, medians of
  ``--repeat`` interleaved calls after one warm-up each (first calls recorded), with
  final-time ``propagate`` on the same plans in the same run for scale.

    python benchmarks/risk_nodes.py            # writes results/risk_nodes.json
    python benchmarks/risk_nodes.py --quick    # three scenarios, 64 plans (tests)
"""

from __future__ import annotations

import argparse
import os
import sys
import time

import numpy as np

HERE = os.path.dirname(os.path.abspath(__file__))
sys.path.insert(0, HERE)
from _common import add_suite_args, environment, setup_jax, write_json  # noqa: E402
from _fidelity_scenarios import PLANS, make_vehicle, scenarios, to_library  # noqa: E402

CONFIGS = {  # name: pass_probability options
    "u301": dict(placement="uniform", num_times=301),
    "a121/101 (default)": dict(),
    "a81/101": dict(num_times=81),
    "a61/101": dict(num_times=61),
    "a41/101": dict(num_times=41),
    "a81/61": dict(num_times=81, num_steps=61),
}


def main(argv=None):
    parser = add_suite_args(argparse.ArgumentParser(description=__doc__.splitlines()[0]),
                            "risk_nodes")
    parser.add_argument("--batch", type=int, default=1024)
    args = parser.parse_args(argv)
    jax, jnp, dtype = setup_jax(args.dtype)
    import uncertainty_jax as uj

    table = scenarios()
    names = list(table)[:3] if args.quick else list(table)
    configs = dict(list(CONFIGS.items())[:2]) if args.quick else CONFIGS
    rows = []
    for name in names:
        pname, obs = table[name]
        vname, vel, dur = PLANS[pname]
        vehicle = make_vehicle(vname)
        plan = uj.Plan(np.asarray(vel, dtype), np.asarray(dur, dtype))
        obstacles = to_library(obs)
        fine = float(uj.pass_probability(vehicle, plan, obstacles, placement="uniform",
                                         num_times=1201))
        row = {"scenario": name, "even_1201": fine}
        for key, kw in configs.items():
            row[key] = float(uj.pass_probability(vehicle, plan, obstacles, **kw)) - fine
        rows.append(row)
        print(f"{name:38s} {fine:.4f} " + " ".join(f"{k} {row[k]:+.4f}" for k in configs),
              flush=True)
    worst = {k: max(abs(r[k]) for r in rows) for k in configs}
    print("largest |error| against 1201 even times:", {k: round(v, 4) for k, v in worst.items()})

    # Accuracy on many plans: planner.py's random library (the same seeds), 1000 sampled
    # sequences of 3, against planner.py's wall and square.
    library_plans = planner_plans(uj, jax, 64 if args.quick else 1000)
    vehicle = uj.towing_tank()
    obstacles = [uj.Segment([2.0, -1.5], [2.0, -0.5]),
                 uj.Polygon([[3.0, 0.5], [3.5, 0.5], [3.5, 1.0], [3.0, 1.0]])]
    fine = np.asarray(uj.pass_probability(vehicle, library_plans, obstacles,
                                          placement="uniform", num_times=1201))
    many = {}
    for key, kw in configs.items():
        e = np.abs(np.asarray(uj.pass_probability(vehicle, library_plans, obstacles, **kw))
                   - fine)
        many[key] = {"max": float(np.max(e)), "p99": float(np.quantile(e, 0.99)),
                     "p90": float(np.quantile(e, 0.9))}
    print(f"{fine.shape[0]} library plans, |error| against 1201 even times (max / p99):",
          {k: f"{v['max']:.4f} / {v['p99']:.4f}" for k, v in many.items()}, flush=True)

    # Cost, interleaved.
    n = 64 if args.quick else args.batch
    rng = np.random.default_rng(0)
    vel = np.stack([rng.uniform(0.2, 0.4, (n, 3)), np.zeros((n, 3)),
                    rng.uniform(-0.3, 0.3, (n, 3))], -1).astype(dtype)
    plans = uj.Plan(vel, rng.uniform(5.0, 12.0, (n, 3)).astype(dtype))
    vehicle = uj.towing_tank()
    obstacles = [uj.Segment([4.48, 0.0], [4.48, 2.5]),
                 uj.Polygon([[3.55, 0.9], [4.12, 1.2], [3.55, 1.5]])]
    fns = {"propagate (final time)":
           lambda: uj.propagate(vehicle, plans, plans.total_duration[:, None]).cov}
    for key, kw in configs.items():
        fns[key] = lambda kw=kw: uj.pass_probability(vehicle, plans, obstacles, **kw)
    first = {}
    for key, fn in fns.items():
        start = time.perf_counter()
        jax.block_until_ready(fn())
        first[key] = time.perf_counter() - start
    runs = {k: [] for k in fns}
    for _ in range(args.repeat):
        for key, fn in fns.items():
            start = time.perf_counter()
            jax.block_until_ready(fn())
            runs[key].append(time.perf_counter() - start)
    us = {k: 1e6 * float(np.median(v)) / n for k, v in runs.items()}
    base = us["propagate (final time)"]
    cost = {k: {"us_per_plan": us[k], "vs_propagate": us[k] / base,
                "vs_u301": us[k] / us["u301"], "first_call_s": first[k]} for k in fns}
    for k, c in cost.items():
        print(f"{k:24s} {c['us_per_plan']:8.1f} µs/plan  {c['vs_propagate']:6.1f}× propagate"
              f"  {c['vs_u301']:5.2f}× u301  first call {c['first_call_s']:.1f} s")
    write_json(args.out, {"environment": environment(dtype), "batch": n,
                          "accuracy": rows, "largest_error": worst,
                          "library_plans": {"plans": int(fine.shape[0]), "error": many},
                          "cost": cost})


def planner_plans(uj, jax, n):
    """``n`` plans of 3 maneuvers sampled from ``planner.py``'s random library of 20
    trims (its seeds)."""
    from _common import random_plans

    vel, dur = random_plans(np.random.default_rng(0), 20, m=1)
    library = uj.ManeuverLibrary(uj.towing_tank(), vel[:, 0], dur[:, 0])
    return library.plan(np.asarray(library.sample(jax.random.key(5), n, 3)))


if __name__ == "__main__":
    main()
