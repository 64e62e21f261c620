"""Experiments of another rig: name mapping, recognition from what a recording holds, and the
stepped sine's steps found from its command. Synthetic traces built here (1 kHz, seeded
noise), each command written from its definition, independent of the suite's profiles."""

import math
import os
import re

import numpy as np
import pytest

from tvc_common.errors import RecordingError
from tvc_common.trace import TRACE_SIGNALS, Trace
from tvc_estimator.experiments.campaign import (
    NEEDS,
    Run,
    _compare_spring_rate,
    check_run,
    estimate_parameters,
    load_names,
)
from tvc_estimator.experiments.frequency_response import find_segments, stepped_sine_response
from tvc_estimator.experiments.recognise import (
    SKIP,
    Unrecognised,
    command_shape,
    hammer_blows,
    match_name,
    parse_names,
    recognise,
    recording_name,
)
from tvc_plant_sim.parameters import PlantParameters

FS = 1000.0


def times(duration):
    return np.arange(int(round(duration * FS)) + 1) / FS


def triangle(t, amp, rate, t_start=0.1):
    """0 -> +amp -> -amp -> 0 at a constant rate, once, from t_start."""
    period = 4 * amp / rate
    s = np.clip(t - t_start, 0.0, period)
    u = (s * rate / amp) % 4.0
    x = np.where(u <= 1, u, np.where(u <= 3, 2 - u, u - 4)) * amp
    return np.where((t > t_start) & (t < t_start + period), x, 0.0)


def stepped(freqs, amps, durations, t_hold=0.3):
    """Sines at each frequency for the given durations (not whole cycles: the steps fall
    mid-cycle), between holds at zero; the truth (f, t_start, t_end) of each step."""
    parts, truth = [np.zeros(int(t_hold * FS))], []
    t0 = t_hold
    for f, a, d in zip(freqs, amps, durations):
        n = int(round(d * FS))
        tt = np.arange(n) / FS
        parts.append(a * np.sin(2 * np.pi * f * tt + 0.3))
        truth.append((f, t0, t0 + n / FS))
        t0 += n / FS
    parts.append(np.zeros(int(t_hold * FS)))
    c = np.concatenate(parts)
    return np.arange(c.size) / FS, c, truth


def log_chirp(t, amp, f0, f1, t_start, sweep):
    s = np.clip(t - t_start, 0.0, sweep)
    r = math.log(f1 / f0)
    phase = 2 * np.pi * f0 * sweep / r * (np.exp(r * s / sweep) - 1.0)
    return np.where((t > t_start) & (t < t_start + sweep), amp * np.sin(phase), 0.0)


def make_run(source, t, description=None, seed=0, **signals):
    """A trace with every signal of the table (NaN where not given), measured ones noisy."""
    rng = np.random.default_rng(seed)
    noise = {"actuator_position": 1e-6, "pendulum_position": 2e-6, "motor_current": 0.05,
             "load_force": 20.0, "hammer_force": 3.0}
    out = {}
    for name in TRACE_SIGNALS:
        x = signals.get(name)
        if x is None:
            out[name] = (rng.normal(0, noise[name], t.size) if name in noise
                         else np.full(t.size, np.nan))
        else:
            out[name] = np.asarray(x, float) + (rng.normal(0, noise[name], t.size)
                                                if name in noise else 0.0)
    return Run(source, Trace(t=t, signals=out, description=dict(description or {})))


def taken(run, names=()):
    return recognise(run.source, run.description, run.trace.t, run.trace.signals, NEEDS, names)


# ------------------------------------------------------------------ stepped-sine segmentation

FREQS = (2.0, 3.0, 5.0, 8.0, 12.0, 17.0, 22.0, 26.0, 29.0, 33.0, 40.0)
AMPS = (2.54e-3, 2.1e-3, 1.4e-3, 0.9e-3, 0.6e-3, 0.45e-3, 0.35e-3, 0.29e-3, 0.26e-3,
        0.23e-3, 0.19e-3)                    # down to 7.5 % of the largest, as near resonance


def test_steps_and_frequencies_found_from_the_command():
    durations = [max(1.13, 7.3 / f) for f in FREQS]        # steps mid-cycle
    t, c, truth = stepped(FREQS, AMPS, durations)
    found = find_segments(t, c)
    assert [round(f, 3) for f, _, _ in found] == list(FREQS)
    for (f, a, b), (f0, a0, b0) in zip(found, truth):
        assert f == pytest.approx(f0, rel=1e-5)
        # the first and last whole cycle inside the step (within a sample)
        assert a0 - 1 / FS <= a < a0 + 1 / f0 + 1 / FS, (f0, a, a0)
        assert b0 - 1 / f0 - 1 / FS < b <= b0 + 1 / FS, (f0, b, b0)
        assert (b - a) * f0 >= (b0 - a0) * f0 - 2.01


def test_steps_of_whole_cycles_from_holds_keep_every_cycle():
    """Steps of whole cycles starting at phase 0 out of a hold (the reference rig's): the
    boundaries are the steps' own, the first and last cycles included."""
    parts, truth, t0 = [np.zeros(200)], [], 0.2
    for f, n_cyc in ((2.0, 6), (5.0, 6), (40.0, 23)):
        n = int(round(n_cyc / f * FS))
        parts.append(1e-3 * np.sin(2 * np.pi * f * np.arange(n) / FS))
        truth.append((f, t0, t0 + n_cyc / f))
        t0 += n_cyc / f
    parts.append(np.zeros(200))
    c = np.concatenate(parts)
    found = find_segments(np.arange(c.size) / FS, c)
    assert len(found) == 3
    for (f, a, b), (f0, a0, b0) in zip(found, truth):
        assert f == pytest.approx(f0, rel=1e-6)
        assert a == pytest.approx(a0, abs=1e-6) and b == pytest.approx(b0, abs=1e-6)


def test_stepped_sine_response_without_frequencies_matches_the_true_schedule():
    durations = [max(1.13, 7.3 / f) for f in FREQS]
    t, c, truth = stepped(FREQS, AMPS, durations)
    rng = np.random.default_rng(3)
    # a first-order lag at 6 Hz as the "closed loop", plus noise
    a = math.exp(-2 * np.pi * 6.0 / FS)
    y = np.zeros_like(c)
    for i in range(1, c.size):
        y[i] = a * y[i - 1] + (1 - a) * c[i - 1]
    y += rng.normal(0, 1e-6, y.size)
    auto = stepped_sine_response(t, c, y)
    given = stepped_sine_response(t, c, y, segments=truth)
    assert auto.details["frequency_hz"] == pytest.approx(given.details["frequency_hz"],
                                                         rel=1e-5)
    assert np.allclose(auto.details["magnitude_db"], given.details["magnitude_db"], atol=0.05)
    assert np.allclose(auto.details["phase_deg"], given.details["phase_deg"], atol=0.5)
    # hand-given frequencies still win: a list of two finds only those two
    two = stepped_sine_response(t, c, y, frequencies_hz=[5.0, 12.0])
    assert two.details["frequency_hz"] == [5.0, 12.0]


def test_a_chirp_has_no_steps():
    t = times(8.4)
    c = log_chirp(t, 2.0, 3.0, 70.0, 0.2, 8.0)
    assert find_segments(t, c) == []
    shape = command_shape(t, c, "A")
    assert shape.kind == "chirp"
    assert shape.details["f0"] == pytest.approx(3.0, rel=0.1)
    assert shape.details["f1"] == pytest.approx(70.0, rel=0.05)


# ------------------------------------------------------------------ command shapes

def test_command_shapes():
    t = times(5.0)
    assert command_shape(t, None).kind == "absent"
    assert command_shape(t, np.zeros_like(t)).kind == "constant"
    assert command_shape(t, np.where(t > 0.2, 2e-3, 0.0), "m").kind == "step"
    tri = command_shape(t, triangle(t, 0.012, 0.01), "m")
    assert tri.kind == "triangle"
    assert tri.details["rate"] == pytest.approx(0.01, rel=1e-6)
    assert tri.details["amplitude"] == pytest.approx(0.012, rel=1e-6)
    # a single sine is neither a triangle nor a chirp nor steps
    assert command_shape(t, 1e-3 * np.sin(2 * np.pi * 3.0 * t)).kind == "other"
    # the position loop's output in a hold (noise) is no shape
    rng = np.random.default_rng(1)
    assert command_shape(t, rng.normal(0, 0.1, t.size), "A").kind == "other"
    ts, c, _ = stepped(FREQS[:4], AMPS[:4], [2.0] * 4)
    assert command_shape(ts, c, "m").kind == "stepped_sine"


def test_hammer_blows_found_above_the_noise():
    t = times(3.0)
    h = np.zeros_like(t)
    for t0, pk in ((0.2, 300.0), (0.8, 800.0), (1.4, 9000.0)):
        m = (t > t0) & (t < t0 + 5e-3)
        h[m] = pk * np.sin(np.pi * (t[m] - t0) / 5e-3)
    h += np.random.default_rng(2).normal(0, 3.0, t.size)
    blows = hammer_blows(t, h)
    assert len(blows) == 3 and blows[0] == pytest.approx(0.2, abs=0.005)
    assert hammer_blows(t, np.random.default_rng(3).normal(0, 3.0, t.size)) == []


# ------------------------------------------------------------------ recognition

def foreign(name, attachment=None):
    d = {"experiment": name}
    if attachment:
        d["rig"] = {"attachment": attachment}
    return d


def test_each_experiment_recognised_from_what_the_recording_holds():
    t = times(5.0)
    x = triangle(t, 0.012, 0.01)
    friction = make_run("out/tri_10/", t, foreign("triangle", "attached"),
                        position_command=x, actuator_position=x, pendulum_position=x)
    r = taken(friction)
    assert (r.experiment, r.configuration) == ("friction", "attached")
    assert r.why.startswith("recognised: constant-velocity position triangle")
    assert r.line(recording_name(friction.source)).startswith("tri_10: friction, attached (")

    small = triangle(t, 0.5e-3, 1e-3)
    assert taken(make_run("rev", t, foreign("slow"), position_command=small,
                          actuator_position=small, pendulum_position=small)
                 ).experiment == "reversal"
    # the same with the pendulum standing still: a braced rig
    assert taken(make_run("rev", t, foreign("slow"), position_command=small,
                          actuator_position=small)).experiment == "spring_braced"

    i = triangle(t, 10.0, 10.0)
    braced = make_run("braced", t, foreign("braced", "braced"), current_command=i,
                      position_command=np.zeros_like(t), actuator_position=6.5e-5 * i)
    assert (taken(braced).experiment, taken(braced).configuration) == ("spring_braced",
                                                                       "braced")
    # without rig.attachment: the actuator moves, the pendulum does not -> braced
    unnamed = make_run("b2", t, foreign("k_test"), current_command=i,
                       actuator_position=6.5e-5 * i, pendulum_position=np.zeros_like(t))
    assert taken(unnamed).configuration == "braced"
    # the same current triangle with the pendulum following: attached, refused
    follows = make_run("b3", t, foreign("k_test", "attached"), current_command=i,
                       actuator_position=6.5e-5 * i, pendulum_position=6.5e-5 * i)
    with pytest.raises(Unrecognised, match="braced spring test only on a braced rig"):
        taken(follows)

    tc = times(8.4)
    sweep = make_run("sweep", tc, foreign("sweep"), current_command=log_chirp(
        tc, 2.0, 3.0, 70.0, 0.2, 8.0), position_command=np.zeros_like(tc))
    r = taken(sweep)
    assert r.experiment == "resonance" and r.profile["kind"] == "chirp"
    assert r.configuration == "attached" and "configuration assumed" in r.why

    ts, c, truth = stepped(FREQS, AMPS, [max(1.13, 7.3 / f) for f in FREQS])
    r = taken(make_run("ss", ts, foreign("stepped_sine", "attached"), position_command=c,
                       pendulum_position=c))
    assert r.experiment == "verification"
    assert [round(s[0], 3) for s in r.profile["segments"]] == list(FREQS)


def test_hold_runs_told_apart_by_blows_and_release():
    t = times(6.0)
    h = np.zeros_like(t)
    for t0 in (0.2, 0.8, 1.4, 2.0, 2.6):
        m = (t > t0) & (t < t0 + 5e-3)
        h[m] = 2000.0 * np.sin(np.pi * (t[m] - t0) / 5e-3)
    held = np.zeros_like(t)
    ring = make_run("ring", t, foreign("ring_down", "attached"), hammer_force=h,
                    position_command=held)
    r = taken(ring)
    assert r.experiment == "hammer" and "5 hammer blows" in r.why
    # a hammer-excited swing of the detached pendulum is the decrement
    assert taken(make_run("hx", t, foreign("x", "detached"), hammer_force=h,
                          position_command=held)).experiment == "decrement"
    w = 2 * np.pi * 1.2
    x2 = 0.02 * np.exp(-0.06 * w * t) * np.cos(w * t)
    swing = make_run("free", t, foreign("free_swing", "detached"), pendulum_position=x2,
                     actuator_position=held, position_command=held)
    r = taken(swing)
    assert (r.experiment, r.configuration) == ("decrement", "detached")
    released = float(re.search(r"release from ([0-9.]+) mm", r.why).group(1))
    assert released == pytest.approx(20.0, rel=0.05)
    # nothing happens: refused, one line naming the recording
    with pytest.raises(Unrecognised) as exc:
        taken(make_run("idle.mcap", t, foreign("idle"), position_command=held))
    assert str(exc.value).startswith("idle.mcap: experiment 'idle' not recognised")
    assert "\n" not in str(exc.value) and "idle: skip" in str(exc.value)


def test_a_step_is_refused_and_the_batch_goes_on():
    t = times(1.5)
    step = np.where(t > 0.2, 2e-3, 0.0)
    i = triangle(times(5.0), 10.0, 10.0)
    runs = [make_run("step", t, foreign("step", "attached"), position_command=step,
                     actuator_position=step),
            make_run("braced", times(5.0), foreign("braced", "braced"),
                     current_command=i, actuator_position=6.5e-5 * i,
                     load_force=8e6 * 6.5e-5 * i)]
    rep = estimate_parameters(runs, PlantParameters())
    assert len(rep.errors) == 1 and rep.errors[0].startswith("step: experiment 'step' not "
                                                             "recognised: position command")
    assert rep.runs == [runs[1].taken_as.line("braced")]
    assert "spring_braced" in rep.results


# ------------------------------------------------------------------ the name mapping

def test_mapped_names_win_in_file_order_description_name_first():
    names = parse_names([("braced", "spring_braced"), ("triangle*", "friction"),
                         ("free_swing", {"experiment": "decrement", "attachment": "detached"}),
                         ("step*", SKIP), ("*", "hammer")], NEEDS, "m.yaml")
    assert match_name(names, "triangle", "triangle_5mms")[:2] == ("triangle*", "friction")
    # the description's name is tried first against every pattern, then the file name
    assert match_name(names, "braced", "step_3")[1] == "spring_braced"
    assert match_name(names, "", "step_3")[1:] == (SKIP, None, " on the file name")
    assert match_name(names, "free_swing", "x")[2] == "detached"
    assert match_name([], "braced", "braced") is None

    t = times(2.0)
    run = make_run("out/s/", t, foreign("free_swing"), position_command=np.zeros_like(t))
    r = taken(run, names)
    assert r.line("s") == "s: decrement, detached (mapping file, 'free_swing')"
    # a suite name in the description needs no mapping; the mapping file still wins
    assert taken(make_run("a", t, foreign("friction"))).why == (
        "named in the description; configuration assumed")
    assert taken(make_run("a", t, foreign("friction")),
                 parse_names([("friction", "hammer")], NEEDS)).experiment == "hammer"


def test_a_skipped_run_is_listed_not_analysed_nor_an_error():
    t = times(1.5)
    run = make_run("step", t, foreign("step"), position_command=np.where(t > 0.2, 2e-3, 0.0))
    check_run(run, parse_names([("step", SKIP)], NEEDS))
    assert run.experiment == SKIP
    rep = estimate_parameters([make_run("step", t, foreign("step"))], PlantParameters(),
                              names=parse_names([("st*", SKIP)], NEEDS))
    assert rep.errors == [] and rep.results == {} and rep.runs == [
        "step: skip, attached (mapping file, 'st*'; configuration assumed)"]


@pytest.mark.parametrize("entry, words", [
    (("braced", "spring"), "not an experiment"),
    (("braced", {"experiment": "spring_braced", "attachment": "glued"}), "attachment must"),
    (("braced", {"attachment": "braced"}), "needs 'experiment'"),
])
def test_bad_mapping_entries_are_one_line(entry, words):
    with pytest.raises(ValueError, match=words) as exc:
        parse_names([entry], NEEDS, "rig.yaml")
    assert str(exc.value).startswith("rig.yaml: experiments: 'braced'")


def test_mapping_file_experiments_section(tmp_path):
    good = tmp_path / "rig.yaml"
    good.write_text("experiments:\n  triangle_*: friction\n  braced: spring_braced\n")
    assert load_names(str(good)) == [("triangle_*", "friction", None),
                                     ("braced", "spring_braced", None)]
    bad = tmp_path / "bad.yaml"
    bad.write_text("experiments:\n  braced: springs\n")
    with pytest.raises(RecordingError, match="bad.yaml: experiments: 'braced' maps to"):
        load_names(str(bad))
    listed = tmp_path / "list.yaml"
    listed.write_text("experiments: [braced]\n")
    with pytest.raises(RecordingError, match="must map names"):
        load_names(str(listed))
    assert load_names(None) == []


def test_the_shipped_reference_rig_mapping_parses():
    path = os.path.join(os.path.dirname(__file__), "..", "config",
                        "reference_rig_mapping.yaml")
    names = load_names(path)
    assert match_name(names, "triangle", "triangle_5mms")[1] == "friction"
    assert match_name(names, "stepped_sine", "stepped_sine_dff_on")[1] == "verification"
    assert match_name(names, "step", "step")[1] == SKIP


# ------------------------------------------------------------------ the spring-rate comparison

def _est(value, half):
    return {"value": value, "ci95": [value - half, value + half], "unit": "N/m"}


def test_spring_rate_braced_against_eq16_in_one_line():
    agree = _compare_spring_rate(_est(8.25e6, 2e3), _est(8.26e6, 3e4))
    assert "agrees within the intervals" in agree
    apart = _compare_spring_rate(_est(8.25e6, 2e3), _est(8.6e6, 3e4))
    assert "beyond both 95 % intervals" in apart and "1.04x the braced" in apart
    assert "\n" not in apart
