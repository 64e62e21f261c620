"""The paper's numbers, converted to SI once, in one table.

Every inch-pound value printed in Schinstock, Scott and Haskew, "Modeling and Estimation for
Electromechanical Thrust Vector Control of Rocket Engines" (section "Model Verification"), is
listed here with its printed unit and its SI value. The misprints listed in
``shared/paper/NOTES.md`` are corrected here (``k_ii``, ``L``, ``p_f``, the unit of ``N``), and
nowhere else. Code everywhere else uses the SI column only (REP 103).

The pendulum geometry (``d1``, ``d2``, ``m_p``, ``d_cg``) and the drive limits are not in the
paper; they are this project's choices, listed in :data:`CHOSEN` with the reason for each.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Dict

# Exact definitions (NIST SP 811): 1 in = 0.0254 m, 1 lbf = 4.4482216152605 N.
INCH = 0.0254
POUND_FORCE = 4.4482216152605
STANDARD_GRAVITY = 9.80665

#: SI value of one unit of each inch-pound unit the paper uses.
UNIT_TO_SI: Dict[str, float] = {
    "in": INCH,
    "lb": POUND_FORCE,
    "lb s^2/in": POUND_FORCE / INCH,        # mass: lbf per (in/s^2) = 175.1268 kg
    "lb s/in": POUND_FORCE / INCH,          # damping: 175.1268 N s/m
    "lb/in": POUND_FORCE / INCH,            # stiffness: 175.1268 N/m
    "in-lb/A": INCH * POUND_FORCE,          # torque constant: 0.1129848 N m/A
    "in/rad": INCH,                         # screw-and-gear ratio N: m/rad
    "A/in": 1.0 / INCH,
    "A/(in s)": 1.0 / INCH,
    "A s/in": 1.0 / INCH,
    "A/lb": 1.0 / POUND_FORCE,
    "V/A": 1.0,
    "V/(A s)": 1.0,
    "1/s": 1.0,
    "ohm": 1.0,
    "H": 1.0,
    "V s/rad": 1.0,
}


@dataclass(frozen=True)
class PaperValue:
    """One printed value: what the paper says, in its unit, and the SI value code uses."""

    symbol: str
    printed: str
    paper_value: float
    paper_unit: str
    si_unit: str
    meaning: str

    @property
    def si(self) -> float:
        """The value in SI units (:attr:`si_unit`)."""
        return self.paper_value * UNIT_TO_SI[self.paper_unit]


def _v(symbol, printed, value, unit, si_unit, meaning) -> PaperValue:
    return PaperValue(symbol, printed, value, unit, si_unit, meaning)


#: The paper's table (section "Model Verification", items 1-3), misprints corrected.
PAPER_TABLE: Dict[str, PaperValue] = {p.symbol: p for p in (
    # 1) control gains
    _v("k_p", "68.47 A/in.", 68.47, "A/in", "A/m", "PID position gain, proportional"),
    _v("k_i", "173.43 A/in.-s", 173.43, "A/(in s)", "A/(m s)", "PID position gain, integral"),
    _v("k_d", "4.22 A-s/in.", 4.22, "A s/in", "A s/m", "PID position gain, derivative"),
    _v("k_pi", "0.2922 V/A", 0.2922, "V/A", "V/A", "PI current gain, proportional"),
    _v("k_ii", "3.58.14 V/A-s (misprint)", 358.14, "V/(A s)", "V/(A s)",
       "PI current gain, integral; zero k_ii/k_pi cancels R/L"),
    _v("k_f", "0.9758 A/lb", 0.9758, "A/lb", "A/N", "DFF filter gain"),
    _v("p_f", "1633 l/s (misprint)", 1633.0, "1/s", "1/s", "DFF filter break point"),
    # 2) motor
    _v("R", "0.38 ohm", 0.38, "ohm", "ohm", "motor resistance"),
    _v("L", "3.1 x 10^4 H (misprint)", 3.1e-4, "H", "H", "motor inductance"),
    _v("k_t", "0.7125 in.-lb/A", 0.7125, "in-lb/A", "N m/A", "motor torque constant"),
    _v("k_b", "0.0807 V-s/rad", 0.0807, "V s/rad", "V s/rad", "motor back-emf constant"),
    # 3) mechanics
    _v("N", "0.0062 (unit missing)", 0.0062, "in/rad", "m/rad",
       "nut travel per motor radian, eq. (2)"),
    _v("m_1", "13.8 lb-s^2/in.", 13.8, "lb s^2/in", "kg", "actuator equivalent mass, eq. (1)"),
    _v("m_2", "1.8 lb-s^2/in.", 1.8, "lb s^2/in", "kg", "pendulum equivalent mass, eq. (8)"),
    _v("b_1", "144 lb-s/in.", 144.0, "lb s/in", "N s/m", "actuator viscous damping"),
    _v("b_2", "60 lb-s/in.", 60.0, "lb s/in", "N s/m", "pendulum viscous damping"),
    _v("k", "4.8 x 10^4 lb/in.", 4.8e4, "lb/in", "N/m", "lumped spring rate"),
)}


def si(symbol: str) -> float:
    """SI value of a paper symbol, e.g. ``si("k")`` -> 8.406e6 N/m."""
    return PAPER_TABLE[symbol].si


@dataclass(frozen=True)
class ChosenValue:
    """A value the paper does not give, chosen here, with the reason."""

    symbol: str
    value: float
    si_unit: str
    reason: str


#: Values the paper leaves open. The pendulum geometry must satisfy m2 = J_p / d1^2 (eq. 8).
CHOSEN: Dict[str, ChosenValue] = {c.symbol: c for c in (
    ChosenValue("d_1", 0.5, "m", "actuator arm about the pivot; engine-sized (RL-10 gimbal)"),
    ChosenValue("d_2", 1.0, "m", "hammer arm: the hammer strikes the pendulum's bottom"),
    ChosenValue("m_p", 150.0, "kg", "pendulum mass, of the order of an RL-10 engine"),
    ChosenValue("d_cg", 0.6, "m", "pivot to c.g.; J_p = m2 d1^2 = 78.8 kg m^2 needs a radius "
                "of gyration 0.72 m about the pivot, so c.g. 0.6 m plus 0.41 m about the c.g."),
    ChosenValue("voltage_limit", 150.0, "V", "amplifier output limit (not printed)"),
    ChosenValue("current_limit", 30.0, "A", "amplifier current-command limit (not printed)"),
    ChosenValue("stroke_limit", 0.05, "m", "controller's stroke limit, about +/-5.7 deg at d1"),
    ChosenValue("hard_stop", 0.06, "m", "mechanical end of stroke, beyond the soft limit"),
    ChosenValue("drive_voltage_limit", 160.0, "V", "the drive's own output limit (its bus, "
                "not printed): above the controller's 150 V, so the controller's clip acts "
                "first and the drive's only on what bypasses it"),
    ChosenValue("drive_current_limit", 35.0, "A", "the drive's own current limit (not "
                "printed): a little above the controller's 30 A command limit, for the "
                "current loop's overshoot"),
    ChosenValue("rate_limit", 0.25, "m/s", "position-command rate limit"),
)}


def chosen(symbol: str) -> float:
    """SI value of a project-chosen quantity from :data:`CHOSEN`."""
    return CHOSEN[symbol].value


def paper_units_table() -> str:
    """Render the table as Markdown: symbol, printed, paper value and unit, SI value and unit."""
    rows = ["| symbol | printed | paper value | SI value | meaning |",
            "| --- | --- | --- | --- | --- |"]
    for p in PAPER_TABLE.values():
        rows.append(f"| {p.symbol} | {p.printed} | {p.paper_value:g} {p.paper_unit} "
                    f"| {p.si:.6g} {p.si_unit} | {p.meaning} |")
    return "\n".join(rows)


if __name__ == "__main__":  # pragma: no cover - a convenience for the README
    print(paper_units_table())
    print(f"(check: 1 lb s^2/in = {UNIT_TO_SI['lb s^2/in']:.4f} kg; "
          f"pi = {math.pi:.6f})")
