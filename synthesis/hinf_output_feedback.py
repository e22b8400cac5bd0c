r"""Dynamic output-feedback H-inf synthesis by LMIs (full order, optional reduction).

Generalized plant (continuous time, SI units of the signals it is built from)::

    x' = A x  + B1 w  + B2 u          x: n states, w: nw disturbances, u: nu controls
    z  = C1 x + D11 w + D12 u         z: nz performance outputs (H-inf channel)
    y  = C2 x + D21 w + D22 u         y: ny measurements
    zp = C3 x + D31 w + D32 u         zp: peak-bounded outputs (optional, |zp_q| <= b_q)

Controller ``xk' = Ak xk + Bk y``, ``u = Ck xk + Dk y`` (``n`` states). The synthesis is the
change of variables of Gahinet & Apkarian (1994) and Scherer, Gahinet & Chilali (1997): with
the closed-loop Lyapunov matrix ``P = [[X, M], [M^T, *]]``, ``P^-1 = [[Y, N], [N^T, *]]``
and the new variables::

    Ahat = M Ak N^T + M Bk C2 Y + X B2 Ck N^T + X (A + B2 Dk C2) Y
    Bhat = M Bk + X B2 Dk,     Chat = Ck N^T + Dk C2 Y,     Dhat = Dk

every closed-loop matrix inequality becomes linear in ``(X, Y, Ahat, Bhat, Chat, Dhat)``.
With ``P_Y = [[Y, I], [I, X]]`` and::

    AA = [[A Y + B2 Chat, A + B2 Dhat C2],       BB = [[B1 + B2 Dhat D21],
          [Ahat,          X A + Bhat C2 ]]             [X B1 + Bhat D21 ]]
    CC = [C1 Y + D12 Chat, C1 + D12 Dhat C2],    DD = D11 + D12 Dhat D21

(the transformed ``P A_cl``, ``P B_cl``, ``C_cl``, ``D_cl``) the blocks posed are, in the
builder style of :mod:`jaxsusp.synthesis.lmi` (each ``< 0``, ``g`` = gamma)::

    "hinf":  [[sym(A Y + B2 Chat), Ahat^T + A + B2 Dhat C2, B1 + B2 Dhat D21, (C1 Y + D12 Chat)^T],
              [*,                  sym(X A + Bhat C2),      X B1 + Bhat D21,  (C1 + D12 Dhat C2)^T],
              [*,                  *,                       -g I,             DD^T               ],
              [*,                  *,                       *,                -g I               ]]
    "P>0":   -[[Y, I], [I, X]]

which is the bounded-real lemma of the closed loop in the ``gamma`` form of
:mod:`jaxsusp.synthesis.hinf` (``V = xi^T P xi < gamma ||w||_2^2``). Optional blocks, all
with the same ``P`` (the multi-objective relaxation of Scherer et al. 1997):

- peak (energy-to-peak) bound on ``zp_q``, as in :mod:`jaxsusp.synthesis.hinf`, with the row
  divided by its bound ``b_q``: ``"peak[q]": [[-g, sqrt(rho) CCq], [*, -P_Y]]``,
  ``CCq = [C3q Y + D32q Chat, C3q + D32q Dhat C2]`` (needs ``D31q = 0``; where ``D32 != 0``
  and ``D21 != 0`` the controller is made strictly proper, ``Dhat = 0``, so that ``zp`` has
  no feedthrough from ``w``). It proves ``rho C3cl P^-1 C3cl^T < gamma b_q^2``, hence an
  energy-to-peak gain below ``gamma b_q / sqrt(rho)`` and ``|zp_q| < b_q`` whenever
  ``||w||_2^2 < rho / gamma^2``.
- pole region (Chilali & Gahinet 1996, :class:`PoleRegion`): decay rate
  ``"decay": sym(AA) + 2 alpha P_Y``; disk of radius ``r`` centred at ``-q``:
  ``"disk": [[-r P_Y, q P_Y + AA^T], [*, -r P_Y]]``; conic sector of half angle
  ``theta = arccos(zeta)`` (damping ``>= zeta``):
  ``"sector": [[sin(theta) sym(AA), cos(theta) (AA^T - AA)], [*, sin(theta) sym(AA)]]``.

**Solve.** Everything runs in scaled units (:class:`OutputFeedbackScaling`: states by
:func:`~jaxsusp.synthesis.lmi.auto_state_scaling`, time by ``omega`` so that the scaled ``A``
has norm 1, controls and measurements so that ``B2`` columns and ``C2`` rows have norm 1;
``w`` and ``z`` are not scaled, so gamma is unchanged).
Stage 1 minimises ``g``; its optimum ``gamma_min`` has a nearly singular ``I - X Y`` and an
ill-conditioned controller (a closed-loop pole at 3e5 rad/s on the quarter car). Stage 2 fixes
``g = (1 + suboptimality) gamma_min`` and maximises ``t`` with ``[[Y, t I], [t I, X]] >= 0``,
``X, Y <= R I`` (``R`` ten times the stage-1 norms), which keeps ``I - X Y`` away from
singular: on the quarter car of ``docs/output_feedback.md`` it takes ``cond(I - X Y)`` from
3e8 to 5e4 and the fastest closed-loop pole from 3e5 to 4e2 rad/s for a 0.5 % higher gamma.
The certificate returned is stage 2's, verified by :func:`~jaxsusp.synthesis.lmi.solve`.

**Reconstruction.** ``M N^T = I - X Y`` from its SVD ``U S V^T`` (``M = U S^1/2``,
``N = V S^1/2``: both have the conditioning of ``S^1/2``), then::

    Dk = Dhat,   Ck = (Chat - Dk C2 Y) N^-T,   Bk = M^-1 (Bhat - X B2 Dk),
    Ak = M^-1 (Ahat - X (A + B2 Dk C2) Y - M Bk C2 Y - X B2 Ck N^T) N^-T

**D22.** The LMIs are solved for ``D22 = 0`` (the controller ``K0`` of ``y0 = y - D22 u``);
the controller of the real plant is the loop shift ``K = K0 (I + D22 K0)^-1``, with
``Z = (I + D22 Dk0)^-1``: ``Ak = Ak0 - Bk0 Z D22 Ck0``, ``Bk = Bk0 Z``,
``Ck = (I - Dk0 Z D22) Ck0``, ``Dk = Dk0 Z``. Both loops are the same system.

**Certified vs verified.** ``gamma`` is certified by the LMI certificate (re-checked in
float64 at the returned point). The closed loop of the reconstructed controller is then built
from the plant matrices and ``(Ak, Bk, Ck, Dk)`` alone and checked independently of any LMI:
Hurwitz (eigenvalues), ``||T_zw||_inf`` by :func:`jaxsusp.synthesis.analysis.hinf_norm`
(Hamiltonian bisection) ``<= gamma (1 + NORM_RTOL)``, every peak gain by
:func:`~jaxsusp.synthesis.analysis.energy_to_peak`, every pole in the region; any failure is
a :class:`~jaxsusp.synthesis.lmi.SynthesisError`. A reduced-order controller (``order=k``:
balanced truncation of the stable part, unstable modes kept) is only verified: its closed
loop must be Hurwitz and its H-inf norm is reported, not certified.
"""
from __future__ import annotations

import dataclasses
import math
import numbers
from collections.abc import Mapping, Sequence
from typing import Any

import cvxpy as cp
import numpy as np
import scipy.linalg as sl

from . import analysis
from .lmi import (Certificate, LMIProblem, SynthesisError, auto_state_scaling, eye, solve, sym,
                  sym_bmat)

__all__ = [
    "GeneralizedPlant", "PoleRegion", "OutputFeedbackScaling", "OutputFeedbackDesign",
    "ReducedController", "hinf_output_feedback", "closed_loop", "loop_shift",
    "balanced_truncation", "NORM_RTOL",
]

NORM_RTOL = 1e-6
"""Relative slack of the independent checks: verified ``||T_zw||_inf <= gamma (1 + NORM_RTOL)``
(``hinf_norm`` itself is accurate to 1e-9; the rest absorbs the reconstruction's rounding,
which grows with ``cond(I - X Y)``), and the same for peak gains and pole regions."""

_PBH_TOL = 1e-9


# --------------------------------------------------------------------------------------
# validation helpers


def _array(name: str, X, rows: int | None = None, cols: int | None = None) -> np.ndarray:
    """float64 copy of a finite 2-D array; ``ValueError`` naming ``name`` otherwise."""
    if isinstance(X, (bool, np.bool_)):
        raise TypeError(f"{name} must be a real array, not a bool ({X!r})")
    try:
        a = np.array(X, dtype=np.float64)
    except (TypeError, ValueError):
        raise TypeError(f"{name} must be a real numeric array, got {type(X).__name__}") from None
    if a.ndim == 0 and rows in (None, 1) and cols in (None, 1):
        a = a.reshape(1, 1)
    if a.ndim != 2:
        raise ValueError(f"{name} must be a 2-D array, got shape {a.shape}")
    if rows is not None and a.shape[0] != rows:
        raise ValueError(f"{name} has shape {a.shape}: it must have {rows} rows")
    if cols is not None and a.shape[1] != cols:
        raise ValueError(f"{name} has shape {a.shape}: it must have {cols} columns")
    if not np.all(np.isfinite(a)):
        i = np.unravel_index(int(np.argmax(~np.isfinite(a))), a.shape)
        raise ValueError(f"{name} has a non-finite entry {a[i]!r} at index "
                         f"{tuple(int(j) for j in i)}; every entry must be finite")
    return a


def _positive(name: str, x, *, unit: str = "", allow_zero: bool = False, hi=None) -> float:
    if isinstance(x, (bool, np.bool_)) or not isinstance(x, (numbers.Real, np.floating,
                                                             np.integer)):
        raise TypeError(f"{name} must be a real number{(' in ' + unit) if unit else ''}, "
                        f"got {type(x).__name__} {x!r}")
    v = float(x)
    lo_ok = v >= 0 if allow_zero else v > 0
    if not (math.isfinite(v) and lo_ok and (hi is None or v < hi)):
        rng = f"{'[' if allow_zero else '('}0, {hi if hi is not None else 'inf'})"
        raise ValueError(f"{name} = {x!r} is out of range: it must be finite and in {rng}"
                         f"{(' ' + unit) if unit else ''}")
    return v


def _names(name: str, names, count: int, prefix: str) -> tuple[str, ...]:
    if names is None or len(names) == 0:
        return tuple(f"{prefix}[{i}]" for i in range(count))
    names = tuple(names)
    if len(names) != count or not all(isinstance(s, str) for s in names):
        raise ValueError(f"{name} must be {count} strings (one per {prefix}), got {names!r}")
    if len(set(names)) != len(names):
        raise ValueError(f"{name} = {names!r} repeats a name")
    return names


def _uncontrollable_modes(A: np.ndarray, B: np.ndarray) -> list[complex]:
    """Eigenvalues of ``A`` in the closed right half plane that ``B`` cannot move (PBH)."""
    n = A.shape[0]
    scale = max(1.0, float(np.linalg.norm(A, 2)), float(np.linalg.norm(B, 2)) if B.size else 0.0)
    bad = []
    for lam in np.linalg.eigvals(A):
        if lam.real >= -_PBH_TOL * scale:
            sv = np.linalg.svd(np.hstack([A - lam * np.eye(n), B.astype(complex)]),
                               compute_uv=False)
            if sv[-1] <= _PBH_TOL * scale:
                bad.append(complex(lam))
    return bad


def _modes(modes) -> str:
    return ", ".join(f"{m.real:.4g}" if m.imag == 0 else f"{m:.4g}" for m in modes)


def _index(name: str, key, names: Sequence[str], what: str) -> int:
    if isinstance(key, (bool, np.bool_)):
        raise TypeError(f"{name}: {key!r} is a bool, not a {what} name or index")
    if isinstance(key, (int, np.integer)):
        if not 0 <= int(key) < len(names):
            raise ValueError(f"{name}: index {int(key)} out of range [0, {len(names) - 1}] "
                             f"of the {what}s {tuple(names)}")
        return int(key)
    if key not in names:
        raise KeyError(f"{name}: {key!r} is not one of the {what}s {tuple(names)}")
    return list(names).index(key)


def _selection(name: str, keys, names: Sequence[str], what: str) -> list[int]:
    if isinstance(keys, (str, int, np.integer)):
        keys = (keys,)
    if not isinstance(keys, (tuple, list)):
        raise TypeError(f"{name} must be a tuple of {what} names or indices, got "
                        f"{type(keys).__name__} {keys!r}")
    if len(keys) == 0:
        raise ValueError(f"{name} is empty: give at least one of the {what}s {tuple(names)}")
    rows = [_index(name, k, names, what) for k in keys]
    if len(set(rows)) != len(rows):
        raise ValueError(f"{name} = {tuple(keys)!r} names a {what} twice")
    return rows


def _vector(name: str, x, count: int, *, allow_zero: bool) -> np.ndarray:
    if isinstance(x, (bool, np.bool_)):
        raise TypeError(f"{name} must be a number or ({count},) array, not a bool")
    try:
        v = np.broadcast_to(np.asarray(x, dtype=float), (count,)).copy()
    except (TypeError, ValueError):
        raise ValueError(f"{name} must be a scalar or a ({count},) array, got {x!r}") from None
    ok = np.isfinite(v) & ((v >= 0) if allow_zero else (v > 0))
    if not np.all(ok):
        rng = "[0, inf)" if allow_zero else "(0, inf)"
        raise ValueError(f"{name} = {v.tolist()} must be finite and in {rng}")
    return v


# --------------------------------------------------------------------------------------
# the plant


@dataclasses.dataclass(frozen=True, eq=False)
class GeneralizedPlant:
    """Generalized plant of the module docstring (continuous time, float64, SI units).

    Fields: ``A`` ``(n, n)``, ``B1`` ``(n, nw)``, ``B2`` ``(n, nu)``, ``C1`` ``(nz, n)``,
    ``C2`` ``(ny, n)``, ``D11`` ``(nz, nw)``, ``D12`` ``(nz, nu)``, ``D21`` ``(ny, nw)``,
    ``D22`` ``(ny, nu)``; optional peak-bounded outputs ``C3`` ``(np, n)``, ``D31``
    ``(np, nw)``, ``D32`` ``(np, nu)`` with bounds ``peak_bounds`` ``(np,)`` (``inf``: not
    bounded); signal names (default ``x[i]``, ``w[i]``, ...): ``state_names`` (n),
    ``disturbance_names`` (nw), ``control_names`` (nu), ``performance_names`` (nz),
    ``measurement_names`` (ny), ``peak_names`` (np).

    Build it with :meth:`from_arrays` (``D`` blocks default to zero) or
    :meth:`from_linear_plant`. Validation on construction (``ValueError`` naming the field):
    shapes, finite entries, ``n, nw, nu, nz, ny >= 1``, positive peak bounds, ``(A, B2)``
    stabilisable and ``(A, C2)`` detectable (PBH test on the closed right half plane: no
    output-feedback controller stabilises the loop otherwise).
    """

    A: np.ndarray
    B1: np.ndarray
    B2: np.ndarray
    C1: np.ndarray
    C2: np.ndarray
    D11: np.ndarray
    D12: np.ndarray
    D21: np.ndarray
    D22: np.ndarray
    C3: np.ndarray | None = None
    D31: np.ndarray | None = None
    D32: np.ndarray | None = None
    peak_bounds: np.ndarray | None = None
    state_names: tuple[str, ...] = ()
    disturbance_names: tuple[str, ...] = ()
    control_names: tuple[str, ...] = ()
    performance_names: tuple[str, ...] = ()
    measurement_names: tuple[str, ...] = ()
    peak_names: tuple[str, ...] = ()

    def __post_init__(self):
        A = _array("A", self.A)
        n = A.shape[0]
        if A.shape != (n, n) or n == 0:
            raise ValueError(f"A must be square with at least one state, got shape {A.shape}")
        B1 = _array("B1", self.B1, rows=n)
        B2 = _array("B2", self.B2, rows=n)
        C1 = _array("C1", self.C1, cols=n)
        C2 = _array("C2", self.C2, cols=n)
        nw, nu, nz, ny = B1.shape[1], B2.shape[1], C1.shape[0], C2.shape[0]
        for label, k in (("B1 (disturbances nw)", nw), ("B2 (controls nu)", nu),
                         ("C1 (performance outputs nz)", nz), ("C2 (measurements ny)", ny)):
            if k == 0:
                raise ValueError(f"{label} is empty: the problem needs at least one")
        fields = dict(A=A, B1=B1, B2=B2, C1=C1, C2=C2,
                      D11=_array("D11", self.D11, nz, nw), D12=_array("D12", self.D12, nz, nu),
                      D21=_array("D21", self.D21, ny, nw), D22=_array("D22", self.D22, ny, nu))
        if self.C3 is None:
            if self.D31 is not None or self.D32 is not None or self.peak_bounds is not None:
                raise ValueError("D31, D32 or peak_bounds given without C3 (the peak outputs)")
            npk = 0
            fields.update(C3=np.zeros((0, n)), D31=np.zeros((0, nw)), D32=np.zeros((0, nu)),
                          peak_bounds=np.zeros(0))
        else:
            C3 = _array("C3", self.C3, cols=n)
            npk = C3.shape[0]
            D31 = np.zeros((npk, nw)) if self.D31 is None else _array("D31", self.D31, npk, nw)
            D32 = np.zeros((npk, nu)) if self.D32 is None else _array("D32", self.D32, npk, nu)
            pb = (np.full(npk, np.inf) if self.peak_bounds is None
                  else np.asarray(self.peak_bounds, dtype=float).reshape(-1))
            if pb.shape != (npk,) or np.any(np.isnan(pb)) or np.any(pb <= 0):
                raise ValueError(f"peak_bounds = {pb.tolist()} must hold {npk} positive bounds "
                                 "(inf: not bounded)")
            fields.update(C3=C3, D31=D31, D32=D32, peak_bounds=pb)
        fields.update(
            state_names=_names("state_names", self.state_names, n, "x"),
            disturbance_names=_names("disturbance_names", self.disturbance_names, nw, "w"),
            control_names=_names("control_names", self.control_names, nu, "u"),
            performance_names=_names("performance_names", self.performance_names, nz, "z"),
            measurement_names=_names("measurement_names", self.measurement_names, ny, "y"),
            peak_names=_names("peak_names", self.peak_names, npk, "zp"))
        for k, v in fields.items():
            object.__setattr__(self, k, v)
        bad = _uncontrollable_modes(A, B2)
        if bad:
            raise ValueError(f"(A, B2) is not stabilisable: the mode(s) "
                             f"{_modes(bad)} 1/s in the closed right "
                             "half plane cannot be moved by the control input")
        bad = _uncontrollable_modes(A.T, C2.T)
        if bad:
            raise ValueError(f"(A, C2) is not detectable: the mode(s) "
                             f"{_modes(bad)} 1/s in the closed right "
                             "half plane are not seen by the measurements")

    # sizes -----------------------------------------------------------------------------
    @property
    def n(self) -> int:
        """Number of plant states ``n`` (rows of ``A``)."""
        return self.A.shape[0]

    @property
    def nw(self) -> int:
        """Number of disturbance inputs ``nw`` (columns of ``B1``)."""
        return self.B1.shape[1]

    @property
    def nu(self) -> int:
        """Number of control inputs ``nu`` (columns of ``B2``)."""
        return self.B2.shape[1]

    @property
    def nz(self) -> int:
        """Number of H-inf performance outputs ``nz`` (rows of ``C1``)."""
        return self.C1.shape[0]

    @property
    def ny(self) -> int:
        """Number of measurements ``ny`` (rows of ``C2``)."""
        return self.C2.shape[0]

    @property
    def npk(self) -> int:
        """Number of peak-bounded outputs ``np`` (rows of ``C3``; 0 without them)."""
        return self.C3.shape[0]

    # constructors ----------------------------------------------------------------------
    @classmethod
    def from_arrays(cls, A, B1, B2, C1, C2, D11=None, D12=None, D21=None, D22=None, *,
                    C3=None, D31=None, D32=None, peak_bounds=None,
                    **names) -> "GeneralizedPlant":
        """From plain arrays (any array-likes; no python-control needed).

        ``A`` ``(n, n)``, ``B1`` ``(n, nw)``, ``B2`` ``(n, nu)``, ``C1`` ``(nz, n)``, ``C2``
        ``(ny, n)``; ``D11`` ``(nz, nw)``, ``D12`` ``(nz, nu)``, ``D21`` ``(ny, nw)``,
        ``D22`` ``(ny, nu)`` default to zero; ``C3``, ``D31``, ``D32``, ``peak_bounds`` and the
        ``*_names`` keywords as in the class fields.

        **Raises:** ``ValueError`` / ``TypeError`` as the class (shapes, finiteness,
        stabilisability, detectability).
        """
        # sizes for the default zero blocks only; the fields are validated by the class
        dim = lambda X, ax: np.shape(X)[ax] if np.ndim(X) == 2 else 1  # noqa: E731
        nw, nu, nz, ny = dim(B1, 1), dim(B2, 1), dim(C1, 0), dim(C2, 0)
        z = lambda r, c, X: np.zeros((r, c)) if X is None else X  # noqa: E731
        return cls(A=A, B1=B1, B2=B2, C1=C1, C2=C2, D11=z(nz, nw, D11), D12=z(nz, nu, D12),
                   D21=z(ny, nw, D21), D22=z(ny, nu, D22), C3=C3, D31=D31, D32=D32,
                   peak_bounds=peak_bounds, **names)

    @classmethod
    def from_linear_plant(cls, plant, *, performance, measured, disturbances=None,
                          controls=None, peak=None, performance_weights=None,
                          measurement_noise=None) -> "GeneralizedPlant":
        """From a :class:`jaxsusp.plants.LinearPlant` and the names of its signals.

        The plant's outputs ``z = C_z x + D_zu u + D_zw w`` (``plant.output_names``, for a
        quarter car ``body_acc``, ``defl``, ``tyre_load``, ``force``, ``body_vel``,
        ``wheel_vel``) supply the performance rows ``C1, D11, D12``, the measured rows
        ``C2, D21, D22`` and the peak rows ``C3, D31, D32`` (bounds: ``plant.bounds``).

        **Arguments:**

        - ``plant``: one (unbatched) ``LinearPlant`` without a state delay.
        - ``performance``: output names (or row indices) of the H-inf channel ``z``.
        - ``measured``: output names (or rows) the controller sees, ``y``. A row with
          ``D_zu != 0`` (``body_acc``) gives ``D22 != 0``.
        - ``disturbances``: names in ``plant.disturbance_names`` kept as ``w`` (default all);
          ``controls``: names in ``plant.input_names`` kept as ``u`` (default all; a dropped
          input is held at zero).
        - ``peak``: output names bounded in peak (default none).
        - ``performance_weights``: scalar or ``(nz,)`` positive weights on the rows of ``z``
          (for example ``1 / z_max`` on ``defl`` so that the rows are comparable).
        - ``measurement_noise``: scalar or ``(ny,)`` >= 0 [units of the measured signal per
          unit noise]: each positive entry adds a disturbance channel ``noise_<name>``
          entering that measurement only (``D21`` full row rank, what the Riccati solvers
          need; the LMIs do not).

        **Returns:** a :class:`GeneralizedPlant` whose states are the plant's states.

        **Raises:** ``ValueError`` (batched plant, state delay, unknown or repeated names,
        bad weights), ``KeyError`` (a name not among the plant's).
        """
        need = ("A", "B_u", "B_w", "C_z", "D_zu", "D_zw", "bounds", "output_names")
        if not all(hasattr(plant, k) for k in need):
            raise TypeError(f"plant must be a jaxsusp.plants.LinearPlant, got "
                            f"{type(plant).__name__}")
        A = np.asarray(plant.A, dtype=float)
        if A.ndim != 2:
            raise ValueError(f"plant must be a single plant, got A of shape {A.shape}; index "
                             "one sample of a batch (plant[0])")
        if getattr(plant, "A_d", None) is not None:
            raise ValueError("plant has a state delay A_d: a finite-dimensional generalized "
                             "plant cannot hold it")
        r = {k: np.asarray(getattr(plant, k), dtype=float)
             for k in ("B_u", "B_w", "C_z", "D_zu", "D_zw", "bounds")}
        outs = tuple(plant.output_names) or tuple(f"z[{i}]" for i in range(r["C_z"].shape[0]))
        ins = tuple(plant.input_names) or tuple(f"u[{i}]" for i in range(r["B_u"].shape[1]))
        dis = tuple(plant.disturbance_names) or tuple(
            f"w[{i}]" for i in range(r["B_w"].shape[1]))
        perf = _selection("performance", performance, outs, "output")
        meas = _selection("measured", measured, outs, "output")
        ucol = (list(range(len(ins))) if controls is None
                else _selection("controls", controls, ins, "input"))
        wcol = (list(range(len(dis))) if disturbances is None
                else _selection("disturbances", disturbances, dis, "disturbance"))
        pk = [] if peak is None else _selection("peak", peak, outs, "output")
        wts = (np.ones(len(perf)) if performance_weights is None
               else _vector("performance_weights", performance_weights, len(perf),
                            allow_zero=False))
        noise = (np.zeros(len(meas)) if measurement_noise is None
                 else _vector("measurement_noise", measurement_noise, len(meas),
                              allow_zero=True))
        Bu, Bw = r["B_u"][:, ucol], r["B_w"][:, wcol]
        Du, Dw = r["D_zu"][:, ucol], r["D_zw"][:, wcol]
        noisy = [i for i in range(len(meas)) if noise[i] > 0]
        En = np.zeros((len(meas), len(noisy)))
        for j, i in enumerate(noisy):
            En[i, j] = noise[i]
        nn = len(noisy)
        n = A.shape[0]
        return cls(
            A=A, B1=np.hstack([Bw, np.zeros((n, nn))]), B2=Bu,
            C1=wts[:, None] * r["C_z"][perf],
            C2=r["C_z"][meas],
            D11=wts[:, None] * np.hstack([Dw[perf], np.zeros((len(perf), nn))]),
            D12=wts[:, None] * Du[perf],
            D21=np.hstack([Dw[meas], En]), D22=Du[meas],
            C3=r["C_z"][pk] if pk else None,
            D31=np.hstack([Dw[pk], np.zeros((len(pk), nn))]) if pk else None,
            D32=Du[pk] if pk else None, peak_bounds=r["bounds"][pk] if pk else None,
            state_names=tuple(plant.state_names),
            disturbance_names=tuple(dis[j] for j in wcol) + tuple(
                f"noise_{outs[meas[i]]}" for i in noisy),
            control_names=tuple(ins[j] for j in ucol),
            performance_names=tuple(outs[i] for i in perf),
            measurement_names=tuple(outs[i] for i in meas),
            peak_names=tuple(outs[i] for i in pk))


# --------------------------------------------------------------------------------------
# pole regions


@dataclasses.dataclass(frozen=True)
class PoleRegion:
    """An LMI region for the closed-loop poles: the intersection of the given parts.

    - ``alpha`` [1/s]: decay rate, ``Re(s) < -alpha`` (``alpha >= 0``);
    - ``radius`` [rad/s] and ``center`` [rad/s, >= 0]: the disk ``|s + center| < radius``
      (bounds the fastest pole, which keeps the controller simulable at a given step);
    - ``damping``: minimum damping ratio ``zeta`` in ``(0, 1)``, the sector
      ``|Im(s)| < tan(arccos(zeta)) (-Re(s))``.

    **Raises:** ``ValueError`` if no part is given, a value is out of range, or the region
    is empty (``alpha >= center + radius``).
    """

    alpha: float | None = None
    radius: float | None = None
    center: float = 0.0
    damping: float | None = None

    def __post_init__(self):
        if self.alpha is None and self.radius is None and self.damping is None:
            raise ValueError("PoleRegion needs at least one of alpha, radius, damping")
        if self.alpha is not None:
            object.__setattr__(self, "alpha", _positive("PoleRegion.alpha", self.alpha,
                                                        unit="1/s", allow_zero=True))
        object.__setattr__(self, "center", _positive("PoleRegion.center", self.center,
                                                     unit="rad/s", allow_zero=True))
        if self.radius is not None:
            object.__setattr__(self, "radius", _positive("PoleRegion.radius", self.radius,
                                                         unit="rad/s"))
        elif self.center != 0.0:
            raise ValueError(f"PoleRegion.center = {self.center!r} given without radius")
        if self.damping is not None:
            object.__setattr__(self, "damping", _positive("PoleRegion.damping", self.damping,
                                                          hi=1.0))
        if (self.alpha is not None and self.radius is not None
                and self.alpha >= self.center + self.radius):
            raise ValueError(f"PoleRegion is empty: alpha = {self.alpha:g} 1/s >= center + "
                             f"radius = {self.center + self.radius:g} rad/s")

    def contains(self, poles, rtol: float = NORM_RTOL) -> np.ndarray:
        """Whether each pole ``(k,)`` complex [rad/s] lies in the region (``(k,)`` bool),
        with a slack of ``rtol`` times ``max(1, |s|)``."""
        s = np.asarray(poles, dtype=complex).reshape(-1)
        tol = rtol * np.maximum(1.0, np.abs(s))
        ok = s.real < tol
        if self.alpha is not None:
            ok &= s.real < -self.alpha + tol
        if self.radius is not None:
            ok &= np.abs(s + self.center) < self.radius + tol
        if self.damping is not None:
            th = math.acos(self.damping)
            ok &= np.abs(s.imag) * math.cos(th) < -s.real * math.sin(th) + tol
        return ok

    def scaled(self, omega: float) -> "PoleRegion":
        """The region in the time unit ``1 / omega`` (poles divided by ``omega`` [rad/s])."""
        return PoleRegion(alpha=None if self.alpha is None else self.alpha / omega,
                          radius=None if self.radius is None else self.radius / omega,
                          center=self.center / omega, damping=self.damping)


# --------------------------------------------------------------------------------------
# scaling


@dataclasses.dataclass(frozen=True)
class OutputFeedbackScaling:
    """Change of units of the synthesis: ``x = Tx x~``, ``u = Tu u~``, ``y = Ty y~`` and time
    ``t = t~ / omega``. None of them changes the closed-loop H-inf norm (``w``, ``z`` are not
    scaled). Fields: ``x`` ``(n,)``, ``u`` ``(nu,)``, ``y`` ``(ny,)`` positive, ``omega``
    [rad/s] positive.

    The scaled plant is ``A~ = Tx^-1 A Tx / omega``, ``B~ = Tx^-1 [B1, B2 Tu] / sqrt(omega)``,
    ``C~ = [C1; Ty^-1 C2] Tx / sqrt(omega)``, ``D12~ = D12 Tu``, ``D21~ = Ty^-1 D21``, ``D11``
    unchanged (``G~(s) = G(omega s)``); a controller ``K~`` of it gives
    ``K(s) = Tu K~(s / omega) Ty^-1`` (:meth:`controller_to_physical`).
    """

    x: np.ndarray
    u: np.ndarray
    y: np.ndarray
    omega: float = 1.0

    def __post_init__(self):
        for name in ("x", "u", "y"):
            v = np.asarray(getattr(self, name), dtype=float).reshape(-1)
            if v.size == 0 or not np.all(np.isfinite(v)) or np.any(v <= 0):
                raise ValueError(f"OutputFeedbackScaling.{name} = {v.tolist()} must be "
                                 "positive and finite")
            object.__setattr__(self, name, v)
        object.__setattr__(self, "omega", _positive("OutputFeedbackScaling.omega", self.omega,
                                                    unit="rad/s"))

    @classmethod
    def identity(cls, gp: GeneralizedPlant) -> "OutputFeedbackScaling":
        """No scaling (for a plant that is already well scaled)."""
        return cls(np.ones(gp.n), np.ones(gp.nu), np.ones(gp.ny), 1.0)

    @classmethod
    def auto(cls, gp: GeneralizedPlant) -> "OutputFeedbackScaling":
        """States by :func:`~jaxsusp.synthesis.lmi.auto_state_scaling` of ``(A, B1)``,
        ``omega = ||Tx^-1 A Tx||_2`` and unit-norm scaled ``B2`` columns and ``C2`` rows."""
        tx = auto_state_scaling(gp.A, gp.B1)
        A1 = gp.A * tx / tx[:, None]
        w0 = float(np.linalg.norm(A1, 2))
        w0 = w0 if w0 > 0 else 1.0
        b = np.linalg.norm(gp.B2 / tx[:, None], axis=0)
        c = np.linalg.norm(gp.C2 * tx, axis=1)
        tu = np.where(b > 0, np.sqrt(w0) / np.where(b > 0, b, 1.0), 1.0)
        ty = np.where(c > 0, c / np.sqrt(w0), 1.0)
        return cls(tx, tu, ty, w0)

    def check(self, gp: GeneralizedPlant) -> None:
        """``ValueError`` unless ``x`` has ``gp.n``, ``u`` ``gp.nu`` and ``y`` ``gp.ny``
        entries (the scaling must fit the plant ``gp``); returns None."""
        for name, k in (("x", gp.n), ("u", gp.nu), ("y", gp.ny)):
            if getattr(self, name).shape != (k,):
                raise ValueError(f"scaling.{name} has {getattr(self, name).shape[0]} entries; "
                                 f"the plant needs {k}")

    def apply(self, gp: GeneralizedPlant) -> dict[str, np.ndarray]:
        """Scaled matrices (same shapes as the plant's; ``D22`` left out: solved as 0; peak
        rows ``C3~, D32~`` kept in the units where ``b~ = b / sqrt(omega)``)."""
        ix, tu, iy = 1.0 / self.x, self.u, 1.0 / self.y
        r = math.sqrt(self.omega)
        return dict(
            A=ix[:, None] * gp.A * self.x / self.omega,
            B1=ix[:, None] * gp.B1 / r, B2=ix[:, None] * gp.B2 * tu / r,
            C1=gp.C1 * self.x / r, C2=iy[:, None] * gp.C2 * self.x / r,
            D11=gp.D11, D12=gp.D12 * tu, D21=iy[:, None] * gp.D21,
            C3=gp.C3 * self.x / r, D32=gp.D32 * tu)

    def controller_to_physical(self, Ak, Bk, Ck, Dk):
        """``(Ak, Bk, Ck, Dk)`` of ``K(s) = Tu K~(s / omega) Ty^-1`` from the scaled ones."""
        r = math.sqrt(self.omega)
        return (self.omega * np.asarray(Ak), r * np.asarray(Bk) / self.y,
                r * self.u[:, None] * np.asarray(Ck), self.u[:, None] * np.asarray(Dk) / self.y)


# --------------------------------------------------------------------------------------
# closed loop, loop shift, reduction (numpy only: the independent side)


def _controller(K, gp: GeneralizedPlant | None = None):
    if len(K) != 4:
        raise ValueError("controller must be a tuple (Ak, Bk, Ck, Dk)")
    Ak = _array("Ak", K[0])
    nk = Ak.shape[0]
    if Ak.shape != (nk, nk):
        raise ValueError(f"Ak must be square, got shape {Ak.shape}")
    ny = None if gp is None else gp.ny
    nu = None if gp is None else gp.nu
    Bk = _array("Bk", K[1], rows=nk, cols=ny)
    Ck = _array("Ck", K[2], rows=nu, cols=nk)
    Dk = _array("Dk", K[3], rows=Ck.shape[0], cols=Bk.shape[1])
    return Ak, Bk, Ck, Dk


def closed_loop(gp: GeneralizedPlant, controller, *, peak: bool = False):
    """Closed loop of ``gp`` with ``u = K y``, ``K = (Ak, Bk, Ck, Dk)``, from ``w`` to ``z``.

    Solves the algebraic loop ``u = Ck xk + Dk (C2 x + D21 w + D22 u)`` exactly, with state
    ``[x; xk]``. **Arguments:** ``controller``: ``Ak`` ``(nk, nk)``, ``Bk`` ``(nk, ny)``,
    ``Ck`` ``(nu, nk)``, ``Dk`` ``(nu, ny)``; ``peak``: return the peak rows ``zp`` instead
    of ``z``. **Returns:** ``(A_cl (n+nk, n+nk), B_cl (n+nk, nw), C_cl (p, n+nk), D_cl (p,
    nw))``. **Raises:** ``ValueError`` for shapes, or an ill-posed loop (``I - Dk D22``
    singular).
    """
    Ak, Bk, Ck, Dk = _controller(controller, gp)
    nu, ny = gp.nu, gp.ny
    L = np.eye(nu) - Dk @ gp.D22
    if np.linalg.cond(L) > 1e12:
        raise ValueError("the loop is ill-posed: I - Dk D22 is singular (cond "
                         f"{np.linalg.cond(L):.3g})")
    R = np.linalg.inv(L)
    S = np.linalg.inv(np.eye(ny) - gp.D22 @ Dk)
    Ux, Uk, Uw = R @ Dk @ gp.C2, R @ Ck, R @ Dk @ gp.D21
    Yx, Yk, Yw = S @ gp.C2, S @ gp.D22 @ Ck, S @ gp.D21
    Acl = np.block([[gp.A + gp.B2 @ Ux, gp.B2 @ Uk], [Bk @ Yx, Ak + Bk @ Yk]])
    Bcl = np.vstack([gp.B1 + gp.B2 @ Uw, Bk @ Yw])
    C, D0, Du = (gp.C3, gp.D31, gp.D32) if peak else (gp.C1, gp.D11, gp.D12)
    return Acl, Bcl, np.hstack([C + Du @ Ux, Du @ Uk]), D0 + Du @ Uw


def loop_shift(controller, D22):
    """Controller of ``y`` from the controller ``K0`` of ``y0 = y - D22 u``:
    ``K = K0 (I + D22 K0)^-1`` (module docstring). ``D22`` ``(ny, nu)``.

    **Raises:** :class:`~jaxsusp.synthesis.lmi.SynthesisError` if ``I + D22 Dk0`` is
    singular (the shifted loop would be ill-posed).
    """
    Ak, Bk, Ck, Dk = _controller(controller)
    D22 = _array("D22", D22, rows=Bk.shape[1], cols=Ck.shape[0])
    if not np.any(D22):
        return Ak.copy(), Bk.copy(), Ck.copy(), Dk.copy()
    W = np.eye(D22.shape[0]) + D22 @ Dk
    if np.linalg.cond(W) > 1e12:
        raise SynthesisError("loop shift for D22 != 0 is ill-posed: I + D22 Dk is singular "
                             f"(cond {np.linalg.cond(W):.3g}); perturb D22 or Dk")
    Z = np.linalg.inv(W)
    return (Ak - Bk @ Z @ D22 @ Ck, Bk @ Z, (np.eye(Ck.shape[0]) - Dk @ Z @ D22) @ Ck, Dk @ Z)


def _psd_factor(W: np.ndarray) -> np.ndarray:
    lam, V = np.linalg.eigh(0.5 * (W + W.T))
    return V * np.sqrt(np.clip(lam, 0.0, None))


def balanced_truncation(controller, order: int):
    """Order-``order`` approximation of ``K = (Ak, Bk, Ck, Dk)`` by balanced truncation.

    The unstable (``Re >= 0``) modes are kept exactly (ordered real Schur form, decoupled by
    a Sylvester equation); the stable part is balanced (square-root method on its gramians)
    and its states with the smallest Hankel singular values are dropped. ``Dk`` is kept.

    **Arguments:** ``controller``: ``Ak`` ``(nk, nk)``, ``Bk`` ``(nk, ny)``, ``Ck``
    ``(nu, nk)``, ``Dk`` ``(nu, ny)``; ``order``: int in ``[n_unstable, nk]``.

    **Returns:** ``((Ar, Br, Cr, Dk), hsv)``: the reduced controller and the Hankel singular
    values ``(n_stable,)`` of the stable part, largest first (the truncation error of the
    stable part is at most twice the sum of the dropped ones).

    **Raises:** ``ValueError`` if ``order`` is out of range.
    """
    Ak, Bk, Ck, Dk = _controller(controller)
    nk = Ak.shape[0]
    if isinstance(order, (bool, np.bool_)) or not isinstance(order, (int, np.integer)):
        raise TypeError(f"order must be an int, got {type(order).__name__} {order!r}")
    scale = max(1.0, float(np.max(np.abs(np.linalg.eigvals(Ak)))))
    T, Z, ns = sl.schur(Ak, output="real", sort=lambda re, im: re < -1e-9 * scale)
    nun = nk - ns
    if not nun <= order <= nk:
        raise ValueError(f"order = {order} is out of range: it must lie in [{nun}, {nk}] "
                         f"(the controller has {nun} unstable mode(s), kept exactly)")
    Bt, Ct = Z.T @ Bk, Ck @ Z
    A11, A12, A22 = T[:ns, :ns], T[:ns, ns:], T[ns:, ns:]
    # [[I, Q], [0, I]] decouples the blocks: A11 Q - Q A22 = -A12
    Q = sl.solve_sylvester(A11, -A22, -A12) if nun and ns else np.zeros((ns, nun))
    B1s = Bt[:ns] - Q @ Bt[ns:]
    C1s, C2u = Ct[:, :ns], Ct[:, :ns] @ Q + Ct[:, ns:]
    if ns == 0:
        return (T.copy(), Bt, Ct, Dk.copy()), np.zeros(0)
    Wc = sl.solve_continuous_lyapunov(A11, -B1s @ B1s.T)
    Wo = sl.solve_continuous_lyapunov(A11.T, -C1s.T @ C1s)
    Lc, Lo = _psd_factor(Wc), _psd_factor(Wo)
    U, hsv, Vt = np.linalg.svd(Lo.T @ Lc)
    if order == nk:
        return (Ak.copy(), Bk.copy(), Ck.copy(), Dk.copy()), hsv
    r = order - nun
    keep = hsv[:r]
    if r and keep[-1] <= 1e-14 * max(hsv[0], 1e-300):
        # 1 / sqrt(hsv) of a non-minimal part would blow up
        n_min = nun + int(np.sum(hsv > 1e-14 * hsv[0]))
        raise ValueError(f"order = {order} keeps states with zero Hankel singular values "
                         f"(the controller is not minimal: use order <= {n_min})")
    Sr = np.diag(1.0 / np.sqrt(keep)) if r else np.zeros((0, 0))
    Tr = Lc @ Vt[:r].T @ Sr
    Ti = Sr @ U[:, :r].T @ Lo.T
    Ar = np.block([[Ti @ A11 @ Tr, np.zeros((r, nun))], [np.zeros((nun, r)), A22]])
    Br = np.vstack([Ti @ B1s, Bt[ns:]])
    Cr = np.hstack([C1s @ Tr, C2u])
    return (Ar, Br, Cr, Dk.copy()), hsv


# --------------------------------------------------------------------------------------
# records


@dataclasses.dataclass
class ReducedController:
    """A reduced-order controller and what was verified about it (nothing is certified).

    ``Ak, Bk, Ck, Dk``: the controller of ``y`` (``order`` states, SI); ``controller_y0``:
    the same for ``y0 = y - D22 u`` (what was reduced); ``hankel_singular_values``: of the
    full controller's stable part; ``verified_norm``: ``||T_zw||_inf`` of its closed loop by
    :func:`~jaxsusp.synthesis.analysis.hinf_norm`; ``closed_loop_poles`` [rad/s].
    """

    Ak: np.ndarray
    Bk: np.ndarray
    Ck: np.ndarray
    Dk: np.ndarray
    controller_y0: tuple
    order: int
    hankel_singular_values: np.ndarray
    verified_norm: float
    closed_loop_poles: np.ndarray


@dataclasses.dataclass
class OutputFeedbackDesign:
    """A dynamic output-feedback H-inf design (SI units of the plant's signals).

    - ``Ak`` ``(n, n)``, ``Bk`` ``(n, ny)``, ``Ck`` ``(nu, n)``, ``Dk`` ``(nu, ny)``: the
      full-order controller ``xk' = Ak xk + Bk y``, ``u = Ck xk + Dk y``;
    - ``controller_y0``: the same for ``y0 = y - D22 u`` (equal to the above when
      ``D22 = 0``; what a simulator that measures the plant state needs);
    - ``gamma``: the certified bound ``||T_zw||_inf < gamma``; ``gamma_min``: the stage-1
      optimum (``None`` when ``gamma`` was given); ``verified_norm``: the closed loop's H-inf
      norm by :func:`~jaxsusp.synthesis.analysis.hinf_norm` (``<= gamma (1 + NORM_RTOL)``);
    - ``certificate``: the verified :class:`~jaxsusp.synthesis.lmi.Certificate` (scaled units);
    - ``certified``: the claims (``hinf_gamma``, peak bounds, ``energy_to_peak_bound``,
      ``rho``, the pole region); ``verified``: what the independent checks measured;
    - ``plant``: the :class:`GeneralizedPlant`; ``scaling``: the
      :class:`OutputFeedbackScaling` used; ``reduced``: a :class:`ReducedController` when
      ``order`` was given; ``info``: solver details.
    """

    name: str
    Ak: np.ndarray
    Bk: np.ndarray
    Ck: np.ndarray
    Dk: np.ndarray
    controller_y0: tuple
    gamma: float
    gamma_min: float | None
    verified_norm: float
    certificate: Certificate
    certified: dict
    verified: dict
    plant: GeneralizedPlant
    scaling: OutputFeedbackScaling
    reduced: ReducedController | None = None
    info: dict = dataclasses.field(default_factory=dict)

    @property
    def order(self) -> int:
        """States of the full-order controller (``n``)."""
        return self.Ak.shape[0]

    def controller(self, reduced: bool = False, *, measured_without_feedthrough: bool = False):
        """``(Ak, Bk, Ck, Dk)`` of the full (or the reduced) controller; with
        ``measured_without_feedthrough`` the controller of ``y0 = y - D22 u``."""
        if reduced:
            if self.reduced is None:
                raise ValueError("this design has no reduced controller: pass order=k to "
                                 "hinf_output_feedback")
            r = self.reduced
            return r.controller_y0 if measured_without_feedthrough else (r.Ak, r.Bk, r.Ck, r.Dk)
        if measured_without_feedthrough:
            return self.controller_y0
        return self.Ak, self.Bk, self.Ck, self.Dk

    def closed_loop(self, reduced: bool = False, *, peak: bool = False):
        """:func:`closed_loop` of the plant with this design's controller."""
        return closed_loop(self.plant, self.controller(reduced), peak=peak)

    def to_dict(self) -> dict:
        """JSON-friendly summary (controller matrices, gammas, checks, solver)."""
        out = {"name": self.name, "structure": "dynamic_output_feedback",
               "controller": {k: np.asarray(getattr(self, k)).tolist()
                              for k in ("Ak", "Bk", "Ck", "Dk")},
               "certified": dict(self.certified), "verified": dict(self.verified),
               "gamma_min": self.gamma_min,
               "solver": {"name": self.certificate.solver, "status": self.certificate.status,
                          "seconds": self.certificate.seconds,
                          "iterations": self.certificate.iterations}}
        if self.reduced is not None:
            out["reduced"] = {"order": self.reduced.order,
                              "verified_norm": self.reduced.verified_norm,
                              "hankel_singular_values":
                                  self.reduced.hankel_singular_values.tolist()}
        return out


# --------------------------------------------------------------------------------------
# the LMI problem


def _bm(rows):
    """``cp.bmat`` or ``np.block`` (the builder is called with both)."""
    if any(isinstance(b, cp.Expression) for row in rows for b in row):
        return cp.bmat(rows)
    return np.block([[np.asarray(b, dtype=float) for b in row] for row in rows])


def _build_problem(S, *, g_fixed, peaks, rho, region, dhat_zero, rel_margin, conditioning):
    """``LMIProblem`` on the scaled matrices ``S`` (see the module docstring).

    ``g_fixed``: ``None`` (minimise ``g``) or the gamma to certify; ``peaks``: scaled peak
    rows ``(C3q~, D32q~) / b~_q`` as a list; ``region``: scaled :class:`PoleRegion` or
    ``None``; ``conditioning``: ``None`` or ``R`` (maximise ``t`` in ``[[Y, tI], [tI, X]]
    >= 0`` with ``X, Y <= R I``).
    """
    A, B1, B2, C1, C2, D11, D12, D21 = (S[k] for k in
                                        ("A", "B1", "B2", "C1", "C2", "D11", "D12", "D21"))
    n, nw = B1.shape
    nu, nz, ny = B2.shape[1], C1.shape[0], C2.shape[0]
    c = math.sqrt(rho)
    V = {"X": cp.Variable((n, n), symmetric=True, name="X"),
         "Y": cp.Variable((n, n), symmetric=True, name="Y"),
         "Ah": cp.Variable((n, n), name="Ahat"), "Bh": cp.Variable((n, ny), name="Bhat"),
         "Ch": cp.Variable((nu, n), name="Chat")}
    if not dhat_zero:
        V["Dh"] = cp.Variable((nu, ny), name="Dhat")
    if g_fixed is None:
        V["g"] = cp.Variable(name="g")
    if conditioning is not None:
        V["t"] = cp.Variable(name="t")
    I = eye(n)

    def build(v):
        X, Y, Ah, Bh, Ch = v["X"], v["Y"], v["Ah"], v["Bh"], v["Ch"]
        Dh = v["Dh"] if "Dh" in v else np.zeros((nu, ny))
        g = v["g"] if g_fixed is None else g_fixed
        AY = A @ Y + B2 @ Ch
        AD = A + B2 @ Dh @ C2
        XA = X @ A + Bh @ C2
        blocks = {
            "hinf": sym_bmat([
                [sym(AY), Ah.T + AD, B1 + B2 @ Dh @ D21, (C1 @ Y + D12 @ Ch).T],
                [None, sym(XA), X @ B1 + Bh @ D21, (C1 + D12 @ Dh @ C2).T],
                [None, None, -g * eye(nw), (D11 + D12 @ Dh @ D21).T],
                [None, None, None, -g * eye(nz)]]),
            "P>0": -sym_bmat([[Y, I], [None, X]]),
        }
        PY = _bm([[Y, I], [I, X]])
        AA = _bm([[AY, AD], [Ah, XA]])
        for q, (name, C3q, D32q) in enumerate(peaks):
            row = _bm([[C3q @ Y + D32q @ Ch, C3q + D32q @ Dh @ C2]])
            blocks[f"peak[{name}]"] = sym_bmat([[-g * eye(1), c * row], [None, -PY]])
        if region is not None:
            if region.alpha is not None:
                blocks["decay"] = sym_bmat([[sym(AY) + 2 * region.alpha * Y,
                                             Ah.T + AD + 2 * region.alpha * I],
                                            [None, sym(XA) + 2 * region.alpha * X]])
            if region.radius is not None:
                blocks["disk"] = sym_bmat([[-region.radius * PY, region.center * PY + AA.T],
                                           [None, -region.radius * PY]])
            if region.damping is not None:
                th = math.acos(region.damping)
                sA = sym_bmat([[sym(AY), Ah.T + AD], [None, sym(XA)]])
                blocks["sector"] = sym_bmat([[math.sin(th) * sA, math.cos(th) * (AA.T - AA)],
                                             [None, math.sin(th) * sA]])
        return blocks

    def constraints(v):
        if conditioning is None:
            return []
        R = conditioning
        return [v["X"] << R * np.eye(n), v["Y"] << R * np.eye(n),
                cp.bmat([[v["Y"], v["t"] * np.eye(n)], [v["t"] * np.eye(n), v["X"]]]) >> 0]

    if conditioning is not None:
        objective = lambda v: -v["t"]  # noqa: E731
    elif g_fixed is None:
        objective = lambda v: v["g"]  # noqa: E731
    else:
        objective = None
    return LMIProblem(
        variables=V, build=build, objective=objective, constraints=constraints,
        bounds=lambda p: {"hinf_gamma": float(p["g"]) if "g" in p else float(g_fixed)},
        rel_margin=rel_margin)


def _reconstruct(S, p, dhat_zero):
    """Scaled controller ``(Ak, Bk, Ck, Dk)`` from the LMI point ``p``; ``cond(I - X Y)``."""
    A, B2, C2 = S["A"], S["B2"], S["C2"]
    X, Y, Ah, Bh, Ch = p["X"], p["Y"], p["Ah"], p["Bh"], p["Ch"]
    n = A.shape[0]
    Dk = np.zeros((B2.shape[1], C2.shape[0])) if dhat_zero else p["Dh"]
    U, s, Vt = np.linalg.svd(np.eye(n) - X @ Y)
    if s[-1] <= 1e-14 * s[0]:
        raise SynthesisError("I - X Y is singular: the controller cannot be reconstructed "
                             "(the certificate requires [[Y, I], [I, X]] > 0 strictly; "
                             "raise suboptimality)")
    M, N = U * np.sqrt(s), Vt.T * np.sqrt(s)
    Ck = np.linalg.solve(N, (Ch - Dk @ C2 @ Y).T).T
    Bk = np.linalg.solve(M, Bh - X @ B2 @ Dk)
    inner = Ah - X @ (A + B2 @ Dk @ C2) @ Y - M @ Bk @ C2 @ Y - X @ B2 @ Ck @ N.T
    Ak = np.linalg.solve(M, np.linalg.solve(N, inner.T).T)
    return (Ak, Bk, Ck, Dk), float(s[0] / s[-1])


def _check_options(gp, gamma, rho, peak_outputs, peak_bounds, pole_region, order,
                   suboptimality, scaling, solver_options, condition, name):
    if not isinstance(gp, GeneralizedPlant):
        raise TypeError(f"gp must be a GeneralizedPlant (GeneralizedPlant.from_arrays or "
                        f".from_linear_plant), got {type(gp).__name__}")
    if not isinstance(condition, (bool, np.bool_)):
        raise TypeError(f"condition must be True or False, got {condition!r}")
    if not isinstance(name, str):
        raise TypeError(f"name must be a string, got {type(name).__name__} {name!r}")
    if gamma is not None:
        gamma = _positive("gamma", gamma, unit="(units of z per unit w)")
    rho = _positive("rho", rho, unit="(energy level of the peak constraints)")
    suboptimality = _positive("suboptimality", suboptimality, hi=1.0)
    if suboptimality < 1e-6:
        raise ValueError(f"suboptimality = {suboptimality!r} is out of range: it must lie in "
                         "[1e-6, 1) (the certified gamma is (1 + suboptimality) gamma_min)")
    if peak_outputs is None:
        peaks = [i for i in range(gp.npk) if np.isfinite(gp.peak_bounds[i])]
    else:
        peaks = ([] if len(peak_outputs) == 0 else
                 _selection("peak_outputs", peak_outputs, gp.peak_names, "peak output"))
    if peak_bounds is not None and not isinstance(peak_bounds, Mapping):
        raise TypeError(f"peak_bounds must be a mapping {{peak output name: bound}}, got "
                        f"{type(peak_bounds).__name__}")
    over = dict(peak_bounds or {})
    by_row = {}
    for key, val in over.items():
        i = _index("peak_bounds", key, gp.peak_names, "peak output")
        if i not in peaks:
            raise ValueError(f"peak_bounds key {key!r} is not among the peak outputs "
                             f"{[gp.peak_names[j] for j in peaks]}")
        by_row[i] = _positive(f"peak_bounds[{key!r}]", val)
    bounds = []
    for i in peaks:
        b = by_row.get(i, float(gp.peak_bounds[i]))
        if not (np.isfinite(b) and b > 0):
            raise ValueError(f"peak output {gp.peak_names[i]!r} has bound {b}: give a positive "
                             "finite bound in peak_bounds")
        if np.any(gp.D31[i] != 0):
            raise ValueError(f"peak output {gp.peak_names[i]!r} depends on w directly "
                             "(D31 row != 0): its energy-to-peak gain would be unbounded")
        bounds.append(b)
    if pole_region is not None and not isinstance(pole_region, PoleRegion):
        if isinstance(pole_region, Mapping):
            pole_region = PoleRegion(**pole_region)
        else:
            raise TypeError(f"pole_region must be a PoleRegion (or a dict of its fields), got "
                            f"{type(pole_region).__name__}")
    if order is not None:
        if isinstance(order, (bool, np.bool_)) or not isinstance(order, (int, np.integer)):
            raise TypeError(f"order must be an int in [0, {gp.n}], got {order!r}")
        if not 0 <= int(order) <= gp.n:
            raise ValueError(f"order = {order} is out of range: it must lie in [0, {gp.n}] "
                             "(the full-order controller has n states)")
        order = int(order)
    if scaling is not None:
        if not isinstance(scaling, OutputFeedbackScaling):
            raise TypeError("scaling must be an OutputFeedbackScaling or None, got "
                            f"{type(scaling).__name__}")
        scaling.check(gp)
    if solver_options is not None and not isinstance(solver_options, Mapping):
        raise TypeError("solver_options must be a mapping of jaxsusp.synthesis.lmi.solve "
                        "keywords")
    return gamma, rho, peaks, np.asarray(bounds, float), pole_region, order, suboptimality


# --------------------------------------------------------------------------------------
# public entry point


def hinf_output_feedback(gp: GeneralizedPlant, *, gamma: float | None = None,
                         peak_outputs: Sequence | None = None,
                         peak_bounds: Mapping | None = None, rho: float = 1.0,
                         pole_region: PoleRegion | Mapping | None = None,
                         order: int | None = None, suboptimality: float = 5e-3,
                         condition: bool = True, scaling: OutputFeedbackScaling | None = None,
                         rel_margin: float = 1e-6, solver_options: Mapping | None = None,
                         name: str = "hinf_output_feedback") -> OutputFeedbackDesign:
    """Full-order dynamic output-feedback H-inf controller by LMIs (module docstring).

    **Arguments:**

    - ``gp``: the :class:`GeneralizedPlant` (``n`` states, ``nu`` controls, ``ny``
      measurements).
    - ``gamma``: certify this bound (a feasibility problem) instead of minimising it; ``> 0``.
    - ``peak_outputs``: names (or indices) among ``gp.peak_names`` to bound in peak
      (default: every peak output with a finite bound; ``()``: none).
    - ``peak_bounds``: ``{name: bound}`` overriding ``gp.peak_bounds`` (units of the output).
    - ``rho``: energy level of the peak constraints (``> 0``; as in
      :mod:`jaxsusp.synthesis.hinf`: ``|zp_q| < b_q`` for ``||w||_2^2 < rho / gamma^2``).
    - ``pole_region``: a :class:`PoleRegion` (or a dict of its fields) for every closed-loop
      pole.
    - ``order``: ``None`` (full order ``n``) or an int in ``[0, n]``: also return a
      balanced-truncation controller of that order (``design.reduced``), verified, not
      certified.
    - ``suboptimality``: in ``[1e-6, 1)``; the certified gamma is ``(1 + suboptimality)
      gamma_min`` (the conditioning stage needs the room).
    - ``condition``: run the conditioning stage (``False``: return the stage-1 optimum, whose
      controller is typically very fast and ill-conditioned).
    - ``scaling``: an :class:`OutputFeedbackScaling` (default :meth:`OutputFeedbackScaling.auto`).
    - ``rel_margin``: strictness of every LMI (:class:`~jaxsusp.synthesis.lmi.LMIProblem`).
    - ``solver_options``: keywords for :func:`~jaxsusp.synthesis.lmi.solve`.

    **Returns:** an :class:`OutputFeedbackDesign`.

    **Raises:**

    - ``TypeError`` / ``ValueError`` naming the argument, before any solve: a bad plant,
      ``gamma``, ``rho``, ``suboptimality``, ``order``, unknown peak outputs or bounds, a peak
      output with ``D31 != 0``, an empty pole region.
    - :class:`~jaxsusp.synthesis.lmi.SynthesisError`: the LMIs are infeasible (no controller
      reaches ``gamma``, the peak bounds or the pole region), the solver fails or is
      inaccurate, or an independent check of the reconstructed closed loop fails (not
      Hurwitz, norm above ``gamma``, a peak gain above its bound, a pole outside the region,
      a reduced controller that does not stabilise).
    """
    gamma, rho, peaks, bounds, region, order, subopt = _check_options(
        gp, gamma, rho, peak_outputs, peak_bounds, pole_region, order, suboptimality, scaling,
        solver_options, condition, name)
    sc = scaling if scaling is not None else OutputFeedbackScaling.auto(gp)
    S = sc.apply(gp)
    r = math.sqrt(sc.omega)
    # peak rows in units where the bound is b / sqrt(omega), divided by that bound
    peak_rows = [(gp.peak_names[i], S["C3"][[i]] * r / b, S["D32"][[i]] * r / b)
                 for i, b in zip(peaks, bounds)]
    dhat_zero = bool(peaks) and bool(np.any(gp.D32[peaks] != 0)) and bool(np.any(gp.D21 != 0))
    region_s = None if region is None else region.scaled(sc.omega)
    opts = dict(solver_options or {})
    common = dict(peaks=peak_rows, rho=rho, region=region_s, dhat_zero=dhat_zero)
    notes, seconds = [], []

    def attempt(g_fixed, conditioning, **extra):
        out = solve(_build_problem(S, g_fixed=g_fixed, rel_margin=rel_margin,
                                   conditioning=conditioning, **common), **{**opts, **extra})
        seconds.append(out[1].seconds)
        return out

    # stage 1: minimise gamma (or find a point at the given gamma)
    try:
        p1, cert1 = attempt(gamma, None)
    except SynthesisError as err:
        if "infeasible" in str(err):
            what = (f"gamma = {gamma:g} is not attainable" if gamma is not None
                    else "no stabilising controller meets the constraints")
            raise SynthesisError(f"hinf_output_feedback: the LMIs are infeasible ({what}; "
                                 f"peak outputs {[q[0] for q in peak_rows]}, pole region "
                                 f"{region}): {err}") from err
        if gamma is not None or not condition:
            raise SynthesisError(f"hinf_output_feedback: the stage-1 solve failed: {err}") \
                from err
        # the optimum of a nearly singular problem can miss the strict check by a hair;
        # only its value is needed, as the target of the conditioning stage
        try:
            p1, _ = attempt(None, None, verify_tol=1e-6)
        except SynthesisError as err2:
            raise SynthesisError(f"hinf_output_feedback: minimising gamma failed ({err}); "
                                 f"retried with verify_tol = 1e-6: {err2}") from err2
        cert1 = None
        notes.append(f"stage-1 point not strictly verified ({err}); its gamma is the target")
    gamma_min = None if gamma is not None else float(p1["g"])
    g_cert = gamma if gamma is not None else gamma_min * (1 + subopt)
    point, cert = p1, cert1

    # stage 2: condition I - X Y at the fixed gamma
    if condition:
        R = 10.0 * max(1.0, float(np.linalg.norm(p1["X"], 2)),
                       float(np.linalg.norm(p1["Y"], 2)))
        try:
            point, cert = attempt(g_cert, R)
        except SynthesisError as err:
            notes.append(f"conditioning stage failed ({err})")
            if gamma is None:
                try:
                    point, cert = attempt(g_cert, None)
                    notes.append("plain feasibility point at the certified gamma used")
                except SynthesisError as err2:
                    raise SynthesisError(
                        f"hinf_output_feedback: no verified point at gamma = {g_cert:.6g} = "
                        f"(1 + {subopt:g}) gamma_min ({'; '.join(notes)}; then {err2}): the "
                        "problem is nearly singular; raise suboptimality or give gamma") \
                        from err2
    elif gamma is None:
        g_cert = gamma_min  # stage 1's own point, certified at its optimum

    # reconstruction, D22 loop shift, independent checks
    K_s, cond_w = _reconstruct(S, point, dhat_zero)
    K0 = sc.controller_to_physical(*K_s)
    K = loop_shift(K0, gp.D22)
    verified = _verify(gp, K, g_cert, peaks, bounds, rho, region)
    certified: dict[str, Any] = {"hinf_gamma": float(g_cert)}
    if peaks:
        names = [gp.peak_names[i] for i in peaks]
        certified.update(rho=rho, peak_bounds=dict(zip(names, bounds.tolist())),
                         energy_to_peak_bound=dict(zip(
                             names, (g_cert * bounds / math.sqrt(rho)).tolist())))
    if region is not None:
        certified["pole_region"] = dataclasses.asdict(region)
    reduced = None
    if order is not None:
        reduced = _reduce(gp, K_s, sc, order)
    return OutputFeedbackDesign(
        name=name, Ak=K[0], Bk=K[1], Ck=K[2], Dk=K[3], controller_y0=K0, gamma=float(g_cert),
        gamma_min=gamma_min, verified_norm=verified["hinf_norm"], certificate=cert,
        certified=certified, verified=verified, plant=gp, scaling=sc, reduced=reduced,
        info={"cond_I_minus_XY": cond_w, "strictly_proper": dhat_zero,
              "seconds": float(sum(seconds)), "n_solves": len(seconds),
              "iterations": cert.iterations, "max_lmi_eig": cert.max_lmi_eig,
              "n_lmi_blocks": len(cert.blocks), "notes": notes})


def _verify(gp, K, gamma, peaks, bounds, rho, region) -> dict:
    """Independent checks of the closed loop (no LMI): raises SynthesisError on failure."""
    Acl, Bcl, Ccl, Dcl = closed_loop(gp, K)
    poles = np.linalg.eigvals(Acl)
    if not analysis.is_hurwitz(Acl):
        raise SynthesisError("the reconstructed closed loop is not Hurwitz (spectral abscissa "
                             f"{poles.real.max():.4g} 1/s) despite a verified certificate: "
                             "reconstruction lost accuracy (cond(I - X Y) too large)")
    norm = analysis.hinf_norm(Acl, Bcl, Ccl, Dcl)
    if not norm <= gamma * (1 + NORM_RTOL):
        raise SynthesisError(f"the reconstructed closed loop has ||T_zw||_inf = {norm:.8g} > "
                             f"certified gamma = {gamma:.8g} (1 + {NORM_RTOL:g}): "
                             "reconstruction lost accuracy")
    out = {"hinf_norm": float(norm), "max_real_pole": float(poles.real.max()),
           "max_abs_pole": float(np.abs(poles).max())}
    if peaks:
        A3, B3, C3, D3 = closed_loop(gp, K, peak=True)
        C3, D3 = C3[peaks], D3[peaks]
        if np.any(np.abs(D3) > 1e-12 * max(1.0, float(np.abs(C3).max()))):
            raise SynthesisError("a peak output has a feedthrough from w in the closed loop")
        e2p = analysis.energy_to_peak(A3, B3, C3)
        lim = gamma * bounds / math.sqrt(rho)
        if np.any(e2p > lim * (1 + NORM_RTOL)):
            bad = [f"{gp.peak_names[i]}: {e:.6g} > {b:.6g}"
                   for i, e, b in zip(peaks, e2p, lim) if e > b * (1 + NORM_RTOL)]
            raise SynthesisError("energy-to-peak gain above the certified bound: " +
                                 "; ".join(bad))
        out["energy_to_peak"] = dict(zip([gp.peak_names[i] for i in peaks], e2p.tolist()))
    if region is not None:
        inside = region.contains(poles)
        if not np.all(inside):
            raise SynthesisError(f"closed-loop poles {poles[~inside]} lie outside the pole "
                                 f"region {region} despite a verified certificate")
        out["poles_in_region"] = True
    return out


def _reduce(gp, K_s, sc, order) -> ReducedController:
    """Balanced truncation of the scaled ``y0`` controller, then loop shift and checks."""
    try:
        Kr_s, hsv = balanced_truncation(K_s, order)
    except ValueError as err:
        raise SynthesisError(f"order reduction to {order} states failed: {err}") from err
    K0r = sc.controller_to_physical(*Kr_s)
    Kr = loop_shift(K0r, gp.D22)
    Acl, Bcl, Ccl, Dcl = closed_loop(gp, Kr)
    poles = np.linalg.eigvals(Acl)
    if not analysis.is_hurwitz(Acl):
        raise SynthesisError(f"the order-{order} controller does not stabilise the plant "
                             f"(closed-loop spectral abscissa {poles.real.max():.4g} 1/s); "
                             "keep more states")
    return ReducedController(Ak=Kr[0], Bk=Kr[1], Ck=Kr[2], Dk=Kr[3], controller_y0=K0r,
                             order=order, hankel_singular_values=hsv,
                             verified_norm=float(analysis.hinf_norm(Acl, Bcl, Ccl, Dcl)),
                             closed_loop_poles=poles)
