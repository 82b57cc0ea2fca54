"""Pipeline counters and a fixed-size latency histogram (no allocation per observation)."""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass

import numpy as np


@dataclass
class Counters:
    """Monotonic counts since start-up.  ``samples_*`` count samples (not readings)."""

    samples_in: int = 0  #: accelerometer samples that reached the assembler
    samples_out: int = 0  #: samples written into blocks (what the sinks received)
    blocks: int = 0  #: blocks corrected and handed to the sinks
    gaps: int = 0  #: samples that never arrived (sum of sequence / time gaps)
    gap_events: int = 0  #: number of distinct gaps
    duplicates: int = 0  #: readings for a sample (sensor or attitude) already received
    late: int = 0  #: readings that arrived after their sample was emitted or given up
    reordered: int = 0  #: readings that arrived before an earlier sample's
    stale: int = 0  #: samples whose attitude was older than the stale timeout
    held: int = 0  #: samples that reused the previous attitude within the timeout
    interpolated: int = 0  #: samples with slerp-interpolated attitude
    extrapolated: int = 0  #: samples with attitude extrapolated within the limit
    invalid: int = 0  #: samples with NaN / Inf / out-of-range input (outputs NaN)
    dropped: int = 0  #: samples dropped by ``stale_policy = "drop"``
    passthrough: int = 0  #: samples published uncorrected (``stale_policy = "passthrough"``)
    missing_sensor: int = 0  #: samples published with at least one sensor missing
    time_backwards: int = 0  #: samples dropped because their timestamp went backwards
    #: readings whose time was NaN or infinite (seq join: published ``INVALID_INPUT`` with
    #: NaN outputs; time join: dropped)
    bad_time: int = 0
    resyncs: int = 0  #: sequence restarts (controller restarted / counter reset)
    #: readings dropped because their counter left the reorder window and the jump was not
    #: (yet) confirmed: a late duplicate, a corrupted counter, a restart's first readings
    unconfirmed: int = 0
    sink_errors: int = 0  #: exceptions raised by sinks (counted, never fatal)
    stage_errors: int = 0  #: exceptions raised by stages (their channels NaN for the block)

    def as_dict(self) -> dict[str, int]:
        return asdict(self)


class Histogram:
    """Latency histogram in log-spaced bins: 8 per octave from 100 ns to ~1.7 s.

    ``add`` is O(1) and allocation-free; percentiles are read from the bin counts (each
    reported value is its bin's upper edge, so within +9 % of the true value).  The counts
    are a Python list: ``add`` runs twice per block on the hot path, and a list element
    costs a tenth of a NumPy element to increment.
    """

    PER_OCTAVE = 8
    LOW_NS = 100.0
    BINS = 8 * 24

    def __init__(self) -> None:
        self.counts = [0] * self.BINS
        self.edges_ns = self.LOW_NS * 2.0 ** ((np.arange(self.BINS) + 1) / self.PER_OCTAVE)
        self.total = 0
        self.max_ns = 0

    def add(self, ns: float) -> None:
        idx = 0 if ns <= self.LOW_NS else int(math.log2(ns / self.LOW_NS) * self.PER_OCTAVE)
        self.counts[idx if idx < self.BINS else self.BINS - 1] += 1
        self.total += 1
        if ns > self.max_ns:
            self.max_ns = int(ns)

    def percentile(self, p: float) -> float:
        """Upper bin edge (ns) below which ``p`` percent of observations fall; 0 if empty."""
        if self.total == 0:
            return 0.0
        rank = math.ceil(self.total * p / 100.0)
        idx = int(np.searchsorted(np.cumsum(self.counts), max(rank, 1)))
        return float(self.edges_ns[min(idx, self.BINS - 1)])

    def bins_us(self) -> list[list[float]]:
        """The non-empty bins as ``[upper edge µs, count]``, in order (for a plot)."""
        return [[round(float(self.edges_ns[i]) / 1e3, 3), c]
                for i, c in enumerate(self.counts) if c]

    def summary_us(self) -> dict[str, float]:
        """``{"p50", "p99", "p999", "max", "count"}`` in microseconds (count is a number)."""
        return {"p50": self.percentile(50) / 1e3, "p99": self.percentile(99) / 1e3,
                "p999": self.percentile(99.9) / 1e3, "max": self.max_ns / 1e3,
                "count": self.total}
