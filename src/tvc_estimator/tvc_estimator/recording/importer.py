"""Data-acquisition files (CSV, MATLAB .mat) -> rosbag2 bags in the suite's topic contract.

A mapping (YAML file or dict) says which column or variable is which signal of the signal
table (:data:`tvc_estimator.recording.bag.DEFAULT_MAPPING`), its scale (and offset) to SI, and the
time base. The bag is written with :func:`tvc_estimator.recording.bag.write_bag`, so everything
downstream (estimator, diagnosis, replay, plots) reads it like a recorded run. Pure: numpy,
scipy.io, csv, yaml; no ROS.

Mapping format (every key but ``signals`` and a time base optional)::

    format: mat                 # csv | mat; default from the extension (.csv .tsv .txt | .mat)
    csv: {delimiter: ",", header: auto, comment: "#", skip_rows: 0}
    time: {variable: t, scale: 1.0}        # a column/variable of times, scaled to s
    # time: {sample_rate: 1000.0}          # or a rate [Hz] (or period: 0.001 [s])
    #   uniform: auto    # auto: stamps put on the exact grid k*dt when they jitter < 1 % of
    #                    # dt (the diagnosis reads bags on that grid); true: always; false: never
    signals:
      actuator_position: {variable: qm, scale: 1.0}        # .mat variable (dotted for structs)
      motor_current:     {column: "I_mot [mA]", scale: 1.0e-3}   # CSV header name ...
      load_force:        {column: 3, scale: -1.0, offset: 0.0}   # ... or 0-based index
    # a .mat matrix: {variable: data, column: 2}
    nan: error                  # error | skip (NaN samples are left out of the bag)
    description:                # the bag's /tvc/description; {variable: x} -> the file's scalar
      rig: rigid
      drive_gain_N_per_V: {variable: gtau}

Times are shifted to start at 0 (sim time, like the suite's runs); the original first time is
kept in the description (``import.time.t0_s``).

Every problem is an :class:`ImportFailed` with one line: the file, what is wrong, what to do.
Bags are written atomically: into a temporary directory beside the target, then renamed.
"""

from __future__ import annotations

import csv
import hashlib
import io
import math
import os
import shutil
import tempfile
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Dict, List, Mapping, Optional, Sequence, Tuple, Union

import numpy as np

__all__ = ["ImportFailed", "ImportMapping", "ImportResult", "EMPS_MAPPING", "load_mapping",
           "read_source", "convert", "import_file", "import_files"]

PathLike = Union[str, "os.PathLike[str]"]

CSV_EXTENSIONS = (".csv", ".tsv", ".txt", ".dat")
MAT_EXTENSIONS = (".mat",)
#: jitter (fraction of the period) below which ``uniform: auto`` puts stamps on the grid
SNAP_TOLERANCE = 0.01


class ImportFailed(ValueError):
    """A file or mapping that cannot be imported. ``str(exc)`` is one line."""

    def __init__(self, message: str):
        super().__init__(" ".join(str(message).split()))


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

_SOURCE_KEYS = ("variable", "column")


@dataclass(frozen=True)
class SignalSpec:
    signal: str
    source: Union[str, int]          # variable/column name, or column index
    column: Optional[int] = None     # column of a .mat matrix
    scale: float = 1.0
    offset: float = 0.0

    def label(self) -> str:
        s = repr(self.source) if isinstance(self.source, str) else f"column {self.source}"
        return s if self.column is None else f"{s} column {self.column}"


@dataclass
class ImportMapping:
    """A validated mapping (see the module docstring)."""

    signals: Dict[str, SignalSpec]
    time: Optional[SignalSpec] = None         # a time column/variable ...
    sample_rate: Optional[float] = None       # ... or a rate [Hz]
    uniform: str = "auto"
    format: Optional[str] = None
    csv: Dict[str, Any] = field(default_factory=dict)
    nan: str = "error"
    description: Dict[str, Any] = field(default_factory=dict)
    where: str = "mapping"


def _num(value: Any, what: str, where: str) -> float:
    try:
        out = float(value)
    except (TypeError, ValueError):
        raise ImportFailed(f"{where}: {what} must be a number, got {value!r}") from None
    if not math.isfinite(out):
        raise ImportFailed(f"{where}: {what} must be finite, got {value!r}")
    return out


def _source_spec(name: str, spec: Any, where: str) -> SignalSpec:
    if isinstance(spec, (str, int)) and not isinstance(spec, bool):
        spec = {"column" if isinstance(spec, int) else "variable": spec}
    if not isinstance(spec, Mapping):
        raise ImportFailed(f"{where}: {name}: give {{variable: NAME}} or {{column: NAME or "
                           f"INDEX}}, got {spec!r}")
    unknown = set(spec) - {"variable", "column", "scale", "offset", "unit", "note"}
    if unknown:
        raise ImportFailed(f"{where}: {name}: unknown key(s) {', '.join(sorted(unknown))} "
                           "(known: variable, column, scale, offset, unit, note)")
    var, col = spec.get("variable"), spec.get("column")
    if var is None and col is None:
        raise ImportFailed(f"{where}: {name}: says neither 'variable' nor 'column'")
    if var is not None:
        if not isinstance(var, str) or not var:
            raise ImportFailed(f"{where}: {name}: variable must be a name, got {var!r}")
        if col is not None and (isinstance(col, bool) or not isinstance(col, int) or col < 0):
            raise ImportFailed(f"{where}: {name}: with a variable, column is the 0-based "
                               f"column of a matrix, got {col!r}")
        source, column = var, col
    else:
        if isinstance(col, bool) or not isinstance(col, (str, int)) or (
                isinstance(col, int) and col < 0):
            raise ImportFailed(f"{where}: {name}: column must be a header name or a 0-based "
                               f"index, got {col!r}")
        source, column = col, None
    return SignalSpec(signal=name, source=source, column=column,
                      scale=_num(spec.get("scale", 1.0), f"{name}: scale", where),
                      offset=_num(spec.get("offset", 0.0), f"{name}: offset", where))


def load_mapping(mapping: Union[PathLike, Mapping[str, Any]]) -> ImportMapping:
    """A mapping YAML file (path) or dict -> :class:`ImportMapping` (validated)."""
    from tvc_common.contract import DEFAULT_MAPPING

    if isinstance(mapping, ImportMapping):
        return mapping
    if isinstance(mapping, Mapping):
        raw, where = dict(mapping), "mapping"
    else:
        where = os.fspath(mapping)
        import yaml

        try:
            with open(where, encoding="utf-8") as fh:
                raw = yaml.safe_load(fh)
        except OSError as exc:
            raise ImportFailed(f"{where}: cannot read mapping file ({exc.strerror}); check "
                               "the --mapping path") from None
        except yaml.YAMLError as exc:
            line = getattr(getattr(exc, "problem_mark", None), "line", None)
            at = f" at line {line + 1}" if line is not None else ""
            raise ImportFailed(f"{where}: mapping file is not valid YAML{at}") from None
        if not isinstance(raw, dict):
            raise ImportFailed(f"{where}: mapping file must be a mapping with 'signals' and "
                               "'time'")
    known = {"format", "csv", "time", "signals", "nan", "description", "sample_rate"}
    unknown = set(raw) - known
    if unknown:
        raise ImportFailed(f"{where}: unknown key(s) {', '.join(sorted(map(str, unknown)))} "
                           f"(known: {', '.join(sorted(known))})")
    sigs = raw.get("signals")
    if not isinstance(sigs, Mapping) or not sigs:
        raise ImportFailed(f"{where}: 'signals' must map signal names to their column or "
                           f"variable (signals: {', '.join(DEFAULT_MAPPING)})")
    signals: Dict[str, SignalSpec] = {}
    for name, spec in sigs.items():
        if name not in DEFAULT_MAPPING:
            raise ImportFailed(f"{where}: unknown signal {name!r}; the signal table has: "
                               f"{', '.join(DEFAULT_MAPPING)}")
        signals[name] = _source_spec(name, spec, where)
    fmt = raw.get("format")
    if fmt is not None and fmt not in ("csv", "mat"):
        raise ImportFailed(f"{where}: format must be csv or mat, got {fmt!r}")
    time_raw = raw.get("time")
    rate = raw.get("sample_rate")
    time_spec, uniform = None, "auto"
    if isinstance(time_raw, Mapping):
        time_raw = dict(time_raw)
        uniform = time_raw.pop("uniform", "auto")
        if "sample_rate" in time_raw or "period" in time_raw:
            if rate is not None or "variable" in time_raw or "column" in time_raw:
                raise ImportFailed(f"{where}: give the time base once: a time variable/column "
                                   "or a sample_rate/period")
            if "period" in time_raw:
                rate = 1.0 / _num(time_raw["period"], "time: period", where)
            else:
                rate = time_raw["sample_rate"]
        else:
            time_spec = _source_spec("time", time_raw, where)
    elif time_raw is not None:
        time_spec = _source_spec("time", time_raw, where)
    if rate is not None:
        if time_spec is not None:
            raise ImportFailed(f"{where}: give the time base once: a time variable/column or "
                               "a sample_rate")
        rate = _num(rate, "sample_rate", where)
        if rate <= 0:
            raise ImportFailed(f"{where}: sample_rate must be positive (Hz), got {rate}")
    if time_spec is None and rate is None:
        raise ImportFailed(f"{where}: no time base: add time: {{variable: t}} (or column: ...) "
                           "or time: {sample_rate: HZ}")
    if uniform is True:
        uniform = "true"
    elif uniform is False:
        uniform = "false"
    if uniform not in ("auto", "true", "false"):
        raise ImportFailed(f"{where}: time: uniform must be auto, true or false")
    nan = raw.get("nan", "error")
    if nan not in ("error", "skip"):
        raise ImportFailed(f"{where}: nan must be 'error' or 'skip', got {nan!r}")
    csv_opts = dict(raw.get("csv") or {})
    bad = set(csv_opts) - {"delimiter", "header", "comment", "skip_rows"}
    if bad:
        raise ImportFailed(f"{where}: csv: unknown key(s) {', '.join(sorted(bad))} (known: "
                           "delimiter, header, comment, skip_rows)")
    desc = raw.get("description") or {}
    if not isinstance(desc, Mapping):
        raise ImportFailed(f"{where}: description must be a mapping")
    return ImportMapping(signals=signals, time=time_spec, sample_rate=rate, uniform=uniform,
                         format=fmt, csv=csv_opts, nan=nan, description=dict(desc),
                         where=where)


# ------------------------------------------------------------------------------------------
# reading the sources
# ------------------------------------------------------------------------------------------

def _format_of(path: str, mapping: ImportMapping) -> str:
    if mapping.format:
        return mapping.format
    ext = os.path.splitext(path)[1].lower()
    if ext in MAT_EXTENSIONS:
        return "mat"
    if ext in CSV_EXTENSIONS:
        return "csv"
    raise ImportFailed(f"{path}: unknown file type {ext or '(no extension)'!r}; name it .csv "
                       "or .mat, or set format: csv|mat in the mapping")


class _Table:
    """Named 1-D columns of one source file, converted to float on demand."""

    def __init__(self, path: str, kind: str):
        self.path, self.kind = path, kind
        self.header: List[str] = []
        self.rows: List[List[str]] = []       # CSV cells as text
        self.lines: List[int] = []            # CSV line number of each row
        self.vars: Dict[str, Any] = {}        # .mat variables
        self.h5 = None

    def names(self) -> List[str]:
        if self.kind == "csv":
            return self.header or [str(i) for i in range(max((len(r) for r in self.rows),
                                                             default=0))]
        return sorted(k for k in self.vars if not k.startswith("__"))

    def describe(self, spec: SignalSpec) -> str:
        where = "column" if self.kind == "csv" else "variable"
        if isinstance(spec.source, int):
            return f"column {spec.source}"
        return f"{where} {spec.label()}"

    # ---------------------------------------------------------------- CSV
    def csv_column(self, spec: SignalSpec) -> Tuple[np.ndarray, int]:
        """(values, length): length is up to the last non-empty cell (trailing empty cells
        mean the column is shorter); empty cells inside are NaN."""
        if isinstance(spec.source, int):
            idx = spec.source
            ncol = max((len(r) for r in self.rows), default=0)
            if idx >= ncol:
                raise ImportFailed(f"{self.path}: column {idx} (for {spec.signal}) not found; "
                                   f"the file has {ncol} columns (0-based); fix the mapping")
        else:
            if not self.header:
                raise ImportFailed(f"{self.path}: column {spec.source!r} (for {spec.signal}) "
                                   "named but the file has no header row; use a 0-based "
                                   "column index, or set csv: {header: true}")
            if spec.source not in self.header:
                raise ImportFailed(f"{self.path}: column {spec.source!r} (for {spec.signal}) "
                                   f"not found; columns present: {', '.join(self.header)}; "
                                   "fix the mapping")
            idx = self.header.index(spec.source)
        cells = [r[idx].strip() if idx < len(r) else "" for r in self.rows]
        length = len(cells)
        while length and cells[length - 1] == "":
            length -= 1
        out = np.empty(length)
        for i in range(length):
            c = cells[i]
            if c == "":
                out[i] = math.nan
                continue
            try:
                out[i] = float(c)
            except ValueError:
                raise ImportFailed(f"{self.path}: line {self.lines[i]}: {self.describe(spec)} "
                                   f"(for {spec.signal}) holds {c!r}, not a number; fix the "
                                   "file or map another column") from None
        return out, length

    # ---------------------------------------------------------------- .mat
    def mat_variable(self, spec: SignalSpec, scalar: bool = False) -> np.ndarray:
        name = str(spec.source)
        obj: Any = self.vars
        for part in name.split("."):
            if isinstance(obj, Mapping) and part in obj:
                obj = obj[part]
            elif hasattr(obj, "dtype") and getattr(obj.dtype, "names", None) and \
                    part in obj.dtype.names:
                obj = obj[part]
            else:
                raise ImportFailed(f"{self.path}: variable {name!r} (for {spec.signal}) not "
                                   f"found; variables present: {', '.join(self.names())}; "
                                   "fix the mapping")
        if self.h5 is not None and hasattr(obj, "shape") and not isinstance(obj, np.ndarray):
            obj = np.asarray(obj[()]).T          # HDF5 stores MATLAB arrays transposed
        try:
            arr = np.asarray(obj, dtype=float)
        except (TypeError, ValueError):
            raise ImportFailed(f"{self.path}: variable {name!r} (for {spec.signal}) is not "
                               "numeric; map a numeric variable") from None
        if scalar:
            if arr.size != 1:
                raise ImportFailed(f"{self.path}: variable {name!r} (for {spec.signal}) has "
                                   f"{arr.size} elements, a scalar is needed")
            return arr.reshape(())
        if spec.column is not None:
            if arr.ndim != 2 or spec.column >= arr.shape[1]:
                raise ImportFailed(f"{self.path}: variable {name!r} is "
                                   f"{'x'.join(map(str, arr.shape))}, it has no column "
                                   f"{spec.column} (0-based); fix the mapping")
            return arr[:, spec.column]
        if arr.ndim == 2 and 1 in arr.shape:
            return arr.ravel()
        if arr.ndim != 1:
            raise ImportFailed(f"{self.path}: variable {name!r} (for {spec.signal}) is "
                               f"{'x'.join(map(str, arr.shape))}, not a vector; add column: K "
                               "(0-based) to the mapping")
        return arr

    def vector(self, spec: SignalSpec) -> Tuple[np.ndarray, int]:
        if self.kind == "csv":
            return self.csv_column(spec)
        arr = self.mat_variable(spec)
        return arr, arr.size


def _read_csv(path: str, opts: Mapping[str, Any]) -> _Table:
    try:
        with open(path, "r", encoding="utf-8-sig", newline="") as fh:
            text = fh.read()
    except OSError as exc:
        raise ImportFailed(f"{path}: cannot read ({exc.strerror})") from None
    except UnicodeDecodeError:
        raise ImportFailed(f"{path}: not a text (UTF-8) file; is it really CSV?") from None
    comment = opts.get("comment", "#")
    skip = int(opts.get("skip_rows", 0) or 0)
    lines = text.splitlines()
    numbered = [(i + 1, ln) for i, ln in enumerate(lines)][skip:]
    numbered = [(i, ln) for i, ln in numbered
                if ln.strip() and not (comment and ln.lstrip().startswith(comment))]
    if not numbered:
        raise ImportFailed(f"{path}: no data rows; is the file empty?")
    delim = opts.get("delimiter")
    if delim is None:
        sample = "\n".join(ln for _, ln in numbered[:20])
        try:
            delim = csv.Sniffer().sniff(sample, delimiters=",;\t ").delimiter
        except csv.Error:
            delim = ","
    table = _Table(path, "csv")
    if delim in (" ", "whitespace"):
        rows = [ln.split() for _, ln in numbered]
    else:
        rows = list(csv.reader(io.StringIO("\n".join(ln for _, ln in numbered)),
                               delimiter=str(delim)))
    header_opt = opts.get("header", "auto")
    first = rows[0]

    def numeric(cell: str) -> bool:
        try:
            float(cell)
            return True
        except ValueError:
            return cell.strip() == ""

    if header_opt in ("auto", None):
        has_header = not all(numeric(c) for c in first)
    elif isinstance(header_opt, str):
        has_header = header_opt.strip().lower() in ("true", "yes", "1")
    else:
        has_header = bool(header_opt)
    if has_header:
        table.header = [c.strip() for c in first]
        rows, numbered = rows[1:], numbered[1:]
    table.rows = rows
    table.lines = [i for i, _ in numbered]
    if not rows:
        raise ImportFailed(f"{path}: header only, no data rows")
    return table


def _is_v73(path: str) -> bool:
    try:
        with open(path, "rb") as fh:
            head = fh.read(528)
    except OSError:
        return False
    return b"MATLAB 7.3" in head[:128] or head[512:520] == b"\x89HDF\r\n\x1a\n"


def _read_mat(path: str) -> _Table:
    table = _Table(path, "mat")
    if not os.path.isfile(path):
        raise ImportFailed(f"{path}: no such file; check the path")
    if _is_v73(path):
        try:
            import h5py
        except ImportError:
            raise ImportFailed(f"{path}: MATLAB v7.3 (HDF5) file, which needs h5py and h5py "
                               "is not installed; pip install h5py, or re-save it in MATLAB "
                               "with save(file, '-v7')") from None
        try:
            fh = h5py.File(path, "r")
        except Exception as exc:
            raise ImportFailed(f"{path}: cannot open the v7.3 (HDF5) file ({exc})") from None
        table.h5 = fh
        table.vars = _H5Vars(fh)
        return table
    import scipy.io

    try:
        table.vars = scipy.io.loadmat(path, simplify_cells=True)
    except NotImplementedError as exc:     # scipy's message for v7.3
        raise ImportFailed(f"{path}: {exc}; pip install h5py, or re-save with "
                           "save(file, '-v7')") from None
    except Exception as exc:
        raise ImportFailed(f"{path}: not a readable MATLAB .mat file ({type(exc).__name__}: "
                           f"{exc}); check the file") from None
    return table


class _H5Vars(dict):
    """Lazy view of a v7.3 file's datasets as nested mappings (groups = structs)."""

    def __init__(self, group: Any):
        super().__init__()
        for k in group.keys():
            if k.startswith("#"):
                continue
            item = group[k]
            self[k] = _H5Vars(item) if hasattr(item, "keys") else item


def read_source(path: PathLike, mapping: Union[PathLike, Mapping[str, Any], ImportMapping]
                ) -> _Table:
    """Open a source file (CSV or .mat) for the mapping; errors are :class:`ImportFailed`."""
    m = load_mapping(mapping)
    path = os.fspath(path)
    if not os.path.exists(path):
        raise ImportFailed(f"{path}: no such file; check the path")
    fmt = _format_of(path, m)
    return _read_mat(path) if fmt == "mat" else _read_csv(path, m.csv)


# ------------------------------------------------------------------------------------------
# conversion
# ------------------------------------------------------------------------------------------

def _resolve_description(obj: Any, table: _Table, path: str) -> Any:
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


def _sample_where(table: _Table, k: int) -> str:
    if table.kind == "csv" and k < len(table.lines):
        return f"sample {k} (line {table.lines[k]})"
    return f"sample {k}"


def convert(path: PathLike, mapping: Union[PathLike, Mapping[str, Any], ImportMapping]
            ) -> Tuple[Dict[str, np.ndarray], Dict[str, Any]]:
    """Read ``path`` through ``mapping``: (samples for :func:`bag_io.write_bag`, description).

    ``samples`` has ``"t"`` (s, from 0) and the mapped signals in SI.
    """
    from tvc_common.contract import SIGNAL_UNITS

    m = load_mapping(mapping)
    path = os.fspath(path)
    table = read_source(path, m)
    try:
        return _convert(path, m, table, SIGNAL_UNITS)
    finally:
        if table.h5 is not None:
            table.h5.close()


def _convert(path: str, m: ImportMapping, table: _Table, units: Mapping[str, str]
             ) -> Tuple[Dict[str, np.ndarray], Dict[str, Any]]:
    columns: Dict[str, np.ndarray] = {}
    labels: Dict[str, str] = {}
    for name, spec in m.signals.items():
        values, _ = table.vector(spec)
        columns[name] = values * spec.scale + spec.offset
        labels[name] = table.describe(spec)
    if m.time is not None:
        t_raw, _ = table.vector(m.time)
        labels["t"] = table.describe(m.time)
        lengths = {"time " + labels["t"]: t_raw.size}
    else:
        t_raw = None
        lengths = {}
    lengths.update({f"{n} ({labels[n]})": v.size for n, v in columns.items()})
    if len(set(lengths.values())) > 1:
        parts = ", ".join(f"{k} has {v}" for k, v in lengths.items())
        raise ImportFailed(f"{path}: columns of different lengths: {parts} samples; every "
                           "mapped column must have one value per sample")
    n = next(iter(lengths.values()))
    if n < 2:
        raise ImportFailed(f"{path}: only {n} sample(s); nothing to import")
    time_info: Dict[str, Any] = {}
    if t_raw is not None:
        t = t_raw * m.time.scale + m.time.offset
        bad = ~np.isfinite(t)
        if bad.any():
            k = int(np.argmax(bad))
            raise ImportFailed(f"{path}: time base {labels['t']} has {int(bad.sum())} NaN/inf "
                               f"value(s), first at {_sample_where(table, k)}; clean the file "
                               "or give time: {sample_rate: HZ}")
        dt = np.diff(t)
        if np.any(dt <= 0):
            k = int(np.argmax(dt <= 0)) + 1
            raise ImportFailed(f"{path}: time base {labels['t']} is not increasing at "
                               f"{_sample_where(table, k)}: t = {t[k - 1]:.9g} s then "
                               f"{t[k]:.9g} s; sort or fix the file, or give time: "
                               "{sample_rate: HZ}")
        t0 = float(t[0])
        t = t - t0
        time_info = {"from": labels["t"], "scale": m.time.scale, "t0_s": t0}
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
    nan_info: Dict[str, int] = {}
    for name, values in columns.items():
        bad = ~np.isfinite(values)
        if bad.any():
            k = int(np.argmax(bad))
            if m.nan == "error" or np.isinf(values).any():
                raise ImportFailed(f"{path}: {name} ({labels[name]}) has {int(bad.sum())} "
                                   f"NaN/inf sample(s), first at {_sample_where(table, k)}; "
                                   "clean the file, or set nan: skip in the mapping to leave "
                                   "those samples out")
            nan_info[name] = int(bad.sum())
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
                           "offset": m.signals[name].offset, "unit": units.get(name, "")}
                    for name in columns},
        **({"nan_skipped": nan_info} if nan_info else {}),
    }
    return samples, desc


# ------------------------------------------------------------------------------------------
# writing bags
# ------------------------------------------------------------------------------------------

@dataclass
class ImportResult:
    source: str
    bag: Optional[str] = None
    error: Optional[str] = None
    samples: int = 0
    duration_s: float = 0.0
    signals: Tuple[str, ...] = ()

    @property
    def ok(self) -> bool:
        return self.error is None


def import_file(path: PathLike, mapping: Union[PathLike, Mapping[str, Any], ImportMapping],
                out: PathLike, overwrite: bool = False) -> ImportResult:
    """Convert ``path`` and write the bag at ``out`` (a bag directory) atomically.

    Raises :class:`ImportFailed`.
    """
    from tvc_estimator.recording.bag import write_bag
    from tvc_common.errors import BagError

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


def import_files(paths: Sequence[PathLike],
                 mapping: Union[PathLike, Mapping[str, Any], ImportMapping],
                 out_dir: PathLike, overwrite: bool = False) -> List[ImportResult]:
    """Import each file to ``out_dir/<file stem>``; a bad file is reported in its result and
    the others go on. (A bad mapping raises :class:`ImportFailed` before any file.)"""
    m = load_mapping(mapping)
    results: List[ImportResult] = []
    used: Dict[str, str] = {}
    for p in paths:
        src = os.fspath(p)
        name = Path(src).stem or "bag"
        if name in used:
            results.append(ImportResult(source=src, error=(
                f"{src}: output name {name!r} already used by {used[name]} in this batch; "
                "rename one of the files or import them separately")))
            continue
        used[name] = src
        try:
            results.append(import_file(src, m, Path(out_dir) / name, overwrite))
        except ImportFailed as exc:
            results.append(ImportResult(source=src, error=str(exc)))
    return results
