"""A controller of your own, run by the public ``simulate``: Karnopp's skyhook damper.

The sprung mass is pushed against its absolute velocity as if a damper tied it to the sky,
``u = -c_sky x2'`` (Karnopp, Crosby & Harwood, 1974). Gains from someone else: seed 003's
target model asks for skyhook damping ``C_t = 1.67 1/s`` per unit sprung mass (Burkan et
al., Eq. 40), so ``c_sky = C_t ms`` [N s/m] on seed 003's quarter car (Table 1).

What the class provides is the contract of :class:`jaxsusp.protocols.Controller`
(``docs/extending.md``): ``init``/``step`` on batch-last signals, ``event_ndims`` to declare
``c_sky`` a per-sample scalar (so a batch of gains runs in one call and splits into blocks
correctly), and ``state_gain`` so that ``simulate`` decides stability from the spectral
radius of the linear loop. Run: ``python examples/extending_controller.py``.
"""
from __future__ import annotations

import dataclasses
from typing import ClassVar

import jax
import jax.numpy as jnp
import numpy as np

from jaxsusp import presets, roads
from jaxsusp.pytree import pytree_dataclass
from jaxsusp.simulate import simulate

BODY_VELOCITY = 1      # x = [x2 - x1, x2', x1 - x_r, x1'] of plants.quarter_car
C_T = 1.67             # 1/s, seed 003 Eq. 40: skyhook damping per unit sprung mass


@pytree_dataclass
@dataclasses.dataclass(frozen=True)
class Skyhook:
    """``u = -c_sky x2'`` [N]; ``c_sky`` [N s/m], scalar or per sample (shape ``S``)."""

    c_sky: jax.Array
    event_ndims: ClassVar[dict] = {"c_sky": 0}

    def init(self, n_batch):
        """Stateless: ``()``."""
        return ()

    def step(self, state, y, t):
        """``y`` ``(n, B)`` -> ``u`` ``(1, B)``; ``c_sky`` is a scalar or ``(B,)`` here."""
        return state, (-self.c_sky * y[BODY_VELOCITY])[None, :]

    def state_gain(self, n_states):
        """The same law as a gain on the full state, ``S + (1, n_states)``."""
        c = jnp.asarray(self.c_sky)
        return jnp.zeros(c.shape + (1, n_states)).at[..., 0, BODY_VELOCITY].set(-c)


def run(c_sky, *, block_size=None, seconds=2.0, dt=1e-3):
    """Seed 003's quarter car on an ISO class-C road at 20 m/s under :class:`Skyhook`."""
    plant = presets.PRESETS["quarter_burkan2017"].build()
    w = roads.iso_road(0, dt, int(round(seconds / dt)), 20.0, "C").w         # (T, 1) m/s
    return simulate(plant, Skyhook(jnp.asarray(c_sky, float)), w, dt=dt, save_every=1,
                    block_size=block_size)


if __name__ == "__main__":
    ms = presets.PRESETS["quarter_burkan2017"].params["ms"]
    c = C_T * ms * np.array([0.5, 1.0, 2.0])
    res = run(c)
    rms = np.sqrt(np.asarray(res.sum_sq)[:, 0] / res.n_steps)
    for ci, r, rho in zip(c, rms, np.asarray(res.spectral_radius)):
        print(f"c_sky = {ci:7.1f} N s/m: RMS {res.output_names[0]} = {r:.4g}, "
              f"loop spectral radius {rho:.6f}")
