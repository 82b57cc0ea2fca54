"""The record sink's cost on the daemon, and the record → replay → correct round trip.

On the HIL bench (CAN FD over udp_multicast, the simulated controller in this process),
alternating rounds of the same daemon configuration without and with the ``record`` sink
(``--rounds`` each, each a fresh daemon): the daemon's CPU, the latency p50 / p99 (send of
a block's last sample → its corrected block back), samples lost, the recorder's dropped
count and the writer process's own CPU.  Then one more round records *and* captures the
bus (``python -m quatd.drivers.can.capture``, python-can's ``Logger``, BLF) and the round
trip is checked:

* the recording holds every sample the controller sent;
* ``quatd replay live.blf`` (the capture, through the configured DBC) and ``quatd replay
  live.zarr`` (the recording) through the same configuration publish what the live daemon
  published, bit for bit;
* ``quatd correct live.zarr`` gives it too.

    python benchmarks/record_roundtrip.py [--quick] [--seconds 60] [--rounds 2] [--json P]
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import _results
import numpy as np
import tomli_w

from quatd.bench.hil import Settings, open_peer, run_round
from quatd.bench.process import cpu_seconds
from quatd.bench.report import pooled


def _children(pid: int) -> list[int]:
    try:
        text = Path(f"/proc/{pid}/task/{pid}/children").read_text()
    except OSError:
        return []
    return [int(x) for x in text.split()]


class WriterCpu:
    """The record writer's CPU seconds over a round (sampled each second by the bench)."""

    def __init__(self) -> None:
        self.first: tuple[float, float] | None = None
        self.last: tuple[float, float] | None = None

    def __call__(self, pid: int, elapsed: float) -> None:
        kids = _children(pid)
        if not kids:
            return
        try:
            now = (cpu_seconds(kids[0]), time.monotonic())
        except OSError:
            return
        self.first = self.first or now
        self.last = now

    def percent(self) -> float:
        if not self.first or not self.last or self.last[1] <= self.first[1]:
            return float("nan")
        return (self.last[0] - self.first[0]) / (self.last[1] - self.first[1]) * 100.0


def main(argv: list[str] | None = None) -> dict:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--quick", action="store_true", help="3 s rounds, one each (CI)")
    ap.add_argument("--seconds", type=float, default=60.0)
    ap.add_argument("--rounds", type=int, default=2)
    ap.add_argument("--rate", type=float, default=4096.0)
    ap.add_argument("--sensors", type=int, default=4)
    ap.add_argument("--json", type=Path, default=_results.DIR / "record_roundtrip.json")
    args = ap.parse_args(argv)
    if args.quick:
        args.seconds, args.rounds = 3.0, 1
    from quatd.drivers.sim.source import SimSource

    from quatd.stream.config import validate

    st = Settings(transport="can", rate=args.rate, sensors=args.sensors,
                  seconds=args.seconds, rounds=args.rounds, with_relay=False)
    tmp = Path(tempfile.mkdtemp(prefix="quatd-record-"))
    tr, plain = open_peer(st, tmp)
    import tomllib

    data = tomllib.loads(plain.read_text())
    live = tmp / "live.zarr"
    data["sink"] = [*data["sink"], {"driver": "record", "path": str(live),
                                    "if_exists": "replace"}]
    recorded = tmp / "record.toml"
    recorded.write_text(tomli_w.dumps(data))
    cfg, opts = validate({"table": {"sensors": st.sensors, "sample_rate_hz": st.rate},
                          "source": [{"driver": "sim", "profile": "seismic",
                                      "rotation_deg": st.rotation_deg,
                                      "period_s": max(st.seconds, 4.0)}],
                          "sink": [{"driver": "memory"}]})
    truth = SimSource(opts[("source", 0)], cfg.table).truth(np.arange(int(st.seconds *
                                                                          st.rate)))
    rounds: dict[str, list] = {"plain": [], "record": []}
    writer: list[float] = []
    try:
        for _ in range(args.rounds):
            rounds["plain"].append(run_round("quatd", st, tr, plain, truth))
            w = WriterCpu()
            rounds["record"].append(run_round("quatd", st, tr, recorded, truth, monitor=w))
            writer.append(w.percent())
        # the round trip: record and capture the bus, then replay both and correct
        bus = json.dumps(data["source"][0]["bus"])
        cap = subprocess.Popen([sys.executable, "-m", "quatd.drivers.can.capture", "--bus",
                                bus, "--out", str(tmp / "live.blf")], stdout=subprocess.PIPE,
                               text=True)
        assert cap.stdout.readline().strip() == "ready"
        last = run_round("quatd", st, tr, recorded, truth)
        cap.terminate()
        captured = cap.communicate(timeout=60)[0]
    finally:
        tr.close()
    import xarray as xr

    from quatd.cli import main as quatd

    rec = xr.open_zarr(live)
    n = int(st.seconds * st.rate)
    checks: dict[str, object] = {"recorded_samples": int(rec.sizes["time"]), "sent": n,
                                 "captured": captured.strip()}
    ctl = tmp / "replay.toml"
    replay_data = {**data, "sink": data["sink"][:-1],
                   "daemon": {**data.get("daemon", {}),
                              "control_socket": str(tmp / "replay.sock")}}
    ctl.write_text(tomli_w.dumps(replay_data))
    t0 = time.monotonic()
    rc_blf = quatd(["replay", str(tmp / "live.blf"), "--config", str(ctl), "--record",
                    str(tmp / "blf.zarr"), "--speed", "1"])
    t_blf = time.monotonic() - t0
    rc_zarr = quatd(["replay", str(live), "--config", str(ctl), "--record",
                     str(tmp / "again.zarr"), "--speed", "0"])
    rc_off = quatd(["correct", str(live), "-o", str(tmp / "off.zarr"), "--no-progress"])
    world, status = rec["world"].values, rec["status"].values
    for name, path, rc in (("replay_blf", "blf.zarr", rc_blf),
                           ("replay_zarr", "again.zarr", rc_zarr),
                           ("correct", "off.zarr", rc_off)):
        out = xr.open_zarr(tmp / path)
        same = bool(rc == 0 and np.array_equal(out["world"].values, world, equal_nan=True)
                    and np.array_equal(out["status"].values, status))
        if "seq" in out and name != "correct":
            same = same and np.array_equal(out["seq"].values, rec["seq"].values)
        checks[name] = {"rc": rc, "bit_for_bit": same, "samples": int(out.sizes["time"])}
    checks["replay_blf_seconds"] = t_blf

    def side(kind: str) -> dict:
        rs = rounds[kind]
        return {"cpu_percent": [r.cpu_percent for r in rs],
                "latency_us": pooled([r.latency_us for r in rs]),
                "p99_per_round": [float(np.percentile(r.latency_us, 99)) for r in rs],
                "p50_per_round": [float(np.percentile(r.latency_us, 50)) for r in rs],
                "lost": sum(r.sent - r.received for r in rs)}

    plain_s, rec_s = side("plain"), side("record")
    cpu_ratio = float(np.median(rec_s["cpu_percent"]) / np.median(plain_s["cpu_percent"]))
    print(f"{'':<10} {'CPU %':>14} {'p50 µs':>16} {'p99 µs':>18} {'lost':>5}")
    for name, sd in (("plain", plain_s), ("record", rec_s)):
        print(f"{name:<10} {' / '.join(f'{c:.1f}' for c in sd['cpu_percent']):>14} "
              f"{' / '.join(f'{v:.0f}' for v in sd['p50_per_round']):>16} "
              f"{' / '.join(f'{v:.0f}' for v in sd['p99_per_round']):>18} {sd['lost']:>5}")
    print(f"daemon CPU with the record sink / without: {cpu_ratio:.3f}; the writer process "
          f"{' / '.join(f'{w:.1f}' for w in writer)} % CPU")
    print(f"round trip: {json.dumps(checks)}")
    print(f"last round: sent {last.sent}, received {last.received}")
    return _results.write(args.json, {
        "benchmark": "record_roundtrip", "quick": args.quick, "seconds": st.seconds,
        "rate": st.rate, "sensors": st.sensors, "block": st.block, "plain": plain_s,
        "record": rec_s, "cpu_ratio": cpu_ratio, "writer_cpu_percent": writer,
        "round_trip": checks})


if __name__ == "__main__":
    res = main()
    trip = res["round_trip"]
    ok = (trip["recorded_samples"] == trip["sent"] and res["plain"]["lost"] == 0
          and res["record"]["lost"] == 0
          and all(trip[k]["bit_for_bit"] for k in ("replay_blf", "replay_zarr", "correct")))
    sys.exit(0 if ok else 1)
