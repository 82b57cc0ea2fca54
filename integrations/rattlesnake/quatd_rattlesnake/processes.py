"""Every process a run starts is ended: Rattlesnake's children, theirs, and quatd.

Rattlesnake 3.0.2 forks about a dozen processes (acquisition, output, streaming, each
environment and, for MIMO random, its spectral processing, data analysis, signal generation
and data collector, which are the environment's own children).  ``Reaper`` finds every
descendant of this process through ``/proc`` (Linux), ends them with SIGTERM and then
SIGKILL, and runs at exit, on SIGTERM / SIGINT and when its watchdog fires, so a run that
fails or hangs leaves nothing behind.
"""

from __future__ import annotations

import atexit
import contextlib
import os
import signal
import sys
import threading
import time
from pathlib import Path


def descendants(pid: int) -> list[int]:
    """Every living descendant of ``pid`` (children first), from ``/proc/*/stat``."""
    children: dict[int, list[int]] = {}
    for p in Path("/proc").iterdir():
        if not p.name.isdigit():
            continue
        try:
            stat = (p / "stat").read_text()
        except OSError:
            continue
        # the command name may hold spaces and parentheses: the ppid follows its last ')'
        fields = stat[stat.rfind(")") + 2:].split()
        children.setdefault(int(fields[1]), []).append(int(p.name))
    out: list[int] = []
    todo = [pid]
    while todo:
        for c in children.get(todo.pop(), []):
            out.append(c)
            todo.append(c)
    return out


def end_all(pid: int | None = None, grace_s: float = 3.0) -> list[int]:
    """SIGTERM every descendant of ``pid`` (default: this process), SIGKILL what is left
    after ``grace_s``; the pids that had to be killed."""
    me = os.getpid() if pid is None else pid
    procs = descendants(me)
    for p in procs:
        with contextlib.suppress(ProcessLookupError):
            os.kill(p, signal.SIGTERM)
    end = time.monotonic() + grace_s
    while time.monotonic() < end:
        _reap()
        if not descendants(me):
            return []
        time.sleep(0.05)
    left = descendants(me)
    for p in left:
        with contextlib.suppress(ProcessLookupError):
            os.kill(p, signal.SIGKILL)
    time.sleep(0.1)
    _reap()
    return left


def _reap() -> None:
    with contextlib.suppress(ChildProcessError):
        while os.waitpid(-1, os.WNOHANG)[0]:
            pass


class Reaper:
    """Ends this process's descendants at exit, on SIGTERM / SIGINT, and after
    ``timeout_s`` (the watchdog: it prints why to stderr and exits 3)."""

    def __init__(self, timeout_s: float | None) -> None:
        self.done = False
        atexit.register(self.cleanup)
        for sig in (signal.SIGTERM, signal.SIGINT):
            signal.signal(sig, self._on_signal)
        if timeout_s:
            t = threading.Thread(target=self._watchdog, args=(timeout_s,), daemon=True,
                                 name="quatd-rattlesnake watchdog")
            t.start()

    def cleanup(self) -> None:
        if self.done:
            return
        self.done = True
        end_all()

    def _on_signal(self, signum: int, frame: object) -> None:
        self.cleanup()
        os._exit(128 + signum)

    def _watchdog(self, timeout_s: float) -> None:
        time.sleep(timeout_s)
        if not self.done:
            print(f"quatd-rattlesnake: the run did not finish within {timeout_s:g} s; "
                  "ending every process it started", file=sys.stderr, flush=True)
            self.cleanup()
            os._exit(3)
