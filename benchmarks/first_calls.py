"""First calls as a notebook user meets them: one fresh process per call, no persistent
compilation cache, each first call split into JAX's tracing, lowering to MLIR and XLA's
compilation (JAX's own monitoring events), and the same call a second time.

    python benchmarks/first_calls.py                 # 3 rounds of every case (about 7 min)
    python benchmarks/first_calls.py --cases fwd grad --rounds 5
    python benchmarks/first_calls.py --cache /tmp/jax-cache   # a later session's first calls

Cases (float64 unless ``--dtype``; the paper plan (48), the Table I wall):

- ``propagate``: ``uj.propagate`` at 301 times (the paper's linearisation);
- ``fwd``: ``uj.pass_probability(vehicle, plan, [wall])``, the defaults;
- ``grad``: ``jax.grad`` of its ``log_failure=True`` form in the durations;
- ``tune``: the README's ``uj.tune_plan`` (the paper plan to its end point past a wall);
- ``tunes``: ``uj.tune_plans`` of the same problem from 4 starts (the paper plan, its
  speeds and yaw rates scaled by 1.1 and 0.9, its durations by 0.8 and 1.2);
- ``library``: the README's ``ManeuverLibrary.pass_probability`` of all 9³ sequences.

With ``--cache DIR``, every process uses JAX's persistent compilation cache in ``DIR``
(emptied first), and one unmeasured process per case fills it: the first calls of a
later session, which still trace and lower but load XLA's output.

The rounds interleave the cases, so that a change in the machine's load shows in every
case alike. Writes ``results/first_calls.json`` and prints a table of medians and ranges.
"""

from __future__ import annotations

import argparse
import collections
import json
import os
import shutil
import statistics
import subprocess
import sys
import time

CASES = ("propagate", "fwd", "grad", "tune", "tunes", "library")
EVENTS = {"trace": "/jax/core/compile/jaxpr_trace_duration",
          "lower": "/jax/core/compile/jaxpr_to_mlir_module_duration",
          "xla": "/jax/core/compile/backend_compile_duration"}


def child(case, dtype_name):
    """One case in this (fresh) process: prints one JSON line."""
    os.environ.setdefault("TF_CPP_MIN_LOG_LEVEL", "3")
    start = time.perf_counter()
    import _common  # noqa: F401  (no persistent cache)
    import jax

    if os.environ.get("FIRST_CALLS_CACHE"):  # --cache: JAX's persistent cache, as a user's
        jax.config.update("jax_enable_compilation_cache", True)
        jax.config.update("jax_compilation_cache_dir", os.environ["FIRST_CALLS_CACHE"])
        jax.config.update("jax_persistent_cache_min_compile_time_secs", 0.0)

    if dtype_name == "float64":
        jax.config.update("jax_enable_x64", True)
    import numpy as np

    import uncertainty_jax as uj

    totals = collections.defaultdict(float)
    jax.monitoring.register_event_duration_secs_listener(
        lambda name, secs, **_: totals.__setitem__(name, totals[name] + secs))
    vehicle = uj.towing_tank()
    plan = uj.paper_plan()
    wall = uj.Segment((4.45, 1.0), (4.45, 3.4))
    dtype = np.float64 if dtype_name == "float64" else np.float32
    velocities = np.asarray(plan.velocities, dtype)
    durations = np.asarray(plan.durations, dtype)
    plan = uj.Plan(velocities, durations)
    if case == "propagate":
        times = np.linspace(0, 30, 301, dtype=dtype)
        call = lambda: uj.propagate(vehicle, plan, times).mean  # noqa: E731
    elif case == "fwd":
        call = lambda: uj.pass_probability(vehicle, plan, [wall])  # noqa: E731
    elif case == "grad":
        grad = jax.grad(lambda d: uj.pass_probability(vehicle, uj.Plan(velocities, d), [wall],
                                                      log_failure=True))
        call = lambda: grad(durations)  # noqa: E731
    elif case == "tune":
        def call():
            tuned, info = uj.tune_plan(vehicle, plan, [uj.Segment([4.455, 0.0], [4.455, 2.5])],
                                       goal=[1.315, 3.957], goal_tolerance=0.2, min_pass=0.95)
            return tuned.durations
    elif case == "tunes":
        scale = np.array([[1.0, 1.0, 1.0], [1.1, 1.0, 0.9], [1.0, 1.0, 1.0], [0.9, 1.0, 1.1]],
                         dtype)
        starts = uj.Plan(velocities[None] * scale[:, None, :],
                         durations[None] * np.array([1.0, 0.8, 1.2, 1.0], dtype)[:, None])

        def call():
            tuned, info = uj.tune_plans(vehicle, starts, [uj.Segment([4.455, 0.0],
                                                                     [4.455, 2.5])],
                                        goal=[1.315, 3.957], goal_tolerance=0.2,
                                        min_pass=0.95)
            return tuned.durations[info["best"]]
    elif case == "library":
        trims = np.array([[u, 0.0, r] for u in (0.2, 0.3, 0.4) for r in (-0.25, 0.0, 0.25)],
                         dtype)
        library = uj.ManeuverLibrary(vehicle, trims, np.full(9, 5.0, dtype))
        sequences = library.enumerate(3)
        call = lambda: library.pass_probability(sequences, [wall])  # noqa: E731
    else:
        raise ValueError(f"case must be one of {CASES}, got {case!r}")
    ready = time.perf_counter()
    totals.clear()  # what the vehicle's set-up compiled is not the case's
    t0 = time.perf_counter()
    out = jax.block_until_ready(call())
    first = time.perf_counter() - t0
    parts = {key: totals[name] for key, name in EVENTS.items()}
    t0 = time.perf_counter()
    jax.block_until_ready(call())
    second = time.perf_counter() - t0
    value = float(np.ravel(np.asarray(jax.tree.leaves(out)[0]))[0])
    print(json.dumps({"case": case, "first_s": first, "second_s": second,
                      "setup_s": ready - start, "value": value, **{f"{k}_s": v for k, v in
                                                                   parts.items()}}))


def main():
    here = os.path.dirname(os.path.abspath(__file__))
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--cases", nargs="+", choices=CASES, default=list(CASES))
    parser.add_argument("--rounds", type=int, default=3)
    parser.add_argument("--dtype", choices=["float64", "float32"], default="float64")
    parser.add_argument("--quick", action="store_true",
                        help="one round of 'propagate' and 'fwd', for the tests")
    parser.add_argument("--cache", help="measure with JAX's persistent cache in this "
                        "directory (emptied first, then filled by one process per case)")
    parser.add_argument("--out", default=os.path.join(here, "results", "first_calls.json"))
    parser.add_argument("--child", choices=CASES, help=argparse.SUPPRESS)
    args = parser.parse_args()
    if args.child:
        child(args.child, args.dtype)
        return
    cases, rounds = (["propagate", "fwd"], 1) if args.quick else (args.cases, args.rounds)
    env = dict(os.environ, TF_CPP_MIN_LOG_LEVEL="3")
    env.pop("JAX_COMPILATION_CACHE_DIR", None)

    def run(case):
        proc = subprocess.run([sys.executable, os.path.abspath(__file__), "--child", case,
                               "--dtype", args.dtype], capture_output=True, text=True,
                              env=env, cwd=here, check=False)
        lines = [ln for ln in proc.stdout.splitlines() if ln.startswith("{")]
        if proc.returncode or not lines:
            sys.exit(f"case {case} failed:\n{proc.stderr[-3000:]}")
        return json.loads(lines[-1])

    if args.cache:
        shutil.rmtree(args.cache, ignore_errors=True)
        os.makedirs(args.cache)
        env["FIRST_CALLS_CACHE"] = os.path.abspath(args.cache)
        for case in cases:
            run(case)
            print(f"filled the cache: {case}", flush=True)
    rows = []
    for r in range(rounds):
        for case in cases:
            row = dict(run(case), round=r)
            rows.append(row)
            print(f"round {r + 1}/{rounds} {case:9s} first {row['first_s']:6.2f} s "
                  f"(trace {row['trace_s']:.2f}, lower {row['lower_s']:.2f}, "
                  f"XLA {row['xla_s']:.2f}), second {row['second_s']:.4f} s", flush=True)
    from _common import environment

    summary = {}
    for case in cases:
        got = [row for row in rows if row["case"] == case]
        summary[case] = {key: {"median": statistics.median(x[key] for x in got),
                               "min": min(x[key] for x in got),
                               "max": max(x[key] for x in got)}
                         for key in ("first_s", "trace_s", "lower_s", "xla_s", "second_s")}
    out = {"environment": environment(args.dtype), "rounds": rounds,
           "cache": bool(args.cache), "rows": rows,
           "summary": summary}
    os.makedirs(os.path.dirname(os.path.abspath(args.out)), exist_ok=True)
    with open(args.out, "w") as f:
        json.dump(out, f, indent=1)
    print("\n| first call | time | tracing | lowering | XLA | second call |")
    print("|---|---:|---:|---:|---:|---:|")
    for case, s in summary.items():
        cell = lambda k: (f"{s[k]['median']:.2f} ({s[k]['min']:.2f}–"  # noqa: E731
                          f"{s[k]['max']:.2f})")
        print(f"| {case} | {cell('first_s')} s | {cell('trace_s')} | {cell('lower_s')} | "
              f"{cell('xla_s')} | {s['second_s']['median'] * 1e3:.1f} ms |")
    print(f"wrote {args.out}")


if __name__ == "__main__":
    main()
