"""The paper's flow-control task as a pure, vmappable, gymnax-style environment.

Fan et al. (2020), Table 1 and §2: from the developed wake at t = 80 D/U, every action
``a in [-1, 1]^2`` sets the control cylinders' rotation rates ``eps = a eps_max``
(eps_max = 5), the flow advances 16 solver steps (0.12 D/U), and the agent observes the
main cylinder's drag and lift coefficients averaged over those steps. The episode is
truncated (not terminated) at t = 130, after 417 actions.

API (gymnax 1.0): ``reset(key, params) -> (obs, state)`` and
``step(key, state, action, params) -> (obs, state, reward, terminated, truncated,
info)``. ``EnvParams`` are traced (vmappable, differentiable); ``CylinderTask`` fixes
shapes and loop lengths. ``step`` does not reset by itself: the flow episodes are long
and the caller decides (the truncated transition bootstraps, see ``agents``).

Rewards (Fan et al. §3, computed from the observation after the action):

* drag tasks: ``r = -sgn(Cd) Cd^2 - w Cl^2`` (case I/II: w = 0.1, case III: w = 0);
* power task: ``r = eta = (Cd0 - Cd) - C_f (pi d / D)(|eps1|^3 + |eps2|^3)``.

``power_weight`` blends the two (0: drag, 1: power), so both can sit in one vmap.
"""

from __future__ import annotations

import dataclasses
import math
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from jaxflow import config, paper
from jaxflow.config import FlowConfig
from jaxflow.solver import FlowState, SolverBlowUp, make_step
from jaxflow.wake import HISTORY, developed_wake


@dataclasses.dataclass(frozen=True)
class CylinderTask:
    """Shape-fixing settings of the task (static, hashable)."""

    flow: FlowConfig = dataclasses.field(default_factory=config.paper)
    steps_per_action: int = paper.STEPS_PER_ACTION
    t_start: float = paper.T_START
    t_end: float = paper.T_END
    force: str = "total"  # "pressure": the published code's pressure-only forces
    obs_order: str = "cd_cl"  # "cl_cd": the order the published code sends
    one_action: bool = False  # power task: one action a, eps2 = a eps_max = -eps1

    def __post_init__(self):
        if not (isinstance(self.steps_per_action, int) and self.steps_per_action >= 1):
            raise ValueError(
                "CylinderTask.steps_per_action must be a positive integer, got "
                f"{self.steps_per_action!r}"
            )
        finite = all(
            isinstance(t, int | float) and math.isfinite(t)
            for t in (self.t_start, self.t_end)
        )
        if not (finite and self.t_end > self.t_start > 0):
            raise ValueError(
                "CylinderTask needs finite 0 < t_start < t_end (control starts from "
                f"a developed wake), got t_start={self.t_start!r}, t_end={self.t_end!r}"
            )
        if self.force not in ("total", "pressure"):
            raise ValueError(
                f"CylinderTask.force must be 'total' or 'pressure', got {self.force!r}"
            )
        if self.obs_order not in ("cd_cl", "cl_cd"):
            raise ValueError(
                f"CylinderTask.obs_order must be 'cd_cl' or 'cl_cd', "
                f"got {self.obs_order!r}"
            )
        if len(self.flow.bodies) != 3:
            raise ValueError(
                "CylinderTask.flow must hold the main and two control "
                f"cylinders, got {len(self.flow.bodies)} bodies"
            )

    @property
    def action_dt(self) -> float:
        return self.steps_per_action * self.flow.dt

    @property
    def n_actions(self) -> int:
        """Actions per episode, ``ceil((t_end - t_start) / action_dt)``: 417 in the
        paper."""
        return math.ceil((self.t_end - self.t_start) / self.action_dt - 1e-9)

    @property
    def action_dim(self) -> int:
        return 1 if self.one_action else 2

    def replace(self, **changes) -> CylinderTask:
        return dataclasses.replace(self, **changes)


class _EnvParams(NamedTuple):
    """Traced parameters of the task (each can be vmapped or differentiated).

    ``c_f`` defaults to the tank's value; ``CylinderEnv.default_params`` sets it from
    the flow's Reynolds number (:func:`jaxflow.paper.skin_friction_coefficient`).
    ``cd0`` is the uncontrolled mean drag in eta; 0 (the default) is the published
    code's reward, which drops it: set it to :func:`uncontrolled_mean_cd` for the
    paper's eta.
    """

    eps_max: float = paper.EPS_MAX
    cl_weight: float = paper.CL_WEIGHT
    power_weight: float = 0.0
    cd0: float = 0.0
    c_f: float = paper.skin_friction_coefficient(paper.TANK_RE_SMALL)
    d_ratio: float = paper.D_RATIO
    obs_noise: float = 0.0  # std of Gaussian sensor noise added to (Cd, Cl)


#: (low, low inclusive?) bounds of each EnvParams field, checked on Python numbers.
_ENV_BOUNDS = {
    "eps_max": (0.0, True),
    "cl_weight": (0.0, True),
    "power_weight": (0.0, True),
    "c_f": (0.0, True),
    "d_ratio": (0.0, False),
    "obs_noise": (0.0, True),
}


class EnvParams(_EnvParams):
    """Traced parameters of the task; see ``_EnvParams`` for the fields.

    Python numbers are validated on construction (a negative ``eps_max`` would flip
    the sign convention silently); arrays and tracers pass unchecked, so the params
    still vmap and differentiate.
    """

    __slots__ = ()

    def __new__(cls, *args, **kwargs):
        self = super().__new__(cls, *args, **kwargs)
        for name, value in zip(self._fields, self, strict=True):
            if isinstance(value, bool) or not isinstance(value, int | float):
                continue
            low, inclusive = _ENV_BOUNDS.get(name, (None, True))
            ok = math.isfinite(value)
            if ok and low is not None:
                ok = value >= low if inclusive else value > low
            if ok and name == "power_weight":
                ok = value <= 1.0
            if not ok:
                bound = "" if low is None else (f" >= {low:g}" if inclusive
                                                else f" > {low:g}")
                if name == "power_weight":
                    bound = " in [0, 1]"
                raise ValueError(
                    f"EnvParams.{name} must be a finite number{bound}, got {value!r}"
                )
        return self


class EnvState(NamedTuple):
    flow: FlowState
    k: jnp.ndarray  # actions taken in this episode


class Box(NamedTuple):
    """A box space, shaped like gymnax's ``spaces.Box``."""

    low: Any
    high: Any
    shape: tuple
    dtype: Any

    def sample(self, key):
        return jax.random.uniform(key, self.shape, self.dtype, self.low, self.high)

    def contains(self, x) -> jnp.ndarray:
        x = jnp.asarray(x)
        return jnp.all((x >= self.low) & (x <= self.high))


class CylinderEnv:
    """The three-cylinder drag / power task. Build with :func:`make_cylinder_env`."""

    def __init__(self, task: CylinderTask, wake: FlowState, wake_obs):
        self.task = task
        self.wake = wake
        self.wake_coefficients = jnp.asarray(wake_obs, wake.u.dtype)  # (cd, cl)
        self._flow_step = make_step(task.flow)

    # -- gymnax-style interface ------------------------------------------------------
    @property
    def name(self) -> str:
        return f"Cylinders-{self.task.flow.name}"

    @property
    def default_params(self) -> EnvParams:
        flow = self.task.flow
        d_ratio = flow.bodies[1].d / flow.bodies[0].d
        return EnvParams(
            eps_max=min(paper.EPS_MAX, flow.max_rotation),
            c_f=paper.skin_friction_coefficient(flow.re * d_ratio),
            d_ratio=d_ratio,
        )

    @property
    def num_actions(self) -> int:
        return self.task.action_dim

    def action_space(self, params=None) -> Box:
        return Box(-1.0, 1.0, (self.task.action_dim,), jnp.float32)

    def observation_space(self, params=None) -> Box:
        return Box(-jnp.inf, jnp.inf, (2,), jnp.float32)

    def reset(self, key, params: EnvParams | None = None):
        params = self.default_params if params is None else params
        state = EnvState(flow=self.wake, k=jnp.asarray(0, jnp.int32))
        return self._observe(key, self.wake_coefficients, params), state

    def step(self, key, state: EnvState, action, params: EnvParams | None = None):
        params = self.default_params if params is None else params
        dtype = state.flow.u.dtype
        action, n_clipped = sanitise_action(action, self.task.action_dim, dtype)
        eps = self.rotation_rates(action, params)
        rotation = jnp.concatenate([jnp.zeros(1, dtype), eps])

        def body(flow, _):
            flow, forces = self._flow_step(flow, rotation)
            f = forces.total if self.task.force == "total" else forces.pressure
            return flow, f

        flow, f = jax.lax.scan(
            body, state.flow, None, length=self.task.steps_per_action
        )
        # (Cd, Cl) of every body, so a reader can see where the momentum goes;
        # the agent observes the main cylinder's.
        bodies = 2.0 * jnp.mean(f, axis=0)
        coeffs = bodies[0]
        blew_up = ~jnp.all(jnp.isfinite(coeffs))
        # A blow-up ends the episode with a flag: no NaN reaches the agent.
        coeffs = jnp.where(blew_up, 0.0, coeffs)
        obs = self._observe(key, coeffs, params)
        reward = jnp.where(blew_up, 0.0, self.reward_from_obs(obs, eps, params))
        k = state.k + 1
        truncated = k >= self.task.n_actions
        info = {
            "cd": coeffs[0],
            "cl": coeffs[1],
            "cd_bodies": jnp.where(blew_up, 0.0, bodies[:, 0]),
            "cl_bodies": jnp.where(blew_up, 0.0, bodies[:, 1]),
            "cd_total": jnp.where(blew_up, 0.0, jnp.sum(bodies[:, 0])),
            "eps": eps,
            "n_clipped": n_clipped,
            "blew_up": blew_up,
            "failed": blew_up,  # the trainer's word for a failed step
            "t": flow.t,
        }
        return obs, EnvState(flow, k), reward, blew_up, truncated & ~blew_up, info

    def failure_error(self, *, seed, episode, step, t):
        """The trainer's error for a step that blew up (``info["failed"]``): a
        :class:`jaxflow.solver.SolverBlowUp` naming where, and what to change."""
        where = f" at t = {t:.4f} D/U" if t is not None else ""
        return SolverBlowUp(
            f"the flow solution blew up in seed {seed}, episode {episode}, step "
            f"{step}{where}; the episode was not stored and the last checkpoint "
            "stands (try a smaller time step, a lower eps_max or a finer grid)",
            seed=seed,
            episode=episode,
            step=step,
            t=t,
        )

    # -- pieces --------------------------------------------------------------------
    def rotation_rates(self, action, params: EnvParams):
        """``(eps1, eps2)`` from a sanitised action; eps_max is capped at the rate the
        flow configuration's time step was checked for (``FlowConfig.max_rotation``)."""
        eps_max = jnp.minimum(params.eps_max, self.task.flow.max_rotation)
        if self.task.one_action:
            e2 = action[0] * eps_max
            return jnp.stack([-e2, e2])
        return action * eps_max

    def _observe(self, key, coeffs, params):
        noise = params.obs_noise * jax.random.normal(key, (2,), coeffs.dtype)
        obs = coeffs + noise
        return obs[::-1] if self.task.obs_order == "cl_cd" else obs

    def coefficients_from_obs(self, obs):
        """``(cd, cl)`` from an observation in the task's order."""
        if self.task.obs_order == "cl_cd":
            return obs[1], obs[0]
        return obs[0], obs[1]

    def reward_from_obs(self, obs, eps, params: EnvParams):
        cd, cl = self.coefficients_from_obs(obs)
        return reward(cd, cl, eps, params)


#: The paper's reward names (Fan et al. 2020, Sec. 3): -sgn(Cd) Cd^2 ("drag"), the same
#: minus 0.1 Cl^2 ("drag-lift"), and the power-gain efficiency eta ("power").
REWARDS = ("drag", "drag-lift", "power")
#: The observation filters: none, or the scalar Kalman filter (``jaxflow.filters``).
FILTERS = ("none", "kalman")
#: The paper's three cases (Fan et al. 2020, Sec. 3.1 and 4): reward and filter.
CASES = {
    "I": {"reward": "drag-lift", "filter": "kalman"},
    "II": {"reward": "drag-lift", "filter": "none"},
    "III": {"reward": "drag", "filter": "kalman"},
}
#: Lift weight w of each reward name in ``-sgn(Cd) Cd^2 - w Cl^2``, and its power
#: weight (1: eta), as ``EnvParams`` fields.
REWARD_PARAMS = {
    "drag": {"cl_weight": 0.0, "power_weight": 0.0},
    "drag-lift": {"cl_weight": paper.CL_WEIGHT, "power_weight": 0.0},
    "power": {"cl_weight": 0.0, "power_weight": 1.0},
}
#: The three-cylinder flow presets (``jaxflow.config.PRESETS`` less the single
#: cylinder): the paper's g/D = 0.025 and the published code's g/D = 0.2.
PRESETS = ("paper", "published_code")


def reward(cd, cl, eps, params: EnvParams):
    """The paper's rewards (Fan et al. 2020, eqs. for cases I-III and eta), blended by
    ``params.power_weight``."""
    drag = -jnp.sign(cd) * cd**2 - params.cl_weight * cl**2
    friction = params.c_f * jnp.pi * params.d_ratio * jnp.sum(jnp.abs(eps) ** 3)
    eta = (params.cd0 - cd) - friction
    return (1.0 - params.power_weight) * drag + params.power_weight * eta


def sanitise_action(action, dim: int, dtype):
    """Replace non-finite entries by 0 and clip to [-1, 1]; count what was changed."""
    a = jnp.asarray(action, dtype).reshape((dim,))
    finite = jnp.isfinite(a)
    bad = ~finite | (jnp.abs(a) > 1)
    a = jnp.clip(jnp.where(finite, a, 0.0), -1.0, 1.0)
    return a, jnp.sum(bad).astype(jnp.int32)


def prepare_wake(task: CylinderTask, *, progress: bool = True, directory=None):
    """The developed wake at ``t_start`` and the coefficients of its last interval.

    Both come from the on-disk cache (``jaxflow.wake``), computed on first use; the
    first observation is the mean of the last ``steps_per_action`` steps before
    ``t_start``.
    """
    if task.steps_per_action > HISTORY:
        raise ValueError(
            f"steps_per_action must be <= {HISTORY} to use the cached wake"
        )
    state, history = developed_wake(
        task.flow,
        task.t_start,
        progress=progress,
        directory=directory,
        with_history=True,
        desc=f"{task.flow.name} Re={task.flow.re:g}: developed wake (computed once, "
        "cached)",
    )
    f = history.total if task.force == "total" else history.pressure
    coeffs = 2.0 * np.asarray(f[-task.steps_per_action :, 0]).mean(axis=0)
    return state, coeffs


def make_cylinder_env(
    task: CylinderTask | None = None, *, progress: bool = True, directory=None
) -> CylinderEnv:
    """The task's environment, with its developed wake computed or loaded from cache."""
    task = CylinderTask() if task is None else task
    wake, coeffs = prepare_wake(task, progress=progress, directory=directory)
    return CylinderEnv(task, wake, coeffs)


def uncontrolled_mean_cd(env: CylinderEnv, duration: float = 10.0) -> float:
    """Mean drag of the main cylinder with the control cylinders at rest, over
    ``duration`` D/U from the developed wake: Cd0 of Fan et al.'s eta.

    Uses the task's force (total or pressure-only) and time step; one compiled scan.
    """
    if not (math.isfinite(duration) and duration > 0):
        raise ValueError(f"duration must be positive and finite, got {duration!r}")
    task = env.task
    n = max(1, round(duration / task.flow.dt))
    step = make_step(task.flow)
    rotation = jnp.zeros(len(task.flow.bodies), env.wake.u.dtype)

    @jax.jit
    def run(flow):
        def body(flow, _):
            flow, forces = step(flow, rotation)
            f = forces.total if task.force == "total" else forces.pressure
            return flow, f[0, 0]

        return jax.lax.scan(body, flow, None, length=n)[1]

    fx = np.asarray(run(env.wake))
    if not np.isfinite(fx).all():
        raise SolverBlowUp("the uncontrolled flow blew up while measuring Cd0")
    return float(2.0 * fx.mean())


def check_info(info) -> None:
    """Host-side: raise if any environment in ``info`` blew up (an error, not a NaN)."""
    blew = np.asarray(info["blew_up"])
    if blew.any():
        t = np.asarray(info["t"])
        raise SolverBlowUp(
            f"the flow solution blew up in {int(blew.sum())} environment step(s); "
            f"first at t = {float(t[blew].min()):.4f} D/U"
        )
