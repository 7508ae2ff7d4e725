"""The runner of ``python -m experiments.reproduce``: the studies' parts run one after
another in the study folder, the manifest's state, and the blocks of RESULTS.md.

* :func:`run`: every part of the settings' studies (a finished part skipped, an
  unfinished one continued), the manifest's wall times and machines after every
  part, ``DIR/RESULTS.generated.md`` after every study, ``--into`` at the end;
* :func:`run_part`: one part, its command's ``main`` in this process, with the tank
  emulator (:func:`emulator`) when it drives one;
* :func:`block`, :func:`generated`, :func:`write_generated`: the finished studies'
  blocks; :func:`write_into`: the merge into RESULTS.md;
* :func:`tables_from`: ``--tables-from DIR``, the blocks of a folder read only.

The studies (a name to its :class:`~experiments.studies.common.Study`, in their
order) are given by the command.
"""

from __future__ import annotations

import contextlib
import dataclasses
import importlib
import os
import pathlib
import platform
import sys
import time

from agents import runfolder
from experiments.studies.common import (
    Part,
    Study,
    framed,
    read_blocks,
    replace_blocks,
)
from experiments.studies.folders import folder_status
from jaxflow import files

COMMAND = "experiments.reproduce"
GENERATED = "RESULTS.generated.md"


@dataclasses.dataclass(frozen=True)
class ReproduceSettings:
    only: tuple[str, ...] | None  # None: every study (so a later study joins a resume)
    small: bool

    def to_dict(self):
        return {
            "only": None if self.only is None else list(self.only),
            "small": self.small,
        }

    def names(self, studies: dict[str, Study]) -> tuple[str, ...]:
        """The studies to run, in their order."""
        return tuple(studies) if self.only is None else self.only


def build_settings(args) -> ReproduceSettings:
    return ReproduceSettings(
        None if args.only is None else tuple(args.only), bool(args.small)
    )


# -- running ---------------------------------------------------------------------------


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
    # the part's command runs in this process, named by its Part: a kill -9 of the
    # study stops its part with it (a child process would outlive it and hold the
    # part's folder against the study's --resume)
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


def run(prep, studies: dict[str, Study]) -> dict:
    """Run the prepared command line's studies (``cli.prepare``'s result) in its
    folder; their wall times and names, in the order they finished."""
    if prep.args.into is not None and not prep.args.into.is_file():
        raise runfolder.RunError(f"--into {prep.args.into}: no such file")
    settings = prep.settings
    names = settings.names(studies)
    run = prep.start(total=len(names), unit="studies")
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
                total=len(names), desc="studies", unit="study", initial=len(done)
            )
        for name in names:
            study = studies[name]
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
            run.progress(len(done), studies_done=done, wall_s=wall, machines=machines)
            write_generated(studies, run.path, settings, finished_walls(), machines)
        if bar is not None:
            bar.close()
        text = write_generated(studies, run.path, settings, finished_walls(), machines)
        if prep.args.into is not None:
            write_into(prep.args.into, text)
        run.finish()
    return {"wall_s": wall, "studies": done}


# -- the blocks ------------------------------------------------------------------------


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
    return framed(
        study.name,
        f"*{study.what}.* Regenerate alone: `python -m {COMMAND} --only "
        f"{study.name}{flags} --run-dir DIR`. Runs: "
        + "; ".join(
            p.command_line(f"DIR/{study.name}/{p.name}").replace(str(run_dir), "DIR")
            for p in parts
        )
        + f". Machine: {machine_text or machine()}. Wall time {wall / 60:.1f} min.\n\n"
        f"{body.rstrip()}\n",
    )


def generated(
    studies: dict[str, Study],
    run_dir: pathlib.Path,
    settings: ReproduceSettings,
    wall: dict,
    machines: dict | None = None,
) -> str:
    """The blocks of the finished studies (those with a wall time), in order."""
    blocks = []
    for name in settings.names(studies):
        if name not in wall:
            continue
        study = studies[name]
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
    studies: dict[str, Study],
    run_dir: pathlib.Path,
    settings: ReproduceSettings,
    wall: dict,
    machines: dict | None = None,
) -> str:
    text = generated(studies, run_dir, settings, wall, machines)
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


def tables_from(args, studies: dict[str, Study]) -> int:
    """``--tables-from DIR``: the blocks of DIR's finished studies, read only."""
    folder = args.tables_from
    manifest = runfolder.read_json(
        folder / runfolder.MANIFEST, what="reproduce manifest"
    )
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
    text = generated(studies, folder, settings, wall, state.get("machines"))
    if args.into is None:
        print(text, end="")
    else:
        write_into(args.into, text)
        print(f"{args.into}: blocks of {', '.join(sorted(wall))} from {folder}")
    return 0
