"""The action path of the tank's agent: a measured state in, an action out.

Fan et al. (arXiv 2003.03419, Sec. 2.3 and 4): at every control tick (10 Hz) the
measured ``(Cl, Cd)`` (a voltage episode's less its tare) is filtered, the actor
answers the two cylinders' rotation rates (with N(0, explore_std^2) noise when
exploring), and the step goes to the episode's record. The observation is the
filtered ``(Cd, Cl)``, the order of the project's simulated task
(``CylinderTask.obs_order = "cd_cl"``).
"""

from __future__ import annotations

import logging

import jax
import jax.numpy as jnp
import numpy as np

from agents.tank.config import ServeConfig
from agents.tank.episode import MODES, Episode
from agents.tank.ownership import Ownership
from agents.tank.programs import Programs
from agents.tank.refusal import Refused
from agents.tank.state import AgentState
from agents.tank.training import Trainer
from jaxflow import filters
from jaxflow.tank import protocol

log = logging.getLogger("agents.serve")


class Actor:
    """The per-step work of one agent over its ``state``: ``config``'s filter and
    exploration, ``programs``' jitted policy step; ``owners`` guards the episodes,
    ``trainer`` is waited for outside one."""

    def __init__(
        self,
        config: ServeConfig,
        programs: Programs,
        state: AgentState,
        owners: Ownership,
        trainer: Trainer,
    ):
        self.config = config
        self._state, self._owners, self._trainer = state, owners, trainer
        self._policy_step = programs.policy_step
        self._kalman = config.kalman_params()
        # On the device once, so a request transfers none of these constants.
        self._constants = jax.device_put((config.td3_params(), self._kalman))

    def warm_up(self) -> None:
        """Compile the per-step programs (stochastic and deterministic)."""
        kf = filters.init(self._kalman, 2)
        z = jnp.zeros(2, jnp.float32)
        state = self._state
        for stochastic in (True, False):
            out = self._policy_step(
                state.params, kf, z, state.key, *self._constants, stochastic
            )
            np.asarray(out[2])

    def start_episode(self, owner: str, mode: str, tare: np.ndarray | None) -> int:
        """A new episode of ``owner`` (``TankAgent.start_episode``); its number."""
        if mode not in MODES:
            raise ValueError(f"mode must be one of {MODES}, got {mode!r}")
        if (tare is None) != (mode == "string"):
            raise ValueError(
                "a voltage episode takes a tare (Cl, Cd); a string one none"
            )
        self._trainer.settle()
        state = self._state
        with state.lock:
            self._owners.check_takeover(state.record, "start_episode", owner)
            old = state.record
            if old is not None and not old.trained and old.steps:
                log.info(
                    "discarding the untrained record of episode %d (%d steps)",
                    old.number,
                    old.steps,
                )
            if old is not None and old.owner != owner:
                # Info, as the rest: the server's log shows it; a library user (a
                # benchmark alternating clients) is not warned of its own doing.
                log.info(
                    "episode %d of %s ends: %s starts one", old.number, old.owner, owner
                )
            state.record = Episode(
                number=state.episode + 1,
                owner=owner,
                mode=mode,
                tare=None if tare is None else np.asarray(tare, np.float64),
                kf=filters.init(self._kalman, 2),
            )
            number = state.record.number
        if tare is None:
            log.info("episode %d started by %s (string states)", number, owner)
        else:
            log.info(
                "episode %d started by %s, tare Cl %.4f Cd %.4f",
                number,
                owner,
                tare[0],
                tare[1],
            )
        return number

    def act(self, cl_cd, stochastic: bool, mode: str, caller: str) -> np.ndarray:
        """The action for the measured ``(Cl, Cd)`` (``TankAgent.act``)."""
        self._trainer.report_error()
        with self._state.lock:
            rec = self._state.record
            if rec is not None and not rec.trained:
                return self._step(rec, cl_cd, stochastic, mode, caller)
            if stochastic:
                raise Refused(
                    protocol.WRONG_STATE,
                    f"{self._trainer.state_words()}; call start_episode first",
                )
        # Outside an episode, out of the lock: the policy may be training.
        self._trainer.settle()
        return self._policy_only(cl_cd)

    def _step(
        self, rec: Episode, cl_cd, stochastic: bool, mode: str, caller: str
    ) -> np.ndarray:
        """One step of the running episode ``rec`` (under the lock)."""
        kind = "stochastic" if stochastic else "deterministic"
        self._owners.check(rec, f"request_{kind}_action", caller)
        if mode != rec.mode:
            how = "a voltage tare" if rec.mode == "voltage" else "-1"
            fix = "-1" if mode == "string" else "the tare voltages"
            raise Refused(
                protocol.WRONG_STATE,
                f"this episode was started for {rec.mode} states (with {how}), "
                f"but got a {mode} payload; start the episode with {fix}",
            )
        cl, cd = (float(x) for x in cl_cd)
        if rec.tare is not None:
            where = "the voltages (check the calibration)"
            cl = protocol.check_coefficient(cl - rec.tare[0], "Cl", where)
            cd = protocol.check_coefficient(cd - rec.tare[1], "Cd", where)
        z = np.asarray([cd, cl], np.float32)  # the agent's order: (Cd, Cl)
        state = self._state
        kf, key, out = self._policy_step(
            state.params, rec.kf, z, state.key, *self._constants, stochastic
        )
        out = self.checked(np.asarray(out), cd, cl)
        obs, action = out[:2], out[2:]
        rec.kf, state.key = kf, key
        rec.unfiltered.append(z)
        rec.filtered.append(obs)
        rec.actions.append(action)
        if self.config.verbose:
            log.info(
                "step %d: Cd %.4f Cl %.4f -> action %s",
                rec.steps,
                obs[0],
                obs[1],
                np.array2string(action, precision=3),
            )
        return action

    def _policy_only(self, cl_cd) -> np.ndarray:
        cl, cd = (float(x) for x in cl_cd)
        z = np.asarray([cd, cl], np.float32)
        state = self._state
        with state.lock:
            _, _, out = self._policy_step(
                state.params,
                filters.init(self._kalman, 2),
                z,
                state.key,
                *self._constants,
                False,
            )
        return self.checked(np.asarray(out), cd, cl)[2:]

    @staticmethod
    def checked(out: np.ndarray, cd: float, cl: float) -> np.ndarray:
        if not np.isfinite(out).all():
            raise Refused(
                protocol.INTERNAL,
                f"the policy gave a non-finite action {out[2:].tolist()} for the "
                f"state (Cd, Cl) = ({cd!r}, {cl!r}); stop the motors and restore a "
                "checkpoint",
            )
        return out
