"""The optional Prometheus endpoint: ``GET /metrics`` with the daemon's counters.

Served from the daemon's own loop, non-blocking, never from a thread per client: a thread
would take the GIL from the block path whenever a scrape comes in.  It is bounded against
clients that misbehave (any local user can connect):

* at most ``MAX_CONNECTIONS`` connections are open; one more is accepted and closed at once
  (``refused``);
* a connection that has not sent a whole request within ``READ_TIMEOUT_S``, or sends more
  than ``MAX_REQUEST`` bytes of it, is closed (``timeouts``, ``bad_requests``);
* at most ``ACCEPT_PER_WAKE`` connections are accepted per wake, so a flood costs the loop
  a bounded time between blocks;
* when ``accept`` fails (EMFILE: the process is out of file descriptors, ENFILE, ENOBUFS)
  the listener rests for ``PAUSE_S`` (``accept_errors``) instead of failing the loop;
* the text is made at most every ``CACHE_S`` whatever the request rate.

Every failure is counted (the ``metrics`` entry of ``quatd status``) and logged without a
traceback, throttled.  It binds 127.0.0.1 unless ``daemon.prometheus_address`` says
otherwise, and then ``check-config`` warns that the endpoint has no authentication.
"""

from __future__ import annotations

import contextlib
import ipaddress
import logging
import socket
import time
from collections.abc import Callable

from quatd.stream.support import throttled

log = logging.getLogger("quatd.prometheus")

MAX_CONNECTIONS = 32
READ_TIMEOUT_S = 2.0
MAX_REQUEST = 8192
ACCEPT_PER_WAKE = 8
PAUSE_S = 0.5
CACHE_S = 0.1


def _label(value: str) -> str:
    """A Prometheus label value, escaped (backslash, double quote, newline)."""
    return value.replace("\\", "\\\\").replace('"', '\\"').replace("\n", "\\n")


def prometheus_text(snap: dict, table_id: str) -> str:
    """Prometheus text exposition of a status snapshot."""
    lab = f'table="{_label(table_id)}"'
    lines = []
    for key, value in snap["counters"].items():
        lines += [f"# TYPE quatd_{key}_total counter", f"quatd_{key}_total{{{lab}}} {value}"]
    for kind in ("sources", "stages", "sinks"):
        for idx, entry in enumerate(snap.get(kind, [])):
            drv = _label(str(entry.get("driver", "")))
            for key, value in entry.items():
                if isinstance(value, int | float) and not isinstance(value, bool):
                    lines.append(f'quatd_{kind[:-1]}_{key}{{{lab},index="{idx}",'
                                 f'driver="{drv}"}} {value}')
            if isinstance(entry.get("state"), str):  # a named state (the live check's)
                lines.append(f'quatd_{kind[:-1]}_state{{{lab},index="{idx}",driver="{drv}",'
                             f'state="{_label(entry["state"])}"}} 1')
    for name in ("block_time_us", "latency_us"):
        h = snap[name]
        lines.append(f"# TYPE quatd_{name} summary")
        for q, key in (("0.5", "p50"), ("0.99", "p99"), ("0.999", "p999")):
            lines.append(f'quatd_{name}{{{lab},quantile="{q}"}} {h[key]}')
        lines.append(f"quatd_{name}_count{{{lab}}} {h['count']}")
    return "\n".join(lines) + "\n"


def is_loopback(address: str) -> bool:
    return ipaddress.ip_address(address).is_loopback


class MetricsServer:
    """``GET /metrics`` on ``address:port``, handled in the daemon's loop: it registers its
    descriptors with ``add_reader`` / ``remove_reader``; ``tick`` (about once a second)
    closes idle connections and lets a resting listener accept again."""

    def __init__(self, address: str, port: int, snapshot: Callable[[], dict], table_id: str,
                 add_reader: Callable[[int, Callable[[], None]], None],
                 remove_reader: Callable[[int], None]) -> None:
        self.snapshot = snapshot
        self.table_id = table_id
        self._add, self._remove = add_reader, remove_reader
        family = socket.AF_INET6 if ipaddress.ip_address(address).version == 6 else (
            socket.AF_INET)
        sock = socket.socket(family, socket.SOCK_STREAM | socket.SOCK_CLOEXEC)
        try:
            sock.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
            sock.bind((address, port))
            sock.listen(64)
        except OSError:
            sock.close()
            raise
        sock.setblocking(False)
        self.sock = sock
        #: open connections by descriptor: (socket, request bytes so far, opened at)
        self.conns: dict[int, tuple[socket.socket, bytearray, float]] = {}
        self.counters: dict[str, int] = {}
        self._resting_until = 0.0
        self._text = b""
        self._text_at = -1e9

    @property
    def port(self) -> int:
        return self.sock.getsockname()[1]

    def start(self) -> None:
        self._add(self.sock.fileno(), self._accept)

    # -- in the loop ----------------------------------------------------------------------

    def _accept(self) -> None:
        for _ in range(ACCEPT_PER_WAKE):
            try:
                conn, _ = self.sock.accept()
            except (BlockingIOError, InterruptedError):
                return
            except OSError as exc:  # out of descriptors or buffers: rest, never fail
                throttled(log, self.counters, "accept_errors", "metrics: accept failed (%s); "
                          "not accepting for %.1f s", exc.strerror or exc, PAUSE_S)
                self._remove(self.sock.fileno())
                self._resting_until = time.monotonic() + PAUSE_S
                return
            if len(self.conns) >= MAX_CONNECTIONS:
                self.count("refused")
                conn.close()
                continue
            conn.setblocking(False)
            fd = conn.fileno()
            self.conns[fd] = (conn, bytearray(), time.monotonic())
            self._add(fd, lambda fd=fd: self._read(fd))

    def _read(self, fd: int) -> None:
        entry = self.conns.get(fd)
        if entry is None:
            return
        conn, buf, _ = entry
        try:
            data = conn.recv(4096)
        except (BlockingIOError, InterruptedError):
            return
        except OSError:
            self._close(fd)
            return
        if not data:  # the client went away
            self._close(fd)
            return
        buf += data
        end = buf.find(b"\r\n\r\n")
        if end < 0:
            if len(buf) > MAX_REQUEST:
                self.count("bad_requests")
                self._reply(fd, "431 Request Header Fields Too Large", b"")
            return
        parts = bytes(buf[:buf.find(b"\r\n")]).split()
        if len(parts) != 3 or not parts[2].startswith(b"HTTP/"):
            self.count("bad_requests")
            self._reply(fd, "400 Bad Request", b"")
        elif parts[0] != b"GET":
            self._reply(fd, "405 Method Not Allowed", b"")
        elif parts[1].split(b"?")[0] != b"/metrics":
            self._reply(fd, "404 Not Found", b"")
        else:
            self.count("requests")
            self._reply(fd, "200 OK", self._body())

    def _body(self) -> bytes:
        now = time.monotonic()
        if now - self._text_at >= CACHE_S:
            self._text = prometheus_text(self.snapshot(), self.table_id).encode()
            self._text_at = now
        return self._text

    def _reply(self, fd: int, status: str, body: bytes) -> None:
        conn = self.conns[fd][0]
        head = (f"HTTP/1.1 {status}\r\nContent-Type: text/plain; version=0.0.4\r\n"
                f"Content-Length: {len(body)}\r\nConnection: close\r\n\r\n").encode()
        data = head + body
        try:
            sent = conn.send(data)
        except OSError:
            sent = -1
        if sent != len(data):  # a client that does not read: its reply is cut, not waited for
            self.count("truncated")
        self._close(fd)

    def _close(self, fd: int) -> None:
        entry = self.conns.pop(fd, None)
        if entry is None:
            return
        with contextlib.suppress(KeyError, ValueError, OSError):
            self._remove(fd)
        entry[0].close()

    def tick(self) -> None:
        """Close connections idle past ``READ_TIMEOUT_S``; end a listener's rest."""
        now = time.monotonic()
        for fd, (_, _, opened) in list(self.conns.items()):
            if now - opened > READ_TIMEOUT_S:
                self.count("timeouts")
                self._close(fd)
        if self._resting_until and now >= self._resting_until:
            self._resting_until = 0.0
            self._add(self.sock.fileno(), self._accept)

    def count(self, key: str) -> None:
        self.counters[key] = self.counters.get(key, 0) + 1

    def close(self) -> None:
        for fd in list(self.conns):
            self._close(fd)
        with contextlib.suppress(KeyError, ValueError, OSError):
            self._remove(self.sock.fileno())
        self.sock.close()
