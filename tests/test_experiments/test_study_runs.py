"""The flow studies under the one run protocol (issue 16): ``simulate``,
``static_sweep``, ``convergence`` and ``grid_study`` answer bad input with one line and
exit status 2 before computing anything (the expensive functions are patched to raise),
and a resume continues only from what its folder holds, never silently restarting.

Tiny flows: 8 cells per D, the published code's layout in 8 D x 4 D, windows of a few
tenths of D/U.
"""

from __future__ import annotations

import json
import pathlib
import shutil

import numpy as np
import pytest
from runhelp import forbid, manifest

from agents import runfolder
from agents.settings import SettingsError
from experiments import convergence, grid_study, simulate, static_sweep
from experiments.validation import grid, simulation, sweep
from jaxflow import static

FLOW = ["--preset", "published_code", "--cells-per-d", "8", "--domain", "8x4"]
SIMULATE = [*FLOW, "--no-progress"]
SWEEP = [*FLOW, "--n", "3", "--t-start", "0.5", "--t-settle", "0.1", "--t-average",
         "0.2", "--chunk", "10", "--no-progress", "--no-plot"]
CONVERGENCE = ["--cells-per-d", "8,10", "--domain", "6x4", "--t-end", "0.4",
               "--t-average", "0.2", "--no-progress"]
GRID = [*FLOW, "--eps-list", "0,5", "--t-start", "0.5", "--t-settle", "0.1",
        "--t-average", "0.2", "--no-progress"]


class Computed(AssertionError):
    """A refused command reached the computing."""


@pytest.fixture(scope="module")
def shared_cache(tmp_path_factory):
    return tmp_path_factory.mktemp("wake-cache")


@pytest.fixture(autouse=True)
def cache(shared_cache, monkeypatch):
    monkeypatch.setenv("JAXFLOW_CACHE", str(shared_cache))


@pytest.fixture
def no_compute(monkeypatch):
    """Every flow computation of the four commands raises ``Computed``."""
    from jaxflow import wake

    forbid(
        monkeypatch,
        [(wake, "developed_wake"), (wake, "run_from_rest"),
         (static, "make_batch_runner"), (grid, "measure")],
        Computed,
        "the command computed before refusing",
    )


def refused(main, argv, message, capsys):
    """``main(argv)`` exits 2 with ``message`` in its last line, no traceback."""
    with pytest.raises(SystemExit) as err:
        main(argv)
    assert err.value.code == 2
    text = capsys.readouterr().err
    assert "Traceback" not in text
    last = text.strip().splitlines()[-1]
    assert last.startswith("python -m experiments."), last
    assert message in last, last
    return last


def copy(src, dst):
    shutil.copytree(src, dst)
    return dst


# -- simulate --------------------------------------------------------------------------


@pytest.mark.parametrize(
    "argv, message",
    [
        (["--t-start", "0.001"], "t_start = 0.001 is below one time step"),
        (["--t-start", "10", "--t-end", "10.05"], "t_average = 40 D/U is longer than"),
        (["--t-start", "-1"], "t_start must be >= 0"),
        (["--t-start", "6", "--t-end", "5"], "must be after t_start"),
        (["--t-average", "0"], "t_average must be > 0"),
        (["--t-end", "1", "--t-average", "0.001"], "shorter than one time step"),
        (["--t-end", "0.001", "--t-average", "0.001"], "below one time step"),
        (["--cells-per-d", "4"], "do not resolve the bodies"),
        (["--dt", "1"], "above the stability limit"),
        (["--eps1", "inf"], "eps1 must be a finite number"),
        (["--domain", "8"], "expected LENGTHxHEIGHT"),
        (["--preset", "single"], "invalid choice"),
        (["--json", ""], "an empty path"),
    ],
)
def test_simulate_refuses_before_computing(argv, message, capsys, no_compute):
    refused(simulate.main, SIMULATE + argv, message, capsys)


def test_simulate_checks_its_output_files_and_cache_first(
    tmp_path, capsys, no_compute, monkeypatch
):
    refused(simulate.main, SIMULATE + ["--json", str(tmp_path)], "is a directory",
            capsys)
    missing = tmp_path / "missing" / "v.png"
    refused(simulate.main, SIMULATE + ["--plot", str(missing)], "does not exist",
            capsys)
    blocker = tmp_path / "a-file"
    blocker.write_text("")
    monkeypatch.setenv("JAXFLOW_CACHE", str(blocker))
    # from rest needs no cache; from the developed wake it does
    refused(simulate.main, SIMULATE + ["--t-start", "1", "--t-end", "2",
                                       "--t-average", "1"], "not a directory", capsys)


def test_simulate_from_the_developed_wake(tmp_path):
    out = tmp_path / "flow.json"
    result = simulate.main(SIMULATE + ["--t-start", "0.5", "--t-end", "0.9",
                                       "--t-average", "0.3", "--eps1", "-5",
                                       "--eps2", "5", "--json", str(out)])
    dt = result["config"]["dt"]
    assert dt == pytest.approx(0.0197)  # default_dt at 8 cells/D, |eps| <= 5
    assert result["steps"] == round(0.9 / dt) - round(0.5 / dt)
    assert result["steps_averaged"] == round(0.3 / dt)
    assert json.loads(out.read_text())["t_start"] == 0.5
    assert np.isfinite(result["bodies"]["total"]["main"]["cd_mean"])


def test_simulate_run_refuses_what_is_not_its_settings():
    with pytest.raises(SettingsError, match="must be a SimulateSettings, got dict"):
        simulation.run({"preset": "paper"})
    with pytest.raises(SettingsError, match="single must be True or False"):
        simulation.SimulateSettings(single="yes")
    s = simulation.SimulateSettings(re=np.float32(100.0), cells_per_d=np.int64(8))
    assert s.re == 100.0 and isinstance(s.cells_per_d, int)


def test_the_sweeps_flow_is_the_learning_commands_flow():
    """Without --dt the sweep takes the learning commands' step (whole steps per
    0.12 D/U control interval), so ``experiments.flowrl.reference.sweep_reference``
    finds it."""
    from experiments.flowrl.settings import Settings

    for cells in (8, 16, 24, 32):
        args = static_sweep.build_parser().parse_args(
            ["--preset", "published_code", "--cells-per-d", str(cells)]
        )
        swept = sweep.build_settings(args).flow_config()
        learn = Settings(preset="published_code", cells_per_d=cells).flow_config()
        assert swept.to_dict() == learn.to_dict(), cells
        assert swept.dt <= 0.8 * swept.max_stable_dt or cells == 24
    assert swept.dt == pytest.approx(0.12 / 26)  # 32 cells per D


# -- static_sweep ----------------------------------------------------------------------


@pytest.fixture(scope="module")
def finished_sweep(tmp_path_factory, shared_cache):
    folder = tmp_path_factory.mktemp("sweeps") / "done"
    with pytest.MonkeyPatch.context() as mp:
        mp.setenv("JAXFLOW_CACHE", str(shared_cache))
        summary = static_sweep.main(SWEEP + ["--run-dir", str(folder)])
    return folder, summary


@pytest.mark.parametrize(
    "argv, message",
    [
        (["--t-start", "0.001"], "t_start = 0.001 is below one time step"),
        (["--t-start", "0"], "t_start must be > 0"),
        (["--n", "2"], "n must be an odd integer"),
        (["--n", "0"], "n must be an odd integer"),
        (["--eps-max", "6"], "eps_max must be in [0, 5]"),
        (["--t-average", "0.001"], "shorter than one time step"),
        (["--t-settle", "-1"], "t_settle must be a finite number >= 0"),
        (["--batch", "0"], "argument --batch: must be >= 1"),
        (["--cells-per-d", "4"], "do not resolve the bodies"),
        (["--dt", "1"], "above the stability limit"),
        (["--run-dir", ""], "an empty path"),
    ],
)
def test_sweep_refuses_before_computing(tmp_path, argv, message, capsys, no_compute):
    new = tmp_path / "new"
    refused(static_sweep.main, SWEEP + ["--run-dir", str(new), *argv], message, capsys)
    assert not new.exists()


def test_sweep_refuses_folders_and_outputs_first(
    tmp_path, capsys, no_compute, monkeypatch
):
    new = tmp_path / "new"
    refused(static_sweep.main, SWEEP + ["--run-dir", str(new), "--json",
                                        str(tmp_path)], "is a directory", capsys)
    foreign = tmp_path / "foreign"
    foreign.mkdir()
    (foreign / "notes.txt").write_text("mine")
    refused(static_sweep.main, SWEEP + ["--run-dir", str(foreign)],
            "1 entries (notes.txt); choose another --run-dir", capsys)
    assert [p.name for p in foreign.iterdir()] == ["notes.txt"]
    refused(static_sweep.main, SWEEP + ["--run-dir", str(foreign / "notes.txt")],
            "is a file", capsys)
    refused(static_sweep.main, ["--resume", str(tmp_path / "none")], "no such folder",
            capsys)
    refused(static_sweep.main, ["--resume", str(foreign), "--run-dir", str(new)],
            "not two folders", capsys)
    refused(static_sweep.main, ["--resume", str(foreign)], "manifest", capsys)
    # memory: a batch of flows this machine cannot hold, with the numbers
    real = runfolder.total_memory
    monkeypatch.setattr(runfolder, "total_memory", lambda: 2**30)
    refused(static_sweep.main, SWEEP + ["--run-dir", str(new), "--n", "101",
                                        "--batch", "10201"],
            "--batch 10201 flows x (64 x 32 cells) needs about", capsys)
    monkeypatch.setattr(runfolder, "total_memory", real)
    monkeypatch.setenv("JAXFLOW_CACHE", str(foreign / "notes.txt"))
    refused(static_sweep.main, SWEEP + ["--run-dir", str(new)], "not a directory",
            capsys)
    assert not new.exists()


def test_sweep_default_folder_is_runs_sweep_preset():
    args = static_sweep.build_parser().parse_args(SWEEP)
    settings = sweep.build_settings(args)
    assert sweep.default_dir(args, settings) == pathlib.Path(
        "runs/sweep-published_code"
    )


def test_resume_of_a_finished_sweep_computes_nothing(
    finished_sweep, tmp_path, capsys, no_compute
):
    folder = copy(finished_sweep[0], tmp_path / "s")
    table = (folder / "table.csv").read_bytes()
    (folder / "summary.json").unlink()
    summary = static_sweep.main(["--resume", str(folder)])
    assert summary["points_this_run"] == 0
    assert summary["cd0"] == pytest.approx(finished_sweep[1]["cd0"])
    assert json.loads((folder / "summary.json").read_text())["cd0"] == summary["cd0"]
    assert (folder / "table.csv").read_bytes() == table
    assert "the sweep is finished" in capsys.readouterr().err
    assert manifest(folder)["state"]["status"] == "finished"
    # a typed option that says how (not what) may differ
    static_sweep.main(["--resume", str(folder), "--batch", "2", "--chunk", "5"])
    # extending the finished sweep is refused
    refused(static_sweep.main, ["--resume", str(folder), "--n", "5"],
            "--n is 3 in the run folder but 5 here", capsys)
    refused(static_sweep.main, ["--resume", str(folder), "--t-average", "0.4"],
            "--t-average is 0.2 in the run folder but 0.4 here", capsys)


@pytest.mark.parametrize(
    "damage, message",
    [
        ("delete", "table.csv is missing"),
        ("empty", "table.csv is empty"),
        ("truncate", "table.csv is unreadable"),
        ("drop-row", "holds 8"),
        ("columns", "table.csv is unreadable"),
        ("manifest", "is unreadable"),
    ],
)
def test_a_damaged_sweep_is_not_silently_restarted(
    finished_sweep, tmp_path, damage, message, capsys, no_compute
):
    folder = copy(finished_sweep[0], tmp_path / "s")
    table = folder / "table.csv"
    text = table.read_text()
    if damage == "delete":
        table.unlink()
    elif damage == "empty":
        table.write_text("")
    elif damage == "truncate":
        table.write_text(text[: len(text) - 7])
    elif damage == "drop-row":
        table.write_text("".join(text.splitlines(keepends=True)[:-1]))
    elif damage == "columns":
        table.write_text(text.replace("cd_mean", "cd_avg", 1))
    elif damage == "manifest":
        (folder / runfolder.MANIFEST).write_text('{"command": "experiments.static_sw')
    refused(static_sweep.main, ["--resume", str(folder)], message, capsys)


def test_resume_of_another_commands_folder_is_refused(
    finished_sweep, tmp_path, capsys, no_compute
):
    folder = copy(finished_sweep[0], tmp_path / "s")
    before = {p.name: p.read_bytes() for p in folder.iterdir()}
    for main, name in ((convergence.main, "convergence"),
                       (grid_study.main, "grid_study")):
        refused(main, ["--resume", str(folder)],
                f"a run of experiments.static_sweep, not of experiments.{name}", capsys)
        refused(main, ["--run-dir", str(folder)], "choose another --run-dir", capsys)
    assert {p.name: p.read_bytes() for p in folder.iterdir()} == before


# -- convergence -----------------------------------------------------------------------


@pytest.fixture(scope="module")
def finished_convergence(tmp_path_factory):
    folder = tmp_path_factory.mktemp("convergence") / "done"
    return folder, convergence.main(CONVERGENCE + ["--run-dir", str(folder)])


@pytest.mark.parametrize(
    "argv, message",
    [
        (["--t-end", "1", "--t-average", "2"], "t_average = 2 D/U is longer than"),
        (["--t-average", "0"], "t_average must be > 0"),
        (["--t-end", "0.001", "--t-average", "0.001"], "below one time step"),
        (["--cells-per-d", "4,8"], "do not resolve the bodies"),
        (["--dt", "0.2"], "above the stability limit"),
        (["--re", "0"], "re must be a finite number > 0"),
        (["--domain", "0x4"], "both sizes must be > 0"),
    ],
)
def test_convergence_refuses_before_computing(
    tmp_path, argv, message, capsys, no_compute
):
    new = tmp_path / "new"
    refused(convergence.main, CONVERGENCE + ["--run-dir", str(new), *argv], message,
            capsys)
    assert not new.exists()


def test_convergence_resumes_per_resolution(
    finished_convergence, tmp_path, monkeypatch, capsys
):
    folder, whole = finished_convergence
    stopped = tmp_path / "stopped"
    real = simulation.run
    calls = []

    def killed_after_one(settings, **kwargs):
        calls.append(settings.cells_per_d)
        if len(calls) > 1:
            raise KeyboardInterrupt
        return real(settings, **kwargs)

    monkeypatch.setattr(simulation, "run", killed_after_one)
    with pytest.raises(KeyboardInterrupt):
        convergence.main(CONVERGENCE + ["--run-dir", str(stopped)])
    state = manifest(stopped)["state"]
    assert (state["status"], state["done"], state["files"]) == (
        "failed", 1, ["n8.json"])
    calls.clear()
    monkeypatch.setattr(simulation, "run", real)
    counted = []
    monkeypatch.setattr(
        simulation, "run", lambda s, **k: counted.append(s.cells_per_d) or real(s, **k)
    )
    out = convergence.main(["--resume", str(stopped)])
    assert counted == [10]  # the 8-cell run was not redone
    for a, b in zip(out["rows"], whole["rows"], strict=True):
        assert a["cd"] == pytest.approx(b["cd"], rel=1e-6)
    assert manifest(stopped)["state"]["status"] == "finished"


def test_convergence_finished_resume_and_damage(
    finished_convergence, tmp_path, capsys, no_compute
):
    folder = copy(finished_convergence[0], tmp_path / "c")
    (folder / "convergence.json").unlink()
    out = convergence.main(["--resume", str(folder)])
    assert json.dumps(out["rows"]) == json.dumps(finished_convergence[1]["rows"])
    assert (folder / "convergence.json").is_file()
    refused(convergence.main, ["--resume", str(folder), "--cells-per-d", "8,10,12"],
            "--cells-per-d is [8, 10] in the run folder but [8, 10, 12] here", capsys)
    refused(convergence.main, ["--resume", str(folder), "--t-end", "1"],
            "--t-end is 0.4 in the run folder", capsys)
    shutil.copy(folder / "n10.json", folder / "n8.json")
    refused(convergence.main, ["--resume", str(folder)],
            "holds a run at 10 cells per D, not 8", capsys)
    (folder / "n8.json").write_text('{"config": ')
    refused(convergence.main, ["--resume", str(folder)], "n8.json is unreadable",
            capsys)
    (folder / "n8.json").unlink()
    refused(convergence.main, ["--resume", str(folder)], "n8.json is missing", capsys)


# -- grid_study ------------------------------------------------------------------------


@pytest.fixture(scope="module")
def finished_grid(tmp_path_factory, shared_cache):
    folder = tmp_path_factory.mktemp("grid") / "done"
    with pytest.MonkeyPatch.context() as mp:
        mp.setenv("JAXFLOW_CACHE", str(shared_cache))
        table = grid_study.main(GRID + ["--run-dir", str(folder)])
    return folder, table


@pytest.mark.parametrize(
    "argv, message",
    [
        (["--mask-width", "0"], "mask_width must be a finite number > 0"),
        (["--mask-width", "1,x"], "expected a comma list of numbers"),
        (["--eps-list", "6"], "eps_list: 6 is outside [-5, 5]"),
        (["--eps-list", "x"], "expected a comma list of numbers"),
        (["--t-start", "0.001"], "t_start = 0.001 is below one time step"),
        (["--t-average", "0.001"], "shorter than one time step"),
        (["--cells-per-d", "8,4"], "do not resolve the bodies"),
        (["--dt", "1"], "above the stability limit"),
    ],
)
def test_grid_study_refuses_before_computing(
    tmp_path, argv, message, capsys, no_compute
):
    new = tmp_path / "new"
    refused(grid_study.main, GRID + ["--run-dir", str(new), *argv], message, capsys)
    assert not new.exists()


def test_grid_study_resumes_per_point(finished_grid, tmp_path, monkeypatch, capsys):
    folder, whole = finished_grid
    stopped = tmp_path / "stopped"
    real = grid.measure
    calls = []

    def killed_after_one(*args):
        calls.append(args[2])
        if len(calls) > 1:
            raise KeyboardInterrupt
        return real(*args)

    monkeypatch.setattr(grid, "measure", killed_after_one)
    with pytest.raises(KeyboardInterrupt):
        grid_study.main(GRID + ["--run-dir", str(stopped)])
    assert manifest(stopped)["state"]["done"] == 1
    calls.clear()
    monkeypatch.setattr(
        grid, "measure", lambda *a: calls.append(a[2]) or real(*a)
    )
    table = grid_study.main(["--resume", str(stopped)])
    assert calls == [5.0]
    for a, b in zip(table["rows"], whole["rows"], strict=True):
        assert (a["eps"], a["cd"]["main"]) == pytest.approx((b["eps"], b["cd"]["main"]))


def test_grid_study_finished_resume_and_damage(
    finished_grid, tmp_path, capsys, no_compute
):
    folder = copy(finished_grid[0], tmp_path / "g")
    table = grid_study.main(["--resume", str(folder)])
    assert json.dumps(table["rows"]) == json.dumps(finished_grid[1]["rows"])
    refused(grid_study.main, ["--resume", str(folder), "--eps-list", "0,2.5,5"],
            "--eps-list is [0.0, 5.0] in the run folder", capsys)
    (folder / "grid_study.json").write_text('{"rows": [{"cells_per_d": 8}]}')
    refused(grid_study.main, ["--resume", str(folder)], "grid_study.json is unreadable",
            capsys)
    (folder / "grid_study.json").unlink()
    refused(grid_study.main, ["--resume", str(folder)], "grid_study.json is missing",
            capsys)
