"""The paper's simulated study, regenerated from run folders: RESULTS.md's tables.

    python -m experiments.reproduce --run-dir runs/reproduce            # everything
    python -m experiments.reproduce --resume runs/reproduce             # after a stop
    python -m experiments.reproduce --small --run-dir runs/repro-small  # minutes
    python -m experiments.reproduce --resume runs/reproduce --into RESULTS.md
    python -m experiments.reproduce --only main-paper --run-dir runs/main-paper

Each study (``--list`` names them) is one or more runs of the project's own commands
(``experiments.static_sweep``, ``experiments.drag_reduction``, ...), each in its own run
folder ``DIR/<study>/<part>`` under the one run protocol. They run one after another; a
part whose manifest says finished is skipped, an unfinished one is continued with
``--resume``, so a ``kill -9`` at any point followed by ``--resume DIR`` continues where
it was. One bar counts the parts; each part shows its own progress.

At the end (and after every study) ``DIR/RESULTS.generated.md`` holds one block per
finished study, framed as ``<!-- reproduce: NAME -->`` ...
``<!-- /reproduce: NAME -->``: its tables, the command that reproduces it alone, the
machine and the wall time.
``--into RESULTS.md`` replaces the blocks of the same names in that file and leaves the
prose around them alone.
"""

from __future__ import annotations

import contextlib
import dataclasses
import importlib
import io
import os
import pathlib
import platform
import re
import sys
import time
from collections.abc import Callable

from agents import runfolder
from agents.settings import SettingsError
from experiments import cli
from experiments.gradient.td3 import check_td3, td3_comparison
from jaxflow import files

COMMAND = "experiments.reproduce"
GENERATED = "RESULTS.generated.md"
#: the full study's small files as committed with the repository (README,
#: "Regenerating RESULTS.md"); absent from a non-editable install
COMMITTED = pathlib.Path(__file__).resolve().parents[1] / "results" / "reproduce"
BLOCK = re.compile(
    r"<!-- reproduce: (?P<name>[\w.-]+) -->\n.*?<!-- /reproduce: (?P=name) -->",
    re.S,
)


@dataclasses.dataclass(frozen=True)
class Part:
    """One run of one command: ``python -m <module> <argv> --run-dir DIR/<name>``."""

    name: str
    module: str
    argv: tuple[str, ...]
    #: the tank emulator's options, when the part drives one (started here on a free
    #: port for the part, its address given as ``--tank``)
    tank: tuple[str, ...] | None = None

    def command_line(self, folder) -> str:
        """The part's command, in backquotes; a tank part's with the emulator it
        drove (its noise and pacing are the study's conditions)."""
        tank = () if self.tank is None else ("--tank", "URL")
        line = " ".join(
            ["python -m", self.module, *self.argv, "--run-dir", str(folder), *tank]
        )
        if self.tank is None:
            return f"`{line}`"
        emulator = " ".join(["python -m jaxflow.tank --port 0", *self.tank])
        return f"`{line}` against `{emulator}` at URL"


@dataclasses.dataclass(frozen=True)
class Study:
    """A named study: its parts (given ``small`` and the study folder) and the
    markdown of its tables (given the study folder and its parts)."""

    name: str
    what: str
    parts: Callable[[bool, pathlib.Path], list[Part]]
    tables: Callable[[pathlib.Path, list[Part]], str]


# -- sizes -----------------------------------------------------------------------------


@dataclasses.dataclass(frozen=True)
class Size:
    """The studies' sizes: the paper's, or a tiny one for CI (``--small``)."""

    seeds: int
    episodes: int
    sweep_n: int
    flow: tuple[str, ...]  # flow options given to every flow command
    episode: tuple[str, ...]  # the learning commands' episode and agent size
    sweep_window: tuple[str, ...]
    pendulum: tuple[str, ...]


PAPER = Size(
    seeds=5,
    episodes=10,
    sweep_n=13,
    flow=(),
    episode=(),
    sweep_window=(),
    pendulum=("--episodes", "30", "--protocol", "episodic"),
)
#: 8 cells per D, episodes of 6 D/U (50 actions), a small agent; 3 x 3 sweeps of
#: 1 + 1 D/U; two Pendulum episodes.
SMALL = Size(
    seeds=2,
    episodes=2,
    sweep_n=3,
    flow=("--cells-per-d", "8"),
    episode=(
        "--t-end",
        "86",
        "--updates",
        "20",
        "--batch",
        "64",
        "--hidden",
        "32",
        "32",
    ),
    sweep_window=("--t-settle", "1", "--t-average", "1"),
    pendulum=(
        "--episodes",
        "2",
        "--protocol",
        "episodic",
        "--updates",
        "20",
        "--batch",
        "64",
        "--hidden",
        "32",
        "32",
    ),
)


def size(small: bool) -> Size:
    return SMALL if small else PAPER


# -- markdown helpers ------------------------------------------------------------------


def _table(header: list[str], rows: list[list]) -> str:
    out = io.StringIO()
    out.write("| " + " | ".join(header) + " |\n")
    out.write("|" + "---|" * len(header) + "\n")
    for r in rows:
        out.write("| " + " | ".join(_cell(v) for v in r) + " |\n")
    return out.getvalue()


def _cell(v) -> str:
    if v is None:
        return "–"
    if isinstance(v, float):
        if v != v:  # NaN
            return "–"
        return f"{v:.3f}".replace("-", "−")
    return str(v)


def _summary(folder: pathlib.Path) -> dict:
    return runfolder.read_json(folder / "summary.json", what="summary")


# -- the studies' tables ---------------------------------------------------------------


def sweep_parts(preset: str):
    def parts(small, _folder):
        s = size(small)
        return [
            Part(
                "sweep",
                "experiments.static_sweep",
                ("--preset", preset, "--n", str(s.sweep_n), *s.flow, *s.sweep_window),
            )
        ]

    return parts


def sweep_tables(folder: pathlib.Path, parts: list[Part]) -> str:
    s = _summary(folder / parts[0].name)
    best = s["best"]
    rows = [
        ["Cd0 (ε = 0)", s["cd0"]],
        [f"Cd* (best point, ε1 = {best['eps1']:g}, ε2 = {best['eps2']:g})", best["cd"]],
        ["Cl at the best point", best.get("cl")],
        ["points with negative drag", s.get("negative_drag_points")],
    ]
    if s.get("eta_max"):
        e = s["eta_max"]
        rows.append([f"η max along ε2 = −ε1 (at ε2 = {e['eps2']:g})", e["eta"]])
    text = _table(["quantity", "value"], rows)
    curve = s.get("eta_curve") or {}
    if curve.get("eps2"):
        text += "\nAlong ε2 = −ε1 (C_f = " + f"{s.get('c_f', float('nan')):.4f}):\n\n"
        text += _table(
            ["ε2 = −ε1", "Cd", "η"],
            [
                [f"{e:g}", cd, eta]
                for e, cd, eta in zip(
                    curve["eps2"], curve["cd"], curve["eta"], strict=True
                )
            ],
        )
    return text


def _sweep_of(folder: pathlib.Path, preset: str) -> tuple[str, ...]:
    """``--reference`` to the study's sweep of ``preset``, once it exists."""
    sweep = folder.parent / f"sweep-{preset}" / "sweep"
    return ("--reference", str(sweep)) if (sweep / "summary.json").is_file() else ()


def main_parts(preset: str):
    def parts(small, folder):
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
            *_sweep_of(folder, preset),
        ]
        return [Part("td3", "experiments.drag_reduction", tuple(argv))]

    return parts


def _per_episode(summary: dict, key: str) -> list[list]:
    values = summary.get(key) or []
    return [[e + 1, *row] for e, row in enumerate(values)]


def _study_source(source: str | None) -> str:
    """``sweep /any/where/sweep-paper/sweep`` -> ``sweep DIR/sweep-paper/sweep``: the
    study's sweep named inside the study folder, wherever the run was made."""
    if not source:
        return "static sweep"
    kind, _, where = source.partition(" ")
    path = pathlib.PurePath(where)
    if kind == "sweep" and path.parent.name.startswith("sweep-"):
        return f"sweep DIR/{path.parent.name}/{path.name}"
    return source


def main_tables(folder: pathlib.Path, parts: list[Part]) -> str:
    s = _summary(folder / parts[0].name)
    n_seeds = len(s["final_cd_late_per_seed"])
    header = ["episode", *(f"seed {k}" for k in range(n_seeds))]
    ref = s.get("reference") or {}
    text = ""
    if ref:
        text += (
            f"Reference ({_study_source(ref.get('source'))}): Cd0 "
            f"{_cell(ref.get('cd0'))}, Cd* {_cell(ref.get('cd_star'))}; 95 % of the "
            f"best reduction is Cd ≤ {_cell(ref.get('target_cd_95'))}.\n\n"
        )
    text += "Training episodes, late-window mean Cd (t ≥ t_start + 5):\n\n"
    text += _table(header, _per_episode(s, "cd_late_mean"))
    if s.get("eval_cd_late_mean"):
        text += "\nDeterministic policy after each episode, late-window mean Cd:\n\n"
        text += _table(header, _per_episode(s, "eval_cd_late_mean"))
    if ref:
        rows = [
            ["training", *ref.get("first_episode_reaching_95", [])],
            ["deterministic", *ref.get("first_eval_episode_reaching_95", [])],
        ]
        text += "\nFirst episode at 95 % of the best static reduction:\n\n"
        text += _table(["", *(f"seed {k}" for k in range(n_seeds))], rows)
    return text


def power_parts(small, folder):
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
        *_sweep_of(folder, "paper"),
    ]
    return [Part("td3", "experiments.power_gain", tuple(argv))]


def power_tables(folder: pathlib.Path, parts: list[Part]) -> str:
    s = _summary(folder / parts[0].name)
    n_seeds = len(s["final_cd_late_per_seed"])
    text = "Late-window mean η per training episode:\n\n"
    text += _table(
        ["episode", *(f"seed {k}" for k in range(n_seeds))],
        _per_episode(s, "eta_late_mean"),
    )
    static = s.get("static_eta_max")
    if static:
        text += (
            f"\nBest static η along ε2 = −ε1: {_cell(static.get('eta'))} at ε2 = "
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
        f"\nCd0 in the reward: {_cell(s['cd0'])} (the run's own, control cylinders at "
        f"rest); the curve's: {_cell(sweep['cd0'])}. On the sweep's Cd0 the last "
        f"episode's η is {_mean_std(last)} at ε2 = {_mean_std(eps2, 2)} (mean ± std "
        f"over seeds); the static η at the bound ε2 = {curve['eps2'][-1]:g} is "
        f"{_cell(curve['eta'][-1])}.\n"
    )
    return text


def _mean_std(x: list[float], digits: int = 3) -> str:
    import numpy as np

    m, sd = float(np.mean(x)), float(np.std(x))
    return f"{m:.{digits}f} ± {sd:.{digits}f}".replace("-", "−")


def ablation_parts(small, folder):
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
    ref = _sweep_of(folder, "paper")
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


def ablation_tables(folder: pathlib.Path, parts: list[Part]) -> str:
    def per_seed(firsts) -> str:
        return ", ".join("–" if f is None else str(f) for f in firsts or [])

    rows = []
    for part in parts:
        s = _summary(folder / part.name)
        settings = s.get("settings") or {}
        ref = s.get("reference") or {}
        kalman = settings.get("filter") == "kalman"
        start = settings.get("filter_start")
        rows.append(
            [
                part.name.removeprefix("case-"),
                _cell(settings.get("sensor_noise")),
                # the case-I run that starts its estimate from the first observation
                # reads apart from case I only here
                (
                    "Kalman from the first observation"
                    if kalman and start == "first-observation"
                    else "Kalman from x0 = 0"
                    if kalman
                    else "none"
                ),
                *(_mean_std(r) for r in s["cd_late_mean"]),
                per_seed(ref.get("first_episode_reaching_95")),
                # a mean over seeds hides a split into learned and not learned
                ", ".join(_cell(c) for c in s.get("final_cd_late_per_seed") or []),
            ]
        )
    n = max(len(r) for r in rows) - 5
    return (
        "True (noise-free) late-window mean Cd per training episode, mean ± std over "
        "seeds; per seed, seed 0 first, the first training episode at 95 % of the "
        "best static reduction and the last episode's Cd:\n\n"
        + _table(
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


def pendulum_parts(small, _folder):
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


def pendulum_tables(folder: pathlib.Path, parts: list[Part]) -> str:
    s = _summary(folder / parts[0].name)
    final = s["final_eval_per_seed"]
    text = _table(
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


def gradient_static_parts(small, folder):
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
                *_sweep_of(folder, preset),
            ),
        )
        for preset in ("paper", "published_code")
    ]


def gradient_static_tables(folder: pathlib.Path, parts: list[Part]) -> str:
    rows = []
    for part in parts:
        s = _summary(folder / part.name)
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
    return _table(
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


#: The finer sweep around the drag optimum's corner of the published_code map: one
#: cell of the 13 x 13 grid, (-5, -4.17) x (4.17, 5), at 5 x 5 (spacing 0.21).
CORNER = ("--eps1-range=-5:-4.1667", "--eps2-range=4.1667:5")


def gradient_policy_parts(small, folder):
    s = size(small)
    # small: one seed of each preset (a second one would only compile again)
    seeds = {"published_code": 1 if small else 3, "paper": 1}
    episodes = ("--episodes", "2") if small else ()
    window = ("--window", "4") if small else ()
    # the static bar the feedback policy must beat, measured finer than 13 x 13
    zoom = (
        "--preset",
        "published_code",
        "--n",
        "2" if small else "5",
        *CORNER,
        *s.flow,
        *s.sweep_window,
    )
    parts = [Part("corner-published_code", "experiments.static_sweep", zoom)]
    for preset, n in seeds.items():
        td3 = folder.parent / f"main-{preset}" / "td3"
        compare = ("--td3", str(td3)) if (td3 / "summary.json").is_file() else ()
        for seed in range(n):
            parts.append(
                Part(
                    f"policy-{preset}-seed{seed}",
                    "experiments.gradient_control",
                    (
                        "policy",
                        "--preset",
                        preset,
                        "--seed",
                        str(seed),
                        *episodes,
                        *window,
                        *s.flow,
                        *s.episode[:2],
                        *_sweep_of(folder, preset),
                        *compare,
                    ),
                )
            )
    return parts


def _seconds(x) -> str | None:
    return None if x is None or x != x else f"{x:.0f}"  # x != x: NaN


def gradient_policy_tables(folder: pathlib.Path, parts: list[Part]) -> str:
    corner = _summary(folder / parts[0].name)["best"]
    mine, theirs = [], []
    for part in parts[1:]:
        s = _summary(folder / part.name)
        ref = s.get("reference") or {}
        seed = int(part.argv[part.argv.index("--seed") + 1])
        preset = part.argv[part.argv.index("--preset") + 1]
        label = f"{preset}, seed {seed}"
        mine.append(
            [
                label,
                s["final_cd_late"],
                s["best_cd_late"],
                ref.get("cd_best"),
                s.get("first_episode_at_95"),
                _seconds(s.get("wall_s_to_95")),
                _seconds(s.get("wall_s_per_episode_median")),
            ]
        )
        # TD3's main job, the same seed index: its training episodes and its
        # deterministic policy after each; its seeds ran as one vmapped program, so a
        # wall time is that of all its seeds at once (its episode, evaluation included)
        td3_dir = folder.parent / f"main-{preset}" / "td3"
        if folder_status(td3_dir) != "finished":  # absent (--only) or unfinished
            continue
        # one threshold for both tables: the gradient run's reference, else TD3's own
        threshold = ref.get("threshold_95")
        if threshold is None:
            threshold = (_summary(td3_dir).get("reference") or {}).get("target_cd_95")
        c = td3_comparison(check_td3(td3_dir), threshold)
        r = next((e for e in c["per_seed"] if e["seed"] == seed), None)
        if r is None:  # the TD3 run has fewer seeds
            continue
        theirs.append(
            [
                label,
                r["final_cd_late"],
                r["first_episode_at_95"],
                _seconds(r["wall_s_to_95"]),
                r.get("final_eval_cd_late"),
                r.get("first_eval_episode_at_95"),
                _seconds(r.get("wall_s_to_eval_95")),
                _seconds(c["wall_s_per_episode_median"]),
                c["seeds"],
            ]
        )
    text = "The gradient policy (late-window mean Cd of each episode):\n\n" + _table(
        [
            "preset, seed",
            "final Cd",
            "best Cd",
            "best static Cd",
            "first episode at 95 %",
            "wall s to it",
            "s per episode",
        ],
        mine,
    )
    if theirs:
        text += (
            "\nTD3's main job, the same seed index (training episodes with their "
            "exploration noise; the deterministic policy after each):\n\n"
        ) + _table(
            [
                "preset, seed",
                "training: final Cd",
                "first episode at 95 %",
                "wall s to it",
                "deterministic: final Cd",
                "first episode at 95 %",
                "wall s to it",
                "s per episode",
                "seeds in its program",
            ],
            theirs,
        )
    return text + (
        f"\nFiner static sweep around the corner ({parts[0].name}, 5 x 5 over "
        "ε1 ∈ [−5, −4.17], ε2 ∈ [4.17, 5]): best "
        f"Cd {_cell(corner['cd'])} at ε1 = {corner['eps1']:g}, "
        f"ε2 = {corner['eps2']:g}.\n"
    ).replace("= -", "= −")


EMULATOR_BANNER = "tank emulator listening on "


@contextlib.contextmanager
def emulator(options: tuple[str, ...], timeout: float = 120.0):
    """``python -m jaxflow.tank --port 0 OPTIONS`` for the part's
    duration; yields its address."""
    import selectors
    import subprocess

    proc = subprocess.Popen(
        [sys.executable, "-m", "jaxflow.tank", "--port", "0", *options],
        stdout=subprocess.PIPE,
        stderr=subprocess.DEVNULL,
        text=True,
    )
    try:
        sel = selectors.DefaultSelector()
        sel.register(proc.stdout, selectors.EVENT_READ)
        line = proc.stdout.readline() if sel.select(timeout) else ""
        sel.close()
        if not line.startswith(EMULATOR_BANNER):
            raise runfolder.RunError(
                f"the tank emulator did not start ({line.strip()!r})"
            )
        yield line.split()[-1]
    finally:
        proc.terminate()
        try:
            proc.wait(10)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait(10)
        proc.stdout.close()


def tank_parts(small, _folder):
    s = size(small)
    learn = ("--seeds", str(s.seeds), "--episodes", "2" if small else "20")
    if small:
        learn += ("--updates", "20", "--batch", "64", "--hidden", "32", "32")
    tank = ("--lockstep", "--sensor-noise", "1.0")
    if small:
        tank += ("--tow-s", "6", "--still-s", "1")
    return [Part("study", "experiments.tank_study", learn, tank=tank)]


def tank_tables(folder: pathlib.Path, parts: list[Part]) -> str:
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
    return _table(
        [
            "task",
            "quantity",
            "first episode (mean ± std over seeds)",
            "last episode",
            "first episode at 95 %, per seed",
        ],
        rows,
    )


STUDIES: dict[str, Study] = {
    st.name: st
    for st in (
        Study(
            "sweep-paper",
            "the static map of Fig. 2 (13 × 13 at full size), preset paper",
            sweep_parts("paper"),
            sweep_tables,
        ),
        Study(
            "sweep-published_code",
            "the static map of Fig. 2 (13 × 13 at full size), preset published_code",
            sweep_parts("published_code"),
            sweep_tables,
        ),
        Study(
            "main-paper", "the main job, preset paper", main_parts("paper"), main_tables
        ),
        Study(
            "main-published_code",
            "the main job, preset published_code",
            main_parts("published_code"),
            main_tables,
        ),
        Study("power-paper", "power gain, preset paper", power_parts, power_tables),
        Study("pendulum", "TD3 on gymnax Pendulum-v1", pendulum_parts, pendulum_tables),
        Study(
            "tank-emulator",
            "the tank study (cases I–III, power) against the emulator in lockstep",
            tank_parts,
            tank_tables,
        ),
        Study(
            "gradient-static",
            "the static optimum by the solver's gradient, both presets",
            gradient_static_parts,
            gradient_static_tables,
        ),
        Study(
            "gradient-policy",
            "TD3's actor trained by truncated BPTT through the flow, against TD3",
            gradient_policy_parts,
            gradient_policy_tables,
        ),
        Study(
            "ablation",
            "cases I, II, III under sensor noise",
            ablation_parts,
            ablation_tables,
        ),
    )
}


# -- running ---------------------------------------------------------------------------


def folder_status(folder: pathlib.Path) -> str:
    """``new`` (absent or empty), ``finished``, or ``unfinished``."""
    if not folder.exists() or not any(folder.iterdir()):
        return "new"
    manifest = runfolder.read_json(folder / runfolder.MANIFEST, what="manifest")
    status = (manifest.get("state") or {}).get("status")
    return "finished" if status == "finished" else "unfinished"


def finished_run(*folders) -> pathlib.Path | None:
    """The first of ``folders`` whose manifest says its run finished, or None.

    What the notebooks read: a run of one's own under ``runs/`` first, then the
    committed study's folder (:data:`COMMITTED`); an absent, unfinished or unreadable
    folder is passed over.
    """
    for folder in map(pathlib.Path, folders):
        try:
            if folder_status(folder) == "finished":
                return folder
        except (runfolder.RunError, OSError):
            continue
    return None


def run_part(folder: pathlib.Path, part: Part, *, progress: bool) -> None:
    """Run (or continue) one part; a part that fails stops the study with its line."""
    status = folder_status(folder)
    if status == "finished":
        return
    argv = [
        *part.argv,
        "--resume" if status == "unfinished" else "--run-dir",
        str(folder),
    ]
    if not progress:
        argv.append("--no-progress")
    module = importlib.import_module(part.module)
    with contextlib.ExitStack() as stack:
        if part.tank is not None:
            argv += ["--tank", stack.enter_context(emulator(part.tank))]
        try:
            code = module.main(argv)
        except SystemExit as stop:
            code = stop.code
    if code not in (0, None) and not isinstance(code, dict):
        raise runfolder.RunError(
            f"{part.module} {' '.join(argv)} stopped with status {code}"
        )
    if folder_status(folder) != "finished":
        raise runfolder.RunError(f"{folder}: the run did not finish")


def machine() -> str:
    import jax

    devices = ", ".join(sorted({d.platform for d in jax.devices()}))
    return (
        f"{platform.machine()}, {os.cpu_count()} cores, {platform.system()}, "
        f"Python {platform.python_version()}, jax {jax.__version__} ({devices})"
    )


def block(
    study: Study,
    folder: pathlib.Path,
    parts: list[Part],
    wall: float,
    small: bool,
    run_dir: pathlib.Path,
    machine_text: str | None = None,
) -> str:
    """The study's framed block; ``machine_text`` the machine that ran it (as the
    run recorded it; None: this one)."""
    flags = " --small" if small else ""
    # the tables may name their inputs' folders: relative to the study's DIR
    body = study.tables(folder, parts).replace(str(run_dir), "DIR")
    return (
        f"<!-- reproduce: {study.name} -->\n"
        f"*{study.what}.* Regenerate alone: `python -m experiments.reproduce --only "
        f"{study.name}{flags} --run-dir DIR`. Runs: "
        + "; ".join(
            p.command_line(f"DIR/{study.name}/{p.name}").replace(str(run_dir), "DIR")
            for p in parts
        )
        + f". Machine: {machine_text or machine()}. Wall time {wall / 60:.1f} min.\n\n"
        f"{body.rstrip()}\n"
        f"<!-- /reproduce: {study.name} -->"
    )


def replace_blocks(text: str, blocks: dict[str, str]) -> tuple[str, list[str]]:
    """``text`` with each block of a name in ``blocks`` replaced; the names that had
    no block there."""
    seen = set()

    def sub(m):
        name = m.group("name")
        if name in blocks:
            seen.add(name)
            return blocks[name]
        return m.group(0)

    return BLOCK.sub(sub, text), sorted(set(blocks) - seen)


def read_blocks(text: str) -> dict[str, str]:
    return {m.group("name"): m.group(0) for m in BLOCK.finditer(text)}


# -- command line ----------------------------------------------------------------------


def build_parser():
    p = cli.make_parser("python -m experiments.reproduce", __doc__)
    p.add_argument(
        "--only",
        nargs="+",
        choices=sorted(STUDIES),
        default=None,
        metavar="NAME",
        help=f"run these studies only (default: all; choices: {', '.join(STUDIES)})",
    )
    p.add_argument(
        "--small",
        action="store_true",
        help="every study at a tiny size (minutes; for CI)",
    )
    p.add_argument(
        "--into",
        type=cli.path,
        default=None,
        metavar="RESULTS.md",
        help="replace the blocks of the same names in this file",
    )
    p.add_argument("--list", action="store_true", help="list the studies and stop")
    p.add_argument(
        "--tables-from",
        type=cli.path,
        default=None,
        metavar="DIR",
        help="compute nothing: write the blocks of DIR's finished studies (e.g. the "
        "committed results/reproduce; with --only, of those) to --into, or print "
        "them; DIR is only read",
    )
    cli.add_run_arguments(p, run_dir_default="runs/reproduce-<time>")
    return p


@dataclasses.dataclass(frozen=True)
class ReproduceSettings:
    only: tuple[str, ...] | None  # None: every study (so a later study joins a resume)
    small: bool

    def to_dict(self):
        return {
            "only": None if self.only is None else list(self.only),
            "small": self.small,
        }

    @property
    def studies(self) -> tuple[str, ...]:
        return tuple(STUDIES) if self.only is None else self.only


def build_settings(args) -> ReproduceSettings:
    return ReproduceSettings(
        None if args.only is None else tuple(args.only), bool(args.small)
    )


def main(argv=None) -> int:
    parser = build_parser()
    argv = list(sys.argv[1:] if argv is None else argv)
    if "--list" in argv:
        for st in STUDIES.values():
            print(f"{st.name:24s} {st.what}")
        return 0
    if any(a == "--tables-from" or a.startswith("--tables-from=") for a in argv):
        with cli.errors(parser):
            return tables_from(parser.parse_args(argv))
    with cli.errors(parser):
        prep = cli.prepare(
            parser,
            argv,
            COMMAND,
            build=build_settings,
            free=("into",),
            outputs=("json", "into"),
        )
        if prep.args.into is not None and not prep.args.into.is_file():
            raise runfolder.RunError(f"--into {prep.args.into}: no such file")
        settings = prep.settings
        run = prep.start(total=len(settings.studies), unit="studies")
        progress = not prep.args.no_progress
        with run:
            wall = dict(run.state.get("wall_s") or {})
            done = list(run.state.get("studies_done") or [])

            def finished_walls() -> dict:  # a study's block needs it finished
                return {k: v for k, v in wall.items() if k in done}

            machines = dict(run.state.get("machines") or {})
            bar = None
            if progress:
                from tqdm.auto import tqdm

                bar = tqdm(
                    total=len(settings.studies),
                    desc="studies",
                    unit="study",
                    initial=len(done),
                )
            for name in settings.studies:
                study = STUDIES[name]
                folder = run.path / name
                parts = study.parts(settings.small, folder)
                if bar is not None:
                    bar.set_postfix_str(name)
                # a study's wall is the sum of its parts' times, stored as each part
                # ends: a study that spans invocations (kill -9, a session's end)
                # keeps the time of the parts it finished before
                wall.setdefault(name, 0.0)
                for part in parts:
                    if folder_status(folder / part.name) != "finished":
                        t0 = time.perf_counter()
                        run_part(folder / part.name, part, progress=progress)
                        wall[name] += time.perf_counter() - t0
                        run.progress(len(done), wall_s=wall)
                machines[name] = machine()
                if name not in done:
                    done.append(name)
                    if bar is not None:
                        bar.update(1)
                run.progress(
                    len(done), studies_done=done, wall_s=wall, machines=machines
                )
                write_generated(run.path, settings, finished_walls(), machines)
            if bar is not None:
                bar.close()
            text = write_generated(run.path, settings, finished_walls(), machines)
            if prep.args.into is not None:
                write_into(prep.args.into, text)
            run.finish()
        total = sum(wall.values())
        print(
            f"{len(done)} studies in {total / 60:.1f} min; blocks in "
            f"{run.path / GENERATED}"
        )
        runfolder.write_output_json(prep.args.json, {"wall_s": wall, "studies": done})
    return 0


def generated(
    run_dir: pathlib.Path,
    settings: ReproduceSettings,
    wall: dict,
    machines: dict | None = None,
) -> str:
    """The blocks of the finished studies (those with a wall time), in order."""
    blocks = []
    for name in settings.studies:
        if name not in wall:
            continue
        study = STUDIES[name]
        folder = run_dir / name
        parts = study.parts(settings.small, folder)
        blocks.append(
            block(
                study,
                folder,
                parts,
                wall[name],
                settings.small,
                run_dir,
                (machines or {}).get(name),
            )
        )
    return "\n\n".join(blocks) + "\n"


def write_generated(
    run_dir: pathlib.Path,
    settings: ReproduceSettings,
    wall: dict,
    machines: dict | None = None,
) -> str:
    text = generated(run_dir, settings, wall, machines)
    files.atomic_write(run_dir / GENERATED, text)
    return text


def write_into(path: pathlib.Path, text: str) -> None:
    """Replace ``path``'s blocks by those of ``text``; name the ones it lacks."""
    merged, missing = replace_blocks(path.read_text(), read_blocks(text))
    files.atomic_write(path, merged)
    if missing:
        print(
            f"{path}: no block for {', '.join(missing)} "
            "(add the framed lines where they belong)"
        )


def tables_from(args) -> int:
    """``--tables-from DIR``: the blocks of DIR's finished studies, read only."""
    folder = args.tables_from
    manifest = runfolder.read_json(folder / runfolder.MANIFEST,
        what="reproduce manifest")
    if manifest.get("command") != COMMAND:
        raise runfolder.RunError(
            f"--tables-from {folder}: a run of {manifest.get('command')!r}, not of "
            f"{COMMAND}"
        )
    if args.into is not None and not args.into.is_file():
        raise runfolder.RunError(f"--into {args.into}: no such file")
    stored = manifest.get("settings") or {}
    only = stored.get("only")
    settings = ReproduceSettings(
        None if only is None else tuple(only), bool(stored.get("small"))
    )
    state = manifest.get("state") or {}
    done = set(state.get("studies_done") or [])
    wall = {k: v for k, v in (state.get("wall_s") or {}).items() if k in done}
    if not wall:
        raise runfolder.RunError(f"--tables-from {folder}: no study has finished there")
    if args.only is not None:  # the blocks of these studies only
        missing = [n for n in args.only if n not in wall]
        if missing:
            raise runfolder.RunError(
                f"--tables-from {folder} --only: {', '.join(missing)} not finished "
                f"there (finished: {', '.join(sorted(wall))})"
            )
        wall = {k: v for k, v in wall.items() if k in args.only}
    text = generated(folder, settings, wall, state.get("machines"))
    if args.into is None:
        print(text, end="")
    else:
        write_into(args.into, text)
        print(f"{args.into}: blocks of {', '.join(sorted(wall))} from {folder}")
    return 0


if __name__ == "__main__":
    try:
        sys.exit(main())
    except SettingsError as err:  # pragma: no cover - main reports these itself
        sys.exit(f"error: {err}")
