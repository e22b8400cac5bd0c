"""jaxsusp.fuzzy (seed 001 IT-2 T-S model): grades, the membership band, and the claim that
the blended vertex models *are* the quarter car of jaxsusp.plants at every (ms, mu).

Oracles: closed-form bilinear weights of the premises 1/ms, 1/mu; the plant constructor's
matrices (independent of the fuzzy module); crisp grades at the vertices.
"""
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from jaxsusp import fuzzy, presets

MS, MU = fuzzy.MS_RANGE, fuzzy.MU_RANGE
RNG = np.random.default_rng(1)
MS_S = RNG.uniform(*MS, 50)
MU_S = RNG.uniform(*MU, 50)
BANDS = (0.0, 0.2, 0.6)


def closed_form_weights(ms, mu):
    """Bilinear weights in (1/ms, 1/mu), rule order (ms_min,mu_min),(ms_min,mu_max),..."""
    a = (1 / ms - 1 / MS[1]) / (1 / MS[0] - 1 / MS[1])  # 1 at ms_min
    b = (1 / mu - 1 / MU[1]) / (1 / MU[0] - 1 / MU[1])
    return np.stack([a * b, a * (1 - b), (1 - a) * b, (1 - a) * (1 - b)])


@pytest.mark.parametrize("band", BANDS)
def test_grades_sum_to_one_and_are_convex(band):
    g = fuzzy.it2_grades(MS_S, MU_S, band=band)
    for k in ("actual", "controller", "exact", "lower", "upper"):
        assert g[k].shape == (4, 50)
    for k in ("actual", "controller"):
        assert np.all(np.asarray(g[k]) >= 0)
        np.testing.assert_allclose(np.sum(g[k], axis=0), 1.0, atol=1e-12)
    np.testing.assert_allclose(g["z_lower"] + g["z_upper"], 1.0, atol=1e-12)
    assert np.all((np.asarray(g["z_upper"]) >= 0) & (np.asarray(g["z_upper"]) <= 1))


@pytest.mark.parametrize("band", BANDS)
def test_actual_grades_match_closed_form(band):
    g = fuzzy.it2_grades(MS_S, MU_S, band=band)
    w = closed_form_weights(MS_S, MU_S)
    np.testing.assert_allclose(g["exact"], w, atol=1e-12)
    np.testing.assert_allclose(g["actual"], w, atol=1e-10)


@pytest.mark.parametrize("band", BANDS)
def test_vertices_are_crisp(band):
    for i, (ms, mu) in enumerate(fuzzy.rule_vertices()):
        g = fuzzy.it2_grades(ms, mu, band=band)
        one_hot = np.eye(4)[i]
        for k in ("actual", "controller", "lower", "upper"):
            np.testing.assert_allclose(np.asarray(g[k]), one_hot, atol=1e-12, err_msg=k)


def test_band_orders_lower_below_upper_and_widens():
    s = np.linspace(0, 1, 101)
    widths = []
    for band in BANDS:
        lo, up, los, ups = (np.asarray(a) for a in fuzzy.it2_memberships(s, band))
        assert np.all(lo <= s + 1e-15) and np.all(s <= up + 1e-15)
        assert np.all(los <= 1 - s + 1e-15) and np.all(1 - s <= ups + 1e-15)
        assert np.all((lo >= 0) & (up <= 1))
        widths.append(np.mean(up - lo))
        g = fuzzy.it2_grades(MS_S, MU_S, band=band)
        assert np.all(np.asarray(g["lower"]) <= np.asarray(g["exact"]) + 1e-12)
        assert np.all(np.asarray(g["exact"]) <= np.asarray(g["upper"]) + 1e-12)
    assert widths[0] == pytest.approx(0.0, abs=1e-15)  # band 0: type-1 linear memberships
    assert widths[0] < widths[1] < widths[2]


def test_band_zero_controller_grades_equal_plant_grades():
    g = fuzzy.it2_grades(MS_S, MU_S, band=0.0)
    np.testing.assert_allclose(g["controller"], g["exact"], atol=1e-12)
    # a band makes the controller's eq.-7 grades differ from the plant's (inside the box)
    g2 = fuzzy.it2_grades(MS_S, MU_S, band=0.6)
    assert np.max(np.abs(np.asarray(g2["controller"] - g2["exact"]))) > 1e-3


def test_blended_vertex_models_equal_the_plant():
    """sum_i g_i (A_i, B_i, C1_i) = matrices of quarter_car at the sample's own masses."""
    verts = fuzzy.rule_vertices()
    vp = [presets.build("quarter_it2_nonfragile", ms=a, mu=b) for a, b in verts]
    true = presets.build("quarter_it2_nonfragile", ms=MS_S, mu=MU_S)
    g = np.asarray(fuzzy.it2_grades(MS_S, MU_S, band=0.3)["actual"])
    for attr in ("A", "B_u", "C_z", "D_zu"):
        blend = sum(g[i][:, None, None] * np.asarray(getattr(vp[i], attr)) for i in range(4))
        np.testing.assert_allclose(blend, np.asarray(getattr(true, attr)), rtol=1e-10,
                                   atol=1e-9, err_msg=attr)


def test_blend_shapes_vertex_gains_and_jit():
    Kj = RNG.normal(size=(4, 1, 3))
    Kb = fuzzy.blended_gain(Kj, MS_S.reshape(5, 10), MU_S.reshape(5, 10), band=0.2)
    assert Kb.shape == (5, 10, 1, 3)
    for i, (ms, mu) in enumerate(fuzzy.rule_vertices()):
        np.testing.assert_allclose(fuzzy.blended_gain(Kj, ms, mu, band=0.2), Kj[i], atol=1e-12)
    # the blend is the convex combination with the controller grades
    gc = np.asarray(fuzzy.controller_grades(MS_S[0], MU_S[0], band=0.2))
    np.testing.assert_allclose(fuzzy.blended_gain(Kj, MS_S[0], MU_S[0], band=0.2),
                               np.tensordot(gc, Kj, axes=1), atol=1e-12)
    f = jax.jit(lambda a, b: fuzzy.blended_gain(Kj, a, b, band=0.2))
    np.testing.assert_allclose(f(jnp.asarray(MS_S), jnp.asarray(MU_S)), Kb.reshape(50, 1, 3),
                               atol=1e-12)


def test_bad_inputs_raise():
    with pytest.raises(ValueError, match="band"):
        fuzzy.it2_grades(300.0, 40.0, band=1.0)
    with pytest.raises(ValueError, match="band"):
        fuzzy.it2_memberships(0.5, band=-0.1)
    with pytest.raises(ValueError, match="ms_range"):
        fuzzy.rule_vertices(ms_range=(384.0, 256.0))
    with pytest.raises(ValueError, match="mass"):
        fuzzy.it2_grades(-300.0, 40.0)
    with pytest.raises(ValueError, match="mass"):
        fuzzy.it2_grades(np.nan, 40.0)
    with pytest.raises(ValueError, match="rule_gains"):
        fuzzy.blend(np.zeros((3, 1, 4)), np.ones((4,)) / 4)
