"""The tank study of Fan et al. (arXiv 2003.03419), Sec. 4, against the emulator,
``tank-emulator``: one run of ``experiments.tank_study`` (cases I-III and power) on
``python -m jaxflow.tank`` in lockstep with sensor noise; its table of each task's
first and last episodes and the first episode at 95 % per seed."""

from __future__ import annotations

import pathlib

from agents import runfolder
from experiments.studies.common import Part, Study, size, table


def parts(small, _folder):
    s = size(small)
    learn = ("--seeds", str(s.seeds), "--episodes", "2" if small else "20")
    if small:
        learn += ("--updates", "20", "--batch", "64", "--hidden", "32", "32")
    tank = ("--lockstep", "--sensor-noise", "1.0")
    if small:
        tank += ("--tow-s", "6", "--still-s", "1")
    return [Part("study", "experiments.tank_study", learn, tank=tank)]


def tables(folder: pathlib.Path, parts: list[Part]) -> str:
    study = runfolder.read_json(folder / parts[0].name / "study.json", what="study")
    rows = []
    for r in study["rows"]:
        first = r.get("first_episode_reaching_95")
        rows.append(
            [
                r["task"],
                r["quantity"],
                f"{r['first_mean']:.3f} ± {r['first_std']:.3f}".replace("-", "−"),
                f"{r['last_mean']:.3f} ± {r['last_std']:.3f}".replace("-", "−"),
                "–"
                if not first
                else ", ".join("–" if f is None else str(f) for f in first),
            ]
        )
    return table(
        [
            "task",
            "quantity",
            "first episode (mean ± std over seeds)",
            "last episode",
            "first episode at 95 %, per seed",
        ],
        rows,
    )


STUDY = Study(
    "tank-emulator",
    "the tank study (cases I–III, power) against the emulator in lockstep",
    parts,
    tables,
)
