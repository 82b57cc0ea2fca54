"""The controller's side of the ``can`` transport: complete samples into input frames.

What a controller sends, for the bench (``drivers.can.peer``), the tests and a lab's own
scripts: a ``Readings`` target that encodes each sample into the input layouts and puts the
frames on a bus.
"""

from __future__ import annotations

import time

import can
import numpy as np
from quatd.drivers.can import mcast as can_mcast
from quatd.drivers.can.config import CanConfig
from quatd.drivers.can.layout import FrameEncoder, compile_layouts

from quatd.stream.config import TableConfig


class CanReadingsSender:
    """A ``Readings`` target that encodes complete samples into the *input* layouts and sends
    them: what a controller does."""

    def __init__(self, options: CanConfig, table: TableConfig,
                 bus: can.BusABC | None = None) -> None:
        self.layouts, _ = compile_layouts(options, table.sensors, "in")
        self.k = table.sensors
        self.encoder = FrameEncoder(options.seq_bits)
        self.bus = bus or can.Bus(**options.bus)
        self.pending = {lay.name: 0 for lay in self.layouts}
        self.sent = 0
        self.messages = {lay.name: can.Message(arbitration_id=lay.frame_id,
                                               is_extended_id=lay.extended, is_fd=lay.fd,
                                               bitrate_switch=lay.fd, data=bytes(lay.length))
                         for lay in self.layouts}
        #: per message, the udp_multicast fast path's writer (None: ``bus.send``)
        self._fast = {name: can_mcast.writer(self.bus, msg)
                      for name, msg in self.messages.items()}
        #: per message, a view of its encoded frame's payload (made once)
        self._payload = {lay.name: memoryview(lay.payloads[0]) for lay in self.layouts}
        #: wall-clock time (``time.time()``) just before the last frame went to the bus:
        #: after its encoding, so a latency measured from it is the transport's and the
        #: receiver's, not this sender's
        self.sent_at = 0.0

    def sample(self, seq: int | None, t: float, values: np.ndarray, roll: float, pitch: float,
               yaw: float, recv_ns: int = 0) -> None:
        k3 = 3 * self.k
        for lay in self.layouts:
            j = self.pending[lay.name]
            row = lay.values[j]
            row[:k3] = values.reshape(k3)
            row[k3:k3 + 3] = (roll, pitch, yaw)
            row[k3 + 3] = (seq or 0) % self.encoder.mod
            row[k3 + 4] = t
            j += 1
            if j == lay.samples:
                self.encoder.encode(lay, 1)
                fast = self._fast[lay.name]
                if fast is not None:
                    datagram = fast.packed(self._payload[lay.name])
                    self.sent_at = time.time()
                    fast.send_datagram(datagram)
                else:
                    msg = self.messages[lay.name]
                    msg.data = self._payload[lay.name].tobytes()
                    self.sent_at = time.time()
                    self.bus.send(msg)
                self.sent += 1
                j = 0
            self.pending[lay.name] = j

    def samples(self, seq: np.ndarray, t: np.ndarray, accel: np.ndarray, angles: np.ndarray,
                recv_ns: int = 0) -> None:
        for r in range(len(t)):
            a = angles[r]
            self.sample(int(seq[r]), float(t[r]), accel[r], float(a[0]), float(a[1]),
                        float(a[2]))

    def accel(self, *args: object, **kw: object) -> None:
        raise NotImplementedError("CanReadingsSender sends complete samples only")

    accel_all = attitude = accel

    def close(self) -> None:
        self.bus.shutdown()
