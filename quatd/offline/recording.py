"""A recording on disk: a Zarr (v3) store in the layout of ``quatd.offline.layout``, appended
chunk by chunk while the daemon runs (``quatd record``, the ``record`` sink).

Every channel is one array, chunked along ``time`` only (``chunk`` rows per chunk), every
chunk stored (also one that is all fill value: from format version 2, a reader knows an
absent chunk was lost).  Rows are appended a whole chunk at a time, so a crash loses at most
the chunk being filled.  After
every array has its rows, the ``rows`` attribute is set (the commit); a writer that died
between the two leaves longer arrays, read (``quatd.offline.formats``) and appended to
(here) only up to ``rows``.  ``close`` writes consolidated
metadata, so ``xarray.open_zarr(path)`` opens a finished recording at once.

Attributes: ``format`` ("quatd-recording"), ``format_version``, ``quatd_version``,
``sensors``, ``rate_hz``, ``attitude`` ("angles" or "quat": what the daemon corrected
with), ``table`` and ``assembler`` (the configuration's sections, JSON), ``configuration``
(the whole file, JSON), ``conventions`` and whatever the caller adds (DBC text, register
maps).
"""

from __future__ import annotations

import json
import warnings
from collections.abc import Mapping
from pathlib import Path
from typing import Any

import numpy as np

from quatd.offline.layout import FORMAT, FORMAT_VERSION, coords_of, dims_of
from quatd.stream.channels import ChannelSpec


class RecordingError(ValueError):
    """The store cannot be recorded into (another layout, not a recording)."""


class RecordingStore:
    """Append-only writer of one recording (used by the record sink's writer process)."""

    def __init__(self, path: str | Path, specs: list[ChannelSpec], sensors: int,
                 attrs: Mapping[str, Any], chunk: int, if_exists: str = "append") -> None:
        import zarr

        self.path = Path(path)
        self.specs = specs
        self.chunk = chunk
        self.arrays: dict[str, Any] = {}
        exists = (self.path / "zarr.json").exists()
        if exists and if_exists == "fail":
            raise RecordingError(f"{self.path}: a recording exists (if_exists = 'fail')")
        if exists and if_exists == "append":
            self.root = zarr.open_group(self.path, mode="r+")
            self._reopen(sensors)
        else:
            self.root = zarr.open_group(self.path, mode="w")
            self._create(sensors, attrs)
        self.rows = min(a.shape[0] for a in self.arrays.values()) if self.arrays else 0

    def _create(self, sensors: int, attrs: Mapping[str, Any]) -> None:
        for dim, labels in coords_of(self.specs, sensors).items():
            c = self.root.create_array(dim, shape=(len(labels),), dtype=str,
                                       dimension_names=(dim,))
            c[:] = np.array(labels, dtype=object)
        for spec in self.specs:
            self.arrays[spec.name] = self.root.create_array(
                spec.name, shape=(0, *spec.shape), chunks=(self.chunk, *spec.shape),
                dtype=spec.dtype, dimension_names=dims_of(spec, sensors),
                attributes=_channel_attrs(spec), fill_value=_fill(spec.dtype),
                config=_EVERY_CHUNK)
        self.root.attrs.update({"format": FORMAT, "format_version": FORMAT_VERSION,
                                "sensors": sensors, "rows": 0, **attrs})

    def _reopen(self, sensors: int) -> None:
        import zarr
        from zarr.core.sync import sync

        a = self.root.attrs
        if a.get("format") != FORMAT:
            raise RecordingError(f"{self.path}: not a quatd recording (format "
                                 f"{a.get('format')!r}); give another path or if_exists = "
                                 "'replace'")
        for spec in self.specs:
            if spec.name not in self.root:
                raise RecordingError(f"{self.path}: has no {spec.name!r}: recorded with other "
                                     "channels; give another path or if_exists = 'replace'")
            arr = self.root[spec.name]
            if arr.shape[1:] != spec.shape or arr.dtype != np.dtype(spec.dtype):
                raise RecordingError(
                    f"{self.path}: {spec.name} is {arr.dtype} {arr.shape[1:]} per sample, "
                    f"this pipeline's is {spec.dtype} {spec.shape}; give another path or "
                    "if_exists = 'replace'")
            self.arrays[spec.name] = arr.with_config(_EVERY_CHUNK)
        if int(a.get("sensors", sensors)) != sensors:
            raise RecordingError(f"{self.path}: recorded with {a.get('sensors')} sensors, "
                                 f"this table has {sensors}")
        from quatd.offline.zarr_store import StoreError, bounds

        try:  # the commit and the chunk files, before any shape is believed
            rows = bounds(self.path, zarr.open_group(self.path, mode="r",
                                                     use_consolidated=False), FORMAT).rows
        except StoreError as exc:
            raise RecordingError(f"cannot append: {exc}") from None
        for name, arr in self.arrays.items():  # an interrupted append: back to the commit
            if arr.shape[0] != rows:
                # the chunks past the commit are left where they are (deleting them walks
                # every chunk the old shape names: 10^12 rows of lying metadata); appended
                # rows overwrite them, and nothing past the shape is ever read
                sync(arr.async_array.resize((rows, *arr.shape[1:]),
                                            delete_outside_chunks=False))
                self.arrays[name] = zarr.open_group(self.path, mode="r+")[name].with_config(
                    _EVERY_CHUNK)

    def append(self, columns: Mapping[str, np.ndarray], n: int) -> None:
        """Append the first ``n`` rows of each channel's array in ``columns``."""
        if n <= 0:
            return
        start, stop = self.rows, self.rows + n
        for name, arr in self.arrays.items():
            arr.resize((stop, *arr.shape[1:]))
            arr[start:stop] = columns[name][:n]
        # the commit: rows every array holds (a crash before it leaves longer arrays, cut
        # back to this when the store is read or appended to again)
        self.root.attrs["rows"] = stop
        self.rows = stop

    def close(self) -> None:
        """Consolidate the metadata (what ``xarray.open_zarr`` reads first)."""
        import zarr

        with warnings.catch_warnings():
            warnings.filterwarnings("ignore", message="Consolidated metadata")
            zarr.consolidate_metadata(self.path)


def committed_rows(root: Any) -> int:
    """The rows every channel of a recording holds (its ``rows`` attribute; the shortest
    array when a writer of an older layout left none)."""
    rows = root.attrs.get("rows")
    if isinstance(rows, int):
        return rows
    return min((a.shape[0] for _, a in root.arrays() if a.ndim and a.metadata.dimension_names
                and a.metadata.dimension_names[0] == "time"), default=0)


#: every chunk is stored, also one that is all fill value (a status chunk of clean samples):
#: a reader then knows an absent chunk was lost (``quatd.offline.zarr_store``)
_EVERY_CHUNK = {"write_empty_chunks": True}


def _channel_attrs(spec: ChannelSpec) -> dict[str, Any]:
    out: dict[str, Any] = {"doc": spec.doc}
    if spec.name == "angles":
        out["units"] = "rad"
    if spec.name in ("accel", "world"):
        out["frame"] = "body" if spec.name == "accel" else "world"
    return out


def _fill(dtype: str) -> Any:
    return np.nan if np.dtype(dtype).kind == "f" else 0


def json_attr(value: Any) -> str:
    """An attribute value as JSON text (configuration sections, maps)."""
    return json.dumps(value, default=str)
