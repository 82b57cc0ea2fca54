"""The block datagram: one msgpack map per corrected block (schema version 1).

Every datagram is a msgpack map with these keys, in this order (readers must not depend on
the order except as noted below, and must ignore keys they do not know):

==========  ==========  ==============================================================
key         type        meaning
==========  ==========  ==============================================================
``v``       int         schema version, 1
``table``   str         table id (``[table] id``)
``block``   int         block sequence number, +1 per block published by this sender;
                        a jump means blocks were lost
``seq0``    int         sequence number of the first sample (-1 if the source had none)
``t0``      float       time of the first sample, s, controller clock
``rate``    float       nominal sample rate, Hz
``n``       int         samples in this block (may be < the configured size at shutdown)
``k``       int         sensors per sample
``frame``   str         ``"world"`` (corrected) or ``"body"`` (raw readings)
``order``   str         rotation order used (``"xyz"`` = body, ``"zyx"`` = world, ...)
``units``   str         acceleration units: ``"g"`` or ``"m/s^2"``
``dtype``   str         ``"<f4"`` or ``"<f8"``: little-endian float32 / float64
``recv_ns`` int         sender host's CLOCK_MONOTONIC ns when the block's last input arrived
``sent_ns`` int         sender host's CLOCK_MONOTONIC ns when the datagram was sent
``seq``     bin         n × int64 LE: each sample's sequence number
``t``       bin         n × float64 LE: each sample's time, s
``status``  bin         n × uint16 LE: ``quatd.Status`` bits per sample
``angles``  bin         optional, n × 3 float64 LE: (roll, pitch, yaw) rad (body frame only)
``data``    bin         n × k × 3 of ``dtype``, C order (sample, sensor, axis): the vectors
==========  ==========  ==============================================================

Optional, when a sink publishes channels a stage adds (``[[sink]] channels = ["dof"]``):
``channels`` (a map: name → ``{"dtype": "<f8", "shape": [6]}``, before ``seq``) and, for
each, a bin field of that name (n × shape of that dtype, C order), before ``data``.  A
reader that does not know them ignores them.

``data`` is always the last key, so its bytes are the datagram's last ``n·k·3·itemsize``
bytes: a reader can view them in place (``quatd.client`` does).  A block that would exceed
``MAX_DATAGRAM`` is refused when the configuration is checked.
"""

from __future__ import annotations

import time
from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import Any

import msgpack
import numpy as np

from quatd.rotation import compiled
from quatd.stream.block import Block
from quatd.stream.channels import ChannelSpec
from quatd.wire import writer as wire_writer

SCHEMA_VERSION = 1
#: largest datagram we send: the IPv4 UDP payload limit (65535 - 8 - 20).
MAX_DATAGRAM = 65507
_HEADER_ALLOWANCE = 400
_DTYPES = {"float32": "<f4", "float64": "<f8"}


def datagram_size(n: int, k: int, dtype: str, angles: bool = False,
                  channels: Sequence[ChannelSpec] = ()) -> int:
    """Upper bound of a block datagram's size in bytes."""
    item = np.dtype(_DTYPES.get(dtype, dtype)).itemsize
    extra = sum(64 + len(c.name) + 5 + n * c.width * np.dtype(c.dtype).itemsize
                for c in channels)
    return (_HEADER_ALLOWANCE + extra + n * (8 + 8 + 2 + (24 if angles else 0))
            + n * k * 3 * item)


class Encoder:
    """Encodes blocks of one table into datagrams; the constant fields are packed once.

    The output is exactly ``msgpack.packb`` of the documented map (the tests check it with
    msgpack itself): the pre-packed constant pieces, the few per-block scalars and the raw
    array bytes, written in one compiled pass (``quatd.wire.writer``) into a buffer reused
    from block to block.
    """

    def __init__(self, table_id: str, rate: float, order: str, units: str, sensors: int,
                 dtype: str, frame: str = "world", with_angles: bool = False,
                 channels: Sequence[ChannelSpec] = ()) -> None:
        if not np.little_endian:
            raise NotImplementedError("the block datagram is written from the block's "
                                      "memory: a little-endian host is needed")
        self.frame = frame
        self.with_angles = with_angles
        self.k = sensors
        self.extra = list(channels)
        pk = msgpack.Packer(use_bin_type=True)
        head = {"v": SCHEMA_VERSION, "table": table_id}
        mid = {"rate": float(rate)}
        self._dtype = np.dtype(_DTYPES.get(dtype, dtype)).newbyteorder("<")
        tail = {"k": sensors, "frame": frame, "order": order, "units": units,
                "dtype": self._dtype.str}
        if self.extra:
            tail["channels"] = {c.name: {"dtype": np.dtype(c.dtype).newbyteorder("<").str,
                                         "shape": list(c.shape)} for c in self.extra}
        self._names = ["seq", "t", "status", *(["angles"] if with_angles else []),
                       *(c.name for c in self.extra), "data"]
        scalars = 6  # block, seq0, t0, n, recv_ns, sent_ns: see wire_writer.write_block
        entries = len(head) + len(mid) + len(tail) + scalars + len(self._names)

        def pairs(d: dict) -> bytes:
            return b"".join(pk.pack(k) + pk.pack(v) for k, v in d.items())

        pieces = [pk.pack_map_header(entries) + pairs(head) + pk.pack("block"),
                  pk.pack("seq0"), pk.pack("t0"), pairs(mid) + pk.pack("n"),
                  pairs(tail) + pk.pack("recv_ns"), pk.pack("sent_ns"),
                  *(pk.pack(name) for name in self._names)]
        self._consts = np.frombuffer(b"".join(pieces), dtype=np.uint8)
        self._cuts = np.cumsum([0, *(len(x) for x in pieces)]).astype(np.int64)
        self._fbits = np.zeros(1)
        #: per block slot: (the block, its fields' byte views, the bound writer)
        self._bound: list[tuple[Block, tuple[np.ndarray, ...], Any] | None] = []
        self._rows = np.zeros(0, dtype=np.int64)
        self._out = np.zeros(0, dtype=np.uint8)
        self._view = memoryview(self._out)

    def _bind(self, block: Block) -> tuple[Block, tuple[np.ndarray, ...], Any]:
        """Byte views of the block's arrays (and, the first time, the output buffer and the
        writer bound to their types), made once per block of the pool."""
        vec = block.world if self.frame == "world" else block.accel
        arrays = {"seq": block.seq, "t": block.t, "status": block.status,
                  "angles": block.angles, "data": vec}
        for c in self.extra:
            arrays[c.name] = block.channels[c.name]
        chosen = [arrays[name] for name in self._names]
        if not all(a.flags.c_contiguous for a in chosen):
            raise ValueError("the block's arrays must be C-contiguous")
        if vec.dtype != self._dtype or vec.shape[1] != self.k:
            raise ValueError(f"encoder for {self.k} sensors of {self._dtype.str}, block has "
                             f"{vec.shape[1]} of {vec.dtype.str}")
        fields = tuple(a.reshape(-1).view(np.uint8) for a in chosen)
        rows = np.array([a.nbytes // a.shape[0] for a in chosen], dtype=np.int64)
        # the largest datagram of this block: constants, six scalars of at most 9 bytes,
        # and per field a bin32 header and every row
        most = len(self._consts) + 6 * 9 + sum(5 + block.size * int(r) for r in rows)
        if len(self._out) < most or not np.array_equal(rows, self._rows):
            self._out = np.zeros(most, dtype=np.uint8)
            self._view = memoryview(self._out)
            self._rows = rows
        # loaded or compiled now, for exactly these types (no per-call dispatch)
        write = compiled.bind(wire_writer.write_block, self._out, self._consts, self._cuts,
                              block.index, block.seq, block.t, block.recv_ns, 0, block.n,
                              fields, self._rows, self._fbits)
        entry = (block, fields, write)
        while len(self._bound) <= block.slot:
            self._bound.append(None)
        self._bound[block.slot] = entry
        return entry

    def encode_into(self, block: Block) -> memoryview:
        """The datagram for ``block`` (its first ``n`` rows), as a view of the encoder's
        buffer: valid until the next call."""
        bound, slot = self._bound, block.slot
        entry = bound[slot] if slot < len(bound) else None
        if entry is None or entry[0] is not block:
            entry = self._bind(block)
        size = entry[2](self._out, self._consts, self._cuts, block.index, block.seq,
                        block.t, block.recv_ns, time.monotonic_ns(), block.n, entry[1],
                        self._rows, self._fbits)
        return self._view[:size]

    def encode(self, block: Block) -> bytes:
        """The datagram for ``block`` (its first ``n`` rows)."""
        return bytes(self.encode_into(block))


def encode(block: Block, table_id: str, rate: float, order: str, units: str,
           frame: str = "world", with_angles: bool = False) -> bytes:
    """One-off encoding of ``block`` (a sink keeps an ``Encoder`` instead)."""
    vec = block.world if frame == "world" else block.accel
    return Encoder(table_id, rate, order, units, block.sensors, vec.dtype.str, frame,
                   with_angles).encode(block)


class WireError(ValueError):
    """A datagram that is not a valid block message; the text says what is wrong."""


@dataclass
class BlockMessage:
    """A decoded block.  Arrays are read-only views into the received datagram."""

    header: dict
    seq: np.ndarray
    t: np.ndarray
    status: np.ndarray
    data: np.ndarray  # (n, k, 3)
    angles: np.ndarray | None = None
    #: blocks lost between the previous message and this one (set by ``quatd.client``)
    missed_before: int = 0
    #: channels a stage added, if the sender publishes them: name → (n, *shape) view
    channels: dict[str, np.ndarray] = field(default_factory=dict)

    @property
    def block(self) -> int:
        return int(self.header["block"])

    @property
    def n(self) -> int:
        return int(self.header["n"])


_I8, _F8, _U2, _F4 = (np.dtype(x) for x in ("<i8", "<f8", "<u2", "<f4"))
_BIN_KEYS = (("seq", _I8, 1), ("t", _F8, 1), ("status", _U2, 1), ("angles", _F8, 3))
_DATA_DTYPES = {"<f8": _F8, "<f4": _F4}


def decode(datagram: bytes) -> BlockMessage:
    """Parse a block datagram; ``WireError`` saying what is wrong if it is not one.

    ``data`` is viewed in place in ``datagram`` (it is the last field); the small per-sample
    arrays are views of the bytes msgpack unpacked.  Nothing is copied element by element.
    """
    try:
        msg = msgpack.unpackb(datagram, raw=False)
    except Exception as exc:  # msgpack raises several types for malformed input
        raise WireError(f"not a msgpack block message: {exc}") from None
    if not isinstance(msg, dict):
        raise WireError(f"expected a msgpack map, got {type(msg).__name__}")
    if msg.get("v") != SCHEMA_VERSION:
        raise WireError(f"schema version {msg.get('v')!r}, expected {SCHEMA_VERSION}")
    n, k, dtype = msg.get("n"), msg.get("k"), _DATA_DTYPES.get(msg.get("dtype"))
    if type(n) is not int or type(k) is not int or n < 0 or k < 1 or dtype is None:
        raise WireError(f"bad or missing n / k / dtype: n={n!r} k={k!r} "
                        f"dtype={msg.get('dtype')!r}")
    arrays: dict[str, np.ndarray | None] = {"angles": None}
    for key, dt, width in _BIN_KEYS:
        raw = msg.pop(key, None)
        if raw is None and key == "angles":
            continue
        if type(raw) is not bytes or len(raw) != n * width * dt.itemsize:
            raise WireError(f"field {key!r}: expected {n * width * dt.itemsize} bytes for "
                            f"n={n}, got {len(raw) if isinstance(raw, bytes) else raw!r}")
        a = np.frombuffer(raw, dtype=dt)
        arrays[key] = a.reshape(n, 3) if width == 3 else a
    chans: dict[str, np.ndarray] = {}
    described = msg.get("channels", {})
    if not isinstance(described, dict):
        raise WireError(f"field 'channels': expected a map, got {type(described).__name__}")
    for name, desc in described.items():
        chans[name] = _channel(msg.pop(name, None), name, desc, n)
    raw = msg.pop("data", None)
    nbytes = n * k * 3 * dtype.itemsize
    if type(raw) is not bytes or len(raw) != nbytes:
        raise WireError(f"field 'data': expected {nbytes} bytes for n={n}, k={k}")
    if not datagram.endswith(raw[-16:]):
        raise WireError("field 'data' is not the last field")
    data = np.frombuffer(datagram, dtype=dtype, count=n * k * 3,
                         offset=len(datagram) - nbytes).reshape(n, k, 3)
    return BlockMessage(msg, arrays["seq"], arrays["t"], arrays["status"], data,
                        arrays["angles"], channels=chans)


def _channel(raw: object, name: object, desc: object, n: int) -> np.ndarray:
    """The (n, *shape) view of a channel field described in the ``channels`` map."""
    try:
        dt = np.dtype(desc["dtype"])  # type: ignore[index]
        shape = tuple(int(x) for x in desc["shape"])  # type: ignore[index]
    except Exception:
        raise WireError(f"channel {name!r}: bad description {desc!r}") from None
    if dt.kind not in "iuf" or dt.byteorder == ">" or any(x < 0 for x in shape):
        raise WireError(f"channel {name!r}: unsupported dtype or shape {desc!r}")
    size = n * int(np.prod(shape, dtype=np.int64)) * dt.itemsize
    if type(raw) is not bytes or len(raw) != size:
        raise WireError(f"channel {name!r}: expected {size} bytes for n={n}")
    return np.frombuffer(raw, dtype=dt).reshape(n, *shape)
