"""Offline work on recorded tests: recordings, file formats and correction with Dask.

``correct_dataset`` (the library form of ``quatd correct``) needs the ``offline`` extra
(``pip install 'quatd[offline]'``: dask, distributed, zarr, xarray, h5py); importing this
package does not.
"""

from __future__ import annotations

from typing import Any

__all__ = ["correct_dataset"]


def correct_dataset(ds: Any, order: str = "body", mount: object | None = None,
                    gravity: float = 0.0, **limits: float) -> Any:
    """``quatd.offline.correct.correct_dataset``: ``ds`` with ``world`` and ``status``
    added, lazily (see there)."""
    from quatd.offline.correct import correct_dataset as impl

    return impl(ds, order=order, mount=mount, gravity=gravity, **limits)
