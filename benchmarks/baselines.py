"""The closed form against the ways people get the same statistics today, in one run.

On the same random 3-maneuver plans of the towing-tank vehicle (see ``_common``):

- **propagate**: batched, jitted ``uncertainty_jax.propagate`` on ``--batch`` plans;
- **scipy loop**: per plan and maneuver ``scipy.linalg.expm`` + Lyapunov (``throughput``);
- **solve_ivp**: the mean and variance ODEs (40), (32) integrated per plan with
  ``scipy.integrate.solve_ivp`` (DOP853, rtol 1e-9), the "direct numerical integration"
  the paper replaces;
- **Monte Carlo**: ``uncertainty_jax.simulate`` of the nonlinear plant, ``--mc-runs`` runs
  per plan at dt = 0.01 s (jitted, after compilation), the paper's baseline.

Each case has final-time moments and ``--times`` output times per plan. The roofline
block times a large float GEMM as this machine's attainable peak and states the
floating-point work per plan of ``propagate`` (counted from the algorithm, see the
README), so that the fraction of peak reached can be read off. The floors block measures
XLA's rate for one batched 6x6 product and for writing the output, and from them the
least time that ``propagate``'s products and output could take here (``floors``).

    python benchmarks/baselines.py            # writes benchmarks/results/baselines.json
    python benchmarks/baselines.py --quick
"""

from __future__ import annotations

import argparse
import os
import sys

import numpy as np

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
from _common import (add_suite_args, environment, numpy_error_dynamics, per_item_median,  # noqa: E402
                     random_plans, setup_jax, timed, write_json)
from throughput import scipy_final  # noqa: E402


def ode_final(vehicle, vel, dur, times, rtol=1e-9):
    """solve_ivp of ė = A₀e + d, Σ̇ = A₀Σ + ΣA₀ᵀ + W per maneuver, with the jump (44)."""
    import scipy.integrate as si

    dynamics, w = numpy_error_dynamics(vehicle)
    y = np.zeros(42)
    ends = np.cumsum(dur)
    # A time on a boundary belongs to the maneuver that ends there, as in propagate.
    which = np.clip(np.searchsorted(ends, times, side="left"), 0, len(dur) - 1)
    out = np.zeros((len(times), 42))
    for j, (nu, tau) in enumerate(zip(vel, dur)):
        a0, d = dynamics(nu)

        def rhs(_, y, a0=a0, d=d):
            s = y[6:].reshape(6, 6)
            return np.r_[a0 @ y[:6] + d, (a0 @ s + s @ a0.T + w).ravel()]

        sol = si.solve_ivp(rhs, (0.0, tau), y, method="DOP853", rtol=rtol, atol=1e-14,
                           dense_output=True)
        inside = which == j
        if inside.any():
            local = np.clip(times[inside] - (ends[j] - tau), 0.0, tau)
            out[inside] = sol.sol(local).T
        y = sol.y[:, -1].copy()
        if j + 1 < len(dur):
            y[:3] -= vel[j + 1] - vel[j]
    return out


def flops_final_time(num_maneuvers, squarings, degree_q, degree_p):
    """Floating-point work of ``propagate`` per plan, final-time moments, counted from
    the algorithm (``_transition``): per operator two Horner loops of ``degree_q - 1``
    and ``degree_p - 1`` steps of one 6x6 product, one more product, and ``squarings``
    doublings of three products; per maneuver a congruence (two products) for the
    chaining. A 6x6 product is 2·6³ = 432 flops; vector and elementwise work is ignored
    (a few percent)."""
    per_operator = (degree_q - 1) + (degree_p - 1) + 1 + 3 * squarings
    return (num_maneuvers * per_operator + 2 * num_maneuvers) * 432


def products_many_times(num_maneuvers, num_times, s_full, s_step, degree_q, degree_p):
    """6x6 products of ``propagate`` per plan for ``num_times`` evenly spaced times:
    whole-maneuver operators for all but the last maneuver, two operators per maneuver
    for the spacing and the first time after its start, and per time one congruence
    (two products); the chaining adds two per maneuver."""
    def per(s):
        return (degree_q - 1) + (degree_p - 1) + 1 + 3 * s
    return ((num_maneuvers - 1) * per(s_full) + 2 * num_maneuvers * per(s_step)
            + 2 * num_times + 2 * num_maneuvers)


def floors(jax, jnp, dtype, batch, times, repeat):
    """What XLA on this device can do for the two pieces that ``propagate`` is made of,
    measured apart from it:

    - ``product_ns``: one batched 6x6 product per plan, as the library writes it
      (a broadcast-reduce, as in ``_linalg.mm``, in a Horner-like loop of 20 steps over ``batch`` matrices);
    - ``fill_gbps``: the rate of writing a fresh array of the size of the many-times
      output, (batch, times, 6, 6).

    Multiplying the product count of the algorithm by ``product_ns``, and the output size
    by the fill rate, gives a floor on ``propagate``'s cost on this device with XLA: the
    time that the products and the output alone take, with no other work at all."""
    def mm(x, y):  # as the library writes its products: a fused broadcast-reduce
        return jnp.sum(x[..., :, :, None] * y[..., None, :, :], axis=-2)

    steps = 20
    rng = np.random.default_rng(1)
    a = jnp.asarray(0.1 * rng.standard_normal((batch, 6, 6)), dtype)
    eye = jnp.eye(6, dtype=dtype)

    @jax.jit
    def chain(a):
        return jax.lax.fori_loop(0, steps, lambda i, p: eye + mm(a, p) / (steps - i), a)

    _, t_chain = timed(lambda: chain(a), repeat=repeat)
    shape = (batch, times, 6, 6)
    fill = jax.jit(lambda x: jnp.broadcast_to(x, shape) + 0.0)
    one = jnp.ones((6, 6), dtype)
    _, t_fill = timed(lambda: fill(one), repeat=repeat)
    nbytes = float(np.prod(shape)) * jnp.dtype(dtype).itemsize
    return {"product_ns": t_chain / (steps * batch) * 1e9, "fill_gbps": nbytes / t_fill / 1e9,
            "output_bytes_per_plan_many_times": nbytes / batch}


def main(argv=None):
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--batch", type=int, default=10_000, help="plans for propagate")
    parser.add_argument("--times", type=int, default=301, help="output times per plan")
    parser.add_argument("--scipy-plans", type=int, default=200)
    parser.add_argument("--ode-plans", type=int, default=20)
    parser.add_argument("--mc-plans", type=int, default=3)
    parser.add_argument("--mc-runs", type=int, default=1000)
    add_suite_args(parser, "baselines")
    args = parser.parse_args(argv)
    if args.quick:
        args.batch, args.times, args.scipy_plans, args.ode_plans = 16, 11, 3, 2
        args.mc_plans, args.mc_runs, args.repeat = 1, 20, 2

    jax, jnp, dtype = setup_jax(args.dtype)
    import uncertainty_jax as uj
    # The algorithm's static choices, for the floor analysis (internal, non-underscore).
    from uncertainty_jax._batching import host_squarings
    from uncertainty_jax._transition import taylor_degree

    vehicle = jax.tree_util.tree_map(lambda x: jnp.asarray(x, dtype), uj.towing_tank())
    vel, dur = random_plans(np.random.default_rng(0), args.batch)
    plan = uj.Plan(jnp.asarray(vel, dtype), jnp.asarray(dur, dtype))
    total = dur.sum(-1, keepdims=True)
    grid = total * np.linspace(0.0, 1.0, args.times)
    rows = {}

    # The closed form, batched.
    for case, times in (("final_time", total), ("many_times", grid)):
        t = jnp.asarray(times, dtype)
        first, med = timed(lambda: uj.propagate(vehicle, plan, t), repeat=args.repeat)
        rows[case] = {"propagate_us_per_plan": med / args.batch * 1e6,
                      "propagate_compile_s": first - med}

    # scipy expm + Lyapunov loop (final time only; its cost is per maneuver).
    n = min(args.scipy_plans, args.batch)
    rows["final_time"]["scipy_loop_us_per_plan"] = 1e6 * per_item_median(
        lambda lo, hi: scipy_final(vehicle, vel[lo:hi], dur[lo:hi]), n)

    # solve_ivp of the moment ODEs, per plan; accuracy of propagate against it.
    n = min(args.ode_plans, args.batch)
    for case, times in (("final_time", total), ("many_times", grid)):
        rows[case]["solve_ivp_us_per_plan"] = 1e6 * per_item_median(
            lambda lo, hi, times=times: [ode_final(vehicle, vel[i], dur[i], times[i])
                                         for i in range(lo, hi)], n)
        ref = [ode_final(vehicle, vel[i], dur[i], times[i]) for i in range(n)]
        ours = uj.propagate(vehicle, uj.Plan(plan.velocities[:n], plan.durations[:n]),
                            jnp.asarray(times[:n], dtype))
        cov = np.asarray(ours.cov, np.float64).reshape(n, -1, 36)
        err = max(np.max(np.abs(cov[i] - r[:, 6:])) / np.max(np.abs(r[:, 6:]))
                  for i, r in enumerate(ref))
        rows[case]["max_rel_cov_diff_vs_solve_ivp"] = float(err)

    # Monte Carlo of the nonlinear plant, per plan (after compiling for that plan).
    for case, times in (("final_time", total), ("many_times", grid)):
        per_plan = []
        for i in range(min(args.mc_plans, args.batch)):
            one = uj.Plan(plan.velocities[i], plan.durations[i])
            ts = jnp.asarray(times[i], dtype)
            key = jax.random.PRNGKey(i)

            def mc(one=one, ts=ts, key=key):
                return uj.simulate(vehicle, one, ts, key, args.mc_runs, dt=0.01).statistics()

            per_plan.append(timed(mc, repeat=max(1, args.repeat // 2))[1])
        rows[case]["monte_carlo_us_per_plan"] = float(np.median(per_plan)) * 1e6
        rows[case]["monte_carlo_runs"] = args.mc_runs

    for case, row in rows.items():
        ours = row["propagate_us_per_plan"]
        for name in ("scipy_loop", "solve_ivp", "monte_carlo"):
            if f"{name}_us_per_plan" in row:
                row[f"speedup_vs_{name}"] = row[f"{name}_us_per_plan"] / ours
        print(case, ", ".join(f"{k} {v:.3g}" for k, v in row.items()))

    # Roofline: the attainable GEMM rate of this device, and the work per plan.
    size = 256 if args.quick else 2048
    x = jnp.ones((size, size), dtype)
    _, gemm = timed(lambda: x @ x, repeat=args.repeat)
    gemm_gflops = 2 * size**3 / gemm / 1e9
    s_full, _ = host_squarings(vehicle, plan.velocities, plan.durations, total)
    degree_q, degree_p = taylor_degree(dtype), taylor_degree(dtype, contraction=1.0)
    flops = flops_final_time(3, s_full, degree_q, degree_p)
    achieved = flops / (rows["final_time"]["propagate_us_per_plan"] * 1e-6) / 1e9
    roofline = {"gemm_gflops": gemm_gflops, "flops_per_plan_final_time": flops,
                "squarings": s_full, "taylor_degree_q": degree_q, "taylor_degree_p": degree_p,
                "achieved_gflops": achieved, "fraction_of_gemm_peak": achieved / gemm_gflops}
    print("roofline", ", ".join(f"{k} {v:.3g}" for k, v in roofline.items()))

    # Floors: the products and the output alone, at XLA's measured rates on this device.
    floor = floors(jax, jnp, dtype, args.batch, args.times, args.repeat)
    _, s_step = host_squarings(vehicle, plan.velocities, plan.durations, grid)
    many = products_many_times(3, args.times, s_full, s_step, degree_q, degree_p)
    write_us = floor["output_bytes_per_plan_many_times"] / (floor["fill_gbps"] * 1e9) * 1e6
    floor.update({
        "products_per_plan_final_time": flops // 432, "products_per_plan_many_times": many,
        "final_time_floor_us": flops // 432 * floor["product_ns"] * 1e-3,
        "many_times_products_us": many * floor["product_ns"] * 1e-3,
        "many_times_output_write_us": write_us,
        "many_times_floor_us": many * floor["product_ns"] * 1e-3 + write_us,
    })
    print("floors", ", ".join(f"{k} {v:.3g}" for k, v in floor.items()))
    write_json(args.out, {"benchmark": "baselines", **environment(dtype), "batch": args.batch,
                          "times": args.times, "results": rows, "roofline": roofline,
                          "floors": floor})


if __name__ == "__main__":
    main()
