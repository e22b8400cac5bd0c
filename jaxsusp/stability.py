"""Is a sampled closed loop stable? Decided from the loop's matrices where it is linear.

A simulation over a finite horizon cannot tell a slowly unstable loop from a stable one: a
loop with continuous poles at ``+0.4 +- 7.2j`` grows by only ``e^{1.2} = 3.3`` in 3 s and
never reaches a divergence bound. :func:`jaxsusp.simulate.simulate` therefore decides
stability in one of two ways and reports it as ``SimResult.unstable``:

* **spectral** (linear plant, linear time-invariant controller, no delay or a fixed or
  per-sample fixed delay, integer or fractional): the loop is the linear recursion on the
  augmented state ``xi_k = [x_k, u_{k-1}, ..., u_{k-L}, x_{k-1}, ..., x_{k-Ls}]``
  (:func:`delayed_loop_matrix`) and it is stable iff the spectral radius of that matrix is
  below one. Saturation is left out: this is the stability of the equilibrium, where the
  saturation is inactive. A radius above ``1 + RADIUS_TOL`` is unstable; the margin keeps an
  exact integrator (radius 1 up to rounding) from being called unstable. Eagerly the radius
  comes from LAPACK's eigenvalues; under ``jit`` from :func:`gelfand_radius` (matrix
  products only, an upper bound within ``GELFAND_TOL`` of the radius).
* **growth** (everything else: nonlinear plants, stateful or time-varying controllers,
  time-varying or stochastic delays): the trajectory test (``diverged``) plus a probe: the
  same loop, run beside the real one from an initial state :data:`PROBE_EPS` away (same
  disturbance, delays, controller), so the separation of the two is the loop's own
  response, free of the input. A sample is unstable when the separation's peak grows by
  :data:`GROWTH_STEP` from window to window over the :data:`GROWTH_WINDOWS` windows of the
  last half of the horizon and ends at least :data:`GROWTH_TOTAL` times the initial offset
  (:func:`growth_flags`). It catches growth
  that stays below the divergence bound, and a random road or a manoeuvre cannot trigger
  it; it tests one trajectory (a nonlinear loop may be stable on one and not another), and
  costs a second simulation of those loops.
"""
from __future__ import annotations

import concurrent.futures
import math
import os

import jax
import jax.numpy as jnp
import numpy as np

RADIUS_TOL = 1e-5
"""Spectral radii in ``(1, 1 + RADIUS_TOL]`` count as stable: marginal loops (an integrator),
and the resolution of :func:`gelfand_radius`, the radius used under ``jit``."""

SPECTRAL_BUDGET = 4e10
"""Flops of eigenvalue work above which ``"auto"`` falls back to the growth test: about ten
seconds on one core."""

GROWTH_WINDOWS = 4
"""Windows the last half of the horizon is cut into for the growth test [-]."""
GROWTH_STEP = 1.2
"""Least factor [-] by which the probe's separation must grow from one window to the next
for the growth test to call a loop unstable."""
GROWTH_TOTAL = 10.0
"""Least final separation, as a multiple of the initial offset [-], for an unstable
verdict of the growth test."""
PROBE_EPS = 1e-6
"""Offset of the probe's initial state, in each state's SI unit (alternating signs), in
float64; float32 runs use :func:`probe_eps` (1e-3), far enough above rounding."""


def growth_windows(n_steps: int) -> tuple[int, int]:
    """``(first step, steps per window)`` of the :data:`GROWTH_WINDOWS` windows the growth
    test cuts the last half of an ``n_steps`` horizon into (the last window takes the rest)."""
    start = n_steps - (n_steps // 2 // GROWTH_WINDOWS) * GROWTH_WINDOWS
    return start, max(1, (n_steps - start) // GROWTH_WINDOWS)


def probe_eps(dtype) -> float:
    """The probe offset for a computation dtype."""
    return PROBE_EPS if jnp.dtype(dtype) == jnp.float64 else 1e-3


def delayed_loop_matrix(Phi, Gamma_u, K, *, input_delay=0.0, effectiveness=None,
                        Gamma_d=None, state_delay=None) -> np.ndarray:
    """Transition matrix of the sampled loop ``u_cmd_k = K x_k``, ``u_k = E u_cmd_{k-d}``,
    ``x_{k+1} = Phi x_k + Gamma_u u_k (+ Gamma_d x_{k-ds})`` (the simulator's step order).

    A fractional delay ``d = d0 + f`` reads ``(1 - f) u_cmd_{k-d0} + f u_cmd_{k-d0-1}``, as
    :func:`jaxsusp.delays.read_fractional` does.

    Args (batch-first arrays, batch ``B``):
        Phi: ``(B, n, n)``; Gamma_u: ``(B, n, m)``; K: ``(B, m, n)`` state gain [SI].
        input_delay: ``(B,)`` or scalar input delay in steps (``>= 0``, may be fractional).
        effectiveness: ``(B, m)`` actuator effectiveness ``E`` (``None``: 1).
        Gamma_d: ``(B, n, n)`` state-delay input matrix or ``None``.
        state_delay: ``(B,)`` or scalar state delay in steps (with ``Gamma_d``).

    Returns:
        ``(B, N, N)`` with ``N = n + m L + n Ls``, ``L`` and ``Ls`` the largest whole number
        of past commands and states the delays reach.
    """
    Phi = np.asarray(Phi, float)
    if Phi.ndim != 3 or Phi.shape[1] != Phi.shape[2]:
        raise ValueError(f"Phi must be (B, n, n), got shape {Phi.shape}")
    B, n, _ = Phi.shape
    m = np.shape(Gamma_u)[-1]
    ops = dict(Phi=Phi, Gamma_u=np.broadcast_to(np.asarray(Gamma_u, float), (B, n, m)),
               K=np.broadcast_to(np.asarray(K, float), (B, m, n)),
               E=np.ones((B, m)) if effectiveness is None
               else np.broadcast_to(np.asarray(effectiveness, float), (B, m)),
               d_in=_steps("input_delay", input_delay, B))
    L = _reach(ops["d_in"])
    Ls = 0
    if Gamma_d is not None:
        ops["Gamma_d"] = np.broadcast_to(np.asarray(Gamma_d, float), (B, n, n))
        ops["d_st"] = _steps("state_delay", 0.0 if state_delay is None else state_delay, B)
        Ls = _reach(ops["d_st"])
    return _loop_matrix(ops, n, m, L, Ls, np)


def _steps(name, delay, B) -> np.ndarray:
    """A delay in steps, ``(B,)``, finite and ``>= 0`` (a negative one would wrap around the
    history and give a plausible, wrong matrix)."""
    d = np.broadcast_to(np.asarray(delay, float), (B,))
    if not np.all(np.isfinite(d)) or np.any(d < 0):
        raise ValueError(f"{name} must be finite and >= 0 steps, got {delay!r}")
    return d


def _reach(d) -> int:
    """Largest whole number of past samples the (fractional) delays ``d`` read."""
    return int(np.max(np.ceil(d - 1e-9))) if d.size else 0


def spectral_radius(F, *, threads: int | None = None) -> np.ndarray:
    """``max |eig(F_b)|`` for every ``F_b`` of ``F`` ``(B, N, N)``; ``(B,)`` float64.

    Identical matrices are decomposed once (a delay sweep over one plant repeats them), and
    the batch is split over ``threads`` (default: the CPU count) since LAPACK releases the GIL.
    """
    F = np.ascontiguousarray(F, dtype=float)
    B = F.shape[0]
    if B == 0:
        return np.zeros(0)
    flat = F.reshape(B, -1)
    uniq, inv = np.unique(flat, axis=0, return_inverse=True)
    U = uniq.reshape((-1,) + F.shape[1:])
    nt = max(1, min(threads or os.cpu_count() or 1, len(U) // 64 or 1))
    if nt == 1:
        out = _radius(U)
    else:
        with concurrent.futures.ThreadPoolExecutor(nt) as ex:
            out = np.concatenate(list(ex.map(_radius, np.array_split(U, nt))))
    return out[inv.reshape(-1)]


def _radius(F) -> np.ndarray:
    """``max |eig|`` of each of ``F`` ``(B, N, N)``, ``inf`` for a non-finite matrix (an
    optimiser's bad step has no spectrum: it is unstable)."""
    out = np.full(len(F), np.inf)
    finite = np.all(np.isfinite(F), axis=(1, 2))
    if np.any(finite):
        out[finite] = np.max(np.abs(np.linalg.eigvals(F[finite])), axis=-1)
    return out


def growth_flags(separation, eps: float = PROBE_EPS) -> jax.Array:
    """The growth test on a probe trajectory.

    Args:
        separation: ``(W, B)``: per window of the last half of the horizon (oldest first) the
            peak ``max_i |x2_i - x_i|`` between the loop and a copy started
            ``eps`` away (same disturbance, delays and controller).

    Returns:
        ``(B,)`` bool: the separation grows by at least ``GROWTH_STEP`` from window to window
        and ends at least ``GROWTH_TOTAL`` times the initial offset. A stable loop forgets the
        offset (the separation decays); an unstable one amplifies it whatever the disturbance
        does, so random roads and manoeuvres do not trigger it; a bounded loop that does not
        contract (a robust law chattering inside its ultimate bound) saturates the
        separation and is not called unstable either.
    """
    steps = jnp.all(separation[1:] >= GROWTH_STEP * separation[:-1], axis=0)
    return steps & (separation[-1] >= GROWTH_TOTAL * eps)


def loop_radius(plant, gain, effectiveness, input_delay, state_delay, batch_shape, *,
                max_steps_in: int = 0, max_steps_st: int = 0, budget=None):
    """Spectral radius of every sample's sampled loop, ``batch_shape`` flattened to ``(B,)``,
    or ``None`` when the eigenvalue work (distinct samples x ``25 N^3`` flops eagerly,
    ``48 N^3`` per sample under ``jit``) would exceed ``budget`` (default
    :data:`SPECTRAL_BUDGET`; then the caller falls back to the growth test).

    Args:
        plant: a :class:`~jaxsusp.discretize.DiscretePlant` (batch axes broadcastable to
            ``batch_shape``).
        gain: state gain ``(m, n)`` or ``S + (m, n)`` (``controller.state_gain(n)``).
        effectiveness: actuator effectiveness, scalar, ``(m,)`` or ``S + (m,)``; ``None``: 1.
        input_delay: ``None``, or the input delay's offsets in steps, scalar or ``(B,)``.
        state_delay: ``None``, or the state delay's offsets in steps, scalar or ``(B,)``.
        batch_shape: ``S``.
        max_steps_in: static number of past commands the input delay can reach (needed when
            the offsets are traced: the ring buffer's capacity minus one).
        max_steps_st: the same for past states and the state delay.

    Computed on the host (LAPACK) outside any gradient: stability is a verdict, not a
    differentiable quantity. Concrete operands go to LAPACK on the host (identical samples
    decomposed once, the batch split over threads); traced ones to XLA's eigenvalue routine.
    """
    S = tuple(batch_shape)
    B = math.prod(S)
    n, m = plant.Phi.shape[-1], plant.Gamma_u.shape[-1]
    full = lambda a, ev: jnp.broadcast_to(jnp.asarray(a), S + ev).reshape((B,) + ev)  # noqa: E731
    eff = jnp.ones((m,)) if effectiveness is None else jnp.asarray(effectiveness, float)
    if eff.ndim == 0:
        eff = jnp.full((m,), eff)
    ops = dict(Phi=full(plant.Phi, (n, n)), Gamma_u=full(plant.Gamma_u, (n, m)),
               K=full(gain, (m, n)), E=full(eff, (m,)),
               d_in=jnp.zeros((B,)) if input_delay is None
               else full(input_delay, ()).astype(float))
    if state_delay is not None:
        ops.update(Gamma_d=full(plant.Gamma_d, (n, n)), d_st=full(state_delay, ()).astype(float))

    budget = SPECTRAL_BUDGET if budget is None else float(budget)
    L = 0 if input_delay is None else int(max_steps_in)
    Ls = 0 if state_delay is None else int(max_steps_st)
    N = n + m * L + n * Ls
    if not any(isinstance(v, jax.core.Tracer) for v in ops.values()):
        a = {k: np.asarray(v, dtype=float) for k, v in ops.items()}
        # distinct samples only: a delay sweep over a few plants repeats most of them
        rows = np.concatenate([v.reshape(B, -1) for v in a.values()], axis=1)
        _, first, inv = np.unique(rows, axis=0, return_index=True, return_inverse=True)
        if 25.0 * N ** 3 * len(first) > budget:
            return None
        u = {k: v[first] for k, v in a.items()}
        # samples grouped by the history their own delays reach: a sample delayed 5 steps in
        # a sweep up to 30 gets an (n + 5 m)-square matrix, not (n + 30 m) (the extra ring
        # slots only add zero eigenvalues), a fifth of the eigenvalue work for uniform delays
        reach = np.stack([np.ceil(u[k] - 1e-9) if k in u else np.zeros(len(first))
                          for k in ("d_in", "d_st")], axis=1)
        groups, which = np.unique(reach, axis=0, return_inverse=True)
        parts = [np.flatnonzero(which.reshape(-1) == g) for g in range(len(groups))]

        def group_radius(ix):
            F = delayed_loop_matrix(u["Phi"][ix], u["Gamma_u"][ix], u["K"][ix],
                                    input_delay=u["d_in"][ix], effectiveness=u["E"][ix],
                                    Gamma_d=u["Gamma_d"][ix] if "Gamma_d" in u else None,
                                    state_delay=u["d_st"][ix] if "d_st" in u else None)
            return _radius(F)   # the samples are distinct already: no second np.unique

        rad = np.empty(len(first))
        # LAPACK releases the GIL: groups (or halves of one group) side by side on the CPUs
        chunks = [c for ix in parts for c in np.array_split(ix, max(1, min(
            os.cpu_count() or 1, len(ix) // 64)))]
        with concurrent.futures.ThreadPoolExecutor(os.cpu_count() or 1) as ex:
            for ix, r in zip(chunks, ex.map(group_radius, chunks)):
                rad[ix] = r
        return jnp.asarray(rad[inv.reshape(-1)])
    if 48.0 * N ** 3 * B > budget:
        return None
    # traced (jit, a sharded Monte-Carlo chunk): the same matrix in XLA, and its radius by
    # repeated squaring, matrix products only (a host callback does not partition over
    # devices, and batched LAPACK calls once deadlocked two host devices' thread pool)
    ops = jax.lax.stop_gradient(ops)
    return gelfand_radius(_loop_matrix(ops, n, m, L, Ls))


SQUARINGS = 24
"""Repeated squarings of :func:`gelfand_radius`: the bound uses the ``2^24``-th power."""
GELFAND_TOL = 1e-5
"""Relative excess of :func:`gelfand_radius` over the true radius it allows for: with
``2^24`` powers, a transient constant up to ``e^100`` costs less than this."""


def gelfand_radius(F, squarings: int = SQUARINGS) -> jax.Array:
    """Upper bound ``||F^j||^(1/j)``, ``j = 2^squarings``, of the spectral radius of every
    ``F_b`` of ``F`` ``(B, N, N)``: ``(B,)`` (``inf`` for a non-finite matrix).

    Gelfand's formula: the bound is never below the radius and, with ``j = 2^24``, exceeds it
    by less than :data:`GELFAND_TOL` relatively unless the loop's transient gain exceeds
    ``e^100``. Each squaring is normalised by the largest entry and its logarithm kept, so
    nothing overflows. Matrix products only: jit-, vmap- and sharding-friendly.
    """
    finite = jnp.all(jnp.isfinite(F), axis=(-2, -1))
    F = jnp.where(finite[:, None, None], F, 0.0)
    s0 = jnp.max(jnp.abs(F), axis=(-2, -1))
    F = F / jnp.where(s0 > 0, s0, 1.0)[:, None, None]
    log0 = jnp.log(jnp.where(s0 > 0, s0, 1.0))

    def square(i, c):
        G, logs = c
        G = G @ G
        s = jnp.max(jnp.abs(G), axis=(-2, -1))
        ok = s > 0
        G = G / jnp.where(ok, s, 1.0)[:, None, None]
        # log ||F^(2^(i+1))|| = 2 log ||F^(2^i)|| + log s; a nilpotent matrix reaches 0
        return G, jnp.where(ok, 2.0 * logs + jnp.log(jnp.where(ok, s, 1.0)), -jnp.inf)

    _, logs = jax.lax.fori_loop(0, squarings, square, (F, log0))
    # the max-entry norm is within a factor N of the spectral norm: irrelevant after 2^24
    rad = jnp.exp(logs / 2.0 ** squarings)
    rad = jnp.where(s0 > 0, rad, 0.0)
    return jnp.where(finite, rad, jnp.inf)


def _one_hot_taps(d, L, xp=jnp):
    """Read weights ``(B, L + 1)`` of (fractional) offsets ``d`` ``(B,)`` in steps."""
    d0 = xp.floor(d + 1e-9)
    f = xp.clip(d - d0, 0.0, 1.0)
    f = xp.where(f < 1e-9, 0.0, f)
    i = d0.astype(xp.int32)
    eye = xp.eye(L + 2, dtype=f.dtype)[:, :L + 1]  # row L + 1 is zero: i + 1 past the end
    return (1.0 - f)[:, None] * eye[i] + f[:, None] * eye[xp.minimum(i + 1, L + 1)]


def _loop_matrix(ops, n, m, L, Ls, xp=jnp):
    """The matrix of :func:`delayed_loop_matrix` with static history lengths ``L``
    (commands) and ``Ls`` (states), in ``xp``: ``jax.numpy`` for traced operands, NumPy for
    concrete ones (one builder; NumPy because ~100 eager JAX ops per matrix cost more than
    the eigenvalues)."""
    Phi, K = ops["Phi"], ops["K"]
    B = Phi.shape[0]
    GE = ops["Gamma_u"] * ops["E"][:, None, :]
    c = _one_hot_taps(ops["d_in"], L, xp)
    top = [Phi + c[:, 0, None, None] * (GE @ K)]
    top += [c[:, j, None, None] * GE for j in range(1, L + 1)]
    if Ls:
        Gd = ops["Gamma_d"]
        sw = _one_hot_taps(ops["d_st"], Ls, xp)
        top[0] = top[0] + sw[:, 0, None, None] * Gd
        top += [sw[:, j, None, None] * Gd for j in range(1, Ls + 1)]
    elif "Gamma_d" in ops:
        top[0] = top[0] + ops["Gamma_d"]
    N = n + m * L + n * Ls
    rows = [xp.concatenate(top, axis=-1)]
    z = lambda r, c_: xp.zeros((B, r, c_), Phi.dtype)  # noqa: E731
    if L:
        shift = xp.broadcast_to(xp.eye(m * (L - 1), m * L, dtype=Phi.dtype), (B, m * (L - 1),
                                                                              m * L))
        rows.append(xp.concatenate([K, z(m, N - n)], axis=-1))
        rows.append(xp.concatenate([z(m * (L - 1), n), shift, z(m * (L - 1), n * Ls)],
                                   axis=-1))
    if Ls:
        eye = xp.broadcast_to(xp.eye(n, dtype=Phi.dtype), (B, n, n))
        shift = xp.broadcast_to(xp.eye(n * (Ls - 1), n * Ls, dtype=Phi.dtype),
                                (B, n * (Ls - 1), n * Ls))
        rows.append(xp.concatenate([eye, z(n, m * L + n * Ls)], axis=-1))
        rows.append(xp.concatenate([z(n * (Ls - 1), n + m * L), shift], axis=-1))
    return xp.concatenate(rows, axis=-2)
