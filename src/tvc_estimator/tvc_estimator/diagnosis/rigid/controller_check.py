"""The rigid axis's controller check: the recorded drive voltage against the documented
controller law on the recorded reference and position (issue 11, item 6).

On the EMPS benchmark's estimation set the law (:class:`~tvc_estimator.model.rigid_axis.
CascadedPPV`) reproduces the recorded voltage to its converter's step (0.01 V rms). A rig
whose recorded input holds more than the law - force pulses added to the drive, a
controller that is not the documented one - is told here, with the events where it
departs (times, sizes in V and N), so the departure is said as a controller mismatch; the
plant is judged from the recorded input all the same (the force relation uses it), and the
closed-loop re-simulation adds the departure at the drive.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Any, Dict, List, Optional

import numpy as np

from tvc_estimator.diagnosis.signal_tools import EVENT_Z, departure_events, robust_floor
from tvc_estimator.model import rigid_axis as RA

#: The law's first samples use the first position as history (its velocity filter):
#: not compared [samples].
HISTORY = 2
#: Events listed in the contract, largest first (all are counted).
MAX_LISTED = 10


@dataclass
class LawDeparture:
    """The recorded controller output less the documented law's, and where it departs."""

    t: np.ndarray
    d: np.ndarray                  # recorded u - law(q_ref, q) [V]; 0 over the history
    floor: float                   # its rms without events [V]
    rms: float                     # its rms [V]
    gain: float                    # drive gain [N/V]
    events: List[Dict[str, float]] = field(default_factory=list)

    @property
    def departs(self) -> bool:
        """Whether the recorded input holds something the law does not."""
        return bool(self.events)

    def summary(self) -> Dict[str, Any]:
        """JSON-able: rms and floor, event count, and the largest events in V and N."""
        largest = sorted(self.events, key=lambda e: -abs(e["peak"]))[:MAX_LISTED]
        return {"rms_V": self.rms, "floor_V": self.floor, "threshold_V": EVENT_Z * self.floor,
                "events": len(self.events),
                "largest": [{"t_start_s": e["t_start"], "t_end_s": e["t_end"],
                             "t_peak_s": e["t_peak"], "peak_V": e["peak"],
                             "peak_N": e["peak"] * self.gain,
                             "impulse_N_s": e["area"] * self.gain} for e in largest]}

    def sentence(self) -> str:
        """One line: how the recorded input departs, and where its largest events are."""
        if not self.departs:
            return (f"the recorded drive voltage follows the documented controller law "
                    f"({self.rms:.3g} V rms)")
        big = sorted(self.events, key=lambda e: -abs(e["peak"]))[:3]
        where = ", ".join(f"{e['peak']:+.3g} V ({e['peak'] * self.gain:+.4g} N) at "
                          f"t = {e['t_peak']:.3f} s" for e in big)
        return (f"the recorded drive voltage departs from the documented controller law by "
                f"{self.rms:.3g} V rms (its floor {self.floor:.2g} V): {len(self.events)} "
                f"event(s), the largest {where}; an input the law does not make (pulses "
                f"added at the drive, or another controller)")

    def drive_input(self) -> np.ndarray:
        """The departure at the events only (0 elsewhere) [V]: what a closed-loop
        re-simulation adds at the drive so it runs under the recorded actuation."""
        out = np.zeros_like(self.d)
        for e in self.events:
            on = (self.t >= e["t_start"]) & (self.t <= e["t_end"])
            out[on] = self.d[on]
        return out


def law_departure(rec: RA.AxisRecording) -> Optional[LawDeparture]:
    """The check on ``rec``; None without a documented controller, a recorded output or a
    reference."""
    ctrl = rec.controller
    if ctrl is None or rec.u is None or rec.q_ref is None:
        return None
    d = np.asarray(rec.u, float) - ctrl.output(rec.q_ref, rec.q)
    d[:HISTORY] = 0.0
    # a converter step, or (a simulation) round-off: never a zero floor
    floor = max(robust_floor(d[HISTORY:]), 1e-6 * float(ctrl.v_max))
    events = departure_events(rec.t, d, floor)
    rms = math.sqrt(float(np.mean(d[HISTORY:] ** 2))) if d.size > HISTORY else 0.0
    return LawDeparture(np.asarray(rec.t, float), d, floor, rms, float(ctrl.gain), events)
