"""A first start with a cold Numba cache says it is compiling and keeps systemd waiting
(``EXTEND_TIMEOUT_USEC``); ``quatd compile`` fills the cache so the next start is warm.

Each test has its own empty ``NUMBA_CACHE_DIR``: the cache must be cold here, and is never
the one the rest of the suite shares.
"""

from __future__ import annotations

import os
import signal
import socket
import subprocess
import sys
import threading
import time
from pathlib import Path

import pytest

from tests.faults import ROOT, sim_config

#: every test here starts a process (make test-quick leaves them out)
pytestmark = pytest.mark.process

COMPILING = "compiling quatd's kernels for"


def _config(tmp: Path) -> Path:
    cfg = tmp / "first.toml"
    cfg.write_text(sim_config("127.0.0.1:9", rate=1024, block=16)
                   + f'\n[daemon]\ncontrol_socket = "{tmp / "first.ctl"}"\n')
    return cfg


class Started:
    """``quatd ARGS`` with its own cache and notification socket: its stderr lines and its
    sd_notify datagrams, each with the seconds since the process was started."""

    def __init__(self, tmp: Path, cache: Path, *args: str) -> None:
        self.notify_path = tmp / f"n{time.monotonic_ns()}"
        self.ns = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM)
        self.ns.bind(str(self.notify_path))
        self.ns.settimeout(0.2)
        env = {k: v for k, v in os.environ.items() if k != "WATCHDOG_USEC"}
        env |= {"NUMBA_CACHE_DIR": str(cache), "NOTIFY_SOCKET": str(self.notify_path)}
        self.lines: list[tuple[float, str]] = []
        self.messages: list[tuple[float, str]] = []
        self.t0 = time.monotonic()
        self.proc = subprocess.Popen([sys.executable, "-m", "quatd.cli", *args], cwd=ROOT,
                                     env=env, stdout=subprocess.PIPE,
                                     stderr=subprocess.STDOUT, text=True)
        self._reader = threading.Thread(target=self._read, daemon=True)
        self._reader.start()

    def _read(self) -> None:
        for line in self.proc.stdout:
            self.lines.append((time.monotonic() - self.t0, line.rstrip()))

    def wait_message(self, text: str, timeout: float) -> float:
        """Seconds after the start at which a datagram containing ``text`` came."""
        end = time.monotonic() + timeout
        while time.monotonic() < end:
            if self.proc.poll() is not None and not self._pending():
                break
            try:
                msg = self.ns.recv(4096).decode()
            except TimeoutError:
                continue
            self.messages.append((time.monotonic() - self.t0, msg))
            if text in msg:
                return self.messages[-1][0]
        raise AssertionError(f"no {text!r} in {timeout} s; output:\n{self.output()}")

    def _pending(self) -> bool:
        self.ns.setblocking(False)
        try:
            self.ns.recv(4096, socket.MSG_PEEK)
            return True
        except BlockingIOError:
            return False
        finally:
            self.ns.settimeout(0.2)

    def output(self) -> str:
        return "\n".join(f"{t:6.2f} {line}" for t, line in self.lines)

    def line(self, text: str) -> tuple[float, str] | None:
        return next(((t, ln) for t, ln in self.lines if text in ln), None)

    def finish(self, timeout: float = 240.0) -> int:
        try:
            rc = self.proc.wait(timeout)
        finally:
            self.close()
        return rc

    def close(self) -> None:
        if self.proc.poll() is None:
            self.proc.send_signal(signal.SIGTERM)
            try:
                self.proc.wait(20)
            except subprocess.TimeoutExpired:
                self.proc.kill()
                self.proc.wait(10)
        self._reader.join(5)
        self.ns.close()


def _warm_start(tmp: Path, cache: Path, cfg: Path) -> None:
    """A start of ``cfg`` that loads everything from ``cache``: ready, nothing said of
    compiling, no extension asked of systemd."""
    run = Started(tmp, cache, "run", "--config", str(cfg))
    try:
        run.wait_message("READY=1", 120)
        assert not any("EXTEND_TIMEOUT_USEC" in m for _, m in run.messages), run.messages
    finally:
        run.close()
    assert run.line(COMPILING) is None, run.output()


def _encoder_cache(cache: Path) -> list[Path]:
    """The cached kernels of ``quatd/wire/writer.py``, the UDP sink's encoder (Numba names
    their folder after the module's, ``wire_<hash>``; ~5 s to compile where the corrector's
    take 25 s)."""
    return [f for f in cache.rglob("writer.*") if f.parent.name.startswith("wire_")]


def test_quatd_compile_makes_the_first_start_warm_and_a_start_that_compiles_says_so(
        tmp_path):
    """One cold cache, compiled once (the compile is what costs: 20-30 s of CPU each time):
    ``quatd compile`` fills it from empty and says where; again, it has nothing to compile;
    the service's first start is then a warm one.  Then the UDP encoder's kernels are taken
    out of the cache: the start that has to compile them says so, asks systemd for more
    time before it is ready, and the start after it is warm again."""
    cfg = _config(tmp_path)
    cache = tmp_path / "cache"
    first = Started(tmp_path, cache, "compile", "--config", str(cfg))
    assert first.finish() == 0, first.output()
    assert first.line(COMPILING) is not None, first.output()
    done = first.line("compiled ")
    assert done is not None and str(cache) in done[1], first.output()
    assert any(cache.rglob("*.nbi")), "nothing was cached"
    # compile again: nothing left to compile
    second = Started(tmp_path, cache, "compile", "--config", str(cfg))
    assert second.finish() == 0, second.output()
    assert second.line("nothing to compile") is not None, second.output()
    # the service's first start is a warm one
    _warm_start(tmp_path, cache, cfg)
    # the encoder's kernels gone from the cache (quatd updated, say): a start that compiles
    gone = _encoder_cache(cache)
    assert any(f.suffix == ".nbi" for f in gone), sorted(cache.rglob("*.nbi"))
    for f in gone:
        f.unlink()
    run = Started(tmp_path, cache, "run", "--config", str(cfg))
    try:
        extended = run.wait_message("EXTEND_TIMEOUT_USEC=", 120)
        ready = run.wait_message("READY=1", 240)
        said = run.line(COMPILING)
        assert said is not None, run.output()
        assert str(cache) in said[1]  # where it is cached, for the next start
        assert extended < ready
        # every message before READY asked for more time while it compiled
        extensions = [t for t, m in run.messages if "EXTEND_TIMEOUT_USEC=30000000" in m]
        assert extensions and extensions[0] == extended
        assert run.line("compiled ") is not None, run.output()
    finally:
        run.close()
    assert any(f.suffix == ".nbi" for f in _encoder_cache(cache)), "nothing was cached"
    _warm_start(tmp_path, cache, cfg)


def test_quatd_compile_refuses_a_broken_configuration(tmp_path):
    bad = tmp_path / "bad.toml"
    bad.write_text(_config(tmp_path).read_text().replace("sensors = 4", "sensors = 0"))
    r = subprocess.run([sys.executable, "-m", "quatd.cli", "compile", "--config", str(bad)],
                       cwd=ROOT, capture_output=True, text=True, timeout=120)
    assert r.returncode == 2, r.stderr
    assert "table.sensors" in r.stderr
