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

Divergence: a sample whose state leaves ``|x_i| <= divergence_bound`` or becomes non-finite is
flagged, frozen, and stops contributing to the metrics; :func:`jaxsusp.metrics.summary`
reports it as unstable (``inf``), never as a finite RMS.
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
from jaxsusp.controllers import Actuator, batch_last
from jaxsusp.discretize import DiscretePlant, discretize
from jaxsusp.plants import LinearPlant


@dataclasses.dataclass(frozen=True)
class SimResult:
    """Online metrics (always) and decimated trajectories (when ``save_every > 0``).

    Arrays (batch axes ``S`` leading): ``sum_sq`` ``S + (p,)`` sum over live steps of
    ``z^2``; ``peak`` ``S + (p,)`` max ``|z|``; ``n_violations`` ``S + (p,)`` steps with
    ``|z| > bound``; ``bounds`` ``S + (p,)``; ``diverged`` ``S`` bool; ``diverged_at`` ``S``
    first bad step (``n_steps`` if none); ``t`` ``(T,)`` [s]; ``z`` ``S + (T, p)``;
    ``x`` ``S + (T, n)``; ``u`` ``S + (T, m)`` (applied input). Static: ``n_steps``, ``dt``
    [s], ``output_names``.
    """

    sum_sq: jax.Array
    peak: jax.Array
    n_violations: jax.Array
    bounds: jax.Array
    diverged: jax.Array
    diverged_at: jax.Array
    t: jax.Array | None = None
    z: jax.Array | None = None
    x: jax.Array | None = None
    u: jax.Array | None = None
    n_steps: int = 0
    dt: float = 0.0
    output_names: tuple[str, ...] = ()


jax.tree_util.register_dataclass(
    SimResult,
    data_fields=["sum_sq", "peak", "n_violations", "bounds", "diverged", "diverged_at", "t",
                 "z", "x", "u"],
    meta_fields=["n_steps", "dt", "output_names"],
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


def _delay_setup(delay, dt, n_steps, batch_shape, key, fractional, capacity, name):
    """Offsets in steps (scalar, ``(B,)`` or ``(n_steps, B)``) and a static buffer size."""
    proc = _delays.as_process(delay)
    if proc is None:
        return None, False, 0
    max_steps = proc.max_delay() / dt
    if not fractional:
        max_steps = float(np.round(max_steps))
    cap = capacity or _delays.capacity_for(max_steps, fractional=fractional)
    _delays.check_capacity(max_steps, cap, fractional=fractional)
    off, varying = proc.offsets(dt, n_steps, batch_shape, key)
    off = jnp.asarray(off)
    if not fractional:
        off = jnp.round(off).astype(jnp.int32)
    B = math.prod(batch_shape)
    if varying:
        off = jnp.broadcast_to(off, (n_steps,) + tuple(batch_shape)).reshape(n_steps, B)
    elif off.ndim > 0:
        off = jnp.broadcast_to(off, tuple(batch_shape)).reshape(B)
    return off, varying, cap


def _remat_chunk(n_steps: int) -> int:
    """Largest divisor of ``n_steps`` not above ``sqrt(n_steps)`` (1 for a prime horizon)."""
    return next(d for d in range(math.isqrt(n_steps), 0, -1) if n_steps % d == 0)


def _read(buf, off, fractional):
    return _delays.read_fractional(buf, off) if fractional else _delays.read(buf, off)


def _run(ops, cfg):
    """The scan over time on batch-last operands (batch ``B`` = ``x_init.shape[-1]``)."""
    plant_b, ctrl_b, act_b, x_init, w_b, in_off, st_off, bounds_b = ops
    dt, n_steps, dtype = cfg["dt"], cfg["n_steps"], cfg["dtype"]
    in_var, st_var, fractional_delay = cfg["in_var"], cfg["st_var"], cfg["fractional"]
    save_every, remat, unroll = cfg["save_every"], cfg["remat"], cfg["unroll"]
    divergence_bound = cfg["bound"]
    B = x_init.shape[-1]
    in_cap, st_cap = cfg["in_cap"], cfg["st_cap"]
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
    w_next_b = jnp.concatenate([w_b[1:], w_b[-1:]], axis=0) if cfg["foh"] else None

    xs = dict(k=jnp.arange(n_steps, dtype=jnp.int32), w=w_b)
    if w_next_b is not None:
        xs["w_next"] = w_next_b
    if in_var:
        xs["in_off"] = in_off
    if st_var:
        xs["st_off"] = st_off

    def body(carry, xk):
        x, cs, ubuf, xbuf, acc = carry
        k = xk["k"]
        t = k.astype(dtype) * dt
        cs, u_cmd = ctrl_b.step(cs, x, t)
        if ubuf is not None:
            ubuf = _delays.push(ubuf, u_cmd)
            u_del = _read(ubuf, xk["in_off"] if in_var else in_off, fractional_delay)
        else:
            u_del = u_cmd
        u = act_b(u_del) if act_b is not None else u_del
        wk = jnp.broadcast_to(xk["w"], (xk["w"].shape[0], B))
        x_del = None
        if xbuf is not None:
            xbuf = _delays.push(xbuf, x)
            x_del = _read(xbuf, xk["st_off"] if st_var else st_off, fractional_delay)
        z = plant_b.outputs(x, u, wk)
        x_next = plant_b.step(
            x, u, wk, t,
            w_next=None if w_next_b is None else jnp.broadcast_to(xk["w_next"], wk.shape),
            x_delayed=x_del)
        alive = ~acc["diverged"]
        # one reduction catches both: NaN fails every comparison, inf exceeds the bound
        ok = jnp.abs(x_next[0]) <= divergence_bound
        for i in range(1, x_next.shape[0]):  # row-wise: fuses with the update (no reduce)
            ok = ok & (jnp.abs(x_next[i]) <= divergence_bound)
        bad = ~ok
        # a non-finite z can only come with a non-finite x_next: that sample is flagged now
        # and summary() reports it as unstable, whatever its sums hold
        zc = jnp.where(alive, z, 0.0)
        acc = dict(
            sum_sq=acc["sum_sq"] + zc * zc,
            peak=jnp.maximum(acc["peak"], jnp.abs(zc)),
            n_viol=acc["n_viol"] + (jnp.abs(zc) > bounds_b).astype(jnp.int32),
            diverged=acc["diverged"] | bad,
            diverged_at=jnp.where(alive & bad, k, acc["diverged_at"]),
        )
        x_next = jnp.where(acc["diverged"][None, :], x, x_next)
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
    return carry[-1], zs, us, xs_saved


@functools.partial(jax.jit, static_argnums=(1, 2))
def _run_compiled(ops, cfg_items, block):
    cfg = dict(cfg_items)
    if block:
        return _run_blocked(ops, cfg, ops[3].shape[-1], block)
    return _run(ops, cfg)


def _run_blocked(ops, cfg, B, bs):
    """:func:`_run` over blocks of ``bs`` samples in sequence (``lax.map``).

    A block's per-sample matrices stay in cache for the whole horizon, where one pass over a
    batch of thousands streams them from memory at every step. Per-sample operands are
    recognised by a trailing axis of length ``B``; they are padded (repeating the last
    sample) to a multiple of ``bs``, split, and the padding is dropped afterwards.
    """
    leaves, treedef = jax.tree_util.tree_flatten(ops)
    per = [hasattr(a, "shape") and a.ndim >= 1 and a.shape[-1] == B for a in leaves]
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
    out = jax.lax.map(jax.checkpoint(one) if cfg["remat"] else one, mapped)
    merge = lambda a: jnp.moveaxis(a, 0, -2).reshape(a.shape[1:-1] + (nb * bs,))[..., :B]  # noqa: E731
    return jax.tree_util.tree_map(merge, out)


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
    fractional_delay: bool = False,
    delay_capacity: int | None = None,
    disturbance_hold: str = "zoh",
    save_every: int = 0,
    save_states: bool = False,
    divergence_bound: float = 1e3,
    dtype=None,
    unroll: int = 1,
    remat: bool = False,
    block_size: int | None = None,
) -> SimResult:
    """Simulate a sampled-data loop; see the module docstring for the step order.

    Args:
        plant: a continuous :class:`~jaxsusp.plants.LinearPlant` (discretised here, exact
            ZOH at ``dt``), a :class:`~jaxsusp.discretize.DiscretePlant`, or a nonlinear plant
            with ``dt``, ``bounds``, ``output_names``, ``n_states``, ``batch_shape`` and
            batch-last ``step(x, u, w, t, w_next=None, x_delayed=None)`` / ``outputs(x, u, w)``
            methods (for example :class:`jaxsusp.lateral.SingleTrack`).
        controller: a controller of :mod:`jaxsusp.controllers` (pure ``init``/``step``).
        w: disturbance samples, ``(n_steps, q)`` shared by the batch or ``S + (n_steps, q)``
            per sample [m/s road velocity, or rad driver steering].
        dt: step [s]; required for a continuous plant.
        x0: initial state ``(n,)`` or ``S + (n,)``; zeros by default.
        input_delay: ``None``, seconds (float or per-sample array ``S``), or a process of
            :mod:`jaxsusp.delays`; the actuator sees ``u(t - tau)``.
        state_delay: the same for a state delay (``plant.A_d x(t - tau)``); the history
            before ``t = 0`` is ``x0``.
        actuator: saturation and effectiveness applied to the delayed command.
        key: ``jax.random`` key for stochastic delay processes.
        fractional_delay: interpolate between neighbouring buffer slots (differentiable in
            the delay) instead of rounding the delay to whole steps.
        delay_capacity: ring-buffer size (slots); by default the smallest that fits.
        disturbance_hold: ``"zoh"`` or ``"foh"`` (linear plants).
        save_every: keep every ``save_every``-th sample of ``z``, ``u`` (and ``x`` when
            ``save_states``); 0 keeps metrics only (memory ``O(B)``, not ``O(B n_steps)``).
        divergence_bound: ``|x_i|`` above this (state units, m, m/s, rad) counts as divergence.
        dtype: computation dtype (``jnp.float32`` for speed); default float64.
        unroll: ``lax.scan`` unroll factor.
        remat: checkpoint the scan in chunks (of ``save_every`` steps, or about
            ``sqrt(n_steps)``) so that reverse-mode gradients need memory
            ``O(sqrt(n_steps) B)`` rather than ``O(n_steps B)``, at the price of one more
            forward pass.
        block_size: run the batch in blocks of this many samples, one after the other, so
            each block's matrices stay in cache (about 2x faster on CPU for thousands of
            samples, same results). Per-sample operands are recognised by their trailing batch
            axis, so no shared parameter may have an axis as long as the batch.
    """
    if isinstance(plant, LinearPlant):
        if dt is None:
            raise ValueError("dt (s) is required to discretise a continuous plant")
        if plant.A_d is None and state_delay is not None:
            raise ValueError("state_delay given but the plant has no A_d")
        plant = discretize(plant, dt, disturbance_hold=disturbance_hold)
    dt = float(plant.dt if dt is None else dt)
    if isinstance(plant, DiscretePlant) and abs(plant.dt - dt) > 1e-15:
        raise ValueError(f"dt={dt} differs from the discrete plant's dt={plant.dt}")
    if isinstance(plant, DiscretePlant) and state_delay is not None and plant.Gamma_d is None:
        raise ValueError("state_delay given but the plant has no state-delay matrix")
    if int(save_every) < 0:
        raise ValueError(f"save_every must be >= 0, got {save_every}")

    S = _plant_batch_shape(plant)
    w = w if isinstance(w, jax.core.Tracer) else np.asarray(w)
    if w.ndim < 2:
        raise ValueError(f"w must have shape (n_steps, q) or S + (n_steps, q), got {w.shape}")
    if w.ndim > 2:
        S = tuple(jnp.broadcast_shapes(S, w.shape[:-2]))
    for name, obj in (("x0", x0),):
        if obj is not None and jnp.ndim(obj) > 1:
            S = tuple(jnp.broadcast_shapes(S, jnp.shape(obj)[:-1]))
    for d in (input_delay, state_delay):
        if isinstance(d, _delays.PerSample) or (
            d is not None and not isinstance(d, (_delays.Fixed, _delays.TimeVarying,
                                                 _delays.BernoulliTwoInterval,
                                                 _delays.MarkovChain)) and jnp.ndim(d) > 0):
            secs = d.seconds if isinstance(d, _delays.PerSample) else d
            S = tuple(jnp.broadcast_shapes(S, jnp.shape(secs)))
    B = math.prod(S)
    n_steps = int(w.shape[-2])
    if save_every and n_steps % int(save_every):
        raise ValueError(f"n_steps={n_steps} must be a multiple of save_every={save_every}")
    if not jnp.issubdtype(w.dtype, jnp.floating) or (
        not isinstance(w, jax.core.Tracer) and not np.all(np.isfinite(np.asarray(w)))
    ):
        raise ValueError("w must be a finite floating-point array")

    dtype = jnp.dtype(dtype or jnp.result_type(float))
    cast = lambda tree: jax.tree_util.tree_map(  # noqa: E731
        lambda a: a.astype(dtype) if hasattr(a, "dtype") and jnp.issubdtype(a.dtype, jnp.floating)
        else a, tree)

    plant_b = cast(batch_last(plant, S))
    ctrl_b = cast(batch_last(controller, S))
    act_b = cast(batch_last(actuator, S)) if actuator is not None else None
    n = plant_b.Phi.shape[0] if isinstance(plant_b, DiscretePlant) else plant.n_states
    x_init = jnp.zeros((n, B), dtype) if x0 is None else jnp.broadcast_to(
        _to_batch_last(jnp.asarray(x0, dtype), S, 1), (n, B))
    w_b = _to_batch_last(w, S, 2).astype(dtype) if w.ndim > 2 else w.astype(dtype)[..., None]
    # w_b: (n_steps, q, B or 1)
    keys = (None, None) if key is None else tuple(jax.random.split(key))
    in_off, in_var, in_cap = _delay_setup(input_delay, dt, n_steps, S, keys[0], fractional_delay,
                                          delay_capacity, "input_delay")
    st_off, st_var, st_cap = _delay_setup(state_delay, dt, n_steps, S, keys[1], fractional_delay,
                                          delay_capacity, "state_delay")
    if in_off is not None and fractional_delay:
        in_off = in_off.astype(dtype)
    if st_off is not None and fractional_delay:
        st_off = st_off.astype(dtype)

    bounds_b = jnp.broadcast_to(
        plant_b.bounds if plant_b.bounds.ndim > 1 else plant_b.bounds[:, None],
        (plant_b.bounds.shape[0], B)).astype(dtype)
    ops = (plant_b, ctrl_b, act_b, x_init, w_b, in_off, st_off, bounds_b)
    cfg = dict(dt=dt, n_steps=n_steps, in_var=in_var, st_var=st_var, in_cap=in_cap,
               st_cap=st_cap, fractional=fractional_delay, foh=disturbance_hold == "foh",
               save_every=int(save_every), remat=remat, unroll=unroll,
               bound=divergence_bound, dtype=dtype)
    # one compiled loop per configuration and operand shapes: an eager call would trace and
    # compile the scan body afresh every time (a new closure each call)
    acc, zs, us, xs_saved = _run_compiled(ops, tuple(sorted(cfg.items())),
                                          int(block_size) if block_size and B > block_size
                                          else 0)

    back = lambda a: _from_batch_last(a, S)  # noqa: E731
    res = SimResult(
        sum_sq=back(acc["sum_sq"]),
        peak=back(acc["peak"]),
        n_violations=back(acc["n_viol"]),
        bounds=back(bounds_b),
        diverged=back(acc["diverged"]),
        diverged_at=back(acc["diverged_at"]),
        n_steps=n_steps,
        dt=dt,
        output_names=tuple(getattr(plant, "output_names", ())),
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
