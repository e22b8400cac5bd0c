"""simulate's two engines (the compiled kernel of jaxsusp.fastsim and lax.scan) agree on every
linear loop the kernel takes, forward and reverse mode, and ``engine="auto"`` picks the
kernel exactly where the loop fits it.

The oracle is the lax.scan path (``engine="scan"``), itself checked against NumPy, scipy and
closed forms in test_simulate. Plants are made up here (not presets): a 3-state,
2-input, 2-disturbance, 4-output plant with per-sample matrices, so that the generic
(runtime-size) kernel is exercised beside the unrolled preset sizes in test_fastsim."""
import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from jaxsusp import controllers, delays, fastsim
from jaxsusp.options import Execution
from jaxsusp.plants import LinearPlant
from jaxsusp.pytree import pytree_dataclass
from jaxsusp.simulate import simulate

jax.config.update("jax_enable_x64", True)

pytestmark = pytest.mark.skipif(not fastsim.available(),
                                reason="no C++ compiler: the compiled kernel is optional")
DT = 1e-3
B, T = 21, 900
FIELDS = ("sum_sq", "peak", "n_violations", "diverged", "diverged_at", "unstable")


def _plant(seed=0, batch=B):
    """A damped 3-mass chain [m, m/s], masses per sample, force inputs [N]."""
    rng = np.random.default_rng(seed)
    mass = rng.uniform(80.0, 120.0, batch)
    k, c = 4e4, 900.0
    A = np.zeros((batch, 3, 3))
    A[:, 0, 1] = 1.0
    A[:, 1, 0] = -k / mass
    A[:, 1, 1] = -c / mass
    A[:, 1, 2] = k / mass
    A[:, 2, 2] = -30.0
    Bu = np.zeros((batch, 3, 2))
    Bu[:, 1, 0] = 1.0 / mass
    Bu[:, 2, 1] = 1.0
    Bw = np.zeros((batch, 3, 2))
    Bw[:, 2, 0] = 30.0
    Bw[:, 0, 1] = -1.0
    Cz = np.broadcast_to(np.array([[1.0, 0, 0], [0, 1.0, 0], [0, 0, 1.0], [1.0, 0, -1.0]]),
                         (batch, 4, 3))
    Du = np.zeros((batch, 4, 2))
    Du[:, 3, 0] = 1e-4
    Dw = np.zeros((batch, 4, 2))
    Dw[:, 1, 1] = 0.1
    return LinearPlant(*(jnp.asarray(a) for a in (A, Bu, Bw, Cz, Du, Dw)),
                       bounds=jnp.full((batch, 4), 0.01),
                       output_names=("x1", "v1", "x2", "gap"))


def _w(seed=1, shared=False):
    rng = np.random.default_rng(seed)
    return rng.normal(0, 0.05, (T, 2) if shared else (B, T, 2))


def _gain(per_sample=True):
    K = np.array([[-3e3, -400.0, 1e3], [0.0, -20.0, -5.0]])
    return K[None] * np.linspace(0.1, 0.3, B)[:, None, None] if per_sample else 0.2 * K


def _both(plant, ctrl, w, **kw):
    out = {}
    for eng in ("scan", "kernel"):
        out[eng] = simulate(plant, ctrl, w, dt=DT, **kw,
                            execution=Execution(dtype=jnp.float64, engine=eng))
    return out["scan"], out["kernel"]


def _assert_same(a, b, rtol=1e-10):
    assert a.stability_test == b.stability_test
    for f in FIELDS:
        x, y = np.asarray(getattr(a, f)), np.asarray(getattr(b, f))
        if x.dtype.kind == "f":
            np.testing.assert_allclose(y, x, rtol=rtol, atol=1e-300, err_msg=f)
        else:
            np.testing.assert_array_equal(y, x, err_msg=f)
    np.testing.assert_allclose(np.asarray(b.spectral_radius), np.asarray(a.spectral_radius),
                               rtol=1e-12)


DELAYS = {
    "none": dict(),
    "fixed": dict(input_delay=0.012),
    "per_sample": dict(input_delay=np.round(np.linspace(0.0, 0.03, B), 3)),
    "time_varying": dict(input_delay=delays.TimeVarying(
        np.round(0.01 + 0.008 * np.sin(np.arange(T) * DT * 40.0), 3), max_seconds=0.02)),
    "bernoulli": dict(input_delay=delays.BernoulliTwoInterval(0.4, 0.01, 0.03),
                      key=7, delay_rounding="nearest"),
    # per-sample keys: the kernel generates these delays as it runs (no offsets array)
    "bernoulli_per_sample_keys": dict(
        input_delay=delays.BernoulliTwoInterval(0.6, 0.004, 0.025, update_every=2),
        key=jax.random.split(jax.random.key(8), B), delay_rounding="nearest"),
    "markov": dict(input_delay=delays.MarkovChain((0.0, 0.005, 0.02),
                                                  ((0.8, 0.2, 0.0), (0.1, 0.8, 0.1),
                                                   (0.0, 0.3, 0.7)), update_every=5),
                   key=jax.random.split(jax.random.key(3), B)),
}


@pytest.mark.parametrize("delay", list(DELAYS))
@pytest.mark.parametrize("shared_w,per_sample_K", [(False, True), (True, False)])
def test_every_delay_process_agrees_across_engines(delay, shared_w, per_sample_K):
    """Per-sample plant, saturation binding on one input and a per-sample actuator
    effectiveness on the other, a non-zero x0; every delay process. rtol 1e-10 (f64)."""
    act = controllers.actuator(np.array([40.0, np.inf]),
                               np.stack([np.ones(B), np.linspace(0.3, 1.0, B)], -1))
    x0 = np.array([0.01, 0.0, -0.005])
    a, b = _both(_plant(), controllers.StateFeedback(jnp.asarray(_gain(per_sample_K))),
                 _w(shared=shared_w), actuator=act, x0=x0, **DELAYS[delay])
    _assert_same(a, b)
    assert float(np.max(np.asarray(a.peak)[:, 3])) > 0  # outputs are excited
    assert np.any(np.asarray(a.n_violations) > 0)       # the bound counts are tested


def test_output_feedback_and_fuzzy_gains_agree_across_engines():
    """Output feedback on measured rows; a two-rule PDC gain scheduled by each sample's own
    parameter (the loop is linear, the blended gain per sample)."""
    plant, w = _plant(), _w()
    of = controllers.OutputFeedback(jnp.asarray(_gain()[:, :, [0, 2]]), rows=(0, 2))
    _assert_same(*_both(plant, of, w, input_delay=0.005))
    rules = jnp.asarray(np.stack([_gain(False), 0.5 * _gain(False)]))     # (2, m, n)
    ctrl = controllers.FuzzyStateFeedback(
        rule_gains=rules, premise=jnp.linspace(0.0, 1.0, B),
        grades=lambda xi: jnp.stack([1.0 - xi, xi]))
    assert ctrl.state_gain(3) is not None and ctrl.state_gain(3).shape == (B, 2, 3)
    _assert_same(*_both(plant, ctrl, w, input_delay=delays.BernoulliTwoInterval(0.5, 0.0, 0.02),
                        key=1, delay_rounding="nearest"))


def test_unstable_samples_are_flagged_the_same_way():
    """Gains that destabilise some samples: with a fixed delay the spectral test, with a
    random delay the growth probe (run inside the kernel) flag the same samples."""
    K = np.array([[-3e3, -400.0, 1e3], [0.0, -20.0, -5.0]])[None] * \
        np.linspace(0.0, 1.0, B)[:, None, None]
    for kw in (dict(input_delay=0.01),
               dict(input_delay=delays.BernoulliTwoInterval(0.3, 0.005, 0.015), key=4,
                    delay_rounding="nearest")):
        a, b = _both(_plant(), controllers.StateFeedback(jnp.asarray(K)), _w(),
                     divergence_bound=np.inf, **kw)
        _assert_same(a, b)
        u = np.asarray(a.unstable)
        assert 0 < u.sum() < B, kw   # both verdicts occur, so both are compared


def _delayed_plant(plant, scale=1.0):
    """``_plant`` with a state-delay matrix [1/s]: a delayed feedback of the first mass's
    position and velocity onto its acceleration and onto the third state, per sample."""
    Ad = np.zeros((B, 3, 3))
    Ad[:, 1, 0] = -np.linspace(50.0, 150.0, B)
    Ad[:, 1, 1] = -2.0
    Ad[:, 2, 0] = 5.0
    return LinearPlant(plant.A, plant.B_u, plant.B_w, plant.C_z, plant.D_zu, plant.D_zw,
                       plant.bounds, A_d=jnp.asarray(Ad) * scale,
                       output_names=plant.output_names)


STATE_DELAYS = {
    "undelayed": dict(state_delay=0.0),
    "fixed": dict(state_delay=0.017),
    "per_sample": dict(state_delay=np.round(np.linspace(0.0, 0.025, B), 3)),
    "time_varying": dict(state_delay=delays.TimeVarying(
        np.round(0.012 + 0.01 * np.cos(np.arange(T) * DT * 25.0), 3), max_seconds=0.022)),
    "bernoulli": dict(state_delay=delays.BernoulliTwoInterval(0.6, 0.004, 0.02), key=11,
                      delay_rounding="nearest"),
}


@pytest.mark.parametrize("delay", list(STATE_DELAYS))
@pytest.mark.parametrize("input_delay", ["none", "per_sample", "bernoulli"])
def test_state_delay_agrees_across_engines(delay, input_delay):
    """A state delay (``A_d x(t - tau)``) of every kind beside input delays, a non-zero x0
    (the state's history before t = 0 is x0 on both paths), saturation. rtol 1e-10 (f64)."""
    kw = {**DELAYS[input_delay], **STATE_DELAYS[delay]}
    if "key" in DELAYS[input_delay] and "key" in STATE_DELAYS[delay]:
        kw["key"] = 5
    a, b = _both(_delayed_plant(_plant()), controllers.StateFeedback(jnp.asarray(_gain())),
                 _w(), actuator=controllers.actuator(np.array([40.0, np.inf])),
                 x0=np.array([0.02, 0.1, -0.005]), **kw)
    _assert_same(a, b)
    ref = simulate(_plant(), controllers.StateFeedback(jnp.asarray(_gain())), _w(), dt=DT,
                   actuator=controllers.actuator(np.array([40.0, np.inf])),
                   x0=np.array([0.02, 0.1, -0.005]),
                   **{k: v for k, v in kw.items() if k != "state_delay"})
    # the delayed term acts: without A_d the outputs differ
    assert np.max(np.abs(np.asarray(ref.sum_sq) / np.asarray(a.sum_sq) - 1)) > 1e-3


def test_state_delay_instability_is_flagged_the_same_way():
    """A delayed feedback strong enough to destabilise part of the batch: the spectral
    verdict (fixed delay) and the growth probe (random delay) agree across engines."""
    plant = _delayed_plant(_plant(), scale=np.linspace(0.0, 200.0, B)[:, None, None])
    K = controllers.StateFeedback(jnp.asarray(_gain()))
    for kw in (dict(state_delay=0.01),
               dict(state_delay=delays.BernoulliTwoInterval(0.5, 0.008, 0.012), key=2,
                    delay_rounding="nearest")):
        a, b = _both(plant, K, _w(), divergence_bound=np.inf, **kw)
        _assert_same(a, b)
        assert 0 < int(np.sum(np.asarray(a.unstable))) < B, kw


@pytest.mark.parametrize("delay", ["fixed", "bernoulli"])
def test_state_delay_gradients_match_scan_autodiff(delay):
    """Reverse mode with a state delay: in the gain through the adjoint kernel (the delayed
    states' cotangents collected in a ring) and in the plant's A_d through the fallback,
    against jax.grad through lax.scan."""
    plant, w = _plant(), _w()
    kw = STATE_DELAYS[delay]

    def loss(engine):
        def f(K, scale):
            res = simulate(_delayed_plant(plant, scale), controllers.StateFeedback(K), w, dt=DT,
                           actuator=controllers.actuator(np.array([40.0, np.inf])),
                           input_delay=0.004, stability_test="trajectory", **kw,
                           execution=Execution(dtype=jnp.float64, engine=engine))
            return jnp.mean(res.sum_sq[:, 3]) + jnp.mean(res.peak[:, 1])
        return f

    K = jnp.asarray(_gain())
    for argnums in (0, (0, 1)):
        ref = jax.grad(loss("scan"), argnums=argnums)(K, 1.0)
        got = jax.grad(loss("kernel"), argnums=argnums)(K, 1.0)
        for r, g in zip(jax.tree_util.tree_leaves(ref), jax.tree_util.tree_leaves(got)):
            r, g = np.asarray(r), np.asarray(g)
            assert np.max(np.abs(r)) > 0
            np.testing.assert_allclose(g, r, rtol=1e-8, atol=1e-10 * np.max(np.abs(r)))


def _rms_loss(engine, delay_kw, peak=False):
    plant, w = _plant(), _w()
    act = controllers.actuator(np.array([40.0, np.inf]), np.array([1.0, 0.8]))

    def loss(K, scale):
        p = LinearPlant(plant.A, plant.B_u * scale, plant.B_w, plant.C_z, plant.D_zu,
                        plant.D_zw, plant.bounds, output_names=plant.output_names)
        res = simulate(p, controllers.StateFeedback(K), w, dt=DT, actuator=act,
                       stability_test="trajectory", **delay_kw,
                       execution=Execution(dtype=jnp.float64, engine=engine))
        out = jnp.mean(jnp.sqrt(res.sum_sq[:, 3] / res.n_steps)) + 0.1 * jnp.mean(
            jnp.sqrt(res.sum_sq[:, 0] / res.n_steps))
        return out + (jnp.mean(res.peak[:, 1]) if peak else 0.0)

    return loss


def test_bernoulli_delays_with_per_sample_keys_are_generated_in_the_kernel(monkeypatch):
    """With one key per sample the kernel draws the Bernoulli delays itself, step by step
    (memory O(B)): the simulate call hands it a generator, not an offsets array, and the
    results equal the scan's, which reads the same draws from jax.random as an array."""
    handed = []
    real = fastsim.run_kernel
    monkeypatch.setattr(fastsim, "run_kernel",
                        lambda *a, **k: handed.append(type(a[5]).__name__) or real(*a, **k))
    kw = DELAYS["bernoulli_per_sample_keys"]
    a, b = _both(_plant(), controllers.StateFeedback(jnp.asarray(_gain())), _w(),
                 actuator=controllers.actuator(np.array([40.0, np.inf])), **kw)
    assert handed == ["_Generated"]
    _assert_same(a, b)


@pytest.mark.parametrize("delay", ["fixed", "per_sample", "bernoulli",
                                   "bernoulli_per_sample_keys"])
def test_gain_gradient_adjoint_matches_scan_autodiff(delay):
    """Reverse mode in per-sample gains through the adjoint kernel (per-sample and random
    delays, saturation, effectiveness) against jax.grad through lax.scan, and a plant
    parameter and a peak through the kernel's fallback, under jit."""
    K = jnp.asarray(_gain())
    for peak, argnums in ((False, 0), (False, (0, 1)), (True, 0)):
        ref = jax.grad(_rms_loss("scan", DELAYS[delay], peak), argnums=argnums)(K, 1.0)
        got = jax.jit(jax.grad(_rms_loss("kernel", DELAYS[delay], peak), argnums=argnums))(
            K, 1.0)
        for r, g in zip(jax.tree_util.tree_leaves(ref), jax.tree_util.tree_leaves(got)):
            r, g = np.asarray(r), np.asarray(g)
            assert np.max(np.abs(r)) > 0
            np.testing.assert_allclose(g, r, rtol=1e-8, atol=1e-10 * np.max(np.abs(r)))


def test_forward_mode_and_vmap_take_the_scan_path():
    """jacfwd and vmap over simulate give the same numbers as the scan (they cannot go
    through the custom-VJP kernel, so auto dispatch must route them to lax.scan)."""
    f = _rms_loss("auto", DELAYS["fixed"])
    K = jnp.asarray(_gain())
    fwd = jax.jacfwd(f, argnums=1)(K, 1.0)
    rev = jax.grad(_rms_loss("scan", DELAYS["fixed"]), argnums=1)(K, 1.0)
    np.testing.assert_allclose(float(fwd), float(rev), rtol=1e-9)
    scales = jnp.asarray([0.9, 1.1])
    vm = jax.vmap(lambda s: f(K, s))(scales)
    ref = jnp.stack([_rms_loss("scan", DELAYS["fixed"])(K, s) for s in scales])
    np.testing.assert_allclose(np.asarray(vm), np.asarray(ref), rtol=1e-10)


def test_auto_uses_the_kernel_exactly_where_the_loop_fits(monkeypatch):
    """engine='auto' calls the kernel for a linear loop and lax.scan for saved trajectories,
    a fractional delay, a first-order hold, a nonlinear (adaptive) controller; engine='kernel'
    on those raises ValueError saying why."""
    calls = []
    real = fastsim.run_kernel
    monkeypatch.setattr(fastsim, "run_kernel", lambda *a, **k: calls.append(1) or real(*a, **k))
    plant, w, K = _plant(), _w(), controllers.StateFeedback(jnp.asarray(_gain()))
    simulate(plant, K, w, dt=DT, input_delay=0.01)
    assert len(calls) == 1
    misfits = {"trajectories are saved": dict(save_every=10),
               "fractional": dict(input_delay=0.0105, fractional_delay=True),
               "first-order": dict(disturbance_hold="foh")}
    for why, kw in misfits.items():
        simulate(plant, K, w, dt=DT, **kw)
        with pytest.raises(ValueError, match=why):
            simulate(plant, K, w, dt=DT, **kw, execution=Execution(engine="kernel"))
    with pytest.raises(ValueError, match="not a static linear law"):
        simulate(plant, _Integral(), w, dt=DT, execution=Execution(engine="kernel"))
    a = simulate(plant, _Integral(), w, dt=DT)      # auto: the scan, no error
    assert a.stability_test == "growth"
    assert len(calls) == 1
    with pytest.raises(ValueError, match="Execution.engine"):
        Execution(engine="fast")
    with pytest.raises(ValueError, match="Execution.threads"):
        Execution(threads=0)


@pytree_dataclass
@dataclasses.dataclass(frozen=True)
class _Integral:
    """A user's stateful law (integral of the first state on the first input): not linear
    static, so it has no state_gain and cannot go through the kernel."""

    def init(self, n_batch):
        return jnp.zeros((n_batch,))

    def step(self, state, y, t):
        state = state + DT * y[0]
        return state, jnp.stack([-1e4 * state, jnp.zeros_like(state)])


def test_without_a_compiler_auto_falls_back_with_one_line(monkeypatch, tmp_path, capsys):
    """No compiler: one informational line on stderr, the scan's numbers, and no failure."""
    plant, w, K = _plant(), _w(), controllers.StateFeedback(jnp.asarray(_gain()))
    ref = simulate(plant, K, w, dt=DT, input_delay=0.01, execution=Execution(engine="scan"))
    monkeypatch.setattr(fastsim, "_STATE", {})
    monkeypatch.setattr(fastsim, "_announced", [])
    monkeypatch.setenv("CXX", str(tmp_path / "no-such-compiler"))
    monkeypatch.setenv("JAXSUSP_CACHE", str(tmp_path / "cache"))
    got = simulate(plant, K, w, dt=DT, input_delay=0.01)
    got2 = simulate(plant, K, w, dt=DT, input_delay=0.01)
    err = capsys.readouterr().err
    assert err.count("simulate uses lax.scan") == 1
    np.testing.assert_array_equal(np.asarray(got.sum_sq), np.asarray(ref.sum_sq))
    np.testing.assert_array_equal(np.asarray(got2.sum_sq), np.asarray(ref.sum_sq))
    with pytest.raises(ValueError, match="unavailable"):
        simulate(plant, K, w, dt=DT, execution=Execution(engine="kernel"))


def test_lane_width_follows_the_build_machine():
    """The kernel reports the vector width the compiler chose for this machine."""
    import subprocess
    import shutil

    cxx = shutil.which("g++") or shutil.which("c++")
    macros = subprocess.run([cxx, "-march=native", "-dM", "-E", "-x", "c++", "/dev/null"],
                            capture_output=True, text=True).stdout
    want = 64 if "__AVX512F__" in macros else 32 if "__AVX__" in macros else 16
    assert fastsim.vector_bytes() == want
