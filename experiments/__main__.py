"""Command line: ``python -m experiments`` (also installed as ``jaxsusp``).

    jaxsusp list
    jaxsusp run NAME... [--quick] [--out DIR] [--seed N] [--set key=value ...]
    jaxsusp run SEED_EXPERIMENT... --tune  (tune_vs_lmi restricted to those seeds)
    jaxsusp run all [--quick] ...          (every experiment, then results/summary.md)
    jaxsusp bench [--quick] [--json FILE]
"""
from __future__ import annotations

import argparse
import json
import importlib
import importlib.util
import sys
import time
import traceback
from pathlib import Path

from experiments import common, schema, summary

# experiment id -> module under experiments/, in the order `run all` runs them. Each module
# provides NAME, PAPER, default_config(quick) -> dict, n_units(cfg) -> int (progress steps),
# run(cfg, out_dir, progress=callable) -> results dict (RESULTS.md), and
# summary_rows(results) -> list of flat dicts for the summary table. A module that is not
# written yet is left out of `list` and `all`.
_REGISTRY = {
    "passive": "experiments.passive",
    "iwm_reliable_fuzzy": "experiments.iwm_reliable_fuzzy",
    "halfcar_mixed_delay": "experiments.halfcar_mixed_delay",
    "quarter_it2_nonfragile": "experiments.quarter_it2_nonfragile",
    "quarter_adaptive_robust": "experiments.quarter_adaptive_robust",
    "lateral_guaranteed_cost": "experiments.lateral_guaranteed_cost",
    "tune_vs_lmi": "experiments.tune_vs_lmi",
}
EXPERIMENTS = {k: v for k, v in _REGISTRY.items()
               if importlib.util.find_spec(v) is not None}


def _module(name: str):
    try:
        return importlib.import_module(EXPERIMENTS[name])
    except KeyError:
        raise SystemExit(f"unknown experiment {name!r}; valid: {', '.join(EXPERIMENTS)}") from None


def format_table(rows: list[dict]) -> str:
    """Markdown table of summary rows (one per experiment x case x design)."""
    if not rows:
        return "(no rows)"
    cols = list(dict.fromkeys(k for r in rows for k in r))
    lines = ["| " + " | ".join(cols) + " |", "|" + "---|" * len(cols)]
    for r in rows:
        lines.append("| " + " | ".join(summary.fmt(r.get(c)) for c in cols) + " |")
    return "\n".join(lines)


def run_experiments(names: list[str], *, quick: bool, out: Path, seed: int,
                    sets: dict, collect: dict | None = None) -> list[dict]:
    """Run ``names`` in order, write each ``results.json``; return the summary rows (and put
    each results dict into ``collect[name]`` when given)."""
    from tqdm.auto import tqdm

    mods = [_module(n) for n in names]
    cfgs, used = [], set()
    for mod in mods:
        cfg, u = common.apply_overrides(mod.default_config(quick), sets, strict=len(mods) == 1)
        used |= u
        cfg["quick"], cfg["seed"] = quick, seed
        cfgs.append(cfg)
    unused = set(sets) - used
    if unused:
        raise SystemExit(f"--set key(s) {sorted(unused)} match no setting of {names}")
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
            res = mod.run(cfg, out / name, progress=progress)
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
            print(f"WARNING: {name} results.json breaks RESULTS.md:\n  "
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


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="jaxsusp", description=__doc__,
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    sub = ap.add_subparsers(dest="cmd", required=True)
    sub.add_parser("list", help="list the experiments")
    for cmd in ("run", "all"):
        p = sub.add_parser(cmd, help="run experiments" if cmd == "run" else "run everything")
        if cmd == "run":
            p.add_argument("names", nargs="+", help="experiment ids, or 'all'")
        p.add_argument("--quick", action="store_true",
                       help=f"small batches and horizons (also {common.QUICK_ENV}=1)")
        p.add_argument("--out", default="results", help="output folder (default results/)")
        p.add_argument("--seed", type=int, default=0, help="seed of every random draw")
        p.add_argument("--set", action="append", default=[], metavar="KEY=VALUE",
                       help="override a setting, e.g. plant.ms=600 or road.speed=20")
        if cmd == "run":
            p.add_argument("--tune", action="store_true",
                           help="refine the named seed experiments' LMI designs by gradient "
                                "descent instead (runs tune_vs_lmi with seeds=NAMES)")
    b = sub.add_parser("bench", help="simulator throughput benchmark")
    b.add_argument("--quick", action="store_true")
    b.add_argument("--json", default=None, help="write the records to this file")
    args = ap.parse_args(argv)

    if args.cmd == "list":
        for name in EXPERIMENTS:
            mod = _module(name)
            print(f"{name:28s} {mod.PAPER}")
        return 0
    if args.cmd == "bench":
        from experiments import bench

        return bench.run_with_host_devices(quick=args.quick or common.quick_from_env(),
                                           json_path=args.json)

    names = list(EXPERIMENTS) if args.cmd == "all" or args.names == ["all"] else args.names
    quick = args.quick or common.quick_from_env()
    out = Path(args.out)
    sets = common.parse_sets(args.set)
    if getattr(args, "tune", False):
        from experiments import tune_vs_lmi

        bad = [n for n in names if n not in tune_vs_lmi.SEEDS]
        if bad:
            raise SystemExit(f"--tune: no LMI design to refine for {bad}; valid: "
                             f"{', '.join(tune_vs_lmi.SEEDS)}")
        sets = {**sets, "seeds": list(names)}
        names = [tune_vs_lmi.NAME]
    t0 = time.perf_counter()
    results: dict = {}
    rows = run_experiments(names, quick=quick, out=out, seed=args.seed, sets=sets,
                           collect=results)
    if len(names) == 1:
        print(format_table(rows))
    else:
        wall = time.perf_counter() - t0
        common.write_json_atomic(out / "summary.json", {
            "quick": quick, "seed": args.seed, "experiments": names, "rows": rows,
            "wall_seconds": wall, "versions": common.versions()})
        # read back what was written, so the summary is exactly the files' content
        back = {n: json.loads((out / n / "results.json").read_text()) for n in results}
        md = summary.markdown(back, rows, quick=quick, seed=args.seed, wall_s=wall)
        tmp = out / ".summary.md.tmp"
        tmp.write_text(md)
        tmp.replace(out / "summary.md")
        print(summary.console(back, wall_s=wall))
    print(f"\nwrote {out}/ in {time.perf_counter() - t0:.1f} s", file=sys.stderr)
    return 1 if any("error" in r for r in rows) else 0


if __name__ == "__main__":
    raise SystemExit(main())
