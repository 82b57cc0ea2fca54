"""In-memory sink: keeps copies of every block (for tests, the bench and scripts)."""

from __future__ import annotations

import numpy as np
from pydantic import Field

from quatd.stream.block import Block
from quatd.stream.config import Strict
from quatd.stream.plugins import Sink


class MemorySink(Sink):
    """Appends a copy of each block's valid rows, every channel, to a list; concatenate
    with ``arrays()``.

    ``max_blocks`` bounds memory: past it the oldest blocks are discarded and counted in
    ``counters["discarded"]`` (never blocks).
    """

    class Config(Strict):
        max_blocks: int = Field(1_000_000, ge=1)

    def __init__(self, options: Config, table, channels=None) -> None:
        super().__init__(options, table, channels)
        self.blocks: list[dict[str, np.ndarray | int]] = []

    def send(self, block: Block) -> None:
        n = block.n
        kept: dict[str, np.ndarray | int] = {"index": block.index}
        for name, arr in block.channels.items():
            kept[name] = arr[:n].copy()
        self.blocks.append(kept)
        self.count("blocks")
        if len(self.blocks) > self.options.max_blocks:
            del self.blocks[0]
            self.count("discarded")

    def arrays(self) -> dict[str, np.ndarray]:
        """Every channel's kept rows concatenated (``seq``, ``t``, ``world``, ``accel``,
        ``status``, ..., and any a stage added); empty arrays of the right shape if none."""
        if not self.blocks:
            return {name: np.zeros((0, *spec.shape), dtype=spec.dtype)
                    for name, spec in self.channels.items()}
        return {key: np.concatenate([b[key] for b in self.blocks])
                for key in self.blocks[0] if key != "index"}
