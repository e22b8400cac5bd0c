"""The experiments' stage runner: inputs by name, progress, timings, checkpoint and resume."""
import dataclasses

import pytest

from jaxsusp.experiments import common


@dataclasses.dataclass(frozen=True)
class Design:
    gain: float


def _stages(calls):
    def design(cfg):
        calls.append("design")
        return Design(gain=2.0 * cfg["k"])

    def simulate(cfg, design):
        calls.append("simulate")
        return design.gain + cfg["offset"]

    def closure(simulate):
        calls.append("closure")
        return lambda: simulate  # cannot be pickled: never checkpointed

    def assemble(design, simulate, closure):
        return {"gain": design.gain, "y": simulate, "z": closure()}

    return [common.Stage("design", design, units=2), common.Stage("simulate", simulate, units=1),
            common.Stage("closure", closure),
            common.Stage("assemble", assemble, timed=False)]


def test_stages_get_earlier_outputs_by_name_and_report_progress_and_time():
    calls, steps = [], []
    cfg = {"k": 3.0, "offset": 1.0}
    out, t = common.run_stages(_stages(calls), cfg, None, progress=lambda k=1: steps.append(k))
    assert out["assemble"] == {"gain": 6.0, "y": 7.0, "z": 7.0}
    assert calls == ["design", "simulate", "closure"]
    assert sum(steps) == common.n_stage_units(_stages([]), cfg) == 3
    assert set(t) == {"design", "simulate", "closure", "total"}
    assert t["total"] >= t["design"] >= 0.0


def test_resume_reuses_finished_stages_only_for_the_same_settings(tmp_path):
    cfg = {"k": 3.0, "offset": 1.0}
    common.run_stages(_stages([]), cfg, tmp_path)
    calls, steps = [], []
    out, _ = common.run_stages(_stages(calls), cfg, tmp_path, resume=True,
                               progress=lambda k=1: steps.append(k))
    # the picklable stages come from their checkpoints; the closure runs again
    assert calls == ["closure"] and out["assemble"]["y"] == 7.0 and sum(steps) == 3
    calls = []
    out, _ = common.run_stages(_stages(calls), {**cfg, "offset": 5.0}, tmp_path, resume=True)
    assert calls == ["design", "simulate", "closure"] and out["assemble"]["y"] == 11.0
    calls = []
    common.run_stages(_stages(calls), cfg, tmp_path)  # without resume nothing is reused
    assert calls == ["design", "simulate", "closure"]


def test_a_stage_whose_input_no_earlier_stage_makes_is_refused_by_name():
    def needs(cfg, missing_thing):
        return 1

    with pytest.raises(TypeError, match="missing_thing"):
        common.run_stages([common.Stage("needs", needs)], {}, None)
    with pytest.raises(ValueError, match="'cfg'"):
        common.run_stages([common.Stage("cfg", lambda: 1)], {}, None)
