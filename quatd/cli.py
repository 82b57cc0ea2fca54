"""Command line: ``quatd demo`` (more commands are added by the daemon)."""

from __future__ import annotations

import argparse
import sys

import numpy as np


def _demo(_args: argparse.Namespace) -> int:
    import quatd

    quatd.warmup()
    angles = np.radians([[10.0, 10.0, 0.0]])
    body = np.array([[0.0, 0.0, 1.0]])
    for order in ("body", "world"):
        w = quatd.correct(body, angles, order=order)[0]
        print(f"1 g on body +z at roll = pitch = 10°, order={order!r}: world = "
              f"({w[0]:.4f}, {w[1]:.4f}, {w[2]:.4f}) g")
    return 0


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="quatd", description="quaternion correction daemon")
    sub = ap.add_subparsers(dest="command", required=True)
    sub.add_parser("demo", help="run the embedded demonstration").set_defaults(fn=_demo)
    args = ap.parse_args(argv)
    return int(args.fn(args))


if __name__ == "__main__":
    sys.exit(main())
