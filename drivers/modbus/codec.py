"""Fields ↔ registers for whole runs of slots at once, into arrays made once (pymodbus and
pyModbusTCP are the oracles in the tests).

Registers live in a ``RegisterImage``: one 65536-register row per (table, unit) a map
uses, as the requests read them or as the writes will send them.  A ``FieldCodec`` groups
its fields by type and order and keeps, per group, every slot's register indices into the
image with the word order folded in (most significant word first), so decoding a run of
slots is one gather, one byte swap and one scaling per group, with no Python per register
and no allocation.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np
from quatd.drivers.modbus.fields import FieldSpec

_BE = {"int16": ">i2", "uint16": ">u2", "int32": ">i4", "uint32": ">u4", "int64": ">i8",
       "uint64": ">u8", "float32": ">f4", "float64": ">f8"}
ROW = 65536


class RegisterImage:
    """Register rows by (table, unit); unit -1 is the section's ``device_id``."""

    def __init__(self, keys: Sequence[tuple[str, int]]) -> None:
        self.keys = {k: i for i, k in enumerate(dict.fromkeys(keys))}
        self.flat = np.zeros(len(self.keys) * ROW, dtype=np.uint16)

    def base(self, table: str, unit: int) -> int:
        return self.keys[(table, unit)] * ROW

    def span(self, table: str, unit: int, address: int, count: int) -> np.ndarray:
        """The image's registers ``address .. address + count - 1`` (a view)."""
        b = self.base(table, unit) + address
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
    coil field is a bit: 1 for a value other than 0, one image entry per coil address.
    """

    def __init__(self, fields: Sequence[FieldSpec], slots: int, stride: int,
                 image: RegisterImage, max_run: int) -> None:
        self.n = len(fields)
        self.groups = []
        by: dict[tuple[str, str], list[int]] = {}
        for j, f in enumerate(fields):
            by.setdefault(("bit", "AB") if f.table == "coil" else (f.type, f.order),
                          []).append(j)
        for (kind, order), cols in by.items():
            typ = "uint16" if kind == "bit" else kind
            w = fields[cols[0]].words
            words = np.arange(w)
            if order in ("CDAB", "DCBA"):
                words = words[::-1]  # least significant word first on the wire
            idx = np.empty((slots, len(cols), w), dtype=np.intp)
            for c, j in enumerate(cols):
                f = fields[j]
                start = image.base(f.table, _unit(f)) + f.address
                idx[:, c, :] = start + np.arange(slots)[:, None] * stride + words
            dt = np.dtype(_BE[typ])
            self.groups.append({
                "idx": idx, "cols": np.array(cols), "dtype": dt, "bit": kind == "bit",
                # a byte swap in each word (BA, BADC, DCBA) undoes the host's little-endian
                # reading of the registers: those are already in memory order
                "swap": order not in ("BA", "BADC", "DCBA"),
                "scale": np.array([fields[j].scale for j in cols]),
                "offset": np.array([fields[j].offset for j in cols]),
                "limits": _limits(dt),
                "raw": np.empty((max_run, len(cols), w), dtype=np.uint16),
                "typed": np.empty((max_run, len(cols)), dtype=dt),
                "x": np.empty((max_run, len(cols))),
                "ok": np.empty((max_run, len(cols)), dtype=bool),
                "nok": np.empty((max_run, len(cols)), dtype=bool),
            })

    def decode(self, image: RegisterImage, first: int, n: int, out: np.ndarray) -> None:
        for g in self.groups:
            raw = g["raw"][:n]
            np.take(image.flat, g["idx"][first:first + n], out=raw)
            if g["swap"]:
                raw.byteswap(inplace=True)
            vals = raw.reshape(n, -1).view(g["dtype"])
            x = g["x"][:n]
            np.multiply(vals, g["scale"], out=x)
            np.add(x, g["offset"], out=x)
            out[:n, g["cols"]] = x

    def encode(self, values: np.ndarray, first: int, n: int, image: RegisterImage) -> int:
        bad = 0
        for g in self.groups:
            x = g["x"][:n]
            np.take(values[:n], g["cols"], axis=1, out=x)
            if g["bit"]:  # a coil: set for any value but 0 (NaN too: a flagged sample)
                np.not_equal(x, 0.0, out=g["ok"][:n])
                np.copyto(x, g["ok"][:n])
            np.subtract(x, g["offset"], out=x)
            np.divide(x, g["scale"], out=x)
            if g["limits"] is not None:
                lo, hi = g["limits"]
                ok = g["ok"][:n]
                np.isfinite(x, out=ok)
                bad += n * x.shape[1] - int(np.count_nonzero(ok))
                nok = g["nok"][:n]
                np.logical_not(ok, out=nok)
                np.copyto(x, 0.0, where=nok)
                np.rint(x, out=x)
                np.less(x, lo, out=ok)
                bad += int(np.count_nonzero(ok))
                np.greater(x, hi, out=ok)
                bad += int(np.count_nonzero(ok))
                np.clip(x, lo, hi, out=x)
            typed = g["typed"][:n]
            typed[...] = x
            raw = g["raw"][:n]
            raw.reshape(n, -1)[...] = typed.view(np.uint16)
            if g["swap"]:
                raw.byteswap(inplace=True)
            image.flat[g["idx"][first:first + n]] = raw
        return bad


class CounterCodec:
    """A map's unsigned counter field as a Python int, read from or written into the image
    without NumPy calls (it is read at every poll)."""

    def __init__(self, field: FieldSpec, image: RegisterImage) -> None:
        start = image.base(field.table, _unit(field)) + field.address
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
