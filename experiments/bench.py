"""Simulator benchmark: jaxsusp vs a NumPy loop vs per-sample scipy, side by side in one run.

The workload: the half car with per-sample matrices (sprung mass sampled in
``[454.5, 555.5]`` kg), a 20 ms input delay, actuator saturation at 1500 N and a class-B ISO
road at 12.5 m/s (rear wheel lagged by (a + b)/v), 10 s at 1 kHz, online metrics only.
Every implementation runs the same sampled-data loop (exact ZOH per sample): jaxsusp's
``lax.scan`` simulator, the compiled kernel :func:`jaxsusp.fastsim.simulate_lti` (when a C++
compiler is available), NumPy and scipy; the NumPy and scipy baselines run fewer steps and are
reported per sample-step, which is what they scale by.

Prints sample-steps per second and the ratios, the gradient's time and memory relative to
the forward pass, and the scaling exponents in batch and horizon. ``--json FILE`` writes the
records (keys: impl, dtype, batch, steps, devices, sample_steps_per_s, and for gradients
grad_over_forward, plus memory figures).
"""
from __future__ import annotations

import os
import time

import jax
import jax.numpy as jnp
import numpy as np

from jaxsusp import controllers, delays, fastsim, metrics, presets, roads
from jaxsusp.discretize import discretize
from jaxsusp.options import Execution
from jaxsusp.simulate import simulate

DT = 1e-3
DELAY = 0.02
U_MAX = 1500.0
K_BENCH = np.zeros((2, 8))
K_BENCH[0, 2] = K_BENCH[1, 3] = -2500.0  # skyhook-like body-velocity feedback [N s/m]


def _workload(batch: int, steps: int, seed: int = 0):
    key = jax.random.PRNGKey(seed)
    ms = jax.random.uniform(key, (batch,), minval=500 / 1.1, maxval=500 / 0.9)
    prm = presets.PRESETS["halfcar_liu2020"].params
    w = np.asarray(roads.half_car_iso_road(jax.random.PRNGKey(seed + 1), DT, steps, 12.5, "B",
                                           prm["a"], prm["b"]).w)  # (steps, 2)
    return np.asarray(ms), w


BLOCK = 512  # samples per cache block (docs/performance.md)


def _kernel_fn(dtype, n_threads=None):
    """``rms_body_acc (B,)`` of the workload through :func:`jaxsusp.fastsim.simulate_lti`
    (the compiled C++ loop through the XLA FFI), ``f(K, plant, w)`` with the plant already
    discretised (:func:`_kernel_plant`)."""
    def f(K, plant, w):
        res = fastsim.simulate_lti(plant, K, w, input_delay=DELAY, u_max=U_MAX, dtype=dtype,
                                   n_threads=n_threads, stability_test="trajectory")
        return metrics.summary(res)["rms_body_acc"]

    return f


def _kernel_plant(ms):
    return discretize(presets.build("halfcar_liu2020", ms=jnp.asarray(ms)), DT)


def bench_kernel(batch, steps, dtype, n_threads=None):
    """The kernel on the same workload; the plant is discretised outside the timing (the jax
    path does it inside, a negligible part of its time)."""
    ms, w = _workload(batch, steps)
    t = _time(jax.jit(_kernel_fn(dtype, n_threads)), jnp.asarray(K_BENCH, dtype),
              _kernel_plant(ms), jnp.asarray(w, dtype))
    return batch * steps / t


def bench_kernel_grad(batch, steps, dtype):
    """``value_and_grad`` in K through the kernel's adjoint, against its own forward."""
    ms, w = _workload(batch, steps)
    loss = lambda *a: jnp.mean(_kernel_fn(dtype)(*a))  # noqa: E731
    args = (jnp.asarray(K_BENCH, dtype), _kernel_plant(ms), jnp.asarray(w, dtype))
    t_f = _time(jax.jit(loss), *args)
    t_g = _time(jax.jit(jax.value_and_grad(loss)), *args)
    return dict(t_forward=t_f, t_grad=t_g, grad_over_forward=t_g / t_f)


def _jax_fn(dtype, remat=False, block_size=BLOCK):
    """The ``lax.scan`` path (``engine="scan"``: ``simulate`` would pick the kernel)."""
    def loss(K, ms, w):
        plant = presets.build("halfcar_liu2020", ms=ms)
        res = simulate(plant, controllers.StateFeedback(K), w, dt=DT, input_delay=DELAY,
                       actuator=controllers.actuator(U_MAX),
                       stability_test="trajectory",
                       execution=Execution(dtype=dtype, remat=remat, block_size=block_size,
                                           engine="scan"))
        return metrics.summary(res)["rms_body_acc"]

    return loss


def _sharded(fn, n_devices):
    """``fn(K, ms, w)`` with the sample axis of ``ms`` split over ``n_devices`` devices (one
    per CPU core when XLA_FLAGS forces several host devices)."""
    if n_devices == 1:
        return jax.jit(fn), lambda ms: ms
    from jax.sharding import NamedSharding, PartitionSpec as P

    mesh = jax.sharding.Mesh(np.asarray(jax.devices()[:n_devices]), ("batch",))
    f = jax.jit(jax.shard_map(fn, mesh=mesh, in_specs=(P(), P("batch"), P()),
                              out_specs=P("batch"), check_vma=False))
    return f, lambda ms: jax.device_put(ms, NamedSharding(mesh, P("batch")))


def _time(f, *args, repeat=3):
    jax.block_until_ready(f(*args))  # compile
    best = np.inf
    for _ in range(repeat):
        t0 = time.perf_counter()
        jax.block_until_ready(f(*args))
        best = min(best, time.perf_counter() - t0)
    return best


def bench_jax(batch, steps, dtype, n_devices=1, block_size=BLOCK):
    ms, w = _workload(batch, steps)
    f, put = _sharded(_jax_fn(dtype, block_size=block_size), n_devices)
    t = _time(f, jnp.asarray(K_BENCH, dtype), put(jnp.asarray(ms)), jnp.asarray(w, dtype))
    return batch * steps / t


def bench_grad(batch, steps, dtype):
    ms, w = _workload(batch, steps)
    args = (jnp.asarray(K_BENCH, dtype), jnp.asarray(ms), jnp.asarray(w, dtype))
    fwd = jax.jit(lambda *a: jnp.mean(_jax_fn(dtype)(*a)))
    vg = jax.jit(jax.value_and_grad(lambda *a: jnp.mean(_jax_fn(dtype, remat=True)(*a))))
    t_f, t_g = _time(fwd, *args), _time(vg, *args)
    mem = lambda f: f.lower(*args).compile().memory_analysis().temp_size_in_bytes  # noqa: E731
    return dict(t_forward=t_f, t_grad=t_g, grad_over_forward=t_g / t_f,
                forward_temp_bytes=int(mem(fwd)), grad_temp_bytes=int(mem(vg)))


def _numpy_matrices(ms):
    from scipy.linalg import expm

    plant = presets.build("halfcar_liu2020", ms=jnp.asarray(ms))
    A, Bu, Bw = (np.asarray(a) for a in (plant.A, plant.B_u, plant.B_w))
    n, m, q = 8, 2, 2
    M = np.zeros((len(ms), n + m + q, n + m + q))
    M[:, :n, :n], M[:, :n, n:n + m], M[:, :n, n + m:] = A, Bu, Bw
    E = np.stack([expm(Mi * DT) for Mi in M])
    return E[:, :n, :n], E[:, :n, n:n + m], E[:, :n, n + m:], plant


def bench_numpy(batch, steps, dtype=np.float64):
    """Vectorised over the batch (einsum), Python loop over time, same loop as jaxsusp."""
    ms, w = _workload(batch, steps)
    Phi, Gu, Gw, plant = _numpy_matrices(ms)
    Phi, Gu, Gw, w = (a.astype(dtype) for a in (Phi, Gu, Gw, w))
    C1 = np.asarray(plant.C_z)[:, 0].astype(dtype)  # body_acc rows (B, 8)
    D1 = np.asarray(plant.D_zu)[:, 0].astype(dtype)
    K = K_BENCH.astype(dtype)
    d = int(round(DELAY / DT))
    t0 = time.perf_counter()
    x = np.zeros((batch, 8), dtype)
    buf = np.zeros((d + 1, batch, 2), dtype)
    ss = np.zeros(batch, dtype)
    for k in range(steps):
        buf[k % (d + 1)] = x @ K.T
        u = np.clip(buf[(k - d) % (d + 1)] if k >= d else 0.0 * buf[0], -U_MAX, U_MAX)
        z = np.einsum("bj,bj->b", C1, x) + np.einsum("bj,bj->b", D1, u)
        ss += z * z
        x = (np.einsum("bij,bj->bi", Phi, x) + np.einsum("bij,bj->bi", Gu, u)
             + np.einsum("bij,j->bi", Gw, w[k]))
    t = time.perf_counter() - t0
    return batch * steps / t, np.sqrt(ss / steps)


def bench_scipy(batch, steps):
    """Per-sample ``scipy.signal.dlsim`` of the sampled delayed closed loop (linear: the
    saturation is not active for this gain on a class-B road; checked against jaxsusp)."""
    from scipy import signal

    ms, w = _workload(batch, steps)
    Phi, Gu, Gw, plant = _numpy_matrices(ms)
    d = int(round(DELAY / DT))
    n, m = 8, 2
    t0 = time.perf_counter()
    out = []
    for i in range(batch):
        N = n + d * m
        Acl = np.zeros((N, N))
        Acl[:n, :n] = Phi[i]
        Acl[:n, n + (d - 1) * m:] = Gu[i]
        Acl[n:n + m, :n] = K_BENCH
        for j in range(1, d):
            Acl[n + j * m:n + (j + 1) * m, n + (j - 1) * m:n + j * m] = np.eye(m)
        Bcl = np.zeros((N, 2))
        Bcl[:n] = Gw[i]
        Ccl = np.zeros((1, N))
        Ccl[0, :n] = np.asarray(plant.C_z)[i, 0]
        Ccl[0, n + (d - 1) * m:] = np.asarray(plant.D_zu)[i, 0]
        _, y, _ = signal.dlsim((Acl, Bcl, Ccl, np.zeros((1, 2)), DT), w)
        out.append(np.sqrt(np.mean(y[:, 0] ** 2)))
    t = time.perf_counter() - t0
    return batch * steps / t, np.array(out)


# --------------------------------------------------------------------------------------
# the user's workload: what a sweep through the public API runs, against a plain C loop

USER_DELAY = delays.BernoulliTwoInterval(0.5, 0.01, 0.04)  # seconds, drawn per step
"""The user workload's network delay: per step and per sample (own key), 10-40 ms."""


def _user_inputs(batch: int, steps: int, seed: int = 0):
    """Sprung masses ``(B,)`` [kg], one class-C ISO road per sample ``(B, T, 2)`` [m/s]
    (float32) and per-sample delay keys ``(B,)``."""
    k_ms, k_road, k_delay = jax.random.split(jax.random.key(seed), 3)
    ms = jax.random.uniform(k_ms, (batch,), minval=454.5, maxval=555.5)
    prm = presets.PRESETS["halfcar_liu2020"].params
    w = roads.half_car_iso_road(jax.random.split(k_road, batch), DT, steps, 12.5, "C",
                                prm["a"], prm["b"]).w
    return ms, jnp.asarray(w, jnp.float32), jax.random.split(k_delay, batch)


def _user_simulate(K, ms, w, keys, engine="auto", stability_test="auto"):
    """The documented call: per-sample half cars, the per-sample Bernoulli delay, per-sample
    roads, 1500 N saturation, float32."""
    plant = presets.build("halfcar_liu2020", ms=ms)
    return simulate(plant, controllers.StateFeedback(K), w, dt=DT, input_delay=USER_DELAY,
                    key=keys, delay_rounding="nearest", actuator=controllers.actuator(U_MAX),
                    stability_test=stability_test,
                    execution=Execution(dtype=jnp.float32, engine=engine))


def bench_user(batch, steps, engine, stability_test="auto"):
    """``simulate`` on the user workload: the first call's time (everything a new
    configuration costs: discretisation, delay draws, compilation) and the throughput of the
    best of two further calls."""
    ms, w, keys = _user_inputs(batch, steps)
    K = jnp.asarray(K_BENCH, jnp.float32)
    first, best, ss = _first_and_best(lambda: jax.block_until_ready(
        _user_simulate(K, ms, w, keys, engine, stability_test).sum_sq))
    return dict(first_call_s=first, rate=batch * steps / best, sum_sq=np.asarray(ss))


def _first_and_best(run, repeat: int = 2):
    """``(first call [s], best of repeat further calls [s], the first call's result)``."""
    t0 = time.perf_counter()
    out = run()
    first = time.perf_counter() - t0
    best = np.inf
    for _ in range(repeat):
        t0 = time.perf_counter()
        run()
        best = min(best, time.perf_counter() - t0)
    return first, best, out


def _c_reference():
    """The C loop of ``jaxsusp/_kernels/bench_ref.c``, built here with the system C compiler
    (``-O3 -march=native -fopenmp``; without OpenMP if that fails); ``None`` without one."""
    import ctypes
    import hashlib
    import shutil
    import subprocess
    import tempfile
    from pathlib import Path

    src = Path(fastsim.__file__).resolve().parent / "_kernels" / "bench_ref.c"
    cc = os.environ.get("CC") or shutil.which("gcc") or shutil.which("cc")
    if cc is None:
        return None
    cache = Path(tempfile.gettempdir()) / f"jaxsusp-bench-{os.getuid()}"
    cache.mkdir(parents=True, exist_ok=True)
    for flags in (["-fopenmp"], []):
        args = ["-O3", "-march=native", "-shared", "-fPIC", *flags]
        tag = hashlib.sha256(src.read_bytes() + " ".join([cc, *args]).encode()).hexdigest()[:16]
        lib = cache / f"bench_ref_{tag}.so"
        if not lib.is_file():
            tmp = lib.with_suffix(".tmp.so")
            if subprocess.run([cc, *args, str(src), "-o", str(tmp), "-lm"],
                              capture_output=True).returncode != 0:
                continue
            os.replace(tmp, lib)
        f = ctypes.CDLL(str(lib)).jaxsusp_bench_ref_f32
        f.restype = ctypes.c_int
        return f
    return None


def bench_c(fn, dp, K, w, off, cap, u_max, eff=None, x0=None, soff=None, scap=1):
    """The C reference on given arrays: ``dp`` a :class:`~jaxsusp.discretize.DiscretePlant`
    with batch ``(B,)`` (its ``Gamma_d`` with a state delay), ``K`` ``(B, m, n)``, ``w``
    ``(B, T, q)`` or ``(T, q)``, ``off`` ``(T, B)`` or ``(B,)`` int delay offsets [steps]
    below ``cap``, ``u_max`` [N] scalar, ``eff`` ``(B, m)`` or ``None``, ``x0`` ``(B, n)`` or
    ``None``, ``soff`` the state delay's offsets (as ``off``) below ``scap``. Returns
    ``(sample-steps/s, sum_sq (B, p))``."""
    import ctypes

    B, m, n = np.shape(K)
    T = np.shape(w)[-2]
    Bp = -(-B // 16) * 16
    pad = lambda a: np.concatenate([a, np.repeat(a[..., -1:], Bp - B, -1)], -1)  # noqa: E731
    last = lambda a: np.ascontiguousarray(  # noqa: E731
        pad(np.moveaxis(np.asarray(a, np.float32), 0, -1)))
    mats = [last(getattr(dp, f)) for f in ("Phi", "Gamma_u", "Gamma_w", "C_z", "D_zu", "D_zw")]
    q = mats[2].shape[1]
    w = np.asarray(w, np.float32)
    wb = last(w) if w.ndim == 3 else np.ascontiguousarray(
        np.broadcast_to(w[..., None], w.shape + (Bp,)))            # (T, q, Bp)
    off = np.asarray(off, np.int32)
    ob = np.ascontiguousarray(pad(np.broadcast_to(off, (T, B))))
    eb = last(np.ones((B, m)) if eff is None else np.broadcast_to(eff, (B, m)))
    bounds = last(np.broadcast_to(np.asarray(dp.bounds), (B, mats[3].shape[0])))
    p = bounds.shape[0]
    xb = last(np.zeros((B, n)) if x0 is None else np.broadcast_to(x0, (B, n)))
    if dp.Gamma_d is None:
        gd, sb = None, None
    else:
        gd = last(np.broadcast_to(dp.Gamma_d, (B, n, n)))
        sb = np.ascontiguousarray(pad(np.broadcast_to(np.asarray(soff, np.int32), (T, B))))
    out = [np.zeros((p, Bp), np.float32), np.zeros((p, Bp), np.float32),
           np.zeros((p, Bp), np.int32), np.zeros((Bp,), np.int32)]
    ptr = lambda a: a.ctypes.data_as(ctypes.c_void_p)  # noqa: E731
    I = ctypes.c_int64  # noqa: E741
    Kb = last(K)

    def call():
        r = fn(I(n), I(m), I(q), I(p), I(Bp), I(T), I(cap), *map(ptr, mats), ptr(Kb), ptr(wb),
               ptr(ob), ptr(eb), ctypes.c_float(u_max), ctypes.c_float(1e3), ptr(bounds),
               None if gd is None else ptr(gd), None if sb is None else ptr(sb), I(scap),
               ptr(xb), *map(ptr, out))
        if r != 0:
            raise RuntimeError("bench_ref refused the sizes")

    _, best, _ = _first_and_best(call)
    return B * T / best, out[0][:, :B].T


def bench_c_user(fn, batch, steps):
    """The C reference on exactly the user workload's arrays (the same sampled plants, roads
    and delay draws as ``simulate``): ``(sample-steps/s, sum_sq (B, p))``."""
    from jaxsusp import simulate as sim

    ms, w, keys = _user_inputs(batch, steps)
    plant = discretize(presets.build("halfcar_liu2020", ms=ms), DT)
    off, _, cap = sim._delay_setup(USER_DELAY, DT, steps, (batch,), sim._delay_keys(keys)[0],
                                   False, "nearest", None, "input_delay")
    return bench_c(fn, plant, np.broadcast_to(K_BENCH, (batch, 2, 8)), w, off, cap, U_MAX)


def bench_user_grad(batch, steps):
    """``value_and_grad`` in K of tune's objective (:func:`jaxsusp.tune.evaluate`: weighted
    RMS plus a penalty on the peak-ratio constraints) on the user workload, against the same
    objective's forward pass; both through ``simulate``'s automatic engine."""
    from jaxsusp import tune
    from jaxsusp import simulate as sim

    ms, w, keys = _user_inputs(batch, steps)
    plant = discretize(presets.build("halfcar_liu2020", ms=ms), DT)
    off, _, _ = sim._delay_setup(USER_DELAY, DT, steps, (batch,), sim._delay_keys(keys)[0],
                                 False, "nearest", None, "input_delay")
    tb = tune.Batch(plant=plant, w=w, delay=jnp.asarray(off).T * DT, effectiveness=None,
                    params={}, max_delay=USER_DELAY.max_delay(), dt=DT, u_max=U_MAX)
    obj = tune.Objective(weights={"body_acc": 1.0, "pitch_acc": 0.5},
                         constraints=("defl_front", "defl_rear"))
    names = presets.build("halfcar_liu2020").output_names

    def loss(K):
        ev = tune.evaluate(controllers.StateFeedback(K), tb, obj, names)
        return ev.objective + 10.0 * jnp.mean(jnp.maximum(ev.g, 0.0) ** 2)

    K = jnp.asarray(K_BENCH, jnp.float32)
    tb = jax.tree_util.tree_map(lambda a: a.astype(jnp.float32) if hasattr(a, "dtype") and
                                jnp.issubdtype(a.dtype, jnp.floating) else a, tb)
    t_f = _time(jax.jit(loss), K, repeat=2)
    t_g = _time(jax.jit(jax.value_and_grad(loss)), K, repeat=2)
    return dict(t_forward=t_f, t_grad=t_g, grad_over_forward=t_g / t_f)


def _seed_configurations(batch: int, steps: int):
    """The linear loops the seeds' experiments run, as a user would write them (made-up gains
    of the seeds' structure, per-sample plants): ``name -> (simulate kwargs, C inputs)``."""
    from jaxsusp import simulate as sim

    key = jax.random.key(7)
    k1, k2, k3, k4 = jax.random.split(key, 4)
    out = {}
    # seed 000: half car, a fixed delay per sample (0-30 ms), a shared class-B road
    ms, w_iso = _workload(batch, steps)
    car = presets.build("halfcar_liu2020", ms=jnp.asarray(ms))
    d = np.round(np.asarray(jax.random.uniform(k1, (batch,), maxval=0.03)), 3)
    out["seed000 fixed delay per sample"] = (
        dict(plant=car, controller=controllers.StateFeedback(jnp.asarray(K_BENCH)),
             w=jnp.asarray(w_iso, jnp.float32), input_delay=d,
             actuator=controllers.actuator(U_MAX)),
        dict(K=np.broadcast_to(K_BENCH, (batch, 2, 8)), off=np.round(d / DT).astype(np.int32),
             cap=31, u_max=U_MAX))
    # seed 001: quarter car, output feedback on (defl, body velocity), Bernoulli 35/95 ms
    ms1 = jax.random.uniform(k2, (batch,), minval=256.0, maxval=384.0)
    qc = presets.build("quarter_it2_nonfragile", ms=ms1)
    road = roads.iso_road(jax.random.split(k3, batch), DT, steps, 20.0, "C").w
    of = controllers.OutputFeedback(jnp.asarray([[2000.0, -1500.0]]), rows=(0, 1))
    proc = delays.BernoulliTwoInterval(0.8, 0.035, 0.095)
    dkeys = jax.random.split(k4, batch)
    off, _, cap = sim._delay_setup(proc, DT, steps, (batch,), sim._delay_keys(dkeys)[0], False,
                                   "nearest", None, "input_delay")
    out["seed001 output feedback, Bernoulli delay"] = (
        dict(plant=qc, controller=of, w=jnp.asarray(road, jnp.float32), input_delay=proc,
             key=dkeys, delay_rounding="nearest", actuator=controllers.actuator(1500.0)),
        dict(K=np.broadcast_to(np.asarray(of.state_gain(4)), (batch, 1, 4)), off=np.asarray(off),
             cap=cap, u_max=1500.0))
    # seed 002: in-wheel-motor quarter car, a PDC gain scheduled by 1/ms, actuator faults
    ms2 = jax.random.uniform(k1, (batch,), minval=238.0, maxval=442.0)
    iwm = presets.build("iwm_shao2016", ms=ms2)
    rules = jnp.asarray([[[800.0, -1800.0, 0.0, -100.0, 0.0, 200.0]],
                         [[500.0, -1200.0, 0.0, -80.0, 0.0, 150.0]]])
    pdc = controllers.FuzzyStateFeedback(rules, premise=1.0 / ms2,
                                         grades=controllers.linear_grades(1 / 442.0, 1 / 238.0))
    eff = jax.random.uniform(k2, (batch, 1), minval=0.1, maxval=1.0)
    out["seed002 fuzzy PDC gain, actuator faults"] = (
        dict(plant=iwm, controller=pdc, w=jnp.asarray(road, jnp.float32),
             actuator=controllers.actuator(3000.0, eff)),
        dict(K=np.asarray(pdc.state_gain(6)), off=np.zeros((batch,), np.int32), cap=1,
             u_max=3000.0, eff=np.asarray(eff)))
    # seed 004: bicycle lateral model with its 80 ms state delay, per-sample speed and
    # cornering stiffness, a yaw-rate/side-slip gain on the AFS angle, the driver's steering
    # a per-sample sine, released from a side-slip/yaw-rate initial state
    vx = jax.random.uniform(k3, (batch,), minval=8.0, maxval=28.0)
    cf = jax.random.uniform(k4, (batch,), minval=0.8, maxval=1.2)
    bike, _ = presets.build("lateral_jin2015_30kmh", vx=vx, Cf=cf * 25325.0)
    t = np.arange(steps) * DT
    f = np.asarray(jax.random.uniform(k1, (batch, 1), minval=0.2, maxval=1.5))
    steer = (0.02 * np.sin(2 * np.pi * f * t))[..., None].astype(np.float32)   # (B, T, 1) rad
    K4 = np.asarray([[0.05, -0.4]])
    x04 = np.asarray([0.02, 0.1])
    sd = round(0.08 / DT)
    out["seed004 state delay 80 ms"] = (
        dict(plant=bike, controller=controllers.StateFeedback(jnp.asarray(K4)),
             w=jnp.asarray(steer), state_delay=0.08, x0=x04,
             actuator=controllers.actuator(0.1)),
        dict(K=np.broadcast_to(K4, (batch, 1, 2)), off=np.zeros((batch,), np.int32), cap=1,
             u_max=0.1, x0=x04, soff=np.full((batch,), sd, np.int32), scap=sd + 1))
    return out


def _seed_rows(records: list, quick: bool, cref) -> None:
    """Every other linear configuration of the seeds through ``simulate`` (defaults), beside
    the C reference of the same arrays."""
    steps = 2000 if quick else 5000
    batch = 1024 if quick else 4096
    print(f"\nthe seeds' linear loops, float32, {batch} samples x {steps} steps, through "
          "simulate with its defaults (stability_test 'auto'; 'trajectory' beside it):")
    for name, (kw, c) in _seed_configurations(batch, steps).items():
        plant = kw.pop("plant")
        dp = discretize(plant, DT)
        c_rate, c_ss = bench_c(cref, dp, c["K"], kw["w"], c["off"], c["cap"], c["u_max"],
                               c.get("eff"), c.get("x0"), c.get("soff"),
                               c.get("scap", 1)) if cref else (None, None)
        for st in ("auto", "trajectory"):
            first, best, ss = _first_and_best(lambda: jax.block_until_ready(simulate(
                dp, kw["controller"], kw["w"], stability_test=st,
                execution=Execution(dtype=jnp.float32),
                **{k: v for k, v in kw.items() if k not in ("controller", "w")}).sum_sq))
            extra = dict(config=name, stability_test=st, first_call_s=round(first, 3))
            if c_rate:
                extra["ratio_to_c"] = round(batch * steps / best / c_rate, 3)
                extra["max_rel_diff_to_c"] = float(
                    f"{np.max(np.abs(np.asarray(ss) / c_ss - 1)):.1e}")
            _record(records, "seed", "float32", batch, steps, batch * steps / best, **extra)
        if c_rate:
            _record(records, "c_ref", "float32", batch, steps, c_rate, config=name)


def _user_workload(records: list, quick: bool) -> None:
    """The user workload's rows, each beside the C reference of the same arrays."""
    steps = 2000 if quick else 5000
    batches = [256, 1024] if quick else [256, 4096, 16384]
    cref = _c_reference()
    print(f"\nuser workload: half car, per-sample masses, per-sample Bernoulli delay 10-40 ms, "
          f"per-sample class-C roads, 1500 N saturation, float32, {steps} steps, through "
          "simulate (engine auto = the kernel; scan forced), against a plain C loop of the same "
          "arrays (" + ("built here with -O3 -march=native" if cref else "no C compiler: "
                        "no reference") + ")")
    for b in batches:
        c_rate, c_ss = bench_c_user(cref, b, steps) if cref else (None, None)
        if c_rate:
            _record(records, "c_ref", "float32", b, steps, c_rate)
        for engine, st in (("auto", "auto"), ("auto", "trajectory"), ("scan", "auto")):
            if engine == "scan" and b > 4096:
                continue  # minutes per call: the ratio is plain at 4096
            u = bench_user(b, steps, engine, st)
            extra = dict(engine=engine, stability_test=st,
                         first_call_s=round(u["first_call_s"], 3))
            if c_rate:
                extra["ratio_to_c"] = round(u["rate"] / c_rate, 3)
                extra["max_rel_diff_to_c"] = float(f"{np.max(np.abs(u['sum_sq'] / c_ss - 1)):.1e}")
            _record(records, "user", "float32", b, steps, u["rate"], **extra)
    gb = 256 if quick else 1024
    g = bench_user_grad(gb, steps)
    _record(records, "user_grad", "float32", gb, steps, gb * steps / g["t_grad"],
            **{k: round(v, 3) for k, v in g.items()})
    _seed_rows(records, quick, cref)


def _slope(x, y):
    return float(np.polyfit(np.log(x), np.log(y), 1)[0])


def _record(records: list, impl, dtype, batch, st, rate, n_dev=1, **extra) -> dict:
    """Append one throughput record (``rate`` in sample-steps/s) and print its line."""
    r = dict(impl=impl, dtype=dtype, batch=batch, steps=st, devices=n_dev,
             sample_steps_per_s=rate, **extra)
    records.append(r)
    print(f"{impl:8s} {dtype:8s} {batch:6d} {st:6d} {rate:15.3e}  devices={n_dev}"
          + "".join(f" {k}={v}" for k, v in extra.items()))
    return r


def _throughput(records: list, batches, steps: int, base_steps: int, quick: bool,
                kernel: bool) -> None:
    """Forward throughput of every implementation at every batch size."""
    devices = jax.device_count()
    for b in batches:
        for dt_name, dt in (("float32", jnp.float32), ("float64", jnp.float64)):
            _record(records, "jaxsusp", dt_name, b, steps, bench_jax(b, steps, dt),
                    block_size=BLOCK)
        if devices > 1 and b % devices == 0:
            _record(records, "jaxsusp", "float32", b, steps,
                    bench_jax(b, steps, jnp.float32, devices), n_dev=devices, block_size=BLOCK)
        if kernel:
            for dt_name, dt in (("float32", jnp.float32), ("float64", jnp.float64)):
                for nt in sorted({1, os.cpu_count() or 1}):
                    _record(records, "kernel", dt_name, b, steps,
                            bench_kernel(b, steps, dt, nt), threads=nt)
        _record(records, "numpy", "float64", b, base_steps, bench_numpy(b, base_steps)[0])
    # the cache-blocking effect, side by side
    bb = batches[-1]
    _record(records, "jaxsusp", "float32", bb, steps,
            bench_jax(bb, steps, jnp.float32, block_size=None), block_size=0)
    sb = 4 if quick else 16
    _record(records, "scipy", "float64", sb, steps, bench_scipy(sb, steps)[0])


def _agreement(kernel: bool) -> float:
    """Largest relative difference of ``rms_body_acc`` between the implementations on the
    same 8 samples (a benchmark that compares different computations would be meaningless)."""
    ms, w = _workload(8, 1000)
    rms_jax = np.asarray(jax.jit(_jax_fn(jnp.float64))(jnp.asarray(K_BENCH), jnp.asarray(ms),
                                                      jnp.asarray(w)))
    rms_np = bench_numpy(8, 1000)[1]
    rms_sp = bench_scipy(8, 1000)[1]
    agree = float(max(np.max(np.abs(rms_jax / rms_np - 1)), np.max(np.abs(rms_jax / rms_sp - 1))))
    if kernel:
        rms_k = np.asarray(_kernel_fn(jnp.float64)(jnp.asarray(K_BENCH), _kernel_plant(ms),
                                                   jnp.asarray(w)))
        agree = max(agree, float(np.max(np.abs(rms_k / rms_np - 1))))
    else:
        print("(compiled kernel unavailable: no C++ compiler; its rows are skipped)")
    print(f"agreement of rms_body_acc across implementations: max rel. difference {agree:.1e}")
    return agree


def _print_ratios(records: list, batches) -> None:
    """jaxsusp's throughput over each baseline's, per batch size."""
    devices = jax.device_count()
    print("\nratios (jaxsusp / baseline, same batch):")
    for b in batches:
        jr = {r["dtype"]: r["sample_steps_per_s"] for r in records
              if r["impl"] == "jaxsusp" and r["batch"] == b and r["devices"] == 1
              and r.get("block_size") == BLOCK}
        multi = [r["sample_steps_per_s"] for r in records
                 if r["impl"] == "jaxsusp" and r["batch"] == b and r["devices"] > 1]
        nr = next(r["sample_steps_per_s"] for r in records if r["impl"] == "numpy" and r["batch"] == b)
        sr = next(r["sample_steps_per_s"] for r in records if r["impl"] == "scipy")
        kr = {(r["dtype"], r["threads"]): r["sample_steps_per_s"] for r in records
              if r["impl"] == "kernel" and r["batch"] == b}
        nt = max((t for _, t in kr), default=1)
        print(f"  batch {b:6d}: f32/numpy {jr['float32'] / nr:7.1f}x  f64/numpy "
              f"{jr['float64'] / nr:7.1f}x  f32/scipy {jr['float32'] / sr:8.1f}x  "
              f"f32/f64 {jr['float32'] / jr['float64']:.2f}"
              + (f"  {devices} devices/1 device {multi[0] / jr['float32']:.2f}" if multi else ""))
        if kr:
            print(f"  {'':13s} kernel ({nt} threads) f32/numpy {kr['float32', nt] / nr:7.1f}x  "
                  f"kernel f32/jaxsusp f32 {kr['float32', nt] / jr['float32']:5.2f}x  kernel "
                  f"f32/f64 {kr['float32', nt] / kr['float64', nt]:.2f}  kernel {nt} threads/1 "
                  f"{kr['float32', nt] / kr['float32', 1]:.2f}")


def _gradients(records: list, steps: int, quick: bool, kernel: bool) -> None:
    """Gradient cost (time and temporary memory) over three horizons, lax.scan and kernel."""
    gb = 256 if quick else 1024
    print(f"\ngradient (value_and_grad of mean rms_body_acc wrt K, remat), batch {gb}:")
    horizons = [steps // 4, steps // 2, steps]
    g_times, g_mem = [], []
    for st in horizons:
        g = bench_grad(gb, st, jnp.float32)
        g_times.append(g["t_grad"])
        g_mem.append(g["grad_temp_bytes"])
        _record(records, "jaxsusp_grad", "float32", gb, st, gb * st / g["t_grad"], **g)
        print(f"    steps {st}: grad/forward {g['grad_over_forward']:.2f}, temp memory forward "
              f"{g['forward_temp_bytes'] / 1e6:.1f} MB, grad {g['grad_temp_bytes'] / 1e6:.1f} MB")
    print(f"  scaling exponents: grad time ~ steps^{_slope(horizons, g_times):.2f}, grad memory ~ "
          f"steps^{_slope(horizons, g_mem):.2f}")
    if kernel:
        print(f"gradient through the compiled kernel (adjoint kernel), batch {gb}:")
        for st in horizons:
            g = bench_kernel_grad(gb, st, jnp.float32)
            _record(records, "kernel_grad", "float32", gb, st, gb * st / g["t_grad"], **g)
            print(f"    steps {st}: grad/forward {g['grad_over_forward']:.2f} (its own forward); "
                  f"vs the lax.scan gradient above: "
                  f"{g_times[horizons.index(st)] / g['t_grad']:.1f}x faster")


def _cpu() -> str:
    """The CPU model and its vector extensions (a speed figure names the machine)."""
    model, flags = "unknown CPU", set()
    try:
        with open("/proc/cpuinfo") as f:
            for line in f:
                if line.startswith("model name") and model == "unknown CPU":
                    model = line.split(":", 1)[1].strip()
                elif line.startswith(("flags", "Features")) and not flags:
                    flags = set(line.split(":", 1)[1].split())
    except OSError:
        import platform

        model = platform.processor() or platform.machine()
    ext = [e for e in ("avx512f", "avx2", "fma", "asimd", "sve") if e in flags]
    vb = fastsim.vector_bytes() if fastsim.available() else None
    return f"{model} [{', '.join(ext) or 'no AVX/NEON flags read'}]" + (
        f", kernel lanes {vb} bytes" if vb else "")


def main(*, quick: bool = False, json_path: str | None = None) -> int:
    """Run the benchmark, print its table and ratios; write the records to ``json_path``."""
    devices = jax.device_count()
    steps = 2000 if quick else 10000
    batches = [64, 1024] if quick else [64, 256, 1024, 4096, 16384]
    base_steps = 200 if quick else 1000
    records = []
    kernel = fastsim.available()
    print(f"jaxsusp bench: half car, per-sample matrices, 20 ms input delay, saturation, "
          f"class-B road; {steps} steps of 1 ms; {devices} JAX device(s) "
          f"({jax.devices()[0].platform}); {os.cpu_count()} CPU cores; {_cpu()}")
    print("(these rows time the loop alone: stability_test='trajectory'; the eigenvalue "
          "verdict of the default 'auto' is timed in the user-workload rows below)")
    print(f"{'impl':8s} {'dtype':8s} {'batch':>6s} {'steps':>6s} {'sample-steps/s':>15s}")
    _throughput(records, batches, steps, base_steps, quick, kernel)
    agree = _agreement(kernel)
    _print_ratios(records, batches)
    _gradients(records, steps, quick, kernel)
    _user_workload(records, quick)
    f32 = [(r["batch"], r["batch"] * r["steps"] / r["sample_steps_per_s"]) for r in records
           if r["impl"] == "jaxsusp" and r["dtype"] == "float32" and r["devices"] == 1
           and r.get("block_size") == BLOCK]
    if len(f32) > 1:
        print(f"  forward time ~ batch^{_slope(*zip(*f32)):.2f}")
    records.append(dict(impl="agreement", max_rel_difference=agree))
    if json_path:
        from jaxsusp.experiments.common import write_json_atomic

        write_json_atomic(json_path, records)
        print(f"wrote {json_path}")
    return 0


def run_with_host_devices(*, quick: bool, json_path: str | None) -> int:
    """Run the benchmark in a fresh process whose CPU backend has one JAX device per core
    (the flag must be set before JAX starts), so the sharded records use both cores."""
    import subprocess
    import sys

    env = dict(os.environ)
    flags = env.get("XLA_FLAGS", "")
    if "xla_force_host_platform_device_count" not in flags:
        env["XLA_FLAGS"] = f"{flags} --xla_force_host_platform_device_count={os.cpu_count() or 1}"
    cmd = [sys.executable, "-m", "jaxsusp.experiments.bench"] + (["--quick"] if quick else []) + (
        ["--json", json_path] if json_path else [])
    return subprocess.call(cmd, env=env)


if __name__ == "__main__":
    import argparse

    ap = argparse.ArgumentParser(prog="python -m jaxsusp.experiments.bench")
    ap.add_argument("--quick", action="store_true")
    ap.add_argument("--json", default=None)
    a = ap.parse_args()
    raise SystemExit(main(quick=a.quick or bool(os.environ.get("JAXSUSP_QUICK")),
                          json_path=a.json))
