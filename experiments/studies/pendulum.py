"""TD3 on gymnax's Pendulum-v1, ``pendulum``: one run of ``experiments.td3_gymnax``,
the check that the TD3 of Fan et al. (arXiv 2003.03419) learns a standard task; its
table of the final deterministic return per seed."""

from __future__ import annotations

import pathlib

from experiments.studies.common import Part, Study, size, summary, table


def parts(small, _folder):
    s = size(small)
    return [
        Part(
            "td3",
            "experiments.td3_gymnax",
            (
                "--env",
                "Pendulum-v1",
                "--seeds",
                str(s.seeds),
                *s.pendulum,
            ),
        )
    ]


def tables(folder: pathlib.Path, parts: list[Part]) -> str:
    s = summary(folder / parts[0].name)
    final = s["final_eval_per_seed"]
    text = table(
        ["", "mean ± std", *(f"seed {k}" for k in range(len(final)))],
        [
            [
                "final deterministic return",
                f"{s['final_eval_mean']:.1f} ± {s['final_eval_std']:.1f}".replace(
                    "-", "−"
                ),
                *(f"{x:.1f}".replace("-", "−") for x in final),
            ]
        ],
    )
    return text


STUDY = Study("pendulum", "TD3 on gymnax Pendulum-v1", parts, tables)
