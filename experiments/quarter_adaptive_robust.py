"""Seed 003: model-reaching adaptive (Zuo) and adaptive-robust (Burkan) control of a quarter car.

Burkan, Ozguney, Ozbek, JVE 19(8) 2017; spec: ``shared/spec/003_quarter_adaptive_robust.md``.

What runs (every number lands in ``results.json``, ``RESULTS.md`` schema):

1. **Nominal scenario**: Table 1 plant (ms = 253 kg) driven by the calibrated road
   ``0.05 sin(2 pi 1.4 t)`` m for 10 s; the laws use the Table 2 nominal ``a0`` (ms = 303 kg).
   Designs: passive, ``adaptive`` (Zuo, ``a_hat' = -Gamma Y^T s``), ``adaptive_robust``
   (Burkan) and, beyond the paper, ``hinf`` (state-feedback H-inf of :mod:`synthesis.hinf` on
   the Table 2 plant). Figures 4-8 of the paper (sprung displacement with the targeted
   dynamics, manifold, acceleration, gap, force).
2. **Convergence in dt**: the nominal scenario of both laws at ``dt`` and ``dt / 2``.
3. **Linearised loop** (5 states ``[x2, x2', x1, x1', zeta]``, nominal law ``u = Y a0 - K_D s``,
   numpy): eigenvalues at the nominal plant and at the corner (ms = 253, ks +10 %, cs -10 %),
   frequency responses ``X2 / X_r`` and ``s^2 X2 / X_r`` (Figs. 9-10), checked by
   small-amplitude sine sweeps of the nonlinear laws.
4. **Corner**: both laws simulated at the corner where the linearised loop is unstable.
5. **Monte Carlo** over the box ``0 <= dms <= 100`` kg, ``ks, cs`` +-10 % (seeded
   ``jax.random`` draws): per design the fraction of diverging samples (simulated; and the
   fraction whose linearised loop is unstable) and, over the samples that did not diverge,
   statistics of peak ``|u|``, peak gap and RMS acceleration.

Divergence: a state beyond ``divergence_bound`` (5 m or m/s, default) counts as diverged. The
wheel-hop mode oscillates at ~48 rad/s, so the wheel *velocity* crosses 5 m/s when the gap
oscillation reaches ~0.1 m = z_max: the criterion means "left the physical travel", far
earlier than the simulator's default 1e3.
"""
from __future__ import annotations

import math
import time

import jax
import jax.numpy as jnp
import numpy as np

from experiments import common
from jaxsusp import controllers, discretize, metrics, plants, presets, roads
from jaxsusp.simulate import simulate

NAME = "quarter_adaptive_robust"
PAPER = ("Burkan, Ozguney, Ozbek (JVE 19(8), 2017, doi 10.21595/jve.2017.18429), "
         "seeds/003_37cf4014766be37e.txt")

TRUE = dict(presets.PRESETS["quarter_burkan2017"].params)
NOMINAL = dict(presets.PRESETS["quarter_burkan2017_nominal"].params)
CORNER = {"ms": 253.0, "ks": 1.1 * 16434.0, "cs": 0.9 * 1345.0}

# the paper's own numbers (Sec. 4, Figs. 4-8, Table 3, Eq. 39-40)
REPORTED = {
    "passive": {"peak_sprung_disp": 0.095, "peak_body_acc": 7.5},
    "adaptive": {"peak_sprung_disp": "nearly 0", "peak_body_acc": "nearly 0",
                 "peak_force_axis": 2000.0},
    "adaptive_robust": {"peak_sprung_disp": "nearly 0", "peak_body_acc": "nearly 0",
                        "peak_force_axis": 2000.0, "peak_manifold_fig5": 0.2,
                        "rho": 1649.65, "K_D": 5000.0},
}


def default_config(quick: bool) -> dict:
    return {
        "sim": {"dt": 5e-5 if quick else 2e-5, "horizon": 10.0, "save_dt": 1e-3,
                "divergence_bound": 5.0},
        "plant": {k: float(TRUE[k]) for k in ("ms", "mu", "ks", "cs", "kt", "ct", "z_max")},
        "nominal": {k: float(NOMINAL[k]) for k in ("ms", "ks", "cs")},
        "gains": {"K_D": 5000.0, "Gamma": 1.0, "C_t": 1.67, "K_t": 1.44, "eps": 0.01,
                  "alpha": -2.0, "beta": 5.0, "gamma": 5.0, "eta": 1e-6,
                  "robust": "saturated"},
        "road": dict(roads.PAPER_SINES[NAME]),
        # quick: a shorter record of its own; full: reuses the nominal 10 s run at dt
        "convergence": {"enabled": True, "horizon": 3.0 if quick else 10.0},
        "mc": {"n": 32 if quick else 1000, "dt": 1e-4 if quick else 5e-5, "horizon": 10.0},
        # sweeps share the nominal run's step and horizon (one batched scan)
        "sweep": {"n_freq": 6 if quick else 14, "f_min": 0.5, "f_max": 15.0,
                  "amplitude": 1e-3, "ramp": 2.0},
        "hinf": {"enabled": True, "rho": 1.0, "u_max": 2000.0},
    }


def n_units(cfg) -> int:
    return 8


# --------------------------------------------------------------------------------------
# building blocks


def make_plant(ms=None, ks=None, cs=None, base=None):
    """Quarter car (Table 1 unless overridden; arrays give a batch)."""
    p = dict(TRUE if base is None else base)
    for k, v in (("ms", ms), ("ks", ks), ("cs", cs)):
        if v is not None:
            p[k] = v
    return plants.quarter_car(**{k: p[k] for k in ("ms", "mu", "ks", "cs", "kt", "ct", "z_max")})


def a0_of(cfg):
    """Nominal parameter vector ``[c0, k0, m0]`` (N s/m, N/m, kg) of the laws (Table 2)."""
    n = cfg["nominal"]
    return (n["cs"], n["ks"], n["ms"])


def make_laws(cfg, dt):
    g = cfg["gains"]
    a0 = a0_of(cfg)
    zuo = controllers.ModelReachingAdaptive.burkan2017(
        dt, a0=a0, K_D=g["K_D"], Gamma=g["Gamma"], C_t=g["C_t"], K_t=g["K_t"])
    rob = controllers.AdaptiveRobust.burkan2017(
        dt, a0=a0, K_D=g["K_D"], eps=g["eps"], alpha=g["alpha"], beta=g["beta"],
        gamma=g["gamma"], C_t=g["C_t"], K_t=g["K_t"], eta=g["eta"], robust=g["robust"])
    return {"adaptive": zuo, "adaptive_robust": rob}


def road(cfg, dt, horizon):
    """``(t, z_r, w)``: times (T,) [s], road displacement (T,) [m], velocity (T, 1) [m/s]."""
    t = roads.time_grid(dt, horizon)
    zr, w = roads.sine_road(t, **cfg["road"])
    return t, zr, w[:, None]


def ramped_sine(t, amplitude, frequency, ramp):
    """Soft-started sine road ``z = A r(t) sin(2 pi f t)`` and its analytic velocity.

    ``r = (1 - cos(pi t / ramp)) / 2`` for ``t < ramp``, else 1. Shapes broadcast; returns
    ``(z [m], w [m/s])``.
    """
    t = jnp.asarray(t, float)
    om = 2 * jnp.pi * jnp.asarray(frequency, float)
    inr = t < ramp
    r = jnp.where(inr, 0.5 * (1 - jnp.cos(jnp.pi * t / ramp)), 1.0)
    dr = jnp.where(inr, 0.5 * jnp.pi / ramp * jnp.sin(jnp.pi * t / ramp), 0.0)
    return amplitude * r * jnp.sin(om * t), amplitude * (dr * jnp.sin(om * t)
                                                         + r * om * jnp.cos(om * t))


def _save_every(dt, save_dt, n_steps):
    k = max(1, int(round(save_dt / dt)))
    while n_steps % k:
        k -= 1
    return k


def trace(plant, ctrl, w, zr, dt, save_every):
    """Rollout that also records the law's own signals (``simulate`` keeps only x, u, z).

    Same step order as :func:`jaxsusp.simulate.simulate` (measure ``x_k``, command ``u_k``,
    exact ZOH step); single plant, batch 1. Returns a dict of numpy arrays sampled every
    ``save_every`` steps (``x`` (T, 4), ``u`` (T,), ``s`` (T,), ``zeta`` (T,), ``x2`` (T,),
    ``a`` (T, 3) the effective parameter vector ``a0 + da`` or ``a_hat``) and the full-rate
    peaks ``peak_s`` [m/s] and ``peak_x2`` [m].
    """
    dp = discretize.discretize(plant, dt)
    Phi, Gu, Gw = dp.Phi, dp.Gamma_u, dp.Gamma_w
    n_steps = w.shape[0]
    se = int(save_every)

    def body(carry, inp):
        x, cs, pk = carry
        wk, zk = inp
        s, Y = ctrl.manifold(cs, x)
        if "a_hat" in cs:
            a = cs["a_hat"][:, 0]
        else:
            ws = Y * s[None]
            beta, gamma = ctrl.beta[:, None], ctrl.gamma[:, None]
            a = (ctrl.a0[:, None] + ctrl.robust_term(ws) + ctrl.alpha[:, None]
                 * jnp.sin(2 * cs["psi"]) - beta * (1 - jnp.cos(cs["theta"])) * ws
                 / (jnp.abs(ws) + ctrl.eta))[:, 0]
        cs2, u = ctrl.step(cs, x, 0.0)
        x2 = x[0, 0] + x[2, 0] + zk
        xn = Phi @ x + Gu @ u + Gw @ wk[:, None]
        pk = jnp.maximum(pk, jnp.stack([jnp.abs(s[0]), jnp.abs(x2)]))
        return (xn, cs2, pk), (x[:, 0], u[0, 0], s[0], cs["zeta"][0], x2, a)

    def outer(carry, chunk):
        carry, out = jax.lax.scan(body, carry, chunk)
        return carry, jax.tree_util.tree_map(lambda a: a[0], out)

    xs = (jnp.asarray(w).reshape(n_steps // se, se, 1), jnp.asarray(zr).reshape(n_steps // se, se))
    carry0 = (jnp.zeros((4, 1)), ctrl.init(1), jnp.zeros(2))
    (_, _, pk), out = jax.jit(lambda c, x: jax.lax.scan(outer, c, x))(carry0, xs)
    x, u, s, zeta, x2, a = (np.asarray(o) for o in out)
    return {"x": x, "u": u, "s": s, "zeta": zeta, "x2": x2, "a": a,
            "peak_s": float(pk[0]), "peak_x2": float(pk[1])}


def linear_loop(params, *, Ku=None, Dr=0.0):
    """Linear quarter-car loop in absolute coordinates ``q = [x2, x2', x1, x1', zeta]``.

    ``u = Ku q + Dr x_r`` (``Ku`` (5,), ``Dr`` scalar; ``None``: passive). Input: the road
    *displacement* ``x_r`` [m]. Returns ``(A (5, 5), B (5, 1), C (2, 5), D (2, 1))`` with the
    outputs ``x2`` [m] and ``x2''`` [m/s^2]. The filter state ``zeta`` is driven by the gap
    with the target (C_t, K_t) given in ``params`` (``C_t``, ``K_t``; defaults 1.67, 1.44).
    """
    ms, mu, ks, cs, kt = (float(params[k]) for k in ("ms", "mu", "ks", "cs", "kt"))
    C_t, K_t = float(params.get("C_t", 1.67)), float(params.get("K_t", 1.44))
    Ku = np.zeros(5) if Ku is None else np.asarray(Ku, float)
    A = np.zeros((5, 5))
    B = np.zeros((5, 1))
    A[0, 1] = 1.0
    A[2, 3] = 1.0
    susp = np.array([-ks, -cs, ks, cs, 0.0])  # force of the passive suspension on the body
    A[1] = (susp + Ku) / ms
    A[3] = (-susp - Ku) / mu
    A[3, 2] -= kt / mu
    A[4] = [K_t, 0.0, -K_t, 0.0, -C_t]
    B[1, 0] = Dr / ms
    B[3, 0] = (kt - Dr) / mu
    C = np.vstack([np.eye(5)[0], A[1]])
    D = np.array([[0.0], [B[1, 0]]])
    return A, B, C, D


def nominal_law_gain(cfg):
    """``Ku`` of the linearised laws ``u = Y a0 - K_D s`` over ``q = [x2, x2', x1, x1', zeta]``.

    ``u = c0 (x2' - x1') + (k0 - m0 K_t)(x2 - x1) + (m0 C_t - K_D) zeta - K_D x2'``: the
    robust term is cubic in the states and the compensators start at zero, so this is the
    linearisation of both laws at the origin (and of Zuo's while ``a_hat ~ a0``).
    """
    g = cfg["gains"]
    c0, k0, m0 = a0_of(cfg)
    kr = k0 - m0 * g["K_t"]
    return np.array([kr, c0 - g["K_D"], -kr, -c0, m0 * g["C_t"] - g["K_D"]])


def state_feedback_gain5(K):
    """Map ``u = K [x2 - x1, x2', x1 - x_r, x1']`` to ``(Ku, Dr)`` over ``q``."""
    K = np.asarray(K, float).reshape(-1)
    return np.array([K[0], K[1], -K[0] + K[2], K[3], 0.0]), -K[2]


def freq_response(A, B, C, D, omega):
    """``G(j omega)`` ``(F, p)`` of a single-input system."""
    n = A.shape[0]
    return np.stack([(C @ np.linalg.solve(1j * w * np.eye(n) - A, B) + D)[:, 0] for w in omega])


def _lin_params(cfg, p):
    return {**cfg["plant"], **p, "C_t": cfg["gains"]["C_t"], "K_t": cfg["gains"]["K_t"]}


def _metrics(res, x2_peak=None):
    m = common.metrics_to_floats({k: v for k, v in metrics.summary(res).items()})
    if x2_peak is not None:
        m["peak_sprung_disp"] = float(x2_peak)
    return m


def _scenario(name, cfg, dt, horizon, params, disturbance, metrics_by_design, **extra):
    return {"name": name, "disturbance": disturbance, "dt": dt, "horizon": horizon,
            "plant_params": params, "delay": {"kind": "fixed", "seconds": 0.0},
            "u_max": None, "actuator_effectiveness": 1.0,
            "divergence_bound": cfg["sim"]["divergence_bound"],
            "metrics": metrics_by_design, **extra}


def _sine_desc(cfg):
    return {"kind": "sine", **cfg["road"], "start": 0.0,
            "profile": "z_r = A sin(2 pi f t) [m], w = z_r' (analytic), zero-order hold"}


def _hinf_design(cfg):
    """State-feedback H-inf (body_acc from road velocity; peaks defl, tyre_load, force) on the
    Table 2 nominal plant; ``None`` (with the reason) if the synthesis core is unavailable."""
    try:
        from synthesis import hinf
    except Exception as e:  # the synthesis core is optional for this experiment
        return None, f"synthesis.hinf unavailable: {type(e).__name__}: {e}"
    p = plants.quarter_car(**{**NOMINAL, **cfg["nominal"]}, u_max=cfg["hinf"]["u_max"])
    try:
        d = hinf.hinf_state_feedback(p, rho=cfg["hinf"]["rho"], name="hinf",
                                     peak_outputs=["defl", "tyre_load", "force"])
    except Exception as e:
        return None, f"hinf_state_feedback failed: {type(e).__name__}: {e}"
    return d, None


# --------------------------------------------------------------------------------------


def run(cfg: dict, out_dir, *, progress=None) -> dict:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    tick = progress or (lambda k=1: None)
    timings = {}
    out = common.results_skeleton(NAME, PAPER, quick=cfg.get("quick", False),
                                  seed=cfg.get("seed", 0))
    dt, H = float(cfg["sim"]["dt"]), float(cfg["sim"]["horizon"])
    bound = float(cfg["sim"]["divergence_bound"])
    g = cfg["gains"]
    out["plant"] = {"model": "quarter_car", "params": dict(cfg["plant"]),
                    "nominal_params": {**NOMINAL, **cfg["nominal"]},
                    "state": ["x2 - x1", "x2'", "x1 - x_r", "x1'"],
                    "source": "Table 1 (true plant) vs Table 2 (the laws' nominal model)"}
    rho = float(controllers.burkan2017_rho())
    laws = make_laws(cfg, dt)
    hinf_d, hinf_note = (_hinf_design(cfg) if cfg["hinf"]["enabled"]
                         else (None, "disabled in config"))
    designs = {"passive": controllers.Passive()}
    designs.update(laws)
    if hinf_d is not None:
        designs["hinf"] = controllers.StateFeedback(jnp.asarray(hinf_d.gain))

    out["designs"] = [
        {"name": "passive", "structure": "passive", "gain": None, "rule_gains": None,
         "certified": {}, "verified": {}, "solver": None},
        {"name": "adaptive", "structure": "model_reaching_adaptive", "gain": None,
         "rule_gains": None,
         "params": {"K_D": g["K_D"], "Gamma": (g["Gamma"] * np.eye(3)).tolist(),
                    "C_t": g["C_t"], "K_t": g["K_t"], "a0": list(a0_of(cfg)),
                    "measured": ["x2 - x1", "x2'", "x2' - x1'"]},
         "certified": {"lyapunov": "V = ms s^2/2 + a_tilde^T Gamma^-1 a_tilde/2, "
                       "dV/dt = -K_D s^2 (sprung-mass equation, x0 = x1 measured)"},
         "verified": {}, "solver": None},
        {"name": "adaptive_robust", "structure": "adaptive_robust", "gain": None,
         "rule_gains": None,
         "params": {"K_D": g["K_D"], "C_t": g["C_t"], "K_t": g["K_t"], "a0": list(a0_of(cfg)),
                    "rho": rho, "eps": g["eps"], "alpha": [g["alpha"]] * 3,
                    "beta": [g["beta"]] * 3, "gamma": [g["gamma"]] * 3, "eta": g["eta"],
                    "robust": g["robust"], "measured": ["x2 - x1", "x2'", "x2' - x1'"]},
         "certified": {"ultimate_bound_s": math.sqrt(g["eps"] * rho / (4 * g["K_D"])),
                       "rho_from_table3": rho},
         "verified": {}, "solver": None},
    ]
    if hinf_d is not None:
        dd = hinf_d.to_dict()
        dd["verified"] = {"max_lmi_eig": hinf_d.certificate.max_lmi_eig}
        dd["design_plant"] = "Table 2 nominal (ms = 303 kg)"
        dd["note"] = "full state incl. tyre deflection x1 - x_r (not measurable in practice)"
        out["designs"].append(dd)
    out["hinf_note"] = hinf_note

    # ---------------- 1. one batched run per design: nominal, corner, sine sweeps ---------
    # One simulate call per design serves three scenarios (batch index 0: Table 1 plant,
    # 1: the corner, 2..: Table 1 plant under small sines): compile time, not the batch,
    # dominates the cost of a 10 s scan on CPU.
    t0 = time.perf_counter()
    sw = cfg["sweep"]
    t, zr, w = road(cfg, dt, H)
    n_steps = t.shape[0]
    se = _save_every(dt, cfg["sim"]["save_dt"], n_steps)
    f_sw = np.logspace(np.log10(sw["f_min"]), np.log10(sw["f_max"]), int(sw["n_freq"]))
    zr_sw, w_sw = ramped_sine(t[None, :], sw["amplitude"], f_sw[:, None], sw["ramp"])
    W = jnp.concatenate([jnp.broadcast_to(w[None], (2,) + w.shape), w_sw[..., None]], axis=0)
    nb = W.shape[0]
    pars = {k: np.full(nb, TRUE[k]) for k in ("ms", "ks", "cs")}
    for k in CORNER:
        pars[k][1] = CORNER[k]
    pb_main = make_plant(**{k: jnp.asarray(v) for k, v in pars.items()})
    # the road the plant felt: the integral of the zero-order-held velocity (differs from
    # the closed form by O(dt) in phase, which would swamp x2 = x[0] + x[2] + z_r at 15 Hz)
    zr_felt = np.concatenate([np.zeros((nb, 1)), np.cumsum(np.asarray(W[..., 0]), 1)[:, :-1]
                              * dt], axis=1)
    sims, m_nom, corner_m = {}, {}, {}
    for name, ctrl in designs.items():
        r = simulate(pb_main, ctrl, W, dt=dt, save_every=se, save_states=True,
                     divergence_bound=bound)
        sims[name] = r
        sm = common.to_jsonable({k: np.asarray(v) for k, v in metrics.summary(r).items()})
        m_nom[name] = {k: v[0] for k, v in sm.items()}
        corner_m[name] = {k: v[1] for k, v in sm.items()}
    plant = make_plant()
    traces = {name: trace(plant, laws[name], w[:, 0], zr_felt[0], dt, se) for name in laws}
    ts = np.asarray(sims["passive"].t)
    zr_s = zr_felt[0, ::se]
    x2 = {}
    for name, r in sims.items():
        x = np.asarray(r.x[0])
        x2[name] = x[:, 0] + x[:, 2] + zr_s
        # full-rate peak of x2 where the trace has it; the 1 ms record otherwise
        m_nom[name]["peak_sprung_disp"] = (traces[name]["peak_x2"] if name in traces
                                          else float(np.max(np.abs(x2[name]))))
        m_nom[name]["rms_sprung_disp"] = float(np.sqrt(np.mean(x2[name] ** 2)))
    for name, tr in traces.items():
        m_nom[name]["peak_manifold"] = tr["peak_s"]
        m_nom[name]["final_params"] = tr["a"][-1].tolist()
        m_nom[name]["trace_matches_simulate"] = float(
            np.max(np.abs(tr["x"] - np.asarray(sims[name].x[0]))))
    target = controllers.SkyhookTarget(g["C_t"], g["K_t"])
    xt, _ = target.response(jnp.asarray(np.asarray(zr)[::se]), ts[1] - ts[0])
    xt = np.asarray(xt)
    m_nom["targeted_dynamics"] = {"peak_sprung_disp": float(np.max(np.abs(xt))),
                                  "base": "road x_r (spec/003 [A])"}
    # corner: what happened before the divergence flag froze the sample
    for name, r in sims.items():
        m = corner_m[name]
        x = np.asarray(r.x[1])
        tt = np.asarray(r.t)
        dat = int(np.asarray(r.diverged_at[1]))
        ok = np.arange(x.shape[0]) * se < dat
        m["diverged_at_s"] = dat * dt if m["diverged"] else None
        m["peak_defl_before_divergence"] = float(np.max(np.abs(x[ok, 0])))
        m["peak_force_before_divergence"] = float(np.max(np.abs(np.asarray(r.u[1])[ok, 0])))
        last = tt >= H - 1.0
        m["defl_amplitude_last_1s"] = (float(np.max(np.abs(x[last & ok, 0])))
                                       if np.any(last & ok) else None)
    # sweeps: least-squares sin/cos fit over whole periods of the second half of the record
    sweep = {"frequency_hz": f_sw.tolist(), "amplitude": sw["amplitude"], "dt": dt,
             "horizon": H, "ramp": sw["ramp"],
             "profile": "z_r = A r(t) sin(2 pi f t), r = (1 - cos(pi t / ramp)) / 2 for "
                        "t < ramp, else 1 (a soft start keeps the nearly undamped wheel-hop "
                        "mode of the laws from ringing through the fit)",
             "fit": "least squares sin/cos at f over whole periods of the second half of "
                    "the record; x2 from the road the plant felt"}
    for name, r in sims.items():
        x = np.asarray(r.x[2:])
        tt = np.asarray(r.t)
        x2s = x[..., 0] + x[..., 2] + zr_felt[2:, ::se]
        acc = np.asarray(r.z[2:])[..., 0]
        mags, maga = [], []
        for i, f in enumerate(f_sw):
            npd = max(1, int(np.floor((tt[-1] / 2) * f)))
            sel = tt >= tt[-1] - npd / f
            M = np.stack([np.sin(2 * np.pi * f * tt[sel]), np.cos(2 * np.pi * f * tt[sel])], 1)
            for sig, lst in ((x2s[i], mags), (acc[i], maga)):
                c, *_ = np.linalg.lstsq(M, sig[sel], rcond=None)
                lst.append(float(np.hypot(*c) / sw["amplitude"]))
        sweep[name] = {"disp_gain": mags, "acc_gain": maga}
    timings["nominal_corner_sweep"] = time.perf_counter() - t0
    tick(3)

    # ---------------- 2. convergence in dt --------------------------------------------------
    t0 = time.perf_counter()
    conv = None
    if cfg["convergence"]["enabled"]:
        keys = ("rms_body_acc", "peak_body_acc", "peak_defl", "rms_defl", "peak_force",
                "rms_force")
        Hv = float(cfg["convergence"]["horizon"])
        conv = {"dt": dt, "dt_half": dt / 2, "horizon": Hv, "metrics": {}, "rel_change": {},
                "metrics_dt": {}}
        worst = 0.0
        laws_half = make_laws(cfg, dt / 2)
        for name, ctrl in laws.items():
            if abs(Hv - H) < 1e-12:
                m1 = m_nom[name]
            else:
                m1 = _metrics(simulate(plant, ctrl, road(cfg, dt, Hv)[2], dt=dt,
                                       divergence_bound=bound))
            r2 = simulate(plant, laws_half[name], road(cfg, dt / 2, Hv)[2], dt=dt / 2,
                          divergence_bound=bound)
            mh = _metrics(r2)
            rel = {k: abs(mh[k] - m1[k]) / abs(m1[k]) for k in keys}
            conv["metrics_dt"][name] = {k: m1[k] for k in keys}
            conv["metrics"][name] = {k: mh[k] for k in keys}
            conv["rel_change"][name] = rel
            worst = max(worst, max(rel.values()))
        conv["max_rel_change"] = worst
        conv["passes_1pct"] = bool(worst < 0.01)
    out["convergence"] = conv
    timings["convergence"] = time.perf_counter() - t0
    tick()

    # ---------------- 3. linearised loop ----------------------------------------------------
    Ku = nominal_law_gain(cfg)
    lin = {}
    for label, p in (("nominal", {}), ("corner", CORNER)):
        A, *_ = linear_loop(_lin_params(cfg, p), Ku=Ku)
        ev = np.linalg.eigvals(A)
        ev = ev[np.argsort(-ev.real)]
        lin[label] = {"plant_params": {**cfg["plant"], **p},
                      "eigenvalues": [[float(e.real), float(e.imag)] for e in ev],
                      "spectral_abscissa": float(ev.real.max()),
                      "stable": bool(ev.real.max() < 0)}
    Ap, *_ = linear_loop(_lin_params(cfg, {}))
    lin["passive_nominal_eigenvalues"] = [[float(e.real), float(e.imag)]
                                          for e in np.linalg.eigvals(Ap[:4, :4])]
    lin["target_poles"] = [[float(e.real), float(e.imag)] for e in np.asarray(target.poles())]
    if hinf_d is not None:
        Kh, Dh = state_feedback_gain5(hinf_d.gain)
        for label, p in (("nominal", {}), ("corner", CORNER)):
            A, *_ = linear_loop(_lin_params(cfg, p), Ku=Kh, Dr=Dh)
            # zeta is not part of the state-feedback loop (row 4 only filters the gap)
            lin[f"hinf_{label}_spectral_abscissa"] = float(
                np.linalg.eigvals(A[:4, :4]).real.max())
    out["linearised"] = lin

    om_lin = 2 * np.pi * np.logspace(-2, np.log10(30.0), 400)
    lin_fr = {"passive": freq_response(*linear_loop(_lin_params(cfg, {})), om_lin),
              "nominal_law": freq_response(*linear_loop(_lin_params(cfg, {}), Ku=Ku), om_lin)}
    if hinf_d is not None:
        lin_fr["hinf"] = freq_response(*linear_loop(_lin_params(cfg, {}), Ku=Kh, Dr=Dh), om_lin)
    jw = 1j * om_lin
    lin_fr["targeted_dynamics"] = np.stack(
        [g["K_t"] / (jw**2 + g["C_t"] * jw + g["K_t"]),
         jw**2 * g["K_t"] / (jw**2 + g["C_t"] * jw + g["K_t"])], axis=1)
    out["frequency_response"] = {"sweep": sweep, "linear_check": {}}
    checks = [("passive", None, 0.0), ("adaptive", Ku, 0.0), ("adaptive_robust", Ku, 0.0)]
    if hinf_d is not None:
        checks.append(("hinf", Kh, Dh))
    for name, K5, D5 in checks:
        G = freq_response(*linear_loop(_lin_params(cfg, {}), Ku=K5, Dr=D5), 2 * np.pi * f_sw)
        rel = np.abs(np.abs(G[:, 0]) - sweep[name]["disp_gain"]) / np.abs(G[:, 0])
        out["frequency_response"]["linear_check"][name] = {
            "disp_gain_linear": np.abs(G[:, 0]).tolist(),
            "acc_gain_linear": np.abs(G[:, 1]).tolist(),
            "rel_diff_disp": rel.tolist(), "max_rel_diff_disp": float(rel.max())}

    # ---------------- 5. Monte Carlo ---------------------------------------------------------
    t0 = time.perf_counter()
    mc = cfg["mc"]
    N, dtm, Hm = int(mc["n"]), float(mc["dt"]), float(mc["horizon"])
    key = jax.random.PRNGKey(int(cfg.get("seed", 0)))
    u3 = np.asarray(jax.random.uniform(key, (N, 3)))
    ms_s = TRUE["ms"] + 100.0 * u3[:, 0]
    ks_s = TRUE["ks"] * (0.9 + 0.2 * u3[:, 1])
    cs_s = TRUE["cs"] * (0.9 + 0.2 * u3[:, 2])
    pb = make_plant(ms=jnp.asarray(ms_s), ks=jnp.asarray(ks_s), cs=jnp.asarray(cs_s))
    _, _, wm = road(cfg, dtm, Hm)
    lin_unstable = np.array([
        np.linalg.eigvals(linear_loop(_lin_params(cfg, {"ms": a, "ks": b, "cs": c}),
                                      Ku=Ku)[0]).real.max() >= 0
        for a, b, c in zip(ms_s, ks_s, cs_s)])
    mc_designs = {**make_laws(cfg, dtm)}
    if hinf_d is not None:
        mc_designs["hinf"] = designs["hinf"]
    mc_out = {"n": N, "dt": dtm, "horizon": Hm, "seed": int(cfg.get("seed", 0)),
              "sampler": "jax.random.uniform(PRNGKey(seed), (n, 3)): ms = 253 + 100 u0, "
                         "ks = 16434 (0.9 + 0.2 u1), cs = 1345 (0.9 + 0.2 u2)",
              "disturbance": _sine_desc(cfg), "divergence_bound": bound,
              "fraction_linearised_unstable_nominal_law": float(lin_unstable.mean()),
              "designs": {}}
    mc_raw = {}
    for name, ctrl in mc_designs.items():
        r = simulate(pb, ctrl, wm, dt=dtm, divergence_bound=bound)
        sm = {k: np.asarray(v) for k, v in metrics.summary(r).items()}
        div = sm["diverged"]
        ok = ~div
        st = {"fraction_diverged": float(div.mean()), "n_diverged": int(div.sum())}
        if name in laws:
            st["diverged_given_linear_unstable"] = (float(div[lin_unstable].mean())
                                                    if lin_unstable.any() else None)
            st["diverged_given_linear_stable"] = (float(div[~lin_unstable].mean())
                                                  if (~lin_unstable).any() else None)
        for k in ("peak_force", "peak_defl", "rms_body_acc"):
            v = sm[k][ok]
            st[k] = ({"median": float(np.median(v)), "p95": float(np.percentile(v, 95)),
                      "max": float(v.max()), "n": int(v.size)} if v.size else None)
        mc_out["designs"][name] = st
        mc_raw[name] = sm
    out["montecarlo"] = mc_out
    timings["montecarlo"] = time.perf_counter() - t0
    tick()

    # ---------------- results ---------------------------------------------------------------
    out["scenarios"] = [
        _scenario("sine_nominal", cfg, dt, H, dict(cfg["plant"]), _sine_desc(cfg), m_nom),
        _scenario("sine_corner", cfg, dt, H, {**cfg["plant"], **CORNER}, _sine_desc(cfg),
                  corner_m, linearised=lin["corner"]),
    ]
    out["reported"] = REPORTED
    out["rho_table3"] = rho
    out["timings_s"] = timings

    # ---------------- figures ---------------------------------------------------------------
    figs = []
    colors = {"passive": "0.5", "adaptive": "C0", "adaptive_robust": "C3", "hinf": "C2"}
    labels = {"passive": "passive", "adaptive": "adaptive (Zuo)",
              "adaptive_robust": "adaptive-robust (Burkan)", "hinf": "H-inf state feedback"}

    def tplot(fname, title, ylabel, series, extra=None):
        fig, ax = plt.subplots(figsize=(7, 3.4))
        for name, y in series.items():
            ax.plot(ts, y, color=colors.get(name), lw=1.0, label=labels.get(name, name))
        if extra:
            extra(ax)
        ax.set(xlabel="t [s]", ylabel=ylabel, title=title)
        ax.grid(alpha=0.3)
        ax.legend(fontsize=8, loc="upper right")
        figs.append(common.save_figure(fig, out_dir / fname))

    tplot("fig4_sprung_displacement.png", "Fig. 4: sprung displacement x2", "x2 [m]", x2,
          lambda ax: ax.plot(ts, xt, "k--", lw=1.0, label="targeted dynamics"))
    fig, axs = plt.subplots(2, 1, figsize=(7, 4.6), sharex=True)
    axs[0].plot(ts, zr_s, "k", lw=1.0)
    axs[0].set(ylabel="x_r [m]", title="road (Fig. 3 stand-in) and targeted dynamics")
    axs[1].plot(ts, xt, "k--", lw=1.0, label="target x_t")
    for name in laws:
        axs[1].plot(ts, x2[name], color=colors[name], lw=1.0, label=labels[name])
    axs[1].set(xlabel="t [s]", ylabel="x2 [m]")
    axs[1].legend(fontsize=8)
    figs.append(common.save_figure(fig, out_dir / "fig4b_target_zoom.png"))
    tplot("fig5_manifold.png", "Fig. 5: manifold s = x2' + zeta", "s [m/s]",
          {n: traces[n]["s"] for n in laws})
    ia, idf, iu = (plant.output_index(k) for k in ("body_acc", "defl", "force"))
    tplot("fig6_acceleration.png", "Fig. 6: sprung acceleration", "x2'' [m/s^2]",
          {n: np.asarray(r.z[0])[:, ia] for n, r in sims.items()})
    tplot("fig7_suspension_gap.png", "Fig. 7: suspension gap x2 - x1", "x2 - x1 [m]",
          {n: np.asarray(r.z[0])[:, idf] for n, r in sims.items()})
    tplot("fig8_control_force.png", "Fig. 8: control force", "u [N]",
          {n: np.asarray(r.u[0])[:, 0] for n, r in sims.items() if n != "passive"})
    fhz = om_lin / (2 * np.pi)
    for j, (fname, title, yl, skey) in enumerate((
            ("fig9_freq_displacement.png", "Fig. 9: |X2 / X_r|", "|X2/Xr|", "disp_gain"),
            ("fig10_freq_acceleration.png", "Fig. 10: |s^2 X2 / X_r|", "|s^2 X2/Xr| [1/s^2]",
             "acc_gain"))):
        fig, ax = plt.subplots(figsize=(6.5, 4))
        for key, G in lin_fr.items():
            c = {"passive": colors["passive"], "nominal_law": "C3", "hinf": "C2",
                 "targeted_dynamics": "k"}[key]
            ax.loglog(fhz, np.abs(G[:, j]), color=c, ls="--" if key == "targeted_dynamics"
                      else "-", lw=1.0, label=f"linear: {key}")
        mk = {"passive": "o", "adaptive": "s", "adaptive_robust": "x", "hinf": "^"}
        for name in sims:
            ax.loglog(f_sw, sweep[name][skey], mk[name], color=colors[name], ms=5, mfc="none",
                      label=f"sweep: {labels[name]}")
        ax.set(xlabel="f [Hz]", ylabel=yl, title=title)
        ax.grid(alpha=0.3, which="both")
        ax.legend(fontsize=7)
        figs.append(common.save_figure(fig, out_dir / fname))
    fig, axs = plt.subplots(2, 1, figsize=(7, 5), sharex=True)
    for name, r in sims.items():
        x = np.asarray(r.x[1])
        tt = np.asarray(r.t)
        ok = np.arange(x.shape[0]) * se < int(np.asarray(r.diverged_at[1]))
        axs[0].plot(tt[ok], x[ok, 0], color=colors[name], lw=0.8, label=labels[name])
        axs[1].plot(tt[ok], np.asarray(r.u[1])[ok, 0], color=colors[name], lw=0.8)
    axs[0].set(ylabel="x2 - x1 [m]", title="corner ms = 253, ks +10 %, cs -10 % "
               f"(linearised abscissa {lin['corner']['spectral_abscissa']:+.2f} 1/s)")
    axs[0].set_ylim(-0.3, 0.3)
    axs[1].set(xlabel="t [s]", ylabel="u [N]")
    axs[1].set_ylim(-2e4, 2e4)
    axs[0].legend(fontsize=8)
    figs.append(common.save_figure(fig, out_dir / "corner_response.png"))
    fig, ax = plt.subplots(figsize=(6, 4))
    dz = mc_raw["adaptive"]["diverged"]
    ax.scatter(cs_s[~dz], ms_s[~dz], s=8, c="C0", label="adaptive bounded")
    ax.scatter(cs_s[dz], ms_s[dz], s=8, c="C3", marker="x", label="adaptive diverged")
    ax.axvline(a0_of(cfg)[0], color="k", lw=0.8, ls=":", label="c0 (nominal)")
    ax.set(xlabel="cs [N s/m]", ylabel="ms [kg]", title="Monte Carlo: Zuo law divergence")
    ax.legend(fontsize=8)
    figs.append(common.save_figure(fig, out_dir / "mc_divergence.png"))
    out["figures"] = figs
    tick(n_units(cfg) - 5)
    return out


def summary_rows(res: dict) -> list[dict]:
    rows = []
    for sc in res["scenarios"]:
        for d, m in sc["metrics"].items():
            if "rms_body_acc" not in m:
                continue
            rows.append({"experiment": NAME, "case": sc["name"], "design": d,
                         "scenario": sc["name"], "metric": "rms_body_acc",
                         "value": m["rms_body_acc"], "peak_defl_ratio": m.get("peak_defl_ratio"),
                         "diverged": m.get("diverged")})
    for d, st in res.get("montecarlo", {}).get("designs", {}).items():
        rows.append({"experiment": NAME, "case": "montecarlo", "design": d,
                     "scenario": "box", "metric": "fraction_diverged",
                     "value": st["fraction_diverged"]})
    return rows
