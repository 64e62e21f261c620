"""Progress of the batch commands (tvc_common.progress): a status line on a terminal, nothing
extra in a pipe, nothing at all with --quiet. tvc-import is the command driven here (fast);
the others take the same Progress."""

import io
import sys

import numpy as np
import pytest
import yaml

from tvc_common.progress import Progress
from tvc_estimator.apps.importing import main as import_main
from tvc_estimator.experiments.protocols import all_protocols
from tvc_estimator.recording.importer import file_work, import_files
from tvc_estimator.ros import live

MAPPING = {"time": {"column": "t"},
           "signals": {"actuator_position": {"column": "x"}},
           "description": {"experiment": "friction"}}


class Recorder:
    """A Progress stand-in that keeps the calls."""

    def __init__(self):
        self.calls = []

    def start(self, item, work=1.0):
        self.calls.append(("start", item, work))

    def done(self, item=None, work=None):
        self.calls.append(("done", item))


class FakeStderr(io.StringIO):
    def __init__(self, tty):
        super().__init__()
        self.tty = tty

    def isatty(self):
        return self.tty


def _csv(path, n):
    t = np.arange(n) / 100.0
    path.write_text("t,x\n" + "".join(f"{float(a)!r},{0.001 * float(a)!r}\n" for a in t))
    return str(path)


def _inputs(tmp_path):
    files = [_csv(tmp_path / "a.csv", 50), _csv(tmp_path / "b.csv", 400)]
    mapping = tmp_path / "m.yaml"
    mapping.write_text(yaml.safe_dump(MAPPING))
    return files, str(mapping)


def test_import_files_tells_progress_each_file_by_its_size(tmp_path):
    files, mapping = _inputs(tmp_path)
    rec = Recorder()
    results = import_files(files + [str(tmp_path / "none.csv")], mapping, tmp_path / "o",
                           progress=rec)
    assert [r.ok for r in results] == [True, True, False]
    sizes = [float((tmp_path / n).stat().st_size) for n in ("a.csv", "b.csv")]
    assert sizes[1] > 5 * sizes[0]
    assert rec.calls == [("start", files[0], sizes[0]), ("done", files[0]),
                         ("start", files[1], sizes[1]), ("done", files[1]),
                         ("start", str(tmp_path / "none.csv"), 1.0),
                         ("done", str(tmp_path / "none.csv"))]
    assert file_work(tmp_path / "none.csv") == 1.0


@pytest.mark.parametrize("tty,quiet", [(True, False), (False, False), (True, True)])
def test_tvc_import_progress_only_on_a_terminal(tmp_path, monkeypatch, capsys, tty, quiet):
    files, mapping = _inputs(tmp_path)
    err = FakeStderr(tty)
    monkeypatch.setattr(sys, "stderr", err)
    monkeypatch.setenv("COLUMNS", "500")             # the line is cut to the terminal's width
    rc = import_main([*files, "--mapping", mapping, "--out", str(tmp_path / "o")]
                     + (["--quiet"] if quiet else []))
    assert rc == 0
    out = capsys.readouterr().out
    assert out.count("wrote ") == 2                   # the command's own output, unchanged
    text = err.getvalue()
    if tty and not quiet:
        assert "\r" in text and "\n" not in text
        assert f"import: 0/2 done, 0 s elapsed, time left unknown ({files[0]})" in text
        assert "import: 1/2 done" in text and f"({files[1]})" in text
        assert text.endswith("\r\x1b[K")             # cleared before the command's output
    else:
        assert text == ""


def test_live_campaign_tells_progress_each_run_by_its_duration(tmp_path, monkeypatch):
    protos = all_protocols()["friction"][:2] + all_protocols()["hammer"]
    ran = []
    monkeypatch.setattr(live, "run_protocol", lambda p, bag, *a, **k: ran.append(bag))
    clock = [0.0]
    err = FakeStderr(True)
    progress = Progress(len(protos), label="live runs", stream=err, clock=lambda: clock[0],
                        work=sum(live.run_work(p) for p in protos), refresh=None, width=500)
    bags = live.run_protocols(protos, str(tmp_path), None, None, progress=progress)
    assert bags == ran and len(bags) == 3
    assert progress.done_items == 3
    assert progress.done_work == pytest.approx(
        sum(p.duration for p in protos) + 3 * live.RUN_OVERHEAD_SIM_S)
    text = err.getvalue()
    # each finished run's line above the status line, on a terminal
    assert text.count(" sim s in ") == 3 and "hammer_0" in text
    first = f"friction [{protos[0].description}]"
    assert f"live runs: 0/3 done, 0 s elapsed, time left unknown ({first})" in text
    quiet = live.campaign_progress(protos, quiet=True)
    assert quiet.work_total == pytest.approx(progress.work_total)
