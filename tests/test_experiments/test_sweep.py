"""The static sweep on a tiny grid: tables, summary, and ``--resume`` after a kill."""

import csv
import json

import numpy as np
import pytest

from agents.settings import SettingsError
from experiments import static_sweep
from experiments.validation import static_map, sweep, sweep_table

ARGS = [
    "--preset",
    "published_code",
    "--cells-per-d",
    "12",
    "--domain",
    "8x4",
    "--n",
    "3",
    "--t-start",
    "0.5",
    "--t-settle",
    "0.1",
    "--t-average",
    "0.2",
    "--batch",
    "4",
    "--chunk",
    "10",
    "--no-progress",
    "--no-plot",
]
#: What ARGS refers to (the default run folder's name, the manifest's command).
COMMAND = "experiments.static_sweep"


def table(path):
    with open(path) as f:
        rows = sorted(
            csv.DictReader(f), key=lambda r: (float(r["eps1"]), float(r["eps2"]))
        )
    return np.array([[float(v) for v in r.values()] for r in rows])


@pytest.fixture
def cache(tmp_path, monkeypatch):
    monkeypatch.setenv("JAXFLOW_CACHE", str(tmp_path / "cache"))


def test_resumed_sweep_gives_the_same_table(tmp_path, cache, monkeypatch):
    whole = tmp_path / "whole"
    summary = static_sweep.main(ARGS + ["--run-dir", str(whole)])
    full = table(whole / "table.csv")
    assert full.shape == (9, 12)  # 8 of the main cylinder's, 4 of the other bodies'
    with open(whole / "table.csv") as f:
        rows = [{k: float(v) for k, v in r.items()} for r in csv.DictReader(f)]
    for r in rows:  # the bodies' sum is the main cylinder's plus the two others'
        assert r["cd_all"] == pytest.approx(
            r["cd_mean"] + r["cd_control1"] + r["cd_control2"], abs=1e-5
        )
    assert any(abs(r["cd_control1"]) > 1e-3 for r in rows)
    manifest = json.loads((whole / "config.json").read_text())
    assert manifest["command"] == COMMAND
    assert manifest["state"]["status"] == "finished"
    assert manifest["state"]["done"] == manifest["state"]["total"] == 9
    # the keys the notebooks and gradient_control read beside the protocol's
    for key in ("flow", "n", "eps_max", "t_start", "t_settle", "t_average"):
        assert key in manifest, key

    resumed = tmp_path / "resumed"
    real_append = sweep_table.append_rows
    calls = []

    def killed_after_first_batch(path, rows, fields):
        if calls:
            raise KeyboardInterrupt
        calls.append(1)
        real_append(path, rows, fields)

    monkeypatch.setattr(sweep_table, "append_rows", killed_after_first_batch)
    with pytest.raises(KeyboardInterrupt):
        static_sweep.main(ARGS + ["--run-dir", str(resumed)])
    assert table(resumed / "table.csv").shape == (4, 12)
    state = json.loads((resumed / "config.json").read_text())["state"]
    assert (state["status"], state["done"], state["files"]) == (
        "failed", 4, ["table.csv"])
    monkeypatch.setattr(sweep_table, "append_rows", real_append)
    # only --resume: the stored options
    again = static_sweep.main(["--resume", str(resumed), "--no-progress"])
    assert again["points_this_run"] == 5  # the finished four were not redone
    np.testing.assert_allclose(table(resumed / "table.csv"), full, rtol=1e-6, atol=1e-7)
    assert again["cd0"] == pytest.approx(summary["cd0"], rel=1e-6)
    assert json.loads((resumed / "config.json").read_text())["state"]["status"] == (
        "finished")


def test_summary_from_a_known_table():
    rows = []
    for e1 in (-5.0, 0.0, 5.0):
        for e2 in (-5.0, 0.0, 5.0):
            # drag falls along eps1 = -eps2 toward eps2 = 5
            rows.append(
                {
                    "eps1": e1,
                    "eps2": e2,
                    "cd_mean": 1.5 + 0.1 * (e1 - e2),
                    "cl_mean": 0.0,
                }
            )
    s = static_map.summarise(rows, 5.0)
    assert s["cd0"] == pytest.approx(1.5)
    assert s["best"]["eps1"] == -5.0 and s["best"]["eps2"] == 5.0
    assert s["best"]["cd"] == pytest.approx(0.5)
    assert s["eta_curve"]["eps2"] == [0.0, 5.0]
    friction = 0.0097 * np.pi * 0.125 * 2 * 125
    assert s["eta_curve"]["eta"][1] == pytest.approx(1.0 - friction)



def test_a_zoomed_grid_spans_its_ranges_and_has_no_cd0():
    pts = sweep.grid_points(3, 5.0, (-5.0, -4.0), (4.0, 5.0))
    assert pts.shape == (9, 2)
    assert sorted(set(pts[:, 0])) == [-5.0, -4.5, -4.0]
    assert sorted(set(pts[:, 1])) == [4.0, 4.5, 5.0]
    rows = [
        {"eps1": a, "eps2": b, "cd_mean": 1.0 + a - b, "cl_mean": 0.0}
        for a, b in pts
    ]
    s = static_map.summarise(rows, 5.0)
    # no eps = 0 in the grid: no Cd0 and no eta, but the best point is found
    assert s["cd0"] is None and s["eta_max"] is None
    assert (s["best"]["eps1"], s["best"]["eps2"]) == (-5.0, 5.0)
    with pytest.raises(SettingsError, match="eps1_range"):
        sweep.SweepSettings(n=3, eps1_range=(-6.0, -4.0))
    with pytest.raises(SettingsError, match=">= 2 on a zoomed"):
        sweep.SweepSettings(n=1, eps2_range=(4.0, 5.0))
    # an even n is fine when zoomed (the odd rule keeps eps = 0 on a full grid)
    assert len(sweep.SweepSettings(n=2, eps2_range=(4.0, 5.0)).points()) == 4

def test_a_used_folder_is_refused_and_another_configuration_is_not_resumed(
    tmp_path, cache, capsys
):
    static_sweep.main(ARGS + ["--run-dir", str(tmp_path / "s"), "--n", "1"])
    before = (tmp_path / "s" / "table.csv").read_bytes()
    with pytest.raises(SystemExit) as err:
        static_sweep.main(ARGS + ["--run-dir", str(tmp_path / "s"), "--n", "3"])
    assert err.value.code == 2
    assert "use --resume" in capsys.readouterr().err
    with pytest.raises(SystemExit) as err:
        static_sweep.main(["--resume", str(tmp_path / "s"), "--n", "3"])
    assert err.value.code == 2
    assert "--n is 1 in the run folder but 3 here" in capsys.readouterr().err
    assert (tmp_path / "s" / "table.csv").read_bytes() == before


def test_the_sweep_is_the_reference_of_the_same_flow(tmp_path, cache):
    """``experiments.flowrl.reference.sweep_reference`` reads the folder: its
    manifest's ``flow`` and the summary."""
    from experiments.flowrl.reference import sweep_reference

    folder = tmp_path / "s"
    summary = static_sweep.main(ARGS + ["--run-dir", str(folder), "--n", "1"])
    args = static_sweep.build_parser().parse_args(ARGS + ["--n", "1"])
    flow = sweep.build_settings(args).flow_config()
    ref = sweep_reference(flow, folder)
    assert ref["cd0"] == pytest.approx(summary["cd0"])
    with pytest.raises(ValueError, match="flow differs"):
        sweep_reference(flow.replace(re=400.0), folder)
