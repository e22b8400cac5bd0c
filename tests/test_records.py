"""jaxsusp.experiments.records: typed design / scenario records write exactly the entry they
were given (keys, order, absent keys stay absent), carry the schema's rules, survive a
checkpoint (pickle), and the summary reads the canonical keys."""
from __future__ import annotations

import pickle

from jaxsusp.experiments import records, summary
from jaxsusp.experiments.records import (MISSING, DesignRecord, ResultsContext,
                                         ScenarioRecord)

K = [[-1.0, 2.0, -3.0, 4.0]]


def _design() -> dict:
    return {"name": "hinf", "beta": 0.5, "structure": "state_feedback", "gain": K,
            "rule_gains": None, "certified": {"hinf_gamma": 9.0, "tau_bar": 0.0},
            "solver": {"name": "CLARABEL", "status": "optimal", "seconds": 0.1,
                       "iterations": 3},
            "verified": {"hinf_norm": 7.0}, "note": "x"}


def test_design_round_trip_keeps_keys_and_order():
    d = _design()
    r = DesignRecord.from_json(d)
    assert r.to_json() == d and list(r.to_json()) == list(d)
    assert r.extra == {"beta": 0.5, "note": "x"} and r.measured is MISSING
    assert not r.has("measured") and r.has("rule_gains") and r.get("beta") == 0.5


def test_design_built_by_fields_with_key_order():
    r = DesignRecord(name="a", structure="passive", gain=None, rule_gains=None,
                     certified={}, verified={}, solver=None, extra={"beta": 1.0},
                     key_order=("name", "beta"))
    assert list(r.to_json()) == ["name", "beta", "structure", "gain", "rule_gains",
                                 "certified", "verified", "solver"]
    assert records.passive_design().to_json() == {
        "name": "passive", "structure": "passive", "gain": None, "rule_gains": None,
        "certified": {}, "verified": {}, "solver": None}


def test_missing_keys_stay_missing_and_are_problems():
    d = _design()
    del d["verified"]
    r = DesignRecord.from_json(d)
    assert "verified" not in r.to_json()
    probs = r.problems(0, n_states=4, n_inputs=1, ctx=ResultsContext())
    assert probs == ["designs[0] (hinf): missing 'verified'"]


def test_design_problems_use_the_plant_sizes():
    probs = DesignRecord.from_json(_design()).problems(2, n_states=6, n_inputs=1,
                                                       ctx=ResultsContext())
    assert probs == ["designs[2] (hinf).gain: 4 columns, plant has 6 states"]


def test_scenario_record_problems_and_delay():
    s = {"name": "bump", "disturbance": {"kind": "bump", "height": 0.1, "length": 2.0,
                                         "speed": 8.0, "start": 0.5},
         "dt": 1e-3, "horizon": 3.0, "plant_params": {"ms": 320.0},
         "delay": {"kind": "fixed", "seconds": 0.01}, "metrics": {"a": {"rms_x": 1.0}}}
    r = ScenarioRecord.from_json(s)
    assert r.to_json() == s and r.is_delayed
    assert r.problems(0, ctx=ResultsContext(saturated=True, outputs=["body_acc"])) == [
        "scenarios[0] (bump): plant has a force bound, so the scenario must state 'u_max' "
        "(null if unsaturated)",
        "scenarios[0] (bump).metrics[a]: no metric named after a plant output ['body_acc']"]


def test_records_pickle_with_missing():
    r = pickle.loads(pickle.dumps(DesignRecord.from_json(_design())))
    assert r.measured is MISSING and r.to_json() == _design()


def test_summary_shows_the_canonical_keys_first():
    d = _design()
    d["verified"] = {"delayed_hinf_norm": 8.0, "hinf_grid": [1.0], "max_lmi_eig": -1e-6,
                     "delay_margin": 0.2, "hinf_norm": 8.0}
    res = {"designs": [d], "reported": {"hinf": {"gamma": 3.0, "hinf_gamma": 2.0}}}
    [row] = summary.design_rows({"x": res})
    assert row[3].startswith("hinf_gamma=9; tau_bar=0")
    assert row[4] == "hinf_norm=8; delay_margin=0.2; max_lmi_eig=-1e-06"
    assert row[5].startswith("hinf_gamma=2")
    assert set(summary.VERIFIED_SHOWN) == set(records.VERIFIED_KEYS)
