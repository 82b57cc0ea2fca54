"""``quatd doctor``: the record to diagnose (a recording or file as it is, a python-can log
replayed through the configuration's CAN layouts, or ``--live`` seconds of the configured
source), then ``quatd.offline.doctor`` on it.

A python-can log and a live run go through the daemon's own pipeline (``quatd replay`` /
``quatd record``) into a temporary recording, without the configuration's sinks and under a
table id of its own (``recorder.without_sinks``): the doctor never publishes to the control loop
and never takes a running daemon's control socket.  Exit 0: the configuration agrees with
the record; 1: the record contradicts it (the lines to use are printed); 2: no record, or
one that cannot be scored.
"""

from __future__ import annotations

import logging
import sys
import tempfile
from pathlib import Path

from quatd.service import recorder

log = logging.getLogger("quatd.doctor")

EXIT = {"consistent": 0, "contradicted": 1, "undetermined": 2}
#: the doctor's record sink queues this many seconds of samples (the most it takes): a
#: replay at full speed or a source faster than real time outruns the writer for a while,
#: and the doctor would rather wait than score a record with gaps
QUEUE_S = 60.0


def doctor(file: str | None, config: str, live: float | None = None,
           png: str | None = None, json_out: str | None = None) -> int:
    """Diagnose ``file`` (or ``live`` seconds of the configured source) against ``config``."""
    from quatd.offline.correct import DatasetError
    from quatd.offline.doctor import diagnose, plot, read_received, write_json
    from quatd.offline.formats import InputError
    from quatd.stream.config import load_config_or_log

    loaded = load_config_or_log(config, log)
    if loaded is None:
        return 2
    cfg, _ = loaded
    if (file is None) == (live is None):
        log.error("doctor: give a recording or --live SECONDS (one of them)")
        return 2
    with tempfile.TemporaryDirectory(prefix="quatd-doctor-") as tmp:
        path = Path(tmp) / "doctor.zarr"
        if live is not None:
            log.info("doctor: recording %g s of the configured source", live)
            rc = recorder.record(config, str(path), seconds=live, only_record=True,
                                 queue_s=QUEUE_S)
        elif recorder.is_can_log(Path(file)):
            log.info("doctor: replaying %s through the configuration's CAN layouts", file)
            rc = recorder.replay(file, config, 0.0, str(path), only_record=True,
                                 queue_s=QUEUE_S)
        else:
            path, rc = Path(file), 0
        if rc:
            log.error("doctor: making the record failed (exit %d)", rc)
            return 2
        try:
            rec = read_received(path, cfg.table)
        except (InputError, DatasetError) as exc:
            log.error("doctor: %s", exc)
            return 2
        rec.source = file or f"--live {live:g} s"
        d = diagnose(rec, cfg.table)
        for line in d.lines:
            print(line)
        sys.stdout.flush()
        if json_out:
            write_json(d, json_out)
        if png and d.identification is not None:
            try:
                plot(rec, d, png)
                log.info("doctor: wrote %s", png)
            except ImportError as exc:
                log.error("doctor: --png needs matplotlib (pip install 'quatd[report]'): %s",
                          exc)
        return EXIT[d.verdict]
