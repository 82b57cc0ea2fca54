"""The MIMO transient control law the headless run uses (Rattlesnake 3.0.2's interface).

A function (``control_python_function_type = 0``) that Rattlesnake calls once after the
system identification and then after every repetition of the reference it found in the
acquired data: it returns the next drive time history (virtual drives × samples).  Ours,
written to that interface (the wheel ships no control law):

* first call: the drives whose response through the identified transfer functions is the
  reference, per frequency line of the reference, ``D = H⁺ R`` (H interpolated from the
  system identification's lines to the reference's, H⁺ the pseudo-inverse, 60 dB less
  outside the identified band; the identification's first line replaced by its second
  scaled by f², because a DC-coupled channel's 1 g leaks into it through the Hann window);
* then, with the last drive ``d`` and the response it gave ``y`` (both aligned by
  Rattlesnake): ``d + g · H⁺ (R − Y)``, the error driven out repetition by repetition
  (``extra_parameters``: the gain g, default 0.7).

The reference is played repeatedly, so every signal is periodic and the line-by-line
inverse is exact for a linear system.
"""

from __future__ import annotations

import numpy as np


def _inverse(frf: np.ndarray, df: float, n: int, rate: float) -> np.ndarray:
    """(lines of an n-sample signal, drives, responses): H⁺ on the signal's lines."""
    f_sig = np.fft.rfftfreq(n, 1.0 / rate)
    f_id = np.arange(frf.shape[0]) * df
    frf = np.array(frf, dtype=complex)
    # the first line is not trusted: a DC-coupled control channel's constant (a body-frame
    # accelerometer's 1 g) leaks through the identification's Hann window into line 1 and
    # swamps the little the table responds there (Rattlesnake's H1 at 0.5 Hz read 4 g/V
    # for 0.09).  Below 2 df the table's acceleration per drive falls as f² (below its
    # first mode the actuators' springs hold it), so line 1 is line 2 scaled by (1/2)².
    if frf.shape[0] > 2:
        frf[1] = frf[2] * 0.25
    h = np.empty((f_sig.size, frf.shape[1], frf.shape[2]), dtype=complex)
    for i in range(frf.shape[1]):
        for j in range(frf.shape[2]):
            h[:, i, j] = (np.interp(f_sig, f_id, frf[:, i, j].real)
                          + 1j * np.interp(f_sig, f_id, frf[:, i, j].imag))
    inv = np.linalg.pinv(h, rcond=1e-6)
    # 60 dB less below the first identified line and above 80 % of the identified band
    # (not nothing: Rattlesnake 3.0.2 aligns each repetition by the ratio of the measured
    # drive's spectrum to the played one, line by line, and a line played at exactly
    # zero makes that ratio, and the alignment, NaN)
    inv[(f_sig < df) | (f_sig > 0.8 * f_id[-1])] *= 1e-3
    inv[0] = 0.0
    return inv


def closed_loop_transient(sample_rate, control_signal, frequency_spacing, frf,
                          noise_response_cpsd, noise_reference_cpsd, sysid_response_cpsd,
                          sysid_reference_cpsd, coherence, frames, total_frames,
                          output_oversample, extra_parameters, last_excitation,
                          last_response):
    """Rattlesnake 3.0.2's transient control-law function (the module doc)."""
    ref = np.asarray(control_signal, dtype=float)
    n = ref.shape[-1]
    inv = _inverse(np.asarray(frf), float(frequency_spacing), n, float(sample_rate))
    try:
        gain = float(extra_parameters) if extra_parameters not in (None, "") else 0.7
    except ValueError:
        gain = 0.7
    if last_excitation is None or last_response is None:
        err, base, g = ref, 0.0, 1.0
    else:
        err, base, g = ref - np.asarray(last_response), np.asarray(last_excitation), gain
    step = np.fft.irfft(np.einsum("fij,jf->if", inv, np.fft.rfft(err, axis=-1)), n)
    drive = base + g * step
    if output_oversample > 1:
        drive = np.repeat(drive, output_oversample, axis=-1)
    return drive


#: a repetition whose measured drive is further than this (relative RMS) from every drive
#: the law gave is not used: it was not played whole (a repetition cut by a stop and its
#: ramp down, which 3.0.2 may still find in the acquired data and align)
PLAYED_WHOLE = 0.05


def closed_loop_transient_generator():
    """Rattlesnake generator control law (type 1), the one the headless run uses: prime
    with ``next``, then ``send`` the 15-tuple Rattlesnake 3.0.2 sends (the function's
    arguments, in order); yields each next drive.  ``closed_loop_transient``, with two
    guards; from a repetition either refuses it gives its last drive again:

    * it corrects only from a repetition in which one of the drives it gave was played
      whole (``PLAYED_WHOLE``).  Without it, a repetition found in the ramp down after a
      stop (a few seconds of the drive, then zeros) was taken as the response to the whole
      drive, and the next start played a drive 90-120 % RMS off the reference;
    * not from the first repetition of a drive: a start's first repetition holds the
      level ramp and the table's start-up from rest (its response measured 130-137 % RMS
      off the reference while the second was within 2-17 %).  Its correction used to be
      computed and then replaced by the second's; whenever the second's came too late
      (a busy machine: six runs on two cores), the next start played the first's and
      the world missed the reference by 113 % there, 10 % four starts on."""
    given: list[np.ndarray] = []
    seen: list[int] = []  # repetitions found of each drive given
    drive = None
    while True:
        args = yield drive
        (_rate, _ref, _df, _frf, *_rest, oversample, _extra, last_excitation,
         _last_response) = args
        if last_excitation is not None and given:
            x = np.asarray(last_excitation, dtype=float)
            step = max(int(oversample), 1)
            offs = [np.sqrt(np.mean((x - d[:, ::step]) ** 2) / np.mean(d[:, ::step] ** 2))
                    if d[:, ::step].shape == x.shape else np.inf for d in given]
            k = int(np.argmin(offs))
            if not offs[k] < PLAYED_WHOLE:
                print(f"quatd-rattlesnake transient law: a repetition played "
                      f"{100 * offs[k]:.0f} % off every drive given (not whole): not used",
                      flush=True)
                continue
            seen[k] += 1
            if seen[k] == 1:
                print("quatd-rattlesnake transient law: the first repetition of a drive "
                      "(the start-up): not used", flush=True)
                continue
        drive = closed_loop_transient(*args)
        given = [*given[-3:], np.asarray(drive, dtype=float)]
        seen = [*seen[-3:], 0]
