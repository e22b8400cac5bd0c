"""``results/summary.md``: one report over every experiment's ``results.json``.

Everything here is read back from the results files (schema in docs/results.md), so the summary can
never disagree with them. Sections: designs (certified bound, verified bound, the paper's
number), hard constraints (worst peak ratio over every scenario a design ran), the
refinement cases' envelopes and per-family held-out results (tune_vs_lmi), the
experiments' own key metrics, and a figure index.
"""
from __future__ import annotations

import math
import re
from pathlib import Path

from jaxsusp.experiments.records import CERTIFIED_KEYS, VERIFIED_KEYS, DesignRecord

# the canonical quantities (one key each, docs/results.md) come first in a cell, then the
# design's other scalar keys fill it up
CERTIFIED_SHOWN = tuple(CERTIFIED_KEYS)
VERIFIED_SHOWN = tuple(VERIFIED_KEYS)


def fmt(v) -> str:
    """A cell of a markdown table: 4 significant digits, yes/NO, - for missing."""
    if v is None:
        return "-"
    if isinstance(v, bool):
        return "yes" if v else "NO"
    if isinstance(v, float):
        return "inf" if math.isinf(v) else f"{v:.4g}"
    if isinstance(v, (list, tuple)):
        return "[" + ", ".join(fmt(x) for x in v) + "]"
    return str(v)


def _pick(d: dict | None, keys, n: int = 3) -> str:
    """``k=v`` for the first ``n`` present keys of ``keys`` (then any other scalar keys)."""
    if not d:
        return "-"
    scalar = {k: v for k, v in d.items()
              if isinstance(v, (int, float, bool, list)) and not isinstance(v, dict)
              and (not isinstance(v, list) or len(v) <= 2)}
    order = [k for k in keys if k in scalar] + [k for k in scalar if k not in keys]
    return "; ".join(f"{k}={fmt(scalar[k])}" for k in order[:n]) or "-"


def _table(header: list[str], rows: list[list]) -> str:
    if not rows:
        return "(none)\n"
    lines = ["| " + " | ".join(header) + " |", "|" + "---|" * len(header)]
    lines += ["| " + " | ".join(fmt(c) if not isinstance(c, str) else c for c in r) + " |"
              for r in rows]
    return "\n".join(lines) + "\n"


def _cases(res: dict) -> list[tuple[str, dict]]:
    """An experiment's results, or each case of a multi-case one (``cases``)."""
    if isinstance(res.get("cases"), list) and res["cases"] and "designs" in res["cases"][0]:
        return [(str(c.get("name") or c.get("preset") or c.get("seed") or c.get("experiment")
                     or i), c) for i, c in enumerate(res["cases"])]
    if isinstance(res.get("cases"), dict):
        return list(res["cases"].items())
    return [("", res)]


def design_rows(results: dict[str, dict]) -> list[list]:
    rows = []
    for name, res in results.items():
        for case, r in _cases(res):
            reported = r.get("reported") or {}
            for d in map(DesignRecord.from_json, r.get("designs") or []):
                cert, ver = d.get("certified"), d.get("verified")
                rows.append([f"{name}{'/' + case if case else ''}", d.get("name", "?"),
                             d.get("structure", "-"),
                             _pick(cert if isinstance(cert, dict) else None, CERTIFIED_SHOWN),
                             _pick(ver if isinstance(ver, dict) else None, VERIFIED_SHOWN),
                             _pick(reported.get(d.get("name")), CERTIFIED_SHOWN)])
    return rows


def constraint_rows(results: dict[str, dict]) -> list[list]:
    """Per experiment and design: worst ``peak_*_ratio`` over all scenarios, and how many
    scenarios kept every ratio <= 1 (an unstable run counts as a failure). A scenario with
    ``"hard_constraints": false`` (a normalised input whose amplitude is arbitrary) is left
    out; one with ``"in_envelope": false`` (outside the operating envelope its design's
    constraints were trained for, tune_vs_lmi) counts in a separate row, design name
    suffixed ``[outside envelope]``."""
    rows = []
    for name, res in results.items():
        for case, r in _cases(res):
            worst: dict[str, tuple[float, str, str]] = {}
            passed: dict[str, list[int]] = {}
            for sc in r.get("scenarios") or []:
                if sc.get("hard_constraints") is False:  # e.g. a unit-PSD, normalised input
                    continue
                for design, m in (sc.get("metrics") or {}).items():
                    if not isinstance(m, dict):
                        continue
                    if sc.get("in_envelope") is False:  # verdict kept, counted apart
                        design = f"{design} [outside envelope]"
                    ratios = {k: v for k, v in m.items() if k.startswith("peak_")
                              and k.endswith("_ratio") and (isinstance(v, (int, float))
                                                            or v is None)}
                    if not ratios:
                        continue
                    vals = {k: (math.inf if v is None else float(v)) for k, v in ratios.items()}
                    k_w = max(vals, key=vals.get)
                    if design not in worst or vals[k_w] > worst[design][0]:
                        worst[design] = (vals[k_w], k_w[5:-6], sc.get("name", "?"))
                    p = passed.setdefault(design, [0, 0])
                    p[0] += all(v <= 1.0 for v in vals.values())
                    p[1] += 1
            for design, (v, out, scn) in worst.items():
                rows.append([f"{name}{'/' + case if case else ''}", design, v, out, scn,
                             f"{passed[design][0]}/{passed[design][1]}"])
    return rows


def _tune_cases(results: dict[str, dict]):
    """``(experiment, case)`` pairs of refinement cases (those with an ``envelope``)."""
    for name, res in results.items():
        for _, c in _cases(res):
            if isinstance(c.get("envelope"), dict):
                yield name, c


def _span(v) -> str:
    if isinstance(v, (list, tuple)) and len(v) == 2:
        return fmt(v[0]) if v[0] == v[1] else f"{fmt(v[0])}-{fmt(v[1])}"
    return fmt(v)


def envelope_rows(results: dict[str, dict]) -> list[list]:
    """Per refinement case: the declared envelope (disturbance families, plant and delay
    ranges), the worst-case samples in its training batch and the fallback step (1: the
    refined gain as trained, < 1: backtracked towards the LMI gain)."""
    rows = []
    for name, c in _tune_cases(results):
        env = c["envelope"]
        fams = []
        for k in ("bumps", "sines", "lane_changes", "roads"):
            for f in env.get(k) or []:
                fams.append(", ".join(f"{a}={_span(b)}" for a, b in f.items()
                                      if a not in ("trained_on", "family")) +
                            (f" ({f['family']})" if "family" in f else ""))
        plant = "; ".join(f"{k}={_span(v)}" for k, v in (env.get("plant") or {}).items())
        wc = [w["name"] for w in env.get("worst_case_training") or []]
        fb = env.get("fallback") or {}
        rows.append([f"{name}/{c.get('experiment', '?')}", " / ".join(fams), plant,
                     f"{len(wc)}: " + ", ".join(wc) if wc else "-", fb.get("step")])
    return rows


def envelope_scenario_rows(results: dict[str, dict]) -> list[list]:
    """Per refinement case and reported scenario: inside the envelope or not (and why), the
    worst-case training sample covering it, and the LMI / refined verdicts (pass: every
    bounded output <= 1; keeps: every bound the LMI keeps)."""
    rows = []
    for name, c in _tune_cases(results):
        names = [str(d.get("name", "")) for d in c.get("designs") or []]
        ref = next((n for n in names if n.startswith("refined_")), None)
        lmi = next((n for n in names if n.startswith("lmi_")), None)
        for sc in c.get("scenarios") or []:
            v = sc.get("constraint_verdict") or {}
            rows.append([f"{name}/{c.get('experiment', '?')}", sc.get("name", "?"),
                         sc.get("in_envelope"),
                         ", ".join(sc.get("worst_case_in_training") or []) or
                         ("statistical" if sc.get("statistical") else "-"),
                         (v.get(lmi) or {}).get("passes"), (v.get(ref) or {}).get("passes"),
                         (v.get(ref) or {}).get("keeps_every_bound_the_lmi_keeps"),
                         sc.get("envelope_reason", "-")])
    return rows


def family_rows(results: dict[str, dict]) -> list[list]:
    """Per refinement case, disturbance family and band: held-out mean RMS of the passive,
    LMI and refined designs, the refined reduction vs the LMI and the violating fractions."""
    rows = []
    for name, c in _tune_cases(results):
        fam = c.get("by_family") or {}
        key = f"{fam.get('metric', 'rms_body_acc')}_mean"
        for r in fam.get("rows") or []:
            d = r["designs"]
            nm = list(d)
            band = "all" if r["band"] is None else \
                f"{fmt(r['band'][0])}-{fmt(r['band'][1])} {fam.get('band_unit') or ''}"
            rows.append([f"{name}/{c.get('experiment', '?')}", r["family"], band, r["n"],
                         *[d[k].get(key) for k in nm], r["reduction_vs_lmi"],
                         " / ".join(fmt(d[k].get("fraction_violating_any")) for k in nm)])
    return rows


def _sizes(cfg) -> str:
    """The batch, sample and horizon settings of a config, flattened (``mc.n_samples=2000``)."""
    out = []

    def walk(d, pre):
        for k, v in d.items():
            key = f"{pre}{k}"
            if isinstance(v, dict):
                walk(v, key + ".")
            elif isinstance(v, (int, float)) and not isinstance(v, bool) and re.search(
                    r"(sample|batch|^n_|\.n_|horizon|n_steps|chunk)", key):
                out.append(f"{key}={fmt(v)}")

    if isinstance(cfg, dict):
        walk(cfg, "")
    return ", ".join(out[:8]) or "-"


def markdown(results: dict[str, dict], key_rows: list[dict], *, quick: bool, seed: int,
             wall_s: float) -> str:
    """The whole ``summary.md``; ``key_rows`` are the experiments' ``summary_rows``."""
    walls = {n: r.get("wall_seconds") for n, r in results.items()}
    parts = [f"# jaxsusp results summary\n\nquick = {quick}, seed = {seed}, total wall time "
             f"{wall_s:.1f} s. Every number below is read back from "
             "`<experiment>/results.json`.\n",
             "## Experiments\n", _table(["experiment", "paper", "wall [s]", "sizes"],
                                        [[n, r.get("paper", "-"), walls[n],
                                          _sizes(r.get("config"))]
                                         for n, r in results.items()]),
             *(["## FAILED experiments\n\n" + "".join(
                 f"- **{r['experiment']}**: {r['error']}\n" for r in key_rows if "error" in r)]
               if any("error" in r for r in key_rows) else []),
             "## Designs: certified vs verified vs paper\n",
             "`certified`: what the LMI certificate claims; `verified`: an independent "
             "computation (jaxsusp.synthesis.analysis, simulation); `paper`: the paper's number.\n\n",
             _table(["experiment", "design", "structure", "certified", "verified", "paper"],
                    design_rows(results)),
             "## Hard constraints (worst peak ratio over every scenario)\n",
             "A ratio is the peak of the signal over its bound; pass = every bounded output "
             "<= 1 in that scenario (`inf`: the run diverged).\n\n",
             _table(["experiment", "design", "worst peak ratio", "output", "scenario",
                     "scenarios passed"], constraint_rows(results)),
             *(["## Refinement envelope (tune_vs_lmi)\n",
                "Each refinement case declares the envelope its hard constraints are trained "
                "for; a reported scenario inside it has its worst case in the training batch. "
                "`fallback step`: 1 = the refined gain as trained, < 1 = backtracked towards "
                "the LMI gain until it keeps every bound the LMI keeps.\n\n",
                _table(["case", "disturbance families", "plant / delay ranges",
                        "worst cases in training", "fallback step"], envelope_rows(results)),
                "\n",
                _table(["case", "scenario", "in envelope", "worst case trained", "LMI passes",
                        "refined passes", "refined keeps LMI's bounds", "reason"],
                       envelope_scenario_rows(results)),
                "## Held-out results per disturbance family (tune_vs_lmi)\n",
                "Mean RMS of the objective output on the held-out samples of each family and "
                "band (passive / LMI / refined); reduction = 1 - refined / LMI; violating: "
                "fraction of the row's samples breaking a hard constraint.\n\n",
                _table(["case", "family", "band", "n", "passive", "LMI", "refined",
                        "reduction vs LMI", "violating (passive / LMI / refined)"],
                       family_rows(results))]
               if any(True for _ in _tune_cases(results)) else []),
             "## Key metrics per experiment\n"]
    by_exp: dict[str, list[dict]] = {}
    for r in (r for r in key_rows if "error" not in r):
        by_exp.setdefault(r.get("experiment", "?"), []).append(r)
    for exp, rows in by_exp.items():
        cols = [c for c in dict.fromkeys(k for r in rows for k in r) if c not in
                ("experiment", "wall_s")]
        parts.append(f"### {exp}\n\n" + _table(cols, [[r.get(c) for c in cols] for r in rows]))
        parts.append("\n")
    parts.append("## Figure index\n")
    for n, r in results.items():
        figs = r.get("figures") or []
        for _, c in _cases(r)[1:] if len(_cases(r)) > 1 else []:
            figs += [f for f in c.get("figures") or [] if f not in figs]
        if figs:
            parts.append(f"- **{n}**: " + ", ".join(f"[{Path(f).name}]({n}/{f})" for f in figs))
    return "\n".join(parts) + "\n"


def console(results: dict[str, dict], *, wall_s: float) -> str:
    """The short table printed at the end of ``jaxsusp run all``: one line per design."""
    worst = {(r[0], r[1]): r for r in constraint_rows(results)}
    rows = []
    for exp, design, _, cert, ver, paper in design_rows(results):
        w = worst.get((exp, design))
        rows.append([exp, design, cert, ver, paper, w[2] if w else None, w[5] if w else "-"])
    return ("\n" + _table(["experiment", "design", "certified", "verified", "paper",
                            "worst peak ratio", "scenarios passed"], rows)
            + f"\ntotal {wall_s:.1f} s; details in summary.md\n")
