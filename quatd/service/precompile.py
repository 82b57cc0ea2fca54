"""``quatd compile --config FILE``: fill Numba's on-disk cache for a configuration ahead of
its first start (an install or update step), so the service starts warm.

It builds the pipeline as ``quatd run`` does and loads every compiled call the run makes
(``Pipeline.warm``), without opening a transport, a control socket or a helper process, so
it is safe beside a running daemon of the same table.  With ``[convention_check]`` on, the
worker's scoring kernels are compiled too (the worker is a process of its own: it would
otherwise compile on its first check).  The cache is the one the service will read: run it
as the service's user with the service's ``NUMBA_CACHE_DIR`` (the units set
``/var/lib/quatd/numba``).

Exit 0 when every kernel is in the cache, 2 for a broken configuration (its problems, as
check-config prints them), 1 if building the pipeline failed.
"""

from __future__ import annotations

import contextlib
import logging
from pathlib import Path

import numpy as np

from quatd.service.compiling import CompileWatch
from quatd.stream.config import ConfigError, TableConfig, load_config
from quatd.stream.pipeline import Pipeline

log = logging.getLogger("quatd.service.precompile")


def precompile(config: str | Path, watch: CompileWatch) -> int:
    """Compile what ``quatd run --config config`` loads; ``watch`` was started before the
    imports (some kernels compile as their module is imported)."""
    try:
        cfg, options = load_config(Path(config))
    except ConfigError as exc:
        for p in exc.problems:
            log.error("%s: %s", config, p)
        return 2
    except OSError as exc:
        log.error("%s: cannot read file: %s", config, exc)
        return 2
    try:
        pipeline = Pipeline.from_config(cfg, options)
        pipeline.warm()
        if cfg.convention_check.enabled:
            _convention_worker(cfg.table)
    except Exception as exc:
        log.error("compile failed: %s", exc)
        return 1
    finally:
        watch.stop()
    print(watch.summary())
    return 0


def _convention_worker(table: TableConfig) -> None:
    """The live check's scoring and mountings, once on a small record, with the table's
    positions, units and mountings (what its worker runs)."""
    from quatd.rotation.identify import identify_convention
    from quatd.rotation.mounting import find_mountings

    rng = np.random.default_rng(0)
    n, rate = 2048, 256.0
    t = np.arange(n) / rate
    angles = np.stack([0.1 * np.sin(2.1 * t), 0.08 * np.sin(1.3 * t), 0.05 * np.sin(0.7 * t)],
                      axis=1)
    vectors = rng.normal(0.0, 0.01, (n, table.sensors, 3))
    vectors[..., 2] += 1.0
    positions = np.asarray(table.position, dtype=np.float64) if table.position else None
    mount = table.mount_quaternions()
    for call in (lambda: identify_convention(vectors, angles, rate, positions,
                                             units=table.units, mount=mount),
                 lambda: find_mountings(vectors, angles, rate, positions)):
        with contextlib.suppress(ValueError):  # a verdict is not the point: the kernels
            call()
