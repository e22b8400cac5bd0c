"""Delay ring buffers and delay processes.

A :class:`RingBuffer` holds the last ``capacity`` values of a signal (controls for an input
delay, states for a state delay). Its layout is *structure of arrays*: ``data`` has shape
``(capacity,) + value_shape`` with the batch as the last axis of ``value_shape``, so reads and
writes are contiguous vector operations over the batch.

A delay process (the contract: :class:`jaxsusp.protocols.DelayProcess`) says, at every
simulation step, how many steps back the actuator (or the delayed dynamics) reads.
:meth:`~jaxsusp.protocols.DelayProcess.offsets` returns either a time-invariant array of
shape ``batch_shape`` (or a scalar) or a per-step array of shape ``(n_steps,) + batch_shape``
(time first: the layout the scan reads; a user's history for :class:`TimeVarying` is given
batch-first, ``batch_shape + (n_steps,)``, like every other signal),
in units of steps (float: a fractional read interpolates linearly, which makes results
differentiable with respect to the delay).

Every random draw takes an explicit key: an int seed (``jax.random.key(seed)``), a typed key
or legacy ``jax.random.PRNGKey`` data, all giving the same numbers for the same seed. The
``offsets`` of a stochastic process also take per-sample keys, a key array whose shape
broadcasts to ``batch_shape``: each sample then draws its path from its own key alone, so
the same key gives the same path whatever batch (or chunk of a sweep) the sample is in.
"""
from __future__ import annotations

import dataclasses
import functools
import math
from typing import Callable, ClassVar

import jax
import jax.numpy as jnp
import numpy as np

from jaxsusp._checks import as_key, check_key_shape
from jaxsusp.protocols import DelayProcess


# --------------------------------------------------------------------------------------
# ring buffer


@dataclasses.dataclass(frozen=True)
class RingBuffer:
    """Fixed-capacity circular buffer.

    Fields: ``data`` ``(capacity,) + value_shape``; ``head`` int32 scalar, the slot of the most
    recent push.
    """

    data: jax.Array
    head: jax.Array

    @property
    def capacity(self) -> int:
        """Number of slots: reads reach at most ``capacity - 1`` pushes back."""
        return self.data.shape[0]


jax.tree_util.register_dataclass(RingBuffer, data_fields=["data", "head"], meta_fields=[])


def ring_buffer(capacity: int, fill) -> RingBuffer:
    """Buffer of ``capacity`` slots, every slot equal to ``fill`` (the signal's history before
    t = 0); ``fill`` has the value shape, e.g. ``(m, B)``."""
    if not isinstance(capacity, (int, np.integer)) or capacity < 1:
        raise ValueError(f"capacity must be a positive int, got {capacity!r}")
    fill = jnp.asarray(fill)
    data = jnp.broadcast_to(fill, (int(capacity),) + fill.shape)
    return RingBuffer(data, jnp.asarray(capacity - 1, jnp.int32))


def push(buf: RingBuffer, value) -> RingBuffer:
    """Write ``value`` (value shape) into the next slot; it becomes the read at offset 0."""
    head = (buf.head + 1) % buf.capacity
    return RingBuffer(jax.lax.dynamic_update_index_in_dim(buf.data, value, head, 0), head)


def read(buf: RingBuffer, k) -> jax.Array:
    """Value pushed ``k`` pushes ago (``k = 0``: the latest).

    ``k``: int scalar (one delay for all samples) or int array of shape ``(B,)`` (one delay per
    sample; the batch is the last axis of the value). ``0 <= k < capacity`` is the caller's
    contract: :func:`capacity_for` sizes buffers so that it holds.
    """
    k = jnp.asarray(k)
    if k.ndim == 0:
        return jax.lax.dynamic_index_in_dim(buf.data, (buf.head - k) % buf.capacity, 0,
                                            keepdims=False)
    idx = (buf.head - k.astype(jnp.int32)) % buf.capacity  # (B,)
    idx = jnp.broadcast_to(idx, (1,) + buf.data.shape[1:])
    return jnp.take_along_axis(buf.data, idx, axis=0)[0]


def read_fractional(buf: RingBuffer, d) -> jax.Array:
    """Linear interpolation between the reads at ``floor(d)`` and ``floor(d) + 1``.

    ``d``: float scalar or ``(B,)`` delay in steps, ``0 <= d <= capacity - 2``. Differentiable
    with respect to ``d`` (the derivative is the slope between neighbouring samples).
    """
    d = jnp.asarray(d)
    k0 = jnp.floor(d)
    frac = d - k0
    k0 = k0.astype(jnp.int32)
    return (1 - frac) * read(buf, k0) + frac * read(buf, k0 + 1)


def capacity_for(max_delay_steps: float, *, fractional: bool) -> int:
    """Smallest capacity that serves reads up to ``max_delay_steps`` back."""
    if not math.isfinite(max_delay_steps) or max_delay_steps < 0:
        raise ValueError(f"max delay must be finite and >= 0 steps, got {max_delay_steps!r}")
    return int(math.floor(max_delay_steps + 1e-9)) + (2 if fractional else 1)


def check_capacity(max_delay_steps: float, capacity: int, *, fractional: bool,
                   name: str = "delay") -> None:
    """Raise before tracing when a delay does not fit the buffer, with the numbers in it."""
    if isinstance(capacity, bool) or not isinstance(capacity, (int, np.integer)) or capacity < 1:
        raise ValueError(f"delay_capacity must be a positive int (slots), got {capacity!r}")
    need = capacity_for(max_delay_steps, fractional=fractional)
    if need > capacity:
        raise ValueError(
            f"{name} of {max_delay_steps:g} steps needs a ring buffer of {need} slots "
            f"({'fractional' if fractional else 'integer'} read), but delay_capacity is "
            f"{capacity}"
        )


# --------------------------------------------------------------------------------------
# delay processes


def _concrete_max(x) -> float | None:
    try:
        return float(np.max(np.asarray(x)))
    except (jax.errors.TracerArrayConversionError, jax.errors.ConcretizationTypeError):
        return None


def _check_seconds(name: str, x) -> None:
    m = _concrete_max(x)
    if m is None:
        return
    v = np.asarray(x, dtype=float)
    if not np.all(np.isfinite(v)) or np.any(v < 0):
        bad = v[~(np.isfinite(v) & (v >= 0))].reshape(-1)[0]
        raise ValueError(f"{name} must be finite and >= 0 seconds, got {float(bad):g} s")


def _array(x):
    """NumPy for concrete values, the JAX array otherwise."""
    return jnp.asarray(x) if isinstance(x, jax.core.Tracer) else np.asarray(x, dtype=float)


def _check_bound(seconds, max_seconds) -> None:
    """``max_seconds`` sizes the buffer: finite, >= 0 and not below a concrete delay."""
    if max_seconds is None:
        return
    if isinstance(max_seconds, bool) or not np.isfinite(float(max_seconds)) \
            or float(max_seconds) < 0:
        raise ValueError(f"max_seconds must be finite and >= 0 s, got {max_seconds!r}")
    m = None if callable(seconds) else _concrete_max(seconds)
    if m is not None and m > float(max_seconds):
        raise ValueError(f"the delay reaches {m:g} s, above max_seconds = {max_seconds:g} s "
                         "(the bound that sizes the ring buffer)")


@dataclasses.dataclass(frozen=True)
class Fixed:
    """One delay ``seconds`` [s] for every sample and every step (may be traced for ``grad``,
    then give ``max_seconds``, the static bound that sizes the buffer)."""

    seconds: jax.Array | float
    max_seconds: float | None = None
    random: ClassVar[bool] = False

    def __post_init__(self):
        _check_seconds("seconds", self.seconds)
        _check_bound(self.seconds, self.max_seconds)

    @property
    def batch_shape(self) -> tuple[int, ...]:
        """``()``: one delay shared by every sample."""
        return ()

    def max_delay(self) -> float:
        """``max_seconds``, else the concrete delay [s]; see
        :class:`~jaxsusp.protocols.DelayProcess`."""
        if self.max_seconds is not None:
            return float(self.max_seconds)
        m = _concrete_max(self.seconds)
        if m is None:
            raise ValueError("a traced delay needs max_seconds (static bound, s) to size the buffer")
        return m

    def offsets(self, dt, n_steps, batch_shape, key=None):
        """``(seconds / dt, False)``: time-invariant [steps]; see
        :class:`~jaxsusp.protocols.DelayProcess`."""
        # concrete seconds stay NumPy, so the simulator can check them even inside jit
        return _array(self.seconds) / dt, False


@dataclasses.dataclass(frozen=True)
class PerSample(Fixed):
    """Time-invariant delay per sample: ``seconds`` of shape ``batch_shape`` [s]."""

    @property
    def batch_shape(self) -> tuple[int, ...]:
        """The shape of ``seconds``: one delay per sample."""
        return tuple(jnp.shape(self.seconds))

    def offsets(self, dt, n_steps, batch_shape, key=None):
        """``(seconds / dt`` broadcast to ``batch_shape, False)`` [steps]; see
        :class:`~jaxsusp.protocols.DelayProcess`."""
        s = _array(self.seconds)
        bc = np.broadcast_to if isinstance(s, np.ndarray) else jnp.broadcast_to
        return bc(s / dt, batch_shape), False


@dataclasses.dataclass(frozen=True)
class TimeVarying:
    """A given delay history [s]: array of shape ``(n_steps,)`` (shared by the batch) or
    ``S' + (n_steps,)`` with ``S'`` broadcasting against the batch shape ``S`` (time last, as
    for every signal: batch axes first), or a function ``f(t) -> seconds`` evaluated on the
    step grid (``t`` in s, shape ``(n_steps,)``). ``max_seconds`` sizes the buffer when values
    are not concrete."""

    seconds: jax.Array | Callable | None = None
    max_seconds: float | None = None
    random: ClassVar[bool] = False

    def __post_init__(self):
        if self.seconds is None:
            raise ValueError("TimeVarying needs seconds: an (n_steps,) or batch_shape + "
                             "(n_steps,) array [s], or a function of t [s]")
        if not callable(self.seconds):
            _check_seconds("seconds", self.seconds)
        _check_bound(self.seconds, self.max_seconds)

    def _values(self, dt, n_steps):
        if callable(self.seconds):
            return _array(self.seconds(np.arange(n_steps) * dt))
        return _array(self.seconds)

    @property
    def batch_shape(self) -> tuple[int, ...]:
        """Batch axes ``S'`` of a history ``S' + (n_steps,)``; ``()`` for a function of t."""
        return () if callable(self.seconds) else tuple(jnp.shape(self.seconds))[:-1]

    def max_delay(self) -> float:
        """``max_seconds``, else the history's concrete maximum [s]; see
        :class:`~jaxsusp.protocols.DelayProcess`."""
        if self.max_seconds is not None:
            return float(self.max_seconds)
        if callable(self.seconds):
            raise ValueError("TimeVarying with a function needs max_seconds (s)")
        m = _concrete_max(self.seconds)
        if m is None:
            raise ValueError("a traced delay history needs max_seconds (s)")
        _check_seconds("seconds", self.seconds)
        return m

    def offsets(self, dt, n_steps, batch_shape, key=None):
        """``((n_steps,) + batch_shape`` delays [steps]``, True)``; see
        :class:`~jaxsusp.protocols.DelayProcess`."""
        v = self._values(dt, n_steps)
        if v.ndim == 0 or v.shape[-1] != n_steps:
            raise ValueError(f"the delay history (seconds) has shape {v.shape}; it needs "
                             f"{n_steps} steps on its last axis (batch axes first, time last: "
                             f"S + ({n_steps},)), one per simulation step")
        if v.ndim - 1 > len(batch_shape):
            raise ValueError(f"the delay history (seconds) has batch axes {v.shape[:-1]}, more "
                             f"than the simulation's batch shape {tuple(batch_shape)}")
        _check_seconds("seconds", v)
        _check_bound(v, self.max_delay())
        xp = np if isinstance(v, np.ndarray) else jnp
        # the scan reads time first; batch axes broadcast right-aligned against batch_shape
        v = xp.moveaxis(v, -1, 0)
        v = v.reshape((n_steps,) + (1,) * (1 + len(batch_shape) - v.ndim) + v.shape[1:])
        return xp.broadcast_to(v / dt, (n_steps,) + tuple(batch_shape)), True


def _stochastic_offsets(proc, n_updates: int, batch_shape, key, dt, n_steps):
    """``(n_steps,) + batch_shape`` delays [steps] of a stochastic process.

    ``proc._draws(key, n_updates, shape)`` gives the process's random draws (a tuple of
    ``(n_updates,) + shape`` arrays) from one typed key, ``proc._finish(draws, dt,
    n_steps)`` turns them into delays (one compiled program: :func:`_finish`). One key (shape ``()``) draws the whole batch at once (the numbers depend on
    ``batch_shape``); a key array of shape ``K`` broadcasting to ``batch_shape`` draws each
    distinct key's path with a batch shape of ``()``, so a sample's path depends on its key
    only, and samples that share a key (a broadcast axis) share the path.
    """
    if key is None:
        raise ValueError(f"{type(proc).__name__} needs a jax.random key: key= an int seed, a "
                         "jax.random.key(...) or per-sample keys of the batch shape")
    keys = as_key(key, name="key", batch=True)
    S = tuple(batch_shape)
    if keys.shape == ():
        fast = _compiled_draws(proc, n_updates * math.prod(S), keys[None], (n_updates,) + S)
        return _finish(proc, dt, n_steps,
                       proc._draws(keys, n_updates, S) if fast is None else fast)
    check_key_shape("key", keys.shape, S)
    n, K = math.prod(keys.shape), keys.shape
    shape = (n_updates,) + (1,) * (len(S) - len(K)) + K
    fast = _compiled_draws(proc, n_updates, keys.reshape(-1), shape) if n else None
    if fast is not None:
        return jnp.broadcast_to(_finish(proc, dt, n_steps, fast), (n_steps,) + S)
    if n == 0 or not _hashable(proc):  # a process holding arrays cannot be static: op by op
        draws = jax.vmap(lambda k: proc._draws(k, n_updates, ()))(keys.reshape(-1))
    else:
        # padded to a power of two (repeating the last key): chunks of a sweep and batches
        # of nearby sizes share one compilation; each key's draw is independent of the rest
        size = max(_MIN_KEYS, 1 << (n - 1).bit_length())
        draws = _draws_per_key(proc, n_updates, _pad_keys(keys, size))
    # (prod K, n_updates) -> (n_updates,) + K: the float arithmetic of _finish then runs
    # elementwise as for one key, so a sample's delays equal its lone draw to the last bit
    out = _finish(proc, dt, n_steps, _per_key_layout(draws, n, shape))
    return jnp.broadcast_to(out, out.shape[:1] + S)


def _finish(proc, dt, n_steps, draws):
    """``proc._finish(draws, dt, n_steps)`` compiled once per process, step and horizon (op
    by op, a pass over ``n_steps x B`` values per operation, it took longer than the draws).
    The same compiled elementwise program serves one key and per-sample keys, so a sample's
    delays do not depend on the batch it is drawn in (tests/test_keys.py)."""
    if not _hashable(proc):
        return proc._finish(draws, dt, n_steps)
    return _finish_compiled(proc, float(dt), int(n_steps), draws)


@functools.partial(jax.jit, static_argnums=(0, 1, 2))
def _finish_compiled(proc, dt, n_steps, draws):
    return proc._finish(draws, dt, n_steps)


@functools.partial(jax.jit, static_argnums=(1,))
def _pad_keys(keys, size):
    flat = keys.reshape(-1)
    return jnp.concatenate([flat, jnp.broadcast_to(flat[-1:], (size - flat.shape[0],))])


@functools.partial(jax.jit, static_argnums=(1, 2))
def _per_key_layout(draws, n, shape):
    return tuple(jnp.moveaxis(d[:n], 0, -1).reshape(shape) for d in draws)


_MIN_KEYS = 8


# --------------------------------------------------------------------------------------
# jax.random's numbers from compiled threefry (jaxsusp/_kernels/threefry.cc)
#
# A Bernoulli delay per step and sample draws two streams of n_steps x B numbers; XLA's CPU
# threefry (a rolled loop per element) took longer than the closed loop itself. The kernel
# library computes the same threefry2x32 hash vectorised over keys, and the draws are made
# from its words exactly as jax.random.bernoulli and jax.random.uniform make them. Before the
# first use (per dtype, kernel build and JAX version; the answer is kept in the kernel's cache)
# a sample is compared bit for bit with jax.random; on any difference (a JAX version that
# changed its generator) jax.random draws everything.


@functools.partial(jax.jit, static_argnums=(0, 1, 2, 3, 5))
def _bernoulli_compiled(beta, n, p_dtype, u_dtype, keys, shape):
    """:meth:`BernoulliTwoInterval._draws` ``(bernoulli(kb, beta), uniform(ku))`` of every key
    of ``keys`` ``(N,)`` (``kb, ku = split(key)``), ``n`` each, time-major ``(n, N)``
    reshaped to ``shape`` (in the same program: no copy)."""
    from jaxsusp import fastsim

    data = jax.random.key_data(jax.vmap(jax.random.split)(keys))           # (N, 2, 2)
    # beta as jax.random.bernoulli converts it: to p_dtype
    p = float(np.asarray(beta, p_dtype))
    return (fastsim._threefry_draws(data[:, 0], n, p_dtype, p).reshape(shape),
            fastsim._threefry_draws(data[:, 1], n, u_dtype).reshape(shape))


_AGREES: dict = {}


def _compiled_usable(proc, keys) -> bool:
    """The conditions of the compiled threefry for ``proc``'s draws from ``keys``."""
    if type(proc) is not BernoulliTwoInterval or isinstance(keys, jax.core.Tracer):
        return False
    # (a JAX without the flag: its counter scheme is unknown here, so jax.random draws)
    if not (getattr(jax.config, "jax_threefry_partitionable", False)
            and jax.default_backend() == "cpu"
            and "threefry2x32" in str(jax.random.key_impl(keys))):
        return False
    from jaxsusp import fastsim

    return fastsim.available()


def _generated(proc, keys, batch_shape):
    """The input delay as the kernel generates it while it runs (``fastsim._Generated``: no
    ``(n_steps, B)`` arrays), or ``None`` (then the offsets are drawn as arrays): only a
    :class:`BernoulliTwoInterval` with one key per sample (``keys`` of shape ``batch_shape``),
    whole steps rounded to nearest, 64-bit floats, and where the kernel's offsets were found
    equal to this module's (checked once per machine, kernel build and JAX version)."""
    from jaxsusp import fastsim

    if not _compiled_usable(proc, keys) or tuple(keys.shape) != tuple(batch_shape) \
            or not batch_shape or jnp.zeros((), float).dtype != jnp.float64:
        return None
    if "generated" not in _AGREES:
        _AGREES["generated"] = fastsim._remembered("bernoulli offsets generated",
                                                   _generated_agree)
    return _generator(proc, keys.reshape(-1)) if _AGREES["generated"] else None


def _generator(proc, keys):
    """``fastsim._Generated`` of ``proc`` for per-sample keys ``(B,)``: each key split as
    :meth:`BernoulliTwoInterval._draws` splits it, as ``(B, 4)`` uint32 words."""
    from jaxsusp import fastsim

    return fastsim._Generated(_split_words(keys), proc.beta, proc.phi_l, proc.phi_u,
                              int(proc.update_every))


@jax.jit
def _split_words(keys):
    return jax.random.key_data(jax.vmap(jax.random.split)(keys)).reshape(-1, 4)


def _generated_agree() -> bool:
    """Whether the kernel's generated Bernoulli offsets equal :meth:`BernoulliTwoInterval.
    offsets` rounded to whole steps, on a sample (update every step and every third step,
    two steps sizes)."""
    from jaxsusp import fastsim
    from jaxsusp.simulate import _whole_steps

    keys = jax.random.split(jax.random.key(20261223), 11)
    for proc, dt in ((BernoulliTwoInterval(0.37, 0.004, 0.023), 1e-3),
                     (BernoulliTwoInterval(0.8, 0.035, 0.095, 3), 5e-4)):
        want = np.asarray(_whole_steps(proc.offsets(dt, 97, (11,), keys)[0]))
        got = fastsim._generated_offsets(_generator(proc, keys), 97, dt)
        if not np.array_equal(np.asarray(got), want):
            return False
    return True


def _compiled_draws(proc, n, keys, shape):
    """``proc._draws`` of every key in ``keys`` ``(N,)`` (``n`` draws each, time-major
    ``(n, N)``, reshaped to ``shape``) through the compiled threefry, or ``None`` where it
    does not apply (then ``jax.random`` draws them: a process other than
    :class:`BernoulliTwoInterval`, traced keys, another PRNG implementation or counter
    scheme, no kernel, a non-CPU backend, draws that differed from ``jax.random``'s)."""
    if not _compiled_usable(proc, keys):
        return None
    from jaxsusp import fastsim

    p_dt, u_dt = jnp.asarray(proc.beta).dtype, jnp.zeros((), float).dtype
    tag = (p_dt, u_dt, bool(jax.config.jax_enable_x64))
    if tag not in _AGREES:  # once per machine, kernel build and JAX version (0.7 s)
        _AGREES[tag] = fastsim._remembered(f"threefry bernoulli {tag}",
                                           lambda: _compiled_agree(p_dt, u_dt))
    if not _AGREES[tag]:
        return None
    return _bernoulli_compiled(proc.beta, int(n), p_dt, u_dt, keys, tuple(shape))


def _compiled_agree(p_dt, u_dt, beta=0.37) -> bool:
    """Whether the compiled draws equal jax.random's, bit for bit, on a sample (three keys, a
    length that is not a multiple of the vector width). Kept to a few small programs: it runs
    in the first call on a new machine (tests/test_keys.py compares large draws, and one
    key's draws over a batch)."""
    ref = BernoulliTwoInterval(beta, 0.0, 1.0)
    keys = jax.random.split(jax.random.key(20261222), 3)
    got = [np.asarray(g) for g in _bernoulli_compiled(beta, 37, p_dt, u_dt, keys, (37, 3))]
    return all(np.array_equal(g[:, i], np.asarray(w))
               for i, k in enumerate(keys) for g, w in zip(got, ref._draws(k, 37, ())))


def _hashable(obj) -> bool:
    try:
        hash(obj)
    except TypeError:
        return False
    return True


@functools.partial(jax.jit, static_argnums=(0, 1))
def _draws_per_key(proc, n_updates, keys):
    # one compilation per process and number of keys. The draws are booleans, uniforms made
    # from bits by exact operations, and argmax indices: compiled together they equal the
    # op-by-op draws of one key (tests/test_keys.py compares them to the last bit), while
    # the floating-point arithmetic that fusion could round differently stays in finish()
    return jax.vmap(lambda k: proc._draws(k, n_updates, ()))(keys)


@dataclasses.dataclass(frozen=True)
class BernoulliTwoInterval:
    """Seed 001's network delay: at each control update (every ``update_every`` steps) draw
    ``beta_k ~ Bernoulli(beta)``; the delay is uniform in ``[0, phi_l]`` if ``beta_k = 1``,
    else uniform in ``(phi_l, phi_u]``; it is held until the next update. Seconds."""

    beta: float
    phi_l: float
    phi_u: float
    update_every: int = 1
    random: ClassVar[bool] = True

    def __post_init__(self):
        if not 0.0 <= float(self.beta) <= 1.0:
            raise ValueError(f"beta must be in [0, 1], got {self.beta!r}")
        # Python floats: a float32 beta compared equal to its float64 neighbour, so the two
        # processes shared one compiled draw (of the dtype of the first)
        for f in ("beta", "phi_l", "phi_u"):
            object.__setattr__(self, f, float(getattr(self, f)))
        if not 0.0 <= float(self.phi_l) <= float(self.phi_u) or not math.isfinite(self.phi_u):
            raise ValueError(f"need 0 <= phi_l <= phi_u < inf seconds, got phi_l={self.phi_l!r}, "
                             f"phi_u={self.phi_u!r}")
        if int(self.update_every) < 1:
            raise ValueError(f"update_every must be >= 1 step, got {self.update_every!r}")

    @property
    def batch_shape(self) -> tuple[int, ...]:
        """``()``: one process for every sample (each sample draws its own path)."""
        return ()

    def max_delay(self) -> float:
        """``phi_u`` [s], the upper end of the upper interval."""
        return float(self.phi_u)

    def _draws(self, key, n_updates, batch_shape):
        kb, ku = jax.random.split(key)
        shape = (n_updates,) + tuple(batch_shape)
        return jax.random.bernoulli(kb, self.beta, shape), jax.random.uniform(ku, shape)

    def _seconds(self, low_interval, r):
        lo = jnp.where(low_interval, 0.0, self.phi_l)
        hi = jnp.where(low_interval, self.phi_l, self.phi_u)
        # (phi_l, phi_u] for the upper interval: 1 - r lies in (0, 1]
        frac = jnp.where(low_interval, r, 1.0 - r)
        return lo + frac * (hi - lo)

    def sample(self, key, n_updates, batch_shape):
        """``(n_updates,) + batch_shape`` delays [s] and the indicator ``beta_k`` (bool), from
        one ``key`` (an int seed, a typed key or legacy key data: the same seed in any form
        gives the same draws)."""
        low_interval, r = self._draws(as_key(key, name="key"), n_updates, batch_shape)
        return self._seconds(low_interval, r), low_interval

    def offsets(self, dt, n_steps, batch_shape, key=None):
        """``((n_steps,) + batch_shape delays [steps], True)`` (time-varying).

        ``key``: one key (int seed, typed key or legacy key data) for the whole batch, or
        per-sample keys whose shape broadcasts to ``batch_shape`` (each sample's path then
        depends on its own key only). ``ValueError`` without a key, or for a key array of
        another shape.
        """
        n_upd = -(-n_steps // self.update_every)
        return _stochastic_offsets(self, n_upd, batch_shape, key, dt, n_steps), True

    def _finish(self, draws, dt, n_steps):
        return jnp.repeat(self._seconds(*draws), self.update_every, axis=0)[:n_steps] / dt


@dataclasses.dataclass(frozen=True)
class MarkovChain:
    """Finite Markov chain over delay values ``values`` [s] (shape ``(s,)``) with row-stochastic
    transition matrix ``transition`` ``(s, s)``, initial distribution ``initial`` ``(s,)``
    (uniform if ``None``), one transition per control update (``update_every`` steps)."""

    values: tuple[float, ...]
    transition: tuple[tuple[float, ...], ...]
    initial: tuple[float, ...] | None = None
    update_every: int = 1
    random: ClassVar[bool] = True

    def __post_init__(self):
        v = np.asarray(self.values, float)
        P = np.asarray(self.transition, float)
        if v.ndim != 1 or np.any(v < 0) or not np.all(np.isfinite(v)):
            raise ValueError(f"values must be a 1-D list of delays >= 0 s, got {self.values!r}")
        if P.shape != (v.size, v.size) or np.any(P < 0) or not np.allclose(P.sum(1), 1):
            raise ValueError(f"transition must be a row-stochastic {v.size}x{v.size} matrix")
        if self.initial is not None:
            p0 = np.asarray(self.initial, float)
            if p0.shape != v.shape or np.any(p0 < 0) or not np.isclose(p0.sum(), 1):
                raise ValueError("initial must be a probability vector over the values")

    @property
    def batch_shape(self) -> tuple[int, ...]:
        """``()``: one chain for every sample (each sample draws its own path)."""
        return ()

    def max_delay(self) -> float:
        """The largest delay value [s]."""
        return float(max(self.values))

    def sample_states(self, key, n_updates, batch_shape):
        """Chain states (indices), ``(n_updates,) + batch_shape`` int32, from one ``key`` (an
        int seed, a typed key or legacy key data: the same seed in any form gives the same
        draws)."""
        return self._draws(as_key(key, name="key"), n_updates, batch_shape)[0]

    def _draws(self, key, n_updates, batch_shape):
        logP = jnp.log(jnp.asarray(self.transition))
        s = len(self.values)
        p0 = jnp.full((s,), 1.0 / s) if self.initial is None else jnp.asarray(self.initial)
        k0, kr = jax.random.split(key)
        i0 = jax.random.categorical(k0, jnp.log(p0), shape=tuple(batch_shape))

        def step(i, k):
            j = jax.random.categorical(k, logP[i])
            return j, j

        _, path = jax.lax.scan(step, i0, jax.random.split(kr, n_updates - 1))
        return (jnp.concatenate([i0[None], path], axis=0).astype(jnp.int32),)

    def offsets(self, dt, n_steps, batch_shape, key=None):
        """``((n_steps,) + batch_shape delays [steps], True)``; ``key`` as in
        :meth:`BernoulliTwoInterval.offsets` (one key, or per-sample keys)."""
        n_upd = -(-n_steps // self.update_every)
        return _stochastic_offsets(self, n_upd, batch_shape, key, dt, n_steps), True

    def _finish(self, draws, dt, n_steps):
        sec = jnp.asarray(self.values)[draws[0]]
        return jnp.repeat(sec, self.update_every, axis=0)[:n_steps] / dt


BUILT_IN = (Fixed, PerSample, TimeVarying, BernoulliTwoInterval, MarkovChain)
"""The delay processes of this module; a user's own class needs only to satisfy
:class:`~jaxsusp.protocols.DelayProcess` (``DelayProcess`` is re-exported here)."""


def as_process(delay, *, name: str = "delay") -> DelayProcess | None:
    """``None`` -> no delay; a number [s] (Python, NumPy or JAX scalar) -> :class:`Fixed`;
    an array of shape ``batch_shape`` [s] -> :class:`PerSample`; a process (any object
    satisfying :class:`~jaxsusp.protocols.DelayProcess`, built in or not) is returned
    unchanged. Anything else (a bool, a string, a complex number) raises ``TypeError``
    naming ``name``; an object with ``offsets`` and ``max_delay`` that lacks the rest of the
    protocol raises ``TypeError`` naming what it lacks."""
    if delay is None:
        return None
    if isinstance(delay, DelayProcess):
        return delay
    if hasattr(delay, "offsets") and hasattr(delay, "max_delay"):
        missing = [a for a in ("batch_shape", "random") if not hasattr(delay, a)]
        raise TypeError(f"{name} = {type(delay).__name__}(...) looks like a delay process but "
                        f"lacks {', '.join(missing)} (see jaxsusp.protocols.DelayProcess)")
    if isinstance(delay, (bool, np.bool_, str, bytes)):
        raise TypeError(f"{name} must be seconds (a number or an array) or a delay process, "
                        f"got {delay!r}")
    try:
        arr = jnp.asarray(delay)
    except TypeError:
        raise TypeError(f"{name} must be seconds (a number or an array) or a delay process, "
                        f"got {type(delay).__name__}") from None
    if not (jnp.issubdtype(arr.dtype, jnp.floating) or jnp.issubdtype(arr.dtype, jnp.integer)):
        raise TypeError(f"{name} must be real seconds, got dtype {arr.dtype}")
    _check_seconds(name, delay)
    if arr.ndim == 0:
        return Fixed(delay)
    return PerSample(delay)
