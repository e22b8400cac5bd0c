"""tune.minimize's configuration objects: an injected optax optimizer, the augmented-Lagrangian
and early-stopping settings as frozen, self-validating dataclasses, and the old keywords.

Oracles: the closed-form SGD iterate on a quadratic; the result of the code before the
configuration objects existed (recorded bit for bit on the toy problem below).
"""
import jax.numpy as jnp
import numpy as np
import optax
import pytest

from jaxsusp import tune


def _constrained(p):
    # min (x-2)^2 + (y-1)^2  s.t.  x + y <= 1,  y >= -5
    f = (p[0] - 2.0) ** 2 + (p[1] - 1.0) ** 2
    return f, jnp.stack([p[0] + p[1] - 1.0, -5.0 - p[1]]), {}


P0 = jnp.array([0.5, 0.5])
# tune.minimize(_constrained, P0, lr=0.05, steps=40, inner_steps=5, mu0=5.0) before this change
OLD_PARAMS = [float.fromhex("0x1.a4dbe158994c2p-1"), float.fromhex("0x1.1d4383a3b8e98p-3")]
OLD_OBJECTIVE = float.fromhex("0x1.1073b405825f8p+1")


def _same(a, b):
    np.testing.assert_array_equal(np.asarray(a.params), np.asarray(b.params))
    assert a.history == b.history and a.status == b.status and a.objective == b.objective


def test_default_optimizer_is_the_old_adam_bit_for_bit():
    old_kw = tune.minimize(_constrained, P0, lr=0.05, steps=40, inner_steps=5, mu0=5.0)
    np.testing.assert_allclose(np.asarray(old_kw.params), OLD_PARAMS, rtol=1e-14, atol=0)
    assert old_kw.objective == pytest.approx(OLD_OBJECTIVE, rel=1e-14)
    # the same run spelled with the objects and the explicit default optimizer
    objs = tune.minimize(_constrained, P0, lr=0.05, steps=40,
                         augmented_lagrangian=tune.AugmentedLagrangian(inner_steps=5, mu0=5.0),
                         early_stopping=tune.EarlyStopping(),
                         optimizer=tune.adam_direction(1.0))
    chain = tune.minimize(_constrained, P0, lr=0.05, steps=40, inner_steps=5, mu0=5.0,
                          optimizer=optax.chain(optax.clip_by_global_norm(1.0),
                                                optax.scale_by_adam(), optax.scale(-1.0)))
    _same(old_kw, objs)
    _same(old_kw, chain)


def test_injected_sgd_follows_the_closed_form_iterate():
    # f = sum (p - c)^2, never constrained (g = -1): in the scaled coordinates
    # p = p0 + s theta, theta+ = theta - lr s df/dp, so p_k - c = (1 - 2 lr s^2)^k (p0 - c)
    c = jnp.array([1.0, -2.0])
    p0 = jnp.array([0.4, 0.8])

    def fn(p):
        return jnp.sum((p - c) ** 2), -jnp.ones(1), {}

    lr, steps, rel_floor = 0.05, 30, 0.05
    res = tune.minimize(fn, p0, lr=lr, steps=steps, rel_floor=rel_floor,
                        optimizer=optax.sgd(1.0))
    s = np.abs(np.asarray(p0)) + rel_floor * np.max(np.abs(np.asarray(p0)))
    k = steps - 1  # the best (last evaluated) iterate: objectives fall monotonically here
    expect = np.asarray(c) + (1 - 2 * lr * s ** 2) ** k * (np.asarray(p0) - np.asarray(c))
    assert res.feasible and res.best_iteration == k
    np.testing.assert_allclose(np.asarray(res.params), expect, rtol=1e-12)
    # a rate carried by the transformation itself, with lr = 1: the same iterate
    res2 = tune.minimize(fn, p0, lr=1.0, steps=steps, rel_floor=rel_floor,
                         optimizer=optax.sgd(lr))
    np.testing.assert_allclose(np.asarray(res2.params), expect, rtol=1e-12)
    # and not what Adam does
    adam = tune.minimize(fn, p0, lr=lr, steps=steps, rel_floor=rel_floor)
    assert not np.allclose(np.asarray(adam.params), expect, rtol=1e-3)


@pytest.mark.parametrize("make, match", [
    (lambda: tune.AugmentedLagrangian(inner_steps=0), "inner_steps"),
    (lambda: tune.AugmentedLagrangian(inner_steps=2.5), "inner_steps"),
    (lambda: tune.AugmentedLagrangian(mu0=0.0), "mu0"),
    (lambda: tune.AugmentedLagrangian(mu_growth=0.5), "mu_growth"),
    (lambda: tune.AugmentedLagrangian(mu0=10.0, mu_max=5.0), "mu_max"),
    (lambda: tune.EarlyStopping(val_every=0), "val_every"),
    (lambda: tune.EarlyStopping(patience=-1), "patience"),
    (lambda: tune.EarlyStopping(min_delta=1.0), "min_delta"),
    (lambda: tune.adam_direction(clip=-1.0), "clip"),
])
def test_configuration_objects_validate_themselves(make, match):
    with pytest.raises((ValueError, TypeError), match=match):
        make()


@pytest.mark.parametrize("kw, match", [
    (dict(augmented_lagrangian=tune.AugmentedLagrangian(), mu0=3.0), "augmented_lagrangian"),
    (dict(early_stopping=tune.EarlyStopping(), patience=3), "early_stopping"),
    (dict(optimizer=optax.sgd(1.0), clip=0.5), "clip"),
    (dict(optimizer=optax.sgd(1.0), clip=None), "clip"),
    (dict(optimizer="adam"), "optax.GradientTransformation"),
    (dict(augmented_lagrangian=dict(mu0=3.0)), "AugmentedLagrangian"),
])
def test_keyword_and_object_together_is_a_named_error(kw, match):
    with pytest.raises(TypeError, match=match):
        tune.minimize(_constrained, P0, steps=2, **kw)


def test_old_keywords_still_validate_with_their_names():
    with pytest.raises(ValueError, match="mu_growth"):
        tune.minimize(_constrained, P0, steps=2, mu_growth=0.5)
    with pytest.raises(ValueError, match="min_delta"):
        tune.minimize(_constrained, P0, steps=2, min_delta=2.0)
    with pytest.raises(ValueError, match="clip"):
        tune.minimize(_constrained, P0, steps=2, clip=-1.0)


def test_objects_are_frozen_and_hashable():
    al = tune.AugmentedLagrangian(inner_steps=3)
    with pytest.raises(AttributeError):
        al.mu0 = 1.0
    assert hash(al) == hash(tune.AugmentedLagrangian(inner_steps=3))
    assert tune.EarlyStopping() == tune.EarlyStopping(5, 8, 1e-4)


def test_refine_passes_the_objects_through():
    from jaxsusp import montecarlo as mc
    from jaxsusp import presets

    names = presets.build("quarter_it2_nonfragile").output_names
    batch = tune.make_batch(0, "quarter_it2_nonfragile", {"ms": mc.Uniform(300.0, 340.0)}, 2,
                            dt=2e-3, horizon=0.3,
                            scenarios=[tune.Bump(height=0.03, length=2.0, speed=10.0,
                                                 start=0.05)])
    obj = tune.Objective({"body_acc": 1.0}, ["defl"], margin=0.0)
    K0 = np.array([[200.0, -100.0, 50.0, -20.0]])  # small, nonzero (K = 0 has a zero force RMS)
    pol = tune.state_feedback_policy(K0)
    common = dict(steps=3, lr=0.05, rel_floor=0.5, spectral_guard=False)
    kw = tune.refine(pol, batch, obj, names, inner_steps=2, mu0=4.0, clip=None, **common)
    ob = tune.refine(pol, batch, obj, names,
                     augmented_lagrangian=tune.AugmentedLagrangian(inner_steps=2, mu0=4.0),
                     optimizer=tune.adam_direction(None), **common)
    _same(kw.opt, ob.opt)
    sgd = tune.refine(pol, batch, obj, names, optimizer=optax.sgd(1.0), **common)
    assert not np.array_equal(np.asarray(sgd.params), np.asarray(kw.params))
