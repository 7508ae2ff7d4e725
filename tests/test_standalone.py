"""The repository stands alone: nothing a user clones points into the team's shelf.

Beside the checkout the team keeps a reference shelf (``../shared``: design notes,
the style guide, the tank protocol's first draft, the paper, the Lily-Pad snapshot);
a user who clones the repository has none of it. So no tracked file outside tests/
(tests are not shipped, and may look for the snapshot there) may name a path into it
or one of its documents: what the project takes from them it states in its own
words (the tank protocol: ``docs/tank_protocol.md``), and the snapshot is a path the
user passes (``experiments.lilypad_compare --snapshot PATH``).
"""

from __future__ import annotations

import pathlib
import re
import subprocess

import pytest

ROOT = pathlib.Path(__file__).resolve().parents[1]

#: Paths into the shelf, as a file might write them.
SHELF_PATHS = (
    "../shared",
    "shared/DESIGN.md",
    "shared/TANK_PROTOCOL.md",
    "shared/STYLE.md",
    "shared/reference",
    "shared/paper",
)
#: The shelf's documents by name: the repository has no file of these names, so a
#: mention of one (``see DESIGN.md``) sends the reader to the shelf as well.
SHELF_DOCUMENTS = ("DESIGN.md", "TANK_PROTOCOL.md", "STYLE.md")


def tracked_files() -> list[str]:
    try:
        out = subprocess.run(
            ["git", "ls-files", "-z"],
            cwd=ROOT,
            capture_output=True,
            check=True,
        ).stdout
    except (OSError, subprocess.CalledProcessError) as err:
        pytest.skip(f"not a git checkout ({err})")
    return [name for name in out.decode().split("\0") if name]


def shelf_pointers(names: list[str], root: pathlib.Path = ROOT) -> list[str]:
    """``"path:line: text"`` for every line of a tracked file outside tests/ that
    points into the shelf."""
    basenames = {pathlib.PurePosixPath(n).name for n in names}
    documents = [d for d in SHELF_DOCUMENTS if d not in basenames]
    pattern = re.compile(
        "|".join(
            [re.escape(p) for p in SHELF_PATHS]
            + [r"(?<![\w/.-])" + re.escape(d) for d in documents]
            # a path joined in code: ``root / "shared" / "reference"``
            + [r"/\s*[\"']shared[\"']"]
        )
    )
    found = []
    for name in names:
        if name.startswith("tests/"):
            continue
        path = root / name
        if not path.is_file():  # deleted in the work tree, not yet in the index
            continue
        text = path.read_bytes().decode("utf-8", "replace")
        for number, line in enumerate(text.splitlines(), 1):
            if pattern.search(line):
                found.append(f"{name}:{number}: {line.strip()[:120]}")
    return found


def test_no_tracked_file_points_into_the_shelf():
    found = shelf_pointers(tracked_files())
    assert not found, (
        f"{len(found)} line(s) point into ../shared, which a clone does not have; "
        "say it in the project's own words, or point to docs/tank_protocol.md:\n"
        + "\n".join(found)
    )


def test_the_check_finds_each_form(tmp_path):
    """The check itself: each form of pointer is found, outside tests/ only, and a
    word that merely contains ``shared`` is not."""
    lines = {
        "a.md": "see [the protocol](../shared/TANK_PROTOCOL.md)",
        "b.py": '"""Facts (see ``shared/DESIGN.md``)."""',
        "c.py": "path = root / 'shared/reference/lilypad_init.bdim'",
        "d.md": "the paper (shared/paper/)",
        "e.py": "# the defaults are DESIGN.md's tank",
        "f.py": "# a token shared by both ends; shared counters",
        "h.py": 'DEFAULT = pathlib.Path(__file__).parents[2] / "shared" / "reference"',
        "tests/g.py": "ROOT / '../shared/reference'",
    }
    for name, line in lines.items():
        (tmp_path / name).parent.mkdir(parents=True, exist_ok=True)
        (tmp_path / name).write_text(line + "\n")
    found = {hit.split(":", 1)[0] for hit in shelf_pointers(list(lines), tmp_path)}
    assert found == {"a.md", "b.py", "c.py", "d.md", "e.py", "h.py"}


def test_the_tank_protocol_is_the_projects_own_document():
    doc = ROOT / "docs" / "tank_protocol.md"
    assert doc.is_file()
    text = doc.read_text()
    for method in (
        "tank.info",
        "tank.start_episode",
        "tank.step",
        "tank.end_episode",
        "tank.stop",
        "request_stochastic_action",
        "request_deterministic_action",
        "save_eval",
        "restore",
    ):
        assert f"`{method}`" in text, method
