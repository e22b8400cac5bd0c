"""Controllers as pure ``(init, step)`` pairs over pytrees of parameters.

A controller is a frozen dataclass registered as a pytree: its array fields are the
parameters (``grad`` reaches every gain), its static fields configure it. Two methods:

- ``init(n_batch) -> state``: the controller's internal state (``()`` if stateless);
- ``step(state, y, t) -> (state, u)``: ``y`` is the measurement, shape ``(n, B)`` (the plant
  state; output feedback picks its rows), ``t`` the time [s], ``u`` the commanded input,
  shape ``(m, B)`` [N or rad].

Layout: inside the simulator every signal has the batch as its **last** axis (structure of
arrays), so that XLA emits vector loops over the batch. Users give per-sample parameters with
*leading* batch axes like the plant's (for example ``K`` of shape ``S + (m, n)``); the class
attribute ``event_ndims`` states the rank of one sample's parameter, so :func:`batch_last`
can move the batch axes of exactly those fields to the end.
"""
from __future__ import annotations

import dataclasses
import math
from typing import Any, Callable, ClassVar

import jax
import jax.numpy as jnp
import numpy as np


def _pytree(cls):
    fields = [f.name for f in dataclasses.fields(cls)]
    static = [f.name for f in dataclasses.fields(cls) if f.metadata.get("static")]
    jax.tree_util.register_dataclass(
        cls, data_fields=[f for f in fields if f not in static], meta_fields=static
    )
    return cls


def static(default=dataclasses.MISSING, **kw):
    return dataclasses.field(default=default, metadata={"static": True}, **kw)


def matvec(M, x):
    """``M x`` over a batch: ``M`` ``(r, c)`` (shared) or ``(r, c, B)``; ``x`` ``(c, B)`` -> ``(r, B)``."""
    if M.ndim == 2:
        return M @ x
    return jnp.sum(M * x[None, :, :], axis=1)


def _leaf_batch_last(leaf, event_ndim: int, batch_shape: tuple[int, ...]):
    leaf = jnp.asarray(leaf)
    if leaf.ndim <= event_ndim:
        return leaf  # shared by all samples
    lead = leaf.shape[: leaf.ndim - event_ndim]
    try:
        jnp.broadcast_shapes(lead, batch_shape)
    except ValueError:
        raise ValueError(f"parameter batch axes {lead} do not match the plant batch {batch_shape}")
    ev = leaf.shape[leaf.ndim - event_ndim :]
    full = jnp.broadcast_to(leaf, tuple(batch_shape) + ev)
    flat = full.reshape((math.prod(batch_shape),) + ev)
    return jnp.moveaxis(flat, 0, -1)


def batch_last(obj, batch_shape: tuple[int, ...]):
    """Move the leading batch axes of every per-sample field of ``obj`` to a single last axis.

    ``obj`` is a controller, an :class:`Actuator`, or any dataclass with ``event_ndims``;
    nested dataclasses are converted recursively. Array fields missing from ``event_ndims``
    are treated as per-sample scalars (event rank 0); Python scalars and static fields are
    shared and left alone.
    """
    if not dataclasses.is_dataclass(obj):
        return obj
    ev = getattr(obj, "event_ndims", {})
    changes = {}
    for f in dataclasses.fields(obj):
        if f.metadata.get("static"):
            continue
        v = getattr(obj, f.name)
        if v is None:
            continue
        if dataclasses.is_dataclass(v):
            changes[f.name] = batch_last(v, batch_shape)
        elif isinstance(v, (jax.Array, np.ndarray)):
            changes[f.name] = _leaf_batch_last(v, ev.get(f.name, 0), batch_shape)
    return dataclasses.replace(obj, **changes)


# --------------------------------------------------------------------------------------


@_pytree
@dataclasses.dataclass(frozen=True)
class Passive:
    """No control: ``u = 0`` for ``n_inputs`` actuators."""

    n_inputs: int = static(1)

    def init(self, n_batch):
        return ()

    def step(self, state, y, t):
        return state, jnp.zeros((self.n_inputs, y.shape[-1]), y.dtype)


@_pytree
@dataclasses.dataclass(frozen=True)
class StateFeedback:
    """``u = K x``; ``K`` ``(m, n)`` or ``S + (m, n)`` [SI: N per state unit]."""

    K: jax.Array
    event_ndims: ClassVar[dict] = {"K": 2}

    def init(self, n_batch):
        return ()

    def step(self, state, y, t):
        return state, matvec(self.K, y)


@_pytree
@dataclasses.dataclass(frozen=True)
class OutputFeedback:
    """``u = K y`` with ``y = x[rows]``; ``K`` ``(m, len(rows))`` or ``S + (m, len(rows))``."""

    K: jax.Array
    rows: tuple[int, ...] = static()
    event_ndims: ClassVar[dict] = {"K": 2}

    def init(self, n_batch):
        return ()

    def step(self, state, y, t):
        return state, matvec(self.K, y[jnp.asarray(self.rows)])


@_pytree
@dataclasses.dataclass(frozen=True)
class FuzzyStateFeedback:
    """Parallel distributed compensation ``u = sum_j g_j(xi) K_j x`` over ``r`` rules.

    Fields:
        rule_gains: ``(r, m, n)`` (or ``S + (r, m, n)``) rule gains; for output feedback set
            ``rows`` and give ``(r, m, len(rows))``.
        premise: premise variable per sample (for example ``1/ms`` [1/kg]), shape ``S`` or
            scalar, used when the premise is a plant parameter; ``None`` when it is measured.
        grades: static ``f(premise) -> (r,) + premise.shape`` normalised grades (sum 1).
        premise_from_state: static ``f(y (n, B), t) -> (B,)`` for measured premises.
        rows: static measured rows (``None``: full state).
    """

    rule_gains: jax.Array
    premise: jax.Array | None = None
    grades: Callable = static(None)
    premise_from_state: Callable | None = static(None)
    rows: tuple[int, ...] | None = static(None)
    event_ndims: ClassVar[dict] = {"rule_gains": 3, "premise": 0}

    def init(self, n_batch):
        return ()

    def step(self, state, y, t):
        if self.premise_from_state is not None:
            xi = self.premise_from_state(y, t)
        else:
            xi = jnp.broadcast_to(self.premise, (y.shape[-1],))
        g = self.grades(xi)  # (r, B)
        yy = y if self.rows is None else y[jnp.asarray(self.rows)]
        Kj = self.rule_gains
        if Kj.ndim == 3:  # shared rule gains: (r, m, n) x (n, B) -> (r, m, B)
            uj = jnp.einsum("rmn,nb->rmb", Kj, yy)
        else:
            uj = jnp.sum(Kj * yy[None, None], axis=2)
        return state, jnp.sum(g[:, None, :] * uj, axis=0)


def linear_grades(lo, hi):
    """Two-rule memberships linear in the premise on ``[lo, hi]``: rule 0 is 1 at ``lo``,
    rule 1 is 1 at ``hi``; clipped outside. Returns ``f(xi) -> (2,) + xi.shape``."""

    def f(xi):
        g1 = jnp.clip((xi - lo) / (hi - lo), 0.0, 1.0)
        return jnp.stack([1.0 - g1, g1])

    return f


@_pytree
@dataclasses.dataclass(frozen=True)
class NonFragile:
    """Non-fragile gain perturbation ``K -> (I + H F(t) E) K`` applied to ``inner``'s output.

    ``H`` ``(m, r)``, ``E`` ``(r, m)``; ``F`` a static ``f(t) -> (r, r)`` with ``F^T F <= I``
    (the caller's contract). Seed 001's Table 4 cases are ``H = E``-scalars: ``(1, 1, 0.2)``
    gives ``Delta K = 0.2 K``.
    """

    inner: Any
    H: jax.Array
    E: jax.Array
    F: Callable = static(None)
    event_ndims: ClassVar[dict] = {"H": 2, "E": 2}

    def init(self, n_batch):
        return self.inner.init(n_batch)

    def step(self, state, y, t):
        state, u = self.inner.step(state, y, t)
        HFE = self.H @ jnp.atleast_2d(self.F(t)) @ self.E if self.H.ndim == 2 else (
            jnp.einsum("mrb,rs,skb->mkb", self.H, jnp.atleast_2d(self.F(t)), self.E))
        return state, u + matvec(HFE, u)


@_pytree
@dataclasses.dataclass(frozen=True)
class Actuator:
    """What the actuator does to the (delayed) command: ``u = effectiveness * clip(u_cmd,
    -u_max, u_max)``.

    ``u_max``: ``(m,)`` or scalar bound [N or rad] (``inf``: no saturation); ``effectiveness``:
    ``(m,)`` or scalar in ``[0, 1]`` (1: healthy, 0.1: 90 % thrust loss); both may carry leading
    batch axes ``S`` for Monte-Carlo runs.
    """

    u_max: jax.Array | float = math.inf
    effectiveness: jax.Array | float = 1.0
    event_ndims: ClassVar[dict] = {"u_max": 1, "effectiveness": 1}

    def __call__(self, u):
        """``u`` ``(m, B)`` -> applied ``(m, B)``."""
        um, eff = jnp.asarray(self.u_max), jnp.asarray(self.effectiveness)
        um = um if um.ndim > 1 else um.reshape(-1, 1)
        eff = eff if eff.ndim > 1 else eff.reshape(-1, 1)
        return eff * jnp.clip(u, -um, um)


def actuator(u_max=math.inf, effectiveness=1.0) -> Actuator:
    """Validated :class:`Actuator`: ``u_max > 0`` (may be ``inf``), ``effectiveness`` in
    ``[0, 1]``, neither NaN."""
    um, eff = jnp.asarray(u_max, dtype=float), jnp.asarray(effectiveness, dtype=float)
    if not isinstance(um, jax.core.Tracer) and (jnp.any(jnp.isnan(um)) or jnp.any(um <= 0)):
        raise ValueError(f"u_max must be > 0 (N or rad, inf allowed), got {u_max!r}")
    if not isinstance(eff, jax.core.Tracer) and (
        jnp.any(jnp.isnan(eff)) or jnp.any(eff < 0) or jnp.any(eff > 1)
    ):
        raise ValueError(f"effectiveness must be in [0, 1], got {effectiveness!r}")
    return Actuator(um, eff)
