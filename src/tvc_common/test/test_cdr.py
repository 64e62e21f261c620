"""The hot-loop CDR codec against rclpy.serialization, bit for bit (ROS: needs rclpy)."""

from __future__ import annotations

import math
import struct

import pytest

serialization = pytest.importorskip("rclpy.serialization", reason="needs rclpy (ROS 2 wheels)")
from geometry_msgs.msg import Vector3Stamped, WrenchStamped  # noqa: E402
from rosgraph_msgs.msg import Clock  # noqa: E402
from sensor_msgs.msg import JointState  # noqa: E402
from std_msgs.msg import String  # noqa: E402

from tvc_common import cdr  # noqa: E402

pytestmark = pytest.mark.ros

STAMPS = [0, 1, 999_999_999, 1_000_000_000, 12_345_678_901_234]


def same_cdr(ours: bytes, msg) -> bool:
    """``ours`` is rclpy's serialization of ``msg`` byte for byte, except padding: rclpy leaves
    alignment padding uninitialised and may return a few uninitialised bytes past the end of
    the message (its buffer's size estimate); ours are zeros, and ours may end in up to 3 zero
    bytes (whole 4-byte words, as Fast DDS sends). rclpy must decode ours to ``msg``."""
    want = serialization.serialize_message(msg)
    if len(ours) > len(want) + 3 or any(ours[len(want):]):
        return False
    if any(o != w and o != 0 for o, w in zip(ours, want)):
        return False
    return serialization.deserialize_message(ours, type(msg)) == msg


def _stamp(msg, ns):
    msg.header.stamp.sec, msg.header.stamp.nanosec = divmod(ns, 1_000_000_000)
    return msg


@pytest.mark.parametrize("ns", STAMPS)
def test_resolver_is_rclpys_joint_state(ns):
    msg = _stamp(JointState(name=["actuator"], position=[0.0123], velocity=[-4.5e-3]), ns)
    want = serialization.serialize_message(msg)
    assert same_cdr(cdr.encode_resolver(*divmod(ns, 1_000_000_000), 0.0123, -4.5e-3), msg)
    assert cdr.decode_joint_state(want, "actuator") == (ns, 0.0123, -4.5e-3)


@pytest.mark.parametrize("ns", STAMPS)
def test_string_pot_is_rclpys_joint_state(ns):
    msg = _stamp(JointState(name=["pendulum"], position=[-0.002]), ns)
    want = serialization.serialize_message(msg)
    assert same_cdr(cdr.encode_string_pot(*divmod(ns, 1_000_000_000), -0.002), msg)
    stamp, x, v = cdr.decode_joint_state(want, "pendulum")
    assert (stamp, x) == (ns, -0.002) and math.isnan(v)


def test_joint_state_decoder_picks_the_named_joint_of_a_foreign_message():
    msg = _stamp(JointState(name=["other", "actuator"], position=[1.0, 2.0],
                            velocity=[3.0, 4.0]), 5)
    msg.header.frame_id = "rig_base_link"
    raw = serialization.serialize_message(msg)
    assert cdr.decode_joint_state(raw, "actuator") == (5, 2.0, 4.0)
    stamp, x, v = cdr.decode_joint_state(raw, "absent")
    assert stamp == 5 and math.isnan(x) and math.isnan(v)


@pytest.mark.parametrize("ns", STAMPS)
def test_vector3_stamped_is_rclpys(ns):
    msg = _stamp(Vector3Stamped(), ns)
    msg.vector.x, msg.vector.y, msg.vector.z = 1.5, -2.25, 3e-9
    want = serialization.serialize_message(msg)
    assert same_cdr(cdr.encode_vector3_stamped(ns, 1.5, -2.25, 3e-9), msg)
    assert cdr.decode_first_vector(want) == (ns, 1.5, -2.25, 3e-9)


@pytest.mark.parametrize("frame", ["", "a", "load_cell_frame"])
def test_first_vector_decoder_reads_foreign_frame_ids(frame):
    msg = _stamp(WrenchStamped(), 77)
    msg.header.frame_id = frame
    msg.wrench.force.x, msg.wrench.force.y = -1234.5, 6.0
    raw = serialization.serialize_message(msg)
    assert cdr.decode_first_vector(raw) == (77, -1234.5, 6.0, 0.0)
    assert cdr.stamp_ns(raw) == 77


@pytest.mark.parametrize("ns", STAMPS)
def test_wrench_force_is_rclpys(ns):
    msg = _stamp(WrenchStamped(), ns)
    msg.wrench.force.x = 2170.25
    assert same_cdr(cdr.encode_wrench_force(*divmod(ns, 1_000_000_000), 2170.25), msg)


@pytest.mark.parametrize("ns", STAMPS)
def test_clock_is_rclpys(ns):
    msg = Clock()
    msg.clock.sec, msg.clock.nanosec = divmod(ns, 1_000_000_000)
    want = serialization.serialize_message(msg)
    assert cdr.encode_clock(ns) == want       # no padding in a Clock: exactly rclpy's bytes
    assert cdr.stamp_ns(want) == ns


@pytest.mark.parametrize("text", ["", "a", "ab", "abc", "abcd", '{"experiment": "friction"}',
                                  "température"])
def test_string_is_rclpys(text):
    want = serialization.serialize_message(String(data=text))
    assert cdr.encode_string(text) == want     # no padding in a String: exactly rclpy's
    assert cdr.decode_string(want) == text


def test_string_json_and_what_is_not_a_string():
    assert cdr.string_json(cdr.encode_string('{"a": 1}')) == {"a": 1}
    assert cdr.string_json(cdr.encode_string("not json")) is None
    assert cdr.decode_string(b"\x00\x01\x00\x00" + struct.pack("<I", 1000) + b"ab") is None
    assert cdr.decode_string(b"\x00\x01") is None


def test_truncated_sensor_messages_raise_struct_error():
    raw = cdr.encode_vector3_stamped(1, 1.0)
    with pytest.raises(struct.error):
        cdr.decode_first_vector(raw[:20])
    raw = cdr.encode_resolver(0, 1, 0.1, 0.2)
    with pytest.raises((struct.error, IndexError)):
        cdr.decode_joint_state(raw[:30], "actuator")


def test_same_cdr_is_a_check_that_can_fail():
    msg = _stamp(Vector3Stamped(), 3)
    msg.vector.x = 1.0
    assert not same_cdr(cdr.encode_vector3_stamped(3, 1.0 + 2**-40), msg)   # last bits
    assert not same_cdr(cdr.encode_vector3_stamped(4, 1.0), msg)            # stamp
    assert not same_cdr(cdr.encode_vector3_stamped(3, 1.0) + b"\x00" * 4, msg)  # length


@pytest.mark.parametrize("kind", [bytes, bytearray, memoryview])
def test_decoders_take_any_buffer(kind):
    """What a raw subscription or a bag reader hands over: bytes, bytearray or memoryview."""
    ns = 1_234_567_890_123
    sec, nsec = divmod(ns, 1_000_000_000)
    assert cdr.decode_joint_state(kind(cdr.encode_resolver(sec, nsec, 1.0, 2.0)),
                                  "actuator") == (ns, 1.0, 2.0)
    assert cdr.decode_first_vector(kind(cdr.encode_vector3_stamped(ns, 3.0, 4.0))) == \
        (ns, 3.0, 4.0, 0.0)
    assert cdr.stamp_ns(kind(cdr.encode_clock(ns))) == ns


@pytest.mark.parametrize("frame", ["", "a", "tvc-0123abcd", "tvc-0123abcd4567"])
def test_frame_encoders_are_rclpys_with_the_run_id(frame):
    """Every stamped encoder with a run id as frame_id (lengths 0..16: each alignment case of
    what follows the string), and the frame_id readers on rclpy's bytes."""
    enc = cdr.FrameEncoders(frame)
    ns = 12_345_678_901_234
    sec, nsec = divmod(ns, 1_000_000_000)
    js = _stamp(JointState(name=["actuator"], position=[0.0123], velocity=[-4.5e-3]), ns)
    sp = _stamp(JointState(name=["pendulum"], position=[-0.002]), ns)
    v3 = _stamp(Vector3Stamped(), ns)
    v3.vector.x, v3.vector.y = 1.5, -2.25
    wr = _stamp(WrenchStamped(), ns)
    wr.wrench.force.x = 2170.25
    for msg in (js, sp, v3, wr):
        msg.header.frame_id = frame
    assert same_cdr(enc.resolver(sec, nsec, 0.0123, -4.5e-3), js)
    assert same_cdr(enc.string_pot(sec, nsec, -0.002), sp)
    assert same_cdr(enc.vector3_stamped(ns, 1.5, -2.25), v3)
    assert same_cdr(enc.wrench_force(sec, nsec, 2170.25), wr)
    for msg in (js, sp, v3, wr):
        raw = serialization.serialize_message(msg)
        assert cdr.frame_id(raw) == frame
        assert cdr.frame_id_is(raw, frame.encode())
        assert not cdr.frame_id_is(raw, (frame + "x").encode())
        assert not cdr.frame_id_is(raw, frame[:-1].encode()) or not frame
    assert not cdr.frame_id_is(b"\x00\x01\x00\x00", b"")       # truncated: not the run's
