"""The messages of an MCAP bag file, chunk by chunk, without a Python object per record
beyond the message's bytes (issue 13, item 2).

rosbags' MCAP reader builds a file-like object per record and merges the chunks through a
heap: most of the time a recording takes to read. Bags that rosbag2 and this suite write
are simpler: uncompressed (or lz4/zstd-compressed) chunks in log-time order, schemas and
channels inside them. This reader walks such a file one chunk at a time (memory: one chunk)
and yields each topic's messages of a chunk at once (:class:`Batch`: their log times and
where their bytes sit), which :func:`~tvc_estimator.recording.bag.recording_from_messages`
decodes in one array operation when the topic's messages share a layout.

What it does not handle it says (:class:`Unsupported`: a file without its closing magic,
records outside chunks, chunks out of log-time order, an unknown compression, a record cut
short), and the caller
reads the file with rosbags instead, so a bag either reads through here whole or not at all.
A chunk whose data fail the CRC its header carries (a flipped bit; rosbags does not check)
is :class:`Damaged`: the caller refuses the bag rather than read it another way.

Format: https://mcap.dev/spec (records: opcode u8, length u64, body; little endian).
"""

from __future__ import annotations

import struct
import zlib
from dataclasses import dataclass
from pathlib import Path
from typing import BinaryIO, Dict, Iterator, List, Optional, Set, Tuple

import numpy as np

MAGIC = b"\x89MCAP0\r\n"
OP_SCHEMA, OP_CHANNEL, OP_MESSAGE, OP_CHUNK, OP_DATA_END = 0x03, 0x04, 0x05, 0x06, 0x0F

_U16 = struct.Struct("<H")
_U32 = struct.Struct("<I")
_U64 = struct.Struct("<Q")
_RECORD = struct.Struct("<BQ")
_MESSAGE = struct.Struct("<HIQQ")          # channel, sequence, log time, publish time
_CHUNK = struct.Struct("<QQQI")            # start, end, uncompressed size, crc


class Unsupported(Exception):
    """This file needs the general reader (the reason is the message)."""


class Damaged(Exception):
    """A chunk's data are not what its header says (its CRC, its size): the file is damaged,
    and no reader may take it as it is (the message says which chunk)."""


def _string(buf, off: int) -> Tuple[str, int]:
    (n,) = _U32.unpack_from(buf, off)
    return bytes(buf[off + 4:off + 4 + n]).decode("utf-8"), off + 4 + n


def _decompress(kind: str, data: bytes, size: int) -> bytes:
    if kind == "":
        return data
    try:
        if kind == "lz4":
            import lz4.frame  # optional: rosbag2's own compression choice
            return lz4.frame.decompress(data)
        if kind == "zstd":
            from backports import zstd  # optional (Python 3.14 has compression.zstd)
            return zstd.decompress(data)
    except ImportError:
        pass
    raise Unsupported(f"chunk compression {kind!r}")


def _chunks(fh: BinaryIO, size: int) -> List[Tuple[int, int, int, int]]:
    """(offset of the body, body length, start ns, end ns) of every chunk, from their
    headers alone; Unsupported if their times overlap out of order."""
    out = []
    off = len(MAGIC)
    prev_end = -1
    while off + 9 <= size:
        fh.seek(off)
        op, length = _RECORD.unpack(fh.read(9))
        if off + 9 + length > size:
            raise Unsupported(f"a record at byte {off} runs past the end of the file")
        if op == OP_DATA_END:
            break
        if op in (OP_SCHEMA, OP_CHANNEL, OP_MESSAGE):
            # an unchunked file (the spec allows it): read whole by the general reader,
            # never as an empty recording
            raise Unsupported("records outside chunks")
        if op == OP_CHUNK:
            start, end, _, _ = _CHUNK.unpack(fh.read(_CHUNK.size))
            if start < prev_end:
                raise Unsupported("chunks are not in log-time order")
            prev_end = max(prev_end, end)
            out.append((off + 9, length, start, end))
        off += 9 + length
    return out


@dataclass
class Batch:
    """One topic's messages in one chunk, in log-time order: their log times, and where
    their CDR bytes sit in the chunk's records (``buf[offsets[i]:offsets[i] + lengths[i]]``)."""

    topic: str
    msgtype: str
    log_ns: np.ndarray
    buf: bytes
    offsets: np.ndarray
    lengths: np.ndarray

    def messages(self) -> Iterator[Tuple[str, str, int, memoryview]]:
        """The batch as single messages (``RawMessage``)."""
        view = memoryview(self.buf)
        for t, o, n in zip(self.log_ns.tolist(), self.offsets.tolist(), self.lengths.tolist()):
            yield self.topic, self.msgtype, t, view[o:o + n]


def iter_batches(path: Path, topics: Set[str]) -> Iterator[Batch]:
    """The messages on ``topics`` in the MCAP file ``path``, one :class:`Batch` per topic
    per chunk, chunks in log-time order.

    Raises :class:`Unsupported` for a file it cannot read whole (before the first batch for
    what the chunk headers show; the caller discards what it read and falls back to
    rosbags), :class:`OSError` if it cannot be read."""
    path = Path(path)
    size = path.stat().st_size
    with open(path, "rb") as fh:
        if fh.read(len(MAGIC)) != MAGIC:
            raise Unsupported("not an MCAP file")
        fh.seek(max(size - len(MAGIC), 0))
        if fh.read(len(MAGIC)) != MAGIC:
            # cut short (a recorder killed mid-run): the general reader says so
            raise Unsupported("no closing magic")
        chunks = _chunks(fh, size)
        schemas: Dict[int, str] = {}
        channels: Dict[int, Tuple[str, Optional[str]]] = {}
        for body_off, length, _, _ in chunks:
            fh.seek(body_off)
            body = fh.read(length)
            _, _, usize, crc = _CHUNK.unpack_from(body, 0)
            off = _CHUNK.size
            kind, off = _string(body, off)
            (rlen,) = _U64.unpack_from(body, off)
            off += 8
            records = _decompress(kind, body[off:off + rlen], usize)
            del body
            # the CRC of the uncompressed records, where the writer set one (0: none); zlib's
            # crc32 runs at GB/s, a fraction of the decoding's time
            if len(records) != usize or (crc and zlib.crc32(records) != crc):
                what = "fails its CRC" if len(records) == usize else \
                    f"holds {len(records)} bytes, its header says {usize}"
                raise Damaged(f"the chunk at byte {body_off - 9} {what}")
            found: Dict[int, List[Tuple[int, int, int]]] = {}
            o, n = 0, len(records)
            while o + 9 <= n:
                op, ln = _RECORD.unpack_from(records, o)
                b = o + 9
                if b + ln > n:
                    raise Unsupported("a record in a chunk is cut short")
                if op == OP_MESSAGE:
                    ch, _, log_ns, _ = _MESSAGE.unpack_from(records, b)
                    c = channels.get(ch)
                    if c is None:
                        raise Unsupported(f"a message on channel {ch} before its channel")
                    if c[0] in topics:
                        found.setdefault(ch, []).append(
                            (log_ns, b + _MESSAGE.size, ln - _MESSAGE.size))
                elif op == OP_CHANNEL:
                    (cid,) = _U16.unpack_from(records, b)
                    (sid,) = _U16.unpack_from(records, b + 2)
                    topic, q = _string(records, b + 4)
                    encoding, _ = _string(records, q)
                    if encoding != "cdr":
                        raise Unsupported(f"message encoding {encoding!r} on {topic}")
                    channels[cid] = (topic, schemas.get(sid))
                elif op == OP_SCHEMA:
                    (sid,) = _U16.unpack_from(records, b)
                    name, _ = _string(records, b + 2)
                    schemas[sid] = name
                o = b + ln
            for ch, rows in found.items():
                a = np.asarray(rows, dtype=np.int64)
                # rosbag2 writes in log-time order; a stable sort keeps re-sent samples in
                # the order received
                order = np.argsort(a[:, 0], kind="stable")
                a = a[order]
                topic, name = channels[ch]
                yield Batch(topic, _msgtype(name, topic), a[:, 0], records, a[:, 1], a[:, 2])


def _msgtype(name: Optional[str], topic: str) -> str:
    if not name:
        raise Unsupported(f"no schema for {topic}")
    return name
