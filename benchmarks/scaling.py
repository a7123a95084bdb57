"""How the cost of ``propagate`` grows with the batch, the maneuvers and the output times.

Three sweeps on random plans of the towing-tank vehicle (``_common.random_plans``), each
point timed after its own compilation (compile time recorded separately):

- batch sizes ``--batches`` (3 maneuvers, final-time moments);
- maneuvers per plan ``--maneuvers`` (``--sweep-batch`` plans, final-time moments);
- output times per plan ``--times`` (3 maneuvers, ``--sweep-batch`` plans, an even grid).

Writes JSON and, with matplotlib, a PNG of µs/plan against each swept size.

    python benchmarks/scaling.py            # writes benchmarks/results/scaling.{json,png}
    python benchmarks/scaling.py --quick
"""

from __future__ import annotations

import argparse
import os
import sys

import numpy as np

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
from _common import add_suite_args, environment, random_plans, setup_jax, timed, write_json  # noqa: E402


def plot(rows, path):
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, 3, figsize=(13, 4), constrained_layout=True)
    labels = {"batch": "plans per call", "maneuvers": "maneuvers per plan",
              "times": "output times per plan"}
    for ax, sweep in zip(axes, ("batch", "maneuvers", "times")):
        pts = [r for r in rows if r["sweep"] == sweep]
        x = [r[sweep] for r in pts]
        ax.loglog(x, [r["us_per_plan"] for r in pts], "o-", label="steady state")
        ax.set_xlabel(labels[sweep])
        ax.set_ylabel("µs per plan")
        ax.grid(True, which="both", alpha=0.3)
        ax.set_title(f"cost against {labels[sweep]}")
        if sweep != "batch":  # linear growth for reference, through the last point
            ax.loglog(x, [pts[-1]["us_per_plan"] * xi / x[-1] for xi in x], "k:",
                      label="linear growth")
        ax.legend()
    fig.suptitle("uncertainty_jax.propagate, towing-tank vehicle, random plans")
    fig.savefig(path, dpi=120)
    plt.close(fig)
    print(f"wrote {path}")


def main(argv=None):
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--batches", type=int, nargs="+",
                        default=[1, 10, 100, 1000, 10_000, 100_000])
    parser.add_argument("--maneuvers", type=int, nargs="+", default=[1, 2, 5, 10, 20, 50])
    parser.add_argument("--times", type=int, nargs="+", default=[1, 10, 100, 301, 1000])
    parser.add_argument("--sweep-batch", type=int, default=1000)
    add_suite_args(parser, "scaling")
    args = parser.parse_args(argv)
    if args.quick:
        args.batches, args.maneuvers, args.times = [1, 4], [1, 2], [1, 5]
        args.sweep_batch, args.repeat = 4, 2

    jax, jnp, dtype = setup_jax(args.dtype)
    import uncertainty_jax as uj

    vehicle = jax.tree_util.tree_map(lambda x: jnp.asarray(x, dtype), uj.towing_tank())
    rng = np.random.default_rng(0)
    rows = []

    def point(sweep, value, batch, m, k):
        vel, dur = random_plans(rng, batch, m)
        plan = uj.Plan(jnp.asarray(vel, dtype), jnp.asarray(dur, dtype))
        times = jnp.asarray(dur.sum(-1, keepdims=True) * np.linspace(0.0, 1.0, k)
                            if k > 1 else dur.sum(-1, keepdims=True), dtype)
        first, med = timed(lambda: uj.propagate(vehicle, plan, times), repeat=args.repeat)
        row = {"sweep": sweep, sweep: value, "batch": batch, "maneuvers_per_plan": m,
               "times_per_plan": k, "compile_s": max(0.0, first - med),
               "us_per_plan": med / batch * 1e6}
        rows.append(row)
        print(f"{sweep:>9} = {value:>6}: {row['us_per_plan']:10.2f} us/plan, "
              f"compile {row['compile_s']:.2f} s")

    for b in args.batches:
        point("batch", b, b, 3, 1)
    for m in args.maneuvers:
        point("maneuvers", m, args.sweep_batch, m, 1)
    for k in args.times:
        point("times", k, args.sweep_batch, 3, k)

    write_json(args.out, {"benchmark": "scaling", **environment(dtype), "results": rows})
    try:
        plot(rows, os.path.splitext(args.out)[0] + ".png")
    except ImportError:
        print("matplotlib is not installed: no plot")


if __name__ == "__main__":
    main()
