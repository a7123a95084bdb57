"""Planner workloads: a maneuver library scored by composition, pass probability over
many unique plans in one call, and the chunked path for batches past memory.

- Library: 20 random trims of the paper vehicle, all 20³ = 8000 sequences of 3
  maneuvers, final-time moments. ``ManeuverLibrary.propagate`` (compositions only)
  against ``propagate`` on the equivalent plans, in the same run.
- Library risk: ``ManeuverLibrary.pass_probability`` (step tables computed once per
  trim, each distinct prefix of the sequences scored once) against the same sequences
  scored each alone from the same tables (the library's path before prefix sharing)
  and against ``pass_probability`` on the equivalent plans (on its even grid, and with
  its default placed instants), interleaved in one run: the
  9-trim library of the README (5 s each, all 9³ sequences; the same grid, so the
  results agree to the discretisation's rounding), the 20 random trims above
  (durations 2-12 s, 1000 sampled sequences; the grids differ) and a deep one (3 trims
  of 4 s, all 3⁶ sequences of 6).
- Risk: ``pass_probability`` of random unique 3-maneuver plans against a wall and a
  square, one call.
- Chunked: the same for a large batch in chunks of 4096 plans, with its progress bar;
  peak resident memory of the process is reported.

    python benchmarks/planner.py                 # writes results/planner.json
    python benchmarks/planner.py --chunked 1000000
    python benchmarks/planner.py --quick
    python benchmarks/planner.py --library-risk-only   # results/planner_library_risk.json
"""

from __future__ import annotations

import argparse
import os
import resource
import sys
import time

import numpy as np

HERE = os.path.dirname(os.path.abspath(__file__))
sys.path.insert(0, HERE)
from _common import environment, random_plans, timed, write_json  # noqa: E402


def peak_rss_mb():
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0


def main(argv=None):
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--quick", action="store_true", help="tiny sizes")
    parser.add_argument("--risk", type=int, default=10_000, help="plans in one risk call")
    parser.add_argument("--chunked", type=int, default=100_000,
                        help="plans for the chunked risk path")
    parser.add_argument("--only-chunked", action="store_true",
                        help="run only the chunked path (so that peak RSS is its own)")
    parser.add_argument("--library-risk-only", action="store_true",
                        help="run only the library-risk rows")
    parser.add_argument("--out", default=None,
                        help="output JSON (default results/planner.json, or "
                             "results/planner_library_risk.json with --library-risk-only)")
    args = parser.parse_args(argv)
    if args.out is None:
        args.out = os.path.join(HERE, "results", "planner_library_risk.json"
                                if args.library_risk_only else "planner.json")
    trims, risk_n, chunked_n = (5, 64, 300) if args.quick else (20, args.risk, args.chunked)

    import jax

    jax.config.update("jax_enable_x64", True)
    import jax.numpy as jnp
    import uncertainty_jax as uj

    vehicle = uj.towing_tank()
    obstacles = [uj.Segment([2.0, -1.5], [2.0, -0.5]),
                 uj.Polygon([[3.0, 0.5], [3.5, 0.5], [3.5, 1.0], [3.0, 1.0]])]
    if args.only_chunked:
        return chunked(uj, vehicle, obstacles, chunked_n, args.out)
    rng = np.random.default_rng(0)
    vel, dur = random_plans(rng, trims, m=1)
    library = uj.ManeuverLibrary(vehicle, vel[:, 0], dur[:, 0])
    if args.library_risk_only:
        rows = library_risk(uj, jax, vehicle, obstacles, library, args.quick)
        return write_json(args.out, {"environment": environment(np.float64),
                                 "library_risk": rows})
    seqs = jnp.asarray(library.enumerate(3))
    plans = library.plan(seqs)
    ends = plans.total_duration[:, None]

    composed = jax.jit(lambda s: library.propagate(s).cov)  # the compositions alone
    compose = lambda: composed(seqs)  # noqa: E731
    method = lambda: library.propagate(seqs).cov  # noqa: E731
    direct = lambda: uj.propagate(vehicle, plans, ends).cov  # noqa: E731
    c_first, c_time = timed(compose, repeat=20)
    m_first, m_time = timed(method, repeat=20)
    p_first, p_time = timed(direct, repeat=5)
    err = float(jnp.max(jnp.abs(compose() - direct())) / jnp.max(jnp.abs(direct())))
    library_row = {"trims": trims, "sequences": int(seqs.shape[0]),
                   "compose_seconds": c_time, "method_seconds": m_time,
                   "propagate_seconds": p_time, "speedup": p_time / c_time,
                   "max_rel_diff": err}
    print(f"library: {seqs.shape[0]} sequences, compositions {c_time * 1e3:.2f} ms "
          f"(method call {m_time * 1e3:.2f} ms) vs propagate {p_time * 1e3:.1f} ms: "
          f"{p_time / c_time:.0f}x; max rel diff {err:.1e}")

    library_risk_rows = library_risk(uj, jax, vehicle, obstacles, library, args.quick)

    vel, dur = random_plans(np.random.default_rng(1), risk_n)
    risk_plans = uj.Plan(vel, dur)
    r_first, r_time = timed(lambda: uj.pass_probability(vehicle, risk_plans, obstacles,
                                                        chunk_size=risk_n), repeat=3)
    print(f"pass_probability, {risk_n} unique plans in one call: {r_time:.2f} s "
          f"({r_time / risk_n * 1e6:.0f} µs/plan), first call {r_first:.2f} s")

    row = chunked(uj, vehicle, obstacles, chunked_n, None)
    write_json(args.out, {
        "environment": environment(np.float64), "library": library_row,
        "library_risk": library_risk_rows,
        "risk_one_call": {"plans": risk_n, "seconds": r_time, "first_call_seconds": r_first},
        "risk_chunked": row,
    })


def library_risk(uj, jax, vehicle, obstacles, random_library, quick):
    """``ManeuverLibrary.pass_probability`` (the sequences' distinct prefixes scored once
    each) with its default placed instants (``"library"``, each maneuver's own) and on
    its even grid (``"library_uniform"``), against the same sequences scored each alone
    from the same step tables and instants (``_library_risk.library_pass``, the
    library's path without prefix sharing), and against ``pass_probability`` on their
    plans, on its even grid (``"plans"``, the uniform library's grid) and with its
    default placed instants (``"placed"``): medians of interleaved calls after one
    warm-up call each. The error columns are against ``pass_probability`` on an even
    grid of 1201 times."""
    trims = np.array([[u, 0.0, r] for u in (0.2, 0.3, 0.4) for r in (-0.25, 0.0, 0.25)])
    readme = uj.ManeuverLibrary(vehicle, trims, np.full(9, 5.0))
    deep = uj.ManeuverLibrary(vehicle, trims[3:6] * [1.0, 0.0, 0.6], np.full(3, 4.0))
    cases = [("readme", readme, readme.enumerate(2 if quick else 3)),
             ("random", random_library,
              np.asarray(random_library.sample(jax.random.key(5), 16 if quick else 1000, 3))),
             ("deep", deep, deep.enumerate(3 if quick else 6))]
    repeat = 1 if quick else 5
    rows = {}
    for name, lib, seqs in cases:
        plans = lib.plan(seqs)
        calls = {"library": lambda: lib.pass_probability(seqs, obstacles),
                 "library_uniform": lambda: lib.pass_probability(seqs, obstacles,
                                                                 placement="uniform"),
                 "alone": lambda: each_alone(lib, seqs, obstacles),
                 "plans": lambda: uj.pass_probability(vehicle, plans, obstacles,
                                                      placement="uniform"),
                 "placed": lambda: uj.pass_probability(vehicle, plans, obstacles)}
        first, runs, out = {}, {k: [] for k in calls}, {}
        for key, fn in calls.items():
            start = time.perf_counter()
            out[key] = np.asarray(jax.block_until_ready(fn()))
            first[key] = time.perf_counter() - start
        for _ in range(repeat):
            for key, fn in calls.items():
                start = time.perf_counter()
                jax.block_until_ready(fn())
                runs[key].append(time.perf_counter() - start)
        fine = np.asarray(uj.pass_probability(vehicle, plans, obstacles, placement="uniform",
                                              num_times=1201))
        med = {k: float(np.median(v)) for k, v in runs.items()}
        n = int(seqs.shape[0])

        def err(key, q=None):
            e = np.abs(out[key] - fine)
            return float(np.nanmax(e) if q is None else np.nanquantile(e, q))

        rows[name] = {"sequences": n, "maneuvers": int(seqs.shape[1]),
                      "library_us_per_plan": med["library"] / n * 1e6,
                      "library_uniform_us_per_plan": med["library_uniform"] / n * 1e6,
                      "alone_us_per_plan": med["alone"] / n * 1e6,
                      "plans_us_per_plan": med["plans"] / n * 1e6,
                      "placed_us_per_plan": med["placed"] / n * 1e6,
                      "speedup_over_placed": med["placed"] / med["library"],
                      "speedup": med["plans"] / med["library"],
                      "speedup_uniform": med["plans"] / med["library_uniform"],
                      "speedup_over_alone": med["alone"] / med["library"],
                      "first_call_library_seconds": first["library"],
                      "first_call_library_uniform_seconds": first["library_uniform"],
                      "first_call_alone_seconds": first["alone"],
                      "first_call_plans_seconds": first["plans"],
                      "first_call_placed_seconds": first["placed"],
                      # Same grid (equal durations): the uniform library against the plans.
                      "max_abs_diff": float(np.nanmax(np.abs(out["library_uniform"]
                                                             - out["plans"]))),
                      "max_abs_diff_alone": float(np.nanmax(np.abs(out["library"]
                                                                   - out["alone"]))),
                      "error_vs_1201": {k: {"max": err(k), "p99": err(k, 0.99)}
                                        for k in ("library", "library_uniform", "plans",
                                                  "placed")},
                      "finite": bool(np.all(np.isfinite(out["library"])))}
        r = rows[name]
        e = r["error_vs_1201"]
        print(f"library risk ({name}, {n} sequences of {seqs.shape[1]}), µs/plan: library "
              f"{r['library_us_per_plan']:.0f} (uniform {r['library_uniform_us_per_plan']:.0f}"
              f"), each alone {r['alone_us_per_plan']:.0f}, plans "
              f"{r['plans_us_per_plan']:.0f} (placed {r['placed_us_per_plan']:.0f}): "
              f"{r['speedup_over_placed']:.2f}x placed, {r['speedup']:.2f}x plans, "
              f"{r['speedup_over_alone']:.2f}x alone; |library - alone| "
              f"{r['max_abs_diff_alone']:.1e}, |uniform library - plans| "
              f"{r['max_abs_diff']:.1e}; vs 1201 max/p99: "
              + ", ".join(f"{k} {v['max']:.4f}/{v['p99']:.4f}" for k, v in e.items())
              + f"; first calls {first['library']:.1f} / {first['alone']:.1f} / "
              f"{first['plans']:.1f} / {first['placed']:.1f} s", flush=True)
    return rows


def each_alone(library, seqs, obstacles):
    """The library's sequences scored each alone from its step tables and with its
    default instants (the scan over a sequence's maneuvers, ``_library_risk.library_pass``)."""
    import jax.numpy as jnp

    from uncertainty_jax._library_risk import (library_pass, nodes_per_maneuver,
                                               steps_per_maneuver)
    from uncertainty_jax._nodes import DEFAULT_NODES, DEFAULT_STEPS
    from uncertainty_jax._obstacles import cast_obstacles

    num = seqs.shape[-1]
    tables = library._tables[steps_per_maneuver(DEFAULT_STEPS, num)]
    return library_pass(library.vehicle, tables, jnp.asarray(library.velocities),
                        jnp.asarray(seqs), jnp.zeros(6), jnp.zeros((6, 6)),
                        cast_obstacles(obstacles, jnp.float64), estimator="rice",
                        log_failure=False, linearization="mean",
                        nodes=nodes_per_maneuver(DEFAULT_NODES["adaptive"], num))


def chunked(uj, vehicle, obstacles, n, out_path):
    vel, dur = random_plans(np.random.default_rng(2), n)
    before = peak_rss_mb()
    start = time.perf_counter()
    out = uj.pass_probability(vehicle, uj.Plan(vel, dur), obstacles)
    out.block_until_ready()
    seconds = time.perf_counter() - start
    after = peak_rss_mb()
    print(f"chunked: {n} plans in {seconds:.1f} s ({seconds / n * 1e6:.0f} µs/plan); "
          f"peak RSS {after:.0f} MB (before: {before:.0f} MB)")
    row = {"plans": n, "seconds": seconds, "chunk_size": 4096, "peak_rss_mb": after,
           "peak_rss_mb_before": before, "finite": bool(np.all(np.isfinite(np.asarray(out))))}
    if out_path:
        write_json(out_path, {"environment": environment(np.float64), "risk_chunked": row})
    return row


if __name__ == "__main__":
    main()
