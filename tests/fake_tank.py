"""A minimal in-process protocol T tank with scripted faults, for the tank
environment's tests (the full emulator is ``jaxflow.tank``).

Lockstep: every ``tank.step`` advances one control interval at once. The forces are
a known function of the command (``cd = 1 - 0.3 (a2 - a1) / 2``, ``cl = 0.1 (a1 +
a2)``), so tests can check what the agent saw. ``abort_at = (episode, live_step)``
answers that step with an ABORTED fault, as the watchdog does; ``late_at`` makes
the tank's clock lose an interval at that step, as a paced tank does when a step
arrives after its tick.
"""

import threading

from jaxflow.tank import protocol, rpc


class FakeTank:
    def __init__(self, still_s=0.5, tow_s=2.0, hz=10.0):
        self.still_s, self.tow_s, self.hz = still_s, tow_s, hz
        self.state, self.episode, self.t = "idle", 0, 0.0
        self.steps = 0  # tank.step calls, all tows
        self.commands = []  # (episode, t, a1, a2) of live steps
        self.abort_at = self.late_at = None
        self.server = None

    def info(self):
        return dict(
            protocol="T1", control_hz=self.hz, daq_hz=1000.0, eps_max=3.66,
            rho=1000.0, U=0.2, D=0.0508, L=0.4572, d=0.00635,
            still_s=self.still_s, tow_s=self.tow_s,
        )

    def start_episode(self):
        if self.state == "towing":
            raise rpc.fault(protocol.WRONG_STATE, "state 'towing': a tow is running")
        self.state, self.t = "towing", 0.0
        self.episode += 1
        return {"episode": self.episode}

    def step(self, a1, a2):
        if self.state != "towing":
            raise rpc.fault(protocol.WRONG_STATE, f"state {self.state!r}")
        self.steps += 1
        live_step = round((self.t - self.still_s) * self.hz) + 1
        if self.t >= self.still_s - 1e-9:
            if self.abort_at == (self.episode, live_step):
                self.state = "aborted"
                raise rpc.fault(
                    protocol.ABORTED, "aborted by the watchdog: 0.31 s silent"
                )
            self.commands.append((self.episode, self.t, a1, a2))
        else:
            a1 = a2 = 0.0
        lost = self.t >= self.still_s - 1e-9 and self.late_at == (
            self.episode, live_step
        )
        self.t = round(self.t + (2.0 if lost else 1.0) / self.hz, 9)
        live = self.still_s < self.t <= self.tow_s + 1e-9
        return dict(
            t=self.t, cd=1.0 - 0.3 * (a2 - a1) / 2, cl=0.1 * (a1 + a2),
            live=bool(live), done=bool(self.t >= self.tow_s - 1e-9),
        )

    def end_episode(self):
        self.state = "idle"
        return {"episode": self.episode, "samples": 100}


def serve(**kwargs):
    """Start a :class:`FakeTank` server on a free loopback port; returns
    ``(tank, url)``. ``tank.server.shutdown(); tank.server.server_close()`` cuts
    the link."""
    tank = FakeTank(**kwargs)
    server = rpc.Server(port=0)
    tank.server = server
    for name in ("info", "start_episode", "step", "end_episode"):
        server.register_function(getattr(tank, name), f"tank.{name}")
    server.register_function(lambda: True, "tank.stop")
    threading.Thread(target=server.serve_forever, daemon=True).start()
    return tank, f"http://127.0.0.1:{server.port}/"
