"""Compiled DBC codec against cantools, per frame, in the same run.

Frames of the shipped layouts: ``ACC_FD`` (64-byte CAN FD, 16-bit counter + 15 float32),
``ATT`` (classic, Motorola int16) and ``WORLD_FD`` (encode).  Peers:

* decode: ``cantools Message.decode(data)`` per frame vs ``can_codec.decode`` the way the
  CAN source uses it — the frames of one read burst (``BATCH``) copied into a preallocated
  array and decoded in one Numba call — and, for reference, one frame per call;
* encode: ``cantools Message.encode(dict)`` vs ``can_codec.encode`` of a block's frames in
  one call (the CAN sink), and one frame per call.

Times are per frame.

    python benchmarks/can_codec.py [--quick] [--json PATH]
"""

from __future__ import annotations

import argparse
import time
from pathlib import Path

import _results
import cantools
import numpy as np
from quatd.drivers.can import codec as cc

ROOT = Path(__file__).resolve().parent.parent
BATCH = 64


def per_call_us(fn, calls: int) -> float:
    fn()
    best = float("inf")
    for _ in range(3):
        t0 = time.perf_counter()
        for _ in range(calls):
            fn()
        best = min(best, (time.perf_counter() - t0) / calls)
    return best * 1e6


def case(db, name: str, calls: int) -> dict:
    msg = db.get_message_by_name(name)
    refs = [cc.SignalRef(s.name, 0, n) for n, s in enumerate(msg.signals)]
    table = cc.compile_signals(msg, refs)
    rng = np.random.default_rng(0)
    values = {s.name: (float(rng.uniform(-1, 1)) if s.is_float else
                       int(rng.integers(0, 2 ** min(s.length - 1, 15))) * s.scale + s.offset)
              for s in msg.signals}
    data = msg.encode(values, strict=False)
    bits = np.zeros(1, np.uint64)
    row = np.array([values[s.name] for s in msg.signals])
    one_buf = np.zeros((1, msg.length), np.uint8)
    one_out = np.zeros((1, len(refs)))
    batch = np.zeros((BATCH, msg.length), np.uint8)
    batch_out = np.zeros((BATCH, len(refs)))
    batch_vals = np.tile(row, (BATCH, 1))
    frames = [bytearray(data) for _ in range(BATCH)]
    flat = memoryview(batch).cast("B")
    L = msg.length

    def dec_batch():  # as CanSource.read: copy each frame in, decode the burst at once
        for i, d in enumerate(frames):
            flat[i * L:(i + 1) * L] = d
        cc.decode(batch, BATCH, L, table, bits, batch_out)

    def dec_one():
        one_buf[0, :] = np.frombuffer(data, np.uint8, msg.length)
        cc.decode(one_buf, 1, msg.length, table, bits, one_out)

    def enc_batch():
        cc.encode(batch_vals, BATCH, table, msg.length, bits, batch)

    def enc_one():
        cc.encode(batch_vals[:1], 1, table, msg.length, bits, one_buf)

    dec_ref = per_call_us(lambda: msg.decode(data), calls)
    enc_ref = per_call_us(lambda: msg.encode(values, strict=False), calls)
    dec_b = per_call_us(dec_batch, max(1, calls // BATCH)) / BATCH
    dec_k = per_call_us(lambda: cc.decode(batch, BATCH, L, table, bits, batch_out),
                        max(1, calls // BATCH)) / BATCH
    enc_b = per_call_us(enc_batch, max(1, calls // BATCH)) / BATCH
    dec_1 = per_call_us(dec_one, calls)
    enc_1 = per_call_us(enc_one, calls)
    return {"message": name, "signals": len(refs), "bytes": msg.length,
            "decode_us": {"cantools": dec_ref, "compiled_batch": dec_b, "compiled_single": dec_1,
                          "kernel_only": dec_k, "speedup_kernel_only": dec_ref / dec_k,
                          "speedup_batch": dec_ref / dec_b, "speedup_single": dec_ref / dec_1},
            "encode_us": {"cantools": enc_ref, "compiled_batch": enc_b, "compiled_single": enc_1,
                          "speedup_batch": enc_ref / enc_b, "speedup_single": enc_ref / enc_1}}


def main(argv: list[str] | None = None) -> dict:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true")
    ap.add_argument("--json", type=Path, default=Path("benchmarks/results/can_codec.json"))
    args = ap.parse_args(argv)
    calls = 500 if args.quick else 20000
    cc.warm()
    fd = cantools.database.load_file(str(ROOT / "config" / "table_fd.dbc"))
    classic = cantools.database.load_file(str(ROOT / "config" / "table_classic.dbc"))
    rows = [case(fd, "ACC_FD", calls), case(fd, "WORLD_FD", calls),
            case(classic, "ATT", calls), case(classic, "ACC_S0", calls)]
    print(f"µs per frame (best of 3); batch = {BATCH} frames per call, as the driver does")
    print(f"{'message':9} {'sig':>3} | {'cantools':>8} {'batch':>6} {'×':>5} {'single':>6} "
          f"{'×':>4} | {'cantools':>8} {'batch':>6} {'×':>5} {'single':>6} {'×':>4}")
    print(f"{'':13} | {'decode':^33} | {'encode':^33}")
    for r in rows:
        d, e = r["decode_us"], r["encode_us"]
        print(f"{r['message']:9} {r['signals']:>3} | {d['cantools']:8.2f} "
              f"{d['compiled_batch']:6.2f} {d['speedup_batch']:5.1f} "
              f"{d['compiled_single']:6.2f} {d['speedup_single']:4.1f} | "
              f"{e['cantools']:8.2f} {e['compiled_batch']:6.2f} {e['speedup_batch']:5.1f} "
              f"{e['compiled_single']:6.2f} {e['speedup_single']:4.1f}")
    print("\n(decode batch includes copying each frame into the batch array in Python, as the")
    print(" driver must; the Numba decode alone per frame:",
          ", ".join(f"{r['message']} {r['decode_us']['kernel_only']:.3f} µs "
                    f"({r['decode_us']['speedup_kernel_only']:.0f}×)" for r in rows), ")")
    result = {"benchmark": "can_codec", "quick": args.quick, "cases": rows}
    return _results.write(args.json, result)


if __name__ == "__main__":
    main()
