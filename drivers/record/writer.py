"""The record sink's writer process: ``python -m quatd.drivers.record.writer FD``.

Reads the sink's messages from the ``SOCK_SEQPACKET`` socket ``FD``: first a JSON header
(the store, the channels, the attributes), answered ``ok`` and the rows the store has
committed (int64) once it is open (or with the reason it cannot be); then messages of rows
(``drivers/record/sink.py``), collected into one chunk of every channel and appended to the
store each time the chunk is full.

Every chunk committed (its rows in every array and the store's ``rows`` attribute set) is
acknowledged on the socket: ``R`` and the rows this writer has committed so far (int64), so
the sink always knows which of the rows it handed over are on disk, and counts the rest as
lost if this process dies.  At end of file (the daemon closed its end, or died: then the
kernel reports ``ECONNRESET`` once, before the messages still queued, when our
acknowledgements lay unread in its socket) the rows held are appended, the metadata
consolidated, and ``D`` with the final count is answered.  A write that fails (a full disk,
a store gone read-only) is answered ``E`` and the reason in one line, and the writer exits
3 without a traceback: the sink says it, and counts the rows not committed.  SIGTERM and
SIGINT are ignored: the daemon says when to stop, by closing.
"""

from __future__ import annotations

import contextlib
import errno
import json
import signal
import socket
import struct
import sys
import traceback

import numpy as np
from quatd.drivers.record.sink import message_layout

from quatd.offline.recording import RecordingStore
from quatd.stream.channels import ChannelSpec
from quatd.stream.support import helper_logging

#: the acknowledgements: rows committed so far (``R``), at the end (``D``); a failure (``E``)
COMMITTED, DONE, FAILED = b"R", b"D", b"E"
#: exit code of a writer that could not write
EXIT_WRITE_FAILED = 3


def describe(exc: BaseException, path: str) -> str:
    """A failure in one line, naming a full disk as such (zarr may wrap the ``OSError``)."""
    seen: BaseException | None = exc
    while seen is not None:
        if isinstance(seen, OSError) and seen.errno in (errno.ENOSPC, errno.EDQUOT):
            return (f"the disk is full ({seen.strerror}) writing {path}: free space there "
                    "or record elsewhere")
        if isinstance(seen, OSError) and seen.errno is not None:
            where = f" ({seen.filename})" if seen.filename else ""
            return f"{seen.strerror}{where} writing {path}"
        seen = seen.__cause__ or seen.__context__
    return f"{type(exc).__name__}: {exc} (writing {path})"


def acknowledge(sock: socket.socket, kind: bytes, rows: int, wait: bool = False) -> None:
    """Tell the sink ``rows`` are committed.  Cumulative, so one lost to a full socket is
    made good by the next (``wait``: the last one, waited for a moment)."""
    with contextlib.suppress(OSError):  # the daemon may be gone, or not reading
        sock.send(kind + struct.pack("<q", rows), 0 if wait else socket.MSG_DONTWAIT)


def main(fd: int) -> int:
    for sig in (signal.SIGTERM, signal.SIGINT, signal.SIGHUP):
        signal.signal(sig, signal.SIG_IGN)
    helper_logging()
    sock = socket.socket(fileno=fd)
    head = json.loads(sock.recv(1 << 24).decode())
    path = str(head["path"])
    specs = [ChannelSpec(name, dtype, tuple(tuple(d) for d in labels), doc)
             for name, dtype, labels, doc in head["specs"]]
    chunk, per = int(head["chunk"]), int(head["rows"])
    try:
        store = RecordingStore(path, specs, int(head["sensors"]), head["attrs"], chunk,
                               head["if_exists"])
    except Exception as exc:
        said = describe(exc, path) if isinstance(exc, OSError) else (
            f"{type(exc).__name__}: {exc}")
        sock.send(said.encode()[:60000])
        return 2
    sock.send(b"ok" + struct.pack("<q", store.rows))
    message, count, views = message_layout(specs, per)
    held = {s.name: np.zeros((chunk, *s.shape), dtype=s.dtype) for s in specs}
    filled = committed = 0
    try:
        reset = False
        while True:
            try:
                got = sock.recv_into(message)
            except ConnectionResetError:
                # the daemon died with our acknowledgements unread in its socket: the
                # kernel says so once, before the messages still queued here (read them)
                if reset:
                    break
                reset = True
                continue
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
                    committed += filled
                    filled = 0
                    acknowledge(sock, COMMITTED, committed)
        store.append(held, filled)
        committed += filled
        filled = 0
        store.close()
    except Exception as exc:
        if not isinstance(exc, OSError):  # not the disk: a fault of ours, shown whole
            traceback.print_exc()
        sock.settimeout(5.0)
        with contextlib.suppress(OSError):
            sock.send(FAILED + describe(exc, path).encode()[:60000])
        acknowledge(sock, COMMITTED, committed, wait=True)
        return EXIT_WRITE_FAILED
    sock.settimeout(5.0)
    acknowledge(sock, DONE, committed, wait=True)
    return 0


if __name__ == "__main__":
    sys.exit(main(int(sys.argv[1])))
