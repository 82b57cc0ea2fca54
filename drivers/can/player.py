"""Play a python-can log onto a bus: ``python -m quatd.drivers.can.player FILE --bus JSON``.

What ``quatd replay`` runs for a CAN log (BLF, ASC, candump ``.log``, TRC, CSV, MF4: any
format ``can.LogReader`` reads): the frames of the configured input layouts (``--ids``) are
sent in order at the recorded pace (``can.MessageSync``), ``--speed`` times it, or as fast
as the bus takes them (``--speed 0``); every other frame is skipped and counted, by why:
a data frame of an id no input layout has (another ECU's, quatd's own output captured
beside them) under ``skipped``, a remote frame (a request for an id's data, carrying none:
also one of an input id) under ``remote``, an error frame under ``error_frames``.  It prints
one JSON line at the end, ``{"sent": N, "skipped": {"0x123": n, ...}, "remote": {"0x100":
n, ...}, "error_frames": n}``, and says on stderr what it skipped that was not another id's
data.  Exit 2 when the file cannot be read or holds no data frame of the layouts (the
message names the file and what it holds).
"""

from __future__ import annotations

import argparse
import json
import sys
from collections import Counter
from collections.abc import Iterator

import can


def frames(path: str, wanted: set[int], skipped: Counter, speed: float,
           remote: Counter | None = None, errors: Counter | None = None) -> Iterator[
        can.Message]:
    """The log's data frames of ``wanted`` ids, their timestamps divided by ``speed``; the
    others counted by id: remote frames in ``remote``, error frames in ``errors``, data
    frames of other ids in ``skipped``."""
    first = None
    remote = Counter() if remote is None else remote
    errors = Counter() if errors is None else errors
    for msg in can.LogReader(path):
        if msg.is_error_frame or msg.is_remote_frame or msg.arbitration_id not in wanted:
            kind = errors if msg.is_error_frame else remote if msg.is_remote_frame else skipped
            kind["error" if msg.is_error_frame else f"0x{msg.arbitration_id:X}"] += 1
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
    remote: Counter = Counter()
    errors: Counter = Counter()
    sent = 0
    try:
        with can.Bus(**json.loads(args.bus)) as bus:
            messages = frames(args.file, wanted, skipped, args.speed, remote, errors)
            for msg in can.MessageSync(messages, timestamps=args.speed > 0, gap=0.0):
                bus.send(msg)
                sent += 1
    except (OSError, ValueError, can.CanError) as exc:
        print(f"{args.file}: cannot be replayed: {exc}", file=sys.stderr)
        return 2
    print(json.dumps({"sent": sent, "skipped": dict(skipped), "remote": dict(remote),
                      "error_frames": errors["error"]}), flush=True)
    for line in _not_data(remote, errors, wanted):
        print(f"{args.file}: skipped {line}", file=sys.stderr, flush=True)
    if not sent:
        held = [*(f"data frames of {', '.join(sorted(skipped))}" for _ in [0] if skipped),
                *_not_data(remote, errors, wanted)]
        print(f"{args.file}: no data frame of the configured input layouts (ids "
              f"{', '.join(f'0x{i:X}' for i in sorted(wanted))}); the file has "
              f"{'; '.join(held) or 'no frames'}", file=sys.stderr)
        return 2
    return 0


def _not_data(remote: Counter, errors: Counter, wanted: set[int]) -> list[str]:
    """The skipped frames that carried no data, said by what they were."""
    out = []
    for kind, of in ((True, "an input layout's id"), (False, "an id no input layout has")):
        ids = sorted((k for k in remote if (int(k, 16) in wanted) == kind), key=lambda k:
                     int(k, 16))
        if ids:
            out.append(f"{sum(remote[k] for k in ids)} remote frames (requests for data, "
                       f"carrying none) of {of}: {', '.join(f'{k} ({remote[k]})' for k in ids)}")
    if errors["error"]:
        out.append(f"{errors['error']} error frames")
    return out


if __name__ == "__main__":
    sys.exit(main())
