"""The lax.scan simulator against independent NumPy/scipy oracles."""
import jax
import jax.numpy as jnp
import numpy as np
import pytest
from scipy.integrate import solve_ivp
from scipy.linalg import expm

from jaxsusp import controllers as C
from jaxsusp import delays, metrics, presets
from jaxsusp.simulate import simulate

DT = 1e-3


def _zoh_np(A, B, dt):
    n, m = A.shape[0], B.shape[1]
    M = np.zeros((n + m, n + m))
    M[:n, :n], M[:n, n:] = A, B
    E = expm(M * dt)
    return E[:n, :n], E[:n, n:]


def numpy_loop(plant, K, w, dt, *, d_in=0, d_state=0, u_max=np.inf, eff=1.0, x0=None):
    """Method of steps with the same ZOH: u_k = sat(K x_{k-d}), x_{k+1} = Phi x_k + ...

    ``d_in`` may be an int or an int array of length n_steps (time-varying).
    """
    A, Bu, Bw = (np.asarray(plant.A), np.asarray(plant.B_u), np.asarray(plant.B_w))
    cols = [Bu, Bw] + ([np.asarray(plant.A_d)] if plant.A_d is not None else [])
    Phi, G = _zoh_np(A, np.concatenate(cols, 1), dt)
    m, q = Bu.shape[1], Bw.shape[1]
    Gu, Gw, Gd = G[:, :m], G[:, m:m + q], G[:, m + q:]
    Cz, Dzu, Dzw = (np.asarray(a) for a in (plant.C_z, plant.D_zu, plant.D_zw))
    n_steps = w.shape[0]
    d_in = np.broadcast_to(d_in, (n_steps,))
    x = np.zeros(A.shape[0]) if x0 is None else np.array(x0, float)
    xs, us_cmd, zs = [], [], []
    for k in range(n_steps):
        xs.append(x)
        us_cmd.append(K @ x)
        j = k - d_in[k]
        u = us_cmd[j] if j >= 0 else np.zeros(m)
        u = eff * np.clip(u, -u_max, u_max)
        xd = xs[k - d_state] if k - d_state >= 0 else xs[0]
        zs.append(Cz @ x + Dzu @ u + Dzw @ w[k])
        x = Phi @ x + Gu @ u + Gw @ w[k] + (Gd @ xd if Gd.size else 0)
    return np.array(zs), np.array(xs)


def bump_w(n, dt=DT, h=0.05, l=3.0, v=15.0):
    t = np.arange(n) * dt
    return np.where(t <= l / v, h / 2 * 2 * np.pi * v / l * np.sin(2 * np.pi * v * t / l), 0.0)


K_QC = np.array([[-8000.0, -3000.0, 1000.0, 200.0]])


def test_passive_matches_solve_ivp_on_held_input():
    p = presets.build("quarter_it2_nonfragile")
    n = 300
    w = bump_w(n)[:, None]
    res = simulate(p, C.Passive(1), w, dt=DT, save_every=1, save_states=True)
    A, Bw = np.asarray(p.A), np.asarray(p.B_w)[:, 0]
    # integrate step by step so every discontinuity of the held input is a restart
    x, ref = np.zeros(4), []
    for k in range(n):
        ref.append(x)
        x = solve_ivp(lambda t, x: A @ x + Bw * w[k, 0], (0, DT), x, rtol=1e-12, atol=1e-15,
                      method="DOP853").y[:, -1]
    ref = np.array(ref)
    np.testing.assert_allclose(np.asarray(res.x), ref, atol=1e-9 * np.abs(ref).max())


@pytest.mark.parametrize("d", [0, 1, 20])
def test_input_delay_matches_method_of_steps(d):
    p = presets.build("quarter_it2_nonfragile")
    n = 800
    w = bump_w(n)[:, None]
    zs, _ = numpy_loop(p, K_QC, w, DT, d_in=d, u_max=2500.0)
    res = simulate(p, C.StateFeedback(jnp.asarray(K_QC)), w, dt=DT, input_delay=d * DT,
                   actuator=C.actuator(2500.0), save_every=1)
    np.testing.assert_allclose(np.asarray(res.z), zs, rtol=1e-9, atol=1e-9 * np.abs(zs).max())
    s = metrics.summary(res)
    np.testing.assert_allclose(s["rms_body_acc"], np.sqrt(np.mean(zs[:, 0] ** 2)), rtol=1e-12)
    np.testing.assert_allclose(s["peak_defl_ratio"], np.abs(zs[:, 1]).max() / 0.1, rtol=1e-12)


def test_time_varying_and_per_sample_delays_match_numpy():
    p = presets.build("quarter_it2_nonfragile")
    n = 600
    w = bump_w(n)[:, None]
    rng = np.random.default_rng(0)
    d_seq = rng.integers(0, 30, n)
    zs, _ = numpy_loop(p, K_QC, w, DT, d_in=d_seq)
    res = simulate(p, C.StateFeedback(jnp.asarray(K_QC)), w, dt=DT, save_every=1,
                   input_delay=delays.TimeVarying(d_seq * DT))
    np.testing.assert_allclose(np.asarray(res.z), zs, rtol=1e-9, atol=1e-9 * np.abs(zs).max())
    # per-sample fixed delays: one batch run equals a loop of single runs
    ds = np.array([0, 3, 17, 35])
    pb = presets.build("quarter_it2_nonfragile", ms=jnp.full(4, 320.0))
    rb = simulate(pb, C.StateFeedback(jnp.asarray(K_QC)), w, dt=DT, save_every=1,
                  input_delay=jnp.asarray(ds * DT))
    for i, d in enumerate(ds):
        zi, _ = numpy_loop(p, K_QC, w, DT, d_in=int(d))
        np.testing.assert_allclose(np.asarray(rb.z[i]), zi, rtol=1e-9, atol=1e-9 * np.abs(zi).max())


def test_state_delay_matches_method_of_steps():
    plant, _ = presets.build("lateral_jin2015_100kmh")
    n, d = 500, 80
    t = np.arange(n) * DT
    w = (0.02 * np.sin(2 * np.pi * 0.5 * t))[:, None]
    K = np.array([[0.3, -0.3]])
    x0 = np.array([0.01, 0.05])
    zs, xs = numpy_loop(plant, K, w, DT, d_state=d, x0=x0)
    res = simulate(plant, C.StateFeedback(jnp.asarray(K)), w, dt=DT, state_delay=d * DT,
                   x0=x0, save_every=1, save_states=True)
    np.testing.assert_allclose(np.asarray(res.x), xs, rtol=1e-9, atol=1e-12)
    np.testing.assert_allclose(np.asarray(res.z), zs, rtol=1e-9, atol=1e-12)


def _sampled_delay_loop_radius(plant, K, dt, d):
    Phi, Gu = _zoh_np(np.asarray(plant.A), np.asarray(plant.B_u), dt)
    n, m = Gu.shape
    N = n + d * m
    M = np.zeros((N, N))
    M[:n, :n] = Phi
    if d == 0:
        M[:n, :n] += Gu @ K
    else:
        M[:n, n + (d - 1) * m:] = Gu           # x_{k+1} gets u_{k-d}
        M[n:n + m, :n] = K                     # newest stored command u_k = K x_k
        for i in range(1, d):
            M[n + i * m:n + (i + 1) * m, n + (i - 1) * m:n + i * m] = np.eye(m)
    return np.max(np.abs(np.linalg.eigvals(M)))


def test_spectral_radius_predicts_divergence():
    p = presets.build("halfcar_liu2020")
    rng = np.random.default_rng(3)
    K0 = -np.abs(rng.normal(0, 1, (2, 8))) * np.array([3e3, 3e3, 1e3, 1e3, 1e3, 3e3, 1e2, 3e2])
    scales = np.array([0.0, 1.0, 2.0, 4.0, 8.0, 16.0])
    d = 20
    radii = np.array([_sampled_delay_loop_radius(p, s * K0, DT, d) for s in scales])
    # leave out marginal loops a finite horizon cannot decide: |growth rate| > 0.4 1/s
    keep = np.abs(np.log(radii)) / DT > 0.4
    n = 15000
    w = np.zeros((n, 2))
    x0 = np.array([0.01, -0.01, 0, 0, 0.001, 0, 0, 0])
    pb = presets.build("halfcar_liu2020", ms=jnp.full(len(scales), 500.0))
    res = simulate(pb, C.StateFeedback(jnp.asarray(scales[:, None, None] * K0)), w, dt=DT,
                   input_delay=d * DT, x0=x0, divergence_bound=10.0)
    assert keep.sum() >= 4 and (radii > 1).any() and (radii < 1).any()
    np.testing.assert_array_equal(np.asarray(res.diverged)[keep], (radii > 1)[keep])
    s = metrics.summary(res)
    assert np.all(np.isinf(np.asarray(s["rms_body_acc"])[np.asarray(res.diverged)]))
    assert np.all(np.isfinite(np.asarray(s["rms_body_acc"])[~np.asarray(res.diverged)]))


def test_bernoulli_delay_process_statistics():
    proc = delays.BernoulliTwoInterval(beta=0.8, phi_l=0.035, phi_u=0.095)
    sec, low = proc.sample(jax.random.PRNGKey(0), 20000, (5,))
    sec, low = np.asarray(sec), np.asarray(low)
    n = low.size
    assert abs(low.mean() - 0.8) < 4 * np.sqrt(0.8 * 0.2 / n)
    assert sec[low].min() >= 0 and sec[low].max() <= 0.035
    assert sec[~low].min() > 0.035 and sec[~low].max() <= 0.095
    # uniform inside each interval: mean at the midpoint (4 sigma of a uniform mean)
    for s, (a, b) in ((sec[low], (0, 0.035)), (sec[~low], (0.035, 0.095))):
        assert abs(s.mean() - (a + b) / 2) < 4 * (b - a) / np.sqrt(12 * s.size)
    again, _ = proc.sample(jax.random.PRNGKey(0), 20000, (5,))
    np.testing.assert_array_equal(np.asarray(again), sec)


def test_markov_chain_stationary_distribution():
    P = ((0.9, 0.1), (0.3, 0.7))
    proc = delays.MarkovChain(values=(0.01, 0.05), transition=P)
    idx = np.asarray(proc.sample_states(jax.random.PRNGKey(1), 5000, (8,)))
    # stationary distribution of P is (0.75, 0.25)
    assert abs((idx == 0).mean() - 0.75) < 0.03
    trans = ((idx[:-1] == 0) & (idx[1:] == 1)).sum() / (idx[:-1] == 0).sum()
    assert abs(trans - 0.1) < 0.015


def test_delay_longer_than_buffer_raises_with_numbers():
    p = presets.build("quarter_it2_nonfragile")
    w = np.zeros((100, 1))
    with pytest.raises(ValueError, match=r"50 steps.*capacity is 10"):
        simulate(p, C.StateFeedback(jnp.asarray(K_QC)), w, dt=DT, input_delay=0.05,
                 delay_capacity=10)
    with pytest.raises(ValueError, match="seconds"):
        delays.Fixed(-0.01)


def _loss(p, w, K, tau, n_steps_kw):
    res = simulate(p, C.StateFeedback(K), w, dt=DT, input_delay=delays.Fixed(tau, max_seconds=0.05),
                   fractional_delay=True)
    return metrics.summary(res)["rms_body_acc"]


@pytest.mark.parametrize("n", [300, 10000])
def test_gradients_match_finite_differences(n):
    p = presets.build("quarter_it2_nonfragile")
    w = np.tile(bump_w(1000), n // 1000 + 1)[:n, None]  # repeated bumps keep a long run excited
    K = jnp.asarray(K_QC)
    tau = 0.0213
    f = jax.jit(lambda K, tau: _loss(p, w, K, tau, n))
    gK, gtau = jax.grad(f, argnums=(0, 1))(K, tau)
    hK = 1.0
    for j in (0, 1):
        e = jnp.zeros_like(K).at[0, j].set(hK)
        fd = (f(K + e, tau) - f(K - e, tau)) / (2 * hK)
        assert gK[0, j] != 0.0
        np.testing.assert_allclose(gK[0, j], fd, rtol=1e-5)
    # the fractional read is piecewise linear in tau: stay inside one step for the difference
    ht = 1e-5
    fd = (f(K, tau + ht) - f(K, tau - ht)) / (2 * ht)
    assert gtau != 0.0
    np.testing.assert_allclose(gtau, fd, rtol=1e-5)


def test_batch_equals_single_runs_with_per_sample_everything():
    ms = np.array([256.0, 300.0, 384.0])
    pb = presets.build("quarter_it2_nonfragile", ms=jnp.asarray(ms))
    Kb = jnp.asarray(K_QC)[None] * jnp.asarray([1.0, 0.7, 1.3])[:, None, None]
    eff = jnp.asarray([[1.0], [0.5], [0.8]])
    w = bump_w(500)[:, None]
    rb = simulate(pb, C.StateFeedback(Kb), w, dt=DT, input_delay=jnp.asarray([0.0, 0.01, 0.02]),
                  actuator=C.actuator(1500.0, eff), save_every=5)
    for i in range(3):
        p = presets.build("quarter_it2_nonfragile", ms=float(ms[i]))
        ri = simulate(p, C.StateFeedback(Kb[i]), w, dt=DT, input_delay=[0.0, 0.01, 0.02][i],
                      actuator=C.actuator(1500.0, eff[i]), save_every=5)
        np.testing.assert_allclose(np.asarray(rb.z[i]), np.asarray(ri.z), rtol=1e-12, atol=1e-12)
        np.testing.assert_allclose(np.asarray(rb.sum_sq[i]), np.asarray(ri.sum_sq), rtol=1e-12)


def test_saturation_and_fault_applied_to_the_delayed_command():
    p = presets.build("quarter_it2_nonfragile")
    w = bump_w(400)[:, None]
    zs, _ = numpy_loop(p, K_QC, w, DT, d_in=5, u_max=300.0, eff=0.4)
    res = simulate(p, C.StateFeedback(jnp.asarray(K_QC)), w, dt=DT, input_delay=0.005,
                   actuator=C.actuator(300.0, 0.4), save_every=1)
    np.testing.assert_allclose(np.asarray(res.z), zs, rtol=1e-9, atol=1e-9)
    assert np.abs(np.asarray(res.u)).max() <= 0.4 * 300.0 + 1e-12
    with pytest.raises(ValueError, match="effectiveness"):
        C.actuator(100.0, 1.5)


def test_blocked_run_equals_single_pass():
    ms = jnp.linspace(256.0, 384.0, 37)  # not a multiple of the block: exercises the padding
    pb = presets.build("quarter_it2_nonfragile", ms=ms)
    Kb = jnp.asarray(K_QC)[None] * jnp.linspace(0.5, 1.5, 37)[:, None, None]
    w = bump_w(400)[:, None]
    kw = dict(dt=DT, input_delay=delays.TimeVarying(np.tile([0.0, 0.004, 0.011], 134)[:400]),
              actuator=C.actuator(1500.0), save_every=10)
    a = simulate(pb, C.StateFeedback(Kb), w, **kw)
    b = simulate(pb, C.StateFeedback(Kb), w, block_size=8, **kw)
    for f in ("sum_sq", "peak", "n_violations", "diverged", "z", "u"):
        np.testing.assert_array_equal(np.asarray(getattr(a, f)), np.asarray(getattr(b, f)))


@pytest.mark.parametrize("block_size", [None, 16])
def test_remat_gradient_memory_grows_sublinearly_with_horizon(block_size):
    """Reverse mode with ``remat`` stores one carry per chunk of about sqrt(T) steps: 16 times
    the horizon must cost about 4 times the memory, never 16 (also through cache blocks,
    where reverse mode once kept every step of every block)."""
    ms = jnp.linspace(256.0, 384.0, 64)

    def temp_bytes(n):
        w = bump_w(n)[:, None]

        def loss(K):
            res = simulate(presets.build("quarter_it2_nonfragile", ms=ms), C.StateFeedback(K),
                           w, dt=DT, input_delay=0.01, remat=True, block_size=block_size)
            return jnp.mean(metrics.summary(res)["rms_body_acc"])

        f = jax.jit(jax.grad(loss))
        return f.lower(jnp.asarray(K_QC)).compile().memory_analysis().temp_size_in_bytes

    ratio = temp_bytes(6400) / temp_bytes(400)
    assert ratio < 6.0, ratio
