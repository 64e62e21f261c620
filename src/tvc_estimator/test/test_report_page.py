"""report.html of tvc-estimate, tvc-diagnose and tvc-validate (issue 14, item 1), built from
small real runs and opened in a real headless browser (Debian's chromium, which
scripts/setup.sh installs): every figure decodes and has a size, the timeline SVG has a box,
every table has rows, no script error, nothing fetched; the numbers on the page are the
run's own (its JSON), the inch-pound ones computed here from the inch and the pound-force.

A recording named like HTML (``<img src=x onerror=...>``) goes through every page: unescaped,
it would be a broken image the browser reports.
"""

from __future__ import annotations

import base64
import html
import json
import os
import re
import shutil
import signal
import subprocess
from pathlib import Path

import pytest

from tvc_common.paper import INCH, POUND_FORCE
from tvc_common.trace import save_trace
from tvc_controller.parameters import ControllerParameters, paper_controller_values
from tvc_controller.profiles import Profile
from tvc_estimator.apps import cli, report_page, validate
from tvc_estimator.apps.diagnose import main as diagnose_main
from tvc_estimator.diagnosis import generator as G
from tvc_estimator.diagnosis.plots import grouped_bars, relation_ratios
from tvc_estimator.experiments.protocols import (
    LIVE_SENSORS,
    all_protocols,
    friction_protocols,
)
from tvc_estimator.model.closed_loop import simulate
from tvc_plant_sim.parameters import PlantParameters

ROOT = Path(__file__).resolve().parents[3]
DESIGN = ROOT / "src" / "tvc_plant_sim" / "config" / "rig_design.yaml"
PAPER_MODEL = ROOT / "src" / "tvc_plant_sim" / "config" / "paper.yaml"
#: a recording's name that is HTML: escaped, it is text; not, it is a broken image
HOSTILE = "rec<img src=x onerror=alert(1)>&amp"
BROWSER_TIMEOUT_S = 60
C = ControllerParameters.from_mapping(paper_controller_values())

#: Injected into a copy of the page (the page itself runs no script): the errors from the
#: start, and once loaded what rendered, as JSON in <pre id="render-check">.
CHECK_SCRIPT = """<script>
(function () {
  var errors = [];
  window.addEventListener("error", function (e) {
    var what = e.target && String(e.target.src || e.target.tagName).slice(0, 60);
    errors.push(e.message || ("failed to load " + what));
  }, true);
  window.addEventListener("load", function () {
    var out = {
      images: Array.from(document.images).map(function (i) {
        return {alt: i.alt, width: i.naturalWidth, height: i.naturalHeight,
                inline: i.getAttribute("src").indexOf("data:image/png;base64,") === 0}; }),
      svgs: Array.from(document.querySelectorAll("svg")).map(function (s) {
        var r = s.getBoundingClientRect();
        return {width: r.width, height: r.height,
                texts: Array.from(s.querySelectorAll("text")).map(function (t) {
                  return t.textContent; })}; }),
      tables: Array.from(document.querySelectorAll("table")).map(function (t) {
        return Array.from(t.rows).map(function (r) {
          return Array.from(r.cells).map(function (c) { return c.textContent; }); }); }),
      external: Array.from(document.querySelectorAll("script[src], link, iframe, object"))
        .length,
      text: document.body.textContent,
      errors: errors
    };
    var pre = document.createElement("pre");
    pre.id = "render-check";
    pre.textContent = JSON.stringify(out);
    document.body.appendChild(pre);
  });
})();
</script>"""


@pytest.fixture(scope="module")
def chromium():
    exe = shutil.which("chromium")
    if exe is None:
        pytest.fail("chromium is not installed: run scripts/setup.sh (it installs Debian's "
                    "chromium, which this test opens the report pages in)", pytrace=False)
    return exe


def render(exe: str, page: Path, work: Path) -> dict:
    """Open a copy of ``page`` with :data:`CHECK_SCRIPT` in headless chromium; what
    rendered (the script's JSON) and the console lines."""
    text = page.read_text(encoding="utf-8")
    assert text.count("</head>") == 1
    copy = work / f"checked-{page.parent.name}.html"
    # in the head: listening before anything of the body loads or runs
    copy.write_text(text.replace("</head>", CHECK_SCRIPT + "</head>"), encoding="utf-8")
    cmd = [exe, "--headless", "--no-sandbox", "--disable-gpu", "--disable-quic",
           "--no-first-run", "--disable-background-networking", "--disable-component-update",
           "--disable-sync", f"--user-data-dir={work / 'chromium-profile'}",
           "--enable-logging=stderr", "--v=0",
           # a page that fetched anything would find no host
           "--host-resolver-rules=MAP * ~NOTFOUND", "--dump-dom", copy.as_uri()]
    proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                            start_new_session=True)
    try:
        dom, err = proc.communicate(timeout=BROWSER_TIMEOUT_S)
    except subprocess.TimeoutExpired:
        os.killpg(proc.pid, signal.SIGKILL)     # the browser this test started, its children
        proc.communicate()
        pytest.fail(f"chromium did not finish {page} within {BROWSER_TIMEOUT_S} s")
    assert proc.returncode == 0, err[-2000:]
    m = re.search(r'<pre id="render-check">(.*?)</pre>', dom, re.S)
    assert m, f"no render check in the dumped DOM of {page}: {err[-2000:]}"
    out = json.loads(html.unescape(m.group(1)))
    out["console"] = [ln for ln in err.splitlines() if ":CONSOLE" in ln]
    return out


def assert_rendered(r: dict, images: int, svgs: int = 0) -> None:
    """Every image decoded (inline PNG, non-zero size), every SVG has a box, every table
    a header and a row, nothing external, no script error or console line."""
    assert r["errors"] == [] and r["console"] == [], (r["errors"], r["console"])
    assert len(r["images"]) == images, [i["alt"] for i in r["images"]]
    for i in r["images"]:
        assert i["inline"] and i["width"] > 0 and i["height"] > 0, i
    assert len(r["svgs"]) == svgs
    for s in r["svgs"]:
        assert s["width"] > 0 and s["height"] > 0, s
    assert r["tables"], "no table"
    for t in r["tables"]:
        assert len(t) >= 2 and all(len(row) == len(t[0]) for row in t), t
    assert r["external"] == 0


def table_with(r: dict, first_header: str, *more: str) -> list:
    """The rendered table whose header starts with these cells."""
    want = [first_header, *more]
    found = [t for t in r["tables"] if t[0][:len(want)] == want]
    assert len(found) == 1, [t[0] for t in r["tables"]]
    return found[0]


def _written_pngs(directory: Path) -> int:
    """How many PNGs the command wrote beside the page; each must be on it, byte for byte
    (a truncated PNG still shows its width in the browser)."""
    pngs = [p.read_bytes() for p in directory.iterdir() if p.suffix == ".png"]
    text = (directory / "report.html").read_text(encoding="utf-8")
    embedded = [base64.b64decode(m) for m in
                re.findall(r'src="data:image/png;base64,([A-Za-z0-9+/=]+)"', text)]
    for png in pngs:
        assert png in embedded
    return len(pngs)


# ------------------------------------------------------------------ the check itself fails

def test_the_render_check_sees_a_broken_figure_an_empty_table_and_a_script_error(
        chromium, tmp_path):
    """Negative control: what the checks must catch, caught."""
    text = report_page.page("broken", ["meta"], [
        report_page.section("a", report_page.figure(b"not a png", "bad figure")),
        "<table></table><svg width='0' height='0'></svg>",
        "<script>undefined_function();</script>"])
    (tmp_path / "broken").mkdir()
    page = tmp_path / "broken" / "report.html"
    page.write_text(text)
    r = render(chromium, page, tmp_path)
    with pytest.raises(AssertionError):
        assert_rendered(r, images=1, svgs=1)
    assert r["images"][0]["width"] == 0
    assert [len(t) for t in r["tables"]] == [0]
    assert r["svgs"][0]["width"] == 0
    assert any("undefined_function" in e for e in r["errors"])
    assert any("undefined_function" in ln for ln in r["console"])


# -------------------------------------------------------------------- the relations chart

def test_the_relations_chart_is_linear_grouped_and_tells_before_from_after():
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    diagnostics = {
        "relations_before": [{"bag": "a", "subsystem": "transmission", "rms": 8.0,
                              "noise_rms": 4.0},
                             {"bag": "a", "subsystem": "pendulum", "rms": 1.0,
                              "noise_rms": 1.0},
                             {"bag": "b", "subsystem": "transmission", "rms": 40.0,
                              "noise_rms": 2.0},
                             {"bag": "b", "subsystem": "controller", "rms": 0.0,
                              "noise_rms": 0.0}],
        "relations_after": [{"bag": "a", "subsystem": "transmission", "rms": 4.2},
                            {"bag": "a", "subsystem": "pendulum", "rms": 0.9}]}
    rows = relation_ratios(diagnostics)
    # no noise level: left out; grouped by subsystem; after missing: NaN
    assert [(b, s) for b, s, _, _ in rows] == [("a", "transmission"), ("b", "transmission"),
                                               ("a", "pendulum")]
    assert [x for _, _, x, _ in rows] == [2.0, 20.0, 1.0]
    assert rows[0][3] == pytest.approx(1.05) and rows[1][3] != rows[1][3]
    fig = grouped_bars(plt, [f"{s} {b}" for b, s, _, _ in rows], [r[2] for r in rows],
                       [r[3] for r in rows], xlabel="ratio", reference=1.0)
    ax = fig.axes[0]
    assert ax.get_xscale() == "linear" and ax.get_xlim()[0] == 0.0
    before, after = ax.containers
    assert len(before) == len(after) == 3
    assert before[0].get_hatch() in (None, "") and after[0].get_hatch() == "///"
    assert before[0].get_facecolor() != after[0].get_facecolor()
    # the axis ends near the reference's cap, so 1.05 and 2.0 stay apart; the cut bar
    # (20) has its value written
    assert ax.get_xlim()[1] < 10.0
    texts = [t.get_text() for t in ax.texts]
    assert "20 (cut)" in texts and "1.05" in texts and "2" in texts
    assert [t.get_text() for t in ax.get_legend().get_texts()] == ["before", "after"]
    plt.close(fig)


# ------------------------------------------------------------------- the three commands

@pytest.fixture(scope="module")
def recordings(tmp_path_factory):
    """The estimation's experiments (friction, verification, hammer, braced) on the paper's
    rig with the issue's sensor imperfections, and a diagnosis case (sweep and hammer with
    mount backlash, a step to validate on): .npz files, one with an HTML name each."""
    d = tmp_path_factory.mktemp("recordings")
    truth = PlantParameters(**LIVE_SENSORS)
    table = all_protocols()
    protos = friction_protocols() + table["verification"] + table["hammer"] + \
        table["spring_braced"]
    est = []
    for i, p in enumerate(protos):
        tr = simulate(truth.with_(**p.rig, seed=i), C, Profile.from_spec(p.profile),
                      p.duration, hammer=p.hammer)
        tr.description = p.describe()
        name = f"{HOSTILE}.npz" if i == 0 else f"{p.experiment}_{i}.npz"
        save_trace(str(d / name), tr)
        est.append(d / name)
    suite = tuple(e for e in G.SUITE if e.name in ("sweep", "hammer", "step"))
    traces, _ = G.make_case(31, ["mount_backlash"], [20e-6], suite=suite)
    diag = []
    for name, tr in traces:
        path = d / (f"{HOSTILE}.npz" if name == "hammer" else f"{name}.npz")
        if name == "hammer":
            path = d / "diag" / path.name
            path.parent.mkdir()
        save_trace(str(path), tr)
        diag.append(path)
    step = next(p for p in diag if p.name == "step.npz")
    return {"estimate": est, "diagnose": [p for p in diag if p != step], "step": step}


@pytest.mark.slow
def test_estimate_page(chromium, recordings, tmp_path, capsys):
    out = tmp_path / "estimate"
    rc = cli.estimate_main([*map(str, recordings["estimate"]), "--design", str(DESIGN),
                            "--out", str(out)])
    capsys.readouterr()
    assert rc in (0, 1)
    assert (out / "report.html").is_file() and not list(out.glob(".staging-*"))
    summary = json.loads((out / "summary.json").read_text())
    r = render(chromium, out / "report.html", tmp_path)
    # each figure the run drew is on the page: Fig. 7, 8, 11, 9-10
    assert {"friction.png", "verification_0.png", "verification_1.png",
            "hammer.png"} <= {p.name for p in out.iterdir()}
    assert_rendered(r, images=_written_pngs(out))
    assert any("Fig. 7" in i["alt"] for i in r["images"])
    assert any("Fig. 9-10" in i["alt"] for i in r["images"])
    params = table_with(r, "parameter", "value (SI)", "unit")
    rows = {row[0]: row for row in params[1:]}
    assert set(rows) == set(summary["parameters"])
    lb_per_in = POUND_FORCE / INCH          # lb/in, lb s/in and lb s^2/in: lbf per inch
    for name, p in summary["parameters"].items():
        row = rows[name]
        assert float(row[1]) == pytest.approx(p["value"], rel=1e-5)
        if p["unit"] in ("N/m", "N s/m", "kg"):
            assert float(row[4]) == pytest.approx(p["value"] / lb_per_in, rel=1e-4), row
            lo, hi = (float(x) for x in row[6].strip("[]").split(","))
            assert (lo, hi) == pytest.approx([c / lb_per_in for c in p["ci95"]], rel=1e-4)
    assert rows["spring_rate"][5] == "lb/in" and rows["spring_rate"][7] == "48000 lb/in"
    assert rows["b1_plus_b2"][5] == "lb s/in" and rows["b1_plus_b2"][7] == "204 lb s/in"
    # the recording with an HTML name is text on the page, not an element
    assert HOSTILE in r["text"]


@pytest.fixture(scope="module")
def diagnosis(recordings, tmp_path_factory):
    out = tmp_path_factory.mktemp("diagnose")
    rc = diagnose_main(["--json", str(out / "diag.json"), "--out", str(out / "out"),
                        "--quiet", "--jobs", "1", *map(str, recordings["diagnose"])])
    assert rc == 0
    return out


@pytest.mark.slow
def test_diagnosis_page(chromium, diagnosis, tmp_path):
    out = diagnosis / "out"
    contract = json.loads((diagnosis / "diag.json").read_text())
    r = render(chromium, out / "report.html", tmp_path)
    assert_rendered(r, images=_written_pngs(out) + 1, svgs=1)    # + the NRMSE chart
    # the timeline: a track per recording, by name
    labels = " ".join(r["svgs"][0]["texts"])
    assert HOSTILE in labels and "sweep" in labels
    assert contract["effects"], "the case hides mount backlash"
    effects = table_with(r, "effect", "where")
    assert [row[0] for row in effects[1:]] == [e["name"] for e in contract["effects"]]
    for row, e in zip(effects[1:], contract["effects"]):
        assert row[3] == e["evidence"]
    nrmse = table_with(r, "signal", "NRMSE before", "NRMSE after")
    fit = contract["fit"]
    assert [row[0] for row in nrmse[1:]] == list(fit["before"])
    for row in nrmse[1:]:
        assert float(row[1]) == pytest.approx(fit["before"][row[0]], rel=1e-3)
        assert float(row[2]) == pytest.approx(fit["after"][row[0]], rel=1e-3)
    windows = table_with(r, "recording", "subsystem")
    assert len(windows) - 1 == len(contract["located"])
    assert HOSTILE in r["text"]


@pytest.mark.slow
def test_validate_page(chromium, diagnosis, recordings, tmp_path, capsys):
    out = tmp_path / "validate"
    js = tmp_path / "v.json"
    rc = validate.main(["--params", str(diagnosis / "out" / "params_fitted.yaml"),
                        "--baseline", str(PAPER_MODEL), "--out", str(out), "--json", str(js),
                        str(recordings["step"]), str(tmp_path / f"{HOSTILE}.npz")])
    capsys.readouterr()
    assert rc == 1                          # the missing one
    doc = json.loads(js.read_text())
    r = render(chromium, out / "report.html", tmp_path)
    assert_rendered(r, images=2)            # the recording's figure and the NRMSE chart
    fit = table_with(r, "signal", "unit", "NRMSE baseline", "NRMSE model")
    sigs = doc["recordings"]["step"]["signals"]
    base = doc["recordings"]["step"]["baseline"]["signals"]
    assert [row[0] for row in fit[1:]] == list(sigs)
    for row in fit[1:]:
        assert float(row[2]) == pytest.approx(base[row[0]]["nrmse"], rel=1e-3)
        assert float(row[3]) == pytest.approx(sigs[row[0]]["nrmse"], rel=1e-3)
    assert HOSTILE in r["text"]             # in the failed recording's line
    # --no-report: the figures, no page
    out2 = tmp_path / "validate2"
    assert validate.main(["--params", str(PAPER_MODEL), "--out", str(out2), "--no-report",
                          str(recordings["step"])]) == 0
    assert sorted(p.name for p in out2.iterdir()) == ["validate_step.png"]


def test_a_page_that_cannot_be_written_leaves_nothing_of_the_set(tmp_path, monkeypatch,
                                                                 capsys):
    """The page is in the staged set: when it fails, nothing of the set is written."""
    plant = PlantParameters()
    tr = simulate(plant, C, Profile.from_spec({"kind": "sine", "mode": "position",
                                               "amplitude": 1e-3, "frequency": 3.0}), 0.6)
    rec = tmp_path / "sine.npz"
    save_trace(str(rec), tr)

    def no_space(*a, **k):
        raise OSError(28, "No space left on device")

    monkeypatch.setattr(validate, "write_page", no_space)
    out = tmp_path / "out"
    rc = validate.main(["--params", str(PAPER_MODEL), "--out", str(out), str(rec)])
    err = capsys.readouterr().err.strip().splitlines()
    assert rc == 2 and len(err) == 1 and "nothing was changed" in err[0], err
    assert list(out.iterdir()) == []


@pytest.mark.slow
def test_diagnosis_without_plots(chromium, recordings, tmp_path):
    """``tvc-diagnose --no-plots`` (issue 13 item 3): no figure is drawn or written, the
    contract and the model file are still written, and the page renders with its tables and
    timeline (the NRMSE chart, drawn for the page, is its one image)."""
    out = tmp_path / "out"
    sweep = next(p for p in recordings["diagnose"] if p.name == "sweep.npz")
    rc = diagnose_main(["--json", str(tmp_path / "diag.json"), "--out", str(out), "--quiet",
                        "--jobs", "1", "--no-plots", str(sweep)])
    assert rc == 0
    assert not list(out.glob("*.png"))
    assert {"params_fitted.yaml", "diagnostics.json", "report.html"} <= {
        p.name for p in out.iterdir()}
    contract = json.loads((tmp_path / "diag.json").read_text())
    assert contract["fit"]["before"], "no NRMSE: the re-simulation did not run"
    r = render(chromium, out / "report.html", tmp_path)
    assert_rendered(r, images=1, svgs=1)
    table_with(r, "signal", "NRMSE before", "NRMSE after")
