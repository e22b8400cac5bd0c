"""Seed 002: reliable T-S fuzzy H-inf control of an in-wheel-motor quarter car.

Shao, Naghdy & Du, Mechanical Systems and Signal Processing (2016); paper vs ours in
docs/reproduction.md; LMIs in :mod:`jaxsusp.synthesis.hinf`.

What runs (``default_config``):

1. The paper's three designs at its parameters (Table 1, ms range 238-442 kg, all four hard
   constraints as peak LMIs, ``rho = 0.9435``: the value at which Corollary 3 gives the
   paper's conventional gamma 8.875): conventional H-inf at 340 kg (Corollary 3), fuzzy H-inf
   over [238, 442] kg (Corollary 2), reliable fuzzy H-inf with M_a in [0.1, 1] (Theorem 1,
   Lemma 1). The same three again without the tyre-load row and with ``rho = 2.584`` (the
   rho at which that set gives 8.875), designs ``*_no_tyre``: the constraint set the paper
   appears to have used (its reliable gamma, gains, Table 2 and Fig. 9 come out close; see
   ``docs/reproduction.md``). The paper's printed gains are evaluated too, as designs
   ``paper_Kc``, ``paper_Kf`` and ``paper_Krf`` (certified ``{}``).
2. Independent verification of every design (:mod:`jaxsusp.synthesis.analysis`): closed-loop H-inf
   norm over a mass grid (and an effectiveness grid), energy-to-peak gains, delay margins,
   stability at the (ms, M_a) vertices; the certificate's largest LMI eigenvalue.
3. Bump (eq. 54) at ms = 238, 340, 442 kg and 0/30/60/90 % thrust loss for every design, with
   the 3000 N saturation of the commanded force (the fault scales what the actuator delivers);
   figures as in the paper's Figs. 6-8, 11. ``bump_hard_constraints``: every hard peak ratio
   per case. ``bump_certificate_scope``: the peak certificates hold only for road energies
   ``||w||_2^2 < rho / gamma^2``; this records that energy level per design, the bump's
   energy (about 15 times larger than any design of these LMIs can certify: a Corollary-3
   solve at large rho), and checks the bound the certificate does give for any input,
   ``|z2_q| / b_q <= gamma / sqrt(rho) ||w||_2``, on the covered, unsaturated cases.
4. Random road: white-noise road velocity (stated convention below) at 340 kg, every design at
   the four fault levels (Table 2, Table 3 analogue), raw and relative to passive, plus the
   analytic stationary RMS from the H2 norm; time histories as the paper's Figs. 12-14.
5. Fig. 9: closed-loop H-inf norm versus ms for Kf and Krf at each thrust loss (dense batch,
   :func:`jaxsusp.metrics.closed_loop_frequency_response`), cross-checked by Hamiltonian
   bisection at a few points. Frequency responses passive / Kc / Kf (Fig. 5).
6. Monte Carlo over sampled (ms, M_a, road seed): ISO 8608 class-C road at 30 km/h, alone and
   with the paper's bump on top; worst constraint ratios and the fraction of samples within
   every hard constraint, per design.

Random-road noise convention (``random_road`` scenarios): the road velocity ``w = xg'`` is
white noise of constant one-sided PSD ``S1`` [(m/s)^2/Hz] (``S1 = 1``: "unit spectral
density"), sampled as i.i.d. ``w_k ~ N(0, S1 / (2 dt))`` held over each step of ``dt``
(``jax.random.normal(jax.random.fold_in(jax.random.key(seed), 2), (n_steps,))``). The
stationary RMS of an output is then ``sqrt(S1 / 2) ||G||_2``. The paper's Table 2 matches
``0.05 ||G||_2`` (passive and both printed gains, within 10 %), i.e. ``S1 = 0.005``: the
``random_road_paper_scale`` scenarios use that intensity with the 3000 N saturation; the unit
intensity runs without saturation (its commanded force is about 11 kN RMS).
"""
from __future__ import annotations

import dataclasses
import functools
import time
import warnings
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

from jaxsusp.experiments import common, config, records
from jaxsusp import controllers, metrics, montecarlo, presets, roads
from jaxsusp.simulate import simulate
from jaxsusp.synthesis import analysis as an
from jaxsusp.synthesis import hinf

NAME = "iwm_reliable_fuzzy"
PAPER = ("Shao, Naghdy, Du, \"Reliable fuzzy H-inf control for active suspension of in-wheel "
         "motor driven electric vehicles with dynamic damping\", Mechanical Systems and Signal "
         "Processing, 2016")
PRESET = "iwm_shao2016"
G = 9.81

# the paper's printed gains, u = K x, SI
PAPER_KC = 1e4 * np.array([[-1.649, 0.092, -2.448, -0.052, 0.329, 0.113]])
PAPER_KF = 1e4 * np.array([[-1.294, 0.237, -2.236, -0.038, -0.230, 0.111]])
PAPER_KRF = 1e4 * np.array([[-0.386, 0.994, -2.094, -0.041, -1.540, 0.130]])
FAULT_LOSS = (0, 30, 60, 90)  # percent thrust loss
TABLE2 = {  # paper Table 2, RMS under the random road
    "passive": {"rms_body_acc": 2.413, "rms_motor_acc": 17.124, "rms_defl_ratio": 0.167,
                "rms_tyre_load_ratio": 0.468, "rms_motor_force_ratio": 0.402,
                "rms_force_ratio": None},
    "conventional_hinf": {"rms_body_acc": 0.987, "rms_motor_acc": 23.938,
                          "rms_defl_ratio": 0.174, "rms_tyre_load_ratio": 0.556,
                          "rms_motor_force_ratio": 0.294, "rms_force_ratio": 0.283},
    "fuzzy_hinf": {"rms_body_acc": 0.865, "rms_motor_acc": 23.839, "rms_defl_ratio": 0.177,
                   "rms_tyre_load_ratio": 0.550, "rms_motor_force_ratio": 0.295,
                   "rms_force_ratio": 0.278},
}
TABLE2_KEYS = tuple(TABLE2["passive"])
HARD = ("defl", "motor_force", "tyre_load", "force")  # outputs with a hard peak bound
# one compilation per shape instead of one per primitive in eager mode (about 4 s saved each)
_freq_resp = jax.jit(metrics.closed_loop_frequency_response, static_argnames=("outputs",))
# design -> the paper's printed counterpart
PAPER_OF = {"conventional_hinf": "paper_Kc", "fuzzy_hinf": "paper_Kf",
            "reliable_fuzzy_hinf": "paper_Krf"}
# the same three designs with the constraint set the paper appears to have used (no tyre row)
NT = "_no_tyre"
PAPER_OF.update({k + NT: v for k, v in list(PAPER_OF.items())})
COLORS = {"passive": "k", "conventional_hinf": "C0", "fuzzy_hinf": "C1",
          "reliable_fuzzy_hinf": "C2", "paper_Kc": "C3", "paper_Kf": "C4", "paper_Krf": "C5",
          "conventional_hinf_no_tyre": "C6", "fuzzy_hinf_no_tyre": "C8",
          "reliable_fuzzy_hinf_no_tyre": "C9"}


def _kind(name: str) -> str:
    """What a design's certificate covers: 'conventional' (ms = 340 kg, healthy actuator),
    'fuzzy' (ms range, healthy) or 'reliable' (ms range x effectiveness range)."""
    if "reliable" in name or name == "paper_Krf":
        return "reliable"
    if "fuzzy" in name or name == "paper_Kf":
        return "fuzzy"
    return "conventional"
LINESTYLES = {1.0: "-", 0.7: "--", 0.4: "-.", 0.1: ":"}
UNITS = {"body_acc": "m/s$^2$", "defl": "m", "motor_force": "N", "tyre_load": "N",
         "force": "N", "motor_acc": "m/s$^2$"}
LABELS = {"body_acc": "body acceleration", "defl": "suspension deflection",
          "motor_force": "motor dynamic force", "tyre_load": "tyre dynamic force",
          "force": "actuator force (delivered)", "motor_acc": "motor acceleration"}


def default_config(quick: bool) -> dict:
    p = {k: float(v) for k, v in presets.PRESETS[PRESET].params.items()}
    return {
        "plant": p,
        "ms_range": [238.0, 442.0],
        "design": {"rho": 0.9435, "effectiveness": [0.1, 1.0], "relaxation": "all_pairs",
                   "fault_model": "lemma1",
                   # the paper's apparent set: no tyre-load row; rho solved so that
                   # Corollary 3 gives 8.875 with it (docs/reproduction.md, seed 002)
                   "no_tyre": {"rho": 2.584, "peak_outputs": ["defl", "motor_force", "force"]}},
        "faults": [1.0, 0.7, 0.4, 0.1],
        "sim": {"dt": 1e-3, "u_max": 3000.0, "save_every": 5, "chunk": 32 if quick else 256},
        "bump": {"height": 0.1, "length": 2.0, "speed": 30.0 / 3.6, "start": 0.5,
                 "horizon": 3.0, "masses": [238.0, 340.0, 442.0]},
        "random_road": {"ms": 340.0, "horizon": 3.0 if quick else 20.0, "psd_unit": 1.0,
                        "psd_paper": 0.005},
        "schedule": {"n": 21},
        "scope": {"rho": 1000.0},
        "verify": {"n_mass": 21 if quick else 201, "n_eff": 4 if quick else 10},
        "fig9": {"n_mass": 40 if quick else 200, "n_omega": 600 if quick else 3000,
                 "omega_min": 0.5, "omega_max": 2000.0, "n_check": 3},
        "freq": {"n_omega": 400 if quick else 1500},
        "mc": {"n": 32 if quick else 1000, "road_class": "C", "speed": 30.0 / 3.6,
               "horizon": 3.0, "bump_start": 1.0, "method": "euler", "init": "stationary"},
    }


CONFIG_SPEC = {
    "design.no_tyre.peak_outputs": config.S(
        what="damper-motor quarter-car output", nonempty=True,
        choices=("body_acc", "defl", "motor_force", "tyre_load", "force", "motor_acc")),
    "scope.rho": config.S("(0, 1e9]", "", "LMI bound"),
    "fig9.n_check": config.S("[1, 1e4]", "", "count"),
}


def validate_config(cfg: dict) -> None:
    """Cross-key ranges: the fuzzy rules only cover ``ms_range`` (the library refuses masses
    outside it, but only after the LMI solves), and every event must fall inside its record."""
    config.check_within(cfg, "plant.ms", "ms_range", unit="kg")
    config.check_within(cfg, "bump.masses", "ms_range", unit="kg")
    config.check_within(cfg, "random_road.ms", "ms_range", unit="kg")
    for h in ("bump.horizon", "random_road.horizon", "mc.horizon"):
        config.check_steps(cfg, "sim.dt", h)
    config.check_before(cfg, "bump.start", "bump.horizon")
    config.check_before(cfg, "mc.bump_start", "mc.horizon")
    config.check_order(cfg, "fig9.omega_min", "fig9.omega_max")


def n_units(cfg) -> int:
    """Progress steps of :func:`run` (the CLI's bar): one per stage that reports one."""
    return common.n_stage_units(STAGES, cfg)


# --------------------------------------------------------------------------------------
# plants and gains


def _plant(cfg, ms=None):
    p = dict(cfg["plant"])
    if ms is not None:
        p["ms"] = jnp.asarray(ms, dtype=float)
    return presets.build(PRESET, **p)


def _np_plant(cfg, ms):
    return hinf.plant_arrays(_plant(cfg, float(ms)))


def _np_plants(cfg, ms) -> list[dict]:
    """NumPy matrices of the plants at masses ``ms`` ``(N,)``: one batched build (one
    jax -> numpy transfer per matrix instead of one per mass)."""
    b = _plant(cfg, np.asarray(ms, float))
    arr = {k: np.asarray(getattr(b, k), np.float64)
           for k in ("A", "B_u", "B_w", "C_z", "D_zu", "D_zw", "bounds")}
    return [{k: v[i] for k, v in arr.items()} for i in range(len(ms))]


class Controller:
    """A design as a function of the (frozen) sprung mass: ``gains(ms) -> (N, 1, 6)``."""

    def __init__(self, name, design=None, gain=None, ms_range=(238.0, 442.0)):
        self.name, self.design, self.ms_range = name, design, tuple(ms_range)
        self.fixed = None if design is not None and design.rule_Q is not None else (
            np.asarray(gain if gain is not None else design.gain, float))

    def gains(self, ms) -> np.ndarray:
        ms = np.atleast_1d(np.asarray(ms, float))
        if self.fixed is not None:
            return np.broadcast_to(self.fixed, ms.shape + self.fixed.shape).copy()
        mu = hinf.mass_memberships(ms, self.ms_range)  # (N, 2)
        Q = np.einsum("nr,rij->nij", mu, np.asarray(self.design.rule_Q))
        Y = np.einsum("nr,rij->nij", mu, np.asarray(self.design.rule_Y))
        return np.swapaxes(np.linalg.solve(np.swapaxes(Q, 1, 2), np.swapaxes(Y, 1, 2)), 1, 2)


FULL_PEAKS = ("defl", "motor_force", "tyre_load", "force")  # every finite plant bound


def _timed(fn, *args, **kwargs):
    """``(fn(*args, **kwargs), its wall time [s])``."""
    t0 = time.perf_counter()
    out = fn(*args, **kwargs)
    return out, time.perf_counter() - t0


def _designs(cfg):
    """Our six LMI designs, then the printed gains: ``(name -> Controller, name -> solve wall
    time [s] with setup)``."""
    dc, rng = cfg["design"], tuple(cfg["ms_range"])
    rules = _plant(cfg, np.asarray(rng))
    nom = hinf.mass_memberships(cfg["plant"]["ms"], rng)
    fuzzy = {"relaxation": dc["relaxation"], "nominal_memberships": nom}
    reliable = {"effectiveness": tuple(dc["effectiveness"]), "fault_model": dc["fault_model"]}
    t, ds = {}, []
    # full constraint set (all four peak rows, the plant's finite bounds), then the paper's
    # apparent set; an inactive row is recorded in certified["peak_active"], not warned about
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", hinf.InactivePeakConstraintWarning)
        for suffix, rho, peaks in (("", float(dc["rho"]), list(FULL_PEAKS)),
                                   (NT, float(dc["no_tyre"]["rho"]),
                                    list(dc["no_tyre"]["peak_outputs"]))):
            kw = {"rho": rho, "peak_outputs": peaks}
            for name, solve in (
                    ("conventional_hinf", lambda n: hinf.hinf_state_feedback(
                        _plant(cfg), name=n, **kw)),
                    ("fuzzy_hinf", lambda n: hinf.fuzzy_hinf_state_feedback(
                        rules, name=n, **fuzzy, **kw)),
                    ("reliable_fuzzy_hinf", lambda n: hinf.reliable_fuzzy_hinf_state_feedback(
                        rules, name=n, **reliable, **fuzzy, **kw))):
                d, t[name + suffix] = _timed(solve, name + suffix)
                ds.append(d)
    ctrls = {d.name: Controller(d.name, d, ms_range=rng) for d in ds}
    ctrls["paper_Kc"] = Controller("paper_Kc", gain=PAPER_KC)
    ctrls["paper_Kf"] = Controller("paper_Kf", gain=PAPER_KF)
    ctrls["paper_Krf"] = Controller("paper_Krf", gain=PAPER_KRF)
    return ctrls, t


# --------------------------------------------------------------------------------------
# verification (numpy / scipy, independent of the LMI code path)


def _verify(cfg, c: Controller, wall_s=None) -> dict:
    vc, rng = cfg["verify"], cfg["ms_range"]
    ms_grid = np.unique(np.concatenate([np.linspace(rng[0], rng[1], int(vc["n_mass"])),
                                        [cfg["plant"]["ms"]]]))
    eff_lo, eff_hi = cfg["design"]["effectiveness"]
    reliable = _kind(c.name) == "reliable"
    effs = np.linspace(eff_lo, eff_hi, int(vc["n_eff"])) if reliable else np.array([1.0])
    point = _kind(c.name) == "conventional"  # designed for 340 kg only
    if point:
        ms_grid_c = np.array([cfg["plant"]["ms"]])
    else:
        ms_grid_c = ms_grid
    out: dict = {}
    Ks = c.gains(ms_grid)
    norms = np.full((len(ms_grid), len(effs)), np.inf)
    e2p = {o: np.zeros((len(ms_grid), len(effs))) for o in HARD}
    names = _plant(cfg).output_names
    for i, pa in enumerate(_np_plants(cfg, ms_grid)):
        for j, e in enumerate(effs):
            A = pa["A"] + e * pa["B_u"] @ Ks[i]
            C = pa["C_z"] + e * pa["D_zu"] @ Ks[i]
            if not an.is_hurwitz(A):
                continue
            norms[i, j] = an.hinf_norm(A, pa["B_w"], C[[0]], pa["D_zw"][[0]])
            g = an.energy_to_peak(A, pa["B_w"], C)
            for o in HARD:
                k = names.index(o)
                # tyre bound of the design: the tightest over the range (at ms_min)
                b = (rng[0] + cfg["plant"]["mu"] + cfg["plant"]["md"]) * G if o == "tyre_load" \
                    and not point else float(pa["bounds"][k])
                e2p[o][i, j] = float(np.ravel(g)[k]) / b
    sel = np.isin(ms_grid, ms_grid_c)
    out["hinf_norm"] = float(np.max(norms[sel]))
    out["hinf_norm_grid"] = {"ms": ms_grid[sel].tolist(), "effectiveness": effs.tolist(),
                             "n_points": int(norms[sel].size)}
    out["hinf_norm_max_over_ms_range"] = float(np.max(norms))
    out["hinf_norm_domain"] = ("ms = 340 kg (design point)" if point else
                               "ms grid over the range" + (" x effectiveness grid"
                                                           if reliable else ""))
    if reliable:
        out["hinf_norm_healthy"] = float(np.max(norms[sel][:, -1]))
    i, j = np.unravel_index(np.argmax(np.where(sel[:, None], norms, -np.inf)), norms.shape)
    out["hinf_norm_argmax"] = {"ms": float(ms_grid[i]), "effectiveness": float(effs[j])}
    out["energy_to_peak_over_bound_max"] = {o: float(np.max(v[sel])) for o, v in e2p.items()}
    cert = c.design.certified if c.design is not None else {}
    if c.design is not None:
        out["max_lmi_eig"] = float(c.design.certificate.verify())
        out["hinf_below_certified"] = bool(out["hinf_norm"] < cert["hinf_gamma"])
        bnd = cert["energy_to_peak_bound"]
        out["energy_to_peak_below_certified"] = bool(all(
            out["energy_to_peak_over_bound_max"][o] * cert["peak_bounds"][o] < bnd[o]
            for o in bnd))
    # delay margins at the nominal point and at the mass extremes (healthy actuator)
    dm = {}
    for ms in (rng[0], cfg["plant"]["ms"], rng[1]):
        pa = _np_plant(cfg, ms)
        try:
            dm[f"{ms:g}"] = float(an.delay_margin(pa["A"], pa["B_u"], c.gains(ms)[0]))
        except ValueError:
            dm[f"{ms:g}"] = 0.0
    out["delay_margin"] = dm[f"{cfg['plant']['ms']:g}"]
    out["delay_margin_by_ms"] = dm
    # closed-loop stability at the (ms, M_a) vertices
    st, absc = {}, {}
    for ms in rng:
        pa = _np_plant(cfg, ms)
        for e in (eff_lo, eff_hi):
            ev = np.linalg.eigvals(pa["A"] + e * pa["B_u"] @ c.gains(ms)[0])
            st[f"ms={ms:g},Ma={e:g}"] = bool(np.max(ev.real) < 0)
            absc[f"ms={ms:g},Ma={e:g}"] = float(np.max(ev.real))
    out["stable_at_vertices"] = st
    out["spectral_abscissa_at_vertices"] = absc
    if wall_s is not None:
        out["seconds"] = time.perf_counter() - wall_s
    return out


def _design_entry(cfg, c: Controller, ver: dict) -> dict:
    """``designs[]`` entry (docs/results.md) of ``c`` with its verification ``ver``."""
    rng = cfg["ms_range"]
    if c.design is None:
        e = {"name": c.name, "structure": "state_feedback", "gain": c.fixed.tolist(),
             "rule_gains": None, "certified": {}, "solver": None,
             "source": "printed in the paper"}
        if c.name == "paper_Krf":
            e["effective_gains"] = {f"loss_{l}pct": (c.fixed * (1 - l / 100)).tolist()
                                    for l in FAULT_LOSS}
            e["note"] = ("the paper prints the effective gains M_a K at 0/30/60/90 % loss; "
                         "the controller is K (0 % loss), the actuator delivers M_a K x")
        e["verified"] = ver
        return records.DesignRecord.of(e).to_json()
    d = c.design
    e = d.to_dict()
    e["certified"] = dict(d.certified)
    e["solver"]["max_lmi_eig"] = d.certificate.max_lmi_eig
    if d.rule_Q is not None:
        e["certified"]["ms_range"] = list(rng)
        e["rule_gains"] = [{"params": {"ms": float(m)}, "premise": {"inv_ms": 1.0 / m},
                            "gain": np.asarray(K).tolist()}
                           for m, K in zip(rng, d.rule_gains)]
        e["rule_matrices"] = [{"params": {"ms": float(m)}, "Q": np.asarray(Q).tolist(),
                               "Y": np.asarray(Y).tolist()}
                              for m, Q, Y in zip(rng, d.rule_Q, d.rule_Y)]
        e["premise"] = {"variable": "1/ms", "range_ms": list(rng),
                        "memberships": "M_light = (1/ms - 1/ms_max)/(1/ms_min - 1/ms_max) "
                                       "(rule at ms_min), M_heavy = 1 - M_light",
                        "gain_law": "K(ms) = (sum_j M_j Y_j)(sum_j M_j Q_j)^-1 (eq. 49)",
                        "nominal_ms": cfg["plant"]["ms"]}
        ms_s = np.linspace(rng[0], rng[1], int(cfg["schedule"]["n"]))
        e["gain_schedule"] = [{"params": {"ms": float(m)}, "gain": K.tolist()}
                              for m, K in zip(ms_s, c.gains(ms_s))]
    else:
        e["certified"]["ms"] = cfg["plant"]["ms"]
    e["verified"] = ver
    return records.DesignRecord.of(e).to_json()


# --------------------------------------------------------------------------------------
# batched simulation


@functools.partial(jax.jit, static_argnames=("plant_params", "dt", "save_every"))
def _sim_jit(ms, K, eff, umax, w, *, plant_params, dt, save_every):
    """One chunk: plant batch from ``ms`` ``(C,)``, gains ``(C, 1, 6)``, per-sample actuator,
    road velocity ``(C, n_steps)``; returns the :class:`~jaxsusp.simulate.SimResult`."""
    plant = presets.build(PRESET, **dict(plant_params), ms=ms)
    act = controllers.Actuator(umax[:, None], eff[:, None])
    res = simulate(plant, controllers.StateFeedback(K), w[..., None], dt=dt, actuator=act,
                   save_every=save_every)
    return res


def _sim(cfg, ms, K, eff, umax, w, *, save=False):
    """Simulate ``N`` samples with :func:`jaxsusp.montecarlo.run`, in chunks of
    ``cfg["sim"]["chunk"]`` (the last one padded by repeating its last sample, so one
    compilation per horizon; every sample is deterministic, so no keys).

    ``ms`` ``(N,)`` [kg], ``K`` ``(N, 1, 6)`` [SI, u = K x], ``eff`` ``(N,)`` [-], ``umax``
    ``(N,)`` [N] (``inf``: no saturation), ``w`` road velocity ``(N, n_steps)`` or
    ``(n_steps,)`` [m/s]. Returns the :func:`jaxsusp.metrics.summary` dict of NumPy arrays
    ``(N,)`` and, with ``save``, also the outputs ``z`` ``(N, T, 6)`` and their times ``t``
    ``(T,)`` [s].
    """
    sc = cfg["sim"]
    N = len(ms)
    w = np.asarray(w, float)
    if w.ndim == 1:
        w = np.broadcast_to(w, (N,) + w.shape)
    pp = tuple(sorted((k, float(v)) for k, v in cfg["plant"].items() if k != "ms"))
    every = int(sc["save_every"]) if save else 0

    def chunk(p, _key):
        res = _sim_jit(jnp.asarray(p["ms"]), jnp.asarray(p["K"]), jnp.asarray(p["eff"]),
                       jnp.asarray(p["umax"]), jnp.asarray(p["w"]), plant_params=pp,
                       dt=float(sc["dt"]), save_every=every)
        # the summary runs op by op outside the simulation's jit, as it always has: fusing
        # it into one program could move the last bit of the RMS values
        out = dict(metrics.summary(res))
        if save:  # montecarlo.run wants a leading sample axis on every output
            out["z"] = res.z
            out["t"] = jnp.broadcast_to(res.t, (p["ms"].shape[0],) + res.t.shape)
        return out

    C = int(sc["chunk"])
    # montecarlo.run shrinks the chunk to N when N < C; the batch shape moves the last bits
    # of the results (XLA's kernels), so a short batch is padded to C as it always was
    idx = np.minimum(np.arange(max(N, C)), N - 1)
    params = {k: np.asarray(v)[idx] for k, v in
              (("ms", ms), ("K", K), ("eff", eff), ("umax", umax), ("w", w))}
    m = montecarlo.run(chunk, params, chunk_size=C, jit=False)
    m = {k: v[:N] for k, v in m.items()}
    if not save:
        return m
    z, t = m.pop("z"), m.pop("t")[0]
    return m, z, t


def _pick(m, i):
    return common.metrics_to_floats({k: v[i] for k, v in m.items()})


def _bump_w(cfg, t, start=None):
    b = cfg["bump"]
    _, w = roads.bump(t, b["height"], b["length"], b["speed"],
                      start=b["start"] if start is None else start)
    return np.asarray(w)


def _scenario_base(cfg, name, disturbance, horizon, ms, eff, u_max, n_steps):
    p = dict(cfg["plant"])
    p["ms"] = float(ms)
    return {"name": name, "disturbance": disturbance, "dt": cfg["sim"]["dt"],
            "horizon": horizon, "n_steps": int(n_steps), "plant_params": p,
            "delay": {"kind": "fixed", "seconds": 0.0},
            "u_max": u_max, "actuator_effectiveness": float(eff),
            "actuator": "u_applied = effectiveness * clip(K x, -u_max, u_max); outputs use "
                        "u_applied (force row = delivered force)",
            "x0": [0.0] * 6, "hold": "zero-order hold of u and w over each step",
            "metrics": {}}


def _bump(cfg, ctrls):
    b, sc = cfg["bump"], cfg["sim"]
    dt = sc["dt"]
    t = np.asarray(roads.time_grid(dt, b["horizon"]))
    w = _bump_w(cfg, t)
    desc = {"kind": "bump", "height": b["height"], "length": b["length"], "speed": b["speed"],
            "start": b["start"], "signal": "road velocity w = xg'",
            "profile": "xg = (h/2)(1 - cos(2 pi v (t - start)/l)) for start <= t <= start + "
                       "l/v, else 0; w sampled at t_k = k dt, k = 0..n_steps-1 "
                       "(roads.bump)", "w_l2_norm": float(np.sqrt(np.sum(w ** 2) * dt))}
    names = ["passive"] + list(ctrls)
    cases = [(ms, e) for ms in b["masses"] for e in cfg["faults"]]
    rows = [(n, ms, e) for ms, e in cases for n in names]
    ms_a = np.array([r[1] for r in rows])
    eff_a = np.array([r[2] for r in rows])
    K = np.stack([np.zeros((1, 6)) if n == "passive" else ctrls[n].gains(ms)[0]
                  for n, ms, e in rows])
    umax = np.full(len(rows), sc["u_max"])
    m, z, ts = _sim(cfg, ms_a, K, eff_a, umax, w, save=True)
    scen, traces = [], {}
    for ms, e in cases:
        loss = int(round((1 - e) * 100))
        s = _scenario_base(cfg, f"bump_ms{ms:g}_loss{loss}", desc, b["horizon"], ms, e,
                           sc["u_max"], len(t))
        for i, (n, ms_i, e_i) in enumerate(rows):
            if ms_i == ms and e_i == e:
                s["metrics"][n] = _pick(m, i)
                traces[(n, ms, e)] = z[i]
        if "passive" in s["metrics"]:
            s["note"] = "passive: no actuator, effectiveness has no effect"
        scen.append(s)
    return scen, traces, ts


def _bump_scope(cfg, ctrls, bump_scen):
    """What the peak certificates say about the bump.

    The peak LMIs bound ``|z2_q| < b_q`` only for road inputs of energy ``||w||_2^2 <
    rho / gamma^2`` and, for any input, give ``|z2_q| / b_q <= gamma / sqrt(rho) ||w||_2``
    (certified energy-to-peak gain over the bound). Both are compared here with the bump's
    energy and with the simulated peak ratios on the cases the certificate covers (design
    mass set, effectiveness range, no saturation: a clipped force is not the linear loop).
    ``largest_certifiable_energy``: ``rho / gamma^2`` of Corollary 3 at a large ``rho``
    (it saturates at ``(b_q / worst energy-to-peak gain)^2`` as rho grows), i.e. the largest
    road-velocity energy any conventional design of this LMI family can certify.
    """
    w_l2 = float(bump_scen[0]["disturbance"]["w_l2_norm"])
    rng, eff_rng = cfg["ms_range"], cfg["design"]["effectiveness"]
    rho_big = float(cfg["scope"]["rho"])
    with warnings.catch_warnings():  # defl is slack at this rho; only gamma is used here
        warnings.simplefilter("ignore", hinf.InactivePeakConstraintWarning)
        big = hinf.hinf_state_feedback(_plant(cfg), rho=rho_big, name="scope_limit",
                                       peak_outputs=list(FULL_PEAKS))
    out = {"bump_w_l2_norm": w_l2, "bump_w_energy": w_l2 ** 2, "units": "m^2/s (road velocity "
           "energy int w^2 dt)",
           "largest_certifiable_energy": {
               "value": rho_big / big.certified["hinf_gamma"] ** 2, "rho": rho_big,
               "gamma": big.certified["hinf_gamma"],
               "method": "Corollary 3 at ms = 340 kg, all four peak constraints, large rho"},
           "designs": {}}
    for nm, c in ctrls.items():
        if c.design is None:
            continue
        cert = c.design.certified
        gam, rho = cert["hinf_gamma"], cert["rho"]
        bound = gam / np.sqrt(rho) * w_l2
        worst, n_cases, holds = 0.0, 0, True
        kind = _kind(nm)
        for sc in bump_scen:
            ms, e = sc["plant_params"]["ms"], sc["actuator_effectiveness"]
            covered = (ms == cfg["plant"]["ms"] if kind == "conventional" else
                       rng[0] <= ms <= rng[1])
            covered &= (eff_rng[0] <= e <= eff_rng[1]) if kind == "reliable" else e == 1.0
            mm = sc["metrics"][nm]
            if not covered or mm["peak_force_ratio"] >= e * (1 - 1e-9):  # saturated
                continue
            # only the rows the design bounds (the no-tyre variants leave tyre_load out);
            # a fuzzy design's tyre bound is the 238 kg value, below the case's own bound
            r = max(mm[f"peak_{o}_ratio"] for o in cert["peak_bounds"])
            worst, n_cases = max(worst, r), n_cases + 1
            holds &= r <= bound
        out["designs"][nm] = {
            "certified_energy_level": rho / gam ** 2,
            "bump_covered_by_certificate": bool(w_l2 ** 2 < rho / gam ** 2),
            "certified_peak_ratio_bound_on_bump": float(bound),
            "bounded_outputs": list(cert["peak_bounds"]),
            "simulated_worst_peak_ratio_covered_cases": float(worst),
            "n_covered_unsaturated_cases": n_cases,
            "bound_holds": bool(holds)}
    return out


def _hard_ok(mm: dict) -> bool:
    return bool((not mm.get("diverged", False)) and all(
        mm[f"peak_{o}_ratio"] is not None and mm[f"peak_{o}_ratio"] <= 1.0 for o in HARD))


def _random_road(cfg, ctrls):
    rr, sc = cfg["random_road"], cfg["sim"]
    dt = sc["dt"]
    n = int(roads.time_grid(dt, rr["horizon"]).shape[0])
    seed = int(cfg.get("seed", 0))
    xi = np.asarray(jax.random.normal(jax.random.fold_in(jax.random.key(seed), 2), (n,)))
    ms = float(rr["ms"])
    names = ["passive"] + list(ctrls)
    pa = _np_plant(cfg, ms)
    out_names = _plant(cfg).output_names
    bounds = pa["bounds"]
    scen, traces, ts = [], {}, None
    for variant, psd, umax in (("unit_psd", rr["psd_unit"], np.inf),
                               ("paper_scale", rr["psd_paper"], sc["u_max"])):
        w = np.sqrt(psd / (2 * dt)) * xi
        rows = [(nm, e) for e in cfg["faults"] for nm in names
                if not (nm == "passive" and e != 1.0)]
        K = np.stack([np.zeros((1, 6)) if nm == "passive" else ctrls[nm].gains(ms)[0]
                      for nm, e in rows])
        save = variant == "paper_scale"  # the traces of Figs. 12-14
        m = _sim(cfg, np.full(len(rows), ms), K, np.array([e for _, e in rows]),
                 np.full(len(rows), umax), w, save=save)
        if save:
            m, z, ts = m
            traces = {(nm, ms, e): z[i] for i, (nm, e) in enumerate(rows)}
            for e in cfg["faults"]:  # passive is fault-free: one run serves every panel
                traces[("passive", ms, e)] = z[rows.index(("passive", 1.0))]
        desc = {"kind": "white_noise", "signal": "road velocity w = xg'",
                "one_sided_psd": psd, "units": "(m/s)^2/Hz",
                "sampling": "w_k = sqrt(psd / (2 dt)) * xi_k, xi = jax.random.normal("
                            "jax.random.fold_in(jax.random.key(seed), 2), (n_steps,)), held "
                            "over each step", "seed": seed,
                "paper": "zero-mean white noise with identity PSD (scaling not stated)"}
        i_p = rows.index(("passive", 1.0))
        mp = _pick(m, i_p)
        for e in cfg["faults"]:
            loss = int(round((1 - e) * 100))
            s = _scenario_base(cfg, f"random_road_{variant}_loss{loss}", desc, rr["horizon"],
                               ms, e, None if not np.isfinite(umax) else umax, n)
            s["metrics"]["passive"] = mp
            if variant == "unit_psd":  # a normalised input: its peaks say nothing about bounds
                s["hard_constraints"] = False
            ratio = {"passive": {k: 1.0 for k in TABLE2_KEYS if k != "rms_force_ratio"}}
            expected = {}
            for i, (nm, e_i) in enumerate(rows):
                if e_i != e or nm == "passive":
                    continue
                mi = _pick(m, i)
                s["metrics"][nm] = mi
                ratio[nm] = {k: (mi[k] / mp[k] if mp.get(k) else None) for k in TABLE2_KEYS}
            # analytic stationary RMS (linear loop): sqrt(psd / 2) ||G||_2
            for nm in ["passive"] + [x for x in names if x != "passive"]:
                Kx = np.zeros((1, 6)) if nm == "passive" else ctrls[nm].gains(ms)[0]
                ee = 1.0 if nm == "passive" else e
                A = pa["A"] + ee * pa["B_u"] @ Kx
                Cz = pa["C_z"] + ee * pa["D_zu"] @ Kx
                if not an.is_hurwitz(A):
                    expected[nm] = None
                    continue
                ex = {}
                for o in ("body_acc", "motor_acc", "defl", "tyre_load", "motor_force", "force"):
                    k = out_names.index(o)
                    v = np.sqrt(psd / 2) * an.h2_norm(A, pa["B_w"], Cz[[k]])
                    key = f"rms_{o}" if o in ("body_acc", "motor_acc") else f"rms_{o}_ratio"
                    ex[key] = float(v if o in ("body_acc", "motor_acc") else v / bounds[k])
                expected[nm] = ex
            s["rms_ratio_to_passive"] = ratio
            s["expected_stationary_rms_linear"] = expected
            scen.append(s)
    return scen, traces, ts


def _mc_draws(cfg) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """The Monte-Carlo samples: sprung mass ``ms`` ``(N,)`` [kg] and actuator effectiveness
    ``eff`` ``(N,)`` [-], both uniform, class ``mc.road_class`` road velocity ``w_iso``
    ``(N, n_steps)`` [m/s] (one wheel) and the bump's road velocity ``w_bump`` ``(n_steps,)``
    [m/s] starting at ``mc.bump_start``.

    Drawn here rather than by :func:`jaxsusp.montecarlo.sample`: these draws come from
    ``split(fold_in(key(seed), 3), 3)`` and per-sample road keys ``split(k_road, N)``, which
    that layer's keys (``fold_in(key, crc32(name))``, ``fold_in(key, i)``) cannot reproduce,
    and the published numbers must not move.
    """
    mc, dt, N = cfg["mc"], cfg["sim"]["dt"], int(cfg["mc"]["n"])
    seed = int(cfg.get("seed", 0))
    k_ms, k_eff, k_road = jax.random.split(jax.random.fold_in(jax.random.key(seed), 3), 3)
    rng, er = cfg["ms_range"], cfg["design"]["effectiveness"]
    ms = np.asarray(jax.random.uniform(k_ms, (N,), minval=rng[0], maxval=rng[1]))
    eff = np.asarray(jax.random.uniform(k_eff, (N,), minval=er[0], maxval=er[1]))
    t = np.asarray(roads.time_grid(dt, mc["horizon"]))
    keys = jax.random.split(k_road, N)
    w_iso, _ = roads.iso_road(keys, dt, len(t), mc["speed"], mc["road_class"],
                              method=mc["method"], init=mc["init"])
    w_iso = np.asarray(w_iso)[..., 0]  # (N, n_steps): one wheel
    return ms, eff, w_iso, _bump_w(cfg, t, start=mc["bump_start"])


def _mc_stats(m: dict, ms: np.ndarray, eff: np.ndarray | None) -> tuple[dict, np.ndarray]:
    """One design's Monte-Carlo record from its metrics ``m`` (``(N,)`` arrays of
    :func:`_sim`) at masses ``ms`` ``(N,)`` [kg] and effectiveness ``eff`` ``(N,)`` (``None``:
    passive, no actuator); also the hard peak ratios ``(4, N)`` in :data:`HARD` order."""
    ratios = {o: m[f"peak_{o}_ratio"] for o in HARD}
    # every sample (a diverged one has inf ratios): worst case and per-output fractions
    raw = montecarlo.constraint_stats(ratios)["per_constraint"]
    # within every bound, a diverged sample counting as a violation
    held = montecarlo.constraint_stats(ratios, m["diverged"])
    rat = np.stack(list(ratios.values()))  # (4, N)
    worst = int(np.argmax(np.max(np.where(np.isfinite(rat), rat, np.inf), axis=0)))
    return {
        "worst_peak_ratio": {o: raw[o]["worst_ratio"] for o in HARD},
        "fraction_within_each": {o: raw[o]["fraction_satisfied"] for o in HARD},
        "fraction_within_all_hard": held["fraction_satisfied"],
        "n_diverged": held["n_diverged"],
        "worst_sample": {"ms": float(ms[worst]), "actuator_effectiveness":
                         float(eff[worst]) if eff is not None else 1.0, "index": worst},
        "rms_body_acc_mean": float(np.mean(m["rms_body_acc"])),
        "rms_body_acc_max": float(np.max(m["rms_body_acc"])),
    }, rat


def _mc(cfg, ctrls):
    """Step 6: every design on the sampled (ms, M_a, road) batch, road alone and road plus
    bump. Returns ``(record, ms (N,) [kg], eff (N,), {(variant, design): (4, N) ratios})``."""
    mc, sc = cfg["mc"], cfg["sim"]
    dt, N = sc["dt"], int(mc["n"])
    seed = int(cfg.get("seed", 0))
    rng, er = cfg["ms_range"], cfg["design"]["effectiveness"]
    ms, eff, w_iso, w_b = _mc_draws(cfg)
    res = {"n_samples": N, "seed": seed,
           "sampling": {"ms": {"dist": "uniform", "range": list(rng)},
                        "actuator_effectiveness": {"dist": "uniform", "range": list(er)},
                        "rng": "k = jax.random.fold_in(jax.random.key(seed), 3); k_ms, k_eff, "
                               "k_road = jax.random.split(k, 3); road keys = "
                               "jax.random.split(k_road, n)"},
           "road": {"kind": "iso8608", "road_class": mc["road_class"], "speed": mc["speed"],
                    "G_q_n0": float(roads.iso_gq(mc["road_class"])), "n0": 0.1, "n00": 0.011,
                    "method": mc["method"], "init": mc["init"],
                    "noise": "omega_k ~ N(0, 1/(2 dt)) (one-sided unit PSD), roads.iso_road"},
           "bump": {"height": cfg["bump"]["height"], "length": cfg["bump"]["length"],
                    "speed": cfg["bump"]["speed"], "start": mc["bump_start"]},
           "dt": dt, "horizon": mc["horizon"], "u_max": sc["u_max"],
           "delay": {"kind": "fixed", "seconds": 0.0}, "variants": {}}
    names = ["passive"] + list(ctrls)
    arrays = {}
    for variant, w in (("iso_C", w_iso), ("iso_C_plus_bump", w_iso + w_b[None])):
        per = {}
        for nm in names:
            K = np.zeros((N, 1, 6)) if nm == "passive" else ctrls[nm].gains(ms)
            m = _sim(cfg, ms, K, eff if nm != "passive" else np.ones(N),
                     np.full(N, sc["u_max"]), w)
            per[nm], arrays[(variant, nm)] = _mc_stats(m, ms, None if nm == "passive" else eff)
        res["variants"][variant] = per
    return res, ms, eff, arrays


# --------------------------------------------------------------------------------------
# frequency domain


FIG9_PAIRS = (("fuzzy_hinf", "reliable_fuzzy_hinf"),
              ("fuzzy_hinf" + NT, "reliable_fuzzy_hinf" + NT),
              ("paper_Kf", "paper_Krf"))


def _fig9(cfg, ctrls):
    f9, rng = cfg["fig9"], cfg["ms_range"]
    ms = np.linspace(rng[0], rng[1], int(f9["n_mass"]))
    om = np.geomspace(f9["omega_min"], f9["omega_max"], int(f9["n_omega"]))
    pl = _plant(cfg, ms)
    out = {"ms": ms.tolist(), "omega": {"min": f9["omega_min"], "max": f9["omega_max"],
                                        "n": int(f9["n_omega"]), "spacing": "geometric"},
           "norms": {}, "peak_frequency": {}, "check": []}
    t0 = time.perf_counter()
    faults = list(cfg["faults"])
    ms_b = np.tile(ms, len(faults))  # fault-major batch (n_faults * n_mass,)
    pl = _plant(cfg, ms_b)
    A_b, Bu_b = np.asarray(pl.A), np.asarray(pl.B_u)
    for nm in FIG9_PAIRS[0] + FIG9_PAIRS[1] + FIG9_PAIRS[2]:
        Ks = np.concatenate([e * ctrls[nm].gains(ms) for e in faults])  # delivered M_a K
        T = _freq_resp(pl, jnp.asarray(Ks), jnp.asarray(om), outputs=("body_acc",))
        mag = np.abs(np.asarray(T)[..., 0, 0]).reshape(len(faults), len(ms), -1)
        # unstable loops: report inf (the sweep alone would not see it)
        stable = (np.max(np.linalg.eigvals(A_b + Bu_b @ Ks).real, axis=-1) < 0).reshape(
            len(faults), len(ms))
        out["norms"][nm], out["peak_frequency"][nm] = {}, {}
        for f, e in enumerate(faults):
            key = f"loss_{int(round((1 - e) * 100))}pct"
            out["norms"][nm][key] = np.where(stable[f], mag[f].max(axis=1), np.inf).tolist()
            out["peak_frequency"][nm][key] = om[np.argmax(mag[f], axis=1)].tolist()
    out["sweep_seconds"] = time.perf_counter() - t0
    # cross-check by Hamiltonian bisection at a few masses
    idx = np.unique(np.linspace(0, len(ms) - 1, int(f9["n_check"])).round().astype(int))
    worst = 0.0
    for nm in out["norms"]:
        for e in cfg["faults"]:
            key = f"loss_{int(round((1 - e) * 100))}pct"
            for i in idx:
                pa = _np_plant(cfg, ms[i])
                K = ctrls[nm].gains(ms[i])[0]
                A = pa["A"] + e * pa["B_u"] @ K
                C = (pa["C_z"] + e * pa["D_zu"] @ K)[[0]]
                exact = an.hinf_norm(A, pa["B_w"], C, pa["D_zw"][[0]])
                sweep = out["norms"][nm][key][i]
                rel = (exact - sweep) / exact
                worst = max(worst, abs(rel))
                out["check"].append({"design": nm, "loss": key, "ms": float(ms[i]),
                                     "sweep": sweep, "hamiltonian": exact,
                                     "rel_gap": rel})
    out["check_max_rel_gap"] = worst
    # the paper's claim: Krf below Kf at every mass and loss
    for b, a in FIG9_PAIRS:
        below = {k: bool(np.all(np.asarray(out["norms"][a][k]) < np.asarray(out["norms"][b][k])))
                 for k in out["norms"][a]}
        out[f"{a}_below_{b}"] = below
    for nm in out["norms"]:
        out.setdefault("max_over_ms", {})[nm] = {k: float(np.max(v))
                                                 for k, v in out["norms"][nm].items()}
    return out


FREQ_DESIGNS = ("passive", "conventional_hinf", "fuzzy_hinf", "conventional_hinf" + NT,
                "fuzzy_hinf" + NT, "paper_Kc", "paper_Kf")


def _freq(cfg, ctrls):
    om = np.geomspace(0.5, 2000.0, int(cfg["freq"]["n_omega"]))
    outs = ("body_acc", "defl", "tyre_load")
    res = {"omega": om, "outputs": outs, "mag": {}}
    masses = (cfg["ms_range"][0], cfg["plant"]["ms"], cfg["ms_range"][1])
    names = FREQ_DESIGNS
    rows = [(nm, ms) for nm in names for ms in masses]
    K = np.stack([np.zeros((1, 6)) if nm == "passive" else ctrls[nm].gains(ms)[0]
                  for nm, ms in rows])
    T = np.asarray(_freq_resp(_plant(cfg, np.array([ms for _, ms in rows])), jnp.asarray(K),
                              jnp.asarray(om), outputs=outs))
    for i, r in enumerate(rows):
        res["mag"][r] = np.abs(T[i, :, :, 0])  # (F, 3)
    peaks = {f"{nm}@{ms:g}": {o: float(v[:, k].max()) for k, o in enumerate(outs)}
             for (nm, ms), v in res["mag"].items()}
    return res, peaks


# --------------------------------------------------------------------------------------
# figures


def _fig_bump(cfg, traces, ts, names, faults, ms, fname, title, xlim=None):
    """Six panels (the paper's Figs. 6-8, 11-14): traces ``{(design, ms, M_a): (T, 6)}``."""
    import matplotlib.pyplot as plt

    order = ("body_acc", "defl", "force", "tyre_load", "motor_acc", "motor_force")
    out_names = _plant(cfg).output_names
    bnd = np.asarray(_plant(cfg, ms).bounds)
    fig, axs = plt.subplots(3, 2, figsize=(11, 10), sharex=True)
    for ax, o in zip(axs.flat, order):
        k = out_names.index(o)
        for nm in names:
            for e in faults:
                if nm == "passive" and (o == "force" or e != faults[0]):
                    continue
                z = traces[(nm, ms, e)][:, k]
                lab = nm if len(faults) == 1 else (
                    nm if nm == "passive" else f"{nm}, {int(round((1 - e) * 100))} % loss")
                ax.plot(ts, z, color=COLORS[nm], ls=LINESTYLES.get(e, "-"), lw=1.1,
                        label=lab)
        if np.isfinite(bnd[k]):
            for sgn in (1, -1):
                ax.axhline(sgn * bnd[k], color="r", lw=0.7, ls="--",
                           label="bound" if sgn == 1 else None)
        ax.set_title(LABELS[o])
        ax.set_ylabel(f"{o} [{UNITS[o]}]")
        ax.set_xlim(*(xlim or (cfg["bump"]["start"] - 0.2, cfg["bump"]["start"] + 1.8)))
        ax.grid(alpha=0.3)
    for ax in axs[-1]:
        ax.set_xlabel("time t [s]")
    axs.flat[0].legend(fontsize=7, ncol=2)
    fig.suptitle(title)
    return common.save_figure(fig, fname)


def _fig_fig9(cfg, f9, fname):
    import matplotlib.pyplot as plt

    fig, axs = plt.subplots(1, 3, figsize=(17, 4.8), sharey=True)
    ms = np.asarray(f9["ms"])
    titles = ("ours, all four peak constraints (rho = %g)" % cfg["design"]["rho"],
              "ours, no tyre-load row (rho = %g)" % cfg["design"]["no_tyre"]["rho"],
              "paper's printed gains")
    for ax, pair, title in zip(axs, FIG9_PAIRS, titles):
        for nm in pair:
            for e in cfg["faults"]:
                key = f"loss_{int(round((1 - e) * 100))}pct"
                ax.plot(ms, f9["norms"][nm][key], color=COLORS[nm], ls=LINESTYLES[e],
                        label=f"{nm}, {key.replace('loss_', '').replace('pct', ' %')} loss")
        ax.set_xlabel("sprung mass ms [kg]")
        ax.set_title(title)
        ax.grid(alpha=0.3)
        ax.legend(fontsize=7)
    axs[0].set_ylabel("||T_zw||_inf, road velocity -> body acc. [(m/s^2)/(m/s)]")
    fig.suptitle("Fig. 9: closed-loop H-inf norm vs sprung mass at 0/30/60/90 % thrust loss")
    return common.save_figure(fig, fname)


def _fig_freq(cfg, fr, fname):
    import matplotlib.pyplot as plt

    om = fr["omega"]
    fig, axs = plt.subplots(2, 3, figsize=(14, 8), sharex=True)
    units = ("(m/s$^2$)/(m/s)", "m/(m/s)", "N/(m/s)")
    for row, ms in enumerate((cfg["plant"]["ms"], None)):
        for k, o in enumerate(fr["outputs"]):
            ax = axs[row, k]
            for nm in FREQ_DESIGNS:
                if row == 0:
                    ax.loglog(om / (2 * np.pi), fr["mag"][(nm, ms)][:, k], color=COLORS[nm],
                              lw=1.1, label=nm)
                else:
                    for mm, ls in ((cfg["ms_range"][0], "--"), (cfg["ms_range"][1], ":")):
                        if nm not in ("passive", "conventional_hinf", "fuzzy_hinf"):
                            continue
                        ax.loglog(om / (2 * np.pi), fr["mag"][(nm, mm)][:, k],
                                  color=COLORS[nm], ls=ls, lw=1.0, label=f"{nm}, ms={mm:g}")
            ax.set_ylabel(f"|{o} / w| [{units[k]}]")
            ax.set_title(f"{LABELS[o]}, " + (f"ms = {ms:g} kg" if row == 0 else
                                             "ms = 238 (--) / 442 (:) kg"))
            ax.grid(alpha=0.3, which="both")
    for ax in axs[-1]:
        ax.set_xlabel("frequency [Hz]")
    axs[0, 0].legend(fontsize=7)
    axs[1, 0].legend(fontsize=6)
    fig.suptitle("Road velocity -> outputs (Fig. 5)")
    return common.save_figure(fig, fname)


def _fig_mc(cfg, ms, eff, arrays, fname):
    import matplotlib.pyplot as plt

    fig, axs = plt.subplots(1, 2, figsize=(12, 4.5), sharey=True)
    for ax, nm in zip(axs, ("fuzzy_hinf", "reliable_fuzzy_hinf")):
        rat = arrays[("iso_C_plus_bump", nm)]
        worst = np.max(rat, axis=0)
        sc = ax.scatter(ms, worst, c=eff, s=8, cmap="viridis", vmin=0.1, vmax=1.0)
        ax.axhline(1.0, color="r", lw=0.8, ls="--")
        ax.set_xlabel("sprung mass ms [kg]")
        ax.set_title(f"{nm}: class-C road + bump")
        ax.grid(alpha=0.3)
    axs[0].set_ylabel("worst hard-constraint peak ratio [-]")
    fig.colorbar(sc, ax=axs, label="actuator effectiveness M_a [-]")
    return common.save_figure(fig, fname)


# --------------------------------------------------------------------------------------


def _reported():
    rep = {
        "conventional_hinf": {"hinf_gamma": 8.875, "gain": PAPER_KC.tolist(),
                              "table2": TABLE2["conventional_hinf"]},
        "fuzzy_hinf": {"hinf_gamma": 8.73, "gain": PAPER_KF.tolist(),
                       "table2": TABLE2["fuzzy_hinf"]},
        "reliable_fuzzy_hinf": {"hinf_gamma": 29.6, "gain": PAPER_KRF.tolist(),
                                "effective_gains": {f"loss_{l}pct": (PAPER_KRF * (1 - l / 100))
                                                    .tolist() for l in FAULT_LOSS},
                                "actuator_effectiveness": [0.1, 1.0]},
        "passive": {"table2": TABLE2["passive"]},
        "table3": "RMS body acceleration of Kf and Krf at 0/30/60/90 % loss on the random "
                  "road: values not recoverable from the extracted paper text",
        "fig9": "Krf gives a smaller closed-loop H-inf norm than Kf at every ms and loss; both "
                "grow with the thrust loss",
        "bump": "deflection, tyre dynamic force and control force constraints hold "
                "(Figs. 6-8, 11)",
        "rho": "not stated",
        "constraint_set": "printed (34) bounds only z_max; the opening of Section 3 names "
                          "stroke, motor dynamic force and control force, the proof after "
                          "(42) adds the dynamic tyre force",
        "krf_90pct_printed": "the paper prints Krf4 = 1e3 x [-0.386, 0.993, -2.095, -0.041, "
                             "-1.540, 0.013]: 0.1 x Krf1 except the last entry (0.013e3 vs "
                             "0.130e3 = 0.1 x 0.130e4), a misprint; Krf2, Krf3 are 0.7, 0.4 x "
                             "Krf1 to print precision",
    }
    # the no-tyre designs answer to the same paper numbers
    for nm in ("conventional_hinf", "fuzzy_hinf", "reliable_fuzzy_hinf"):
        rep[nm + NT] = rep[nm]
    return rep


def _side_by_side(res, ctrls):
    designs = {d["name"]: d for d in res["designs"]}
    rep = res["reported"]
    sbs = {}
    for nm, pn in PAPER_OF.items():
        d, base = designs[nm], nm.removesuffix(NT)
        sbs[nm] = {"hinf_gamma": {"paper": rep[base]["hinf_gamma"],
                                  "ours": d["certified"]["hinf_gamma"]},
                   "rho": d["certified"]["rho"],
                   "bounded_outputs": list(d["certified"]["peak_bounds"]),
                   "gain_nominal": {"paper": rep[base]["gain"], "ours": d["gain"]},
                   "gain_rel_diff_2norm": float(np.linalg.norm(np.subtract(d["gain"],
                                                                           rep[base]["gain"]))
                                                / np.linalg.norm(rep[base]["gain"])),
                   "verified_hinf_norm_of_paper_gain": designs[pn]["verified"]["hinf_norm"],
                   "verified_hinf_norm_of_our_gain": d["verified"]["hinf_norm"]}
    rr = next(s for s in res["scenarios"] if s["name"] == "random_road_paper_scale_loss0")
    ru = next(s for s in res["scenarios"] if s["name"] == "random_road_unit_psd_loss0")
    t2 = {}
    for nm in ("passive", "conventional_hinf", "fuzzy_hinf", "conventional_hinf" + NT,
               "fuzzy_hinf" + NT):
        t2[nm] = {}
        base = nm.removesuffix(NT)
        for k in TABLE2_KEYS:
            alt = PAPER_OF.get(nm)
            t2[nm][k] = {
                "paper": TABLE2[base][k],
                "ours_paper_scale": rr["metrics"][nm].get(k),
                "paper_gain_paper_scale": rr["metrics"][alt].get(k) if alt else None,
                "ours_unit_psd": ru["metrics"][nm].get(k),
                "ratio_to_passive_paper": (TABLE2[base][k] / TABLE2["passive"][k]
                                           if TABLE2[base][k] is not None and
                                           TABLE2["passive"][k] else None),
                "ratio_to_passive_ours": ru["rms_ratio_to_passive"].get(nm, {}).get(k),
                "ratio_to_passive_paper_gain": (ru["rms_ratio_to_passive"].get(alt, {}).get(k)
                                                if alt else None),
            }
    sbs["table2"] = t2
    t3 = {}
    for nm in sum(FIG9_PAIRS, ()):
        t3[nm] = {}
        for l in FAULT_LOSS:
            s = next(x for x in res["scenarios"] if x["name"] == f"random_road_unit_psd_loss{l}")
            t3[nm][f"loss_{l}pct"] = {"rms_body_acc": s["metrics"][nm]["rms_body_acc"],
                                      "ratio_to_passive":
                                          s["rms_ratio_to_passive"][nm]["rms_body_acc"]}
    sbs["table3_analogue_unit_psd"] = t3
    return sbs


# --------------------------------------------------------------------------------------
# stages: what each step of run() hands on (typed, picklable records)


@dataclasses.dataclass(frozen=True)
class Synthesis:
    """Step 1, the designs.

    Attributes:
        controllers: design name -> :class:`Controller`: our six LMI designs (three with all
            four peak rows, three ``*_no_tyre``), then the paper's printed ``paper_Kc``,
            ``paper_Kf``, ``paper_Krf``; results.json lists them in this order.
        solve_seconds: design name -> wall time [s] of its LMI solve with the problem's
            setup (our designs only).
    """

    controllers: dict
    solve_seconds: dict


@dataclasses.dataclass(frozen=True)
class Verification:
    """Step 2: ``entries``, one results.json design entry per controller (gains,
    certificate, the independent verification of :func:`_verify`), in
    ``Synthesis.controllers`` order."""

    entries: tuple


@dataclasses.dataclass(frozen=True)
class Runs:
    """Time-domain runs on one road (steps 3 and 4).

    Attributes:
        scenarios: results.json scenario entries (metrics per design), in run order.
        traces: ``(design, ms [kg], effectiveness M_a [-]) -> (T, 6)`` saved outputs
            (``plant.output_names`` order, SI units), for the figures.
        t: ``(T,)`` times [s] of the saved samples.
    """

    scenarios: tuple
    traces: dict
    t: np.ndarray


@dataclasses.dataclass(frozen=True)
class Frequency:
    """Step 5.

    Attributes:
        fig9: results.json ``fig9``: closed-loop H-inf norm of body acceleration <- road
            velocity [(m/s^2)/(m/s)] over ``ms`` per design and thrust loss, with its
            Hamiltonian cross-check.
        response: Fig. 5's data: ``omega`` ``(F,)`` [rad/s], ``outputs`` (3 names) and
            ``mag`` ``{(design, ms [kg]): (F, 3)}`` magnitudes per unit road velocity.
        peaks: results.json ``frequency_response_peaks``: ``"design@ms" -> {output: peak}``.
    """

    fig9: dict
    response: dict
    peaks: dict


@dataclasses.dataclass(frozen=True)
class MonteCarlo:
    """Step 6.

    Attributes:
        record: results.json ``monte_carlo`` (sampling, road, per-variant design statistics).
        ms: ``(N,)`` sampled sprung masses [kg].
        effectiveness: ``(N,)`` sampled actuator effectiveness M_a [-].
        ratios: ``(variant, design) -> (4, N)`` hard peak ratios [-] in :data:`HARD` order.
    """

    record: dict
    ms: np.ndarray
    effectiveness: np.ndarray
    ratios: dict


@dataclasses.dataclass(frozen=True)
class CertificateScope:
    """``record``: results.json ``bump_certificate_scope`` (see :func:`_bump_scope`)."""

    record: dict


def _synthesis_stage(cfg) -> Synthesis:
    """The paper's designs by LMI and its printed gains (:func:`_designs`)."""
    ctrls, seconds = _designs(cfg)
    return Synthesis(ctrls, seconds)


def _verify_stage(cfg, synthesis: Synthesis) -> Verification:
    """Every design's results.json entry with its independent verification."""
    entries = [_design_entry(cfg, c, _verify(cfg, c, time.perf_counter()))
               for c in synthesis.controllers.values()]
    for d in entries:
        if d["solver"] is not None:
            d["solver"]["wall_seconds_with_setup"] = synthesis.solve_seconds[d["name"]]
    return Verification(tuple(entries))


def _bump_stage(cfg, synthesis: Synthesis) -> Runs:
    """The bump at every mass and fault level (:func:`_bump`)."""
    return Runs(*_as_runs(_bump(cfg, synthesis.controllers)))


def _random_road_stage(cfg, synthesis: Synthesis) -> Runs:
    """The white-noise road at the nominal mass (:func:`_random_road`)."""
    return Runs(*_as_runs(_random_road(cfg, synthesis.controllers)))


def _as_runs(out) -> tuple:
    scen, traces, t = out
    return tuple(scen), traces, t


def _frequency_stage(cfg, synthesis: Synthesis) -> Frequency:
    """Fig. 9 (H-inf norm versus mass and loss) and Fig. 5 (frequency responses)."""
    fig9 = _fig9(cfg, synthesis.controllers)
    fr, peaks = _freq(cfg, synthesis.controllers)
    return Frequency(fig9, fr, peaks)


def _monte_carlo_stage(cfg, synthesis: Synthesis) -> MonteCarlo:
    """The Monte Carlo over sampled (ms, M_a, road) (:func:`_mc`)."""
    return MonteCarlo(*_mc(cfg, synthesis.controllers))


def _bump_scope_stage(cfg, synthesis: Synthesis, bump: Runs) -> CertificateScope:
    """What the peak certificates say about the bump (one more LMI solve at large rho)."""
    return CertificateScope(_bump_scope(cfg, synthesis.controllers, list(bump.scenarios)))


def _figures_stage(cfg, out_dir, bump: Runs, random_road: Runs, frequency: Frequency,
                   monte_carlo: MonteCarlo) -> common.Figures:
    """The paper's Figs. 5-9, 11-14 and the Monte-Carlo scatter, written to ``out_dir``."""
    out_dir = Path(out_dir)
    tr, ts = bump.traces, bump.t
    figs = []
    nominal = list(FREQ_DESIGNS)
    for ms in cfg["bump"]["masses"]:
        figs.append(_fig_bump(cfg, tr, ts, nominal, [1.0], ms,
                              out_dir / f"bump_designs_ms{ms:g}.png",
                              f"Bump (a = 0.1 m, l = 2 m, 30 km/h), ms = {ms:g} kg, "
                              "healthy actuator"))
    for ms in cfg["ms_range"]:
        figs.append(_fig_bump(cfg, tr, ts, ["passive", "fuzzy_hinf", "reliable_fuzzy_hinf"],
                              list(cfg["faults"]), ms, out_dir / f"bump_faults_ms{ms:g}.png",
                              f"Bump, ms = {ms:g} kg: Kf vs reliable Krf at 0/30/60/90 % "
                              "thrust loss (line style)"))
        figs.append(_fig_bump(cfg, tr, ts, ["passive", "paper_Kf", "paper_Krf"],
                              list(cfg["faults"]), ms,
                              out_dir / f"bump_faults_paper_gains_ms{ms:g}.png",
                              f"Bump, ms = {ms:g} kg: paper's printed Kf vs Krf at "
                              "0/30/60/90 % thrust loss"))
    rr, tr, ts = cfg["random_road"], random_road.traces, random_road.t
    rr_title = (f"Random road (white-noise road velocity, one-sided PSD {rr['psd_paper']:g} "
                f"(m/s)$^2$/Hz, u_max = {cfg['sim']['u_max']:g} N), ms = {rr['ms']:g} kg")
    figs.append(_fig_bump(cfg, tr, ts, nominal, [1.0], rr["ms"],
                          out_dir / "random_road_designs.png",
                          rr_title + ", healthy actuator (Figs. 12-13)",
                          xlim=(0, min(ts[-1], 5.0))))
    figs.append(_fig_bump(cfg, tr, ts, ["passive", "fuzzy_hinf", "reliable_fuzzy_hinf"],
                          list(cfg["faults"]), rr["ms"], out_dir / "random_road_faults.png",
                          rr_title + ":\nKf vs reliable Krf at 0/30/60/90 % thrust loss "
                          "(Fig. 14)", xlim=(0, min(ts[-1], 3.0))))
    figs.append(_fig_fig9(cfg, frequency.fig9, out_dir / "fig9_hinf_vs_ms.png"))
    figs.append(_fig_freq(cfg, frequency.response, out_dir / "freq_response.png"))
    figs.append(_fig_mc(cfg, monte_carlo.ms, monte_carlo.effectiveness, monte_carlo.ratios,
                        out_dir / "monte_carlo_worst_ratio.png"))
    return common.Figures(tuple(figs))


def _plant_record(cfg) -> dict:
    """results.json ``plant``: the damper-motor quarter car, its outputs and bounds."""
    pl = _plant(cfg)
    return {"model": "damper_motor_quarter_car", "params": dict(cfg["plant"]),
            "ms_range": list(cfg["ms_range"]), "output_names": list(pl.output_names),
            "bounds": np.asarray(pl.bounds).tolist(), "state_names": list(pl.state_names),
            "bounds_note": "tyre_load bound (ms + mu + md) g depends on ms; the fuzzy "
                           "designs use its value at ms_min (3021 N)"}


def _bump_hard_constraints(cfg, names, bump_scen) -> dict:
    """Every hard peak ratio on the bump at both mass extremes and all faults, per design."""
    hc = {}
    for nm in names:
        cases = {}
        for s in bump_scen:
            if s["plant_params"]["ms"] in cfg["ms_range"]:
                mm = s["metrics"][nm]
                cases[s["name"]] = {"ok": _hard_ok(mm), **{
                    f"peak_{o}_ratio": mm[f"peak_{o}_ratio"] for o in HARD}}
        hc[nm] = {"all_ok": all(c["ok"] for c in cases.values()), "cases": cases}
    return hc


def _targets(res: dict) -> dict:
    """results.json ``targets``: the checks the reproduction is held to."""
    scope = res["bump_certificate_scope"]["designs"].values()
    return {
        "conventional_gamma_within_5pct_of_paper": bool(abs(
            res["paper_vs_ours"]["conventional_hinf"]["hinf_gamma"]["ours"] / 8.875 - 1) < 0.05),
        "every_certified_gamma_above_verified_norm": all(
            d["verified"].get("hinf_below_certified", True) for d in res["designs"]),
        "max_lmi_solve_seconds": max(d["solver"]["seconds"] for d in res["designs"]
                                     if d["solver"]),
        "reliable_bump_hard_constraints_hold_at_mass_extremes_all_faults":
            res["bump_hard_constraints"]["reliable_fuzzy_hinf"]["all_ok"],
        "bump_within_certified_energy_of_any_design": any(
            d["bump_covered_by_certificate"] for d in scope),
        "certified_peak_bounds_hold_on_bump": all(d["bound_holds"] for d in scope),
    }


def _results(cfg, synthesis: Synthesis, verify: Verification, bump: Runs, random_road: Runs,
             frequency: Frequency, monte_carlo: MonteCarlo, bump_scope: CertificateScope,
             figures: common.Figures) -> dict:
    """results.json, keys in their published order; ``timings`` and ``run_seconds`` are
    filled in by :func:`run` from the stage runner's clock."""
    ctrls = synthesis.controllers
    res = common.results_skeleton(NAME, PAPER, quick=cfg.get("quick", False),
                                  seed=cfg.get("seed", 0))
    res["plant"] = _plant_record(cfg)
    res["designs"] = records.design_entries(verify.entries)
    res["scenarios"] = records.scenario_entries(list(bump.scenarios)
                                                + list(random_road.scenarios))
    res["fig9"] = frequency.fig9
    res["frequency_response_peaks"] = frequency.peaks
    res["monte_carlo"] = monte_carlo.record
    res["bump_hard_constraints"] = _bump_hard_constraints(cfg, ["passive"] + list(ctrls),
                                                          bump.scenarios)
    res["bump_certificate_scope"] = bump_scope.record
    res["reported"] = _reported()
    res["paper_vs_ours"] = _side_by_side(res, ctrls)
    res["figures"] = list(figures.names)
    res["targets"] = _targets(res)
    res["timings"], res["run_seconds"] = {}, None
    return res


STAGES = [
    common.Stage("synthesis", _synthesis_stage, units=1),
    common.Stage("verify", _verify_stage, units=1),
    common.Stage("bump", _bump_stage, units=1),
    common.Stage("random_road", _random_road_stage, units=1),
    common.Stage("frequency", _frequency_stage, units=1),
    common.Stage("monte_carlo", _monte_carlo_stage, units=1),
    # untimed: its LMI solve was never in `timings` (only in `run_seconds`)
    common.Stage("bump_scope", _bump_scope_stage, timed=False),
    common.Stage("figures", _figures_stage, units=1),
    common.Stage("results", _results, units=1, timed=False),
]


def run(cfg: dict, out_dir, *, progress=None, resume=False) -> dict:
    """Run the seed-002 reproduction (:data:`STAGES`) and return results.json's dict.

    Args:
        cfg: settings from :func:`default_config` (plus overrides).
        out_dir: folder for the figures (and the stage checkpoints under ``.stages/``).
        progress: optional ``progress(k=1)``, called :func:`n_units` times in all.
        resume: reuse the checkpoints of an interrupted run with the same settings.

    ``timings`` holds each timed stage's wall time [s] (``None`` for a stage loaded from a
    checkpoint), ``run_seconds`` the whole run's.
    """
    warnings.filterwarnings("ignore", message="Solution may be inaccurate")
    out, timings = common.run_stages(STAGES, cfg, Path(out_dir), progress=progress,
                                     resume=resume)
    res = out["results"]
    res["timings"] = {s.name: timings.get(s.name) for s in STAGES if s.timed}
    res["run_seconds"] = timings["total"]
    return res


def summary_rows(res: dict) -> list[dict]:
    rows = []
    mc = res["monte_carlo"]["variants"]
    for d in res["designs"]:
        nm = d["name"]
        rows.append({"experiment": NAME, "design": nm,
                     "gamma": d["certified"].get("hinf_gamma"),
                     "hinf_verified": d["verified"]["hinf_norm"],
                     "delay_margin": d["verified"]["delay_margin"],
                     "bump_hard_ok": res["bump_hard_constraints"][nm]["all_ok"],
                     "mc_frac_ok_iso_C": mc["iso_C"][nm]["fraction_within_all_hard"],
                     "mc_frac_ok_bump": mc["iso_C_plus_bump"][nm]["fraction_within_all_hard"]})
    return rows


# ---- refinement case (tune_vs_lmi)
# Seed 002's case for jaxsusp.experiments.tune_vs_lmi: the conventional H-inf state feedback
# (Corollary 3, all four peak constraints) refined on sampled masses, input delays and roads.


def _refinement_lmi_design(settings):
    """``hinf.hinf_state_feedback`` on ``iwm_shao2016`` at ``rho = settings["iwm_rho"]``
    with every peak constraint (``defl``, ``motor_force``, ``tyre_load``, ``force``)."""
    import warnings as _w

    from jaxsusp import presets as _presets
    from jaxsusp.synthesis import hinf as _hinf

    with _w.catch_warnings():  # slack rows: in certified["peak_active"]
        _w.simplefilter("ignore", _hinf.InactivePeakConstraintWarning)
        return _hinf.hinf_state_feedback(_presets.build("iwm_shao2016"),
                                         rho=settings["iwm_rho"], name="conventional_hinf",
                                         peak_outputs=["defl", "motor_force", "tyre_load",
                                                       "force"])


def _refinement_verify(cfg, K, design) -> dict:
    """H-inf norm body_acc <- road velocity and delay margin [s] at the nominal plant
    (ms = 340 kg, no delay); the certificate holds when the norm stays below the certified
    gamma and each constrained output's energy-to-peak gain within its LMI bound."""
    import math as _math

    import numpy as _np

    from jaxsusp import presets as _presets
    from jaxsusp.synthesis import analysis as _an
    from jaxsusp.synthesis import hinf as _hinf

    K = _np.asarray(K, float)
    cons = REFINEMENT_CASE.data["constraints"]
    plant = _presets.build("iwm_shao2016")
    p = _hinf.plant_arrays(plant)
    A, C = p["A"] + p["B_u"] @ K, p["C_z"] + p["D_zu"] @ K
    names = list(plant.output_names)
    out = {"hinf_norm": _math.inf, "delay_margin": 0.0}
    if _an.is_hurwitz(A):
        out["hinf_norm"] = float(_an.hinf_norm(A, p["B_w"], C[[names.index("body_acc")]]))
        out["delay_margin"] = float(_an.delay_margin(p["A"], p["B_u"], K))
        # the peak LMIs bound the energy-to-peak gain of each constrained output
        e2p = _an.energy_to_peak(A, p["B_w"], C[[names.index(o) for o in cons]])
        bound = [design.certified["energy_to_peak_bound"][o] for o in cons]
        out["energy_to_peak"] = dict(zip(cons, e2p.tolist()))
        out["energy_to_peak_within_certified"] = bool(_np.all(e2p <= _np.asarray(bound)))
    gamma = design.certified["hinf_gamma"]
    out["certified_gamma"] = gamma
    out["certified_gamma_holds"] = bool(out["hinf_norm"] < gamma and
                                        out.get("energy_to_peak_within_certified", False))
    out["note"] = ("nominal ms = 340 kg, no delay; hinf_norm of body_acc <- road velocity "
                   "(Hamiltonian bisection); certificate = H-inf gamma and the "
                   "energy-to-peak bounds of the peak LMIs")
    return out


def _refinement_certify(K, design):
    """Corollary 3 with ``K`` fixed (:func:`jaxsusp.synthesis.fixed_gain.hinf_fixed_gain`)
    on the nominal ``iwm_shao2016`` plant at the design's ``hinf_gamma`` (times ``1 +``
    :data:`~jaxsusp.experiments.refinement_case.CERTIFY_LEVEL_TOL`), its ``rho`` and its
    peak bounds [SI] on every peak output; ``K`` ``(1, 4)`` [SI]."""
    from jaxsusp import presets as _presets
    from jaxsusp.experiments import refinement_case as _rc

    return _rc.hinf_certificate(_presets.build("iwm_shao2016"), K, design.certified)


def _refinement_case():
    from jaxsusp.experiments.refinement_case import RefinementCase

    return RefinementCase(
        name="iwm_reliable_fuzzy",
        data={"seed_id": "002", "preset": "iwm_shao2016", "lmi": "conventional_hinf",
              "paper": "Shao, Naghdy, Du (MSSP 2016), seed 002",
              "ms": [238.0, 442.0], "delay": [0.0, 0.005],
              "bump": {"height": [0.03, 0.06], "length": 2.0, "speed": [5.0, 8.0]},
              "roads": [["B", [10.0, 25.0]], ["C", [5.0, 10.0]]],
              "weights": {"body_acc": 1.0},
              "constraints": ["defl", "motor_force", "tyre_load", "force"],
              "paper_bump": "iwm_reliable_fuzzy"},
        lmi_design=_refinement_lmi_design, verify=_refinement_verify,
        certify=_refinement_certify)


REFINEMENT_CASE = _refinement_case()
"""Seed 002's :class:`jaxsusp.experiments.refinement_case.RefinementCase`."""
