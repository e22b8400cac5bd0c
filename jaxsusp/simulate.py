"""One ``jax.lax.scan`` simulator for sampled-data loops with delays, saturation and faults.

Per step ``k`` (time ``t_k = k dt``):

1. the controller measures ``y = x_k`` and commands ``u_cmd_k``;
2. the command enters the input-delay ring buffer; the actuator reads ``u_cmd_{k - d_k}``
   (zero before ``t = 0``), optionally with a fractional (interpolated) read;
3. the actuator saturates and scales it (:class:`~jaxsusp.controllers.Actuator`): ``u_k``;
4. outputs ``z_k = C_z x_k + D_zu u_k + D_zw w_k`` feed the online metrics;
5. the plant steps, exactly (zero-order hold of ``u_k``, ``w_k``; optionally first-order hold
   of ``w``; a state delay reads ``x_{k - d}`` from a second ring buffer, history ``x_0``).

Batch: the leading axes ``S`` of the plant's matrices (each sample its own masses,
stiffnesses, ...), of per-sample controller parameters, of ``x0``, of a per-sample ``w`` and
of per-sample delays. Internally every signal is laid out batch-last ``(.., B)``.

Divergence and stability: a sample whose state leaves ``|x_i| <= divergence_bound`` or
becomes non-finite is flagged ``diverged``, frozen, and stops contributing to the metrics.
Beside it, ``unstable`` is decided for every sample (:mod:`jaxsusp.stability`): from the
spectral radius of the sampled loop where it is linear, else by a growth-rate test on the
trajectory, so a slowly growing loop that never reaches the bound is caught.
:func:`jaxsusp.metrics.summary` reports an unstable sample as ``inf``, never as a finite RMS.
"""
from __future__ import annotations

import dataclasses
import functools
import math
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np

from jaxsusp import delays as _delays
from jaxsusp._checks import as_key, check_key_shape, check_range, check_signal, check_step
from jaxsusp import stability as _stability
from jaxsusp.controllers import Actuator
from jaxsusp.discretize import DiscretePlant, discretize
from jaxsusp.options import Delays, Execution, Save, from_flags
from jaxsusp.plants import LinearPlant
from jaxsusp.protocols import NONLINEAR_PLANT_MEMBERS, Controller, LinearController
from jaxsusp.pytree import batch_last, event_ndim, per_sample_leaves

__all__ = ["simulate", "SimResult", "bounded_outputs", "Save", "Execution", "Delays"]


@dataclasses.dataclass(frozen=True)
class SimResult:
    """Online metrics (always) and decimated trajectories (when ``save_every > 0``).

    Arrays (batch axes ``S`` leading): ``sum_sq`` ``S + (p,)`` sum over live steps of
    ``z^2``; ``peak`` ``S + (p,)`` max ``|z|``; ``n_violations`` ``S + (p,)`` steps with
    ``|z| > bound``; ``bounds`` ``S + (p,)``; ``diverged`` ``S`` bool (the trajectory left
    the divergence bound or became non-finite); ``diverged_at`` ``S`` first bad step
    (``n_steps`` if none); ``unstable`` ``S`` bool (diverged, or the loop was decided
    unstable by ``stability_test``: see :mod:`jaxsusp.stability`); ``spectral_radius`` ``S``
    of the sampled loop (NaN where it was not computed); ``t`` ``(T,)`` [s]; ``z``
    ``S + (T, p)``; ``x`` ``S + (T, n)``; ``u`` ``S + (T, m)`` (applied input). Static:
    ``n_steps``, ``dt`` [s], ``output_names``, ``bounded`` (which outputs have a finite
    bound; ``None`` if unknown), ``stability_test`` (``"spectral"``, ``"growth"`` or
    ``"trajectory"``).
    """

    sum_sq: jax.Array
    peak: jax.Array
    n_violations: jax.Array
    bounds: jax.Array
    diverged: jax.Array
    diverged_at: jax.Array
    unstable: jax.Array | None = None
    spectral_radius: jax.Array | None = None
    t: jax.Array | None = None
    z: jax.Array | None = None
    x: jax.Array | None = None
    u: jax.Array | None = None
    n_steps: int = 0
    dt: float = 0.0
    output_names: tuple[str, ...] = ()
    bounded: tuple[bool, ...] | None = None
    stability_test: str = "trajectory"


jax.tree_util.register_dataclass(
    SimResult,
    data_fields=["sum_sq", "peak", "n_violations", "bounds", "diverged", "diverged_at",
                 "unstable", "spectral_radius", "t", "z", "x", "u"],
    meta_fields=["n_steps", "dt", "output_names", "bounded", "stability_test"],
)


def _plant_batch_shape(plant) -> tuple[int, ...]:
    if isinstance(plant, DiscretePlant):
        return tuple(plant.Phi.shape[:-2])
    return tuple(getattr(plant, "batch_shape", ()))


def _to_batch_last(a, batch_shape, event_ndim):
    """``S + event`` (or ``event``) -> ``event + (B,)`` (or ``event + (1,)``)."""
    a = jnp.asarray(a)
    B = math.prod(batch_shape)
    if a.ndim == event_ndim:
        return a[..., None]
    ev = a.shape[a.ndim - event_ndim:]
    a = jnp.broadcast_to(a, tuple(batch_shape) + ev).reshape((B,) + ev)
    return jnp.moveaxis(a, 0, -1)


def _from_batch_last(a, batch_shape, lead=0):
    """``lead axes + event + (B,)`` -> ``S + lead axes + event``."""
    a = jnp.moveaxis(a, -1, 0)
    return a.reshape(tuple(batch_shape) + a.shape[1:])


def _delay_setup(delay, dt, n_steps, batch_shape, key, fractional, rounding, capacity, name,
                 generate=False):
    """Offsets in steps (scalar, ``(B,)`` or ``(n_steps, B)``) and a static buffer size.

    With ``generate`` (the loop runs through the kernel), a delay the kernel can generate as it
    runs (:func:`jaxsusp.delays._generated`) comes back as that generator instead of an
    ``(n_steps, B)`` array: the same offsets, memory O(B).

    Refuses, before tracing, a delay at or beyond the horizon (the loop would never see a
    command: silently passive), one that is not a whole number of steps when neither
    rounding nor fractional reads were asked for, and one larger than the buffer.
    """
    proc = _delays.as_process(delay, name=name)
    if proc is None:
        return None, False, 0
    max_s = proc.max_delay()
    horizon = n_steps * dt
    if max_s >= horizon:
        raise ValueError(
            f"{name} = {max_s:g} s reaches the horizon of {horizon:g} s ({n_steps} steps of "
            f"{dt:g} s): the loop would never see a command; the delay must be below the "
            "horizon")
    max_steps = max_s / dt
    if not fractional:
        max_steps = float(np.round(max_steps))
    cap = capacity or _delays.capacity_for(max_steps, fractional=fractional)
    _delays.check_capacity(max_steps, cap, fractional=fractional, name=name)
    if proc.random and key is None:
        raise ValueError(f"{type(proc).__name__} needs a jax.random key: key= an int seed, a "
                         "jax.random.key(...) or per-sample keys of the batch shape")
    if generate and type(proc) is _delays.BernoulliTwoInterval and not fractional \
            and rounding == "nearest":
        gen = _delays._generated(proc, as_key(key, name="key", batch=True), batch_shape)
        if gen is not None:
            return gen, True, cap
    off, varying = proc.offsets(dt, n_steps, batch_shape, key if proc.random else None)
    if not fractional and rounding == "exact":
        _check_whole_steps(off, dt, name)
    off = jnp.asarray(off)
    if not fractional:
        off = _whole_steps(off)
    B = math.prod(batch_shape)
    if varying:
        off = jnp.broadcast_to(off, (n_steps,) + tuple(batch_shape)).reshape(n_steps, B)
    elif off.ndim > 0:
        off = jnp.broadcast_to(off, tuple(batch_shape)).reshape(B)
    return off, varying, cap


@functools.partial(jax.jit, static_argnums=(5, 6, 7, 8))
def _layout(plant, controller, actuator, x0, w, S, dtype, n, kernel=False):
    """The operands in the loop's batch-last layout, floats cast to ``dtype``: ``plant_b``,
    ``ctrl_b``, ``act_b`` (their per-sample fields ``event + (B,)``), ``x_init`` ``(n, B)``,
    ``w_b`` ``(n_steps, q, B or 1)`` (``None`` for the kernel, which reads ``w`` as given),
    ``bounds_b`` ``(p, B)``. One compiled program per
    configuration and shapes: op by op, a new batch size compiled some fifty small programs
    (seconds of a first call)."""
    B = math.prod(S)
    cast = lambda tree: jax.tree_util.tree_map(  # noqa: E731
        lambda a: a.astype(dtype) if hasattr(a, "dtype") and jnp.issubdtype(a.dtype, jnp.floating)
        else a, tree)
    plant_b = cast(batch_last(plant, S))
    ctrl_b = cast(batch_last(controller, S))
    act_b = cast(batch_last(actuator, S)) if actuator is not None else None
    x_init = jnp.zeros((n, B), dtype) if x0 is None else jnp.broadcast_to(
        _to_batch_last(jnp.asarray(x0, dtype), S, 1), (n, B))
    w_b = None if kernel else (_to_batch_last(w, S, 2).astype(dtype) if w.ndim > 2
                               else w.astype(dtype)[..., None])
    bounds = jnp.asarray(plant_b.bounds)
    bounds_b = jnp.broadcast_to(bounds if bounds.ndim > 1 else bounds[:, None],
                                (bounds.shape[0], B)).astype(dtype)
    return plant_b, ctrl_b, act_b, x_init, w_b, bounds_b


@jax.jit
def _whole_steps(off):
    # one compiled pass: op by op, a sweep's (n_steps, B) offsets took two passes of memory
    return jnp.round(off).astype(jnp.int32)


def _delay_keys(key):
    """``(input-delay key, state-delay key)``: two independent streams of ``key``.

    One key (shape ``()``) is split once. Per-sample keys (shape ``K``) are split sample by
    sample, so sample ``i`` draws from ``split(key[i])`` exactly as a run of that sample alone
    with ``key=key[i]``, whatever batch or chunk it is part of.
    """
    if key is None:
        return None, None
    if key.shape == ():
        return tuple(jax.random.split(key))
    return _split_per_sample(key)


@jax.jit
def _split_per_sample(key):
    pairs = jax.vmap(jax.random.split)(key.reshape(-1))             # (prod K, 2)
    return pairs[:, 0].reshape(key.shape), pairs[:, 1].reshape(key.shape)


def _check_whole_steps(off, dt, name):
    if isinstance(off, jax.core.Tracer):
        raise ValueError(
            f"{name} is traced, so it cannot be checked to be a whole number of steps of "
            f"dt = {dt:g} s: pass fractional_delay=True (interpolated, differentiable) or "
            "delay_rounding='nearest'")
    o = np.asarray(off, dtype=float)
    frac = np.abs(o - np.round(o))
    if frac.size and np.max(frac) > 1e-6:
        i = int(np.argmax(frac))
        raise ValueError(
            f"{name} = {o.reshape(-1)[i] * dt:.6g} s is {o.reshape(-1)[i]:.6g} steps of dt = "
            f"{dt:g} s, not a whole number: pass delay_rounding='nearest' to round it, or "
            "fractional_delay=True to interpolate between steps")


def _remat_chunk(n_steps: int) -> int:
    """Largest divisor of ``n_steps`` not above ``sqrt(n_steps)`` (1 for a prime horizon)."""
    return next(d for d in range(math.isqrt(n_steps), 0, -1) if n_steps % d == 0)


def _read(buf, off, fractional):
    return _delays.read_fractional(buf, off) if fractional else _delays.read(buf, off)


@dataclasses.dataclass(frozen=True)
class _ScanConfig:
    """Everything static about one compiled loop (hashable: the ``jit`` compile key).

    ``dt`` [s]; ``n_steps``; ``in_var``/``st_var``: the input/state delay varies per step;
    ``in_cap``/``st_cap``: ring-buffer slots (0: no delay); ``fractional``: interpolated
    delay reads; ``foh``: first-order hold of ``w``; ``save_every`` (0: metrics only);
    ``remat``; ``unroll``; ``bound``: divergence bound (state units); ``dtype``; ``growth``:
    run the growth-rate probe; ``block``: samples per block (0: one block);
    ``per_sample``: for each leaf of the operands, whether it carries the batch last.
    """

    dt: float
    n_steps: int
    in_var: bool
    st_var: bool
    in_cap: int
    st_cap: int
    fractional: bool
    foh: bool
    save_every: int
    remat: bool
    unroll: int
    bound: float
    dtype: Any
    growth: bool
    block: int = 0
    per_sample: tuple[bool, ...] = ()


def _run(ops, cfg: _ScanConfig):
    """The scan over time on batch-last operands (batch ``B`` = ``x_init.shape[-1]``)."""
    plant_b, ctrl_b, act_b, x_init, w_b, in_off, st_off, bounds_b = ops
    dt, n_steps, dtype = cfg.dt, cfg.n_steps, cfg.dtype
    in_var, st_var, fractional_delay = cfg.in_var, cfg.st_var, cfg.fractional
    save_every, remat, unroll = cfg.save_every, cfg.remat, cfg.unroll
    divergence_bound = cfg.bound
    B = x_init.shape[-1]
    in_cap, st_cap = cfg.in_cap, cfg.st_cap
    ctrl_state0 = ctrl_b.init(B)
    _, u_probe = jax.eval_shape(lambda: ctrl_b.step(ctrl_state0, x_init, jnp.zeros((), dtype)))
    m = u_probe.shape[0]
    ubuf0 = _delays.ring_buffer(in_cap, jnp.zeros((m, B), dtype)) if in_off is not None else None
    xbuf0 = _delays.ring_buffer(st_cap, x_init) if st_off is not None else None

    p = bounds_b.shape[0]
    acc0 = dict(
        sum_sq=jnp.zeros((p, B), dtype),
        peak=jnp.zeros((p, B), dtype),
        n_viol=jnp.zeros((p, B), jnp.int32),
        diverged=jnp.zeros((B,), bool),
        diverged_at=jnp.full((B,), n_steps, jnp.int32),
    )
    growth = cfg.growth
    if growth:
        # a probe: the same loop from a state perturbed by PROBE_EPS, same disturbance and
        # delays; the peak of the separation per window of the last half of the horizon
        n_x = x_init.shape[0]
        g_start, g_len = _stability.growth_windows(n_steps)
        sign = jnp.where(jnp.arange(n_x) % 2 == 0, 1.0, -1.0).astype(dtype)[:, None]
        x2_init = x_init + _stability.probe_eps(dtype) * sign
        acc0["probe"] = (x2_init, ctrl_state0, ubuf0,
                         _delays.ring_buffer(st_cap, x2_init) if st_off is not None else None)
        acc0["win_d"] = jnp.zeros((_stability.GROWTH_WINDOWS, B), dtype)
    w_next_b = jnp.concatenate([w_b[1:], w_b[-1:]], axis=0) if cfg.foh else None

    xs = dict(k=jnp.arange(n_steps, dtype=jnp.int32), w=w_b)
    if w_next_b is not None:
        xs["w_next"] = w_next_b
    if in_var:
        xs["in_off"] = in_off
    if st_var:
        xs["st_off"] = st_off

    def advance(x, cs, ubuf, xbuf, xk, t, wk):
        cs, u_cmd = ctrl_b.step(cs, x, t)
        if ubuf is not None:
            ubuf = _delays.push(ubuf, u_cmd)
            u_del = _read(ubuf, xk["in_off"] if in_var else in_off, fractional_delay)
        else:
            u_del = u_cmd
        u = act_b(u_del) if act_b is not None else u_del
        x_del = None
        if xbuf is not None:
            xbuf = _delays.push(xbuf, x)
            x_del = _read(xbuf, xk["st_off"] if st_var else st_off, fractional_delay)
        z = plant_b.outputs(x, u, wk)
        x_next = plant_b.step(
            x, u, wk, t,
            w_next=None if w_next_b is None else jnp.broadcast_to(xk["w_next"], wk.shape),
            x_delayed=x_del)
        return x_next, cs, ubuf, xbuf, u, z

    def body(carry, xk):
        x, cs, ubuf, xbuf, acc = carry
        k = xk["k"]
        t = k.astype(dtype) * dt
        wk = jnp.broadcast_to(xk["w"], (xk["w"].shape[0], B))
        x_next, cs, ubuf, xbuf, u, z = advance(x, cs, ubuf, xbuf, xk, t, wk)
        alive = ~acc["diverged"]
        # one reduction catches both: NaN fails every comparison, inf exceeds the bound
        ok = jnp.abs(x_next[0]) <= divergence_bound
        for i in range(1, x_next.shape[0]):  # row-wise: fuses with the update (no reduce)
            ok = ok & (jnp.abs(x_next[i]) <= divergence_bound)
        bad = ~ok
        # a non-finite z can only come with a non-finite x_next: that sample is flagged now
        # and summary() reports it as unstable, whatever its sums hold
        zc = jnp.where(alive, z, 0.0)
        prev = acc
        acc = dict(
            sum_sq=acc["sum_sq"] + zc * zc,
            peak=jnp.maximum(acc["peak"], jnp.abs(zc)),
            n_viol=acc["n_viol"] + (jnp.abs(zc) > bounds_b).astype(jnp.int32),
            diverged=acc["diverged"] | bad,
            diverged_at=jnp.where(alive & bad, k, acc["diverged_at"]),
        )
        x_next = jnp.where(acc["diverged"][None, :], x, x_next)
        if growth:
            x2, cs2, ubuf2, xbuf2 = prev["probe"]
            x2n, cs2, ubuf2, xbuf2, _, _ = advance(x2, cs2, ubuf2, xbuf2, xk, t, wk)
            sep = jnp.max(jnp.abs(x2n - x_next), axis=0)
            sep = jnp.where(jnp.isfinite(sep), sep, jnp.inf)
            acc["probe"] = (x2n, cs2, ubuf2, xbuf2)
            j = jnp.clip((k - g_start) // g_len, 0, _stability.GROWTH_WINDOWS - 1)
            row = jax.lax.dynamic_index_in_dim(prev["win_d"], j, 0, keepdims=False)
            acc["win_d"] = jax.lax.dynamic_update_index_in_dim(
                prev["win_d"], jnp.where(k >= g_start, jnp.maximum(row, sep), row), j, 0)
        out = (z, u, x) if save_every else None
        return (x_next, cs, ubuf, xbuf, acc), out

    carry0 = (x_init, ctrl_state0, ubuf0, xbuf0, acc0)
    chunk = int(save_every) or (_remat_chunk(n_steps) if remat else 0)
    if chunk:
        xs_r = jax.tree_util.tree_map(lambda a: a.reshape((n_steps // chunk, chunk) + a.shape[1:]),
                                      xs)

        def inner(carry, xchunk):
            carry, out = jax.lax.scan(body, carry, xchunk, unroll=unroll)
            return carry, (None if out is None else jax.tree_util.tree_map(lambda a: a[0], out))

        # reverse mode stores one carry per chunk and recomputes inside a chunk:
        # memory O((n_steps / chunk + chunk) B) instead of O(n_steps B)
        outer = jax.checkpoint(inner) if remat else inner
        carry, saved = jax.lax.scan(outer, carry0, xs_r)
        zs, us, xs_saved = saved if save_every else (None, None, None)
    else:
        carry, _ = jax.lax.scan(body, carry0, xs, unroll=unroll)
        zs = us = xs_saved = None
    acc = dict(carry[-1])
    acc.pop("probe", None)  # the probe's own state: only its separation is a result
    return acc, zs, us, xs_saved


@functools.partial(jax.jit, static_argnums=(1,))
def _run_compiled(ops, cfg: _ScanConfig):
    if cfg.block:
        return _run_blocked(ops, cfg, ops[3].shape[-1], cfg.block)
    return _run(ops, cfg)


@functools.partial(jax.jit, static_argnums=(3, 4, 5))
def _outcome(acc, radius, bounds_b, S, test, eps):
    """The loop's accumulators (batch-last) as :class:`SimResult` fields of batch shape ``S``,
    with the verdict of ``test`` (``"spectral"``: ``radius`` ``(B,)``; ``"growth"``: the
    probe's windows; ``"trajectory"``: divergence only). One compiled program: op by op, a
    new batch size compiled a dozen small ones."""
    back = lambda a: _from_batch_last(a, S)  # noqa: E731
    diverged = back(acc["diverged"])
    rad = jnp.full(S, jnp.nan)
    if test == "spectral":
        rad = radius.reshape(S)
        unstable = diverged | (rad > 1.0 + _stability.RADIUS_TOL)
    elif test == "growth":
        unstable = diverged | back(_stability.growth_flags(acc["win_d"], eps))
    else:
        unstable = diverged
    return dict(sum_sq=back(acc["sum_sq"]), peak=back(acc["peak"]),
                n_violations=back(acc["n_viol"]), bounds=back(bounds_b), diverged=diverged,
                diverged_at=back(acc["diverged_at"]), unstable=unstable, spectral_radius=rad)


def _per_sample_operands(plant_b, ctrl_b, act_b, w_per_sample, in_off, st_off):
    """Which leaves of the operands ``(plant_b, ctrl_b, act_b, x_init, w_b, in_off, st_off,
    bounds_b)`` carry the batch last, in ``tree_leaves`` order: what the plant, controller
    and actuator declare (``event_ndims``, :func:`jaxsusp.pytree.per_sample_leaves`), and
    what this module laid out itself (``x_init``, ``bounds_b`` always; ``w_b`` for a
    per-sample road; a delay offset per sample or per step)."""
    off = lambda o: () if o is None else (o.ndim >= 1,)  # noqa: E731
    return (per_sample_leaves(plant_b) + per_sample_leaves(ctrl_b) + per_sample_leaves(act_b)
            + (True, bool(w_per_sample)) + off(in_off) + off(st_off) + (True,))


def _run_blocked(ops, cfg: _ScanConfig, B, bs):
    """:func:`_run` over blocks of ``bs`` samples in sequence (``lax.map``).

    A block's per-sample matrices stay in cache for the whole horizon, where one pass over a
    batch of thousands streams them from memory at every step. The per-sample operands
    (``cfg.per_sample``, declared, see :func:`_per_sample_operands`) are padded (repeating
    the last sample) to a multiple of ``bs``, split, and the padding is dropped afterwards.
    """
    leaves, treedef = jax.tree_util.tree_flatten(ops)
    per = cfg.per_sample
    if len(per) != len(leaves):
        raise AssertionError(f"{len(per)} per-sample flags for {len(leaves)} operand leaves")
    nb = -(-B // bs)
    pad = nb * bs - B

    def split(a):
        if pad:
            a = jnp.concatenate([a, jnp.repeat(a[..., -1:], pad, axis=-1)], axis=-1)
        return jnp.moveaxis(a.reshape(a.shape[:-1] + (nb, bs)), -2, 0)

    mapped = [split(a) for a, f in zip(leaves, per) if f]

    def one(blk):
        it = iter(blk)
        return _run(jax.tree_util.tree_unflatten(
            treedef, [next(it) if f else a for a, f in zip(leaves, per)]), cfg)

    # without the outer checkpoint, reverse mode through lax.map kept every step's
    # residuals of every block (memory linear in the horizon, remat or not)
    out = jax.lax.map(jax.checkpoint(one) if cfg.remat else one, mapped)
    merge = lambda a: jnp.moveaxis(a, 0, -2).reshape(a.shape[1:-1] + (nb * bs,))[..., :B]  # noqa: E731
    return jax.tree_util.tree_map(merge, out)


_STABILITY_TESTS = ("auto", "growth", "trajectory")


def _use_kernel(engine, plant, controller, gain, actuator, w, x0, dtype, fractional,
                save_every) -> bool:
    """Whether the loop runs through :mod:`jaxsusp.fastsim`'s kernel (``engine="auto"``: where
    it fits; ``"kernel"``: always, else ``ValueError`` with the reason; ``"scan"``: never)."""
    if engine == "scan":
        return False
    from jaxsusp import fastsim

    why = fastsim.kernel_misfit(
        plant, controller, dtype=dtype, fractional=fractional, save_every=save_every,
        operands=(plant, controller, actuator, w, x0), gain=gain)
    if why is not None and engine == "kernel":
        raise ValueError(f"engine='kernel' cannot run this loop: {why}; use engine='auto' "
                         "(the kernel where it fits, else lax.scan) or engine='scan'")
    return why is None


def simulate(
    plant: LinearPlant | DiscretePlant | Any,
    controller,
    w,
    *,
    dt: float | None = None,
    x0=None,
    input_delay=None,
    state_delay=None,
    actuator: Actuator | None = None,
    key=None,
    fractional_delay: bool | None = None,
    delay_rounding: str | None = None,
    delay_capacity: int | None = None,
    disturbance_hold: str = "zoh",
    save_every: int | None = None,
    save_states: bool | None = None,
    divergence_bound: float = 1e3,
    stability_test: str = "auto",
    dtype=None,
    unroll: int | None = None,
    remat: bool | None = None,
    block_size: int | None = None,
    delays: Delays | None = None,
    save: Save | None = None,
    execution: Execution | None = None,
) -> SimResult:
    """Simulate a sampled-data loop; see the module docstring for the step order.

    Every argument is checked before anything is traced (``ValueError`` / ``TypeError``
    naming the argument, its value and the allowed range).

    The delay, saving and execution settings come either as keyword flags or as the
    configuration objects ``delays=`` :class:`~jaxsusp.options.Delays`, ``save=``
    :class:`~jaxsusp.options.Save`, ``execution=`` :class:`~jaxsusp.options.Execution`
    (the flags build the same objects: identical results); an object and one of its flags
    together raise ``TypeError``. A flag left at ``None`` takes the default stated below.

    Args:
        plant: a continuous :class:`~jaxsusp.plants.LinearPlant` (discretised here, exact
            ZOH at ``dt``), a :class:`~jaxsusp.discretize.DiscretePlant`, or a nonlinear plant
            with ``dt``, ``bounds``, ``output_names``, ``n_states``, ``batch_shape`` and
            batch-last ``step(x, u, w, t, w_next=None, x_delayed=None)`` / ``outputs(x, u, w)``
            methods (for example :class:`jaxsusp.lateral.SingleTrack`).
        controller: a controller of :mod:`jaxsusp.controllers` (pure ``init``/``step``).
        w: disturbance samples, batch-first: ``(n_steps, q)`` shared by the batch or
            ``S + (n_steps, q)`` per sample [m/s road velocity, or rad driver steering]; the
            last axis must be the plant's ``q`` disturbance channels.
        dt: step [s] (a Python, NumPy or JAX scalar); required for a continuous plant. A step
            coarser than the fastest plant mode (``dt |lambda|_max > pi``) is refused, above
            1 it is warned about.
        x0: initial state ``(n,)`` or ``S + (n,)``; zeros by default.
        input_delay: ``None``, seconds (float or per-sample array ``S``), or a process of
            :mod:`jaxsusp.delays`; the actuator sees ``u(t - tau)``. Must be below the
            horizon ``n_steps dt``.
        state_delay: the same for a state delay (``plant.A_d x(t - tau)``); the history
            before ``t = 0`` is ``x0``.
        actuator: saturation and effectiveness applied to the delayed command.
        key: randomness of stochastic delay processes (:class:`~jaxsusp.delays.
            BernoulliTwoInterval`, :class:`~jaxsusp.delays.MarkovChain`); required with one,
            else ignored. Either one key for the whole batch (an int seed, meaning
            ``jax.random.key(seed)``, a typed key, or legacy ``uint32`` key data of shape
            ``(2,)``), whose draws depend on the batch shape; or per-sample keys, a typed key
            array (or ``uint32`` data ``K + (2,)``) whose shape ``K`` broadcasts to ``S``:
            sample ``i`` then draws its delay path from its own key alone, the same as a run
            of that sample by itself with that key, so a sweep gives the same draws however
            it is chunked. For samples ``start .. start + c - 1`` of a sweep use
            ``key=jaxsusp.montecarlo.sample_keys(key, start, c)`` (``S = (c,)``). Input and
            state delay draw from independent streams of each key. A key array whose shape
            does not broadcast to ``S`` raises ``ValueError``.
        fractional_delay: interpolate between neighbouring buffer slots (differentiable in
            the delay) instead of reading whole steps (default ``False``).
        delay_rounding: ``"exact"`` (default): a delay must be a whole number of steps
            (within 1e-6 step), else ``ValueError``; ``"nearest"``: round it to the nearest
            step (what a stochastic process with continuous values needs).
        delay_capacity: ring-buffer size (slots); by default the smallest that fits.
        disturbance_hold: ``"zoh"`` or ``"foh"`` (linear plants).
        save_every: keep every ``save_every``-th sample of ``z``, ``u`` (and ``x`` when
            ``save_states``, default ``False``); 0 (default) keeps metrics only (memory
            ``O(B)``, not ``O(B n_steps)``).
        divergence_bound: ``|x_i|`` above this (state units, m, m/s, rad) counts as divergence;
            ``> 0``, ``inf`` allowed (then only non-finite states count).
        stability_test: how ``SimResult.unstable`` is decided (:mod:`jaxsusp.stability`):
            ``"auto"`` (default) the spectral radius of the sampled loop where it is linear
            and time-invariant (and the eigenvalue work fits a few seconds), else the
            growth-rate test on the trajectory; ``"growth"`` always the trajectory tests;
            ``"trajectory"`` divergence only (fastest, for inner loops of an optimiser).
        dtype: computation dtype, ``float32`` (speed) or ``float64`` (default).
        unroll: ``lax.scan`` unroll factor (int >= 1, default 1).
        remat: checkpoint the scan in chunks (of ``save_every`` steps, or about
            ``sqrt(n_steps)``) so that reverse-mode gradients need memory
            ``O(sqrt(n_steps) B)`` rather than ``O(n_steps B)``, at the price of one more
            forward pass (default ``False``).
        block_size: run the batch in blocks of this many samples, one after the other, so
            each block's matrices stay in cache (about 2x faster on CPU for thousands of
            samples, same results). The blocks split the per-sample operands the plant,
            controller and actuator declare (``event_ndims``, :mod:`jaxsusp.protocols`).
        delays: :class:`~jaxsusp.options.Delays` (``input``, ``state``, ``fractional``,
            ``rounding``, ``capacity``), instead of ``input_delay``, ``state_delay``,
            ``fractional_delay``, ``delay_rounding``, ``delay_capacity``.
        save: :class:`~jaxsusp.options.Save` (``every``, ``states``), instead of
            ``save_every``, ``save_states``.
        execution: :class:`~jaxsusp.options.Execution` (``dtype``, ``unroll``, ``remat``,
            ``block_size``, instead of the flags of those names; and ``engine``, ``threads``).
            A linear loop (sampled plant without state delay or first-order hold, a
            :class:`~jaxsusp.protocols.LinearController`, whole-step delays, no saved
            trajectories) runs through the compiled kernel of :mod:`jaxsusp.fastsim` when it
            is available, every other loop through ``lax.scan``; same results to rounding.
            ``Execution(engine="scan")`` or ``"kernel"`` forces one.
    """
    dl = from_flags(delays, Delays, {
        "input_delay": ("input", input_delay), "state_delay": ("state", state_delay),
        "fractional_delay": ("fractional", fractional_delay),
        "delay_rounding": ("rounding", delay_rounding),
        "delay_capacity": ("capacity", delay_capacity)})
    sv = from_flags(save, Save, {"save_every": ("every", save_every),
                                 "save_states": ("states", save_states)})
    ex = from_flags(execution, Execution, {
        "dtype": ("dtype", dtype), "unroll": ("unroll", unroll), "remat": ("remat", remat),
        "block_size": ("block_size", block_size)})
    input_delay, state_delay = dl.input, dl.state
    fractional_delay, delay_rounding, delay_capacity = dl.fractional, dl.rounding, dl.capacity
    save_every, save_states = sv.every, sv.states
    unroll, remat, block_size = ex.unroll, ex.remat, ex.block_size

    linear_in = isinstance(plant, LinearPlant)
    _check_plant(plant)
    _check_controller_type(controller)
    dt = check_step("dt", dt) if dt is not None else None
    if linear_in:
        if dt is None:
            raise ValueError("dt (s) is required to discretise a continuous plant")
        if plant.A_d is None and state_delay is not None:
            raise ValueError("state_delay given but the plant has no A_d")
        if disturbance_hold not in ("zoh", "foh"):
            raise ValueError(f"disturbance_hold must be 'zoh' or 'foh', got {disturbance_hold!r}")
        _check_step_vs_modes(plant, dt)
        plant = discretize(plant, dt, disturbance_hold=disturbance_hold)
    dt = check_step("plant.dt", plant.dt) if dt is None else dt
    if isinstance(plant, DiscretePlant) and abs(plant.dt - dt) > 1e-12 * max(1.0, dt):
        raise ValueError(f"dt={dt} differs from the discrete plant's dt={plant.dt}")
    if isinstance(plant, DiscretePlant) and state_delay is not None and plant.Gamma_d is None:
        raise ValueError("state_delay given but the plant has no state-delay matrix")
    cdt = getattr(controller, "dt", None)
    if isinstance(cdt, (int, float, np.floating)) and abs(float(cdt) - float(dt)) > \
            1e-12 * max(1.0, float(dt)):
        # stateful laws (adaptive, dynamic output feedback) integrate their own states with
        # their dt: another simulation step would silently change the controller
        raise ValueError(f"controller.dt = {float(cdt):g} s differs from the simulation step "
                         f"dt = {float(dt):g} s; build the controller with the same step")
    if isinstance(plant, DiscretePlant) and state_delay is None and plant.Gamma_d is not None:
        # the loop would have no delayed state to feed A_d x(t - tau): say so, do not guess
        raise ValueError("the plant has a state-delay matrix A_d but state_delay is None; give "
                         "state_delay = tau [s] (0 for an undelayed A_d, or a delay process)")
    key = None if key is None else as_key(key, name="key", batch=True)
    if stability_test not in _STABILITY_TESTS:
        raise ValueError(f"stability_test must be one of {_STABILITY_TESTS}, got "
                         f"{stability_test!r}")
    check_range("divergence_bound", divergence_bound, lo=0.0, allow_inf=True,
                unit="state units (m, m/s, rad)")
    divergence_bound = float(divergence_bound)
    dtype = ex.resolved_dtype()

    n = plant.Phi.shape[-1] if isinstance(plant, DiscretePlant) else int(plant.n_states)
    m = plant.Gamma_u.shape[-1] if isinstance(plant, DiscretePlant) else None
    q = plant.Gamma_w.shape[-1] if isinstance(plant, DiscretePlant) else getattr(
        plant, "n_disturbances", None)
    check_signal("w", w)
    w = w if isinstance(w, jax.core.Tracer) else np.asarray(w)
    _check_w(w, q)
    n_steps = int(w.shape[-2])
    if save_every and n_steps % save_every:
        raise ValueError(f"n_steps={n_steps} must be a multiple of save_every={save_every}")
    if x0 is not None:
        x0 = x0 if isinstance(x0, jax.core.Tracer) else np.asarray(x0)
        if x0.ndim < 1 or x0.shape[-1] != n:
            raise ValueError(f"x0 has shape {x0.shape}; its last axis must be the plant's "
                             f"n = {n} states, as (n,) or S + (n,)")
        _check_finite("x0", x0)

    S = _batch_shape(plant, w, x0, input_delay, state_delay, controller, actuator)
    B = math.prod(S)
    if key is not None:
        check_key_shape("key", key.shape, S)
    m = _check_controller(controller, n, m, S)
    _check_actuator(actuator, m)
    if n_steps == 1 and w.ndim > 2:
        raise ValueError(f"w has shape {w.shape}: {math.prod(w.shape[:-2])} samples of one step "
                         "each. Is it time-first? w is laid out batch-first, S + (n_steps, q)")

    # the equivalent state gain (None for a law that is not static linear), computed once for
    # the spectral verdict and the kernel
    gain = controller.state_gain(n) if isinstance(controller, LinearController) else None
    kernel = _use_kernel(ex.engine, plant, controller, gain, actuator, w, x0, dtype,
                         fractional_delay, save_every)
    plant_b, ctrl_b, act_b, x_init, w_b, bounds_b = _layout(plant, controller, actuator, x0, w,
                                                            S, dtype, n, bool(kernel))
    keys = _delay_keys(key)
    in_off, in_var, in_cap = _delay_setup(input_delay, dt, n_steps, S, keys[0], fractional_delay,
                                          delay_rounding, delay_capacity, "input_delay",
                                          generate=bool(kernel))
    st_off, st_var, st_cap = _delay_setup(state_delay, dt, n_steps, S, keys[1], fractional_delay,
                                          delay_rounding, delay_capacity, "state_delay")
    if in_off is not None and fractional_delay:
        in_off = in_off.astype(dtype)
    if st_off is not None and fractional_delay:
        st_off = st_off.astype(dtype)

    radius = None
    if (gain is not None and stability_test == "auto" and isinstance(plant, DiscretePlant)
            and not in_var and not st_var):
        radius = _stability.loop_radius(
            plant, gain, None if actuator is None else actuator.effectiveness, in_off,
            st_off, S, max_steps_in=max(in_cap - 1, 0), max_steps_st=max(st_cap - 1, 0))
    growth = stability_test != "trajectory" and radius is None

    if kernel:
        from jaxsusp import fastsim

        # per-sample roads batch-first, as given (a reshape, no copy): the kernel reads each
        # sample's row along time
        w_k = w if w.ndim == 2 else (w.reshape((B,) + w.shape[-2:]) if w.shape[:-2] == S else
                                     jnp.broadcast_to(w, S + w.shape[-2:]).reshape(
                                         (B,) + w.shape[-2:]))
        acc = fastsim.run_kernel(plant_b, gain, act_b, x_init, w_k, in_off, in_cap, bounds_b,
                                 batch_shape=S, dt=dt, bound=divergence_bound, dtype=dtype,
                                 growth=growth, st_off=st_off, st_cap=st_cap,
                                 n_threads=ex.threads)
        zs = us = xs_saved = None
    else:
        ops = (plant_b, ctrl_b, act_b, x_init, w_b, in_off, st_off, bounds_b)
        block = int(block_size) if block_size and B > block_size else 0
        cfg = _ScanConfig(
            dt=dt, n_steps=n_steps, in_var=in_var, st_var=st_var, in_cap=in_cap, st_cap=st_cap,
            fractional=fractional_delay, foh=disturbance_hold == "foh",
            save_every=int(save_every), remat=remat, unroll=unroll, bound=divergence_bound,
            dtype=dtype, growth=growth, block=block,
            per_sample=_per_sample_operands(plant_b, ctrl_b, act_b, w.ndim > 2, in_off, st_off)
            if block else ())
        # one compiled loop per configuration and operand shapes: an eager call would trace
        # and compile the scan body afresh every time (a new closure each call)
        acc, zs, us, xs_saved = _run_compiled(ops, cfg)

    back = lambda a: _from_batch_last(a, S)  # noqa: E731
    test = "spectral" if radius is not None else "growth" if growth else "trajectory"
    out = _outcome(acc, radius, bounds_b, S, test, float(_stability.probe_eps(dtype)))
    res = SimResult(
        **out,
        n_steps=n_steps,
        dt=dt,
        output_names=tuple(getattr(plant, "output_names", ())),
        bounded=bounded_outputs(plant),
        stability_test=test,
    )
    if save_every:
        res = dataclasses.replace(
            res,
            t=jnp.arange(0, n_steps, int(save_every)) * dt,
            z=back(zs),
            u=back(us),
            x=back(xs_saved) if save_states else None,
        )
    return res


# --------------------------------------------------------------------------------------
# checks at the boundary: every message names the argument, its value and the allowed range


def _check_finite(name, a):
    if isinstance(a, jax.core.Tracer):
        return
    if not (np.issubdtype(a.dtype, np.floating) or np.issubdtype(a.dtype, np.integer)) \
            or isinstance(a.flat[0] if a.size else 0, (bool, np.bool_)):
        raise TypeError(f"{name} must be a real array, got dtype {a.dtype}")
    if not np.all(np.isfinite(a)):
        raise ValueError(f"{name} must be finite, got {int(np.sum(~np.isfinite(a)))} "
                         "non-finite entries")


def _check_plant(plant):
    if isinstance(plant, (LinearPlant, DiscretePlant)):
        return
    need = NONLINEAR_PLANT_MEMBERS   # jaxsusp.protocols.NonlinearPlant
    missing = [a for a in need if not hasattr(plant, a)]
    if missing:
        raise TypeError(f"plant must be a LinearPlant, a DiscretePlant or a nonlinear plant with "
                        f"{', '.join(need)}; {type(plant).__name__} lacks {', '.join(missing)}")


def _check_controller_type(controller):
    if not (isinstance(controller, Controller) and callable(controller.init)
            and callable(controller.step)):
        raise TypeError(f"controller must have init(n_batch) and step(state, y, t) methods "
                        f"(see jaxsusp.protocols.Controller), got {type(controller).__name__}")


def _check_w(w, q):
    if w.ndim < 2:
        raise ValueError(f"w must have shape (n_steps, q) or S + (n_steps, q), got {w.shape}")
    if w.shape[-2] < 1:
        raise ValueError(f"w has {w.shape[-2]} time steps (shape {w.shape}); the horizon needs "
                         "at least one step")
    if q is not None and w.shape[-1] != q:
        hint = ""
        if w.ndim >= 2 and w.shape[-1] > q:
            hint = (" Is it time-first? The road generators of jaxsusp.roads already return "
                    "S + (n_steps, q); an array built time-first must be put batch-first: "
                    "jnp.moveaxis(w, 0, -2) for (n_steps, q, B), or w.T[..., None] for "
                    "(n_steps, B).")
        raise ValueError(f"w has shape {w.shape}: its last axis must be the plant's q = {q} "
                         f"disturbance channel(s), laid out S + (n_steps, q).{hint}")
    if not jnp.issubdtype(w.dtype, jnp.floating):
        raise TypeError(f"w must be a floating-point array, got dtype {w.dtype}")
    if not isinstance(w, jax.core.Tracer) and not np.all(np.isfinite(np.asarray(w))):
        raise ValueError("w must be finite, got "
                         f"{int(np.sum(~np.isfinite(np.asarray(w))))} non-finite entries")


def _check_step_vs_modes(plant: LinearPlant, dt: float):
    """ZOH is exact, but a loop sampled slower than the plant's fastest mode cannot act on it
    and a scenario event shorter than the step is lost."""
    A = plant.A
    if isinstance(A, jax.core.Tracer):
        return
    A = np.asarray(A, dtype=float)
    if not np.all(np.isfinite(A)):
        raise ValueError("plant.A has non-finite entries (check the plant's parameters)")
    fastest = float(np.max(np.abs(np.linalg.eigvals(A.reshape((-1,) + A.shape[-2:])))))
    if fastest * dt > math.pi:
        raise ValueError(
            f"dt = {dt:g} s is coarser than the plant's fastest mode ({fastest:.4g} rad/s, "
            f"dt * |lambda| = {fastest * dt:.3g} > pi): the sampled loop cannot represent it; "
            f"use dt <= {math.pi / fastest:.3g} s (about {0.2 / fastest:.2g} s for accuracy)")
    if fastest * dt > 1.0:
        import warnings

        warnings.warn(f"dt = {dt:g} s is coarse for the plant's fastest mode ({fastest:.4g} "
                      f"rad/s, dt * |lambda| = {fastest * dt:.3g} > 1)", stacklevel=3)


def _lead_shapes(obj, name):
    """``(label, batch axes)`` of every per-sample field of a controller or actuator."""
    if not dataclasses.is_dataclass(obj):
        return []
    out = []
    for f in dataclasses.fields(obj):
        if f.metadata.get("static"):
            continue
        v = getattr(obj, f.name)
        if dataclasses.is_dataclass(v):
            out += _lead_shapes(v, f"{name}.{f.name}")
        elif isinstance(v, (jax.Array, np.ndarray)):
            e = event_ndim(obj, f.name)      # the field's declared rank (jaxsusp.pytree)
            if v.ndim > e:
                out.append((f"{name}.{f.name}", tuple(v.shape[:v.ndim - e])))
    return out


def _batch_shape(plant, w, x0, input_delay, state_delay, controller, actuator):
    shapes = [("plant", _plant_batch_shape(plant)), ("w", tuple(w.shape[:-2]))]
    if x0 is not None:
        shapes.append(("x0", tuple(x0.shape[:-1])))
    for name, d in (("input_delay", input_delay), ("state_delay", state_delay)):
        if isinstance(d, _delays.DelayProcess):
            shapes.append((name, tuple(d.batch_shape)))       # the process declares it
        elif d is not None:
            shapes.append((name, tuple(jnp.shape(d))))        # seconds: a scalar or S
    shapes += _lead_shapes(controller, "controller")
    if actuator is not None:
        shapes += _lead_shapes(actuator, "actuator")
    try:
        return tuple(jnp.broadcast_shapes(*(s for _, s in shapes)))
    except ValueError:
        listed = ", ".join(f"{k} {s}" for k, s in shapes if s)
        raise ValueError(f"batch axes do not broadcast: {listed}") from None


def _check_controller(controller, n, m, S) -> int:
    """Gain widths against the plant, named; returns the number of commands ``m``.

    The widths are checked for the gain controllers (those with ``state_gain``, whose ``K`` or
    ``rule_gains`` act on the state or its measured ``rows``); any other controller is checked
    by tracing one step."""
    for field in ("K", "rule_gains") if isinstance(controller, LinearController) else ():
        K = getattr(controller, field, None)
        if K is None or not hasattr(K, "shape"):
            continue
        rows = getattr(controller, "rows", None)
        need = n if rows is None else len(rows)
        if rows is not None and any(not 0 <= int(r) < n for r in rows):
            raise ValueError(f"controller rows {tuple(rows)} must index the plant's n = {n} "
                             "states")
        if K.ndim < 2 or K.shape[-1] != need:
            raise ValueError(
                f"controller gain {field} has shape {tuple(K.shape)}; its last axis must be "
                f"{need} ({'the plant states' if rows is None else 'the measured rows'}), "
                f"as (m, {need}) or S + (m, {need})")
        if m is not None and K.shape[-2] != m:
            raise ValueError(f"controller gain {field} has shape {tuple(K.shape)}: {K.shape[-2]} "
                             f"command rows, but the plant has m = {m} inputs")
    B = math.prod(S)
    try:
        ctrl_b = batch_last(controller, S)
        st = ctrl_b.init(B)
        _, u = jax.eval_shape(lambda: ctrl_b.step(st, jnp.zeros((n, B)), jnp.zeros(())))
    except (TypeError, ValueError, IndexError) as e:
        raise ValueError(f"controller {type(controller).__name__} does not fit a plant with "
                         f"n = {n} states (batch {S}): {e}") from None
    if u.ndim != 2 or u.shape[-1] != B or (m is not None and u.shape[0] != m):
        raise ValueError(f"controller {type(controller).__name__} commands shape {u.shape}; the "
                         f"plant needs ({m if m is not None else 'm'}, {B})")
    return int(u.shape[0])


def _check_actuator(actuator, m):
    if actuator is None:
        return
    if not isinstance(actuator, Actuator):
        raise TypeError(f"actuator must be a jaxsusp.controllers.Actuator (controllers."
                        f"actuator(u_max, effectiveness)), got {type(actuator).__name__}")
    for field in ("u_max", "effectiveness"):
        v = getattr(actuator, field)
        shape = tuple(np.shape(v))
        if shape and shape[-1] not in (1, m):
            raise ValueError(f"actuator.{field} has shape {shape}; its last axis must be the "
                             f"plant's m = {m} inputs (or 1): a scalar, ({m},), or S + ({m},) "
                             "per sample")


def bounded_outputs(plant) -> tuple[bool, ...] | None:
    """Which outputs of ``plant`` carry a finite bound: a static tuple of bools (``None``
    when the bounds are traced and the plant does not carry the flags)."""
    b = getattr(plant, "bounded", None)
    if b is not None:
        return tuple(bool(x) for x in b)
    bounds = plant.bounds
    if isinstance(bounds, jax.core.Tracer):
        return None
    bounds = np.asarray(bounds)
    return tuple(bool(np.all(np.isfinite(bounds[..., i]))) for i in range(bounds.shape[-1]))
