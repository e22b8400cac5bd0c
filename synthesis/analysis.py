"""Independent closed-loop analysis (numpy / scipy only; no LMI, no cvxpy).

These functions check what an LMI certificate claims, by other means:

- :func:`hinf_norm`: H-inf norm by Hamiltonian bisection (Bruinsma-Steinbuch two-step
  iteration, Boyd-Balakrishnan), with a feedthrough ``D``.
- :func:`h2_norm`, :func:`energy_to_peak`: from the controllability gramian.
- :func:`delayed_hinf_norm`: H-inf norm of a state-feedback loop with an input delay, by a
  dense frequency sweep refined around the peak, after checking the delayed loop is stable.
- :func:`delay_crossings`, :func:`delay_margin`, :func:`delay_stable`: exact imaginary-axis
  crossings of ``x' = A x + A_d x(t - tau)`` by the Kronecker-sum / matrix-pencil method.
- :func:`sampled_delay_spectral_radius`: spectral radius of the ZOH-sampled loop with a
  whole-step input delay.

Units: ``A`` in 1/s (and the units its states dictate), frequencies in rad/s, delays and
sample times in s. Every function validates its arrays and raises ``ValueError`` naming the
parameter (wrong shape, NaN / inf entries, a non-Hurwitz ``A`` where a norm needs a stable
system).
"""
from __future__ import annotations

import numpy as np
import scipy.linalg as sl

__all__ = [
    "is_hurwitz", "hinf_norm", "h2_norm", "energy_to_peak", "frequency_response",
    "delayed_hinf_norm", "delay_crossings", "delay_margin", "delay_stable",
    "sampled_delay_spectral_radius", "zoh",
]


# --------------------------------------------------------------------------------------
# validation


def _mat(name, X, rows=None, cols=None) -> np.ndarray:
    try:
        X = np.asarray(X, dtype=float)
    except (TypeError, ValueError):
        raise ValueError(f"{name} must be a real numeric array, got {type(X).__name__}") from None
    if X.ndim == 1 and cols == 1:
        X = X[:, None]
    if X.ndim == 0 and rows in (1, None) and cols in (1, None):
        X = X.reshape(1, 1)
    if X.ndim != 2:
        raise ValueError(f"{name} must be a 2-D array, got shape {X.shape}")
    if rows is not None and X.shape[0] != rows:
        raise ValueError(f"{name} must have {rows} rows, got shape {X.shape}")
    if cols is not None and X.shape[1] != cols:
        raise ValueError(f"{name} must have {cols} columns, got shape {X.shape}")
    if not np.all(np.isfinite(X)):
        raise ValueError(f"{name} has NaN or inf entries")
    return X


def _scalar(name, x, *, positive=False, nonneg=False) -> float:
    if isinstance(x, (bool, np.bool_)):
        raise TypeError(f"{name} must be a real scalar, not a bool ({x!r})")
    try:
        v = float(x)
    except (TypeError, ValueError):
        raise ValueError(f"{name} must be a real scalar, got {x!r}") from None
    if not np.isfinite(v):
        raise ValueError(f"{name} must be finite, got {x!r}")
    if positive and not v > 0:
        raise ValueError(f"{name} must be > 0, got {x!r}")
    if nonneg and not v >= 0:
        raise ValueError(f"{name} must be >= 0, got {x!r}")
    return v


def _abcd(A, B, C, D):
    A = _mat("A", A)
    n = A.shape[0]
    if A.shape != (n, n):
        raise ValueError(f"A must be square, got shape {A.shape}")
    B = _mat("B", B, rows=n)
    C = _mat("C", C, cols=n)
    D = np.zeros((C.shape[0], B.shape[1])) if D is None else _mat("D", D, C.shape[0], B.shape[1])
    return A, B, C, D


def is_hurwitz(A, *, margin: float = 0.0) -> bool:
    """``True`` iff every eigenvalue of ``A`` ``(n, n)`` has real part ``< -margin``."""
    A = _mat("A", A)
    return bool(np.max(np.linalg.eigvals(A).real) < -margin)


def _require_hurwitz(A, what="A"):
    ev = np.linalg.eigvals(A)
    if not np.max(ev.real) < 0:
        raise ValueError(f"{what} is not Hurwitz (spectral abscissa "
                         f"{np.max(ev.real):.4g} 1/s): the norm is infinite or undefined")


# --------------------------------------------------------------------------------------
# norms of stable LTI systems


def frequency_response(A, B, C, D=None, omega=None) -> np.ndarray:
    """``G(j omega) = C (j omega I - A)^-1 B + D``, shape ``(len(omega), p, q)``.

    ``A`` ``(n, n)``, ``B`` ``(n, q)``, ``C`` ``(p, n)``, ``D`` ``(p, q)`` or ``None``;
    ``omega`` ``(k,)`` rad/s.
    """
    A, B, C, D = _abcd(A, B, C, D)
    if omega is None:
        raise ValueError("omega (rad/s) is required: the frequencies to evaluate G at")
    w = np.atleast_1d(np.asarray(omega, dtype=float))
    if w.ndim != 1 or not np.all(np.isfinite(w)):
        raise ValueError(f"omega must be a 1-D array of finite frequencies in rad/s, got {omega!r}")
    n = A.shape[0]
    # one Hessenberg-free batched solve; fine for the small systems here
    M = 1j * w[:, None, None] * np.eye(n) - A
    return C @ np.linalg.solve(M, np.broadcast_to(B, (len(w),) + B.shape)) + D


def _sigma_max(G: np.ndarray) -> np.ndarray:
    return np.linalg.svd(G, compute_uv=False)[..., 0]


def hinf_norm(A, B, C, D=None, *, rtol: float = 1e-9, return_frequency: bool = False):
    """H-inf norm ``sup_w sigma_max(C (jwI - A)^-1 B + D)`` of a stable system.

    Bruinsma-Steinbuch iteration: from a lower bound ``g_lb`` (``sigma_max(D)``, ``G(0)``
    and ``G`` at the pole frequencies) the Hamiltonian ``H(g)`` at ``g = (1 + 2 rtol) g_lb``
    has imaginary eigenvalues ``j w_k`` exactly where ``sigma(G(j w)) = g``; the new lower
    bound is the largest ``sigma_max(G)`` at the midpoints of consecutive ``w_k``. When
    ``H(g)`` has no imaginary eigenvalue, ``g_lb <= ||G||_inf < g``. Quadratic convergence.

    Args:
        A: ``(n, n)`` Hurwitz; B: ``(n, q)``; C: ``(p, n)``; D: ``(p, q)`` or ``None``.
        rtol: relative accuracy of the result.
        return_frequency: also return the peak frequency [rad/s] (``inf`` if at ``w -> inf``).

    Raises ``ValueError`` if an array has the wrong shape or NaNs, or ``A`` is not Hurwitz.
    """
    A, B, C, D = _abcd(A, B, C, D)
    rtol = _scalar("rtol", rtol, positive=True)
    if rtol >= 0.1:
        raise ValueError(f"rtol = {rtol:g} must lie in (0, 0.1): it is the relative accuracy "
                         "of the norm")
    _require_hurwitz(A)
    ev = np.linalg.eigvals(A)
    cand = np.unique(np.concatenate([[0.0], np.abs(ev.imag), np.abs(ev)]))
    sig = _sigma_max(frequency_response(A, B, C, D, cand))
    sd = float(np.linalg.svd(D, compute_uv=False)[0]) if D.size else 0.0
    i = int(np.argmax(sig))
    g_lb, w_peak = float(sig[i]), float(cand[i])
    if sd >= g_lb:
        g_lb, w_peak = sd, np.inf
    if g_lb == 0.0:
        return (0.0, 0.0) if return_frequency else 0.0
    for _ in range(100):
        g = (1 + 2 * rtol) * g_lb
        R = g**2 * np.eye(D.shape[1]) - D.T @ D
        S = g**2 * np.eye(D.shape[0]) - D @ D.T
        Ri = np.linalg.inv(R)
        Ae = A + B @ Ri @ D.T @ C
        H = np.block([[Ae, g * B @ Ri @ B.T],
                      [-g * C.T @ np.linalg.inv(S) @ C, -Ae.T]])
        lam = np.linalg.eigvals(H)
        tol_im = 1e-8 * max(1.0, np.max(np.abs(lam)))
        im = lam[np.abs(lam.real) < tol_im].imag
        wk = np.sort(im[im >= 0])  # eigenvalues come in +-j w pairs
        if wk.size == 0:
            break
        if wk.size == 1:
            mids = wk
        else:
            mids = 0.5 * (wk[:-1] + wk[1:])
        sig = _sigma_max(frequency_response(A, B, C, D, mids))
        j = int(np.argmax(sig))
        if sig[j] <= g_lb * (1 + rtol):
            break
        g_lb, w_peak = float(sig[j]), float(mids[j])
    return (g_lb, w_peak) if return_frequency else g_lb


def _gramian(A, B):
    Wc = sl.solve_continuous_lyapunov(A, -B @ B.T)
    return 0.5 * (Wc + Wc.T)


def h2_norm(A, B, C, D=None) -> float:
    """H2 norm ``sqrt(trace(C Wc C^T))``, ``A Wc + Wc A^T + B B^T = 0``.

    ``A`` ``(n, n)`` Hurwitz, ``B`` ``(n, q)``, ``C`` ``(p, n)``, ``D`` ``(p, q)``: must be zero
    (``ValueError`` otherwise, the H2 norm is infinite). For white noise ``w`` of unit
    two-sided PSD it is the RMS of ``z`` summed over outputs.
    """
    A, B, C, D = _abcd(A, B, C, D)
    _require_hurwitz(A)
    if np.any(D != 0):
        raise ValueError("D must be zero: a feedthrough makes the H2 norm infinite")
    Wc = _gramian(A, B)
    return float(np.sqrt(max(np.trace(C @ Wc @ C.T), 0.0)))


def energy_to_peak(A, B, C, D=None) -> np.ndarray:
    """Energy-to-peak (generalised H2) gain of each output, shape ``(p,)``.

    ``sup_{||w||_2 <= 1, x(0) = 0} sup_t |z_i(t)| = sqrt((C Wc C^T)_ii)`` with the
    controllability gramian ``Wc``: the largest value output ``i`` reaches for a
    unit-energy disturbance (units of ``z_i`` per unit ``w`` energy ``sqrt(int w^2 dt)``).
    ``A`` ``(n, n)`` Hurwitz, ``B`` ``(n, q)``, ``C`` ``(p, n)``; ``D`` ``(p, q)`` must be zero
    (a feedthrough makes the peak unbounded).
    """
    A, B, C, D = _abcd(A, B, C, D)
    _require_hurwitz(A)
    if np.any(D != 0):
        raise ValueError("D must be zero: a feedthrough makes the energy-to-peak gain unbounded")
    Wc = _gramian(A, B)
    return np.sqrt(np.clip(np.einsum("ij,jk,ik->i", C, Wc, C), 0.0, None))


# --------------------------------------------------------------------------------------
# delayed loops x' = A x + A_d x(t - tau)


def delay_crossings(A, A_d, *, tol: float = 1e-7):
    """Imaginary-axis crossings of ``det(sI - A - A_d e^{-s tau}) = 0``.

    Matrix-pencil (Kronecker-sum) method (Chen, Gu & Nett 1995): ``s = j w`` is a root for some
    ``tau`` iff ``z = e^{-j w tau}`` (``|z| = 1``) makes ``j w`` an eigenvalue of
    ``A + A_d z`` and therefore (real data) ``-j w`` one of ``A + A_d / z``; so ``z`` solves
    the quadratic eigenvalue problem ``(A_d (x) I) z^2 + (A (+) A) z + (I (x) A_d) = 0`` of
    size ``n^2``, linearised to a ``2 n^2`` generalised eigenproblem. Each unit-modulus ``z``
    gives the crossing frequencies ``w > 0`` (imaginary eigenvalues of ``A + A_d z``) and the
    smallest delay ``tau_0 = (-arg z mod 2 pi) / w``; the crossings recur at
    ``tau_0 + 2 pi k / w``.

    Args: ``A``, ``A_d``: ``(n, n)``. Returns a list of ``(omega, tau_0, direction)`` sorted
    by ``tau_0``, ``direction = sign Re(d s / d tau)`` (+1: a root pair moves into the right
    half plane as ``tau`` grows past the crossing; the sign is the same for every
    ``tau_0 + 2 pi k / w``).
    """
    A = _mat("A", A)
    n = A.shape[0]
    if A.shape != (n, n):
        raise ValueError(f"A must be square, got shape {A.shape}")
    A_d = _mat("A_d", A_d, n, n)
    I = np.eye(n)
    M2 = np.kron(A_d, I)
    M1 = np.kron(A, I) + np.kron(I, A)
    M0 = np.kron(I, A_d)
    N = n * n
    # companion linearisation of M2 z^2 + M1 z + M0: [[0, I], [-M0, -M1]] v = z [[I, 0], [0, M2]] v
    L = np.block([[np.zeros((N, N)), np.eye(N)], [-M0, -M1]])
    Rm = np.block([[np.eye(N), np.zeros((N, N))], [np.zeros((N, N)), M2]])
    zs = sl.eig(L, Rm, right=False)
    zs = zs[np.isfinite(zs)]
    zs = zs[np.abs(np.abs(zs) - 1.0) < 1e-6]
    scale = max(1.0, np.linalg.norm(A, 2) + np.linalg.norm(A_d, 2))
    out = []
    for z in zs:
        z = z / abs(z)
        lam, V = np.linalg.eig(A + A_d * z)
        for k in np.where(np.abs(lam.real) < 1e-6 * np.maximum(1.0, np.abs(lam)))[0]:
            w = float(lam[k].imag)
            if w <= tol * scale:
                continue  # w = 0 crossings are delay independent (det(A + A_d) = 0)
            tau0 = float(np.mod(-np.angle(z), 2 * np.pi) / w)
            out.append((w, tau0, _crossing_direction(A, A_d, 1j * w, tau0)))
    # deduplicate (each crossing shows up for z and for repeated pencil roots)
    out.sort(key=lambda r: (r[1], r[0]))
    uniq = []
    for r in out:
        if not any(abs(r[0] - u[0]) < 1e-6 * max(1, u[0]) and abs(r[1] - u[1]) < 1e-6 * max(1, u[1])
                   for u in uniq):
            uniq.append(r)
    return uniq


def _crossing_direction(A, A_d, s, tau) -> int:
    """``sign Re(ds/dtau)`` at a simple root ``s`` of ``M(s) = sI - A - A_d e^{-s tau}``.

    With right / left null vectors ``v``, ``u`` of ``M``: ``ds/dtau = -u^H (dM/dtau) v /
    u^H (dM/ds) v``, ``dM/dtau = s A_d e^{-s tau}``, ``dM/ds = I + tau A_d e^{-s tau}``.
    """
    n = A.shape[0]
    E = A_d * np.exp(-s * tau)
    M = s * np.eye(n) - A - E
    U, sv, Vh = np.linalg.svd(M)
    v = Vh[-1].conj()
    u = U[:, -1]
    num = u.conj() @ (s * E) @ v
    den = u.conj() @ (np.eye(n) + tau * E) @ v
    d = -num / den
    return 1 if d.real > 0 else -1


def delay_margin(A, B, K) -> float:
    """Delay margin [s] of ``x' = A x + B K x(t - tau)``: the smallest ``tau`` at which a
    root reaches the imaginary axis (``inf`` when none does: delay-independent stability).

    ``A`` ``(n, n)``, ``B`` ``(n, m)``, ``K`` ``(m, n)``. Exact (matrix-pencil crossings,
    :func:`delay_crossings`). Raises ``ValueError`` if the delay-free loop ``A + B K`` is not
    Hurwitz (the margin is then 0 / undefined).
    """
    A = _mat("A", A)
    n = A.shape[0]
    B = _mat("B", B, rows=n)
    K = _mat("K", K, B.shape[1], n)
    A_d = B @ K
    if not is_hurwitz(A + A_d):
        raise ValueError("A + B K (the loop at tau = 0) is not Hurwitz: no delay margin")
    cr = delay_crossings(A, A_d)
    return min((c[1] for c in cr), default=np.inf)


def delay_stable(A, A_d, tau) -> bool:
    """Whether ``x' = A x + A_d x(t - tau)`` is asymptotically stable at delay ``tau`` [s].

    Counts right-half-plane roots from ``tau = 0`` (eigenvalues of ``A + A_d``) along the
    crossings of :func:`delay_crossings`, each adding ``2 * direction`` at every
    ``tau_0 + 2 pi k / w <= tau`` (the Cooke-van den Driessche argument), so stability
    switches are handled. ``A``, ``A_d`` ``(n, n)``; ``tau >= 0``. A root on the imaginary
    axis at exactly ``tau`` counts as unstable.
    """
    A = _mat("A", A)
    n = A.shape[0]
    A_d = _mat("A_d", A_d, n, n)
    tau = _scalar("tau", tau, nonneg=True)
    ev0 = np.linalg.eigvals(A + A_d)
    if np.any(np.abs(ev0.real) < 1e-12 * max(1.0, np.max(np.abs(ev0)))):
        return False
    count = int(np.sum(ev0.real > 0))
    if tau == 0.0:
        return count == 0
    for w, tau0, direction in delay_crossings(A, A_d):
        if tau0 > tau * (1 + 1e-12):
            continue
        period = 2 * np.pi / w
        k = np.floor((tau - tau0) / period + 1e-12)
        hits = int(k) + 1
        if abs((tau - tau0) - k * period) < 1e-9 * max(1.0, tau):
            return False  # root exactly on the axis
        count += 2 * direction * hits
    return count == 0


def delayed_hinf_norm(A, B_u, K, B_w, C_z, D_zu=None, D_zw=None, *, tau: float,
                      omega=None, n_omega: int = 4000, return_frequency: bool = False):
    """H-inf norm of the loop ``x' = A x + B_u K x(t - tau) + B_w w``,
    ``z = C_z x + D_zu K x(t - tau) + D_zw w`` (input delay ``tau`` [s]).

    ``T(jw) = (C_z + D_zu K e^{-jw tau}) (jw I - A - B_u K e^{-jw tau})^-1 B_w + D_zw``;
    ``sup_w sigma_max(T(jw))`` by a dense log-spaced sweep (``n_omega`` points over
    ``[1e-3, 1e3]`` times the loop's eigenvalue-modulus range, plus ``w = 0``; or the given
    ``omega``) refined by golden-section search around the best few points. A sweep cannot
    prove there is no narrower peak between grid points; refine ``n_omega`` if in doubt.

    Args: ``A`` ``(n, n)``, ``B_u`` ``(n, m)``, ``K`` ``(m, n)``, ``B_w`` ``(n, q)``,
    ``C_z`` ``(p, n)``, ``D_zu`` ``(p, m)``, ``D_zw`` ``(p, q)`` (``None``: zero),
    ``tau >= 0`` [s].

    Raises ``ValueError`` if the delayed loop is not stable at ``tau`` (:func:`delay_stable`).
    """
    A = _mat("A", A)
    n = A.shape[0]
    if A.shape != (n, n):
        raise ValueError(f"A must be square, got shape {A.shape}")
    B_u = _mat("B_u", B_u, rows=n)
    m = B_u.shape[1]
    K = _mat("K", K, m, n)
    B_w = _mat("B_w", B_w, rows=n)
    C_z = _mat("C_z", C_z, cols=n)
    p, q = C_z.shape[0], B_w.shape[1]
    D_zu = np.zeros((p, m)) if D_zu is None else _mat("D_zu", D_zu, p, m)
    D_zw = np.zeros((p, q)) if D_zw is None else _mat("D_zw", D_zw, p, q)
    tau = _scalar("tau", tau, nonneg=True)
    A_d = B_u @ K
    if not delay_stable(A, A_d, tau):
        raise ValueError(f"the loop with input delay tau = {tau:g} s is not stable "
                         "(check delay_margin); its H-inf norm is infinite")
    C_d = D_zu @ K

    def sig(w):
        w = np.atleast_1d(np.asarray(w, dtype=float))
        e = np.exp(-1j * w * tau)[:, None, None]
        M = 1j * w[:, None, None] * np.eye(n) - A - A_d * e
        T = (C_z + C_d * e) @ np.linalg.solve(M, np.broadcast_to(B_w, (len(w), n, q))) + D_zw
        return _sigma_max(T)

    if omega is None:
        ev = np.abs(np.linalg.eigvals(A + A_d))
        ev = ev[ev > 0]
        lo = 1e-3 * (ev.min() if ev.size else 1.0)
        hi = 1e3 * max(ev.max() if ev.size else 1.0, 1.0 / tau if tau > 0 else 0.0)
        grid = np.concatenate([[0.0], np.geomspace(lo, hi, int(n_omega))])
    else:
        grid = np.sort(np.asarray(omega, dtype=float).reshape(-1))
        if np.any(grid < 0) or not np.all(np.isfinite(grid)):
            raise ValueError("omega must be finite and >= 0")
    s = sig(grid)
    best_val, best_w = float(s.max()), float(grid[int(np.argmax(s))])
    sd = float(np.linalg.svd(D_zw, compute_uv=False)[0]) if D_zw.size else 0.0
    # golden-section refinement of the top local maxima of the sweep
    idx = [i for i in range(1, len(grid) - 1) if s[i] >= s[i - 1] and s[i] >= s[i + 1]]
    idx = sorted(idx, key=lambda i: -s[i])[:5]
    gr = (np.sqrt(5) - 1) / 2
    for i in idx:
        a, b = grid[i - 1], grid[i + 1]
        c, d = b - gr * (b - a), a + gr * (b - a)
        fc, fd = sig(c)[0], sig(d)[0]
        for _ in range(60):
            if fc > fd:
                b, d, fd = d, c, fc
                c = b - gr * (b - a)
                fc = sig(c)[0]
            else:
                a, c, fc = c, d, fd
                d = a + gr * (b - a)
                fd = sig(d)[0]
        for w_, f_ in ((c, fc), (d, fd)):
            if f_ > best_val:
                best_val, best_w = float(f_), float(w_)
    if sd > best_val:
        best_val, best_w = sd, np.inf
    return (best_val, best_w) if return_frequency else best_val


# --------------------------------------------------------------------------------------
# sampled loops


def zoh(A, B, dt):
    """Exact zero-order-hold ``(Phi, Gamma)``: ``Phi = e^{A dt}``, ``Gamma = int_0^dt e^{A s} ds B``.

    ``A`` ``(n, n)``, ``B`` ``(n, m)``, ``dt > 0`` [s]; via the exponential of the augmented
    matrix ``[[A, B], [0, 0]] dt``.
    """
    A = _mat("A", A)
    n = A.shape[0]
    B = _mat("B", B, rows=n)
    dt = _scalar("dt", dt, positive=True)
    m = B.shape[1]
    E = sl.expm(np.block([[A, B], [np.zeros((m, n + m))]]) * dt)
    return E[:n, :n], E[:n, n:]


def sampled_delay_spectral_radius(A, B, K, dt, d: int) -> float:
    """Spectral radius of the ZOH-sampled loop with a ``d``-step input delay.

    ``x_{k+1} = Phi x_k + Gamma u_{k-d}``, ``u_k = K x_k`` (the command computed at step ``k``
    is held over ``[(k + d) dt, (k + d + 1) dt)``), i.e. the augmented state
    ``[x_k, u_{k-1}, ..., u_{k-d}]`` of size ``n + m d`` with transition
    ``[[Phi, 0, ..., 0, Gamma], [K, 0, ..., 0], [0, I, 0, ...], ...]`` (``d = 0``:
    ``Phi + Gamma K``). Stable iff the result is ``< 1``.

    ``A`` ``(n, n)``, ``B`` ``(n, m)``, ``K`` ``(m, n)``, ``dt > 0`` [s], ``d >= 0`` steps.
    """
    A = _mat("A", A)
    n = A.shape[0]
    B = _mat("B", B, rows=n)
    m = B.shape[1]
    K = _mat("K", K, m, n)
    if isinstance(d, (bool, np.bool_)) or int(d) != d or d < 0:
        raise ValueError(f"d must be a non-negative integer number of steps, got {d!r}")
    d = int(d)
    Phi, Gam = zoh(A, B, dt)
    if d == 0:
        return float(np.max(np.abs(np.linalg.eigvals(Phi + Gam @ K))))
    N = n + m * d
    F = np.zeros((N, N))
    F[:n, :n] = Phi
    F[:n, n + m * (d - 1):] = Gam
    F[n:n + m, :n] = K
    for i in range(1, d):
        F[n + m * i:n + m * (i + 1), n + m * (i - 1):n + m * i] = np.eye(m)
    return float(np.max(np.abs(np.linalg.eigvals(F))))


def sampled_delay_frequency_response(A, B_u, K, B_w, C_z, D_zu=None, D_zw=None, *, dt: float,
                                     d: int, omega) -> np.ndarray:
    """Frequency response of the ZOH-sampled loop with a ``d``-step input delay.

    ``x_{k+1} = Phi x_k + Gamma_u K x_{k-d} + Gamma_w w_k``, ``z_k = C_z x_k + D_zu K x_{k-d}
    + D_zw w_k`` (the simulator's convention, :func:`sampled_delay_spectral_radius`), at
    ``z = e^{j omega dt}``: ``T = (C_z + D_zu K z^-d) (z I - Phi - Gamma_u K z^-d)^-1 Gamma_w
    + D_zw``. Meaningful for a stable loop (check that first) and ``omega`` below the Nyquist
    rate ``pi / dt``.

    ``A`` ``(n, n)``, ``B_u`` ``(n, m)``, ``K`` ``(m, n)``, ``B_w`` ``(n, q)``, ``C_z``
    ``(p, n)``, ``D_zu`` ``(p, m)``, ``D_zw`` ``(p, q)`` (``None``: zero), ``dt > 0`` [s],
    ``d >= 0`` steps, ``omega`` ``(k,)`` rad/s. Returns ``(k, p, q)`` complex.
    """
    A = _mat("A", A)
    n = A.shape[0]
    B_u, B_w = _mat("B_u", B_u, rows=n), _mat("B_w", B_w, rows=n)
    m, q = B_u.shape[1], B_w.shape[1]
    K = _mat("K", K, m, n)
    C_z = _mat("C_z", C_z, cols=n)
    p = C_z.shape[0]
    D_zu = np.zeros((p, m)) if D_zu is None else _mat("D_zu", D_zu, p, m)
    D_zw = np.zeros((p, q)) if D_zw is None else _mat("D_zw", D_zw, p, q)
    if isinstance(d, (bool, np.bool_)) or int(d) != d or d < 0:
        raise ValueError(f"d must be a non-negative integer number of steps, got {d!r}")
    w = np.atleast_1d(np.asarray(omega, dtype=float))
    if np.any(w < 0) or np.any(w >= np.pi / _scalar("dt", dt, positive=True)):
        raise ValueError(f"omega must lie in [0, pi/dt) = [0, {np.pi / dt:.4g}) rad/s")
    Phi, G = zoh(A, np.hstack([B_u, B_w]), dt)
    Gu, Gw = G[:, :m], G[:, m:]
    z = np.exp(1j * w * dt)[:, None, None]
    zd = z ** (-int(d))
    X = np.linalg.solve(z * np.eye(n) - Phi - zd * (Gu @ K), np.broadcast_to(Gw, (len(w), n, q)))
    return (C_z + zd * (D_zu @ K)) @ X + D_zw
