"""Shared boundary checks for concrete (non-traced) inputs.

One implementation so that every module words its errors the same way: the parameter's
name, the offending value, its unit and the allowed range. Traced values pass unchecked
(inside ``jit`` / ``vmap`` / ``grad`` nothing concrete is there to check), which keeps the
callers transformable.
"""
from __future__ import annotations

import math

import jax
import numpy as np

__all__ = ["is_concrete", "check_range", "check_step", "fmt_value", "range_text"]


def is_concrete(x) -> bool:
    """``False`` for a JAX tracer (a value only known inside a transformation)."""
    return not isinstance(x, jax.core.Tracer)


def _num(x) -> str:
    return f"{x:g}" if isinstance(x, float) else str(x)


def range_text(lo=None, hi=None, *, lo_open=True, hi_open=False, unit="") -> str:
    """``(0, 1e+06] kg``-style description of an interval."""
    left = "(-inf" if lo is None else ("(" if lo_open else "[") + _num(float(lo))
    right = "inf)" if hi is None else _num(float(hi)) + (")" if hi_open else "]")
    return f"{left}, {right}" + (f" {unit}" if unit else "")


def fmt_value(v: np.ndarray, bad: np.ndarray) -> str:
    """The offending value (the first bad element of a larger array, with its index)."""
    if v.ndim == 0:
        return _num(float(v))
    if v.size <= 6:
        return repr(v.tolist())
    i = np.unravel_index(int(np.argmax(bad)), v.shape)
    return f"{float(v[i]):g} at index {tuple(int(j) for j in i)} of an array of shape {v.shape}"


def _as_float_array(name: str, value, unit: str) -> np.ndarray:
    if unit == "-":
        unit = "dimensionless units"
    if isinstance(value, (bool, np.bool_)) or getattr(value, "dtype", None) == np.bool_:
        # True would silently become 1.0 kg / 1.0 s
        raise TypeError(f"{name} must be a number in {unit or 'SI units'}, not a bool "
                        f"(got {value!r})")
    try:
        v = np.asarray(value, dtype=float)
    except (TypeError, ValueError):
        raise TypeError(f"{name} must be a real number (or array) in {unit or 'SI units'}, "
                        f"got {type(value).__name__} {value!r}") from None
    if np.asarray(value).dtype == np.bool_:
        raise TypeError(f"{name} must be a number in {unit or 'SI units'}, not a bool array")
    return v


def check_range(name: str, value, *, lo=None, hi=None, lo_open=True, hi_open=False,
                unit: str = "", allow_inf: bool = False, optional: bool = False,
                why: str = "") -> None:
    """Raise if a concrete ``value`` (scalar or array) is not a number inside the interval.

    ``TypeError`` for a bool or a non-numeric value; ``ValueError`` for NaN, for inf (unless
    ``allow_inf``: then ``+inf`` may equal an open upper end) and for any element outside
    ``lo..hi`` (``lo_open``/``hi_open`` select strict ends; ``None`` is unbounded).
    ``optional``: ``None`` passes. Tracers pass. ``why`` is appended to the message.
    """
    if value is None and optional:
        return
    if not is_concrete(value):
        return
    v = _as_float_array(name, value, unit)
    if unit == "-":
        rng = range_text(lo, hi, lo_open=lo_open, hi_open=hi_open) + " (dimensionless)"
        u = ""
    else:
        rng = range_text(lo, hi, lo_open=lo_open, hi_open=hi_open, unit=unit)
        u = f" {unit}" if unit else ""
    tail = f"; {why}" if why else ""
    nan = np.isnan(v)
    if np.any(nan):
        raise ValueError(f"{name} = {fmt_value(v, nan)}{u} is NaN: {name} must be finite, "
                         f"in {rng}{tail}")
    bad = np.isinf(v) & ~(allow_inf & (v > 0))
    if np.any(bad):
        raise ValueError(f"{name} = {fmt_value(v, bad)}{u} is not finite: {name} must be "
                         f"finite, in {rng}{tail}")
    fin = np.isfinite(v)
    if lo is not None:
        bad = (v <= lo) if lo_open else (v < lo)
        if np.any(bad):
            op = ">" if lo_open else ">="
            raise ValueError(f"{name} = {fmt_value(v, bad)}{u} is out of range: {name} must be "
                             f"{op} {_num(float(lo))}, in {rng}{tail}")
    if hi is not None:
        bad = fin & ((v >= hi) if hi_open else (v > hi))
        if np.any(bad):
            op = "<" if hi_open else "<="
            raise ValueError(f"{name} = {fmt_value(v, bad)}{u} is out of range: {name} must be "
                             f"{op} {_num(float(hi))}, in {rng}{tail}")


def check_step(name: str, dt, *, hi=None, unit: str = "s") -> float:
    """A concrete positive finite scalar time step as a Python float.

    numpy and 0-d JAX scalars are accepted (``np.float32(1e-3)``); bools, arrays of more
    than one element and tracers are refused: a step sizes the time grid, so it must be
    known before tracing.
    """
    if not is_concrete(dt):
        raise TypeError(f"{name} must be a concrete number of {unit} (it fixes the time grid), "
                        "not a traced value: pass it as a static argument")
    check_range(name, dt, lo=0.0, hi=hi, unit=unit)
    if np.ndim(dt) != 0:
        raise ValueError(f"{name} must be a scalar in {unit}, got an array of shape "
                         f"{np.shape(dt)}")
    out = float(dt)
    if not math.isfinite(out) or out <= 0:  # float32 -> float64 cannot fail, but be sure
        raise ValueError(f"{name} = {out:g} {unit} must be positive and finite")
    return out
