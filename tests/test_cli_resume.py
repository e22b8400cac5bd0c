"""``jaxsusp run NAME --resume``: the stages a run with the same settings finished are
reused (loaded from ``OUT/NAME/.stages/``), not recomputed, and give the same results."""
import json

import pytest

from jaxsusp.experiments import __main__ as cli
from jaxsusp.experiments import passive


def _numbers(res: dict) -> dict:
    """results.json without what legitimately differs between two runs."""
    return {k: v for k, v in res.items() if k not in ("wall_seconds", "versions")}


def test_resume_reuses_the_finished_stages(tmp_path, monkeypatch):
    argv = ["run", "passive", "--quick", "--out", str(tmp_path), "--resume"]
    assert cli.main(argv) == 0  # nothing to resume yet: every stage runs
    first = json.loads((tmp_path / "passive" / "results.json").read_text())
    assert {p.stem for p in (tmp_path / "passive" / ".stages").glob("*.pkl")} == {
        "cases", "results"}

    def no_simulation(name, cfg):
        raise AssertionError(f"--resume simulated case {name} again")

    monkeypatch.setattr(passive, "run_case", no_simulation)
    assert cli.main(argv) == 0
    second = json.loads((tmp_path / "passive" / "results.json").read_text())
    assert _numbers(second) == _numbers(first)
    assert second["cases"] and second["cases"][0]["scenarios"][0]["metrics"]["passive"]

    # other settings: the checkpoints do not apply, so the cases are simulated again
    with pytest.raises(AssertionError, match="simulated case"):
        cli.main(argv + ["--set", "sim.bump_start=0.4"])


def test_without_resume_the_stages_run_again(tmp_path, monkeypatch):
    argv = ["run", "passive", "--quick", "--out", str(tmp_path)]
    assert cli.main(argv) == 0
    calls = []
    real = passive.run_case
    monkeypatch.setattr(passive, "run_case", lambda name, cfg: calls.append(name)
                        or real(name, cfg))
    assert cli.main(argv) == 0
    assert calls == list(passive.CASES)


def test_resume_runs_an_experiment_without_stages_from_the_start(tmp_path, monkeypatch,
                                                                 capsys):
    from jaxsusp.experiments import common

    def old_style_run(cfg, out_dir, progress=None):  # no resume keyword
        return {**common.results_skeleton("passive", "p", quick=True, seed=0), "cases": []}

    monkeypatch.setattr(passive, "run", old_style_run)
    assert cli.main(["run", "passive", "--quick", "--out", str(tmp_path), "--resume"]) == 0
    assert "passive has no stages to resume" in capsys.readouterr().err
