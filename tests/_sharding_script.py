"""Run by test_sharding.py in a subprocess: XLA_FLAGS must be set before JAX starts."""
import os
os.environ["XLA_FLAGS"] = "--xla_force_host_platform_device_count=4"
import jax, numpy as np
jax.config.update("jax_enable_x64", True)
from jax.sharding import Mesh, NamedSharding, PartitionSpec as P
import uncertainty_jax as uj
assert jax.device_count() == 4
mesh = Mesh(np.array(jax.devices()), ("plans",))
rng = np.random.default_rng(0)
n = 64
vel = np.stack([rng.uniform(0.1, 0.5, (n, 3)), np.zeros((n, 3)), rng.uniform(-0.3, 0.3, (n, 3))], -1)
dur = rng.uniform(2, 12, (n, 3))
times = np.linspace(0, 1, 11) * dur.sum(-1, keepdims=True)
v = uj.towing_tank()
sv = jax.device_put(vel, NamedSharding(mesh, P("plans")))
sd = jax.device_put(dur, NamedSharding(mesh, P("plans")))
st = jax.device_put(times, NamedSharding(mesh, P("plans")))
ref = uj.propagate(v, uj.Plan(vel, dur), times)
out = uj.propagate(v, uj.Plan(sv, sd), st)
assert len(out.cov.sharding.device_set) == 4 and out.cov.sharding.spec[0] == "plans"
f = jax.jit(lambda a, b, c: uj.propagate(v, uj.Plan(a, b), c))
o2 = f(sv, sd, st)
assert len(o2.cov.sharding.device_set) == 4 and o2.cov.sharding.spec[0] == "plans"
np.testing.assert_allclose(np.asarray(out.cov), np.asarray(ref.cov), rtol=1e-12, atol=1e-15)
np.testing.assert_allclose(np.asarray(o2.cov), np.asarray(ref.cov), rtol=1e-12, atol=1e-15)
wall = uj.Segment([1.0, -1.0], [1.0, 1.0])
p = jax.jit(lambda a, b: uj.pass_probability(v, uj.Plan(a, b), [wall]))(sv, sd)
assert len(p.sharding.device_set) == 4
# Some of these plans pass the wall with P ~ 1e-62, where the rounding of the log-space
# sums (different per shard) shows at the 1e-12 relative level.
np.testing.assert_allclose(np.asarray(p), np.asarray(uj.pass_probability(v, uj.Plan(vel, dur), [wall])), rtol=1e-10)
lib = uj.ManeuverLibrary(v, vel[:8, 0], dur[:8, 0])
seq = jax.device_put(lib.enumerate(2), NamedSharding(mesh, P("plans")))
lo = jax.jit(lib.propagate)(seq)
assert len(lo.cov.sharding.device_set) == 4
np.testing.assert_allclose(np.asarray(lo.cov), np.asarray(lib.propagate(lib.enumerate(2)).cov), rtol=1e-12)
# hlo check: no all-gather in the jitted propagate
txt = f.lower(sv, sd, st).compile().as_text()
assert "all-gather" not in txt and "all-to-all" not in txt and "callback" not in txt.lower()
print("sharding ok")
