"""The record sink's writer process: ``python -m quatd.drivers.record.writer FD``.

Reads the sink's messages from the ``SOCK_SEQPACKET`` socket ``FD``: first a JSON header
(the store, the channels, the attributes), answered ``ok`` once the store is open (or with
the reason it cannot be); then messages of rows (``drivers/record/sink.py``), collected
into one chunk of every channel and appended to the store each time the chunk is full.  At
end of file (the daemon closed its end, or died) the rows held are appended, the metadata
consolidated, and ``done`` is answered.  SIGTERM and SIGINT are ignored: the daemon says
when to stop, by closing.
"""

from __future__ import annotations

import contextlib
import json
import signal
import socket
import sys

import numpy as np
from quatd.drivers.record.sink import message_layout

from quatd.offline.recording import RecordingStore
from quatd.stream.channels import ChannelSpec


def main(fd: int) -> int:
    for sig in (signal.SIGTERM, signal.SIGINT, signal.SIGHUP):
        signal.signal(sig, signal.SIG_IGN)
    sock = socket.socket(fileno=fd)
    head = json.loads(sock.recv(1 << 24).decode())
    specs = [ChannelSpec(name, dtype, tuple(tuple(d) for d in labels), doc)
             for name, dtype, labels, doc in head["specs"]]
    chunk, per = int(head["chunk"]), int(head["rows"])
    try:
        store = RecordingStore(head["path"], specs, int(head["sensors"]), head["attrs"],
                               chunk, head["if_exists"])
    except Exception as exc:
        sock.send(f"{type(exc).__name__}: {exc}".encode()[:60000])
        return 2
    sock.send(b"ok")
    message, count, views = message_layout(specs, per)
    held = {s.name: np.zeros((chunk, *s.shape), dtype=s.dtype) for s in specs}
    filled = 0
    while True:
        got = sock.recv_into(message)
        if got == 0:
            break
        m = int(count[0])
        taken = 0
        while taken < m:  # rows may cross the chunk's end
            k = min(m - taken, chunk - filled)
            for name, view in views:
                held[name][filled:filled + k] = view[taken:taken + k]
            filled += k
            taken += k
            if filled == chunk:
                store.append(held, filled)
                filled = 0
    store.append(held, filled)
    store.close()
    with contextlib.suppress(OSError):  # the daemon may not have waited
        sock.send(b"done")
    return 0


if __name__ == "__main__":
    sys.exit(main(int(sys.argv[1])))
