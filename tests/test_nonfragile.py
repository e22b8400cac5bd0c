"""jaxsusp.synthesis.nonfragile (seed 001 Theorems 1-3, Algorithm 1) on a small plant.

The quarter-car LMIs (47x47 blocks, 16-128 of them) take minutes per solve on the 2-core CI
machine, so the theory is tested on a 2-state mass-spring-damper with an actuator, where one
solve takes about a second; the code path is the same (it is generic in n).

Oracles, independent of the solver's Schur-complemented blocks:
- Theorem 1's un-Schured bound (SI matrices mapped back from the solver's point) is negative
  definite on a grid of delays and gain factors, including inside the box;
- the Lyapunov-Krasovskii functional (20) along Monte-Carlo trajectories of the sampled loop
  with Bernoulli two-interval delays: E V(t) + E int z1^2 <= gamma^2 int w^2 (dissipation);
- the mean-square spectral radius of the sampled loop (< 1), cross-checked against the
  eigenvalues of the augmented delay system for a deterministic delay;
- the delay pmf against jaxsusp.delays.BernoulliTwoInterval's own sampler.
"""
import warnings

import jax
import numpy as np
import pytest
import scipy.linalg as sl

from jaxsusp import delays, presets
from jaxsusp.synthesis import nonfragile as nf

warnings.filterwarnings("ignore", message="Solution may be inaccurate")

DELAY = nf.DelaySpec(beta=0.8, phi_l=0.02, phi_u=0.05)
HE = 0.2


def toy(m, k=100.0, c=2.0):
    A = np.array([[0.0, 1.0], [-k / m, -c / m]])
    B = np.array([[0.0], [1.0 / m]])
    return {"A": A, "B": B, "Bw": np.array([[0.0], [1.0]]), "C1": A[[1]], "D1": B[[1]],
            "C2": np.array([[10.0, 0.0]]), "u_max": 50.0}


@pytest.fixture(scope="module")
def designs():
    rules = [toy(1.0)]
    sf, of = nf.algorithm1(rules, delay=DELAY, he=HE, du_max=1.0, rows=(1,))
    return rules, sf, of


def full_gain(d, n=2):
    K = d.rule_gains[0]
    return K if d.structure == "state_feedback" else K @ nf.measurement_matrix(n, d.info["measured"])


def test_certificates_reverify_and_blocks_are_symmetric(designs):
    _, sf, of = designs
    for d in (sf, of):
        assert d.certificate.verify() < 0
        for name, M in d.certificate.blocks.items():
            np.testing.assert_allclose(M, M.T, atol=1e-9 * max(1, np.abs(M).max()), err_msg=name)
        assert d.certified["hinf_gamma"] > 0
        assert d.certified["gain_factor"] == [1 - HE, 1 + HE]
    assert sf.gain.shape == (1, 2) and of.gain.shape == (1, 1)
    assert of.info["measured"] == [1]
    # a perturbed point must fail re-verification (the certificate is not the solver's word)
    bad = dict(sf.certificate.point)
    bad["g"] = 0.5 * bad["g"]
    with pytest.raises(Exception):
        type(sf.certificate)(**{**sf.certificate.__dict__, "point": bad}).verify()


@pytest.mark.parametrize("which", ["sf", "of"])
def test_theorem1_bound_negative_on_delay_box(designs, which):
    rules, sf, of = designs
    d = sf if which == "sf" else of
    mats = nf.lkf_matrices(d)
    K = full_gain(d)
    rng = np.random.default_rng(0)
    pts = [(a, b) for a in (0.0, DELAY.phi_l) for b in (DELAY.phi_l, DELAY.phi_u)]
    pts += [(rng.uniform(0, DELAY.phi_l), rng.uniform(DELAY.phi_l, DELAY.phi_u))
            for _ in range(5)]
    for p1, p2 in pts:
        for f in (1 - HE, 1.0, 1 + HE):
            lam = np.linalg.eigvalsh(nf.theorem1_matrix(rules[0], K, mats, DELAY, p1, p2, f))[-1]
            assert lam < 0, (p1, p2, f, lam)
    # Q, P_k, Z_k of the functional are positive definite in SI units
    for k in ("Q", "P1", "P2", "Z1", "Z2"):
        assert np.linalg.eigvalsh(mats[k])[0] > 0, k


def _simulate_loop(rule, K, f, dt, n_steps, w, key, n_real):
    """numpy sampled loop, exact ZOH: u_k = f K x_{k - d_k}, d_k from the library's process."""
    A, B, Bw = rule["A"], rule["B"], rule["Bw"]
    n = A.shape[0]
    M = sl.expm(np.block([[A, np.hstack([B, Bw])], [np.zeros((2, n + 2))]]) * dt)
    Phi, Gu, Gw = M[:n, :n], M[:n, n:n + 1], M[:n, n + 1:]
    proc = delays.BernoulliTwoInterval(DELAY.beta, DELAY.phi_l, DELAY.phi_u)
    off, _ = proc.offsets(dt, n_steps, (n_real,), key)
    d = np.round(np.asarray(off)).astype(int)  # (T, R)
    x = np.zeros((n_real, n_steps, n))
    xd = np.zeros_like(x)
    z = np.zeros((n_real, n_steps))
    xk = np.zeros((n_real, n))
    for k in range(n_steps):
        x[:, k] = xk
        idx = k - d[k]
        xdel = np.where((idx >= 0)[:, None], x[np.arange(n_real), np.maximum(idx, 0)], 0.0)
        u = f * xdel @ K.T  # (R, 1)
        xd[:, k] = xk @ A.T + u @ B.T + w[k] * Bw[:, 0]
        z[:, k] = (xk @ rule["C1"].T + u @ rule["D1"].T)[:, 0]
        xk = xk @ Phi.T + u @ Gu.T + w[k] * Gw[:, 0]
    return x, xd, z


def test_lk_functional_dissipation_on_random_trajectories(designs):
    """The certificate implies E{V' + z1^2 - gamma^2 w^2} <= 0, hence from zero history
    E V(t) + E int_0^t z1^2 <= gamma^2 int_0^t w^2 for every t, on random road inputs and
    random Bernoulli two-interval delay draws."""
    rules, sf, _ = designs
    mats = nf.lkf_matrices(sf)
    K = full_gain(sf)
    dt, T, R = 5e-4, 1600, 64
    rng = np.random.default_rng(3)
    for trial, f in enumerate((1 - HE, 1 + HE)):
        # a random smooth road velocity: sum of sines, decaying after 0.4 s
        t = np.arange(T) * dt
        w = sum(rng.normal() * np.sin(2 * np.pi * rng.uniform(0.5, 8) * t + rng.uniform(0, 6))
                for _ in range(4)) * (t < 0.4)
        x, xd, z = _simulate_loop(rules[0], K, f, dt, T, w, jax.random.PRNGKey(trial), R)
        V = nf.lkf_along(x, xd, dt, mats, DELAY)  # (R, T)
        lhs = V.mean(0) + np.cumsum((z ** 2).mean(0)) * dt
        rhs = mats["gamma"] ** 2 * np.cumsum(w ** 2) * dt
        assert np.all(V >= -1e-12)
        assert np.all(lhs <= rhs * 1.02 + 1e-9), float(np.max(lhs - rhs))
        assert lhs[-1] > 0.01 * rhs[-1]  # not vacuous: the functional carries real energy


def test_ms_spectral_radius_against_eigenvalues_and_design(designs):
    rules, sf, of = designs
    A, B = rules[0]["A"], rules[0]["B"]
    dt = 1e-3
    for d in (sf, of):
        K = full_gain(d)
        for f in (1 - HE, 1 + HE):
            assert nf.ms_spectral_radius(A, B, f * K, dt, nf.delay_pmf(DELAY, dt)) < 1
    # deterministic delay D steps: mean-square radius = (spectral radius of the lifted map)^2
    K = full_gain(sf)
    Phi, Gam = (sl.expm(np.block([[A, B], [np.zeros((1, 3))]]) * dt)[:2, k] for k in
                (slice(0, 2), slice(2, 3)))
    for D in (0, 7, 50):
        pmf = np.zeros(51)
        pmf[D] = 1.0
        N = 2 + 50
        G = np.zeros((N, N))
        G[:2, :2] = Phi
        G[2, :2] = K
        G[3:, 2:N - 1] = np.eye(49)
        if D == 0:
            G[:2, :2] += Gam @ K
        else:
            G[:2, 2 + D - 1] = Gam[:, 0]
        rho = np.max(np.abs(np.linalg.eigvals(G)))
        assert nf.ms_spectral_radius(A, B, K, dt, pmf) == pytest.approx(rho ** 2, rel=1e-4)
    # a clearly destabilising gain is detected
    assert nf.ms_spectral_radius(A, B, -50 * np.abs(K), dt, nf.delay_pmf(DELAY, dt)) > 1


def test_delay_pmf_matches_library_sampler():
    dt = 1e-3
    pmf = nf.delay_pmf(DELAY, dt)
    assert pmf.shape == (51,) and pmf.sum() == pytest.approx(1.0)
    proc = delays.BernoulliTwoInterval(DELAY.beta, DELAY.phi_l, DELAY.phi_u)
    off, _ = proc.offsets(dt, 4000, (50,), jax.random.PRNGKey(0))
    d = np.round(np.asarray(off)).astype(int).ravel()
    emp = np.bincount(d, minlength=51) / d.size
    np.testing.assert_allclose(emp, pmf, atol=4e-3)
    assert pmf[:21].sum() == pytest.approx(DELAY.beta, abs=0.02)


def test_fuzzy_conditions_hold_for_any_plant_and_controller_weights():
    """Two rules (m = 1, 1.5 kg), vertex conditions for every pair (i, j): Theorem 1's bound
    holds for the blended plant with *independently* drawn controller grades."""
    rules = [toy(1.0), toy(1.5)]
    sf = nf.state_feedback(rules, delay=DELAY, he=0.0, du_max=1.0)
    mats = nf.lkf_matrices(sf)
    rng = np.random.default_rng(5)
    for _ in range(6):
        h, kk = rng.dirichlet([1, 1]), rng.dirichlet([1, 1])
        plant = {k: sum(h[i] * rules[i][k] for i in range(2)) for k in rules[0] if k != "u_max"}
        K = sum(kk[j] * sf.rule_gains[j] for j in range(2))
        p1, p2 = rng.uniform(0, DELAY.phi_l), rng.uniform(DELAY.phi_l, DELAY.phi_u)
        assert np.linalg.eigvalsh(nf.theorem1_matrix(plant, K, mats, DELAY, p1, p2))[-1] < 0


def test_quarter_car_vertex_plants():
    rules = nf.vertex_plants()
    assert len(rules) == 4
    for r, (ms, mu) in zip(rules, [(256, 35), (256, 45), (384, 35), (384, 45)]):
        p = presets.build("quarter_it2_nonfragile", ms=float(ms), mu=float(mu))
        np.testing.assert_allclose(r["A"], np.asarray(p.A))
        np.testing.assert_allclose(r["B"][:, 0], [0, 1 / ms, 0, -1 / mu])
        np.testing.assert_allclose(r["C2"][1], [0, 0, 200000.0 / ((ms + mu) * 9.81), 0])
        assert r["u_max"] == 2500.0
    np.testing.assert_array_equal(nf.measurement_matrix(), [[1, 0, 0, 0], [0, 1, 0, 0],
                                                             [0, 0, 0, 1]])


def test_bad_inputs_raise():
    with pytest.raises(ValueError, match="beta"):
        nf.DelaySpec(beta=1.5)
    with pytest.raises(ValueError, match="phi_l"):
        nf.DelaySpec(phi_l=0.1, phi_u=0.05)
    with pytest.raises(ValueError, match="phi_l"):
        nf.DelaySpec(phi_l=-0.01)
    rules = [toy(1.0)]
    with pytest.raises(ValueError, match="HE"):
        nf.state_feedback(rules, he=1.2)
    with pytest.raises(ValueError, match="rho"):
        nf.state_feedback(rules, rho=0.0)
    with pytest.raises(ValueError, match="du_max"):
        nf.state_feedback(rules, du_max=60.0)
    with pytest.raises(ValueError, match="nonfragile"):
        nf.state_feedback(rules, nonfragile="other")
    with pytest.raises(ValueError, match="dt"):
        nf.delay_pmf(DELAY, 0.0)
    with pytest.raises(ValueError, match="phi1"):
        nf.theorem1_matrix(rules[0], np.zeros((1, 2)), {}, DELAY, 0.03, 0.04)
    with pytest.raises(ValueError, match="eps"):
        nf._setup(rules, delay=DELAY, he=0.0, rho=1.0, du_max=1.0, structure="state", eps=0.0)
    with pytest.raises(ValueError, match="gamma_bound"):
        nf.synthesize(rules, delay=DELAY, he=0.0, rho=1.0, du_max=1.0, structure="state",
                  name="x", gamma_bound=-1.0)


def test_design_record_roundtrip_reverifies_and_detects_tampering(designs):
    """A stored record rebuilds every block from the stored point (same builder): the gains
    and max eigenvalue come back identical; a perturbed variable fails the certificate."""
    import copy
    import json

    from jaxsusp.synthesis.lmi import SynthesisError

    rules, sf, of = designs
    for d in (sf, of):
        rec = json.loads(json.dumps(nf.design_record(d)))  # through JSON text
        back = nf.load_design(rec, rules=rules)
        np.testing.assert_allclose(back.gain, d.gain, rtol=1e-12)
        assert back.certificate.max_lmi_eig == pytest.approx(d.certificate.max_lmi_eig,
                                                              rel=1e-9, abs=1e-15)
        assert back.info["loaded_from_record"] is True
        bad = copy.deepcopy(rec)
        bad["point"]["M1"] = (np.asarray(bad["point"]["M1"]) + 10.0).tolist()
        with pytest.raises(SynthesisError):
            nf.load_design(bad, rules=rules)
        bad = copy.deepcopy(rec)
        del bad["point"]["Zc1"]
        with pytest.raises(SynthesisError, match="Zc1"):
            nf.load_design(bad, rules=rules)


def test_feasibility_at_gamma_bound_is_certified():
    """gamma_bound turns the gamma minimisation into a feasibility problem: the point must
    satisfy gamma <= bound and verify; eps < 1 (the -P Z P bound's scalar) is recorded."""
    rules = [toy(1.0)]
    s = nf.synthesize(rules, delay=DELAY, he=0.0, rho=1.0, du_max=1.0, structure="state",
                  name="fb", gamma_bound=50.0, eps=0.5)
    d = s.design
    assert d.certified["hinf_gamma"] <= 50.0 * (1 + 1e-7)
    assert d.certificate.verify() < 0
    assert d.info["settings"]["eps"] == 0.5 and d.info["settings"]["gamma_bound"] == 50.0


def test_smallest_certified_gamma_brackets_a_real_boundary():
    """The bisection's certified end is a re-verified certificate at gamma <= its bound, the
    refused end really is refused by a fresh solve, and the record agrees with its solves."""
    from jaxsusp.synthesis.lmi import SynthesisError

    rules = [toy(1.0)]
    kw = dict(delay=DELAY, he=0.0, rho=1.0, du_max=1.0, structure="state", name="bis")
    best, rec = nf.smallest_certified_gamma(rules, lo=0.5, hi=5.0, rtol=0.1, max_solves=5,
                                            **kw)
    d = best.design
    assert d.certificate.verify() < 0
    g = d.certified["hinf_gamma"]
    assert g == rec["certified_gamma"] and g <= rec["certified_bound"] * (1 + 1e-7)
    assert d.info["settings"]["gamma_bound"] == rec["certified_bound"]
    assert rec["refused_bound"] is not None and 0.5 < rec["refused_bound"] < g
    with pytest.raises(SynthesisError):
        nf.synthesize(rules, gamma_bound=rec["refused_bound"], **kw)
    solves = rec["solves"]
    assert rec["n_solves"] == len(solves) <= 5 and solves[0]["gamma_bound"] == 5.0
    assert g == min(s["gamma"] for s in solves if s["certified"])
    assert rec["refused_bound"] == max(s["gamma_bound"] for s in solves if not s["certified"])
    if rec["converged"]:
        assert g / rec["refused_bound"] - 1 <= 0.1


@pytest.mark.parametrize("bad, name", [
    (dict(lo=0.0), "lo"), (dict(lo=-1.0), "lo"), (dict(hi=np.inf), "hi"),
    (dict(lo=60.0), "lo"), (dict(rtol=0.0), "rtol"), (dict(rtol=1.0), "rtol"),
    (dict(max_solves=0), "max_solves"), (dict(gamma_bound=5.0), "gamma_bound")])
def test_smallest_certified_gamma_bad_args(bad, name):
    args = {**dict(lo=0.05, hi=50.0, delay=DELAY, he=0.0, rho=1.0, du_max=1.0,
                   structure="state", name="bis"), **bad}
    with pytest.raises(ValueError, match=name):
        nf.smallest_certified_gamma([toy(1.0)], **args)
