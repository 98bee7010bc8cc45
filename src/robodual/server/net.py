"""Binding the server's socket and the exposure rule, with errors a person can act on; standard
library only, so `robodual serve` checks its address before it loads a policy."""

from __future__ import annotations

import errno
import ipaddress
import socket


def is_loopback(host: str) -> bool:
    """True if `host` names only loopback addresses (127.0.0.0/8, ::1, localhost)."""
    if not host:
        return False  # "" binds every interface
    try:
        return ipaddress.ip_address(host.strip("[]")).is_loopback
    except ValueError:
        pass
    try:
        infos = socket.getaddrinfo(host, None, type=socket.SOCK_STREAM)
    except OSError:
        return False
    return bool(infos) and all(ipaddress.ip_address(i[4][0].split("%")[0]).is_loopback for i in infos)


def check_exposure(host: str, token: str | None, insecure_no_token: bool = False) -> None:
    """A server reachable from other machines must require a token, unless told otherwise."""
    if not token and not insecure_no_token and not is_loopback(host):
        raise ValueError(f"--host {host!r} is reachable from other machines: set a token (--token or "
                         f"$ROBODUAL_TOKEN), or pass --insecure-no-token to serve without one")


def bind_socket(host: str, port: int, backlog: int = 128) -> socket.socket:
    """A listening TCP socket on host:port (port 0: a free one), or a ValueError saying why not."""
    if isinstance(port, bool) or not isinstance(port, int) or not 0 <= port <= 65535:
        raise ValueError(f"port {port!r} is out of range: use 1-65535 (or 0 for a free port)")
    where = f"[{host}]:{port}" if ":" in host else f"{host}:{port}"
    try:
        infos = socket.getaddrinfo(host or None, port, type=socket.SOCK_STREAM, flags=socket.AI_PASSIVE)
    except socket.gaierror as e:
        raise ValueError(f"cannot bind {where}: unknown host ({e.strerror})") from None
    family, _, _, _, addr = infos[0]
    sock = socket.socket(family, socket.SOCK_STREAM)
    try:
        sock.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)  # not SO_REUSEPORT: a taken port fails
        sock.bind(addr)
        sock.listen(backlog)
    except OSError as e:
        sock.close()
        if e.errno == errno.EADDRINUSE:
            raise ValueError(f"cannot serve on {where}: the port is already in use") from None
        if e.errno == errno.EACCES:
            raise ValueError(f"cannot bind {where}: permission denied (ports below 1024 need privileges)") from None
        if e.errno == errno.EADDRNOTAVAIL:
            raise ValueError(f"cannot bind {where}: the address is not one of this machine's") from None
        raise ValueError(f"cannot bind {where}: {e.strerror or e}") from None
    return sock
