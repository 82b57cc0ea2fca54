"""Fields ↔ registers for whole runs of slots at once, into arrays made once (pymodbus and
pyModbusTCP are the oracles in the tests).

Registers live in a ``RegisterImage``: one 65536-register row per (table, unit) a map
uses, as the requests read them or as the writes will send them (and, for a source that
reads its counter twice in one batch, a shadow row of each).  A ``FieldCodec`` codes a run
of slots in one compiled call (``kernel.py``) over a descriptor per field, with no Python
per register and no allocation.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np
from quatd.drivers.modbus import kernel
from quatd.drivers.modbus.fields import FieldSpec

ROW = 65536


class RegisterImage:
    """Register rows by (table, unit); unit -1 is the section's ``device_id``."""

    def __init__(self, keys: Sequence[tuple[str, int]], shadow: bool = False) -> None:
        self.keys = {k: i for i, k in enumerate(dict.fromkeys(keys))}
        rows = len(self.keys) * (2 if shadow else 1)
        #: every row in one array, so one batch's requests all land in it (``Batch``)
        self.flat = np.zeros(rows * ROW, dtype=np.uint16)
        self.shadow = shadow

    def base(self, table: str, unit: int, shadow: bool = False) -> int:
        if shadow and not self.shadow:
            raise KeyError("this image has no shadow rows")
        return (self.keys[(table, unit)] + (len(self.keys) if shadow else 0)) * ROW

    def span(self, table: str, unit: int, address: int, count: int,
             shadow: bool = False) -> np.ndarray:
        """The image's registers ``address .. address + count - 1`` (a view)."""
        b = self.base(table, unit, shadow) + address
        return self.flat[b:b + count]


def _unit(f: FieldSpec) -> int:
    return -1 if f.unit is None else f.unit


def _limits(dt: np.dtype) -> tuple[float, float] | None:
    """An integer type's range as floats that convert back (2⁶⁴ − 1 does not)."""
    if dt.kind not in "iu":
        return None
    info = np.iinfo(dt)
    hi = float(info.max)
    if hi > info.max:
        hi = float(np.nextafter(hi, 0.0))
    return float(info.min), hi


class FieldCodec:
    """Decode or encode ``fields`` repeated ``slots`` times every ``stride`` registers.

    ``decode(image, first, n, out)`` writes slots ``first .. first + n - 1`` into ``out``
    (n, fields) float64 (physical values); ``encode(values, first, n, image)`` the reverse,
    integers rounded half to even and saturated, returning how many values saturated or
    were not finite (encoded 0; floats keep NaN).  At most ``max_run`` slots per call.  A
    bit field (a coil, a discrete input) is 1 for a value other than 0, one image entry per
    bit address.
    Each call is one compiled pass over a descriptor per field (``kernel.py``).
    """

    def __init__(self, fields: Sequence[FieldSpec], slots: int, stride: int,
                 image: RegisterImage, max_run: int) -> None:
        self.n = len(fields)
        self.slots, self.stride, self.max_run = slots, stride, max_run
        self.desc = np.zeros(len(fields), dtype=kernel.FIELD_DTYPE)
        for j, f in enumerate(fields):
            bit = f.bit
            kind = kernel.BIT if bit else kernel.KINDS[f.type]
            lo, hi = (0.0, 1.0) if bit else _limits(np.dtype(f.type)) or (0.0, 0.0)
            self.desc[j] = (kind, f.words, not bit and f.order in ("BA", "BADC", "DCBA"),
                            not bit and f.order in ("CDAB", "DCBA"),
                            image.base(f.table, _unit(f)) + f.address, j, f.scale,
                            f.offset, lo, hi)
        self.bits = np.zeros(1, dtype=np.uint64)
        kernel.warm()

    def _check(self, first: int, n: int, rows: np.ndarray) -> None:
        # the kernel indexes without bounds checks: a run past the ring or the rows given
        # would read or write registers of other fields
        if not (first >= 0 and n >= 0 and first + n <= self.slots and n <= self.max_run
                and rows.shape[0] >= n and rows.shape[1] >= self.n):
            raise ValueError(f"slots {first}..{first + n - 1} of {self.slots} into "
                             f"{rows.shape} rows (at most {self.max_run} a call)")

    def decode(self, image: RegisterImage, first: int, n: int, out: np.ndarray) -> None:
        self._check(first, n, out)
        kernel.decode(image.flat, self.desc, self.stride, first, n, self.bits, out)

    def encode(self, values: np.ndarray, first: int, n: int, image: RegisterImage) -> int:
        self._check(first, n, values)
        return int(kernel.encode(values, first, n, self.desc, self.stride, self.bits,
                                 image.flat))


class CounterCodec:
    """A map's unsigned counter field as a Python int, read from or written into the image
    without NumPy calls (it is read at every poll)."""

    def __init__(self, field: FieldSpec, image: RegisterImage, shadow: bool = False) -> None:
        start = image.base(field.table, _unit(field), shadow) + field.address
        words = list(range(field.words))
        if field.order in ("CDAB", "DCBA"):
            words.reverse()  # least significant word first on the wire
        #: image indices, most significant word first
        self.idx = [start + w for w in words]
        self.swap = field.order in ("BA", "BADC", "DCBA")
        self.mask = (1 << (16 * field.words)) - 1
        self.flat = image.flat

    def decode(self) -> int:
        v = 0
        for i in self.idx:
            r = int(self.flat[i])
            v = (v << 16) | (((r & 0xFF) << 8) | (r >> 8) if self.swap else r)
        return v

    def encode(self, value: int) -> None:
        v = value & self.mask
        for i in reversed(self.idx):
            r = v & 0xFFFF
            self.flat[i] = ((r & 0xFF) << 8) | (r >> 8) if self.swap else r
            v >>= 16
