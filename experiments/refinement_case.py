"""The refinement case of a seed experiment: what ``tune_vs_lmi`` needs to refine its LMI gain.

Each seed module with an LMI state- or output-feedback design exports ``REFINEMENT_CASE``, a
:class:`RefinementCase`: the case's data (preset, sampled ranges, scenario mix, objective
weights, hard constraints, all SI) and the per-seed behaviour as callables (the LMI design,
the verification of a gain, and, where the generic bump/ISO-road case does not fit, its
batches, nominal scenario, worst-case inputs, ...). ``tune_vs_lmi`` iterates over the cases
and only reads this contract, so adding a seed touches one file: its own module.

The generic behaviour (a preset quarter or half car, sampled ``ms`` and input delay, the
paper's bump plus ISO 8608 roads) lives here as public functions; a case's hook, when set,
replaces it. Every function is pure apart from the jitted simulation cache.
"""
from __future__ import annotations

import dataclasses
import functools
from collections.abc import Callable, Mapping
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np

from jaxsusp import controllers as ctl
from jaxsusp import metrics, presets, roads, tune
from jaxsusp import montecarlo as mc
from jaxsusp.experiments import common
from jaxsusp.simulate import simulate

SPLITS = {"train": 0, "val": 1, "test": 2}
"""Batch split -> its random stream (``fold_in`` index; never shared between splits)."""

WORST_CASE_START = 0.2
"""Start [s] of the worst-case training bumps (the training grid is shorter than the reported
3 s scenario; a linear loop from rest gives the same peaks for any start)."""


@dataclasses.dataclass(frozen=True)
class RefinementCase:
    """One seed's refinement case.

    **Fields:**

    - `name`: the seed experiment's name (``"iwm_reliable_fuzzy"``); `data`: its data, keys
      as ``docs/results.md`` describes the ``tune_vs_lmi`` cases (``seed_id``, ``preset``,
      ``lmi``, ``paper``, sampled ranges in SI, ``weights``, ``constraints``, ...).
    - `lmi_design(settings)`: the LMI design (a :class:`jaxsusp.synthesis.Design`) for the
      run's ``design`` settings (a mapping name -> value).
    - `verify(cfg, K, design)`: delay margin [s], closed-loop H-inf norm and whether the
      LMI certificate holds for gain ``K`` ``(m, n_measured)``.
    - `make_batch(key, cfg, which, n, dt, horizon)`: a :class:`jaxsusp.tune.Batch` of ``n``
      samples for split ``which``; default :func:`bump_road_batch`.
    - `describe_batch(cfg, which)`: the batch's description for results.json; default
      :func:`describe_bump_road_batch`.
    - `nominal_scenario(controller, cfg)`: ``(metrics, disturbance description, trace)`` of
      the paper's disturbance on the nominal plant; default :func:`paper_bump`.
    - `nominal_plant()`: the continuous nominal plant; default ``presets.build(preset)``.
    - `worst_case_inputs(t, worst_cases)`: ``(w (k, T, n_w), continuous plant batch (k,),
      extra params)`` of the worst-case samples on grid ``t`` ``(T,)`` [s]; default
      :func:`paper_bump_inputs`.
    - `families(cfg, test)`: held-out family labels, per-sample family index, band variable,
      its values and ranges; default :func:`bump_road_families`.
    - `plant_description(names, plant0)`: results.json's ``plant`` entry; default
      :func:`describe_preset_plant`.
    - `lmi_entry_extras(design, K0)`: keys updating the LMI design's results entry
      (default none).
    - `extra_scenarios(cfg, ctrls)`: reported scenarios after the nominal and held-out
      ones (default none).
    - `certify(K, design)`: the fixed-gain certificate
      (:class:`jaxsusp.synthesis.fixed_gain.FixedGainCertificate`) of gain ``K``
      ``(m, n_measured)`` at the LMI design's own level, peak bounds, uncertainty and delay
      range (``None``: the seed has no fixed-gain certificate, no ``refined_certified``
      design; `certify_missing` says why).
    """

    name: str
    data: Mapping[str, Any]
    lmi_design: Callable[[Mapping[str, Any]], Any]
    verify: Callable[[dict, np.ndarray, Any], dict]
    make_batch: Callable | None = None
    describe_batch: Callable | None = None
    nominal_scenario: Callable | None = None
    nominal_plant: Callable | None = None
    worst_case_inputs: Callable | None = None
    families: Callable | None = None
    plant_description: Callable | None = None
    lmi_entry_extras: Callable | None = None
    extra_scenarios: Callable | None = None
    certify: Callable | None = None
    certify_missing: str = ""

    @property
    def seed_id(self) -> str:
        """The seed's id, ``"000"`` .. ``"004"``."""
        return self.data["seed_id"]

    def batch(self, cfg: dict, which: str) -> tune.Batch:
        """The ``which`` (``train``, ``val``, ``test``) batch: ``cfg[which]["n"]`` samples on
        the step ``cfg["sim"]["dt"]`` [s] and the split's horizon [s], its own key stream."""
        n, dt, horizon = split_size(cfg, which)
        key = batch_key(cfg, self.seed_id, which)
        if self.make_batch is None:
            return bump_road_batch(key, self.data, cfg, which, n, dt, horizon)
        return self.make_batch(key, cfg, which, n, dt, horizon)

    def describe(self, cfg: dict, which: str) -> dict:
        """The ``which`` batch's description (sizes, sampling, scenario mix, key stream)."""
        if self.describe_batch is None:
            return describe_bump_road_batch(self.data, cfg, which)
        return self.describe_batch(cfg, which)

    def nominal(self, controller, cfg: dict) -> tuple[dict, dict, Any]:
        """The paper's disturbance on the nominal plant: ``(metrics, description, trace)``."""
        if self.nominal_scenario is None:
            return paper_bump(self.data, controller, cfg)
        return self.nominal_scenario(controller, cfg)

    def plant0(self):
        """The continuous nominal plant (its output names and bounds are the case's)."""
        if self.nominal_plant is None:
            return presets.build(self.data["preset"])
        return self.nominal_plant()

    def worst_case_signals(self, t: np.ndarray, worst_cases: list[dict]) -> tuple:
        """Worst-case samples' ``(w, continuous plant, extra params)`` on ``t`` [s]."""
        if self.worst_case_inputs is None:
            return paper_bump_inputs(self.data, t, worst_cases)
        return self.worst_case_inputs(t, worst_cases)

    def test_families(self, cfg: dict, test: tune.Batch) -> tuple:
        """``(labels, family index (N,), band variable, values (N,), ranges)``."""
        if self.families is None:
            return bump_road_families(self.data, cfg, test)
        return self.families(cfg, test)

    def describe_plant(self, names, plant0) -> dict:
        """results.json's ``plant`` entry for the nominal plant ``plant0``."""
        if self.plant_description is None:
            return describe_preset_plant(self.data, names, plant0)
        return self.plant_description(names, plant0)

    def controller(self, K):
        """The case's controller for gain ``K`` (:func:`controller`)."""
        return controller(self.data, K)

    def policy(self, K0):
        """The case's trainable policy from gain ``K0`` (:func:`policy`)."""
        return policy(self.data, K0)


# --------------------------------------------------------------------------------------
# generic pieces (work from a case's data alone)


def controller(data: Mapping, K):
    """Static output feedback ``u = K y`` on ``data["rows"]`` of the state when the case's
    structure is ``output_feedback``, else state feedback ``u = K x``; ``K`` ``(m, n_y)``."""
    K = jnp.asarray(K)
    if data.get("structure") == "output_feedback":
        return ctl.OutputFeedback(K, tuple(data["rows"]))
    return ctl.StateFeedback(K)


def policy(data: Mapping, K0):
    """The :mod:`jaxsusp.tune` policy of :func:`controller`'s structure, parameters ``K0``."""
    if data.get("structure") == "output_feedback":
        return tune.output_feedback_policy(K0, data["rows"], data.get("n_states", 4))
    return tune.state_feedback_policy(K0)


def split_size(cfg: dict, which: str) -> tuple[int, float, float]:
    """``(n, dt [s], horizon [s])`` of a split (val uses the training horizon)."""
    return (int(cfg[which]["n"]), float(cfg["sim"]["dt"]),
            float(cfg["test" if which == "test" else "train"]["horizon"]))


def batch_key(cfg: dict, seed_id: str, which: str):
    """``fold_in(fold_in(key(cfg seed), seed id), split)``: separate streams per seed and
    split (train 0, val 1, test 2)."""
    return jax.random.fold_in(jax.random.fold_in(jax.random.key(int(cfg.get("seed", 0))),
                                                 int(seed_id)), SPLITS[which])


def rng_text(seed_id: str, which: str, tail: str) -> str:
    """The batch's key derivation as results.json states it."""
    return (f"jax.random.fold_in(fold_in(key(seed), {int(seed_id)}), "
            f"{ SPLITS[which]}); {tail}")


def scenario_mix(data: Mapping, cfg: dict, which: str = "test") -> tuple[list, list[float]]:
    """The bump + ISO 8608 road mix and its shares; training and validation bumps at the
    range's largest height when ``train.bump_at_max_height`` (linear loop: the highest bump
    bounds the peaks)."""
    b = data["bump"]
    h = (b["height"][1] if which != "test" and cfg["train"]["bump_at_max_height"]
         else tuple(b["height"]))
    sc = [tune.Bump(height=h, length=b["length"], speed=tuple(b["speed"]), start=0.2)]
    sc += [tune.RandomRoad(c, tuple(v)) for c, v in data["roads"]]
    share = float(cfg["train"]["bump_share"])
    wts = [share] + [(1 - share) / len(data["roads"])] * len(data["roads"])
    return sc, wts


def sampling_spec(data: Mapping) -> dict:
    """Sampled parameters ``name -> mc.Uniform`` (a box, a ``sampling`` table, or ``ms``
    and the input delay [s])."""
    if "box" in data:
        return {k: mc.Uniform(*v) for k, v in data["box"].items()}
    if "sampling" in data:
        return {tune.EFFECT_KEY if k == "effectiveness" else k: mc.Uniform(*v)
                for k, v in data["sampling"].items()}
    return {"ms": mc.Uniform(*data["ms"]), "input_delay": mc.Uniform(*data["delay"])}


def bump_road_batch(key, data: Mapping, cfg: dict, which: str, n: int, dt: float,
                    horizon: float) -> tune.Batch:
    """:func:`jaxsusp.tune.make_batch` on the preset with :func:`sampling_spec` plants and
    the :func:`scenario_mix` roads, ``n`` samples, step ``dt`` [s], ``horizon`` [s]."""
    sc, wts = scenario_mix(data, cfg, which)
    return tune.make_batch(key, data["preset"], sampling_spec(data), n, dt=dt,
                           horizon=horizon, scenarios=sc, weights=wts)


def describe_bump_road_batch(data: Mapping, cfg: dict, which: str) -> dict:
    """Description of a :func:`bump_road_batch` with sampled ``ms`` [kg] and input delay."""
    n, dt, horizon = split_size(cfg, which)
    sc, wts = scenario_mix(data, cfg, which)
    return {"n": n, "horizon": horizon, "dt": dt,
            "sampling": {"ms": {"dist": "uniform", "range": list(data["ms"])},
                         "input_delay": {"dist": "uniform", "range": list(data["delay"]),
                                         "unit": "s", "rounding": "whole steps"}},
            "scenario_mix": [dict(s.describe(), share=w) for s, w in zip(sc, wts)],
            "rng": rng_text(data["seed_id"], which, "tune.make_batch")}


@functools.partial(jax.jit, static_argnames=("dt",))
def _simulate_nominal(plant, controller, w, dt):
    return simulate(plant, controller, w, dt=dt, save_every=10)


def simulate_nominal(plant, controller, w, dt: float):
    """One record of ``plant`` under ``controller`` on ``w`` ``(T, n_w)``, step ``dt`` [s],
    every 10th sample saved (jitted once per plant structure and shape)."""
    return _simulate_nominal(plant, controller, w, dt=float(dt))


def paper_bump(data: Mapping, controller, cfg: dict) -> tuple[dict, dict, Any]:
    """The paper's bump (``roads.PAPER_BUMPS[data["paper_bump"]]``, start 0.5 s, 3 s) on the
    nominal preset plant, no delay: ``(metrics, disturbance description, trace)``."""
    dt = float(cfg["sim"]["dt"])
    pre = presets.PRESETS[data["preset"]]
    t = roads.time_grid(dt, 3.0)
    bp = roads.PAPER_BUMPS[data["paper_bump"]]
    start = 0.5
    if pre.model == "half_car":
        _, w = roads.half_car_bump(t, bp.height, bp.length, bp.speed, pre.params["a"],
                                   pre.params["b"], start=start)
    else:
        _, w = roads.bump(t, bp.height, bp.length, bp.speed, start=start)
        w = w[:, None]
    res = simulate_nominal(presets.build(data["preset"]), controller, jnp.asarray(w), dt)
    desc = {"kind": "bump", **bp._asdict(), "start": start,
            "profile": "(h/2)(1-cos(2 pi v (t-start)/l))"}
    if pre.model == "half_car":
        desc["rear_lag_s"] = (pre.params["a"] + pre.params["b"]) / bp.speed
    return common.metrics_to_floats(metrics.summary(res)), desc, res


def paper_bump_inputs(data: Mapping, t: np.ndarray, worst_cases: list[dict]) -> tuple:
    """The worst cases' bump (start :data:`WORST_CASE_START`) on ``t`` ``(T,)`` [s] for
    ``k`` preset plants at the samples' parameters: ``(w (k, T, n_w), plant (k,), extra)``."""
    pre = presets.PRESETS[data["preset"]]
    pd = worst_cases[0]["disturbance"]
    k = len(worst_cases)
    if pre.model == "half_car":
        _, w1 = roads.half_car_bump(t, pd["height"], pd["length"], pd["speed"],
                                    pre.params["a"], pre.params["b"], start=WORST_CASE_START)
    else:
        _, w1 = roads.bump(t, pd["height"], pd["length"], pd["speed"], start=WORST_CASE_START)
        w1 = np.asarray(w1)[:, None]
    w = np.broadcast_to(np.asarray(w1)[None], (k,) + np.shape(w1))
    pnames = [n for n in worst_cases[0]["params"] if n not in (tune.DELAY_KEY, tune.EFFECT_KEY)]
    col = lambda name: np.array([float(x["params"][name]) for x in worst_cases])  # noqa: E731
    plant = presets.build(data["preset"], **{n: jnp.asarray(col(n)) for n in pnames})
    return w, plant, {"speed": np.full(k, pd["speed"])}


def bump_road_families(data: Mapping, cfg: dict, test: tune.Batch) -> tuple:
    """Families of a :func:`bump_road_batch`: ``bump`` and ``iso_<class>``, banded by speed
    [m/s]: ``(labels, family index (N,), "speed", speeds (N,), ranges)``."""
    prm = {k: np.asarray(v) for k, v in test.params.items()}
    sc, _ = scenario_mix(data, cfg, "test")
    labels = ["bump" if isinstance(s, tune.Bump) else f"iso_{s.road_class}" for s in sc]
    ranges = [list(np.broadcast_to(np.asarray(s.speed, float), (2,))) for s in sc]
    return labels, prm["scenario"].astype(int), "speed", prm["speed"], ranges


def describe_preset_plant(data: Mapping, names, plant0) -> dict:
    """results.json's ``plant`` entry of a preset plant (parameters SI, output bounds)."""
    bounds = np.asarray(plant0.bounds).reshape(-1, len(names))[0].tolist()
    pre = presets.PRESETS[data["preset"]]
    return {"model": pre.model, "preset": data["preset"],
            "params": {k: float(v) for k, v in pre.params.items()},
            "output_names": list(names), "bounds": bounds}


# --------------------------------------------------------------------------------------
# fixed-gain certification (the refined_certified designs)

CERTIFY_LEVEL_TOL = 1e-4
"""Relative solver tolerance on a certified level [-]: a case's ``certify`` asks the
fixed-gain certificate at the LMI design's level times ``1 + CERTIFY_LEVEL_TOL`` (its peak
bounds, uncertainty and delay range unchanged); the LMI's own gain is accepted there
(``tests/test_fixed_gain.py``)."""


def certify_level(level: float) -> float:
    """The level a fixed-gain certificate is asked at: ``level (1 + CERTIFY_LEVEL_TOL)``
    (H-inf gamma or guaranteed cost, the LMI design's units)."""
    return float(level) * (1.0 + CERTIFY_LEVEL_TOL)


def hinf_certificate(plants, K, certified: dict):
    """The fixed-gain H-inf certificate (:func:`jaxsusp.synthesis.fixed_gain.hinf_fixed_gain`)
    of gain ``K`` ``(m, n)`` [SI] over ``plants`` (one plant or the vertex list) at an LMI
    design's own guarantee: its ``certified`` block's ``hinf_gamma`` (times
    :func:`certify_level`'s tolerance), ``rho`` and ``peak_bounds``."""
    from jaxsusp.synthesis import fixed_gain

    return fixed_gain.hinf_fixed_gain(
        plants, K, gamma=certify_level(certified["hinf_gamma"]), rho=certified["rho"],
        peak_outputs=list(certified["peak_bounds"]), peak_bounds=certified["peak_bounds"])


RELAXED_LEVELS = ("hinf_gamma", "gamma2", "guaranteed_cost")
"""The certified-block keys that :func:`relaxed_design` raises: the levels a case's
``certify`` hook reads (H-inf gamma, seed 000's peak level ``gamma2``, the guaranteed
cost); every other key (``rho``, peak bounds, ranges) is a setting kept as it is."""


def relaxed_design(design, relax: float):
    """A copy of the LMI ``design`` whose certified levels (:data:`RELAXED_LEVELS`) are
    ``(1 + relax)`` times its own, so that a case's ``certify(K, relaxed)`` poses the same
    theorem at a stated, looser level (``relax`` in ``(0, 1]``, relative). With ``rho``
    kept, an H-inf design's peak bounds then hold for the smaller disturbance energy
    ``rho / gamma^2`` that the certificate reports."""
    if isinstance(relax, bool) or not (isinstance(relax, (int, float)) and 0 < relax <= 1):
        raise ValueError(f"relax (relative level increase) must be in (0, 1], got {relax!r}")
    c = {k: (v * (1.0 + relax) if k in RELAXED_LEVELS and v is not None else v)
         for k, v in design.certified.items()}
    return dataclasses.replace(design, certified=c)


def refuse(cert, reason: str):
    """``cert`` (a :class:`jaxsusp.synthesis.fixed_gain.FixedGainCertificate`) marked not
    certified with ``reason``: a bound beyond the LMI design's own (``gamma2``) fails the
    comparison even where the fixed-gain LMIs are feasible."""
    return dataclasses.replace(cert, certified=False, certificate=None, reason=reason)
