"""Seed 001: IT-2 fuzzy quarter car, non-fragile feedback, Bernoulli two-interval network delay.

What runs (quick mode: small batches; full: >= 1000 delay realisations):
- the paper's printed gains (output feedback K on y = [x1, x2, x4], comparison K1, K2) and our
  certified designs (:mod:`synthesis.nonfragile`, one common gain, HE = 0.4 so that one
  certificate covers all four Table-4 cases f in [0.6, 1.4]): Theorem 2 state feedback and
  Algorithm 1's output feedback. Full mode solves them (~10 min each on 2 cores) and writes
  ``seed001_designs.json`` to the output folder; quick mode loads ``DESIGN_CACHE`` and re-verifies
  every LMI block at the stored point (fails loudly otherwise);
- stability: continuous closed loop without delay, deterministic delays phi_l and phi_u
  (spectral radius of the lifted sampled loop), mean-square spectral radius under the
  Bernoulli delay process for beta in {0.5, 0.8, 0.95} (exact second-moment recursion);
- bump (eq. 35) RMS body acceleration, Table 5/6 side by side, Monte Carlo over delay draws
  and over sampled (ms, mu) with peaks of |z2| and |u| (no saturation, so a violation shows).

Not done here (see docs/reproduction.md, seed 001): frequency responses (Figs 4-6), fuzzy (rule-wise)
designs of the quarter car (128 blocks of 47x47), the test-rig preset.
"""
from __future__ import annotations

import os
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

from experiments import common
from jaxsusp import controllers, delays, metrics, presets, roads
from jaxsusp.simulate import simulate
from synthesis import nonfragile as nf

NAME = "quarter_it2_nonfragile"
DESIGN_CACHE = Path(__file__).resolve().parent / "data" / "seed001_designs.json"
CACHE_FORMAT = "quarter_it2_nonfragile.design_cache/1"
PAPER = "Non-fragile IT-2 fuzzy output feedback with network delay, seeds/001_0486c35b4b89ece0.txt"
PRESET = "quarter_it2_nonfragile"
ROWS = list(nf.Y_ROWS)
# names of the quarter car's states (plants.quarter_car), for results.json's `measured`
STATE_NAMES = ("defl", "body_vel", "tyre_defl", "wheel_vel")
PAPER_GAINS = {  # spec/001 "Reported numbers" (Case 1)
    "paper_K": ("output_feedback", 1e4 * np.array([[-1.2089, -4.1497, -0.0079]])),
    "paper_K1": ("output_feedback", 2500 * np.array([[5.2122, -0.6415, -0.2503]])),
    "paper_K2": ("state_feedback", 1e4 * np.array([[1.7417, 0.5445, 0.0399, -0.0314]])),
}
TABLE_CASES = {1: 0.0, 2: 0.2, 3: -0.3, 4: 0.4}  # Table 4: Delta K = HE F K with F = +-1
REPORTED = {  # Tables 5 and 6, RMS body acceleration [m/s^2]
    "passive": {"rms_body_acc": 0.7616},
    "paper_K": {"case1": 0.1037, "case2": 0.1299, "case3": 0.1376, "case4": 0.1186},
    "paper_K1": {"case1": 0.3251, "case2": 0.3399, "case3": 0.3014, "case4": 0.3879},
    "paper_K2": {"case1": 0.4256},
    "paper_K3": {"case2": 0.3560, "case3": 0.3560, "case4": 0.3560},
}


def default_config(quick: bool) -> dict:
    return {
        "quick": quick,
        "seed": 0,
        "sim": {"dt": 1e-3, "horizon": 3.0, "bump_start": 0.5},
        "delay": {"beta": 0.8, "phi_l": 0.035, "phi_u": 0.095, "betas": [0.5, 0.8, 0.95]},
        "mc": {"n_delay": 16 if quick else 1000, "n_plants": 8 if quick else 500},
        # eps: the scalar of -P Z P <= eps^2 Z^-1 - 2 eps P; eps = 1 is infeasible for the
        # quarter car (wheel hop 11.7 Hz against phi_u = 95 ms), see docs/reproduction.md.
        # he = 0.4: one certificate for all four Table-4 cases (f in [0.6, 1.4]). rho = 1e-4
        # leaves (27)-(28) inactive: no energy bound can certify the bump (docs/reproduction.md).
        # gamma_bound: feasibility at gamma <= 100 (minimising gamma ends in NumericalError).
        "design": {"he": 0.4, "rho": 1e-4, "du_max": 50.0, "eps": 0.05, "tau": 0.095,
                   "gamma_bound": 100.0, "rel_margin": 1e-6, "solver_tol": 1e-6,
                   "output_feedback": True},
        # "cache" (default): load DESIGN_CACHE, written by a solve with these same settings
        # (checked), and re-verify every LMI block at the stored point; "solve": run Theorem 2
        # and Algorithm 1 here (about 10-20 minutes on 2 cores, which would put `run all` over
        # its hour), e.g. `jaxsusp run quarter_it2_nonfragile --set design_source=solve`.
        "design_source": "cache",
        "design_cache": str(DESIGN_CACHE),
        "ms_iters": 300 if quick else 3000,
    }


def n_units(cfg) -> int:
    return 4


def _full_gain(structure, K):
    K = np.asarray(K, float)
    return K if structure == "state_feedback" else K @ nf.measurement_matrix(4, ROWS)


def _controller(structure, K):
    K = jnp.asarray(K, float)
    return controllers.StateFeedback(K) if structure == "state_feedback" else \
        controllers.OutputFeedback(K, rows=tuple(ROWS))


def _fixed_delay_radius(A, B, K, dt, D):
    """Spectral radius of x_{k+1} = Phi x_k + Gam K x_{k-D} (lifted, exact eigenvalues)."""
    from synthesis import analysis
    Phi, Gam = analysis.zoh(A, B, dt)
    n = A.shape[0]
    if D == 0:
        return float(np.max(np.abs(np.linalg.eigvals(Phi + Gam @ K))))
    N = n * (D + 1)
    G = np.zeros((N, N))
    G[:n, :n] = Phi
    G[:n, -n:] = Gam @ K
    G[n:, :-n] = np.eye(n * D)
    return float(np.max(np.abs(np.linalg.eigvals(G))))


def _stability(A, B, Kf, cfg, with_ms=True) -> dict:
    """Eigen/spectral-radius stability numbers of u = K x(t - phi) (nominal plant)."""
    dt = cfg["sim"]["dt"]
    d = cfg["delay"]
    out = {"max_re_eig_no_delay": float(np.max(np.linalg.eigvals(A + B @ Kf).real))}
    D = int(round(d["phi_u"] / dt))
    for lab, sec in (("phi_l", d["phi_l"]), ("phi_u", d["phi_u"])):
        out[f"spectral_radius_fixed_{lab}"] = _fixed_delay_radius(A, B, Kf, dt, int(round(sec / dt)))
    # the exact (ARPACK) mean-square radius costs seconds per call: quick mode computes it
    # only for our designs and the printed K, at the configured beta
    for beta in (d["betas"] if not cfg["quick"] else [d["beta"]]) if with_ms else []:
        spec = nf.DelaySpec(beta, d["phi_l"], d["phi_u"])
        out[f"ms_radius_beta_{beta}"] = nf.ms_spectral_radius(
            A, B, Kf, dt, nf.delay_pmf(spec, dt), iters=int(cfg["ms_iters"]), tol=1e-7)
    return out


def _design_settings(cfg) -> dict:
    """The part of ``cfg`` that defines our LMIs (a cache must have been solved with it)."""
    d, g = cfg["delay"], cfg["design"]
    return {"beta": float(d["beta"]), "phi_l": float(d["phi_l"]), "phi_u": float(d["phi_u"]),
            "he": float(g["he"]), "rho": float(g["rho"]), "du_max": float(g["du_max"]),
            "eps": float(g["eps"]), "tau": float(g["tau"]),
            "gamma_bound": None if g.get("gamma_bound") is None else float(g["gamma_bound"]),
            "rel_margin": float(g.get("rel_margin", 1e-7)),
            "solver_tol": float(g.get("solver_tol", 1e-7)),
            "output_feedback": bool(g.get("output_feedback", False))}


def synthesize_designs(cfg) -> dict:
    """Our designs (name -> :class:`synthesis.lmi.Design`, verified certificates): Theorem 2
    with one common gain over the four (ms, mu) vertices, and, if
    ``cfg["design"]["output_feedback"]``, Algorithm 1's Theorem 3 on y = [x1, x2, x4]."""
    s = _design_settings(cfg)
    rules = nf.vertex_plants()
    delay = nf.DelaySpec(s["beta"], s["phi_l"], s["phi_u"])
    kw = dict(delay=delay, he=s["he"], rho=s["rho"], du_max=s["du_max"], fuzzy=False,
              tau=s["tau"], eps=s["eps"], gamma_bound=s["gamma_bound"],
              rel_margin=s["rel_margin"],
              solver_options={k: s["solver_tol"] for k in ("tol_feas", "tol_gap_abs",
                                                           "tol_gap_rel")})
    sf = nf._solve(rules, structure="state", name="ours_sf", **kw)
    out = {"ours_sf": sf.design}
    if s["output_feedback"]:
        C = nf.measurement_matrix(4, ROWS)
        import scipy.linalg as sl
        Sn = sl.null_space(C)
        P = sf.P_scaled
        L = np.linalg.pinv(Sn) @ P @ C.T @ np.linalg.inv(C @ P @ C.T)
        out["ours_of"] = nf._solve(rules, structure="output", name="ours_of", L=L, **kw).design
    return out


def write_design_cache(designs: dict, cfg, path=DESIGN_CACHE) -> Path:
    """Store every decision variable of ``designs`` (see :func:`nf.design_record`)."""
    rules = nf.vertex_plants()
    doc = {"format": CACHE_FORMAT, "settings": _design_settings(cfg),
           "designs": {k: nf.design_record(v, rules) for k, v in designs.items()}}
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    common.write_json_atomic(path, doc)
    return path


def load_design_cache(cfg, path=None) -> dict:
    """Designs from the cache, each re-verified (all LMI blocks at the stored point strictly
    negative definite, gain = V P^-1). Raises if the file is missing, was solved for other
    settings, or does not verify."""
    import json

    path = Path(path or cfg.get("design_cache") or DESIGN_CACHE)
    if not path.is_file():
        raise FileNotFoundError(f"design cache {path} not found: run the experiment in full "
                                f"mode (design_source='solve') to write it")
    doc = json.loads(path.read_text())
    if doc.get("format") != CACHE_FORMAT:
        raise ValueError(f"{path}: format must be {CACHE_FORMAT!r}, got {doc.get('format')!r}")
    want = _design_settings(cfg)
    if doc["settings"] != want:
        raise ValueError(f"{path} was solved for {doc['settings']}, config asks {want}")
    return {k: nf.load_design(rec) for k, rec in doc["designs"].items()}


def _our_designs(cfg) -> tuple[dict, dict]:
    src = cfg.get("design_source", "solve")
    if src == "none":
        return {}, {"source": "none"}
    if src == "cache":
        ds = load_design_cache(cfg)
        return ds, {"source": "cache", "path": str(Path(cfg["design_cache"]).name),
                    "reverified_on_load": True,
                    "max_lmi_eig": {k: d.certificate.max_lmi_eig for k, d in ds.items()}}
    if src == "solve":
        ds = synthesize_designs(cfg)
        return ds, {"source": "solved in this run", "reverified_on_load": False,
                    "max_lmi_eig": {k: d.certificate.max_lmi_eig for k, d in ds.items()}}
    raise ValueError(f"design_source must be 'solve', 'cache' or 'none', got {src!r}")


def _bump(cfg):
    dt, hor = cfg["sim"]["dt"], cfg["sim"]["horizon"]
    bp = roads.PAPER_BUMPS[NAME]._asdict()
    t = roads.time_grid(dt, hor)
    _, w = roads.bump(t, bp["height"], bp["length"], bp["speed"], start=cfg["sim"]["bump_start"])
    desc = {"kind": "bump", **bp, "start": cfg["sim"]["bump_start"],
            "profile": "(h/2)(1-cos(2 pi v (t-start)/l))"}
    return t, np.asarray(w)[:, None], desc


def _mc_metrics(plant, ctrl, w, cfg, key, beta, batch):
    d = cfg["delay"]
    proc = delays.BernoulliTwoInterval(beta, d["phi_l"], d["phi_u"])
    res = simulate(plant, ctrl, jnp.asarray(np.broadcast_to(w, batch + w.shape)),
                   dt=cfg["sim"]["dt"], input_delay=proc, key=key)
    m = metrics.summary(res)
    div = np.asarray(m["diverged"])
    out = {"n_realisations": int(div.size), "n_diverged": int(div.sum())}
    for k in ("rms_body_acc", "peak_defl_ratio", "peak_tyre_load_ratio", "peak_force_ratio"):
        a = np.asarray(m[k])
        ok = a[~div]
        out[k if k.startswith("rms") else k] = float(np.mean(ok)) if k.startswith("rms") and \
            ok.size and not div.any() else (float(np.max(ok)) if ok.size and not div.any()
                                            else float("inf"))
        if k.startswith("peak"):
            out[k] = float(np.max(a)) if not div.any() else float("inf")
    out["rms_body_acc_max"] = float(np.max(np.asarray(m["rms_body_acc"])))
    return out


def _our_findings(res, ours, provenance, w, cfg) -> dict:
    """Targets of issue 6 for our designs: bump reduction per case, constraint peaks over every
    sampled plant and delay draw, mean-square radii, certified gamma and road energy."""
    if not ours:
        return {"source": provenance["source"]}
    bump_energy = float(np.sum(np.square(w)) * cfg["sim"]["dt"])  # int w^2 dt [m^2/s]
    out = {**provenance, "bump_road_energy": bump_energy}
    for name, dsn in ours.items():
        entry = next(d for d in res["designs"] if d["name"] == name)
        cases, peaks = {}, []
        for sc in res["scenarios"]:
            m = sc["metrics"].get(name)
            if m is None:
                continue
            if sc["name"].startswith("bump_case"):
                cases[sc["name"]] = m["reduction_vs_passive"]
            peaks.append(m)
        worst = {k: max(float(m[k]) for m in peaks)
                 for k in ("peak_defl_ratio", "peak_tyre_load_ratio", "peak_force_ratio")}
        out[name] = {
            "reduction_vs_passive": cases,
            "target_80pct_met": bool(all(r is not None and r >= 0.8 for r in cases.values())),
            "worst_peaks_all_scenarios": worst,
            "constraints_met_all_draws": bool(max(worst.values()) <= 1.0),
            "n_diverged": int(sum(m.get("n_diverged", bool(m.get("diverged", False)))
                                  for m in peaks)),
            "ms_radius": {k: v for k, v in entry["verified"].items() if k.startswith("ms_radius")},
            "certified_gamma": float(dsn.certified["hinf_gamma"]),
            "certified_road_energy": float(dsn.certified["road_energy"]),
            "certificate_covers_bump_constraints": bool(
                dsn.certified["road_energy"] >= bump_energy),
        }
    return out


def run(cfg: dict, out_dir, *, progress=None) -> dict:
    key = jax.random.PRNGKey(int(cfg.get("seed", 0)))
    p0 = dict(presets.PRESETS[PRESET].params)
    plant0 = presets.build(PRESET)
    A, B = np.asarray(plant0.A), np.asarray(plant0.B_u)
    t, w, desc = _bump(cfg)
    res = common.results_skeleton(NAME, PAPER, quick=cfg["quick"], seed=cfg.get("seed", 0))
    res["plant"] = {"model": "quarter_car", "params": p0,
                    "ranges": {k: list(v) for k, v in presets.RANGES[PRESET].items()}}
    ours, provenance = _our_designs(cfg)
    if cfg.get("design_source") == "solve" and ours:
        write_design_cache(ours, cfg, Path(out_dir) / "seed001_designs.json")
    designs = {k: v for k, v in PAPER_GAINS.items()}
    for k, dsn in ours.items():
        designs[k] = (dsn.structure, dsn.gain)
    if progress:
        progress(1)
    # --- stability table and design entries
    for name, (structure, K) in designs.items():
        Kf = _full_gain(structure, K)
        entry = {"name": name, "structure": structure, "gain": np.asarray(K).tolist(),
                 "rule_gains": None, "measured": ([STATE_NAMES[i] for i in ROWS] if structure == "output_feedback" else None),
                 "measured_rows": ROWS if structure == "output_feedback" else None,
                 "certified": {},
                 "verified": _stability(A, B, Kf, cfg, with_ms=not cfg["quick"] or name in ours
                                        or name == "paper_K"), "solver": None,
                 "source": "paper (printed)" if name.startswith("paper") else "ours"}
        if name in ours:
            dd = ours[name].to_dict()
            entry.update({"certified": dd["certified"], "solver": dd["solver"],
                          "design_source": provenance["source"]})
            entry["verified"]["max_lmi_eig"] = ours[name].certificate.max_lmi_eig
            entry["verified"]["lmi_blocks"] = len(ours[name].certificate.blocks)
        res["designs"].append(entry)
    if progress:
        progress(1)
    # --- bump: nominal plant, Monte Carlo over delay draws, Table-4 factors
    d = cfg["delay"]
    nd, npl = int(cfg["mc"]["n_delay"]), int(cfg["mc"]["n_plants"])
    delay_desc = {"kind": "bernoulli_two_interval", "seconds": [0.0, d["phi_u"]],
                  "beta": d["beta"], "phi_l": d["phi_l"], "phi_u": d["phi_u"], "update_every_steps": 1, "rounding": "nearest step",
                  "reads": "u_cmd(t - phi), u_cmd = K x (equivalently K x(t - phi))"}
    passive = simulate(plant0, controllers.Passive(1), jnp.asarray(w), dt=cfg["sim"]["dt"])
    pm = common.metrics_to_floats(metrics.summary(passive))
    scen = []
    for case, he in TABLE_CASES.items():
        mets = {"passive": pm}
        for name, (structure, K) in designs.items():
            Kc = (1.0 + he) * np.asarray(K)
            key, sub = jax.random.split(key)
            mets[name] = _mc_metrics(plant0, _controller(structure, Kc), w, cfg, sub, d["beta"],
                                     (nd,))
            r = mets[name]["rms_body_acc"]
            mets[name]["reduction_vs_passive"] = (1 - r / pm["rms_body_acc"]
                                                  if np.isfinite(r) else None)
        scen.append({"name": f"bump_case{case}", "disturbance": desc, "dt": cfg["sim"]["dt"],
                     "horizon": cfg["sim"]["horizon"], "plant_params": p0, "delay": delay_desc,
                     "gain_factor": 1.0 + he, "u_max": None, "actuator_effectiveness": 1.0,
                     "metrics": mets})
    # --- deterministic worst delay phi_u (spec item (b)), our designs, Case 1
    if ours:
        mets = {"passive": pm}
        for name in ours:
            structure, K = designs[name]
            r = simulate(plant0, _controller(structure, K), jnp.asarray(w), dt=cfg["sim"]["dt"],
                         input_delay=float(d["phi_u"]))
            mets[name] = common.metrics_to_floats(metrics.summary(r))
            mets[name]["reduction_vs_passive"] = 1 - mets[name]["rms_body_acc"] / pm["rms_body_acc"]
        scen.append({"name": "bump_fixed_delay_phi_u_case1", "disturbance": desc,
                     "dt": cfg["sim"]["dt"], "horizon": cfg["sim"]["horizon"], "plant_params": p0,
                     "delay": {"kind": "fixed", "seconds": float(d["phi_u"])},
                     "gain_factor": 1.0, "u_max": None, "actuator_effectiveness": 1.0,
                     "metrics": mets})
    if progress:
        progress(1)
    # --- sampled (ms, mu), one delay draw each, Case 1 gains, and beta sensitivity
    rng = np.random.default_rng(int(cfg.get("seed", 0)))
    ms = rng.uniform(*presets.RANGES[PRESET]["ms"], npl)
    mu = rng.uniform(*presets.RANGES[PRESET]["mu"], npl)
    plants = presets.build(PRESET, ms=ms, mu=mu)
    for beta in d["betas"]:
        mets = {}
        for name, (structure, K) in designs.items():
            key, sub = jax.random.split(key)
            mets[name] = _mc_metrics(plants, _controller(structure, K), w, cfg, sub, beta, ())
        scen.append({"name": f"bump_sampled_plants_beta_{beta}", "disturbance": desc,
                     "dt": cfg["sim"]["dt"], "horizon": cfg["sim"]["horizon"],
                     "plant_params": {**p0, "ms": {"uniform": list(presets.RANGES[PRESET]["ms"]),
                                                   "n": npl},
                                      "mu": {"uniform": list(presets.RANGES[PRESET]["mu"]),
                                             "n": npl}, "rng_seed": int(cfg.get("seed", 0))},
                     "delay": {**delay_desc, "beta": beta}, "u_max": None,
                     "actuator_effectiveness": 1.0, "metrics": mets})
    res["scenarios"] = scen
    res["reported"] = REPORTED
    res["findings"] = {
        "paper_K_unstable_35ms": res["designs"][0]["verified"]["spectral_radius_fixed_phi_l"] > 1,
        "horizon_and_mass_of_rms": f"{cfg['sim']['horizon']} s from t = 0 (bump at "
                                   f"{cfg['sim']['bump_start']} s), nominal ms = {p0['ms']} kg, "
                                   f"mu = {p0['mu']} kg; RMS averaged over delay draws",
    }
    res["findings"]["our_design"] = _our_findings(res, ours, provenance, w, cfg)
    if progress:
        progress(1)
    # --- figure: bump response, one delay draw, Case 1
    import matplotlib
    matplotlib.use(os.environ.get("MPLBACKEND", "Agg"))
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(2, 1, figsize=(7, 5), sharex=True)
    proc = delays.BernoulliTwoInterval(d["beta"], d["phi_l"], d["phi_u"])
    show = {"passive": ("state_feedback", np.zeros((1, 4)))}
    show.update({k: v for k, v in designs.items() if k in ("paper_K1", "ours_of", "ours_sf")})  # stable ones; K, K2 diverge
    for i, (name, (structure, K)) in enumerate(show.items()):
        r = simulate(plant0, _controller(structure, K), jnp.asarray(w), dt=cfg["sim"]["dt"],
                     input_delay=proc, key=jax.random.PRNGKey(7), save_every=1)
        z = np.asarray(r.z)
        ax[0].plot(np.asarray(r.t), z[:, 0], label=name, color=f"C{i}")
        ax[1].plot(np.asarray(r.t), z[:, 3], label=name, color=f"C{i}")
    ax[0].set_ylabel("body acceleration [m/s$^2$]")
    ax[1].set_ylabel("actuator force [N]")
    ax[1].set_xlabel("time [s]")
    ax[0].legend()
    ax[0].set_title("bump (eq. 35), Bernoulli delay draw, beta = 0.8")
    out_dir = Path(out_dir)
    res["figures"].append(common.save_figure(fig, out_dir / "bump_response.png"))
    plt.close(fig)
    return res


def summary_rows(res: dict) -> list[dict]:
    rows = []
    for sc in res["scenarios"]:
        if not sc["name"].startswith("bump_case"):
            continue
        for name, m in sc["metrics"].items():
            rows.append({"experiment": NAME, "case": sc["name"], "design": name,
                         "metric": "rms_body_acc", "value": m["rms_body_acc"],
                         "constraints_ok": bool(max(m.get("peak_defl_ratio", 0),
                                                    m.get("peak_tyre_load_ratio", 0),
                                                    m.get("peak_force_ratio", 0)) <= 1)})
    return rows
