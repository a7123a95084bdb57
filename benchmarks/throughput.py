"""Batched ``propagate`` against a plain scipy per-plan loop (expm + Lyapunov).

Both are timed in the same run on the same random plans. The scipy loop costs the same
per plan whatever the batch, so it is timed on a subset (``--scipy-plans``) and quoted per
plan. A naive JAX version (``jax.scipy.linalg.expm`` of the augmented and Van Loan
matrices, vmapped) is timed too, for scale.

    python benchmarks/throughput.py            # full run, writes benchmarks/results/throughput.json
    python benchmarks/throughput.py --quick    # tiny sizes (what the tests run)
"""

from __future__ import annotations

import argparse
import os
import sys

import numpy as np

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
from _common import (add_suite_args, environment, numpy_error_dynamics, per_item_median,  # noqa: E402
                     random_plans, setup_jax, timed, write_json)


def scipy_final(vehicle, velocities, durations):
    """Final-time moments per plan: expm of [[A₀, d], [0, 0]]τ, and Q = X − Φ X Φᵀ with X
    the Lyapunov steady state (valid for a Hurwitz A₀)."""
    import scipy.linalg as sl

    dynamics, w = numpy_error_dynamics(vehicle)
    out = []
    for vel, dur in zip(velocities, durations):
        mean, cov = np.zeros(6), np.zeros((6, 6))
        for j, (nu, tau) in enumerate(zip(vel, dur)):
            a0, d = dynamics(nu)
            aug = np.zeros((7, 7))
            aug[:6, :6] = a0
            aug[:6, 6] = d
            e = sl.expm(aug * tau)
            phi = e[:6, :6]
            x = sl.solve_continuous_lyapunov(a0, -w)
            mean = phi @ mean + e[:6, 6]
            cov = phi @ cov @ phi.T + x - phi @ x @ phi.T
            if j + 1 < len(dur):
                mean[:3] -= vel[j + 1] - vel[j]
        out.append((mean, cov))
    return out


def naive_jax(vehicle, velocities, durations):
    """vmapped jax.scipy.linalg.expm per maneuver (augmented + Van Loan), for scale."""
    import jax
    import jax.numpy as jnp
    a, b, k = vehicle.damping, vehicle.input_matrix, vehicle.gains
    mismatch = a - b @ vehicle.feedforward_inverse @ vehicle.model_damping
    w = jnp.zeros((6, 6), a.dtype).at[:3, :3].set(vehicle.noise)

    def error_dynamics(vel):  # (27), (39), (43), written out for this baseline
        top = jnp.broadcast_to(jnp.concatenate([a - b @ k[:, :3], -b @ k[:, 3:]], -1),
                               vel.shape[:1] + (3, 6))
        u, v, r = vel[:, 0], vel[:, 1], vel[:, 2]
        zero = jnp.zeros_like(u)
        s_t = jnp.stack([jnp.stack([zero, r, -v], -1), jnp.stack([-r, zero, u], -1),
                         jnp.stack([zero, zero, zero], -1)], -2)  # S_ν(ν_r)ᵀ
        low = jnp.concatenate([jnp.broadcast_to(jnp.eye(3, dtype=a.dtype), s_t.shape), s_t],
                              -1)
        d = jnp.concatenate([vel @ mismatch.T, jnp.zeros_like(vel)], -1)
        return jnp.concatenate([top, low], -2), d

    def one(vel, dur):
        a0, d = error_dynamics(vel)
        mean, cov = jnp.zeros(6, a0.dtype), jnp.zeros((6, 6), a0.dtype)
        for j in range(vel.shape[0]):
            aug = jnp.zeros((7, 7), a0.dtype).at[:6, :6].set(a0[j]).at[:6, 6].set(d[j])
            e = jax.scipy.linalg.expm(aug * dur[j])
            vl = jnp.block([[-a0[j], w], [jnp.zeros((6, 6), a0.dtype), a0[j].T]])
            f = jax.scipy.linalg.expm(vl * dur[j])
            phi = e[:6, :6]
            mean = phi @ mean + e[:6, 6]
            cov = phi @ cov @ phi.T + f[6:, 6:].T @ f[:6, 6:]
            if j + 1 < vel.shape[0]:
                mean = mean.at[:3].add(-(vel[j + 1] - vel[j]))
        return mean, cov

    return jax.jit(jax.vmap(one))


def main(argv=None):
    parser = argparse.ArgumentParser(description=__doc__,
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--batches", type=int, nargs="+", default=[1, 10, 100, 1000, 10000])
    parser.add_argument("--times", type=int, default=301, help="output times per plan")
    parser.add_argument("--times-batch", type=int, default=1000,
                        help="plans in the many-output-times case")
    parser.add_argument("--scipy-plans", type=int, default=300)
    add_suite_args(parser, "throughput")
    args = parser.parse_args(argv)
    if args.quick:
        args.batches, args.times, args.times_batch, args.scipy_plans, args.repeat = (
            [1, 8], 11, 4, 4, 2)

    jax, jnp, dtype = setup_jax(args.dtype)
    import uncertainty_jax as uj

    vehicle = jax.tree_util.tree_map(lambda x: jnp.asarray(x, dtype), uj.towing_tank())
    rng = np.random.default_rng(0)

    # scipy per-plan loop, final-time moments.
    vel, dur = random_plans(rng, args.scipy_plans)
    scipy_us = 1e6 * per_item_median(lambda lo, hi: scipy_final(vehicle, vel[lo:hi], dur[lo:hi]),
                                     args.scipy_plans)
    ref = scipy_final(vehicle, vel, dur)
    ours = uj.propagate(vehicle, uj.Plan(vel.astype(dtype), dur.astype(dtype)),
                        dur.sum(-1, keepdims=True).astype(dtype))
    err = max(np.max(np.abs(np.asarray(ours.cov[i, 0]) - c)) / np.max(np.abs(c))
              for i, (_, c) in enumerate(ref))
    print(f"scipy loop: {scipy_us:.1f} us/plan; propagate vs scipy max rel. cov diff {err:.2e}")

    rows = []
    for batch in args.batches:
        vel, dur = random_plans(rng, batch)
        plan = uj.Plan(jnp.asarray(vel, dtype), jnp.asarray(dur, dtype))
        t_end = jnp.asarray(dur.sum(-1, keepdims=True), dtype)
        first, med = timed(lambda: uj.propagate(vehicle, plan, t_end), repeat=args.repeat)
        naive = naive_jax(vehicle, plan.velocities, plan.durations)
        n_first, n_med = timed(lambda: naive(plan.velocities, plan.durations),
                               repeat=args.repeat)
        row = {
            "case": "final_time", "batch": batch, "compile_s": first - med,
            "us_per_plan": med / batch * 1e6, "scipy_us_per_plan": scipy_us,
            "speedup_vs_scipy": scipy_us / (med / batch * 1e6),
            "naive_jax_us_per_plan": n_med / batch * 1e6,
            "speedup_vs_naive_jax": n_med / med,
        }
        rows.append(row)
        print(f"final time, batch {batch:>6}: {row['us_per_plan']:9.2f} us/plan, "
              f"{row['speedup_vs_scipy']:8.1f}x scipy loop, naive JAX "
              f"{row['naive_jax_us_per_plan']:8.2f} us/plan; compile {row['compile_s']:.2f} s")

    # Many output times per plan.
    batch = args.times_batch
    vel, dur = random_plans(rng, batch)
    plan = uj.Plan(jnp.asarray(vel, dtype), jnp.asarray(dur, dtype))
    frac = np.linspace(0.0, 1.0, args.times)
    times = jnp.asarray(dur.sum(-1, keepdims=True) * frac, dtype)
    first, med = timed(lambda: uj.propagate(vehicle, plan, times), repeat=args.repeat)
    row = {"case": f"{args.times}_times", "batch": batch, "times": args.times,
           "compile_s": first - med, "us_per_plan": med / batch * 1e6}
    rows.append(row)
    print(f"{args.times} times, batch {batch}: {row['us_per_plan']:.2f} us/plan")

    write_json(args.out, {"benchmark": "throughput", **environment(dtype),
                          "scipy_max_rel_cov_diff": float(err), "results": rows})


if __name__ == "__main__":
    main()
