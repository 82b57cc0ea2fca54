"""Capture a bus into a python-can log: ``python -m quatd.drivers.can.capture --bus JSON --out
FILE``.

What ``quatd record --capture FILE`` runs beside the daemon, one per CAN source: a second
member of the source's bus (a udp_multicast group delivers every frame to each member; a
SocketCAN socket sees every frame of the interface) whose frames, with their receive
timestamps, go through ``can.Logger`` into FILE (the format by its suffix: ``.blf``
(default), ``.log`` (candump), ``.asc``, ``.trc``, ``.csv``, ``.mf4``).  A separate process:
python-can's per-frame work never shares the daemon's interpreter.  SIGTERM / SIGINT end
it, once the frames already queued are written and the file is closed; it prints
``{"frames": N}`` at the end.
"""

from __future__ import annotations

import argparse
import json
import signal
import sys

import can
from quatd.drivers.can.bus import raise_rcvbuf


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="quatd.drivers.can.capture")
    ap.add_argument("--bus", required=True, help="python-can bus keywords, JSON")
    ap.add_argument("--out", required=True, help="the log file (format by suffix)")
    ap.add_argument("--rcvbuf", type=int, default=32 << 20, help="receive buffer, bytes")
    args = ap.parse_args(argv)
    stop = False

    def on_signal(_sig: int, _frame: object) -> None:
        nonlocal stop
        stop = True

    for sig in (signal.SIGTERM, signal.SIGINT):
        signal.signal(sig, on_signal)
    n = 0
    try:
        with can.Bus(**json.loads(args.bus)) as bus, can.Logger(args.out) as logger:
            # a frame arrives every ~120 µs at 8 kHz: the buffer rides out a slow write
            raise_rcvbuf(bus, args.rcvbuf)
            print("ready", flush=True)
            while not stop:
                msg = bus.recv(0.2)
                if msg is not None:
                    logger(msg)
                    n += 1
            while (msg := bus.recv(0.0)) is not None:  # what was queued before the signal
                logger(msg)
                n += 1
    except (OSError, ValueError, can.CanError) as exc:
        print(f"capture {args.out}: {exc}", file=sys.stderr)
        return 1
    print(json.dumps({"frames": n}), flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
