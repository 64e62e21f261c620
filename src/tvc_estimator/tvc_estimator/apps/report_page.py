"""One report page per run: ``report.html``, the run read at a glance.

``tvc-estimate``, ``tvc-diagnose`` and ``tvc-validate`` each write one into their output
directory, inside the set they stage (:class:`tvc_common.output.StagedOutput`). The page is
self-contained: the figures the command drew anyway are embedded as base64 PNG, the timeline
of located windows is inline SVG, the style sheet is inline; no script, nothing fetched.

The functions here take plain data (the dicts the commands write as JSON, the PNG bytes of
their figures) and return HTML text; every string that came from a recording, a file name or
a message is HTML-escaped on its way in (:func:`esc`). Parameters are shown in SI with the
paper's inch-pound units beside, converted by the paper's own table
(:data:`tvc_common.paper.UNIT_TO_SI`).
"""

from __future__ import annotations

import base64
import fnmatch
import html
import math
import os
import shlex
import sys
from typing import Any, Dict, Iterable, List, Mapping, Optional, Sequence, Tuple

from tvc_common.output import atomic_write_text
from tvc_common.paper import PAPER_TABLE, UNIT_TO_SI
from tvc_common.units import to_si
from tvc_estimator.diagnosis.plots import grouped_bars_png

#: The page's file name in a command's output directory.
PAGE_NAME = "report.html"

#: A figure of the page: (file name it was written as, PNG bytes).
FigureFile = Tuple[str, bytes]


# ------------------------------------------------------------------------------------------
# units: SI with the paper's inch-pound beside
# ------------------------------------------------------------------------------------------

def _paper_units() -> Dict[str, str]:
    """SI unit -> the paper's unit of the same quantity: from the paper's table, and the
    inch and the pound-force (length and force) as the units table names them."""
    out = {p.si_unit: p.paper_unit for p in PAPER_TABLE.values() if p.si_unit != p.paper_unit}
    for unit in ("in", "lb"):
        out.setdefault(to_si(unit)[0], unit)
    return out


#: SI unit -> the paper's unit for it (``"N/m"`` -> ``"lb/in"``, ``"m"`` -> ``"in"``, ...).
PAPER_UNIT_OF = _paper_units()

#: An estimated quantity -> the paper's symbols it is (a sum of them, for ``b1_plus_b2``).
PAPER_SYMBOLS = {"m1": ("m_1",), "m2": ("m_2",), "b1": ("b_1",), "b2": ("b_2",),
                 "b2_load_cell": ("b_2",), "b1_plus_b2": ("b_1", "b_2"),
                 "spring_rate": ("k",), "spring_rate_eq16": ("k",),
                 "spring_rate_eq20": ("k",), "k_t": ("k_t",), "k_b": ("k_b",), "R": ("R",),
                 "L": ("L",), "N": ("N",)}


def inch_pound(value: Optional[float], si_unit: str) -> Optional[Tuple[float, str]]:
    """``value`` [``si_unit``] in the paper's unit for it, or None (no such unit, no
    value)."""
    unit = PAPER_UNIT_OF.get(si_unit)
    if unit is None or not _finite(value):
        return None
    return float(value) / UNIT_TO_SI[unit], unit


def paper_value(name: str) -> Optional[Tuple[float, str]]:
    """The paper's printed value of an estimated quantity (its unit the paper's), or None."""
    symbols = PAPER_SYMBOLS.get(name)
    if not symbols:
        return None
    values = [PAPER_TABLE[s] for s in symbols]
    if len({v.paper_unit for v in values}) != 1:
        return None
    return sum(v.paper_value for v in values), values[0].paper_unit


# ------------------------------------------------------------------------------------------
# building blocks
# ------------------------------------------------------------------------------------------

def esc(text: Any) -> str:
    """``text`` as HTML text, quotes too (it may come from a recording or a file name)."""
    return html.escape(str(text), quote=True)


def _finite(x: Any) -> bool:
    return isinstance(x, (int, float)) and not isinstance(x, bool) and math.isfinite(x)


def num(x: Any, digits: int = 4) -> str:
    """A number for a table cell (``-`` for none)."""
    return f"{x:.{digits}g}" if _finite(x) else "-"


def _interval(ci: Any, digits: int = 4, scale: float = 1.0) -> str:
    if not ci or len(ci) != 2 or not all(_finite(c) for c in ci):
        return "-"
    return f"[{num(ci[0] / scale, digits)}, {num(ci[1] / scale, digits)}]"


def table(header: Sequence[str], rows: Iterable[Sequence[str]], cls: str = "") -> str:
    """An HTML table; the cells are HTML already (escape text with :func:`esc`)."""
    rows = list(rows)
    if not rows:
        return '<p class="none">(none)</p>'
    head = "".join(f"<th>{esc(h)}</th>" for h in header)
    body = "".join("<tr>" + "".join(f"<td>{c}</td>" for c in r) + "</tr>" for r in rows)
    return (f'<table class="{esc(cls)}"><thead><tr>{head}</tr></thead>'
            f"<tbody>{body}</tbody></table>")


def figure(png: bytes, title: str, caption: str = "") -> str:
    """A figure: the PNG embedded as base64, its title and caption below."""
    data = base64.b64encode(png).decode("ascii")
    cap = f"<b>{esc(title)}</b>" + (f" {esc(caption)}" if caption else "")
    return (f'<figure><img alt="{esc(title)}" src="data:image/png;base64,{data}">'
            f"<figcaption>{cap}</figcaption></figure>")


def figures_grid(items: Sequence[str]) -> str:
    """Figures side by side (they wrap on a narrow window)."""
    return f'<div class="figs">{"".join(items)}</div>' if items else ""


def section(title: str, body: str) -> str:
    """A section with its heading."""
    return f"<section><h2>{esc(title)}</h2>{body}</section>"


def _para(text: str) -> str:
    return f"<p>{esc(text)}</p>"


def _list(items: Iterable[str]) -> str:
    items = list(items)
    return ("<ul>" + "".join(f"<li>{esc(i)}</li>" for i in items) + "</ul>") if items else ""


STYLE = """
body{font-family:system-ui,sans-serif;margin:1.2em auto;max-width:1500px;padding:0 1em;
color:#222}
h1{font-size:1.5em;margin-bottom:.2em}h2{font-size:1.2em;border-bottom:1px solid #ccc;
margin-top:1.6em}h3{font-size:1.05em}
.meta{color:#555;font-size:.9em}.meta code{word-break:break-all}
table{border-collapse:collapse;font-size:.88em;margin:.4em 0 1em}
th,td{border:1px solid #ccc;padding:.25em .5em;text-align:left;vertical-align:top}
th{background:#eee}tbody tr:nth-child(even){background:#f7f7f7}
td.n{text-align:right;font-variant-numeric:tabular-nums;white-space:nowrap}
.figs{display:flex;flex-wrap:wrap;gap:1em}
figure{flex:1 1 560px;margin:0;max-width:100%}figure img{max-width:100%;height:auto;
border:1px solid #ddd}figcaption{font-size:.85em;color:#444;margin-top:.3em}
.verdict{font-weight:bold;padding:.1em .5em;border-radius:.3em}
.mismatch{background:#fdd}.consistent{background:#dfd}.bad{color:#a00}
.none{color:#777}svg text{font-size:11px;font-family:system-ui,sans-serif}
"""


def page(title: str, meta: Sequence[str], sections: Sequence[str]) -> str:
    """The whole page: ``title``, lines of ``meta`` under it (text), then ``sections``
    (HTML from :func:`section`)."""
    lines = "".join(f"<div>{esc(m)}</div>" for m in meta)
    return ("<!DOCTYPE html>\n<html lang=\"en\"><head><meta charset=\"utf-8\">"
            f"<title>{esc(title)}</title><style>{STYLE}</style></head><body>"
            f"<h1>{esc(title)}</h1><div class=\"meta\">{lines}</div>"
            + "".join(sections) + "</body></html>\n")


def write_page(directory: str, text: str) -> str:
    """Write the page as ``directory/report.html`` (atomically); returns its path."""
    path = os.path.join(directory, PAGE_NAME)
    atomic_write_text(path, text)
    return path


def command_line(prog: str, argv: Optional[Sequence[str]]) -> str:
    """The command as typed (``argv`` None: this process's), for the page's header."""
    args = sys.argv[1:] if argv is None else argv
    return " ".join([prog] + [shlex.quote(str(a)) for a in args])


def read_figures(paths: Iterable[str]) -> List[FigureFile]:
    """(file name, bytes) of each PNG among ``paths`` (the files a command wrote)."""
    out = []
    for p in paths:
        if p.lower().endswith(".png"):
            with open(p, "rb") as fh:
                out.append((os.path.basename(p), fh.read()))
    return out


def _placed(figures: Sequence[FigureFile], order: Sequence[Tuple[str, str, str]]
            ) -> List[str]:
    """The figures in ``order`` ((file pattern, title, caption); ``{name}`` in a title is
    what the pattern's ``*`` matched), any others after it under their file names."""
    used = set()
    out = []
    for pattern, title, caption in order:
        for name, png in figures:
            if name in used or not fnmatch.fnmatch(name, pattern):
                continue
            used.add(name)
            stem = name[:-4]
            pre, _, post = pattern[:-4].partition("*")
            what = stem[len(pre):len(stem) - len(post)] if "*" in pattern else stem
            out.append(figure(png, title.format(name=what), caption))
    out += [figure(png, name) for name, png in figures if name not in used]
    return out


def _bars(labels: Sequence[str], before: Sequence[float], after: Sequence[float],
          heading: str, caption: str, **kw) -> Optional[str]:
    """A before / after bar chart (:func:`~tvc_estimator.diagnosis.plots.grouped_bars`)
    as a figure; None without matplotlib or values."""
    if not labels:
        return None
    try:
        png = grouped_bars_png(labels, before, after, **kw)
    except ImportError:
        return None
    return figure(png, heading, caption)


# ------------------------------------------------------------------------------------------
# parameters
# ------------------------------------------------------------------------------------------

def parameter_rows(parameters: Mapping[str, Mapping[str, Any]]) -> List[List[str]]:
    """One row per estimate: name, value and 95 % interval in SI, the same in the paper's
    inch-pound units, the paper's printed value, where it came from."""
    rows = []
    for name, p in parameters.items():
        value, unit = p.get("value"), p.get("unit", "")
        ip = inch_pound(value, unit)
        pv = paper_value(name)
        rows.append([esc(name), f'<span class="n">{esc(num(value, 6))}</span>', esc(unit),
                     esc(_interval(p.get("ci95"), 6)),
                     esc(num(ip[0], 5)) if ip else "-", esc(ip[1]) if ip else "",
                     esc(_interval(p.get("ci95"), 5, UNIT_TO_SI[ip[1]])) if ip else "-",
                     esc(f"{pv[0]:g} {pv[1]}") if pv else "-",
                     esc(p.get("source", p.get("method", "")))])
    return rows


PARAMETER_HEADER = ("parameter", "value (SI)", "unit", "95 % interval (SI)",
                    "inch-pound", "unit", "95 % interval (inch-pound)", "paper",
                    "from")


def _model_rows(before: Mapping[str, float], after: Mapping[str, float],
                units: Mapping[str, str]) -> List[List[str]]:
    rows = []
    for k in before:
        unit = units.get(k, "")
        b, a = before.get(k), after.get(k)
        ipb, ipa = inch_pound(b, unit), inch_pound(a, unit)
        change = 100 * (a / b - 1) if _finite(a) and _finite(b) and b else None
        pv = paper_value(k)
        rows.append([esc(k), esc(num(b, 6)), esc(num(a, 6)), esc(unit),
                     esc(f"{num(change, 3)} %") if change is not None else "-",
                     esc(f"{num(ipb[0], 5)} -> {num(ipa[0], 5)} {ipa[1]}")
                     if ipb and ipa else "-",
                     esc(f"{pv[0]:g} {pv[1]}") if pv else "-"])
    return rows


#: SI units of the model fields the estimate page lists before and after.
MODEL_UNITS = {"m1": "kg", "m2": "kg", "b1": "N s/m", "b2": "N s/m", "spring_rate": "N/m"}


# ------------------------------------------------------------------------------------------
# tvc-estimate
# ------------------------------------------------------------------------------------------

#: The estimate's figures, in the paper's order: (file pattern, title, caption).
ESTIMATE_FIGURES = (
    ("friction.png", "Friction current against velocity (cf. paper Fig. 7)",
     "Steady-state friction current of each constant-velocity run (points) with the fit "
     "through the origin (viscous friction) and the fit with a static-friction offset; the "
     "right axis is the friction force k_t I / N."),
    ("verification_*.png", "Closed-loop frequency response, run {name} (cf. paper Fig. 8, "
     "11).",
     "x2/xc measured (stepped sine, circles) against the prior model (before, red dashed) and "
     "the estimated model (after, blue solid)."),
    ("hammer.png", "Ring-down frequency against amplitude (cf. paper Fig. 9-10)",
     "Frequency of each half-cycle of the load force after a hammer blow against its "
     "amplitude: backlash lowers the frequency at small amplitudes."),
    ("resonance.png", "Resonance from the current sweep (eq. 15-16)",
     "Magnitude of load force over motor current and its coherence; the dotted line is the "
     "peak the spring rate is computed from."),
)


def estimate_page(summary: Mapping[str, Any], figures: Sequence[FigureFile] = (),
                  errors: Sequence[str] = (), command: str = "") -> str:
    """The page of an estimation: ``summary`` is what ``summary.json`` holds
    (:func:`tvc_estimator.experiments.campaign_report.write_outputs`), ``figures`` its
    PNGs, ``errors`` the lines the command printed on stderr."""
    prov = summary.get("provenance", {})
    meta = [f"made by: {command}" if command else "",
            f"{prov.get('created', '')}  tvc-estimate {prov.get('project_version', '')}",
            str(prov.get("prior", ""))]
    parts = []
    if errors:
        parts.append(section("Errors", f'<div class="bad">{_list(errors)}</div>'))
    parts.append(section("Figures, as in the paper", figures_grid(
        _placed(figures, ESTIMATE_FIGURES))
        or '<p class="none">(no experiment of this run has a figure)</p>'))
    parts.append(section("Estimated parameters", table(
        PARAMETER_HEADER, parameter_rows(summary.get("parameters", {})), "params")))
    before, after = summary.get("model_before", {}), summary.get("model_after", {})
    if before:
        parts.append(section("The model before (prior) and after (params.yaml)", table(
            ("field", "before", "after", "unit", "change", "inch-pound", "paper"),
            _model_rows(before, after, MODEL_UNITS))))
    chain = summary.get("chain", [])
    if chain:
        parts.append(section("How the estimates were chained", _list(chain)))
    rows = [[esc(name), esc(r.get("experiment", "")),
             "yes" if r.get("ok") else '<span class="bad">NOT USABLE</span>',
             esc(r.get("message", ""))]
            for name, results in summary.get("experiments", {}).items() for r in results]
    parts.append(section("Experiments", table(("experiment", "analysis", "usable", "result"),
                                              rows)))
    parts.append(section("Recordings, and what each was taken as",
                         _list(summary.get("runs", []))))
    return page("tvc-estimate: estimated parameters", [m for m in meta if m], parts)


# ------------------------------------------------------------------------------------------
# tvc-diagnose
# ------------------------------------------------------------------------------------------

DIAGNOSIS_FIGURES = (
    ("frequency_response.png", "Swept-sine frequency responses (cf. paper Fig. 8, 11)",
     "Magnitude measured (black) and re-simulated with the model before (red dashed) and "
     "after (blue dotted), where the measurement is coherent."),
    ("ring_down.png", "Ring-down frequency against amplitude (cf. paper Fig. 9-10)",
     "Measured (black circles), before (red x), after (blue +)."),
    ("restoring_force.png", "Restoring-force plots (cf. paper Fig. 7)",
     "Left: load force against deflection x1 - x2 (the spring). Right: drive force minus "
     "load force against velocity (the actuator's friction force)."),
    ("relations.png", "Relations before and after",
     "Each relation's residual rms over its noise rms, linear axis; 1 is the noise level, "
     "what a right model leaves. Before solid red, after hatched blue."),
    ("fit_*.png", "Recording {name}: measured and re-simulated",
     "Measured against re-simulated with the model before (red, solid) and after (blue, "
     "dashed); held-out blocks shaded (pendulum rig: located windows orange)."),
)

#: Colours of the subsystems on the timeline (in order of first appearance).
PALETTE = ("#d62728", "#1f77b4", "#2ca02c", "#9467bd", "#ff7f0e", "#8c564b", "#e377c2",
           "#17becf", "#7f7f7f", "#bcbd22")


def _tick_step(span: float) -> float:
    """A round step (1, 2 or 5 times a power of ten) giving 4 to 10 ticks over ``span``."""
    if not span > 0:
        return 1.0
    raw = span / 6.0
    p = 10.0 ** math.floor(math.log10(raw))
    return next(m * p for m in (1.0, 2.0, 5.0, 10.0) if m * p >= raw)


def timeline_svg(located: Sequence[Mapping[str, Any]],
                 spans: Mapping[str, Tuple[float, float]]) -> str:
    """The located windows on a timeline: one track per recording (its extent grey), one
    lane per subsystem located in it, each window a bar coloured by subsystem (its regime,
    band and score on hover). Inline SVG, one time axis for all."""
    names = list(spans) + sorted({w["bag"] for w in located} - set(spans))
    if not names:
        return ""
    subs = list(dict.fromkeys(w["subsystem"] for w in located))
    colour = {s: PALETTE[i % len(PALETTE)] for i, s in enumerate(subs)}
    t_max = max([spans[n][1] for n in spans] + [w["t_end"] for w in located] + [1e-9])
    t_min = min([spans[n][0] for n in spans] + [w["t_start"] for w in located] + [0.0])
    left, width, lane, gap = 230, 860, 16, 10
    scale = width / (t_max - t_min)

    def x(t: float) -> float:
        return left + (t - t_min) * scale

    body, y = [], 6
    for name in names:
        wins = [w for w in located if w["bag"] == name]
        lanes = list(dict.fromkeys(w["subsystem"] for w in wins)) or ["(none located)"]
        top = y
        t0, t1 = spans.get(name, (t_min, t_max))
        body.append(f'<rect x="{x(t0):.1f}" y="{top}" width="{max(x(t1) - x(t0), 1):.1f}" '
                    f'height="{lane * len(lanes)}" fill="#eee"/>')
        for k, sub in enumerate(lanes):
            yy = top + k * lane
            label = f"{name}  {sub}" if k == 0 else sub
            body.append(f'<text x="{left - 6}" y="{yy + lane - 4}" text-anchor="end">'
                        f"{esc(label)}</text>")
            for w in (w for w in wins if w["subsystem"] == sub):
                band = w.get("band_hz")
                tip = (f"{name}: {sub}, {w.get('regime', '')}, {w.get('signal') or ''}, "
                       f"{num(w['t_start'])}-{num(w['t_end'])} s"
                       + (f", {num(band[0])}-{num(band[1])} Hz" if band else "")
                       + f", score {num(w.get('score'), 3)}")
                op = 0.35 + 0.65 * min(max(float(w.get("score") or 0.0), 0.0), 1.0)
                body.append(f'<rect x="{x(w["t_start"]):.1f}" y="{yy + 2}" '
                            f'width="{max(x(w["t_end"]) - x(w["t_start"]), 1.5):.1f}" '
                            f'height="{lane - 4}" fill="{colour[sub]}" '
                            f'fill-opacity="{op:.2f}"><title>{esc(tip)}</title></rect>')
        y = top + lane * len(lanes) + gap
    step = _tick_step(t_max - t_min)
    t = math.ceil(t_min / step) * step
    while t <= t_max + 1e-12:
        body.append(f'<line x1="{x(t):.1f}" x2="{x(t):.1f}" y1="2" y2="{y}" stroke="#bbb" '
                    'stroke-width="0.5"/>')
        body.append(f'<text x="{x(t):.1f}" y="{y + 12}" text-anchor="middle">{t:g}</text>')
        t += step
    body.append(f'<text x="{left + width / 2}" y="{y + 26}" text-anchor="middle">t [s]'
                "</text>")
    lx, ly = left, y + 40
    for s in subs:
        body.append(f'<rect x="{lx}" y="{ly - 9}" width="10" height="10" '
                    f'fill="{colour[s]}"/><text x="{lx + 14}" y="{ly}">{esc(s)}</text>')
        lx += 24 + 7 * len(s)
    height = ly + 8
    return (f'<svg class="timeline" width="{left + width + 20}" height="{height}" '
            f'viewBox="0 0 {left + width + 20} {height}" role="img" '
            f'aria-label="located windows">{"".join(body)}</svg>')


def _effect_parameters(params: Mapping[str, Any]) -> str:
    parts = []
    for k, v in (params or {}).items():
        if not v or not _finite(v.get("value")):
            continue
        unit = v.get("unit", "")
        text = f"{k} = {num(v['value'], 5)} {unit} {_interval(v.get('ci95'), 5)}"
        ip = inch_pound(v["value"], unit)
        if ip:
            text += (f" ({num(ip[0], 5)} {ip[1]} "
                     f"{_interval(v.get('ci95'), 5, UNIT_TO_SI[ip[1]])})")
        parts.append(esc(text))
    return "<br>".join(parts) or "-"


def effect_rows(effects: Sequence[Mapping[str, Any]]) -> List[List[str]]:
    """One row per effect: name, where, parameters with 95 % intervals (inch-pound
    beside), evidence."""
    return [[esc(e.get("name", "")), esc(e.get("where", "")),
             _effect_parameters(e.get("parameters", {})), esc(e.get("evidence", ""))]
            for e in effects]


def _nrmse_section(fit: Mapping[str, Any]) -> str:
    before, after = fit.get("before") or {}, fit.get("after") or {}
    if not before:
        return '<p class="none">(no re-simulation: run without --no-sim for the NRMSE)</p>'
    sigs = list(before) + [k for k in after if k not in before]
    rows = []
    for s in sigs:
        b, a = before.get(s), after.get(s)
        change = 100 * (a / b - 1) if _finite(a) and _finite(b) and b else None
        rows.append([esc(s), f'<span class="n">{esc(num(b))}</span>',
                     f'<span class="n">{esc(num(a))}</span>',
                     esc(f"{num(change, 3)} %") if change is not None else "-"])
    held = " on the held-out data" if fit.get("held_out") else ""
    chart = _bars(sigs, [before.get(s, math.nan) for s in sigs],
                  [after.get(s, math.nan) for s in sigs], "NRMSE before and after",
                  "NRMSE = rms(measured - simulated) / rms(measured - mean), per signal"
                  + held + "; linear axis, 0 is a perfect fit.",
                  xlabel="NRMSE", title="NRMSE per signal, before and after")
    return (table(("signal", "NRMSE before", "NRMSE after", "change"), rows)
            + figures_grid([chart] if chart else []))


def _updated_rows(updated: Mapping[str, Mapping[str, Any]]) -> List[List[str]]:
    rows = []
    for k, v in updated.items():
        unit = v.get("unit", "")
        ipf, ipt = inch_pound(v.get("from"), unit), inch_pound(v.get("to"), unit)
        rows.append([esc(k), esc(num(v.get("from"), 6)), esc(num(v.get("to"), 6)), esc(unit),
                     esc(_interval(v.get("ci95"), 6)),
                     esc(f"{num(ipf[0], 5)} -> {num(ipt[0], 5)} {ipt[1]}")
                     if ipf and ipt else "-",
                     "yes" if v.get("shifted") else "no"])
    return rows


def diagnosis_page(contract: Mapping[str, Any], spans: Mapping[str, Tuple[float, float]],
                   figures: Sequence[FigureFile] = (),
                   diagnostics: Optional[Mapping[str, Any]] = None, model_source: str = "",
                   errors: Sequence[str] = (), command: str = "") -> str:
    """The page of a diagnosis: its ``contract`` (verdict, located, effects, fit),
    ``spans`` (recording name -> (first, last) time [s]), ``figures`` (PNG), the pendulum
    diagnosis's ``diagnostics`` (the effects below the fit gate), the ``errors`` printed."""
    verdict = str(contract.get("verdict", ""))
    meta = [m for m in (f"made by: {command}" if command else "",
                        f"model: {model_source}" if model_source else "",
                        f"recordings: {', '.join(spans)}") if m]
    parts = [section("Verdict", f'<p><span class="verdict {esc(verdict)}">{esc(verdict)}'
                                f"</span> ({len(contract.get('effects', []))} effect(s), "
                                f"{len(contract.get('located', []))} located window(s))</p>")]
    if errors:
        parts.append(section("Recordings left out", f'<div class="bad">{_list(errors)}</div>'))
    parts.append(section("Effects, with their evidence", table(
        ("effect", "where", "parameters (95 % interval; inch-pound)", "evidence"),
        effect_rows(contract.get("effects", [])))))
    below = (diagnostics or {}).get("below_fit_gate") or []
    if below:
        parts.append(section("Significant but below the fit gate (not in the model)", table(
            ("effect", "where", "parameters (95 % interval; inch-pound)", "evidence"),
            effect_rows(below))))
    located = contract.get("located", [])
    svg = timeline_svg(located, spans)
    rows = [[esc(w["bag"]), esc(w["subsystem"]), esc(w.get("signal") or "-"),
             esc(w.get("regime", "")), esc(f"{num(w['t_start'])} - {num(w['t_end'])}"),
             esc(_interval(w.get("band_hz"))), esc(num(w.get("score"), 3))] for w in located]
    parts.append(section("Located windows, per recording", (svg or "")
                         + "<details><summary>as a table</summary>"
                         + table(("recording", "subsystem", "signal", "regime", "t [s]",
                                  "band [Hz]", "score"), rows) + "</details>"))
    fit = contract.get("fit", {})
    parts.append(section("Fit per signal: NRMSE before and after", _nrmse_section(fit)))
    updated = fit.get("updated_parameters") or {}
    if updated:
        parts.append(section("Linear parameters re-estimated", table(
            ("field", "from", "to", "unit", "95 % interval", "inch-pound", "shifted"),
            _updated_rows(updated))))
    parts.append(section("Figures", figures_grid(_placed(figures, DIAGNOSIS_FIGURES))
                         or '<p class="none">(no figures: run without --no-sim)</p>'))
    return page("tvc-diagnose: model against recordings", meta, parts)


# ------------------------------------------------------------------------------------------
# tvc-validate
# ------------------------------------------------------------------------------------------

def _fit_rows(rec: Mapping[str, Any]) -> Tuple[List[str], List[List[str]]]:
    base = rec.get("baseline")
    header = ["signal", "unit", "NRMSE", "rel. error [%]"]
    if base:
        header = ["signal", "unit", "NRMSE baseline", "NRMSE model", "rel. error baseline [%]",
                  "rel. error model [%]"]
    rows = []
    for sig, f in rec.get("signals", {}).items():
        b = (base or {}).get("signals", {}).get(sig, {})
        cells = [esc(sig), esc(f.get("unit", ""))]
        if base:
            cells += [esc(num(b.get("nrmse"))), esc(num(f.get("nrmse"))),
                      esc(num(b.get("relative_error_percent"), 3)),
                      esc(num(f.get("relative_error_percent"), 3))]
        else:
            cells += [esc(num(f.get("nrmse"))), esc(num(f.get("relative_error_percent"), 3))]
        rows.append(cells)
    return header, rows


def validate_page(doc: Mapping[str, Any], figures: Optional[Mapping[str, bytes]] = None,
                  command: str = "") -> str:
    """The page of a validation: ``doc`` is what tvc-validate writes as JSON (model,
    baseline, recordings with their fit per signal, failed), ``figures`` the PNG of each
    recording (by its name)."""
    meta = [m for m in (f"made by: {command}" if command else "",
                        f"model: {doc.get('model', '')}",
                        f"baseline: {doc['baseline']}" if doc.get("baseline") else "") if m]
    parts = []
    failed = doc.get("failed") or []
    if failed:
        parts.append(section("Recordings that failed", f'<div class="bad">{_list(failed)}'
                                                        "</div>"))
    figures = figures or {}
    for name, rec in (doc.get("recordings") or {}).items():
        header, rows = _fit_rows(rec)
        body = [_para(f"{rec.get('path', '')}: {rec.get('rig', '')} rig, "
                      f"{rec.get('samples', '')} samples, {num(rec.get('duration_s'))} s")]
        body.append(table(header, rows))
        inv = rec.get("inverse_model_force_error_percent")
        if inv is not None:
            base_inv = (rec.get("baseline") or {}).get("inverse_model_force_error_percent")
            body.append(_para("inverse-model force error (IDIM processing): "
                              + (f"{num(base_inv, 3)} % (baseline) -> " if base_inv is not None
                                 else "") + f"{num(inv, 3)} %"))
        figs = []
        if name in figures:
            figs.append(figure(figures[name], f"{name}: measured and simulated",
                               "Measured (black), the model (blue) and the baseline (red "
                               "dashed) if given; the last panel is the force error."))
        base = rec.get("baseline")
        if base:
            sigs = [s for s in rec.get("signals", {}) if s in base.get("signals", {})]
            chart = _bars(sigs, [base["signals"][s].get("nrmse", math.nan) for s in sigs],
                          [rec["signals"][s].get("nrmse", math.nan) for s in sigs],
                          f"{name}: NRMSE, baseline and model",
                          "Linear axis, 0 is a perfect fit.", xlabel="NRMSE",
                          names=("baseline", "model"), title="NRMSE per signal")
            if chart:
                figs.append(chart)
        body.append(figures_grid(figs))
        parts.append(section(f"Recording {name}", "".join(body)))
    if not doc.get("recordings"):
        parts.append(section("Fit", '<p class="none">(no recording could be validated)</p>'))
    return page("tvc-validate: the model on other recordings", meta, parts)

