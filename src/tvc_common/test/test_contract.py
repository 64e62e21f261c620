"""tvc_common.contract: the topic contract is consistent with itself."""

from __future__ import annotations

import re

from tvc_common import contract
from tvc_common.contract import (
    DEFAULT_MAPPING,
    DESCRIPTION_TOPIC,
    EVENT_TOPICS,
    QOS_PROFILES,
    SIGNAL_UNITS,
    TOPICS,
)
from tvc_common.trace import TRACE_SIGNALS

FIELD_PATH = re.compile(r"^[a-z_]+(\[[a-z0-9_]+\])?(\.[a-z_]+(\[[a-z0-9_]+\])?)*$")


def test_every_signal_topic_is_a_stamped_topic_of_the_contract():
    for signal, (topic, path) in DEFAULT_MAPPING.items():
        assert topic in TOPICS, (signal, topic)
        assert TOPICS[topic].stamped, (signal, topic)       # signals are matched by stamp
        assert FIELD_PATH.match(path), (signal, path)


def test_every_qos_name_is_a_profile():
    for topic, spec in TOPICS.items():
        assert spec.qos in QOS_PROFILES, (topic, spec.qos)
    for name, (reliable, transient_local, depth) in QOS_PROFILES.items():
        assert isinstance(reliable, bool) and isinstance(transient_local, bool), name
        assert isinstance(depth, int) and depth >= 1, name


def test_topics_are_keyed_by_their_own_name_and_typed():
    for topic, spec in TOPICS.items():
        assert spec.topic == topic
        assert topic.startswith("/")
        assert re.match(r"^[a-z_]+_msgs/msg/[A-Z][A-Za-z0-9]*$", spec.msgtype), spec.msgtype


def test_every_signal_has_a_unit_and_every_trace_signal_a_topic():
    assert set(SIGNAL_UNITS) == set(DEFAULT_MAPPING)
    assert set(TRACE_SIGNALS) <= set(DEFAULT_MAPPING)
    assert all(SIGNAL_UNITS.values())


def test_event_topics_are_json_strings_of_the_contract():
    assert DESCRIPTION_TOPIC in EVENT_TOPICS
    for topic in EVENT_TOPICS:
        assert topic in TOPICS, topic
        assert TOPICS[topic].msgtype == "std_msgs/msg/String" and not TOPICS[topic].stamped


def test_the_lockstep_samples_are_kept_for_a_whole_run():
    """Every per-step sample topic keeps 10000 samples (2.5 s at 4 kHz) reliably."""
    for topic in {t for t, _ in DEFAULT_MAPPING.values()}:
        assert TOPICS[topic].qos == "lockstep", topic
    assert QOS_PROFILES["lockstep"] == (True, True, 10000)


def test_all_names_exist():
    for name in contract.__all__:
        assert hasattr(contract, name), name

def test_every_topic_names_a_profile_and_every_signal_a_topic():
    for spec in contract.TOPICS.values():
        assert spec.qos in contract.QOS_PROFILES, spec
    for signal, (topic, _) in contract.SIGNAL_TOPICS.items():
        assert topic in contract.TOPICS, signal
    assert set(contract.SIGNAL_UNITS) == set(contract.SIGNAL_TOPICS)


def test_the_topics_named_by_role_are_the_contracts():
    roles = {contract.CLOCK_TOPIC: "tvc_plant_sim",
             contract.CONTROLLER_STATE_TOPIC: "tvc_controller",
             contract.PROFILE_TOPIC: "user", contract.DESCRIPTION_TOPIC: "user",
             contract.HAMMER_REQUEST_TOPIC: "user", contract.RIG_CONFIG_TOPIC: "user"}
    for topic, publisher in roles.items():
        assert contract.TOPICS[topic].publisher == publisher, topic
    # the role topics and the signal topics together are the whole contract
    signal_topics = {topic for topic, _ in contract.SIGNAL_TOPICS.values()}
    assert signal_topics | set(roles) == set(contract.TOPICS)


def test_the_nodes_readers_are_volatile_and_the_writers_transient_local():
    assert contract.QOS_PROFILES["node_reader"] == (True, False, 1000)
    for spec in contract.TOPICS.values():
        if spec.qos == "lockstep":
            assert contract.QOS_PROFILES[spec.qos][1], spec


def test_the_status_topic_is_the_ros_conventions_and_not_run_data():
    """/diagnostics: DiagnosticArray, reliable and volatile like diagnostic_updater's; kept out
    of TOPICS, the run's topics that the recorder, the estimator and replay take."""
    spec = contract.STATUS_TOPICS[contract.DIAGNOSTICS_TOPIC]
    assert spec.topic == contract.DIAGNOSTICS_TOPIC == "/diagnostics"
    assert spec.msgtype == "diagnostic_msgs/msg/DiagnosticArray"
    reliable, transient_local, depth = contract.QOS_PROFILES[spec.qos]
    assert reliable and not transient_local and depth >= 2
    assert not set(contract.STATUS_TOPICS) & set(contract.TOPICS)
    assert contract.DIAGNOSTICS_TOPIC not in {t for t, _ in contract.SIGNAL_TOPICS.values()}
