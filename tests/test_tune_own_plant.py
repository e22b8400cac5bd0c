"""tune with a user's own plant: a constructor instead of a preset name, and saturation.

Oracles: the same batch built from a preset with every parameter overridden (fixed=,
incl. ct = 0); a direct ``simulate(..., actuator=controllers.actuator(u_max))``.
"""
import functools
import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from jaxsusp import controllers as ctl
from jaxsusp import delays
from jaxsusp import montecarlo as mc
from jaxsusp import plants, tune
from jaxsusp.simulate import simulate

jax.config.update("jax_enable_x64", True)

DT = 1e-3
USER = dict(ms=400.0, mu=45.0, ks=20e3, cs=1.5e3, kt=180e3)
CAR = functools.partial(plants.quarter_car, mu=45.0, ks=20e3, cs=1.5e3, kt=180e3,
                        z_max=0.08, u_max=2500.0)
SCEN = [tune.Bump(height=0.05, length=2.0, speed=(5.0, 8.0), start=0.05),
        tune.RandomRoad("B", (10.0, 20.0))]
SPEC = {"ms": mc.Uniform(350.0, 450.0), "input_delay": mc.Uniform(0.0, 0.004)}
NAMES = plants.quarter_car(**USER).output_names
FORCE = NAMES.index("force")
# a high gain (u = K x): its commands exceed the 2.5 kN bound on a 5 cm bump
K_HIGH = jnp.asarray([[-2e5, -1e4, 0.0, 0.0]])


def _batch(source, spec=SPEC, n=4, **kw):
    return tune.make_batch(7, source, spec, n, dt=DT, horizon=0.4, scenarios=SCEN,
                           weights=[0.5, 0.5], **kw)


def test_constructor_batch_equals_the_fully_overridden_preset():
    own = _batch(CAR)
    pre = _batch("quarter_it2_nonfragile",
                 fixed=dict(mu=45.0, ks=20e3, cs=1.5e3, kt=180e3, ct=0.0, z_max=0.08,
                            u_max=2500.0))
    for f in ("Phi", "Gamma_u", "Gamma_w", "C_z", "D_zu", "D_zw", "bounds"):
        np.testing.assert_array_equal(np.asarray(getattr(own.plant, f)),
                                      np.asarray(getattr(pre.plant, f)), err_msg=f)
    np.testing.assert_array_equal(np.asarray(own.w), np.asarray(pre.w))
    np.testing.assert_array_equal(np.asarray(own.delay), np.asarray(pre.delay))
    assert own.u_max is None and pre.u_max is None  # default: no saturation, as before
    # nothing borrowed from a preset: the constructor's own ct default (0) applies
    c0 = _batch(functools.partial(plants.quarter_car, **{k: v for k, v in USER.items()
                                                         if k != "ms"}, z_max=0.08))
    np.testing.assert_array_equal(np.asarray(c0.plant.Phi), np.asarray(own.plant.Phi))
    # a fully bound constructor (nothing sampled) still gives a batch axis
    one = _batch(functools.partial(plants.quarter_car, **USER), spec={}, n=3)
    assert one.plant.Phi.shape == (3, 4, 4) and one.w.shape[0] == 3


def test_unknown_and_missing_parameters_are_named():
    with pytest.raises(ValueError, match=r"\['mass'\].*not parameters"):
        _batch(CAR, spec={"mass": mc.Uniform(350.0, 450.0)})
    with pytest.raises(ValueError, match=r"\['kt2'\].*not parameters"):
        _batch(CAR, fixed={"kt2": 1.0})
    with pytest.raises(ValueError, match=r"required parameter\(s\) \['ms'\]"):
        _batch(CAR, spec={"input_delay": mc.Uniform(0.0, 0.004)})
    with pytest.raises(TypeError, match="not a built plant"):
        _batch(plants.quarter_car(**USER))
    with pytest.raises(ValueError, match=r"u_max = -1"):
        _batch(CAR, u_max=-1.0)


def test_u_max_saturates_training_exactly_as_simulate():
    free = _batch(CAR)
    sat = _batch(CAR, u_max=2500.0)
    c = ctl.StateFeedback(K_HIGH)
    r_free = tune.simulate_batch(c, free)
    r_sat = tune.simulate_batch(c, sat, save_every=1)
    assert float(jnp.max(r_free.peak[:, FORCE])) > 2500.0
    assert float(jnp.max(jnp.abs(r_sat.u))) <= 2500.0 + 1e-9
    assert float(jnp.max(r_sat.peak[:, FORCE])) <= 2500.0 + 1e-9
    direct = simulate(sat.plant, c, sat.w, dt=DT,
                      input_delay=delays.PerSample(sat.delay, max_seconds=sat.max_delay),
                      actuator=ctl.actuator(2500.0), delay_rounding="nearest", save_every=1)
    for f in ("sum_sq", "peak", "u"):
        np.testing.assert_allclose(np.asarray(getattr(r_sat, f)),
                                   np.asarray(getattr(direct, f)), rtol=1e-12, atol=1e-12)
    # "plant": the constructor's own force bound (u_max = 2500) per sample
    from_plant = _batch(CAR, u_max="plant")
    np.testing.assert_array_equal(np.asarray(from_plant.u_max), np.asarray(sat.u_max))


def test_minimize_on_the_users_car_with_saturation():
    train = _batch(CAR, n=2, u_max="plant")
    obj = tune.Objective({"body_acc": 1.0}, ("defl",), margin=0.0)
    K0 = jnp.asarray([[-1e3, -5e2, 0.0, 0.0]])
    J0 = float(tune.evaluate(ctl.StateFeedback(K0), train, obj, NAMES).objective)
    r = tune.refine(tune.state_feedback_policy(K0), train, obj, NAMES, steps=6, lr=0.3,
                    inner_steps=2, clip=None)
    assert r.feasible
    assert math.isfinite(r.opt.objective) and r.opt.objective <= J0 + 1e-12


def test_sensitivity_with_a_constructor():
    w = jnp.asarray(np.asarray(_batch(CAR, n=1).w[0]))
    f = tune.make_sensitivity(CAR, {"ms": 400.0}, ctl.StateFeedback(K_HIGH), w, dt=DT,
                              metric=lambda r: r.sum_sq[0], wrt=("ms",), u_max=2500.0)
    v, g = f({"ms": 400.0})
    assert math.isfinite(v) and math.isfinite(g["ms"])
    with pytest.raises(ValueError, match=r"\['mass'\]"):
        tune.make_sensitivity(CAR, {"ms": 400.0}, None, w, dt=DT, metric=len, wrt=("mass",))


@pytest.mark.parametrize("bad", [np.zeros(4), np.array([1.0, -1.0, 1.0, 1.0]),
                                 np.array([1.0, np.nan, 1.0, 1.0]), np.ones(3)])
def test_objective_weights_that_cannot_weigh_a_mean_are_refused(bad):
    import dataclasses
    b = _batch(CAR)
    b = dataclasses.replace(b, params={**b.params, tune.OBJECTIVE_WEIGHT_KEY: jnp.asarray(bad)})
    obj = tune.Objective(weights={"body_acc": 1.0}, constraints=("defl",))
    with pytest.raises(ValueError, match="objective_weight"):
        tune.evaluate(ctl.StateFeedback(K_HIGH / 10), b, obj, NAMES)
