"""The seam for new computations: a stage adds a channel, every sink publishes it by name."""

from __future__ import annotations

import uuid

import can
import cantools
import numpy as np
import pytest

from quatd.client import Subscriber
from quatd.stream.channels import ChannelSpec, sensors
from quatd.stream.config import ConfigError, Strict, validate
from quatd.stream.pipeline import Pipeline
from quatd.stream.plugins import Stage, register
from quatd.stream.support import SeqUnwrapper


class Norm(Stage):
    """|world| of each sensor, times ``scale``: a new channel ``norm`` (N, K)."""

    class Config(Strict):
        scale: float = 1.0

    @classmethod
    def channels(cls, options, table):
        return [ChannelSpec("norm", "float64", (sensors(table.sensors),), "|world|, g")]

    def process(self, block):
        w = block.world[:block.n]
        np.sqrt(np.einsum("nki,nki->nk", w, w), out=block.channels["norm"][:block.n])
        block.channels["norm"][:block.n] *= self.options.scale


def test_a_stage_adds_a_channel_and_the_sinks_publish_it():
    """Under 60 lines, neither the pipeline nor a driver touched: register a stage, name its
    channel in a sink, read it back where the control loop reads (``quatd.client``)."""
    register("stage", "norm", Norm)
    with Subscriber("127.0.0.1:0", timeout=2.0) as sub:
        cfg, opts = validate({
            "table": {"sensors": 2, "block_size": 16, "sample_rate_hz": 1024.0},
            "source": [{"driver": "sim", "realtime": False, "duration_s": 0.25}],
            "stage": [{"driver": "norm", "scale": 2.0}],
            "sink": [{"driver": "memory"},
                     {"driver": "udp", "address": sub.address, "channels": ["norm"]}]})
        p = Pipeline.from_config(cfg, opts)
        p.open()
        p.run(max_seconds=30)
        p.close()
        msgs = [m for m in iter(sub.recv, None)]
    out = p.sinks[0].arrays()
    truth = p.sources[0].truth(out["seq"])["world"]
    expect = 2.0 * np.linalg.norm(truth, axis=2)
    np.testing.assert_allclose(out["norm"], expect, atol=1e-9)
    sent = np.concatenate([m.channels["norm"] for m in msgs])
    np.testing.assert_array_equal(sent, out["norm"][:len(sent)])
    assert len(sent) == len(out["seq"]) == 256
    assert msgs[0].header["channels"] == {"norm": {"dtype": "<f8", "shape": [2]}}


def test_check_config_names_a_channel_no_stage_adds():
    register("stage", "norm", Norm)
    base = {"table": {"sensors": 2}, "source": [{"driver": "sim"}]}
    with pytest.raises(ConfigError) as err:
        validate({**base, "sink": [{"driver": "udp", "address": "127.0.0.1:9",
                                    "channels": ["norm"]}]})
    assert "sink.0.channels.0: no channel 'norm'" in err.value.problems[0]
    with pytest.raises(ConfigError) as err:  # a stage may not take a table channel's name
        validate({**base, "stage": [{"driver": "norm"}, {"driver": "norm"}],
                  "sink": [{"driver": "memory"}]})
    assert err.value.problems == ["stage: channel 'norm': added by two stages"]


DBC = """VERSION ""
BU_: Q
BO_ 768 NORM_OUT: 16 Q
 SG_ SEQ : 0|16@1+ (1,0) [0|0] "" Q
 SG_ N0 : 16|32@1- (1,0) [0|0] "g" Q
 SG_ N1 : 48|32@1- (1,0) [0|0] "g" Q
 SG_ W1_Z : 80|32@1- (1,0) [0|0] "g" Q
SIG_VALTYPE_ 768 N0 : 1;
SIG_VALTYPE_ 768 N1 : 1;
SIG_VALTYPE_ 768 W1_Z : 1;
"""


def test_a_can_sink_maps_a_stage_channel_to_dbc_signals(tmp_path):
    """A CAN signal carries ``norm.1`` beside ``world.1.z``: cantools decodes the frames to
    what the stage computed."""
    register("stage", "norm", Norm)
    (tmp_path / "n.dbc").write_text(DBC)
    channel = f"quatd-stage-{uuid.uuid4().hex[:8]}"
    frame = {"message": "NORM_OUT", "seq": "SEQ",
             "signals": {"N0": "norm.0", "N1": "norm.1", "W1_Z": "world.1.z"}}
    cfg, opts = validate({
        "table": {"sensors": 2, "block_size": 8, "sample_rate_hz": 1024.0},
        "source": [{"driver": "sim", "realtime": False, "duration_s": 0.125}],
        "stage": [{"driver": "norm"}],
        "sink": [{"driver": "memory"},
                 {"driver": "can", "dbc": str(tmp_path / "n.dbc"), "frame": [frame],
                  "bus": {"interface": "virtual", "channel": channel}}]})
    listener = can.Bus(interface="virtual", channel=channel)
    try:
        p = Pipeline.from_config(cfg, opts)
        p.open()
        p.run(max_seconds=30)
        p.close()
        db = cantools.database.load_file(str(tmp_path / "n.dbc"))
        got, unwrap = {}, SeqUnwrapper(16)
        while (m := listener.recv(0.2)) is not None:
            d = db.decode_message(m.arbitration_id, m.data)
            got[unwrap(d["SEQ"])] = (d["N0"], d["N1"], d["W1_Z"])
    finally:
        listener.shutdown()
    out = p.sinks[0].arrays()
    seqs = out["seq"]
    assert sorted(got) == seqs.tolist() and len(seqs) == 128
    sent = np.array([got[s] for s in seqs.tolist()])
    expect = np.column_stack([out["norm"], out["world"][:, 1, 2]])
    np.testing.assert_allclose(sent, expect, rtol=1e-6, atol=1e-6)  # float32 signals
