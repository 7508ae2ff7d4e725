"""The agent protocol A's server drives (agents.tank), in process: rewards,
the filter, the background training, the states its refusals name, one client per
episode, the policy outside an episode; the checkpoints' stale temporary files; and
the rule that ``agents`` imports nothing of ``jaxflow.tank`` but its protocol and
its RPC plumbing."""

import ast
import math
import os
import subprocess
import threading
import time
from pathlib import Path

import numpy as np
import pytest

from agents import checkpoint
from agents.tank.agent import TankAgent
from agents.tank.config import ServeConfig
from agents.tank.refusal import Refused
from jaxflow import files, filters, paper
from jaxflow.tank import protocol

ROOT = Path(__file__).resolve().parents[2]
TINY = {"hidden": (16, 16), "batch": 8, "capacity": 5000}


def make_agent(tmp_path, **options):
    return TankAgent(ServeConfig(run_dir=str(tmp_path), **{**TINY, **options}))


def refused(call, *args, code, match=(), **kwargs):
    """The message of the Refused ``call(*args, **kwargs)`` raises with ``code``;
    each of ``match`` must be in it."""
    with pytest.raises(Refused) as info:
        call(*args, **kwargs)
    message = str(info.value)
    assert info.value.code == code, message
    for words in (match,) if isinstance(match, str) else match:
        assert words in message, message
    return message


def run_episode(agent, states, *, stochastic=True, owner="local"):
    """One episode of ``(cl, cd)`` states; the actions answered."""
    agent.start_episode(owner=owner)
    return [agent.act(s, stochastic=stochastic, caller=owner) for s in states]


class Blocked:
    """An update that waits for :meth:`release` (a training that stays running)."""

    def __init__(self, update):
        self.update, self.gate, self.started = update, threading.Event(), 0

    def __call__(self, *args):
        self.started += 1
        assert self.gate.wait(60)
        return self.update(*args)

    def release(self):
        self.gate.set()


# -- rewards, filter, training ---------------------------------------------------------


def test_known_record_gives_known_rewards(tmp_path):
    a = make_agent(tmp_path, filter="none")
    actions = run_episode(a, [(0.2, 0.5)] * 3)
    assert a.train(0) == 1
    a.wait()
    rec = np.load(tmp_path / "episodes" / "episode_0001.npz")
    # Case I/II reward of the next state: -sgn(Cd) Cd^2 - 0.1 Cl^2.
    np.testing.assert_allclose(rec["reward"], [-0.25 - 0.004] * 2, rtol=1e-6)
    np.testing.assert_allclose(rec["state"], [[0.5, 0.2]] * 3)  # (Cd, Cl)
    np.testing.assert_array_equal(rec["action"], np.asarray(actions, np.float32))
    buf = a.buffer
    assert int(buf.size) == 2 and a.episode == 1
    np.testing.assert_allclose(buf.data.obs[:2], [[0.5, 0.2]] * 2)
    np.testing.assert_allclose(buf.data.action[:2], np.asarray(actions)[:2], rtol=1e-6)
    np.testing.assert_allclose(buf.data.reward[:2], [-0.254] * 2, rtol=1e-6)
    assert not bool(buf.data.terminated[:2].any())
    lines = (tmp_path / "metrics.csv").read_text().splitlines()
    assert lines[0].startswith("episode,steps,updates,transitions")
    assert lines[1].startswith("1,0,0,2,2,")


def test_drag_and_power_rewards(tmp_path):
    a = make_agent(tmp_path / "drag", filter="none", reward="drag")
    run_episode(a, [(0.2, -0.5), (0.2, 0.5)])
    a.train(0)
    a.wait()
    r = np.load(tmp_path / "drag" / "episodes" / "episode_0001.npz")["reward"]
    np.testing.assert_allclose(r, [-0.25], rtol=1e-6)

    p = make_agent(tmp_path / "power", filter="none", reward="power", cd0=1.171)
    assert p.config.one_action and p.config.explore_std == 0.01
    sent = run_episode(p, [(0.1, 0.9)] * 2)
    a1, a2 = (float(x) for x in sent[0])
    assert a2 == -a1  # one action a, sent as [-a, a] (eps2 = a eps_max)
    p.train(0)
    p.wait()
    r = np.load(tmp_path / "power" / "episodes" / "episode_0001.npz")["reward"]
    # eps_max and d / D are the paper's tank's, from protocol.TankFacts.
    facts = protocol.TankFacts()
    assert (facts.eps_max, facts.d / facts.D) == (3.66, 0.125)
    eps = abs(a1) * 3.66
    eta = (1.171 - 0.9) - paper.skin_friction_coefficient(
        paper.TANK_RE_SMALL
    ) * math.pi * 0.125 * 2 * eps**3
    np.testing.assert_allclose(r, [eta], rtol=1e-5)
    assert p.buffer.data.action.shape[1] == 1


def test_kalman_filter_is_applied(tmp_path):
    a = make_agent(tmp_path)  # kalman by default
    run_episode(a, [(0.4, 1.2)], stochastic=False)
    gain = 1.25 / (1.25 + 11.0)  # P- = P0 + Q, K = P- / (P- + R)
    np.testing.assert_allclose(
        a.record.filtered[-1], [gain * 1.2, gain * 0.4], rtol=1e-6
    )
    # A fresh episode resets the filter.
    run_episode(a, [(0.4, 1.2)], stochastic=False)
    np.testing.assert_allclose(
        a.record.filtered[-1], [gain * 1.2, gain * 0.4], rtol=1e-6
    )
    assert filters.KalmanParams().q == 0.25


def test_training_gate_and_updates(tmp_path):
    a = make_agent(tmp_path, filter="none")
    run_episode(a, [(i / 10, 1.0) for i in range(5)])  # 4 transitions < a batch
    a.train(20)
    a.wait()
    assert int(a.params.step) == 0
    run_episode(a, [(i / 10, 1.0) for i in range(10)])
    a.train(20)
    path = a.save()  # waits for the updates
    assert int(a.params.step) == 20 and a.buffer_size == 13
    rows = (tmp_path / "metrics.csv").read_text().splitlines()[1:]
    assert [r.split(",")[2] for r in rows] == ["0", "20"]
    assert math.isfinite(float(rows[1].split(",")[8]))  # critic loss
    assert path == tmp_path / "checkpoints" / "episode_0002"
    assert (path / "checkpoint.msgpack").is_file()


def test_training_error_is_reported_on_the_next_call(tmp_path, monkeypatch):
    a = make_agent(tmp_path, filter="none")
    for _ in range(2):  # fill the buffer past one batch
        run_episode(a, [(i / 10, 1.0) for i in range(6)])
        a.train(0)

    def broken(*args):
        raise RuntimeError("simulated failure")

    monkeypatch.setattr(a._trainer, "update", broken)
    run_episode(a, [(0.1, 1.0)] * 2)
    assert a.train(10) == 3
    msg = refused(a.start_episode, code=protocol.INTERNAL, match="simulated failure")
    assert "episode 3" in msg and "transitions were stored" in msg
    assert a.start_episode() == 4  # reported once, then the agent goes on
    assert a.buffer_size == 11


# -- the states a refusal names ---------------------------------------------------


def test_refusals_name_the_real_state(tmp_path, monkeypatch):
    """Issue 18: once the episode was handed to train, a request said "state
    'idle'"; it names the training in the background, then the trained state."""
    a = make_agent(tmp_path, filter="none")
    msg = refused(
        a.act,
        (0.1, 1.0),
        stochastic=True,
        code=protocol.WRONG_STATE,
        match=("state 'idle'", "start_episode"),
    )
    run_episode(a, [(i / 10, 1.0) for i in range(10)])  # 9 transitions >= a batch
    blocked = Blocked(a._trainer.update)
    monkeypatch.setattr(a._trainer, "update", blocked)
    a.train(5)
    try:
        for _ in range(600):
            if blocked.started:
                break
            time.sleep(0.05)
        assert a.training and a.status()["phase"] == "training"
        msg = refused(
            a.act,
            (0.1, 1.0),
            stochastic=True,
            code=protocol.WRONG_STATE,
            match=(
                "state 'training'",
                "episode 1",
                "handed to train",
                "background",
                "start_episode",
            ),
        )
        assert "idle" not in msg
        msg = refused(
            a.train,
            5,
            code=protocol.WRONG_STATE,
            match=("episode 1 was already handed to train", "training"),
        )
        assert "idle" not in msg
    finally:
        blocked.release()
    a.wait()
    assert a.status()["phase"] == "trained"
    msg = refused(
        a.act,
        (0.1, 1.0),
        stochastic=True,
        code=protocol.WRONG_STATE,
        match=("state 'trained'", "episode 1", "start_episode"),
    )
    assert "idle" not in msg and "background" not in msg
    # The record of the trained episode stands for save_eval.
    assert a.save_eval(1, 0).is_file()


# -- one client per episode ----------------------------------------------------------


def test_an_episode_belongs_to_the_client_that_started_it(tmp_path):
    """Issue 18: two labs' requests were interleaved into one record and one
    filter; another client's request, train or save_eval is now refused, naming the
    owner and the episode, and changes nothing."""
    a = make_agent(tmp_path)
    a.start_episode(owner="client A")
    a.act((0.1, 1.0), stochastic=True, caller="client A")
    kf, key = a.record.kf, a.state.key
    for call, args, kwargs in [
        (a.act, ((0.2, 1.1),), {"stochastic": True}),
        (a.act, ((0.2, 1.1),), {"stochastic": False}),
        (a.train, (10,), {}),
        (a.save_eval, (1, 0), {}),
    ]:
        refused(
            call,
            *args,
            **kwargs,
            caller="client B",
            code=protocol.WRONG_STATE,
            match=("episode 1 belongs to another client (client A)", "not to client B"),
        )
    # Nothing of B's reached the record, the filter or the key.
    assert a.record.steps == 1 and a.record.kf is kf and a.state.key is key
    assert not (tmp_path / "eval").exists() and not (tmp_path / "episodes").exists()
    a.act((0.2, 1.1), stochastic=True, caller="client A")
    assert a.record.steps == 2
    # Nor may B end A's unfinished episode by starting, initialising or
    # restoring while A is heard from ...
    for call, args in ((a.start_episode, ()), (a.fresh, ()), (a.restore, (0,))):
        kwargs = {"owner": "client B"} if call == a.start_episode else {
            "caller": "client B"}
        refused(call, *args, **kwargs, code=protocol.WRONG_STATE,
                match=("episode 1 of another client (client A) is in progress",
                       "2 steps"))
    assert a.record.owner == "client A" and a.record.steps == 2
    # ... but after A's silence B takes over (a restarted lab goes on); the former
    # owner is then refused, naming the new owner.
    a.owner_silence_s = 0.05
    time.sleep(0.1)
    assert a.start_episode(owner="client B") == 1
    refused(
        a.act,
        (0.1, 1.0),
        stochastic=True,
        caller="client A",
        code=protocol.WRONG_STATE,
        match="belongs to another client (client B)",
    )
    a.act((0.1, 1.0), stochastic=True, caller="client B")
    assert a.train(0, caller="client B") == 1
    # After train, the record is B's too (save_eval), but the policy is anyone's.
    refused(
        a.save_eval,
        1,
        0,
        caller="client A",
        code=protocol.WRONG_STATE,
        match="client B",
    )
    assert a.act((0.1, 1.0), stochastic=False, caller="client A").shape == (2,)


def test_a_single_client_is_never_refused(tmp_path):
    a = make_agent(tmp_path)
    for _ in range(2):
        run_episode(a, [(0.1, 1.0)] * 3, owner="host 127.0.0.1")
        a.train(0, caller="host 127.0.0.1")
        a.save_eval(a.episode + 1, 0, caller="host 127.0.0.1")
    a.wait()
    assert a.episode == 2


# -- the policy outside an episode ----------------------------------------------------


def test_deterministic_request_outside_an_episode_is_the_policy_only(tmp_path):
    """Issue 18: the published server answered request_deterministic_action at any
    time; outside an episode it is answered from a fresh filter, recording nothing.
    A stochastic one stays refused."""
    a = make_agent(tmp_path)  # Kalman: a fresh filter is visible in the answer
    key = a.state.key
    outside = a.act((0.3, 0.9), stochastic=False, caller="client X")
    assert a.record is None and a.state.key is key
    assert outside.shape == (2,) and np.all(np.abs(outside) <= 1)
    # The same as the first step of an episode, whose filter is fresh too.
    first = run_episode(a, [(0.3, 0.9)], stochastic=False)[0]
    np.testing.assert_array_equal(outside, first)
    # A second one outside gives the same answer: no filter state carried over.
    a.train(0)
    again = a.act((0.3, 0.9), stochastic=False, caller="client Y")
    np.testing.assert_array_equal(again, first)
    assert a.record.steps == 1  # the trained record is untouched
    refused(
        a.act,
        (0.3, 0.9),
        stochastic=True,
        code=protocol.WRONG_STATE,
        match="state 'trained'",
    )
    a.fresh()
    refused(
        a.act,
        (0.3, 0.9),
        stochastic=True,
        code=protocol.WRONG_STATE,
        match="state 'idle'",
    )


def test_deterministic_request_outside_waits_for_the_training(tmp_path):
    a = make_agent(tmp_path, filter="none")
    run_episode(a, [(i / 10, 1.0) for i in range(10)])
    a.train(50)
    answered = a.act((0.3, 0.9), stochastic=False)  # after the 50 updates
    assert int(a.params.step) == 50 and not a.training
    np.testing.assert_array_equal(answered, a.act((0.3, 0.9), stochastic=False))


# -- checkpoints: the temporary files of a crashed save ------------------------------


def _dead_pid() -> int:
    proc = subprocess.Popen(["true"])
    proc.wait()
    return proc.pid


def test_clean_stale_temps_removes_only_dead_writers_files(tmp_path):
    folder = tmp_path / "checkpoints" / "episode_0003"
    checkpoint.save(folder, {"x": np.arange(3)})
    live = subprocess.Popen(["sleep", "60"])
    try:
        dead = folder / f".checkpoint.msgpack.tmp-{_dead_pid()}"
        mine = folder / f".checkpoint.json.tmp-{os.getpid()}"
        other = folder / f".checkpoint.msgpack.tmp-{live.pid}"
        top = tmp_path / f".metrics.csv.tmp-{_dead_pid()}"
        unrelated = folder / ".notes.tmp-x"
        for path in (dead, mine, other, top, unrelated):
            path.write_bytes(b"half a checkpoint")
        assert files.clean_stale_temps(tmp_path) == sorted([dead, top])
        assert mine.exists() and other.exists() and unrelated.exists()
        assert not dead.exists() and not top.exists()
        # The checkpoint beside them is intact.
        tree = checkpoint.restore(folder, {"x": np.zeros(3, int)})
        np.testing.assert_array_equal(tree["x"], np.arange(3))
    finally:
        live.kill()
        live.wait()


def test_atomic_write_names_its_temp_file_as_clean_stale_temps_reads_it(
    tmp_path, monkeypatch
):
    """A write that dies before its rename leaves the file clean_stale_temps finds."""

    def crash(src, dst):
        raise KeyboardInterrupt("killed")

    monkeypatch.setattr(os, "replace", crash)
    with pytest.raises(KeyboardInterrupt):
        files.atomic_write(tmp_path / "checkpoint.msgpack", b"abc")
    monkeypatch.undo()
    left = [p.name for p in tmp_path.iterdir()]
    assert left == [f".checkpoint.msgpack.tmp-{os.getpid()}"]
    # Ours (alive) is kept; the same file of a dead process is removed.
    assert files.clean_stale_temps(tmp_path) == []
    stale = tmp_path / f".checkpoint.msgpack.tmp-{_dead_pid()}"
    (tmp_path / left[0]).rename(stale)
    assert files.clean_stale_temps(tmp_path) == [stale]


# -- the import rule ----------------------------------------------------------------


def _tank_imports(path: Path) -> set[str]:
    """The ``jaxflow.tank`` modules a file imports (``jaxflow.tank`` itself as
    ``""``), whatever the form of the import."""
    found = set()
    for node in ast.walk(ast.parse(path.read_text(), str(path))):
        if isinstance(node, ast.Import):
            names = [alias.name for alias in node.names]
        elif isinstance(node, ast.ImportFrom) and node.level == 0 and node.module:
            if node.module == "jaxflow":
                names = [f"jaxflow.{alias.name}" for alias in node.names]
            elif node.module == "jaxflow.tank":
                names = [f"jaxflow.tank.{alias.name}" for alias in node.names]
            else:
                names = [node.module]
        else:
            continue
        for name in names:
            if name == "jaxflow.tank" or name.startswith("jaxflow.tank."):
                found.add(name.removeprefix("jaxflow.tank").lstrip("."))
    return found


def test_agents_import_only_the_protocol_and_rpc_of_the_tank():
    """Issue 18: imports run experiments -> agents -> jaxflow, and ``agents`` takes
    of ``jaxflow.tank`` only its protocol and its RPC plumbing."""
    files = sorted((ROOT / "agents").rglob("*.py"))
    names = {f.relative_to(ROOT / "agents").as_posix() for f in files}
    assert {"serve.py", "tank/agent.py"} <= names
    used = {f.relative_to(ROOT / "agents").as_posix(): _tank_imports(f) for f in files}
    bad = {
        name: sorted(mods - {"protocol", "rpc"})
        for name, mods in used.items()
        if mods - {"protocol", "rpc"}
    }
    assert bad == {}, bad
    assert used["serve.py"] == {"protocol", "rpc"}
    # The agent (agents/tank/) takes the protocol only: the RPC is the server's.
    assert set().union(*(m for n, m in used.items() if n.startswith("tank/"))) == {
        "protocol"
    }


def test_the_import_rule_sees_every_form(tmp_path):
    probe = tmp_path / "probe.py"
    probe.write_text(
        "import jaxflow.tank.emulator\n"
        "from jaxflow.tank import calibration, protocol\n"
        "from jaxflow.tank.lab import drive_agent\n"
        "from jaxflow import tank\n"
        "def f():\n    import jaxflow.tank.env as e\n"
    )
    assert _tank_imports(probe) == {
        "emulator",
        "calibration",
        "protocol",
        "lab",
        "",
        "env",
    }
