"""What every driver needs and should not write again: backoff, throttled logging, counters.

* ``Backoff``: capped exponential backoff between attempts to reach something that failed
  (a bus, a controller, a listener): never a busy loop, and back to the shortest delay
  once it works.
* ``throttled``: count a recurring problem and log it on its 1st, 2nd, 4th, 8th ...
  occurrence, so a flood of bad frames costs a few log lines, not one per frame.
* ``SeqUnwrapper``: a wrapping N-bit sample counter as a monotonically increasing number.
* ``background_child``, ``spawn_helper``: a helper process beside the block path (the
  record writer, the convention check), scheduled away from it.
"""

from __future__ import annotations

import contextlib
import json
import logging
import os
import socket
import subprocess
import sys
import time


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


def background_child() -> None:
    """A helper process's scheduling (``preexec_fn``, run in the child before exec: the
    record writer, the convention check): never the daemon's real-time class, on the CPUs
    the daemon is not pinned to (when there are any), at a lower priority: its work must
    never take the block path's CPU."""
    with contextlib.suppress(OSError, AttributeError):
        os.sched_setscheduler(0, os.SCHED_OTHER, os.sched_param(0))
    with contextlib.suppress(OSError):
        others = set(range(os.cpu_count() or 1)) - os.sched_getaffinity(0)
        if others:
            os.sched_setaffinity(0, others)
    with contextlib.suppress(OSError):
        os.nice(10)


def spawn_helper(module: str, head: dict, buffer_bytes: int | None = None,
                 ) -> tuple[subprocess.Popen, socket.socket]:
    """``python -m module FD`` on one end of a ``SOCK_SEQPACKET`` socket pair, scheduled by
    ``background_child``; ``head`` (JSON) is its first message.  Returns the process and
    our end, non-blocking.  ``buffer_bytes``: both ends' buffers (forced past the system's
    maximum where allowed), the bounded queue between the block path and the helper."""
    ours, theirs = socket.socketpair(socket.AF_UNIX, socket.SOCK_SEQPACKET)
    try:
        if buffer_bytes:
            for s, opt, force in ((ours, socket.SO_SNDBUF, "SO_SNDBUFFORCE"),
                                  (theirs, socket.SO_RCVBUF, "SO_RCVBUFFORCE")):
                s.setsockopt(socket.SOL_SOCKET, opt, buffer_bytes)
                if hasattr(socket, force):  # past rmem_max / wmem_max when allowed (root)
                    with contextlib.suppress(OSError):
                        s.setsockopt(socket.SOL_SOCKET, getattr(socket, force), buffer_bytes)
        proc = subprocess.Popen([sys.executable, "-m", module, str(theirs.fileno())],
                                pass_fds=(theirs.fileno(),), stdin=subprocess.DEVNULL,
                                preexec_fn=background_child)
        ours.sendall(json.dumps(head, default=str).encode())
    except BaseException:
        ours.close()
        raise
    finally:
        theirs.close()
    ours.setblocking(False)
    return proc, ours
