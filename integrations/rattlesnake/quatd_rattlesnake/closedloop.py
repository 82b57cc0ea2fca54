"""One closed-loop run of Rattlesnake's MIMO random on the rocking table, one way in.

``run_way(way, out)`` writes the run's files into ``out`` and runs it:

* ``body``: Rattlesnake as it is today, its control channels the body-frame accelerometers
  (averaged by its fixed 0.25-weight transformation);
* ``in-process``: the same acquisition wrapped (``wrapper.wrap``): the accelerometer rows
  world-frame and moved to the reference point by quatd, in Rattlesnake's acquisition
  process, the attitude from the frame's own attitude channels;
* ``daemon``: a real ``quatd run`` beside it: the plant streams its sensors and attitude
  over UDP to quatd, and Rattlesnake's acquisition takes the rows from quatd's world-frame
  stream (``daemon.wrap``), by sample number.

Every way records the plant's truth (``truth.npz``: scipy's world-frame motion of the
reference point, the attitude, the raw sensors and drives) and what Rattlesnake reported
(``report.npz``, ``run.json``).  The files written are the ones a user would write: the
hardware file (``plant.toml``), quatd's configuration (``quatd.toml``) and the channel map
(``rattlesnake.toml``).
"""

from __future__ import annotations

import contextlib
import json
import os
import signal
import socket
import subprocess
import sys
import time
from dataclasses import asdict
from pathlib import Path

import numpy as np

from quatd_rattlesnake.headless import (
    Channels,
    HeadlessRandom,
    HeadlessTransient,
    RandomSettings,
    TransientSettings,
)
from quatd_rattlesnake.plant import TableSpec

WAYS = ("body", "in-process", "daemon")


def free_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _positions_toml(spec: TableSpec) -> str:
    return "[" + ", ".join(f"[{x:.6f}, {y:.6f}, {z:.6f}]" for x, y, z in spec.positions) + "]"


def write_files(way: str, out: Path, settings: RandomSettings) -> dict[str, Path]:
    """The run's hardware file, quatd configuration and channel map (the module doc)."""
    out.mkdir(parents=True, exist_ok=True)
    spec = TableSpec()
    files = {"plant": out / "plant.toml", "truth": out / "truth.npz"}
    lines = [f'record = "{files["truth"]}"', "block_size = 64"]
    sensors = "\n".join(
        f'[[sensor]]\nchannels = ["{k + 1}:X+", "{k + 1}:Y+", "{k + 1}:Z+"]' for k in range(4))
    if way == "daemon":
        src, sink = free_port(), free_port()
        lines.append(f'stream = "127.0.0.1:{src}"')
        files["quatd"] = out / "quatd.toml"
        files["quatd"].write_text(f"""\
# quatd run for the rocking table: body-frame blocks in over UDP from the table's DAQ,
# world-frame blocks (and each sensor moved to the reference point) out
[table]
id = "rocking-table"
sensors = 4
sample_rate_hz = {settings.sample_rate}
order = "body"
units = "g"
angle_units = "rad"
gravity = 1.0
block_size = 64
position = {_positions_toml(spec)}

[rigid_body]
enabled = true
channels = ["lever"]
noise = 0.0001

[daemon]
control_socket = "{out / 'quatd.sock'}"

[[source]]
driver = "udp"
address = "127.0.0.1:{src}"

[[sink]]
driver = "udp"
address = "127.0.0.1:{sink}"
channels = ["lever"]
""")
        files["way"] = out / "rattlesnake.toml"
        files["way"].write_text(f"""quatd = "quatd.toml"
way = "daemon"
write = "lever"
status = "300:status"

{sensors}

[daemon]
listen = "127.0.0.1:{sink}"
timeout_s = 2.0
""")
    elif way == "in-process":
        files["quatd"] = out / "quatd.toml"
        files["quatd"].write_text(f"""\
# the rocking table as quatd sees it (the in-process way reads only [table])
[table]
id = "rocking-table"
sensors = 4
sample_rate_hz = {settings.sample_rate}
order = "body"
units = "g"
angle_units = "deg"
gravity = 1.0
position = {_positions_toml(spec)}
""")
        files["way"] = out / "rattlesnake.toml"
        files["way"].write_text(f"""quatd = "quatd.toml"
way = "in-process"
write = "lever"
status = "300:status"

[attitude]
channels = ["100:RX+", "100:RY+", "100:RZ+"]

{sensors}
""")
    files["plant"].write_text("\n".join(lines) + "\n")
    files["delivered"] = out / "delivered.npz"
    return files


def start_quatd(config: Path, out: Path, timeout: float = 120.0) -> subprocess.Popen:
    """``quatd run --config`` started and ready (sd_notify READY=1), its output to
    ``out/quatd.log``."""
    notify = out / "notify.sock"
    with contextlib.suppress(FileNotFoundError):
        notify.unlink()
    ns = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM)
    ns.bind(str(notify))
    ns.settimeout(0.5)
    env = {k: v for k, v in os.environ.items() if k != "WATCHDOG_USEC"}
    env["NOTIFY_SOCKET"] = str(notify)
    exe = Path(sys.executable).with_name("quatd")
    cmd = [str(exe) if exe.exists() else "quatd", "run", "--config", str(config)]
    logf = open(out / "quatd.log", "w")  # noqa: SIM115 - kept open for the daemon's life
    p = subprocess.Popen(cmd, stdout=logf, stderr=subprocess.STDOUT, env=env)
    end = time.monotonic() + timeout
    try:
        while time.monotonic() < end:
            if p.poll() is not None:
                raise RuntimeError(f"quatd run exited {p.returncode}: "
                                   f"{(out / 'quatd.log').read_text()[-2000:]}")
            with contextlib.suppress(TimeoutError):
                if b"READY=1" in ns.recv(4096):
                    return p
        raise RuntimeError(f"quatd run not ready within {timeout:g} s")
    finally:
        ns.close()


def stop_quatd(p: subprocess.Popen) -> int:
    if p.poll() is None:
        p.send_signal(signal.SIGTERM)
        try:
            return p.wait(10)
        except subprocess.TimeoutExpired:
            p.kill()
            return p.wait(5)
    return p.returncode


def run_way(way: str, out: Path, settings: RandomSettings) -> dict:
    """Run one way (the module doc); returns the summary also written to ``run.json``."""
    from quatd_rattlesnake import daemon, hardware, hooks, wrapper
    from quatd_rattlesnake.config import WayConfig

    if way not in WAYS:
        raise ValueError(f"way: expected one of {WAYS}, got {way!r}")
    out = Path(out).resolve()
    files = write_files(way, out, settings)
    qproc = None
    acq: type = hardware.PlantAcquisition
    if way == "in-process":
        acq = wrapper.wrap(acq, WayConfig.load(files["way"]), str(files["delivered"]))
    elif way == "daemon":
        qproc = start_quatd(files["quatd"], out)
        acq = daemon.wrap(acq, WayConfig.load(files["way"]), str(files["delivered"]))
    hooks.install(5, acq, hardware.PlantOutput)
    kind = HeadlessTransient if isinstance(settings, TransientSettings) else HeadlessRandom
    h = kind(out, files["plant"], settings, Channels())
    t0 = time.monotonic()
    summary: dict = {"way": way, "environment": kind.env, "settings": asdict(settings),
                     "ok": False}
    try:
        h.start()
        h.run()
        summary["ok"] = True
    except Exception as exc:
        summary["error"] = str(exc)
        raise
    finally:
        h.quit()
        if qproc is not None:
            summary["quatd_exit"] = stop_quatd(qproc)
        summary["elapsed_s"] = time.monotonic() - t0
        r = h.report
        summary["timeline"] = r.timeline
        summary["rattlesnake_rms_db_error"] = (r.rms_db_error[-1].tolist()
                                               if r.rms_db_error else None)
        summary["control_updates"] = r.control_updates
        summary["rattlesnake_trac"] = r.trac[-1].tolist() if r.trac else None
        summary["repetitions_found"] = len(r.trac)
        summary["errors"] = r.errors
        np.savez(out / "report.npz",
                 rms_db_error=np.array(r.rms_db_error) if r.rms_db_error else np.zeros((0, 3)),
                 last_response_cpsd=(r.last_response_cpsd if r.last_response_cpsd is not None
                                     else np.zeros(0)),
                 sysid_frf=r.sysid_frf if r.sysid_frf is not None else np.zeros(0),
                 frequencies=settings.frequencies())
        (out / "run.json").write_text(json.dumps(summary, indent=1, default=str))
    return summary
