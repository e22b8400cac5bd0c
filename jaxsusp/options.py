"""Configuration objects of :func:`jaxsusp.simulate.simulate`: what to save, how the delays
are read, how the loop is executed.

Each is a small frozen (hashable) dataclass that checks itself when built, with errors that
name the parameter and its allowed range::

    simulate(plant, ctrl, w, dt=1e-3,
             delays=Delays(input=0.01, rounding="nearest"),
             save=Save(every=10),
             execution=Execution(dtype=jnp.float32, block_size=256))

is the same run as the keyword flags ``input_delay=0.01, delay_rounding="nearest",
save_every=10, dtype=jnp.float32, block_size=256`` (the flags build these objects). Giving
an object and one of its flags at once raises ``TypeError`` naming both.
"""
from __future__ import annotations

import dataclasses
from typing import Any

import jax.numpy as jnp
import numpy as np

__all__ = ["Save", "Execution", "Delays", "from_flags"]

_ROUNDINGS = ("exact", "nearest")
_ENGINES = ("auto", "kernel", "scan")


def _int(label: str, v, *, lo: int) -> int:
    if isinstance(v, (bool, np.bool_)) or not isinstance(v, (int, np.integer)) or v < lo:
        raise ValueError(f"{label} must be an int >= {lo}, got {v!r}")
    return int(v)


def _bool(label: str, v) -> bool:
    if not isinstance(v, (bool, np.bool_)):
        raise TypeError(f"{label} must be True or False, got {v!r}")
    return bool(v)


@dataclasses.dataclass(frozen=True)
class Save:
    """What :func:`~jaxsusp.simulate.simulate` keeps beside the online metrics.

    ``every``: keep every ``every``-th sample of ``z`` and ``u`` (int >= 0, a divisor of
    ``n_steps``; 0 keeps metrics only: memory ``O(B)``, not ``O(B n_steps)``). ``states``:
    also keep ``x`` (bool). Flags: ``save_every``, ``save_states``.
    """

    every: int = 0
    states: bool = False

    def __post_init__(self):
        object.__setattr__(self, "every", _int("Save.every (save_every=)", self.every, lo=0))
        object.__setattr__(self, "states", _bool("Save.states (save_states=)", self.states))


@dataclasses.dataclass(frozen=True)
class Execution:
    """How the loop runs; none of it changes the results beyond rounding (``dtype``).

    ``dtype``: ``float32`` (speed) or ``float64``; ``None``: JAX's default float.
    ``unroll``: ``lax.scan`` unroll factor (int >= 1). ``remat``: checkpoint the scan in
    chunks (of ``Save.every`` steps, or about ``sqrt(n_steps)``) so reverse-mode gradients
    need memory ``O(sqrt(n_steps) B)`` (bool). ``block_size``: run the batch in blocks of
    this many samples one after the other (int >= 1, or ``None``: one block); the blocks
    split exactly the declared per-sample operands (:mod:`jaxsusp.protocols`). ``unroll``,
    ``remat`` and ``block_size`` tune the ``lax.scan`` path only. ``engine``: ``"auto"``
    (default: the compiled kernel of :mod:`jaxsusp.fastsim` where the loop fits it, else
    ``lax.scan``), ``"kernel"`` (the kernel, or ``ValueError`` saying why the loop does not
    fit) or ``"scan"`` (always ``lax.scan``). ``threads``: CPU threads of the kernel (int >=
    1; ``None``: all). Flags: ``dtype``, ``unroll``, ``remat``, ``block_size``; ``engine``
    and ``threads`` are set here only.
    """

    dtype: Any = None
    unroll: int = 1
    remat: bool = False
    block_size: int | None = None
    engine: str = "auto"
    threads: int | None = None

    def __post_init__(self):
        if self.dtype is not None:
            dt = jnp.dtype(self.dtype)
            if dt not in (jnp.dtype("float32"), jnp.dtype("float64")):
                raise ValueError(f"dtype must be float32 or float64 (Execution.dtype), got {dt}")
            object.__setattr__(self, "dtype", dt)
        object.__setattr__(self, "unroll", _int("Execution.unroll (unroll=)", self.unroll, lo=1))
        object.__setattr__(self, "remat", _bool("Execution.remat (remat=)", self.remat))
        if self.block_size is not None:
            object.__setattr__(self, "block_size", _int("Execution.block_size (block_size=)",
                                                        self.block_size, lo=1))
        if self.engine not in _ENGINES:
            raise ValueError(f"Execution.engine must be one of {_ENGINES}, got {self.engine!r}")
        if self.threads is not None:
            object.__setattr__(self, "threads", _int("Execution.threads", self.threads, lo=1))

    def resolved_dtype(self):
        """The computation dtype: ``dtype``, or JAX's default float (float64 under x64)."""
        return jnp.dtype(self.dtype or jnp.result_type(float))


@dataclasses.dataclass(frozen=True, eq=False)
class Delays:
    """The loop's delays and how they are read.

    ``input``, ``state``: ``None``, seconds (a float, or an array ``S`` per sample) or a
    delay process (:class:`jaxsusp.protocols.DelayProcess`); ``fractional``: interpolate
    between buffer slots (differentiable in the delay) instead of reading whole steps
    (bool); ``rounding``: ``"exact"`` (a delay must be a whole number of steps) or
    ``"nearest"``; ``capacity``: ring-buffer slots (int >= 1; ``None`` or 0: the smallest
    that fits). Flags: ``input_delay``, ``state_delay``, ``fractional_delay``,
    ``delay_rounding``, ``delay_capacity``. The delays themselves are checked by
    ``simulate``, which knows the step and the horizon.

    Compared by identity (its delays may be arrays).
    """

    input: Any = None
    state: Any = None
    fractional: bool = False
    rounding: str = "exact"
    capacity: int | None = None

    def __post_init__(self):
        object.__setattr__(self, "fractional",
                           _bool("Delays.fractional (fractional_delay=)", self.fractional))
        if self.rounding not in _ROUNDINGS:
            raise ValueError(f"delay_rounding (Delays.rounding) must be 'exact' or 'nearest', "
                             f"got {self.rounding!r}")
        if self.capacity is not None and (
                isinstance(self.capacity, (bool, np.bool_))
                or not isinstance(self.capacity, (int, np.integer)) or self.capacity < 0):
            raise ValueError(f"delay_capacity (Delays.capacity) must be a positive int (slots) "
                             f"or None, got {self.capacity!r}")


def from_flags(obj, cls, flags: dict[str, tuple[str, Any]]):
    """``obj`` if given, else ``cls`` built from the flags that were given.

    ``flags``: ``{flag name: (field name, value)}``, a value of ``None`` meaning "not
    given" (the field keeps its default). Raises ``TypeError`` naming the object and the
    flags when both are given, ``TypeError`` when ``obj`` is not a ``cls``.
    """
    given = {name: fv for name, fv in flags.items() if fv[1] is not None}
    if obj is None:
        return cls(**{field: v for field, v in given.values()})
    if not isinstance(obj, cls):
        raise TypeError(f"{cls.__name__.lower()}= must be a jaxsusp.options.{cls.__name__}, "
                        f"got {type(obj).__name__}")
    if given:
        raise TypeError(f"give either {cls.__name__.lower()}={cls.__name__}(...) or the flags "
                        f"{', '.join(n + '=' for n in given)}, not both")
    return obj
