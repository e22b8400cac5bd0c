"""Exact discretisation against scipy's expm and solve_ivp."""
import jax
import jax.numpy as jnp
import numpy as np
from scipy.integrate import solve_ivp
from scipy.linalg import expm

from jaxsusp import discretize, presets


def test_zoh_matches_scipy_expm_and_quadrature():
    p = presets.build("iwm_shao2016")
    A, B = np.asarray(p.A), np.asarray(p.B_u)
    dt = 2e-3
    Phi, Gam = (np.asarray(m) for m in discretize.zoh(p.A, p.B_u, dt))
    np.testing.assert_allclose(Phi, expm(A * dt), rtol=1e-12, atol=1e-14)
    # Gamma = int_0^dt e^{As} ds B by composite Simpson on a fine grid (independent of expm-aug)
    s = np.linspace(0, dt, 2001)
    vals = np.stack([expm(A * si) @ B for si in s])
    h = s[1] - s[0]
    simpson = h / 3 * (vals[0] + vals[-1] + 4 * vals[1:-1:2].sum(0) + 2 * vals[2:-1:2].sum(0))
    np.testing.assert_allclose(Gam, simpson, rtol=1e-9, atol=1e-15)


def test_zoh_and_foh_against_solve_ivp_on_sine_input():
    p = presets.build("quarter_it2_nonfragile")
    A, Bw = np.asarray(p.A), np.asarray(p.B_w)
    dt, n = 1e-3, 400
    w = lambda t: 0.3 * np.sin(2 * np.pi * 3.0 * t)  # noqa: E731
    ref = solve_ivp(lambda t, x: A @ x + Bw[:, 0] * w(t), (0, n * dt), np.zeros(4),
                    t_eval=np.arange(n + 1) * dt, rtol=1e-11, atol=1e-13, method="DOP853").y.T
    tk = np.arange(n) * dt

    def foh_error(h):
        m = int(round(n * dt / h))
        dp = discretize.discretize(p, h, disturbance_hold="foh")
        Phi, G0, G1 = (np.asarray(q) for q in (dp.Phi, dp.Gamma_w, dp.Gamma_w1))
        x, xs = np.zeros(4), [np.zeros(4)]
        for k in range(m):
            x = Phi @ x + G0[:, 0] * w(k * h) + G1[:, 0] * w((k + 1) * h)
            xs.append(x)
        stride = int(round(dt / h))
        return np.max(np.abs(np.array(xs)[::stride] - ref)) / np.max(np.abs(ref))

    # FOH is exact for a piecewise-linear input, so for a sine its error is O(dt^2)
    e1, e2 = foh_error(dt), foh_error(dt / 2)
    assert e1 < 1e-4 and 3.5 < e1 / e2 < 4.5, (e1, e2)
    # ZOH of the held input equals solve_ivp on the held (piecewise constant) input
    dz = discretize.discretize(p, dt)
    Phi, Gw = np.asarray(dz.Phi), np.asarray(dz.Gamma_w)
    x = np.zeros(4)
    for k in range(50):
        x = Phi @ x + Gw[:, 0] * w(tk[k])
    held = solve_ivp(lambda t, x: A @ x + Bw[:, 0] * w(tk[min(int(t / dt), 49)]), (0, 50 * dt),
                     np.zeros(4), rtol=1e-12, atol=1e-14, max_step=dt / 4,
                     method="DOP853").y[:, -1]
    np.testing.assert_allclose(x, held, rtol=1e-6, atol=1e-12)


def test_batched_and_differentiable():
    ms = jnp.array([250.0, 300.0, 380.0])
    pb = presets.build("quarter_it2_nonfragile", ms=ms)
    Phi, Gam = discretize.zoh(pb.A, pb.B_u, 1e-3)
    for i in range(3):
        Pi, Gi = discretize.zoh(presets.build("quarter_it2_nonfragile", ms=float(ms[i])).A,
                                presets.build("quarter_it2_nonfragile", ms=float(ms[i])).B_u, 1e-3)
        np.testing.assert_allclose(Phi[i], Pi, rtol=1e-13)
        np.testing.assert_allclose(Gam[i], Gi, rtol=1e-13)

    def f(m):
        pl = presets.build("quarter_it2_nonfragile", ms=m)
        return discretize.zoh(pl.A, pl.B_u, 1e-3)[0][1, 0]

    g = jax.grad(f)(300.0)
    fd = (f(300.0 + 1e-3) - f(300.0 - 1e-3)) / 2e-3
    np.testing.assert_allclose(g, fd, rtol=1e-6)


def test_state_delay_term():
    plant, _ = presets.build("lateral_jin2015_100kmh")
    dt = 1e-3
    dp = discretize.discretize(plant, dt)
    A, Ad = np.asarray(plant.A), np.asarray(plant.A_d)
    M = np.zeros((4, 4))
    M[:2, :2], M[:2, 2:] = A * dt, Ad * dt
    np.testing.assert_allclose(np.asarray(dp.Gamma_d), expm(M)[:2, 2:], rtol=1e-12)
