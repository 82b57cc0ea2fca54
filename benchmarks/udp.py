"""UDP publisher benchmark on loopback: latency next to a bare socket, and throughput with a
live, an absent and a stuck listener — all in the same run.

Latency (one way, same host, CLOCK_MONOTONIC): a receiver process gets datagrams paced every
``--period-us``; rounds alternate between

* ``quatd``: ``UdpSink.send(block)`` (msgpack encode + send) → ``quatd.wire.client`` decode, timed
  from before the encode to after the decode;
* ``bare``: ``socket.send`` of the same number of bytes, pre-built → ``recv``.

Throughput: the in-process pipeline (simulator as fast as possible, K = 4, N = 64) publishing
to a listener that reads, to a port nobody listens on, and to a listener that never reads.

    python benchmarks/udp.py [--quick] [--json PATH]
"""

from __future__ import annotations

import argparse
import multiprocessing as mp
import socket
import struct
import time
from pathlib import Path

import _results
import numpy as np

from quatd.stream.block import Block
from quatd.stream.config import validate
from quatd.stream.pipeline import Pipeline
from quatd.wire.client import Subscriber


def _receiver(kind: str, count: int, ready, results) -> None:
    lat = np.zeros(count)
    with Subscriber("127.0.0.1:0", timeout=5.0) as sub:
        ready.send(sub.address)
        for i in range(count):
            if kind == "quatd":
                msg = sub.recv()
                if msg is None:
                    break
                lat[i] = time.monotonic_ns() - msg.header["recv_ns"]
            else:
                try:
                    sub.sock.settimeout(5.0)
                    data = sub.sock.recv(70000)
                except OSError:
                    break
                lat[i] = time.monotonic_ns() - struct.unpack_from("<q", data)[0]
    results.send(lat)


def latency_round(kind: str, count: int, period_s: float, k: int, n: int) -> np.ndarray:
    ctx = mp.get_context("fork")
    ready_r, ready_w = ctx.Pipe(duplex=False)
    res_r, res_w = ctx.Pipe(duplex=False)
    proc = ctx.Process(target=_receiver, args=(kind, count, ready_w, res_w))
    proc.start()
    address = ready_r.recv()
    cfg, opts = validate({"table": {"sensors": k, "block_size": n},
                          "source": [{"driver": "sim"}],
                          "sink": [{"driver": "udp", "address": address}]})
    from quatd.drivers.udp.sink import UdpSink

    sink = UdpSink(opts[("sink", 0)], cfg.table)
    sink.open()
    block = Block(n, k)
    block.n = n
    block.world[:] = np.random.default_rng(0).normal(size=block.world.shape)
    from quatd.wire import schema as wire

    size = len(wire.encode(block, "t", 1.0, "xyz", "g"))
    bare = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    host, port = address.rsplit(":", 1)
    bare.connect((host, int(port)))
    payload = bytearray(size)
    time.sleep(0.05)
    nxt = time.perf_counter()
    for i in range(count):
        nxt += period_s
        while (d := nxt - time.perf_counter()) > 0:
            time.sleep(d)
        if kind == "quatd":
            block.index = i
            block.recv_ns[n - 1] = time.monotonic_ns()
            sink.send(block)
        else:
            struct.pack_into("<q", payload, 0, time.monotonic_ns())
            bare.send(payload)
    lat = res_r.recv()
    proc.join(10)
    sink.close()
    bare.close()
    return lat[lat > 0] / 1e3  # µs


def throughput(address: str | None, samples: int) -> float:
    sinks = [{"driver": "udp", "address": address}] if address else [{"driver": "memory",
                                                                      "max_blocks": 1}]
    cfg, opts = validate({"table": {"sensors": 4, "block_size": 64},
                          "source": [{"driver": "sim", "realtime": False,
                                      "duration_s": samples / 4096, "chunk": 512}],
                          "sink": sinks})
    p = Pipeline.from_config(cfg, opts)
    p.open()
    t0 = time.perf_counter()
    p.run()
    dt = time.perf_counter() - t0
    p.close()
    return samples / dt


def main(argv: list[str] | None = None) -> dict:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true")
    ap.add_argument("--period-us", type=float, default=500.0)
    ap.add_argument("--json", type=Path, default=Path("benchmarks/results/udp.json"))
    args = ap.parse_args(argv)
    count = 400 if args.quick else 5000
    rounds = 2 if args.quick else 3
    samples = 16384 if args.quick else 131072

    per_round = []
    for _ in range(rounds):
        q = latency_round("quatd", count, args.period_us / 1e6, 4, 8)
        b = latency_round("bare", count, args.period_us / 1e6, 4, 8)
        per_round.append({
            "quatd": {"p50": float(np.percentile(q, 50)), "p99": float(np.percentile(q, 99)),
                      "received": len(q)},
            "bare": {"p50": float(np.percentile(b, 50)), "p99": float(np.percentile(b, 99)),
                     "received": len(b)},
        })
    med = {kind: {p: float(np.median([r[kind][p] for r in per_round])) for p in ("p50", "p99")}
           for kind in ("quatd", "bare")}

    live = Subscriber("127.0.0.1:0")
    stuck = Subscriber("127.0.0.1:0", rcvbuf=4096)
    free = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    free.bind(("127.0.0.1", 0))
    free_addr = f"127.0.0.1:{free.getsockname()[1]}"
    free.close()
    ctx = mp.get_context("fork")

    def drain(sub: Subscriber, stop) -> None:
        while not stop.is_set():
            sub.recv(timeout=0.05)

    stop = ctx.Event()
    drainer = ctx.Process(target=drain, args=(live, stop))
    drainer.start()
    thr = {"no_sink": throughput(None, samples), "live": throughput(live.address, samples),
           "absent": throughput(free_addr, samples), "stuck": throughput(stuck.address, samples)}
    stop.set()
    drainer.join(5)
    live.close()
    stuck.close()

    print(f"UDP one-way latency, K = 4, N = 8, {count} datagrams every {args.period_us:.0f} µs, "
          f"median of {rounds} rounds (µs)")
    print(f"{'path':8} {'p50':>8} {'p99':>8}")
    for kind in ("quatd", "bare"):
        print(f"{kind:8} {med[kind]['p50']:8.1f} {med[kind]['p99']:8.1f}")
    print(f"ratio    {med['quatd']['p50'] / med['bare']['p50']:8.2f} "
          f"{med['quatd']['p99'] / med['bare']['p99']:8.2f}")
    print("\npipeline throughput with a UDP sink, K = 4, N = 64 (samples/s)")
    for k_, v in thr.items():
        print(f"{k_:8} {v:12.0f}  ({v / thr['live']:.2f} × live)")
    result = {"benchmark": "udp", "quick": args.quick, "latency_us": med, "rounds": per_round,
              "throughput_samples_per_s": thr}
    return _results.write(args.json, result)


if __name__ == "__main__":
    main()
