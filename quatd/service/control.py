"""The local control socket (``quatd status``).

Control socket: a Unix stream socket, mode 0600 (only the service's user, and root, may
connect).  The protocol has no request: on connect the daemon writes one JSON document (its
counters and latency percentiles) and closes.  Nothing a client does can stall the service
loop: the reply is written without blocking and dropped if it does not fit, a few
connections are answered per wake, and an ``accept`` that fails (out of descriptors) rests
the socket for a second instead of failing the loop.
"""

from __future__ import annotations

import contextlib
import errno
import json
import logging
import os
import socket
import stat
from collections.abc import Callable
from pathlib import Path

log = logging.getLogger("quatd.service.control")


def default_socket_path(table_id: str) -> str:
    """``$RUNTIME_DIRECTORY/<id>.sock`` under systemd, else ``/run/quatd`` for root, else
    ``$XDG_RUNTIME_DIR/quatd`` or ``/tmp/quatd-<uid>``."""
    base = os.environ.get("RUNTIME_DIRECTORY", "").split(":")[0]
    if not base:
        if os.geteuid() == 0:
            base = "/run/quatd"
        elif os.environ.get("XDG_RUNTIME_DIR"):
            base = os.path.join(os.environ["XDG_RUNTIME_DIR"], "quatd")
        else:
            base = f"/tmp/quatd-{os.geteuid()}"
    return os.path.join(base, f"{table_id}.sock")


class ControlServer:
    """The control socket at ``path``, answered from the daemon's loop.

    ``claim`` binds it before the daemon opens any transport: if another daemon answers on
    it, this one refuses to start (two daemons of one table would both publish every
    sample), naming the one that runs; a socket nobody answers on is a stale one, replaced.
    """

    #: connections answered per wake at most (the loop has blocks to publish)
    ACCEPT_PER_WAKE = 8

    def __init__(self, path: str, snapshot: Callable[[], dict]) -> None:
        self.path = path
        self.snapshot = snapshot
        self.sock: socket.socket | None = None
        self.served = 0
        self.dropped = 0
        self.accept_errors = 0
        self.resting = False
        self._remove: Callable[[int], None] | None = None

    def claim(self) -> None:
        """Bind the socket (mode 0600); ``RuntimeError`` if another daemon answers on it,
        ``OSError`` if its folder is not safe for it."""
        p = Path(self.path)
        check_folder(p.parent)
        sock = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM | socket.SOCK_CLOEXEC)
        try:
            for _ in range(3):  # another daemon may be binding it at the same moment
                old = os.umask(0o177)
                try:
                    sock.bind(self.path)
                    break
                except OSError as exc:
                    if exc.errno != errno.EADDRINUSE:
                        raise
                finally:
                    os.umask(old)
                self._replace_stale(p)
            else:
                raise OSError(f"control socket {p}: could not be bound")
            os.chmod(self.path, 0o600)
            sock.listen(8)
            sock.setblocking(False)
        except BaseException:
            sock.close()
            raise
        self.sock = sock

    def _replace_stale(self, p: Path) -> None:
        """``p`` exists: refuse if a daemon answers on it, remove it if it is a stale
        socket, fail if it is something else."""
        if not stat.S_ISSOCK(p.lstat().st_mode):
            raise OSError(f"control socket path {p} exists and is not a socket")
        try:
            running = query(str(p), timeout=2.0)
        except (ConnectionRefusedError, FileNotFoundError):
            with contextlib.suppress(FileNotFoundError):
                p.unlink()  # a stale socket from a run that ended without removing it
            return
        except (OSError, ValueError) as exc:  # answers, but not as a daemon would
            raise RuntimeError(f"control socket {p} is in use ({exc}): is another quatd "
                               "running this table?") from None
        raise RuntimeError(
            f"another quatd is running with control socket {p} (pid "
            f"{running.get('pid', '?')}, table {running.get('table', '?')!r}, up "
            f"{running.get('uptime_s', 0):.0f} s): stop it first, or give this one its own "
            "[daemon] control_socket")

    def start(self, add_reader: Callable[[int, Callable[[], None]], None],
              remove_reader: Callable[[int], None]) -> None:
        """Answer connections from the loop."""
        self._add, self._remove = add_reader, remove_reader
        add_reader(self.sock.fileno(), self.handle)

    def fileno(self) -> int:
        return self.sock.fileno()

    def handle(self) -> None:
        """Answer the pending connections with one JSON document each (never blocks)."""
        for _ in range(self.ACCEPT_PER_WAKE):
            try:
                conn, _ = self.sock.accept()
            except (BlockingIOError, InterruptedError):
                return
            except OSError as exc:  # out of descriptors: rest until tick, never fail
                self.accept_errors += 1
                if self.accept_errors.bit_length() > (self.accept_errors - 1).bit_length():
                    log.warning("control socket: accept failed (%s), %d so far",
                                exc.strerror or exc, self.accept_errors)
                if self._remove is not None:
                    self._remove(self.sock.fileno())
                    self.resting = True
                return
            with conn:
                conn.setblocking(False)
                data = (json.dumps(self.snapshot()) + "\n").encode()
                try:
                    sent = conn.send(data)
                except OSError:
                    sent = -1
                if sent == len(data):
                    self.served += 1
                else:
                    self.dropped += 1

    def tick(self) -> None:
        """About once a second: a resting socket answers again."""
        if self.resting and self.sock is not None:
            self.resting = False
            self._add(self.sock.fileno(), self.handle)

    def close(self) -> None:
        if self.sock is not None:  # only the daemon that bound the socket removes it
            self.sock.close()
            self.sock = None
            with contextlib.suppress(OSError):
                os.unlink(self.path)


def check_folder(folder: Path) -> None:
    """Create the control socket's folder (0700) or check the one there: owned by this user
    or root, and not writable by others unless sticky (``/tmp``); the fallback
    ``/tmp/quatd-<uid>`` must be this user's own, 0700 (another user could have made it)."""
    folder.mkdir(mode=0o700, parents=True, exist_ok=True)
    st = folder.lstat()
    uid = os.geteuid()
    if stat.S_ISLNK(st.st_mode) or not stat.S_ISDIR(st.st_mode):
        raise OSError(f"control socket folder {folder} is not a directory")
    if st.st_uid not in (uid, 0):
        raise OSError(f"control socket folder {folder} belongs to uid {st.st_uid}, not to "
                      f"this user ({uid}) or root")
    if st.st_mode & 0o022 and not st.st_mode & stat.S_ISVTX:
        raise OSError(f"control socket folder {folder} is writable by others "
                      f"(mode {stat.S_IMODE(st.st_mode):o})")
    if folder == Path(f"/tmp/quatd-{uid}") and (st.st_uid != uid
                                                 or stat.S_IMODE(st.st_mode) != 0o700):
        raise OSError(f"control socket folder {folder} must be this user's own, mode 700 "
                      f"(it is uid {st.st_uid}, mode {stat.S_IMODE(st.st_mode):o})")


def query(path: str, timeout: float = 2.0) -> dict:
    """Read a running daemon's status document from its control socket."""
    with socket.socket(socket.AF_UNIX, socket.SOCK_STREAM) as s:
        s.settimeout(timeout)
        s.connect(path)
        chunks = []
        while chunk := s.recv(65536):
            chunks.append(chunk)
    return json.loads(b"".join(chunks))
