"""Cost of the gradient of a scalar risk objective against the forward pass.

Two objectives, each differentiated with ``jax.grad`` with respect to all reference
velocities (and durations) of a batch of plans, jitted, against the same jitted forward
pass in the same run (and checked against a central difference along a random direction
of the durations):

- **moments**: the sum over ``--batch`` random plans of the final cross-track variance
  (``propagate``, final time);
- **risk**: the sum over ``--risk-batch`` perturbed copies of plan (48) of
  ``log(1 − P_pass)`` against the Table I wall (``pass_probability``, ``log_failure``).

The goal of issue 6: gradient at most 4× the forward cost. Compile times are reported
separately.

    python benchmarks/gradient.py            # writes benchmarks/results/gradient.json
    python benchmarks/gradient.py --quick
"""

from __future__ import annotations

import argparse
import os
import sys

import numpy as np

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
from _common import add_suite_args, environment, random_plans, setup_jax, timed, write_json  # noqa: E402
from paper_table1 import WALL  # noqa: E402


def main(argv=None):
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--batch", type=int, default=10_000)
    parser.add_argument("--risk-batch", type=int, default=256)
    add_suite_args(parser, "gradient")
    args = parser.parse_args(argv)
    if args.quick:
        args.batch, args.risk_batch, args.repeat = 8, 2, 2

    jax, jnp, dtype = setup_jax(args.dtype)
    import uncertainty_jax as uj

    vehicle = jax.tree_util.tree_map(lambda x: jnp.asarray(x, dtype), uj.towing_tank())
    rng = np.random.default_rng(0)
    rows = []

    def compare(name, objective, vel, dur, batch):
        forward = jax.jit(objective)
        grad = jax.jit(jax.grad(objective, argnums=(0, 1)))
        f_first, f_med = timed(lambda: forward(vel, dur), repeat=args.repeat)
        g_first, g_med = timed(lambda: grad(vel, dur), repeat=args.repeat)
        gv, gd = grad(vel, dur)
        # The gradient is checked, not only timed: a central difference along a random
        # direction of the durations.
        step = 1e-5 * jnp.asarray(np.random.default_rng(7).standard_normal(dur.shape), dtype)
        fd = float(forward(vel, dur + step) - forward(vel, dur - step)) / 2.0
        directional = float(jnp.sum(gd * step))
        fd_err = abs(fd - directional) / max(abs(fd), 1e-300)
        row = {"objective": name, "batch": batch,
               "forward_us_per_plan": f_med / batch * 1e6,
               "grad_us_per_plan": g_med / batch * 1e6, "grad_over_forward": g_med / f_med,
               "forward_compile_s": f_first - f_med, "grad_compile_s": g_first - g_med,
               "grad_finite": bool(np.all(np.isfinite(gv)) and np.all(np.isfinite(gd))),
               "grad_fd_rel_err": fd_err}
        rows.append(row)
        print(f"{name:>8}: forward {row['forward_us_per_plan']:9.2f} us/plan, grad "
              f"{row['grad_us_per_plan']:9.2f} us/plan = {row['grad_over_forward']:.2f}x "
              f"(compile {row['forward_compile_s']:.1f} s / {row['grad_compile_s']:.1f} s)")

    vel, dur = random_plans(rng, args.batch)
    vel, dur = jnp.asarray(vel, dtype), jnp.asarray(dur, dtype)

    pick = jnp.zeros((6, 6), dtype).at[4, 4].set(1.0)  # the cross-track variance

    def moments_objective(vel, dur):
        end = jnp.sum(dur, -1, keepdims=True)
        out = uj.propagate(vehicle, uj.Plan(vel, dur), end, squarings=10)
        # A masked sum, not an index: the transpose of a gather is a scatter that XLA
        # constant-folds at length for big batches.
        return jnp.sum(out.cov * pick)

    compare("moments", moments_objective, vel, dur, args.batch)

    base = uj.paper_plan()
    n = args.risk_batch
    vel = jnp.asarray(np.asarray(base.velocities) * rng.uniform(0.9, 1.1, (n, 3, 1)), dtype)
    dur = jnp.asarray(np.asarray(base.durations) * rng.uniform(0.95, 1.05, (n, 3)), dtype)
    wall = uj.Segment(jnp.asarray(WALL[0], dtype), jnp.asarray(WALL[1], dtype))

    def risk_objective(vel, dur):
        return jnp.sum(uj.pass_probability(vehicle, uj.Plan(vel, dur), [wall],
                                           log_failure=True))

    compare("risk", risk_objective, vel, dur, n)
    write_json(args.out, {"benchmark": "gradient", **environment(dtype), "results": rows})


if __name__ == "__main__":
    main()
