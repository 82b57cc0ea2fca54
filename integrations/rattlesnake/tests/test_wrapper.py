"""The in-process way: Rattlesnake frames made world-frame by quatd, against the plant's
truth (scipy)."""

from __future__ import annotations

import numpy as np
import pytest
from conftest import plant_frames
from scipy.spatial.transform import Rotation

from quatd_rattlesnake.config import WayConfig, WayConfigError
from quatd_rattlesnake.plant import TableSpec

SENSORS = "\n".join(f'[[sensor]]\nchannels = ["{k + 1}:X+", "{k + 1}:Y+", "{k + 1}:Z+"]'
                    for k in range(4))


def way_file(tmp_path, write="lever", extra_table="", status=True):
    pos = ", ".join(f"[{x:.6f}, {y:.6f}, {z:.6f}]" for x, y, z in TableSpec().positions)
    (tmp_path / "quatd.toml").write_text(f"""[table]
sensors = 4
sample_rate_hz = 256
order = "body"
units = "g"
angle_units = "deg"
gravity = 1.0
position = [{pos}]
{extra_table}
""")
    (tmp_path / "rattlesnake.toml").write_text(f"""quatd = "quatd.toml"
way = "in-process"
write = "{write}"
{'status = "300:status"' if status else ''}
[attitude]
channels = ["100:RX+", "100:RY+", "100:RZ+"]
{SENSORS}
""")
    return WayConfig.load(tmp_path / "rattlesnake.toml")


def corrected(cfg, channels, frames):
    from quatd_rattlesnake.wrapper import Correction

    c = Correction(cfg, channels)
    return c, [c.apply(f.copy()) for f in frames]


def test_world_rows_are_the_rotated_readings(tmp_path, channels):
    """write = "world": each accelerometer row is its reading rotated to the world (scipy's
    from_euler("XYZ")) less 1 g on z."""
    cfg = way_file(tmp_path, write="world")
    frames, truths, sens = plant_frames(seconds=2.0)
    _, out = corrected(cfg, channels, frames)
    for f, tr, s in zip(out, truths, sens, strict=True):
        rot = Rotation.from_euler("XYZ", tr.angles)
        for k in range(4):
            want = rot.apply(s[:, k]) - [0, 0, 1]
            np.testing.assert_allclose(f[3 * k:3 * k + 3].T, want, atol=1e-9)
        assert not f[15].any()  # status 0


def test_lever_rows_are_the_reference_points_world_motion(tmp_path, channels):
    """write = "lever": every sensor's row is the reference point's world acceleration
    (the truth), its lever-arm terms removed, ω carried from frame to frame."""
    cfg = way_file(tmp_path)
    frames, truths, sens = plant_frames(seconds=8.0)
    c, out = corrected(cfg, channels, frames)
    got = np.concatenate([f[:12].T.reshape(-1, 4, 3) for f in out])
    truth = np.concatenate([t.accel for t in truths])
    ang = np.concatenate([t.angles for t in truths])
    assert np.degrees(np.abs(ang[:, :2]).max()) > 2.0
    lever = np.concatenate(sens) - [0, 0, 1]          # uncorrected: what Rattlesnake had
    plain = np.abs(lever - truth[:, None]).max()
    err = np.abs(got[1:] - truth[1:, None]).max()     # the first sample has no ω history
    assert plain > 0.05, plain                        # the distortion is large ...
    assert err < 2e-3 * plain, (err, plain)           # ... and quatd removes it
    assert c.flagged == 0


def test_frame_boundaries_do_not_matter(tmp_path, channels):
    """The ω history is carried: frames of 128 give what one frame of 2048 gives."""
    cfg = way_file(tmp_path)
    frames, _, _ = plant_frames(seconds=8.0)
    _, small = corrected(cfg, channels, frames)
    _, big = corrected(cfg, channels, [np.concatenate(frames, axis=1)])
    np.testing.assert_allclose(np.concatenate(small, axis=1)[:12], big[0][:12], atol=1e-9)


def test_a_bad_reading_is_flagged_in_the_status_channel(tmp_path, channels):
    cfg = way_file(tmp_path, write="world")
    frames, _, _ = plant_frames(seconds=1.0)
    f = frames[0].copy()
    f[4, 10] = np.nan                                 # sensor 1, y, sample 10
    c, (out,) = corrected(cfg, channels, [f])
    import quatd

    assert int(out[15, 10]) & int(quatd.Status.INVALID_INPUT)
    assert np.isnan(out[3:6, 10]).all() and np.isfinite(out[0:3, 10]).all()
    assert np.count_nonzero(out[15]) == 1 and c.flagged == 1


def test_negated_channel_keeps_its_meaning(tmp_path, channels):
    """A channel reading -X: its row is the world -x value."""
    cfg = way_file(tmp_path, write="world")
    frames, _, _ = plant_frames(seconds=1.0)
    _, (want,) = corrected(cfg, channels, [frames[0].copy()])
    flipped = [ch for ch in channels]
    import copy

    flipped[0] = copy.copy(channels[0])
    flipped[0].node_direction = "X-"
    f = frames[0].copy()
    f[0] *= -1
    _, (got,) = corrected(cfg, flipped, [f])
    np.testing.assert_allclose(got[0], -want[0], atol=1e-12)
    np.testing.assert_allclose(got[1:12], want[1:12], atol=1e-12)


def test_config_errors_name_every_problem(tmp_path):
    (tmp_path / "quatd.toml").write_text("[table]\nsensors = 4\norder = \"abc\"\n")
    (tmp_path / "bad.toml").write_text('quatd = "quatd.toml"\nway = "sideways"\n'
                                       'write = "lever"\n[[sensor]]\nchannels = ["1:X+"]\n')
    with pytest.raises(WayConfigError) as e:
        WayConfig.load(tmp_path / "bad.toml")
    text = str(e.value)
    for part in ("way:", "order", "sensor[0].channels", "write: 'lever' needs"):
        assert part in text, text


def test_missing_channel_is_named(tmp_path, channels):
    from quatd_rattlesnake.wrapper import Correction

    cfg = way_file(tmp_path)
    with pytest.raises(ValueError, match="no channel 4:Z"):
        Correction(cfg, [ch for ch in channels if not (ch.node_number == "4"
                                                       and ch.node_direction == "Z+")])
