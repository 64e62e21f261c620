"""recording.bag: write arrays as a bag in the topic contract, read them back (pure, no
rclpy)."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
from rosbags.rosbag2 import Reader

from tvc_common.cdr import stamp_ns
from tvc_common.contract import DEFAULT_MAPPING, TOPICS
from tvc_common.errors import BagError, BagReadError, BagWriteError
from tvc_controller.parameters import ControllerParameters, paper_controller_values
from tvc_controller.profiles import Profile
from tvc_estimator.model.closed_loop import simulate
from tvc_estimator.recording.bag import BagWriter, read_bag, typestore, write_bag
from tvc_plant_sim.parameters import PlantParameters

PERIOD = 2.5e-4


def _samples(n=400, rigid=False):
    k = np.arange(n)
    t = k * PERIOD
    rng = np.random.default_rng(1)
    out = {"t": t}
    for name in DEFAULT_MAPPING:
        out[name] = rng.standard_normal(n) * 10.0 ** rng.integers(-4, 3)
    if rigid:
        out["pendulum_position"] = np.full(n, np.nan)
        out["load_force"] = np.full(n, np.nan)
    return out


def test_write_then_read_back_every_signal(tmp_path):
    samples = _samples()
    desc = {"source": "test", "plant": {"m1": 2416.75}, "nested": [1, 2, 3]}
    write_bag(tmp_path / "bag", samples, desc)
    rec = read_bag(tmp_path / "bag")
    assert rec.description == desc
    for name in DEFAULT_MAPPING:
        t, v = rec.signals[name]
        np.testing.assert_array_equal(v, samples[name])          # float64, bit for bit
        np.testing.assert_allclose(t, samples["t"], rtol=0, atol=1e-15)
        assert rec.stamps_ns[name].dtype == np.int64
        np.testing.assert_array_equal(rec.on_grid(name, PERIOD), samples[name])


def test_rigid_rig_has_no_pendulum_or_load_cell_topics(tmp_path):
    write_bag(tmp_path / "bag", _samples(rigid=True))
    rec = read_bag(tmp_path / "bag")
    assert "pendulum_position" not in rec.signals and "load_force" not in rec.signals
    assert "actuator_position" in rec.signals
    with Reader(tmp_path / "bag") as reader:
        topics = set(reader.topics)
    assert "/tvc/string_pot" not in topics and "/tvc/load_cell" not in topics
    assert {"/tvc/resolver", "/tvc/motor_current", "/clock"} <= topics


def test_nan_sample_is_skipped_and_controller_state_kept_on_change(tmp_path):
    s = _samples(20)
    s["motor_current"][5] = np.nan
    s["controller_mode"] = np.array(["position"] * 10 + ["current"] * 10)
    s["dff_enabled"] = np.array([False] * 15 + [True] * 5)
    write_bag(tmp_path / "bag", s)
    rec = read_bag(tmp_path / "bag")
    t, v = rec.signals["motor_current"]
    assert len(v) == 19 and not np.isnan(v).any()
    assert np.isnan(rec.on_grid("motor_current", PERIOD)[5])
    modes = rec.signals["controller_mode"][1]
    assert list(modes) == ["position", "current", "current"]
    assert list(rec.signals["dff_enabled"][1]) == [False, False, True]
    assert len(rec.events["/tvc/controller_state"]) == 3


def test_a_closed_loop_trace_round_trips(tmp_path):
    trace = simulate(PlantParameters(), ControllerParameters.from_mapping(
        paper_controller_values()), Profile.from_spec(
        {"kind": "step", "amplitude": 0.00254, "t_start": 0.01}), 0.05)
    write_bag(tmp_path / "bag", trace, {"source": "in-process"})
    rec = read_bag(tmp_path / "bag")
    for name in DEFAULT_MAPPING:
        np.testing.assert_array_equal(rec.on_grid(name, PERIOD, len(trace.t)),
                                      trace.signals[name])


def test_stream_writer_raw_messages_resent_samples_kept_once(tmp_path):
    """What the recorder does: raw CDR in, log time = header stamp; a re-sent sample (same
    stamp) is read back once."""
    ts = typestore()
    V3S = ts.types["geometry_msgs/msg/Vector3Stamped"]
    Header = ts.types["std_msgs/msg/Header"]
    Time = ts.types["builtin_interfaces/msg/Time"]
    V3 = ts.types["geometry_msgs/msg/Vector3"]

    def raw(k, x):
        msg = V3S(header=Header(stamp=Time(sec=0, nanosec=k * 250000), frame_id=""),
                  vector=V3(x=x, y=0.0, z=0.0))
        return bytes(ts.serialize_cdr(msg, "geometry_msgs/msg/Vector3Stamped"))

    assert stamp_ns(raw(7, 1.0)) == 7 * 250000
    with BagWriter(tmp_path / "bag", description={"a": 1}) as bag:
        for k in range(10):
            bag.write("/tvc/motor_voltage", raw(k, float(k)))
            if k == 4:
                bag.write("/tvc/motor_voltage", raw(k, float(k)))     # re-sent answer
        bag.write_json("/tvc/profile", {"kind": "hold"}, 0)
        bag.set_info(counts=dict(bag.counts))
    rec = read_bag(tmp_path / "bag")
    t, v = rec.signals["motor_voltage"]
    np.testing.assert_array_equal(v, np.arange(10.0))
    assert rec.info["counts"]["/tvc/motor_voltage"] == 11
    assert rec.description == {"a": 1}
    assert rec.events["/tvc/profile"] == [(0.0, {"kind": "hold"})]


def test_custom_mapping(tmp_path):
    write_bag(tmp_path / "bag", _samples(10))
    rec = read_bag(tmp_path / "bag", mapping={"x": ("/tvc/resolver", "position[actuator]"),
                                              "y": ("/tvc/resolver", "position[nope]"),
                                              "f": ("/tvc/load_cell", "wrench.force.x")})
    assert set(rec.signals) == {"x", "f"}
    with pytest.raises(BagReadError, match="field"):
        read_bag(tmp_path / "bag", mapping={"bad": ("/tvc/resolver", "no_such_field")})


def test_errors_name_the_bag(tmp_path):
    with pytest.raises(BagReadError) as err:
        read_bag(tmp_path / "missing")
    assert str(tmp_path / "missing") in str(err.value)
    write_bag(tmp_path / "bag", _samples(5))
    with pytest.raises(BagWriteError) as err:
        write_bag(tmp_path / "bag", _samples(5))                  # exists already
    assert str(tmp_path / "bag") in str(err.value) and isinstance(err.value, BagError)
    with pytest.raises(BagWriteError, match="samples"):
        write_bag(tmp_path / "b2", {"t": [0.0, 1.0], "actuator_position": [1.0]})
    with pytest.raises(BagWriteError, match="unknown signal"):
        write_bag(tmp_path / "b3", {"t": [0.0], "x9": [1.0]})
    junk = tmp_path / "junk"
    junk.mkdir()
    (junk / "metadata.yaml").write_text("not: [a, bag")
    with pytest.raises(BagReadError) as err:
        read_bag(junk)
    assert str(junk) in str(err.value)
    trunc = tmp_path / "trunc"
    write_bag(trunc, _samples(50))
    mcap = trunc / "trunc.mcap"
    mcap.write_bytes(mcap.read_bytes()[:200])
    with pytest.raises(BagReadError) as err:
        read_bag(trunc)
    assert str(trunc) in str(err.value)


def test_topic_table_matches_the_docs():
    """docs/topics.md lists every topic of the contract's TOPICS with its type."""
    doc = (Path(__file__).resolve().parents[1] / "docs" / "topics.md").read_text()
    for topic, spec in TOPICS.items():
        assert f"`{topic}`" in doc, topic
        assert spec.msgtype.replace("/msg/", "/") in doc, spec.msgtype


def test_stream_writer_keeps_every_raw_message_over_several_chunks(tmp_path):
    """BagWriter (the recorder's writer) on more than 1 MiB of messages (several MCAP
    chunks): every message back, bytes, log time and order, and the counts in the metadata
    and in BagWriter.counts."""
    write_bag(tmp_path / "src", _samples(3000))
    with Reader(tmp_path / "src") as reader:
        msgs = [(c.topic, ts, bytes(raw)) for c, ts, raw in reader.messages()]
    with BagWriter(tmp_path / "copy", description={"x": 1}) as bag:
        for topic, ts, raw in msgs:
            bag.write(topic, raw, ts)
        counts = dict(bag.counts)
    assert (tmp_path / "copy" / "copy.mcap").stat().st_size > 2**20
    with Reader(tmp_path / "copy") as reader:
        back = [(c.topic, ts, bytes(raw)) for c, ts, raw in reader.messages()]
        per_topic = {t: info.msgcount for t, info in reader.topics.items()}
    assert back == msgs
    expected = {}
    for topic, _, _ in msgs:
        expected[topic] = expected.get(topic, 0) + 1
    assert counts == per_topic == expected
    with pytest.raises(BagWriteError, match="closed"):
        bag.write("/clock", msgs[0][2])


@pytest.mark.parametrize("mapping", [None, {
    "x": ("/tvc/resolver", "position[actuator]"), "v": ("/tvc/resolver", "velocity[0]"),
    "absent": ("/tvc/resolver", "position[nope]"), "far": ("/tvc/resolver", "position[3]"),
    "fy": ("/tvc/load_cell", "wrench.force.y"), "dff": ("/tvc/current_command", "vector.y"),
    "torque": ("/tvc/load_cell", "wrench.torque.z")}], ids=["contract", "custom"])
def test_the_fixed_layout_decoder_reads_what_the_typestore_reads(tmp_path, monkeypatch,
                                                                 mapping):
    """The contract's messages decoded straight from their bytes give the very arrays the
    typestore's message objects give (the typestore stays for every other path)."""
    from tvc_estimator.recording import bag as B
    samples = _samples(300)
    samples["pendulum_position"][5:9] = np.nan
    write_bag(tmp_path / "bag", samples)
    fast = read_bag(tmp_path / "bag", mapping=mapping)
    monkeypatch.setattr(B, "FAST_DECODE", False)
    slow = read_bag(tmp_path / "bag", mapping=mapping)
    assert sorted(fast.signals) == sorted(slow.signals)
    for name in slow.signals:
        for a, b in zip(fast.signals[name], slow.signals[name]):
            np.testing.assert_array_equal(a, b)
        np.testing.assert_array_equal(fast.stamps_ns[name], slow.stamps_ns[name])
    # what reading counted (a field a message does not have is a NaN: no sample) alike
    assert fast.info == slow.info
    if mapping is not None:
        assert fast.info["nan_samples"] == {"absent": 300, "far": 300}


def test_the_mcap_stream_reads_what_rosbags_reads(tmp_path, monkeypatch):
    """recording.mcap_stream walks the file chunk by chunk; rosbags' reader gives the same
    recording (every signal, stamp, event, description and count), over several chunks."""
    from tvc_estimator.recording import bag as B
    samples = _samples(6000)
    write_bag(tmp_path / "bag", samples, {"source": "test"})
    assert (tmp_path / "bag").is_dir()
    fast = read_bag(tmp_path / "bag")
    monkeypatch.setattr(B, "STREAM_MCAP", False)
    slow = read_bag(tmp_path / "bag")
    assert sorted(fast.signals) == sorted(slow.signals) and fast.signals
    for name in slow.signals:
        for a, b in zip(fast.signals[name], slow.signals[name]):
            np.testing.assert_array_equal(a, b)
    assert fast.events == slow.events and fast.description == slow.description
    assert fast.info == slow.info


@pytest.mark.parametrize("how", ["magic", "unchunked"])
def test_an_mcap_the_stream_cannot_read_whole_is_read_by_rosbags(tmp_path, monkeypatch, how):
    """A file the stream does not take (one whose magic it does not know; one with records
    outside chunks, which the spec allows and which would otherwise read as an empty
    recording) is left to the general reader, whole: the recording is the same."""
    import struct

    from tvc_estimator.recording import mcap_stream
    write_bag(tmp_path / "bag", _samples(500))
    expected = read_bag(tmp_path / "bag")
    mcap = next((tmp_path / "bag").glob("*.mcap"))
    if how == "magic":
        monkeypatch.setattr(mcap_stream, "MAGIC", b"not-mcap")
        probe = mcap
    else:
        channel = struct.pack("<HH", 1, 1) + struct.pack("<I", 3) + b"/tv" + \
            struct.pack("<I", 3) + b"cdr" + struct.pack("<I", 0)
        probe = tmp_path / "unchunked.mcap"
        probe.write_bytes(mcap_stream.MAGIC + struct.pack("<BQ", mcap_stream.OP_CHANNEL,
                                                          len(channel)) + channel
                          + struct.pack("<BQ", mcap_stream.OP_DATA_END, 4) + b"\0" * 4
                          + mcap_stream.MAGIC)
    with pytest.raises(mcap_stream.Unsupported):
        list(mcap_stream.iter_batches(probe, {"/tvc/resolver"}))
    got = read_bag(tmp_path / "bag")            # falls back to rosbags
    np.testing.assert_array_equal(got.signals["motor_current"][1],
                                  expected.signals["motor_current"][1])
