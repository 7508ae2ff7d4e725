"""The progress bar of a flow-control run: tqdm over one seed's actions (the seeds
act at once), training episodes' and evaluations', naming the phase (compiling,
acting, updates, evaluation) and the latest Cd, Cl; a line per finished episode.
``experiments.flowrl.training`` re-exports it (as ``_ProgressBar`` too).
"""

from __future__ import annotations

from typing import TYPE_CHECKING

import numpy as np

if TYPE_CHECKING:
    from experiments.flowrl.experiment import Experiment
    from experiments.flowrl.settings import Settings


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


class ProgressBar:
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
