"""tvc_estimator.recording.importer and tvc-import: CSV and .mat recordings -> bags in the
topic contract.

Every input file is written here, in tmp_path, by the test itself."""

import os
import sys
import types

import numpy as np
import pytest
import scipy.io
import yaml

from tvc_common.errors import BagWriteError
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


def test_mat_v73_without_h5py_is_one_line(tmp_path):
    path = tmp_path / "v73.mat"
    head = b"MATLAB 7.3 MAT-file, Platform: GLNXA64, Created on: Mon Jan  1 00:00:00 2024 HDF5"
    path.write_bytes(head.ljust(512, b" ") + b"\x89HDF\r\n\x1a\n" + bytes(64))
    try:
        import h5py  # noqa: F401  (optional: only asks whether it is installed)
        pytest.skip("h5py is installed: v7.3 files are read, not refused")
    except ImportError:
        pass
    with pytest.raises(ImportFailed) as exc:
        convert(path, EMPS_MAPPING)
    msg = _one_line(exc, path)
    assert "v7.3" in msg and "h5py" in msg and "not installed" in msg


def test_bad_mappings_are_one_line(tmp_path):
    with pytest.raises(ImportFailed, match="unknown signal 'force'"):
        load_mapping({"time": {"variable": "t"}, "signals": {"force": {"variable": "f"}}})
    with pytest.raises(ImportFailed, match="no time base"):
        load_mapping({"signals": {"actuator_position": {"variable": "q"}}})
    with pytest.raises(ImportFailed, match="scale must be a number"):
        load_mapping({"time": {"sample_rate": 1e3},
                      "signals": {"actuator_position": {"variable": "q", "scale": "mm"}}})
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


def test_mat_v73_is_read_through_h5py_when_installed(tmp_path, monkeypatch):
    """The v7.3 branch with a stand-in h5py (the real one is optional and may be absent):
    datasets are read transposed (MATLAB's column-major order), groups are structs."""
    s = _signals()

    class Dataset:
        def __init__(self, arr):
            self._a = np.asarray(arr)
            self.shape = self._a.shape

        def __getitem__(self, key):
            assert key == ()
            return self._a

    class File(dict):
        def __init__(self, path, mode):
            super().__init__({"t": Dataset(s["t"][None, :]),
                              "daq": {"x": Dataset(s["x_mm"][None, :])},
                              "gain": Dataset(np.array([[2.5]])),
                              "#refs#": {}})

        def close(self):
            self.closed = True

    monkeypatch.setitem(sys.modules, "h5py", types.SimpleNamespace(File=File))
    path = tmp_path / "v73.mat"
    path.write_bytes(b"MATLAB 7.3 MAT-file".ljust(512, b" ") + b"\x89HDF\r\n\x1a\n")
    samples, desc = convert(path, {"time": {"variable": "t"},
                                   "signals": {"actuator_position": {"variable": "daq.x",
                                                                     "scale": 1e-3}},
                                   "description": {"g": {"variable": "gain"}}})
    np.testing.assert_allclose(samples["actuator_position"], s["x_mm"] * 1e-3)
    assert desc["g"] == 2.5
    with pytest.raises(ImportFailed) as exc:
        convert(path, {"time": {"variable": "t"},
                       "signals": {"actuator_position": {"variable": "qm"}}})
    assert "variables present: daq, gain, t" in _one_line(exc, path)
