"""The suite's own rule: a test that starts a process is marked ``process`` (so that
``make test-quick`` is truly in-process); the conftest fails one that is not."""

from __future__ import annotations

from pathlib import Path

import pytest

pytest_plugins = ["pytester"]


@pytest.mark.process  # the inner tests start `true`
def test_an_unmarked_test_that_starts_a_process_fails_naming_it(pytester):
    pytester.makeconftest((Path(__file__).parent / "conftest.py").read_text())
    pytester.makepyfile(test_inner='''
import ctypes.util
import subprocess

import pytest


def test_unmarked():
    subprocess.run(["true"], check=True)


@pytest.mark.process
def test_marked():
    subprocess.run(["true"], check=True)


def test_a_library_lookup_is_no_process():
    ctypes.util.find_library("c")
''')
    res = pytester.runpytest_subprocess("-p", "no:cacheprovider")
    res.assert_outcomes(passed=3, errors=1)
    res.stdout.fnmatch_lines(["*test_unmarked*", "*starts processes (*fork_exec true)*"])
