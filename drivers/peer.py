"""The bench's view of a transport: the controller's side of it, and its bare relay.

``quatd bench hil`` is the simulated controller: it streams samples over a real transport
to a real ``quatd run`` and receives the corrected blocks back, then does the same against
a relay that sends every frame back unchanged (the floor).  What is transport-specific
lives with the transport, in ``quatd.drivers.<transport>.peer``, found by name through the
entry-point group ``quatd.bench_peers`` (a site package can add its own, as for drivers)::

    [project.entry-points."quatd.bench_peers"]
    can = "quatd.drivers.can.peer:CanPeer"

A peer gives the daemon's configuration as data (``sections``: its ``[[source]]`` and
``[[sink]]`` tables and what the transport needs of ``[table]``; the bench adds the rest
and validates the whole with the configuration models), the relay's command line, and the
controller's sending and receiving.
"""

from __future__ import annotations

import abc
import argparse
import signal
import socket
from dataclasses import dataclass
from importlib.metadata import entry_points
from pathlib import Path
from typing import Any, ClassVar, NoReturn

import numpy as np

GROUP = "quatd.bench_peers"


@dataclass(frozen=True)
class PeerSettings:
    """What a peer needs of the bench's settings."""

    rate: float
    sensors: int
    block: int
    #: the daemon woken by every frame (a CAN source also takes one frame per read)
    wake_per_frame: bool = False
    #: the rigid-body stage on: a peer that can carries ``dof`` back too
    rigid: bool = False


class Peer(abc.ABC):
    """One transport's controller side (see the module doc)."""

    #: the largest sensor count the transport's bench layout carries (None: any)
    max_sensors: ClassVar[int | None] = None

    def __init__(self, st: PeerSettings, tmp: Path) -> None:
        self.st = st
        self.tmp = tmp

    @abc.abstractmethod
    def sections(self) -> dict[str, Any]:
        """``{"source": [...], "sink": [...]}`` and optionally ``"table"`` keys the
        transport needs (the bench sets ``id``, ``sensors``, the rate and the block size)."""

    @abc.abstractmethod
    def relay_cmd(self) -> list[str]:
        """The relay's command line (it prints ``ready`` once listening; SIGTERM ends it)."""

    def reset(self) -> None:
        """Before each round (a fresh daemon or relay starts counting from 0)."""

    @abc.abstractmethod
    def send(self, s: int, body: np.ndarray, angles: np.ndarray) -> float:
        """Send sample ``s`` (body (K, 3), angles (3,) rad); the wall-clock time
        (``time.time()``) it went to the socket, after the controller's own encoding, or NaN
        while it waits in an unsent datagram or block."""

    @abc.abstractmethod
    def poll(self, timeout: float, sink: list) -> None:
        """Receive for up to ``timeout`` s: append ``(seq, receive time, world (K, 3) or
        None, dof (6,) or None)`` per sample received (world None: the relay's copy, not a
        corrected value; dof None: not carried)."""

    def close(self) -> None:
        """Release sockets, buses and servers."""


def find_peer(name: str) -> type[Peer]:
    """The peer registered as ``name``; ``LookupError`` naming the known ones."""
    eps = {ep.name: ep for ep in entry_points(group=GROUP)}
    if name not in eps:
        raise LookupError(f"no bench peer for transport {name!r} (known: "
                          f"{', '.join(sorted(eps)) or 'none installed'})")
    cls = eps[name].load()
    if not (isinstance(cls, type) and issubclass(cls, Peer)):
        raise LookupError(f"bench peer {name!r} ({eps[name].value}) is not a Peer")
    return cls


def peer_names() -> list[str]:
    return sorted(ep.name for ep in entry_points(group=GROUP))


def free_port(kind: int = socket.SOCK_DGRAM) -> int:
    """A port free on 127.0.0.1 now (for the bench's own endpoints)."""
    with socket.socket(socket.AF_INET, kind) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def relay_args(module: str, doc: str, argv: list[str] | None,
               *options: tuple[str, dict[str, Any]]) -> argparse.Namespace:
    """A relay's command line (``python -m module``, ``options`` as ``add_argument`` flags
    and keywords), parsed; from then on SIGTERM and SIGINT end it with exit 0."""
    ap = argparse.ArgumentParser(prog=f"python -m {module}", description=doc.splitlines()[0])
    for flag, kw in options:
        ap.add_argument(flag, **kw)
    args = ap.parse_args(argv)

    def stop(*_: object) -> NoReturn:
        raise SystemExit(0)

    signal.signal(signal.SIGTERM, stop)
    signal.signal(signal.SIGINT, stop)
    return args
