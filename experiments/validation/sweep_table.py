"""The static sweep's table (``table.csv`` in its run folder): one row per point
(eps1, eps2), the main cylinder's force statistics, then, with several bodies, each
other body's mean Cd and the bodies' summed mean Cd and Cl. Written a batch at a time
(:func:`append_rows`), read plainly (:func:`read_table`) or checked whole for a resume
(:func:`read_table_checked`).
"""

from __future__ import annotations

import csv
import math
import os
import pathlib

#: The table's file in a sweep's run folder.
TABLE = "table.csv"
#: The main cylinder's columns (every sweep's table starts with them).
COLUMNS = [
    "eps1",
    "eps2",
    "cd_mean",
    "cd_std",
    "cl_mean",
    "cl_std",
    "cdp_mean",
    "clp_mean",
]


def columns(config) -> list[str]:
    """The table's columns: the main cylinder's statistics, then (several bodies) each
    other body's mean Cd and the bodies' summed mean Cd and Cl (where the momentum
    goes)."""
    if len(config.bodies) < 2:
        return list(COLUMNS)
    return COLUMNS + [f"cd_{b.name}" for b in config.bodies[1:]] + ["cd_all", "cl_all"]


def point_key(eps1, eps2) -> tuple[float, float]:
    """A point's (eps1, eps2) as a key that survives the table's 8 digits."""
    return (round(float(eps1), 6), round(float(eps2), 6))


def read_table(path: pathlib.Path) -> list[dict]:
    """The rows of a sweep's ``table.csv`` ([] if there is none)."""
    path = pathlib.Path(path)
    if not path.exists():
        return []
    with path.open() as f:
        return [{k: float(v) for k, v in row.items()} for row in csv.DictReader(f)]


def read_table_checked(path: pathlib.Path, fields: list[str]) -> list[dict]:
    """The rows of a table a resume continues: ``ValueError`` on anything but whole
    rows of finite numbers under the header ``fields`` (a truncated last line, another
    sweep's columns)."""
    text = pathlib.Path(path).read_text()
    if not text.endswith("\n"):
        raise ValueError("its last line is cut off")
    reader = csv.DictReader(text.splitlines())
    if reader.fieldnames != fields:
        raise ValueError(f"columns {reader.fieldnames}, expected {fields}")
    rows = []
    for k, row in enumerate(reader, start=2):
        if None in row or any(v is None for v in row.values()):
            raise ValueError(f"line {k} has {len(row)} fields")
        values = {c: float(v) for c, v in row.items()}
        if not all(math.isfinite(v) for v in values.values()):
            raise ValueError(f"line {k} is not finite")
        rows.append(values)
    return rows


def append_rows(path: pathlib.Path, rows: list[dict], fields=COLUMNS):
    """``rows`` appended to the table at ``path`` (its header first if new), synced
    to disk before returning: a stopped sweep keeps every batch it finished."""
    new = not path.exists()
    with path.open("a", newline="") as f:
        w = csv.DictWriter(f, fieldnames=fields)
        if new:
            w.writeheader()
        for row in rows:
            w.writerow({k: f"{row[k]:.8g}" for k in fields})
        f.flush()
        os.fsync(f.fileno())
