"""jaxsusp.synthesis.fixed_gain.nonfragile_fixed_gain: seed 001's fixed-gain certificate.

Posed on a small problem so that a Theorem-2 solve takes seconds: a body on its suspension
(two states, 25 x 25 blocks instead of the quarter car's 47 x 47), one vertex, ``HE = 0.2``
(both gain-factor vertices), a short delay interval, skyhook-type output feedback on the
body velocity. The independent oracle: with ``beta(t)`` replaced by its mean the
``delta^2`` terms of Theorem 1's bound drop out (they are positive semidefinite), so the
same functional proves the deterministic loop ``u = f K (beta y(t - phi1) + (1 - beta)
y(t - phi2))`` stable with an H-inf norm below gamma, for constant ``phi1 in [0, phi_l]``,
``phi2 in [phi_l, phi_u]``: a certified level below a frequency-response value of such a
loop would be a bug. (The delay-free norm is not bounded by the theorem: ``phi2 >= phi_l``.)
"""
import math

import numpy as np
import pytest

from jaxsusp.synthesis import analysis as an
from jaxsusp.synthesis import fixed_gain as fg
from jaxsusp.synthesis import nonfragile as nf

TOL = 1e-4              # solver tolerance on a level (refinement_case.CERTIFY_LEVEL_TOL)
DELAY = nf.DelaySpec(beta=0.8, phi_l=0.01, phi_u=0.03)
ROWS = (1,)             # y = body velocity [m/s]
HE = 0.2
SETTINGS = dict(delay=DELAY, he=HE, rho=1e-4, du_max=50.0, tau=0.03, eps=1.0)


def body(ms, k=18000.0, c=1000.0):
    """x = [suspension deflection (m), body velocity (m/s)], w = road velocity [m/s],
    z1 = body acceleration [m/s^2], u [N]; the passive damper acts on the body velocity, so
    z1 has no direct feed-through from w (as the theorem assumes)."""
    return {"A": np.array([[0.0, 1.0], [-k / ms, -c / ms]]), "B": np.array([[0.0], [1 / ms]]),
            "Bw": np.array([[-1.0], [0.0]]), "C1": np.array([[-k / ms, -c / ms]]),
            "D1": np.array([[1 / ms]]), "C2": np.array([[1 / 0.08, 0.0]]), "u_max": 2500.0}


RULES = [body(300.0)]
C = nf.measurement_matrix(2, ROWS)


def two_delay_norm(rule, K, f, phi1, phi2, omega=np.geomspace(0.1, 1000.0, 3000)):
    """max over ``omega`` [rad/s] of ``|T(j omega)|`` of the mean loop with constant delays
    ``phi1``, ``phi2`` [s] (a lower bound of its H-inf norm when the loop is stable)."""
    A, B, Bw, C1, D1 = (rule[k] for k in ("A", "B", "Bw", "C1", "D1"))
    Kx = f * K @ C
    s = 1j * omega[:, None, None]
    e = DELAY.beta * np.exp(-s * phi1) + (1 - DELAY.beta) * np.exp(-s * phi2)
    M = s * np.eye(2) - A - (B @ Kx) * e
    T = (C1 + (D1 @ Kx) * e) @ np.linalg.solve(M, np.broadcast_to(Bw, (len(omega), 2, 1)))
    return float(np.max(np.abs(T)))


def oracle(K):
    """The largest of the mean loops' norms over vertices, gain factors and delay corners."""
    pl, pu = DELAY.phi_l, DELAY.phi_u
    out = 0.0
    for r in RULES:
        for f in (1 - HE, 1 + HE):
            out = max(out, an.delayed_hinf_norm(r["A"], r["B"], f * K @ C, r["Bw"], r["C1"],
                                                r["D1"], tau=pl))
            for p1, p2 in ((0.0, pl), (0.0, pu), (pl, pu)):
                out = max(out, two_delay_norm(r, K, f, p1, p2))
    return out


@pytest.fixture(scope="module")
def design():
    # L from Algorithm 1 on this plant (the state-feedback P), fixed here to save a solve
    return nf.synthesize(RULES, structure="output", name="of", L=np.array([[1.2]]), rows=ROWS,
                         fuzzy=False, gamma_bound=100.0, **SETTINGS).design


def test_own_gain_accepted_at_own_gamma_by_the_solve_and_at_the_design_point(design):
    g = design.certified["hinf_gamma"]
    bound = oracle(design.gain)
    for use_point in (False, True):
        c = fg.nonfragile_fixed_gain_for(design, design.gain, gamma=g * (1 + TOL),
                                         rules=RULES, use_point=use_point)
        assert c and c.certified and c.reason == ""
        assert c.gamma == pytest.approx(g * (1 + TOL))
        assert c.bounds["method"] == ("point" if use_point else "solve")
        assert c.certificate.verify() < 0                    # strictly, re-assembled
        assert float(c.certificate.point["g"]) == c.gamma
        assert c.bounds["n_blocks"] == len(c.certificate.blocks) == 2 * 4 + 1 + 1 + 5
        assert c.bounds["disturbance_energy"] == pytest.approx(0.03 * 1e-4 / c.gamma)
        assert c.bounds["gain_factor"] == [1 - HE, 1 + HE]
        assert set(c.peak_margins) == {"defl", "force"}
        assert all(0 <= r < 1 for r in c.peak_margins.values())
        assert bound < c.gamma
        if not use_point:
            # the feasibility point was verified at its own level: not below the oracle
            assert bound < c.bounds["hinf_gamma_min"] <= g * (1 + TOL)


def test_point_certifies_a_neighbourhood_only(design):
    g = design.certified["hinf_gamma"] * (1 + TOL)
    kw = dict(gamma=g, rules=RULES, solve_lmi=False)
    assert fg.nonfragile_fixed_gain_for(design, 1.01 * design.gain, **kw).certified
    far = fg.nonfragile_fixed_gain_for(design, 4.0 * design.gain, **kw)
    assert not far and far.certificate is None and "solve_lmi=False" in far.reason


def test_rejects_a_gain_that_destabilises_the_delayed_loop(design):
    g = design.certified["hinf_gamma"] * (1 + TOL)
    r = RULES[0]
    scale = next(s for s in (5.0, 10.0, 20.0, 40.0, 80.0)
                 if an.is_hurwitz(r["A"] + r["B"] @ (s * design.gain) @ C)
                 and not an.delay_stable(r["A"], r["B"] @ (s * design.gain) @ C, DELAY.phi_l))
    K = scale * design.gain
    c = fg.nonfragile_fixed_gain_for(design, K, gamma=g, rules=RULES)
    assert not c and c.certificate is None and "not stable" in c.reason
    # without the screen the LMIs refuse it themselves
    c = fg.nonfragile_fixed_gain_for(design, K, gamma=g, rules=RULES, screen=False,
                                     use_point=False)
    assert not c and "not certifiable" in c.reason


def test_rejects_a_level_below_the_delayed_norm(design):
    K = design.gain
    nrm = an.delayed_hinf_norm(RULES[0]["A"], RULES[0]["B"], (1 - HE) * K @ C, RULES[0]["Bw"],
                               RULES[0]["C1"], RULES[0]["D1"], tau=DELAY.phi_l)
    c = fg.nonfragile_fixed_gain_for(design, K, gamma=0.99 * nrm, rules=RULES)
    assert not c and "H-inf norm of the loop" in c.reason
    c = fg.nonfragile_fixed_gain_for(design, K, gamma=0.99 * nrm, rules=RULES, screen=False)
    assert not c and c.certificate is None


def test_minimised_level_between_oracle_and_design_gamma(design):
    g = design.certified["hinf_gamma"]
    c = fg.nonfragile_fixed_gain_for(design, design.gain, gamma=g, minimize=True, rules=RULES,
                                     use_point=False, max_solves=2, min_rtol=0.05)
    assert c.certified and c.bounds["method"] == "solve" and c.bounds["solves"] <= 2
    assert c.gamma == c.bounds["hinf_gamma_min"] < g
    assert oracle(design.gain) < c.gamma
    assert c.bounds["screen_norm"] <= c.bounds["hinf_gamma_lower"] < c.gamma
    c.certificate.verify()
    assert float(c.certificate.point["g"]) == c.gamma    # verified at the level it claims


def test_bad_inputs_raise_before_any_solve(design, monkeypatch):
    def no_solve(*a, **k):
        raise AssertionError("solved although the input is invalid")

    monkeypatch.setattr(fg, "solve", no_solve)
    K = design.gain
    kw = dict(delay=DELAY, rows=ROWS, he=HE, rho=1e-4, du_max=50.0, tau=0.03)
    cases = [
        (dict(K=np.ones((1, 2))), "K"),                   # (m, n) instead of (m, p)
        (dict(K=np.array([[np.nan]])), "K"),
        (dict(K=np.ones((2, 1, 2))), r"K\[0\]"),
        (dict(gamma=0.0), "gamma"), (dict(gamma=-1.0), "gamma"),
        (dict(gamma=math.inf), "gamma"), (dict(gamma=None), "gamma"),
        (dict(he=1.0), "he"), (dict(he=-0.1), "he"), (dict(rho=0.0), "rho"),
        (dict(du_max=2500.0), "du_max"), (dict(eps=0.0), "eps"), (dict(tau=-1.0), "tau"),
        (dict(rows=(2,)), "rows"), (dict(rows=(1, 1)), "rows"),
        (dict(delay=(0.8, 0.01, 0.03)), "delay"),
        (dict(scaling=(np.ones(3), 1000.0)), "scaling"),
        (dict(point={"P": np.eye(2)}), "point"),
        (dict(max_solves=0, minimize=True), "max_solves"),
        (dict(min_rtol=0.0, minimize=True), "min_rtol"),
    ]
    for over, name in cases:
        args = {**kw, "gamma": 50.0, **over}
        with pytest.raises(ValueError, match=name):
            fg.nonfragile_fixed_gain(RULES, args.pop("K", K), **args)
    with pytest.raises(ValueError, match="design"):
        fg.nonfragile_fixed_gain_for(object(), K)


def test_a_cvxopt_design_is_certified_by_clarabel_with_the_gain_fixed():
    """Two independent interior-point solvers: the default path (CVXOPT's normal equations,
    :data:`nonfragile.SOLVER_OPTIONS`) designs a gain; Clarabel, solving the fixed-gain
    form from scratch (no candidate point), certifies that gain at the design's gamma."""
    d = nf.synthesize(RULES, structure="state", name="sf", fuzzy=False, gamma_bound=50.0,
                      **SETTINGS).design
    assert d.certificate.solver.upper() == "CVXOPT" and d.certificate.verify() < 0
    g = d.certified["hinf_gamma"]
    assert g <= 50.0
    c = fg.nonfragile_fixed_gain(RULES, d.gain, rows=range(2), gamma=g * (1 + TOL),
                                 screen=False,
                                 solver_options=nf.CLARABEL_OPTIONS, **SETTINGS)
    assert c.certified and c.certificate.solver.upper() == "CLARABEL"
    assert c.certificate.verify() < 0
