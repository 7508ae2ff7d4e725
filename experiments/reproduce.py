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

import sys

from agents import runfolder
from agents.settings import SettingsError
from experiments import cli
from experiments.studies import (
    ablation,
    gradient_policy,
    gradient_static,
    mainjob,
    pendulum,
    power,
    runner,
    sweep,
    tank,
)
from experiments.studies.common import Study

#: The studies, in the order they run and their blocks appear.
STUDIES: dict[str, Study] = {
    st.name: st
    for st in (
        sweep.study("paper"),
        sweep.study("published_code"),
        mainjob.study("paper"),
        mainjob.study("published_code"),
        power.STUDY,
        pendulum.STUDY,
        tank.STUDY,
        gradient_static.STUDY,
        gradient_policy.STUDY,
        ablation.STUDY,
    )
}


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


def main(argv=None) -> int:
    parser = build_parser()
    argv = list(sys.argv[1:] if argv is None else argv)
    if "--list" in argv:
        for st in STUDIES.values():
            print(f"{st.name:24s} {st.what}")
        return 0
    if any(a == "--tables-from" or a.startswith("--tables-from=") for a in argv):
        with cli.errors(parser):
            return runner.tables_from(parser.parse_args(argv), STUDIES)
    with cli.errors(parser):
        prep = cli.prepare(
            parser,
            argv,
            runner.COMMAND,
            build=runner.build_settings,
            free=("into",),
            outputs=("json", "into"),
        )
        result = runner.run(prep, STUDIES)
        total = sum(result["wall_s"].values())
        print(
            f"{len(result['studies'])} studies in {total / 60:.1f} min; blocks in "
            f"{prep.path / runner.GENERATED}"
        )
        runfolder.write_output_json(prep.args.json, result)
    return 0


if __name__ == "__main__":
    try:
        sys.exit(main())
    except SettingsError as err:  # pragma: no cover - main reports these itself
        sys.exit(f"error: {err}")
