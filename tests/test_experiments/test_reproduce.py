"""experiments.reproduce: the studies at their small size, the blocks, the resume."""

from __future__ import annotations

import json
import pathlib
import time

import pytest

from agents import runfolder
from experiments import reproduce
from experiments.studies import common, folders, runner


def test_replace_blocks_leaves_the_prose_alone():
    text = (
        "intro, quoting 1.23\n"
        "<!-- reproduce: a -->\nold a\n<!-- /reproduce: a -->\n"
        "middle\n"
        "<!-- reproduce: b -->\nold b\n<!-- /reproduce: b -->\n"
        "end\n"
    )
    new = {
        "a": "<!-- reproduce: a -->\nNEW\n<!-- /reproduce: a -->",
        "c": "<!-- reproduce: c -->\nC\n<!-- /reproduce: c -->",
    }
    out, missing = common.replace_blocks(text, new)
    assert out == text.replace("old a", "NEW")
    assert missing == ["c"]
    assert common.read_blocks(out)["a"] == new["a"]


def test_folder_status(tmp_path):
    assert folders.folder_status(tmp_path / "none") == "new"
    (tmp_path / "empty").mkdir()
    assert folders.folder_status(tmp_path / "empty") == "new"
    run = runfolder.create(tmp_path / "r", "toy", settings={})
    assert folders.folder_status(run.path) == "unfinished"
    run.finish()
    assert folders.folder_status(run.path) == "finished"
    (tmp_path / "junk").mkdir()
    (tmp_path / "junk" / "x").write_text("")
    with pytest.raises(runfolder.RunError, match="manifest"):
        folders.folder_status(tmp_path / "junk")
    # the notebooks' choice: the first finished folder, passing over the rest
    other = runfolder.create(tmp_path / "other", "toy", settings={})
    other.finish()
    going = runfolder.create(tmp_path / "going", "toy", settings={})  # unfinished
    pick = folders.finished_run
    assert pick(tmp_path / "none", tmp_path / "junk", run.path, other.path) == run.path
    assert pick(going.path, other.path, run.path) == other.path
    assert pick(tmp_path / "none", tmp_path / "junk", going.path) is None


def test_small_study_writes_every_block_and_resumes(tmp_path, monkeypatch, capsys):
    """``--small`` of every study: one block each with its tables; a resume of the
    finished study recomputes nothing; ``--into`` replaces the blocks and keeps the
    prose."""
    monkeypatch.setenv("JAXFLOW_CACHE", str(tmp_path / "cache"))
    monkeypatch.chdir(tmp_path)
    out = tmp_path / "repro"
    only = []
    assert (
        reproduce.main(["--small", *only, "--run-dir", str(out), "--no-progress"]) == 0
    )
    text = (out / runner.GENERATED).read_text()
    blocks = common.read_blocks(text)
    assert set(blocks) == set(reproduce.STUDIES)
    assert "| Cd0 (ε = 0) |" in blocks["sweep-paper"]
    main = blocks["main-paper"]
    assert "| episode | seed 0 | seed 1 |" in main and "Deterministic policy" in main
    summary = json.loads((out / "main-paper" / "td3" / "summary.json").read_text())
    first = f"| 1 | {common.cell(summary['cd_late_mean'][0][0])} |"
    assert first in main  # the table is the run's numbers
    # the gradient policy, then TD3's main job of the same seed (training and
    # deterministic), each a row of the runs' numbers
    policy = out / "gradient-policy" / "policy-paper-seed0" / "summary.json"
    mine, td3 = (
        line.split(" | ")
        for line in blocks["gradient-policy"].splitlines()
        if line.startswith("| paper, seed 0 |")
    )
    cell = common.cell
    assert mine[1] == cell(json.loads(policy.read_text())["final_cd_late"])
    assert td3[1] == cell(summary["final_cd_late_per_seed"][0])
    assert td3[4] == cell(summary["final_eval_cd_late_per_seed"][0])
    manifest = json.loads((out / runfolder.MANIFEST).read_text())
    assert manifest["state"]["status"] == "finished"
    assert set(manifest["state"]["wall_s"]) == set(reproduce.STUDIES)

    def no_run(*a, **k):
        raise AssertionError("a finished part ran again")

    monkeypatch.setattr(runner, "run_part", no_run)
    target = tmp_path / "RESULTS.md"
    target.write_text(
        "prose before\n<!-- reproduce: main-paper -->\nstale\n"
        "<!-- /reproduce: main-paper -->\nprose after\n"
    )
    assert (
        reproduce.main(
            [
                "--small",
                *only,
                "--resume",
                str(out),
                "--no-progress",
                "--into",
                str(target),
            ]
        )
        == 0
    )
    merged = target.read_text()
    assert merged.startswith("prose before\n") and merged.endswith("prose after\n")
    assert "stale" not in merged and main in merged
    note = [
        line
        for line in capsys.readouterr().out.splitlines()
        if line.startswith(f"{target}: no block for ")
    ]
    assert len(note) == 1 and "sweep-paper" in note[0] and "main-paper" not in note[0]
    # --tables-from: the same blocks from the folder alone, which it only reads
    # (the resume above added its few seconds to the wall times: its blocks)
    blocks = common.read_blocks((out / runner.GENERATED).read_text())
    before = {p: p.read_bytes() for p in out.rglob("*") if p.is_file()}
    target.write_text(
        "a\n<!-- reproduce: sweep-paper -->\nold\n<!-- /reproduce: sweep-paper -->\nb\n"
    )
    assert reproduce.main(["--tables-from", str(out), "--into", str(target)]) == 0
    assert target.read_text() == f"a\n{blocks['sweep-paper']}\nb\n"
    capsys.readouterr()
    assert reproduce.main(["--tables-from", str(out)]) == 0
    assert common.read_blocks(capsys.readouterr().out) == blocks
    assert {p: p.read_bytes() for p in out.rglob("*") if p.is_file()} == before


def test_a_study_cut_between_parts_keeps_the_time_of_the_parts_it_finished(
    tmp_path, monkeypatch
):
    """A study's wall time is stored as each part ends, so a study that spans
    invocations counts the parts finished before the kill, not only the last
    invocation's; a study not yet finished gets no block."""
    calls = []

    def fake_part(folder, part, *, progress):
        calls.append(part.name)
        if len(calls) == 2:
            raise RuntimeError("killed")
        time.sleep(0.3)
        runfolder.create(folder, part.module).finish()

    monkeypatch.setattr(runner, "run_part", fake_part)
    out = tmp_path / "repro"
    argv = ["--small", "--only", "gradient-static", "--no-progress"]
    with pytest.raises(RuntimeError, match="killed"):
        reproduce.main([*argv, "--run-dir", str(out)])
    state = json.loads((out / runfolder.MANIFEST).read_text())["state"]
    assert state["wall_s"]["gradient-static"] >= 0.3
    assert "gradient-static" not in (state.get("studies_done") or [])


def test_every_study_has_parts_at_both_sizes(tmp_path):
    for study in reproduce.STUDIES.values():
        for small in (False, True):
            parts = study.parts(small, tmp_path / study.name)
            assert parts and all(p.module.startswith("experiments.") for p in parts)


def test_tables_from_only_prints_the_named_finished_studies(tmp_path, capsys):
    committed = folders.COMMITTED
    if not (committed / runfolder.MANIFEST).is_file():
        pytest.skip("no committed reproduce folder")
    assert (
        reproduce.main(["--tables-from", str(committed), "--only", "sweep-paper"]) == 0
    )
    assert list(common.read_blocks(capsys.readouterr().out)) == ["sweep-paper"]
    # a study the folder has not finished is named, with what it has
    manifest = json.loads((committed / runfolder.MANIFEST).read_text())
    manifest["state"].update(studies_done=["sweep-paper"], wall_s={"sweep-paper": 1.0})
    (tmp_path / runfolder.MANIFEST).write_text(json.dumps(manifest))
    with pytest.raises(SystemExit) as err:
        reproduce.main(["--tables-from", str(tmp_path), "--only", "main-paper"])
    assert err.value.code == 2
    message = capsys.readouterr().err
    assert "main-paper not finished there (finished: sweep-paper)" in message


def test_results_md_blocks_are_what_the_committed_folder_generates(capsys):
    """RESULTS.md's blocks are never edited by hand: regenerating them from the
    committed ``results/reproduce`` (read only) gives the same text, block by block."""
    root = pathlib.Path(__file__).resolve().parents[2]
    folder = root / "results" / "reproduce"
    if not (folder / runfolder.MANIFEST).is_file():
        pytest.skip("no committed reproduce folder")
    assert reproduce.main(["--tables-from", str(folder)]) == 0
    out = capsys.readouterr().out
    fresh = common.read_blocks(out)
    committed = common.read_blocks((root / "RESULTS.md").read_text())
    assert fresh, "the committed folder names no finished study"
    for name, text in fresh.items():
        assert committed.get(name) == text, f"RESULTS.md block {name} differs"
    # and the folder's own generated file is today's tables of it, not an older
    # program's (regenerate it with --tables-from after copying a study in)
    assert (folder / runner.GENERATED).read_text() == out
