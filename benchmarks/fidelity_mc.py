"""Nonlinear Monte Carlo truth for the fidelity benchmark (slow: minutes).

For every plan of ``_fidelity_scenarios.PLANS`` it simulates the nonlinear closed loop
(:func:`uncertainty_jax.simulate`, stochastic Heun, dt = 0.01 s) and records

- the pass fraction of every scenario on that plan, with its standard error; crossings
  are checked on the polyline through the poses every ~0.02 s;
- the sample mean and covariance of the reference-local error on the risk's grid
  (``linspace(0, T, 301)``), so that the estimators can be fed the true moments.

    python benchmarks/fidelity_mc.py                 # 40 000 paths per plan
    python benchmarks/fidelity_mc.py --samples 2000  # quick look

It writes ``results/reference_fidelity_mc.json``, which ``fidelity.py`` reads (committed,
since it takes minutes to make).
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time

import numpy as np

HERE = os.path.dirname(os.path.abspath(__file__))
sys.path.insert(0, HERE)
from _common import environment, write_json  # noqa: E402
from _fidelity_scenarios import PLANS, make_vehicle, scenarios, to_library  # noqa: E402

GRID = 301


def run_plan(vehicle, plan, obstacle_sets, samples, seed, chunk):
    import jax

    import uncertainty_jax as uj

    total = float(plan.total_duration)
    every = int(np.ceil(total / ((GRID - 1) * 0.02)))  # output spacing <= 0.02 s
    times = np.linspace(0.0, total, (GRID - 1) * every + 1)
    hits = np.zeros(len(obstacle_sets))
    s1 = np.zeros((GRID, 6))
    s2 = np.zeros((GRID, 6, 6))
    key = jax.random.key(seed)
    for start in range(0, samples, chunk):
        n = min(chunk, samples - start)
        key, sub = jax.random.split(key)
        runs = uj.simulate(vehicle, plan, times, sub, n, dt=0.01)
        for i, obs in enumerate(obstacle_sets):
            hits[i] += (1.0 - float(runs.pass_fraction(obs))) * n
        local = np.asarray(runs.local[:, ::every])
        s1 += local.sum(0)
        s2 += np.einsum("ski,skj->kij", local, local)
        print(f"  {start + n}/{samples} paths", flush=True)
    mean = s1 / samples
    cov = (s2 - samples * np.einsum("ki,kj->kij", mean, mean)) / (samples - 1)
    frac = 1.0 - hits / samples
    se = np.sqrt(np.maximum(frac * (1 - frac), 1.0 / samples) / samples)
    return frac, se, mean, cov


def main(argv=None):
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--samples", type=int, default=40_000)
    parser.add_argument("--chunk", type=int, default=8000)
    parser.add_argument("--out", default=os.path.join(HERE, "results",
                                                      "reference_fidelity_mc.json"))
    parser.add_argument("--plans", nargs="*", help="rerun only these plans (by the start "
                        "of their names), keeping the others from --out")
    args = parser.parse_args(argv)
    import jax

    jax.config.update("jax_enable_x64", True)
    import uncertainty_jax as uj

    table = scenarios()
    plans, scen = {}, {}
    if args.plans:
        with open(args.out) as f:
            old = json.load(f)
        plans, scen = old["plans"], old["scenarios"]
    for seed, (pname, (vname, vel, dur)) in enumerate(PLANS.items()):
        if args.plans and not any(pname.startswith(p) for p in args.plans):
            continue
        names = [n for n, (p, _) in table.items() if p == pname]
        vehicle = make_vehicle(vname)
        plan = uj.Plan(np.asarray(vel, float), np.asarray(dur, float))
        start = time.perf_counter()
        print(pname, flush=True)
        frac, se, mean, cov = run_plan(vehicle, plan, [to_library(table[n][1]) for n in names],
                                       args.samples, 100 + seed, args.chunk)
        plans[pname] = {"mean": mean.tolist(), "cov": cov.tolist(),
                        "seconds": time.perf_counter() - start}
        for n, f, s in zip(names, frac, se):
            scen[n] = {"plan": pname, "pass": float(f), "se": float(s)}
            print(f"  {n:40s} {f:.4f} ± {s:.4f}", flush=True)
    write_json(args.out, {"environment": environment(np.float64), "samples": args.samples,
                          "dt": 0.01, "grid": GRID, "plans": plans, "scenarios": scen})


if __name__ == "__main__":
    main()
