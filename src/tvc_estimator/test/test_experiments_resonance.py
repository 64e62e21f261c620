"""Resonance and spring rate, eqs. (15)-(20).

The sweep records are simulated exactly (first-order-hold discretisation, no frequency
warping) through Ft / I = (k_t/N) k (m2 s + b2) / (m1 m2 P(s)) with P the eq.-15 cubic and
a 150 Hz current loop, with load-cell noise 40 N rms (0.2 % of 20 kN) and a 20 N offset; the
measured current carries 0.15 A rms noise (0.5 % of 30 A) and a 0.3 A offset.

Tolerance on omega_n: 5 sigma from the Fisher information of the local model given the
load-cell noise and the input spectrum (computed here independently of the code), plus a
model-bias allowance (the local second-order fit to the third-order response is biased by
~1e-4 with the measured current as input, ~1.5e-3 with the command because of the current
loop's lag). k by eq. 16 scales as omega_n^2, so its relative tolerance is twice omega's.
"""

import json
import math

import numpy as np
import pytest
from scipy import signal

from tvc_estimator.experiments.resonance import (
    characteristic_coefficients,
    resonance_from_sweep,
    spring_rate_approx,
    spring_rate_quadratic,
)
from tvc_estimator.experiments.result import ExperimentError, to_jsonable

M1, M2, B1, B2, K = 2416.75, 315.228, 25218.3, 10507.6, 8.40609e6
KT_N = 0.080504 / 1.57480e-4
FS = 1000.0
SIG_F, SIG_I = 40.0, 0.15
WC = 2 * np.pi * 150.0


def omega_n_exact(m1=M1, m2=M2, b1=B1, b2=B2, k=K):
    r = np.roots(characteristic_coefficients(m1, m2, b1, b2, k))
    cplx = r[np.abs(r.imag) > 0]
    assert cplx.size == 2
    return float(abs(cplx[0]))


def plant_tf(k=K):
    num = KT_N * k * np.array([M2, B2]) / (M1 * M2)
    den = characteristic_coefficients(M1, M2, B1, B2, k)
    return num, den


def lfilt(num, den, u):
    b, a, _ = signal.cont2discrete((num, den), 1 / FS, method="foh")
    return signal.lfilter(np.ravel(b), a, u)


def sweep(rng, T=20.0, amp=1.0, k=K, f0=5.0, f1=60.0):
    t = np.arange(0, T, 1 / FS)
    ic = amp * signal.chirp(t, f0, T, f1, method="logarithmic")
    i_true = lfilt([WC], [1, WC], ic)                      # 150 Hz current loop
    num, den = plant_tf(k)
    ft = lfilt(num, den, i_true)
    ft_meas = ft + 20.0 + rng.normal(0, SIG_F, t.size)
    i_meas = i_true + 0.3 + rng.normal(0, SIG_I, t.size)
    return t, ic, i_meas, ft_meas


def predicted_omega_std(u, k=K, band=0.3):
    """Fisher-information std of omega_n from the load-cell noise (full-record DFT)."""
    n = u.size
    U = np.fft.rfft(u - u.mean())
    f = np.fft.rfftfreq(n, 1 / FS)
    wn = omega_n_exact(k=k)
    sel = (f > wn / 2 / np.pi * (1 - band)) & (f < wn / 2 / np.pi * (1 + band))
    s = 1j * 2 * np.pi * f[sel]
    num, den = plant_tf(k)
    H = np.polyval(num, s) / np.polyval(den, s)
    # local model (n1 s + n0)/(s^2 + d1 s + d0) matched at the pole pair
    r = np.roots(den)
    pc = r[np.abs(r.imag) > 0]
    d1, d0 = float(-2 * pc[0].real), float(abs(pc[0]) ** 2)
    D = s ** 2 + d1 * s + d0
    Nn = H * D
    J = np.column_stack([np.ones_like(s) / D, s / D, -Nn / D ** 2, -s * Nn / D ** 2])
    var = n * SIG_F ** 2 / np.abs(U[sel]) ** 2
    Fi = 2 * np.real(J.conj().T @ (J / var[:, None]))
    cov = np.linalg.inv(Fi)
    return math.sqrt(cov[2, 2]) / (2 * math.sqrt(d0))


# ---------------------------------------------------------------------------- eq. 15-20
def test_characteristic_polynomial_matches_model():
    # denominator of X1/F: (m1 s^2 + b1 s)(m2 s^2 + b2 s + k) + k (m2 s^2 + b2 s) = s m1 m2 P(s)
    full = np.polyadd(np.polymul([M1, B1, 0], [M2, B2, K]), K * np.array([M2, B2, 0]))
    cubic = np.polydiv(full, [M1 * M2, 0])[0]
    assert np.allclose(cubic, characteristic_coefficients(M1, M2, B1, B2, K), rtol=1e-12)


@pytest.mark.parametrize("scale_k,scale_b", [(1.0, 1.0), (0.3, 1.0), (3.0, 1.0), (1.0, 0.3)],
                         ids=["paper", "soft_spring", "stiff_spring", "light_damping"])
def test_eq16_round_trip(scale_k, scale_b):
    k = K * scale_k
    b1, b2 = B1 * scale_b, B2 * scale_b
    wn = omega_n_exact(b1=b1, b2=b2, k=k)
    q = spring_rate_quadratic(M1, M2, b1, b2, wn)
    assert q.status == "one_positive"
    assert q.k == pytest.approx(k, rel=1e-6)
    assert min(r.real for r in q.roots) < 0
    # c1 k^2 + c2 k + c3 = 0 at the true k
    assert abs(q.c1 * k * k + q.c2 * k + q.c3) < 1e-9 * abs(q.c2 * k)
    # negative control: the round trip does not return a spring 30 % stiffer
    assert q.k != pytest.approx(1.3 * k, rel=0.05)


def test_eq16_negative_control_perturbed_k():
    wn = omega_n_exact(k=1.3 * K)
    q = spring_rate_quadratic(M1, M2, B1, B2, wn)
    assert q.k == pytest.approx(1.3 * K, rel=1e-6)
    assert abs(q.k / K - 1) > 0.25


def test_eq20_error_is_the_mass_ratio():
    wn = omega_n_exact()
    k20 = spring_rate_approx(M2, wn)
    err = k20 / K - 1
    assert err == pytest.approx(M2 * wn ** 2 / K - 1, rel=1e-12)
    # light damping: omega_n^2 ~ k (m1 + m2)/(m1 m2) so eq. 20 overstates k by ~ m2/m1 = 13 %
    assert err == pytest.approx(M2 / M1, rel=0.02)


def test_eq16_both_positive_reported():
    # heavily damped regime (omega_n^2 just below b1 b2 / (m1 m2)): both roots positive
    q = spring_rate_quadratic(M1, M2, B1, B2, 18.556)
    assert q.status == "both_positive" and q.k is None and "both" in q.message


def test_eq16_roots_always_real_for_nonnegative_damping():
    # Found while testing: the discriminant of eq. 16 never goes negative for b1, b2 >= 0
    # (and "no positive root" needs (m1 b2 + m2 b1)(b1 + b2) < (m1 + m2) b1 b2, impossible),
    # so the only ambiguous outcome is "both_positive".
    rng = np.random.default_rng(35)
    for _ in range(2000):
        m1, m2, b1, b2 = 10 ** rng.uniform(-1, 4, 4)
        w = 10 ** rng.uniform(-1, 3)
        q = spring_rate_quadratic(m1, m2, b1, b2, w)
        assert q.status in ("one_positive", "both_positive")


# ---------------------------------------------------------------------------- sweep
@pytest.mark.parametrize("use_measured", [True, False],
                         ids=["measured_current", "current_command"])
def test_resonance_from_sweep(use_measured):
    rng = np.random.default_rng(31)
    t, ic, im, ft = sweep(rng)
    u = im if use_measured else ic
    res = resonance_from_sweep(t, u, ft, m1=M1, m2=M2, b1=B1, b2=B2)
    assert res.ok, res.message
    json.dumps(to_jsonable(res), allow_nan=False)
    wn = omega_n_exact()
    bias = 3e-4 if use_measured else 2.5e-3
    tol_rel = 5 * predicted_omega_std(u) / wn + bias
    assert abs(res["omega_n"].value / wn - 1) < tol_rel
    assert abs(res["k_eq16"].value / K - 1) < 2 * tol_rel
    assert abs(res["k_eq16"].value / (1.3 * K) - 1) > 2 * tol_rel        # negative control
    # eq. 20 overstates k by m2 omega_n^2 / k - 1 (12.8 %)
    assert res.flags["eq20_error_pct"] == pytest.approx(100 * (M2 * wn ** 2 / K - 1), abs=0.5)
    assert res.flags["eq16_status"] == "one_positive"
    assert res.flags["coherence_at_peak"] > 0.9
    # the magnitude peak (analytically 0.75 % below omega_n) is a cruder estimate
    assert abs(res["omega_peak"].value / wn - 1) < 0.03


def test_perturbed_plant_gives_perturbed_k():
    rng = np.random.default_rng(32)
    t, ic, im, ft = sweep(rng, k=1.3 * K)
    res = resonance_from_sweep(t, im, ft, m1=M1, m2=M2, b1=B1, b2=B2)
    tol_rel = 2 * (5 * predicted_omega_std(im, k=1.3 * K) / omega_n_exact(k=1.3 * K) + 3e-4)
    assert abs(res["k_eq16"].value / (1.3 * K) - 1) < tol_rel
    assert abs(res["k_eq16"].value / K - 1) > tol_rel


def test_sweep_ci_coverage():
    wn = omega_n_exact()
    hits = 0
    for seed in range(20):
        t, ic, im, ft = sweep(np.random.default_rng(400 + seed), T=12.0)
        hits += resonance_from_sweep(t, im, ft)["omega_n"].contains(wn)
    assert hits >= 16, hits


def test_low_coherence_flagged():
    rng = np.random.default_rng(33)
    t, ic, im, ft = sweep(rng, amp=0.002)
    try:
        res = resonance_from_sweep(t, ic, ft, m1=M1, m2=M2, b1=B1, b2=B2)
    except ExperimentError:
        return                      # refusing is acceptable too
    assert res.flags["low_coherence"] and not res.ok


@pytest.mark.parametrize("bad", ["length", "nan", "time", "no_peak_inside"])
def test_input_errors(bad):
    t, ic, im, ft = sweep(np.random.default_rng(34), T=10.0)
    kw = {}
    if bad == "length":
        ft = ft[:-1]
    elif bad == "nan":
        ft = ft.copy()
        ft[0] = np.nan
    elif bad == "time":
        t = t.copy()
        t[10:20] = t[10]
    elif bad == "no_peak_inside":
        kw = {"f_range": (5.0, 20.0)}
    with pytest.raises(ExperimentError) as e:
        resonance_from_sweep(t, im, ft, **kw)
    assert "\n" not in str(e.value)
