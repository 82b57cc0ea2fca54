"""Configuration validation: every problem at once, as key.path: message."""

from __future__ import annotations

import pytest

from quatd.stream.config import ConfigError, load_config, validate
from quatd.stream.plugins import Sink, Source, available, find_driver

GOOD = {"source": [{"driver": "sim"}], "sink": [{"driver": "memory"}]}


def problems(data):
    with pytest.raises(ConfigError) as ei:
        validate(data)
    return ei.value.problems


def test_minimal_config_has_defaults():
    cfg, opts = validate(GOOD)
    assert cfg.table.order == "body" and cfg.table.block_size == 64
    assert opts[("source", 0)].profile == "seismic"


def test_every_problem_is_reported_with_its_path():
    bad = {
        "table": {"sensors": 0, "order": "xxz", "block_size": 5000, "colour": "red"},
        "assembler": {"stale_policy": "ignore"},
        "source": [{"driver": "sim", "rotation_deg": 90, "profile": "chirp"},
                   {"driver": "nosuch"}],
        "sink": [{"driver": "memory", "max_blocks": 0}],
    }
    got = problems(bad)
    for want in ["table.sensors:", "table.order:", "table.block_size:", "table.colour:",
                 "assembler.stale_policy:", "source.0.rotation_deg:", "source.0.profile:",
                 "source.1.driver: unknown source driver 'nosuch'", "sink.0.max_blocks:"]:
        assert any(p.startswith(want) for p in got), (want, got)
    assert len(got) == 9


def test_mount_count_must_match_sensors():
    got = problems({**GOOD, "table": {"sensors": 2, "mount": [{"euler_deg": [0, 0, 0]}]}})
    assert got == ["table: mount: expected 2 entries (one per sensor), got 1"]


def test_mount_needs_exactly_one_form_and_unit_norm():
    got = problems({**GOOD, "table": {"sensors": 2, "mount": [
        {"euler_deg": [0, 0, 0], "quaternion": [1, 0, 0, 0]}, {"quaternion": [2, 0, 0, 0]}]}})
    assert any(p.startswith("table.mount.0:") and "exactly one" in p for p in got)
    assert any(p.startswith("table.mount.1:") and "unit quaternion" in p for p in got)


def test_sources_and_sinks_are_required():
    got = problems({})
    assert "source: Field required" in got and "sink: Field required" in got


def test_missing_file_and_bad_toml(tmp_path):
    with pytest.raises(ConfigError, match="cannot read file"):
        load_config(tmp_path / "absent.toml")
    f = tmp_path / "bad.toml"
    f.write_text("[table\nsensors = 4\n")
    with pytest.raises(ConfigError, match="invalid TOML"):
        load_config(f)


def test_drivers_are_discovered_through_entry_points():
    assert {"sim", "udp"} <= set(available("source"))
    assert {"memory", "udp"} <= set(available("sink"))
    assert issubclass(find_driver("source", "sim"), Source)
    assert issubclass(find_driver("sink", "memory"), Sink)
    with pytest.raises(LookupError, match=r"known: .*sim"):
        find_driver("source", "bogus")
