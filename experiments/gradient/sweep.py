"""The static sweep of the same flow that a gradient run compares with (Fan et al.,
arXiv 2003.03419, Fig. 2: the 13 x 13 sweep of constant rotations): the reading
errors of its summary as one line naming ``--reference``, raised before any
computing. The summary itself is ``experiments.flowrl.reference.sweep_reference``'s,
which the static descent and the policy call inside :func:`reference_errors`."""

from __future__ import annotations

import contextlib

from agents import runfolder


@contextlib.contextmanager
def reference_errors(flow, path=None):
    """Reading the sweep of ``flow`` (``path``, else ``runs/sweep-<name>``) inside
    this block: its errors (no summary there, another flow, an unreadable or
    incomplete summary) come out as one :class:`RunError` line naming
    ``--reference``."""
    try:
        yield
    except (ValueError, OSError, KeyError, TypeError) as err:
        text = str(err).strip().splitlines()
        text = text[0] if text else type(err).__name__
        if isinstance(err, KeyError | TypeError):
            text = f"its summary.json lacks {text} (not a sweep's summary)"
        if not text.startswith(("--reference", "static sweep")):
            text = f"--reference {path or f'runs/sweep-{flow.name}'}: {text}"
        raise runfolder.RunError(text) from None


def checked_summary(summary: dict | None) -> dict | None:
    """``summary`` (None: no sweep) once its Cd0 and best point are numbers (a
    ``KeyError`` or ``TypeError`` otherwise, for :func:`reference_errors`)."""
    if summary is not None:
        best = summary["best"]
        for value in (summary["cd0"], best["cd"], best["eps1"], best["eps2"]):
            float(value)
    return summary
