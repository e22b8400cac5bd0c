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
    _, r = result
    for k in ("experiment", "paper", "quick", "seed", "versions", "plant", "designs",
              "scenarios", "reported", "figures"):
        assert k in r
    assert r["experiment"] == exp.NAME
    for d in r["designs"]:
        assert {"name", "structure", "gain", "rule_gains", "certified", "verified", "solver"} <= set(d)
        if d["structure"] == "output_feedback":
            assert d["measured"] == [0, 1, 3] and np.shape(d["gain"]) == (1, 3)
    for s in r["scenarios"]:
        for k in ("disturbance", "dt", "horizon", "plant_params", "delay", "metrics"):
            assert k in s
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
