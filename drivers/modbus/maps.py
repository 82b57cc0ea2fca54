"""A section's register map as a ``FieldMap``: a ``fields`` map as written, or the ``ring`` /
``latest`` preset expanded into the fields that put the same registers on the wire as the
slot layout of ``slots.py``."""

from __future__ import annotations

from quatd.drivers.modbus.config import RegisterMap
from quatd.drivers.modbus.fields import ANGLES, AXES, WORDS, FieldMap, FieldSpec, build_map
from quatd.drivers.modbus.slots import OUT_HEADER

#: a 16-bit value sees only a preset's byte swap (its word order is one word)
_ORDER16 = {"ABCD": "AB", "CDAB": "AB", "BADC": "BA", "DCBA": "BA"}


def _order(dtype: str, word_order: str) -> str:
    return _ORDER16[word_order] if WORDS[dtype] == 1 else word_order


def source_quantities(sensors: int) -> list[str]:
    """A preset source slot's quantities, in order: accel 0..K-1 (x, y, z), the attitude."""
    return [f"accel.{k}.{a}" for k in range(sensors) for a in AXES] + [
        f"attitude.{a}" for a in ANGLES]


def preset_fields(regs: RegisterMap, sensors: int, direction: str,
                  values: list[str] | None = None) -> list[FieldSpec]:
    """The ``ring`` / ``latest`` preset as a field list (counter first, then one slot).

    A sink slot: ``tag``, ``status`` (uint16), then ``values`` (default the world vectors)."""
    table = regs.table if direction == "in" else "holding"
    out = [FieldSpec(quantity="counter", table=table, address=regs.counter_address,
                     type="uint32", order=regs.word_order)]
    at = regs.data_address
    if direction == "out":
        o16 = _ORDER16[regs.word_order]
        out += [FieldSpec(quantity="tag", address=at, type="uint16", order=o16),
                FieldSpec(quantity="status", address=at + 1, type="uint16", order=o16)]
        at += OUT_HEADER
        quantities = values or [f"world.{k}.{a}" for k in range(sensors) for a in AXES]
    else:
        quantities = source_quantities(sensors)
    w = WORDS[regs.dtype]
    out += [FieldSpec(quantity=q, table=table, address=at + i * w, type=regs.dtype,
                      order=_order(regs.dtype, regs.word_order), scale=regs.scale,
                      offset=regs.offset) for i, q in enumerate(quantities)]
    return out


def section_map(regs: RegisterMap, sensors: int, direction: str,
                values: list[str] | None = None) -> FieldMap:
    """The ``FieldMap`` of a source (``"in"``) or sink (``"out"``) section's ``registers``."""
    if regs.layout == "fields":
        assert regs.fields is not None
        return build_map(list(regs.fields), regs.slots, regs.stride or 0,
                         regs.write_ahead if regs.slots > 1 else 0)
    fields = preset_fields(regs, sensors, direction, values)
    ring = regs.layout == "ring"
    span = sum(f.words for f in fields[1:])
    return build_map(fields, regs.slots if ring else 1, span if ring else 0,
                     regs.write_ahead if ring and direction == "in" else 0,
                     prefix="preset")
