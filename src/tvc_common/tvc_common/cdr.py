"""CDR (the ROS 2 wire format, XCDR1) of the contract's fixed-layout messages, for the hot loop.

The per-step messages of the lockstep (resolver, string pot, load cell, motor current, hammer,
clock, the controller's commands) are encoded and decoded here with :mod:`struct`, without
building a message object per sample: at 4-5 kHz a Python message object per topic per step
is most of a step's cost. ``src/tvc_common/test/test_cdr.py`` checks every encoder and decoder
bit for bit against ``rclpy.serialization`` (except the alignment padding, which rclpy leaves
uninitialised and we write as zeros). Everything else (latched JSON strings, bags)
goes through rclpy or the rosbags typestore by their public APIs.

An encoded message starts with the 4-byte encapsulation header (``00 01 00 00``: CDR, little
endian); alignment is counted from the byte after it, and the body is padded to whole 4-byte
words as Fast DDS sends it.
"""

from __future__ import annotations

import json
import math
import struct
from typing import Any, Callable, Dict, List, Optional, Sequence, Tuple, Union

__all__ = [
    "Layout", "stamp_ns", "encode_resolver", "encode_string_pot", "encode_vector3_stamped",
    "encode_wrench_force", "encode_clock", "encode_string", "decode_joint_state",
    "decode_first_vector", "decode_joint_state_arrays", "joint_state_layout",
    "first_vector_layout", "decode_string", "string_json",
    "NS_PER_S", "FrameEncoders", "frame_id_is", "frame_id",
]

NS_PER_S = 1_000_000_000
ENCAPSULATION_LE = b"\x00\x01\x00\x00"

Raw = Union[bytes, bytearray, memoryview]


class Layout:
    """A :class:`struct.Struct` for a message whose shape is fixed.

    The variable fields are named slots filled at pack time; strings and sequence lengths are
    constants of the layout. Build one with the field methods in message order, then
    :meth:`encoder` gives a function of the slots.
    """

    def __init__(self) -> None:
        self.fmt = "<4s"
        self.off = 0                     # offset in the body: the CDR alignment origin
        self.args: List[Any] = [ENCAPSULATION_LE]
        self.slots: Dict[str, int] = {}

    def _align(self, n: int) -> None:
        pad = (-self.off) % n
        if pad:
            self.fmt += f"{pad}x"
            self.off += pad

    def prim(self, code: str, value: Any = 0, slot: Optional[str] = None) -> "Layout":
        """A primitive of struct code ``code``: a constant ``value``, or the slot ``slot``."""
        size = struct.calcsize("<" + code)
        self._align(size)
        self.fmt += code
        self.off += size
        if slot is not None:
            self.slots[slot] = len(self.args)
        self.args.append(value)
        return self

    def string(self, text: str) -> "Layout":
        """A constant string (length prefix, UTF-8, NUL)."""
        data = text.encode() + b"\0"
        self.prim("I", len(data))
        self.fmt += f"{len(data)}s"
        self.off += len(data)
        self.args.append(data)
        return self

    def header(self, frame_id: str = "") -> "Layout":
        """std_msgs/Header with slots ``sec``, ``nsec`` and the constant ``frame_id``."""
        return self.prim("i", 0, "sec").prim("I", 0, "nsec").string(frame_id)

    def doubles(self, *slots: str) -> "Layout":
        """float64 fields, one slot each."""
        for s in slots:
            self.prim("d", 0.0, s)
        return self

    def sequence(self, slots: Sequence[str]) -> "Layout":
        """A float64 sequence of fixed length, one slot per element."""
        self.prim("I", len(slots))
        return self.doubles(*slots)

    def encoder(self, *slot_order: str) -> Callable[..., bytes]:
        """``encode(*values)`` filling the slots in ``slot_order``; the other slots keep the
        values the layout gave them."""
        pad = (-self.off) % 4            # whole 4-byte words, as Fast CDR sends them
        st = struct.Struct(self.fmt + (f"{pad}x" if pad else ""))
        given = {self.slots[s]: f"v{n}" for n, s in enumerate(slot_order)}
        params = ", ".join(f"v{n}" for n in range(len(slot_order)))
        args = ", ".join(given.get(i, f"c{i}") for i in range(len(self.args)))
        # Generated, as namedtuple and dataclasses do, so that a call is one struct.pack
        # with the constants in place: filling a copy of the argument list per call took 5x
        # as long (3 us against 0.6 us a message here), in a loop of several messages a step.
        namespace: Dict[str, Any] = {f"c{i}": a for i, a in enumerate(self.args)}
        namespace["pack"] = st.pack
        exec(f"def encode({params}):\n    return pack({args})", namespace)
        return namespace["encode"]


def _joint_state_encoder(joint: str, with_velocity: bool, frame_id: str = ""
                         ) -> Callable[..., bytes]:
    lay = Layout().header(frame_id)
    lay.prim("I", 1).string(joint)
    lay.sequence(["p"])
    lay.sequence(["v"] if with_velocity else [])
    lay.sequence([])                   # effort
    return lay.encoder("sec", "nsec", "p", "v") if with_velocity else \
        lay.encoder("sec", "nsec", "p")


#: sensor_msgs/JointState of joint ``actuator``: ``(sec, nsec, position, velocity)``.
encode_resolver = _joint_state_encoder("actuator", True)
#: sensor_msgs/JointState of joint ``pendulum``: ``(sec, nsec, position)``.
encode_string_pot = _joint_state_encoder("pendulum", False)
_enc_vector3 = Layout().header().doubles("x", "y", "z").encoder("sec", "nsec", "x", "y", "z")
#: geometry_msgs/WrenchStamped with only ``force.x`` set: ``(sec, nsec, force_x)``.
encode_wrench_force = Layout().header().doubles("fx", "fy", "fz", "tx", "ty", "tz").encoder(
    "sec", "nsec", "fx")
_enc_clock = Layout().prim("i", 0, "sec").prim("I", 0, "nsec").encoder("sec", "nsec")


class FrameEncoders:
    """The stamped encoders of this module with ``header.frame_id`` = ``frame_id`` (a run's
    identity, :mod:`tvc_common.contract`): ``resolver(sec, nsec, p, v)``,
    ``string_pot(sec, nsec, p)``, ``wrench_force(sec, nsec, fx)``,
    ``vector3_stamped(stamp_ns, x, y=0, z=0)``. ``frame_id=""`` gives the module's own."""

    def __init__(self, frame_id: str = "") -> None:
        self.frame_id = frame_id
        self.resolver = _joint_state_encoder("actuator", True, frame_id)
        self.string_pot = _joint_state_encoder("pendulum", False, frame_id)
        self.wrench_force = Layout().header(frame_id).doubles(
            "fx", "fy", "fz", "tx", "ty", "tz").encoder("sec", "nsec", "fx")
        enc = Layout().header(frame_id).doubles("x", "y", "z").encoder("sec", "nsec", "x", "y",
                                                                         "z")

        def vector3_stamped(stamp: int, x: float, y: float = 0.0, z: float = 0.0) -> bytes:
            sec, nsec = divmod(stamp, NS_PER_S)
            return enc(sec, nsec, x, y, z)

        self.vector3_stamped = vector3_stamped


def frame_id_is(raw: Raw, expected: bytes) -> bool:
    """Whether the ``header.frame_id`` of a stamped CDR message is ``expected`` (UTF-8,
    without the NUL), without decoding the message; False on a truncated one."""
    try:
        (n,) = struct.unpack_from(_endian(raw) + "I", raw, 12)
    except (struct.error, IndexError):
        return False
    return n == len(expected) + 1 and raw[16:16 + n - 1] == expected


def _string_at(raw: Raw, off: int) -> Optional[str]:
    """The CDR string whose length sits at byte ``off`` of ``raw`` (without its NUL), None
    if it cannot be read."""
    try:
        (n,) = struct.unpack_from(_endian(raw) + "I", raw, off)
        if n < 1 or off + 4 + n > len(raw):
            return None
        return bytes(raw[off + 4:off + 3 + n]).decode("utf-8")
    except (struct.error, IndexError, UnicodeDecodeError):
        return None


def frame_id(raw: Raw) -> Optional[str]:
    """The ``header.frame_id`` of a stamped CDR message, None if it cannot be read."""
    return _string_at(raw, 12)


def encode_vector3_stamped(stamp: int, x: float, y: float = 0.0, z: float = 0.0) -> bytes:
    """geometry_msgs/Vector3Stamped at ``stamp`` ns with an empty frame_id."""
    sec, nsec = divmod(stamp, NS_PER_S)
    return _enc_vector3(sec, nsec, x, y, z)


def encode_clock(stamp: int) -> bytes:
    """rosgraph_msgs/Clock at ``stamp`` ns."""
    sec, nsec = divmod(stamp, NS_PER_S)
    return _enc_clock(sec, nsec)


def encode_string(text: str) -> bytes:
    """std_msgs/String."""
    data = text.encode("utf-8") + b"\x00"
    return ENCAPSULATION_LE + struct.pack("<I", len(data)) + data


def _endian(raw: Raw) -> str:
    return "<" if raw[1] == 1 else ">"


def stamp_ns(raw: Raw) -> int:
    """``header.stamp`` (or ``Clock.clock``) of a CDR message, in ns, without decoding it.

    Both are the first field after the 4-byte encapsulation header: int32 sec, uint32 nanosec.
    """
    sec, nsec = struct.unpack_from(_endian(raw) + "iI", raw, 4)
    return sec * NS_PER_S + nsec


def _header(raw: Raw) -> Tuple[str, int, int]:
    """(endianness prefix, stamp ns, body offset after the header)."""
    e = "<" if raw[1] == 1 else ">"      # _endian, inlined: this runs for every sample
    sec, nsec, n = struct.unpack_from(e + "iII", raw, 4)
    return e, sec * NS_PER_S + nsec, 12 + n


def decode_joint_state(raw: Raw, joint: str) -> Tuple[int, float, float]:
    """(stamp ns, position, velocity) of ``joint`` in a sensor_msgs/JointState.

    The only joint is taken if the names do not say; NaN where a value is absent. Raises
    :class:`struct.error` or :class:`IndexError` on a truncated message.
    """
    e, stamp, off = _header(raw)
    off += (-off) % 4
    (count,) = struct.unpack_from(e + "I", raw, 4 + off)
    off += 4
    names = []
    for _ in range(count):
        off += (-off) % 4
        (n,) = struct.unpack_from(e + "I", raw, 4 + off)
        names.append(str(raw[4 + off + 4: 4 + off + 3 + n], "utf-8", "replace"))
        off += 4 + n
    if joint in names:
        idx = names.index(joint)
    elif len(names) <= 1:
        idx = 0
    else:
        return stamp, math.nan, math.nan
    out = []
    for _ in range(2):                  # position, velocity
        off += (-off) % 4
        (n,) = struct.unpack_from(e + "I", raw, 4 + off)
        off += 4
        if n:
            off += (-off) % 8
        value = struct.unpack_from(e + "d", raw, 4 + off + 8 * idx)[0] if idx < n else math.nan
        out.append(value)
        off += 8 * n
    return stamp, out[0], out[1]


def decode_joint_state_arrays(raw: Raw) -> Tuple[int, List[str], Tuple[float, ...],
                                                 Tuple[float, ...]]:
    """(stamp ns, names, positions, velocities) of a sensor_msgs/JointState (its efforts
    are not read), from :func:`joint_state_layout`. Raises :class:`struct.error` or
    :class:`IndexError` on a truncated message."""
    names, pos, vel, _ = joint_state_layout(raw)
    e = _endian(raw)
    return (stamp_ns(raw), names, tuple(struct.unpack_from(e + "d", raw, o)[0] for o in pos),
            tuple(struct.unpack_from(e + "d", raw, o)[0] for o in vel))


def joint_state_layout(raw: Raw) -> Tuple[List[str], List[int], List[int],
                                          List[Tuple[int, int]]]:
    """Where a sensor_msgs/JointState's values sit in ``raw``: (names, byte offset of each
    position, of each velocity, and the byte ranges that fix the layout: the frame_id's and
    the names' lengths and bytes, the sequences' lengths; alignment padding excluded, as
    rclpy leaves it uninitialised). Messages whose layout bytes equal these have their
    values at the same offsets (a recording's messages of one topic, decoded at once)."""
    e, _, off = _header(raw)
    fixed = [(12, 16 + off - 12)]          # frame_id length and bytes (off: after them)
    off += (-off) % 4
    (count,) = struct.unpack_from(e + "I", raw, 4 + off)
    fixed.append((4 + off, 8 + off))
    off += 4
    names = []
    for _ in range(count):
        off += (-off) % 4
        (n,) = struct.unpack_from(e + "I", raw, 4 + off)
        names.append(str(raw[4 + off + 4: 4 + off + 3 + n], "utf-8", "replace"))
        fixed.append((4 + off, 4 + off + 4 + n))
        off += 4 + n
    offsets: List[List[int]] = []
    for _ in range(2):                  # position, velocity
        off += (-off) % 4
        (n,) = struct.unpack_from(e + "I", raw, 4 + off)
        fixed.append((4 + off, 8 + off))
        off += 4
        if n:
            off += (-off) % 8
        offsets.append([4 + off + 8 * i for i in range(n)])
        off += 8 * n
    return names, offsets[0], offsets[1], fixed


def first_vector_layout(raw: Raw) -> Tuple[int, List[Tuple[int, int]]]:
    """Where the first Vector3 after the header sits in ``raw`` (the byte offset of x; y
    and z follow), and the byte ranges that fix the layout (the frame_id's length and
    bytes); see :func:`joint_state_layout`."""
    _, _, off = _header(raw)
    fixed = [(12, 4 + off)]
    off += (-off) % 8
    return 4 + off, fixed


def decode_first_vector(raw: Raw) -> Tuple[int, float, float, float]:
    """(stamp ns, x, y, z) of the first Vector3 after the header: Vector3Stamped.vector,
    WrenchStamped.wrench.force. Raises :class:`struct.error` on a truncated message."""
    e, stamp, off = _header(raw)
    off += (-off) % 8
    x, y, z = struct.unpack_from(e + "3d", raw, 4 + off)
    return stamp, x, y, z


def decode_string(raw: Raw) -> Optional[str]:
    """The text of a std_msgs/String, or None if ``raw`` is not one."""
    return _string_at(raw, 4)


def string_json(raw: Raw) -> Any:
    """The JSON payload of a std_msgs/String, or None if it is not a String holding JSON."""
    text = decode_string(raw)
    if text is None:
        return None
    try:
        return json.loads(text)
    except ValueError:
        return None
