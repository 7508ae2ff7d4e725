"""The TD3 run a gradient policy compares with: a run folder of
``experiments.drag_reduction`` (the main job, Fan et al., arXiv 2003.03419, Sec. 3.1),
checked and read, never written (:func:`check_td3`), and its episodes and wall time
to 95 % of the static reduction per seed (:func:`td3_comparison`)."""

from __future__ import annotations

import dataclasses
import pathlib

import numpy as np

from agents import runfolder
from experiments.flowrl.records import read_metrics

#: The command whose run folders ``--td3`` compares with.
TD3_COMMAND = "experiments.drag_reduction"
#: Columns of a TD3 run's metrics.csv that the comparison reads.
TD3_COLUMNS = ("seed", "episode", "wall_s", "cd_late_mean")


def first_at(values, threshold: float) -> int | None:
    """1-based index of the first value <= threshold, or None."""
    for i, v in enumerate(values):
        if v <= threshold:
            return i + 1
    return None


@dataclasses.dataclass(frozen=True)
class TD3Run:
    """A checked run folder of ``experiments.drag_reduction`` (read, not taken over)."""

    folder: pathlib.Path
    manifest: dict
    summary: dict
    rows: list

    @property
    def settings(self) -> dict:
        return self.manifest.get("settings") or {}


def check_td3(path, flag: str = "--td3") -> TD3Run:
    """The TD3 run folder to compare with, checked before any computing: a folder
    whose manifest names ``experiments.drag_reduction``, with a readable summary and
    a metrics table of at least one episode. Nothing in it is written."""
    if path is None or str(path).strip() == "":
        raise runfolder.RunError(
            f"{flag}: an empty path; name a run folder of {TD3_COMMAND}")
    folder = pathlib.Path(path)
    if not folder.is_dir():
        raise runfolder.RunError(f"{flag} {folder}: no such folder")
    manifest = runfolder.read_json(folder / runfolder.MANIFEST,
        what=f"{flag} {folder}: manifest")
    made_by = manifest.get("command")
    if made_by != TD3_COMMAND:
        what = (f"a run of {made_by}" if made_by else
                "a folder whose manifest names no command (made before the run "
                "protocol, or not a run folder)")
        raise runfolder.RunError(
            f"{flag} {folder}: that folder is {what}, not a run of {TD3_COMMAND}")
    summary = runfolder.read_json(folder / "summary.json",
        what=f"{flag} {folder}: summary")
    done = summary.get("episodes_done")
    if isinstance(done, bool) or not isinstance(done, int) or done < 1:
        raise runfolder.RunError(
            f"{flag} {folder}: {folder / 'summary.json'} is not a main-job summary "
            f"(episodes_done is {done!r})")
    metrics = folder / "metrics.csv"
    if not metrics.is_file():
        raise runfolder.RunError(
            f"{flag} {folder}: {metrics} is missing (no episode done)")
    try:
        rows = read_metrics(metrics)
        missing = [c for c in TD3_COLUMNS if rows and c not in rows[0]]
    except (OSError, ValueError, TypeError) as err:
        raise runfolder.RunError(f"{flag} {folder}: {metrics} is unreadable "
                            f"({type(err).__name__})") from None
    if not rows or missing:
        why = "holds no episode" if not rows else f"lacks the columns {missing}"
        raise runfolder.RunError(f"{flag} {folder}: {metrics} {why}")
    return TD3Run(folder, manifest, summary, rows)


def td3_comparison(td3: TD3Run, threshold: float | None) -> dict:
    """Per seed of a main-job run folder: the first episode whose late mean Cd is
    within 95 % (``threshold``), the wall time to it (the run's episodes are one
    vmapped program over its seeds, so a wall time is that of all its seeds, its
    evaluation included), and the last episode's Cd; the same for the deterministic
    policy evaluated after each episode where the run recorded it."""
    rows = td3.rows
    seeds = sorted({int(r["seed"]) for r in rows})
    episodes = sorted({int(r["episode"]) for r in rows})
    wall = {int(r["episode"]): float(r["wall_s"]) for r in rows}
    cumulative = np.cumsum([wall[e] for e in episodes])
    out = {"folder": str(td3.folder), "seeds": len(seeds), "episodes": len(episodes),
           "per_seed": []}

    def reached(cd: list[float], tag: str) -> dict:
        first = None if threshold is None else first_at(cd, threshold)
        return {f"first_{tag}episode_at_95": first,
                f"wall_s_to_{tag}95": (None if first is None
                                       else float(cumulative[first - 1])),
                f"final_{tag}cd_late": cd[-1]}

    for s in seeds:
        mine = [r for r in rows if int(r["seed"]) == s]
        cd = [float(r["cd_late_mean"]) for r in mine]
        entry = {"seed": s, **reached(cd, ""), "best_cd_late": min(cd)}
        # a run made before the evaluation's late window was recorded has no column
        # (or NaN in it): no deterministic figures rather than NaN ones
        ev = [float(r.get("eval_cd_late_mean", np.nan)) for r in mine]
        if not any(np.isnan(ev)):
            entry.update(reached(ev, "eval_"))
        out["per_seed"].append(entry)
    out["wall_s_per_episode_median"] = float(np.median([wall[e] for e in episodes]))
    out["settings"] = {k: td3.settings.get(k) for k in ("preset", "seeds", "episodes")}
    return out
