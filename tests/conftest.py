"""Shared test helpers.  scipy is the independent oracle for every rotation."""

from __future__ import annotations

import _posixsubprocess
import os
import subprocess
from pathlib import Path

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

ORDERS6 = ["xyz", "xzy", "yxz", "yzx", "zxy", "zyx"]
_ALIAS = {"body": "xyz", "world": "zyx"}


def scipy_rotation(order: str, angles: np.ndarray) -> Rotation:
    """scipy Rotation for quatd's ``order`` and (roll, pitch, yaw) rows.

    quatd's ``"abc"`` is the product ``Q_a·Q_b·Q_c`` with each axis taking its own angle,
    which is scipy's *intrinsic* sequence ``"ABC"`` with the angles reordered to match.
    """
    o = _ALIAS.get(order, order)
    idx = ["xyz".index(c) for c in o]
    return Rotation.from_euler(o.upper(), np.asarray(angles, dtype=np.float64)[..., idx])


def scipy_apply(order: str, angles: np.ndarray, vectors: np.ndarray,
                inverse: bool = False) -> np.ndarray:
    """Reference body → world (or world → body) for (N, 3) or (N, K, 3) vectors."""
    r = scipy_rotation(order, angles)
    v = np.asarray(vectors, dtype=np.float64)
    if v.ndim == 2:
        return r.apply(v, inverse=inverse)
    return np.stack([r.apply(v[:, m], inverse=inverse) for m in range(v.shape[1])], axis=1)


_ROUTE = ["239.0.0.0/8", "dev", "lo", "src", "127.0.0.1"]


def _multicast_routed() -> bool:
    have = subprocess.run(["ip", "route", "get", "239.74.163.9"], capture_output=True,
                          text=True)
    return " dev lo " in have.stdout


def _route_multicast(config) -> None:
    """Once per run, in the process that runs the session (pytest-xdist's controller, not a
    worker): route 239.0.0.0/8 to lo if it is not, and take it away at the end.  Done in
    each worker, the first worker to finish would take it from the others."""
    config._quatd_route = None
    if hasattr(config, "workerinput") or _multicast_routed():
        return
    r = subprocess.run(["ip", "route", "add", *_ROUTE], capture_output=True, text=True)
    config._quatd_route = True if r.returncode == 0 else r.stderr.strip()


def pytest_unconfigure(config):
    if getattr(config, "_quatd_route", None) is True:
        subprocess.run(["ip", "route", "del", *_ROUTE], capture_output=True)


@pytest.fixture(scope="session")
def multicast_on_loopback():
    """CAN over udp_multicast must stay on this host: 239.0.0.0/8 routed to lo (by the
    session, ``_route_multicast``), else the test is skipped saying why."""
    if not _multicast_routed():
        pytest.skip("cannot route multicast to loopback (ip route add 239.0.0.0/8 dev lo "
                    "src 127.0.0.1 needs root)")


def pytest_configure(config):
    _route_multicast(config)
    config.addinivalue_line(
        "markers", "process: starts a process (a daemon, a server, a fresh interpreter) or "
        "waits in real time; make test-quick leaves these out")
    config.addinivalue_line(
        "markers", "slow: in-process but computes for many seconds (a sweep over every "
        "convention); make test-quick leaves these out")


#: what starts a process: subprocess and multiprocessing both end in fork_exec
_SPAWNERS = [(_posixsubprocess, "fork_exec"), (subprocess, "_fork_exec"), (os, "fork"),
             (os, "posix_spawn"), (os, "posix_spawnp")]


@pytest.fixture(autouse=True)
def _processes_are_marked(request, monkeypatch):
    """A test that starts a process must say so (``@pytest.mark.process``): the quick run
    (``make test-quick``: ``-m "not process"``) is then truly in-process, and a test that
    starts one unmarked fails here, naming what it started."""
    if request.node.get_closest_marker("process") is not None:
        yield
        return
    started: list[str] = []
    for module, name in _SPAWNERS:
        real = getattr(module, name)

        def noted(*args, _real=real, _name=name, **kwargs):
            argv = _argv(args)
            if not argv or Path(argv[0]).name not in _LOOKUPS:
                started.append(f"{_name} {' '.join(argv[:4])}".rstrip())
            return _real(*args, **kwargs)

        monkeypatch.setattr(module, name, noted)
    yield
    if started:
        pytest.fail(f"this test starts processes ({'; '.join(started[:3])}) but is not marked "
                    "@pytest.mark.process", pytrace=False)


#: what ctypes.util.find_library runs to find a shared library (python-can's first import
#: does): a lookup that ends at once, not a process the test starts
_LOOKUPS = {"ldconfig", "gcc", "cc", "ld", "objdump"}


def _argv(args: tuple) -> list[str]:
    """The command line a fork_exec / posix_spawn call runs ([] when not told)."""
    for a in args[:2]:
        if isinstance(a, (list, tuple)) and a and isinstance(a[0], (bytes, str)):
            return [w.decode() if isinstance(w, bytes) else w for w in a]
    return []
