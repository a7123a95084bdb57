"""Shared helpers for the benchmark scripts: timing, environment record, plan sampling."""

from __future__ import annotations

import json
import os
import platform
import time

import jax
import numpy as np

# First-call times must include compilation: no persistent compilation cache, even where
# the environment (the test suite) names one. Every script imports this module first.
jax.config.update("jax_enable_compilation_cache", False)


def environment(dtype) -> dict:
    dev = jax.devices()[0]
    return {
        "device": f"{dev.platform}:{getattr(dev, 'device_kind', '')}",
        "device_count": jax.device_count(),
        "cpu_count": os.cpu_count(),
        "cpu": platform.processor() or platform.machine(),
        "dtype": str(np.dtype(dtype)),
        "jax": jax.__version__,
        "python": platform.python_version(),
    }


def add_suite_args(parser, name):
    """The options every timing script shares: --dtype, --repeat, --quick and --out
    (default ``benchmarks/results/<name>.json``)."""
    parser.add_argument("--dtype", choices=["float64", "float32"], default="float64")
    parser.add_argument("--repeat", type=int, default=5)
    parser.add_argument("--quick", action="store_true", help="tiny sizes, for the tests")
    parser.add_argument("--out", default=os.path.join(os.path.dirname(os.path.abspath(
        __file__)), "results", f"{name}.json"))
    return parser


def setup_jax(dtype_name):
    """Enable float64 when asked (before any array is made); returns (jax, jnp, dtype)."""
    if dtype_name == "float64":
        jax.config.update("jax_enable_x64", True)
    import jax.numpy as jnp

    return jax, jnp, jnp.dtype(dtype_name)


def timed(fn, *, repeat=5):
    """(first call incl. compilation, median of ``repeat`` later calls), in seconds.

    Every call is waited for with ``block_until_ready``.
    """
    start = time.perf_counter()
    jax.block_until_ready(fn())
    first = time.perf_counter() - start
    runs = []
    for _ in range(repeat):
        start = time.perf_counter()
        jax.block_until_ready(fn())
        runs.append(time.perf_counter() - start)
    return first, float(np.median(runs))


def per_item_median(fn, count, *, blocks=5):
    """Median seconds per item of a host-side loop ``fn(lo, hi)`` over items [lo, hi),
    timed in ``blocks`` blocks after one warm-up item. The per-plan Python baselines are
    timed this way: a single pass over a shared machine is too noisy to quote."""
    fn(0, 1)
    edges = np.linspace(0, count, blocks + 1).astype(int)
    per = []
    for lo, hi in zip(edges[:-1], edges[1:]):
        if hi > lo:
            start = time.perf_counter()
            fn(lo, hi)
            per.append((time.perf_counter() - start) / (hi - lo))
    return float(np.median(per))


def numpy_error_dynamics(vehicle):
    """A plain-numpy ``(A₀, d, W)`` of (27), (39), (43) for the per-plan baselines, written
    independently of the library: returns ``f(velocity) -> (A₀, d)`` and ``W``."""
    a = np.asarray(vehicle.damping, np.float64)
    b = np.asarray(vehicle.input_matrix, np.float64)
    k = np.asarray(vehicle.gains, np.float64)
    mismatch = a - b @ np.asarray(vehicle.feedforward_inverse, np.float64) @ np.asarray(
        vehicle.model_damping, np.float64)
    w = np.zeros((6, 6))
    w[:3, :3] = np.asarray(vehicle.noise, np.float64)

    def at(velocity):
        u, v, r = (float(x) for x in velocity)
        a0 = np.zeros((6, 6))
        a0[:3, :3] = a - b @ k[:, :3]
        a0[:3, 3:] = -b @ k[:, 3:]
        a0[3:, :3] = np.eye(3)
        a0[3:, 3:] = np.array([[0, -r, 0], [r, 0, 0], [-v, u, 0]]).T
        return a0, np.r_[mismatch @ np.array([u, v, r]), np.zeros(3)]

    return at, w


def random_plans(rng, batch, m=3):
    """Random unique plans of the paper vehicle: speeds 0.1-0.5 m/s, yaw rates within
    ±0.3 rad/s, small sway, durations 2-12 s."""
    u = rng.uniform(0.1, 0.5, (batch, m))
    v = rng.uniform(-0.05, 0.05, (batch, m))
    r = rng.uniform(-0.3, 0.3, (batch, m))
    return np.stack([u, v, r], -1), rng.uniform(2.0, 12.0, (batch, m))


def write_json(path, payload):
    os.makedirs(os.path.dirname(os.path.abspath(path)), exist_ok=True)
    with open(path, "w") as f:
        json.dump(payload, f, indent=2)
    print(f"wrote {path}")
