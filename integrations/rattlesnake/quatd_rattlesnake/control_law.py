"""The MIMO random control law the headless run uses (Rattlesnake's control-law interface).

Rattlesnake 3.0.2 loads its control law from a Python file the user names; the wheel ships
none (its source repository's ``control_laws/`` does).  This file is ours, written to the
3.0.2 interface (a generator: ``control_python_function_type = 1``): it receives, each
time the controller asks, the specification CPSD, the system identification's transfer
functions and the last measured response and drive CPSDs, and yields the next drive CPSD.

The law is the standard MIMO random one: the drive CPSD that gives the specification
through the identified transfer functions, ``G_vv = H⁺ G_target H⁺ᴴ`` (H⁺ the
pseudo-inverse, per frequency line), with the target's autospectra corrected from the
measured response, per channel and line, by ``(G_spec / G_measured) ** gain`` each time the
response CPSD holds a full average of frames played since the last correction (closed
loop: a model error in H is driven out, and a correction is never judged on frames that
it has not yet reached); the
target keeps the specification's coherence and phase.  ``extra_parameters`` may set the
gain (default 0.5).
"""

from __future__ import annotations

import numpy as np


def _autospectra(cpsd: np.ndarray) -> np.ndarray:
    return np.real(np.einsum("fii->fi", cpsd))


def _with_autospectra(cpsd: np.ndarray, asd: np.ndarray) -> np.ndarray:
    """``cpsd`` rescaled to the autospectra ``asd``, its coherence and phase kept."""
    old = np.sqrt(np.maximum(_autospectra(cpsd), 1e-300))
    new = np.sqrt(np.maximum(asd, 0.0))
    s = np.where(old > 1e-150, new / old, 0.0)
    return cpsd * s[:, :, None] * s[:, None, :]


def closed_loop_pseudoinverse():
    """Rattlesnake generator control law (type 1): prime with ``next``, then ``send`` the
    14-tuple Rattlesnake sends; yields each new drive CPSD (lines × drives × drives)."""
    output = None
    target = None
    since = 0  # updates since the target was last corrected
    while True:
        (spec, _warn, _abort, frf, _noise_resp, _noise_ref, _sysid_resp, _sysid_ref,
         _coherence, frames, total_frames, extra, last_response,
         _last_output) = yield output
        try:
            gain = float(extra) if extra not in (None, "") else 0.5
        except ValueError:
            gain = 0.5
        spec = np.asarray(spec)
        if target is None:
            target = spec.copy()
        since += 1
        if (last_response is not None and frames is not None and frames >= total_frames
                and since > total_frames):
            since = 0
            want = _autospectra(spec)
            got = _autospectra(np.asarray(last_response))
            with np.errstate(divide="ignore", invalid="ignore"):
                ratio = np.where((want > 0) & (got > 0), want / got, 1.0)
            asd = _autospectra(target) * ratio ** gain
            # never more than 20 dB away from the specification (a bad estimate)
            asd = np.clip(asd, want * 0.01, want * 100.0)
            target = _with_autospectra(spec, asd)
        pinv = np.linalg.pinv(np.asarray(frf))
        output = pinv @ target @ np.conj(np.transpose(pinv, (0, 2, 1)))
