"""Gradient refinement of the LMI designs and a held-out comparison.

For each seed with an LMI state-feedback design (``cfg["seeds"]``, experiment ids), read
from the seed module's ``REFINEMENT_CASE`` (:mod:`jaxsusp.experiments.refinement_case`;
the modules are :data:`CASE_MODULES`):

1. the LMI design, straight from the synthesis module (cached within the run):
   seed 002 ``jaxsusp.synthesis.hinf.hinf_state_feedback`` on ``iwm_shao2016`` (Corollary 3, all four
   peak constraints, ``rho = 0.9435``); seed 000 ``jaxsusp.synthesis.delay_mixed.synthesize``
   (Theorem 1 by CCL, ``tau_bar = 20 ms``, ``gamma = 12`` below the passive norm 14.5, so
   the control acts, ``gamma2`` the paper's); seed 003 (full mode by default, or
   ``--set seeds=003``) the robust H-inf gain over the Burkan 2017 box
   (``fuzzy_hinf_state_feedback`` on its 8 corners, as quarter_adaptive_robust), trained on
   box plants and the paper's sine road with hard deflection and ``u_max = 2000 N`` force
   bounds; seed 001 (full mode, or ``--set seeds=001``) our certified output feedback
   (Algorithm 1, quarter_it2_nonfragile's re-verified record), trained under one Bernoulli
   network-delay history per sample and the Table-4 gain factor as actuator effectiveness;
2. :func:`jaxsusp.tune.refine` from that gain on a training batch of sampled plants, input
   delays and roads (bumps + ISO 8608 roads, :mod:`jaxsusp.tune` scenario mix): minimise the
   mean RMS body acceleration (normalised by the LMI's) subject to every hard peak ratio
   ``<= 1 - margin`` on every training sample (augmented Lagrangian, feasible iterates only,
   spectral-radius guard, early stopping on a validation batch);
3. evaluation of passive, ``lmi_<name>`` and ``refined_<name>`` on a held-out test batch
   (own seed, never used in training): mean / p95 / worst RMS, worst peak ratios, fraction
   violating any hard constraint, divergences; delay margin and closed-loop H-inf norm at the
   nominal plant, and whether the LMI's certified bound still holds for the refined gain;
4. sensitivities ``d rms / d tau`` and ``d rms / d ms`` from ``jax.grad`` on the paper's
   bump, checked against central differences;
5. ``refined_certified_<name>`` (:func:`case_certification`, seeds in ``certify.seeds``):
   the largest step ``s`` along ``K_lmi + s (K_refined - K_lmi)`` that the case's
   fixed-gain certificate (:mod:`jaxsusp.synthesis.fixed_gain`) accepts at the LMI's own
   level, peak bounds, uncertainty and delay range, found by bisection; evaluated like the
   other designs and appended last to ``designs``; then the trade curve
   (:func:`case_tradeoff`, ``comparison.certified_tradeoff``): the same bisection at stated
   levels ``(1 + r)`` times the LMI's, ``r`` in ``certify.relax``.

Each case declares its operating envelope (:func:`envelope`): the sampled ranges plus the
paper's disturbance up to the envelope's largest height. Its worst cases join the training
batch as constraint-only samples (:func:`training_batches`), every reported scenario is
flagged ``in_envelope`` with its reason, and a refined gain that still breaks, on the
in-envelope reported scenario, a bound its LMI start keeps is backtracked towards the LMI
gain (:func:`fallback`). Held-out statistics are also split by disturbance family and
speed band (:func:`by_family`, figure ``tune_<id>_by_family.png``).

``results.json``: ``cases`` holds one entry per seed shaped like a single experiment's
results (schema in ``docs/results.md``).
"""
from __future__ import annotations

import dataclasses
import functools
import importlib
import math
import time
import types

import jax
import jax.numpy as jnp
import numpy as np

from jaxsusp.experiments import common, config, records
from jaxsusp.experiments import refinement_case as rc
from jaxsusp import controllers as ctl
from jaxsusp import metrics, presets, roads, tune
from jaxsusp import montecarlo as mc

NAME = "tune_vs_lmi"
PAPER = ("gradient refinement (optax, augmented Lagrangian) of the LMI designs of seeds 000-004, "
         "compared on held-out sampled plants/delays/roads")

CASE_MODULES = ("iwm_reliable_fuzzy", "halfcar_mixed_delay", "quarter_adaptive_robust",
                "quarter_it2_nonfragile", "lateral_guaranteed_cost")
"""The seed modules with a refinement case (``REFINEMENT_CASE``), in the order full mode runs
them; adding a seed is adding its module here and its case to that module."""


def _load_cases() -> dict[str, rc.RefinementCase]:
    """Each :data:`CASE_MODULES` module's ``REFINEMENT_CASE``, by experiment name."""
    return {c.name: c for c in (importlib.import_module(f"jaxsusp.experiments.{m}").REFINEMENT_CASE
                                for m in CASE_MODULES)}


CASES = types.MappingProxyType(_load_cases())
"""Seed experiment name -> its :class:`jaxsusp.experiments.refinement_case.RefinementCase`."""

SEEDS = types.MappingProxyType({name: case.data for name, case in CASES.items()})
"""Seed experiment name -> its case's data (read-only; the CLI's ``--tune`` reads the names)."""

QUICK_SEEDS = ["iwm_reliable_fuzzy", "halfcar_mixed_delay"]
"""Seeds run by default in quick mode (``run all --quick`` stays short); full mode runs all."""


def resolve_seeds(seeds) -> list[str]:
    """Seed experiment names from names, ids (``"003"``, ``3``) or a comma list of them."""
    if isinstance(seeds, (str, int)) and not isinstance(seeds, bool):
        seeds = [x.strip() for x in str(seeds).split(",")] if isinstance(seeds, str) else [seeds]
    by_id = {int(sd["seed_id"]): k for k, sd in SEEDS.items()}
    out = []
    for s in seeds:
        if s in SEEDS:
            out.append(s)
            continue
        try:
            out.append(by_id[int(s)])
        except (KeyError, ValueError, TypeError):
            raise KeyError(f"seeds: {s!r} has no LMI design wired here; valid: "
                           f"{sorted(SEEDS)} or ids {sorted(sd['seed_id'] for sd in SEEDS.values())}"
                           ) from None
    return out


def default_config(quick: bool) -> dict:
    return {
        "seeds": list(QUICK_SEEDS) if quick else list(SEEDS),
        "sim": {"dt": 1e-3, "block_size": 256},
        "design": {"iwm_rho": 0.9435, "halfcar_gamma": 12.0, "halfcar_tau_bar": 0.02,
                   "halfcar_max_iter": 30, "burkan_rho": 1.0},
        # training bumps at the largest height of the range: the loop is linear, so a bump's
        # peaks scale with its height and the highest one bounds them all (the test batch
        # samples heights uniformly)
        "train": {"n": 16 if quick else 192, "horizon": 1.0 if quick else 3.0,
                  "bump_share": 0.25, "bump_at_max_height": True},
        "val": {"n": 16 if quick else 128},
        "test": {"n": 64 if quick else 2000, "horizon": 1.0 if quick else 3.0},
        "opt": {"steps": 20 if quick else 300, "lr": 0.02, "margin": 0.1, "inner_steps": 10,
                "val_every": 3 if quick else 5, "patience": 6 if quick else 10,
                "rel_floor": 0.05, "remat": False},
        "verify": {"n_tau": 2 if quick else 5, "n_omega": 800 if quick else 3000},
        # extra refinements at other training margins (Pareto curve of RMS vs violations)
        "pareto": {"margins": [] if quick else [0.0, 0.05, 0.2], "steps": 200},
        # the envelope's worst cases (envelope()) in the training batch; the same envelope
        # in quick mode (only the batches are smaller)
        # margin: on the worst cases (deterministic, the reported scenarios themselves) the
        # bound itself; the training margin is for generalising over random samples
        "envelope": {"worst_case": True, "margin": 0.0},
        "by_family": {"bands": 2},
        "sensitivity": {"seed": "iwm_reliable_fuzzy", "n_points": 3 if quick else 9,
                        "horizon": 1.0 if quick else 3.0, "fd_h_tau": 1e-4, "fd_h_ms": 0.5},
        # refined_certified_<lmi> (case_certification): the seeds certified (quick mode: the
        # quick seeds; a seed without a fixed-gain certificate reports why), the bisection's
        # tolerance on the step s and its halvings
        "certify": {"seeds": list(QUICK_SEEDS) if quick else list(SEEDS), "tol": 1e-3,
                    "max_iter": 20,
                    # the trade curve (case_tradeoff): the same bisection at stated levels
                    # (1 + relax) times the LMI's
                    "relax": [0.05, 0.1] if quick else [0.01, 0.02, 0.05, 0.1, 0.2]},
    }


def _seeds(v):
    out = resolve_seeds(v)
    if not out:
        raise ValueError("no seed given")
    return out


def _certify_seeds(v):
    """Seeds to certify: names or ids as ``seeds``; empty (``[]``, ``""``) for none."""
    return [] if v in ([], "", None) else resolve_seeds(v)


def _relax_levels(v):
    """Relative level increases of the trade curve: a list of numbers in ``(0, 1]``,
    increasing; empty for none."""
    if v in ([], "", None):
        return []
    vals = list(v) if isinstance(v, (list, tuple)) else [v]
    if not all(isinstance(x, (int, float)) and not isinstance(x, bool) and 0 < x <= 1
               for x in vals) or sorted(set(vals)) != vals:
        raise ValueError(f"certify.relax must be increasing numbers in (0, 1] (relative "
                         f"level increase), got {v!r}")
    return [float(x) for x in vals]


CONFIG_SPEC = {
    "seeds": config.S(what=f"seed experiment names or ids, from {sorted(SEEDS)}", check=_seeds),
    "certify.seeds": config.S(what="seeds whose refined gain is certified (names or ids; "
                                   "[] for none)", check=_certify_seeds),
    "certify.tol": config.S("(0, 1)", "", "bisection tolerance on the step s"),
    "certify.max_iter": config.S("[1, 60]", "", "bisection halvings"),
    "certify.relax": config.S(what="relative level increases of the certified trade curve "
                                   "(increasing, in (0, 1]; [] for none)", check=_relax_levels),
    "sensitivity.seed": config.S(what="seed experiment", choices=tuple(SEEDS)),
    "design.halfcar_gamma": config.S("(0, 1e6]", "", "H-infinity level"),
    "opt.lr": config.S("(0, 10]", "", "learning rate"),  # BY_NAME's lr is an axle distance
    "by_family.bands": config.S("[1, 10]", "", "speed bands per disturbance family"),
}


def validate_config(cfg: dict) -> None:
    """Every record long enough for the step."""
    for h in ("train.horizon", "test.horizon", "sensitivity.horizon"):
        config.check_steps(cfg, "sim.dt", h)


def n_units(cfg) -> int:
    return 3 * len(resolve_seeds(cfg["seeds"])) + 1


# --------------------------------------------------------------------------------------
# LMI designs (cached within one run: the key is the design settings)


@functools.lru_cache(maxsize=8)
def _cached_design(seed: str, settings: tuple):
    t0 = time.perf_counter()
    d = CASES[seed].lmi_design(dict(settings))
    return d, time.perf_counter() - t0


def lmi_design(seed: str, settings: tuple):
    """The seed's LMI design and its solve time [s], cached within the run by ``settings``
    (:func:`lmi_settings`); raises ``KeyError`` for a seed without a case."""
    if seed not in CASES:
        raise KeyError(f"no LMI design wired for seed {seed!r}; valid: {sorted(SEEDS)}")
    return _cached_design(seed, settings)


def verify(seed, cfg, K, design) -> dict:
    """Delay margin [s] and closed-loop H-inf norm at the nominal plant
    (jaxsusp.synthesis.analysis), and whether the LMI's certified bound holds for gain ``K``
    (the case's own verification)."""
    return CASES[seed].verify(cfg, np.asarray(K, float), design)


# --------------------------------------------------------------------------------------
# batches


def batch(seed, cfg, which) -> tune.Batch:
    """The seed's ``which`` (``train``, ``val``, ``test``) batch (its case's own streams)."""
    return CASES[seed].batch(cfg, which)


# a case's controller (u = K x or u = K y) and trainable policy, from its data alone
controller = rc.controller
policy = rc.policy


# --------------------------------------------------------------------------------------
# evaluation on a batch


@functools.partial(jax.jit, static_argnames=("block_size",))
def _sim_batch(controller, batch, block_size):
    return tune.simulate_batch(controller, batch, block_size=block_size)


def _test_metrics(controller, batch, names, constraints, cfg, metric="body_acc"):
    res = _sim_batch(controller, batch, int(cfg["sim"]["block_size"]))
    m = {k: np.asarray(v) for k, v in metrics.summary(res).items()}
    div = m["diverged"]
    ok = ~div
    out = {"n": int(len(div)), "n_diverged": int(div.sum())}
    for o in dict.fromkeys((metric, "body_acc", "pitch_acc")):
        if f"rms_{o}" in m:
            x = m[f"rms_{o}"][ok]
            out[f"rms_{o}_mean"] = float(x.mean()) if x.size else math.nan
            out[f"rms_{o}_p95"] = float(np.percentile(x, 95)) if x.size else math.nan
            out[f"rms_{o}_max"] = float(x.max()) if x.size else math.nan
    rat = {o: m[f"peak_{o}_ratio"] for o in constraints}
    cs = mc.constraint_stats(rat, div)
    for o, v in cs["per_constraint"].items():  # worst over the batch, flat (docs/results.md)
        out[f"peak_{o}_ratio_max"] = v["worst_ratio"]
    out["fraction_violating_any"] = 1.0 - cs["fraction_satisfied"]
    out["worst_ratio"] = cs["worst_ratio"]
    return out, m


def nominal_scenario(seed, controller, cfg) -> tuple[dict, dict, object]:
    """The paper's disturbance on the nominal plant, no delay (re-simulable scenario entry):
    ``(metrics, disturbance description, trace)``."""
    return CASES[seed].nominal(controller, cfg)


# --------------------------------------------------------------------------------------
# operating envelope, its worst cases in the training batch, fallback


WORST_CASE_START = rc.WORST_CASE_START


def _paper_disturbance(sd) -> dict:
    """The reported nominal scenario's disturbance parameters (SI)."""
    if "paper_sine" in sd:
        return {"kind": "sine", **roads.PAPER_SINES[sd["paper_sine"]]}
    if sd["preset"] is None:
        return {"kind": "single_lane_change", "sw_deg": 40.0, "period": 4.0}
    return {"kind": "bump", **roads.PAPER_BUMPS[sd["paper_bump"]]._asdict()}


def nominal_params(sd) -> dict:
    """The sampled parameters' values in the reported nominal scenario (SI; delay 0 s,
    effectiveness 1)."""
    if sd["preset"] is None:
        return {"ne": 0.0, "input_delay": 0.0}
    pp = presets.PRESETS[sd["preset"]].params
    if "box" in sd:
        return {k: float(pp[k]) for k in sd["box"]}
    if "sampling" in sd:
        return {**{k: float(pp[k]) for k in sd["sampling"] if k != "effectiveness"},
                "effectiveness": 1.0}
    return {"ms": float(pp["ms"]), "input_delay": 0.0}


def _plant_ranges(sd) -> dict:
    """Sampled plant, delay and actuator ranges ``name -> [lo, hi]`` (SI)."""
    if "box" in sd:
        return {k: list(v) for k, v in sd["box"].items()}
    if sd["preset"] is None:
        return {k: list(sd["sampling"][k]) for k in ("ne", "input_delay")}
    if "sampling" in sd:
        return {k: list(v) for k, v in sd["sampling"].items()}
    return {"ms": list(sd["ms"]), "input_delay": list(sd["delay"])}


def envelope(seed: str) -> dict:
    """The operating envelope the seed's hard constraints are trained for (SI units).

    **Arguments:**

    - `seed`: a :data:`SEEDS` name.

    **Returns:**

    ``{"plant": name -> [lo, hi], "delay": ..., "bumps" | "roads" | "sines" | "lane_changes":
    disturbance families, "worst_case_training": the worst-case samples added to the
    training batch}``. A family's ``trained_on`` says how its worst case enters training.
    The envelope does not depend on quick mode (only the batch sizes do).

    **Raises:**

    `KeyError` naming `seed` if it has no entry in :data:`SEEDS`.
    """
    if seed not in SEEDS:
        raise KeyError(f"seed: {seed!r} has no refinement case; valid: {sorted(SEEDS)}")
    sd = SEEDS[seed]
    pd = _paper_disturbance(sd)
    env = {"plant": _plant_ranges(sd), "units": "SI (m, m/s, s, kg, Hz, deg for sw_deg)"}
    if "delay_process" in sd:
        env["delay"] = {"kind": "bernoulli_two_interval", **sd["delay_process"]}
    elif "box" in sd:
        env["delay"] = {"kind": "none", "seconds": [0.0, 0.0]}
    else:
        env["delay"] = {"kind": "per_sample", "seconds": list(_plant_ranges(sd)["input_delay"])}
    if pd["kind"] == "bump":
        b = sd["bump"]
        env["bumps"] = [
            {"family": "sampled", "height": list(b["height"]), "length": float(b["length"]),
             "speed": list(b["speed"]),
             "trained_on": "every training bump at the family's largest height, speeds and "
                           "plants sampled (linear loop: peaks scale with the height)"},
            {"family": "paper", "height": [0.0, float(pd["height"])],
             "length": float(pd["length"]), "speed": [float(pd["speed"])] * 2,
             "trained_on": "worst-case samples: this bump at the largest height on the "
                           "nominal plant and the plant/delay extremes (worst_case_training)"}]
        env["roads"] = [{"road_class": c, "speed": list(v),
                         "trained_on": "sampled ISO 8608 roads (statistical: no worst case)"}
                        for c, v in sd["roads"]]
    elif pd["kind"] == "sine":
        s = sd["sine"]
        env["sines"] = [{"family": "sampled", "amplitude": list(s["amplitude"]),
                         "frequency": list(s["frequency"]),
                         "trained_on": "every training sine at the largest amplitude, "
                                       "frequencies and plants sampled; worst-case samples: "
                                       "the paper's sine at that amplitude"}]
    else:
        s = sd["sampling"]
        env["lane_changes"] = [{"family": "sampled", "sw_deg": list(s["sw_deg"]),
                                "period": list(s["period"]), "speed": sd["speed_kmh"] / 3.6,
                                "trained_on": "sampled lane changes; worst-case samples: the "
                                              "paper's 40 deg / 4 s lane change at Ne = -1, 0, 1"}]
    env["worst_case_training"] = [{"name": w["name"], "params": w["params"],
                                   "disturbance": w["disturbance"]} for w in _worst_cases(sd)]
    return env


def _max_height(sd) -> float:
    """The envelope's largest height [m] at the reported disturbance's length and speed."""
    pd = _paper_disturbance(sd)
    if pd["kind"] == "bump":
        return float(pd["height"])
    if pd["kind"] == "sine":
        return float(max(sd["sine"]["amplitude"][1], pd["amplitude"]))
    return float(max(sd["sampling"]["sw_deg"][1], pd["sw_deg"]))


def _worst_cases(sd) -> list[dict]:
    """The worst-case training samples: the reported disturbance at the envelope's largest
    height (amplitude) on the nominal plant (the reported scenario itself) and on the
    extremes of the sampled ranges (each range's ends, delay 0 and its maximum)."""
    pd = dict(_paper_disturbance(sd))
    big = _max_height(sd)
    key = {"bump": "height", "sine": "amplitude", "single_lane_change": "sw_deg"}[pd["kind"]]
    pd[key] = big
    nom = nominal_params(sd)
    pts = [("nominal", nom)]
    if pd["kind"] == "single_lane_change":
        pts += [(f"ne{v:+.0f}", {**nom, "ne": v}) for v in sd["sampling"]["ne"]]
    elif "box" in sd:
        pts += [("ms_hi", {**nom, "ms": float(sd["box"]["ms"][1])})]
    elif "sampling" in sd:
        pts += [(f"ms_{e}", {**nom, "ms": float(v)}) for e, v in zip(("lo", "hi"),
                                                                      sd["sampling"]["ms"])]
    else:
        dmax = float(sd["delay"][1])
        pts += [("nominal_delay_max", {**nom, "input_delay": dmax})]
        pts += [(f"ms_{e}{'_delay_max' if d else ''}", {**nom, "ms": float(v), "input_delay": d})
                for e, v in zip(("lo", "hi"), sd["ms"]) for d in (0.0, dmax)]
    return [{"name": f"worst_{pd['kind']}_{nm}", "params": p, "disturbance": dict(pd)}
            for nm, p in pts]


def _worst_case_batch(seed, cfg, train) -> tuple[tune.Batch, list[dict]]:
    """The worst-case samples (:func:`_worst_cases`) as a :class:`jaxsusp.tune.Batch` shaped
    like ``train`` (same step, horizon, parameter keys and delay layout)."""
    from jaxsusp.discretize import discretize

    sd = SEEDS[seed]
    wcs = _worst_cases(sd)
    k = len(wcs)
    dt = float(train.dt)
    t = np.arange(train.n_steps) * dt
    col = lambda name: np.array([float(w["params"][name]) for w in wcs])  # noqa: E731
    w, plant_c, extra = CASES[seed].worst_case_signals(t, wcs)
    plant = discretize(plant_c, dt)
    n_sc = int(np.max(np.asarray(train.params["scenario"]))) + 1
    params = {}
    for name in train.params:
        if name == "scenario":  # an index past the sampled mix: never a held-out family
            params[name] = np.full(k, n_sc)
        elif name in extra:
            params[name] = extra[name]
        else:
            params[name] = col(name)
    delay = None
    if train.delay is not None and np.ndim(train.delay) == 2:
        delay = jnp.zeros((k, train.n_steps))  # the reported scenario is delay-free
    elif train.delay is not None:
        delay = jnp.asarray(col(tune.DELAY_KEY))
    eff = None if train.effectiveness is None else jnp.asarray(col(tune.EFFECT_KEY))
    if train.u_max is not None:
        raise NotImplementedError("worst-case samples for a saturated batch (u_max)")
    md = float(np.max(col(tune.DELAY_KEY))) if tune.DELAY_KEY in wcs[0]["params"] else 0.0
    b = tune.Batch(plant, jnp.asarray(w), delay, eff,
                   {n: jnp.asarray(v) for n, v in params.items()}, md, dt)
    return b, wcs


def _concat_batches(a: tune.Batch, b: tune.Batch) -> tune.Batch:
    """Samples of ``a`` then ``b`` (same step, horizon, keys; plant fields broadcast to the
    sample axis first: a field that does not depend on the sampled parameters is stored
    once)."""
    from jaxsusp.discretize import DiscretePlant

    def plant_leaves(p, n):
        out = {}
        for f, nd in DiscretePlant.event_ndims.items():
            x = getattr(p, f)
            out[f] = None if x is None else jnp.broadcast_to(x, (n,) + tuple(x.shape[-nd:]))
        return out

    pa, pb = plant_leaves(a.plant, a.n), plant_leaves(b.plant, b.n)
    plant = dataclasses.replace(a.plant, **{f: None if pa[f] is None else
                                            jnp.concatenate([pa[f], pb[f]]) for f in pa})
    if a.delay is None and b.delay is None:
        delay = None
    else:
        # per-sample delays (N,) or histories (N, T): samples on the first axis either way
        da = a.delay if a.delay is not None else jnp.zeros((a.n,) + b.delay.shape[1:])
        db = b.delay if b.delay is not None else jnp.zeros((b.n,) + a.delay.shape[1:])
        delay = jnp.concatenate([da, db])
    eff = None
    if a.effectiveness is not None or b.effectiveness is not None:
        eff = jnp.concatenate([jnp.ones(a.n) if a.effectiveness is None else a.effectiveness,
                               jnp.ones(b.n) if b.effectiveness is None else b.effectiveness])
    params = {k: jnp.concatenate([jnp.asarray(a.params[k]), jnp.asarray(b.params[k])])
              for k in a.params}
    return tune.Batch(plant, jnp.concatenate([a.w, b.w]), delay, eff, params,
                      max(a.max_delay, b.max_delay), a.dt, None)


def worst_case_limits(lmi_ratios, margin: float) -> np.ndarray:
    """Training limits on the worst-case samples' peak ratios.

    **Arguments:**

    - `lmi_ratios`: ``(k, c)`` peak ratios [-] of the LMI gain on the worst-case samples.
    - `margin`: the worst cases' margin [-], in ``[0, 1)`` (``envelope.margin``).

    **Returns:**

    ``(k, c)`` limits: ``1 - margin`` where the LMI gain meets it (the margin is kept), ``1``
    (the bound) where the LMI gain meets the bound without the margin, and the LMI's own
    ratio where it breaks the bound (not worse than the warm start, which stays feasible).
    """
    r = np.asarray(lmi_ratios, float)
    return np.where(r <= 1.0 - margin, 1.0 - margin, np.maximum(r, 1.0))


def _relaxed(wc: tune.Batch, lmi_ratios, constraints, names, margin,
             wc_margin) -> tune.Batch:
    """``wc`` with each constrained bound scaled so that the training constraint ``ratio <=
    1 - margin`` on that sample reads ``ratio <= worst_case_limits(lmi_ratios, wc_margin)``
    in the true bound. ``lmi_ratios`` ``(k, c)`` peak ratios of the LMI gain on ``wc``."""
    lim = worst_case_limits(lmi_ratios, wc_margin)
    # 1e-9: where the limit is the LMI's own ratio the warm start must come out feasible,
    # not on the boundary by rounding
    f = lim / (1.0 - margin) * (1.0 + 1e-9)
    bnd = np.array(np.broadcast_to(np.asarray(wc.plant.bounds),
                                   (wc.n, len(names))), dtype=float)
    for j, o in enumerate(constraints):
        bnd[:, list(names).index(o)] *= f[:, j]
    return dataclasses.replace(wc, plant=dataclasses.replace(wc.plant, bounds=jnp.asarray(bnd)))


def _ratio_keys(m) -> dict:
    return {k: v for k, v in m.items() if k.startswith("peak_") and k.endswith("_ratio")}


def _scenario_verdict(m_lmi: dict, m: dict) -> dict:
    """Per bounded output of a scenario: the LMI's and this design's ratio; ``ok`` when this
    design keeps every bound the LMI keeps (``None``/NaN ratio: diverged, a failure)."""
    bad = []
    for k, v0 in _ratio_keys(m_lmi).items():
        v = m.get(k)
        v = math.inf if v is None or not math.isfinite(float(v)) else float(v)
        if v0 is not None and math.isfinite(float(v0)) and float(v0) <= 1.0 and v > 1.0:
            bad.append(k[5:-6])
    return {"ok": not bad, "breaks": bad}


def fallback(seed, cfg, sd, K0, K1, train, margin, names, policy, m_lmi, ev_train) -> tuple:
    """``K1`` if it keeps, on the in-envelope reported scenario, every bound the LMI gain
    keeps (``m_lmi``: the LMI's metrics there), else the largest step ``s`` (bisection, 10
    halvings) along ``K0 + s (K1 - K0)`` that does so while staying feasible on the training
    batch (every ratio ``<= 1 - margin``, no divergence, spectral radius < 1; ``K1`` itself
    is an accepted iterate of the refinement, so feasible). ``ev_train(K, batch)``: the
    case's jitted :func:`jaxsusp.tune.evaluate`. Returns ``(K, info)``."""
    gains = None if policy.gains is None else jax.jit(policy.gains)
    dsteps = (np.zeros(train.n, int) if train.delay is None or np.ndim(train.delay) == 2
              else np.round(np.asarray(train.delay) / train.dt).astype(int))

    def keeps(K):
        m, _, _ = nominal_scenario(seed, controller(sd, K), cfg)
        return _scenario_verdict(m_lmi, m)

    def feasible(K):
        e = ev_train(jnp.asarray(K), train)
        if float(jnp.max(e.ratios)) > 1.0 - margin + 1e-12 or bool(jnp.any(e.diverged)):
            return False
        return gains is None or bool(np.all(tune.spectral_radius(
            train.plant, gains(jnp.asarray(K), train), dsteps) < 1.0))

    v = keeps(K1)
    info = {"applied": False, "step": 1.0, "breaks_before": v["breaks"],
            "rule": "largest s in [0, 1] (bisection, 10 halvings) with K0 + s (K1 - K0) "
                    "keeping every bound the LMI keeps on the in-envelope reported "
                    "scenario and feasible on the training batch"}
    if v["ok"]:
        return K1, info
    lo, hi = 0.0, 1.0
    for _ in range(10):
        mid = 0.5 * (lo + hi)
        Km = K0 + mid * (K1 - K0)
        if keeps(Km)["ok"] and feasible(Km):
            lo = mid
        else:
            hi = mid
    info.update(applied=True, step=lo)
    return K0 + lo * (K1 - K0), info


def training_batches(seed, cfg, sampled, K0, names, ev_train):
    """The training batch for a margin: the sampled batch plus the envelope's worst cases
    (``cfg["envelope"]["worst_case"]``), each constrained to :func:`worst_case_limits` of
    the LMI gain's ratios and weighted 0 in the objective (they constrain, the sampled mix
    sets the objective).

    **Arguments:**

    - `seed`, `cfg`: the case and its config.
    - `sampled`: the sampled training :class:`jaxsusp.tune.Batch` ``(N,)``.
    - `K0`: the LMI gain (the policy's parameters).
    - `names`: the plant's output names.
    - `ev_train`: ``(K, batch) -> jaxsusp.tune.Evaluation`` (jitted; one compilation serves
      the batch before and after its worst cases' bounds are set).

    **Returns:**

    ``(train_for, worst_cases, lmi_ratios, ev0)``: ``train_for(margin)`` the training batch
    ``(N + k,)`` for a training margin; the worst-case descriptions (:func:`_worst_cases`,
    empty when disabled); the LMI's ``(k, c)`` peak ratios on them (``None`` when disabled);
    the LMI gain's evaluation on the training batch (its RMS sets the objective's scales).
    """
    sd = SEEDS[seed]
    use_wc = bool(cfg.get("envelope", {}).get("worst_case", True))
    wc_margin = float(cfg.get("envelope", {}).get("margin", 0.0))
    if not use_wc:
        return (lambda margin: sampled), [], None, ev_train(jnp.asarray(K0), sampled)
    wc, wcs = _worst_case_batch(seed, cfg, sampled)
    ow = tune.OBJECTIVE_WEIGHT_KEY
    a = dataclasses.replace(sampled, params={**sampled.params, ow: jnp.ones(sampled.n)})
    b0 = dataclasses.replace(wc, params={**wc.params, ow: jnp.zeros(wc.n)})
    ev0 = ev_train(jnp.asarray(K0), _concat_batches(a, b0))
    wc_lmi = np.asarray(ev0.ratios)[sampled.n:]

    def train_for(margin):
        b = _relaxed(b0, wc_lmi, sd["constraints"], names, margin, wc_margin)
        return _concat_batches(a, b)

    return train_for, wcs, wc_lmi, ev0


def _envelope_flags(sd, sc: dict, wcs: list[dict]) -> dict:
    """``in_envelope``, the reason and the worst-case training samples of a reported
    scenario."""
    name = sc["name"]
    if name == "heldout_test_batch":
        return {"in_envelope": True, "envelope_reason":
                "drawn from the envelope's own distributions (a key never used in "
                "training); random roads have no worst case: statistical",
                "worst_case_in_training": None, "statistical": True}
    if name == "paper_bump_bernoulli_delay":
        return {"in_envelope": False, "envelope_reason":
                "its peaks are the worst over many random delay realisations; training sees "
                "one history per sample, so this worst case is not trained (verdict kept)",
                "worst_case_in_training": None, "statistical": True}
    d = sc["disturbance"]
    nom = nominal_params(sd)
    lo_hi = _plant_ranges(sd)
    inside = all(lo_hi[k][0] <= v <= lo_hi[k][1] for k, v in nom.items() if k in lo_hi)
    pd = _paper_disturbance(sd)
    if pd["kind"] == "bump":
        same = (math.isclose(d["length"], pd["length"]) and math.isclose(d["speed"], pd["speed"])
                and d["height"] <= _max_height(sd) * (1 + 1e-12))
    elif pd["kind"] == "sine":
        same = (math.isclose(d["frequency"], pd["frequency"])
                and d["amplitude"] <= _max_height(sd) * (1 + 1e-12))
    else:
        same = (math.isclose(d["period"], pd["period"])
                and d["steering_wheel_deg"] <= _max_height(sd) * (1 + 1e-12))
    wc = [w["name"] for w in wcs if w["params"] == nom]
    if inside and same and wc:
        return {"in_envelope": True, "envelope_reason":
                "the paper's disturbance family at or below the envelope's largest height, "
                "nominal plant inside the sampled ranges; its worst case (the same "
                "disturbance at the largest height on this plant) is a training sample",
                "worst_case_in_training": wc, "statistical": False}
    return {"in_envelope": False, "envelope_reason": "outside the declared envelope "
            "(disturbance or plant beyond the trained ranges)", "worst_case_in_training": None,
            "statistical": False}


# --------------------------------------------------------------------------------------
# held-out statistics per disturbance family and speed band


def _group_stats(ps: dict, sel: np.ndarray, constraints, outs) -> dict:
    """Held-out statistics of one design on the samples ``sel`` ``(N,)`` bool, as
    :func:`_test_metrics` computes them on the whole batch."""
    div = np.asarray(ps["diverged"])[sel]
    out = {"n": int(sel.sum()), "n_diverged": int(div.sum())}
    for o in outs:
        if f"rms_{o}" in ps:
            x = np.asarray(ps[f"rms_{o}"])[sel][~div]
            out[f"rms_{o}_mean"] = float(x.mean()) if x.size else math.nan
            out[f"rms_{o}_p95"] = float(np.percentile(x, 95)) if x.size else math.nan
            out[f"rms_{o}_max"] = float(x.max()) if x.size else math.nan
    cs = mc.constraint_stats({o: np.asarray(ps[f"peak_{o}_ratio"])[sel] for o in constraints},
                             div)
    out["fraction_violating_any"] = 1.0 - cs["fraction_satisfied"]
    out["worst_ratio"] = cs["worst_ratio"]
    return out


def by_family(seed, cfg, test, per_sample: dict, lmi_name: str, ref_name: str) -> dict:
    """Held-out statistics split by disturbance family and band.

    **Arguments:**

    - `seed`, `cfg`: the case and its config (``by_family.bands``: bands per family, equal
      widths over the family's sampled range, the last one closed).
    - `test`: the held-out :class:`jaxsusp.tune.Batch` ``(N,)``.
    - `per_sample`: design name -> :func:`jaxsusp.metrics.summary` arrays ``(N,)``.
    - `lmi_name`, `ref_name`: the LMI and refined designs.

    **Returns:**

    ``{"metric", "band_variable", "rows": [{"family", "band": [lo, hi] | None (whole
    family), "n", "designs": name -> stats, "reduction_vs_lmi", "lmi_reduction_vs_passive"}]}``
    with the statistics of :func:`_test_metrics` on each row's samples.
    """
    sd = SEEDS[seed]
    o = _metric(sd)
    outs = tuple(dict.fromkeys((o, "body_acc", "pitch_acc")))
    labels, fam, var, val, ranges = CASES[seed].test_families(cfg, test)
    nb = int(cfg.get("by_family", {}).get("bands", 2))
    rows = []
    for i, lab in enumerate(labels):
        in_f = fam == i
        if not in_f.any():
            continue
        groups = [(None, in_f)]
        if var is not None and ranges[i][1] > ranges[i][0] and nb > 1:
            edges = np.linspace(ranges[i][0], ranges[i][1], nb + 1)
            b = np.clip(np.searchsorted(edges, val, side="right") - 1, 0, nb - 1)
            groups += [([float(edges[j]), float(edges[j + 1])], in_f & (b == j))
                       for j in range(nb)]
        for band, sel in groups:
            if not sel.any():
                continue
            st = {nm: _group_stats(ps, sel, sd["constraints"], outs)
                  for nm, ps in per_sample.items()}
            key = f"rms_{o}_mean"
            rows.append({"family": lab, "band": band, "n": int(sel.sum()), "designs": st,
                         "reduction_vs_lmi": 1.0 - st[ref_name][key] / st[lmi_name][key],
                         "lmi_reduction_vs_passive":
                             1.0 - st[lmi_name][key] / st["passive"][key]})
    return {"metric": f"rms_{o}", "band_variable": var,
            "band_unit": {"speed": "m/s", "frequency": "Hz", None: None}[var],
            "bands_per_family": nb, "rows": rows,
            "note": "band null: the whole family; bands split the family's sampled range "
                    "into equal widths (last closed); reduction_vs_lmi = 1 - refined / LMI "
                    "mean RMS"}


def _family_figure(sd, fam, out_dir):
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    rows = fam["rows"]
    lab = [r["family"] + ("" if r["band"] is None else
                          f"\n{r['band'][0]:.3g}-{r['band'][1]:.3g} {fam['band_unit']}")
           for r in rows]
    x = np.arange(len(rows))
    fig, ax = plt.subplots(figsize=(max(5.0, 0.9 * len(rows) + 2), 3.6))
    ax.bar(x - 0.2, [100 * r["reduction_vs_lmi"] for r in rows], 0.4, label="refined vs LMI")
    ax.bar(x + 0.2, [100 * r["lmi_reduction_vs_passive"] for r in rows], 0.4,
           label="LMI vs passive")
    ax.axhline(0.0, color="k", lw=0.6)
    ax.set_xticks(x, lab, fontsize=7)
    ax.set_ylabel(f"held-out mean {fam['metric']} reduction [%]")
    ax.set_title(f"seed {sd['seed_id']}: improvement per disturbance family")
    ax.legend(fontsize=7)
    return common.save_figure(fig, out_dir / f"tune_{sd['seed_id']}_by_family.png")


# --------------------------------------------------------------------------------------
# one seed: its config


def case_config(sd, cfg) -> dict:
    """``cfg`` with the seed's own step and horizon (``sd["sim"]``), if it has them."""
    if "sim" not in sd:
        return cfg
    h = float(sd["sim"]["horizon"])
    return {**cfg, "sim": {**cfg["sim"], "dt": float(sd["sim"]["dt"])},
            "train": {**cfg["train"], "horizon": h}, "test": {**cfg["test"], "horizon": h}}


def _metric(sd) -> str:
    """The output whose RMS the case minimises (``body_acc`` unless the seed says)."""
    return sd.get("metric", "body_acc")


def lmi_settings(cfg) -> tuple:
    """The run's LMI design settings as a hashable key (:func:`lmi_design`)."""
    return tuple(sorted(cfg["design"].items()))


# --------------------------------------------------------------------------------------
# one seed, in stages: setup -> training batches -> refinement -> held-out evaluation ->
# results entry


@dataclasses.dataclass(frozen=True)
class CaseSetup:
    """A seed's case with its own config (:func:`case_config`), the continuous nominal plant
    ``plant0`` (output ``names``), the LMI ``design``, its solve time ``lmi_secs`` [s] and
    gain ``K0`` ``(m, n_y)``."""

    seed: str
    case: rc.RefinementCase
    cfg: dict
    plant0: object
    names: tuple
    design: object
    lmi_secs: float
    K0: np.ndarray

    @property
    def sd(self) -> dict:
        """The case's data."""
        return self.case.data


@dataclasses.dataclass(frozen=True)
class CaseTraining:
    """The batches of one case: ``sampled`` (training samples ``(N,)``), ``val``, ``test``;
    ``train`` ``(N + k,)`` with the worst cases at the training margin, ``train_for(margin)``
    for another margin; the worst cases ``wcs`` and the LMI's ``(k, c)`` ratios on them
    ``wc_lmi`` (``None`` when disabled); ``ev_train(K, batch)`` the jitted evaluation;
    ``scales`` the objective's per-output normalisation (LMI's training RMS, SI); ``opt``
    the optimiser settings (``cfg["opt"]`` with the case's own)."""

    sampled: tune.Batch
    val: tune.Batch
    test: tune.Batch
    train: tune.Batch
    train_for: object
    wcs: list
    wc_lmi: object
    ev_train: object
    scales: dict
    opt: dict
    use_wc: bool
    wc_margin: float


@dataclasses.dataclass(frozen=True)
class CaseRefinement:
    """The refinement result ``r`` (:func:`jaxsusp.tune.refine`), its objective and policy,
    the gain kept ``K1`` ``(m, n_y)`` after the fallback, and the fallback's record."""

    r: object
    obj: tune.Objective
    policy: object
    K1: np.ndarray
    fallback: dict


@dataclasses.dataclass(frozen=True)
class CaseEvaluation:
    """Held-out statistics ``held`` (design -> :func:`_test_metrics`), per-sample arrays
    ``per_sample``, the nominal scenario's metrics ``bump``, its description ``bdesc`` and
    traces; the verifications ``ver`` (design -> dict) and the controllers ``ctrls``."""

    lmi_name: str
    ref_name: str
    ctrls: dict
    held: dict
    per_sample: dict
    bump: dict
    bdesc: dict
    traces: dict
    ver: dict


def _stopwatch():
    """``(timings, lap)``: ``lap(name)`` stores the seconds since the previous lap."""
    tm, tic = {}, [time.perf_counter()]

    def lap(name):
        tm[name] = time.perf_counter() - tic[0]
        tic[0] = time.perf_counter()

    return tm, lap


def case_setup(seed: str, cfg: dict) -> CaseSetup:
    """The seed's case, config, nominal plant and LMI design (cached within the run)."""
    case = CASES[seed]
    cfg = case_config(case.data, cfg)
    plant0 = case.plant0()
    design, secs = lmi_design(seed, lmi_settings(cfg))
    return CaseSetup(seed, case, cfg, plant0, plant0.output_names, design, secs,
                     np.asarray(design.gain, float))


def case_training(st: CaseSetup) -> CaseTraining:
    """Training (with the envelope's worst cases), validation and test batches and the
    objective's scales: the LMI gain's mean training RMS (``J = 1`` at the warm start)."""
    sd, cfg, names = st.sd, st.cfg, st.names
    sampled, val, test = (st.case.batch(cfg, w) for w in ("train", "val", "test"))
    base = tune.Objective(sd["weights"], sd["constraints"])
    use_wc = bool(cfg.get("envelope", {}).get("worst_case", True))
    wc_margin = float(cfg.get("envelope", {}).get("margin", 0.0))
    ev_train = jax.jit(lambda K, b: tune.evaluate(st.case.controller(K), b, base, names))
    train_for, wcs, wc_lmi, ev0 = training_batches(st.seed, cfg, sampled, st.K0, names,
                                                   ev_train)
    oc = {**cfg["opt"], **sd.get("opt", {})}
    train = train_for(float(oc["margin"]))
    scales = {o: float(jnp.mean(ev0.rms[:sampled.n, list(names).index(o)]))
              for o in sd["weights"]}
    return CaseTraining(sampled, val, test, train, train_for, wcs, wc_lmi, ev_train, scales,
                        oc, use_wc, wc_margin)


def case_refinement(st: CaseSetup, tr: CaseTraining, lap) -> CaseRefinement:
    """:func:`jaxsusp.tune.refine` from the LMI gain, then :func:`fallback`: no refined gain
    worse than its LMI start on the in-envelope reported scenario."""
    sd, oc = st.sd, tr.opt
    obj = tune.Objective(sd["weights"], sd["constraints"], scales=tr.scales,
                         margin=float(oc["margin"]))
    pol = st.case.policy(st.K0)
    r = tune.refine(pol, tr.train, obj, st.names, val=tr.val, remat=bool(oc["remat"]),
                    steps=int(oc["steps"]), lr=float(oc["lr"]),
                    inner_steps=int(oc["inner_steps"]), val_every=int(oc["val_every"]),
                    patience=int(oc["patience"]), rel_floor=float(oc["rel_floor"]),
                    progress=True, desc=f"refine {sd['seed_id']}")
    lap("refine")
    m_lmi0, _, _ = st.case.nominal(st.case.controller(st.K0), st.cfg)
    K1, fb = fallback(st.seed, st.cfg, sd, st.K0, np.asarray(r.params, float), tr.train,
                      obj.margin, st.names, pol, m_lmi0, tr.ev_train)
    lap("fallback")
    return CaseRefinement(r, obj, pol, K1, fb)


@dataclasses.dataclass(frozen=True)
class CaseCertification:
    """The case's ``refined_certified_<lmi>`` design (:func:`case_certification`): its
    ``name``, gain ``K = K0 + s (K1 - K0)`` ``(m, n_y)`` (``None`` when there is none, with
    the ``reason``), the bisection's :class:`jaxsusp.synthesis.fixed_gain.StepResult`
    ``step``, the fixed-gain certificate at ``K`` (``cert``) and the wall time [s]."""

    name: str
    K: np.ndarray | None
    step: object = None
    cert: object = None
    seconds: float = 0.0
    reason: str = ""


def certify_refined(certify, design, K0, K1, *, tol: float = 1e-3, max_iter: int = 20):
    """The largest certified step from the LMI gain ``K0`` towards the refined ``K1``.

    **Arguments:**

    - `certify`: the case's ``certify(K, design)`` (fixed-gain certificate at the LMI
      design's own level, peak bounds, uncertainty and delay range).
    - `design`: the LMI design; `K0`, `K1`: ``(m, n_y)`` gains [SI].
    - `tol`, `max_iter`: bisection tolerance on ``s`` and halvings.

    **Returns:**

    :func:`jaxsusp.synthesis.fixed_gain.largest_certified_step`'s ``StepResult``: ``s`` in
    ``[0, 1]``, the gain ``K0 + s (K1 - K0)``, its certificate (``result``), ``s_fail``,
    ``evaluations`` (``certify(K0)`` is checked first: the LMI's own point is feasible).

    **Raises:**

    :class:`jaxsusp.synthesis.fixed_gain.BaselineNotCertifiedError` when ``certify(K0)``
    fails.
    """
    from jaxsusp.synthesis import fixed_gain as fg

    return fg.largest_certified_step(np.asarray(K0, float), np.asarray(K1, float),
                                     lambda K: certify(np.asarray(K, float), design),
                                     tol=float(tol), max_iter=int(max_iter))


def case_certification(st: CaseSetup, rf: CaseRefinement) -> CaseCertification:
    """The best refined gain that keeps the LMI's own guarantee: :func:`certify_refined`
    from ``st.K0`` to the kept refined gain ``rf.K1`` (``K`` ``None`` with the reason when
    the seed has no fixed-gain certificate, is not in ``certify.seeds``, or the LMI gain
    itself is refused)."""
    from jaxsusp.synthesis import fixed_gain as fg

    name = f"refined_certified_{st.sd['lmi']}"
    cc = st.cfg.get("certify", {})
    if st.case.certify is None:
        return CaseCertification(name, None, reason=st.case.certify_missing)
    if st.seed not in _certify_seeds(cc.get("seeds", [])):
        return CaseCertification(name, None, reason="not certified in this run "
                                 "(certify.seeds; quick mode: the quick seeds)")
    t0 = time.perf_counter()
    try:
        step = certify_refined(st.case.certify, st.design, st.K0, rf.K1,
                               tol=cc.get("tol", 1e-3), max_iter=cc.get("max_iter", 20))
    except fg.BaselineNotCertifiedError as e:
        return CaseCertification(name, None, seconds=time.perf_counter() - t0,
                                 reason=f"the LMI gain itself is not certified: {e}")
    return CaseCertification(name, np.asarray(step.gain, float), step, step.result,
                             time.perf_counter() - t0)


def case_tradeoff(st: CaseSetup, rf: CaseRefinement, tr: CaseTraining) -> list[dict]:
    """What the certificate costs: :func:`certify_refined` at stated levels above the
    LMI's, one point per ``certify.relax`` entry ``r``.

    Each point poses the case's fixed-gain certificate on a copy of the LMI design whose
    levels (:data:`jaxsusp.experiments.refinement_case.RELAXED_LEVELS`: ``hinf_gamma``,
    seed 000's ``gamma2``, ``guaranteed_cost``) are ``(1 + r)`` times the LMI's, every other
    setting (``rho``, peak bounds, uncertainty set, delay range) unchanged, bisects the same
    segment ``K0 + s (K1 - K0)`` and evaluates the certified gain on the held-out batch.
    Returns one dict per point: ``relax``, ``level_name``, ``certified_level`` (the
    certificate's), ``stated_level``, ``step``, ``step_rejected``, ``gain`` ``(m, n_y)``
    [SI], ``certified`` (the fixed-gain certificate's bounds, incl. the disturbance energy
    its peak bounds cover), ``certificate_reverified``, the held-out statistics and the wall
    time [s] (a point whose LMI gain is refused has ``step`` ``None`` and the ``reason``);
    empty when the case has no certificate, is not certified in this run or
    ``certify.relax`` is empty.
    """
    from jaxsusp.experiments import refinement_case as rcase
    from jaxsusp.synthesis import fixed_gain as fg

    cc = st.cfg.get("certify", {})
    relax = _relax_levels(cc.get("relax", []))
    if st.case.certify is None or st.seed not in _certify_seeds(cc.get("seeds", [])):
        return []
    o = _metric(st.sd)
    out = []
    for r in relax:
        t0 = time.perf_counter()
        design = rcase.relaxed_design(st.design, r)
        try:
            step = certify_refined(st.case.certify, design, st.K0, rf.K1,
                                   tol=cc.get("tol", 1e-3), max_iter=cc.get("max_iter", 20))
        except fg.BaselineNotCertifiedError as e:  # the LMI gain refused at a looser level
            out.append({"relax": r, "step": None, "reason": str(e),
                        "certification_seconds": time.perf_counter() - t0})
            continue
        secs = time.perf_counter() - t0
        cert = step.result
        held, _ = _test_metrics(st.case.controller(step.gain), tr.test, st.names,
                                st.sd["constraints"], st.cfg, o)
        out.append({"relax": r, "level_name": cert.level_name,
                    "stated_level": design.certified[cert.level_name],
                    "certified_level": float(cert.gamma), "step": float(step.s),
                    "step_rejected": step.s_fail, "evaluations": int(step.evaluations),
                    "gain": np.asarray(step.gain, float).tolist(),
                    "certified": {k: v for k, v in cert.bounds.items() if v is not None},
                    "certificate_reverified": float(cert.certificate.verify()) < 0.0,
                    "heldout": held, "certification_seconds": secs})
    return out


def _tradeoff_rows(points: list[dict], held: dict, lmi_name: str, metric: str) -> list[dict]:
    """``comparison.certified_tradeoff``: each point with its held-out mean-RMS reduction
    and violations next to the LMI's."""
    key = f"rms_{metric}_mean"
    base = held[lmi_name]
    return [p if "heldout" not in p else
            {**{k: v for k, v in p.items() if k != "heldout"},
             f"heldout_rms_{metric}_mean": p["heldout"][key],
             f"heldout_rms_{metric}_reduction_vs_lmi": 1.0 - p["heldout"][key] / base[key],
             "violations_heldout": p["heldout"]["fraction_violating_any"],
             "lmi_violations_heldout": base["fraction_violating_any"],
             "n_diverged": p["heldout"]["n_diverged"]} for p in points]


def _violations(held, per_sample, constraints, lmi_name) -> None:
    """Add to each design's held-out statistics the violations the refinement introduced:
    the fraction of the samples on which the LMI gain meets every bound that this design
    breaks, and its count of violating samples."""
    viol = {nm: np.any(np.stack([ps[f"peak_{o}_ratio"] > 1.0 for o in constraints]), axis=0)
            | ps["diverged"] for nm, ps in per_sample.items()}
    lmi_ok = ~viol[lmi_name]
    for nm in per_sample:
        held[nm]["fraction_violating_where_lmi_feasible"] = float(np.mean(viol[nm][lmi_ok]))
        held[nm]["n_violating"] = int(viol[nm].sum())


def case_evaluation(st: CaseSetup, tr: CaseTraining, rf: CaseRefinement, lap,
                    cc: CaseCertification | None = None) -> CaseEvaluation:
    """Passive, LMI, refined and (when ``cc`` has a gain) refined-certified designs on the
    held-out test batch and the nominal scenario, and each gain's verification."""
    sd, cfg = st.sd, st.cfg
    lmi_name, ref_name = f"lmi_{sd['lmi']}", f"refined_{sd['lmi']}"
    # passive as a zero gain: the same controller structure, one compilation for all
    ctrls = {"passive": st.case.controller(np.zeros_like(st.K0)),
             lmi_name: st.case.controller(st.K0), ref_name: st.case.controller(rf.K1)}
    if cc is not None and cc.K is not None:
        ctrls[cc.name] = st.case.controller(cc.K)
    held, per_sample = {}, {}
    for nm, c in ctrls.items():
        held[nm], per_sample[nm] = _test_metrics(c, tr.test, st.names, sd["constraints"], cfg,
                                                 _metric(sd))
    lap("test_batch")
    bump, traces = {}, {}
    for nm, c in ctrls.items():
        bump[nm], bdesc, traces[nm] = st.case.nominal(c, cfg)
    ver = {lmi_name: verify(st.seed, cfg, st.K0, st.design),
           ref_name: verify(st.seed, cfg, rf.K1, st.design)}
    if cc is not None and cc.K is not None:
        ver[cc.name] = verify(st.seed, cfg, cc.K, st.design)
    lap("bump_and_verify")
    _violations(held, per_sample, sd["constraints"], lmi_name)
    return CaseEvaluation(lmi_name, ref_name, ctrls, held, per_sample, bump, bdesc, traces, ver)


def _lmi_entry(st: CaseSetup, ev: CaseEvaluation) -> dict:
    """The LMI design's results entry (its certificate, verification, measured outputs)."""
    sd, K0 = st.sd, st.K0
    entry = st.design.to_dict()
    entry["name"] = ev.lmi_name
    entry["verified"] = ev.ver[ev.lmi_name]
    entry["design_seconds"] = st.lmi_secs
    extras = st.case.lmi_entry_extras(st.design, K0) if st.case.lmi_entry_extras else {}
    for k, v in extras.items():  # a dict value adds keys to the entry's dict of that name
        entry[k] = {**entry[k], **v} if isinstance(v, dict) and isinstance(entry.get(k),
                                                                            dict) else v
    # a delay-free LMI (seed 002) is certified for tau = 0 only; say so, it runs with delay
    entry["certified"].setdefault("tau_bar", 0.0)
    if sd.get("structure") == "output_feedback":
        # seed 004's 2-state gain acts on [beta, r] of the 3-state loop with the actuator lag
        entry["structure"] = "output_feedback"
        entry["measured_rows"] = list(sd["rows"])
        entry["measured"] = [st.names[i] for i in sd["measured"]]
    return entry


def _refined_entry(st: CaseSetup, tr: CaseTraining, rf: CaseRefinement, ev: CaseEvaluation,
                   measured) -> dict:
    """The refined design's results entry (gain, verification, solver, refinement record)."""
    sd, r = st.sd, rf.r
    entry = {"name": ev.ref_name, "structure": rf.policy.structure, "gain": rf.K1.tolist(),
             "measured_rows": list(sd["rows"]) if "rows" in sd else None,
             "measured": measured, "rule_gains": None, "certified": {},
             "verified": ev.ver[ev.ref_name],
             "lmi_certificate_holds": ev.ver[ev.ref_name]["certified_gamma_holds"],
             "warm_start": ev.lmi_name,
             "solver": {"name": "optax adam + augmented Lagrangian (jaxsusp.tune)",
                        "status": r.opt.status, "seconds": r.opt.seconds,
                        "iterations": r.opt.iterations},
             "design_seconds": st.lmi_secs + r.opt.seconds,
             "refinement": {**r.summary, "objective": {"weights": sd["weights"],
                                                       "scales": tr.scales},
                            "constraints": sd["constraints"], "margin": rf.obj.margin,
                            "settings": dict(tr.opt), "fallback": rf.fallback}}
    if "speed_kmh" in sd:  # the speed the gain is for (docs/results.md: lateral designs)
        entry["certified"] = {"vx": sd["speed_kmh"] / 3.6}
    return entry


SOLVE_DETAIL_KEYS = ("objective_scale",)
"""LMI certified-block keys that describe the synthesis solve, not what is proven: not
copied into a refined_certified design's block."""

CERTIFIED_TARGETS = {"000": 0.08, "002": 0.08}
"""Seed id -> the held-out mean-RMS reduction [-] over the LMI design that its
refined_certified design should reach; other seeds report theirs."""


def certified_block(lmi_certified: dict, cert, step) -> dict:
    """A refined_certified design's ``certified`` block.

    **Arguments:**

    - `lmi_certified`: the LMI design's ``certified`` block (its keys, in its order).
    - `cert`: the fixed-gain certificate at the certified gain (``bounds``,
      ``peak_margins``, ``level_name``).
    - `step`: the bisection's ``StepResult`` (``s``, ``s_fail``, ``evaluations``).

    **Returns:**

    The LMI block's keys with the fixed-gain certificate's values where it proves them
    (``hinf_gamma`` or ``guaranteed_cost``, ``gamma2``, ``peak_bounds``,
    ``disturbance_energy``, ``peak_margin``, ...) and the LMI's where they are the setting
    it was asked at (``rho``, ``tau_bar``, ``vx``, ``Q``, ``R``, ...), then the
    certificate's other (non-null) bounds and ``level_name``, ``lmi_level``, ``level_tolerance``,
    ``step`` (s), ``step_rejected``, ``evaluations``, ``method``.
    """
    b = dict(cert.bounds)
    out = {}
    for k, v in lmi_certified.items():
        if k == "peak_margin" and cert.peak_margins:
            out[k] = dict(cert.peak_margins)
        elif k in b:
            out[k] = b[k]
        elif k not in SOLVE_DETAIL_KEYS:
            out[k] = v
    # unset bounds (no effectiveness box, no minimum asked) are left out, not null: an
    # "effectiveness" key would mark a fault design (records)
    out.update((k, v) for k, v in b.items() if k not in out and v is not None)
    out.update(level_name=cert.level_name, lmi_level=lmi_certified.get(cert.level_name),
               level_tolerance=rc.CERTIFY_LEVEL_TOL, step=float(step.s),
               step_rejected=step.s_fail, evaluations=int(step.evaluations),
               method="fixed_gain_bisection")
    return out


def _certified_entry(st: CaseSetup, rf: CaseRefinement, ev: CaseEvaluation,
                     cc: CaseCertification, lmi: dict) -> records.DesignRecord:
    """The refined_certified design's record: gain ``K0 + s (K1 - K0)``, the fixed-gain
    certificate's block (:func:`certified_block`), the case's verification."""
    sd, ver = st.sd, ev.ver[cc.name]
    solver = {"name": "fixed-gain LMIs of the seed's theorem, bisection on s "
                      "(jaxsusp.synthesis.fixed_gain.largest_certified_step)",
              "status": "certified", "seconds": cc.seconds, "iterations": cc.step.evaluations}
    extra = {"measured_rows": list(sd["rows"]) if "rows" in sd else None,
             "lmi_certificate_holds": ver["certified_gamma_holds"],
             "certificate_max_lmi_eig": float(cc.cert.certificate.verify()),
             "warm_start": ev.lmi_name, "segment_to": ev.ref_name,
             "design_seconds": st.lmi_secs + rf.r.opt.seconds + cc.seconds}
    return records.DesignRecord(
        name=cc.name, structure=rf.policy.structure, gain=cc.K.tolist(), rule_gains=None,
        certified=certified_block(lmi["certified"], cc.cert, cc.step), verified=ver,
        measured=lmi.get("measured"), solver=solver, extra=extra,
        key_order=("name", "structure", "gain", "measured_rows", "measured", "rule_gains",
                   "certified", "verified", "lmi_certificate_holds"))


def _certified_comparison(st: CaseSetup, ev: CaseEvaluation, cc: CaseCertification) -> dict:
    """``comparison``'s refined_certified keys: ``refined_certified`` (``None`` when the
    case has none) and ``refined_certified_reason`` (``None`` when it has one)."""
    if cc.K is None:
        return {"refined_certified": None, "refined_certified_reason": cc.reason}
    o = _metric(st.sd)
    held, lmi, key = ev.held, ev.lmi_name, f"rms_{o}_mean"
    h = held[cc.name]
    improvement = 1.0 - h[key] / held[lmi][key]
    target = CERTIFIED_TARGETS.get(st.sd["seed_id"])
    reverified = float(cc.cert.certificate.verify()) < 0.0
    no_worse = h["fraction_violating_any"] <= held[lmi]["fraction_violating_any"]
    return {"refined_certified": {
        "name": cc.name, "step": float(cc.step.s), "step_rejected": cc.step.s_fail,
        "evaluations": int(cc.step.evaluations), "level_name": cc.cert.level_name,
        "certified_level": float(cc.cert.gamma),
        "lmi_level": st.design.certified[cc.cert.level_name],
        f"heldout_rms_{o}_reduction_vs_lmi": improvement,
        "refined_reduction_vs_lmi": 1.0 - held[ev.ref_name][key] / held[lmi][key],
        "violations_heldout": h["fraction_violating_any"],
        "lmi_violations_heldout": held[lmi]["fraction_violating_any"],
        "n_diverged": h["n_diverged"], "certificate_reverified": reverified,
        "target_reduction": target,
        "target_met": None if target is None else bool(improvement >= target and reverified
                                                       and no_worse),
        "certification_seconds": cc.seconds}, "refined_certified_reason": None}


def _test_conditions(sd, plant_params: dict, tb: dict) -> tuple[dict, dict, dict]:
    """``(u_max entry, delay entry, plant parameters)`` of the held-out scenario from the
    test batch's description ``tb``; a case's ``u_max`` [N] also enters ``plant_params``."""
    if "u_max" in sd:
        # a hard peak-force bound of the training (|u| <= u_max on every sample), not a
        # saturation: the simulated force is never clipped
        plant_params["u_max"] = sd["u_max"]
        umax = {"u_max": sd["u_max"],
                "u_max_role": "hard peak-force constraint bound [N] (training and the "
                              "peak_force_ratio metrics); no saturation is applied"}
        return umax, {"kind": "fixed", "seconds": 0.0}, {**plant_params, **tb["sampling"]}
    if "delay_process" in sd:
        delay = {"seconds": [0.0, sd["delay_process"]["phi_u"]], **tb["delay_process"]}
        return {"u_max": None}, delay, {**plant_params, **tb["sampling"]}
    delay = {"kind": "per_sample", "seconds": list(tb["sampling"]["input_delay"]["range"]),
             **tb["sampling"]["input_delay"]}
    return {"u_max": None}, delay, {**plant_params, **({"ms": tb["sampling"]["ms"]} if "ms"
                                                       in tb["sampling"] else tb["sampling"])}


def _scenario_entries(st: CaseSetup, tr: CaseTraining, ev: CaseEvaluation,
                      plant_params: dict) -> list[dict]:
    """The reported scenarios: the nominal one, the held-out batch and the case's extra
    ones, each flagged with the envelope and, where bounded, the constraint verdict."""
    sd, cfg = st.sd, st.cfg
    tb = st.case.describe(cfg, "test")
    umax, delay, pparams = _test_conditions(sd, plant_params, tb)
    lateral = sd["preset"] is None
    scs = [
        {"name": ("sine_nominal" if "paper_sine" in sd else "lane_change_nominal"
                  if lateral else "bump"), "disturbance": ev.bdesc,
         "dt": float(cfg["sim"]["dt"]), "horizon": 8.0 if lateral else 3.0,
         "plant_params": plant_params, "delay": {"kind": "fixed", "seconds": 0.0},
         **umax, "actuator_effectiveness": 1.0, "metrics": ev.bump},
        {"name": "heldout_test_batch",
         "disturbance": {"kind": "mix", "mix": tb["scenario_mix"]},
         "dt": tb["dt"], "horizon": tb["horizon"],
         "plant_params": pparams, "delay": delay,
         # seed 001 samples it per test sample (the Table-4 gain factor): see sampling
         **umax, "actuator_effectiveness": None if "sampling" in sd else 1.0, "sampling": tb,
         "metrics": ev.held}]
    if st.case.extra_scenarios is not None:
        scs += st.case.extra_scenarios(cfg, ev.ctrls)
    for sc in scs:
        sc.update(_envelope_flags(sd, sc, tr.wcs))
        ms = sc["metrics"]
        if _ratio_keys(ms.get(ev.lmi_name, {})):  # the verdict, kept for every scenario
            sc["constraint_verdict"] = {
                nm: {"passes": all(v is not None and v <= 1.0
                                   for v in _ratio_keys(ms[nm]).values()),
                     "keeps_every_bound_the_lmi_keeps":
                         _scenario_verdict(ms[ev.lmi_name], ms[nm])["ok"]}
                for nm in ev.ctrls}
    return scs


def _envelope_entry(st: CaseSetup, tr: CaseTraining, scenarios, fb: dict) -> dict:
    """:func:`envelope` with the run's worst-case settings, each reported scenario's flags
    and the fallback's record."""
    env = envelope(st.seed)
    env["worst_case_in_training_batch"] = tr.use_wc
    env["worst_case_margin"] = tr.wc_margin
    env["scenarios"] = {sc["name"]: {k: sc[k] for k in ("in_envelope", "envelope_reason",
                                                          "worst_case_in_training")}
                        for sc in scenarios}
    env["fallback"] = fb
    return env


def _training_entry(st: CaseSetup, tr: CaseTraining, rf: CaseRefinement) -> dict:
    """The training and validation batches' descriptions, the worst cases with the LMI's
    ratios and their training limits, and the refinement's history."""
    cons = st.sd["constraints"]
    return {"train": st.case.describe(st.cfg, "train"),
            "worst_case": [{**w, "lmi_ratios": dict(zip(cons, np.asarray(rr).tolist())),
                            "training_limits": dict(zip(cons, worst_case_limits(
                                rr, tr.wc_margin).tolist()))}
                           for w, rr in zip(tr.wcs, tr.wc_lmi if tr.use_wc else [])],
            "val": st.case.describe(st.cfg, "val"),
            "history": [{k: v for k, v in h.items()} for h in rf.r.opt.history]}


def _comparison(st: CaseSetup, rf: CaseRefinement, ev: CaseEvaluation) -> dict:
    """Held-out reduction of the objective's RMS vs the LMI gain, against the 15 % target
    with no violation, and the violations, certificate and fallback in one place."""
    o = _metric(st.sd)
    held, ref, lmi = ev.held, ev.ref_name, ev.lmi_name
    improvement = 1.0 - held[ref][f"rms_{o}_mean"] / held[lmi][f"rms_{o}_mean"]
    return {
        f"heldout_rms_{o}_reduction_vs_lmi": improvement,
        "target_reduction": 0.15,
        "target_met": bool(improvement >= 0.15 and held[ref]["fraction_violating_any"] == 0.0),
        "refined_violations_heldout": held[ref]["fraction_violating_any"],
        "refined_new_violations_where_lmi_feasible":
            held[ref]["fraction_violating_where_lmi_feasible"],
        "lmi_violations_heldout": held[lmi]["fraction_violating_any"],
        "refined_keeps_lmi_certificate": ev.ver[ref]["certified_gamma_holds"],
        "refined_fallback_applied": rf.fallback["applied"],
        "refined_fallback_step": rf.fallback["step"],
        "refinement_seconds": rf.r.opt.seconds,
    }


def _case_results(st: CaseSetup, tr: CaseTraining, rf: CaseRefinement, ev: CaseEvaluation,
                  fam: dict, cc: CaseCertification | None = None) -> dict:
    """One case's results entry, shaped like a single experiment's (docs/results.md)."""
    sd = st.sd
    out = common.results_skeleton(st.seed, sd["paper"], quick=st.cfg.get("quick", False),
                                  seed=st.cfg.get("seed", 0))
    out["seed_id"] = sd["seed_id"]
    out["plant"] = st.case.describe_plant(st.names, st.plant0)
    lmi = _lmi_entry(st, ev)
    designs = [records.passive_design(), lmi,
               _refined_entry(st, tr, rf, ev, lmi.get("measured"))]
    if cc is not None and cc.K is not None:  # appended: earlier entries keep their index
        designs.append(_certified_entry(st, rf, ev, cc, lmi))
    out["designs"] = records.design_entries(designs)
    out["scenarios"] = records.scenario_entries(
        _scenario_entries(st, tr, ev, out["plant"]["params"]))
    out["envelope"] = _envelope_entry(st, tr, out["scenarios"], rf.fallback)
    out["by_family"] = fam
    out["training"] = _training_entry(st, tr, rf)
    out["comparison"] = _comparison(st, rf, ev)
    if cc is not None:
        out["comparison"].update(_certified_comparison(st, ev, cc))
    return out


def run_case(seed: str, cfg: dict, out_dir, progress) -> dict:
    """One seed: its LMI design refined and compared on the held-out batch (three progress
    units: batches, refinement, evaluation); returns the case's results entry with its
    stages' ``timings`` [s]."""
    tm, lap = _stopwatch()
    st = case_setup(seed, cfg)
    lap("lmi_design")
    tr = case_training(st)
    lap("batches")
    progress(1)
    rf = case_refinement(st, tr, lap)
    cc = case_certification(st, rf)
    lap("certify")
    trade = case_tradeoff(st, rf, tr)
    lap("certify_tradeoff")
    progress(1)
    ev = case_evaluation(st, tr, rf, lap, cc)
    progress(1)
    sd, cfg = st.sd, st.cfg
    pareto = _pareto(seed, cfg, policy_K0=st.K0, train=tr.train_for, val=tr.val, test=tr.test,
                     names=st.names, scales=tr.scales,
                     main=(float(tr.opt["margin"]), ev.held[ev.ref_name]), sd=sd)
    figs = _figures(seed, out_dir, rf.r, ev.per_sample, ev.traces, st.names, sd, ev.ctrls,
                    tr.test)
    fam = by_family(seed, cfg, tr.test, ev.per_sample, ev.lmi_name, ev.ref_name)
    figs.append(_family_figure(sd, fam, out_dir))
    out = _case_results(st, tr, rf, ev, fam, cc)
    if cc.K is not None:
        out["comparison"]["certified_tradeoff"] = _tradeoff_rows(trade, ev.held, ev.lmi_name,
                                                                 _metric(sd))
    if pareto:
        out["pareto"] = pareto
        figs.append(_pareto_figure(sd, pareto, ev.held, ev.lmi_name, out_dir))
    out["figures"] = figs
    lap("figures")
    out["timings"] = tm
    return out


def _pareto(seed, cfg, *, policy_K0, train, val, test, names, scales, main, sd):
    """Refinements at other training margins, evaluated on the test batch (``train``: the
    training batch for a margin, its worst cases' limits depend on it)."""
    pc, oc = cfg["pareto"], {**cfg["opt"], **sd.get("opt", {})}
    key = f"rms_{_metric(sd)}_mean"
    rows = [{"margin": main[0], key: main[1][key],
             "fraction_violating_any": main[1]["fraction_violating_any"],
             "worst_ratio": main[1]["worst_ratio"], "main": True}]
    for mg in [m for m in np.atleast_1d(pc["margins"]).tolist() if m != main[0]]:
        obj = tune.Objective(sd["weights"], sd["constraints"], scales=scales, margin=float(mg))
        r = tune.refine(policy(sd, policy_K0), train(float(mg)), obj, names, val=val,
                        steps=int(pc["steps"]), lr=float(oc["lr"]),
                        inner_steps=int(oc["inner_steps"]), val_every=int(oc["val_every"]),
                        patience=int(oc["patience"]), rel_floor=float(oc["rel_floor"]))
        h, _ = _test_metrics(controller(sd, r.params), test, names, sd["constraints"], cfg,
                             _metric(sd))
        rows.append({"margin": float(mg), key: h[key],
                     "fraction_violating_any": h["fraction_violating_any"],
                     "worst_ratio": h["worst_ratio"], "feasible_on_training": r.feasible,
                     "seconds": r.opt.seconds, "gain": np.asarray(r.params).tolist()})
    return sorted(rows, key=lambda x: x["margin"]) if len(rows) > 1 else []


def _pareto_figure(sd, pareto, held, lmi_name, out_dir):
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(5.5, 3.6))
    key = f"rms_{_metric(sd)}_mean"
    x = [p["fraction_violating_any"] * 100 for p in pareto]
    y = [p[key] for p in pareto]
    ax.plot(x, y, "o-", label="refined (training margin)")
    for p, xi, yi in zip(pareto, x, y):
        ax.annotate(f"{p['margin']:g}", (xi, yi), fontsize=7)
    ax.plot([held[lmi_name]["fraction_violating_any"] * 100], [held[lmi_name][key]],
            "s", label=lmi_name)
    ax.plot([held["passive"]["fraction_violating_any"] * 100], [held["passive"][key]], "^",
            label="passive")
    ax.set_xlabel("held-out samples violating a hard constraint [%]")
    ax.set_ylabel(f"held-out mean RMS {_metric(sd)} [SI]")
    ax.set_title(f"seed {sd['seed_id']}: trade-off over the training margin")
    ax.legend(fontsize=7)
    return common.save_figure(fig, out_dir / f"tune_{sd['seed_id']}_pareto.png")


# --------------------------------------------------------------------------------------
# sensitivities


def sensitivities(cfg, cases) -> dict:
    sc = cfg["sensitivity"]
    seed = sc["seed"]
    sd = SEEDS[seed]
    case = next((c for c in cases if c["experiment"] == seed), None)
    if case is None:
        return {"skipped": f"seed {seed} not run"}
    pre = presets.PRESETS[sd["preset"]]
    dt = float(cfg["sim"]["dt"])
    bp = roads.PAPER_BUMPS[sd["paper_bump"]]
    t = roads.time_grid(dt, float(sc["horizon"]))
    if pre.model == "half_car":
        _, w = roads.half_car_bump(t, bp.height, bp.length, bp.speed, pre.params["a"],
                                   pre.params["b"], start=0.2)
    else:
        _, w = roads.bump(t, bp.height, bp.length, bp.speed, start=0.2)
        w = w[:, None]
    i = list(presets.build(sd["preset"]).output_names).index("body_acc")
    metric = lambda res: jnp.sqrt(res.sum_sq[i] / res.n_steps)  # noqa: E731
    tau_max = float(sd["delay"][1]) * 2 + 5 * dt
    n = int(sc["n_points"])
    # half-step delays: the interpolated delay read is piecewise linear between whole steps,
    # so the derivative is defined (and FD-checkable) away from the kinks
    taus = (np.round(np.linspace(0.0, sd["delay"][1] * 2, n) / dt) + 0.5) * dt
    mss = np.linspace(*sd["ms"], n)
    out = {"seed": seed, "metric": "rms_body_acc", "scenario": {**bp._asdict(), "start": 0.2},
           "horizon": float(sc["horizon"]), "designs": {}}
    f0 = tune.make_sensitivity(sd["preset"], dict(pre.params),
                               ctl.StateFeedback(jnp.asarray(case["designs"][1]["gain"])),
                               jnp.asarray(w), dt=dt, metric=metric, wrt=("tau", "ms"),
                               max_tau=tau_max)
    for d in case["designs"][1:]:
        c = ctl.StateFeedback(jnp.asarray(d["gain"]))
        f = functools.partial(lambda x, c: f0(x, c), c=c)
        rows_tau, rows_ms = [], []
        for tau in taus:
            v, g = f({"tau": tau, "ms": pre.params["ms"]})
            rows_tau.append([float(tau), v, g["tau"]])
        for ms in mss:
            v, g = f({"tau": taus[1], "ms": ms})
            rows_ms.append([float(ms), v, g["ms"]])
        # finite-difference checks at the middle points
        tm, mm = taus[n // 2], mss[n // 2]
        h_t, h_m = float(sc["fd_h_tau"]), float(sc["fd_h_ms"])
        fd_tau = tune.central_difference(lambda x: f({"tau": x, "ms": pre.params["ms"]})[0],
                                         tm, h_t)
        fd_ms = tune.central_difference(lambda x: f({"tau": taus[1], "ms": x})[0], mm, h_m)
        g_tau = f({"tau": tm, "ms": pre.params["ms"]})[1]["tau"]
        g_ms = f({"tau": taus[1], "ms": mm})[1]["ms"]
        out["designs"][d["name"]] = {
            "d_dtau": rows_tau, "d_dms": rows_ms,
            "fd_check": {"tau": {"at": float(tm), "grad": g_tau, "fd": fd_tau, "h": h_t,
                                 "rel_err": abs(g_tau - fd_tau) / max(abs(fd_tau), 1e-12)},
                         "ms": {"at": float(mm), "grad": g_ms, "fd": fd_ms, "h": h_m,
                                "rel_err": abs(g_ms - fd_ms) / max(abs(fd_ms), 1e-12)}},
            "columns": ["x", "rms_body_acc", "d rms_body_acc / dx"]}
    return out


# --------------------------------------------------------------------------------------
# figures


def _figures(seed, out_dir, r, per_sample, traces, names, sd, ctrls, test):
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    figs = []
    tag = sd["seed_id"]
    fig, axs = plt.subplots(1, 3, figsize=(13, 3.6))
    labels = list(per_sample)
    o = _metric(sd)
    data = [per_sample[k][f"rms_{o}"][~per_sample[k]["diverged"]] for k in labels]
    axs[0].boxplot(data, showfliers=False)
    axs[0].set_xticks(range(1, len(labels) + 1), labels, rotation=15, fontsize=7)
    axs[0].set_ylabel(f"RMS {o} [SI]")
    axs[0].set_title(f"seed {tag}: held-out test batch (n = {test.n})")
    worst = np.stack([np.max(np.stack([per_sample[k][f"peak_{o}_ratio"]
                                       for o in sd["constraints"]]), axis=0) for k in labels])
    for j, k in enumerate(labels):
        axs[1].hist(worst[j], bins=30, histtype="step", label=k)
    axs[1].axvline(1.0, color="k", lw=0.8)
    axs[1].set_xlabel("worst hard-constraint ratio per sample [-]")
    axs[1].set_ylabel("held-out samples [count]")
    axs[1].legend(fontsize=7)
    h = r.opt.history
    it = [x["it"] for x in h if "step" in x]
    axs[2].plot(it, [x["objective"] for x in h if "step" in x], label="training objective")
    axs[2].plot(it, [x["worst_g"] + 1 for x in h if "step" in x],
                label="worst g + 1 (ratio + margin)")
    vs = [(x["it"], x["val"]) for x in h if "val" in x]
    if vs:
        axs[2].plot(*zip(*vs), "o", ms=3, label="validation objective")
    axs[2].axhline(1.0, color="k", lw=0.5)
    axs[2].set_xlabel("iteration")
    axs[2].set_ylabel("objective, constraint [-]")
    axs[2].legend(fontsize=7)
    figs.append(common.save_figure(fig, out_dir / f"tune_{tag}_heldout.png"))

    fig, ax = plt.subplots(figsize=(6, 3.4))
    i = list(names).index(o)
    for k, res in traces.items():
        ax.plot(np.asarray(res.t), np.asarray(res.z)[:, i], label=k, lw=1)
    ax.set_xlabel("t [s]")
    ax.set_ylabel(f"{o} [SI]")
    what = ("sine road" if "paper_sine" in sd else "lane change, 100 km/h" if sd["preset"] is None
            else "bump")
    ax.set_title(f"seed {tag}: paper {what}, nominal plant")
    ax.legend(fontsize=7)
    figs.append(common.save_figure(fig, out_dir / f"tune_{tag}_bump.png"))
    return figs


def _sens_figure(sens, out_dir):
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axs = plt.subplots(1, 2, figsize=(11, 3.6))
    for nm, d in sens["designs"].items():
        for ax, key, scale, xl in ((axs[0], "d_dtau", 1e3, "input delay tau [ms]"),
                                   (axs[1], "d_dms", 1.0, "sprung mass ms [kg]")):
            a = np.asarray(d[key])
            line, = ax.plot(a[:, 0] * scale, a[:, 1], "o-", ms=3, label=nm)
            # tangent segments from the gradients
            span = (a[-1, 0] - a[0, 0]) / (len(a) * 3)
            for x, v, g in a:
                ax.plot([(x - span) * scale, (x + span) * scale], [v - g * span, v + g * span],
                        color=line.get_color(), lw=2, alpha=0.6)
            ax.set_xlabel(xl)
    axs[0].set_ylabel("RMS body acc. [m/s$^2$] (tangents: jax.grad)")
    axs[0].legend(fontsize=7)
    axs[0].set_title(f"d rms / d tau, seed {sens['seed']}")
    axs[1].set_title("d rms / d ms")
    return common.save_figure(fig, out_dir / "tune_sensitivity.png")


# --------------------------------------------------------------------------------------


def run(cfg: dict, out_dir, *, progress=None) -> dict:
    from pathlib import Path

    jax.config.update("jax_enable_x64", True)
    out_dir = Path(out_dir)
    progress = progress or (lambda k=1: None)
    seeds = resolve_seeds(cfg["seeds"])  # names or ids ("003", --set seeds=003)
    t0 = time.perf_counter()
    cases = []
    for s in seeds:
        cases.append(run_case(s, cfg, out_dir, progress))
    res = common.results_skeleton(NAME, PAPER, quick=cfg.get("quick", False),
                                  seed=cfg.get("seed", 0))
    res["cases"] = cases
    if cfg["sensitivity"]["seed"] in seeds:
        sens = sensitivities(cfg, cases)
        sens["figure"] = _sens_figure(sens, out_dir)
        res["sensitivity"] = sens
        res["figures"].append(sens["figure"])
    progress(1)
    res["figures"] += [f for c in cases for f in c["figures"]]
    res["run_seconds"] = time.perf_counter() - t0
    return res


def summary_rows(res: dict) -> list[dict]:
    rows = []
    for c in res["cases"]:
        held = next(s for s in c["scenarios"] if s["name"] == "heldout_test_batch")["metrics"]
        for d in c["designs"]:
            m = held[d["name"]]
            v = d.get("verified") or {}
            o = _metric(SEEDS[c["experiment"]])
            rows.append({"experiment": NAME, "case": c["experiment"], "design": d["name"],
                         "objective": f"rms_{o}",
                         "mean": m.get(f"rms_{o}_mean"), "p95": m.get(f"rms_{o}_p95"),
                         "worst_ratio": m.get("worst_ratio"),
                         "frac_violating": m.get("fraction_violating_any"),
                         "n_diverged": m.get("n_diverged"),
                         "delay_margin": v.get("delay_margin"),
                         "hinf_norm": v.get("hinf_norm"),
                         "lmi_cert_holds": v.get("certified_gamma_holds")})
    return rows
