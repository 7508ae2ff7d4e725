"""Gradient-based control beside RL: the static optimum and a closed-loop policy found
by the solver's gradient.

    python -m experiments.gradient_control static --preset paper
    python -m experiments.gradient_control windows --windows 1,4,16,64 --starts 3
    python -m experiments.gradient_control policy --window 16 --td3 runs/drag-paper-s1
    python -m experiments.gradient_control policy --resume runs/gradient-policy-...

Each subcommand writes a run folder of its own (the one run protocol,
``agents.runfolder``): ``--run-dir DIR`` a new (absent or empty) folder,
``--resume DIR`` continues it (options typed beside it must equal the stored
ones; a finished run only has its summary and figure rewritten), ``--json PATH``
the summary as JSON. Every subcommand takes the flow options (``--preset``,
``--cells-per-d``, ``--re``, ``--domain LxH``, ``--immersion``, ``--dt``; without
``--dt``: 0.0075 D/U at 24 cells per D, elsewhere from the stability limit, a whole
number of steps per 0.12 D/U control interval). Inputs are checked before anything
is computed: the flow and the windows, ``--reference`` (a sweep of the same flow),
``--td3`` (a run folder of ``experiments.drag_reduction`` with its summary), the
wake cache.

``static``: Fan et al. (arXiv 2003.03419), Fig. 2 find the best constant rotation by a
13 x 13 sweep of constant-rotation runs. Here the same objective, the main cylinder's
mean Cd over ``--t-average`` D/U after ``--t-settle`` D/U from the developed wake at
``--t-start`` (the static sweep's measurement), is descended by projected Adam on
(eps1, eps2) in the box from (``--eps1``, ``--eps2``), with the gradient by reverse
mode through the checkpointed rollout (``jaxflow.control``). The run folder holds
``config.json`` (the manifest), ``metrics.csv`` (per iteration: eps, Cd, gradient,
wall time; a resume replays it exactly and goes on), ``summary.json`` (the point, its
Cd, the cost in solver-step equivalents against the sweep's) and
``gradient_static.png`` (the objective and eps per iteration, and the path drawn on
the static Cd map when a sweep of the same flow exists: ``runs/sweep-<preset>`` or
``--reference``). The cost of an iteration in solver-step equivalents is measured, not
assumed: the wall time of one value-and-gradient evaluation over that of the forward
rollout alone, times the rollout's steps.

``policy``: TD3's actor (2 x 256, tanh) trained on the main job's task by truncated
backpropagation through the environment over windows of ``--window`` actions
(``agents.bptt``), a gradient step after every window; the run folder
(``experiments.gradient.policy``) holds ``config.json``, ``windows.csv``,
``metrics.csv``, ``traces/``, a checkpoint after every episode, ``summary.json``
(episodes and wall time to 95 % of the static reduction, against ``--td3 RUN_DIR``) and
``gradient_policy.png``.

``windows``: the norm of the window objective's gradient and the agreement between
gradients from different start states, against the window length (``--windows``, a
comma list); ``windows_study.csv`` and ``gradients.npz`` after every length.
"""

from __future__ import annotations

import sys

from agents import runfolder
from experiments import cli
from experiments.gradient import options, policy, runs, settings, static, windows

#: Each subcommand's library function, given the checked command line.
RUN = {"static": static.run_prepared, "policy": policy.run_prepared,
       "windows": windows.run_prepared}


def build_parser():
    """The command with its three subcommands (``--help`` of each shows its options
    and defaults)."""
    p = cli.make_parser(options.PROG, __doc__)
    sub = p.add_subparsers(dest="what", required=True,
                           metavar="{static,policy,windows}")
    for what, text in options.HELP.items():
        options.ADD[what](sub.add_parser(what, help=text, description=f"{text}.",
                                         formatter_class=cli.HelpFormatter))
    return p


def print_static(summary: dict) -> None:
    n = summary["forward_steps_per_iteration"]
    print(f"best point eps = ({summary['point'][0]:+.3f}, {summary['point'][1]:+.3f}),"
          f" Cd {summary['cd']:.4f}, after {summary['iterations']} iterations")
    print(f"cost: {summary['solver_step_equivalents']:.0f} solver-step equivalents "
          f"({summary['gradient_over_forward_time']:.2f} x a forward rollout of "
          f"{n} steps per iteration)")
    if "sweep" in summary:
        s = summary["sweep"]
        print(f"sweep: best eps ({s['best']['eps1']:+.2f}, {s['best']['eps2']:+.2f}), "
              f"Cd {s['best']['cd']:.4f}, {s['points']} points = {s['solver_steps']} "
              f"solver steps (169 points: {s['points_169_solver_steps']})")
    print(f"run folder {summary['run_dir']}, figure {summary['figure']}")


def print_policy(summary: dict) -> None:
    first = summary["first_episode_at_95"]
    wall = summary["wall_s_to_95"]
    print(f"gradient policy: final Cd {summary['final_cd_late']:.4f} at eps "
          f"({summary['final_eps_late'][0]:+.2f}, {summary['final_eps_late'][1]:+.2f})"
          f", first episode at 95 %: {first}, wall to it "
          f"{'-' if wall is None else f'{wall:.0f} s'}")
    for s in summary.get("td3", {}).get("per_seed", []):
        wall = s["wall_s_to_95"]
        print(f"TD3 seed {s['seed']}: first episode at 95 %: "
              f"{s['first_episode_at_95']}, wall to it "
              f"{'-' if wall is None else f'{wall:.0f} s'}, final Cd "
              f"{s['final_cd_late']:.4f}")
    print(f"run folder {summary['run_dir']}")


def print_windows(summary: dict) -> None:
    """The study's table (``windows_study.csv``), as RESULTS.md quotes it."""
    print("| k (actions) | window (D/U) | gradient norm, median [min, max] | mean "
          "cosine between starts | mean cosine to the longest window, same start | "
          "s per gradient |")
    print("|---|---|---|---|---|---|")
    for r in summary["rows"]:
        print(f"| {r['window']} | {r['window_t']:.3g} | {r['norm_median']:.3g} "
              f"[{r['norm_min']:.3g}, {r['norm_max']:.3g}] | {r['cosine_mean']:.2f} | "
              f"{r['cosine_to_longest']:.2f} | {r['wall_s']:.3g} |")
    print(f"run folder {summary['run_dir']}")


PRINT = {"static": print_static, "policy": print_policy, "windows": print_windows}


def main(argv=None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    what = build_parser().parse_args(argv).what  # --help, a missing or bad subcommand
    parser = options.sub_parser(what)
    with cli.errors(parser):
        prep = cli.prepare(parser, argv[argv.index(what) + 1:], runs.COMMANDS[what],
                           build=lambda a: settings.from_args(what, a),
                           default_dir=options.default_dir(what))
        summary = RUN[what](prep)
        PRINT[what](summary)
        runfolder.write_output_json(prep.args.json, summary)
    return 0


if __name__ == "__main__":
    sys.exit(main())
