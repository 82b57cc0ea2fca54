"""Build in-process pipelines around the simulator for tests."""

from __future__ import annotations

from typing import Any

from quatd.stream.config import validate
from quatd.stream.pipeline import Pipeline


def sim_pipeline(table: dict[str, Any] | None = None, sim: dict[str, Any] | None = None,
                 assembler: dict[str, Any] | None = None) -> Pipeline:
    """A sim → pipeline → memory pipeline, opened (not real-time unless asked)."""
    data = {
        "table": {"sensors": 4, "block_size": 32, "sample_rate_hz": 1024.0, **(table or {})},
        "assembler": assembler or {},
        "source": [{"driver": "sim", "realtime": False, "duration_s": 1.0, **(sim or {})}],
        "sink": [{"driver": "memory"}],
    }
    cfg, opts = validate(data)
    p = Pipeline.from_config(cfg, opts)
    p.open()
    return p


def run_config(data: dict[str, Any]) -> tuple[Pipeline, dict]:
    """Validate ``data``, run its pipeline to the end (finite sources), close it; returns
    the pipeline and its first sink's arrays (a memory sink's: what was published)."""
    cfg, opts = validate(data)
    p = Pipeline.from_config(cfg, opts)
    p.open()
    p.run(max_seconds=60)
    p.close()
    return p, p.sinks[0].arrays()


def run_sim(**kw: Any) -> tuple[Pipeline, dict, dict]:
    """Run to completion; returns the pipeline, the sink's arrays and the truth for them."""
    p = sim_pipeline(**kw)
    p.run(max_seconds=60)
    p.close()
    out = p.sinks[0].arrays()
    truth = p.sources[0].truth(out["seq"])
    return p, out, truth


def modbus_controller(port: int, rate: float, sensors: int, seconds: float,
                      epoch: float, ready_s: float = 30.0):
    """Start ``python -m quatd.drivers.modbus.controller`` on ``port`` (counter following
    ``epoch``) and wait, at most ``ready_s``, for its ``ready`` line; the caller terminates it."""
    import select
    import subprocess
    import sys
    from pathlib import Path

    cmd = [sys.executable, "-m", "quatd.drivers.modbus.controller", "--port", str(port), "--rate",
           f"{rate:g}", "--sensors", str(sensors), "--seconds", f"{seconds:g}", "--epoch",
           str(epoch)]
    proc = subprocess.Popen(cmd, cwd=Path(__file__).resolve().parent.parent,
                            stdout=subprocess.PIPE, stderr=subprocess.DEVNULL, text=True)
    ready, _, _ = select.select([proc.stdout], [], [], ready_s)
    if not ready or proc.stdout.readline().strip() != "ready":
        proc.kill()
        proc.wait()
        raise AssertionError(f"simulated Modbus controller not ready within {ready_s} s")
    return proc


def can_fd_config(group: str, port: int) -> str:
    """The shipped ``config/can_fd.toml`` on multicast ``group:port``, DBC path absolute, as
    TOML text."""
    import tomli_w
    from quatd.drivers.can.peer import shipped_can_fd

    return tomli_w.dumps(shipped_can_fd(group, port))
