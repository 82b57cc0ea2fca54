"""Loopback hardware-in-the-loop bench (``quatd bench hil``) and the demo (``quatd demo``).

This process is the simulated controller: it streams the simulator's body-frame readings
and attitude at real-time pace over a real transport to a real ``quatd run`` process, and
receives the corrected blocks back.  For each round it measures

* latency per block: the *sending* of the block's last sample → the *receipt* of the last
  frame of its corrected block (kernel receive timestamps where the transport gives them),
  so block fill time — the block size's cost, not quatd's — is excluded.  The sending is
  timed after this controller has encoded the frame or datagram, just before it goes to
  the socket: the controller's own encoding is neither quatd's cost nor the relay's;
* loss (samples sent − samples received back), error against the simulator's truth, and the
  distortion the uncorrected readings would have had;
* CPU of the daemon process (``/proc/PID/stat``) over the streaming window.

The floor is measured in the same run: ``quatd.bench.relay`` over the same transport, collecting
blocks of N frames and sending them back unchanged.  quatd and the relay run in R alternating
rounds, each a fresh process, and the ratios are medians over rounds (this machine's noise
swings one run's p99 by up to 10×).

Transports: ``can`` (CAN FD over python-can's udp_multicast on loopback, the shipped
``config/can_fd.toml`` layout, K ≤ 4), ``udp`` (msgpack block datagrams on 127.0.0.1) and
``modbus`` (Modbus TCP on 127.0.0.1: the controller's register map is served by this
process, quatd polls it as a client, ``config/modbus_tcp.toml``).  For Modbus the relay
output is the input slot's registers copied back, so its values are not checked.
"""

from __future__ import annotations

import contextlib
import gc
import json
import math
import os
import shutil
import signal
import socket
import subprocess
import sys
import tempfile
import time
from dataclasses import dataclass, field
from importlib import resources
from pathlib import Path

import numpy as np

from quatd.rotation import compiled
from quatd.stream.assembler import SeqUnwrapper
from quatd.stream.config import validate

ROOT = Path.cwd()
CONFIG_DIR = Path(str(resources.files("quatd.examples")))
CLK_TCK = os.sysconf("SC_CLK_TCK")


@dataclass
class Settings:
    transport: str = "can"
    rate: float = 4096.0
    sensors: int = 4
    block: int = 8
    seconds: float = 20.0
    rounds: int = 3
    rotation_deg: float = 12.0
    with_relay: bool = True
    progress: bool = False
    #: pin the controller (this process) and the process under test (quatd or the relay)
    #: to separate CPUs, as a real installation pins the daemon (``daemon.cpu_affinity``)
    pin: bool = True
    #: the daemon woken by every frame (``daemon.coalesce_wakeups = false``; a CAN source
    #: takes one frame per read, ``burst = 1``): lower latency for more CPU
    wake_per_frame: bool = False


def daemon_section(st: Settings, tmp: Path) -> str:
    """The ``[daemon]`` table of a bench configuration."""
    text = f'\n[daemon]\ncontrol_socket = "{tmp / "ctl.sock"}"\n'
    return text + ("coalesce_wakeups = false\n" if st.wake_per_frame else "")


def pinning(st: Settings) -> tuple[set[int], set[int]] | None:
    """(controller CPUs, daemon / relay CPUs), or None when not pinned (fewer than 2 CPUs)."""
    cpus = sorted(os.sched_getaffinity(0))
    if not st.pin or len(cpus) < 2:
        return None
    return {cpus[0]}, {cpus[1]}


@dataclass
class RoundResult:
    kind: str
    sent: int
    received: int
    latency_us: np.ndarray
    cpu_percent: float
    max_error: float = math.nan
    world: dict[int, np.ndarray] = field(default_factory=dict, repr=False)
    #: stream time (s) of each latency figure's block
    latency_t: np.ndarray = field(default_factory=lambda: np.zeros(0), repr=False)
    #: how late (µs) the controller sent each timed block's last sample against its
    #: schedule: a late controller sends a burst, which queues in any receiver
    send_late_us: np.ndarray = field(default_factory=lambda: np.zeros(0), repr=False)

    def summary(self) -> dict:
        return {"kind": self.kind, "samples_sent": self.sent, "samples_received": self.received,
                "samples_lost": self.sent - self.received, "blocks_timed": len(self.latency_us),
                "latency_us": pooled([self.latency_us]),
                "cpu_percent": self.cpu_percent, "max_error": self.max_error}


def cpu_seconds(pid: int) -> float:
    fields = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
    return (int(fields[11]) + int(fields[12])) / CLK_TCK  # utime + stime


def free_port(kind: int = socket.SOCK_DGRAM) -> int:
    with socket.socket(socket.AF_INET, kind) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def ensure_multicast_route(group: str) -> None:
    """CAN over udp_multicast must stay on loopback (DESIGN §6)."""
    out = subprocess.run(["ip", "route", "get", group], capture_output=True, text=True)
    if " dev lo " in out.stdout:
        return
    r = subprocess.run(["ip", "route", "add", "239.0.0.0/8", "dev", "lo", "src",
                        "127.0.0.1"], capture_output=True, text=True)
    if r.returncode != 0:
        raise SystemExit("bench: multicast is not routed to loopback and the route cannot be "
                         f"added ({r.stderr.strip()}); as root: ip route add 239.0.0.0/8 "
                         "dev lo src 127.0.0.1")


def can_fd_config(group: str, port: int) -> str:
    """The shipped ``config/can_fd.toml`` on multicast ``group:port``, DBC path absolute."""
    text = (CONFIG_DIR / "can_fd.toml").read_text()
    text = text.replace('channel = "239.74.163.2", port = 43113',
                        f'channel = "{group}", port = {port}')
    return text.replace('dbc = "table_fd.dbc"', f'dbc = "{CONFIG_DIR / "table_fd.dbc"}"')


# --- transports (the controller's side) ------------------------------------------------


class CanTransport:
    """CAN FD over udp_multicast with the shipped ACC_FD / WORLD_FD layout."""

    RELAY_ID = 0x300

    def __init__(self, st: Settings, tmp: Path) -> None:
        import can

        if st.sensors > 4:
            raise SystemExit("bench: the shipped CAN FD layout carries at most 4 sensors")
        self.st = st
        self.group = f"239.74.163.{20 + os.getpid() % 200}"
        self.port = free_port()
        ensure_multicast_route(self.group)
        text = can_fd_config(self.group, self.port)
        text = text.replace("block_size = 8", f"block_size = {st.block}")
        text = text.replace("sample_rate_hz = 4096", f"sample_rate_hz = {st.rate:g}")
        text = text.replace("sensors = 4", f"sensors = {st.sensors}")
        if st.wake_per_frame:  # the source's first seq_bits: one frame per read
            text = text.replace("seq_bits = 16\n", "seq_bits = 16\nburst = 1\n", 1)
        for k in range(st.sensors, 4):  # drop the signals of absent sensors
            text = "\n".join(ln for ln in text.splitlines()
                             if not ln.startswith((f"S{k}_", f"W{k}_")))
        text += daemon_section(st, tmp)
        self.config = tmp / "quatd.toml"
        self.config.write_text(text)
        import tomllib

        cfg, opts = validate(tomllib.loads(text))
        self.table = cfg.table
        from quatd.drivers.can.driver import CanReadingsSender, compile_layouts

        bus = {"interface": "udp_multicast", "channel": self.group, "port": self.port,
               "fd": True}
        self.rx = can.Bus(**bus)
        from quatd.drivers.can import kernel_filter as can_filter
        from quatd.wire.netaddr import set_rcvbuf

        self.out_layout = compile_layouts(opts[("sink", 0)], st.sensors, "out")[0][0]
        sock = can_filter.bus_socket(self.rx)
        set_rcvbuf(sock, 16 << 20)
        can_filter.attach(sock, [self.out_layout.frame_id, self.RELAY_ID])
        tx = can.Bus(**bus)
        can_filter.attach(can_filter.bus_socket(tx), None)  # never read
        self.sender = CanReadingsSender(opts[("source", 0)], cfg.table, bus=tx)
        self.in_id = self.sender.layouts[0].frame_id
        self.bits = np.zeros(1, np.uint64)
        self.unwrap = SeqUnwrapper(16)
        from quatd.drivers.can import codec as cc

        # compile before streaming: a late first send would make a burst
        for lay in (*self.sender.layouts, self.out_layout):
            self.sender.encoder.encode(lay, 1)
            cc.decode(lay.payloads, 1, lay.length, lay.sigs, self.bits, lay.values)
        lay = self.out_layout
        self.decode = compiled.bind(cc.decode, lay.payloads, 1, lay.length, lay.sigs,
                                    self.bits, lay.values)
        from quatd.drivers.can import mcast as can_mcast

        rx_fast = can_mcast.reader(self.rx)
        if rx_fast is None:
            raise SystemExit("bench: the CAN controller needs python-can's udp_multicast")
        self.rx_fast = rx_fast

    def daemon_cmd(self) -> list[str]:
        return [sys.executable, "-m", "quatd.cli", "run", "--config", str(self.config)]

    def relay_cmd(self) -> list[str]:
        return [sys.executable, "-m", "quatd.bench.relay", "can", "--channel", self.group,
                "--port", str(self.port), "--block", str(self.st.block), "--in-id",
                hex(self.in_id), "--out-id", hex(self.RELAY_ID)]

    def reset(self) -> None:
        self.unwrap = SeqUnwrapper(16)
        self.sender.pending = {k: 0 for k in self.sender.pending}

    def send(self, s: int, body: np.ndarray, angles: np.ndarray) -> float:
        """Send sample ``s``; returns the wall-clock time of sending (after encoding)."""
        self.sender.sample(s, s / self.st.rate, body, float(angles[0]), float(angles[1]),
                           float(angles[2]))
        return self.sender.sent_at

    def poll(self, timeout: float, sink: list) -> None:
        """Receive outputs for up to ``timeout`` s: (seq, receive time, world (K,3) | None).

        Read on the bus's socket (``quatd.drivers.can.mcast``, kernel receive timestamps), as the
        daemon and the relay do: python-can's per-frame cost here made this controller fall
        behind its schedule at 16384 Hz, which then showed up as the daemon's latency."""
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
                sink.append((seq, msg.timestamp, row[:k3].reshape(-1, 3).copy()))
            elif aid == self.RELAY_ID:
                seq = self.unwrap(int.from_bytes(msg.data[0:2], "little"))
                sink.append((seq, msg.timestamp, None))
            msg = recv(0.0)

    def close(self) -> None:
        self.rx.shutdown()
        self.sender.close()


class UdpTransport:
    """msgpack block datagrams on 127.0.0.1: body blocks in, world blocks out."""

    def __init__(self, st: Settings, tmp: Path) -> None:
        from quatd.stream.block import Block
        from quatd.wire.client import Subscriber
        from quatd.wire.schema import Encoder

        self.st = st
        self.sub = Subscriber("127.0.0.1:0", rcvbuf=16 << 20)
        self.out_addr = self.sub.address
        self.in_port = free_port()
        text = f"""
[table]
id = "hil-udp"
sensors = {st.sensors}
sample_rate_hz = {st.rate:g}
block_size = {st.block}
{daemon_section(st, tmp)}
[[source]]
driver = "udp"
address = "127.0.0.1:{self.in_port}"
rcvbuf = 16777216

[[sink]]
driver = "udp"
address = "{self.out_addr}"
"""
        self.config = tmp / "quatd.toml"
        self.config.write_text(text)
        validate(__import__("tomllib").loads(text))  # fail early on a bad generated config
        self.block = Block(st.block, st.sensors)
        self.encoder = Encoder("hil", st.rate, "xyz", "g", st.sensors, "float64", frame="body",
                               with_angles=True)
        self.tx = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.tx.connect(("127.0.0.1", self.in_port))

    def daemon_cmd(self) -> list[str]:
        return [sys.executable, "-m", "quatd.cli", "run", "--config", str(self.config)]

    def relay_cmd(self) -> list[str]:
        return [sys.executable, "-m", "quatd.bench.relay", "udp", "--listen",
                f"127.0.0.1:{self.in_port}", "--to", self.out_addr]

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
        import select

        from quatd.wire.schema import WireError, decode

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
            for i, seq in enumerate(msg.seq):
                sink.append((int(seq), t, msg.data[i].copy() if world else None))

    def close(self) -> None:
        self.sub.close()
        self.tx.close()


class ModbusTransport:
    """Modbus TCP: this process serves the controller's register map (input and output
    rings, ``quatd.drivers.modbus.controller``); quatd polls it as a client and writes results
    back."""

    def __init__(self, st: Settings, tmp: Path) -> None:
        from quatd.drivers.modbus.controller import INPUT, OUTPUT, ModbusController
        from quatd.drivers.modbus.driver import map_size

        self.st = st
        # rings of at least 4 blocks: a reader can then always read a block before the
        # writer comes round (with a ring of one block the oldest slot is never safe)
        slots = max(INPUT.slots, 4 * st.block)
        self.inp = INPUT.model_copy(update={"slots": slots})
        at = max(OUTPUT.counter_address, map_size(self.inp, st.sensors, "in"))
        self.out = OUTPUT.model_copy(update={"slots": slots, "counter_address": at,
                                             "data_address": at + 2})
        if map_size(self.out, st.sensors, "out") > 65536:
            raise SystemExit(f"bench: Modbus rings of {slots} slots do not fit the map")
        self.ctl = ModbusController(st.sensors, st.rate, inputs=self.inp, outputs=self.out)
        self.ctl.open()
        text = (CONFIG_DIR / "modbus_tcp.toml").read_text()
        text = text.replace("slots = 64", f"slots = {slots}")
        # this controller publishes a block of samples, then its counter
        text = text.replace("write_ahead = 8", f"write_ahead = {st.block}")
        text = text.replace("counter_address = 4000", f"counter_address = {at}")
        text = text.replace("data_address = 4002", f"data_address = {at + 2}")
        text = text.replace("port = 5020", f"port = {self.ctl.port}")
        text = text.replace("sample_rate_hz = 1024", f"sample_rate_hz = {st.rate:g}")
        text = text.replace("block_size = 8", f"block_size = {st.block}")
        text = text.replace("sensors = 4", f"sensors = {st.sensors}")
        text += daemon_section(st, tmp)
        self.config = tmp / "quatd.toml"
        self.config.write_text(text)
        validate(__import__("tomllib").loads(text))
        self.pending: list[int] = []
        self.body = np.zeros((st.block, st.sensors, 3))
        self.angles = np.zeros((st.block, 3))

    def daemon_cmd(self) -> list[str]:
        return [sys.executable, "-m", "quatd.cli", "run", "--config", str(self.config)]

    def relay_cmd(self) -> list[str]:
        return [sys.executable, "-m", "quatd.bench.relay", "modbus", "--port", str(self.ctl.port),
                "--sensors", str(self.st.sensors), "--rate", f"{self.st.rate:g}",
                "--slots", str(self.inp.slots), "--out-slots", str(self.out.slots),
                "--out-address", str(self.out.counter_address)]

    def reset(self) -> None:
        from quatd.drivers.modbus.driver import Counter

        self.pending.clear()
        self.ctl.read_upto = 0
        self.ctl.written = 0
        for m in (self.inp, self.out):  # counters back to 0 for the new round
            self.ctl.io.write(m.counter_address, Counter(m).encode(0))

    def send(self, s: int, body: np.ndarray, angles: np.ndarray) -> float:
        j = len(self.pending)
        self.body[j] = body
        self.angles[j] = angles
        self.pending.append(s)
        if len(self.pending) < self.st.block:
            return math.nan
        t = time.time()  # a controller publishes a block of samples at a time
        self.ctl.push(np.array(self.pending), self.body, self.angles)
        self.pending.clear()
        return t

    def poll(self, timeout: float, sink: list) -> None:
        time.sleep(max(0.0, min(timeout, 0.0005)))
        seq, _, world = self.ctl.pull()
        t = time.time()
        for i, s in enumerate(seq):
            sink.append((int(s), t, world[i].copy()))

    def close(self) -> None:
        self.ctl.close()


TRANSPORTS = {"can": CanTransport, "udp": UdpTransport, "modbus": ModbusTransport}


# --- one round ---------------------------------------------------------------------------


def start_process(cmd: list[str], tmp: Path, kind: str,
                  cpus: set[int] | None = None) -> subprocess.Popen:
    """Start the daemon (ready = sd_notify READY=1) or the relay (ready = a line on stdout),
    on ``cpus`` if given."""
    env = dict(os.environ)
    notify = None
    if kind == "quatd":
        notify = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM)
        path = tmp / "notify.sock"
        with contextlib.suppress(FileNotFoundError):
            path.unlink()
        notify.bind(str(path))
        notify.settimeout(0.5)
        env["NOTIFY_SOCKET"] = str(path)
    # a file, never a pipe: a full pipe would stall the child; closed by run_round
    log = open(tmp / f"{kind}.log", "w+")  # noqa: SIM115
    pin = None if cpus is None else (lambda: os.sched_setaffinity(0, cpus))
    proc = subprocess.Popen(cmd, env=env, stdout=subprocess.PIPE if kind == "relay"
                            else log, stderr=log, text=True, preexec_fn=pin)
    proc.log = log  # type: ignore[attr-defined]
    deadline = time.monotonic() + 120
    try:
        if notify is not None:
            while time.monotonic() < deadline:
                if proc.poll() is not None:
                    raise SystemExit(f"bench: quatd exited during start-up:\n{_log(proc)}")
                try:
                    if b"READY=1" in notify.recv(4096):
                        return proc
                except TimeoutError:
                    continue
        else:
            line = proc.stdout.readline()
            if line.strip() == "ready":
                return proc
        proc.kill()
        raise SystemExit(f"bench: {kind} did not become ready:\n{_log(proc)}")
    finally:
        if notify is not None:
            notify.close()


def _log(proc: subprocess.Popen) -> str:
    proc.log.seek(0)  # type: ignore[attr-defined]
    return proc.log.read()  # type: ignore[attr-defined]


def run_round(kind: str, st: Settings, tr, tmp: Path, truth: dict, on_progress=None,
              monitor=None) -> RoundResult:
    """One round against a fresh process; ``monitor(pid, elapsed_s)`` is called each second."""
    pins = pinning(st)
    proc = start_process(tr.daemon_cmd() if kind == "quatd" else tr.relay_cmd(), tmp, kind,
                         None if pins is None else pins[1])
    mine = os.sched_getaffinity(0)
    if pins is not None:
        os.sched_setaffinity(0, pins[0])
    tr.reset()
    n = int(st.seconds * st.rate)
    body, angles = truth["body"], truth["angles"]
    sent_at = np.full(n, np.nan)
    got: list = []
    # this process is the controller: a collection of its growing result lists would stall
    # its sending and show up as a burst the daemon must queue, so no GC while streaming
    gc.collect()
    gc.disable()
    try:
        time.sleep(0.2)
        cpu0, wall0 = cpu_seconds(proc.pid), time.monotonic()
        t0 = time.perf_counter()
        start_wall = time.time() - (time.perf_counter() - t0)  # the schedule's start
        next_progress = t0 + 1.0
        i = 0
        while i < n:
            due = t0 + i / st.rate
            now = time.perf_counter()
            if now < due:
                tr.poll(due - now, got)
                continue
            sent_at[i] = tr.send(i, body[i], angles[i])  # NaN while a datagram fills
            i += 1
            if now >= next_progress:
                next_progress = now + 1.0
                if on_progress is not None:
                    on_progress(i, now - t0, got)
                if monitor is not None:
                    monitor(proc.pid, now - t0)
        end = time.monotonic() + 2.0
        while time.monotonic() < end:
            before = len(got)
            tr.poll(0.1, got)
            if len(got) == before and _received(got) >= n:
                break
        cpu = (cpu_seconds(proc.pid) - cpu0) / (time.monotonic() - wall0) * 100.0
    finally:
        gc.enable()
        os.sched_setaffinity(0, mine)
        proc.send_signal(signal.SIGTERM)
        try:
            proc.communicate(timeout=10)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.communicate()
        proc.log.close()  # type: ignore[attr-defined]
    recv_at = np.full(n, np.nan)
    world: dict[int, np.ndarray] = {}
    for seq, t, w in got:
        if 0 <= seq < n and math.isnan(recv_at[seq]):
            recv_at[seq] = t
            if w is not None:
                world[seq] = w
    last = np.arange(st.block - 1, n, st.block)  # each block's last sample
    lat = (recv_at[last] - sent_at[last]) * 1e6
    timed = np.isfinite(lat)
    late = (sent_at[last] - start_wall - last / st.rate) * 1e6  # against the schedule
    res = RoundResult(kind, n, int(np.sum(np.isfinite(recv_at))), lat[timed], cpu,
                      world=world, latency_t=last[timed] / st.rate, send_late_us=late[timed])
    if world:
        seqs = np.fromiter(world, dtype=np.int64)
        w = np.stack([world[s] for s in seqs])
        res.max_error = float(np.max(np.abs(w - truth["world"][seqs])))
    return res


def _received(got: list) -> int:
    return len({g[0] for g in got})


# --- the bench -------------------------------------------------------------------------


def hil(st: Settings, json_path: Path | None = None, report: Path | None = None) -> dict:
    from quatd.drivers.sim.source import SimSource

    tmp = Path(tempfile.mkdtemp(prefix="quatd-hil-"))
    try:
        tr = TRANSPORTS[st.transport](st, tmp)
        cfg, opts = validate({"table": {"sensors": st.sensors, "sample_rate_hz": st.rate},
                              "source": [{"driver": "sim", "profile": "seismic",
                                          "rotation_deg": st.rotation_deg,
                                          "period_s": max(st.seconds, 4.0)}],
                              "sink": [{"driver": "memory"}]})
        sim = SimSource(opts[("source", 0)], cfg.table)
        n = int(st.seconds * st.rate)
        truth = sim.truth(np.arange(n))
        rounds: list[RoundResult] = []
        progress = _printer(st, truth) if st.progress else None
        try:
            for _ in range(st.rounds):
                rounds.append(run_round("quatd", st, tr, tmp, truth, progress))
                if progress:
                    print()
                if st.with_relay:
                    rounds.append(run_round("relay", st, tr, tmp, truth))
        finally:
            tr.close()
        result = summarise(st, rounds, truth)
        if json_path is not None:
            json_path.parent.mkdir(parents=True, exist_ok=True)
            json_path.write_text(json.dumps(result, indent=2))
        if report is not None:
            result["report"] = write_report(report, st, rounds, truth)
        return result
    finally:
        shutil.rmtree(tmp, ignore_errors=True)


def pooled(arrays: list[np.ndarray]) -> dict:
    """p50 / p99 / p99.9 / max of ``arrays`` concatenated (NaN for none)."""
    v = np.concatenate(arrays) if arrays else np.zeros(0)
    if not len(v):
        return {"p50": math.nan, "p99": math.nan, "p999": math.nan, "max": math.nan}
    return {"p50": float(np.percentile(v, 50)), "p99": float(np.percentile(v, 99)),
            "p999": float(np.percentile(v, 99.9)), "max": float(v.max())}


def summarise(st: Settings, rounds: list[RoundResult], truth: dict) -> dict:
    q = [r for r in rounds if r.kind == "quatd"]
    rl = [r for r in rounds if r.kind == "relay"]

    def ratio(p: int) -> float:
        pairs = [np.percentile(a.latency_us, p) / np.percentile(b.latency_us, p)
                 for a, b in zip(q, rl, strict=False) if len(a.latency_us) and len(b.latency_us)]
        return float(np.median(pairs)) if pairs else math.nan

    return {
        "transport": st.transport, "sample_rate_hz": st.rate, "block_size": st.block,
        "wake_per_frame": st.wake_per_frame,
        "sensors": st.sensors, "seconds": st.seconds, "rounds": st.rounds,
        "samples_sent": sum(r.sent for r in q), "samples_received": sum(r.received for r in q),
        "samples_lost": sum(r.sent - r.received for r in q),
        "latency_us": pooled([r.latency_us for r in q]),
        "relay_latency_us": pooled([r.latency_us for r in rl]),
        "latency_ratio_p50": ratio(50), "latency_ratio_p99": ratio(99),
        "max_error": float(np.nanmax([r.max_error for r in q])) if q else math.nan,
        "max_distortion": float(np.max(np.abs(truth["body"] - truth["world"]))),
        "cpu_percent": float(np.median([r.cpu_percent for r in q])) if q else math.nan,
        "relay_cpu_percent": float(np.median([r.cpu_percent for r in rl])) if rl else math.nan,
        "relay_samples_lost": sum(r.sent - r.received for r in rl),
        # a controller that falls behind its schedule sends bursts: whatever then queues in
        # the daemon is the bench's limit, not the daemon's (late = sent − scheduled, µs)
        "controller_late_us": pooled([r.send_late_us for r in q]),
        "per_round": [r.summary() for r in rounds],
        "machine": {"cpus": os.cpu_count(), "python": sys.version.split()[0],
                    "platform": sys.platform},
        "pinned": None if (pins := pinning(st)) is None else {
            "controller": sorted(pins[0]), "daemon": sorted(pins[1])},
    }


def _printer(st: Settings, truth: dict):
    def show(i: int, elapsed: float, got: list) -> None:
        err = 0.0
        for seq, _, w in got[-256:]:
            if w is not None and seq < len(truth["world"]):
                err = max(err, float(np.max(np.abs(w - truth["world"][seq]))))
        print(f"\r  {elapsed:5.1f} s  {i:7d} samples sent  {_received(got):7d} corrected  "
              f"{i / max(elapsed, 1e-9):6.0f} /s  max error {err:.1e}", end="", flush=True)

    return show


def write_report(path: Path, st: Settings, rounds: list[RoundResult], truth: dict) -> str:
    """PNG: truth vs distorted vs corrected on world x of sensor 0; latency histograms."""
    try:
        import matplotlib

        matplotlib.use("Agg")
        import matplotlib.pyplot as plt
    except ImportError:
        return "matplotlib not installed (pip install 'quatd[report]'): no report"
    q = next((r for r in rounds if r.kind == "quatd" and r.world), None)
    fig, (ax1, ax2) = plt.subplots(2, 1, figsize=(10, 7))
    n = len(truth["world"])
    t = np.arange(n) / st.rate
    ax1.plot(t, truth["body"][:, 0, 0], color="tab:red", lw=0.8, label="uncorrected (body x)")
    ax1.plot(t, truth["world"][:, 0, 0], color="black", lw=1.6, label="truth (world x)")
    if q is not None:
        seqs = np.array(sorted(q.world))
        ax1.plot(seqs / st.rate, [q.world[s][0, 0] for s in seqs], color="tab:green",
                 lw=0.8, ls="--", label="quatd (world x)")
    ax1.set_xlabel("time (s)")
    ax1.set_ylabel(f"acceleration ({'g'})")
    ax1.set_title(f"sensor 0, world x: {st.transport}, {st.rate:g} Hz, block {st.block}")
    ax1.legend(loc="upper right", fontsize=8)
    bins = np.geomspace(10, 1e5, 80)
    for kind, color in (("quatd", "tab:blue"), ("relay", "tab:gray")):
        lat = [r.latency_us for r in rounds if r.kind == kind]
        if lat:
            ax2.hist(np.concatenate(lat), bins=bins, alpha=0.6, color=color, label=kind)
    ax2.set_xscale("log")
    ax2.set_xlabel("block latency, last sample sent → last corrected frame received (µs)")
    ax2.set_ylabel("blocks")
    ax2.legend()
    fig.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return str(path)


def print_summary(res: dict) -> None:
    lat, rl = res["latency_us"], res["relay_latency_us"]
    print(f"transport {res['transport']}: {res['sample_rate_hz']:g} Hz, K = {res['sensors']}, "
          f"block {res['block_size']}, {res['rounds']} round(s) of {res['seconds']:g} s")
    print(f"  samples  sent {res['samples_sent']}  received {res['samples_received']}  "
          f"lost {res['samples_lost']}")
    print(f"  accuracy max error {res['max_error']:.2e}  (uncorrected distortion "
          f"{res['max_distortion']:.3f})")
    print(f"  latency  quatd p50 {lat['p50']:.0f} µs  p99 {lat['p99']:.0f} µs   "
          f"relay p50 {rl['p50']:.0f} µs  p99 {rl['p99']:.0f} µs   ratio p50 "
          f"{res['latency_ratio_p50']:.2f}  p99 {res['latency_ratio_p99']:.2f}")
    print(f"  cpu      quatd {res['cpu_percent']:.1f} %  relay {res['relay_cpu_percent']:.1f} %")


def demo(seconds: float = 8.0) -> int:
    """``make demo``: simulator + daemon over loopback UDP, live progress, summary, report."""
    print("quatd demo: a simulated 6-DOF table (seismic-like motion, ±12° roll / pitch / yaw)")
    print("streams 4 accelerometers at 4096 Hz over loopback UDP to a real `quatd run`, which")
    print("rotates every sample into the world frame and sends it back.\n")
    st = Settings(transport="udp", rate=4096, sensors=4, block=8, seconds=seconds, rounds=1,
                  with_relay=True, progress=True)
    report = ROOT / "benchmarks" / "results" / "demo.png"
    res = hil(st, json_path=ROOT / "benchmarks" / "results" / "demo.json", report=report)
    print()
    print_summary(res)
    print(f"\nreport: {res.get('report')}")
    print("JSON:   benchmarks/results/demo.json")
    ok = res["samples_lost"] == 0 and res["max_error"] <= 1e-9
    print("result: every sample corrected to the simulator's truth" if ok else
          "result: LOSS OR ERROR — see the figures above")
    return 0 if ok else 1
