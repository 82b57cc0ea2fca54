"""A python-can bus that reopens itself, with capped exponential backoff, after errors."""

from __future__ import annotations

import logging
from typing import Any

import can
from quatd.drivers.can import kernel_filter as can_filter
from quatd.drivers.can import mcast as can_mcast

from quatd.stream.support import Backoff
from quatd.wire.netaddr import set_rcvbuf

log = logging.getLogger("quatd.can")


class BusHandle:
    """``can.Bus(**settings)``, its receive buffer raised and, for a bus only read for
    ``accept_ids``, the kernel filter attached; a failed bus is closed and reopened later."""

    def __init__(self, settings: dict[str, Any], rcvbuf: int, backoff: tuple[float, float],
                 counters: dict[str, int], name: str,
                 accept_ids: list[int] | None = None, kernel_filter: bool = True) -> None:
        self.settings = dict(settings)
        #: the only ids this bus is read for (None: the bus is only written to)
        self.accept_ids = accept_ids
        self.kernel_filter = kernel_filter
        if (kernel_filter and accept_ids and settings.get("interface") == "socketcan"
                and "can_filters" not in settings):
            self.settings["can_filters"] = [
                {"can_id": i, "can_mask": 0x1FFFFFFF if i > 0x7FF else 0x7FF}
                for i in accept_ids]
        self.rcvbuf = rcvbuf
        self.backoff = Backoff(*backoff)
        self.counters = counters
        self.name = name
        self.bus: can.BusABC | None = None
        self.generation = 0

    def open(self) -> None:
        """Open now; raise if the very first open fails (a configuration problem)."""
        self.bus = can.Bus(**self.settings)
        self._configure()

    def _configure(self) -> None:
        self._raise_rcvbuf()
        if self.accept_ids is None:  # only written to: no copy of every frame for it
            can_mcast.leave_group(self.bus)
        sock = can_filter.bus_socket(self.bus)
        if sock is not None and self.kernel_filter:
            try:
                can_filter.attach(sock, self.accept_ids)
            except OSError as exc:
                log.warning("%s: kernel frame filter refused (%s): filtering in Python",
                            self.name, exc)

    def _raise_rcvbuf(self) -> None:
        try:
            granted = raise_rcvbuf(self.bus, self.rcvbuf)
        except OSError as exc:
            log.warning("%s: could not raise the receive buffer: %s", self.name, exc)
            return
        if granted is not None:
            self.counters["rcvbuf"] = granted

    def get(self) -> can.BusABC | None:
        """The bus, reopening it when its backoff has passed; None while it is down."""
        if self.bus is None and self.backoff.ready():
            try:
                self.bus = can.Bus(**self.settings)
                self._configure()
            except Exception:
                self.close()
                self.backoff.failed()
                return None
            self.counters["reopens"] = self.counters.get("reopens", 0) + 1
            self.generation += 1
            log.info("%s: bus reopened", self.name)
            self.backoff.succeeded()
        return self.bus

    def failed(self, exc: Exception) -> None:
        """A bus error: count, log, close, and schedule a reopen."""
        self.counters["bus_errors"] = self.counters.get("bus_errors", 0) + 1
        delay = self.backoff.failed()
        log.warning("%s: bus error (%s); closing, reopen in %.1f s", self.name, exc, delay)
        self.close()

    def wait_s(self) -> float:
        return self.backoff.wait_s()

    def close(self) -> None:
        if self.bus is not None:
            try:
                self.bus.shutdown()
            except Exception as exc:
                log.debug("%s: shutdown: %s", self.name, exc)
            self.bus = None


def raise_rcvbuf(bus: can.BusABC, size: int) -> int | None:
    """Ask for a ``size``-byte receive buffer on ``bus``'s socket (socketcan, udp_multicast);
    what the kernel granted, or None for a bus without one.  ``OSError`` if refused."""
    sock = getattr(bus, "socket", None)
    mc = getattr(bus, "_multicast", None)
    sock = sock or getattr(mc, "_socket", None)
    return None if sock is None else set_rcvbuf(sock, size)
