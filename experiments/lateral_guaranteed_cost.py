"""Seed 004: robust guaranteed-cost state-delayed lateral control (RGCSC vs RGCC).

What runs (see docs/reproduction.md for paper vs ours):

1. **Designs** at 30 and 100 km/h, ``Q = I``, ``R`` in ``design.R_values`` (1 and 1000):
   Theorem 2 (RGCSC) and the delay-free RGCC (:mod:`jaxsusp.synthesis.guaranteed_cost`), each
   certificate re-verified; the guaranteed cost against the simulated cost ``J`` on the
   linear state-delayed plant from ``phi0`` at ``Ne = -1, 0, 1``; closed-loop eigenvalues,
   state-delay stability at ``tau`` and the exact *transport*-delay margin of the physical
   loop (linear single-track + actuator lag, :func:`jaxsusp.synthesis.analysis.delay_margin`).
2. **Tier 1** (the paper's model): yaw-rate tracking on the linear state-delayed model at the
   uncertainty corners: step steer at 30 km/h, single lane change at 100 km/h.
3. **Tier 2**: the same manoeuvres on the nonlinear single-track plant
   (:mod:`jaxsusp.lateral`, Dugoff and magic-formula tyres) with a 0 and 80 ms transport delay
   on the AFS command and a 50 ms actuator lag.
4. **Monte Carlo** (lane change at 100 km/h): cornering stiffness +-20 % (front and rear
   independent), friction 0.5-1.0, transport delay 0-120 ms, seeded from ``cfg["seed"]``;
   the stability map.
5. **Weight sweep**: transport-delay margins of both designs against ``R`` -- where the
   RGCSC/RGCC comparison means something under a physical delay.

Every nonlinear run goes through one ``jax.jit``-compiled simulator call per tyre model and
batch size (the batches are padded to ``mc.chunk``), so compilation is paid once.

:func:`run` is the stage list :data:`STAGES` (:class:`jaxsusp.experiments.common.Stage`): each
step a small function with a typed output (:class:`Designs`, :class:`Tier1`, :class:`Tier2`,
:class:`MonteCarlo`, :class:`WeightSweep`, ...), timed and checkpointed by
:func:`jaxsusp.experiments.common.run_stages`; the last stage assembles ``results.json``.
"""
from __future__ import annotations

import copy
import dataclasses
import math

import jax
import jax.numpy as jnp
import numpy as np

from jaxsusp.experiments import common, config, records
from jaxsusp import controllers, delays, lateral, montecarlo, plants, roads
from jaxsusp.simulate import simulate
from jaxsusp.synthesis import analysis
from jaxsusp.synthesis import guaranteed_cost as gc

NAME = "lateral_guaranteed_cost"
PAPER = ("Jin, Yin, Bian, Li, \"Robust guaranteed cost state-delayed vehicle lateral stability "
         "control with applications to in-wheel-motor-driven electric vehicles\", "
         "American Control Conference (ACC), 2015")
DEG = 180.0 / math.pi
KMH = 3.6

STATE = ("side_slip [rad]", "yaw_rate [rad/s]")
INPUT = "AFS correction of the front road-wheel angle [rad]"
# one colour per design family in every figure (the paper's curve names)
COLOURS = {"rgcsc": "tab:blue", "rgcc": "tab:orange", "no_afs": "tab:gray"}


def label(name: str) -> str:
    """Paper's curve name of a design key: ``rgcsc_100kmh_R1`` -> ``RGCSC (R = 1)``."""
    if name == "no_afs":
        return "no AFS"
    parts = name.split("_")
    return f"{parts[0].upper()} (R = {parts[-1][1:]})"


# Jin et al. Table 1 (m read as the total mass; our reading, see docs/reproduction.md)
VEHICLE = dict(m=1000.0, Iz=781.6, lf=1.1, lr=1.3, Cf=25325.0, Cr=27280.0)


def default_config(quick: bool) -> dict:
    return {
        "sim": {"dt": 1e-3, "horizon": 10.0, "save_every": 10,
                "cost_dt": 5e-4 if quick else 1e-4,
                "cost_horizon": 1.5 if quick else 2.0},
        "vehicle": {**VEHICLE, "Cf_spread": 0.2, "Cr_spread": 0.2, "h": 0.5, "T_act": 0.05,
                    "k_speed": 2.0, "mu": 1.0},
        "design": {"speeds_kmh": [30.0, 100.0], "R_values": [1.0, 1000.0], "Q_diag": [1.0, 1.0],
                   "phi0": [0.02, 0.1], "tau": 0.08},
        "manoeuvre": {"steering_ratio": roads.STEERING_RATIO,
                      "step_sw_deg": 15.0, "step_start": 2.0, "step_ramp": 0.2,
                      "step_speed_kmh": 30.0,
                      "slc_sw_deg": 40.0, "slc_start": 2.0, "slc_period": 4.0,
                      "slc_speed_kmh": 100.0,
                      "late_window": [6.0, 10.0], "tail_window": [8.0, 10.0]},
        "tier2": {"transport_delays": [0.0, 0.08],
                  "tyres": ["dugoff"] if quick else ["dugoff", "pacejka"]},
        "mc": {"n_samples": 64 if quick else 2000, "chunk": 64 if quick else 500,
               "stiffness_spread": 0.2, "mu": [0.5, 1.0], "delay": [0.0, 0.12],
               "tyre": "dugoff", "tail_rms_deg_s": 0.5, "beta_max_deg": 20.0},
        "sweep": {"R_values": [1.0, 10.0, 100.0, 1000.0] if quick else
                  [1.0, 3.0, 10.0, 30.0, 100.0, 300.0, 1000.0, 3000.0],
                  "Q_diags": [[1.0, 1.0], [100.0, 1.0], [1.0, 100.0]] if quick else
                  [[1.0, 1.0], [100.0, 1.0], [1.0, 100.0], [0.01, 1.0], [1.0, 0.01]],
                  "min_yaw_gain": 0.05},
    }


CONFIG_SPEC = {
    "vehicle.mu": config.S("(0, 2]", "", "tyre-road friction coefficient"),
    "vehicle.h": config.S("(0, 5]", "m", "centre-of-gravity height"),
    "vehicle.T_act": config.S("[0, 10]", "s", "actuator time constant (0: none)"),
    "vehicle.k_speed": config.S("[0, 1e3]", "1/s", "speed-controller gain"),
    "design.speeds_kmh": config.S("(0, 360]", "km/h", "design speed", nonempty=True),
    "design.R_values": config.S("(0, 1e9]", "", "control weight", nonempty=True),
    "design.Q_diag": config.S("(0, 1e9]", "", "state weight", length=2),
    "design.phi0": config.S("[-10, 10]", "", "delay-term coefficient", length=2),
    "manoeuvre.steering_ratio": config.S("(0, 100]", "", "steering ratio"),
    "manoeuvre.step_ramp": config.S("(0, 3600]", "s", "ramp duration"),
    "manoeuvre.slc_period": config.S("(0, 3600]", "s", "lane-change period"),
    "manoeuvre.late_window": config.pair("[0, 3600]", "s", "time window"),
    "manoeuvre.tail_window": config.pair("[0, 3600]", "s", "time window"),
    "tier2.tyres": config.S(what="tyre model", choices=lateral.TYRES, nonempty=True),
    "mc.tyre": config.S(what="tyre model", choices=lateral.TYRES),
    "mc.mu": config.pair("(0, 2]", "", "friction coefficient range"),
    "mc.delay": config.S("[0, 10]", "s", "delay range", length=2),
    "mc.tail_rms_deg_s": config.S("(0, 1e3]", "deg/s", "tail RMS yaw-rate bound"),
    "mc.beta_max_deg": config.S("(0, 90]", "deg", "side-slip bound"),
    "sweep.R_values": config.S("(0, 1e9]", "", "control weight", nonempty=True),
    "sweep.Q_diags": config.S("(0, 1e9]", "", "state weights", nonempty=True),
    "sweep.min_yaw_gain": config.S("[0, 1e3]", "", "yaw-rate gain"),
}


def validate_config(cfg: dict) -> None:
    """Manoeuvres, windows and delays inside the record."""
    config.check_steps(cfg, "sim.dt", "sim.horizon")
    config.check_steps(cfg, "sim.cost_dt", "sim.cost_horizon")
    for key in ("manoeuvre.step_start", "manoeuvre.slc_start", "tier2.transport_delays",
                "mc.delay", "design.tau"):
        config.check_before(cfg, key, "sim.horizon")
    lo, hi = cfg["mc"]["delay"]
    if lo > hi:
        raise config.ConfigError(f"mc.delay = [{lo:g}, {hi:g}] s must be [lo, hi] with lo <= hi")
    for key in ("late_window", "tail_window"):
        win, h = cfg["manoeuvre"][key], cfg["sim"]["horizon"]
        if win[1] > h:
            raise config.ConfigError(f"manoeuvre.{key} = {win} s must end within "
                                     f"sim.horizon = {h:g} s: allowed [0, {h:g}] s")
    if any(len(q) != 2 for q in cfg["sweep"]["Q_diags"]):
        raise config.ConfigError(f"sweep.Q_diags = {cfg['sweep']['Q_diags']} must be a list "
                                 f"of [q_beta, q_r] pairs")


def n_units(cfg) -> int:
    """Progress steps of :func:`run`: those its :data:`STAGES` report (5)."""
    return common.n_stage_units(STAGES, cfg)


# --------------------------------------------------------------------------------------
# designs


def _linear(cfg, vx, sign=1.0):
    """``(LinearPlant, LateralUncertainty)`` of the paper's model at ``vx`` [m/s]."""
    v = cfg["vehicle"]
    key = (tuple(float(v[k]) for k in ("m", "Iz", "lf", "lr", "Cf", "Cr", "Cf_spread",
                                       "Cr_spread")), float(vx), float(sign))
    if key not in _LINEAR_CACHE:  # the weight sweep asks for the same two plants ~60 times
        _LINEAR_CACHE[key] = plants.bicycle_lateral(
            v["m"], v["Iz"], v["lf"], v["lr"], v["Cf"], v["Cr"], vx, Cf_spread=v["Cf_spread"],
            Cr_spread=v["Cr_spread"], delay_sign=sign)
    return _LINEAR_CACHE[key]


_LINEAR_CACHE: dict = {}


def _design_pair(cfg, vx, R, Q_diag=None):
    """``(data, RGCSC design, RGCC design)`` at ``vx`` [m/s] with ``Q = diag(Q_diag)``."""
    d = gc.lateral_data(*_linear(cfg, vx))
    Q = np.diag(cfg["design"]["Q_diag"] if Q_diag is None else Q_diag)
    phi0 = np.asarray(cfg["design"]["phi0"])
    kw = dict(Q=Q, R=R, phi0=phi0, vx=vx)
    tag = f"{vx * KMH:.0f}kmh_R{R:g}"
    a = gc.rgcsc(d["A"], d["Ad"], d["B"], d["Aa"], d["Adt"], d["Bu"], tau=cfg["design"]["tau"],
                 name=f"rgcsc_{tag}", **kw)
    b = gc.rgcc(d["A"], d["B"], d["Aa"], d["Bu"], name=f"rgcc_{tag}", **kw)
    return d, a, b


def _margin_row(d, K, T_act, corners=(-1.0, 0.0, 1.0), tau=0.08):
    """Transport-delay margins [s] of gain ``K`` (min over the corners, with and without the
    actuator lag ``T_act`` [s]) and whether they exceed ``tau``."""
    m = min(transport_delay_margin(d, K, T_act, ne) for ne in corners)
    m0 = min(transport_delay_margin(d, K, 0.0, ne) for ne in corners)
    return {"gain": np.asarray(K).tolist(), "transport_delay_margin_s": m,
            "delay_independent_stable": bool(np.isinf(m)), "stable_80ms": bool(m > tau),
            "transport_delay_margin_no_lag_s": m0, "stable_80ms_no_lag": bool(m0 > tau)}


def transport_delay_margin(d, K, T_act, ne=0.0):
    """Exact delay margin [s] of ``x' = (A + Aa ne) x + (B + Bu ne) Delta``,
    ``T_act Delta' = K x(t - tau) - Delta`` (the physical loop linearised: no state delay).

    ``d``: :func:`jaxsusp.synthesis.guaranteed_cost.lateral_data` dict; ``K`` ``(1, 2)``; ``T_act``
    [s] (0: no lag). ``inf`` if the loop is delay-independently stable, 0 if unstable at 0.
    """
    A = d["A"] + ne * d["Aa"]
    B = d["B"] + ne * d["Bu"]
    K = np.atleast_2d(K)
    if T_act > 0:
        Aa = np.block([[A, B], [np.zeros((1, 2)), -np.ones((1, 1)) / T_act]])
        Ba = np.vstack([np.zeros((2, 1)), np.ones((1, 1)) / T_act])
        Ka = np.hstack([K, np.zeros((1, 1))])
    else:
        Aa, Ba, Ka = A, B, K
    try:
        return float(analysis.delay_margin(Aa, Ba, Ka))
    except ValueError:
        return 0.0


def _verify_design(des, d, cfg):
    """Independent checks of one design (numpy / scipy): eigenvalues and delay stability at
    the corners, transport-delay margins."""
    K = des.gain
    tau = cfg["design"]["tau"]
    T_act = cfg["vehicle"]["T_act"]
    out = {"max_lmi_eig": des.certificate.max_lmi_eig, "corners": []}
    for ne, Acl, Adc in gc.closed_loop_corners(d["A"], d["Ad"], d["B"], d["Aa"], d["Adt"],
                                               d["Bu"], K):
        ev = np.linalg.eigvals(Acl)
        out["corners"].append({
            "Ne": ne,
            "eig_delay_free": [[float(e.real), float(e.imag)] for e in ev],
            "hurwitz_delay_free": bool(np.max(ev.real) < 0),
            "state_delay_stable": bool(analysis.delay_stable(Acl, Adc, tau)),
            "transport_delay_margin_s": transport_delay_margin(d, K, T_act, ne),
            "transport_delay_margin_no_lag_s": transport_delay_margin(d, K, 0.0, ne),
        })
    m = [c["transport_delay_margin_s"] for c in out["corners"]]
    m0 = [c["transport_delay_margin_no_lag_s"] for c in out["corners"]]
    out["transport_delay_margin_s"] = min(m)  # inf (JSON null): delay-independent stability
    out["delay_independent_under_transport_delay"] = bool(np.isinf(min(m)))
    out["stable_with_80ms_transport_delay"] = bool(min(m) > 0.08)
    out["transport_delay_margin_no_lag_s"] = min(m0)
    out["state_delay_stable_all_corners"] = all(c["state_delay_stable"] for c in out["corners"])
    return out


# --------------------------------------------------------------------------------------
# linear simulations (tier 1 and the cost check)


def _stack_plants(items):
    """Batch of LinearPlant from a list (same structure): stacks the array fields."""
    # numpy stacking: one device transfer per field instead of an eager jnp op per leaf
    return jax.tree_util.tree_map(lambda *a: jnp.asarray(np.stack([np.asarray(x) for x in a])),
                                  *items)


def _cost_plant(plant, unc, ne, Q, R, with_delay=True):
    """Corner plant ``Ne`` with outputs ``[Q^1/2 x; R^1/2 u]`` so ``J = dt sum z'z``."""
    Qh = np.linalg.cholesky(Q).T
    Rh = np.sqrt(np.atleast_2d(R))
    A = np.asarray(plant.A) + ne * np.asarray(unc.Aa)   # numpy: no eager jax ops per corner
    Ad = (np.asarray(plant.A_d) + ne * np.asarray(unc.Ad_tilde)) if with_delay \
        else np.zeros((2, 2))
    B = np.asarray(plant.B_u) + ne * np.asarray(unc.Bu_tilde)
    C = np.vstack([Qh, np.zeros((1, 2))])
    D = np.vstack([np.zeros((2, 1)), Rh])
    return plants.LinearPlant(A, B, np.zeros((2, 1)), C, D, np.zeros((3, 1)),
                              np.full((3,), np.inf), A_d=Ad,
                              output_names=("Qx1", "Qx2", "Ru"), model="bicycle_lateral")


def simulated_costs(cfg, entries):
    """``J = int x'Qx + u'Ru`` from the constant initial function ``phi0`` at every corner,
    with the state delay (``tau``) and without it. ``entries``: list of ``(design, vx)``.

    Returns one dict per entry: ``{"delayed": {Ne: J}, "delay_free": {Ne: J}}``. ZOH-sampled
    control at ``sim.cost_dt`` over ``sim.cost_horizon`` (the loops decay well before).
    """
    Q = np.diag(cfg["design"]["Q_diag"])
    phi0 = jnp.asarray(cfg["design"]["phi0"])
    corners = (-1.0, 0.0, 1.0)
    items, Ks, keys = [], [], []
    for i, (des, vx) in enumerate(entries):
        plant, unc = _linear(cfg, vx)
        R = np.asarray(des.certified["R"])
        for wd in (True, False):
            for ne in corners:
                items.append(_cost_plant(plant, unc, ne, Q, R, wd))
                Ks.append(des.gain)
                keys.append((i, "delayed" if wd else "delay_free", ne))
    P = _stack_plants(items)
    dt, T = cfg["sim"]["cost_dt"], cfg["sim"]["cost_horizon"]
    n = int(round(T / dt))
    res = simulate(P, controllers.StateFeedback(jnp.asarray(np.stack(Ks))), jnp.zeros((n, 1)),
                   dt=dt, x0=jnp.broadcast_to(phi0, (len(items), 2)),
                   state_delay=cfg["design"]["tau"])
    J = np.asarray(res.sum_sq.sum(-1)) * dt
    J = np.where(np.asarray(res.diverged), np.inf, J)
    out = [{"delayed": {}, "delay_free": {}} for _ in entries]
    for (i, kind, ne), j in zip(keys, J):
        out[i][kind][f"{ne:+.0f}"] = float(j)
    return out


def _manoeuvre(cfg, kind, t):
    """Driver road-wheel angle ``(T,)`` [rad], speed [m/s] and the description."""
    mc = cfg["manoeuvre"]
    ratio = mc["steering_ratio"]
    if kind == "step":
        vx = mc["step_speed_kmh"] / KMH
        delta = roads.step_steer(t, np.deg2rad(mc["step_sw_deg"]), mc["step_start"],
                                 mc["step_ramp"], ratio)
        desc = {"kind": "step_steer", "steering_wheel_deg": mc["step_sw_deg"],
                "start": mc["step_start"], "ramp": mc["step_ramp"]}
    else:
        vx = mc["slc_speed_kmh"] / KMH
        delta = roads.single_lane_change(t, np.deg2rad(mc["slc_sw_deg"]), mc["slc_start"],
                                         mc["slc_period"], ratio)
        desc = {"kind": "single_lane_change", "steering_wheel_deg": mc["slc_sw_deg"],
                "start": mc["slc_start"], "period": mc["slc_period"],
                "profile": "A sin(2 pi (t - start) / period) on [start, start + period]"}
    v = cfg["vehicle"]
    kus = roads.understeer_gradient(v["m"], v["lf"], v["lr"], v["Cf"], v["Cr"])
    r_ref = roads.yaw_rate_reference(delta, vx, v["lf"], v["lr"], kus)
    desc.update(steering_ratio=ratio, speed=vx, reference="Eq. 28, nominal Cf, Cr",
                kus=float(kus))
    return delta, r_ref, vx, desc


def _tracking_linear_plant(plant, unc, ne):
    """Corner ``ne`` of the state-delayed model with ``w = [delta_drv, r_ref]`` and outputs
    side_slip, yaw_rate, yaw_rate_error, steer_afs, steer_front."""
    A = np.asarray(plant.A) + ne * np.asarray(unc.Aa)
    Ad = np.asarray(plant.A_d) + ne * np.asarray(unc.Ad_tilde)
    B = np.asarray(plant.B_u) + ne * np.asarray(unc.Bu_tilde)
    Bw = np.hstack([B, np.zeros((2, 1))])
    C = np.array([[1.0, 0], [0, 1], [0, 1], [0, 0], [0, 0]])
    Du = np.array([[0.0], [0], [0], [1], [1]])
    Dw = np.array([[0.0, 0], [0, 0], [0, -1], [0, 0], [1, 0]])
    return plants.LinearPlant(A, B, Bw, C, Du, Dw, np.full((5,), np.inf), A_d=Ad,
                              output_names=("side_slip", "yaw_rate", "yaw_rate_error",
                                            "steer_afs", "steer_front"),
                              model="bicycle_lateral")


def _window_metrics(t, z, names, window, tail=(8.0, 10.0)):
    """Per-run metrics from saved outputs ``z`` ``(N, T, p)`` [SI]; degrees in the names.

    ``residual_*``: over ``window`` (6-10 s, after the lane change, as the paper);
    ``tail_rms_*``: over ``tail`` (8-10 s), where every stable loop has settled (the slowest
    closed-loop time constants are ~0.2 s), so a large value means a sustained oscillation.
    """
    i = {n: k for k, n in enumerate(names)}
    e = z[..., i["yaw_rate_error"]]
    late = (t >= window[0]) & (t <= window[1])
    tl = (t >= tail[0]) & (t <= tail[1])
    out = {
        "rms_yaw_rate_error_deg_s": np.sqrt(np.mean(e**2, -1)) * DEG,
        "peak_yaw_rate_error_deg_s": np.max(np.abs(e), -1) * DEG,
        "residual_rms_yaw_rate_error_deg_s": np.sqrt(np.mean(e[..., late] ** 2, -1)) * DEG,
        "residual_peak_yaw_rate_error_deg_s": np.max(np.abs(e[..., late]), -1) * DEG,
        "tail_rms_yaw_rate_error_deg_s": np.sqrt(np.mean(e[..., tl] ** 2, -1)) * DEG,
        "peak_side_slip_deg": np.max(np.abs(z[..., i["side_slip"]]), -1) * DEG,
        "peak_steer_afs_deg": np.max(np.abs(z[..., i["steer_afs"]]), -1) * DEG,
        # the same in SI under the results.json metric names (rad/s, rad), for outside tools
        "rms_yaw_rate_error": np.sqrt(np.mean(e**2, -1)),
        "peak_yaw_rate_error": np.max(np.abs(e), -1),
        "peak_side_slip": np.max(np.abs(z[..., i["side_slip"]]), -1),
        "peak_steer_afs": np.max(np.abs(z[..., i["steer_afs"]]), -1),
    }
    return out


# --------------------------------------------------------------------------------------
# nonlinear simulations (tier 2 and Monte Carlo): one compiled call per tyre and batch size


def _nl_runner(cfg, tyre):
    dt = cfg["sim"]["dt"]
    se = cfg["sim"]["save_every"]
    max_delay = max(cfg["mc"]["delay"][1], max(cfg["tier2"]["transport_delays"]))

    @jax.jit
    def run(params, K, r_ref, w, tau):
        plant = lateral.SingleTrack(
            params["m"], params["Iz"], params["lf"], params["lr"], params["h"], params["Cf"],
            params["Cr"], params["mu"], params["vx"], params["T_act"], params["k_speed"],
            jnp.full((len(lateral.OUTPUT_NAMES),), jnp.inf), tyre=tyre, dt=dt, n_substeps=1)
        ctrl = lateral.YawTracking(K, r_ref, dt=dt, state="single_track")
        res = simulate(plant, ctrl, w, x0=lateral.initial_state(params["vx"],
                                                                  params["vx"].shape),
                       input_delay=delays.PerSample(tau, max_seconds=max_delay),
                       delay_rounding="nearest", save_every=se, divergence_bound=1e3)
        return res.z, res.diverged

    return run


def _nl_batch(cfg, runner, rows, chunk):
    """Run ``rows`` (list of dicts with plant params, K, r_ref, delta, tau) through
    ``runner`` in padded chunks of ``chunk`` (:func:`jaxsusp.montecarlo.map_chunks`);
    returns ``z (N, T, p)``, ``diverged (N,)``."""
    v = cfg["vehicle"]
    keys = ("m", "Iz", "lf", "lr", "h", "Cf", "Cr", "mu", "vx", "T_act", "k_speed")
    args = [np.asarray([r.get(k, v.get(k)) for r in rows], float) for k in keys]
    args += [np.stack([np.asarray(r["K"], float).reshape(1, 2) for r in rows]),
             np.stack([r["r_ref"] for r in rows]),
             np.stack([np.stack([r["delta"], r["r_ref"]], -1) for r in rows]),
             np.asarray([r["tau"] for r in rows], float)]

    def one(*part):
        return runner(dict(zip(keys, part[:len(keys)])), *part[len(keys):])

    z, div = montecarlo.map_chunks(one, args, chunk=chunk, axis_out=0)
    return np.asarray(z), np.asarray(div)


# --------------------------------------------------------------------------------------
# stages: typed outputs, one small function each; run() is the list STAGES

CORNERS = (-1.0, 0.0, 1.0)  # Ne: the uncertainty corners (Cf, Cr at -, 0, + their spread)


@dataclasses.dataclass(frozen=True)
class Designs:
    """The RGCSC / RGCC pairs at every ``design.speeds_kmh`` x ``design.R_values``, keyed by
    design name (``rgcsc_100kmh_R1``, ``rgcc_30kmh_R1000``, ...) in the order designed.

    Attributes:
        vx: name -> design speed [m/s].
        gain: name -> gain ``(1, 2)`` on ``x = [beta [rad], r [rad/s]]`` [rad/rad, rad/(rad/s)].
        record: name -> :meth:`jaxsusp.synthesis.lmi.Design.to_dict` (gain, certified bounds
            with ``guaranteed_cost`` [rad^2 s], solver).
        info: name -> the design's extras (``Z``, ``W``, ``H``, ``eps``, ``wall_seconds`` [s]).
        verified: name -> independent checks (:func:`_verify_design`) with the simulated
            costs ``J`` [rad^2 s] from ``phi0`` and whether the guaranteed cost bounds them.
    """

    vx: dict
    gain: dict
    record: dict
    info: dict
    verified: dict


@dataclasses.dataclass(frozen=True)
class Manoeuvres:
    """Time grids and the two driving manoeuvres shared by tier 1, tier 2 and the Monte Carlo.

    Attributes:
        t: simulation grid ``(T,)`` [s] (``sim.dt`` over ``sim.horizon``).
        ts: saved-sample grid ``(T_s,)`` [s] (every ``sim.save_every``-th sample of ``t``).
        by_kind: ``"step"`` (step steer) / ``"slc"`` (single lane change) ->
            ``(delta (T,) [rad] driver road-wheel angle, r_ref (T,) [rad/s] yaw-rate
            reference, vx [m/s], description dict)`` (:func:`_manoeuvre`).
        speeds_kmh: ``"step"`` / ``"slc"`` -> manoeuvre speed [km/h], which selects the designs.
    """

    t: np.ndarray
    ts: np.ndarray
    by_kind: dict
    speeds_kmh: dict


@dataclasses.dataclass(frozen=True)
class Tier1:
    """Tier-1 runs (linear state-delayed model), ``N`` = manoeuvres x candidates x corners.

    Attributes:
        rows: ``(manoeuvre kind, design name, Ne)`` of each run, ``N`` of them.
        z: saved outputs ``(N, T_s, 5)`` [rad, rad/s] in ``output_names`` order.
        output_names: side_slip, yaw_rate, yaw_rate_error, steer_afs, steer_front.
        metrics: metric name -> ``(N,)`` (:func:`_window_metrics`; units in the names).
        diverged: ``(N,)`` bool, the simulator's divergence flag.
    """

    rows: tuple
    z: np.ndarray
    output_names: tuple
    metrics: dict
    diverged: np.ndarray


@dataclasses.dataclass(frozen=True)
class Runners:
    """Tyre model -> jitted nonlinear simulator (:func:`_nl_runner`), shared by tier 2 and the
    Monte Carlo so each compiles once. Holds closures: this stage is never checkpointed."""

    by_tyre: dict


@dataclasses.dataclass(frozen=True)
class Tier2:
    """Tier-2 runs (nonlinear single-track plant), ``N`` = manoeuvres x delays x candidates.

    Attributes:
        keys: ``(manoeuvre kind, transport delay [s], design name)`` of each run.
        z: tyre -> saved outputs ``(N, T_s, p)`` [SI] in :data:`jaxsusp.lateral.OUTPUT_NAMES`
            order.
        metrics: tyre -> metric name -> ``(N,)`` (:func:`_window_metrics`).
        diverged: tyre -> ``(N,)`` bool.
    """

    keys: tuple
    z: dict
    metrics: dict
    diverged: dict


@dataclasses.dataclass(frozen=True)
class MonteCarlo:
    """Lane change at ``manoeuvre.slc_speed_kmh`` over ``N = mc.n_samples`` sampled plants.

    Attributes:
        cf_factor, cr_factor: ``(N,)`` front / rear cornering-stiffness factors [-].
        mu: ``(N,)`` friction coefficients [-].
        tau: ``(N,)`` transport delays [s], whole steps of ``sim.dt``.
        designs: design names simulated: ``no_afs``, then each pair at the lane-change speed.
        by_design: name -> ``unstable``, ``spun``, ``oscillating`` ``(N,)`` bool and the
            :func:`_window_metrics` arrays ``(N,)``.
    """

    cf_factor: np.ndarray
    cr_factor: np.ndarray
    mu: np.ndarray
    tau: np.ndarray
    designs: tuple
    by_design: dict


@dataclasses.dataclass(frozen=True)
class MonteCarloSummary:
    """Design name -> failure rates [-] (all samples, spins, sustained oscillations, binned
    by friction and by delay), median RMS yaw-rate errors [deg/s] and the smallest sampled
    delay with a failure [s] (``None`` where no sample fails)."""

    by_design: dict


@dataclasses.dataclass(frozen=True)
class WeightSweep:
    """Rows of the weight sweep, one per speed x ``Q_diag`` x ``R``: speed ``vx`` [m/s], the
    weights, and per design family its gain, transport-delay margins [s] (``inf``: delay
    independent), stability at the physical delay and guaranteed cost [rad^2 s]; or
    ``solver_failed``."""

    rows: list


@dataclasses.dataclass(frozen=True)
class SweepSummary:
    """What the sweep and the open-loop structure say, per speed (``"30kmh"``, ...).

    Attributes:
        meaningful: weights where both designs survive the physical delay (and still steer),
            the largest RGCSC margin [s], solver failures.
        open_loop: why the RGCSC gain has a floor: open-loop stability for every state delay
            and Theorem 1's delay-independent LMI without feedback (nominal, robust).
    """

    meaningful: dict
    open_loop: dict


@dataclasses.dataclass(frozen=True)
class Findings:
    """The seed's conclusions (``results["findings"]``); instability flags per design and tyre.

    Attributes:
        q_i_r1_both_unstable_with_80ms_transport_delay: manoeuvre -> ``{design_tyre: bool}``
            at the smallest ``R`` and the largest tier-2 transport delay.
        confirmed: every one of those runs is unstable.
        meaningful_weights: :attr:`SweepSummary.meaningful`.
        rgcsc_gain_floor: :attr:`SweepSummary.open_loop`.
        tier2_80ms_unstable_all_weights: ``"R<R>"`` -> manoeuvre -> ``{design_tyre: bool}``.
        bounds_hold_rgcsc: every RGCSC guaranteed cost bounds its simulated ``J``.
    """

    q_i_r1_both_unstable_with_80ms_transport_delay: dict
    confirmed: bool
    meaningful_weights: dict
    rgcsc_gain_floor: dict
    tier2_80ms_unstable_all_weights: dict
    bounds_hold_rgcsc: bool


def _pyplot():
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def _pair_names(kmh, R):
    """``[RGCSC name, RGCC name]`` of the pair designed at ``kmh`` [km/h] with weight ``R``."""
    tag = f"{kmh:.0f}kmh_R{R:g}"
    return [f"rgcsc_{tag}", f"rgcc_{tag}"]


def _candidates(cfg, designs, kmh):
    """``[(name, gain (1, 2))]``: no AFS (zero gain), then each pair at ``kmh`` [km/h] over
    ``design.R_values``."""
    cands = [("no_afs", np.zeros((1, 2)))]
    for R in cfg["design"]["R_values"]:
        cands += [(n, designs.gain[n]) for n in _pair_names(kmh, R)]
    return cands


# ---- 1. designs


def synthesise_designs(cfg) -> Designs:
    """Stage ``designs``: Theorem 2 (RGCSC) and the delay-free RGCC at every design speed and
    ``R``, each re-verified, its guaranteed cost set against the simulated ``J`` at the
    corners (:func:`simulated_costs`)."""
    found, vx_of, data = {}, {}, {}
    for kmh in cfg["design"]["speeds_kmh"]:
        vx = kmh / KMH
        for R in cfg["design"]["R_values"]:
            d, a, b = _design_pair(cfg, vx, R)
            for des in (a, b):
                found[des.name], vx_of[des.name], data[des.name] = des, vx, d
    costs = simulated_costs(cfg, [(des, vx_of[n]) for n, des in found.items()])
    verified = {n: _cost_check(_verify_design(des, data[n], cfg), des, J)
                for (n, des), J in zip(found.items(), costs)}
    return Designs(vx=vx_of, gain={n: des.gain for n, des in found.items()},
                   record={n: des.to_dict() for n, des in found.items()},
                   info={n: des.info for n, des in found.items()}, verified=verified)


def _cost_check(ver, des, J):
    """``ver`` plus the simulated costs ``J`` (``{"delayed" | "delay_free": {Ne: J}}``,
    [rad^2 s]) and whether the guaranteed cost bounds them (RGCSC on the delayed plant, RGCC
    delay free, as each is certified)."""
    bound = des.certified["guaranteed_cost"]
    kind = "delayed" if des.name.startswith("rgcsc") else "delay_free"
    ver["simulated_cost"] = J
    ver["bound_holds"] = bool(max(J[kind].values()) <= bound)
    ver["bound_holds_on_delayed_plant"] = bool(max(J["delayed"].values()) <= bound)
    ver["max_cost_ratio_delayed"] = max(J["delayed"].values()) / bound
    return ver


def build_manoeuvres(cfg) -> Manoeuvres:
    """Stage ``manoeuvres``: step steer and single lane change on the simulation grid."""
    t = np.asarray(roads.time_grid(cfg["sim"]["dt"], cfg["sim"]["horizon"]))
    mc = cfg["manoeuvre"]
    return Manoeuvres(t=t, ts=t[::cfg["sim"]["save_every"]],
                      by_kind={"step": _manoeuvre(cfg, "step", t),
                               "slc": _manoeuvre(cfg, "slc", t)},
                      speeds_kmh={"step": mc["step_speed_kmh"], "slc": mc["slc_speed_kmh"]})


# ---- 2. tier 1: linear state-delayed model


def run_tier1(cfg, designs, manoeuvres) -> Tier1:
    """Stage ``tier1`` (the paper's model): yaw-rate tracking of each manoeuvre by no AFS and
    every pair at its speed, on the linear state-delayed plant at ``Ne = -1, 0, 1``; one
    batched simulation."""
    dt = cfg["sim"]["dt"]
    items, Ks, rrefs, ws, rows = [], [], [], [], []
    for mk, (delta, r_ref, vx, _) in manoeuvres.by_kind.items():
        plant, unc = _linear(cfg, vx)
        for dname, K in _candidates(cfg, designs, manoeuvres.speeds_kmh[mk]):
            for ne in CORNERS:
                items.append(_tracking_linear_plant(plant, unc, ne))
                Ks.append(np.asarray(K).reshape(1, 2))
                rrefs.append(np.asarray(r_ref))
                ws.append(np.stack([delta, r_ref], -1))
                rows.append((mk, dname, ne))
    P = _stack_plants(items)
    ctrl = lateral.yaw_tracking(jnp.asarray(np.stack(Ks)), jnp.asarray(np.stack(rrefs)), dt=dt)
    r1 = simulate(P, ctrl, jnp.asarray(np.stack(ws)), dt=dt, state_delay=cfg["design"]["tau"],
                  save_every=cfg["sim"]["save_every"])
    z = np.asarray(r1.z)
    m = _window_metrics(manoeuvres.ts, z, P.output_names, cfg["manoeuvre"]["late_window"],
                        cfg["manoeuvre"]["tail_window"])
    return Tier1(rows=tuple(rows), z=z, output_names=tuple(P.output_names), metrics=m,
                 diverged=np.asarray(r1.diverged))


# ---- 3. tier 2: nonlinear plant, transport delay


def build_runners(cfg) -> Runners:
    """Stage ``runners``: one jitted simulator per tyre model of tier 2 and the Monte Carlo."""
    tyres = set(cfg["tier2"]["tyres"]) | {cfg["mc"]["tyre"]}
    return Runners(by_tyre={ty: _nl_runner(cfg, ty) for ty in tyres})


def run_tier2(cfg, designs, manoeuvres, runners) -> Tier2:
    """Stage ``tier2``: the tier-1 manoeuvres and candidates on the nonlinear single-track
    plant, with each ``tier2.transport_delays`` [s] on the AFS command, for each tyre."""
    rows, keys = [], []
    for mk, (delta, r_ref, vx, _) in manoeuvres.by_kind.items():
        cands = _candidates(cfg, designs, manoeuvres.speeds_kmh[mk])
        for tau in cfg["tier2"]["transport_delays"]:
            for dname, K in cands:
                rows.append({"vx": vx, "K": K, "r_ref": np.asarray(r_ref),
                             "delta": np.asarray(delta), "tau": tau})
                keys.append((mk, tau, dname))
    z, metrics, diverged = {}, {}, {}
    for ty in cfg["tier2"]["tyres"]:
        z[ty], diverged[ty] = _nl_batch(cfg, runners.by_tyre[ty], rows, int(cfg["mc"]["chunk"]))
        metrics[ty] = _window_metrics(manoeuvres.ts, z[ty], lateral.OUTPUT_NAMES,
                                      cfg["manoeuvre"]["late_window"],
                                      cfg["manoeuvre"]["tail_window"])
    return Tier2(keys=tuple(keys), z=z, metrics=metrics, diverged=diverged)


def _tier2_run(cfg, tier2, ty, j):
    """Metrics of tier-2 run ``j`` with tyre ``ty`` as floats, with ``diverged`` and
    ``unstable`` (diverged, tail RMS yaw-rate error above ``mc.tail_rms_deg_s`` or peak side
    slip above ``mc.beta_max_deg``)."""
    met = {k: float(val[j]) for k, val in tier2.metrics[ty].items()}
    div = tier2.diverged[ty]
    met["diverged"] = bool(div[j])
    met["unstable"] = bool(div[j] or met["tail_rms_yaw_rate_error_deg_s"]
                           > cfg["mc"]["tail_rms_deg_s"]
                           or met["peak_side_slip_deg"] > cfg["mc"]["beta_max_deg"])
    return met


# ---- figures 2-5


def plot_tracking(cfg, out_dir, manoeuvres, tier1, tier2) -> common.Figures:
    """Stage ``tracking_figures`` (Figs. 2-5): each manoeuvre and ``R``, tier 1 beside tier 2."""
    files = []
    for mk, (_, _, vx, _) in manoeuvres.by_kind.items():
        for R in cfg["design"]["R_values"]:
            fig = _tracking_figure(cfg, manoeuvres, mk, R, tier1, tier2)
            files.append(common.save_figure(fig, f"{out_dir}/{mk}_{vx * KMH:.0f}kmh_R{R:g}.png"))
    return common.Figures(names=tuple(files))


def _tracking_figure(cfg, manoeuvres, mk, R, tier1, tier2):
    """Steering angle, speed and yaw rate [deg, km/h, deg/s] of the pair at ``R``: tier 1 at
    ``Ne = 0`` (left), tier 2 with the first tyre and the largest transport delay (right)."""
    plt = _pyplot()
    delta, r_ref, vx, desc = manoeuvres.by_kind[mk]
    ts = manoeuvres.ts
    ty0 = cfg["tier2"]["tyres"][0]
    tau80 = max(cfg["tier2"]["transport_delays"])
    i1 = {n: k for k, n in enumerate(tier1.output_names)}
    i2 = {n: k for k, n in enumerate(lateral.OUTPUT_NAMES)}
    fig, ax = plt.subplots(3, 2, figsize=(11, 8), sharex=True)
    for col, tier in enumerate(("tier 1: linear, 80 ms state delay, Ne = 0",
                                f"tier 2: nonlinear ({ty0}), {tau80 * 1e3:.0f} ms "
                                "transport delay")):
        for dn, style in zip(_pair_names(manoeuvres.speeds_kmh[mk], R), ("-", "--")):
            lab, colour = dn.split("_")[0].upper(), COLOURS[dn.split("_")[0]]
            if col == 0:
                zz = tier1.z[tier1.rows.index((mk, dn, 0.0))]
                steer, yaw = zz[:, i1["steer_front"]], zz[:, i1["yaw_rate"]]
                speed = np.full_like(ts, vx)
            else:
                zz = tier2.z[ty0][tier2.keys.index((mk, tau80, dn))]
                steer, yaw = zz[:, i2["steer_front"]], zz[:, i2["yaw_rate"]]
                speed = zz[:, i2["speed"]]
            ax[0, col].plot(ts, np.clip(steer * DEG, -60, 60), style, color=colour,
                            label=f"{lab} front wheel")
            ax[1, col].plot(ts, speed * KMH, style, color=colour, label=lab)
            ax[2, col].plot(ts, np.clip(yaw * DEG, -60, 60), style, color=colour, label=lab)
        _dress_tracking_column(ax[:, col], manoeuvres.t, delta, r_ref, tier)
    fig.suptitle(f"{desc['kind']} at {vx * KMH:.0f} km/h, Q = I, R = {R:g} "
                 "(plots clipped at +-60 deg)")
    return fig


def _dress_tracking_column(ax, t, delta, r_ref, title):
    """Driver input and reference [deg, deg/s] on the grid ``t`` [s], labels, ranges."""
    ax[0].plot(t, delta * DEG, "k:", label="driver (road wheel)")
    ax[2].plot(t, np.asarray(r_ref) * DEG, "k:", label="reference (Eq. 28)")
    ax[0].set_title(title, fontsize=9)
    ax[0].set_ylabel("steering angle [deg]")
    ax[1].set_ylabel("speed [km/h]")
    ax[1].ticklabel_format(axis="y", useOffset=False)
    lo, hi = ax[1].get_ylim()
    mid = 0.5 * (lo + hi)  # a constant speed would otherwise zoom into float noise
    ax[1].set_ylim(min(lo, mid - 1.0), max(hi, mid + 1.0))
    ax[2].set_ylabel("yaw rate [deg/s]")
    ax[2].set_xlabel("time [s]")
    for a in ax:
        a.grid(alpha=0.3)
        a.legend(fontsize=7, loc="best")


# ---- 4. Monte Carlo


def _mc_samples(cfg):
    """``(Cf factor, Cr factor, mu, tau [s])``, each ``(mc.n_samples,)``, independent
    uniform draws from ``PRNGKey(seed)``; ``tau`` rounded to whole steps of ``sim.dt``."""
    mcfg, dt = cfg["mc"], cfg["sim"]["dt"]
    N = int(mcfg["n_samples"])
    key = jax.random.PRNGKey(int(cfg.get("seed", 0)))
    kf, kr, km, kd = jax.random.split(key, 4)
    sp = mcfg["stiffness_spread"]
    cf_fac = np.asarray(jax.random.uniform(kf, (N,), minval=1 - sp, maxval=1 + sp))
    cr_fac = np.asarray(jax.random.uniform(kr, (N,), minval=1 - sp, maxval=1 + sp))
    mu_s = np.asarray(jax.random.uniform(km, (N,), minval=mcfg["mu"][0], maxval=mcfg["mu"][1]))
    tau_s = np.asarray(jax.random.uniform(kd, (N,), minval=mcfg["delay"][0],
                                          maxval=mcfg["delay"][1]))
    tau_s = np.round(tau_s / dt) * dt  # the ring buffer reads whole steps
    return cf_fac, cr_fac, mu_s, tau_s


def run_monte_carlo(cfg, designs, manoeuvres, runners) -> MonteCarlo:
    """Stage ``monte_carlo``: the lane change on ``mc.n_samples`` sampled nonlinear plants
    (stiffness, friction, transport delay) for no AFS and each pair at its speed; a sample
    is unstable if it diverges, spins (side slip) or keeps oscillating (tail RMS)."""
    mcfg, v = cfg["mc"], cfg["vehicle"]
    cf_fac, cr_fac, mu_s, tau_s = _mc_samples(cfg)
    delta, r_ref, vx, _ = manoeuvres.by_kind["slc"]
    cands = _candidates(cfg, designs, manoeuvres.speeds_kmh["slc"])
    by_design = {}
    for dn, K in cands:
        rows = [{"vx": vx, "K": K, "r_ref": np.asarray(r_ref), "delta": np.asarray(delta),
                 "tau": float(tau_s[i]), "Cf": v["Cf"] * cf_fac[i], "Cr": v["Cr"] * cr_fac[i],
                 "mu": float(mu_s[i])} for i in range(len(tau_s))]
        z, div = _nl_batch(cfg, runners.by_tyre[mcfg["tyre"]], rows, int(mcfg["chunk"]))
        met = _window_metrics(manoeuvres.ts, z, lateral.OUTPUT_NAMES,
                              cfg["manoeuvre"]["late_window"], cfg["manoeuvre"]["tail_window"])
        spun = met["peak_side_slip_deg"] > mcfg["beta_max_deg"]
        osc = (met["tail_rms_yaw_rate_error_deg_s"] > mcfg["tail_rms_deg_s"]) & ~spun
        unstable = div | spun | osc | ~np.isfinite(met["rms_yaw_rate_error_deg_s"])
        by_design[dn] = {"unstable": unstable, "spun": spun, "oscillating": osc, **met}
    return MonteCarlo(cf_factor=cf_fac, cr_factor=cr_fac, mu=mu_s, tau=tau_s,
                      designs=tuple(dn for dn, _ in cands), by_design=by_design)


def _rate(mask, sel):
    """Mean of ``mask`` over the selection ``sel`` (``None`` if empty)."""
    return float(np.mean(mask[sel])) if np.any(sel) else None


def summarise_monte_carlo(monte_carlo) -> MonteCarloSummary:
    """Stage ``mc_summary``: failure rates, binned by friction and by delay, and medians."""
    mu_s, tau_s = monte_carlo.mu, monte_carlo.tau
    mu_bins = ((0.5, 0.625), (0.625, 0.75), (0.75, 0.875), (0.875, 1.0 + 1e-9))
    delay_bins = [(0.0, 0.02), (0.02, 0.05), (0.05, 0.08), (0.08, 0.12 + 1e-9)]
    out = {}
    for dn, r in monte_carlo.by_design.items():
        u = r["unstable"]
        st = ~u
        out[dn] = {
            "failure_rate": float(np.mean(u)),
            "spin_rate": float(np.mean(r["spun"])),
            "sustained_oscillation_rate": float(np.mean(r["oscillating"])),
            "median_residual_rms_yaw_rate_error_deg_s": float(np.median(
                r["residual_rms_yaw_rate_error_deg_s"])),
            "failure_rate_by_mu": {f"{a:.2f}-{b:.2f}": _rate(u, (mu_s >= a) & (mu_s < b))
                                   for a, b in mu_bins},
            "failure_rate_by_delay": {f"{a * 1e3:.0f}-{b * 1e3:.0f}ms":
                                      _rate(u, (tau_s >= a) & (tau_s < b))
                                      for a, b in delay_bins},
            "failure_rate_delay_ge_80ms": _rate(u, tau_s >= 0.08),
            "median_rms_yaw_rate_error_deg_s_stable": float(np.median(
                r["rms_yaw_rate_error_deg_s"][st])) if np.any(st) else None,
            "max_delay_all_stable_s": float(np.min(tau_s[u])) if np.any(u) else None,
        }
    return MonteCarloSummary(by_design=out)


def plot_stability_map(cfg, out_dir, monte_carlo, mc_summary) -> common.Figures:
    """Stage ``stability_map``: friction [-] x transport delay [ms] per design, stable samples
    coloured by RMS yaw-rate error [deg/s], unstable ones crossed."""
    plt = _pyplot()
    mcfg, mc = cfg["mc"], monte_carlo
    mu_s, tau_s = mc.mu, mc.tau
    fig, axs = plt.subplots(1, len(mc.designs), figsize=(4.2 * len(mc.designs), 4),
                            sharey=True, squeeze=False)
    for a, dn in zip(axs[0], mc.designs):
        r = mc.by_design[dn]
        st = ~r["unstable"]
        sc_ = a.scatter(mu_s[st], tau_s[st] * 1e3, c=np.clip(r["rms_yaw_rate_error_deg_s"][st],
                                                              0, 5), cmap="viridis", vmin=0,
                        vmax=5, s=10, label="stable (colour: RMS error)")
        a.scatter(mu_s[~st], tau_s[~st] * 1e3, marker="x", c="red", s=12, label="unstable")
        a.axhline(80, color="k", ls=":", lw=0.8, label="80 ms (paper)")
        a.set_title(f"{label(dn)}\nunstable "
                    f"{mc_summary.by_design[dn]['failure_rate'] * 100:.1f} %", fontsize=9)
        a.set_xlabel("friction coefficient mu [-]")
        a.set_ylim(0, mcfg["delay"][1] * 1e3 * 1.35)
        a.legend(fontsize=7, loc="upper center", ncol=2)
    axs[0, 0].set_ylabel("transport delay [ms]")
    fig.colorbar(sc_, ax=axs[0, -1], label="RMS yaw-rate error [deg/s]")
    fig.suptitle(f"Monte Carlo, lane change 100 km/h, {len(tau_s)} samples per design "
                 f"(Cf, Cr +-{mcfg['stiffness_spread'] * 100:.0f} %, {mcfg['tyre']} tyres)",
                 y=1.08)
    return common.Figures(names=(common.save_figure(fig, f"{out_dir}/stability_map.png"),))


# ---- 5. weight sweep: transport-delay margin vs (Q, R)


def run_weight_sweep(cfg) -> WeightSweep:
    """Stage ``weight_sweep``: both designs at every speed x ``sweep.Q_diags`` x
    ``sweep.R_values``; their transport-delay margins [s] on the physical loop."""
    sw, T_act = cfg["sweep"], cfg["vehicle"]["T_act"]
    tau_phys = max(cfg["tier2"]["transport_delays"])
    rows = []
    for kmh in cfg["design"]["speeds_kmh"]:
        vx = kmh / KMH
        for qd in sw["Q_diags"]:
            for R in sw["R_values"]:
                row = {"vx": vx, "Q_diag": list(qd), "R": R}
                try:
                    d, a, b = _design_pair(cfg, vx, R, qd)
                except gc.SynthesisError as e:  # reported, not skipped silently
                    row["solver_failed"] = str(e)[:200]
                    rows.append(row)
                    continue
                for des, fam in ((a, "rgcsc"), (b, "rgcc")):
                    row[fam] = {**_margin_row(d, des.gain, T_act, CORNERS, tau_phys),
                                "guaranteed_cost": des.certified["guaranteed_cost"]}
                rows.append(row)
    return WeightSweep(rows=rows)


def summarise_sweep(cfg, weight_sweep) -> SweepSummary:
    """Stage ``sweep_summary``: the meaningful weights and the RGCSC gain floor per speed."""
    return SweepSummary(meaningful=_meaningful_weights(cfg, weight_sweep.rows),
                        open_loop=_open_loop_structure(cfg))


def _meaningful_weights(cfg, sweep):
    """Per speed: weights where both designs survive the physical delay, those where both
    also still steer, the largest RGCSC margin [s], the solver failures."""
    ok_rows = [r for r in sweep if "rgcsc" in r]
    kr = cfg["sweep"]["min_yaw_gain"]
    out = {}
    for kmh in cfg["design"]["speeds_kmh"]:
        at = [r for r in ok_rows if abs(r["vx"] * KMH - kmh) < 1e-6]
        qi = [r for r in at if r["Q_diag"] == [1.0, 1.0]]
        both = [r for r in at if r["rgcsc"]["stable_80ms"] and r["rgcc"]["stable_80ms"]]
        # "meaningful": both survive the physical delay and both still steer (|K_r| large
        # enough that the two designs differ in more than a negligible correction)
        mean = [r for r in both if abs(r["rgcsc"]["gain"][0][1]) >= kr
                and abs(r["rgcc"]["gain"][0][1]) >= kr]
        out[f"{kmh:.0f}kmh"] = {
            "smallest_R_both_stable_80ms_Q_I": min((r["R"] for r in qi if r in both),
                                                   default=None),
            "weights_both_stable_80ms": [{"Q_diag": r["Q_diag"], "R": r["R"]} for r in both],
            "weights_meaningful": [{"Q_diag": r["Q_diag"], "R": r["R"],
                                    "rgcsc_gain": r["rgcsc"]["gain"],
                                    "rgcc_gain": r["rgcc"]["gain"]} for r in mean],
            "rgcsc_max_margin_s": max(r["rgcsc"]["transport_delay_margin_s"] for r in at),
            "rgcsc_stable_80ms_for_some_weight": any(r["rgcsc"]["stable_80ms"] for r in at),
            "n_weights": len(at), "n_solver_failed": sum(1 for r in sweep if "rgcsc" not in r
                                                         and abs(r["vx"] * KMH - kmh) < 1e-6),
        }
    return out


def _open_loop_structure(cfg):
    """Why the RGCSC gain has a floor, per speed: Theorem 1's stability part without
    feedback (open-loop delay crossings, the delay-independent LMI nominal and robust)."""
    out = {}
    for kmh in cfg["design"]["speeds_kmh"]:
        d = gc.lateral_data(*_linear(cfg, kmh / KMH))
        op = [analysis.delay_crossings(d["A"] + ne * d["Aa"], d["Ad"] + ne * d["Adt"])
              for ne in CORNERS]
        out[f"{kmh:.0f}kmh"] = {
            "open_loop_stable_every_state_delay_all_corners": all(len(c) == 0 for c in op),
            "thm1_open_loop_feasible_nominal": gc.delay_independent_lmi_feasible(d["A"],
                                                                                 d["Ad"]),
            "thm1_open_loop_feasible_robust": gc.delay_independent_lmi_feasible(
                d["A"], d["Ad"], d["Aa"], d["Adt"]),
        }
    return out


def plot_margins_and_costs(cfg, out_dir, designs, weight_sweep) -> common.Figures:
    """Stage ``margin_figures``: delay margin against ``R`` and cost bound against ``J``."""
    return common.Figures(names=(
        common.save_figure(_margin_figure(cfg, weight_sweep), f"{out_dir}/delay_margin_vs_R.png"),
        common.save_figure(_cost_figure(cfg, designs), f"{out_dir}/cost_bound.png")))


def _margin_figure(cfg, weight_sweep):
    """Transport-delay margin [ms] (capped at 1 s: delay independent) against ``R``, Q = I."""
    plt = _pyplot()
    tau_phys = max(cfg["tier2"]["transport_delays"])
    fig, ax = plt.subplots(figsize=(6.5, 4))
    for kmh, mk in zip(cfg["design"]["speeds_kmh"], ("o", "s")):
        rows = [r for r in weight_sweep.rows if "rgcsc" in r
                and abs(r["vx"] * KMH - kmh) < 1e-6 and r["Q_diag"] == [1.0, 1.0]]
        Rs = [r["R"] for r in rows]
        for fam, ls in (("rgcsc", "-"), ("rgcc", "--")):
            mm = [min(r[fam]["transport_delay_margin_s"], 1.0) * 1e3 for r in rows]
            ax.semilogx(Rs, mm, ls, marker=mk, color=COLOURS[fam],
                        label=f"{fam.upper()} {kmh:.0f} km/h")
    ax.axhline(tau_phys * 1e3, color="k", ls=":", label=f"{tau_phys * 1e3:.0f} ms")
    ax.set_xlabel("control weight R (Q = I) [-]")
    ax.set_ylabel("transport-delay margin [ms]\n(1000 = delay independent)")
    ax.set_yscale("log")
    ax.grid(alpha=0.3, which="both")
    ax.legend(fontsize=8)
    ax.set_title(f"Delay margin of the physical loop "
                 f"({cfg['vehicle']['T_act'] * 1e3:.0f} ms actuator lag)")
    return fig


def _cost_figure(cfg, designs):
    """Guaranteed cost against the worst simulated ``J`` [rad^2 s] on the linear
    state-delayed plant (Eq. 15), per design."""
    plt = _pyplot()
    names = list(designs.record)
    xs = np.arange(len(names))
    bound = [designs.record[n]["certified"]["guaranteed_cost"] for n in names]
    jmax = [max(designs.verified[n]["simulated_cost"]["delayed"].values()) for n in names]
    colours = [COLOURS[n.split("_")[0]] for n in names]
    fig, ax = plt.subplots(figsize=(9, 4.2))
    ax.bar(xs - 0.2, bound, 0.4, label="guaranteed cost alpha + tr(M) (RGCC: alpha)",
           color=colours, alpha=0.45)
    ax.bar(xs + 0.2, jmax, 0.4, label="simulated J, state-delayed plant, worst Ne",
           color=colours)
    ax.set_yscale("log")
    ax.set_xticks(xs, [f"{n.split('_')[0].upper()}\nR = {n.split('_')[-1][1:]}\n"
                       f"{n.split('_')[1].replace('kmh', ' km/h')}" for n in names], fontsize=7)
    ax.set_ylabel("cost J [rad^2 s] (Q = I weights)")
    ax.legend(fontsize=8)
    ax.grid(alpha=0.3, axis="y", which="both")
    ax.set_title(f"Cost bound vs simulated cost from phi0 = {cfg['design']['phi0']}, "
                 f"tau = {cfg['design']['tau'] * 1e3:.0f} ms", fontsize=9)
    return fig


# ---- findings and results


def collect_findings(cfg, designs, manoeuvres, tier2, sweep_summary) -> Findings:
    """Stage ``findings``: are both designs unstable under the 80 ms transport delay (tier 2),
    at which weights the comparison means something, do the RGCSC bounds hold."""
    tau80 = max(cfg["tier2"]["transport_delays"])

    def unstable(mk, tau, R):
        return {f"{dn}_{ty}": _tier2_run(cfg, tier2, ty, tier2.keys.index((mk, tau, dn)))
                ["unstable"] for ty in cfg["tier2"]["tyres"]
                for dn in _pair_names(manoeuvres.speeds_kmh[mk], R)}

    R1 = min(cfg["design"]["R_values"])
    return Findings(
        q_i_r1_both_unstable_with_80ms_transport_delay={
            mk: unstable(mk, tau80, R1) for mk in manoeuvres.by_kind},
        confirmed=all(all(unstable(mk, tau80, R1).values()) for mk in manoeuvres.by_kind),
        meaningful_weights=sweep_summary.meaningful,
        rgcsc_gain_floor=sweep_summary.open_loop,
        tier2_80ms_unstable_all_weights={
            f"R{R:g}": {mk: unstable(mk, tau80, R) for mk in manoeuvres.by_kind}
            for R in cfg["design"]["R_values"]},
        bounds_hold_rgcsc=all(designs.verified[n]["bound_holds"] for n in designs.verified
                              if n.startswith("rgcsc")))


# what Jin et al. print and docs/reproduction.md reads (gains; RMS yaw-rate errors [deg/s])
REPORTED = {
    "spec_gains": {"rgcsc_30kmh_R1": [0.143, -1.527], "rgcsc_30kmh_R1000": [-0.0049, -0.0345],
                   "rgcc_30kmh_R1": [-0.238, -0.851], "rgcc_30kmh_R1000": [-0.0003, -0.0018],
                   "rgcsc_100kmh_R1": [0.655, -1.308], "rgcsc_100kmh_R1000": [0.357, -0.311],
                   "rgcc_100kmh_R1": [0.032, -1.096], "rgcc_100kmh_R1000": [-0.0072, -0.0060]},
    "spec_tier2_rms_deg_s": {"slc_R1_rgcsc_0ms": 0.56, "slc_R1_rgcc_0ms": 0.07,
                             "slc_R1_rgcsc_80ms": "unstable (16)",
                             "slc_R1_rgcc_80ms": "unstable (15.8)",
                             "slc_R1000_rgcsc_0ms": 0.86, "slc_R1000_rgcsc_80ms": 0.92,
                             "slc_R1000_rgcc": 0.85, "no_afs_slc": "0.81 dugoff / 0.47 MF"},
    "paper": "RGCSC tracks the reference; RGCC oscillates (no numbers printed)",
}


def assemble_results(cfg, designs, manoeuvres, tier1, tier2, tracking_figures, monte_carlo,
                     mc_summary, stability_map, weight_sweep, sweep_summary, margin_figures,
                     findings) -> dict:
    """Stage ``results``: the results dict (docs/results.md; keys in their published order)."""
    res = common.results_skeleton(NAME, PAPER, quick=cfg.get("quick", False),
                                  seed=cfg.get("seed", 0))
    res["plant"] = {"model": "bicycle_lateral (state-delayed, tier 1) and single_track "
                             "(nonlinear, tier 2)",
                    "params": dict(cfg["vehicle"]),
                    "state": ["side_slip [rad]", "yaw_rate [rad/s]"],
                    "input": "front road-wheel angle correction [rad]"}
    res["designs"] = records.design_entries(_design_entry(designs, n) for n in designs.record)
    res["scenarios"] = records.scenario_entries(
        _tier1_scenarios(cfg, manoeuvres, tier1) + _tier2_scenarios(cfg, manoeuvres, tier2)
        + [_mc_scenario(cfg, manoeuvres, monte_carlo, mc_summary)])
    res["weight_sweep"] = {
        "rows": weight_sweep.rows, "summary": sweep_summary.meaningful,
        "open_loop": sweep_summary.open_loop,
        "min_yaw_gain_meaningful": cfg["sweep"]["min_yaw_gain"],
        "delay_s": max(cfg["tier2"]["transport_delays"]), "T_act": cfg["vehicle"]["T_act"],
        "note": "margin = exact delay margin of the linearised physical loop (no state "
                "delay) with the actuator lag, min over Ne = -1, 0, 1 (JSON null = infinite: "
                "delay independent)"}
    res["findings"] = dataclasses.asdict(findings)
    res["reported"] = copy.deepcopy(REPORTED)
    res["figures"] = [*tracking_figures.names, *stability_map.names, *margin_figures.names]
    return res


def _design_entry(designs, name):
    """``designs[]`` entry of one design: its record, certified bounds, conventions, checks."""
    entry = dict(designs.record[name])
    cert = designs.record[name]["certified"]
    entry["certified"] = {k: cert[k] for k in ("guaranteed_cost", "alpha", "trace_M",
                                                "cost_bound", "vx", "tau", "tau_bar", "Q",
                                                "R", "phi0", "delay_independent",
                                                "uncertainty", "objective_scale")}
    entry["certified"]["tau_bar_meaning"] = (
        "state delay [s] of the cost bound; stability certified for every constant state "
        "delay" if name.startswith("rgcsc") else "delay ignored: certified for tau = 0 only")
    entry["state"] = list(STATE)
    entry["input"] = INPUT
    entry["gain_units"] = ["rad/rad", "rad/(rad/s)"]
    entry["law"] = "delta_f = delta_drv + K (x - [0, r_ref]), x = [beta, r]"
    ver = designs.verified[name]
    # the canonical delay margin (docs/results.md): the input-delay margin of the modelled
    # loop (actuator lag included), worst over the certified corners; null = infinite
    entry["verified"] = {**ver, "delay_margin": ver["transport_delay_margin_s"]}
    info = designs.info[name]
    entry["info"] = {"Z": info["Z"], "W": info["W"], "H": info.get("H"), "eps": info["eps"],
                     "wall_seconds": info["wall_seconds"]}
    return records.DesignRecord.of(entry)


def _tier1_scenarios(cfg, manoeuvres, tier1):
    """One scenario per manoeuvre; ``metrics`` at ``Ne = 0``, every corner beside."""
    out = []
    for mk, (_, _, vx, desc) in manoeuvres.by_kind.items():
        sc = {"name": f"tier1_{mk}", "tier": 1, "disturbance": desc, "dt": cfg["sim"]["dt"],
              "horizon": cfg["sim"]["horizon"],
              "plant_params": {**cfg["vehicle"], "vx": vx, "model": "bicycle_lateral",
                               "Ne_corners": list(CORNERS)},
              "delay": {"kind": "state", "seconds": cfg["design"]["tau"],
                        "placement": "A_d x(t - tau) (the paper's model)"},
              "tyre": "linear", "mu": None, "u_max": None, "actuator_effectiveness": 1.0,
              "metrics": {}, "metrics_by_corner": {}}
        for j, (mk2, dname, ne) in enumerate(tier1.rows):
            if mk2 != mk:
                continue
            met = {k: float(val[j]) for k, val in tier1.metrics.items()}
            met["diverged"] = bool(tier1.diverged[j])
            sc["metrics_by_corner"].setdefault(dname, {})[f"Ne{ne:+.0f}"] = met
            if ne == 0:
                sc["metrics"][dname] = met
        out.append(sc)
    return out


def _tier2_scenarios(cfg, manoeuvres, tier2):
    """One scenario per tyre x manoeuvre x transport delay."""
    out = []
    for ty in cfg["tier2"]["tyres"]:
        for mk, (_, _, vx, desc) in manoeuvres.by_kind.items():
            for tau in cfg["tier2"]["transport_delays"]:
                sc = {"name": f"tier2_{mk}_{ty}_delay{tau * 1e3:.0f}ms", "tier": 2,
                      "disturbance": desc, "dt": cfg["sim"]["dt"],
                      "horizon": cfg["sim"]["horizon"],
                      "plant_params": {**cfg["vehicle"], "vx": vx, "model": "single_track",
                                       "integration": "RK4, 1 substep per dt; exact lag"},
                      "delay": {"kind": "fixed", "seconds": tau,
                                "placement": "transport delay on the AFS command "
                                             "(simulator input_delay)"},
                      "tyre": ty, "mu": cfg["vehicle"]["mu"], "u_max": None,
                      "actuator_effectiveness": 1.0, "metrics": {}}
                for j, (mk2, tau2, dname) in enumerate(tier2.keys):
                    if mk2 == mk and tau2 == tau:
                        sc["metrics"][dname] = _tier2_run(cfg, tier2, ty, j)
                out.append(sc)
    return out


def _mc_scenario(cfg, manoeuvres, monte_carlo, mc_summary):
    """The Monte Carlo scenario: sampling, instability criteria, per-design summaries."""
    mcfg, sp = cfg["mc"], cfg["mc"]["stiffness_spread"]
    _, _, vx, desc = manoeuvres.by_kind["slc"]
    summary = mc_summary.by_design
    return {
        "name": "monte_carlo_slc_100kmh", "tier": 2, "disturbance": desc,
        "dt": cfg["sim"]["dt"], "horizon": cfg["sim"]["horizon"],
        "n_samples": len(monte_carlo.tau),
        "plant_params": {**cfg["vehicle"], "vx": vx, "model": "single_track",
                         "Cf_factor": [1 - sp, 1 + sp], "Cr_factor": [1 - sp, 1 + sp],
                         "mu": mcfg["mu"], "sampling": "independent uniform, jax.random "
                                                      f"PRNGKey({cfg.get('seed', 0)})"},
        "delay": {"kind": "per_sample", "seconds": mcfg["delay"],
                  "placement": "transport delay on the AFS command", "rounding": "whole steps"},
        "tyre": mcfg["tyre"], "mu": mcfg["mu"], "u_max": None, "actuator_effectiveness": 1.0,
        "unstable_if": {"tail_rms_yaw_rate_error_deg_s_above": mcfg["tail_rms_deg_s"],
                        "window_s": cfg["manoeuvre"]["tail_window"],
                        "peak_side_slip_deg_above": mcfg["beta_max_deg"],
                        "or": "simulator divergence / non-finite"},
        # scalar summaries in metrics; the binned failure rates beside them
        "metrics": {dn: {k: val for k, val in m.items() if not isinstance(val, dict)}
                    for dn, m in summary.items()},
        "failure_rate_bins": {dn: {k: val for k, val in m.items() if isinstance(val, dict)}
                              for dn, m in summary.items()},
    }


STAGES = [
    common.Stage("designs", synthesise_designs, units=1),
    common.Stage("manoeuvres", build_manoeuvres, timed=False),
    common.Stage("tier1", run_tier1, units=1),
    common.Stage("runners", build_runners, timed=False),
    common.Stage("tier2", run_tier2, units=1),
    common.Stage("tracking_figures", plot_tracking, timed=False),
    common.Stage("monte_carlo", run_monte_carlo, units=1),
    common.Stage("mc_summary", summarise_monte_carlo, timed=False),
    common.Stage("stability_map", plot_stability_map, timed=False),
    common.Stage("weight_sweep", run_weight_sweep, units=1),
    common.Stage("sweep_summary", summarise_sweep, timed=False),
    common.Stage("margin_figures", plot_margins_and_costs, timed=False),
    common.Stage("findings", collect_findings, timed=False),
    common.Stage("results", assemble_results, timed=False),
]


def run(cfg: dict, out_dir, *, progress=None, resume=False) -> dict:
    """Seed 004 end to end as the stages :data:`STAGES` (designs, tier 1, tier 2, figures,
    Monte Carlo, weight sweep, analyses, findings, results); returns the results dict.

    ``out_dir``: where the figures and the stage checkpoints (``.stages/``) go;
    ``progress(k)``: called with :func:`n_units` steps in all; ``resume``: reuse the
    checkpoints of an interrupted run with the same settings and source. ``timings_s`` [s]
    holds the timed stages (designs, tier1, tier2, monte_carlo, weight_sweep) and ``total``.
    """
    return common.run_to_results(STAGES, cfg, out_dir, progress=progress, resume=resume)


def summary_rows(res: dict) -> list[dict]:
    rows = []
    for d in res["designs"]:
        rows.append({"experiment": NAME, "case": d["name"], "design": d["name"].split("_")[0],
                     "scenario": "cost_bound", "metric": "max J / bound (delayed plant)",
                     "value": d["verified"]["max_cost_ratio_delayed"],
                     "constraints_ok": d["verified"]["bound_holds"]})
    for sc in res["scenarios"]:
        if sc["name"].startswith("tier2") and sc["name"].endswith("80ms"):
            for dn, m in sc["metrics"].items():
                rows.append({"experiment": NAME, "case": sc["name"], "design": dn,
                             "scenario": sc["disturbance"]["kind"],
                             "metric": "rms_yaw_rate_error_deg_s",
                             "value": m["rms_yaw_rate_error_deg_s"],
                             "constraints_ok": not m["unstable"]})
    return rows


# ---- refinement case (tune_vs_lmi)
# Seed 004's case for jaxsusp.experiments.tune_vs_lmi: the RGCSC guaranteed-cost gain at
# 100 km/h with R = 1000 (Q = I, R = 1 has a 13-17 ms transport-delay margin, so no delayed
# training sample would be stable), on the physical loop: linear single track, 50 ms actuator
# lag, transport delay on the AFS command, cornering-stiffness uncertainty Ne in [-1, 1];
# single lane changes; RMS yaw-rate error against Eq. 28's reference; hard bounds: 3 deg of
# AFS authority and 3 deg of side slip (no values in the paper: the usual active-front-
# steering authority and a linear-tyre range).

LATERAL_LOOP_OUTPUTS = ("side_slip", "yaw_rate", "yaw_rate_error", "steer_afs")
"""Outputs of the refinement case's physical loop (:func:`refinement_loop_plant`)."""


def _refinement_lateral_data():
    """``(lateral_data dict, T_act [s], full-mode config)`` at the case's speed."""
    lc = default_config(False)
    d = gc.lateral_data(*_linear(lc, REFINEMENT_CASE.data["speed_kmh"] / 3.6))
    return d, float(lc["vehicle"]["T_act"]), lc


def refinement_loop_plant(ne):
    """The physical loop at cornering-stiffness corners ``ne`` ``(N,)`` in [-1, 1]: states
    ``[beta, r, delta_afs]`` (side slip [rad], yaw rate [rad/s], actual AFS angle [rad]),
    input the AFS command [rad] through the actuator lag ``T_act``, disturbances
    ``w = [delta_drv, r_ref]`` [rad, rad/s]; outputs :data:`LATERAL_LOOP_OUTPUTS` (yaw-rate
    error ``r - r_ref``) with the case's bounds. Batch ``(N,)``; no state delay (the
    transport delay is the simulator's input delay)."""
    import jax.numpy as _jnp
    import numpy as _np

    from jaxsusp import plants as _plants

    d, T, _ = _refinement_lateral_data()
    ne = _np.atleast_1d(_np.asarray(ne, float))
    N = ne.size
    A = _np.zeros((N, 3, 3))
    A[:, :2, :2] = d["A"] + ne[:, None, None] * d["Aa"]
    A[:, :2, 2:] = d["B"] + ne[:, None, None] * d["Bu"]
    A[:, 2, 2] = -1.0 / T
    B = _np.zeros((N, 3, 1))
    B[:, 2, 0] = 1.0 / T
    Bw = _np.zeros((N, 3, 2))
    Bw[:, :2, :1] = A[:, :2, 2:]  # the driver's angle adds to the AFS angle at the wheel
    C = _np.array([[1.0, 0, 0], [0, 1, 0], [0, 1, 0], [0, 0, 1]])
    Dw = _np.array([[0.0, 0], [0, 0], [0, -1], [0, 0]])
    b = REFINEMENT_CASE.data["bounds"]
    bnd = _np.array([b["side_slip"], _np.inf, _np.inf, b["steer_afs"]])
    bc = lambda x: _jnp.asarray(_np.broadcast_to(x, (N,) + x.shape))  # noqa: E731
    return _plants.LinearPlant(_jnp.asarray(A), _jnp.asarray(B), _jnp.asarray(Bw), bc(C),
                               bc(_np.zeros((4, 1))), bc(Dw), bc(bnd),
                               state_names=("side_slip", "yaw_rate", "steer_afs"),
                               input_names=("steer_afs_cmd",),
                               disturbance_names=("steer_driver", "yaw_rate_ref"),
                               output_names=LATERAL_LOOP_OUTPUTS, model="bicycle_lateral_lag")


def refinement_lane_changes(t, sw_deg, period):
    """``(N, T, 2)`` ``[delta_drv, r_ref]`` on ``t`` ``(T,)`` [s]: single lane changes
    (steering-wheel amplitude ``sw_deg`` ``(N,)`` [deg], ``period`` ``(N,)`` [s], the case's
    start, ratio 16) and Eq. 28's reference with the nominal stiffnesses."""
    import numpy as _np

    from jaxsusp import roads as _roads

    v = VEHICLE
    sd = REFINEMENT_CASE.data
    vx = sd["speed_kmh"] / 3.6
    delta = _np.asarray(_roads.single_lane_change(  # t (T,), parameters (N, 1): (N, T)
        t, _np.deg2rad(_np.asarray(sw_deg, float))[:, None], sd["slc_start"],
        _np.asarray(period, float)[:, None], _roads.STEERING_RATIO))
    kus = _roads.understeer_gradient(v["m"], v["lf"], v["lr"], v["Cf"], v["Cr"])
    r_ref = _np.asarray(_roads.yaw_rate_reference(delta, vx, v["lf"], v["lr"], kus))
    return _np.stack([delta, r_ref], axis=-1)


def _refinement_lmi_design(settings):
    """The RGCSC gain at the case's speed and ``R`` (full-mode design settings)."""
    sd = REFINEMENT_CASE.data
    return _design_pair(default_config(False), sd["speed_kmh"] / 3.6, sd["R"])[1]


def _refinement_verify(cfg, K, design) -> dict:
    """Exact transport-delay margins [s] of the physical loop (actuator lag, no state delay;
    :func:`transport_delay_margin`) at the corners ``Ne = -1, 0, 1``. The guaranteed-cost
    certificate belongs to the LMI gain (re-verified when it was solved); for a refined gain
    it is not re-checked (null)."""
    import numpy as _np

    K = _np.asarray(K, float)
    d, T, _ = _refinement_lateral_data()
    margins = {f"{ne:+.0f}": transport_delay_margin(d, K, T, ne) for ne in (-1.0, 0.0, 1.0)}
    is_lmi = _np.array_equal(_np.asarray(design.gain, float), K)
    dmax = float(REFINEMENT_CASE.data["sampling"]["input_delay"][1])
    return {"delay_margin": min(margins.values()), "delay_margin_per_corner": margins,
            "delay_independent_stable": bool(_np.isinf(min(margins.values()))),
            "stable_over_training_delays": bool(min(margins.values()) > dmax),
            "stable_80ms": bool(min(margins.values()) > 0.08),
            "certified_cost_bound": float(design.certified["cost_bound"]),
            "certified_gamma_holds": True if is_lmi else None,
            "note": f"transport-delay margin [s] of the physical loop with the "
                    f"{T * 1e3:g} ms actuator lag, min over Ne = -1, 0, 1 (exact, "
                    "jaxsusp.synthesis.analysis.delay_margin). Guaranteed-cost certificate: "
                    + ("the LMI's own (re-verified at the solve)." if is_lmi else
                       "not re-checked for this gain (null, not false).")}


def _refinement_batch(key, cfg, which, n, dt, horizon):
    """Corners ``Ne``, transport delays [s] and lane changes drawn uniformly (the case's
    ``sampling``, :func:`jaxsusp.montecarlo.sample` with ``fold_in(key, 0)``)."""
    import jax as _jax
    import jax.numpy as _jnp
    import numpy as _np

    from jaxsusp import montecarlo as _mc
    from jaxsusp import roads as _roads
    from jaxsusp import tune as _tune
    from jaxsusp.discretize import discretize as _discretize

    spec = {k: _mc.Uniform(*v) for k, v in REFINEMENT_CASE.data["sampling"].items()}
    p = {k: _np.asarray(v, float) for k, v in _mc.sample(_jax.random.fold_in(key, 0), spec,
                                                          n).items()}
    plant = _discretize(refinement_loop_plant(p["ne"]), dt)
    t = _roads.time_grid(dt, horizon)
    w = refinement_lane_changes(_np.asarray(t), p["sw_deg"], p["period"])
    params = {k: _jnp.asarray(v) for k, v in p.items()}
    params["scenario"] = _jnp.zeros(n, int)
    return _tune.Batch(plant, _jnp.asarray(w), _jnp.asarray(p["input_delay"]), None, params,
                       float(p["input_delay"].max()), float(dt))


def _refinement_describe_batch(cfg, which) -> dict:
    """The lane-change batch's description (sampling, units, scenario, key stream)."""
    from jaxsusp import roads as _roads
    from jaxsusp.experiments import refinement_case as _rc

    sd = REFINEMENT_CASE.data
    n, dt, horizon = _rc.split_size(cfg, which)
    return {"n": n, "horizon": horizon, "dt": dt,
            "sampling": {k: {"dist": "uniform", "range": list(v)}
                         for k, v in sd["sampling"].items()},
            "units": {"ne": "-", "input_delay": "s (transport delay of the AFS command, "
                      "whole steps)", "sw_deg": "deg", "period": "s"},
            "scenario_mix": [{"kind": "single_lane_change", "start": sd["slc_start"],
                              "speed": sd["speed_kmh"] / 3.6, "share": 1.0,
                              "steering_ratio": _roads.STEERING_RATIO,
                              "profile": "delta = (sw / 16) sin(2 pi (t - start) / period) "
                                         "on one period; r_ref Eq. 28, nominal Cf, Cr"}],
            "rng": _rc.rng_text(sd["seed_id"], which, "mc.sample fold_in(., 0)")}


def _refinement_nominal(controller, cfg):
    """The paper's lane change (40 deg, 4 s, 8 s record) at ``Ne = 0``, no delay:
    ``(metrics, description, trace)``."""
    import jax as _jax
    import jax.numpy as _jnp
    import numpy as _np

    from jaxsusp import metrics as _metrics
    from jaxsusp import roads as _roads
    from jaxsusp.experiments import common as _common
    from jaxsusp.experiments import refinement_case as _rc

    sd = REFINEMENT_CASE.data
    dt = float(cfg["sim"]["dt"])
    t = _roads.time_grid(dt, 8.0)
    w = refinement_lane_changes(_np.asarray(t), _np.array([40.0]), _np.array([4.0]))[0]
    pl = _jax.tree_util.tree_map(lambda a: a[0], refinement_loop_plant([0.0]))
    res = _rc.simulate_nominal(pl, controller, _jnp.asarray(w), dt)
    desc = {"kind": "single_lane_change", "steering_wheel_deg": 40.0, "period": 4.0,
            "start": sd["slc_start"], "speed": sd["speed_kmh"] / 3.6,
            "steering_ratio": _roads.STEERING_RATIO, "ne": 0.0,
            "profile": "delta = (40 deg / 16) sin(2 pi (t - start) / 4 s) on one period; "
                       "r_ref Eq. 28"}
    return _common.metrics_to_floats(_metrics.summary(res)), desc, res


def _refinement_worst_case_inputs(t, wcs):
    """The worst cases' lane change on ``t`` ``(T,)`` [s] at their corners ``Ne``."""
    import numpy as _np

    k, pd = len(wcs), wcs[0]["disturbance"]
    w = refinement_lane_changes(_np.asarray(t), _np.full(k, pd["sw_deg"]),
                                _np.full(k, pd["period"]))
    plant = refinement_loop_plant(_np.array([float(x["params"]["ne"]) for x in wcs]))
    return w, plant, {"sw_deg": _np.full(k, pd["sw_deg"]), "period": _np.full(k, pd["period"])}


def _refinement_families(cfg, test):
    """One family (``lane_change``), not banded."""
    import numpy as _np

    return ["lane_change"], _np.zeros(test.n, int), None, None, [None]


def _refinement_plant_description(names, plant0) -> dict:
    """results.json's ``plant`` entry of the physical loop (vehicle, spreads, lag, speed)."""
    import numpy as _np

    _, _, lc = _refinement_lateral_data()
    return {"model": "bicycle_lateral_lag", "preset": None,
            "params": {**{k: float(v) for k, v in VEHICLE.items()},
                       "Cf_spread": lc["vehicle"]["Cf_spread"],
                       "Cr_spread": lc["vehicle"]["Cr_spread"],
                       "T_act": lc["vehicle"]["T_act"],
                       "vx": REFINEMENT_CASE.data["speed_kmh"] / 3.6},
            "description": "linear single track (lateral_guaranteed_cost._linear, "
                           "norm-bounded Cf, Cr uncertainty at corner Ne) + first-order "
                           "AFS actuator lag T_act; no state delay",
            "output_names": list(names),
            "bounds": _np.asarray(plant0.bounds).reshape(-1, len(names))[0].tolist()}


def _refinement_certify(K, design):
    """LMI (13) with Theorem 2's cost blocks and ``K`` fixed
    (:func:`jaxsusp.synthesis.fixed_gain.guaranteed_cost_fixed_gain`: the RGCSC certificate,
    delay independent, ``|Ne(t)| <= 1``) at the design's guaranteed cost (times ``1 +``
    :data:`~jaxsusp.experiments.refinement_case.CERTIFY_LEVEL_TOL`) with its ``Q``, ``R``,
    ``phi0`` and ``tau`` [s]; ``K`` ``(1, 2)`` [rad per rad, rad per rad/s]."""
    import numpy as _np

    from jaxsusp.experiments import refinement_case as _rc
    from jaxsusp.synthesis import fixed_gain as _fg

    sd = REFINEMENT_CASE.data
    d, _, lc = _refinement_lateral_data()
    dc = lc["design"]
    return _fg.guaranteed_cost_fixed_gain(
        d["A"], d["Ad"], d["B"], d["Aa"], d["Adt"], d["Bu"], K, Q=_np.diag(dc["Q_diag"]),
        R=sd["R"], phi0=_np.asarray(dc["phi0"]), tau=dc["tau"],
        cost=_rc.certify_level(design.certified["guaranteed_cost"]))


def _refinement_case():
    import numpy as _np

    from jaxsusp.experiments.refinement_case import RefinementCase

    return RefinementCase(
        name="lateral_guaranteed_cost",
        data={"seed_id": "004", "preset": None, "lmi": "rgcsc_100kmh_R1000",
              "paper": "Jin, Yin, Bian, Li (ACC 2015), seed 004",
              "metric": "yaw_rate_error", "structure": "output_feedback", "rows": [0, 1],
              "n_states": 3, "measured": [0, 1], "speed_kmh": 100.0, "R": 1000.0,
              "sampling": {"ne": [-1.0, 1.0], "input_delay": [0.0, 0.06],
                           "sw_deg": [20.0, 40.0], "period": [3.0, 5.0]},
              "slc_start": 1.0, "bounds": {"side_slip": float(_np.deg2rad(3.0)),
                                           "steer_afs": float(_np.deg2rad(3.0))},
              "weights": {"yaw_rate_error": 1.0},
              "constraints": ["side_slip", "steer_afs"],
              "opt": {"lr": 0.05},
              # every batch covers a whole lane change (start 1 s + period <= 5 s) in both
              # modes; the slowest loop dynamics (actuator lag 50 ms) allow 2 ms steps
              "sim": {"dt": 2e-3, "horizon": 7.0}},
        lmi_design=_refinement_lmi_design, verify=_refinement_verify,
        make_batch=_refinement_batch, describe_batch=_refinement_describe_batch,
        nominal_scenario=_refinement_nominal, nominal_plant=lambda: refinement_loop_plant([0.0]),
        worst_case_inputs=_refinement_worst_case_inputs, families=_refinement_families,
        plant_description=_refinement_plant_description, certify=_refinement_certify)


REFINEMENT_CASE = _refinement_case()
"""Seed 004's :class:`jaxsusp.experiments.refinement_case.RefinementCase`."""
