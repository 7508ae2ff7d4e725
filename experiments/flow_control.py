"""TD3 flow control on the simulated cylinders: settings, run folders and figures.

The library behind ``python -m experiments.drag_reduction`` and
``python -m experiments.power_gain`` (Fan et al., arXiv 2003.03419, Sec. 3): it turns a
frozen :class:`Settings` into the environment, the TD3 agent and the trainer of
``agents.trainer``, runs the trainer's host loop, and writes the run folder:

* ``config.json``: every setting, the package version and the devices;
* ``metrics.csv``: per seed and episode the mean and std of Cd, Cl, eps1, eps2 over the
  episode and over ``t >= t_start + 5``, the return, the critic loss, the wall time
  (rewritten whole from the checkpointed history after every episode);
* ``traces/episode_NNN.npz``: time traces of Cd, Cl, eps and the reward (compressed);
* ``checkpoint.msgpack``: the whole training state after every episode (atomic);
* ``summary.json`` and the figures (learning curve, time traces, vorticity).

``run(settings) -> results`` is what a notebook calls; the CLIs are thin layers on it.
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
from importlib import metadata as importlib_metadata

import numpy as np

#: The paper's three cases (Fan et al. 2020, Sec. 3.1): reward and Kalman filter.
CASES = {
    "I": {"reward": "drag-lift", "filter": "kalman"},
    "II": {"reward": "drag-lift", "filter": "none"},
    "III": {"reward": "drag", "filter": "kalman"},
}
REWARDS = ("drag", "drag-lift", "power")
FILTERS = ("none", "kalman")
PRESETS = ("paper", "published_code")
#: Snapshots of the flow at the end of these episodes (Fan et al., Fig. 5b).
SNAPSHOT_EPISODES = (1, 3, 10, 40)
#: Seconds of solver work per compiled acting call, so progress shows at least
#: every 15 s on a 2-core machine.
CHUNK_BUDGET_S = 5.0
#: Measured cost of one solver step on the paper grid, per flow in a vmapped batch
#: (BENCHMARKS.md, 2-core CPU): the basis of the automatic chunk length.
STEP_COST_S = {1: 1.2e-3, 2: 1.9e-3}
PAPER_CELLS = 384 * 192


class SettingsError(ValueError):
    """A setting is out of range; the message names it and the allowed values."""


def add_immersion_argument(parser) -> None:
    """``--immersion bdim|brinkman`` (default None: the FlowConfig default, bdim)."""
    from jaxflow.bodies import IMMERSIONS

    parser.add_argument(
        "--immersion",
        choices=IMMERSIONS,
        default=None,
        help="body treatment (default bdim; brinkman: the first-order one used "
        "before issue 9)",
    )


def _positive_int(name, value, minimum=1):
    if isinstance(value, bool) or not isinstance(value, int | np.integer):
        raise SettingsError(f"{name} must be an integer >= {minimum}, got {value!r}")
    if value < minimum:
        raise SettingsError(f"{name} must be >= {minimum}, got {value}")


def _finite(name, value, *, low=None, low_open=False, high=None):
    ok = isinstance(value, int | float) and not isinstance(value, bool)
    ok = ok and math.isfinite(value)
    if ok and low is not None:
        ok = value > low if low_open else value >= low
    if ok and high is not None:
        ok = value <= high
    if not ok:
        lo = "" if low is None else (f" > {low}" if low_open else f" >= {low}")
        hi = "" if high is None else f" <= {high}"
        raise SettingsError(f"{name} must be a finite number{lo}{hi}, got {value!r}")


@dataclasses.dataclass(frozen=True)
class Settings:
    """Every setting of a flow-control training run (frozen; stored in config.json).

    Defaults: the paper's simulation task (Table 1, preset ``paper``, eps_max 5, TD3
    with 2 x 256, lr 1e-4, batch 512, gamma 0.99, 1000 critic updates per episode,
    N(0, 0.1^2) exploration), case III's reward -sgn(Cd) Cd^2 without the filter, as
    the published simulation ran; 10 episodes, 1 seed.
    """

    preset: str = "paper"
    cells_per_d: int = 24
    projections: int = 2
    t_start: float = 80.0
    t_end: float = 130.0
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
    domain: tuple[float, float] | None = None  # (length, height) in D
    re: float | None = None

    def __post_init__(self):
        if self.case is not None:
            if self.case not in CASES:
                raise SettingsError(
                    f"case must be one of {sorted(CASES)}, got {self.case!r}"
                )
            for k, v in CASES[self.case].items():
                object.__setattr__(self, k, v)
        if self.preset not in PRESETS:
            raise SettingsError(f"preset must be one of {PRESETS}, got {self.preset!r}")
        if self.reward not in REWARDS:
            raise SettingsError(f"reward must be one of {REWARDS}, got {self.reward!r}")
        if self.filter not in FILTERS:
            raise SettingsError(f"filter must be one of {FILTERS}, got {self.filter!r}")
        _positive_int("cells_per_d", self.cells_per_d)
        if self.projections not in (1, 2):
            raise SettingsError(f"projections must be 1 or 2, got {self.projections!r}")
        _finite("t_start", self.t_start, low=0, low_open=True)
        _finite("t_end", self.t_end)
        if not self.t_end > self.t_start:
            raise SettingsError(
                f"t_end must be after t_start = {self.t_start}, got {self.t_end}"
            )
        _finite("sensor_noise", self.sensor_noise, low=0)
        _finite("eps_max", self.eps_max, low=0, low_open=True, high=5.0)
        if self.cd0 is not None:
            _finite("cd0", self.cd0)
        if self.c_f is not None:
            _finite("c_f", self.c_f, low=0)
        for name in ("episodes", "seeds", "updates", "batch_size"):
            _positive_int(name, getattr(self, name))
        _positive_int("seed", self.seed, minimum=0)
        for name in ("eval_every", "chunk", "capacity"):
            if getattr(self, name) is not None:
                _positive_int(name, getattr(self, name))
        hidden = tuple(self.hidden) if isinstance(self.hidden, list | tuple) else None
        if not hidden or any(
            isinstance(w, bool) or not isinstance(w, int | np.integer) or w < 1
            for w in hidden
        ):
            raise SettingsError(
                f"hidden must be a non-empty sequence of positive integers, got "
                f"{self.hidden!r}"
            )
        object.__setattr__(self, "hidden", tuple(int(w) for w in hidden))
        _finite("learning_rate", self.learning_rate, low=0, low_open=True)
        _finite("gamma", self.gamma, low=0, high=1)
        _finite("tau", self.tau, low=0, low_open=True, high=1)
        for name in ("explore_std", "target_noise", "noise_clip"):
            _finite(name, getattr(self, name), low=0)
        if self.domain is not None:
            if len(self.domain) != 2:
                raise SettingsError(
                    f"domain must be (length, height), got {self.domain}"
                )
            for v in self.domain:
                _finite("domain", v, low=0, low_open=True)
            object.__setattr__(self, "domain", tuple(float(v) for v in self.domain))
        if self.re is not None:
            _finite("re", self.re, low=0, low_open=True)
        if self.reward == "power" and not self.one_action:
            # eta's spin power assumes eps1 = -eps2 (Fan et al., Sec. 3.2)
            raise SettingsError("reward 'power' needs one_action=True (eps1 = -eps2)")

    def replace(self, **changes) -> Settings:
        return dataclasses.replace(self, **changes)

    def to_dict(self) -> dict:
        d = dataclasses.asdict(self)
        d["hidden"] = list(self.hidden)
        d["domain"] = None if self.domain is None else list(self.domain)
        return d

    # -- what the settings build --------------------------------------------------
    def flow_config(self):
        from jaxflow.config import PRESETS as FLOWS

        changes = {"cells_per_d": self.cells_per_d, "projections": self.projections}
        if self.domain is not None:
            changes.update(length=self.domain[0], height=self.domain[1])
        if self.re is not None:
            changes["re"] = self.re
        try:
            return FLOWS[self.preset](**changes)
        except ValueError as err:
            raise SettingsError(str(err)) from None

    def task(self):
        from jaxflow.envs.cylinders import CylinderTask

        try:
            return CylinderTask(
                flow=self.flow_config(),
                t_start=self.t_start,
                t_end=self.t_end,
                one_action=self.one_action,
            )
        except ValueError as err:
            raise SettingsError(str(err)) from None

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


def check_run_dir(path: pathlib.Path, resume: bool) -> None:
    """Refuse a run folder that cannot be written, or a resume of a non-run."""
    path = pathlib.Path(path)
    if resume:
        # A run killed before its first checkpoint has config.json alone; it resumes
        # from the start.
        if not (path / "config.json").is_file():
            raise SettingsError(f"--resume {path}: not a run folder (no config.json)")
    elif path.exists() and (path / "config.json").exists():
        raise SettingsError(
            f"run folder {path} already holds a run; use --resume {path} to continue "
            "it, or choose another --run-dir"
        )
    probe = path
    while not probe.exists() and probe != probe.parent:
        probe = probe.parent
    if not probe.is_dir() or not os.access(probe, os.W_OK):
        raise SettingsError(f"run folder {path} is not writable")


def settings_from_run(path: pathlib.Path) -> Settings:
    """The settings stored in a run folder's ``config.json``."""
    stored = json.loads((pathlib.Path(path) / "config.json").read_text())["settings"]
    fields = {f.name for f in dataclasses.fields(Settings)}
    unknown = set(stored) - fields
    if unknown:
        raise SettingsError(f"{path}: unknown settings {sorted(unknown)}")
    stored = dict(stored)
    stored["hidden"] = tuple(stored["hidden"])
    if stored.get("domain") is not None:
        stored["domain"] = tuple(stored["domain"])
    stored["case"] = None  # already expanded into reward and filter
    return Settings(**stored)


def compare_settings(stored: Settings, given: Settings) -> None:
    """Refuse to resume with other settings: name the first field that differs."""
    a, b = stored.to_dict(), given.to_dict()
    for k in a:
        if k == "case":
            continue
        if a[k] != b[k]:
            raise SettingsError(
                f"--resume: setting {k!r} is {a[k]!r} in the run folder but "
                f"{b[k]!r} here"
            )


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
                "learning_rate", "gamma", "tau", "target_noise", "noise_clip",
                "explore_std",
            )
        }
    )


class Experiment:
    """The environment, agent and trainer that :class:`Settings` describe."""

    def __init__(self, settings: Settings, *, progress: bool = True, cache=None):

        from agents.td3 import TD3Config
        from agents.trainer import TrainConfig, make_trainer
        from jaxflow.envs.cylinders import make_cylinder_env, uncontrolled_mean_cd
        from jaxflow.envs.wrappers import FilteredParams, KalmanFilterObservation
        from jaxflow.filters import KalmanParams

        s = self.settings = settings
        self.task = s.task()
        base = make_cylinder_env(self.task, progress=progress, directory=cache)
        self.base_env = base
        p = base.default_params
        self.cd0 = None
        if s.reward == "power":
            self.cd0 = s.cd0 if s.cd0 is not None else uncontrolled_mean_cd(base)
        env_params = p._replace(
            eps_max=s.eps_max,
            cl_weight=0.1 if s.reward == "drag-lift" else 0.0,
            power_weight=1.0 if s.reward == "power" else 0.0,
            cd0=0.0 if self.cd0 is None else self.cd0,
            c_f=p.c_f if s.c_f is None else s.c_f,
            obs_noise=s.sensor_noise,
        )
        if s.filter == "kalman":
            env = KalmanFilterObservation(base)
            env_params = FilteredParams(env=env_params, kf=KalmanParams())
            self.flow_params = env_params.env
        else:
            env = base
            self.flow_params = env_params
        self.env, self.env_params = env, env_params
        n = self.task.n_actions
        capacity = s.capacity or min(10**6, s.episodes * n)
        self.td3_config = TD3Config(
            obs_dim=2,
            action_dim=self.task.action_dim,
            hidden=s.hidden,
            batch_size=s.batch_size,
            capacity=max(capacity, s.batch_size),
        )
        self.hp = td3_params(s)
        self.train_config = TrainConfig(
            horizon=n,
            n_seeds=s.seeds,
            chunk=s.auto_chunk(n, self.task.steps_per_action),
            n_updates=s.updates,
            log_keys=("cd", "cl", "eps"),
        )
        self.trainer = make_trainer(env, env_params, self.td3_config, self.train_config)
        # Time of each action's end, for traces and the t >= t_start + 5 window.
        self.times = self.task.t_start + self.task.action_dt * np.arange(1, n + 1)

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


# -- records -------------------------------------------------------------------------

STATS = ("cd", "cl", "eps1", "eps2")
METRICS = [
    *(f"{q}_{w}_{m}" for w in ("all", "late") for q in STATS for m in ("mean", "std")),
    "return",
    "reward_late_mean",
    "critic_loss",
    "eval_return",
    "wall_s",
]


def history_template(episodes: int, seeds: int) -> dict:
    nan = np.full((episodes, seeds), np.nan, np.float32)
    return {k: nan.copy() for k in METRICS}


def episode_stats(logs: dict, times: np.ndarray, t_late: float) -> dict:
    """Per seed: mean and std over the episode and over ``t >= t_late``."""
    series = {
        "cd": np.asarray(logs["cd"]),
        "cl": np.asarray(logs["cl"]),
        "eps1": np.asarray(logs["eps"])[..., 0],
        "eps2": np.asarray(logs["eps"])[..., 1],
    }
    late = times >= t_late - 1e-9
    if not late.any():  # a short episode: its last quarter
        late = np.arange(times.size) >= 0.75 * times.size
    out = {}
    for q, x in series.items():
        for w, sel in (("all", slice(None)), ("late", late)):
            out[f"{q}_{w}_mean"] = x[:, sel].mean(axis=1)
            out[f"{q}_{w}_std"] = x[:, sel].std(axis=1)
    reward = np.asarray(logs["reward"])
    out["return"] = reward.sum(axis=1)
    out["reward_late_mean"] = reward[:, late].mean(axis=1)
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
    with open(path) as f:
        return [
            {
                k: (int(v) if k in ("episode", "seed") else float(v))
                for k, v in r.items()
            }
            for r in csv.DictReader(f)
        ]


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


def find_reference(settings: Settings, path=None) -> dict | None:
    """The static sweep's summary (Cd0, Cd*, eta curve) for the same flow, if any:
    ``path`` (a sweep folder or its summary.json), else ``runs/sweep-<preset>``."""
    return sweep_reference(settings.flow_config(), path)


def sweep_reference(flow, path=None) -> dict | None:
    """:func:`find_reference` for a ``FlowConfig``: the summary of the sweep in
    ``path`` (or ``runs/sweep-<flow.name>``) if it ran the same flow; a ``path`` given
    that holds no summary or another flow is an error, the default folder is not.
    The summary comes back with its ``folder``."""
    if path is None:
        folder = pathlib.Path("runs") / f"sweep-{flow.name}"
    else:
        folder = pathlib.Path(path)
        if folder.name == "summary.json":
            folder = folder.parent
    summary, config = folder / "summary.json", folder / "config.json"
    if not summary.is_file():
        if path is not None:
            raise SettingsError(f"--reference {path}: no summary.json there")
        return None
    if config.is_file():
        stored = json.loads(config.read_text()).get("flow")
        mine = json.loads(json.dumps(flow.to_dict()))
        if stored is not None and stored != mine:
            if path is not None:
                raise SettingsError(
                    f"--reference {path}: the sweep's flow differs from this run's"
                )
            return None
    return {**json.loads(summary.read_text()), "folder": str(folder)}


# -- the run ---------------------------------------------------------------------------


def environment_info() -> dict:
    import jax

    try:
        version = importlib_metadata.version("jaxflow-rl")
    except importlib_metadata.PackageNotFoundError:
        version = "unknown"
    return {
        "package_version": version,
        "jax": jax.__version__,
        "devices": [str(d) for d in jax.devices()],
        "processes": jax.process_count(),
    }


def run(
    settings: Settings,
    run_dir,
    *,
    resume: bool = False,
    progress: bool = True,
    reference=None,
    stop_after: int | None = None,
    cache=None,
) -> dict:
    """Train as ``settings`` say, writing ``run_dir``; return the results dict.

    With ``resume`` the run folder's checkpoint is restored and the run continues bit
    for bit as if it had never stopped (settings must match). ``stop_after`` ends after
    that many episodes (for tests of resume).
    """
    import jax

    from agents import checkpoint
    from agents.trainer import train_loop

    run_dir = pathlib.Path(run_dir)
    check_run_dir(run_dir, resume)
    if resume:
        compare_settings(settings_from_run(run_dir), settings)
    ref = find_reference(settings, reference)
    exp = Experiment(settings, progress=progress, cache=cache)
    state = exp.initial_state()
    if resume and checkpoint.exists(run_dir):
        state = _restore(run_dir, state)
    run_dir.mkdir(parents=True, exist_ok=True)
    config = {
        "settings": settings.to_dict(),
        "flow": exp.task.flow.to_dict(),
        "task": {
            "n_actions": exp.task.n_actions,
            "steps_per_action": exp.task.steps_per_action,
            "action_dt": exp.task.action_dt,
        },
        "env_params": {k: float(v) for k, v in exp.flow_params._asdict().items()},
        "chunk": exp.train_config.steps_per_call,
        "capacity": exp.td3_config.capacity,
        **environment_info(),
    }
    if not resume and jax.process_index() == 0:
        _atomic_text(run_dir / "config.json", json.dumps(config, indent=2))
    _, eval_key = exp.keys()
    t_late = settings.t_start + 5.0
    bar = _ProgressBar(settings, exp, state["episode"], enabled=progress)
    t_run = time.perf_counter()

    def on_episode(state, result):
        e = result.episode - 1
        h = state["history"]
        for k, v in episode_stats(result.logs, exp.times, t_late).items():
            h[k][e] = v
        h["critic_loss"][e] = result.critic_loss
        h["wall_s"][e] = result.wall_s
        if result.evaluation is not None:
            h["eval_return"][e] = result.evaluation["return"]
        snapshot = None  # gathered on every process (a collective when multi-host)
        if result.episode in SNAPSHOT_EPISODES:
            snapshot = exp.flow_state(state["carry"])
        if jax.process_index() != 0:  # multi-host: the first process writes
            bar.episode(h, e)
            return
        write_trace(
            run_dir / "traces",
            result.episode,
            exp.times,
            result.logs,
            result.evaluation,
        )
        write_metrics(run_dir / "metrics.csv", h, result.episode)
        if snapshot is not None:
            from experiments.plots import plot_vorticity

            plot_vorticity(
                snapshot,
                exp.task.flow,
                run_dir / f"vorticity_episode_{result.episode:03d}.png",
            )
        bar.episode(h, e)

    state = train_loop(
        exp.trainer,
        exp.hp,
        state,
        n_episodes=settings.episodes,
        eval_every=settings.eval_every,
        eval_key=eval_key,
        run_dir=run_dir,
        metadata={"settings": settings.to_dict()},
        on_episode=on_episode,
        on_chunk=bar.chunk,
        stop_after=stop_after,
    )
    bar.close()
    wall = time.perf_counter() - t_run
    results = summarise(settings, exp, state, ref, wall)
    results["run_dir"] = str(run_dir)
    if jax.process_index() != 0:
        return results
    _atomic_text(run_dir / "summary.json", json.dumps(results, indent=2))
    from experiments import flow_control_plots as figs

    results["figures"] = [
        str(p) for p in figs.all_figures(run_dir, settings, exp.times, ref, exp.cd0)
    ]
    _atomic_text(run_dir / "summary.json", json.dumps(results, indent=2))
    return results


def _restore(run_dir: pathlib.Path, template: dict) -> dict:
    """The checkpointed state; metrics columns added since the run was written are
    filled with NaN for its finished episodes (their other records are untouched)."""
    from flax import serialization

    from agents import checkpoint
    from agents.trainer import restore_state

    raw = serialization.msgpack_restore((run_dir / checkpoint.FILENAME).read_bytes())
    saved = set(raw.get("history", {}))
    missing = {k: v for k, v in template["history"].items() if k not in saved}
    template = dict(
        template, history={k: v for k, v in template["history"].items() if k in saved}
    )
    state = restore_state(run_dir, template)
    state["history"].update(missing)
    return state


def summarise(settings: Settings, exp: Experiment, state: dict, ref, wall) -> dict:
    """Final numbers: per-seed late-window Cd of the last episode, and, where a static
    reference exists, the fraction of the best static drag reduction reached."""
    h, done = state["history"], state["episode"]
    late = h["cd_late_mean"][:done]
    out = {
        "settings": settings.to_dict(),
        "episodes_done": int(done),
        "wall_s_this_invocation": wall,
        "wall_s_episodes": float(np.nansum(h["wall_s"][:done].max(axis=1))),
        "cd_late_mean": late.tolist(),
        "cl_late_mean": h["cl_late_mean"][:done].tolist(),
        "eps1_late_mean": h["eps1_late_mean"][:done].tolist(),
        "eps2_late_mean": h["eps2_late_mean"][:done].tolist(),
        "return": h["return"][:done].tolist(),
        "final_cd_late_per_seed": late[-1].tolist() if done else [],
        "cd0": exp.cd0,
    }
    if settings.reward == "power":
        out["eta_late_mean"] = h["reward_late_mean"][:done].tolist()
        out["c_f"] = float(exp.flow_params.c_f)
        if ref is not None and ref.get("eta_max"):
            out["static_eta_max"] = ref["eta_max"]
    if ref is not None and done:
        cd0, best = ref["cd0"], ref["best"]["cd"]
        target = cd0 - 0.95 * (cd0 - best)
        reached = late <= target  # (episodes, seeds)
        first = [
            int(np.argmax(reached[:, s]) + 1) if reached[:, s].any() else None
            for s in range(late.shape[1])
        ]
        out["reference"] = {
            "cd0": cd0,
            "cd_star": best,
            "eps_star": [ref["best"]["eps1"], ref["best"]["eps2"]],
            "target_cd_95": target,
            "first_episode_reaching_95": first,
            "seeds_reaching_95": int(sum(f is not None for f in first)),
            "fraction_of_best_reduction_last": (
                (cd0 - late[-1]) / (cd0 - best)
            ).tolist(),
        }
    return out


class _ProgressBar:
    """tqdm over acting chunks; shows the latest mean Cd and Cl over seeds."""

    def __init__(self, settings: Settings, exp: Experiment, start: int, enabled: bool):
        self.enabled = enabled
        self.bar = None
        if not enabled:
            return
        from tqdm.auto import tqdm

        n_chunks = exp.train_config.n_chunks
        self.per_episode = n_chunks
        total = settings.episodes * n_chunks
        if settings.eval_every is not None:
            n_eval = len(
                {
                    e
                    for e in range(1, settings.episodes + 1)
                    if e % settings.eval_every == 0 or e == settings.episodes
                }
            )
            total += n_eval * n_chunks
        self.bar = tqdm(total=total, unit="chunk", desc=f"episode {start + 1}")
        if start:
            done_eval = 0
            if settings.eval_every is not None:
                done_eval = sum(
                    1
                    for e in range(1, start + 1)
                    if e % settings.eval_every == 0 or e == settings.episodes
                )
            self.bar.update((start + done_eval) * n_chunks)

    def chunk(self, phase, j, logs):
        if self.bar is None:
            return
        post = {"phase": phase}
        if logs is not None:
            post["Cd"] = f"{float(np.mean(logs['cd'][:, -1])):.3f}"
            post["Cl"] = f"{float(np.mean(logs['cl'][:, -1])):.3f}"
        self.bar.set_postfix(post, refresh=False)
        self.bar.update(1)

    def episode(self, history, e):
        if self.bar is None:
            return
        self.bar.set_description(
            f"episode {e + 2 if e + 1 < len(history['cd_late_mean']) else e + 1}"
        )
        cd = np.nanmean(history["cd_late_mean"][e])
        self.bar.write(
            f"episode {e + 1}: late-window Cd {cd:.3f}"
            f", Cl {np.nanmean(history['cl_late_mean'][e]):.3f}, "
            f"eps ({np.nanmean(history['eps1_late_mean'][e]):.2f}, "
            f"{np.nanmean(history['eps2_late_mean'][e]):.2f}), "
            f"{np.nanmax(history['wall_s'][e]):.0f} s"
        )

    def close(self):
        if self.bar is not None:
            self.bar.close()
