"""Check a results dict against the results.json schema documented in ``docs/results.md``
before it is written.

Outside tools re-read every ``results.json`` to re-verify gains, certified bounds and metrics,
so a missing or ambiguous field is a bug. :func:`validate` returns human-readable problems
(empty list = valid). It is strict on what that schema requires and lenient on extra keys.

Multi-case experiments (a ``cases`` list, e.g. ``passive``, ``tune_vs_lmi``) have each case
checked like a single experiment; the wrapper then only needs the top-level keys.
"""
from __future__ import annotations

from pathlib import Path

from jaxsusp.experiments import common
from jaxsusp.experiments.records import (DESIGN_KEYS, DYNAMIC_PREFIX, GENERALIZED_KEYS,
                                         LINEAR_STRUCTURES, SCENARIO_KEYS, SCHEDULE_MIN,
                                         DesignRecord, ResultsContext, ScenarioRecord)

__all__ = ["validate", "TOP_KEYS", "DESIGN_KEYS", "SCENARIO_KEYS", "PLANT_SIZES",
           "LINEAR_STRUCTURES", "SCHEDULE_MIN", "DYNAMIC_PREFIX", "GENERALIZED_KEYS"]

TOP_KEYS = ("experiment", "paper", "quick", "seed", "versions", "plant", "designs",
            "scenarios", "reported", "figures")
# (states, inputs) of each plant constructor, in :mod:`jaxsusp.plants`' orderings; used when the results
# do not list ``plant.state_names`` themselves
PLANT_SIZES = {"quarter_car": (4, 1), "half_car": (8, 2), "damper_motor_quarter_car": (6, 1),
               "bicycle_lateral": (2, 1)}


def _is_num(v) -> bool:
    return isinstance(v, (int, float)) and not isinstance(v, bool)


def _plant_sizes(plant) -> tuple[int | None, int | None]:
    if not isinstance(plant, dict):
        return None, None
    n, m = PLANT_SIZES.get(str(plant.get("model")), (None, None))
    names = plant.get("state_names")
    if isinstance(names, list) and names:
        n = len(names)
    if _is_num(plant.get("n_states")):
        n = int(plant["n_states"])
    return n, m


def _validate_one(res: dict, out_dir, prefix: str) -> list[str]:
    problems: list[str] = []
    for k in TOP_KEYS:
        if k not in res:
            problems.append(f"missing top-level key '{k}'")
    for k in ("experiment", "paper"):
        if k in res and not isinstance(res[k], str):
            problems.append(f"{k}: must be a string")
    if "quick" in res and not isinstance(res["quick"], bool):
        problems.append("quick: must be true or false")
    if "seed" in res and not (isinstance(res["seed"], int) and not isinstance(res["seed"], bool)):
        problems.append("seed: must be an integer")
    if "versions" in res and not isinstance(res["versions"], dict):
        problems.append("versions: must be a dict package -> version")
    if "reported" in res and not isinstance(res["reported"], dict):
        problems.append("reported: must be a dict")
    plant = res.get("plant")
    designs = res.get("designs")
    scenarios = res.get("scenarios")
    if not isinstance(plant, dict) or not isinstance(plant.get("model"), str) \
            or not isinstance(plant.get("params"), dict):
        problems.append("plant: must be a dict with 'model' (str) and 'params' (dict)")
    for k, v in (("designs", designs), ("scenarios", scenarios)):
        if k in res and not isinstance(v, list):
            problems.append(f"{k}: must be a list")
    designs = designs if isinstance(designs, list) else []
    scenarios = scenarios if isinstance(scenarios, list) else []
    params = plant.get("params", {}) if isinstance(plant, dict) else {}
    params = params if isinstance(params, dict) else {}
    outputs = plant.get("output_names") if isinstance(plant, dict) else None
    design_recs = {i: DesignRecord.from_json(d) for i, d in enumerate(designs)
                   if isinstance(d, dict)}
    scenario_recs = {i: ScenarioRecord.from_json(s) for i, s in enumerate(scenarios)
                     if isinstance(s, dict)}
    ctx = ResultsContext(
        lateral="lateral" in str(plant.get("model", "") if isinstance(plant, dict) else ""),
        saturated=any(_is_num(params.get(k)) for k in ("u_max", "f_max")),
        faults=any(r.is_fault_design for r in design_recs.values()) or any(
            _is_num(r.get("actuator_effectiveness")) and r.get("actuator_effectiveness") != 1
            for r in scenario_recs.values()),
        delayed=any(r.is_delayed for r in scenario_recs.values()),
        outputs=list(outputs) if isinstance(outputs, list) else None,
    )
    n_states, n_inputs = _plant_sizes(plant)
    names = [d.get("name") for d in designs if isinstance(d, dict)]
    if len(set(names)) != len(names):
        problems.append(f"designs: duplicate names {names}")
    for i, d in enumerate(designs):
        problems += (design_recs[i].problems(i, n_states=n_states, n_inputs=n_inputs, ctx=ctx)
                     if i in design_recs else [f"designs[{i}]: must be a dict"])
    for i, s in enumerate(scenarios):
        problems += (scenario_recs[i].problems(i, ctx=ctx) if i in scenario_recs
                     else [f"scenarios[{i}]: must be a dict"])
    figures = res.get("figures")
    if "figures" in res:
        if not isinstance(figures, list) or not all(isinstance(f, str) for f in figures):
            problems.append("figures: must be a list of file names")
        elif out_dir is not None:
            for f in figures:
                if Path(f).name != f:
                    problems.append(f"figures: {f!r} must be a bare file name next to "
                                    f"results.json")
                elif not (Path(out_dir) / f).is_file():
                    problems.append(f"figures: {f!r} not found in {out_dir}")
    return [prefix + p for p in problems]


def validate(res: dict, out_dir: str | Path | None = None) -> list[str]:
    """Problems of ``res`` against the schema of ``docs/results.md`` (empty list = valid).

    ``out_dir``: the folder ``results.json`` is (to be) written in; when given, every name in
    ``figures`` must be a file there. ``res`` is checked as it will be written
    (:func:`common.to_jsonable`: arrays become lists, a non-finite metric becomes ``null``, the
    project's "not finite" marker; a non-finite gain entry becomes ``null`` and is flagged).
    """
    if not isinstance(res, dict):
        return [f"results must be a dict, got {type(res).__name__}"]
    try:
        # check what will be written: arrays -> lists, inf/NaN -> null (common.to_jsonable)
        return _validate(common.to_jsonable(res), out_dir)
    except Exception as e:  # a malformed result must be reported, never abort the run
        return [f"validator could not read the results: {type(e).__name__}: {e}"]


def _validate(res: dict, out_dir) -> list[str]:
    cases = res.get("cases")
    if cases is None:
        return _validate_one(res, out_dir, "")
    problems = [p for p in _validate_one(res, out_dir, "")
                if not p.startswith(("plant:", "designs", "scenarios"))]
    if not isinstance(cases, list) or not cases:
        return problems + ["cases: must be a non-empty list"]
    for i, c in enumerate(cases):
        if not isinstance(c, dict):
            problems.append(f"cases[{i}]: must be a dict")
            continue
        label = c.get("preset") or c.get("name") or c.get("case") or i
        problems += _validate_one(c, out_dir, f"cases[{i}] ({label}): ")
    return problems
