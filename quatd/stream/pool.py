"""The blocks of a pipeline: the one being filled, the full ones waiting, the free ones.

The assembler writes samples into the current block; when it is full it is queued as
*ready* and the assembler goes on in a free one (``full``).  The pipeline's loop, after
every source read, hands the ready blocks in order to the stages and the sinks and puts
them back (``drain``): so no block is corrected or published from inside a driver's read.
A source that reads whole samples stops when a block is ready (``Readings.ready``), so a
read rarely fills more than one.  If one read fills every block (a datagram holding more
samples than the pool), the oldest ready block is published on the spot to free it: the
order of blocks never changes and nothing is lost, only that block is handed over inside
the read.
"""

from __future__ import annotations

from collections import deque
from collections.abc import Callable

from quatd.stream.block import Block

#: blocks per pipeline: one filling, one full waiting for the loop, one spare
POOL_BLOCKS = 3


class BlockPool:
    """``blocks`` (all of one shape) and the hand-over of full ones to ``publish``."""

    def __init__(self, blocks: list[Block], publish: Callable[[Block], None]) -> None:
        self.blocks = blocks
        self.current = blocks[0]
        self.ready: deque[Block] = deque()
        self.free: deque[Block] = deque(blocks[1:])
        self._publish = publish
        #: reads that filled every block, so that one was published inside the read
        self.overflows = 0

    def full(self, block: Block) -> Block:
        """``block`` (the current one) is full: queue it and return the next to fill."""
        self.ready.append(block)
        if not self.free:
            self.overflows += 1
            self._release(self.ready.popleft())
        self.current = nxt = self.free.popleft()
        return nxt

    def drain(self) -> None:
        """Publish every ready block, oldest first, and free it."""
        ready = self.ready
        while ready:
            self._release(ready.popleft())

    def flush_current(self) -> None:
        """Publish the partly filled current block (idle timeout, shutdown); it stays the
        current block, empty."""
        self.drain()
        b = self.current
        if b.n:
            self._publish(b)
            b.reset()

    def _release(self, block: Block) -> None:
        try:
            self._publish(block)
        finally:
            block.reset()
            self.free.append(block)
