"""The bench's UDP controller: body-frame block datagrams in, world blocks back on 127.0.0.1."""

from __future__ import annotations

import contextlib
import math
import select
import socket
import sys
import time
from pathlib import Path
from typing import Any

import numpy as np
from quatd.drivers.peer import Peer, PeerSettings, free_port

from quatd.stream.block import Block
from quatd.wire.client import Subscriber
from quatd.wire.schema import Encoder, WireError, decode


class UdpPeer(Peer):
    """Sends one datagram per block of body-frame samples with attitude; receives quatd's
    world-frame blocks (or the relay's copies) on a ``Subscriber``."""

    def __init__(self, st: PeerSettings, tmp: Path) -> None:
        super().__init__(st, tmp)
        self.sub = Subscriber("127.0.0.1:0", rcvbuf=16 << 20)
        self.in_port = free_port()
        self.block = Block(st.block, st.sensors)
        self.encoder = Encoder("hil", st.rate, "xyz", "g", st.sensors, "float64",
                               frame="body", with_angles=True)
        self.tx = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.tx.connect(("127.0.0.1", self.in_port))
        # load the datagram writer now: compiled at the first send, it made that send seconds
        # late, and the controller's catch-up burst then looked like the daemon's latency
        self.encoder.encode(self.block)

    def sections(self) -> dict[str, Any]:
        sink = {"driver": "udp", "address": self.sub.address}
        if self.st.rigid:
            sink["channels"] = ["dof"]
        return {"source": [{"driver": "udp", "address": f"127.0.0.1:{self.in_port}",
                            "rcvbuf": 16 << 20}], "sink": [sink]}

    def relay_cmd(self) -> list[str]:
        return [sys.executable, "-m", "quatd.drivers.udp.relay", "--listen",
                f"127.0.0.1:{self.in_port}", "--to", self.sub.address]

    def reset(self) -> None:
        self.block.n = 0
        self.block.index = 0

    def send(self, s: int, body: np.ndarray, angles: np.ndarray) -> float:
        b = self.block
        r = b.n
        b.seq[r] = s
        b.t[r] = s / self.st.rate
        b.accel[r] = body
        b.angles[r] = angles
        b.n = r + 1
        if b.n < b.size:
            return math.nan  # not on the wire yet
        data = self.encoder.encode(b)
        t = time.time()  # after encoding: the latency is the transport's and the daemon's
        with contextlib.suppress(OSError):  # nobody bound yet: shows up as loss
            self.tx.send(data)
        b.index += 1
        b.n = 0
        return t

    def poll(self, timeout: float, sink: list) -> None:
        sock = self.sub.sock
        if timeout > 0:
            select.select([sock], [], [], timeout)
        while True:
            try:
                data = sock.recv(70000)
            except BlockingIOError:
                return
            t = time.time()
            try:
                msg = decode(data)
            except WireError:
                continue
            world = msg.header.get("frame") == "world"
            dof = msg.channels.get("dof")
            for i, seq in enumerate(msg.seq):
                sink.append((int(seq), t, msg.data[i].copy() if world else None,
                             None if dof is None else dof[i].copy()))

    def close(self) -> None:
        self.sub.close()
        self.tx.close()
