import os
import pathlib

# XLA's compilation is most of this suite's time, and many tests compile the same
# programs (the paper plan, the tank). JAX's persistent compilation cache keeps them on
# disk, shared by the xdist workers, the subprocesses and the notebook kernels (which read
# the environment variables), and by later runs. Every program is cached, however quick
# to compile. A cache the caller chose is left alone; the benchmarks turn it off, so that
# their first-call times include compilation. A size bound turns on JAX's file lock around
# every read and write of the cache (unbounded, JAX takes no lock, and a process reading
# an entry that another is writing can load a torn executable and crash).
_CACHE = pathlib.Path(__file__).resolve().parent.parent / ".jax_cache"
os.environ.setdefault("JAX_COMPILATION_CACHE_DIR", str(_CACHE))
os.environ.setdefault("JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS", "0")
os.environ.setdefault("JAX_COMPILATION_CACHE_MAX_SIZE", str(4 << 30))

import jax  # noqa: E402
import numpy as np  # noqa: E402
import pytest  # noqa: E402

jax.config.update("jax_compilation_cache_dir", os.environ["JAX_COMPILATION_CACHE_DIR"])
jax.config.update("jax_persistent_cache_min_compile_time_secs",
                  float(os.environ["JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS"]))
jax.config.update("jax_compilation_cache_max_size",
                  int(os.environ["JAX_COMPILATION_CACHE_MAX_SIZE"]))

# The library follows its inputs' dtype and never touches the config; the tests run in
# float64 (float32 is tested explicitly, at a looser tolerance).
jax.config.update("jax_enable_x64", True)

import uncertainty_jax as uj  # noqa: E402


@pytest.fixture
def tank():
    return uj.towing_tank()


@pytest.fixture
def paper():
    return uj.paper_plan()


def fully_actuated(seed=0, q_scale=1.0, noise_scale=1e-3):
    """A fully actuated vehicle with coupled damping and correlated noise."""
    rng = np.random.default_rng(seed)
    a = -np.diag([0.4, 0.6, 0.5]) + 0.1 * rng.standard_normal((3, 3))
    b = np.diag([0.5, 0.4, 0.3]) + 0.05 * rng.standard_normal((3, 3))
    l = rng.standard_normal((3, 3))
    w = noise_scale * (l @ l.T + 0.1 * np.eye(3))
    k = uj.design_gains(a, b, q_scale * np.eye(6), 0.1 * np.eye(3), np.array([0.5, 0.0, 0.0]))
    # A model error in â and an imperfect b̂_inv make the forcing d of (43) non-zero.
    a_hat = a + 0.05 * rng.standard_normal((3, 3))
    b_inv = np.linalg.inv(b) @ (np.eye(3) + 0.05 * rng.standard_normal((3, 3)))
    return uj.Vehicle(a, b, w, k, b_inv, model_damping=a_hat)


def random_plans(rng, batch, m=3, dur_range=(2.0, 12.0)):
    u = rng.uniform(0.1, 0.5, (batch, m))
    v = rng.uniform(-0.05, 0.05, (batch, m))
    r = rng.uniform(-0.3, 0.3, (batch, m))
    vel = np.stack([u, v, r], -1)
    dur = rng.uniform(*dur_range, (batch, m))
    return uj.Plan(vel, dur)
