"""Hardened XML-RPC plumbing shared by the tank link's two protocols.

Both directions of ``docs/tank_protocol.md`` speak XML-RPC over HTTP: protocol T
(the tank, or ``jaxflow.tank``, serves; ``jaxflow.tank.env`` calls) and
protocol A (``agents.serve`` serves; the lab's client calls). What both need, written
once here:

* XML parsing through defusedxml (:func:`harden`): the stdlib parser expands entities,
  so a "billion laughs" request would eat the agent's memory; hardened, it is refused
  with a fault;
* a loopback bind by default (``127.0.0.1``, ``::1`` or ``localhost``), and a shared
  token for any other address (:func:`check_bind`). The server takes the token as
  the password of HTTP basic auth (``Authorization: Basic base64(user:TOKEN)``, any
  user name), which is what stock XML-RPC clients send for a URL
  ``http://user:TOKEN@host:port/``, the published Java/C# ones included;
* what a server does with a request (:class:`Server`), in this order: the request
  line and the headers, then the token (401, before any of the body is read), then
  the body's size (413 over :data:`MAX_REQUEST_BYTES`), its encoding (415 for any
  ``Content-Encoding`` but identity: a gzip body of 88 kB inflated to 30 MB, so
  compressed bodies are refused, not inflated under a cap) and the body itself. All
  of that must arrive within ``idle_timeout`` seconds of the connection (or of the
  end of the previous request); a client that is slower (one header byte every
  0.5 s) is cut off. The method's own run time is not limited (``tank.step`` waits
  for the next tick, ``train`` for the updates). At most ``max_connections``
  connections are served at once (one thread each); one more is answered 503 at
  once and closed. An unknown method is a BAD_ARGUMENT fault naming it and the
  known ones;
* :func:`connect`: a client proxy with a timeout, whose token travels in the
  ``Authorization`` header only: never in a URL, the proxy's repr or an error's
  text (:func:`scrub`); with an ``X-Jaxflow-Client`` id per proxy, which the server
  reports to its methods as :func:`caller`;
* for command lines, :func:`add_token_arguments` and :func:`token_from`: the token
  from ``--token``, ``--token-file PATH`` or ``JAXFLOW_TOKEN`` (``--token`` is
  visible to every user of the machine in ``ps``; the file or the variable is not).
"""

from __future__ import annotations

import base64
import collections
import contextlib
import hmac
import io
import ipaddress
import os
import re
import socket
import socketserver
import threading
import time
import urllib.parse
import uuid
import xmlrpc.client
from collections.abc import Mapping
from urllib.parse import urlsplit
from xmlrpc.server import SimpleXMLRPCRequestHandler, SimpleXMLRPCServer

from jaxflow.tank.protocol import BAD_ARGUMENT, INTERNAL

#: Largest request body accepted, bytes (a voltage list of 6 x 1000 doubles is ~0.3 MB).
MAX_REQUEST_BYTES = 4 * 1024 * 1024
#: Seconds a connection may take to deliver one whole request (line, headers, body).
IDLE_TIMEOUT_S = 5.0
#: Connections served at once; one more is answered 503.
MAX_CONNECTIONS = 32
#: Seconds a connection refused with 503 stays open after the answer (see
#: ``Server._refuse_busy``).
LINGER_S = 1.0
#: The user name :func:`connect` sends (the server accepts any).
USER = "jaxflow"
#: The environment variable that holds the shared token.
TOKEN_ENV = "JAXFLOW_TOKEN"
#: The header by which a client names itself (:func:`caller`).
CLIENT_HEADER = "X-Jaxflow-Client"

_hardened = False
_local = threading.local()
_CLIENT_ID = re.compile(r"[A-Za-z0-9._:-]{1,64}")


def harden() -> None:
    """Route every XML-RPC parse of this process through defusedxml (idempotent).

    Entity declarations, external entities and DTDs are refused, so an
    entity-expansion bomb becomes a fault instead of gigabytes of memory.
    """
    global _hardened
    if not _hardened:
        from defusedxml import xmlrpc as defused

        defused.monkey_patch()
        _hardened = True


def fault(code: int, message: str) -> xmlrpc.client.Fault:
    """An XML-RPC fault to ``raise`` from a method: the client sees ``message``."""
    return xmlrpc.client.Fault(code, message)


def caller() -> str:
    """Who is calling the method that runs now: ``"client ID"`` when the request
    carried an ``X-Jaxflow-Client: ID`` header (:func:`connect` sends one id per
    proxy), else ``"host ADDRESS"`` (the peer's address); ``"local"`` outside a
    request served by :class:`Server`. Set per request, per handler thread."""
    return getattr(_local, "caller", None) or "local"


# -- credentials -------------------------------------------------------------------

_USERINFO = re.compile(r"[^\s/@'\"<>()\[\]]+:[^\s/@'\"<>()]*@")
_BASIC = re.compile(r"(?i)\b(basic)\s+[A-Za-z0-9+/=_-]{4,}")
REDACTED = "***"


def _forms(token: str) -> list[str]:
    """How ``token`` may be written in a text: as it is, URL-quoted, and inside the
    basic-auth header's base64 (standard and URL-safe, with and without padding)."""
    out = {token, urllib.parse.quote(token, safe=""), urllib.parse.quote(token)}
    for user in (USER, ""):
        raw = f"{user}:{token}".encode()
        for enc in (base64.b64encode(raw), base64.urlsafe_b64encode(raw)):
            text = enc.decode()
            out.update((text, text.rstrip("=")))
    return sorted((f for f in out if f), key=len, reverse=True)


def scrub(text: str, token: str | None = None) -> str:
    """``text`` with every credential removed: ``token`` in any of the forms it
    travels in (as it is, URL-quoted, the base64 of ``user:token``), the
    ``user:password@`` of any URL (a token given in a URL is unknown to the caller),
    and any ``Basic <base64>`` header value; each is replaced by ``***``."""
    text = str(text)
    if token:
        for form in _forms(str(token)):
            text = text.replace(form, REDACTED)
    text = _BASIC.sub(lambda m: f"{m.group(1)} {REDACTED}", text)
    return _USERINFO.sub("", text)


def token_from(
    token: str | None,
    token_file: str | os.PathLike | None,
    environ: Mapping[str, str] = os.environ,
) -> str | None:
    """The shared token: ``token`` (``--token``), else the first line of
    ``token_file`` (``--token-file``, stripped of surrounding white space), else
    ``environ["JAXFLOW_TOKEN"]``; None if none is given (an empty one counts as not
    given). ValueError, naming the option, if both ``token`` and ``token_file`` are
    given or the file cannot be read or holds no token; the message never holds
    the token."""
    token = token or None
    if token is not None and token_file is not None:
        raise ValueError("give the token once: --token or --token-file, not both")
    if token is not None:
        return token
    if token_file is not None:
        path = os.fspath(token_file)
        try:
            with open(path, encoding="utf-8") as f:
                first = f.readline()
        except OSError as err:
            why = err.strerror or type(err).__name__
            raise ValueError(f"--token-file {path}: cannot read it ({why})") from None
        except UnicodeDecodeError:
            raise ValueError(f"--token-file {path}: not a UTF-8 text file") from None
        first = first.strip()
        if not first:
            raise ValueError(
                f"--token-file {path}: its first line is empty; write the token "
                "there (one line)"
            )
        return first
    return environ.get(TOKEN_ENV) or None


def add_token_arguments(parser, *, stored: bool = False) -> None:
    """Add ``--token TOKEN`` and ``--token-file PATH`` (dests ``token``,
    ``token_file``, default None) to ``parser`` (or an argument group); read them
    with :func:`token_from`. ``stored``: the command keeps a record of its options,
    and the help says that the token is not in it."""
    never = "; never stored" if stored else ""
    parser.add_argument(
        "--token",
        default=None,
        metavar="TOKEN",
        help="shared token (the HTTP basic-auth password); visible to every user "
        f"of the machine in `ps`: prefer --token-file or ${TOKEN_ENV}{never}",
    )
    parser.add_argument(
        "--token-file",
        default=None,
        metavar="PATH",
        help="read the shared token from the first line of PATH (recommended; "
        "keep the file private: chmod 600); with neither --token nor --token-file "
        f"the token is ${TOKEN_ENV}'s (default: none)",
    )


# -- addresses ---------------------------------------------------------------------


def _bare(host: str) -> str:
    """``host`` without the brackets of an IPv6 literal in a URL (``[::1]``)."""
    return host[1:-1] if host.startswith("[") and host.endswith("]") else host


def is_loopback(host: str) -> bool:
    """Whether ``host`` (a name or an address, IPv4 or IPv6) names this machine
    only."""
    host = _bare(host)
    if host in ("localhost", ""):
        return host == "localhost"
    try:
        return ipaddress.ip_address(host).is_loopback
    except ValueError:
        try:
            infos = socket.getaddrinfo(host, None)
        except OSError:
            return False
        return bool(infos) and all(
            ipaddress.ip_address(info[4][0].split("%")[0]).is_loopback for info in infos
        )


def check_bind(host: str, token: str | None) -> None:
    """Refuse a non-loopback bind without a shared token (docs/tank_protocol.md)."""
    if not is_loopback(host) and not token:
        raise ValueError(
            f"binding to {host!r} exposes the motors to the network: give a shared "
            f"token (--token-file PATH or the {TOKEN_ENV} environment variable), or "
            "bind to 127.0.0.1"
        )


def address_family(host: str) -> socket.AddressFamily:
    """The socket family to bind ``host`` with: IPv6 for an IPv6 literal (``::1``)
    or a name that resolves to IPv6 addresses only, else IPv4 (as before, so
    ``localhost`` stays ``127.0.0.1`` where it resolves to both)."""
    host = _bare(host)
    try:
        version = ipaddress.ip_address(host.split("%")[0]).version
    except ValueError:
        try:
            families = {info[0] for info in socket.getaddrinfo(host, None)}
        except OSError:
            return socket.AF_INET  # the bind itself says what is wrong
        if socket.AF_INET not in families and socket.AF_INET6 in families:
            return socket.AF_INET6
        return socket.AF_INET
    return socket.AF_INET6 if version == 6 else socket.AF_INET


def url_for(host: str, port: int) -> str:
    """``http://host:port/``, an IPv6 literal in brackets (``http://[::1]:8001/``)."""
    host = _bare(host)
    if ":" in host:
        host = f"[{host}]"
    return f"http://{host}:{int(port)}/"


# -- the server --------------------------------------------------------------------


class _DeadlineReader(io.RawIOBase):
    """The connection's reads, each given what is left of the handler's deadline as
    its socket timeout: a per-read timeout alone would let a client that sends one
    byte every 0.5 s hold the connection for ever."""

    def __init__(self, sock: socket.socket, handler: _Handler):
        super().__init__()
        self._sock, self._handler = sock, handler

    def readable(self) -> bool:
        return True

    def readinto(self, buffer) -> int:
        left = self._handler.deadline - time.monotonic()
        if left <= 0:
            raise TimeoutError("the request did not arrive in time")
        self._sock.settimeout(left)
        return self._sock.recv_into(buffer)


class _Handler(SimpleXMLRPCRequestHandler):
    """One connection: the checks of the module docstring, in its order."""

    rpc_paths = ("/", "/RPC2")
    deadline = 0.0

    def setup(self) -> None:
        super().setup()
        self.rfile = io.BufferedReader(_DeadlineReader(self.connection, self))

    def handle_one_request(self) -> None:
        # The clock for this request starts now: waiting for its first byte counts.
        self.deadline = time.monotonic() + self.server.idle_timeout
        super().handle_one_request()

    def _refuse(self, code: int, why: str, headers=()) -> None:
        """A plain-text error response; the connection is closed after it."""
        self.connection.settimeout(self.server.idle_timeout)
        self.log_error("code %d, message %s", code, why)
        body = (why + "\n").encode("utf-8", "replace")
        self.send_response(code)
        self.send_header("Content-Type", "text/plain; charset=utf-8")
        self.send_header("Content-Length", str(len(body)))
        self.send_header("Connection", "close")
        for key, value in headers:
            self.send_header(key, value)
        self.end_headers()
        if self.command != "HEAD":
            self.wfile.write(body)
        self.close_connection = True

    def _authorised(self) -> bool:
        token = self.server.token
        if not token:
            return True
        given = ""
        auth = self.headers.get("authorization", "")
        if auth[:6].lower() == "basic ":
            try:
                decoded = base64.b64decode(auth[6:].strip(), validate=True).decode()
                given = decoded.partition(":")[2]
            except (ValueError, UnicodeDecodeError):
                given = ""
        return hmac.compare_digest(given.encode(), token.encode())

    def parse_request(self) -> bool:
        if not super().parse_request():  # the request line and the headers
            return False
        if not self._authorised():
            self._refuse(
                401,
                "a valid token is required",
                [("WWW-Authenticate", 'Basic realm="jaxflow"')],
            )
            return False
        if self.command != "POST":
            return True  # answered 501 by the stdlib (only POST is served)
        if "transfer-encoding" in self.headers:
            self._refuse(411, "send the body with a Content-Length, not chunked")
            return False
        text = self.headers.get("content-length")
        if text is None:
            self._refuse(411, "a Content-Length is required")
            return False
        try:
            length = int(text)
        except ValueError:
            length = -1
        if length < 0 or length > MAX_REQUEST_BYTES:
            self._refuse(413, f"request body over {MAX_REQUEST_BYTES} bytes")
            return False
        encoding = self.headers.get("content-encoding", "identity").strip().lower()
        if encoding not in ("identity", ""):
            self._refuse(
                415,
                f"Content-Encoding {encoding[:40]!r} refused: send the body "
                "uncompressed",
            )
            return False
        self.body_length = length
        return True

    def decode_request_content(self, data):
        # Never reached for a compressed body (refused in parse_request); kept
        # refusing so that no path through the stdlib inflates one.
        encoding = self.headers.get("content-encoding", "identity").strip().lower()
        if encoding in ("identity", ""):
            return data
        self._refuse(415, "compressed request bodies are refused")
        return None

    def _caller(self) -> str:
        given = (self.headers.get(CLIENT_HEADER) or "").strip()
        if _CLIENT_ID.fullmatch(given):
            return f"client {given}"
        return f"host {self.client_address[0]}"

    def do_POST(self) -> None:
        if not self.is_rpc_path_valid():
            self.report_404()
            return
        chunks, left = [], self.body_length
        while left:
            chunk = self.rfile.read(min(left, 1 << 20))
            if not chunk:  # the client went away mid-body
                self.close_connection = True
                return
            chunks.append(chunk)
            left -= len(chunk)
        data = self.decode_request_content(b"".join(chunks))
        if data is None:
            return
        # The request is in: the method may take its time (tank.step waits for the
        # next tick); the response gets the idle timeout for its writes.
        self.connection.settimeout(self.server.idle_timeout)
        _local.caller = self._caller()
        try:
            response = self.server._marshaled_dispatch(
                data, getattr(self, "_dispatch", None), self.path
            )
        except Exception:  # noqa: BLE001 - as the stdlib: a bug here is a 500
            self._refuse(500, "internal error")
            return
        finally:
            _local.caller = None
        self.send_response(200)
        self.send_header("Content-Type", "text/xml")
        if self.encode_threshold is not None and len(response) > self.encode_threshold:
            if self.accept_encodings().get("gzip", 0):
                with contextlib.suppress(NotImplementedError):
                    response = xmlrpc.client.gzip_encode(response)
                    self.send_header("Content-Encoding", "gzip")
        self.send_header("Content-Length", str(len(response)))
        self.end_headers()
        self.wfile.write(response)


def _drain(sock: socket.socket) -> None:
    """Read what the client already sent (without waiting), so that closing the
    socket does not reset the connection before the client reads our answer."""
    try:
        sock.setblocking(False)
        for _ in range(16):
            if not sock.recv(65536):
                break
    except OSError:
        pass


class Server(socketserver.ThreadingMixIn, SimpleXMLRPCServer):
    """A threaded, hardened XML-RPC server; see the module docstring.

    ``host`` defaults to loopback (IPv4 or IPv6, e.g. ``::1``); any other address
    needs ``token``. Port 0 picks a free port (``server.port``). ``idle_timeout``
    (seconds) bounds the arrival of each request; ``max_connections`` the
    connections (and handler threads) alive at once.
    """

    daemon_threads = True
    allow_reuse_address = True
    request_queue_size = 64

    def __init__(
        self,
        host: str = "127.0.0.1",
        port: int = 8000,
        *,
        token: str | None = None,
        log_requests: bool = False,
        idle_timeout: float = IDLE_TIMEOUT_S,
        max_connections: int = MAX_CONNECTIONS,
    ):
        harden()
        check_bind(host, token)
        if not (isinstance(idle_timeout, int | float) and idle_timeout > 0):
            raise ValueError(f"idle_timeout must be > 0 seconds, got {idle_timeout!r}")
        if isinstance(max_connections, bool) or not (
            isinstance(max_connections, int) and max_connections >= 1
        ):
            raise ValueError(
                f"max_connections must be an integer >= 1, got {max_connections!r}"
            )
        self.token = token or None
        self.idle_timeout = float(idle_timeout)
        self.max_connections = max_connections
        self._active = 0
        self._active_lock = threading.Lock()
        self._lingering: collections.deque = collections.deque()
        self.address_family = address_family(host)
        super().__init__(
            (_bare(host), port),
            requestHandler=_Handler,
            logRequests=log_requests,
            allow_none=False,
            use_builtin_types=False,
        )

    @property
    def port(self) -> int:
        return self.server_address[1]

    @property
    def url(self) -> str:
        """``http://host:port/`` of the bound address."""
        return url_for(self.server_address[0], self.port)

    @property
    def connections(self) -> int:
        """Connections being served now."""
        return self._active

    def process_request(self, request, client_address) -> None:
        with self._active_lock:
            full = self._active >= self.max_connections
            if not full:
                self._active += 1
        if full:
            self._refuse_busy(request)
            return
        try:
            super().process_request(request, client_address)
        except BaseException:
            with self._active_lock:
                self._active -= 1
            raise

    def process_request_thread(self, request, client_address) -> None:
        try:
            super().process_request_thread(request, client_address)
        finally:
            with self._active_lock:
                self._active -= 1

    def _refuse_busy(self, request) -> None:
        # In the accepting thread: a short answer the kernel buffers at once, then
        # our end of the stream closed (FIN). The socket itself stays open for
        # LINGER_S (closed by service_actions): closing it while the client's
        # request is still arriving would reset the connection, and the client
        # would see a reset instead of the 503.
        body = b"too many connections; try again\n"
        head = (
            "HTTP/1.0 503 Service Unavailable\r\n"
            "Content-Type: text/plain; charset=utf-8\r\n"
            f"Content-Length: {len(body)}\r\n"
            "Retry-After: 1\r\nConnection: close\r\n\r\n"
        ).encode()
        try:
            request.settimeout(0.1)
            request.sendall(head + body)
            request.shutdown(socket.SHUT_WR)
        except OSError:
            self.close_request(request)
            return
        if len(self._lingering) >= 4 * self.max_connections:
            self.shutdown_request(self._lingering.popleft()[1])
        self._lingering.append((time.monotonic() + LINGER_S, request))

    def service_actions(self) -> None:
        # Called by serve_forever at every poll: close the refused connections
        # whose LINGER_S have passed.
        now = time.monotonic()
        while self._lingering and self._lingering[0][0] <= now:
            self.shutdown_request(self._lingering.popleft()[1])

    def server_close(self) -> None:
        while self._lingering:
            self.close_request(self._lingering.popleft()[1])
        super().server_close()

    def shutdown_request(self, request) -> None:
        _drain(request)
        super().shutdown_request(request)

    def _dispatch(self, method, params):
        # An unknown method is the caller's mistake; a Fault raised by a method
        # reaches the client as it is; any other exception becomes an INTERNAL
        # fault naming its type and message.
        if method not in self.funcs and self.instance is None:
            known = ", ".join(sorted(self.funcs)) or "none"
            raise fault(
                BAD_ARGUMENT,
                f"unknown method {str(method)[:80]!r}; this server has: {known}",
            )
        try:
            return super()._dispatch(method, params)
        except xmlrpc.client.Fault:
            raise
        except Exception as err:  # noqa: BLE001 - turned into a fault for the client
            raise fault(INTERNAL, f"{type(err).__name__}: {err}") from err


# -- the client --------------------------------------------------------------------


class _Transport(xmlrpc.client.Transport):
    """HTTP with a timeout per call, the token in the ``Authorization`` header only,
    a client id, no compression either way, and error texts scrubbed of the token."""

    accept_gzip_encoding = False

    def __init__(self, timeout: float, token: str | None, client_id: str | None):
        super().__init__()
        self.timeout = timeout
        self._token = token or None
        self.client_id = client_id or uuid.uuid4().hex
        headers = [(CLIENT_HEADER, self.client_id)]
        if self._token:
            raw = f"{USER}:{self._token}".encode()
            headers.append(("Authorization", "Basic " + base64.b64encode(raw).decode()))
        self._auth_headers = headers

    def __repr__(self) -> str:
        return f"<{type(self).__name__} client {self.client_id}>"

    def get_host_info(self, host):
        # Credentials never come from the URL (connect refuses them there).
        host, _, x509 = super().get_host_info(host)
        return host.rpartition("@")[2], list(self._auth_headers), x509

    def make_connection(self, host):
        conn = super().make_connection(host)
        conn.timeout = self.timeout
        return conn

    def parse_response(self, response):
        encoding = (response.getheader("Content-Encoding", "") or "").lower()
        if encoding not in ("", "identity"):
            # Not asked for: a compressed reply could inflate without bound.
            raise xmlrpc.client.ProtocolError(
                "", response.status, f"reply with Content-Encoding {encoding!r}", {}
            )
        return super().parse_response(response)

    def request(self, host, handler, request_body, verbose=False):
        try:
            return super().request(host, handler, request_body, verbose)
        except xmlrpc.client.ProtocolError as err:
            raise xmlrpc.client.ProtocolError(
                scrub(err.url or host + handler, self._token),
                err.errcode,
                scrub(err.errmsg, self._token),
                {},
            ) from None
        except xmlrpc.client.Fault as err:
            raise xmlrpc.client.Fault(
                err.faultCode, scrub(err.faultString, self._token)
            ) from None


def plain_url(url: str) -> str:
    """``url`` checked as ``http://host:port/`` without credentials (ValueError,
    the message scrubbed): a token in a URL ends up in logs, error texts and run
    folders, so it is refused there; give it as ``token`` (the command lines:
    ``--token-file`` or ``JAXFLOW_TOKEN``)."""
    if not isinstance(url, str):
        raise ValueError(f"expected an http://host:port/ URL, got {type(url).__name__}")
    try:
        parts = urlsplit(url)
        parts.port  # noqa: B018 - raises ValueError for a bad port
    except ValueError:
        raise ValueError(
            f"expected an http://host:port/ URL, got {scrub(url)!r}"
        ) from None
    if parts.scheme != "http" or not parts.hostname:
        raise ValueError(f"expected an http://host:port/ URL, got {scrub(url)!r}")
    if "@" in parts.netloc:
        raise ValueError(
            f"{scrub(url)}: the URL carries credentials (user:password@); a token "
            f"in a URL ends up in logs and run folders: give it with --token-file "
            f"or ${TOKEN_ENV} (in Python: token=...)"
        )
    return url


def connect(
    url: str,
    *,
    token: str | None = None,
    timeout: float = 10.0,
    client_id: str | None = None,
) -> xmlrpc.client.ServerProxy:
    """A proxy for the server at ``url`` (``http://host:port/``, no credentials in
    it: :func:`plain_url`) with a ``timeout`` in seconds on every call; ``token`` is
    sent as ``Authorization: Basic base64(jaxflow:token)`` and is in no URL, repr or
    error text; every request carries the proxy's ``X-Jaxflow-Client`` id:
    ``client_id`` (letters, digits, ``._:-``, at most 64; a program that restarts
    with the same id keeps owning its episode) or a fresh random one. Its responses
    are parsed through defusedxml."""
    harden()
    plain_url(url)
    if client_id is not None and not _CLIENT_ID.fullmatch(client_id):
        raise ValueError(
            "client_id must be 1 to 64 letters, digits or ._:- characters, got "
            f"{client_id!r:.80}"
        )
    return xmlrpc.client.ServerProxy(
        url,
        transport=_Transport(timeout, token, client_id),
        allow_none=False,
    )


def client_id(proxy: xmlrpc.client.ServerProxy) -> str:
    """The ``X-Jaxflow-Client`` id a :func:`connect` proxy sends (what the server's
    :func:`caller` reports as ``"client ID"``)."""
    return proxy("transport").client_id


def is_busy(err: BaseException) -> bool:
    """Whether ``err`` is a server's 503 (too many connections: worth a retry)."""
    return isinstance(err, xmlrpc.client.ProtocolError) and err.errcode == 503
