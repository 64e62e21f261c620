"""Analysis half of the paper's estimation experiments (pure numpy/scipy, no ROS, no I/O).

Each module turns recorded arrays (SI units, the project's fixed signal names) into an
:class:`~tvc_estimator.experiments.result.ExperimentResult` of named
:class:`~tvc_estimator.experiments.result.Estimate` objects with uncertainties:

- :mod:`.masses` - design-data masses and gravity spring, eqs. (1), (2), (8), (12)
- :mod:`.friction` - constant-velocity friction b1 + b2 and Coulomb force (Figs. 6, 7)
- :mod:`.decrement` - pendulum damping b2 from the free swing, eqs. (11)-(14)
- :mod:`.spring_braced` - spring rate k from the braced quasi-static test
- :mod:`.resonance` - spring rate k from the resonance, eqs. (15)-(20)
- :mod:`.frequency_response` - stepped-sine closed-loop response (Figs. 8, 11)
- :mod:`.hammer` - hammer ring-down, frequency vs amplitude (Figs. 9, 10)
- :mod:`.reversal` - lost motion (backlash width) at slow reversals
"""

from .decrement import log_decrement
from .frequency_response import (
                     bandwidth_3db,
                     compare_with_model,
                     resonant_peak,
                     stepped_sine_response,
)
from .friction import (
                     actuator_only_friction,
                     fit_friction,
                     friction_from_triangles,
                     pendulum_damping_from_load_cell,
                     steady_segments,
                     velocity_from_position,
)
from .hammer import frequency_vs_amplitude, ring_down
from .masses import (
                     actuator_mass,
                     gravity_spring,
                     masses_from_design_data,
                     pendulum_mass,
                     screw_ratio,
)
from .resonance import (
                     characteristic_coefficients,
                     resonance_from_sweep,
                     spring_rate_approx,
                     spring_rate_quadratic,
)
from .result import Estimate, ExperimentError, ExperimentResult, to_jsonable
from .reversal import lost_motion
from .spring_braced import spring_rate_braced

__all__ = [
    "Estimate", "ExperimentError", "ExperimentResult", "to_jsonable",
    "screw_ratio", "actuator_mass", "pendulum_mass", "gravity_spring",
    "masses_from_design_data",
    "steady_segments", "velocity_from_position", "fit_friction", "friction_from_triangles",
    "actuator_only_friction", "pendulum_damping_from_load_cell",
    "log_decrement",
    "spring_rate_braced",
    "characteristic_coefficients", "spring_rate_quadratic", "spring_rate_approx",
    "resonance_from_sweep",
    "stepped_sine_response", "bandwidth_3db", "resonant_peak", "compare_with_model",
    "ring_down", "frequency_vs_amplitude",
    "lost_motion",
]
