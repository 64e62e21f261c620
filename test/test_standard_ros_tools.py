"""The suite's bags as the standard ROS 2 tools read them.

1. Every message of every topic decodes with the ``mcap`` library's own ROS 2 decoder
   (``mcap-ros2-support``, which shares no code with ``rosbags`` or ``tvc_common.cdr``), and
   the signals taken from those decoded messages by the contract's field paths, one sample
   per stamp (the first received), equal what our reader (``read_bag``) returns, to the bit;
   the JSON topics' payloads equal its events.
2. ``metadata.yaml`` is what rosbag2 Jazzy writes (version 9; rosbag2_storage's yaml.hpp
   and qos.cpp): its fields in its order, ``ros_distro: jazzy``, counts and times equal to
   the MCAP file's messages, the contract's QoS with the policies by name, and each type's
   ``type_description_hash`` equal to the one the installed Jazzy interface packages ship
   (``share/<package>/msg/<Type>.json``).

Both on a bag written by ``write_bag`` (the recorder's BagWriter) and on one recorded live
by the recorder node (marked ``ros``).
"""

from __future__ import annotations

import json
import math
import sys
import xml.etree.ElementTree as ET
from pathlib import Path

import numpy as np
import pytest
import yaml
from mcap.reader import make_reader
from mcap_ros2.decoder import DecoderFactory

from tvc_common.contract import DEFAULT_MAPPING, EVENT_TOPICS, QOS_PROFILES, TOPICS
from tvc_estimator.recording.bag import read_bag, write_bag
from tvc_estimator.ros.runner import LockstepRun

from conftest import PARAMS_FILE

ROOT = Path(__file__).resolve().parents[1]
#: rosbag2 Jazzy's metadata.yaml, as its yaml.hpp and qos.cpp write it (version 9)
JAZZY_KEYS = ["version", "storage_identifier", "duration", "starting_time", "message_count",
              "topics_with_message_count", "compression_format", "compression_mode",
              "relative_file_paths", "files", "custom_data", "ros_distro"]
JAZZY_TOPIC_KEYS = ["topic_metadata", "message_count"]
JAZZY_TOPIC_METADATA_KEYS = ["name", "type", "serialization_format", "offered_qos_profiles",
                             "type_description_hash"]
JAZZY_QOS_KEYS = ["history", "depth", "reliability", "durability", "deadline", "lifespan",
                  "liveliness", "liveliness_lease_duration", "avoid_ros_namespace_conventions"]
JAZZY_FILE_KEYS = ["path", "starting_time", "duration", "message_count"]
#: RMW_DURATION_INFINITE as rosbag2 writes it
INFINITE = {"sec": 9223372036, "nsec": 854775807}


def _field(msg, path):
    """A contract field path (``position[0]``, ``wrench.force.x``) on a decoded message."""
    obj = msg
    for part in path.split("."):
        name, _, index = part.partition("[")
        obj = getattr(obj, name)
        if index:
            k = int(index.rstrip("]"))
            if k >= len(obj):
                return math.nan
            obj = obj[k]
    return float(obj)


def _decoded(bag: Path):
    """(topic, type, log time ns, decoded message) of every message, in file order."""
    mcap = bag / yaml.safe_load((bag / "metadata.yaml").read_text())[
        "rosbag2_bagfile_information"]["relative_file_paths"][0]
    with open(mcap, "rb") as fh:
        reader = make_reader(fh, decoder_factories=[DecoderFactory()])
        return [(ch.topic, schema.name, msg.log_time, dec)
                for schema, ch, msg, dec in reader.iter_decoded_messages(log_time_order=False)]


def _check_decoded_equals_reader(bag: Path):
    messages = _decoded(bag)
    rec = read_bag(bag)
    assert {t for t, *_ in messages} <= set(TOPICS)
    for topic, msgtype, _, _ in messages:
        assert msgtype == TOPICS[topic].msgtype
    checked = 0
    for signal, (topic, path) in DEFAULT_MAPPING.items():
        first = {}
        for t, _, _, msg in messages:
            if t != topic:
                continue
            v = _field(msg, path)
            stamp = msg.header.stamp.sec * 10**9 + msg.header.stamp.nanosec
            if not math.isnan(v):
                first.setdefault(stamp, v)           # a re-sent sample: the first kept
        if not first:
            assert signal not in rec.signals
            continue
        stamps = np.array(sorted(first), dtype=np.int64)
        values = np.array([first[s] for s in stamps])
        np.testing.assert_array_equal(rec.stamps_ns[signal], stamps, err_msg=signal)
        np.testing.assert_array_equal(rec.signals[signal][1], values, err_msg=signal)
        checked += 1
    for topic in EVENT_TOPICS:
        payloads = [(log * 1e-9, json.loads(msg.data)) for t, _, log, msg in messages
                    if t == topic]
        assert payloads == rec.events.get(topic, []), topic
    clock = [msg.clock.sec * 10**9 + msg.clock.nanosec for t, _, _, msg in messages
             if t == "/clock"]
    assert clock and clock == sorted(clock)
    return messages, rec, checked


def _interface_hash(msgtype: str) -> str:
    """The type hash the installed Jazzy interface package ships for ``msgtype``."""
    pkg, kind, name = msgtype.split("/")
    path = Path(sys.prefix) / "share" / pkg / kind / f"{name}.json"
    doc = json.loads(path.read_text(encoding="utf-8"))
    return next(h["hash_string"] for h in doc["type_hashes"] if h["type_name"] == msgtype)


def _check_metadata(bag: Path, messages, description):
    doc = yaml.safe_load((bag / "metadata.yaml").read_text(encoding="utf-8"))
    assert list(doc) == ["rosbag2_bagfile_information"]
    info = doc["rosbag2_bagfile_information"]
    assert list(info) == JAZZY_KEYS
    assert info["version"] == 9
    assert info["storage_identifier"] == "mcap"
    assert info["compression_format"] == "" and info["compression_mode"] == ""
    assert info["ros_distro"] == "jazzy"
    logs = [log for _, _, log, _ in messages]
    assert info["message_count"] == len(messages)
    assert info["starting_time"] == {"nanoseconds_since_epoch": min(logs)}
    assert info["duration"] == {"nanoseconds": max(logs) - min(logs)}
    (name,) = info["relative_file_paths"]
    assert (bag / name).is_file() and name.endswith(".mcap")
    (file_info,) = info["files"]
    assert list(file_info) == JAZZY_FILE_KEYS
    assert file_info == {"path": name, "starting_time": info["starting_time"],
                         "duration": info["duration"], "message_count": len(messages)}
    counts = {}
    for topic, *_ in messages:
        counts[topic] = counts.get(topic, 0) + 1
    seen = {}
    for entry in info["topics_with_message_count"]:
        assert list(entry) == JAZZY_TOPIC_KEYS
        meta = entry["topic_metadata"]
        assert list(meta) == JAZZY_TOPIC_METADATA_KEYS
        spec = TOPICS[meta["name"]]
        assert meta["type"] == spec.msgtype
        assert meta["serialization_format"] == "cdr"
        assert meta["type_description_hash"] == _interface_hash(spec.msgtype)
        reliable, transient_local, depth = QOS_PROFILES[spec.qos]
        (qos,) = meta["offered_qos_profiles"]
        assert list(qos) == JAZZY_QOS_KEYS
        assert qos == {"history": "keep_last", "depth": depth,
                       "reliability": "reliable" if reliable else "best_effort",
                       "durability": "transient_local" if transient_local else "volatile",
                       "deadline": INFINITE, "lifespan": INFINITE, "liveliness": "automatic",
                       "liveliness_lease_duration": INFINITE,
                       "avoid_ros_namespace_conventions": False}
        for k in ("deadline", "lifespan", "liveliness_lease_duration"):
            assert list(qos[k]) == ["sec", "nsec"]
        seen[meta["name"]] = entry["message_count"]
    # every topic with messages is listed with its count; a topic subscribed to but silent
    # is listed with 0, as rosbag2 lists it
    assert {t: c for t, c in seen.items() if c} == counts
    assert all(counts.get(t, 0) == c for t, c in seen.items())
    assert json.loads(info["custom_data"]["tvc_description"]) == description


def _samples(n=400, period=2.5e-4, seed=14):
    """Every signal of the contract, distinct seeded values, a NaN (a dropped sample) in two
    of them, and a controller state that changes twice."""
    rng = np.random.default_rng(seed)
    t = np.arange(n) * period
    out = {"t": t}
    for name in DEFAULT_MAPPING:
        out[name] = rng.normal(size=n) * (1e-3 if "position" in name else 10.0)
    out["load_force"][7] = np.nan
    out["actuator_velocity"][11] = np.nan
    out["controller_mode"] = np.array(["position"] * (n // 2) + ["current"] * (n - n // 2))
    out["dff_enabled"] = np.arange(n) > n // 3
    return out


def test_written_bag_reads_the_same_with_the_mcap_ros2_decoder(tmp_path):
    desc = {"experiment": "resonance", "note": "mcap decoder check"}
    bag = write_bag(tmp_path / "bag", _samples(), desc)
    messages, rec, checked = _check_decoded_equals_reader(bag)
    assert checked == len(DEFAULT_MAPPING)           # every signal of the contract compared
    assert len(rec.signals["load_force"][0]) == 399  # the NaN is no sample, in both
    assert len(rec.events["/tvc/controller_state"]) == 3
    _check_metadata(bag, messages, desc)


def test_a_changed_value_is_seen(tmp_path, monkeypatch):
    """The comparison can fail: a reader that returned one value off would be caught."""
    bag = write_bag(tmp_path / "bag", _samples(n=50), {"experiment": "x"})
    real = read_bag

    def off_by_one_value(path, mapping=None):
        rec = real(path, mapping)
        t, v = rec.signals["motor_current"]
        v = v.copy()
        v[3] += 1e-12
        rec.signals["motor_current"] = (t, v)
        return rec
    monkeypatch.setattr(sys.modules[__name__], "read_bag", off_by_one_value)
    with pytest.raises(AssertionError, match="motor_current"):
        _check_decoded_equals_reader(bag)


@pytest.mark.ros
def test_recorded_bag_reads_the_same_and_its_metadata_is_jazzys(ros_env):
    desc = {"experiment": "hold", "note": "recorded for the standard-tools check"}
    bag = ros_env.tmp / "recorded"
    run = LockstepRun(PARAMS_FILE, 0.05, bag=bag, description=desc, group=ros_env.group,
                      work_dir=ros_env.tmp / "run", timeout=60)
    run.start().wait()
    messages, rec, checked = _check_decoded_equals_reader(bag)
    assert checked >= 8
    assert len(rec.signals["actuator_position"][0]) == 201      # samples 0..200 of 0.05 s
    recorded = json.loads(yaml.safe_load((bag / "metadata.yaml").read_text())[
        "rosbag2_bagfile_information"]["custom_data"]["tvc_description"])
    assert {k: recorded[k] for k in desc} == desc
    _check_metadata(bag, messages, recorded)


# ------------------------------------------------------------------------------------------
# 3. The Foxglove and PlotJuggler layouts (docs/layouts/): every path they name is the
#    contract's, and resolves to a value on a decoded message of a bag we write
# ------------------------------------------------------------------------------------------

LAYOUTS = ROOT / "docs" / "layouts"
#: the signals the layouts must plot (issue 14): position, load, current, voltage, hammer
PLOTTED = {"actuator_position", "pendulum_position", "load_force", "motor_current",
           "motor_voltage", "hammer_force", "current_command", "dff_term"}
CONTRACT_FIELDS = {(topic, path): signal for signal, (topic, path) in DEFAULT_MAPPING.items()}


@pytest.fixture(scope="module")
def decoded_by_topic(tmp_path_factory):
    bag = write_bag(tmp_path_factory.mktemp("layouts") / "bag", _samples(n=20),
                    {"experiment": "layouts"})
    first = {}
    for topic, _, _, msg in _decoded(bag):
        first.setdefault(topic, msg)
    return first


def _foxglove_paths(doc):
    """(panel kind, message path) of every panel of a Foxglove layout."""
    for panel_id, cfg in doc["configById"].items():
        kind = panel_id.split("!")[0]
        for p in cfg.get("paths", []):
            yield kind, p["value"]
        if "topicPath" in cfg:
            yield kind, cfg["topicPath"]


def _layout_ids(node):
    if isinstance(node, str):
        return {node}
    return _layout_ids(node["first"]) | _layout_ids(node["second"])


def test_foxglove_layout_paths_are_the_contracts(decoded_by_topic):
    doc = json.loads((LAYOUTS / "foxglove-tvc.json").read_text(encoding="utf-8"))
    assert _layout_ids(doc["layout"]) == set(doc["configById"])     # every panel is placed
    plotted = set()
    for kind, path in _foxglove_paths(doc):
        topic, _, field = path.partition(".")       # Foxglove: /topic.field.sub[0]
        assert topic in TOPICS, f"{path}: {topic} is not a topic of the contract"
        msg = decoded_by_topic[topic]
        if kind == "Plot":
            assert (topic, field) in CONTRACT_FIELDS, f"{path}: not a signal of the contract"
            plotted.add(CONTRACT_FIELDS[(topic, field)])
            assert math.isfinite(_field(msg, field))
        else:                                       # the JSON topics: their text
            assert field == "data" and isinstance(msg.data, str) and msg.data.startswith("{")
    assert PLOTTED <= plotted, f"not plotted: {sorted(PLOTTED - plotted)}"


def _plotjuggler_series(name, decoded_by_topic):
    """A PlotJuggler series name -> (topic, the contract's field path): its parser names a
    field topic/field/sub, a JointState's values topic/<joint name>/position."""
    topic = max((t for t in TOPICS if name.startswith(t + "/")), key=len, default=None)
    assert topic is not None, f"{name}: no topic of the contract"
    rest = name[len(topic) + 1:].split("/")
    if TOPICS[topic].msgtype == "sensor_msgs/msg/JointState":
        joint, field = rest
        names = list(decoded_by_topic[topic].name)
        assert joint in names, f"{name}: joint {joint!r}, the bag's are {names}"
        return topic, f"{field}[{names.index(joint)}]"
    return topic, ".".join(rest)


def test_plotjuggler_layout_curves_are_the_contracts(decoded_by_topic):
    root = ET.parse(LAYOUTS / "plotjuggler-tvc.xml").getroot()
    curves = [c.get("name") for c in root.iter("curve")]
    assert curves
    plotted = set()
    for name in curves:
        topic, field = _plotjuggler_series(name, decoded_by_topic)
        assert (topic, field) in CONTRACT_FIELDS, f"{name}: not a signal of the contract"
        assert math.isfinite(_field(decoded_by_topic[topic], field))
        plotted.add(CONTRACT_FIELDS[(topic, field)])
    assert PLOTTED <= plotted, f"not plotted: {sorted(PLOTTED - plotted)}"
    for splitter in root.iter("DockSplitter"):
        assert int(splitter.get("count")) == len(list(splitter))


def test_a_renamed_topic_fails_the_layout_check(decoded_by_topic):
    with pytest.raises(AssertionError, match="no topic of the contract"):
        _plotjuggler_series("/tvc/loadcell/wrench/force/x", decoded_by_topic)
    with pytest.raises(AssertionError, match="joint 'pendulum'"):
        _plotjuggler_series("/tvc/resolver/pendulum/position", decoded_by_topic)
