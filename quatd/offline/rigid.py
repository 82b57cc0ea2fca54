"""The rigid-body channels offline: the daemon's rigid-body stage over time chunks, in order.

``rigid_channels`` adds what ``[rigid_body]`` adds live (``dof``, ``omega``, ``lever``,
``residual`` as configured, and ``inconsistent``) to a dataset ``correct_dataset`` made,
and ORs ``SENSOR_INCONSISTENT`` into its ``status``.  It runs the very block kernel of
``quatd.stream.rigid`` (``rigid_kernel.rigid_block_packed``, its plan from a
``RigidBodyStage`` of the same table), one call per time chunk.  ω at a sample needs the
attitudes before it, and the stage holds a flagged sensor for ``hold_s``: that state passes
from each chunk to the next, so the chunks run one after the other (a chain of Dask tasks;
the correction before them runs in parallel).  Each chunk is cut into the daemon's blocks
(``[table] block_size``, counted from the first sample) and each block is one kernel call,
as live: the result equals the daemon's bit for bit when its blocks were whole (a block
published short mid-run, by an idle flush, moves the boundaries after it; the channels
then differ from the daemon's in their last digits, ~1e-13).
"""

from __future__ import annotations

from typing import TYPE_CHECKING, Any

import numpy as np

from quatd.offline.layout import dims_of
from quatd.rotation import rigid_kernel
from quatd.stream.status import STATUS_DTYPE

if TYPE_CHECKING:
    import xarray as xr

    from quatd.stream.config import RigidBodyConfig, TableConfig

#: the stage's outputs, in the kernel's argument order
_OUTPUTS = ("dof", "omega", "lever", "residual", "inconsistent")


def _chunk(att: np.ndarray, accel: np.ndarray, status: np.ndarray,
           state: tuple[np.ndarray, np.ndarray], plan: np.ndarray, k: int, block: int
           ) -> tuple[tuple[np.ndarray, ...], tuple[np.ndarray, np.ndarray]]:
    """One chunk through the kernel, ``block`` rows a call into arrays of ``block`` rows as
    the daemon's stage calls it (its last digits depend on where blocks begin): the
    chunk's outputs and the state the next chunk starts from."""
    n = accel.shape[0]
    work, iwork = rigid_kernel.make_work(k, block)
    work[:rigid_kernel.STATE_SIZE] = state[0]
    iwork[:2 * k] = state[1]
    st = np.array(status, dtype=STATUS_DTYPE, order="C", copy=True)
    out = (np.zeros((n, 6)), np.zeros((n, 3)), np.zeros((n, k, 3)), np.zeros((n, k)),
           np.zeros(n, dtype=np.uint64))
    b_att = np.zeros((block, att.shape[1]))
    b_acc = np.zeros((block, k, 3), dtype=accel.dtype)
    b_st = np.zeros(block, dtype=STATUS_DTYPE)
    b_out = tuple(np.zeros((block, *o.shape[1:]), dtype=o.dtype) for o in out)
    for s0 in range(0, n, block):
        m = min(block, n - s0)
        b_att[:m], b_acc[:m], b_st[:m] = att[s0:s0 + m], accel[s0:s0 + m], st[s0:s0 + m]
        rigid_kernel.rigid_block_packed(b_att, b_acc, b_st, m, plan, work, iwork, *b_out)
        st[s0:s0 + m] = b_st[:m]
        for o, b in zip(out, b_out, strict=True):
            o[s0:s0 + m] = b[:m]
    return (*out, st), (work[:rigid_kernel.STATE_SIZE].copy(), iwork[:2 * k].copy())


def rigid_channels(ds: xr.Dataset, table: TableConfig, options: RigidBodyConfig
                   ) -> xr.Dataset:
    """``ds`` (a ``correct_dataset`` result, with ``accel``, the attitude and ``status``)
    with the rigid-body channels added and ``status`` updated, lazily.  ``table`` gives
    the sensors' positions, mounting, order, units, gravity and rate, ``options`` the
    ``[rigid_body]`` section."""
    import dask
    import dask.array as da
    import xarray as xr

    from quatd.offline.correct import attitude_of, even_chunks
    from quatd.offline.formats import labels_coords
    from quatd.stream.rigid import RigidBodyStage

    stage = RigidBodyStage(options, table)
    att, quat = attitude_of(ds)
    k = table.sensors
    plan = stage.plans[quat]
    acc = ds["accel"].data
    acc = acc if hasattr(acc, "dask") else da.from_array(acc, chunks=(-1, -1, -1))
    # chunks of whole blocks of the daemon's size, from the first sample: its boundaries
    block = table.block_size
    chunks = even_chunks(acc.shape[0], max(block, acc.chunks[0][0] // block * block))
    att_d = da.asarray(att.data).rechunk({0: chunks, 1: -1})
    st_d = da.asarray(ds["status"].data).rechunk({0: chunks})
    acc_d = acc.rechunk({0: chunks, 1: -1, 2: -1})
    # the state of a stage that has seen nothing yet (``rigid_kernel.make_work``'s zeros)
    state: Any = (np.zeros(rigid_kernel.STATE_SIZE), np.zeros(2 * k, dtype=np.int64))
    parts: list[list[Any]] = [[] for _ in range(len(_OUTPUTS) + 1)]
    shapes = [(6,), (3,), (k, 3), (k,), ()]
    dtypes = [np.float64] * 4 + [np.uint64]
    for a, b, c, n in zip(att_d.to_delayed().ravel(), acc_d.to_delayed().ravel(),
                          st_d.to_delayed().ravel(), chunks, strict=True):
        res = dask.delayed(_chunk, nout=2)(a, b, c, state, plan, k, block)
        outs, state = res[0], res[1]
        for i, (shape, dtype) in enumerate(zip([*shapes, ()], [*dtypes, STATUS_DTYPE],
                                               strict=True)):
            parts[i].append(da.from_delayed(outs[i], shape=(n, *shape), dtype=dtype))
    specs = {s.name: s for s in RigidBodyStage.channels(options, table)}
    out = ds.copy()
    for name, pieces in zip(_OUTPUTS, parts, strict=False):
        if name in specs:
            spec = specs[name]
            dims = dims_of(spec, k)
            coords = labels_coords({d: lab for d, lab in zip(dims[1:], spec.labels,
                                                             strict=True)
                                    if d not in ds.coords})
            out[name] = xr.DataArray(da.concatenate(pieces), dims=dims, coords=coords,
                                     attrs={"doc": spec.doc})
    out["status"] = xr.DataArray(da.concatenate(parts[-1]), dims=("time",),
                                 attrs=ds["status"].attrs)
    return out
