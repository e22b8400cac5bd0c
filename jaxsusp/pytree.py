"""Frozen dataclasses as JAX pytrees, and the batch layout of their per-sample fields.

A controller, an actuator or a plant is a frozen dataclass whose array fields are its
parameters (pytree leaves, so ``grad`` and ``vmap`` reach them) and whose *static* fields
configure it (part of the tree structure: a change recompiles). :func:`pytree_dataclass`
registers such a class, :func:`static` marks a static field.

Per-sample parameters are declared, not guessed: the class attribute ``event_ndims``
(``{field name: rank of one sample's value}``, default rank 0) says which leading axes of a
field are batch axes. A field whose value has more axes than its event rank carries the
batch ``S`` in front; :func:`batch_last` moves those axes to one trailing axis ``B`` (the
simulator's layout), and :func:`per_sample_leaves` reports, leaf by leaf, which ones it
moved, so that code splitting a batch into blocks knows what to split.
"""
from __future__ import annotations

import dataclasses
import math

import jax
import jax.numpy as jnp
import numpy as np

__all__ = ["pytree_dataclass", "static", "batch_last", "per_sample_leaves", "event_ndim",
           "batched_field"]


def pytree_dataclass(cls):
    """Register the dataclass ``cls`` as a pytree: fields made by :func:`static` are static
    (metadata, hashed into the compile key), every other field is a leaf. Returns ``cls``."""
    fields = [f.name for f in dataclasses.fields(cls)]
    static_names = [f.name for f in dataclasses.fields(cls) if f.metadata.get("static")]
    jax.tree_util.register_dataclass(
        cls, data_fields=[f for f in fields if f not in static_names],
        meta_fields=static_names)
    return cls


def static(default=dataclasses.MISSING, **kw):
    """A static dataclass field (configuration, not a parameter: never traced or batched)."""
    return dataclasses.field(default=default, metadata={"static": True}, **kw)


def event_ndim(obj, name: str) -> int:
    """Rank of one sample's value of field ``name`` of ``obj`` (``obj.event_ndims``, else 0)."""
    return int(getattr(obj, "event_ndims", {}).get(name, 0))


def _leaf_batch_last(leaf, ev: int, batch_shape: tuple[int, ...]):
    leaf = jnp.asarray(leaf)
    if leaf.ndim <= ev:
        return leaf  # shared by all samples
    lead = leaf.shape[: leaf.ndim - ev]
    try:
        jnp.broadcast_shapes(lead, batch_shape)
    except ValueError:
        raise ValueError(f"parameter batch axes {lead} do not match the plant batch {batch_shape}")
    shape_ev = leaf.shape[leaf.ndim - ev :]
    full = jnp.broadcast_to(leaf, tuple(batch_shape) + shape_ev)
    flat = full.reshape((math.prod(batch_shape),) + shape_ev)
    return jnp.moveaxis(flat, 0, -1)


def batch_last(obj, batch_shape: tuple[int, ...]):
    """Move the leading batch axes of every per-sample field of ``obj`` to a single last axis.

    ``obj`` is a controller, an actuator, a plant, or any dataclass with ``event_ndims``;
    nested dataclasses are converted recursively. A field value of shape ``S' + event``
    (``S'`` broadcasting to ``batch_shape`` ``S``) becomes ``event + (prod S,)``; array fields
    missing from ``event_ndims`` are per-sample scalars (event rank 0); values with no batch
    axes, Python scalars and static fields are shared and left alone. Anything that is not a
    dataclass is returned unchanged.
    """
    if not dataclasses.is_dataclass(obj):
        return obj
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
            changes[f.name] = _leaf_batch_last(v, event_ndim(obj, f.name), batch_shape)
    return dataclasses.replace(obj, **changes)


def per_sample_leaves(tree) -> tuple[bool, ...]:
    """For each leaf of ``tree`` (in ``jax.tree_util.tree_leaves`` order): does it carry the
    batch as its last axis?

    ``tree`` is in the layout :func:`batch_last` makes. A leaf is per-sample when it is the
    array value of a dataclass field with more axes than the field's declared event rank
    (exactly the fields :func:`batch_last` moved); every other leaf (a shared parameter,
    a Python scalar, a leaf of a non-dataclass container) is shared.
    """
    flat, _ = jax.tree_util.tree_flatten_with_path(tree)
    return tuple(_is_per_sample(tree, path, leaf) for path, leaf in flat)


def _is_per_sample(tree, path, leaf) -> bool:
    if not hasattr(leaf, "ndim") or not path:
        return False
    node = tree
    for entry in path[:-1]:
        if not isinstance(entry, jax.tree_util.GetAttrKey):
            return False
        node = getattr(node, entry.name)
    last = path[-1]
    if not (isinstance(last, jax.tree_util.GetAttrKey) and dataclasses.is_dataclass(node)):
        return False
    return leaf.ndim > event_ndim(node, last.name)


def batched_field(obj, name: str) -> jax.Array:
    """Field ``name`` of a batch-last ``obj``, ready to broadcast against batch-last signals.

    Inside ``step`` a per-sample field is ``event + (B,)`` and a shared one has its event
    shape only (its declared rank, or less: a scalar for a vector field); the shared one gets
    a trailing axis of 1, so ``batched_field(self, "a0") * y`` works for both without a
    branch on ``ndim`` in the law.
    """
    v = jnp.asarray(getattr(obj, name))
    return v if v.ndim > event_ndim(obj, name) else v[..., None]
