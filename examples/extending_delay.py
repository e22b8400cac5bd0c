"""A delay process of your own, run by the public ``simulate``: a network delay plus a
sample-and-hold.

The controller's command crosses a network (transport delay ``tau0``) and is then held by
a zero-order hold that samples every ``h`` seconds, so at time ``t`` the actuator applies
the command of ``t_k - tau0``, ``t_k = h floor(t / h)``: the delay ``tau0 + (t - t_k)`` is a
sawtooth between ``tau0`` and ``tau0 + h - dt`` (the time-delay model of sampled-data
control, Mikheev, Sobolev & Fridman 1988; Fridman 2004). Numbers from someone else:
``tau0 = phi_l = 35 ms`` of seed 001 (its lower delay interval), ``h = 10 ms`` (a 100 Hz
network), on seed 001's quarter car (Table 3) with seed 003's skyhook damping
(``C_t = 1.67 1/s`` per unit sprung mass, as a state feedback on the body velocity).

What the class provides is the contract of :class:`jaxsusp.protocols.DelayProcess`
(``docs/extending.md``): ``max_delay`` (sizes the ring buffer), ``offsets`` (the delay in
steps, step by step), ``batch_shape`` (a per-sample ``tau0`` joins the batch) and
``random = False`` (no key needed). Run: ``python examples/extending_delay.py``.
"""
from __future__ import annotations

import dataclasses
from typing import ClassVar

import numpy as np

from jaxsusp import controllers, presets, roads
from jaxsusp.simulate import simulate


@dataclasses.dataclass(frozen=True)
class SampledHold:
    """Delay ``tau0 + (t mod h)`` [s]: transport ``tau0`` (scalar, or per sample ``S``) and a
    hold of period ``h`` [s] (a whole number of simulation steps)."""

    tau0: float | np.ndarray
    h: float
    random: ClassVar[bool] = False

    @property
    def batch_shape(self) -> tuple[int, ...]:
        """The shape of ``tau0``: one transport delay per sample, or ``()``."""
        return np.shape(self.tau0)

    def max_delay(self) -> float:
        """``max(tau0) + h`` [s], a bound of the sawtooth (it peaks at ``h - dt``)."""
        return float(np.max(self.tau0)) + float(self.h)

    def offsets(self, dt, n_steps, batch_shape, key=None):
        """``((n_steps,) + batch_shape`` delays [steps]``, True)``: varying step by step."""
        per_hold = int(round(self.h / dt))
        if per_hold < 1 or abs(per_hold * dt - self.h) > 1e-9 * self.h:
            raise ValueError(f"h = {self.h:g} s must be a whole number of steps of {dt:g} s")
        phase = np.arange(n_steps) % per_hold                           # steps since t_k
        steps = np.asarray(self.tau0, float) / dt + phase.reshape((-1,) + (1,) * len(batch_shape))
        return np.broadcast_to(steps, (n_steps,) + tuple(batch_shape)), True


def run(input_delay, *, seconds=1.0, dt=1e-3, **kw):
    """Seed 001's quarter car on an ISO class-C road at 20 m/s, skyhook law, ``input_delay``."""
    preset = presets.PRESETS["quarter_it2_nonfragile"]
    w = roads.iso_road(0, dt, int(round(seconds / dt)), 20.0, "C").w         # (T, 1) m/s
    c_sky = 1.67 * preset.params["ms"]                                       # N s/m
    skyhook = controllers.StateFeedback(np.array([[0.0, -c_sky, 0.0, 0.0]]))
    return simulate(preset.build(), skyhook, w, dt=dt, input_delay=input_delay, save_every=1,
                    **kw)


if __name__ == "__main__":
    for d in (None, SampledHold(0.035, 0.01), SampledHold(np.array([0.0, 0.035, 0.07]), 0.01)):
        res = run(d)
        rms = np.sqrt(np.asarray(res.sum_sq)[..., 0] / res.n_steps)
        print(f"{d!r:60.60}: RMS {res.output_names[0]} = {np.round(rms, 4)}, "
              f"unstable {np.asarray(res.unstable)} ({res.stability_test} test)")
