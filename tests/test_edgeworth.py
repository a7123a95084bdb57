"""The Edgeworth law of the crossing rates: the third cumulants of (p, ṗ) from the
extended moments, and the Rice intensity under the one-term series, each against an
independent reference (a brute-force integral of the density, sample cumulants, the
moment ODEs integrated by solve_ivp)."""

import itertools
import json
import os
import sys

import jax
import jax.test_util
import jax.numpy as jnp
import numpy as np
import pytest

import uncertainty_jax as uj
from _reference import edgeworth_crossing_rate, ekf_ode_moments
from uncertainty_jax import _crossings, _risk
from uncertainty_jax._extended import knot_moments
from uncertainty_jax._nonlinear import local_velocity, risk_block


def _symmetric(t):
    return sum(np.transpose(t, perm) for perm in itertools.permutations(range(3))) / 6.0


def _case(seed, skew=0.25):
    """Moments of (p, ṗ) near an edge, and third cumulants of a given size in standard
    deviations."""
    rng = np.random.default_rng(seed)
    b = rng.normal(size=(4, 4))
    p = b @ b.T * 0.04 + 0.01 * np.eye(4)
    m = np.array([0.2, 0.1, 0.05, 0.3]) + 0.1 * rng.normal(size=4)
    sd = np.sqrt(np.diag(p))
    k3 = _symmetric(skew * rng.uniform(-1, 1, size=(4, 4, 4))) * np.einsum(
        "i,j,k->ijk", sd, sd, sd)
    return m, p, k3


BENCHMARKS = os.path.join(os.path.dirname(os.path.dirname(os.path.abspath(__file__))),
                          "benchmarks")
EDGE = (np.array([-0.3, -0.2]), np.array([0.8, 0.6]), np.array([0.6, -0.8]), 0.9)


@pytest.mark.parametrize("seed", range(4))
def test_rate_against_a_brute_force_integral_of_the_series(seed):
    """The closed-form correction (the cubic's weighted means over ṡ, the span's
    nodes) against the density's product-rule integral (80 × 80 nodes): the factor to
    1 % with the default 4 nodes over the span (the Gaussian rate itself is within
    0.5 % there), to 5e-4 with 16; the Gaussian alone unchanged when the cumulants
    vanish; both counted directions, and both at once."""
    m, p, k3 = _case(seed)
    a, u, n, length = EDGE
    args = (jnp.asarray(m[None]), jnp.asarray(p[None]), a, u, n, length)
    both = np.exp(np.asarray(_crossings.log_crossing_rate(
        *args, jnp.asarray([[1.0, -1.0]]), jnp.asarray(k3[None]))))[0]
    for j, sign in enumerate((1.0, -1.0)):
        gauss, edge = edgeworth_crossing_rate(m, p, k3, a, u, n, length, sign)
        kappa = jnp.asarray([sign])
        lib_g = float(jnp.exp(_crossings.log_crossing_rate(*args, kappa)[0]))
        lib_0 = float(jnp.exp(_crossings.log_crossing_rate(*args, kappa,
                                                           jnp.zeros((1, 4, 4, 4)))[0]))
        lib_e = float(jnp.exp(_crossings.log_crossing_rate(*args, kappa,
                                                           jnp.asarray(k3[None]))[0]))
        assert lib_0 == pytest.approx(lib_g, rel=1e-14)
        assert lib_g == pytest.approx(gauss, rel=5e-3)
        assert abs(edge / gauss - 1) > 0.03  # the series does change the rate here
        assert lib_e / lib_g == pytest.approx(edge / gauss, rel=1e-2)
        assert both[j] == pytest.approx(lib_e, rel=1e-12)
    old = _crossings.TAU_NODES
    try:
        _crossings.TAU_NODES = 16
        for sign in (1.0, -1.0):
            gauss, edge = edgeworth_crossing_rate(m, p, k3, a, u, n, length, sign)
            lib_g, lib_e = (float(jnp.exp(_crossings.log_crossing_rate(
                *args, jnp.asarray([sign]), k)[0])) for k in (None, jnp.asarray(k3[None])))
            assert lib_g == pytest.approx(gauss, rel=1e-4)
            assert lib_e / lib_g == pytest.approx(edge / gauss, rel=5e-4)
    finally:
        _crossings.TAU_NODES = old


def test_skew_factor_is_positive_smooth_and_the_series_where_it_holds():
    r = jnp.linspace(-5.0, 20.0, 2001)
    f = np.exp(np.asarray(_crossings._skew_factor(r)))
    assert np.all(f > 0) and np.all(np.diff(f) > 0)
    mid = (r > _crossings.SKEW_FLOOR - 1) & (r < 1)
    np.testing.assert_allclose(f[mid], 1 + np.asarray(r)[mid], rtol=1e-12)
    slope = np.asarray(jax.vmap(jax.grad(lambda x: jnp.exp(_crossings._skew_factor(x))))(
        jnp.asarray([_crossings.SKEW_FLOOR - 1, 1.0])))
    np.testing.assert_allclose(slope, 1.0, rtol=1e-6)
    assert np.all(np.isfinite(np.asarray(jax.vmap(jax.grad(_crossings._skew_factor))(r))))


def test_position_cumulants_against_samples():
    """The third cumulants of (p, ṗ) = (r + J e_xy, J v(ν_r, e)) of a Gaussian error
    (κ = 0: only the velocity's curvature in the heading error skews them), against
    the sample cumulants of 4·10⁶ draws (their standard error is about 2·10⁻³ in units
    of the standard deviations), with a heading spread of 0.1 rad. The formula is the
    leading order in the spread; at 0.2 rad the terms it leaves out (of the sixth order)
    were 20 % of the largest skewness. And the linear part's contraction against
    einsum."""
    rng = np.random.default_rng(1)
    nu = np.array([0.3, 0.02, 0.2])
    mean = np.array([0.01, -0.02, 0.0, 0.05, -0.1, 0.25])
    b = rng.normal(size=(6, 6))
    cov = b @ b.T * 0.0005 + np.diag([1e-4, 1e-4, 1e-4, 1e-3, 1e-3, 0.01])
    ref = np.array([[1.0, 2.0, 0.7]])
    m, p, k3 = _crossings.position_moments(
        jnp.asarray(mean[None]), jnp.asarray(cov[None]), jnp.asarray(ref), jnp.asarray(nu[None]),
        0.0, True, jnp.zeros((1, 5, 5, 5)))
    e = rng.multivariate_normal(mean, cov, size=4_000_000)
    vel = np.asarray(jax.vmap(local_velocity, in_axes=(None, 0))(jnp.asarray(nu), jnp.asarray(e)))
    c, s = np.cos(0.7), np.sin(0.7)
    rot = np.array([[c, -s], [s, c]])
    y = np.concatenate([ref[0, :2] + e[:, 3:5] @ rot.T, vel @ rot.T], 1)
    dev = y - y.mean(0)
    sample = np.einsum("si,sj,sk->ijk", dev, dev, dev, optimize=True) / len(y)
    sd = np.sqrt(np.diag(np.cov(y.T)))
    scale = np.einsum("i,j,k->ijk", sd, sd, sd)
    assert np.max(np.abs(sample / scale)) > 0.05  # skewed, and measurably so
    np.testing.assert_allclose(np.asarray(k3[0]) / scale, sample / scale, atol=1e-2)
    h = rng.normal(size=(4, 6))
    kap = _symmetric(rng.normal(size=(6, 6, 6)))
    np.testing.assert_allclose(_crossings.contract3(jnp.asarray(h), jnp.asarray(kap)),
                               np.einsum("ai,bj,ck,ijk->abc", h, h, h, kap), rtol=1e-12)
    # The distinct entries that the crossing rates take, for a whitening (3, 4) per node.
    from uncertainty_jax._linalg import DISTINCT3, contract3_distinct
    hw = rng.normal(size=(5, 3, 4))
    kw = np.stack([_symmetric(x) for x in rng.normal(size=(5, 4, 4, 4))])
    full = np.einsum("nai,nbj,nck,nijk->nabc", hw, hw, hw, kw)
    np.testing.assert_allclose(contract3_distinct(jnp.asarray(hw), jnp.asarray(kw)),
                               np.stack([full[:, a, b, c] for a, b, c in DISTINCT3], -1),
                               rtol=1e-12)
    # Its derivative rule, both modes, against numerical differences (in symmetric
    # directions of k: the rule is that of a symmetric tensor).
    def sym_last3(t):
        return sum(jnp.transpose(t, (0,) + tuple(1 + np.asarray(perm)))
                   for perm in itertools.permutations(range(3))) / 6.0

    jax.test_util.check_grads(lambda a, b: contract3_distinct(a, sym_last3(b)),
                              (jnp.asarray(hw), jnp.asarray(kw)), order=1,
                              modes=("fwd", "rev"))


def test_third_moments_at_the_knots_against_the_moment_odes():
    """The extended propagation's κ after each event (the pair's end, and its midpoint
    by the same rule) against solve_ivp on the moment ODEs of ``_extended``, on the
    paper plan: the largest entry to 3 % of the largest, at every knot (on the states
    that the position and its velocity depend on, which the propagation returns)."""
    tank, plan = uj.towing_tank(), uj.paper_plan()
    out = knot_moments(tank, jnp.asarray(plan.velocities), jnp.asarray(plan.durations), 121,
                       jnp.zeros(6), jnp.zeros((6, 6)), 12)
    times, kappa = np.asarray(out[0]), np.asarray(out[6])
    ref_m, ref_c, ref_k = ekf_ode_moments(tank, plan.velocities, plan.durations, times,
                                          rtol=1e-8, atol=1e-12, third=True)
    ref_k = np.asarray(risk_block(ref_k.reshape(len(times), 6, 6, 6)))
    top = np.max(np.abs(ref_k))
    assert top > 0
    np.testing.assert_allclose(kappa[1:], ref_k[1:], atol=0.03 * top)


def test_the_tight_box_against_the_nonlinear_monte_carlo():
    """The fidelity benchmark's tight box inside the 0.35 rad/s turn, where the
    position's law is skewed (the vehicle lags its reference more often than it leads
    it): with the Gaussian law the Rice estimate of the default moments is optimistic,
    beyond twice the standard error of the stored nonlinear Monte Carlo (4·10⁴ paths,
    ``benchmarks/fidelity_mc.py``); with the Edgeworth law (the default) it is within
    0.002 of it. Both from the same moments and instants."""
    sys.path.insert(0, BENCHMARKS)
    try:
        from _fidelity_scenarios import PLANS, make_vehicle, scenarios, to_library
    finally:
        sys.path.remove(BENCHMARKS)
    name = "tight: box inside the turn"
    with open(os.path.join(BENCHMARKS, "results", "reference_fidelity_mc.json")) as f:
        truth = json.load(f)["scenarios"][name]
    plan_name, obs = scenarios()[name]
    vehicle_name, vel, dur = PLANS[plan_name]
    vehicle, obstacles = make_vehicle(vehicle_name), to_library(obs)
    vel, dur = jnp.asarray(vel, jnp.float64), jnp.asarray(dur, jnp.float64)
    parts, result = _risk._knot_process(vehicle, vel, dur, jnp.zeros(6), jnp.zeros((6, 6)),
                                        (12, 12), 101, "mean")
    assert int(result) == 0 and len(parts) == 5
    edgeworth = float(_risk._estimate(parts, obstacles, "adaptive", 121, "rice", False))
    gauss = float(_risk._estimate(parts[:4], obstacles, "adaptive", 121, "rice", False))
    default = float(uj.pass_probability(vehicle, uj.Plan(vel, dur), obstacles))
    assert default == pytest.approx(edgeworth, abs=1e-9)
    assert gauss - truth["pass"] > 2 * truth["se"]
    assert abs(edgeworth - truth["pass"]) < 0.002


def test_ndtr_over_h_against_scipy():
    """``Φ(z)/(φ(z) + zΦ(z))`` against scipy's scaled complementary error function,
    ``Φ/φ = √(π/2) erfcx(−z/√2)`` (accurate in the lower tail), across the switch to
    the asymptotic series at −8 (whose truncation is 6·10⁻⁵ relative there)."""
    from scipy.special import erfcx

    from uncertainty_jax._special import ndtr_over_h

    z = np.concatenate([np.linspace(-30.0, 8.0, 381), [-8.0 - 1e-9, -8.0 + 1e-9]])
    ratio = np.sqrt(np.pi / 2) * erfcx(-z / np.sqrt(2))
    want = 1.0 / (1.0 / ratio + z)
    np.testing.assert_allclose(np.asarray(ndtr_over_h(jnp.asarray(z))), want, rtol=1e-4)
    far = z < -20  # the series converges as z⁻⁸
    np.testing.assert_allclose(np.asarray(ndtr_over_h(jnp.asarray(z[far]))), want[far],
                               rtol=1e-7)
