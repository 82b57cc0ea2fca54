"""What a Zarr store may be read as: the rows its commit and its chunk files vouch for.

A Zarr array's ``shape`` is one line of JSON that nothing checks against the data: a store
whose metadata says 10¹² rows made ``xarray.open_zarr`` build a Dask graph of 2.4·10⁸
chunks (tens of seconds, gigabytes) before a row was read, one that says twice its rows read
the missing half as the fill value (NaN, flagged), and a chunk file that is gone read as the
fill value too (a ``seq`` of zeros with status 0).  ``bounds`` reads the metadata and the
list of chunk files only (never the shape's worth of anything) and says, before any data is
touched:

* the rows to read: a quatd recording's committed ``rows`` attribute (what every channel
  held when the writer last committed; ``quatd.offline.recording``), or fewer when an
  array holds fewer (a store written again from a recording keeps its attributes; said);
  any other store's common length along ``time``;
* that every chunk those rows need is stored, or which one is not (``InputError`` naming
  the array, the chunk, its rows and the file).

Zarr does not store a chunk that is all fill value unless asked (``write_empty_chunks``):
a recording of format version 2 or later is written with every chunk stored, so an absent
one is a loss.  An older recording, or a store quatd did not write, may leave out an
all-zero ``status`` chunk (a stretch of clean samples): that one array is read as 0 there,
and the absent chunks are logged; any other absent chunk is refused.

``BoundedArray`` gives Dask an array's first ``rows`` only (its chunk tuple is made for
those rows, not the shape's).
"""

from __future__ import annotations

import logging
import math
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

log = logging.getLogger("quatd.offline")

#: format versions of a recording whose writer stored every chunk (an absent one is lost)
EVERY_CHUNK_FROM = 2
#: arrays whose all-fill chunks an older writer left out (status: zero, a clean stretch)
MAY_BE_ABSENT = ("status",)


class StoreError(ValueError):
    """The store's metadata or chunk files do not hold what it says (the message names
    the array and the chunk)."""


@dataclass
class Bounds:
    """``rows`` to read of every ``time`` array (``arrays``: name → dims); ``cut`` when some
    array's shape is longer than that (read through ``BoundedArray``)."""

    rows: int
    arrays: dict[str, tuple[str, ...]]
    cut: bool
    recording: bool
    absent: dict[str, list[int]] = field(default_factory=dict)


def dims_of_array(arr: Any) -> tuple[str, ...]:
    """An array's dimension names: Zarr v3's ``dimension_names``, or v2's
    ``_ARRAY_DIMENSIONS`` attribute (xarray's)."""
    names = getattr(arr.metadata, "dimension_names", None)
    if names:
        return tuple(str(n) for n in names)
    names = arr.attrs.get("_ARRAY_DIMENSIONS")
    return tuple(str(n) for n in names) if isinstance(names, list) else ()


def _stored_keys(arr: Any) -> set[str]:
    """The keys of the chunk (or shard) objects stored for ``arr``, relative to it: one
    listing of the store, nothing read."""
    from zarr.core.sync import sync

    store = arr.store
    prefix = arr._async_array.store_path.path  # the array's folder within the store
    prefix = f"{prefix}/" if prefix else ""

    async def listing() -> list[str]:
        return [k async for k in store.list_prefix(prefix)]

    return {k[len(prefix):] for k in sync(listing())}


def _first_absent(arr: Any, rows: int, stored: set[str]) -> tuple[int, str] | None:
    """The first chunk (time index, key) of ``arr``'s first ``rows`` rows that is not
    stored, or None.  Walks only as far as the stored chunks reach (plus one), whatever
    the shape says."""
    step = (arr.shards or arr.chunks)
    n_time = math.ceil(rows / step[0]) if rows else 0
    rest = [range(math.ceil(s / c)) for s, c in zip(arr.shape[1:], step[1:], strict=True)]
    others = [()] if not rest else [tuple(ix) for ix in np.ndindex(*(len(r) for r in rest))]
    for i in range(n_time):
        for other in others:
            key = arr.metadata.encode_chunk_key((i, *other))
            if key not in stored:
                return i, key
    return None


def _absent_all(arr: Any, rows: int, stored: set[str]) -> list[int]:
    """Every time index of ``arr``'s first ``rows`` rows with a chunk not stored (only for
    the arrays that may leave chunks out: a few per recording)."""
    step = (arr.shards or arr.chunks)
    out = []
    for i in range(math.ceil(rows / step[0]) if rows else 0):
        key = arr.metadata.encode_chunk_key((i, *(0,) * (arr.ndim - 1)))
        if key not in stored:
            out.append(i)
    return out


def bounds(path: Path, root: Any, recording_format: str) -> Bounds:
    """What ``root`` (a ``zarr.Group`` opened on ``path`` without consolidated metadata)
    may be read as (module doc); ``StoreError`` naming what is wrong."""
    attrs = root.attrs
    recording = attrs.get("format") == recording_format
    arrays: dict[str, Any] = {}
    for name, arr in root.arrays():
        dims = dims_of_array(arr)
        if dims and dims[0] == "time":
            arrays[name] = (arr, dims)
    lengths = {name: int(arr.shape[0]) for name, (arr, _) in arrays.items()}
    if recording and "rows" in attrs:
        rows = attrs["rows"]
        if isinstance(rows, bool) or not isinstance(rows, int) or rows < 0:
            raise StoreError(f"{path}: the recording's rows attribute is {rows!r}, not a "
                             "row count")
        least = min(lengths.values(), default=rows)
        if least < rows:  # never more than every array holds (a store written again from a
            # recording keeps its attributes): fewer rows, said, never invented ones
            log.warning("%s: the recording's rows attribute says %d, but %s holds %d: read "
                        "%d", path, rows, next(n for n, v in lengths.items() if v == least),
                        least, least)
            rows = least
    elif recording:  # a recording of a layout without the commit: the rows all hold
        rows = min(lengths.values(), default=0)
    else:
        if len(set(lengths.values())) > 1:
            said = ", ".join(f"{n} {v}" for n, v in sorted(lengths.items()))
            raise StoreError(f"{path}: its arrays have different lengths along time "
                             f"({said}), and it is no quatd recording that says which "
                             "rows are committed")
        rows = next(iter(lengths.values()), 0)
    version = attrs.get("format_version")
    strict = recording and isinstance(version, int) and version >= EVERY_CHUNK_FROM
    out = Bounds(rows, {n: d for n, (_, d) in arrays.items()},
                 any(v != rows for v in lengths.values()), recording)
    # the arrays that must have every chunk first: their files bound the rows, so the
    # lenient ones are then walked only as far as real data reaches
    lenient = [n for n in arrays if not strict and n in MAY_BE_ABSENT
               and any(m not in MAY_BE_ABSENT for m in arrays)]
    for name in [*(n for n in arrays if n not in lenient), *lenient]:
        arr = arrays[name][0]
        stored = _stored_keys(arr)
        if name in lenient:
            gone = _absent_all(arr, rows, stored)
            if gone:
                out.absent[name] = gone
            continue
        missing = _first_absent(arr, rows, stored)
        if missing is not None:
            i, key = missing
            step = (arr.shards or arr.chunks)[0]
            last = min(rows, (i + 1) * step) - 1
            hint = ("" if name not in MAY_BE_ABSENT else
                    f"; a recording of format version {EVERY_CHUNK_FROM} stores every chunk, "
                    "so this one was lost, unless the store was written again by other "
                    "software (xarray's to_zarr leaves out a chunk that is all fill value: "
                    "write it with write_empty_chunks=True, or set its format_version "
                    "attribute to 1 to have such chunks read as 0)")
            raise StoreError(f"{path}: array {name!r} chunk {i} (rows {i * step}..{last}) is "
                             f"missing: no file {name}/{key} in the store (its metadata "
                             f"says {lengths[name]} rows; it would be read as "
                             f"{_value(arr.fill_value)}){hint}")
    for name, gone in out.absent.items():
        fill = _value(arrays[name][0].fill_value)
        log.warning("%s: array %r: chunk(s) %s not stored, read as %s (Zarr leaves out a "
                    "chunk that is all %s unless told to store every chunk, as recordings of "
                    "format version %d on do; a lost one cannot be told from it)",
                    path, name, _ranges(gone), fill, fill, EVERY_CHUNK_FROM)
    if out.cut:
        log.warning("%s: the arrays' shapes say %s rows; read the %d rows the recording "
                    "committed", path, "/".join(str(v) for v in sorted(set(lengths.values()))),
                    rows)
    return out


def _value(v: Any) -> str:
    """A fill value as the user reads it (``nan``, ``0``; none said: zeros)."""
    return "0" if v is None else str(v.item() if hasattr(v, "item") else v)


def _ranges(ix: list[int]) -> str:
    parts, start = [], ix[0]
    for a, b in zip(ix, [*ix[1:], None], strict=True):
        if b != a + 1:
            parts.append(str(start) if start == a else f"{start}..{a}")
            start = b
    return ", ".join(parts)


class BoundedArray:
    """The first ``rows`` rows of array ``name`` of the Zarr store at ``path``, as an
    array-like Dask reads from (``shape``, ``dtype``, ``ndim``, ``__getitem__``); opened
    on first use, so it pickles to distributed workers."""

    def __init__(self, path: Path, name: str, rows: int, shape: tuple[int, ...],
                 dtype: np.dtype) -> None:
        self.path, self.name = str(path), name
        self.shape = (rows, *shape[1:])
        self.dtype = dtype
        self.ndim = len(self.shape)
        self._arr: Any = None

    def __getstate__(self) -> dict:
        return {**self.__dict__, "_arr": None}

    def __getitem__(self, index: Any) -> np.ndarray:
        if self._arr is None:
            import zarr

            self._arr = zarr.open_group(self.path, mode="r", use_consolidated=False)[
                self.name]
        idx = index if isinstance(index, tuple) else (index,)
        first = idx[0] if idx else slice(None)
        if isinstance(first, slice):  # never past the bound (the shape may say more)
            first = slice(*first.indices(self.shape[0]))
        return np.asarray(self._arr[(first, *idx[1:])])
