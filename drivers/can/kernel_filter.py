"""Kernel-side frame filter for python-can's udp_multicast interface (classic BPF).

udp_multicast delivers every frame on the group to every bus — our own output included —
and python-can unpacks each in Python (≈ 6 µs) before anyone can look at its ID.  This
attaches a socket filter that drops, in the kernel, the datagrams whose CAN arbitration id
is not wanted.  It reads the id where python-can's msgpack encoding puts it (``pack_message``:
a map whose first entries are ``timestamp`` as float64 and then ``arbitration_id``) and
accepts every datagram whose prefix is not laid out that way, so a sender that encodes
differently is never silently lost: userspace still checks every id it receives.  A
datagram too short to hold that prefix (under 36 bytes; no python-can frame is) is dropped:
a classic BPF load beyond the packet ends the program with "drop".

SocketCAN needs none of this: it has kernel filters of its own (python-can ``can_filters``).
"""

from __future__ import annotations

import ctypes
import socket
import struct

SO_ATTACH_FILTER = 26
UDP_HEADER = 8  # a UDP socket's filter sees the UDP header before the payload
_TS_TYPE, _ID_KEY, _ID = 11, 20, 35  # offsets in the msgpack payload (see module doc)

LDB, LDH, LDW = 0x30, 0x28, 0x20  # BPF_LD | size | BPF_ABS
JEQ, JGT, JA, RET = 0x15, 0x25, 0x05, 0x06  # BPF_JMP | op | BPF_K, BPF_RET | BPF_K


def _program(accept_ids: list[int] | None) -> list[tuple[int, int, int, int]]:
    """(code, jt, jf, k) instructions; ``accept_ids=None`` (or empty) drops everything.

    Classic BPF only jumps forward; ``jt`` / ``jf`` count instructions after the next one.
    """
    if not accept_ids:
        return [(RET, 0, 0, 0)]
    b = UDP_HEADER
    check = 14
    drop = check + len(accept_ids)
    accept = drop + 1

    def to(target: int, here: int) -> int:
        return target - here - 1

    prog = [
        (LDB, 0, 0, b + _TS_TYPE),  # 0
        (JEQ, 0, to(accept, 1), 0xCB),  # 1  float64 timestamp, else not our layout: accept
        (LDB, 0, 0, b + _ID_KEY),  # 2
        (JEQ, 0, to(accept, 3), 0xAE),  # 3  fixstr(14) "arbitration_id"
        (LDB, 0, 0, b + _ID),  # 4  a positive fixint id, or the msgpack type of the id
        (JGT, 0, to(check, 5), 0x7F),  # 5  fixint: A is the id
        (JEQ, to(9, 6), 0, 0xCC),  # 6  uint8
        (JEQ, to(11, 7), 0, 0xCD),  # 7  uint16
        (JEQ, to(13, 8), to(accept, 8), 0xCE),  # 8  uint32 (extended ids); else accept
        (LDB, 0, 0, b + _ID + 1),  # 9
        (JA, 0, 0, to(check, 10)),  # 10
        (LDH, 0, 0, b + _ID + 1),  # 11
        (JA, 0, 0, to(check, 12)),  # 12
        (LDW, 0, 0, b + _ID + 1),  # 13
    ]
    for n, cid in enumerate(accept_ids):
        prog.append((JEQ, to(accept, check + n), 0, cid))
    prog.append((RET, 0, 0, 0))  # drop
    prog.append((RET, 0, 0, 0xFFFFFFFF))  # accept
    return prog


def attach(sock: socket.socket, accept_ids: list[int] | None) -> None:
    """Attach the filter to ``sock`` (replacing any previous one)."""
    prog = _program(sorted(set(accept_ids or [])))
    raw = b"".join(struct.pack("HBBI", *ins) for ins in prog)
    buf = ctypes.create_string_buffer(raw, len(raw))
    fprog = struct.pack("HL", len(prog), ctypes.addressof(buf))
    sock.setsockopt(socket.SOL_SOCKET, SO_ATTACH_FILTER, fprog)


def bus_socket(bus: object) -> socket.socket | None:
    """The UDP socket under a python-can udp_multicast bus, if that is what ``bus`` is."""
    return getattr(getattr(bus, "_multicast", None), "_socket", None)
