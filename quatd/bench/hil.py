"""Loopback hardware-in-the-loop bench (``quatd bench hil``).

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

The floor is measured in the same run: the transport's relay, collecting blocks of N frames
and sending them back unchanged.  quatd and the relay run in R alternating rounds, each a
fresh process, and the ratios are medians over rounds (this machine's noise swings one
run's p99 by up to 10×).

Each transport's side of it (the daemon's sections, the controller, the relay) is its bench
peer (``quatd.drivers.peer``), found by name: ``can`` (CAN FD over udp_multicast on
loopback, the shipped ``can_fd.toml`` layout, K ≤ 4), ``udp`` (block datagrams on 127.0.0.1)
and ``modbus`` (Modbus TCP on 127.0.0.1, the shipped ``modbus_tcp.toml``).  The daemon's
configuration is assembled as data, validated by the configuration models, and written as
TOML for ``quatd run``.
"""

from __future__ import annotations

import gc
import json
import math
import os
import shutil
import signal
import subprocess
import sys
import tempfile
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import tomli_w

from quatd.bench.process import cpu_seconds, pinning, start_process
from quatd.bench.report import pooled, printer, received, write_report
from quatd.drivers.peer import Peer, PeerSettings, find_peer
from quatd.stream.config import validate


@dataclass
class Settings:
    """What ``quatd bench hil`` runs (its flags)."""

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
    #: the rigid-body stage on, the sensors on a 1.5 m square (a ring for K ≠ 4) 0.5 m
    #: below the reference point, the simulator's motion rigid (rotations to 2 Hz);
    #: ``dof`` checked where it comes back
    rigid: bool = False
    #: drive the controller from this recording (or any file ``quatd correct`` reads)
    #: instead of the simulator; truth is its recorded ``world`` when it has one
    replay: str | None = None
    #: table keys the daemon runs with beside the bench's (a recording's order, mounting
    #: and gravity, so its recorded world is the truth of the same correction)
    table_extra: dict[str, Any] = field(default_factory=dict)


def positions(k: int) -> list[list[float]]:
    """Where the bench's sensors are with ``--rigid-body``, metres from the reference point:
    on the table top, a 1.5 m square for four (else evenly on a ring of 0.75 m), and the
    reference point (the specimen's centre, say) 0.5 m above their plane, so the sensors'
    plain average is not its motion."""
    if k == 4:
        return [[0.75, 0.75, -0.5], [-0.75, 0.75, -0.5], [-0.75, -0.75, -0.5],
                [0.75, -0.75, -0.5]]
    a = 2 * np.pi * np.arange(k) / k
    return np.stack([0.75 * np.cos(a), 0.75 * np.sin(a), np.full(k, -0.5)], axis=1).tolist()


def daemon_config(st: Settings, peer: Peer, tmp: Path) -> dict[str, Any]:
    """The daemon's whole configuration as data: the bench's table and daemon sections and
    the peer's sources and sinks; validated (``ConfigError`` if the peer's is wrong)."""
    sec = peer.sections()
    table = {"id": f"hil-{st.transport}", "sensors": st.sensors, "sample_rate_hz": st.rate,
             "block_size": st.block, **sec.get("table", {}), **st.table_extra}
    if st.rigid:
        table["position"] = positions(st.sensors)
    data: dict[str, Any] = {
        "table": table, **({"rigid_body": {"enabled": True}} if st.rigid else {}),
        "daemon": {"control_socket": str(tmp / "ctl.sock"),
                   **({"coalesce_wakeups": False} if st.wake_per_frame else {})},
        "source": sec["source"], "sink": sec["sink"]}
    validate(data)
    return data


def open_peer(st: Settings, tmp: Path) -> tuple[Peer, Path]:
    """The transport's peer and the daemon's configuration file written for it."""
    peer = find_peer(st.transport)(PeerSettings(st.rate, st.sensors, st.block,
                                                st.wake_per_frame, st.rigid), tmp)
    try:
        path = tmp / "quatd.toml"
        path.write_text(tomli_w.dumps(daemon_config(st, peer, tmp)))
    except Exception:
        peer.close()
        raise
    return peer, path


def daemon_cmd(config: Path) -> list[str]:
    return [sys.executable, "-m", "quatd.cli", "run", "--config", str(config)]


@dataclass
class RoundResult:
    kind: str
    sent: int
    received: int
    latency_us: np.ndarray
    cpu_percent: float
    max_error: float = math.nan
    #: the largest error of the ``dof`` that came back against the truth (NaN: none did):
    #: x, y, z in table units, rx, ry, rz in rad/s²
    dof_error: float = math.nan
    dof_angular_error: float = math.nan
    dof: dict[int, np.ndarray] = field(default_factory=dict, repr=False)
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
                "cpu_percent": self.cpu_percent, "max_error": self.max_error,
                "dof_max_error": self.dof_error,
                "dof_angular_max_error": self.dof_angular_error}


def run_round(kind: str, st: Settings, tr: Peer, config: Path, truth: dict,
              on_progress=None, monitor=None) -> RoundResult:
    """One round against a fresh process; ``monitor(pid, elapsed_s)`` is called each second."""
    pins = pinning(st.pin)
    proc = start_process(daemon_cmd(config) if kind == "quatd" else tr.relay_cmd(),
                         config.parent, kind, None if pins is None else pins[1])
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
            if len(got) == before and received(got) >= n:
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
    dof: dict[int, np.ndarray] = {}
    for seq, t, w, d in got:
        if 0 <= seq < n and math.isnan(recv_at[seq]):
            recv_at[seq] = t
            if w is not None:
                world[seq] = w
            if d is not None:
                dof[seq] = d
    last = np.arange(st.block - 1, n, st.block)  # each block's last sample
    lat = (recv_at[last] - sent_at[last]) * 1e6
    timed = np.isfinite(lat)
    late = (sent_at[last] - start_wall - last / st.rate) * 1e6  # against the schedule
    res = RoundResult(kind, n, int(np.sum(np.isfinite(recv_at))), lat[timed], cpu,
                      world=world, dof=dof, latency_t=last[timed] / st.rate,
                      send_late_us=late[timed])
    if world:
        seqs = np.fromiter(world, dtype=np.int64)
        w = np.stack([world[s] for s in seqs])
        res.max_error = float(np.max(np.abs(w - truth["world"][seqs])))
    if dof and "dof" in truth:
        seqs = np.fromiter(dof, dtype=np.int64)
        d = np.stack([dof[s] for s in seqs])
        err = np.abs(d - truth["dof"][seqs])
        res.dof_error = float(np.nanmax(err[:, :3]))
        res.dof_angular_error = float(np.nanmax(err[:, 3:]))
    return res


def hil(st: Settings, json_path: Path | None = None, report: Path | None = None) -> dict:
    from quatd.drivers.sim.source import SimSource

    tmp = Path(tempfile.mkdtemp(prefix="quatd-hil-"))
    recorded = replay_truth(st) if st.replay else None
    try:
        tr, config = open_peer(st, tmp)
        rigid = {"rigid": True, "rotation_f_high_hz": 2.0} if st.rigid else {}
        table = {"sensors": st.sensors, "sample_rate_hz": st.rate,
                 **({"position": positions(st.sensors)} if st.rigid else {})}
        cfg, opts = validate({"table": table,
                              "source": [{"driver": "sim", "profile": "seismic",
                                          "rotation_deg": st.rotation_deg,
                                          "period_s": max(st.seconds, 4.0), **rigid}],
                              "sink": [{"driver": "memory"}]})
        sim = SimSource(opts[("source", 0)], cfg.table)
        n = int(st.seconds * st.rate)
        truth = recorded if recorded is not None else sim.truth(np.arange(n))
        rounds: list[RoundResult] = []
        progress = printer(st, truth) if st.progress else None
        try:
            for _ in range(st.rounds):
                rounds.append(run_round("quatd", st, tr, config, truth, progress))
                if progress:
                    print()
                if st.with_relay:
                    rounds.append(run_round("relay", st, tr, config, truth))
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


def replay_truth(st: Settings) -> dict[str, np.ndarray]:
    """The controller's samples from ``st.replay`` (``body``, ``angles`` in radians, and
    ``world`` as recorded, else NaN: no truth); ``st`` takes the recording's sensors, rate,
    length and, for a quatd recording, its table's order, mounting and gravity."""
    import json

    from quatd.offline.correct import attitude_of
    from quatd.offline.formats import open_input

    ds = open_input(st.replay, default_units="rad", with_world=True)
    st.sensors = int(ds.sizes["sensor"])
    st.rate = float(ds.attrs.get("rate_hz", st.rate))
    if "table_config" in ds.attrs:
        tc = json.loads(ds.attrs["table_config"])
        st.table_extra = {k: tc[k] for k in ("order", "gravity", "units") if k in tc}
        if tc.get("mount"):  # as TOML has it: no null keys
            st.table_extra["mount"] = [{k: v for k, v in m.items() if v is not None}
                                       for m in tc["mount"]]
    n = min(int(ds.sizes["time"]), int(st.seconds * st.rate))
    st.seconds = n / st.rate
    part = ds.isel(time=slice(0, n))
    att, _ = attitude_of(part.drop_vars("quat", errors="ignore").assign_attrs(
        attitude="angles"))
    body = np.asarray(part["accel"].values, dtype=np.float64)
    world = (np.asarray(part["world"].values, dtype=np.float64) if "world" in part
             else np.full_like(body, np.nan))
    if "world" not in part:
        print(f"bench: {st.replay} has no world: no truth to compare with (errors NaN)")
    return {"body": body, "angles": np.asarray(att.values, dtype=np.float64),
            "world": world}


def _worst(values: list[float]) -> float:
    """The largest of ``values`` that are numbers (NaN when none is)."""
    finite = [v for v in values if np.isfinite(v)]
    return float(max(finite)) if finite else math.nan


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
        "rigid_body": st.rigid,
        "dof_max_error": _worst([r.dof_error for r in q]),
        "dof_angular_max_error": _worst([r.dof_angular_error for r in q]),
        "peak_angular_acceleration": float(np.abs(truth["dof"][:, 3:]).max())
        if "dof" in truth else math.nan,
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
        "pinned": None if (pins := pinning(st.pin)) is None else {
            "controller": sorted(pins[0]), "daemon": sorted(pins[1])},
    }
