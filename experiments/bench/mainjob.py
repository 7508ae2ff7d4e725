"""The main job run as its own command, in a process of its own, for a benchmark that
times a whole run: ``python -m experiments.drag_reduction`` (TD3 on the simulated
cylinders, Fan et al., arXiv 2003.03419, Sec. 3.1) given the command line of a
``Settings`` (:func:`command_line`), run into a new folder (:func:`run`), and the
per-episode metrics its run folder records."""

from __future__ import annotations

import json
import pathlib
import re
import subprocess
import sys
import time
from typing import TYPE_CHECKING

from agents import runfolder
from experiments.flowrl.records import read_metrics

if TYPE_CHECKING:
    from experiments.flowrl.settings import Settings

COMMAND = "experiments.drag_reduction"

#: The command's option for each setting it takes (``--case`` sets the reward and
#: the filter; given a case, those two are not typed).
OPTIONS = {
    "preset": "--preset",
    "cells_per_d": "--cells-per-d",
    "re": "--re",
    "domain": "--domain",
    "immersion": "--immersion",
    "dt": "--dt",
    "projections": "--projections",
    "t_start": "--t-start",
    "t_end": "--t-end",
    "t_settle": "--t-settle",
    "sensor_noise": "--sensor-noise",
    "filter_start": "--filter-start",
    "eps_max": "--eps-max",
    "episodes": "--episodes",
    "seeds": "--seeds",
    "seed": "--seed",
    "eval_every": "--eval-every",
    "chunk": "--chunk",
    "updates": "--updates",
    "learning_rate": "--lr",
    "batch_size": "--batch",
    "hidden": "--hidden",
    "explore_std": "--explore-std",
    "case": "--case",
    "reward": "--reward",
    "filter": "--filter",
}

#: The first line of the summary the command prints when it ends (the benchmark
#: prints its own instead).
SUMMARY = re.compile(r"\d+ episodes; last episode's mean Cd")


def command_line(settings: Settings, run_dir, *, progress: bool) -> list[str]:
    """The command that trains ``settings`` into ``run_dir``; a ``ValueError`` for a
    setting the command has no option for (one away from its default)."""
    given = {k: getattr(settings, k) for k in OPTIONS}
    typed = type(settings)(**given).to_dict()
    differ = sorted(k for k, v in settings.to_dict().items() if typed[k] != v)
    if differ:
        raise ValueError(f"python -m {COMMAND} has no option for {', '.join(differ)}")
    argv = [sys.executable, "-m", COMMAND, "--run-dir", str(run_dir)]
    by_case = ("reward", "filter") if settings.case is not None else ()
    for name, flag in OPTIONS.items():
        value = given[name]
        if value is None or name in by_case:
            continue
        if name == "domain":
            argv += [flag, "x".join(map(str, value))]
        elif name == "hidden":
            argv += [flag, *map(str, value)]
        else:
            argv += [flag, str(value)]
    if not progress:
        argv.append("--no-progress")
    return argv


def run(settings: Settings, run_dir, *, progress: bool) -> tuple[float, list[dict]]:
    """Train ``settings`` with the command into ``run_dir`` (a new folder) and wait.

    Returns the seconds the command took (its start, the interpreter and its
    imports, included) and the rows of its ``metrics.csv``. What the command prints
    while it runs (the static reference it measures without a sweep) is printed
    here as it comes, its summary is not; its progress bars and errors go to stderr
    as they are. A run the host cannot hold is a ``runfolder.RunError`` before the
    command starts; the command's refusal is a ``runfolder.RunError``, its failure a
    ``RuntimeError``.
    """
    settings.check_memory()
    run_dir = pathlib.Path(run_dir)
    argv = command_line(settings, run_dir, progress=progress)
    t0 = time.perf_counter()
    with subprocess.Popen(argv, stdout=subprocess.PIPE, text=True) as proc:
        summary = False
        for line in proc.stdout:
            summary = summary or SUMMARY.match(line) is not None
            if not summary:
                print(line, end="", flush=True)
    seconds = time.perf_counter() - t0
    if proc.returncode == 2:
        raise runfolder.RunError(f"python -m {COMMAND} refused the run (see above)")
    if proc.returncode != 0:
        raise RuntimeError(
            f"python -m {COMMAND} failed with exit status {proc.returncode} "
            "(its error above)"
        )
    stored = json.loads((run_dir / runfolder.MANIFEST).read_text()).get("settings")
    if stored != runfolder.json_value(settings.to_dict()):
        raise RuntimeError(
            f"{run_dir / runfolder.MANIFEST}: python -m {COMMAND} ran other settings "
            "than the benchmark's"
        )
    return seconds, read_metrics(run_dir / "metrics.csv")
