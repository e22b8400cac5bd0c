"""The benchmark's plain C reference (jaxsusp/_kernels/bench_ref.c, built on the fly) computes
the user workload's loop: its sums of squares of all eight outputs agree with simulate's
lax.scan path and with its kernel path on the same arrays (float32 rounding), so the
benchmark's ratios compare the same work."""
import jax.numpy as jnp
import numpy as np
import pytest

from jaxsusp.experiments import bench


def test_c_reference_computes_the_user_workload():
    fn = bench._c_reference()
    if fn is None:
        pytest.fail("no C compiler: the benchmark's reference cannot be built")
    B, T = 37, 400                      # not a multiple of the 16-sample block
    rate, ss = bench.bench_c_user(fn, B, T)
    assert rate > 0
    ms, w, keys = bench._user_inputs(B, T)
    K = jnp.asarray(bench.K_BENCH, jnp.float32)
    ref = bench._user_simulate(K, ms, w, keys, "scan", "trajectory")
    got = np.asarray(ss)
    want = np.asarray(ref.sum_sq)
    assert got.shape == want.shape == (B, 8)
    assert np.all(want[:, 0] > 0)
    np.testing.assert_allclose(got, want, rtol=2e-4)
    # and the kernel path of the same call (engine auto) matches both
    auto = bench._user_simulate(K, ms, w, keys, "auto", "trajectory")
    np.testing.assert_allclose(np.asarray(auto.sum_sq), want, rtol=2e-4)


def test_c_reference_computes_the_seeds_loops():
    """The seeds' rows (fixed per-sample delay, output feedback with Bernoulli delays, PDC
    gains with faults, the lateral model's state delay released from x0): the C loop's sums
    of squares agree with simulate's lax.scan on the same arrays."""
    from jaxsusp import simulate as sim
    from jaxsusp.discretize import discretize
    from jaxsusp.options import Execution

    fn = bench._c_reference()
    if fn is None:
        pytest.fail("no C compiler: the benchmark's reference cannot be built")
    B, T = 37, 400
    configs = bench._seed_configurations(B, T)
    assert any("state delay" in name for name in configs)
    for name, (kw, c) in configs.items():
        dp = discretize(kw.pop("plant"), bench.DT)
        _, ss = bench.bench_c(fn, dp, c["K"], kw["w"], c["off"], c["cap"], c["u_max"],
                              c.get("eff"), c.get("x0"), c.get("soff"), c.get("scap", 1))
        ref = sim.simulate(dp, kw.pop("controller"), kw.pop("w"), stability_test="trajectory",
                           execution=Execution(dtype=jnp.float32, engine="scan"), **kw)
        want = np.asarray(ref.sum_sq)
        assert not np.any(np.asarray(ref.diverged)), name
        assert np.all(want[:, 0] > 0), name
        np.testing.assert_allclose(np.asarray(ss), want, rtol=2e-4, err_msg=name)
