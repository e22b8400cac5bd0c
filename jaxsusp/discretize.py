"""Exact discretisation of continuous-time linear systems.

All functions accept leading batch axes (``S``) on the matrices and are ``jit``-, ``vmap``- and
``grad``-compatible.
"""
from __future__ import annotations

import dataclasses
import functools
from typing import ClassVar

import jax
import jax.numpy as jnp
import numpy as np

from jaxsusp._checks import check_range, check_step, is_concrete
from jaxsusp.controllers import matvec
from jaxsusp.plants import LinearPlant


_TAYLOR_DEGREE = 16
_MAX_SQUARINGS = 24  # scaled norm <= 0.5 for ||M||_1 up to 4e6


# compiled once per shape: called eagerly, the two loops below were traced and compiled
# anew at every call (a fresh body closure each time), 0.1 s per discretisation
@jax.jit
def _batched_expm(M):
    """``expm`` of ``S + (N, N)`` matrices by scaling and squaring of a Taylor polynomial.

    Matrix products only: ``jax.scipy.linalg.expm`` solves a Pade system with a batched LU,
    and on CPU that LU runs on the same thread pool as the devices, which deadlocked
    (``lapack_dgetrf`` in ``ParallelBatchMap``) when a sweep was sharded over two host
    devices on two cores (docs/performance.md). Each sample is scaled by its own ``2^-s``
    so that ``||M 2^-s||_1 <= 1/2``; the degree-16 truncation error is then below
    ``0.5^17 / 17! ~ 2e-20`` relative, and the ``s`` squarings are applied by a ``where``
    gate, so the function stays differentiable and shape-static.
    """
    norm = jnp.max(jnp.sum(jnp.abs(M), axis=-2), axis=-1)
    s = jnp.clip(jnp.ceil(jnp.log2(jnp.maximum(norm, 1e-300) / 0.5)), 0, _MAX_SQUARINGS)
    X = M * (2.0 ** -s)[..., None, None]
    eye = jnp.broadcast_to(jnp.eye(M.shape[-1], dtype=M.dtype), M.shape)

    # loops, not Python unrolling: 40 batched products unrolled took 0.79 s to compile for
    # (1000, 12, 12), the loops 0.21 s, with bit-identical values (docs/performance.md)
    def horner(j, E):  # I + X (I + X/2 (I + ...)), k = degree .. 1
        return eye + (X @ E) / (_TAYLOR_DEGREE - j).astype(M.dtype)

    E = jax.lax.fori_loop(0, _TAYLOR_DEGREE, horner, eye)
    return jax.lax.fori_loop(
        0, _MAX_SQUARINGS, lambda i, E: jnp.where((i < s)[..., None, None], E @ E, E), E)


def _check_AB(A, B):
    """Shapes are static, so they are checked even under ``jit``."""
    if jnp.ndim(A) < 2 or jnp.shape(A)[-1] != jnp.shape(A)[-2]:
        raise ValueError(f"A must be square, shape S + (n, n), got shape {jnp.shape(A)}")
    if jnp.ndim(B) < 2 or jnp.shape(B)[-2] != jnp.shape(A)[-1]:
        raise ValueError(f"B must have shape S + (n, m) with n = {jnp.shape(A)[-1]} rows "
                         f"(the states of A), got shape {jnp.shape(B)}")


def _hold_inputs(A, B, dt):
    """Checked ``A`` ``S + (n, n)`` [1/s], ``B`` ``S + (n, m)`` broadcast to their common batch
    shape ``S``, and ``S``, for a hold discretisation with step ``dt`` [s] (> 0)."""
    _check_AB(A, B)
    check_range("dt", dt, lo=0.0, unit="s")
    S = jnp.broadcast_shapes(A.shape[:-2], B.shape[:-2])
    return jnp.broadcast_to(A, S + A.shape[-2:]), jnp.broadcast_to(B, S + B.shape[-2:]), S


def zoh(A, B, dt):
    """Zero-order-hold discretisation via ``expm`` of the augmented matrix.

    ``exp([[A, B], [0, 0]] dt) = [[Phi, Gamma], [0, I]]`` with ``Phi = e^{A dt}``,
    ``Gamma = int_0^dt e^{A s} ds B``.

    Args:
        A: ``S + (n, n)`` [1/s]; B: ``S + (n, m)``; dt: step [s] (> 0).

    Returns:
        ``(Phi, Gamma)`` of shapes ``S + (n, n)``, ``S + (n, m)``.
    """
    A, B, S = _hold_inputs(A, B, dt)
    n, m = A.shape[-1], B.shape[-1]
    top = jnp.concatenate([A, B], axis=-1)
    M = jnp.concatenate([top, jnp.zeros(S + (m, n + m), A.dtype)], axis=-2) * dt
    E = _batched_expm(M)
    return E[..., :n, :n], E[..., :n, n:]


def foh(A, B, dt):
    """First-order-hold (triangle) discretisation of an input that is linear over each step.

    With ``w(t_k + s) = w_k + (w_{k+1} - w_k) s / dt``:
    ``x_{k+1} = Phi x_k + (Gamma0 - Gamma1) w_k + Gamma1 w_{k+1}``, where
    ``Gamma0 = int_0^dt e^{A s} ds B`` and ``Gamma1 = (1/dt) int_0^dt e^{A (dt - s)} s ds B``.

    Args:
        A: ``S + (n, n)``; B: ``S + (n, q)``; dt: step [s].

    Returns:
        ``(Phi, Gamma0, Gamma1)`` of shapes ``S + (n, n)``, ``S + (n, q)``, ``S + (n, q)``.
    """
    A, B, S = _hold_inputs(A, B, dt)
    n, q = A.shape[-1], B.shape[-1]
    Z = lambda r, c: jnp.zeros(S + (r, c), A.dtype)  # noqa: E731
    eye = jnp.broadcast_to(jnp.eye(q, dtype=A.dtype), S + (q, q))
    M = jnp.concatenate(
        [
            jnp.concatenate([A * dt, B * dt, Z(n, q)], axis=-1),
            jnp.concatenate([Z(q, n), Z(q, q), eye], axis=-1),
            jnp.concatenate([Z(q, n), Z(q, q), Z(q, q)], axis=-1),
        ],
        axis=-2,
    )
    E = _batched_expm(M)
    return E[..., :n, :n], E[..., :n, n : n + q], E[..., :n, n + q :]


@dataclasses.dataclass(frozen=True)
class DiscretePlant:
    """Sampled plant ``x_{k+1} = Phi x_k + Gamma_u u_k + Gamma_w w_k (+ Gamma_w1 w_{k+1})
    (+ Gamma_d x_{k-d})``.

    Fields (leading batch axes ``S``): ``Phi (n, n)``, ``Gamma_u (n, m)``, ``Gamma_w (n, q)``,
    ``Gamma_w1 (n, q)`` or ``None`` (zero-order hold of ``w``), ``Gamma_d (n, n)`` or ``None``
    (state delay, the delayed state held over the step), output matrices ``C_z, D_zu, D_zw``
    and ``bounds`` copied from the continuous plant, and ``dt`` [s] (static).
    """

    Phi: jax.Array
    Gamma_u: jax.Array
    Gamma_w: jax.Array
    C_z: jax.Array
    D_zu: jax.Array
    D_zw: jax.Array
    bounds: jax.Array
    Gamma_w1: jax.Array | None = None
    Gamma_d: jax.Array | None = None
    dt: float = 1e-3
    output_names: tuple[str, ...] = ()
    bounded: tuple[bool, ...] | None = None
    event_ndims: ClassVar[dict] = {"Phi": 2, "Gamma_u": 2, "Gamma_w": 2, "C_z": 2, "D_zu": 2,
                                   "D_zw": 2, "bounds": 1, "Gamma_w1": 2, "Gamma_d": 2}

    def step(self, x, u, w, t, *, w_next=None, x_delayed=None):
        """One step in batch-last layout: ``x (n, B)``, ``u (m, B)``, ``w (q, B)`` -> ``(n, B)``."""
        x_next = matvec(self.Phi, x) + matvec(self.Gamma_u, u) + matvec(self.Gamma_w, w)
        if self.Gamma_w1 is not None:
            x_next = x_next + matvec(self.Gamma_w1, w_next)
        if self.Gamma_d is not None:
            x_next = x_next + matvec(self.Gamma_d, x_delayed)
        return x_next

    def outputs(self, x, u, w):
        """``z = C_z x + D_zu u + D_zw w`` in batch-last layout -> ``(p, B)``."""
        return matvec(self.C_z, x) + matvec(self.D_zu, u) + matvec(self.D_zw, w)


jax.tree_util.register_dataclass(
    DiscretePlant,
    data_fields=["Phi", "Gamma_u", "Gamma_w", "C_z", "D_zu", "D_zw", "bounds", "Gamma_w1",
                 "Gamma_d"],
    meta_fields=["dt", "output_names", "bounded"],
)


def discretize(plant: LinearPlant, dt: float, *, disturbance_hold: str = "zoh") -> DiscretePlant:
    """Exact sampled model of ``plant`` at step ``dt`` [s].

    The control is always zero-order held (it comes from a sampled controller). The disturbance
    is held (``disturbance_hold="zoh"``) or interpolated linearly between samples (``"foh"``).
    A state delay ``A_d x(t - tau)`` (``plant.A_d``) is discretised by holding the delayed
    state over the step, ``Gamma_d = int_0^dt e^{A s} ds A_d``.

    ``dt`` is a concrete positive finite scalar [s] (numpy / 0-d JAX scalars accepted; it
    becomes the static ``DiscretePlant.dt``). Raises ``ValueError`` for a bad ``dt``, an
    unknown ``disturbance_hold`` or non-finite plant matrices, ``TypeError`` for a bool
    ``dt`` or a ``plant`` that is not a :class:`~jaxsusp.plants.LinearPlant`.
    """
    if not all(hasattr(plant, k) for k in ("A", "B_u", "B_w", "A_d", "C_z", "n_inputs")):
        raise TypeError(f"plant must be a jaxsusp.plants.LinearPlant (from a constructor in "
                        f"jaxsusp.plants or jaxsusp.presets.build), got {type(plant).__name__}")
    dt = check_step("dt", dt)
    if disturbance_hold not in ("zoh", "foh"):
        raise ValueError(f"disturbance_hold must be 'zoh' or 'foh', got {disturbance_hold!r}")
    for name in ("A", "B_u", "B_w", "A_d"):
        M = getattr(plant, name)
        if M is not None and is_concrete(M) and not np.all(np.isfinite(np.asarray(M))):
            raise ValueError(f"plant.{name} has NaN or inf entries; build the plant from finite "
                             "parameters")
    _check_AB(plant.A, plant.B_u)
    Phi, Gamma_u, Gamma_w, Gamma_w1, Gamma_d = _sampled(plant.A, plant.B_u, plant.B_w,
                                                        plant.A_d, dt, disturbance_hold)
    return DiscretePlant(Phi, Gamma_u, Gamma_w, plant.C_z, plant.D_zu, plant.D_zw, plant.bounds,
                         Gamma_w1, Gamma_d, dt, plant.output_names, plant.bounded)


# one compiled program per plant shape, step and hold: op by op, a first discretisation of
# a new batch size compiled a dozen small programs besides the expm (0.3 s)
@functools.partial(jax.jit, static_argnums=(4, 5))
def _sampled(A, B_u, B_w, A_d, dt, disturbance_hold):
    m, q = B_u.shape[-1], B_w.shape[-1]
    B = jnp.concatenate([B_u, B_w] + ([A_d] if A_d is not None else []), axis=-1)
    Phi, Gam = zoh(A, B, dt)
    Gamma_u, Gamma_w = Gam[..., :m], Gam[..., m : m + q]
    Gamma_d = Gam[..., m + q :] if A_d is not None else None
    Gamma_w1 = None
    if disturbance_hold == "foh":
        _, G0, G1 = foh(A, B_w, dt)
        Gamma_w, Gamma_w1 = G0 - G1, G1
    return Phi, Gamma_u, Gamma_w, Gamma_w1, Gamma_d
