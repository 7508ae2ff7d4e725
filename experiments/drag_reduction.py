"""TD3 learns to cut the main cylinder's drag on the simulated flow (the main job).

    python -m experiments.drag_reduction                      # the paper's task, 1 seed
    python -m experiments.drag_reduction --seeds 5 --run-dir runs/drag-paper
    python -m experiments.drag_reduction --resume runs/drag-paper
    python -m experiments.drag_reduction --case I --sensor-noise 0.5 --seeds 5
    python -m experiments.drag_reduction --cells-per-d 32 --eval-every 1

Fan et al. (arXiv 2003.03419), Sec. 3.1 and Table 1: from the developed wake at t = 80
D/U, every 0.12 D/U the agent observes the main cylinder's (Cd, Cl) and sets the two
control cylinders' rotation rates eps = a eps_max (eps_max 5); after each episode
(t = 130, 417 actions) 1000 critic updates. Default reward -sgn(Cd) Cd^2 (case III's)
without the Kalman filter, as the published simulation ran. ``--case`` sets the reward
and the filter as the paper's cases do (I: -sgn(Cd) Cd^2 - 0.1 Cl^2 with the filter,
II: the same without, III: -sgn(Cd) Cd^2 with the filter).

The time step is the paper's 0.0075 D/U at 24 cells per D; at other resolutions
(``--cells-per-d 32``) it follows the stability limit, ``0.12 / k`` for the smallest
whole ``k`` under ``min(0.0075 x 24 / n, 0.8 x the limit)``, so that a control
interval stays 0.12 D/U of whole steps (``--dt`` must divide it too). Every
per-episode number is a mean over the late window ``t >= t_start + t_settle``
(``--t-settle``, 5 D/U); an episode that ends before it is refused.

All seeds train as one vmapped program (sharded over the devices when there are
several, and over several processes with ``--coordinator HOST:PORT --num-processes N
--process-id I``, or ``--distributed`` under a scheduler jax knows, SLURM; the first
process writes the run folder); the run folder (one run protocol,
``agents.runfolder``) holds the manifest config.json, metrics.csv, traces/, the
checkpoint of every episode, summary.json and the figures. A killed run continues
bit for bit with ``--resume RUN_DIR`` (options typed beside it must equal the stored
ones; a finished run has its summary and figures rewritten, nothing computed).
``--eval-every K`` evaluates the deterministic policy after every K-th episode and
the last, with its late-window Cd, Cl, eps1, eps2 in metrics.csv (``eval_*``) and
summary.json.
"""

from __future__ import annotations

import argparse
import sys

from agents import runfolder
from experiments import cli, flow_settings
from experiments.flow_settings import FILTER_STARTS
from jaxflow import paper

COMMAND = "experiments.drag_reduction"
#: Options that may differ on ``--resume`` (how the run is executed, not what); the
#: processes' options (``cli.DISTRIBUTED_OPTIONS``) are free in every command.
FREE = ("stop_after",)


def add_common_arguments(
    p: argparse.ArgumentParser, *, episodes: int = 10,
    explore_std: float = paper.EXPLORE_STD
):
    """Options shared by the flow-control experiments (the run folder's too)."""
    from jaxflow.envs.cylinders import PRESETS

    cli.add_flow_arguments(p, presets=PRESETS)
    g = p.add_argument_group("task")
    g.add_argument(
        "--projections",
        type=int,
        choices=(1, 2),
        default=2,
        help="2: Lily-Pad's Heun; 1: the faster lagged pressure",
    )
    g.add_argument(
        "--t-start",
        type=float,
        default=paper.T_START,
        help="control starts from the developed wake here, D/U (cached; at least one "
        "time step)",
    )
    g.add_argument(
        "--t-end", type=float, default=paper.T_END, help="end of each episode, D/U"
    )
    g.add_argument(
        "--t-settle",
        type=float,
        default=paper.T_SETTLE,
        help="D/U after the start before the late window, over which every "
        "per-episode mean is taken (t >= t_start + t_settle)",
    )
    g.add_argument(
        "--sensor-noise",
        type=float,
        default=0.0,
        help="std of Gaussian noise added to the observed (Cd, Cl)",
    )
    g.add_argument(
        "--filter-start",
        choices=FILTER_STARTS,
        default="x0",
        help="where the Kalman estimate starts each episode: x0 = 0 (the published "
        "code's) or the episode's first observation",
    )
    g.add_argument(
        "--eps-max", type=float, default=paper.EPS_MAX,
        help="largest rotation rate (<= 5)"
    )
    g = p.add_argument_group("learning")
    g.add_argument(
        "--episodes", type=cli.positive_int, default=episodes, help="episodes"
    )
    g.add_argument(
        "--seeds", type=cli.positive_int, default=1, help="seeds trained at once"
    )
    g.add_argument("--seed", type=int, default=0, help="base seed; seed i: fold_in")
    g.add_argument(
        "--eval-every",
        type=cli.positive_int,
        default=None,
        metavar="K",
        help="evaluate the deterministic policy after every K-th episode and the "
        "last (default: never)",
    )
    g.add_argument(
        "--chunk",
        type=cli.positive_int,
        default=None,
        help="actions per compiled call (default: about 5 s of work on a 2-core CPU)",
    )
    g.add_argument(
        "--updates", type=cli.positive_int, default=paper.UPDATES_PER_EPISODE,
        help="critic updates"
    )
    g.add_argument("--lr", type=float, default=paper.LEARNING_RATE,
                   help="learning rate")
    g.add_argument(
        "--batch",
        type=cli.positive_int,
        default=paper.BATCH_SIZE,
        help="batch per update (at most the run's transitions)",
    )
    cli.add_hidden_argument(g)
    g.add_argument(
        "--explore-std",
        type=float,
        default=explore_std,
        help="std of the Gaussian exploration noise on the action",
    )
    g = p.add_argument_group("reference and execution")
    g.add_argument(
        "--reference",
        type=cli.path,
        default=None,
        metavar="SWEEP_DIR",
        help="static sweep folder of the same flow (default runs/sweep-<preset>; "
        "none: two static runs measure Cd0 and the corner point)",
    )
    g.add_argument(
        "--stop-after", type=cli.positive_int, default=None, help=argparse.SUPPRESS
    )
    cli.add_distributed_arguments(p)
    cli.add_run_arguments(p, run_dir_default="runs/<reward>-<preset>-<time>")
    return p


def build_parser() -> argparse.ArgumentParser:
    from jaxflow.envs.cylinders import CASES, FILTERS

    p = cli.make_parser("python -m experiments.drag_reduction", __doc__)
    add_common_arguments(p)
    g = p.add_argument_group("reward and filter")
    g.add_argument(
        "--case",
        choices=tuple(CASES),
        default=None,
        help="the paper's case: sets the reward and the filter",
    )
    g.add_argument(
        "--reward",
        choices=("drag", "drag-lift"),
        default=None,
        help="drag: -sgn(Cd) Cd^2; drag-lift: minus 0.1 Cl^2 (default drag; the "
        "power task is python -m experiments.power_gain)",
    )
    g.add_argument(
        "--filter",
        choices=FILTERS,
        default=None,
        help="Kalman filter on the observation (default none)",
    )
    return p


def common_settings(args) -> dict:
    domain = getattr(args, "domain", None)
    return dict(
        preset=args.preset,
        cells_per_d=args.cells_per_d,
        re=args.re,
        domain=None if domain is None else tuple(domain),
        immersion=args.immersion,
        dt=args.dt,
        projections=args.projections,
        t_start=args.t_start,
        t_end=args.t_end,
        t_settle=args.t_settle,
        sensor_noise=args.sensor_noise,
        filter_start=args.filter_start,
        eps_max=args.eps_max,
        episodes=args.episodes,
        seeds=args.seeds,
        seed=args.seed,
        eval_every=args.eval_every,
        chunk=args.chunk,
        updates=args.updates,
        learning_rate=args.lr,
        batch_size=args.batch,
        hidden=tuple(args.hidden),
        explore_std=args.explore_std,
    )


def check_before_computing(settings, args) -> None:
    """What can refuse the run before anything is computed, beyond the settings'
    own checks: the memory it needs, the ``--reference`` sweep's summary, seeds that
    do not split evenly over the devices (of every process)."""
    import jax

    from agents.settings import SettingsError
    from experiments.flow_reference import find_reference

    settings.check_memory()
    find_reference(settings, args.reference)
    devices = jax.device_count()
    if devices > 1 and settings.seeds % devices:
        raise SettingsError(
            f"--seeds {settings.seeds} cannot be split evenly over the {devices} "
            f"devices ({jax.process_count()} processes); give a multiple of {devices}"
        )


def settings_from_args(args):
    from agents.settings import SettingsError
    from experiments.flow_settings import Settings

    if args.case is not None and (args.reward is not None or args.filter is not None):
        raise SettingsError(
            "--case sets the reward and the filter; give one or the other"
        )
    settings = Settings(
        **common_settings(args),
        case=args.case,
        reward=args.reward or "drag",
        filter=args.filter or "none",
    )
    check_before_computing(settings, args)
    return settings


def main(
    argv=None,
    *,
    build_settings=settings_from_args,
    parser=None,
    describe=None,
    command: str = COMMAND,
) -> int:
    """Parse, check everything checkable (exit 2 with one line on bad input), run,
    print the result."""
    from experiments import flow_control
    from jaxflow.wake import check_cache_dir

    parser = parser or build_parser()
    with cli.errors(parser):
        prep = cli.prepare(
            parser,
            argv,
            command,
            build=build_settings,
            default_dir=lambda a, s: cli.default_run_dir(f"{s.reward}-{s.preset}"),
            free=FREE,
        )
        args, settings = prep.args, prep.settings
        check_cache_dir()
        if prep.resumed:
            flow_control.check_stored(prep.run, settings)
        run = prep.start(
            total=settings.episodes,
            unit="episodes",
            extra=flow_settings.manifest_extra(settings),
        )
        results = flow_control.run(
            settings,
            run,
            progress=not args.no_progress,
            reference=args.reference,
            stop_after=args.stop_after,
        )
        runfolder.write_output_json(args.json, results)
    if not runfolder.writes_here():  # several processes: the first one reports
        return 0
    (describe or print_summary)(results)
    if results["episodes_done"] < settings.episodes:
        print(
            f"stopped after {results['episodes_done']} of {settings.episodes} "
            f"episodes; continue with: {parser.prog} --resume {prep.path}"
        )
    return 0


def print_summary(results: dict) -> None:
    per_seed = ", ".join(f"{x:.3f}" for x in results["final_cd_late_per_seed"])
    print(
        f"{results['episodes_done']} episodes; last episode's mean Cd over "
        f"t >= {results['t_late']:g} (the late window), per seed: [{per_seed}]"
    )
    evaluated = results.get("final_eval_cd_late_per_seed")
    if evaluated:
        print(
            "deterministic policy, last evaluation's late-window Cd per seed: ["
            + ", ".join(f"{x:.3f}" for x in evaluated)
            + "]"
        )
    print(
        f"wall time of the episodes {results['wall_s_episodes']:.0f} s "
        f"({results['wall_s_episodes'] / 60:.1f} min; this invocation "
        f"{results['wall_s_this_invocation']:.0f} s)"
    )
    ref = results.get("reference")
    if ref:

        def at(first):
            return ", ".join(
                f"seed {s}: " + ("not reached" if f is None else f"episode {f}")
                for s, f in enumerate(first)
            )

        print(
            f"static reference ({ref.get('source')}): Cd0 {ref['cd0']:.3f}, "
            f"Cd* {ref['cd_star']:.3f}; 95 % of the best reduction means "
            f"Cd <= {ref['target_cd_95']:.3f}: "
            f"{at(ref['first_episode_reaching_95']) or 'no episode yet'}"
        )
        if "first_eval_episode_reaching_95" in ref:
            print(
                "  deterministic evaluation: "
                f"{at(ref['first_eval_episode_reaching_95']) or 'no episode yet'}"
            )
    print_files(results)


def print_files(results: dict) -> None:
    """The run folder, its figures and its summary.json (the last lines printed)."""
    import pathlib

    run_dir = pathlib.Path(results["run_dir"])

    def short(p):
        p = pathlib.Path(p)
        return p.name if p.parent == run_dir else str(p)

    figures = results.get("figures") or []
    print(f"run folder {run_dir}")
    if figures:
        print(f"figures: {', '.join(short(p) for p in figures)}")
    print(f"summary: {results.get('summary_json', run_dir / 'summary.json')}")


if __name__ == "__main__":
    sys.exit(main())
