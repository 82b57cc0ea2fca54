"""``quatd demo`` (what ``make demo`` runs): the simulated controller streams over loopback UDP
through a real ``quatd run`` and back, with a live progress line, the summary against a
bare relay, and a PNG report."""

from __future__ import annotations

from pathlib import Path

from quatd.bench.hil import Settings, hil
from quatd.bench.report import print_summary


def demo(seconds: float = 8.0, out: Path = Path("quatd-demo")) -> int:
    """Run the demo; the report and the JSON go to ``out``.  0 if every sample came back
    corrected to the simulator's truth, its ``dof`` too."""
    print("quatd demo: a simulated 6-DOF table (seismic-like motion, ±12° roll / pitch / yaw)")
    print("streams 4 accelerometers at 4096 Hz over loopback UDP to a real `quatd run`, which")
    print("rotates every sample into the world frame and sends it back, with the table's")
    print("6-DOF motion at a reference point 0.5 m above the sensors (their lever arms")
    print("removed: the rigid-body stage).\n")
    st = Settings(transport="udp", rate=4096, sensors=4, block=8, seconds=seconds, rounds=1,
                  with_relay=True, progress=True, rigid=True)
    res = hil(st, json_path=out / "demo.json", report=out / "demo.png")
    print()
    print_summary(res)
    print(f"\nreport: {res.get('report')}")
    print(f"JSON:   {out / 'demo.json'}")
    # dof: the linear part to 1e-4 g (the ω estimate's own error), the angular to 1 % of
    # its peak (README, "Rigid body")
    ok = (res["samples_lost"] == 0 and res["max_error"] <= 1e-9
          and res["dof_max_error"] <= 1e-4
          and res["dof_angular_max_error"] <= 0.01 * res["peak_angular_acceleration"])
    print("result: every sample corrected to the simulator's truth" if ok else
          "result: LOSS OR ERROR — see the figures above")
    print("\nto watch a running daemon live in a browser: quatd run --config config/sim.toml, "
          "then quatd view --config config/sim.toml and open http://127.0.0.1:8088/")
    return 0 if ok else 1
