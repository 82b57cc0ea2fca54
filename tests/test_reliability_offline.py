"""Issue 31, findings 5, 7 and 10 (offline files, the rigid-body geometry, the residual
limit, CAN logs): each through the command the user runs (``quatd correct``, ``replay``,
``doctor``, ``check-config`` or a real ``quatd run``), each failing on the code before the
fix.  Commands on a hostile file run in a subprocess with a timeout and an address-space
limit, so a regression fails fast instead of eating the machine."""

from __future__ import annotations

import json
import resource
import shutil
import subprocess
import sys
import time
from pathlib import Path

import h5py  # at collection: its import runs `uname -p` once (a process, not the test's)
import numpy as np
import pytest
import scipy.io
import xarray as xr

from tests.helpers import run_config

ROOT = Path(__file__).resolve().parent.parent
#: the address space a command on a hostile file may take (the unfixed reader of a store
#: whose metadata said 10^12 rows grew past 5.9 GB; a sound run takes well under 1.5 GB)
MEMORY = 3 << 30
RATE = 1024.0


def quatd(*args: str, timeout: float = 120.0, memory: int = MEMORY
          ) -> tuple[subprocess.CompletedProcess, float]:
    """``quatd ARGS`` in a subprocess limited to ``memory`` bytes of address space and
    ``timeout`` seconds (killed then, which fails the test); the result and its seconds."""
    def limit() -> None:
        resource.setrlimit(resource.RLIMIT_AS, (memory, memory))

    t0 = time.monotonic()
    r = subprocess.run([sys.executable, "-m", "quatd.cli", *args], cwd=ROOT,
                       capture_output=True, text=True, timeout=timeout, preexec_fn=limit)
    return r, time.monotonic() - t0


# -- finding 7: lying Zarr metadata --------------------------------------------------------


@pytest.fixture(scope="module")
def recording(tmp_path_factory) -> dict:
    """8 s of a 2-sensor table at 1024 Hz recorded by the record sink (chunks of 2048
    rows: 4 chunks), its configuration, and what ``quatd correct`` makes of it."""
    tmp = tmp_path_factory.mktemp("rec")
    rec = tmp / "rec.zarr"
    table = {"sensors": 2, "block_size": 64, "sample_rate_hz": RATE, "gravity": 1.0}
    data = {"table": table,
            "source": [{"driver": "sim", "realtime": False, "duration_s": 8.0,
                        "gravity": 1.0, "profile": "random", "rotation_f_high_hz": 2.0}],
            "sink": [{"driver": "memory"},
                     {"driver": "record", "path": str(rec), "chunk": 2048, "queue_s": 60.0}]}
    _, live = run_config(data)
    assert len(live["seq"]) == 8192
    config = tmp / "q.toml"
    config.write_text(
        f"[table]\nsensors = 2\nblock_size = 64\nsample_rate_hz = {RATE}\ngravity = 1.0\n"
        f"[daemon]\ncontrol_socket = \"{tmp / 'q.ctl'}\"\n"
        "[[source]]\ndriver = \"sim\"\n[[sink]]\ndriver = \"memory\"\n")
    r, _ = quatd("correct", str(rec), "-o", str(tmp / "ref"), "--no-progress")
    assert r.returncode == 0, r.stderr
    return {"rec": rec, "config": config, "ref": xr.open_zarr(tmp / "ref" / "rec.zarr"),
            "rows": 8192}


def _lie(src: Path, dst: Path, rows: int | None = None, committed: int | None = None,
         drop: str | None = None, version: int | None = None) -> Path:
    """A copy of recording ``src``: every time array's metadata saying ``rows``, the
    ``rows`` attribute saying ``committed``, chunk file ``drop`` (``seq/c/1``) gone,
    ``format_version`` set; the consolidated copy of the metadata left out (a reader
    would otherwise be told the truth by it)."""
    shutil.copytree(src, dst)
    root = json.loads((dst / "zarr.json").read_text())
    root.pop("consolidated_metadata", None)
    if committed is not None:
        root["attributes"]["rows"] = committed
    if version is not None:
        root["attributes"]["format_version"] = version
    (dst / "zarr.json").write_text(json.dumps(root))
    if rows is not None:
        for meta in dst.glob("*/zarr.json"):
            m = json.loads(meta.read_text())
            if (m.get("dimension_names") or [None])[0] == "time":
                m["shape"][0] = rows
                meta.write_text(json.dumps(m))
    if drop is not None:
        (dst / drop).unlink()
    return dst


@pytest.mark.process
def test_metadata_saying_1e12_rows_reads_the_committed_rows_fast(recording, tmp_path):
    """Before: 40-60 s and RSS past 5.9 GB (here: out of address space, exit 2 "not a
    readable Zarr store ()").  Now: the committed rows, said, in seconds, bit-equal."""
    huge = _lie(recording["rec"], tmp_path / "huge.zarr", rows=10**12)
    r, took = quatd("correct", str(huge), "-o", str(tmp_path / "out"), "--no-progress")
    assert r.returncode == 0, r.stderr
    assert "read the 8192 rows the recording committed" in r.stderr
    assert took < 60
    out, ref = xr.open_zarr(tmp_path / "out" / "huge.zarr"), recording["ref"]
    assert out.sizes["time"] == recording["rows"]
    for name in ("world", "status", "seq", "t"):
        assert np.array_equal(out[name].values, ref[name].values, equal_nan=True), name
    r, took = quatd("replay", str(huge), "--config", str(recording["config"]), "--speed",
                    "0", "--record", str(tmp_path / "again.zarr"))
    assert r.returncode == 0, r.stderr
    again = xr.open_zarr(tmp_path / "again.zarr")
    assert np.array_equal(again["seq"].values, ref["seq"].values)
    assert np.array_equal(again["world"].values, ref["world"].values, equal_nan=True)
    r, took = quatd("doctor", str(huge), "--config", str(recording["config"]))
    assert r.returncode == 0 and "verdict: consistent" in r.stdout, r.stdout + r.stderr
    assert took < 60


@pytest.mark.process
def test_metadata_saying_twice_the_rows_invents_none(recording, tmp_path):
    """Before: 8192 invented rows (NaN, flagged), exit 0.  Now: the committed 8192."""
    twice = _lie(recording["rec"], tmp_path / "twice.zarr", rows=2 * recording["rows"])
    r, _ = quatd("correct", str(twice), "-o", str(tmp_path / "out"), "--no-progress")
    assert r.returncode == 0, r.stderr
    out = xr.open_zarr(tmp_path / "out" / "twice.zarr")
    assert out.sizes["time"] == recording["rows"]
    assert np.array_equal(out["world"].values, recording["ref"]["world"].values)


@pytest.mark.process
@pytest.mark.parametrize("command", ["correct", "replay", "doctor"])
def test_a_missing_seq_chunk_exits_2_naming_it(recording, tmp_path, command):
    """Before: 2048 rows of seq 0 with status 0, exit 0."""
    miss = _lie(recording["rec"], tmp_path / "miss.zarr", drop="seq/c/1")
    args = {"correct": ["-o", str(tmp_path / "out"), "--no-progress"],
            "replay": ["--config", str(recording["config"]), "--speed", "0", "--record",
                       str(tmp_path / "again.zarr")],
            "doctor": ["--config", str(recording["config"])]}[command]
    r, _ = quatd(command, str(miss), *args)
    assert r.returncode == 2, r.stdout + r.stderr
    assert "miss.zarr: array 'seq' chunk 1 (rows 2048..4095) is missing: no file seq/c/1" \
        in r.stderr, r.stderr
    assert not (tmp_path / "again.zarr").exists()
    assert not (tmp_path / "out" / "miss.zarr.done").exists()


@pytest.mark.process
def test_rows_attribute_saying_more_than_the_chunks_hold_is_refused(recording, tmp_path):
    """The commit cannot vouch for rows whose chunks are not there (every array's shape
    and the rows attribute saying 10^12): exit 2 naming the first chunk missing."""
    lie = _lie(recording["rec"], tmp_path / "rows.zarr", rows=10**12, committed=10**12)
    r, took = quatd("correct", str(lie), "-o", str(tmp_path / "out"), "--no-progress")
    assert r.returncode == 2 and "chunk 4 (rows 8192..10239) is missing" in r.stderr, \
        r.stderr
    assert took < 60


@pytest.mark.process
def test_a_missing_status_chunk_is_a_loss_in_a_recording_that_stores_every_chunk(
        recording, tmp_path):
    """A status chunk read as 0 would publish its rows as clean.  A recording of format
    version 2 stores every chunk (also all-zero status), so an absent one is refused; one
    of version 1 (whose writer left all-zero chunks out) is read as 0, and said."""
    r, _ = quatd("correct", str(_lie(recording["rec"], tmp_path / "v2.zarr",
                                     drop="status/c/2")), "-o", str(tmp_path / "o2"),
                 "--no-progress")
    assert r.returncode == 2 and "array 'status' chunk 2 (rows 4096..6143) is missing" \
        in r.stderr, r.stderr
    old = _lie(recording["rec"], tmp_path / "v1.zarr", drop="status/c/2", version=1)
    r, _ = quatd("correct", str(old), "-o", str(tmp_path / "o1"), "--no-progress")
    assert r.returncode == 0, r.stderr
    assert "array 'status': chunk(s) 2 not stored, read as 0" in r.stderr


@pytest.mark.process
def test_recording_onto_a_store_whose_metadata_lies_appends_after_the_commit(recording,
                                                                            tmp_path):
    """``quatd record`` appending to the store whose shapes say 10^12 rows: before, the
    writer's resize walked every chunk the shape names (out of memory, nothing recorded).
    Now the append starts at the commit, the recorded rows kept."""
    huge = _lie(recording["rec"], tmp_path / "huge.zarr", rows=10**12)
    r, took = quatd("record", "--config", str(recording["config"]), "--out", str(huge),
                    "--seconds", "1")
    assert r.returncode == 0, r.stderr
    ds = xr.open_zarr(huge, consolidated=False)
    rows = json.loads((huge / "zarr.json").read_text())["attributes"]["rows"]
    assert recording["rows"] < rows == ds.sizes["time"] < recording["rows"] + 4 * RATE
    assert np.array_equal(ds["seq"].values[:recording["rows"]],
                          recording["ref"]["seq"].values)
    assert took < 60


# -- finding 10: unclear errors (offline files, -o) -------------------------------------------

N = 40
_COLS = ["accel.0.x", "accel.0.y", "accel.0.z", "attitude.roll", "attitude.pitch",
         "attitude.yaw"]


def _rows(seed: int = 5) -> tuple[np.ndarray, np.ndarray]:
    rng = np.random.default_rng(seed)
    return rng.normal(size=(N, 1, 3)), rng.uniform(-0.5, 0.5, size=(N, 3))


def _csv(path: Path, header: list[str], table: np.ndarray, extra: list[str] | None = None,
         bom: bool = False) -> Path:
    lines = [",".join(header + (["status"] if extra else []))]
    for i, row in enumerate(table):
        lines.append(",".join([*(f"{v:.17g}" for v in row), *([extra[i]] if extra else [])]))
    path.write_text(("\ufeff" if bom else "") + "\n".join(lines) + "\n", encoding="utf-8")
    return path


def _correct(path: Path, out: Path, capsys) -> tuple[int, str]:
    from quatd.cli import main

    rc = main(["correct", str(path), "-o", str(out), "--no-progress"])
    return rc, capsys.readouterr().err


def test_a_csv_with_a_byte_order_mark_reads_as_without(tmp_path, capsys):
    """Before: "missing accel.0.x" (the mark was part of the first column's name)."""
    acc, ang = _rows()
    table = np.column_stack([acc.reshape(N, -1), ang])
    rc, err = _correct(_csv(tmp_path / "bom.csv", _COLS, table, bom=True),
                       tmp_path / "bom.zarr", capsys)
    assert rc == 0, err
    rc, err = _correct(_csv(tmp_path / "plain.csv", _COLS, table), tmp_path / "plain.zarr",
                       capsys)
    assert rc == 0, err
    assert np.array_equal(xr.open_zarr(tmp_path / "bom.zarr")["world"].values,
                          xr.open_zarr(tmp_path / "plain.zarr")["world"].values)


@pytest.mark.parametrize(("value", "said"), [("-1", "holds -1"), ("70000", "holds 70000"),
                                             ("nan", "holds nan"), ("1.5", "holds 1.5")])
def test_a_csv_status_that_is_no_16_bit_word_is_refused(tmp_path, capsys, value, said):
    """Before: -1, 70000 and NaN became 65535, 4464 and 0 (a clean sample), silently."""
    acc, ang = _rows()
    st = ["0"] * N
    st[7] = value
    rc, err = _correct(_csv(tmp_path / "st.csv", _COLS, np.column_stack(
        [acc.reshape(N, -1), ang]), st), tmp_path / "st.zarr", capsys)
    assert rc == 2
    assert f"st.csv: status: column 'status' line 9 {said}, expected an integer 0..65535" \
        in err, err
    st[7] = "16"  # a word that is one: kept
    rc, err = _correct(_csv(tmp_path / "ok.csv", _COLS, np.column_stack(
        [acc.reshape(N, -1), ang]), st), tmp_path / "ok.zarr", capsys)
    assert rc == 0, err
    assert xr.open_zarr(tmp_path / "ok.zarr")["status"].values[7] == 16


def _h5(path: Path, accel: np.ndarray, units: object = None) -> Path:
    with h5py.File(path, "w") as f:
        f["accel"] = accel
        f["angles"] = _rows()[1]
        if units is not None:
            f["angles"].attrs["units"] = units
    return path


def _mat73(path: Path, build) -> Path:
    """A MATLAB v7.3 file (HDF5 behind a 512-byte MATLAB header) made by ``build(f)``."""
    with h5py.File(path, "w", userblock_size=512) as f:
        f["angles"] = _rows()[1].T
        build(f)
    with path.open("r+b") as fh:
        fh.write(b"MATLAB 7.3 MAT-file, HDF5 schema 1.00 .".ljust(116, b" ") + b"\x00" * 8
                 + b"\x00\x02IM")
    return path


def _struct73(f) -> None:
    g = f.create_group("accel")
    g.attrs["MATLAB_class"] = np.bytes_("struct")
    g["x"] = np.zeros((1, N))


def _complex73(f) -> None:
    f["accel"] = np.zeros((3, 1, N), dtype=[("real", "<f8"), ("imag", "<f8")])


def _mat(path: Path, accel: object) -> Path:
    scipy.io.savemat(path, {"accel": accel, "angles": _rows()[1]})
    return path


def _cell() -> np.ndarray:
    c = np.empty((1, 2), dtype=object)
    c[0, 0] = c[0, 1] = _rows()[0]
    return c


HOSTILE = {
    "zero sensors (HDF5)": (lambda p: _h5(p / "z.h5", np.zeros((N, 0, 3))),
                            "z.h5: accel: shape (40, 0, 3): no sensors"),
    "units a list of text (HDF5)": (
        lambda p: _h5(p / "u.h5", _rows()[0], np.array([b"rad", b"deg"])),
        "u.h5: attitude: dataset 'angles' has a units attribute ['rad', 'deg'], expected "
        "'rad' or 'deg'"),
    "units a list of numbers (HDF5)": (
        lambda p: _h5(p / "v.h5", _rows()[0], np.array([1.0, 2.0])),
        "v.h5: attitude: dataset 'angles' has a units attribute [1.0, 2.0]"),
    "complex accel (.mat v5)": (lambda p: _mat(p / "c.mat", _rows()[0].astype(complex)),
                                "c.mat: accel: variable 'accel' is complex (complex128), "
                                "expected an array of real numbers"),
    "cell accel (.mat v5)": (lambda p: _mat(p / "cell.mat", _cell()),
                             "cell.mat: accel: variable 'accel' is a cell array, expected "
                             "an array of real numbers"),
    "struct accel (.mat v5)": (lambda p: _mat(p / "s.mat", {"x": np.zeros(N)}),
                               "s.mat: accel: variable 'accel' is a struct (fields x)"),
    "struct accel (.mat v7.3)": (lambda p: _mat73(p / "s73.mat", _struct73),
                                 "s73.mat: accel: dataset 'accel' is a struct"),
    "complex accel (.mat v7.3)": (lambda p: _mat73(p / "c73.mat", _complex73),
                                  "c73.mat: accel: dataset 'accel' is complex"),
}


@pytest.mark.parametrize("case", list(HOSTILE))
def test_hostile_files_say_what_is_wrong_in_one_line(tmp_path, capsys, case):
    """Before: tracebacks (0 sensors, a non-scalar units attribute) or "no variable
    'accel'" for an accel that is there (complex, cell, struct)."""
    build, said = HOSTILE[case]
    rc, err = _correct(build(tmp_path), tmp_path / "out", capsys)
    assert rc == 2 and said in err, err
    assert len(err.strip().splitlines()) == 1, err


def _without_dac_override() -> None:
    """In the child: no CAP_DAC_OVERRIDE / CAP_DAC_READ_SEARCH across its exec, so a root
    test run meets a read-only folder as any user does (a no-op for other users)."""
    import ctypes

    libc = ctypes.CDLL(None, use_errno=True)
    for cap in (1, 2):
        libc.prctl(24, cap, 0, 0, 0)  # PR_CAPBSET_DROP


@pytest.mark.process
def test_correct_o_at_a_file_or_a_read_only_folder_is_one_line_exit_2(tmp_path):
    """Before: tracebacks (NotADirectoryError, PermissionError)."""
    acc, ang = _rows()
    src = _csv(tmp_path / "in.csv", _COLS, np.column_stack([acc.reshape(N, -1), ang]))
    (tmp_path / "afile").write_text("x")
    ro = tmp_path / "ro"
    ro.mkdir()
    ro.chmod(0o555)
    cases = {str(tmp_path / "afile"): "-o: " + str(tmp_path / "afile") + " is a file, not a "
             "folder",
             str(tmp_path / "afile" / "x.zarr"): "is a file, not a folder",
             str(ro): f"-o: cannot write {ro / 'in.zarr'}: Permission denied",
             str(ro / "sub"): f"-o: cannot write {ro / 'sub' / 'in.zarr'}: Permission denied",
             str(ro / "x.h5"): f"-o: cannot write {ro / 'x.h5'}: Permission denied"}
    for out, said in cases.items():
        r = subprocess.run([sys.executable, "-m", "quatd.cli", "correct", str(src), "-o", out,
                            "--no-progress"], cwd=ROOT, capture_output=True, text=True,
                           timeout=120, preexec_fn=_without_dac_override)
        assert r.returncode == 2, (out, r.stderr)
        assert said in r.stderr and "Traceback" not in r.stderr, (out, r.stderr)
    assert not list(ro.iterdir())


@pytest.mark.process
def test_a_can_log_with_remote_frames_of_an_input_id_says_what_they_were(
        tmp_path, multicast_on_loopback, capfd):
    """Before: "skipped N frames of ids no input layout has: 0x110 (N)" for remote frames
    of the input id 0x110.  Now the remote frames are said as such, the warning about
    foreign ids names only foreign ids, and every data frame is replayed."""
    import can

    from quatd.cli import main
    from tests.test_replay import _classic, _write_log

    _, config = _classic(tmp_path)
    plain = tmp_path / "plain.blf"
    truth = _write_log(plain, _classic(tmp_path)[0], 1.0, foreign=False)
    log = tmp_path / "remote.blf"
    with can.Logger(str(log)) as logger:
        for i, msg in enumerate(can.LogReader(str(plain))):
            logger(msg)
            if i % 40 == 0:  # the controller asked for sensor 0's frame, and a foreign id
                logger(can.Message(timestamp=msg.timestamp, arbitration_id=0x110,
                                   is_remote_frame=True, dlc=8, is_extended_id=False))
                logger(can.Message(timestamp=msg.timestamp, arbitration_id=0x7A0,
                                   data=b"\x01"))
    capfd.readouterr()
    out = tmp_path / "out.zarr"
    assert main(["replay", str(log), "--config", str(config), "--record", str(out),
                 "--speed", "2"]) == 0
    err = capfd.readouterr().err
    assert np.array_equal(xr.open_zarr(out)["seq"].values, np.arange(len(truth["angles"])))
    assert "remote frames (requests for data, carrying none) of an input layout's id: " \
        "0x110" in err, err
    said = [line for line in err.splitlines() if "no input layout has" in line]
    assert said and all("0x110" not in line and "0x7A0" in line for line in said), said


# -- finding 5: a geometry whose angular outputs are noise; finding 10: the residual limit ----

#: the issue's geometry: 1 mm off one line over 2 m
NEARLY_ON_A_LINE = [[0.0, 0.0, 0.0], [1.0, 0.0, 0.0], [2.0, 0.001, 0.0]]
#: 15 cm off it: accepted, its rx noise 80 % of the limit at 1 mg
NEAR_THE_LIMIT = [[0.0, 0.0, 0.0], [1.0, 0.0, 0.0], [2.0, 0.15, 0.0]]
#: config/rigid.toml's: four triaxials at the corners of a 1.5 m square, 0.5 m below
SQUARE = [[0.75, 0.75, -0.5], [-0.75, 0.75, -0.5], [-0.75, -0.75, -0.5], [0.75, -0.75, -0.5]]


def _toml(v: object) -> str:
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, str):
        return f'"{v}"'
    if isinstance(v, list):
        return "[" + ", ".join(_toml(x) for x in v) + "]"
    if isinstance(v, dict):
        return "{ " + ", ".join(f"{k} = {_toml(x)}" for k, x in v.items()) + " }"
    return repr(v)


def _rigid_config(tmp: Path, positions: list, rigid: dict, sim: dict, rate: float = RATE,
                  seconds: float = 20.0) -> tuple[Path, dict, dict]:
    """A table of sensors at ``positions`` fed by the simulator's rigid table (as fast as
    the daemon takes it, ``seconds`` of it), recorded whole (a record sink whose queue
    holds the run): the file, its [table] and its [[source]] as dicts."""
    table = {"sensors": len(positions), "sample_rate_hz": rate, "block_size": 64,
             "units": "g", "gravity": 1.0, "position": positions}
    # the table turns 8° at 0.5-1 Hz under the seismic envelope: rx-rz peak at 9.9 rad/s²,
    # within the default max_angular_accel (10 rad/s²)
    source = {"profile": "seismic", "rotation_deg": 8.0, "rotation_f_high_hz": 1.0,
              "accel_amplitude": 0.5, "gravity": 1.0, "rigid": True, "realtime": False,
              "duration_s": seconds, "period_s": seconds, **sim}
    body = "\n".join(f"{k} = {_toml(v)}" for k, v in table.items())
    rb = "\n".join(f"{k} = {_toml(v)}" for k, v in {"enabled": True, **rigid}.items())
    src = "\n".join(f"{k} = {_toml(v)}" for k, v in source.items())
    path = tmp / "rigid.toml"
    path.write_text(f"[table]\n{body}\n\n[rigid_body]\n{rb}\n\n[daemon]\ncontrol_socket = "
                    f"\"{tmp / 'q.ctl'}\"\n\n[[source]]\ndriver = \"sim\"\n{src}\n\n[[sink]]\n"
                    f"driver = \"record\"\npath = \"{tmp / 'run.zarr'}\"\nqueue_s = 60.0\n")
    return path, table, source


def _run_and_truth(path: Path, table: dict, source: dict) -> tuple[xr.Dataset, dict]:
    """``quatd run`` of ``path`` to its end; what it published (its recording) and the
    simulator's truth for those samples."""
    from quatd.drivers.sim.source import SimSource

    from quatd.stream.config import TableConfig

    r = subprocess.run([sys.executable, "-m", "quatd.cli", "run", "--config", str(path)],
                       cwd=ROOT, capture_output=True, text=True, timeout=300)
    assert r.returncode == 0, r.stderr
    ds = xr.open_zarr(path.parent / "run.zarr").load()
    assert ds.sizes["time"] == round(source["duration_s"] * table["sample_rate_hz"])
    t = TableConfig.model_validate(table)
    sim = SimSource(SimSource.Config.model_validate(source), t)
    return ds, sim.truth(ds["seq"].values)


def _angular_error(ds: xr.Dataset, truth: dict) -> tuple[float, float, float]:
    """The published rx, ry, rz against the truth (world frame, rad/s²): rms and largest
    length of the error vector (from the fourth sample: ω needs history), the truth's peak."""
    err = ds["dof"].values[3:, 3:] - truth["dof"][3:, 3:]
    size = np.linalg.norm(err, axis=1)
    return (float(np.sqrt(np.mean(size ** 2))), float(size.max()),
            float(np.linalg.norm(truth["dof"][:, 3:], axis=1).max()))


@pytest.mark.process
def test_a_geometry_whose_angular_outputs_are_noise_is_refused(tmp_path):
    """Before: check-config OK (condition number 4.18e4) and the daemon published rx-rz off
    by tens of rad/s² against a 12 rad/s² peak with status 0.  Now check-config and run
    refuse it, saying the limit and why; the daemon's dof against the simulator's truth
    shows the refusal is right (the noise gain predicts the error), and that a geometry
    near the limit, accepted, publishes angular outputs within it."""
    from quatd.rotation import rigid

    sim = {"noise": 0.001}
    # as the issue's file: no noise said (1 mg assumed), and with the sensors' 1 mg stated
    for rb, assumed in (({}, " (assumed: noise not given)"), ({"noise": 0.001}, "")):
        path, table, source = _rigid_config(tmp_path, NEARLY_ON_A_LINE, rb, sim)
        for cmd in (["check-config", str(path)], ["run", "--config", str(path)]):
            r = subprocess.run([sys.executable, "-m", "quatd.cli", *cmd], cwd=ROOT,
                               capture_output=True, text=True, timeout=120)
            assert r.returncode == 2, r.stdout + r.stderr
            said = r.stdout + r.stderr
            assert ("rigid_body: the sensors' geometry makes the angular outputs noise: at "
                    f"noise = 0.001 g rms per axis{assumed}, rx carries 24 rad/s² rms"
                    ) in said, said
            assert "above 2% of max_angular_accel = 10 rad/s² (0.2 rad/s²)" in said, said
    assert not (tmp_path / "run.zarr").exists()
    # the refused geometry run all the same, by stating a noise 1000x below the real one:
    # the published rx-rz are the pseudo-inverse's gain times the sensors' noise, larger
    # than the motion itself
    geo = rigid.make_geometry(np.asarray(NEARLY_ON_A_LINE), "g")
    predicted = float(np.linalg.norm(geo.gain[3:])) * sim["noise"]
    path, table, source = _rigid_config(tmp_path, NEARLY_ON_A_LINE, {"noise": 1e-6}, sim)
    ds, truth = _run_and_truth(path, table, source)
    rms, worst, peak = _angular_error(ds, truth)
    print(f"refused geometry: rx-rz error rms {rms:.3g} (predicted {predicted:.3g}), max "
          f"{worst:.3g} rad/s², against a peak of {peak:.3g} rad/s²")
    assert 0.8 * predicted < rms < 1.25 * predicted
    assert rms > peak and 5 < peak <= 10.0
    # near the limit: accepted, and what it publishes is within what the limit promises
    shutil.rmtree(tmp_path / "run.zarr")
    path, table, source = _rigid_config(tmp_path, NEAR_THE_LIMIT, {"noise": 0.001}, sim)
    r = subprocess.run([sys.executable, "-m", "quatd.cli", "check-config", str(path)],
                       cwd=ROOT, capture_output=True, text=True, timeout=120)
    assert r.returncode == 0, r.stdout
    geo = rigid.make_geometry(np.asarray(NEAR_THE_LIMIT), "g")
    sigma = geo.gain[3:] * sim["noise"]
    assert 0.6 * 0.2 < sigma.max() <= 0.2  # near the limit (2 % of 10 rad/s²), inside it
    ds, truth = _run_and_truth(path, table, source)
    rms, worst, peak = _angular_error(ds, truth)
    predicted = float(np.linalg.norm(sigma))
    print(f"near the limit: rx-rz error rms {rms:.3g} (predicted {predicted:.3g}), max "
          f"{worst:.3g} rad/s², against a peak of {peak:.3g} rad/s²")
    assert 0.8 * predicted < rms < 1.25 * predicted
    assert worst < rigid.PEAK_RMS * 1.3 * predicted < 0.15 * peak
    assert not (ds["status"].values & (1 << 8)).any()  # no sensor flagged at 1 mg


def _check(path: Path) -> str:
    r = subprocess.run([sys.executable, "-m", "quatd.cli", "check-config", str(path)],
                       cwd=ROOT, capture_output=True, text=True, timeout=120)
    assert r.returncode == 0, r.stdout + r.stderr
    return r.stdout


@pytest.mark.process
def test_the_residual_limit_follows_the_stated_noise_and_still_flags_a_bad_sensor(tmp_path):
    """Before: at 5 mg rms of noise the default 0.02 g flagged a healthy sensor on 4 097 of
    61 440 samples (30 s at 2048 Hz), and nothing said what noise the limit assumes.  Now
    the limit follows ``[rigid_body] noise`` (0.033 g at 5 mg: a healthy sensor passes it
    once in 10^12 samples), check-config warns of the noise it assumes when none is given
    and of a limit the stated noise passes; a sensor mounted wrong is still flagged, alone."""
    sim = {"noise": 0.005, "rotation_deg": 12.0, "rotation_f_high_hz": 2.0}
    run = dict(rate=2048.0, seconds=30.0)
    path, *_ = _rigid_config(tmp_path, SQUARE, {}, sim, **run)
    said = _check(path)
    assert ("warning: rigid_body.noise: not given: the sensors' noise is assumed 0.001 g rms "
            "per axis; residual_limit 0.02 g flags a healthy sensor (SENSOR_INCONSISTENT) "
            "once in 10^12 samples only while its noise is at most 0.00301 g") in said, said
    path, *_ = _rigid_config(tmp_path, SQUARE, {"noise": 0.005, "residual_limit": 0.02},
                             sim, **run)
    assert ("warning: rigid_body.residual_limit: 0.02 g holds noise up to 0.00301 g, not the "
            "sensors' 0.005 g: healthy sensors will be flagged") in _check(path)
    path, table, source = _rigid_config(tmp_path, SQUARE, {"noise": 0.005}, sim, **run)
    said = _check(path)
    assert not [line for line in said.splitlines() if line.startswith("warning:")], said
    assert "residual_limit 0.0332 g holds noise up to 0.005 g" in said, said
    ds, _ = _run_and_truth(path, table, source)
    assert ds.sizes["time"] == 61440
    assert not ds["inconsistent"].values.any()
    assert not (ds["status"].values & (1 << 8)).any()
    assert float(np.nanmax(ds["residual"].values)) > 0.02  # the old limit would have flagged
    # sensor 2 bolted 180° about z (its x and y inverted), the configuration saying it is
    # not: its error is twice its x-y reading (tilt and translation), so it is flagged,
    # alone, on every sample where that error is well beyond the limit (and held a second
    # after); as the event dies out at the end, there is nothing left to see
    shutil.rmtree(tmp_path / "run.zarr")
    bad = {**sim, "sensor_mount": [{"euler_deg": [0.0, 0.0, 180.0 if m == 2 else 0.0]}
                                   for m in range(4)]}
    path, table, source = _rigid_config(tmp_path, SQUARE, {"noise": 0.005}, bad, **run)
    ds, truth = _run_and_truth(path, table, source)
    inc = ds["inconsistent"].values
    assert set(np.unique(inc).tolist()) == {0, 1 << 2}  # never another sensor
    wrong_by = 2 * np.linalg.norm(truth["body"][:, 2, :2], axis=1)  # g
    seen = wrong_by > 3 * 0.0332
    assert seen.mean() > 0.8
    assert (inc[seen] == 1 << 2).all()
    assert ((ds["status"].values[seen] & (1 << 8)) != 0).all()


@pytest.mark.process
def test_what_correct_writes_of_a_recording_reads_back(recording, tmp_path):
    """``correct``'s output keeps the recording's attributes (format version 2: every chunk
    stored), so it stores every chunk too: read back (replayed) it equals the recording's
    correction, its all-zero status chunks there and not taken for lost ones."""
    out = tmp_path / "all.zarr"
    r, _ = quatd("correct", str(recording["rec"]), "-o", str(out), "--keep", "all",
                 "--no-progress")
    assert r.returncode == 0, r.stderr
    assert not xr.open_zarr(out)["status"].values.any()  # every status chunk all zero
    r, _ = quatd("replay", str(out), "--config", str(recording["config"]), "--speed", "0",
                 "--record", str(tmp_path / "again.zarr"))
    assert r.returncode == 0, r.stderr
    again = xr.open_zarr(tmp_path / "again.zarr")
    assert np.array_equal(again["world"].values, recording["ref"]["world"].values)
