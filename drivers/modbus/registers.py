"""Vectorised register ↔ value conversion for Modbus (pymodbus is the oracle in the tests).

pymodbus' ``convert_from_registers`` works value by value in Python (34 µs for 60 floats);
here a whole poll's registers become a float64 array in a few NumPy operations.

Byte order names follow the usual convention for a 32-bit value whose big-endian bytes are
``A B C D`` (64-bit: ``A..H``):

* ``ABCD``: big-endian words, most significant word first (Modbus "standard");
* ``CDAB``: word-swapped (least significant word first);
* ``BADC``: bytes swapped inside each word;
* ``DCBA``: both (fully little-endian).

16-bit types only see the byte swap.  Physical value = raw · scale + offset.
"""

from __future__ import annotations

import numpy as np

DTYPES = {"int16": ">i2", "uint16": ">u2", "int32": ">i4", "uint32": ">u4", "float32": ">f4",
          "float64": ">f8"}
ORDERS = ("ABCD", "CDAB", "BADC", "DCBA")


def words(dtype: str) -> int:
    """Registers per value."""
    return np.dtype(DTYPES[dtype]).itemsize // 2


def _canonical(regs: np.ndarray, dtype: str, order: str) -> np.ndarray:
    """Registers rearranged to ABCD (big-endian words, MSW first), shape (values, words)."""
    w = words(dtype)
    a = np.asarray(regs, dtype=np.uint16).reshape(-1, w)
    if order in ("CDAB", "DCBA"):
        a = a[:, ::-1]
    if order in ("BADC", "DCBA"):
        a = (a >> 8) | (a << 8)
    return a


def decode(regs: np.ndarray, dtype: str, order: str = "ABCD", scale: float = 1.0,
           offset: float = 0.0) -> np.ndarray:
    """float64 values from registers (len a multiple of ``words(dtype)``)."""
    a = np.ascontiguousarray(_canonical(regs, dtype, order)).astype(">u2")
    raw = np.frombuffer(a.tobytes(), dtype=DTYPES[dtype])
    out = raw.astype(np.float64)
    if scale != 1.0 or offset != 0.0:
        out = out * scale + offset
    return out


def encode(values: np.ndarray, dtype: str, order: str = "ABCD", scale: float = 1.0,
           offset: float = 0.0) -> tuple[np.ndarray, int]:
    """Registers (uint16) for ``values``; integer types round half to even and saturate.

    Returns the registers and the number of values that saturated or were NaN (encoded 0).
    """
    dt = np.dtype(DTYPES[dtype])
    x = (np.asarray(values, dtype=np.float64) - offset) / scale
    bad = 0
    if dt.kind in "iu":
        info = np.iinfo(dt)
        nan = ~np.isfinite(x)
        x = np.where(nan, 0.0, np.rint(x))
        clipped = (x < info.min) | (x > info.max)
        bad = int(np.sum(nan | clipped))
        x = np.clip(x, info.min, info.max)
    raw = x.astype(dt)
    a = np.frombuffer(raw.tobytes(), dtype=">u2").astype(np.uint16).reshape(-1, words(dtype))
    if order in ("BADC", "DCBA"):
        a = (a >> 8) | (a << 8)
    if order in ("CDAB", "DCBA"):
        a = a[:, ::-1]
    return np.ascontiguousarray(a).reshape(-1), bad
