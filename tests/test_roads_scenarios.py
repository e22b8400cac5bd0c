"""Training scenarios in jaxsusp.roads (moved from jaxsusp.tune, still importable there), the
road layout a plant asks for, montecarlo.Constant (formerly Fixed) and montecarlo.map_chunks.

Oracles: identity of the re-exported objects; the plants' own disturbance names and wheelbase
parameters; direct (unchunked) evaluation for map_chunks.
"""
import dataclasses

import jax.numpy as jnp
import numpy as np
import pytest

from jaxsusp import montecarlo as mc
from jaxsusp import presets, roads, tune


def test_tune_reexports_the_roads_scenarios():
    assert tune.Bump is roads.BumpScenario
    assert tune.RandomRoad is roads.RandomRoadScenario
    assert tune.scenario_mix is roads.scenario_mix
    for name in ("Bump", "RandomRoad", "scenario_mix"):
        assert name in tune.__all__
    for name in ("BumpScenario", "RandomRoadScenario", "scenario_mix", "scenario_wheelbase"):
        assert name in roads.__all__
    # the random-road *result* type keeps its name
    assert roads.RandomRoad._fields == ("w", "z")


def test_scenario_wheelbase_follows_the_plant():
    quarter = presets.build("quarter_it2_nonfragile")
    assert roads.scenario_wheelbase(quarter, dict(presets.PRESETS["quarter_it2_nonfragile"].params)) \
        is None
    pre = presets.PRESETS["halfcar_liu2020"]
    half = presets.build("halfcar_liu2020")
    assert half.disturbance_names == roads.HALF_CAR_ROAD_CHANNELS
    assert roads.scenario_wheelbase(half, dict(pre.params)) == (pre.params["a"], pre.params["b"])
    with pytest.raises(ValueError, match="wheelbase"):
        roads.scenario_wheelbase(half, dict(pre.params), sampled=("ms", "a"))
    two = dataclasses.replace(half, disturbance_names=("w1", "w2"))
    with pytest.raises(ValueError, match="2 disturbance channels"):
        roads.scenario_wheelbase(two, dict(pre.params))


def test_scenario_mix_with_the_plants_wheelbase_lags_the_rear():
    pre = presets.PRESETS["halfcar_liu2020"]
    wb = roads.scenario_wheelbase(presets.build("halfcar_liu2020"), dict(pre.params))
    w, info = roads.scenario_mix(0, 2, dt=1e-3, horizon=1.0,
                                 scenarios=[roads.BumpScenario(0.05, 2.0, 10.0, start=0.1)],
                                 wheelbase=wb)
    assert w.shape == (2, 1000, 2)  # time_grid(1e-3, 1.0): T = 1000 steps
    lag = int(round((wb[0] + wb[1]) / 10.0 / 1e-3))
    np.testing.assert_allclose(np.asarray(w[:, lag + 150:, 1]), np.asarray(w[:, 150:-lag, 0]),
                               atol=1e-9)


def test_constant_is_the_old_fixed():
    with pytest.warns(DeprecationWarning, match="Constant"):
        assert mc.Fixed is mc.Constant
    assert "Fixed" not in mc.__all__
    # a number is shorthand for Constant: the same draws of every other parameter
    a = mc.sample(3, {"h": 0.05, "u": mc.Uniform(0.0, 1.0)}, 5)
    b = mc.sample(3, {"h": mc.Constant(0.05), "u": mc.Uniform(0.0, 1.0)}, 5)
    for k in a:
        np.testing.assert_array_equal(np.asarray(a[k]), np.asarray(b[k]))
    np.testing.assert_array_equal(np.asarray(a["h"]), np.full(5, 0.05))


def test_map_chunks_matches_one_call():
    x = np.arange(11.0)
    y = np.arange(22.0).reshape(11, 2)
    calls = []

    def fn(a, b):
        calls.append(a.shape[0])
        return {"s": a[:, None] + b, "t": jnp.stack([a, 2 * a])}   # samples on axis 0 / 1

    out0 = mc.map_chunks(lambda a, b: fn(a, b)["s"], (x, y), chunk=4, axis_out=0)
    np.testing.assert_array_equal(np.asarray(out0), x[:, None] + y)
    out1 = mc.map_chunks(lambda a, b: fn(a, b)["t"], (x, y), chunk=4, axis_out=1)
    np.testing.assert_array_equal(np.asarray(out1), np.stack([x, 2 * x]))
    assert set(calls) == {4}  # the last chunk is padded: one shape, one compilation
