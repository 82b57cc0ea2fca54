"""The bench's CAN controller: CAN FD over udp_multicast on loopback, the shipped layout.

The daemon's configuration is the shipped ``can_fd.toml`` (``quatd.examples``), read as
data: its bus moved to this bench's multicast group and port, its signals cut to the
bench's sensor count.  The controller sends one ACC_FD frame per sample and reads the
daemon's WORLD_FD frames (or the relay's copies) on the bus's socket, as the daemon does.
"""

from __future__ import annotations

import os
import subprocess
import sys
import tomllib
from importlib import resources
from pathlib import Path
from typing import Any

import can
import numpy as np
from quatd.drivers.can import codec as cc
from quatd.drivers.can import kernel_filter as can_filter
from quatd.drivers.can import mcast as can_mcast
from quatd.drivers.can.config import CanConfig
from quatd.drivers.can.layout import compile_layouts
from quatd.drivers.can.sender import CanReadingsSender
from quatd.drivers.peer import Peer, PeerSettings, free_port

from quatd.rotation import compiled
from quatd.stream.config import TableConfig
from quatd.stream.support import SeqUnwrapper
from quatd.wire.netaddr import set_rcvbuf

#: the relay's output id (the daemon answers with WORLD_FD)
RELAY_ID = 0x300


def ensure_multicast_route(group: str) -> None:
    """CAN over udp_multicast must stay on this host: route the multicast groups to
    loopback (as root), or say how."""
    out = subprocess.run(["ip", "route", "get", group], capture_output=True, text=True)
    if " dev lo " in out.stdout:
        return
    r = subprocess.run(["ip", "route", "add", "239.0.0.0/8", "dev", "lo", "src",
                        "127.0.0.1"], capture_output=True, text=True)
    if r.returncode != 0:
        raise SystemExit("bench: multicast is not routed to loopback and the route cannot be "
                         f"added ({r.stderr.strip()}); as root: ip route add 239.0.0.0/8 "
                         "dev lo src 127.0.0.1")


def shipped_can_fd(group: str, port: int, sensors: int = 4) -> dict[str, Any]:
    """The shipped ``can_fd.toml`` as data, on multicast ``group:port``, its DBC path
    absolute, with the signals of sensors ``sensors`` .. 3 removed."""
    examples = resources.files("quatd.examples")
    data = tomllib.loads((examples / "can_fd.toml").read_text())
    dbc = str(Path(str(examples)) / "table_fd.dbc")
    drop = tuple(f"{p}{k}_" for k in range(sensors, 4) for p in ("S", "W"))
    for sec in (*data["source"], *data["sink"]):
        sec["dbc"] = dbc
        sec["bus"] = {**sec["bus"], "channel": group, "port": port}
        for fr in sec["frame"]:
            fr["signals"] = {k: v for k, v in fr["signals"].items() if not k.startswith(drop)}
    return data


class CanPeer(Peer):
    """CAN FD over udp_multicast with the shipped ACC_FD / WORLD_FD layout (K ≤ 4)."""

    max_sensors = 4

    def __init__(self, st: PeerSettings, tmp: Path) -> None:
        super().__init__(st, tmp)
        if st.sensors > self.max_sensors:
            raise SystemExit("bench: the shipped CAN FD layout carries at most 4 sensors")
        self.group = f"239.74.163.{20 + os.getpid() % 200}"
        self.port = free_port()
        ensure_multicast_route(self.group)
        self.data = shipped_can_fd(self.group, self.port, st.sensors)
        if st.wake_per_frame:  # the source takes one frame per read
            self.data["source"][0]["burst"] = 1
        table = TableConfig(sensors=st.sensors, sample_rate_hz=st.rate, block_size=st.block)
        src = CanConfig.model_validate({k: v for k, v in self.data["source"][0].items()
                                        if k != "driver"})
        out = CanConfig.model_validate({k: v for k, v in self.data["sink"][0].items()
                                        if k != "driver"})
        bus = {"interface": "udp_multicast", "channel": self.group, "port": self.port,
               "fd": True}
        self.rx = can.Bus(**bus)
        self.out_layout = compile_layouts(out, st.sensors, "out")[0][0]
        sock = can_filter.bus_socket(self.rx)
        set_rcvbuf(sock, 16 << 20)
        can_filter.attach(sock, [self.out_layout.frame_id, RELAY_ID])
        tx = can.Bus(**bus)
        can_filter.attach(can_filter.bus_socket(tx), None)  # never read
        self.sender = CanReadingsSender(src, table, bus=tx)
        self.in_id = self.sender.layouts[0].frame_id
        self.bits = np.zeros(1, np.uint64)
        self.unwrap = SeqUnwrapper(16)
        # compile before streaming: a late first send would make a burst
        for lay in (*self.sender.layouts, self.out_layout):
            self.sender.encoder.encode(lay, 1)
            cc.decode(lay.payloads, 1, lay.length, lay.sigs, self.bits, lay.values)
        lay = self.out_layout
        self.decode = compiled.bind(cc.decode, lay.payloads, 1, lay.length, lay.sigs,
                                    self.bits, lay.values)
        rx_fast = can_mcast.reader(self.rx)
        if rx_fast is None:
            raise SystemExit("bench: the CAN controller needs python-can's udp_multicast")
        self.rx_fast = rx_fast

    def sections(self) -> dict[str, Any]:
        return {"source": self.data["source"], "sink": self.data["sink"],
                "table": {"order": "body", "units": "g"}}

    def relay_cmd(self) -> list[str]:
        return [sys.executable, "-m", "quatd.drivers.can.relay", "--channel", self.group,
                "--port", str(self.port), "--block", str(self.st.block), "--in-id",
                hex(self.in_id), "--out-id", hex(RELAY_ID)]

    def reset(self) -> None:
        self.unwrap = SeqUnwrapper(16)
        self.sender.pending = {k: 0 for k in self.sender.pending}

    def send(self, s: int, body: np.ndarray, angles: np.ndarray) -> float:
        self.sender.sample(s, s / self.st.rate, body, float(angles[0]), float(angles[1]),
                           float(angles[2]))
        return self.sender.sent_at

    def poll(self, timeout: float, sink: list) -> None:
        """Read on the bus's socket (kernel receive timestamps), as the daemon and the relay
        do: python-can's per-frame cost here made this controller fall behind its schedule
        at 16384 Hz, which then showed up as the daemon's latency."""
        recv = self.rx_fast.recv
        msg = recv(max(0.0, timeout))
        k3 = 3 * self.st.sensors
        lay = self.out_layout
        while msg is not None:
            aid = msg.arbitration_id
            if aid == lay.frame_id:
                lay.payloads[0, :] = np.frombuffer(msg.data, np.uint8, lay.length)
                self.decode(lay.payloads, 1, lay.length, lay.sigs, self.bits, lay.values)
                row = lay.values[0]
                seq = self.unwrap(int(row[k3 + 3]))
                sink.append((seq, msg.timestamp, row[:k3].reshape(-1, 3).copy(), None))
            elif aid == RELAY_ID:
                seq = self.unwrap(int.from_bytes(msg.data[0:2], "little"))
                sink.append((seq, msg.timestamp, None, None))
            msg = recv(0.0)

    def close(self) -> None:
        self.rx.shutdown()
        self.sender.close()
