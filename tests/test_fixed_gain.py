"""jaxsusp.synthesis.fixed_gain: fixed-gain certificates of each seed's theorem.

Every accepted level is checked against an independent number (Hamiltonian H-inf norm, the
gramian energy-to-peak gain, the exact LQ cost of the nominal loop): an LMI bound can only be
conservative, so a certified level below the independent norm would be a bug. The LMI design's
own gain must be accepted at its own level to solver tolerance (``(1 + 1e-4)``).
"""
import itertools
import math
import warnings

import numpy as np
import pytest
import scipy.linalg as sl

from jaxsusp import plants, presets
from jaxsusp.synthesis import analysis as an
from jaxsusp.synthesis import delay_mixed as dm
from jaxsusp.synthesis import fixed_gain as fg
from jaxsusp.synthesis import guaranteed_cost as gc
from jaxsusp.synthesis import hinf

RHO = 0.9435  # seed 002's rho (tests/test_hinf.py)
PEAKS = ["defl", "motor_force", "tyre_load", "force"]
TOL = 1e-4    # solver tolerance on a level


def norm_at(plant, K, output="body_acc"):
    """Independent H-inf norm of ``u = K x`` on one plant (inf if not Hurwitz)."""
    A, B, C, D = hinf.closed_loop(plant, K, outputs=[output])
    return float(an.hinf_norm(A, B, C, D)) if an.is_hurwitz(A) else math.inf


def check_energy_to_peak(plant, K, cert):
    """The certified energy-to-peak bounds hold for the gramian gains."""
    A, B, C, _ = hinf.closed_loop(plant, K, outputs=list(cert.bounds["peak_bounds"]))
    e2p = an.energy_to_peak(A, B, C)
    bound = np.array(list(cert.bounds["energy_to_peak_bound"].values()))
    assert np.all(e2p < bound)


# --------------------------------------------------------------------------------------
# seed 002, Corollary 3 (conventional) and Corollary 2 / Theorem 1


@pytest.fixture(scope="module")
def iwm():
    return presets.build("iwm_shao2016")


@pytest.fixture(scope="module")
def conventional(iwm):
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", hinf.InactivePeakConstraintWarning)
        return hinf.hinf_state_feedback(iwm, rho=RHO, peak_outputs=PEAKS)


def test_seed002_own_gain_accepted_at_own_gamma(iwm, conventional):
    g = conventional.certified["hinf_gamma"]
    c = fg.hinf_fixed_gain(iwm, conventional.gain, gamma=g * (1 + TOL), rho=RHO,
                           peak_outputs=PEAKS)
    assert c and c.certified and c.reason == ""
    assert c.gamma == pytest.approx(g * (1 + TOL))
    assert c.certificate.verify() < 0          # re-verifiable, strictly
    assert set(c.peak_margins) == set(PEAKS)
    assert all(0 <= r < 1 for r in c.peak_margins.values())
    # the active constraints of the design are (nearly) tight for its own gain too
    for o, active in conventional.certified["peak_active"].items():
        if active:
            assert c.peak_margins[o] > 0.99
    assert c.bounds["disturbance_energy"] == pytest.approx(RHO / c.gamma ** 2)
    check_energy_to_peak(iwm, conventional.gain, c)


def test_seed002_minimised_level_between_norm_and_synthesis_gamma(iwm, conventional):
    g = conventional.certified["hinf_gamma"]
    c = fg.hinf_fixed_gain(iwm, conventional.gain, minimize=True, rho=RHO,
                           peak_outputs=PEAKS)
    assert c.certified
    assert norm_at(iwm, conventional.gain) <= c.gamma <= g * (1 + 1e-6)
    assert c.bounds["hinf_gamma_min"] == c.gamma
    # with a gamma as well, certified iff the minimum is below it
    assert fg.hinf_fixed_gain(iwm, conventional.gain, minimize=True, gamma=g * (1 + TOL),
                              rho=RHO, peak_outputs=PEAKS).certified


def test_seed002_rejects_gain_whose_norm_exceeds_gamma(iwm, conventional):
    K = conventional.gain
    nrm = norm_at(iwm, K)
    c = fg.hinf_fixed_gain(iwm, K, gamma=0.99 * nrm, rho=RHO, peak_outputs=PEAKS)
    assert not c and c.certificate is None and "not certifiable" in c.reason
    # the passive loop (K = 0) has a larger norm than the design's gamma: rejected there
    K0 = np.zeros_like(K)
    g = conventional.certified["hinf_gamma"]
    assert norm_at(iwm, K0) > g
    assert not fg.hinf_fixed_gain(iwm, K0, gamma=g, rho=RHO, peak_outputs=PEAKS).certified
    # and below the design's own level the design's gain is rejected too
    assert not fg.hinf_fixed_gain(iwm, K, gamma=g * (1 - 1e-2), rho=RHO,
                                  peak_outputs=PEAKS).certified


def test_seed002_fuzzy_and_reliable_gains_accepted_at_their_gamma():
    ms = (238.0, 442.0)
    rules = presets.build("iwm_shao2016", ms=np.array(ms))
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", hinf.InactivePeakConstraintWarning)
        fz = hinf.fuzzy_hinf_state_feedback(
            rules, rho=RHO, peak_outputs=PEAKS,
            nominal_memberships=hinf.mass_memberships(340.0, ms))
    g = fz.certified["hinf_gamma"]
    assert fg.hinf_fixed_gain(rules, fz.gain, gamma=g * (1 + TOL), rho=RHO,
                              peak_outputs=PEAKS).certified
    # the rule gains as a PDC blend, common Q
    c = fg.hinf_fixed_gain(rules, fz.rule_gains, minimize=True, rho=RHO, peak_outputs=PEAKS)
    worst = max(norm_at(presets.build("iwm_shao2016", ms=m), sum(
        w * k for w, k in zip(hinf.mass_memberships(m, ms), fz.rule_gains))) for m in ms)
    assert c.certified and worst <= c.gamma
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", hinf.InactivePeakConstraintWarning)
        rel = hinf.reliable_fuzzy_hinf_state_feedback(rules, rho=RHO, effectiveness=(0.1, 1.0),
                                                      peak_outputs=PEAKS)
    gr = rel.certified["hinf_gamma"]
    c = fg.hinf_fixed_gain(rules, rel.gain, gamma=gr * (1 + TOL), rho=RHO,
                           effectiveness=(0.1, 1.0), peak_outputs=PEAKS)
    assert c.certified and len(c.bounds["effectiveness_corners"]) == 2
    # every effectiveness in the box: norm below the certified level
    for e in (0.1, 0.55, 1.0):
        A, B, C, D = hinf.closed_loop(presets.build("iwm_shao2016"), rel.gain, effectiveness=e,
                                      outputs=["body_acc"])
        assert an.hinf_norm(A, B, C, D) < c.gamma


# --------------------------------------------------------------------------------------
# seed 003: the box design (common Lyapunov matrix over the 8 corner plants)


def test_seed003_box_gain_accepted_and_bounded_below_by_corner_norms():
    from jaxsusp.experiments import quarter_adaptive_robust as qar

    case = qar.REFINEMENT_CASE
    des = case.lmi_design({"burkan_rho": 1.0})
    box = case.data["box"]
    base = dict(presets.PRESETS["quarter_burkan2017_nominal"].params)
    corners = [plants.quarter_car(**{**base, "ms": a, "ks": b, "cs": c},
                                  u_max=case.data["u_max"])
               for a, b, c in itertools.product(box["ms"], box["ks"], box["cs"])]
    peaks = ["defl", "tyre_load", "force"]
    g = des.certified["hinf_gamma"]
    c = fg.hinf_fixed_gain(corners, des.gain, gamma=g * (1 + TOL), rho=1.0, peak_outputs=peaks)
    assert c.certified and c.bounds["n_vertices"] == 8
    cm = fg.hinf_fixed_gain(corners, des.gain, minimize=True, rho=1.0, peak_outputs=peaks)
    worst = max(norm_at(p, des.gain) for p in corners)
    assert worst <= cm.gamma <= g * (1 + 1e-6)
    assert not fg.hinf_fixed_gain(corners, des.gain, gamma=0.99 * worst, rho=1.0,
                                  peak_outputs=peaks).certified


# --------------------------------------------------------------------------------------
# a made-up quarter car (not a preset)

MADE_UP = dict(ms=310.0, mu=42.0, ks=21000.0, cs=1300.0, kt=175000.0, z_max=0.07, u_max=1800.0)
MADE_UP_PEAKS = ["defl", "tyre_load", "force"]


@pytest.fixture(scope="module")
def made_up():
    plant = plants.quarter_car(**MADE_UP)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", hinf.InactivePeakConstraintWarning)
        des = hinf.hinf_state_feedback(plant, rho=2.0, peak_outputs=MADE_UP_PEAKS)
    return plant, des


def certify_made_up(plant, gamma):
    return lambda K: fg.hinf_fixed_gain(plant, K, gamma=gamma, rho=2.0,
                                        peak_outputs=MADE_UP_PEAKS)


def test_made_up_quarter_car_accepts_own_gain_rejects_others(made_up):
    plant, des = made_up
    g = des.certified["hinf_gamma"]
    c = certify_made_up(plant, g * (1 + TOL))(des.gain)
    assert c.certified
    check_energy_to_peak(plant, des.gain, c)
    cm = fg.hinf_fixed_gain(plant, des.gain, minimize=True, rho=2.0, peak_outputs=MADE_UP_PEAKS)
    assert norm_at(plant, des.gain) <= cm.gamma <= g * (1 + 1e-6)
    assert not certify_made_up(plant, 0.99 * norm_at(plant, des.gain))(des.gain).certified
    # a destabilising gain: refused before any solve, with the reason
    K_bad = des.gain + np.array([[0.0, 5e4, 0.0, 0.0]])   # positive body-velocity feedback
    assert not an.is_hurwitz(hinf.closed_loop(plant, K_bad)[0])
    bad = certify_made_up(plant, 10 * g)(K_bad)
    assert not bad and "not Hurwitz" in bad.reason
    # peak outputs defaulted: every finite plant bound, as the synthesis
    assert set(fg.hinf_fixed_gain(plant, des.gain, minimize=True, rho=2.0).peak_margins) == \
        set(MADE_UP_PEAKS)


def test_largest_certified_step_bisection(made_up):
    plant, des = made_up
    g = des.certified["hinf_gamma"]
    certify = certify_made_up(plant, 1.05 * g)
    K0 = des.gain
    K1 = np.zeros_like(K0)           # passive: its norm is far above 1.05 gamma
    assert norm_at(plant, K1) > 1.05 * g
    tol = 1e-3
    r = fg.largest_certified_step(K0, K1, certify, tol=tol)
    dK = K1 - K0
    assert 0 < r.s < 1 and r.result.certified
    assert certify(K0 + r.s * dK).certified
    assert not certify(K0 + (r.s + 2 * tol) * dK).certified
    assert r.s_fail - r.s <= tol
    np.testing.assert_allclose(r.gain, K0 + r.s * dK)
    # a target inside the certified set: s = 1 at once
    r1 = fg.largest_certified_step(K0, 1.01 * K0, certify, tol=tol)
    assert r1.s == 1.0 and r1.s_fail is None and r1.evaluations == 2
    with pytest.raises(fg.BaselineNotCertifiedError, match="K0"):
        fg.largest_certified_step(K1, K0, certify)
    with pytest.raises(ValueError, match="tol"):
        fg.largest_certified_step(K0, K1, certify, tol=0.0)
    with pytest.raises(ValueError, match="K1"):
        fg.largest_certified_step(K0, np.zeros((2, 4)), certify)


def test_bad_inputs_name_the_parameter(made_up):
    plant, des = made_up
    K = des.gain
    with pytest.raises(ValueError, match="K"):
        fg.hinf_fixed_gain(plant, np.full_like(K, np.nan), gamma=10.0)
    with pytest.raises(ValueError, match="K"):
        fg.hinf_fixed_gain(plant, np.zeros((2, 4)), gamma=10.0)
    for bad in (0.0, -1.0, math.inf, math.nan):
        with pytest.raises(ValueError, match="gamma"):
            fg.hinf_fixed_gain(plant, K, gamma=bad)
    with pytest.raises(ValueError, match="gamma"):
        fg.hinf_fixed_gain(plant, K)                 # no level, no minimize
    with pytest.raises(ValueError, match="rho"):
        fg.hinf_fixed_gain(plant, K, gamma=10.0, rho=0.0)
    with pytest.raises(ValueError, match="effectiveness"):
        fg.hinf_fixed_gain(plant, K, gamma=10.0, effectiveness=(1.0, 0.5))
    with pytest.raises(ValueError, match="peak_bounds"):
        fg.hinf_fixed_gain(plant, K, gamma=10.0, peak_outputs=["defl"],
                           peak_bounds={"defl": -1.0})
    d = gc.lateral_data(*presets.build("lateral_jin2015_100kmh", delay_sign=1.0))
    args = (d["A"], d["Ad"], d["B"], d["Aa"], d["Adt"], d["Bu"])
    with pytest.raises(ValueError, match="cost"):
        fg.guaranteed_cost_fixed_gain(*args, np.zeros((1, 2)), Q=np.eye(2), R=1.0, cost=0.0)
    with pytest.raises(ValueError, match="K"):
        fg.guaranteed_cost_fixed_gain(*args, np.zeros((2, 2)), Q=np.eye(2), R=1.0, cost=1.0)
    with pytest.raises(ValueError, match="K"):
        fg.delay_mixed_fixed_gain(np.zeros((2, 7)), gamma=20.0)
    with pytest.raises(ValueError, match="gamma"):
        fg.delay_mixed_fixed_gain(np.zeros((2, 8)), gamma=-1.0)
    with pytest.raises(ValueError, match="tau_bar"):
        fg.delay_mixed_fixed_gain(np.zeros((2, 8)), gamma=20.0, tau_bar=0.0)


# --------------------------------------------------------------------------------------
# seed 004: guaranteed cost


@pytest.fixture(scope="module")
def lateral():
    return gc.lateral_data(*presets.build("lateral_jin2015_100kmh", delay_sign=1.0))


@pytest.mark.parametrize("R", [1.0, 1000.0])
def test_seed004_own_gain_accepted_at_own_cost(lateral, R):
    d = lateral
    args = (d["A"], d["Ad"], d["B"], d["Aa"], d["Adt"], d["Bu"])
    des = gc.rgcsc(*args, Q=np.eye(2), R=R)
    J = des.certified["guaranteed_cost"]
    c = fg.guaranteed_cost_fixed_gain(*args, des.gain, Q=np.eye(2), R=R, cost=J * (1 + TOL))
    assert c.certified and c.level_name == "guaranteed_cost" and c.peak_margins == {}
    assert c.certificate.verify() < 0 and "cost<=level" in c.certificate.blocks
    assert c.bounds["cost_bound"] <= c.bounds["guaranteed_cost_min"] * (1 + 1e-9)
    cm = fg.guaranteed_cost_fixed_gain(*args, des.gain, Q=np.eye(2), R=R, minimize=True)
    # the R = 1 optimum is flat (guaranteed_cost module docstring): the two solves of the
    # same SDP stop 4e-6 apart, inside the solver's tolerance on the level
    assert cm.gamma <= J * (1 + TOL)
    assert not fg.guaranteed_cost_fixed_gain(*args, des.gain, Q=np.eye(2), R=R,
                                             cost=J * (1 - 1e-2)).certified


def test_seed004_delay_free_bound_exceeds_exact_nominal_cost(lateral):
    d = lateral
    R = 1000.0
    des = gc.rgcc(d["A"], d["B"], d["Aa"], d["Bu"], Q=np.eye(2), R=R)
    c = fg.guaranteed_cost_fixed_gain(d["A"], None, d["B"], d["Aa"], None, d["Bu"], des.gain,
                                      Q=np.eye(2), R=R, minimize=True)
    assert c.certified and c.gamma <= des.certified["guaranteed_cost"] * (1 + TOL)
    # exact cost of the nominal delay-free loop (Ne = 0) from x(0) = phi0: X solves
    # Acl' X + X Acl + Q + K' R K = 0, J = phi0' X phi0 <= the certified (robust) bound
    K = des.gain
    Acl = d["A"] + d["B"] @ K
    X = sl.solve_continuous_lyapunov(Acl.T, -(np.eye(2) + R * K.T @ K))
    assert float(gc.PHI0 @ X @ gc.PHI0) <= c.gamma


# --------------------------------------------------------------------------------------
# seed 000: the CCL driver's analysis LMI, reused


def test_seed000_passive_gain_bounded_below_by_robust_passive_norm():
    data = dm.problem_data()
    K = np.zeros((2, 8))
    c = fg.delay_mixed_fixed_gain(K, minimize=True, data=data)
    assert c.certified and c.bounds["gamma2"] > 0
    assert dm.robust_passive_norm() <= c.bounds["hinf_gamma_min"] <= c.gamma
    assert set(c.peak_margins) == set(dm.Z2_NAMES)
    assert c.bounds["disturbance_energy"] == pytest.approx(1 / c.bounds["gamma2"] ** 2)
    assert fg.delay_mixed_fixed_gain(K, gamma=c.gamma * 1.01, data=data).certified
    assert not fg.delay_mixed_fixed_gain(K, gamma=0.99 * dm.robust_passive_norm(),
                                         data=data).certified
