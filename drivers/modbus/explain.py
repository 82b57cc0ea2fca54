"""What ``check-config`` says of a Modbus section: its map's problems (key paths named), the
request plan (``check-config --explain``), and an RTU line's capacity against the table's
rate."""

from __future__ import annotations

from quatd.drivers.modbus.config import ModbusConfig, ModbusSinkConfig
from quatd.drivers.modbus.fields import BIT_TABLES, map_problems
from quatd.drivers.modbus.maps import section_map
from quatd.drivers.modbus.plan import (
    Planner,
    SerialLine,
    cycle,
    reply_bytes,
    request_bytes,
    rtu_capacity,
)
from quatd.drivers.modbus.slots import map_problems as preset_problems

from quatd.stream.channels import resolve
from quatd.stream.config import TableConfig


def _values(options: ModbusConfig) -> list[str] | None:
    return getattr(options, "values", None)


def section_problems(options: ModbusConfig, table: TableConfig, direction: str,
                     channels=None) -> list[str]:
    """Everything that keeps this section's map from working, naming the key."""
    regs = options.registers
    values = _values(options)
    problems: list[str] = []
    if regs.layout == "fields" and values is not None:
        return ["values: a fields map names its quantities in registers.fields (values is "
                "for the ring / latest presets)"]
    if regs.layout != "fields":
        if direction == "in" and regs.layout == "ring" and regs.write_ahead >= regs.slots:
            return [f"registers.write_ahead: must be below slots ({regs.slots}) so some "
                    f"slot is always safe to read, got {regs.write_ahead}"]
        problems += preset_problems(regs, table.sensors, direction,
                                    len(values) if values else None)
        if problems:
            return problems
    fm = section_map(regs, table.sensors, direction, values)

    def channel_ok(ref: str) -> str | None:
        try:
            resolve(ref, channels or {})
        except KeyError as exc:
            return str(exc.args[0])
        return None

    if regs.quiet_s is not None and (direction != "in" or fm.slots > 1
                                     or fm.writing is not None):
        problems.append("registers.quiet_s: only for a one-slot source map without a "
                        "'writing' field (a ring trusts write_ahead; 'writing' needs no "
                        "timing)")
    if regs.layout == "fields":
        problems += map_problems(fm, table.sensors, direction, channel_ok)
        if fm.slots > 1 and direction == "in" and fm.write_ahead >= fm.slots:
            problems.append(f"registers.write_ahead: must be below slots ({fm.slots}), got "
                            f"{fm.write_ahead}")
    if options.mode == "server" and any(f.bit for f in fm.fields):
        problems.append("registers: coils and discrete inputs are for a client talking to a "
                        "controller's bits; quatd's server serves registers only")
    if options.mode == "server" and regs.layout == "fields":
        clash = _shared_addresses(fm)
        if clash is not None:
            problems.append(f"registers: register {clash} is both a holding and an input "
                            "register of this map, and quatd's server serves one block for "
                            "both (move one, or use client mode)")
    if direction == "out" and fm.slots > 1 and fm.slots <= table.block_size:
        # a reader never trusts the oldest slot (the writer may be rewriting it), so a ring
        # of exactly one block would lose one sample of every block
        problems.append(f"registers.slots: the ring must hold a whole block and more "
                        f"(> {table.block_size} slots; 4 blocks leave the reader time)")
    if problems or options.transport != "rtu" or options.mode != "client":
        return problems
    cap = rtu_capacity(_line(options), Planner(fm, direction, options.max_registers,
                                                options.max_fill), direction,
                       table.block_size)
    if cap < table.sample_rate_hz and not options.allow_overload:
        problems.append(
            f"RTU at {options.baudrate} baud ({_frame(options)}) carries at most "
            f"{cap:.0f} samples/s of this map; {table.sample_rate_hz:g} configured (a "
            "faster line, fewer or narrower fields, a lower rate, or allow_overload = true)")
    return problems


def _line_s_per_sample(options: ModbusConfig, table: TableConfig, direction: str) -> float:
    """Serial line time one sample of this section's map takes at best."""
    fm = section_map(options.registers, table.sensors, direction, _values(options))
    n, reqs = cycle(Planner(fm, direction, options.max_registers, options.max_fill),
                    direction, table.block_size)
    return _line(options).requests_s(reqs, direction == "out") / n


def shared_line_problems(sections: list[tuple[str, ModbusConfig]],
                         table: TableConfig) -> list[str]:
    """RTU client sections on one serial port share one line (one master, one request at
    a time): the same line settings, and together no more than it carries."""
    lines: dict[str, list[tuple[str, ModbusConfig]]] = {}
    for key, o in sections:
        if o.transport == "rtu" and o.mode == "client":
            lines.setdefault(str(o.serial_port), []).append((key, o))
    problems = []
    for port, users in lines.items():
        if len(users) < 2:
            continue
        keys = ", ".join(k for k, _ in users)
        settings = {(o.baudrate, o.parity, o.stopbits) for _, o in users}
        if len(settings) > 1:
            named = ", ".join(f"{b} {_frame_of(p, s)}" for b, p, s in sorted(settings))
            problems.append(f"{keys}: share the serial port {port} with different line "
                            f"settings ({named}): one line has one")
            continue
        if any(o.allow_overload for _, o in users):
            continue
        per_sample = sum(_line_s_per_sample(o, table, "out" if k.startswith("sink") else "in")
                         for k, o in users)
        cap = 1.0 / per_sample
        if cap < table.sample_rate_hz:
            o = users[0][1]
            problems.append(
                f"{keys}: share the RTU line {port} ({o.baudrate} baud {_frame(o)}), which "
                f"carries at most {cap:.0f} samples/s of their maps together; "
                f"{table.sample_rate_hz:g} configured (a faster line, a line each, fewer "
                "or narrower fields, a lower rate, or allow_overload = true)")
    return problems


def _frame_of(parity: str, stopbits: int) -> str:
    return f"8{parity}{stopbits}"


def _shared_addresses(fm) -> int | None:
    """The first register a map uses in both the holding and the input table, if any."""
    used: dict[str, set[int]] = {"holding": set(), "input": set()}
    fields = [*fm.fields, *([fm.counter] if fm.counter is not None else [])]
    for f in fields:
        slots = range(fm.slots) if f is not fm.counter else range(1)
        for s in slots:
            used[f.table].update(range(f.address + s * fm.stride,
                                       f.address + s * fm.stride + f.words))
    both = used["holding"] & used["input"]
    return min(both) if both else None


def _line(options: ModbusConfig) -> SerialLine:
    return SerialLine(options.baudrate, options.parity, options.stopbits,
                      options.turnaround_ms / 1000)


def _frame(options: ModbusConfig) -> str:
    return _frame_of(options.parity, options.stopbits)


def explain_section(options: ModbusConfig, table: TableConfig, direction: str) -> list[str]:
    """The request plan of one poll (source) or one block (sink), in words."""
    fm = section_map(options.registers, table.sensors, direction, _values(options))
    planner = Planner(fm, direction, options.max_registers, options.max_fill)
    n, reqs = cycle(planner, direction, table.block_size)
    write = isinstance(options, ModbusSinkConfig)
    regs = sum(r.count for r in reqs if r.table not in BIT_TABLES)
    bits = sum(r.count for r in reqs if r.table in BIT_TABLES)
    # bytes on the wire: MBAP (7) + PDU for TCP; address + PDU + CRC for RTU
    pdu = sum(request_bytes(r, write) + reply_bytes(r, write) for r in reqs)
    extra = 7 * 2 * len(reqs) if options.transport == "tcp" else 3 * 2 * len(reqs)
    what = "writes" if write else "reads"
    lines = [f"{len(fm.fields)} fields a slot, {fm.slots} slot{'s' * (fm.slots > 1)}"
             + (f" every {fm.stride} registers" if fm.slots > 1 else "")
             + f"; {'a block' if write else 'a poll'} of {n} sample{'s' * (n > 1)}: "
             f"{len(reqs)} {what}, {regs} registers"
             + (f" and {bits} bit{'s' * (bits > 1)}" if bits else "")
             + f", {pdu + extra} bytes"]
    lines += [f"  {'write' if write else 'read'} {r.table} {r.address}..{r.address + r.count - 1}"
              f" ({r.count}){'' if r.unit < 0 else f' unit {r.unit}'}" for r in reqs[:12]]
    if len(reqs) > 12:
        lines.append(f"  … {len(reqs) - 12} more")
    if options.transport == "rtu":
        line = _line(options)
        t = line.requests_s(reqs, write)
        lines.append(f"RTU {options.baudrate} baud {_frame(options)}: {t * 1e3:.1f} ms of "
                     f"line time, at most {n / t:.0f} samples/s (the table: "
                     f"{table.sample_rate_hz:g})")
    return lines
