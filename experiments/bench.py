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

from jaxsusp import controllers, fastsim, metrics, presets, roads
from jaxsusp.discretize import discretize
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
                                   n_threads=n_threads)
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
    def loss(K, ms, w):
        plant = presets.build("halfcar_liu2020", ms=ms)
        res = simulate(plant, controllers.StateFeedback(K), w, dt=DT, input_delay=DELAY,
                       actuator=controllers.actuator(U_MAX), dtype=dtype, remat=remat,
                       block_size=block_size)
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
          f"({jax.devices()[0].platform}); {os.cpu_count()} CPU cores")
    print(f"{'impl':8s} {'dtype':8s} {'batch':>6s} {'steps':>6s} {'sample-steps/s':>15s}")
    _throughput(records, batches, steps, base_steps, quick, kernel)
    agree = _agreement(kernel)
    _print_ratios(records, batches)
    _gradients(records, steps, quick, kernel)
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
