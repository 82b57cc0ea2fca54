"""Every driver folder documents every key its models accept, and its sample runs through
check-config: the docs cannot drift from the code."""

from __future__ import annotations

import tomllib
import typing
from pathlib import Path

import pytest
from pydantic import BaseModel

from quatd.stream.config import validate
from quatd.stream.plugins import available, find_driver

ROOT = Path(__file__).resolve().parent.parent
DRIVERS = ROOT / "drivers"


def _fields(model: type[BaseModel]) -> set[str]:
    """Every key of ``model`` and of the models nested in it (``frame``, ``registers``)."""
    keys = set(model.model_fields)
    for f in model.model_fields.values():
        for arg in (f.annotation, *typing.get_args(f.annotation)):
            if isinstance(arg, type) and issubclass(arg, BaseModel):
                keys |= _fields(arg)
    return keys


def _shipped() -> list[tuple[str, str, type]]:
    out = []
    for kind in ("source", "sink"):
        for name, target in available(kind).items():
            if target.startswith("quatd.drivers."):
                out.append((kind, name, find_driver(kind, name)))
    return out


@pytest.mark.parametrize(("kind", "name", "cls"), _shipped())
def test_the_driver_readme_names_every_key(kind, name, cls):
    folder = DRIVERS / cls.__module__.split(".")[2]
    readme = (folder / "README.md").read_text()
    missing = sorted(k for k in _fields(cls.Config) if f"`{k}`" not in readme)
    assert not missing, f"{folder.name}/README.md does not document {missing}"


@pytest.mark.parametrize(("kind", "name", "cls"), _shipped())
def test_the_driver_sample_names_every_key_and_validates(kind, name, cls):
    folder = DRIVERS / cls.__module__.split(".")[2]
    text = (folder / "sample.toml").read_text()
    data = tomllib.loads(text)
    sections = [s for s in data.get(kind, []) if s["driver"] == name]
    assert sections, f"{folder.name}/sample.toml has no [[{kind}]] of driver {name!r}"
    named = {line.split("=")[0].strip("# ").strip() for line in text.splitlines()
             if "=" in line}
    named |= {part for line in text.splitlines() if line.startswith("[")
              for part in line.strip("[]").split(".")}  # nested tables: [source.registers]
    missing = sorted(k for k in _fields(cls.Config) if k not in named)
    assert not missing, f"{folder.name}/sample.toml does not show {missing}"
    full = {"table": {"sensors": 2, "block_size": 8},
            "source": data.get("source", [{"driver": "sim"}]),
            "sink": data.get("sink", [{"driver": "memory"}])}
    validate(full, base_dir=folder)  # ConfigError would name what is wrong


def test_every_transport_folder_has_its_readme_and_sample():
    folders = [p for p in DRIVERS.iterdir() if (p / "__init__.py").exists()]
    assert {p.name for p in folders} == {"can", "memory", "modbus", "record", "replay",
                                         "sim", "udp"}
    for p in folders:
        assert (p / "README.md").is_file() and (p / "sample.toml").is_file(), p.name
