"""Gradient-based control through the differentiable solver.

The static sweep of Fan et al. (arXiv 2003.03419, Fig. 2) finds the best constant
rotation ``(eps1, eps2)`` by trying 169 of them; the solver here is differentiable, so
the same objective (the main cylinder's mean drag over a window, from the developed
wake) can be descended by its gradient instead:

* :func:`mean_drag_objective`: ``J(eps) = mean Cd`` over ``n_average`` steps after
  ``n_settle`` steps at constant rotation, from a given state, with its gradient by
  reverse mode through a rollout checkpointed every ``inner`` steps (one stored state
  per group, so memory grows with the window over ``inner``);
* :func:`optimise_static`: projected Adam (optax) on ``eps`` in the box
  ``[-eps_max, eps_max]^2``: a step, then the projection back onto the box, so an
  optimum on the boundary (the drag task's corner) is reached exactly.
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
import optax

from jaxflow.config import FlowConfig
from jaxflow.solver import FlowState, make_rollout


def mean_drag_objective(
    config: FlowConfig,
    state: FlowState,
    n_settle: int,
    n_average: int,
    *,
    inner: int = 16,
    force: str = "total",
) -> Callable:
    """``value_and_grad(eps) -> (mean Cd, dJ/deps)``, jitted; ``eps`` the control
    cylinders' rates ``(eps1, eps2)``, the main cylinder at rest.

    The window is rounded up to a multiple of ``inner`` (the checkpoint group).
    """
    if len(config.bodies) != 3:
        raise ValueError("the objective needs the main and two control cylinders")
    if n_settle < 0 or n_average < 1 or inner < 1:
        raise ValueError(
            f"need n_settle >= 0, n_average >= 1, inner >= 1; got {n_settle}, "
            f"{n_average}, {inner}"
        )
    if force not in ("total", "pressure"):
        raise ValueError(f"force must be 'total' or 'pressure', got {force!r}")
    n = inner * math.ceil((n_settle + n_average) / inner)
    rollout = make_rollout(config, n, inner=inner)
    dtype = state.u.dtype

    def objective(eps):
        rotation = jnp.concatenate([jnp.zeros(1, dtype), jnp.asarray(eps, dtype)])
        _, forces = rollout(state, rotation)
        f = forces.total if force == "total" else forces.pressure
        return 2.0 * jnp.mean(f[n - n_average :, 0, 0])

    return jax.jit(jax.value_and_grad(objective))


class StaticStep(NamedTuple):
    iteration: int
    eps: np.ndarray  # the point evaluated
    cd: float  # J(eps)
    grad: np.ndarray
    wall_s: float


def optimise_static(
    value_and_grad: Callable,
    eps_max: float,
    *,
    start=(0.0, 0.0),
    iterations: int = 20,
    learning_rate: float = 0.5,
    tol: float = 1e-4,
    on_step: Callable[[StaticStep], None] | None = None,
) -> list[StaticStep]:
    """Projected Adam on ``eps`` in ``[-eps_max, eps_max]^2`` from ``start``.

    Every iteration evaluates ``J`` and its gradient at the current point, records
    it, steps, and projects back onto the box; it stops early once the projected
    step moves ``eps`` by less than ``tol`` (a corner optimum: the gradient points
    out of the box). A non-finite value or gradient stops with an error naming the
    point (a blown-up rollout).
    """
    if not (math.isfinite(eps_max) and eps_max > 0):
        raise ValueError(f"eps_max must be positive and finite, got {eps_max!r}")
    if iterations < 1 or not (math.isfinite(learning_rate) and learning_rate > 0):
        raise ValueError("need iterations >= 1 and a positive, finite learning rate")
    eps = jnp.clip(jnp.asarray(start, jnp.float32), -eps_max, eps_max)
    opt = optax.adam(learning_rate)
    opt_state = opt.init(eps)
    history = []
    for i in range(iterations):
        t0 = time.perf_counter()
        value, grad = value_and_grad(eps)
        value, grad = float(value), np.asarray(grad, np.float64)
        if not (math.isfinite(value) and np.isfinite(grad).all()):
            raise FloatingPointError(
                f"the objective or its gradient is not finite at eps = "
                f"{np.asarray(eps).tolist()} (iteration {i + 1})"
            )
        step = StaticStep(i + 1, np.asarray(eps, np.float64), value, grad,
                          time.perf_counter() - t0)
        history.append(step)
        if on_step is not None:
            on_step(step)
        updates, opt_state = opt.update(jnp.asarray(grad, jnp.float32), opt_state)
        new = jnp.clip(optax.apply_updates(eps, updates), -eps_max, eps_max)
        if float(jnp.max(jnp.abs(new - eps))) < tol:
            break
        eps = new
    return history
