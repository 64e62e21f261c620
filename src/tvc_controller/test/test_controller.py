"""Unit tests of tvc_controller.parameters and tvc_controller.controller."""

from __future__ import annotations

import ast
import dataclasses
import math
import pathlib

import numpy as np
import pytest

from tvc_controller.controller import (
    Controller,
    ControllerInputs,
    ControllerOutput,
    Mode,
    Setpoint,
)
from tvc_controller.laws import PICurrent, clip
from tvc_controller.parameters import (
    BOOLEAN_PARAMETERS,
    PARAMETER_CHOICES,
    PARAMETER_RANGES,
    ControllerParameters,
    InvalidParameter,
)

GAINS = dict(k_p=2695.67, k_i=6828.0, k_d=166.14, k_pi=0.2922, k_ii=358.14,
             k_f=0.219370, p_f=1633.0)
T = 2.5e-4
PACKAGE = pathlib.Path(__file__).resolve().parents[1] / "tvc_controller"


def params(**changes) -> ControllerParameters:
    return ControllerParameters(**dict(GAINS, **changes))


def rest(x=0.0, i=0.0, f=0.0, x2=math.nan) -> ControllerInputs:
    return ControllerInputs(actuator_position=x, motor_current=i, load_force=f,
                            pendulum_position=x2)


# ================================================================ parameters
def test_defaults_validate_and_match_brief():
    p = params().validate()
    assert (p.period, p.derivative_filter_hz, p.current_limit, p.voltage_limit,
            p.stroke_limit, p.rate_limit, p.dff_enabled, p.dff_form, p.position_feedback,
            p.derivative_on, p.watchdog_timeout) == (
        2.5e-4, 1000.0, 30.0, 150.0, 0.05, 0.25, False, "highpass", "actuator",
        "error", 0.05)


def test_gains_are_required():
    with pytest.raises(TypeError):
        ControllerParameters()  # type: ignore[call-arg]


INVALID = [
    ("k_p-negative", dict(k_p=-1.0), "k_p"),
    ("k_i-negative", dict(k_i=-1.0), "k_i"),
    ("k_d-negative", dict(k_d=-0.1), "k_d"),
    ("k_pi-negative", dict(k_pi=-0.2), "k_pi"),
    ("k_ii-negative", dict(k_ii=-1.0), "k_ii"),
    ("k_f-negative", dict(k_f=-0.2), "k_f"),
    ("k_p-nan", dict(k_p=math.nan), "k_p"),
    ("k_p-string", dict(k_p="2695"), "k_p"),
    ("k_p-bool", dict(k_p=True), "k_p"),
    ("p_f-zero", dict(p_f=0.0), "p_f"),
    ("period-zero", dict(period=0.0), "period"),
    ("period-negative", dict(period=-2.5e-4), "period"),
    ("period-too-long-for-current-loop", dict(period=6e-4, derivative_filter_hz=100.0), "period"),
    ("period-too-long-for-dff", dict(p_f=5000.0), "period"),
    ("derivative-filter-above-tustin-limit", dict(derivative_filter_hz=1500.0),
     "derivative_filter_hz"),
    ("current_limit-zero", dict(current_limit=0.0), "current_limit"),
    ("voltage_limit-negative", dict(voltage_limit=-1.0), "voltage_limit"),
    ("stroke_limit-zero", dict(stroke_limit=0.0), "stroke_limit"),
    ("rate_limit-inf", dict(rate_limit=math.inf), "rate_limit"),
    ("watchdog-shorter-than-period", dict(watchdog_timeout=1e-4), "watchdog_timeout"),
    ("dff_form-unknown", dict(dff_form="bandpass"), "dff_form"),
    ("position_feedback-unknown", dict(position_feedback="motor"), "position_feedback"),
    ("derivative_on-unknown", dict(derivative_on="both"), "derivative_on"),
    ("dff_enabled-not-bool", dict(dff_enabled="yes"), "dff_enabled"),
    ("prewarp-above-nyquist", dict(dff_prewarp_hz=2500.0), "dff_prewarp_hz"),
]


@pytest.mark.parametrize("changes,name", [(c, n) for _, c, n in INVALID],
                         ids=[i for i, _, _ in INVALID])
def test_validate_rejects_with_one_line_naming_parameter(changes, name):
    with pytest.raises(InvalidParameter) as info:
        params(**changes).validate()
    msg = str(info.value)
    assert isinstance(info.value, ValueError)
    assert "\n" not in msg
    assert msg.startswith(name), msg
    assert info.value.name == name


def test_controller_validates_its_parameters():
    with pytest.raises(InvalidParameter):
        Controller(params(k_p=-1.0))


def test_period_check_message_gives_the_numbers():
    with pytest.raises(InvalidParameter, match=r"omega_c\*period < 0.5"):
        params(period=6e-4, derivative_filter_hz=100.0).validate()


def test_from_mapping_roundtrip():
    p = params(dff_enabled=True, position_feedback="pendulum")
    assert ControllerParameters.from_mapping(p.to_mapping()) == p


def test_from_mapping_accepts_ints_and_yaml_values():
    d = dict(GAINS, k_p=2695, current_limit=30)
    p = ControllerParameters.from_mapping(d)
    assert isinstance(p.k_p, float) and p.k_p == 2695.0


@pytest.mark.parametrize("mapping,name", [
    (dict(GAINS, kp=1.0), "kp"),
    (dict(GAINS, voltage_limt=100.0), "voltage_limt"),
    ({k: v for k, v in GAINS.items() if k != "k_d"}, "k_d"),
    (dict(GAINS, k_i="fast"), "k_i"),
    (dict(GAINS, period=-1.0), "period"),
], ids=["unknown-kp", "unknown-misspelt", "missing-k_d", "string-gain", "bad-period"])
def test_from_mapping_errors_name_the_key(mapping, name):
    with pytest.raises(InvalidParameter) as info:
        ControllerParameters.from_mapping(mapping)
    assert repr(name) in str(info.value) or str(info.value).startswith(name)
    assert "\n" not in str(info.value)
    assert info.value.name == name


def test_parameter_ranges_cover_every_field_and_contain_defaults():
    p = params()
    names = {f.name for f in dataclasses.fields(ControllerParameters)}
    covered = set(PARAMETER_RANGES) | set(PARAMETER_CHOICES) | set(BOOLEAN_PARAMETERS)
    assert covered == names
    for name, (lo, hi, unit, desc) in PARAMETER_RANGES.items():
        assert lo < hi and unit and desc, name
        assert lo <= getattr(p, name) <= hi, name
    for name, (choices, desc) in PARAMETER_CHOICES.items():
        assert getattr(p, name) in choices and desc


def test_parameters_phase_margin_helper():
    pm = params().phase_margin()
    assert pm["digital_pm_deg"] == pytest.approx(83.25, abs=0.1)


# ================================================================ package hygiene
@pytest.mark.parametrize("module", ["__init__.py", "laws.py", "parameters.py", "controller.py"])
def test_core_modules_import_only_numpy_and_stdlib(module):
    """No rclpy, no tvc_plant_sim/tvc_estimator, no scipy in the controller core; of the
    shared package only its pure modules (never the node runtime)."""
    allowed = {"__future__", "math", "dataclasses", "enum", "typing", "numpy", "tvc_common"}
    for path in [PACKAGE / module]:
        tree = ast.parse(path.read_text())
        for node in ast.walk(tree):
            if isinstance(node, ast.Import):
                mods = [a.name.split(".")[0] for a in node.names]
            elif isinstance(node, ast.ImportFrom):
                if node.level > 0:
                    continue  # relative import within the package
                mods = [node.module.split(".")[0]]
                assert node.module != "tvc_common.ros_runtime", f"{path.name} imports rclpy"
            else:
                continue
            for m in mods:
                assert m in allowed, f"{path.name} imports {m}"


# ================================================================ controller basics
def test_off_gives_zero_volts_even_with_bad_sensors():
    c = Controller(params())
    for inp in (rest(0.01, 5.0, 100.0), rest(math.nan, math.nan, math.nan)):
        out = c.step(inp, Setpoint(Mode.OFF))
        assert out.voltage == 0.0 and out.current_command == 0.0
        assert out.mode is Mode.OFF and out.fault == ""


def test_off_resets_integrators():
    c = Controller(params())
    for _ in range(200):
        c.step(rest(0.0, 0.0), Setpoint(Mode.CURRENT, current=10.0))
    assert c.current_loop.integral != 0.0
    c.step(rest(), Setpoint(Mode.OFF))
    assert c.current_loop.integral == 0.0 and c.pid.integral == 0.0
    fresh = Controller(params())
    a = c.step(rest(0.0, 1.0), Setpoint(Mode.CURRENT, current=10.0))
    b = fresh.step(rest(0.0, 1.0), Setpoint(Mode.CURRENT, current=10.0))
    assert a == b


def test_current_mode_bypasses_pid():
    p = params()
    c = Controller(p)
    pi = PICurrent(p.k_pi, p.k_ii, p.period, p.voltage_limit)
    rng = np.random.default_rng(3)
    for k in range(500):
        i_req = float(rng.uniform(-50, 50))
        i_meas = float(rng.uniform(-5, 5))
        x = float(rng.uniform(-0.2, 0.2))        # wildly moving position: must not matter
        out = c.step(rest(x, i_meas, float(rng.normal(0, 1e4))),
                     Setpoint(Mode.CURRENT, position=0.03, current=i_req))
        expected_ic = clip(i_req, -p.current_limit, p.current_limit)
        assert out.current_command == expected_ic
        assert out.voltage == pi.step(expected_ic, i_meas)
        assert out.dff_term == 0.0 and out.mode is Mode.CURRENT
    assert c.pid.integral == 0.0


def test_current_mode_refuses_nan_current_and_holds_last_valid():
    c = Controller(params())
    c.step(rest(), Setpoint(Mode.CURRENT, current=4.0))
    out = c.step(rest(), Setpoint(Mode.CURRENT, current=math.nan))
    assert out.current_command == 4.0
    assert out.fault.startswith("setpoint refused")


def test_position_mode_tracks_a_small_step_with_rate_limit():
    p = params()
    c = Controller(p)
    outs = [c.step(rest(), Setpoint(Mode.POSITION, position=0.001)) for _ in range(10)]
    cmds = [o.position_command for o in outs]
    assert cmds[0] == pytest.approx(p.rate_limit * p.period)
    assert np.all(np.diff(cmds) <= p.rate_limit * p.period + 1e-15)
    assert all(o.current_command > 0 for o in outs)


def test_position_mode_chain_pid_minus_dff_then_clip():
    c = Controller(params(dff_enabled=True))
    c.step(rest(f=0.0), Setpoint(Mode.POSITION, position=0.0))
    out = c.step(rest(f=2000.0), Setpoint(Mode.POSITION, position=0.0))  # compressive step
    assert out.dff_term > 0.0                      # high-pass passes the step
    assert out.current_command == pytest.approx(c.pid.output - out.dff_term)
    assert out.current_command < 0.0               # PID at rest: I_c = -G_f F_t


def test_dff_highpass_washes_out_and_lowpass_does_not():
    outs = {}
    for form in ("highpass", "lowpass"):
        c = Controller(params(dff_enabled=True, dff_form=form, k_i=0.0))
        c.step(rest(), Setpoint(Mode.POSITION))
        for _ in range(100):
            out = c.step(rest(f=1000.0), Setpoint(Mode.POSITION))
        outs[form] = out
    assert abs(outs["highpass"].dff_term) < 1e-3
    assert outs["lowpass"].dff_term == pytest.approx(0.219370 * 1000.0, rel=1e-6)
    assert outs["lowpass"].current_command == -30.0   # 219 A of DFF: clamped


def test_dff_disabled_gives_zero_term_and_setpoint_override():
    c = Controller(params(dff_enabled=False))
    c.step(rest(), Setpoint(Mode.POSITION))
    assert c.step(rest(f=1000.0), Setpoint(Mode.POSITION)).dff_term == 0.0
    # enable with a standing load: the high-pass starts at steady state, no kick
    on = c.step(rest(f=1000.0), Setpoint(Mode.POSITION, dff_enabled=True))
    assert on.dff_term == pytest.approx(0.0, abs=1e-12)
    on2 = c.step(rest(f=1500.0), Setpoint(Mode.POSITION, dff_enabled=True))
    assert on2.dff_term > 0.0


def test_entering_position_from_current_is_bumpless():
    c = Controller(params())
    for _ in range(50):
        last = c.step(rest(0.01, 3.0), Setpoint(Mode.CURRENT, current=7.0))
    out = c.step(rest(0.01, 3.0), Setpoint(Mode.POSITION, position=0.01))
    assert out.current_command == pytest.approx(last.current_command, abs=1e-12)
    assert out.position_command == pytest.approx(0.01)
    assert abs(out.voltage - last.voltage) < 0.5   # PI kept running


def test_entering_position_starts_command_at_measured_position_inside_stroke():
    c = Controller(params())
    out = c.step(rest(0.07, 0.0), Setpoint(Mode.POSITION, position=0.07))
    assert out.position_command == 0.05


def test_controller_anti_windup_with_blocked_actuator():
    """Actuator blocked at 0 while commanded to 40 mm for 1 s: integrators stay bounded and
    the current command leaves saturation as soon as the command crosses back."""
    p = params()
    c = Controller(p)
    for _ in range(4000):
        out = c.step(rest(0.0, 0.0), Setpoint(Mode.POSITION, position=0.04))
    assert out.current_command == p.current_limit and out.voltage == p.voltage_limit
    assert abs(c.pid.integral) <= p.current_limit
    assert abs(c.current_loop.integral) <= p.voltage_limit
    n = 0
    while c.step(rest(0.0, 0.0), Setpoint(Mode.POSITION, position=-0.01)).position_command > 0:
        n += 1
    # the command reaches the actuator 0.04 / (0.25 m/s) = 0.16 s = 640 steps later;
    # then the current command must leave the limit at once (without anti-windup the PID
    # integral would hold k_i * 0.04 m * 1 s = 270 A and keep it at +30 A for seconds)
    out = c.step(rest(0.0, 0.0), Setpoint(Mode.POSITION, position=-0.01))
    assert 630 <= n <= 650
    assert out.current_command < 0.5 * p.current_limit


def test_switching_modes_resets_laws_that_start_acting():
    c = Controller(params(derivative_on="measurement"))   # no derivative kick to saturate
    for _ in range(100):
        c.step(rest(0.0, 0.0), Setpoint(Mode.POSITION, position=0.01))
    assert c.pid.integral != 0.0
    c.step(rest(0.0, 0.0), Setpoint(Mode.CURRENT, current=1.0))
    assert c.pid.integral == 0.0


# ================================================================ faults
def test_nan_position_setpoint_refused_and_reported():
    c = Controller(params())
    for _ in range(100):
        c.step(rest(), Setpoint(Mode.POSITION, position=0.002))
    out = c.step(rest(), Setpoint(Mode.POSITION, position=math.nan))
    assert out.fault == "setpoint refused: position nan"
    assert math.isfinite(out.voltage)
    for _ in range(100):
        out = c.step(rest(), Setpoint(Mode.POSITION, position=math.inf))
    assert out.position_command == pytest.approx(0.002)   # kept the last valid request
    assert "setpoint refused" in out.fault


@pytest.mark.parametrize("field,p_changes,mode", [
    ("actuator_position", {}, Mode.POSITION),
    ("motor_current", {}, Mode.POSITION),
    ("motor_current", {}, Mode.CURRENT),
    ("load_force", dict(dff_enabled=True), Mode.POSITION),
    ("pendulum_position", dict(position_feedback="pendulum"), Mode.POSITION),
], ids=["actuator_position", "motor_current-position", "motor_current-current",
        "load_force-dff-on", "pendulum_position-pendulum-feedback"])
def test_nan_sensor_gives_zero_volts_and_freezes_state(field, p_changes, mode):
    p = params(**p_changes)
    good = dict(actuator_position=0.0, motor_current=0.0, load_force=0.0, pendulum_position=0.0)
    sp = Setpoint(mode, position=0.003, current=5.0)
    a, b = Controller(p), Controller(p)
    for _ in range(30):
        a.step(ControllerInputs(**good), sp)
        b.step(ControllerInputs(**good), sp)
    integrals = (a.pid.integral, a.current_loop.integral)
    bad = a.step(ControllerInputs(**dict(good, **{field: math.nan})), sp)
    assert bad.voltage == 0.0
    assert bad.fault == f"non-finite {field}"
    assert (a.pid.integral, a.current_loop.integral) == integrals
    # the faulty step changed nothing: a continues exactly like b
    for _ in range(20):
        assert a.step(ControllerInputs(**good), sp) == b.step(ControllerInputs(**good), sp)


def test_unused_sensors_are_not_checked():
    c = Controller(params())                              # actuator feedback, DFF off
    out = c.step(rest(0.0, 0.0, f=math.nan, x2=math.nan), Setpoint(Mode.POSITION))
    assert out.fault == ""
    out = c.step(rest(math.nan, 0.0), Setpoint(Mode.CURRENT, current=1.0))
    assert out.fault == "" and out.voltage != 0.0


def test_unknown_mode_refused():
    c = Controller(params())
    out = c.step(rest(), Setpoint("bogus"))  # type: ignore[arg-type]
    assert out.fault.startswith("setpoint refused: mode") and out.voltage == 0.0
    assert c.step(rest(), Setpoint("current", current=1.0)).mode is Mode.CURRENT  # str ok


def test_absurd_finite_inputs_do_not_produce_non_finite_output():
    c = Controller(params(dff_enabled=True))
    c.step(rest(), Setpoint(Mode.POSITION))
    out = c.step(rest(1e308, -1e308, 1e308), Setpoint(Mode.POSITION, position=0.0))
    assert all(math.isfinite(v) for v in (out.voltage, out.current_command,
                                          out.position_command, out.dff_term))
    assert abs(out.voltage) <= 150.0


def test_deterministic():
    def run():
        c = Controller(params(dff_enabled=True))
        return [c.step(rest(0.001 * math.sin(k / 50), math.cos(k / 7), 100.0 * math.sin(k / 9)),
                       Setpoint(Mode.POSITION, position=0.004)) for k in range(300)]
    assert run() == run()


# ================================================================ fuzz: limits under abuse
class _ToyPlant:
    """Rigid actuator + pendulum on one mass, R-L motor with back-emf (paper Fig. 4 lumped)."""

    def __init__(self):
        self.m = (13.8 + 1.8) * 175.1268
        self.b = (144.0 + 60.0) * 175.1268
        self.kf = 0.7125 * 0.1129848 / (0.0062 * 0.0254)     # N/A, eq. 9
        self.ke = 0.0807 / (0.0062 * 0.0254)                 # V/(m/s)
        self.R, self.L = 0.38, 3.1e-4
        self.x = self.v = self.i = 0.0

    def step(self, volts):
        ae = math.exp(-self.R * T / self.L)
        self.i = self.i * ae + (volts - self.ke * self.v) / self.R * (1 - ae)
        f = self.kf * self.i
        am = math.exp(-self.b * T / self.m)
        vs = f / self.b
        self.x += vs * T + (self.v - vs) * (self.m / self.b) * (1 - am)
        self.v = self.v * am + vs * (1 - am)
        self.x = max(-0.06, min(0.06, self.x))


def _weird(rng, normal, p_nan=0.03):
    r = rng.random()
    if r < p_nan:
        return math.nan
    if r < 1.5 * p_nan:
        return math.inf if rng.random() < 0.5 else -math.inf
    if r < 1.8 * p_nan:
        return 1e300
    return normal


FUZZ = {
    "actuator-highpass-measurement": dict(derivative_on="measurement"),
    "pendulum-lowpass-error": dict(position_feedback="pendulum", dff_form="lowpass",
                                   derivative_on="error", dff_enabled=True),
    "tight-limits": dict(current_limit=5.0, voltage_limit=20.0, stroke_limit=0.01,
                         rate_limit=0.05, dff_enabled=True),
}


@pytest.mark.parametrize("variant", list(FUZZ))
def test_limits_never_exceeded_under_random_setpoints_and_sensors(variant):
    p = params(**FUZZ[variant])
    c = Controller(p)
    plant = _ToyPlant()
    rng = np.random.default_rng(20240521)
    modes = [Mode.POSITION, Mode.CURRENT, Mode.OFF]
    mode = Mode.POSITION
    pos_req, cur_req, dff_req = 0.0, 0.0, None
    prev = None
    counts = dict(sensor=0, refused=0, position=0)
    for _ in range(6000):
        if rng.random() < 0.004:
            mode = modes[int(rng.integers(3))]
        if rng.random() < 0.01:
            pos_req = _weird(rng, float(rng.uniform(-0.1, 0.1)), 0.15)
        if rng.random() < 0.01:
            cur_req = _weird(rng, float(rng.uniform(-80, 80)), 0.15)
        if rng.random() < 0.002:
            dff_req = [None, True, False][int(rng.integers(3))]
        inp = ControllerInputs(
            actuator_position=_weird(rng, plant.x + float(rng.normal(0, 1e-5)), 0.005),
            motor_current=_weird(rng, plant.i + float(rng.normal(0, 0.05)), 0.005),
            load_force=_weird(rng, float(rng.normal(0, 2000.0)), 0.005),
            pendulum_position=_weird(rng, plant.x, 0.005))
        sp = Setpoint(mode, position=pos_req, current=cur_req, dff_enabled=dff_req)
        out = c.step(inp, sp)
        assert isinstance(out, ControllerOutput)
        for v in (out.voltage, out.current_command, out.position_command, out.dff_term):
            assert math.isfinite(v)
        assert abs(out.voltage) <= p.voltage_limit
        assert abs(out.current_command) <= p.current_limit
        assert abs(out.position_command) <= p.stroke_limit
        if prev is not None and prev.mode is Mode.POSITION and out.mode is Mode.POSITION:
            assert abs(out.position_command - prev.position_command) <= \
                p.rate_limit * p.period * (1 + 1e-9)
        # expected faults
        dff_on = p.dff_enabled if dff_req is None else dff_req
        fb = inp.actuator_position if p.position_feedback == "actuator" else inp.pendulum_position
        needed = []
        if mode is not Mode.OFF:
            needed.append(inp.motor_current)
        if mode is Mode.POSITION:
            needed.append(fb)
            if dff_on:
                needed.append(inp.load_force)
        if not all(math.isfinite(v) for v in needed):
            counts["sensor"] += 1
            assert out.voltage == 0.0 and out.fault.startswith("non-finite"), out
        elif mode is Mode.POSITION:
            counts["position"] += 1
            if not math.isfinite(pos_req):
                counts["refused"] += 1
                assert "setpoint refused: position" in out.fault
        if mode is Mode.OFF:
            assert out.voltage == 0.0
        plant.step(out.voltage)
        prev = out
    # the fuzz really exercised the fault paths
    assert counts["sensor"] > 20 and counts["refused"] > 20 and counts["position"] > 1000, counts


def test_current_mode_hold_gain_pulls_back_to_the_entry_position():
    c = Controller(params())
    c.step(rest(x=0.002), Setpoint(Mode.CURRENT, current=0.5, hold_gain=200.0))
    out = c.step(rest(x=0.003), Setpoint(Mode.CURRENT, current=0.5, hold_gain=200.0))
    # requested 0.5 A plus 200 A/m * (0.002 - 0.003) m = 0.3 A
    assert out.current_command == pytest.approx(0.3)
    plain = Controller(params())
    plain.step(rest(x=0.002), Setpoint(Mode.CURRENT, current=0.5))
    assert plain.step(rest(x=0.003), Setpoint(Mode.CURRENT, current=0.5)).current_command \
        == pytest.approx(0.5)
