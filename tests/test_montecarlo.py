"""Monte-Carlo sampling, chunked/resumable runs and summary statistics."""
import functools
import json
import os
import subprocess
import sys
import textwrap
import time
import warnings

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from scipy import stats

from jaxsusp import atomic
from jaxsusp import controllers as C
from jaxsusp import metrics, presets, roads
from jaxsusp import montecarlo as mc
from jaxsusp.simulate import simulate

# --------------------------------------------------------------------------------------
# distributions


def test_moments_and_bounds():
    n = 20000
    d = mc.sample(0, {"u": mc.Uniform(2.0, 5.0), "g": mc.Normal(1.0, 0.5),
                      "t": mc.TruncatedNormal(0.0, 1.0, -0.5, 2.0)}, n)
    u, g, t = (np.asarray(d[k]) for k in ("u", "g", "t"))
    assert all(a.shape == (n,) and a.dtype == np.float64 for a in (u, g, t))
    # uniform: bounds and mean (4 standard errors)
    assert u.min() >= 2.0 and u.max() < 5.0
    assert abs(u.mean() - 3.5) < 4 * (3 / np.sqrt(12)) / np.sqrt(n)
    # normal: mean and std (se of the std ~ std / sqrt(2 n))
    assert abs(g.mean() - 1.0) < 4 * 0.5 / np.sqrt(n)
    assert abs(g.std(ddof=1) - 0.5) < 4 * 0.5 / np.sqrt(2 * n)
    # truncated: inside [lo, hi], both edges reached, mean/std of scipy's truncnorm
    assert t.min() >= -0.5 and t.max() <= 2.0
    assert t.min() < -0.49 and t.max() > 1.9
    ref = stats.truncnorm(-0.5, 2.0)
    assert abs(t.mean() - ref.mean()) < 4 * ref.std() / np.sqrt(n)
    assert abs(t.std() - ref.std()) < 4 * ref.std() / np.sqrt(2 * n)


def test_latin_hypercube_hits_every_stratum_once():
    n = 37
    ranges = {"ms": (256.0, 384.0), "mu": (35.0, 45.0), "tau": (0.0, 0.02)}
    d = mc.latin_hypercube(jax.random.key(3), ranges, n)
    strata = {}
    for k, (lo, hi) in ranges.items():
        x = np.asarray(d[k])
        assert x.min() >= lo and x.max() < hi
        j = np.floor((x - lo) / (hi - lo) * n).astype(int)
        assert sorted(j.tolist()) == list(range(n)), k
        strata[k] = j
    # dimensions permuted independently (not the same order on every axis)
    assert not np.array_equal(strata["ms"], strata["mu"])
    # plain uniform draws do not have this property (the test could fail)
    x = np.asarray(mc.sample(3, {"ms": mc.Uniform(256.0, 384.0)}, n)["ms"])
    assert len(set(np.floor((x - 256.0) / 128.0 * n).astype(int))) < n


def test_determinism_and_independent_names():
    spec = {"ms": mc.Uniform(256.0, 384.0), "kt": mc.Normal(2e5, 1e4),
            "tau": mc.LatinHypercube(0.0, 0.02)}
    a = mc.sample(jax.random.key(7), spec, 50)
    b = mc.sample(7, spec, 50)                     # int seed == typed key
    c = mc.sample(jax.random.PRNGKey(7), spec, 50)  # legacy key == typed key
    more = mc.sample(7, {"cs": mc.Uniform(900.0, 1100.0), **spec, "h": mc.Constant(0.05)}, 50)
    fewer = mc.sample(7, {"tau": spec["tau"]}, 50)
    for k in spec:
        np.testing.assert_array_equal(a[k], b[k])
        np.testing.assert_array_equal(a[k], c[k])
        np.testing.assert_array_equal(a[k], more[k])
    np.testing.assert_array_equal(a["tau"], fewer["tau"])
    other = mc.sample(8, spec, 50)
    assert not np.array_equal(a["ms"], other["ms"])
    np.testing.assert_array_equal(more["h"], np.full(50, 0.05))
    # a number is shorthand for Constant
    np.testing.assert_array_equal(mc.sample(0, {"x": 2.5}, 3)["x"], [2.5, 2.5, 2.5])


def test_grid_product_blocks_and_random_draws_unchanged():
    spec = {"tau": mc.Grid([0.0, 0.01]), "ms": mc.Uniform(256.0, 384.0),
            "cls": mc.Grid([0, 1, 2])}
    d = mc.sample(1, spec, 12)
    assert mc.grid_shape(spec) == (2, 3)
    pairs = list(zip(np.asarray(d["tau"]).tolist(), np.asarray(d["cls"]).tolist()))
    expect = [(t, c) for t in (0.0, 0.01) for c in (0, 1, 2) for _ in range(2)]
    assert pairs == expect
    assert np.asarray(d["cls"]).dtype.kind == "i"  # integer grid (road class index) stays int
    # the grids do not change the random draws
    np.testing.assert_array_equal(d["ms"], mc.sample(1, {"ms": spec["ms"]}, 12)["ms"])
    # reshape by grid point
    assert np.asarray(d["tau"]).reshape(mc.grid_shape(spec) + (-1,))[1, 2, 0] == 0.01
    with pytest.raises(ValueError, match="multiple of the grid size 6"):
        mc.sample(1, spec, 10)


@pytest.mark.parametrize("spec, match", [
    ({"ms": mc.Uniform(300.0, 300.0)}, "'ms'.*lo < hi"),
    ({"kt": mc.Uniform(1.0, float("inf"))}, "'kt'.*finite"),
    ({"cs": mc.Normal(1000.0, 0.0)}, "'cs'.*std > 0"),
    ({"mu": mc.TruncatedNormal(40.0, -1.0, 35.0, 45.0)}, "'mu'.*std > 0"),
    ({"mu": mc.TruncatedNormal(40.0, 1.0, 45.0, 35.0)}, "'mu'.*lo < hi"),
    ({"mu": mc.TruncatedNormal(40.0, 0.1, 100.0, 200.0)}, "'mu'.*probability mass"),
    ({"tau": mc.LatinHypercube(0.02, 0.0)}, "'tau'.*lo < hi"),
    ({"cls": mc.Grid([])}, "'cls'.*at least one"),
    ({"v": mc.Grid([1.0, float("nan")])}, "'v'.*finite"),
    ({"h": mc.Constant(float("nan"))}, "'h'.*NaN"),
])
def test_invalid_distributions_name_the_parameter(spec, match):
    with pytest.raises(ValueError, match=match):
        mc.sample(0, spec, 4)


def test_bad_spec_entries():
    with pytest.raises(TypeError, match="'ms'"):
        mc.sample(0, {"ms": (256.0, 384.0)}, 4)
    with pytest.raises(ValueError, match="n must be a positive int"):
        mc.sample(0, {"ms": mc.Uniform(1.0, 2.0)}, 0)


def test_sample_keys_depend_only_on_the_global_index():
    k = jax.random.key(5)
    full = jax.random.key_data(mc.sample_keys(k, 0, 10))
    part = jax.random.key_data(mc.sample_keys(k, 3, 4))
    np.testing.assert_array_equal(part, full[3:7])
    np.testing.assert_array_equal(full[2], jax.random.key_data(jax.random.fold_in(k, 2)))
    assert len({tuple(r) for r in np.asarray(full).tolist()}) == 10


# --------------------------------------------------------------------------------------
# chunked runs: a cheap fn first, then the real simulator


def _toy(p, key):
    noise = jax.vmap(lambda k: jax.random.normal(k))(key)
    return {"y": p["a"] * 2.0 + noise, "vec": jnp.stack([p["a"], -p["a"]], axis=-1)}


def _toy_chunk(p, key):
    return {"y": p["a"] + jax.random.normal(key, p["a"].shape)}


def test_toy_run_chunk_invariance_padding_and_progress():
    a = jnp.arange(11.0)
    ref = mc.run(_toy, {"a": a}, chunk_size=11, key=0)
    assert ref["y"].shape == (11,) and ref["vec"].shape == (11, 2)
    np.testing.assert_array_equal(ref["vec"][:, 1], -np.arange(11.0))
    seen = []
    got = mc.run(_toy, {"a": a}, chunk_size=4, key=0, progress=seen.append)
    for k in ref:
        np.testing.assert_array_equal(got[k], ref[k])
    assert [s.chunks_done for s in seen] == [1, 2, 3] and seen[-1].n_chunks == 3
    assert [s.samples_done for s in seen] == [4, 8, 11] and all(s.computed for s in seen)
    assert seen[-1].samples_per_s > 0
    # per-chunk keys: chunking changes the draws (documented), per-sample keys do not
    c11 = mc.run(_toy_chunk, {"a": a}, chunk_size=11, key=0, keys="chunk")
    c4 = mc.run(_toy_chunk, {"a": a}, chunk_size=4, key=0, keys="chunk")
    assert not np.array_equal(c11["y"], c4["y"])
    # tqdm bar path
    np.testing.assert_array_equal(
        mc.run(_toy, {"a": a}, chunk_size=4, key=0, progress=True)["y"], ref["y"])


def test_run_input_errors():
    with pytest.raises(ValueError, match="disagree"):
        mc.run(_toy, {"a": jnp.ones(3), "b": jnp.ones(4)}, chunk_size=2, key=0)
    with pytest.raises(ValueError, match="chunk_size"):
        mc.run(_toy, {"a": jnp.ones(3)}, chunk_size=0, key=0)
    with pytest.raises(ValueError, match="'bad'.*leading sample axis"):
        mc.run(lambda p, k: {"bad": jnp.sum(p["a"])}, {"a": jnp.ones(3)}, chunk_size=2)


DT = 1e-3
T = roads.time_grid(DT, 0.5)
K_QC = jnp.asarray([[-8000.0, -3000.0, 1000.0, 200.0]])


def qc_fn(p, keys):
    """Quarter car of seed 001 with sampled ms, mu, bump height (jittered by a per-sample
    key) and gain scale ``g`` (u = g K x); metrics.summary per sample."""
    jitter = jax.vmap(lambda k: jax.random.uniform(k, minval=0.9, maxval=1.1))(keys)
    h = p["h"] * jitter
    _, w = roads.bump(T, h[:, None], 3.0, 15.0)  # (c, T) road velocity [m/s], batch-first
    w = w[..., None]                              # (c, T, 1)
    plant = presets.build("quarter_it2_nonfragile", ms=p["ms"], mu=p["mu"])
    res = simulate(plant, C.StateFeedback(p["g"][:, None, None] * K_QC), w, dt=DT)
    out = metrics.summary(res)
    out["h"] = h
    return out


N_QC = 10


@pytest.fixture(scope="module")
def qc_params():
    spec = {"ms": mc.Uniform(256.0, 384.0), "mu": mc.LatinHypercube(35.0, 45.0),
            "h": mc.TruncatedNormal(0.05, 0.01, 0.03, 0.07), "g": mc.Uniform(0.5, 1.5)}
    return {k: np.asarray(v) for k, v in mc.sample(11, spec, N_QC).items()}


@pytest.fixture(scope="module")
def qc_reference(qc_params):
    return mc.run(qc_fn, qc_params, chunk_size=N_QC, key=jax.random.key(2))


@pytest.mark.parametrize("chunk_size", [1, 7, N_QC])
def test_chunked_simulation_equals_one_batch_bitwise(qc_params, qc_reference, chunk_size):
    key = jax.random.key(2)
    got = mc.run(qc_fn, qc_params, chunk_size=chunk_size, key=key)
    assert sorted(got) == sorted(qc_reference)
    for k in qc_reference:
        np.testing.assert_array_equal(got[k], qc_reference[k], err_msg=k)
    # and the batch itself is the plain single call of fn (no hidden reordering)
    direct = jax.jit(qc_fn)({k: jnp.asarray(v) for k, v in qc_params.items()},
                            mc.sample_keys(key, 0, N_QC))
    for k in qc_reference:
        np.testing.assert_array_equal(np.asarray(direct[k]), qc_reference[k], err_msg=k)
    assert np.all(np.isfinite(got["rms_body_acc"])) and not got["diverged"].any()
    assert np.all((got["h"] >= 0.9 * qc_params["h"]) & (got["h"] <= 1.1 * qc_params["h"]))
    assert not np.allclose(got["h"], qc_params["h"])  # the per-sample keys are really used


class Killed(Exception):
    pass


# Instrumentation of _counting_qc lives in module globals: a jit=False fn is fingerprinted by
# its source and closure, so state kept in a closure would (rightly) make every run differ.
_CALLS: list = []
_KILL_AFTER = [None]
_QC_JIT = jax.jit(qc_fn)  # shares the compilation cache with run()'s jit of qc_fn


def _counting_qc(p, k):
    if _KILL_AFTER[0] is not None and len(_CALLS) == _KILL_AFTER[0]:
        raise Killed
    _CALLS.append(np.asarray(p["ms"])[0])  # host-side, not traceable: like real instrumentation
    return _QC_JIT(p, k)


def test_resume_after_interruption(qc_params, qc_reference, tmp_path):
    key = jax.random.key(2)
    calls = _CALLS
    counting = _counting_qc
    calls.clear()
    ckpt = tmp_path / "sweep"
    _KILL_AFTER[0] = 4
    try:
        with pytest.raises(Killed):
            mc.run(counting, qc_params, chunk_size=1, key=key, checkpoint_dir=ckpt, jit=False)
    finally:
        _KILL_AFTER[0] = None
    assert len(calls) == 4
    assert sorted(f.name for f in ckpt.glob("chunk_*.npz")) == [
        f"chunk_{i:06d}.npz" for i in range(4)]
    manifest = json.loads((ckpt / "manifest.json").read_text())
    assert manifest["fingerprint"]["n_samples"] == N_QC
    assert manifest["fingerprint"]["chunk_size"] == 1
    assert manifest["fingerprint"]["fn_sha256"].startswith("source:")  # jit=False, not traced
    # a write killed half-way leaves only a temp file: ignored (and cleaned) on resume
    # (the writer-less name of earlier versions)
    (ckpt / ".chunk_000004.npz.abc.tmp").write_bytes(b"partial")

    calls.clear()
    seen = []
    out = mc.run(counting, qc_params, chunk_size=1, key=key, checkpoint_dir=ckpt, jit=False,
                 progress=seen.append)
    assert len(calls) == N_QC - 4                    # only the remaining chunks ran
    assert [s.computed for s in seen] == [False] * 4 + [True] * (N_QC - 4)
    assert not list(ckpt.glob("*.tmp"))
    for k in qc_reference:
        np.testing.assert_array_equal(out[k], qc_reference[k], err_msg=k)

    # a finished sweep is only read back
    calls.clear()
    again = mc.run(counting, qc_params, chunk_size=1, key=key, checkpoint_dir=ckpt, jit=False)
    assert calls == []
    np.testing.assert_array_equal(again["rms_body_acc"], qc_reference["rms_body_acc"])

    # never mix runs: other parameters, chunk size, key or tag
    changed = dict(qc_params, ms=qc_params["ms"] + 1.0)
    for kw, what in ((dict(params=changed), "params_sha256"), (dict(chunk_size=2), "chunk_size"),
                     (dict(key=jax.random.key(3)), "key_sha256"), (dict(tag="v2"), "tag")):
        args = {**dict(params=qc_params, chunk_size=1, key=key), **kw}
        with pytest.raises(mc.CheckpointMismatchError, match=what):
            mc.run(counting, args.pop("params"), checkpoint_dir=ckpt, jit=False, **args)
    assert calls == []


def test_chunk_file_from_another_run_is_rejected(tmp_path):
    a = {"a": jnp.arange(4.0)}
    mc.run(_toy, a, chunk_size=2, key=0, checkpoint_dir=tmp_path / "r1")
    mc.run(_toy, a, chunk_size=2, key=1, checkpoint_dir=tmp_path / "r2")
    os.replace(tmp_path / "r2" / "chunk_000001.npz", tmp_path / "r1" / "chunk_000001.npz")
    with pytest.raises(mc.CheckpointMismatchError, match="does not belong"):
        mc.run(_toy, a, chunk_size=2, key=0, checkpoint_dir=tmp_path / "r1")
    # on request, the foreign chunk is recomputed instead (and named in a warning)
    with pytest.warns(mc.CheckpointWarning, match="chunk_000001.npz does not belong"):
        fixed = mc.run(_toy, a, chunk_size=2, key=0, checkpoint_dir=tmp_path / "r1",
                       on_mismatch="recompute")
    fresh = mc.run(_toy, a, chunk_size=2, key=0)
    for k in fresh:
        np.testing.assert_array_equal(fixed[k], fresh[k])
    # chunk files without a manifest
    os.remove(tmp_path / "r2" / "manifest.json")
    with pytest.raises(mc.CheckpointMismatchError, match="no manifest"):
        mc.run(_toy, a, chunk_size=2, key=1, checkpoint_dir=tmp_path / "r2")


def _scaled(scale):
    def f(p, key):
        return {"y": p["a"] * scale + jax.vmap(lambda k: jax.random.normal(k))(key)}
    return f


def test_changed_fn_is_refused_and_recompute_restarts(tmp_path):
    """Same parameters, key and chunking but another fn (here a changed captured constant,
    the default tag=None): resuming would return the old fn's numbers."""
    a = {"a": jnp.arange(6.0)}
    ckpt = tmp_path / "sweep"
    old = mc.run(_scaled(jnp.asarray(2.0)), a, chunk_size=2, key=0, checkpoint_dir=ckpt)
    # an equal fn (another closure, same code and constant) resumes: nothing recomputed
    seen = []
    same = mc.run(_scaled(jnp.asarray(2.0)), a, chunk_size=2, key=0, checkpoint_dir=ckpt,
                  progress=seen.append)
    assert [s.computed for s in seen] == [False] * 3
    np.testing.assert_array_equal(same["y"], old["y"])

    new_fn = _scaled(jnp.asarray(3.0))
    with pytest.raises(mc.CheckpointMismatchError, match=r"(?s)differing fields:\n  fn_sha256: "
                       r"checkpoint 'lowered:[0-9a-f]{64}', this run 'lowered:[0-9a-f]{64}'"):
        mc.run(new_fn, a, chunk_size=2, key=0, checkpoint_dir=ckpt)
    np.testing.assert_array_equal(mc.run(_scaled(jnp.asarray(2.0)), a, chunk_size=2, key=0,
                                         checkpoint_dir=ckpt)["y"], old["y"])  # untouched

    (ckpt / "notes.txt").write_text("mine")  # not a checkpoint file: must survive the wipe
    with pytest.warns(mc.CheckpointWarning, match=f"removing manifest.json.*{ckpt}"):
        got = mc.run(new_fn, a, chunk_size=2, key=0, checkpoint_dir=ckpt, on_mismatch="recompute")
    fresh = mc.run(new_fn, a, chunk_size=2, key=0)
    np.testing.assert_array_equal(got["y"], fresh["y"])
    assert not np.array_equal(got["y"], old["y"])
    assert (ckpt / "notes.txt").read_text() == "mine"
    seen.clear()
    again = mc.run(new_fn, a, chunk_size=2, key=0, checkpoint_dir=ckpt, progress=seen.append)
    assert [s.computed for s in seen] == [False] * 3  # the rewritten checkpoint is new_fn's
    np.testing.assert_array_equal(again["y"], fresh["y"])


def test_fn_fingerprint_sees_code_constants_and_closures():
    chunk = {"a": jnp.arange(3.0)}
    keys = mc.sample_keys(0, 0, 3)
    fp = lambda f, **kw: mc.fn_fingerprint(f, chunk, keys, **kw)  # noqa: E731
    base = fp(_scaled(jnp.asarray(2.0)))
    assert base.startswith("lowered:") and base == fp(_scaled(jnp.asarray(2.0)))
    assert fp(_scaled(jnp.asarray(2.0 + 1e-15))) != base  # one ulp-ish in a captured array
    big = np.linspace(0.0, 1.0, 100_000)
    big2 = big.copy()
    big2[-1] += 1e-9

    def uses(c):
        return lambda p, k: {"y": p["a"] + jnp.sum(jnp.asarray(c))}

    assert fp(uses(big)) != fp(uses(big2))  # large constants are printed in full, not elided

    def f(p, k):
        return {"y": p["a"] * 2.0}
    g_src = "def f(p, k):\n    return {'y': p['a'] * 2.0 + 1.0}\n"
    ns: dict = {}
    exec(g_src, ns)
    assert fp(f) != fp(ns["f"])  # same name, other code
    assert fp(f) != mc.fn_fingerprint(f, {"a": jnp.arange(4.0)}, keys)  # other shapes
    # jit=False: source, defaults and closure values instead of a trace
    src = fp(_scaled(2.0), jit=False)
    assert src.startswith("source:") and src == fp(_scaled(2.0), jit=False)
    assert fp(_scaled(3.0), jit=False) != src
    assert fp(functools.partial(lambda p, k, s: p, s=1.0), jit=False) != fp(
        functools.partial(lambda p, k, s: p, s=2.0), jit=False)
    # a jax.jit function given with jit=False is still fingerprinted by its lowering
    assert fp(jax.jit(_scaled(jnp.asarray(2.0))), jit=False).startswith("lowered:")


_FP_SCRIPT = """
import jax, jax.numpy as jnp, numpy as np
import jaxsusp
from jaxsusp import controllers, metrics, presets, roads
from jaxsusp import montecarlo as mc
from jaxsusp.simulate import simulate
DT = 1e-3
T = roads.time_grid(DT, 0.2)
K = jnp.asarray([[-8000.0, -3000.0, 1000.0, 200.0]])
def fn(p, keys):
    jitter = jax.vmap(lambda k: jax.random.uniform(k, minval=0.9, maxval=1.1))(keys)
    _, w = roads.bump(T, (p["h"] * jitter)[:, None], 3.0, 15.0)  # (c, T)
    plant = presets.build("quarter_it2_nonfragile", ms=p["ms"], mu=p["mu"])
    res = simulate(plant, controllers.StateFeedback(K), w[..., None], dt=DT)
    return metrics.summary(res)
chunk = {"ms": np.full(3, 300.0), "mu": np.full(3, 40.0), "h": np.full(3, 0.05)}
print("FP", mc.fn_fingerprint(fn, chunk, mc.sample_keys(1, 0, 3)))
"""


def test_fn_fingerprint_is_identical_in_separate_processes(tmp_path):
    """The lowered text carries no file paths or line numbers: the same fn defined in files
    at different paths and lines hashes the same in two fresh processes (as a resumed sweep
    after a crash needs), and the same as here."""
    outs = []
    for i, pad in enumerate(("", "\n\n\n# shifted\n")):
        f = tmp_path / f"dir{i}" / f"script_{i}.py"
        f.parent.mkdir()
        f.write_text(pad + _FP_SCRIPT)
        env = {k: v for k, v in os.environ.items() if k != "XLA_FLAGS"}
        r = subprocess.run([sys.executable, str(f)], capture_output=True, text=True, env=env,
                           timeout=300)
        assert r.returncode == 0, r.stderr[-3000:]
        outs.append([ln for ln in r.stdout.splitlines() if ln.startswith("FP ")][-1])
    assert outs[0] == outs[1] and outs[0].startswith("FP lowered:")
    ns: dict = {}
    exec(_FP_SCRIPT.replace('print("FP", ', "_ = ("), ns)
    here = ns["mc"].fn_fingerprint(ns["fn"], ns["chunk"], ns["mc"].sample_keys(1, 0, 3))
    assert outs[0] == "FP " + here


def test_corrupt_chunk_is_warned_and_recomputed_bitwise(tmp_path):
    a = {"a": jnp.arange(7.0)}
    ckpt = tmp_path / "sweep"
    clean = mc.run(_toy, a, chunk_size=2, key=3)
    mc.run(_toy, a, chunk_size=2, key=3, checkpoint_dir=ckpt)
    c1, c2 = ckpt / "chunk_000001.npz", ckpt / "chunk_000002.npz"
    c1.write_bytes(c1.read_bytes()[: c1.stat().st_size // 2])  # truncated
    c2.write_bytes(b"garbage, not a zip archive")
    seen = []
    with pytest.warns(mc.CheckpointWarning) as rec:
        got = mc.run(_toy, a, chunk_size=2, key=3, checkpoint_dir=ckpt, progress=seen.append)
    msgs = [str(w.message) for w in rec]
    assert any(str(c1) in m and "unreadable" in m for m in msgs), msgs
    assert any(str(c2) in m and "unreadable" in m for m in msgs), msgs
    assert [s.computed for s in seen] == [False, True, True, False]
    for k in clean:
        np.testing.assert_array_equal(got[k], clean[k])
    # the recomputed chunks were rewritten (atomically: no temp files left) and now load
    assert not [p for p in ckpt.iterdir() if p.name.endswith(".tmp")]
    seen.clear()
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        again = mc.run(_toy, a, chunk_size=2, key=3, checkpoint_dir=ckpt, progress=seen.append)
    assert [s.computed for s in seen] == [False] * 4
    np.testing.assert_array_equal(again["y"], clean["y"])


def test_stale_temp_files_of_killed_writes_are_removed(tmp_path):
    """A writer SIGKILLed between write and rename leaves ``.<name>.<host>_<pid>.*.tmp``; the
    next run removes it, and only it: not a live writer's temp, nor other files."""
    ckpt = tmp_path / "sweep"
    ckpt.mkdir()
    code = textwrap.dedent(f"""
        import os, signal
        from jaxsusp.atomic import write_atomic
        def die(f):
            f.write(b"half a chunk")
            f.flush()
            os.kill(os.getpid(), signal.SIGKILL)
        write_atomic({str(ckpt / "chunk_000000.npz")!r}, die, binary=True)
    """)
    r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120)
    assert r.returncode == -9, r.stderr[-2000:]
    (dead,) = [p for p in ckpt.iterdir() if p.name.endswith(".tmp")]
    info = atomic.temp_name_info(dead.name)
    assert info.target == "chunk_000000.npz" and info.pid not in (None, os.getpid())
    assert not (ckpt / "chunk_000000.npz").exists()
    host = atomic._host()
    live = ckpt / f".chunk_000001.npz.{host}_{os.getpid()}.abcd1234.tmp"   # this process
    remote_new = ckpt / ".chunk_000002.npz.otherhost_12.abcd1234.tmp"
    remote_old = ckpt / ".manifest.json.otherhost_12.abcd1234.tmp"
    unrelated = ckpt / f".figure.png.{host}_999999999.abcd1234.tmp"        # not a checkpoint file
    for p in (live, remote_new, remote_old, unrelated):
        p.write_bytes(b"x")
    old = time.time() - 2 * atomic.STALE_AGE_S
    os.utime(remote_old, (old, old))
    a = {"a": jnp.arange(4.0)}
    got = mc.run(_toy, a, chunk_size=2, key=0, checkpoint_dir=ckpt)
    left = {p.name for p in ckpt.iterdir() if p.name.endswith(".tmp")}
    assert left == {live.name, remote_new.name, unrelated.name}
    np.testing.assert_array_equal(got["y"], mc.run(_toy, a, chunk_size=2, key=0)["y"])


@pytest.mark.parametrize("umask, mode", [(0o022, 0o644), (0o077, 0o600), (0o002, 0o664)])
def test_written_files_respect_the_umask(tmp_path, monkeypatch, umask, mode):
    old = os.umask(umask)
    try:
        assert atomic.current_umask() == umask
        f = atomic.write_atomic(tmp_path / "out" / "result.json", lambda fh: fh.write("{}"))
        mc.run(_toy, {"a": jnp.arange(4.0)}, chunk_size=2, key=0, checkpoint_dir=tmp_path / "c")
        written = [f, tmp_path / "c" / "manifest.json", tmp_path / "c" / "chunk_000000.npz",
                   tmp_path / "c" / "chunk_000001.npz"]
        assert {p.name: oct(p.stat().st_mode & 0o777) for p in written} == {
            p.name: oct(mode) for p in written}

        # the os.umask fallback (no /proc) reads the same mask and leaves it unchanged
        def no_proc(*a, **k):
            raise OSError("no /proc")
        monkeypatch.setattr(atomic, "open", no_proc, raising=False)
        assert atomic.current_umask() == umask
        monkeypatch.undo()
        assert atomic.current_umask() == umask
    finally:
        os.umask(old)


# --------------------------------------------------------------------------------------
# statistics


def test_summary_excludes_diverged_samples(qc_params):
    # positive feedback (g = -10: closed-loop pole near +122 1/s) on three samples
    p = dict(qc_params)
    g = np.array(p["g"])
    bad = np.zeros(N_QC, bool)
    bad[[1, 4, 8]] = True
    g[bad] = -10.0
    p["g"] = g
    out = mc.run(qc_fn, p, chunk_size=N_QC, key=2)
    np.testing.assert_array_equal(out["diverged"], bad)
    assert np.all(np.isinf(out["rms_body_acc"][bad]))
    s = mc.summarize(out)
    assert s["n"] == N_QC and s["n_diverged"] == 3 and s["failure_rate"] == pytest.approx(0.3)
    st = s["metrics"]["rms_body_acc"]
    good = out["rms_body_acc"][~bad]
    assert np.isfinite(st["mean"]) and st["n_used"] == 7 and st["n_nonfinite"] == 0
    np.testing.assert_allclose(st["mean"], good.mean(), rtol=1e-14)
    np.testing.assert_allclose(st["std"], good.std(ddof=1), rtol=1e-12)
    np.testing.assert_allclose(st["max"], good.max(), rtol=0)
    np.testing.assert_allclose([st["p5"], st["p50"], st["p95"]],
                               np.percentile(good, [5, 50, 95]), rtol=1e-14)
    assert "diverged" not in s["metrics"] and "unstable" not in s["metrics"]
    # stable samples match the all-stable run
    stable = mc.run(qc_fn, qc_params, chunk_size=N_QC, key=2)
    np.testing.assert_array_equal(out["rms_body_acc"][~bad], stable["rms_body_acc"][~bad])
    cs = mc.constraint_stats(mc.peak_ratios(out), out["diverged"])
    assert {"peak_defl_ratio", "peak_tyre_load_ratio", "peak_force_ratio"} <= set(
        cs["per_constraint"])
    assert cs["n_diverged"] == 3 and cs["fraction_satisfied"] <= 0.7
    assert np.isfinite(cs["worst_ratio"])


def test_summarize_nonfinite_and_vector_metrics():
    x = np.array([1.0, 2.0, np.nan, 4.0, np.inf, 100.0])
    div = np.array([False, False, False, False, False, True])
    v = np.stack([np.arange(6.0), -np.arange(6.0)], axis=1)
    s = mc.summarize({"x": x, "v": v, "flag": x > 1.5}, div)
    st = s["metrics"]["x"]
    assert st["n_used"] == 3 and st["n_nonfinite"] == 2
    assert st["mean"] == pytest.approx(7 / 3) and st["max"] == 4.0
    assert s["failure_rate"] == pytest.approx(1 / 6)
    np.testing.assert_allclose(s["metrics"]["v"]["max"], [4.0, 0.0])
    np.testing.assert_allclose(s["metrics"]["v"]["mean"], [2.0, -2.0])
    assert s["metrics"]["flag"]["mean"] == pytest.approx(3 / 5)
    # nothing usable: NaN, not an exception
    s0 = mc.summarize({"x": np.array([np.inf, 1.0])}, np.array([False, True]))
    assert np.isnan(s0["metrics"]["x"]["mean"]) and s0["metrics"]["x"]["n_used"] == 0
    with pytest.raises(ValueError, match="diverged has 2"):
        mc.summarize({"x": np.ones(3)}, np.zeros(2, bool))


def test_constraint_stats():
    r = {"peak_defl_ratio": np.array([0.5, 1.0, 1.2, 0.3, 50.0]),
         "peak_force_ratio": np.array([0.9, 0.2, 0.1, np.nan, 0.1])}
    div = np.array([False, False, False, False, True])
    cs = mc.constraint_stats(r, div)
    # sample 0, 1 satisfy both; 2 violates defl; 3 has a NaN ratio; 4 diverged
    assert cs["fraction_satisfied"] == pytest.approx(2 / 5)
    assert cs["worst_ratio"] == 1.2 and cs["worst_constraint"] == "peak_defl_ratio"
    assert cs["per_constraint"]["peak_force_ratio"]["fraction_satisfied"] == pytest.approx(3 / 5)
    assert cs["per_constraint"]["peak_force_ratio"]["worst_ratio"] == 0.9
    assert cs["n_unstable"] is None and cs["n_failed"] == 1


def test_unstable_samples_are_excluded_and_counted_as_failures():
    # samples 2 and 3 are unstable (bounded but growing: finite, large values), 3 also
    # diverged; sample 5 diverged without an unstable flag (given separately: still failed)
    x = np.array([1.0, 2.0, 1e6, 5e6, 3.0, 1e9])
    unstable = np.array([False, False, True, True, False, False])
    diverged = np.array([False, False, False, True, False, True])
    for s in (mc.summarize({"x": x, "diverged": diverged, "unstable": unstable}),
              mc.summarize({"x": x}, diverged, unstable=unstable)):
        assert (s["n"], s["n_diverged"], s["n_unstable"], s["n_failed"]) == (6, 2, 2, 3)
        assert s["failure_rate"] == pytest.approx(3 / 6)
        st = s["metrics"]["x"]
        assert st["mean"] == pytest.approx(2.0) and st["max"] == 3.0 and st["n_used"] == 3
        assert set(s["metrics"]) == {"x"}
    # without the unstable flag the unstable samples would have been averaged in
    s_div = mc.summarize({"x": x, "diverged": diverged})
    assert s_div["n_unstable"] is None and s_div["metrics"]["x"]["mean"] > 1e5
    # 0/1 integer flags are accepted
    s01 = mc.summarize({"x": x}, diverged.astype(int), unstable=unstable.astype(np.int8))
    assert s01["n_failed"] == 3

    r = {"peak_defl_ratio": np.array([0.5, 0.9, 40.0, np.inf, 0.2, 0.1])}
    cs = mc.constraint_stats({**r, "unstable": unstable}, diverged)
    assert (cs["n_diverged"], cs["n_unstable"], cs["n_failed"]) == (2, 2, 3)
    assert cs["failure_rate"] == pytest.approx(0.5)
    assert cs["worst_ratio"] == 0.9 and cs["worst_constraint"] == "peak_defl_ratio"
    assert cs["fraction_satisfied"] == pytest.approx(3 / 6)  # the failed count as violating
    assert set(cs["per_constraint"]) == {"peak_defl_ratio"}
    assert mc.constraint_stats(r, diverged, unstable=unstable) == cs


# --------------------------------------------------------------------------------------
# sharding over (forced) CPU devices


def test_sharded_run_equals_single_device():
    code = textwrap.dedent("""
        import os
        os.environ["XLA_FLAGS"] = "--xla_force_host_platform_device_count=2"
        import jax, jax.numpy as jnp, numpy as np
        import jaxsusp
        from jaxsusp import montecarlo as mc
        assert jax.device_count() == 2
        def fn(p, keys):
            z = jax.vmap(lambda k: jax.random.normal(k, (3,)))(keys)
            return {"y": jnp.sin(p["a"])[:, None] * z, "s": p["a"] ** 2}
        a = {"a": mc.sample(0, {"a": mc.Uniform(0.0, 1.0)}, 13)["a"]}
        one = mc.run(fn, a, chunk_size=13, key=1)
        two = mc.run(fn, a, chunk_size=4, key=1, sharding=mc.batch_sharding())
        for k in one:
            np.testing.assert_array_equal(one[k], two[k])
        try:
            mc.run(fn, a, chunk_size=3, key=1, sharding=mc.batch_sharding())
        except ValueError as e:
            assert "multiple of the 2 devices" in str(e)
        else:
            raise AssertionError("no error")
        print("OK")
    """)
    env = {k: v for k, v in os.environ.items() if k != "XLA_FLAGS"}
    r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, env=env,
                       timeout=120)
    assert r.returncode == 0 and "OK" in r.stdout, r.stderr[-3000:]


_SIM_FN = """
import jax, jax.numpy as jnp, numpy as np
import jaxsusp
from jaxsusp import controllers, metrics, presets, roads
from jaxsusp import montecarlo as mc
from jaxsusp.simulate import simulate
from jaxsusp.delays import PerSample
K = jnp.array([[-8000.0, -3000.0, 1000.0, 200.0]])
def fn(p, keys):
    plant = presets.build("quarter_it2_nonfragile", ms=p["ms"], mu=p["mu"])
    w = jax.vmap(lambda k: roads.iso_road(k, 1e-3, 300, 15.0, "C").w)(keys)
    res = simulate(plant, controllers.StateFeedback(K), w, dt=1e-3,
                   input_delay=PerSample(p["tau"], max_seconds=0.05), delay_rounding="nearest",
                   actuator=controllers.actuator(2500.0))
    return metrics.summary(res)
params = mc.sample(0, {"ms": mc.Uniform(256.0, 384.0), "mu": mc.Uniform(35.0, 45.0),
                       "tau": mc.Uniform(0.0, 0.05)}, 12)
"""


def test_sharded_simulation_is_bitwise_equal_in_float64():
    code = textwrap.dedent("""
        import os
        os.environ["XLA_FLAGS"] = "--xla_force_host_platform_device_count=2"
    """) + _SIM_FN + textwrap.dedent("""
        assert jax.device_count() == 2
        # 1024 samples: a batched LU in the discretisation once deadlocked the two host
        # devices' shared thread pool at this size (docs/performance.md)
        params = mc.sample(0, {"ms": mc.Uniform(256.0, 384.0), "mu": mc.Uniform(35.0, 45.0),
                               "tau": mc.Uniform(0.0, 0.05)}, 1024)
        one = mc.run(fn, params, chunk_size=1024, key=1)
        two = mc.run(fn, params, chunk_size=1024, key=1, sharding=mc.batch_sharding())
        assert one["rms_body_acc"].dtype == np.float64
        for k in one:
            np.testing.assert_array_equal(one[k], two[k], err_msg=k)
        print("OK", float(one["rms_body_acc"].mean()))
    """)
    env = {k: v for k, v in os.environ.items() if k != "XLA_FLAGS"}
    r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, env=env,
                       timeout=300)
    assert r.returncode == 0 and "OK" in r.stdout, r.stderr[-3000:]


def test_resume_after_sigkill(tmp_path):
    """A sweep process killed by SIGKILL after three chunks resumes from its checkpoint and
    ends with the same numbers as an uninterrupted run."""
    ckpt = tmp_path / "ckpt"
    killer = _SIM_FN + textwrap.dedent(f"""
        import os, signal
        def die(pr):
            if pr.chunks_done == 3:
                os.kill(os.getpid(), signal.SIGKILL)
        mc.run(fn, params, chunk_size=2, key=1, checkpoint_dir={str(ckpt)!r}, progress=die)
    """)
    r = subprocess.run([sys.executable, "-c", killer], capture_output=True, text=True,
                       timeout=300)
    assert r.returncode == -9, (r.returncode, r.stderr[-2000:])
    assert len(list(ckpt.glob("chunk_*.npz"))) == 3
    ns: dict = {}
    exec(_SIM_FN, ns)
    mc_, fn, params = ns["mc"], ns["fn"], ns["params"]
    seen = []
    resumed = mc_.run(fn, params, chunk_size=2, key=1, checkpoint_dir=ckpt, progress=seen.append)
    assert [s.computed for s in seen] == [False] * 3 + [True] * 3
    fresh = mc_.run(fn, params, chunk_size=2, key=1)
    for k in fresh:
        np.testing.assert_array_equal(resumed[k], fresh[k], err_msg=k)


def test_two_processes_with_jax_distributed_equal_one_process():
    """``jax.distributed`` on one host: two processes of one CPU device each split every
    chunk between them and both return the single-process numbers, bit for bit (f64)."""
    import socket

    with socket.socket() as s:
        s.bind(("localhost", 0))
        port = s.getsockname()[1]
    worker = textwrap.dedent(f"""
        import sys
        import jax
        jax.config.update("jax_cpu_collectives_implementation", "gloo")
        jax.distributed.initialize("localhost:{port}", num_processes=2,
                                   process_id=int(sys.argv[1]))
    """) + _SIM_FN + textwrap.dedent("""
        assert jax.process_count() == 2 and jax.device_count() == 2
        out = mc.run(fn, params, chunk_size=4, key=1, sharding=mc.batch_sharding())
        np.save(sys.argv[2], np.stack([out["rms_body_acc"], out["peak_defl_ratio"]]))
    """)
    env = {k: v for k, v in os.environ.items() if k != "XLA_FLAGS"}
    import tempfile

    with tempfile.TemporaryDirectory() as d:
        files = [os.path.join(d, f"p{i}.npy") for i in range(2)]
        procs = [subprocess.Popen([sys.executable, "-c", worker, str(i), files[i]], env=env,
                                  stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
                 for i in range(2)]
        errs = [p.communicate(timeout=300)[1] for p in procs]
        assert all(p.returncode == 0 for p in procs), errs[0][-2000:] + errs[1][-2000:]
        got = [np.load(f) for f in files]
    ns: dict = {}
    exec(_SIM_FN, ns)
    ref = ns["mc"].run(ns["fn"], ns["params"], chunk_size=4, key=1)
    want = np.stack([ref["rms_body_acc"], ref["peak_defl_ratio"]])
    for g in got:
        np.testing.assert_array_equal(g, want)
