"""Table I of the paper, and Figs. 2-3: P_pass of a wall along plan (48), analytic against
Monte Carlo of the nonlinear plant with 10 / 100 / 1000 runs, with compute times.

The paper does not give the wall's position. We use the vertical segment
X = 4.48 m, 0 <= Y <= 2.5 m, just beyond the turn: the mean path swings out to
X ≈ 4.37 m there (the vehicle is underactuated in sway). The paper's values are quoted
beside ours.

- Analytic: :func:`uncertainty_jax.pass_probability` (default estimator), one plan,
  jitted; the time is the median of repeated calls after compilation.
- Monte Carlo: :func:`uncertainty_jax.simulate` at the paper's 0.1 s step, outputs every
  0.1 s. "P_pass (statistics)": the same estimator applied to the sample mean and
  covariance. "Trajectories": paths that touch nothing (``Samples.pass_fraction``).
  Times include the simulation and both estimates, after compilation.
- References: Monte Carlo of the linearised model (numpy, 10⁵ paths, dt = 0.01 s), the
  estimator's exact target; and of the nonlinear plant with 10⁵ paths at dt = 0.01 s.

    python benchmarks/paper_table1.py          # writes results/paper_table1.{json,png}
    python benchmarks/paper_table1.py --quick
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
from _common import environment, timed, write_json  # noqa: E402

WALL = ([4.48, 0.0], [4.48, 2.5])
PAPER = {"analytic": (0.8890, 0.026), 10: (0.8191, "8/10", 1.74),
         100: (0.9021, "90/100", 15.9), 1000: (0.8636, "860/1000", 158.0)}


def main(argv=None):
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--quick", action="store_true", help="small reference runs")
    parser.add_argument("--reference-samples", type=int, default=100_000)
    parser.add_argument("--out", default=os.path.join(HERE, "results", "paper_table1.json"))
    args = parser.parse_args(argv)
    ref_samples = 2000 if args.quick else args.reference_samples

    import jax

    jax.config.update("jax_enable_x64", True)
    import uncertainty_jax as uj
    from _reference import linear_pass_mc

    vehicle, plan = uj.towing_tank(), uj.paper_plan()
    wall = uj.Segment(*WALL)
    times = np.linspace(0.0, 30.0, 301)

    # The paper's method: moments linearised about the reference.
    analytic = jax.jit(lambda p: uj.pass_probability(vehicle, p, [wall],
                                                     linearization="reference"))
    first, steady = timed(lambda: analytic(plan), repeat=20)
    p_analytic = float(analytic(plan))
    moments = uj.propagate(vehicle, plan, times)

    def mc(runs, key):
        s = uj.simulate(vehicle, plan, times, key, runs, dt=0.1)
        mean, cov = s.statistics()
        stats = uj.pass_probability_from_moments(
            type("M", (), {"mean": mean, "cov": cov, "reference": moments.reference})(),
            plan, [wall], linearization="reference")
        return s, stats, s.pass_fraction([wall])

    rows = []
    samples = {}
    for runs in (10, 100, 1000):
        key = jax.random.key(runs)
        jax.block_until_ready(mc(runs, key)[1:])  # compile
        durations = []
        for rep in range(3):
            start = time.perf_counter()
            s, stats, count = jax.block_until_ready(mc(runs, jax.random.fold_in(key, rep)))
            durations.append(time.perf_counter() - start)
        samples[runs] = s
        passed = int(round(float(count) * runs))
        rows.append({"runs": runs, "p_statistics": float(stats), "passed": passed,
                     "seconds": float(np.median(durations))})

    start = time.perf_counter()
    lin, lin_se = linear_pass_mc(vehicle, plan.velocities, plan.durations,
                                 [("segment",) + WALL], ref_samples, 0.01, seed=11)
    t_lin = time.perf_counter() - start
    non, chunks = 0.0, max(1, ref_samples // 10000)
    start = time.perf_counter()
    for c in range(chunks):
        n = ref_samples // chunks
        s = uj.simulate(vehicle, plan, np.linspace(0, 30, 601), jax.random.key(100 + c), n,
                        dt=0.01)
        non += float(s.pass_fraction([wall])) * n
    non /= (ref_samples // chunks) * chunks
    non_se = np.sqrt(non * (1 - non) / ref_samples)
    t_non = time.perf_counter() - start

    mc1000 = rows[-1]["seconds"]
    print("Table I: probability of passing the wall X = 4.48 m, 0 <= Y <= 2.5 m")
    print(f"{'':26s}{'ours':>22s}{'paper':>22s}")
    print(f"{'Analytic  P_pass':26s}{p_analytic:22.4f}{PAPER['analytic'][0]:22.4f}")
    print(f"{'          time (s)':26s}{steady:22.2e}{PAPER['analytic'][1]:22.3f}")
    for r in rows:
        p = PAPER[r["runs"]]
        print(f"{'MC ' + str(r['runs']) + '  P_pass (statistics)':26s}"
              f"{r['p_statistics']:22.4f}{p[0]:22.4f}")
        print(f"{'        trajectories':26s}{str(r['passed']) + '/' + str(r['runs']):>22s}"
              f"{p[1]:>22s}")
        print(f"{'        time (s)':26s}{r['seconds']:22.3f}{p[2]:22.2f}")
    print(f"linear-model MC ({ref_samples} paths, dt 0.01): {lin:.4f} ± {lin_se:.4f}")
    print(f"nonlinear MC ({ref_samples} paths, dt 0.01): {non:.4f} ± {non_se:.4f}")
    print(f"speed-up of the analytic P_pass over MC-1000: {mc1000 / steady:.0f}x "
          f"(paper: {PAPER[1000][2] / PAPER['analytic'][1]:.0f}x)")

    png = os.path.splitext(args.out)[0] + ".png"
    import matplotlib

    matplotlib.use("Agg")  # a script: write the file, no window
    import matplotlib.pyplot as plt

    fig = uj.plot_corridor(moments, times, samples=samples[100], obstacles=[wall],
                           title="Plan (48), 1σ corridor and 100 Monte Carlo paths")
    fig.savefig(png, dpi=120)
    plt.close(fig)
    print(f"wrote {png}")
    write_json(args.out, {
        "environment": environment(np.float64), "wall": WALL,
        "analytic": {"p_pass": p_analytic, "seconds": steady, "first_call_seconds": first},
        "monte_carlo": rows, "paper": {str(k): v for k, v in PAPER.items()},
        "linear_mc": {"p_pass": lin, "se": lin_se, "samples": ref_samples,
                      "seconds": t_lin},
        "nonlinear_mc_fine": {"p_pass": non, "se": float(non_se), "samples": ref_samples,
                              "seconds": t_non},
        "speedup_vs_mc1000": mc1000 / steady,
    })
    return p_analytic, rows


if __name__ == "__main__":
    main()
