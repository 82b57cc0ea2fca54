"""Per-field register maps: each field a quantity at an address, with its type, byte/word
order, scale and offset (as Telegraf's modbus input and Home Assistant describe a map).

A map (``FieldMap``) is its one ``counter`` field plus the fields of a *slot*; a ring
repeats the slot fields every ``stride`` registers for ``slots`` slots (sample n in slot
``(n mod 2^bits) % slots``, bits the counter's width, as a writer with a wrapping counter
computes it); a ``latest`` map is one slot.  The ``ring`` / ``latest`` presets of
``RegisterMap`` expand into field lists that put the same registers on the wire as before.

Quantities
    source: ``counter`` (required: how a reader knows a sample is new), ``timestamp``
    (seconds, per slot; default the counter over the sample rate), ``accel.K.x|y|z``
    (every one of the table's sensors), ``attitude.roll|pitch|yaw`` (the table's angle
    units), and optionally ``fault`` / ``fault.K``: the controller's own word that the
    sample (or sensor K's reading) is bad, any value but 0, often a discrete input or a
    coil; such a reading is published as NaN, so the corrected sample is flagged
    ``INVALID_INPUT``, never passed on as good;
    ``writing`` (optional, one-slot maps): the number of the sample the controller is
    writing, set *before* its values (the counter, after them, then equals it): with it a
    reader proves a sample whole without any assumption on the controller's timing;
    sink: ``counter`` (samples written so far, advanced after the slots), ``tag`` (the
    sample number modulo the type's range), ``status`` (the ``quatd.Status`` bits), and any
    channel element the pipeline offers (``world.0.x``, ``dof.rx``).

Orders name a value's big-endian bytes ``A B C D`` (64-bit: words of ``AB CD EF GH``):
16-bit types ``AB`` (Modbus standard) or ``BA``; wider ones ``ABCD`` (most significant word
first), ``CDAB`` (words reversed), ``BADC`` (bytes swapped in each word), ``DCBA`` (both).
Physical value = raw · scale + offset.
"""

from __future__ import annotations

import math
import re
from dataclasses import dataclass
from typing import Any, Literal

from pydantic import Field, model_validator

from quatd.stream.config import Strict

TYPES = ("int16", "uint16", "int32", "uint32", "int64", "uint64", "float32", "float64")
#: registers per value of each type
WORDS = {"int16": 1, "uint16": 1, "int32": 2, "uint32": 2, "int64": 4, "uint64": 4,
         "float32": 2, "float64": 4}
ORDERS16, ORDERS = ("AB", "BA"), ("ABCD", "CDAB", "BADC", "DCBA")
AXES, ANGLES = ("x", "y", "z"), ("roll", "pitch", "yaw")
REGISTER_TABLES = ("holding", "input")
BIT_TABLES = ("coil", "discrete")


class FieldSpec(Strict):
    """One field of a register map (a ``fields`` entry)."""

    quantity: str
    #: ``coil``: a sink's status bit (``status.N``, or ``status``: any bit), written with
    #: function 15, or a source's ``fault`` bit, read with function 1; ``discrete``: a
    #: source's ``fault`` bit read from discrete inputs (function 2).  ``type`` and
    #: ``order`` do not apply to bits
    table: Literal["holding", "input", "coil", "discrete"] = "holding"
    address: int = Field(ge=0, le=65535)
    type: Literal["int16", "uint16", "int32", "uint32", "int64", "uint64", "float32",
                  "float64"] = "float32"
    #: default ``AB`` for 16-bit types, ``ABCD`` for wider ones
    order: Literal["AB", "BA", "ABCD", "CDAB", "BADC", "DCBA"] = "ABCD"
    scale: float = 1.0
    offset: float = 0.0
    #: unit id of this field's requests (default: the section's ``device_id``)
    unit: int | None = Field(None, ge=0, le=247)

    @model_validator(mode="before")
    @classmethod
    def _default_order(cls, data: Any) -> Any:
        typ = data.get("type", "float32") if isinstance(data, dict) else None
        if isinstance(typ, str) and typ in WORDS and data.get("order") is None:
            # (any other type is refused by its own check, naming it)
            data = {**data, "order": "AB" if WORDS[typ] == 1 else "ABCD"}
        return data

    @model_validator(mode="after")
    def _check(self) -> FieldSpec:
        w = WORDS[self.type]
        if (self.order in ORDERS16) != (w == 1):
            raise ValueError(f"order: {self.type} is {w} register{'s' * (w > 1)}: "
                             f"{' or '.join(ORDERS16 if w == 1 else ORDERS)}, not "
                             f"{self.order!r}")
        if not math.isfinite(self.scale) or self.scale == 0:
            raise ValueError(f"scale: a finite, non-zero factor, got {self.scale}")
        if not math.isfinite(self.offset):
            raise ValueError(f"offset: must be finite, got {self.offset}")
        if self.bit:
            w = 1
        if self.address + w > 65536:
            raise ValueError(f"address: a {self.type} at {self.address} ends past register "
                             "65535")
        return self

    @property
    def bit(self) -> bool:
        """A coil or a discrete input: one bit, not a register."""
        return self.table in BIT_TABLES

    @property
    def words(self) -> int:
        """Registers (a bit: one bit address)."""
        return 1 if self.bit else WORDS[self.type]


@dataclass(frozen=True)
class FieldMap:
    """A map ready to plan and code: the counter, the slot fields, the ring shape."""

    counter: FieldSpec | None
    fields: tuple[FieldSpec, ...]
    slots: int = 1
    #: registers between one slot's fields and the next slot's (0 for one slot)
    stride: int = 0
    #: ring source: samples the writer may fill before it advances the counter
    write_ahead: int = 0
    #: each slot field's key path in the configuration, for messages
    keys: tuple[str, ...] = ()
    counter_key: str = "counter"
    #: one-slot source: the sample the controller is writing, set before its values
    writing: FieldSpec | None = None
    writing_key: str = "writing"

    @property
    def counter_bits(self) -> int:
        return 16 * self.counter.words if self.counter is not None else 32

    def slot_of(self, n: int) -> int:
        """The slot sample ``n`` (unwrapped) lives in."""
        return (n % (1 << self.counter_bits)) % self.slots

    def end(self) -> int:
        """One past the highest register the map uses (what a server must serve)."""
        ends = [f.address + f.words + (self.slots - 1) * self.stride for f in self.fields]
        ends += [f.address + f.words for f in self.checks()]
        return max(ends)

    def checks(self) -> list[FieldSpec]:
        """The counter and the ``writing`` field, those of them the map has."""
        return [f for f in (self.counter, self.writing) if f is not None]

    def tables(self) -> list[tuple[str, int]]:
        """The (table, unit) of every field, unit -1 for the section's ``device_id``."""
        fs = [*self.fields, *self.checks()]
        return list(dict.fromkeys((f.table, _unit(f)) for f in fs))

    def spans(self, slot: int) -> list[tuple[str, int, int, int]]:
        """(table, unit or -1, address, registers) of each field of ``slot``."""
        base = slot * self.stride
        return [(f.table, _unit(f), f.address + base, f.words) for f in self.fields]


def _unit(f: FieldSpec) -> int:
    """A field's unit id, -1 for the section's ``device_id``."""
    return -1 if f.unit is None else f.unit


def _quantity_problems(fm: FieldMap, sensors: int, direction: str,
                       channel_ok) -> list[tuple[str, str]]:
    """(key path, problem) for quantities of the wrong kind, missing or given twice."""
    out: list[tuple[str, str]] = []
    seen: dict[str, int] = {}
    for i, f in enumerate(fm.fields):
        q, key = f.quantity, fm.keys[i]
        twice = f"bit {q}" if f.bit else q  # a status word and its coils
        if twice in seen:
            out.append((key, f"quantity: {q!r} is already {fm.keys[seen[twice]]}"))
        seen[twice] = i
        fault = re.fullmatch(r"fault(\.(\d+))?", q)
        if q == "counter":
            out.append((key, f"quantity: one counter per map, and {fm.counter_key} is it"))
        elif q == "writing":
            out.append((key, f"quantity: one 'writing' field per map, and {fm.writing_key} "
                        "is it"))
        elif direction == "in" and fault:
            if fault.group(2) is not None and int(fault.group(2)) >= sensors:
                out.append((key, f"quantity: sensor {fault.group(2)} of a {sensors}-sensor "
                            "table"))
        elif f.bit and direction == "in":
            out.append((key, f"table: a source reads a bit ({f.table}) only as 'fault' or "
                        "'fault.K' (the controller's word that a reading is bad)"))
        elif f.table == "discrete":
            out.append((key, "table: discrete inputs are read-only in Modbus (a sink writes "
                        "its status bits as coils)"))
        elif f.table == "coil" and not re.fullmatch(r"status(\.([0-9]|1[0-5]))?", q):
            out.append((key, "table: a coil carries a sink's status bit (quantity "
                        "'status.N', N 0..15, or 'status': any bit set)"))
        elif direction == "in":
            m = re.fullmatch(r"accel\.(\d+)\.([xyz])", q)
            if m and int(m.group(1)) >= sensors:
                out.append((key, f"quantity: sensor {m.group(1)} of a {sensors}-sensor "
                            "table"))
            elif not m and q != "timestamp" and not (
                    q.startswith("attitude.") and q[9:] in ANGLES):
                out.append((key, f"quantity: a source field carries counter, writing, "
                            f"timestamp, accel.K.x|y|z, attitude.roll|pitch|yaw or fault[.K], "
                            f"not {q!r}"))
        elif f.table == "coil":
            pass  # a status bit, checked above
        else:
            if f.table != "holding":
                out.append((key, "table: a sink writes holding registers (input registers "
                            "are read-only in Modbus)"))
            if q not in ("tag", "status"):
                why = channel_ok(q)
                if why:
                    out.append((key, f"quantity: {why}"))
    if direction == "in":
        if fm.counter is None:
            out.append(("fields", "a source map needs a field of quantity 'counter' (how a "
                        "reader knows a sample is new)"))
        want = [f"accel.{k}.{a}" for k in range(sensors) for a in AXES]
        want += [f"attitude.{a}" for a in ANGLES]
        missing = [q for q in want if q not in seen]
        if missing:
            out.append(("fields", f"missing {', '.join(missing[:6])}"
                        f"{' …' if len(missing) > 6 else ''}"))
    c = fm.counter
    if c is not None:
        if c.bit:
            out.append((fm.counter_key, "table: a counter is a register (holding or "
                        "input), not a bit"))
        elif c.type not in ("uint16", "uint32", "uint64") or c.scale != 1 or c.offset != 0:
            out.append((fm.counter_key, "counter: an unsigned integer (uint16, uint32, "
                        "uint64) without scale or offset"))
        if direction == "out" and c.table != "holding":
            out.append((fm.counter_key, "table: a sink writes holding registers"))
    w = fm.writing
    if w is not None:
        if direction == "out":
            out.append((fm.writing_key, "quantity: 'writing' is a source's field (the "
                        "sample the controller is writing, set before its values)"))
        elif fm.slots > 1:
            out.append((fm.writing_key, "quantity: 'writing' is for a one-slot map (a "
                        "ring's reader trusts write_ahead instead)"))
        elif w.bit:
            out.append((fm.writing_key, "table: 'writing' is a register (holding or "
                        "input), not a bit"))
        elif c is not None and (w.type, w.order, w.scale, w.offset) != (
                c.type, c.order, 1.0, 0.0):
            out.append((fm.writing_key, f"writing: the counter's type and order ({c.type} "
                        f"{c.order}), without scale or offset"))
    if direction == "out" and not any(f.quantity == "status" for f in fm.fields):
        out.append(("fields", "a sink map needs a 'status' field (a register, or a coil: "
                    "any bit): without it the controller cannot tell a flagged, clipped or "
                    "missing sample from a good one, and takes every value as good"))
    return out


def map_problems(fm: FieldMap, sensors: int, direction: str, channel_ok=lambda q: None,
                 where: str = "registers") -> list[str]:
    """Everything wrong with a map, each naming its key path (``registers.fields.3``)."""
    named = [f"{where}.{key}: {why}"
             for key, why in _quantity_problems(fm, sensors, direction, channel_ok)]
    # every register of every slot, once: overlaps and the end of the table
    owner: dict[tuple[str, int, int], str] = {}
    items = [(key, f, 0) for key, f in ((fm.counter_key, fm.counter),
                                         (fm.writing_key, fm.writing)) if f is not None]
    for s in range(fm.slots):
        items += [(fm.keys[i], f, s * fm.stride) for i, f in enumerate(fm.fields)]
    for key, f, base in items:
        slot = f" of slot {base // fm.stride}" if base else ""
        end = f.address + base + f.words
        if end > 65536:
            named.append(f"{where}.{key}: {f.quantity}{slot} ends at register {end - 1}, "
                         "past 65535 (fewer slots, a smaller stride or lower addresses)")
            break
        clash = next(((a, owner[(f.table, _unit(f), a)]) for a in range(end - f.words, end)
                      if (f.table, _unit(f), a) in owner), None)
        if clash:
            named.append(f"{where}.{key}: {f.quantity}{slot} at register {clash[0]} overlaps "
                         f"{clash[1]}")
            break
        for a in range(end - f.words, end):
            owner[(f.table, _unit(f), a)] = f"{key} ({f.quantity}){slot}"
    return named


def build_map(fields: list[FieldSpec], slots: int = 1, stride: int = 0,
              write_ahead: int = 0, prefix: str = "fields") -> FieldMap:
    """A ``FieldMap`` from a configured field list (the ``counter`` field taken out)."""
    counter = [(i, f) for i, f in enumerate(fields) if f.quantity == "counter"]
    writing = [(i, f) for i, f in enumerate(fields) if f.quantity == "writing"]
    taken = {lst[0][0] for lst in (counter, writing) if lst}
    # a second counter (or writing field) stays a slot field: reported as one too many
    rest = [(i, f) for i, f in enumerate(fields) if i not in taken]
    return FieldMap(counter=counter[0][1] if counter else None,
                    fields=tuple(f for _, f in rest), slots=slots, stride=stride,
                    write_ahead=write_ahead, keys=tuple(f"{prefix}.{i}" for i, _ in rest),
                    counter_key=f"{prefix}.{counter[0][0]}" if counter else prefix,
                    writing=writing[0][1] if writing else None,
                    writing_key=f"{prefix}.{writing[0][0]}" if writing else prefix)
