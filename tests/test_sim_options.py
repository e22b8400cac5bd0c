"""simulate's configuration objects (jaxsusp.options): the same runs as the flags, to the
last bit; each validates itself naming the parameter; an object and its flags together are
refused. And the batch blocks split only the declared per-sample operands."""
import dataclasses

import jax.numpy as jnp
import numpy as np
import pytest

from jaxsusp import controllers as C, delays, plants
from jaxsusp.options import Delays, Execution, Save
from jaxsusp.simulate import simulate

DT = 1e-3
T = 300
K = np.array([[-2000.0, -1500.0, 500.0, 100.0]])
FIELDS = ("sum_sq", "peak", "n_violations", "diverged_at", "unstable", "spectral_radius",
          "t", "z", "u", "x")


def car(ms=400.0):
    return plants.quarter_car(ms=ms, mu=45.0, ks=20e3, cs=1.5e3, kt=180e3, z_max=0.08,
                              u_max=2500.0)


def road():
    t = np.arange(T) * DT
    return (0.05 * np.sin(2 * np.pi * 1.5 * t))[:, None]


def _same(a, b):
    for f in FIELDS:
        x, y = getattr(a, f), getattr(b, f)
        assert (x is None) == (y is None), f
        if x is not None:
            np.testing.assert_array_equal(np.asarray(x), np.asarray(y), err_msg=f)
    assert (a.n_steps, a.dt, a.stability_test) == (b.n_steps, b.dt, b.stability_test)


CASES = [
    (dict(input_delay=0.0125, fractional_delay=True, save_every=5, save_states=True),
     dict(delays=Delays(input=0.0125, fractional=True), save=Save(every=5, states=True))),
    (dict(input_delay=delays.BernoulliTwoInterval(0.8, 0.01, 0.03), delay_rounding="nearest",
          key=7, dtype=jnp.float32, unroll=2),
     dict(delays=Delays(input=delays.BernoulliTwoInterval(0.8, 0.01, 0.03),
                        rounding="nearest"), key=7,
          execution=Execution(dtype=jnp.float32, unroll=2))),
    (dict(input_delay=np.arange(6) * 0.002, delay_capacity=20, block_size=4, remat=True,
          save_every=10),
     dict(delays=Delays(input=np.arange(6) * 0.002, capacity=20),
          execution=Execution(block_size=4, remat=True), save=Save(every=10))),
]


@pytest.mark.parametrize("flags, objects", CASES)
def test_objects_give_the_flags_results_to_the_last_bit(flags, objects):
    plant = car(np.linspace(300.0, 500.0, 6))
    _same(simulate(plant, C.StateFeedback(K), road(), dt=DT, **flags),
          simulate(plant, C.StateFeedback(K), road(), dt=DT, **objects))


@pytest.mark.parametrize("objects, flag", [
    (dict(save=Save(every=2)), dict(save_every=2)),
    (dict(save=Save()), dict(save_states=False)),
    (dict(execution=Execution()), dict(block_size=8)),
    (dict(execution=Execution()), dict(dtype=jnp.float64)),
    (dict(delays=Delays(input=0.01)), dict(input_delay=0.01)),
    (dict(delays=Delays()), dict(delay_rounding="nearest")),
])
def test_an_object_and_its_flag_together_are_refused(objects, flag):
    (obj_name,), (flag_name,) = objects, flag
    with pytest.raises(TypeError, match=rf"{obj_name}=.*{flag_name}=.*not both"):
        simulate(car(), C.StateFeedback(K), road(), dt=DT, **objects, **flag)


@pytest.mark.parametrize("build, exc, fragment", [
    (lambda: Save(every=-1), ValueError, r"Save.every .*int >= 0, got -1"),
    (lambda: Save(every=2.0), ValueError, r"Save.every"),
    (lambda: Save(states=1), TypeError, r"Save.states .*True or False"),
    (lambda: Execution(unroll=0), ValueError, r"Execution.unroll .*int >= 1, got 0"),
    (lambda: Execution(block_size=0), ValueError, r"Execution.block_size .*int >= 1"),
    (lambda: Execution(dtype=jnp.int32), ValueError, r"float32 or float64.*int32"),
    (lambda: Execution(remat="yes"), TypeError, r"Execution.remat"),
    (lambda: Delays(rounding="floor"), ValueError, r"Delays.rounding.*'exact' or 'nearest'"),
    (lambda: Delays(capacity=30.5), ValueError, r"Delays.capacity.*positive int"),
    (lambda: Delays(fractional="no"), TypeError, r"Delays.fractional"),
])
def test_each_object_validates_itself_naming_the_parameter(build, exc, fragment):
    with pytest.raises(exc, match=fragment):
        build()


def test_a_wrong_object_type_is_named():
    with pytest.raises(TypeError, match="save= must be a jaxsusp.options.Save"):
        simulate(car(), C.StateFeedback(K), road(), dt=DT, save=Execution())


def test_objects_are_frozen_and_hashable():
    e = Execution(dtype=np.float32, block_size=64)
    assert e == Execution(dtype=jnp.float32, block_size=64)
    assert hash(e) == hash(Execution(dtype="float32", block_size=64))
    with pytest.raises(dataclasses.FrozenInstanceError):
        e.unroll = 3
    assert hash(Save(every=3)) == hash(Save(every=3))


def test_blocks_split_only_declared_per_sample_operands():
    """A shared gain whose last axis is as long as the batch (n = B = 4) stays shared: the
    blocks split what event_ndims declares, they do not guess from a trailing axis."""
    plant = car(np.linspace(300.0, 500.0, 4))                 # B = 4 = n states
    K4 = np.array([[-2000.0, -1500.0, 500.0, 100.0]])          # (1, 4): shared
    whole = simulate(plant, C.StateFeedback(K4), road(), dt=DT, save_every=1)
    blocks = simulate(plant, C.StateFeedback(K4), road(), dt=DT, save_every=1, block_size=2)
    for f in ("sum_sq", "z", "u"):
        np.testing.assert_allclose(np.asarray(getattr(blocks, f)),
                                   np.asarray(getattr(whole, f)), rtol=1e-12, atol=1e-15)
