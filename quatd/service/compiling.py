"""Saying so when a start compiles, and keeping systemd waiting while it does.

quatd's kernels are compiled by Numba on first use and cached on disk (``cache=True``: in
``NUMBA_CACHE_DIR`` when set, as the systemd units set it, else in ``__pycache__`` beside the
modules).  The first start after an install or an update finds the cache cold and compiles
for 25–40 s before it is ready, where a warm start takes a few seconds.  ``CompileWatch``
listens for Numba's ``numba:compile`` event, which fires only on a cache miss (a cache hit
loads without it), so it knows a compile is happening rather than guessing from the time:

* the first miss logs one line: what is compiled and where it is cached for the next start;
* while it compiles, a thread sends ``EXTEND_TIMEOUT_USEC`` to systemd every
  ``EXTEND_EVERY_S`` (asking for ``EXTEND_BY_S`` more each time), so a slow controller PC is
  not killed by ``TimeoutStartSec`` mid-compile and restarted in a loop; it stops at
  ``stop()`` (ready, or start-up failed), after which the unit's own timeouts apply again.

``quatd compile --config F`` runs the same compile ahead of time (an install step), so the
service's first start is a warm one.
"""

from __future__ import annotations

import logging
import threading
import time

from numba import config as numba_config
from numba.core import event

from quatd.service.notify import Notifier

log = logging.getLogger("quatd.service.compiling")

#: how often the start-up timeout is extended while compiling, and by how much each time
EXTEND_EVERY_S = 5.0
EXTEND_BY_S = 30.0


class CompileWatch(event.Listener):
    """Counts the kernels Numba compiles (cache misses) between ``start`` and ``stop``;
    ``what`` is what they are for, in the log line (the configuration file)."""

    def __init__(self, what: str, notifier: Notifier | None = None) -> None:
        self.what = what
        self.notifier = notifier
        self.compiled = 0
        self.cache_dir = ""
        self.first_at: float | None = None
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self._started = 0.0
        self._took = 0.0

    # -- the listener (called in the compiling thread) ------------------------------------

    def on_start(self, ev: event.Event) -> None:
        if self.first_at is not None:
            return
        self.first_at = time.monotonic()
        disp = ev.data.get("dispatcher") if isinstance(ev.data, dict) else None
        self.cache_dir = cache_location(disp)
        log.info("compiling quatd's kernels for %s: the first start since quatd or this "
                 "configuration changed (tens of seconds); cached in %s, so the next start "
                 "loads them in seconds (quatd compile --config FILE does this ahead of time)",
                 self.what, self.cache_dir)
        if self.notifier is not None and self.notifier.enabled:
            self.notifier.notify(status=f"compiling quatd's kernels for {self.what}",
                                 extend_timeout_usec=int(EXTEND_BY_S * 1e6))
            self._thread = threading.Thread(target=self._extend, name="quatd-compile-extend",
                                            daemon=True)
            self._thread.start()

    def on_end(self, ev: event.Event) -> None:
        self.compiled += 1

    def _extend(self) -> None:
        while not self._stop.wait(EXTEND_EVERY_S):
            self.notifier.notify(extend_timeout_usec=int(EXTEND_BY_S * 1e6))

    # -- life cycle -----------------------------------------------------------------------

    def start(self) -> CompileWatch:
        self._started = time.monotonic()
        event.register("numba:compile", self)
        return self

    def stop(self) -> float:
        """Stop listening (and extending); the seconds since ``start``.  Idempotent."""
        if not self._stop.is_set():
            self._took = time.monotonic() - self._started
            self._stop.set()
            event.unregister("numba:compile", self)
            if self._thread is not None:
                self._thread.join(timeout=1.0)
        return self._took

    def summary(self) -> str:
        """One line: what was compiled and where it is cached, or that nothing was."""
        if self.compiled:
            return (f"compiled {self.compiled} kernel signatures for {self.what} in "
                    f"{self._took:.1f} s; cached in {self.cache_dir}")
        return (f"nothing to compile for {self.what}: every kernel was in the cache "
                f"({cache_location()}), loaded in {self._took:.1f} s")

    def __enter__(self) -> CompileWatch:
        return self.start()

    def __exit__(self, *exc: object) -> None:
        self.stop()


def cache_location(dispatcher: object | None = None) -> str:
    """Where Numba caches quatd's kernels: ``NUMBA_CACHE_DIR`` when set, else the
    ``__pycache__`` folder of ``dispatcher``'s module (one beside each module)."""
    if numba_config.CACHE_DIR:
        return str(numba_config.CACHE_DIR)
    cache = getattr(dispatcher, "_cache", None)
    path = getattr(cache, "cache_path", "") if cache is not None else ""
    return f"__pycache__ beside quatd's modules ({path})" if path else \
        "__pycache__ beside quatd's modules"
