"""Monte-Carlo sweeps: parameter distributions, chunked (resumable) batched runs, statistics.

Three small pieces, each with one job:

1. **Sampling** — :func:`sample` draws every parameter of a ``spec`` (a dict
   ``name -> distribution``) as an array of shape ``(n,)``. Distributions: :class:`Uniform`,
   :class:`Normal`, :class:`TruncatedNormal`, :class:`LatinHypercube` (one stratified
   marginal per name; several names together form a Latin-hypercube design, see
   :func:`latin_hypercube`), :class:`Grid` (deterministic, full product over all grid names)
   and :class:`Fixed`. Values are in the SI units of the parameter they feed (kg, N/m,
   N s/m, s for delays, m and m/s for road settings ...). Every name draws from its own key,
   ``fold_in(key, crc32(name))``, so adding or removing a parameter never changes the draws
   of the others; the same key always gives the same numbers.
2. **Running** — :func:`run` evaluates a user function ``fn(params_chunk, key) -> metrics``
   over ``N`` samples in chunks of ``chunk_size`` (the last chunk padded, so there is one
   compilation), optionally writing each finished chunk to disk atomically and resuming an
   interrupted sweep. :func:`sample_keys` gives per-sample keys from the *global* sample
   index, so results do not depend on the chunk size (nor, later, on the device count).
3. **Statistics** — :func:`summarize` (mean, std, quantiles, worst case over the
   non-diverged samples; failure rate) and :func:`constraint_stats` (fraction of samples
   meeting every hard constraint, worst ratio). Non-finite values are never averaged:
   they are excluded and counted.

Example (quarter car, masses and a bump height sampled)::

    spec = {"ms": Uniform(256.0, 384.0), "mu": Uniform(35.0, 45.0),
            "height": TruncatedNormal(0.05, 0.01, 0.02, 0.08)}
    params = sample(jax.random.key(0), spec, 10_000)

    def fn(p, keys):                      # p: dict of (c,) arrays, keys: (c,) keys
        plant = presets.build("quarter_it2_nonfragile", ms=p["ms"], mu=p["mu"])
        _, w = roads.bump(t[:, None], p["height"][None, :], 3.0, 15.0)   # (T, c)
        res = simulate(plant, StateFeedback(K), jnp.moveaxis(w, 0, -1)[..., None], dt=1e-3)
        return metrics.summary(res)       # dict of (c,) arrays

    out = run(fn, params, chunk_size=1024, key=jax.random.key(1), checkpoint_dir="ckpt/")
    stats = summarize(out)                # uses out["diverged"]
"""
from __future__ import annotations

import dataclasses
import hashlib
import itertools
import json
import math
import os
import time
import warnings
import zlib
from pathlib import Path
from typing import Any, Callable, Mapping, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from jaxsusp.atomic import write_atomic

Array = Any

__all__ = [
    "Distribution", "Uniform", "Normal", "TruncatedNormal", "LatinHypercube", "Grid", "Fixed",
    "sample", "latin_hypercube", "grid_shape", "as_key", "sample_keys", "batch_sharding",
    "run", "Progress", "CheckpointMismatchError", "fingerprint", "summarize",
    "constraint_stats", "peak_ratios",
]


# --------------------------------------------------------------------------------------
# keys


def as_key(key) -> jax.Array:
    """A typed ``jax.random`` key (shape ``()``) from an int seed, a typed key, or legacy
    ``jax.random.PRNGKey`` data (``uint32`` of shape ``(2,)``). The same seed in any of these
    forms gives the same key."""
    if isinstance(key, (int, np.integer)):
        return jax.random.key(int(key))
    kdtype = getattr(key, "dtype", None)
    if kdtype is not None and jnp.issubdtype(kdtype, jax.dtypes.prng_key):
        if key.shape != ():
            raise ValueError(f"expected a single key (shape ()), got a key array of shape "
                             f"{key.shape}")
        return key
    arr = jnp.asarray(key)
    if arr.dtype != jnp.uint32 or arr.shape != (2,):
        raise ValueError("key must be an int seed, a jax.random.key(...) or legacy PRNGKey data "
                         f"of shape (2,) uint32, got {arr.dtype} {arr.shape}")
    return jax.random.wrap_key_data(arr)


def _name_id(name: str) -> int:
    return zlib.crc32(name.encode("utf-8"))


def _name_key(key, name: str):
    """The key of parameter ``name``: ``fold_in(key, crc32(name))``."""
    return jax.random.fold_in(key, _name_id(name))


def sample_keys(key, start, count: int) -> jax.Array:
    """Per-sample keys ``fold_in(key, i)`` for the global sample indices
    ``i = start, ..., start + count - 1``.

    Args:
        key: the run's key (int seed, typed key or legacy key data).
        start: index of the first sample (int, may be traced).
        count: number of keys (static int).

    Returns:
        typed key array of shape ``(count,)``. Sample ``i`` gets the same key whatever chunk
        (or device) it is computed in, so a ``fn`` that draws its randomness from these keys
        gives results independent of the chunk size.
    """
    key = as_key(key)
    idx = jnp.asarray(start, jnp.uint32) + jnp.arange(int(count), dtype=jnp.uint32)
    return jax.vmap(lambda i: jax.random.fold_in(key, i))(idx)


# --------------------------------------------------------------------------------------
# distributions


def _finite(name: str, field: str, v) -> float:
    v = float(v)
    if not math.isfinite(v):
        raise ValueError(f"parameter {name!r}: {field} must be finite, got {v!r}")
    return v


class Distribution:
    """Base class: ``draw(key, n, dtype) -> (n,)`` and ``check(name)`` (raises ``ValueError``
    naming the parameter when the distribution's own numbers are invalid)."""

    def check(self, name: str) -> None:  # pragma: no cover - overridden
        pass

    def draw(self, key, n: int, dtype) -> jax.Array:  # pragma: no cover - overridden
        raise NotImplementedError


@dataclasses.dataclass(frozen=True)
class Uniform(Distribution):
    """Uniform on ``[lo, hi)``, ``lo < hi`` finite (units of the parameter)."""

    lo: float
    hi: float

    def check(self, name):
        lo, hi = _finite(name, "lo", self.lo), _finite(name, "hi", self.hi)
        if not lo < hi:
            raise ValueError(f"parameter {name!r}: Uniform needs lo < hi, got lo={lo!r}, hi={hi!r}")

    def draw(self, key, n, dtype):
        return jax.random.uniform(key, (n,), dtype, self.lo, self.hi)


@dataclasses.dataclass(frozen=True)
class Normal(Distribution):
    """Normal with ``mean`` and standard deviation ``std > 0`` (units of the parameter).
    Unbounded: for masses or stiffnesses prefer :class:`TruncatedNormal`."""

    mean: float
    std: float

    def check(self, name):
        _finite(name, "mean", self.mean)
        std = _finite(name, "std", self.std)
        if not std > 0:
            raise ValueError(f"parameter {name!r}: Normal needs std > 0, got std={std!r}")

    def draw(self, key, n, dtype):
        return self.mean + self.std * jax.random.normal(key, (n,), dtype)


@dataclasses.dataclass(frozen=True)
class TruncatedNormal(Distribution):
    """Normal(``mean``, ``std``) conditioned on ``[lo, hi]``; ``std > 0``, ``lo < hi``.

    ``mean`` need not lie in ``[lo, hi]`` but the interval must keep some probability mass
    (within 30 standard deviations of the mean)."""

    mean: float
    std: float
    lo: float
    hi: float

    def check(self, name):
        mean = _finite(name, "mean", self.mean)
        std = _finite(name, "std", self.std)
        lo, hi = _finite(name, "lo", self.lo), _finite(name, "hi", self.hi)
        if not std > 0:
            raise ValueError(f"parameter {name!r}: TruncatedNormal needs std > 0, got {std!r}")
        if not lo < hi:
            raise ValueError(f"parameter {name!r}: TruncatedNormal needs lo < hi, got "
                             f"lo={lo!r}, hi={hi!r}")
        if (lo - mean) / std > 30 or (hi - mean) / std < -30:
            raise ValueError(f"parameter {name!r}: [lo, hi] = [{lo!r}, {hi!r}] lies more than 30 "
                             f"std from the mean {mean!r}; no usable probability mass")

    def draw(self, key, n, dtype):
        a = (self.lo - self.mean) / self.std
        b = (self.hi - self.mean) / self.std
        z = jax.random.truncated_normal(key, a, b, (n,), dtype)
        return jnp.clip(self.mean + self.std * z, self.lo, self.hi)


@dataclasses.dataclass(frozen=True)
class LatinHypercube(Distribution):
    """Stratified uniform on ``[lo, hi)``: of ``n`` draws exactly one falls in each of the
    ``n`` equal strata ``[lo + j (hi - lo) / n, lo + (j + 1) (hi - lo) / n)``, in a random
    order, at a uniform position inside its stratum. Each name permutes its strata with its
    own key, so several :class:`LatinHypercube` names together are a Latin-hypercube design
    (each one-dimensional projection hits every stratum once)."""

    lo: float
    hi: float

    def check(self, name):
        Uniform(self.lo, self.hi).check(name)

    def draw(self, key, n, dtype):
        kp, ku = jax.random.split(key)
        strata = jax.random.permutation(kp, n)
        u = jax.random.uniform(ku, (n,), dtype)
        frac = (strata.astype(dtype) + u) / n
        # rounding may reach the upper edge for huge n; keep the half-open interval
        return jnp.minimum(self.lo + (self.hi - self.lo) * frac,
                           jnp.nextafter(jnp.asarray(self.hi, dtype), jnp.asarray(-jnp.inf, dtype)))


@dataclasses.dataclass(frozen=True)
class Grid(Distribution):
    """Deterministic values ``values`` (1-D, finite, non-empty). With several :class:`Grid`
    names in one spec, the samples run over their full product (``itertools.product`` order:
    the first grid name in the spec varies slowest), each grid point repeated
    ``n / prod(len(values))`` times in a contiguous block; ``n`` must be a multiple of the
    product size. Integer values (an ISO road-class index) keep their integer dtype."""

    values: tuple

    def __init__(self, values):
        if np.ndim(values) != 1:
            raise ValueError(f"Grid values must be 1-D, got shape {np.shape(values)}")
        object.__setattr__(self, "values", tuple(np.asarray(values).tolist()))

    def check(self, name):
        v = np.asarray(self.values)
        if v.size == 0:
            raise ValueError(f"parameter {name!r}: Grid needs at least one value")
        if v.dtype.kind not in "iuf" or not np.all(np.isfinite(v)):
            raise ValueError(f"parameter {name!r}: Grid values must be finite numbers, got "
                             f"{self.values!r}")

    def _array(self, dtype):
        v = np.asarray(self.values)
        return jnp.asarray(v) if v.dtype.kind in "iu" else jnp.asarray(v, dtype)

    def draw(self, key, n, dtype):  # a lone grid: tiled in blocks, see sample()
        v = self._array(dtype)
        if n % v.shape[0]:
            raise ValueError(f"n={n} is not a multiple of the grid size {v.shape[0]}")
        return jnp.repeat(v, n // v.shape[0])


@dataclasses.dataclass(frozen=True)
class Fixed(Distribution):
    """The same ``value`` for every sample (may be ``inf``, e.g. ``u_max``; never NaN)."""

    value: float

    def check(self, name):
        if np.isnan(np.asarray(self.value, float)).any():
            raise ValueError(f"parameter {name!r}: Fixed value is NaN")
        if np.ndim(self.value) != 0:
            raise ValueError(f"parameter {name!r}: Fixed value must be a scalar, got shape "
                             f"{np.shape(self.value)}")

    def draw(self, key, n, dtype):
        v = np.asarray(self.value)
        return jnp.full((n,), v, v.dtype if v.dtype.kind in "iub" else dtype)


def _as_distribution(name, d) -> Distribution:
    if not isinstance(name, str):
        raise TypeError(f"parameter names must be str, got {name!r}")
    if isinstance(d, Distribution):
        return d
    if isinstance(d, (int, float, np.number)):
        return Fixed(d)
    raise TypeError(f"parameter {name!r}: expected a Distribution (Uniform, Normal, "
                    f"TruncatedNormal, LatinHypercube, Grid, Fixed) or a number, got {d!r}")


def _validated(spec: Mapping[str, Any]) -> dict[str, Distribution]:
    if not isinstance(spec, Mapping):
        raise TypeError(f"spec must be a dict name -> Distribution, got {type(spec).__name__}")
    out = {name: _as_distribution(name, d) for name, d in spec.items()}
    seen = {}
    for name, d in out.items():
        d.check(name)
        i = _name_id(name)
        if i in seen:  # pragma: no cover - crc32 collision, astronomically unlikely
            raise ValueError(f"parameters {seen[i]!r} and {name!r} share a key id; rename one")
        seen[i] = name
    return out


def grid_shape(spec: Mapping[str, Any]) -> tuple[int, ...]:
    """Lengths of the :class:`Grid` axes of ``spec``, in spec order (``()`` if none).

    ``out[k].reshape(grid_shape(spec) + (-1,))`` arranges a sweep's results by grid point,
    with the random repetitions on the last axis."""
    return tuple(len(d.values) for d in _validated(spec).values() if isinstance(d, Grid))


def sample(key, spec: Mapping[str, Any], n: int, *, dtype=None) -> dict[str, jax.Array]:
    """Draw ``n`` samples of every parameter of ``spec``.

    Args:
        key: int seed, typed key or legacy key data. Parameter ``name`` uses
            ``fold_in(key, crc32(name))``: its draws depend only on ``key``, its distribution
            and ``n``, never on the other entries of ``spec``.
        spec: ``name -> Distribution`` (a plain number means :class:`Fixed`), values in the
            SI units of the parameter.
        n: number of samples (Python int >= 1); a multiple of ``prod(grid_shape(spec))``
            when the spec has grids.
        dtype: floating dtype of the draws (default float64 with x64 enabled).

    Returns:
        dict ``name -> (n,)`` array, in spec order.

    Raises:
        ValueError naming the parameter for an invalid distribution (``lo >= hi``,
        ``std <= 0``, non-finite numbers, empty grid ...), or for ``n`` not a positive multiple
        of the grid size; TypeError for an entry that is not a distribution.
    """
    if isinstance(n, bool) or not isinstance(n, (int, np.integer)) or n < 1:
        raise ValueError(f"n must be a positive int, got {n!r}")
    n = int(n)
    dists = _validated(spec)
    dtype = jnp.dtype(dtype or jnp.result_type(float))
    key = as_key(key)
    grids = {k: d for k, d in dists.items() if isinstance(d, Grid)}
    g_total = math.prod(len(d.values) for d in grids.values())
    if n % g_total:
        raise ValueError(f"n={n} must be a multiple of the grid size {g_total} "
                         f"(grids: {', '.join(f'{k}[{len(d.values)}]' for k, d in grids.items())})")
    out = {}
    if grids:
        reps = n // g_total
        points = list(itertools.product(*(range(len(d.values)) for d in grids.values())))
        idx = np.repeat(np.asarray(points, dtype=np.int64).reshape(g_total, len(grids)), reps,
                        axis=0)
        grid_cols = {k: d._array(dtype)[jnp.asarray(idx[:, j])] for j, (k, d) in
                     enumerate(grids.items())}
    for name, d in dists.items():
        out[name] = grid_cols[name] if isinstance(d, Grid) else d.draw(_name_key(key, name), n,
                                                                        dtype)
    return out


def latin_hypercube(key, ranges: Mapping[str, tuple[float, float]], n: int, *,
                    dtype=None) -> dict[str, jax.Array]:
    """Latin-hypercube design over ``ranges`` (``name -> (lo, hi)``, SI units): ``n`` points,
    each one-dimensional projection hitting each of ``n`` equal strata exactly once.
    Same as ``sample(key, {k: LatinHypercube(lo, hi)}, n)``; returns ``name -> (n,)``."""
    return sample(key, {k: LatinHypercube(*map(float, r)) for k, r in ranges.items()}, n,
                  dtype=dtype)


# --------------------------------------------------------------------------------------
# chunked runs


class CheckpointMismatchError(ValueError):
    """A checkpoint directory holds another run (different fingerprint)."""


class Progress(NamedTuple):
    """What a ``progress`` callable receives after every chunk.

    ``chunk``: index of the chunk just finished; ``computed``: False if it was loaded from a
    checkpoint; ``chunks_done`` / ``n_chunks``; ``samples_done`` / ``n_samples``;
    ``elapsed_s`` [s]; ``samples_per_s`` over the chunks computed in this call (NaN before
    the first; the first computed chunk includes the compilation); ``eta_s`` [s] estimate
    for the remaining chunks (NaN if unknown)."""

    chunk: int
    computed: bool
    chunks_done: int
    n_chunks: int
    samples_done: int
    n_samples: int
    elapsed_s: float
    samples_per_s: float
    eta_s: float


def _hash_arrays(params: Mapping[str, np.ndarray]) -> str:
    h = hashlib.sha256()
    for name in sorted(params):
        a = np.ascontiguousarray(params[name])
        h.update(name.encode())
        h.update(str(a.dtype).encode())
        h.update(str(a.shape).encode())
        h.update(a.tobytes())
    return h.hexdigest()


def fingerprint(params: Mapping[str, Any], *, chunk_size: int, key=None, keys: str = "sample",
                tag: str | None = None) -> dict:
    """The identity of a run, as stored in a checkpoint manifest: ``n_samples``,
    ``chunk_size``, ``params_sha256`` (names, dtypes, shapes and bytes of every parameter
    array), ``key_sha256`` (``None`` without a key), ``keys`` mode and the user ``tag``
    (e.g. a hash of the experiment configuration, since ``fn`` itself cannot be hashed)."""
    p = {k: np.asarray(v) for k, v in params.items()}
    n = _n_samples(p)
    kh = None
    if key is not None:
        kh = hashlib.sha256(np.asarray(jax.random.key_data(as_key(key))).tobytes()).hexdigest()
    return {"n_samples": int(n), "chunk_size": int(chunk_size), "params_sha256": _hash_arrays(p),
            "key_sha256": kh, "keys": keys, "tag": tag}


def _n_samples(params: Mapping[str, np.ndarray]) -> int:
    if not params:
        raise ValueError("params is empty: give at least one (N,) parameter array")
    ns = {k: (v.shape[0] if v.ndim else None) for k, v in params.items()}
    bad = [k for k, v in ns.items() if v is None]
    if bad:
        raise ValueError(f"parameter(s) {bad} are scalars; every parameter needs a leading "
                         "sample axis (N, ...)")
    vals = set(ns.values())
    if len(vals) != 1:
        raise ValueError(f"parameters disagree on the number of samples: {ns}")
    n = vals.pop()
    if n < 1:
        raise ValueError("params hold zero samples")
    return n


def batch_sharding(devices=None) -> jax.sharding.NamedSharding:
    """Sharding that splits the leading (sample) axis over ``devices`` (default: all
    ``jax.devices()``), for :func:`run`'s ``sharding`` argument: a 1-D mesh with axis
    ``"batch"`` and ``PartitionSpec("batch")``."""
    devs = np.asarray(jax.devices() if devices is None else devices)
    mesh = jax.sharding.Mesh(devs.reshape(-1), ("batch",))
    return jax.sharding.NamedSharding(mesh, jax.sharding.PartitionSpec("batch"))


def _put(tree, sharding):
    """Place host arrays (every process holds the same ones) on ``sharding``; across several
    processes (``jax.distributed``) each builds only its own devices' shards."""
    if sharding.is_fully_addressable:
        return jax.device_put(tree, sharding)

    def one(a):
        if jnp.issubdtype(a.dtype, jax.dtypes.prng_key):
            return jax.random.wrap_key_data(one(np.asarray(jax.random.key_data(a))),
                                            impl=jax.random.key_impl(a))
        a = np.asarray(a)
        return jax.make_array_from_callback(a.shape, sharding, lambda idx: a[idx])

    return jax.tree_util.tree_map(one, tree)


def _fetch(v) -> np.ndarray:
    """A result on the host of every process (gathered when it spans several processes)."""
    if getattr(v, "is_fully_addressable", True):
        return np.asarray(jax.device_get(v))
    from jax.experimental import multihost_utils

    return np.asarray(multihost_utils.process_allgather(v, tiled=True))


def _chunk_path(d: Path, i: int) -> Path:
    return d / f"chunk_{i:06d}.npz"


def _save_npz_atomic(path: Path, arrays: dict[str, np.ndarray]) -> None:
    write_atomic(path, lambda f: np.savez(f, **arrays), binary=True)


def _write_json_atomic(path: Path, obj) -> None:
    write_atomic(path, lambda f: json.dump(obj, f, indent=1))


MANIFEST = "manifest.json"
_FORMAT = "jaxsusp.montecarlo/1"
_META = ("__start__", "__count__", "__fingerprint__")


def _open_checkpoint(d: Path, fp: dict, n_chunks: int) -> str:
    """Create or check the manifest; returns the fingerprint digest stored in chunk files."""
    d.mkdir(parents=True, exist_ok=True)
    digest = hashlib.sha256(json.dumps(fp, sort_keys=True).encode()).hexdigest()
    mpath = d / MANIFEST
    if mpath.exists():
        try:
            old = json.loads(mpath.read_text())
        except (OSError, json.JSONDecodeError) as e:
            raise CheckpointMismatchError(f"{mpath} is not a readable manifest ({e}); use an "
                                          "empty checkpoint_dir") from None
        old_fp = old.get("fingerprint", {})
        if old.get("format") != _FORMAT or old_fp != fp:
            diff = sorted(k for k in set(fp) | set(old_fp) if fp.get(k) != old_fp.get(k))
            lines = [f"  {k}: checkpoint {old_fp.get(k)!r}, this run {fp.get(k)!r}" for k in diff]
            raise CheckpointMismatchError(
                f"checkpoint {d} belongs to another run; differing fields:\n" + "\n".join(lines)
                + "\nUse another checkpoint_dir (or delete this one) instead of mixing runs.")
    else:
        stray = sorted(p.name for p in d.glob("chunk_*.npz"))
        if stray:
            raise CheckpointMismatchError(f"{d} holds chunk files {stray[:3]}... but no manifest; "
                                          "use an empty checkpoint_dir")
        _write_json_atomic(mpath, {"format": _FORMAT, "fingerprint": fp, "n_chunks": n_chunks,
                                   "digest": digest})
    for tmp in d.glob(".chunk_*.tmp"):  # leftovers of a kill during a write
        try:
            tmp.unlink()
        except OSError:
            pass
    return digest


def _load_chunk(path: Path, digest: str, start: int, count: int) -> dict[str, np.ndarray] | None:
    if not path.exists():
        return None
    with np.load(path, allow_pickle=False) as z:
        data = {k: z[k] for k in z.files}
    if (str(data.get("__fingerprint__", "")) != digest or int(data.get("__start__", -1)) != start
            or int(data.get("__count__", -1)) != count):
        raise CheckpointMismatchError(f"{path} does not belong to this run (fingerprint or "
                                      "sample range differ); use another checkpoint_dir")
    return {k: v for k, v in data.items() if k not in _META}


def run(
    fn: Callable[[dict, Any], Mapping[str, Array]],
    params: Mapping[str, Array],
    *,
    chunk_size: int,
    key=None,
    keys: str = "sample",
    progress: Callable[[Progress], Any] | bool | None = None,
    checkpoint_dir: str | os.PathLike | None = None,
    tag: str | None = None,
    jit: bool = True,
    sharding: jax.sharding.Sharding | None = None,
) -> dict[str, np.ndarray]:
    """Evaluate ``fn`` over ``N`` samples in chunks of ``chunk_size``.

    Args:
        fn: ``fn(params_chunk, key) -> dict name -> (c, ...) array``, where ``params_chunk``
            is ``params`` restricted to ``c = chunk_size`` consecutive samples (the last chunk
            padded by repeating the last sample; padding is dropped from the results). It
            typically builds the batched plant, calls :func:`jaxsusp.simulate.simulate` and
            returns :func:`jaxsusp.metrics.summary`. Jitted once (one chunk shape).
        params: ``name -> (N, ...)`` arrays (e.g. from :func:`sample`), all with the same
            leading sample axis ``N``; moved to the host (NumPy) and sliced per chunk.
        chunk_size: samples per call of ``fn`` (int >= 1; clipped to ``N``). Bounds the
            memory: a chunk needs ``O(chunk_size)``, never ``O(N)``.
        key: int seed or ``jax.random`` key, or ``None`` (then ``fn`` gets ``None``).
        keys: what ``fn`` receives as ``key``: ``"sample"`` (default) the per-sample keys
            ``sample_keys(key, start, c)`` of shape ``(c,)`` (results then do not depend on
            ``chunk_size``); ``"chunk"`` one key ``fold_in(key, chunk_index)`` per chunk
            (results then depend on the chunking).
        progress: ``None``; ``True`` for a tqdm bar (chunks done, samples/s, ETA); or a
            callable receiving a :class:`Progress` after every chunk (computed or loaded).
        checkpoint_dir: directory for a resumable sweep. Each finished chunk is written
            atomically (temp file + ``os.replace``) as ``chunk_<index>.npz`` (6 digits);
            ``manifest.json`` holds the :func:`fingerprint`. A rerun with the same fingerprint
            loads finished chunks instead of computing them, so an interrupted sweep resumes
            with identical final results; a different fingerprint raises
            :class:`CheckpointMismatchError` (runs are never mixed).
        tag: extra string in the fingerprint (e.g. a hash of the experiment config or of
            ``fn``'s settings), so that changing it invalidates old checkpoints.
        jit: ``jax.jit`` ``fn`` (default). ``False`` calls ``fn`` as given (already jitted,
            or instrumented).
        sharding: optional :class:`jax.sharding.Sharding` of the sample axis (e.g.
            :func:`batch_sharding`) applied to each chunk's parameters and keys before the
            call; ``chunk_size`` must then be a multiple of the number of devices. With
            several processes (``jax.distributed.initialize`` in each, then the same call in
            each) the mesh spans every process's devices, each process computes its shards
            and every process gets the whole result; a ``checkpoint_dir`` must then be on a
            filesystem all processes share (each writes the same bytes atomically).

    Returns:
        dict ``name -> (N, ...)`` NumPy arrays, samples in the order of ``params``.
    """
    if isinstance(chunk_size, bool) or not isinstance(chunk_size, (int, np.integer)) \
            or chunk_size < 1:
        raise ValueError(f"chunk_size must be a positive int, got {chunk_size!r}")
    if keys not in ("sample", "chunk"):
        raise ValueError(f"keys must be 'sample' or 'chunk', got {keys!r}")
    host = {k: np.asarray(v) for k, v in params.items()}
    N = _n_samples(host)
    fp = fingerprint(host, chunk_size=int(chunk_size), key=key, keys=keys, tag=tag)
    c = min(int(chunk_size), N)
    n_chunks = -(-N // c)
    if sharding is not None:
        n_dev = len(sharding.device_set)
        if c % n_dev:
            raise ValueError(f"chunk_size={c} must be a multiple of the {n_dev} devices of the "
                             "sharding")
    rkey = None if key is None else as_key(key)
    call = jax.jit(fn) if jit else fn

    ckpt = None if checkpoint_dir is None else Path(checkpoint_dir)
    digest = _open_checkpoint(ckpt, fp, n_chunks) if ckpt is not None else None

    bar = None
    if progress is True:
        from tqdm.auto import tqdm

        bar = tqdm(total=n_chunks, unit="chunk", desc="monte carlo")
    elif progress is not None and progress is not False and not callable(progress):
        raise TypeError(f"progress must be None, True or a callable, got {progress!r}")

    results: list[dict[str, np.ndarray]] = []
    t0 = time.perf_counter()
    t_compute, n_computed_samples, n_computed_chunks = 0.0, 0, 0
    names = None
    try:
        for i in range(n_chunks):
            start = i * c
            count = min(c, N - start)
            out = None if ckpt is None else _load_chunk(_chunk_path(ckpt, i), digest, start, count)
            computed = out is None
            if computed:
                tc = time.perf_counter()
                idx = np.minimum(np.arange(start, start + c), N - 1)
                chunk = {k: v[idx] for k, v in host.items()}
                if rkey is None:
                    k_arg = None
                elif keys == "sample":
                    k_arg = sample_keys(rkey, start, c)
                else:
                    k_arg = jax.random.fold_in(rkey, i)
                if sharding is not None:
                    chunk = _put(chunk, sharding)
                    if keys == "sample" and k_arg is not None:
                        k_arg = _put(k_arg, sharding)
                res = call(chunk, k_arg)
                if not isinstance(res, Mapping):
                    raise TypeError(f"fn must return a dict of (c, ...) arrays, got "
                                    f"{type(res).__name__}")
                out = {}
                for name, v in res.items():
                    a = _fetch(v)
                    if a.ndim == 0 or a.shape[0] != c:
                        raise ValueError(f"fn output {name!r} has shape {a.shape}; expected a "
                                         f"leading sample axis of length {c}")
                    out[str(name)] = a[:count]
                if ckpt is not None:
                    bad = [k for k in out if k in _META]
                    if bad:
                        raise ValueError(f"output names {bad} are reserved")
                    _save_npz_atomic(_chunk_path(ckpt, i),
                                     {**out, "__start__": np.asarray(start),
                                      "__count__": np.asarray(count),
                                      "__fingerprint__": np.asarray(digest)})
                t_compute += time.perf_counter() - tc
                n_computed_samples += count
                n_computed_chunks += 1
            if names is None:
                names = list(out)
            elif set(out) != set(names):
                raise ValueError(f"chunk {i} has outputs {sorted(out)}, earlier chunks "
                                 f"{sorted(names)}")
            results.append(out)
            rate = n_computed_samples / t_compute if t_compute > 0 else math.nan
            remaining = N - (start + count)
            eta = remaining / rate if rate == rate and rate > 0 else math.nan
            info = Progress(i, computed, i + 1, n_chunks, start + count, N,
                            time.perf_counter() - t0, rate, eta)
            if bar is not None:
                bar.update(1)
                if rate == rate:
                    bar.set_postfix(samples_per_s=f"{rate:.3g}", refresh=False)
            elif callable(progress):
                progress(info)
    finally:
        if bar is not None:
            bar.close()
    return {k: np.concatenate([r[k] for r in results], axis=0) for k in names}


# --------------------------------------------------------------------------------------
# statistics


def _stats(a: np.ndarray, ok: np.ndarray, quantiles) -> dict:
    """Statistics along axis 0 of ``a`` over the rows with ``ok`` (and finite values)."""
    a = np.asarray(a)
    if a.dtype == bool:
        a = a.astype(float)
    a = a.astype(float)
    okb = ok.reshape(ok.shape + (1,) * (a.ndim - 1))
    use = okb & np.isfinite(a)
    x = np.where(use, a, np.nan)
    n_used = use.sum(axis=0)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)
        out = {
            "mean": np.nanmean(x, axis=0),
            "std": np.nanstd(x, axis=0, ddof=1) if x.shape[0] > 1 else np.full(x.shape[1:],
                                                                               np.nan),
            **{f"p{q:g}": np.nanpercentile(x, q, axis=0) for q in quantiles},
            "max": np.nanmax(x, axis=0) if x.shape[0] else np.nan,
            "min": np.nanmin(x, axis=0) if x.shape[0] else np.nan,
        }
    out["n_used"] = n_used
    # finite-but-excluded never happens; report the non-diverged rows that were not finite
    out["n_nonfinite"] = (okb & ~np.isfinite(a)).sum(axis=0)

    def scal(v):
        v = np.asarray(v)
        return v.item() if v.ndim == 0 else v

    return {k: scal(v) for k, v in out.items()}


def summarize(metrics: Mapping[str, Array], diverged: Array | None = None, *,
              quantiles=(5, 50, 95)) -> dict:
    """Statistics of a sweep over the non-diverged samples.

    Args:
        metrics: ``name -> (N,)`` (or ``(N, ...)``) arrays, e.g. :func:`run`'s output of
            :func:`jaxsusp.metrics.summary`; an entry ``"diverged"`` is used as the flag when
            ``diverged`` is not given, and is not summarised itself.
        diverged: ``(N,)`` bool, True for samples that diverged (default: none).
        quantiles: percentiles to report (keys ``p5``, ``p50``, ``p95`` by default).

    Returns:
        ``{"n": N, "n_diverged": int, "failure_rate": n_diverged / N, "metrics": {name:
        {"mean", "std" (ddof=1), "p5", "p50", "p95", "max" (worst case), "min", "n_used",
        "n_nonfinite"}}}``. Diverged samples are excluded and counted; a non-diverged sample
        with a non-finite value is excluded from that metric and counted in ``n_nonfinite``.
        With no usable sample a statistic is NaN (written as ``null`` by
        ``experiments.common.write_json_atomic``).
    """
    m = {k: np.asarray(v) for k, v in metrics.items()}
    if diverged is None:
        diverged = m.get("diverged")
    sizes = {k: v.shape[0] if v.ndim else None for k, v in m.items()}
    if any(s is None for s in sizes.values()) or len(set(sizes.values())) > 1:
        raise ValueError(f"metrics must share a leading sample axis, got shapes "
                         f"{ {k: v.shape for k, v in m.items()} }")
    N = next(iter(sizes.values())) if sizes else (0 if diverged is None else len(diverged))
    div = np.zeros(N, bool) if diverged is None else np.asarray(diverged, bool).reshape(-1)
    if div.shape[0] != N:
        raise ValueError(f"diverged has {div.shape[0]} samples, metrics have {N}")
    if N == 0:
        raise ValueError("no samples to summarise")
    ok = ~div
    nd = int(div.sum())
    return {
        "n": int(N),
        "n_diverged": nd,
        "failure_rate": nd / N if N else math.nan,
        "metrics": {k: _stats(v, ok, quantiles) for k, v in m.items() if k != "diverged"},
    }


def peak_ratios(metrics: Mapping[str, Array]) -> dict[str, Array]:
    """The hard-constraint ratios of a :func:`jaxsusp.metrics.summary` dict: every
    ``peak_<output>_ratio`` entry (peak over its bound)."""
    return {k: v for k, v in metrics.items() if k.startswith("peak_") and k.endswith("_ratio")}


def constraint_stats(ratios: Mapping[str, Array], diverged: Array | None = None) -> dict:
    """How often the hard constraints hold.

    Args:
        ratios: ``name -> (N,)`` peak ratios (signal over bound, see :func:`peak_ratios`).
        diverged: ``(N,)`` bool (default: none diverged).

    Returns:
        ``{"n", "n_diverged", "fraction_satisfied": fraction of all N samples with every ratio
        <= 1 (a diverged sample, or one with a NaN ratio, counts as violating),
        "worst_ratio": max ratio over the non-diverged samples (NaN if none),
        "worst_constraint": its name, "per_constraint": {name: {"fraction_satisfied",
        "worst_ratio"}}}``.
    """
    r = {k: np.asarray(v, float).reshape(-1) for k, v in ratios.items()}
    if not r:
        raise ValueError("no ratios given")
    ns = {v.shape[0] for v in r.values()}
    if len(ns) != 1:
        raise ValueError(f"ratios disagree on the number of samples: "
                         f"{ {k: v.shape for k, v in r.items()} }")
    N = ns.pop()
    div = np.zeros(N, bool) if diverged is None else np.asarray(diverged, bool).reshape(-1)
    if div.shape[0] != N:
        raise ValueError(f"diverged has {div.shape[0]} samples, ratios have {N}")
    ok = ~div
    per, all_ok, worst, worst_name = {}, ok.copy(), -math.inf, None
    for k, v in r.items():
        sat = ok & (v <= 1.0)  # NaN compares False: violating
        all_ok &= sat
        vals = v[ok & ~np.isnan(v)]
        w = float(vals.max()) if vals.size else math.nan
        per[k] = {"fraction_satisfied": float(sat.mean()) if N else math.nan, "worst_ratio": w}
        if w == w and w > worst:
            worst, worst_name = w, k
    return {
        "n": int(N),
        "n_diverged": int(div.sum()),
        "fraction_satisfied": float(all_ok.mean()) if N else math.nan,
        "worst_ratio": worst if worst_name is not None else math.nan,
        "worst_constraint": worst_name,
        "per_constraint": per,
    }
