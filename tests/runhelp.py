"""Helpers shared by the tests of the commands' run protocol (as tests/flows.py holds
the shared flows): the learning commands' coarse task, a wake cache for a module's
runs, and the patch that makes computing fail a test of a refusal."""

from __future__ import annotations

import contextlib
import importlib
import json
import os
import pathlib

from agents import runfolder

#: The learning commands' coarse task: 8 cells per D (128 x 64; dt 0.12/7, 7 steps
#: per action), 1 D/U of control from t = 1: 9 actions per episode, the late window
#: t >= 1.75 its last 3; batches of 8. Each test file adds its updates and widths.
COARSE_TASK = [
    "--cells-per-d",
    "8",
    "--t-start",
    "1",
    "--t-end",
    "2",
    "--t-settle",
    "0.75",
    "--batch",
    "8",
]


@contextlib.contextmanager
def wake_cache(path: pathlib.Path):
    """``$JAXFLOW_CACHE`` set to ``path`` inside, restored after (for a module-scoped
    fixture, where ``monkeypatch`` is not available)."""
    old = os.environ.get("JAXFLOW_CACHE")
    os.environ["JAXFLOW_CACHE"] = str(path)
    try:
        yield path
    finally:
        if old is None:
            os.environ.pop("JAXFLOW_CACHE")
        else:
            os.environ["JAXFLOW_CACHE"] = old


def forbid(monkeypatch, targets, error: type[BaseException] = AssertionError,
           message: str = "computed before refusing") -> None:
    """Every ``(module, name)`` of ``targets`` (a module or its dotted name) raises
    ``error(message)`` when called: a refusal must come before any of them."""

    def forbidden(*args, **kwargs):
        raise error(message)

    for module, name in targets:
        if isinstance(module, str):
            module = importlib.import_module(module)
        monkeypatch.setattr(module, name, forbidden)


def manifest(folder) -> dict:
    """A run folder's manifest as stored."""
    return json.loads((pathlib.Path(folder) / runfolder.MANIFEST).read_text())
