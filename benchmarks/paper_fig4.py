"""Fig. 4 of the paper: cross-track std at the plan's end under parameter error, against
the number of evaluation points, for each quadrature rule and for Monte Carlo.

Set-up (§V): the three nonzero entries of b̂ ~ N(b, (20 %)²), W_ν = 10⁻⁵ I, plan (48);
each node has its own LQR gains and b̂_inv designed on (a, b̂). In the same run, a Python
loop over the 27 Gauss–Hermite nodes with python-control gains and scipy expm is timed.

    python benchmarks/paper_fig4.py            # writes results/paper_fig4.{json,png}
    python benchmarks/paper_fig4.py --quick
"""

from __future__ import annotations

import argparse
import os
import sys
import time

import numpy as np

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
from _common import environment, timed, write_json  # noqa: E402


def python_loop(nodes, weights, plan):
    """Per node: control.lqr gains, then scipy expm + Lyapunov moments; then aggregate."""
    import control
    import uncertainty_jax as uj
    from throughput import scipy_final

    a = np.diag([-0.0357, -0.3, -0.286])
    b = np.array([[0.0636, 0.0], [0.0, 0.05], [0.0, -0.156]])
    means, covs = [], []
    for z in np.asarray(nodes):
        bh = b.copy()
        bh[0, 0] *= 1 + 0.2 * z[0]
        bh[1, 1] *= 1 + 0.2 * z[1]
        bh[2, 1] *= 1 + 0.2 * z[2]
        big_a = np.block([[a, np.zeros((3, 3))], [np.eye(3), np.zeros((3, 3))]])
        big_a[4, 5] = 0.3  # S_ν([0.3, 0, 0])ᵀ
        k, _, _ = control.lqr(big_a, np.vstack([bh, np.zeros((3, 2))]), np.eye(6),
                              0.01 * np.eye(2))
        veh = uj.Vehicle(a, b, 1e-5 * np.eye(3), k,
                         np.array([[1 / bh[0, 0], 0, 0], [0, 0, 1 / bh[2, 1]]]))
        (m, c), = scipy_final(veh, np.asarray(plan.velocities)[None],
                              np.asarray(plan.durations)[None])
        means.append(m)
        covs.append(c)
    w = np.asarray(weights)
    means, covs = np.array(means), np.array(covs)
    mean = w @ means
    dev = means - mean
    return np.sqrt(np.einsum("n,n->", w, covs[:, 4, 4] + dev[:, 4] ** 2))


def figure(rows, mc, path):
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, (ax1, ax2) = plt.subplots(1, 2, figsize=(12, 4.6), constrained_layout=True)
    ref = [r for r in rows if r["rule"] == "gauss_hermite"][-1]["std"]
    for rule, style in [("gauss_hermite", "o-"), ("sparse_grid", "s-"), ("unscented", "D")]:
        sel = [r for r in rows if r["rule"] == rule]
        label = {"gauss_hermite": "Gauss–Hermite, full grid (n³)",
                 "sparse_grid": "Smolyak sparse grid", "unscented": "unscented (2d+1)"}[rule]
        ax1.plot([r["points"] for r in sel], [r["std"] for r in sel], style, label=label)
        ax2.loglog([r["points"] for r in sel], [r["seconds"] * 1e3 for r in sel], style,
                   label=label)
    ax1.errorbar([r["points"] for r in mc], [r["std_mean"] for r in mc],
                 yerr=[r["std_spread"] for r in mc], fmt="^", capsize=3, color="C3",
                 label="Monte Carlo (mean ± 1 s.d. over seeds)")
    ax2.loglog([r["points"] for r in mc], [r["seconds"] * 1e3 for r in mc], "^", color="C3",
               label="Monte Carlo")
    ax1.axhline(ref, color="k", lw=0.7, ls="--", label="Gauss–Hermite n = 6")
    ax1.set_xscale("log")
    ax1.set_xlabel("number of evaluation points")
    ax1.set_ylabel("std of cross-track error at t = 30 s (m)")
    ax1.set_title("Convergence under parameter error (cf. Fig. 4)")
    ax1.legend(fontsize=8)
    ax1.grid(alpha=0.3, which="both")
    ax2.set_xlabel("number of evaluation points")
    ax2.set_ylabel("compute time after compilation (ms)")
    ax2.set_title("Cost")
    ax2.legend(fontsize=8)
    ax2.grid(alpha=0.3, which="both")
    fig.savefig(path, dpi=130)
    plt.close(fig)
    print(f"wrote {path}")


def main(argv=None):
    parser = argparse.ArgumentParser(description=__doc__,
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--max-order", type=int, default=6)
    parser.add_argument("--max-level", type=int, default=5)
    parser.add_argument("--mc", type=int, nargs="+", default=[10, 30, 100, 300, 1000])
    parser.add_argument("--seeds", type=int, default=20, help="Monte Carlo repetitions")
    parser.add_argument("--repeat", type=int, default=5)
    parser.add_argument("--quick", action="store_true")
    here = os.path.join(os.path.dirname(os.path.abspath(__file__)), "results")
    parser.add_argument("--out", default=os.path.join(here, "paper_fig4.json"))
    parser.add_argument("--png", default=os.path.join(here, "paper_fig4.png"))
    args = parser.parse_args(argv)
    if args.quick:
        args.max_order, args.max_level, args.mc, args.seeds, args.repeat = 2, 2, [10], 2, 1

    import jax

    jax.config.update("jax_enable_x64", True)
    import uncertainty_jax as uj

    plan = uj.paper_plan()
    t_end = np.array([30.0])
    make = uj.towing_tank_estimated

    def run(nodes, weights):
        out = uj.propagate_uncertain(make, nodes, weights, plan, t_end)
        return out.cross_track_std[0]

    rows = []
    rules = [("gauss_hermite", n, uj.gauss_hermite(n, 3)) for n in range(1, args.max_order + 1)]
    rules += [("sparse_grid", lv, uj.sparse_grid(lv, 3)) for lv in range(1, args.max_level + 1)]
    rules += [("unscented", None, uj.unscented(3))]
    for rule, param, (nodes, weights) in rules:
        first, med = timed(lambda: run(nodes, weights), repeat=args.repeat)
        std = float(run(nodes, weights))
        rows.append({"rule": rule, "param": param, "points": int(nodes.shape[0]), "std": std,
                     "seconds": med, "compile_s": first - med})
        print(f"{rule:>14} {str(param):>4}: {nodes.shape[0]:4d} points, std {std:.6f} m, "
              f"{med * 1e3:8.2f} ms")

    mc = []
    for num in args.mc:
        vals, secs = [], []
        for seed in range(args.seeds):
            nodes, weights = uj.monte_carlo(jax.random.key(seed), num, 3)
            if seed == 0:
                timed(lambda: run(nodes, weights), repeat=1)  # compile for this size
            start = time.perf_counter()
            vals.append(float(run(nodes, weights)))
            secs.append(time.perf_counter() - start)
        mc.append({"points": num, "std_mean": float(np.mean(vals)),
                   "std_spread": float(np.std(vals)), "seconds": float(np.median(secs))})
        print(f"{'monte_carlo':>14} {num:5d} points: std {np.mean(vals):.6f} ± {np.std(vals):.6f}"
              f" m over {args.seeds} seeds, {np.median(secs) * 1e3:.2f} ms")

    order = min(3, args.max_order)
    nodes, weights = uj.gauss_hermite(order, 3)
    python_loop(nodes[:1], weights[:1] / weights[0], plan)  # imports and first-call costs
    start = time.perf_counter()
    loop_std = python_loop(nodes, weights, plan)
    loop_s = time.perf_counter() - start
    ours = [r for r in rows if r["rule"] == "gauss_hermite" and r["param"] == order][0]
    print(f"python loop (control.lqr + scipy), {order ** 3} nodes: {loop_s * 1e3:.1f} ms, std "
          f"{loop_std:.6f} m; propagate_uncertain {ours['seconds'] * 1e3:.2f} ms "
          f"({loop_s / ours['seconds']:.0f}x)")

    payload = {"benchmark": "paper_fig4", **environment(np.float64), "rules": rows,
               "monte_carlo": mc,
               "python_loop": {"points": order ** 3, "seconds": loop_s, "std": float(loop_std),
                               "speedup": loop_s / ours["seconds"]}}
    write_json(args.out, payload)
    try:
        figure(rows, mc, args.png)
    except ImportError:
        print("matplotlib not installed: no figure")


if __name__ == "__main__":
    main()
