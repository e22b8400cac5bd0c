"""Plant matrices against the hand-derived element formulas of the papers (docs/models.md)."""
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from jaxsusp import plants, presets

QC = dict(ms=320.0, mu=40.0, ks=18000.0, cs=1000.0, kt=200000.0, ct=10.0)


def test_quarter_car_elements():
    p = plants.quarter_car(**QC, z_max=0.1, u_max=2500.0)
    ms, mu, ks, cs, kt, ct = QC.values()
    A = np.asarray(p.A)
    expect = np.array([[0, 1, 0, -1], [-ks / ms, -cs / ms, 0, cs / ms], [0, 0, 0, 1],
                       [ks / mu, cs / mu, -kt / mu, -(cs + ct) / mu]])
    np.testing.assert_allclose(A, expect, rtol=1e-14)
    np.testing.assert_allclose(np.asarray(p.B_u)[:, 0], [0, 1 / ms, 0, -1 / mu])
    np.testing.assert_allclose(np.asarray(p.B_w)[:, 0], [0, 0, -1, ct / mu])
    # body acceleration row is the zs'' row of the dynamics
    i = p.output_index("body_acc")
    np.testing.assert_allclose(np.asarray(p.C_z)[i], A[1])
    np.testing.assert_allclose(np.asarray(p.D_zu)[i], np.asarray(p.B_u)[1])
    b = dict(zip(p.output_names, np.asarray(p.bounds)))
    assert b["defl"] == 0.1 and b["force"] == 2500.0
    assert b["tyre_load"] == pytest.approx((ms + mu) * 9.81)
    assert np.isinf(b["body_acc"])


def test_half_car_matches_spec_numbers_and_appendix():
    p = presets.build("halfcar_liu2020")
    A = np.asarray(p.A)
    # seed 000's paper, A (P1), printed to 3-5 significant digits
    np.testing.assert_allclose(A[2], [-61.460, 27.787, -3.7644, 1.0474, 0, 0, 3.7644, -1.0474],
                               rtol=2e-4, atol=1e-3)
    np.testing.assert_allclose(A[3], [17.100, -184.979, 1.0474, -6.9723, 0, 0, -1.0474, 6.9723],
                               rtol=2e-4, atol=1e-3)
    np.testing.assert_allclose(A[6], [444.444, 0, 27.222, 0, -4444.444, 0, -27.222, 0], rtol=1e-5)
    np.testing.assert_allclose(np.asarray(p.C_z)[1],
                               [-19.640, 53.191, -1.2030, 2.0049, 0, 0, 1.2030, -2.0049], rtol=2e-4)
    np.testing.assert_allclose(np.asarray(p.D_zu)[:2], [[0.002, 0.002], [1.2275e-3, -2.0458e-3]],
                               rtol=2e-4)
    np.testing.assert_allclose(np.asarray(p.bounds)[4:6], [3418.8, 2192.5], rtol=1e-4)
    # appendix form through the coordinate change x = T x_a - [0,0,0,0,z_rf,z_rr,0,0]
    A_a, B1_a, B2_a, T = (np.asarray(m) for m in plants.half_car_appendix(
        **{k: v for k, v in presets.PRESETS["halfcar_liu2020"].params.items()
           if k not in ("z_max", "u_max")}))
    np.testing.assert_allclose(A, T @ A_a @ np.linalg.inv(T), atol=1e-9)
    np.testing.assert_allclose(np.asarray(p.B_u), T @ B2_a, atol=1e-12)
    # road displacement enters the appendix form through B1_a, the main form through -A e_{5,6}
    np.testing.assert_allclose(-A[:, 4:6], T @ B1_a, atol=1e-9)
    # accelerations from the appendix rows 2 and 4 equal the main-text C1
    np.testing.assert_allclose(np.asarray(p.C_z)[0] @ T, A_a[1], atol=1e-9)
    # passive modes of P1 (reference: 1.16, 2.06, 11.03, 11.30 Hz)
    f = np.sort(np.abs(np.linalg.eigvals(A)) / 2 / np.pi)[::2]
    np.testing.assert_allclose(f, [1.16, 2.06, 11.03, 11.30], atol=0.01)


def test_half_car_uncertainty_reproduces_mass_change():
    prm = presets.PRESETS["halfcar_liu2020"].params
    p0 = presets.build("halfcar_liu2020")
    H, E1, E2 = (np.asarray(m) for m in plants.half_car_uncertainty(
        prm["ms"], prm["kf"], prm["kr"], prm["cf"], prm["cr"]))
    for F, ms in ((1.0, 500 / 1.1), (-1.0, 500 / 0.9)):
        p = presets.build("halfcar_liu2020", ms=ms)
        np.testing.assert_allclose(np.asarray(p.A), np.asarray(p0.A) + F * H @ E1, atol=1e-9)
        np.testing.assert_allclose(np.asarray(p.B_u), np.asarray(p0.B_u) + F * H @ E2, atol=1e-12)


def test_damper_motor_elements():
    prm = dict(presets.PRESETS["iwm_shao2016"].params)
    p = presets.build("iwm_shao2016")
    ms, mu, md, ks, cs, kd, cd, kt = (prm[k] for k in ("ms", "mu", "md", "ks", "cs", "kd", "cd", "kt"))
    A = np.asarray(p.A)
    # Newton: md xd'' = -kd (xd - xu) - cd (xd' - xu')
    np.testing.assert_allclose(A[3], [0, 0, -kd / md, -cd / md, 0, cd / md])
    np.testing.assert_allclose(A[5], [ks / mu, cs / mu, kd / mu, cd / mu, -kt / mu, -(cs + cd) / mu])
    np.testing.assert_allclose(np.asarray(p.B_u)[:, 0], [0, -1 / ms, 0, 0, 0, 1 / mu])
    # momentum balance: ms xs'' + md xd'' + mu xu'' = -kt (xu - xg)  (internal forces cancel)
    bal = ms * A[1] + md * A[3] + mu * A[5]
    np.testing.assert_allclose(bal, [0, 0, 0, 0, -kt, 0], atol=1e-9)
    bal_u = ms * np.asarray(p.B_u)[1] + mu * np.asarray(p.B_u)[5]
    np.testing.assert_allclose(bal_u, [0.0], atol=1e-12)
    i = p.output_index("motor_acc")
    np.testing.assert_allclose(np.asarray(p.C_z)[i], A[3])
    assert np.asarray(p.bounds)[p.output_index("tyre_load")] == pytest.approx((ms + mu + md) * 9.81)


def test_bicycle_lateral_matches_spec_eigenvalues():
    for name, eA, eAAd in (("lateral_jin2015_30kmh", [-21.93, -14.26], [-34.1, -20.4]),
                           ("lateral_jin2015_100kmh", None, None)):
        plant, unc = presets.build(name)
        A, Ad = np.asarray(plant.A), np.asarray(plant.A_d)
        if eA is not None:
            np.testing.assert_allclose(np.sort(np.linalg.eigvals(A).real), eA, atol=0.01)
            np.testing.assert_allclose(np.sort(np.linalg.eigvals(A + Ad).real), eAAd, atol=0.1)
        else:
            ev = np.linalg.eigvals(A)
            np.testing.assert_allclose(sorted(ev.imag), [-4.05, 4.05], atol=0.01)
            np.testing.assert_allclose(ev.real, [-5.43, -5.43], atol=0.01)
        # the uncertainty directions are the cornering-stiffness derivative times Cn
        p_hi, _ = presets.build(name, Cf=25325.0 * 1.2, Cr=27280.0 * 1.2)
        np.testing.assert_allclose(np.asarray(p_hi.A), A + np.asarray(unc.Aa), atol=1e-9)
        np.testing.assert_allclose(np.asarray(p_hi.A_d), Ad + np.asarray(unc.Ad_tilde), atol=1e-9)
        np.testing.assert_allclose(np.asarray(p_hi.B_u), np.asarray(plant.B_u)
                                   + np.asarray(unc.Bu_tilde), atol=1e-12)


def test_batch_equals_loop_and_grad():
    ms = jnp.linspace(238.0, 442.0, 7)
    pb = presets.build("iwm_shao2016", ms=ms)
    assert pb.A.shape == (7, 6, 6) and pb.bounds.shape == (7, 6)
    for i, m in enumerate(np.asarray(ms)):
        pi = presets.build("iwm_shao2016", ms=float(m))
        np.testing.assert_allclose(np.asarray(pb.A[i]), np.asarray(pi.A), rtol=1e-15)
        np.testing.assert_allclose(np.asarray(pb[i].bounds), np.asarray(pi.bounds))
    # jit / vmap / grad compatibility: d A[1,0] / d ms = ks / ms^2
    f = jax.jit(lambda m: plants.quarter_car(m, 40.0, 18000.0, 1000.0, 2e5).A[1, 0])
    np.testing.assert_allclose(jax.grad(f)(300.0), 18000.0 / 300.0**2, rtol=1e-12)
    v = jax.vmap(lambda m: plants.quarter_car(m, 40.0, 18000.0, 1000.0, 2e5).A)(ms)
    np.testing.assert_allclose(np.asarray(v), np.asarray(plants.quarter_car(ms, 40.0, 18000.0,
                                                                            1000.0, 2e5).A))


@pytest.mark.parametrize("bad", [dict(ms=-1.0), dict(ms=0.0), dict(kt=float("nan")),
                                 dict(ks=float("inf")), dict(cs=-5.0)])
def test_invalid_parameters_raise_naming_parameter(bad):
    name = next(iter(bad))
    with pytest.raises(ValueError, match=name):
        plants.quarter_car(**{**QC, **bad})


def test_preset_overrides_validate():
    with pytest.raises(KeyError, match="valid"):
        presets.build("halfcar_liu2020", foo=1.0)
    with pytest.raises(ValueError, match="Iy"):
        presets.build("halfcar_liu2020", Iy=-3.0)
    assert presets.build("halfcar_liu2020_kr16k").A[3, 1] != presets.build("halfcar_liu2020").A[3, 1]


@pytest.mark.parametrize("ctor, bad, msg", [
    ("quarter_it2_nonfragile", dict(ms=2e6), r"ms = 2e\+06 kg .*\(0, 1e\+06\] kg"),
    ("quarter_it2_nonfragile", dict(kt=5e9), r"kt = 5e\+09 N/m .*\(0, 1e\+09\] N/m"),
    ("halfcar_liu2020", dict(cf=1e12), r"cf = 1e\+12 N s/m"),
    ("iwm_shao2016", dict(md=-30.0), r"md = -30 kg"),
    ("lateral_jin2015_30kmh", dict(vx=0.0), r"vx = 0 m/s"),
    ("lateral_jin2015_30kmh", dict(Iz=1e12), r"Iz = 1e\+12 kg m\^2"),
])
def test_implausible_magnitudes_raise_with_unit_and_range(ctor, bad, msg):
    with pytest.raises(ValueError, match=msg):
        presets.build(ctor, **bad)


def test_bool_parameters_are_not_numbers():
    with pytest.raises(TypeError, match="ms must be a number in kg, not a bool"):
        plants.quarter_car(**{**QC, "ms": True})
    with pytest.raises(TypeError, match="vx"):
        presets.build("lateral_jin2015_30kmh", vx=np.bool_(True))


def test_limits_keep_a_batch_with_one_bad_sample_out():
    ms = np.array([300.0, 320.0, np.nan])
    with pytest.raises(ValueError, match=r"ms = .*nan.*kg"):
        plants.quarter_car(**{**QC, "ms": ms})
    # the 1 kg rig wheel and an inf actuator bound are valid
    p = plants.quarter_car(3.45, 1.0, 900.0, 7.5, 2500.0, u_max=float("inf"))
    assert np.isinf(float(p.bounds[3]))
