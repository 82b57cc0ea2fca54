"""The register layout of a ring or latest-value map: slots, their values, the counter.

A source slot (or the latest block) holds, in ``dtype``: ``accel 0..K-1 (x, y, z)`` then
``roll, pitch, yaw``.  A sink slot holds two uint16 registers, ``tag`` (the sample number
mod 65536) and ``status`` (the ``quatd.Status`` bits; both byte-swapped for BADC/DCBA),
then its values in ``dtype`` (by default ``world 0..K-1 (x, y, z)``).  Sample n of a ring
lives in slot ``n % slots``; the writer fills the slot, then advances the uint32 counter.
"""

from __future__ import annotations

import numpy as np
from quatd.drivers.modbus import registers as mr
from quatd.drivers.modbus.config import RegisterMap

#: status written into an output ring slot whose sample never reached quatd
NO_SAMPLE = 0xFFFF


#: registers at the start of every sink slot: tag (sample number mod 65536), status
OUT_HEADER = 2


def slot_values(k: int, direction: str, values: int | None = None) -> int:
    """Values in ``dtype`` per slot: accel + attitude (``"in"``), or ``values`` channel
    elements (``"out"``; default the world vectors, 3K)."""
    if direction == "in":
        return 3 * k + 3
    return 3 * k if values is None else values


def slot_registers(regs: RegisterMap, k: int, direction: str,
                   values: int | None = None) -> int:
    """Registers per slot (a sink slot starts with the ``OUT_HEADER`` registers)."""
    header = OUT_HEADER if direction == "out" else 0
    return header + slot_values(k, direction, values) * mr.words(regs.dtype)


def encode_out(regs: RegisterMap, seq: np.ndarray, status: np.ndarray,
               world: np.ndarray) -> tuple[np.ndarray, int]:
    """Registers of sink slots for samples ``seq`` (n,), ``status`` (n,) and their values
    ``world`` (n, V: the world vectors, or the sink's ``values``).

    Returns the registers (n × slot size) and how many values saturated or were NaN.
    """
    n = len(seq)
    tag, _ = mr.encode(np.asarray(seq, dtype=np.float64) % 65536, "uint16", regs.word_order)
    st, _ = mr.encode(status, "uint16", regs.word_order)
    vec, bad = mr.encode(world, regs.dtype, regs.word_order, regs.scale, regs.offset)
    out = np.hstack([tag.reshape(n, 1), st.reshape(n, 1), vec.reshape(n, -1)])
    return out.reshape(-1), bad


def decode_out(regs: RegisterMap, raw: np.ndarray, k: int, values: int | None = None
               ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Sink slots' registers (n × slot size) → tag (n,), status (n,) uint16, world (n, K, 3)
    (or, with ``values``, the (n, values) values)."""
    raw = np.asarray(raw, dtype=np.uint16).reshape(-1, slot_registers(regs, k, "out", values))
    n = len(raw)
    tag = mr.decode(raw[:, 0], "uint16", regs.word_order).astype(np.uint16)
    status = mr.decode(raw[:, 1], "uint16", regs.word_order).astype(np.uint16)
    world = mr.decode(raw[:, OUT_HEADER:].reshape(-1), regs.dtype, regs.word_order,
                      regs.scale, regs.offset)
    return tag, status, world.reshape(n, k, 3) if values is None else world.reshape(n, values)


def map_size(regs: RegisterMap, k: int, direction: str, values: int | None = None) -> int:
    """Registers from address 0 to the end of the map."""
    per = slot_registers(regs, k, direction, values)
    n = per * (regs.slots if regs.layout == "ring" else 1)
    return max(regs.counter_address + 2, regs.data_address + n)


class Counter:
    """The uint32 sample counter of a map, read and written in its word order."""

    def __init__(self, regs: RegisterMap) -> None:
        self.regs = regs

    def decode(self, raw: np.ndarray) -> int:
        return int(mr.decode(raw, "uint32", self.regs.word_order)[0])

    def encode(self, value: int) -> np.ndarray:
        return mr.encode(np.array([value % (1 << 32)], dtype=np.float64), "uint32",
                         self.regs.word_order)[0]


def map_problems(regs: RegisterMap, k: int, direction: str,
                 values: int | None = None) -> list[str]:
    """A map that does not fit the 65536 registers of a table."""
    end = map_size(regs, k, direction, values)
    if end > 65536:
        return [f"registers: the map ends at register {end - 1}, past 65535 (fewer slots, or "
                "lower addresses)"]
    return []
