"""The joins (the assembler): accelerometer and attitude readings into samples, samples into
blocks.

Two joins (``[assembler] join``):

``seq``  Frames carry a sample sequence number.  A sample is written as soon as all K
         sensors and its attitude have arrived, in sequence order.  Readings may arrive
         late or reordered by up to ``reorder_window`` samples; after that an incomplete
         sample is resolved: no accelerometer reading at all is a *gap* (counted, the next
         sample gets ``GAP_BEFORE``); missing sensors become NaN (``MISSING_SENSOR``); a
         missing attitude is replaced by the last one (``HELD``) while it is younger than
         ``stale_timeout_s``, else ``STALE`` and ``stale_policy`` applies.  A counter that
         jumps out of the window is a candidate, never followed on one reading: forward
         when the next number follows it, backward (a restart) once it has counted on for
         ``restart_confirm_s`` of receive time with nothing of the old count in between.
         So a late duplicate, a corrupted counter or garbage is dropped and counted
         (``unconfirmed``), never published again.

``time`` Frames carry timestamps (same clock for both streams).  Each accelerometer sample's
         attitude is slerp-interpolated between the attitude readings around it
         (``INTERPOLATED``, the article's slerp), extrapolated from the last two for at most
         ``extrapolate_limit_s`` (``EXTRAPOLATED``), held within ``stale_timeout_s``
         (``HELD``), and past that ``STALE`` with ``stale_policy``.  A sample may wait up to
         ``max_wait_s`` for a later attitude reading so it can be interpolated.  A clock
         that restarted is followed by the seq join's rule for restarts.

Stale policies: ``hold`` keeps using the last attitude (flagged ``STALE``); ``passthrough``
publishes the uncorrected body-frame values (``STALE|PASSTHROUGH``); ``drop`` publishes
nothing for the sample (counted in ``dropped``; the next published sample has
``GAP_BEFORE``).  With no attitude ever received, ``hold`` falls back to ``passthrough``.

Range checks (``accel_limit``, ``angle_limit_deg``) happen in the kernel, with the NaN / Inf
checks: such a sample is flagged ``INVALID_INPUT`` and its outputs are NaN.  (The time join
turns attitude into quaternions on arrival, so there an angle beyond the limit becomes a NaN
quaternion, with the same result.)

Nothing here allocates per sample: rings and blocks are preallocated.
"""

from __future__ import annotations

from quatd.stream.config import AssemblerConfig, TableConfig
from quatd.stream.joins.seq_join import SeqAssembler
from quatd.stream.joins.time_join import TimeAssembler
from quatd.stream.metrics import Counters
from quatd.stream.pool import BlockPool

__all__ = ["SeqAssembler", "TimeAssembler", "make_assembler"]


def make_assembler(table: TableConfig, cfg: AssemblerConfig, pool: BlockPool,
                   counters: Counters) -> SeqAssembler | TimeAssembler:
    """The join ``cfg.join`` names, filling ``pool``'s blocks."""
    cls = SeqAssembler if cfg.join == "seq" else TimeAssembler
    return cls(table, cfg, pool, counters)
