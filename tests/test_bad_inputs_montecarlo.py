"""Bad inputs to jaxsusp.montecarlo: each raises a clear exception naming the argument (and
the value where it has one) before anything is computed or written."""
import os
import re

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from jaxsusp import montecarlo as mc

# --------------------------------------------------------------------------------------
# sampling: distributions, n, dtype, key


@pytest.mark.parametrize("spec, match", [
    ({"ms": mc.Uniform(float("nan"), 384.0)}, r"'ms'.*lo must be finite.*nan"),
    ({"ms": mc.Uniform(384.0, 256.0)}, r"'ms'.*Uniform needs lo < hi.*lo=384.0, hi=256.0"),
    ({"ms": mc.Uniform("256", 384.0)}, r"'ms'.*lo must be a real number.*'256'"),
    ({"cs": mc.Normal(1000.0, -5.0)}, r"'cs'.*std > 0.*-5.0"),
    ({"cs": mc.Normal(float("inf"), 5.0)}, r"'cs'.*mean must be finite.*inf"),
    ({"mu": mc.TruncatedNormal(40.0, float("nan"), 35.0, 45.0)}, r"'mu'.*std must be finite"),
    ({"mu": mc.TruncatedNormal(40.0, 1.0, None, 45.0)}, r"'mu'.*lo must be a real number.*None"),
    ({"tau": mc.LatinHypercube(0.02, 0.02)}, r"'tau'.*LatinHypercube needs lo < hi"),
    ({"cls": mc.Grid([True, False])}, r"'cls'.*Grid values must be finite numbers"),
    ({"h": mc.Constant(None)}, r"'h'.*Constant value must be a real number.*None"),
    ({"h": mc.Constant("0.05")}, r"'h'.*Constant value must be a real number.*'0.05'"),
    ({"h": mc.Constant([0.05, 0.06])}, r"'h'.*Constant value must be a scalar.*\(2,\)"),
])
def test_invalid_distribution_parameters(spec, match):
    with pytest.raises(ValueError, match=match):
        mc.sample(0, spec, 4)


@pytest.mark.parametrize("n", [0, -3, True, 2.0, "4", None])
def test_sample_n_must_be_a_positive_int(n):
    with pytest.raises(ValueError, match=r"n must be a positive int, got " + repr(n)):
        mc.sample(0, {"ms": mc.Uniform(1.0, 2.0)}, n)


@pytest.mark.parametrize("dtype", [jnp.int32, "bool", "not-a-dtype"])
def test_sample_dtype_must_be_floating(dtype):
    with pytest.raises(ValueError, match="dtype must be a floating dtype"):
        mc.sample(0, {"ms": mc.Uniform(1.0, 2.0)}, 4, dtype=dtype)


@pytest.mark.parametrize("key, match", [
    (True, r"key must be an int seed.*bool True"),
    (1.5, r"key must be an int seed.*float"),
    (2 ** 70, r"key=1180591620717411303424 is out of range"),
    (-2 ** 63 - 1, r"key=-9223372036854775809 is out of range"),
    ("seed", r"key must be an int seed.*'seed'"),
    (np.array([1, 2], np.int64), r"key must be an int seed.*int64 array of shape \(2,\)"),
    (np.zeros(3, np.uint32), r"key must be .*shape \(3,\)"),
])
def test_bad_keys(key, match):
    with pytest.raises(ValueError, match=match):
        mc.sample(key, {"ms": mc.Uniform(1.0, 2.0)}, 4)
    with pytest.raises(ValueError, match=match):
        mc.run(_never, {"a": np.ones(3)}, chunk_size=2, key=key)


def test_key_array_of_several_keys_is_rejected():
    with pytest.raises(ValueError, match=r"key must be a single key.*shape \(2,\)"):
        mc.as_key(jax.random.split(jax.random.key(0)))


@pytest.mark.parametrize("kw, match", [
    (dict(start=0, count=-1), "count must be a non-negative int, got -1"),
    (dict(start=0, count=2.0), "count must be a non-negative int, got 2.0"),
    (dict(start=True, count=2), "start must be an int sample index, got True"),
    (dict(start=2 ** 32 - 1, count=2), r"start=4294967295 with count=2 leaves .*2\*\*32"),
    (dict(start=-1, count=2), r"start=-1 with count=2"),
])
def test_sample_keys_range(kw, match):
    with pytest.raises(ValueError, match=match):
        mc.sample_keys(0, **kw)


# --------------------------------------------------------------------------------------
# run: every argument checked before fn is called or the checkpoint directory is made

CALLS = []


def _never(p, k):
    CALLS.append(1)
    return {"y": p["a"]}


GOOD = dict(fn=_never, params={"a": np.arange(4.0)}, chunk_size=2, key=0)


@pytest.mark.parametrize("kw, exc, match", [
    (dict(chunk_size=0), ValueError, "chunk_size must be a positive int, got 0"),
    (dict(chunk_size=-2), ValueError, "chunk_size must be a positive int, got -2"),
    (dict(chunk_size=True), ValueError, "chunk_size must be a positive int, got True"),
    (dict(chunk_size=1.5), ValueError, "chunk_size must be a positive int, got 1.5"),
    (dict(keys="per-sample"), ValueError, "keys must be 'sample' or 'chunk', got 'per-sample'"),
    (dict(on_mismatch="ignore"), ValueError, "on_mismatch must be one of.*got 'ignore'"),
    (dict(progress="yes"), TypeError, "progress must be None, True or a callable, got 'yes'"),
    (dict(tag=3), TypeError, "tag must be a str or None, got 3"),
    (dict(jit="no"), TypeError, "jit must be True or False, got 'no'"),
    (dict(sharding="batch"), TypeError, "sharding must be a jax.sharding.Sharding.*'batch'"),
    (dict(fn=None), TypeError, "fn must be callable, got None"),
    (dict(params=[1.0, 2.0]), TypeError, "params must be a dict.*list"),
    (dict(params={}), ValueError, "params is empty"),
    (dict(params={"a": np.ones(3), "b": np.ones(4)}), ValueError,
     r"params disagree on the number of samples.*'a': 3, 'b': 4"),
    (dict(params={"a": np.float64(1.0)}), ValueError, r"params \['a'\] are scalars"),
    (dict(params={"a": np.zeros(0)}), ValueError, "params hold zero samples"),
    (dict(params={"a": np.array([1.0, np.nan, 3.0, np.nan])}), ValueError,
     r"params\['a'\] holds NaN \(2 samples, the first at index 1\)"),
    (dict(params={"a": np.array(["x", "y"])}), ValueError,
     r"params\['a'\] must be numeric.*<U1"),
    (dict(params={1: np.ones(3)}), TypeError, "params names must be str, got 1"),
    (dict(checkpoint_dir=""), ValueError, "checkpoint_dir must be a non-empty path.*''"),
    (dict(checkpoint_dir=5), ValueError, "checkpoint_dir must be a non-empty path.*5"),
])
def test_run_rejects_before_any_work(tmp_path, kw, exc, match):
    CALLS.clear()
    ckpt = tmp_path / "never_made"
    args = {**GOOD, "checkpoint_dir": ckpt, **kw}
    with pytest.raises(exc, match=match):
        mc.run(args.pop("fn"), args.pop("params"), **args)
    assert CALLS == []
    assert not ckpt.exists()


def test_checkpoint_dir_that_is_a_file(tmp_path):
    f = tmp_path / "results.json"
    f.write_text("{}")
    CALLS.clear()
    with pytest.raises(ValueError,
                       match=re.escape(f"checkpoint_dir='{f}' exists and is not a directory")):
        mc.run(**GOOD, checkpoint_dir=f)
    with pytest.raises(ValueError,
                       match=re.escape(f"checkpoint_dir='{f / 'sub'}' cannot be created")):
        mc.run(**GOOD, checkpoint_dir=f / "sub")
    assert CALLS == [] and f.read_text() == "{}"


def test_checkpoint_dir_not_writable_is_detected(tmp_path, monkeypatch):
    """The writability check itself (as root, permissions cannot make a directory
    read-only, so os.access is stubbed to deny writing to this one directory)."""
    d = tmp_path / "ro"
    d.mkdir()
    real = os.access
    monkeypatch.setattr(mc.os, "access",
                        lambda p, mode, **kw: False if os.fspath(p) == os.fspath(d)
                        else real(p, mode, **kw))
    CALLS.clear()
    with pytest.raises(PermissionError,
                       match=re.escape(f"checkpoint_dir='{d}' is not writable")):
        mc.run(**GOOD, checkpoint_dir=d)
    assert CALLS == [] and list(d.iterdir()) == []


def test_non_traceable_fn_with_jit_fails_before_the_checkpoint_is_written(tmp_path):
    def host_only(p, k):
        return {"y": np.asarray(p["a"]) * 2}  # np.asarray of a tracer fails under jit

    with pytest.raises(jax.errors.TracerArrayConversionError):
        mc.run(host_only, {"a": np.ones(3)}, chunk_size=2, checkpoint_dir=tmp_path / "c")
    assert not (tmp_path / "c" / "manifest.json").exists()


# --------------------------------------------------------------------------------------
# statistics


@pytest.mark.parametrize("call, match", [
    (lambda: mc.summarize({"x": np.ones(3)}, np.array([0.0, 0.5, 1.0])),
     r"diverged must be a bool array \(or 0/1\).*float64.*0\.5"),
    (lambda: mc.summarize({"x": np.ones(3)}, np.zeros(3, bool), unstable=np.zeros(2, bool)),
     "unstable has 2 samples, metrics have 3"),
    (lambda: mc.summarize({"x": np.ones(3), "unstable": np.array([0, 2, 0])}),
     r"unstable must be a bool array.*int64.*2"),
    (lambda: mc.summarize({"x": np.ones(3)}, quantiles=(5, 150)),
     r"quantiles must be percentiles in \[0, 100\], got 150"),
    (lambda: mc.summarize({"x": np.ones(3)}, quantiles=(True,)),
     r"quantiles must be percentiles in \[0, 100\], got True"),
    (lambda: mc.summarize({"x": np.ones(3), "y": np.ones(4)}),
     "metrics must share a leading sample axis"),
    (lambda: mc.constraint_stats({"peak_defl_ratio": np.ones(3)}, unstable=np.array([1, 0])),
     "unstable has 2 samples, ratios have 3"),
    (lambda: mc.constraint_stats({"peak_defl_ratio": np.ones(3)},
                                 diverged=np.array([np.nan, 0.0, 0.0])),
     "diverged must be a bool array"),
])
def test_bad_statistics_inputs(call, match):
    with pytest.raises(ValueError, match=match):
        call()
