"""Fault-injection harness: a real ``quatd run`` process, its output and its counters.

``QuatdProcess`` writes a configuration, starts the daemon, waits for ``READY=1`` on a test
notification socket (as systemd would), reads the control socket for counters, and stops it
with a signal — always bounded in time, always cleaned up.
"""

from __future__ import annotations

import contextlib
import os
import signal
import socket
import subprocess
import sys
import time
from pathlib import Path

from quatd.service.control import query

ROOT = Path(__file__).resolve().parent.parent


class QuatdProcess:
    def __init__(self, tmp: Path, config_text: str, name: str = "q") -> None:
        self.tmp = tmp
        self.ctl = tmp / f"{name}.ctl"
        self.config = tmp / f"{name}.toml"
        if "[daemon]" in config_text:
            config_text = config_text.replace(
                "[daemon]", f'[daemon]\ncontrol_socket = "{self.ctl}"', 1)
        else:
            config_text += f'\n[daemon]\ncontrol_socket = "{self.ctl}"\n'
        self.config.write_text(config_text)
        self.notify_path = tmp / f"{name}.notify"
        self.log = tmp / f"{name}.log"
        self.proc: subprocess.Popen | None = None

    def start(self, timeout: float = 90.0, nofile: int | None = None) -> QuatdProcess:
        """Start and wait for READY=1; ``nofile``: the daemon's open-file limit."""
        with contextlib.suppress(FileNotFoundError):
            self.notify_path.unlink()
        ns = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM)
        ns.bind(str(self.notify_path))
        ns.settimeout(0.2)
        env = {k: v for k, v in os.environ.items() if k != "WATCHDOG_USEC"}
        env["NOTIFY_SOCKET"] = str(self.notify_path)
        self._logf = open(self.log, "a")  # noqa: SIM115 - closed in kill()
        def limits() -> None:
            if nofile is not None:
                import resource

                resource.setrlimit(resource.RLIMIT_NOFILE, (nofile, nofile))

        self.proc = subprocess.Popen([sys.executable, "-m", "quatd.cli", "run", "--config",
                                      str(self.config)], cwd=ROOT, env=env,
                                     stdout=self._logf, stderr=self._logf, preexec_fn=limits)
        deadline = time.monotonic() + timeout
        try:
            while time.monotonic() < deadline:
                if self.proc.poll() is not None:
                    raise AssertionError(f"quatd exited ({self.proc.returncode}):\n"
                                         f"{self.log.read_text()}")
                try:
                    if b"READY=1" in ns.recv(4096):
                        return self
                except TimeoutError:
                    continue
            raise AssertionError(f"quatd not ready in {timeout} s:\n{self.log.read_text()}")
        finally:
            ns.close()

    def status(self) -> dict:
        return query(str(self.ctl))

    def wait_for(self, predicate, timeout: float = 20.0, poll: float = 0.1) -> dict:
        """Poll the status until ``predicate(status)`` holds; the last status either way."""
        end = time.monotonic() + timeout
        snap = self.status()
        while not predicate(snap) and time.monotonic() < end:
            time.sleep(poll)
            snap = self.status()
        return snap

    def kill(self, sig: int = signal.SIGKILL) -> int:
        self.proc.send_signal(sig)
        rc = self.proc.wait(20)
        self._logf.close()
        return rc

    def stop(self) -> int:
        if self.proc is None or self.proc.poll() is not None:
            return self.proc.returncode if self.proc else 0
        return self.kill(signal.SIGTERM)

    def alive(self) -> bool:
        return self.proc is not None and self.proc.poll() is None

    def __enter__(self) -> QuatdProcess:
        return self.start()

    def __exit__(self, *exc: object) -> None:
        if self.alive():
            self.proc.kill()
            self.proc.wait(10)
            self._logf.close()


def helpers(pid: int, module: str) -> dict[int, int]:
    """The daemon ``pid``'s children running ``python -m module``: {child pid: the thread
    (task id) that started it} (the kernel keeps children per thread)."""
    found = {}
    for task in Path(f"/proc/{pid}/task").iterdir():
        with contextlib.suppress(OSError):
            for child in (task / "children").read_text().split():
                cmd = Path(f"/proc/{child}/cmdline").read_bytes().split(b"\0")
                if module.encode() in cmd:
                    found[int(child)] = int(task.name)
    return found


def ended(pid: int) -> bool:
    """The process ``pid`` has exited: gone, or a zombie its new parent has not reaped yet
    (an orphan's reaper may be slow, or absent in a container)."""
    try:
        stat = Path(f"/proc/{pid}/stat").read_text()
    except OSError:
        return True
    return stat.rsplit(")", 1)[1].split()[0] == "Z"


def sim_config(sink_address: str, rate: float = 1024, block: int = 16,
               assembler: str = "", **sim: object) -> str:
    """A table fed by the in-daemon simulator (real time), publishing over UDP."""
    keys = {"profile": "sine", "rotation_deg": 15.0, "duration_s": 0, "realtime": True,
            **sim}
    body = "\n".join(f"{k} = {_toml(v)}" for k, v in keys.items())
    return f"""
[table]
id = "fault"
sensors = 4
sample_rate_hz = {rate}
block_size = {block}

[assembler]
{assembler}

[[source]]
driver = "sim"
{body}

[[sink]]
driver = "udp"
address = "{sink_address}"
"""


def _toml(v: object) -> str:
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, str):
        return f'"{v}"'
    return repr(v)
