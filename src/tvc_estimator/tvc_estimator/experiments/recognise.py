"""Which of the suite's experiments a recording is, when another rig named it.

A run's description may name the experiment in the suite's words (``friction``,
``spring_braced``, ...: :mod:`tvc_estimator.experiments.protocols`). A campaign of another rig
names it in its own (``triangle``, ``braced``, ``free_swing``). Two ways across, in this order:

1. the name mapping: the mapping file's ``experiments:`` section, glob patterns on the
   description's experiment name or the recording's file name, first match in file order::

       experiments:
         braced: spring_braced
         free_swing: {experiment: decrement, attachment: detached}
         triangle*: friction
         step: skip                  # recorded, deliberately not analysed

2. when no name maps: what the recording holds. The rig configuration (the description's
   ``rig.attachment``, or braced when the pendulum stays put while the actuator moves), the
   loop mode (a position command that moves, or a current command that does) and the
   command's shape (:func:`command_shape`):

   ============================================  ================
   what the recording holds                      taken as
   ============================================  ================
   any command on a braced rig                   spring_braced
   position triangle (> 1 mm)                    friction
   position triangle (<= 1 mm)                   reversal
   position stepped sine                         verification
   current chirp (rising or falling)             resonance
   hammer blows, position held, attached         hammer
   release from an offset, actuator held, or     decrement
   hammer blows on a detached pendulum
   ============================================  ================

   Anything else (a position step, a current triangle on an attached rig, ...) is refused
   with one line saying what was found and how to name it.

Every run gets a :class:`Recognition`: the experiment, the configuration and why, one line
(:meth:`Recognition.line`).
"""

from __future__ import annotations

import fnmatch
import math
import os
from dataclasses import dataclass, field
from typing import Any, Collection, Dict, List, Mapping, Optional, Sequence, Tuple

import numpy as np

from .frequency_response import command_cycles, find_segments

__all__ = ["SKIP", "ATTACHMENTS", "Recognition", "Unrecognised", "Shape", "parse_names",
           "match_name", "command_shape", "hammer_blows", "recognise", "recording_name"]

#: The target of a name mapped to nothing: recorded, deliberately not analysed.
SKIP = "skip"
#: Rig configurations (the description's ``rig.attachment``).
ATTACHMENTS = ("attached", "detached", "braced")
#: The configuration an experiment is run in, when nothing says which.
_OWN_CONFIGURATION = {"spring_braced": "braced"}
#: Below this amplitude a position triangle is the reversal test (0.5 mm), above it a
#: friction run (2 mm and more).
REVERSAL_AMPLITUDE = 1.0e-3


class Unrecognised(ValueError):
    """A run that is none of the suite's experiments; the message is one line."""


@dataclass(frozen=True)
class Recognition:
    """What a run was taken as: a suite experiment (or :data:`SKIP`), its configuration, and
    why (``"mapping file, 'braced'"``, ``"recognised: current triangle ... on a braced rig"``).

    ``profile`` holds what recognition measured of the command that the analysis can use
    (a chirp's band, a stepped sine's segments), in the suite's profile keys.
    """

    experiment: str
    configuration: str
    why: str
    profile: Dict[str, Any] = field(default_factory=dict)

    def line(self, name: str) -> str:
        """One line: ``braced: spring_braced, braced (mapping file, 'braced')``."""
        return f"{name}: {self.experiment}, {self.configuration} ({self.why})"


def recording_name(source: str) -> str:
    """A recording's name: its file or directory name without the extension."""
    base = os.path.basename(os.path.normpath(source))
    stem, ext = os.path.splitext(base)
    return stem if ext in (".mcap", ".db3", ".npz") else base


# ------------------------------------------------------------------------------------------
# 1. the name mapping
# ------------------------------------------------------------------------------------------

def parse_names(pairs: Sequence[Tuple[str, Any]], known: Collection[str], where: str = ""
                ) -> List[Tuple[str, str, Optional[str]]]:
    """Check a mapping file's ``experiments:`` pairs: (pattern, experiment, attachment).

    Each value is an experiment's name (or ``skip``), or ``{experiment: NAME, attachment:
    attached|detached|braced}``. Raises :class:`ValueError` with one line naming ``where``
    and the bad entry.
    """
    out = []
    pre = f"{where}: " if where else ""
    for pattern, value in pairs:
        attachment = None
        if isinstance(value, dict):
            unknown = set(value) - {"experiment", "attachment"}
            if unknown or "experiment" not in value:
                raise ValueError(f"{pre}experiments: {pattern!r} needs 'experiment' (and "
                                 f"optionally 'attachment'), got {sorted(value)}")
            attachment = value.get("attachment")
            value = value["experiment"]
            if attachment is not None and attachment not in ATTACHMENTS:
                raise ValueError(f"{pre}experiments: {pattern!r}: attachment must be one of "
                                 f"{', '.join(ATTACHMENTS)}, got {attachment!r}")
        if not isinstance(value, str) or (value not in known and value != SKIP):
            raise ValueError(f"{pre}experiments: {pattern!r} maps to {value!r}, which is not "
                             f"an experiment (one of {', '.join(known)}, or {SKIP})")
        out.append((str(pattern), value, attachment))
    return out


def match_name(names: Sequence[Tuple[str, str, Optional[str]]], experiment: str,
               recording: str) -> Optional[Tuple[str, str, Optional[str], str]]:
    """The first entry whose pattern matches the description's experiment name, else the
    first that matches the recording's name: (pattern, experiment, attachment, and
    ``" on the file name"`` when it was the recording's name that matched, else ``""``).
    """
    for label, value in (("", experiment), (" on the file name", recording)):
        if not value:
            continue
        for pattern, target, attachment in names:
            if fnmatch.fnmatchcase(value, pattern):
                return pattern, target, attachment, label
    return None


# ------------------------------------------------------------------------------------------
# 2. what the recording holds
# ------------------------------------------------------------------------------------------

@dataclass(frozen=True)
class Shape:
    """A command's shape: ``absent``, ``constant``, ``step``, ``triangle``, ``chirp``,
    ``stepped_sine`` or ``other``, with what was measured (``details``) and a phrase."""

    kind: str
    details: Dict[str, Any]
    text: str


def _finite(x: Optional[np.ndarray], n: int) -> Optional[np.ndarray]:
    if x is None:
        return None
    x = np.asarray(x, dtype=float)
    if x.size != n or not np.all(np.isfinite(x)):
        return None
    return x


def command_shape(t: np.ndarray, command: Optional[np.ndarray], unit: str = "") -> Shape:
    """What a command signal does: held, a step, a constant-rate triangle, a chirp or a
    stepped sine.

    A triangle moves at one rate (within 2 %) on 90 % of the samples where it moves, and
    turns at least once; a step moves on under 1 % of its samples. An oscillating command is
    a stepped sine when :func:`~.frequency_response.find_segments` puts 60 % of its cycles
    into steps of one frequency, and a chirp when no 4 cycles share one frequency and the
    cycle frequency rises (or falls) steadily by a factor of 2 or more.
    """
    t = np.asarray(t, dtype=float)
    c = _finite(command, t.size)
    if c is None or t.size < 20:
        return Shape("absent", {}, "no command")
    span = float(np.ptp(c))
    scale = max(float(np.max(np.abs(c))), 1e-300)
    if span <= 1e-9 * scale or span == 0.0:
        return Shape("constant", {"level": float(c[0])}, "held")
    dt = np.diff(t)
    d = np.diff(c)
    moving = np.abs(d) > 1e-6 * span
    if np.mean(moving) < 0.01:
        n_steps = int(np.sum(np.abs(d) > 0.1 * span))
        return Shape("step", {"size": float(c[-1] - c[0]), "steps": n_steps},
                     f"{'a step' if n_steps == 1 else f'{n_steps} steps'} of "
                     f"{_value(span, unit)}")
    rate = d[moving] / dt[moving]
    r0 = float(np.median(np.abs(rate)))
    steady = np.abs(np.abs(rate) - r0) <= 0.02 * r0
    turns = int(np.sum(np.diff(np.sign(rate[steady])) != 0)) if steady.any() else 0
    if np.mean(steady) >= 0.9 and turns >= 1:
        amp = 0.5 * span
        return Shape("triangle", {"amplitude": amp, "rate": r0, "turns": turns},
                     f"triangle +/-{_value(amp, unit)} at {_value(r0, unit + '/s')}")
    tc = command_cycles(t, c)
    if tc.size >= 7:
        segs = find_segments(t, c)
        in_steps = sum(int(round((b - a) * f)) for f, a, b in segs)
        n_cyc = tc.size - 1
        freqs = 1.0 / np.diff(tc)
        if len(segs) >= 2 and in_steps >= 0.6 * n_cyc:
            fs = [f for f, _, _ in segs]
            return Shape("stepped_sine", {"segments": [list(s) for s in segs]},
                         f"stepped sine, {len(segs)} frequencies {min(fs):.3g}-"
                         f"{max(fs):.3g} Hz")
        if not segs and n_cyc >= 10:
            rho = _rank_correlation(np.arange(freqs.size), freqs)
            lo, hi = float(np.min(freqs)), float(np.max(freqs))
            if abs(rho) >= 0.9 and hi >= 2.0 * lo:
                f0, f1 = (lo, hi) if rho > 0 else (hi, lo)
                return Shape("chirp", {"f0": f0, "f1": f1},
                             f"chirp {f0:.3g}-{f1:.3g} Hz")
    return Shape("other", {}, "a command of no shape the suite runs")


def _value(x: float, unit: str) -> str:
    if unit.startswith("m"):
        return f"{x * 1e3:.3g} m{unit}"
    return f"{x:.3g} {unit}".rstrip()


def _rank_correlation(x: np.ndarray, y: np.ndarray) -> float:
    rx = np.argsort(np.argsort(x)).astype(float)
    ry = np.argsort(np.argsort(y)).astype(float)
    if np.std(rx) == 0 or np.std(ry) == 0:
        return 0.0
    return float(np.corrcoef(rx, ry)[0, 1])


def _noise(x: np.ndarray) -> float:
    """Robust sample-to-sample noise (MAD of the first difference over sqrt 2)."""
    d = np.diff(x)
    return float(1.4826 * np.median(np.abs(d - np.median(d))) / math.sqrt(2.0))


def hammer_blows(t: np.ndarray, hammer_force: Optional[np.ndarray]) -> List[float]:
    """The times of the hammer's blows: peaks of more than 20 times the force's noise (and
    1 % of the largest peak), 10 ms or more apart."""
    t = np.asarray(t, dtype=float)
    h = _finite(hammer_force, t.size)
    if h is None:
        return []
    h = h - float(np.median(h))
    peak = float(np.max(np.abs(h)))
    level = max(20.0 * _noise(h), 0.01 * peak)
    if peak <= 0 or level <= 0:
        return []
    out: List[float] = []
    for i in np.flatnonzero(np.abs(h) > level):
        if not out or t[i] - out[-1] > 0.01:
            out.append(float(t[i]))
    return out


def _released(t: np.ndarray, x2: Optional[np.ndarray], x1: Optional[np.ndarray]
              ) -> Optional[float]:
    """The offset the pendulum was released from, when it starts more than 20 noise levels
    from where it comes to rest and the actuator moves less than a tenth of that."""
    x2 = _finite(x2, t.size)
    if x2 is None or t.size < 50:
        return None
    # the rest position: the median of the second half (a decaying swing spends as long
    # above its rest as below)
    offset = float(np.median(x2[:5]) - np.median(x2[t.size // 2:]))
    if abs(offset) <= 20.0 * max(_noise(x2), 1e-300):
        return None
    x1 = _finite(x1, t.size)
    if x1 is not None and np.ptp(x1) > 0.1 * abs(offset):
        return None
    return offset


def recognise(source: str, description: Mapping[str, Any], t: np.ndarray,
              signals: Mapping[str, np.ndarray], known: Collection[str],
              names: Sequence[Tuple[str, str, Optional[str]]] = ()) -> Recognition:
    """What a run is: named in the suite's words, mapped by ``names`` (from
    :func:`parse_names`), or recognised from what it holds (module docstring).

    Raises :class:`Unrecognised` (one line with ``source``) when none of these says.
    """
    named = str(description.get("experiment", "") or "")
    rig = description.get("rig")
    attachment = rig.get("attachment") if isinstance(rig, dict) else None
    attachment = attachment if attachment in ATTACHMENTS else None
    hit = match_name(names, named, recording_name(source))
    if hit is not None:
        pattern, target, mapped_attachment, what = hit
        config, note = _configuration(target, mapped_attachment or attachment)
        return Recognition(target, config, f"mapping file, {pattern!r}{what}" + note)
    if named in known:
        config, note = _configuration(named, attachment)
        return Recognition(named, config, "named in the description" + note)
    return _from_recording(source, named, attachment, np.asarray(t, dtype=float), signals)


def _configuration(experiment: str, attachment: Optional[str]) -> Tuple[str, str]:
    if attachment is not None:
        return attachment, ""
    return _OWN_CONFIGURATION.get(experiment, "attached"), "; configuration assumed"


def _from_recording(source: str, named: str, attachment: Optional[str], t: np.ndarray,
                    signals: Mapping[str, np.ndarray]) -> Recognition:
    pos = command_shape(t, signals.get("position_command"), "m")
    cur = command_shape(t, signals.get("current_command"), "A")
    if pos.kind not in ("absent", "constant"):
        mode, shape = "position", pos
    elif cur.kind in ("triangle", "chirp", "stepped_sine", "step"):
        mode, shape = "current", cur
    else:
        mode, shape = "hold", pos
    x1 = _finite(signals.get("actuator_position"), t.size)
    x2 = _finite(signals.get("pendulum_position"), t.size)
    config = attachment
    if config is None and mode != "hold" and x1 is not None and x2 is not None \
            and np.ptp(x1) > 0 and np.ptp(x2) < 0.1 * np.ptp(x1):
        config = "braced"           # the actuator moves, the pendulum does not
    rig = {"attached": "an attached rig", "detached": "a detached rig",
           "braced": "a braced rig"}.get(config or "", "a rig of unnamed configuration")

    def taken(experiment: str, what: str, profile: Optional[Dict[str, Any]] = None,
              configuration: Optional[str] = None) -> Recognition:
        conf = configuration or config or "attached"
        assumed = "" if (configuration or config) else "; configuration assumed"
        return Recognition(experiment, conf, f"recognised: {what}{assumed}", profile or {})

    if config == "braced":
        return taken("spring_braced", f"{mode} {shape.text} on a braced rig")
    if mode == "hold":
        blows = hammer_blows(t, signals.get("hammer_force"))
        offset = _released(t, signals.get("pendulum_position"), signals.get("actuator_position"))
        if config == "detached" and (blows or offset is not None):
            what = (f"{len(blows)} hammer blow(s) on a detached pendulum" if blows else
                    f"release from {offset * 1e3:.3g} mm with the actuator held on {rig}")
            return taken("decrement", what)
        if blows and config != "detached":
            return taken("hammer", f"{len(blows)} hammer blows with the position held on "
                                   f"{rig}")
        if offset is not None:
            return taken("decrement", f"release from {offset * 1e3:.3g} mm with the actuator "
                                      "held", configuration="detached")
    if config != "detached":
        if mode == "position" and shape.kind == "triangle":
            amp, rate = shape.details["amplitude"], shape.details["rate"]
            if amp <= REVERSAL_AMPLITUDE:
                return taken("reversal", f"small position {shape.text} on {rig}")
            return taken("friction", f"constant-velocity position {shape.text} on {rig}",
                         {"kind": "triangle", "amplitude": amp, "speed": rate})
        if mode == "position" and shape.kind == "stepped_sine":
            segs = shape.details["segments"]
            return taken("verification", f"position {shape.text} on {rig}",
                         {"kind": "stepped_sine", "segments": segs})
        if mode == "current" and shape.kind == "chirp":
            f0, f1 = shape.details["f0"], shape.details["f1"]
            return taken("resonance", f"current {shape.text} on {rig}",
                         {"kind": "chirp", "f0": min(f0, f1), "f1": max(f0, f1)})
    what = ("position held, no hammer blow and no release" if mode == "hold"
            else f"{mode} command: {shape.text}")
    why = {"step": "no experiment of the suite analyses a step",
           "triangle": "a current triangle is the braced spring test only on a braced rig",
           }.get(shape.kind, "none of the suite's experiments")
    named_part = f" {named!r}" if named else ""
    raise Unrecognised(f"{source}: experiment{named_part} not recognised: {what} on {rig} "
                       f"({why}); name it in the mapping file's experiments: section "
                       f"(e.g. {recording_name(source)}: {SKIP})")
