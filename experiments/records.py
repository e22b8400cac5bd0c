"""Typed records of a ``results.json``: one :class:`DesignRecord` per ``designs[]`` entry, one
:class:`ScenarioRecord` per ``scenarios[]`` entry (schema in ``docs/results.md``).

Experiments build their entries as records and write ``record.to_json()``; the schema check
(:func:`jaxsusp.experiments.schema.validate`) reads each entry back with ``from_json`` and
collects ``record.problems(...)``, so every rule on a design or a scenario lives here, once.

A record keeps the keys it was given in their order (``key_order``), so ``to_json`` writes
exactly the dict the experiment meant, and a key absent from the file stays absent
(:data:`MISSING`) instead of becoming ``null``.

**One name per quantity** (``docs/results.md``, "Canonical quantities"): the canonical keys
are :data:`CERTIFIED_KEYS` in ``certified`` and :data:`VERIFIED_KEYS` in ``verified``; an
experiment may add detail under other names, never a second name for the same quantity.
"""
from __future__ import annotations

import dataclasses
import math
import re
from typing import Any, Mapping


class _Missing:
    """The value of a key that the entry does not have (distinct from ``None`` = JSON null)."""

    _instance = None

    def __new__(cls):
        if cls._instance is None:
            cls._instance = super().__new__(cls)
        return cls._instance

    def __repr__(self) -> str:
        return "MISSING"

    def __reduce__(self):  # one instance, also after a checkpoint round trip
        return (_Missing, ())


MISSING: Any = _Missing()

DESIGN_KEYS = ("name", "structure", "gain", "rule_gains", "certified", "verified")
SCENARIO_KEYS = ("name", "disturbance", "dt", "horizon", "plant_params", "delay")
# structures whose law is u = K x or u = K y, so a gain matrix must be given
LINEAR_STRUCTURES = ("state_feedback", "output_feedback")
SCHEDULE_MIN = 20
_DELAY_KIND = re.compile(r"^[a-z][a-z0-9_]*$")

# canonical quantities: key -> (unit, meaning); docs/results.md has the same table
CERTIFIED_KEYS = {
    "hinf_gamma": ("output unit per disturbance unit",
                   "H-inf level the certificate proves over the set it is certified for"),
    "gamma2": ("output unit per (m^2/s)^1/2", "energy-to-peak level of the certificate"),
    "guaranteed_cost": ("cost unit", "guaranteed quadratic cost bound"),
    "tau_bar": ("s", "largest delay the certificate covers (0: delay-free)"),
    "actuator_effectiveness": ("1", "actuator effectiveness (range) the certificate covers"),
    "vx": ("m/s", "speed the gain is certified for (an operating point)"),
}
VERIFIED_KEYS = {
    "hinf_norm": ("output unit per disturbance unit",
                  "closed-loop H-inf norm recomputed over the set the design is certified "
                  "for (max over its grid / corners / delays)"),
    "delay_margin": ("s", "largest constant input delay the closed loop stays stable for "
                          "(worst case over the certified set; null: delay-independent)"),
    "max_lmi_eig": ("1", "largest eigenvalue of the independent analysis LMI (< 0: holds)"),
}


@dataclasses.dataclass(frozen=True)
class ResultsContext:
    """What a design's or scenario's rules need to know about the whole results file.

    Attributes:
        lateral: the plant is a lateral (bicycle) model.
        saturated: the plant has a force bound (``u_max`` / ``f_max`` in its params).
        faults: the experiment has actuator faults.
        delayed: some scenario is simulated with a non-zero delay.
        outputs: ``plant.output_names``, or ``None``.
    """

    lateral: bool = False
    saturated: bool = False
    faults: bool = False
    delayed: bool = False
    outputs: list | None = None


def _is_num(v) -> bool:
    return isinstance(v, (int, float)) and not isinstance(v, bool)


def _finite(v) -> bool:
    return _is_num(v) and math.isfinite(v)


def _matrix(g, where: str, problems: list[str]) -> tuple[int, int] | None:
    """Shape of ``g`` if it is a non-empty list of equal-length lists of finite numbers."""
    if not isinstance(g, list) or not g or not all(isinstance(r, list) for r in g):
        problems.append(f"{where}: must be a list of lists (matrix), got {type(g).__name__}")
        return None
    ncol = len(g[0])
    if ncol == 0 or any(len(r) != ncol for r in g):
        problems.append(f"{where}: rows of unequal or zero length {[len(r) for r in g]}")
        return None
    bad = [v for r in g for v in r if not _finite(v)]
    if bad:
        problems.append(f"{where}: non-finite or non-numeric entries {bad[:3]}")
        return None
    return len(g), ncol




def _is_fuzzy(d: dict) -> bool:
    return "fuzzy" in str(d.get("structure", "")) or bool(d.get("rule_gains"))


def _is_fault_design(d: dict) -> bool:
    cert = d.get("certified") if isinstance(d.get("certified"), dict) else {}
    text = f"{d.get('name', '')} {d.get('structure', '')}".lower()
    return ("reliable" in text or "fault" in text
            or any("fault" in k or "effectiveness" in k for k in cert))


# operating points that the schema puts in `certified` without their being bounds
_NOT_BOUNDS = ("vx",)
# a certified dict with one of these has peak (energy-to-peak) bounds tied to an energy level,
# so it must say what that energy is and which of its peak constraints bind
_PEAK_KEYS = ("peak_bounds", "energy_to_peak_bound", "gamma2", "road_energy")
_SCOPE_KEYS = ("disturbance_energy", "disturbance_energy_unit", "peak_active", "peak_margin")


def _check_peak_scope(cert: dict, where: str, problems: list[str]) -> None:
    """``disturbance_energy`` (> 0, with its unit), ``peak_active`` {output: bool} and
    ``peak_margin`` {output: number >= 0} on the same outputs (those of ``peak_bounds``)."""
    w = f"{where}.certified"
    e = cert.get("disturbance_energy")
    if not (_finite(e) and e > 0):
        problems.append(f"{w}: a design with peak bounds must state disturbance_energy (the "
                        f"input energy ||w||_2^2 its peak bounds hold for, a positive number), "
                        f"got {e!r}")
    unit = cert.get("disturbance_energy_unit")
    if not (isinstance(unit, str) and unit):
        problems.append(f"{w}.disturbance_energy_unit: must name the unit of "
                        f"disturbance_energy (e.g. 'm^2/s'), got {unit!r}")
    act, mar = cert.get("peak_active"), cert.get("peak_margin")
    if not (isinstance(act, dict) and all(isinstance(v, bool) for v in act.values())):
        problems.append(f"{w}.peak_active: must be a dict output -> true/false, got {act!r}")
        act = None
    if not (isinstance(mar, dict) and all(_finite(v) and v >= 0 for v in mar.values())):
        problems.append(f"{w}.peak_margin: must be a dict output -> number >= 0, got {mar!r}")
        mar = None
    if act is not None and mar is not None and set(act) != set(mar):
        problems.append(f"{w}: peak_active {sorted(act)} and peak_margin {sorted(mar)} must "
                        f"name the same outputs")
    pb = cert.get("peak_bounds")
    if act is not None and isinstance(pb, dict) and set(act) != set(pb):
        problems.append(f"{w}.peak_active: outputs {sorted(act)} differ from peak_bounds "
                        f"{sorted(pb)}")


def _has_numeric_bound(cert) -> bool:
    return isinstance(cert, dict) and any(_finite(v) for k, v in cert.items()
                                          if k not in _NOT_BOUNDS)


# a controller with its own state (u = K(s) y): no static gain; it must store the generalized
# plant it was designed on (`plant.generalized`) and its realisation (`controller`), so that
# outside tools can rebuild the closed loop and re-verify the certified gamma
DYNAMIC_PREFIX = "dynamic_output_feedback"
GENERALIZED_KEYS = ("A", "B1", "B2", "C1", "C2", "D11", "D12", "D21", "D22")


def _check_dynamic(d: dict, where: str, problems: list[str]) -> None:
    """``plant.generalized`` {A, B1, B2, C1, C2, D11, D12, D21, D22, nmeas, ncon} and
    ``controller`` {A, B, C, D}, with every shape consistent."""
    gp = d.get("plant", {}).get("generalized") if isinstance(d.get("plant"), dict) else None
    if not isinstance(gp, dict):
        problems.append(f"{where}: dynamic design must store plant.generalized (dict)")
        return
    sh = {k: _matrix(gp.get(k), f"{where}.plant.generalized.{k}", problems)
          for k in GENERALIZED_KEYS}
    nmeas, ncon = gp.get("nmeas"), gp.get("ncon")
    for k, v in (("nmeas", nmeas), ("ncon", ncon)):
        if not (isinstance(v, int) and not isinstance(v, bool) and v >= 1):
            problems.append(f"{where}.plant.generalized.{k}: must be an integer >= 1, got {v!r}")
    if any(v is None for v in sh.values()):
        return
    n, nw, nz = sh["A"][0], sh["B1"][1], sh["C1"][0]
    nu, ny = sh["B2"][1], sh["C2"][0]
    want = {"A": (n, n), "B1": (n, nw), "B2": (n, nu), "C1": (nz, n), "C2": (ny, n),
            "D11": (nz, nw), "D12": (nz, nu), "D21": (ny, nw), "D22": (ny, nu)}
    for k, s in want.items():
        if sh[k] != s:
            problems.append(f"{where}.plant.generalized.{k}: shape {sh[k]}, expected {s}")
    if (nmeas, ncon) != (ny, nu):
        problems.append(f"{where}.plant.generalized: nmeas, ncon = {nmeas}, {ncon} but C2 has "
                        f"{ny} rows and B2 {nu} columns")
    K = d.get("controller")
    if not isinstance(K, dict):
        problems.append(f"{where}: dynamic design must store controller {{A, B, C, D}}")
        return
    ks = {k: _matrix(K.get(k), f"{where}.controller.{k}", problems) for k in "ABCD"}
    if any(v is None for v in ks.values()):
        return
    nk = ks["A"][0]
    for k, s in {"A": (nk, nk), "B": (nk, ny), "C": (nu, nk), "D": (nu, ny)}.items():
        if ks[k] != s:
            problems.append(f"{where}.controller.{k}: shape {ks[k]}, expected {s} (controller "
                            f"of {nk} states from the {ny} measurements to the {nu} controls)")


def _check_gain(d, where, structure, n_states, n_inputs, problems):
    """``gain``: a matrix for a static linear law (``u = K x`` with ``n_states`` columns, or
    ``u = K y`` with one column per ``measured`` output), ``n_inputs`` rows. Returns its
    shape, ``None`` when there is none."""
    gain = d.get("gain")
    linear = any(s in structure for s in LINEAR_STRUCTURES)
    if gain is None:
        if linear and not structure.startswith(DYNAMIC_PREFIX):
            problems.append(f"{where}: structure '{structure}' needs a gain matrix, got null")
        return None
    shape = _matrix(gain, f"{where}.gain", problems)
    if shape is None:
        return None
    if "output_feedback" in structure:
        meas = d.get("measured")
        if not isinstance(meas, list) or not meas:
            problems.append(f"{where}: output_feedback design must name its rows in "
                            f"'measured' (list)")
        elif not all(isinstance(m, str) for m in meas):
            problems.append(f"{where}.measured: must name the measured rows (strings, "
                            f"e.g. 'defl'), got {meas}")
        elif shape[1] != len(meas):
            problems.append(f"{where}.gain: {shape[1]} columns but {len(meas)} measured "
                            f"outputs {meas}")
    elif n_states is not None and shape[1] != n_states:
        problems.append(f"{where}.gain: {shape[1]} columns, plant has {n_states} states")
    if n_inputs is not None and shape[0] != n_inputs:
        problems.append(f"{where}.gain: {shape[0]} rows, plant has {n_inputs} inputs")
    return shape


def _check_rule_gains(rg, where, problems):
    """A fuzzy design's ``rule_gains``: one ``{"gain", "params" | "premise"}`` per rule."""
    if not isinstance(rg, list) or not rg:
        problems.append(f"{where}: fuzzy design needs rule_gains (one matrix per rule)")
        return
    for j, r in enumerate(rg):
        if not isinstance(r, dict) or "gain" not in r or not (
                isinstance(r.get("params"), dict) or isinstance(r.get("premise"), dict)):
            problems.append(f"{where}.rule_gains[{j}]: must be a dict with 'gain' and "
                            f"the rule's premise vertex ('params' or 'premise')")
        else:
            _matrix(r["gain"], f"{where}.rule_gains[{j}].gain", problems)


def _check_schedule(sched, where, shape, problems):
    """A fuzzy design's ``gain_schedule``: at least :data:`SCHEDULE_MIN` entries
    ``{"params": {premise: number}, "gain": matrix of the design gain's ``shape``}``."""
    if not isinstance(sched, list) or len(sched) < SCHEDULE_MIN:
        got = len(sched) if isinstance(sched, list) else "none"
        problems.append(f"{where}: fuzzy design needs gain_schedule with >= {SCHEDULE_MIN} "
                        f"entries, got {got}")
        return
    for j, e in enumerate(sched):
        w = f"{where}.gain_schedule[{j}]"
        if not isinstance(e, dict) or not isinstance(e.get("params"), dict):
            problems.append(f"{w}: must be {{'params': {{...}}, 'gain': [[...]]}}")
            continue
        if not e["params"] or not all(_finite(v) for v in e["params"].values()):
            problems.append(f"{w}.params: must map premise names to finite numbers")
        s = _matrix(e.get("gain"), f"{w}.gain", problems)
        if s is not None and shape is not None and s != shape:
            problems.append(f"{w}.gain: shape {s} differs from gain's {shape}")


def _check_solver(d, where, problems):
    """Certified bounds come from a solve: ``solver`` names it and its status, and gives
    its ``seconds`` and ``iterations`` (numbers or null)."""
    solver = d.get("solver")
    if not isinstance(solver, dict):
        problems.append(f"{where}: certified bounds but no 'solver' info")
        return
    for k in ("name", "status"):
        if not isinstance(solver.get(k), str):
            problems.append(f"{where}.solver: missing '{k}'")
    for k in ("seconds", "iterations"):
        if k not in solver:
            problems.append(f"{where}.solver: missing '{k}'")
        elif solver[k] is not None and not _is_num(solver[k]):
            problems.append(f"{where}.solver.{k}: must be a number or null")


def _check_certificate(d, where, structure, ctx, problems):
    """``certified`` / ``verified`` are dicts; an LMI bound states its solver and, for a
    delay-dependent design, ``tau_bar`` [s]; a fault design its actuator effectiveness; peak
    bounds their scope; a lateral design its speed ``vx`` [m/s]."""
    for k in ("certified", "verified"):
        if k in d and not isinstance(d[k], dict):
            problems.append(f"{where}.{k}: must be a dict")
    cert = d.get("certified") if isinstance(d.get("certified"), dict) else {}
    lmi_bound = (any(s in structure for s in LINEAR_STRUCTURES) and _has_numeric_bound(cert))
    if lmi_bound:  # an LMI gave these bounds
        _check_solver(d, where, problems)
    if _is_fault_design(d):
        ae = cert.get("actuator_effectiveness")
        if ae is None:
            problems.append(f"{where}: actuator-fault design must state "
                            f"certified.actuator_effectiveness")
        elif not (_finite(ae) or (isinstance(ae, list) and len(ae) == 2
                                  and all(_finite(v) for v in ae) and ae[0] <= ae[1])):
            problems.append(f"{where}.certified.actuator_effectiveness: must be a number or "
                            f"[low, high], got {ae!r}")
    if lmi_bound:
        text = f"{d.get('name', '')} {structure}".lower()
        delay_dependent = ("delay" in text or ctx.delayed
                           or any(k.startswith(("delay", "tau")) for k in cert))
        if delay_dependent and not _finite(cert.get("tau_bar")):
            problems.append(f"{where}: delay-dependent design (or one simulated with delay) "
                            f"must state certified.tau_bar in seconds")
    if any(k in cert for k in _PEAK_KEYS + _SCOPE_KEYS):
        _check_peak_scope(cert, where, problems)
    if ctx.lateral and d.get("gain") is not None and not _finite(cert.get("vx")):
        problems.append(f"{where}: lateral design must state certified.vx (m/s)")


def _ordered(fields: dict[str, Any], extra: Mapping[str, Any],
             key_order: tuple[str, ...]) -> dict[str, Any]:
    """``fields`` (less the missing ones) and ``extra``, in ``key_order`` first."""
    present = {k: v for k, v in fields.items() if v is not MISSING}
    present.update(extra)
    out = {k: present[k] for k in key_order if k in present}
    out.update((k, v) for k, v in present.items() if k not in out)
    return out


class _Record:
    """Shared JSON plumbing of the records: named fields, ``extra`` keys, ``key_order``."""

    @classmethod
    def _named(cls) -> tuple[str, ...]:
        """The record's documented keys: its dataclass fields but ``extra`` and
        ``key_order``."""
        return tuple(f.name for f in dataclasses.fields(cls)
                     if f.name not in ("extra", "key_order"))

    def to_json(self) -> dict[str, Any]:
        """The entry as written to ``results.json`` (same keys, same order)."""
        fields = {k: getattr(self, k) for k in self._named()}
        return _ordered(fields, self.extra, self.key_order)

    @classmethod
    def from_json(cls, d: Mapping[str, Any]):
        """The record of a ``results.json`` entry; absent keys become :data:`MISSING`."""
        keys = cls._named()
        named = {k: d.get(k, MISSING) for k in keys}
        extra = {k: v for k, v in d.items() if k not in keys}
        return cls(**named, extra=extra, key_order=tuple(d))

    def get(self, key: str, default: Any = None) -> Any:
        """The value of ``key`` (a named field or an ``extra`` key), ``default`` if absent."""
        v = getattr(self, key) if key in self._named() else self.extra.get(key, MISSING)
        return default if v is MISSING else v

    def has(self, key: str) -> bool:
        """Whether the entry has ``key`` (``null`` counts as present)."""
        return self.get(key, MISSING) is not MISSING


@dataclasses.dataclass(frozen=True)
class DesignRecord(_Record):
    """One ``designs[]`` entry: a controller, what its certificate proves and what an
    independent check found.

    Attributes:
        name: unique design name.
        structure: ``state_feedback``, ``output_feedback``, ``fuzzy_state_feedback``,
            ``dynamic_output_feedback``, ``passive``, an adaptive law ...
        gain: (inputs, states) matrix of ``u = K x`` in SI units (rows of floats), or
            (inputs, len(measured)) for ``u = K y``; ``None`` for a law that is not linear.
        rule_gains: fuzzy rules ``[{gain, params | premise}]``, or ``None``.
        certified: what the certificate proves (canonical keys :data:`CERTIFIED_KEYS`).
        verified: the independent re-computation (canonical keys :data:`VERIFIED_KEYS`).
        measured, solver, gain_schedule, plant, controller: the optional documented keys
            (:data:`MISSING` when the design has none).
        extra: experiment-specific keys, written as given.
        key_order: order of the keys in ``to_json`` (the rest follow in field order).
    """

    name: Any
    structure: Any
    gain: Any
    rule_gains: Any
    certified: Any
    verified: Any
    measured: Any = MISSING
    solver: Any = MISSING
    gain_schedule: Any = MISSING
    plant: Any = MISSING
    controller: Any = MISSING
    extra: Mapping[str, Any] = dataclasses.field(default_factory=dict)
    key_order: tuple[str, ...] = ()


    @classmethod
    def of(cls, entry: Mapping[str, Any]) -> DesignRecord:
        """The record of a design entry an experiment assembled key by key (its order kept)."""
        return cls.from_json(entry)

    def certified_value(self, key: str) -> Any:
        """``certified[key]`` (a canonical key of :data:`CERTIFIED_KEYS`), ``None`` if absent."""
        cert = self.certified if isinstance(self.certified, dict) else {}
        return cert.get(key)

    def verified_value(self, key: str) -> Any:
        """``verified[key]`` (a canonical key of :data:`VERIFIED_KEYS`), ``None`` if absent."""
        ver = self.verified if isinstance(self.verified, dict) else {}
        return ver.get(key)

    @property
    def is_fault_design(self) -> bool:
        """An actuator-fault (reliable) design: by its name, structure or certificate keys."""
        return _is_fault_design(self.to_json())

    def problems(self, i: int, *, n_states: int | None, n_inputs: int | None,
                 ctx: ResultsContext) -> list[str]:
        """The schema's rules on ``designs[i]``: its keys, its law (gain, dynamic controller,
        fuzzy rules and schedule) and its certificate. Checked on :meth:`to_json`, the entry
        as written; ``n_states`` / ``n_inputs``: the plant's sizes (``None``: unknown)."""
        d = self.to_json()
        where = f"designs[{i}] ({d.get('name')})"
        problems = [f"{where}: missing '{k}'" for k in DESIGN_KEYS if k not in d]
        structure = str(d.get("structure", ""))
        if structure.startswith(DYNAMIC_PREFIX):
            _check_dynamic(d, where, problems)
        shape = _check_gain(d, where, structure, n_states, n_inputs, problems)
        rg = d.get("rule_gains")
        if rg is not None and not isinstance(rg, list):
            problems.append(f"{where}.rule_gains: must be null or a list, got "
                            f"{type(rg).__name__}")
        if _is_fuzzy(d):
            _check_rule_gains(rg, where, problems)
            _check_schedule(d.get("gain_schedule"), where, shape, problems)
        _check_certificate(d, where, structure, ctx, problems)
        return problems


def passive_design() -> DesignRecord:
    """The passive car as a design: no law, nothing certified or verified."""
    return DesignRecord(name="passive", structure="passive", gain=None, rule_gains=None,
                        certified={}, verified={}, solver=None)


def design_entries(entries) -> list[dict[str, Any]]:
    """``designs[]`` as written: each entry (a :class:`DesignRecord` or a dict assembled
    key by key) through its record's ``to_json``."""
    return [(e if isinstance(e, DesignRecord) else DesignRecord.of(e)).to_json()
            for e in entries]


@dataclasses.dataclass(frozen=True)
class ScenarioRecord(_Record):
    """One ``scenarios[]`` entry: a simulated case and each design's metrics in it.

    Attributes:
        name: scenario name.
        disturbance: ``{kind, ...}`` full enough to regenerate it (a bump: ``height`` [m],
            ``length`` [m], ``speed`` [m/s], ``start`` [s]).
        dt: integration step [s] > 0.
        horizon: simulated time [s] > 0.
        plant_params: the parameters actually simulated (SI).
        delay: ``{kind, seconds}`` (seconds a number or a list) [s].
        metrics: design name -> ``{metric: number | bool | null}`` (optional).
        u_max: force bound [N] or ``None`` (required when the plant has one).
        actuator_effectiveness: a number or ``None`` (required with actuator faults).
        extra: experiment-specific keys, written as given.
        key_order: order of the keys in ``to_json``.
    """

    name: Any
    disturbance: Any
    dt: Any
    horizon: Any
    plant_params: Any
    delay: Any
    metrics: Any = MISSING
    u_max: Any = MISSING
    actuator_effectiveness: Any = MISSING
    extra: Mapping[str, Any] = dataclasses.field(default_factory=dict)
    key_order: tuple[str, ...] = ()


    @property
    def is_delayed(self) -> bool:
        """Simulated with a non-zero (or non-fixed) delay."""
        return _delay_nonzero(self.get("delay"))

    def problems(self, i: int, *, ctx: ResultsContext) -> list[str]:
        """The schema's rules on ``scenarios[i]``: required keys, disturbance, step and
        horizon, delay, force bound, actuator effectiveness and metrics."""
        s = self.to_json()
        where = f"scenarios[{i}] ({s.get('name')})"
        problems = [f"{where}: missing '{k}'" for k in SCENARIO_KEYS if k not in s]
        _check_disturbance(s, where, problems)
        for k in ("dt", "horizon"):
            if k in s and not (_finite(s[k]) and s[k] > 0):
                problems.append(f"{where}.{k}: must be a positive number, got {s[k]!r}")
        if "plant_params" in s and (not isinstance(s["plant_params"], dict)
                                    or not s["plant_params"]):
            problems.append(f"{where}.plant_params: must be a non-empty dict")
        _check_delay(s, where, problems)
        _check_bounds(s, where, ctx, problems)
        _check_metrics(s.get("metrics"), where, ctx.outputs, problems)
        return problems


def _delay_nonzero(delay) -> bool:
    if not isinstance(delay, dict):
        return False
    vals = []
    for k, v in delay.items():
        if "seconds" in k:
            vals += v if isinstance(v, list) else [v]
    return any(_is_num(v) and v > 0 for v in vals) or delay.get("kind") not in (None, "fixed")


def _check_disturbance(s, where, problems):
    dist = s.get("disturbance")
    if "disturbance" in s:
        if not isinstance(dist, dict) or not isinstance(dist.get("kind"), str):
            problems.append(f"{where}.disturbance: must be a dict with a 'kind'")
        elif dist["kind"] == "bump":
            for k in ("height", "length", "speed", "start"):
                if not _finite(dist.get(k)):
                    problems.append(f"{where}.disturbance: bump must state '{k}' (number)")


def _check_delay(s, where, problems):
    delay = s.get("delay")
    if "delay" in s:
        if not isinstance(delay, dict):
            problems.append(f"{where}.delay: must be a dict with 'kind' and 'seconds'")
        else:
            kind = delay.get("kind")
            if not isinstance(kind, str) or not _DELAY_KIND.match(kind):
                problems.append(f"{where}.delay.kind: must be a short identifier such as "
                                f"'fixed', 'per_sample', 'state', got {kind!r}")
            sec = delay.get("seconds")
            if not (_finite(sec) or (isinstance(sec, list) and sec
                                     and all(_finite(v) for v in sec))):
                problems.append(f"{where}.delay.seconds: must be a number or a list of "
                                f"numbers (s), got {sec!r}")


def _check_bounds(s, where, ctx, problems):
    """``u_max`` [N] and ``actuator_effectiveness``: present when the experiment needs them."""
    if ctx.saturated and "u_max" not in s:
        problems.append(f"{where}: plant has a force bound, so the scenario must state "
                        f"'u_max' (null if unsaturated)")
    if "u_max" in s and s["u_max"] is not None and not (_finite(s["u_max"]) and s["u_max"] > 0):
        problems.append(f"{where}.u_max: must be a positive number or null")
    if ctx.faults and "actuator_effectiveness" not in s:
        problems.append(f"{where}: experiment has actuator faults, so the scenario must state "
                        f"'actuator_effectiveness'")
    ae = s.get("actuator_effectiveness")
    if ae is not None and not _finite(ae):
        problems.append(f"{where}.actuator_effectiveness: must be a number or null")


def _check_metrics(metrics, where, outputs, problems):
    """``metrics``: design -> {metric: number | bool | null}, named after a plant output."""
    if metrics is None:
        return
    if not isinstance(metrics, dict):
        problems.append(f"{where}.metrics: must be a dict design -> {{metric: value}}")
        return
    for dname, m in metrics.items():
        w = f"{where}.metrics[{dname}]"
        if not isinstance(m, dict):
            problems.append(f"{w}: must be a dict of metric -> number or null")
            continue
        for k, v in m.items():
            if v is not None and not _is_num(v) and not isinstance(v, bool):
                problems.append(f"{w}.{k}: must be a number or null, got {type(v).__name__}")
            elif _is_num(v) and not math.isfinite(v):
                problems.append(f"{w}.{k}: non-finite value (write null)")
        if outputs:
            named = [k for k in m if k.startswith(("rms_", "peak_"))]
            stems = [k.split("_", 1)[1] for k in named]  # e.g. body_acc, defl_ratio_max
            if named and not any(st == o or st.startswith(o + "_")
                                 for st in stems for o in outputs):
                problems.append(f"{w}: no metric named after a plant output {outputs}")


def scenario_entries(entries) -> list[dict[str, Any]]:
    """``scenarios[]`` as written: each entry (a :class:`ScenarioRecord` or a dict) through
    its record's ``to_json``."""
    return [(e if isinstance(e, ScenarioRecord) else ScenarioRecord.from_json(e)).to_json()
            for e in entries]
