"""Continuous-time linear plant models of the five papers, as JAX pytrees.

Every constructor takes physical parameters in SI units (kg, kg m^2, m, N/m, N s/m, N/rad,
m/s) as Python floats or arrays. Parameters broadcast against each other: a batch of
parameters of shape ``S`` gives matrices of shape ``S + (rows, cols)``, so ``vmap`` is not
needed to build thousands of plants, although constructors are also ``jit``-, ``vmap``- and
``grad``-compatible.

Validation: called with concrete values (outside ``jit``), every constructor raises
``ValueError`` naming the parameter, its value, unit and allowed range when a mass,
inertia, stiffness, length or speed is not positive and finite, a damping is negative or
not finite, or a magnitude exceeds the plausible bound in :data:`LIMITS` (e.g. masses
``<= 1e6 kg``, stiffnesses ``<= 1e9 N/m``); ``TypeError`` for a bool. Inside ``jit`` (traced values)
the checks cannot run and are skipped; validate concrete parameters before tracing
(for example by calling the constructor once outside ``jit``).

Conventions (summarised in ``docs/models.md``): the control law is ``u = K x``; suspension disturbances are road
*velocities* ``w = z_r'``; performance outputs ``z = C_z x + D_zu u + D_zw w`` are physical
signals (m/s^2, rad/s^2, m, N, rad, rad/s) whose hard-constraint bounds are in ``bounds``
(``inf`` where an output is not constrained). Ratios are ``|z_i| / bounds_i``.
"""
from __future__ import annotations

import dataclasses
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np

from jaxsusp._checks import check_range, is_concrete

G = 9.81
"""Standard gravity [m/s^2]."""

Array = Any
"""Any array type: a NumPy or JAX array, or a Python scalar where one is allowed."""


@dataclasses.dataclass(frozen=True)
class LinearPlant:
    """``x' = A x + A_d x(t - tau) + B_u u + B_w w``, ``z = C_z x + D_zu u + D_zw w``.

    Array fields (leading batch axes ``S`` allowed, the same for all fields):

    - ``A``: ``S + (n, n)`` [1/s, 1/s^2 entries as the state's units dictate]
    - ``B_u``: ``S + (n, m)`` control input (N, or rad for steering)
    - ``B_w``: ``S + (n, q)`` disturbance input (road velocity m/s, or driver steering rad)
    - ``C_z``: ``S + (p, n)``, ``D_zu``: ``S + (p, m)``, ``D_zw``: ``S + (p, q)`` outputs
    - ``bounds``: ``S + (p,)`` hard-constraint bound of each output, ``inf`` if none
    - ``A_d``: ``S + (n, n)`` state-delay matrix (seed 004) or ``None``

    Static fields: ``state_names`` (n), ``input_names`` (m), ``disturbance_names`` (q),
    ``output_names`` (p), and ``model``, the constructor's name.
    """

    A: Array
    B_u: Array
    B_w: Array
    C_z: Array
    D_zu: Array
    D_zw: Array
    bounds: Array
    A_d: Array | None = None
    state_names: tuple[str, ...] = ()
    input_names: tuple[str, ...] = ()
    disturbance_names: tuple[str, ...] = ()
    output_names: tuple[str, ...] = ()
    model: str = ""
    bounded: tuple[bool, ...] | None = None

    @property
    def n_states(self) -> int:
        """Number of states ``n`` (last axis of ``A``)."""
        return self.A.shape[-1]

    @property
    def n_inputs(self) -> int:
        """Number of control inputs ``m`` (last axis of ``B_u``)."""
        return self.B_u.shape[-1]

    @property
    def n_disturbances(self) -> int:
        """Number of disturbance inputs ``q`` (last axis of ``B_w``)."""
        return self.B_w.shape[-1]

    @property
    def batch_shape(self) -> tuple[int, ...]:
        """Leading batch axes ``S`` shared by every array field; ``()`` for a single plant."""
        return tuple(self.A.shape[:-2])

    def output_index(self, name: str) -> int:
        """Row of ``C_z`` holding output ``name``; ``KeyError`` lists the valid names."""
        try:
            return self.output_names.index(name)
        except ValueError:
            raise KeyError(f"output {name!r} not in {self.output_names}") from None

    def __getitem__(self, idx) -> "LinearPlant":
        """Index the batch axes: ``plant[3]`` is the fourth sample of a batch."""
        return jax.tree_util.tree_map(lambda a: a[idx], self)


jax.tree_util.register_dataclass(
    LinearPlant,
    data_fields=["A", "B_u", "B_w", "C_z", "D_zu", "D_zw", "bounds", "A_d"],
    meta_fields=["state_names", "input_names", "disturbance_names", "output_names", "model",
                 "bounded"],
)


# --------------------------------------------------------------------------------------
# validation and matrix assembly helpers


_is_concrete = is_concrete

# Plausible magnitudes (SI). Wide enough for a 1 kg test-rig wheel and a 40 t truck alike;
# far outside them the matrices lose every significant digit (a 1e300 kg body gives
# ks/ms ~ 1e-296) and a result would be silently meaningless.
LIMITS = {
    "mass": (1e6, "kg"),
    "inertia": (1e8, "kg m^2"),
    "stiffness": (1e9, "N/m"),
    "damping": (1e8, "N s/m"),
    "length": (100.0, "m"),
    "cornering": (1e7, "N/rad"),
    "speed": (150.0, "m/s"),
    "deflection": (10.0, "m"),
    "force": (1e8, "N"),
}
"""Upper bound and unit of each kind of physical parameter the constructors accept."""


def _check(name: str, value, kind: str, *, positive: bool = True, allow_inf: bool = False):
    """Raise naming ``name``, its value, unit and range if a concrete ``value`` is a bool,
    NaN/inf, ``<= 0`` (``< 0`` when not ``positive``) or above ``LIMITS[kind]``."""
    hi, unit = LIMITS[kind]
    check_range(name, value, lo=0.0, lo_open=positive, hi=hi, unit=unit,
                allow_inf=allow_inf)


def _check_force_bound(name, value):
    """Actuator / force bounds: positive, ``inf`` meaning unconstrained."""
    hi, unit = LIMITS["force"]
    check_range(name, value, lo=0.0, hi=hi, unit=unit, allow_inf=True,
                why="or inf for an unconstrained actuator")


def _broadcast(**params):
    arrs = {k: jnp.asarray(v, dtype=jnp.result_type(float)) for k, v in params.items()}
    shape = jnp.broadcast_shapes(*(a.shape for a in arrs.values()))
    return {k: jnp.broadcast_to(a, shape) for k, a in arrs.items()}, shape


def _mat(rows, shape):
    """Stack a nested list of scalars/arrays (broadcast to ``shape``) into ``shape + (r, c)``."""
    z = jnp.zeros(shape)
    return jnp.stack(
        [jnp.stack([z + jnp.asarray(e, dtype=z.dtype) for e in row], axis=-1) for row in rows],
        axis=-2,
    )


def _is_bounded(*bounds) -> tuple[bool, ...]:
    """Static flags of the outputs with a finite bound, from the constructor's arguments (a
    traced bound counts as finite), so that metric keys do not depend on tracing."""
    return tuple(not (_is_concrete(b) and bool(np.all(np.isinf(np.asarray(b, float)))))
                 for b in bounds)


def _vec(entries, shape):
    z = jnp.zeros(shape)
    return jnp.stack([z + jnp.asarray(e, dtype=z.dtype) for e in entries], axis=-1)


# --------------------------------------------------------------------------------------
# quarter car (seeds 001, 003)


def quarter_car(ms, mu, ks, cs, kt, ct=0.0, *, z_max=0.1, u_max=jnp.inf) -> LinearPlant:
    """Two-mass quarter car with an actuator force between body and wheel (seed 001 form).

    ``ms zs'' = -cs (zs' - zu') - ks (zs - zu) + u``,
    ``mu zu'' = -ct (zu' - zr') - kt (zu - zr) + cs (zs' - zu') + ks (zs - zu) - u``.

    Args (SI units, scalars or broadcastable arrays of batch shape ``S``):
        ms, mu: sprung and unsprung mass [kg]; ks, kt: suspension and tyre stiffness [N/m];
        cs, ct: suspension and tyre damping [N s/m]; z_max: deflection bound [m];
        u_max: actuator force bound [N] (``inf``: unconstrained).

    State ``x = [zs - zu, zs', zu - zr, zu']`` (m, m/s, m, m/s), input ``u`` [N],
    disturbance ``w = zr'`` [m/s]. Outputs: ``body_acc`` zs'' [m/s^2], ``defl`` zs - zu [m]
    (bound z_max), ``tyre_load`` kt (zu - zr) [N] (bound: static load (ms + mu) g),
    ``force`` u [N] (bound u_max), ``body_vel`` zs' [m/s], ``wheel_vel`` zu' [m/s].
    """
    _check("ms", ms, "mass")
    _check("mu", mu, "mass")
    _check("ks", ks, "stiffness")
    _check("kt", kt, "stiffness")
    _check("z_max", z_max, "deflection")
    _check("cs", cs, "damping", positive=False)
    _check("ct", ct, "damping", positive=False)
    _check_force_bound("u_max", u_max)
    p, S = _broadcast(ms=ms, mu=mu, ks=ks, cs=cs, kt=kt, ct=ct, z_max=z_max, u_max=u_max)
    ms, mu, ks, cs, kt, ct = (p[k] for k in ("ms", "mu", "ks", "cs", "kt", "ct"))
    A = _mat(
        [
            [0, 1, 0, -1],
            [-ks / ms, -cs / ms, 0, cs / ms],
            [0, 0, 0, 1],
            [ks / mu, cs / mu, -kt / mu, -(cs + ct) / mu],
        ],
        S,
    )
    B_u = _mat([[0], [1 / ms], [0], [-1 / mu]], S)
    B_w = _mat([[0], [0], [-1], [ct / mu]], S)
    C_z = _mat(
        [
            [-ks / ms, -cs / ms, 0, cs / ms],
            [1, 0, 0, 0],
            [0, 0, kt, 0],
            [0, 0, 0, 0],
            [0, 1, 0, 0],
            [0, 0, 0, 1],
        ],
        S,
    )
    D_zu = _mat([[1 / ms], [0], [0], [1], [0], [0]], S)
    D_zw = jnp.zeros(S + (6, 1))
    inf = jnp.inf
    bounds = _vec([inf, p["z_max"], (ms + mu) * G, p["u_max"], inf, inf], S)
    return LinearPlant(
        A, B_u, B_w, C_z, D_zu, D_zw, bounds,
        bounded=_is_bounded(inf, z_max, 1.0, u_max, inf, inf),
        state_names=("defl", "body_vel", "tyre_defl", "wheel_vel"),
        input_names=("force",),
        disturbance_names=("road_vel",),
        output_names=("body_acc", "defl", "tyre_load", "force", "body_vel", "wheel_vel"),
        model="quarter_car",
    )


# --------------------------------------------------------------------------------------
# half car (seed 000)


def _check_half_car(ms, Iy, muf, mur, a, b, kf, kr, cf, cr, ktf, ktr):
    for name, v in dict(ms=ms, muf=muf, mur=mur).items():
        _check(name, v, "mass")
    _check("Iy", Iy, "inertia")
    _check("a", a, "length")
    _check("b", b, "length")
    for name, v in dict(kf=kf, kr=kr, ktf=ktf, ktr=ktr).items():
        _check(name, v, "stiffness")
    _check("cf", cf, "damping", positive=False)
    _check("cr", cr, "damping", positive=False)


def half_car(
    ms, Iy, muf, mur, a, b, kf, kr, cf, cr, ktf, ktr, *, z_max=0.1, u_max=jnp.inf
) -> LinearPlant:
    """Half car (heave and pitch, two wheels), main-text form of seed 000 (Eq. 6).

    Args (SI units, scalars or broadcastable arrays of batch shape ``S``):
        ms: body mass [kg]; Iy: pitch inertia [kg m^2]; muf, mur: unsprung masses [kg];
        a, b: CG to front / rear axle [m]; kf, kr: suspension stiffness [N/m];
        cf, cr: suspension damping [N s/m]; ktf, ktr: tyre stiffness [N/m];
        z_max: deflection bound [m]; u_max: actuator force bound [N].

    State ``x = [z_sf - z_uf, z_sr - z_ur, z_sf', z_sr', z_uf - z_rf, z_ur - z_rr, z_uf', z_ur']``,
    input ``u = [u_f, u_r]`` [N], disturbance ``w = [z_rf', z_rr']`` [m/s]. Outputs:
    ``body_acc`` (heave z_c'' [m/s^2]), ``pitch_acc`` [rad/s^2], ``defl_front``, ``defl_rear``
    [m] (bound z_max), ``tyre_load_front``, ``tyre_load_rear`` (k_t (z_u - z_r) [N], bounds the
    static tyre loads F_tf, F_tr), ``force_front``, ``force_rear`` [N] (bound u_max).
    """
    _check_half_car(ms, Iy, muf, mur, a, b, kf, kr, cf, cr, ktf, ktr)
    _check("z_max", z_max, "deflection")
    _check_force_bound("u_max", u_max)
    A, B_u, B_w, C_z, D_zu, D_zw, bounds = _half_car_matrices(dict(
        ms=ms, Iy=Iy, muf=muf, mur=mur, a=a, b=b, kf=kf, kr=kr, cf=cf, cr=cr, ktf=ktf, ktr=ktr,
        z_max=z_max, u_max=u_max))
    inf = jnp.inf
    return LinearPlant(
        A, B_u, B_w, C_z, D_zu, D_zw, bounds,
        bounded=_is_bounded(inf, inf, z_max, z_max, 1.0, 1.0, u_max, u_max),
        state_names=("defl_front", "defl_rear", "body_vel_front", "body_vel_rear",
                     "tyre_defl_front", "tyre_defl_rear", "wheel_vel_front", "wheel_vel_rear"),
        input_names=("force_front", "force_rear"),
        disturbance_names=("road_vel_front", "road_vel_rear"),
        output_names=("body_acc", "pitch_acc", "defl_front", "defl_rear", "tyre_load_front",
                      "tyre_load_rear", "force_front", "force_rear"),
        model="half_car",
    )


# the array work of a constructor as one compiled program per batch shape: op by op, a first
# half car of a new batch size compiled some thirty small programs (0.4 s)
@jax.jit
def _half_car_matrices(params):
    p, S = _broadcast(**params)
    ms, Iy, muf, mur, a, b = (p[k] for k in ("ms", "Iy", "muf", "mur", "a", "b"))
    kf, kr, cf, cr, ktf, ktr = (p[k] for k in ("kf", "kr", "cf", "cr", "ktf", "ktr"))
    t11 = 1 / ms + a**2 / Iy
    t12 = 1 / ms - a * b / Iy
    t22 = 1 / ms + b**2 / Iy
    A = _mat(
        [
            [0, 0, 1, 0, 0, 0, -1, 0],
            [0, 0, 0, 1, 0, 0, 0, -1],
            [-t11 * kf, -t12 * kr, -t11 * cf, -t12 * cr, 0, 0, t11 * cf, t12 * cr],
            [-t12 * kf, -t22 * kr, -t12 * cf, -t22 * cr, 0, 0, t12 * cf, t22 * cr],
            [0, 0, 0, 0, 0, 0, 1, 0],
            [0, 0, 0, 0, 0, 0, 0, 1],
            [kf / muf, 0, cf / muf, 0, -ktf / muf, 0, -cf / muf, 0],
            [0, kr / mur, 0, cr / mur, 0, -ktr / mur, 0, -cr / mur],
        ],
        S,
    )
    B_u = _mat([[0, 0], [0, 0], [t11, t12], [t12, t22], [0, 0], [0, 0],
                [-1 / muf, 0], [0, -1 / mur]], S)
    B_w = _mat([[0, 0], [0, 0], [0, 0], [0, 0], [-1, 0], [0, -1], [0, 0], [0, 0]], S)
    C_z = _mat(
        [
            [-kf / ms, -kr / ms, -cf / ms, -cr / ms, 0, 0, cf / ms, cr / ms],
            [-a * kf / Iy, b * kr / Iy, -a * cf / Iy, b * cr / Iy, 0, 0, a * cf / Iy, -b * cr / Iy],
            [1, 0, 0, 0, 0, 0, 0, 0],
            [0, 1, 0, 0, 0, 0, 0, 0],
            [0, 0, 0, 0, ktf, 0, 0, 0],
            [0, 0, 0, 0, 0, ktr, 0, 0],
            [0, 0, 0, 0, 0, 0, 0, 0],
            [0, 0, 0, 0, 0, 0, 0, 0],
        ],
        S,
    )
    D_zu = _mat([[1 / ms, 1 / ms], [a / Iy, -b / Iy], [0, 0], [0, 0], [0, 0], [0, 0],
                 [1, 0], [0, 1]], S)
    D_zw = jnp.zeros(S + (8, 2))
    F_tf = (b * ms * G + (a + b) * muf * G) / (a + b)
    F_tr = (a * ms * G + (a + b) * mur * G) / (a + b)
    inf = jnp.inf
    bounds = _vec([inf, inf, p["z_max"], p["z_max"], F_tf, F_tr, p["u_max"], p["u_max"]], S)
    return A, B_u, B_w, C_z, D_zu, D_zw, bounds


def half_car_appendix(ms, Iy, muf, mur, a, b, kf, kr, cf, cr, ktf, ktr):
    """Seed 000's appendix form in absolute coordinates, road *displacement* input.

    Returns ``(A_a, B1_a, B2_a, T)`` as arrays of shapes ``S + (8, 8)``, ``S + (8, 2)``,
    ``S + (8, 2)``, ``S + (8, 8)`` with state ``x_a = [z_c, z_c', phi, phi', z_uf, z_ur, z_uf', z_ur']``
    and the change of coordinates ``x = T x_a - [0, 0, 0, 0, z_rf, z_rr, 0, 0]``.
    Provided as an independent derivation to check :func:`half_car` against
    (``A = T A_a T^-1``, ``B_u = T B2_a``). Validates its parameters like :func:`half_car`.
    """
    _check_half_car(ms, Iy, muf, mur, a, b, kf, kr, cf, cr, ktf, ktr)
    p, S = _broadcast(ms=ms, Iy=Iy, muf=muf, mur=mur, a=a, b=b, kf=kf, kr=kr, cf=cf, cr=cr,
                      ktf=ktf, ktr=ktr)
    ms, Iy, muf, mur, a, b = (p[k] for k in ("ms", "Iy", "muf", "mur", "a", "b"))
    kf, kr, cf, cr, ktf, ktr = (p[k] for k in ("kf", "kr", "cf", "cr", "ktf", "ktr"))
    r2 = [-(kf + kr), -(cf + cr), -(a * kf - b * kr), -(a * cf - b * cr), kf, kr, cf, cr]
    r4 = [-(a * kf - b * kr), -(a * cf - b * cr), -(a**2 * kf + b**2 * kr),
          -(a**2 * cf + b**2 * cr), a * kf, -b * kr, a * cf, -b * cr]
    A_a = _mat(
        [
            [0, 1, 0, 0, 0, 0, 0, 0],
            [e / ms for e in r2],
            [0, 0, 0, 1, 0, 0, 0, 0],
            [e / Iy for e in r4],
            [0, 0, 0, 0, 0, 0, 1, 0],
            [0, 0, 0, 0, 0, 0, 0, 1],
            [kf / muf, cf / muf, a * kf / muf, a * cf / muf, -(kf + ktf) / muf, 0, -cf / muf, 0],
            [kr / mur, cr / mur, -b * kr / mur, -b * cr / mur, 0, -(kr + ktr) / mur, 0, -cr / mur],
        ],
        S,
    )
    B1_a = _mat([[0, 0]] * 6 + [[ktf / muf, 0], [0, ktr / mur]], S)
    B2_a = _mat([[0, 0], [1 / ms, 1 / ms], [0, 0], [a / Iy, -b / Iy], [0, 0], [0, 0],
                 [-1 / muf, 0], [0, -1 / mur]], S)
    T = _mat(
        [
            [1, 0, a, 0, -1, 0, 0, 0],
            [1, 0, -b, 0, 0, -1, 0, 0],
            [0, 1, 0, a, 0, 0, 0, 0],
            [0, 1, 0, -b, 0, 0, 0, 0],
            [0, 0, 0, 0, 1, 0, 0, 0],
            [0, 0, 0, 0, 0, 1, 0, 0],
            [0, 0, 0, 0, 0, 0, 1, 0],
            [0, 0, 0, 0, 0, 0, 0, 1],
        ],
        S,
    )
    return A_a, B1_a, B2_a, T


def half_car_uncertainty(ms, kf, kr, cf, cr, *, spread=0.1):
    """Seed 000's norm-bounded sprung-mass uncertainty ``[dA, dB_u] = H F [E1, E2]``, ``|F| <= 1``.

    ``H = (spread / ms) [0, 0, 1, 1, 0, 0, 0, 0]^T`` (shape ``S + (8, 1)``),
    ``E1 = [-kf, -kr, -cf, -cr, 0, 0, cf, cr]`` (``S + (1, 8)``), ``E2 = [1, 1]`` (``S + (1, 2)``):
    a change of ``1/ms`` by ``+-spread`` (relative), i.e. ``ms`` in ``ms / (1 +- spread)``.
    ``spread`` must lie in ``[0, 1)`` (at 1 the lighter body would have zero mass).
    """
    _check("ms", ms, "mass")
    for name, v in dict(kf=kf, kr=kr).items():
        _check(name, v, "stiffness")
    for name, v in dict(cf=cf, cr=cr).items():
        _check(name, v, "damping", positive=False)
    check_range("spread", spread, lo=0.0, lo_open=False, hi=1.0, hi_open=True, unit="-",
                why="a relative change of 1/ms")
    p, S = _broadcast(ms=ms, kf=kf, kr=kr, cf=cf, cr=cr, spread=spread)
    h = p["spread"] / p["ms"]
    H = _mat([[0], [0], [h], [h], [0], [0], [0], [0]], S)
    E1 = _mat([[-p["kf"], -p["kr"], -p["cf"], -p["cr"], 0, 0, p["cf"], p["cr"]]], S)
    E2 = _mat([[1, 1]], S)
    return H, E1, E2


# --------------------------------------------------------------------------------------
# in-wheel-motor quarter car with a dynamic-damper motor (seed 002)


def damper_motor_quarter_car(
    ms, mu, md, ks, cs, kd, cd, kt, *, z_max=0.1, f_max=3000.0, u_max=3000.0
) -> LinearPlant:
    """Quarter car whose in-wheel motor hangs on the wheel as a dynamic damper (seed 002).

    Args (SI units, scalars or broadcastable arrays of batch shape ``S``):
        ms, mu, md: sprung, unsprung and motor mass [kg]; ks, kd, kt: suspension, motor
        suspension and tyre stiffness [N/m]; cs, cd: suspension and motor damping [N s/m];
        z_max: deflection bound [m]; f_max: motor dynamic-force bound [N];
        u_max: actuator force bound [N].

    State ``x = [xs - xu, xs', xd - xu, xd', xu - xg, xu']``, input ``u = fa`` [N] (acting
    *down* on the body, ``ms xs'' = ... - fa``), disturbance ``w = xg'`` [m/s]. Outputs:
    ``body_acc`` [m/s^2], ``defl`` [m] (bound z_max), ``motor_force`` (the paper's F_dynamic
    row ``[ks, cs, kd, cd, 0, -(cs + cd)] x + fa`` [N], bound f_max), ``tyre_load``
    kt (xu - xg) [N] (bound (ms + mu + md) g), ``force`` fa [N] (bound u_max),
    ``motor_acc`` xd'' [m/s^2].
    """
    for name, v in dict(ms=ms, mu=mu, md=md).items():
        _check(name, v, "mass")
    for name, v in dict(ks=ks, kd=kd, kt=kt).items():
        _check(name, v, "stiffness")
    _check("z_max", z_max, "deflection")
    _check("f_max", f_max, "force")
    _check("u_max", u_max, "force")
    _check("cs", cs, "damping", positive=False)
    _check("cd", cd, "damping", positive=False)
    p, S = _broadcast(ms=ms, mu=mu, md=md, ks=ks, cs=cs, kd=kd, cd=cd, kt=kt, z_max=z_max,
                      f_max=f_max, u_max=u_max)
    ms, mu, md, ks, cs, kd, cd, kt = (p[k] for k in ("ms", "mu", "md", "ks", "cs", "kd", "cd", "kt"))
    A = _mat(
        [
            [0, 1, 0, 0, 0, -1],
            [-ks / ms, -cs / ms, 0, 0, 0, cs / ms],
            [0, 0, 0, 1, 0, -1],
            [0, 0, -kd / md, -cd / md, 0, cd / md],
            [0, 0, 0, 0, 0, 1],
            [ks / mu, cs / mu, kd / mu, cd / mu, -kt / mu, -(cs + cd) / mu],
        ],
        S,
    )
    B_u = _mat([[0], [-1 / ms], [0], [0], [0], [1 / mu]], S)
    B_w = _mat([[0], [0], [0], [0], [-1], [0]], S)
    C_z = _mat(
        [
            [-ks / ms, -cs / ms, 0, 0, 0, cs / ms],
            [1, 0, 0, 0, 0, 0],
            [ks, cs, kd, cd, 0, -(cs + cd)],
            [0, 0, 0, 0, kt, 0],
            [0, 0, 0, 0, 0, 0],
            [0, 0, -kd / md, -cd / md, 0, cd / md],
        ],
        S,
    )
    D_zu = _mat([[-1 / ms], [0], [1], [0], [1], [0]], S)
    D_zw = jnp.zeros(S + (6, 1))
    inf = jnp.inf
    bounds = _vec([inf, p["z_max"], p["f_max"], (ms + mu + md) * G, p["u_max"], inf], S)
    return LinearPlant(
        A, B_u, B_w, C_z, D_zu, D_zw, bounds,
        bounded=_is_bounded(inf, z_max, f_max, 1.0, u_max, inf),
        state_names=("defl", "body_vel", "motor_defl", "motor_vel", "tyre_defl", "wheel_vel"),
        input_names=("force",),
        disturbance_names=("road_vel",),
        output_names=("body_acc", "defl", "motor_force", "tyre_load", "force", "motor_acc"),
        model="damper_motor_quarter_car",
    )


# --------------------------------------------------------------------------------------
# bicycle lateral model with state delay (seed 004)


@dataclasses.dataclass(frozen=True)
class LateralUncertainty:
    """Norm-bounded cornering-stiffness uncertainty of seed 004 (Eq. 7).

    ``A + Aa Ne``, ``A_d + Ad_tilde Ne``, ``B_u + Bu_tilde Ne`` with ``|Ne(t)| <= 1``;
    shapes ``S + (2, 2)``, ``S + (2, 2)``, ``S + (2, 1)``.
    """

    Aa: Array
    Ad_tilde: Array
    Bu_tilde: Array


jax.tree_util.register_dataclass(
    LateralUncertainty, data_fields=["Aa", "Ad_tilde", "Bu_tilde"], meta_fields=[]
)


def _lateral_matrices(m, Iz, lf, lr, Cf, Cr, vx, kinematic):
    b1 = lf + lr
    a01, a02, a03 = Cf + Cr, lr * Cr - lf * Cf, lf**2 * Cf + lr**2 * Cr
    a04, a05, a06 = lf * Cf + lr * Cr, lr**2 * Cr - lf**2 * Cf, lf**3 * Cf + lr**3 * Cr
    A = [[-2 * a01 / (m * vx), 2 * a02 / (m * vx**2) - kinematic],
         [2 * a02 / Iz, -2 * a03 / (Iz * vx)]]
    Ad = [[-2 * a04 / (m * b1 * vx), 2 * a05 / (m * b1 * vx**2)],
          [2 * a05 / (Iz * b1), -2 * a06 / (Iz * b1 * vx)]]
    B = [[2 * Cf / (m * vx)], [2 * lf * Cf / Iz]]
    return A, Ad, B


def bicycle_lateral(m, Iz, lf, lr, Cf, Cr, vx, *, Cf_spread=0.2, Cr_spread=0.2,
                    delay_sign=1.0):
    """Linear single-track lateral model with the delay "concentrated in the state" (seed 004).

    ``x' = A x + A_d x(t - tau) + B_u u + B_w delta_drv`` with ``x = [beta, r]`` (rad, rad/s),
    ``u`` the AFS correction of the front road-wheel angle [rad] and ``delta_drv`` the
    driver's road-wheel angle [rad] (``B_w = B_u``: both steer the front wheels).

    Args (SI units, broadcastable arrays of batch shape ``S``): m [kg], Iz [kg m^2], lf, lr
    [m], Cf, Cr cornering stiffness *per tyre* [N/rad] (the nominal Cfm, Crm), vx [m/s],
    Cf_spread, Cr_spread: relative half-width of the cornering-stiffness range (Cfn = spread Cf);
    delay_sign: ``+1`` (the default, used in docs/reproduction.md) or ``-1`` for the delayed
        slip term.

    Returns ``(plant, uncertainty)``: a :class:`LinearPlant` with ``A_d`` set and outputs
    ``side_slip`` beta [rad], ``yaw_rate`` r [rad/s], ``lat_acc`` vx (beta' + r) [m/s^2]
    (delay-free part; the delayed term is omitted from this output), and the
    :class:`LateralUncertainty` directions.
    """
    _check("m", m, "mass")
    _check("Iz", Iz, "inertia")
    _check("lf", lf, "length")
    _check("lr", lr, "length")
    _check("Cf", Cf, "cornering")
    _check("Cr", Cr, "cornering")
    _check("vx", vx, "speed")
    for name, v in dict(Cf_spread=Cf_spread, Cr_spread=Cr_spread).items():
        # at 1 the lower corner of the stiffness range is a tyre without grip
        check_range(name, v, lo=0.0, lo_open=False, hi=1.0, hi_open=True, unit="-")
    if _is_concrete(delay_sign):
        check_range("delay_sign", delay_sign, unit="-")
        if not np.all(np.abs(np.asarray(delay_sign, dtype=float)) == 1.0):
            raise ValueError(f"delay_sign = {delay_sign!r} must be +1 or -1 (the sign of the "
                             "delayed slip term)")
    p, S = _broadcast(m=m, Iz=Iz, lf=lf, lr=lr, Cf=Cf, Cr=Cr, vx=vx, sf=Cf_spread, sr=Cr_spread,
                      sign=delay_sign)
    m, Iz, lf, lr, Cf, Cr, vx = (p[k] for k in ("m", "Iz", "lf", "lr", "Cf", "Cr", "vx"))
    A, Ad, B = _lateral_matrices(m, Iz, lf, lr, Cf, Cr, vx, 1.0)
    Aa, Adt, Bt = _lateral_matrices(m, Iz, lf, lr, p["sf"] * Cf, p["sr"] * Cr, vx, 0.0)
    A, Ad, B = _mat(A, S), p["sign"][..., None, None] * _mat(Ad, S), _mat(B, S)
    unc = LateralUncertainty(_mat(Aa, S), p["sign"][..., None, None] * _mat(Adt, S), _mat(Bt, S))
    C_z = jnp.concatenate([jnp.broadcast_to(jnp.eye(2), S + (2, 2)),
                           vx[..., None, None] * (A[..., :1, :] + _mat([[0, 1]], S))], axis=-2)
    D_z = jnp.concatenate([jnp.zeros(S + (2, 1)), vx[..., None, None] * B[..., :1, :]], axis=-2)
    plant = LinearPlant(
        A, B, B, C_z, D_z, D_z, _vec([jnp.inf] * 3, S), A_d=Ad, bounded=(False,) * 3,
        state_names=("side_slip", "yaw_rate"),
        input_names=("steer_afs",),
        disturbance_names=("steer_driver",),
        output_names=("side_slip", "yaw_rate", "lat_acc"),
        model="bicycle_lateral",
    )
    return plant, unc
