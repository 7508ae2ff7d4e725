"""A feedback policy by the solver's gradient against TD3, ``gradient-policy``: TD3's
actor trained by truncated BPTT through the flow (``experiments.gradient_control
policy``, per preset and seed) beside the main job of Fan et al. (arXiv 2003.03419)
of the same seed index, and a finer static sweep around the drag optimum's corner
(:data:`CORNER`) as the bar the policy must beat; its tables of Cd, episodes and wall
time to 95 %."""

from __future__ import annotations

import pathlib

from experiments.gradient.td3 import check_td3, td3_comparison
from experiments.studies.common import Part, Study, cell, size, summary, sweep_of, table
from experiments.studies.folders import folder_status

#: The finer sweep around the drag optimum's corner of the published_code map: one
#: cell of the 13 x 13 grid, (-5, -4.17) x (4.17, 5), at 5 x 5 (spacing 0.21).
CORNER = ("--eps1-range=-5:-4.1667", "--eps2-range=4.1667:5")


def parts(small, folder):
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
                        *sweep_of(folder, preset),
                        *compare,
                    ),
                )
            )
    return parts


def seconds(x) -> str | None:
    return None if x is None or x != x else f"{x:.0f}"  # x != x: NaN


def tables(folder: pathlib.Path, parts: list[Part]) -> str:
    corner = summary(folder / parts[0].name)["best"]
    mine, theirs = [], []
    for part in parts[1:]:
        s = summary(folder / part.name)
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
                seconds(s.get("wall_s_to_95")),
                seconds(s.get("wall_s_per_episode_median")),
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
            threshold = (summary(td3_dir).get("reference") or {}).get("target_cd_95")
        c = td3_comparison(check_td3(td3_dir), threshold)
        r = next((e for e in c["per_seed"] if e["seed"] == seed), None)
        if r is None:  # the TD3 run has fewer seeds
            continue
        theirs.append(
            [
                label,
                r["final_cd_late"],
                r["first_episode_at_95"],
                seconds(r["wall_s_to_95"]),
                r.get("final_eval_cd_late"),
                r.get("first_eval_episode_at_95"),
                seconds(r.get("wall_s_to_eval_95")),
                seconds(c["wall_s_per_episode_median"]),
                c["seeds"],
            ]
        )
    text = "The gradient policy (late-window mean Cd of each episode):\n\n" + table(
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
        ) + table(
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
        f"Cd {cell(corner['cd'])} at ε1 = {corner['eps1']:g}, "
        f"ε2 = {corner['eps2']:g}.\n"
    ).replace("= -", "= −")


STUDY = Study(
    "gradient-policy",
    "TD3's actor trained by truncated BPTT through the flow, against TD3",
    parts,
    tables,
)
