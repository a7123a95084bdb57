"""Accuracy of the pass-probability estimators: estimator × scenario, against Monte Carlo
of the linearised error model (the estimators' exact target) and of the nonlinear plant.

Scenarios are obstacles near the turn of the paper's plan (48) with the towing-tank
vehicle (§V), plus a wall alongside the last leg, where the path has many chances to
touch it.

- Linear-model MC: ``tests/_reference.py::linear_pass_mc``, numpy/scipy only. The error
  SDE (40) is discretised exactly per step (expm, Van Loan), at dt = 0.01 s. Crossings are
  checked on the straight pieces between steps.
- Nonlinear MC: :func:`uncertainty_jax.simulate` (stochastic Heun, dt = 0.01 s).
  Crossings are checked between outputs every 0.05 s, with ``Samples.pass_fraction``.

    python benchmarks/pass_accuracy.py            # writes results/pass_accuracy.json
    python benchmarks/pass_accuracy.py --quick    # tiny sample counts (the tests run it)
"""

from __future__ import annotations

import argparse
import os
import sys
import time

import numpy as np

HERE = os.path.dirname(os.path.abspath(__file__))
sys.path.insert(0, HERE)
sys.path.insert(0, os.path.join(os.path.dirname(HERE), "tests"))
from _common import environment, write_json  # noqa: E402

ESTIMATORS = ("rice", "poisson", "marginal", "union")


def scenarios():
    """name → list of obstacles as ("segment", a, b) / ("polygon", vertices)."""
    # Last leg: heading 2.5 rad from (3.718, 2.161); a wall 0.25 m to its right.
    h = np.array([np.cos(2.5), np.sin(2.5)])
    right = np.array([h[1], -h[0]])
    p21 = np.array([3.478, 2.341]) + 0.25 * right
    p30 = np.array([1.315, 3.957]) + 0.25 * right
    return {
        "wall beyond the turn (Table I)": [("segment", [4.48, 0.0], [4.48, 2.5])],
        "wall whose end is near the turn": [("segment", [3.3, -1.0], [3.3, -0.2])],
        "square outside the turn": [("polygon", [[4.5, 0.6], [4.9, 0.6], [4.9, 1.6],
                                                 [4.5, 1.6]])],
        "triangle inside the turn": [("polygon", [[3.55, 0.9], [4.12, 1.2],
                                                  [3.55, 1.5]])],
        "wall along the last leg": [("segment", list(p21), list(p30))],
        "two obstacles": [("segment", [4.48, 0.0], [4.48, 2.5]),
                          ("polygon", [[3.55, 0.9], [4.12, 1.2], [3.55, 1.5]])],
    }


def to_library(obstacles):
    import uncertainty_jax as uj

    return [uj.Segment(o[1], o[2]) if o[0] == "segment" else uj.Polygon(o[1])
            for o in obstacles]


def nonlinear_mc(vehicle, plan, obstacles, samples, seed, chunk=10000):
    import jax
    import uncertainty_jax as uj

    times = np.linspace(0.0, float(plan.total_duration), 601)
    passed = 0.0
    key = jax.random.key(seed)
    for start in range(0, samples, chunk):
        n = min(chunk, samples - start)
        key, sub = jax.random.split(key)
        s = uj.simulate(vehicle, plan, times, sub, n, dt=0.01)
        passed += float(s.pass_fraction(obstacles)) * n
    frac = passed / samples
    return frac, float(np.sqrt(max(frac * (1 - frac), 1 / samples) / samples))


def main(argv=None):
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--quick", action="store_true", help="tiny sample counts")
    parser.add_argument("--samples", type=int, default=100_000)
    parser.add_argument("--out", default=os.path.join(HERE, "results", "pass_accuracy.json"))
    args = parser.parse_args(argv)
    samples = 400 if args.quick else args.samples

    import jax

    jax.config.update("jax_enable_x64", True)
    import uncertainty_jax as uj
    from _reference import linear_pass_mc

    vehicle, plan = uj.towing_tank(), uj.paper_plan()
    rows = []
    names = list(scenarios().items())
    if args.quick:
        names = names[:2]
    for name, obs in names:
        lib = to_library(obs)
        est = {e: float(uj.pass_probability(vehicle, plan, lib, estimator=e))
               for e in ESTIMATORS}
        start = time.perf_counter()
        lin, lin_se = linear_pass_mc(vehicle, plan.velocities, plan.durations, obs, samples,
                                     0.01 if not args.quick else 0.05, seed=1)
        t_lin = time.perf_counter() - start
        start = time.perf_counter()
        non, non_se = nonlinear_mc(vehicle, plan, lib, samples, seed=2)
        t_non = time.perf_counter() - start
        rows.append({"scenario": name, "estimators": est, "linear_mc": lin,
                     "linear_mc_se": lin_se, "nonlinear_mc": non, "nonlinear_mc_se": non_se,
                     "seconds_linear_mc": t_lin, "seconds_nonlinear_mc": t_non})
        print(f"{name:34s} lin {lin:.4f}±{lin_se:.4f} nonlin {non:.4f}±{non_se:.4f} "
              + " ".join(f"{e} {v:.4f}" for e, v in est.items()), flush=True)
    write_json(args.out, {"environment": environment(np.float64), "samples": samples,
                          "rows": rows})
    return rows


if __name__ == "__main__":
    main()
