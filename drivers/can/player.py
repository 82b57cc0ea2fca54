"""Play a python-can log onto a bus: ``python -m quatd.drivers.can.player FILE --bus JSON``.

What ``quatd replay`` runs for a CAN log (BLF, ASC, candump ``.log``, TRC, CSV, MF4: any
format ``can.LogReader`` reads): the frames of the configured input layouts (``--ids``) are
sent in order at the recorded pace (``can.MessageSync``), ``--speed`` times it, or as fast
as the bus takes them (``--speed 0``); every other frame (another ECU's, quatd's own output
captured beside them) is skipped and counted by id.  It prints one JSON line at the end:
``{"sent": N, "skipped": {"0x123": n, ...}}``.  Exit 2 when the file cannot be read or holds
no frame of the layouts (the message names the file and the ids it has).
"""

from __future__ import annotations

import argparse
import json
import sys
from collections import Counter
from collections.abc import Iterator

import can


def frames(path: str, wanted: set[int], skipped: Counter, speed: float) -> Iterator[
        can.Message]:
    """The log's frames of ``wanted`` ids, their timestamps divided by ``speed``."""
    first = None
    for msg in can.LogReader(path):
        if msg.is_error_frame or msg.is_remote_frame or msg.arbitration_id not in wanted:
            skipped[f"0x{msg.arbitration_id:X}"] += 1
            continue
        if speed > 0:
            first = msg.timestamp if first is None else first
            msg.timestamp = first + (msg.timestamp - first) / speed
        yield msg


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="quatd.drivers.can.player")
    ap.add_argument("file")
    ap.add_argument("--bus", required=True, help="python-can bus keywords, JSON")
    ap.add_argument("--ids", required=True, help="comma-separated input frame ids (hex)")
    ap.add_argument("--speed", type=float, default=1.0)
    args = ap.parse_args(argv)
    wanted = {int(x, 16) for x in args.ids.split(",") if x}
    skipped: Counter = Counter()
    sent = 0
    try:
        with can.Bus(**json.loads(args.bus)) as bus:
            messages = frames(args.file, wanted, skipped, args.speed)
            for msg in can.MessageSync(messages, timestamps=args.speed > 0, gap=0.0):
                bus.send(msg)
                sent += 1
    except (OSError, ValueError, can.CanError) as exc:
        print(f"{args.file}: cannot be replayed: {exc}", file=sys.stderr)
        return 2
    print(json.dumps({"sent": sent, "skipped": dict(skipped)}), flush=True)
    if not sent:
        print(f"{args.file}: no frame of the configured input layouts (ids "
              f"{', '.join(f'0x{i:X}' for i in sorted(wanted))}); the file has "
              f"{', '.join(sorted(skipped)) or 'no frames'}", file=sys.stderr)
        return 2
    return 0


if __name__ == "__main__":
    sys.exit(main())
