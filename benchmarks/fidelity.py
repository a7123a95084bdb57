"""Fidelity against the nonlinear plant: P_pass and the moments of the paper's
linearisation (``linearization="reference"``) and of the default (``"mean"``, the
extended propagation), each against nonlinear Monte Carlo.

The truth is ``results/reference_fidelity_mc.json`` (``fidelity_mc.py``: 40 000 paths
per plan, stochastic Heun at dt = 0.01 s). Three P_pass columns separate the errors:

- ``paper``: Rice on the paper's moments (linearised about the reference);
- ``default``: Rice on the extended moments (what ``pass_probability`` returns), whose
  rates take the position's third cumulants (the Edgeworth law);
- ``Gaussian law``: the same moments and instants with the rates of a Gaussian law
  (the default before 2026-12-21), from the library's internals;
- ``MC moments``: Rice on the Monte Carlo *sample* moments, so that ``MC moments − MC``
  is the estimator's own error and ``default − MC moments`` the error of the moments.

It also times ``pass_probability`` with either linearisation on one batch, interleaved.

    python benchmarks/fidelity.py            # writes results/fidelity.json
    python benchmarks/fidelity.py --quick    # three scenarios, a small batch (tests)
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


def gaussian_law(vehicle, plan, obstacles):
    """The default's P_pass with the Gaussian law of the rates: the same knots, instants
    and moments, without the third cumulants."""
    import jax.numpy as jnp

    from uncertainty_jax import _risk
    from uncertainty_jax._obstacles import cast_obstacles
    from uncertainty_jax._nodes import DEFAULT_NODES, DEFAULT_STEPS

    vel, dur = jnp.asarray(plan.velocities), jnp.asarray(plan.durations)
    parts, result = _risk._knot_process(vehicle, vel, dur, jnp.zeros(6), jnp.zeros((6, 6)),
                                        (12, 12), DEFAULT_STEPS, "mean")
    assert int(result) == 0
    return float(_risk._estimate(parts[:4], cast_obstacles(obstacles, vel.dtype), "adaptive",
                                 DEFAULT_NODES["adaptive"], "rice", False))


class _SampleMoments:
    def __init__(self, mean, cov, reference):
        self.mean, self.cov, self.reference = mean, cov, reference


def moment_errors(uj, vehicle, plan, truth):
    """Largest cross-track mean error (m) and std error (relative) over t > 0."""
    mean, cov = np.asarray(truth["mean"]), np.asarray(truth["cov"])
    times = np.linspace(0.0, float(plan.total_duration), mean.shape[0])
    out = {}
    for lin in ("reference", "mean"):
        m = uj.propagate(vehicle, plan, times, linearization=lin)
        std = np.asarray(m.cross_track_std)[1:]
        out[lin] = {"mean_error_m": float(np.max(np.abs(np.asarray(m.mean)[:, 4] - mean[:, 4]))),
                    "std_error_rel": float(np.max(np.abs(std / np.sqrt(cov[1:, 4, 4]) - 1)))}
    return out


def interleaved(fns, repeat):
    """Median seconds of each function, called alternately after one warm-up call."""
    import jax

    for fn in fns.values():
        jax.block_until_ready(fn())
    runs = {k: [] for k in fns}
    for _ in range(repeat):
        for k, fn in fns.items():
            start = time.perf_counter()
            jax.block_until_ready(fn())
            runs[k].append(time.perf_counter() - start)
    return {k: float(np.median(v)) for k, v in runs.items()}


def main(argv=None):
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--quick", action="store_true", help="three scenarios, small batch")
    parser.add_argument("--batch", type=int, default=1000)
    parser.add_argument("--repeat", type=int, default=7)
    parser.add_argument("--truth", default=os.path.join(HERE, "results",
                                                        "reference_fidelity_mc.json"))
    parser.add_argument("--out", default=os.path.join(HERE, "results", "fidelity.json"))
    args = parser.parse_args(argv)
    import jax

    jax.config.update("jax_enable_x64", True)
    import uncertainty_jax as uj

    with open(args.truth) as f:
        truth = json.load(f)
    table = scenarios()
    names = list(table)[:3] if args.quick else list(table)
    rows, moments = [], {}
    for name in names:
        pname, obs = table[name]
        vname, vel, dur = PLANS[pname]
        vehicle = make_vehicle(vname)
        plan = uj.Plan(np.asarray(vel, float), np.asarray(dur, float))
        lib = to_library(obs)
        t = truth["scenarios"][name]
        pm = truth["plans"][pname]
        grid = np.linspace(0.0, float(plan.total_duration), len(pm["mean"]))
        sample = _SampleMoments(np.asarray(pm["mean"]), np.asarray(pm["cov"]),
                                uj.propagate(vehicle, plan, grid).reference)
        row = {"scenario": name, "plan": pname, "vehicle": vname,
               "paper": float(uj.pass_probability(vehicle, plan, lib,
                                                  linearization="reference")),
               "default": float(uj.pass_probability(vehicle, plan, lib)),
               "gaussian_law": gaussian_law(vehicle, plan, lib),
               "mc_moments": float(uj.pass_probability_from_moments(sample, plan, lib)),
               "mc": t["pass"], "mc_se": t["se"]}
        row["ok"] = bool(abs(row["default"] - row["mc"]) <= 0.01
                         and row["default"] - row["mc"] <= 2 * row["mc_se"])
        rows.append(row)
        if pname not in moments:
            moments[pname] = moment_errors(uj, vehicle, plan, pm)
        print(f"{name:38s} paper {row['paper']:.4f} default {row['default']:.4f} "
              f"Gaussian law {row['gaussian_law']:.4f} "
              f"MC-moments {row['mc_moments']:.4f} | MC {row['mc']:.4f} ± {row['mc_se']:.4f}"
              f" | default − MC {row['default'] - row['mc']:+.4f}", flush=True)
    for pname, err in moments.items():
        print(f"{pname:32s} " + "  ".join(
            f"{lin}: mean {e['mean_error_m'] * 1e3:.1f} mm, std {100 * e['std_error_rel']:.2f} %"
            for lin, e in err.items()))

    # Cost: the same batch through both linearisations, interleaved.
    vehicle = uj.towing_tank()
    rng = np.random.default_rng(0)
    n = 64 if args.quick else args.batch
    vel = np.stack([rng.uniform(0.2, 0.4, (n, 3)), np.zeros((n, 3)),
                    rng.uniform(-0.3, 0.3, (n, 3))], -1)
    dur = rng.uniform(5.0, 12.0, (n, 3))
    plans = uj.Plan(vel, dur)
    obstacles = [uj.Segment([4.48, 0.0], [4.48, 2.5]),
                 uj.Polygon([[3.55, 0.9], [4.12, 1.2], [3.55, 1.5]])]
    fns = {lin: (lambda lin=lin: uj.pass_probability(vehicle, plans, obstacles,
                                                     linearization=lin))
           for lin in ("reference", "mean")}
    # The default when the fidelity issue was filed (its cost target: the default at
    # most 1.5× this): the paper's linearisation on 301 even times.
    fns["reference, 301 even times"] = lambda: uj.pass_probability(
        vehicle, plans, obstacles, linearization="reference", placement="uniform",
        num_times=301)
    fns["propagate final time"] = lambda: uj.propagate(vehicle, plans,
                                                       dur.sum(-1, keepdims=True)).cov
    med = interleaved(fns, 2 if args.quick else args.repeat)
    cost = {"plans": n, "obstacles": 2, "median_s": med,
            "mean_over_reference": med["mean"] / med["reference"],
            "mean_over_filed_default": med["mean"] / med["reference, 301 even times"]}
    print(f"pass_probability, {n} plans, 2 obstacles: reference {med['reference'] * 1e6 / n:.0f}"
          f" µs/plan, mean {med['mean'] * 1e6 / n:.0f} µs/plan "
          f"(ratio {cost['mean_over_reference']:.2f}); reference on 301 even times "
          f"{med['reference, 301 even times'] * 1e6 / n:.0f} µs/plan (the default over it "
          f"{cost['mean_over_filed_default']:.2f}); final-time propagate "
          f"{med['propagate final time'] * 1e6 / n:.1f} µs/plan", flush=True)
    write_json(args.out, {"environment": environment(np.float64),
                          "mc_samples": truth["samples"], "rows": rows, "moments": moments,
                          "cost": cost})
    return rows, moments, cost


if __name__ == "__main__":
    main()
