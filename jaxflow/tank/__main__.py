"""``python -m jaxflow.tank``: the tank emulator's server (protocol T), or with
``--drive-agent URL`` the paper's lab client against an agent server (protocol A).

See :mod:`jaxflow.tank.emulator` and :mod:`jaxflow.tank.lab`; ``--help`` lists every
option with its default.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import signal
import sys

from jaxflow import config, files, paper
from jaxflow.tank import rpc
from jaxflow.tank.cfd import CFD_PRESETS, CfdBackend
from jaxflow.tank.emulator import TankEmulator
from jaxflow.tank.lab import AgentError, drive_agent
from jaxflow.tank.protocol import TankFacts, load_calibration
from jaxflow.tank.surrogate import DEFAULT_NOISE_STD

#: Options of the drive mode only (refused without ``--drive-agent``).
DRIVE_ONLY = ("episodes", "calibration", "restore", "eval_every", "json")


class _HelpFormatter(
    argparse.RawDescriptionHelpFormatter, argparse.ArgumentDefaultsHelpFormatter
):
    """The description as written, and every set default (unless the help says it)."""

    def _get_help_string(self, action):
        text = action.help or ""
        if (
            "default" in text
            or action.default is None
            or action.default is argparse.SUPPRESS
            or action.default is False
        ):
            return text
        return super()._get_help_string(action)


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog="python -m jaxflow.tank",
        description=(
            "Emulate the paper's towing tank: serve protocol T (default), or drive\n"
            "a protocol A agent server as the lab client does (--drive-agent URL).\n"
            "See docs/tank_protocol.md.\n\n"
            "    python -m jaxflow.tank --port 8100 --speedup 20\n"
            "    python -m jaxflow.tank --lockstep \\\n"
            "        --drive-agent http://127.0.0.1:8000/ --episodes 3\n\n"
            "The emulator writes no run folder: --log PATH appends its JSON-lines\n"
            "events to PATH (its folder must exist); the drive mode prints one\n"
            "JSON line per episode (--no-progress: none), --json PATH writes them.\n\n"
            "The shared token (required to bind any address but loopback, and to\n"
            "reach an agent server that has one): --token-file PATH or\n"
            "$JAXFLOW_TOKEN; --token TOKEN works too, but every user of the\n"
            "machine sees it in `ps`."
        ),
        formatter_class=_HelpFormatter,
    )
    p.add_argument(
        "--host",
        default="127.0.0.1",
        help="address to bind, IPv4 or IPv6 (127.0.0.1, ::1 and localhost are "
        "loopback; any other needs the token)",
    )
    p.add_argument(
        "--port",
        type=int,
        default=8001,
        help="port (beside protocol A's 8000; 0: pick a free one)",
    )
    rpc.add_token_arguments(p)
    p.add_argument(
        "--speedup",
        type=float,
        default=1.0,
        help="tank time runs S times faster than wall time; with --lockstep it "
        "scales only the carriage return",
    )
    p.add_argument(
        "--lockstep",
        action="store_true",
        help="no real-time pacing: each step advances one interval at once (drive "
        "mode: no waiting between intervals)",
    )
    p.add_argument(
        "--watchdog-s",
        type=float,
        default=2.0,
        help="with --lockstep: wall seconds of silence before the watchdog stops "
        "the motors",
    )
    p.add_argument(
        "--reset-s",
        type=float,
        default=None,
        help="carriage return pause, tank seconds (default 120; 0 with --lockstep)",
    )
    p.add_argument(
        "--tow-s",
        type=float,
        default=40.0,
        help="whole tow, still part included, tank seconds",
    )
    p.add_argument(
        "--still-s",
        type=float,
        default=4.0,
        help="cylinders held still at the start, tank seconds",
    )
    p.add_argument("--seed", type=int, default=0, help="surrogate seed (default 0)")
    p.add_argument(
        "--sensor-noise",
        type=float,
        default=DEFAULT_NOISE_STD,
        help="std of the 10 Hz averages' noise (the published Kalman filter's "
        "R = 11 is 3.32)",
    )
    p.add_argument(
        "--backend",
        choices=("surrogate", "cfd"),
        default="surrogate",
        help="physics: the fast surrogate or the CFD environment (slow, imports "
        "JAX; use with --lockstep)",
    )
    p.add_argument(
        "--preset",
        choices=CFD_PRESETS,
        default="paper",
        help="flow preset of the cfd backend",
    )
    p.add_argument(
        "--cells-per-d",
        type=int,
        default=paper.CELLS_PER_D,
        metavar="N",
        help=f"grid resolution of the cfd backend (>= {config.MIN_CELLS_PER_D})",
    )
    p.add_argument(
        "--log",
        default=None,
        metavar="PATH",
        help="JSON-lines event log, appended to (its folder must exist)",
    )
    p.add_argument("--log-steps", action="store_true", help="log every tank.step too")
    a = p.add_argument_group("protocol A (drive an agent server)")
    a.add_argument(
        "--drive-agent",
        metavar="URL",
        default=None,
        help="play the lab client against the agent server at URL",
    )
    a.add_argument("--episodes", type=int, default=None, help="training episodes")
    a.add_argument(
        "--mode",
        choices=("voltage", "string"),
        default="voltage",
        help="payload: 6n raw volts (the tank client) or 'Cl_Cd' strings (the "
        "simulation client)",
    )
    a.add_argument(
        "--calibration",
        default=None,
        help="6x6 calibration matrix file (default: the example one)",
    )
    a.add_argument(
        "--updates", type=int, default=paper.UPDATES_PER_EPISODE,
        help="train(N) per episode",
    )
    a.add_argument(
        "--eval-every",
        type=int,
        default=None,
        metavar="K",
        help="a deterministic episode every K training episodes (default: none)",
    )
    a.add_argument(
        "--restore",
        type=int,
        default=None,
        metavar="K",
        help="start with init(K): the agent restores its checkpoint K (default: "
        "init(-1), a fresh agent)",
    )
    a.add_argument(
        "--timeout",
        type=float,
        default=600.0,
        help="seconds to wait for any one agent call",
    )
    a.add_argument(
        "--json",
        default=None,
        metavar="PATH",
        help="also write the episodes' results to PATH",
    )
    a.add_argument(
        "--no-progress",
        action="store_true",
        help="no JSON line per episode on stdout",
    )
    return p


def _facts_from(args, p) -> TankFacts:
    reset = args.reset_s
    if reset is None:
        reset = 0.0 if args.lockstep else 120.0
    try:
        return TankFacts(still_s=args.still_s, tow_s=args.tow_s, reset_s=reset)
    except ValueError as err:
        p.error(f"--still-s, --tow-s, --reset-s: {err}")


def _check_file(p, flag: str, path) -> None:
    """An output file: not a folder, in an existing writable folder."""
    if path is None:
        return
    if not str(path).strip():
        p.error(f"{flag}: an empty path")
    path = os.path.abspath(path)
    folder = os.path.dirname(path)
    if os.path.isdir(path):
        p.error(f"{flag} {path} is a directory; give a file name")
    if not os.path.isdir(folder):
        p.error(f"{flag} {path}: folder {folder} does not exist")
    if not os.access(folder, os.W_OK) or (
        os.path.exists(path) and not os.access(path, os.W_OK)
    ):
        p.error(f"{flag} {path} is not writable")


def _check_options(args, p) -> None:
    for name in ("speedup", "watchdog_s", "timeout"):
        v = getattr(args, name)
        if not (math.isfinite(v) and v > 0):
            p.error(f"--{name.replace('_', '-')} must be a finite number > 0, got {v}")
    if not (math.isfinite(args.sensor_noise) and args.sensor_noise >= 0):
        p.error(f"--sensor-noise must be a finite number >= 0, got {args.sensor_noise}")
    if not 0 <= args.port <= 65535:
        p.error(f"--port must be in 0..65535, got {args.port}")
    if args.cells_per_d < config.MIN_CELLS_PER_D:
        p.error(
            f"--cells-per-d {args.cells_per_d}: fewer than "
            f"{config.MIN_CELLS_PER_D} cells per D do not resolve the control "
            "cylinders (d = D/8)"
        )
    if args.drive_agent is None:
        given = [n for n in DRIVE_ONLY if getattr(args, n) is not None]
        if given:
            flags = ", ".join("--" + n.replace("_", "-") for n in given)
            p.error(f"{flags}: options of the drive mode; give --drive-agent URL")
    _check_file(p, "--log", args.log)
    _check_file(p, "--json", args.json)


def _token(args, p) -> str | None:
    """The token of ``--token``, ``--token-file`` or $JAXFLOW_TOKEN (rpc.token_from)."""
    try:
        return rpc.token_from(args.token, args.token_file)
    except ValueError as err:
        p.error(str(err))


def _main_serve(args, p) -> int:
    facts = _facts_from(args, p)
    token = _token(args, p)
    try:
        rpc.check_bind(args.host, token)
    except ValueError as err:
        p.error(str(err))
    backend = None
    if args.backend == "cfd":
        try:
            backend = CfdBackend(
                facts,
                args.seed,
                noise_std=args.sensor_noise,
                preset=args.preset,
                cells_per_d=args.cells_per_d,
            )
        except ValueError as err:
            p.error(f"--backend cfd: {err}")
        facts = facts.replace(eps_max=backend.eps_max)
        backend.facts = facts
    emulator = TankEmulator(
        facts,
        backend,
        seed=args.seed,
        noise_std=args.sensor_noise,
        speedup=args.speedup,
        lockstep=args.lockstep,
        watchdog_s=args.watchdog_s,
        log=args.log,
        log_steps=args.log_steps,
    )
    try:
        server = rpc.Server(args.host, args.port, token=token)
    except OSError as err:
        emulator.close()
        print(
            f"tank emulator: cannot listen on {args.host}:{args.port}: {err}",
            file=sys.stderr,
        )
        return 1
    for name, method in emulator.methods().items():
        server.register_function(method, name)

    def terminate(signum, frame):
        raise KeyboardInterrupt

    signal.signal(signal.SIGTERM, terminate)
    emulator.log(
        "listening",
        host=args.host,
        port=server.port,
        lockstep=args.lockstep,
        speedup=args.speedup,
        backend=args.backend,
    )
    print(
        f"tank emulator listening on {rpc.url_for(args.host, server.port)}", flush=True
    )
    try:
        server.serve_forever(poll_interval=0.2)
    except KeyboardInterrupt:
        pass
    finally:
        server.server_close()
        emulator.close()
    return 0


def _main_drive(args, p) -> int:
    if args.episodes is None or args.episodes < 1:
        p.error("--drive-agent needs --episodes N (N >= 1)")
    if args.updates < 0:
        p.error(f"--updates must be >= 0, got {args.updates}")
    if args.eval_every is not None and args.eval_every < 1:
        p.error(f"--eval-every must be >= 1, got {args.eval_every}")
    if args.restore is not None and args.restore < 0:
        p.error(f"--restore must be a checkpoint number >= 0, got {args.restore}")
    facts = _facts_from(args, p)
    cal = None
    if args.calibration is not None:
        try:
            cal = load_calibration(args.calibration)
        except ValueError as err:
            p.error(str(err))
    token = _token(args, p)
    try:
        rpc.connect(args.drive_agent, token=token)
    except ValueError as err:
        p.error(f"--drive-agent: {err}")

    def show(result):
        if not args.no_progress:
            print(json.dumps(result), flush=True)

    try:
        results = drive_agent(
            args.drive_agent,
            args.episodes,
            mode=args.mode,
            calibration=cal,
            updates=args.updates,
            eval_every=args.eval_every or 0,
            speedup=args.speedup,
            lockstep=args.lockstep,
            facts=facts,
            seed=args.seed,
            noise_std=args.sensor_noise,
            resume_from=args.restore,
            token=token,
            timeout=args.timeout,
            log=args.log,
            on_episode=show,
        )
    except AgentError as err:
        print(f"tank emulator: stopped: {err}", file=sys.stderr)
        return 1
    except KeyboardInterrupt:
        return 130
    if args.json is not None:
        files.atomic_write(args.json, json.dumps(results, indent=2))
    return 0


def main(argv=None) -> int:
    p = build_parser()
    args = p.parse_args(argv)
    _check_options(args, p)
    if args.drive_agent is not None:
        return _main_drive(args, p)
    return _main_serve(args, p)


if __name__ == "__main__":
    sys.exit(main())
