"""The paper's tank experiments in one go: cases I, II, III and the power task.

    python -m jaxflow.tank --port 8101 --lockstep --speedup 10 \\
        --reset-s 40 --sensor-noise 1.0 &
    python -m experiments.tank_study --tank http://127.0.0.1:8101/ --seeds 5 \\
        --episodes 12 --run-dir runs/tank-study
    python -m experiments.tank_study --resume runs/tank-study [--tank URL]

Fan et al. (arXiv 2003.03419), Sec. 4 and Figs. 3-4: in the tank, case I (reward
-sgn(Cd) Cd^2 - 0.1 Cl^2 on Kalman-filtered forces) reached the best static drag Cd*
in about 10 episodes, case II (no filter) did worse, case III (no lift term) was
slower; the learned power-gain efficiency eta reached the best static one. The study
folder (``--run-dir``, absent or empty; its manifest records which tasks are done)
holds one run folder of ``experiments.tank_drag_reduction`` per task (case-I,
case-II, case-III, power), trained one after another against the same tank; then one
figure of the three cases' learning curves (cases.png) and a table (printed, and in
study.json): per task the late-window Cd (or eta) of the first and last episodes,
mean +- std over seeds, and per seed the first episode reaching 95 % of the best
static drag reduction. ``--resume DIR`` continues the study: finished tasks are
kept, an interrupted one is resumed from its checkpoints; ``--tank``, ``--token``,
``--token-file``, ``--timeout`` and ``--retries`` may be given anew beside it. A tank
with a token needs it: ``--token-file PATH`` or JAXFLOW_TOKEN (``--token TOKEN``
works too, but every user of the machine sees it in ``ps``); it is never stored.
Exit status: 2 for a refused input, 1 when the tank fails or the link is lost.
"""

from __future__ import annotations

import dataclasses
import json
import pathlib
import sys

import numpy as np

from agents import runfolder
from agents.settings import SettingsBase
from experiments import cli
from jaxflow import files, paper
from jaxflow.envs.cylinders import CASES

COMMAND = "experiments.tank_study"
#: (case, task) in the order they run, and each one's folder in the study.
TASKS = (("I", "drag"), ("II", "drag"), ("III", "drag"), ("I", "power"))


def folder(out: pathlib.Path, case: str, task: str) -> pathlib.Path:
    return pathlib.Path(out) / ("power" if task == "power" else f"case-{case}")


@dataclasses.dataclass(frozen=True)
class TankStudySettings(SettingsBase):
    """The settings every task of the study shares (each task's own run folder
    stores its full ``TankSettings``)."""

    episodes: int = 12
    seeds: int = 5
    seed: int = 0
    eval_every: int | None = None
    updates: int = paper.UPDATES_PER_EPISODE
    learning_rate: float = paper.LEARNING_RATE
    batch_size: int = paper.BATCH_SIZE
    hidden: tuple[int, ...] = paper.HIDDEN
    reference: str = "surrogate"

    def check(self) -> None:
        self.task_settings("I", "drag")  # TankSettings checks every field

    def task_settings(self, case: str, task: str):
        from experiments.tank_control import TankSettings

        return TankSettings(case=case, task=task, **dataclasses.asdict(self))


def build_parser():
    from experiments import tank_drag_reduction as single
    from experiments.tank_control import REFERENCES

    p = cli.make_parser("python -m experiments.tank_study", __doc__)
    single.add_tank_arguments(p)
    single.add_learning_arguments(p, episodes=12, seeds=5, explore=False)
    p.add_argument(
        "--reference",
        choices=REFERENCES,
        default="surrogate",
        help="the figures' dashed lines: paper (Cd0 1.171, Cd* 0.72) or surrogate "
        "(the emulator's static map)",
    )
    cli.add_run_arguments(p, run_dir_default="runs/tank-study-<time>")
    return p


def settings_from_args(args) -> TankStudySettings:
    from experiments import tank_drag_reduction as single

    return TankStudySettings(
        **single.learning_fields(args), reference=args.reference
    )


def table(out: pathlib.Path, reader=None) -> list[dict]:
    """The study's rows from its task folders (``reader(name, parse)`` reads a file
    of the study, ``name`` relative to it; default: plain reads)."""
    from experiments.flow_records import read_metrics

    def plain(name, parse):
        return parse(pathlib.Path(out) / name)

    read = reader or plain
    rows = []
    for case, task in TASKS:
        sub = folder(pathlib.Path(""), case, task)
        summary = read(str(sub / "summary.json"),
                       lambda p: runfolder.read_json(p, "summary"))
        metrics = read(str(sub / "metrics.csv"), read_metrics)
        n_ep = max(r["episode"] for r in metrics)
        n_seeds = max(r["seed"] for r in metrics) + 1
        key = "reward_late_mean" if task == "power" else "cd_late_mean"
        x = np.full((n_ep, n_seeds), np.nan)
        for r in metrics:
            x[r["episode"] - 1, r["seed"]] = r[key]
        ref = summary.get("reference", {})
        rows.append(
            {
                "task": "power" if task == "power" else f"case {case}",
                "quantity": "eta" if task == "power" else "Cd",
                "first_mean": float(np.mean(x[0])),
                "first_std": float(np.std(x[0])),
                "last_mean": float(np.mean(x[-1])),
                "last_std": float(np.std(x[-1])),
                "first_episode_reaching_95": ref.get("first_episode_reaching_95"),
                "static_eta_max": (summary.get("static_eta_max") or {}).get("eta"),
                "eps_last_mean": [
                    float(np.mean(summary["eps1_late_mean"][-1])),
                    float(np.mean(summary["eps2_late_mean"][-1])),
                ],
                "episodes": n_ep,
                "seeds": n_seeds,
            }
        )
    return rows


def _task_files(k: int) -> list[str]:
    """What a resume needs of the first ``k`` (finished) tasks."""
    out = []
    for case, task in TASKS[:k]:
        sub = folder(pathlib.Path(""), case, task)
        out += [str(sub / "summary.json"), str(sub / "metrics.csv")]
    return out


def run_tasks(prep, link, *, token=None, progress=True, stop_after=None):
    """Every task not yet finished, one after another, against ``link``'s tank;
    ``stop_after`` (tests) stops inside the first task it falls in (episodes over
    that task's seeds). Returns the study's results, or None when stopped early."""
    from experiments import tank_control

    s, stored = prep.settings, prep.run
    if stored is not None and stored.finished:
        print(f"{prep.path}: the study is finished; writing its table and figure "
              "from the stored results, training nothing", flush=True)
        return report(stored, s)
    run = prep.start(
        total=len(TASKS),
        unit="tasks",
        extra={"tasks": [list(t) for t in TASKS], "link": link.to_dict()},
    )
    with run:
        for k, (case, task) in enumerate(TASKS):
            if run.done > k:
                continue  # finished (its files were checked when the study opened)
            sub = folder(run.path, case, task)
            exists = (sub / runfolder.MANIFEST).is_file()
            print(f"{task} case {case}: {'resuming' if exists else 'starting'} "
                  f"{sub}", flush=True)
            result = tank_control.run(
                s.task_settings(case, task), sub, link=link, resume=exists,
                token=token, progress=progress, stop_after=stop_after,
            )
            if result is None:
                return None
            run.progress(k + 1, files=_task_files(k + 1))
        results = report(run, s)
        run.finish()
    return results


def label(case: str) -> str:
    """``case I: drag-lift reward, Kalman filter`` (from ``CASES``)."""
    c = CASES[case]
    filt = "Kalman filter" if c["filter"] == "kalman" else "no filter"
    return f"case {case}: {c['reward']} reward, {filt}"


def report(run: runfolder.Run, settings: TankStudySettings) -> dict:
    """The table (study.json) and the cases' figure, from the task folders."""
    from experiments.flow_control_plots import compare_runs
    from experiments.tank_control import reference

    rows = table(run.path, reader=lambda name, parse: run.require(name, reader=parse))
    facts = run.require(
        str(folder(pathlib.Path(""), "I", "drag") / runfolder.MANIFEST),
        reader=lambda p: runfolder.read_json(p, "manifest"),
    ).get("tank")
    ref = reference(settings.task_settings("I", "drag"), facts)
    cases = [case for case, task in TASKS if task == "drag"]
    fig = compare_runs(
        [folder(run.path, c, "drag") for c in cases],
        [label(c) for c in cases],
        ref,
        run.path / "cases.png",
        title=f"tank, {rows[0]['seeds']} seeds",
        cd_label="Cd (measured, t ≥ still + 5 s)",
    )
    results = {"rows": rows, "figure": str(fig), "run_dir": str(run.path)}
    files.atomic_write(run.path / "study.json", json.dumps(results, indent=2))
    return results


def main(argv=None) -> int:
    from experiments import tank_control
    from experiments import tank_drag_reduction as single

    parser = build_parser()
    with cli.errors(parser):
        prep, link, token = single.prepare_tank(
            parser,
            argv,
            COMMAND,
            build=settings_from_args,
            default_dir=lambda a, s: cli.default_run_dir("tank-study"),
        )
        try:
            if not prep.resumed:
                # Reach the tank and size the run before the study folder is made.
                first = prep.settings.task_settings(*TASKS[0])
                env = tank_control.connect(link, first, token=token)
                tank_control.check_fits(first, env.n_actions)
            results = run_tasks(prep, link, token=token,
                                progress=not prep.args.no_progress)
        except single.tank_failures() as err:
            return single.tank_failure(parser, err, prep.path)
        runfolder.write_output_json(prep.args.json, results)
    print_table(results)
    return 0


def print_table(results: dict) -> None:
    rows = results["rows"]
    print(f"figure {results['figure']}")
    print("| task | quantity, episode 1 | last episode | first episode at 95 %, "
          "per seed | eps1, eps2 (last) |")
    print("|---|---|---|---|---|")
    for r in rows:
        q = r["quantity"]
        extra = (f" (best static {r['static_eta_max']:.3f})"
                 if r["static_eta_max"] is not None and q == "eta" else "")
        first = "—" if q == "eta" else r["first_episode_reaching_95"]
        print(f"| {r['task']} | {q} {r['first_mean']:.3f} ± {r['first_std']:.3f} | "
              f"{r['last_mean']:.3f} ± {r['last_std']:.3f}{extra} | {first} | "
              f"{r['eps_last_mean'][0]:.2f}, {r['eps_last_mean'][1]:.2f} |")
    print(f"study folder {results['run_dir']}; table {results['run_dir']}/study.json")


if __name__ == "__main__":
    sys.exit(main())

