"""The service: ``quatd run --config FILE``.

Start-up, in order: validate the configuration (exit 2 on any problem, all of them
printed), apply the real-time options, build and open the pipeline (every kernel compiled,
every buffer allocated, transports open), bind the control socket (and the metrics port if
asked), ``gc.freeze()``, then tell systemd ``READY=1``.  Exit 1 if any of that fails.

Running: one thread waits in ``select`` on the sources, the control socket and the signal
wake-up pipe; ``STATUS=`` is refreshed every second and ``WATCHDOG=1`` sent at half of
``WATCHDOG_USEC`` from the same loop, so a stuck loop stops the pings and systemd restarts
the service.

Signals:

* SIGTERM / SIGINT: stop reading, resolve pending samples, deliver every completed block
  and the partial last one, close the transports, ``STOPPING=1``, exit 0.
* SIGHUP: re-read and validate the configuration file.  A running pipeline is not rebuilt
  (sample layout, transports and kernels are fixed at start-up): if the file changed, the
  log says a restart is needed (``systemctl restart``); problems in the new file are
  logged and the running configuration is kept.  The sinks are reopened (e.g. after a
  Unix-socket consumer was restarted).
"""

from __future__ import annotations

import contextlib
import gc
import logging
import os
import signal
import socket
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

from quatd.service import rt
from quatd.service.compiling import CompileWatch
from quatd.service.control import ControlServer, default_socket_path
from quatd.service.notify import Notifier, watchdog_interval
from quatd.service.prometheus import MetricsServer
from quatd.stream.config import Config, ConfigError, config_warnings, load_config
from quatd.stream.pipeline import Pipeline

log = logging.getLogger("quatd.service.daemon")

STATUS_INTERVAL_S = 1.0
POLL_S = 0.05
#: the sinks' counters of what they were handed and did not deliver (samples, frames or
#: datagrams, each sink's own unit): said at the stop when any is not 0
SINK_LOSSES = ("dropped", "dropped_blocks", "dropped_full", "lost", "refused")


class Daemon:
    def __init__(self, config_path: str | Path, notifier: Notifier | None = None,
                 amend: Callable[[dict[str, Any]], dict[str, Any]] | None = None,
                 max_seconds: float | None = None,
                 compile_watch: CompileWatch | None = None) -> None:
        self.config_path = Path(config_path)
        #: changes the file's contents before validation (``quatd record`` / ``replay``)
        self.amend = amend
        #: stop after this long (``quatd record --seconds``); None: until a signal
        self.max_seconds = max_seconds
        self.notifier = notifier or Notifier()
        #: says so (and extends systemd's start timeout) while start-up compiles; ``quatd
        #: run`` starts one before its imports, which compile too
        self.compile_watch = compile_watch or CompileWatch(
            str(self.config_path), self.notifier).start()
        self.stop_requested = False
        self.reload_requested = False
        self.pipeline: Pipeline | None = None
        self.control: ControlServer | None = None
        self.metrics: MetricsServer | None = None
        self.cfg: Config | None = None
        self._config_text = ""
        self._wake_r: socket.socket | None = None
        self._wake_w: socket.socket | None = None
        self.started = time.monotonic()
        #: why ``start`` failed, in one line (None: it did not)
        self.startup_error: str | None = None

    # -- start-up -------------------------------------------------------------------------

    def start(self) -> int | None:
        """Validate the configuration and open everything it names: None when the daemon
        is ready to run, else the exit code (2: the file; 1: start-up failed, said in one
        line naming the section)."""
        try:
            return self._start()
        finally:
            self.compile_watch.stop()
            if self.compile_watch.compiled:
                log.info("%s", self.compile_watch.summary())

    def _start(self) -> int | None:
        try:
            self._config_text = self.config_path.read_text(encoding="utf-8")
            cfg, options = load_config(self.config_path, self.amend)
        except ConfigError as exc:
            for p in exc.problems:
                log.error("%s: %s", self.config_path, p)
            return 2
        except OSError as exc:
            log.error("%s: cannot read file: %s", self.config_path, exc)
            return 2
        self.cfg = cfg
        for w in config_warnings(cfg):
            log.warning("%s: %s", self.config_path, w)
        d = cfg.daemon
        rt.set_affinity(d.cpu_affinity)
        rt.set_fifo(d.sched_fifo_priority)
        if d.mlockall:
            rt.lock_memory()
        try:
            self.pipeline = Pipeline.from_config(cfg, options)
            # the control socket first: a second daemon of this table must not open (and
            # publish on) any transport before it finds the first one running
            self.control = ControlServer(d.control_socket or default_socket_path(cfg.table.id),
                                         self.snapshot)
            try:
                self.control.claim()
            except OSError as exc:
                raise OSError(f"daemon.control_socket: {exc}") from exc
            self.pipeline.open()
            self.control.start(self.pipeline.add_reader, self.pipeline.remove_reader)
            if d.prometheus_port is not None:
                p = self.pipeline
                try:
                    self.metrics = MetricsServer(d.prometheus_address, d.prometheus_port,
                                                 self.snapshot, cfg.table.id, p.add_reader,
                                                 p.remove_reader)
                except OSError as exc:
                    raise OSError(f"daemon.prometheus_port {d.prometheus_port}: "
                                  f"{exc.strerror or exc}") from exc
                self.metrics.start()
                log.info("metrics on http://%s:%d/metrics", d.prometheus_address,
                         self.metrics.port)
        except Exception as exc:
            self.startup_error = str(exc)
            log.error("start-up failed: %s", exc)
            self._shutdown()
            return 1
        return None

    def run(self) -> int:
        rc = self.start()
        if rc is not None:
            return rc
        cfg, d = self.cfg, self.cfg.daemon
        self._install_signals()
        gc.collect()
        if d.gc_freeze:
            gc.freeze()  # start-up objects never scanned again: no long collections later
        log.info("ready: table %r, %d sensors at %g Hz, block %d, order %s, %d source(s), "
                 "%d sink(s), control %s", cfg.table.id, cfg.table.sensors,
                 cfg.table.sample_rate_hz, cfg.table.block_size, cfg.table.order,
                 len(cfg.source), len(cfg.sink), self.control.path)
        self.notifier.ready(self.status_line())
        try:
            self._loop()
        finally:
            self.notifier.stopping()
            self._shutdown()
            self._restore_signals()
        c = self.pipeline.counters
        log.info("stopped: %d samples in, %d out in %d blocks", c.samples_in, c.samples_out,
                 c.blocks)
        self._say_what_sinks_missed()
        return 0

    def _say_what_sinks_missed(self) -> None:
        """One line per sink that did not deliver everything published (its loss counters,
        in its own units), so the run's last lines never read as complete when a sink was
        not: each was counted, and ``quatd status`` showed it, but only while it ran."""
        for i, sink in enumerate(self.pipeline.sinks):
            missed = {k: v for k, v in sink.counters.items() if k in SINK_LOSSES and v}
            if missed:
                log.warning("sink %d (%s) did not deliver everything published: %s", i,
                            type(sink).__name__,
                            ", ".join(f"{k} {v}" for k, v in missed.items()))

    def _install_signals(self) -> None:
        self._wake_r, self._wake_w = socket.socketpair()
        for s in (self._wake_r, self._wake_w):
            s.setblocking(False)
        self._old_wakeup = signal.set_wakeup_fd(self._wake_w.fileno(), warn_on_full_buffer=False)
        self._old_handlers = {sig: signal.signal(sig, self._on_signal)
                              for sig in (signal.SIGTERM, signal.SIGINT, signal.SIGHUP)}
        self.pipeline.add_reader(self._wake_r.fileno(), self._drain_wakeup)

    def _restore_signals(self) -> None:
        if self._wake_w is None:
            return
        signal.set_wakeup_fd(self._old_wakeup)
        for sig, h in self._old_handlers.items():
            signal.signal(sig, h)
        self._wake_r.close()
        self._wake_w.close()
        self._wake_w = None

    def _on_signal(self, signum: int, _frame: object) -> None:
        if signum == signal.SIGHUP:
            self.reload_requested = True
        else:
            self.stop_requested = True

    def _drain_wakeup(self) -> None:
        with contextlib.suppress(BlockingIOError):
            while self._wake_r.recv(512):
                pass

    # -- the loop -------------------------------------------------------------------------

    def _loop(self) -> None:
        p = self.pipeline
        wd = watchdog_interval()
        now = time.monotonic()
        next_wd = now if wd else float("inf")
        next_status = now + STATUS_INTERVAL_S
        deadline = now + self.max_seconds if self.max_seconds is not None else float("inf")
        frames = 0
        while not self.stop_requested:
            if self.reload_requested:
                self.reload_requested = False
                self._reload()
            now = time.monotonic()
            if now >= next_wd:
                self.notifier.watchdog()
                next_wd = now + wd
            if now >= next_status:
                self.notifier.status(self.status_line())
                self.control.tick()
                if self.metrics is not None:
                    self.metrics.tick()
                next_status = now + STATUS_INTERVAL_S
            # a finished source reads nothing: asked only after a step that read nothing
            # (``finished`` asks every source, on the path of every block otherwise)
            if not frames and p.finished:
                log.info("every source is finished")
                break
            if now >= deadline:
                log.info("%g s have passed (--seconds)", self.max_seconds)
                break
            frames = p.step(max(0.0, min(POLL_S, next_wd - now, next_status - now,
                                         deadline - now)))

    def _reload(self) -> None:
        try:
            text = self.config_path.read_text(encoding="utf-8")
            load_config(self.config_path, self.amend)
        except ConfigError as exc:
            log.error("SIGHUP: %s has %d problem(s); keeping the running configuration: %s",
                      self.config_path, len(exc.problems), "; ".join(exc.problems))
            return
        except OSError as exc:
            log.error("SIGHUP: cannot read %s: %s", self.config_path, exc)
            return
        if text != self._config_text:
            log.warning("SIGHUP: %s changed; the new configuration is valid but takes effect "
                        "only after a restart (systemctl restart)", self.config_path)
        else:
            log.info("SIGHUP: configuration unchanged")
        for s in self.pipeline.sinks:
            try:
                s.close()
                s.open()
            except Exception as exc:
                log.error("SIGHUP: reopening sink %s failed: %s", type(s).__name__, exc)

    def _shutdown(self) -> None:
        if self.pipeline is not None:
            self.pipeline.close()  # resolves pending samples, delivers the partial block
        if self.control is not None:
            self.control.close()
        if self.metrics is not None:
            self.metrics.close()

    # -- reporting ------------------------------------------------------------------------

    def snapshot(self) -> dict:
        snap = self.pipeline.snapshot() if self.pipeline else {}
        snap["table"] = self.cfg.table.id if self.cfg else ""
        snap["pid"] = os.getpid()
        snap["uptime_s"] = time.monotonic() - self.started
        snap["notify"] = {"sent": self.notifier.sent, "dropped": self.notifier.dropped}
        if self.metrics is not None:
            snap["metrics"] = dict(self.metrics.counters, port=self.metrics.port,
                                   open=len(self.metrics.conns))
        return snap

    def status_line(self) -> str:
        c = self.pipeline.counters
        lat = self.pipeline.latency_hist
        return (f"{c.samples_out} samples out, {c.blocks} blocks, {c.gaps} gaps, "
                f"{c.stale} stale, {c.invalid} invalid, {c.sink_errors} sink errors, "
                f"p99 latency {lat.percentile(99) / 1e3:.0f} µs")
