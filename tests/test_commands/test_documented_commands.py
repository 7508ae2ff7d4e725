"""Every command line the documents show still parses.

README.md, RESULTS.md, VALIDATION.md, BENCHMARKS.md and docs/ name commands as
``python -m MODULE OPTIONS`` (in code blocks, tables and prose, continued over lines
with a backslash); each is parsed by its command's own parser, without running it,
so a renamed or dropped flag fails here, naming the document and the line.
"""

from __future__ import annotations

import contextlib
import importlib
import io
import pathlib
import re
import shlex

import pytest

ROOT = pathlib.Path(__file__).resolve().parents[2]
DOCUMENTS = ["README.md", "RESULTS.md", "VALIDATION.md", "BENCHMARKS.md"] + sorted(
    str(p.relative_to(ROOT)) for p in (ROOT / "docs").glob("*.md")
)
COMMAND = re.compile(r"python -m ((?:experiments|agents|jaxflow)(?:\.\w+)*)(.*)", re.S)
#: What a document writes for "your value here" (``DIR``, ``<name>``, ``[--opt]``,
#: ``...``, ``a|b``, a shell variable): a command with one shows a form, not a
#: command to run.
PLACEHOLDER = re.compile(r"<[^>]*>|\.\.\.|…|\[|\$|\||(?<![\w-])[A-Z][A-Z_]*(?![\w-])")
#: Fenced code blocks, and inline code spans (which may wrap over lines).
FENCED = re.compile(r"^```[^\n]*\n(.*?)^```", re.S | re.M)
INLINE = re.compile(r"(?<!`)`([^`]+)`(?!`)")


def _snippets(text: str):
    """(offset, code) of every shell line of a fenced block (backslash continuations
    joined) and every inline code span outside the blocks."""
    for m in FENCED.finditer(text):
        offset = m.start(1)
        for chunk in re.split(r"(?<!\\)\n", m.group(1)):
            yield offset, " ".join(chunk.replace("\\\n", " ").split())
            offset += len(chunk) + 1
    outside = FENCED.sub(lambda m: " " * len(m.group(0)), text)
    for m in INLINE.finditer(outside):
        yield m.start(1), " ".join(m.group(1).split())


def documented() -> list[tuple[str, int, str, list[str]]]:
    """(document, line, module, argv) of every command the documents show."""
    out = []
    for name in DOCUMENTS:
        text = (ROOT / name).read_text()
        for offset, code in _snippets(text):
            m = COMMAND.search(code)
            if m is None:
                continue
            rest = m.group(2).split(" # ")[0].split(" && ")[0].strip().rstrip("&")
            if PLACEHOLDER.search(rest):
                continue
            try:
                argv = shlex.split(rest)
            except ValueError:  # an unbalanced quote: not a whole command
                continue
            out.append((name, text.count("\n", 0, offset) + 1, m.group(1), argv))
    return out


def parser_of(module: str):
    mod = importlib.import_module(
        module if module != "jaxflow.tank" else "jaxflow.tank.__main__"
    )
    return mod.build_parser()


CASES = documented()


def test_the_documents_name_commands():
    modules = {m for _, _, m, _ in CASES}
    assert {"experiments.drag_reduction", "experiments.reproduce"} <= modules


@pytest.mark.parametrize(
    "document, line, module, argv",
    CASES,
    ids=[f"{d}:{n}" for d, n, _, _ in CASES],
)
def test_documented_command_parses(document, line, module, argv):
    parser = parser_of(module)
    err = io.StringIO()
    try:
        with contextlib.redirect_stderr(err), contextlib.redirect_stdout(io.StringIO()):
            parser.parse_args(argv)
    except SystemExit as stop:
        assert stop.code == 0, (
            f"{document}:{line}: python -m {module} {' '.join(argv)}: "
            f"{err.getvalue().strip()}"
        )
