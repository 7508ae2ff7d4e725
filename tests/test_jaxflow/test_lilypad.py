import importlib
import os
import pathlib
import re
import shlex

import numpy as np
import pytest

from jaxflow.lilypad import read_bdim

ROOT = pathlib.Path(__file__).resolve().parents[2]


def test_read_bdim_layout(tmp_path):
    nx, ny = 4, 2
    rows = []
    for i in range(nx + 2):  # x index slowest, one ghost layer
        for j in range(ny + 2):
            rows.append(f"{i + 0.1 * j}, {-(i + 0.1 * j)}, {10 * i + j}")
    path = tmp_path / "s.bdim"
    path.write_text("48.0\n0.18\n" + "\n".join(rows) + "\n")
    s = read_bdim(path, nx, ny, cells_per_d=24)
    assert (
        s.u.shape == (nx + 1, ny)
        and s.v.shape == (nx, ny + 1)
        and s.p.shape == (nx, ny)
    )
    # u[0] is the inflow face = Lily-Pad's first interior cell's left face (i = 1)
    assert float(s.u[0, 0]) == pytest.approx(1.1)
    assert float(s.v[0, ny]) == pytest.approx(-(1 + 0.1 * (ny + 1)))
    assert float(s.p[nx - 1, ny - 1]) == pytest.approx(10 * nx + ny)
    assert float(s.t) == pytest.approx(2.0)
    with pytest.raises(ValueError, match="expected"):
        read_bdim(path, 5, 2, 24)


#: Where the test finds the published snapshot (the ``init.bdim`` restart file of the
#: authors' Lily-Pad client, which the repository does not ship): this variable, else
#: the team's reference shelf beside the checkout. Tests are not shipped, so only
#: they may look there; the variable comes first because a clone has no shelf.
SNAPSHOT_ENV = "JAXFLOW_LILYPAD_SNAPSHOT"
SHELF_SNAPSHOT = ROOT.parent / "shared" / "reference" / "lilypad_init.bdim"


def published_snapshot() -> pathlib.Path | None:
    given = os.environ.get(SNAPSHOT_ENV)
    if given:
        return pathlib.Path(given)
    return SHELF_SNAPSHOT if SHELF_SNAPSHOT.is_file() else None


def test_reference_snapshot_if_present():
    path = published_snapshot()
    if path is None:
        pytest.skip(f"no published snapshot: set {SNAPSHOT_ENV}=PATH to test it")
    assert path.is_file(), f"{SNAPSHOT_ENV}={path}: no such file"
    s = read_bdim(path, 384, 192, 24)
    assert float(s.t) == pytest.approx(100.0, abs=0.05)
    np.testing.assert_allclose(np.asarray(s.u[0]), 1.0)  # uniform inflow


def test_lilypad_compare_cli_on_a_small_snapshot(tmp_path, monkeypatch, capsys):
    """The command end to end on a uniform-stream snapshot of the published_code grid
    at 8 cells/D: both continuations over the same window, the JSON written."""
    import json

    from experiments import lilypad_compare

    monkeypatch.setenv("JAXFLOW_CACHE", str(tmp_path / "cache"))
    nx, ny = 128, 64
    snap = tmp_path / "s.bdim"
    snap.write_text("800\n0.18\n" + "1.0, 0.0, 0.0\n" * ((nx + 2) * (ny + 2)))
    out = tmp_path / "lilypad.json"
    result = lilypad_compare.main(
        [
            "--snapshot",
            str(snap),
            "--cells-per-d",
            "8",
            "--t-start",
            "0.5",
            "--t-settle",
            "0.1",
            "--t-average",
            "0.4",
            "--no-progress",
            "--json",
            str(out),
        ]
    )
    assert json.loads(out.read_text())["snapshot_t"] == pytest.approx(100.0)
    assert result["snapshot_pressure_cd"] == pytest.approx(0.0, abs=1e-6)
    for label, start in (("from_lilypad", 100.0), ("from_ours", 0.5)):
        r = result[label]
        assert r["t_average_from"] == pytest.approx(start + 0.1, abs=0.03)
        assert r["t_end"] == pytest.approx(start + 0.5, abs=0.03)
        assert np.isfinite(r["total"]["cd_mean"])
        assert set(r["centreline_u_mean"]) == {"1D", "2D", "4D"}
    assert "from_ours" in capsys.readouterr().out


#: The documents whose command lines a user copies.
DOCUMENTS = ("README.md", "VALIDATION.md", "RESULTS.md", "BENCHMARKS.md")


def documented_command_lines(module: str) -> list[tuple[str, list[str]]]:
    """``(where, argv)`` of every ``python -m MODULE ...`` in the documents and in the
    module's own docstring: inline code spans and indented or fenced lines (a
    trailing backslash continues a line)."""
    found = []
    pattern = re.compile(r"python -m " + re.escape(module) + r"\b([^`\n]*)")
    sources = [(name, (ROOT / name).read_text()) for name in DOCUMENTS]
    doc = importlib.import_module(module).__doc__ or ""
    sources.append((module, doc))
    for name, text in sources:
        text = re.sub(r"\\\n\s*", " ", text)
        for m in pattern.finditer(text):
            found.append((name, shlex.split(m.group(1), comments=True)))
    return found


def test_documented_lilypad_compare_command_lines_parse():
    """Every documented way to run the comparison parses: the snapshot is a required
    path, so each names one."""
    from experiments import lilypad_compare

    lines = documented_command_lines("experiments.lilypad_compare")
    assert {name for name, _ in lines} >= {"README.md", "VALIDATION.md"}
    parser = lilypad_compare.build_parser()
    for name, argv in lines:
        args = parser.parse_args(argv)
        assert str(args.snapshot).endswith(".bdim"), (name, argv)
