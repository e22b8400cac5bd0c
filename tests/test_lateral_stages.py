"""Seed 004 ``lateral_guaranteed_cost`` as declared stages: the stage list, its progress
steps and timings keys, checked without running the experiment (the end-to-end run is
tests/test_lateral_experiment.py)."""
from __future__ import annotations

import ast
import inspect
from pathlib import Path

from jaxsusp.experiments import common
from jaxsusp.experiments import lateral_guaranteed_cost as lgc

RUNNER_ARGS = {"cfg", "out_dir", "progress"}


def test_stages_take_only_earlier_outputs_and_end_with_results():
    seen = set()
    for stage in lgc.STAGES:
        params = set(inspect.signature(stage.fn).parameters)
        assert params <= RUNNER_ARGS | seen, (stage.name, params - RUNNER_ARGS - seen)
        assert stage.name not in seen | RUNNER_ARGS
        seen.add(stage.name)
    assert lgc.STAGES[-1].name == "results"


def test_progress_steps_and_timings_keys_as_before():
    """Five progress steps (the CLI bar), the same timed keys in the same order."""
    for quick in (True, False):
        cfg = lgc.default_config(quick)
        assert lgc.n_units(cfg) == common.n_stage_units(lgc.STAGES, cfg) == 5
    timed = [s.name for s in lgc.STAGES if s.timed]
    assert timed == ["designs", "tier1", "tier2", "monte_carlo", "weight_sweep"]
    assert not any("progress" in inspect.signature(s.fn).parameters for s in lgc.STAGES)


def test_no_function_longer_than_80_lines():
    """The experiment proper (the tune_vs_lmi refinement case appended below it aside)."""
    src = Path(inspect.getsourcefile(lgc)).read_text()
    src = src.split("\n# ---- refinement case (tune_vs_lmi)")[0]
    long = [(n.name, n.end_lineno - n.lineno + 1) for n in ast.walk(ast.parse(src))
            if isinstance(n, (ast.FunctionDef, ast.AsyncFunctionDef))
            and n.end_lineno - n.lineno + 1 > 80]
    assert not long, long
