"""TD3 learns to cut the drag (or to maximise the power gain) in a towing tank.

    python -m jaxflow.envs.tank_emulator --port 8100 --speedup 20 &   # or a real tank
    python -m experiments.tank_drag_reduction --tank http://127.0.0.1:8100/ \\
        --episodes 10 --run-dir runs/tank-case-I
    python -m experiments.tank_drag_reduction --tank URL --case II --seeds 5 ...
    python -m experiments.tank_drag_reduction --tank URL --task power ...
    python -m experiments.tank_drag_reduction --resume runs/tank-case-I

Fan et al. (arXiv 2003.03419), Sec. 4: one 40 s tow per episode (4 s still, then 360
actions at 10 Hz), 1000 critic updates while the carriage returns. ``--case`` picks
the reward and the Kalman filter (I: -sgn(Cd) Cd^2 - 0.1 Cl^2, filtered; II: the same
unfiltered; III: -sgn(Cd) Cd^2, filtered); ``--task power`` learns eta with one action
eps2 = -eps1 and N(0, 0.01^2) exploration, Cd0 measured by a tow at zero rotation
unless ``--cd0`` gives it. The tank speaks protocol T (../shared/TANK_PROTOCOL.md);
a non-loopback tank needs its token (``--token`` or JAXFLOW_TOKEN). Seeds run one
after another (one tank); each is a run folder under RUN_DIR/seed-K, and RUN_DIR holds
their metrics together, summary.json and the figures. ``--resume`` continues a run
from its last checkpoints after a lost link or a kill.
"""

from __future__ import annotations

import argparse
import json
import os
import pathlib
import sys


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog="python -m experiments.tank_drag_reduction",
        description=__doc__,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    p.add_argument("--tank", default=None, help="the tank's URL, http://host:port/")
    p.add_argument("--token", default=None, help="shared token (or JAXFLOW_TOKEN)")
    p.add_argument("--case", default="I", help="I (default), II or III")
    p.add_argument("--task", default="drag", help="drag (default) or power")
    p.add_argument("--episodes", type=int, default=10)
    p.add_argument("--seeds", type=int, default=1, help="seeds, one after another")
    p.add_argument("--seed", type=int, default=0, help="base seed")
    p.add_argument("--eval-every", type=int, default=None)
    p.add_argument("--updates", type=int, default=1000)
    p.add_argument("--lr", type=float, default=1e-4)
    p.add_argument("--batch", type=int, default=512)
    p.add_argument("--hidden", type=int, nargs="+", default=[256, 256])
    p.add_argument(
        "--explore-std", type=float, default=None, help="0.1 (drag), 0.01 (power)"
    )
    p.add_argument(
        "--cd0", type=float, default=None, help="eta's Cd0 (default: a still tow)"
    )
    p.add_argument(
        "--reference",
        default="paper",
        help="dashed lines of the figures: paper (Cd0 1.171, Cd* 0.72) or "
        "surrogate (the emulator's static map, with its eta curve)",
    )
    p.add_argument(
        "--retries", type=int, default=3, help="aborted tows retried per seed"
    )
    p.add_argument("--timeout", type=float, default=10.0, help="seconds per call")
    p.add_argument("--run-dir", type=pathlib.Path, default=None)
    p.add_argument("--resume", type=pathlib.Path, default=None, metavar="RUN_DIR")
    p.add_argument("--json", type=pathlib.Path, default=None)
    p.add_argument("--no-progress", action="store_true")
    return p


def settings_from_args(args):
    from experiments.tank_control import TankSettings

    return TankSettings(
        tank=args.tank,
        case=args.case,
        task=args.task,
        episodes=args.episodes,
        seeds=args.seeds,
        seed=args.seed,
        eval_every=args.eval_every,
        updates=args.updates,
        learning_rate=args.lr,
        batch_size=args.batch,
        hidden=tuple(args.hidden),
        explore_std=args.explore_std,
        cd0=args.cd0,
        reference=args.reference,
        retries=args.retries,
        timeout_s=args.timeout,
    )


def main(argv=None) -> int:
    from experiments.flow_control import SettingsError
    from experiments.tank_control import run, settings_from_run
    from jaxflow.envs.tank import TankError

    parser = build_parser()
    args = parser.parse_args(argv)
    token = args.token or os.environ.get("JAXFLOW_TOKEN")
    try:
        if args.resume is not None:
            if args.run_dir is not None and args.run_dir != args.resume:
                raise SettingsError("give --resume RUN_DIR or --run-dir, not both")
            if not (args.resume / "config.json").is_file():
                raise SettingsError(f"--resume {args.resume}: not a tank run folder")
            settings = settings_from_run(args.resume)
            if args.tank is not None and args.tank != settings.tank:
                settings = settings.replace(tank=args.tank)  # the tank moved
            run_dir, resume = args.resume, True
        else:
            if args.tank is None:
                raise SettingsError("--tank URL is required (the protocol T server)")
            settings = settings_from_args(args)
            run_dir = args.run_dir or pathlib.Path("runs") / (
                f"tank-{settings.task}"
                + ("" if settings.task == "power" else f"-case-{settings.case}")
            )
            resume = False
        results = run(
            settings, run_dir, resume=resume, token=token,
            progress=not args.no_progress,
        )
    except SettingsError as err:
        parser.exit(2, f"{parser.prog}: error: {err}\n")
    except (TankError, ConnectionError, OSError) as err:
        print(f"{parser.prog}: {err}", file=sys.stderr)
        return 1
    if args.json is not None:
        args.json.write_text(json.dumps(results, indent=2))
    ref = results.get("reference") or {}
    print(f"run folder {results['run_dir']}")
    print(f"final late-window Cd per seed: {results['final_cd_late_per_seed']}")
    if ref:
        print(
            f"95 % of the best static reduction (Cd <= {ref['target_cd_95']:.3f}): "
            f"{ref['seeds_reaching_95']} of {settings.seeds} seeds, first episodes "
            f"{ref['first_episode_reaching_95']}"
        )
    if "eta_late_mean" in results:
        print(f"eta, last episode per seed: {results['eta_late_mean'][-1]}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
