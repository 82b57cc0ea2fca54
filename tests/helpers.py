"""Build in-process pipelines around the simulator for tests."""

from __future__ import annotations

from typing import Any

from quatd.config import validate
from quatd.pipeline import Pipeline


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


def run_sim(**kw: Any) -> tuple[Pipeline, dict, dict]:
    """Run to completion; returns the pipeline, the sink's arrays and the truth for them."""
    p = sim_pipeline(**kw)
    p.run(max_seconds=60)
    p.close()
    out = p.sinks[0].arrays()
    truth = p.sources[0].truth(out["seq"])
    return p, out, truth
