"""recording_configuration: the rig configuration read from a recording's description."""

import pytest

from tvc_estimator.experiments.protocols import (
    decrement_protocol,
    spring_braced_protocol,
    verification_protocols,
)
from tvc_estimator.recording.configuration import configuration_line, recording_configuration


def test_the_protocols_descriptions_say_their_configuration():
    c = recording_configuration(decrement_protocol().describe())
    assert (c.rig, c.attachment, c.dff) == ("pendulum", "detached", False)
    assert c.line() == ("configuration from the recording: pendulum rig (not stated: default), "
                        "detached, DFF off (not stated: default)")
    assert recording_configuration(spring_braced_protocol().describe()).attachment == "braced"
    on = [recording_configuration(p.describe()).dff for p in verification_protocols()]
    assert True in on and False in on


def test_in_process_and_imported_descriptions():
    c = recording_configuration({"plant": {"rig": "pendulum", "attachment": "attached"},
                                 "controller": {"dff_enabled": True}})
    assert c.line() == "configuration from the recording: pendulum rig, attached, DFF on"
    # the run's own override wins over the full plant section
    c = recording_configuration({"rig": {"attachment": "braced"},
                                 "plant": {"attachment": "attached"}})
    assert c.attachment == "braced" and c.overrides() == {"rig": "pendulum",
                                                          "attachment": "braced"}
    c = recording_configuration({"rig": "rigid"})
    assert c.rig == "rigid" and "attach" not in c.line()
    assert recording_configuration(None).stated == ()
    # bench.reference_rig's descriptions state the DFF at the top level
    assert recording_configuration({"dff": True, "rig": {"attachment": "attached"}}).dff


def test_an_unknown_configuration_is_one_line():
    with pytest.raises(ValueError, match="attachment 'clamped'") as info:
        recording_configuration({"rig": {"attachment": "clamped"}})
    assert "\n" not in str(info.value)


def test_configuration_line_never_raises():
    assert configuration_line({"rig": {"attachment": "clamped"}}).startswith(
        "configuration unknown: recording description: attachment 'clamped'")
