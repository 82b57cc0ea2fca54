"""Real-time options: CPU affinity, SCHED_FIFO, mlockall.  Each says in the log whether the
OS granted it; none is fatal (a refused option leaves the service running, unprivileged).

SCHED_FIFO is safe here because the service loop always blocks (select / timed reads): a
FIFO loop that never sleeps would trip the kernel's RT throttling (50 ms stalls per second).
"""

from __future__ import annotations

import ctypes
import ctypes.util
import logging
import os

log = logging.getLogger("quatd.service.rt")

MCL_CURRENT, MCL_FUTURE = 1, 2


def set_affinity(cpus: list[int]) -> bool:
    if not cpus:
        return True
    try:
        os.sched_setaffinity(0, set(cpus))
    except (OSError, ValueError) as exc:
        log.warning("cpu_affinity %s refused: %s", cpus, exc)
        return False
    log.info("cpu_affinity set to %s", sorted(os.sched_getaffinity(0)))
    return True


def set_fifo(priority: int) -> bool:
    if priority <= 0:
        return True
    try:
        os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(priority))
    except (OSError, AttributeError) as exc:
        log.warning("SCHED_FIFO priority %d refused: %s (needs CAP_SYS_NICE or "
                    "LimitRTPRIO)", priority, exc)
        return False
    log.info("SCHED_FIFO priority %d", priority)
    return True


def lock_memory() -> bool:
    libc = ctypes.CDLL(ctypes.util.find_library("c") or "libc.so.6", use_errno=True)
    if libc.mlockall(MCL_CURRENT | MCL_FUTURE) != 0:
        err = ctypes.get_errno()
        log.warning("mlockall refused: %s (needs CAP_IPC_LOCK or LimitMEMLOCK=infinity)",
                    os.strerror(err))
        return False
    log.info("memory locked (mlockall)")
    return True
