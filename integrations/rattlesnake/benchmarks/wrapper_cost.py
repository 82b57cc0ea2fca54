"""What the in-process wrapper costs: 4 triaxials, 2048 Hz, frames of 1024 samples.

The backend is Rattlesnake's own state-space virtual hardware (``StateSpaceAcquisition``,
an .npz of A, B, C, D with one C row per channel: 12 accelerometer rows, 3 attitude rows in
degrees, a status row), read as Rattlesnake's acquisition process reads it (one
``read()`` per frame, paced in real time), unwrapped and wrapped
(``quatd_rattlesnake.wrapper.wrap``, ``write = "lever"``: rotation and the rigid-body fit),
in alternating rounds.  The cost is the process CPU time per frame (``time.process_time``:
the pacing sleeps do not count), wrapped minus unwrapped, as a share of one core over the
frame's 0.5 s.  The wrapper's ``apply`` alone is also timed (``perf_counter``, median).

    python benchmarks/wrapper_cost.py [--rounds 6] [--frames 10] [--json out.json]
"""

from __future__ import annotations

import argparse
import json
import multiprocessing as mp
import os
import statistics
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

os.environ.setdefault("QT_QPA_PLATFORM", "offscreen")

RATE, FRAME, K = 2048, 1024, 4


def channels():
    from rattlesnake.components.utilities import Channel

    def ch(node, d, unit, fb=None):
        return Channel(node, d, "", "", "", "1000", unit, "", "", "", "", "", "", "-10",
                       "10", "DC", "", "", fb, fb, "", "")

    out = [ch(str(k + 1), d, "g") for k in range(K) for d in ("X+", "Y+", "Z+")]
    out += [ch("100", d, "deg") for d in ("RX+", "RY+", "RZ+")]
    out += [ch("300", "status", "bits")]
    out += [ch(str(201 + j), "drive", "V", "daq") for j in range(3)]
    return out


def model(path: Path, n_channels: int) -> None:
    """A stable 12-state model; C rows give the sensors ~1 g on z and a few degrees."""
    rng = np.random.default_rng(0)
    n = 12
    a = -np.diag(rng.uniform(2, 40, n)) + rng.normal(0, 0.5, (n, n))
    b = rng.normal(0, 1, (n, 3))
    c = rng.normal(0, 0.1, (n_channels, n))
    d = np.zeros((n_channels, 3))
    d[-3:] = np.eye(3)
    np.savez(path, A=a, B=b, C=c, D=d)


def way_config(folder: Path):
    from quatd_rattlesnake.config import WayConfig

    (folder / "quatd.toml").write_text(f"""[table]
sensors = {K}
sample_rate_hz = {RATE}
order = "body"
units = "g"
angle_units = "deg"
gravity = 1.0
position = [[0.8, 0, 0], [0, 0.8, 0], [-0.8, 0, 0], [0, -0.8, 0]]
""")
    sensors = "\n".join(f'[[sensor]]\nchannels = ["{k + 1}:X+", "{k + 1}:Y+", "{k + 1}:Z+"]'
                        for k in range(K))
    (folder / "way.toml").write_text(f"""quatd = "quatd.toml"
way = "in-process"
write = "lever"
status = "300:status"
[attitude]
channels = ["100:RX+", "100:RY+", "100:RZ+"]
{sensors}
""")
    return WayConfig.load(folder / "way.toml")


def main() -> int:
    ap = argparse.ArgumentParser()
    ap.add_argument("--rounds", type=int, default=6)
    ap.add_argument("--frames", type=int, default=10, help="frames per variant per round")
    ap.add_argument("--json", default=None)
    args = ap.parse_args()
    from rattlesnake.components.state_space_virtual_hardware import StateSpaceAcquisition
    from rattlesnake.components.utilities import DataAcquisitionParameters

    from quatd_rattlesnake.wrapper import wrap

    tmp = Path(tempfile.mkdtemp(prefix="wrapper-cost-"))
    chans = channels()
    model(tmp / "model.npz", len(chans))
    cfg = way_config(tmp)
    daq = DataAcquisitionParameters(chans, RATE, FRAME, FRAME, 5, str(tmp / "model.npz"),
                                    ["e"], np.ones((len(chans), 1), dtype=bool), 1, 1)
    q: mp.Queue = mp.Queue()
    plain = StateSpaceAcquisition(str(tmp / "model.npz"), q)
    wrapped = wrap(StateSpaceAcquisition, cfg)(str(tmp / "model.npz"), q)
    for hw in (plain, wrapped):
        hw.set_up_data_acquisition_parameters_and_channels(daq, chans)
        hw.start()
    zeros = np.zeros((3, FRAME))

    def cpu_per_frame(hw) -> float:
        t = time.process_time()
        for _ in range(args.frames):
            q.put(zeros)
            hw.read()
        return (time.process_time() - t) / args.frames

    cpu_per_frame(plain)
    cpu_per_frame(wrapped)        # compiles and warms the kernels
    diffs, base = [], []
    for _ in range(args.rounds):
        a, b = cpu_per_frame(plain), cpu_per_frame(wrapped)
        base.append(a)
        diffs.append(b - a)
    # apply alone
    frame = np.asarray(plain.read() if q.put(zeros) is None else None)
    times = []
    for _ in range(200):
        f = frame.copy()
        t = time.perf_counter()
        wrapped.quatd.apply(f)
        times.append(time.perf_counter() - t)
    frame_s = FRAME / RATE
    res = {"rate_hz": RATE, "frame": FRAME, "sensors": K, "write": "lever",
           "rounds": args.rounds, "frames_per_round": args.frames,
           "backend_cpu_per_frame_ms": 1e3 * statistics.median(base),
           "wrapper_cpu_per_frame_ms": 1e3 * statistics.median(diffs),
           "wrapper_share_of_a_core_pct": 100 * statistics.median(diffs) / frame_s,
           "apply_median_ms": 1e3 * statistics.median(times),
           "apply_share_of_a_core_pct": 100 * statistics.median(times) / frame_s,
           "loadavg": os.getloadavg()}
    print(json.dumps(res, indent=1))
    if args.json:
        Path(args.json).write_text(json.dumps(res, indent=1))
    return 0 if res["wrapper_share_of_a_core_pct"] <= 1.0 else 1


if __name__ == "__main__":
    sys.exit(main())
