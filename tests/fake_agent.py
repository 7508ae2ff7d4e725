"""A protocol A agent server for the lab client's tests (``jaxflow.tank.lab``): it
records every call, decodes the states it is sent (volts through the calibration and
the tare, or the ``"Cl_Cd"`` string) and answers a fixed action, or a scripted bad
reply at the ``bad_at``-th request (``docs/tank_protocol.md``, protocol A)."""

from __future__ import annotations

import threading

import numpy as np

from jaxflow.tank import calibration as tcal
from jaxflow.tank import protocol, rpc
from jaxflow.tank import protocol as tp


class FakeAgent:
    """A protocol A agent server that records its calls and answers a fixed action."""

    def __init__(self, action=(-1.0, 1.0), bad_reply=None, bad_at=3):
        self.calls: list[tuple] = []
        self.decoded: list[np.ndarray] = []
        self.action = action
        self.bad_reply = bad_reply
        self.bad_at = bad_at
        self.tare = None
        self.facts, self.cal = tp.TankFacts(), tcal.example_calibration()
        self.server = rpc.Server("127.0.0.1", 0)
        for name in (
            "init",
            "start_episode",
            "request_stochastic_action",
            "request_deterministic_action",
            "train",
            "save",
            "save_eval",
        ):
            self.server.register_function(getattr(self, name), name)
        self.thread = threading.Thread(
            target=self.server.serve_forever,
            kwargs={"poll_interval": 0.05},
            daemon=True,
        )
        self.thread.start()
        self.url = f"http://127.0.0.1:{self.server.port}/"

    def close(self):
        self.server.shutdown()
        self.server.server_close()

    def init(self, k):
        self.calls.append(("init", k))
        return k >= 0

    def start_episode(self, tare):
        self.calls.append(
            ("start_episode", "volts" if isinstance(tare, list) else tare)
        )
        self.tare = tare if isinstance(tare, list) else None
        return True

    def _act(self, name, payload):
        self.calls.append((name, type(payload).__name__))
        if isinstance(payload, list):
            self.decoded.append(
                tp.volts_to_coefficients(payload, self.cal, self.facts, self.tare)
            )
        else:
            cl, cd = (float(x) for x in payload.split("_"))
            self.decoded.append(np.array([cl, cd]))
        n = sum(c[0] == name for c in self.calls)
        if self.bad_reply is not None and n == self.bad_at:
            if self.bad_reply == "fault":
                raise rpc.fault(protocol.BAD_ARGUMENT, "the agent does not like this")
            return self.bad_reply
        if isinstance(payload, list):
            return list(self.action)
        return f"{self.action[0]!r}_{self.action[1]!r}"

    def request_stochastic_action(self, payload):
        return self._act("request_stochastic_action", payload)

    def request_deterministic_action(self, payload):
        return self._act("request_deterministic_action", payload)

    def train(self, steps):
        self.calls.append(("train", steps))
        return True

    def save(self, k):
        self.calls.append(("save", k))
        return True

    def save_eval(self, episode, repeat):
        self.calls.append(("save_eval", episode, repeat))
        return True
