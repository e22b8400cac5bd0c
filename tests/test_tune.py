"""jaxsusp.tune: constraint handling, stability guard, gradients, sensitivities.

Oracles: a toy problem with a closed-form constrained optimum; jaxsusp.synthesis.analysis
(scipy expm, numpy eig) for the sampled delayed loop's spectral radius; central finite
differences for every gradient; the closed-form bump for the scenario generator.
"""
import dataclasses
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from jaxsusp import controllers as ctl
from jaxsusp import metrics, presets, roads, tune
from jaxsusp import montecarlo as mc
from jaxsusp.simulate import simulate
from jaxsusp.synthesis import analysis as an

jax.config.update("jax_enable_x64", True)

DT = 1e-3
NAMES = presets.build("iwm_shao2016").output_names
HARD = ["defl", "motor_force", "tyre_load", "force"]
# a stabilising seed-002 gain (u = K x, SI): the paper's conventional Kc
K_PAPER = 1e4 * np.array([[-1.649, 0.092, -2.448, -0.052, 0.329, 0.113]])


@pytest.fixture(scope="module")
def batch():
    scen = [tune.Bump(height=0.05, length=2.0, speed=(5.0, 8.0), start=0.05),
            tune.RandomRoad("B", (10.0, 20.0))]
    spec = {"ms": mc.Uniform(238.0, 442.0), "input_delay": mc.Uniform(0.0, 0.004)}
    return tune.make_batch(0, "iwm_shao2016", spec, 4, dt=DT, horizon=0.4, scenarios=scen,
                           weights=[0.5, 0.5])


# --------------------------------------------------------------------------------------
# constraint handling on a toy problem


def test_augmented_lagrangian_finds_the_known_constrained_optimum():
    # min (x-2)^2 + (y-1)^2  s.t.  x + y <= 1,  y >= -5 (inactive): optimum (1, 0), f = 2
    def fn(p):
        f = (p[0] - 2.0) ** 2 + (p[1] - 1.0) ** 2
        g = jnp.stack([p[0] + p[1] - 1.0, -5.0 - p[1]])
        return f, g, {}

    res = tune.minimize(fn, jnp.array([0.5, 0.5]), lr=lambda it: 0.05 * 0.99 ** it,
                        steps=200, inner_steps=10, mu0=10.0)
    x = np.asarray(res.params)
    assert res.feasible
    assert x[0] + x[1] <= 1.0  # an accepted iterate, not a penalised one
    np.testing.assert_allclose(x, [1.0, 0.0], atol=1e-2)
    assert res.objective == pytest.approx(2.0, abs=2e-2)
    # the unconstrained minimum (2, 1) violates the constraint: iterates were rejected
    assert any(not h["feasible"] for h in res.history)


def test_minimize_reports_no_feasible_iterate_instead_of_a_penalised_point():
    def fn(p):  # x <= -1 and x >= 1: empty feasible set
        return p[0] ** 2, jnp.stack([p[0] + 1.0, 1.0 - p[0]]), {}

    res = tune.minimize(fn, jnp.array([0.3]), steps=30)
    assert not res.feasible and res.status == "no_feasible_iterate"
    np.testing.assert_array_equal(np.asarray(res.params), [0.3])
    with pytest.raises(tune.InfeasibleStartError):
        tune.minimize(fn, jnp.array([0.3]), steps=5, require_feasible=True)


def test_smooth_max_brackets_the_max():
    x = jnp.array([[0.2, 0.9, -0.4], [0.95, 0.1, 0.3]])
    t = 0.05
    s = tune.smooth_max(x, t)
    assert float(jnp.max(x)) <= float(s) <= float(jnp.max(x)) + t * np.log(x.size)


# --------------------------------------------------------------------------------------
# stability guard


def test_spectral_radius_matches_synthesis_analysis(batch):
    K = np.broadcast_to(K_PAPER, (batch.n, 1, 6))
    d = np.array([0, 1, 3, 7])
    rho = tune.spectral_radius(batch.plant, K, d)
    plants = presets.build("iwm_shao2016", ms=np.asarray(batch.params["ms"]))
    for i in range(batch.n):
        ref = an.sampled_delay_spectral_radius(np.asarray(plants.A[i]), np.asarray(plants.B_u[i]),
                                               K_PAPER, DT, int(d[i]))
        assert rho[i] == pytest.approx(ref, rel=1e-9)
    # a destabilising gain is seen as such by both
    bad = -30 * K_PAPER
    assert an.sampled_delay_spectral_radius(np.asarray(plants.A[0]), np.asarray(plants.B_u[0]),
                                            bad, DT, 3) > 1
    assert tune.spectral_radius(batch.plant, np.broadcast_to(bad, (batch.n, 1, 6)), 3)[0] > 1


def test_refinement_never_returns_a_gain_that_diverges_or_violates_on_training(batch):
    # an objective that *rewards* large deflection pushes the gain towards instability;
    # with a huge step many iterates diverge or break the constraints
    obj = tune.Objective({"defl": -1.0, "body_acc": 0.1}, HARD,
                         scales={"defl": 0.01, "body_acc": 1.0}, margin=0.05)
    pol = tune.state_feedback_policy(K_PAPER)
    r = tune.refine(pol, batch, obj, NAMES, steps=25, lr=0.6, inner_steps=5, clip=None)
    assert r.feasible
    assert any(h.get("action") == "backtrack" or not h["feasible"] for h in r.opt.history)
    K = np.asarray(r.params)
    # independent re-simulation with the simulator itself (whole-step delays)
    plant = presets.build("iwm_shao2016", ms=np.asarray(batch.params["ms"]))
    res = simulate(plant, ctl.StateFeedback(jnp.asarray(K)), batch.w, dt=DT,
                   input_delay=np.asarray(batch.delay), delay_rounding="nearest")
    m = metrics.summary(res)
    assert not np.any(np.asarray(m["diverged"]))
    for o in HARD:
        assert np.all(np.asarray(m[f"peak_{o}_ratio"]) <= 1 - obj.margin + 1e-12), o
    d = np.round(np.asarray(batch.delay) / DT).astype(int)
    for i in range(batch.n):
        assert an.sampled_delay_spectral_radius(np.asarray(plant.A[i]), np.asarray(plant.B_u[i]),
                                                K, DT, int(d[i])) < 1


# --------------------------------------------------------------------------------------
# gradients


def test_objective_gradient_matches_central_differences(batch):
    obj = tune.Objective({"body_acc": 1.0, "defl": 2.0}, HARD,
                         scales={"body_acc": 1.0, "defl": 0.01})

    def J(K):
        return tune.evaluate(ctl.StateFeedback(K), batch, obj, NAMES).objective

    K0 = jnp.asarray(K_PAPER)
    g = np.asarray(jax.jit(jax.grad(J))(K0))
    Jj = jax.jit(J)
    for j in (0, 1, 4, 5):
        h = 1e-5 * abs(K_PAPER[0, j])
        e = np.zeros_like(K_PAPER)
        e[0, j] = h
        fd = (float(Jj(K0 + e)) - float(Jj(K0 - e))) / (2 * h)
        assert g[0, j] == pytest.approx(fd, rel=2e-5, abs=1e-12 * abs(fd) + 1e-14), j
    # long horizons through remat give the same gradient as the plain scan
    gr = np.asarray(jax.grad(lambda K: tune.evaluate(ctl.StateFeedback(K), batch, obj, NAMES,
                                                     remat=True).objective)(K0))
    np.testing.assert_allclose(gr, g, rtol=1e-9)


def test_objective_gradient_is_finite_where_an_output_is_at_rest(batch):
    """With no road the loop stays at rest: every RMS is 0, where sqrt has no derivative.
    The objective's gradient must be the subgradient 0, not NaN; with the road back it is
    nonzero and finite."""
    obj = tune.Objective({"body_acc": 1.0}, HARD)
    still = dataclasses.replace(batch, w=jnp.zeros_like(batch.w))

    def J(K, b):
        return tune.evaluate(ctl.StateFeedback(K), b, obj, NAMES).objective

    K0 = jnp.asarray(K_PAPER)
    g0 = np.asarray(jax.grad(J)(K0, still))
    assert float(J(K0, still)) == 0.0 and np.all(g0 == 0.0)
    g = np.asarray(jax.grad(J)(K0, batch))
    assert np.all(np.isfinite(g)) and np.any(g != 0.0)


def test_delay_and_mass_sensitivities_match_finite_differences():
    t = roads.time_grid(DT, 1.0)
    _, w = roads.bump(t, 0.1, 2.0, 30 / 3.6, start=0.1)
    i = NAMES.index("body_acc")
    f = tune.make_sensitivity("iwm_shao2016", dict(presets.PRESETS["iwm_shao2016"].params),
                              ctl.StateFeedback(jnp.asarray(K_PAPER)), jnp.asarray(w[:, None]),
                              dt=DT, metric=lambda r: jnp.sqrt(r.sum_sq[i] / r.n_steps),
                              max_tau=0.01)
    x = {"tau": 0.0045, "ms": 300.0}  # half a step: the interpolated read is linear here
    v, g = f(x)
    fd_tau = tune.central_difference(lambda s: f({**x, "tau": s})[0], x["tau"], 1e-4)
    fd_ms = tune.central_difference(lambda s: f({**x, "ms": s})[0], x["ms"], 0.5)
    assert g["tau"] == pytest.approx(fd_tau, rel=1e-4)
    assert g["ms"] == pytest.approx(fd_ms, rel=1e-4)
    assert g["tau"] != 0.0 and g["ms"] != 0.0
    # the same delay rounded to whole steps: the value agrees at a whole-step delay
    v5, _ = f({**x, "tau": 0.005})
    res = simulate(presets.build("iwm_shao2016", ms=300.0), ctl.StateFeedback(jnp.asarray(K_PAPER)),
                   jnp.asarray(w[:, None]), dt=DT, input_delay=0.005)
    assert v5 == pytest.approx(float(jnp.sqrt(res.sum_sq[i] / res.n_steps)), rel=1e-9)


# --------------------------------------------------------------------------------------
# data and policies


def test_scenario_mix_proportions_and_bump_shape():
    sc = [tune.Bump(height=(0.04, 0.08), length=2.0, speed=(5.0, 10.0), start=0.1),
          tune.RandomRoad("C", 12.0)]
    w, info = tune.scenario_mix(3, 8, dt=DT, horizon=1.5, scenarios=sc, weights=[3, 1])
    assert w.shape == (8, 1500, 1)
    assert list(info["scenario"]) == [0] * 6 + [1] * 2
    z = np.cumsum(np.asarray(w[:, :, 0]), axis=1) * DT  # displacement [m]
    for s in range(6):  # (1 - cos) bump: peak = height, back to zero after it
        assert z[s].max() == pytest.approx(info["height"][s], rel=1e-3)
        assert abs(z[s, -1]) < 1e-3 * info["height"][s]  # sampled-velocity quadrature
    assert np.all(np.std(np.asarray(w[6:, :, 0]), axis=1) > 0)
    # half car: the rear wheel meets the bump (a + b) / v later
    wh, ih = tune.scenario_mix(3, 2, dt=DT, horizon=1.5, scenarios=[sc[0]], wheelbase=(1.5, 2.5))
    zf, zr = (np.cumsum(np.asarray(wh[0, :, j])) * DT for j in (0, 1))
    lag = (np.argmax(zr) - np.argmax(zf)) * DT
    assert lag == pytest.approx(4.0 / ih["speed"][0], abs=1.5 * DT)
    with pytest.raises(ValueError, match="weights"):
        tune.scenario_mix(0, 4, dt=DT, horizon=1.0, scenarios=sc, weights=[1, -1])
    with pytest.raises(KeyError, match="not parameters"):
        tune.make_batch(0, "iwm_shao2016", {"mass": 300.0}, 2, dt=DT, horizon=0.1,
                        scenarios=sc)


def test_policies_effective_gains_reproduce_the_controllers(batch):
    x = jnp.asarray(np.random.default_rng(0).standard_normal((6, batch.n)))
    lo, hi = 1 / 442.0, 1 / 238.0
    R = jnp.asarray(np.stack([K_PAPER, 0.5 * K_PAPER]))
    pols = [tune.state_feedback_policy(K_PAPER),
            tune.output_feedback_policy(K_PAPER[:, [0, 1, 5]], (0, 1, 5), 6),
            tune.fuzzy_policy(R, ctl.linear_grades(lo, hi), lambda p: 1 / p["ms"])]
    for pol in pols:
        c = ctl.batch_last(pol.make(pol.params, batch), (batch.n,))
        _, u = c.step(c.init(batch.n), x, 0.0)  # (1, N)
        Ks = np.asarray(pol.gains(pol.params, batch))  # (N, 1, 6)
        np.testing.assert_allclose(np.asarray(u), np.einsum("Nmn,nN->mN", Ks, np.asarray(x)),
                                   rtol=1e-12)


def test_tune_flag_runs_tune_vs_lmi_restricted_to_the_seed(monkeypatch, tmp_path):
    import jaxsusp.experiments.__main__ as cli
    from jaxsusp.experiments import common, tune_vs_lmi

    seen = {}

    def fake(names, *, quick, out, seed, sets, **kw):
        seen.update(names=names, sets=sets)
        cfg, used = common.apply_overrides(tune_vs_lmi.default_config(True), sets)
        seen["cfg_seeds"] = cfg["seeds"]
        return []

    monkeypatch.setattr(cli, "run_experiments", fake)
    assert cli.main(["run", "iwm_reliable_fuzzy", "--tune", "--quick", "--out",
                     str(tmp_path)]) == 0
    assert seen["names"] == ["tune_vs_lmi"]
    assert seen["cfg_seeds"] == ["iwm_reliable_fuzzy"]
    with pytest.raises(SystemExit, match="no LMI design"):
        cli.main(["run", "passive", "--tune", "--out", str(tmp_path)])


def test_seed003_case_refined_gain_feasible_on_training_and_heldout_matches_numpy_zoh(tmp_path):
    """Seed 003 (Burkan 2017 box, sine road, hard defl + 2000 N force bounds) on a tiny
    config: the refined gain meets every training bound with the margin (re-evaluated), and
    the held-out metrics in results.json equal an independent re-simulation of each test
    sample (continuous quarter car, scipy expm ZOH, ``u_k = K x_k``, numpy loop)."""
    import scipy.linalg as sla

    from jaxsusp.experiments import common, tune_vs_lmi as tv
    from jaxsusp import plants

    cfg, _ = common.apply_overrides(tv.default_config(True), {
        "seeds": 3, "train.n": 4, "train.horizon": 0.8, "val.n": 2, "test.n": 3,
        "test.horizon": 0.8, "opt.steps": 6, "opt.val_every": 2})
    assert tv.resolve_seeds(cfg["seeds"]) == ["quarter_adaptive_robust"]
    assert "quarter_adaptive_robust" not in tv.default_config(True)["seeds"]  # quick stays fast
    assert "quarter_adaptive_robust" in tv.default_config(False)["seeds"]
    res = tv.run(cfg, tmp_path)
    (case,) = res["cases"]
    names = [d["name"] for d in case["designs"]]
    assert names == ["passive", "lmi_hinf", "refined_hinf"]
    sd = tv.SEEDS["quarter_adaptive_robust"]
    K1 = np.asarray(case["designs"][2]["gain"])
    held = next(s for s in case["scenarios"] if s["name"] == "heldout_test_batch")
    assert held["u_max"] == 2000.0

    # 1. feasible on its own training batch (every sample, with the training margin)
    train = tv.batch("quarter_adaptive_robust", cfg, "train")
    obj = tune.Objective(sd["weights"], sd["constraints"], margin=cfg["opt"]["margin"])
    ev = tune.evaluate(ctl.StateFeedback(jnp.asarray(K1)), train, obj,
                       presets.build("quarter_burkan2017").output_names)
    assert not bool(np.any(ev.diverged))
    assert float(np.max(ev.g)) <= 1e-12

    # 2. held-out metrics vs a numpy ZOH loop on the same sampled plants and roads
    test = tv.batch("quarter_adaptive_robust", cfg, "test")
    prm = {k: np.asarray(v) for k, v in test.params.items()}
    lo = {k: v[0] for k, v in sd["box"].items()}
    hi = {k: v[1] for k, v in sd["box"].items()}
    assert all(np.all((prm[k] >= lo[k]) & (prm[k] <= hi[k])) for k in lo)
    dt, T = cfg["sim"]["dt"], test.n_steps
    rms, worst, ratios = [], 0.0, {"defl": [], "force": []}
    base = dict(presets.PRESETS["quarter_burkan2017"].params)
    for i in range(test.n):
        p = plants.quarter_car(**{**base, "ms": prm["ms"][i], "ks": prm["ks"][i],
                                  "cs": prm["cs"][i]}, u_max=2000.0)
        A, Bu, Bw = (np.asarray(x, float) for x in (p.A, p.B_u, p.B_w))
        C, Du, Dw = (np.asarray(x, float) for x in (p.C_z, p.D_zu, p.D_zw))
        n = A.shape[0]
        M = np.zeros((n + 2, n + 2))
        M[:n, :n], M[:n, n:n + 1], M[:n, n + 1:] = A, Bu, Bw
        E = sla.expm(M * dt)
        Phi, Gu, Gw = E[:n, :n], E[:n, n:n + 1], E[:n, n + 1:]
        t = np.arange(T) * dt
        w = 2 * np.pi * prm["frequency"][i] * prm["amplitude"][i] * np.cos(
            2 * np.pi * prm["frequency"][i] * t)
        x, z = np.zeros(n), np.zeros((T, C.shape[0]))
        for k in range(T):
            u = K1 @ x
            z[k] = C @ x + Du @ u + Dw[:, 0] * w[k]
            x = Phi @ x + Gu @ u + Gw[:, 0] * w[k]
        bi = [list(p.output_names).index(o) for o in ("body_acc", "defl", "force")]
        rms.append(np.sqrt(np.mean(z[:, bi[0]] ** 2)))
        worst = max(worst, np.max(np.abs(z[:, bi[1]])) / 0.1,
                    np.max(np.abs(z[:, bi[2]])) / 2000.0)
        ratios["defl"].append(np.max(np.abs(z[:, bi[1]])) / 0.1)
        ratios["force"].append(np.max(np.abs(z[:, bi[2]])) / 2000.0)
    m = held["metrics"]["refined_hinf"]
    assert m["rms_body_acc_mean"] == pytest.approx(np.mean(rms), rel=1e-6)
    assert m["rms_body_acc_max"] == pytest.approx(np.max(rms), rel=1e-6)
    assert m["worst_ratio"] == pytest.approx(worst, rel=1e-6)
    _check_envelope_and_families(tv, case, cfg, per={"refined_hinf": {
        "rms_body_acc": np.asarray(rms), **{f"peak_{k}_ratio": np.asarray(v)
                                            for k, v in ratios.items()}}})


def test_delay_history_batch_matches_a_numpy_loop_with_the_same_draws():
    """tune.with_delay_history (seed 001's Bernoulli network delay, one history per sample)
    and tune.simulate_batch against a NumPy ZOH loop that reads u_{k - round(phi_k / dt)}
    with the sample's effectiveness; the draws have the process's interval statistics."""
    import scipy.linalg as sla

    from jaxsusp import delays

    pre = "quarter_it2_nonfragile"
    spec = {"ms": mc.Uniform(256.0, 384.0), "mu": mc.Uniform(35.0, 45.0),
            tune.EFFECT_KEY: mc.Uniform(0.6, 1.4)}
    b = tune.make_batch(3, pre, spec, 3, dt=DT, horizon=0.5,
                        scenarios=[tune.Bump(height=0.05, length=3.0, speed=15.0, start=0.05)])
    proc = delays.BernoulliTwoInterval(0.8, 0.035, 0.095)
    b = tune.with_delay_history(b, proc, 11)
    h = np.asarray(b.delay)
    assert h.shape == (b.n, b.n_steps) and b.max_delay == 0.095
    assert 0.0 <= h.min() and h.max() <= 0.095
    low = np.mean(h <= 0.035)
    assert abs(low - 0.8) < 4 * np.sqrt(0.16 / h.size)
    K = np.array([[4000.0, -1400.0, -470.0]])
    res = tune.simulate_batch(ctl.OutputFeedback(jnp.asarray(K), (0, 1, 3)), b, save_every=1)
    z = np.asarray(res.z)  # (N, T, p)
    prm = {k: np.asarray(v) for k, v in b.params.items()}
    from jaxsusp import plants

    base = dict(presets.PRESETS[pre].params)
    for i in range(b.n):
        p = plants.quarter_car(**{**base, "ms": prm["ms"][i], "mu": prm["mu"][i]})
        A, Bu, Bw, C, Du = (np.asarray(x, float) for x in (p.A, p.B_u, p.B_w, p.C_z, p.D_zu))
        E = sla.expm(np.block([[A, Bu, Bw], [np.zeros((2, 6))]]) * DT)
        Phi, Gu, Gw = E[:4, :4], E[:4, 4], E[:4, 5]
        x, cmd, zi = np.zeros(4), [], []
        w = np.asarray(b.w)[i, :, 0]
        for k in range(b.n_steps):
            cmd.append(float(K[0] @ x[[0, 1, 3]]))
            d = int(np.round(h[i, k] / DT))
            u = prm[tune.EFFECT_KEY][i] * (cmd[k - d] if k >= d else 0.0)
            zi.append(C @ x + Du[:, 0] * u)
            x = Phi @ x + Gu * u + Gw * w[k]
        np.testing.assert_allclose(z[i], np.asarray(zi), rtol=1e-7, atol=1e-9)


def test_seed001_case_refined_output_feedback_feasible_under_the_drawn_delays(tmp_path):
    """Seed 001 on a tiny config: warm start = our certified output feedback (re-verified
    record); the refined gain meets every training bound with the margin under the training
    delay histories (re-evaluated), its mean-square radius under the Bernoulli process is
    < 1 (exact second moment, recomputed here) and the LMI entry keeps its certificate."""
    from jaxsusp.experiments import common, tune_vs_lmi as tv
    from jaxsusp.synthesis import nonfragile as nf

    cfg, _ = common.apply_overrides(tv.default_config(True), {
        "seeds": "001", "train.n": 4, "train.horizon": 0.8, "val.n": 2, "test.n": 3,
        "test.horizon": 0.8, "opt.steps": 6, "opt.val_every": 2})
    res = tv.run(cfg, tmp_path)
    (case,) = res["cases"]
    assert [d["name"] for d in case["designs"]] == ["passive", "lmi_ours_of", "refined_ours_of"]
    sd = tv.SEEDS["quarter_it2_nonfragile"]
    lmi, ref = case["designs"][1], case["designs"][2]
    assert ref["structure"] == "output_feedback" and ref["measured_rows"] == [0, 1, 3]
    assert lmi["verified"]["certified_gamma_holds"] is True
    assert ref["verified"]["certified_gamma_holds"] is None
    K1 = np.asarray(ref["gain"])
    train = tv.batch("quarter_it2_nonfragile", cfg, "train")
    assert np.ndim(train.delay) == 2
    obj = tune.Objective(sd["weights"], sd["constraints"], margin=sd["opt"]["margin"])
    ev = tune.evaluate(tv.controller(sd, K1), train, obj,
                       presets.build(sd["preset"]).output_names)
    assert not bool(np.any(ev.diverged)) and float(np.max(ev.g)) <= 1e-12
    p = presets.build(sd["preset"])
    Kf = K1 @ np.eye(4)[[0, 1, 3]]
    pmf = nf.delay_pmf(nf.DelaySpec(0.8, 0.035, 0.095), DT)
    r = nf.ms_spectral_radius(np.asarray(p.A), np.asarray(p.B_u), Kf, DT, pmf)
    assert r < 1
    assert ref["verified"]["ms_radius_beta_0.8"] == pytest.approx(r, rel=1e-6)
    _check_envelope_and_families(tv, case, cfg)
    bern = next(s for s in case["scenarios"] if s["name"] == "paper_bump_bernoulli_delay")
    assert bern["in_envelope"] is False and "delay" in bern["envelope_reason"]
    # the summary's hard-constraint table counts the outside scenario in its own row
    from jaxsusp.experiments import summary

    rows = {r[1]: r for r in summary.constraint_rows({"tune_vs_lmi": res})}
    for d in case["designs"]:
        assert rows[d["name"]][5].endswith("/1")  # in-envelope: the nominal bump only
        assert rows[f"{d['name']} [outside envelope]"][4] == "paper_bump_bernoulli_delay"
    assert len(summary.family_rows({"tune_vs_lmi": res})) == len(case["by_family"]["rows"])


def test_seed004_case_refined_afs_gain_feasible_and_heldout_matches_numpy(tmp_path):
    """Seed 004 (RGCSC at 100 km/h, physical loop with the 50 ms actuator lag and a
    transport delay): the refined gain meets the side-slip and AFS bounds on every training
    sample; the held-out RMS yaw-rate error equals a NumPy re-simulation (expm ZOH of the
    3-state loop built here from jaxsusp.synthesis.guaranteed_cost.lateral_data, whole-step delay);
    the reported transport-delay margin of the LMI gain brackets the sampled loop's
    stability change (lifted spectral radius at 0.9x and 1.1x the margin)."""
    import scipy.linalg as sla

    from jaxsusp.experiments import common, lateral_guaranteed_cost as q4, tune_vs_lmi as tv
    from jaxsusp.synthesis import guaranteed_cost as gc

    cfg, _ = common.apply_overrides(tv.default_config(True), {
        "seeds": "004", "train.n": 4, "val.n": 2, "test.n": 3, "opt.steps": 6,
        "opt.val_every": 2})
    res = tv.run(cfg, tmp_path)
    (case,) = res["cases"]
    sd = tv.SEEDS["lateral_guaranteed_cost"]
    lmi, ref = case["designs"][1], case["designs"][2]
    assert lmi["name"] == "lmi_rgcsc_100kmh_R1000" and ref["measured_rows"] == [0, 1]
    ccfg = tv.case_config(sd, cfg)
    train = tv.batch("lateral_guaranteed_cost", ccfg, "train")
    K1 = np.asarray(ref["gain"])
    obj = tune.Objective(sd["weights"], sd["constraints"], margin=cfg["opt"]["margin"])
    ev = tune.evaluate(tv.controller(sd, K1), train, obj, q4.LATERAL_LOOP_OUTPUTS)
    assert not bool(np.any(ev.diverged)) and float(np.max(ev.g)) <= 1e-12

    lc = q4.default_config(False)
    d = gc.lateral_data(*q4._linear(lc, 100 / 3.6))
    T_act, dt = lc["vehicle"]["T_act"], sd["sim"]["dt"]

    def loop(ne):
        A = np.zeros((3, 3))
        A[:2, :2], A[:2, 2:], A[2, 2] = d["A"] + ne * d["Aa"], d["B"] + ne * d["Bu"], -1 / T_act
        B = np.array([[0.0], [0.0], [1 / T_act]])
        return A, B

    test = tv.batch("lateral_guaranteed_cost", ccfg, "test")
    prm = {k: np.asarray(v) for k, v in test.params.items()}
    rms = []
    for i in range(test.n):
        A, B = loop(prm["ne"][i])
        Bw = np.c_[np.r_[A[:2, 2], 0.0], np.zeros(3)]
        E = sla.expm(np.block([[A, B, Bw], [np.zeros((3, 6))]]) * dt)
        Phi, Gu, Gw = E[:3, :3], E[:3, 3], E[:3, 4:]
        w = np.asarray(test.w)[i]
        D = int(np.round(prm["input_delay"][i] / dt))
        x, cmd, e = np.zeros(3), [], []
        for k in range(test.n_steps):
            cmd.append(float(K1[0] @ x[:2]))
            u = cmd[k - D] if k >= D else 0.0
            e.append(x[1] - w[k, 1])
            x = Phi @ x + Gu * u + Gw @ w[k]
        rms.append(np.sqrt(np.mean(np.square(e))))
    held = next(s for s in case["scenarios"] if s["name"] == "heldout_test_batch")
    m = held["metrics"][ref["name"]]
    assert m["rms_yaw_rate_error_mean"] == pytest.approx(np.mean(rms), rel=1e-6)
    _check_envelope_and_families(tv, case, cfg, per={ref["name"]: {
        "rms_yaw_rate_error": np.asarray(rms)}})

    K0 = np.hstack([np.asarray(lmi["gain"]), [[0.0]]])
    dm = lmi["verified"]["delay_margin_per_corner"]["+1"]
    A, B = loop(1.0)
    fine = 1e-4  # s: the sampled loop approaches the continuous one
    assert an.sampled_delay_spectral_radius(A, B, K0, fine, int(0.9 * dm / fine)) < 1
    assert an.sampled_delay_spectral_radius(A, B, K0, fine, int(1.1 * dm / fine)) > 1


# --------------------------------------------------------------------------------------
# tune_vs_lmi: declared envelope, no refined gain worse than its LMI start, per-family stats


def _check_envelope_and_families(tv, case, cfg, per=None):
    """Every reported scenario is flagged; an in-envelope deterministic one has its worst
    case (the same disturbance at the envelope's largest height on the same plant) in the
    training batch; the refined design keeps every bound its LMI design keeps there; the
    per-family rows equal statistics recomputed here, grouped by the sampled scenario index
    and band, from ``per`` (design -> per-sample arrays of an independent re-simulation) or
    else from a re-simulation of the test batch with tune.simulate_batch."""
    seed = case["experiment"]
    sd = tv.SEEDS[seed]
    env = case["envelope"]
    wcs = {w["name"]: w for w in case["training"]["worst_case"]}
    assert set(wcs) == {w["name"] for w in env["worst_case_training"]}
    lmi, ref = case["designs"][1]["name"], case["designs"][2]["name"]
    for sc in case["scenarios"]:
        assert isinstance(sc["in_envelope"], bool) and sc["envelope_reason"]
        assert env["scenarios"][sc["name"]]["in_envelope"] == sc["in_envelope"]
        if not sc["in_envelope"] or sc["statistical"]:
            continue
        assert sc["worst_case_in_training"], sc["name"]
        d = sc["disturbance"]
        for nm in sc["worst_case_in_training"]:
            w = wcs[nm]
            amp = {"bump": "height", "sine": "amplitude",
                   "single_lane_change": "sw_deg"}[w["disturbance"]["kind"]]
            mine = d.get(amp, d.get("steering_wheel_deg"))
            assert w["disturbance"][amp] >= mine - 1e-12  # the highest: bounds the scenario
            ranges = env["plant"]
            assert all(ranges[k][0] <= v <= ranges[k][1] for k, v in w["params"].items()
                       if k in ranges)
            # limits: the bound where the LMI meets it, else not worse than the LMI
            for c, r in w["lmi_ratios"].items():
                assert w["training_limits"][c] == pytest.approx(max(r, 1.0) if r > 1 else 1.0)
        m0, m1 = sc["metrics"][lmi], sc["metrics"][ref]
        for k, v0 in m0.items():
            if k.startswith("peak_") and k.endswith("_ratio") and v0 is not None and v0 <= 1:
                assert m1[k] is not None and m1[k] <= 1.0, (seed, sc["name"], k, m1[k])

    fam = case["by_family"]
    ccfg = tv.case_config(sd, cfg)
    test = tv.batch(seed, ccfg, "test")
    prm = {k: np.asarray(v) for k, v in test.params.items()}
    gains = {d["name"]: (np.zeros_like(np.asarray(case["designs"][1]["gain"]))
                         if d["gain"] is None else np.asarray(d["gain"]))
             for d in case["designs"]}
    if per is None:
        per = {nm: {k: np.asarray(v) for k, v in metrics.summary(tune.simulate_batch(
            tv.controller(sd, K), test)).items()} for nm, K in gains.items()}
    o = fam["metric"]
    var = fam["band_variable"]
    seen = 0
    for row in fam["rows"]:
        labels = ([f"iso_{c}" for c, _ in sd["roads"]] if "roads" in sd else [])
        labels = (["bump"] + labels) if "bump" in sd else [row["family"]]
        idx = prm["scenario"] == labels.index(row["family"]) if "scenario" in prm else \
            np.ones(test.n, bool)
        if row["band"] is not None:
            lo, hi = row["band"]
            x = prm[var]
            idx = idx & (x >= lo) & ((x < hi) | np.isclose(hi, max(r["band"][1] for r in
                                                                   fam["rows"] if r["family"] ==
                                                                   row["family"] and r["band"])))
        else:
            seen += int(idx.sum())
        assert row["n"] == int(idx.sum())
        for nm, p in per.items():
            st = row["designs"][nm]
            div = np.asarray(p.get("diverged", np.zeros(test.n, bool)))[idx]
            x = np.asarray(p[o])[idx][~div]
            assert st[f"{o}_mean"] == pytest.approx(x.mean(), rel=1e-6)
            assert st[f"{o}_max"] == pytest.approx(x.max(), rel=1e-6)
            assert st[f"{o}_p95"] == pytest.approx(np.percentile(x, 95), rel=1e-6)
            if all(f"peak_{c}_ratio" in p for c in sd["constraints"]):
                viol = np.any(np.stack([np.asarray(p[f"peak_{c}_ratio"])[idx] > 1
                                        for c in sd["constraints"]]), axis=0) | div
                assert st["fraction_violating_any"] == pytest.approx(viol.mean(), abs=1e-12)
        assert row["reduction_vs_lmi"] == pytest.approx(
            1 - row["designs"][ref][f"{o}_mean"] / row["designs"][lmi][f"{o}_mean"])
    assert seen == test.n  # the whole-family rows partition the batch


def _numpy_bump_ratios(plant, K, w, dt):
    """Peak ratio of every bounded output on one road (continuous plant, scipy expm ZOH,
    ``u_k = K x_k``, numpy loop)."""
    import scipy.linalg as sla

    A, Bu, Bw = (np.asarray(x, float) for x in (plant.A, plant.B_u, plant.B_w))
    C, Du, Dw = (np.asarray(x, float) for x in (plant.C_z, plant.D_zu, plant.D_zw))
    n, m, q = A.shape[0], Bu.shape[1], Bw.shape[1]
    M = np.zeros((n + m + q, n + m + q))
    M[:n, :n], M[:n, n:n + m], M[:n, n + m:] = A, Bu, Bw
    E = sla.expm(M * dt)
    Phi, Gu, Gw = E[:n, :n], E[:n, n:n + m], E[:n, n + m:]
    x, peak = np.zeros(n), np.zeros(C.shape[0])
    for k in range(w.shape[0]):
        u = K @ x
        peak = np.maximum(peak, np.abs(C @ x + Du @ u + Dw @ w[k]))
        x = Phi @ x + Gu @ u + Gw @ w[k]
    b = np.asarray(plant.bounds, float)
    return {o: peak[i] / b[i] for i, o in enumerate(plant.output_names) if np.isfinite(b[i])}


def test_fallback_backtracks_to_the_largest_step_that_keeps_the_lmi_bounds():
    """Seed 002: a gain that breaks a bound the LMI gain keeps on the paper's bump (2 K_lmi:
    the actuator force) is backtracked along the segment from the LMI gain; the returned
    gain keeps, in a NumPy re-simulation of the bump, every bound the LMI gain keeps, one
    bisection step further does not, and it stays feasible on the training batch with its
    worst cases."""
    from jaxsusp.experiments import common, tune_vs_lmi as tv

    seed = "iwm_reliable_fuzzy"
    sd = tv.SEEDS[seed]
    cfg, _ = common.apply_overrides(tv.default_config(True), {
        "seeds": "002", "train.n": 4, "train.horizon": 0.6})
    design, _ = tv.lmi_design(seed, tv.lmi_settings(cfg))
    K0 = np.asarray(design.gain, float)
    names = presets.build(sd["preset"]).output_names
    base = tune.Objective(sd["weights"], sd["constraints"])
    ev = jax.jit(lambda K, b: tune.evaluate(ctl.StateFeedback(K), b, base, names))
    train_for, wcs, _, _ = tv.training_batches(seed, cfg, tv.batch(seed, cfg, "train"), K0,
                                               names, ev)
    assert wcs[0]["params"] == tv.nominal_params(sd) and wcs[0]["disturbance"]["height"] == 0.1
    train = train_for(0.1)

    def g_max(K):  # worst training margin: <= 0 feasible (margin 0.1)
        e = ev(jnp.asarray(K), train)
        return np.inf if bool(np.any(e.diverged)) else float(np.max(e.ratios)) - 0.9

    assert g_max(K0) <= 0  # the warm start is feasible
    plant = presets.build(sd["preset"])
    bp = roads.PAPER_BUMPS[seed]
    _, w = roads.bump(roads.time_grid(DT, 3.0), bp.height, bp.length, bp.speed, start=0.5)
    w = np.asarray(w)[:, None]
    r0 = _numpy_bump_ratios(plant, K0, w, DT)
    kept = [o for o, v in r0.items() if v <= 1]

    def keeps(K):
        r = _numpy_bump_ratios(plant, K, w, DT)
        return all(r[o] <= 1 for o in kept)

    K1 = 2.0 * K0
    assert not keeps(K1)
    m0, _, _ = tv.nominal_scenario(seed, ctl.StateFeedback(jnp.asarray(K0)), cfg)
    K, info = tv.fallback(seed, cfg, sd, K0, K1, train, 0.1, names, tv.policy(sd, K0), m0,
                           ev)
    s = info["step"]
    assert info["applied"] and 0 <= s < 1 and "force" in info["breaks_before"]
    np.testing.assert_allclose(K, K0 + s * (K1 - K0), rtol=1e-12)
    assert keeps(K) and g_max(K) <= 1e-12
    Kh = K0 + (s + 2.0 ** -10) * (K1 - K0)  # the bisection's first failing step
    assert not keeps(Kh) or g_max(Kh) > 1e-12
