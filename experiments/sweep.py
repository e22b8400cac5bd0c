"""A user's Monte-Carlo study from one TOML file: ``jaxsusp sweep STUDY.toml``.

:func:`load` reads and checks the whole study (every key typed, range-checked and named by
its TOML path, e.g. ``[sample].ms.uniform``) and draws the sampled parameters; it raises
:class:`StudyError` (a :class:`~jaxsusp.experiments.config.ConfigError`) before anything is simulated
or solved. :func:`run` then designs the controller (if asked), runs the sweep through
:func:`jaxsusp.montecarlo.run` (chunked, resumable), and writes ``results.json``,
``summary.md`` and two figures. The file format is documented in ``docs/study.md``.

Randomness (documented so that any sample can be recomputed on its own):
``params = montecarlo.sample(seed, spec, n)`` for the ``[sample]`` distributions (and the
per-sample delay of ``[delay] kind = "uniform"``, named ``input_delay``); sample ``i`` gets
the key ``k_i = montecarlo.sample_keys(fold_in(key(seed), 1), i, 1)[0]``; its ISO road is
drawn from ``fold_in(k_i, 0)``; its Bernoulli delay history is drawn by ``simulate`` from
the per-sample key ``fold_in(k_i, 1)`` (``simulate(..., key=per-sample keys)``).
Nothing depends on the chunking.
"""
from __future__ import annotations

import dataclasses
import difflib
import hashlib
import inspect
import json
import math
import time
import tomllib
from pathlib import Path
from typing import Any

import numpy as np

from jaxsusp.experiments import common, config, records
from jaxsusp.experiments.config import ConfigError, Key, S, Spec

NAME = "sweep"

SECTIONS = ("plant", "sample", "delay", "road", "controller", "constraints", "run")
CONSTRUCTORS = ("quarter_car", "half_car", "damper_motor_quarter_car")
DISTRIBUTIONS = ("uniform", "normal", "values")
DELAY_KINDS = ("none", "fixed", "uniform", "bernoulli")
ROAD_KINDS = ("bump", "sine", "iso")
ISO_CLASSES = tuple("ABCDEFGH")

# quick mode (--quick or JAXSUSP_QUICK=1): at most QUICK_N samples, and a horizon cut to
# QUICK_HORIZON s but never before the last scenario event (bump, rear wheel, longest
# delay) plus QUICK_TAIL s, so the shortened run still sees everything the full one does
QUICK_N = 16
QUICK_HORIZON = 2.0
QUICK_TAIL = 1.0
MIN_STEPS = 10
MAX_PLOT_POINTS = 2000
DELAY_NAME = "input_delay"  # the per-sample delay among the sampled parameters

_RUN_DEFAULTS = {"n": 1000, "horizon": 3.0, "dt": 1e-3, "seed": 0, "chunk": 256,
                 "checkpoint": False, "dtype": "float64"}
_SPECS = {
    "n": S("[1, 1e7]", "", "number of samples"),
    "chunk": S("[1, 1e7]", "", "samples per compiled call"),
    "seed": S("[0, 9.2e18]", "", "seed"),
    "horizon": S("(0, 3600]", "s", "horizon"),
    "dt": S("(0, 0.1]", "s", "time step"),
    "seconds": S("[0, 10]", "s", "delay"),
    "beta": S("[0, 1]", "", "probability of the short-delay interval"),
    "update_every": S("[1, 1e6]", "", "steps between delay updates"),
    "height": S("(0, 1]", "m", "bump height"),
    "length": S("(0, 100]", "m", "bump length"),
    "speed": S("(0, 100]", "m/s", "speed"),
    "start": S("[0, 3600]", "s", "time"),
    "amplitude": S("(0, 1]", "m", "amplitude"),
    "frequency": S("(0, 1e4]", "Hz", "frequency"),
    "rho": S("(0, 1e6]", "", "peak-constraint energy level"),
    "u_max": S("(0, 1e6]", "N", "actuator saturation"),
}


class StudyError(ConfigError):
    """A study file that cannot be run as written (raised before any computation)."""


# --------------------------------------------------------------------------------------
# small checking helpers: every message starts with the TOML key path


def _show(v) -> str:
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, str):
        return repr(v)
    return json.dumps(v) if isinstance(v, (list, dict)) else repr(v)


def _unknown(where: str, key: str, valid) -> StudyError:
    valid = list(valid)
    near = difflib.get_close_matches(key, valid, n=1, cutoff=0.5)
    hint = f"; did you mean {near[0]!r}?" if near else ""
    return StudyError(f"{where}.{key}: unknown key{hint} valid: {', '.join(valid) or 'none'}")


def _keys(where: str, table: dict, valid) -> None:
    for k in table:
        if k not in valid:
            raise _unknown(where, k, valid)


def _table(where: str, v) -> dict:
    if not isinstance(v, dict):
        raise StudyError(f"{where} must be a table (key = value lines), got {_show(v)}")
    return v


def _number(where: str, v, spec: Spec | None, kind=float):
    """``v`` as ``kind``, in ``spec``'s range, or a message naming ``where``, value, unit and
    range (the wording of ``--set`` errors, experiments/config.py)."""
    return config.coerce(Key(where, kind, None, False, spec or Spec()), v, where)


def _choice(where: str, v, choices) -> str:
    return config.coerce(Key(where, str, None, False, Spec(choices=tuple(choices))), v, where)


def _pair(where: str, v, spec: Spec | None, *, strict: bool = True) -> tuple[float, float]:
    unit = f" {spec.unit}" if spec and spec.unit else ""
    if not isinstance(v, list) or len(v) != 2:
        raise StudyError(f"{where} must be a pair [lo, hi]{unit}, got {_show(v)}")
    lo, hi = (_number(f"{where}[{i}]", x, spec) for i, x in enumerate(v))
    if lo > hi or (strict and lo == hi):
        raise StudyError(f"{where} = {_show(v)}{unit}: lo must be {'<' if strict else '<='} hi")
    return lo, hi


def _seconds_before(where: str, v: float, horizon: float, what: str = "") -> None:
    if v >= horizon:
        raise StudyError(f"{where} = {v:g} s {what}must lie before the end of the record: "
                         f"allowed [0, {horizon:g}) s ([run].horizon = {horizon:g} s)")


# --------------------------------------------------------------------------------------
# the study


@dataclasses.dataclass
class Study:
    path: Path
    quick: bool
    raw: dict                      # the file as read (for results.json)
    model: str                     # plant constructor in jaxsusp.plants
    preset: str | None
    fixed: dict                    # every constructor argument given a fixed value
    sampled: dict                  # name -> {"uniform": [lo, hi]} / ... (as written)
    spec: dict                     # name -> montecarlo distribution (incl. input_delay)
    nominal: dict                  # every parameter at its nominal value (design, replay)
    params: dict                   # name -> (n,) drawn values (montecarlo.sample)
    plant: Any                     # nominal plant, constraint bounds applied
    constraints: dict
    delay: dict
    road: dict
    controller: dict
    run: dict                      # effective n, horizon, dt, seed, chunk, dtype, checkpoint
    full_run: dict                 # n and horizon as written (before --quick)

    def describe(self) -> dict:
        return {"file": str(self.path), "quick": self.quick, "as_written": self.raw,
                "effective": {"run": {k: (str(v) if isinstance(v, Path) else v)
                                      for k, v in self.run.items()},
                              "delay": self.delay, "road": self.road,
                              "controller": {k: v for k, v in self.controller.items()
                                             if k != "gain_array"},
                              "constraints": self.constraints}}


def default_out(study_path: str | Path) -> Path:
    return Path("results") / f"sweep_{Path(study_path).stem}"


def _read(path: Path) -> dict:
    try:
        text = path.read_bytes().decode("utf-8")
    except FileNotFoundError:
        raise StudyError(f"study file {path}: no such file") from None
    except IsADirectoryError:
        raise StudyError(f"study file {path}: is a directory, not a TOML file") from None
    except UnicodeDecodeError as e:
        raise StudyError(f"study file {path}: not UTF-8 text ({e.reason})") from None
    except OSError as e:
        raise StudyError(f"study file {path}: cannot be read ({e.strerror or e})") from None
    try:
        return tomllib.loads(text)
    except tomllib.TOMLDecodeError as e:
        raise StudyError(f"study file {path}: not valid TOML: {e}") from None


def _plant_params(model: str, preset: str | None) -> tuple[list[str], list[str]]:
    """``(every parameter name, the required ones)`` of a constructor or preset."""
    from jaxsusp import plants, presets

    if preset is not None:
        return list(presets.PRESETS[preset].params), []
    sig = inspect.signature(getattr(plants, model))
    names = [p for p in sig.parameters]
    required = [p for p, v in sig.parameters.items() if v.default is inspect.Parameter.empty]
    return names, required


def _param_spec(name: str) -> Spec | None:
    return config.lookup(name)


def build_plant(study_or_model, fixed: dict, varying: dict, constraints: dict | None = None):
    """The plant of ``fixed`` and ``varying`` (arrays give a batch), with the ``[constraints]``
    bounds in place of the constructor's for those outputs."""
    from jaxsusp import plants

    model = study_or_model.model if isinstance(study_or_model, Study) else study_or_model
    plant = getattr(plants, model)(**{**fixed, **varying})
    return _with_bounds(plant, constraints or {})


def _with_bounds(plant, constraints: dict):
    if not constraints:
        return plant
    import jax.numpy as jnp

    b = jnp.asarray(plant.bounds)
    flags = list(plant.bounded if plant.bounded is not None
                 else [bool(np.all(np.isfinite(np.asarray(b)[..., i])))
                       for i in range(b.shape[-1])])
    for name, v in constraints.items():
        i = plant.output_names.index(name)
        b = b.at[..., i].set(v)
        flags[i] = True  # static, so metric names do not depend on tracing
    return dataclasses.replace(plant, bounds=b, bounded=tuple(flags))


def load(path: str | Path, *, quick: bool = False) -> Study:
    """Read and check ``path``; draw the sampled parameters. Raises :class:`StudyError`
    naming the TOML key, its value, unit and the allowed range for anything wrong."""
    from jaxsusp import montecarlo as mc
    from jaxsusp import presets

    path = Path(path)
    raw = _read(path)
    try:
        return _load(path, raw, quick, mc, presets)
    except ConfigError as e:  # config.coerce's errors too: every message gets the file
        raise StudyError(f"{path.name}: {e}") from None


def _sections(raw: dict) -> dict[str, dict]:
    """Every section of the study (``{}`` where absent); an unknown one raises."""
    for sec in raw:
        if sec not in SECTIONS:
            near = difflib.get_close_matches(sec, SECTIONS, n=1, cutoff=0.6)
            hint = f"; did you mean [{near[0]}]?" if near else ""
            raise StudyError(f"[{sec}]: unknown section{hint} valid: "
                             f"{', '.join(f'[{s}]' for s in SECTIONS)}")
    return {s: _table(f"[{s}]", raw.get(s, {})) for s in SECTIONS}


def _load_run(runt: dict, path: Path) -> dict:
    """``[run]``: sizes, seed, horizon and step [s], dtype, checkpoint (a relative
    directory is taken from the study file's folder)."""
    _keys("[run]", runt, _RUN_DEFAULTS)
    run = dict(_RUN_DEFAULTS)
    for k in ("n", "chunk", "seed"):
        if k in runt:
            run[k] = _number(f"[run].{k}", runt[k], _SPECS[k], int)
    for k in ("horizon", "dt"):
        if k in runt:
            run[k] = _number(f"[run].{k}", runt[k], _SPECS[k])
    if "dtype" in runt:
        run["dtype"] = _choice("[run].dtype", runt["dtype"], ("float64", "float32"))
    ck = runt.get("checkpoint", False)
    if isinstance(ck, bool):
        run["checkpoint"] = ck
    elif isinstance(ck, str) and ck.strip():
        p = Path(ck)
        run["checkpoint"] = p if p.is_absolute() else path.parent / p
    else:
        raise StudyError(f"[run].checkpoint must be true, false or a directory (string), "
                         f"got {_show(ck)}")
    dt, horizon = run["dt"], run["horizon"]
    if horizon / dt < MIN_STEPS:
        raise StudyError(f"[run].dt = {dt:g} s gives {horizon / dt:.3g} steps over [run].horizon "
                         f"= {horizon:g} s; allowed (0, {horizon / MIN_STEPS:g}] s (at least "
                         f"{MIN_STEPS} steps)")
    return run


def _load_model(pt: dict, presets) -> tuple[str, str | None, list[str], list[str], dict]:
    """``[plant]``: ``(model, preset or None, parameter names, required names, fixed
    parameters)`` (a preset's own values, then the section's)."""
    if "model" not in pt:
        raise StudyError(f"[plant].model is missing; give a constructor "
                         f"({', '.join(CONSTRUCTORS)}) or a preset ({', '.join(_presets())})")
    model_name = pt["model"]
    valid_models = list(CONSTRUCTORS) + _presets()
    if not isinstance(model_name, str) or model_name not in valid_models:
        near = difflib.get_close_matches(str(model_name), valid_models, n=1, cutoff=0.6)
        hint = f"; did you mean {near[0]!r}?" if near else ""
        lateral = (isinstance(model_name, str) and model_name in presets.PRESETS)
        why = " (a steering model: the sweep takes suspension models)" if lateral else ""
        raise StudyError(f"[plant].model = {_show(model_name)}: unknown model{why}{hint} valid: "
                         f"{', '.join(valid_models)}")
    preset = model_name if model_name in presets.PRESETS else None
    model = presets.PRESETS[preset].model if preset else model_name
    names, required = _plant_params(model, preset)
    fixed = dict(presets.PRESETS[preset].params) if preset else {}
    for k, v in pt.items():
        if k == "model":
            continue
        if k not in names:
            raise _unknown("[plant]", k, names)
        fixed[k] = _number(f"[plant].{k}", v, _param_spec(k))
    return model, preset, names, required, fixed


def _load_distribution(where: str, k: str, d, mc):
    """One ``[sample]`` entry: ``(distribution, its nominal value)``."""
    if not isinstance(d, dict) or len(d) != 1:
        raise StudyError(f"{where} must be one distribution, {{uniform = [lo, hi]}}, "
                         f"{{normal = [mean, std]}} or {{values = [...]}}, got {_show(d)}")
    (kind, arg), = d.items()
    if kind not in DISTRIBUTIONS:
        raise _unknown(where, kind, DISTRIBUTIONS)
    ps = _param_spec(k)
    unit = f" {ps.unit}" if ps and ps.unit else ""
    if kind == "uniform":
        lo, hi = _pair(f"{where}.uniform", arg, ps)
        return mc.Uniform(lo, hi), 0.5 * (lo + hi)
    if kind == "normal":
        if not isinstance(arg, list) or len(arg) != 2:
            raise StudyError(f"{where}.normal must be [mean, std]{unit}, got {_show(arg)}")
        mean = _number(f"{where}.normal[0]", arg[0], ps)
        std = _number(f"{where}.normal[1]", arg[1], S("(0, 1e9]", ps.unit if ps else "",
                                                      "standard deviation"))
        return mc.Normal(mean, std), mean
    if not isinstance(arg, list) or not arg:
        raise StudyError(f"{where}.values must be a non-empty list of numbers{unit}, "
                         f"got {_show(arg)}")
    vals = [_number(f"{where}.values[{i}]", x, ps) for i, x in enumerate(arg)]
    return mc.Grid(vals), float(np.mean(vals))


def _load_sample(st: dict, pt: dict, names: list[str], mc) -> tuple[dict, dict, dict]:
    """``[sample]``: ``(sampled as written, distributions, nominal values)`` by name."""
    sampled, spec, nominal_s = {}, {}, {}
    for k, d in st.items():
        where = f"[sample].{k}"
        if k not in names:
            raise _unknown("[sample]", k, names)
        if k in pt:
            raise StudyError(f"{where}: also fixed in [plant] ({k} = {_show(pt[k])}); give a "
                             f"parameter in one of the two sections")
        spec[k], nominal_s[k] = _load_distribution(where, k, d, mc)
        sampled[k] = dict(d)  # {kind: arg}
    return sampled, spec, nominal_s


def _load_constraints(ct: dict, plant0) -> tuple[dict, Any]:
    """``[constraints]``: ``(bounds by output, the nominal plant with them)``."""
    constraints = {}
    for k, v in ct.items():
        if k not in plant0.output_names:
            raise _unknown("[constraints]", k, plant0.output_names)
        constraints[k] = _number(f"[constraints].{k}", v, S("(0, 1e9]", _output_unit(k),
                                                            f"bound of |{k}|"))
    return constraints, _with_bounds(plant0, constraints)


def _sizes(run: dict, spec: dict, road: dict, delay: dict, quick: bool, mc) -> dict:
    """Check ``[run].n`` against the values grid and apply quick mode to ``run`` (in
    place); returns the full-size ``{"n", "horizon"}``."""
    grid = math.prod(len(d.values) for d in spec.values() if isinstance(d, mc.Grid))
    if run["n"] % grid:
        raise StudyError(f"[run].n = {run['n']} must be a multiple of {grid}, the size of the "
                         f"[sample] values grid (every grid point gets n / {grid} samples)")
    full_run = {"n": run["n"], "horizon": run["horizon"]}
    if quick:
        run["n"] = max(grid, (min(run["n"], QUICK_N) // grid) * grid)
        last = max(road["last_event_s"], delay["max_seconds"])
        run["horizon"] = min(run["horizon"], max(QUICK_HORIZON, last + QUICK_TAIL))
    run["chunk"] = min(run["chunk"], run["n"])
    return full_run


def _draw(run: dict, spec: dict, sampled: dict, mc) -> dict:
    """The sampled parameters ``(n,)`` each (cheap; before any simulation): a normal can
    leave the physical range, which raises."""
    try:
        drawn = mc.sample(run["seed"], spec, run["n"], dtype=run["dtype"]) if spec else {}
    except (ValueError, TypeError) as e:
        raise StudyError(f"[sample]: {_first_line(e)}") from None
    params = {k: np.asarray(v) for k, v in drawn.items()}
    for k, v in params.items():
        if k == DELAY_NAME:
            continue
        ps = _param_spec(k)
        if ps is not None and ps.range is not None:
            bad = [x for x in v.tolist() if x not in ps.range]
            if bad:
                kind = next(iter(sampled[k]))
                raise StudyError(
                    f"[sample].{k}.{kind} = {_show(sampled[k][kind])} draws {k} = {bad[0]:g} "
                    f"{ps.unit} ({len(bad)} of {run['n']} samples), outside the allowed range "
                    f"{ps.range} {ps.unit}; narrow the distribution")
    return params


def _check_rear_bump(model: str, road: dict, params: dict, nominal: dict, run: dict) -> None:
    """The half car's rear wheel meets the bump ``(a + b) / speed`` later: within the
    record for every sample."""
    if not (model == "half_car" and road["kind"] == "bump"):
        return
    lag = (np.asarray(params.get("a", nominal["a"])) + np.asarray(params.get("b", nominal["b"]))
           ) / road["speed"]
    rear = road["start"] + float(np.max(lag))
    if rear >= run["horizon"]:
        raise StudyError(f"[road].start = {road['start']:g} s: the rear wheel meets the bump "
                         f"at {rear:g} s ((a + b) / speed later), after the end of the record; "
                         f"allowed start < {run['horizon'] - float(np.max(lag)):g} s "
                         f"([run].horizon = {run['horizon']:g} s)")


def _load(path, raw, quick, mc, presets) -> Study:
    """The checked :class:`Study` of the parsed TOML ``raw`` (sections in the order their
    checks need: [run] bounds the delays and road events)."""
    sec = _sections(raw)
    run = _load_run(sec["run"], path)
    pt = sec["plant"]
    model, preset, names, required, fixed = _load_model(pt, presets)
    sampled, spec, nominal_s = _load_sample(sec["sample"], pt, names, mc)
    missing = [r for r in required if r not in fixed and r not in sampled]
    if missing:
        raise StudyError(f"[plant]: {model} needs {', '.join(missing)} (in [plant] or "
                         f"[sample]); its parameters: {', '.join(names)}")
    nominal = {**fixed, **nominal_s}
    try:
        plant0 = build_plant(model, fixed, nominal_s)
    except (ValueError, TypeError, KeyError) as e:
        raise StudyError(f"[plant] (nominal {model}): {_first_line(e)}") from None
    constraints, plant0 = _load_constraints(sec["constraints"], plant0)
    delay = _load_delay(sec["delay"], run, spec, mc)
    road = _load_road(sec["road"], run, model, nominal, spec)
    controller = _load_controller(sec["controller"], plant0)
    full_run = _sizes(run, spec, road, delay, quick, mc)
    params = _draw(run, spec, sampled, mc)
    _check_rear_bump(model, road, params, nominal, run)
    return Study(path=path, quick=quick, raw=raw, model=model, preset=preset, fixed=fixed,
                 sampled=sampled, spec=spec, nominal=nominal, params=params, plant=plant0,
                 constraints=constraints, delay=delay, road=road, controller=controller,
                 run=run, full_run=full_run)


def _presets() -> list[str]:
    from jaxsusp import presets

    return [k for k, p in presets.PRESETS.items() if p.model in CONSTRUCTORS]


def _first_line(e: BaseException) -> str:
    msg = e.args[0] if isinstance(e, KeyError) and e.args else str(e)
    return " | ".join(ln.strip() for ln in str(msg).splitlines() if ln.strip())


def _output_unit(name: str) -> str:
    if "acc" in name:
        return "rad/s^2" if "pitch" in name else "m/s^2"
    if name.startswith(("defl", "motor_defl")):
        return "m"
    if "force" in name or "load" in name:
        return "N"
    if "vel" in name:
        return "m/s"
    return "SI"


def _load_delay(t: dict, run: dict, spec: dict, mc) -> dict:
    kind = _choice("[delay].kind", t.get("kind", "none"), DELAY_KINDS)
    allowed = {"none": ("kind",), "fixed": ("kind", "seconds", "rounding"),
               "uniform": ("kind", "range", "rounding"),
               "bernoulli": ("kind", "beta", "phi_l", "phi_u", "update_every", "rounding")}[kind]
    for k in t:
        if k not in allowed:
            if k in ("seconds", "range", "beta", "phi_l", "phi_u", "update_every", "rounding"):
                raise StudyError(f"[delay].{k}: not used by kind = {kind!r}; its keys: "
                                 f"{', '.join(allowed)}")
            raise _unknown("[delay]", k, allowed)
    dt, horizon = run["dt"], run["horizon"]
    default_round = "exact" if kind == "fixed" else "nearest"
    rounding = _choice("[delay].rounding", t.get("rounding", default_round), ("nearest", "exact"))
    out = {"kind": kind, "rounding": rounding, "max_seconds": 0.0}
    if kind == "none":
        out["rounding"] = None
        return out
    if kind in ("uniform", "bernoulli") and rounding == "exact":
        raise StudyError(f"[delay].rounding = 'exact': a {kind} delay takes continuous values, "
                         f"never whole steps of dt; allowed: 'nearest'")
    if kind == "fixed":
        if "seconds" not in t:
            raise StudyError("[delay].seconds is missing: kind = 'fixed' needs the delay in s, "
                             f"in [0, {horizon:g}) s")
        s = _number("[delay].seconds", t["seconds"], _SPECS["seconds"])
        _seconds_before("[delay].seconds", s, horizon)
        steps = s / dt
        if rounding == "exact" and abs(steps - round(steps)) > 1e-6:
            raise StudyError(f"[delay].seconds = {s:g} s is {steps:.6g} steps of [run].dt = "
                             f"{dt:g} s, not a whole number; set [delay].rounding = 'nearest' "
                             f"to round it")
        out.update(seconds=s, max_seconds=s)
    elif kind == "uniform":
        if "range" not in t:
            raise StudyError("[delay].range is missing: kind = 'uniform' needs [lo, hi] s")
        lo, hi = _pair("[delay].range", t["range"], _SPECS["seconds"])
        _seconds_before("[delay].range[1]", hi, horizon)
        spec[DELAY_NAME] = mc.Uniform(lo, hi)
        out.update(range=[lo, hi], max_seconds=hi)
    else:
        for k in ("beta", "phi_l", "phi_u"):
            if k not in t:
                raise StudyError(f"[delay].{k} is missing: kind = 'bernoulli' needs beta, "
                                 "phi_l and phi_u")
        beta = _number("[delay].beta", t["beta"], _SPECS["beta"])
        pl = _number("[delay].phi_l", t["phi_l"], _SPECS["seconds"])
        pu = _number("[delay].phi_u", t["phi_u"], _SPECS["seconds"])
        if pl > pu:
            raise StudyError(f"[delay].phi_l = {pl:g} s must be <= [delay].phi_u = {pu:g} s")
        _seconds_before("[delay].phi_u", pu, horizon)
        ue = _number("[delay].update_every", t.get("update_every", 1), _SPECS["update_every"],
                     int)
        out.update(beta=beta, phi_l=pl, phi_u=pu, update_every=ue, max_seconds=pu)
    return out


def _load_road(t: dict, run: dict, model: str, nominal: dict, spec: dict) -> dict:
    if "kind" not in t:
        raise StudyError(f"[road].kind is missing; one of {', '.join(map(repr, ROAD_KINDS))}")
    kind = _choice("[road].kind", t["kind"], ROAD_KINDS)
    half = model == "half_car"
    allowed = {"bump": ("kind", "height", "length", "speed", "start"),
               "sine": ("kind", "amplitude", "frequency") + (("speed",) if half else ()),
               "iso": ("kind", "class", "speed")}[kind]
    _keys("[road]", t, allowed)
    need = {"bump": ("height", "length", "speed"), "sine": ("amplitude", "frequency")
            + (("speed",) if half else ()), "iso": ("class", "speed")}[kind]
    for k in need:
        if k not in t:
            why = " (the rear wheel's lag (a + b) / speed)" if k == "speed" and half else ""
            raise StudyError(f"[road].{k} is missing: kind = {kind!r} needs "
                             f"{', '.join(need)}{why}")
    dt, horizon = run["dt"], run["horizon"]
    out = {"kind": kind, "last_event_s": 0.0}
    for k in ("height", "length", "speed", "amplitude", "frequency"):
        if k in t:
            out[k] = _number(f"[road].{k}", t[k], _SPECS[k])
    if kind == "bump":
        out["start"] = _number("[road].start", t.get("start", 0.5), _SPECS["start"])
        _seconds_before("[road].start", out["start"], horizon)
        dur = out["length"] / out["speed"]
        if dur < 2 * dt:
            raise StudyError(f"[road].length / [road].speed = {dur:g} s is shorter than two steps "
                             f"of [run].dt = {dt:g} s: the bump is not resolved; allowed "
                             f"length >= {2 * dt * out['speed']:g} m at this speed")
        out["last_event_s"] = out["start"] + dur
        if half:
            # the largest wheelbase any sample can have (sampled a, b: the top of their range)
            ab = sum(_upper(spec, nominal, k) for k in ("a", "b"))
            out["last_event_s"] += ab / out["speed"]
    elif kind == "sine":
        nyq = 0.5 / dt
        if out["frequency"] >= nyq:
            raise StudyError(f"[road].frequency = {out['frequency']:g} Hz is at or above the "
                             f"Nyquist frequency 1/(2 [run].dt) = {nyq:g} Hz; allowed (0, "
                             f"{nyq:g}) Hz")
    else:
        c = t["class"]
        if not isinstance(c, str) or c.strip().upper() not in ISO_CLASSES:
            raise StudyError(f"[road].class = {_show(c)}: unknown ISO 8608 road class; allowed "
                             f"'A' .. 'H' (A smoothest, C average, H worst)")
        out["class"] = c.strip().upper()
    return out


def _upper(spec, nominal, k) -> float:
    d = spec.get(k)
    if d is None:
        return float(nominal[k])
    if hasattr(d, "hi"):
        return float(d.hi)
    if hasattr(d, "values"):
        return float(max(d.values))
    return float(d.mean + 6 * d.std)


def _load_controller(t: dict, plant) -> dict:
    given = [k for k in ("gain", "design", "passive") if k in t]
    if len(given) > 1:
        raise StudyError(f"[controller]: give one of gain, design or passive, not "
                         f"{' and '.join(given)}")
    kind = given[0] if given else "passive"
    allowed = {"gain": ("gain", "u_max"), "passive": ("passive", "u_max"),
               "design": ("design", "peak_outputs", "peak_bounds", "rho", "perf_output",
                          "u_max")}[kind]
    for k in t:
        if k not in allowed:
            valid = ("gain", "design", "passive", "peak_outputs", "peak_bounds", "rho",
                     "perf_output", "u_max")
            if k in valid:
                raise StudyError(f"[controller].{k}: only used with design = 'hinf'")
            raise _unknown("[controller]", k, valid)
    out: dict = {"kind": kind, "u_max": None}
    if "u_max" in t:
        out["u_max"] = _number("[controller].u_max", t["u_max"], _SPECS["u_max"])
    n, m = plant.n_states, plant.n_inputs
    if kind == "passive":
        if t.get("passive", True) is not True:
            raise StudyError(f"[controller].passive must be true (or leave out the section), got "
                             f"{_show(t['passive'])}")
        out["name"] = "passive"
        return out
    if kind == "gain":
        g = t["gain"]
        if (not isinstance(g, list) or not g or not all(isinstance(r, list) for r in g)):
            raise StudyError(f"[controller].gain must be a matrix [[...], ...] of {m} row(s) x {n} "
                             f"columns (N per state unit), got {_show(g)}")
        rows = [[_number(f"[controller].gain[{i}][{j}]", x, S("[-1e9, 1e9]", "N per state unit",
                                                               "gain entry"))
                 for j, x in enumerate(r)] for i, r in enumerate(g)]
        widths = sorted({len(r) for r in rows})
        if len(rows) != m or widths != [n]:
            raise StudyError(
                f"[controller].gain is {len(rows)} x {'/'.join(map(str, widths))}; the plant "
                f"needs {m} row(s) (inputs {', '.join(plant.input_names)}) x {n} columns "
                f"(states {', '.join(plant.state_names)})")
        out.update(name="given_gain", gain=rows)
        return out
    design = _choice("[controller].design", t["design"], ("hinf",))
    outs = list(plant.output_names)
    perf = t.get("perf_output", "body_acc" if "body_acc" in outs else outs[0])
    if perf not in outs:
        raise StudyError(f"[controller].perf_output = {_show(perf)}: not an output; valid: "
                         f"{', '.join(outs)}")
    bounded = [o for o, b in zip(outs, np.asarray(plant.bounds)) if np.isfinite(b)]
    peaks = t.get("peak_outputs")
    if peaks is None:
        peaks = [o for o in bounded if o != perf]
    elif not isinstance(peaks, list) or not all(isinstance(p, str) for p in peaks):
        raise StudyError(f"[controller].peak_outputs must be a list of output names, got "
                         f"{_show(peaks)}")
    for i, p in enumerate(peaks):
        if p not in outs:
            raise StudyError(f"[controller].peak_outputs[{i}] = {_show(p)}: not an output; "
                             f"valid: {', '.join(outs)}")
        if p == perf:
            raise StudyError(f"[controller].peak_outputs[{i}] = {_show(p)} is also the H-inf "
                             f"perf_output")
    pb = _table("[controller].peak_bounds", t.get("peak_bounds", {}))
    bounds = {}
    for k, v in pb.items():
        if k not in peaks:
            raise _unknown("[controller].peak_bounds", k, peaks)
        bounds[k] = _number(f"[controller].peak_bounds.{k}", v,
                            S("(0, 1e9]", _output_unit(k), f"peak bound of |{k}|"))
    for p in peaks:
        if p not in bounds and p not in bounded:
            raise StudyError(f"[controller].peak_bounds.{p} is missing: the plant gives {p} no "
                             f"bound, so the peak constraint needs one ({_output_unit(p)})")
    rho = _number("[controller].rho", t.get("rho", 1.0), _SPECS["rho"])
    out.update(name=f"{design}_state_feedback", design=design, perf_output=perf,
               peak_outputs=list(peaks), peak_bounds=bounds, rho=rho)
    return out


# --------------------------------------------------------------------------------------
# the simulation of one chunk


def _controller(study: Study, gain):
    from jaxsusp import controllers

    if gain is None:
        return controllers.Passive(study.plant.n_inputs)
    import jax.numpy as jnp

    return controllers.StateFeedback(jnp.asarray(gain, float))


def make_simulator(study: Study, gain):
    """``sim(p, keys, save_every=0) -> SimResult`` for a chunk: ``p`` the sampled parameters
    ``(c,)``, ``keys`` the ``(c,)`` per-sample keys (see the module docstring)."""
    import jax
    import jax.numpy as jnp

    from jaxsusp import controllers, delays, roads
    from jaxsusp.simulate import simulate

    run, road, dl = study.run, study.road, study.delay
    dt, dtype = run["dt"], jnp.dtype(run["dtype"])
    t = roads.time_grid(dt, run["horizon"])
    n_steps = int(t.shape[0])
    ctrl = _controller(study, gain)
    act = None if study.controller["u_max"] is None else controllers.actuator(
        study.controller["u_max"])
    half = study.model == "half_car"
    plant_names = [k for k in study.spec if k != DELAY_NAME]

    def sim(p, keys, save_every=0):
        varying = {k: p[k] for k in plant_names}
        plant = build_plant(study.model, study.fixed, varying, study.constraints)
        a = varying.get("a", study.nominal.get("a"))
        b = varying.get("b", study.nominal.get("b"))
        if road["kind"] == "bump":
            if half:
                # per-sample a, b (c,) -> (c, 1) against t (T,): w (c, T, 2); else (T, 2)
                a_c, b_c = (jnp.asarray(x)[..., None] for x in (a, b))
                _, w = roads.half_car_bump(t, road["height"], road["length"], road["speed"],
                                           a_c, b_c, start=road["start"])
            else:
                _, w = roads.bump(t, road["height"], road["length"], road["speed"],
                                  start=road["start"])
                w = w[:, None]
        elif road["kind"] == "sine":
            _, wf = roads.sine_road(t, road["amplitude"], frequency=road["frequency"])
            # per-sample a, b (c,) broadcast against the front's batch axes: (c, T, 2)
            w = roads.half_car_road(wf, a, b, road["speed"], dt) if half else wf[:, None]
        else:
            rk = jax.vmap(lambda k: jax.random.fold_in(k, 0))(keys)
            if half:
                w, _ = roads.half_car_iso_road(rk, dt, n_steps, road["speed"], road["class"],
                                               a, b, dtype=dtype)   # (c, T, 2)
            else:
                w, _ = roads.iso_road(rk, dt, n_steps, road["speed"], road["class"],
                                      dtype=dtype)                   # (c, T, 1)
        dkeys = None
        if dl["kind"] == "none":
            delay = None
        elif dl["kind"] == "fixed":
            delay = dl["seconds"] or None
        elif dl["kind"] == "uniform":
            delay = delays.PerSample(p[DELAY_NAME], max_seconds=dl["range"][1])
        else:
            delay = delays.BernoulliTwoInterval(dl["beta"], dl["phi_l"], dl["phi_u"],
                                                dl["update_every"])
            # per-sample keys: sample i's delay path depends on its own key only
            dkeys = jax.vmap(lambda k: jax.random.fold_in(k, 1))(keys)
        return simulate(plant, ctrl, w, dt=dt, input_delay=delay, actuator=act,
                        key=dkeys, delay_rounding=dl["rounding"] or "exact",
                        save_every=save_every, dtype=dtype)

    return sim


def _run_key(seed: int):
    import jax

    return jax.random.fold_in(jax.random.key(seed), 1)


def mc_params(study: Study) -> dict:
    """What :func:`jaxsusp.montecarlo.run` sweeps over: the draws plus the sample index (so a
    study with nothing sampled, only random roads or delays, still has a sample axis)."""
    return {**study.params, "sample_index": np.arange(study.run["n"], dtype=np.int64)}


# --------------------------------------------------------------------------------------
# the run


def _design(study: Study) -> tuple[dict, Any]:
    """The ``designs[]`` entry and the gain (``None``: passive)."""
    from jaxsusp.synthesis import analysis

    c, plant = study.controller, study.plant
    if c["kind"] == "passive":
        return records.passive_design().to_json(), None
    if c["kind"] == "gain":
        K = np.asarray(c["gain"], float)
        entry = {"name": c["name"], "structure": "state_feedback", "gain": K.tolist(),
                 "rule_gains": None, "certified": {}, "solver": None,
                 "source": f"[controller].gain of {study.path.name}"}
    else:
        from jaxsusp.synthesis import hinf

        from jaxsusp.synthesis.lmi import SynthesisError

        import warnings

        try:
            with warnings.catch_warnings():  # slack rows: in certified["peak_active"]
                warnings.simplefilter("ignore", hinf.InactivePeakConstraintWarning)
                d = hinf.hinf_state_feedback(plant, rho=c["rho"], perf_output=c["perf_output"],
                                             peak_outputs=c["peak_outputs"],
                                             peak_bounds=c["peak_bounds"] or None,
                                             name=c["name"])
        except SynthesisError as e:
            raise StudyError(f"{study.path.name}: [controller].design = 'hinf': no verified "
                             f"design for these peak bounds and rho = {c['rho']:g} "
                             f"({_first_line(e)}); loosen [controller].peak_bounds or lower "
                             f"[controller].rho") from None
        K = np.asarray(d.gain, float)
        entry = d.to_dict()
        # the LMI is delay-free: it certifies nothing for a delayed loop
        entry["certified"]["tau_bar"] = 0.0
        entry["certified"]["designed_on"] = "nominal plant (sampled parameters at their " \
                                            "nominal values, docs/study.md)"
        entry["source"] = "jaxsusp.synthesis.hinf.hinf_state_feedback"
    Acl = np.asarray(plant.A) + np.asarray(plant.B_u) @ K
    ver = {"nominal_max_real_eig": float(np.max(np.linalg.eigvals(Acl).real)),
           "nominal_hurwitz": bool(analysis.is_hurwitz(Acl))}
    if c["kind"] == "design":
        from jaxsusp import metrics as jm

        omega = np.logspace(-1, 4, 2000)
        peak, _ = jm.hinf_sweep(plant, K, omega, outputs=(c["perf_output"],))
        ver["hinf_grid_lower_bound"] = float(peak)
        ver["grid_below_certified_gamma"] = bool(
            float(peak) <= entry["certified"]["hinf_gamma"] * (1 + 1e-6))
        ver["max_lmi_eig"] = d.certificate.max_lmi_eig
    entry["verified"] = ver
    return records.DesignRecord.of(entry).to_json(), K


_STATS = ("mean", "p5", "p50", "p95")


def _stat_metrics(plant) -> list[str]:
    names = []
    for o, bd in zip(plant.output_names, plant.bounded):
        names += [f"rms_{o}", f"peak_{o}"] + ([f"peak_{o}_ratio"] if bd else [])
    return names


def main_metric(plant) -> str:
    return "rms_body_acc" if "body_acc" in plant.output_names else f"rms_{plant.output_names[0]}"


def _worst(values: np.ndarray, ok: np.ndarray) -> int | None:
    use = ok & np.isfinite(values)
    if not use.any():
        return None
    return int(np.flatnonzero(use)[np.argmax(values[use])])


def _save_every(n_steps: int) -> int:
    target = max(1, n_steps // MAX_PLOT_POINTS)
    return next(d for d in range(target, 0, -1) if n_steps % d == 0)


def _sweep_samples(study: Study, fn, out_dir: Path, progress: bool) -> dict:
    """:func:`jaxsusp.montecarlo.run` of ``fn(params, keys) -> metrics`` over the study's
    samples, chunked and checkpointed as ``[run]`` says; per-sample arrays ``(n,)``."""
    from jaxsusp import montecarlo

    runc = study.run
    ck = runc["checkpoint"]
    ck_dir = None if ck is False else (out_dir / "checkpoint" if ck is True else Path(ck))
    tag = hashlib.sha256(json.dumps(common.to_jsonable(study.describe()["effective"]),
                                    sort_keys=True, default=str).encode()).hexdigest()
    try:
        return montecarlo.run(fn, mc_params(study), chunk_size=runc["chunk"],
                              key=_run_key(runc["seed"]), progress=progress,
                              checkpoint_dir=ck_dir, tag=tag)
    except montecarlo.CheckpointMismatchError as e:
        raise StudyError(f"{study.path.name}: [run].checkpoint = {str(ck_dir)!r} holds another "
                         f"run ({_first_line(e).split(' | ')[0]}); delete it or choose another "
                         f"directory") from None


def _sample_params(study: Study, i: int) -> dict:
    return {k: float(v[i]) for k, v in study.params.items()}


def _metric_stats(study: Study, out: dict, stats: dict, ok: np.ndarray) -> tuple[dict, dict]:
    """``(flat, per_metric)``: the scalar metrics of ``results.json`` (mean, percentiles and
    worst of each metric, failures) and each metric's full statistics with its worst sample."""
    flat, per_metric = {}, {}
    for k in (k for k in _stat_metrics(study.plant) if k in out):
        s = stats["metrics"][k]
        iw = _worst(np.asarray(out[k], float), ok)
        for st in _STATS:
            flat[f"{k}_{st}"] = s[st]
        flat[f"{k}_worst"] = s["max"]
        per_metric[k] = {**{st: s[st] for st in _STATS}, "std": s["std"], "worst": s["max"],
                         "min": s["min"], "n_used": s["n_used"], "n_nonfinite": s["n_nonfinite"],
                         "worst_sample": iw,
                         "worst_params": None if iw is None else _sample_params(study, iw)}
    flat["failure_fraction"] = stats["failure_rate"]
    flat["n_failed"] = stats["n_failed"]
    flat["n"] = stats["n"]
    return flat, per_metric


def _violations(study: Study, cstats: dict | None, flat: dict) -> dict:
    """Per constrained output: bound, unit, violation fraction and worst peak ratio; adds
    ``fraction_satisfied`` and ``violation_fraction_<output>`` to ``flat``."""
    violations = {}
    if cstats is None:
        return violations
    flat["fraction_satisfied"] = cstats["fraction_satisfied"]
    bounds = np.asarray(study.plant.bounds)
    for k, v in cstats["per_constraint"].items():
        o = k[len("peak_"):-len("_ratio")]
        violations[o] = {"bound": float(bounds[study.plant.output_names.index(o)]),
                         "unit": _output_unit(o),
                         "violation_fraction": 1.0 - v["fraction_satisfied"],
                         "worst_ratio": v["worst_ratio"]}
        flat[f"violation_fraction_{o}"] = 1.0 - v["fraction_satisfied"]
    return violations


def _replay_worst(study: Study, sim, out: dict, iw: int, main: str, out_dir: Path):
    """The worst finite sample ``iw``, re-simulated alone with its trajectory: ``(replay
    record, figure file name)``."""
    from jaxsusp import metrics, montecarlo

    runc = study.run
    se = _save_every(int(round(runc["horizon"] / runc["dt"])))
    keys = montecarlo.sample_keys(_run_key(runc["seed"]), iw, 1)
    res1 = sim({k: v[iw:iw + 1] for k, v in mc_params(study).items()}, keys, save_every=se)
    again = float(np.asarray(metrics.summary(res1)[main])[0])
    replay = {"sample": iw, "params": _sample_params(study, iw), main: again,
              "sweep_value": float(out[main][iw]),
              "rel_diff": abs(again - float(out[main][iw])) / max(abs(again), 1e-300),
              "save_every": se}
    return replay, _worst_figure(study, res1, iw, main, out_dir)


def _plant_entry(study: Study) -> dict:
    return {"model": study.model, "preset": study.preset,
            "params": {k: float(v) for k, v in study.nominal.items()},
            "fixed": {k: float(v) for k, v in study.fixed.items()},
            "sampled": list(study.sampled),
            "state_names": list(study.plant.state_names),
            "input_names": list(study.plant.input_names),
            "output_names": list(study.plant.output_names),
            "bounds": np.asarray(study.plant.bounds).tolist(),
            "constraint_overrides": dict(study.constraints)}


def _scenario(study: Study, name: str, flat, stats, failed, per_metric, cstats, violations,
              replay) -> dict:
    """The one ``scenarios[]`` entry, ``monte_carlo``, of design ``name``."""
    runc = study.run
    return {
        "name": "monte_carlo",
        "disturbance": _road_desc(study),
        "dt": runc["dt"], "horizon": runc["horizon"], "n": runc["n"], "seed": runc["seed"],
        "chunk": runc["chunk"], "dtype": runc["dtype"],
        "full_size": study.full_run,
        "plant_params": {k: float(v) for k, v in study.nominal.items()},
        "distributions": _dist_desc(study),
        "delay": _delay_desc(study),
        "u_max": study.controller["u_max"],
        "actuator_effectiveness": 1.0,
        "randomness": "params = montecarlo.sample(seed, distributions, n); sample i key "
                      "k_i = montecarlo.sample_keys(fold_in(key(seed), 1), i, 1)[0]; ISO road "
                      "from fold_in(k_i, 0), Bernoulli delay history from fold_in(k_i, 1)",
        "metrics": {name: flat},
        "statistics": {"n": stats["n"], "n_failed": stats["n_failed"],
                       "n_diverged": stats["n_diverged"], "n_unstable": stats["n_unstable"],
                       "failure_fraction": stats["failure_rate"],
                       "failed_samples": np.flatnonzero(failed)[:20].tolist(),
                       "metrics": per_metric},
        "constraints": None if cstats is None else {
            "fraction_satisfied": cstats["fraction_satisfied"],
            "worst_ratio": cstats["worst_ratio"],
            "worst_constraint": cstats["worst_constraint"],
            "per_output": violations,
            "note": "a failed (unstable) sample counts as violating every constraint"},
        "worst_replay": replay,
    }


def _write(res: dict, out_dir: Path) -> None:
    """``results.json`` (with any schema problems recorded in it) and ``summary.md``."""
    from jaxsusp.atomic import write_atomic
    from jaxsusp.experiments import schema

    problems = schema.validate(res, out_dir)
    if problems:  # recorded, never hidden: the file says what is wrong with it
        res["schema_problems"] = problems
    common.write_json_atomic(out_dir / "results.json", res)
    md = summary_markdown(res)
    write_atomic(out_dir / "summary.md", lambda f: f.write(md))


def run(study: Study, out_dir: str | Path, *, progress: bool = True) -> dict:
    """Design, sweep, write ``results.json``, ``summary.md`` and the figures; return the
    results dict. ``out_dir`` must have been checked (:func:`common.check_out_dir`)."""
    from jaxsusp import metrics, montecarlo

    t0 = time.perf_counter()
    out_dir = Path(out_dir)
    entry, gain = _design(study)
    t_design = time.perf_counter() - t0
    sim = make_simulator(study, gain)
    t1 = time.perf_counter()
    out = _sweep_samples(study, lambda p, keys: metrics.summary(sim(p, keys)), out_dir,
                         progress)
    t_sweep = time.perf_counter() - t1
    stats = montecarlo.summarize(out)
    ratios = montecarlo.peak_ratios(out)
    cstats = montecarlo.constraint_stats({**ratios, "diverged": out["diverged"],
                                          "unstable": out["unstable"]}) if ratios else None
    failed = np.asarray(out["unstable"], bool) | np.asarray(out["diverged"], bool)
    main = main_metric(study.plant)
    flat, per_metric = _metric_stats(study, out, stats, ~failed)
    violations = _violations(study, cstats, flat)
    figures, replay = [_histogram(study, out, ~failed, main, out_dir)], None
    iw = per_metric.get(main, {}).get("worst_sample")
    if iw is not None:
        replay, fig = _replay_worst(study, sim, out, iw, main, out_dir)
        figures.append(fig)
    res = common.results_skeleton(NAME, f"user study {study.path.name}", quick=study.quick,
                                  seed=study.run["seed"])
    res["study"] = study.describe()
    res["plant"] = _plant_entry(study)
    res["designs"] = records.design_entries([entry])
    res["scenarios"] = records.scenario_entries([_scenario(
        study, entry["name"], flat, stats, failed, per_metric, cstats, violations, replay)])
    res["reported"] = {f"{main}_mean": flat.get(f"{main}_mean"),
                       "failure_fraction": stats["failure_rate"],
                       "fraction_satisfied": flat.get("fraction_satisfied")}
    res["figures"] = figures
    res["timings"] = {"design_s": t_design, "sweep_s": t_sweep,
                      "total_s": time.perf_counter() - t0}
    res["wall_seconds"] = time.perf_counter() - t0
    _write(res, out_dir)
    return res


def _road_desc(study: Study) -> dict:
    r = {k: v for k, v in study.road.items() if k != "last_event_s"}
    if r["kind"] == "bump":
        r["profile"] = "(h/2)(1 - cos(2 pi v (t - start)/l)) on [start, start + l/v]"
    elif r["kind"] == "sine":
        r["profile"] = "A sin(2 pi f t)"
    else:
        r.update(standard="ISO 8608", method="euler", init="zero",
                 realisation="one per sample, from fold_in(k_i, 0)")
    if study.model == "half_car" and "speed" in r:
        r["rear_wheel"] = "front input delayed by (a + b) / speed"
        r["rear_lag_s_nominal"] = (study.nominal["a"] + study.nominal["b"]) / r["speed"]
    return r


def _delay_desc(study: Study) -> dict:
    d = study.delay
    if d["kind"] == "none":
        return {"kind": "fixed", "seconds": 0.0, "study_kind": "none"}
    if d["kind"] == "fixed":
        return {"kind": "fixed", "seconds": d["seconds"], "rounding": d["rounding"]}
    if d["kind"] == "uniform":
        return {"kind": "per_sample_uniform", "seconds": d["range"], "rounding": d["rounding"],
                "drawn_as": DELAY_NAME}
    return {"kind": "bernoulli_two_interval", "seconds": [d["phi_l"], d["phi_u"]],
            "beta": d["beta"], "phi_l": d["phi_l"], "phi_u": d["phi_u"],
            "update_every": d["update_every"], "rounding": d["rounding"],
            "process": "per control update: beta_k ~ Bernoulli(beta); delay uniform in "
                       "[0, phi_l] if beta_k else (phi_l, phi_u]; one history per sample "
                       "from fold_in(k_i, 1)"}


def _dist_desc(study: Study) -> dict:
    out = {}
    for k, d in study.sampled.items():
        ps = _param_spec(k)
        out[k] = {**d, "unit": ps.unit if ps else "", "nominal": study.nominal[k]}
    if DELAY_NAME in study.spec:
        out[DELAY_NAME] = {"uniform": study.delay["range"], "unit": "s"}
    return out


# --------------------------------------------------------------------------------------
# outputs


def summary_markdown(res: dict) -> str:
    from jaxsusp.experiments import summary

    sc = res["scenarios"][0]
    st = sc["statistics"]
    d = res["designs"][0]["name"]
    lines = [f"# Monte-Carlo study {res['study']['file']}", "",
             f"plant {res['plant']['model']}"
             + (f" (preset {res['plant']['preset']})" if res["plant"]["preset"] else "")
             + f", controller {d}, road {sc['disturbance']['kind']}, delay "
             f"{sc['delay'].get('study_kind', sc['delay']['kind'])}; n = {sc['n']}, horizon "
             f"{sc['horizon']:g} s, dt {sc['dt']:g} s, seed {sc['seed']}"
             + (" (quick)" if res["quick"] else ""), "",
             f"failed (unstable or diverged, excluded from every statistic): {st['n_failed']} of "
             f"{st['n']} = {summary.fmt(st['failure_fraction'])}", "",
             "| metric | mean | p5 | p50 | p95 | worst | worst sample |",
             "|---|---|---|---|---|---|---|"]
    for k, m in st["metrics"].items():
        lines.append(f"| {k} | " + " | ".join(summary.fmt(m[s]) for s in
                                              ("mean", "p5", "p50", "p95", "worst"))
                     + f" | {m['worst_sample'] if m['worst_sample'] is not None else '-'} |")
    c = sc["constraints"]
    if c:
        lines += ["", f"fraction of samples meeting every constraint (failed samples count as "
                      f"violating): {summary.fmt(c['fraction_satisfied'])}", "",
                  "| output | bound | violated (fraction) | worst ratio |",
                  "|---|---|---|---|"]
        for o, v in c["per_output"].items():
            lines.append(f"| {o} | {summary.fmt(v['bound'])} {v['unit']} | "
                         f"{summary.fmt(v['violation_fraction'])} | "
                         f"{summary.fmt(v['worst_ratio'])} |")
    if res.get("schema_problems"):
        lines += ["", "results.json problems: " + "; ".join(res["schema_problems"])]
    return "\n".join(lines) + "\n"


def _histogram(study, out, ok, main, out_dir) -> str:
    import matplotlib

    matplotlib.use("Agg", force=False)
    import matplotlib.pyplot as plt

    v = np.asarray(out[main], float)
    v = v[ok & np.isfinite(v)]
    fig, ax = plt.subplots(figsize=(6, 3.5))
    if v.size:
        ax.hist(v, bins=min(50, max(5, v.size // 4)), color="tab:blue", alpha=0.8)
        ax.axvline(float(np.mean(v)), color="k", ls="--", label=f"mean {np.mean(v):.4g}")
        ax.legend()
    else:
        ax.text(0.5, 0.5, "no stable sample", ha="center", transform=ax.transAxes)
    unit = _output_unit(main[len("rms_"):])
    ax.set_xlabel(f"{main} [{unit}]")
    ax.set_ylabel("samples")
    nf = int((~ok).sum())
    ax.set_title(f"{study.path.stem}: {v.size} stable samples, {nf} failed (not shown)")
    return common.save_figure(fig, out_dir / f"hist_{main}.png")


def _worst_figure(study, res1, iw, main, out_dir) -> str:
    import matplotlib.pyplot as plt

    t = np.asarray(res1.t)
    z = np.asarray(res1.z)[0]
    u = np.asarray(res1.u)[0]
    names = list(res1.output_names)
    bounds = np.asarray(res1.bounds)[0]
    fig, axs = plt.subplots(3, 1, figsize=(7, 7), sharex=True)
    i = names.index(main[len("rms_"):])
    axs[0].plot(t, z[:, i])
    axs[0].set_ylabel(f"{names[i]} [{_output_unit(names[i])}]")
    for j, o in enumerate(names):
        if res1.bounded[j] and np.isfinite(bounds[j]):
            axs[1].plot(t, z[:, j] / bounds[j], label=o)
    axs[1].axhline(1, color="k", lw=0.8, ls="--")
    axs[1].axhline(-1, color="k", lw=0.8, ls="--")
    axs[1].set_ylabel("output / bound")
    axs[1].legend(fontsize=7, ncol=2)
    for j, o in enumerate(study.plant.input_names):
        axs[2].plot(t, u[:, j], label=o)
    axs[2].set_ylabel("applied input [N]")
    axs[2].set_xlabel("t [s]")
    axs[2].legend(fontsize=7)
    axs[0].set_title(f"{study.path.stem}: worst sample {iw} by {main}")
    return common.save_figure(fig, out_dir / "worst_case.png")
