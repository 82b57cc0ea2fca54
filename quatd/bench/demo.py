"""``quatd demo`` (what ``make demo`` runs): the simulated controller streams over loopback UDP
through a real ``quatd run`` and back, with a live progress line, the summary against a
bare relay, and a PNG report."""

from __future__ import annotations

from pathlib import Path

from quatd.bench.hil import Settings, hil
from quatd.bench.report import print_summary


def demo(seconds: float = 8.0, out: Path = Path("quatd-demo")) -> int:
    """Run the demo; the report and the JSON go to ``out``.  0 if every sample came back
    corrected to the simulator's truth."""
    print("quatd demo: a simulated 6-DOF table (seismic-like motion, ±12° roll / pitch / yaw)")
    print("streams 4 accelerometers at 4096 Hz over loopback UDP to a real `quatd run`, which")
    print("rotates every sample into the world frame and sends it back.\n")
    st = Settings(transport="udp", rate=4096, sensors=4, block=8, seconds=seconds, rounds=1,
                  with_relay=True, progress=True)
    res = hil(st, json_path=out / "demo.json", report=out / "demo.png")
    print()
    print_summary(res)
    print(f"\nreport: {res.get('report')}")
    print(f"JSON:   {out / 'demo.json'}")
    ok = res["samples_lost"] == 0 and res["max_error"] <= 1e-9
    print("result: every sample corrected to the simulator's truth" if ok else
          "result: LOSS OR ERROR — see the figures above")
    return 0 if ok else 1
