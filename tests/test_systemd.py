"""The unit files pass systemd-analyze verify with nothing on stderr (it only *warns* on
typos), and their offline security exposure stays low."""

from __future__ import annotations

import re
import shutil
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parent.parent
UNITS = ["quatd.service", "quatd@.service"]
ANALYZE = shutil.which("systemd-analyze")
pytestmark = [pytest.mark.process,
              pytest.mark.skipif(ANALYZE is None and "CI" not in __import__("os").environ,
                                 reason="systemd-analyze not installed (CI installs it)")]


def staged(tmp_path: Path, unit: str) -> Path:
    """The unit with ExecStart pointing at this checkout's quatd (verify checks it exists)."""
    exe = Path(sys.executable).with_name("quatd")
    text = (ROOT / "systemd" / unit).read_text().replace("/usr/local/bin/quatd", str(exe))
    out = tmp_path / unit
    out.write_text(text)
    return out


@pytest.mark.parametrize("unit", UNITS)
def test_verify_is_silent(tmp_path, unit):
    staged(tmp_path, unit)
    name = unit.replace("@.", "@table1.")
    r = subprocess.run([ANALYZE, "verify", name], cwd=tmp_path, capture_output=True,
                       text=True, timeout=60)
    assert r.returncode == 0 and r.stderr == "" and r.stdout == "", r.stderr


@pytest.mark.parametrize("unit", UNITS)
def test_security_exposure(tmp_path, unit):
    staged(tmp_path, unit)
    name = unit.replace("@.", "@table1.")
    r = subprocess.run([ANALYZE, "--offline=true", "security", name], cwd=tmp_path,
                       capture_output=True, text=True, timeout=60)
    m = re.search(r"Overall exposure level for \S+: ([\d.]+)", r.stdout)
    assert m is not None, r.stdout + r.stderr
    assert float(m.group(1)) <= 2.5


def test_a_typo_is_caught(tmp_path):
    """The check can fail: a misspelt directive only warns (exit 0) but writes stderr."""
    unit = staged(tmp_path, "quatd.service")
    unit.write_text(unit.read_text().replace("NoNewPrivileges=", "NoNewPrivilege="))
    r = subprocess.run([ANALYZE, "verify", "quatd.service"], cwd=tmp_path,
                       capture_output=True, text=True, timeout=60)
    assert "NoNewPrivilege" in r.stderr
