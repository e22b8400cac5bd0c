"""The worked extension examples (docs/extending.md) run through the public simulate and
agree with independent oracles: the user's skyhook law with the built-in state feedback of
the same gain, the user's sample-and-hold delay with delays.Fixed (a hold of one step is a
constant delay) and with an explicit delay history (delays.TimeVarying)."""
import importlib.util
import pathlib
import sys

import jax.numpy as jnp
import numpy as np
import pytest

from jaxsusp import controllers, delays, presets, protocols
from jaxsusp.simulate import simulate

ROOT = pathlib.Path(__file__).resolve().parents[1]
DT = 1e-3


def _load(name):
    spec = importlib.util.spec_from_file_location(name, ROOT / "examples" / f"{name}.py")
    mod = importlib.util.module_from_spec(spec)
    sys.modules[name] = mod       # dataclasses resolve the module's annotations through it
    spec.loader.exec_module(mod)
    return mod


CTRL = _load("extending_controller")
DELAY = _load("extending_delay")


def _close(a, b, tol=1e-12):
    for f in ("sum_sq", "peak", "z", "u"):
        x, y = np.asarray(getattr(a, f)), np.asarray(getattr(b, f))
        assert x.shape == y.shape, f
        np.testing.assert_allclose(x, y, rtol=tol, atol=tol, err_msg=f)


def test_the_examples_satisfy_the_published_protocols():
    sky = CTRL.Skyhook(jnp.asarray(400.0))
    assert isinstance(sky, protocols.Controller) and isinstance(sky, protocols.LinearController)
    hold = DELAY.SampledHold(0.035, 0.01)
    assert isinstance(hold, protocols.DelayProcess) and delays.as_process(hold) is hold
    assert not isinstance(controllers.Passive(1), protocols.DelayProcess)


@pytest.mark.parametrize("block_size", [None, 2])
def test_skyhook_equals_the_built_in_state_feedback_of_its_gain(block_size):
    ms = presets.PRESETS["quarter_burkan2017"].params["ms"]
    c = CTRL.C_T * ms * np.array([0.5, 1.0, 2.0, 4.0, 8.0])           # N s/m, per sample
    mine = CTRL.run(c, block_size=block_size, seconds=0.5)
    K = np.zeros((5, 1, 4))
    K[:, 0, CTRL.BODY_VELOCITY] = -c
    plant = presets.PRESETS["quarter_burkan2017"].build()
    ref = simulate(plant, controllers.StateFeedback(K), _road(0.5), dt=DT, save_every=1)
    _close(mine, ref)
    # its state_gain is the same linear loop: the same spectral radius, decided the same way
    assert mine.stability_test == ref.stability_test == "spectral"
    np.testing.assert_allclose(mine.spectral_radius, ref.spectral_radius, rtol=1e-12)


def _road(seconds):
    from jaxsusp import roads

    return roads.iso_road(0, DT, int(round(seconds / DT)), 20.0, "C").w


def test_a_hold_of_one_step_is_the_fixed_delay():
    mine = DELAY.run(DELAY.SampledHold(0.035, DT), seconds=0.5)
    ref = DELAY.run(delays.Fixed(0.035), seconds=0.5)
    _close(mine, ref)


def test_the_sawtooth_equals_its_delay_history_given_explicitly():
    n = 500
    k = np.arange(n)
    # t - t_k on the step grid, written from the definition t_k = h floor(t / h)
    t = k * DT
    hist = 0.035 + (t - 0.01 * np.floor(t / 0.01 + 1e-9))
    mine = DELAY.run(DELAY.SampledHold(0.035, 0.01), seconds=n * DT)
    ref = DELAY.run(delays.TimeVarying(hist), seconds=n * DT)
    _close(mine, ref)
    # and the hold matters: not the constant transport delay alone
    const = DELAY.run(delays.Fixed(0.035), seconds=n * DT)
    assert np.max(np.abs(np.asarray(mine.z) - np.asarray(const.z))) > 1e-6


def test_a_per_sample_transport_delay_joins_the_batch():
    tau0 = np.array([0.0, 0.035, 0.07])
    batch = DELAY.run(DELAY.SampledHold(tau0, 0.01), seconds=0.4)
    assert np.asarray(batch.sum_sq).shape == (3, len(batch.output_names))
    for i, d in enumerate(tau0):
        one = DELAY.run(DELAY.SampledHold(float(d), 0.01), seconds=0.4)
        np.testing.assert_allclose(np.asarray(batch.z)[i], np.asarray(one.z), rtol=1e-12,
                                   atol=1e-12)
