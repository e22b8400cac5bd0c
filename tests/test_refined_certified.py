"""refined_certified_<lmi> in tune_vs_lmi: the refined gain pulled back along the
segment from the LMI gain until the fixed-gain certificate of the LMI's own theorem accepts
it, at the LMI's own level and peak bounds (jaxsusp.synthesis.fixed_gain).

Seed 002 on a tiny config (the cheapest case): the certified gain lies on the segment, its
certificate is re-verified, and an independent H-inf norm and energy-to-peak gains are below
what it certifies.
"""
import dataclasses
import types

import numpy as np
import pytest

from jaxsusp import presets
from jaxsusp.experiments import common, refinement_case as rc, tune_vs_lmi as tv
from jaxsusp.synthesis import analysis as an
from jaxsusp.synthesis import hinf

SEED = "iwm_reliable_fuzzy"
SMALL = {"seeds": "002", "train.n": 4, "train.horizon": 0.8, "val.n": 2, "test.n": 3,
         "test.horizon": 0.8, "opt.steps": 6, "opt.val_every": 2, "certify.seeds": "002"}


@pytest.fixture(scope="module")
def run(tmp_path_factory):
    cfg, _ = common.apply_overrides(tv.default_config(True), SMALL)
    res = tv.run(cfg, tmp_path_factory.mktemp("refined_certified"))
    (case,) = res["cases"]
    return res, case


def test_certified_design_appended_and_reported(run):
    res, case = run
    names = [d["name"] for d in case["designs"]]
    assert names == ["passive", "lmi_conventional_hinf", "refined_conventional_hinf",
                     "refined_certified_conventional_hinf"]
    held = next(s for s in case["scenarios"] if s["name"] == "heldout_test_batch")["metrics"]
    assert set(names) == set(held)
    cmp = case["comparison"]["refined_certified"]
    assert case["comparison"]["refined_certified_reason"] is None
    assert cmp["name"] == names[-1] and cmp["certificate_reverified"] is True
    assert cmp["target_reduction"] == 0.08 and isinstance(cmp["target_met"], bool)
    assert cmp["heldout_rms_body_acc_reduction_vs_lmi"] == pytest.approx(
        1 - held[names[-1]]["rms_body_acc_mean"] / held[names[1]]["rms_body_acc_mean"])
    assert [r["design"] for r in tv.summary_rows(res)][-1] == names[-1]
    from jaxsusp.experiments import schema
    assert schema.validate(res) == []


def test_certified_gain_on_segment_and_certificate_holds(run):
    _, case = run
    lmi, ref, cert_d = case["designs"][1], case["designs"][2], case["designs"][3]
    K0, K1, K = (np.asarray(d["gain"], float) for d in (lmi, ref, cert_d))
    c = cert_d["certified"]
    s = c["step"]
    assert 0.0 <= s <= 1.0 and c["method"] == "fixed_gain_bisection"
    assert c["step"] == case["comparison"]["refined_certified"]["step"]
    np.testing.assert_allclose(K, K0 + s * (K1 - K0), rtol=0, atol=1e-12)
    if c["step_rejected"] is not None:  # bisection bracket: rejected step just beyond s
        assert s < c["step_rejected"] <= s + tv.default_config(True)["certify"]["tol"]
    # the LMI's own level, rho and peak bounds
    lc = lmi["certified"]
    assert c["hinf_gamma"] == pytest.approx(rc.certify_level(lc["hinf_gamma"]))
    assert c["rho"] == lc["rho"] and c["peak_bounds"] == lc["peak_bounds"]
    assert c["disturbance_energy"] == pytest.approx(c["rho"] / c["hinf_gamma"] ** 2)
    assert cert_d["certificate_max_lmi_eig"] < 0

    # re-certified from scratch, then checked against independent numbers
    design, _ = tv.lmi_design(SEED, tv.lmi_settings(tv.default_config(True)))
    fc = tv.CASES[SEED].certify(K, design)
    assert fc.certified and fc.certificate.verify() < 0
    plant = presets.build("iwm_shao2016")   # the conventional design's single vertex
    A, B, C, D = hinf.closed_loop(plant, K, outputs=["body_acc"])
    assert an.is_hurwitz(A) and float(an.hinf_norm(A, B, C, D)) <= c["hinf_gamma"]
    A, B, C, _ = hinf.closed_loop(plant, K, outputs=list(c["peak_bounds"]))
    assert np.all(an.energy_to_peak(A, B, C) < np.array(list(c["energy_to_peak_bound"].values())))
    assert cert_d["verified"]["hinf_norm"] <= c["hinf_gamma"]


def test_tradeoff_points_certified_at_their_stated_level(run):
    """Every point of the trade curve: its stated level is (1 + relax) times the LMI's, its
    certificate (re-solved here) accepts the gain there, the gain lies on the segment, and
    an independent H-inf norm and energy-to-peak gains stay within what it certifies."""
    _, case = run
    lmi, ref = case["designs"][1], case["designs"][2]
    K0, K1 = (np.asarray(d["gain"], float) for d in (lmi, ref))
    pts = case["comparison"]["certified_tradeoff"]
    relax = tv.default_config(True)["certify"]["relax"]
    assert [p["relax"] for p in pts] == relax
    design, _ = tv.lmi_design(SEED, tv.lmi_settings(tv.default_config(True)))
    plant = presets.build("iwm_shao2016")
    lc = lmi["certified"]
    for p in pts:
        K = np.asarray(p["gain"], float)
        assert p["stated_level"] == pytest.approx((1 + p["relax"]) * lc["hinf_gamma"])
        assert p["certified_level"] == pytest.approx(rc.certify_level(p["stated_level"]))
        np.testing.assert_allclose(K, K0 + p["step"] * (K1 - K0), rtol=0, atol=1e-12)
        assert p["certificate_reverified"] is True
        fc = tv.CASES[SEED].certify(K, rc.relaxed_design(design, p["relax"]))
        assert fc.certified and fc.certificate.verify() < 0
        c = p["certified"]
        assert c["rho"] == lc["rho"] and c["peak_bounds"] == lc["peak_bounds"]
        assert c["disturbance_energy"] == pytest.approx(c["rho"] / c["hinf_gamma"] ** 2)
        A, B, C, D = hinf.closed_loop(plant, K, outputs=["body_acc"])
        assert an.is_hurwitz(A) and float(an.hinf_norm(A, B, C, D)) <= p["certified_level"]
        A, B, C, _ = hinf.closed_loop(plant, K, outputs=list(c["peak_bounds"]))
        assert np.all(an.energy_to_peak(A, B, C)
                      < np.array(list(c["energy_to_peak_bound"].values())))
    # a looser stated level never certifies less of the segment here (checked, not assumed:
    # the certified set along a segment need not be an interval)
    steps = [case["comparison"]["refined_certified"]["step"]] + [p["step"] for p in pts]
    assert steps == sorted(steps)


def test_relaxed_design_raises_levels_only():
    design, _ = tv.lmi_design(SEED, tv.lmi_settings(tv.default_config(True)))
    d = rc.relaxed_design(design, 0.1)
    for k, v in design.certified.items():
        want = v * 1.1 if k in rc.RELAXED_LEVELS else v
        assert d.certified[k] == (pytest.approx(want) if k in rc.RELAXED_LEVELS else v)
    assert design.certified["hinf_gamma"] != d.certified["hinf_gamma"]   # a copy
    for bad in (0.0, -0.1, 1.5, float("nan"), True):
        with pytest.raises(ValueError, match="relax"):
            rc.relaxed_design(design, bad)


def test_target_inside_certified_set_is_taken_whole():
    design, _ = tv.lmi_design(SEED, tv.lmi_settings(tv.default_config(True)))
    K0 = np.asarray(design.gain, float)
    r = tv.certify_refined(tv.CASES[SEED].certify, design, K0, K0)
    assert r.s == 1.0 and r.s_fail is None and r.result.certified


def test_every_seed_has_a_certificate_and_a_case_without_one_reports_why():
    assert all(tv.CASES[s].certify is not None for s in tv.SEEDS)
    assert tv.default_config(True)["certify"]["seeds"] == tv.QUICK_SEEDS
    case = dataclasses.replace(tv.CASES["quarter_it2_nonfragile"], certify=None,
                               certify_missing="no fixed-gain form of this theorem")
    st = types.SimpleNamespace(seed=case.name, case=case, sd=case.data,
                               cfg=tv.default_config(False))
    cc = tv.case_certification(st, None)
    assert cc.K is None and cc.reason == case.certify_missing
    assert cc.name == f"refined_certified_{case.data['lmi']}"
    assert tv.case_tradeoff(st, None, None) == []
