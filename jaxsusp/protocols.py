"""The extension points of :func:`jaxsusp.simulate.simulate`: what a controller, a plant and a
delay process must provide. Every built-in class satisfies these; so may a user's own class,
with no change to the simulator (worked examples: ``docs/extending.md``, ``examples/``).

Layout. Inside the simulator every signal is *batch-last*: the plant state ``y``/``x`` is
``(n, B)``, a command ``u`` ``(m, B)``, a disturbance sample ``w`` ``(q, B)``, with ``B`` the
number of samples run together (1 for one run). Users give per-sample parameters with
*leading* batch axes ``S`` (``B = prod S``), like the plant's.

Per-sample parameters are declared, not guessed. A controller (or actuator, or nonlinear
plant) that is a frozen dataclass registered as a pytree (:func:`jaxsusp.pytree.
pytree_dataclass`) declares ``event_ndims: ClassVar[dict]``, the rank of one sample's value
of each array field (default 0). Before the loop the simulator calls
:func:`jaxsusp.pytree.batch_last` on it: a field with more axes than its event rank is
per-sample, and arrives in ``step`` as ``event shape + (B,)``; a field with exactly its event
rank is shared and arrives unchanged. ``step`` may therefore tell the two apart by rank alone
(``K.ndim == 2`` shared, ``3`` per sample), and must work for both. The simulator's batch
blocks (``block_size``) split exactly the declared per-sample fields.

A delay process declares its own batch axes (``batch_shape``) and whether it draws random
numbers (``random``: then ``simulate`` requires ``key=``).
"""
from __future__ import annotations

from typing import Any, Protocol, runtime_checkable

import jax

__all__ = ["Controller", "LinearController", "SampledPlant", "NonlinearPlant",
           "DelayProcess", "NONLINEAR_PLANT_MEMBERS"]


@runtime_checkable
class Controller(Protocol):
    """A sampled control law as a pure ``(init, step)`` pair.

    Contract:

    - ``init(n_batch) -> state``: the law's internal state for ``n_batch = B`` samples, a
      pytree of arrays with the batch last (``()`` if stateless). Called once, outside the
      time loop.
    - ``step(state, y, t) -> (state, u)``: one sample instant. ``y`` ``(n, B)`` the plant
      state (an output-feedback law picks its measured rows), ``t`` the time [s] (a traced
      scalar), ``u`` the command ``(m, B)`` [N or rad] before delay and actuator. Must be
      a pure JAX function of its arguments and the controller's fields (it is traced once
      into ``lax.scan``), returning a state of the same structure, shapes and dtypes.

    Optional members the simulator reads:

    - ``event_ndims`` (class attribute ``{field: rank}``): which fields are per-sample (see
      the module docstring); absent, every array field is a per-sample scalar or shared.
    - ``dt`` [s]: a law that integrates its own states with a step states it; ``simulate``
      refuses another simulation step.
    - ``state_gain(n_states)``: see :class:`LinearController`.
    """

    def init(self, n_batch: int) -> Any:
        """Initial controller state for ``n_batch`` samples (batch last; ``()`` if none)."""
        ...

    def step(self, state: Any, y: jax.Array, t: jax.Array) -> tuple[Any, jax.Array]:
        """``(state, y (n, B), t [s]) -> (next state, u (m, B) [N or rad])``."""
        ...


@runtime_checkable
class LinearController(Controller, Protocol):
    """A :class:`Controller` whose law is a static linear state feedback ``u = K x``.

    ``state_gain(n_states)`` returns ``K`` on the full state, ``S + (m, n)`` (leading batch
    axes as the user gave them), or ``None`` when the law is not linear after all (a measured
    fuzzy premise). With it, and a linear time-invariant loop, ``simulate`` decides
    stability from the spectral radius of the sampled loop instead of the trajectory.
    """

    def state_gain(self, n_states: int) -> jax.Array | None:
        """Equivalent gain on the full state, ``S + (m, n_states)``, or ``None``."""
        ...


@runtime_checkable
class SampledPlant(Protocol):
    """What the time loop calls on a plant, in batch-last layout.

    Satisfied by :class:`jaxsusp.discretize.DiscretePlant` (the exact sampled model of a
    continuous :class:`jaxsusp.plants.LinearPlant`, which ``simulate`` discretises itself)
    and by every :class:`NonlinearPlant`.

    - ``dt`` [s]: the sample step (static).
    - ``bounds`` ``(p,)`` or ``S + (p,)``: hard bound of each output (``inf``: none).
    - ``step(x, u, w, t, w_next=None, x_delayed=None) -> x_next``: ``x`` ``(n, B)``, ``u``
      ``(m, B)`` the applied (delayed, saturated) input, ``w`` ``(q, B)``, ``t`` [s]; with
      first-order hold ``w_next`` ``(q, B)`` is the next disturbance sample, with a state
      delay ``x_delayed`` ``(n, B)`` the delayed state. Returns ``(n, B)``.
    - ``outputs(x, u, w) -> z`` ``(p, B)``: the performance outputs at the start of the step.
    """

    dt: float
    bounds: jax.Array

    def step(self, x, u, w, t, w_next=None, x_delayed=None) -> jax.Array:
        """``x_{k+1}`` ``(n, B)`` from ``x_k`` ``(n, B)``, ``u_k`` ``(m, B)``, ``w_k``
        ``(q, B)``."""
        ...

    def outputs(self, x, u, w) -> jax.Array:
        """``z_k`` ``(p, B)`` from ``x_k``, ``u_k``, ``w_k`` (batch last)."""
        ...


NONLINEAR_PLANT_MEMBERS = ("dt", "bounds", "output_names", "n_states", "batch_shape", "step",
                           "outputs")
"""The attributes a nonlinear plant must have (:class:`NonlinearPlant`)."""


@runtime_checkable
class NonlinearPlant(SampledPlant, Protocol):
    """A :class:`SampledPlant` that is not a linear model, for example
    :class:`jaxsusp.lateral.SingleTrack`.

    Beyond ``dt``, ``bounds``, ``step`` and ``outputs``: ``n_states`` (int ``n``),
    ``batch_shape`` (its leading batch axes ``S``, ``()`` if shared), ``output_names``
    (``p`` strings). As a pytree dataclass it declares ``event_ndims`` like a controller (its
    scalar parameters default to rank 0, ``bounds`` is rank 1).
    """

    n_states: int
    output_names: tuple[str, ...]

    @property
    def batch_shape(self) -> tuple[int, ...]:
        """Leading batch axes ``S`` of the plant's parameters."""
        ...


@runtime_checkable
class DelayProcess(Protocol):
    """How many steps back the actuator (or the delayed dynamics) reads, step by step.

    Contract:

    - ``max_delay() -> float``: a static upper bound [s] of every delay the process can
      produce; it sizes the ring buffer (must be concrete, also under ``jit``).
    - ``offsets(dt, n_steps, batch_shape, key=None) -> (offsets, varying)``: the delays in
      units of steps of ``dt`` [s] (float; ``simulate`` rounds or interpolates them).
      ``varying=False``: a scalar or an array broadcasting to ``batch_shape`` (one delay per
      sample for the whole horizon); ``varying=True``: ``(n_steps,) + batch_shape`` (time
      first). ``key`` is a typed ``jax.random`` key of shape ``()`` (one draw for the whole
      batch) or of a shape broadcasting to ``batch_shape`` (per-sample keys); ``None`` for a
      process that is not random.
    - ``batch_shape``: the process's own batch axes ``S'`` (``()`` if shared by all
      samples); they join the simulation's batch shape.
    - ``random``: ``True`` if ``offsets`` draws from ``key`` (``simulate`` then requires
      one).

    Concrete offsets should be NumPy arrays where possible: ``simulate`` can then check them
    (whole steps, bounds) even inside ``jit``.
    """

    random: bool

    @property
    def batch_shape(self) -> tuple[int, ...]:
        """The process's own batch axes ``S'`` (``()``: shared by every sample)."""
        ...

    def max_delay(self) -> float:
        """Static upper bound of the delay [s]."""
        ...

    def offsets(self, dt: float, n_steps: int, batch_shape: tuple[int, ...],
                key: jax.Array | None = None) -> tuple[Any, bool]:
        """``(delays [steps], varying)``: scalar / ``batch_shape``, or ``(n_steps,) +
        batch_shape`` when ``varying``."""
        ...
