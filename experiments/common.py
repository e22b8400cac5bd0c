"""What every experiment shares: configuration overrides, quick mode, results I/O, and the
stage runner (:class:`Stage`, :func:`run_stages`) that times, reports and checkpoints an
experiment's steps."""
from __future__ import annotations

import copy
import dataclasses
import inspect
import json
import math
import os
import time
from pathlib import Path
from typing import Any, Callable

import numpy as np

from jaxsusp.experiments.config import Text
from jaxsusp.atomic import write_atomic

QUICK_ENV = "JAXSUSP_QUICK"


def quick_from_env() -> bool:
    """``JAXSUSP_QUICK=1`` shrinks batches and horizons (CI, notebooks)."""
    return os.environ.get(QUICK_ENV, "").strip().lower() in ("1", "true", "yes", "on")


def versions() -> dict[str, str]:
    import importlib.metadata as md

    out = {}
    for pkg in ("jaxsusp", "jax", "jaxlib", "numpy", "scipy", "cvxpy", "clarabel", "optax"):
        try:
            out[pkg] = md.version(pkg)
        except md.PackageNotFoundError:
            out[pkg] = "not installed"
    return out


# --------------------------------------------------------------------------------------
# overrides: --set key.sub=value


def parse_value(text: str):
    """``"600"`` -> 600 ... ints stay ints, ``true``/``false``, lists ``a,b`` or JSON
    ``[...]`` (``[]`` is the empty list), else str."""
    low = text.strip().lower()
    if low in ("true", "false"):
        return low == "true"
    if text.strip().startswith("["):
        try:
            return json.loads(text)
        except json.JSONDecodeError:
            raise ValueError(f"--set value {text!r} is not a JSON list") from None
    if "," in text:
        return [parse_value(t) for t in text.split(",") if t.strip()]
    try:
        return int(text)
    except ValueError:
        pass
    try:
        return float(text)
    except ValueError:
        return text


def parse_sets(sets: list[str] | None) -> dict[str, Any]:
    out = {}
    for s in sets or []:
        if "=" not in s:
            raise ValueError(f"--set expects key=value, got {s!r}")
        k, v = s.split("=", 1)
        out[k.strip()] = parse_value(v)
    return out


def flat_keys(cfg: dict, prefix: str = "") -> list[str]:
    keys = []
    for k, v in cfg.items():
        if isinstance(v, dict):
            keys += flat_keys(v, f"{prefix}{k}.")
        else:
            keys.append(f"{prefix}{k}")
    return keys


def apply_overrides(cfg: dict, overrides: dict[str, Any], *, strict: bool = True) -> tuple[dict, set]:
    """Copy of ``cfg`` with dotted ``overrides`` applied; returns ``(cfg, used_keys)``.

    With ``strict``, an unknown key raises ``KeyError`` listing the valid ones.
    """
    cfg = copy.deepcopy(cfg)
    used = set()
    valid = flat_keys(cfg)
    for key, value in overrides.items():
        if key not in valid:
            if strict:
                raise KeyError(f"unknown setting {key!r}; valid: {', '.join(sorted(valid))}")
            continue
        node = cfg
        *path, last = key.split(".")
        for p in path:
            node = node[p]
        old = node[last]
        if isinstance(value, Text):  # typed on the command line, not yet parsed
            value = parse_value(str(value))
        if isinstance(old, float) and isinstance(value, int):
            value = float(value)
        node[last] = value
        used.add(key)
    return cfg, used


def check_out_dir(out: str | Path, subdirs=()) -> Path:
    """Make sure results can be written under ``out`` (and ``out/<subdir>``) before anything
    is computed: an existing file, a path under a file, a read-only mount or a full disk
    raise :class:`~jaxsusp.experiments.config.ConfigError`. Creates ``out`` if needed."""
    import tempfile

    from jaxsusp.experiments.config import ConfigError

    out = Path(out)
    for p in (out, *(out / s for s in subdirs)):
        if p.exists() and not p.is_dir():
            raise ConfigError(f"--out {out}: {p} exists and is not a directory")
    anc = out
    while not anc.exists() and anc != anc.parent:
        anc = anc.parent
    if anc.exists() and not anc.is_dir():
        raise ConfigError(f"--out {out}: {anc} is a file, so no directory can be made under it")
    try:
        out.mkdir(parents=True, exist_ok=True)
        # permission bits do not stop root and say nothing of a full disk: write for real
        fd, probe = tempfile.mkstemp(dir=out, prefix=".jaxsusp-write-test-")
        try:
            os.write(fd, b"\0" * 4096)
            os.fsync(fd)
        finally:
            os.close(fd)
            os.unlink(probe)
    except OSError as e:
        raise ConfigError(f"--out {out}: not writable ({e.strerror or e})") from None
    return out


# --------------------------------------------------------------------------------------
# results


def to_jsonable(obj):
    """Arrays -> lists, numpy scalars -> Python, non-finite floats -> ``None``.

    ``None`` in a metric means "not finite" (a diverged sample reports ``diverged: true``
    beside it); the files are strict JSON.
    """
    if isinstance(obj, dict):
        return {str(k): to_jsonable(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [to_jsonable(v) for v in obj]
    if hasattr(obj, "__array__") and not isinstance(obj, (str, bytes)):
        arr = np.asarray(obj)
        if arr.ndim == 0:
            return to_jsonable(arr.item())
        return [to_jsonable(v) for v in arr.tolist()]
    if isinstance(obj, (np.floating, float)):
        f = float(obj)
        return f if math.isfinite(f) else None
    if isinstance(obj, (np.integer,)):
        return int(obj)
    if isinstance(obj, (np.bool_,)):
        return bool(obj)
    return obj


def write_json_atomic(path: str | Path, obj) -> Path:
    """Write ``obj`` as strict JSON to ``path`` through a temp file and ``os.replace``."""
    data = json.dumps(to_jsonable(obj), indent=1, allow_nan=False)
    return write_atomic(path, lambda f: f.write(data))


@dataclasses.dataclass(frozen=True)
class Figures:
    """A figure stage's output: ``names``, the file names of the figures it wrote into the
    output folder, in the order results.json lists them."""

    names: tuple


def save_figure(fig, path: str | Path) -> str:
    """Save atomically (temp + rename) and close; returns the file name."""
    import matplotlib.pyplot as plt

    path = Path(path)
    write_atomic(path, lambda f: fig.savefig(f, format=path.suffix.lstrip(".") or "png", dpi=110,
                                             bbox_inches="tight"), binary=True)
    plt.close(fig)
    return path.name


def results_skeleton(experiment: str, paper: str, *, quick: bool, seed: int) -> dict:
    return {
        "experiment": experiment,
        "paper": paper,
        "quick": bool(quick),
        "seed": int(seed),
        "versions": versions(),
        "plant": None,
        "designs": [],
        "scenarios": [],
        "reported": {},
        "figures": [],
    }


def metrics_to_floats(m: dict) -> dict:
    """Scalar metrics dict (jax/numpy 0-d) -> floats/bools for results.json."""
    out = {}
    for k, v in m.items():
        a = np.asarray(v)
        out[k] = bool(a) if a.dtype == bool else (int(a) if a.dtype.kind in "iu" else float(a))
    return out


# --------------------------------------------------------------------------------------
# stages: an experiment is a list of small functions; one runner times and checkpoints them


@dataclasses.dataclass(frozen=True)
class Stage:
    """One step of an experiment (designs, verification, scenarios, Monte Carlo, figures...).

    ``fn`` is called with keyword arguments chosen by its parameter names: ``cfg`` (the
    experiment's settings), ``out_dir`` (a :class:`~pathlib.Path`), ``progress`` (a callable
    ``progress(k=1)``, for stages that report their own steps) and the outputs of earlier
    stages by their :attr:`name`. Its return value is this stage's output, best a frozen
    dataclass of arrays and numbers (a typed record), so that it can be checkpointed.

    Attributes:
        name: key of the output and of its time in ``results["timings_s"]``.
        fn: the stage's function.
        units: progress steps the runner reports when the stage ends (an int, or
            ``units(cfg) -> int``); a stage that takes ``progress`` reports its own.
        timed: whether the stage's wall time goes into ``timings_s`` (the final assembly
            stage is usually not worth a line).
    """

    name: str
    fn: Callable[..., Any]
    units: int | Callable[[dict], int] = 0
    timed: bool = True

    def n_units(self, cfg: dict) -> int:
        return int(self.units(cfg) if callable(self.units) else self.units)


def n_stage_units(stages: list[Stage], cfg: dict) -> int:
    """Total progress steps of ``stages`` (an experiment's ``n_units``)."""
    return sum(s.n_units(cfg) for s in stages)


def _stage_args(stage: Stage, available: dict[str, Any]) -> dict[str, Any]:
    params = inspect.signature(stage.fn).parameters
    missing = [p for p, v in params.items() if p not in available
               and v.default is inspect.Parameter.empty
               and v.kind not in (v.VAR_POSITIONAL, v.VAR_KEYWORD)]
    if missing:
        raise TypeError(f"stage {stage.name!r} needs {missing}, which no earlier stage "
                        f"produces; available: {sorted(available)}")
    return {p: available[p] for p in params if p in available}


def _code_digest() -> bytes:
    """SHA-256 of every source file of the installed ``jaxsusp`` (library, synthesis and
    experiments): a checkpoint written by other code is never reused, also in an editable
    install whose version number does not change when the code does."""
    import hashlib
    import importlib

    h = hashlib.sha256()
    for mod in ("jaxsusp", "jaxsusp.synthesis", "jaxsusp.experiments"):
        for d in importlib.import_module(mod).__path__:
            for f in sorted(Path(d).glob("*.py")) + sorted(Path(d).glob("_kernels/*.cc")):
                h.update(f.name.encode())
                h.update(f.read_bytes())
    return h.digest()


def _checkpoint_key(cfg: dict, code: bytes) -> str:
    """A checkpoint is reused only for the same settings, package versions and source code
    (``code``: :func:`_code_digest`)."""
    import hashlib

    h = hashlib.sha256(json.dumps(to_jsonable(cfg), sort_keys=True, default=str).encode())
    h.update(json.dumps(versions(), sort_keys=True).encode())
    h.update(code)
    return h.hexdigest()


def run_stages(stages: list[Stage], cfg: dict, out_dir: str | Path | None, *,
               progress: Callable | None = None, resume: bool = False
               ) -> tuple[dict[str, Any], dict[str, float]]:
    """Run ``stages`` in order; returns ``(outputs by stage name, timings_s)``.

    Each stage's output is pickled to ``out_dir/.stages/<name>.pkl`` (atomically) when it
    ends. With ``resume=True`` a stage whose checkpoint was written for the same settings,
    versions and package source (library, synthesis and experiments: any edit invalidates
    every checkpoint) is loaded instead of run (its progress steps are still reported), so
    an interrupted run restarts at the first unfinished stage. An output that cannot be
    pickled (a closure) is simply not checkpointed: that stage runs again.
    ``timings_s`` holds every timed stage's wall time and ``"total"``.
    """
    import pickle

    progress = progress or (lambda k=1: None)
    ck_dir = None if out_dir is None else Path(out_dir) / ".stages"
    available: dict[str, Any] = {"cfg": cfg, "out_dir": None if out_dir is None
                                 else Path(out_dir), "progress": progress}
    outputs: dict[str, Any] = {}
    timings: dict[str, float] = {}
    t_start = time.perf_counter()
    code = _code_digest() if ck_dir is not None else b""
    for stage in stages:
        if stage.name in available:
            raise ValueError(f"stage name {stage.name!r} is used twice or shadows "
                             f"{sorted(available)}")
        key = None if ck_dir is None else _checkpoint_key(cfg, code)
        path = None if ck_dir is None else ck_dir / f"{stage.name}.pkl"
        loaded = False
        if resume and path is not None and path.exists():
            with open(path, "rb") as f:
                saved = pickle.load(f)
            if saved.get("key") == key:
                out, loaded = saved["output"], True
                progress(stage.n_units(cfg))
        if not loaded:
            t0 = time.perf_counter()
            out = stage.fn(**_stage_args(stage, available))
            if stage.timed:
                timings[stage.name] = time.perf_counter() - t0
            if "progress" not in inspect.signature(stage.fn).parameters:
                progress(stage.n_units(cfg))
            if path is not None:
                try:
                    data = pickle.dumps({"key": key, "output": out})
                except (pickle.PicklingError, TypeError, AttributeError):
                    data = None
                if data is not None:
                    path.parent.mkdir(parents=True, exist_ok=True)
                    write_atomic(path, lambda f: f.write(data), binary=True)
        available[stage.name] = outputs[stage.name] = out
    timings["total"] = time.perf_counter() - t_start
    return outputs, timings


def run_to_results(stages: list[Stage], cfg: dict, out_dir: str | Path | None, *,
                   progress: Callable | None = None, resume: bool = False,
                   timings_key: str | None = "timings_s") -> dict:
    """An experiment's ``run``: :func:`run_stages`, then the dict of its final stage
    (named ``"results"``). The runner's wall times [s] (per timed stage and ``"total"``) are
    merged into ``results[timings_key]`` (over any the experiment wrote there);
    ``timings_key=None`` leaves them out."""
    out, timings = run_stages(stages, cfg, out_dir, progress=progress, resume=resume)
    res = out["results"]
    if timings_key is not None:
        res[timings_key] = {**res.get(timings_key, {}), **timings}
    return res
