"""TD3 against a towing tank (protocol T): settings, tows, run folders and figures.

The library behind ``python -m experiments.tank_drag_reduction``: Fan et al. (arXiv
2003.03419), Sec. 4, train TD3 in a towing tank, one 40 s tow per episode (4 s still,
then 360 actions at 10 Hz), 1000 critic updates while the carriage returns, in three
cases (I: reward -sgn(Cd) Cd^2 - 0.1 Cl^2 on Kalman-filtered forces; II: the same
unfiltered; III: -sgn(Cd) Cd^2 filtered) and the power-gain task (eta, one action
eps2 = -eps1, N(0, 0.01^2) exploration). The agent, its trainer and the run folder
are the main job's (``agents.trainer``, ``experiments.flow_control``); the
environment is :class:`jaxflow.envs.tank.TankEnv`.

There is one tank, so seeds run one after another, each a run folder of its own
(``RUN_DIR/seed-K``: config.json, metrics.csv, traces/, tows.jsonl, the checkpoint
of every episode); ``RUN_DIR`` then gets the seeds' metrics together, summary.json and
the figures (Figs. 3 and 4 of the paper). A tow that the tank aborts (watchdog,
emergency stop) is retried from the last checkpoint, at most ``retries`` times; a lost
link stops the run, which ``--resume`` continues.
"""

from __future__ import annotations

import dataclasses
import json
import pathlib
import time
import types

import numpy as np

from experiments.flow_control import (
    SettingsError,
    _atomic_text,
    _finite,
    _positive_int,
    environment_info,
    episode_stats,
    history_template,
    td3_params,
    write_metrics,
    write_trace,
)

CASES = {
    "I": {"reward": "drag-lift", "filter": "kalman"},
    "II": {"reward": "drag-lift", "filter": "none"},
    "III": {"reward": "drag", "filter": "kalman"},
}
TASKS = ("drag", "power")
REFERENCES = ("paper", "surrogate")
#: The paper's tank results (Fan et al., Sec. 4): Cd0 at rest, best static Cd*.
PAPER_TANK = {"cd0": 1.171, "cd_star": 0.72}
#: Settings that may change on --resume: the tank's address and how patiently to
#: talk to it.
OPERATIONAL = ("tank", "retries", "timeout_s")
#: The late window starts this long after control goes live (tank seconds): about
#: five response times of the wake, as t >= t_start + 5 D/U does in simulation.
LATE_S = 5.0


@dataclasses.dataclass(frozen=True)
class TankSettings:
    """Every setting of a tank training run (frozen; stored in each config.json).

    Defaults: case I (the paper's headline tank case), 10 episodes, the paper's TD3
    (2 x 256, lr 1e-4, batch 512, 1000 updates, N(0, 0.1^2), 0.01^2 for power).
    The token is never stored.
    """

    tank: str = "http://127.0.0.1:8100/"
    case: str = "I"
    task: str = "drag"
    episodes: int = 10
    seeds: int = 1
    seed: int = 0
    eval_every: int | None = None
    updates: int = 1000
    learning_rate: float = 1e-4
    batch_size: int = 512
    hidden: tuple[int, ...] = (256, 256)
    explore_std: float | None = None  # None: 0.1 (drag), 0.01 (power)
    gamma: float = 0.99
    tau: float = 0.005
    target_noise: float = 0.2
    noise_clip: float = 0.5
    cd0: float | None = None  # power: None measures it with a still tow
    reference: str = "paper"
    retries: int = 3
    timeout_s: float = 10.0

    def __post_init__(self):
        if not (isinstance(self.tank, str) and self.tank.startswith("http://")):
            raise SettingsError(
                f"tank must be an http://host:port/ URL, got {self.tank!r}"
            )
        if self.case not in CASES:
            raise SettingsError(
                f"case must be one of {sorted(CASES)}, got {self.case!r}"
            )
        if self.task not in TASKS:
            raise SettingsError(f"task must be one of {TASKS}, got {self.task!r}")
        if self.reference not in REFERENCES:
            raise SettingsError(
                f"reference must be one of {REFERENCES}, got {self.reference!r}"
            )
        for name in ("episodes", "seeds", "updates", "batch_size"):
            _positive_int(name, getattr(self, name))
        _positive_int("seed", self.seed, minimum=0)
        _positive_int("retries", self.retries, minimum=0)
        if self.eval_every is not None:
            _positive_int("eval_every", self.eval_every)
        hidden = tuple(self.hidden) if isinstance(self.hidden, list | tuple) else ()
        if not hidden or any(
            isinstance(w, bool) or not isinstance(w, int | np.integer) or w < 1
            for w in hidden
        ):
            raise SettingsError(
                f"hidden must be positive integers, got {self.hidden!r}"
            )
        object.__setattr__(self, "hidden", tuple(int(w) for w in hidden))
        _finite("learning_rate", self.learning_rate, low=0, low_open=True)
        _finite("gamma", self.gamma, low=0, high=1)
        _finite("tau", self.tau, low=0, low_open=True, high=1)
        _finite("timeout_s", self.timeout_s, low=0, low_open=True)
        for name in ("target_noise", "noise_clip"):
            _finite(name, getattr(self, name), low=0)
        if self.explore_std is None:
            object.__setattr__(
                self, "explore_std", 0.01 if self.task == "power" else 0.1
            )
        _finite("explore_std", self.explore_std, low=0)
        if self.cd0 is not None:
            _finite("cd0", self.cd0)

    @property
    def reward(self) -> str:
        return "power" if self.task == "power" else CASES[self.case]["reward"]

    @property
    def filter(self) -> str:
        return CASES[self.case]["filter"]

    @property
    def one_action(self) -> bool:
        return self.task == "power"

    def replace(self, **changes) -> TankSettings:
        return dataclasses.replace(self, **changes)

    def to_dict(self) -> dict:
        d = dataclasses.asdict(self)
        d["hidden"] = list(self.hidden)
        return d

    @classmethod
    def from_dict(cls, d: dict) -> TankSettings:
        fields = {f.name for f in dataclasses.fields(cls)}
        unknown = set(d) - fields
        if unknown:
            raise SettingsError(f"unknown settings {sorted(unknown)}")
        return cls(**dict(d, hidden=tuple(d["hidden"])))


def reference(settings: TankSettings, facts: dict) -> dict:
    """Cd0, Cd* and, where known, the best static eta and its curve (the dashed lines
    of the figures): the paper's tank numbers, or the emulator's surrogate map."""
    eps_max = float(facts["eps_max"])
    ref = {
        "source": settings.reference,
        "cd0": PAPER_TANK["cd0"],
        "best": {"cd": PAPER_TANK["cd_star"], "eps1": -eps_max, "eps2": eps_max},
    }
    if settings.reference == "surrogate":
        from jaxflow.envs import tank_surrogate as sur

        cd0, _ = sur.static_coefficients(0.0, 0.0)
        cd_star, _ = sur.static_coefficients(-1.0, 1.0)
        s = np.linspace(0.0, 1.0, 21)
        eta = np.asarray(sur.static_eta(s), float)
        i = int(np.argmax(eta))
        ref.update(
            cd0=float(cd0),
            best={"cd": float(cd_star), "eps1": -eps_max, "eps2": eps_max},
            eta_max={"eta": float(eta[i]), "eps2": float(s[i] * eps_max)},
            eta_curve={"eps2": (s * eps_max).tolist(), "eta": eta.tolist()},
        )
    return ref


class TankExperiment:
    """The tank environment, the agent and the trainer that settings describe; one
    trainer (compiled once) serves every seed."""

    def __init__(self, settings: TankSettings, *, token=None, on_step=None):

        from agents.td3 import TD3Config
        from agents.trainer import TrainConfig, make_trainer
        from jaxflow.envs.tank import make_tank_env
        from jaxflow.envs.wrappers import FilteredParams, KalmanFilterObservation
        from jaxflow.filters import KalmanParams

        s = self.settings = settings
        self.base_env = make_tank_env(
            s.tank,
            token=token,
            one_action=s.one_action,
            on_step=on_step,
            timeout_s=s.timeout_s,
        )
        self.facts = self.base_env.facts
        still, tow = float(self.facts["still_s"]), float(self.facts["tow_s"])
        # The late window; a short test tow uses its second half.
        self.t_late = still + min(LATE_S, 0.5 * (tow - still))
        p = self.base_env.default_params
        self.cd0 = None
        if s.reward == "power":
            self.cd0 = s.cd0 if s.cd0 is not None else self.measure_cd0()
        self.flow_params = p._replace(
            cl_weight=0.1 if s.reward == "drag-lift" else 0.0,
            power_weight=1.0 if s.reward == "power" else 0.0,
            cd0=0.0 if self.cd0 is None else self.cd0,
        )
        if s.filter == "kalman":
            self.env = KalmanFilterObservation(self.base_env)
            self.env_params = FilteredParams(env=self.flow_params, kf=KalmanParams())
        else:
            self.env, self.env_params = self.base_env, self.flow_params
        n = self.base_env.n_actions
        self.td3_config = TD3Config(
            obs_dim=2,
            action_dim=self.base_env.num_actions,
            hidden=s.hidden,
            batch_size=s.batch_size,
            capacity=max(min(10**6, s.episodes * n), s.batch_size),
        )
        self.hp = td3_params(s)
        self.train_config = TrainConfig(
            horizon=n, n_seeds=1, n_updates=s.updates, log_keys=("cd", "cl", "eps")
        )
        self.trainer = make_trainer(
            self.env, self.env_params, self.td3_config, self.train_config
        )
        # Tank time at the end of each live interval.
        self.times = float(self.facts["still_s"]) + self.base_env.control_dt * (
            np.arange(1, n + 1)
        )

    def measure_cd0(self) -> float:
        """Cd0 of eta: the mean drag of one tow at zero rotation, late window."""
        env = self.base_env
        cd = env.still_tow(late_s=self.t_late)
        return float(np.mean(cd))

    def keys(self, seed_index: int):
        import jax

        base = jax.random.fold_in(jax.random.PRNGKey(self.settings.seed), seed_index)
        return (
            jax.random.split(jax.random.fold_in(base, 0), 1),
            jax.random.fold_in(base, 1),
        )

    def initial_state(self, seed_index: int) -> dict:
        train_keys, _ = self.keys(seed_index)
        return {
            "carry": self.trainer.init(train_keys),
            "episode": 0,
            "history": history_template(self.settings.episodes, 1),
        }

    def plot_settings(self):
        """What the main job's figures read from its settings, for a tank run."""
        s = self.settings
        return types.SimpleNamespace(
            preset="tank",
            reward=s.reward,
            filter=s.filter,
            one_action=s.one_action,
            eps_max=float(self.facts["eps_max"]),
            t_start=float(self.facts["still_s"]),
        )


def check_run_dir(path: pathlib.Path, resume: bool) -> None:
    path = pathlib.Path(path)
    if resume and not (path / "config.json").is_file():
        raise SettingsError(f"--resume {path}: not a tank run folder (no config.json)")
    if not resume and (path / "config.json").exists():
        raise SettingsError(
            f"run folder {path} already holds a run; use --resume {path} to continue"
        )


def check_same_rig(config: dict, facts: dict) -> None:
    """Refuse to resume against a tank whose facts (tow, rates, geometry) differ
    from the run's: the episodes, the buffer and the rewards depend on them."""
    stored = config.get("tank", {})
    for key, value in stored.items():
        if key in facts and facts[key] != value:
            raise SettingsError(
                f"--resume: the tank's {key} is {facts[key]!r}, the run was made "
                f"with {value!r}; resume against the same rig"
            )


def settings_from_run(path: pathlib.Path) -> TankSettings:
    stored = json.loads((pathlib.Path(path) / "config.json").read_text())["settings"]
    return TankSettings.from_dict(stored)


def run_seed(exp: TankExperiment, k: int, run_dir: pathlib.Path, *, progress=True):
    """Train seed ``k`` in ``run_dir`` (resuming its checkpoint if there is one);
    returns the final state."""
    from agents import checkpoint
    from agents.trainer import restore_state, train_loop
    from jaxflow.envs.tank import TankAborted

    s = exp.settings
    run_dir.mkdir(parents=True, exist_ok=True)
    if not (run_dir / "config.json").is_file():
        config = {
            "settings": s.to_dict(),
            "seed_index": k,
            "tank": exp.facts,
            "env_params": {
                key: float(v) for key, v in exp.flow_params._asdict().items()
            },
            "cd0": exp.cd0,
            "capacity": exp.td3_config.capacity,
            **environment_info(),
        }
        _atomic_text(run_dir / "config.json", json.dumps(config, indent=2))

    def load():
        state = exp.initial_state(k)
        return restore_state(run_dir, state) if checkpoint.exists(run_dir) else state

    def on_episode(state, result):
        e = result.episode - 1
        h = state["history"]
        for key, v in episode_stats(result.logs, exp.times, exp.t_late).items():
            h[key][e] = v
        h["critic_loss"][e] = result.critic_loss
        h["wall_s"][e] = result.wall_s
        if result.evaluation is not None:
            h["eval_return"][e] = result.evaluation["return"]
        write_trace(
            run_dir / "traces",
            result.episode,
            exp.times,
            result.logs,
            result.evaluation,
        )
        write_metrics(run_dir / "metrics.csv", h, result.episode)
        _write_tows(run_dir, exp.base_env.tows[first_tow:])
        if progress:
            print(
                f"seed {k}, episode {result.episode}: late Cd "
                f"{h['cd_late_mean'][e, 0]:.3f}, Cl {h['cl_late_mean'][e, 0]:.3f}, "
                f"eps ({h['eps1_late_mean'][e, 0]:.2f}, "
                f"{h['eps2_late_mean'][e, 0]:.2f}), reward {h['return'][e, 0]:.1f}, "
                f"{result.wall_s:.1f} s",
                flush=True,
            )

    _, eval_key = exp.keys(k)
    state, aborted = load(), 0
    first_tow = len(exp.base_env.tows)  # the environment's record spans the seeds
    while True:
        try:
            return train_loop(
                exp.trainer,
                exp.hp,
                state,
                n_episodes=s.episodes,
                eval_every=s.eval_every,
                eval_key=eval_key,
                run_dir=run_dir,
                metadata={"settings": s.to_dict(), "seed_index": k},
                on_episode=on_episode,
            )
        except TankAborted as err:
            aborted += 1
            _append_json(
                run_dir / "faults.jsonl",
                {
                    "time": time.time(),
                    "error": str(err),
                    "episode": err.episode,
                    "step": err.step,
                    "retry": aborted,
                    "retries": s.retries,
                },
            )
            _write_tows(run_dir, exp.base_env.tows[first_tow:])
            if aborted > s.retries:
                raise
            print(
                f"seed {k}: {err}; retrying the tow ({aborted}/{s.retries})", flush=True
            )
            state = load()  # the donated carry is gone: the last checkpoint


def _append_json(path: pathlib.Path, record: dict) -> None:
    with open(path, "a") as f:
        f.write(json.dumps(record) + "\n")


def _write_tows(run_dir: pathlib.Path, tows: list) -> None:
    text = "".join(json.dumps(t) + "\n" for t in tows)
    _atomic_text(run_dir / "tows.jsonl", text)


def gather(run_dir: pathlib.Path, seeds: int, episodes: int) -> dict:
    """The seeds' checkpointed histories side by side: ``(episodes, seeds)``."""
    from experiments.flow_control import read_metrics

    history = history_template(episodes, seeds)
    done = episodes
    for k in range(seeds):
        path = run_dir / f"seed-{k}" / "metrics.csv"
        rows = read_metrics(path) if path.is_file() else []
        done = min(done, len(rows))
        for r in rows:
            for key in history:
                history[key][r["episode"] - 1, k] = r[key]
    return {"history": history, "episode": done}


def run(
    settings: TankSettings,
    run_dir,
    *,
    resume: bool = False,
    token=None,
    progress: bool = True,
) -> dict:
    """Train every seed against the tank, then write the run folder's summary and
    figures; returns the summary."""
    from experiments import flow_control_plots as figs
    from experiments.flow_control import summarise

    run_dir = pathlib.Path(run_dir)
    check_run_dir(run_dir, resume)
    if resume:
        stored = settings_from_run(run_dir)
        for key, value in stored.to_dict().items():
            if key in OPERATIONAL:
                continue
            if value != settings.to_dict()[key]:
                raise SettingsError(
                    f"--resume: setting {key!r} is {value!r} in the run folder but "
                    f"{settings.to_dict()[key]!r} here"
                )
    run_dir.mkdir(parents=True, exist_ok=True)
    exp = TankExperiment(settings, token=token)
    if resume:
        check_same_rig(json.loads((run_dir / "config.json").read_text()), exp.facts)
    if not resume:
        _atomic_text(
            run_dir / "config.json",
            json.dumps(
                {
                    "settings": settings.to_dict(),
                    "tank": exp.facts,
                    **environment_info(),
                },
                indent=2,
            ),
        )
    ref = reference(settings, exp.facts)
    t0 = time.perf_counter()
    for k in range(settings.seeds):
        run_seed(exp, k, run_dir / f"seed-{k}", progress=progress)
    wall = time.perf_counter() - t0
    state = gather(run_dir, settings.seeds, settings.episodes)
    write_metrics(run_dir / "metrics.csv", state["history"], state["episode"])
    results = summarise(settings, exp, state, ref, wall)
    results["run_dir"] = str(run_dir)
    results["tank"] = exp.facts
    results["tows"] = _tow_timing(run_dir, settings.seeds)
    plot = exp.plot_settings()
    paths = [figs.learning_curve(run_dir, plot, ref)]
    paths.append(figs.traces(run_dir / "seed-0", plot, path=run_dir / "traces.png"))
    if settings.reward == "power":
        paths.append(figs.power_gain(run_dir, plot, exp.cd0, ref))
    results["figures"] = [str(p) for p in paths if p is not None]
    _atomic_text(run_dir / "summary.json", json.dumps(results, indent=2))
    return results


def _tow_timing(run_dir: pathlib.Path, seeds: int) -> dict:
    """How long the agent waited between tows, against the tank's reset pause: the
    critic updates overlap the carriage's return when the gap stays at the pause."""
    gaps, waits = [], []
    for k in range(seeds):
        path = run_dir / f"seed-{k}" / "tows.jsonl"
        if not path.is_file():
            continue
        tows = [json.loads(line) for line in path.read_text().splitlines()]
        for a, b in zip(tows, tows[1:], strict=False):
            if a.get("ended") and b.get("start_called"):
                gaps.append(b["started"] - a["ended"])
                waits.append(b["started"] - b["start_called"])
    if not gaps:
        return {}
    return {
        "gap_between_tows_s_median": float(np.median(gaps)),
        "start_episode_wait_s_median": float(np.median(waits)),
        "n": len(gaps),
    }
