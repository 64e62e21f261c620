"""The reference rig against truths computed independently of it (numpy, closed forms)."""

from __future__ import annotations

import ast
import json
import math
import os

import numpy as np
import pytest
from scipy.interpolate import CubicSpline
from scipy.optimize import curve_fit

from tvc_common.params_file import load_params_file
from tvc_estimator.model.paper_params import load_models
from tvc_estimator.recording.bag import read_bag, write_bag
from tvc_estimator.recording.reader import load_recording

from .__main__ import main as rig_main
from .asbuilt import CHANNEL_FIELDS, MODEL_FILE, NOMINAL_FIELDS, SUITE_NO_LIMIT
from .campaign import RecordingPlan, make_campaign, run_recording
from .commands import Blow, LogChirp, Step
from .controller import ControllerBuild, Gains
from .integrate import rk4, simulate
from .model import RigModel, RigParameters
from .sensors import LoopSensors, SensorSpec, SensorTruth

HERE = os.path.dirname(os.path.abspath(__file__))
BUILD = ControllerBuild()
GAINS = Gains()


def _current_source(model: RigModel, current: float):
    """The plant driven by a held motor current (dI/dt = 0): the mechanics of eq. 15."""
    iI = model.index["I"]

    def f(t, w):
        d = model.derivatives(t, w, 0.0, 0.0)
        d[iI] = 0.0
        return d

    w0 = model.initial_state()
    w0[iI] = current
    return f, w0


def _mechanical_eigenvalues(model: RigModel) -> np.ndarray:
    A, _ = model.linear_matrices()
    idx = [model.index[n] for n in ("x1", "v1", "x2", "v2")]
    return np.linalg.eigvals(A[np.ix_(idx, idx)])


def _closed_loop(params=RigParameters(), attachment="attached", command=None, duration=0.3,
                 spec=None, build=BUILD, gains=GAINS, **kw):
    model = RigModel(params, attachment)
    spec = spec or SensorSpec.ideal()
    n = int(round(duration / build.period)) + 1
    sens = LoopSensors(spec, SensorTruth(), n, build.period, build.current_divisions,
                       np.random.default_rng(0))
    command = command or Step("position", 1e-3, 0.01, duration)
    return simulate(model, gains, build, command, duration, sens, **kw)


# ------------------------------------------------------------------------ physics
def test_attached_resonance_is_eq15():
    """Eigenvalues of the rig's mechanics = roots of the paper's cubic, eq. (15)."""
    p = RigParameters(spring_damping=0.0, m_p=0.0)   # eq. 15 has no k2 and no spring damper
    m1, m2, b1, b2, k = p.m1, p.m2, p.b1, p.b2, p.k
    cubic = [1.0, (m1 * b2 + m2 * b1) / (m1 * m2), (m1 * k + m2 * k + b1 * b2) / (m1 * m2),
             k * (b1 + b2) / (m1 * m2)]
    roots = np.sort_complex(np.roots(cubic))
    eig = _mechanical_eigenvalues(RigModel(p, "attached"))
    eig = np.sort_complex(eig[np.abs(eig) > 1e-6])          # the free integrator (type 1)
    assert eig.size == 3
    np.testing.assert_allclose(eig, roots, rtol=1e-9)
    pair = roots[np.abs(roots.imag) > 0][0]
    f_n = abs(pair) / (2 * math.pi)
    assert 25.0 < f_n < 30.0          # the paper's rig resonates near 27.6 Hz


def test_attached_ring_down_frequency_matches_eq15():
    """The integrated trace rings at the damped frequency of eq. 15's complex pair."""
    p = RigParameters(spring_damping=0.0, m_p=0.0)
    model = RigModel(p, "attached")
    m1, m2, b1, b2, k = p.m1, p.m2, p.b1, p.b2, p.k
    roots = np.roots([1.0, (m1 * b2 + m2 * b1) / (m1 * m2),
                      (m1 * k + m2 * k + b1 * b2) / (m1 * m2), k * (b1 + b2) / (m1 * m2)])
    wd = float(np.max(roots.imag))
    f, w0 = _current_source(model, 0.0)
    w0[model.index["v2"]] = 0.05            # a blow on the pendulum
    h, n = 5e-5, 4000
    xs = [w0]
    for i in range(n):
        xs.append(rk4(f, i * h, xs[-1], h, 1))
    xs = np.asarray(xs)
    t = np.arange(n + 1) * h
    dx = xs[:, model.index["x1"]] - xs[:, model.index["x2"]]
    # the spring deflection: the real root's decay plus the damped oscillation
    crossings = np.sum(np.diff(np.sign(dx - np.mean(dx))) != 0)
    w_guess = math.pi * crossings / t[-1]

    def shape(t, c, a, d, s, w, phi):
        return c * np.exp(-a * t) + d * np.exp(-s * t) * np.cos(w * t + phi)

    fit, _ = curve_fit(shape, t, dx, p0=[0.0, 10.0, np.ptp(dx) / 2, 10.0, w_guess, 0.0])
    assert fit[4] == pytest.approx(wd, rel=1e-4)
    assert fit[3] == pytest.approx(-float(roots[np.argmax(roots.imag)].real), rel=1e-3)


def test_braced_resonance_is_the_braced_characteristic_polynomial():
    p = RigParameters()
    m1, m2, b1, b2, k, c = p.m1, p.m2, p.b1, p.b2, p.k, p.spring_damping
    kb, cb, k2 = p.brace_stiffness, p.brace_damping, p.k2
    # det [[m1 s^2 + (b1 + c) s + k, -(c s + k)], [-(c s + k), m2 s^2 + (b2 + c + cb) s
    #       + k + kb + k2]]
    a = np.array([m1, b1 + c, k])
    b = np.array([m2, b2 + c + cb, k + kb + k2])
    poly = np.polysub(np.polymul(a, b), np.polymul([c, k], [c, k]))
    roots = np.sort_complex(np.roots(poly))
    eig = np.sort_complex(_mechanical_eigenvalues(RigModel(p, "braced")))
    np.testing.assert_allclose(eig, roots, rtol=1e-8)
    low = min(abs(r) for r in roots if abs(r.imag) > 0) / (2 * math.pi)
    assert low == pytest.approx(math.sqrt(k / m1) / (2 * math.pi), rel=0.05)


def test_static_deflection_is_force_over_k():
    """Braced, a held motor current: x1 - x2 = F/k, the load cell reads F (F = k_t I / N)."""
    p = RigParameters()
    model = RigModel(p, "braced")
    current = 6.0
    force = p.k_t * current / p.N
    f, w0 = _current_source(model, current)
    w = rk4(f, 0.0, w0, 2e-4, 20000)      # 4 s: the slowest mode (5.2 1/s) has settled
    defl = w[model.index["x1"]] - w[model.index["x2"]]
    assert defl == pytest.approx(force / p.k, rel=1e-6)
    assert model.load_force(w) == pytest.approx(force, rel=1e-6)
    assert w[model.index["x2"]] == pytest.approx(force / (p.brace_stiffness + p.k2), rel=1e-5)


def test_free_swing_decays_at_the_pivot_damping_ratio():
    """Detached: x2 decays with zeta = b2_pivot / (2 sqrt(k2 m2)) (eq. 11-14), not b2."""
    p = RigParameters()
    model = RigModel(p, "detached")
    zeta = p.b2_pivot / (2.0 * math.sqrt(p.k2 * p.m2))
    assert 0.01 < zeta < 0.2 < p.b2 / (2.0 * math.sqrt(p.k2 * p.m2))
    f, w0 = _current_source(model, 0.0)
    w0[model.index["x2"]] = 0.02
    h = 2e-3
    xs = [w0[model.index["x2"]]]
    w = w0
    for _ in range(6000):
        w = rk4(f, 0.0, w, h, 1)
        xs.append(w[model.index["x2"]])
    x = np.asarray(xs)
    pk = [i for i in range(1, x.size - 1) if x[i] > x[i - 1] and x[i] >= x[i + 1]]
    # parabolic interpolation of each peak
    vals = []
    for i in pk:
        y0, y1, y2 = x[i - 1], x[i], x[i + 1]
        d = 0.5 * (y0 - y2) / (y0 - 2 * y1 + y2)
        vals.append(y1 - 0.25 * (y0 - y2) * d)
    delta = np.mean(np.diff(np.log(vals)))        # -(log decrement), eq. 13
    zeta_est = -delta / math.sqrt(4 * math.pi ** 2 + delta ** 2)    # eq. 14
    assert len(vals) >= 4
    assert zeta_est == pytest.approx(zeta, rel=2e-3)


# ------------------------------------------------------------------------ integration
def test_linear_fast_path_is_the_same_rk4():
    for cl, sub in (("analog", 10), ("digital", 20)):
        build = ControllerBuild(current_loop=cl)
        fast = _closed_loop(build=build, substeps=sub, duration=0.1)
        slow = _closed_loop(build=build, substeps=sub, duration=0.1, fast=False)
        assert fast.fast_intervals > 0 and slow.fast_intervals == 0
        scale = np.abs(slow.states).max(axis=0) + 1e-12
        assert np.max(np.abs(fast.states - slow.states) / scale) < 1e-9


@pytest.mark.parametrize("params", [RigParameters(),
                                    RigParameters(coulomb=300.0, static=400.0,
                                                  mount_backlash=20e-6)],
                         ids=["linear", "friction+backlash"])
def test_integration_converges(params):
    """Halving the RK4 step changes the trace by a vanishing amount."""
    blows = (Blow(0.01, 3000.0),)
    runs = [_closed_loop(params, substeps=s, duration=0.05, blows=blows, fast=False)
            for s in (10, 20, 40)]
    x = [r.states[:, r.model.index["x1"]] for r in runs]
    ft = [np.array([r.model.load_force(w) for w in r.states]) for r in runs]
    for sig in (x, ft):
        scale = np.ptp(sig[2])
        e1 = np.max(np.abs(sig[0] - sig[2])) / scale
        e2 = np.max(np.abs(sig[1] - sig[2])) / scale
        assert e1 < 1e-4
        # converging: RK4 gains 1/16 per halving where smooth; the dead zone's and the
        # friction's kinks leave first order near them
        assert e2 < e1 / (8 if params.coulomb == 0 else 2)


# ------------------------------------------------------------------------ controller
def test_integral_action_holds_a_step_with_zero_error():
    """The gravity spring needs a steady current: only the integral gives zero error."""
    p = RigParameters()
    step = Step("position", 2e-3, 0.05, 4.0)
    run = _closed_loop(p, command=step, duration=4.0)
    x1 = run.states[:, run.model.index["x1"]]
    err_2s = abs(x1[len(x1) // 2] - 2e-3)
    assert abs(x1[-1] - 2e-3) < 1e-8 and abs(x1[-1] - 2e-3) < err_2s / 10
    p_only = _closed_loop(p, command=step, duration=4.0, gains=Gains(k_i=0.0))
    x1p = p_only.states[:, p_only.model.index["x1"]]
    # P only: k_p e k_t/N = k2 x2 in steady state
    expected = 2e-3 * p.k2 / (GAINS.k_p * p.force_constant + p.k2)
    assert 2e-3 - x1p[-1] == pytest.approx(expected, rel=0.02)


def test_dff_cuts_the_resonant_force():
    sine = LogChirp("position", 5e-5, 24.0, 31.0, 0.6, t_start=0.05)
    off = _closed_loop(command=sine, duration=0.8)
    on = _closed_loop(command=sine, duration=0.8, dff_on=True)
    peak = [np.max(np.abs([r.model.load_force(w) for w in r.states])) for r in (off, on)]
    assert peak[1] < 0.5 * peak[0]


# ------------------------------------------------------------------------ logging
def _short_plan(**kw):
    return RecordingPlan("step", "step", "2 mm step", "attached",
                         Step("position", 2e-3, 0.05, 0.25), **kw)


def test_log_is_the_loop_state_at_the_logged_stamps():
    spec = SensorSpec()
    truth = SensorTruth(current_log_offset=0.07)
    seeds = np.random.SeedSequence(3)
    run, s = run_recording(_short_plan(), RigParameters(), GAINS, BUILD, spec, truth, seeds)
    ns = np.rint(s["t"] * 1e9).astype(np.int64)
    assert np.all(ns % 1_000_000 == 0) and s["t"].size == 251      # 1 kHz
    k = ns // int(round(BUILD.period * 1e9))                        # 5 loop periods per ms
    rd = run.readings
    np.testing.assert_array_equal(s["actuator_position"], rd["actuator_position"][k])
    np.testing.assert_array_equal(s["load_force"], rd["load_force"][k])
    np.testing.assert_array_equal(s["pendulum_position"], rd["pendulum_position"][k])
    np.testing.assert_allclose(s["motor_current"], rd["motor_current"][k] + 0.07, atol=1e-12)
    np.testing.assert_array_equal(s["current_command"], run.current_command[k])
    np.testing.assert_array_equal(s["position_command"], run.setpoint[k])
    # and the readings are the state through the sensor chain
    x1 = run.states[k, run.model.index["x1"]]
    assert np.max(np.abs(s["actuator_position"] - x1)) < 3 * spec.resolver_lsb
    assert np.max(np.abs(s["actuator_position"] - x1)) > 0          # quantised, not exact
    ideal = SensorSpec.ideal()
    run, s = run_recording(_short_plan(), RigParameters(), GAINS, BUILD, ideal, SensorTruth(),
                           seeds)
    np.testing.assert_array_equal(s["actuator_position"], run.states[k, run.model.index["x1"]])
    np.testing.assert_array_equal(s["motor_current"], run.states[k, run.model.index["I"]])


def test_jittered_stamps_log_the_state_at_their_own_instant():
    spec = SensorSpec.ideal(jitter=60e-6, topic_rates={"/tvc/string_pot": 700.0})
    run, s = run_recording(_short_plan(), RigParameters(), GAINS, BUILD, spec, SensorTruth(),
                           np.random.SeedSequence(4))
    t = s["t"]
    ns = np.rint(t * 1e9).astype(np.int64)
    assert np.any(ns % 200_000 != 0)                    # off the loop's grid
    for name, idx in (("actuator_position", "x1"), ("pendulum_position", "x2")):
        good = np.isfinite(s[name])
        truth = np.interp(t[good], run.t, run.states[:, run.model.index[idx]])
        # the state at the stamp, not at the neighbouring sub-step (0.4 um away at 2 cm/s)
        spline = CubicSpline(run.t, run.states[:, run.model.index[idx]])(t[good])
        assert np.max(np.abs(s[name][good] - spline)) < 2e-9
        assert np.max(np.abs(s[name][good] - truth)) < 1e-6
    n_pot = int(np.isfinite(s["pendulum_position"]).sum())
    n_res = int(np.isfinite(s["actuator_position"]).sum())
    assert n_pot == 1 + math.floor(0.25 * 700) and n_res == 251     # per-topic rates


def test_bag_reads_back_through_the_suite_reader(tmp_path):
    spec = SensorSpec(topic_rates={"/tvc/string_pot": 500.0})
    run, s = run_recording(_short_plan(dff=True), RigParameters(), GAINS, BUILD, spec,
                           SensorTruth(), np.random.SeedSequence(5))
    desc = _short_plan(dff=True).describe(BUILD, spec, "foreign")
    path = write_bag(tmp_path / "step", s, desc)
    tr = load_recording(str(path))
    assert tr.description["experiment"] == "step"
    assert tr.description["rig"] == {"attachment": "attached"}
    assert tr.t.size == 251 and tr.t[1] == pytest.approx(1e-3)
    for name in ("actuator_position", "actuator_velocity", "motor_current", "load_force",
                 "current_command", "dff_term", "position_command", "motor_voltage"):
        np.testing.assert_array_equal(tr.signals[name], s[name])
    # SI: a 2 mm step in m, ~1 kN of load force in N, a few A
    assert 1.9e-3 < np.max(tr.signals["actuator_position"]) < 2.6e-3
    assert 100.0 < np.max(np.abs(tr.signals["load_force"])) < 5e4
    rec = read_bag(str(path))
    t_pot, x2 = rec.signals["pendulum_position"]
    assert t_pot.size == 126 and np.allclose(np.diff(t_pot), 2e-3)
    np.testing.assert_array_equal(x2, s["pendulum_position"][np.isfinite(s["pendulum_position"])])
    _, dff = rec.signals["dff_enabled"]
    assert list(dff) == [True]


# ------------------------------------------------------------------------ campaign
def test_campaign_labels_hold_the_truth_descriptions_do_not():
    res = make_campaign(11, "unmodeled_mode", 0.05, only=["step"])
    lab = res.labels
    assert [e["name"] for e in lab["effects"]] == ["unmodeled_mode"]
    assert lab["parameters"]["mode_mass_ratio"] == 0.05
    assert 40.0 <= lab["effects"][0]["parameters"]["frequency_hz"] <= 120.0
    assert lab["verdict"] == "mismatch"
    devs = lab["relative_deviation"]
    assert all(0 < abs(v) <= 0.05 for v in devs.values())
    assert lab["parameters"]["b2_pivot"] < 0.05 * lab["parameters"]["b2"]
    (name, samples, desc), = res.recordings
    text = repr(desc)
    freq = lab["effects"][0]["parameters"]["frequency_hz"]
    assert "mode_" not in text and repr(freq) not in text and "b2_pivot" not in text
    assert repr(lab["parameters"]["k"]) not in text
    assert desc["experiment"] == "step" and desc["rig"]["attachment"] == "attached"
    again = make_campaign(11, "unmodeled_mode", 0.05, only=["step"])
    np.testing.assert_array_equal(again.recordings[0][1]["load_force"], samples["load_force"])
    null = make_campaign(11, None, only=["step"])
    assert null.labels["effects"] == [] and null.labels["verdict"] == "consistent"
    assert null.labels["relative_deviation"] == devs          # same seed, same draws


def test_package_does_not_import_the_suites_model():
    """Independence: no tvc_plant_sim, tvc_controller, or estimator model/diagnosis code.

    The test file alone also imports the suite's model-file loader: to read the rig's model
    file the way tvc-diagnose does (the simulator never calls it)."""
    for fname in os.listdir(HERE):
        allowed = ("tvc_common", "tvc_estimator.recording.bag", "tvc_estimator.recording.reader")
        if fname == "test_reference_rig.py":
            allowed += ("tvc_estimator.model.paper_params",)
        if not fname.endswith(".py"):
            continue
        tree = ast.parse(open(os.path.join(HERE, fname), encoding="utf-8").read())
        for node in ast.walk(tree):
            if isinstance(node, ast.Import):
                mods = [a.name for a in node.names]
            elif isinstance(node, ast.ImportFrom) and node.level == 0:
                mods = [node.module]
            else:
                continue
            for mod in mods:
                if mod.startswith("tvc_"):
                    assert mod.startswith(allowed), f"{fname} imports {mod}"
                    if fname != "test_reference_rig.py" and mod.startswith("tvc_estimator"):
                        assert fname == "__main__.py" and mod.endswith(".bag"), (fname, mod)


def test_command_line_writes_bags_and_keeps_the_labels_apart(tmp_path, capsys):
    out = tmp_path / "camp"
    assert rig_main(["--out", str(out), "--seed", "3", "--effect", "force_offset",
                     "--magnitude", "50", "--only", "step", "--quiet"]) == 0
    assert sorted(os.listdir(out)) == ["rig.json", MODEL_FILE, "step"]
    labels = json.loads((tmp_path / "camp_labels" / "labels.json").read_text())
    assert labels["effects"][0]["name"] == "force_offset"
    assert abs(labels["effects"][0]["parameters"]["offset_N"]) == 50.0
    tr = load_recording(str(out / "step"))
    assert tr.description["experiment"] == "step"
    assert "offset" not in json.dumps(tr.description)
    assert rig_main(["--out", str(tmp_path / "x"), "--seed", "1", "--null",
                     "--labels", str(tmp_path / "x" / "lab")]) == 2
    assert "must not be inside" in capsys.readouterr().err


def test_model_file_is_the_build_sheet_and_nothing_of_the_labels(tmp_path):
    """rig.yaml loads through the suite's loader (tvc-diagnose's), matches rig.json field by
    field, and is the same for another seed and another hidden effect (nothing drawn in it)."""
    outs = []
    for seed, extra in ((5, ["--effect", "unmodeled_mode", "--magnitude", "0.1"]),
                        (6, ["--effect", "coulomb_friction", "--magnitude", "300"]),
                        (7, ["--null"])):
        out = tmp_path / f"camp{seed}"
        assert rig_main(["--out", str(out), "--seed", str(seed), "--only", "step", "--quiet",
                         *extra]) == 0
        outs.append(out)
    texts = [(o / MODEL_FILE).read_text() for o in outs]
    assert texts[0] == texts[1] == texts[2]
    sheet = json.loads((outs[0] / "rig.json").read_text())
    plant, ctrl, _ = load_models(str(outs[0] / MODEL_FILE), require_plant=True)
    nominal = sheet["nominal"]
    for name, field in NOMINAL_FIELDS.items():
        assert getattr(plant, field) == nominal[name], (name, field)
    # eq. 12 from the same geometry on both sides: the suite's k2 is the rig's own
    assert plant.gravity_spring and plant.k2 == pytest.approx(RigParameters().k2, rel=1e-12)
    assert math.isinf(plant.voltage_limit) and math.isinf(plant.hard_stop)
    sens = sheet["sensors"]
    spec = SensorSpec()
    assert plant.resolver_bits == sens["resolver_bits"] and plant.screw_lead == sens["screw_lead"]
    assert plant.screw_lead / 2 ** plant.resolver_bits == spec.resolver_lsb
    assert plant.resolver_noise == pytest.approx(sens["resolver_noise_lsb"] * spec.resolver_lsb)
    for channel, (noise, resolution) in CHANNEL_FIELDS.items():
        assert getattr(plant, noise) == sens[channel]["noise"]
        assert getattr(plant, resolution) == sens[channel]["lsb"]
    assert not plant.current_offset_in_loop and plant.current_offset == 0.0
    build, gains = sheet["controller"]["build"], sheet["controller"]["gains"]
    for name, value in gains.items():
        assert getattr(ctrl, name) == value, name
    assert ctrl.period == pytest.approx(1.0 / build["loop_rate"], rel=1e-15)
    for name in ("current_loop", "current_loop_rate", "integrator", "derivative_on",
                 "derivative_discretisation", "dff_discretisation", "current_limit",
                 "integrator_rail"):
        assert getattr(ctrl, name) == build[name], name
    assert ctrl.derivative_filter_hz == build["derivative_filter"]
    assert ctrl.current_loop_in_drive          # analog: the drive runs it, as on the rig
    assert all(v is None for v in sheet["limits"].values())
    for name, value in SUITE_NO_LIMIT.items():
        assert getattr(ctrl, name) == value
    # the labels' drawn values differ from nominal and are none of the file's values
    values = {v for section in load_params_file(str(outs[0] / MODEL_FILE)).values()
              for v in section.values() if isinstance(v, float)}
    for out in outs:
        lab = json.loads((tmp_path / f"{out.name}_labels" / "labels.json").read_text())
        for name in ("b1", "b2", "b2_pivot", "k"):
            drawn = lab["parameters"][name]
            assert drawn != lab["nominal"][name] and drawn not in values
        assert lab["sensors"]["truth"]["current_log_offset"] not in values
        for eff in lab["effects"]:
            assert not set(eff["parameters"].values()) & values
