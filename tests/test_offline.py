"""Offline correction (``quatd.offline``, ``quatd correct``): scipy is the oracle for the
rotation, the files are written by h5py, scipy.io, NumPy and zarr themselves, and every
output is read back by xarray."""

from __future__ import annotations

import json
import math
from pathlib import Path

import dask
import h5py
import numpy as np
import pytest
import scipy.io
import xarray as xr
import zarr
from dask.callbacks import Callback
from scipy.spatial.transform import Rotation

import quatd
from quatd.cli import main
from quatd.offline import correct_dataset
from quatd.offline.formats import labels_coords
from quatd.stream.status import Status
from tests.conftest import scipy_apply


def _data(n: int = 3000, k: int = 3, seed: int = 4) -> tuple[np.ndarray, np.ndarray]:
    rng = np.random.default_rng(seed)
    return rng.normal(size=(n, k, 3)), rng.uniform(-0.6, 0.6, size=(n, 3))


def _dataset(acc: np.ndarray, ang: np.ndarray, units: str = "rad",
             chunks: int | None = None) -> xr.Dataset:
    ds = xr.Dataset({"accel": (("time", "sensor", "axis"), acc),
                     "angles": (("time", "angle"), ang, {"units": units})},
                    coords=labels_coords({"sensor": [str(i) for i in range(acc.shape[1])],
                                          "axis": "xyz", "angle": ["roll", "pitch", "yaw"]}))
    return ds.chunk({"time": chunks}) if chunks else ds


class _Count(Callback):
    def __init__(self) -> None:
        super().__init__()
        self.tasks = 0

    def _pretask(self, key, dsk, state) -> None:
        self.tasks += 1


@pytest.mark.parametrize("order", ["body", "world", "yzx"])
def test_correct_dataset_matches_scipy_and_is_lazy(order: str) -> None:
    acc, ang = _data()
    counter = _Count()
    with counter:
        out = correct_dataset(_dataset(acc, ang, chunks=700), order=order)
    assert counter.tasks == 0, "correct_dataset computed something before it was asked"
    assert hasattr(out["world"].data, "dask") and out["world"].dims == ("time", "sensor",
                                                                        "axis")
    world, status = dask.compute(out["world"].data, out["status"].data)
    np.testing.assert_allclose(world, scipy_apply(order, ang, acc), rtol=0, atol=1e-12)
    assert status.dtype == np.uint16 and not status.any()
    # the public kernel gives the same bits: one source of truth
    assert np.array_equal(world, quatd.correct(acc, ang, order=order))


def test_degrees_mount_gravity_and_invalid_rows() -> None:
    acc, ang = _data(n=500, k=2)
    acc[7, 1, 2] = np.nan
    ang[9, 0] = np.inf
    mount = Rotation.from_euler("z", [[90], [0]], degrees=True).as_quat(scalar_first=True)
    out = correct_dataset(_dataset(acc, np.degrees(ang), "deg"), mount=mount, gravity=1.0)
    world, status = out["world"].values, out["status"].values
    ref = np.stack([scipy_apply("body", ang, Rotation.from_quat(
        mount[m], scalar_first=True).apply(acc[:, m]))for m in range(2)], axis=1)
    ref[..., 2] -= 1.0
    ok = np.ones(500, bool)
    ok[[7, 9]] = False
    np.testing.assert_allclose(world[ok], ref[ok], rtol=0, atol=1e-9)
    assert status[7] == status[9] == Status.INVALID_INPUT and not status[ok].any()
    assert np.isnan(world[7, 1]).all() and np.isfinite(world[7, 0]).all()
    assert np.isnan(world[9]).all()


def test_recorded_status_bits_are_kept_and_passthrough_rows_stay_raw() -> None:
    acc, ang = _data(n=64, k=1)
    ds = _dataset(acc, ang)
    st = np.zeros(64, np.uint16)
    st[3] = Status.GAP_BEFORE
    st[4] = Status.PASSTHROUGH | Status.STALE
    ds["status"] = ("time", st)
    out = correct_dataset(ds)
    assert out["status"].values[3] == Status.GAP_BEFORE
    assert np.array_equal(out["world"].values[4], acc[4])  # passthrough: body frame as is


def test_layout_errors_name_the_variable() -> None:
    acc, ang = _data(n=10)
    with pytest.raises(ValueError, match="angles: attribute units must be"):
        correct_dataset(_dataset(acc, ang, units="grad"))
    bad = _dataset(acc, ang).rename({"axis": "component"})
    with pytest.raises(ValueError, match=r"accel: expected dims \('time', 'sensor', 'axis'\)"):
        correct_dataset(bad)
    with pytest.raises(ValueError, match="angles: missing"):
        correct_dataset(_dataset(acc, ang).drop_vars("angles"))


# -- quatd correct: formats ---------------------------------------------------------------


def _files(tmp: Path, acc: np.ndarray, ang_deg: np.ndarray) -> dict[str, Path]:
    n, k = acc.shape[:2]
    cols = ["t", *(f"accel.{m}.{a}" for m in range(k) for a in "xyz"),
            "attitude.roll", "attitude.pitch", "attitude.yaw"]
    table = np.column_stack([np.arange(n) / 1000.0, acc.reshape(n, -1), ang_deg])
    paths = {"csv": tmp / "run_csv.csv", "h5": tmp / "run_h5.h5", "mat": tmp / "run_mat.mat",
             "mat73": tmp / "run_mat73.mat"}
    np.savetxt(paths["csv"], table, delimiter=",", header=",".join(cols), comments="",
               fmt="%.17g")
    with h5py.File(paths["h5"], "w") as f:
        f["data/acc"] = acc
        f["data/att"] = ang_deg
    scipy.io.savemat(paths["mat"], {"accel": acc, "angles": ang_deg})
    # MATLAB v7.3: HDF5 with a 512-byte MATLAB header, arrays stored column-major
    with h5py.File(paths["mat73"], "w", userblock_size=512) as f:
        f["accel"] = acc.T
        f["angles"] = ang_deg.T
    with paths["mat73"].open("r+b") as fh:
        fh.write(b"MATLAB 7.3 MAT-file, Platform: GLNXA64, Created on: Fri Dec 18 2026 "
                 b"HDF5 schema 1.00 .".ljust(116, b" ") + b"\x00" * 8 + b"\x00\x02IM")
    return paths


def test_correct_every_input_format_to_every_output_format(tmp_path: Path) -> None:
    acc, ang = _data(n=2500, k=2)
    deg = np.degrees(ang)
    ref = quatd.correct(acc, deg * (math.pi / 180.0))
    np.testing.assert_allclose(ref, scipy_apply("body", ang, acc), atol=1e-12)
    p = _files(tmp_path, acc, deg)
    out = tmp_path / "out"
    assert main(["correct", str(p["csv"]), str(p["mat"]), str(p["mat73"]), "-o", str(out),
                 "--angle-units", "deg", "--no-progress"]) == 0
    assert main(["correct", str(p["h5"]), "-o", str(out / "h5.zarr"), "--map",
                 "accel=data/acc", "--map", "attitude=data/att", "--angle-units", "deg",
                 "--no-progress"]) == 0
    for name in ("run_csv", "run_mat", "run_mat73", "h5"):
        ds = xr.open_zarr(out / f"{name}.zarr")
        assert np.array_equal(ds["world"].values, ref), name
        assert ds.attrs["quatd_version"] == quatd.__version__
        assert json.loads((out / f"{name}.zarr.done").read_text())["samples"] == 2500
    assert np.array_equal(xr.open_zarr(out / "run_csv.zarr")["t"].values,
                          np.arange(2500) / 1000.0)
    # HDF5 and CSV outputs hold the same numbers
    assert main(["correct", str(p["mat"]), "-o", str(tmp_path / "o.h5"), "--angle-units",
                 "deg", "--no-progress"]) == 0
    with h5py.File(tmp_path / "o.h5") as f:
        assert np.array_equal(f["world"][...], ref)
        assert not f["status"][...].any()
    assert main(["correct", str(p["mat"]), "-o", str(tmp_path / "o.csv"), "--angle-units",
                 "deg", "--no-progress"]) == 0
    with (tmp_path / "o.csv").open() as fh:
        header = fh.readline().strip().split(",")
    back = np.loadtxt(tmp_path / "o.csv", delimiter=",", skiprows=1)
    cols = [header.index(f"world.{m}.{a}") for m in range(2) for a in "xyz"]
    assert np.array_equal(back[:, cols].reshape(2500, 2, 3), ref)


def test_per_column_mapping_and_units_from_the_config(tmp_path: Path) -> None:
    acc, ang = _data(n=300, k=1)
    names = ["ax", "ay", "az", "r", "p", "y"]
    np.savetxt(tmp_path / "lab.csv", np.column_stack([acc[:, 0], np.degrees(ang)]),
               delimiter=",", header=",".join(names), comments="", fmt="%.17g")
    cfg = tmp_path / "lab.toml"
    cfg.write_text('[table]\nsensors = 1\nangle_units = "deg"\norder = "world"\n'
                   '[offline.map]\n"accel.0.x" = "ax"\n"accel.0.y" = "ay"\n'
                   '"accel.0.z" = "az"\n"attitude.roll" = "r"\n"attitude.pitch" = "p"\n'
                   '"attitude.yaw" = "y"\n'
                   '[[source]]\ndriver = "sim"\n[[sink]]\ndriver = "memory"\n')
    assert main(["correct", str(tmp_path / "lab.csv"), "-o", str(tmp_path / "lab.zarr"),
                 "--config", str(cfg), "--no-progress"]) == 0
    world = xr.open_zarr(tmp_path / "lab.zarr")["world"].values
    np.testing.assert_allclose(world, scipy_apply("world", ang, acc), atol=1e-12)


# -- bad input ----------------------------------------------------------------------------


def test_bad_inputs_exit_2_naming_the_place(tmp_path: Path, capsys) -> None:
    acc, ang = _data(n=50, k=1)
    p = _files(tmp_path, acc, np.degrees(ang))
    ragged = tmp_path / "ragged.csv"
    lines = p["csv"].read_text().splitlines()
    lines[5] = ",".join(lines[5].split(",")[:-1])
    ragged.write_text("\n".join(lines) + "\n")
    missing = tmp_path / "missing.h5"
    with h5py.File(missing, "w") as f:
        f["accel"] = acc
    wrong = tmp_path / "wrong.mat"
    scipy.io.savemat(wrong, {"accel": acc, "angles": np.zeros((50, 2))})
    out = tmp_path / "out"
    cases = {ragged: "ragged.csv: the number of columns changed",
             missing: "missing.h5: attitude: no dataset 'angles'",
             wrong: "wrong.mat: attitude: variable 'angles' has shape (50, 2), expected "
                    "(50, 3)"}
    for path, said in cases.items():
        assert main(["correct", str(path), "-o", str(out), "--no-progress"]) == 2
        err = capsys.readouterr().err
        assert said in err, err
        stem = path.stem
        assert not (out / f"{stem}.zarr").exists() and not (out / f"{stem}.zarr.done").exists()


def test_truncated_zarr_chunk_is_named_and_leaves_nothing_complete(tmp_path: Path,
                                                                   capsys) -> None:
    acc, ang = _data(n=4000, k=2)
    src = tmp_path / "rec.zarr"
    _dataset(acc, ang).chunk({"time": 1000}).to_zarr(src, zarr_format=3, consolidated=False)
    chunk = src / "accel" / "c" / "2" / "0" / "0"
    chunk.write_bytes(chunk.read_bytes()[:20])  # truncated, as by a full disk
    assert main(["correct", str(src), "-o", str(tmp_path / "out"), "--no-progress"]) == 2
    err = capsys.readouterr().err
    assert "rec.zarr: array 'accel' chunk 2 (rows 2000..2999) cannot be read" in err, err
    assert not list((tmp_path / "out").glob("*")) if (tmp_path / "out").exists() else True


def test_resume_skips_what_is_done_and_overwrite_replaces(tmp_path: Path, capsys) -> None:
    acc, ang = _data(n=100, k=1)
    p = _files(tmp_path, acc, np.degrees(ang))
    out = tmp_path / "out"
    args = ["correct", str(p["csv"]), str(p["mat"]), "-o", str(out), "--angle-units", "deg",
            "--no-progress"]
    assert main(args) == 0
    (out / "run_mat.zarr.done").unlink()  # as if interrupted before its marker
    capsys.readouterr()
    assert main(args) == 2  # outputs exist: neither replaced nor resumed unasked
    assert "exists: give --overwrite" in capsys.readouterr().err
    mtime = (out / "run_csv.zarr.done").stat().st_mtime_ns
    assert main([*args, "--resume"]) == 0
    said = capsys.readouterr().out
    assert "run_csv.csv: skipped" in said and "run_mat.mat -> " in said
    assert (out / "run_csv.zarr.done").stat().st_mtime_ns == mtime
    assert (out / "run_mat.zarr.done").exists()
    assert main([*args, "--overwrite"]) == 0
    assert (out / "run_csv.zarr.done").stat().st_mtime_ns != mtime


@pytest.mark.process
def test_a_distributed_cluster_gives_the_same_output(tmp_path: Path) -> None:
    from distributed import LocalCluster

    acc, ang = _data(n=20000, k=4)
    src = tmp_path / "big.zarr"
    _dataset(acc.astype(np.float32), ang).chunk({"time": 2500}).to_zarr(
        src, zarr_format=3, consolidated=False)
    assert main(["correct", str(src), "-o", str(tmp_path / "local.zarr"), "--no-progress"]) == 0
    with LocalCluster(n_workers=2, threads_per_worker=1, host="127.0.0.1",
                      dashboard_address=None, scheduler_port=0) as cluster:
        assert cluster.scheduler_address.startswith("tcp://127.0.0.1:")
        assert main(["correct", str(src), "-o", str(tmp_path / "cluster.zarr"),
                     "--scheduler", cluster.scheduler_address, "--no-progress"]) == 0
    a = zarr.open_group(tmp_path / "local.zarr", mode="r")
    b = zarr.open_group(tmp_path / "cluster.zarr", mode="r")
    for name in ("world", "status"):
        assert np.array_equal(a[name][...], b[name][...], equal_nan=True)
    assert a["world"].dtype == np.float32


def test_keep_says_what_the_output_carries_of_its_input(tmp_path: Path, capsys) -> None:
    acc, ang = _data(n=200, k=1)
    p = _files(tmp_path, acc, np.degrees(ang))
    base = ["correct", str(p["csv"]), "--angle-units", "deg", "--no-progress"]
    assert main([*base, "-o", str(tmp_path / "d.zarr")]) == 0
    assert set(xr.open_zarr(tmp_path / "d.zarr").data_vars) == {"world", "status", "t"}
    assert main([*base, "-o", str(tmp_path / "a.zarr"), "--keep", "all"]) == 0
    assert {"accel", "angles", "t"} <= set(xr.open_zarr(tmp_path / "a.zarr").data_vars)
    assert main([*base, "-o", str(tmp_path / "b.zarr"), "--keep", "accel,bogus"]) == 2
    assert "--keep: no variable 'bogus'" in capsys.readouterr().err
