"""The processes of a bench round: the daemon or the relay started, pinned, awaited, timed."""

from __future__ import annotations

import contextlib
import os
import socket
import subprocess
import time
from pathlib import Path

CLK_TCK = os.sysconf("SC_CLK_TCK")


def cpu_seconds(pid: int) -> float:
    fields = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
    return (int(fields[11]) + int(fields[12])) / CLK_TCK  # utime + stime


def pinning(pin: bool) -> tuple[set[int], set[int]] | None:
    """(controller CPUs, daemon / relay CPUs), or None when not pinned (fewer than 2 CPUs)."""
    cpus = sorted(os.sched_getaffinity(0))
    if not pin or len(cpus) < 2:
        return None
    return {cpus[0]}, {cpus[1]}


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


def run_daemon(config: Path) -> tuple[subprocess.Popen, str]:
    """``quatd run --config config`` (no sd_notify, output discarded), waited for until its
    control socket (``<config's folder>/ctl.sock``) answers, at most 60 s."""
    import sys

    from quatd.service.control import query

    env = {k: v for k, v in os.environ.items() if k != "NOTIFY_SOCKET"}
    daemon = subprocess.Popen([sys.executable, "-m", "quatd.cli", "run", "--config",
                               str(config)], env=env, stdout=subprocess.DEVNULL,
                              stderr=subprocess.DEVNULL)
    ctl = str(config.parent / "ctl.sock")
    end = time.monotonic() + 60
    while time.monotonic() < end:
        try:
            query(ctl)
            break
        except OSError:
            time.sleep(0.1)
    return daemon, ctl
