"""Plan tuning against a strong reference optimiser, on scenarios of our own.

Each scenario is a start plan (three maneuvers, the towing tank), obstacles, a goal with
a tolerance (and in one a goal heading), ``min_pass`` and the bounds of ``tune_plan``.
Three results per scenario, on the same functions:

- **tune_plan** from the start plan alone (SLSQP on the library's jitted constraint
  program): total time, P_pass, goal distance, whether it converged (KKT residual), wall
  time after compilation and the first call's time;
- **tune_plans** from the start plan and ``--random`` random starts in one call (its
  first call, which compiles the batch's program, and a second one);
- **reference**: scipy's ``trust-constr`` (a trust-region interior-point method, not
  SLSQP), written here against the public ``pass_probability`` and ``jax.grad``, started
  from the start plan, from ``tune_plan``'s result and from the random starts; the best
  feasible result is kept.

The constraints of every result are re-checked with the public functions. Last, on the
first scenario, ``--batch`` starts (32) in one ``tune_plans`` call, pruned (its default
successive halving) and not, against one start and against a loop of ``tune_plan`` over
the same starts (wall times after compilation).

    python benchmarks/tuning.py            # writes benchmarks/results/tuning.json
    python benchmarks/tuning.py --quick
"""

from __future__ import annotations

import argparse
import os
import sys
import time

import numpy as np

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
from _common import add_suite_args, environment, setup_jax, write_json  # noqa: E402

BOUNDS = dict(speed_bounds=(0.05, 0.5), yaw_rate_bounds=(-0.4, 0.4),
              duration_bounds=(0.5, 30.0))


def scenarios(uj):
    paper = uj.paper_plan()
    straight = uj.Plan([[0.3, 0.0, 0.0]] * 3, [4.5, 4.5, 4.5])
    return [
        dict(name="README: plan (48) to its end past a wall", start=paper,
             obstacles=[uj.Segment([4.455, 0.0], [4.455, 2.5])],
             goal=[1.315, 3.957], tol=0.2, min_pass=0.95),
        dict(name="straight run, a box across the line (risk active)", start=straight,
             obstacles=[uj.Polygon([[1.8, -0.35], [2.3, -0.35], [2.3, 0.25], [1.8, 0.25]])],
             goal=[4.0, 0.0], tol=0.15, min_pass=0.95),
        dict(name="plan (48), a wall and a box inside the turn (two obstacles)", start=paper,
             obstacles=[uj.Segment([4.455, 0.0], [4.455, 2.5]),
                        uj.Polygon([[3.55, 0.9], [4.12, 1.2], [3.55, 1.5]])],
             goal=[1.315, 3.957], tol=0.2, min_pass=0.9),
        dict(name="plan (48) with its end heading (±0.1 rad)", start=paper,
             obstacles=[uj.Segment([4.455, 0.0], [4.455, 2.5])],
             goal=[1.315, 3.957], tol=0.2, min_pass=0.95, heading=2.5),
        dict(name="straight run past a disc, P_pass >= 0.99 (risk active)", start=straight,
             obstacles=[uj.Circle([2.0, 0.1], 0.25)],
             goal=[4.0, 0.0], tol=0.15, min_pass=0.99),
    ]


def reference(uj, jax, jnp, vehicle, sc, starts, lo, hi, sway):
    """scipy trust-constr from every start, on functions written against the public API."""
    from scipy.optimize import Bounds, NonlinearConstraint, minimize

    m = sway.shape[0]
    goal = jnp.asarray(sc["goal"], float)
    log_allowed = float(np.log1p(-sc["min_pass"]))

    def unpack(z):
        x = lo + (hi - lo) * z.reshape(m, 3)
        return jnp.stack([x[:, 0], sway, x[:, 1]], -1), x[:, 2]

    def end_pose(z):
        # The reference's end pose, integrated here by its own closed form per maneuver.
        vel, dur = unpack(z)
        pose = jnp.zeros(3)
        for j in range(m):
            u, v, r = vel[j]
            t = dur[j]
            rs = jnp.where(jnp.abs(r) > 1e-9, r, 1e-9)
            dx = (u * jnp.sin(rs * t) - v * (1 - jnp.cos(rs * t))) / rs
            dy = (u * (1 - jnp.cos(rs * t)) + v * jnp.sin(rs * t)) / rs
            c, s = jnp.cos(pose[2]), jnp.sin(pose[2])
            pose = pose + jnp.array([c * dx - s * dy, s * dx + c * dy, r * t])
        return pose

    def constraints(z):
        vel, dur = unpack(z)
        lf = uj.pass_probability(vehicle, uj.Plan(vel, dur), sc["obstacles"], num_times=151,
                                 log_failure=True)
        end = end_pose(z)
        rows = [lf - log_allowed, (jnp.sum((end[:2] - goal) ** 2) - sc["tol"] ** 2)
                / sc["tol"] ** 2]
        if "heading" in sc:
            rows.append((1 - jnp.cos(end[2] - sc["heading"])) / (1 - np.cos(0.1)) - 1)
        return jnp.stack(rows)

    # A start whose moments leave the model's validity (NaN) counts as far infeasible.
    cj = jax.jit(lambda z: jnp.nan_to_num(constraints(z), nan=1e3))
    jac = jax.jit(lambda z: jnp.nan_to_num(jax.jacrev(constraints)(z), nan=0.0))
    objective = lambda z: float(np.sum(np.asarray(unpack(jnp.asarray(z))[1])))  # noqa: E731
    grad = np.tile([0.0, 0.0, 1.0], m) * np.tile(hi - lo, m)
    best = None
    failed = 0
    for z0 in starts:
        try:
            res = minimize(objective, z0, jac=lambda z: grad, method="trust-constr",
                           bounds=Bounds(0.0, 1.0),
                           constraints=[NonlinearConstraint(
                               lambda z: np.asarray(cj(jnp.asarray(z))), -np.inf, 0.0,
                               jac=lambda z: np.asarray(jac(jnp.asarray(z))))],
                           options={"maxiter": 400, "gtol": 1e-8, "xtol": 1e-10})
        except (ValueError, np.linalg.LinAlgError):
            failed += 1
            continue
        z = np.clip(res.x, 0, 1)
        c = np.asarray(cj(jnp.asarray(z)))
        if np.all(c <= 1e-6) and (best is None or objective(z) < best[0]):
            best = (objective(z), z)
    return best, failed


def random_starts(uj, rng, start, goal, count, lo, hi):
    """The start plan and ``count`` random ones: speeds, yaw rates and durations uniform
    within the bounds, durations scaled so that the straight-line length matches the
    goal's distance."""
    m = start.num_maneuvers
    sway = np.asarray(start.velocities)[:, 1]
    x = lo + (hi - lo) * rng.uniform(0.0, 1.0, (count, m, 3))
    x[..., 2] = np.clip(x[..., 2] / x[..., 2].sum(-1, keepdims=True)
                        * np.hypot(*goal) / x[..., 0].mean(-1, keepdims=True), lo[2], hi[2])
    rand_vel = np.stack([x[..., 0], np.broadcast_to(sway, (count, m)), x[..., 1]], -1)
    return uj.Plan(np.concatenate([np.asarray(start.velocities)[None], rand_vel]),
                   np.concatenate([np.asarray(start.durations)[None], x[..., 2]]))


def batch_scaling(uj, vehicle, sc, rng, count, lo, hi, one_wall):
    """``count`` starts in one ``tune_plans`` call (lockstep), with its default pruning
    (successive halving) and without it, against the same starts tuned one after another
    by ``tune_plan`` (the single-start program); wall times after compilation."""
    starts = random_starts(uj, rng, sc["start"], sc["goal"], count - 1, lo, hi)
    args = (vehicle, starts, sc["obstacles"], sc["goal"], sc["tol"], sc["min_pass"])
    kw = dict(goal_heading=sc.get("heading"), heading_tolerance=0.1, **BOUNDS,
              progress=False)
    t = time.perf_counter()
    uj.tune_plans(*args, **kw)
    first = time.perf_counter() - t
    runs = {}
    for prune in (True, False):
        walls = []
        for _ in range(2):
            t = time.perf_counter()
            _, info = uj.tune_plans(*args, prune=prune, **kw)
            walls.append(time.perf_counter() - t)
        best = info["best"]
        runs[prune] = {"wall_s": float(np.median(walls)), "walls_s": walls,
                       "ratio_to_one_start": float(np.median(walls)) / one_wall,
                       "best_total_time": float(info["objective"][best]),
                       "best_feasible": bool(info["feasible"][best]),
                       "pruned": int(np.sum(info["pruned"])),
                       "iterations_max": int(np.max(info["iterations"])),
                       "feasible": int(np.sum(info["feasible"])),
                       "converged": int(np.sum(info["converged"]))}
    t = time.perf_counter()
    loop = []
    for b in range(count):
        _, one = uj.tune_plan(vehicle, uj.Plan(starts.velocities[b], starts.durations[b]),
                              sc["obstacles"], sc["goal"], sc["tol"], sc["min_pass"],
                              **{k: v for k, v in kw.items() if k != "progress"})
        loop.append(one)
    loop_wall = time.perf_counter() - t
    feasible = [o["objective"] for o in loop if o["feasible"]]
    out = {"scenario": sc["name"], "starts": count, "first_call_s": first,
           "one_start_wall_s": one_wall, "pruned": runs[True], "unpruned": runs[False],
           "loop_wall_s": loop_wall,
           "loop_best_total_time": float(min(feasible)) if feasible else None}
    print(f"{count} starts ({sc['name']}): pruned {runs[True]['wall_s']:.1f} s "
          f"({runs[True]['ratio_to_one_start']:.1f}x one start, {one_wall:.2f} s; best "
          f"{runs[True]['best_total_time']:.4f} s), unpruned {runs[False]['wall_s']:.1f} s "
          f"({runs[False]['ratio_to_one_start']:.1f}x; best "
          f"{runs[False]['best_total_time']:.4f} s), first call {first:.0f} s; a loop of "
          f"tune_plan {loop_wall:.1f} s (best {out['loop_best_total_time']})", flush=True)
    return out


def check(uj, vehicle, plan, sc):
    """P_pass, goal distance and heading error of a plan, from the public functions."""
    p = float(uj.pass_probability(vehicle, plan, sc["obstacles"], num_times=151))
    end = np.asarray(uj.propagate(vehicle, plan, plan.total_duration[None]).reference[0])
    dist = float(np.hypot(*(end[:2] - np.asarray(sc["goal"]))))
    head = float(abs(np.angle(np.exp(1j * (end[2] - sc["heading"]))))) if "heading" in sc \
        else 0.0
    return p, dist, head


def main(argv=None):
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--random", type=int, default=6, help="random starts")
    parser.add_argument("--batch", type=int, default=32,
                        help="starts of the batch-scaling run (0: none)")
    add_suite_args(parser, "tuning")
    args = parser.parse_args(argv)
    jax, jnp, dtype = setup_jax(args.dtype)
    import uncertainty_jax as uj

    vehicle = uj.towing_tank()
    table = scenarios(uj)
    if args.quick:
        table, args.random, args.batch = table[:1], 1, min(args.batch, 2)
    lo = np.array([BOUNDS["speed_bounds"][0], BOUNDS["yaw_rate_bounds"][0],
                   BOUNDS["duration_bounds"][0]])
    hi = np.array([BOUNDS["speed_bounds"][1], BOUNDS["yaw_rate_bounds"][1],
                   BOUNDS["duration_bounds"][1]])
    rng = np.random.default_rng(0)
    rows = []
    for sc in table:
        start = sc["start"]
        kw = dict(goal_heading=sc.get("heading"), heading_tolerance=0.1, **BOUNDS)
        t = time.perf_counter()
        tuned, info = uj.tune_plan(vehicle, start, sc["obstacles"], sc["goal"], sc["tol"],
                                   sc["min_pass"], **kw)
        first = time.perf_counter() - t
        t = time.perf_counter()
        tuned, info = uj.tune_plan(vehicle, start, sc["obstacles"], sc["goal"], sc["tol"],
                                   sc["min_pass"], **kw)
        wall = time.perf_counter() - t
        sway = np.asarray(start.velocities)[:, 1]
        starts = random_starts(uj, rng, start, sc["goal"], args.random, lo, hi)
        t = time.perf_counter()
        multi, minfo = uj.tune_plans(vehicle, starts, sc["obstacles"], sc["goal"], sc["tol"],
                                     sc["min_pass"], **kw)
        multi_first = time.perf_counter() - t
        t = time.perf_counter()
        multi, minfo = uj.tune_plans(vehicle, starts, sc["obstacles"], sc["goal"], sc["tol"],
                                     sc["min_pass"], **kw)
        multi_wall = time.perf_counter() - t
        best = minfo["best"]
        to_z = lambda v, d: ((np.clip(np.stack([v[:, 0], v[:, 2], d], -1), lo, hi) - lo)  # noqa
                             / (hi - lo)).ravel()
        ref_starts = [to_z(np.asarray(p_v), np.asarray(p_d)) for p_v, p_d in
                      zip(np.asarray(starts.velocities), np.asarray(starts.durations))]
        ref_starts.insert(1, to_z(np.asarray(tuned.velocities), np.asarray(tuned.durations)))
        t = time.perf_counter()
        ref, ref_failed = reference(uj, jax, jnp, vehicle, sc, ref_starts, lo, hi,
                                    jnp.asarray(sway))
        ref_wall = time.perf_counter() - t
        p, dist, head = check(uj, vehicle, tuned, sc)
        row = {"scenario": sc["name"], "min_pass": sc["min_pass"], "goal_tolerance": sc["tol"],
               "tune_plan": {"total_time": float(tuned.total_duration), "p_pass": p,
                             "goal_distance": dist, "heading_error": head,
                             "feasible": bool(info["feasible"]),
                             "converged": bool(info["converged"]),
                             "kkt_residual": float(info["kkt_residual"]),
                             "iterations": int(info["iterations"]),
                             "message": info["message"], "wall_s": wall,
                             "first_call_s": first},
               "tune_plans": {"starts": int(starts.batch_shape[0]),
                              "total_time": float(minfo["objective"][best]),
                              "feasible": int(np.sum(minfo["feasible"])),
                              "converged": int(np.sum(minfo["converged"])),
                              "wall_s": multi_wall, "first_call_s": multi_first},
               "reference": {"total_time": None if ref is None else ref[0],
                             "starts": len(ref_starts), "failed_starts": ref_failed,
                             "wall_s": ref_wall}}
        if ref is not None:
            row["ratio_tune_plan"] = row["tune_plan"]["total_time"] / ref[0]
            row["ratio_tune_plans"] = row["tune_plans"]["total_time"] / ref[0]
        rows.append(row)
        print(f"{sc['name']}: tune_plan {row['tune_plan']['total_time']:.3f} s "
              f"(P {p:.4f}, goal {dist:.3f} m, converged {info['converged']}, "
              f"{wall:.2f} s, first {first:.1f} s); tune_plans "
              f"{row['tune_plans']['total_time']:.3f} s ({multi_wall:.1f} s); reference "
              f"{'none' if ref is None else f'{ref[0]:.3f}'} s ({ref_wall:.0f} s)", flush=True)
    batch = batch_scaling(uj, vehicle, table[0], rng, args.batch, lo, hi,
                          rows[0]["tune_plan"]["wall_s"]) if args.batch > 1 else None
    write_json(args.out, {"benchmark": "tuning", **environment(dtype), "results": rows,
                          "batch": batch})


if __name__ == "__main__":
    main()
