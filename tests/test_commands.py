"""Every command the README and the shipped configurations tell a user to run, run.

The commands are extracted from the README (code blocks and inline code) and from the
comments of ``config/*.toml``; each one is run as the user would, one document's commands
in order (a ``quatd run`` or a ``... &`` stays up while the next ones run), and must do what
it says: ``check-config`` says OK, ``run`` becomes ready and answers ``status``, the bench
and the demo exit 0 with their results written, ``python -m quatd.client`` prints the
blocks it receives.  A documented command no runner here knows fails the suite.

So that the suite uses only ephemeral ports and its own folders, the examples are copied to
a temporary ``config/`` with their fixed ports, Unix paths and control sockets replaced, the
same replacements applied to the commands; long runs are shortened (``--seconds``).
"""

from __future__ import annotations

import contextlib
import os
import re
import shlex
import signal
import socket
import subprocess
import sys
import time
from pathlib import Path

import pytest
from quatd.drivers.peer import free_port

#: every test here starts a process (make test-quick leaves them out)
pytestmark = pytest.mark.process

ROOT = Path(__file__).resolve().parent.parent
QUATD = str(Path(sys.executable).with_name("quatd"))
#: how a quatd command starts (the installed entry point, or a quatd module run by Python)
COMMAND = re.compile(r"^(sudo )?(\.venv/bin/)?(quatd |python3? -m quatd)")


def _commands_in(text: str, comment: bool) -> list[str]:
    """Command lines of a code block, or of comments indented as examples (``#   cmd``)."""
    out = []
    for line in text.splitlines():
        line = line.strip()
        if comment:
            if not re.match(r"#\s{2,}\S", line):
                continue
            line = line.lstrip("#").strip()
        if COMMAND.match(line):
            out.append(re.split(r"\s+#", line.removeprefix("sudo "), maxsplit=1)[0].strip())
    return out


def documented() -> list[tuple[str, list[str]]]:
    """(where, commands in order) per README code block, README paragraph and config."""
    found = []
    readme = (ROOT / "README.md").read_text()
    for i, block in enumerate(re.findall(r"```(\w*)\n(.*?)```", readme, flags=re.S)):
        lang, body = block
        if lang in ("", "sh", "console"):
            cmds = _commands_in(body.replace("\\\n", " "), comment=False)
            if cmds:
                found.append((f"README.md code block {i}", cmds))
    prose = re.sub(r"```.*?```", "", readme, flags=re.S)
    inline = [c for c in re.findall(r"`([^`\n]+)`", prose) if COMMAND.match(c)]
    for c in inline:
        found.append((f"README.md: `{c}`", [c.removeprefix("sudo ")]))
    for cfg in sorted((ROOT / "config").glob("*.toml")):
        cmds = _commands_in(cfg.read_text(), comment=True)
        if cmds:
            found.append((f"config/{cfg.name}", cmds))
    return found


class Site:
    """A temporary copy of the examples with their fixed ports and paths replaced."""

    def __init__(self, tmp: Path) -> None:
        self.tmp = tmp
        self.subs = {"127.0.0.1:9100": f"127.0.0.1:{free_port()}",
                     "127.0.0.1:9200": f"127.0.0.1:{free_port()}",
                     "5020": str(free_port(socket.SOCK_STREAM)),
                     "port = 43113": f"port = {free_port()}",
                     "/tmp/quatd-udp-table.out": str(tmp / "udp-table.out")}
        (tmp / "config").mkdir()
        self.sockets: dict[str, Path] = {}
        for f in (ROOT / "config").iterdir():
            if f.suffix == ".dbc":
                (tmp / "config" / f.name).write_bytes(f.read_bytes())
            elif f.suffix == ".toml":
                sock = tmp / f"{f.stem}.sock"
                self.sockets[f"config/{f.name}"] = sock
                text = self.replace(f.read_text())
                line = f'control_socket = "{sock}"'
                text = (text.replace("[daemon]", f"[daemon]\n{line}", 1) if "[daemon]" in text
                        else f"{text}\n[daemon]\n{line}\n")
                (tmp / "config" / f.name).write_text(text)
        # the README's /etc/quatd/quatd.toml is config/sim.toml copied there
        self.sockets["/etc/quatd/quatd.toml"] = self.sockets["config/sim.toml"]

    def replace(self, text: str) -> str:
        for a, b in self.subs.items():
            text = text.replace(a, b)
        return text

    def argv(self, command: str) -> list[str]:
        cmd = self.replace(command).replace("/etc/quatd/quatd.toml", "config/sim.toml")
        cmd = cmd.replace("/run/quatd/<table id>.sock", str(self.sockets["config/sim.toml"]))
        words = shlex.split(cmd.rstrip("&").strip())
        if words[0] in ("quatd", ".venv/bin/quatd"):
            return [QUATD, *words[1:]]
        assert words[1] == "-m", command
        return [sys.executable, *words[1:]]


def _set(argv: list[str], flag: str, value: str) -> list[str]:
    """``argv`` with ``flag value`` (replaced if present)."""
    if flag in argv:
        i = argv.index(flag)
        return [*argv[:i + 1], value, *argv[i + 2:]]
    return [*argv, flag, value]


class Scenario:
    """One document's commands, run in order in ``site``; background processes kept."""

    def __init__(self, site: Site) -> None:
        self.site = site
        self.procs: list[tuple[str, subprocess.Popen]] = []
        self.daemons: dict[str, subprocess.Popen] = {}  # config path → quatd run

    def run(self, command: str) -> None:
        argv = self.site.argv(command)
        tail = " ".join(argv[1:3]) if argv[0] == QUATD else argv[2]
        for key, fn in RUNNERS.items():
            if tail.startswith(key):
                return fn(self, argv, command)
        raise AssertionError(f"no runner for the documented command {command!r}")

    def run_once(self, argv: list[str], timeout: float = 240.0) -> subprocess.CompletedProcess:
        return subprocess.run(argv, cwd=self.site.tmp, capture_output=True, text=True,
                              timeout=timeout)

    def start(self, argv: list[str], name: str, ready: str | None = None,
              env: dict | None = None) -> subprocess.Popen:
        p = subprocess.Popen(argv, cwd=self.site.tmp, stdout=subprocess.PIPE,
                             stderr=subprocess.STDOUT, text=True, env=env)
        self.procs.append((name, p))
        if ready is not None:
            import select

            end = time.monotonic() + 60
            while time.monotonic() < end:
                r, _, _ = select.select([p.stdout], [], [], 1.0)
                if r and ready in p.stdout.readline():
                    return p
                assert p.poll() is None, f"{name} exited: {p.stdout.read()}"
            raise AssertionError(f"{name}: no {ready!r} in 60 s")
        return p

    def daemon(self, config: str) -> subprocess.Popen:
        """The daemon of ``config``, started and ready (sd_notify READY=1)."""
        if config in self.daemons:
            return self.daemons[config]
        notify = self.site.tmp / f"notify-{len(self.daemons)}"
        ns = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM)
        ns.bind(str(notify))
        ns.settimeout(1.0)
        env = {k: v for k, v in os.environ.items() if k != "WATCHDOG_USEC"}
        env["NOTIFY_SOCKET"] = str(notify)
        p = self.start([QUATD, "run", "--config", config], f"quatd run {config}", env=env)
        end = time.monotonic() + 90
        try:
            while time.monotonic() < end:
                assert p.poll() is None, f"quatd run {config} exited: {p.stdout.read()}"
                with contextlib.suppress(TimeoutError):
                    if b"READY=1" in ns.recv(4096):
                        self.daemons[config] = p
                        return p
            raise AssertionError(f"quatd run {config}: not ready in 90 s")
        finally:
            ns.close()

    def close(self) -> None:
        failures = []
        for name, p in reversed(self.procs):
            if p.poll() is None:
                p.send_signal(signal.SIGTERM)
                try:
                    rc = p.wait(20)
                except subprocess.TimeoutExpired:
                    p.kill()
                    p.wait(10)
                    rc = "killed"
                if rc != 0:
                    failures.append(f"{name}: exit {rc} on SIGTERM")
        assert not failures, failures


def _check_config(sc: Scenario, argv: list[str], command: str) -> None:
    r = sc.run_once(argv)
    assert r.returncode == 0 and "OK" in r.stdout, (command, r.stdout, r.stderr)


def _run(sc: Scenario, argv: list[str], command: str) -> None:
    config = argv[argv.index("--config") + 1]
    sc.daemon(config)
    sock = sc.site.sockets[config]
    r = sc.run_once([QUATD, "status", "--socket", str(sock), "--json"], timeout=30)
    assert r.returncode == 0 and '"counters"' in r.stdout, (command, r.stdout, r.stderr)
    if "modbus" in config:  # fed by the controller started before it: samples must flow
        end = time.monotonic() + 20
        while time.monotonic() < end and '"samples_out": 0,' in r.stdout:
            time.sleep(0.5)
            r = sc.run_once([QUATD, "status", "--socket", str(sock), "--json"], timeout=30)
        assert '"samples_out": 0,' not in r.stdout, (command, r.stdout)


def _compile(sc: Scenario, argv: list[str], command: str) -> None:
    r = sc.run_once(argv)
    assert r.returncode == 0, (command, r.stdout, r.stderr)
    assert re.search(r"^(compiled \d+ kernel signatures|nothing to compile) for ", r.stdout,
                     flags=re.M), (command, r.stdout, r.stderr)


def _status(sc: Scenario, argv: list[str], command: str) -> None:
    if "--config" in argv:
        sc.daemon(argv[argv.index("--config") + 1])
    else:  # `quatd status --socket ...` follows `systemctl enable --now quatd`: stand in
        sc.daemon("config/sim.toml")
    r = sc.run_once(argv, timeout=30)
    assert r.returncode == 0 and "samples" in r.stdout, (command, r.stdout, r.stderr)


def _bench(sc: Scenario, argv: list[str], command: str) -> None:
    argv = _set(_set(argv, "--seconds", "1.5"), "--rounds", "1")
    r = sc.run_once(argv, timeout=300)
    assert r.returncode == 0 and "lost 0" in r.stdout, (command, r.stdout, r.stderr)
    if "--json" in argv:
        assert (sc.site.tmp / argv[argv.index("--json") + 1]).stat().st_size > 0
    if "--report" in argv:
        assert (sc.site.tmp / argv[argv.index("--report") + 1]).stat().st_size > 10_000


def _demo(sc: Scenario, argv: list[str], command: str) -> None:
    argv = _set(argv, "--seconds", "2")
    r = sc.run_once(argv, timeout=300)
    assert r.returncode == 0 and "every sample corrected" in r.stdout, (command, r.stdout)
    out = argv[argv.index("--out") + 1] if "--out" in argv else "quatd-demo"
    assert (sc.site.tmp / out / "demo.png").stat().st_size > 10_000


def _client(sc: Scenario, argv: list[str], command: str) -> None:
    # the stream it watches: the daemon this document started, else config/sim.toml's
    config = next(reversed(sc.daemons), "config/sim.toml")
    sc.daemon(config)
    r = sc.run_once([*argv, "--seconds", "3"], timeout=30)
    assert r.returncode == 0, (command, r.stdout, r.stderr)
    counts = [int(m) for m in re.findall(r"(\d+) blocks ", r.stdout)]
    assert counts and max(counts) > 0, (command, r.stdout)
    if "rigid" in config:  # its sink carries the dof channel: the client shows it
        assert "dof = (" in r.stdout, (command, r.stdout)


def _modbus_controller(sc: Scenario, argv: list[str], command: str) -> None:
    sc.start(argv, command, ready="ready")


def _record(sc: Scenario, argv: list[str], command: str) -> None:
    argv = _set(argv, "--seconds", "2")
    r = sc.run_once(argv, timeout=120)
    out = sc.site.tmp / argv[argv.index("--out") + 1]
    assert r.returncode == 0 and (out / "zarr.json").exists(), (command, r.stderr)
    assert "stopped: " in r.stderr and "dropped" not in r.stderr, (command, r.stderr)


def _replay(sc: Scenario, argv: list[str], command: str) -> None:
    r = sc.run_once(_set(argv, "--speed", "0"), timeout=120)
    assert r.returncode == 0 and "every source is finished" in r.stderr, (command, r.stderr)
    if "--record" in argv:
        assert (sc.site.tmp / argv[argv.index("--record") + 1] / "zarr.json").exists()


def _correct(sc: Scenario, argv: list[str], command: str) -> None:
    import glob

    words = []
    for w in argv:  # the shell's globbing, in the scenario's folder
        hits = sorted(glob.glob(str(sc.site.tmp / w))) if "*" in w else []
        words += [str(Path(h).relative_to(sc.site.tmp)) for h in hits] or [w]
    cluster = None
    if "--scheduler" in words:  # the documented `dask scheduler` / `dask worker`, stood in
        from distributed import LocalCluster

        cluster = LocalCluster(n_workers=2, threads_per_worker=1, host="127.0.0.1",
                               dashboard_address=None, scheduler_port=0)
        words = _set(words, "--scheduler", cluster.scheduler_address)
    try:
        r = sc.run_once(words, timeout=240)
    finally:
        if cluster is not None:
            cluster.close()
    assert r.returncode == 0 and " samples in " in r.stdout, (command, r.stdout, r.stderr)
    out = sc.site.tmp / words[words.index("-o") + 1]
    assert list(out.glob("*.done")) if out.is_dir() else out.exists(), (command, r.stdout)


def _doctor(sc: Scenario, argv: list[str], command: str) -> None:
    r = sc.run_once(argv, timeout=240)
    # 0: the configuration agrees with the record, 1: the record contradicts it (the
    # documented example's case); both print a verdict
    assert r.returncode in (0, 1) and "verdict: " in r.stdout, (command, r.stdout, r.stderr)
    if "--png" in argv:
        assert (sc.site.tmp / argv[argv.index("--png") + 1]).stat().st_size > 10_000


def _view(sc: Scenario, argv: list[str], command: str) -> None:
    config = argv[argv.index("--config") + 1]
    sc.daemon(config)
    argv = _set(_set(argv, "--listen", "127.0.0.1:0"), "--seconds", "3")
    r = sc.run_once(argv, timeout=60)
    assert r.returncode == 0 and "view on http://127.0.0.1:" in r.stdout, (command, r.stderr)


RUNNERS = {"check-config": _check_config, "run": _run, "compile": _compile,
           "status": _status,
           "bench hil": _bench, "demo": _demo, "quatd.client": _client,
           "quatd.drivers.modbus.controller": _modbus_controller, "record": _record,
           "replay": _replay, "correct": _correct, "view": _view, "doctor": _doctor}


def test_the_documents_name_commands():
    places = dict(documented())
    assert "config/sim.toml" in places and "config/modbus_tcp.toml" in places
    assert sum(len(c) for c in places.values()) >= 12, places


@pytest.mark.parametrize(("where", "commands"), documented(), ids=lambda v: (
    v if isinstance(v, str) else None))
def test_every_documented_command_works(where, commands, tmp_path, request):
    if any("bench hil" in c and "--transport udp" not in c and "modbus" not in c
           for c in commands):  # the CAN bench: multicast routed to loopback
        request.getfixturevalue("multicast_on_loopback")
    sc = Scenario(Site(tmp_path))
    try:
        for c in commands:
            sc.run(c)
    finally:
        sc.close()
