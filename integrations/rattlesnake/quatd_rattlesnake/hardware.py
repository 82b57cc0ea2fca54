"""The rocking table as Rattlesnake hardware: its output takes the drives, its acquisition
integrates the plant and reads the channels, and records the truth.

Rattlesnake 3.0.2 picks its hardware by an integer (5 = state-space virtual hardware) and
imports the class at the moment it initialises the acquisition
(``from .state_space_virtual_hardware import StateSpaceAcquisition``); a class set on that
module before its processes fork is the one it uses (``hooks.install``).  Like the
state-space hardware, ``PlantOutput.write`` passes the drives through the single-process
hardware queue and ``PlantAcquisition.read`` integrates a frame, paced in real time.

The hardware file is a TOML file (``PlantConfig``): the table's parameters, where the truth
is written and, for the daemon way, where to stream the sensors to ``quatd run``.

Channels are matched by Rattlesnake node and direction (the channel table):

====================  =================================================================
node / direction      what the plant writes
====================  =================================================================
``1``..``4`` X+/Y+/Z+  triaxial k's body-frame specific force, g (DC-coupled: +1 g up);
                       ``X-`` etc. read the negated axis
``100`` RX+/RY+/RZ+    the table's roll / pitch / yaw as its controller has it, degrees
``300`` status        0 (a row for quatd's status word, filled by the ways in)
feedback device set   drive feedback: the k-th such channel reads drive k, volts
====================  =================================================================
"""

from __future__ import annotations

import contextlib
import multiprocessing as mp
import queue as pyqueue
import socket
import time
import tomllib
from dataclasses import dataclass, field, fields
from pathlib import Path
from typing import Any

import msgpack
import numpy as np

from quatd_rattlesnake.plant import RockingTable, TableSpec, Truth

try:  # Rattlesnake's abstract classes (GPL): the reason this package is GPL
    from rattlesnake.components.abstract_hardware import HardwareAcquisition, HardwareOutput
except ImportError:  # pragma: no cover - the plant itself does not need Rattlesnake
    HardwareAcquisition = HardwareOutput = object  # type: ignore[misc,assignment]

AXES = {"X": 0, "Y": 1, "Z": 2}
ATTITUDE_NODE = "100"
STATUS_NODE = "300"


@dataclass
class PlantConfig:
    """The hardware file (TOML), every key optional."""

    record: str = ""                 #: npz the truth is written to at every stop ("": none)
    stream: str = ""                 #: quatd udp source address ("host:port"), "" for none
    block_size: int = 64             #: samples per datagram to quatd
    table_id: str = "rocking-table"
    noise_g: float = 1e-4            #: sensor noise, g rms (seeded)
    seed: int = 1
    realtime: float = 1.0            #: pace: 1 = real time, 0 = as fast as asked
    spec: dict[str, Any] = field(default_factory=dict)  #: ``TableSpec`` overrides

    @classmethod
    def load(cls, path: str | Path) -> PlantConfig:
        data = tomllib.loads(Path(path).read_text())
        known = {f.name for f in fields(cls)}
        bad = sorted(set(data) - known)
        if bad:
            raise ValueError(f"{path}: unknown key(s) {bad} (known: {sorted(known)})")
        cfg = cls(**data)
        spec_keys = {f.name for f in fields(TableSpec)}
        bad = sorted(set(cfg.spec) - spec_keys)
        if bad:
            raise ValueError(f"{path}: [spec] unknown key(s) {bad}")
        return cfg

    def table_spec(self) -> TableSpec:
        s = dict(self.spec)
        for k in ("actuators", "payload_gyration", "sensor_angles_deg", "damping_ratio"):
            if k in s:
                s[k] = tuple(tuple(x) if isinstance(x, list) else x for x in s[k])
        return TableSpec(**s)


def channel_signal(channel: Any, drive_index: int | None) -> tuple[str, int, int, float]:
    """What a Rattlesnake channel reads: (kind, index, axis, sign); ValueError if unknown."""
    node = str(channel.node_number).strip()
    direction = str(channel.node_direction).strip().upper()
    if drive_index is not None:
        return "drive", drive_index, 0, 1.0
    if node == STATUS_NODE:
        return "status", 0, 0, 1.0
    sign = -1.0 if "-" in direction else 1.0
    letters = direction.replace("+", "").replace("-", "")
    if node == ATTITUDE_NODE and letters in ("RX", "RY", "RZ"):
        return "attitude", 0, AXES[letters[1]], sign
    if node.isdigit() and 1 <= int(node) <= 99 and letters in AXES:
        return "accel", int(node) - 1, AXES[letters], sign
    raise ValueError(f"the rocking table has no channel node {node!r} direction "
                     f"{channel.node_direction!r} (accelerometers are nodes 1..K X+/Y+/Z+, "
                     f"the attitude node {ATTITUDE_NODE} RX+/RY+/RZ+, status node {STATUS_NODE})")


class Recorder:
    """Keeps what the plant did, frame by frame, and writes it as one npz at every stop."""

    def __init__(self, path: str) -> None:
        self.path = path
        self.parts: dict[str, list[np.ndarray]] = {}

    def add(self, **arrays: np.ndarray) -> None:
        for k, v in arrays.items():
            self.parts.setdefault(k, []).append(np.array(v, copy=True))

    def save(self) -> None:
        if not self.path or not self.parts:
            return
        out = {k: np.concatenate(v) for k, v in self.parts.items()}
        tmp = self.path + ".tmp.npz"
        np.savez(tmp, **out)
        Path(tmp).replace(self.path)


class Streamer:
    """Sends the body-frame sensors and attitude to ``quatd run``'s udp source: one block
    datagram (schema version 1, ``frame = "body"``, angles in radians) per ``block_size``
    samples, packed here with msgpack as the schema documents it."""

    def __init__(self, address: str, table_id: str, rate: float, k: int, block: int) -> None:
        host, _, port = address.rpartition(":")
        self.addr = (host.strip("[]") or "127.0.0.1", int(port))
        self.sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.sock.setsockopt(socket.SOL_SOCKET, socket.SO_SNDBUF, 4 << 20)
        self.table, self.rate, self.k, self.block = table_id, float(rate), k, block
        self.index = 0
        self.sent = 0

    def send(self, seq0: int, accel: np.ndarray, angles: np.ndarray) -> None:
        n = accel.shape[0]
        for s in range(0, n, self.block):
            m = min(self.block, n - s)
            seq = np.arange(seq0 + s, seq0 + s + m, dtype="<i8")
            msg = {"v": 1, "table": self.table, "block": self.index, "seq0": int(seq[0]),
                   "t0": float(seq[0]) / self.rate, "rate": self.rate, "n": m, "k": self.k,
                   "frame": "body", "order": "xyz", "units": "g", "dtype": "<f8",
                   "recv_ns": time.monotonic_ns(), "sent_ns": time.monotonic_ns(),
                   "seq": seq.tobytes(), "t": (seq / self.rate).astype("<f8").tobytes(),
                   "status": np.zeros(m, "<u2").tobytes(),
                   "angles": np.ascontiguousarray(angles[s:s + m], "<f8").tobytes(),
                   "data": np.ascontiguousarray(accel[s:s + m], "<f8").tobytes()}
            self.sock.sendto(msgpack.packb(msg, use_bin_type=True), self.addr)
            self.index += 1
            self.sent += m

    def close(self) -> None:
        self.sock.close()


class PlantAcquisition(HardwareAcquisition):
    """Rattlesnake's acquisition of the rocking table (in place of hardware 5)."""

    def __init__(self, hardware_file: str, queue: mp.queues.Queue) -> None:
        self.config = PlantConfig.load(hardware_file)
        self.queue = queue
        self.table: RockingTable | None = None
        self.recorder = Recorder(self.config.record)
        self.streamer: Streamer | None = None
        self.rng = np.random.default_rng(self.config.seed)
        self.seq = 0            # the table's sample counter: never goes back
        self.segment = 0        # +1 at every start (Rattlesnake restarts between phases)
        self.drive_buffer = np.zeros((0, 0))

    def set_up_data_acquisition_parameters_and_channels(self, test_data: Any,
                                                        channel_data: list) -> None:
        self.rate = float(test_data.sample_rate)
        self.read_size = int(test_data.samples_per_read)
        if int(test_data.output_oversample) != 1:
            raise ValueError("the rocking table integrates at the sample rate: set the "
                             "integration oversample to 1")
        self.frame_time = self.read_size / self.rate
        self.delay = int(test_data.samples_per_write)
        drive = 0
        self.rows: list[tuple[str, int, int, float]] = []
        for ch in channel_data:
            fb = ch.feedback_device is not None and str(ch.feedback_device).strip() != ""
            self.rows.append(channel_signal(ch, drive if fb else None))
            drive += fb
        self.n_drives = drive
        self.table = RockingTable(self.config.table_spec(), self.rate)
        if drive != self.table.spec.drives:
            raise ValueError(f"the rocking table has {self.table.spec.drives} drives, the "
                             f"channel table {drive} drive feedback channels")
        self.drive_buffer = np.zeros((0, drive))
        if self.config.stream:
            self.streamer = Streamer(self.config.stream, self.config.table_id, self.rate,
                                     len(self.table.positions), self.config.block_size)

    def start(self) -> None:
        # the table goes on from where it was (no reset: its attitude and motion stay
        # continuous through Rattlesnake's stops and starts, as a real table's do, and the
        # sample counter goes on); only the drives queued are dropped
        assert self.table is not None
        self.drive_buffer = np.zeros((0, self.n_drives))
        self.segment += 1
        self.next_time = time.monotonic()

    def get_acquisition_delay(self) -> int:
        return self.delay

    def _drives(self) -> np.ndarray:
        while self.drive_buffer.shape[0] < self.read_size:
            try:
                d = self.queue.get(timeout=self.frame_time)
            except pyqueue.Empty:  # the output stopped: the actuators hold zero
                d = np.zeros((self.n_drives, self.read_size))
            self.drive_buffer = np.concatenate((self.drive_buffer, np.asarray(d).T))
        u, self.drive_buffer = (self.drive_buffer[:self.read_size],
                                self.drive_buffer[self.read_size:])
        return u

    def frame(self, u: np.ndarray) -> tuple[np.ndarray, Truth, np.ndarray, np.ndarray]:
        """One frame of the plant: (channels × samples, truth, sensors (N, K, 3), seq)."""
        assert self.table is not None
        truth, sens = self.table.step(u)
        n = u.shape[0]
        if self.config.noise_g > 0:
            sens = sens + self.rng.normal(0.0, self.config.noise_g, sens.shape)
        seq = np.arange(self.seq, self.seq + n)
        self.seq += n
        deg = np.degrees(truth.angles)
        out = np.zeros((len(self.rows), n))
        for i, (kind, idx, axis, sign) in enumerate(self.rows):
            if kind == "accel":
                out[i] = sign * sens[:, idx, axis]
            elif kind == "attitude":
                out[i] = sign * deg[:, axis]
            elif kind == "drive":
                out[i] = u[:, idx]
        return out, truth, sens, seq

    def read(self) -> np.ndarray:
        u = self._drives()
        out, truth, sens, seq = self.frame(u)
        if self.streamer is not None:
            self.streamer.send(int(seq[0]), sens, truth.angles)
        self.recorder.add(seq=seq, segment=np.full(len(seq), self.segment), drives=u,
                          accel=truth.accel, angles=truth.angles, omega_b=truth.omega_b,
                          alpha_w=truth.alpha_w, sensors=sens)
        self._pace()
        return out

    def _pace(self) -> None:
        if self.config.realtime > 0:
            self.next_time += self.frame_time / self.config.realtime
            left = self.next_time - time.monotonic()
            if left > 0:
                time.sleep(left)
            else:
                self.next_time = time.monotonic()

    def read_remaining(self) -> np.ndarray:
        return np.zeros((len(self.rows), 0))

    def stop(self) -> None:
        self.recorder.save()

    def close(self) -> None:
        self.recorder.save()
        if self.streamer is not None:
            self.streamer.close()


class PlantOutput(HardwareOutput):
    """Rattlesnake's output to the rocking table: the drives go to the acquisition."""

    def __init__(self, queue: mp.queues.Queue) -> None:
        self.queue = queue

    def set_up_data_output_parameters_and_channels(self, test_data: Any,
                                                   channel_data: list) -> None:
        self.frame_time = float(test_data.samples_per_write) / float(test_data.sample_rate)

    def start(self) -> None:
        pass

    def write(self, data: np.ndarray) -> None:
        self.queue.put(np.array(data, copy=True))

    def stop(self) -> None:
        with contextlib.suppress(Exception):
            while True:
                self.queue.get_nowait()

    def close(self) -> None:
        pass

    def ready_for_new_output(self) -> bool:
        # Rattlesnake's output loop asks again at once when this is False: wait a little
        # for the acquisition to take the frame, so that loop does not spin a core
        if self.queue.empty():
            return True
        time.sleep(min(0.005, self.frame_time / 8))
        return self.queue.empty()
