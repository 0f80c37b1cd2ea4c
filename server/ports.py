"""Whether ``flexrig serve`` can use its ports: one check for the HTTP port and the 3D view's.

A port is tried the way asyncio's servers bind (SO_REUSEADDR, IPV6_V6ONLY). Every failure is a
:class:`PortUnavailableError` whose message names the flag to change and what to give instead.
:func:`bind_socket` keeps the HTTP socket (handed to uvicorn, so nobody can take the port in
between); :func:`check_port_free` tries every address of the host and releases them (viser
binds its port itself).
"""

from __future__ import annotations

import errno
import socket

from server.settings import SettingsError


class PortUnavailableError(SettingsError, OSError):
    """A port that cannot be used: busy, not bindable, a host that does not resolve, or a
    server that moved off it (``got_port``). A bad setting (``flexrig serve`` exits with code
    2) and an OSError."""

    def __init__(self, message: str, host: str, port: int, got_port: int | None = None):
        super().__init__(message)
        self.host = host
        self.port = port
        self.got_port = got_port

    def __str__(self) -> str:
        return str(self.args[0])


def bind_socket(host: str, port: int, option: str, *, what: str = "HTTP port"
                ) -> socket.socket:
    """A TCP socket bound to (host, port), not listening yet; PortUnavailableError otherwise.
    ``option``: the flag that sets the port; ``what``: the port's name in the message."""
    info = _addresses(host, port)[0]
    try:
        return _bind(info)
    except OSError as err:
        raise _unavailable(err, host, port, what, option) from None


def check_port_free(host: str, port: int, *, what: str = "viser port",
                    option: str = "--viser-port") -> None:
    """Raise :class:`PortUnavailableError` unless a TCP server could listen on ``port`` on every
    address ``host`` resolves to (an address family the machine lacks is skipped, as asyncio
    does)."""
    bound = 0
    for info in dict.fromkeys(_addresses(host, port)):
        try:
            _bind(info, listen=True).close()
        except OSError as err:
            if err.errno == errno.EADDRNOTAVAIL:
                continue
            raise _unavailable(err, host, port, what, option) from None
        bound += 1
    if bound == 0:
        raise _unavailable(None, host, port, what, option)


def _addresses(host: str, port: int) -> list[tuple]:
    try:
        return socket.getaddrinfo(host, port, type=socket.SOCK_STREAM, flags=socket.AI_PASSIVE)
    except socket.gaierror as err:
        raise PortUnavailableError(f"--host {host!r}: cannot resolve it ({err.strerror}); give "
                                   f"an IP address such as 127.0.0.1 or 0.0.0.0", host, port
                                   ) from None


def _bind(info: tuple, *, listen: bool = False) -> socket.socket:
    """A socket bound to one address of :func:`socket.getaddrinfo` (closed on failure)."""
    family, kind, proto, _, address = info
    sock = socket.socket(family, kind, proto)
    try:
        sock.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)  # as uvicorn does
        if family == socket.AF_INET6 and hasattr(socket, "IPPROTO_IPV6"):
            sock.setsockopt(socket.IPPROTO_IPV6, socket.IPV6_V6ONLY, 1)
        sock.bind(address)
        if listen:
            sock.listen(1)
    except BaseException:
        sock.close()
        raise
    return sock


def _unavailable(err: OSError | None, host: str, port: int, what: str, option: str
                 ) -> PortUnavailableError:
    """The message for a failed bind (``err`` None: no address of the host could be bound)."""
    code = None if err is None else err.errno
    if code == errno.EADDRINUSE:
        message = (f"{what} {port} on {host} is in use; choose another with {option} "
                   f"(another flexrig serve?)")
    elif code in (errno.EACCES, errno.EPERM):
        message = (f"{what} {port} on {host}: no permission to bind it (ports below 1024 need "
                   f"privileges); choose a port >= 1024 with {option}")
    else:
        reason = "no local address" if err is None else (err.strerror or str(err))
        message = (f"--host {host!r}: cannot bind {host}:{port} ({reason}); give an address "
                   f"of this machine, e.g. 127.0.0.1 or 0.0.0.0")
    return PortUnavailableError(message, host, port)
