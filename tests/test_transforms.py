"""jit / vmap / grad compose with propagate; no recompilation; no deadlock."""

import os
import subprocess
import sys
import textwrap

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from jax.test_util import check_grads

import uncertainty_jax as uj
from conftest import random_plans


@pytest.mark.slow
def test_vmap_equals_loop(tank):
    rng = np.random.default_rng(0)
    plans = random_plans(rng, 5)
    times = np.linspace(0, 6, 4)
    batched = uj.propagate(tank, plans, times)
    for i in range(5):
        one = uj.propagate(tank, uj.Plan(plans.velocities[i], plans.durations[i]), times)
        np.testing.assert_allclose(np.asarray(batched.cov[i]), np.asarray(one.cov), atol=1e-16)
        np.testing.assert_allclose(np.asarray(batched.mean[i]), np.asarray(one.mean), atol=1e-16)
    # jax.vmap over propagate itself agrees with its own batching.
    vm = jax.vmap(lambda v, d: uj.propagate(tank, uj.Plan(v, d), times).cov)(
        plans.velocities, plans.durations)
    np.testing.assert_allclose(np.asarray(vm), np.asarray(batched.cov), rtol=1e-13, atol=1e-17)


def test_jit_equals_eager(tank, paper):
    times = jnp.linspace(0, 30, 11)
    eager = uj.propagate(tank, paper, times)
    jitted = jax.jit(uj.propagate)(tank, paper, times)
    assert bool(jitted.valid)
    for a, b in zip(jax.tree_util.tree_leaves(jitted), jax.tree_util.tree_leaves(eager)):
        np.testing.assert_allclose(np.asarray(a), np.asarray(b), rtol=1e-12, atol=1e-17)


def objective(tank, times):
    def f(velocities, durations):
        out = uj.propagate(tank, uj.Plan(velocities, durations), times)
        return jnp.sum(out.cov[..., 4, 4]) + jnp.sum(out.mean[..., 4] ** 2)
    return f


@pytest.mark.slow
def test_gradients_match_finite_differences(tank, paper):
    # Times strictly inside maneuvers: the moments are smooth there.
    times = jnp.array([5.0, 15.0, 24.0, 29.0])
    f = objective(tank, times)
    check_grads(f, (paper.velocities, paper.durations), order=1, modes=["fwd", "rev"],
                atol=1e-6, rtol=1e-6)
    # And an explicit central difference on one duration, against jax.grad.
    g = jax.grad(f, argnums=1)(paper.velocities, paper.durations)
    h = 1e-6
    e = jnp.zeros(3).at[1].set(h)
    fd = (f(paper.velocities, paper.durations + e) - f(paper.velocities, paper.durations - e)) / (2 * h)
    assert abs(float(g[1]) - float(fd)) < 1e-6 * max(1.0, abs(float(fd)))
    jac = jax.jacfwd(lambda v: uj.propagate(tank, uj.Plan(v, paper.durations), times).mean)(
        paper.velocities)
    assert jac.shape == (4, 6, 3, 3) and bool(jnp.all(jnp.isfinite(jac)))


def test_second_batch_does_not_recompile(tank):
    rng = np.random.default_rng(1)
    times = np.linspace(0, 6, 5)
    uj.propagate(tank, random_plans(rng, 16), times).cov.block_until_ready()
    from uncertainty_jax._propagate import _propagate_batched
    before = _propagate_batched._cache_size()
    out = uj.propagate(tank, random_plans(rng, 16), times)
    out.cov.block_until_ready()
    assert _propagate_batched._cache_size() == before


def test_library_jit_passes_its_options_only_where_jax_takes_them(monkeypatch):
    # An option that no XLA knows: the call that would compile with it must fail, which
    # shows which calls carry the options (eager) and which go to the plain jit (under a
    # user's jit, grad or vmap: JAX refuses options for enclosed programs).
    from uncertainty_jax import _jit
    assert _jit.compiler_options_for("0.9.2") == {"xla_cpu_use_fusion_emitters": False}
    assert _jit.compiler_options_for("0.12.1") == {}
    monkeypatch.setattr(_jit, "COMPILER_OPTIONS", {"xla_no_such_option_for_this_test": 1})
    f = _jit.jit(lambda x, *, k: jnp.sin(x) * k, static_argnames="k")
    x = jnp.linspace(0.0, 1.0, 5)
    expected = np.sin(np.linspace(0.0, 1.0, 5)) * 2.0
    np.testing.assert_allclose(np.asarray(jax.jit(lambda y: f(y, k=2.0))(x)), expected,
                               rtol=1e-6)
    np.testing.assert_allclose(np.asarray(jax.vmap(lambda y: f(y, k=2.0))(x)), expected,
                               rtol=1e-6)
    np.testing.assert_allclose(np.asarray(jax.grad(lambda y: f(y, k=2.0).sum())(x)),
                               2.0 * np.cos(np.linspace(0.0, 1.0, 5)), rtol=1e-6)
    with pytest.raises(Exception, match="xla_no_such_option_for_this_test"):
        f(x, k=2.0)
    # The library's own programs run eagerly with the installed jaxlib's options.
    import jaxlib
    monkeypatch.setattr(_jit, "COMPILER_OPTIONS", _jit.compiler_options_for(jaxlib.__version__))
    g = _jit.jit(lambda x: jnp.cos(x))
    np.testing.assert_allclose(np.asarray(g(x)), np.cos(np.linspace(0.0, 1.0, 5)), rtol=1e-6)
    assert g._cache_size() >= 1
    assert "cos" in g.lower(x).as_text()  # jax.jit's own methods are there too


def test_vmap_rows_equals_vmap_for_one_row_and_many():
    from uncertainty_jax._batching import vmap_rows

    def fn(tree, scale):
        return {"s": jnp.sum(tree["a"] * scale) + tree["b"], "v": tree["a"] * tree["b"]}

    rng = np.random.default_rng(7)
    for rows in (1, 3):
        tree = {"a": jnp.asarray(rng.normal(size=(rows, 4))),
                "b": jnp.asarray(rng.normal(size=(rows,)))}
        scale = jnp.asarray(rng.normal(size=(4,)))
        got = vmap_rows(fn, in_axes=(0, None))(tree, scale)
        want = jax.vmap(fn, in_axes=(0, None))(tree, scale)
        for key in ("s", "v"):
            assert got[key].shape == want[key].shape
            np.testing.assert_allclose(np.asarray(got[key]), np.asarray(want[key]),
                                       rtol=1e-14)


def test_invalid_values_under_jit_are_flagged(tank, paper):
    f = jax.jit(lambda v, d, t: uj.propagate(tank, uj.Plan(v, d), t))
    ok = f(paper.velocities, paper.durations, jnp.array([1.0, 30.0]))
    assert bool(ok.valid)
    bad_time = f(paper.velocities, paper.durations, jnp.array([1.0, 31.0]))
    bad_dur = f(paper.velocities, paper.durations.at[1].set(-1.0), jnp.array([1.0]))
    bad_vel = f(paper.velocities.at[0, 0].set(jnp.nan), paper.durations, jnp.array([1.0]))
    for out in (bad_time, bad_dur, bad_vel):
        assert not bool(out.valid) and int(out.result) == uj.RESULTS.invalid_input
        assert bool(jnp.all(jnp.isnan(out.cov)))
    assert int(ok.result) == uj.RESULTS.successful


DEADLOCK_SCRIPT = textwrap.dedent("""
    import jax, numpy as np
    jax.config.update("jax_enable_x64", True)
    import uncertainty_jax as uj
    rng = np.random.default_rng(0)
    veh = uj.towing_tank()
    n = 2500
    vel = np.stack([rng.uniform(0.1, 0.5, (n, 3)), np.zeros((n, 3)),
                    rng.uniform(-0.3, 0.3, (n, 3))], -1)
    dur = rng.uniform(2, 12, (n, 3))
    times = np.sum(dur, -1, keepdims=True)
    for i in range(4):
        out = uj.propagate(veh, uj.Plan(vel, dur), times)
        out.cov.block_until_ready()
        assert bool(out.valid.all())
    print("OK", jax.__version__)
""")


@pytest.mark.slow
def test_large_batches_called_repeatedly_do_not_hang():
    """jaxlib 0.10.0-0.10.2 hung on the second call of such a batch on our 2-core CPUs
    (a large jitted, vmapped scan with expm inside); pyproject.toml rules them out."""
    env = dict(os.environ)
    proc = subprocess.run([sys.executable, "-c", DEADLOCK_SCRIPT], capture_output=True,
                          text=True, timeout=300, env=env)
    assert proc.returncode == 0, proc.stderr[-2000:]
    assert proc.stdout.startswith("OK")
