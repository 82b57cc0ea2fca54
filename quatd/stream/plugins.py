"""Source and Sink base classes and driver discovery.

A *source* reads one transport, decodes its frames and pushes typed readings into a
``Readings`` target (the assembler).  A *sink* encodes corrected blocks and sends them.
Drivers live in the ``drivers`` package and in third-party packages; they are found by name
through the entry-point groups ``quatd.sources`` and ``quatd.sinks``::

    [project.entry-points."quatd.sources"]
    mydaq = "mypkg.daq:DaqSource"

Every driver class has a ``Config`` pydantic model for its ``[[source]]`` / ``[[sink]]``
section and is constructed as ``Driver(options, table)``.
"""

from __future__ import annotations

import abc
from importlib.metadata import entry_points
from typing import TYPE_CHECKING, ClassVar, Protocol

import numpy as np
from pydantic import BaseModel

if TYPE_CHECKING:
    from quatd.stream.block import Block
    from quatd.stream.config import TableConfig

GROUPS = {"source": "quatd.sources", "sink": "quatd.sinks"}


class Readings(Protocol):
    """What a source pushes decoded readings into (implemented by the assembler).

    ``seq`` is the sample's sequence number (None when the frames carry none), ``t`` its
    time in seconds on the controller's clock, accelerations are body-frame in the table's
    units, angles (roll, pitch, yaw) in the table's ``angle_units``.  ``recv_ns`` is the host
    ``time.monotonic_ns()`` of arrival (0: now).
    """

    def accel(self, seq: int | None, t: float, sensor: int, x: float, y: float, z: float,
              recv_ns: int = 0) -> None: ...

    def accel_all(self, seq: int | None, t: float, values: np.ndarray,
                  recv_ns: int = 0) -> None: ...

    def sample(self, seq: int | None, t: float, values: np.ndarray, roll: float, pitch: float,
               yaw: float, recv_ns: int = 0) -> None: ...

    def attitude(self, seq: int | None, t: float, roll: float, pitch: float, yaw: float,
                 recv_ns: int = 0) -> None: ...

    def samples(self, seq: np.ndarray, t: np.ndarray, accel: np.ndarray, angles: np.ndarray,
                recv_ns: int = 0) -> None: ...

    def wanted(self) -> int:
        """Samples still missing from the block being filled (>= 1): a source whose frames
        each carry whole samples may stop reading there and let the block be published
        before it looks for more (the rest is read on the next wake, at once)."""
        ...

    def in_order(self) -> tuple[int, Block] | None:
        """``(seq, block)`` when the next sample in sequence, with nothing pending, may be
        written by the source itself into ``block`` row ``block.n`` (accelerations (K, 3)
        in the table's units, angles in radians) and then handed over with
        ``commit_in_order(seq, t, recv_ns)``; None otherwise (use the methods above).  It
        lets a source decode a frame straight into the block in one compiled call."""
        ...

    def commit_in_order(self, seq: int, t: float, recv_ns: int) -> None:
        """Sample ``seq`` named by ``in_order`` has been written into the block's next row."""
        ...


class Source(abc.ABC):
    """A transport that produces readings.  Subclasses implement ``read``."""

    Config: ClassVar[type[BaseModel]]
    #: incremented by a source each time it reopens its transport, so the pipeline
    #: re-registers its descriptor even when the number is reused
    generation: int = 0

    def __init__(self, options: BaseModel, table: TableConfig) -> None:
        self.options = options
        self.table = table
        self.counters: dict[str, int] = {}

    def open(self) -> None:
        """Acquire the transport (sockets, buses).  Called once before the first ``read``."""

    def fileno(self) -> int | None:
        """A selectable descriptor that becomes readable when ``read`` has work, or None."""
        return None

    @abc.abstractmethod
    def read(self, into: Readings, timeout: float) -> int:
        """Push what is available into ``into``, waiting at most ``timeout`` s (never spin).

        Returns the number of frames handled.  Malformed input is counted in
        ``self.counters``, never raised.
        """

    def read_batch(self, into: Readings, frames: int, gap_s: float) -> int | None:
        """Optional: block until ``frames`` frames have arrived, or none has for ``gap_s``
        s, then push them like ``read``; returns the frames handled.

        The wait must happen in the kernel (no per-frame Python wake-up: that is the
        point) and end at ``gap_s`` of silence.  The pipeline calls it, while a block
        fills, for all but the frame that completes the block.  None (the default): not
        supported, the pipeline waits in ``select``.
        """
        return None

    @property
    def finished(self) -> bool:
        """True when a finite source (a simulator run, a file) has nothing more to give."""
        return False

    def close(self) -> None:
        """Release the transport.  Idempotent."""

    def count(self, key: str, n: int = 1) -> None:
        self.counters[key] = self.counters.get(key, 0) + n


class Sink(abc.ABC):
    """A consumer of corrected blocks.  ``send`` must never block the pipeline."""

    Config: ClassVar[type[BaseModel]]

    def __init__(self, options: BaseModel, table: TableConfig) -> None:
        self.options = options
        self.table = table
        self.counters: dict[str, int] = {}

    def open(self) -> None:
        """Acquire the transport."""

    @abc.abstractmethod
    def send(self, block: Block) -> None:
        """Encode and send ``block.world[:block.n]`` and its status now, or drop and count.

        The block is reused after this returns: copy whatever must outlive the call.
        """

    def close(self) -> None:
        """Flush what can be flushed without blocking and release the transport."""

    def count(self, key: str, n: int = 1) -> None:
        self.counters[key] = self.counters.get(key, 0) + n


def available(kind: str) -> dict[str, str]:
    """Driver name → ``module:Class`` for ``kind`` ("source" or "sink")."""
    return {ep.name: ep.value for ep in entry_points(group=GROUPS[kind])}


def find_driver(kind: str, name: str) -> type:
    """The driver class registered as ``name``; ``LookupError`` naming the known ones."""
    eps = {ep.name: ep for ep in entry_points(group=GROUPS[kind])}
    if name not in eps:
        known = ", ".join(sorted(eps)) or "none installed"
        raise LookupError(f"unknown {kind} driver {name!r} (known: {known})")
    cls = eps[name].load()
    base = Source if kind == "source" else Sink
    if not (isinstance(cls, type) and issubclass(cls, base)):
        raise LookupError(f"{kind} driver {name!r} ({eps[name].value}) is not a {base.__name__}")
    return cls
