"""Real servers in subprocesses on loopback, for the tank link's tests.

``Served(module, args, banner)`` starts ``python -m module *args`` and, on
``ready()``, waits for the one line each server prints when it listens
(``<banner> http://HOST:PORT/``); stderr goes to a file (a pipe nobody reads could
fill and block the server); ``close()`` terminates, then kills.
"""

from __future__ import annotations

import os
import pathlib
import selectors
import signal
import subprocess
import sys
import tempfile

ROOT = pathlib.Path(__file__).resolve().parents[1]


def clean_env(**extra) -> dict:
    """The environment for a server: the repository importable, no token, CPU."""
    env = dict(os.environ)
    env["PYTHONPATH"] = str(ROOT) + os.pathsep + env.get("PYTHONPATH", "")
    env.pop("JAXFLOW_TOKEN", None)
    env.setdefault("JAX_PLATFORMS", "cpu")
    env.update(extra)
    return env


class Served:
    """A server subprocess; see the module docstring."""

    def __init__(self, module, args, banner, *, env=None, log_path=None):
        self.banner = banner
        if log_path is None:
            self.log = tempfile.TemporaryFile(mode="w+")
        else:
            self.log = open(log_path, "w+")
        self.proc = subprocess.Popen(
            [sys.executable, "-m", module, *args],
            cwd=ROOT,
            env=clean_env() if env is None else env,
            stdout=subprocess.PIPE,
            stderr=self.log,
            text=True,
        )
        self.url = None
        self._log_text = ""

    def stderr(self) -> str:
        if self.log.closed:
            return self._log_text
        self.log.flush()
        self.log.seek(0)
        return self.log.read()

    def ready(self, timeout: float = 120.0):
        if self.url is None:
            sel = selectors.DefaultSelector()
            sel.register(self.proc.stdout, selectors.EVENT_READ)
            line = self.proc.stdout.readline() if sel.select(timeout) else ""
            sel.close()
            if not line.startswith(self.banner):
                self.close()  # the log outlives close() for this message
                raise AssertionError(
                    f"no {self.banner!r} line ({line!r}); stderr:\n"
                    f"{self._log_text[-3000:]}"
                )
            self.url = line.split()[-1]
            self.port = int(self.url.rsplit(":", 1)[1].strip("/"))
        return self

    def kill(self) -> None:
        """``kill -9``: the server dies mid-call, as a crashed lab program does."""
        if self.proc.poll() is None:
            self.proc.send_signal(signal.SIGKILL)
            self.proc.wait(10)

    def close(self) -> None:
        if self.proc.poll() is None:
            self.proc.terminate()
            try:
                self.proc.wait(10)
            except subprocess.TimeoutExpired:
                self.proc.kill()
                self.proc.wait(10)
        if self.proc.stdout is not None:
            self.proc.stdout.close()
        if not self.log.closed:
            self._log_text = self.stderr()
            self.log.close()

    def __enter__(self):
        return self.ready()

    def __exit__(self, *exc):
        self.close()


def emulator(*args, env=None, log_path=None) -> Served:
    """``python -m jaxflow.tank --port 0 *args`` (protocol T)."""
    return Served(
        "jaxflow.tank",
        ["--port", "0", *args],
        "tank emulator listening on http://",
        env=env,
        log_path=log_path,
    )


def agent_server(*args, env=None, log_path=None) -> Served:
    """``python -m agents.serve --port 0 *args`` (protocol A)."""
    return Served(
        "agents.serve",
        ["--port", "0", *args],
        "agent server listening on http://",
        env=env,
        log_path=log_path,
    )
