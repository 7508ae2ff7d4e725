"""The record and metrics files of a protocol A agent's run folder.

``episodes/episode_KKKK.npz`` (the record handed to ``train``),
``eval/episode_EEEE_R.npz`` (``save_eval``) and ``metrics.csv`` (one row per
training), each written atomically (``agents.checkpoint.atomic_write``).
"""

from __future__ import annotations

import csv
import io
from pathlib import Path

from jaxflow import files

METRICS_FIELDS = (
    "episode",
    "steps",
    "updates",
    "transitions",
    "buffer",
    "cd_mean",
    "cl_mean",
    "return",
    "critic_loss",
    "wall_s",
)


def write_npz(path: Path, arrays: dict) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    files.atomic_npz(path, arrays)


def append_metrics(path: Path, row: dict) -> None:
    """Append a row to the CSV, atomically (the whole file is rewritten)."""
    old = path.read_text() if path.is_file() else ""
    out = io.StringIO()
    writer = csv.DictWriter(out, fieldnames=METRICS_FIELDS, lineterminator="\n")
    if not old:
        writer.writeheader()
    writer.writerow({k: row[k] for k in METRICS_FIELDS})
    files.atomic_write(path, (old + out.getvalue()).encode())
