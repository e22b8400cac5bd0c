"""Command line: ``python -m jaxsusp.experiments`` (also installed as ``jaxsusp``).

    jaxsusp list
    jaxsusp run NAME... [--quick] [--out DIR] [--seed N] [--set key=value ...] [--debug]
    jaxsusp run NAME... --resume           (reuse the stages an interrupted run finished)
    jaxsusp run SEED_EXPERIMENT... --tune  (tune_vs_lmi restricted to those seeds)
    jaxsusp run all [--quick] ...          (every experiment, then results/summary.md)
    jaxsusp bench [--quick] [--json FILE]
    jaxsusp sweep STUDY.toml [--out DIR] [--quick] [--debug]   (docs/study.md)

Settings given with --set are typed and range-checked against each experiment's
configuration (experiments/config.py); a bad one, or an --out that cannot be written, stops
the run before anything is computed with one "jaxsusp: error:" line and exit status 2.
"""
from __future__ import annotations

import argparse
import difflib
import json
import importlib
import importlib.util
import inspect
import sys
import time
import traceback
from pathlib import Path

from jaxsusp.experiments import common, config, schema, summary

# experiment id -> module under experiments/, in the order `run all` runs them. Each module
# provides NAME, PAPER, default_config(quick) -> dict, n_units(cfg) -> int (progress steps),
# run(cfg, out_dir, progress=callable) -> results dict (docs/results.md), and
# summary_rows(results) -> list of flat dicts for the summary table. A module that is not
# written yet is left out of `list` and `all`.
_REGISTRY = {
    "passive": "jaxsusp.experiments.passive",
    "iwm_reliable_fuzzy": "jaxsusp.experiments.iwm_reliable_fuzzy",
    "halfcar_mixed_delay": "jaxsusp.experiments.halfcar_mixed_delay",
    "quarter_it2_nonfragile": "jaxsusp.experiments.quarter_it2_nonfragile",
    "quarter_adaptive_robust": "jaxsusp.experiments.quarter_adaptive_robust",
    "lateral_guaranteed_cost": "jaxsusp.experiments.lateral_guaranteed_cost",
    "active_suspension_benchmark": "jaxsusp.experiments.active_suspension_benchmark",
    "tune_vs_lmi": "jaxsusp.experiments.tune_vs_lmi",
}
EXPERIMENTS = {k: v for k, v in _REGISTRY.items()
               if importlib.util.find_spec(v) is not None}


class CliError(SystemExit):
    """A bad input, reported as one line on stderr with exit status 2 (``str()`` is the
    message, so callers can match it)."""

    def __init__(self, message: str):
        super().__init__(2)
        self.message = message

    def __str__(self) -> str:
        return self.message


def _one_line(e: BaseException) -> str:
    msg = e.args[0] if isinstance(e, KeyError) and e.args else str(e)
    return " | ".join(ln.strip() for ln in str(msg).splitlines() if ln.strip()) or type(e).__name__


def _fail(message: str, debug: bool = False):
    if debug:
        traceback.print_exc()
    print(f"jaxsusp: error: {message}", file=sys.stderr)
    raise CliError(message)


class _Parser(argparse.ArgumentParser):
    """argparse, with its usage errors on one line like every other CLI error."""

    def error(self, message):
        _fail(f"{message} (see {self.prog} --help)")


def experiment_module(name: str):
    """The module of experiment ``name`` (a key of :data:`EXPERIMENTS`); an unknown name
    raises :class:`~jaxsusp.experiments.config.ConfigError` with the nearest valid one."""
    try:
        return importlib.import_module(EXPERIMENTS[name])
    except KeyError:
        near = difflib.get_close_matches(name, list(EXPERIMENTS), n=1)
        hint = f"; did you mean {near[0]!r}?" if near else ""
        raise config.ConfigError(f"unknown experiment {name!r}{hint} valid: "
                                 f"{', '.join(EXPERIMENTS)}") from None


def prepare(names: list[str], *, quick: bool, seed: int, sets: dict,
            notes: list | None = None) -> list[tuple]:
    """``(name, module, cfg)`` for each experiment, every override coerced and checked
    (per key, then the module's ``validate_config``), before anything is computed. Any
    problem raises :class:`~jaxsusp.experiments.config.ConfigError` naming the experiment and key.

    A bare ``plant.<k>`` on a multi-plant experiment is copied into each case that has ``k``
    (:func:`~jaxsusp.experiments.config.spread_to_cases`); ``notes`` (when given) collects one line
    per such override naming the cases it changed."""
    config.refuse_runner_keys(sets)
    mods = [experiment_module(n) for n in names]
    out, used, valid = [], set(), set()
    for name, mod in zip(names, mods):
        try:
            defaults = mod.default_config(quick)
            cfg, u = config.apply(defaults, sets, declared=config.declared(mod),
                                  strict=len(mods) == 1)
            spread = config.spread_to_cases(cfg, sets, u)
            cfg["quick"], cfg["seed"] = quick, seed
            hook = getattr(mod, "validate_config", None)
            if hook is not None:
                hook(cfg)
        except (ValueError, KeyError, TypeError) as e:
            raise config.ConfigError(f"{name}: {_one_line(e)}") from e
        used |= u
        valid |= set(config.flat(defaults)) - set(config.RUNNER_KEYS)
        out.append((name, mod, cfg))
        if notes is not None:
            notes += [f"{name}: {n}" if len(mods) > 1 else n for n in spread]
    unused = [k for k in sets if k not in used]
    if unused:
        for name, mod, cfg in out:  # case.<unknown>.…: name the valid cases
            e = config.unknown_case_key(unused[0], cfg, config.schema(
                mod.default_config(quick), config.declared(mod)))
            if e is not None:
                raise config.ConfigError(f"{name}: {e}")
        e = config.unknown_key(unused[0], valid)
        raise config.ConfigError(f"{e} (no experiment of {', '.join(names)} has it)")
    return out


def format_table(rows: list[dict]) -> str:
    """Markdown table of summary rows (one per experiment x case x design)."""
    if not rows:
        return "(no rows)"
    cols = list(dict.fromkeys(k for r in rows for k in r))
    lines = ["| " + " | ".join(cols) + " |", "|" + "---|" * len(cols)]
    for r in rows:
        lines.append("| " + " | ".join(summary.fmt(r.get(c)) for c in cols) + " |")
    return "\n".join(lines)


def _resume_kw(mod, name: str, resume: bool) -> dict:
    """``{"resume": True}`` for an experiment whose ``run`` takes it (one made of stages),
    else ``{}`` (with a note when ``--resume`` was asked for: that one runs from the start)."""
    if not resume:
        return {}
    if "resume" in inspect.signature(mod.run).parameters:
        return {"resume": True}
    print(f"jaxsusp: {name} has no stages to resume; it runs from the start", file=sys.stderr)
    return {}


def run_experiments(names: list[str], *, quick: bool, out: Path, seed: int,
                    sets: dict, collect: dict | None = None,
                    resume: bool = False) -> list[dict]:
    """Run ``names`` in order, write each ``results.json``; return the summary rows (and put
    each results dict into ``collect[name]`` when given). Settings and ``out`` are checked
    first (:func:`prepare`, :func:`common.check_out_dir`), raising ``ConfigError``.
    ``resume``: each experiment reuses the stages an interrupted run with the same settings
    finished (passed to ``run`` only when true, so a module without stages still runs)."""
    from tqdm.auto import tqdm

    notes: list[str] = []
    prepared = prepare(names, quick=quick, seed=seed, sets=sets, notes=notes)
    common.check_out_dir(out, names)
    for n in notes:  # a bare plant.<k> on a multi-plant experiment: which cases it changed
        print(f"jaxsusp: {n}", file=sys.stderr)
    mods, cfgs = [m for _, m, _ in prepared], [c for _, _, c in prepared]
    rows, timings, failed = [], {}, []
    total = sum(mod.n_units(cfg) for mod, cfg in zip(mods, cfgs))
    overall = tqdm(total=total, desc="all" if len(mods) > 1 else names[0], unit="step",
                   position=0, disable=None)
    for name, mod, cfg in zip(names, mods, cfgs):
        t0 = time.perf_counter()
        bar = tqdm(total=mod.n_units(cfg), desc=name, unit="step", position=1, leave=False,
                   disable=None if len(mods) > 1 else True)

        def progress(k=1, bar=bar):
            bar.update(k)
            overall.update(k)

        try:
            res = mod.run(cfg, out / name, progress=progress, **_resume_kw(mod, name, resume))
        except Exception:  # one broken experiment must not hide the others' results
            if len(mods) == 1:
                raise
            bar.close()
            traceback.print_exc()
            failed.append(name)
            rows.append({"experiment": name, "error": traceback.format_exc(limit=1)
                         .strip().splitlines()[-1]})
            continue
        bar.close()
        res["wall_seconds"] = time.perf_counter() - t0
        res.setdefault("config", cfg)  # the effective settings, overrides applied
        timings[name] = res["wall_seconds"]
        problems = schema.validate(res, out / name)
        if problems:  # warn, never abort a finished run: the file records what is wrong
            print(f"WARNING: {name} results.json breaks the schema (docs/results.md):\n  "
                  + "\n  ".join(problems), file=sys.stderr)
            res["schema_problems"] = problems
        common.write_json_atomic(out / name / "results.json", res)
        if collect is not None:
            collect[name] = res
        for r in mod.summary_rows(res):
            r["wall_s"] = res["wall_seconds"]
            rows.append(r)
    overall.close()
    if failed:
        print(f"FAILED: {', '.join(failed)}", file=sys.stderr)
    return rows


def _sweep(args, debug: bool) -> int:
    """``jaxsusp sweep``: the whole study file is checked (and ``--out``) before anything is
    computed; a bad key ends in one ``jaxsusp: error:`` line and exit status 2."""
    from jaxsusp.experiments import sweep

    t0 = time.perf_counter()
    quick = args.quick or common.quick_from_env()
    try:
        study = sweep.load(args.study, quick=quick)
        out = Path(args.out) if args.out else sweep.default_out(args.study)
        common.check_out_dir(out)
    except config.ConfigError as e:
        _fail(_one_line(e), debug)
    try:
        sweep.run(study, out)
    except config.ConfigError as e:
        _fail(_one_line(e), debug)
    except ValueError as e:  # the library's own check (or an infeasible LMI) names it
        _fail(f"sweep {Path(args.study).name}: {_one_line(e)}"
              + ("" if debug else " (--debug: traceback)"), debug)
    print((out / "summary.md").read_text(), end="")
    print(f"\nwrote {out}/ in {time.perf_counter() - t0:.1f} s", file=sys.stderr)
    return 0


def _add_run_parsers(sub, dbg: dict) -> None:
    """``run`` and ``all``: the experiments' shared options."""
    for cmd in ("run", "all"):
        p = sub.add_parser(cmd, help="run experiments" if cmd == "run" else "run everything")
        if cmd == "run":
            p.add_argument("names", nargs="+", help="experiment ids, or 'all'")
        p.add_argument("--quick", action="store_true",
                       help=f"small batches and horizons (also {common.QUICK_ENV}=1)")
        p.add_argument("--out", default="results", help="output folder (default results/)")
        p.add_argument("--seed", type=int, default=0, help="seed of every random draw")
        p.add_argument("--set", action="append", default=[], metavar="KEY=VALUE",
                       help="override a setting, e.g. plant.ms=600 or road.speed=20 (typed "
                            "and range-checked; seed and quick: use --seed / --quick); in "
                            "passive, case.NAME.plant.ms=600 changes one plant case only")
        p.add_argument("--resume", action="store_true",
                       help="reuse the stages finished by an interrupted run with the same "
                            "settings (checkpoints under OUT/NAME/.stages/)")
        p.add_argument("--debug", **dbg)
        if cmd == "run":
            p.add_argument("--tune", action="store_true",
                           help="refine the named seed experiments' LMI designs by gradient "
                                "descent instead (runs tune_vs_lmi with seeds=NAMES)")


def build_parser() -> argparse.ArgumentParser:
    """The ``jaxsusp`` argument parser (subcommands list, run, all, sweep, bench)."""
    ap = _Parser(prog="jaxsusp", description=__doc__,
                 formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--debug", action="store_true", help="show tracebacks of errors")
    sub = ap.add_subparsers(dest="cmd", required=True)
    # SUPPRESS: a subcommand's unset --debug must not hide `jaxsusp --debug run ...`
    dbg = dict(action="store_true", default=argparse.SUPPRESS, help="show tracebacks of errors")
    sub.add_parser("list", help="list the experiments")
    _add_run_parsers(sub, dbg)
    sw = sub.add_parser("sweep", help="a Monte-Carlo study from one TOML file (docs/study.md)")
    sw.add_argument("study", help="the study file, e.g. examples/own_quarter_car.toml")
    sw.add_argument("--out", default=None,
                    help="output folder (default results/sweep_<study file stem>/)")
    sw.add_argument("--quick", action="store_true",
                    help=f"few samples, short horizon (also {common.QUICK_ENV}=1)")
    sw.add_argument("--debug", **dbg)
    b = sub.add_parser("bench", help="simulator throughput benchmark")
    b.add_argument("--quick", action="store_true")
    b.add_argument("--json", default=None, help="write the records to this file")
    b.add_argument("--debug", **dbg)
    return ap


def _tune_names(names: list[str], sets: dict) -> tuple[list[str], dict]:
    """``run SEED... --tune``: ``tune_vs_lmi`` with ``seeds = names``; raises
    ``ConfigError`` for a name without an LMI design or a ``--set seeds``."""
    from jaxsusp.experiments import tune_vs_lmi

    bad = [n for n in names if n not in tune_vs_lmi.SEEDS]
    if bad:
        raise config.ConfigError(f"--tune: no LMI design to refine for {bad}; valid: "
                                 f"{', '.join(tune_vs_lmi.SEEDS)}")
    if "seeds" in sets:
        raise config.ConfigError("--set seeds: --tune sets seeds from the names; "
                                 "give the seed experiments as names instead")
    return [tune_vs_lmi.NAME], {**sets, "seeds": list(names)}


def _write_summary(out: Path, names: list[str], rows: list[dict], results: dict, *,
                   quick: bool, seed: int, wall: float) -> None:
    """``summary.json`` and ``summary.md`` of a multi-experiment run; prints the console
    summary."""
    common.write_json_atomic(out / "summary.json", {
        "quick": quick, "seed": seed, "experiments": names, "rows": rows,
        "wall_seconds": wall, "versions": common.versions()})
    # read back what was written, so the summary is exactly the files' content
    back = {n: json.loads((out / n / "results.json").read_text()) for n in results}
    md = summary.markdown(back, rows, quick=quick, seed=seed, wall_s=wall)
    tmp = out / ".summary.md.tmp"
    tmp.write_text(md)
    tmp.replace(out / "summary.md")
    print(summary.console(back, wall_s=wall))


def _run_command(args, debug: bool) -> int:
    """``jaxsusp run`` / ``jaxsusp all``."""
    names = list(EXPERIMENTS) if args.cmd == "all" or args.names == ["all"] else args.names
    quick = args.quick or common.quick_from_env()
    out = Path(args.out)
    try:
        sets = config.parse_sets(args.set)
        if getattr(args, "tune", False):
            names, sets = _tune_names(names, sets)
    except config.ConfigError as e:
        _fail(_one_line(e), debug)
    t0 = time.perf_counter()
    results: dict = {}
    try:
        rows = run_experiments(names, quick=quick, out=out, seed=args.seed, sets=sets,
                               collect=results, resume=args.resume)
    except config.ConfigError as e:
        _fail(_one_line(e), debug)
    except ValueError as e:
        if len(names) > 1:  # run_experiments reports each experiment's own failure
            raise
        # the library checks its inputs with a ValueError naming the parameter; a TypeError
        # this deep is more likely a bug, so it keeps its traceback
        _fail(f"{names[0]}: {_one_line(e)}" + ("" if debug else " (--debug: traceback)"),
              debug)
    if len(names) == 1:
        print(format_table(rows))
    else:
        _write_summary(out, names, rows, results, quick=quick, seed=args.seed,
                       wall=time.perf_counter() - t0)
    print(f"\nwrote {out}/ in {time.perf_counter() - t0:.1f} s", file=sys.stderr)
    return 1 if any("error" in r for r in rows) else 0


def main(argv: list[str] | None = None) -> int:
    """Bad input (arguments, settings, ``--out``, or a single experiment's ``ValueError``)
    ends in one ``jaxsusp: error:`` line on stderr and exit status 2 (:class:`CliError`);
    ``--debug`` adds the traceback."""
    argv = list(sys.argv[1:] if argv is None else argv)
    debug = "--debug" in argv
    args = build_parser().parse_args(argv)
    if args.cmd == "list":
        for name in EXPERIMENTS:
            mod = experiment_module(name)
            print(f"{name:28s} {mod.PAPER}")
        return 0
    if args.cmd == "sweep":
        return _sweep(args, debug)
    if args.cmd == "bench":
        from jaxsusp.experiments import bench

        return bench.run_with_host_devices(quick=args.quick or common.quick_from_env(),
                                           json_path=args.json)
    return _run_command(args, debug)


if __name__ == "__main__":
    raise SystemExit(main())
