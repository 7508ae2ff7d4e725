"""Every command's parser follows the one convention (issue "one run protocol").

Table-driven over every ``python -m`` entry point: the convention's flags exist and
mean the same (they come from ``experiments.cli``), no retired name survives, ``--help``
shows defaults and the choices of closed sets, and every command that builds a flow
takes the flow options.
"""

from __future__ import annotations

import contextlib
import importlib
import io
import re

import pytest

#: (module, subcommand, writes a run folder, builds a flow)
COMMANDS = [
    ("experiments.simulate", (), False, True),
    ("experiments.static_sweep", (), True, True),
    ("experiments.convergence", (), True, True),
    ("experiments.grid_study", (), True, True),
    ("experiments.momentum_balance", (), False, True),
    ("experiments.force_split", (), False, True),
    ("experiments.lilypad_compare", (), False, True),
    ("experiments.drag_reduction", (), True, True),
    ("experiments.power_gain", (), True, True),
    ("experiments.kalman_ablation", (), True, True),
    ("experiments.gradient_control", ("static",), True, True),
    ("experiments.gradient_control", ("policy",), True, True),
    ("experiments.gradient_control", ("windows",), True, True),
    ("experiments.td3_gymnax", (), True, False),
    ("experiments.tank_drag_reduction", (), True, False),
    ("experiments.tank_study", (), True, False),
    ("experiments.reproduce", (), True, False),
    ("agents.serve", (), True, False),
    ("experiments.benchmark", ("solver",), False, True),
    ("experiments.benchmark", ("env",), False, True),
    ("experiments.benchmark", ("train",), False, True),
    ("experiments.bench_td3", (), False, False),
    ("experiments.bench_tank", (), False, False),
]
#: Names retired by the convention: one name for one thing.
RETIRED = (
    "--out",
    "--cells",
    "--cfd-cells-per-d",
    "--noise-std",
    "--average-from",
    "--t-run",
    "--resume-from",
    "--eps",
    "--mask-widths",
)
FLOW = ("--cells-per-d", "--re", "--domain", "--immersion", "--dt")
#: The convention's help texts: the same words wherever the flag appears.
MEANING = {
    "--run-dir": "a new (absent or empty) folder",
    "--resume": "continue the run in DIR",
    "--json": "PATH",
}


def help_text(module: str, sub: tuple[str, ...]) -> str:
    mod = importlib.import_module(module)
    out = io.StringIO()
    with contextlib.redirect_stdout(out), pytest.raises(SystemExit) as stop:
        mod.main([*sub, "--help"])
    assert stop.value.code == 0
    return out.getvalue()


def flags(text: str) -> set[str]:
    """The options the help lists (its option lines, not flags named in prose)."""
    return set(re.findall(r"^  (--[a-z0-9][a-z0-9-]*)", text, re.M))


@pytest.mark.parametrize(
    "module,sub,folder,flow",
    COMMANDS,
    ids=[" ".join((m.rsplit(".", 1)[-1], *s)) for m, s, _, _ in COMMANDS],
)
def test_command_follows_the_convention(module, sub, folder, flow):
    text = help_text(module, sub)
    have = flags(text)
    if module != "agents.serve":  # a server: it writes its folder, not a result
        assert {"--json", "--no-progress"} <= have
    for old in RETIRED:
        assert old not in have, f"{old} is retired"
    if folder:
        assert {"--run-dir", "--resume"} <= have
        squeezed = " ".join(text.split())
        for flag, words in MEANING.items():
            if module == "agents.serve" and flag != "--run-dir":
                continue  # a server serves its folder again; it writes no results
            assert re.search(
                re.escape(flag) + r"\b[^-]*?" + re.escape(words), squeezed
            ), flag
    if flow:
        assert set(FLOW) <= have
    if "--preset" in have:
        assert re.search(r"--preset \{[a-z_,]+\}", text)
    for closed in ("--case", "--immersion", "--filter", "--reward"):
        if closed in have:
            assert re.search(re.escape(closed) + r" \{", text), closed
    assert "default" in text


def test_retired_flag_is_refused_not_abbreviated(capsys):
    """``--cells`` must not be taken as a prefix of ``--cells-per-d``."""
    from experiments import convergence

    with pytest.raises(SystemExit) as stop:
        convergence.main(["--cells", "8,16"])
    assert stop.value.code == 2
    assert "--cells" in capsys.readouterr().err
