"""The main job of Fan et al. (arXiv 2003.03419), one study per preset
(``main-paper``, ``main-published_code``): one run of ``experiments.drag_reduction``
with the deterministic policy evaluated after every episode, against the study's
sweep; its tables of the late-window Cd per episode and seed and the first episode at
95 % of the best static reduction."""

from __future__ import annotations

import functools
import pathlib

from experiments.studies.common import (
    Part,
    Study,
    cell,
    per_episode,
    size,
    summary,
    sweep_of,
    table,
)


def study(preset: str) -> Study:
    return Study(
        f"main-{preset}",
        f"the main job, preset {preset}",
        functools.partial(parts, preset),
        tables,
    )


def parts(preset: str, small: bool, folder: pathlib.Path) -> list[Part]:
    s = size(small)
    argv = [
        "--preset",
        preset,
        "--seeds",
        str(s.seeds),
        "--episodes",
        str(s.episodes),
        "--eval-every",
        "1",
        *s.flow,
        *s.episode,
        *sweep_of(folder, preset),
    ]
    return [Part("td3", "experiments.drag_reduction", tuple(argv))]


def study_source(source: str | None) -> str:
    """``sweep /any/where/sweep-paper/sweep`` -> ``sweep DIR/sweep-paper/sweep``: the
    study's sweep named inside the study folder, wherever the run was made."""
    if not source:
        return "static sweep"
    kind, _, where = source.partition(" ")
    path = pathlib.PurePath(where)
    if kind == "sweep" and path.parent.name.startswith("sweep-"):
        return f"sweep DIR/{path.parent.name}/{path.name}"
    return source


def tables(folder: pathlib.Path, parts: list[Part]) -> str:
    s = summary(folder / parts[0].name)
    n_seeds = len(s["final_cd_late_per_seed"])
    header = ["episode", *(f"seed {k}" for k in range(n_seeds))]
    ref = s.get("reference") or {}
    text = ""
    if ref:
        text += (
            f"Reference ({study_source(ref.get('source'))}): Cd0 "
            f"{cell(ref.get('cd0'))}, Cd* {cell(ref.get('cd_star'))}; 95 % of the "
            f"best reduction is Cd ≤ {cell(ref.get('target_cd_95'))}.\n\n"
        )
    text += "Training episodes, late-window mean Cd (t ≥ t_start + 5):\n\n"
    text += table(header, per_episode(s, "cd_late_mean"))
    if s.get("eval_cd_late_mean"):
        text += "\nDeterministic policy after each episode, late-window mean Cd:\n\n"
        text += table(header, per_episode(s, "eval_cd_late_mean"))
    if ref:
        rows = [
            ["training", *ref.get("first_episode_reaching_95", [])],
            ["deterministic", *ref.get("first_eval_episode_reaching_95", [])],
        ]
        text += "\nFirst episode at 95 % of the best static reduction:\n\n"
        text += table(["", *(f"seed {k}" for k in range(n_seeds))], rows)
    return text
