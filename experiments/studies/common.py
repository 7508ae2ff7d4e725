"""What the studies share: a study and its parts (:class:`Study`, :class:`Part`), the
two sizes (:data:`PAPER`, the paper's, and :data:`SMALL`, minutes for CI), the
markdown of the tables (:func:`table`, :func:`cell`, :func:`mean_std`), a part's
summary, the ``--reference`` to the study's own sweep, and the markers that frame a
study's block in RESULTS.md (:func:`framed`, :data:`BLOCK`, :func:`read_blocks`,
:func:`replace_blocks`)."""

from __future__ import annotations

import dataclasses
import io
import pathlib
import re
from collections.abc import Callable

from agents import runfolder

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
    #: the tank emulator's options, when the part drives one (the runner starts it on
    #: a free port for the part and gives its address as ``--tank``)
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


# -- markdown --------------------------------------------------------------------------


def table(header: list[str], rows: list[list]) -> str:
    out = io.StringIO()
    out.write("| " + " | ".join(header) + " |\n")
    out.write("|" + "---|" * len(header) + "\n")
    for r in rows:
        out.write("| " + " | ".join(cell(v) for v in r) + " |\n")
    return out.getvalue()


def cell(v) -> str:
    if v is None:
        return "–"
    if isinstance(v, float):
        if v != v:  # NaN
            return "–"
        return f"{v:.3f}".replace("-", "−")
    return str(v)


def mean_std(x: list[float], digits: int = 3) -> str:
    import numpy as np

    m, sd = float(np.mean(x)), float(np.std(x))
    return f"{m:.{digits}f} ± {sd:.{digits}f}".replace("-", "−")


def per_episode(summary: dict, key: str) -> list[list]:
    """One row per episode: its number (from 1), then the values of ``key``."""
    values = summary.get(key) or []
    return [[e + 1, *row] for e, row in enumerate(values)]


# -- the parts' folders ----------------------------------------------------------------


def summary(folder: pathlib.Path) -> dict:
    return runfolder.read_json(folder / "summary.json", what="summary")


def sweep_of(folder: pathlib.Path, preset: str) -> tuple[str, ...]:
    """``--reference`` to the study's sweep of ``preset``, once it exists."""
    sweep = folder.parent / f"sweep-{preset}" / "sweep"
    return ("--reference", str(sweep)) if (sweep / "summary.json").is_file() else ()


# -- the blocks ------------------------------------------------------------------------


def framed(name: str, text: str) -> str:
    """``text`` (ending in a newline) between the block markers of ``name``."""
    return f"<!-- reproduce: {name} -->\n{text}<!-- /reproduce: {name} -->"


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

