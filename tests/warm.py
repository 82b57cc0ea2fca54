"""The kernel variants the suite loads that no shipped configuration compiles: float32
blocks (CAN FD, CAN classic, UDP, the simulator), the live convention check and the time
join.  ``python -m tests.warm DIR`` writes them as configurations (the shipped ones with
those keys changed) into ``DIR`` and prints their paths; ``make test`` hands them to
``quatd compile`` with the shipped ones, so that a fresh clone compiles each of them once,
before the suite, rather than in every test process that needs it at once (in a fresh
clone, 22 signatures were compiled by the tests themselves, some by several processes
together; these variants cover 10 of them in 12 s, the rest are in-process tests' own).
"""

from __future__ import annotations

import re
import sys
from pathlib import Path

CONFIG = Path(__file__).resolve().parent.parent / "config"


def _float32(text: str) -> str:
    """``text`` with float32 blocks, and its DBC files named where they are."""
    text = re.sub(r'(?m)^dtype = "float64".*\n', "", text, count=1)
    text = text.replace("[table]\n", '[table]\ndtype = "float32"\n', 1)
    return re.sub(r'(?m)^dbc = "([^"/]+)"', lambda m: f'dbc = "{CONFIG / m.group(1)}"', text)


def variants() -> dict[str, str]:
    """File name → configuration text."""
    out = {f"{name}_float32.toml": _float32((CONFIG / f"{name}.toml").read_text())
           for name in ("can_fd", "can_classic", "udp")}
    sim = _float32((CONFIG / "sim.toml").read_text())
    out["sim_float32_checked.toml"] = sim + "\n[convention_check]\nenabled = true\n"
    out["sim_float32_time_join.toml"] = sim.replace('join = "seq"', 'join = "time"', 1)
    return out


def main(argv: list[str]) -> int:
    if len(argv) != 1:
        print("usage: python -m tests.warm DIR", file=sys.stderr)
        return 2
    folder = Path(argv[0])
    folder.mkdir(parents=True, exist_ok=True)
    for name, text in variants().items():
        (folder / name).write_text(text)
        print(folder / name)
    return 0


if __name__ == "__main__":
    raise SystemExit(main(sys.argv[1:]))
