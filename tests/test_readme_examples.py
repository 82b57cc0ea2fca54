"""The README's Python examples, run: every ``expr  # -> value`` line must give that value
(to the digits printed), so a documented number cannot drift from the code."""

from __future__ import annotations

import ast
import re
from pathlib import Path

import numpy as np
import pytest

README = Path(__file__).resolve().parent.parent / "README.md"
BLOCKS = re.findall(r"```python\n(.*?)```", README.read_text(), flags=re.S)
#: blocks that need a running daemon (the client library's): shown, not run here
NEEDS_DAEMON = ("Subscriber(",)


def _claims(block: str) -> list[tuple[int, str, object, float]]:
    """(line number, expression, value, tolerance) of each ``expr  # -> literal`` line whose
    literal Python can read; the tolerance is half a unit of its last printed digit."""
    out = []
    for i, line in enumerate(block.splitlines()):
        m = re.match(r"^(\S.*?)\s+#\s*->\s*(\[[^\]]*\]*\]|-?[\d.]+)", line)
        if not m:
            continue
        try:
            value = ast.literal_eval(m.group(2))
        except (ValueError, SyntaxError):
            continue
        decimals = max((len(d) for d in re.findall(r"\.(\d+)", m.group(2))), default=0)
        out.append((i, m.group(1), value, 0.5 * 10.0 ** -decimals))
    return out


RUNNABLE = [b for b in BLOCKS if not any(s in b for s in NEEDS_DAEMON)]


def test_the_readme_has_examples_with_numbers():
    assert len(RUNNABLE) >= 2 and sum(len(_claims(b)) for b in RUNNABLE) >= 5


@pytest.mark.parametrize("block", RUNNABLE, ids=[f"block{i}" for i in range(len(RUNNABLE))])
def test_every_readme_example_gives_its_numbers(block):
    claims = {i: (expr, value, tol) for i, expr, value, tol in _claims(block)}
    lines = block.splitlines()
    for i, (expr, _, _) in claims.items():  # the claimed expression's value, kept
        lines[i] = f"_got[{i}] = {expr}"
    env: dict = {"_got": {}}
    exec(compile("\n".join(lines), "README.md", "exec"), env)  # the README's own example
    for i, (_, value, tol) in claims.items():
        np.testing.assert_allclose(np.asarray(env["_got"][i], dtype=float), np.asarray(value),
                                   rtol=0, atol=tol, err_msg=block.splitlines()[i])
