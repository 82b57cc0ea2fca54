"""In-memory sink: keeps copies of every corrected block (for tests and the bench)."""

from __future__ import annotations

import numpy as np
from pydantic import Field

from quatd.stream.block import Block
from quatd.stream.config import Strict
from quatd.stream.plugins import Sink


class MemorySink(Sink):
    """Appends a copy of each block's valid rows to lists; concatenate with ``arrays()``.

    ``max_blocks`` bounds memory: past it the oldest blocks are discarded and counted in
    ``counters["discarded"]`` (never blocks).
    """

    class Config(Strict):
        max_blocks: int = Field(1_000_000, ge=1)

    def __init__(self, options: Config, table) -> None:
        super().__init__(options, table)
        self.blocks: list[dict[str, np.ndarray | int]] = []

    def send(self, block: Block) -> None:
        n = block.n
        self.blocks.append({
            "index": block.index, "seq": block.seq[:n].copy(), "t": block.t[:n].copy(),
            "world": block.world[:n].copy(), "accel": block.accel[:n].copy(),
            "status": block.status[:n].copy(),
        })
        self.count("blocks")
        if len(self.blocks) > self.options.max_blocks:
            del self.blocks[0]
            self.count("discarded")

    def arrays(self) -> dict[str, np.ndarray]:
        """All kept rows concatenated: seq, t, world, accel, status (empty arrays if none)."""
        k = self.table.sensors
        if not self.blocks:
            return {"seq": np.zeros(0, np.int64), "t": np.zeros(0),
                    "world": np.zeros((0, k, 3)), "accel": np.zeros((0, k, 3)),
                    "status": np.zeros(0, np.uint16)}
        return {key: np.concatenate([b[key] for b in self.blocks])
                for key in ("seq", "t", "world", "accel", "status")}
