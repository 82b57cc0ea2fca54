"""``quatd correct INPUT... -o OUT``: offline correction of recordings and archives.

Each input is opened lazily (``quatd.offline.formats``), corrected with
``quatd.offline.correct.correct_dataset`` (the daemon's kernel, one call per time chunk) and
written to its output under a temporary name; only when everything is written is it renamed
into place and its success marker (``<output>.done``, JSON: what went in, what came out,
the quatd version) written, last.  So an interrupted batch leaves no output that looks
complete, and ``--resume`` skips exactly the inputs whose marker exists.

Scheduling: Dask's threaded scheduler on this machine by default (``threads``), a local
cluster of ``workers`` processes, or an existing Dask distributed scheduler at ``scheduler``
(``tcp://HOST:8786``): the same graph either way.
"""

from __future__ import annotations

import contextlib
import errno
import json
import logging
import math
import os
import shutil
import sys
import time
from collections.abc import Callable, Iterator, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Any

from quatd.offline.correct import DatasetError, correct_dataset
from quatd.offline.formats import (
    OUTPUT_SUFFIX,
    SUFFIXES,
    InputError,
    kind_of,
    open_input,
    write_output,
)

if TYPE_CHECKING:
    from quatd.stream.config import Config

log = logging.getLogger("quatd.offline")
MARKER = ".done"
#: what an output carries of its input by default beside world and status
DEFAULT_KEEP = ("t", "seq", "recv_ns")


@dataclass
class Job:
    """One ``quatd correct`` run: what goes in, how it is corrected, where it goes."""

    inputs: list[Path]
    out: Path
    fmt: str | None = None  # "zarr" | "hdf5" | "csv"; None: by -o's suffix, else zarr
    mapping: dict[str, str] = field(default_factory=dict)
    angle_units: str | None = None  # what the user says the files hold (--angle-units)
    default_units: str | None = None  # when neither the file nor the user says (the config)
    # None: the recording's own (its table and assembler sections), else the defaults
    order: str | None = None
    mount: Any = None
    gravity: float | None = None
    accel_limit: float | None = None
    angle_limit_deg: float | None = None
    sensors: int | None = None
    chunk: int | None = None  # time rows per chunk (None: the file's own, or 262 144)
    threads: int | None = None
    workers: int | None = None
    scheduler: str | None = None
    #: ``(table, [rigid_body])`` of a configuration whose rigid-body stage is on: its
    #: channels are computed too (None: a recording's own, when its stage was on)
    rigid: tuple[Any, Any] | None = None
    #: the input's variables the output carries beside world and status (None: all; the
    #: default: its per-sample scalars, t, seq, recv_ns: the inputs stay in their file)
    keep: list[str] | None = field(default_factory=lambda: list(DEFAULT_KEEP))
    resume: bool = False
    overwrite: bool = False
    progress: bool = False


@dataclass
class Outcome:
    path: Path
    output: Path | None = None
    state: str = "done"  # done | skipped | input-error | failed
    message: str = ""
    samples: int = 0
    seconds: float = 0.0


def outputs(job: Job) -> list[tuple[Path, Path, str]]:
    """``(input, output, format)`` of each input: ``-o`` is the file itself when there is
    one input and it has an output suffix, else a folder holding ``<stem><suffix>``."""
    suffix_kind = {s: k for s, k in SUFFIXES.items() if k in OUTPUT_SUFFIX}
    if len(job.inputs) == 1 and job.out.suffix.lower() in suffix_kind:
        kind = job.fmt or suffix_kind[job.out.suffix.lower()]
        return [(job.inputs[0], job.out, kind)]
    kind = job.fmt or "zarr"
    stems: dict[str, Path] = {}
    rows = []
    for p in job.inputs:
        stem = p.name[: -len(p.suffix)] if p.suffix else p.name
        if stem in stems:
            raise InputError(f"{p} and {stems[stem]} would both write "
                             f"{job.out / (stem + OUTPUT_SUFFIX[kind])}")
        stems[stem] = p
        rows.append((p, job.out / (stem + OUTPUT_SUFFIX[kind]), kind))
    return rows


def marker_of(output: Path) -> Path:
    return output.with_name(output.name + MARKER)


@contextlib.contextmanager
def scheduler(job: Job) -> Iterator[Callable[[list], list]]:
    """A ``compute(list of lazy things) -> list of results`` on the job's scheduler."""
    import dask

    if job.scheduler or job.workers:
        from distributed import Client, LocalCluster

        cluster = None
        if job.scheduler:
            client = Client(job.scheduler, timeout="20s")
        else:
            cluster = LocalCluster(n_workers=job.workers, threads_per_worker=job.threads or 1,
                                   processes=True, host="127.0.0.1", dashboard_address=None)
            client = Client(cluster)
        try:
            def compute(items: list) -> list:
                if job.progress:
                    from distributed import progress

                    futures = client.compute(items)
                    progress(futures)
                    return client.gather(futures)
                return list(client.compute(items, sync=True))
            yield compute
        finally:
            client.close()
            if cluster is not None:
                cluster.close()
        return
    from concurrent.futures import ThreadPoolExecutor

    pool = ThreadPoolExecutor(job.threads or os.cpu_count() or 1)
    try:
        def compute(items: list) -> list:
            with dask.config.set(scheduler="threads", pool=pool):
                if job.progress:
                    from dask.diagnostics import ProgressBar

                    with ProgressBar(out=sys.stderr):
                        return list(dask.compute(*items))
                return list(dask.compute(*items))
        yield compute
    finally:
        pool.shutdown()


def run(job: Job) -> list[Outcome]:
    """Correct every input of ``job``; one ``Outcome`` per input (a broken file does not
    stop the others)."""
    plan = outputs(job)
    results: list[Outcome] = []
    todo = []
    for src, dst, kind in plan:
        if job.resume and marker_of(dst).exists() and dst.exists():
            results.append(Outcome(src, dst, "skipped", "done before (--resume)"))
            continue
        if (dst.exists() or marker_of(dst).exists()) and not (job.overwrite or job.resume):
            results.append(Outcome(src, dst, "input-error",
                                   f"{dst} exists: give --overwrite to replace it or "
                                   "--resume to keep what is complete"))
            continue
        todo.append((src, dst, kind))
    if not todo:
        return results
    with scheduler(job) as compute:
        for src, dst, kind in todo:
            results.append(correct_one(job, src, dst, kind, compute))
    return results


def correct_one(job: Job, src: Path, dst: Path, kind: str,
                compute: Callable[[list], list]) -> Outcome:
    """Correct one input into ``dst``: temporary name, rename, then the marker."""
    t0 = time.perf_counter()
    try:
        ds = open_input(src, job.mapping, job.angle_units, job.sensors, job.default_units)
        if job.chunk:
            ds = ds.chunk({"time": job.chunk})
        order, mount, gravity, acc_lim, ang_lim = settings(job, ds)
        out = correct_dataset(ds.drop_vars("world", errors="ignore"), order, mount, gravity,
                              acc_lim, ang_lim)
        rigid = job.rigid or recorded_rigid(ds)
        if rigid is not None:
            from quatd.offline.rigid import rigid_channels

            out = rigid_channels(out, *rigid)
        if job.keep is not None:
            wanted = [v for v in job.keep if v in ds.data_vars or v not in DEFAULT_KEEP]
            unknown = [v for v in wanted if v not in ds.data_vars]
            if unknown:
                raise InputError(f"--keep: no variable {unknown[0]!r} (the input has "
                                 f"{', '.join(map(str, ds.data_vars))})")
            made = ["world", "status", *(v for v in rigid_names(rigid) if v in out)]
            out = out[[*made, *(v for v in wanted if v not in made)]]
    except (InputError, DatasetError) as exc:
        return Outcome(src, dst, "input-error", _named(src, exc))
    from quatd import __version__

    out.attrs.update({"quatd_version": __version__, "source_file": str(src),
                      "angle_units_in": ds["angles"].attrs["units"]})
    out.attrs["correction"] = json.dumps({
        "order": order, "gravity": gravity, "accel_limit": acc_lim,
        "angle_limit_deg": ang_lim, "mount": None if mount is None else [
            list(map(float, q)) for q in mount],
        "angles": "roll, pitch, yaw about x, y, z", "quaternions": "scalar-first"})
    out.attrs = {k: v if isinstance(v, (str, int, float, bool)) else json.dumps(v)
                 for k, v in out.attrs.items()}
    tmp = dst.with_name(dst.name + ".partial")
    marker = marker_of(dst)
    try:
        _remove(tmp)
        marker.unlink(missing_ok=True)  # an output being replaced is no longer complete
        dst.parent.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        return Outcome(src, dst, "input-error", _unwritable(dst, exc))
    try:
        write_output(out, tmp, kind, compute)
    except Exception as exc:
        with contextlib.suppress(OSError):
            _remove(tmp)
        if isinstance(exc, OSError) and exc.errno in _NOT_WRITABLE:
            return Outcome(src, dst, "input-error", _unwritable(dst, exc))
        if src.suffix.lower() == ".zarr":
            where = damaged_chunk(src)
            if where:
                return Outcome(src, dst, "input-error", where)
        state = "input-error" if isinstance(exc, (InputError, DatasetError)) else "failed"
        return Outcome(src, dst, state, f"{src}: {type(exc).__name__}: {exc}")
    samples = int(out.sizes["time"])
    seconds = time.perf_counter() - t0
    try:
        _remove(dst)
        tmp.rename(dst)
        marker.write_text(json.dumps({"input": str(src), "output": str(dst), "format": kind,
                                      "samples": samples, "seconds": round(seconds, 3),
                                      "quatd_version": out.attrs["quatd_version"]}) + "\n")
    except OSError as exc:
        with contextlib.suppress(OSError):
            _remove(tmp)
        if exc.errno in _NOT_WRITABLE:
            return Outcome(src, dst, "input-error", _unwritable(dst, exc))
        return Outcome(src, dst, "failed", f"{dst}: cannot be put in place: {exc}")
    return Outcome(src, dst, "done", "", samples, seconds)


#: why an output cannot be written that is the -o argument's (exit 2), not a failure
_NOT_WRITABLE = {errno.EACCES, errno.EPERM, errno.EROFS, errno.ENOTDIR, errno.EEXIST,
                 errno.EISDIR}


def _unwritable(dst: Path, exc: OSError) -> str:
    """Why ``dst`` cannot be written, naming the -o place at fault."""
    for above in [dst.parent, *dst.parent.parents]:
        if above.exists():
            if not above.is_dir():
                return (f"-o: {above} is a file, not a folder: {dst} cannot be written there "
                        "(give a folder, or one input and an output name ending .zarr, .h5 "
                        "or .csv)")
            break
    said = os.strerror(exc.errno) if exc.errno else str(exc)
    return f"-o: cannot write {dst}: {said} ({exc.filename or dst})"


def settings(job: Job, ds: Any) -> tuple[str, Any, float, float, float]:
    """``(order, mount, gravity, accel_limit, angle_limit_deg)`` for one input: what the
    job says, else what a quatd recording says its daemon ran with (so its output is the
    daemon's, bit for bit), else the defaults (body order, no mounting, no gravity, no
    limits)."""
    from quatd.stream.config import AssemblerConfig, TableConfig

    table = assembler = None
    try:
        if "table_config" in ds.attrs:
            table = TableConfig.model_validate_json(ds.attrs["table_config"])
        if "assembler_config" in ds.attrs:
            assembler = AssemblerConfig.model_validate_json(ds.attrs["assembler_config"])
    except ValueError as exc:
        raise InputError(f"the recording's table_config / assembler_config: {exc}") from None
    order = job.order or (table.order if table else "body")
    mount = job.mount if job.mount is not None else (
        table.mount_quaternions() if table else None)
    gravity = job.gravity if job.gravity is not None else (
        float(table.gravity) if table else 0.0)
    acc = job.accel_limit if job.accel_limit is not None else (
        assembler.accel_limit if assembler else math.inf)
    ang = job.angle_limit_deg if job.angle_limit_deg is not None else (
        assembler.angle_limit_deg if assembler else math.inf)
    return order, mount, gravity, acc, ang


def recorded_rigid(ds: Any) -> tuple[Any, Any] | None:
    """``(table, [rigid_body])`` of a recording whose daemon ran the rigid-body stage."""
    if "configuration" not in ds.attrs:
        return None
    from quatd.stream.config import Config

    try:
        cfg = Config.model_validate_json(ds.attrs["configuration"])
    except ValueError as exc:
        raise InputError(f"the recording's configuration attribute: {exc}") from None
    return (cfg.table, cfg.rigid_body) if cfg.rigid_body.enabled else None


def rigid_names(rigid: tuple[Any, Any] | None) -> list[str]:
    """The channels the rigid-body stage of ``rigid`` adds (none when None)."""
    if rigid is None:
        return []
    from quatd.stream.rigid import RigidBodyStage

    return [s.name for s in RigidBodyStage.channels(rigid[1], rigid[0])]


def _named(src: Path, exc: Exception) -> str:
    text = str(exc)
    return text if text.startswith(str(src)) else f"{src}: {text}"


def _remove(p: Path) -> None:
    if p.is_dir():
        shutil.rmtree(p)
    elif p.exists():
        p.unlink()


def damaged_chunk(path: Path) -> str | None:
    """Which array and chunk of a Zarr store cannot be read (the failure path of a run:
    every chunk of every array read once), or None when all read."""
    import zarr

    try:
        root = zarr.open_group(path, mode="r")
    except Exception as exc:
        return f"{path}: not a readable Zarr store ({exc})"
    for name, arr in root.arrays():
        step = arr.chunks[0] if arr.ndim else 1
        n = arr.shape[0] if arr.ndim else 1
        for i, start in enumerate(range(0, max(n, 1), step)):
            try:
                arr[start:start + step] if arr.ndim else arr[()]
            except Exception as exc:
                last = min(n, start + step) - 1
                return (f"{path}: array {name!r} chunk {i} (rows {start}..{last}) cannot be "
                        f"read: {type(exc).__name__}: {exc}")
    return None


def summary(results: Sequence[Outcome]) -> tuple[list[str], int]:
    """Lines to print and the exit code: 0 all done or skipped, 2 a user's file or
    mapping was wrong, 1 anything else failed."""
    lines = []
    for r in results:
        if r.state == "done":
            rate = r.samples / r.seconds if r.seconds else 0.0
            lines.append(f"{r.path} -> {r.output}: {r.samples} samples in {r.seconds:.2f} s "
                         f"({rate:.3g} samples/s)")
        elif r.state == "skipped":
            lines.append(f"{r.path}: skipped, {r.message}")
        else:
            lines.append(f"error: {r.message}")
    states = {r.state for r in results}
    return lines, 1 if "failed" in states else 2 if "input-error" in states else 0


def job_from_args(args: Any, cfg: Config | None = None) -> Job:
    """A ``Job`` from ``quatd correct``'s arguments (and the configuration's table,
    assembler limits and ``[offline] map``)."""
    from quatd.offline.formats import parse_mapping

    keep = (list(DEFAULT_KEEP) if args.keep is None else None if args.keep == "all"
            else [v for v in args.keep.split(",") if v and v != "none"])
    job = Job(inputs=[Path(p) for p in args.inputs], out=Path(args.out), fmt=args.format,
              keep=keep,
              chunk=args.chunk, threads=args.threads, workers=args.workers,
              scheduler=args.scheduler, resume=args.resume, overwrite=args.overwrite,
              progress=args.progress if args.progress is not None else sys.stderr.isatty())
    if cfg is not None:
        job.order = cfg.table.order
        job.mount = cfg.table.mount_quaternions()
        job.gravity = float(cfg.table.gravity)
        job.default_units = cfg.table.angle_units
        job.sensors = cfg.table.sensors
        job.accel_limit = cfg.assembler.accel_limit
        job.angle_limit_deg = cfg.assembler.angle_limit_deg
        job.mapping = parse_mapping(cfg.offline.map)
        if cfg.rigid_body.enabled:
            job.rigid = (cfg.table, cfg.rigid_body)
    if args.order:
        job.order = args.order
    if args.angle_units:
        job.angle_units = args.angle_units
    if args.gravity is not None:
        job.gravity = args.gravity
    if args.map:
        job.mapping = {**job.mapping, **parse_mapping(args.map)}
    for p in job.inputs:
        kind_of(p)
    return job
