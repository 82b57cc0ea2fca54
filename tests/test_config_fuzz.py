"""check-config and run agree: generated configuration files (the shipped examples and the
drivers' samples, one key changed to a hostile value, removed, or a section repeated) are
each checked, and every one check-config accepts is started as ``quatd run`` starts it.

A file accepted and then refused at start-up because of what it says is a defect (issue 24
finding 4: a socket buffer of 2^31, a bogus multicast interface, an empty CAN bus table,
...).  The only start-up failures allowed are those outside the file (a port another
process holds), said in one line naming the section.  Fixed ports of the examples are moved
to free ones first, so that the machine's own state does not decide."""

from __future__ import annotations

import copy
import logging
import random
import shutil
import tomllib
from pathlib import Path

import pytest
import tomli_w
from quatd.drivers.peer import free_port

from quatd.service import daemon as daemon_mod
from quatd.service.daemon import Daemon
from quatd.stream.config import ConfigError, load_config

ROOT = Path(__file__).resolve().parent.parent
#: values a careless or hostile file holds
HOSTILE = [0, -1, 1, 3, 2**31, 2**63, 1e300, -1e-300, 0.5, "", "x", "4", "../../x",
           "0.0.0.0", "239.1.2.3", "127.0.0.1:0", True, False, [], {}, [1, 2, 3], 65536,
           "float32", "ring", "holding", "udp_multicast", "virtual", "nan-ish"]
FILES = 320


def _bases(tmp: Path) -> list[tuple[str, dict, Path]]:
    """(name, data, folder for relative paths) of every example, its ports freed.  The
    folders are copies in ``tmp``: a file's relative paths (a recording, a mutated output
    path) land there, never in the checkout."""
    out = []
    config = tmp / "config"
    shutil.copytree(ROOT / "config", config)
    for f in sorted(config.glob("*.toml")):
        text = f.read_text()
        for fixed in ("9100", "9200", "5020"):
            text = text.replace(fixed, str(free_port()))
        text = text.replace("/tmp/quatd-udp-table.out", str(tmp / "udp.out"))
        out.append((f.name, tomllib.loads(text), f.parent))
    drivers = tmp / "drivers"
    shutil.copytree(ROOT / "drivers", drivers, ignore=shutil.ignore_patterns(
        "__pycache__", "*.zarr"))
    for f in sorted(drivers.glob("*/sample.toml")):
        data = tomllib.loads(f.read_text())
        data.setdefault("source", [{"driver": "sim", "realtime": False}])
        data.setdefault("sink", [{"driver": "memory"}])
        data["table"] = {"sensors": 2, "block_size": 8}
        for sec in data.get("source", []) + data.get("sink", []):
            if sec.get("driver") == "udp":
                sec["address"] = f"127.0.0.1:{free_port()}"
            if sec.get("driver") == "modbus":
                sec["mode"], sec["port"] = "server", 0
        out.append((f"drivers/{f.parent.name}/sample.toml", data, f.parent))
    return out


def _leaves(node, path=()):
    if isinstance(node, dict):
        for k, v in node.items():
            yield from _leaves(v, (*path, k))
    elif isinstance(node, list) and node and all(isinstance(x, dict) for x in node):
        for i, v in enumerate(node):
            yield from _leaves(v, (*path, i))
    else:
        yield path


def _mutate(data: dict, rng: random.Random) -> tuple[dict, str]:
    d = copy.deepcopy(data)
    paths = [p for p in _leaves(d) if p]
    path = rng.choice(paths)
    parent = d
    for k in path[:-1]:
        parent = parent[k]
    what = rng.random()
    key = path[-1]
    if what < 0.75:
        value = _edge(parent[key], rng) if rng.random() < 0.6 else rng.choice(HOSTILE)
        parent[key] = value
        change = f"{'.'.join(map(str, path))} = {value!r}"
    elif what < 0.85 and isinstance(parent, dict):
        del parent[key]
        change = f"{'.'.join(map(str, path))} removed"
    elif what < 0.95 and isinstance(parent, dict):
        parent[f"{key}_x"] = 1
        change = f"unknown key beside {'.'.join(map(str, path))}"
    else:
        kind = rng.choice(["source", "sink"])
        d[kind] = [*d[kind], copy.deepcopy(d[kind][0])]
        change = f"{kind}.0 repeated"
    return d, change


def _edge(old: object, rng: random.Random) -> object:
    """A value of the same type as ``old`` at an edge of what it may be."""
    if isinstance(old, bool):
        return not old
    if isinstance(old, int):
        return rng.choice([0, 1, -1, 2, old * 2, old + 1, 2**16, 2**31 - 1, 2**32, 4096])
    if isinstance(old, float):
        return rng.choice([0.0, 1e-9, 1e-3, 0.1, 1.0, 60.0, 1e9, -1.0, old * 10, old / 10])
    if isinstance(old, str):
        return rng.choice(["", old + "x", old.upper(), "a" * 200, "xyz", "world", "sample",
                           "239.74.163.9", "127.0.0.1:0", "unix:/tmp/q-fuzz.sock"])
    if isinstance(old, list):
        return old[:1] if rng.random() < 0.5 else old * 2
    return old


@pytest.fixture(scope="module")
def bases(tmp_path_factory, multicast_on_loopback):
    return _bases(tmp_path_factory.mktemp("bases"))


@pytest.fixture(autouse=True)
def no_real_time(monkeypatch):
    """The test process is not the daemon: affinity, SCHED_FIFO and mlockall are not
    applied to it (``quatd.service.rt`` is tested on its own)."""
    for name in ("set_affinity", "set_fifo", "lock_memory"):
        monkeypatch.setattr(daemon_mod.rt, name, lambda *a: True)


@pytest.mark.process
def test_check_config_and_run_agree_on_generated_files(bases, tmp_path, caplog):
    rng = random.Random(2024)
    accepted = refused = 0
    disagree = []
    for i in range(FILES):
        name, data, folder = bases[i % len(bases)]
        mutated, change = _mutate(data, rng)
        mutated.setdefault("daemon", {})
        if isinstance(mutated["daemon"], dict):
            mutated["daemon"]["control_socket"] = str(tmp_path / f"c{i}.sock")
        # a fresh copy of the file's folder each time: what one run leaves (a recording)
        # is no state for the next
        run_dir = tmp_path / f"case-{i}"
        shutil.copytree(folder, run_dir)
        path = run_dir / ".fuzz.toml"
        try:
            text = tomli_w.dumps(mutated)
        except Exception:  # not TOML at all (None inside, say): nothing to check
            continue
        path.write_text(text)
        try:
            try:
                load_config(path)
            except ConfigError as exc:
                assert exc.problems and all("\n" not in p for p in exc.problems), change
                refused += 1
                continue
            accepted += 1
            caplog.clear()
            d = Daemon(path)
            with caplog.at_level(logging.ERROR, logger="quatd"):
                rc = d.start()
            if rc is None:
                d._shutdown()
            elif not _outside_the_file(d.startup_error or ""):
                disagree.append(f"{name}: {change}: {d.startup_error}")
        finally:
            shutil.rmtree(run_dir, ignore_errors=True)
    assert not disagree, "\n".join(disagree)
    assert accepted >= 60 and refused >= 60, (accepted, refused)
    assert accepted + refused >= 200
    print(f"{accepted} accepted and started, {refused} refused")


def _outside_the_file(error: str) -> bool:
    """A start-up failure the file is not to blame for: a port held elsewhere."""
    return "\n" not in error and "Address already in use" in error and (
        error.startswith(("source.", "sink.", "stage.", "daemon.")))
