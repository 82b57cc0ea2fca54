"""The driver contract: Source, Sink and Stage base classes, and how they are found.

A *source* reads one transport, decodes its frames and pushes typed readings into a
``Readings`` target (the assembler).  A *stage* computes channels of a full block in place
(the corrector, always first, fills ``world``; ``quatd.stream.corrector``).  A *sink*
encodes blocks and sends them.  Every one is a ``Driver``:

* ``Config``: the pydantic model of its section (``[[source]]``, ``[[stage]]``,
  ``[[sink]]``), validated key by key;
* ``check(options, table, channels)``: problems only visible with the table and the
  pipeline's channels (a CAN signal mapped to a channel no stage adds), as
  ``"key.path: message"`` strings for ``check-config``;
* ``Driver(options, table, channels)``, then ``warm(block)`` for every block of the pipeline (load
  each compiled call for those very arrays, so no block waits for Numba), ``open()``,
  the work (``read`` / ``process`` / ``send``), ``close()``;
* ``counters``: a dict of monotonic counts, reported by ``quatd status`` and Prometheus.

Drivers are found by name through the entry-point groups ``quatd.sources``,
``quatd.stages`` and ``quatd.sinks`` (the ones shipped live in ``quatd.drivers``), or
registered in-process with ``register``::

    [project.entry-points."quatd.sources"]
    mydaq = "mypkg.daq:DaqSource"
"""

from __future__ import annotations

import abc
from collections.abc import Mapping
from importlib.metadata import entry_points
from typing import TYPE_CHECKING, ClassVar, Protocol

import numpy as np
from pydantic import BaseModel

if TYPE_CHECKING:
    from quatd.stream.block import Block
    from quatd.stream.channels import ChannelSpec
    from quatd.stream.config import TableConfig

GROUPS = {"source": "quatd.sources", "stage": "quatd.stages", "sink": "quatd.sinks"}
#: drivers registered in this process (``register``), by kind and name
_REGISTERED: dict[str, dict[str, type]] = {kind: {} for kind in GROUPS}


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

    def ready(self) -> bool:
        """True when a full block waits to be published: a source should return from its
        read now, so the loop hands the block on (a read that goes on fills the next)."""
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


class Driver(abc.ABC):
    """What sources, stages and sinks have in common (see the module doc)."""

    Config: ClassVar[type[BaseModel]]

    def __init__(self, options: BaseModel, table: TableConfig,
                 channels: Mapping[str, ChannelSpec] | None = None) -> None:
        from quatd.stream.channels import table_channels

        self.options = options
        self.table = table
        #: every channel of the pipeline's blocks, by name (the table's when not given)
        self.channels: Mapping[str, ChannelSpec] = channels or {
            c.name: c for c in table_channels(table.sensors, table.dtype)}
        self.counters: dict[str, int] = {}

    @classmethod
    def check(cls, options: BaseModel, table: TableConfig,
              channels: Mapping[str, ChannelSpec]) -> list[str]:
        """Problems of ``options`` that need the table or the pipeline's ``channels``."""
        return []

    @classmethod
    def check_together(cls, sections: list[tuple[str, BaseModel]],
                       table: TableConfig) -> list[str]:
        """Problems of this driver's sections taken together, whole messages naming their
        keys: ``sections`` is every source and sink section of the driver, as (key,
        options), key ``source.0``; a serial line that two of them share, say."""
        return []

    @classmethod
    def explain(cls, options: BaseModel, table: TableConfig,
                channels: Mapping[str, ChannelSpec]) -> list[str]:
        """How this section will work, in lines (``check-config --explain``): a request
        plan, the bus time it takes."""
        return []

    @classmethod
    def endpoint(cls, options: BaseModel) -> str | None:
        """What this section reads or writes, said so that two sections of one kind naming
        the same are refused (a frame taken twice, a block sent twice); None: nothing to
        compare (the simulator, memory)."""
        return None

    def attach(self, provenance: Mapping[str, str]) -> None:
        """Called once before ``warm`` with what the pipeline is (``quatd.stream.config.
        provenance``: the configuration, the conventions, the quatd version, each
        section's options and the DBC files it names, as JSON text), for a driver that
        keeps it (a recording)."""

    def warm(self, block: Block) -> None:
        """Load every compiled call this driver makes with ``block``'s arrays (called for
        each block of the pipeline before ``open``)."""

    def open(self) -> None:
        """Acquire the transport (sockets, buses).  Called once before the first use."""

    def close(self) -> None:
        """Release the transport.  Idempotent."""

    def count(self, key: str, n: int = 1) -> None:
        self.counters[key] = self.counters.get(key, 0) + n


class Source(Driver):
    """A transport that produces readings.  Subclasses implement ``read``."""

    #: incremented by a source each time it reopens its transport, so the pipeline
    #: re-registers its descriptor even when the number is reused
    generation: int = 0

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


class Sink(Driver):
    """A consumer of blocks.  ``send`` must never block the pipeline."""

    @abc.abstractmethod
    def send(self, block: Block) -> None:
        """Encode and send ``block``'s first ``block.n`` rows now, or drop and count.

        The block is reused after this returns: copy whatever must outlive the call.
        """


class Stage(Driver):
    """A computation on every full block, in the pipeline's order, before the sinks.

    It declares the channels it adds (``channels``: the pipeline allocates them in every
    block) and fills them, for rows ``0 .. block.n - 1``, in ``process``; it may read any
    channel an earlier stage filled and OR bits into ``status``.  It runs on the block
    path: it must not block and should not allocate.  An exception is counted
    (``stage_errors``) and its channels are set to NaN for that block, never left stale.
    """

    @classmethod
    def channels(cls, options: BaseModel, table: TableConfig) -> list[ChannelSpec]:
        """The channels this stage adds, for ``options`` (names must be new:
        ``quatd.stream.channels``); known before the stage is built (``check-config``)."""
        return []

    @abc.abstractmethod
    def process(self, block: Block) -> None:
        """Fill this stage's channels for ``block``'s first ``block.n`` rows."""


def register(kind: str, name: str, cls: type) -> None:
    """Make ``cls`` the ``kind`` driver called ``name`` in this process (before, or instead
    of, an entry point: a lab's own stage in its own script)."""
    _REGISTERED[kind][name] = cls


def available(kind: str) -> dict[str, str]:
    """Driver name → ``module:Class`` for ``kind`` ("source", "stage" or "sink")."""
    found = {ep.name: ep.value for ep in entry_points(group=GROUPS[kind])}
    found |= {name: f"{c.__module__}:{c.__qualname__}" for name, c in _REGISTERED[kind].items()}
    return found


def find_driver(kind: str, name: str) -> type:
    """The driver class registered as ``name``; ``LookupError`` naming the known ones."""
    base = {"source": Source, "stage": Stage, "sink": Sink}[kind]
    cls = _REGISTERED[kind].get(name)
    if cls is None:
        eps = {ep.name: ep for ep in entry_points(group=GROUPS[kind])}
        if name not in eps:
            known = ", ".join(sorted(available(kind))) or "none installed"
            raise LookupError(f"unknown {kind} driver {name!r} (known: {known})")
        cls = eps[name].load()
    if not (isinstance(cls, type) and issubclass(cls, base)):
        raise LookupError(f"{kind} driver {name!r} ({cls!r}) is not a {base.__name__}")
    return cls
