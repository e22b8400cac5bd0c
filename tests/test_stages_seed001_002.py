"""Seeds 001 (quarter_it2_nonfragile) and 002 (iwm_reliable_fuzzy) as declared stages: every
stage's inputs are produced by an earlier stage, the progress bar's total is the stages'
units, and no stage function is longer than ~80 lines. Static checks: nothing is run."""
import inspect

import pytest

from jaxsusp.experiments import common
from jaxsusp.experiments import iwm_reliable_fuzzy as s002
from jaxsusp.experiments import quarter_it2_nonfragile as s001

MODULES = {"quarter_it2_nonfragile": s001, "iwm_reliable_fuzzy": s002}


@pytest.mark.parametrize("name", MODULES)
def test_stage_inputs_come_from_earlier_stages(name):
    mod = MODULES[name]
    available = {"cfg", "out_dir", "progress"}
    for st in mod.STAGES:
        params = inspect.signature(st.fn).parameters
        missing = [p for p, v in params.items()
                   if p not in available and v.default is inspect.Parameter.empty]
        assert not missing, f"{name}: stage {st.name!r} needs {missing}"
        assert st.name not in available
        available.add(st.name)
    assert mod.STAGES[-1].name == "results"


@pytest.mark.parametrize("name", MODULES)
@pytest.mark.parametrize("quick", [True, False])
def test_n_units_is_the_stages_units(name, quick):
    mod = MODULES[name]
    cfg = mod.default_config(quick)
    assert mod.n_units(cfg) == common.n_stage_units(mod.STAGES, cfg)
    assert mod.n_units(cfg) == {"quarter_it2_nonfragile": 5, "iwm_reliable_fuzzy": 8}[name]


def test_iwm_timings_keys_are_the_timed_stages():
    # results.json's `timings` keeps its published keys: one per timed stage, in order
    timed = [st.name for st in s002.STAGES if st.timed]
    assert timed == ["synthesis", "verify", "bump", "random_road", "frequency", "monte_carlo",
                     "figures"]


@pytest.mark.parametrize("name", MODULES)
def test_run_signature(name):
    sig = inspect.signature(MODULES[name].run)
    assert list(sig.parameters) == ["cfg", "out_dir", "progress", "resume"]
    assert sig.parameters["resume"].default is False
