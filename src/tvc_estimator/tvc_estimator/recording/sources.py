"""The source files of an import: CSV (any delimiter, optional header and units row),
MATLAB .mat (v5/v7 through scipy, v7.3 through h5py) and LabVIEW TDMS (through npTDMS), as
named 1-D columns.

A TDMS channel is named ``group/channel``; a v7.3 variable by its name (a dotted name
reaches into structs), its arrays transposed back from HDF5's row-major storage of MATLAB's
column-major ones.

Every problem is an :class:`~tvc_estimator.recording.import_mapping.ImportFailed` with one
line: the file, what is wrong, what to do.
"""

from __future__ import annotations

import csv
import io
import math
import os
from typing import Any, Dict, List, Mapping, Optional, Tuple, Union

import h5py
import nptdms
import numpy as np
import scipy.io

from tvc_estimator.recording.import_mapping import (
    ImportFailed,
    ImportMapping,
    SignalSpec,
    load_mapping,
)

__all__ = ["CSV_EXTENSIONS", "MAT_EXTENSIONS", "TDMS_EXTENSIONS", "SOURCE_EXTENSIONS",
           "SourceTable", "read_csv", "read_mat", "read_tdms", "read_source", "format_of"]

PathLike = Union[str, "os.PathLike[str]"]

CSV_EXTENSIONS = (".csv", ".tsv", ".txt", ".dat")
MAT_EXTENSIONS = (".mat",)
TDMS_EXTENSIONS = (".tdms",)
#: what a source file is called (anything else is read as a bag or a trace)
SOURCE_EXTENSIONS = MAT_EXTENSIONS + TDMS_EXTENSIONS + CSV_EXTENSIONS
#: a units-row cell that means "no unit" (the column is taken as it is)
_NO_UNIT = ("", "-", "1")


def format_of(path: str, mapping: ImportMapping) -> str:
    """The source format of ``path``: the mapping's ``format``, else ``"csv"``, ``"mat"`` or
    ``"tdms"`` by extension; :class:`ImportFailed` for any other."""
    if mapping.format:
        return mapping.format
    ext = os.path.splitext(path)[1].lower()
    if ext in MAT_EXTENSIONS:
        return "mat"
    if ext in TDMS_EXTENSIONS:
        return "tdms"
    if ext in CSV_EXTENSIONS:
        return "csv"
    raise ImportFailed(f"{path}: unknown file type {ext or '(no extension)'!r}; name it .csv, "
                       ".mat or .tdms, or set format: csv|mat|tdms in the mapping")


class SourceTable:
    """Named 1-D columns of one source file, converted to float on demand."""

    def __init__(self, path: str, kind: str):
        self.path, self.kind = path, kind
        self.header: List[str] = []
        self.rows: List[List[str]] = []       # CSV cells as text
        self.lines: List[int] = []            # CSV line number of each row
        self.units: List[str] = []            # CSV units row (one cell per header column)
        self.units_line = 0
        self.vars: Dict[str, Any] = {}        # .mat variables
        self.h5 = None
        self.channels: Dict[str, Any] = {}    # TDMS channels by "group/channel"

    def names(self) -> List[str]:
        """The names a mapping may use: the CSV header (else the column indices) or the .mat
        variables."""
        if self.kind == "csv":
            return self.header or [str(i) for i in range(max((len(r) for r in self.rows),
                                                             default=0))]
        if self.kind == "tdms":
            return list(self.channels)
        return sorted(k for k in self.vars if not k.startswith("__"))

    def describe(self, spec: SignalSpec) -> str:
        """How messages name ``spec``'s source in this file (column, variable or channel)."""
        where = {"csv": "column", "tdms": "channel"}.get(self.kind, "variable")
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
                hint = (" (a units row? set units: file in the mapping)"
                        if i == 0 and self.header and not self.units else "")
                raise ImportFailed(f"{self.path}: line {self.lines[i]}: {self.describe(spec)} "
                                   f"(for {spec.signal}) holds {c!r}, not a number{hint}; fix "
                                   "the file or map another column") from None
        return out, length

    def file_unit(self, spec: SignalSpec) -> Tuple[Optional[str], str]:
        """(the unit the file gives ``spec``'s column or channel, or None; where it says so):
        the CSV's units row, a TDMS channel's ``unit_string`` property."""
        if self.kind == "csv":
            if not self.units:
                return None, ""
            idx = spec.source if isinstance(spec.source, int) else \
                self.header.index(spec.source)
            cell = self.units[idx].strip() if idx < len(self.units) else ""
            return (None if cell in _NO_UNIT else cell), f"units row (line {self.units_line})"
        if self.kind == "tdms":
            unit = str(self._channel(spec).properties.get("unit_string", "")).strip()
            return (None if unit in _NO_UNIT else unit), "its unit_string property"
        return None, ""

    # ---------------------------------------------------------------- TDMS
    def _channel(self, spec: SignalSpec) -> Any:
        if not isinstance(spec.source, str) or spec.source not in self.channels:
            raise ImportFailed(f"{self.path}: channel {spec.source!r} (for {spec.signal}) not "
                               f"found; a TDMS channel is named group/channel, channels "
                               f"present: {', '.join(self.channels) or '(none)'}; fix the "
                               "mapping")
        return self.channels[spec.source]

    def tdms_channel(self, spec: SignalSpec) -> np.ndarray:
        """The TDMS channel of ``spec`` as a float vector; :class:`ImportFailed` otherwise."""
        if spec.column is not None:
            raise ImportFailed(f"{self.path}: {spec.signal}: a TDMS channel is a vector, it "
                               "has no column; drop column: from the mapping")
        ch = self._channel(spec)
        try:
            return np.asarray(ch[:], dtype=float).ravel()
        except (TypeError, ValueError):
            raise ImportFailed(f"{self.path}: channel {spec.source!r} (for {spec.signal}) is "
                               "not numeric; map a numeric channel") from None

    def waveform_time(self, spec: SignalSpec) -> np.ndarray:
        """Sample times [s] of a TDMS waveform channel: ``wf_start_offset + k wf_increment``
        (LabVIEW's waveform timing; DAQmx logging writes no time channel)."""
        if self.kind != "tdms":
            raise ImportFailed(f"{self.path}: time: {{waveform: ...}} is for TDMS files; give "
                               "time: {variable: NAME} or {sample_rate: HZ}")
        ch = self._channel(spec)
        props = ch.properties
        if "wf_increment" not in props:
            raise ImportFailed(f"{self.path}: channel {spec.source!r} has no wf_increment "
                               "property (not a waveform); give time: {variable: "
                               "group/channel} or {sample_rate: HZ}")
        dt = float(props["wf_increment"])
        start = props.get("wf_start_offset", 0.0)
        start = float(start) if isinstance(start, (int, float, np.number)) else 0.0
        return start + np.arange(len(ch)) * dt

    # ---------------------------------------------------------------- .mat
    def mat_variable(self, spec: SignalSpec, scalar: bool = False) -> np.ndarray:
        """The .mat variable of ``spec`` (a dotted name reaches into structs) as a float vector
        (its ``column`` of a matrix), or a scalar if ``scalar``; :class:`ImportFailed`
        otherwise."""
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

    def sample_where(self, k: int) -> str:
        """Sample ``k``, with its line number in a CSV file."""
        if self.kind == "csv" and k < len(self.lines):
            return f"sample {k} (line {self.lines[k]})"
        return f"sample {k}"

    def vector(self, spec: SignalSpec) -> Tuple[np.ndarray, int]:
        """``(values, length)`` of ``spec``'s column or variable, as in the file (not yet scaled
        to SI)."""
        if self.kind == "csv":
            return self.csv_column(spec)
        arr = self.tdms_channel(spec) if self.kind == "tdms" else self.mat_variable(spec)
        return arr, arr.size


def read_csv(path: str, opts: Mapping[str, Any], units_row: bool = False) -> SourceTable:
    """Read a CSV file into a :class:`SourceTable` with the mapping's CSV options
    (``delimiter``, ``comment``, ``skip_rows``, ``header``); with ``units_row`` the row after
    the header holds each column's unit (e.g. ``s, in, lbf, A, V``)."""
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
    table = SourceTable(path, "csv")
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
    if units_row:
        if not has_header or not rows:
            raise ImportFailed(f"{path}: units: file needs a header row and then a units row "
                               "(e.g. t, x / s, in); add them, or give unit: per signal")
        table.units, table.units_line = [c.strip() for c in rows[0]], numbered[0][0]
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
    hdf5 = b"\x89HDF\r\n\x1a\n"
    return b"MATLAB 7.3" in head[:128] or head[512:520] == hdf5 or head[:8] == hdf5


def read_mat(path: str) -> SourceTable:
    """Read a MATLAB .mat file (v5/v7 through scipy; v7.3, HDF5, through h5py) into a
    :class:`SourceTable`."""
    table = SourceTable(path, "mat")
    if not os.path.isfile(path):
        raise ImportFailed(f"{path}: no such file; check the path")
    if _is_v73(path):
        try:
            fh = h5py.File(path, "r")
        except Exception as exc:
            raise ImportFailed(f"{path}: cannot open the v7.3 (HDF5) file ({exc})") from None
        table.h5 = fh
        table.vars = _H5Vars(fh)
        return table
    try:
        table.vars = scipy.io.loadmat(path, simplify_cells=True)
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


def read_tdms(path: str) -> SourceTable:
    """Read a LabVIEW TDMS file into a :class:`SourceTable`: its channels as
    ``group/channel``."""
    table = SourceTable(path, "tdms")
    try:
        tdms = nptdms.TdmsFile.read(path)
    except OSError as exc:
        raise ImportFailed(f"{path}: cannot read ({exc.strerror or exc})") from None
    except Exception as exc:       # npTDMS raises ValueError/KeyError/struct.error on garbage
        raise ImportFailed(f"{path}: not a readable TDMS file ({type(exc).__name__}: "
                           f"{exc}); check the file") from None
    table.channels = {f"{g.name}/{c.name}": c for g in tdms.groups() for c in g.channels()}
    if not table.channels:
        raise ImportFailed(f"{path}: the TDMS file has no channels; nothing to import")
    return table


def read_source(path: PathLike, mapping: Union[PathLike, Mapping[str, Any], ImportMapping]
                ) -> SourceTable:
    """Open a source file (CSV, .mat or TDMS) for the mapping; errors are
    :class:`ImportFailed`."""
    m = load_mapping(mapping)
    path = os.fspath(path)
    if not os.path.exists(path):
        raise ImportFailed(f"{path}: no such file; check the path")
    fmt = format_of(path, m)
    if fmt == "mat":
        return read_mat(path)
    if fmt == "tdms":
        return read_tdms(path)
    return read_csv(path, m.csv, units_row=m.units == "file")
