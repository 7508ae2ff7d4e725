"""Power gain of Fan et al. (arXiv 2003.03419), ``power-paper``: one run of
``experiments.power_gain`` (preset paper) against the study's sweep; its table of the
late-window η per episode and seed, beside the best static η and, on the sweep's Cd0,
the last episode's η against the static curve's."""

from __future__ import annotations

import pathlib

from agents import runfolder
from experiments.studies.common import (
    Part,
    Study,
    cell,
    mean_std,
    per_episode,
    size,
    summary,
    sweep_of,
    table,
)


def parts(small, folder):
    s = size(small)
    argv = [
        "--preset",
        "paper",
        "--seeds",
        str(s.seeds),
        "--episodes",
        str(s.episodes),
        *s.flow,
        *s.episode,
        *sweep_of(folder, "paper"),
    ]
    return [Part("td3", "experiments.power_gain", tuple(argv))]


def tables(folder: pathlib.Path, parts: list[Part]) -> str:
    s = summary(folder / parts[0].name)
    n_seeds = len(s["final_cd_late_per_seed"])
    text = "Late-window mean η per training episode:\n\n"
    text += table(
        ["episode", *(f"seed {k}" for k in range(n_seeds))],
        per_episode(s, "eta_late_mean"),
    )
    static = s.get("static_eta_max")
    if static:
        text += (
            f"\nBest static η along ε2 = −ε1: {cell(static.get('eta'))} at ε2 = "
            f"{static['eps2']:.2f}.\n"
        )
    sweep = folder.parent / "sweep-paper" / "sweep" / "summary.json"
    if not sweep.is_file():
        return text
    sweep = runfolder.read_json(sweep, what="summary")
    curve = sweep.get("eta_curve") or {}  # in the sweep-paper block too
    if sweep.get("cd0") is None or not curve.get("eps2"):  # no eps = 0 in the grid
        return text
    # eta's Cd0 is the run's own (at rest, from the developed wake), the curve's the
    # sweep's: the last episode's eta on the sweep's Cd0 compares like for like
    shift = sweep["cd0"] - s["cd0"]
    last = [e + shift for e in s["eta_late_mean"][-1]]
    eps2 = s["eps2_late_mean"][-1]
    text += (
        f"\nCd0 in the reward: {cell(s['cd0'])} (the run's own, control cylinders at "
        f"rest); the curve's: {cell(sweep['cd0'])}. On the sweep's Cd0 the last "
        f"episode's η is {mean_std(last)} at ε2 = {mean_std(eps2, 2)} (mean ± std "
        f"over seeds); the static η at the bound ε2 = {curve['eps2'][-1]:g} is "
        f"{cell(curve['eta'][-1])}.\n"
    )
    return text


STUDY = Study("power-paper", "power gain, preset paper", parts, tables)
