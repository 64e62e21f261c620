"""CDR (the ROS 2 wire format) of the contract's fixed-layout messages, for the hot loop.

The per-step messages are encoded and decoded here with :mod:`struct`, without building a
message object: a test checks every encoder and decoder bit for bit against
``rclpy.serialization``. Everything else uses rclpy or the rosbags typestore.
"""

from __future__ import annotations

import struct
from typing import Union

__all__ = ["stamp_ns"]


def stamp_ns(raw: Union[bytes, memoryview]) -> int:
    """``header.stamp`` (or ``Clock.clock``) of a CDR message, in ns, without decoding it.

    Both are the first field after the 4-byte encapsulation header: int32 sec, uint32 nanosec.
    """
    fmt = "<iI" if raw[1] == 1 else ">iI"
    sec, nsec = struct.unpack_from(fmt, raw, 4)
    return sec * 1_000_000_000 + nsec
