"""The static optimum by the solver's gradient, ``gradient-static``: one run of
``experiments.gradient_control static`` per preset, against the study's sweep (the
13 x 13 map of Fan et al., arXiv 2003.03419, Fig. 2); its table of the point, its Cd
and its cost in solver-step equivalents beside the sweep's best point and cost."""

from __future__ import annotations

import pathlib

from experiments.studies.common import Part, Study, size, summary, sweep_of, table


def parts(small, folder):
    s = size(small)
    iterations = ("--iterations", "3" if small else "12")
    window = s.sweep_window
    return [
        Part(
            f"static-{preset}",
            "experiments.gradient_control",
            (
                "static",
                "--preset",
                preset,
                *iterations,
                *s.flow,
                *window,
                *sweep_of(folder, preset),
            ),
        )
        for preset in ("paper", "published_code")
    ]


def tables(folder: pathlib.Path, parts: list[Part]) -> str:
    rows = []
    for part in parts:
        s = summary(folder / part.name)
        sweep = s.get("sweep") or {}
        best = sweep.get("best") or {}
        rows.append(
            [
                part.name.removeprefix("static-"),
                f"({s['point'][0]:+.2f}, {s['point'][1]:+.2f})",
                s["cd"],
                s["iterations"],
                f"{s['solver_step_equivalents']:.0f}",
                None if not best else f"({best['eps1']:+g}, {best['eps2']:+g})",
                best.get("cd"),
                sweep.get("solver_steps"),
            ]
        )
    return table(
        [
            "preset",
            "gradient: point",
            "Cd",
            "iterations",
            "solver-step equivalents",
            "sweep: best point",
            "Cd",
            "solver steps",
        ],
        rows,
    )


STUDY = Study(
    "gradient-static",
    "the static optimum by the solver's gradient, both presets",
    parts,
    tables,
)
