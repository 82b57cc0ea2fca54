"""What every driver needs and should not write again: backoff, throttled logging, counters.

* ``Backoff``: capped exponential backoff between attempts to reach something that failed
  (a bus, a controller, a listener): never a busy loop, and back to the shortest delay
  once it works.
* ``throttled``: count a recurring problem and log it on its 1st, 2nd, 4th, 8th ...
  occurrence, so a flood of bad frames costs a few log lines, not one per frame.
* ``SeqUnwrapper``: a wrapping N-bit sample counter as a monotonically increasing number.
* ``spawn_helper``, ``Relauncher``: a helper process beside the block path (the record
  writer, the convention check), scheduled away from it, started without ``fork`` and
  restarted from a thread of its own with backoff, never from the block path;
  ``helper_logging``: its log lines as the daemon's.
"""

from __future__ import annotations

import contextlib
import json
import logging
import os
import signal
import socket
import subprocess
import sys
import threading
import time
from collections.abc import Callable
from typing import Generic, TypeVar

T = TypeVar("T")


class Backoff:
    """Delays between attempts: ``min_s``, doubling after each failure up to ``max_s``."""

    def __init__(self, min_s: float, max_s: float) -> None:
        self.min_s = min_s
        self.max_s = max(max_s, min_s)
        self.delay = min_s
        self.next_try = 0.0

    def ready(self) -> bool:
        """Whether an attempt may be made now."""
        return time.monotonic() >= self.next_try

    def failed(self) -> float:
        """An attempt failed: the next is allowed after the current delay, which doubles.
        Returns that delay (s)."""
        delay = self.delay
        self.next_try = time.monotonic() + delay
        self.delay = min(delay * 2, self.max_s)
        return delay

    def succeeded(self) -> None:
        self.delay = self.min_s
        self.next_try = 0.0

    def wait_s(self) -> float:
        """Seconds until the next attempt is allowed (0: now)."""
        return max(0.0, self.next_try - time.monotonic())


def throttled(log: logging.Logger, counters: dict[str, int], key: str, msg: str,
              *args: object, level: int = logging.WARNING, n: int = 1) -> int:
    """Add ``n`` to ``counters[key]``; log ``msg % args`` with ``(N so far)`` appended when
    the count has just reached a power of two.  Returns the new count."""
    before = counters.get(key, 0)
    count = counters[key] = before + n
    if count.bit_length() > before.bit_length():  # crossed 1, 2, 4, 8 ...
        log.log(level, msg + " (%d so far)", *args, count)
    return count


class SeqUnwrapper:
    """Turns a wrapping ``bits``-wide counter into a monotonically increasing int.

    A step backwards of less than half the range is taken as reordering (a smaller
    unwrapped value); anything else as forward progress across the wrap.
    """

    def __init__(self, bits: int) -> None:
        self.mod = 1 << bits
        self.last: int | None = None
        self.base = 0

    def __call__(self, raw: int) -> int:
        raw %= self.mod
        if self.last is None:
            self.last = raw
            return raw
        delta = (raw - self.last) % self.mod
        if delta >= self.mod // 2:  # behind the newest: reordered or late
            return self.base + self.last - (self.mod - delta)
        if raw < self.last:
            self.base += self.mod
        self.last = raw
        return self.base + raw


#: the helper's end of its socket, as the helper sees it (``python -m module 3``)
HELPER_FD = 3
#: a helper's niceness: its work yields to everything else on its CPUs
HELPER_NICE = 10
#: prctl(2): set the calling thread's name
PR_SET_NAME = 15


def other_cpus() -> set[int]:
    """The CPUs the daemon's main thread is not pinned to (empty: it is not pinned)."""
    with contextlib.suppress(OSError):
        return set(range(os.cpu_count() or 1)) - os.sched_getaffinity(os.getpid())
    return set()


def background_thread(name: str = "") -> None:
    """The calling thread off the block path's CPU and class (``SCHED_OTHER``, the other
    CPUs), but *not* niced: it shares the daemon's GIL, and a thread that holds it must
    never wait behind the rest of the machine while the block path waits for it.  ``name``:
    its name in ``top -H`` and ``/proc/PID/task/TID/comm`` (15 bytes at most)."""
    if name:
        with contextlib.suppress(OSError, AttributeError):
            import ctypes

            ctypes.CDLL(None, use_errno=True).prctl(PR_SET_NAME, name.encode()[:15], 0, 0, 0)
    with contextlib.suppress(OSError, AttributeError):
        os.sched_setscheduler(0, os.SCHED_OTHER, os.sched_param(0))
    others = other_cpus()
    if others:
        with contextlib.suppress(OSError):
            os.sched_setaffinity(0, others)


#: syslog priorities of the logging levels (``<N>`` at a line's start: journald's)
_PRIORITY = {logging.DEBUG: 7, logging.INFO: 6, logging.WARNING: 4, logging.ERROR: 3,
             logging.CRITICAL: 2}


class _Journal(logging.Formatter):
    def format(self, record: logging.LogRecord) -> str:
        return f"<{_PRIORITY.get(record.levelno, 6)}>{record.name}: {super().format(record)}"


def helper_logging(level: int = logging.INFO) -> None:
    """A helper process logs as the daemon does (``quatd.service.logs``), on the stderr it
    shares with it: under journald each line starts with its syslog priority ``<N>`` and
    the logger's name, on a terminal with the time; never a bare line."""
    handler = logging.StreamHandler(sys.stderr)
    if os.environ.get("JOURNAL_STREAM") or not sys.stderr.isatty():
        handler.setFormatter(_Journal("%(message)s"))
    else:
        handler.setFormatter(logging.Formatter("%(asctime)s %(levelname)-7s %(name)s: "
                                               "%(message)s", "%H:%M:%S"))
    root = logging.getLogger()
    root.handlers[:] = [handler]
    root.setLevel(level)


class HelperProcess:
    """A helper started by ``spawn_helper``: what ``subprocess.Popen`` offers of it
    (``pid``, ``returncode``, ``poll``, ``wait``, ``kill``), for a process that
    ``os.posix_spawn`` made."""

    def __init__(self, pid: int) -> None:
        self.pid = pid
        self.returncode: int | None = None

    def poll(self) -> int | None:
        """The exit code once it has exited (reaped here), else None.  Never blocks."""
        if self.returncode is None:
            try:
                pid, status = os.waitpid(self.pid, os.WNOHANG)
            except ChildProcessError:  # reaped elsewhere: gone, its code unknown
                self.returncode = -1
                return self.returncode
            if pid:
                self.returncode = os.waitstatus_to_exitcode(status)
        return self.returncode

    def wait(self, timeout: float | None = None) -> int:
        """Wait at most ``timeout`` s (None: for ever) for it to exit; its exit code.
        ``subprocess.TimeoutExpired`` when it has not.  Never on the block path."""
        end = None if timeout is None else time.monotonic() + timeout
        while self.poll() is None:
            if end is not None and time.monotonic() >= end:
                raise subprocess.TimeoutExpired(f"helper {self.pid}", timeout)
            time.sleep(0.01)
        return self.returncode

    def kill(self) -> None:
        if self.poll() is None:
            with contextlib.suppress(ProcessLookupError):
                os.kill(self.pid, signal.SIGKILL)

    def reap(self, timeout: float) -> int:
        """Wait ``timeout`` s for it to exit, then kill it; its exit code."""
        with contextlib.suppress(subprocess.TimeoutExpired):
            return self.wait(timeout)
        self.kill()
        return self.wait()


#: Linux's ``SO_SNDBUFFORCE`` / ``SO_RCVBUFFORCE``, which Python's ``socket`` does not name
#: (a ``hasattr`` test for them was always false: the queue silently stayed at
#: ``net.core.wmem_max``, at its default of 208 KiB under half a second of a record sink's
#: rows for 4 sensors at 2048 Hz with the rigid-body channels, whatever ``queue_s`` said)
SO_SNDBUFFORCE, SO_RCVBUFFORCE = 32, 33


def queue_granted(sock: socket.socket) -> int:
    """The bytes of send buffer ``sock`` was given (Linux reports twice what was asked, the
    other half its accounting of each message's overhead): compare with the bytes asked
    of ``spawn_helper`` to learn whether the system capped the queue."""
    return sock.getsockopt(socket.SOL_SOCKET, socket.SO_SNDBUF) // 2


def spawn_helper(module: str, head: dict | bytes, buffer_bytes: int | None = None,
                 nice: int = HELPER_NICE) -> tuple[HelperProcess, socket.socket]:
    """``python -m module 3`` with descriptor 3 one end of a ``SOCK_SEQPACKET`` socket pair;
    ``head`` (a dict as JSON, or bytes as they are) is its first message.  Returns the
    process and our end, non-blocking.  ``buffer_bytes``: both ends' buffers (forced past
    the system's maximum where allowed, else capped at it: ``queue_granted``), the bounded
    queue between the block path and the helper.

    Made by ``os.posix_spawn`` (a vfork-style clone: the daemon's memory is never copied,
    the calling thread waits only until the helper has exec'd, ~0.4 ms, with the GIL
    released), never ``fork``: copying the page tables of a daemon of Numba and NumPy
    stalls every thread of it for ~10 ms.  The helper starts in ``SCHED_OTHER`` (never the
    daemon's real-time class), and is moved at once to the CPUs the daemon is not pinned
    to, at niceness ``nice`` (default ``HELPER_NICE``): its work never takes the block path's
    CPU.  SIGPIPE and
    SIGXFSZ are back to their defaults and no signal is blocked, as ``subprocess`` would
    leave them."""
    ours, theirs = socket.socketpair(socket.AF_UNIX, socket.SOCK_SEQPACKET)
    proc: HelperProcess | None = None
    try:
        if buffer_bytes:
            for s, opt, force in ((ours, socket.SO_SNDBUF, SO_SNDBUFFORCE),
                                  (theirs, socket.SO_RCVBUF, SO_RCVBUFFORCE)):
                try:  # past wmem_max / rmem_max when allowed (root, CAP_NET_ADMIN)
                    s.setsockopt(socket.SOL_SOCKET, force, buffer_bytes)
                except OSError:  # capped at the system's maximum: queue_granted says
                    s.setsockopt(socket.SOL_SOCKET, opt, buffer_bytes)
        # dup2 onto itself would leave close-on-exec set: from another number then
        src = theirs.fileno() if theirs.fileno() != HELPER_FD else os.dup(HELPER_FD)
        actions = [(os.POSIX_SPAWN_OPEN, 0, os.devnull, os.O_RDONLY, 0),
                   (os.POSIX_SPAWN_DUP2, src, HELPER_FD)]
        pid = os.posix_spawn(sys.executable, [sys.executable, "-m", module, str(HELPER_FD)],
                             os.environ, file_actions=actions, setsigmask=(),
                             setsigdef=(signal.SIGPIPE, signal.SIGXFSZ),
                             scheduler=(os.SCHED_OTHER, os.sched_param(0)))
        if src != theirs.fileno():
            os.close(src)
        proc = HelperProcess(pid)
        others = other_cpus()
        if others:
            with contextlib.suppress(OSError):
                os.sched_setaffinity(pid, others)
        with contextlib.suppress(OSError):
            os.setpriority(os.PRIO_PROCESS, pid, nice)
        ours.sendall(head if isinstance(head, bytes) else json.dumps(head, default=str).encode())
    except BaseException:
        ours.close()  # a helper already started sees its end of file and exits
        if proc is not None:
            proc.reap(5.0)
        raise
    finally:
        theirs.close()
    ours.setblocking(False)
    return proc, ours


class Relauncher(Generic[T]):
    """Starts a helper process again after it stopped, never on the block path.

    The block path only says the helper is gone (``lost``: an event set, the backoff's next
    delay returned for its log line) and, later, takes the new one (``take``: an attribute
    read).  A thread of its own (``background_thread``) reaps the old process (``reap_s``,
    then SIGKILL), waits the delay, then calls ``start`` (the owner's spawn and handshake:
    it may block, here) and leaves its result for ``take``.  A ``start`` that raises is
    retried after the next delay (``on_error`` is told why and when).  The delays are
    ``backoff``'s: doubling while the helper keeps failing, back to the shortest once the
    owner says it did its work (``succeeded``), so a helper that dies at once (a full disk)
    is not restarted in a tight loop.
    """

    def __init__(self, name: str, start: Callable[[], T], backoff: Backoff,
                 on_error: Callable[[Exception, float], None] | None = None,
                 reap_s: float = 5.0) -> None:
        self.name = name
        self.start = start
        self.backoff = backoff
        self.on_error = on_error
        self.reap_s = reap_s
        self.result: T | None = None
        #: restarts made (helpers started by the thread)
        self.restarts = 0
        self._old: HelperProcess | None = None
        self._due = 0.0
        self._wake = threading.Event()
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None

    def first(self) -> T:
        """Start the first helper in the calling thread (at start-up, before any block:
        its failure is the caller's) and the restart thread."""
        result = self.start()
        self._stop.clear()
        self._thread = threading.Thread(target=self._run, name=self.name, daemon=True)
        self._thread.start()
        return result

    # -- the block path -------------------------------------------------------------------

    def lost(self, proc: HelperProcess | None) -> float:
        """The helper is gone: start another after the backoff's delay; returns it (s)."""
        delay = self.backoff.failed()
        self._old = proc
        self._due = time.monotonic() + delay
        self._wake.set()
        return delay

    def take(self) -> T | None:
        """The helper started since ``lost``, once (None while there is none yet)."""
        result = self.result
        if result is not None:
            self.result = None
        return result

    def succeeded(self) -> None:
        """The helper did its work: the next restart comes after the shortest delay."""
        self.backoff.succeeded()

    # -- the thread -----------------------------------------------------------------------

    def _run(self) -> None:
        background_thread(self.name)
        while not self._stop.is_set():
            self._wake.wait()
            self._wake.clear()
            if self._stop.is_set():
                break
            old, self._old = self._old, None
            if old is not None:
                old.reap(self.reap_s)
            if self._stop.wait(max(0.0, self._due - time.monotonic())):
                break
            try:
                result = self.start()
            except Exception as exc:
                delay = self.backoff.failed()
                self._due = time.monotonic() + delay
                if self.on_error is not None:
                    self.on_error(exc, delay)
                self._wake.set()
                continue
            self.restarts += 1
            self.result = result

    def close(self, timeout: float = 30.0) -> T | None:
        """Stop the thread (a ``start`` under way is waited for, ``timeout`` at most); the
        helper it started and nobody took, for the caller to close; the old helper it
        had not reaped yet is reaped here."""
        self._stop.set()
        self._wake.set()
        if self._thread is not None:
            self._thread.join(timeout)
            self._thread = None
        old, self._old = self._old, None
        if old is not None:
            old.reap(self.reap_s)
        return self.take()
