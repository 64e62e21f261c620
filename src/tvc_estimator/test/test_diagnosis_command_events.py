"""A controller mismatch never becomes a plant effect (issue 11, item 6): an input the
recorded commands hold beyond the controller model - here pulses in the logged current
command, the rest of the recording untouched - is said as ``unexplained`` at the
controller, located by its events (times, sizes), and no plant effect follows (the plant's
relations are judged from the recorded actuation: measured current and voltage)."""

from __future__ import annotations

import numpy as np
import pytest

from tvc_common.trace import Trace
from tvc_estimator.diagnosis import generator as G
from tvc_estimator.diagnosis.report import diagnose

#: pulses in the logged current command: recording index, start [s], width [s], height [A]
PULSES = ((0, 1.20, 0.010, 4.0), (0, 1.75, 0.020, -3.0), (1, 0.90, 0.015, 5.0))


@pytest.mark.slow
def test_pulses_in_the_recorded_command_are_located_at_the_controller_by_their_events():
    plant, ctrl = G.model_parameters()
    traces, _ = G.make_case(7, [], [], suite=G.CI_SUITE)
    changed = []
    for i, (name, tr) in enumerate(traces):
        ic = np.array(tr.signals["current_command"], dtype=float)
        for j, t0, w, h in PULSES:
            if j == i:
                ic[(tr.t >= t0) & (tr.t < t0 + w)] += h
        changed.append((name, Trace(t=tr.t, signals=dict(tr.signals, current_command=ic),
                                    description=dict(tr.description))))
    d = diagnose(changed, plant, ctrl)
    assert d.verdict == "mismatch"
    assert [(e["name"], e["where"]) for e in d.effects] == [("unexplained", "controller")], \
        d.effects
    events = d.effects[0]["events"]
    names = [n for n, _ in changed]
    # every pulse, held-in block or held-out, and nothing else
    assert len(events) == len(PULSES), events
    for j, t0, w, h in PULSES:
        mine = [e for e in events if e["bag"] == names[j] and t0 - 1e-3 <= e["t_peak_s"]
                <= t0 + w + 1e-3]
        assert len(mine) == 1, (names[j], t0, events)
        assert mine[0]["peak_A"] == pytest.approx(h, rel=0.1)
        assert mine[0]["area_A_s"] == pytest.approx(h * w, rel=0.25)
    assert "3 event(s), the largest +5 A" in d.effects[0]["evidence"]
