"""Unit tests of tvc_controller.laws: discrete laws against their continuous designs.

Tolerance for discrete-vs-continuous comparisons below 200 Hz
-------------------------------------------------------------
Every law here is discretised with the trapezoid/Tustin map, whose only error for these
first-order factors is frequency warping: the discrete response at ``w`` equals the
continuous one at ``w_a = (2/T) tan(w T / 2)``. For factors whose log-magnitude slope is at
most 1 (integrator, differentiator, first-order poles) the relative error is then bounded
by about ``tan(x)/x - 1`` with ``x = pi f_max T``: 0.83 % at 200 Hz and 4 kHz. The tolerance
is twice that, 1.66 %; a 20 % gain error (the negative controls) is far outside it.
"""

from __future__ import annotations

import math

import numpy as np
import pytest
from scipy import optimize, signal

from tvc_controller.laws import (
    PID,
    DFFFilter,
    NonFiniteInput,
    PICurrent,
    RateLimiter,
    clip,
    current_loop_phase_margin,
)

T = 2.5e-4
GAINS = dict(k_p=2695.67, k_i=6828.0, k_d=166.14, k_pi=0.2922, k_ii=358.14,
             k_f=0.219370, p_f=1633.0)
R, L = 0.38, 3.1e-4
F_D = 1000.0  # derivative filter, Hz
FREQS = np.logspace(-1, math.log10(200.0), 400)
_X = math.pi * FREQS[-1] * T
TOL = 2.0 * (math.tan(_X) / _X - 1.0)


# ---------------------------------------------------------------- builders
def _pid(g, derivative_on="measurement", anti_windup=True):
    return PID(g["k_p"], g["k_i"], g["k_d"], T, F_D, derivative_on, anti_windup)


def _pid_continuous(g):
    wd = 2 * math.pi * F_D
    # k_p + k_i/s + k_d wd s/(s + wd) over s (s + wd)
    num = np.polyadd(np.polyadd(g["k_p"] * np.array([1.0, wd, 0.0]),
                                g["k_i"] * np.array([0.0, 1.0, wd])),
                     g["k_d"] * wd * np.array([1.0, 0.0, 0.0]))
    return num, np.array([1.0, wd, 0.0])


LAWS = {
    "pid-derivative-on-measurement": (lambda g: _pid(g, "measurement"), _pid_continuous,
                                      ("k_p", "k_i", "k_d")),
    "pid-derivative-on-error": (lambda g: _pid(g, "error"), _pid_continuous,
                                ("k_p", "k_i", "k_d")),
    "pi-current": (lambda g: PICurrent(g["k_pi"], g["k_ii"], T, 150.0),
                   lambda g: ([g["k_pi"], g["k_ii"]], [1.0, 0.0]), ("k_pi", "k_ii")),
    "dff-highpass": (lambda g: DFFFilter(g["k_f"], g["p_f"], T, "highpass"),
                     lambda g: ([g["k_f"], 0.0], [1.0, g["p_f"]]), ("k_f", "p_f")),
    "dff-lowpass": (lambda g: DFFFilter(g["k_f"], g["p_f"], T, "lowpass"),
                    lambda g: ([g["k_f"] * g["p_f"]], [1.0, g["p_f"]]), ("k_f", "p_f")),
}


def _max_rel_error(law, cont_num, cont_den):
    _, hc = signal.freqs(cont_num, cont_den, worN=2 * np.pi * FREQS)
    hd = law.frequency_response(FREQS)
    return float(np.max(np.abs(hd - hc) / np.abs(hc)))


# ---------------------------------------------------------------- frequency responses
def test_tolerance_is_what_the_docstring_says():
    assert 0.016 < TOL < 0.017


@pytest.mark.parametrize("name", list(LAWS))
def test_discrete_response_matches_continuous(name):
    build, cont, _ = LAWS[name]
    err = _max_rel_error(build(GAINS), *cont(GAINS))
    assert err < TOL, f"{name}: max relative error {err:.4%} > {TOL:.4%}"


NEGATIVE = [(name, gain) for name, (_, _, gains) in LAWS.items() for gain in gains]


@pytest.mark.parametrize("name,gain", NEGATIVE, ids=[f"{n}-{g}x1.2" for n, g in NEGATIVE])
def test_perturbed_gain_fails_the_same_comparison(name, gain):
    build, cont, _ = LAWS[name]
    perturbed = dict(GAINS, **{gain: GAINS[gain] * 1.2})
    err = _max_rel_error(build(perturbed), *cont(GAINS))
    assert err > TOL, f"{name} with {gain}*1.2 passed: {err:.4%} <= {TOL:.4%}"


def _run(law, name, u):
    out = []
    for v in u:
        if name.startswith("pid-derivative-on-measurement"):
            out.append(law.step(0.0, -v))      # law from -measurement to output
        elif name.startswith("pid"):
            out.append(law.step(v, 0.0))
        elif name.startswith("pi"):
            out.append(law.step(v, 0.0))
        else:
            out.append(law.step(v))
    return np.array(out)


@pytest.mark.parametrize("name", list(LAWS))
def test_step_implements_transfer_function(name):
    build, _, _ = LAWS[name]
    law = build(GAINS)
    rng = np.random.default_rng(1)
    scale = {"pid": 1e-3, "pi-": 1.0, "dff": 100.0}[name[:3]]
    u = scale * rng.standard_normal(400)
    y = _run(law, name, u)
    ref = signal.lfilter(*law.transfer_function(), u)
    np.testing.assert_allclose(y, ref, rtol=1e-9, atol=1e-9 * np.max(np.abs(ref)))


def test_dff_exact_at_prewarp_frequency():
    f = DFFFilter(GAINS["k_f"], GAINS["p_f"], T, "highpass", prewarp_hz=27.0)
    hd = f.frequency_response([27.0])[0]
    s = 2j * math.pi * 27.0
    hc = GAINS["k_f"] * s / (s + GAINS["p_f"])
    assert abs(hd - hc) / abs(hc) < 1e-12


def test_dff_highpass_has_zero_dc_gain_and_lowpass_full():
    hp = DFFFilter(GAINS["k_f"], GAINS["p_f"], T, "highpass")
    lp = DFFFilter(GAINS["k_f"], GAINS["p_f"], T, "lowpass")
    for _ in range(200):
        y_hp = hp.step(1000.0)
        y_lp = lp.step(1000.0)
    assert abs(y_hp) < 1e-6
    assert y_lp == pytest.approx(GAINS["k_f"] * 1000.0, rel=1e-9)


@pytest.mark.parametrize("form", ["highpass", "lowpass"])
def test_dff_reset_to_steady_state_has_no_kick(form):
    f = DFFFilter(GAINS["k_f"], GAINS["p_f"], T, form)
    f.reset(5000.0)
    y = f.step(5000.0)
    assert y == pytest.approx(f.dc_gain * 5000.0, abs=1e-9)


# ---------------------------------------------------------------- PID samples
# e = 1 mm step at k = 0 from rest; T = 2.5e-4 s; k_i T / 2 = 0.8535 A/m.
# Derivative gain after Tustin: g = k_d wd (2/T) / (2/T + wd) = 584681.0131 A/m,
# pole a = (2/T - wd) / (2/T + wd) = 0.1201983070, wd = 2 pi 1000.
#   on measurement: u_k = k_p e + k_i T (k + 1/2) e  -> 2.6965235, 2.6982305, 2.6999375
#   on error:       add g e a^k                      -> 587.3775366, 72.9758984, 11.1471942
HAND = {
    "measurement": [2.6965235, 2.6982305, 2.6999375],
    "error": [587.3775366, 72.9758984, 11.1471942],
}


@pytest.mark.parametrize("derivative_on", ["measurement", "error"])
def test_pid_step_first_samples_match_hand_computation(derivative_on):
    pid = _pid(GAINS, derivative_on)
    got = [pid.step(0.001, 0.0) for _ in range(3)]
    np.testing.assert_allclose(got, HAND[derivative_on], rtol=1e-8)


def test_derivative_on_measurement_no_kick_on_error_kick():
    meas, err = _pid(GAINS, "measurement"), _pid(GAINS, "error")
    u_m, u_e = meas.step(0.001, 0.0), err.step(0.001, 0.0)
    proportional = GAINS["k_p"] * 0.001
    assert u_m < 1.01 * proportional          # no kick: P plus a tiny integral
    assert u_e > 100.0 * proportional         # kick: the filtered derivative of the step


def test_derivative_on_measurement_still_acts_on_measurement():
    pid = _pid(GAINS, "measurement")
    pid.step(0.0, 0.0)
    u = pid.step(0.0, 0.001)  # measurement jumps: derivative opposes it
    assert u < -100.0 * GAINS["k_p"] * 0.001


def test_pid_reset_with_measurement_avoids_kick():
    pid = _pid(GAINS, "measurement")
    pid.reset(measurement=0.02)
    assert abs(pid.step(0.02, 0.02)) < 1e-12


# ---------------------------------------------------------------- anti-windup
def test_pid_integrator_bounded_and_leaves_saturation_promptly():
    lim = 30.0
    results = {}
    for aw in (True, False):
        pid = _pid(GAINS, "measurement", anti_windup=aw)
        for _ in range(8000):                      # 2 s blocked at 40 mm error
            pid.step(0.04, 0.0, -lim, lim)
        integral = pid.integral
        n = 0
        while pid.step(-0.001, 0.0, -lim, lim) >= lim and n < 4000:
            n += 1
        results[aw] = (integral, n)
    assert abs(results[True][0]) <= lim
    assert results[False][0] > 500.0               # k_i * 0.04 * 2 s = 546 A
    assert results[True][1] <= 1
    assert results[False][1] >= 4000


def _closed_loop_overshoot(anti_windup, step=0.04, lim=10.0, t_end=1.0):
    """PID on the actuator's rigid-body model, ideal current loop, current clamped."""
    m1 = 13.8 * 175.1268      # kg
    b1 = 144.0 * 175.1268     # N s/m
    force_per_amp = 0.7125 * 0.1129848 / (0.0062 * 0.0254)  # k_t / N, eq. 9
    a = math.exp(-b1 * T / m1)
    pid = _pid(GAINS, "measurement", anti_windup)
    x = v = 0.0
    peak = 0.0
    for _ in range(int(t_end / T)):
        i = pid.step(step, x, -lim, lim)
        vs = force_per_amp * i / b1
        x, v = x + vs * T + (v - vs) * (m1 / b1) * (1 - a), v * a + vs * (1 - a)
        peak = max(peak, x)
    return peak / step - 1.0, x


def test_anti_windup_reduces_overshoot_after_saturated_step():
    os_aw, x_aw = _closed_loop_overshoot(True)
    os_no, x_no = _closed_loop_overshoot(False)
    assert os_no > os_aw + 0.1, (os_aw, os_no)
    assert os_no > 2.0 * os_aw
    assert x_aw == pytest.approx(0.04, rel=0.05)


def test_pi_current_integrator_bounded_and_leaves_saturation_promptly():
    results = {}
    for aw in (True, False):
        pi = PICurrent(GAINS["k_pi"], GAINS["k_ii"], T, 150.0, anti_windup=aw)
        for _ in range(2000):                      # 0.5 s, current cannot follow
            v = pi.step(30.0, 0.0)
        assert v == 150.0
        integral = pi.integral
        n = 0
        while pi.step(-1.0, 0.0) >= 150.0 and n < 4000:
            n += 1
        results[aw] = (integral, n)
    assert abs(results[True][0]) <= 150.0
    assert results[False][0] > 5000.0              # k_ii * 30 * 0.5 s = 5372 V
    assert results[True][1] <= 1
    assert results[False][1] >= 4000


def test_pi_output_clamped():
    pi = PICurrent(GAINS["k_pi"], GAINS["k_ii"], T, 150.0)
    assert pi.step(1e6, 0.0) == 150.0
    assert pi.saturated
    pi.reset()
    assert pi.step(-1e6, 0.0) == -150.0


# ---------------------------------------------------------------- rate limiter, clip
def test_rate_limiter_limits_and_reaches_target():
    rl = RateLimiter(0.25, T)
    rl.reset(0.0)
    out = [rl.step(0.01) for _ in range(200)]
    steps = np.diff([0.0] + out)
    assert np.max(np.abs(steps)) <= 0.25 * T * (1 + 1e-12)
    assert out[39] < 0.01 and out[-1] == 0.01      # 0.01 m at 0.25 m/s = 40 steps
    assert rl.step(0.01 + 1e-6) == pytest.approx(0.01 + 1e-6)


def test_clip():
    assert clip(5.0, -1.0, 1.0) == 1.0
    assert clip(-math.inf, -1.0, 1.0) == -1.0
    assert clip(0.5, -1.0, 1.0) == 0.5
    with pytest.raises(NonFiniteInput):
        clip(math.nan, -1.0, 1.0)
    with pytest.raises(ValueError):
        clip(0.0, 1.0, -1.0)


# ---------------------------------------------------------------- non-finite inputs
STEPPERS = {
    "pid-reference": lambda: (_pid(GAINS), lambda law, bad: law.step(bad, 0.0)),
    "pid-measurement": lambda: (_pid(GAINS), lambda law, bad: law.step(0.0, bad)),
    "pi-reference": lambda: (PICurrent(0.2922, 358.14, T, 150.0),
                             lambda law, bad: law.step(bad, 0.0)),
    "pi-measurement": lambda: (PICurrent(0.2922, 358.14, T, 150.0),
                               lambda law, bad: law.step(0.0, bad)),
    "dff": lambda: (DFFFilter(0.21937, 1633.0, T), lambda law, bad: law.step(bad)),
    "rate-limiter": lambda: (RateLimiter(0.25, T), lambda law, bad: law.step(bad)),
}


@pytest.mark.parametrize("bad", [math.nan, math.inf, -math.inf, "x"],
                         ids=["nan", "inf", "-inf", "str"])
@pytest.mark.parametrize("which", list(STEPPERS))
def test_non_finite_input_raises_and_leaves_state(which, bad):
    law, bad_step = STEPPERS[which]()
    twin, _ = STEPPERS[which]()
    with pytest.raises(NonFiniteInput) as info:
        bad_step(law, bad)
    assert isinstance(info.value, ValueError)
    good = (lambda lw: lw.step(0.001)) if which in ("dff", "rate-limiter") else \
        (lambda lw: lw.step(0.001, 0.0))
    assert good(law) == good(twin)


def test_pid_nan_limit_raises():
    with pytest.raises(NonFiniteInput):
        _pid(GAINS).step(0.0, 0.0, math.nan, 1.0)


def test_transfer_function_of_rate_limiter_is_identity():
    num, den = RateLimiter(0.25, T).transfer_function()
    assert list(num) == [1.0] and list(den) == [1.0]


# ---------------------------------------------------------------- phase margin
def test_phase_margin_paper_numbers():
    pm = current_loop_phase_margin(GAINS["k_pi"], GAINS["k_ii"], R, L, T)
    assert pm["analog_pm_deg"] == pytest.approx(90.0, abs=0.5)
    assert pm["analog_crossover_hz"] == pytest.approx(150.0, abs=1.0)
    assert pm["digital_pm_deg"] < pm["analog_pm_deg"]
    wc = 2 * math.pi * pm["digital_crossover_hz"]
    assert pm["zoh_lag_deg"] == pytest.approx(math.degrees(wc * T / 2), rel=1e-9)
    assert pm["digital_pm_deg"] == pytest.approx(pm["analog_pm_deg"] - pm["zoh_lag_deg"],
                                                 abs=1e-6)
    assert pm["digital_pm_deg"] == pytest.approx(83.25, abs=0.1)
    assert pm["digital_exact_pm_deg"] == pytest.approx(pm["digital_pm_deg"], abs=1.0)
    assert pm["digital_exact_crossover_hz"] == pytest.approx(150.0, abs=1.0)


def test_phase_margin_shrinks_as_period_grows():
    periods = [5e-5, 1e-4, 2.5e-4, 5e-4, 1e-3]
    dig = [current_loop_phase_margin(0.2922, 358.14, R, L, p)["digital_pm_deg"] for p in periods]
    exact = [current_loop_phase_margin(0.2922, 358.14, R, L, p)["digital_exact_pm_deg"]
             for p in periods]
    assert all(a > b for a, b in zip(dig, dig[1:])), dig
    assert all(a > b for a, b in zip(exact, exact[1:])), exact
    analog = current_loop_phase_margin(0.2922, 358.14, R, L, 1e-3)["analog_pm_deg"]
    assert all(d < analog for d in dig)


def test_phase_margin_against_scipy():
    """Independent crossover and phase from scipy.signal.freqs and brentq."""
    num = np.polymul([GAINS["k_pi"], GAINS["k_ii"]], [1.0])
    den = np.polymul([1.0, 0.0], [L, R])

    def mag_minus_one(logw):
        _, h = signal.freqs(num, den, worN=[math.exp(logw)])
        return abs(h[0]) - 1.0

    wc = math.exp(optimize.brentq(mag_minus_one, math.log(10.0), math.log(1e5)))
    _, h = signal.freqs(num, den, worN=[wc])
    pm_analog = 180.0 + math.degrees(np.angle(h[0]))
    pm = current_loop_phase_margin(GAINS["k_pi"], GAINS["k_ii"], R, L, T)
    assert pm["analog_crossover_hz"] == pytest.approx(wc / (2 * math.pi), rel=1e-6)
    assert pm["analog_pm_deg"] == pytest.approx(pm_analog, abs=1e-6)
    assert pm["digital_pm_deg"] == pytest.approx(pm_analog - math.degrees(wc * T / 2), abs=1e-6)


def test_phase_margin_of_p_only_loop():
    """Control: P-only k/(L s + R) crosses where k = |R + j w L|, PM = 180 - atan(w L / R)."""
    k = 1.0
    w = math.sqrt(k * k - R * R) / L
    pm = current_loop_phase_margin(k, 0.0, R, L, T)
    assert pm["analog_crossover_hz"] == pytest.approx(w / (2 * math.pi), rel=1e-6)
    assert pm["analog_pm_deg"] == pytest.approx(180.0 - math.degrees(math.atan(w * L / R)),
                                                abs=1e-6)


def test_phase_margin_nan_without_crossover():
    pm = current_loop_phase_margin(0.2, 0.0, R, L, T)   # DC loop gain 0.2/0.38 < 1
    assert math.isnan(pm["analog_pm_deg"]) and math.isnan(pm["digital_pm_deg"])


@pytest.mark.parametrize("bad", [dict(L=0.0), dict(R=-1.0), dict(period=0.0)],
                         ids=["L=0", "R<0", "period=0"])
def test_phase_margin_rejects_bad_arguments(bad):
    args = dict(k_pi=0.2922, k_ii=358.14, R=R, L=L, period=T)
    args.update(bad)
    with pytest.raises(ValueError):
        current_loop_phase_margin(**args)
