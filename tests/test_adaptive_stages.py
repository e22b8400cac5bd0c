"""quarter_adaptive_robust as declared stages: small functions, progress steps that match
``n_units``, typed stage outputs that checkpoint, and a resume that recomputes nothing."""
from __future__ import annotations

import ast
import dataclasses
import inspect
import json

from jaxsusp.experiments import quarter_adaptive_robust as qar

# the tiny settings of test_adaptive's exp_res fixture
TINY = {"sim.horizon": 1.0, "convergence.horizon": 0.5, "mc.n": 4, "mc.horizon": 0.5,
        "sweep.n_freq": 2, "sweep.f_min": 2.0, "sweep.f_max": 4.0, "sweep.ramp": 0.2}
REFINEMENT_MARKER = "# ---- refinement case (tune_vs_lmi)"


def _tiny_cfg():
    from jaxsusp.experiments.__main__ import prepare

    [(_, _, cfg)] = prepare(["quarter_adaptive_robust"], quick=True, seed=0, sets=dict(TINY))
    return cfg


def test_every_function_of_the_experiment_is_at_most_80_lines():
    src = inspect.getsource(qar).split(REFINEMENT_MARKER)[0]
    long = [(n.name, n.end_lineno - n.lineno + 1) for n in ast.walk(ast.parse(src))
            if isinstance(n, (ast.FunctionDef, ast.AsyncFunctionDef))
            and n.end_lineno - n.lineno + 1 > 80]
    assert not long, long


def test_stages_are_declared_in_order_and_timed_as_before():
    names = [s.name for s in qar.STAGES]
    assert names == ["designs", "nominal_corner_sweep", "convergence", "linearised",
                     "montecarlo", "figures", "results"]
    assert [s.name for s in qar.STAGES if s.timed] == ["nominal_corner_sweep", "convergence",
                                                        "montecarlo"]


def test_progress_matches_n_units_and_resume_recomputes_nothing(tmp_path, monkeypatch):
    cfg = _tiny_cfg()
    steps = []
    res = qar.run(cfg, tmp_path, progress=lambda k=1: steps.append(k))
    assert sum(steps) == qar.n_units(cfg) == 8
    assert set(res["timings_s"]) == {"nominal_corner_sweep", "convergence", "montecarlo",
                                     "total"}
    for s in qar.STAGES:  # every output is a typed record (the final one the results dict)
        assert (tmp_path / ".stages" / f"{s.name}.pkl").exists(), s.name
        out_type = inspect.signature(s.fn).return_annotation
        if s.name != "results":
            assert out_type != "dict", s.name
    assert all(dataclasses.is_dataclass(getattr(qar, c)) for c in (
        "LawDesigns", "NominalRuns", "ConvergenceStudy", "LinearisedLoop", "MonteCarloRuns",
        "FigureFiles"))

    def refuse(*a, **k):
        raise AssertionError("a resumed run simulated again")

    monkeypatch.setattr(qar, "simulate", refuse)
    steps2 = []
    res2 = qar.run(cfg, tmp_path, progress=lambda k=1: steps2.append(k), resume=True)
    assert sum(steps2) == qar.n_units(cfg)
    assert set(res2["timings_s"]) == {"total"}  # nothing ran
    drop = ("timings_s", "versions")
    assert (json.dumps({k: v for k, v in res2.items() if k not in drop}, default=str)
            == json.dumps({k: v for k, v in res.items() if k not in drop}, default=str))


def test_convergence_stage_off_gives_no_report():
    cfg = _tiny_cfg()
    cfg["convergence"]["enabled"] = False
    assert qar.stage_convergence(cfg).report is None
