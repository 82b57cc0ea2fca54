"""Where and how the benchmarks write their results."""

from __future__ import annotations

import json
from pathlib import Path

DIR = Path(__file__).resolve().parent / "results"


def write(path: Path, result: dict) -> dict:
    """Write ``result`` as JSON to ``path`` (creating the folder) and say so."""
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(json.dumps(result, indent=2, default=float))
    print(f"wrote {path}")
    return result
