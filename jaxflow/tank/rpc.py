"""Hardened XML-RPC plumbing shared by the tank link's two protocols.

Both directions of ``../shared/TANK_PROTOCOL.md`` speak XML-RPC over HTTP: protocol T
(the tank, or ``jaxflow.tank``, serves; ``jaxflow.tank.env`` calls) and
protocol A (``agents.serve`` serves; the lab's client calls). What both need, written
once here:

* XML parsing through defusedxml (:func:`harden`): the stdlib parser expands entities,
  so a "billion laughs" request would eat the agent's memory; hardened, it is refused
  with a fault;
* a loopback bind by default, and a shared token for any other address
  (:func:`check_bind`), sent by the client as HTTP basic auth
  (``http://user:TOKEN@host:port/``), which stock XML-RPC clients, the published
  Java/C# ones included, can send;
* a request-size cap, a threaded server (``tank.stop`` must get through while a
  ``tank.step`` blocks) and fault codes that say what kind of refusal it was;
* :func:`connect`: a client proxy with a timeout.
"""

from __future__ import annotations

import base64
import hmac
import ipaddress
import socket
import socketserver
import xmlrpc.client
from urllib.parse import urlsplit, urlunsplit
from xmlrpc.server import SimpleXMLRPCRequestHandler, SimpleXMLRPCServer

from jaxflow.tank.protocol import BAD_ARGUMENT, INTERNAL  # noqa: F401

#: Largest request body accepted, bytes (a voltage list of 6 x 1000 doubles is ~0.3 MB).
MAX_REQUEST_BYTES = 4 * 1024 * 1024

_hardened = False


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


def is_loopback(host: str) -> bool:
    """Whether ``host`` (a name or an address) names this machine only."""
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
            ipaddress.ip_address(info[4][0]).is_loopback for info in infos
        )


def check_bind(host: str, token: str | None) -> None:
    """Refuse a non-loopback bind without a shared token (TANK_PROTOCOL.md)."""
    if not is_loopback(host) and not token:
        raise ValueError(
            f"binding to {host!r} exposes the motors to the network: give a shared "
            "token (--token, or the JAXFLOW_TOKEN environment variable), or bind to "
            "127.0.0.1"
        )


class _Handler(SimpleXMLRPCRequestHandler):
    rpc_paths = ("/", "/RPC2")

    def parse_request(self) -> bool:
        if not super().parse_request():
            return False
        try:
            length = int(self.headers.get("content-length", 0))
        except ValueError:
            length = -1
        if length < 0 or length > MAX_REQUEST_BYTES:
            self.send_error(413, f"request body over {MAX_REQUEST_BYTES} bytes")
            return False
        token = self.server.token
        if token:
            given = ""
            auth = self.headers.get("authorization", "")
            if auth.lower().startswith("basic "):
                try:
                    decoded = base64.b64decode(auth[6:]).decode()
                    given = decoded.partition(":")[2]
                except (ValueError, UnicodeDecodeError):
                    given = ""
            if not hmac.compare_digest(given.encode(), token.encode()):
                self.send_error(401, "a valid token is required")
                return False
        return True


class Server(socketserver.ThreadingMixIn, SimpleXMLRPCServer):
    """A threaded, hardened XML-RPC server; see the module docstring.

    ``host`` defaults to loopback; any other address needs ``token``. Port 0 picks a
    free port (``server.port``).
    """

    daemon_threads = True
    allow_reuse_address = True

    def __init__(
        self,
        host: str = "127.0.0.1",
        port: int = 8000,
        *,
        token: str | None = None,
        log_requests: bool = False,
    ):
        harden()
        check_bind(host, token)
        self.token = token or None
        super().__init__(
            (host, port),
            requestHandler=_Handler,
            logRequests=log_requests,
            allow_none=False,
            use_builtin_types=False,
        )

    @property
    def port(self) -> int:
        return self.server_address[1]

    def _dispatch(self, method, params):
        # A Fault raised by a method reaches the client as it is; any other
        # exception becomes an INTERNAL fault naming its type and message.
        try:
            return super()._dispatch(method, params)
        except xmlrpc.client.Fault:
            raise
        except Exception as err:  # noqa: BLE001 - turned into a fault for the client
            raise fault(INTERNAL, f"{type(err).__name__}: {err}") from err


class _TimeoutTransport(xmlrpc.client.Transport):
    def __init__(self, timeout: float):
        super().__init__()
        self.timeout = timeout

    def make_connection(self, host):
        conn = super().make_connection(host)
        conn.timeout = self.timeout
        return conn


def with_token(url: str, token: str | None) -> str:
    """``url`` with ``token`` as its basic-auth password (user ``jaxflow``)."""
    if not token:
        return url
    parts = urlsplit(url)
    host = parts.hostname or ""
    if ":" in host:
        host = f"[{host}]"
    netloc = f"jaxflow:{token}@{host}" + (f":{parts.port}" if parts.port else "")
    return urlunsplit(parts._replace(netloc=netloc))


def connect(
    url: str, *, token: str | None = None, timeout: float = 10.0
) -> xmlrpc.client.ServerProxy:
    """A proxy for the server at ``url`` (``http://host:port/``) with a ``timeout``
    in seconds on every call; its responses are parsed through defusedxml."""
    harden()
    parts = urlsplit(url)
    if parts.scheme != "http" or not parts.hostname:
        raise ValueError(f"expected an http://host:port/ URL, got {url!r}")
    return xmlrpc.client.ServerProxy(
        with_token(url, token),
        transport=_TimeoutTransport(timeout),
        allow_none=False,
    )
