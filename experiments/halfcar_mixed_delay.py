"""Seed 000: robust mixed H2/H-inf state feedback for the half car with input delay.

Liu, Pang & Yao, Processes 8(3) 359 (2020); spec ``spec/000_halfcar_mixed_delay.md``.

What runs (``default_config``; ``--set plant.kr=16000`` gives variant P2):

1. Designs by Theorem 1 (:mod:`synthesis.delay_mixed`): the paper's point (tau_bar = 20 ms,
   gamma = 28.2843, gamma2 = 26.4537) by CCL and by the eta-relaxation; the smallest gamma
   at tau_bar = 20 ms (Step 5: decrease gamma while feasible, then bisect), by both methods
   in full mode; the largest tau_bar with a design at a binding gamma.
2. Independent verification of every design (delayed-loop H-inf norm by frequency sweep at
   tau in [0, tau_bar] for ms in {454.5, 500, 555.6} kg, delay margins, energy-to-peak,
   the gen.-H2 bound on the bump by simulation).
3. Fig. 2: |z_c''| and |phi''| frequency responses for the three masses, ISO 2631 bands.
4. Figs. 3-4: bump responses at tau = 0, 20, 120 ms.
5. Figs. 5-8: class-B random road at 45 km/h: RMS ratios J_i(tau)/J_i^o of the six outputs
   over a dense tau grid times sampled masses, one batched simulation; the tau where the
   ratios cross 1 and where samples diverge.
"""
from __future__ import annotations

import time
import warnings

import jax
import jax.numpy as jnp
import numpy as np

from experiments import common
from jaxsusp import controllers, metrics, plants, presets, roads
from jaxsusp.simulate import simulate
from synthesis import analysis as an
from synthesis import delay_mixed as dm

NAME = "halfcar_mixed_delay"
PAPER = ("Liu, Pang, Yao (Processes 2020, 8(3), 359, doi 10.3390/pr8030359), "
         "seeds/000_03aecfe45a3badde.txt")
OUTPUTS = ("body_acc", "pitch_acc", "defl_front", "defl_rear", "tyre_load_front",
           "tyre_load_rear")
# spec §8, printed |K| x 1e4 (signs lost in the scrape)
PAPER_ABS_K = (np.array([[0.1385, 0.3031, 0.1015, 0.0146, 0.0363, 0.1378, 0.0039, 0.0684],
                         [0.4037, 0.9008, 0.0782, 0.0240, 0.1712, 1.2296, 0.0093, 0.0907]])
               * 1e4)


def default_config(quick: bool) -> dict:
    p = dict(presets.PRESETS["halfcar_liu2020"].params)
    return {
        "plant": {k: float(v) for k, v in p.items()},
        "uncertainty": {"spread": 0.1, "uncertain_output": True},
        "design": {
            "tau_bar": dm.PAPER["tau_bar"], "gamma": dm.PAPER["gamma"],
            "gamma2": dm.PAPER["gamma2"], "max_iter": 30,
            # Step 5 / minimum gamma: methods run ("ccl", "eta"); quick mode: eta only
            "min_gamma_methods": ["ccl"] if quick else ["ccl", "eta"],
            "min_gamma_rtol": 0.1 if quick else 0.02,
            "min_gamma_max_solves": 2 if quick else 10,
            # largest tau_bar at gamma = tau_search_gamma_factor * (min gamma at 20 ms)
            "tau_search": not quick, "tau_search_gamma_factor": 1.1, "tau_search_hi": 0.2,
            "min_gamma_start": 12.0 if quick else dm.PAPER["gamma"],
            "min_gamma_factor": 0.8,
            "n_eta": 4 if quick else 7, "n_eta_refine": 1 if quick else 4,
            "eta_lo": 1e-2 if quick else 1e-3, "eta_hi": 1.0,
        },
        "verify": {"n_tau": 2 if quick else 6, "n_omega": 1500 if quick else 4000},
        "sim": {"dt": 1e-3, "u_max": 1500.0, "save_every": 5},
        "bump": {"height": 0.1, "length": 5.0, "speed": 12.5, "start": 0.5, "horizon": 3.0,
                 "delays": [0.0, 0.02, 0.12]},
        "road": {"road_class": "B", "speed": 12.5, "horizon": 4.0 if quick else 10.0,
                 "tau_max": 0.15, "n_tau": 7 if quick else 31, "n_mass": 4 if quick else 65,
                 "method": "euler", "init": "stationary"},
    }


def n_units(cfg) -> int:
    d = cfg["design"]
    return 2 + len(d["min_gamma_methods"]) + int(bool(d["tau_search"])) + 4


# --------------------------------------------------------------------------------------
# designs


def _design_entry(name, res, d, cfg, *, search=None):
    """RESULTS.md ``designs[]`` entry of a certified SynthesisResult (plus verification)."""
    des = res.design
    cfgv = cfg["verify"]
    tau_bar = des.certified["tau_bar"]
    # the smallest H-inf bound the analysis LMI certifies for this fixed gain
    try:
        gmin, _ = dm.analyse(d, des.info["K_scaled"], tau_bar=tau_bar)
        gmin = gmin["hinf_gamma"]
    except Exception:  # noqa: BLE001 - reported as missing, the design stays certified
        gmin = None
    ver = dm.verify(cfg["plant"], des.gain, tau_bar=tau_bar,
                    gamma=des.certified["hinf_gamma"], gamma2=des.certified["gamma2"],
                    n_tau=cfgv["n_tau"], n_omega=cfgv["n_omega"])
    ver["max_lmi_eig"] = des.certificate.max_lmi_eig
    ver["hinf_below_certified"] = bool(ver["delayed_hinf_norm"] < des.certified["hinf_gamma"])
    if gmin is not None:
        ver["hinf_below_min_certified"] = bool(ver["delayed_hinf_norm"] < gmin)
    A = np.asarray(plants.half_car(**cfg["plant"]).A)
    ev = np.linalg.eigvals(A + np.asarray(plants.half_car(**cfg["plant"]).B_u) @ des.gain)
    ver["spectral_abscissa_tau0"] = float(np.max(ev.real))
    ver["min_damping_tau0"] = float(np.min(-ev.real / np.abs(ev)))
    certified = dict(des.certified)
    certified["hinf_gamma_min_fixed_gain"] = gmin
    return {
        "name": name, "structure": "state_feedback", "gain": des.gain.tolist(),
        "rule_gains": None, "certified": certified, "verified": ver,
        "solver": {"name": "CLARABEL", "status": des.certificate.status,
                   "seconds": res.seconds, "iterations": des.certificate.iterations,
                   "method": res.method, "ccl_iterations": res.iterations if res.method == "ccl"
                   else None, "eta_evaluations": res.iterations if res.method == "eta" else None,
                   "eta": des.info.get("eta"), "max_lmi_solve_seconds": res.max_lmi_seconds,
                   "history": res.history},
        "search": search,
    }


def _designs(cfg, progress):
    dc = cfg["design"]
    d = dm.problem_data(cfg["plant"], spread=cfg["uncertainty"]["spread"],
                        uncertain_output=cfg["uncertainty"]["uncertain_output"])
    kw = dict(tau_bar=dc["tau_bar"], gamma2=dc["gamma2"], data=d)
    ekw = dict(n_eta=dc["n_eta"], n_refine=dc["n_eta_refine"],
               eta_range=(dc["eta_lo"], dc["eta_hi"]))
    entries, comparison = [], {}
    for method in ("ccl", "eta"):
        r = dm.synthesize(gamma=dc["gamma"], method=method, max_iter=dc["max_iter"], **ekw,
                          **kw)
        if r.feasible:
            entries.append(_design_entry(f"rsfc_paper_point_{method}", r, d, cfg))
        comparison[f"paper_point_{method}"] = {"feasible": r.feasible, "status": r.status,
                                               "iterations": r.iterations,
                                               "seconds": r.seconds}
        progress(1)
    best_min = None
    for method in dc["min_gamma_methods"]:
        extra = {"max_iter": dc["max_iter"]} if method == "ccl" else ekw
        best, log = dm.minimise_gamma(gamma_start=dc["min_gamma_start"], method=method,
                                      factor=dc["min_gamma_factor"],
                                      rtol=dc["min_gamma_rtol"],
                                      max_solves=dc["min_gamma_max_solves"], **kw, **extra)
        e = _design_entry(f"rsfc_min_gamma_{method}", best, d, cfg, search=log)
        entries.append(e)
        comparison[f"min_gamma_{method}"] = {"gamma": e["certified"]["hinf_gamma"],
                                             "solves": len(log),
                                             "seconds": sum(x["seconds"] for x in log)}
        if best_min is None or e["certified"]["hinf_gamma"] < best_min["certified"]["hinf_gamma"]:
            best_min = e
        progress(1)
    tau_info = None
    if dc["tau_search"]:
        g = best_min["certified"]["hinf_gamma"] * dc["tau_search_gamma_factor"]
        method = "ccl"
        tau, r, log = dm.max_tau_bar(gamma=g, gamma2=dc["gamma2"], tau_lo=dc["tau_bar"],
                                     tau_hi=dc["tau_search_hi"], method=method, data=d,
                                     max_iter=dc["max_iter"])
        entries.append(_design_entry("rsfc_max_tau_bar", r, d, cfg, search=log))
        tau_info = {"gamma": g, "tau_bar_max": tau, "method": method,
                    "searched_up_to": dc["tau_search_hi"], "log": log}
        progress(1)
    return entries, comparison, tau_info, best_min


# --------------------------------------------------------------------------------------
# simulations


def _plant(cfg, ms=None):
    p = dict(cfg["plant"])
    if ms is not None:
        p["ms"] = jnp.asarray(ms)
    return plants.half_car(**p)


def _bump_w(cfg, t):
    b, p = cfg["bump"], cfg["plant"]
    _, w = roads.half_car_bump(t, b["height"], b["length"], b["speed"], p["a"], p["b"],
                               start=b["start"])
    return w


def _bump_desc(cfg):
    b, p = cfg["bump"], cfg["plant"]
    return {"kind": "bump", "height": b["height"], "length": b["length"], "speed": b["speed"],
            "start": b["start"], "rear_lag_s": (p["a"] + p["b"]) / b["speed"],
            "profile": "(h/2)(1 - cos(2 pi v (t - start)/l)), rear wheel (a+b)/v later; "
                       "w = road velocity"}


def _bump(cfg, designs, main):
    """Bump at the configured delays for passive + every design (with saturation), and the
    gen.-H2 check (linear loop, no saturation) for every design at tau in {0, tau_bar} and
    the three masses."""
    dt, sc = cfg["sim"]["dt"], cfg["sim"]
    t = roads.time_grid(dt, cfg["bump"]["horizon"])
    w = _bump_w(cfg, t)
    wnorm = float(np.sqrt(np.sum(np.asarray(w) ** 2) * dt))  # ||w||_2 [m/s s^0.5]
    delays = [float(x) for x in cfg["bump"]["delays"]]
    plant = _plant(cfg)
    act = controllers.actuator(sc["u_max"])
    res_p = simulate(plant, controllers.Passive(2), w, dt=dt, save_every=sc["save_every"])
    traces = {"t": np.asarray(res_p.t), "passive": res_p}
    scen = []
    mp = common.metrics_to_floats(metrics.summary(res_p))
    for e in designs:
        K = jnp.asarray(e["gain"])
        res = simulate(plant, controllers.StateFeedback(K), w, dt=dt,
                       input_delay=jnp.asarray(delays), actuator=act,
                       save_every=sc["save_every"])
        summ = metrics.summary(res)
        for i, tau in enumerate(delays):
            m = common.metrics_to_floats({k: v[i] for k, v in summ.items()})
            scen.append({"name": f"bump_tau{int(round(tau * 1e3))}ms_{e['name']}",
                         "disturbance": _bump_desc(cfg), "dt": dt,
                         "horizon": cfg["bump"]["horizon"], "plant_params": cfg["plant"],
                         "delay": {"kind": "fixed", "seconds": tau}, "u_max": sc["u_max"],
                         "metrics": {"passive": mp, e["name"]: m}})
        if e is main:
            traces["main"] = res
        # gen.-H2 bound on the bump: linear loop (no saturation), every mass x {0, tau_bar}
        tb = e["certified"]["tau_bar"]
        ms = np.repeat(np.asarray(dm.MASSES), 2)
        taus = np.tile([0.0, tb], 3)
        r2 = simulate(_plant(cfg, ms), controllers.StateFeedback(K), w, dt=dt,
                      input_delay=jnp.asarray(taus))
        # normalised as the design's z2 (nominal static tyre loads), as the certificate states
        pk = np.asarray(r2.peak) / np.asarray(plant.bounds)[None]  # (6, 8)
        z2peak = float(np.max(pk[:, 2:]))
        e["verified"]["bump_z2_peak"] = z2peak
        e["verified"]["bump_w_norm"] = wnorm
        e["verified"]["bump_gamma2_bound"] = e["certified"]["gamma2"] * wnorm
        e["verified"]["bump_gamma2_ok"] = bool(z2peak < e["certified"]["gamma2"] * wnorm)
        e["verified"]["bump_energy_to_peak_ratio"] = z2peak / wnorm
    return scen, traces


def _road(cfg, K):
    """One batched run: tau grid x sampled masses, each mass sample with its own road
    (the passive reference uses the same road and mass). Returns the scenario and arrays."""
    rc, sc = cfg["road"], cfg["sim"]
    dt = sc["dt"]
    n_tau, n_mass = int(rc["n_tau"]), int(rc["n_mass"])
    taus = np.linspace(0.0, rc["tau_max"], n_tau)
    rng = np.random.default_rng(cfg.get("seed", 0))
    ms = rng.uniform(dm.MASSES[0], dm.MASSES[2], n_mass)
    t = roads.time_grid(dt, rc["horizon"])
    n_steps = int(t.shape[0])
    keys = jax.random.split(jax.random.key(int(cfg.get("seed", 0))), n_mass)
    p = cfg["plant"]
    w, _ = roads.half_car_iso_road(keys, dt, n_steps, rc["speed"], rc["road_class"], p["a"],
                                   p["b"], method=rc["method"], init=rc["init"])
    w = jnp.moveaxis(w, -1, 0)  # (n_mass, n_steps, 2)
    res_p = simulate(_plant(cfg, ms), controllers.Passive(2), w, dt=dt)
    mp = metrics.summary(res_p)
    # one batch of 2 * n_tau * n_mass samples: [saturated | linear] x tau x mass (tau-major).
    # A saturated loop around this open-loop-stable plant stays bounded (limit cycle) past
    # the delay margin, so divergence is read from the linear half (u_max = inf).
    ms_b = np.tile(ms, 2 * n_tau)
    tau_b = np.tile(np.repeat(taus, n_mass), 2)
    umax_b = np.repeat([sc["u_max"], np.inf], n_tau * n_mass)
    w_b = jnp.tile(w, (2 * n_tau, 1, 1))
    act = controllers.actuator(jnp.asarray(umax_b)[:, None] * jnp.ones((1, 2)))
    t0 = time.perf_counter()
    res = simulate(_plant(cfg, ms_b), controllers.StateFeedback(jnp.asarray(K)), w_b, dt=dt,
                   input_delay=jnp.asarray(tau_b), actuator=act)
    sim_s = time.perf_counter() - t0
    m = metrics.summary(res)
    half = n_tau * n_mass
    ratios, ratios_lin = {}, {}
    for o in OUTPUTS:
        rr = np.asarray(m[f"rms_{o}"]) / np.tile(np.asarray(mp[f"rms_{o}"]), 2 * n_tau)
        ratios[o] = rr[:half].reshape(n_tau, n_mass)
        ratios_lin[o] = rr[half:].reshape(n_tau, n_mass)
    div = np.asarray(m["diverged"])[half:].reshape(n_tau, n_mass)
    crossing = {}
    for o, r in ratios.items():
        worst = np.max(np.where(np.isfinite(r), r, np.inf), axis=1)
        above = np.where(worst >= 1.0)[0]
        crossing[o] = float(taus[above[0]]) if above.size else None
    crossing_lin = {}
    for o, r in ratios_lin.items():
        worst = np.max(np.where(np.isfinite(r), r, np.inf), axis=1)
        above = np.where(worst >= 1.0)[0]
        crossing_lin[o] = float(taus[above[0]]) if above.size else None
    div_tau = np.where(div.any(axis=1))[0]
    scen = {
        "name": "random_road_tau_sweep",
        "disturbance": {"kind": "iso8608", "road_class": rc["road_class"],
                        "G_q_n0": float(roads.iso_gq(rc["road_class"])), "n0": 0.1,
                        "n00": 0.011, "speed": rc["speed"], "seed": int(cfg.get("seed", 0)),
                        "method": rc["method"], "init": rc["init"],
                        "noise": "omega_k ~ N(0, 1/(2 dt)) (one-sided unit PSD), "
                                 "jax.random.split(key(seed), n_mass), one road per mass",
                        "rear_lag_s": (p["a"] + p["b"]) / rc["speed"]},
        "dt": dt, "horizon": rc["horizon"], "plant_params": cfg["plant"],
        "sampled": {"ms": {"dist": "uniform", "range": [dm.MASSES[0], dm.MASSES[2]],
                           "n": n_mass, "rng": "numpy default_rng(seed)"}},
        "delay": {"kind": "fixed per sample", "grid_seconds": taus.tolist()},
        "u_max": sc["u_max"], "n_samples": int(2 * n_tau * n_mass), "sim_seconds": sim_s,
        "batch": "[u_max = 1500 N saturated | linear] x tau grid x sampled ms, one simulate call",
        "metrics": {
            "rms_ratio_mean": {o: np.mean(r, axis=1).tolist() for o, r in ratios.items()},
            "rms_ratio_max": {o: np.max(r, axis=1).tolist() for o, r in ratios.items()},
            "ratio_crosses_1_at_tau": crossing,
            "rms_ratio_mean_linear": {o: np.mean(np.where(np.isfinite(r), r, np.nan), axis=1)
                                      .tolist() for o, r in ratios_lin.items()},
            "ratio_crosses_1_at_tau_linear": crossing_lin,
            "diverged_fraction_linear": div.mean(axis=1).tolist(),
            "first_divergence_tau_linear": float(taus[div_tau[0]]) if div_tau.size else None,
            "passive": {f"rms_{o}": float(np.mean(np.asarray(mp[f"rms_{o}"]))) for o in OUTPUTS},
        },
    }
    return scen, taus, ms, ratios, div


# --------------------------------------------------------------------------------------
# figures


def _fig_freq(cfg, K, tau_bar, out_dir):
    import matplotlib.pyplot as plt

    f = np.geomspace(0.1, 30, 600)
    om = 2 * np.pi * f
    pl = _plant(cfg, np.asarray(dm.MASSES))
    fig, axs = plt.subplots(1, 2, figsize=(11, 4))
    for j, (o, band) in enumerate((("body_acc", (4, 8)), ("pitch_acc", (1, 2)))):
        ax = axs[j]
        for lab, KK, tau, ls in (("passive", np.zeros((2, 8)), 0.0, ":"),
                                 ("RSFC tau=0", K, 0.0, "-"),
                                 (f"RSFC tau={tau_bar * 1e3:.0f} ms", K, tau_bar, "--")):
            T = np.asarray(metrics.closed_loop_frequency_response(pl, jnp.asarray(KK), om,
                                                                 input_delay=tau, outputs=(o,)))
            mag = np.linalg.norm(T[:, :, 0, :], axis=-1)  # (3 masses, F): row 2-norm
            for i, ms in enumerate(dm.MASSES):
                ax.loglog(f, mag[i], ls, color=f"C{i}", label=f"{lab}, ms={ms:.1f}")
        ax.axvspan(*band, color="0.85", zorder=0)
        ax.set_xlabel("frequency [Hz]")
        ax.set_ylabel(f"|{o}| / |w| [{'m/s^2' if j == 0 else 'rad/s^2'} per m/s]")
        ax.set_title(f"{o} (ISO 2631 band {band[0]}-{band[1]} Hz shaded)")
    axs[0].legend(fontsize=6)
    return common.save_figure(fig, out_dir / "freq_response.png")


def _fig_bump(traces, cfg, out_dir):
    import matplotlib.pyplot as plt

    t = traces["t"]
    rp, rm = traces["passive"], traces["main"]
    names = rp.output_names
    bnd = np.asarray(rp.bounds)
    fig, axs = plt.subplots(4, 2, figsize=(11, 11), sharex=True)
    for k, o in enumerate(names):
        ax = axs.flat[k]
        scale = 1.0 / bnd[k] if "tyre" in o else 1.0
        if "force" not in o:
            ax.plot(t, np.asarray(rp.z)[:, k] * scale, "k:", label="passive")
        for i, tau in enumerate(cfg["bump"]["delays"]):
            ax.plot(t, np.asarray(rm.z)[i, :, k] * scale, label=f"tau={tau * 1e3:.0f} ms")
        ax.set_title(o + (" ratio" if "tyre" in o else ""))
        if "force" in o:
            ax.axhline(cfg["sim"]["u_max"], color="r", lw=0.5)
            ax.axhline(-cfg["sim"]["u_max"], color="r", lw=0.5)
    axs.flat[0].legend(fontsize=7)
    for ax in axs[-1]:
        ax.set_xlabel("t [s]")
    return common.save_figure(fig, out_dir / "bump_response.png")


def _fig_road(taus, ratios, div, out_dir):
    import matplotlib.pyplot as plt

    fig, axs = plt.subplots(2, 3, figsize=(12, 6), sharex=True)
    for ax, (o, r) in zip(axs.flat, ratios.items()):
        rr = np.where(np.isfinite(r), r, np.nan)
        ax.fill_between(taus * 1e3, np.nanmin(rr, 1), np.nanmax(rr, 1), alpha=0.3)
        ax.plot(taus * 1e3, np.nanmean(rr, 1), "o-", ms=3)
        ax.axhline(1.0, color="k", lw=0.7)
        ax.set_yscale("log")
        ax.set_title(f"J({o}) / J_passive")
        if div.any():
            ax.axvline(taus[np.where(div.any(1))[0][0]] * 1e3, color="r", ls="--", lw=0.7)
    for ax in axs[-1]:
        ax.set_xlabel("input delay tau [ms]")
    return common.save_figure(fig, out_dir / "rms_ratios.png")


# --------------------------------------------------------------------------------------


def run(cfg: dict, out_dir, *, progress=None) -> dict:
    from pathlib import Path

    progress = progress or (lambda k=1: None)
    out_dir = Path(out_dir)
    warnings.filterwarnings("ignore", message="Solution may be inaccurate")
    t_all = time.perf_counter()
    res = common.results_skeleton(NAME, PAPER, quick=cfg.get("quick", False),
                                  seed=cfg.get("seed", 0))
    pl = _plant(cfg)
    res["plant"] = {"model": "half_car", "params": cfg["plant"],
                    "output_names": list(pl.output_names),
                    "bounds": np.asarray(pl.bounds).tolist(),
                    "uncertainty": {"kind": "norm-bounded 1/ms", **cfg["uncertainty"],
                                    "ms_range": [dm.MASSES[0], dm.MASSES[2]]},
                    "passive_hinf_norm_max_over_ms": dm.robust_passive_norm(cfg["plant"])}
    entries, comparison, tau_info, main = _designs(cfg, progress)
    res["designs"] = entries
    res["method_comparison"] = comparison
    res["max_tau_bar"] = tau_info
    scen, traces = _bump(cfg, entries, main)
    progress(1)
    road, taus, ms, ratios, div = _road(cfg, main["gain"])
    road["design"] = main["name"]
    roads_all = [road]
    for e in entries:  # the other minimum-gamma designs, for the method comparison
        if e["name"].startswith("rsfc_min_gamma") and e is not main:
            r2 = _road(cfg, e["gain"])[0]
            r2["design"] = e["name"]
            r2["name"] = f"random_road_tau_sweep_{e['name']}"
            roads_all.append(r2)
    progress(1)
    res["scenarios"] = scen + roads_all
    # paper's printed |K| read as "all entries negative": the one sign pattern spec §9 tried
    Kneg = -PAPER_ABS_K
    pp = {}
    for label, params in (("P1", cfg["plant"]), ("P2", {**cfg["plant"], "kr": 16000.0})):
        m = dm.physical_matrices(params, uncertain_output=False)
        try:
            pp[label] = float(an.delay_margin(m["A"], m["B2"], Kneg))
        except ValueError:
            pp[label] = None
    res["reported"] = {
        "rsfc_paper_point": {"hinf_gamma": 28.2843, "gamma2": 26.4537, "tau_bar": 0.02,
                             "abs_gain": PAPER_ABS_K.tolist(),
                             "instability_near_tau": 0.12,
                             "rms_ratios_below_1_for_tau_below": 0.12},
        "printed_gain_all_negative_delay_margin": pp,
    }
    figs = [_fig_freq(cfg, np.asarray(main["gain"]), main["certified"]["tau_bar"], out_dir),
            _fig_bump(traces, cfg, out_dir), _fig_road(taus, ratios, div, out_dir)]
    progress(1)
    res["figures"] = figs
    res["main_design"] = main["name"]
    res["targets"] = _targets(res, taus, ratios)
    res["run_seconds"] = time.perf_counter() - t_all
    progress(1)
    return res


def _targets(res, taus, ratios):
    ok_h = all(e["verified"]["delayed_hinf_norm"] < e["certified"]["hinf_gamma"]
               for e in res["designs"])
    sel = taus <= 0.02 + 1e-12
    ok_r = all(bool(np.all(r[sel] < 1.0)) for r in ratios.values())
    return {"verified_hinf_below_certified_all_designs": ok_h,
            "rms_ratios_below_1_at_tau_le_20ms": ok_r,
            "max_ccl_iterations": max((e["solver"]["ccl_iterations"] or 0)
                                      for e in res["designs"]),
            "max_lmi_solve_seconds": max(e["solver"]["max_lmi_solve_seconds"]
                                         for e in res["designs"])}


def summary_rows(res: dict) -> list[dict]:
    rows = []
    for e in res["designs"]:
        rows.append({"experiment": NAME, "design": e["name"],
                     "gamma": e["certified"]["hinf_gamma"], "gamma2": e["certified"]["gamma2"],
                     "tau_bar": e["certified"]["tau_bar"],
                     "hinf_verified": e["verified"]["delayed_hinf_norm"],
                     "delay_margin": e["verified"]["delay_margin"],
                     "hinf_ok": e["verified"]["hinf_below_certified"]})
    return rows
