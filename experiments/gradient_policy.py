"""The closed-loop policy by gradient, and the gradient-norm study: the library behind
``python -m experiments.gradient_control policy`` and ``... windows`` (and the
settings of ``... static``).

The task is the main job's (Fan et al., arXiv 2003.03419, Sec. 3.1: from the developed
wake at t = 80 D/U, 417 actions of 0.12 D/U, reward -sgn(Cd) Cd^2 of the main
cylinder); the learner is ``agents.bptt`` (TD3's actor, trained by truncated
backpropagation through the solver). :func:`run_policy` writes a run folder like the
main job's and compares with a TD3 run folder (``experiments.drag_reduction``) and the
static sweep; :func:`run_windows` measures the gradient's norm and agreement against
the window length.

Both follow the one run protocol (``agents.runfolder``): a new run takes an absent or
empty folder, ``resume=True`` continues the folder's run (of the same command, with
the same settings) from its checkpoint or table, and every input that can be checked
(the settings, the TD3 folder, the sweep, the wake cache) is checked before anything
is computed.

The flow: the preset at ``cells_per_d`` with the flow options of every command
(``re``, ``domain``, ``immersion``, ``dt``). Without ``dt``, 0.0075 D/U at 24 cells per
D (the paper's) and elsewhere ``min(0.0075 x 24 / n, 0.8 x the stability limit)``
(``experiments.cli.default_dt``): for the commands that act (``policy``, ``windows``)
shortened so that the paper's control interval of 0.12 D/U is a whole number of steps,
as ``experiments.drag_reduction`` does (0.12/7 at 8 cells per D), and for ``static``
rounded down to three digits, as ``experiments.static_sweep`` does (0.0197 at 8), so
that each compares with its RL or sweep counterpart on the same flow. A given ``dt``
must divide the control interval for the commands that act.
"""

from __future__ import annotations

import dataclasses
import json
import math
import os
import pathlib
import time

import numpy as np

from agents import runfolder
from agents.settings import SettingsBase, SettingsError, require
from experiments import cli
from experiments.flowrl.records import read_metrics, write_rows
from experiments.flowrl.reference import sweep_reference
from jaxflow import config, files, paper, validate
from jaxflow.envs.cylinders import PRESETS

#: Mean drag is measured over t >= t_start + LATE (the main job's criterion), or over
#: the second half of an episode shorter than 2 LATE.
LATE = 5.0
#: The run folders' commands, one per subcommand of ``experiments.gradient_control``.
COMMANDS = {
    what: f"experiments.gradient_control {what}"
    for what in ("static", "policy", "windows")
}
#: The command whose run folders ``--td3`` compares with.
TD3_COMMAND = "experiments.drag_reduction"
#: Columns of a TD3 run's metrics.csv that the comparison reads.
TD3_COLUMNS = ("seed", "episode", "wall_s", "cd_late_mean")


def _err(what):
    return lambda msg: SettingsError(f"{what}{msg}")


# -- the flow -------------------------------------------------------------------------


@dataclasses.dataclass(frozen=True)
class FlowSettings(SettingsBase):
    """The flow and where control starts; shared by the three gradient commands.

    ``dt`` None: ``experiments.cli.default_dt`` (see :attr:`time_step`).
    ``eps_max``: the largest rotation rate asked for (at most the flow's
    ``max_rotation``, 5, against which the time step is checked).
    """

    preset: str = "paper"
    cells_per_d: int = paper.CELLS_PER_D
    re: float | None = None
    domain: tuple[float, ...] | None = None  # (length, height) in D
    immersion: str | None = None
    dt: float | None = None
    t_start: float = paper.T_START
    eps_max: float = paper.EPS_MAX

    #: Whether the command acts every control interval (then ``dt`` must divide it).
    acts = True

    def check(self) -> None:
        from jaxflow.bodies import IMMERSIONS

        validate.choice("preset", self.preset, PRESETS, error=SettingsError)
        validate.integer("cells_per_d", self.cells_per_d,
                         minimum=config.MIN_CELLS_PER_D, error=SettingsError)
        if self.re is not None:
            validate.number("re", self.re, low=0, low_open=True, error=SettingsError)
        if self.domain is not None:
            if len(self.domain) != 2:
                raise SettingsError(
                    f"domain must be (length, height), got {list(self.domain)}")
            for v in self.domain:
                validate.number("domain", v, low=0, low_open=True, error=SettingsError)
        if self.immersion is not None:
            validate.choice("immersion", self.immersion, IMMERSIONS,
                            error=SettingsError)
        if self.dt is not None:
            validate.number("dt", self.dt, low=0, low_open=True, error=SettingsError)
        validate.number("t_start", self.t_start, low=0, low_open=True,
                        error=SettingsError)
        validate.number("eps_max", self.eps_max, low=0, low_open=True,
                        error=SettingsError)
        if self.dt is not None and self.acts:
            cli.steps_per_interval(self.dt)
        flow = self.flow()
        if self.eps_max > flow.max_rotation:
            raise SettingsError(
                f"eps_max must be <= the flow's max_rotation {flow.max_rotation:g} "
                f"(the time step is checked against it), got {self.eps_max:g}")
        if round(self.t_start / flow.dt) < 1:
            raise SettingsError(
                f"t_start = {self.t_start:g} D/U is before the first time step (dt = "
                f"{flow.dt:g}): the wake is developed from rest over whole steps")

    def flow_changes(self) -> dict:
        return {"cells_per_d": self.cells_per_d, **config.option_changes(self)}

    @property
    def time_step(self) -> float:
        """``dt``, or ``experiments.cli.default_dt`` at this resolution and these flow
        options (a whole number of steps per control interval)."""
        return self.flow().dt

    def flow(self):
        """The ``FlowConfig`` (its own checks as one :class:`SettingsError` line)."""
        from jaxflow.config import PRESETS as FLOWS

        changes = {**self.flow_changes(), "dt": self.dt}
        # the control interval's whole steps for every command of the task, the
        # static ones too, so that a sweep, a static descent and a policy share a flow
        return cli.build_flow(FLOWS[self.preset], changes, interval=paper.ACTION_DT)

    @property
    def steps_per_action(self) -> int:
        return max(1, round(paper.ACTION_DT / self.time_step))


def _check_t_end(s) -> None:
    validate.number("t_end", s.t_end, error=SettingsError)
    if not s.t_end > s.t_start:
        raise SettingsError(
            f"t_end must be after t_start = {s.t_start:g}, got {s.t_end:g}")
    if s.t_end - s.t_start < paper.ACTION_DT - 1e-9:
        raise SettingsError(
            f"t_end - t_start = {s.t_end - s.t_start:g} D/U is shorter than one "
            f"control interval ({paper.ACTION_DT:g} D/U)")


def _task(s):
    from jaxflow.envs.cylinders import CylinderTask

    try:
        return CylinderTask(flow=s.flow(), steps_per_action=s.steps_per_action,
                            t_start=s.t_start, t_end=s.t_end)
    except ValueError as err:
        raise SettingsError(str(err)) from None


@dataclasses.dataclass(frozen=True)
class PolicySettings(FlowSettings):
    """``gradient_control policy``: the actor trained by truncated BPTT over windows of
    ``window`` actions, ``episodes`` episodes from the developed wake."""

    t_end: float = paper.T_END
    window: int = 16
    learning_rate: float = 1e-3
    clip_norm: float | None = None
    episodes: int = 6
    seed: int = 0

    def check(self) -> None:
        super().check()
        _check_t_end(self)
        validate.integer("window", self.window, minimum=1, error=SettingsError)
        validate.number("learning_rate", self.learning_rate, low=0, low_open=True,
                        error=SettingsError)
        if self.clip_norm is not None:
            validate.number("clip_norm", self.clip_norm, low=0, low_open=True,
                            error=SettingsError)
        validate.integer("episodes", self.episodes, minimum=1, error=SettingsError)
        validate.integer("seed", self.seed, minimum=0, error=SettingsError)

    def task(self):
        return _task(self)


@dataclasses.dataclass(frozen=True)
class WindowsSettings(FlowSettings):
    """``gradient_control windows``: the gradient at the initial actor for each window
    length in ``windows``, from ``starts`` states ``spacing`` actions apart."""

    t_end: float = paper.T_END
    seed: int = 0
    windows: tuple[int, ...] = (1, 2, 4, 8, 16, 32, 64, 128)
    starts: int = 5
    spacing: int = 40

    def check(self) -> None:
        super().check()
        _check_t_end(self)
        validate.integer("seed", self.seed, minimum=0, error=SettingsError)
        if not self.windows:
            raise SettingsError("windows must hold at least one window length")
        for k in self.windows:
            validate.integer("windows", k, minimum=1, error=SettingsError)
        self._set("windows", tuple(sorted(set(self.windows))))
        validate.integer("starts", self.starts, minimum=1, error=SettingsError)
        validate.integer("spacing", self.spacing, minimum=1, error=SettingsError)
        n = self.task().n_actions
        need = (self.starts - 1) * self.spacing + max(self.windows)
        if need > n:
            raise SettingsError(
                f"{self.starts} starts {self.spacing} actions apart and a window of "
                f"{max(self.windows)} need {need} actions; the episode from t_start = "
                f"{self.t_start:g} to t_end = {self.t_end:g} has {n}")

    def task(self):
        return _task(self)


@dataclasses.dataclass(frozen=True)
class StaticSettings(FlowSettings):
    """``gradient_control static``: projected Adam on constant (eps1, eps2) from
    (``eps1``, ``eps2``), the objective the main cylinder's mean Cd over ``t_average``
    D/U after ``t_settle`` D/U from the developed wake at ``t_start``."""

    t_settle: float = paper.T_SETTLE
    t_average: float = 10.0
    eps1: float = 0.0
    eps2: float = 0.0
    iterations: int = 15
    learning_rate: float = 1.0
    inner: int = 16  # solver steps per checkpoint of the reverse pass

    acts = False

    def check(self) -> None:
        super().check()
        validate.number("t_settle", self.t_settle, low=0, error=SettingsError)
        validate.number("t_average", self.t_average, low=0, low_open=True,
                        error=SettingsError)
        dt = self.time_step
        if round(self.t_average / dt) < 1:
            raise SettingsError(
                f"t_average = {self.t_average:g} D/U is shorter than one time step "
                f"(dt = {dt:g}): nothing to average")
        for name in ("eps1", "eps2"):
            v = getattr(self, name)
            validate.number(name, v, error=SettingsError)
            if abs(v) > self.eps_max:
                raise SettingsError(
                    f"{name} (the start of the descent) must lie in [-eps_max, eps_max]"
                    f" = [{-self.eps_max:g}, {self.eps_max:g}], got {v:g}")
        validate.integer("iterations", self.iterations, minimum=1, error=SettingsError)
        validate.number("learning_rate", self.learning_rate, low=0, low_open=True,
                        error=SettingsError)
        validate.integer("inner", self.inner, minimum=1, error=SettingsError)

    def steps(self) -> tuple[int, int]:
        """Solver steps of the settling and the averaging windows."""
        dt = self.time_step
        return int(round(self.t_settle / dt)), int(round(self.t_average / dt))


# -- what the runs read: the sweep, a TD3 run ------------------------------------------


def _numbers(row: dict) -> dict:
    return {k: int(v) if k in ("episode", "window", "seed") else float(v)
            for k, v in row.items()}


def _read_rows(path) -> list[dict]:
    rows = [_numbers(r) for r in read_metrics(path)]
    if not rows:
        raise ValueError("no rows")
    return rows


def late_start(task) -> float:
    return task.t_start + min(LATE, 0.5 * (task.t_end - task.t_start))


def late_mask(task, n: int) -> np.ndarray:
    """Steps of an ``n``-action episode that end at t >= :func:`late_start`."""
    t_end_of_action = task.t_start + task.action_dt * np.arange(1, n + 1)
    return t_end_of_action >= late_start(task) - 1e-9


def first_at(values, threshold: float) -> int | None:
    """1-based index of the first value <= threshold, or None."""
    for i, v in enumerate(values):
        if v <= threshold:
            return i + 1
    return None


def sweep_summary(flow, path=None) -> dict | None:
    """``flow_reference.sweep_reference`` with its errors as one :class:`RunError`
    line naming ``--reference`` (no summary there, another flow, an unreadable or
    incomplete summary): checked before any computing."""
    try:
        s = sweep_reference(flow, path)
        if s is not None:
            best = s["best"]
            for value in (s["cd0"], best["cd"], best["eps1"], best["eps2"]):
                float(value)
    except (ValueError, OSError, KeyError, TypeError) as err:
        text = str(err).strip().splitlines()
        text = text[0] if text else type(err).__name__
        if isinstance(err, KeyError | TypeError):
            text = f"its summary.json lacks {text} (not a sweep's summary)"
        if not text.startswith(("--reference", "static sweep")):
            text = f"--reference {path or f'runs/sweep-{flow.name}'}: {text}"
        raise runfolder.RunError(text) from None
    return s


def reference(flow, path=None) -> dict | None:
    """The static sweep of the same flow (``runs/sweep-<name>`` or ``path``): Cd0, Cd*
    and the 95 % threshold ``Cd0 - 0.95 (Cd0 - Cd*)``; None if there is none."""
    s = sweep_summary(flow, path)
    if s is None:
        return None
    cd0, best = float(s["cd0"]), float(s["best"]["cd"])
    return {"folder": s["folder"], "cd0": cd0, "cd_best": best,
            "eps_best": [s["best"]["eps1"], s["best"]["eps2"]],
            "threshold_95": cd0 - 0.95 * (cd0 - best)}


@dataclasses.dataclass(frozen=True)
class TD3Run:
    """A checked run folder of ``experiments.drag_reduction`` (read, not taken over)."""

    folder: pathlib.Path
    manifest: dict
    summary: dict
    rows: list

    @property
    def settings(self) -> dict:
        return self.manifest.get("settings") or {}


def check_td3(path, flag: str = "--td3") -> TD3Run:
    """The TD3 run folder to compare with, checked before any computing: a folder
    whose manifest names ``experiments.drag_reduction``, with a readable summary and
    a metrics table of at least one episode. Nothing in it is written."""
    if path is None or str(path).strip() == "":
        raise runfolder.RunError(
            f"{flag}: an empty path; name a run folder of {TD3_COMMAND}")
    folder = pathlib.Path(path)
    if not folder.is_dir():
        raise runfolder.RunError(f"{flag} {folder}: no such folder")
    manifest = runfolder.read_json(folder / runfolder.MANIFEST,
        what=f"{flag} {folder}: manifest")
    made_by = manifest.get("command")
    if made_by != TD3_COMMAND:
        what = (f"a run of {made_by}" if made_by else
                "a folder whose manifest names no command (made before the run "
                "protocol, or not a run folder)")
        raise runfolder.RunError(
            f"{flag} {folder}: that folder is {what}, not a run of {TD3_COMMAND}")
    summary = runfolder.read_json(folder / "summary.json",
        what=f"{flag} {folder}: summary")
    done = summary.get("episodes_done")
    if isinstance(done, bool) or not isinstance(done, int) or done < 1:
        raise runfolder.RunError(
            f"{flag} {folder}: {folder / 'summary.json'} is not a main-job summary "
            f"(episodes_done is {done!r})")
    metrics = folder / "metrics.csv"
    if not metrics.is_file():
        raise runfolder.RunError(
            f"{flag} {folder}: {metrics} is missing (no episode done)")
    try:
        rows = read_metrics(metrics)
        missing = [c for c in TD3_COLUMNS if rows and c not in rows[0]]
    except (OSError, ValueError, TypeError) as err:
        raise runfolder.RunError(f"{flag} {folder}: {metrics} is unreadable "
                            f"({type(err).__name__})") from None
    if not rows or missing:
        why = "holds no episode" if not rows else f"lacks the columns {missing}"
        raise runfolder.RunError(f"{flag} {folder}: {metrics} {why}")
    return TD3Run(folder, manifest, summary, rows)


def td3_comparison(td3: TD3Run, threshold: float | None) -> dict:
    """Per seed of a main-job run folder: the first episode whose late mean Cd is
    within 95 % (``threshold``), the wall time to it (the run's episodes are one
    vmapped program over its seeds, so a wall time is that of all its seeds, its
    evaluation included), and the last episode's Cd; the same for the deterministic
    policy evaluated after each episode where the run recorded it."""
    rows = td3.rows
    seeds = sorted({int(r["seed"]) for r in rows})
    episodes = sorted({int(r["episode"]) for r in rows})
    wall = {int(r["episode"]): float(r["wall_s"]) for r in rows}
    cumulative = np.cumsum([wall[e] for e in episodes])
    out = {"folder": str(td3.folder), "seeds": len(seeds), "episodes": len(episodes),
           "per_seed": []}

    def reached(cd: list[float], tag: str) -> dict:
        first = None if threshold is None else first_at(cd, threshold)
        return {f"first_{tag}episode_at_95": first,
                f"wall_s_to_{tag}95": (None if first is None
                                       else float(cumulative[first - 1])),
                f"final_{tag}cd_late": cd[-1]}

    for s in seeds:
        mine = [r for r in rows if int(r["seed"]) == s]
        cd = [float(r["cd_late_mean"]) for r in mine]
        entry = {"seed": s, **reached(cd, ""), "best_cd_late": min(cd)}
        # a run made before the evaluation's late window was recorded has no column
        # (or NaN in it): no deterministic figures rather than NaN ones
        ev = [float(r.get("eval_cd_late_mean", np.nan)) for r in mine]
        if not any(np.isnan(ev)):
            entry.update(reached(ev, "eval_"))
        out["per_seed"].append(entry)
    out["wall_s_per_episode_median"] = float(np.median([wall[e] for e in episodes]))
    out["settings"] = {k: td3.settings.get(k) for k in ("preset", "seeds", "episodes")}
    return out


# -- opening a run folder from Python -------------------------------------------------


def check_run_dir_arg(run_dir, what: str) -> pathlib.Path:
    """``run_dir`` of a Python call: a path (str or ``os.PathLike``), not None."""
    if run_dir is None or isinstance(run_dir, bool) or not isinstance(
        run_dir, str | os.PathLike
    ):
        raise SettingsError(
            f"{what}: run_dir must be a folder path (str or pathlib.Path), got "
            f"{type(run_dir).__name__}")
    return pathlib.Path(run_dir)


def check_flow_match(run: runfolder.Run, flow) -> None:
    """A resumed run must build the flow it was made with (a default time step that
    changed between versions would otherwise change it)."""
    stored = run.manifest.get("flow")
    now = json.loads(json.dumps(runfolder.json_value(flow.to_dict())))
    if stored is not None and stored != now:
        diff = sorted(k for k in set(stored) | set(now) if stored.get(k) != now.get(k))
        raise runfolder.RunError(
            f"--resume {run.path}: this version builds another flow from the stored "
            f"options (differing: {', '.join(diff)}); start a new run")


def check_stored(what: str, run: runfolder.Run) -> None:
    """A resumed run's files, read before anything is computed: each one a resume of
    ``what`` reads must parse (a truncated checkpoint or table is one line naming
    it)."""
    from flax import serialization

    from experiments.gradient_control import _read_static_rows

    if run.done == 0 and not run.finished:
        return
    readers = {
        "static": {"metrics.csv": _read_static_rows},
        "policy": {"checkpoint.msgpack":
                   lambda p: serialization.msgpack_restore(p.read_bytes()),
                   "metrics.csv": _read_rows, "windows.csv": _read_rows},
        "windows": {"windows_study.csv": _read_study,
                    "gradients.npz": _read_gradients},
    }[what]
    if run.finished:
        readers.pop("checkpoint.msgpack", None)
    for name, reader in readers.items():
        run.require(name, reader=reader)


def open_run(run_dir, what: str, settings, *, resume: bool, options: dict,
             total: int, unit: str, extra: dict) -> tuple[runfolder.Run, bool]:
    """A run folder for a Python call: created (absent or empty folder), or with
    ``resume`` the stored run of the same command and settings taken over. Returns the
    run and whether it was finished already."""
    command = COMMANDS[what]
    if not resume:
        run = runfolder.create(run_dir, command, settings=settings.to_dict(),
                          options=options, total=total, unit=unit, extra=extra)
        return run, False
    run = runfolder.open_resume(run_dir, command)
    runfolder.check_settings_match(run, settings.to_dict())
    if "flow" in extra:
        check_flow_match(run, settings.flow())
    check_stored(what, run)
    finished = run.finished
    run.manifest.update(runfolder.json_value(extra))
    run.state["total"] = total
    runfolder.mark_resumed(run)
    return run, finished


def _options(what: str, settings, **extra) -> dict:
    from experiments.gradient_control import options_for

    return options_for(what, settings, **extra)



def _atomic_json(path: pathlib.Path, data) -> None:
    files.atomic_write(path, json.dumps(runfolder.json_value(data), indent=2))


# -- the policy ----------------------------------------------------------------------

POLICY_FILES = ("checkpoint.msgpack", "metrics.csv", "windows.csv")


def policy_extra(settings: PolicySettings, ref, td3: TD3Run | None) -> dict:
    """What a policy run's manifest records beside its settings."""
    from agents.bptt import BPTTConfig

    task = settings.task()
    config = BPTTConfig(window=settings.window, learning_rate=settings.learning_rate,
                        clip_norm=settings.clip_norm)
    return {"flow": task.flow.to_dict(), "bptt": dataclasses.asdict(config),
            "n_actions": task.n_actions, "steps_per_action": task.steps_per_action,
            "action_dt": task.action_dt, "reference": ref,
            "td3": None if td3 is None else str(td3.folder)}


def run_policy(settings: PolicySettings, run_dir, *, td3_dir=None, reference=None,
               progress: bool = True, resume: bool = False) -> dict:
    """Train the gradient policy episode by episode into ``run_dir``.

    Writes the manifest ``config.json`` first, then ``windows.csv`` (after every
    window), ``metrics.csv``, ``traces/episode_NNN.npz`` and the checkpoint (after
    every episode), and at the end ``summary.json`` and ``gradient_policy.png``.
    ``resume=True`` continues the folder's run from its checkpoint (a finished one:
    the summary and figure are rewritten, nothing is computed). ``td3_dir`` (a run
    folder of ``experiments.drag_reduction``) and ``reference`` (a sweep folder) are
    checked before anything is computed. Returns the summary.
    """
    from jaxflow.wake import check_cache_dir

    require(settings, PolicySettings, "run_policy(): settings")
    run_dir = check_run_dir_arg(run_dir, "run_policy()")
    td3 = None if td3_dir is None else check_td3(td3_dir)
    ref = reference_of(settings, reference)
    check_cache_dir()
    run, finished = open_run(
        run_dir, "policy", settings, resume=resume,
        options=_options("policy", settings, td3=td3_dir, reference=reference),
        total=settings.episodes, unit="episodes",
        extra=policy_extra(settings, ref, td3))
    with run:
        return train_policy(run, settings, finished=finished, td3=td3, ref=ref,
                            progress=progress)


def reference_of(settings, path=None) -> dict | None:
    return reference(settings.flow(), path)


def train_policy(run: runfolder.Run, settings: PolicySettings, *, finished: bool,
                 td3: TD3Run | None, ref: dict | None, progress: bool = True) -> dict:
    """The computing of :func:`run_policy` in an opened run folder (``run.done``
    episodes done: continued from the checkpoint; ``finished``: only the summary and
    the figure are rewritten)."""
    task = settings.task()
    run_dir = run.path
    if finished:
        episodes = run.require("metrics.csv", reader=_read_rows)
        windows = run.require("windows.csv", reader=_read_rows)
        print(f"{run_dir}: the run is finished ({len(episodes)} episodes); its "
              "summary and figure are rewritten from its tables", flush=True)
    else:
        episodes, windows = _train(run, settings, task, progress)
    summary = summarise_policy(episodes, ref, td3)
    summary["settings"] = settings.to_dict()
    summary["run_dir"] = str(run_dir)
    _atomic_json(run_dir / "summary.json", summary)
    policy_figure(run_dir / "gradient_policy.png", episodes, windows, ref, td3,
                  settings)
    run.finish()
    return summary


def _train(run: runfolder.Run, settings: PolicySettings, task, progress: bool):
    import jax

    from agents import bptt as learner
    from agents import checkpoint
    from agents.bptt import BPTTConfig, init_state, make_bptt
    from jaxflow.envs.cylinders import make_cylinder_env

    run_dir = run.path
    env = make_cylinder_env(task, progress=progress)
    params = env.default_params._replace(eps_max=settings.eps_max)
    config = BPTTConfig(window=settings.window, learning_rate=settings.learning_rate,
                        clip_norm=settings.clip_norm)
    bptt = make_bptt(env, params, config, task.n_actions)
    state = init_state(bptt, jax.random.key(settings.seed))
    windows, episodes = [], []
    if run.done > 0:
        template = {**state._asdict()}
        saved = run.require(checkpoint.FILENAME,
                            reader=lambda p: checkpoint.restore(p.parent, template))
        state = type(state)(**saved)
        state = state._replace(episode=int(state.episode))
        if state.episode < run.done:
            raise runfolder.RunError(
                f"--resume {run_dir}: the manifest records {run.done} episodes done "
                f"but the checkpoint holds {state.episode}; restore it or start a new "
                "run")
        windows = [r for r in run.require("windows.csv", reader=_read_rows)
                   if r["episode"] <= state.episode]
        episodes = [r for r in run.require("metrics.csv", reader=_read_rows)
                    if r["episode"] <= state.episode]
        if [r["episode"] for r in episodes] != list(range(1, state.episode + 1)):
            raise runfolder.RunError(
                f"--resume {run_dir}: {run_dir / 'metrics.csv'} holds episodes "
                f"{[r['episode'] for r in episodes]}, the checkpoint "
                f"{state.episode}; restore it or start a new run")
    (run_dir / "traces").mkdir(exist_ok=True)
    late = late_mask(task, task.n_actions)
    per_episode = math.ceil(task.n_actions / config.window)
    bar = None
    if progress:
        from tqdm.auto import tqdm

        bar = tqdm(total=settings.episodes * per_episode,
                   initial=state.episode * per_episode, desc="gradient policy",
                   unit="window")

    def on_window(r):
        windows.append({
            "episode": r.episode, "window": r.window, "loss": r.loss,
            "grad_norm": r.grad_norm, "cd_mean": float(r.logs["cd"].mean()),
            "eps1_mean": float(r.logs["eps"][:, 0].mean()),
            "eps2_mean": float(r.logs["eps"][:, 1].mean()), "wall_s": r.wall_s,
        })
        write_rows(run_dir / "windows.csv", windows)
        if bar is not None:
            bar.update(1)
            bar.set_postfix(ep=r.episode, cd=f"{windows[-1]['cd_mean']:+.3f}",
                            eps=f"({windows[-1]['eps1_mean']:+.2f},"
                                f"{windows[-1]['eps2_mean']:+.2f})",
                            g=f"{r.grad_norm:.2g}")

    try:
        while state.episode < settings.episodes:
            t0 = time.perf_counter()
            state, results = learner.run_episode(bptt, env, params, state, on_window)
            wall = time.perf_counter() - t0
            logs = {k: np.concatenate([r.logs[k] for r in results]) for k in
                    ("cd", "cl", "eps", "reward", "action")}
            times = task.t_start + task.action_dt * np.arange(1, task.n_actions + 1)
            files.atomic_npz(run_dir / "traces" / f"episode_{state.episode:03d}.npz",
                             {"t": times, **logs})
            episodes.append({
                "episode": state.episode,
                "cd_all_mean": float(logs["cd"].mean()),
                "cd_late_mean": float(logs["cd"][late].mean()),
                "cd_late_std": float(logs["cd"][late].std()),
                "cl_late_mean": float(logs["cl"][late].mean()),
                "eps1_late_mean": float(logs["eps"][late, 0].mean()),
                "eps2_late_mean": float(logs["eps"][late, 1].mean()),
                "return": float(logs["reward"].sum()),
                "grad_norm_median": float(np.median([r.grad_norm for r in results])),
                "wall_s": wall,
            })
            write_rows(run_dir / "metrics.csv", episodes)
            checkpoint.save(run_dir, state._asdict(), {"episode": state.episode})
            run.progress(state.episode, files=POLICY_FILES)
    finally:
        if bar is not None:
            bar.close()
    return episodes, windows


def summarise_policy(episodes: list[dict], ref: dict | None,
                     td3: TD3Run | None) -> dict:
    cd = [e["cd_late_mean"] for e in episodes]
    cumulative = np.cumsum([e["wall_s"] for e in episodes])
    threshold = None if ref is None else ref["threshold_95"]
    first = None if threshold is None else first_at(cd, threshold)
    out = {
        "episodes": len(episodes),
        "final_cd_late": cd[-1],
        "best_cd_late": min(cd),
        "final_eps_late": [episodes[-1]["eps1_late_mean"],
                           episodes[-1]["eps2_late_mean"]],
        "first_episode_at_95": first,
        "wall_s_to_95": None if first is None else float(cumulative[first - 1]),
        "wall_s_per_episode_median": float(np.median([e["wall_s"] for e in episodes])),
        "reference": ref,
    }
    if ref is not None:
        out["final_fraction_of_reduction"] = (ref["cd0"] - cd[-1]) / (
            ref["cd0"] - ref["cd_best"])
    if td3 is not None:
        out["td3"] = td3_comparison(td3, threshold)
    return out


def policy_figure(path, episodes, windows, ref, td3: TD3Run | None, settings):
    from experiments.plots import pyplot

    plt = pyplot()

    fig, axes = plt.subplots(1, 3, figsize=(15, 4))
    ax = axes[0]
    ep = [e["episode"] for e in episodes]
    ax.plot(ep, [e["cd_late_mean"] for e in episodes], "o-", color="C1",
            label=f"gradient policy (k = {settings.window})")
    if td3 is not None:
        rows = td3.rows
        for i, s in enumerate(sorted({int(r["seed"]) for r in rows})):
            mine = [r for r in rows if int(r["seed"]) == s]
            ax.plot([int(r["episode"]) for r in mine],
                    [float(r["cd_late_mean"]) for r in mine], "-", color="C0",
                    lw=0.8, alpha=0.7, label="TD3 seeds" if i == 0 else None)
    if ref is not None:
        ax.axhline(ref["cd0"], color="k", ls="--", lw=1, label="Cd0 (sweep)")
        ax.axhline(ref["cd_best"], color="C3", ls="--", lw=1, label="Cd* (sweep)")
        ax.axhline(ref["threshold_95"], color="C3", ls=":", lw=1, label="95 %")
    ax.set_xlabel("episode")
    ax.set_ylabel(f"mean Cd, t ≥ {late_start(settings.task()):g}")
    ax.legend(fontsize=7)
    ax = axes[1]
    x = np.arange(1, len(windows) + 1)
    ax.plot(x, [w["eps1_mean"] for w in windows], label="ε1")
    ax.plot(x, [w["eps2_mean"] for w in windows], label="ε2")
    ax.set_xlabel("window (gradient step)")
    ax.set_ylabel("mean ε over the window")
    ax2 = ax.twinx()
    ax2.semilogy(x, [w["grad_norm"] for w in windows], color="0.6", lw=0.6)
    ax2.set_ylabel("gradient norm", color="0.5")
    ax.legend(fontsize=7)
    ax = axes[2]
    ax.plot([w["eps1_mean"] for w in windows], [w["eps2_mean"] for w in windows],
            ".-", color="C1", ms=3)
    if ref is not None:
        ax.plot(*ref["eps_best"], "r*", ms=12, label="sweep's best")
        ax.legend(fontsize=7)
    lim = 1.05 * settings.eps_max
    ax.set_xlim(-lim, lim)
    ax.set_ylim(-lim, lim)
    ax.set_xlabel("ε1")
    ax.set_ylabel("ε2")
    ax.set_title("path of the window means")
    fig.suptitle(f"closed-loop policy by gradient, {settings.preset}")
    fig.savefig(path, dpi=120, bbox_inches="tight")
    plt.close(fig)
    return path


# -- the gradient against the window length -------------------------------------------

WINDOWS_FILES = ("windows_study.csv", "gradients.npz")


def windows_extra(settings: WindowsSettings) -> dict:
    task = settings.task()
    return {"flow": task.flow.to_dict(), "n_actions": task.n_actions,
            "steps_per_action": task.steps_per_action, "action_dt": task.action_dt}


def run_windows(settings: WindowsSettings, run_dir, *, progress: bool = True,
                resume: bool = False) -> list[dict]:
    """The gradient of the window objective for each window length, at the initial
    actor, from ``settings.starts`` states ``settings.spacing`` actions apart along
    the initial policy's own trajectory from the developed wake.

    Writes the manifest first, then ``windows_study.csv`` and ``gradients.npz`` after
    every window length (``resume=True`` continues with the lengths not yet done),
    and at the end ``summary.json`` and ``gradient_norms.png``; returns the rows."""
    from jaxflow.wake import check_cache_dir

    require(settings, WindowsSettings, "run_windows(): settings")
    run_dir = check_run_dir_arg(run_dir, "run_windows()")
    check_cache_dir()
    run, finished = open_run(
        run_dir, "windows", settings, resume=resume,
        options=_options("windows", settings), total=len(settings.windows),
        unit="windows", extra=windows_extra(settings))
    with run:
        return study_windows(run, settings, finished=finished, progress=progress)


def _read_study(path) -> list[dict]:
    import csv

    with open(path) as f:
        rows = [{k: (int(v) if k == "window" else v == "True" if k == "finite"
                     else float(v)) for k, v in r.items()} for r in csv.DictReader(f)]
    if not rows:
        raise ValueError("no rows")
    return rows


def _read_gradients(path) -> dict:
    with np.load(path) as data:
        return {int(name[1:]): np.asarray(data[name]) for name in data.files}


def study_windows(run: runfolder.Run, settings: WindowsSettings, *, finished: bool,
                  progress: bool = True) -> list[dict]:
    """The computing of :func:`run_windows` in an opened run folder."""
    run_dir = run.path
    task = settings.task()
    windows = list(settings.windows)
    rows, grads = [], {}
    if finished or run.done > 0:
        rows = run.require("windows_study.csv", reader=_read_study)
        grads = run.require("gradients.npz", reader=_read_gradients)
        done = [r["window"] for r in rows]
        if done != windows[: len(done)] or any(k not in grads for k in done):
            raise runfolder.RunError(
                f"--resume {run_dir}: windows_study.csv holds the windows {done} and "
                f"gradients.npz {sorted(grads)}, not the first of {windows}; restore "
                "them or start a new run")
        for r in rows:
            r.pop("cosine_to_longest", None)
    if finished:
        print(f"{run_dir}: the study is finished ({len(rows)} windows); its summary "
              "and figure are rewritten from its table", flush=True)
    elif len(rows) < len(windows):
        _gradients(run, settings, task, windows, rows, grads, progress)
    # The bias of a short window: how far its gradient turns from the longest one's.
    from agents.bptt import cosine_to

    longest = grads[max(windows)]
    for row in rows:
        row["cosine_to_longest"] = cosine_to(grads[row["window"]], longest)
    write_rows(run_dir / "windows_study.csv", rows)
    _atomic_json(run_dir / "summary.json", {
        "settings": settings.to_dict(), "starts": settings.starts,
        "spacing": settings.spacing, "rows": rows, "run_dir": str(run_dir)})
    windows_figure(run_dir / "gradient_norms.png", rows, settings)
    run.finish()
    return rows


def _gradients(run, settings, task, windows, rows, grads, progress):
    import jax

    from agents.bptt import BPTTConfig, init_state, make_bptt, window_gradients
    from jaxflow.envs.cylinders import make_cylinder_env

    env = make_cylinder_env(task, progress=progress)
    params = env.default_params._replace(eps_max=settings.eps_max)

    def bptt_for(k):
        return make_bptt(env, params, BPTTConfig(window=k), task.n_actions)

    base = bptt_for(1)
    actor = init_state(base, jax.random.key(settings.seed)).params
    step = jax.jit(lambda s, o, key: env.step(key, s, base.act(actor, o), params)[:2])
    key = jax.random.key(settings.seed + 1)
    obs, s = env.reset(key, params)
    points = []
    for j in range((settings.starts - 1) * settings.spacing + 1):
        if j % settings.spacing == 0:
            points.append((s, obs))
        obs, s = step(s, obs, jax.random.fold_in(key, j))
    for k in windows[len(rows):]:
        t0 = time.perf_counter()
        row = window_gradients(bptt_for, actor, points, [k], key, keep=grads)[0]
        row["window_t"] = k * task.action_dt
        rows.append(row)
        files.atomic_npz(run.path / "gradients.npz",
                         {f"k{w}": g for w, g in grads.items()})
        write_rows(run.path / "windows_study.csv", rows)
        run.progress(len(rows), files=WINDOWS_FILES)
        if progress:
            print(f"k = {k:4d} ({k * task.action_dt:5.2f} D/U): gradient norm median "
                  f"{row['norm_median']:.3g} [{row['norm_min']:.3g}, "
                  f"{row['norm_max']:.3g}], snr {row['snr']:.2f}, cosine "
                  f"{row['cosine_mean']:+.2f}, {row['wall_s']:.1f} s per gradient "
                  f"({time.perf_counter() - t0:.0f} s)", flush=True)


def windows_figure(path, rows, settings):
    from experiments.plots import pyplot

    plt = pyplot()

    k = [r["window"] for r in rows]
    fig, ax = plt.subplots(figsize=(6, 4))
    ax.loglog(k, [r["norm_median"] for r in rows], "o-", label="median norm")
    ax.fill_between(k, [r["norm_min"] for r in rows], [r["norm_max"] for r in rows],
                    alpha=0.25, label="min–max over starts")
    ax.set_xlabel("window k (actions)")
    ax.set_ylabel("|dJ/dθ|")
    ax2 = ax.twinx()
    ax2.semilogx(k, [r["cosine_mean"] for r in rows], "s--", color="C3",
                 label="between starts")
    ax2.semilogx(k, [r["cosine_to_longest"] for r in rows], "^:", color="C2",
                 label=f"to k = {max(k)}, same start")
    ax2.set_ylabel("mean cosine")
    ax2.legend(fontsize=7, loc="lower right")
    ax2.set_ylim(-1, 1)
    ax.legend(fontsize=7, loc="upper left")
    ax.set_title(f"gradient of the window objective, {settings.preset}")
    fig.savefig(path, dpi=120, bbox_inches="tight")
    plt.close(fig)
    return path
