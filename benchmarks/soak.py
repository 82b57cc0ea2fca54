"""Soak: 10 minutes at 4096 Hz, 4 sensors, block 8, CAN FD over udp_multicast (not in CI).

Reports lost samples, max error, the daemon's RSS over time (``/proc/PID/status`` VmRSS every
10 s) and latency percentiles per minute; writes ``benchmarks/results/soak.json``.  To tell
where a latency excursion comes from it also records, per 10 s window: end-to-end p99 and
max, how late the controller itself sent (a late controller sends a burst), and the daemon's
page faults, context switches and its own block-time maximum (from its control socket).

    python benchmarks/soak.py [--minutes 10] [--transport can]
"""

from __future__ import annotations

import argparse
import json
import tempfile
from pathlib import Path

import numpy as np
from quatd.drivers.sim.source import SimSource

from quatd.bench.hil import TRANSPORTS, Settings, run_round
from quatd.service.control import query
from quatd.stream.config import validate

RESULTS = Path(__file__).resolve().parent / "results"


def rss_kb(pid: int) -> int:
    for line in Path(f"/proc/{pid}/status").read_text().splitlines():
        if line.startswith("VmRSS:"):
            return int(line.split()[1])
    return 0


def proc_counts(pid: int) -> dict:
    """Cumulative page faults (minor, major) and context switches of ``pid``."""
    f = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
    out = {"minflt": int(f[7]), "majflt": int(f[9])}
    for line in Path(f"/proc/{pid}/status").read_text().splitlines():
        if line.startswith(("voluntary_ctxt", "nonvoluntary_ctxt")):
            k, v = line.split(":")
            out[k] = int(v)
    return out


def daemon_view(tmp: Path) -> dict:
    """The daemon's own cumulative block-time and in-daemon latency maxima, µs."""
    try:
        snap = query(str(tmp / "ctl.sock"), timeout=0.5)
    except OSError:
        return {}
    return {"block_time_max_us": snap["block_time_us"]["max"],
            "in_daemon_latency_max_us": snap["latency_us"]["max"]}


def windows(r, seconds: float = 10.0) -> list[dict]:
    """End-to-end p99 / max and the controller's send lateness per ``seconds`` window."""
    out = []
    for w in range(int(np.ceil(r.latency_t.max() / seconds)) if len(r.latency_t) else 0):
        sel = (r.latency_t >= w * seconds) & (r.latency_t < (w + 1) * seconds)
        if sel.any():
            lat, late = r.latency_us[sel], r.send_late_us[sel]
            out.append({"t_s": w * seconds, "p99_us": float(np.percentile(lat, 99)),
                        "max_us": float(lat.max()),
                        "send_late_p99_us": float(np.percentile(late, 99)),
                        "send_late_max_us": float(late.max())})
    return out


def main(argv: list[str] | None = None) -> dict:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--minutes", type=float, default=10.0)
    ap.add_argument("--transport", default="can", choices=sorted(TRANSPORTS))
    ap.add_argument("--rate", type=float, default=4096.0)
    args = ap.parse_args(argv)
    st = Settings(transport=args.transport, rate=args.rate, sensors=4, block=8,
                  seconds=args.minutes * 60, rounds=1, with_relay=False)
    tmp = Path(tempfile.mkdtemp(prefix="quatd-soak-"))
    tr = TRANSPORTS[st.transport](st, tmp)
    cfg, opts = validate({"table": {"sensors": 4, "sample_rate_hz": st.rate},
                          "source": [{"driver": "sim", "profile": "seismic",
                                      "rotation_deg": 12.0, "period_s": 20.0}],
                          "sink": [{"driver": "memory"}]})
    n = int(st.seconds * st.rate)
    truth = SimSource(opts[("source", 0)], cfg.table).truth(np.arange(n))
    rss: list[tuple[float, int]] = []
    daemon: list[dict] = []

    def monitor(pid: int, elapsed: float) -> None:
        if not rss or elapsed - rss[-1][0] >= 10.0:
            rss.append((elapsed, rss_kb(pid)))
            daemon.append({"t_s": elapsed, **proc_counts(pid), **daemon_view(tmp)})

    try:
        r = run_round("quatd", st, tr, tmp, truth, monitor=monitor)
    finally:
        tr.close()
    minutes = []
    for m in range(int(np.ceil(args.minutes))):
        sel = (r.latency_t >= 60 * m) & (r.latency_t < 60 * (m + 1))
        lat = r.latency_us[sel]
        if len(lat):
            minutes.append({"minute": m + 1, "blocks": len(lat),
                            "p50_us": float(np.percentile(lat, 50)),
                            "p99_us": float(np.percentile(lat, 99)),
                            "max_us": float(lat.max())})
    after_warmup = [kb for t, kb in rss if t >= 30.0] or [kb for _, kb in rss]
    out = {"transport": st.transport, "rate_hz": st.rate, "minutes": args.minutes,
           "samples_sent": r.sent, "samples_lost": r.sent - r.received,
           "max_error": r.max_error, "cpu_percent": r.cpu_percent,
           "rss_kb": rss, "rss_growth_after_warmup_kb": (after_warmup[-1] - after_warmup[0])
           if after_warmup else None, "latency_per_minute": minutes,
           "p99_last_over_first": minutes[-1]["p99_us"] / minutes[0]["p99_us"]
           if len(minutes) > 1 else None,
           "windows_10s": windows(r), "daemon_10s": daemon}
    RESULTS.mkdir(parents=True, exist_ok=True)
    (RESULTS / "soak.json").write_text(json.dumps(out, indent=2))
    print(json.dumps({k: v for k, v in out.items() if k != "rss_kb"}, indent=2))
    return out


if __name__ == "__main__":
    main()
