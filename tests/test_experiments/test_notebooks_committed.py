"""Notebooks 02 and 03 read the full study's committed run folders (issue 17, item 4).

nbmake runs every notebook small (``JAXFLOW_SMALL=1``, notebooks/conftest.py); here
they run as a reader opens them, ``JAXFLOW_SMALL=0``, where they must show the full
study's numbers from ``results/reproduce`` without computing anything.
"""

from __future__ import annotations

import json
import pathlib
import re

import nbclient
import nbformat
import pytest

from experiments.studies import folders

ROOT = pathlib.Path(__file__).resolve().parents[2]
STUDY = folders.COMMITTED

pytestmark = pytest.mark.skipif(
    not (STUDY / "sweep-paper" / "sweep").is_dir(), reason="no committed study here"
)


def _printed(name: str, monkeypatch) -> str:
    """The notebook's printed text, executed as a reader runs it (not small)."""
    monkeypatch.setenv("JAXFLOW_SMALL", "0")
    nb = nbformat.read(ROOT / "notebooks" / name, as_version=4)
    nbclient.NotebookClient(nb, timeout=120, kernel_name="python3").execute()
    return "".join(
        out.get("text", "")
        for cell in nb.cells
        if cell.cell_type == "code"
        for out in cell.get("outputs", [])
        if out.get("output_type") == "stream"
    )


def test_static_map_shows_the_committed_sweep(monkeypatch):
    # a sweep of one's own under runs/ comes first (on a clean clone: the committed)
    folder = folders.finished_run(
        ROOT / "runs" / "sweep-paper", STUDY / "sweep-paper" / "sweep"
    )
    text = _printed("02_static_map.ipynb", monkeypatch)
    n = json.loads((folder / "config.json").read_text())["n"]
    summary = json.loads((folder / "summary.json").read_text())
    best = summary["best"]
    assert f"{folder}: {n * n} points ({n} x {n})" in text
    assert f"Cd0 = {summary['cd0']:.3f}" in text
    assert (
        f"Cd* = {best['cd']:.3f} at eps1 = {best['eps1']:g}, eps2 = {best['eps2']:g}"
        in text
    )


@pytest.mark.skipif(
    folders.finished_run(STUDY / "main-paper" / "td3") is None,
    reason="no committed main job here",
)
def test_rl_results_show_the_committed_main_job(monkeypatch):
    run = folders.finished_run(
        ROOT / "runs" / "drag-paper-s5", STUDY / "main-paper" / "td3"
    )
    text = _printed("03_rl_results.ipynb", monkeypatch)
    summary = json.loads((run / "summary.json").read_text())
    assert f"{run} (experiments.drag_reduction, finished)" in text
    last = summary["cd_late_mean"][-1]
    line = re.search(rf"episode +{len(summary['cd_late_mean'])}: Cd per seed(.*)", text)
    assert line is not None
    assert [float(x) for x in line.group(1).split()] == pytest.approx(last, abs=5e-4)
    if run.is_relative_to(STUDY):  # the committed folder keeps no traces
        assert "holds no traces/" in text
