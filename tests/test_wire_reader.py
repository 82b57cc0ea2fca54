"""The compiled body-block reader against msgpack: it may decline any datagram, but what it
accepts, ``wire.decode`` (msgpack) with the UDP source's checks accepts too, with the same
bytes in every array."""

from __future__ import annotations

import msgpack
import numpy as np
import pytest

from quatd.stream.block import Block
from quatd.wire import schema as wire
from quatd.wire.reader import BodyBlockReader

K = 4


def _block(n: int, k: int = K, dtype: str = "float64", seed: int = 0) -> Block:
    rng = np.random.default_rng(seed)
    b = Block(max(n, 1), k, dtype)
    b.n = n
    b.seq[:] = rng.integers(-5, 1 << 40, size=b.size)
    b.t[:] = rng.normal(size=b.size)
    b.accel[:] = rng.normal(size=b.accel.shape)
    b.angles[:] = rng.normal(size=b.angles.shape)
    if n > 2:
        b.accel[1, 0, 2] = np.nan
        b.angles[2, 1] = -np.inf
    b.status[:] = rng.integers(0, 1 << 16, size=b.size)
    return b


def _body(b: Block, **kw) -> bytes:
    return wire.encode(b, kw.pop("table", "t1"), 4096.0, "xyz", "g", frame="body",
                       with_angles=True)


def _fields(b: Block) -> dict:
    """The documented map of ``b`` as a dict, for msgpack.packb variants."""
    return msgpack.unpackb(_body(b), raw=False)


def oracle(datagram: bytes, sensors: int = K) -> tuple[np.ndarray, ...] | None:
    """What the UDP source's general path takes from ``datagram`` (None: refused), for a
    table of ``sensors`` in g at 4096 Hz taking the blocks of table "t1"."""
    try:
        msg = wire.decode(datagram)
    except wire.WireError:
        return None
    h = msg.header
    if h.get("frame") != "body" or msg.angles is None or msg.data.shape[1] != sensors or (
            h.get("table") != "t1" or h.get("units") != "g" or h.get("rate") != 4096.0):
        return None
    return msg.seq, msg.t, msg.data, msg.angles


def new_reader(capacity: int) -> BodyBlockReader:
    r = BodyBlockReader(K, capacity, "g", 4096.0)
    r.expect_table("t1")
    return r


def fast(reader: BodyBlockReader, datagram: bytes) -> tuple[np.ndarray, ...] | None:
    buf = np.zeros(len(datagram) + 8, dtype=np.uint8)  # room after it, as in a real buffer
    buf[:len(datagram)] = np.frombuffer(datagram, dtype=np.uint8)
    got = reader.read(buf, len(datagram))
    return None if got is None else tuple(a.copy() for a in got)


def same(a: tuple[np.ndarray, ...], b: tuple[np.ndarray, ...]) -> bool:
    """Equal dtype, shape and bytes (NaN payloads included)."""
    return all(x.dtype == y.dtype and x.shape == y.shape and x.tobytes() == y.tobytes()
               for x, y in zip(a, b, strict=True))


@pytest.fixture(scope="module")
def reader() -> BodyBlockReader:
    return new_reader(400)


@pytest.mark.parametrize("dtype", ["float32", "float64"])
@pytest.mark.parametrize("n", [0, 1, 8, 100])
def test_what_the_encoder_sends_is_read_as_msgpack_reads_it(reader, n, dtype):
    d = _body(_block(n, dtype=dtype, seed=n))
    want, got = oracle(d), fast(reader, d)
    assert want is not None and got is not None
    assert same(got, want)


def _variants() -> list[tuple[str, bytes, bool]]:
    """(what, datagram, the reader must take it) — msgpack packs every one."""
    b = _block(8)
    base = _fields(b)
    out: list[tuple[str, bytes, bool]] = []

    def pack(d: dict) -> bytes:
        return msgpack.packb(d, use_bin_type=True)

    data = base.pop("data")
    rng = np.random.default_rng(7)
    keys = list(base)
    for i in range(5):  # any key order, data last
        order = [keys[j] for j in rng.permutation(len(keys))]
        out.append((f"reordered {i}", pack({**{k: base[k] for k in order}, "data": data}),
                    True))
    extras = {"int": 5, "negative": -70000, "uint64": 2 ** 64 - 1, "float": 1.5,
              "none": None, "bool": True, "str": "x" * 40, "bin": b"\x00" * 300}
    for name, value in extras.items():
        out.append((f"extra {name}", pack({**base, "zz": value, "data": data}), True))
    out.append(("extra list", pack({**base, "zz": [1, 2], "data": data}), False))
    out.append(("extra map", pack({**base, "zz": {"a": 1}, "data": data}), False))
    out.append(("non-ASCII table", pack({**base, "table": "tä", "data": data}), False))
    out.append(("data not last", pack({"data": data, **base}), False))
    for key, value in (("v", 2), ("v", True), ("v", 1.0), ("n", 8.0), ("n", -1), ("n", -100),
                       ("n", -40000), ("n", 2**64 - 1), ("k", 3),
                       ("k", True), ("frame", "world"), ("dtype", "<f2"), ("dtype", ">f8"),
                       ("seq", b"\x00" * 8), ("status", "x"), ("t", None),
                       ("table", "t2"), ("table", "t"), ("units", "m/s^2"), ("rate", 1024.0),
                       ("rate", 4096)):
        out.append((f"{key}={value!r}", pack({**base, key: value, "data": data}), False))
    for key, width in (("seq", 8), ("t", 8), ("status", 2), ("angles", 24)):
        out.append((f"{key} one sample short", pack({**base, key: base[key][:-width],
                                                     "data": data}), False))
    for key in ("v", "n", "k", "dtype", "frame", "seq", "t", "status", "angles", "table",
                "units", "rate"):
        rest = {k: v for k, v in base.items() if k != key}
        out.append((f"no {key}", pack({**rest, "data": data}), False))
    out.append(("no data", pack(base), False))
    out.append(("another table's sensor count", _body(_block(8, k=2)), False))
    out.append(("short data", pack({**base, "data": data[:-1]}), False))
    out.append(("trailing byte", pack({**base, "data": data}) + b"\x00", False))
    out.append(("not a map", pack([1, 2, 3]), False))
    whole = pack({**base, "data": data})
    out.append(("bin key", whole.replace(b"\xa1v", b"\xc4\x01v", 1), False))
    out.append(("int key", whole.replace(b"\xa1v", b"\x07", 1), False))
    assert whole[0] == 0xDE  # 20 entries: a map16
    out.append(("map32", b"\xdf\x00\x00" + whole[1:], True))
    needed = {k: base[k] for k in ("v", "n", "k", "dtype", "frame", "seq", "t", "status",
                                   "angles", "table", "units", "rate")}
    out.append(("fixmap of the needed keys", pack({**needed, "data": data}), True))
    return out


@pytest.mark.parametrize(("what", "datagram", "taken"), _variants(),
                         ids=[v[0] for v in _variants()])
def test_variants_of_the_map_are_read_as_msgpack_reads_them_or_left_to_it(reader, what,
                                                                           datagram, taken):
    want, got = oracle(datagram), fast(reader, datagram)
    if got is not None:
        assert want is not None and same(got, want), what
    assert (got is not None) == taken, what
    if taken:
        assert want is not None


def test_corrupted_datagrams_are_never_read_differently(reader):
    """Every truncation and 3000 random byte changes of valid datagrams: whatever the
    reader takes, msgpack takes with the same values."""
    rng = np.random.default_rng(11)
    taken = differ = 0
    for dtype in ("float32", "float64"):
        d = _body(_block(5, dtype=dtype, seed=3))
        cases = [d[:cut] for cut in range(len(d))]
        for _ in range(1500):
            m = bytearray(d)
            for _ in range(int(rng.integers(1, 4))):
                m[int(rng.integers(len(m)))] = int(rng.integers(256))
            cases.append(bytes(m))
        for c in cases:
            got = fast(reader, c)
            if got is None:
                continue
            taken += 1
            want = oracle(c)
            differ += want is None or not same(got, want)
    assert differ == 0
    assert taken > 300  # changes inside the arrays' bytes are still valid blocks


def test_a_size_beyond_the_buffer_is_never_read(reader):
    d = _body(_block(8))
    buf = np.frombuffer(bytearray(d), dtype=np.uint8)
    assert reader.read(buf, len(d)) is not None
    assert reader.read(buf, len(d) + 1) is None and reader.read(buf, 10**9) is None


def test_a_block_larger_than_the_staging_arrays_is_left_to_msgpack():
    small = new_reader(4)
    d = _body(_block(5))
    assert fast(small, d) is None and oracle(d) is not None
    assert fast(small, _body(_block(4))) is not None


def test_until_the_table_is_known_nothing_is_read_here():
    """A source that has not yet seen its sender's table id leaves every datagram to
    ``wire.decode`` (which learns it); another id than the one expected is left too."""
    r = BodyBlockReader(K, 400, "g", 4096.0)
    d = _body(_block(8))
    assert fast(r, d) is None
    r.expect_table("t1")
    assert fast(r, d) is not None
    r.expect_table("t10")
    assert fast(r, d) is None
