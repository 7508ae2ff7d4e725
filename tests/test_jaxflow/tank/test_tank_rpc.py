"""The tank link's RPC plumbing (``jaxflow.tank.rpc``) against issue 18's findings.

1. no credential in any record: the token travels in a header, never in a URL, a
   proxy's repr, an error text, a run folder or a command's output;
2. a request must arrive within the idle timeout, and the connections are capped;
3. a compressed body is refused, not inflated;
5. an unknown method is a BAD_ARGUMENT fault; ``--host ::1`` binds and is loopback;
and the helpers the command lines share (``token_from``, ``add_token_arguments``,
``caller``). The servers run in process with small timeouts (each test a few
seconds), but for the runs of the tank commands against ``python -m jaxflow.tank``.
"""

from __future__ import annotations

import argparse
import base64
import contextlib
import gzip
import http.client
import pathlib
import secrets
import socket
import threading
import time
import xmlrpc.client

import pytest
import servers

from agents import runfolder
from experiments import tank_drag_reduction as tdr
from experiments.tank import control
from jaxflow.tank import emulator as te
from jaxflow.tank import protocol, rpc
from jaxflow.tank.__main__ import main as tank_main
from jaxflow.tank.client import TankClient, TankLinkLost

TINY = ["--hidden", "8", "8", "--batch", "8", "--updates", "5"]
#: A lockstep tow of 2 s (8 live actions at 10 Hz), no carriage return.
TINY_TOW = ["--lockstep", "--tow-s", "2", "--still-s", "0.5", "--reset-s", "0"]


def new_token(tag: str) -> str:
    return f"{tag}-{secrets.token_hex(8)}"


def forms(token: str) -> list[bytes]:
    """What a token may look like on disk or on a terminal: as it is, and inside
    the basic-auth header's base64 (standard, URL-safe, unpadded)."""
    raw = f"jaxflow:{token}".encode()
    out = [token.encode()]
    for enc in (base64.b64encode(raw), base64.urlsafe_b64encode(raw)):
        out += [enc, enc.rstrip(b"=")]
    return out


def leaks(data, *tokens) -> list[str]:
    data = data.encode() if isinstance(data, str) else data
    return [t for t in tokens for f in forms(t) if f in data]


def folder_leaks(path: pathlib.Path, *tokens) -> dict:
    out = {}
    for p in sorted(path.rglob("*")):
        if p.is_file():
            found = leaks(p.read_bytes(), *tokens)
            if found:
                out[str(p.relative_to(path))] = found
    return out


@contextlib.contextmanager
def serving(methods=None, **options):
    """An ``rpc.Server`` on a free loopback port, serving from a thread."""
    server = rpc.Server(port=options.pop("port", 0), **options)
    for name, fn in (methods or {"ping": lambda: True}).items():
        server.register_function(fn, name)
    thread = threading.Thread(
        target=server.serve_forever, kwargs={"poll_interval": 0.02}, daemon=True
    )
    thread.start()
    try:
        yield server
    finally:
        server.shutdown()
        server.server_close()
        thread.join(5)


def raw(server, data: bytes = b"") -> socket.socket:
    family = socket.AF_INET6 if ":" in server.server_address[0] else socket.AF_INET
    sock = socket.socket(family, socket.SOCK_STREAM)
    sock.settimeout(5)
    sock.connect(server.server_address[:2])
    if data:
        sock.sendall(data)
    return sock


def read_all(sock: socket.socket, timeout: float) -> tuple[bytes, float]:
    """What the server sends until it closes (or ``timeout``), and when it closed
    (``time.monotonic()``; inf if it did not)."""
    got = b""
    sock.settimeout(timeout)
    try:
        while True:
            chunk = sock.recv(65536)
            if not chunk:
                return got, time.monotonic()
            got += chunk
    except TimeoutError:
        return got, float("inf")
    except ConnectionResetError:
        return got, time.monotonic()


def call_body(method: str, *params) -> bytes:
    return xmlrpc.client.dumps(params, method).encode()


def post(server, body: bytes, headers: dict) -> tuple[int, bytes]:
    conn = http.client.HTTPConnection(*server.server_address[:2], timeout=5)
    try:
        conn.request("POST", "/", body=body, headers=headers)
        resp = conn.getresponse()
        return resp.status, resp.read()
    finally:
        conn.close()


# -- 1. the token in no record -------------------------------------------------------


def test_a_run_refused_mid_way_keeps_both_tokens_out_of_its_folder(
    tmp_path, monkeypatch, capfd
):
    """Issue 18, finding 1: the tank restarted under another token; the run's next
    call is refused (401). Its folder records the refusal, and neither token is in
    any of its files, in the command's output or in the tank's log."""
    monkeypatch.delenv("JAXFLOW_TOKEN", raising=False)
    token_a, token_b = new_token("tankA"), new_token("tankB")
    file_a, file_b = tmp_path / "a.token", tmp_path / "b.token"
    file_a.write_text(token_a + "\n")
    file_b.write_text(token_b + "\n")
    tanks = [servers.emulator(*TINY_TOW, "--token-file", str(file_a)).ready()]
    url = tanks[0].url
    connect = control.connect

    def restarted_after_connect(*args, **kwargs):
        # tank.info passed with token A; the tank comes back under token B.
        env = connect(*args, **kwargs)
        tanks[0].close()
        tanks.append(
            servers.emulator(
                *TINY_TOW, "--port", str(tanks[0].port), "--token-file", str(file_b)
            ).ready()
        )
        return env

    monkeypatch.setattr(control, "connect", restarted_after_connect)
    run = tmp_path / "run"
    try:
        # --task power: the first tow (Cd0's still tow) comes before any compile.
        rc = tdr.main(
            ["--tank", url, "--token-file", str(file_a), "--task", "power",
             "--episodes", "2", *TINY, "--run-dir", str(run), "--no-progress"]
        )  # fmt: skip
    finally:
        for t in tanks:
            t.close()
    out, err = capfd.readouterr()
    assert rc == 1, err
    assert len(tanks) == 2  # the tank was restarted
    assert "HTTP 401" in err and "--token-file" in err and "--resume" in err, err
    m = runfolder.read_json(run / runfolder.MANIFEST, "manifest")
    assert m["state"]["status"] == "failed" and "401" in m["state"]["error"]
    assert m["options"]["token"] is None and "--token-file" in m["argv"]
    assert folder_leaks(run, token_a, token_b) == {}
    assert leaks(out + err, token_a, token_b) == []
    assert leaks(tanks[1].stderr(), token_a, token_b) == []


def test_a_wrong_token_is_refused_before_any_run_folder(tmp_path, monkeypatch, capfd):
    monkeypatch.delenv("JAXFLOW_TOKEN", raising=False)
    token_a, token_b = new_token("tankA"), new_token("clientB")
    with servers.emulator(*TINY_TOW, env=servers.clean_env(JAXFLOW_TOKEN=token_a)) as t:
        run = tmp_path / "run"
        rc = tdr.main(["--tank", t.url, "--token", token_b, "--run-dir", str(run)])
    out, err = capfd.readouterr()
    assert rc == 1
    assert f"no tank answers at {t.url} (HTTP 401" in err, err
    assert not run.exists()
    assert leaks(out + err, token_a, token_b) == []


def test_the_lab_clients_log_and_output_hold_no_token(tmp_path, monkeypatch, capfd):
    """The lab client (``--drive-agent``) against an agent server that takes another
    token after ``init`` (restarted under it): the refusal of ``start_episode``
    reaches the lab's log and stderr, neither token does."""
    monkeypatch.delenv("JAXFLOW_TOKEN", raising=False)
    token_a, token_b = new_token("agentA"), new_token("labB")
    (tmp_path / "b.token").write_text(token_b)
    log = tmp_path / "lab.jsonl"
    with serving(token=token_b) as server:

        def init(k):
            server.token = token_a  # the agent now wants token A
            return True

        server.register_function(init, "init")
        rc = tank_main(
            ["--drive-agent", server.url, "--episodes", "1", "--lockstep",
             "--token-file", str(tmp_path / "b.token"), "--log", str(log)]
        )  # fmt: skip
    out, err = capfd.readouterr()
    assert rc == 1
    assert "HTTP 401" in err and "--token-file" in err, err
    assert "401" in log.read_text() and '"fault"' in log.read_text()
    assert leaks(log.read_bytes(), token_a, token_b) == []
    assert leaks(out + err, token_a, token_b) == []


class _Recorder:
    """A one-shot HTTP server that records the raw request and answers 401."""

    def __init__(self):
        self.sock = socket.create_server(("127.0.0.1", 0))
        self.port = self.sock.getsockname()[1]
        self.request = b""
        self.thread = threading.Thread(target=self._serve, daemon=True)
        self.thread.start()

    def _serve(self):
        conn, _ = self.sock.accept()
        with conn:
            conn.settimeout(5)
            while b"\r\n\r\n" not in self.request:
                self.request += conn.recv(65536)
            conn.sendall(
                b"HTTP/1.0 401 Unauthorized\r\nContent-Length: 0\r\n"
                b"Connection: close\r\n\r\n"
            )
        self.sock.close()


def test_the_token_travels_in_a_header_and_in_no_url_repr_or_error():
    token = new_token("tok")
    rec = _Recorder()
    url = f"http://127.0.0.1:{rec.port}/"
    proxy = rpc.connect(url, token=token)
    with pytest.raises(xmlrpc.client.ProtocolError) as info:
        proxy.tank.info()
    rec.thread.join(5)
    head = rec.request.split(b"\r\n\r\n")[0].decode()
    lines = head.split("\r\n")
    assert lines[0] == "POST / HTTP/1.1"
    headers = dict(line.split(": ", 1) for line in lines[1:])
    basic = base64.b64encode(f"jaxflow:{token}".encode()).decode()
    assert headers["Authorization"] == f"Basic {basic}"
    assert headers["X-Jaxflow-Client"] == rpc.client_id(proxy)
    assert len(rpc.client_id(proxy)) == 32
    assert rpc.client_id(rpc.connect(url, token=token)) != rpc.client_id(proxy)
    assert headers.get("Accept-Encoding", "identity") == "identity"  # no gzip replies
    err = info.value
    assert err.errcode == 401
    for text in (str(err), repr(err), repr(proxy), str(proxy)):
        assert leaks(text, token) == [], text
    # A URL with credentials is refused, and the refusal does not repeat them.
    with pytest.raises(ValueError, match="carries credentials") as info:
        rpc.connect(f"http://jaxflow:{token}@127.0.0.1:1/")
    assert leaks(str(info.value), token) == []

    # A fault text that echoes the token reaches the caller scrubbed.
    def echo():
        raise rpc.fault(protocol.BAD_ARGUMENT, f"you sent {token}")

    with serving({"echo": echo}) as server:
        with pytest.raises(xmlrpc.client.Fault) as fault:
            rpc.connect(server.url, token=token).echo()
    assert "you sent ***" in fault.value.faultString


def test_tank_client_names_a_refused_token_without_it():
    token_a, token_b = new_token("tankA"), new_token("clientB")
    with serving({"tank.info": lambda: {}}, token=token_a) as server:
        client = TankClient(server.url, token=token_b, retries=3, backoff_s=0.01)
        t0 = time.monotonic()
        with pytest.raises(TankLinkLost) as info:
            client.info()
        assert time.monotonic() - t0 < 1.0  # a 401 is final: not retried
    text = str(info.value)
    assert "HTTP 401" in text and "--token-file" in text and "--resume" in text
    assert leaks(text, token_a, token_b) == []
    assert leaks(TankClient(server.url, token=token_b).url, token_b) == []


def test_scrub_removes_every_form_of_a_credential():
    token = "s3cr/t+x"
    b64 = base64.b64encode(f"jaxflow:{token}".encode()).decode()
    text = (
        f"<ProtocolError for jaxflow:{token}@127.0.0.1:8001/: 401> "
        f"http://user:{token}@host:1/ Authorization: Basic {b64} "
        f"quoted {token.replace('/', '%2F').replace('+', '%2B')} "
        "http://someone:other-password@10.0.0.1:8000/RPC2"
    )
    out = rpc.scrub(text, token)
    assert token not in out and b64 not in out and "%2F" not in out
    assert "other-password" not in out  # a URL's password, token unknown
    assert "127.0.0.1:8001/" in out and "http://host:1/" in out
    assert "http://10.0.0.1:8000/RPC2" in out
    assert rpc.scrub("nothing here: 3:4", None) == "nothing here: 3:4"


# -- 2. idle connections, a cap ------------------------------------------------------


def test_a_slow_client_is_cut_off_while_another_is_served():
    """One header byte every 0.2 s: cut off when the idle timeout (1 s) has passed
    since the connection opened, while a good call on another connection is
    answered at once."""
    idle = 1.0
    with serving(idle_timeout=idle) as server:
        sock = raw(server)
        sock.settimeout(0.2)
        t0 = time.monotonic()
        message = b"POST / HTTP/1.1\r\nHost: x\r\nX-Padding: " + b"a" * 100
        answered = []
        cut = None
        for i, byte in enumerate(message):
            if i == 2:  # mid-dribble: another client
                t_call = time.monotonic()
                answered.append(rpc.connect(server.url).ping())
                answered.append(time.monotonic() - t_call)
            try:
                sock.send(bytes([byte]))
                if not sock.recv(1):
                    cut = time.monotonic() - t0
                    break
            except TimeoutError:
                continue
            except OSError:
                cut = time.monotonic() - t0
                break
        sock.close()
    print(f"slow client cut off after {cut:.2f} s; good call {answered[1]:.3f} s")
    assert cut is not None and idle - 0.05 <= cut <= idle + 0.6, cut
    assert answered[0] is True and answered[1] < 0.5


def test_a_long_method_is_not_cut_by_the_idle_timeout():
    """The timeout bounds the arrival of the request, not the method's run (a
    ``tank.step`` waits for the next tick, ``train`` for its updates)."""

    def slow():
        time.sleep(1.2)
        return "done"

    with serving({"slow": slow}, idle_timeout=0.4) as server:
        assert rpc.connect(server.url, timeout=10).slow() == "done"


def test_unfinished_connections_are_capped_and_a_good_call_follows(capfd):
    """60 connections that never finish a request, with ``max_connections`` 8: the
    server holds 8 (8 threads), answers the other 52 with 503 at once, drops the 8
    after the idle timeout; then a good call is answered, and a TankClient call made
    while all 8 were taken got through by its retries. (The idle timeout is 2 s so
    that a loaded machine, such as two test processes on two cores, has time to
    accept the 8 before the checks.)"""
    cap, idle, n = 8, 2.0, 60
    methods = {"ping": lambda: True, "tank.info": lambda: {"protocol": "T1"}}
    with serving(methods, idle_timeout=idle, max_connections=cap) as server:
        before = threading.active_count()
        t0 = time.monotonic()
        socks = [raw(server) for _ in range(n)]
        for s in socks[:cap]:  # the first ones start a request, never finish it
            s.sendall(b"POST / HTTP/1.1\r\nHost: x\r\n")
        # the server accepts them in order: wait until it holds the 8 (bounded: a
        # server that never reaches the cap fails the check below)
        deadline = time.monotonic() + idle / 2
        while server.connections < cap and time.monotonic() < deadline:
            time.sleep(0.02)
        time.sleep(0.1)  # any ninth would be held by now
        during = threading.active_count() - before
        held = server.connections
        with pytest.raises(xmlrpc.client.ProtocolError) as busy:
            rpc.connect(server.url).ping()
        client = TankClient(server.url, retries=4, backoff_s=0.25)
        result = {}
        retried = threading.Thread(
            target=lambda: result.update(info=client.call("tank.info")), daemon=True
        )
        retried.start()
        # The refused first (they were answered at once), then the held ones.
        replies = [read_all(s, idle + 3.0) for s in socks[cap:] + socks[:cap]]
        dropped = time.monotonic() - t0
        refused = [r for r, _ in replies[: n - cap] if r.startswith(b"HTTP/1.0 503")]
        closed_at = [t - t0 for _, t in replies]
        retried.join(10)
        for s in socks:
            s.close()
        time.sleep(0.2)
        after = threading.active_count() - before
        assert rpc.connect(server.url).ping() is True
    capfd.readouterr()
    print(
        f"{n} unfinished connections: {held} held, {during} extra threads, "
        f"{len(refused)} answered 503, all closed after {dropped:.2f} s"
    )
    assert held == cap and during <= cap, (held, during)
    assert busy.value.errcode == 503
    assert len(refused) == n - cap
    # Bounds with room for a loaded machine: the refused come before the held
    # ones' timeout, the held not before it and within seconds of it.
    assert max(closed_at[: n - cap]) < idle - 0.2  # the refused: at once
    assert idle - 0.05 <= min(closed_at[n - cap :])  # the held: after the timeout
    assert max(closed_at[n - cap :]) <= idle + 2.0
    assert after <= 1 and server.connections == 0
    assert result == {"info": {"protocol": "T1"}}  # 503 retried


# -- 3. compressed bodies --------------------------------------------------------------


@pytest.mark.parametrize("encoding", ["gzip", "deflate", "x-gzip, identity"])
def test_a_compressed_body_is_refused_and_not_parsed(encoding):
    calls = []
    with serving({"count": lambda: calls.append(1) or True}) as server:
        body = call_body("count")
        packed = gzip.compress(body)
        t0 = time.monotonic()
        status, reply = post(
            server, packed, {"Content-Type": "text/xml", "Content-Encoding": encoding}
        )
        assert status == 415 and b"uncompressed" in reply
        assert time.monotonic() - t0 < 1.0 and calls == []
        assert post(server, body, {"Content-Type": "text/xml"})[0] == 200
        assert calls == [1]


# -- 5. the smaller items --------------------------------------------------------------


def test_an_unknown_method_is_a_bad_argument_fault_listing_the_known_ones():
    serving_ = te.serve(te.TankEmulator(lockstep=True))
    try:
        with pytest.raises(xmlrpc.client.Fault) as info:
            rpc.connect(serving_.url).tank.stpe(0.0, 0.0)
    finally:
        serving_.close()
    err = info.value
    assert err.faultCode == protocol.BAD_ARGUMENT, err
    assert "unknown method 'tank.stpe'" in err.faultString
    for name in ("tank.info", "tank.start_episode", "tank.step", "tank.stop"):
        assert name in err.faultString


def _has_ipv6_loopback() -> bool:
    if not socket.has_ipv6:
        return False
    try:
        with socket.socket(socket.AF_INET6, socket.SOCK_STREAM) as s:
            s.bind(("::1", 0))
        return True
    except OSError:
        return False


@pytest.mark.skipif(not _has_ipv6_loopback(), reason="no IPv6 loopback here")
def test_ipv6_loopback_binds_and_counts_as_loopback():
    assert rpc.is_loopback("::1") and rpc.is_loopback("[::1]")
    rpc.check_bind("::1", None)  # no token needed
    with pytest.raises(ValueError, match="exposes the motors"):
        rpc.check_bind("::", None)
    with serving({"who": rpc.caller}, host="::1") as server:
        assert server.address_family == socket.AF_INET6
        assert server.url == f"http://[::1]:{server.port}/"
        proxy = rpc.connect(server.url)
        assert proxy.who() == f"client {rpc.client_id(proxy)}"
    with servers.emulator("--host", "::1", "--lockstep") as tank:
        assert tank.url.startswith("http://[::1]:")
        assert rpc.connect(tank.url).tank.info()["protocol"] == "T1"


def test_caller_names_the_client_or_its_host():
    assert rpc.caller() == "local"
    with serving({"who": rpc.caller}) as server:
        a, b = rpc.connect(server.url), rpc.connect(server.url)
        assert a.who() == f"client {rpc.client_id(a)}"
        assert b.who() == f"client {rpc.client_id(b)}" != a.who()
        # A stock client sends no id: the peer's address.
        stock = xmlrpc.client.ServerProxy(server.url)
        assert stock.who() == "host 127.0.0.1"
        # A malformed id (spaces, too long) counts as none.
        status, reply = post(
            server,
            call_body("who"),
            {"Content-Type": "text/xml", "X-Jaxflow-Client": "a b " + "x" * 80},
        )
        assert status == 200 and b"host 127.0.0.1" in reply
    assert rpc.caller() == "local"


def test_token_from_takes_the_option_then_the_file_then_the_environment(tmp_path):
    env = {"JAXFLOW_TOKEN": "from-env"}
    good = tmp_path / "good"
    good.write_text("  from-file  \nsecond line\n")
    assert rpc.token_from(None, None, env) == "from-env"
    assert rpc.token_from(None, good, env) == "from-file"
    assert rpc.token_from(None, str(good), {}) == "from-file"
    assert rpc.token_from("typed", None, env) == "typed"
    assert rpc.token_from(None, None, {}) is None
    assert rpc.token_from("", None, {"JAXFLOW_TOKEN": ""}) is None
    with pytest.raises(ValueError, match="not both") as info:
        rpc.token_from("typed-secret", good, env)
    assert "typed-secret" not in str(info.value)
    empty = tmp_path / "empty"
    empty.write_text("\n\nlater")
    cases = [
        (tmp_path / "missing", "cannot read it"),
        (tmp_path, "cannot read it"),
        (empty, "first line is empty"),
    ]
    binary = tmp_path / "binary"
    binary.write_bytes(b"\xff\xfe\x00")
    cases.append((binary, "not a UTF-8 text file"))
    for path, words in cases:
        with pytest.raises(ValueError, match=words) as info:
            rpc.token_from(None, path, env)
        assert str(path) in str(info.value) and "--token-file" in str(info.value)


def test_token_arguments_parse_and_recommend_the_file():
    p = argparse.ArgumentParser()
    rpc.add_token_arguments(p)
    args = p.parse_args(["--token-file", "/x/t"])
    assert (args.token, args.token_file) == (None, "/x/t")
    assert p.parse_args(["--token", "t"]).token == "t"
    text = " ".join(p.format_help().split())
    assert "--token-file PATH" in text and "$JAXFLOW_TOKEN" in text
    assert "`ps`" in text


@pytest.mark.parametrize(
    "main", [tank_main, tdr.main], ids=["jaxflow.tank", "tank_drag_reduction"]
)
def test_help_recommends_the_token_file(main, capsys):
    with pytest.raises(SystemExit):
        main(["--help"])
    text = " ".join(capsys.readouterr().out.split())
    assert "--token-file PATH" in text and "$JAXFLOW_TOKEN" in text
    assert "`ps`" in text


def test_both_token_options_are_refused_before_the_tank(tmp_path, monkeypatch, capsys):
    def contacted(*args, **kwargs):
        raise AssertionError("the tank was contacted")

    monkeypatch.setattr(control, "connect", contacted)
    (tmp_path / "t").write_text("secret-in-file")
    with pytest.raises(SystemExit) as info:
        tdr.main(
            ["--tank", "http://127.0.0.1:1/", "--token", "typed-secret",
             "--token-file", str(tmp_path / "t"), "--run-dir", str(tmp_path / "r")]
        )  # fmt: skip
    assert info.value.code == 2
    err = capsys.readouterr().err
    assert "not both" in err and "typed-secret" not in err
    with pytest.raises(SystemExit) as info:
        tdr.main(["--tank", "http://jaxflow:in-url@127.0.0.1:1/",
                  "--run-dir", str(tmp_path / "r")])  # fmt: skip
    assert info.value.code == 2
    err = capsys.readouterr().err
    assert "carries credentials" in err and "in-url" not in err
    assert not (tmp_path / "r").exists()


# -- 401 before the body ---------------------------------------------------------------


def test_a_wrong_token_is_refused_before_the_body_is_read():
    """Headers announcing a 4 MB body, none of it sent: a wrong (or missing) token
    gets its 401 at once; the right one makes the server wait for the body (until
    the idle timeout)."""
    token = new_token("tok")
    calls = []

    def head(auth: str) -> bytes:
        return (
            "POST / HTTP/1.1\r\nHost: x\r\nContent-Type: text/xml\r\n"
            f"Content-Length: {rpc.MAX_REQUEST_BYTES}\r\n{auth}\r\n"
        ).encode()

    basic = base64.b64encode(b"jaxflow:wrong").decode()
    good = base64.b64encode(f"jaxflow:{token}".encode()).decode()
    with serving({"ping": lambda: calls.append(1)}, token=token, idle_timeout=1.0) as s:
        for auth in (f"Authorization: Basic {basic}\r\n", ""):
            t0 = time.monotonic()
            reply, closed = read_all(raw(s, head(auth)), 3.0)
            took = closed - t0
            assert reply.startswith(b"HTTP/1.0 401"), reply
            assert b'WWW-Authenticate: Basic realm="jaxflow"' in reply
            assert took < 0.5, took
        t0 = time.monotonic()
        reply, closed = read_all(raw(s, head(f"Authorization: Basic {good}\r\n")), 3)
        waited = closed - t0
        assert reply == b"" and 0.9 <= waited <= 2.0, (reply, waited)
    assert calls == []
    print(f"401 after {took * 1e3:.1f} ms; the right token waited {waited:.2f} s")
