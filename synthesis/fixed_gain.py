r"""Fixed-gain certificates: the analysis form of each seed's LMIs with the controller given.

A refined (tuned) gain ``K`` is no longer the solution of the synthesis LMI, so the synthesis
certificate says nothing about it. Each function here poses the *same* theorem with ``K``
fixed, solves it with :func:`jaxsusp.synthesis.lmi.solve` (every block re-assembled and its
largest eigenvalue recomputed in float64) and returns a :class:`FixedGainCertificate`: either
``certified=True`` with the verified :class:`~jaxsusp.synthesis.lmi.Certificate` and the
bounds it proves, or ``certified=False`` with a ``reason`` ("not certifiable at this level").
An unverified point is never returned as certified.

- :func:`hinf_fixed_gain` -- seed 002 (Corollary 3 / Corollary 2 / Theorem 1 with ``K``
  fixed) and seed 003's box design (common-Lyapunov H-inf over the 8 corner plants): the
  bounded-real lemma plus the same peak (energy-to-peak) LMIs at the same ``rho``.
- :func:`guaranteed_cost_fixed_gain` -- seed 004: LMI (13) (or the delay-free Eq. 27) with
  ``W = K Z``, the cost blocks of Theorem 2.
- :func:`delay_mixed_fixed_gain` -- seed 000: the analysis form of Theorem 1 that the CCL
  driver uses (:func:`jaxsusp.synthesis.delay_mixed.analyse`, reused, not rewritten).
- :func:`nonfragile_fixed_gain` / :func:`nonfragile_fixed_gain_for` -- seed 001: Theorem 2's
  blocks (:mod:`jaxsusp.synthesis.nonfragile`, the synthesis's own builder) with
  ``V_j = K_j C P``, for a static output-feedback gain under the Bernoulli two-interval delay
  (the P-form below; details in :func:`nonfragile_fixed_gain`).
- :func:`largest_certified_step` -- bisection on ``s`` in ``[0, 1]`` for ``K0 + s (K1 - K0)``.

Why the ``Q``-form stays linear. The synthesis LMIs are written in ``Q = P^-1`` and
``Y = K Q``. With ``K`` fixed, ``Y = K Q`` is *linear* in ``Q``, so substituting it gives an
LMI in ``(Q, g)`` -- the congruence ``diag(P, I, I)`` of the analysis LMI in ``P`` with
``A_cl = A + B K``, the same condition. Keeping the ``Q``-form means the synthesis point
``(Q, Y)`` of an LMI design is itself a feasible point of the fixed-gain problem at the
design's gamma, so the design's own gain is accepted at its own level (to solver tolerance).

**Seed 001: why the P-form stays linear.** Theorem 2/3's blocks are written in ``P``
(``= Q^-1`` in the paper's notation, the solver's scaled units) and ``V_j = K_j P``. With the
gain fixed, ``V_j = K_sf_j P`` with ``K_sf_j = K_sof_j C`` (``C`` the measurement matrix,
the gain in the solver's units ``K_sof Ty / Tu``, ``Ty = Tx[rows]``) is *linear* in ``P``,
so the same blocks are an LMI in ``(P, Pb1, Pb2, Zc1, Zc2, M1..M4, g)``. An output-feedback
design's point is feasible for it: its ``P = S PN S^T + R PR R^T`` satisfies
``K_sof C P = VR R^T`` (``C S = 0``, ``C R = I``), so the design's own gain is accepted at its
own gamma, with the same ``rho``, delay interval, ``beta``, gain-factor vertices
``f = 1 +- HE``, force bound ``u_max - du_max``, ``eps``, scaling and ``tau``. At that point
the blocks are affine in ``K``: it certifies a convex neighbourhood of the design's gain
without a solve. Here the level is certified by a feasibility solve at ``g <= gamma``, not by
minimising ``g`` as for H-inf (minimising ends in a Clarabel NumericalError on these LMIs).

**H-inf with peak constraints** (:func:`hinf_fixed_gain`; state scaling ``x = Tx x~`` as the
synthesis, ``g = gamma``, ``Q = gamma Q_paper``), for every vertex plant ``i``, rule gain
``j`` (one for a plain gain) and actuator-effectiveness corner ``M_a``::

    [[sym(Acl Q), Bw_i, Q C1cl^T], [*, -g I, E1_i^T], [*, *, -g I]] < 0,   Q > 0
    [[-g, sqrt(rho) C2cl_q Q], [*, -Q]] < 0              (peak output q, row over b_q)
    Acl = A_i + B_i M_a K_j,  C1cl = C1_i + D1_i M_a K_j,  C2cl_q = (C2q_i + D2q_i M_a K_j) / b_q

They prove, for the controller ``u = sum_j mu_j K_j x`` (any frozen memberships ``mu``; the
parallel-distributed blend of rule gains, a single gain when one is given) on every plant in
the convex hull of the vertices and every frozen ``M_a`` in the effectiveness box: stability,
``||T_z1w||_inf < gamma``, and ``|z2_q(t)| < b_q`` for inputs of energy ``||w||_2^2 <
rho / gamma^2`` (zero initial state); equivalently an energy-to-peak gain below
``gamma b_q / sqrt(rho)``. One common ``Q`` for all vertices (a fixed gain has no rule
``Q_j`` to schedule with). The effectiveness box is handled by its corners (exact: every LMI
is affine in ``M_a``), which is implied by the synthesis's Lemma-1 condition, so a reliable
design's gain is accepted at its own gamma too.
"""
from __future__ import annotations

import dataclasses
import itertools
import math
from collections.abc import Callable, Mapping, Sequence
from typing import Any

import cvxpy as cp
import numpy as np

from jaxsusp._checks import check_int, check_range

from . import analysis
from . import hinf as _hinf_mod
from .lmi import (PEAK_ACTIVE_TOL, Certificate, LMIProblem, Scaling, SynthesisError,
                  auto_state_scaling, eye, level_ratio, solve, sym, sym_bmat)

__all__ = [
    "FixedGainCertificate", "hinf_fixed_gain", "guaranteed_cost_fixed_gain",
    "delay_mixed_fixed_gain", "nonfragile_fixed_gain", "nonfragile_fixed_gain_for",
    "design_point", "largest_certified_step", "StepResult",
    "BaselineNotCertifiedError",
]


class BaselineNotCertifiedError(ValueError):
    """:func:`largest_certified_step` was given a start gain ``K0`` that ``certify`` rejects:
    there is no certified segment to extend."""


@dataclasses.dataclass(frozen=True)
class FixedGainCertificate:
    """Outcome of a fixed-gain certification.

    - ``certified``: ``True`` iff ``certificate`` is a verified point of the fixed-gain LMIs
      at level ``gamma`` (``bool(cert)`` is the same).
    - ``gamma``: the level: the one asked, or the smallest certified one with
      ``minimize=True`` (H-inf gamma, in the performance output's unit per unit of ``w``;
      for :func:`guaranteed_cost_fixed_gain` the guaranteed cost [cost units]); ``None``
      when nothing was certified in minimisation.
    - ``level_name``: ``"hinf_gamma"`` or ``"guaranteed_cost"``.
    - ``peak_margins``: ``{peak output: r_q}``, the
      :func:`~jaxsusp.synthesis.lmi.level_ratio` of that output's peak LMIs at the
      returned point (``< 1``; ``>= 1 - PEAK_ACTIVE_TOL``: tight); empty without peak rows.
    - ``bounds``: every number the certificate proves (``hinf_gamma``, ``rho``,
      ``disturbance_energy``, ``energy_to_peak_bound``, ``peak_bounds``, ``cost_bound``, ...).
    - ``certificate``: the verified :class:`~jaxsusp.synthesis.lmi.Certificate`
      (``None`` when not certified).
    - ``reason``: why it is not certifiable at this level (``""`` when certified).
    """

    certified: bool
    gamma: float | None
    level_name: str
    peak_margins: dict = dataclasses.field(default_factory=dict)
    bounds: dict = dataclasses.field(default_factory=dict)
    certificate: Certificate | None = dataclasses.field(default=None, repr=False)
    reason: str = ""

    def __bool__(self) -> bool:
        """``certified``: lets a certificate serve as the predicate of
        :func:`largest_certified_step`."""
        return bool(self.certified)


def _refused(level, level_name, reason) -> FixedGainCertificate:
    return FixedGainCertificate(certified=False, gamma=level, level_name=level_name,
                                reason=reason)


# --------------------------------------------------------------------------------------
# validation


def _positive(name: str, value, what: str) -> float:
    """``float(value)`` for a positive finite number, else ``ValueError`` naming ``name``."""
    if isinstance(value, (bool, np.bool_)):
        raise ValueError(f"{name} must be a positive number ({what}), not a bool ({value!r})")
    try:
        v = float(value)
    except (TypeError, ValueError):
        raise ValueError(f"{name} must be a positive number ({what}), got "
                         f"{type(value).__name__} {value!r}") from None
    if not (math.isfinite(v) and v > 0):
        raise ValueError(f"{name} must be positive and finite ({what}), got {name} = {value!r}")
    return v


def _gain(name: str, K, shape: tuple[int, int]) -> np.ndarray:
    """``K`` as a finite float64 ``shape`` array, else ``ValueError`` naming ``name``."""
    try:
        arr = np.asarray(K, dtype=np.float64)
    except (TypeError, ValueError):
        raise ValueError(f"{name} must be a numeric array of shape {shape}, got "
                         f"{type(K).__name__}") from None
    if arr.ndim == 1 and shape[0] == 1 and arr.shape[0] == shape[1]:
        arr = arr.reshape(shape)
    if arr.shape != shape:
        raise ValueError(f"{name} must have shape {shape} (inputs x states), got {arr.shape}")
    if not np.all(np.isfinite(arr)):
        raise ValueError(f"{name} has NaN or inf entries: {arr.tolist()}")
    return arr


def _level(name: str, value, minimize: bool, what: str) -> float | None:
    if value is None:
        if not minimize:
            raise ValueError(f"{name} is required unless minimize=True ({what})")
        return None
    return _positive(name, value, what)


# --------------------------------------------------------------------------------------
# seed 002 / seed 003: H-inf with peak constraints, K fixed


def _vertices(plants) -> tuple[list[dict], Any]:
    """Numpy matrices of each vertex plant and the first plant (for output names)."""
    if hasattr(plants, "A"):
        A = np.asarray(plants.A)
        if A.ndim == 2:
            return [_hinf_mod.plant_arrays(plants)], plants
        if A.ndim == 3:
            return [_hinf_mod.plant_arrays(plants[i]) for i in range(A.shape[0])], plants[0]
        raise ValueError(f"plants: a batch must have one axis, got A of shape {A.shape}")
    plants = list(plants)
    if not plants:
        raise ValueError("plants: need at least one vertex plant")
    return [_hinf_mod.plant_arrays(p) for p in plants], plants[0]


def _rule_gains(K, m: int, n: int) -> list[np.ndarray]:
    """One gain ``(m, n)`` or rule gains (a sequence of ``(m, n)``, or an ``(r, m, n)``
    array), each checked finite and of shape ``(m, n)``."""
    if isinstance(K, (list, tuple)) and K and np.ndim(K[0]) == 2:
        return [_gain(f"K[{j}]", Kj, (m, n)) for j, Kj in enumerate(K)]
    if np.ndim(K) == 3:
        return [_gain(f"K[{j}]", Kj, (m, n)) for j, Kj in enumerate(np.asarray(K))]
    return [_gain("K", K, (m, n))]


def _row(names, key, what) -> int:
    if isinstance(key, (int, np.integer)):
        return int(key)
    if key not in names:
        raise KeyError(f"{what} {key!r} not in outputs {names}")
    return names.index(key)


def _peak_rows(rules, names, first, perf, peak_outputs, peak_bounds):
    """Rows, names and bounds (SI) of the peak outputs, checked as the synthesis does."""
    if peak_outputs is None:
        # the synthesis's default (hinf.default_peak_outputs): every output whose bound is
        # finite at every vertex, in output order
        peak_outputs = [names[k] if names else k for k in range(len(rules[0]["bounds"]))
                        if all(math.isfinite(r["bounds"][k]) for r in rules)]
    rows = [_row(names, o, "peak output") for o in peak_outputs]
    if perf in rows:
        raise ValueError("perf_output must not also be a peak output")
    given = {_row(names, k, "peak_bounds key"): v for k, v in dict(peak_bounds or {}).items()}
    unknown = [k for k in given if k not in rows]
    if unknown:
        raise ValueError(f"peak_bounds rows {unknown} are not peak outputs")
    bounds = []
    for o, k in zip(peak_outputs, rows):
        b = float(given[k]) if k in given else float(min(r["bounds"][k] for r in rules))
        if not (math.isfinite(b) and b > 0):
            raise ValueError(f"peak_bounds: the bound of output {o!r} must be positive and "
                             f"finite, got {b}")
        bounds.append(b)
        if any(np.any(r["D_zw"][k] != 0) for r in rules):
            raise ValueError(f"peak output {o!r} depends on w directly (D_zw row not 0)")
    return rows, [names[k] if names else k for k in rows], np.asarray(bounds, float)


def _corners(effectiveness, m: int) -> list[np.ndarray]:
    if effectiveness is None:
        return [np.ones(m)]
    try:
        lo, hi = (np.broadcast_to(np.asarray(e, float), (m,)).copy() for e in effectiveness)
    except (TypeError, ValueError):
        raise ValueError(f"effectiveness must be (M_lo, M_hi), scalars or ({m},) arrays, got "
                         f"{effectiveness!r}") from None
    if not (np.all(np.isfinite(lo)) and np.all(np.isfinite(hi))) or np.any(lo < 0) \
            or np.any(lo > hi) or np.any(hi <= 0):
        raise ValueError(f"effectiveness must satisfy 0 <= M_lo <= M_hi, M_hi > 0, finite; "
                         f"got [{lo}, {hi}]")
    return [np.asarray(c) for c in itertools.product(*zip(lo, hi))]


def _hinf_cases(rules, Ks, corners, perf, rows, bounds, tx):
    """Scaled closed-loop matrices of every (vertex, rule gain, effectiveness corner)."""
    out = []
    for (i, r), (j, K), (c, Ma) in itertools.product(enumerate(rules), enumerate(Ks),
                                                     enumerate(corners)):
        MK = np.diag(Ma) @ K
        Acl = (r["A"] + r["B_u"] @ MK) * tx / tx[:, None]        # Tx^-1 Acl Tx
        Ccl = (r["C_z"] + r["D_zu"] @ MK) * tx                    # Ccl Tx
        tag = f"v{i}" + (f"K{j}" if len(Ks) > 1 else "") + (f"M{c}" if len(corners) > 1 else "")
        out.append(dict(tag=tag, A=Acl, Bw=r["B_w"] / tx[:, None], C1=Ccl[[perf]],
                        E1=r["D_zw"][[perf]], C2=Ccl[rows] / bounds[:, None],
                        Acl_phys=r["A"] + r["B_u"] @ MK))
    return out


def _hinf_problem(cases, n, rho, rel_margin):
    """``(LMIProblem, make_build)``: minimise ``g = gamma`` over ``(Q, g)``;
    ``make_build(c, gamma)`` is the builder with ``c`` for ``sqrt(rho)`` and, when
    ``gamma`` is given, ``g`` fixed to it (a point then only needs ``Q``)."""
    q = cases[0]["Bw"].shape[1]
    p1 = cases[0]["C1"].shape[0]
    V = {"Q": cp.Variable((n, n), symmetric=True, name="Q"), "g": cp.Variable(name="g")}

    def make_build(c, gamma=None):
        def build(v):
            Q = v["Q"]
            g = v["g"] if gamma is None else gamma
            blocks = {}
            for s in cases:
                blocks[f"hinf[{s['tag']}]"] = sym_bmat([
                    [sym(s["A"] @ Q), s["Bw"], Q @ s["C1"].T],
                    [None, -g * eye(q), s["E1"].T],
                    [None, None, -g * eye(p1)]])
                for k in range(s["C2"].shape[0]):
                    blocks[f"peak{k}[{s['tag']}]"] = sym_bmat(
                        [[-g * eye(1), c * (s["C2"][k:k + 1] @ Q)], [None, -Q]])
            blocks["Q>0"] = -Q
            return blocks
        return build

    problem = LMIProblem(variables=V, build=make_build(math.sqrt(rho)),
                         objective=lambda v: v["g"],
                         bounds=lambda p: {"hinf_gamma": float(p["g"])}, rel_margin=rel_margin)
    return problem, make_build


def _at_level(cert: Certificate, point: Mapping, build,
              note: str = "point of the minimum-level solve") -> Certificate:
    """The certificate of ``point`` under ``build`` (a level fixed above the solver's),
    re-verified strictly: the LMIs are monotone in the level, so a point verified at the
    minimum also holds at any higher level, and :meth:`Certificate.verify` checks it."""
    out = Certificate(solver=cert.solver, status=cert.status, iterations=cert.iterations,
                      seconds=cert.seconds, blocks={}, bounds={}, point=dict(point),
                      build=build, notes=(cert.notes + "; " if cert.notes else "")
                      + note + ", re-verified at the level asked")
    out.verify(tol=0.0)
    return out


def _hinf_setup(plants, K, perf_output, peak_outputs, peak_bounds, effectiveness, scaling):
    """Validated vertices, gains, peak rows and the scaled closed-loop cases of
    :func:`hinf_fixed_gain` (everything checked before any solve)."""
    rules, first = _vertices(plants)
    n, m = rules[0]["B_u"].shape
    for ri, r in enumerate(rules):
        if r["A"].shape != (n, n) or r["B_u"].shape != (n, m):
            raise ValueError(f"plants: vertex {ri} has other shapes than vertex 0")
    Ks = _rule_gains(K, m, n)
    names = tuple(getattr(first, "output_names", ()) or ())
    perf = _row(names, perf_output, "perf_output")
    rows, peak_names, bounds = _peak_rows(rules, names, first, perf, peak_outputs, peak_bounds)
    corners = _corners(effectiveness, m)
    if scaling is not None:
        tx = np.asarray(scaling.x, float).reshape(n)
    else:
        tx = auto_state_scaling(rules[0]["A"], rules[0]["B_w"])
    cases = _hinf_cases(rules, Ks, corners, perf, rows, bounds, tx)
    return dict(rules=rules, first=first, n=n, Ks=Ks, names=names, perf=perf,
                peak_names=peak_names, bounds=bounds, corners=corners, cases=cases)


def _hinf_result(S, cert, point, make_build, *, g, g_min, rho, minimize, effectiveness):
    """The certified :class:`FixedGainCertificate` of a verified point at level ``g``."""
    names, perf, peak_names, bounds = S["names"], S["perf"], S["peak_names"], S["bounds"]
    level_free = make_build(0.0, None if minimize else g)(point)
    margins = {o: max(level_ratio(M, level_free[b]) for b, M in cert.blocks.items()
                      if b.startswith(f"peak{k}["))
               for k, o in enumerate(peak_names)}
    out = {"hinf_gamma": g, "hinf_gamma_min": g_min, "rho": rho,
           "perf_output": names[perf] if names else perf,
           "peak_bounds": dict(zip(peak_names, bounds.tolist())),
           "energy_to_peak_bound": dict(zip(peak_names,
                                            (g * bounds / math.sqrt(rho)).tolist())),
           "disturbance_energy": rho / g ** 2,
           "disturbance_energy_unit": _hinf_mod.disturbance_energy_unit(S["first"]),
           "peak_active": {o: bool(r >= 1 - PEAK_ACTIVE_TOL) for o, r in margins.items()},
           "n_vertices": len(S["rules"]), "n_rule_gains": len(S["Ks"]),
           "effectiveness_corners": None if effectiveness is None
           else [c.tolist() for c in S["corners"]]}
    cert.bounds = dict(out)
    return FixedGainCertificate(certified=True, gamma=g, level_name="hinf_gamma",
                                peak_margins=margins, bounds=out, certificate=cert)


def hinf_fixed_gain(plants, K, *, gamma: float | None = None, minimize: bool = False,
                    rho: float = 1.0, perf_output="body_acc",
                    peak_outputs: Sequence | None = None, peak_bounds: Mapping | None = None,
                    effectiveness=None, scaling: Scaling | None = None,
                    rel_margin: float = 1e-6,
                    solver_options: Mapping | None = None) -> FixedGainCertificate:
    """H-inf certificate with peak constraints for a *given* state-feedback gain
    (seed 002 Corollary 3 / Corollary 2 / Theorem 1, seed 003's box design, with ``K``
    fixed; LMIs in the module docstring).

    **Arguments:**

    - `plants`: one :class:`~jaxsusp.plants.LinearPlant`, a sequence of vertex plants or a
      batch of shape ``(r,)`` (``n`` states, ``m`` inputs each): seed 002's rule plants,
      seed 003's 8 box corners. The certificate covers their convex hull.
    - `K`: ``(m, n)`` gain [SI, ``u = K x``], or rule gains (a sequence of ``(m, n)`` or an
      ``(r, m, n)`` array) for the blend ``u = sum_j mu_j K_j x``.
    - `gamma`: the H-inf level to certify (``> 0``); required unless `minimize`.
    - `minimize`: find the smallest certified gamma at this `rho` (with `gamma` given as
      well, ``certified`` also requires the minimum to be ``<= gamma``).
    - `rho`: the peak-constraint level of the synthesis (``> 0``, the design's
      ``certified["rho"]``): the peak bounds hold for ``||w||_2^2 < rho / gamma^2``.
    - `perf_output`: name or row of the H-inf output ``z1``.
    - `peak_outputs`: names / rows bounded in peak (default: every output with a finite
      plant bound, as :func:`jaxsusp.synthesis.hinf.default_peak_outputs`; ``[]``: none).
    - `peak_bounds`: ``{output: b_q}`` [SI] overriding ``plant.bounds``.
    - `effectiveness`: ``(M_lo, M_hi)`` actuator effectiveness box (seed 002 Theorem 1;
      ``None``: healthy actuators), certified at its corners.
    - `scaling`: state scaling (only ``scaling.x`` ``(n,)`` is used; default
      :func:`~jaxsusp.synthesis.lmi.auto_state_scaling` of the first open-loop vertex, as
      the synthesis); `rel_margin`, `solver_options`: as :func:`~jaxsusp.synthesis.lmi.solve`.

    **Returns:**

    A :class:`FixedGainCertificate` (``level_name="hinf_gamma"``); when certified,
    ``bounds`` holds ``hinf_gamma``, ``rho``, ``perf_output``, ``peak_bounds`` ``{q: b_q}``,
    ``energy_to_peak_bound`` ``{q: gamma b_q / sqrt(rho)}``, ``disturbance_energy``
    ``rho / gamma^2`` and ``peak_active``; ``peak_margins`` ``{q: r_q}``. Not certified
    (with the reason) when a closed loop is not Hurwitz or the LMIs have no verified point.

    **Raises:**

    ``ValueError`` naming the parameter: non-finite or wrongly shaped `K`, `gamma` or `rho`
    not positive and finite, bad `effectiveness` or peak bounds, `gamma` missing without
    `minimize`; ``KeyError`` for an unknown output name.
    """
    gamma = _level("gamma", gamma, minimize, "the H-inf level to certify")
    rho = _positive("rho", rho, "the peak-constraint level")
    S = _hinf_setup(plants, K, perf_output, peak_outputs, peak_bounds, effectiveness, scaling)
    cases, peak_names, n = S["cases"], S["peak_names"], S["n"]
    unstable = [s["tag"] for s in cases if not analysis.is_hurwitz(s["Acl_phys"])]
    if unstable:
        return _refused(gamma, "hinf_gamma",
                        f"closed loop not Hurwitz at {', '.join(unstable)}: no H-inf level is "
                        "certifiable for this gain")
    # Always minimise the level: at a fixed gamma the bare feasibility problem is thin near
    # the optimum and Clarabel reported it infeasible (seed 002 fuzzy and reliable gains at
    # gamma (1 + 1e-4)) although the minimum lay below; the minimiser is then re-verified at
    # the level asked (every block is monotone in g).
    problem, make_build = _hinf_problem(cases, n, rho, rel_margin)
    try:
        point, cert = solve(problem, **dict(solver_options or {}))
    except SynthesisError as e:
        lvl = "any level" if gamma is None else f"gamma = {gamma:.6g}"
        return _refused(gamma, "hinf_gamma", f"not certifiable at {lvl} (rho = {rho:g}, peak "
                        f"outputs {peak_names}): {e}")
    g_min = float(cert.bounds["hinf_gamma"])
    if gamma is not None and g_min > gamma:
        return _refused(gamma, "hinf_gamma", f"not certifiable at gamma = {gamma:.6g}: the "
                        f"smallest level these LMIs certify for this gain is {g_min:.6g}")
    if minimize:
        g = g_min
        cert.verify(tol=0.0)  # never hand back an unchecked point
    else:
        g = gamma
        point = {"Q": point["Q"]}
        cert = _at_level(cert, point, make_build(math.sqrt(rho), g))
    return _hinf_result(S, cert, point, make_build, g=g, g_min=g_min, rho=rho,
                        minimize=minimize, effectiveness=effectiveness)


# --------------------------------------------------------------------------------------
# seed 004: guaranteed cost, K fixed


def _cost_of(p) -> float:
    return float(np.asarray(p["alpha"]).reshape(()) + (np.trace(p["M"]) if "M" in p else 0.0))


def _with_cost_level(build, cost: float):
    """``build`` plus the 1x1 block ``alpha + tr(M) - cost < 0`` (the level asked)."""
    def at_level(v):
        blocks = dict(build(v))
        blocks["cost<=level"] = np.array([[_cost_of(v) - cost]])
        return blocks
    return at_level


def _gc_data(A, Ad, B, Aa, Adt, Bu, K, Q, R, phi0, tau, objective_scale) -> dict:
    """Validated data of :func:`guaranteed_cost_fixed_gain` (SI units) with ``Q^-1``,
    ``R^-1``, ``N = sqrt(tau) phi0`` and the objective multiplier ``c = 1 / J0``."""
    from . import guaranteed_cost as gc

    A = gc.check_matrix("A", A, np.shape(A)[:1] * 2)
    n = A.shape[0]
    B = gc.check_matrix("B", B, (n, np.asarray(B).reshape(n, -1).shape[1]))
    m = B.shape[1]
    Aa, Bu = gc.check_matrix("Aa", Aa, (n, n)), gc.check_matrix("Bu", Bu, (n, m))
    K = _gain("K", K, (m, n))
    delayed = Ad is not None or Adt is not None
    if delayed:
        Ad, Adt = gc.check_matrix("Ad", Ad, (n, n)), gc.check_matrix("Adt", Adt, (n, n))
        tau = _positive("tau", tau, "the state delay of the cost bound [s]")
    Qw, Rw = gc.check_weights(Q, R, n, m)
    phi0 = gc.check_matrix("phi0", gc.PHI0 if phi0 is None else np.asarray(phi0, float).reshape(-1),
                   (n,))
    J0 = 0.1 * float(phi0 @ Qw @ phi0)
    c = _positive("objective_scale", objective_scale, "objective multiplier") \
        if objective_scale is not None else (1.0 / J0 if J0 > 0 else 1.0)
    return {"A": A, "Ad": Ad, "B": B, "Aa": Aa, "Adt": Adt, "Bu": Bu, "K": K, "phi0": phi0,
            "Qi": np.linalg.inv(Qw), "Ri": np.linalg.inv(Rw), "tau": tau, "c": c,
            "delayed": delayed, "N": np.sqrt(tau if delayed else 0.0) * phi0[:, None]}


def guaranteed_cost_fixed_gain(A, Ad, B, Aa, Adt, Bu, K, *, Q, R, phi0=None,
                               tau: float = 0.08, cost: float | None = None,
                               minimize: bool = False, objective_scale: float | None = None,
                               rel_margin: float = 1e-7) -> FixedGainCertificate:
    """Guaranteed-cost certificate for a given gain ``u = K x`` (seed 004, Jin et al. 2015):
    Theorem 1's LMI (13) with Theorem 2's cost blocks and ``W = K Z`` (``Ad``, ``Adt``
    given: RGCSC, delay independent), or the delay-free Eq. 27 (``Ad = Adt = None``: RGCC).

    Minimises ``alpha + tr(M)`` over ``(Z, H, eps_1..3, alpha, M)`` with ``K`` fixed (an SDP:
    ``W = K Z`` is linear in ``Z``). What it proves: robust stability of ``x' = (A + Aa Ne)
    x + (Ad + Ad~ Ne) x(t - tau) + (B + Bu Ne) K x`` for every ``|Ne(t)| <= 1`` and every
    constant delay (RGCSC), and the cost bound ``J = int x'Q x + u'R u dt <= alpha + tr(M)``
    for the constant initial function ``phi0`` on ``[-tau, 0]``.

    **Arguments** (SI units, as :func:`jaxsusp.synthesis.guaranteed_cost.rgcsc`): ``A``,
    ``Ad``, ``Aa``, ``Adt`` ``(n, n)``; ``B``, ``Bu`` ``(n, m)``; ``K`` ``(m, n)`` [rad per
    rad, rad per rad/s]; ``Q`` ``(n, n)``, ``R`` ``(m, m)`` positive definite; ``phi0``
    ``(n,)`` (default :data:`~jaxsusp.synthesis.guaranteed_cost.PHI0`); ``tau > 0`` [s]
    (cost bound only); ``cost``: the level to certify [cost units, rad^2 s for unit
    weights], required unless ``minimize``; ``objective_scale`` as ``rgcsc``.

    **Returns:** a :class:`FixedGainCertificate` with ``level_name="guaranteed_cost"``,
    ``gamma`` the certified cost (the one asked, or the minimum with ``minimize``) and
    ``bounds`` ``guaranteed_cost``, ``guaranteed_cost_min``, ``alpha``, ``trace_M``,
    ``cost_bound`` (the exact bound of the returned ``Z, H``), ``tau``. No peak margins
    (these LMIs have none).

    **Raises:** ``ValueError`` naming the parameter for non-finite / wrongly shaped inputs,
    a ``cost`` or ``tau`` that is not positive and finite, weights not positive definite.
    """
    from . import guaranteed_cost as gc

    cost = _level("cost", cost, minimize, "the guaranteed cost to certify")
    d = _gc_data(A, Ad, B, Aa, Adt, Bu, K, Q, R, phi0, tau, objective_scale)
    A, Ad, B, Aa, Adt, Bu, K, phi0, tau, c = (d[k] for k in (
        "A", "Ad", "B", "Aa", "Adt", "Bu", "K", "phi0", "tau", "c"))
    n, delayed = A.shape[0], d["delayed"]
    V = {"Z": cp.Variable((n, n), symmetric=True), "e1": cp.Variable(), "e3": cp.Variable(),
         "alpha": cp.Variable()}
    if delayed:
        V.update(H=cp.Variable((n, n), symmetric=True), e2=cp.Variable(),
                 M=cp.Variable((1, 1), symmetric=True))
    build = (gc.lmi13_builder if delayed else gc.lmi27_builder)(d, d["Qi"], d["Ri"], K=K)
    objective = (lambda v: c * (v["alpha"] + cp.trace(v["M"]))) if delayed else \
        (lambda v: c * v["alpha"])
    problem = LMIProblem(variables=V, build=build, objective=objective,
                         bounds=lambda p: {"guaranteed_cost": _cost_of(p)},
                         rel_margin=rel_margin)
    if any(not analysis.is_hurwitz(Acl) for _, Acl, _ in
           gc.closed_loop_corners(A, Ad, B, Aa, Adt, Bu, K)):
        # necessary: the corner loops at tau = 0 must be Hurwitz (no delay)
        return _refused(cost, "guaranteed_cost", "a closed loop (A + Aa Ne) + (B + Bu Ne) K "
                        "+ Ad at Ne in {-1, 0, 1} is not Hurwitz (tau = 0): no cost is "
                        "certifiable for this gain")
    try:
        point, cert = solve(problem)
    except SynthesisError as e:
        return _refused(cost, "guaranteed_cost", f"not certifiable: no verified point of "
                        f"{'LMI (13)' if delayed else 'Eq. 27'} for this gain ({e})")
    j_min = float(cert.bounds["guaranteed_cost"])
    if cost is not None and j_min >= cost:
        return _refused(cost, "guaranteed_cost", f"not certifiable at cost = {cost:.6g}: the "
                        f"smallest guaranteed cost these LMIs certify for this gain is "
                        f"{j_min:.6g}")
    if minimize:
        level = j_min
        cert.verify(tol=0.0)
    else:
        level = cost
        cert = _at_level(cert, point, _with_cost_level(build, cost))
    out = {"guaranteed_cost": level, "guaranteed_cost_min": j_min,
           "alpha": float(point["alpha"]),
           "trace_M": float(np.trace(point["M"])) if delayed else 0.0,
           "cost_bound": gc.cost_bound(point["Z"], point.get("H"), phi0,
                                       tau if delayed else 0.0),
           "tau": tau if delayed else 0.0, "delay_independent": bool(delayed),
           "uncertainty": "|Ne(t)| <= 1 on A, Ad, B (norm bounded)" if delayed
           else "|Ne(t)| <= 1 on A, B (norm bounded); delay ignored"}
    cert.bounds = dict(out)
    return FixedGainCertificate(certified=True, gamma=level, level_name="guaranteed_cost",
                                bounds=out, certificate=cert)


# --------------------------------------------------------------------------------------
# seed 000: delay-dependent mixed H2/H-inf, K fixed (the CCL driver's analysis LMI)


def delay_mixed_fixed_gain(K, *, gamma: float | None = None, minimize: bool = False,
                           tau_bar: float | None = None, params: Mapping | None = None,
                           spread: float = 0.1, data=None) -> FixedGainCertificate:
    """Seed 000 (Liu, Pang & Yao 2020, Theorem 1) certificate for a given half-car gain:
    :func:`jaxsusp.synthesis.delay_mixed.analyse`, the analysis form with ``K`` fixed that
    the CCL driver certifies every iterate with (reused as it is).

    What it proves: for every constant input delay ``tau`` in ``[0, tau_bar]`` and every
    sprung mass with ``1/ms`` in ``(1 +- spread)/ms0``: stability, ``||T_z1w||_inf < gamma``
    and ``sup_t |z2_j(t)| < gamma2 ||w||_2`` for the six normalised peak rows (deflection,
    tyre load, force, front and rear), so every hard bound ``|z2_j| < 1`` holds for road
    inputs of energy ``||w||_2^2 < 1 / gamma2^2`` [m^2/s] (``disturbance_energy``).

    **Arguments:**

    - `K`: ``(2, 8)`` gain [N per state unit, SI; ``u = K x`` of ``jaxsusp.plants.half_car``].
    - `gamma`: H-inf level to certify [m/s^2 and rad/s^2 per m/s]; with it the smallest
      certified ``gamma2`` is found. Required unless `minimize`.
    - `minimize`: first the smallest certified gamma (no peak rows), then ``gamma2`` at
      ``gamma_min (1 + 1e-3)`` (the peak rows need a little room above the minimum; capped
      at `gamma` when given); the returned level is that one (``bounds["hinf_gamma_min"]``:
      the minimum). With `gamma` too, not certified when the minimum is ``>= gamma``.
    - `tau_bar`: delay bound [s] (default the paper's 0.02 s); `params`, `spread`, `data`: as
      :func:`jaxsusp.synthesis.delay_mixed.problem_data` (``data`` overrides both).

    **Returns:** a :class:`FixedGainCertificate` (``level_name="hinf_gamma"``); ``bounds``:
    ``hinf_gamma``, ``gamma2``, ``tau_bar``, ``disturbance_energy`` (+ unit),
    ``peak_active``; ``peak_margins`` per row of
    :data:`jaxsusp.synthesis.delay_mixed.Z2_NAMES`.

    **Raises:** ``ValueError`` naming the parameter: `K` not finite or not ``(2, 8)``,
    `gamma` or `tau_bar` not positive and finite.
    """
    from . import delay_mixed as dm

    gamma = _level("gamma", gamma, minimize, "the H-inf level to certify")
    tau_bar = _positive("tau_bar", dm.PAPER["tau_bar"] if tau_bar is None else tau_bar,
                        "the input-delay bound [s]")
    K = _gain("K", K, (2, 8))
    d = data if data is not None else dm.problem_data(params, spread=spread)
    Ks = d.gain_to_scaled(K)
    g_min = None
    if minimize:
        try:
            b, _ = dm.analyse(d, Ks, tau_bar=tau_bar, gamma=None)
        except SynthesisError as e:
            return _refused(gamma, "hinf_gamma", f"not certifiable at any level (tau_bar = "
                            f"{tau_bar:g} s): {e}")
        g_min = float(b["hinf_gamma"])
        level = g_min * (1 + 1e-3) if gamma is None else min(g_min * (1 + 1e-3), gamma)
        if gamma is not None and g_min >= gamma:
            return _refused(gamma, "hinf_gamma", f"not certifiable at gamma = {gamma:.6g}: "
                            f"the smallest certified level is {g_min:.6g}")
    else:
        level = gamma
    try:
        b, cert = dm.analyse(d, Ks, tau_bar=tau_bar, gamma=level)
    except SynthesisError as e:
        return _refused(gamma if gamma is not None else level, "hinf_gamma",
                        f"not certifiable at gamma = {level:.6g} (tau_bar = {tau_bar:g} s): {e}")
    cert.verify(tol=0.0)
    rep = dm.peak_report(cert)
    out = {"hinf_gamma": float(level), "hinf_gamma_min": g_min, "gamma2": float(b["gamma2"]),
           "tau_bar": tau_bar, "ms_range": [d.masses[0], d.masses[2]],
           "disturbance_energy": rep["disturbance_energy"],
           "disturbance_energy_unit": rep["disturbance_energy_unit"],
           "peak_active": rep["peak_active"]}
    return FixedGainCertificate(certified=True, gamma=float(level), level_name="hinf_gamma",
                                peak_margins=dict(rep["peak_margin"]), bounds=out,
                                certificate=cert)


# --------------------------------------------------------------------------------------
# seed 001: non-fragile IT-2 fuzzy output feedback under the Bernoulli two-interval delay


def _nf_rules(rules) -> list[dict]:
    """The rule plants of :func:`jaxsusp.synthesis.nonfragile.vertex_plants` as float64
    arrays, shapes checked against the first."""
    rules = list(rules) if rules is not None else []
    if not rules:
        raise ValueError("rules: need at least one vertex plant (nonfragile.vertex_plants)")
    keys = ("A", "B", "Bw", "C1", "D1", "C2")
    out = []
    for i, r in enumerate(rules):
        missing = [k for k in keys + ("u_max",) if k not in r]
        if missing:
            raise ValueError(f"rules[{i}] lacks {missing} (nonfragile.vertex_plants dicts)")
        d = {k: np.asarray(r[k], float) for k in keys}
        d["u_max"] = float(r["u_max"])
        if i and any(d[k].shape != out[0][k].shape for k in keys):
            raise ValueError(f"rules[{i}] has other shapes than rules[0]")
        if not all(np.all(np.isfinite(d[k])) for k in keys):
            raise ValueError(f"rules[{i}] has NaN or inf entries")
        out.append(d)
    return out


def _nf_rows(rows, n: int) -> tuple[int, ...]:
    try:
        rows = tuple(int(k) for k in rows)
    except (TypeError, ValueError):
        raise ValueError(f"rows must be a sequence of state indices, got {rows!r}") from None
    if not rows or len(set(rows)) != len(rows) or min(rows) < 0 or max(rows) >= n:
        raise ValueError(f"rows must be distinct state indices in [0, {n}), got {list(rows)}")
    return rows


def _nf_scaling(scaling, n: int):
    if scaling is None:
        return None
    try:
        tx, tu = scaling
        tx = np.asarray(tx, float).reshape(-1)
        tu = float(tu)
    except (TypeError, ValueError):
        raise ValueError(f"scaling must be (Tx (n,), Tu) or None, got {scaling!r}") from None
    if tx.shape != (n,) or not (np.all(np.isfinite(tx)) and np.all(tx > 0)) \
            or not (math.isfinite(tu) and tu > 0):
        raise ValueError(f"scaling must be (Tx ({n},) > 0, Tu > 0), got Tx {tx.tolist()}, "
                         f"Tu {tu!r}")
    return tx, tu


def _nf_screen(rules, Ks, C, factors, delay, gamma) -> tuple[str, float]:
    """Necessary conditions of the theorem, cheap: every loop ``x' = A_i x + f B_i K_j C
    x(t - phi_l)`` (vertex ``i``, rule gain ``j``, gain factor ``f``) stable and its H-inf
    norm ``w -> z1`` below ``gamma``.

    Why they are necessary: with ``beta(t)`` replaced by its mean the terms in ``delta^2``
    drop out of Theorem 1's bound (they are positive semidefinite), so the same functional
    proves the deterministic loop ``u = f K (beta x(t - phi1) + (1 - beta) x(t - phi2))``
    stable with an L2 gain below gamma; ``phi1 = phi2 = phi_l`` is admissible. Returns
    ``(reason, norm)``: ``reason`` ``""`` when they hold, ``norm`` the largest of those H-inf
    norms (a lower bound of every level the LMIs can certify; a frequency sweep, so itself
    a lower bound of the exact norm)."""
    phi = float(delay.phi_l)
    worst = 0.0
    for (i, r), (j, K), f in itertools.product(enumerate(rules), enumerate(Ks), factors):
        Kf = f * K @ C
        tag = f"vertex {i}" + (f", rule gain {j}" if len(Ks) > 1 else "") + f", f = {f:g}"
        if not analysis.delay_stable(r["A"], r["B"] @ Kf, phi):
            return (f"the loop at the constant delay phi_l = {phi:g} s is not stable ({tag}): "
                    "no level is certifiable for this gain"), math.inf
        nrm = float(analysis.delayed_hinf_norm(r["A"], r["B"], Kf, r["Bw"], r["C1"], r["D1"],
                                               tau=phi))
        worst = max(worst, nrm)
        if gamma is not None and nrm >= gamma:
            return (f"not certifiable at gamma = {gamma:.6g}: the H-inf norm of the loop at "
                    f"the constant delay phi_l = {phi:g} s is {nrm:.6g} ({tag})"), worst
    return "", worst


def _nf_point(point, variables) -> dict:
    """A candidate point: every variable but ``g`` as float64 of its shape."""
    if not isinstance(point, Mapping):
        raise ValueError(f"point must be a mapping name -> array, got {type(point).__name__}")
    out = {}
    for k, var in variables.items():
        if k == "g":
            continue
        if k not in point:
            raise ValueError(f"point lacks {k!r} (needs {sorted(set(variables) - {'g'})})")
        try:
            arr = np.asarray(point[k], dtype=np.float64).reshape(var.shape)
        except (TypeError, ValueError):
            raise ValueError(f"point[{k!r}] must be a numeric array of shape {var.shape}") \
                from None
        if not np.all(np.isfinite(arr)):
            raise ValueError(f"point[{k!r}] has NaN or inf entries")
        out[k] = arr
    return out


def _nf_at_point(build, point, level) -> Certificate | None:
    """The certificate of the candidate ``point`` at ``g = level``, verified strictly, or
    ``None`` when a block fails there."""
    cert = Certificate(solver="none", status="candidate point", iterations=0, seconds=0.0,
                       blocks={}, bounds={}, point={**point, "g": np.asarray(level, float)},
                       build=build, notes="given point (the design's), verified at the "
                       "level asked; no solve")
    try:
        cert.verify(tol=0.0)
    except SynthesisError:
        return None
    return cert


def _nf_feasible(variables, build, level, rel_margin, opts):
    """``(point, cert)`` of the feasibility problem at ``g <= level`` (``None``: ``g`` free)."""
    from . import nonfragile as nf

    problem = LMIProblem(variables=variables, build=build, objective=None,
                         constraints=None if level is None else (lambda v: [v["g"] <= level]),
                         rel_margin=rel_margin, bounds=lambda p: {"hinf_gamma": float(p["g"])})
    return nf.solve_lmi(problem, opts)


def _nf_refused(gamma, reason: str, by: str, screen_norm) -> FixedGainCertificate:
    """Not certified, with ``bounds`` ``refused_by`` (``"screen"``: a necessary condition
    fails, so no point exists at this level; ``"point"``: the candidate point fails and no solve
    was asked; ``"solve"``: no verified point found) and ``screen_norm``."""
    return FixedGainCertificate(certified=False, gamma=gamma, level_name="hinf_gamma",
                                bounds={"refused_by": by, "screen_norm": screen_norm},
                                reason=reason)


def nonfragile_fixed_gain(rules, K, *, delay, gamma: float | None = None,
                          minimize: bool = False, he: float = 0.0, rho: float = 1.0,
                          du_max: float = 50.0, rows: Sequence[int] = (0, 1, 3),
                          scaling=None, tau: float | None = None, eps: float = 1.0,
                          point: Mapping | None = None, solve_lmi: bool = True,
                          screen: bool = True, min_rtol: float = 1e-2, max_solves: int = 12,
                          rel_margin: float = 1e-6,
                          solver_options: Mapping | None = None) -> FixedGainCertificate:
    r"""Seed 001 (Theorems 2 / 3 of :mod:`jaxsusp.synthesis.nonfragile`) certificate for a
    *given* output-feedback gain ``u = f sum_j k_j K_j y(t - phi)``, ``y = x[rows]``.

    Theorem 2's blocks with ``V_j := K_j C P`` (the gain in the solver's scaled units), an
    LMI in ``(P, Pb1, Pb2, Zc1, Zc2, M1..M4, g)`` (module docstring, "Seed 001: why the P-form
    stays linear"), imposed for every vertex plant ``i`` and rule gain ``j`` (``r x 1``
    pairs for one common gain), the four delay corners and both gain factors ``f``.

    What it proves, as the synthesis (module docstring of
    :mod:`jaxsusp.synthesis.nonfragile`): for every plant in the vertices' convex hull, any
    convex controller grades, every ``|F(t)| <= 1`` (``f in [1 - he, 1 + he]``) and delays
    ``phi1(t) in [0, phi_l]``, ``phi2(t) in [phi_l, phi_u]`` taken with probability
    ``beta`` / ``1 - beta``: mean-square stability, ``E ||z1||_2^2 < gamma^2 ||w||_2^2``
    (body acceleration per road velocity) and, in expectation, ``|defl| / z_max``,
    ``|tyre load| / static load < 1`` and ``|u| < u_max - du_max`` for road-velocity
    energies ``||w||_2^2 < tau rho / gamma`` [m^2/s] (zero initial history).

    **How.** (1) `screen`: cheap necessary conditions (with ``beta(t)`` replaced by its
    mean the ``delta^2`` terms of Theorem 1's bound drop out, so the theorem also proves the
    deterministic loop at the constant delays ``phi1 = phi2 = phi_l`` stable, with an H-inf
    norm below gamma, for every vertex, rule gain and ``f``); a gain failing them is refused
    without a solve. (2) `point`: a candidate
    point (the design's), verified at ``g = gamma``; the blocks are affine in ``K`` there,
    so it certifies every gain in a convex neighbourhood of the design's, at no solve.
    (3) `solve_lmi`: the feasibility problem at ``g <= gamma``, its point re-verified at
    ``g = gamma`` (every block is monotone in ``g``). Not a minimisation: as for the
    synthesis (its ``gamma_bound``), minimising ``g`` ends in a Clarabel NumericalError (a
    degenerate optimal face: on a two-state test problem ``Pb2 > 0`` was active there),
    while the feasibility problem has an interior. `minimize` therefore bisects ``g``
    geometrically over feasibility solves between the screen's H-inf norm and the first
    feasible level, until the bracket is within `min_rtol` or `max_solves` solves were spent.

    **Arguments:**

    - `rules`: vertex plants, dicts of :func:`~jaxsusp.synthesis.nonfragile.vertex_plants`
      (``A`` ``(n, n)``, ``B`` ``(n, m)`` [1/kg], ``Bw`` ``(n, q)``, ``C1`` ``(1, n)``,
      ``D1`` ``(1, m)``, ``C2`` ``(k, n)``, ``u_max`` [N]; SI).
    - `K`: ``(m, p)`` gain [SI: N per measured unit, N/m and N s/m for ``y = [x1, x2, x4]``],
      one common gain, or rule gains (a sequence of ``(m, p)`` or an ``(r_c, m, p)`` array)
      for the blend ``sum_j k_j K_j``; ``p = len(rows)``. ``rows = range(n)`` gives a
      state-feedback gain ``(m, n)``.
    - `delay`: the :class:`~jaxsusp.synthesis.nonfragile.DelaySpec` (``beta``, ``phi_l``,
      ``phi_u`` [s]).
    - `gamma`: the H-inf level to certify [(m/s^2) / (m/s)], ``> 0``; required unless
      `minimize` (with `gamma` too: the bisection starts below it).
    - `he`: gain-perturbation size ``|H E|`` in ``[0, 1)``; `rho` ``> 0``: the energy level
      of (27)-(28); `du_max` [N] in ``[0, u_max)``: the force margin; `eps` ``> 0``: the
      scalar of ``-P Z P <= eps^2 Z^-1 - 2 eps P``; `scaling`: ``(Tx (n,), Tu)`` (states
      ``x = Tx x~``, force ``u = Tu u~`` [N]; default
      :func:`~jaxsusp.synthesis.nonfragile.default_scaling`); `tau` [s]: the time scale of
      the solve (``None``: 1 s).
    - `point`: ``{P, Pb1, Pb2, Zc1, Zc2 (n, n), M1..M4 (5n + q, n)}`` in the solver's scaled
      units (``g`` is set to the level), or ``None``.
    - `solve_lmi`: ``False``: only the candidate `point` (no solve; refused when it fails).
    - `min_rtol` ``> 0``, `max_solves` ``>= 1``: the bisection of `minimize`;
      `rel_margin`, `solver_options`: as :func:`~jaxsusp.synthesis.lmi.solve`, through
      :func:`~jaxsusp.synthesis.nonfragile.solve_lmi` (CVXOPT, Clarabel as the fallback).

    **Returns:** a :class:`FixedGainCertificate` (``level_name="hinf_gamma"``); when
    certified, ``bounds`` holds ``hinf_gamma``, ``hinf_gamma_min`` (the smallest level a
    verified point of this call reached, ``None`` for the candidate point),
    ``hinf_gamma_lower`` (`minimize`: the bracket's lower end, the screen's norm or a level
    with no point found; not certified), ``screen_norm``, ``rho``, ``disturbance_energy`` =
    ``road_energy`` ``tau rho / gamma`` [m^2/s], ``beta``, ``phi_l``, ``phi_u``,
    ``tau_bar``, ``gain_factor``, ``u_max``, ``du_max``, ``peak_active``, ``n_blocks``,
    ``n_vertices``, ``n_rule_gains``, ``method`` (``"point"`` or ``"solve"``), ``solves``;
    ``peak_margins`` ``{defl, tyre_load, force: r}``
    (:func:`~jaxsusp.synthesis.lmi.level_ratio`). When not certified, ``reason`` says why
    and ``bounds`` holds ``refused_by`` (``"screen"``: a necessary condition fails, so no
    point exists at this level; ``"point"``: the candidate fails and `solve_lmi` is off;
    ``"solve"``: the solver found no verified point) and ``screen_norm``.

    **Raises:** ``ValueError`` naming the parameter, before any solve: `K` not finite or
    not ``(m, p)``, `gamma`, `rho`, `eps`, `tau`, `min_rtol` not positive and finite,
    `gamma` missing without `minimize`, `he` outside ``[0, 1)``, `du_max` outside
    ``[0, u_max)``, bad `rows`, `delay`, `scaling`, `point` or `max_solves`.
    """
    from . import nonfragile as nf

    gamma = _level("gamma", gamma, minimize, "the H-inf level to certify, (m/s^2)/(m/s)")
    rules = _nf_rules(rules)
    n, m = rules[0]["B"].shape
    rows = _nf_rows(rows, n)
    Ks = _rule_gains(K, m, len(rows))
    if not isinstance(delay, nf.DelaySpec):
        raise ValueError(f"delay must be a nonfragile.DelaySpec, got {type(delay).__name__}")
    check_range("he", he, lo=0.0, hi=1.0, lo_open=False, hi_open=True, unit="-",
                why="the gain-perturbation size |H E|")
    rho = _positive("rho", rho, "the energy level of the peak constraints")
    check_range("du_max", du_max, lo=0.0, hi=rules[0]["u_max"], lo_open=False, hi_open=True,
                unit="N", why="the force margin, below u_max")
    he, du_max = float(he), float(du_max)
    eps = _positive("eps", eps, "the scalar of the Z-bound")
    tau = None if tau is None else _positive("tau", tau, "the time scale of the solve [s]")
    rel_margin = _positive("rel_margin", rel_margin, "the strictness margin of every block")
    min_rtol = _positive("min_rtol", min_rtol, "the relative bracket of minimize")
    max_solves = check_int("max_solves", max_solves, 1)
    scaling = _nf_scaling(scaling, n)
    C = nf.measurement_matrix(n, rows)
    st = nf._setup(rules, delay=delay, he=he, rho=rho, du_max=du_max, structure="state",
                   rows=rows, scaling=scaling, fuzzy=len(Ks) > 1, tau=tau, eps=eps)
    ty = st["Tx"][list(rows)]
    variables, build = nf._fixed_gain_form(st, [(Kj * ty / st["Tu"]) @ C for Kj in Ks])
    point = None if point is None else _nf_point(point, variables)
    factors = st["factors"]
    why, screen_norm = _nf_screen(rules, Ks, C, factors, delay, gamma) if screen \
        else ("", 0.0)
    if why:
        return _nf_refused(gamma, why, "screen", screen_norm)
    opts = dict(solver_options or {})
    cert, g_min, g_lower, solves, method = None, None, None, 0, "point"
    if point is not None and gamma is not None:
        cert = _nf_at_point(build, point, gamma)
    if cert is not None and (not minimize or not solve_lmi):
        level = gamma
    elif not solve_lmi:
        return _nf_refused(gamma, "not certified: the given point does not verify for this "
                           "gain" + ("" if gamma is None else f" at gamma = {gamma:.6g}")
                           + " and no solve was asked (solve_lmi=False)", "point",
                           screen_norm)
    else:
        method = "solve"
        try:
            solves += 1
            pt, cert_s = _nf_feasible(variables, build, gamma, rel_margin, opts)
        except SynthesisError as e:
            if cert is None:
                lvl = "any level" if gamma is None else f"gamma = {gamma:.6g}"
                return _nf_refused(gamma, f"not certifiable at {lvl} (Theorem 2 with the "
                                   f"gain fixed, rho = {rho:g}, he = {he:g}): {e}", "solve",
                                   screen_norm)
            pt = None  # minimize from the candidate point's level
        if pt is not None:
            cert, g_min = cert_s, float(pt["g"])
        else:
            g_min, method = gamma, "point"
        if minimize:
            lo = screen_norm if screen_norm > 0 else 0.0
            while solves < max_solves and g_min > lo * (1 + min_rtol):
                mid = math.sqrt(lo * g_min) if lo > 0 else 0.5 * g_min
                try:
                    solves += 1
                    pt, cert_s = _nf_feasible(variables, build, mid, rel_margin, opts)
                except SynthesisError:
                    lo = mid
                    continue
                cert, g_min, method = cert_s, float(pt["g"]), "solve"
            g_lower = lo
            level = g_min
            if method == "solve":
                cert.verify(tol=0.0)  # never hand back an unchecked point
        else:
            level = gamma
            cert = _at_level(cert, {**cert.point, "g": np.asarray(gamma, float)}, build,
                             note="point of the feasibility solve at g <= gamma")
    margins = nf._peak_margins(cert.blocks)
    tau_s = st["tau"]
    out = {"hinf_gamma": level, "hinf_gamma_min": g_min, "hinf_gamma_lower": g_lower,
           "screen_norm": screen_norm if screen else None, "rho": rho,
           "road_energy": tau_s * rho / level, "disturbance_energy": tau_s * rho / level,
           "disturbance_energy_unit": "m^2/s", "beta": float(delay.beta),
           "phi_l": float(delay.phi_l), "phi_u": float(delay.phi_u),
           "tau_bar": float(delay.phi_u), "gain_factor": [factors[0], factors[-1]],
           "u_max": st["u_max"], "du_max": du_max,
           "peak_active": {k: bool(r >= 1 - PEAK_ACTIVE_TOL) for k, r in margins.items()},
           "n_blocks": len(cert.blocks), "n_vertices": len(rules), "n_rule_gains": len(Ks),
           "method": method, "solves": solves}
    cert.bounds = dict(out)
    return FixedGainCertificate(certified=True, gamma=level, level_name="hinf_gamma",
                                peak_margins=margins, bounds=out, certificate=cert)


def design_point(design) -> dict:
    """A seed-001 design's verified point in :func:`nonfragile_fixed_gain`'s variables
    (the solver's scaled units): ``P`` ``(n, n)`` (``S PN S^T + R PR R^T`` for Theorem 3),
    ``Pb1, Pb2, Zc1, Zc2`` ``(n, n)``, ``M1..M4`` ``(5n + q, n)``, ``g``. Raises
    ``ValueError`` for a design without a Theorem 2 / 3 point."""
    from . import nonfragile as nf

    pt = getattr(getattr(design, "certificate", None), "point", None) or {}
    if "P" in pt:
        P = np.asarray(pt["P"], float)
    elif "PN" in pt and "PR" in pt:
        s = design.info["settings"]
        n = pt["PN"].shape[0] + pt["PR"].shape[0]
        C = nf.measurement_matrix(n, s["rows"])
        Sn, R = nf._null_and_R(C, np.asarray(s["L"], float))
        P = Sn @ pt["PN"] @ Sn.T + R @ pt["PR"] @ R.T
    else:
        raise ValueError("design has no Theorem 2 / 3 point (P, or PN and PR)")
    out = {k: np.asarray(pt[k], float) for k in ("g", "Pb1", "Pb2", "Zc1", "Zc2",
                                                 "M1", "M2", "M3", "M4")}
    out["P"] = 0.5 * (P + P.T)
    return out


def nonfragile_fixed_gain_for(design, K, *, gamma: float | None = None,
                              minimize: bool = False, rules=None, use_point: bool = True,
                              solve_lmi: bool = True, screen: bool = True,
                              min_rtol: float = 1e-2, max_solves: int = 12,
                              rel_margin: float = 1e-6,
                              solver_options: Mapping | None = None) -> FixedGainCertificate:
    """:func:`nonfragile_fixed_gain` posed at a seed-001 design's own guarantee: every LMI
    setting (``eps``, ``beta``, ``phi_l``, ``phi_u``, ``he``, ``rho``, ``du_max``, ``rows``,
    ``scaling_x``, ``scaling_u``, ``tau``) from ``design.info["settings"]``; the level
    `gamma` default the design's ``certified["hinf_gamma"]`` (pass
    ``refinement_case.certify_level(...)`` for the solver tolerance); `rules` default
    :func:`~jaxsusp.synthesis.nonfragile.vertex_plants` over the settings' ``ms_range`` /
    ``mu_range`` [kg] when stored, else the default ranges; `use_point`: the design's
    verified point (:func:`design_point`) as the candidate, tried before any solve (the
    design's own gain is accepted there at its own level).

    `K`: ``(m, p)`` [SI] for an output-feedback design (``p = len(rows)``), ``(m, n)`` for a
    state-feedback one, or rule gains. Raises ``ValueError`` when `design` carries no
    :mod:`jaxsusp.synthesis.nonfragile` settings.
    """
    from . import nonfragile as nf

    s = (getattr(design, "info", None) or {}).get("settings")
    if not s or "structure" not in s or "phi_l" not in s:
        raise ValueError("design must be a jaxsusp.synthesis.nonfragile design (its "
                         "info['settings'] holds the LMI settings)")
    if s.get("nonfragile", "vertex") != "vertex":
        raise ValueError(f"design: nonfragile={s['nonfragile']!r} is not supported (only "
                         "'vertex')")
    if rules is None:
        rules = nf.vertex_plants(**{k: tuple(s[k]) for k in ("ms_range", "mu_range")
                                    if k in s})
    n = np.asarray(rules[0]["A"]).shape[0]
    rows = tuple(s["rows"]) if s["structure"] == "output" else tuple(range(n))
    if gamma is None and not minimize:
        gamma = float(design.certified["hinf_gamma"])
    return nonfragile_fixed_gain(
        rules, K, delay=nf.DelaySpec(s["beta"], s["phi_l"], s["phi_u"]), gamma=gamma,
        minimize=minimize, he=s["he"], rho=s["rho"], du_max=s["du_max"], rows=rows,
        scaling=(s["scaling_x"], s["scaling_u"]), tau=s["tau"], eps=s.get("eps", 1.0),
        point=design_point(design) if use_point else None, solve_lmi=solve_lmi,
        screen=screen, min_rtol=min_rtol, max_solves=max_solves, rel_margin=rel_margin,
        solver_options=solver_options)


# --------------------------------------------------------------------------------------
# how far towards a refined gain the certificate reaches


@dataclasses.dataclass(frozen=True)
class StepResult:
    """Result of :func:`largest_certified_step`: ``s`` in ``[0, 1]``, the certified
    ``gain = K0 + s (K1 - K0)`` ``(m, n)``, what ``certify`` returned there (``result``),
    the smallest rejected ``s_fail`` (``None`` when ``s = 1``) and the number of
    ``certify`` calls (``evaluations``)."""

    s: float
    gain: np.ndarray
    result: Any
    s_fail: float | None
    evaluations: int


def largest_certified_step(K0, K1, certify: Callable[[np.ndarray], Any], *,
                           tol: float = 1e-3, max_iter: int = 20) -> StepResult:
    """Largest ``s`` in ``[0, 1]`` with ``certify(K0 + s (K1 - K0))`` truthy, by bisection.

    ``certify`` maps a gain ``(m, n)`` to anything truthy when certified (a
    :class:`FixedGainCertificate`, a bool). ``K0`` must be certified (checked first:
    :class:`BaselineNotCertifiedError` otherwise); ``K1`` is tried next (``s = 1`` when it
    passes). The bisection keeps ``certify(K0 + s dK)`` true and ``certify(K0 + s_fail dK)``
    false, and stops when ``s_fail - s <= tol`` or after `max_iter` halvings. The certified
    set along the segment need not be an interval (the LMIs are convex in the Lyapunov
    variables, not in ``K``): the result is *a* certified step with a rejected one at most
    ``tol`` beyond it, not necessarily the largest.

    **Arguments:** `K0`, `K1`: ``(m, n)`` gains of the same shape, finite; `tol` in
    ``(0, 1)``; `max_iter` >= 1.

    **Returns:** a :class:`StepResult`.

    **Raises:** ``ValueError`` naming the parameter for bad gains, `tol` or `max_iter`;
    :class:`BaselineNotCertifiedError` (a ``ValueError``) when ``certify(K0)`` is falsy.
    """
    K0 = np.asarray(K0, dtype=float)
    K0 = _gain("K0", K0, K0.shape if K0.ndim == 2 else (1, K0.size))
    K1 = _gain("K1", K1, K0.shape)
    if not callable(certify):
        raise ValueError(f"certify must be a callable gain -> truthy, got {type(certify).__name__}")
    if isinstance(tol, (bool, np.bool_)) or not (isinstance(tol, (int, float, np.number))
                                                 and 0 < float(tol) < 1):
        raise ValueError(f"tol must be a number in (0, 1), got {tol!r}")
    if isinstance(max_iter, (bool, np.bool_)) or not isinstance(max_iter, (int, np.integer)) \
            or max_iter < 1:
        raise ValueError(f"max_iter must be an integer >= 1, got {max_iter!r}")
    dK = K1 - K0
    r0 = certify(K0)
    if not r0:
        why = getattr(r0, "reason", "")
        raise BaselineNotCertifiedError("largest_certified_step: certify(K0) is not certified"
                                        + (f" ({why})" if why else "")
                                        + ": there is no certified segment to extend")
    r1 = certify(K1)
    if r1:
        return StepResult(s=1.0, gain=K1, result=r1, s_fail=None, evaluations=2)
    lo, hi, best, evals = 0.0, 1.0, r0, 2
    for _ in range(int(max_iter)):
        if hi - lo <= tol:
            break
        mid = 0.5 * (lo + hi)
        r = certify(K0 + mid * dK)
        evals += 1
        if r:
            lo, best = mid, r
        else:
            hi = mid
    return StepResult(s=lo, gain=K0 + lo * dK, result=best, s_fail=hi, evaluations=evals)
