"""jaxsusp.lateral: nonlinear single-track plant, tyres, tracking controller (seed 004)."""
import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from jaxsusp import controllers, lateral, presets, roads
from jaxsusp.simulate import simulate

VX = 100 / 3.6
DT = 1e-3


# ---- tyres ---------------------------------------------------------------------------


@pytest.mark.parametrize("tyre", ["dugoff", "pacejka"])
def test_tyre_slope_is_minus_c_alpha_at_zero_slip(tyre):
    Fz0, C = 2657.0, 25325.0
    f = ((lambda a: lateral.dugoff(a, Fz0, C, 0.7)) if tyre == "dugoff"
         else (lambda a: lateral.magic_formula(a, Fz0, C, 0.7, Fz0)))
    slope = jax.grad(f)(0.0)
    assert float(slope) == pytest.approx(-C, rel=1e-9)
    assert float(f(0.0)) == 0.0


@pytest.mark.parametrize("tyre", ["dugoff", "pacejka"])
def test_tyre_saturates_at_mu_fz(tyre):
    Fz, C, mu = 2657.0, 25325.0, 0.8
    a = jnp.linspace(-1.4, 1.4, 4001)
    F = (lateral.dugoff(a, Fz, C, mu) if tyre == "dugoff"
         else lateral.magic_formula(a, Fz, C, mu, Fz))
    peak = float(jnp.max(jnp.abs(F)))
    assert peak <= mu * Fz * (1 + 1e-9)
    assert peak >= 0.95 * mu * Fz
    assert float(F[-1]) < 0 < float(F[0])  # restoring: force opposes the slip


def test_dugoff_saturation_onset():
    # lambda = 1 at tan(a) = mu Fz / (2 C): linear below (f = 1), reduced above
    Fz, C, mu = 2657.0, 25325.0, 1.0
    a1 = np.arctan(mu * Fz / (2 * C))
    assert float(lateral.dugoff(0.9 * a1, Fz, C, mu)) == pytest.approx(-C * np.tan(0.9 * a1))
    assert abs(float(lateral.dugoff(2 * a1, Fz, C, mu))) < C * np.tan(2 * a1)


def test_static_loads():
    f, r = lateral.static_loads(1000.0, 1.1, 1.3)
    assert f == pytest.approx(2656.9, abs=0.1) and r == pytest.approx(2248.1, abs=0.1)


# ---- plant vs the linear model --------------------------------------------------------


def _lane_change(t, amp_deg=0.5):
    return roads.single_lane_change(t, amplitude_sw=np.deg2rad(amp_deg), start=0.5, period=2.0)


@pytest.mark.parametrize("tyre", ["dugoff", "pacejka"])
def test_small_angle_matches_delay_free_linear_model(tyre):
    """Tiny steering, no AFS delay or lag: the nonlinear plant equals x' = A x + B delta of
    the bicycle model with A_d = 0 (the delayed slip term of the paper's Eq. 3 is a modelling
    device, not physics)."""
    t = roads.time_grid(DT, 3.0)
    delta = _lane_change(t)
    nl = lateral.single_track(vx=VX, T_act=0.0, tyre=tyre)
    w = jnp.stack([delta, jnp.zeros_like(delta)], -1)
    res = simulate(nl, controllers.Passive(1), w, x0=lateral.initial_state(VX), save_every=1)
    plant, _ = presets.build("lateral_jin2015_100kmh")
    lin = simulate(dataclasses.replace(plant, A_d=None), controllers.Passive(1), delta[:, None],
                   dt=DT, save_every=1, save_states=True)
    i = lateral.OUTPUT_NAMES.index
    r_nl, r_lin = res.z[:, i("yaw_rate")], lin.x[:, 1]
    b_nl, b_lin = res.z[:, i("side_slip")], lin.x[:, 0]
    assert float(jnp.max(jnp.abs(r_lin))) > 1e-3
    assert float(jnp.max(jnp.abs(r_nl - r_lin)) / jnp.max(jnp.abs(r_lin))) < 1e-4
    assert float(jnp.max(jnp.abs(b_nl - b_lin)) / jnp.max(jnp.abs(b_lin))) < 1e-4
    assert float(jnp.max(jnp.abs(res.z[:, i("speed")] - VX))) < 1e-3


def test_transport_delay_and_lag_shift_the_afs_angle():
    """A step AFS command arrives tau later and rises with the lag T_act."""
    t = roads.time_grid(DT, 0.5)
    n = t.shape[0]
    nl = lateral.single_track(vx=VX, T_act=0.05)

    @controllers.pytree_dataclass
    @dataclasses.dataclass(frozen=True)
    class Step:
        def init(self, n_batch):
            return ()

        def step(self, state, y, t):
            return state, jnp.where(t >= 0.1, 1e-3, 0.0) * jnp.ones((1, y.shape[-1]))

    w = jnp.zeros((n, 2))
    res = simulate(nl, Step(), w, x0=lateral.initial_state(VX), input_delay=0.08, save_every=1)
    act = np.asarray(res.z[:, lateral.OUTPUT_NAMES.index("steer_afs")])
    k0 = int(round(0.18 / DT))
    assert np.all(act[: k0 + 1] == 0.0)
    k = k0 + int(round(0.05 / DT))
    assert act[k] == pytest.approx(1e-3 * (1 - np.exp(-1.0)), rel=2e-2)


def test_rk4_substeps_converge():
    t = roads.time_grid(DT, 2.5)
    delta = _lane_change(t, 40.0)
    w = jnp.stack([delta, jnp.zeros_like(delta)], -1)
    outs = []
    for ns in (1, 4):
        nl = lateral.single_track(vx=VX, n_substeps=ns)
        outs.append(simulate(nl, controllers.Passive(1), w, x0=lateral.initial_state(VX),
                             save_every=10).z)
    r1, r4 = outs[0][:, 1], outs[1][:, 1]
    assert float(jnp.max(jnp.abs(r1 - r4))) < 1e-6 * max(1.0, float(jnp.max(jnp.abs(r4))))


def test_batched_over_stiffness_friction_speed_delay():
    t = roads.time_grid(DT, 1.5)
    delta = _lane_change(t, 40.0)
    B = 4
    vx = jnp.array([25.0, 27.0, 28.0, 30.0])
    mu = jnp.array([0.5, 0.7, 0.9, 1.0])
    nl = lateral.single_track(vx=vx, mu=mu, Cf=25325.0 * jnp.array([0.8, 1.0, 1.1, 1.2]))
    assert nl.batch_shape == (B,)
    K = jnp.broadcast_to(jnp.array([[0.0, -0.05]]), (B, 1, 2))
    ctrl = lateral.yaw_tracking(K, jnp.zeros((B, t.shape[0])), state="single_track")
    w = jnp.stack([delta, jnp.zeros_like(delta)], -1)
    tau = jnp.array([0.0, 0.04, 0.08, 0.12])
    res = simulate(nl, ctrl, w, x0=lateral.initial_state(vx, (B,)), input_delay=tau)
    assert res.sum_sq.shape == (B, len(lateral.OUTPUT_NAMES))
    assert not bool(jnp.any(res.diverged))
    # each sample equals its own single run
    one = simulate(lateral.single_track(vx=28.0, mu=0.9, Cf=25325.0 * 1.1),
                   lateral.yaw_tracking(K[2], jnp.zeros(t.shape[0]), state="single_track"), w,
                   x0=lateral.initial_state(28.0), input_delay=0.08)
    np.testing.assert_allclose(res.sum_sq[2], one.sum_sq, rtol=1e-9)


def test_tracking_controller_matches_k_times_error():
    K = jnp.array([[0.3, -0.2]])
    r_ref = jnp.array([0.0, 0.1, 0.2])
    c = lateral.yaw_tracking(K, r_ref, dt=DT)
    y = jnp.array([[0.01], [0.05]])
    _, u = c.step((), y, jnp.asarray(1e-3))
    assert float(u[0, 0]) == pytest.approx(0.3 * 0.01 - 0.2 * (0.05 - 0.1))
    c2 = lateral.yaw_tracking(K, r_ref, dt=DT, state="single_track")
    y2 = jnp.array([[VX], [VX * np.tan(0.01)], [0.05], [0.0]])
    _, u2 = c2.step((), y2, jnp.asarray(2e-3))
    assert float(u2[0, 0]) == pytest.approx(0.3 * 0.01 - 0.2 * (0.05 - 0.2))


# ---- bad inputs -----------------------------------------------------------------------


@pytest.mark.parametrize("kw,msg", [
    (dict(mu=0.0), "mu must be > 0"),
    (dict(mu=-0.5), "mu must be > 0"),
    (dict(mu=jnp.array([0.5, 0.0])), "mu must be > 0"),
    (dict(vx=0.0), "vx must be > 0"),
    (dict(Cf=-1.0), "Cf must be > 0"),
    (dict(T_act=-0.01), "T_act must be >= 0"),
    (dict(tyre="brush"), "tyre must be one of"),
    (dict(n_substeps=0), "n_substeps"),
    (dict(m=np.nan), "m must be finite"),
])
def test_bad_plant_inputs_raise(kw, msg):
    with pytest.raises(ValueError, match=msg):
        lateral.single_track(**kw)


def test_bad_controller_inputs_raise():
    with pytest.raises(ValueError, match="K must have shape"):
        lateral.yaw_tracking(jnp.zeros((2, 2)), jnp.zeros(3))
    with pytest.raises(ValueError, match="state must be"):
        lateral.yaw_tracking(jnp.zeros((1, 2)), jnp.zeros(3), state="xy")
    with pytest.raises(ValueError, match="r_ref must be finite"):
        lateral.yaw_tracking(jnp.zeros((1, 2)), jnp.array([0.0, jnp.nan]))


def test_delay_above_buffer_raises():
    t = roads.time_grid(DT, 0.2)
    nl = lateral.single_track(vx=VX)
    w = jnp.zeros((t.shape[0], 2))
    from jaxsusp import delays

    with pytest.raises(ValueError, match="ring buffer"):
        simulate(nl, controllers.Passive(1), w, x0=lateral.initial_state(VX),
                 input_delay=delays.Fixed(0.08), delay_capacity=10)
