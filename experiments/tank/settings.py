"""What a tank run computes and how it reaches the tank (Fan et al. 2020, §2.1 and
§3.2): :class:`TankSettings` (stored in the run's manifest, compared on
``--resume``), :class:`TankLink` (free to change on ``--resume``), the figures'
view of a tank run, and the reference points of its figures.
"""

from __future__ import annotations

import dataclasses
import pathlib

import numpy as np

from agents.settings import SettingsBase, SettingsError
from jaxflow import paper, validate
from jaxflow.envs.cylinders import CASES
from jaxflow.tank import surrogate as ts

TASKS = ("drag", "power")


REFERENCES = ("paper", "surrogate")


#: The paper's tank results (Fan et al., Sec. 4): Cd0 at rest, best static Cd*.
PAPER_TANK = {"cd0": paper.TANK_CD0, "cd_star": paper.TANK_CD_STAR}


def _check(fn, *args, **kwargs):
    return fn(*args, **kwargs, error=SettingsError)


@dataclasses.dataclass(frozen=True)
class TankLearning(SettingsBase):
    """The TD3 options every tank run and the tank study share (Fan et al., §2.3;
    the defaults are :mod:`jaxflow.paper`'s): episodes (tows) per seed, seeds one
    after another, the base seed, the deterministic tows, the updates per episode,
    the learning rate, the batch and the hidden widths."""

    episodes: int = 10
    seeds: int = 1
    seed: int = 0
    eval_every: int | None = None
    updates: int = paper.UPDATES_PER_EPISODE
    learning_rate: float = paper.LEARNING_RATE
    batch_size: int = paper.BATCH_SIZE
    hidden: tuple[int, ...] = paper.HIDDEN


@dataclasses.dataclass(frozen=True)
class TankSettings(TankLearning):
    """What a tank training run computes (frozen; stored in the run's config.json,
    compared on ``--resume``).

    Defaults: case I (the paper's headline tank case), 10 episodes, the paper's TD3
    (2 x 256, lr 1e-4, batch 512, 1000 updates, N(0, 0.1^2), 0.01^2 for power).
    ``explore_std = None`` means 0.1 (drag) or 0.01 (power); ``cd0 = None`` (power)
    measures Cd0 with a still tow.
    """

    case: str = "I"
    task: str = "drag"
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
    """What the main job's figures (``experiments.flowrl.figures``) read of a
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


#: (case, task) in the order they run, and each one's folder in the study.
STUDY_TASKS = (("I", "drag"), ("II", "drag"), ("III", "drag"), ("I", "power"))


def study_folder(out: pathlib.Path, case: str, task: str) -> pathlib.Path:
    return pathlib.Path(out) / ("power" if task == "power" else f"case-{case}")


@dataclasses.dataclass(frozen=True)
class TankStudySettings(TankLearning):
    """The settings every task of the study shares (each task's own run folder
    stores its full ``TankSettings``): 12 tows per seed, 5 seeds, the surrogate's
    reference."""

    episodes: int = 12
    seeds: int = 5
    reference: str = "surrogate"

    def check(self) -> None:
        self.task_settings("I", "drag")  # TankSettings checks every field

    def task_settings(self, case: str, task: str):
        return TankSettings(case=case, task=task, **dataclasses.asdict(self))
