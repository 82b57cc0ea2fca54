"""Modbus against a hostile PLC, through a real ``quatd run`` (issue 31: findings 1, 2, 3
and the Modbus half of 10).

The PLC is pyModbusTCP's server (an independent implementation) whose data bank a thread
of this test writes as a PLC program would: each sample's values (accelerations in input
registers, the attitude in holding registers), its fault bits (discrete inputs), then,
``TEAR_S`` later, its counter.  The tearing is forced, not left to chance: the server's
data handler holds chosen replies while the PLC writes (a slow server is legal), so that a
poll is caught in the middle of a sample on every fourth sample of the run:

* *landed*: the next sample lands, whole, right after the poll read one table (the fault
  bits, or the attitude) and before it reads the rest (the issue's "195 of 195");
* *held*: the poll's read of the accelerations, after it saw a new counter, is held until
  the PLC has written the next sample's accelerations (but not yet its counter);
* *raced* (a PLC that breaks the promise ``quiet_s`` documents): the next sample's values
  are written the moment the poll has read a new counter.

Every published sample with status 0 must equal the PLC's sample of its counter (int16
quantisation is exact here: the test compares against scipy's rotation of the very
integers the PLC wrote), and the sample the PLC held when quatd connected is never
published.  The run's length is ``QUATD_TORN_SECONDS`` (default 6 s: some 150 forced
tears of each kind; the issue's 60 s was run once, its figures in the report).
"""

from __future__ import annotations

import os
import re
import socket
import threading
import time
from collections import Counter

import numpy as np
import pytest
from quatd.drivers.peer import free_port

from quatd.client import Subscriber
from quatd.stream.status import Status
from tests.conftest import scipy_apply
from tests.faults import QuatdProcess

K = 4
RATE = 100.0
#: the PLC writes a sample's counter this long after its values
TEAR_S = 0.004
#: what the PLC promises (quatd's default ``quiet_s`` is half the sample period, 5 ms):
#: after writing a counter it leaves its map alone at least this long
PLC_QUIET_S = 0.0055
SECONDS = float(os.environ.get("QUATD_TORN_SECONDS", "6"))
#: the first sample: the 16-bit counter wraps during the run
START = 65_480
COUNTER, WRITING, ACC, ANG, FAULT = 10, 11, 200, 300, 0
#: quatd's results in the PLC: int16 of 0.5 mg (±16.38 g) at 1000.., status, tag, counter
SINK_VALUES, SINK_STATUS, SINK_TAG, SINK_COUNTER = 1000, 1100, 1101, 1102


class _Handler:
    """pyModbusTCP's data handler with the hooks that force the tearing (``Plc``)."""

    @staticmethod
    def make(plc: Plc):
        from pyModbusTCP.server import DataHandler

        class Hooks(DataHandler):
            def read_h_regs(self, address, count, srv_info):
                return plc.on_read("holding", address, count,
                                   lambda: super(Hooks, self).read_h_regs(address, count,
                                                                          srv_info))

            def read_i_regs(self, address, count, srv_info):
                return plc.on_read("input", address, count,
                                   lambda: super(Hooks, self).read_i_regs(address, count,
                                                                          srv_info))

            def read_d_inputs(self, address, count, srv_info):
                return plc.on_read("discrete", address, count,
                                   lambda: super(Hooks, self).read_d_inputs(address, count,
                                                                            srv_info))

            def write_h_regs(self, address, words_l, srv_info):
                plc.on_write(address, words_l)
                return super().write_h_regs(address, words_l, srv_info)

        return Hooks(plc.bank)


class Plc:
    """A PLC that writes a sample at ``RATE``: values, fault bits, then the counter.

    ``counter_table``: where its 16-bit counter is (holding or input register 10);
    ``faults``: sensor (n // 2) % K of every odd sample marked bad in discrete inputs 0..3;
    ``writing``: a ``writing`` field at register 11 of the counter's table, set to the
    sample's number before its values; ``land_after``: the (table, address) after whose
    read the next sample lands whole; ``hostile``: the PLC breaks the quiet-time promise
    (random tear, values of the next sample raced in right after the poll read a new
    counter) instead of holding a field read.
    """

    def __init__(self, counter_table: str = "holding", faults: bool = True,
                 writing: bool = False, land_after: tuple[str, int] | None = None,
                 hostile: bool = False, seed: int = 31, acc_scale: float = 0.0005,
                 big_every: int = 0) -> None:
        from pyModbusTCP.server import DataBank, ModbusServer

        self.counter_table, self.faults, self.writing = counter_table, faults, writing
        self.land_after, self.hostile = land_after, hostile
        #: g per count of the accelerations; every ``big_every``-th sample (0: none) has
        #: 20 g on sensor 0's x axis
        self.acc_scale, self.big_every = acc_scale, big_every
        #: what the PLC read of quatd's sink map each time its counter was written: (tag,
        #: status, the value registers)
        self.results: list[tuple[int, int, list[int]]] = []
        #: answer every read of the accelerations with exception 2 (illegal data address)
        self.refuse_acc = False
        self.rng = np.random.default_rng(seed)
        self.bank = DataBank()
        self.port = free_port(socket.SOCK_STREAM)
        self.server = ModbusServer(host="127.0.0.1", port=self.port, no_block=True,
                                   data_hdl=_Handler.make(self))
        self.cond = threading.Condition()
        #: n -> (accelerations raw (K, 3), attitude raw (3,), fault bits (K,))
        self.samples: dict[int, tuple[np.ndarray, np.ndarray, np.ndarray]] = {}
        self.complete = self.started = self.acc_written = START  # samples, unwrapped
        self.counter_t = 0.0
        self.arm: str | None = None  # landing: None, "armed", "claimed", "done"
        self.hold_for: int | None = None
        self.race_for: int | None = None
        self.raced: int | None = None
        self.counters_served: set[int] = set()
        self.forced: Counter[str] = Counter()
        #: quatd has read the counter: the PLC starts writing a little later, so that
        #: quatd has long held the sample present at connect
        self.connected = threading.Event()
        self.stop = threading.Event()
        self.thread = threading.Thread(target=self._run, name="plc", daemon=True)
        self._new(START)
        self._write_values(START)  # the sample held at connect: its age unknown to quatd
        self._write_counter(START)

    # --- the PLC program -------------------------------------------------------------

    def _new(self, n: int) -> None:
        acc = self.rng.integers(-4000, 4000, size=(K, 3)) * 0.0005 / self.acc_scale  # ±2 g
        acc = np.rint(acc).astype(np.int64)
        if self.big_every and n % self.big_every == 0:
            acc[0] = (round(20.0 / self.acc_scale), 0, 0)  # 20 g along x
        ang = self.rng.integers(-1500, 1500, size=3)  # ±15° in 0.01°
        bad = np.zeros(K, dtype=bool)
        if self.faults and n % 2:
            bad[(n // 2) % K] = True
        self.samples[n] = (acc, ang, bad)

    def _set(self, table: str, address: int, words: list[int]) -> None:
        if table == "holding":
            self.bank.set_holding_registers(address, words)
        else:
            self.bank.set_input_registers(address, words)

    def _write_values(self, n: int) -> None:
        acc, ang, bad = self.samples[n]
        with self.cond:
            self.started = n
        if self.writing:
            self._set(self.counter_table, WRITING, [n & 0xFFFF])
        self.bank.set_input_registers(ACC, [int(v) & 0xFFFF for v in acc.reshape(-1)])
        with self.cond:
            self.acc_written = n
            self.cond.notify_all()
        self.bank.set_holding_registers(ANG, [int(v) & 0xFFFF for v in ang])
        if self.faults:
            self.bank.set_discrete_inputs(FAULT, [bool(b) for b in bad])

    def _write_counter(self, n: int) -> None:
        self._set(self.counter_table, COUNTER, [n & 0xFFFF])
        with self.cond:
            self.complete = n
            self.counter_t = time.monotonic()
            self.cond.notify_all()

    def _run(self) -> None:
        if not self.connected.wait(120) or self.stop.wait(0.2):
            return
        t0 = time.monotonic()
        n = START
        while not self.stop.is_set():
            n += 1
            self._new(n)
            if self.hostile:
                self._hostile(n)
                continue
            due = max(t0 + (n - START) / RATE, self.counter_t + PLC_QUIET_S)
            _sleep_until(due)
            if n % 4 == 1 and self.land_after is not None and self._land(n):
                continue
            self._write_values(n)
            _sleep_until(time.monotonic() + TEAR_S)
            self._write_counter(n)

    def _land(self, n: int) -> bool:
        """Wait (3 ms at most) for a poll to read ``land_after``; while its reply is held,
        write all of sample ``n``."""
        with self.cond:
            self.arm = "armed"
            if not self.cond.wait_for(lambda: self.arm == "claimed", timeout=0.003):
                self.arm = None
                return False
        self._write_values(n)
        self._write_counter(n)
        with self.cond:
            self.arm = "done"
            self.cond.notify_all()
            self.forced["landed"] += 1
        return True

    def _hostile(self, n: int) -> None:
        """Sample ``n`` at any time after the last counter: right away when a poll has just
        read sample ``n - 1``'s counter (a race), else after a random pause."""
        with self.cond:
            raced = self.cond.wait_for(lambda: self.raced == n - 1,
                                       timeout=float(self.rng.uniform(0.001, 0.006)))
        self._write_values(n)
        if raced:
            with self.cond:
                self.forced["raced"] += 1
        _sleep_until(time.monotonic() + float(self.rng.uniform(0.0, 0.008)))
        self._write_counter(n)

    # --- the server's side: hooks on the replies ---------------------------------------

    def on_write(self, address: int, words: list[int]) -> None:
        """quatd's sink writes its values, then status, tag and counter (1100..1102): what
        the PLC reads once the counter moved."""
        if address <= SINK_COUNTER < address + len(words):
            regs = self.bank.get_holding_registers(SINK_VALUES, 3 * K)
            self.results.append((words[SINK_TAG - address], words[SINK_STATUS - address],
                                 list(regs)))

    def on_read(self, table: str, address: int, count: int, read):
        def covers(a: int) -> bool:
            return address <= a < address + count

        if table == self.counter_table and covers(COUNTER):
            ret = read()
            self.connected.set()
            with self.cond:
                n = self.complete
                if n not in self.counters_served and ret.ok and (
                        ret.data[COUNTER - address] == n & 0xFFFF):
                    self.counters_served.add(n)  # the first poll to see sample n
                    if n % 4 == 3 and not self.hostile:
                        self.hold_for = n
                    if n % 4 == 3 and self.hostile:  # the next sample's values, now
                        self.raced = n
                        self.cond.notify_all()
                        self.cond.wait_for(lambda: self.acc_written > n, timeout=0.05)
            return ret
        if table == "input" and covers(ACC):
            if self.refuse_acc:  # as a PLC whose input image is not mapped
                from pyModbusTCP.constants import EXP_DATA_ADDRESS
                from pyModbusTCP.server import DataHandler

                return DataHandler.Return(exp_code=EXP_DATA_ADDRESS)
            with self.cond:
                n = self.hold_for
                if n is not None and n == self.complete == self.started:
                    self.hold_for = None
                    if self.cond.wait_for(lambda: self.acc_written > n, timeout=0.05):
                        self.forced["held"] += 1
            return read()
        if self.land_after is not None and (table, True) == (self.land_after[0],
                                                             covers(self.land_after[1])):
            ret = read()  # what the poll gets: read before the next sample lands
            with self.cond:
                if self.arm == "armed":
                    self.arm = "claimed"
                    self.cond.notify_all()
                    self.cond.wait_for(lambda: self.arm == "done", timeout=0.05)
                    self.arm = None
            return ret
        return read()

    # --- the test's side ---------------------------------------------------------------

    def __enter__(self) -> Plc:
        self.server.start()
        self.thread.start()
        return self

    def halt(self) -> None:
        """The PLC program stops writing samples (its server still answers)."""
        self.stop.set()
        with self.cond:
            self.cond.notify_all()
        if self.thread.is_alive():
            self.thread.join(5)

    def __exit__(self, *exc: object) -> None:
        self.halt()
        self.server.stop()

    def world(self, n: int) -> np.ndarray:
        """Sample ``n`` corrected by scipy from the integers the PLC wrote; NaN for a
        sensor the PLC marked bad."""
        acc, ang, bad = self.samples[n]
        w = scipy_apply("body", np.deg2rad(ang[None] * 0.01), acc[None] * self.acc_scale)[0]
        w[bad] = np.nan
        return w


def _sleep_until(t: float) -> None:
    left = t - time.monotonic()
    if left > 0:
        time.sleep(left)


def source_fields(plc: Plc) -> list[dict]:
    t = plc.counter_table
    out = [{"quantity": "counter", "table": t, "address": COUNTER, "type": "uint16"}]
    if plc.writing:
        out.append({"quantity": "writing", "table": t, "address": WRITING, "type": "uint16"})
    out += [{"quantity": f"accel.{k}.{a}", "table": "input", "address": ACC + 3 * k + i,
             "type": "int16", "scale": plc.acc_scale} for k in range(K)
            for i, a in enumerate("xyz")]
    out += [{"quantity": f"attitude.{a}", "address": ANG + i, "type": "int16", "scale": 0.01}
            for i, a in enumerate(("roll", "pitch", "yaw"))]
    if plc.faults:
        out += [{"quantity": f"fault.{k}", "table": "discrete", "address": FAULT + k}
                for k in range(K)]
    return out


def _toml_fields(fields: list[dict]) -> str:
    def value(v: object) -> str:
        return f'"{v}"' if isinstance(v, str) else repr(v)

    rows = ("  { " + ", ".join(f"{k} = {value(v)}" for k, v in f.items()) + " }"
            for f in fields)
    return "[\n" + ",\n".join(rows) + "\n]"


def torn_config(plc: Plc, address: str) -> str:
    return f"""
[table]
id = "torn"
sensors = {K}
sample_rate_hz = {RATE}
angle_units = "deg"
order = "body"
block_size = 1

[assembler]
join = "seq"

[[source]]
driver = "modbus"
port = {plc.port}
timeout_s = 0.2

[source.registers]
layout = "fields"
fields = {_toml_fields(source_fields(plc))}

[[sink]]
driver = "udp"
address = "{address}"
"""


def _run(plc: Plc, tmp_path, seconds: float = SECONDS) -> tuple[dict, np.ndarray, np.ndarray,
                                                                  np.ndarray]:
    """``quatd run`` against ``plc`` for ``seconds``: its source's counters, and the seq,
    status and world of every sample it published."""
    with Subscriber("127.0.0.1:0") as sub, plc, QuatdProcess(
            tmp_path, torn_config(plc, sub.address)) as q:
        msgs = []
        end = time.monotonic() + seconds
        while time.monotonic() < end:
            m = sub.recv(timeout=0.1)
            if m is not None:
                msgs.append(m)
        src = q.status()["sources"][0]
        assert q.stop() == 0
    if not msgs:
        return src, np.zeros(0, np.int64), np.zeros(0, np.uint16), np.zeros((0, K, 3))
    return (src, np.concatenate([m.seq for m in msgs]),
            np.concatenate([m.status for m in msgs]), np.concatenate([m.data for m in msgs]))


def _wrong(plc: Plc, seq: np.ndarray, status: np.ndarray, world: np.ndarray) -> list:
    """Samples published with status 0 that are not the PLC's sample of their counter."""
    out = []
    for n, st, w in zip(seq, status, world, strict=True):
        if st != 0:
            continue
        n = int(n)
        if n not in plc.samples or plc.samples[n][2].any():
            out.append((n, "status 0, but the PLC marked it bad" if n in plc.samples
                        else "never written"))
        elif not np.allclose(w, plc.world(n), rtol=0, atol=1e-6):
            out.append((n, float(np.max(np.abs(w - plc.world(n))))))
    return out


# --- finding 1 (and 2): a torn read is never published --------------------------------

@pytest.mark.process
@pytest.mark.parametrize(("counter_table", "faults", "land_after"), [
    ("holding", True, ("discrete", FAULT)),
    ("input", False, ("holding", ANG)),
], ids=["fault-bits,counter-holding", "counter-input,attitude-holding"])
def test_a_torn_sample_is_never_published_with_status_0(tmp_path, counter_table, faults,
                                                        land_after):
    """Against a PLC that keeps its quiet-time promise (``quiet_s``, by default half the
    sample period), with every fourth sample landing in the middle of a poll and every
    fourth held across the next sample's values: no published sample with status 0 is
    anything but the PLC's sample of its counter, and the sample held at connect is
    never published."""
    plc = Plc(counter_table, faults=faults, land_after=land_after)
    src, seq, status, world = _run(plc, tmp_path)
    written = plc.complete - START
    wrong = _wrong(plc, seq, status, world)
    good = int(np.count_nonzero(status == 0))
    print(f"\n{counter_table} counter, faults {faults}: {written} samples written, "
          f"{len(seq)} published, {good} with status 0, forced {dict(plc.forced)}, "
          f"quatd {({k: src.get(k, 0) for k in ('samples', 'slow_reads', 'torn_reads')})}, "
          f"wrong {len(wrong)}")
    assert not wrong, wrong[:5]
    assert START not in seq.tolist()  # the sample held at connect: never published
    # the forcing happened as often as designed, and the tears were caught, not published
    designed = written // 4
    assert plc.forced["held"] >= designed // 2, plc.forced
    assert src.get("slow_reads", 0) + src.get("torn_reads", 0) >= plc.forced["held"]
    # not vacuous: samples still come through (the ones quatd could not show it read
    # within quiet_s of their counter changing are dropped: many on a loaded machine)
    assert good >= written // 10, (good, written)
    if faults:
        assert (status & Status.INVALID_INPUT).any()


@pytest.mark.process
def test_with_a_writing_field_a_plc_with_any_timing_is_never_torn(tmp_path):
    """A PLC that breaks the quiet-time promise (its next sample's values written any time
    after the counter, and raced in right after a poll read a new counter on every fourth
    sample): with a ``writing`` field (set before the values) quatd proves each sample
    whole without timing, and drops the torn ones (``torn_reads``)."""
    plc = Plc("holding", faults=True, writing=True, hostile=True)
    src, seq, status, world = _run(plc, tmp_path)
    wrong = _wrong(plc, seq, status, world)
    good = int(np.count_nonzero(status == 0))
    written = plc.complete - START
    print(f"\nwriting field, hostile PLC: {written} written, {len(seq)} published, {good} "
          f"status 0, forced {dict(plc.forced)}, quatd "
          f"{({k: src.get(k, 0) for k in ('samples', 'slow_reads', 'torn_reads')})}, "
          f"wrong {len(wrong)}")
    assert not wrong, wrong[:5]
    assert START not in seq.tolist()
    assert plc.forced["raced"] >= written // 8, plc.forced
    assert src.get("torn_reads", 0) >= plc.forced["raced"]
    assert good >= written // 10, (good, written)


@pytest.mark.process
def test_without_a_writing_field_a_plc_that_breaks_its_quiet_time_can_tear(tmp_path):
    """The documented limit, shown: the same hostile PLC without a ``writing`` field.
    Nothing in the registers tells a value of the next sample from one of this sample's
    when the PLC starts on the next sample sooner than ``quiet_s`` after a counter, so
    samples it raced are published torn.  (What README.md says: such a PLC needs a
    ``writing`` field.)"""
    plc = Plc("holding", faults=False, writing=False, hostile=True)
    _, seq, status, world = _run(plc, tmp_path, seconds=min(SECONDS, 4.0))
    wrong = _wrong(plc, seq, status, world)
    assert plc.forced["raced"] > 10
    assert len(wrong) > 0


# --- finding 3: what the PLC reads is never wrong with status 0 -----------------------

SINK_FIELDS = [{"quantity": f"world.{k}.{a}", "address": SINK_VALUES + 3 * k + i,
                "type": "int16", "scale": 0.0005} for k in range(K)
               for i, a in enumerate("xyz")] + [
    {"quantity": "status", "address": SINK_STATUS, "type": "uint16"},
    {"quantity": "tag", "address": SINK_TAG, "type": "uint16"},
    {"quantity": "counter", "address": SINK_COUNTER, "type": "uint16"}]


def results_config(plc: Plc, sink_fields: list[dict] = SINK_FIELDS) -> str:
    text = torn_config(plc, "127.0.0.1:9")
    return text[:text.index("[[sink]]")] + f"""[[sink]]
driver = "modbus"
port = {plc.port}
timeout_s = 0.2

[sink.registers]
layout = "fields"
fields = {_toml_fields(sink_fields)}
"""


@pytest.mark.process
def test_a_saturated_or_invalid_result_is_never_read_by_the_plc_with_status_0(tmp_path):
    """The PLC's results are int16 of 0.5 mg (±16.38 g): a sample with 20 g on a sensor
    is clipped (to 16.38 g), one the PLC marked bad is NaN, written as 0.  What the PLC
    reads back after each counter write: status 0 only on values that are exactly
    quatd's (to the 0.25 mg of the type), ``SATURATED`` (bit 10) on every clipped or
    NaN one; counted as ``saturated`` (clipped values) and ``invalid_written``."""
    plc = Plc("holding", faults=True, writing=True, acc_scale=0.001, big_every=5)
    with plc, QuatdProcess(tmp_path, results_config(plc)) as q:
        time.sleep(SECONDS)
        plc.halt()
        snap = q.wait_for(lambda s: s["sinks"][0].get("blocks", 0) == len(plc.results)
                          and len(plc.results) > 0, timeout=5)
        sink = snap["sinks"][0]
        assert q.stop() == 0  # (it writes the samples its assembler still held: not counted)
    counted = plc.results[:sink.get("blocks", 0)]
    top = 32767 * 0.0005
    span = plc.complete - START + 1
    clipped = nan = ok = 0
    bad = []
    counts = [0, 0]  # in the results the sink had counted: clipped, NaN
    for i, (tag, status, regs) in enumerate(plc.results):
        n = START + (tag - START) % 65536  # the sample number, unwrapped
        assert n - START < span, (tag, n)
        want = plc.world(n)
        got = np.array([(r - 65536 if r >= 32768 else r) for r in regs]).reshape(K, 3)
        got = got * 0.0005
        over = np.isfinite(want) & (np.abs(want) > top + 0.00025)
        clipped += int(over.sum())
        nan += int(np.isnan(want).sum())
        if i < len(counted):
            counts[0] += int(over.sum())
            counts[1] += int(np.isnan(want).sum())
        if over.any() or np.isnan(want).any():
            if not status & Status.SATURATED:
                bad.append((n, status, "clipped or NaN, not SATURATED"))
        elif status == 0:
            ok += 1
            if np.max(np.abs(got - want)) > 0.00025 + 1e-9:
                bad.append((n, float(np.max(np.abs(got - want)))))
        if status == 0 and (over.any() or np.isnan(want).any()):
            bad.append((n, "read with status 0"))
    print(f"\n{len(plc.results)} results read by the PLC, {ok} good with status 0, "
          f"{clipped} values clipped, {nan} NaN; quatd's sink "
          f"{({k: sink.get(k, 0) for k in ('blocks', 'saturated', 'invalid_written')})}")
    assert not bad, bad[:5]
    assert clipped >= 10 and nan >= 10 and ok >= 50, (clipped, nan, ok)
    assert sink.get("saturated", 0) == counts[0]
    assert sink.get("invalid_written", 0) == counts[1]


@pytest.mark.process
def test_check_config_refuses_a_sink_map_that_cannot_tell_the_plc_a_value_is_bad(
        tmp_path):
    """Without a status field the PLC would take every value as good (a flagged, clipped
    or missing sample among them): ``quatd check-config`` refuses the map, naming it; a
    ``status`` coil (any bit) is enough."""
    import subprocess
    import sys

    from tests.faults import ROOT

    plc = Plc("holding", faults=False, writing=True)
    no_status = [f for f in SINK_FIELDS if f["quantity"] != "status"]
    path = tmp_path / "no_status.toml"
    path.write_text(results_config(plc, no_status))
    r = subprocess.run([sys.executable, "-m", "quatd.cli", "check-config", str(path)],
                       cwd=ROOT, capture_output=True, text=True, timeout=120)
    out = r.stdout + r.stderr
    assert r.returncode != 0, out
    assert "sink.0.registers.fields: a sink map needs a 'status' field" in out, out
    coil = [*no_status, {"quantity": "status", "table": "coil", "address": 9}]
    path.write_text(results_config(plc, coil))
    r = subprocess.run([sys.executable, "-m", "quatd.cli", "check-config", str(path)],
                       cwd=ROOT, capture_output=True, text=True, timeout=120)
    assert r.returncode == 0, r.stdout + r.stderr


@pytest.mark.process  # python-can's import runs ldconfig (ctypes.util.find_library)
def test_the_can_sink_flags_a_clipped_signal_in_the_status_frame_of_its_sample():
    """``config/can_classic.toml``: world vectors as int16 of 0.1 mg (±3.28 g) in a frame
    per sensor, the status in a frame of its own.  A sample with 4 g on sensor 0 (clipped)
    and one whose sensor 2 is NaN (written as 0) get ``SATURATED`` in their status frame,
    decoded by cantools; the others keep status 0.  Counted apart."""
    import tomllib
    import uuid

    import can
    import cantools
    from quatd.drivers.can.sink import CanSink

    from quatd.stream.block import Block
    from quatd.stream.config import validate
    from tests.faults import ROOT

    data = tomllib.loads((ROOT / "config/can_classic.toml").read_text())
    channel = f"quatd-sat-{uuid.uuid4().hex[:8]}"
    for sec in data["source"] + data["sink"]:
        sec["bus"] = {"interface": "virtual", "channel": channel}
    cfg, opts = validate(data, base_dir=ROOT / "config")
    db = cantools.database.load_file(str(ROOT / "config/table_classic.dbc"))
    sink = CanSink(opts[("sink", 0)], cfg.table)
    rx = can.Bus(interface="virtual", channel=channel)
    b = Block(cfg.table.block_size, 4)
    b.n = b.size
    b.seq[:] = np.arange(b.size) + 100
    b.world[:] = 0.5
    b.status[:] = 0
    b.world[3, 0, 0] = 4.0  # beyond 3.2767 g: clipped
    b.world[5, 2, 1] = np.nan
    b.status[5] = Status.INVALID_INPUT
    try:
        sink.warm(b)
        sink.open()
        sink.send(b)
        status, world0 = {}, {}
        while (m := rx.recv(timeout=0.5)) is not None:
            msg = db.get_message_by_frame_id(m.arbitration_id)
            v = msg.decode(m.data)
            if msg.name == "WSTATUS":
                status[v["SEQ"]] = v["STATUS"]
            elif msg.name == "WORLD_S0":
                world0[v["SEQ"]] = v["X"]
    finally:
        rx.shutdown()
        sink.close()
    sat, inv = int(Status.SATURATED), int(Status.INVALID_INPUT)
    assert status == {100 + i: (sat if i == 3 else sat | inv if i == 5 else 0)
                      for i in range(b.size)}, status
    assert world0[103] == pytest.approx(3.2767)
    assert b.status[3] == 0  # the published block itself is not changed
    assert sink.counters.get("saturated") == 1 and sink.counters.get("invalid_written") == 1


# --- finding 10 (Modbus): the request that failed is the one named ---------------------

@pytest.mark.process
def test_an_exception_response_names_the_request_that_failed(tmp_path):
    """The PLC refuses the read of the accelerations (input registers 200..211, exception
    2): the log names that request, its table and addresses and its place in the poll,
    not the first request of the batch (the counter at 10)."""
    plc = Plc("holding", faults=True, writing=True)
    plc.refuse_acc = True
    with Subscriber("127.0.0.1:0") as sub, plc, QuatdProcess(
            tmp_path, torn_config(plc, sub.address)) as q:
        snap = q.wait_for(lambda s: s["sources"][0].get("exceptions", 0) >= 3, timeout=30)
        assert q.stop() == 0
    assert snap["sources"][0].get("exceptions", 0) >= 3
    assert snap["counters"]["samples_out"] == 0  # no sample published without its values
    log = q.log.read_text()
    assert re.search(r"exception response 2 \(illegal data address\) to a read of input "
                     r"registers 200\.\.211 \(request \d of \d\)", log), log[-2000:]
    assert not re.search(r"registers at \d", log)  # the old wording: the first request
