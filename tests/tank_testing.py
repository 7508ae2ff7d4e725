"""Helpers shared by the tank's test files: the emulator as a real server in a
subprocess (``python -m jaxflow.tank``), its JSON-lines event log, XML-RPC faults,
and the fuzzing budget."""

from __future__ import annotations

import contextlib
import json
import pathlib
import sys
import xmlrpc.client

import pytest
import servers
from hypothesis import HealthCheck, settings

ROOT = pathlib.Path(__file__).resolve().parents[1]
FUZZ = settings(
    max_examples=60,
    deadline=None,
    suppress_health_check=[HealthCheck.function_scoped_fixture],
)


def command(*args: str) -> list[str]:
    """``python -m jaxflow.tank ARGS`` as an argv."""
    return [sys.executable, "-m", "jaxflow.tank", *args]


def server_env(**extra) -> dict:
    """The environment of a server subprocess (``servers.clean_env``)."""
    return servers.clean_env(**extra)


@contextlib.contextmanager
def emulator(*args: str, env: dict | None = None, startup_s: float = 30.0):
    """A tank emulator subprocess on a free port; yields its URL; always killed."""
    with servers.emulator(*args, env=env or server_env()) as served:
        served.ready(startup_s)
        yield served.url


def read_log(path: pathlib.Path) -> list[dict]:
    return [json.loads(line) for line in path.read_text().splitlines() if line]


def fault_of(call, *args) -> xmlrpc.client.Fault:
    """The XML-RPC fault that ``call(*args)`` raises (the test fails if none)."""
    with pytest.raises(xmlrpc.client.Fault) as info:
        call(*args)
    return info.value
