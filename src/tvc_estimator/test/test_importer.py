"""tvc_estimator.recording.importer and tvc-import: CSV, .mat and TDMS recordings -> bags in
the topic contract.

Every input file is written here, in tmp_path, by the test itself."""

import os

import h5py
import numpy as np
import pytest
import scipy.io
import yaml
from nptdms import ChannelObject, TdmsWriter

from tvc_common.errors import BagWriteError
from tvc_common.paper import INCH, POUND_FORCE
from tvc_estimator.apps.importing import main as import_main
from tvc_estimator.recording.bag import read_bag
from tvc_estimator.recording.import_mapping import ImportFailed, load_mapping
from tvc_estimator.recording.importer import EMPS_MAPPING, convert, import_file, import_files
from tvc_estimator.recording.reader import load_recording

ROOT = os.path.dirname(
    os.path.dirname(os.path.dirname(os.path.dirname(os.path.abspath(__file__)))))
N = 200
FS = 500.0


def _signals():
    t = np.arange(N) / FS
    return {
        "t": t,
        "x_mm": 5.0 * np.sin(2 * np.pi * 2.0 * t),
        "i_mA": 800.0 * np.cos(2 * np.pi * 2.0 * t),
        "xc_mm": 5.0 * np.sin(2 * np.pi * 2.0 * (t - 0.01)),
    }


def _write_csv(path, cols, header=True, delimiter=","):
    names = list(cols)
    with open(path, "w", encoding="utf-8") as fh:
        fh.write("# acquisition 2024-01-01, rig B\n")
        if header:
            fh.write(delimiter.join(names) + "\n")
        n = max(len(v) for v in cols.values())
        for k in range(n):
            fh.write(delimiter.join(repr(float(cols[c][k])) if k < len(cols[c]) else ""
                                    for c in names) + "\n")
    return str(path)


CSV_MAPPING = {
    "time": {"column": "t_ms", "scale": 1e-3},
    "signals": {
        "actuator_position": {"column": "x_mm", "scale": 1e-3},
        "motor_current": {"column": "i_mA", "scale": 1e-3},
        "position_command": {"column": "xc_mm", "scale": 1e-3},
    },
    "description": {"rig": "rigid", "experiment": "friction"},
}


def _csv_file(tmp_path, name="run.csv", **changes):
    s = _signals()
    cols = {"t_ms": 1000.0 * s["t"] + 250.0, "x_mm": s["x_mm"], "i_mA": s["i_mA"],
            "xc_mm": s["xc_mm"], "note": np.zeros(N)}
    cols.update(changes)
    return _write_csv(tmp_path / name, cols)


def _one_line(exc_info, path):
    msg = str(exc_info.value)
    assert "\n" not in msg
    assert str(path) in msg
    return msg


# ------------------------------------------------------------------------------ round trips

def test_csv_round_trip_to_bag_and_back(tmp_path):
    src = _csv_file(tmp_path)
    res = import_file(src, CSV_MAPPING, tmp_path / "bags" / "run")
    assert res.ok and res.samples == N
    rec = read_bag(res.bag)
    s = _signals()
    for name, raw, scale in (("actuator_position", s["x_mm"], 1e-3),
                             ("motor_current", s["i_mA"], 1e-3),
                             ("position_command", s["xc_mm"], 1e-3)):
        t, v = rec[name]
        np.testing.assert_allclose(v, raw * scale, rtol=1e-12, atol=1e-15)
        np.testing.assert_allclose(t, s["t"], atol=1e-9)        # shifted to start at 0
    # stamps on the exact grid in whole ns (the diagnosis reads bags with on_grid)
    assert np.all(rec.stamps_ns["actuator_position"] == np.arange(N) * 2_000_000)
    d = rec.description
    assert d["rig"] == "rigid" and d["experiment"] == "friction"
    assert d["import"]["time"]["t0_s"] == pytest.approx(0.25)
    assert d["import"]["signals"]["motor_current"] == {
        "from": "column 'i_mA'", "scale": 1e-3, "offset": 0.0, "unit": "A"}
    assert "actuator_velocity" not in rec.signals and "load_force" not in rec.signals
    # downstream: the suite's loader reads it like a recorded run
    trace = load_recording(res.bag)
    np.testing.assert_allclose(trace["motor_current"], s["i_mA"] * 1e-3, rtol=1e-12)
    assert np.isnan(trace["load_force"]).all()           # the rigid rig has no load cell
    assert not [p for p in os.listdir(tmp_path / "bags") if p.startswith(".")]


def test_csv_column_indices_no_header_semicolons_and_sample_rate(tmp_path):
    s = _signals()
    path = tmp_path / "daq.txt"
    with open(path, "w") as fh:
        for k in range(N):
            fh.write(f"{float(s['x_mm'][k])!r};{float(s['i_mA'][k])!r}\n")
    mapping = {"format": "csv", "time": {"sample_rate": FS},
               "signals": {"actuator_position": {"column": 0, "scale": 1e-3},
                           "motor_current": {"column": 1, "scale": 1e-3, "offset": 0.1}}}
    samples, desc = convert(path, mapping)
    np.testing.assert_allclose(samples["t"], s["t"], atol=1e-12)
    np.testing.assert_allclose(samples["motor_current"], s["i_mA"] * 1e-3 + 0.1)
    assert desc["import"]["time"]["sample_rate_hz"] == FS


def test_mat_round_trip_with_struct_matrix_and_scalar_description(tmp_path):
    s = _signals()
    path = tmp_path / "run.mat"
    scipy.io.savemat(path, {
        "time": s["t"][:, None] + 3.0,
        "daq": {"pos": s["x_mm"][:, None]},
        "M": np.column_stack([s["i_mA"], s["xc_mm"]]),
        "Kf": np.array([[12.5]]),
    })
    mapping = {"time": {"variable": "time"},
               "signals": {"actuator_position": {"variable": "daq.pos", "scale": 1e-3},
                           "motor_current": {"variable": "M", "column": 0, "scale": 1e-3},
                           "position_command": {"variable": "M", "column": 1, "scale": 1e-3}},
               "description": {"rig": "rigid", "force_constant_N_per_A": {"variable": "Kf"},
                               "nested": {"k2": {"variable": "Kf", "scale": 2.0}}}}
    res = import_file(path, mapping, tmp_path / "out" / "run")
    rec = read_bag(res.bag)
    np.testing.assert_allclose(rec["actuator_position"][1], s["x_mm"] * 1e-3, rtol=1e-12)
    np.testing.assert_allclose(rec["motor_current"][1], s["i_mA"] * 1e-3, rtol=1e-12)
    np.testing.assert_allclose(rec["position_command"][1], s["xc_mm"] * 1e-3, rtol=1e-12)
    assert rec.description["force_constant_N_per_A"] == 12.5
    assert rec.description["nested"]["k2"] == 25.0
    assert rec.description["import"]["format"] == "mat"


def test_jittered_time_is_put_on_the_grid_unless_told_not_to(tmp_path):
    s = _signals()
    jitter = 1e-5 / FS * np.sin(np.arange(N))            # 0.001 % of the period
    path = _csv_file(tmp_path, t_ms=1000.0 * (s["t"] + jitter))
    samples, desc = convert(path, CSV_MAPPING)
    assert np.array_equal(np.rint(samples["t"] * 1e9).astype(np.int64),
                          np.arange(N) * 2_000_000)
    assert desc["import"]["time"]["uniform"] is True
    keep = dict(CSV_MAPPING, time={"column": "t_ms", "scale": 1e-3, "uniform": False})
    samples, desc = convert(path, keep)
    np.testing.assert_allclose(samples["t"], s["t"] + jitter - jitter[0], atol=1e-12)
    assert desc["import"]["time"]["uniform"] is False


def test_nan_skip_leaves_the_samples_out(tmp_path):
    x = _signals()["x_mm"].copy()
    x[[10, 11, 50]] = np.nan
    path = _csv_file(tmp_path, x_mm=x)
    res = import_file(path, dict(CSV_MAPPING, nan="skip"), tmp_path / "b" / "run")
    rec = read_bag(res.bag)
    assert rec["actuator_position"][0].size == N - 3
    assert rec["motor_current"][0].size == N
    assert read_bag(res.bag).description["import"]["nan_skipped"] == {"actuator_position": 3}


def test_emps_mapping_file_matches_the_builtin():
    path = os.path.join(ROOT, "src", "tvc_estimator", "config", "emps_mapping.yaml")
    with open(path, encoding="utf-8") as fh:
        assert yaml.safe_load(fh) == EMPS_MAPPING
    m = load_mapping(path)
    assert set(m.signals) == {"actuator_position", "position_command", "motor_voltage"}


# ------------------------------------------------------------------------------ errors

def test_missing_variable_is_one_line(tmp_path):
    path = tmp_path / "a.mat"
    scipy.io.savemat(path, {"t": np.arange(10.0), "qm": np.zeros(10)})
    mapping = {"time": {"variable": "t"},
               "signals": {"actuator_position": {"variable": "qm"},
                           "motor_voltage": {"variable": "vir"}}}
    with pytest.raises(ImportFailed) as exc:
        convert(path, mapping)
    msg = _one_line(exc, path)
    assert "'vir'" in msg and "not found" in msg and "qm, t" in msg and "fix the mapping" in msg


def test_missing_csv_column_is_one_line(tmp_path):
    path = _csv_file(tmp_path)
    bad = dict(CSV_MAPPING, signals={"actuator_position": {"column": "x_m"}})
    with pytest.raises(ImportFailed) as exc:
        convert(path, bad)
    msg = _one_line(exc, path)
    assert "'x_m'" in msg and "columns present: t_ms, x_mm" in msg


def test_columns_of_different_lengths_mat_and_csv(tmp_path):
    path = tmp_path / "b.mat"
    scipy.io.savemat(path, {"t": np.arange(10.0), "qm": np.zeros(9)})
    with pytest.raises(ImportFailed) as exc:
        convert(path, {"time": {"variable": "t"},
                       "signals": {"actuator_position": {"variable": "qm"}}})
    msg = _one_line(exc, path)
    assert "different lengths" in msg and "has 10" in msg and "has 9" in msg
    s = _signals()
    csv_path = _csv_file(tmp_path, i_mA=s["i_mA"][:-5])     # column ends 5 rows early
    with pytest.raises(ImportFailed) as exc:
        convert(csv_path, CSV_MAPPING)
    msg = _one_line(exc, csv_path)
    assert "different lengths" in msg and f"has {N - 5}" in msg


def test_non_monotonic_time_is_one_line(tmp_path):
    t = 1000.0 * _signals()["t"] + 250.0
    t[120] = t[118]
    path = _csv_file(tmp_path, t_ms=t)
    with pytest.raises(ImportFailed) as exc:
        convert(path, CSV_MAPPING)
    msg = _one_line(exc, path)
    # sample 120 is data line 123: a comment line and the header come first
    assert "not increasing at sample 120 (line 123)" in msg and "sample_rate" in msg


def test_nan_is_one_line(tmp_path):
    x = _signals()["x_mm"].copy()
    x[[7, 9]] = np.nan
    path = _csv_file(tmp_path, x_mm=x)
    with pytest.raises(ImportFailed) as exc:
        convert(path, CSV_MAPPING)
    msg = _one_line(exc, path)
    assert "actuator_position" in msg and "2 NaN" in msg and "sample 7" in msg
    assert "nan: skip" in msg


def test_not_a_number_cell_is_one_line(tmp_path):
    path = _csv_file(tmp_path)
    lines = open(path).read().splitlines()
    lines[5] = lines[5].replace(lines[5].split(",")[1], "n/a", 1)
    open(path, "w").write("\n".join(lines) + "\n")
    with pytest.raises(ImportFailed) as exc:
        convert(path, CSV_MAPPING)
    assert "line 6" in _one_line(exc, path) and "'n/a'" in str(exc.value)


def test_bad_mappings_are_one_line(tmp_path):
    with pytest.raises(ImportFailed, match="unknown signal 'force'"):
        load_mapping({"time": {"variable": "t"}, "signals": {"force": {"variable": "f"}}})
    with pytest.raises(ImportFailed, match="no time base"):
        load_mapping({"signals": {"actuator_position": {"variable": "q"}}})
    with pytest.raises(ImportFailed, match="scale must be a number"):
        load_mapping({"time": {"sample_rate": 1e3},
                      "signals": {"actuator_position": {"variable": "q", "scale": "mm"}}})
    # YAML true is not a scale of 1, nor a quoted number a number
    for scale in (True, "0.0254"):
        with pytest.raises(ImportFailed, match="scale must be a number"):
            load_mapping({"time": {"sample_rate": 1e3},
                          "signals": {"actuator_position": {"variable": "q",
                                                            "scale": scale}}})
    twice = tmp_path / "twice.yaml"
    twice.write_text("time: {sample_rate: 1000}\nsignals:\n  actuator_position: {variable: q}\n"
                     "  actuator_position: {variable: x}\n")
    with pytest.raises(ImportFailed) as exc:
        load_mapping(twice)
    assert "key 'actuator_position' given twice" in _one_line(exc, twice)
    bad = tmp_path / "m.yaml"
    bad.write_text("signals: [unclosed\n")
    with pytest.raises(ImportFailed) as exc:
        load_mapping(bad)
    assert "not valid YAML" in _one_line(exc, bad)


# ------------------------------------------------------------------------------ batches, atomicity

def test_a_bad_file_in_a_batch_does_not_stop_the_others(tmp_path, capsys):
    good1 = _csv_file(tmp_path, "a.csv")
    t = 1000.0 * _signals()["t"]
    t[3] = 0.0
    bad = _csv_file(tmp_path, "b.csv", t_ms=t)
    good2 = _csv_file(tmp_path, "c.csv")
    missing = str(tmp_path / "nope.csv")
    out = tmp_path / "bags"
    results = import_files([good1, bad, missing, good2], CSV_MAPPING, out)
    assert [r.ok for r in results] == [True, False, False, True]
    assert sorted(os.listdir(out)) == ["a", "c"]            # no partial bag, no temp dir

    mapping = tmp_path / "map.yaml"
    mapping.write_text(yaml.safe_dump(CSV_MAPPING))
    rc = import_main([good1, bad, good2, "--mapping", str(mapping), "--out",
                      str(tmp_path / "cli")])
    cap = capsys.readouterr()
    assert rc == 1
    assert sorted(os.listdir(tmp_path / "cli")) == ["a", "c"]
    errors = [ln for ln in cap.err.splitlines() if ln.startswith("error:")]
    assert len(errors) == 1 and bad in errors[0] and "not increasing" in errors[0]
    assert cap.out.count("wrote ") == 2


def test_cli_bad_mapping_exits_2_and_existing_output_needs_force(tmp_path, capsys):
    src = _csv_file(tmp_path)
    assert import_main([src, "--mapping", str(tmp_path / "none.yaml"), "--out",
                        str(tmp_path / "o")]) == 2
    assert "cannot read mapping file" in capsys.readouterr().err
    mapping = tmp_path / "map.yaml"
    mapping.write_text(yaml.safe_dump(CSV_MAPPING))
    args = [src, "--mapping", str(mapping), "--out", str(tmp_path / "o")]
    assert import_main(args) == 0
    first = read_bag(tmp_path / "o" / "run")["motor_current"][1]
    assert import_main(args) == 1
    assert "exists; remove it or pass --force" in capsys.readouterr().err
    # --force replaces it atomically (a new file with other values)
    _csv_file(tmp_path, i_mA=2 * _signals()["i_mA"])
    assert import_main(args + ["--force"]) == 0
    np.testing.assert_allclose(read_bag(tmp_path / "o" / "run")["motor_current"][1], 2 * first)
    assert os.listdir(tmp_path / "o") == ["run"]


def test_failed_write_leaves_no_output(tmp_path, monkeypatch):
    src = _csv_file(tmp_path)

    def boom(path, samples, description=None):
        os.makedirs(path)
        open(os.path.join(path, "half.mcap"), "w").write("x")
        raise BagWriteError(path, "disk full")

    monkeypatch.setattr("tvc_estimator.recording.importer.write_bag", boom)
    with pytest.raises(ImportFailed) as exc:
        import_file(src, CSV_MAPPING, tmp_path / "o" / "run")
    assert "disk full" in _one_line(exc, src)
    assert os.listdir(tmp_path / "o") == []


# ------------------------------------------------------------------------------ test-stand files
# LabVIEW TDMS (written with npTDMS's writer) and MATLAB v7.3 (HDF5, written with h5py as
# MATLAB lays it out) read through tvc-import into the same bags as the equivalent CSV.

def _write_tdms(path, group, channels, units=None):
    """A TDMS file with one group; ``units`` the channels' unit_string properties."""
    units = units or {}
    objs = [ChannelObject(group, name, np.asarray(v, dtype=float),
                          properties={"unit_string": units[name]} if name in units else {})
            for name, v in channels.items()]
    with TdmsWriter(str(path)) as w:
        w.write_segment(objs)
    return str(path)


def _write_v73(path, variables):
    """A MATLAB v7.3 MAT-file: HDF5 behind MATLAB's 512-byte header, each array stored the
    way MATLAB stores it, column-major, so an m x n MATLAB matrix is an n x m dataset; a dict
    is a struct (an HDF5 group)."""
    def put(group, name, value):
        if isinstance(value, dict):
            sub = group.create_group(name)
            sub.attrs["MATLAB_class"] = np.bytes_("struct")
            for k, v in value.items():
                put(sub, k, v)
            return
        arr = np.atleast_2d(np.asarray(value, dtype=float))    # MATLAB: at least 2-D
        ds = group.create_dataset(name, data=arr.T)             # column-major on disk
        ds.attrs["MATLAB_class"] = np.bytes_("double")

    with h5py.File(path, "w", userblock_size=512) as f:
        for k, v in variables.items():
            put(f, k, v)
    text = b"MATLAB 7.3 MAT-file, Platform: GLNXA64, Created on: Thu Jan  1 00:00:00 2026 HDF5"
    with open(path, "r+b") as fh:
        fh.write(text.ljust(116, b" ") + bytes(8) + b"\x00\x02" + b"IM")
    return str(path)


def _mapping_file(tmp_path, name, mapping):
    path = tmp_path / name
    path.write_text(yaml.safe_dump(mapping))
    return str(path)


def _bag_arrays(bag):
    rec = read_bag(bag)
    return {name: rec[name] for name in ("actuator_position", "motor_current",
                                         "position_command")}, rec.description


def test_tdms_and_v73_import_into_the_same_bags_as_the_csv(tmp_path, capsys):
    s = _signals()
    t_ms = 1000.0 * s["t"] + 250.0
    csv_path = _csv_file(tmp_path, "run_csv.csv")
    tdms_path = _write_tdms(tmp_path / "run_tdms.tdms", "daq",
                            {"t_ms": t_ms, "x_mm": s["x_mm"], "i_mA": s["i_mA"],
                             "xc_mm": s["xc_mm"]})
    # N x 1 column vectors, a struct, and an N x 2 matrix whose columns must come back as
    # columns (a missed transpose gives a 2 x N array with no column 1 of N samples)
    v73_path = _write_v73(tmp_path / "run_v73.mat",
                          {"t_ms": t_ms[:, None], "daq": {"x_mm": s["x_mm"][:, None]},
                           "IX": np.column_stack([s["i_mA"], s["xc_mm"]])})
    with h5py.File(v73_path, "r") as f:
        assert f["IX"].shape == (2, N)                 # stored transposed, as MATLAB does
    tdms_map = {"time": {"variable": "daq/t_ms", "scale": 1e-3},
                "signals": {"actuator_position": {"variable": "daq/x_mm", "scale": 1e-3},
                            "motor_current": {"column": "daq/i_mA", "scale": 1e-3},
                            "position_command": {"variable": "daq/xc_mm", "scale": 1e-3}},
                "description": CSV_MAPPING["description"]}
    v73_map = {"time": {"variable": "t_ms", "scale": 1e-3},
               "signals": {"actuator_position": {"variable": "daq.x_mm", "scale": 1e-3},
                           "motor_current": {"variable": "IX", "column": 0, "scale": 1e-3},
                           "position_command": {"variable": "IX", "column": 1, "scale": 1e-3}},
               "description": CSV_MAPPING["description"]}
    out = tmp_path / "bags"
    for src, mapping in ((csv_path, CSV_MAPPING), (tdms_path, tdms_map), (v73_path, v73_map)):
        rc = import_main([src, "--mapping", _mapping_file(tmp_path, "m.yaml", mapping),
                          "--out", str(out)])
        assert rc == 0, capsys.readouterr().err
    ref, ref_desc = _bag_arrays(out / "run_csv")
    for name in ("run_tdms", "run_v73"):
        got, desc = _bag_arrays(out / name)
        for sig, (t, v) in ref.items():
            np.testing.assert_array_equal(got[sig][0], t)
            np.testing.assert_array_equal(got[sig][1], v)
        assert desc["import"]["time"]["t0_s"] == pytest.approx(0.25)
        assert desc["import"]["samples"] == N
    np.testing.assert_allclose(ref["motor_current"][1], s["i_mA"] * 1e-3, rtol=1e-12)
    assert read_bag(out / "run_tdms").description["import"]["format"] == "tdms"
    assert read_bag(out / "run_v73").description["import"]["signals"]["position_command"][
        "from"] == "variable 'IX' column 1"


def _stand_csv(path, header, units, cols):
    with open(path, "w", encoding="utf-8") as fh:
        fh.write(", ".join(header) + "\n")
        if units is not None:
            fh.write(", ".join(units) + "\n")
        for row in zip(*cols):
            fh.write(", ".join(repr(float(v)) for v in row) + "\n")
    return str(path)


STAND_MAPPING = {
    "time": {"column": "t"},
    "signals": {"actuator_position": {"column": "x"}, "load_force": {"column": "F"},
                "motor_current": {"column": "I"}, "motor_voltage": {"column": "V"}},
}


def _stand_signals():
    t = np.arange(N) / FS
    return (t, 0.02 * np.sin(2 * np.pi * 3.0 * t), 1500.0 * np.cos(2 * np.pi * 3.0 * t),
            4.0 * np.sin(2 * np.pi * 3.0 * t + 0.3), 40.0 * np.cos(2 * np.pi * 3.0 * t))


def test_units_row_in_inches_and_lbf_equals_the_metre_csv(tmp_path):
    t, x, F, i, v = _stand_signals()
    si_csv = _stand_csv(tmp_path / "si.csv", ["t", "x", "F", "I", "V"], None, [t, x, F, i, v])
    ref, _ = convert(si_csv, STAND_MAPPING)
    # the rack's file: inches and pound-force, a units row under the header
    inch_csv = _stand_csv(tmp_path / "inch.csv", ["t", "x", "F", "I", "V"],
                          ["s", "in", "lbf", "A", "V"],
                          [t, x / INCH, F / POUND_FORCE, i, v])
    got, desc = convert(inch_csv, {**STAND_MAPPING, "units": "file"})
    for name in ref:
        np.testing.assert_allclose(got[name], ref[name], rtol=1e-12, atol=1e-15)
    assert desc["import"]["signals"]["actuator_position"]["file_unit"] == "in"
    assert desc["import"]["signals"]["load_force"]["unit_factor"] == POUND_FORCE
    # the same by a unit: per signal in the mapping (mm, kN, mA; time in ms), no units row
    mm_csv = _stand_csv(tmp_path / "mm.csv", ["t", "x", "F", "I", "V"], None,
                        [1e3 * t, 1e3 * x, F / 1e3, 1e3 * i, v])
    per_signal = {"time": {"column": "t", "unit": "ms"},
                  "signals": {"actuator_position": {"column": "x", "unit": "mm"},
                              "load_force": {"column": "F", "unit": "kN"},
                              "motor_current": {"column": "I", "unit": "mA"},
                              "motor_voltage": {"column": "V"}}}
    got, _ = convert(mm_csv, per_signal)
    for name in ref:
        np.testing.assert_allclose(got[name], ref[name], rtol=1e-12, atol=1e-15)
    # and a TDMS file whose channels say their unit in LabVIEW's unit_string property
    tdms = _write_tdms(tmp_path / "inch.tdms", "rack",
                       {"t": t, "x": x / INCH, "F": F / POUND_FORCE, "I": i, "V": v},
                       units={"t": "s", "x": "in", "F": "lbf", "I": "A", "V": "V"})
    tdms_map = {"units": "file", "time": {"variable": "rack/t"},
                "signals": {k: {"variable": "rack/" + spec["column"]}
                            for k, spec in STAND_MAPPING["signals"].items()}}
    got, _ = convert(tdms, tdms_map)
    for name in ref:
        np.testing.assert_allclose(got[name], ref[name], rtol=1e-12, atol=1e-15)
    # without units: file the units row is not data: one line saying what to do
    with pytest.raises(ImportFailed) as exc:
        convert(inch_csv, STAND_MAPPING)
    assert "units: file" in _one_line(exc, inch_csv)


def test_unknown_or_wrong_units_fail_with_one_line_and_nonzero_exit(tmp_path, capsys):
    t, x, F, i, v = _stand_signals()
    bad_row = _stand_csv(tmp_path / "bad.csv", ["t", "x", "F", "I", "V"],
                         ["s", "furlong", "lbf", "A", "V"], [t, x, F, i, v])
    good = _stand_csv(tmp_path / "good.csv", ["t", "x", "F", "I", "V"],
                      ["s", "in", "lbf", "A", "V"], [t, x, F, i, v])
    mapping = _mapping_file(tmp_path, "m.yaml", {**STAND_MAPPING, "units": "file"})
    rc = import_main([bad_row, good, "--mapping", mapping, "--out", str(tmp_path / "o")])
    err = capsys.readouterr().err.splitlines()
    assert rc == 1
    errors = [ln for ln in err if ln.startswith("error:")]
    assert len(errors) == 1 and bad_row in errors[0]
    assert "unknown unit 'furlong'" in errors[0] and "known units:" in errors[0]
    assert sorted(os.listdir(tmp_path / "o")) == ["good"]      # the batch went on
    # in the mapping: unknown, or of another quantity: exit 2 before any file
    for unit, words in (("furlong", "unknown unit 'furlong'"),
                        ("lbf", "unit 'lbf' is in N, but the signal is in m"),
                        ("deg", "no signal of the contract is an angle")):
        m = _mapping_file(tmp_path, "u.yaml", {
            "time": {"column": "t"},
            "signals": {"actuator_position": {"column": "x", "unit": unit}}})
        rc = import_main([good, "--mapping", m, "--out", str(tmp_path / "o2")])
        err = capsys.readouterr().err.strip().splitlines()
        assert rc == 2 and len(err) == 1 and words in err[0] and m in err[0]
        assert not os.path.exists(tmp_path / "o2")
    # a units row that disagrees with the mapping's unit
    with pytest.raises(ImportFailed) as exc:
        convert(good, {"units": "file", "time": {"column": "t"},
                       "signals": {"actuator_position": {"column": "x", "unit": "mm"}}})
    assert "'in' by units row (line 2) but the mapping says unit: mm" in _one_line(exc, good)


def test_tdms_and_v73_bad_names_are_one_line(tmp_path):
    s = _signals()
    tdms = _write_tdms(tmp_path / "a.tdms", "daq", {"t": s["t"], "x": s["x_mm"]})
    with pytest.raises(ImportFailed) as exc:
        convert(tdms, {"time": {"variable": "daq/t"},
                       "signals": {"actuator_position": {"variable": "x"}}})
    assert "channels present: daq/t, daq/x" in _one_line(exc, tdms)
    v73 = _write_v73(tmp_path / "b.mat", {"t": s["t"][:, None], "gain": np.array([[2.5]])})
    samples, desc = convert(v73, {"time": {"variable": "t"},
                                  "signals": {"actuator_position": {"variable": "t"}},
                                  "description": {"g": {"variable": "gain"}}})
    assert desc["g"] == 2.5
    with pytest.raises(ImportFailed) as exc:
        convert(v73, {"time": {"variable": "t"},
                      "signals": {"actuator_position": {"variable": "qm"}}})
    assert "variables present: gain, t" in _one_line(exc, v73)
    garbage = tmp_path / "c.tdms"
    garbage.write_bytes(b"not a tdms file at all" * 10)
    with pytest.raises(ImportFailed) as exc:
        convert(garbage, {"time": {"variable": "daq/t"},
                          "signals": {"actuator_position": {"variable": "daq/x"}}})
    assert "not a readable TDMS file" in _one_line(exc, garbage)


def test_tdms_waveform_timing_gives_the_csvs_time_base(tmp_path):
    """DAQmx logging writes waveforms: no time channel, the timing in wf_increment and
    wf_start_offset."""
    s = _signals()
    objs = [ChannelObject("daq", name, s[key],
                          properties={"wf_increment": 1.0 / FS, "wf_start_offset": 0.25})
            for name, key in (("x_mm", "x_mm"), ("i_mA", "i_mA"), ("xc_mm", "xc_mm"))]
    path = tmp_path / "wave.tdms"
    with TdmsWriter(str(path)) as w:
        w.write_segment(objs)
    mapping = {"time": {"waveform": "daq/x_mm"},
               "signals": {"actuator_position": {"variable": "daq/x_mm", "scale": 1e-3},
                           "motor_current": {"variable": "daq/i_mA", "scale": 1e-3},
                           "position_command": {"variable": "daq/xc_mm", "scale": 1e-3}}}
    got, desc = convert(path, mapping)
    ref, _ = convert(_csv_file(tmp_path), CSV_MAPPING)
    for name in ref:
        np.testing.assert_allclose(got[name], ref[name], rtol=1e-12, atol=1e-15)
    assert desc["import"]["time"]["t0_s"] == pytest.approx(0.25)
    assert desc["import"]["time"]["uniform"] is True
    # a channel without waveform timing, or waveform timing asked of a CSV: one line
    plain = _write_tdms(tmp_path / "plain.tdms", "daq", {"x_mm": s["x_mm"]})
    with pytest.raises(ImportFailed) as exc:
        convert(plain, {"time": {"waveform": "daq/x_mm"},
                        "signals": {"actuator_position": {"variable": "daq/x_mm"}}})
    assert "no wf_increment property" in _one_line(exc, plain)
    with pytest.raises(ImportFailed, match="give it alone"):
        load_mapping({"time": {"waveform": "daq/x", "scale": 2.0},
                      "signals": {"actuator_position": {"variable": "daq/x"}}})
