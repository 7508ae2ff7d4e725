"""The one run-folder protocol, as every ``experiments`` command imports it.

The protocol itself (the manifest, the rules of a new run and of ``--resume``, the
checks made before computing, :class:`RunError`) lives in ``agents/runfolder.py``, so
that ``agents.serve`` follows the same rules without importing ``experiments``; read
its docstring. This module re-exports it unchanged (the same objects), and
:func:`check_memory` reads this module's :func:`total_memory`, so a test can patch it
here.
"""

from __future__ import annotations

from agents import runfolder as _runfolder
from agents.runfolder import (
    MANIFEST,
    PACKAGES,
    PROTOCOL_OPTIONS,
    STATUSES,
    HelpFormatter,
    Run,
    RunError,
    # private, as experiments.runs always had them (the commands use _json_value)
    _alive,  # noqa: F401
    _describe,  # noqa: F401
    _json_value,  # noqa: F401
    _like,  # noqa: F401
    _show,  # noqa: F401
    _suppress_defaults,  # noqa: F401
    _writable_parent,  # noqa: F401
    all_checked,
    atomic_write_text,
    check_new,
    check_output_file,
    check_resume_options,
    check_settings_match,
    create,
    environment,
    error_line,
    json_value,
    live_pid,
    mark_resumed,
    new_manifest,
    open_resume,
    option_flag,
    read_json,
    read_manifest,
    total_memory,
    typed_options,
    write_output_json,
    writes_here,
)

__all__ = [
    "MANIFEST",
    "PACKAGES",
    "PROTOCOL_OPTIONS",
    "STATUSES",
    "HelpFormatter",
    "Run",
    "RunError",
    "all_checked",
    "atomic_write_text",
    "check_memory",
    "check_new",
    "check_output_file",
    "check_resume_options",
    "check_settings_match",
    "create",
    "environment",
    "error_line",
    "json_value",
    "live_pid",
    "mark_resumed",
    "new_manifest",
    "open_resume",
    "option_flag",
    "read_json",
    "read_manifest",
    "total_memory",
    "typed_options",
    "write_output_json",
    "writes_here",
]


def check_memory(nbytes: float, what: str, *, fraction: float = 0.8) -> None:
    """:func:`agents.runfolder.check_memory` with this module's :func:`total_memory`
    (looked up at call time, so ``monkeypatch.setattr(runs, "total_memory", ...)``
    is what it sees)."""
    _runfolder.check_memory(nbytes, what, fraction=fraction, have=total_memory())
