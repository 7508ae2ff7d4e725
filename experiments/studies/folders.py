"""The study's run folders as the notebooks, the tests and the runner read them: the
committed full study (:data:`COMMITTED`), a folder's status from its manifest
(:func:`folder_status`) and the first finished of several (:func:`finished_run`)."""

from __future__ import annotations

import pathlib

from agents import runfolder

#: the full study's small files as committed with the repository (README,
#: "Regenerating RESULTS.md"); absent from a non-editable install
COMMITTED = pathlib.Path(__file__).resolve().parents[2] / "results" / "reproduce"


def folder_status(folder: pathlib.Path) -> str:
    """``new`` (absent or empty), ``finished``, or ``unfinished``."""
    if not folder.exists() or not any(folder.iterdir()):
        return "new"
    manifest = runfolder.read_json(folder / runfolder.MANIFEST, what="manifest")
    status = (manifest.get("state") or {}).get("status")
    return "finished" if status == "finished" else "unfinished"


def finished_run(*folders) -> pathlib.Path | None:
    """The first of ``folders`` whose manifest says its run finished, or None.

    What the notebooks read: a run of one's own under ``runs/`` first, then the
    committed study's folder (:data:`COMMITTED`); an absent, unfinished or unreadable
    folder is passed over.
    """
    for folder in map(pathlib.Path, folders):
        try:
            if folder_status(folder) == "finished":
                return folder
        except (runfolder.RunError, OSError):
            continue
    return None
