"""Read and write the rig's rosbag2 (MCAP) bags with ``rosbags``: pure Python, no rclpy.

The topic contract (``docs/topics.md``) maps every signal of the foundation's signal table to
one topic and field. :func:`read_bag` turns a bag back into named SI arrays, each with its own
sample times (``header.stamp``, sim time); :func:`write_bag` does the reverse for arrays (tests,
the importer). :class:`BagWriter` is the streaming writer the ``recorder`` node uses: it takes
the serialized (CDR) bytes as received, so nothing is decoded while recording.

Log time of every message is its ``header.stamp`` (sim time, ns) when it has a header, else
the time given by the writer (the recorder's latest ``/clock``), so a bag sorted by log time
is sorted by sample time.

Errors are :class:`tvc_common.errors.BagReadError` / :class:`BagWriteError` with the bag's
path in the message, whatever ``rosbags`` raised underneath.
"""

from __future__ import annotations

import json
import math
import os
import struct
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Dict, List, Mapping, Optional, Tuple, Union

import numpy as np

from tvc_common.cdr import stamp_ns
from tvc_common.contract import (DEFAULT_MAPPING, DESCRIPTION_KEY, DESCRIPTION_TOPIC,
                                 EVENT_TOPICS, QOS_PROFILES, RECORDER_KEY, TOPICS)
from tvc_common.errors import BagError, BagReadError, BagWriteError

__all__ = ["Recording", "BagWriter", "write_bag", "read_bag"]

PathLike = Union[str, "os.PathLike[str]"]

# ------------------------------------------------------------------------------------------
# The topic contract
# ------------------------------------------------------------------------------------------


_STORES = None


def _typestore():
    global _STORES
    if _STORES is None:
        from rosbags.typesys import Stores, get_typestore
        _STORES = get_typestore(Stores.ROS2_JAZZY)
    return _STORES


def _qos(profile: str):
    from rosbags.interfaces import (Qos, QosDurability, QosHistory, QosLiveliness,
                                    QosReliability, QosTime)
    reliable, transient_local, depth = QOS_PROFILES[profile]
    inf = QosTime(sec=9223372036, nsec=854775807)
    return Qos(history=QosHistory.KEEP_LAST, depth=depth,
               reliability=QosReliability.RELIABLE if reliable else QosReliability.BEST_EFFORT,
               durability=(QosDurability.TRANSIENT_LOCAL if transient_local
                           else QosDurability.VOLATILE),
               deadline=inf, lifespan=inf, liveliness=QosLiveliness.AUTOMATIC,
               liveliness_lease_duration=inf, avoid_ros_namespace_conventions=False)


# ------------------------------------------------------------------------------------------
# Writing
# ------------------------------------------------------------------------------------------


class BagWriter:
    """Streaming rosbag2 (MCAP, version 9) writer of serialized messages.

    Usage::

        with BagWriter(path, description={...}) as bag:
            bag.write("/tvc/resolver", raw_cdr_bytes)          # log time = header.stamp
            bag.write("/tvc/profile", raw, t_ns=clock_ns)       # unstamped: give the time

    Topics of :data:`TOPICS` are registered on first use; others need :meth:`add_topic`.
    """

    def __init__(self, path: PathLike, description: Optional[Mapping[str, Any]] = None,
                 fast: bool = True):
        self.path = Path(path)
        self._description = dict(description or {})
        self._info: Dict[str, Any] = {}
        self._writer = None
        self._connections: Dict[str, Any] = {}
        self.counts: Dict[str, int] = {}
        try:
            from rosbags.rosbag2 import StoragePlugin, Writer
            self._writer = Writer(self.path, version=9, storage_plugin=StoragePlugin.MCAP)
            self._writer.open()
        except BagError:
            raise
        except Exception as exc:  # rosbags WriterError, OSError
            self._writer = None
            raise BagWriteError(self.path, f"cannot create bag ({exc})") from None
        self._fast = fast and _fast_path_available(self._writer)

    # -------------------------------------------------------------- context manager
    def __enter__(self) -> "BagWriter":
        return self

    def __exit__(self, exc_type, exc, tb) -> None:
        self.close()

    @property
    def is_open(self) -> bool:
        return self._writer is not None

    def add_topic(self, topic: str, msgtype: str, qos: str = "lockstep") -> None:
        """Register a topic (done automatically for the contract's topics)."""
        if topic in self._connections:
            return
        self._check_open()
        try:
            self._connections[topic] = self._writer.add_connection(
                topic, msgtype, typestore=_typestore(), offered_qos_profiles=[_qos(qos)])
        except Exception as exc:
            raise BagWriteError(self.path, f"cannot add topic {topic} ({exc})") from None
        self.counts[topic] = 0

    def connection(self, topic: str):
        """The handle of ``topic`` for :meth:`write_to` (registered on first use)."""
        self._check_open()
        conn = self._connections.get(topic)
        if conn is None:
            spec = TOPICS.get(topic)
            if spec is None:
                raise BagWriteError(self.path, f"unknown topic {topic}: call add_topic first")
            self.add_topic(topic, spec.msgtype, spec.qos)
            conn = self._connections[topic]
        return conn

    def write(self, topic: str, raw: Union[bytes, memoryview], t_ns: Optional[int] = None) -> None:
        """Append one serialized message; ``t_ns`` defaults to its header stamp."""
        conn = self.connection(topic)
        self.write_to(conn, raw, stamp_ns(raw) if t_ns is None else int(t_ns))

    def write_to(self, conn: Any, raw: Union[bytes, memoryview], t_ns: int) -> None:
        """Append one serialized message to a :meth:`connection` at log time ``t_ns``."""
        if self._writer is None:
            raise BagWriteError(self.path, "bag is closed")
        try:
            if self._fast:
                _fast_write(self._writer, conn, t_ns, raw)
            else:
                self._writer.write(conn, t_ns, raw)
        except Exception as exc:
            raise BagWriteError(self.path, f"cannot write to {conn.topic} ({exc})") from None
        self.counts[conn.topic] += 1

    def write_message(self, topic: str, msg: Any, t_ns: Optional[int] = None) -> None:
        """Serialize a ``rosbags`` message object and append it."""
        conn_type = TOPICS[topic].msgtype if topic in TOPICS else msg.__msgtype__
        raw = _typestore().serialize_cdr(msg, conn_type)
        self.write(topic, raw, t_ns)

    def write_json(self, topic: str, obj: Any, t_ns: int) -> None:
        """Append a std_msgs/String holding ``obj`` as JSON (description, events)."""
        String = _typestore().types["std_msgs/msg/String"]
        self.write_message(topic, String(data=json.dumps(obj, sort_keys=True)), t_ns)

    def set_description(self, description: Mapping[str, Any]) -> None:
        """The run's description, kept in metadata ``custom_data`` (written at close)."""
        self._description = dict(description)

    def set_info(self, **info: Any) -> None:
        """Recorder statistics, kept in metadata ``custom_data`` (written at close)."""
        self._info.update(info)

    def close(self) -> None:
        """Write the index and metadata.yaml; idempotent."""
        if self._writer is None:
            return
        writer, self._writer = self._writer, None
        try:
            if self._description:
                writer.set_custom_data(DESCRIPTION_KEY, json.dumps(self._description,
                                                                   sort_keys=True))
            if self._info:
                writer.set_custom_data(RECORDER_KEY, json.dumps(self._info, sort_keys=True))
            writer.close()
        except Exception as exc:
            raise BagWriteError(self.path, f"cannot close bag ({exc})") from None

    def _check_open(self) -> None:
        if self._writer is None:
            raise BagWriteError(self.path, "bag is closed")


#: MCAP Message record: opcode, record length, channel id, sequence, log time, publish time.
_MCAP_MESSAGE = struct.Struct("<BQHIQQ")


def _fast_path_available(writer: Any) -> bool:
    """Whether :func:`_fast_write` may stand in for ``rosbags`` ``Writer.write``: an
    uncompressed MCAP writer with the (rosbags 0.11) internals it updates."""
    try:
        from rosbags.rosbag2.enums import CompressionMode
        st = writer.storage
        ch = st.chunk
        return (writer.compression_mode == CompressionMode.NONE
                and type(st).__name__ == "McapWriter"
                and all(hasattr(st, a) for a in ("message_start_time", "message_end_time",
                                                 "channel_stats", "close_chunk"))
                and all(hasattr(ch, a) for a in ("message_start_time", "message_end_time",
                                                 "bio", "msgs"))
                and all(hasattr(writer, a) for a in ("counts", "min_timestamp",
                                                     "max_timestamp")))
    except Exception:
        return False


def _fast_write(writer: Any, conn: Any, ts: int, data: Union[bytes, memoryview]) -> None:
    """``rosbags`` ``Writer.write`` for an uncompressed MCAP bag, same bytes, ~4x cheaper:
    one packed record header instead of a BytesIO per field (the recorder's hot path)."""
    st = writer.storage
    ch = st.chunk
    cid = conn.id
    if ts < st.message_start_time:
        st.message_start_time = ts
    if ts > st.message_end_time:
        st.message_end_time = ts
    st.channel_stats[cid] += 1
    if ts < ch.message_start_time:
        ch.message_start_time = ts
    if ts > ch.message_end_time:
        ch.message_end_time = ts
    bio = ch.bio
    ch.msgs[cid].append((ts, bio.tell()))
    bio.write(_MCAP_MESSAGE.pack(0x05, 22 + len(data), cid, 0, ts, ts))
    bio.write(data)
    if bio.tell() > 2**20:
        st.close_chunk()
    writer.counts[cid] += 1
    if ts < writer.min_timestamp:
        writer.min_timestamp = ts
    if ts > writer.max_timestamp:
        writer.max_timestamp = ts


def _ros_time(ns: int):
    ts = _typestore()
    Time = ts.types["builtin_interfaces/msg/Time"]
    return Time(sec=int(ns // 1_000_000_000), nanosec=int(ns % 1_000_000_000))


def _header(ns: int):
    Header = _typestore().types["std_msgs/msg/Header"]
    return Header(stamp=_ros_time(ns), frame_id="")


def _samples_as_mapping(samples: Any) -> Dict[str, Any]:
    if hasattr(samples, "signals") and hasattr(samples, "t"):   # a closed_loop.Trace
        out = dict(samples.signals)
        out["t"] = samples.t
        return out
    return dict(samples)


def write_bag(path: PathLike, samples: Mapping[str, Any],
              description: Optional[Mapping[str, Any]] = None) -> Path:
    """Write sampled signals as a bag in the topic contract.

    Parameters
    ----------
    path : bag directory to create (must not exist).
    samples : ``"t"`` (sample times, s, sim time) and any signals of :data:`DEFAULT_MAPPING`,
        each an array of the same length as ``t`` (a ``closed_loop.Trace`` works too). A NaN
        sample is not written (the rigid rig's absent sensors, a dropped sample). Optional
        ``"controller_mode"`` (str) and ``"dff_enabled"`` (bool) arrays become
        ``/tvc/controller_state`` messages on change.
    description : stored as ``/tvc/description`` (at t[0]) and in the metadata.

    Returns the bag's path.
    """
    path = Path(path)
    data = _samples_as_mapping(samples)
    if "t" not in data:
        raise BagWriteError(path, "samples need 't' (sample times in s)")
    t = np.asarray(data["t"], dtype=float)
    if t.ndim != 1 or not np.all(np.isfinite(t)):
        raise BagWriteError(path, "samples 't' must be a 1-D array of finite times")
    unknown = [k for k in data if k not in DEFAULT_MAPPING and k not in
               ("t", "controller_mode", "dff_enabled", "controller_fault")]
    if unknown:
        raise BagWriteError(path, f"unknown signal(s) {', '.join(sorted(unknown))}; known: "
                                  f"{', '.join(DEFAULT_MAPPING)}")
    arrays: Dict[str, np.ndarray] = {}
    for name, values in data.items():
        if name == "t":
            continue
        arr = np.asarray(values)
        if arr.shape != t.shape:
            raise BagWriteError(path, f"signal {name!r} has {arr.shape[0] if arr.ndim else 0} "
                                      f"samples, t has {t.shape[0]}")
        arrays[name] = arr
    stamps = np.rint(t * 1e9).astype(np.int64)
    ts = _typestore()
    JointState = ts.types["sensor_msgs/msg/JointState"]
    V3S = ts.types["geometry_msgs/msg/Vector3Stamped"]
    V3 = ts.types["geometry_msgs/msg/Vector3"]
    WS = ts.types["geometry_msgs/msg/WrenchStamped"]
    Wrench = ts.types["geometry_msgs/msg/Wrench"]
    String = ts.types["std_msgs/msg/String"]
    Clock = ts.types["rosgraph_msgs/msg/Clock"]
    empty = np.zeros(0, dtype=np.float64)

    def val(name: str, k: int) -> float:
        arr = arrays.get(name)
        return math.nan if arr is None else float(arr[k])

    desc = dict(description or {})
    with BagWriter(path, desc) as bag:
        if desc and len(t):
            bag.write_message(DESCRIPTION_TOPIC, String(data=json.dumps(desc, sort_keys=True)),
                              int(stamps[0]))
        last_state = None
        for k in range(len(t)):
            ns = int(stamps[k])
            bag.write_message("/clock", Clock(clock=_ros_time(ns)), ns)
            x1, v1 = val("actuator_position", k), val("actuator_velocity", k)
            if not math.isnan(x1):
                bag.write_message("/tvc/resolver", JointState(
                    header=_header(ns), name=["actuator"], position=np.array([x1]),
                    velocity=empty if math.isnan(v1) else np.array([v1]), effort=empty))
            x2 = val("pendulum_position", k)
            if not math.isnan(x2):
                bag.write_message("/tvc/string_pot", JointState(
                    header=_header(ns), name=["pendulum"], position=np.array([x2]),
                    velocity=empty, effort=empty))
            for name, topic in (("load_force", "/tvc/load_cell"),
                                ("hammer_force", "/tvc/hammer")):
                f = val(name, k)
                if not math.isnan(f):
                    bag.write_message(topic, WS(header=_header(ns), wrench=Wrench(
                        force=V3(x=f, y=0.0, z=0.0), torque=V3(x=0.0, y=0.0, z=0.0))))
            for name, topic in (("motor_current", "/tvc/motor_current"),
                                ("motor_voltage", "/tvc/motor_voltage"),
                                ("position_command", "/tvc/position_command")):
                x = val(name, k)
                if not math.isnan(x):
                    bag.write_message(topic, V3S(header=_header(ns), vector=V3(x=x, y=0.0,
                                                                                 z=0.0)))
            ic = val("current_command", k)
            if not math.isnan(ic):
                dff = val("dff_term", k)
                bag.write_message("/tvc/current_command", V3S(header=_header(ns), vector=V3(
                    x=ic, y=0.0 if math.isnan(dff) else dff, z=0.0)))
            if "controller_mode" in arrays or "dff_enabled" in arrays:
                state = {"mode": str(arrays["controller_mode"][k])
                         if "controller_mode" in arrays else "position",
                         "dff_enabled": bool(arrays["dff_enabled"][k])
                         if "dff_enabled" in arrays else False,
                         "fault": str(arrays["controller_fault"][k])
                         if "controller_fault" in arrays else ""}
                if state != last_state:
                    state_t = dict(state, t=float(t[k]))
                    bag.write_message("/tvc/controller_state",
                                      String(data=json.dumps(state_t, sort_keys=True)), ns)
                    last_state = state
    return path


# ------------------------------------------------------------------------------------------
# Reading
# ------------------------------------------------------------------------------------------


@dataclass
class Recording:
    """A bag read back as SI arrays.

    Attributes
    ----------
    path : the bag.
    description : the run's description (``/tvc/description``, else the metadata's).
    signals : signal name -> ``(t, values)``: sample times (s, from ``header.stamp``) and
        values, sorted by time, one sample per stamp (a re-sent sample is kept once).
        ``controller_mode`` (str), ``dff_enabled`` (bool) and ``controller_fault`` (str) come
        from ``/tvc/controller_state`` (one sample per change).
    stamps_ns : signal name -> the sample stamps in integer ns (for exact matching).
    events : event topic -> list of ``(t, payload)`` (JSON decoded where possible).
    info : the recorder's statistics from the metadata (counts, duplicates), if any; a bag
        recovered by ``tvc-bag-recover`` adds ``incomplete=True``, ``incomplete_reason`` and
        ``last_stamp_ns``.
    """

    path: str
    description: Dict[str, Any] = field(default_factory=dict)
    signals: Dict[str, Tuple[np.ndarray, np.ndarray]] = field(default_factory=dict)
    stamps_ns: Dict[str, np.ndarray] = field(default_factory=dict)
    events: Dict[str, List[Tuple[float, Any]]] = field(default_factory=dict)
    info: Dict[str, Any] = field(default_factory=dict)

    def __getitem__(self, name: str) -> Tuple[np.ndarray, np.ndarray]:
        return self.signals[name]

    def __contains__(self, name: str) -> bool:
        return name in self.signals

    def on_grid(self, name: str, period: float, n: Optional[int] = None) -> np.ndarray:
        """Values of ``name`` at sample k = stamp / period, NaN where no sample (length n)."""
        stamps = self.stamps_ns[name]
        _, values = self.signals[name]
        period_ns = int(round(period * 1e9))
        k = stamps // period_ns
        on = stamps % period_ns == 0
        size = int(k[on].max()) + 1 if n is None and on.any() else (n or 0)
        out = np.full(size, np.nan)
        sel = on & (k < size) & (k >= 0)
        out[k[sel]] = values[sel]
        return out


def _compile_path(path: str):
    parts = []
    for part in path.split("."):
        if "[" in part:
            name, _, rest = part.partition("[")
            index = rest.rstrip("]")
            parts.append((name, int(index) if index.lstrip("-").isdigit() else index))
        else:
            parts.append((part, None))
    return parts


def _extract(msg: Any, compiled) -> float:
    obj = msg
    for name, index in compiled:
        obj = getattr(obj, name)
        if index is not None:
            if isinstance(index, str):           # JointState-style lookup by joint name
                names = list(getattr(msg, "name", []))
                if index not in names:
                    return math.nan
                index = names.index(index)
            if index >= len(obj):
                return math.nan
            obj = obj[index]
    return float(obj)


def _json_or_text(text: str) -> Any:
    try:
        return json.loads(text)
    except (TypeError, ValueError):
        return text


def read_bag(path: PathLike, mapping: Optional[Mapping[str, Tuple[str, str]]] = None
             ) -> Recording:
    """Read a bag into a :class:`Recording`, message by message (never the whole file).

    Parameters
    ----------
    path : bag directory (or its ``.mcap`` file).
    mapping : signal -> (topic, field path); default :data:`DEFAULT_MAPPING`. Signals whose
        topic is absent are simply missing from ``signals``.
    """
    path = Path(path)
    mapping = dict(DEFAULT_MAPPING if mapping is None else mapping)
    if not path.exists():
        raise BagReadError(path, "no such bag")
    try:
        from rosbags.rosbag2 import Reader
        reader = Reader(path)
        reader.open()
    except Exception as exc:
        raise BagReadError(path, f"cannot open bag ({exc})") from None
    rec = Recording(path=str(path))
    try:
        ts = _typestore()
        custom = dict(getattr(getattr(getattr(reader, "storage", None), "metadata", None),
                              "custom", None) or {})
        if DESCRIPTION_KEY in custom:
            rec.description = dict(_json_or_text(custom[DESCRIPTION_KEY]) or {})
        if RECORDER_KEY in custom:
            rec.info = dict(_json_or_text(custom[RECORDER_KEY]) or {})
        if str(custom.get("tvc_incomplete", "")).lower() == "true":   # tvc-bag-recover
            last = str(custom.get("tvc_last_stamp_ns", ""))
            rec.info.update(incomplete=True,
                            incomplete_reason=str(custom.get("tvc_incomplete_reason", "")),
                            last_stamp_ns=int(last) if last.isdigit() else None)
        by_topic: Dict[str, List[Tuple[str, Any]]] = {}
        for signal, (topic, fpath) in mapping.items():
            by_topic.setdefault(topic, []).append((signal, _compile_path(fpath)))
        wanted = set(by_topic) | set(EVENT_TOPICS)
        conns = [c for c in reader.connections if c.topic in wanted]
        stamps: Dict[str, List[int]] = {s: [] for s in mapping}
        values: Dict[str, List[float]] = {s: [] for s in mapping}
        state_t: List[int] = []
        state_vals: List[Dict[str, Any]] = []
        for conn, log_ns, raw in reader.messages(connections=conns):
            topic = conn.topic
            try:
                msg = ts.deserialize_cdr(raw, conn.msgtype)
            except Exception as exc:
                raise BagReadError(path, f"cannot decode a {conn.msgtype} message on "
                                         f"{topic} at t={log_ns * 1e-9:.9g} s ({exc})") from None
            if topic in EVENT_TOPICS:
                payload = _json_or_text(getattr(msg, "data", ""))
                rec.events.setdefault(topic, []).append((log_ns * 1e-9, payload))
                if topic == DESCRIPTION_TOPIC and isinstance(payload, dict):
                    rec.description = payload
                elif topic == "/tvc/controller_state" and isinstance(payload, dict):
                    state_t.append(log_ns)
                    state_vals.append(payload)
            if topic in by_topic:
                header = getattr(msg, "header", None)
                ns = (header.stamp.sec * 1_000_000_000 + header.stamp.nanosec
                      if header is not None else log_ns)
                for signal, compiled in by_topic[topic]:
                    try:
                        v = _extract(msg, compiled)
                    except (AttributeError, TypeError, ValueError) as exc:
                        raise BagReadError(path, f"signal {signal}: field "
                                                 f"{mapping[signal][1]!r} not in {conn.msgtype} "
                                                 f"({exc})") from None
                    if not math.isnan(v):
                        stamps[signal].append(ns)
                        values[signal].append(v)
    except BagError:
        raise
    except Exception as exc:
        raise BagReadError(path, f"cannot read bag ({type(exc).__name__}: {exc})") from None
    finally:
        try:
            reader.close()
        except Exception:
            pass
    for signal in mapping:
        if not stamps[signal]:
            continue
        s = np.asarray(stamps[signal], dtype=np.int64)
        v = np.asarray(values[signal], dtype=float)
        order = np.argsort(s, kind="stable")
        s, v = s[order], v[order]
        s, first = np.unique(s, return_index=True)     # a re-sent sample once
        v = v[first]
        rec.stamps_ns[signal] = s
        rec.signals[signal] = (s * 1e-9, v)
    if state_t:
        s = np.asarray(state_t, dtype=np.int64)
        rec.stamps_ns["controller_mode"] = s
        rec.stamps_ns["dff_enabled"] = s
        rec.stamps_ns["controller_fault"] = s
        tt = s * 1e-9
        rec.signals["controller_mode"] = (tt, np.array([str(p.get("mode", "")) for p in state_vals],
                                                       dtype=object))
        rec.signals["dff_enabled"] = (tt, np.array([bool(p.get("dff_enabled", False))
                                                    for p in state_vals]))
        rec.signals["controller_fault"] = (tt, np.array([str(p.get("fault", ""))
                                                         for p in state_vals], dtype=object))
    return rec
