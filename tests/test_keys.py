"""Random keys: int seeds, typed keys and legacy key data give the same numbers everywhere;
per-sample keys make a sample's stochastic delay path independent of the batch (and so of
the chunking of a sweep) it is simulated in."""
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from jaxsusp import controllers as C
from jaxsusp import delays, presets, roads, tune
from jaxsusp import montecarlo as mc
from jaxsusp import simulate as sim_mod
from jaxsusp._checks import InvalidKeyError, as_key
from jaxsusp.simulate import simulate

DT = 1e-3  # s
N_STEPS = 200
# seed 004's lateral model: two states, and a state delay beside the input delay
PLANT, _ = presets.build("lateral_jin2015_30kmh")
K = jnp.array([[-0.3, -0.05]])  # front-wheel angle per (rad, rad/s)
W = (0.05 * np.sin(2 * np.pi * 2.0 * np.arange(N_STEPS) * DT))[:, None]  # driver steer [rad]
# every sample starts from the same state: samples differ only by their delay draws
X0 = np.tile([0.01, -0.02], (6, 1))  # (6, n) [rad, rad/s]
# both processes reach 10 ms: one buffer size, so the compiled loops are shared
BERNOULLI = delays.BernoulliTwoInterval(beta=0.7, phi_l=0.004, phi_u=0.01)
MARKOV = delays.MarkovChain(values=(0.0, 0.005, 0.01),
                            transition=((0.8, 0.1, 0.1), (0.1, 0.8, 0.1), (0.1, 0.1, 0.8)))
PER_SAMPLE = ("sum_sq", "peak", "n_violations", "bounds", "diverged", "diverged_at",
              "unstable", "spectral_radius")
RUN_KEY = jax.random.key(2024)


def _sim(x0, key, input_delay, state_delay=None):
    return simulate(PLANT, C.StateFeedback(K), W, dt=DT, x0=x0, input_delay=input_delay,
                    state_delay=input_delay if state_delay is None else state_delay, key=key,
                    delay_rounding="nearest", stability_test="trajectory")


def _fields(res):
    return {f: np.asarray(getattr(res, f)) for f in PER_SAMPLE}


# --------------------------------------------------------------------------------------
# per-sample keys in simulate


@pytest.mark.parametrize("proc", [BERNOULLI, MARKOV], ids=["bernoulli", "markov"])
def test_per_sample_keys_give_the_same_samples_however_the_batch_is_chunked(proc):
    whole = _fields(_sim(X0, mc.sample_keys(RUN_KEY, 0, 6), proc))
    first = _fields(_sim(X0[:3], mc.sample_keys(RUN_KEY, 0, 3), proc))
    second = _fields(_sim(X0[3:], mc.sample_keys(RUN_KEY, 3, 3), proc))
    for f in PER_SAMPLE:
        np.testing.assert_array_equal(whole[f], np.concatenate([first[f], second[f]]), f)
    # the same start: the samples differ through their own delay draws only
    assert len({whole["sum_sq"][i].tobytes() for i in range(6)}) == 6
    # and a sample's delay path is the lone draw from its key, to the last bit
    keys = mc.sample_keys(RUN_KEY, 0, 6)
    per = np.asarray(proc.offsets(DT, N_STEPS, (6,), keys)[0])
    np.testing.assert_array_equal(per[:, 5], np.asarray(proc.offsets(DT, N_STEPS, (),
                                                                     keys[5])[0]))


def test_sample_with_per_sample_keys_equals_a_lone_run_with_its_key():
    keys = mc.sample_keys(RUN_KEY, 0, 6)
    whole = _fields(_sim(X0, keys, BERNOULLI))
    for i in (1, 4):
        alone = _fields(_sim(X0[i], keys[i], BERNOULLI))          # batch shape ()
        # the same delay path: counts and flags agree exactly, and the continuous results to
        # rounding (XLA multiplies one sample by a matrix-vector kernel, a batch by a
        # matrix-matrix one); one step more or less of delay would move them by far more
        for f in PER_SAMPLE:
            np.testing.assert_allclose(whole[f][i], alone[f], rtol=1e-12, atol=0, err_msg=f)
        assert np.array_equal(whole["n_violations"][i], alone["n_violations"])


def test_one_key_gives_the_batch_draws_of_the_process_split_into_input_and_state():
    """One key: the input delay is the process's batch draw from split(key)[0], the state
    delay from split(key)[1], as before per-sample keys existed; an int seed and legacy key
    data give the same numbers."""
    key = jax.random.key(11)
    got = _fields(_sim(X0, key, BERNOULLI))
    k_in, k_st = jax.random.split(key)
    d_in = np.asarray(BERNOULLI.offsets(DT, N_STEPS, (6,), k_in)[0]) * DT   # (T, 6) [s]
    d_st = np.asarray(BERNOULLI.offsets(DT, N_STEPS, (6,), k_st)[0]) * DT
    assert not np.array_equal(np.round(d_in / DT), np.round(d_st / DT))     # two streams
    bound = BERNOULLI.phi_u * (1 + 1e-9)  # the history round trip may add an ulp
    ref = _fields(_sim(X0, None, delays.TimeVarying(d_in.T, max_seconds=bound),   # (6, T)
                       delays.TimeVarying(d_st.T, max_seconds=bound)))
    for f in PER_SAMPLE:
        np.testing.assert_array_equal(got[f], ref[f], f)
    for same in (11, np.int64(11), jax.random.PRNGKey(11)):
        again = _fields(_sim(X0, same, BERNOULLI))
        for f in PER_SAMPLE:
            np.testing.assert_array_equal(again[f], got[f], f)


def test_per_sample_bernoulli_draws_have_the_process_statistics():
    """Binomial tolerances (4 sigma) over 300 samples x 200 updates drawn in chunks of 6:
    the share of the lower interval is beta, and two different samples' indicators are
    independent (both low with probability beta^2)."""
    off = np.concatenate([np.asarray(BERNOULLI.offsets(DT, N_STEPS, (6,),
                                                       mc.sample_keys(RUN_KEY, 6 * j, 6))[0])
                          for j in range(50)], axis=1) * DT             # (T, 300) [s]
    low = off <= BERNOULLI.phi_l
    assert off.min() >= 0.0 and off.max() <= BERNOULLI.phi_u * (1 + 1e-12)
    assert off[~low].min() > BERNOULLI.phi_l
    b = BERNOULLI.beta
    assert abs(low.mean() - b) < 4 * np.sqrt(b * (1 - b) / low.size)
    both = (low[:, 0::2] & low[:, 1::2]).mean()           # disjoint pairs of samples
    assert abs(both - b * b) < 4 * np.sqrt(b * b * (1 - b * b) / (low.size // 2))


def test_broadcast_keys_share_a_path_along_the_broadcast_axis():
    keys = mc.sample_keys(RUN_KEY, 0, 3)
    ref = np.asarray(BERNOULLI.offsets(DT, N_STEPS, (3,), keys)[0])          # (T, 3)
    # keys (3, 1) against a batch (2, 3, 2): a leading axis and a unit axis broadcast
    off = np.asarray(BERNOULLI.offsets(DT, N_STEPS, (2, 3, 2), keys[:, None])[0])
    for i in range(2):
        for j in range(2):
            np.testing.assert_array_equal(off[:, i, :, j], ref)


def _no_run(*a, **k):
    raise AssertionError("the loop was compiled before the key was checked")


@pytest.mark.parametrize("x0, key, shape", [
    (X0, mc.sample_keys(0, 0, 4), r"\(4,\).*S = \(6,\)"),
    (X0[0], mc.sample_keys(0, 0, 6), r"\(6,\).*S = \(\)"),
    (X0, jax.random.key_data(mc.sample_keys(0, 0, 2)), r"\(2,\).*S = \(6,\)"),
])
def test_key_array_that_does_not_broadcast_to_the_batch_raises_before_running(
        monkeypatch, x0, key, shape):
    monkeypatch.setattr(sim_mod, "_run_compiled", _no_run)
    with pytest.raises(ValueError, match=r"key is a key array of shape " + shape):
        _sim(x0, key, BERNOULLI)


@pytest.mark.parametrize("key, got", [
    (True, "the bool True"), (1.5, "float 1.5"), ("seed", "str 'seed'"),
    (2 ** 64, "out of range"), (np.zeros(3, np.uint32), r"uint32 array of shape \(3,\)"),
    (np.array([1, 2]), r"int64 array of shape \(2,\)"),
])
def test_malformed_keys_raise_naming_the_parameter(monkeypatch, key, got):
    monkeypatch.setattr(sim_mod, "_run_compiled", _no_run)
    for call in (lambda: _sim(X0, key, BERNOULLI),
                 lambda: BERNOULLI.sample(key, 3, (2,)),
                 lambda: mc.sample_keys(key, 0, 2),
                 lambda: roads.iso_road(key, DT, 10, 10.0, "B")):
        with pytest.raises(InvalidKeyError, match=r"^key.*" + got) as e:
            call()
        # one class for both historical contracts (montecarlo raised ValueError, roads
        # TypeError)
        assert isinstance(e.value, TypeError) and isinstance(e.value, ValueError)
    with pytest.raises(InvalidKeyError, match=r"^seed"):
        as_key(key, name="seed")


# --------------------------------------------------------------------------------------
# an int seed is jax.random.key(seed), in every function that takes a key


def _same(a, b):
    for x, y in zip(jax.tree_util.tree_leaves(a), jax.tree_util.tree_leaves(b), strict=True):
        if jnp.issubdtype(getattr(x, "dtype", np.float64), jax.dtypes.prng_key):
            x, y = jax.random.key_data(x), jax.random.key_data(y)
        np.testing.assert_array_equal(np.asarray(x), np.asarray(y))


def test_as_key_forms_of_one_seed_are_one_key():
    ref = jax.random.key_data(jax.random.key(7))
    for k in (7, np.int64(7), np.uint32(7), np.asarray(7), jnp.asarray(7), jax.random.key(7),
              jax.random.PRNGKey(7), np.asarray([0, 7], np.uint32)):
        np.testing.assert_array_equal(jax.random.key_data(as_key(k)), ref)
    many = jax.random.split(jax.random.key(7), 6).reshape(2, 3)
    _same(as_key(jax.random.key_data(many), batch=True), many)
    assert as_key(7, batch=True).shape == ()
    with pytest.raises(InvalidKeyError, match=r"single key \(shape \(\)\).*\(2, 3\)"):
        as_key(many)
    # a traced seed or key passes through (usable inside jit)
    _same(jax.jit(lambda s: as_key(s))(jnp.asarray(7)), jax.random.key(7))


@pytest.mark.parametrize("make", [
    lambda k: BERNOULLI.sample(k, N_STEPS, (6,)),
    lambda k: BERNOULLI.offsets(DT, N_STEPS, (6,), k),
    lambda k: MARKOV.sample_states(k, 1, ()),
    lambda k: MARKOV.offsets(DT, 1, (), k),
    lambda k: mc.sample_keys(k, 5, 3),
    lambda k: mc.fingerprint({"a": np.ones(2)}, chunk_size=2, key=k),
    lambda k: mc.run(lambda p, ks: {"y": p["a"] + jax.random.key_data(ks)[:, 1]},
                     {"a": np.ones(3)}, chunk_size=2, key=k),
    # the call of test_roads.py's zero-start test: one compilation for both files
    lambda k: roads.iso_road(k, 1e-3, 2000, 15.0, "B"),
    lambda k: tune.with_delay_history(_batch(), BERNOULLI, k).delay,
], ids=["bernoulli.sample", "bernoulli.offsets", "markov.sample_states", "markov.offsets",
        "sample_keys", "fingerprint", "run", "iso_road", "with_delay_history"])
def test_int_seed_legacy_data_and_typed_key_give_identical_numbers(make):
    ref = make(jax.random.key(5))
    _same(make(5), ref)
    _same(make(jax.random.PRNGKey(5)), ref)


def _batch(n=6):
    # with_delay_history reads only the batch's size, horizon and step
    return tune.Batch(plant=None, w=jnp.zeros((n, N_STEPS, 1)), delay=None,
                      effectiveness=None, params={}, dt=DT)


def test_with_delay_history_takes_per_sample_keys():
    keys = mc.sample_keys(RUN_KEY, 0, 6)
    hist = np.asarray(tune.with_delay_history(_batch(), BERNOULLI, keys).delay)     # (6, T)
    lone = np.asarray(BERNOULLI.offsets(DT, N_STEPS, (), keys[2])[0]) * DT
    np.testing.assert_array_equal(hist[2], lone)


def test_a_per_sample_delay_history_is_batch_first_and_sets_the_batch():
    """``TimeVarying(S + (T,))``: sample i of a shared plant reads history i (time last, like
    every signal); a history whose last axis is not the horizon is refused naming the steps."""
    hist = np.stack([np.full(N_STEPS, 0.004), np.full(N_STEPS, 0.01)])           # (2, T) [s]
    kw = dict(dt=DT, x0=X0[0], save_every=1, stability_test="trajectory", state_delay=0.0)
    both = simulate(PLANT, C.StateFeedback(K), W, input_delay=delays.TimeVarying(hist), **kw)
    assert both.z.shape[:1] == (2,)
    for i, d in enumerate((0.004, 0.01)):
        one = simulate(PLANT, C.StateFeedback(K), W, input_delay=d, **kw)
        np.testing.assert_allclose(np.asarray(both.z[i]), np.asarray(one.z), rtol=1e-12,
                                   atol=1e-15)
    with pytest.raises(ValueError, match=f"{N_STEPS} steps on its last axis"):
        simulate(PLANT, C.StateFeedback(K), W, dt=DT, state_delay=0.0,
                 input_delay=delays.TimeVarying(np.zeros((N_STEPS, 2))))
    with pytest.raises(ValueError, match="state_delay is None"):
        simulate(PLANT, C.StateFeedback(K), W, dt=DT, input_delay=0.004)


@pytest.mark.parametrize("x64", [True, False])
def test_compiled_bernoulli_draws_equal_jax_random_bit_for_bit(x64, monkeypatch):
    """A Bernoulli delay's draws come from the kernel library's threefry (vectorised over
    keys) where it is built: per-sample keys and one key over a batch give exactly
    jax.random.bernoulli's and jax.random.uniform's numbers (with and without 64-bit mode:
    the 64- and 32-bit constructions), so the delays do not depend on which generator ran."""
    from jaxsusp import fastsim

    if not fastsim.available():
        pytest.fail("no C++ compiler: the compiled draws cannot be tested")
    with jax.enable_x64(x64):
        _compare_compiled_draws(monkeypatch)
    # the first-use comparison with jax.random passes, and a failed one sends every draw
    # back to jax.random
    monkeypatch.setattr(delays, "_AGREES", dict.fromkeys(delays._AGREES, False))
    proc = delays.BernoulliTwoInterval(0.37, 0.004, 0.02)
    assert delays._compiled_draws(proc, 10, jax.random.split(jax.random.key(1), 3),
                                  (10, 3)) is None
    # a float32 beta is the same process as its float64 value (one compiled draw each)
    assert delays.BernoulliTwoInterval(np.float32(0.37), 0.0, 1.0).beta == float(
        np.float32(0.37))


def _compare_compiled_draws(monkeypatch):
    dt = jnp.zeros((), float).dtype          # float64, or float32 without 64-bit mode
    assert delays._compiled_agree(dt, dt)
    proc = delays.BernoulliTwoInterval(0.37, 0.004, 0.02)
    keys = jax.random.split(jax.random.key(99), 203)        # not a multiple of the lanes
    got = delays._compiled_draws(proc, 1001, keys, (1001, 203))
    assert got is not None                                   # the compiled path ran
    want = jax.vmap(lambda k: proc._draws(k, 1001, ()))(keys)
    for g, w in zip(got, want):
        assert g.dtype == w.dtype and g.shape == w.T.shape
        np.testing.assert_array_equal(np.asarray(g), np.asarray(w).T)
    assert 0.3 < float(np.mean(np.asarray(got[0]))) < 0.44   # Bernoulli(0.37)
    one = delays._compiled_draws(proc, 300 * 7, keys[5][None], (300, 7))
    for g, w in zip(one, proc._draws(keys[5], 300, (7,))):
        np.testing.assert_array_equal(np.asarray(g), np.asarray(w))
    # and through the process's offsets, as simulate draws them (per-sample keys, one key)
    fast = [proc.offsets(DT, 500, (203,), k)[0] for k in (keys, keys[0])]
    monkeypatch.setattr(delays, "_compiled_draws", lambda *a: None)
    for f, k in zip(fast, (keys, keys[0])):
        np.testing.assert_array_equal(np.asarray(f), np.asarray(proc.offsets(DT, 500, (203,),
                                                                               k)[0]))
