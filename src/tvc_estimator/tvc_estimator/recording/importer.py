"""Data-acquisition files (CSV, MATLAB .mat v5/v7/v7.3, LabVIEW TDMS) -> rosbag2 bags in the
suite's topic contract.

A mapping (YAML file or dict) says which column or variable is which signal of the signal
table (:data:`tvc_estimator.recording.bag.DEFAULT_MAPPING`), its scale (and offset) to SI, and the
time base. The bag is written with :func:`tvc_estimator.recording.bag.write_bag`, so everything
downstream (estimator, diagnosis, replay, plots) reads it like a recorded run. Pure: numpy,
scipy.io, h5py, npTDMS, csv, yaml; no ROS.

Mapping format (every key but ``signals`` and a time base optional)::

    format: mat                 # csv | mat | tdms; default from the extension
                                # (.csv .tsv .txt .dat | .mat | .tdms)
    csv: {delimiter: ",", header: auto, comment: "#", skip_rows: 0}
    units: mapping              # mapping: each signal's unit: only; file: also the unit the
                                # file gives (a CSV's units row after the header, e.g.
                                # "s, in, lbf, A, V"; a TDMS channel's unit_string)
    time: {variable: t, scale: 1.0}        # a column/variable of times, scaled to s
    # time: {sample_rate: 1000.0}          # or a rate [Hz] (or period: 0.001 [s])
    # time: {waveform: rack/stroke}        # or a TDMS channel's waveform timing
    #                                      # (wf_increment, wf_start_offset)
    #   uniform: auto    # auto: stamps put on the exact grid k*dt when they jitter < 1 % of
    #                    # dt (the diagnosis reads bags on that grid); true: always; false: never
    signals:
      actuator_position: {variable: qm, scale: 1.0}        # .mat variable (dotted for structs)
      motor_current:     {column: "I_mot [mA]", scale: 1.0e-3}   # CSV header name ...
      load_force:        {column: 3, scale: -1.0, offset: 0.0}   # ... or 0-based index
      pendulum_position: {column: x2, unit: in}   # converted to SI: (v*scale+offset)*0.0254
    # a .mat matrix: {variable: data, column: 2}; a TDMS channel: {variable: group/channel}
    nan: error                  # error | skip (NaN samples are left out of the bag)
    description:                # the bag's /tvc/description; {variable: x} -> the file's scalar
      rig: rigid
      drive_gain_N_per_V: {variable: gtau}

A ``unit:`` (tvc_common.units.DAQ_UNITS: in, mm, lbf, kN, mA, ms ...) converts the value
after scale and offset, which are then in the file's unit; without one, scale and offset
give SI. A unit of the wrong quantity (lbf for a position) or unknown is one error line; so
is a units row that disagrees with the mapping's unit.

Times are shifted to start at 0 (sim time, like the suite's runs); the original first time is
kept in the description (``import.time.t0_s``).

Every problem is an :class:`~tvc_estimator.recording.import_mapping.ImportFailed` with one
line: the file, what is wrong, what to do. Bags are written atomically: into a temporary
directory beside the target, then renamed. The mapping is validated by
:mod:`~tvc_estimator.recording.import_mapping`, the files are read by
:mod:`~tvc_estimator.recording.sources`.
"""

from __future__ import annotations

import hashlib
import math
import os
import shutil
import tempfile
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Dict, List, Mapping, Optional, Sequence, Tuple, Union

import numpy as np

from tvc_common.contract import SIGNAL_UNITS
from tvc_common.errors import BagError
from tvc_common.progress import Progress
from tvc_common.trace import Trace
from tvc_estimator.recording.bag import write_bag
from tvc_estimator.recording.import_mapping import (
    ImportFailed,
    ImportMapping,
    SignalSpec,
    load_mapping,
    si_factor,
)
from tvc_estimator.recording.sources import SourceTable, read_source

__all__ = ["ImportResult", "EMPS_MAPPING", "convert", "trace_from_file", "import_file",
           "import_files"]

PathLike = Union[str, "os.PathLike[str]"]
MappingLike = Union[PathLike, Mapping[str, Any], ImportMapping]

#: jitter (fraction of the period) below which ``uniform: auto`` puts stamps on the grid
SNAP_TOLERANCE = 0.01


#: The EMPS benchmark (DATA_EMPS.mat), identical to config/emps_mapping.yaml.
EMPS_MAPPING: Dict[str, Any] = {
    "format": "mat",
    "time": {"variable": "t", "scale": 1.0, "uniform": "auto"},
    "signals": {
        "actuator_position": {"variable": "qm", "scale": 1.0},
        "position_command": {"variable": "qg", "scale": 1.0},
        "motor_voltage": {"variable": "vir", "scale": 1.0},
    },
    "nan": "error",
    "description": {
        "rig": "rigid",
        "source": "EMPS",
        "experiment": "rigid_axis",
        "drive_gain_N_per_V": {"variable": "gtau"},
        "drive_force": "motor_voltage * drive_gain_N_per_V",
        "controller": {"kind": "cascaded_p_pv", "kp": {"variable": "kp"},
                       "kv": {"variable": "kv"}, "v_saturation_V": 10.0, "period_s": 0.001,
                       "law": "v = kp*kv*(qg - qm) - kv*dq; dq(k) = (qf(k)-qf(k-1))/dt, "
                              "qf(k) = 0.5*qm(k) + 0.5*qm(k-1)"},
        "encoder_resolution_m": 5.0e-8,
        "citation": "A. Janot, M. Gautier, M. Brunot, Data Set and Reference Models of EMPS, "
                    "Nonlinear System Identification Benchmarks workshop, 2019",
    },
}


# ------------------------------------------------------------------------------------------
# conversion
# ------------------------------------------------------------------------------------------

def convert(path: PathLike, mapping: MappingLike
            ) -> Tuple[Dict[str, np.ndarray], Dict[str, Any]]:
    """Read ``path`` through ``mapping``: (samples for :func:`bag_io.write_bag`, description).

    ``samples`` has ``"t"`` (s, from 0) and the mapped signals in SI.
    """
    m = load_mapping(mapping)
    path = os.fspath(path)
    table = read_source(path, m)
    try:
        return _convert(path, m, table, SIGNAL_UNITS)
    finally:
        if table.h5 is not None:
            table.h5.close()


def trace_from_file(path: str, mapping: Optional[MappingLike] = None) -> Trace:
    """A CSV/.mat/TDMS file read straight into a :class:`~tvc_common.trace.Trace` (no bag):
    through ``mapping``; a .mat file through :data:`EMPS_MAPPING` unless told otherwise."""
    if not os.path.exists(path):
        raise ImportFailed(f"{path}: no such file; check the path")
    if mapping is None and not path.lower().endswith(".mat"):
        raise ImportFailed(f"{path}: a CSV or TDMS file needs --mapping")
    samples, desc = convert(path, mapping if mapping is not None else EMPS_MAPPING)
    t = samples.pop("t")
    return Trace(t=t, signals=samples, description=desc)


def _convert(path: str, m: ImportMapping, table: SourceTable, units: Mapping[str, str]
             ) -> Tuple[Dict[str, np.ndarray], Dict[str, Any]]:
    columns: Dict[str, np.ndarray] = {}
    labels: Dict[str, str] = {}
    converted: Dict[str, Tuple[Optional[str], float]] = {}
    for name, spec in m.signals.items():
        values, _ = table.vector(spec)
        labels[name] = table.describe(spec)
        converted[name] = _unit(path, m, table, spec, labels[name], units.get(name, ""))
        columns[name] = (values * spec.scale + spec.offset) * converted[name][1]
    t_raw = None
    if m.waveform:
        t_raw = table.waveform_time(m.time)
        labels["t"] = f"waveform timing of channel {m.time.source!r}"
    elif m.time is not None:
        t_raw, _ = table.vector(m.time)
        labels["t"] = table.describe(m.time)
        converted["t"] = _unit(path, m, table, m.time, labels["t"], "s")
    n = _common_length(path, t_raw, columns, labels)
    t, time_info = _time_axis(path, m, table, t_raw, labels["t"] if t_raw is not None else "",
                              n, converted.get("t", (None, 1.0)))
    nan_info = _nan_samples(path, m, table, columns, labels)
    samples: Dict[str, np.ndarray] = {"t": t, **columns}
    desc = _resolve_description(m.description, table, path)
    desc = dict(desc)
    desc["import"] = {
        "source_file": os.path.basename(path),
        "source_sha256_16": _sha16(path),
        "format": table.kind,
        "mapping": m.where,
        "samples": int(n),
        "time": time_info,
        "signals": {name: {"from": labels[name], "scale": m.signals[name].scale,
                           "offset": m.signals[name].offset, "unit": units.get(name, ""),
                           **({"file_unit": converted[name][0],
                               "unit_factor": converted[name][1]}
                              if converted[name][0] is not None else {})}
                    for name in columns},
        **({"nan_skipped": nan_info} if nan_info else {}),
    }
    return samples, desc


def _unit(path: str, m: ImportMapping, table: SourceTable, spec: SignalSpec, label: str,
          si_unit: str) -> Tuple[Optional[str], float]:
    """(the file's unit of ``spec``, its factor to ``si_unit``): the mapping's ``unit:``, and
    with ``units: file`` the file's own (which must agree with the mapping's when both are
    given); (None, 1.0) when neither says."""
    what = f"{path}: {label} (for {spec.signal})"
    factor = si_factor(spec.unit, si_unit, what)
    if m.units != "file":
        return spec.unit, factor
    from_file, where = table.file_unit(spec)
    if from_file is None:
        return spec.unit, factor
    file_factor = si_factor(from_file, si_unit, f"{what}, {where}")
    if spec.unit is not None and file_factor != factor:
        raise ImportFailed(f"{what} is in {from_file!r} by {where} but the mapping says "
                           f"unit: {spec.unit}; fix one of them")
    return from_file, file_factor


def _common_length(path: str, t_raw: Optional[np.ndarray], columns: Mapping[str, np.ndarray],
                   labels: Mapping[str, str]) -> int:
    """The one length of the time base and every mapped column (at least 2 samples)."""
    lengths = {"time " + labels["t"]: t_raw.size} if t_raw is not None else {}
    lengths.update({f"{n} ({labels[n]})": v.size for n, v in columns.items()})
    if len(set(lengths.values())) > 1:
        parts = ", ".join(f"{k} has {v}" for k, v in lengths.items())
        raise ImportFailed(f"{path}: columns of different lengths: {parts} samples; every "
                           "mapped column must have one value per sample")
    n = next(iter(lengths.values()))
    if n < 2:
        raise ImportFailed(f"{path}: only {n} sample(s); nothing to import")
    return n


def _time_axis(path: str, m: ImportMapping, table: SourceTable, t_raw: Optional[np.ndarray],
               label: str, n: int, unit: Tuple[Optional[str], float] = (None, 1.0)
               ) -> Tuple[np.ndarray, Dict[str, Any]]:
    """Sample times from 0 s (the recorded times, or the sample rate's), put on the exact
    grid of whole nanoseconds when they are (nearly) uniform; and how, for the description."""
    time_info: Dict[str, Any] = {}
    if t_raw is not None:
        t = (t_raw * m.time.scale + m.time.offset) * unit[1]
        bad = ~np.isfinite(t)
        if bad.any():
            k = int(np.argmax(bad))
            raise ImportFailed(f"{path}: time base {label} has {int(bad.sum())} NaN/inf "
                               f"value(s), first at {table.sample_where(k)}; clean the file "
                               "or give time: {sample_rate: HZ}")
        dt = np.diff(t)
        if np.any(dt <= 0):
            k = int(np.argmax(dt <= 0)) + 1
            raise ImportFailed(f"{path}: time base {label} is not increasing at "
                               f"{table.sample_where(k)}: t = {t[k - 1]:.9g} s then "
                               f"{t[k]:.9g} s; sort or fix the file, or give time: "
                               "{sample_rate: HZ}")
        t0 = float(t[0])
        t = t - t0
        time_info = {"from": label, "scale": m.time.scale, "t0_s": t0,
                     **({"file_unit": unit[0]} if unit[0] is not None else {})}
    else:
        t = np.arange(n) / m.sample_rate
        time_info = {"sample_rate_hz": m.sample_rate}
    # a uniform grid in whole nanoseconds when the stamps are (nearly) uniform
    period_ns = int(round(float(t[-1]) / (n - 1) * 1e9))
    grid = np.arange(n) * (period_ns * 1e-9)
    jitter = float(np.max(np.abs(t - grid))) if period_ns > 0 else math.inf
    if m.uniform == "true" or (m.uniform == "auto" and period_ns > 0
                               and jitter <= SNAP_TOLERANCE * period_ns * 1e-9):
        if period_ns <= 0 or jitter >= 0.5 * period_ns * 1e-9:
            raise ImportFailed(f"{path}: time base jitters by {jitter:.3g} s, half a sample "
                               "or more; set time: {uniform: false} to keep the stamps")
        t = grid
        time_info.update(uniform=True, period_s=period_ns * 1e-9, max_jitter_s=jitter)
    else:
        time_info.update(uniform=False, median_period_s=float(np.median(np.diff(t))))
    return t, time_info


def _nan_samples(path: str, m: ImportMapping, table: SourceTable,
                 columns: Mapping[str, np.ndarray], labels: Mapping[str, str]) -> Dict[str, int]:
    """NaN samples per column, left for the bag writer to skip (``nan: skip``); an error
    otherwise, and for infinities always."""
    nan_info: Dict[str, int] = {}
    for name, values in columns.items():
        bad = ~np.isfinite(values)
        if bad.any():
            k = int(np.argmax(bad))
            if m.nan == "error" or np.isinf(values).any():
                raise ImportFailed(f"{path}: {name} ({labels[name]}) has {int(bad.sum())} "
                                   f"NaN/inf sample(s), first at {table.sample_where(k)}; "
                                   "clean the file, or set nan: skip in the mapping to leave "
                                   "those samples out")
            nan_info[name] = int(bad.sum())
    return nan_info


def _resolve_description(obj: Any, table: SourceTable, path: str) -> Any:
    """Replace ``{variable: name}`` (optionally with scale) by the file's scalar."""
    if isinstance(obj, Mapping):
        keys = set(obj)
        if "variable" in keys and keys <= {"variable", "scale", "unit", "note"}:
            if table.kind != "mat":
                raise ImportFailed(f"{path}: description uses {{variable: {obj['variable']}}}, "
                                   "which only .mat files have; write the value itself")
            spec = SignalSpec(signal=f"description {obj['variable']}",
                              source=str(obj["variable"]))
            value = float(table.mat_variable(spec, scalar=True))
            return value * float(obj.get("scale", 1.0))
        return {k: _resolve_description(v, table, path) for k, v in obj.items()}
    if isinstance(obj, list):
        return [_resolve_description(v, table, path) for v in obj]
    return obj


def _sha16(path: str) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as fh:
        for chunk in iter(lambda: fh.read(1 << 20), b""):
            h.update(chunk)
    return h.hexdigest()[:16]


# ------------------------------------------------------------------------------------------
# writing bags
# ------------------------------------------------------------------------------------------

@dataclass
class ImportResult:
    """The outcome of importing one source file: the bag written (or the error), its samples,
    duration [s] and signals."""

    source: str
    bag: Optional[str] = None
    error: Optional[str] = None
    samples: int = 0
    duration_s: float = 0.0
    signals: Tuple[str, ...] = ()

    @property
    def ok(self) -> bool:
        """Whether the import succeeded (no error)."""
        return self.error is None


def import_file(path: PathLike, mapping: MappingLike,
                out: PathLike, overwrite: bool = False) -> ImportResult:
    """Convert ``path`` and write the bag at ``out`` (a bag directory) atomically.

    Raises :class:`ImportFailed`.
    """
    src = os.fspath(path)
    out = Path(out)
    if out.exists() and not overwrite:
        raise ImportFailed(f"{src}: output {out} exists; remove it or pass --force")
    samples, desc = convert(src, mapping)
    parent = out.parent
    try:
        parent.mkdir(parents=True, exist_ok=True)
        tmp = tempfile.mkdtemp(dir=parent, prefix=f".tmp-{out.name}-")
    except OSError as exc:
        raise ImportFailed(f"{src}: cannot create {parent} ({exc.strerror})") from None
    try:
        staged = Path(tmp) / out.name       # rosbags names the .mcap after the directory
        try:
            write_bag(staged, samples, desc)
        except BagError as exc:
            raise ImportFailed(f"{src}: cannot write the bag ({exc.reason})") from None
        try:
            if out.exists():
                old = Path(tempfile.mkdtemp(dir=parent, prefix=f".old-{out.name}-"))
                os.rename(out, old / out.name)
                os.rename(staged, out)
                shutil.rmtree(old, ignore_errors=True)
            else:
                os.rename(staged, out)
        except OSError as exc:
            raise ImportFailed(f"{src}: cannot move the bag to {out} ({exc.strerror})") from None
    finally:
        shutil.rmtree(tmp, ignore_errors=True)
    t = samples["t"]
    return ImportResult(source=src, bag=str(out), samples=int(t.size),
                        duration_s=float(t[-1] - t[0]),
                        signals=tuple(k for k in samples if k != "t"))


def file_work(path: PathLike) -> float:
    """How much work importing ``path`` is, for a progress display: its size in bytes (at
    least 1; a file that cannot be read weighs 1)."""
    try:
        return float(max(1, os.path.getsize(path)))
    except OSError:
        return 1.0


def import_files(paths: Sequence[PathLike],
                 mapping: MappingLike,
                 out_dir: PathLike, overwrite: bool = False,
                 progress: Optional[Progress] = None) -> List[ImportResult]:
    """Import each file to ``out_dir/<file stem>``; a bad file is reported in its result and
    the others go on. (A bad mapping raises :class:`ImportFailed` before any file.)
    ``progress``: told of each file started (weighing :func:`file_work`) and done."""
    m = load_mapping(mapping)
    results: List[ImportResult] = []
    used: Dict[str, str] = {}
    for p in paths:
        src = os.fspath(p)
        name = Path(src).stem or "bag"
        if progress is not None:
            progress.start(src, work=file_work(src))
        if name in used:
            results.append(ImportResult(source=src, error=(
                f"{src}: output name {name!r} already used by {used[name]} in this batch; "
                "rename one of the files or import them separately")))
        else:
            used[name] = src
            try:
                results.append(import_file(src, m, Path(out_dir) / name, overwrite))
            except ImportFailed as exc:
                results.append(ImportResult(source=src, error=str(exc)))
        if progress is not None:
            progress.done(src)
    return results
