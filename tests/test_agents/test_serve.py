"""The protocol A surface (agents.serve): payloads decoded and refused as faults,
the method table, the run folder, the command line, and real servers in subprocesses
driven as labs would (one client per episode among them). The agent it drives is
tested in test_tank_agent.py."""

import http.client
import json
import math
import shutil
import socket
import subprocess
import sys
import time
import xmlrpc.client
from pathlib import Path

import numpy as np
import pytest
import servers
from hypothesis import given, settings
from hypothesis import strategies as st

from agents import runfolder, serve
from agents.serve import AgentServer, parse_state_string
from agents.tank.config import ServeConfig
from jaxflow.tank import calibration as tcal
from jaxflow.tank import protocol, rpc
from jaxflow.tank import protocol as tp

ROOT = Path(__file__).resolve().parents[2]
TINY = {"hidden": (16, 16), "batch": 8, "capacity": 5000}
TINY_ARGS = ["--hidden", "16", "16", "--batch", "8", "--capacity", "5000"]
FUZZ = settings(max_examples=150, deadline=None)
FACTS = tp.TankFacts()
CAL = tcal.example_calibration()


def fault_code(call, *args):
    """The XML-RPC fault code ``call(*args)`` raises (fails on anything else)."""
    with pytest.raises(xmlrpc.client.Fault) as info:
        call(*args)
    return info.value.faultCode


def faults(call, *args, code, match=None):
    with pytest.raises(xmlrpc.client.Fault) as info:
        call(*args)
    assert info.value.faultCode == code, info.value.faultString
    if match is not None:
        assert match in info.value.faultString, info.value.faultString
    return info.value.faultString


def volts_for(cd, cl, n=10, offset=None):
    """Channel-major raw volts of n samples reading (Cd, Cl)."""
    return tcal.coefficients_to_volts(np.tile([cd, cl], (n, 1)), CAL, FACTS, offset)


@pytest.fixture(scope="module")
def agent(tmp_path_factory):
    """One in-process server with the voltage path (filter off: known rewards)."""
    run = tmp_path_factory.mktemp("agent")
    return AgentServer(ServeConfig(run_dir=str(run), filter="none", **TINY),
                       calibration=CAL, facts=FACTS)


def make_agent(tmp_path, **options):
    return AgentServer(ServeConfig(run_dir=str(tmp_path), **{**TINY, **options}))


# -- the string state ------------------------------------------------------------------


@pytest.mark.parametrize(
    "text, expected",
    [("1.2E-4_1.171", (1.2e-4, 1.171)), ("-0.0_0.72", (-0.0, 0.72)),
     ("0_1", (0.0, 1.0)), (".5_3.", (0.5, 3.0)), ("1e3_-2.5e-01", (1e3, -0.25)),
     ("+0.1_1.0E0", (0.1, 1.0))],
)
def test_state_strings_as_java_prints_them(text, expected):
    assert parse_state_string(text) == expected


@pytest.mark.parametrize(
    "text",
    ["", "1.0", "1_2_3", "NaN_1.0", "1.0_Infinity", "inf_1", " 1.0_2.0", "1.0_2.0\n",
     "1,0_2", "0x1p3_1", "1e_2", "1..0_2", "_", "1.0_", "١_2", "1e999_1", "2e4_1"],
)
def test_malformed_state_strings_fault(text):
    msg = faults(parse_state_string, text, code=protocol.BAD_ARGUMENT)
    assert "state" in msg


@FUZZ
@given(st.text(alphabet=st.sampled_from(list("0123456789.eE+-_ nNaIif,x")), max_size=20)
       | st.text(max_size=20))
def test_state_parser_fuzz(text):
    """Any text parses to two finite numbers that its fields spell, or faults."""
    try:
        cl, cd = parse_state_string(text)
    except xmlrpc.client.Fault as err:
        assert err.faultCode == protocol.BAD_ARGUMENT
        return
    parts = text.split("_")
    assert len(parts) == 2
    assert (cl, cd) == (float(parts[0]), float(parts[1]))
    assert math.isfinite(cl) and math.isfinite(cd)


finite = st.floats(-1e4, 1e4, allow_nan=False, allow_infinity=False)


@FUZZ
@given(finite, finite, st.sampled_from(["{!r}", "{:E}", "{:.3e}", "{:f}"]))
def test_state_parser_round_trip(cl, cd, fmt):
    text = fmt.format(cl) + "_" + fmt.format(cd)
    assert parse_state_string(text) == (float(fmt.format(cl)), float(fmt.format(cd)))


not_a_state = st.one_of(
    st.integers(), st.floats(), st.booleans(), st.binary(),
    st.dictionaries(st.text(max_size=3), st.integers(), max_size=2),
)


@FUZZ
@given(payload=not_a_state)
def test_other_payload_types_fault(agent, payload):
    agent.start_episode(-1)
    for call in (agent.request_stochastic_action, agent.request_deterministic_action):
        assert fault_code(call, payload) == protocol.BAD_ARGUMENT


# -- the voltage path ------------------------------------------------------------------

element = st.one_of(
    st.floats(-10, 10), st.floats(), st.integers(-10**30, 10**30), st.booleans(),
    st.text(max_size=3), st.just([1.0]), st.none(),
)


@FUZZ
@given(payload=st.lists(element, max_size=30))
def test_voltage_fuzz(agent, payload):
    """Malformed voltage lists fault with BAD_ARGUMENT; good ones give an action."""
    agent.start_episode(volts_for(1.0, 0.0))
    try:
        action = agent.request_stochastic_action(payload)
    except xmlrpc.client.Fault as err:
        assert err.faultCode == protocol.BAD_ARGUMENT, err.faultString
        return
    assert len(payload) % 6 == 0 and payload
    assert all(type(v) in (float, int) for v in payload)
    assert all(math.isfinite(v) for v in payload)
    assert isinstance(action, list) and len(action) == 2
    assert all(type(a) is float and -1 <= a <= 1 for a in action)


@pytest.mark.parametrize(
    "payload, words",
    [([], "multiple of 6"), ([0.0] * 7, "7 values"), ([0.0] * 5 + ["1"], "voltage 5"),
     ([0.0] * 5 + [True], "bool"), ([0.0] * 5 + [math.nan], "not finite"),
     ([0.0] * 5 + [math.inf], "not finite"), ([0.0] * 5 + [10**400], "out of range"),
     ([1e300] * 6, "not a finite coefficient")],
)
def test_bad_voltage_lists_name_the_problem(agent, payload, words):
    agent.start_episode(volts_for(1.0, 0.0))
    faults(agent.request_deterministic_action, payload, code=protocol.BAD_ARGUMENT,
           match=words)


def test_tare_is_subtracted(agent):
    tare = volts_for(1.171, 0.3, offset=[0.1, -0.2, 0.05, 0, 0.3, 0])
    agent.start_episode(tare)
    live = volts_for(1.171 - 0.4, 0.3 + 0.25, n=100,
                     offset=[0.1, -0.2, 0.05, 0, 0.3, 0])
    action = agent.request_stochastic_action(live)
    assert len(action) == 2
    # Recorded unfiltered (Cd, Cl): the live reading minus the tare.
    np.testing.assert_allclose(agent.agent.record.unfiltered[-1], [-0.4, 0.25],
                               atol=1e-5)


def test_rig_options_set_the_coefficients_scale(tmp_path):
    # The published server divided by a 2 in x 20 in cylinder (L/D = 10): the same
    # volts read as 9/10 of the coefficients of the default L = 9 D rig.
    args = serve.build_parser().parse_args(["--span", str(20 * 0.0254)])
    facts = serve.facts_from_args(args)
    assert facts.L == pytest.approx(0.508) and facts.D == FACTS.D
    a = AgentServer(ServeConfig(run_dir=str(tmp_path), filter="none", **TINY),
                    calibration=CAL, facts=facts)
    a.start_episode(volts_for(0.0, 0.0))
    a.request_stochastic_action(volts_for(1.0, 0.5))
    np.testing.assert_allclose(a.agent.record.unfiltered[-1], [0.9, 0.45],
                               rtol=1e-5)
    with pytest.raises(ValueError):
        serve.facts_from_args(serve.build_parser().parse_args(["--span", "-1"]))


def test_voltage_payload_needs_calibration(tmp_path):
    a = make_agent(tmp_path)
    faults(a.start_episode, volts_for(1.0, 0.0), code=protocol.BAD_ARGUMENT,
           match="--calibration")
    a.start_episode(-1)
    faults(a.request_stochastic_action, [0.0] * 6, code=protocol.BAD_ARGUMENT,
           match="--calibration")


def test_modes_are_not_mixed(agent):
    agent.start_episode(-1)
    faults(agent.request_stochastic_action, volts_for(1.0, 0.0),
           code=protocol.WRONG_STATE, match="start the episode with the tare")
    agent.start_episode(volts_for(1.0, 0.0))
    faults(agent.request_stochastic_action, "0.1_1.0", code=protocol.WRONG_STATE,
           match="-1")


def test_wrong_call_order_and_bad_arguments(tmp_path):
    a = make_agent(tmp_path)
    faults(a.request_stochastic_action, "0.1_1.0", code=protocol.WRONG_STATE,
           match="start_episode")
    faults(a.train, 10, code=protocol.WRONG_STATE)
    faults(a.save_eval, 1, 0, code=protocol.WRONG_STATE)
    for bad in (True, 1.5, "10", -1, [10], 10**12):
        faults(a.train, bad, code=protocol.BAD_ARGUMENT)
    for bad in (-2, True, "1", 1.0):
        faults(a.init, bad, code=protocol.BAD_ARGUMENT)
    for bad in (0, "-1", True, [], [0.0] * 5):
        faults(a.start_episode, bad, code=protocol.BAD_ARGUMENT)
    faults(a.save_eval, -1, 0, code=protocol.BAD_ARGUMENT)
    msg = faults(a.init, 7, code=protocol.BAD_ARGUMENT, match="episode 7")
    assert str(tmp_path / "checkpoints") in msg and "none" in msg
    a.save()
    msg = faults(a.restore, 3, code=protocol.BAD_ARGUMENT, match="holds episodes 0")
    a.start_episode(-1)
    a.request_stochastic_action("0.1_1.0")
    a.train(0)
    faults(a.train, 0, code=protocol.WRONG_STATE, match="already")
    faults(a.request_stochastic_action, "0.1_1.0", code=protocol.WRONG_STATE,
           match="episode 1 was handed to train")
    assert a.save_eval(1, 2) is True  # the record of the trained episode stands
    ev = np.load(tmp_path / "eval" / "episode_0001_2.npz")
    assert ev["action"].shape == (1, 2)
    methods = a.methods()
    faults(methods["train"], code=protocol.BAD_ARGUMENT, match="one argument")
    faults(methods["save_eval"], 1, code=protocol.BAD_ARGUMENT, match="two")
    assert methods["save"]() is True and methods["save"](1000, "x") is True


def test_fresh_init_and_restore_in_process(tmp_path):
    a = make_agent(tmp_path, filter="none")
    assert a.init(-1) is False
    a.start_episode(-1)
    for i in range(9):
        a.request_stochastic_action(f"0.{i}_1.0")
    a.train(20)
    a.save(0)
    a.start_episode(-1)
    want = a.request_deterministic_action("0.3_0.9")
    a.close()
    # The folder served again (the one way: resume) restores what it saved.
    b = AgentServer(ServeConfig(run_dir=str(tmp_path), filter="none", **TINY),
                    resume=True)
    assert b.init(1) is True
    assert b.episode == 1 and b.buffer_size == 8 and int(b.agent.params.step) == 20
    b.start_episode(-1)
    assert b.request_deterministic_action("0.3_0.9") == want
    assert b.init(-1) is False and b.episode == 0 and b.buffer_size == 0
    # A checkpoint copied into another agent's folder does not fit it: a fault.
    other = tmp_path / "other"
    c = AgentServer(ServeConfig(run_dir=str(other), **{**TINY, "hidden": (8,)}),
                    warm_up=False)
    shutil.copytree(tmp_path / "checkpoints", other / "checkpoints")
    faults(c.restore, 1, code=protocol.BAD_ARGUMENT, match="does not fit")


def test_requests_are_fast_after_warm_up(agent):
    agent.start_episode(-1)
    times = []
    for i in range(60):
        t0 = time.perf_counter()
        agent.request_stochastic_action(f"0.{i % 10}_1.1")
        times.append(time.perf_counter() - t0)
    assert np.median(times) < 5e-3  # ~0.1 ms measured; a retrace would be ~50 ms


def test_deterministic_request_outside_an_episode(tmp_path):
    """As the published server: request_deterministic_action at any time, answered
    in the payload's form, nothing recorded; a stochastic one outside an episode
    stays a fault (issue 18)."""
    a = AgentServer(ServeConfig(run_dir=str(tmp_path), **TINY), calibration=CAL,
                    facts=FACTS)
    text = a.request_deterministic_action("0.3_0.9")
    assert isinstance(text, str) and len(text.split("_")) == 2
    volts = a.request_deterministic_action(volts_for(0.9, 0.3))
    assert isinstance(volts, list) and all(type(x) is float for x in volts)
    assert a.status()["phase"] == "idle" and a.agent.record is None
    faults(a.request_stochastic_action, "0.3_0.9", code=protocol.WRONG_STATE,
           match="state 'idle'")
    # The same answer as an episode's first step (a fresh filter there too).
    a.start_episode(-1)
    assert a.request_deterministic_action("0.3_0.9") == text
    assert a.status()["steps"] == 1
    # Malformed payloads are still refused outside an episode.
    a.init(-1)
    faults(a.request_deterministic_action, "nan_1", code=protocol.BAD_ARGUMENT)


def test_in_process_calls_are_the_local_client(tmp_path):
    a = make_agent(tmp_path)
    a.start_episode(-1)
    assert a.status()["owner"] == rpc.caller() == "local"


# -- the run folder -------------------------------------------------------------------


def test_serve_follows_agents_runfolder():
    """The server's run folder is agents.runfolder's (no copy of its own), reached
    without importing experiments/."""
    assert serve.build_parser().formatter_class is runfolder.HelpFormatter
    code = ("import sys, agents.serve; print(sorted(m for m in sys.modules "
            "if m.split('.')[0] == 'experiments'))")
    out = subprocess.run([sys.executable, "-c", code], cwd=ROOT, capture_output=True,
                         text=True, check=True).stdout
    assert out.strip() == "[]"


def test_resume_takes_free_options_and_refuses_a_live_server(tmp_path):
    d = tmp_path / "run"
    parser = serve.build_parser()
    args, _ = serve.resolve_args(parser, ["--run-dir", str(d), *TINY_ARGS])
    AgentServer(serve.config_from_args(args), warm_up=False,
                record={"options": vars(args)}).close()
    # Where to listen, the token and the logging may change; nothing else.
    args, resume = serve.resolve_args(parser, [
        "--resume", str(d), "--host", "0.0.0.0", "--port", "0", "--token", "t",
        "--verbose"])
    assert resume and args.host == "0.0.0.0" and args.token == "t" and args.verbose
    assert args.run_dir == str(d) and args.hidden == [16, 16] and args.batch == 8
    with pytest.raises(runfolder.RunError, match="--seed is 0 in the run folder but 1"):
        serve.resolve_args(parser, ["--resume", str(d), "--seed", "1"])
    # Any live process of this machine holding it refuses it, not only a python one.
    m = json.loads((d / "config.json").read_text())
    sleeper = subprocess.Popen(["sleep", "60"])
    try:
        m["state"]["status"], m["pid"] = "running", sleeper.pid
        m["host"] = socket.gethostname()
        (d / "config.json").write_text(json.dumps(m))
        with pytest.raises(runfolder.RunError,
                           match=rf"still serving it \(process {sleeper.pid} "):
            serve.resolve_args(parser, ["--resume", str(d)])
    finally:
        sleeper.kill()
        sleeper.wait()


def _dead_pid() -> int:
    proc = subprocess.Popen(["true"])
    proc.wait()
    return proc.pid


def test_resume_removes_the_temp_files_of_a_crashed_save(tmp_path):
    """Issue 18: a crash during save left ``.checkpoint.msgpack.tmp-PID`` for ever;
    serving the folder again removes it, and the checkpoint beside it restores."""
    d = tmp_path / "run"
    a = AgentServer(ServeConfig(run_dir=str(d), **TINY), warm_up=False)
    a.save()
    a.close()
    folder = d / "checkpoints" / "episode_0000"
    stale = [folder / f".checkpoint.msgpack.tmp-{_dead_pid()}",
             d / f".config.json.tmp-{_dead_pid()}"]
    for path in stale:
        path.write_bytes(b"half a file")
    b = AgentServer(ServeConfig(run_dir=str(d), **TINY), warm_up=False, resume=True)
    assert not any(path.exists() for path in stale)
    assert b.init(0) is True
    b.close()


def test_scrubbed_argv_holds_no_token():
    argv = ["--token", "s3cret", "--port", "0", "--token=s3cret", "--token-file",
            "/run/tok.txt", "--run-dir", "runs/s3cret"]
    out = serve._scrubbed(argv, "s3cret")
    assert out == ["--port", "0", "--token-file", "/run/tok.txt", "--run-dir",
                   "runs/***"]
    assert serve._scrubbed(["--port", "0"]) == ["--port", "0"]


def test_main_never_stores_the_token(tmp_path, monkeypatch, capsys):
    """``python -m agents.serve --token T`` in process (serve_forever stops at
    once): the token is in no file of the run folder and not in the output."""
    token = "tok-8f3a-secret"
    d = tmp_path / "run"
    monkeypatch.setattr(rpc.Server, "serve_forever",
                        lambda self: (_ for _ in ()).throw(KeyboardInterrupt))
    monkeypatch.setattr(serve.signal, "signal", lambda *args: None)
    handlers = list(serve.log.handlers)
    try:
        serve.main(["--port", "0", "--run-dir", str(d), "--token", token,
                    *TINY_ARGS])
    finally:
        serve.log.handlers[:] = handlers
    out = capsys.readouterr()
    manifest = json.loads((d / "config.json").read_text())
    assert manifest["state"]["status"] == "finished"
    assert "--token" not in manifest["argv"] and "token" not in manifest["options"]
    for path in d.rglob("*"):
        if path.is_file():
            assert token.encode() not in path.read_bytes(), path
    assert token not in out.out + out.err


# -- a real server in a subprocess -----------------------------------------------------


class Served(servers.Served):
    """A ``python -m agents.serve`` subprocess; :meth:`ready` waits for its URL."""

    def __init__(self, args, log_path, env=None):
        super().__init__(
            "agents.serve", args, "agent server listening on http://",
            env=env, log_path=log_path,
        )

    def client(self, token=None, *, own_id=False):
        """A proxy; all of a shared server's tests are one lab (one client id), so
        that one test's unfinished episode is not another client's to the next,
        unless ``own_id`` (a second lab)."""
        lab = None if own_id else "the-tests-lab"
        return rpc.connect(self.url, token=token, timeout=60, client_id=lab)


def env_without_token():
    return servers.clean_env()


@pytest.fixture(scope="module")
def base(tmp_path_factory):
    """The calibration and the servers' logs; the run folders are made by them."""
    folder = tmp_path_factory.mktemp("served")
    np.savetxt(folder / "cal.txt", CAL, header="example calibration, lbf per volt")
    return folder


@pytest.fixture(scope="module")
def run_dir(base):
    return base / "first"


@pytest.fixture(scope="module", autouse=True)
def launched(base, run_dir):
    """Both servers start with the module, so they compile while the in-process
    tests run: ``first`` (case I, with the calibration) and ``second`` (its token in
    a ``--token-file``, restoring the first's checkpoint later)."""
    (base / "token.txt").write_text("s3cret\n")
    servers = {
        "first": Served(["--port", "0", "--run-dir", str(run_dir), "--case", "I",
                         "--calibration", str(base / "cal.txt"), *TINY_ARGS],
                        base / "first.log", env_without_token()),
        "second": Served(["--port", "0", "--run-dir", str(base / "second"),
                          "--case", "I", "--token-file", str(base / "token.txt"),
                          *TINY_ARGS],
                         base / "second.log", env_without_token()),
    }
    yield servers
    for server in servers.values():
        server.close()


@pytest.fixture
def first(launched):
    return launched["first"].ready()


def test_served_episodes_string_and_voltage_modes(first, run_dir):
    manifest = json.loads((run_dir / "config.json").read_text())
    assert manifest["command"] == "agents.serve"
    assert manifest["state"]["status"] == "running"
    assert manifest["settings"]["filter"] == "kalman"
    assert manifest["packages"]["jax"] and manifest["options"]["case"] == "I"
    c = first.client()
    assert c.init(-1) is False
    # A string (simulation) episode, as the published Lily-Pad client runs it.
    assert c.start_episode(-1) is True
    for i in range(12):
        a = c.request_stochastic_action(f"{0.01 * i}_1.{i}E0")
        assert isinstance(a, str)
        a1, a2 = (float(x) for x in a.split("_"))
        assert -1 <= a1 <= 1 and -1 <= a2 <= 1
    t0 = time.perf_counter()
    assert c.train(3000) is True
    t_train = time.perf_counter() - t0
    # The updates run after train returned: their metrics row is not written yet.
    assert not (run_dir / "metrics.csv").exists()
    # A voltage (tank) episode: the next start_episode waits for the training.
    t0 = time.perf_counter()
    assert c.start_episode(volts_for(1.171, 0.0, n=100)) is True
    t_start = time.perf_counter() - t0
    assert (run_dir / "metrics.csv").is_file()
    assert t_train < 0.5 and t_start > t_train, (t_train, t_start)
    for i in range(12):
        a = c.request_stochastic_action(volts_for(1.0 - 0.01 * i, 0.1, n=100))
        assert isinstance(a, list) and len(a) == 2
        assert all(isinstance(x, float) and -1 <= x <= 1 for x in a)
    assert c.train(100) is True
    assert c.save(1000) is True  # the Lily-Pad client passes its step count
    assert (run_dir / "checkpoints" / "episode_0002" / "checkpoint.msgpack").is_file()
    rows = (run_dir / "metrics.csv").read_text().splitlines()
    assert [r.split(",")[:4] for r in rows[1:]] == [["1", "3000", "3000", "11"],
                                                    ["2", "100", "100", "11"]]
    assert json.loads((run_dir / "config.json").read_text())["state"]["done"] == 2
    assert c.start_episode(-1) is True
    first.reference = c.request_deterministic_action("0.05_1.05")


def test_served_faults(first):
    c = first.client()
    c.init(-1)
    with pytest.raises(xmlrpc.client.Fault) as info:
        c.request_stochastic_action("0.1_1.0")
    assert info.value.faultCode == protocol.WRONG_STATE
    c.start_episode(-1)
    for bad in ("0.1", "nan_1", "1_2_3", [0.0] * 7, [0.0, "x"] * 3):
        with pytest.raises(xmlrpc.client.Fault) as info:
            c.request_stochastic_action(bad)
        assert info.value.faultCode == protocol.BAD_ARGUMENT
        assert "Traceback" not in info.value.faultString
    with pytest.raises(xmlrpc.client.Fault) as info:
        c.no_such_method(1)
    assert info.value.faultCode == protocol.BAD_ARGUMENT
    assert "no_such_method" in info.value.faultString
    assert "request_stochastic_action" in info.value.faultString  # the known ones
    with pytest.raises(xmlrpc.client.Fault) as info:
        c.train()
    assert info.value.faultCode == protocol.BAD_ARGUMENT


BOMB = b"""<?xml version="1.0"?>
<!DOCTYPE lolz [<!ENTITY lol "lollollollollollollollollollol">
<!ENTITY lol2 "&lol;&lol;&lol;&lol;&lol;&lol;&lol;&lol;&lol;&lol;">
<!ENTITY lol3 "&lol2;&lol2;&lol2;&lol2;&lol2;&lol2;&lol2;&lol2;&lol2;&lol2;">
<!ENTITY lol4 "&lol3;&lol3;&lol3;&lol3;&lol3;&lol3;&lol3;&lol3;&lol3;&lol3;">
<!ENTITY lol5 "&lol4;&lol4;&lol4;&lol4;&lol4;&lol4;&lol4;&lol4;&lol4;&lol4;">
<!ENTITY lol6 "&lol5;&lol5;&lol5;&lol5;&lol5;&lol5;&lol5;&lol5;&lol5;&lol5;">
<!ENTITY lol7 "&lol6;&lol6;&lol6;&lol6;&lol6;&lol6;&lol6;&lol6;&lol6;&lol6;">
<!ENTITY lol8 "&lol7;&lol7;&lol7;&lol7;&lol7;&lol7;&lol7;&lol7;&lol7;&lol7;">
<!ENTITY lol9 "&lol8;&lol8;&lol8;&lol8;&lol8;&lol8;&lol8;&lol8;&lol8;&lol8;">]>
<methodCall><methodName>request_stochastic_action</methodName>
<params><param><value><string>&lol9;</string></value></param></params></methodCall>
"""


def test_entity_bomb_is_refused(first):
    conn = http.client.HTTPConnection("127.0.0.1", first.port, timeout=30)
    conn.request("POST", "/", body=BOMB, headers={"Content-Type": "text/xml"})
    reply = conn.getresponse().read()
    conn.close()
    assert b"<fault>" in reply
    c = first.client()
    assert c.start_episode(-1) is True  # still answering


def test_second_server_restores_with_token(first, launched, base, run_dir):
    reference = getattr(first, "reference", None)
    if reference is None:
        pytest.skip("needs test_served_episodes_string_and_voltage_modes")
    second = launched["second"].ready()
    manifest = (base / "second" / "config.json").read_text()
    assert "s3cret" not in manifest  # the token is never stored; its file's path is
    assert json.loads(manifest)["options"]["token_file"] == str(base / "token.txt")
    # The second server's run folder gets the first one's checkpoint.
    shutil.copytree(run_dir / "checkpoints", base / "second" / "checkpoints")
    with pytest.raises(xmlrpc.client.ProtocolError) as info:
        second.client().init(2)
    assert info.value.errcode == 401
    with pytest.raises(xmlrpc.client.ProtocolError):
        second.client(token="wrong").init(2)
    c = second.client(token="s3cret")
    assert c.init(2) is True
    assert c.start_episode(-1) is True
    assert c.request_deterministic_action("0.05_1.05") == reference


def test_served_one_client_per_episode(first):
    """Issue 18: two clients' requests were interleaved into one record and one
    filter. An episode belongs to the client that started it: another one's
    request, train or save_eval is a WRONG_STATE fault naming the owner and the
    episode. A client that sends no X-Jaxflow-Client header (the published ones) is
    its host, and a lone such client is served as before."""
    a, b = first.client(own_id=True), first.client(own_id=True)
    plain = xmlrpc.client.ServerProxy(first.url)  # no header: "host 127.0.0.1"
    assert first.client().init(-1) is False  # the shared lab's last episode ends
    assert a.init(-1) is False
    # Outside an episode, the policy answers anyone (nothing recorded).
    assert isinstance(b.request_deterministic_action("0.1_1.0"), str)
    assert a.start_episode(-1) is True
    a.request_stochastic_action("0.1_1.0")
    owner, other = f"client {rpc.client_id(a)}", f"client {rpc.client_id(b)}"
    for method, args in (("request_stochastic_action", ("0.1_1.0",)),
                         ("request_deterministic_action", ("0.1_1.0",)),
                         ("train", (0,)), ("save_eval", (9, 0))):
        with pytest.raises(xmlrpc.client.Fault) as info:
            getattr(b, method)(*args)
        message = info.value.faultString
        assert info.value.faultCode == protocol.WRONG_STATE, message
        assert f"episode 1 belongs to another client ({owner})" in message
        assert f"not to {other}" in message and method in message
    a.request_stochastic_action("0.1_1.0")  # the owner goes on
    # Nor may another client end the owner's unfinished episode by starting one.
    with pytest.raises(xmlrpc.client.Fault) as info:
        plain.start_episode(-1)
    assert info.value.faultCode == protocol.WRONG_STATE
    assert f"episode 1 of another client ({owner}) is in progress" in (
        info.value.faultString)
    # Once the owner's episode is handed to train, another client may start; the
    # former owner is then refused, naming it.
    assert a.train(0) is True
    assert plain.start_episode(-1) is True
    for i in range(3):
        assert isinstance(plain.request_stochastic_action(f"0.{i}_1.0"), str)
    with pytest.raises(xmlrpc.client.Fault) as info:
        a.request_stochastic_action("0.1_1.0")
    assert "belongs to another client (host 127.0.0.1)" in info.value.faultString
    assert plain.save_eval(9, 0) is True


def test_bad_options_exit_2(tmp_path):
    bad_cal = tmp_path / "bad_cal.txt"
    np.savetxt(bad_cal, CAL[:5])
    cases = [(["--host", "0.0.0.0"], "token"),
             (["--case", "I", "--filter", "none"], "--case I"),
             (["--batch", "0"], "batch_size"),
             (["--calibration", "/no/such/file"], "no file"),
             (["--calibration", str(bad_cal)], "6x6"),
             (["--explore-std", "-1"], "explore_std"),
             (["--token-file", str(tmp_path / "none.txt")], "cannot read"),
             (["--token", "x", "--token-file", str(bad_cal)], "not both")]
    procs = [  # concurrently: each pays the interpreter and jax import
        subprocess.Popen(
            [sys.executable, "-m", "agents.serve", "--port", "0", "--run-dir",
             str(tmp_path / "run"), *args],
            cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
            env=env_without_token(),
        )
        for args, _ in cases
    ]
    for proc, (args, words) in zip(procs, cases, strict=True):
        out, err = proc.communicate(timeout=60)
        assert proc.returncode == 2, (args, err)
        assert words in err, (args, err)
        assert "listening" not in out
