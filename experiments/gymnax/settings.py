"""The options of a TD3 run on a gymnax environment, checked before anything is
computed, and the two protocols' defaults.

* ``online``: the usual TD3 schedule for such tasks; uniform random actions for a few
  warm-up episodes, then one critic update per environment step, lr 3e-4, batch 256.
* ``episodic``: the protocol of Fan et al. (arXiv 2003.03419, Sec. 2.2): a whole
  episode acted, then 1000 critic updates; lr 1e-4, batch 512.
"""

from __future__ import annotations

import dataclasses

from agents.settings import SettingsBase, SettingsError
from jaxflow import paper, validate

#: The command whose run folders these are (the manifest names it; a resume checks it).
COMMAND = "experiments.td3_gymnax"
PROTOCOLS = {
    # protocol: (learning rate, batch, updates per episode or None = one per step)
    "online": {"lr": 3e-4, "batch": 256, "warmup_episodes": 5, "updates": None},
    "episodic": {
        "lr": paper.LEARNING_RATE,
        "batch": paper.BATCH_SIZE,
        "warmup_episodes": 0,
        "updates": paper.UPDATES_PER_EPISODE,
    },
}
#: The gymnax 1.0 environments with a box action space (TD3 acts in a box; the
#: others, CartPole, MinAtar, bsuite, ..., have discrete actions).
ENVS = (
    "Pendulum-v1",
    "MountainCarContinuous-v0",
    "PointRobot-misc",
    "Reacher-misc",
    "Swimmer-misc",
)


@dataclasses.dataclass(frozen=True)
class GymnaxSettings(SettingsBase):
    """Every option of a run; None: the protocol's default (``PROTOCOLS``), the
    environment's episode length (``max_steps``), every step of the run
    (``capacity``, at most 10^6)."""

    env: str = "Pendulum-v1"
    protocol: str = "online"
    seeds: int = 5
    seed: int = 0
    episodes: int = 50
    lr: float | None = None
    batch: int | None = None
    hidden: tuple[int, ...] = paper.HIDDEN
    warmup_episodes: int | None = None
    updates: int | None = None
    gamma: float = paper.GAMMA
    tau: float = paper.TAU
    explore_std: float = paper.EXPLORE_STD
    target_noise: float = paper.TARGET_NOISE
    noise_clip: float = paper.NOISE_CLIP
    capacity: int | None = None
    eval_every: int = 5
    eval_episodes: int = 10
    max_steps: int | None = None

    def check(self) -> None:
        validate.choice("env", self.env, ENVS, error=SettingsError)
        validate.choice("protocol", self.protocol, tuple(PROTOCOLS),
                        error=SettingsError)
        for name in ("seeds", "episodes", "eval_every", "eval_episodes"):
            validate.integer(name, getattr(self, name), minimum=1, error=SettingsError)
        for name in ("batch", "updates", "capacity", "max_steps"):
            if getattr(self, name) is not None:
                validate.integer(name, getattr(self, name), minimum=1,
                                 error=SettingsError)
        validate.integer("seed", self.seed, minimum=0, error=SettingsError)
        if self.warmup_episodes is not None:
            validate.integer("warmup_episodes", self.warmup_episodes, minimum=0,
                             error=SettingsError)
        if not self.hidden or any(w < 1 for w in self.hidden):
            raise SettingsError(
                f"hidden must be one or more layer sizes >= 1, got {list(self.hidden)}")
        if self.lr is not None:
            validate.number("lr", self.lr, low=0, low_open=True, error=SettingsError)
        validate.number("gamma", self.gamma, low=0, high=1, error=SettingsError)
        validate.number("tau", self.tau, low=0, low_open=True, high=1,
                        error=SettingsError)
        for name in ("explore_std", "target_noise", "noise_clip"):
            validate.number(name, getattr(self, name), low=0, error=SettingsError)
        if self.protocol == "online" and self.updates is not None:
            raise SettingsError(
                "updates is an option of the episodic protocol (online: one update "
                f"per environment step), got {self.updates}")

    def resolved(self, horizon: int) -> dict:
        """The protocol's defaults filled in for episodes of ``horizon`` steps, and
        the run's own checks: a batch the buffer can never hold is refused."""
        proto = PROTOCOLS[self.protocol]
        s = {
            "env": self.env,
            "protocol": self.protocol,
            "seeds": self.seeds,
            "seed": self.seed,
            "episodes": self.episodes,
            "lr": proto["lr"] if self.lr is None else self.lr,
            "batch": proto["batch"] if self.batch is None else self.batch,
            "warmup_episodes": (proto["warmup_episodes"] if self.warmup_episodes
                                is None else self.warmup_episodes),
            "updates": proto["updates"] if self.updates is None else self.updates,
            "hidden": list(self.hidden),
            "eval_every": self.eval_every,
            "eval_episodes": self.eval_episodes,
            "horizon": int(horizon),
        }
        transitions = self.episodes * s["horizon"]
        if s["batch"] > transitions:
            raise SettingsError(
                f"batch {s['batch']} is more than the {transitions} transitions the "
                f"run ever stores per seed ({self.episodes} episodes x {s['horizon']} "
                "steps): no update would ever run; lower --batch or run more episodes")
        capacity = self.capacity or min(10**6, transitions)
        if s["batch"] > capacity:
            raise SettingsError(
                f"batch {s['batch']} is more than the replay buffer's capacity "
                f"{capacity}: it can never hold one batch")
        s["capacity"] = capacity
        return s
