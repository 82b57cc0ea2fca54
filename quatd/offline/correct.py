"""Offline correction of a labelled dataset: the daemon's block kernel over time chunks.

``correct_dataset`` is the library form of ``quatd correct``: an ``xarray.Dataset`` in the
recording layout (``quatd.offline.layout``) goes in, a lazy one with ``world`` and
``status`` comes out.  Each time chunk is one call of the very kernel the daemon's corrector
runs (``quatd.rotation.kernel.correct_block`` with the GIL released, the plan from
``quatd.stream.corrector.correction_plan``), so a recording corrected offline equals, bit
for bit, what the daemon published: same arithmetic per sample, same status bits (the
recorded ``status`` goes in, the kernel ORs ``INVALID_INPUT`` where it finds NaN, Inf or an
out-of-range value and keeps ``PASSTHROUGH`` rows' body-frame input).
"""

from __future__ import annotations

import math
from typing import TYPE_CHECKING

import numpy as np

from quatd.rotation import kernel
from quatd.stream.corrector import correction_plan
from quatd.stream.status import STATUS_DTYPE

if TYPE_CHECKING:
    import xarray as xr

#: time rows per chunk when the input is NumPy-backed (262 144 samples of 4 sensors in
#: float64: 25 MB of accel, tens of ms of kernel per chunk)
DEFAULT_CHUNK = 1 << 18


class DatasetError(ValueError):
    """The dataset does not have the layout ``correct_dataset`` needs; the message names
    the variable and what was expected."""


def _kernel_chunk(att: np.ndarray, accel: np.ndarray, status: np.ndarray, plan: np.ndarray,
                  quat: bool) -> tuple[np.ndarray, np.ndarray]:
    """One time chunk: ``(world, status)`` from the kernel (runs in a Dask worker thread)."""
    n = accel.shape[0]
    acc = np.ascontiguousarray(accel)
    out = np.empty_like(acc)
    st = np.array(status, dtype=STATUS_DTYPE, order="C", copy=True)
    a = np.ascontiguousarray(att, dtype=np.float64)
    scratch = np.empty(kernel.SCRATCH_PER_SAMPLE * max(1, min(n, kernel.CHUNK)))
    if n:
        fn = kernel.correct_block_quat_released if quat else kernel.correct_block_released
        fn(a, acc, out, st, n, plan, scratch)
    return out, st


def attitude_of(ds: xr.Dataset) -> tuple[xr.DataArray, bool]:
    """The attitude the kernel takes, ``(array, is_quaternion)``: the recorded ``quat`` when
    the recording says the daemon corrected with it (``attitude = "quat"``: the time join),
    else ``angles`` in radians (``units`` "deg" converted as the daemon does)."""
    if ds.attrs.get("attitude") == "quat":
        if "quat" not in ds:
            raise DatasetError("quat: the dataset's attitude is 'quat' but it has no quat "
                               "variable")
        q = ds["quat"]
        _check_dims(q, ("time", "component"), 4)
        return q, True
    if "angles" not in ds:
        raise DatasetError("angles: missing (dims time, angle; angle = roll, pitch, yaw)")
    a = ds["angles"]
    _check_dims(a, ("time", "angle"), 3)
    units = a.attrs.get("units")
    if units not in ("rad", "deg"):
        raise DatasetError(f"angles: attribute units must be 'rad' or 'deg', got {units!r}")
    if a.dtype.kind != "f":
        raise DatasetError(f"angles: expected a float dtype, got {a.dtype}")
    if units == "deg":
        # the daemon's conversion (TableConfig.angle_scale): one float64 product per angle
        a = a.astype(np.float64) * (math.pi / 180.0)
    return a, False


def _check_dims(v: xr.DataArray, dims: tuple[str, ...], last: int) -> None:
    if tuple(v.dims) != dims:
        raise DatasetError(f"{v.name}: expected dims {dims}, got {tuple(v.dims)}")
    if v.shape[-1] != last:
        raise DatasetError(f"{v.name}: expected {last} elements along {dims[-1]}, got "
                           f"{v.shape[-1]}")


def correct_dataset(ds: xr.Dataset, order: str = "body", mount: object | None = None,
                    gravity: float = 0.0, accel_limit: float = math.inf,
                    angle_limit_deg: float = math.inf) -> xr.Dataset:
    """``ds`` with ``world`` (time, sensor, axis) and ``status`` (time) added, lazily.

    ``ds`` holds ``accel`` (dims time, sensor, axis; axis = x, y, z; float32 or float64,
    body frame, any units) and ``angles`` (dims time, angle; angle = roll, pitch, yaw;
    attribute ``units`` "rad" or "deg"), NumPy- or Dask-backed; a ``status`` variable, when
    present, is where the bits start (a recording's: the daemon's join flags kept).
    ``order`` is the rotation order (``"body"`` = article Eq. 9 + 13, ``"world"`` = Eq. 11
    + 15, or a permutation of ``"xyz"``), ``mount`` (K, 4) scalar-first sensor → table
    quaternions, ``gravity`` subtracted from world z in the acceleration units;
    ``accel_limit`` (acceleration units) and ``angle_limit_deg`` flag larger readings
    ``INVALID_INPUT`` as the daemon's ``[assembler]`` limits do.

    Nothing is computed until asked (``.compute()``, ``.to_zarr()``): the work is one
    kernel call per time chunk, run by whatever Dask scheduler is active.  Raises
    ``DatasetError`` naming the variable when the layout is wrong.
    """
    import dask.array as da
    import xarray as xr

    if "accel" not in ds:
        raise DatasetError("accel: missing (dims time, sensor, axis; axis = x, y, z)")
    acc = ds["accel"]
    _check_dims(acc, ("time", "sensor", "axis"), 3)
    if acc.dtype not in (np.float32, np.float64):
        raise DatasetError(f"accel: expected dtype float32 or float64, got {acc.dtype}")
    att, quat = attitude_of(ds)
    sensors = acc.shape[1]
    plan = correction_plan(order, sensors, mount, gravity, accel_limit, angle_limit_deg)
    if "status" in ds:
        st = ds["status"]
        if tuple(st.dims) != ("time",) or st.dtype != STATUS_DTYPE:
            raise DatasetError(f"status: expected dims ('time',) and dtype uint16, got "
                               f"{tuple(st.dims)} {st.dtype}")
    else:
        st = xr.zeros_like(acc.isel(sensor=0, axis=0, drop=True), dtype=STATUS_DTYPE)
    # one chunking for the three inputs (the accel's along time, or DEFAULT_CHUNK rows)
    chunks = acc.chunks[0] if acc.chunks else even_chunks(acc.shape[0], DEFAULT_CHUNK)
    acc_d = _dask(acc.data, da).rechunk({0: chunks, 1: -1, 2: -1})
    att_d = _dask(att.data, da).rechunk({0: chunks, 1: -1})
    st_d = _dask(st.data, da).rechunk({0: chunks})
    # one Dask task per chunk returns both outputs: the kernel runs once per chunk
    world_d, status_d = da.apply_gufunc(
        _kernel_chunk, "(b),(s,a),()->(s,a),()", att_d, acc_d, st_d, plan=plan, quat=quat,
        output_dtypes=[acc_d.dtype, STATUS_DTYPE])
    out = ds.copy()
    out["world"] = xr.DataArray(world_d, dims=acc.dims, coords=acc.coords, attrs={
        "frame": "world", "units": acc.attrs.get("units", ""),
        "long_name": "world-frame acceleration"})
    out["status"] = xr.DataArray(status_d, dims=("time",),
                                 attrs={"long_name": "quatd.Status bits"})
    out.attrs = {**ds.attrs, "order": order, "gravity": float(gravity)}
    return out


def _dask(a: object, da: object) -> object:
    """``a`` as a Dask array (one chunk when it is NumPy; rechunked by the caller)."""
    return a if hasattr(a, "dask") else da.from_array(a, chunks=-1)


def even_chunks(n: int, size: int) -> tuple[int, ...]:
    """Chunks of ``size`` rows (the last shorter) covering ``n``: Dask's chunk tuple."""
    if n == 0:
        return (0,)
    return tuple(min(size, n - i) for i in range(0, n, size))
