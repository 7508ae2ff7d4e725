"""The Kalman ablation of Fan et al. (arXiv 2003.03419), ``ablation``: cases I, II,
III of ``experiments.drag_reduction`` under sensor noise (σ = 3.32), and three runs
testing why the filter did not help in simulation (case I's estimate from the first
observation; cases I and II at σ = 10); its table of the true late-window Cd per
episode, the first episode at 95 % and the last episode's Cd per seed."""

from __future__ import annotations

import pathlib

from experiments.studies.common import (
    Part,
    Study,
    cell,
    mean_std,
    size,
    summary,
    sweep_of,
    table,
)


def parts(small, folder):
    s = size(small)
    noise = "3.32"
    common = (
        "--preset",
        "paper",
        "--seeds",
        str(s.seeds),
        "--episodes",
        str(s.episodes),
        "--sensor-noise",
        noise,
        *s.flow,
        *s.episode,
    )
    ref = sweep_of(folder, "paper")
    parts = [
        Part(f"case-{c}", "experiments.drag_reduction", ("--case", c, *common, *ref))
        for c in ("I", "II", "III")
    ]
    # The two suspected reasons the filter did not help in simulation, tested by
    # runs: its restart from x0 = 0 every episode (case I started from the first
    # observation), and its lag on a task whose optimum is a constant action (a
    # noise level at which the noise costs more than the lag: cases I and II there).
    loud = tuple("10" if a == noise else a for a in common)
    parts += [
        Part(
            "case-I-first-observation",
            "experiments.drag_reduction",
            ("--case", "I", "--filter-start", "first-observation", *common, *ref),
        ),
        Part(
            "case-I-noise-10",
            "experiments.drag_reduction",
            ("--case", "I", *loud, *ref),
        ),
        Part(
            "case-II-noise-10",
            "experiments.drag_reduction",
            ("--case", "II", *loud, *ref),
        ),
    ]
    return parts


def tables(folder: pathlib.Path, parts: list[Part]) -> str:
    def per_seed(firsts) -> str:
        return ", ".join("–" if f is None else str(f) for f in firsts or [])

    rows = []
    for part in parts:
        s = summary(folder / part.name)
        settings = s.get("settings") or {}
        ref = s.get("reference") or {}
        kalman = settings.get("filter") == "kalman"
        start = settings.get("filter_start")
        rows.append(
            [
                part.name.removeprefix("case-"),
                cell(settings.get("sensor_noise")),
                # the case-I run that starts its estimate from the first observation
                # reads apart from case I only here
                (
                    "Kalman from the first observation"
                    if kalman and start == "first-observation"
                    else "Kalman from x0 = 0"
                    if kalman
                    else "none"
                ),
                *(mean_std(r) for r in s["cd_late_mean"]),
                per_seed(ref.get("first_episode_reaching_95")),
                # a mean over seeds hides a split into learned and not learned
                ", ".join(cell(c) for c in s.get("final_cd_late_per_seed") or []),
            ]
        )
    n = max(len(r) for r in rows) - 5
    return (
        "True (noise-free) late-window mean Cd per training episode, mean ± std over "
        "seeds; per seed, seed 0 first, the first training episode at 95 % of the "
        "best static reduction and the last episode's Cd:\n\n"
        + table(
            [
                "case",
                "sensor noise σ",
                "filter",
                *(f"ep. {e + 1}" for e in range(n)),
                "first episode at 95 %",
                "last episode's Cd",
            ],
            rows,
        )
    )


STUDY = Study("ablation", "cases I, II, III under sensor noise", parts, tables)
