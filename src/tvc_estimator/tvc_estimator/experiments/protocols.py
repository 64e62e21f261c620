"""What each of the paper's experiments commands: rig configuration, controller mode, profile,
hammer blows and duration. The analysis half lives in :mod:`tvc_estimator.experiments`.

A protocol is plain data so that the same definition drives the in-process closed loop (fast,
for tests and Monte-Carlo runs) and a live run over ROS (the estimator node publishes the rig
configuration, the profile and the hammer requests, and records the run).
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Dict, List, Optional, Sequence, Tuple

from tvc_common import paper
from tvc_common.trace import HammerBlow
from tvc_controller.parameters import ControllerParameters, paper_controller_values
from tvc_controller.profiles import Profile
from tvc_estimator.model.report import safe_amplitude
from tvc_plant_sim.parameters import PlantParameters

#: The issue's sensor imperfections, for a simulated rig run live (``tvc-estimate --live``'s
#: default rig, and the main job's): current noise 0.5 % of 30 A rms and a 0.3 A offset,
#: load-cell noise 0.2 % of 20 kN rms, a 12-bit resolver, 5 um of string-pot noise.
LIVE_SENSORS = dict(current_noise=0.15, current_offset=0.3, load_noise=40.0, resolver_bits=12,
                    position_noise=5e-6)

#: Names of the experiments, in the order the paper presents them (+ the reversal test).
EXPERIMENTS = ("friction", "decrement", "spring_braced", "resonance", "masses",
               "verification", "hammer", "reversal")


@dataclass(frozen=True)
class Protocol:
    """One experiment run: the rig, what the controller follows, and for how long."""

    experiment: str
    description: str
    profile: Optional[dict]                  # None: no recording (design data only)
    duration: float
    rig: Dict[str, object] = field(default_factory=dict)     # plant parameter overrides
    hammer: Tuple[HammerBlow, ...] = ()
    needs: Tuple[str, ...] = ()               # signals the analysis needs

    def describe(self) -> Dict[str, object]:
        """The run's description, stored inside its bag (``/tvc/description``)."""
        return {"experiment": self.experiment, "description": self.description,
                "rig": dict(self.rig), "profile": self.profile, "duration": self.duration,
                "hammer": [b.__dict__ for b in self.hammer], "needs": list(self.needs)}


FRICTION_SPEEDS = (0.004, 0.008, 0.015, 0.025, 0.04, 0.06)   # m/s, six speeds as in Fig. 7
HAMMER_PEAKS = (150.0, 400.0, 1000.0, 2500.0, 6000.0)        # N at the hammer's arm d2


def friction_protocols(speeds: Sequence[float] = FRICTION_SPEEDS) -> List[Protocol]:
    """Closed-loop triangular position profiles, one per speed (Fig. 6)."""
    out = []
    for v in speeds:
        # legs of ~2 s: the closed loop follows a ramp with a velocity error that decays with
        # its slowest pole (~0.3 s), and the inertial force of that decay biases a short leg's
        # friction level (1 % low with 0.9 s legs, 0.1 % with 2 s)
        amplitude = min(0.045, max(0.002, v))
        period = 4 * amplitude / v
        out.append(Protocol(
            "friction", f"triangle at {v * 1e3:.0f} mm/s", duration=period + 0.1,
            profile={"kind": "triangle", "mode": "position", "amplitude": amplitude,
                     "speed": v, "periods": 1, "t_start": 0.1},
            needs=("actuator_position", "motor_current")))
    return out


def decrement_protocol() -> Protocol:
    """Free swing of the pendulum with the actuator detached, excited by the hammer (eq. 13)."""
    return Protocol("decrement", "free swing, actuator detached", duration=12.0,
                    profile={"kind": "hold", "mode": "off"},
                    rig={"attachment": "detached", "gravity_spring": True},
                    hammer=(HammerBlow(0.1, 3000.0, 5.0e-3),),
                    needs=("pendulum_position",))


def spring_braced_protocol() -> Protocol:
    """Pendulum braced; motor torque ramped slowly both ways (quasi-static)."""
    return Protocol("spring_braced", "braced pendulum, slow current ramp", duration=4.0,
                    profile={"kind": "triangle", "mode": "current", "amplitude": 8.0,
                             "speed": 8.0, "periods": 1, "t_start": 0.0},
                    rig={"attachment": "braced"},
                    needs=("actuator_position", "pendulum_position", "load_force"))


def resonance_protocol() -> Protocol:
    """Small-amplitude current-command sweep through the resonance (eq. 16-20)."""
    return Protocol("resonance", "current sweep 5-80 Hz", duration=6.2,
                    # hold: 0.5 Hz position bandwidth, 2 pi 0.5 (b1 + b2) / (k_t/N) = 220 A/m
                    profile={"kind": "chirp", "mode": "current", "amplitude": 1.0,
                             "f0": 5.0, "f1": 80.0, "duration": 6.0, "t_start": 0.1,
                             "hold_gain": 220.0},
                    needs=("motor_current", "load_force"))


VERIFICATION_FREQUENCIES = (1.0, 2.0, 3.0, 5.0, 8.0, 12.0, 18.0, 24.0, 27.0, 30.0, 36.0,
                            50.0)


def verification_protocols(freqs: Sequence[float] = VERIFICATION_FREQUENCIES,
                           model=None, ctrl=None) -> List[Protocol]:
    """Closed-loop stepped sine, 0.1 in, without and with DFF (Fig. 8, 11).

    The amplitude is reduced, frequency by frequency, where the prior model predicts that the
    current command or the command rate would pass half their limits (as the paper reduced
    it near the resonance to protect the hardware).
    """
    model = model or PlantParameters()
    ctrl = ctrl or ControllerParameters.from_mapping(paper_controller_values())
    out = []
    for dff in (False, True):
        amps = [safe_amplitude(model, ctrl, f, dff, 0.1 * paper.INCH) for f in freqs]
        spec = {"kind": "stepped_sine", "mode": "position", "amplitude": 0.1 * paper.INCH,
                "amplitudes": amps,
                "frequencies": list(freqs), "cycles": 6, "settle_cycles": 3,
                "min_settle": 1.0, "min_segment": 0.6, "dff": dff}
        duration = Profile.from_spec(spec).duration
        out.append(Protocol("verification", f"stepped sine, DFF {'on' if dff else 'off'}",
                            duration=duration, profile=spec,
                            needs=("position_command", "actuator_position",
                                   "pendulum_position", "load_force")))
    return out


def hammer_protocol(peaks: Sequence[float] = HAMMER_PEAKS) -> Protocol:
    """Hammer blows of rising amplitude, position held (Fig. 9, 10)."""
    blows = tuple(HammerBlow(0.1 + 0.5 * i, p, 2.0e-3) for i, p in enumerate(peaks))
    return Protocol("hammer", "hammer impulses, position held",
                    duration=0.1 + 0.5 * len(peaks), profile={"kind": "hold", "mode": "position"},
                    hammer=blows, needs=("load_force", "hammer_force"))


def reversal_protocol() -> Protocol:
    """Slow, small triangle: lost motion between motor position and load force at reversals."""
    return Protocol("reversal", "slow reversal, 0.5 mm at 1 mm/s", duration=4.1,
                    profile={"kind": "triangle", "mode": "position", "amplitude": 0.5e-3,
                             "speed": 1.0e-3, "periods": 2, "t_start": 0.1},
                    needs=("actuator_position", "load_force"))


def all_protocols() -> Dict[str, List[Protocol]]:
    """Every recorded experiment, keyed by experiment name ("masses" needs no recording)."""
    return {"friction": friction_protocols(), "decrement": [decrement_protocol()],
            "spring_braced": [spring_braced_protocol()], "resonance": [resonance_protocol()],
            "verification": verification_protocols(), "hammer": [hammer_protocol()],
            "reversal": [reversal_protocol()]}
