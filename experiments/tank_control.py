"""TD3 against a towing tank (protocol T): settings, tows, run folders and figures.

The library behind ``python -m experiments.tank_drag_reduction``: Fan et al. (arXiv
2003.03419), Sec. 4, train TD3 in a towing tank, one 40 s tow per episode (4 s still,
then 360 actions at 10 Hz), 1000 critic updates while the carriage returns, in three
cases (``jaxflow.envs.cylinders.CASES``; I: reward -sgn(Cd) Cd^2 - 0.1 Cl^2 on
Kalman-filtered forces; II: the same unfiltered; III: -sgn(Cd) Cd^2 filtered) and the
power-gain task (eta, one action eps2 = -eps1, N(0, 0.01^2) exploration). The agent
and its trainer are the main job's (``agents.trainer``); the environment is
:class:`jaxflow.tank.env.TankEnv`.

The run folder follows the one run protocol (``agents.runfolder``): ``config.json``
(the manifest: command, settings, the tank's facts, the link, the measured Cd0, the
state) is written before the first tow. There is one tank, so seeds run one after
another, each in ``RUN_DIR/seed-K`` (seed.json, metrics.csv, traces/, tows.jsonl,
faults.jsonl, the checkpoint of the last episode); ``RUN_DIR`` then gets the seeds'
metrics together, summary.json and the figures (Figs. 3 and 4 of the paper). A tow
that the tank aborts (watchdog, emergency stop) is retried from the last checkpoint,
at most ``retries`` times; a lost link stops the run, which ``--resume DIR``
continues from the last checkpoint (against the same rig; the tank's address may
change). Resuming a finished run redraws its summary and figures without a tank.

:class:`TankSettings` is what a run computes (stored, compared on resume);
:class:`TankLink` is how to reach the tank (its URL, timeout, retries: free to change
on resume). The token is never stored: it travels in an HTTP header only
(``jaxflow.tank.rpc.connect``), and error texts are scrubbed of it.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import os
import pathlib
import time

import numpy as np

from agents import runfolder
from agents.settings import SettingsBase, SettingsError, require
from experiments import cli
from experiments.flow_experiment import td3_params
from experiments.flow_records import (
    episode_stats,
    history_template,
    read_metrics,
    summarise,
    write_metrics,
    write_trace,
)
from jaxflow import files, paper, validate
from jaxflow.envs.cylinders import CASES, REWARD_PARAMS

COMMAND = "experiments.tank_drag_reduction"
TASKS = ("drag", "power")
REFERENCES = ("paper", "surrogate")
#: The paper's tank results (Fan et al., Sec. 4): Cd0 at rest, best static Cd*.
PAPER_TANK = {"cd0": paper.TANK_CD0, "cd_star": paper.TANK_CD_STAR}
#: The late window starts this long after control goes live (tank seconds): about
#: five response times of the wake, as t >= t_start + 5 D/U does in simulation.
LATE_S = 5.0
#: Per-seed facts in ``seed-K/`` (not a manifest: the seed folders belong to the run).
SEED_INFO = "seed.json"
#: Bytes per transition of the replay buffer (obs, action, reward, next obs, flags),
#: float32, generously: the memory check before a run.
_TRANSITION_BYTES = 4 * 16


def _check(fn, *args, **kwargs):
    return fn(*args, **kwargs, error=SettingsError)


@dataclasses.dataclass(frozen=True)
class TankSettings(SettingsBase):
    """What a tank training run computes (frozen; stored in the run's config.json,
    compared on ``--resume``).

    Defaults: case I (the paper's headline tank case), 10 episodes, the paper's TD3
    (2 x 256, lr 1e-4, batch 512, 1000 updates, N(0, 0.1^2), 0.01^2 for power).
    ``explore_std = None`` means 0.1 (drag) or 0.01 (power); ``cd0 = None`` (power)
    measures Cd0 with a still tow.
    """

    case: str = "I"
    task: str = "drag"
    episodes: int = 10
    seeds: int = 1
    seed: int = 0
    eval_every: int | None = None
    updates: int = paper.UPDATES_PER_EPISODE
    learning_rate: float = paper.LEARNING_RATE
    batch_size: int = paper.BATCH_SIZE
    hidden: tuple[int, ...] = paper.HIDDEN
    explore_std: float | None = None
    gamma: float = paper.GAMMA
    tau: float = paper.TAU
    target_noise: float = paper.TARGET_NOISE
    noise_clip: float = paper.NOISE_CLIP
    cd0: float | None = None
    reference: str = "paper"

    def check(self) -> None:
        _check(validate.choice, "case", self.case, CASES)
        _check(validate.choice, "task", self.task, TASKS)
        _check(validate.choice, "reference", self.reference, REFERENCES)
        for name in ("episodes", "seeds", "updates", "batch_size"):
            _check(validate.integer, name, getattr(self, name), minimum=1)
        _check(validate.integer, "seed", self.seed, minimum=0)
        if self.eval_every is not None:
            _check(validate.integer, "eval_every", self.eval_every, minimum=1)
        if not self.hidden or any(w < 1 for w in self.hidden):
            raise SettingsError(
                f"hidden must be one or more layer widths >= 1, got {self.hidden!r}"
            )
        _check(validate.number, "learning_rate", self.learning_rate, low=0,
               low_open=True)
        _check(validate.number, "gamma", self.gamma, low=0, high=1)
        _check(validate.number, "tau", self.tau, low=0, low_open=True, high=1)
        for name in ("target_noise", "noise_clip"):
            _check(validate.number, name, getattr(self, name), low=0)
        if self.explore_std is None:
            self._set("explore_std", 0.01 if self.task == "power" else 0.1)
        _check(validate.number, "explore_std", self.explore_std, low=0)
        if self.cd0 is not None and self.task != "power":
            raise SettingsError("cd0 is eta's Cd0: it needs task 'power'")

    @property
    def reward(self) -> str:
        return "power" if self.task == "power" else CASES[self.case]["reward"]

    @property
    def filter(self) -> str:
        return CASES[self.case]["filter"]

    @property
    def one_action(self) -> bool:
        return self.task == "power"

    @property
    def name(self) -> str:
        """``tank-power`` or ``tank-case-I``: the default run folder's name."""
        return "tank-power" if self.task == "power" else f"tank-case-{self.case}"


@dataclasses.dataclass(frozen=True)
class TankLink(SettingsBase):
    """How to reach the tank and how patiently to talk to it: its protocol T URL,
    the seconds per call, and the aborted tows retried per seed. None of it changes
    what a run computes, so all of it may change on ``--resume``."""

    url: str
    timeout_s: float = 10.0
    retries: int = 3

    def check(self) -> None:
        if not self.url.startswith("http://"):
            raise SettingsError(
                f"the tank's URL must be http://host:port/, got {self.url!r}"
            )
        _check(validate.number, "timeout_s", self.timeout_s, low=0, low_open=True)
        _check(validate.integer, "retries", self.retries, minimum=0)


@dataclasses.dataclass(frozen=True)
class FigureSettings:
    """What the main job's figures (``experiments.flow_control_plots``) read of a
    run's settings, for a tank run: the tank's eps_max and still part (t_start)."""

    reward: str
    filter: str
    one_action: bool
    eps_max: float
    t_start: float
    preset: str = "tank"

    @classmethod
    def of(cls, settings: TankSettings, facts: dict) -> FigureSettings:
        return cls(
            reward=settings.reward,
            filter=settings.filter,
            one_action=settings.one_action,
            eps_max=float(facts["eps_max"]),
            t_start=float(facts["still_s"]),
        )


@dataclasses.dataclass(frozen=True)
class RunRecord:
    """What :func:`experiments.flow_records.summarise` reads of an experiment, as the
    run's manifest stores it (so a finished run is summarised without a tank)."""

    cd0: float | None
    flow_params: object  # jaxflow.envs.cylinders.EnvParams


def reference(settings: TankSettings, facts: dict) -> dict:
    """Cd0, Cd* and, where known, the best static eta and its curve (the dashed lines
    of the figures): the paper's tank numbers, or the emulator's surrogate map."""
    eps_max = float(facts["eps_max"])
    ref = {
        "source": "paper's tank",
        "cd0": PAPER_TANK["cd0"],
        "best": {"cd": PAPER_TANK["cd_star"], "eps1": -eps_max, "eps2": eps_max},
    }
    if settings.reference == "surrogate":
        from jaxflow.tank import surrogate as ts

        cd0, _ = ts.static_coefficients(0.0, 0.0)
        cd_star, _ = ts.static_coefficients(-1.0, 1.0)
        s = np.linspace(0.0, 1.0, 21)
        eta = np.asarray(ts.static_eta(s), float)
        i = int(np.argmax(eta))
        ref.update(
            source="surrogate's static map",
            cd0=float(cd0),
            best={"cd": float(cd_star), "eps1": -eps_max, "eps2": eps_max},
            eta_max={"eta": float(eta[i]), "eps2": float(s[i] * eps_max)},
            eta_curve={"eps2": (s * eps_max).tolist(), "eta": eta.tolist()},
        )
    return ref


class TankUnreachable(RuntimeError):
    """No tank answers at the URL before the run starts (no run folder is made)."""


def connect(link: TankLink, settings: TankSettings, *, token=None, on_step=None):
    """The :class:`jaxflow.tank.env.TankEnv` at ``link.url`` (one ``tank.info``
    call); :class:`TankUnreachable` if nothing answers, :class:`SettingsError` if
    what answers is not a protocol T1 tank."""
    from jaxflow.tank.env import TankLinkLost, make_tank_env

    try:
        return make_tank_env(
            link.url,
            token=token,
            one_action=settings.one_action,
            on_step=on_step,
            timeout_s=link.timeout_s,
        )
    except TankLinkLost as err:
        why = str(err).split(" (", 1)[-1].split(");", 1)[0]
        raise TankUnreachable(
            f"no tank answers at {link.url} ({why}); start the tank (or "
            "python -m jaxflow.tank) and try again"
        ) from None
    except ValueError as err:
        raise SettingsError(f"--tank {link.url}: {err}") from None


class TankExperiment:
    """The environment, the agent and the trainer that the settings describe on a
    connected tank (:func:`connect`); one trainer (compiled once) serves every seed.
    ``cd0`` (power) is eta's Cd0 when a run already measured it; else the settings'
    or a still tow's."""

    def __init__(self, settings: TankSettings, base_env, *, cd0: float | None = None):
        from agents.td3 import TD3Config
        from agents.trainer import TrainConfig, make_trainer
        from jaxflow.envs.wrappers import FilteredParams, KalmanFilterObservation
        from jaxflow.filters import KalmanParams

        s = self.settings = require(settings, TankSettings, "TankExperiment: settings")
        self.base_env = base_env
        self.facts = self.base_env.facts
        still, tow = float(self.facts["still_s"]), float(self.facts["tow_s"])
        # The late window; a short test tow uses its second half.
        self.t_late = still + min(LATE_S, 0.5 * (tow - still))
        p = self.base_env.default_params
        self.cd0 = None
        if s.reward == "power":
            given = cd0 if cd0 is not None else s.cd0
            self.cd0 = float(given) if given is not None else self.measure_cd0()
        self.flow_params = p._replace(
            **REWARD_PARAMS[s.reward], cd0=0.0 if self.cd0 is None else self.cd0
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
            capacity=capacity(s, n),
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
        return float(np.mean(self.base_env.still_tow(late_s=self.t_late)))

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

    def record(self) -> RunRecord:
        return RunRecord(cd0=self.cd0, flow_params=self.flow_params)


def capacity(settings: TankSettings, n_actions: int) -> int:
    """The replay buffer of one seed: every transition of its run (at most 10^6)."""
    return max(min(10**6, settings.episodes * n_actions), settings.batch_size)


def check_fits(settings: TankSettings, n_actions: int) -> None:
    """Before the first tow: a batch the run can fill, a buffer the machine holds."""
    total = settings.episodes * n_actions
    if settings.batch_size > total:
        raise SettingsError(
            f"--batch {settings.batch_size} is more than the {total} transitions "
            f"{settings.episodes} episodes of {n_actions} actions store: the critic "
            "would never update; use a smaller --batch or more --episodes"
        )
    runfolder.check_memory(
        capacity(settings, n_actions) * _TRANSITION_BYTES, "one seed's replay buffer"
    )


def check_same_rig(stored: dict, facts: dict) -> None:
    """Refuse to resume against a tank whose facts (tow, rates, geometry) differ
    from the run's: the episodes, the buffer and the rewards depend on them."""
    for key, value in (stored or {}).items():
        if key in facts and facts[key] != value:
            raise SettingsError(
                f"--resume: the tank's {key} is {facts[key]!r}, the run was made "
                f"with {value!r}; resume against the same rig"
            )


# -- the run folder ------------------------------------------------------------------


def _seed_file(k: int, name: str) -> str:
    return f"seed-{k}/{name}"


def _needed(k: int, episodes_of_k: int) -> list[str]:
    """The files a resume needs once seeds ``< k`` are complete and seed ``k`` has
    ``episodes_of_k`` episodes checkpointed."""
    files = [_seed_file(j, "metrics.csv") for j in range(k)]
    if episodes_of_k > 0:
        files += [_seed_file(k, "checkpoint.msgpack"), _seed_file(k, "metrics.csv")]
    return files


def _read_msgpack(path: pathlib.Path) -> None:
    from flax import serialization

    serialization.msgpack_restore(path.read_bytes())


def _metrics_reader(episodes: int):
    def read(path: pathlib.Path) -> list[dict]:
        rows = read_metrics(path)
        if len(rows) < episodes:
            raise ValueError(f"it holds {len(rows)} of {episodes} episodes")
        return rows

    return read


def check_stored(run: runfolder.Run, settings: TankSettings) -> None:
    """Before a resume touches the tank: every file the manifest needs is there and
    readable (checkpoints parse, complete seeds have all their episodes)."""
    for name in run.state.get("files", []):
        if name.endswith("checkpoint.msgpack"):
            run.require(name, reader=_read_msgpack)
        elif name.endswith("metrics.csv"):
            k = int(name.split("/")[0].split("-")[1])
            complete = run.done >= (k + 1) * settings.episodes
            run.require(name, reader=_metrics_reader(settings.episodes if complete
                                                     else 1))


def run_seed(
    exp: TankExperiment,
    k: int,
    run: runfolder.Run,
    *,
    retries: int = 3,
    progress: bool = True,
    stop_after: int | None = None,
) -> dict:
    """Train seed ``k`` in ``run``'s ``seed-K`` (continuing its checkpoint if there
    is one), retrying an aborted tow ``retries`` times; ``stop_after`` ends after
    that many of its episodes. Returns the state."""
    from agents import checkpoint
    from agents.trainer import restore_state, train_loop
    from jaxflow.tank.env import TankAborted

    s = exp.settings
    seed_dir = run.path / f"seed-{k}"
    seed_dir.mkdir(parents=True, exist_ok=True)
    if not (seed_dir / SEED_INFO).is_file():
        info = {"seed_index": k, "cd0": exp.cd0, "capacity": exp.td3_config.capacity}
        files.atomic_write(seed_dir / SEED_INFO, json.dumps(info, indent=2))
    base = k * s.episodes
    recorded = max(0, min(run.done - base, s.episodes))
    tows_path = seed_dir / "tows.jsonl"
    earlier_tows = tows_path.read_text() if tows_path.is_file() else ""

    def load():
        state = exp.initial_state(k)
        if not (checkpoint.exists(seed_dir) or recorded > 0):
            return state
        state = run.require(
            _seed_file(k, "checkpoint.msgpack"),
            reader=lambda p: restore_state(p.parent, state),
        )
        if state["episode"] < recorded:
            raise runfolder.RunError(
                f"--resume {run.path}: {seed_dir / 'checkpoint.msgpack'} holds "
                f"episode {state['episode']} but the manifest records {recorded} "
                "done; restore the checkpoint or start a new run"
            )
        return state

    def write_tows():
        new = "".join(json.dumps(t) + "\n" for t in exp.base_env.tows[first_tow:])
        files.atomic_write(tows_path, earlier_tows + new)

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
            seed_dir / "traces", result.episode, exp.times, result.logs,
            result.evaluation,
        )
        write_metrics(seed_dir / "metrics.csv", h, result.episode)
        write_tows()
        # The checkpoint of this episode is written after this hook: the manifest
        # records the one before, which is on disk.
        run.progress(base + e, files=_needed(k, e))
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
            state = train_loop(
                exp.trainer,
                exp.hp,
                state,
                n_episodes=s.episodes,
                eval_every=s.eval_every,
                eval_key=eval_key,
                run_dir=seed_dir,
                metadata={"settings": s.to_dict(), "seed_index": k},
                on_episode=on_episode,
                stop_after=stop_after,
            )
            break
        except TankAborted as err:
            aborted += 1
            _append_json(
                seed_dir / "faults.jsonl",
                {
                    "time": time.time(),
                    "error": str(err),
                    "episode": err.episode,
                    "step": err.step,
                    "retry": aborted,
                    "retries": retries,
                },
            )
            write_tows()
            if aborted > retries:
                raise
            print(
                f"seed {k}: {err}; retrying the tow ({aborted}/{retries})",
                flush=True,
            )
            state = load()  # the donated carry is gone: the last checkpoint
    e = state["episode"]
    if e == s.episodes:
        run.progress(base + e, files=_needed(k + 1, 0), seeds_done=k + 1)
    else:
        run.progress(base + e, files=_needed(k, e))
    return state


def _append_json(path: pathlib.Path, record: dict) -> None:
    with open(path, "a") as f:
        f.write(json.dumps(record) + "\n")


def gather(run: runfolder.Run, seeds: int, episodes: int) -> dict:
    """The seeds' recorded histories side by side: ``(episodes, seeds)``."""
    history = history_template(episodes, seeds)
    done = episodes
    for k in range(seeds):
        name = _seed_file(k, "metrics.csv")
        rows = run.require(name, reader=read_metrics) if run.file(name).is_file() \
            else []
        done = min(done, len(rows))
        for r in rows:
            for key in history:
                history[key][r["episode"] - 1, k] = r[key]
    return {"history": history, "episode": done}


def report(settings: TankSettings, run: runfolder.Run, wall: float) -> dict:
    """The run folder's metrics.csv, summary.json and figures, from what the folder
    holds (no tank needed); returns the summary."""
    from experiments import flow_control_plots as figs
    from jaxflow.envs.cylinders import EnvParams

    facts = run.manifest["tank"]
    record = RunRecord(
        cd0=run.manifest.get("cd0"),
        flow_params=EnvParams(**run.manifest["env_params"]),
    )
    state = gather(run, settings.seeds, settings.episodes)
    write_metrics(run.file("metrics.csv"), state["history"], state["episode"])
    ref = reference(settings, facts)
    results = summarise(settings, record, state, ref, wall)
    results["run_dir"] = str(run.path)
    results["tank"] = facts
    results["tows"] = _tow_timing(run.path, settings.seeds)
    plot = FigureSettings.of(settings, facts)
    paths = [figs.learning_curve(run.path, plot, ref)]
    paths.append(figs.traces(run.path / "seed-0", plot, path=run.file("traces.png")))
    if settings.reward == "power":
        paths.append(figs.power_gain(run.path, plot, record.cd0, ref))
    results["figures"] = [str(p) for p in paths if p is not None]
    results["summary_json"] = str(run.file("summary.json"))
    files.atomic_write(run.file("summary.json"), json.dumps(results, indent=2))
    return results


def execute(
    prep: cli.Prepared,
    link: TankLink | None,
    *,
    token=None,
    progress: bool = True,
    stop_after: int | None = None,
) -> dict | None:
    """The run ``prep`` opened (:func:`experiments.cli.prepare`): a new one, or the
    stored one continued. Returns the summary, or None when ``stop_after`` (episodes
    over all seeds, for tests) ended it early."""
    s, stored = prep.settings, prep.run
    if stored is not None and stored.finished:
        print(
            f"{prep.path}: the run is finished ({stored.done} episodes); writing its "
            "summary and figures from the stored results, training nothing",
            flush=True,
        )
        return report(s, stored, 0.0)
    if stored is not None:
        check_stored(stored, s)
        if link is None:
            link = TankLink.from_dict(stored.manifest.get("link") or {},
                                      where=f"--resume {prep.path}: link")
    if link is None:
        raise SettingsError("--tank URL is required (the protocol T server)")
    link = require(link, TankLink, "the tank link")
    env = connect(link, s, token=token)
    if stored is not None:
        check_same_rig(stored.manifest.get("tank") or {}, env.facts)
    check_fits(s, env.n_actions)
    run = prep.start(
        total=s.seeds * s.episodes,
        unit="episodes",
        extra={"tank": env.facts, "link": link.to_dict()},
    )
    with run:
        cd0 = run.manifest.get("cd0") if s.reward == "power" else None
        exp = TankExperiment(s, env, cd0=cd0)
        run.update(
            cd0=exp.cd0,
            env_params={k: float(v) for k, v in exp.flow_params._asdict().items()},
            capacity=exp.td3_config.capacity,
        )
        t0 = time.perf_counter()
        for k in range(s.seeds):
            if run.state.get("seeds_done", 0) > k:
                continue  # complete: its metrics.csv is all the summary needs
            if stop_after is not None and stop_after <= k * s.episodes:
                return None
            left = None if stop_after is None else stop_after - k * s.episodes
            state = run_seed(
                exp, k, run, retries=link.retries, progress=progress, stop_after=left
            )
            if state["episode"] < s.episodes:
                return None
        results = report(s, run, time.perf_counter() - t0)
        run.finish()
    return results


def run(
    settings: TankSettings,
    run_dir,
    *,
    link: TankLink | str | None = None,
    resume: bool = False,
    token=None,
    progress: bool = True,
    stop_after: int | None = None,
) -> dict | None:
    """Train every seed against the tank in ``run_dir`` (new: absent or empty;
    ``resume``: a run of this command with the same settings), then write the
    summary and the figures; returns the summary (None if ``stop_after`` episodes,
    over all seeds, ended it early). ``link`` (or a URL): the tank; on resume, None
    means the stored one."""
    require(settings, TankSettings, "run(): settings")
    if isinstance(link, str):
        link = TankLink(url=link)
    if link is not None:
        require(link, TankLink, "run(): link")
    if not isinstance(run_dir, str | os.PathLike):
        raise SettingsError(
            f"run(): run_dir must be a folder path, got {type(run_dir).__name__}"
        )
    validate.boolean("resume", resume, error=SettingsError)
    stored = None
    if resume:
        stored = runfolder.open_resume(run_dir, COMMAND)
        runfolder.check_settings_match(stored, settings.to_dict())
        path = pathlib.Path(run_dir)
    else:
        path = runfolder.check_new(run_dir, COMMAND)
    prep = cli.Prepared(
        command=COMMAND,
        args=argparse.Namespace(),
        argv=[],
        settings=settings,
        path=path,
        resumed=resume,
        run=stored,
    )
    return execute(prep, link, token=token, progress=progress, stop_after=stop_after)


def _tow_timing(run_dir: pathlib.Path, seeds: int) -> dict:
    """How long the agent waited between tows, against the tank's reset pause: the
    critic updates overlap the carriage's return when the gap stays at the pause."""
    gaps, waits = [], []
    for k in range(seeds):
        path = run_dir / f"seed-{k}" / "tows.jsonl"
        if not path.is_file():
            continue
        tows = []
        for line in path.read_text().splitlines():
            try:
                tows.append(json.loads(line))
            except ValueError:
                continue  # a record, not an input: a torn line is skipped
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
