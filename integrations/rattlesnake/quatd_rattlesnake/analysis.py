"""What was achieved: the plant's truth against the reference, per way (scipy only).

For each run folder (``closedloop.run_way``), the control phase's last ``tail_s`` seconds:

* the world-frame ASD of the reference point (X, Y, Z), Welch, Hann, the controller's own
  line spacing, against the reference ASD: the dB error per line, its mean, its RMS
  (Rattlesnake's own measure), its largest magnitude, the band level (all lines' power)
  and the largest error of 1/3-octave bands;
* the uncontrolled directions: roll and pitch (degrees, RMS and peak) and the angular
  acceleration about x, y (rad/s², RMS);
* what Rattlesnake reported: its last RMS dB error per control channel;
* for the body-frame run, what the rocking predicts: the body-frame channels Rattlesnake
  controlled, rotated into the world with the truth's attitude (scipy ``Rotation``), give
  the world-frame error expected from the geometric distortion alone.
"""

from __future__ import annotations

import itertools
import json
from pathlib import Path

import numpy as np
from scipy import signal
from scipy.spatial.transform import Rotation

AXES = ("X", "Y", "Z")


def load_run(folder: Path) -> dict:
    folder = Path(folder)
    run = json.loads((folder / "run.json").read_text())
    truth = dict(np.load(folder / "truth.npz"))
    report = dict(np.load(folder / "report.npz"))
    return {"folder": folder, "run": run, "truth": truth, "report": report}


def _settings(run: dict):
    from quatd_rattlesnake.headless import RandomSettings, TransientSettings

    kind = TransientSettings if run.get("environment") == "Transient" else RandomSettings
    return kind(**{k: (tuple(v) if isinstance(v, list) else v)
                   for k, v in run["settings"].items()})


def reference(settings: dict) -> tuple[np.ndarray, np.ndarray]:
    """(frequencies, (lines, 3) reference ASD g²/Hz, 0 out of band) from the settings."""
    from quatd_rattlesnake.headless import RandomSettings

    s = RandomSettings(**{k: (tuple(v) if isinstance(v, list) else v)
                          for k, v in settings.items() if k in RandomSettings.__dataclass_fields__})
    return s.frequencies(), np.real(np.einsum("fii->fi", s.spectrum()))


def align_period(x: np.ndarray, ref: np.ndarray) -> tuple[np.ndarray, int]:
    """``x`` (N, 3), one period of a periodic response, circularly shifted to best match
    ``ref`` (3, N) (summed cross-correlation over the axes, by FFT); and the shift."""
    xc = sum(np.fft.irfft(np.fft.rfft(x[:, a]) * np.conj(np.fft.rfft(ref[a])), ref.shape[1])
             for a in range(3))
    shift = int(np.argmax(xc))
    return np.roll(x, -shift, axis=0), shift


def transient_errors(r: dict, s) -> dict:
    """Time-domain errors of the last whole repetition before control stopped: the world
    truth (and Rattlesnake's control channels) against the reference, RMS and peak, % of
    the reference's RMS, per axis."""
    tr = r["truth"]
    ref = s.reference()
    n = ref.shape[1]
    seg = np.flatnonzero(tr["segment"] == tr["segment"].max())
    # the last start of control: the last stretch of drives after zeros; its second
    # repetition (the first holds the level ramp, the shutdown ramp comes after)
    on = np.abs(tr["drives"][seg]).max(axis=1) > 1e-9
    starts = np.flatnonzero(on & ~np.concatenate(([False], on[:-1])))
    first = int(starts[-1]) if starts.size else 0
    idx = seg[first + n:first + 2 * n]
    if idx.size < n:
        raise ValueError("the last start of control holds no whole second repetition")
    world, shift = align_period(tr["accel"][idx], ref)
    chan = np.roll(control_channels(r, idx), -shift, axis=0)
    chan = chan - chan.mean(0) + world.mean(0)    # the body channels' 1 g (DC) aside
    rms = np.sqrt((ref ** 2).mean(1))
    e = world - ref.T
    c = chan - ref.T
    return {"world_rms_error_pct": (100 * np.sqrt((e ** 2).mean(0)) / rms).tolist(),
            "world_peak_error_pct": (100 * np.abs(e).max(0) / np.abs(ref).max(1)).tolist(),
            "channels_rms_error_pct": (100 * np.sqrt((c ** 2).mean(0)) / rms).tolist(),
            "_world": world, "_ref": ref, "_idx": idx}


def control_tail(truth: dict, rate: float, tail_s: float) -> np.ndarray:
    """Indices of the last ``tail_s`` seconds of the last segment (control)."""
    seg = truth["segment"]
    idx = np.flatnonzero(seg == seg.max())
    n = round(tail_s * rate)
    return idx[-n:] if idx.size > n else idx


def asd(x: np.ndarray, rate: float, nperseg: int) -> tuple[np.ndarray, np.ndarray]:
    f, p = signal.welch(x, fs=rate, nperseg=nperseg, window="hann", axis=0, detrend=False)
    return f, p


def third_octave_errors(f: np.ndarray, got: np.ndarray, ref: np.ndarray) -> np.ndarray:
    """(bands, axes) dB error of the power in each 1/3-octave band of the reference's band."""
    band = ref[:, 0] > 0
    lo, hi = f[band].min(), f[band].max()
    edges = lo * 2.0 ** (np.arange(0, np.log2(hi / lo) * 3 + 1) / 3.0)
    edges[-1] = hi + 1e-9
    out = []
    for a, b in itertools.pairwise(edges):
        sel = band & (f >= a) & (f < b)
        if sel.any():
            out.append(10 * np.log10(got[sel].sum(0) / ref[sel].sum(0)))
    return np.array(out)


def errors(f: np.ndarray, got: np.ndarray, ref: np.ndarray) -> dict:
    band = ref[:, 0] > 0
    d = 10 * np.log10(got[band] / ref[band])
    level = 10 * np.log10(got[band].sum(0) / ref[band].sum(0))
    third = third_octave_errors(f, got, ref)
    return {"mean_db": d.mean(0).tolist(), "rms_db": np.sqrt((d ** 2).mean(0)).tolist(),
            "max_abs_db": np.abs(d).max(0).tolist(), "level_db": level.tolist(),
            "third_octave_max_abs_db": np.abs(third).max(0).tolist()}


def control_channels(r: dict, idx: np.ndarray) -> np.ndarray:
    """(len(idx), 3) X, Y, Z as Rattlesnake's control channels had them (its 0.25-weight
    mean of the four triaxials' rows): the raw sensors for the body-frame way, the rows the
    way delivered otherwise (by frame for in-process, by sample number for the daemon)."""
    tr = r["truth"]
    path = r["folder"] / "delivered.npz"
    if r["run"]["way"] == "body" or not path.exists():
        return tr["sensors"][idx].mean(axis=1)
    dl = np.load(path)
    rows = dl["rows"].reshape(-1, 4, 3).mean(axis=1)
    if "seq" in dl.files and dl["seq"].size:
        pos = np.searchsorted(dl["seq"], tr["seq"][idx])
        pos = np.clip(pos, 0, len(dl["seq"]) - 1)
        if not np.array_equal(dl["seq"][pos], tr["seq"][idx]):
            raise ValueError(f"{path}: the delivered samples do not cover the control tail")
        return rows[pos]
    if rows.shape[0] != tr["seq"].shape[0]:
        raise ValueError(f"{path}: {rows.shape[0]} delivered samples for "
                         f"{tr['seq'].shape[0]} read")
    return rows[idx]


def analyse(folder: Path, tail_s: float = 20.0) -> dict:
    """The metrics of one run (the module doc)."""
    r = load_run(folder)
    if r["run"].get("environment") == "Transient":
        return analyse_transient(r)
    s = r["run"]["settings"]
    rate, nper = float(s["sample_rate"]), int(s["samples_per_frame"])
    fref, ref = reference(s)
    tr = r["truth"]
    idx = control_tail(tr, rate, tail_s)
    f, world = asd(tr["accel"][idx], rate, nper)
    assert np.allclose(f, fref)
    ang = np.degrees(tr["angles"][idx])
    out = {"way": r["run"]["way"], "seconds": idx.size / rate,
           "world": errors(f, world, ref),
           "roll_pitch_rms_deg": np.sqrt((ang[:, :2] ** 2).mean(0)).tolist(),
           "roll_pitch_peak_deg": np.abs(ang[:, :2]).max(0).tolist(),
           "alpha_xy_rms": np.sqrt((tr["alpha_w"][idx][:, :2] ** 2).mean(0)).tolist(),
           "rattlesnake_rms_db_error": r["run"].get("rattlesnake_rms_db_error"),
           "elapsed_s": r["run"].get("elapsed_s")}
    # the body-frame control channels (Rattlesnake's 0.25-weight mean of the sensors) and,
    # rotated with the truth's attitude, what the rocking predicts for the world
    body = tr["sensors"][idx].mean(axis=1)
    rot = Rotation.from_euler("XYZ", tr["angles"][idx])
    _, pb = asd(body - [0.0, 0.0, 1.0], rate, nper)
    _, pp = asd(rot.apply(body) - [0.0, 0.0, 1.0], rate, nper)
    out["body_channels"] = errors(f, pb, ref)
    out["predicted_world"] = errors(f, pp, ref)
    # what Rattlesnake's control channels said against what the table did, in time
    chan = control_channels(r, idx)
    d = (chan - chan.mean(0)) - (tr["accel"][idx] - tr["accel"][idx].mean(0))
    out["channels_vs_truth_pct"] = (100 * np.sqrt((d ** 2).mean(0))
                                    / np.sqrt((tr["accel"][idx] ** 2).mean(0))).tolist()
    out["_asd"] = {"f": f, "world": world, "ref": ref, "body": pb}
    out["_angles"] = tr["angles"][idx]
    return out


def analyse_transient(r: dict) -> dict:
    s = _settings(r["run"])
    te = transient_errors(r, s)
    tr = r["truth"]
    idx = te.pop("_idx")
    ang = np.degrees(tr["angles"][idx])
    out = {"way": r["run"]["way"], "environment": "Transient", "seconds": idx.size / s.sample_rate,
           **{k: v for k, v in te.items() if not k.startswith("_")},
           "roll_pitch_rms_deg": np.sqrt((ang[:, :2] ** 2).mean(0)).tolist(),
           "roll_pitch_peak_deg": np.abs(ang[:, :2]).max(0).tolist(),
           "rattlesnake_trac": r["run"].get("rattlesnake_trac"),
           "repetitions": r["run"].get("repetitions_found"),
           "elapsed_s": r["run"].get("elapsed_s"),
           "_world": te["_world"], "_ref": te["_ref"], "_angles": tr["angles"][idx],
           "_rate": s.sample_rate}
    world = tr["accel"][idx] - tr["accel"][idx].mean(0)
    chan = control_channels(r, idx)
    diff = (chan - chan.mean(0)) - world
    out["channels_vs_truth_pct"] = (100 * np.sqrt((diff ** 2).mean(0))
                                    / np.sqrt((world ** 2).mean(0))).tolist()
    return out


def transient_table(results: list[dict]) -> str:
    rows = ["| way | world RMS error X / Y / Z (% of the reference's RMS) | world peak error "
            "X / Y / Z (%) | Rattlesnake's channels against the reference, RMS X / Y / Z (%) | "
            "Rattlesnake's own TRAC X / Y / Z | its channels vs the world, RMS X / Y / Z (%) "
            "| roll / pitch RMS, peak (°) |",
            "| --- | --- | --- | --- | --- | --- | --- |"]

    def f(v: list[float] | None, p: int = 1) -> str:
        return " / ".join(f"{x:.{p}f}" for x in v) if v else "n/a"

    for r in results:
        rows.append(f"| {r['way']} | {f(r['world_rms_error_pct'])} | "
                    f"{f(r['world_peak_error_pct'])} | {f(r['channels_rms_error_pct'])} | "
                    f"{f(r['rattlesnake_trac'], 3)} | {f(r['channels_vs_truth_pct'], 2)} | "
                    f"{r['roll_pitch_rms_deg'][0]:.2f} / {r['roll_pitch_rms_deg'][1]:.2f}, "
                    f"{r['roll_pitch_peak_deg'][0]:.1f} / {r['roll_pitch_peak_deg'][1]:.1f} |")
    return "\n".join(rows)


def table(results: list[dict]) -> str:
    """A Markdown table of the runs, side by side."""
    if results and results[0].get("environment") == "Transient":
        return transient_table(results)
    rows = ["| way | world error, level X / Y / Z (dB) | world error, 1/3-octave worst "
            "X / Y / Z (dB) | world error per line, RMS X / Y / Z (dB) | Rattlesnake's own "
            "RMS error X / Y / Z (dB) | its channels vs the world, RMS X / Y / Z (%) | "
            "roll / pitch RMS, peak (°) |",
            "| --- | --- | --- | --- | --- | --- | --- |"]

    def fmt(v: list[float] | None, p: int = 2) -> str:
        return " / ".join(f"{x:+.{p}f}" for x in v) if v else "n/a"

    for r in results:
        w = r["world"]
        rows.append(
            f"| {r['way']} | {fmt(w['level_db'])} | {fmt(w['third_octave_max_abs_db'])} | "
            f"{fmt(w['rms_db'])} | {fmt(r['rattlesnake_rms_db_error'])} | "
            f"{' / '.join(f'{x:.2f}' for x in r['channels_vs_truth_pct'])} | "
            f"{r['roll_pitch_rms_deg'][0]:.2f} / {r['roll_pitch_rms_deg'][1]:.2f}, "
            f"{r['roll_pitch_peak_deg'][0]:.1f} / {r['roll_pitch_peak_deg'][1]:.1f} |")
    return "\n".join(rows)


def figure(results: list[dict], path: Path) -> None:
    """Reference vs achieved world-frame ASD (X, Y, Z), with and without quatd; the
    table's pitch over the analysed stretch."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    if results and results[0].get("environment") == "Transient":
        return transient_figure(results, path, plt)
    fig, axes = plt.subplots(2, 2, figsize=(12, 8))
    styles = {"body": ("tab:red", "without quatd (body-frame channels)"),
              "in-process": ("tab:blue", "with quatd, in process"),
              "daemon": ("tab:green", "with quatd, through quatd run")}
    for a, ax in enumerate(axes.flat[:3]):
        first = results[0]["_asd"]
        band = first["ref"][:, 0] > 0
        f = first["f"][band]
        ref = first["ref"][band, a]
        ax.fill_between(f, ref * 10 ** -0.1, ref * 10 ** 0.1, color="0.85",
                        label="reference ±1 dB")
        ax.plot(f, ref, "k--", lw=1, label="reference")
        for r in results:
            c, lab = styles.get(r["way"], ("k", r["way"]))
            ax.plot(f, r["_asd"]["world"][band, a], color=c, lw=1.2, label=lab)
        ax.set_xscale("log")
        ax.set_yscale("log")
        ax.set_title(f"world {AXES[a]} at the reference point (truth)")
        ax.set_xlabel("Hz")
        ax.set_ylabel("g²/Hz")
        ax.grid(True, which="both", alpha=0.3)
    axes.flat[0].legend(fontsize=8)
    ax = axes.flat[3]
    for r in results:
        c, lab = styles.get(r["way"], ("k", r["way"]))
        th = np.degrees(r["_angles"][:, 1])
        t = np.arange(th.size) / (th.size / r["seconds"])
        ax.plot(t, th, color=c, lw=0.8, label=lab)
    ax.set_title("pitch of the table (truth)")
    ax.set_xlabel("s (control, analysed stretch)")
    ax.set_ylabel("°")
    ax.grid(True, alpha=0.3)
    fig.suptitle("Rattlesnake 3.0.2 MIMO random on the rocking table: world-frame control "
                 "with and without quatd")
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def transient_figure(results: list[dict], path: Path, plt) -> None:
    """Reference vs achieved world X, Y, Z over one repetition, with and without quatd
    (left), the error achieved − reference (right, where the difference shows), and the
    table's pitch and roll."""
    styles = {"body": ("tab:red", "without quatd (body-frame channels)"),
              "in-process": ("tab:blue", "with quatd, in process"),
              "daemon": ("tab:green", "with quatd, through quatd run")}
    fig, axes = plt.subplots(4, 2, figsize=(16, 11), sharex=True)
    ref = results[0]["_ref"]
    t = np.arange(ref.shape[1]) / results[0]["_rate"]
    for a in range(3):
        ax, ae = axes[a, 0], axes[a, 1]
        ax.plot(t, ref[a], "k", lw=2.0, alpha=0.35, label="reference")
        rms = np.sqrt(np.mean(ref[a] ** 2))
        ae.axhspan(-0.05 * rms, 0.05 * rms, color="0.9",
                   label="±5 % of the reference's RMS")
        for r in results:
            c, lab = styles.get(r["way"], ("k", r["way"]))
            ax.plot(t, r["_world"][:, a], color=c, lw=0.9, label=lab)
            ae.plot(t, r["_world"][:, a] - ref[a], color=c, lw=0.8,
                    label=f"{lab}: RMS {r['world_rms_error_pct'][a]:.1f} %")
        ax.set_ylabel(f"world {AXES[a]}, g")
        ae.set_ylabel(f"achieved − reference, {AXES[a]}, g")
        for x in (ax, ae):
            x.grid(True, alpha=0.3)
        ae.legend(fontsize=8, loc="upper right")
    axes[0, 0].legend(fontsize=8, loc="upper right")
    for col, (k, name) in enumerate(((1, "pitch"), (0, "roll"))):
        for r in results:
            c, lab = styles.get(r["way"], ("k", r["way"]))
            axes[3, col].plot(t, np.degrees(r["_angles"][:, k]), color=c, lw=0.9, label=lab)
        axes[3, col].set_ylabel(f"{name}, °")
        axes[3, col].set_xlabel("s (the last whole repetition, aligned to the reference)")
        axes[3, col].grid(True, alpha=0.3)
    fig.suptitle("Rattlesnake 3.0.2 MIMO transient on the rocking table: the world motion at "
                 "the reference point (truth), with and without quatd")
    fig.tight_layout()
    fig.savefig(path, dpi=90)
    plt.close(fig)


def public(r: dict) -> dict:
    """The result without the arrays (for JSON)."""
    return {k: v for k, v in r.items() if not k.startswith("_")}
