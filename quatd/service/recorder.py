"""``quatd record`` and ``quatd replay``: the daemon run on a configuration changed for the job.

* ``record``: the configuration with a ``record`` sink added (a Zarr recording of every
  published sample); it says at the end whether every published sample was recorded, and
  exits ``EXIT_INCOMPLETE`` (3) when any was not (dropped or lost, each counted; so does
  ``replay`` with a record sink); with ``capture``, every CAN source's bus is also
  captured into a python-can log by a process of its own (``quatd.drivers.can.capture``)
  for as long as the daemon runs.
* ``replay`` of a recording or a file ``quatd correct`` reads: every source replaced by one
  ``replay`` source (``quatd.drivers.replay``); the daemon stops when it is played.
* ``replay`` of a python-can log: the configuration's CAN sources and sinks moved to a
  private udp_multicast group on loopback (nothing reaches the configured bus, a real one
  included), the other sources removed, and the log played onto that group by
  ``quatd.drivers.can.player`` once the daemon is ready; the frames are decoded by the
  configured DBC layouts as live.  The daemon stops once the player has finished and no
  sample has come in for a moment (the frames still queued are taken first).

Sinks stay as configured (give a configuration whose sinks are not the live control
loop's); ``record_out`` adds a record sink to either replay.
"""

from __future__ import annotations

import json
import logging
import os
import random
import signal
import subprocess
import sys
import threading
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

from quatd.drivers.record.sink import RecordSink
from quatd.service.daemon import Daemon
from quatd.service.notify import Notifier

log = logging.getLogger("quatd.service.recorder")

#: the suffixes of the python-can logs ``replay`` plays onto a bus (a ``.csv`` only with
#: python-can's own header: other CSV files are tables of samples)
CAN_LOGS = (".blf", ".asc", ".log", ".trc", ".mf4")
CAN_CSV_HEADER = "timestamp,arbitration_id,extended,remote,error,dlc,data"


def is_can_log(path: Path) -> bool:
    """True for a python-can log file (by suffix; a CSV by python-can's header)."""
    suffix = path.suffix.lower()
    if suffix == ".csv":
        with path.open(encoding="utf-8", errors="replace") as fh:
            return fh.readline().strip().replace(" ", "") == CAN_CSV_HEADER
    return suffix in CAN_LOGS
#: after the player's last frame, the replay stops once no sample has come in for this
#: long (the frames still in the socket are taken first), at most ``DRAIN_MAX_S`` later
QUIET_S = 0.3
DRAIN_MAX_S = 30.0


def record_sink(out: str, chunk: int | None = None, if_exists: str | None = None,
                queue_s: float | None = None, when_full: str | None = None
                ) -> dict[str, Any]:
    section: dict[str, Any] = {"driver": "record", "path": str(Path(out).resolve())}
    if queue_s:
        section["queue_s"] = queue_s
    if when_full:
        section["when_full"] = when_full
    if chunk:
        section["chunk"] = chunk
    if if_exists:
        section["if_exists"] = if_exists
    return section


def without_sinks(data: dict) -> dict:
    """The configuration without its sinks, under a table id of its own: a run that only
    records (``quatd doctor``) publishes nothing to the control loop and takes no running
    daemon's control socket."""
    table = data.get("table") if isinstance(data.get("table"), dict) else {}
    return {**data, "sink": [], "table": {**table, "id": f"{table.get('id', 'table')}-doctor"}}


def _with_sink(data: dict, section: dict | None) -> dict:
    if section is None:
        return data
    sinks = data.get("sink") if isinstance(data.get("sink"), list) else []
    return {**data, "sink": [*sinks, section]}


def record(config: str, out: str, seconds: float | None = None, chunk: int | None = None,
           if_exists: str | None = None, capture: str | None = None,
           only_record: bool = False, queue_s: float | None = None) -> int:
    """Run ``config`` with a record sink into ``out``; ``capture``: a python-can log of
    every CAN source's bus beside it (one file per source: ``-1``, ``-2`` before the
    suffix when there are several); ``only_record``: without the configuration's own sinks
    (``without_sinks``); ``queue_s``: the record sink's queue."""
    section = record_sink(out, chunk, if_exists, queue_s)
    captures: list[subprocess.Popen] = []
    if capture:
        buses = _can_buses(config)
        if not buses:
            log.error("--capture: %s has no CAN source to capture", config)
            return 2
        for i, bus in enumerate(buses):
            p = Path(capture)
            p = p if p.suffix else p.with_suffix(".blf")  # BLF unless the name says
            path = p if len(buses) == 1 else p.with_name(f"{p.stem}-{i + 1}{p.suffix}")
            captures.append(_start_capture(bus, str(path)))
    try:
        daemon = Daemon(config, amend=lambda d: _with_sink(
            without_sinks(d) if only_record else d, section), max_seconds=seconds)
        return recorded(daemon, daemon.run(), section["path"])
    finally:
        for proc in captures:
            proc.send_signal(signal.SIGTERM)
            try:
                said = proc.communicate(timeout=30)[0]
                log.info("capture: %s", said.strip().splitlines()[-1] if said.strip() else
                         f"exit {proc.returncode}")
            except subprocess.TimeoutExpired:
                proc.kill()
                proc.wait()


#: ``quatd record``'s exit code when the run ended well but samples are missing from the
#: recording (each counted, and said)
EXIT_INCOMPLETE = 3


def recorded(daemon: Daemon, rc: int, path: str) -> int:
    """The run's exit code, ``EXIT_INCOMPLETE`` when it was 0 but the record sink into
    ``path`` did not record every sample the daemon published; says which it was."""
    sinks = daemon.pipeline.sinks if daemon.pipeline is not None else []
    sink = next((s for s in sinks if isinstance(s, RecordSink)
                 and RecordSink.endpoint(s.options) == path), None)
    if sink is None or rc:
        return rc
    c = sink.counters
    published = daemon.pipeline.counters.samples_out
    missing = c["dropped"] + c["lost"]
    if missing:
        log.error("record %s: %d of %d published samples are not in the recording (%d "
                  "dropped: the queue to the writer was full or no writer ran; %d lost: "
                  "held by a writer that stopped; %d writer exits); it holds %d", path,
                  missing, published, c["dropped"], c["lost"], c["writer_exits"],
                  c["recorded"])
        return EXIT_INCOMPLETE
    log.info("record %s: every one of the %d published samples recorded", path, published)
    return rc


def _start_capture(bus: dict[str, Any], path: str) -> subprocess.Popen:
    proc = subprocess.Popen([sys.executable, "-m", "quatd.drivers.can.capture", "--bus",
                             json.dumps(bus), "--out", path], stdout=subprocess.PIPE,
                            text=True)
    line = proc.stdout.readline().strip()
    if line != "ready":
        proc.wait(10)
        raise SystemExit(f"--capture {path}: the capture did not start (exit "
                         f"{proc.returncode})")
    log.info("capturing the bus %s into %s", bus.get("channel", ""), path)
    return proc


def _can_buses(config: str) -> list[dict[str, Any]]:
    from quatd.stream.config import load_config

    cfg, options = load_config(config)
    return [dict(options[("source", i)].bus) for i, s in enumerate(cfg.source)
            if s.driver == "can"]


class _StartsPlayer(Notifier):
    """A notifier that, when the daemon is ready, starts the player and, when it has
    finished, stops the daemon (SIGTERM to itself: the daemon's own orderly stop)."""

    def __init__(self, start: Callable[[], subprocess.Popen]) -> None:
        super().__init__()
        self.start = start
        self.player: subprocess.Popen | None = None
        self.said = ""
        #: the samples the daemon has taken in so far (set once the daemon exists)
        self.taken: Callable[[], int] = lambda: 0

    def ready(self, status: str = "") -> bool:
        self.player = self.start()
        threading.Thread(target=self._wait, name="replay-player", daemon=True).start()
        return super().ready(status)

    def _wait(self) -> None:
        self.said = self.player.communicate()[0]
        end = time.monotonic() + DRAIN_MAX_S
        last, still = -1, time.monotonic()
        while time.monotonic() < end and time.monotonic() - still < QUIET_S:
            now = self.taken()
            if now != last:
                last, still = now, time.monotonic()
            time.sleep(0.02)
        os.kill(os.getpid(), signal.SIGTERM)


def replay(file: str, config: str, speed: float = 1.0, record_out: str | None = None,
           only_record: bool = False, queue_s: float | None = None) -> int:
    """Run ``config``'s pipeline on the recorded ``file`` (see the module doc);
    ``only_record``: without the configuration's own sinks (``without_sinks``);
    ``queue_s``: the record sink's queue."""
    path = Path(file).resolve()
    if not path.exists():
        log.error("replay: %s: no such file", file)
        return 2
    # at full speed nothing is real time: the replay waits for the writer, never drops
    section = record_sink(record_out, queue_s=queue_s,
                          when_full="wait" if speed == 0 else None) if record_out else None
    if not is_can_log(path):
        def swap(data: dict) -> dict:
            src = {"driver": "replay", "path": str(path), "speed": speed}
            return _with_sink({**(without_sinks(data) if only_record else data), "source": [src]},
                              section)
        daemon = Daemon(config, amend=swap)
        rc = daemon.run()
        return recorded(daemon, rc, section["path"]) if section else rc
    return _replay_can_log(path, config, speed, section, only_record)


def _replay_can_log(path: Path, config: str, speed: float, section: dict | None,
                    only_record: bool = False) -> int:
    from quatd.drivers.can.layout import compile_layouts
    from quatd.drivers.can.peer import ensure_multicast_route
    from quatd.drivers.peer import free_port
    from quatd.stream.config import load_config_or_log

    loaded = load_config_or_log(config, log)
    if loaded is None:
        return 2
    cfg, options = loaded
    can_sources = [i for i, s in enumerate(cfg.source) if s.driver == "can"]
    if not can_sources:
        log.error("replay: %s is a CAN log but %s has no CAN source", path, config)
        return 2
    ids = sorted({lay.frame_id for i in can_sources for lay in compile_layouts(
        options[("source", i)], cfg.table.sensors, "in")[0]})
    group = f"239.74.{random.randint(164, 250)}.{random.randint(1, 254)}"
    ensure_multicast_route(group)
    port = free_port()

    def private(sec: dict) -> dict:
        fd = bool(sec.get("bus", {}).get("fd", False))
        return {**sec, "bus": {"interface": "udp_multicast", "channel": group, "port": port,
                               "fd": fd}}

    def swap(data: dict) -> dict:
        data = without_sinks(data) if only_record else data
        dropped = [s.get("driver") for s in data["source"] if s.get("driver") != "can"]
        if dropped:
            log.warning("replay: a CAN log feeds the CAN sources only; not running the "
                        "source(s) %s", ", ".join(map(str, dropped)))
        sources = [private(s) for s in data["source"] if s.get("driver") == "can"]
        sinks = [private(s) if s.get("driver") == "can" else s for s in data["sink"]]
        return _with_sink({**data, "source": sources, "sink": sinks}, section)

    fd = any(bool(options[("source", i)].bus.get("fd", False)) for i in can_sources)
    bus = {"interface": "udp_multicast", "channel": group, "port": port, "fd": fd}

    def start() -> subprocess.Popen:
        log.info("replaying %s onto udp_multicast %s:%d (ids %s) at %s", path, group, port,
                 ", ".join(f"0x{i:X}" for i in ids),
                 "full speed" if speed == 0 else f"{speed:g}x the recorded pace")
        return subprocess.Popen([sys.executable, "-m", "quatd.drivers.can.player", str(path),
                                 "--bus", json.dumps(bus), "--ids",
                                 ",".join(f"{i:X}" for i in ids), "--speed", str(speed)],
                                stdout=subprocess.PIPE, text=True)

    notifier = _StartsPlayer(start)
    daemon = Daemon(config, notifier=notifier, amend=swap)
    notifier.taken = lambda: daemon.pipeline.counters.samples_in if daemon.pipeline else 0
    rc = daemon.run()
    if section is not None:
        rc = recorded(daemon, rc, section["path"])
    player = notifier.player
    if player is None:
        return rc
    if player.returncode:
        return player.returncode
    said = notifier.said.strip().splitlines()
    if said:
        summary = json.loads(said[-1])
        skipped = summary.get("skipped") or {}
        log.info("replay: %d frames sent", summary.get("sent", 0))
        if skipped:
            log.warning("replay: %s: skipped %d frames of ids no input layout has: %s",
                        path, sum(skipped.values()),
                        ", ".join(f"{k} ({v})" for k, v in sorted(skipped.items())))
    return rc
