"""Files in, files out: Zarr, HDF5, CSV and MATLAB ``.mat`` as datasets of the recording layout.

``open_input`` reads a file lazily (Dask-backed where the format allows) into an
``xarray.Dataset`` with ``accel`` (time, sensor, axis) and ``angles`` (time, angle), plus
``t``, ``seq`` and ``status`` when the file has them.  Where the file's own names differ, a
*mapping* in the drivers' vocabulary says which column, dataset or variable holds what:

* ``accel.<k>.<x|y|z>`` = one column / 1-D dataset (sensor k's axis);
* ``accel`` = one (N, K, 3) or (N, 3K) array (HDF5, Zarr, ``.mat``);
* ``attitude.<roll|pitch|yaw>`` = one column, ``attitude`` = one (N, 3) array;
* ``t``, ``seq``, ``status`` = one column each.

Without a mapping the names are the layout's own (``accel``, ``angles``; CSV columns
``accel.0.x`` ... and ``attitude.roll`` ...).  A file whose channels, lengths or dtypes
disagree raises ``InputError`` naming the file, the dataset and the key.

``write_output`` writes a corrected dataset as Zarr, HDF5 or CSV (every variable, the
attributes as provenance).
"""

from __future__ import annotations

import json
import logging
import re
import warnings
from collections.abc import Callable, Mapping
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

from quatd.stream.channels import ANGLES, AXES
from quatd.stream.config import MAP_KEY, MAP_KEYS_SAID

if TYPE_CHECKING:
    import xarray as xr

log = logging.getLogger("quatd.offline")
SUFFIXES = {".zarr": "zarr", ".h5": "hdf5", ".hdf5": "hdf5", ".hdf": "hdf5", ".csv": "csv",
            ".mat": "mat"}
OUTPUT_SUFFIX = {"zarr": ".zarr", "hdf5": ".h5", "csv": ".csv"}
#: the attitude's names accepted in a CSV header besides ``attitude.<angle>``
_ANGLE_ALIASES = ("angles", "attitude")


class InputError(ValueError):
    """A user's file or mapping is wrong: the message names the file, dataset and key."""


def parse_mapping(items: list[str] | Mapping[str, str]) -> dict[str, str]:
    """``["accel.0.x=ax0", ...]`` (the command line) or a dict (the config) → a checked
    mapping; ``InputError`` for an unknown key or a repeated one."""
    pairs = list(items.items()) if isinstance(items, Mapping) else []
    if not isinstance(items, Mapping):
        for item in items:
            key, sep, value = item.partition("=")
            if not sep or not value:
                raise InputError(f"--map {item!r}: expected KEY=NAME (accel.0.x=ax0)")
            pairs.append((key.strip(), value.strip()))
    out: dict[str, str] = {}
    for key, value in pairs:
        if not MAP_KEY.fullmatch(key):
            raise InputError(f"map key {key!r}: {MAP_KEYS_SAID}")
        if key in out:
            raise InputError(f"map key {key!r}: given twice")
        out[key] = value
    return out


def labels_coords(labels: Mapping[str, Any]) -> dict[str, np.ndarray]:
    """Coordinates of label dimensions as variable-length strings (Zarr v3 has a
    specification for those, not for NumPy's fixed-width ``<U``)."""
    return {dim: np.array(list(v), dtype=object) for dim, v in labels.items()}


def kind_of(path: Path) -> str:
    """The format of ``path`` by its suffix; ``InputError`` for one quatd does not read."""
    kind = SUFFIXES.get(path.suffix.lower())
    if kind is None:
        raise InputError(f"{path}: unknown format {path.suffix!r} (expected "
                         f"{', '.join(sorted(SUFFIXES))})")
    return kind


# -- reading ------------------------------------------------------------------------------


class _Arrays:
    """One file's named arrays behind a common face: ``names``, ``shape(name)``,
    ``dtype(name)``, ``get(name)`` (a NumPy or Dask array), ``attrs(name)``."""

    def __init__(self, path: Path, names: list[str], shape: Callable[[str], tuple],
                 dtype: Callable[[str], np.dtype], get: Callable[[str], Any],
                 attrs: Callable[[str], dict] | None = None, what: str = "dataset") -> None:
        self.path, self.names, self.shape, self.dtype, self.get = path, names, shape, dtype, get
        self.attrs = attrs or (lambda _name: {})
        self.what = what
        #: names that are there but hold no numbers, and what they hold instead (a MATLAB
        #: cell or struct, complex numbers)
        self.refused: dict[str, str] = {}
        #: a CSV's line number of its first row (messages name the line)
        self.first_line = 0

    def need(self, name: str, key: str) -> None:
        if name in self.refused:
            raise InputError(f"{self.path}: {key}: {self.what} {name!r} is "
                             f"{self.refused[name]}, expected an array of real numbers")
        if name not in self.names:
            listed = ", ".join(self.names[:20]) or "none"
            raise InputError(f"{self.path}: {key}: no {self.what} {name!r} (the file has "
                             f"{listed})")


class _H5Slice:
    """An HDF5 dataset as a picklable array-like: every read opens the file (so Dask's
    distributed workers can read it; h5py objects do not cross processes)."""

    def __init__(self, path: Path, name: str, shape: tuple, dtype: np.dtype,
                 transpose: bool) -> None:
        self.path, self.name, self.shape, self.dtype = str(path), name, shape, dtype
        self.transpose = transpose
        self.ndim = len(shape)

    def __getitem__(self, index: Any) -> np.ndarray:
        import h5py

        with h5py.File(self.path, "r") as f:
            data = f[self.name]
            if self.transpose:  # MATLAB v7.3 stores column-major: read reversed, turn back
                idx = index if isinstance(index, tuple) else (index,)
                idx = idx + (slice(None),) * (self.ndim - len(idx))
                return np.asarray(data[tuple(reversed(idx))]).T
            return data[index]


def _h5_arrays(path: Path, transpose: bool = False) -> _Arrays:
    import dask.array as da
    import h5py

    try:
        f = h5py.File(path, "r")
    except OSError as exc:
        raise InputError(f"{path}: not a readable HDF5 file ({exc})") from None
    found: dict[str, tuple[tuple, np.dtype, dict]] = {}
    refused: dict[str, str] = {}
    with f:
        def visit(name: str, obj: object) -> None:
            if name.startswith("#"):
                return
            cls = obj.attrs.get("MATLAB_class")
            cls = cls.decode(errors="replace") if isinstance(cls, bytes) else cls
            if isinstance(obj, h5py.Group):
                refused[name] = ("a struct" if cls == "struct" else "a group (of "
                                 f"{', '.join(obj.keys()) or 'nothing'}), not a dataset")
            elif isinstance(obj, h5py.Dataset):
                if cls == "cell" or obj.dtype.kind == "O":
                    refused[name] = "a cell array" if cls == "cell" else "object references"
                elif obj.dtype.names and set(obj.dtype.names) == {"real", "imag"}:
                    refused[name] = "complex"
                else:
                    shape = tuple(reversed(obj.shape)) if transpose else tuple(obj.shape)
                    found[name] = (shape, obj.dtype, {k: _attr(v)
                                                      for k, v in obj.attrs.items()})
        f.visititems(visit)
    out = _Arrays(path, list(found), lambda n: found[n][0], lambda n: found[n][1],
                  lambda n: da.from_array(_H5Slice(path, n, *found[n][:2], transpose),
                                          chunks=(_ROWS, *found[n][0][1:])),
                  lambda n: found[n][2])
    out.refused = refused
    return out


def _attr(v: Any) -> Any:
    """An HDF5 attribute as a Python value: text decoded, a one-element array its element,
    a longer array a list (never raised on: a file's attributes are the user's)."""
    if isinstance(v, bytes):
        return v.decode(errors="replace")
    if isinstance(v, np.ndarray):
        return _attr(v.reshape(-1)[0]) if v.size == 1 else [_attr(x) for x in v.reshape(-1)]
    return v.item() if hasattr(v, "item") else v


#: rows per chunk when a reader chooses (HDF5, CSV, .mat)
_ROWS = 1 << 18


def _zarr_arrays(path: Path) -> tuple[_Arrays, xr.Dataset]:
    """A Zarr store's arrays, read no further than its commit and its chunk files vouch
    for (``quatd.offline.zarr_store``): a shape that lies is never believed."""
    import xarray as xr
    import zarr

    from quatd.offline.layout import FORMAT
    from quatd.offline.zarr_store import StoreError, bounds

    try:
        root = zarr.open_group(path, mode="r", use_consolidated=False)
        b = bounds(path, root, FORMAT)
    except StoreError as exc:
        raise InputError(str(exc)) from None
    except Exception as exc:
        raise InputError(f"{path}: not a readable Zarr store ({exc})") from None
    try:
        ds = (_bounded_dataset(path, root, b.rows) if b.cut else
              xr.open_zarr(path, consolidated=False, decode_times=False,
                           mask_and_scale=False))
    except Exception as exc:
        raise InputError(f"{path}: not a readable Zarr store ({exc})") from None
    return _Arrays(path, list(ds.variables), lambda n: ds[n].shape, lambda n: ds[n].dtype,
                   lambda n: ds[n].data, lambda n: dict(ds[n].attrs), "array"), ds


def _bounded_dataset(path: Path, root: Any, rows: int) -> xr.Dataset:
    """A recording whose arrays are longer than its committed ``rows`` (a writer that
    stopped mid-append, or metadata that lies): every channel up to ``rows``, through
    ``BoundedArray`` (Dask's chunks are made for those rows only)."""
    import dask.array as da
    import xarray as xr

    from quatd.offline.zarr_store import BoundedArray, dims_of_array

    data, coords = {}, {}
    for name, arr in root.arrays():
        dims = dims_of_array(arr)
        attrs = {k: v for k, v in arr.attrs.items() if k != "_ARRAY_DIMENSIONS"}
        if dims and dims[0] == "time":
            lazy = BoundedArray(path, name, rows, arr.shape, arr.dtype)
            data[name] = (dims, da.from_array(lazy, chunks=(arr.chunks[0], *arr.shape[1:]),
                                              name=f"quatd-zarr-{path}-{name}-{rows}"),
                          attrs)
        elif dims:
            coords[name] = (dims, arr[...])
    return xr.Dataset(data, coords=coords, attrs=dict(root.attrs))


def _mat_arrays(path: Path) -> _Arrays:
    import scipy.io

    try:
        mat = scipy.io.loadmat(path, squeeze_me=False)
    except NotImplementedError:  # v7.3: HDF5 underneath
        return _h5_arrays(path, transpose=True)
    except Exception as exc:
        raise InputError(f"{path}: not a readable .mat file ({exc})") from None
    arrays, refused = {}, {}
    for k, v in mat.items():
        if k.startswith("__"):
            continue
        if isinstance(v, np.ndarray) and v.dtype.kind in "fiub":
            arrays[k] = v
        else:
            refused[k] = _mat_kind(v)
    out = _Arrays(path, list(arrays), lambda n: arrays[n].shape, lambda n: arrays[n].dtype,
                  lambda n: arrays[n], what="variable")
    out.refused = refused
    return out


def _mat_kind(v: Any) -> str:
    """What a ``.mat`` variable that is no real array is, in MATLAB's words."""
    if not isinstance(v, np.ndarray):
        return f"a {type(v).__name__}"
    if v.dtype.kind == "c":
        return f"complex ({v.dtype})"
    if v.dtype.names:
        return f"a struct (fields {', '.join(v.dtype.names)})"
    if v.dtype.kind == "O":
        return "a cell array"
    if v.dtype.kind in "US":
        return "text (a char array)"
    return f"of dtype {v.dtype}"


def _csv_arrays(path: Path) -> _Arrays:
    skip = 0  # comment lines (#) before the header
    try:
        # utf-8-sig: a byte-order mark (spreadsheet exports write one) is not part of the
        # first column's name
        with path.open(encoding="utf-8-sig") as fh:
            header = fh.readline()
            while header.startswith("#"):
                skip += 1
                header = fh.readline()
            header = header.strip()
    except (OSError, UnicodeDecodeError) as exc:
        raise InputError(f"{path}: cannot read ({exc})") from None
    names = [c.strip() for c in header.split(",")]
    if not header or len(set(names)) != len(names):
        raise InputError(f"{path}: line {skip + 1}: expected a header of distinct column "
                         "names")
    try:
        data = np.loadtxt(path, delimiter=",", skiprows=skip + 1, ndmin=2, dtype=np.float64,
                          comments="#")
    except ValueError as exc:
        raise InputError(f"{path}: {exc} (counting from the first line after the header)"
                         ) from None
    if data.shape[1] != len(names):
        raise InputError(f"{path}: the header names {len(names)} columns, the rows have "
                         f"{data.shape[1]}")
    cols = {n: data[:, i] for i, n in enumerate(names)}
    arrays = _Arrays(path, names, lambda n: cols[n].shape, lambda n: cols[n].dtype,
                     lambda n: cols[n], what="column")
    arrays.first_line = skip + 2
    return arrays


def _column(arrays: _Arrays, name: str, key: str, n: int | None) -> Any:
    """A 1-D array of length ``n`` (a MATLAB (N, 1) or (1, N) is accepted)."""
    arrays.need(name, key)
    shape = arrays.shape(name)
    a = arrays.get(name)
    if len(shape) == 2 and 1 in shape:
        a = a.reshape(-1)
        shape = (shape[0] * shape[1],)
    if len(shape) != 1 or (n is not None and shape[0] != n):
        want = f"({n},)" if n is not None else "(N,)"
        raise InputError(f"{arrays.path}: {key}: {arrays.what} {name!r} has shape {shape}, "
                         f"expected {want}")
    _numeric(arrays, name, key)
    return a


def _numeric(arrays: _Arrays, name: str, key: str) -> None:
    if arrays.dtype(name).kind not in "fiu":
        raise InputError(f"{arrays.path}: {key}: {arrays.what} {name!r} has dtype "
                         f"{arrays.dtype(name)}, expected numbers")


def _stack(parts: list[Any]) -> Any:
    import dask.array as da

    if any(hasattr(p, "dask") for p in parts):
        return da.stack([p if hasattr(p, "dask") else da.from_array(p) for p in parts], axis=-1)
    return np.stack(parts, axis=-1)


def open_input(path: str | Path, mapping: Mapping[str, str] | None = None,
               angle_units: str | None = None, sensors: int | None = None,
               default_units: str | None = None, with_world: bool = False) -> xr.Dataset:
    """``path`` as a dataset of the recording layout (lazy where the format allows).

    ``mapping`` as in the module doc; ``angle_units`` "rad" or "deg", what the user says the
    file holds (a file's own ``units`` attribute that disagrees is refused);
    ``default_units`` what to assume when neither says (the configuration's
    ``table.angle_units``: a quatd recording says "rad", its angles are converted on
    arrival); ``sensors`` the K the configuration expects (None: what the file has);
    ``with_world``: keep a recording's ``world`` (what its daemon published; left out by
    default, the correction makes its own).
    """
    import xarray as xr

    p = Path(path)
    if not p.exists():
        raise InputError(f"{p}: no such file")
    kind = kind_of(p)
    zds = None
    if kind == "zarr":
        arrays, zds = _zarr_arrays(p)
    elif kind == "hdf5":
        arrays = _h5_arrays(p)
    elif kind == "mat":
        arrays = _mat_arrays(p)
    else:
        arrays = _csv_arrays(p)
    m = dict(mapping or {})
    accel = _accel(arrays, m, kind, sensors)
    n, k = accel.shape[0], accel.shape[1]
    angles, units = _angles(arrays, m, kind, n)
    if units is not None and angle_units is not None and units != angle_units:
        raise InputError(f"{p}: attitude: the file says its angles are in {units!r}, the "
                         f"configuration or --angle-units says {angle_units!r}")
    units = units or angle_units or default_units or "rad"
    if units not in ("rad", "deg"):
        raise InputError(f"{p}: attitude: units {units!r}, expected 'rad' or 'deg'")
    if angles.dtype.kind != "f":
        angles = angles.astype(np.float64)
    ds = xr.Dataset(
        {"accel": (("time", "sensor", "axis"), accel, {"frame": "body"}),
         "angles": (("time", "angle"), angles, {"units": units})},
        coords=labels_coords({"sensor": [str(i) for i in range(k)], "axis": AXES,
                              "angle": ANGLES}))
    for key, dtype in (("t", None), ("seq", None), ("status", np.uint16)):
        name = m.get(key, key)
        if name in arrays.names or key in m:
            col = _column(arrays, name, key, n)
            if kind == "csv" and key in _CSV_INTEGERS:  # CSV holds text: no dtype said it
                col = _csv_integers(arrays, name, key, col)
            if dtype is not None and arrays.dtype(name) != dtype:
                if kind != "csv":
                    raise InputError(f"{p}: {key}: {arrays.what} {name!r} has dtype "
                                     f"{arrays.dtype(name)}, expected uint16")
                col = col.astype(dtype)
            ds[key] = ("time", col)
    if zds is not None:  # a recording: its other channels and attributes come along
        for name in zds.data_vars:
            if name not in ds.variables and name not in m.values() and (
                    with_world or name != "world"):
                ds[name] = zds[name]
        ds.attrs.update(zds.attrs)
    return ds


#: CSV columns that hold integers, and their range: a status word is 16 bits (a value
#: outside would wrap: -1 to 65535, 70000 to 4464, NaN to 0, a clean sample), a counter
#: is -1 (none) or more
_CSV_INTEGERS = {"status": (0, 65535), "seq": (-1, 2**63 - 1)}


def _csv_integers(arrays: _Arrays, name: str, key: str, col: np.ndarray) -> np.ndarray:
    """``col`` as int64 when every value is an integer within ``key``'s range, else
    ``InputError`` naming the first line that is not."""
    lo, hi = _CSV_INTEGERS[key]
    with np.errstate(invalid="ignore"):
        bad = ~(np.isfinite(col) & (col == np.round(col)) & (col >= lo) & (col <= hi))
    if bad.any():
        i = int(np.argmax(bad))
        raise InputError(f"{arrays.path}: {key}: column {name!r} line {arrays.first_line + i} "
                         f"holds {col[i]:g}, expected an integer {lo}..{hi}")
    return col.astype(np.int64)


def _accel(arrays: _Arrays, m: dict[str, str], kind: str, sensors: int | None) -> Any:
    per_axis = sorted((k for k in m if k.startswith("accel.")),
                      key=lambda k: (int(k.split(".")[1]), k.split(".")[2]))
    if not per_axis and "accel" not in m and kind == "csv":
        per_axis = [c for c in arrays.names if re.fullmatch(r"accel\.\d+\.[xyz]", c)]
        m.update({c: c for c in per_axis})
        if not per_axis:
            raise InputError(f"{arrays.path}: accel: no columns accel.<k>.<x|y|z> (the "
                             f"header has {', '.join(arrays.names)}); give --map "
                             "accel.0.x=COLUMN ...")
    if per_axis:
        ks = sorted({int(k.split(".")[1]) for k in per_axis})
        want = [f"accel.{s}.{a}" for s in range(len(ks)) for a in AXES]
        missing = [w for w in want if w not in m]
        if missing or ks != list(range(len(ks))):
            raise InputError(f"{arrays.path}: accel: the mapping must name every axis of "
                             f"sensors 0..K-1; missing {', '.join(missing) or 'sensor numbers'}")
        first = m[want[0]]
        n = _column(arrays, first, want[0], None).shape[0]
        cols = [_column(arrays, m[w], w, n) for w in want]
        dtypes = {arrays.dtype(m[w]) for w in want}
        a = _stack(cols).reshape(n, len(ks), 3)
        if len(dtypes) == 1 and next(iter(dtypes)) in (np.float32, np.float64):
            a = a.astype(next(iter(dtypes)))
        else:
            a = a.astype(np.float64)
    else:
        name = m.get("accel", "accel")
        arrays.need(name, "accel")
        shape = arrays.shape(name)
        a = arrays.get(name)
        if len(shape) == 2 and shape[1] % 3 == 0 and shape[1] > 0:
            a = a.reshape(shape[0], shape[1] // 3, 3)
        elif len(shape) != 3 or shape[2] != 3:
            raise InputError(f"{arrays.path}: accel: {arrays.what} {name!r} has shape "
                             f"{shape}, expected (N, K, 3) or (N, 3K)")
        _numeric(arrays, name, "accel")
        if arrays.dtype(name) not in (np.float32, np.float64):
            a = a.astype(np.float64)
    if a.shape[1] == 0:
        raise InputError(f"{arrays.path}: accel: shape {tuple(a.shape)}: no sensors")
    if sensors is not None and a.shape[1] != sensors:
        raise InputError(f"{arrays.path}: accel: {a.shape[1]} sensors, the configuration's "
                         f"table has {sensors}")
    return a


def _angles(arrays: _Arrays, m: dict[str, str], kind: str, n: int) -> tuple[Any, str | None]:
    per = [f"attitude.{a}" for a in ANGLES]
    if kind == "csv" and "attitude" not in m and not any(k in m for k in per):
        for alias in _ANGLE_ALIASES:
            if all(f"{alias}.{a}" in arrays.names for a in ANGLES):
                m.update({f"attitude.{a}": f"{alias}.{a}" for a in ANGLES})
                break
        else:
            raise InputError(f"{arrays.path}: attitude: no columns attitude.roll, "
                             "attitude.pitch, attitude.yaw; give --map attitude.roll=COLUMN")
    if any(k in m for k in per):
        missing = [k for k in per if k not in m]
        if missing:
            raise InputError(f"{arrays.path}: attitude: the mapping is missing "
                             f"{', '.join(missing)}")
        return _stack([_column(arrays, m[k], k, n) for k in per]), None
    name = m.get("attitude", "angles")
    arrays.need(name, "attitude")
    shape = arrays.shape(name)
    if shape != (n, 3):
        raise InputError(f"{arrays.path}: attitude: {arrays.what} {name!r} has shape {shape}, "
                         f"expected ({n}, 3) (roll, pitch, yaw per sample)")
    _numeric(arrays, name, "attitude")
    units = arrays.attrs(name).get("units")
    if units is not None and not isinstance(units, str):
        raise InputError(f"{arrays.path}: attitude: {arrays.what} {name!r} has a units "
                         f"attribute {units!r}, expected 'rad' or 'deg'")
    return arrays.get(name), units


# -- writing ------------------------------------------------------------------------------


def write_output(ds: xr.Dataset, path: Path, kind: str,
                 compute: Callable[[list], list]) -> None:
    """Write ``ds`` to ``path`` as ``kind`` ("zarr", "hdf5", "csv"); ``compute`` evaluates a
    list of lazy arrays (on the chosen scheduler) and returns NumPy arrays."""
    if kind == "zarr":
        # consolidated, so xr.open_zarr reads it without a warning (zarr warns that v3
        # has no specification for consolidation yet: said here, not at every run)
        with warnings.catch_warnings():
            warnings.filterwarnings("ignore", message="Consolidated metadata")
            # every chunk stored, also one all fill value (a stretch of status 0): an
            # output keeps a recording's attributes, format version 2 included, which
            # says an absent chunk is a lost one (``quatd.offline.zarr_store``)
            delayed = ds.to_zarr(path, mode="w", compute=False, consolidated=True,
                                 zarr_format=3, write_empty_chunks=True)
            compute([delayed])
        return
    names = [n for n in ds.data_vars if ds[n].dims and ds[n].dims[0] == "time"]
    n = ds.sizes["time"]
    chunks = _even_chunks(ds, names)
    if kind == "hdf5":
        import h5py

        with h5py.File(path, "w") as f:
            for k, v in ds.attrs.items():
                f.attrs[k] = v if isinstance(v, (int, float, str)) else json.dumps(v)
            out = {}
            for name in names:
                v = ds[name]
                out[name] = f.create_dataset(name, shape=v.shape, dtype=v.dtype,
                                             chunks=(min(max(n, 1), 65536), *v.shape[1:]))
                out[name].attrs["dims"] = json.dumps(list(v.dims))
                for k, val in v.attrs.items():
                    out[name].attrs[k] = val
            for name in ds.coords:
                f.create_dataset(f"coords/{name}", data=np.asarray(ds[name].values, dtype="S"))
            for start, stop in chunks:
                parts = compute([ds[name].data[start:stop] for name in names])
                for name, part in zip(names, parts, strict=True):
                    out[name][start:stop] = part
        return
    columns = _csv_columns(ds, names)
    fmt = ["%.17g" if ds[name].dtype.kind == "f" else "%d" for _, name, _ in columns]
    with path.open("w", encoding="utf-8") as fh:
        fh.write(",".join(c for c, _, _ in columns) + "\n")
        for start, stop in chunks:
            parts = dict(zip(names, compute([ds[name].data[start:stop] for name in names]),
                             strict=True))
            table = np.column_stack([parts[name].reshape(stop - start, -1)[:, i]
                                     for _, name, i in columns])
            np.savetxt(fh, table, delimiter=",", fmt=fmt)


def _csv_columns(ds: xr.Dataset, names: list[str]) -> list[tuple[str, str, int]]:
    """``(header, variable, flat index)`` of every CSV column, in the drivers' vocabulary."""
    out = []
    for name in names:
        v = ds[name]
        labels = [[str(x) for x in ds[d].values] if d in ds.coords else
                  [str(i) for i in range(v.sizes[d])] for d in v.dims[1:]]
        head = "attitude" if name == "angles" else name
        flat = [head]
        for dim in labels:
            flat = [f"{f}.{lab}" for f in flat for lab in dim]
        out += [(h, name, i) for i, h in enumerate(flat)]
    return out


def _even_chunks(ds: xr.Dataset, names: list[str]) -> list[tuple[int, int]]:
    n = ds.sizes["time"]
    step = _ROWS
    for name in names:
        ch = ds[name].chunks
        if ch:
            step = max(1, ch[0][0])
            break
    return [(i, min(n, i + step)) for i in range(0, n, step)] or [(0, 0)]
