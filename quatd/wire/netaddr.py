"""Datagram addresses as written in configuration: UDP (IPv4 / IPv6, unicast / multicast)
or a Unix datagram socket.

Accepted forms: ``127.0.0.1:9000``, ``udp://127.0.0.1:9000``, ``[::1]:9000``,
``udp://[ff15::1]:9000``, ``unix:/run/quatd/out.sock`` (also ``unix:///run/...``).
"""

from __future__ import annotations

import ipaddress
import socket
import struct
from dataclasses import dataclass

from quatd.stream.support import SO_RCVBUFFORCE


@dataclass(frozen=True)
class Address:
    family: int  # socket.AF_INET, AF_INET6 or AF_UNIX
    host: str = ""
    port: int = 0
    path: str = ""

    @property
    def multicast(self) -> bool:
        return self.family != socket.AF_UNIX and ipaddress.ip_address(self.host).is_multicast

    @property
    def sockaddr(self) -> tuple | str:
        return self.path if self.family == socket.AF_UNIX else (self.host, self.port)

    def __str__(self) -> str:
        if self.family == socket.AF_UNIX:
            return f"unix:{self.path}"
        host = f"[{self.host}]" if self.family == socket.AF_INET6 else self.host
        return f"udp://{host}:{self.port}"


def parse_address(text: str) -> Address:
    """Parse an address; ``ValueError`` saying what is wrong."""
    s = text.strip()
    if s.startswith("unix:"):
        path = s[5:]
        while path.startswith("//"):
            path = path[1:]
        if not path:
            raise ValueError(f"{text!r}: unix address needs a path")
        check_unix_path(path)
        return Address(socket.AF_UNIX, path=path)
    s = s.removeprefix("udp://")
    host, sep, port_s = s.rpartition(":")
    if not sep or not port_s.isdigit():
        raise ValueError(f"{text!r}: expected HOST:PORT, [IPV6]:PORT or unix:PATH")
    port = int(port_s)
    if port > 65535:
        raise ValueError(f"{text!r}: port {port} out of range")
    if host.startswith("[") and host.endswith("]"):
        host = host[1:-1]
    try:
        ip = ipaddress.ip_address(host)
    except ValueError:
        raise ValueError(f"{text!r}: {host!r} is not an IP address") from None
    fam = socket.AF_INET6 if ip.version == 6 else socket.AF_INET
    return Address(fam, host=str(ip), port=port)


#: the longest path a Unix socket address holds (``sun_path``, less its NUL)
MAX_UNIX_PATH = 107


def check_unix_path(path: str) -> str:
    """``ValueError`` if ``path`` cannot be a Unix socket's address (too long, a NUL)."""
    size = len(path.encode())
    if size > MAX_UNIX_PATH or "\0" in path:
        raise ValueError(f"{path!r}: a Unix socket path holds at most {MAX_UNIX_PATH} bytes "
                         f"and no NUL ({size} bytes)")
    return path


def join_multicast(sock: socket.socket, addr: Address, interface: str | None = None) -> None:
    """Subscribe ``sock`` to ``addr``'s group (on ``interface``, default any / loopback)."""
    if addr.family == socket.AF_INET:
        iface = socket.inet_aton(interface or "0.0.0.0")
        mreq = socket.inet_aton(addr.host) + iface
        sock.setsockopt(socket.IPPROTO_IP, socket.IP_ADD_MEMBERSHIP, mreq)
    else:
        idx = socket.if_nametoindex(interface) if interface else 0
        mreq = socket.inet_pton(socket.AF_INET6, addr.host) + struct.pack("@I", idx)
        sock.setsockopt(socket.IPPROTO_IPV6, socket.IPV6_JOIN_GROUP, mreq)


def set_rcvbuf(sock: socket.socket, size: int) -> int:
    """Ask for a ``size``-byte receive buffer (SO_RCVBUFFORCE when permitted); returns what
    the kernel granted (Linux reports twice the usable size)."""
    try:
        sock.setsockopt(socket.SOL_SOCKET, SO_RCVBUFFORCE, size)
    except OSError:
        sock.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, size)
    return sock.getsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF)


def bind_datagram(addr: Address, rcvbuf: int, interface: str | None = None) -> socket.socket:
    """A non-blocking datagram socket bound to ``addr`` (joined to its group if multicast)."""
    sock = socket.socket(addr.family, socket.SOCK_DGRAM)
    try:
        set_rcvbuf(sock, rcvbuf)
        if addr.family == socket.AF_UNIX:
            sock.bind(addr.path)
        else:
            if addr.multicast:
                sock.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
                sock.bind(("" if addr.family == socket.AF_INET else "::", addr.port))
                join_multicast(sock, addr, interface)
            else:
                sock.bind(addr.sockaddr)
        sock.setblocking(False)
    except OSError:
        sock.close()
        raise
    return sock
