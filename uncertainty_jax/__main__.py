"""``python -m uncertainty_jax``: the paper's Section V example, out of the box.

Prints the cross-track mean and standard deviation along plan (48) and writes the 1σ
corridor (Figs. 2-3) as a PNG when matplotlib is installed. Runs in float64.
"""

from __future__ import annotations

import argparse
import sys
import time

import numpy as np


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(prog="python -m uncertainty_jax", description=__doc__,
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--times", type=int, default=301,
                        help="number of evenly spaced output times (default 301)")
    parser.add_argument("--every", type=float, default=2.0,
                        help="print one table row every this many seconds (default 2)")
    parser.add_argument("--png", default="paper_example.png",
                        help="where to write the figure (default paper_example.png)")
    parser.add_argument("--no-plot", action="store_true", help="do not write the figure")
    args = parser.parse_args(argv)
    if args.times < 2:
        parser.error("--times must be at least 2")

    import jax

    with jax.enable_x64(True):
        import uncertainty_jax as uj

        vehicle = uj.towing_tank()
        plan = uj.paper_plan()
        times = np.linspace(0.0, float(plan.total_duration), args.times)
        out = uj.propagate(vehicle, plan, times)
        jax.block_until_ready(out)
        start = time.perf_counter()
        out = uj.propagate(vehicle, plan, times)
        jax.block_until_ready(out)
        elapsed = time.perf_counter() - start

        k = np.asarray(vehicle.gains)
        print("uncertainty_jax: Greytak & Hover (ICRA 2009), Section V example")
        print("vehicle: towing tank (46), W_nu = 1e-3 I, LQR Q = I6, R = 0.01 I2 at u = 0.3 m/s")
        print("K =", np.array2string(k, precision=2, suppress_small=True).replace("\n", "\n    "))
        print("plan (48): 10 s straight, 10 s turn at 0.25 rad/s, 10 s straight, at 0.3 m/s")
        print()
        print(f"{'t (s)':>7} {'X_r (m)':>9} {'Y_r (m)':>9} {'mean y_e (m)':>13} "
              f"{'std y_e (m)':>12}")
        mean = np.asarray(out.mean[:, 4])
        std = np.asarray(out.cross_track_std)
        ref = np.asarray(out.reference)
        step = max(1, int(round(args.every / (times[1] - times[0]))))
        for i in list(range(0, len(times), step)) + ([len(times) - 1] if (len(times) - 1) % step else []):
            print(f"{times[i]:7.2f} {ref[i, 0]:9.3f} {ref[i, 1]:9.3f} {mean[i]:13.5f} {std[i]:12.5f}")
        print()
        print(f"{len(times)} output times in {elapsed * 1e3:.2f} ms (after compilation)")

        # Table I: the wall is our choice (the paper does not give its position).
        wall = uj.Segment([4.48, 0.0], [4.48, 2.5])
        p_pass = float(uj.pass_probability(vehicle, plan, [wall]))
        p_paper = float(uj.pass_probability(vehicle, plan, [wall], linearization="reference"))
        print(f"P_pass of the wall X = 4.48 m, 0 <= Y <= 2.5 m (cf. Table I): {p_pass:.4f} "
              f"(linearised about the mean path; the paper's linearisation: {p_paper:.4f})")

        if not args.no_plot:
            try:
                import matplotlib

                matplotlib.use("Agg")  # a script: write the file, no window
                import matplotlib.pyplot as plt

                fig = uj.plot_corridor(out, times, obstacles=[wall],
                                       title="Plan (48) with its 1σ corridor (cf. Fig. 2)")
                fig.savefig(args.png, dpi=120)
                plt.close(fig)
                print(f"wrote {args.png}")
            except ImportError:
                print("matplotlib is not installed: no figure (pip install 'uncertainty_jax[plot]')")
    return 0


if __name__ == "__main__":
    sys.exit(main())
