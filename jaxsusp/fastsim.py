"""Compiled CPU kernel for every linear sampled-data loop :func:`jaxsusp.simulate.simulate` runs.

A linear plant (a :class:`~jaxsusp.plants.LinearPlant`, discretised, or a
:class:`~jaxsusp.discretize.DiscretePlant`; zero-order hold of ``w``) closed by a static
linear law (any :class:`~jaxsusp.protocols.LinearController`: state feedback, output feedback
on measured rows, per-sample gains, fuzzy gains scheduled by a plant parameter) with any
input delay and any state delay (none, fixed, per-sample, time-varying, Bernoulli, Markov;
whole steps; the state's history before t = 0 is ``x0``), saturation and actuator
effectiveness (shared or per sample), shared or per-sample disturbances and online metrics
only is run by ``simulate`` in C++
(``jaxsusp/_kernels/lti_sim.cc``) through the XLA FFI when the kernel is available
(:func:`available`), and by ``lax.scan`` otherwise: the same loop, the same step order, the
same :class:`~jaxsusp.simulate.SimResult`, agreeing to rounding (tested to 1e-10 in float64).
``simulate(..., engine="scan")`` or ``engine="kernel"`` forces a path
(:class:`~jaxsusp.options.Execution`). A Bernoulli delay with one key per sample is generated
by the kernel as it runs, from each sample's key with ``jax.random``'s threefry and the
arithmetic of :mod:`jaxsusp.delays` (the same offsets, memory O(B); checked against the
array path once per machine); other delays drawn at random are drawn in Python exactly as
for the scan and streamed to the kernel as offsets (``(n_steps, B)`` int32).

Blocks of samples run the whole horizon with their matrices in L1 and their states in vector
registers; the lane width follows the machine the kernel is built on (64-byte vectors with
AVX-512, 32 with AVX/AVX2, 16 on SSE2 and ARM NEON: :func:`vector_bytes`), and the blocks are
split over CPU threads.

The kernel is built on first use with the system C++ compiler (``$CXX`` or ``g++``, flags
``-O3 -march=native``) into ``$JAXSUSP_CACHE`` (default ``~/.cache/jaxsusp``), keyed by the
source, the compiler and the jaxlib version. Without a compiler ``simulate`` says so once on
stderr and uses ``lax.scan``.

Reverse mode: gradients of ``sum_sq`` (RMS values) and ``peak`` with respect to the gain
(and so to anything the gain is computed from: rule gains, measured-row gains) run the
adjoint kernel (the forward pass storing states and delayed commands, then the adjoint
recursion backwards in time; a peak's gradient flows to the step where it was first reached;
a diverged sample's gradient is NaN). Any other gradient (plant parameters, the road, the
actuator, ``x0``) is computed by reverse mode through the ``lax.scan`` loop on the same
operands, so every gradient ``simulate`` offered before is still there. Forward mode
(``jax.jvp``, ``jax.jacfwd``) and ``jax.vmap`` over ``simulate`` take the ``lax.scan`` path.
"""
from __future__ import annotations

import ctypes
import functools
import hashlib
import math
import os
import shutil
import subprocess
import tempfile
import threading
from pathlib import Path
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from jaxsusp.discretize import DiscretePlant
from jaxsusp.plants import LinearPlant
from jaxsusp import stability

__all__ = ["available", "simulate_lti", "KernelUnavailable", "vector_bytes", "kernel_misfit"]

_SRC = Path(__file__).resolve().parent / "_kernels" / "lti_sim.cc"
# built into the same library: jax.random's threefry bits for many keys (jaxsusp.delays)
_SRCS = (_SRC, _SRC.with_name("threefry.cc"))
_HEADERS = (_SRC.with_name("threefry.h"),)
_PAD = 16  # the batch is padded to a multiple of this (the kernel's kBatchMultiple)
_TARGETS = {jnp.dtype(jnp.float32): "jaxsusp_lti_sim_f32",
            jnp.dtype(jnp.float64): "jaxsusp_lti_sim_f64"}
_DRAWS = {(kind, bits): f"jaxsusp_threefry_{kind}{bits}"
          for kind in ("uniform", "bernoulli") for bits in (32, 64)}
_LOCK = threading.Lock()
_STATE: dict = {}


class KernelUnavailable(RuntimeError):
    """The C++ kernel could not be built or loaded (no compiler, or it failed)."""


def _compiler() -> str | None:
    return os.environ.get("CXX") or shutil.which("g++") or shutil.which("c++")


def _cache() -> Path:
    """``$JAXSUSP_CACHE`` (default ``~/.cache/jaxsusp``; a per-user temporary directory where
    that is read-only): the built kernel and what was learnt about it."""
    cache = Path(os.environ.get("JAXSUSP_CACHE", Path.home() / ".cache" / "jaxsusp"))
    try:
        cache.mkdir(parents=True, exist_ok=True)
    except OSError:
        cache = Path(tempfile.gettempdir()) / f"jaxsusp-{os.getuid()}"
        cache.mkdir(parents=True, exist_ok=True)
    return cache


def _build() -> Path:
    cxx = _compiler()
    if cxx is None:
        raise KernelUnavailable("no C++ compiler found (set $CXX or install g++)")
    flags = ["-O3", "-march=native", "-std=c++17", "-shared", "-fPIC", "-pthread"]
    ver = subprocess.run([cxx, "--version"], capture_output=True, text=True).stdout
    tag = hashlib.sha256(b"\0".join([*(f.read_bytes() for f in _SRCS + _HEADERS), ver.encode(),
                                     " ".join(flags).encode(),
                                     jax.lib.__version__.encode() if hasattr(jax.lib, "__version__")
                                     else jax.__version__.encode()])).hexdigest()[:16]
    lib = _cache() / f"lti_sim_{tag}.so"
    if lib.is_file():
        return lib
    # build to a temporary name, then rename: concurrent first uses never load half a file
    fd, tmp = tempfile.mkstemp(suffix=".so", dir=lib.parent)
    os.close(fd)
    cmd = [cxx, *flags, "-I", jax.ffi.include_dir(), *map(str, _SRCS), "-o", tmp]
    r = subprocess.run(cmd, capture_output=True, text=True)
    if r.returncode != 0:
        os.unlink(tmp)
        raise KernelUnavailable(f"building {_SRC.name} failed:\n{r.stderr[-2000:]}")
    os.replace(tmp, lib)
    return lib


def _load() -> None:
    with _LOCK:
        if "error" in _STATE:
            raise KernelUnavailable(_STATE["error"])
        if "lib" in _STATE:
            return
        try:
            path = _build()
            lib = ctypes.cdll.LoadLibrary(str(path))
            lib.jaxsusp_vector_bytes.restype = ctypes.c_int
            for sym, dt in (("LtiSimF32", jnp.float32), ("LtiSimF64", jnp.float64)):
                jax.ffi.register_ffi_target(_TARGETS[jnp.dtype(dt)],
                                            jax.ffi.pycapsule(getattr(lib, sym)), platform="cpu")
            for (kind, bits), target in _DRAWS.items():
                sym = f"Threefry{kind.capitalize()}{bits}"
                jax.ffi.register_ffi_target(target, jax.ffi.pycapsule(getattr(lib, sym)),
                                            platform="cpu")
            jax.ffi.register_ffi_target("jaxsusp_bernoulli_offsets",
                                        jax.ffi.pycapsule(lib.BernoulliOffsets), platform="cpu")
        except (KernelUnavailable, OSError, AttributeError) as e:  # AttributeError: no jax.ffi
            _STATE["error"] = str(e)
            raise KernelUnavailable(str(e)) from e
        _STATE["lib"], _STATE["path"] = lib, path


def available() -> bool:
    """Whether the kernel is built and registered (builds it on the first call)."""
    try:
        _load()
    except KernelUnavailable:
        return False
    return True


def vector_bytes() -> int:
    """Bytes per lane vector the kernel was built with (64: AVX-512, 32: AVX/AVX2, 16: SSE2
    or NEON); builds it on first use. Raises :class:`KernelUnavailable` without a kernel."""
    _load()
    return int(_STATE["lib"].jaxsusp_vector_bytes())


# sizes the kernel takes (its NMAX, MMAX, QMAX, PMAX)
_LIMITS = {"n": 16, "m": 4, "q": 4, "p": 16}
_announced: list = []


def _transformed(leaf) -> bool:
    """Whether ``leaf`` is traced by forward-mode autodiff or ``vmap`` (at any depth)."""
    t = leaf
    while isinstance(t, jax.core.Tracer):
        if type(t).__name__ in ("JVPTracer", "BatchTracer"):
            return True
        t = getattr(t, "primal", getattr(t, "val", None))
    return False


def kernel_misfit(plant, controller, *, dtype, fractional: bool = False, save_every: int = 0,
                  operands=(), gain=None) -> str | None:
    """Why the loop cannot run through the kernel (a sentence), or ``None`` when it can.

    Args:
        plant: the sampled plant ``simulate`` runs (after discretisation); the loop's sizes
            are read from it.
        controller: the controller.
        dtype: computation dtype.
        fractional: interpolated delay reads.
        save_every: ``> 0`` when trajectories are saved.
        operands: pytrees whose leaves may be traced (forward mode and ``vmap`` take the
            ``lax.scan`` path).
        gain: ``controller.state_gain(n)`` when the caller has it already (else computed).
    """
    from jaxsusp.protocols import LinearController

    if not isinstance(plant, DiscretePlant):
        return f"the plant ({type(plant).__name__}) is not a linear sampled plant"
    if plant.Gamma_w1 is not None:
        return "the disturbance is held first-order (disturbance_hold='foh')"
    n, m = plant.Gamma_u.shape[-2:]
    sizes = dict(n=n, m=m, q=plant.Gamma_w.shape[-1], p=plant.C_z.shape[-2])
    if gain is None and isinstance(controller, LinearController):
        gain = controller.state_gain(n)
    if gain is None:
        return (f"the controller ({type(controller).__name__}) is not a static linear law "
                "(a LinearController whose state_gain is not None)")
    if fractional:
        return "fractional (interpolated) delay reads"
    if save_every:
        return "trajectories are saved (save_every > 0)"
    big = [f"{k} = {sizes[k]} > {lim}" for k, lim in _LIMITS.items() if sizes[k] > lim]
    if big:
        return "the loop is larger than the kernel takes (" + ", ".join(big) + ")"
    if jnp.dtype(dtype) not in _TARGETS:
        return f"dtype {jnp.dtype(dtype)} (float32 or float64 only)"
    if jax.default_backend() != "cpu":
        return f"the default backend is {jax.default_backend()}, the kernel runs on the CPU"
    if any(_transformed(a) for a in jax.tree_util.tree_leaves(operands)):
        return "forward-mode autodiff (jvp, jacfwd) or vmap over simulate"
    if not available():
        if not _announced:  # one line per process, then the scan path silently
            _announced.append(True)
            import sys
            print(f"jaxsusp: compiled kernel unavailable ({_STATE['error'].splitlines()[0]}); "
                  "simulate uses lax.scan", file=sys.stderr)
        return f"the kernel is unavailable: {_STATE['error'].splitlines()[0]}"
    return None


def _threefry_draws(key_data, n: int, dtype, p=None):
    """``jax.random.uniform(key, (n,), dtype)`` (``p`` None) or ``jax.random.bernoulli(key,
    p, (n,))`` with ``p`` of ``dtype`` for each key, computed by the kernel library:
    ``key_data`` ``(N, 2)`` uint32 (``jax.random.key_data`` of threefry2x32 keys) -> ``(n, N)``
    (time-major) ``dtype`` or bool, under JAX's partitionable threefry (the caller checks that
    flag, and :mod:`jaxsusp.delays` compares a sample with ``jax.random`` before relying on
    it). Call only after :func:`available` returned True."""
    bits = jnp.finfo(dtype).bits
    kind = "uniform" if p is None else "bernoulli"
    out = jax.ShapeDtypeStruct((n, key_data.shape[0]), jnp.dtype(dtype) if p is None else bool)
    attrs = dict(n=np.int64(n)) if p is None else dict(n=np.int64(n), p=np.float64(p))
    return jax.ffi.ffi_call(_DRAWS[(kind, bits)], out, vmap_method="sequential")(key_data,
                                                                                 **attrs)


class _Generated(NamedTuple):
    """A :class:`~jaxsusp.delays.BernoulliTwoInterval` input delay with per-sample keys that
    the kernel generates as it runs (no ``(n_steps, B)`` arrays): ``keys`` ``(B, 4)`` uint32,
    each sample's input-delay key split as the process splits it (its Bernoulli key's two
    words, then its uniform key's); the process's ``beta``, ``phi_l``, ``phi_u`` [s] and
    ``update_every`` [steps]."""

    keys: jax.Array
    beta: float
    phi_l: float
    phi_u: float
    every: int


def _generated_offsets(gen: _Generated, n_steps: int, dt: float):
    """``(n_steps, B)`` int32 offsets of ``gen``, computed by the same code as the kernel's."""
    return jax.ffi.ffi_call("jaxsusp_bernoulli_offsets",
                            jax.ShapeDtypeStruct((n_steps, gen.keys.shape[0]), jnp.int32),
                            vmap_method="sequential")(
        gen.keys, n=np.int64(n_steps), every=np.int64(gen.every), beta=np.float64(gen.beta),
        phi_l=np.float64(gen.phi_l), phi_u=np.float64(gen.phi_u), dt=np.float64(dt))


def _remembered(name: str, check) -> bool:
    """``check()`` (a bool) for this kernel build and JAX version, computed once per machine:
    the answer is kept in the cache beside the library (written atomically)."""
    key = hashlib.sha256(f"{_STATE['path'].name}|{jax.__version__}|{name}".encode()).hexdigest()
    mark = _cache() / f"fact_{key[:16]}.txt"
    try:
        return mark.read_text() == "1"
    except OSError:
        pass
    ok = bool(check())
    try:
        fd, tmp = tempfile.mkstemp(dir=mark.parent)
        with os.fdopen(fd, "w") as f:
            f.write("1" if ok else "0")
        os.replace(tmp, mark)
    except OSError:  # a read-only cache: checked again next time
        pass
    return ok


def _call(statics, ops, g_ss, g_pk, adjoint):
    """The FFI call on batch-last operands padded to whole blocks (the road batch-first and
    the delay offsets or keys unpadded, ``Br`` samples): ``(sum_sq, peak, n_viol, diverged,
    diverged_at, win, dK)``; ``dK`` only with ``adjoint`` (reverse mode for the cotangents
    ``g_ss`` of ``sum_sq`` and ``g_pk`` of ``peak``)."""
    (dtype, d, cap, div_bound, n_threads, growth, g_start, g_len, eps, n_win, step, sd, scap,
     Br, gen) = statics
    beta, lo, hi, every = gen or (0.0, 0.0, 0.0, 1)
    K, Phi, Gu, Gw, C, Du, Dw, w, bounds, umax, eff, x0, off, Gd, soff = ops
    (p, _, Bp), (m, n, _) = C.shape, K.shape
    dt = jnp.dtype(dtype)
    out_types = (jax.ShapeDtypeStruct((p, Bp), dt), jax.ShapeDtypeStruct((p, Bp), dt),
                 jax.ShapeDtypeStruct((p, Bp), jnp.int32), jax.ShapeDtypeStruct((Bp,), jnp.int32),
                 jax.ShapeDtypeStruct((Bp,), jnp.int32), jax.ShapeDtypeStruct((n_win, Bp), dt),
                 jax.ShapeDtypeStruct((m, n, Bp), dt))
    return jax.ffi.ffi_call(_TARGETS[dt], out_types, vmap_method="sequential")(
        Phi, Gu, Gw, C, Du, Dw, K, w, bounds, umax, eff, x0, off, g_ss, g_pk, Gd, soff,
        n_real=np.int64(Br), delay_steps=np.int64(d), capacity=np.int64(cap),
        st_delay_steps=np.int64(sd), st_capacity=np.int64(scap), g_beta=np.float64(beta),
        g_lo=np.float64(lo), g_hi=np.float64(hi), g_dt=np.float64(step),
        g_every=np.int64(every), div_bound=np.float64(div_bound), n_threads=np.int64(n_threads),
        adjoint=np.int64(adjoint), growth=np.int64(growth),
        g_start=np.int64(g_start), g_len=np.int64(g_len), probe_eps=np.float64(eps))


def _reference(statics, *ops):
    """``(sum_sq, peak)`` of the same loop through :func:`jaxsusp.simulate.simulate`'s
    ``lax.scan`` on the kernel's operands: the reverse mode of every gradient the adjoint
    kernel does not cover."""
    from jaxsusp import simulate as sim
    from jaxsusp.controllers import Actuator, StateFeedback

    dtype, d, cap, div_bound, _, _, _, _, _, _, dt, sd, scap, _, gen = statics
    K, Phi, Gu, Gw, C, Du, Dw, w, bounds, umax, eff, x0, off, Gd, soff = ops
    Bp = x0.shape[-1]
    if d == -3:  # generated in the kernel: the same offsets as an array, for the scan
        off, d = _generated_offsets(_Generated(off, *gen), int(w.shape[-2]), dt), -1
    pad = lambda a: a if a.shape[-1] == Bp else jnp.concatenate(  # noqa: E731
        [a, jnp.broadcast_to(a[..., -1:], a.shape[:-1] + (Bp - a.shape[-1],))], -1)
    # the kernel's unpadded batch-first road and offsets -> the scan's padded batch-last ones
    w = pad(jnp.moveaxis(w, 0, -1)) if w.ndim == 3 else w[..., None]
    off, soff = pad(off), pad(soff)
    plant_b = DiscretePlant(Phi, Gu, Gw, C, Du, Dw, bounds, Gamma_d=None if sd == -2 else Gd,
                            dt=dt)
    in_off = None if (d == 0 and cap == 1) else (jnp.int32(d) if d >= 0 else off)
    st_off = None if sd == -2 else (jnp.int32(sd) if sd >= 0 else soff)
    cfg = sim._ScanConfig(
        dt=dt, n_steps=int(w.shape[0]), in_var=d < 0 and off.ndim == 2,
        st_var=sd == -1 and soff.ndim == 2, in_cap=cap if in_off is not None else 0,
        st_cap=scap if st_off is not None else 0, fractional=False, foh=False,
        save_every=0, remat=True, unroll=1, bound=div_bound, dtype=jnp.dtype(dtype),
        growth=False)
    acc, *_ = sim._run((plant_b, StateFeedback(K), Actuator(umax, eff), x0, w, in_off, st_off,
                        bounds), cfg)
    return acc["sum_sq"], acc["peak"]


@functools.partial(jax.custom_vjp, nondiff_argnums=(0,))
def _core(statics, *ops):
    g0 = jnp.zeros(ops[8].shape, ops[8].dtype)
    return _call(statics, ops, g0, g0, 0)[:6]


def _core_fwd(statics, *ops):
    # symbolic_zeros: each operand says whether it is being differentiated
    vals = tuple(a.value for a in ops)
    others = tuple(a.perturbed for a in ops[1:])
    g0 = jnp.zeros(vals[8].shape, vals[8].dtype)
    # None marks an operand that is not differentiated (a static pytree structure)
    marks = tuple(jnp.zeros(()) if o else None for o in others)
    return _call(statics, vals, g0, g0, 0)[:6], (vals, marks)


def _core_bwd(statics, res, ct):
    from jax.custom_derivatives import SymbolicZero

    vals, marks = res
    ct_ss, ct_peak = ct[0], ct[1]
    zero_ss, zero_peak = isinstance(ct_ss, SymbolicZero), isinstance(ct_peak, SymbolicZero)
    if zero_ss and zero_peak:
        return (None,) * len(vals)
    if all(mk is None for mk in marks):
        zero = jnp.zeros_like(vals[8])
        out = _call(statics, vals, zero if zero_ss else ct_ss, zero if zero_peak else ct_peak,
                    1)   # the adjoint kernel: gradient in K only
        # a diverged sample has no meaningful gradient: say so rather than return a number
        dK = jnp.where(out[3].astype(bool)[None, None, :], jnp.nan, out[6])
        return (dK,) + (None,) * (len(vals) - 1)
    # anything else (plant, road, actuator, x0): reverse mode through lax.scan
    # (the delay offsets, 12 and 14, are integers: no cotangent)
    diff = [0] + [i + 1 for i, mk in enumerate(marks) if mk is not None
                  and i + 1 not in (12, 14)]
    ss_pk = lambda *d: _reference(statics, *[d[diff.index(i)] if i in diff else v  # noqa: E731
                                            for i, v in enumerate(vals)])
    _, vjp = jax.vjp(ss_pk, *[vals[i] for i in diff])
    cts = vjp((jnp.zeros_like(vals[8]) if zero_ss else ct_ss,
               jnp.zeros_like(vals[8]) if zero_peak else ct_peak))
    return tuple(cts[diff.index(i)] if i in diff else None for i in range(len(vals)))


_core.defvjp(_core_fwd, _core_bwd, symbolic_zeros=True)


def run_kernel(plant_b, gain, act_b, x_init, w_b, in_off, in_cap, bounds_b, *, batch_shape,
               dt: float, bound: float, dtype, growth: bool, st_off=None, st_cap: int = 0,
               n_threads: int | None = None) -> dict:
    """The loop of :func:`jaxsusp.simulate.simulate` through the kernel, on its batch-last
    operands (batch ``B = x_init.shape[-1]``).

    Args:
        plant_b: batch-last :class:`~jaxsusp.discretize.DiscretePlant` (``(n, n, B)`` or
            shared ``(n, n)`` matrices).
        gain: ``(m, n)`` shared or ``S' + (m, n)`` per-sample gain on the full state, ``S'``
            broadcasting to ``batch_shape`` (what the controller's ``state_gain`` gives).
        act_b: batch-last :class:`~jaxsusp.controllers.Actuator` or ``None``.
        x_init: ``(n, B)`` initial states.
        w_b: ``(T, q)`` shared or ``(B, T, q)`` per-sample disturbance (batch-first, as the
            caller has it: the kernel reads each sample's row along time; no transposed copy).
        in_off: ``None``, a scalar, ``(B,)`` or ``(T, B)`` int32 delay offsets [steps], or a
            Bernoulli delay the kernel generates (``_Generated``).
        in_cap: ring-buffer slots (0 without a delay).
        bounds_b: ``(p, B)`` output bounds.
        st_off, st_cap: the state delay's offsets (as ``in_off``; ``None``: no state delay,
            then ``plant_b.Gamma_d`` is ``None``) and ring slots.
        batch_shape: ``S``, the loop's batch shape (``prod(S) = B``).
        dt: step [s]; bound: divergence bound; dtype: float32 / float64; growth: run the
            growth probe; n_threads: CPU threads (default: the CPUs the process may use).

    Returns:
        The scan's accumulators: ``sum_sq``, ``peak``, ``n_viol`` ``(p, B)``, ``diverged``,
        ``diverged_at`` ``(B,)``, and ``win_d`` ``(W, B)`` with ``growth``.
    """
    B = x_init.shape[-1]

    def steps(o, c):  # (uniform delay or -1 for the offsets array, slots, offsets or None)
        if jnp.ndim(o) == 0 and not isinstance(o, jax.core.Tracer):
            return int(o), int(c), None
        return -1, int(c), jnp.asarray(o, jnp.int32)

    gen = None
    if isinstance(in_off, _Generated):  # -3: generated as the loop runs, from the keys
        d, cap, off = -3, int(in_cap), in_off.keys
        gen = (in_off.beta, in_off.phi_l, in_off.phi_u, in_off.every)
    else:
        d, cap, off = (0, 1, None) if in_off is None else steps(in_off, in_cap)
    sd, scap, soff = (-2, 1, None) if st_off is None else steps(st_off, st_cap)
    T = w_b.shape[-2]
    n_win, (g_start, g_len) = (stability.GROWTH_WINDOWS, stability.growth_windows(T)) \
        if growth else (1, (0, 1))
    dt_ = jnp.dtype(dtype)
    # 0: the kernel uses the CPUs it may run on (decided at run time, not compiled in)
    statics = (dt_.name, d, cap, float(bound), int(n_threads or 0), int(growth), g_start,
               g_len, stability.probe_eps(dt_), n_win, float(dt), sd, scap, B, gen)
    # the custom-VJP call stays outside the compiled layout programs: inside a jit that is
    # differentiated, its forward would be traced twice with different residual structures
    # the road and the delay offsets go to the kernel as they are (unpadded): through a
    # compiled program they would be copied (hundreds of MB for a sweep's per-sample roads)
    K, mats, bnds, umax, eff, x0, Gd = _kernel_operands(statics, plant_b, gain, act_b, x_init,
                                                        bounds_b, tuple(batch_shape))
    w_k = jnp.asarray(w_b, dt_)
    offsets = lambda o: jnp.zeros((1,), jnp.int32) if o is None else (  # noqa: E731
        jnp.broadcast_to(o, (B,)) if o.ndim == 0 else o)
    out = _core(statics, K, *mats, w_k, bnds, umax, eff, x0, offsets(off), Gd, offsets(soff))
    return _kernel_results(out, B, bool(growth))


@functools.partial(jax.jit, static_argnums=(1, 2))
def _kernel_results(out, B, growth):
    ss, pk, nv, dv, da, win = out
    acc = dict(sum_sq=ss[:, :B], peak=pk[:, :B], n_viol=nv[:, :B],
               diverged=dv[:B].astype(bool), diverged_at=da[:B])
    if growth:
        acc["win_d"] = win[:, :B]
    return acc


@functools.partial(jax.jit, static_argnums=(0, 6))
def _kernel_operands(statics, plant_b, gain, act_b, x_init, bounds_b, S):
    """:func:`run_kernel`'s layout work on the small operands (padding to whole blocks,
    batch-last broadcasting) as one compiled program per configuration and shapes; op by op,
    a new batch size compiled dozens of small programs. Returns ``(K, plant matrices, bounds,
    u_max, effectiveness, x0, Gamma_d)``."""
    n, m = x_init.shape[0], plant_b.Gamma_u.shape[1]
    B = math.prod(S)
    Bp = -(-B // _PAD) * _PAD
    dt_ = jnp.dtype(statics[0])

    def lanes(a, event):
        """``event`` or ``event + (B,)`` -> ``event + (Bp,)``, the padding repeating the last
        sample (sliced off afterwards)."""
        a = jnp.asarray(a, dt_)
        a = jnp.broadcast_to(a if a.ndim > len(event) else a[..., None], tuple(event) + (B,))
        return a if Bp == B else jnp.concatenate(
            [a, jnp.broadcast_to(a[..., -1:], tuple(event) + (Bp - B,))], -1)

    mats = tuple(lanes(getattr(plant_b, f), getattr(plant_b, f).shape[:2])
                 for f in ("Phi", "Gamma_u", "Gamma_w", "C_z", "D_zu", "D_zw"))
    gain = jnp.asarray(gain)
    if gain.ndim > 2:  # S' + (m, n) -> (m, n, B)
        gain = jnp.broadcast_to(gain, S + gain.shape[-2:]).reshape((B,) + gain.shape[-2:])
        gain = jnp.moveaxis(gain, 0, -1)
    K = lanes(gain, gain.shape[:2])
    if act_b is None:
        umax, eff = jnp.full((m, Bp), jnp.inf, dt_), jnp.ones((m, Bp), dt_)
    else:
        from jaxsusp.pytree import batched_field

        umax, eff = (lanes(jnp.broadcast_to(batched_field(act_b, f), (m, B)), (m,))
                     for f in ("u_max", "effectiveness"))
    Gd = jnp.zeros((1, 1, 1), dt_) if plant_b.Gamma_d is None else lanes(
        plant_b.Gamma_d, plant_b.Gamma_d.shape[:2])
    return K, mats, lanes(bounds_b, bounds_b.shape[:1]), umax, eff, lanes(x_init, (n,)), Gd


def simulate_lti(plant, K, w, *, dt: float | None = None, input_delay=0.0,
                 u_max: float = math.inf, divergence_bound: float = 1e3, dtype=jnp.float32,
                 n_threads: int | None = None, stability_test: str = "auto",
                 delay_rounding: str = "exact", key=None):
    """Batched closed loop ``u = K x`` through the compiled kernel (CPU).

    :func:`jaxsusp.simulate.simulate` with ``controllers.StateFeedback(K)``,
    ``actuator=controllers.actuator(u_max)`` and ``engine="kernel"`` (so an error, not the
    scan, when the loop does not fit); ``simulate`` itself picks the kernel for every loop
    that fits, so this function is a shortcut, not a different loop.

    Args:
        plant: :class:`~jaxsusp.plants.LinearPlant` (then give ``dt``) or
            :class:`~jaxsusp.discretize.DiscretePlant`, batch shape ``(B,)`` or unbatched;
            zero-order hold of ``w``, no state delay.
        K: ``(m, n)`` shared or ``(B, m, n)`` per-sample gain [SI].
        w: ``(T, q)`` disturbance shared by all samples or ``(B, T, q)`` per sample [SI].
        dt: sampling period [s] (required with a continuous plant).
        input_delay: delay of the command: seconds (a float or ``(B,)`` per sample) or a
            process of :mod:`jaxsusp.delays` (then give ``key`` if it is random); below the
            horizon, whole steps unless ``delay_rounding="nearest"``.
        u_max: symmetric saturation of every input [N or rad], ``> 0`` (``inf``: none).
        divergence_bound: ``|x_i|`` above it marks the sample diverged (state units).
        dtype: ``float32`` or ``float64``.
        n_threads: CPU threads (default: the CPUs the process may use).
        stability_test: as in ``simulate`` (``"auto"``, ``"growth"``, ``"trajectory"``).
        delay_rounding: ``"exact"`` (default) or ``"nearest"``, as in ``simulate``.
        key: randomness of a stochastic delay process, as in ``simulate``.

    Returns:
        :class:`~jaxsusp.simulate.SimResult` with ``sum_sq``, ``peak``, ``n_violations``,
        ``bounds`` ``S + (p,)``, ``diverged``, ``diverged_at`` ``S`` (``S = (B,)``, or
        ``()`` for an unbatched plant, gain and road); no trajectories.

    Raises:
        KernelUnavailable: the kernel could not be built (no compiler).
        ValueError: bad shapes or ranges (named), or a loop the kernel does not take.
    """
    from jaxsusp import controllers
    from jaxsusp.options import Execution
    from jaxsusp.simulate import simulate

    _load()
    if isinstance(plant, LinearPlant) and plant.A_d is not None:
        raise ValueError("simulate_lti has no state delay: plant.A_d must be None")
    if not isinstance(plant, (LinearPlant, DiscretePlant)):
        raise TypeError(f"plant must be a LinearPlant or DiscretePlant, got {type(plant)}")
    # u_max, the delay, w and dtype are checked by actuator() and simulate, with their names
    return simulate(plant, controllers.StateFeedback(jnp.asarray(K)), w, dt=dt,
                    input_delay=input_delay, actuator=controllers.actuator(u_max),
                    delay_rounding=delay_rounding, divergence_bound=divergence_bound,
                    stability_test=stability_test, key=key,
                    execution=Execution(dtype=dtype, engine="kernel", threads=n_threads))
