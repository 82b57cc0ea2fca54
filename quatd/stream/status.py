"""The per-sample status bitfield that travels with every corrected sample to the sinks.

A sample with status 0 is a clean, fully corrected sample.  Bits are stable (they appear on
the wire): never renumber one, only add new ones.
"""

from __future__ import annotations

import enum

import numpy as np

#: dtype of status arrays everywhere (blocks, wire, client).
STATUS_DTYPE = np.dtype(np.uint16)


class Status(enum.IntFlag):
    """Bits of the per-sample status word (uint16)."""

    #: The attitude used is older than ``assembler.stale_timeout_s``; ``stale_policy`` applied.
    STALE = 1 << 0
    #: The attitude was slerp-interpolated between two attitude readings (time join).
    INTERPOLATED = 1 << 1
    #: The attitude was extrapolated (slerp beyond the last reading) within the limit.
    EXTRAPOLATED = 1 << 2
    #: One or more samples are missing immediately before this one (sequence gap).
    GAP_BEFORE = 1 << 3
    #: The input held NaN, Inf or an out-of-range value; the affected outputs are NaN.
    INVALID_INPUT = 1 << 4
    #: The output is the uncorrected body-frame input (stale policy "passthrough").
    PASSTHROUGH = 1 << 5
    #: The sample's own attitude never arrived; the previous attitude was held (within the
    #: stale timeout).
    HELD = 1 << 6
    #: At least one sensor's reading for this sample never arrived; its outputs are NaN.
    MISSING_SENSOR = 1 << 7
    #: The rigid-body fit found a sensor that disagrees with the others beyond
    #: ``rigid_body.residual_limit`` (which one: the ``inconsistent`` channel).
    SENSOR_INCONSISTENT = 1 << 8
    #: The live convention check (``[convention_check]``) finds that the configured angle
    #: convention does not explain the data (``quatd status``: its ``reason``); set on every
    #: sample published while it holds.
    CONVENTION_SUSPECT = 1 << 9
    #: A value written for this sample is not the value quatd computed: the integer type
    #: a sink writes it in cannot hold it, so it was clipped to the type's range (or, not
    #: a number, written as 0).  Set by the sink that wrote it (Modbus, CAN) in the status
    #: it writes for that sample; never set on the published block itself.
    SATURATED = 1 << 10


def describe(word: int) -> str:
    """Human-readable names of the bits set in ``word`` (``"OK"`` for 0)."""
    if not word:
        return "OK"
    return "|".join(b.name for b in Status if word & b and b.name)
