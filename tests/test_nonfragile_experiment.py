"""experiments.quarter_it2_nonfragile in a reduced quick config: schema of results.json and
metrics re-computed independently (NumPy/SciPy ZOH re-simulation, lifted-delay eigenvalues)."""
import json

import numpy as np
import pytest
import scipy.linalg as sl

from experiments import common
from experiments import quarter_it2_nonfragile as exp
from jaxsusp import presets


@pytest.fixture(scope="module")
def result(tmp_path_factory):
    cfg = exp.default_config(quick=True)
    cfg["mc"] = {"n_delay": 4, "n_plants": 4}
    cfg["delay"]["betas"] = [0.8]
    out = tmp_path_factory.mktemp("r001")
    res = exp.run(cfg, out)
    common.write_json_atomic(out / "results.json", res)
    return cfg, json.loads((out / "results.json").read_text())


def test_schema(result):
    cfg, r = result
    for k in ("experiment", "paper", "quick", "seed", "versions", "plant", "designs",
              "scenarios", "reported", "figures"):
        assert k in r
    assert r["experiment"] == exp.NAME
    for d in r["designs"]:
        assert {"name", "structure", "gain", "rule_gains", "certified", "verified", "solver"} <= set(d)
        if d["structure"] == "output_feedback":
            assert d["measured"] == ["defl", "body_vel", "wheel_vel"]
            assert d["measured_rows"] == [0, 1, 3] and np.shape(d["gain"]) == (1, 3)
    for s in r["scenarios"]:
        for k in ("disturbance", "dt", "horizon", "plant_params", "delay", "metrics"):
            assert k in s
        if s["delay"]["kind"] == "fixed":  # the deterministic worst case phi_u
            assert s["delay"]["seconds"] == cfg["delay"]["phi_u"]
            continue
        assert s["delay"]["kind"] == "bernoulli_two_interval"
        assert {"beta", "phi_l", "phi_u"} <= set(s["delay"])
    assert r["reported"]["passive"]["rms_body_acc"] == 0.7616


def test_passive_bump_rms_matches_numpy_resimulation(result):
    cfg, r = result
    sc = r["scenarios"][0]
    p = presets.build(exp.PRESET)
    A, Bw, C = (np.asarray(getattr(p, k), float) for k in ("A", "B_w", "C_z"))
    dt, T = sc["dt"], int(round(sc["horizon"] / sc["dt"]))
    bp = sc["disturbance"]
    t = np.arange(T) * dt
    tau = t - bp["start"]
    on = (tau >= 0) & (tau <= bp["length"] / bp["speed"])
    om = 2 * np.pi * bp["speed"] / bp["length"]
    w = np.where(on, bp["height"] / 2 * om * np.sin(om * tau), 0.0)
    M = sl.expm(np.block([[A, Bw], [np.zeros((1, 5))]]) * dt)
    x, acc = np.zeros(4), []
    for k in range(T):
        acc.append(C[0] @ x)
        x = M[:4, :4] @ x + M[:4, 4] * w[k]
    rms = np.sqrt(np.mean(np.square(acc)))
    assert sc["metrics"]["passive"]["rms_body_acc"] == pytest.approx(rms, rel=1e-6)


def test_paper_output_gain_unstable_with_35ms_delay(result):
    """The finding of spec/001: u = K y with the printed K is stable without delay and not
    stable with a 35 ms delay (lifted-delay eigenvalues recomputed here)."""
    cfg, r = result
    d = {x["name"]: x for x in r["designs"]}["paper_K"]
    p = presets.build(exp.PRESET)
    A, B = np.asarray(p.A, float), np.asarray(p.B_u, float)
    K = np.asarray(d["gain"]) @ np.eye(4)[[0, 1, 3]]
    assert np.max(np.linalg.eigvals(A + B @ K).real) < 0
    dt, D = cfg["sim"]["dt"], 35
    M = sl.expm(np.block([[A, B], [np.zeros((1, 5))]]) * dt)
    n = 4
    G = np.zeros((n * (D + 1), n * (D + 1)))
    G[:n, :n] = M[:4, :4]
    G[:n, -n:] = M[:4, 4:] @ K
    G[n:, :-n] = np.eye(n * D)
    rho = np.max(np.abs(np.linalg.eigvals(G)))
    assert rho > 1
    assert d["verified"]["spectral_radius_fixed_phi_l"] == pytest.approx(rho, rel=1e-9)
    assert r["findings"]["paper_K_unstable_35ms"] is True


# --- our design: loaded from the cache that the full-mode solve wrote, re-verified on load


def test_our_design_cache_reverifies_and_tampering_is_caught(result):
    """Every LMI block of the stored Theorem-2 point is rebuilt with the solver's builder and
    is strictly negative definite; a perturbed point (gamma halved) or gain must fail."""
    import copy

    from synthesis import nonfragile as nf
    from synthesis.lmi import SynthesisError

    cfg, r = result
    ours = exp.load_design_cache(cfg)
    assert "ours_sf" in ours
    d = ours["ours_sf"]
    assert d.certificate.max_lmi_eig < 0
    s = d.info["settings"]
    n_f = 1 if s["he"] == 0 else 2
    # 4 vertices x 4 delay corners x gain-factor vertices + 8 peak + 1 force + 5 positivity
    assert len(d.certificate.blocks) == 16 * n_f + 8 + 1 + 5
    for M in d.certificate.blocks.values():
        assert np.linalg.eigvalsh(0.5 * (M + M.T))[-1] < 0
    doc = json.loads(exp.DESIGN_CACHE.read_text())
    bad = copy.deepcopy(doc["designs"]["ours_sf"])
    bad["point"]["g"] = 0.5 * float(bad["point"]["g"])
    with pytest.raises(SynthesisError):
        nf.load_design(bad)
    bad = copy.deepcopy(doc["designs"]["ours_sf"])
    bad["gain"] = (1.01 * np.asarray(bad["gain"])).tolist()
    with pytest.raises(SynthesisError, match="gain"):
        nf.load_design(bad)
    entry = {x["name"]: x for x in r["designs"]}["ours_sf"]
    assert entry["design_source"] == "cache"
    assert r["findings"]["our_design"]["reverified_on_load"] is True
    np.testing.assert_allclose(entry["gain"], d.gain, rtol=1e-12)
    assert entry["certified"]["hinf_gamma"] == pytest.approx(float(d.certificate.point["g"]))


def _numpy_delayed_bump(A, B, Bw, Cz, Dzu, K, w, dt, D):
    """x_{k+1} = Phi x_k + Gam u_{k-D} + Gw w_k (exact ZOH by expm), u_k = K x_k; zero history."""
    n = A.shape[0]
    M = sl.expm(np.block([[A, B, Bw], [np.zeros((2, n + 2))]]) * dt)
    Phi, Gam, Gw = M[:n, :n], M[:n, n], M[:n, n + 1]
    x, hist, z = np.zeros(n), [0.0] * D, []
    for k in range(w.size):
        hist.append(float(K @ x))
        u = hist[-1 - D]
        z.append(Cz @ x + Dzu[:, 0] * u)
        x = Phi @ x + Gam * u + Gw * w[k]
    return np.asarray(z)


def test_our_bump_metrics_match_numpy_resimulation(result):
    """Fixed worst delay phi_u (95 steps): RMS body acceleration, peak ratios and the
    reduction vs passive recomputed with an expm-discretised NumPy loop."""
    cfg, r = result
    sc = {s["name"]: s for s in r["scenarios"]}["bump_fixed_delay_phi_u_case1"]
    K = np.asarray({x["name"]: x for x in r["designs"]}["ours_sf"]["gain"])[0]
    p = presets.build(exp.PRESET)
    A, B, Bw, Cz, Dzu, bnd = (np.asarray(getattr(p, k), float)
                              for k in ("A", "B_u", "B_w", "C_z", "D_zu", "bounds"))
    dt, T = sc["dt"], int(round(sc["horizon"] / sc["dt"]))
    bp = sc["disturbance"]
    t = np.arange(T) * dt
    tau = t - bp["start"]
    on = (tau >= 0) & (tau <= bp["length"] / bp["speed"])
    om = 2 * np.pi * bp["speed"] / bp["length"]
    w = np.where(on, bp["height"] / 2 * om * np.sin(om * tau), 0.0)
    D = int(round(sc["delay"]["seconds"] / dt))
    z = _numpy_delayed_bump(A, B, Bw, Cz, Dzu, K, w, dt, D)
    names = list(p.output_names)
    m = sc["metrics"]["ours_sf"]
    rms = np.sqrt(np.mean(z[:, names.index("body_acc")] ** 2))
    assert m["rms_body_acc"] == pytest.approx(rms, rel=1e-6)
    for key, out in (("peak_defl_ratio", "defl"), ("peak_tyre_load_ratio", "tyre_load"),
                     ("peak_force_ratio", "force")):
        i = names.index(out)
        assert m[key] == pytest.approx(np.max(np.abs(z[:, i])) / bnd[i], rel=1e-6)
    rp = sc["metrics"]["passive"]["rms_body_acc"]
    assert m["reduction_vs_passive"] == pytest.approx(1 - rms / rp, rel=1e-6)
