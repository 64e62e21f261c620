"""``tvc-bag-recover BAG``: make a bag whose writer was killed readable again.

A rosbag2 MCAP bag is only readable once its writer closed it: the ``.mcap`` file then ends
with a summary section and a footer, and ``metadata.yaml`` is written beside it. A writer
killed mid-run (SIGKILL, power loss) leaves the file without either, maybe with a truncated
last record, and no ``metadata.yaml``: ``rosbags`` (hence
:func:`~tvc_estimator.recording.bag.read_bag`) refuses it.

Recovery, without the ``mcap`` package (pure Python, ``rosbags`` for the output):

1. Scan the ``.mcap`` from its start, record by record (magic, then records of opcode (1 byte)
   + length (uint64 LE) + body): Schema (0x03), Channel (0x04) and Message (0x05) records at
   top level or inside Chunk records (0x06; uncompressed, zstd or lz4; CRC checked when
   set, every message decoded). Stop at the first record that is truncated or has an invalid
   opcode: everything before it is complete. A chunk is taken whole or not at all: one that
   fails its CRC or holds a message that does not decode (a flipped bit) is left out and
   the scan goes on after it (its length is intact), so a damaged chunk in the middle costs
   that chunk (a gap the reader flags), not the rest of the recording.
   A bag that opens as it is (metadata.yaml, summary) is scanned the same way first: only
   when every chunk is whole is there nothing to recover.
2. Re-write every readable message (raw CDR, same log time, same QoS) into a fresh bag at
   ``BAG.recovered`` with ``rosbags``' writer: its ``metadata.yaml`` counts what could be read
   and its ``custom_data`` says ``tvc_incomplete: "true"``, ``tvc_incomplete_reason``,
   ``tvc_last_stamp_ns`` (log time of the last message recovered) and, when the stream holds
   one, the run's description (``tvc_description``); ``custom_data`` of an old
   ``metadata.yaml`` is kept.
3. Swap atomically (``renameat2(RENAME_EXCHANGE)``; two renames where unsupported): ``BAG``
   is then the recovered bag and the original is kept, untouched, as ``BAG.broken``.

``read_bag`` then reads ``BAG`` and reports ``info["incomplete"] = True`` with the reason.
"""

from __future__ import annotations

import argparse
import ctypes
import errno
import functools
import io
import json
import os
import shutil
import struct
import sys
import zlib
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, BinaryIO, Callable, Dict, Iterator, List, Optional, Sequence, Tuple

import yaml
from rosbags.rosbag2 import Reader, StoragePlugin, Writer
from rosbags.rosbag2.metadata import parse_qos

from tvc_common.cdr import string_json
from tvc_common.contract import DESCRIPTION_KEY, DESCRIPTION_TOPIC
from tvc_common.errors import ArgumentParser
from tvc_estimator.recording.bag import (
    INCOMPLETE_KEY,
    LAST_STAMP_KEY,
    REASON_KEY,
    rosbag2_metadata,
    typestore,
)

MAGIC = b"\x89MCAP0\r\n"

OP_HEADER, OP_FOOTER, OP_SCHEMA = 0x01, 0x02, 0x03
OP_CHANNEL, OP_MESSAGE, OP_CHUNK = 0x04, 0x05, 0x06
OP_DATA_END = 0x0F
OP_NAMES = {0x01: "Header", 0x02: "Footer", 0x03: "Schema", 0x04: "Channel", 0x05: "Message",
            0x06: "Chunk", 0x07: "MessageIndex", 0x08: "ChunkIndex", 0x09: "Attachment",
            0x0A: "AttachmentIndex", 0x0B: "Statistics", 0x0C: "Metadata",
            0x0D: "MetadataIndex", 0x0E: "SummaryOffset", 0x0F: "DataEnd"}
_U16 = struct.Struct("<H")
_U32 = struct.Struct("<I")
_U64 = struct.Struct("<Q")
_MSG = struct.Struct("<HIQQ")          # channel id, sequence, log time, publish time
_CHUNK = struct.Struct("<QQQI")        # start, end, uncompressed size, uncompressed crc


class RecoverError(Exception):
    """A bag that cannot be recovered; the message is one line (what, where, what to do).
    ``code``: the exit status (2 bad input, 1 nothing recoverable)."""

    def __init__(self, message: str, code: int = 2):
        super().__init__(message)
        self.code = code


class _Corrupt(Exception):
    """Inside a record: the data ends or does not parse (the scan stops before it)."""


@dataclass
class Schema:
    """An MCAP Schema record (opcode 0x03): id, name, encoding and data."""

    id: int
    name: str
    encoding: str
    data: bytes


@dataclass
class Channel:
    """An MCAP Channel record (opcode 0x04): id, schema id, topic, message encoding and
    metadata."""

    id: int
    schema_id: int
    topic: str
    encoding: str
    metadata: Dict[str, str]


@dataclass
class ScanResult:
    """What :func:`scan_mcap` found before the first unreadable record."""

    messages: int = 0
    complete: bool = False        # reached DataEnd / Footer: the data section is whole
    reason: str = ""              # why the scan stopped (when not complete)
    stop_offset: int = 0          # byte offset of the first record not taken
    size: int = 0
    first_ns: Optional[int] = None
    last_ns: Optional[int] = None
    orphans: int = 0              # messages of a channel never defined (skipped)
    counts: Dict[str, int] = field(default_factory=dict)
    #: the damaged chunks left out (one line each: where, why), the scan going on after each
    skipped: List[str] = field(default_factory=list)


class _Reader:
    """Bounds-checked little-endian reads of one record body."""

    def __init__(self, buf: memoryview):
        self.buf = buf
        self.pos = 0

    def take(self, n: int) -> memoryview:
        if n < 0 or self.pos + n > len(self.buf):
            raise _Corrupt("field runs past the end of its record")
        out = self.buf[self.pos:self.pos + n]
        self.pos += n
        return out

    def u16(self) -> int:
        return _U16.unpack(self.take(2))[0]

    def u32(self) -> int:
        return _U32.unpack(self.take(4))[0]

    def u64(self) -> int:
        return _U64.unpack(self.take(8))[0]

    def string(self) -> str:
        try:
            return bytes(self.take(self.u32())).decode("utf-8")
        except UnicodeDecodeError:
            raise _Corrupt("string is not UTF-8") from None

    def blob(self) -> bytes:
        return bytes(self.take(self.u32()))

    def str_map(self) -> Dict[str, str]:
        sub = _Reader(self.take(self.u32()))
        out = {}
        while sub.pos < len(sub.buf):
            key = sub.string()
            out[key] = sub.string()
        return out


def _decompress(data: memoryview, compression: str, size: int) -> bytes:
    if compression == "":
        return bytes(data)
    # zstd and lz4 are optional: only a bag with compressed chunks needs them
    try:
        if compression == "zstd":
            try:
                from compression import zstd  # type: ignore[import-not-found]  # 3.14
            except ImportError:
                from backports import zstd  # type: ignore[no-redef]
            return zstd.decompress(bytes(data))
        if compression == "lz4":
            from lz4.frame import decompress  # type: ignore[import-untyped]
            return decompress(bytes(data))
    except ImportError:
        raise _Corrupt(f"no {compression} decompressor installed") from None
    except Exception as exc:          # zstd/lz4 errors: a damaged chunk
        raise _Corrupt(f"{compression} data does not decompress ({exc})") from None
    raise _Corrupt(f"unsupported chunk compression {compression!r}")


Sink = Callable[[Channel, Schema, int, bytes], None]


def _records(view: memoryview, base: int) -> Iterator[Tuple[int, int, memoryview]]:
    """(offset, opcode, body) of the complete records of ``view`` (``base``: its offset in
    the file); raises :class:`_Corrupt` (offset in ``.args[1]``) at the first bad one."""
    pos = 0
    n = len(view)
    while pos < n:
        if pos + 9 > n:
            raise _Corrupt("file ends inside a record header", base + pos)
        op = view[pos]
        (length,) = _U64.unpack_from(view, pos + 1)
        if op == 0 or (0x10 < op < 0x80):
            raise _Corrupt(f"invalid record opcode 0x{op:02x}", base + pos)
        end = pos + 9 + length
        if end > n:
            raise _Corrupt(f"{OP_NAMES.get(op, 'record')} record truncated "
                           f"({n - pos - 9} of {length} bytes)", base + pos)
        yield base + pos, op, view[pos + 9:end]
        pos = end


def _chunk_records(offset: int, body: memoryview) -> Tuple[List[Tuple[int, memoryview]], bool]:
    """(opcode, body) of every record of the Chunk at ``offset``, and whether its CRC was
    set (and matched): the chunk is taken whole (decompressed, CRC checked, parsed) before
    any of it is passed on."""
    r = _Reader(body)
    try:
        _start, _end, usize, crc = _CHUNK.unpack(r.take(_CHUNK.size))
        compression = r.string()
        inner = _decompress(r.take(r.u64()), compression, usize)
        if len(inner) != usize:
            raise _Corrupt(f"chunk holds {len(inner)} bytes, its header says {usize}")
        if crc and zlib.crc32(inner) != crc:
            raise _Corrupt("chunk fails its CRC")
        return [(iop, ibody) for _o, iop, ibody in _records(memoryview(inner), 0)], bool(crc)
    except _Corrupt as exc:
        raise _Corrupt(f"chunk at byte {offset} is damaged: {exc.args[0]}", offset) from None


#: The largest record the scan reads into memory [bytes]: rosbag2's chunks are ~1 MB, so a
#: larger length is a damaged header (the scan stops there), and memory stays bounded
#: whatever the file's size.
MAX_RECORD = 256 * 1024 * 1024
#: The records the scan reads; every other record is skipped without being read.
_READ_OPS = (OP_SCHEMA, OP_CHANNEL, OP_MESSAGE, OP_CHUNK)

Check = Callable[[Channel, Schema, bytes], None]


class _Scan:
    """One scan of an MCAP stream, record by record (bounded memory: one record at a time):
    the schemas and channels defined so far, the messages passed on. ``check`` (optional)
    raises for a message that does not decode: the chunk holding it is then not taken
    and the scan stops there."""

    def __init__(self, fh: BinaryIO, size: int, on_message: Sink,
                 check: Optional[Check] = None):
        self.fh = fh
        self.on_message = on_message
        self.check = check
        self.res = ScanResult(size=size)
        self.schemas: Dict[int, Schema] = {}
        self.channels: Dict[int, Channel] = {}
        #: the record in hand is in a chunk whose CRC matched: its bytes are as written, and
        #: decoding each message (slow) would find nothing more
        self._crc_ok = False

    def handle(self, op: int, body: memoryview, in_chunk: bool,
               pending: List[Tuple[Channel, Schema, int, bytes]]) -> None:
        """One Schema, Channel or Message record (others are skipped); messages are
        appended to ``pending``, checked."""
        r = _Reader(body)
        if op == OP_SCHEMA:
            sid = r.u16()
            self.schemas[sid] = Schema(sid, r.string(), r.string(), r.blob())
        elif op == OP_CHANNEL:
            cid = r.u16()
            self.channels[cid] = Channel(cid, r.u16(), r.string(), r.string(), r.str_map())
        elif op == OP_MESSAGE:
            self.message(body, pending)
        elif op == OP_CHUNK and in_chunk:
            raise _Corrupt("chunk nested in a chunk")

    def message(self, body: memoryview, pending: List[Tuple[Channel, Schema, int, bytes]]
                ) -> None:
        if len(body) < _MSG.size:
            raise _Corrupt("message record shorter than its header")
        cid, _seq, log_ns, _pub = _MSG.unpack_from(body, 0)
        ch = self.channels.get(cid)
        if ch is None:
            self.res.orphans += 1
            return
        schema = self.schemas.get(ch.schema_id, Schema(0, "", "", b""))
        raw = bytes(body[_MSG.size:])
        if self.check is not None and not self._crc_ok:
            try:
                self.check(ch, schema, raw)
            except Exception as exc:
                raise _Corrupt(f"a {schema.name or 'message'} on {ch.topic} at log time "
                               f"{log_ns * 1e-9:.9g} s does not decode ({exc})") from None
        pending.append((ch, schema, log_ns, raw))

    def emit(self, pending: List[Tuple[Channel, Schema, int, bytes]]) -> None:
        res = self.res
        for ch, schema, log_ns, raw in pending:
            self.on_message(ch, schema, log_ns, raw)
            res.messages += 1
            res.counts[ch.topic] = res.counts.get(ch.topic, 0) + 1
            if res.first_ns is None or log_ns < res.first_ns:
                res.first_ns = log_ns
            if res.last_ns is None or log_ns > res.last_ns:
                res.last_ns = log_ns

    def _stop(self, reason: str, offset: int) -> ScanResult:
        self.res.reason = reason
        self.res.stop_offset = offset
        return self.res

    def run(self) -> ScanResult:
        res, fh = self.res, self.fh
        if fh.read(8) != MAGIC:
            raise _Corrupt("does not start with the MCAP magic")
        pos = 8
        while True:
            head = fh.read(9)
            if not head:
                return self._stop("file ends without its summary (the writer did not close "
                                  "it)", pos)
            if len(head) < 9:
                return self._stop("file ends inside a record header", pos)
            op = head[0]
            (length,) = _U64.unpack_from(head, 1)
            if op == 0 or (0x10 < op < 0x80):
                return self._stop(f"invalid record opcode 0x{op:02x}", pos)
            if op in (OP_DATA_END, OP_FOOTER):
                res.complete = True
                res.stop_offset = pos
                return res
            name = OP_NAMES.get(op, "record")
            if pos + 9 + length > res.size:
                return self._stop(f"{name} record truncated ({res.size - pos - 9} of "
                                  f"{length} bytes)", pos)
            if op not in _READ_OPS:
                fh.seek(length, os.SEEK_CUR)       # not needed: never read into memory
                pos += 9 + length
                continue
            if length > MAX_RECORD:
                return self._stop(f"{name} record at byte {pos} claims {length} bytes, more "
                                  f"than any writer makes ({MAX_RECORD}): a damaged length",
                                  pos)
            body = memoryview(fh.read(length))
            if len(body) < length:
                return self._stop(f"{name} record truncated ({len(body)} of {length} "
                                  "bytes)", pos)
            pending: List[Tuple[Channel, Schema, int, bytes]] = []
            try:
                if op == OP_CHUNK:
                    records, self._crc_ok = _chunk_records(pos, body)
                    for iop, ibody in records:
                        self.handle(iop, ibody, True, pending)
                else:
                    self._crc_ok = False
                    self.handle(op, body, False, pending)
            except _Corrupt as exc:
                msg = exc.args[0]
                if op != OP_CHUNK or not msg.startswith("chunk at byte"):
                    msg = f"{name} record at byte {pos}: {msg}"
                if op != OP_CHUNK:
                    return self._stop(msg, pos)
                # its length is intact (the record fits the file): the next record starts
                # after it, and what follows is as good as what came before
                res.skipped.append(msg)
                pos += 9 + length
                continue
            self.emit(pending)        # a chunk whole or not at all
            pos += 9 + length


def scan_mcap(data: bytes, on_message: Sink, check: Optional[Check] = None) -> ScanResult:
    """Scan an MCAP file's bytes from the start; call ``on_message(channel, schema, log_ns,
    raw)`` for every complete message, in file order, until the first unreadable record
    (``check(channel, schema, raw)`` raising: a message that does not decode)."""
    return _Scan(io.BytesIO(data), len(data), on_message, check).run()


def scan_mcap_file(path: Path, on_message: Sink, check: Optional[Check] = None
                   ) -> ScanResult:
    """:func:`scan_mcap` streaming from a file: one record in memory at a time, whatever the
    file's size. Raises OSError."""
    with open(path, "rb") as fh:
        return _Scan(fh, os.fstat(fh.fileno()).st_size, on_message, check).run()


# ------------------------------------------------------------------------------------------
# The bag
# ------------------------------------------------------------------------------------------


def _find_bag(arg: str) -> Tuple[Path, Path]:
    """(bag directory, its .mcap file) for a bag directory or its .mcap file."""
    path = Path(arg)
    if not path.exists():
        raise RecoverError(f"{arg}: no such bag directory; give the directory the recorder "
                           "wrote (e.g. bags/run1)")
    if path.is_file():
        if path.suffix != ".mcap":
            raise RecoverError(f"{arg}: not an .mcap file nor a bag directory; give the bag "
                               "directory (e.g. bags/run1)")
        others = [p for p in path.parent.iterdir() if p.name not in (path.name, "metadata.yaml")]
        if others:
            raise RecoverError(f"{arg}: its folder holds other files, so it is not a bag "
                               "directory; give the bag directory instead")
        return path.parent, path
    if path.name.endswith((".broken", ".recovered")):
        raise RecoverError(f"{arg}: this is a recovery's by-product; give the bag itself "
                           f"({path.name.rsplit('.', 1)[0]})")
    mcaps = sorted(path.glob("*.mcap"))
    if not mcaps:
        raise RecoverError(f"{arg}: no .mcap file in this directory; is it a rosbag2 MCAP bag? "
                           "(sqlite3 .db3 bags are not supported)")
    if len(mcaps) > 1:
        raise RecoverError(f"{arg}: {len(mcaps)} .mcap files (a split bag); recover them one "
                           "at a time into separate directories")
    return path, mcaps[0]


def _old_metadata(bag: Path) -> Dict[str, Any]:
    meta = bag / "metadata.yaml"
    if not meta.exists():
        return {}
    try:
        doc = yaml.safe_load(meta.read_text(encoding="utf-8")) or {}
        return dict(doc.get("rosbag2_bagfile_information") or {})
    except Exception:
        return {}


def _readable(bag: Path) -> Optional[str]:
    """None if rosbags opens the bag as it is, else why not."""
    try:
        with Reader(bag):
            return None
    except Exception as exc:
        return str(exc).strip().splitlines()[0] if str(exc).strip() else type(exc).__name__


def _exchange(a: Path, b: Path) -> bool:
    """Atomically swap two paths (Linux renameat2 RENAME_EXCHANGE); False if unsupported."""
    try:
        libc = ctypes.CDLL(None, use_errno=True)
        fn = libc.renameat2
    except (OSError, AttributeError):
        return False
    fn.argtypes = [ctypes.c_int, ctypes.c_char_p, ctypes.c_int, ctypes.c_char_p,
                   ctypes.c_uint]
    at_fdcwd, rename_exchange = -100, 2
    rc = fn(at_fdcwd, os.fsencode(a), at_fdcwd, os.fsencode(b), rename_exchange)
    if rc == 0:
        return True
    err = ctypes.get_errno()
    if err in (errno.EINVAL, errno.ENOSYS, errno.EPERM, errno.ENOTSUP):
        return False
    raise OSError(err, os.strerror(err), str(a))


def _qos_of(channel: Channel) -> List[Any]:
    text = channel.metadata.get("offered_qos_profiles", "")
    try:
        return parse_qos(text) if text else []
    except Exception:
        return []


class _Rewriter:
    """Writes recovered messages into a fresh bag with rosbags' writer."""

    def __init__(self, out: Path):
        self.out = out
        self.writer = Writer(out, version=9, storage_plugin=StoragePlugin.MCAP)
        self.writer.open()
        self.conns: Dict[int, Any] = {}
        self.by_key: Dict[Tuple[str, str], Any] = {}
        self.description: Optional[Dict[str, Any]] = None

    def _connection(self, ch: Channel, schema: Schema):
        conn = self.conns.get(ch.id)
        if conn is not None:
            return conn
        msgtype = schema.name or ch.metadata.get("type", "")
        if not msgtype:
            raise RecoverError(f"channel {ch.topic} has no message type; cannot re-write it")
        key = (ch.topic, msgtype)
        conn = self.by_key.get(key)
        if conn is None:
            qos = _qos_of(ch)
            store = typestore()
            if msgtype in store.types:
                conn = self.writer.add_connection(ch.topic, msgtype, typestore=store,
                                                  serialization_format=ch.encoding or "cdr",
                                                  offered_qos_profiles=qos)
            else:
                rihs01 = ch.metadata.get("type_description_hash") or "RIHS01_" + "0" * 64
                conn = self.writer.add_connection(
                    ch.topic, msgtype, msgdef=schema.data.decode("utf-8", "replace"),
                    rihs01=rihs01, serialization_format=ch.encoding or "cdr",
                    offered_qos_profiles=qos)
            self.by_key[key] = conn
        self.conns[ch.id] = conn
        return conn

    def __call__(self, ch: Channel, schema: Schema, log_ns: int, raw: bytes) -> None:
        self.writer.write(self._connection(ch, schema), log_ns, raw)
        if ch.topic == DESCRIPTION_TOPIC:
            desc = string_json(raw)
            if isinstance(desc, dict):
                self.description = desc

    def close(self, custom: Dict[str, str]) -> None:
        for key, value in custom.items():
            self.writer.set_custom_data(key, value)
        self.writer.close()
        rosbag2_metadata(self.out)          # as the recorder's bags: rosbag2 Jazzy's layout

    def abort(self) -> None:
        """Give up: the staging bag is removed (closed first, so no file stays open)."""
        try:
            self.writer.close()
        except Exception:        # a writer that failed mid-way: its files go anyway
            pass
        shutil.rmtree(self.out, ignore_errors=True)


@functools.lru_cache(maxsize=1)
def _store() -> Any:
    return typestore()


def decodes(ch: Channel, schema: Schema, raw: bytes) -> None:
    """Raise unless ``raw`` decodes as its channel's message type (the suite's types; a type
    the type store does not know is not checked). A flipped bit in a chunk without a CRC
    shows here: the reader could not decode the message either."""
    store = _store()
    msgtype = schema.name or ch.metadata.get("type", "")
    if msgtype in store.types and (ch.encoding or "cdr") == "cdr":
        store.deserialize_cdr(raw, msgtype)


def _rename_storage(out: Path, name: str) -> None:
    """Give the recovered bag's .mcap the original's file name (metadata.yaml updated)."""
    src = out / f"{out.name}.mcap"
    if src.name == name:
        return
    os.rename(src, out / name)
    meta = out / "metadata.yaml"
    doc = yaml.safe_load(meta.read_text(encoding="utf-8"))
    info = doc["rosbag2_bagfile_information"]
    info["relative_file_paths"] = [name]
    for f in info.get("files") or []:
        f["path"] = name
    tmp = out / ".metadata.yaml.tmp"
    tmp.write_text(yaml.safe_dump(doc, sort_keys=False), encoding="utf-8")
    os.replace(tmp, meta)


@dataclass
class Recovery:
    """What :func:`recover` did: the recovered bag, where the original is kept, the messages
    recovered (per topic too), the log time [ns] of the last one, and why the bag was
    unreadable."""

    bag: Path
    broken: Path
    messages: int
    topics: Dict[str, int]
    last_ns: Optional[int]
    reason: str


def recover(arg: str) -> Optional[Recovery]:
    """Recover the bag ``arg`` in place (see the module docstring). ``None``: the bag is
    readable as it is, nothing done. Raises :class:`RecoverError` (one line)."""
    bag, mcap = _find_bag(arg)
    broken = bag.with_name(bag.name + ".broken")
    staging = bag.with_name(bag.name + ".recovered")
    old = _old_metadata(bag)
    why = None
    if (bag / "metadata.yaml").exists():
        why = _readable(bag)
        if why is None:
            # opens, but rosbags checks neither the CRCs nor that each message decodes
            try:
                check = scan_mcap_file(mcap, lambda *_: None, check=decodes)
            except (OSError, _Corrupt) as exc:
                raise RecoverError(f"{mcap}: cannot read ({exc}); the bag is left as it "
                                   "was") from None
            if check.complete and not check.skipped:
                return None
    for p in (broken, staging):
        if os.path.lexists(p):
            raise RecoverError(f"{p} exists already (an earlier recovery?); move it away and "
                               "run again")
    try:
        with open(mcap, "rb") as fh:
            magic = fh.read(8)
    except OSError as exc:
        raise RecoverError(f"{mcap}: cannot read ({exc.strerror})") from None
    if magic != MAGIC:
        raise RecoverError(f"{mcap}: not an MCAP file (bad magic); nothing to recover")
    try:
        rewriter = _Rewriter(staging)
    except Exception as exc:
        raise RecoverError(f"{staging}: cannot create the recovered bag ({exc})") from None
    try:
        try:
            res = scan_mcap_file(mcap, rewriter, check=decodes)
        except OSError as exc:
            raise RecoverError(f"{mcap}: cannot read ({exc.strerror}); the bag is left as "
                               "it was") from None
        if res.messages == 0:
            raise RecoverError(f"{mcap}: no complete message to recover (the data stops at "
                               f"byte {res.stop_offset} of {res.size}: "
                               f"{res.reason or 'empty'}); the bag is left as it was", code=1)
        if not res.complete:
            reason = (f"writer stopped mid-recording: {res.reason}; data kept up to byte "
                      f"{res.stop_offset} of {res.size}")
        elif why is not None or not (bag / "metadata.yaml").exists():
            reason = f"metadata.yaml missing or unreadable ({why or 'not written'}); " \
                     "the recording was not closed"
        else:
            reason = "the rest is whole"        # closed, but a chunk damaged
        if res.skipped:
            reason = (f"{len(res.skipped)} damaged chunk(s) left out "
                      f"({'; '.join(res.skipped)}); {reason}")
        if res.orphans:
            reason += (f"; {res.orphans} message(s) of channels defined in a damaged chunk "
                       "left out")
        custom: Dict[str, str] = {str(k): str(v) for k, v in
                                  (old.get("custom_data") or {}).items()}
        if rewriter.description is not None and DESCRIPTION_KEY not in custom:
            custom[DESCRIPTION_KEY] = json.dumps(rewriter.description, sort_keys=True)
        custom[INCOMPLETE_KEY] = "true"
        custom[REASON_KEY] = reason
        custom[LAST_STAMP_KEY] = str(res.last_ns)
        rewriter.close(custom)
        _rename_storage(staging, mcap.name)
        why_not = _readable(staging)
        if why_not is not None:      # never said "recovered" of a bag that does not open
            raise RecoverError(f"{staging}: the recovered bag does not open ({why_not}); "
                               "the bag is left as it was")
    except RecoverError:
        rewriter.abort()
        raise
    except Exception as exc:
        rewriter.abort()
        raise RecoverError(f"{bag}: cannot write the recovered bag ({type(exc).__name__}: "
                           f"{exc}); the bag is left as it was") from None
    # swap: BAG <-> BAG.recovered atomically, then the original becomes BAG.broken
    try:
        if _exchange(staging, bag):
            os.rename(staging, broken)
        else:
            os.rename(bag, broken)
            try:
                os.rename(staging, bag)
            except OSError:
                os.rename(broken, bag)
                raise
    except OSError as exc:
        raise RecoverError(f"{bag}: cannot swap in the recovered bag ({exc.strerror}); it is "
                           f"at {staging}") from None
    return Recovery(bag, broken, res.messages, dict(res.counts), res.last_ns, reason)


USAGE_EXAMPLE = """\
example:
  tvc-bag-recover bags/run1
    -> bags/run1 is readable again (read_bag reports info['incomplete'] = True);
       the original is kept as bags/run1.broken

exit status: 0 recovered (or nothing to do), 1 nothing recoverable, 2 bad input"""


def main(argv: Optional[Sequence[str]] = None) -> int:
    """``tvc-bag-recover``: make a bag whose writer was killed readable again; see
    ``tvc-bag-recover --help``."""
    parser = ArgumentParser(
        prog="tvc-bag-recover",
        formatter_class=argparse.RawDescriptionHelpFormatter,
        description="Make a rosbag2 MCAP bag whose writer was killed readable up to its last "
                    "complete message, and mark it incomplete (metadata.yaml custom_data "
                    "tvc_incomplete). The original is kept as BAG.broken.",
        epilog=USAGE_EXAMPLE)
    parser.add_argument("bag", metavar="BAG", help="bag directory (or its .mcap file)")
    args = parser.parse_args(argv)
    try:
        rec = recover(args.bag)
    except RecoverError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return exc.code
    except KeyboardInterrupt:
        print(f"error: {args.bag}: interrupted; the bag is left as it was (remove "
              f"{args.bag}.recovered if present)", file=sys.stderr)
        return 130
    if rec is None:
        bag, _ = _find_bag(args.bag)
        custom = _old_metadata(bag).get("custom_data") or {}
        if str(custom.get(INCOMPLETE_KEY, "")).lower() == "true":
            print(f"{args.bag}: already recovered ({custom.get(REASON_KEY, '')}); "
                  "nothing to do")
        else:
            print(f"{args.bag}: readable as it is; nothing to recover")
        return 0
    last = "-" if rec.last_ns is None else f"{rec.last_ns * 1e-9:.6f} s"
    print(f"{rec.bag}: recovered {rec.messages} messages on {len(rec.topics)} topics up to "
          f"t = {last} ({rec.reason}); original kept as {rec.broken}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
