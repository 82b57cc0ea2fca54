"""Offline throughput: ``quatd correct`` on a Zarr archive beside a plain Dask copy of the
same arrays, same run, same machine, same chunks, same compressor.

The archive: ``accel`` (time, 4 sensors, 3) float32 and ``angles`` (time, 3) float32 rad,
written once (``--gb`` of it, default 1.0 GB uncompressed).  Then, alternating round by
round (best round of each):

* ``copy``: ``xr.open_zarr(archive)[["accel", "angles"]].to_zarr(out)``: read and write,
  no math (the I/O floor);
* ``correct (world)``: ``quatd correct archive -o out --keep none``: read accel and angles,
  the kernel, write world and status (about the bytes the copy writes);
* ``correct (default)``: ``quatd correct`` as shipped (world, status and the input's
  per-sample scalars: here none);
* ``correct (all)``: ``--keep all``: world and status and the inputs written again (twice
  the bytes the copy writes);
* ``cluster``: ``correct (world)`` through a ``dask.distributed`` LocalCluster of 2
  workers reached by ``--scheduler tcp://127.0.0.1:PORT``; its output is checked equal,
  bit for bit, to the threaded one.

Rates are input samples per second; the ratio to the copy says whether correction is
I/O-bound (≥ 0.7 is the target).

    python benchmarks/offline.py [--quick] [--gb 1.0] [--rounds 2] [--json PATH]
"""

from __future__ import annotations

import argparse
import shutil
import tempfile
import time
from collections.abc import Callable
from pathlib import Path

import _results
import numpy as np

SENSORS = 4


def make_archive(path: Path, samples: int, chunk: int) -> None:
    """Write the archive a chunk at a time (bounded memory): a seismic-like record."""
    import xarray as xr
    import zarr

    from quatd.offline.formats import labels_coords

    first = True
    rng = np.random.default_rng(7)
    for start in range(0, samples, chunk):
        n = min(chunk, samples - start)
        t = (start + np.arange(n)) / 4096.0
        acc = rng.normal(0, 0.3, size=(n, SENSORS, 3)).astype(np.float32)
        ang = (0.2 * np.sin(np.outer(t, [0.7, 1.1, 0.3]))).astype(np.float32)
        ds = xr.Dataset({"accel": (("time", "sensor", "axis"), acc),
                         "angles": (("time", "angle"), ang, {"units": "rad"})},
                        coords=labels_coords({"sensor": [str(m) for m in range(SENSORS)],
                                              "axis": "xyz",
                                              "angle": ["roll", "pitch", "yaw"]}))
        ds = ds.chunk({"time": chunk})
        if first:
            ds.to_zarr(path, mode="w", zarr_format=3, consolidated=False)
            first = False
        else:
            ds[["accel", "angles"]].to_zarr(path, append_dim="time", consolidated=False)
    import warnings

    with warnings.catch_warnings():
        warnings.filterwarnings("ignore", message="Consolidated metadata")
        zarr.consolidate_metadata(path)


def timed(fn: Callable[[], object]) -> float:
    t0 = time.perf_counter()
    fn()
    return time.perf_counter() - t0


def main(argv: list[str] | None = None) -> dict:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--quick", action="store_true", help="a 40 MB archive, one round (CI)")
    ap.add_argument("--gb", type=float, default=1.0, help="archive size, GB uncompressed")
    ap.add_argument("--rounds", type=int, default=2)
    ap.add_argument("--chunk", type=int, default=1 << 18, help="time rows per chunk")
    ap.add_argument("--dir", help="where to put the archive (default: a temporary folder)")
    ap.add_argument("--json", type=Path, default=_results.DIR / "offline.json")
    args = ap.parse_args(argv)
    if args.quick:
        args.gb, args.rounds = 0.04, 1
    import dask
    import xarray as xr
    from distributed import LocalCluster

    from quatd.cli import main as quatd

    per_sample = SENSORS * 3 * 4 + 3 * 4
    samples = int(args.gb * 1e9 / per_sample)
    work = Path(tempfile.mkdtemp(prefix="quatd-offline-", dir=args.dir))
    try:
        src = work / "archive.zarr"
        t_make = timed(lambda: make_archive(src, samples, args.chunk))
        print(f"archive: {samples} samples ({samples * per_sample / 1e9:.2f} GB "
              f"uncompressed) written in {t_make:.1f} s")

        def copy() -> None:
            out = work / "copy.zarr"
            shutil.rmtree(out, ignore_errors=True)
            with dask.config.set(scheduler="threads"):
                xr.open_zarr(src, consolidated=True)[["accel", "angles"]].to_zarr(
                    out, mode="w", zarr_format=3, consolidated=False)

        def correct(keep: str, name: str, extra: tuple[str, ...] = ()) -> None:
            rc = quatd(["correct", str(src), "-o", str(work / name), "--keep", keep,
                        "--overwrite", "--no-progress", *extra])
            assert rc == 0, rc

        paths = {"copy": copy,
                 "correct (world)": lambda: correct("none", "world.zarr"),
                 "correct (default)": lambda: correct("t,seq,recv_ns", "default.zarr"),
                 "correct (all)": lambda: correct("all", "all.zarr")}
        best: dict[str, float] = {}
        for _ in range(args.rounds):
            for name, fn in paths.items():
                best[name] = min(best.get(name, float("inf")), timed(fn))
        with LocalCluster(n_workers=2, threads_per_worker=1, host="127.0.0.1",
                          dashboard_address=None) as cluster:
            addr = cluster.scheduler_address
            best["cluster (world)"] = timed(lambda: correct("none", "cluster.zarr",
                                                            ("--scheduler", addr)))
        import zarr

        a = zarr.open_group(work / "world.zarr", mode="r")
        b = zarr.open_group(work / "cluster.zarr", mode="r")
        same = all(np.array_equal(a[v][...], b[v][...], equal_nan=True)
                   for v in ("world", "status"))
        rates = {k: samples / v for k, v in best.items()}
        print(f"{'path':<18} {'s':>8} {'M samples/s':>12} {'vs copy':>8}")
        for k, v in best.items():
            print(f"{k:<18} {v:8.2f} {rates[k] / 1e6:12.2f} "
                  f"{rates[k] / rates['copy']:8.2f}")
        print(f"cluster output equals the threaded output: {same}")
        return _results.write(args.json, {
            "benchmark": "offline", "quick": args.quick, "samples": samples,
            "gb_uncompressed": samples * per_sample / 1e9, "seconds": best,
            "samples_per_s": rates,
            "ratio_to_copy": {k: rates[k] / rates["copy"] for k in rates},
            "cluster_equal": same})
    finally:
        shutil.rmtree(work, ignore_errors=True)


if __name__ == "__main__":
    raise SystemExit(0 if main()["cluster_equal"] else 1)
