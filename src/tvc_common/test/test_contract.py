"""The topic contract is consistent with itself (pure: no rclpy)."""

from __future__ import annotations

from tvc_common import contract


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
