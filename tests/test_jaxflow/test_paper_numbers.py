"""The paper's numbers are written once, in ``jaxflow/paper.py``.

A search of the library's source (jaxflow, agents, experiments) for each number's
literal where it is *written as a value*: a dataclass or NamedTuple field, a module or
class constant, a function's or a parser flag's default, a keyword argument, a dict
entry. Numbers distinctive enough to mean one thing (0.0075, 3.66, 1.171, ...) count
wherever they stand in code; common ones (5, 80, 256, 0.99, ...) count only where the
name they are given is the paper's concept (``eps_max``, ``t_start``, ``hidden``,
``gamma``, ...). Docstrings and comments may quote a number; code may not repeat it.
"""

from __future__ import annotations

import ast
import re
from pathlib import Path

import pytest

from jaxflow import paper

ROOT = Path(__file__).resolve().parents[2]
TABLE = ROOT / "jaxflow" / "paper.py"
PACKAGES = ("jaxflow", "agents", "experiments")

#: (the table's name, value, names it goes by where it is a default; None: anywhere)
NUMBERS = [
    ("RE", paper.RE, r"re|reynolds"),
    ("CELLS_PER_D", paper.CELLS_PER_D, r"cells(_per_d)?|n_cells"),
    ("LENGTH", paper.LENGTH, r"length"),
    ("HEIGHT", paper.HEIGHT, r"height"),
    ("DT", paper.DT, None),
    ("STEPS_PER_ACTION", paper.STEPS_PER_ACTION, r"steps_per_(action|interval)"),
    ("ACTION_DT", paper.ACTION_DT, None),
    ("EPS_MAX", paper.EPS_MAX, r"eps_max|max_rotation"),
    ("T_START", paper.T_START, r"t_start|t_wake|wake_time"),
    ("T_END", paper.T_END, r"t_end"),
    ("T_SETTLE", paper.T_SETTLE, r"t_settle"),
    ("D_RATIO", paper.D_RATIO, None),
    ("GAP", paper.GAP, r"gap"),
    ("GAP_PUBLISHED", paper.GAP_PUBLISHED, r"gap"),
    ("CL_WEIGHT", paper.CL_WEIGHT, r"cl_weight"),
    ("HIDDEN", paper.HIDDEN, r"hidden"),
    ("LEARNING_RATE", paper.LEARNING_RATE, r"lr|learning_rate"),
    ("BATCH_SIZE", paper.BATCH_SIZE, r"batch(_size)?"),
    ("GAMMA", paper.GAMMA, r"gamma"),
    ("TAU", paper.TAU, r"tau"),
    ("TARGET_NOISE", paper.TARGET_NOISE, r"target(_policy)?_noise"),
    ("NOISE_CLIP", paper.NOISE_CLIP, r"(target_)?noise_clip"),
    ("POLICY_DELAY", paper.POLICY_DELAY, r"policy_delay"),
    ("BUFFER_CAPACITY", paper.BUFFER_CAPACITY, r"capacity|buffer(_size)?"),
    ("UPDATES_PER_EPISODE", paper.UPDATES_PER_EPISODE, r"(n_)?updates(_per_episode)?"),
    ("EXPLORE_STD", paper.EXPLORE_STD, r"explore(_std)?|expl_noise"),
    ("EXPLORE_STD_POWER", paper.EXPLORE_STD_POWER, r"explore(_std)?(_power)?"),
    ("KALMAN_Q", paper.KALMAN_Q, r"q|kalman_q"),
    ("KALMAN_R", paper.KALMAN_R, r"r|kalman_r"),
    ("TANK_RE", paper.TANK_RE, None),
    ("TANK_EPS_MAX", paper.TANK_EPS_MAX, None),
    ("TANK_C_F", paper.TANK_C_F, None),
    ("TANK_CD0", paper.TANK_CD0, None),
    ("TANK_CD_STAR", paper.TANK_CD_STAR, r"cd_star|cd_min|best_cd"),
]


def _number(node) -> object:
    """The number (or tuple of numbers) a node writes, else None."""
    if isinstance(node, ast.Constant) and type(node.value) in (int, float):
        return node.value
    if isinstance(node, ast.UnaryOp) and isinstance(node.op, ast.USub):
        inner = _number(node.operand)
        return None if inner is None or isinstance(inner, tuple) else -inner
    if isinstance(node, ast.Tuple | ast.List) and node.elts:
        items = tuple(_number(e) for e in node.elts)
        return None if any(i is None for i in items) else items
    return None


def _flag_name(call: ast.Call) -> str | None:
    for arg in call.args:
        if isinstance(arg, ast.Constant) and isinstance(arg.value, str):
            if arg.value.startswith("--"):
                return arg.value[2:].replace("-", "_")
    return None


def written(tree: ast.AST):
    """Yield (line, name, number) for every number the module writes as a value;
    ``name`` is what it is bound to (None where nothing names it)."""
    for node in ast.walk(tree):
        if isinstance(node, ast.AnnAssign) and node.value is not None:
            target = node.target
            name = target.id if isinstance(target, ast.Name) else None
            yield node.lineno, name, _number(node.value)
        elif isinstance(node, ast.Assign):
            for target in node.targets:
                if isinstance(target, ast.Name):
                    yield node.lineno, target.id, _number(node.value)
        elif isinstance(node, ast.FunctionDef | ast.AsyncFunctionDef | ast.Lambda):
            args = node.args
            positional = args.posonlyargs + args.args
            for arg, default in zip(
                positional[len(positional) - len(args.defaults):], args.defaults,
                strict=True,
            ):
                yield default.lineno, arg.arg, _number(default)
            for arg, default in zip(args.kwonlyargs, args.kw_defaults, strict=True):
                if default is not None:
                    yield default.lineno, arg.arg, _number(default)
        elif isinstance(node, ast.Call):
            flag = _flag_name(node)
            for kw in node.keywords:
                if kw.arg is None:
                    continue
                name = flag if kw.arg in ("default", "const") and flag else kw.arg
                yield kw.value.lineno, name, _number(kw.value)
        elif isinstance(node, ast.Dict):
            for key, value in zip(node.keys, node.values, strict=True):
                if isinstance(key, ast.Constant) and isinstance(key.value, str):
                    yield value.lineno, key.value, _number(value)
        if isinstance(node, ast.Constant) and type(node.value) in (int, float):
            yield node.lineno, None, node.value


def _same(a, b) -> bool:
    if isinstance(a, tuple) or isinstance(b, tuple):
        return (
            isinstance(a, tuple) and isinstance(b, tuple) and len(a) == len(b)
            and all(_same(x, y) for x, y in zip(a, b, strict=True))
        )
    return float(a) == float(b)


def hits(value, names: str | None, paths) -> list[str]:
    """Where the library writes ``value`` (under one of ``names``)."""
    pattern = None if names is None else re.compile(rf"(?:{names})", re.IGNORECASE)
    found = set()
    for path in paths:
        tree = ast.parse(path.read_text(), filename=str(path))
        for line, name, number in written(tree):
            if number is None or not _same(number, value):
                continue
            if pattern is None or (name is not None and pattern.fullmatch(name)):
                where = path.relative_to(ROOT) if path.is_relative_to(ROOT) else path
                found.add(f"{where}:{line}")
    return sorted(found)


def library_files():
    return sorted(
        p for pkg in PACKAGES for p in (ROOT / pkg).rglob("*.py") if p != TABLE
    )


@pytest.mark.parametrize("name, value, names", NUMBERS, ids=[n[0] for n in NUMBERS])
def test_written_once(name, value, names):
    assert re.search(rf"^{name} = ", TABLE.read_text(), re.MULTILINE), name
    assert hits(value, names, library_files()) == []


def test_the_search_finds_a_repeated_number(tmp_path):
    """The search would catch a default typed again."""
    source = tmp_path / "m.py"
    source.write_text(
        "import dataclasses\n"
        "@dataclasses.dataclass\n"
        "class S:\n"
        "    eps_max: float = 5.0\n"
        "def f(t_start=80.0, hidden=(256, 256)):\n"
        "    p.add_argument('--batch-size', default=512)\n"
        "    return dict(gamma=0.99), {'tau': 0.005}, 0.0075 * 2\n"
    )
    assert hits(5.0, r"eps_max", [source])
    assert hits(80.0, r"t_start", [source])
    assert hits((256, 256), r"hidden", [source])
    assert hits(512, r"batch(_size)?", [source])
    assert hits(0.99, r"gamma", [source])
    assert hits(0.005, r"tau", [source])
    assert hits(0.0075, None, [source])
    assert not hits(5.0, r"t_start", [source])


def test_derived_values():
    assert paper.ACTION_DT == pytest.approx(0.12)
    assert paper.TANK_RE_SMALL == pytest.approx(1270.0)
    assert paper.skin_friction_coefficient(paper.TANK_RE_SMALL) == pytest.approx(
        paper.TANK_C_F, abs=5e-5
    )
    # the module must stay import-light: a command's --help reads it
    assert "import jax" not in TABLE.read_text()
