"""TD3 flow control on the simulated cylinders: settings, run folders and figures.

The library behind ``python -m experiments.drag_reduction``,
``python -m experiments.power_gain`` and ``python -m experiments.kalman_ablation``
(Fan et al., arXiv 2003.03419, Sec. 3): it turns a frozen :class:`Settings` into the
environment, the TD3 agent and the trainer of ``agents.trainer``, runs the trainer's
host loop, and writes the run folder (``experiments.runs``, the one run protocol):

* ``config.json``: the manifest (command, every option and setting, the numerics'
  scheme, packages, devices, the flow and task, and the state: running, finished or
  failed, with the episodes done and the files a resume needs);
* ``metrics.csv``: per seed and episode the mean and std of Cd, Cl, eps1, eps2 over the
  episode and over the late window ``t >= t_start + t_settle``, the return, the critic
  loss, the wall time, and with ``eval_every`` the deterministic evaluation's return
  and late-window Cd, Cl, eps1, eps2 (``eval_*``); rewritten whole from the
  checkpointed history after every episode;
* ``traces/episode_NNN.npz``: time traces of Cd, Cl, eps and the reward (compressed);
* ``checkpoint.msgpack``: the whole training state after every episode (atomic);
* ``summary.json`` and the figures (learning curve, time traces, vorticity).

``run(settings, run_dir) -> results`` is what a notebook calls (a new folder, or
``resume=True`` to continue one); the CLIs are thin layers on it.
"""

from __future__ import annotations

import csv
import dataclasses
import io
import json
import math
import os
import pathlib
import time

import numpy as np

from experiments import cli, runs
from experiments.cli import MIN_CELLS_PER_D
from experiments.settings import SettingsBase, SettingsError, require
from jaxflow import validate
from jaxflow.envs.cylinders import CASES, FILTERS, PRESETS, REWARD_PARAMS, REWARDS

__all__ = [
    "CASES",
    "FILTERS",
    "PRESETS",
    "REWARDS",
    "Experiment",
    "Settings",
    "SettingsError",
    "find_reference",
    "read_metrics",
    "run",
    "summarise",
    "sweep_reference",
]

#: The commands whose run folders this library writes.
DRAG_COMMAND = "experiments.drag_reduction"
POWER_COMMAND = "experiments.power_gain"
#: Snapshots of the flow at the end of these episodes (Fan et al., Fig. 5b).
SNAPSHOT_EPISODES = (1, 3, 10, 40)
#: Seconds of solver work per compiled acting call, so progress shows at least
#: every 15 s on a 2-core machine.
CHUNK_BUDGET_S = 5.0
#: Measured cost of one solver step on the paper grid, per flow in a vmapped batch
#: (BENCHMARKS.md, 2-core CPU): the basis of the automatic chunk length.
STEP_COST_S = {1: 1.2e-3, 2: 1.9e-3}
PAPER_CELLS = 384 * 192
#: The control interval, D/U (Fan et al., Table 1: 16 steps of 0.0075 at 24 cells/D).
ACTION_DT = cli.ACTION_INTERVAL


def _number(name, value, **bounds) -> float:
    return validate.number(name, value, error=SettingsError, **bounds)


@dataclasses.dataclass(frozen=True)
class Settings(SettingsBase):
    """Every setting of a flow-control training run (frozen; stored in the manifest).

    Defaults: the paper's simulation task (Table 1, preset ``paper``, eps_max 5, TD3
    with 2 x 256, lr 1e-4, batch 512, gamma 0.99, 1000 critic updates per episode,
    N(0, 0.1^2) exploration), case III's reward -sgn(Cd) Cd^2 without the filter, as
    the published simulation ran; 10 episodes, 1 seed. ``case`` (I, II, III) sets
    ``reward`` and ``filter`` as the paper's cases do.

    The flow: ``preset`` at ``cells_per_d`` with ``re``, ``domain`` (length, height in
    D), ``immersion`` (None: the preset's) and ``dt`` (None:
    :func:`experiments.cli.default_dt`; a given one must divide the 0.12 D/U control
    interval into whole steps). The late window, over which every per-episode number
    is averaged, is ``t >= t_start + t_settle`` up to ``t_end``.

    Checked on construction, before anything is computed: the types (the base), the
    ranges, the flow (its own checks), ``t_start`` on the wake's time grid (at least
    one step), a late window holding at least one action, a batch the run can fill
    (``batch_size`` <= ``episodes`` x actions per episode).
    """

    preset: str = "paper"
    cells_per_d: int = 24
    re: float | None = None
    domain: tuple[float, ...] | None = None  # (length, height) in D
    immersion: str | None = None
    dt: float | None = None  # None: default_dt at this resolution
    projections: int = 2
    t_start: float = 80.0
    t_end: float = 130.0
    t_settle: float = 5.0  # the late window: t >= t_start + t_settle
    reward: str = "drag"
    filter: str = "none"
    case: str | None = None
    sensor_noise: float = 0.0
    eps_max: float = 5.0
    one_action: bool = False  # power task: eps1 = -eps2
    cd0: float | None = None  # power reward's Cd0; None: measured
    c_f: float | None = None  # None: 0.027 / Re_d^(1/7) at the flow's Re
    episodes: int = 10
    seeds: int = 1
    seed: int = 0
    eval_every: int | None = None
    chunk: int | None = None  # actions per compiled call; None: automatic
    learning_rate: float = 1e-4
    batch_size: int = 512
    hidden: tuple[int, ...] = (256, 256)
    updates: int = 1000
    explore_std: float = 0.1
    gamma: float = 0.99
    tau: float = 0.005
    target_noise: float = 0.2
    noise_clip: float = 0.5
    capacity: int | None = None  # None: every transition of the run (<= 1e6)

    def check(self) -> None:
        from jaxflow.bodies import IMMERSIONS
        from jaxflow.wake import HISTORY

        if self.case is not None:
            validate.choice("case", self.case, tuple(CASES), error=SettingsError)
            for k, v in CASES[self.case].items():
                self._set(k, v)
        validate.choice("preset", self.preset, PRESETS, error=SettingsError)
        validate.choice("reward", self.reward, REWARDS, error=SettingsError)
        validate.choice("filter", self.filter, FILTERS, error=SettingsError)
        validate.integer(
            "cells_per_d",
            self.cells_per_d,
            minimum=MIN_CELLS_PER_D,
            error=SettingsError,
        )
        if self.re is not None:
            _number("re", self.re, low=0, low_open=True)
        if self.domain is not None:
            if len(self.domain) != 2:
                raise SettingsError(
                    f"domain must be (length, height), got {list(self.domain)}"
                )
            for v in self.domain:
                _number("domain", v, low=0, low_open=True)
        if self.immersion is not None:
            validate.choice(
                "immersion", self.immersion, IMMERSIONS, error=SettingsError
            )
        if self.dt is not None:
            _number("dt", self.dt, low=0, low_open=True)
        validate.choice("projections", self.projections, (1, 2), error=SettingsError)
        _number("t_start", self.t_start, low=0, low_open=True)
        if not self.t_end > self.t_start:
            raise SettingsError(
                f"t_end must be after t_start = {self.t_start:g}, got {self.t_end:g}"
            )
        _number("t_settle", self.t_settle, low=0)
        _number("sensor_noise", self.sensor_noise, low=0)
        if not 0 < self.eps_max <= 5.0:
            raise SettingsError(
                f"eps_max must be in (0, 5] (the flows' largest rotation rate, against "
                f"which the time step is checked), got {self.eps_max:g}"
            )
        if self.c_f is not None:
            _number("c_f", self.c_f, low=0)
        for name in ("episodes", "seeds", "updates", "batch_size"):
            validate.integer(name, getattr(self, name), minimum=1, error=SettingsError)
        validate.integer("seed", self.seed, minimum=0, error=SettingsError)
        for name in ("eval_every", "chunk", "capacity"):
            if getattr(self, name) is not None:
                validate.integer(
                    name, getattr(self, name), minimum=1, error=SettingsError
                )
        if not self.hidden or any(w < 1 for w in self.hidden):
            raise SettingsError(
                f"hidden must be a non-empty sequence of positive integers, got "
                f"{list(self.hidden)}"
            )
        _number("learning_rate", self.learning_rate, low=0, low_open=True)
        _number("gamma", self.gamma, low=0, high=1)
        _number("tau", self.tau, low=0, low_open=True, high=1)
        for name in ("explore_std", "target_noise", "noise_clip"):
            _number(name, getattr(self, name), low=0)
        if self.reward == "power" and not self.one_action:
            # eta's spin power assumes eps1 = -eps2 (Fan et al., Sec. 3.2)
            raise SettingsError("reward 'power' needs one_action=True (eps1 = -eps2)")
        # -- what the flow makes of them ------------------------------------------
        flow = self.flow_config()
        steps = cli.steps_per_interval(flow.dt, ACTION_DT)
        if steps > HISTORY:
            raise SettingsError(
                f"dt = {flow.dt:g} makes a control interval {steps} steps; the "
                f"cached wake keeps the forces of {HISTORY} (dt >= "
                f"{ACTION_DT / HISTORY:g})"
            )
        if round(self.t_start / flow.dt) < 1:
            raise SettingsError(
                f"t_start = {self.t_start:g} is below one time step (dt = "
                f"{flow.dt:g}): the developed wake exists at whole steps n dt, n >= 1"
            )
        task = self.task()
        n = task.n_actions
        times = self.t_start + task.action_dt * np.arange(1, n + 1)
        late = self.t_start + self.t_settle
        if not (times >= late - 1e-9).any():
            raise SettingsError(
                f"no late window: the episode ends at t_end = {self.t_end:g} D/U, "
                f"before t_start + t_settle = {late:g} where the late-window averages "
                f"begin; give a later t_end (--t-end > {late:g}) or a shorter "
                f"t_settle (--t-settle < {self.t_end - self.t_start:g})"
            )
        if self.batch_size > self.episodes * n:
            raise SettingsError(
                f"batch_size {self.batch_size} is more than the run will ever store: "
                f"{self.episodes} episode(s) x {n} actions = {self.episodes * n} "
                "transitions, so the critic would never update; give a batch <= "
                f"{self.episodes * n} (--batch) or more episodes"
            )

    # -- what the settings build --------------------------------------------------
    @property
    def command(self) -> str:
        """The command whose run folders hold runs of these settings."""
        return POWER_COMMAND if self.reward == "power" else DRAG_COMMAND

    @property
    def t_late(self) -> float:
        """Where the late window begins, D/U."""
        return self.t_start + self.t_settle

    def flow_changes(self) -> dict:
        """The ``FlowConfig`` changes of the flow options (the preset's others)."""
        changes = {"cells_per_d": self.cells_per_d, "projections": self.projections}
        if self.re is not None:
            changes["re"] = self.re
        if self.domain is not None:
            changes["length"], changes["height"] = self.domain
        if self.immersion is not None:
            changes["immersion"] = self.immersion
        return changes

    @property
    def time_step(self) -> float:
        """``dt``, or :func:`experiments.cli.default_dt` at this resolution and these
        flow options."""
        if self.dt is not None:
            return self.dt
        from jaxflow.config import PRESETS as FLOWS

        return cli.default_dt(
            FLOWS[self.preset], self.flow_changes(), interval=ACTION_DT
        )

    def flow_config(self):
        from jaxflow.config import PRESETS as FLOWS

        try:
            return FLOWS[self.preset](**self.flow_changes(), dt=self.time_step)
        except ValueError as err:
            raise SettingsError(str(err).strip().splitlines()[0]) from None

    def task(self):
        from jaxflow.envs.cylinders import CylinderTask

        flow = self.flow_config()
        try:
            return CylinderTask(
                flow=flow,
                steps_per_action=int(round(ACTION_DT / flow.dt)),
                t_start=self.t_start,
                t_end=self.t_end,
                one_action=self.one_action,
            )
        except ValueError as err:
            raise SettingsError(str(err).strip().splitlines()[0]) from None

    def buffer_capacity(self, n_actions: int) -> int:
        """Transitions the replay buffer holds: every one of the run (<= 1e6), or
        ``capacity``; at least a batch."""
        capacity = self.capacity or min(10**6, self.episodes * n_actions)
        return max(capacity, self.batch_size)

    def memory(self) -> tuple[float, str]:
        """Bytes the run will hold (an estimate) and what needs them: per seed the
        replay buffer (obs, action, reward, next obs, two flags, float32), the flow
        state (about 8 arrays of the grid) and the trainer's episode logs."""
        task = self.task()
        flow, n, a = task.flow, task.n_actions, task.action_dim
        nx, ny = flow.grid.nx, flow.grid.ny
        item = 8 if flow.dtype == "float64" else 4
        capacity = self.buffer_capacity(n)
        buffer = capacity * (2 + a + 1 + 2 + 2) * 4
        state = nx * ny * 8 * item
        logs = 2 * n * (4 + 2 * a + 2) * 4  # device chunks and the host copy
        per_seed = buffer + state + logs
        what = (
            f"{self.seeds} seeds x (replay buffer of {capacity} transitions "
            f"{buffer / 2**20:.2f} MiB + flow state {nx} x {ny} x 8 arrays "
            f"{state / 2**20:.2f} MiB + logs {logs / 2**20:.2f} MiB)"
        )
        return float(self.seeds * per_seed), what

    def check_memory(self) -> None:
        """Refuse (``runs.RunError``, with the numbers) a run that needs more memory
        than the machine has, before anything is allocated."""
        runs.check_memory(*self.memory())

    def auto_chunk(self, n_actions: int, steps_per_action: int) -> int:
        """Actions per compiled call: about ``CHUNK_BUDGET_S`` of solver work for all
        seeds, spread evenly over the episode."""
        if self.chunk is not None:
            return min(self.chunk, n_actions)
        flow = self.flow_config()
        cells = flow.grid.nx * flow.grid.ny
        per_action = (
            STEP_COST_S[self.projections]
            * steps_per_action
            * self.seeds
            * cells
            / PAPER_CELLS
        )
        per_chunk = max(1, int(CHUNK_BUDGET_S / per_action))
        n_chunks = math.ceil(n_actions / per_chunk)
        return math.ceil(n_actions / n_chunks)


#: The command-line option (``argparse`` dest) of each setting, for a run folder made
#: through :func:`run` with a path, so that the command's ``--resume DIR`` takes it.
OPTION_OF = {
    "preset": "preset",
    "cells_per_d": "cells_per_d",
    "re": "re",
    "domain": "domain",
    "immersion": "immersion",
    "dt": "dt",
    "projections": "projections",
    "t_start": "t_start",
    "t_end": "t_end",
    "t_settle": "t_settle",
    "sensor_noise": "sensor_noise",
    "eps_max": "eps_max",
    "episodes": "episodes",
    "seeds": "seeds",
    "seed": "seed",
    "eval_every": "eval_every",
    "chunk": "chunk",
    "updates": "updates",
    "learning_rate": "lr",
    "batch_size": "batch",
    "hidden": "hidden",
    "explore_std": "explore_std",
}


def options_of(settings: Settings, reference=None) -> dict:
    """The command-line options that rebuild ``settings`` (the manifest's
    ``options`` of a run made by :func:`run` from a path)."""
    out = {dest: getattr(settings, name) for name, dest in OPTION_OF.items()}
    out["hidden"] = list(settings.hidden)
    out["reference"] = (
        str(reference) if isinstance(reference, str | os.PathLike) else None
    )
    if settings.reward == "power":
        out.update(cd0=settings.cd0, c_f=settings.c_f, filter=settings.filter)
    else:
        custom = settings.case is None
        out.update(
            case=settings.case,
            reward=settings.reward if custom else None,
            filter=settings.filter if custom else None,
        )
    return out


def manifest_extra(settings: Settings) -> dict:
    """What a manifest records of the flow and the task beside the settings."""
    task = settings.task()
    return {
        "flow": task.flow.to_dict(),
        "task": {
            "n_actions": task.n_actions,
            "steps_per_action": task.steps_per_action,
            "action_dt": task.action_dt,
            "t_late": settings.t_late,
        },
    }


# -- building the experiment -----------------------------------------------------------


def td3_params(s) -> TD3Params:  # noqa: F821 - imported lazily
    """The traced TD3 hyperparameters of any settings with the TD3 fields (the
    simulated flow's :class:`Settings`, the tank's ``TankSettings``)."""
    import jax.numpy as jnp

    from agents.td3 import TD3Params

    return TD3Params(
        **{
            k: jnp.float32(getattr(s, k))
            for k in (
                "learning_rate",
                "gamma",
                "tau",
                "target_noise",
                "noise_clip",
                "explore_std",
            )
        }
    )


def env_params(settings: Settings, base, cd0: float | None):
    """The task's ``EnvParams`` for ``settings`` from the environment's defaults
    ``base``: the reward's weights (``REWARD_PARAMS``), eps_max, Cd0, C_f, noise."""
    return base._replace(
        eps_max=settings.eps_max,
        **REWARD_PARAMS[settings.reward],
        cd0=0.0 if cd0 is None else cd0,
        c_f=base.c_f if settings.c_f is None else settings.c_f,
        obs_noise=settings.sensor_noise,
    )


class Experiment:
    """The environment, agent and trainer that :class:`Settings` describe."""

    def __init__(self, settings: Settings, *, progress: bool = True, cache=None):

        from agents.td3 import TD3Config
        from agents.trainer import TrainConfig, make_trainer
        from jaxflow.envs.cylinders import make_cylinder_env, uncontrolled_mean_cd
        from jaxflow.envs.wrappers import FilteredParams, KalmanFilterObservation
        from jaxflow.filters import KalmanParams

        s = self.settings = require(settings, Settings, "Experiment(): settings")
        self.task = s.task()
        base = make_cylinder_env(self.task, progress=progress, directory=cache)
        self.base_env = base
        self.cd0 = None
        if s.reward == "power":
            self.cd0 = s.cd0 if s.cd0 is not None else uncontrolled_mean_cd(base)
        flow_params = env_params(s, base.default_params, self.cd0)
        if s.filter == "kalman":
            env = KalmanFilterObservation(base)
            self.env_params = FilteredParams(env=flow_params, kf=KalmanParams())
        else:
            env = base
            self.env_params = flow_params
        self.flow_params = flow_params
        self.env = env
        n = self.task.n_actions
        self.td3_config = TD3Config(
            obs_dim=2,
            action_dim=self.task.action_dim,
            hidden=s.hidden,
            batch_size=s.batch_size,
            capacity=s.buffer_capacity(n),
        )
        self.hp = td3_params(s)
        self.train_config = TrainConfig(
            horizon=n,
            n_seeds=s.seeds,
            chunk=s.auto_chunk(n, self.task.steps_per_action),
            n_updates=s.updates,
            log_keys=("cd", "cl", "eps"),
        )
        self.trainer = make_trainer(
            env, self.env_params, self.td3_config, self.train_config
        )
        self.times = action_times(self.task)

    def keys(self):
        import jax

        from agents.td3 import seed_keys

        base = jax.random.PRNGKey(self.settings.seed)
        return seed_keys(jax.random.fold_in(base, 0), self.settings.seeds), (
            jax.random.fold_in(base, 1)
        )

    def initial_state(self) -> dict:
        train_keys, _ = self.keys()
        return {
            "carry": self.trainer.init(train_keys),
            "episode": 0,
            "history": history_template(self.settings.episodes, self.settings.seeds),
        }

    def flow_state(self, carry, seed: int = 0):
        """Seed ``seed``'s flow state at the end of the last episode."""
        import jax

        from agents.trainer import host

        env_state = carry.env_state
        env_state = getattr(env_state, "env", env_state)  # under the Kalman wrapper
        return jax.tree.map(lambda x: host(x)[seed], env_state.flow)


def action_times(task) -> np.ndarray:
    """Time of each action's end, for traces and the late window."""
    return task.t_start + task.action_dt * np.arange(1, task.n_actions + 1)


# -- records -------------------------------------------------------------------------

STATS = ("cd", "cl", "eps1", "eps2")
#: The deterministic evaluation's columns (``eval_every``), late window as training's.
EVAL_METRICS = [
    *(f"eval_{q}_late_{m}" for q in STATS for m in ("mean", "std")),
    "eval_reward_late_mean",
]
METRICS = [
    *(f"{q}_{w}_{m}" for w in ("all", "late") for q in STATS for m in ("mean", "std")),
    "return",
    "reward_late_mean",
    "critic_loss",
    "eval_return",
    *EVAL_METRICS,
    "wall_s",
]


def history_template(episodes: int, seeds: int) -> dict:
    nan = np.full((episodes, seeds), np.nan, np.float32)
    return {k: nan.copy() for k in METRICS}


def late_mask(times: np.ndarray, t_late: float) -> np.ndarray:
    """The actions of the late window ``t >= t_late``; an episode that ends before
    it (the tank's short tows; :class:`Settings` refuses one) takes its last quarter,
    at least one action."""
    late = times >= t_late - 1e-9
    if not late.any():
        late = np.arange(times.size) >= min(times.size - 1, int(0.75 * times.size))
    return late


def episode_stats(logs: dict, times: np.ndarray, t_late: float) -> dict:
    """Per seed: mean and std over the episode and over ``t >= t_late``."""
    series = {
        "cd": np.asarray(logs["cd"]),
        "cl": np.asarray(logs["cl"]),
        "eps1": np.asarray(logs["eps"])[..., 0],
        "eps2": np.asarray(logs["eps"])[..., 1],
    }
    late = late_mask(np.asarray(times), t_late)
    out = {}
    for q, x in series.items():
        for w, sel in (("all", slice(None)), ("late", late)):
            out[f"{q}_{w}_mean"] = x[:, sel].mean(axis=1)
            out[f"{q}_{w}_std"] = x[:, sel].std(axis=1)
    reward = np.asarray(logs["reward"])
    out["return"] = reward.sum(axis=1)
    out["reward_late_mean"] = reward[:, late].mean(axis=1)
    return out


def evaluation_stats(evaluation: dict, times: np.ndarray, t_late: float) -> dict:
    """The deterministic evaluation's late-window numbers per seed (``eval_*``
    columns), averaged over its episodes; its return as the trainer gives it."""
    import jax

    logs = evaluation["logs"]  # (seeds, eval_episodes, horizon, ...)
    n_eval = np.asarray(logs["cd"]).shape[1]
    per = [
        episode_stats(
            jax.tree.map(lambda x, i=i: np.asarray(x)[:, i], logs), times, t_late
        )
        for i in range(n_eval)
    ]
    out = {"eval_return": np.asarray(evaluation["return"])}
    for q in STATS:
        for m in ("mean", "std"):
            key = f"{q}_late_{m}"
            out[f"eval_{key}"] = np.mean([p[key] for p in per], axis=0)
    out["eval_reward_late_mean"] = np.mean([p["reward_late_mean"] for p in per], axis=0)
    return out


def _atomic_text(path: pathlib.Path, text: str) -> None:
    from agents.checkpoint import atomic_write

    atomic_write(pathlib.Path(path), text.encode())


def write_metrics(path: pathlib.Path, history: dict, done: int) -> None:
    """``metrics.csv``: one row per finished episode and seed."""
    buf = io.StringIO()
    w = csv.writer(buf)
    w.writerow(["episode", "seed", *METRICS])
    n_seeds = next(iter(history.values())).shape[1]
    for e in range(done):
        for s in range(n_seeds):
            w.writerow([e + 1, s, *(f"{history[k][e, s]:.7g}" for k in METRICS)])
    _atomic_text(path, buf.getvalue())


def write_rows(path: pathlib.Path, rows: list[dict]) -> None:
    """A CSV of dict rows (the first row's keys as the header), written atomically."""
    buf = io.StringIO()
    w = csv.DictWriter(buf, fieldnames=list(rows[0]))
    w.writeheader()
    w.writerows(rows)
    _atomic_text(path, buf.getvalue())


def read_metrics(path: pathlib.Path) -> list[dict]:
    """The rows of a ``metrics.csv``; the evaluation's late-window columns of a table
    written before they existed come back as NaN."""
    with open(path) as f:
        rows = [
            {
                k: (int(v) if k in ("episode", "seed") else float(v))
                for k, v in r.items()
            }
            for r in csv.DictReader(f)
        ]
    if rows and "eval_return" in rows[0]:
        for r in rows:
            for k in EVAL_METRICS:
                r.setdefault(k, math.nan)
    return rows


def write_trace(directory: pathlib.Path, episode: int, times, logs, evaluation=None):
    directory.mkdir(parents=True, exist_ok=True)
    arrays = {
        "t": times,
        "cd": np.asarray(logs["cd"]),
        "cl": np.asarray(logs["cl"]),
        "eps": np.asarray(logs["eps"]),
        "action": np.asarray(logs["action"]),
        "reward": np.asarray(logs["reward"]),
    }
    if evaluation is not None:
        ev = evaluation["logs"]
        arrays.update(
            eval_cd=np.asarray(ev["cd"])[:, 0],
            eval_cl=np.asarray(ev["cl"])[:, 0],
            eval_eps=np.asarray(ev["eps"])[:, 0],
        )
    path = directory / f"episode_{episode:03d}.npz"
    tmp = path.with_name(f".{path.name}.tmp-{os.getpid()}.npz")
    np.savez_compressed(tmp, **arrays)
    os.replace(tmp, path)


# -- the static reference -------------------------------------------------------------


def find_reference(settings: Settings, path=None) -> dict | None:
    """The static sweep's summary (Cd0, Cd*, eta curve) for the same flow, if any:
    ``path`` (a sweep folder or its summary.json), else ``runs/sweep-<preset>``.
    Without one, :func:`run` measures the two points itself (:func:`static_reference`).
    """
    return sweep_reference(settings.flow_config(), path)


#: The keys of a sweep's summary that a reference needs (``best.cd``: ``summary
#: ["best"]["cd"]``).
REFERENCE_KEYS = ("cd0", "best.cd", "best.eps1", "best.eps2")


def _reference_problem(summary) -> str | None:
    """What a summary lacks as a reference (a missing or non-numeric key), or None."""
    if not isinstance(summary, dict):
        return "is not a JSON object"
    for dotted in REFERENCE_KEYS:
        value = summary
        for part in dotted.split("."):
            value = value.get(part) if isinstance(value, dict) else None
        if value is None:
            return f"lacks {dotted!r} (not a static sweep's summary)"
        if not (validate.is_number(value) and math.isfinite(float(value))):
            return f"has {dotted} = {value!r}, not a finite number"
    return None


def sweep_reference(flow, path=None) -> dict | None:
    """:func:`find_reference` for a ``FlowConfig``: the summary of the sweep in
    ``path`` (or ``runs/sweep-<flow.name>``) if it ran the same flow; a ``path`` given
    that holds no summary or another flow is an error, the default folder is not.
    A summary found that cannot serve (unreadable; lacking ``cd0``, ``best.cd``,
    ``best.eps1`` or ``best.eps2``) is a :class:`SettingsError` naming the file, raised
    before any computing. The summary comes back with its ``folder``."""
    if path is None:
        folder = pathlib.Path("runs") / f"sweep-{flow.name}"
        flag = f"static sweep {folder}"
    else:
        folder = pathlib.Path(path)
        flag = f"--reference {path}"
        if folder.name == "summary.json":
            folder = folder.parent
    summary, config = folder / "summary.json", folder / "config.json"
    if not summary.is_file():
        if path is not None:
            raise SettingsError(f"{flag}: no summary.json there")
        return None
    if config.is_file():
        try:
            stored = json.loads(config.read_text()).get("flow")
        except (OSError, UnicodeDecodeError, ValueError, AttributeError):
            raise SettingsError(f"{flag}: {config} is unreadable") from None
        from experiments.static_sweep import same_flow

        mine = json.loads(json.dumps(flow.to_dict()))
        if stored is not None and not same_flow(stored, mine):
            if path is not None:
                differ = sorted(k for k in mine if stored.get(k, mine[k]) != mine[k])
                raise SettingsError(
                    f"{flag}: the sweep's flow differs from this run's "
                    f"({', '.join(differ)})"
                )
            return None
    try:
        data = json.loads(summary.read_text())
    except (OSError, UnicodeDecodeError, ValueError) as err:
        reason = getattr(err, "msg", None) or type(err).__name__
        raise SettingsError(f"{flag}: {summary} is unreadable ({reason})") from None
    problem = _reference_problem(data)
    if problem is not None:
        raise SettingsError(f"{flag}: {summary} {problem}")
    return {**data, "folder": str(folder), "source": f"sweep {folder}"}


#: Where :func:`static_reference` keeps its two points in a run folder.
REFERENCE_POINTS = "reference_points.json"
STATIC_SOURCE = "two static runs (eps 0 and the corner), this run"


def static_reference(exp: Experiment, run_dir, *, progress: bool = True) -> dict:
    """Cd0 and the corner point without a sweep: two static runs in one vmapped batch
    (:func:`static_points` from the experiment's developed wake)."""
    return static_points(
        exp.settings, run_dir, wake=exp.base_env.wake, progress=progress
    )


def static_points(
    settings: Settings,
    folder,
    *,
    wake=None,
    progress: bool = True,
    cache=None,
    source: str = STATIC_SOURCE,
) -> dict:
    """Cd0 and the corner point without a sweep: two static runs in one vmapped batch.

    The points are the sweep's eps = (0, 0) and its corner (eps1, eps2) = (-eps_max,
    +eps_max), where the drag falls (README: each control cylinder's outer surface
    moving downstream), measured as ``experiments.static_sweep`` measures a point: from
    the developed wake (``wake``, else the cached one), ``t_settle`` then the mean
    over ``t_average`` (the sweep's defaults), with the force the task observes.
    Returns a reference shaped like a sweep's summary (``cd0``, ``best``) with its
    ``source``; cached in ``folder/reference_points.json``, so a resume (and the other
    cases of an ablation) do not measure again.
    """
    import jax

    from experiments import static_sweep

    task = settings.task()
    flow = task.flow
    defaults = static_sweep.build_parser()
    t_settle = float(defaults.get_default("t_settle"))
    t_average = float(defaults.get_default("t_average"))
    eps_max = float(min(settings.eps_max, flow.max_rotation))
    key = {
        "flow": json.loads(json.dumps(flow.to_dict())),
        "t_start": float(task.t_start),
        "t_settle": t_settle,
        "t_average": t_average,
        "eps_max": eps_max,
        "force": task.force,
    }
    path = pathlib.Path(folder) / REFERENCE_POINTS
    if path.is_file():
        try:
            stored = json.loads(path.read_text())
        except (OSError, UnicodeDecodeError, ValueError):
            stored = {}  # a damaged file is measured again
        if isinstance(stored, dict) and stored.get("key") == key:
            return stored["reference"]
    points = np.array([[0.0, 0.0], [-eps_max, eps_max]])
    n_settle = int(round(t_settle / flow.dt))
    n_average = int(round(t_average / flow.dt))
    print(
        f"no static sweep of this flow (runs/sweep-{flow.name}): measuring Cd0 and "
        f"the corner eps = ({-eps_max:g}, {eps_max:g}) as two static runs "
        f"({t_settle:g} + {t_average:g} D/U from the developed wake; kept in "
        f"{path})",
        flush=True,
    )
    if wake is None:
        from jaxflow.wake import developed_wake

        wake = developed_wake(
            flow,
            task.t_start,
            progress=progress,
            directory=cache,
            desc=f"{flow.name} Re={flow.re:g}: {WAKE_DESC}",
        )
    runner = static_sweep.make_batch_runner(
        flow, n_settle, n_average, int(defaults.get_default("chunk"))
    )
    rotations = np.concatenate([np.zeros((2, 1)), points], axis=1)
    from tqdm.auto import tqdm

    with tqdm(
        total=n_settle + n_average,
        unit="step",
        desc="Cd0 and the corner point (2 static runs)",
        disable=not progress,
        leave=False,
    ) as bar:
        stats = runner(wake, rotations, bar.update)
    column = "cd_mean" if task.force == "total" else "cdp_mean"
    rows = [
        {
            "eps1": float(e1),
            "eps2": float(e2),
            **{k: float(v[i]) for k, v in stats.items()},
        }
        for i, (e1, e2) in enumerate(points)
    ]
    corner = rows[1]
    ref = {
        "cd0": rows[0][column],
        "best": {
            "eps1": corner["eps1"],
            "eps2": corner["eps2"],
            "cd": corner[column],
            "cl": corner["cl_mean" if task.force == "total" else "clp_mean"],
            "cd_all": corner.get("cd_all"),
        },
        "points": rows,
        "t_settle": t_settle,
        "t_average": t_average,
        "source": source,
    }
    if jax.process_index() == 0:
        _atomic_text(path, json.dumps({"key": key, "reference": ref}, indent=2))
    return ref


#: The label of the one-time wake's progress bar.
WAKE_DESC = "developed wake (computed once, cached)"


def check_reference(reference) -> None:
    """A reference given as a dict (a sweep's summary or :func:`static_points`'):
    it must hold ``cd0``, ``best.cd``, ``best.eps1``, ``best.eps2``."""
    problem = _reference_problem(reference)
    if problem is not None:
        raise SettingsError(f"run(): reference {problem}")


def resolve_reference(settings: Settings, reference):
    """``reference`` as :func:`run` takes it: False (none), a dict (used as it is),
    or a sweep folder / None (the sweep of the same flow, or None if there is none:
    then the run measures the two points)."""
    if reference is False:
        return None
    if isinstance(reference, dict):
        check_reference(reference)
        return reference
    if reference is not None and not isinstance(reference, str | os.PathLike):
        raise SettingsError(
            "run(): reference must be a sweep folder, a reference dict, None or "
            f"False, got {type(reference).__name__}"
        )
    return find_reference(settings, reference)


# -- the run ---------------------------------------------------------------------------


@dataclasses.dataclass(frozen=True)
class RunRecord:
    """What :func:`summarise` reads of an experiment, as the manifest stores it (so a
    finished run is summarised without building one)."""

    cd0: float | None
    flow_params: object  # jaxflow.envs.cylinders.EnvParams


def _read_checkpoint(path: pathlib.Path) -> dict:
    from flax import serialization

    raw = serialization.msgpack_restore(path.read_bytes())
    if not isinstance(raw, dict) or not {"carry", "episode", "history"} <= set(raw):
        raise ValueError("not a training state (carry, episode, history)")
    return raw


def check_stored(run: runs.Run, settings: Settings) -> dict | None:
    """Before a resume computes anything: the checkpoint and the metrics the manifest
    says are there, readable, and at least as far as the manifest records. Returns
    the raw checkpoint, or None when no episode was done (a run killed before its
    first checkpoint starts from the beginning). Every problem is one
    ``runs.RunError`` line naming the file."""
    from agents import checkpoint

    if run.done == 0 and not run.file(checkpoint.FILENAME).is_file():
        return None
    raw = run.require(checkpoint.FILENAME, reader=_read_checkpoint)
    episode = int(np.asarray(raw["episode"]))
    if episode < run.done:
        raise runs.RunError(
            f"--resume {run.path}: the manifest records {run.done} episodes done but "
            f"{run.file(checkpoint.FILENAME)} holds {episode}; restore it or start a "
            "new run"
        )
    if episode > settings.episodes:
        raise runs.RunError(
            f"--resume {run.path}: {run.file(checkpoint.FILENAME)} holds {episode} "
            f"episodes, more than the run's {settings.episodes}"
        )
    if run.done > 0:
        run.require("metrics.csv", reader=read_metrics)
    return raw


def _run_path(run_dir) -> pathlib.Path:
    if isinstance(run_dir, bool) or not isinstance(run_dir, str | os.PathLike):
        raise SettingsError(
            "run(): run_dir must be a folder path (str or pathlib.Path) or an "
            f"experiments.runs.Run, got {type(run_dir).__name__}"
        )
    if str(run_dir).strip() == "":
        raise SettingsError(
            "run(): run_dir is an empty path; name a folder for the run"
        )
    return pathlib.Path(run_dir)


def _match(run: runs.Run, settings: Settings) -> None:
    """A resume through :func:`run` must be given the stored settings."""
    stored, now = run.settings, runs._json_value(settings.to_dict())
    for k in sorted(set(stored) | set(now)):
        if stored.get(k) != now.get(k):
            raise SettingsError(
                f"run(): setting {k!r} is {json.dumps(stored.get(k))} in the run "
                f"folder {run.path} but {json.dumps(now.get(k))} here"
            )


def run(
    settings: Settings,
    run_dir,
    *,
    resume: bool = False,
    progress: bool = True,
    reference=None,
    stop_after: int | None = None,
    cache=None,
    command: str | None = None,
) -> dict:
    """Train as ``settings`` say, writing the run folder; return the results dict.

    ``run_dir`` is a folder path or a ``runs.Run`` (what a command's
    ``cli.prepare(...).start()`` gives). A path: a new run (the folder must be absent
    or empty), or with ``resume`` the run in it continued bit for bit as if it had
    never stopped (its settings must be ``settings``; a finished run has its summary
    and figures rewritten, nothing computed). ``command``: the command the folder
    belongs to (default ``experiments.drag_reduction``, or ``experiments.power_gain``
    for the power reward). ``stop_after`` ends after that many episodes (for tests of
    resume). The manifest records every episode done, the run's failure (its error
    line) or its end.

    The static reference (Cd0, Cd*: the figures' dashed lines, the summary's 95 %
    episode) is the sweep of the same flow (``reference``, a sweep folder, else
    ``runs/sweep-<preset>``; on ``resume`` the one stored in the run folder's
    options), or a reference dict given as it is; without one, two static runs
    measure it (:func:`static_reference`); ``reference=False``: none,
    nothing measured (for timings). ``summary.json`` says which in
    ``reference.source`` and lists the layout's notes (``warnings``: the
    BandOverlapWarning's) and every figure (``figures``).
    """
    from jaxflow.wake import check_cache_dir

    settings = require(settings, Settings, "run(): settings")
    if stop_after is not None:
        validate.integer("stop_after", stop_after, minimum=1, error=SettingsError)
    validate.boolean("resume", resume, error=SettingsError)
    command = command or settings.command
    raw = None
    if isinstance(run_dir, runs.Run):
        the_run = run_dir
        with the_run:
            settings.check_memory()
            check_cache_dir(cache)
            ref = resolve_reference(settings, reference)
    else:
        path = _run_path(run_dir)
        # everything checkable before the folder is touched
        settings.check_memory()
        check_cache_dir(cache)
        if resume:
            the_run = runs.open_resume(path, command)
            _match(the_run, settings)
            if reference is None:  # the run's own, as stored
                reference = the_run.options.get("reference")
            ref = resolve_reference(settings, reference)
            raw = check_stored(the_run, settings)
            runs.mark_resumed(the_run)
        else:
            ref = resolve_reference(settings, reference)
            the_run = runs.create(
                path,
                command,
                settings=settings.to_dict(),
                options=options_of(settings, reference),
                total=settings.episodes,
                unit="episodes",
                extra=manifest_extra(settings),
            )
    with the_run:
        if the_run.resumed and raw is None:
            raw = check_stored(the_run, settings)
        if raw is not None and int(np.asarray(raw["episode"])) >= settings.episodes:
            return _report(settings, the_run, raw, ref, reference, progress, cache)
        return _train(
            settings, the_run, raw, ref, reference, progress, stop_after, cache
        )


def _notes(flow) -> list[str]:
    from jaxflow.bodies import band_overlap_note

    return [n for n in [band_overlap_note(flow.bodies, flow.width, flow.h)] if n]


def _train(settings, run, raw, ref, reference, progress, stop_after, cache) -> dict:
    import jax

    from agents import checkpoint
    from agents.trainer import host, train_loop

    first = jax.process_index() == 0
    exp = Experiment(settings, progress=progress, cache=cache)
    state = exp.initial_state()
    if raw is not None:
        state = _restore(run, raw, state)
    if first:
        run.update(
            env_params={k: float(v) for k, v in exp.flow_params._asdict().items()},
            cd0=exp.cd0,
            chunk=exp.train_config.steps_per_call,
            capacity=exp.td3_config.capacity,
        )
    if ref is None and reference is not False:
        ref = static_reference(exp, run.path, progress=progress)
    notes = _notes(exp.task.flow)
    _, eval_key = exp.keys()
    t_late = settings.t_late
    bar = _ProgressBar(settings, exp, state["episode"], enabled=progress)
    t_run = time.perf_counter()
    meta = {"settings": settings.to_dict()}

    def on_episode(state, result):
        e = result.episode - 1
        h = state["history"]
        for k, v in episode_stats(result.logs, exp.times, t_late).items():
            h[k][e] = v
        h["critic_loss"][e] = result.critic_loss
        h["wall_s"][e] = result.wall_s
        if result.evaluation is not None:
            for k, v in evaluation_stats(result.evaluation, exp.times, t_late).items():
                h[k][e] = v
        snapshot = None  # gathered on every process (a collective when multi-host)
        if result.episode in SNAPSHOT_EPISODES:
            snapshot = exp.flow_state(state["carry"])
        saved = state if jax.process_count() == 1 else jax.tree.map(host, state)
        if first:  # multi-host: the first process writes
            write_trace(
                run.path / "traces",
                result.episode,
                exp.times,
                result.logs,
                result.evaluation,
            )
            write_metrics(run.path / "metrics.csv", h, result.episode)
            if snapshot is not None:
                from experiments.plots import plot_vorticity

                plot_vorticity(
                    snapshot,
                    exp.task.flow,
                    run.path / f"vorticity_episode_{result.episode:03d}.png",
                )
            checkpoint.save(
                run.path, saved, metadata=dict(meta, episode=result.episode)
            )
            # the manifest last: what it records done is on disk
            run.progress(result.episode, files=[checkpoint.FILENAME, "metrics.csv"])
        bar.episode(h, e)

    state = train_loop(
        exp.trainer,
        exp.hp,
        state,
        n_episodes=settings.episodes,
        eval_every=settings.eval_every,
        eval_key=eval_key,
        on_episode=on_episode,
        on_chunk=bar.chunk,
        on_phase=bar.phase,
        stop_after=stop_after,
    )
    bar.close()
    wall = time.perf_counter() - t_run
    results = _results(settings, run, state, ref, wall, exp, exp.times, notes)
    if state["episode"] >= settings.episodes and first:
        run.finish()
    return results


def _stored_history(raw: dict, settings: Settings) -> dict:
    """The checkpoint's history as numpy arrays; columns added since it was written
    are NaN."""
    history = history_template(settings.episodes, settings.seeds)
    for k, v in (raw.get("history") or {}).items():
        if k in history:
            history[k] = np.array(v, np.float32)
    return history


def _report(settings, run, raw, ref, reference, progress, cache) -> dict:
    """A finished run resumed: its summary and figures rewritten from the stored
    results (the checkpoint's history, the manifest's Cd0 and parameters)."""
    from jaxflow.envs.cylinders import EnvParams

    done = int(np.asarray(raw["episode"]))
    print(
        f"{run.path}: the run is finished ({done} of {settings.episodes} episodes); "
        "rewriting its summary and figures from the stored results, computing "
        "nothing new",
        flush=True,
    )
    if "env_params" not in run.manifest:
        raise runs.RunError(
            f"--resume {run.path}: the manifest records no env_params; start a new run"
        )
    record = RunRecord(
        cd0=run.manifest.get("cd0"),
        flow_params=EnvParams(**run.manifest["env_params"]),
    )
    if ref is None and reference is not False:
        # the run's own two points (kept in the folder; measured only if deleted)
        ref = static_points(settings, run.path, progress=progress, cache=cache)
    task = settings.task()
    state = {"episode": done, "history": _stored_history(raw, settings)}
    results = _results(
        settings, run, state, ref, 0.0, record, action_times(task), _notes(task.flow)
    )
    run.finish()
    return results


def _results(settings, run, state, ref, wall, record, times, notes) -> dict:
    """The summary (written to summary.json) and the figures of the run folder."""
    import jax

    results = summarise(settings, record, state, ref, wall)
    results["warnings"] = notes
    results["run_dir"] = str(run.path)
    results["summary_json"] = str(run.path / "summary.json")
    if jax.process_index() != 0:
        return results
    _atomic_text(run.path / "summary.json", json.dumps(results, indent=2))
    from experiments import flow_control_plots as figs

    results["figures"] = [
        str(p) for p in figs.all_figures(run.path, settings, times, ref, record.cd0)
    ]
    _atomic_text(run.path / "summary.json", json.dumps(results, indent=2))
    return results


def _restore(run: runs.Run, raw: dict, template: dict) -> dict:
    """The checkpointed state; metrics columns added since the run was written (the
    evaluation's late window, say) are filled with NaN for its finished episodes (their
    other records are untouched)."""
    from agents import checkpoint
    from agents.trainer import restore_state

    saved = set(raw.get("history", {}))
    missing = {k: v for k, v in template["history"].items() if k not in saved}
    template = dict(
        template, history={k: v for k, v in template["history"].items() if k in saved}
    )
    try:
        state = restore_state(run.path, template)
    except ValueError as err:
        line = str(err).strip().splitlines()
        raise runs.RunError(
            f"--resume {run.path}: {run.file(checkpoint.FILENAME)} does not fit "
            f"these settings ({line[0][:160] if line else type(err).__name__})"
        ) from None
    state["history"].update(missing)
    return state


def reference_label(ref: dict) -> str:
    """Where a reference's Cd0 and Cd* come from, for a figure's legend."""
    source = str(ref.get("source", ""))
    if source.startswith("sweep") or (not source and "folder" in ref):
        return "static sweep"
    if source.startswith("two static runs"):
        return "static run"
    return source or "reference"


def _listed(x: np.ndarray) -> list:
    """A (episodes, seeds) array as lists, NaN (not evaluated) as None."""
    return [[None if not np.isfinite(v) else float(v) for v in row] for row in x]


def _first_reaching(values: np.ndarray, target: float) -> list:
    """Per seed, the first (1-based) episode whose value is <= target, or None."""
    reached = np.nan_to_num(values, nan=np.inf) <= target
    return [
        int(np.argmax(reached[:, s]) + 1) if reached[:, s].any() else None
        for s in range(values.shape[1])
    ]


def summarise(settings: Settings, exp: Experiment, state: dict, ref, wall) -> dict:
    """Final numbers: per-seed late-window Cd of the last episode, and, where a static
    reference exists, the fraction of the best static drag reduction reached and the
    first episode whose late-window Cd reaches 95 % of it, per seed
    (``reference``: ``cd0``, ``cd_star``, ``source``, ...). With ``eval_every``, the
    deterministic evaluation's late-window Cd, Cl, eps1, eps2 (``eval_*``, per
    episode, None where no evaluation ran) and its first episode at 95 %
    (``reference.first_eval_episode_reaching_95``)."""
    h, done = state["history"], state["episode"]
    late = h["cd_late_mean"][:done]
    out = {
        "settings": settings.to_dict(),
        "episodes_done": int(done),
        "wall_s_this_invocation": wall,
        "wall_s_episodes": float(np.nansum(h["wall_s"][:done].max(axis=1)))
        if done
        else 0.0,
        "t_late": float(
            getattr(settings, "t_start", 0.0) + getattr(settings, "t_settle", 5.0)
        ),
        "cd_late_mean": late.tolist(),
        "cl_late_mean": h["cl_late_mean"][:done].tolist(),
        "eps1_late_mean": h["eps1_late_mean"][:done].tolist(),
        "eps2_late_mean": h["eps2_late_mean"][:done].tolist(),
        "return": h["return"][:done].tolist(),
        "final_cd_late_per_seed": late[-1].tolist() if done else [],
        "cd0": exp.cd0,
    }
    evaluated = getattr(settings, "eval_every", None) is not None and "eval_return" in h
    if evaluated:
        for q in STATS:
            for m in ("mean", "std"):
                key = f"eval_{q}_late_{m}"
                if key in h:
                    out[key] = _listed(h[key][:done])
        out["eval_return"] = _listed(h["eval_return"][:done])
        ev = h.get("eval_cd_late_mean", np.full_like(late, np.nan))[:done]
        rows = [e for e in range(done) if np.isfinite(ev[e]).any()]
        out["final_eval_cd_late_per_seed"] = ev[rows[-1]].tolist() if rows else []
    if settings.reward == "power":
        out["eta_late_mean"] = h["reward_late_mean"][:done].tolist()
        if evaluated and "eval_reward_late_mean" in h:
            out["eval_eta_late_mean"] = _listed(h["eval_reward_late_mean"][:done])
        out["c_f"] = float(exp.flow_params.c_f)
        if ref is not None and ref.get("eta_max"):
            out["static_eta_max"] = ref["eta_max"]
    if ref is not None:
        cd0, best = float(ref["cd0"]), float(ref["best"]["cd"])
        target = cd0 - 0.95 * (cd0 - best)
        first = _first_reaching(late, target)
        span = cd0 - best
        fraction = None
        if done and span != 0:
            fraction = ((cd0 - late[-1]) / span).tolist()
        source = ref.get("source")
        if source is None and "folder" in ref:
            source = f"sweep {ref['folder']}"
        out["reference"] = {
            "source": source,
            "cd0": cd0,
            "cd_star": best,
            "eps_star": [ref["best"].get("eps1"), ref["best"].get("eps2")],
            "target_cd_95": target,
            "first_episode_reaching_95": first,
            "seeds_reaching_95": int(sum(f is not None for f in first)),
            "fraction_of_best_reduction_last": fraction,
        }
        if evaluated and "eval_cd_late_mean" in h:
            ev_first = _first_reaching(h["eval_cd_late_mean"][:done], target)
            out["reference"]["first_eval_episode_reaching_95"] = ev_first
            out["reference"]["seeds_reaching_95_eval"] = int(
                sum(f is not None for f in ev_first)
            )
    return out


def total_actions(settings: Settings, n_actions: int, done: int | None = None) -> int:
    """Actions of one seed's timeline (the seeds act at once) over the training
    episodes and the evaluations after them: the progress bar's total, or, with
    ``done``, the count after ``done`` episodes."""
    episodes = settings.episodes if done is None else done
    evaluations = 0
    if settings.eval_every is not None:
        evaluations = sum(
            1
            for e in range(1, episodes + 1)
            if e % settings.eval_every == 0 or e == settings.episodes
        )
    return (episodes + evaluations) * n_actions


class _ProgressBar:
    """tqdm over actions (one seed's timeline: the seeds act at once), training
    episodes' and evaluations'. The postfix names the phase: ``compiling`` (until the
    first acting chunk returns), ``acting``, ``updates`` (the critic updates after an
    episode; the bar stands still), ``evaluation``; and the latest Cd, Cl (mean over
    seeds)."""

    def __init__(self, settings: Settings, exp: Experiment, start: int, enabled: bool):
        self.enabled = enabled
        self.bar = None
        self.n_actions = exp.task.n_actions
        self.chunk_actions = exp.train_config.steps_per_call
        self.total = total_actions(settings, self.n_actions)
        self.started = set()  # phases whose first chunk has returned
        self.post = {"phase": "compiling"}
        if not enabled:
            return
        from tqdm.auto import tqdm

        self.bar = tqdm(
            total=self.total,
            initial=total_actions(settings, self.n_actions, start) if start else 0,
            unit="action",
            desc=f"episode {start + 1}",
        )
        self.bar.set_postfix(self.post)

    def _show(self, phase):
        self.post["phase"] = phase
        if self.bar is not None:
            self.bar.set_postfix(self.post)

    def phase(self, phase, episode):
        """``train_loop``'s ``on_phase``: acting, updates or evaluation starts."""
        if self.bar is not None:
            self.bar.set_description(f"episode {episode}", refresh=False)
        if phase == "acting" and "train" not in self.started:
            phase = "compiling"
        elif phase == "evaluation" and "eval" not in self.started:
            phase = "evaluation (compiling)"
        elif phase == "updates" and "updates" not in self.started:
            self.started.add("updates")
            phase = "updates (compiling)"
        self._show(phase)

    def chunk(self, phase, j, logs):
        """``train_loop``'s ``on_chunk``: a chunk of ``phase`` ("train", "eval")."""
        first = phase not in self.started
        self.started.add(phase)
        if self.bar is None:
            return
        if logs is not None:
            self.post["Cd"] = f"{float(np.mean(logs['cd'][:, -1])):.3f}"
            self.post["Cl"] = f"{float(np.mean(logs['cl'][:, -1])):.3f}"
        if first:
            self.post["phase"] = "acting" if phase == "train" else "evaluation"
        self.bar.set_postfix(self.post, refresh=False)
        start = j * self.chunk_actions
        self.bar.update(min(self.chunk_actions, self.n_actions - start))

    def episode(self, history, e):
        if self.bar is None:
            return
        cd = np.nanmean(history["cd_late_mean"][e])
        self.bar.write(
            f"episode {e + 1}: late-window Cd {cd:.3f}"
            f", Cl {np.nanmean(history['cl_late_mean'][e]):.3f}, "
            f"eps ({np.nanmean(history['eps1_late_mean'][e]):.2f}, "
            f"{np.nanmean(history['eps2_late_mean'][e]):.2f}), "
            f"{np.nanmax(history['wall_s'][e]):.0f} s"
            + self._evaluation(history, e)
        )

    @staticmethod
    def _evaluation(history, e) -> str:
        ev = history.get("eval_cd_late_mean")
        if ev is None or not np.isfinite(ev[e]).any():
            return ""
        return f"; deterministic policy: Cd {np.nanmean(ev[e]):.3f}"

    def close(self):
        if self.bar is not None:
            self.bar.close()
