"""Seed 000: robust mixed H2/H-inf state feedback for the half car with input delay.

Liu, Pang & Yao, Processes 8(3) 359 (2020); paper vs ours in docs/reproduction.md.

What runs (``default_config``; ``--set plant.kr=16000`` gives variant P2):

1. Designs by Theorem 1 (:mod:`jaxsusp.synthesis.delay_mixed`): the paper's point (tau_bar = 20 ms,
   gamma = 28.2843, gamma2 = 26.4537) by CCL and by the eta-relaxation; the smallest gamma
   at tau_bar = 20 ms (Step 5: decrease gamma while feasible, then bisect), by both methods
   in full mode; the largest tau_bar with a design at a binding gamma.
2. Independent verification of every design (delayed-loop H-inf norm by frequency sweep at
   tau in [0, tau_bar] for ms in {454.5, 500, 555.6} kg, delay margins, energy-to-peak,
   the gen.-H2 bound on the bump by simulation).
3. Fig. 2: |z_c''| and |phi''| frequency responses for the three masses, ISO 2631 bands.
4. Figs. 3-4: bump responses at tau = 0, 20, 120 ms.
5. Figs. 5-8: class-B random road at 45 km/h: RMS ratios J_i(tau)/J_i^o of the six outputs
   over a dense tau grid times sampled masses, one batched simulation per design (and for the
   paper's printed |K| read as all-negative, a reference only); the tau where the ratios
   cross 1, where samples diverge, and the exact delay margins.
"""
from __future__ import annotations

import copy
import dataclasses
import time
import warnings

import jax
import jax.numpy as jnp
import numpy as np

from jaxsusp.experiments import common, config, records
from jaxsusp import controllers, metrics, plants, presets, roads
from jaxsusp.simulate import simulate
from jaxsusp.synthesis import analysis as an
from jaxsusp.synthesis import delay_mixed as dm

NAME = "halfcar_mixed_delay"
PAPER = ("Liu, Pang, Yao, \"Robust mixed H2/H-inf state feedback controller development for "
         "uncertain automobile suspensions with input delay\", Processes 8(3), 359, 2020, "
         "doi 10.3390/pr8030359")
OUTPUTS = ("body_acc", "pitch_acc", "defl_front", "defl_rear", "tyre_load_front",
           "tyre_load_rear")
# the paper's printed |K| x 1e4 (the signs are lost in the published text)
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
            # Step 5 / minimum gamma: methods run ("ccl", "eta"); quick mode: CCL only, two
            # steps from gamma = 12 (the paper point compares CCL and eta in both modes)
            "min_gamma_methods": ["ccl"] if quick else ["ccl", "eta"],
            "min_gamma_rtol": 0.1 if quick else 0.02,
            "min_gamma_max_solves": 2 if quick else 10,
            # largest tau_bar with a design at gamma = factor x (min gamma at 20 ms). At the
            # paper's gamma (above the passive norm) K = 0 qualifies for every tau_bar, so
            # only a binding gamma makes the search meaningful; factor 0: the paper's gamma
            "tau_search": not quick, "tau_search_gamma_factor": 1.1, "tau_search_hi": 0.2,
            "tau_search_rtol": 0.05, "tau_search_max_solves": 8,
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


CONFIG_SPEC = {
    "design.min_gamma_methods": config.S(what="minimum-gamma method", choices=("ccl", "eta"),
                                         nonempty=True),
    "design.tau_search_gamma_factor": config.S("[0, 100]", "", "factor (0: the paper's gamma)"),
    "design.min_gamma_factor": config.S("(0, 1)", "", "factor"),
    "design.eta_lo": config.S("(0, 1e3]", "", "eta bound"),
    "design.eta_hi": config.S("(0, 1e3]", "", "eta bound"),
}


def validate_config(cfg: dict) -> None:
    """Events inside their records: the bump (front and rear wheel), every simulated delay,
    the random-road delay range."""
    p, b = cfg["plant"], cfg["bump"]
    config.check_steps(cfg, "sim.dt", "bump.horizon")
    config.check_steps(cfg, "sim.dt", "road.horizon")
    config.check_before(cfg, "bump.start", "bump.horizon")
    rear = b["start"] + (p["a"] + p["b"]) / b["speed"]
    if rear >= b["horizon"]:
        raise config.ConfigError(
            f"bump.speed = {b['speed']:g} m/s: the rear wheel meets the bump at {rear:g} s, "
            f"after bump.horizon = {b['horizon']:g} s; allowed bump.speed > "
            f"{(p['a'] + p['b']) / (b['horizon'] - b['start']):g} m/s")
    config.check_before(cfg, "bump.delays", "bump.horizon")
    config.check_before(cfg, "road.tau_max", "road.horizon")
    config.check_before(cfg, "design.tau_bar", "bump.horizon")
    config.check_order(cfg, "design.eta_lo", "design.eta_hi")


def n_units(cfg) -> int:
    return common.n_stage_units(STAGES, cfg)


# --------------------------------------------------------------------------------------
# designs


def _design_entry(name, res, d, cfg, *, search=None):
    """``designs[]`` entry (docs/results.md) of a certified SynthesisResult (plus verification)."""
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
                    masses=d.masses, n_tau=cfgv["n_tau"], n_omega=cfgv["n_omega"])
    # results.json name: the largest delayed-loop norm over the (ms, tau) grid
    ver["hinf_norm"] = ver["delayed_hinf_norm"]
    ver["hinf_grid_note"] = ("[ms kg, tau s, ||T_z1w||_inf by frequency sweep] for ms in the "
                             "three masses x tau in linspace(0, tau_bar, n_tau)")
    # an infinite margin (no imaginary-axis crossing) is written as null in strict JSON
    ver["delay_independent_stable"] = bool(np.isinf(ver["delay_margin"]))
    ver["max_lmi_eig"] = des.certificate.max_lmi_eig
    ver["hinf_below_certified"] = bool(ver["delayed_hinf_norm"] < des.certified["hinf_gamma"])
    if gmin is not None:
        ver["hinf_below_min_certified"] = bool(ver["delayed_hinf_norm"] < gmin)
    pl = plants.half_car(**cfg["plant"])
    ev = np.linalg.eigvals(np.asarray(pl.A) + np.asarray(pl.B_u) @ des.gain)
    ver["spectral_abscissa_tau0"] = float(np.max(ev.real))
    ver["min_damping_tau0"] = float(np.min(-ev.real / np.abs(ev)))
    certified = dict(des.certified)
    certified["hinf_gamma_min_fixed_gain"] = gmin
    return records.DesignRecord(
        name=name, structure="state_feedback", gain=des.gain.tolist(), rule_gains=None,
        certified=certified, verified=ver,
        solver={"name": "CLARABEL", "status": des.certificate.status,
                "seconds": res.seconds, "iterations": des.certificate.iterations,
                "method": res.method, "ccl_iterations": res.iterations if res.method == "ccl"
                else None, "eta_evaluations": res.iterations if res.method == "eta" else None,
                "eta": des.info.get("eta"), "max_lmi_solve_seconds": res.max_lmi_seconds,
                "history": res.history},
        extra={"search": search}).to_json()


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
        fac = float(dc["tau_search_gamma_factor"])
        g = best_min["certified"]["hinf_gamma"] * fac if fac > 0 else dc["gamma"]
        method = "ccl"
        tau, r, log = dm.max_tau_bar(gamma=g, gamma2=dc["gamma2"], tau_lo=dc["tau_bar"],
                                     tau_hi=dc["tau_search_hi"], method=method, data=d,
                                     rtol=dc["tau_search_rtol"],
                                     max_solves=dc["tau_search_max_solves"],
                                     max_iter=dc["max_iter"])
        entries.append(_design_entry("rsfc_max_tau_bar", r, d, cfg, search=log))
        tau_info = {"gamma": g, "gamma2": dc["gamma2"], "tau_bar_max": tau, "method": method,
                    "searched_up_to": dc["tau_search_hi"], "rtol": dc["tau_search_rtol"],
                    "note": "largest tau_bar with a certified CCL design found by bisection; "
                            "a failed attempt (max_iter / solver_error) is not a proof of "
                            "infeasibility", "log": log}
        progress(1)
    return entries, comparison, tau_info, best_min


# --------------------------------------------------------------------------------------
# simulations
#
# Every simulation below is one batched `simulate` call with per-sample gain, sprung mass,
# input delay and saturation, so each figure costs one compilation (the scan's compile time,
# not the arithmetic, dominates on CPU for these batch sizes).


def _masses(cfg):
    return dm.masses(cfg["plant"]["ms"], cfg["uncertainty"]["spread"])


def _plant(cfg, ms=None):
    p = dict(cfg["plant"])
    if ms is not None:
        p["ms"] = jnp.asarray(ms)
    return plants.half_car(**p)


def _batch(cfg, K, ms, tau, u_max, w, *, save_every=0, block_size=None):
    """One batched closed-loop run. ``K`` ``(B, 2, 8)`` [N per state unit], ``ms`` ``(B,)``
    [kg], ``tau`` ``(B,)`` [s] (whole steps of ``dt``), ``u_max`` ``(B,)`` [N] (``inf``: linear
    loop), ``w`` ``(n_steps, 2)`` shared or ``(B, n_steps, 2)`` [m/s]."""
    u = jnp.asarray(u_max, dtype=float)[:, None] * jnp.ones((1, 2))
    return simulate(_plant(cfg, np.asarray(ms, float)),
                    controllers.StateFeedback(jnp.asarray(K, dtype=float)), w,
                    dt=cfg["sim"]["dt"], input_delay=jnp.asarray(tau, dtype=float),
                    actuator=controllers.actuator(u), save_every=save_every,
                    block_size=block_size)


def _bump_w(cfg, t):
    b, p = cfg["bump"], cfg["plant"]
    _, w = roads.half_car_bump(t, b["height"], b["length"], b["speed"], p["a"], p["b"],
                               start=b["start"])
    return w


def _bump_desc(cfg):
    b, p = cfg["bump"], cfg["plant"]
    return {"kind": "bump", "height": b["height"], "length": b["length"], "speed": b["speed"],
            "start": b["start"], "rear_lag_s": (p["a"] + p["b"]) / b["speed"],
            "profile": "z_r = (h/2)(1 - cos(2 pi v (t - start)/l)) for 0 <= t - start <= l/v, "
                       "rear wheel (a+b)/v later; the plant input is w = dz_r/dt (analytic)"}


def _bump(cfg, designs, main):
    """Bump for passive + every design at the configured delays (saturated at ``u_max``), and
    the gen.-H2 check of every design (linear loop) at the three masses x {0, tau_bar}: one
    batch. Returns (scenarios, traces of passive and the main design)."""
    dt, sc = cfg["sim"]["dt"], cfg["sim"]
    t = roads.time_grid(dt, cfg["bump"]["horizon"])
    w = _bump_w(cfg, t)
    wnorm = float(np.sqrt(np.sum(np.asarray(w) ** 2) * dt))  # ||w||_2 [m/s s^0.5]
    delays = [float(x) for x in cfg["bump"]["delays"]]
    ms0 = cfg["plant"]["ms"]
    rows = [("passive", np.zeros((2, 8)), ms0, 0.0, np.inf)]
    for e in designs:
        K = np.asarray(e["gain"])
        rows += [(e["name"], K, ms0, tau, sc["u_max"]) for tau in delays]
    n_sat = len(rows)
    for e in designs:
        K = np.asarray(e["gain"])
        rows += [(e["name"], K, m, tau, np.inf) for m in _masses(cfg)
                 for tau in (0.0, e["certified"]["tau_bar"])]
    K_b, ms_b, tau_b, um_b = (np.array([r[i] for r in rows]) for i in range(1, 5))
    res = _batch(cfg, K_b, ms_b, tau_b, um_b, w, save_every=sc["save_every"])
    summ = metrics.summary(res)
    row_metrics = [common.metrics_to_floats({k: v[i] for k, v in summ.items()})
                   for i in range(n_sat)]
    scen = []
    for j, tau in enumerate(delays):
        m = {"passive": row_metrics[0]}
        for i, e in enumerate(designs):
            m[e["name"]] = row_metrics[1 + i * len(delays) + j]
        scen.append({"name": f"bump_tau{int(round(tau * 1e3))}ms",
                     "disturbance": _bump_desc(cfg), "dt": dt,
                     "horizon": cfg["bump"]["horizon"], "plant_params": cfg["plant"],
                     "delay": {"kind": "fixed", "seconds": tau}, "u_max": sc["u_max"],
                     "metrics": m})
    # gen.-H2 bound on the bump: z2 normalised as the design's (nominal static tyre loads)
    bnd = np.asarray(_plant(cfg).bounds)
    pk = np.asarray(res.peak)[n_sat:] / bnd[None]
    for i, e in enumerate(designs):
        z2 = float(np.max(pk[6 * i:6 * (i + 1), 2:]))
        v = e["verified"]
        v["bump_z2_peak"] = z2
        v["bump_w_norm"] = wnorm
        v["bump_gamma2_bound"] = e["certified"]["gamma2"] * wnorm
        v["bump_gamma2_ok"] = bool(z2 < e["certified"]["gamma2"] * wnorm)
        v["bump_energy_to_peak_ratio"] = z2 / wnorm
        v["bump_gamma2_check"] = ("linear loop, ms in {%s} kg x tau in {0, tau_bar}"
                                  % ", ".join(f"{m:.1f}" for m in _masses(cfg)))
    i0 = 1 + designs.index(main) * len(delays)
    traces = {"t": np.asarray(res.t), "names": res.output_names, "bounds": bnd,
              "passive": {"z": np.asarray(res.z)[0], "u": np.asarray(res.u)[0]},
              "main": {"z": np.asarray(res.z)[i0:i0 + len(delays)],
                       "u": np.asarray(res.u)[i0:i0 + len(delays)]},
              "delays": delays, "main_name": main["name"]}
    return scen, traces


def _crossing(taus, r):
    """Smallest ``tau`` [s] at which the curve ``r(tau)`` reaches 1, linearly interpolated
    between grid points (0 if ``r(0) >= 1``, ``None`` if it never does)."""
    r = np.asarray(r, dtype=float)
    above = np.where(~(r < 1.0))[0]  # inf/nan (diverged) count as above
    if not above.size:
        return None
    i = int(above[0])
    if i == 0 or not np.isfinite(r[i]):
        return float(taus[i])
    return float(taus[i - 1] + (1.0 - r[i - 1]) / (r[i] - r[i - 1]) * (taus[i] - taus[i - 1]))


def _road_inputs(cfg):
    rc, dt = cfg["road"], cfg["sim"]["dt"]
    n_tau, n_mass = int(rc["n_tau"]), int(rc["n_mass"])
    # on the step grid: the delays reported are the delays simulated
    taus = np.round(np.linspace(0.0, rc["tau_max"], n_tau) / dt) * dt
    ms_lo, _, ms_hi = _masses(cfg)
    rng = np.random.default_rng(int(cfg.get("seed", 0)))
    ms = rng.uniform(ms_lo, ms_hi, n_mass)
    n_steps = int(roads.time_grid(dt, rc["horizon"]).shape[0])
    keys = jax.random.split(jax.random.key(int(cfg.get("seed", 0))), n_mass)
    p = cfg["plant"]
    w, _ = roads.half_car_iso_road(keys, dt, n_steps, rc["speed"], rc["road_class"], p["a"],
                                   p["b"], method=rc["method"], init=rc["init"])
    return taus, ms, w  # w: (n_mass, n_steps, 2)


def _road_desc(cfg):
    rc, p = cfg["road"], cfg["plant"]
    return {"kind": "iso8608", "road_class": rc["road_class"],
            "G_q_n0": float(roads.iso_gq(rc["road_class"])), "n0": 0.1, "n00": 0.011,
            "speed": rc["speed"], "seed": int(cfg.get("seed", 0)), "method": rc["method"],
            "init": rc["init"],
            "noise": "omega_k ~ N(0, 1/(2 dt)) (one-sided unit PSD); "
                     "keys = jax.random.split(jax.random.key(seed), n_mass), one road per "
                     "mass sample, shared by every delay and by the passive reference",
            "rear_lag_s": (p["a"] + p["b"]) / rc["speed"]}


def _road_runner(cfg, taus, ms, w):
    """``run(K) -> (metrics, seconds)``: one batched run of ``2 n_tau n_mass`` samples,
    ``[u_max saturated | linear] x tau x ms`` (tau-major), for gain ``K`` ``(2, 8)``; every
    gain gets the same batch shape (one compilation). ``metrics`` are ``(2 n_tau n_mass,)``
    arrays of :func:`jaxsusp.metrics.summary`, ``seconds`` the wall time of the run."""
    rc, sc = cfg["road"], cfg["sim"]
    n_tau, n_mass = taus.size, ms.size
    half = n_tau * n_mass
    ms_b = np.tile(ms, 2 * n_tau)
    tau_b = np.tile(np.repeat(taus, n_mass), 2)
    um_b = np.repeat([sc["u_max"], np.inf], half)
    w_b = jnp.tile(w, (2 * n_tau, 1, 1))
    bs = rc.get("block_size") or None

    def run(K):
        K_b = np.broadcast_to(np.asarray(K, float), (2 * half, 2, 8))
        t0 = time.perf_counter()
        m = metrics.summary(_batch(cfg, K_b, ms_b, tau_b, um_b, w_b, block_size=bs))
        return {k: np.asarray(v) for k, v in m.items()}, time.perf_counter() - t0

    return run


def _ratio_summary(taus, ratios, div):
    """Per half (``""`` saturated, ``"_linear"``): mean and worst RMS ratio over the masses
    per delay (``inf`` where any sample diverged: unstable, not averaged), where they cross
    1, the diverged fraction and the first delay with a diverged sample [s]."""
    summ = {}
    for lab, h in (("", 0), ("_linear", 1)):
        anyd = div[h].any(axis=1)
        mean = {o: np.where(anyd, np.inf, np.mean(np.where(div[h], 0.0, r[h]), axis=1))
                for o, r in ratios.items()}
        worst = {o: np.where(anyd, np.inf, np.max(np.where(div[h], 0.0, r[h]), axis=1))
                 for o, r in ratios.items()}
        summ[f"rms_ratio_mean{lab}"] = {o: v.tolist() for o, v in mean.items()}
        summ[f"rms_ratio_max{lab}"] = {o: v.tolist() for o, v in worst.items()}
        summ[f"ratio_mean_crosses_1_at_tau{lab}"] = {o: _crossing(taus, v)
                                                      for o, v in mean.items()}
        summ[f"ratio_max_crosses_1_at_tau{lab}"] = {o: _crossing(taus, v)
                                                     for o, v in worst.items()}
        summ[f"diverged_fraction{lab}"] = div[h].mean(axis=1).tolist()
        first = np.where(anyd)[0]
        summ[f"first_divergence_tau{lab}"] = float(taus[first[0]]) if first.size else None
    return summ


def _exact_margins(cfg, K):
    """Exact delay margin [s] of gain ``K`` at each of the three masses (``"454.5"``...):
    the first imaginary-axis crossing, 0 if unstable already at tau = 0. Not the simulator's
    ``|x| > bound`` flag, which misses slow growth within the horizon."""
    margins = {}
    for mm in _masses(cfg):
        mat = dm.physical_matrices({**cfg["plant"], "ms": float(mm)}, uncertain_output=False)
        try:
            margins[f"{mm:.1f}"] = float(an.delay_margin(mat["A"], mat["B2"], K))
        except ValueError:  # unstable already at tau = 0
            margins[f"{mm:.1f}"] = 0.0
    return margins


def _road_scenario(cfg, name, taus, ms, summ, J0, secs):
    """``scenarios[]`` entry of gain ``name``'s random-road sweep."""
    rc, sc = cfg["road"], cfg["sim"]
    return {
        "name": f"random_road_tau_sweep_{name}", "design": name,
        "disturbance": _road_desc(cfg), "dt": sc["dt"], "horizon": rc["horizon"],
        "plant_params": cfg["plant"],
        "sampled": {"ms": {"dist": "uniform", "range": [float(_masses(cfg)[0]),
                                                         float(_masses(cfg)[2])],
                           "n": int(ms.size), "rng": "numpy default_rng(seed).uniform",
                           "values": ms.tolist()}},
        "delay": {"kind": "per_sample", "seconds": taus.tolist(),
                  "grid_seconds": taus.tolist(), "rounding": "whole steps of dt",
                  "note": "fixed within each run (simulate input_delay array)"},
        "u_max": sc["u_max"], "n_samples": int(2 * taus.size * ms.size), "sim_seconds": secs,
        "batch": "[u_max saturated | linear] x tau grid x sampled ms, one simulate call; "
                 "ratios J_i(tau)/J_i^o against the passive car on the same road and mass",
        # results.json metrics are scalars; the per-output / per-tau curves go to "sweep"
        "metrics": {"passive": {f"rms_{o}": float(np.mean(J0[o])) for o in OUTPUTS},
                    name: {k: v for k, v in summ.items() if not isinstance(v, (dict, list))}},
        "sweep": {name: {k: v for k, v in summ.items() if isinstance(v, (dict, list))}}}


def _road(cfg, gains):
    """Class-B road, tau grid x sampled masses, for the passive car and every gain in
    ``gains`` (name -> K ``(2, 8)``). Per gain one batched run of ``2 n_tau n_mass`` samples,
    ``[u_max saturated | linear] x tau x ms`` (tau-major); a saturated loop around this
    open-loop-stable plant stays bounded past its delay margin (a limit cycle), so divergence
    is read from the linear half. Same batch shape for every gain: one compilation."""
    taus, ms, w = _road_inputs(cfg)
    n_tau, n_mass = taus.size, ms.size
    run = _road_runner(cfg, taus, ms, w)
    mp, sp = run(np.zeros((2, 8)))
    J0 = {o: mp[f"rms_{o}"][:n_mass] for o in OUTPUTS}  # passive, per mass sample
    out = {"taus": taus, "ms": ms, "ratios": {}, "diverged": {}, "margins": {},
           "sim_seconds": {"passive": sp}}
    scen = []
    for name, K in gains.items():
        m, secs = run(K)
        out["sim_seconds"][name] = secs
        ratios = {o: (m[f"rms_{o}"] / np.tile(J0[o], 2 * n_tau)).reshape(2, n_tau, n_mass)
                  for o in OUTPUTS}
        div = m["diverged"].reshape(2, n_tau, n_mass)
        out["ratios"][name], out["diverged"][name] = ratios, div
        summ = _ratio_summary(taus, ratios, div)
        margins = _exact_margins(cfg, K)
        mmin = min(margins.values())
        summ["delay_margin_exact_by_mass"] = margins
        out["margins"][name] = mmin
        unst = np.where(taus >= mmin)[0]
        summ["first_grid_tau_beyond_exact_margin"] = float(taus[unst[0]]) if unst.size else None
        sel = taus <= 0.02 + 1e-12
        summ["all_six_below_1_at_tau_le_20ms"] = bool(all(
            np.all(ratios[o][0][sel] < 1.0) for o in OUTPUTS))
        summ["outputs_not_below_1_at_tau_le_20ms"] = [
            o for o in OUTPUTS if not np.all(ratios[o][0][sel] < 1.0)]
        scen.append(_road_scenario(cfg, name, taus, ms, summ, J0, secs))
    return scen, out


# --------------------------------------------------------------------------------------
# figures (one colour per design, everywhere; line style = delay; shade = sprung mass)

_COLOURS = {"rsfc_paper_point_ccl": "C0", "rsfc_paper_point_eta": "C1",
            "rsfc_min_gamma_ccl": "C2", "rsfc_min_gamma_eta": "C3", "rsfc_max_tau_bar": "C4",
            "printed_K_all_negative": "0.5"}
_DELAY_LS = ("-", "--", "-.", ":")
_LABELS = {"body_acc": ("heave acceleration z_c''", "m/s^2"),
           "pitch_acc": ("pitch acceleration phi''", "rad/s^2"),
           "defl_front": ("front suspension deflection", "m"),
           "defl_rear": ("rear suspension deflection", "m"),
           "tyre_load_front": ("front tyre load ratio F_radio,f", "-"),
           "tyre_load_rear": ("rear tyre load ratio F_radio,r", "-"),
           "force_front": ("front actuator force u_f", "N"),
           "force_rear": ("rear actuator force u_r", "N")}


def _colour(name):
    return _COLOURS.get(name, "C5")


def _shade(colour, k):
    """``k`` in {0, 1, 2}: lighter, as is, darker (the three sprung masses)."""
    from matplotlib.colors import to_rgb

    c = np.asarray(to_rgb(colour))
    return tuple((c + (1 - c) * 0.5) if k == 0 else (c * 0.55 if k == 2 else c))


def _fig_freq(cfg, main, out_dir):
    import matplotlib.pyplot as plt

    K, tau_bar = np.asarray(main["gain"]), main["certified"]["tau_bar"]
    f = np.geomspace(0.1, 30, 600)
    om = 2 * np.pi * f
    mss = _masses(cfg)
    pl = _plant(cfg, np.asarray(mss))
    fig, axs = plt.subplots(1, 2, figsize=(12, 4.5))
    for j, (o, band) in enumerate((("body_acc", (4, 8)), ("pitch_acc", (1, 2)))):
        ax = axs[j]
        ax.axvspan(*band, color="0.9", zorder=0, label=f"ISO 2631 band {band[0]}-{band[1]} Hz")
        for lab, KK, tau, colour, ls in (("passive", np.zeros((2, 8)), 0.0, "k", ":"),
                                         ("RSFC, tau = 0", K, 0.0, _colour(main["name"]), "-"),
                                         (f"RSFC, tau = {tau_bar * 1e3:.0f} ms", K, tau_bar,
                                          _colour(main["name"]), "--")):
            T = np.asarray(metrics.closed_loop_frequency_response(pl, jnp.asarray(KK), om,
                                                                 input_delay=tau, outputs=(o,)))
            mag = np.linalg.norm(T[:, :, 0, :], axis=-1)  # (3 masses, F): |row| over both wheels
            for i, ms in enumerate(mss):
                c = _shade(colour, i) if colour != "k" else str(0.6 - 0.3 * i)
                ax.loglog(f, mag[i], ls=ls, color=c, lw=1.3, label=f"{lab}, m_s = {ms:.1f} kg")
        name, unit = _LABELS[o]
        ax.set_xlabel("frequency [Hz]")
        ax.set_ylabel(f"|{name}| / |road velocity| [{unit} per m/s]")
        ax.set_title(f"Fig. 2{'ab'[j]}: {name}")
        ax.grid(True, which="both", lw=0.3)
    axs[1].legend(fontsize=7, loc="lower center", ncol=1)
    fig.suptitle(f"Frequency response, passive vs RSFC ({main['name']}, "
                 f"gamma = {main['certified']['hinf_gamma']:.2f})", fontsize=10)
    return common.save_figure(fig, out_dir / "freq_response.png")


def _fig_bump(traces, cfg, out_dir):
    import matplotlib.pyplot as plt

    t, names, bnd = traces["t"], traces["names"], traces["bounds"]
    colour = _colour(traces["main_name"])
    fig, axs = plt.subplots(4, 2, figsize=(12, 12), sharex=True)
    for k, o in enumerate(names):
        ax = axs.flat[k]
        scale = 1.0 / bnd[k] if "tyre" in o else 1.0
        if "force" not in o:
            ax.plot(t, traces["passive"]["z"][:, k] * scale, color="k", ls=":", label="passive")
        for i, tau in enumerate(traces["delays"]):
            ax.plot(t, traces["main"]["z"][i, :, k] * scale, color=colour,
                    ls=_DELAY_LS[i % 4], lw=1.5 if i == 0 else 1.1,
                    label=f"RSFC, tau = {tau * 1e3:.0f} ms")
        name, unit = _LABELS[o]
        ax.set_ylabel(f"{name} [{unit}]", fontsize=8)
        if "force" in o:
            for s in (1, -1):
                ax.axhline(s * cfg["sim"]["u_max"], color="r", lw=0.6,
                           label="u_max" if s == 1 else None)
        if "tyre" in o:
            for s in (1, -1):
                ax.axhline(s, color="r", lw=0.6, label="F_radio = 1" if s == 1 else None)
        ax.grid(True, lw=0.3)
        ax.legend(fontsize=6, loc="upper right")
    for ax in axs[-1]:
        ax.set_xlabel("time t [s]")
    b = cfg["bump"]
    fig.suptitle(f"Figs. 3-4: bump h = {b['height']} m, l = {b['length']} m, "
                 f"v = {b['speed']} m/s from t = {b['start']} s ({traces['main_name']})",
                 fontsize=10)
    return common.save_figure(fig, out_dir / "bump_response.png")


def _fig_road(road, cfg, out_dir):
    import matplotlib.pyplot as plt

    taus = road["taus"] * 1e3
    margins = road["margins"]  # exact, worst of the three masses [s]
    fig, axs = plt.subplots(2, 3, figsize=(13, 7), sharex=True)
    for ax, o in zip(axs.flat, OUTPUTS):
        for name, ratios in road["ratios"].items():
            r, div = ratios[o][0], road["diverged"][name][0]
            r = np.where(div, np.nan, r)
            c = _colour(name)
            ax.fill_between(taus, np.nanmin(r, 1), np.nanmax(r, 1), color=c, alpha=0.15, lw=0)
            mg = margins.get(name, np.inf)
            ax.plot(taus, np.nanmean(r, 1), "o-", ms=2.5, color=c, lw=1.2,
                    label=name + (" (no delay margin)" if np.isinf(mg)
                                  else f" (delay margin {mg * 1e3:.0f} ms)"))
            if mg <= taus[-1] / 1e3:
                ax.axvline(mg * 1e3, color=c, ls="--", lw=0.8)
        ax.axhline(1.0, color="k", lw=0.7)
        ax.axvline(120, color="r", ls=":", lw=0.8, label="paper: unstable near 0.12 s")
        name, _ = _LABELS[o]
        ax.set_title(name, fontsize=9)
        ax.set_ylabel("J(tau) / J_passive [-]", fontsize=8)
        ax.grid(True, lw=0.3)
    for ax in axs[-1]:
        ax.set_xlabel("input delay tau [ms]")
    axs.flat[0].legend(fontsize=6)
    rc = cfg["road"]
    fig.suptitle(f"Figs. 5-8: RMS ratios, ISO class {rc['road_class']} road at "
                 f"{rc['speed'] * 3.6:.0f} km/h, u_max = {cfg['sim']['u_max']:.0f} N; "
                 f"line = mean, band = min-max over {road['ms'].size} sampled m_s; "
                 "dashed vertical: exact delay margin (worst m_s)", fontsize=9)
    return common.save_figure(fig, out_dir / "rms_ratios.png")


# --------------------------------------------------------------------------------------


# the experiment, as stages (STAGES): plant -> designs -> bump -> road -> figures -> results;
# each timed stage's output carries its CPU seconds for ``timing_seconds`` ([wall, cpu])


@dataclasses.dataclass(frozen=True)
class PlantInfo:
    """``results["plant"]``: the half car, its 1/ms uncertainty and the passive car's
    largest H-inf norm over the three masses."""

    entry: dict
    cpu_s: float


@dataclasses.dataclass(frozen=True)
class Designs:
    """Every certified design (``designs[]`` entries, before the bump checks are added),
    the paper-point method comparison, the largest-tau_bar search (``None`` when off) and
    the index of the main design (the smallest minimum gamma)."""

    entries: tuple
    comparison: dict
    tau_info: dict | None
    main_index: int
    cpu_s: float

    @property
    def main(self) -> dict:
        return self.entries[self.main_index]


@dataclasses.dataclass(frozen=True)
class BumpRuns:
    """Bump scenarios (one per configured delay), the traces of the passive car and the
    main design for Figs. 3-4, and per design the gen.-H2 bump check's ``verified`` keys."""

    scenarios: tuple
    traces: dict
    verified: dict
    cpu_s: float


@dataclasses.dataclass(frozen=True)
class RoadSweep:
    """Random-road scenarios (one per gain) and the sweep arrays of :func:`_road`."""

    scenarios: tuple
    sweep: dict
    cpu_s: float


@dataclasses.dataclass(frozen=True)
class Figures:
    names: tuple
    cpu_s: float


def plant_info(cfg) -> PlantInfo:
    """Stage ``plant``."""
    c0 = time.process_time()
    pl = _plant(cfg)
    mss = _masses(cfg)
    entry = {"model": "half_car", "params": cfg["plant"],
             "output_names": list(pl.output_names), "bounds": np.asarray(pl.bounds).tolist(),
             "uncertainty": {"kind": "norm-bounded 1/ms", **cfg["uncertainty"],
                             "ms_range": [mss[0], mss[2]]},
             "passive_hinf_norm_max_over_ms": dm.robust_passive_norm(cfg["plant"], masses=mss)}
    return PlantInfo(entry, time.process_time() - c0)


def design_all(cfg, progress) -> Designs:
    """Stage ``designs`` (:func:`_designs`; it reports its own progress steps)."""
    c0 = time.process_time()
    entries, comparison, tau_info, main = _designs(cfg, progress)
    i = next(k for k, e in enumerate(entries) if e is main)
    return Designs(tuple(entries), comparison, tau_info, i, time.process_time() - c0)


def bump_all(cfg, designs: Designs) -> BumpRuns:
    """Stage ``bump`` (:func:`_bump` on copies of the designs: the ``verified`` keys it adds
    are returned, the designs stage's output stays as it was checkpointed)."""
    c0 = time.process_time()
    entries = copy.deepcopy(list(designs.entries))
    scen, traces = _bump(cfg, entries, entries[designs.main_index])
    added = {e["name"]: {k: v for k, v in e["verified"].items() if k not in e0["verified"]}
             for e, e0 in zip(entries, designs.entries)}
    return BumpRuns(tuple(scen), traces, added, time.process_time() - c0)


def road_all(cfg, designs: Designs) -> RoadSweep:
    """Stage ``road``: every design (the main one first) and, as a reference only, the
    paper's printed |K| read as all entries negative (docs/reproduction.md)."""
    c0 = time.process_time()
    main = designs.main
    gains = {main["name"]: main["gain"], **{e["name"]: e["gain"] for e in designs.entries},
             "printed_K_all_negative": -PAPER_ABS_K}
    scen, road = _road(cfg, gains)
    return RoadSweep(tuple(scen), road, time.process_time() - c0)


def figures_all(cfg, out_dir, designs: Designs, bump: BumpRuns, road: RoadSweep) -> Figures:
    """Stage ``figures``: Fig. 2 (frequency response), Figs. 3-4 (bump), Figs. 5-8 (road)."""
    from pathlib import Path

    c0 = time.process_time()
    out_dir = Path(out_dir)
    names = (_fig_freq(cfg, designs.main, out_dir), _fig_bump(bump.traces, cfg, out_dir),
             _fig_road(road.sweep, cfg, out_dir))
    return Figures(names, time.process_time() - c0)


def _printed_gain_margins(cfg) -> dict:
    """Delay margin [s] of the printed |K| read as all-negative, on P1 and P2 (kr = 16 kN/m);
    ``None`` where that loop is unstable at tau = 0."""
    pp = {}
    for label, params in (("P1", cfg["plant"]), ("P2", {**cfg["plant"], "kr": 16000.0})):
        m = dm.physical_matrices(params, uncertain_output=False)
        try:
            pp[label] = float(an.delay_margin(m["A"], m["B2"], -PAPER_ABS_K))
        except ValueError:
            pp[label] = None
    return pp


def _reported(cfg) -> dict:
    """The paper's numbers, also under the names of the designs made at its point."""
    rep = {
        "rsfc_paper_point": {"hinf_gamma": 28.2843, "gamma2": 26.4537, "tau_bar": 0.02,
                             "abs_gain": PAPER_ABS_K.tolist(),
                             "gain_note": "printed |K| (signs lost in the scrape), SI",
                             "instability_near_tau": 0.12,
                             "rms_ratios_below_1_for_tau_below": 0.12},
        "printed_gain_all_negative_delay_margin": _printed_gain_margins(cfg),
    }
    for m in ("ccl", "eta"):
        rep[f"rsfc_paper_point_{m}"] = rep["rsfc_paper_point"]
    return rep


def assemble(cfg, plant: PlantInfo, designs: Designs, bump: BumpRuns, road: RoadSweep,
             figures: Figures) -> dict:
    """Stage ``results``: the results dict (docs/results.md); ``timing_seconds`` and
    ``run_seconds`` are filled in by :func:`run`."""
    res = common.results_skeleton(NAME, PAPER, quick=cfg.get("quick", False),
                                  seed=cfg.get("seed", 0))
    res["plant"] = plant.entry
    entries = copy.deepcopy(list(designs.entries))
    for e in entries:
        e["verified"].update(bump.verified[e["name"]])
    res["designs"] = records.design_entries(entries)
    res["method_comparison"] = designs.comparison
    res["max_tau_bar"] = designs.tau_info
    res["scenarios"] = records.scenario_entries(list(bump.scenarios) + list(road.scenarios))
    res["reported"] = _reported(cfg)
    res["figures"] = list(figures.names)
    res["main_design"] = designs.main["name"]
    res["targets"] = _targets(res)
    res["timing_seconds"] = {}
    res["run_seconds"] = None
    return res


STAGES = [
    common.Stage("plant", plant_info),
    common.Stage("designs", design_all, units=lambda cfg: (
        2 + len(cfg["design"]["min_gamma_methods"]) + int(bool(cfg["design"]["tau_search"])))),
    common.Stage("bump", bump_all, units=1),
    common.Stage("road", road_all, units=1),
    common.Stage("figures", figures_all, units=1),
    common.Stage("results", assemble, units=1, timed=False),
]
TIMED = ("designs", "bump", "road", "figures")  # the stages in timing_seconds


def run(cfg: dict, out_dir, *, progress=None, resume: bool = False) -> dict:
    """Seed 000 (:data:`STAGES`); ``resume`` reuses the stages an interrupted run with the
    same settings finished (:func:`common.run_stages`). ``timing_seconds`` holds ``[wall,
    cpu]`` seconds of each stage of :data:`TIMED` that ran (not those reused)."""
    warnings.filterwarnings("ignore", message="Solution may be inaccurate")
    out, timings = common.run_stages(STAGES, cfg, out_dir, progress=progress, resume=resume)
    res = out["results"]
    res["timing_seconds"] = {k: [timings[k], out[k].cpu_s] for k in TIMED if k in timings}
    res["run_seconds"] = timings["total"]
    return res


def _targets(res):
    ok_h = all(e["verified"]["delayed_hinf_norm"] < e["certified"]["hinf_gamma"]
               for e in res["designs"])
    roads_ = {s["design"]: s["metrics"][s["design"]] for s in res["scenarios"]
              if s["name"].startswith("random_road")}
    # every CCL attempt (the design itself and every step of the gamma / tau_bar searches)
    its, secs = [], []
    for e in res["designs"]:
        if e["solver"]["method"] == "ccl":
            its.append(e["solver"]["ccl_iterations"])
            for a in e.get("search") or []:
                its.append(a["iterations"])
        secs.append(e["solver"]["max_lmi_solve_seconds"])
        secs += [a.get("max_lmi_seconds") for a in e.get("search") or []]
    secs = [s for s in secs if s is not None and np.isfinite(s)]
    main = res["main_design"]
    return {"verified_hinf_below_certified_all_designs": ok_h,
            "rms_ratios_below_1_at_tau_le_20ms": {k: v["all_six_below_1_at_tau_le_20ms"]
                                                  for k, v in roads_.items()},
            "rms_ratios_below_1_at_tau_le_20ms_main": roads_[main][
                "all_six_below_1_at_tau_le_20ms"],
            "max_ccl_iterations_per_gamma": max(its) if its else None,
            "ccl_iterations_le_30": bool(its) and max(its) <= 30,
            "max_lmi_solve_seconds": max(secs) if secs else None,
            "lmi_solve_under_5s": bool(secs) and max(secs) < 5.0}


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


# ---- refinement case (tune_vs_lmi)
# Seed 000's case for jaxsusp.experiments.tune_vs_lmi: the Theorem-1 gain by CCL (tau_bar =
# 20 ms, gamma = 12 below the passive norm 14.5, so the control acts) refined on sampled
# masses, input delays and roads.

import functools as _functools  # noqa: E402  (the section's own cache of Theorem 1's data)


def _refinement_lmi_design(settings):
    """``delay_mixed.synthesize`` by CCL at ``settings["halfcar_tau_bar"]`` [s],
    ``settings["halfcar_gamma"]`` and the paper's ``gamma2``; raises if infeasible."""
    from jaxsusp.synthesis import delay_mixed as _dm

    r = _dm.synthesize(tau_bar=settings["halfcar_tau_bar"], gamma=settings["halfcar_gamma"],
                       gamma2=_dm.PAPER["gamma2"], method="ccl",
                       max_iter=int(settings["halfcar_max_iter"]))
    if not r.feasible:
        raise RuntimeError(f"seed 000 LMI design failed at gamma = "
                           f"{settings['halfcar_gamma']}: {r.status}")
    return r.design


def _refinement_verify(cfg, K, design) -> dict:
    """Delayed-loop H-inf norm, delay margin [s] and the gamma2 check of gain ``K``
    (``delay_mixed.verify`` at the certified ``tau_bar``, ``cfg["verify"]`` grid sizes)."""
    import numpy as _np

    from jaxsusp.synthesis import delay_mixed as _dm

    c = design.certified
    v = _dm.verify(None, _np.asarray(K, float), tau_bar=c["tau_bar"], gamma=c["hinf_gamma"],
                   gamma2=c["gamma2"], n_tau=int(cfg["verify"]["n_tau"]),
                   n_omega=int(cfg["verify"]["n_omega"]))
    return {"hinf_norm": v["delayed_hinf_norm"], "delay_margin": v["delay_margin"],
            "energy_to_peak_tau0": v["energy_to_peak_tau0"],
            "certified_gamma": c["hinf_gamma"], "certified_gamma2": c["gamma2"],
            "certified_gamma_holds": bool(v["hinf_ok"] and v["gamma2_ok_tau0"]),
            "note": "max over ms in {454.5, 500, 555.6} kg and tau in [0, tau_bar] of the "
                    "delayed-loop H-inf norm [z_c'', phi''] <- road velocities (frequency "
                    "sweep); gamma2 checked at tau = 0 (energy-to-peak gramian); delay "
                    "margin: min over the three masses"}


def _refinement_certify(K, design):
    """Theorem 1 with ``K`` fixed (:func:`jaxsusp.synthesis.fixed_gain.delay_mixed_fixed_gain`,
    the CCL driver's analysis LMI) at the design's ``hinf_gamma`` (times ``1 +``
    :data:`~jaxsusp.experiments.refinement_case.CERTIFY_LEVEL_TOL`), its ``tau_bar`` [s]
    and mass range; certified only when the smallest ``gamma2`` found there is within the
    design's own ``gamma2`` (same tolerance): the same peak bounds for the same road energy.
    ``K`` ``(2, 8)`` [SI]."""
    from jaxsusp.experiments import refinement_case as _rc
    from jaxsusp.synthesis import fixed_gain as _fg

    c = design.certified
    cert = _fg.delay_mixed_fixed_gain(K, gamma=_rc.certify_level(c["hinf_gamma"]),
                                      tau_bar=c["tau_bar"], data=_refinement_problem_data())
    g2 = cert.bounds.get("gamma2")
    if cert and g2 > _rc.certify_level(c["gamma2"]):
        return _rc.refuse(cert, f"gamma2 = {g2:.6g} above the design's {c['gamma2']:.6g}: "
                                "the peak bounds would hold for less road energy")
    return cert


@_functools.lru_cache(maxsize=1)
def _refinement_problem_data():
    """Theorem 1's data at the paper's parameters and mass spread (cached: every
    certification of a bisection uses it)."""
    from jaxsusp.synthesis import delay_mixed as _dm

    return _dm.problem_data()


def _refinement_case():
    from jaxsusp.experiments.refinement_case import RefinementCase

    return RefinementCase(
        name="halfcar_mixed_delay",
        data={"seed_id": "000", "preset": "halfcar_liu2020", "lmi": "rsfc_ccl",
              "paper": "Liu, Pang, Yao (Processes 2020), seed 000",
              "ms": [500 / 1.1, 500 / 0.9], "delay": [0.0, 0.02],
              "bump": {"height": [0.03, 0.06], "length": 5.0, "speed": [8.0, 12.0]},
              "roads": [["B", [10.0, 20.0]], ["C", [5.0, 10.0]]],
              # pitch enters too: body acceleration alone traded +40 % RMS pitch acceleration
              "weights": {"body_acc": 1.0, "pitch_acc": 0.5},
              "constraints": ["defl_front", "defl_rear", "tyre_load_front", "tyre_load_rear",
                              "force_front", "force_rear"],
              "paper_bump": "halfcar_mixed_delay"},
        lmi_design=_refinement_lmi_design, verify=_refinement_verify,
        certify=_refinement_certify)


REFINEMENT_CASE = _refinement_case()
"""Seed 000's :class:`jaxsusp.experiments.refinement_case.RefinementCase`."""
