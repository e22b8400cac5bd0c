"""Metrics of simulated and linear closed loops.

Naming: ``rms_<output>``, ``peak_<output>``, and for outputs with a finite
bound ``rms_<output>_ratio``, ``peak_<output>_ratio`` (signal over bound). A diverged sample
gets ``inf`` for every metric, so it can never pass for a finite RMS; ``diverged`` says which.
"""
from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np

from jaxsusp.plants import LinearPlant


def summary(res, *, outputs: tuple[str, ...] | None = None) -> dict[str, jax.Array]:
    """Per-sample metrics of a :class:`~jaxsusp.simulate.SimResult`.

    Returns a dict of arrays of the batch shape ``S``: ``rms_<name>`` = sqrt(mean over the
    ``n_steps`` samples of z^2), ``peak_<name>``, and for outputs with a finite bound the
    ``_ratio`` forms and ``violations_<name>`` (steps over the bound); ``diverged`` and
    ``unstable`` (bool; ``unstable`` includes ``diverged``). An unstable sample's metrics are
    ``inf``. The keys depend only on static information (``res.bounded``), so they are the
    same eagerly and under ``jit``.

    Raises:
        KeyError: an entry of ``outputs`` is not an output of the result.
    """
    names = res.output_names
    if outputs is not None:
        unknown = [o for o in outputs if o not in names]
        if unknown:
            raise KeyError(f"outputs {unknown} are not outputs of this result; valid: {names}")
    unstable = res.diverged if res.unstable is None else res.unstable
    rms = jnp.sqrt(res.sum_sq / res.n_steps)
    bad = unstable[..., None]
    rms = jnp.where(bad, jnp.inf, rms)
    peak = jnp.where(bad, jnp.inf, res.peak)
    out = {"diverged": res.diverged, "unstable": unstable}
    bounded = _bounded(res)
    for i, name in enumerate(names):
        if outputs is not None and name not in outputs:
            continue
        out[f"rms_{name}"] = rms[..., i]
        out[f"peak_{name}"] = peak[..., i]
        if bounded[i]:
            out[f"rms_{name}_ratio"] = rms[..., i] / res.bounds[..., i]
            out[f"peak_{name}_ratio"] = peak[..., i] / res.bounds[..., i]
            out[f"violations_{name}"] = res.n_violations[..., i]
    return out


def _bounded(res) -> tuple[bool, ...]:
    if res.bounded is not None:
        return res.bounded
    if isinstance(res.bounds, jax.core.Tracer):
        raise ValueError("which outputs are bounded is unknown: the result's bounds are traced "
                         "and it carries no static `bounded`; build the plant outside jit or "
                         "call summary outside it")
    b = np.asarray(res.bounds)
    return tuple(bool(np.all(np.isfinite(b[..., i]))) for i in range(b.shape[-1]))


def rms(z, axis=-2):
    """Root mean square along the time axis: ``sqrt(mean(z^2))``; ``z`` e.g. ``S + (T, p)``."""
    return jnp.sqrt(jnp.mean(z * z, axis=axis))


def peak(z, axis=-2):
    """``max |z|`` along the time axis."""
    return jnp.max(jnp.abs(z), axis=axis)


def settling_time(t, z, tol, *, final=0.0):
    """First time after which ``|z - final| <= tol`` for the rest of the record [s].

    ``t`` ``(T,)`` [s]; ``z`` ``S + (T,)``; returns ``S`` (``t[-1]`` if it never settles,
    ``t[0]`` if it never leaves the band).
    """
    t = jnp.asarray(t)
    outside = jnp.abs(z - final) > tol
    # index of the last sample outside the band, -1 if none
    idx = jnp.arange(t.shape[0])
    last = jnp.max(jnp.where(outside, idx, -1), axis=-1)
    nxt = jnp.clip(last + 1, 0, t.shape[0] - 1)
    return t[nxt]


def closed_loop_frequency_response(plant: LinearPlant, K, omega, *, input_delay=0.0,
                                   outputs: tuple[str, ...] | None = None):
    """``T(jw) = (C_z + D_zu K e^{-jw tau}) (jw I - A - B_u K e^{-jw tau})^{-1} B_w + D_zw``.

    Args:
        plant: continuous plant, batch axes ``S`` allowed.
        K: state-feedback gain ``(m, n)`` or ``S + (m, n)`` (zeros: passive).
        omega: angular frequencies ``(F,)`` [rad/s].
        input_delay: pure input delay tau [s], scalar or broadcastable to ``S``.
        outputs: names of the rows to keep (default all).

    Returns:
        complex array ``S + (F, p, q)``.
    """
    rows = (slice(None) if outputs is None
            else jnp.asarray([plant.output_index(o) for o in outputs]))
    A, Bu, Bw = plant.A, plant.B_u, plant.B_w
    C, Dzu, Dzw = plant.C_z[..., rows, :], plant.D_zu[..., rows, :], plant.D_zw[..., rows, :]
    omega = jnp.asarray(omega)
    tau = jnp.asarray(input_delay)
    n = A.shape[-1]
    # broadcast over S + (F,)
    e = jnp.exp(-1j * omega * tau[..., None])[..., None, None]  # S + (F, 1, 1)
    K = jnp.asarray(K)[..., None, :, :]
    Acl = A[..., None, :, :] + (Bu[..., None, :, :] @ K) * e
    Ccl = C[..., None, :, :] + (Dzu[..., None, :, :] @ K) * e
    M = 1j * omega[:, None, None] * jnp.eye(n) - Acl
    X = jnp.linalg.solve(M, jnp.broadcast_to(Bw[..., None, :, :], M.shape[:-1] + Bw.shape[-1:])
                         .astype(M.dtype))
    return Ccl @ X + Dzw[..., None, :, :]


def hinf_sweep(plant: LinearPlant, K, omega, *, input_delay=0.0, outputs=None):
    """Largest singular value of :func:`closed_loop_frequency_response` over ``omega``.

    Returns ``S`` (the peak gain) and ``S`` (the frequency of the peak [rad/s]). A dense grid
    gives a lower bound of the H-inf norm; it is exact only where the grid hits the peak.
    Stability of the loop is *not* checked here.
    """
    T = closed_loop_frequency_response(plant, K, omega, input_delay=input_delay, outputs=outputs)
    sv = jnp.linalg.svd(T, compute_uv=False)[..., 0]  # S + (F,)
    i = jnp.argmax(sv, axis=-1)
    return jnp.max(sv, axis=-1), jnp.asarray(omega)[i]
