"""Robust guaranteed-cost control of the state-delayed bicycle model (seed 004, Jin et al. 2015).

Plant (Jin et al., Eq. 7), ``x = [beta, r]`` (rad, rad/s), ``u = delta_f`` (rad)::

    x' = (A + Aa Ne) x + (Ad + Ad~ Ne) x(t - tau) + (B + Bu Ne) u,     |Ne(t)| <= 1

and the memoryless law ``u = K x`` with ``K = W Z^-1`` (rad per rad, rad per rad/s).

- :func:`rgcsc` -- Theorem 1 (the 19x19 LMI (13)) inside Theorem 2 (``min alpha + tr(M)``):
  the robust guaranteed-cost *state-delayed* controller. Delay independent: ``tau`` enters
  only the cost bound ``J <= phi0' Z^-1 phi0 + int_{-tau}^0 phi' H^-1 phi``.
- :func:`rgcc` -- the delay-free baseline (Eq. 27): rows/columns of ``H``, ``Ad``, ``Ad~``
  and ``eps2`` dropped, ``min alpha``; its bound holds for ``x' = (A + Aa Ne) x + (B + Bu Ne) u``
  only, not for the delayed plant.
- :func:`lateral_data`: the numpy matrices of a :func:`jaxsusp.plants.bicycle_lateral` pair.
- :func:`cost_bound`: the exact bound of a design for a constant initial function.

Both problems are posed with :mod:`jaxsusp.synthesis.lmi` builders (named ``cp.bmat`` blocks, every
block re-verified in float64 by :meth:`Certificate.verify`).

Scaling. The data are O(1)..O(100) in SI units and need no state scaling; a state scaling
would in fact change the answer: Lemma 1 treats ``Na = Ne I2`` as a full 2x2 block with
``||Na|| <= 1``, a relaxation that is not invariant under ``x = T x~`` (at 30 km/h, ``Q = I``,
``R = 1`` a scaling by ``phi0`` raised the optimal bound from 5.4e-4 to 1.8e-3), so the
problem is solved in the paper's SI coordinates. What does need scaling is the objective: the
optimal costs are 1e-4..1e-1 and the optimum is flat in ``K``, so at Clarabel's 1e-7 gap the
gains wandered by 10-20 % between tolerances (the reference R = 1 gains in
docs/reproduction.md are such a point). The
objective is divided by ``J0 = 0.1 s * phi0' Q phi0`` (``objective_scale``), after which the
optimal cost agrees to 6 digits for scalings 1e3..1e4 and the gains to ~1e-3.

What a certificate covers: the cost bound ``J <= cost_bound`` for the stated constant
initial function ``phi0`` and robust stability (delay independent for :func:`rgcsc`). These
designs have no disturbance input and no peak (energy-to-peak) constraint, so there is no
disturbance energy to report: ``certified`` has no ``disturbance_energy``, ``peak_active``
or ``peak_margin`` (unlike :mod:`jaxsusp.synthesis.hinf`, :mod:`jaxsusp.synthesis.nonfragile`
and :mod:`jaxsusp.synthesis.delay_mixed`), and nothing bounds a peak of ``beta``, ``r`` or
``delta_f`` along a manoeuvre.

Units: ``Q`` weights ``[rad^2, (rad/s)^2]`` (1/s integrand), ``R`` weights ``rad^2``, ``tau``
[s], ``phi0`` ``[rad, rad/s]``; the costs ``J`` are in ``rad^2 s`` for ``Q = I, R = 1``.
"""
from __future__ import annotations

import time

import cvxpy as cp
import numpy as np

from jaxsusp.synthesis.lmi import Design, LMIProblem, SynthesisError, eye, solve, sym, sym_bmat

__all__ = ["lateral_data", "rgcsc", "rgcc", "cost_bound", "closed_loop_corners",
           "check_weights", "delay_independent_lmi_feasible", "PHI0", "SynthesisError"]

PHI0 = np.array([0.02, 0.1])
"""Initial function of the cost (assumed, see docs/reproduction.md): constant
``[beta, r] = [0.02 rad, 0.1 rad/s]`` on ``[-tau, 0]``."""


# --------------------------------------------------------------------------------------
# data and validation


def check_matrix(name, X, shape):
    """``X`` as a float array of exactly ``shape``, finite; else ``ValueError`` naming ``name``."""
    X = np.asarray(X, dtype=float)
    if X.shape != shape:
        raise ValueError(f"{name} must have shape {shape}, got {X.shape}")
    if not np.all(np.isfinite(X)):
        raise ValueError(f"{name} must be finite")
    return X


def check_weights(Q, R, n: int = 2, m: int = 1):
    """Validated ``(Q (n, n), R (m, m))``: symmetric positive definite, finite.

    Raises ``ValueError`` naming the weight (a negative ``R`` or an indefinite ``Q`` makes the
    cost meaningless and the Schur blocks ``-Q^-1``, ``-R^-1`` undefined).
    """
    Q = np.atleast_2d(np.asarray(Q, dtype=float))
    R = np.atleast_2d(np.asarray(R, dtype=float))
    for name, X, k in (("Q", Q, n), ("R", R, m)):
        if X.shape != (k, k):
            raise ValueError(f"{name} must have shape {(k, k)}, got {X.shape}")
        if not np.all(np.isfinite(X)):
            raise ValueError(f"{name} must be finite, got {X.tolist()}")
        if np.max(np.abs(X - X.T)) > 1e-12 * max(1.0, np.max(np.abs(X))):
            raise ValueError(f"{name} must be symmetric, got {X.tolist()}")
        lam = np.linalg.eigvalsh(0.5 * (X + X.T))
        if lam[0] <= 0:
            raise ValueError(f"{name} must be positive definite (smallest eigenvalue "
                             f"{lam[0]:.3g} <= 0), got {X.tolist()}")
    return 0.5 * (Q + Q.T), 0.5 * (R + R.T)


def lateral_data(plant, unc) -> dict[str, np.ndarray]:
    """Numpy matrices of an unbatched ``bicycle_lateral`` plant and its uncertainty.

    Returns ``A (2, 2)``, ``Ad (2, 2)``, ``B (2, 1)``, ``Aa (2, 2)``, ``Adt (2, 2)`` (the
    paper's second "Ad", the delay-uncertainty direction), ``Bu (2, 1)``, SI units.
    """
    if plant.A_d is None:
        raise ValueError("plant has no A_d: build it with jaxsusp.plants.bicycle_lateral")
    if np.ndim(plant.A) != 2:
        raise ValueError(f"one plant at a time (batch shape {np.shape(plant.A)[:-2]})")
    return {"A": np.asarray(plant.A, float), "Ad": np.asarray(plant.A_d, float),
            "B": np.asarray(plant.B_u, float), "Aa": np.asarray(unc.Aa, float),
            "Adt": np.asarray(unc.Ad_tilde, float), "Bu": np.asarray(unc.Bu_tilde, float)}


def _check_data(A, Ad, B, Aa, Adt, Bu):
    n = np.asarray(A).shape[0]
    A = check_matrix("A", A, (n, n))
    Aa = check_matrix("Aa", Aa, (n, n))
    B = check_matrix("B", B, (n, np.asarray(B).reshape(n, -1).shape[1]))
    m = B.shape[1]
    Bu = check_matrix("Bu", Bu, (n, m))
    Ad = None if Ad is None else check_matrix("Ad", Ad, (n, n))
    Adt = None if Adt is None else check_matrix("Adt", Adt, (n, n))
    return A, Ad, B, Aa, Adt, Bu


def _check_phi_tau(phi0, tau, n):
    phi0 = check_matrix("phi0", np.asarray(phi0, float).reshape(-1), (n,))
    if isinstance(tau, (bool, np.bool_)):
        raise TypeError(f"tau must be a number of seconds >= 0, not a bool ({tau!r})")
    tau = float(tau)
    if not np.isfinite(tau) or tau < 0:
        raise ValueError(f"tau must be finite and >= 0 s, got {tau!r}")
    return phi0, tau


def _objective_scale(Q, phi0, objective_scale):
    """``1 / J0`` with ``J0 = 0.1 s * phi0' Q phi0`` unless given: puts the optimum at O(1)."""
    if objective_scale is not None:
        c = float(objective_scale)
        if not np.isfinite(c) or c <= 0:
            raise ValueError(f"objective_scale must be > 0, got {objective_scale!r}")
        return c
    J0 = 0.1 * float(phi0 @ Q @ phi0)
    return 1.0 / J0 if J0 > 0 else 1.0


# --------------------------------------------------------------------------------------
# Theorem 1 / 2 (RGCSC) and the delay-free baseline (RGCC)


def lmi13_builder(d, Qi, Ri, K=None):
    """Builder of Theorem 1's LMI (13) (19x19 for n = 2, m = 1) plus Theorem 2's two cost
    blocks. ``d``: the data dict (``A``, ``Ad``, ``B``, ``Aa``, ``Adt``, ``Bu`` SI, ``phi0``
    ``(n,)``, ``N`` ``(n, 1)``); ``Qi = Q^-1``, ``Ri = R^-1``. With ``K`` ``(m, n)`` given the
    gain is fixed (``W = K Z``, still linear in ``Z``: the analysis form of
    :mod:`jaxsusp.synthesis.fixed_gain`); else ``W`` is a variable."""
    A, Ad, B, Aa, Adt, Bu = (d[k] for k in ("A", "Ad", "B", "Aa", "Adt", "Bu"))
    phi, N = d["phi0"][:, None], d["N"]
    n, m = B.shape
    In, Im = eye(n), eye(m)

    def build(v):
        Z, H = v["Z"], v["H"]
        W = v["W"] if K is None else K @ Z
        e1, e2, e3 = v["e1"], v["e2"], v["e3"]
        Xi = sym(A @ Z + B @ W)
        # block rows: x, x(t-tau), [Aa|Lam_a Z] (eps1), [Ad~|Lam_d H] (eps2), [Bu|Lam_u W]
        # (eps3), then the Schur complements Z Q Z, W'RW and Z H^-1 Z (the S term of V).
        lmi = sym_bmat([
            # x      x_tau   e1 Aa     e2 Ad~     Lam_a Z  Lam_d H  e3 Bu     Lam_u W  Q^-1    R^-1   H
            [Xi,     Ad @ H, e1 * Aa,  e2 * Adt,  Z,       None,    e3 * Bu,  W.T,     Z,      W.T,   Z],
            [None,   -H,     None,     None,      None,    H,       None,     None,    None,   None,  None],
            [None,   None,   -e1 * In, None,      None,    None,    None,     None,    None,   None,  None],
            [None,   None,   None,     -e2 * In,  None,    None,    None,     None,    None,   None,  None],
            [None,   None,   None,     None,      -e1 * In, None,   None,     None,    None,   None,  None],
            [None,   None,   None,     None,      None,    -e2 * In, None,    None,    None,   None,  None],
            [None,   None,   None,     None,      None,    None,    -e3 * Im, None,    None,   None,  None],
            [None,   None,   None,     None,      None,    None,    None,     -e3 * Im, None,  None,  None],
            [None,   None,   None,     None,      None,    None,    None,     None,    -Qi,    None,  None],
            [None,   None,   None,     None,      None,    None,    None,     None,    None,   -Ri,   None],
            [None,   None,   None,     None,      None,    None,    None,     None,    None,   None,  -H],
        ])
        return {
            "thm1_lmi13": lmi,
            # alpha >= phi0' Z^-1 phi0 and M >= N' H^-1 N (Theorem 2)
            "alpha_phi0": sym_bmat([[-v["alpha"] * eye(1), phi.T], [None, -Z]]),
            "M_N": sym_bmat([[-v["M"], N.T], [None, -H]]),
        }

    return build


def lmi27_builder(d, Qi, Ri, K=None):
    """Builder of the delay-free RGCC LMI (Eq. 27) and its cost block (arguments as
    :func:`lmi13_builder`; ``K`` fixes the gain)."""
    A, B, Aa, Bu = (d[k] for k in ("A", "B", "Aa", "Bu"))
    phi = d["phi0"][:, None]
    n, m = B.shape
    In, Im = eye(n), eye(m)

    def build(v):
        Z, e1, e3 = v["Z"], v["e1"], v["e3"]
        W = v["W"] if K is None else K @ Z
        Xi = sym(A @ Z + B @ W)
        lmi = sym_bmat([
            # x      e1 Aa     Lam_a Z   e3 Bu     Lam_u W   Q^-1   R^-1
            [Xi,     e1 * Aa,  Z,        e3 * Bu,  W.T,      Z,     W.T],
            [None,   -e1 * In, None,     None,     None,     None,  None],
            [None,   None,     -e1 * In, None,     None,     None,  None],
            [None,   None,     None,     -e3 * Im, None,     None,  None],
            [None,   None,     None,     None,     -e3 * Im, None,  None],
            [None,   None,     None,     None,     None,     -Qi,   None],
            [None,   None,     None,     None,     None,     None,  -Ri],
        ])
        return {"rgcc_lmi27": lmi,
                "alpha_phi0": sym_bmat([[-v["alpha"] * eye(1), phi.T], [None, -Z]])}

    return build


def _data(A, Ad, B, Aa, Adt, Bu, Q, R, phi0, tau):
    """The builders' data dict (SI units) and ``Q^-1``, ``R^-1``."""
    d = {"A": A, "Ad": Ad, "Aa": Aa, "Adt": Adt, "B": B, "Bu": Bu, "phi0": phi0,
         "N": np.sqrt(tau) * phi0[:, None]}  # int_{-tau}^0 phi phi' = tau phi0 phi0' = N N'
    return d, np.linalg.inv(Q), np.linalg.inv(R)


def _finish(point, cert, *, name, seconds):
    Z, W = point["Z"], point["W"]
    K = np.linalg.solve(Z.T, W.T).T                     # K = W Z^-1 (SI units)
    info = {"Z": Z.tolist(), "W": W.tolist(), "wall_seconds": seconds,
            "eps": {k: float(point[k]) for k in ("e1", "e2", "e3") if k in point},
            "solver_notes": cert.notes}
    if "H" in point:
        info["H"] = point["H"].tolist()
    return Design(name=name, structure="state_feedback", gain=K, certified=dict(cert.bounds),
                  certificate=cert, info=info)


def rgcsc(A, Ad, B, Aa, Adt, Bu, *, Q, R, phi0=PHI0, tau: float = 0.08, vx: float | None = None,
          name: str = "rgcsc", objective_scale: float | None = None,
          rel_margin: float = 1e-7) -> Design:
    """Theorem 2 of seed 004: ``min alpha + tr(M)`` subject to LMI (13) and the cost blocks.

    Args (SI units): ``A``, ``Ad``, ``Aa``, ``Adt`` ``(n, n)`` [1/s, 1/s^2 entries]; ``B``,
    ``Bu`` ``(n, m)``; ``Q`` ``(n, n)``, ``R`` ``(m, m)`` positive definite; ``phi0`` ``(n,)``
    constant initial function on ``[-tau, 0]`` [rad, rad/s]; ``tau`` >= 0 [s] (cost bound only:
    the LMI does not contain it); ``vx`` design speed [m/s] (recorded in ``certified``).

    Returns a verified :class:`~jaxsusp.synthesis.lmi.Design`: ``gain`` ``K (m, n)`` with
    ``u = K x``; ``certified`` = ``guaranteed_cost`` (alpha + tr(M)), ``alpha``, ``trace_M``,
    ``cost_bound`` (:func:`cost_bound`, <= guaranteed_cost), ``tau``, ``vx``, ``Q``, ``R``,
    ``phi0``, ``delay_independent: True``. Raises :class:`SynthesisError` when no certified
    solution is found, ``ValueError`` for bad inputs.
    """
    A, Ad, B, Aa, Adt, Bu = _check_data(A, Ad, B, Aa, Adt, Bu)
    if Ad is None or Adt is None:
        raise ValueError("rgcsc needs Ad and Adt (use rgcc for the delay-free design)")
    n, m = B.shape
    Q, R = check_weights(Q, R, n, m)
    phi0, tau = _check_phi_tau(phi0, tau, n)
    if tau == 0:
        raise ValueError("tau must be > 0 for Theorem 2 (the N N' = int phi phi' block)")
    c = _objective_scale(Q, phi0, objective_scale)
    d, Qi, Ri = _data(A, Ad, B, Aa, Adt, Bu, Q, R, phi0, tau)
    V = {"Z": cp.Variable((n, n), symmetric=True), "H": cp.Variable((n, n), symmetric=True),
         "W": cp.Variable((m, n)), "e1": cp.Variable(), "e2": cp.Variable(),
         "e3": cp.Variable(), "alpha": cp.Variable(), "M": cp.Variable((1, 1), symmetric=True)}
    problem = LMIProblem(
        variables=V, build=lmi13_builder(d, Qi, Ri),
        objective=lambda v: c * (v["alpha"] + cp.trace(v["M"])),
        bounds=lambda p: {"guaranteed_cost": float(p["alpha"] + np.trace(p["M"])),
                          "alpha": float(p["alpha"]), "trace_M": float(np.trace(p["M"]))},
        rel_margin=rel_margin)
    t0 = time.perf_counter()
    point, cert = solve(problem)
    des = _finish(point, cert, name=name, seconds=time.perf_counter() - t0)
    Z, H = np.asarray(des.info["Z"]), np.asarray(des.info["H"])
    # tau_bar: the state delay the cost bound is certified for; stability itself is
    # certified for every constant tau >= 0 (tau is absent from LMI (13)).
    des.certified.update(cost_bound=cost_bound(Z, H, phi0, tau), tau=tau, tau_bar=tau,
                         vx=None if vx is None else float(vx), Q=Q.tolist(), R=R.tolist(),
                         phi0=phi0.tolist(), objective_scale=c, delay_independent=True,
                         uncertainty="|Ne(t)| <= 1 on A, Ad, B (norm bounded)")
    return des


def rgcc(A, B, Aa, Bu, *, Q, R, phi0=PHI0, vx: float | None = None, name: str = "rgcc",
         objective_scale: float | None = None, rel_margin: float = 1e-7) -> Design:
    """Delay-free robust guaranteed-cost controller (seed 004's RGCC, Eq. 27): ``min alpha``
    subject to the 7x7-block LMI and ``alpha >= phi0' Z^-1 phi0``.

    Same arguments and units as :func:`rgcsc` without the delay terms. ``certified``:
    ``guaranteed_cost = alpha`` (= ``cost_bound`` for ``x(0) = phi0``), valid for the
    delay-free uncertain plant only (``tau = 0`` recorded); ``vx``, ``Q``, ``R``, ``phi0``.
    """
    A, _, B, Aa, _, Bu = _check_data(A, None, B, Aa, None, Bu)
    n, m = B.shape
    Q, R = check_weights(Q, R, n, m)
    phi0, _ = _check_phi_tau(phi0, 0.0, n)
    c = _objective_scale(Q, phi0, objective_scale)
    d, Qi, Ri = _data(A, None, B, Aa, None, Bu, Q, R, phi0, 0.0)
    V = {"Z": cp.Variable((n, n), symmetric=True), "W": cp.Variable((m, n)),
         "e1": cp.Variable(), "e3": cp.Variable(), "alpha": cp.Variable()}
    problem = LMIProblem(
        variables=V, build=lmi27_builder(d, Qi, Ri), objective=lambda v: c * v["alpha"],
        bounds=lambda p: {"guaranteed_cost": float(p["alpha"]), "alpha": float(p["alpha"]),
                          "trace_M": 0.0},
        rel_margin=rel_margin)
    t0 = time.perf_counter()
    point, cert = solve(problem)
    des = _finish(point, cert, name=name, seconds=time.perf_counter() - t0)
    Z = np.asarray(des.info["Z"])
    des.certified.update(cost_bound=cost_bound(Z, None, phi0, 0.0), tau=0.0, tau_bar=0.0,
                         vx=None if vx is None else float(vx), Q=Q.tolist(), R=R.tolist(),
                         phi0=phi0.tolist(), objective_scale=c, delay_independent=None,
                         uncertainty="|Ne(t)| <= 1 on A, B (norm bounded); delay ignored")
    return des


def delay_independent_lmi_feasible(A, Ad, Aa=None, Adt=None) -> bool:
    """Is the stability part of Theorem 1 feasible for ``x' = (A + Aa Ne) x + (Ad + Ad~ Ne)
    x(t - tau)`` (an open loop, or a closed loop passed as ``A + B K``, ``Aa + Bu K``)?

    The LMI is (13) for a fixed gain (its ``B W`` and ``Bu`` terms folded into ``A`` and
    ``Aa``) with the ``Q``, ``R`` Schur blocks dropped::

        [ Xi  Ad H  e1 Aa  e2 Ad~  Z  0  Z ]
        [ *   -H    0      0       0  H  0 ]    < 0,   Xi = A Z + Z A'
        [ ...  -e1 I, -e2 I, -e1 I, -e2 I, -H ]

    (``Aa = Adt = None``: the nominal condition, uncertainty rows dropped). ``A`` must be
    passed as ``A + B K`` and ``Aa`` as ``Aa + Bu K`` (the norm-bounded form then lumps the
    input uncertainty into the state one, which is exact for ``Nu = Ne``). Homogeneous in
    ``(Z, H, e)``, so ``Z >= I`` normalises it. Feasible means ``x' = A x + Ad x(t - tau)``
    is stable for every constant ``tau`` and every ``|Ne| <= 1`` by the Lyapunov-Krasovskii
    functional of Eq. 16; infeasible means only that this sufficient test fails.

    ``A``, ``Ad``, ``Aa``, ``Adt``: ``(n, n)`` [1/s]. Returns ``True`` iff a verified point
    exists (seed 004 at 100 km/h: nominal open loop feasible, robust open loop infeasible,
    which is why the RGCSC gain does not vanish as ``R`` grows).
    """
    n = np.asarray(A).shape[0]
    A = check_matrix("A", A, (n, n))
    Ad = check_matrix("Ad", Ad, (n, n))
    robust = Aa is not None
    if robust:
        Aa = check_matrix("Aa", Aa, (n, n))
        Adt = check_matrix("Adt", np.zeros((n, n)) if Adt is None else Adt, (n, n))
    In = eye(n)
    V = {"Z": cp.Variable((n, n), symmetric=True), "H": cp.Variable((n, n), symmetric=True)}
    if robust:
        V.update(e1=cp.Variable(), e2=cp.Variable())

    def build(v):
        Z, H = v["Z"], v["H"]
        if not robust:
            return {"di": sym_bmat([[sym(A @ Z), Ad @ H, Z],
                                    [None, -H, None],
                                    [None, None, -H]])}
        e1, e2 = v["e1"], v["e2"]
        return {"di": sym_bmat([
            [sym(A @ Z), Ad @ H, e1 * Aa, e2 * Adt, Z, None, Z],
            [None, -H, None, None, None, H, None],
            [None, None, -e1 * In, None, None, None, None],
            [None, None, None, -e2 * In, None, None, None],
            [None, None, None, None, -e1 * In, None, None],
            [None, None, None, None, None, -e2 * In, None],
            [None, None, None, None, None, None, -H]])}

    problem = LMIProblem(variables=V, build=build, rel_margin=1e-7,
                         constraints=lambda v: [v["Z"] >> np.eye(n)])
    try:
        solve(problem)
    except SynthesisError:
        return False
    return True


def cost_bound(Z, H, phi0, tau) -> float:
    """``phi0' Z^-1 phi0 + tau phi0' H^-1 phi0`` (Eq. 15 for a constant initial function).

    ``Z``, ``H`` ``(n, n)`` in SI units (``H = None``: delay-free, first term only), ``phi0``
    ``(n,)``, ``tau`` [s]. Returns the bound on ``J`` [cost units, rad^2 s for unit weights].
    """
    phi0 = np.asarray(phi0, float).reshape(-1)
    J = float(phi0 @ np.linalg.solve(Z, phi0))
    if H is not None and tau > 0:
        J += float(tau * phi0 @ np.linalg.solve(H, phi0))
    return J


def closed_loop_corners(A, Ad, B, Aa, Adt, Bu, K, corners=(-1.0, 0.0, 1.0)):
    """Closed-loop matrices ``(Ne, A + Aa Ne + (B + Bu Ne) K, Ad + Adt Ne)`` at each corner.

    ``K`` ``(m, n)``; ``Ad``/``Adt`` may be ``None`` (returned ``A_d`` is then zero).
    """
    n = A.shape[0]
    out = []
    for ne in corners:
        Acl = A + ne * Aa + (B + ne * Bu) @ np.atleast_2d(K)
        Adc = np.zeros((n, n)) if Ad is None else Ad + (0 if Adt is None else ne * Adt)
        out.append((float(ne), Acl, Adc))
    return out


