"""Where the Gaussian position law fails: Rice's crossing count per edge, from the Monte
Carlo paths themselves and from their moments (slow: minutes per scenario).

For each polygon scenario of the fidelity benchmark (``_fidelity_scenarios``) it simulates
the nonlinear closed loop (:func:`uncertainty_jax.simulate`, dt = 0.01 s, outputs every
0.02 s) and counts, per edge, the expected number of inward crossings in four ways:

- ``mc``: the crossings of the paths' polylines, counted (the truth);
- ``kernel``: Rice's integrand ``E[δ(s) (−ṡ)⁺ 1{τ ∈ [0, L]}]`` estimated from the same
  paths with a Gaussian kernel in ``s`` (no assumption on the law). It matches ``mc``
  when Rice's formula itself holds (few re-entries, a fine enough grid);
- ``gauss``: the library's own per-edge intensities (:func:`._crossings.edge_rates`, the
  estimator as shipped) fed the paths' *sample* mean and covariance of ``(p, ṗ)``: the
  Gaussian law with exact moments;
- ``gauss_numpy``: the same Gaussian integral by an independent numpy quadrature
  (40 Gauss–Legendre nodes over the span), as a check of the library's 4 nodes;
- ``edgeworth``: ``gauss_numpy`` with its density of ``s`` at the edge corrected by the
  one-term Edgeworth series, ``1 + γ/6 He₃(z)``, with the sample skewness ``γ`` of ``s``;
- ``library``, ``library_gauss``: the library's own rates on its own default moments
  (not the paths'), on the paths' output times: with the Edgeworth law of the joint
  ``(s, τ, ṡ)`` and the third cumulants its moments carry (what ``pass_probability``
  integrates), and with the Gaussian law.

``mc − gauss`` is the part of the estimator's error that better moments cannot remove; where
``kernel`` follows ``mc``, that part is the position law's non-Gaussian tails.

    python benchmarks/fidelity_tails.py            # 4·10⁴ paths, the polygon scenarios
    python benchmarks/fidelity_tails.py --quick    # 2000 paths, one scenario (the tests)

Writes ``results/fidelity_tails.json``.
"""

from __future__ import annotations

import argparse
import os
import sys
import time

import numpy as np

HERE = os.path.dirname(os.path.abspath(__file__))
sys.path.insert(0, HERE)
from _common import environment, write_json  # noqa: E402
from _fidelity_scenarios import PLANS, make_vehicle, scenarios, to_library  # noqa: E402

DT_OUT = 0.02    # output spacing of the simulated paths (s)
EVERY = 2        # Rice integrands on every EVERY-th output time
BANDWIDTH = 0.15  # kernel bandwidth in ``s``, in units of its standard deviation
DEFAULT = ["tight: box inside the turn", "paper: triangle inside the turn",
           "fast: box outside the turn", "coupled: box along the last leg"]


def simulate(vehicle, plan, samples, chunk, seed):
    import jax

    import uncertainty_jax as uj

    total = float(plan.total_duration)
    times = np.linspace(0.0, total, int(round(total / DT_OUT)) + 1)
    key, poses = jax.random.key(seed), []
    for start in range(0, samples, chunk):
        key, sub = jax.random.split(key)
        n = min(chunk, samples - start)
        poses.append(np.asarray(uj.simulate(vehicle, plan, times, sub, n, dt=0.01).pose[..., :2]))
        print(f"  {start + n}/{samples} paths", flush=True)
    return times, np.concatenate(poses)


def library_process(vehicle, plan, num_times):
    """The default moments' position process on the paths' output times: ``(m, p,
    weights, k3)`` (``_risk.grid_process``)."""
    import jax.numpy as jnp

    from uncertainty_jax import _risk

    parts, result = _risk.grid_process(vehicle, jnp.asarray(plan.velocities),
                                       jnp.asarray(plan.durations), jnp.zeros(6),
                                       jnp.zeros((6, 6)), (12, 12), num_times, "mean")
    assert int(result) == 0
    return parts


def library_counts(parts, a, u, n, length):
    """``library`` and ``library_gauss`` of one edge (module docstring)."""
    import jax.numpy as jnp

    from uncertainty_jax._crossings import log_crossing_rate

    m, p, weights, k3 = parts
    kappa = -jnp.ones(m.shape[:1], m.dtype)
    out = {}
    for key, k in (("library", k3), ("library_gauss", None)):
        rate = jnp.exp(log_crossing_rate(m, p, jnp.asarray(a), jnp.asarray(u), jnp.asarray(n),
                                         length, kappa, k))
        out[key] = float(jnp.sum(weights * rate))
    return out


def edge_counts(times, pos, a, u, n, length):
    """The first five counts of inward crossings of one edge (module docstring)."""
    import jax.numpy as jnp
    from scipy.stats import norm

    from uncertainty_jax._crossings import edge_rates

    s_all, t_all = (pos - a) @ n, (pos - a) @ u
    s0, s1 = s_all[:, :-1], s_all[:, 1:]
    cross = (s0 > 0) & (s1 <= 0)
    lam = s0 / np.where(cross, s0 - s1, 1.0)
    tau = t_all[:, :-1] + lam * (t_all[:, 1:] - t_all[:, :-1])
    mc = float(np.mean(np.sum(cross & (tau >= 0) & (tau <= length), axis=1)))
    dt = times[1] - times[0]
    ks = np.arange(1, len(times) - 1, EVERY)
    # Sample moments of (p, ṗ) at the integrand times; ṗ by central differences (the
    # position rows carry no noise, so the paths are smooth).
    p = pos[:, ks]
    pdot = (pos[:, ks + 1] - pos[:, ks - 1]) / (2 * dt)
    x = np.concatenate([p, pdot], -1)  # (S, K, 4)
    mean = x.mean(0)
    dev = x - mean
    cov = np.einsum("ski,skj->kij", dev, dev) / (x.shape[0] - 1)
    k = len(ks)
    log_rate = edge_rates(jnp.asarray(mean), jnp.asarray(cov), jnp.asarray(a)[None],
                          jnp.broadcast_to(jnp.asarray(u), (1, k, 2)),
                          jnp.broadcast_to(jnp.asarray(n), (1, k, 2)), jnp.asarray([length]),
                          -jnp.ones((1, k)))
    gauss = float(np.sum(np.exp(np.asarray(log_rate)[0])) * EVERY * dt)
    nodes, weights = np.polynomial.legendre.leggauss(40)
    tq, wt = 0.5 * length * (nodes + 1), 0.5 * length * weights
    sums = np.zeros(3)
    for i, kk in enumerate(ks):
        s, tt, sd = s_all[:, kk], t_all[:, kk], (s_all[:, kk + 1] - s_all[:, kk - 1]) / (2 * dt)
        rows = np.stack([s, tt, sd], 1)
        mu, c = rows.mean(0), np.cov(rows.T)
        sigma = np.sqrt(c[0, 0])
        h = BANDWIDTH * sigma
        kern = np.exp(-0.5 * (s / h) ** 2) / (np.sqrt(2 * np.pi) * h)
        kernel = np.mean(kern * np.maximum(-sd, 0.0) * ((tt >= 0) & (tt <= length)))
        z0 = -mu[0] / sigma
        if abs(z0) > 8:
            sums += [kernel, 0.0, 0.0]
            continue
        gain = c[1:, 0] / c[0, 0]
        m2 = mu[1:] - gain * mu[0]
        c2 = c[1:, 1:] - np.outer(gain, c[0, 1:])
        st = np.sqrt(c2[0, 0])
        md = m2[1] + c2[0, 1] / c2[0, 0] * (tq - m2[0])
        sdd = np.sqrt(max(c2[1, 1] - c2[0, 1] ** 2 / c2[0, 0], 1e-300))
        inward = -md / sdd  # counted direction: ṡ < 0
        e_pos = sdd * (inward * norm.cdf(inward) + norm.pdf(inward))
        g = norm.pdf(z0) / sigma * np.sum(wt * norm.pdf((tq - m2[0]) / st) / st * e_pos)
        skew = np.mean(((s - mu[0]) / sigma) ** 3)
        sums += [kernel, g, g * (1.0 + skew / 6.0 * (z0 ** 3 - 3.0 * z0))]
    kernel, gauss_np, edgeworth = sums * EVERY * dt
    return {"mc": mc, "kernel": float(kernel), "gauss": gauss, "gauss_numpy": float(gauss_np),
            "edgeworth": float(edgeworth)}


def main(argv=None):
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--samples", type=int, default=40_000)
    parser.add_argument("--chunk", type=int, default=8000)
    parser.add_argument("--scenarios", nargs="*", default=DEFAULT)
    parser.add_argument("--quick", action="store_true", help="2000 paths, one scenario")
    parser.add_argument("--out", default=os.path.join(HERE, "results", "fidelity_tails.json"))
    args = parser.parse_args(argv)
    if args.quick:
        args.samples, args.chunk, args.scenarios = 2000, 2000, DEFAULT[:1]
    import jax

    jax.config.update("jax_enable_x64", True)
    import uncertainty_jax as uj
    from uncertainty_jax._obstacles import edges, polyline_hits

    table = scenarios()
    out = {}
    for seed, name in enumerate(args.scenarios):
        if name not in table:
            raise SystemExit(f"unknown scenario {name!r}; known: {sorted(table)}")
        pname, obs = table[name]
        if len(obs) != 1 or obs[0][0] != "polygon":
            raise SystemExit(f"{name!r}: only one-polygon scenarios are counted edge by edge")
        vname, vel, dur = PLANS[pname]
        plan = uj.Plan(np.asarray(vel, float), np.asarray(dur, float))
        print(name, flush=True)
        start = time.perf_counter()
        times, pos = simulate(make_vehicle(vname), plan, args.samples, args.chunk, 300 + seed)
        ob = to_library(obs)[0]
        a, u, n, length = (np.asarray(x) for x in edges(ob))
        parts = library_process(make_vehicle(vname), plan, len(times))
        rows = [{**edge_counts(times, pos, a[j], u[j], n[j], float(length[j])),
                 **library_counts(parts, a[j], u[j], n[j], float(length[j]))}
                for j in range(len(length))]
        total = {key: float(sum(r[key] for r in rows)) for key in rows[0]}
        hit = 1.0 - float(np.mean(np.asarray(polyline_hits(pos, [ob]))))
        out[name] = {"plan": pname, "edges": rows, "total": total, "mc_pass": hit,
                     "seconds": time.perf_counter() - start}
        print("  edge    " + " ".join(f"{k:>11s}" for k in rows[0]), flush=True)
        for j, r in enumerate(rows + [total]):
            label = "total" if j == len(rows) else f"{j}"
            print(f"  {label:6s}  " + " ".join(f"{r[k]:11.5f}" for k in r), flush=True)
        print(f"  MC pass fraction {hit:.4f}", flush=True)
    write_json(args.out, {"environment": environment(np.float64), "samples": args.samples,
                          "dt": 0.01, "output_spacing": DT_OUT, "bandwidth": BANDWIDTH,
                          "scenarios": out})


if __name__ == "__main__":
    main()
