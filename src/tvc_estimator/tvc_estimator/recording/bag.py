"""Read and write the rig's rosbag2 (MCAP) bags with ``rosbags``: pure Python, no rclpy.

The topic contract (``docs/topics.md``) maps every signal of the foundation's signal table to
one topic and field. :func:`read_bag` turns a bag back into named SI arrays, each with its own
sample times (``header.stamp``, sim time); :func:`recording_from_messages` does the same for
serialized messages received live (the estimator node), by the same code, so a bag and the
same messages received over ROS give the same :class:`Recording`. :func:`write_bag` does the
reverse for arrays (tests, the importer). :class:`BagWriter` is the streaming writer the
``recorder`` node uses: it takes the serialized (CDR) bytes as received, so nothing is decoded
while recording; it writes through ``rosbags``' public ``Writer.write``.

Log time of every message is its ``header.stamp`` (sim time, ns) when it has a header, else
the time given by the writer (the recorder's latest ``/clock``), so a bag sorted by log time
is sorted by sample time.

Errors are :class:`tvc_common.errors.BagReadError` / :class:`BagWriteError` with the bag's
path in the message, whatever ``rosbags`` raised underneath.
"""

from __future__ import annotations

import functools
import json
import math
import os
import struct
from dataclasses import dataclass, field
from pathlib import Path
from typing import (
    Any,
    Callable,
    Dict,
    Iterable,
    Iterator,
    List,
    Mapping,
    Optional,
    Sequence,
    Set,
    Tuple,
    Union,
)

import numpy as np
import yaml
from rosbags.interfaces import (
    Qos,
    QosDurability,
    QosHistory,
    QosLiveliness,
    QosReliability,
    QosTime,
)
from rosbags.rosbag2 import Reader, StoragePlugin, Writer
from rosbags.typesys import Stores, get_typestore

from tvc_common import cdr
from tvc_common.cdr import NS_PER_S, stamp_ns
from tvc_common.contract import (
    DEFAULT_MAPPING,
    DESCRIPTION_KEY,
    DESCRIPTION_TOPIC,
    EVENT_TOPICS,
    QOS_PROFILES,
    RECORDER_KEY,
    TOPICS,
)
from tvc_common.errors import BagError, BagReadError, BagWriteError
from tvc_common.output import atomic_write_text
from tvc_estimator.recording import mcap_stream

__all__ = ["Recording", "BagWriter", "write_bag", "read_bag", "recording_from_messages",
           "wanted_topics", "typestore", "bag_custom_data", "BAGS_DIR", "INCOMPLETE_KEY",
           "REASON_KEY", "LAST_STAMP_KEY", "STATE_SIGNALS", "ROS_DISTRO", "METADATA_KEYS",
           "rosbag2_metadata"]

PathLike = Union[str, "os.PathLike[str]"]
#: One serialized message: (topic, message type, log time ns, CDR bytes).
RawMessage = Tuple[str, str, int, Union[bytes, memoryview]]

#: Default output directory of the recorder and the live tools, relative to the current
#: directory (an explicit path is used as given).
BAGS_DIR = "bags"
#: metadata.yaml ``custom_data`` keys of a bag recovered by ``tvc-bag-recover``.
INCOMPLETE_KEY = "tvc_incomplete"
REASON_KEY = "tvc_incomplete_reason"
LAST_STAMP_KEY = "tvc_last_stamp_ns"
#: The signals ``/tvc/controller_state`` gives, from its JSON keys.
STATE_SIGNALS = ("controller_mode", "dff_enabled", "controller_fault")

# ------------------------------------------------------------------------------------------
# The topic contract in rosbags' terms
# ------------------------------------------------------------------------------------------


@functools.lru_cache(maxsize=1)
def typestore() -> Any:
    """The ROS 2 Jazzy message types (built once, on first use: about 0.3 s)."""
    return get_typestore(Stores.ROS2_JAZZY)


def _qos(profile: str) -> Qos:
    reliable, transient_local, depth = QOS_PROFILES[profile]
    inf = QosTime(sec=9223372036, nsec=854775807)
    return Qos(history=QosHistory.KEEP_LAST, depth=depth,
               reliability=QosReliability.RELIABLE if reliable else QosReliability.BEST_EFFORT,
               durability=(QosDurability.TRANSIENT_LOCAL if transient_local
                           else QosDurability.VOLATILE),
               deadline=inf, lifespan=inf, liveliness=QosLiveliness.AUTOMATIC,
               liveliness_lease_duration=inf, avoid_ros_namespace_conventions=False)


def bag_custom_data(reader: Reader) -> Dict[str, str]:
    """The ``custom_data`` of an open bag's metadata (the run's description, the recorder's
    statistics, a recovery's marks); empty if none."""
    metadata = getattr(getattr(reader, "storage", None), "metadata", None)
    return dict(getattr(metadata, "custom", None) or {})


# ------------------------------------------------------------------------------------------
# Writing
# ------------------------------------------------------------------------------------------

#: The ROS 2 distribution the bags are written for: its message types and type hashes
#: (:func:`typestore`), and metadata.yaml's ``ros_distro``.
ROS_DISTRO = "jazzy"

#: metadata.yaml as rosbag2 Jazzy writes it (rosbag2_storage's yaml.hpp and qos.cpp, version
#: 9): each mapping's keys in its order. rosbags writes the same fields, sorted, and
#: ``ros_distro: rosbags``; :func:`rosbag2_metadata` puts them as Jazzy's ``ros2 bag record``
#: does, so the file diffs cleanly against one of its bags.
METADATA_KEYS = ("version", "storage_identifier", "duration", "starting_time",
                 "message_count", "topics_with_message_count", "compression_format",
                 "compression_mode", "relative_file_paths", "files", "custom_data",
                 "ros_distro")
_TOPIC_KEYS = ("topic_metadata", "message_count")
_TOPIC_METADATA_KEYS = ("name", "type", "serialization_format", "offered_qos_profiles",
                        "type_description_hash")
_QOS_KEYS = ("history", "depth", "reliability", "durability", "deadline", "lifespan",
             "liveliness", "liveliness_lease_duration", "avoid_ros_namespace_conventions")
_TIME_KEYS = ("sec", "nsec")
_FILE_KEYS = ("path", "starting_time", "duration", "message_count")


def _ordered(mapping: Mapping[str, Any], keys: Sequence[str]) -> Dict[str, Any]:
    """``mapping`` with ``keys`` first, in that order (any other key after, as it was)."""
    out = {k: mapping[k] for k in keys if k in mapping}
    out.update((k, v) for k, v in mapping.items() if k not in out)
    return out


def rosbag2_metadata(bag: PathLike) -> None:
    """Rewrite the bag's metadata.yaml (as rosbags' writer left it) the way rosbag2 Jazzy
    writes it: :data:`METADATA_KEYS` order in every mapping, ``ros_distro``
    :data:`ROS_DISTRO`; the values are rosbags' (the same fields: counts, times, QoS
    profiles with their policies by name, type description hashes). Written atomically."""
    path = Path(bag) / "metadata.yaml"
    doc = yaml.safe_load(path.read_text(encoding="utf-8"))
    info = dict(doc["rosbag2_bagfile_information"])
    info["ros_distro"] = ROS_DISTRO
    topics = []
    for entry in info.get("topics_with_message_count") or []:
        meta = _ordered(entry["topic_metadata"], _TOPIC_METADATA_KEYS)
        meta["offered_qos_profiles"] = [
            {k: _ordered(v, _TIME_KEYS) if isinstance(v, dict) else v
             for k, v in _ordered(q, _QOS_KEYS).items()}
            for q in meta.get("offered_qos_profiles") or []]
        topics.append(_ordered({**entry, "topic_metadata": meta}, _TOPIC_KEYS))
    info["topics_with_message_count"] = topics
    info["files"] = [_ordered(f, _FILE_KEYS) for f in info.get("files") or []]
    text = yaml.safe_dump({"rosbag2_bagfile_information": _ordered(info, METADATA_KEYS)},
                          sort_keys=False, default_flow_style=False, width=1 << 16)
    atomic_write_text(str(path), text)



class BagWriter:
    """Streaming rosbag2 (MCAP, version 9) writer of serialized messages.

    Usage::

        with BagWriter(path, description={...}) as bag:
            bag.write("/tvc/resolver", raw_cdr_bytes)          # log time = header.stamp
            bag.write("/tvc/profile", raw, t_ns=clock_ns)       # unstamped: give the time

    Topics of :data:`TOPICS` are registered on first use; others need :meth:`add_topic`.
    """

    def __init__(self, path: PathLike, description: Optional[Mapping[str, Any]] = None):
        self.path = Path(path)
        self._description = dict(description or {})
        self._info: Dict[str, Any] = {}
        self._writer: Optional[Writer] = None
        self._connections: Dict[str, Any] = {}
        self.counts: Dict[str, int] = {}
        try:
            writer = Writer(self.path, version=9, storage_plugin=StoragePlugin.MCAP)
            writer.open()
        except Exception as exc:  # rosbags WriterError, OSError
            raise BagWriteError(self.path, f"cannot create bag ({exc})") from None
        self._writer = writer

    # -------------------------------------------------------------- context manager
    def __enter__(self) -> "BagWriter":
        return self

    def __exit__(self, exc_type, exc, tb) -> None:
        self.close()

    @property
    def is_open(self) -> bool:
        """Whether the bag is still open for writing (not yet closed)."""
        return self._writer is not None

    def add_topic(self, topic: str, msgtype: str, qos: str = "lockstep") -> None:
        """Register a topic (done automatically for the contract's topics)."""
        if topic in self._connections:
            return
        writer = self._open_writer()
        try:
            self._connections[topic] = writer.add_connection(
                topic, msgtype, typestore=typestore(), offered_qos_profiles=[_qos(qos)])
        except Exception as exc:
            raise BagWriteError(self.path, f"cannot add topic {topic} ({exc})") from None
        self.counts[topic] = 0

    def connection(self, topic: str) -> Any:
        """The handle of ``topic`` for :meth:`write_to` (registered on first use)."""
        self._open_writer()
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
            self._writer.write(conn, t_ns, raw)
        except Exception as exc:
            raise BagWriteError(self.path, f"cannot write to {conn.topic} ({exc})") from None
        self.counts[conn.topic] += 1

    def write_message(self, topic: str, msg: Any, t_ns: Optional[int] = None) -> None:
        """Serialize a ``rosbags`` message object and append it."""
        conn_type = TOPICS[topic].msgtype if topic in TOPICS else msg.__msgtype__
        raw = typestore().serialize_cdr(msg, conn_type)
        self.write(topic, raw, t_ns)

    def write_json(self, topic: str, obj: Any, t_ns: int) -> None:
        """Append a std_msgs/String holding ``obj`` as JSON (description, events)."""
        String = typestore().types["std_msgs/msg/String"]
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
            rosbag2_metadata(self.path)
        except Exception as exc:
            raise BagWriteError(self.path, f"cannot close bag ({exc})") from None

    def _open_writer(self) -> Writer:
        if self._writer is None:
            raise BagWriteError(self.path, "bag is closed")
        return self._writer


def _samples_as_mapping(samples: Any) -> Dict[str, Any]:
    if hasattr(samples, "signals") and hasattr(samples, "t"):   # a closed_loop.Trace
        out = dict(samples.signals)
        out["t"] = samples.t
        return out
    return dict(samples)


def _checked_samples(path: Path, samples: Any) -> Tuple[np.ndarray, Dict[str, np.ndarray]]:
    """(sample times, signal arrays) of :func:`write_bag`'s ``samples``, checked."""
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
    return t, arrays


class _SampleMessages:
    """The contract's messages of one sample of :func:`write_bag`'s arrays, as ``rosbags``
    message objects, in the order the plant and the controller publish them."""

    def __init__(self, arrays: Mapping[str, np.ndarray]):
        self.arrays = arrays
        types = typestore().types
        self.Time = types["builtin_interfaces/msg/Time"]
        self.Header = types["std_msgs/msg/Header"]
        self.JointState = types["sensor_msgs/msg/JointState"]
        self.V3S = types["geometry_msgs/msg/Vector3Stamped"]
        self.V3 = types["geometry_msgs/msg/Vector3"]
        self.WS = types["geometry_msgs/msg/WrenchStamped"]
        self.Wrench = types["geometry_msgs/msg/Wrench"]
        self.Clock = types["rosgraph_msgs/msg/Clock"]
        self.empty = np.zeros(0, dtype=np.float64)

    def val(self, name: str, k: int) -> float:
        arr = self.arrays.get(name)
        return math.nan if arr is None else float(arr[k])

    def time(self, ns: int) -> Any:
        return self.Time(sec=int(ns // NS_PER_S), nanosec=int(ns % NS_PER_S))

    def header(self, ns: int) -> Any:
        return self.Header(stamp=self.time(ns), frame_id="")

    def vector(self, ns: int, x: float, y: float = 0.0) -> Any:
        return self.V3S(header=self.header(ns), vector=self.V3(x=x, y=y, z=0.0))

    def of_sample(self, k: int, ns: int) -> Iterator[Tuple[str, Any]]:
        """(topic, message) of sample ``k`` (stamp ``ns``); a NaN value is not sent."""
        yield "/clock", self.Clock(clock=self.time(ns))
        x1, v1 = self.val("actuator_position", k), self.val("actuator_velocity", k)
        if not math.isnan(x1):
            yield "/tvc/resolver", self.JointState(
                header=self.header(ns), name=["actuator"], position=np.array([x1]),
                velocity=self.empty if math.isnan(v1) else np.array([v1]), effort=self.empty)
        x2 = self.val("pendulum_position", k)
        if not math.isnan(x2):
            yield "/tvc/string_pot", self.JointState(
                header=self.header(ns), name=["pendulum"], position=np.array([x2]),
                velocity=self.empty, effort=self.empty)
        for name, topic in (("load_force", "/tvc/load_cell"), ("hammer_force", "/tvc/hammer")):
            f = self.val(name, k)
            if not math.isnan(f):
                yield topic, self.WS(header=self.header(ns), wrench=self.Wrench(
                    force=self.V3(x=f, y=0.0, z=0.0), torque=self.V3(x=0.0, y=0.0, z=0.0)))
        for name, topic in (("motor_current", "/tvc/motor_current"),
                            ("motor_voltage", "/tvc/motor_voltage"),
                            ("position_command", "/tvc/position_command")):
            x = self.val(name, k)
            if not math.isnan(x):
                yield topic, self.vector(ns, x)
        ic = self.val("current_command", k)
        if not math.isnan(ic):
            dff = self.val("dff_term", k)
            yield "/tvc/current_command", self.vector(ns, ic, 0.0 if math.isnan(dff) else dff)

    def controller_state(self, k: int) -> Optional[Dict[str, Any]]:
        """The controller state of sample ``k``, if the arrays have one."""
        a = self.arrays
        if "controller_mode" not in a and "dff_enabled" not in a:
            return None
        return {"mode": str(a["controller_mode"][k]) if "controller_mode" in a else "position",
                "dff_enabled": bool(a["dff_enabled"][k]) if "dff_enabled" in a else False,
                "fault": str(a["controller_fault"][k]) if "controller_fault" in a else ""}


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
    t, arrays = _checked_samples(path, samples)
    stamps = np.rint(t * 1e9).astype(np.int64)
    messages = _SampleMessages(arrays)
    desc = dict(description or {})
    with BagWriter(path, desc) as bag:
        if desc and len(t):
            bag.write_json(DESCRIPTION_TOPIC, desc, int(stamps[0]))
        last_state = None
        for k in range(len(t)):
            ns = int(stamps[k])
            for topic, msg in messages.of_sample(k, ns):
                bag.write_message(topic, msg)          # log time: its stamp
            state = messages.controller_state(k)
            if state is not None and state != last_state:
                bag.write_json("/tvc/controller_state", dict(state, t=float(t[k])), ns)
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


FieldPath = List[Tuple[str, Union[None, int, str]]]


def _compile_path(path: str) -> FieldPath:
    parts: FieldPath = []
    for part in path.split("."):
        if "[" in part:
            name, _, rest = part.partition("[")
            index = rest.rstrip("]")
            parts.append((name, int(index) if index.lstrip("-").isdigit() else index))
        else:
            parts.append((part, None))
    return parts


def _extract(msg: Any, compiled: FieldPath) -> float:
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


#: The contract's fixed-layout message types, decoded straight from their CDR bytes
#: (:mod:`tvc_common.cdr`) instead of a typestore object per message: the field of each
#: compiled path's first part -> which of the decoder's values it reads.
_VECTOR_FIELDS = {("vector", None): "", ("wrench", None): "force"}
_AXES = {"x": 1, "y": 2, "z": 3}


def _fast_decoder(msgtype: str, paths: Sequence[FieldPath]) -> Optional[Callable]:
    """A function ``raw -> (stamp ns, [value per path])`` for the contract's fixed-layout
    messages, or None where only the typestore can decode (any other type or path). It
    raises on a message it cannot decode; the caller then asks the typestore, so an error
    reads as the typestore's."""
    if msgtype == "sensor_msgs/msg/JointState":
        picks = []
        for path in paths:
            if len(path) != 1 or path[0][0] not in ("position", "velocity") or \
                    path[0][1] is None:
                return None
            picks.append((0 if path[0][0] == "position" else 1, path[0][1]))

        def joint_state(raw):
            stamp, names, pos, vel = cdr.decode_joint_state_arrays(raw)
            out = []
            for which, index in picks:
                arr = pos if which == 0 else vel
                if isinstance(index, str):           # a joint by name
                    index = names.index(index) if index in names else len(arr)
                out.append(arr[index] if 0 <= index < len(arr) else math.nan)
            return stamp, out
        return joint_state
    if msgtype in ("geometry_msgs/msg/Vector3Stamped", "geometry_msgs/msg/WrenchStamped"):
        first = "vector" if msgtype.endswith("Vector3Stamped") else "wrench"
        axes = []
        for path in paths:
            inner = [p for p, _ in path]
            want = [first, "x"] if first == "vector" else [first, "force", "x"]
            if len(inner) != len(want) or inner[:-1] != want[:-1] or \
                    inner[-1] not in _AXES or any(i is not None for _, i in path):
                return None
            axes.append(_AXES[inner[-1]])

        def vector(raw):
            v = cdr.decode_first_vector(raw)
            return v[0], [v[a] for a in axes]
        return vector
    return None


#: Read single-file MCAP bags with :mod:`.mcap_stream` (False: always rosbags' reader; a
#: test compares the two).
STREAM_MCAP = True
#: Decode the fixed-layout messages without the typestore (False: every message through it;
#: a test compares the two).
FAST_DECODE = True


def wanted_topics(mapping: Mapping[str, Tuple[str, str]]) -> Set[str]:
    """The topics :func:`recording_from_messages` reads for ``mapping``: the mapped signals'
    and the event topics."""
    return {topic for topic, _ in mapping.values()} | set(EVENT_TOPICS)


def recording_from_messages(messages: Iterable[RawMessage],
                            mapping: Optional[Mapping[str, Tuple[str, str]]] = None, *,
                            path: PathLike = "ros",
                            description: Optional[Mapping[str, Any]] = None) -> Recording:
    """A :class:`Recording` from serialized messages, in the order recorded or received.

    This is how :func:`read_bag` reads a bag and how the estimator node reads what it
    received, so the two cannot differ: every message decoded with the Jazzy typestore, the
    mapped fields extracted (a NaN is no sample), sorted by ``header.stamp`` (log time for a
    message without a header), one sample per stamp (the first of a re-sent sample kept);
    ``/tvc/description`` messages set the description, ``/tvc/controller_state`` gives
    :data:`STATE_SIGNALS` (one sample per message, at its log time).

    Parameters
    ----------
    messages : ``(topic, message type, log time ns, CDR bytes)``, or
        :class:`~.mcap_stream.Batch` es of them (one topic's messages of a chunk, decoded at
        once where they share a layout); topics outside :func:`wanted_topics` are skipped.
    mapping : signal -> (topic, field path); default :data:`DEFAULT_MAPPING`.
    path : names the source in the Recording and in errors.
    description : the metadata's description, overridden by description messages as in a bag.

    Raises :class:`BagReadError` (naming ``path``) for a message that does not decode or a
    field its type does not have.
    """
    mapping = dict(DEFAULT_MAPPING if mapping is None else mapping)
    rec = Recording(path=str(path), description=dict(description or {}))
    ts = typestore()
    by_topic: Dict[str, List[Tuple[str, FieldPath]]] = {}
    for signal, (topic, fpath) in mapping.items():
        by_topic.setdefault(topic, []).append((signal, _compile_path(fpath)))
    wanted = wanted_topics(mapping)
    stamps: Dict[str, List[int]] = {s: [] for s in mapping}
    values: Dict[str, List[float]] = {s: [] for s in mapping}
    states: List[Tuple[int, Dict[str, Any]]] = []
    fast: Dict[Tuple[str, str], Optional[Callable]] = {}
    pieces: Dict[str, List[Tuple[np.ndarray, np.ndarray]]] = {s: [] for s in mapping}
    for item in _unbatched(messages, by_topic, rec, stamps, values, pieces):
        topic, msgtype, log_ns, raw = item
        if topic not in wanted:
            continue
        if topic in by_topic and topic not in EVENT_TOPICS:
            key = (topic, msgtype)
            if key not in fast:
                fast[key] = _fast_decoder(msgtype, [c for _, c in by_topic[topic]]) \
                    if FAST_DECODE else None
            decode = fast[key]
            if decode is not None:
                try:
                    ns, vals = decode(raw)
                except (struct.error, IndexError, ValueError):
                    pass            # the typestore below says what is wrong with it
                else:
                    for (signal, _), v in zip(by_topic[topic], vals):
                        _keep(rec, stamps, values, signal, ns, v)
                    continue
        try:
            msg = ts.deserialize_cdr(raw, msgtype)
        except Exception as exc:
            raise BagReadError(path, f"cannot decode a {msgtype} message on {topic} at "
                                     f"t={log_ns * 1e-9:.9g} s ({exc})") from None
        if topic in EVENT_TOPICS:
            payload = _json_or_text(getattr(msg, "data", ""))
            rec.events.setdefault(topic, []).append((log_ns * 1e-9, payload))
            if topic == DESCRIPTION_TOPIC and isinstance(payload, dict):
                rec.description = payload
            elif topic == "/tvc/controller_state" and isinstance(payload, dict):
                states.append((log_ns, payload))
        if topic in by_topic:
            header = getattr(msg, "header", None)
            ns = (header.stamp.sec * NS_PER_S + header.stamp.nanosec
                  if header is not None else log_ns)
            for signal, compiled in by_topic[topic]:
                try:
                    v = _extract(msg, compiled)
                except (AttributeError, TypeError, ValueError) as exc:
                    raise BagReadError(path, f"signal {signal}: field {mapping[signal][1]!r} "
                                             f"not in {msgtype} ({exc})") from None
                _keep(rec, stamps, values, signal, ns, v)
    _flush(stamps, values, pieces)
    _set_signals(rec, pieces)
    _set_controller_state(rec, states)
    return rec


def _flush(stamps: Dict[str, List[int]], values: Dict[str, List[float]],
           pieces: Dict[str, List[Tuple[np.ndarray, np.ndarray]]]) -> None:
    """The samples decoded one by one so far, as a piece after those before them."""
    for signal, st in stamps.items():
        if st:
            pieces[signal].append((np.asarray(st, dtype=np.int64),
                                   np.asarray(values[signal], dtype=float)))
            st.clear()
            values[signal].clear()


def _unbatched(messages, by_topic, rec: Recording, stamps, values, pieces):
    """The messages, with each :class:`~.mcap_stream.Batch` of a mapped signal topic decoded
    at once where its messages share one layout (its samples go to ``pieces`` in order);
    any other batch, and every single message, passes on to be decoded one by one."""
    for item in messages:
        if not isinstance(item, mcap_stream.Batch):
            yield item
            continue
        got = _decode_batch(item, by_topic.get(item.topic)) \
            if FAST_DECODE and item.topic in by_topic and item.topic not in EVENT_TOPICS \
            else None
        if got is None:
            yield from item.messages()
            continue
        _flush(stamps, values, pieces)
        ns, vals = got
        for (signal, _), v in zip(by_topic[item.topic], vals):
            ok = ~np.isnan(v)
            if not ok.all():
                nan = rec.info.setdefault("nan_samples", {})
                nan[signal] = nan.get(signal, 0) + int((~ok).sum())
            pieces[signal].append((ns[ok], v[ok]))


def _decode_batch(batch, paths) -> Optional[Tuple[np.ndarray, List[np.ndarray]]]:
    """(header stamps [ns], one value array per mapped path) of a batch of the contract's
    fixed-layout messages whose layout bytes all equal the first message's (then every value
    sits at the same offset: one gather), or None to decode them one by one."""
    n = int(batch.lengths.size)
    if n < 2 or paths is None or np.any(batch.lengths != batch.lengths[0]):
        return None
    size = int(batch.lengths[0])
    buf = np.frombuffer(batch.buf, dtype=np.uint8)
    first = bytes(buf[batch.offsets[0]:batch.offsets[0] + size])
    if size < 16 or first[1] != 1:               # little-endian CDR only
        return None
    compiled = [c for _, c in paths]
    try:
        offsets, fixed = _value_offsets(batch.msgtype, first, compiled)
    except (struct.error, IndexError, ValueError):
        return None
    if offsets is None or any(o is not None and o + 8 > size for o in offsets):
        return None
    rows = buf[batch.offsets[:, None] + np.arange(size)[None, :]]
    if np.any(rows[:, 1] != 1):
        return None
    for a, b in fixed:
        if np.any(rows[:, a:b] != rows[0, a:b]):
            return None
    sec = np.ascontiguousarray(rows[:, 4:8]).view("<i4")[:, 0].astype(np.int64)
    nsec = np.ascontiguousarray(rows[:, 8:12]).view("<u4")[:, 0].astype(np.int64)
    vals = [np.full(n, math.nan) if o is None else
            np.ascontiguousarray(rows[:, o:o + 8]).view("<f8")[:, 0].astype(float)
            for o in offsets]
    return sec * NS_PER_S + nsec, vals


def _value_offsets(msgtype: str, first: bytes, compiled: Sequence[FieldPath]):
    """Byte offset of each mapped path's value in ``first`` (None: the message has no such
    element, a NaN), and the layout's byte ranges; (None, []) where only the typestore or the
    per-message decoder can tell."""
    if msgtype == "sensor_msgs/msg/JointState":
        names, pos, vel, fixed = cdr.joint_state_layout(first)
        out = []
        for path in compiled:
            if len(path) != 1 or path[0][0] not in ("position", "velocity") or \
                    path[0][1] is None:
                return None, []
            arr = pos if path[0][0] == "position" else vel
            index = path[0][1]
            if isinstance(index, str):
                index = names.index(index) if index in names else len(arr)
            out.append(arr[index] if 0 <= index < len(arr) else None)
        return out, fixed
    if msgtype in ("geometry_msgs/msg/Vector3Stamped", "geometry_msgs/msg/WrenchStamped"):
        if _fast_decoder(msgtype, compiled) is None:
            return None, []
        x, fixed = cdr.first_vector_layout(first)
        return [x + 8 * (_AXES[path[-1][0]] - 1) for path in compiled], fixed
    return None, []


def _keep(rec: Recording, stamps: Dict[str, List[int]], values: Dict[str, List[float]],
          signal: str, ns: int, v: float) -> None:
    """One sample of ``signal``; a NaN is no sample, counted so that recording.quality can
    say so."""
    if not math.isnan(v):
        stamps[signal].append(ns)
        values[signal].append(v)
    else:
        nan = rec.info.setdefault("nan_samples", {})
        nan[signal] = nan.get(signal, 0) + 1


def _set_signals(rec: Recording,
                 pieces: Mapping[str, List[Tuple[np.ndarray, np.ndarray]]]) -> None:
    """Sorted by stamp, one sample per stamp (the first received of a re-sent one)."""
    for signal, parts in pieces.items():
        if not parts:
            continue
        s = np.concatenate([p[0] for p in parts]).astype(np.int64)
        v = np.concatenate([p[1] for p in parts]).astype(float)
        if not s.size:
            continue
        order = np.argsort(s, kind="stable")
        s, v = s[order], v[order]
        s_all, v_all = s, v
        s, first = np.unique(s, return_index=True)     # a re-sent sample once
        v = v[first]
        if s.size < s_all.size:
            # counted (and how many differ from the kept one) for recording.quality
            kept = np.repeat(v, np.diff(np.append(first, s_all.size)))
            differing = int(np.sum(~((v_all == kept) | (np.isnan(v_all) & np.isnan(kept)))))
            rec.info.setdefault("duplicates", {})[signal] = (int(s_all.size - s.size),
                                                             differing)
        rec.stamps_ns[signal] = s
        rec.signals[signal] = (s * 1e-9, v)


def _set_controller_state(rec: Recording, states: List[Tuple[int, Dict[str, Any]]]) -> None:
    """:data:`STATE_SIGNALS` from the ``/tvc/controller_state`` payloads."""
    if not states:
        return
    s = np.asarray([ns for ns, _ in states], dtype=np.int64)
    for name in STATE_SIGNALS:
        rec.stamps_ns[name] = s
    tt = s * 1e-9
    payloads = [p for _, p in states]
    rec.signals["controller_mode"] = (tt, np.array([str(p.get("mode", "")) for p in payloads],
                                                   dtype=object))
    rec.signals["dff_enabled"] = (tt, np.array([bool(p.get("dff_enabled", False))
                                                for p in payloads]))
    rec.signals["controller_fault"] = (tt, np.array([str(p.get("fault", "")) for p in payloads],
                                                    dtype=object))


def _metadata(reader: Reader) -> Tuple[Dict[str, Any], Dict[str, Any]]:
    """(description, info) from the bag's metadata ``custom_data``."""
    return _metadata_from_custom(bag_custom_data(reader))


def _streamable(path: Path) -> Optional[Tuple[Path, Dict[str, str]]]:
    """(the MCAP file, the metadata's ``custom_data``) of a bag directory whose
    metadata.yaml names one uncompressed MCAP file, read with the C YAML loader; None for
    any other bag (rosbags' reader takes it)."""
    meta = path / "metadata.yaml"
    if not meta.is_file():
        return None
    try:
        with open(meta, encoding="utf-8") as fh:
            doc = yaml.load(fh, Loader=getattr(yaml, "CSafeLoader", yaml.SafeLoader))
        info = doc["rosbag2_bagfile_information"]
        files = list(info.get("relative_file_paths") or [])
        if info.get("storage_identifier") != "mcap" or info.get("compression_mode") or \
                len(files) != 1 or not str(files[0]).endswith(".mcap"):
            return None
        custom = {str(k): str(v) for k, v in (info.get("custom_data") or {}).items()}
    except (OSError, yaml.YAMLError, KeyError, TypeError, AttributeError):
        return None
    mcap = path / str(files[0])
    return (mcap, custom) if mcap.is_file() else None


def _metadata_from_custom(custom: Mapping[str, str]
                          ) -> Tuple[Dict[str, Any], Dict[str, Any]]:
    """(description, info) from a bag's metadata ``custom_data``."""
    description: Dict[str, Any] = {}
    info: Dict[str, Any] = {}
    if DESCRIPTION_KEY in custom:
        description = dict(_json_or_text(custom[DESCRIPTION_KEY]) or {})
    if RECORDER_KEY in custom:
        info = dict(_json_or_text(custom[RECORDER_KEY]) or {})
    if str(custom.get(INCOMPLETE_KEY, "")).lower() == "true":   # tvc-bag-recover
        last = str(custom.get(LAST_STAMP_KEY, ""))
        info.update(incomplete=True, incomplete_reason=str(custom.get(REASON_KEY, "")),
                    last_stamp_ns=int(last) if last.isdigit() else None)
    return description, info


#: What to do with a bag that does not open or decode: tvc-bag-recover keeps what is whole.
_RECOVER_HINT = ("tvc-bag-recover {bag} makes it readable with what is whole (the original "
                 "kept as {bag}.broken)")


def _has_mcap(path: Path) -> bool:
    """Whether ``path`` is an .mcap file or a directory holding one (what tvc-bag-recover
    takes)."""
    return path.suffix == ".mcap" or (path.is_dir() and any(path.glob("*.mcap")))


def _with_recover_hint(exc: BagReadError, path: Path) -> BagReadError:
    """A message that does not decode (a flipped bit in a chunk without a CRC, a file cut in
    a record): the same line, with what to do."""
    if not exc.reason.startswith("cannot decode") or "tvc-bag-recover" in exc.reason:
        return exc
    return BagReadError(path, f"{exc.reason}: the bag is damaged; "
                              f"{_RECOVER_HINT.format(bag=path)}")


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
    wanted = wanted_topics(mapping)
    stream = _streamable(path) if STREAM_MCAP and path.is_dir() else None
    if stream is not None:
        description, info = _metadata_from_custom(stream[1])
        try:
            rec = recording_from_messages(mcap_stream.iter_batches(stream[0], wanted),
                                          mapping, path=path, description=description)
            rec.info = {**rec.info, **info}
            return rec
        except mcap_stream.Damaged as exc:
            raise BagReadError(path, f"{exc}: the file is damaged (a flipped bit?); "
                                     f"{_RECOVER_HINT.format(bag=path)}") from None
        except BagReadError as exc:
            raise _with_recover_hint(exc, path) from None
        except (mcap_stream.Unsupported, struct.error, IndexError, ValueError):
            pass                    # read by rosbags below, whole, and its errors said
        except OSError as exc:
            raise BagReadError(path, f"cannot read bag ({exc})") from None
    try:
        reader = Reader(path)
        reader.open()
    except Exception as exc:
        hint = f"; {_RECOVER_HINT.format(bag=path)}" if _has_mcap(path) else ""
        raise BagReadError(path, f"cannot open bag ({exc}){hint}") from None
    try:
        description, info = _metadata(reader)
        conns = [c for c in reader.connections if c.topic in wanted]
        messages = ((conn.topic, conn.msgtype, log_ns, raw)
                    for conn, log_ns, raw in reader.messages(connections=conns))
        rec = recording_from_messages(messages, mapping, path=path, description=description)
        rec.info = {**rec.info, **info}       # what reading counted, and the metadata's
    except BagReadError as exc:
        raise _with_recover_hint(exc, path) from None
    except BagError:
        raise
    except Exception as exc:
        raise BagReadError(path, f"cannot read bag ({type(exc).__name__}: {exc})") from None
    finally:
        try:
            reader.close()
        except Exception:
            pass
    return rec
