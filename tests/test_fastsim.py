"""jaxsusp.fastsim (compiled C++ loop through the XLA FFI) against jaxsusp.simulate's
lax.scan path (``engine="scan"``), the independent implementation of the same loop (itself
checked against NumPy/scipy in test_simulate), on the project's plant sizes (unrolled
kernels) and an odd size (generic kernel), with saturation binding, delays, per-sample gains
and roads, and divergence. test_engine_dispatch covers the delay processes, controllers,
actuators and gradients across the dispatch boundary."""
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from jaxsusp import controllers, fastsim, presets, roads
from jaxsusp.discretize import discretize
from jaxsusp.options import Execution
from jaxsusp.plants import LinearPlant
from jaxsusp.simulate import simulate

jax.config.update("jax_enable_x64", True)

needs_kernel = pytest.mark.skipif(not fastsim.available(),
                                  reason="no C++ compiler: the compiled kernel is optional")
DT = 1e-3
FIELDS = ("sum_sq", "peak", "n_violations", "bounds", "diverged", "diverged_at")


def _reference(plant, K, w, delay, u_max, dtype):
    ctrl = controllers.StateFeedback(jnp.asarray(K))
    return simulate(plant, ctrl, jnp.asarray(w), dt=DT, input_delay=delay or None,
                    actuator=controllers.actuator(u_max),
                    execution=Execution(dtype=dtype, engine="scan"))


def _assert_same(a, b, rtol):
    for f in FIELDS:
        x, y = np.asarray(getattr(a, f)), np.asarray(getattr(b, f))
        assert x.shape == y.shape, f
        if x.dtype.kind == "f":
            np.testing.assert_allclose(y, x, rtol=rtol, atol=1e-300, err_msg=f)
        else:
            np.testing.assert_array_equal(y, x, err_msg=f)


@needs_kernel
@pytest.mark.parametrize("dtype,rtol", [(jnp.float64, 1e-11), (jnp.float32, 2e-4)])
def test_half_car_matches_simulate_with_saturation_and_delay(dtype, rtol):
    """37 samples (not a multiple of the 16-sample block), per-sample masses, ISO road with
    the rear lag, 20 ms delay, a skyhook gain strong enough that the 150 N saturation binds."""
    B, T = 37, 1500
    ms = np.linspace(454.5, 555.5, B)
    prm = presets.PRESETS["halfcar_liu2020"].params
    w = np.asarray(roads.half_car_iso_road(jax.random.PRNGKey(3), DT, T, 12.5, "B", prm["a"],
                                           prm["b"]).w)  # (T, 2) road velocities
    plant = presets.build("halfcar_liu2020", ms=jnp.asarray(ms))
    K = np.zeros((2, 8))
    K[0, 2] = K[1, 3] = -4000.0
    ref = _reference(plant, K, w, 0.02, 150.0, dtype)
    got = fastsim.simulate_lti(plant, K, w, dt=DT, input_delay=0.02, u_max=150.0, dtype=dtype)
    _assert_same(ref, got, rtol)
    assert np.max(np.asarray(ref.peak)[:, list(plant.output_names).index("force_front")]) \
        == pytest.approx(150.0)  # the saturation is active, so it is tested


@needs_kernel
def test_quarter_car_per_sample_gain_and_road_and_jit():
    """Unrolled 4-state kernel; per-sample K (B, m, n) and roads (B, T, q); inside jax.jit."""
    B, T = 20, 1200
    rng = np.random.default_rng(0)
    ms = rng.uniform(256, 384, B)
    plant = presets.build("quarter_it2_nonfragile", ms=jnp.asarray(ms))
    K = np.zeros((B, 1, 4))
    K[:, 0, 1] = -rng.uniform(500, 3000, B)
    K[:, 0, 0] = rng.uniform(0, 5000, B)
    w = rng.normal(0, 0.05, (B, T, 1))
    dp = discretize(plant, DT)
    got = jax.jit(lambda p, k, w: fastsim.simulate_lti(p, k, w, input_delay=0.035,
                                                       dtype=jnp.float64))(dp, K, w)
    ctrl = controllers.StateFeedback(jnp.asarray(K))
    ref = simulate(plant, ctrl, jnp.asarray(w), dt=DT, input_delay=0.035,
                   execution=Execution(dtype=jnp.float64, engine="scan"))
    _assert_same(ref, got, 1e-11)


@needs_kernel
def test_generic_size_and_divergence_flags_match():
    """A random 5-state, 2-input, 3-disturbance, 3-output plant (the runtime-size kernel) with
    gains that destabilise some samples: the same samples diverge at the same step and their
    metrics stop there."""
    rng = np.random.default_rng(1)
    B, T, n, m, q, p = 18, 800, 5, 2, 3, 3
    A = rng.normal(size=(B, n, n)) - 3.0 * np.eye(n)
    plant = LinearPlant(jnp.asarray(A), jnp.asarray(rng.normal(size=(B, n, m))),
                        jnp.asarray(rng.normal(size=(B, n, q))),
                        jnp.asarray(rng.normal(size=(B, p, n))),
                        jnp.asarray(rng.normal(size=(B, p, m))),
                        jnp.asarray(rng.normal(size=(B, p, q))),
                        jnp.asarray(np.full((B, p), 2.0)), output_names=("a", "b", "c"))
    K = rng.normal(size=(B, m, n)) * np.linspace(0, 30, B)[:, None, None]
    w = rng.normal(size=(T, q))
    ref = _reference(plant, K, w, 0.003, np.inf, jnp.float64)
    got = fastsim.simulate_lti(plant, K, w, dt=DT, input_delay=0.003, dtype=jnp.float64)
    div = np.asarray(ref.diverged)
    assert 0 < div.sum() < B  # both kinds of sample are present
    _assert_same(ref, got, 1e-10)


@needs_kernel
def test_bad_input_is_named():
    plant = presets.build("quarter_it2_nonfragile")
    w = np.zeros((10, 1))
    with pytest.raises(ValueError, match="controller gain K"):
        fastsim.simulate_lti(plant, np.zeros((1, 3)), w, dt=DT)
    with pytest.raises(ValueError, match="input_delay"):
        fastsim.simulate_lti(plant, np.zeros((1, 4)), w, dt=DT, input_delay=-0.01)
    with pytest.raises(ValueError, match="u_max"):
        fastsim.simulate_lti(plant, np.zeros((1, 4)), w, dt=DT, u_max=0.0)
    with pytest.raises(ValueError, match="dt"):
        fastsim.simulate_lti(plant, np.zeros((1, 4)), w)
    with pytest.raises(ValueError, match="w has shape"):
        fastsim.simulate_lti(plant, np.zeros((1, 4)), np.zeros((10, 2)), dt=DT)
    with pytest.raises(ValueError, match="state delay"):
        fastsim.simulate_lti(_state_delay_plant(), np.zeros((1, 4)), w, dt=DT)


def test_without_a_compiler_the_kernel_reports_unavailable(monkeypatch, tmp_path):
    """No compiler: available() is False and simulate_lti raises KernelUnavailable, naming
    the cause, instead of failing somewhere inside JAX."""
    monkeypatch.setattr(fastsim, "_STATE", {})
    monkeypatch.setenv("CXX", str(tmp_path / "no-such-compiler"))
    monkeypatch.setenv("JAXSUSP_CACHE", str(tmp_path / "cache"))
    assert fastsim.available() is False
    with pytest.raises(fastsim.KernelUnavailable):
        fastsim.simulate_lti(presets.build("quarter_it2_nonfragile"), np.zeros((1, 4)),
                             np.zeros((10, 1)), dt=DT)


@needs_kernel
def test_gradient_in_the_gain_matches_jax_grad_through_simulate():
    """Reverse mode (the adjoint kernel) of the mean RMS body acceleration in K against
    jax.grad through the lax.scan simulator, f64, with the delay and a binding saturation;
    a shared gain (the VJP of the broadcast sums the per-sample gradients)."""
    B, T = 21, 1200
    ms = np.linspace(454.5, 555.5, B)
    prm = presets.PRESETS["halfcar_liu2020"].params
    w = np.asarray(roads.half_car_iso_road(jax.random.PRNGKey(5), DT, T, 12.5, "B", prm["a"],
                                           prm["b"]).w)  # (T, 2)
    plant = presets.build("halfcar_liu2020", ms=jnp.asarray(ms))
    K0 = np.zeros((2, 8))
    K0[0, 2] = K0[1, 3] = -4000.0
    K0[0, 0] = 800.0

    def rms(res):
        return jnp.mean(jnp.sqrt(res.sum_sq[:, 0] / res.n_steps))

    ref = jax.grad(lambda K: rms(_reference(plant, K, w, 0.02, 150.0, jnp.float64)))(
        jnp.asarray(K0))
    got = jax.jit(jax.grad(lambda K: rms(fastsim.simulate_lti(
        plant, K, w, dt=DT, input_delay=0.02, u_max=150.0, dtype=jnp.float64))))(
        jnp.asarray(K0))
    np.testing.assert_allclose(np.asarray(got), np.asarray(ref), rtol=1e-9,
                               atol=1e-12 * float(jnp.max(jnp.abs(ref))))
    assert float(jnp.max(jnp.abs(ref))) > 0
    # every output row weighted (the kernel drops rows with a zero cotangent: test both)
    wts = jnp.linspace(0.5, 2.0, 8)
    mix = lambda res: jnp.sum(wts * jnp.mean(res.sum_sq, 0)) / res.n_steps  # noqa: E731
    ref = jax.grad(lambda K: mix(_reference(plant, K, w, 0.02, 150.0, jnp.float64)))(
        jnp.asarray(K0))
    got = jax.grad(lambda K: mix(fastsim.simulate_lti(
        plant, K, w, dt=DT, input_delay=0.02, u_max=150.0, dtype=jnp.float64)))(
        jnp.asarray(K0))
    np.testing.assert_allclose(np.asarray(got), np.asarray(ref), rtol=1e-9,
                               atol=1e-12 * float(jnp.max(jnp.abs(ref))))


@needs_kernel
def test_gradients_beyond_the_gain_come_from_the_scan_and_diverged_ones_are_nan():
    """A plant-parameter gradient (not covered by the adjoint kernel) is reverse mode
    through the lax.scan loop on the same operands: equal to jax.grad of the scan path; a
    diverged sample's gain gradient is NaN, not a number."""
    plant = presets.build("quarter_it2_nonfragile")
    w = np.random.default_rng(2).normal(0, 0.1, (400, 1))
    K = jnp.asarray([[800.0, -1500.0, 0.0, 0.0]])

    def f(ms, K, engine):
        p = presets.build("quarter_it2_nonfragile", ms=ms)
        return jnp.sum(simulate(p, controllers.StateFeedback(K), w, dt=DT,
                                execution=Execution(dtype=jnp.float64, engine=engine)).sum_sq)

    got = jax.grad(f, argnums=(0, 1))(320.0, K, "kernel")
    ref = jax.grad(f, argnums=(0, 1))(320.0, K, "scan")
    np.testing.assert_allclose(float(got[0]), float(ref[0]), rtol=1e-9)
    np.testing.assert_allclose(np.asarray(got[1]), np.asarray(ref[1]), rtol=1e-9)
    assert float(ref[0]) != 0.0
    K_bad = jnp.asarray([[0.0, 2e5, 0.0, 0.0]])  # positive body-velocity feedback: diverges
    res = fastsim.simulate_lti(plant, K_bad, w, dt=DT, dtype=jnp.float64)
    assert res.diverged.shape == () and bool(res.diverged)  # an unbatched plant: S = ()
    g = jax.grad(lambda K: jnp.sum(fastsim.simulate_lti(plant, K, w, dt=DT,
                                                        dtype=jnp.float64).sum_sq))(K_bad)
    assert np.all(np.isnan(np.asarray(g)))


def _state_delay_plant():
    A = -np.eye(4)
    return LinearPlant(jnp.asarray(A), jnp.ones((4, 1)), jnp.ones((4, 1)), jnp.eye(4),
                       jnp.zeros((4, 1)), jnp.zeros((4, 1)), jnp.full((4,), np.inf),
                       A_d=jnp.asarray(0.1 * np.eye(4)), output_names=("a", "b", "c", "d"))
