"""Discrete control laws of the TVC-EMA controller (paper Fig. 4), pure and deterministic.

The paper's linear model (Fig. 4) has three compensators: a proportional-integral-derivative
(PID) position controller and a dynamic-force-feedback (DFF) compensator, both implemented
digitally in the computer, and a proportional-integral (PI) motor-current controller that the
paper puts in the analog transimpedance amplifier. By default all three run digitally, in
lockstep, at one control period ``T`` (default 2.5e-4 s, 4 kHz). Fig. 5 adds controller-output
saturation, which is why every law that integrates has anti-windup.

Real rigs are built differently, so the build is a set of options (the parameters file's
``tvc_controller`` section, :mod:`tvc_controller.parameters`): the integrators, the derivative
filter and the DFF filter by Tustin, backward or forward Euler (:data:`DISCRETISATIONS`,
:func:`first_order_section`), the derivative unfiltered, and the current loop either digital
in the controller, digital in the drive at its own rate (:class:`PICurrent` stepped by the
plant) or analog (:class:`AnalogPICurrent`, integrated exactly by the plant between samples).
The defaults below are today's build; every number quoted here is for them.

Each law is a small class with ``reset()``, ``step()`` and, for the linear ones,
``transfer_function()`` (discrete numerator and denominator in ascending powers of
``z**-1``) and ``frequency_response(freqs_hz)``, so that tests can compare the discrete law
with its continuous design transfer function. Nothing here reads a clock, draws a random
number or imports ROS; the caller owns time.

Discretisation choices (defaults)
---------------------------------
* Integrators (PID and PI): trapezoid (Tustin), ``I_k = I_{k-1} + k T (e_k + e_{k-1}) / 2``.
  Its phase is exactly -90 deg at every frequency below Nyquist; its magnitude error is
  ``(wT/2) cot(wT/2) - 1``, -0.8 % at 200 Hz for ``T`` = 250 us.
* PID derivative: ``k_d s / (1 + s / w_d)`` with ``w_d = 2 pi derivative_filter_hz``, Tustin
  without prewarping. At 1000 Hz and 4 kHz the discrete pole is at
  ``z = (2/T - w_d) / (2/T + w_d) = 0.12``; the corner is warped to 848 Hz, which only affects
  how much sensor noise is passed and leaves the band below 200 Hz within 1 %.
  The filter pole is real and positive only if ``w_d T < 2``; a negative pole would make the
  current command ring at Nyquist, so :meth:`ControllerParameters.validate` demands it.
* DFF filter: Tustin with prewarping at the mechanical resonance (default 27 Hz), where the
  DFF does its work, so the discrete filter equals the continuous one exactly there and is
  within 0.7 % (0.25 deg) of it everywhere below 200 Hz. Matched pole-zero was rejected: it
  is worse in the band (1.1 % and 0.6 deg for the high-pass, 15 % for the low-pass).
  Prewarping at the corner ``p_f`` instead was also rejected: it moves the low-frequency
  asymptote ``k_f s / p_f`` by 1.4 %.

Current-loop phase margin (decision 4)
--------------------------------------
The analog design loop is ``L(s) = k_pi (s + k_ii/k_pi) / s * 1 / (L s + R)``. The PI zero
``k_ii/k_pi = 1225.7 1/s`` cancels the electrical pole ``R/L = 1225.8 1/s``, so
``L(s) ~ k_pi / (L s)``: crossover at ``k_pi / (2 pi L) = 150.0 Hz`` with a phase margin of
90.0 deg. Run digitally in lockstep (the voltage computed from the sample at ``t_k`` is held
over ``[t_k, t_k + T]``, no extra computation delay), the zero-order hold adds the lag of
half a sample, ``exp(-s T / 2)``, i.e. ``w_c T / 2`` = 6.75 deg at 4 kHz: the digital margin is
83.25 deg. The exact sampled-data loop (Tustin PI times the zero-order-hold equivalent of
``1/(L s + R)``) gives 83.04 deg at 149.9 Hz, confirming the half-sample model.
:func:`current_loop_phase_margin` computes all three numbers.
"""

from __future__ import annotations

import math
from typing import Dict, Sequence, Tuple

import numpy as np

__all__ = [
    "NonFiniteInput",
    "clip",
    "first_order_section",
    "PID",
    "PICurrent",
    "AnalogPICurrent",
    "DFFFilter",
    "RateLimiter",
    "current_loop_phase_margin",
    "discrete_frequency_response",
]

DERIVATIVE_CHOICES = ("measurement", "error")
DFF_FORMS = ("highpass", "lowpass")
#: How a continuous law's ``s`` becomes discrete: ``"tustin"`` ``s = (2/T)(1 - z^-1)/(1 + z^-1)``
#: (the default everywhere: today's numbers), ``"backward_euler"`` ``s = (1 - z^-1)/T``,
#: ``"forward_euler"`` ``s = (1 - z^-1)/(T z^-1)``.
DISCRETISATIONS = ("tustin", "backward_euler", "forward_euler")
#: Where the PI current loop runs: ``"digital"`` in the controller (or, with its own rate, in
#: the drive), ``"analog"`` continuously in the drive (the paper's transimpedance amplifier).
CURRENT_LOOPS = ("digital", "analog")


class NonFiniteInput(ValueError):
    """An input to a law's ``step()`` was NaN, infinite or not a number.

    Parameters
    ----------
    name : str
        Name of the offending input (e.g. ``"measurement"``).
    value : object
        The value that was refused.
    """

    def __init__(self, name: str, value: object):
        self.name = name
        self.value = value
        super().__init__(f"non-finite {name}: {value!r}")


def _finite(name: str, value: object) -> float:
    """Return ``value`` as a float, or raise :class:`NonFiniteInput`."""
    try:
        v = float(value)  # type: ignore[arg-type]
    except (TypeError, ValueError):
        raise NonFiniteInput(name, value) from None
    if not math.isfinite(v):
        raise NonFiniteInput(name, value)
    return v


def _not_nan(name: str, value: object) -> float:
    """Return ``value`` as a float that may be infinite but not NaN (used for limits)."""
    try:
        v = float(value)  # type: ignore[arg-type]
    except (TypeError, ValueError):
        raise NonFiniteInput(name, value) from None
    if math.isnan(v):
        raise NonFiniteInput(name, value)
    return v


def clip(x: float, lo: float, hi: float) -> float:
    """Clamp ``x`` to ``[lo, hi]``.

    Parameters
    ----------
    x : float
        Value to clamp; may be infinite (it is clamped) but not NaN.
    lo, hi : float
        Bounds, ``lo <= hi``; may be infinite.

    Returns
    -------
    float

    Raises
    ------
    NonFiniteInput
        If ``x``, ``lo`` or ``hi`` is NaN (``min``/``max`` with NaN are order dependent).
    ValueError
        If ``lo > hi``.
    """
    x = _not_nan("x", x)
    lo = _not_nan("lo", lo)
    hi = _not_nan("hi", hi)
    if lo > hi:
        raise ValueError(f"clip: lo = {lo!r} > hi = {hi!r}")
    return hi if x > hi else lo if x < lo else x


def _positive(name: str, value: float) -> float:
    v = float(value)
    if not (math.isfinite(v) and v > 0.0):
        raise ValueError(f"{name} = {value!r} must be finite and > 0")
    return v


def _non_negative(name: str, value: float) -> float:
    v = float(value)
    if not (math.isfinite(v) and v >= 0.0):
        raise ValueError(f"{name} = {value!r} must be finite and >= 0")
    return v


def _choice(name: str, value: str, choices: Tuple[str, ...]) -> str:
    if value not in choices:
        raise ValueError(f"{name} = {value!r} not one of {choices}")
    return value


def _s_substitution(method: str, period: float, prewarp_hz: float = 0.0
                    ) -> Tuple[float, float, float]:
    """``(c, alpha, beta)`` with ``s -> c (1 - z^-1) / (alpha + beta z^-1)`` for ``method``."""
    if method == "backward_euler":
        return 1.0 / period, 1.0, 0.0
    if method == "forward_euler":
        return 1.0 / period, 0.0, 1.0
    if prewarp_hz > 0.0:
        w0 = 2.0 * math.pi * prewarp_hz
        return w0 / math.tan(0.5 * w0 * period), 1.0, 1.0
    return 2.0 / period, 1.0, 1.0


def first_order_section(b1: float, b0: float, a0: float, method: str, period: float,
                        prewarp_hz: float = 0.0) -> Tuple[np.ndarray, np.ndarray]:
    """Discretise ``(b1 s + b0) / (s + a0)`` by ``method`` (one of :data:`DISCRETISATIONS`).

    With ``s -> c (1 - q) / (alpha + beta q)``, ``q = z^-1``, the section is
    ``[(b1 c + b0 alpha) + (b0 beta - b1 c) q] / [(c + a0 alpha) + (a0 beta - c) q]``,
    returned normalised (``den[0] = 1``), ascending powers of ``z^-1``. Tustin may be
    prewarped at ``prewarp_hz``. The discrete pole is ``(c - a0 beta) / (c + a0 alpha)``:
    positive for backward Euler always, for Tustin iff ``a0 T < 2``, for forward Euler iff
    ``a0 T < 1``.
    """
    c, alpha, beta = _s_substitution(_choice("method", method, DISCRETISATIONS), period,
                                     prewarp_hz)
    d0 = c + a0 * alpha
    num = np.array([b1 * c + b0 * alpha, b0 * beta - b1 * c]) / d0
    den = np.array([1.0, (a0 * beta - c) / d0])
    return num, den


def _integrator_coefficients(method: str, gain: float, period: float) -> Tuple[float, float]:
    """``(a, b)`` of the integral increment ``a e_k + b e_{k-1}`` of ``gain / s``."""
    c, alpha, beta = _s_substitution(_choice("integrator", method, DISCRETISATIONS), period)
    return gain * alpha / c, gain * beta / c


def discrete_frequency_response(num: Sequence[float], den: Sequence[float],
                                freqs_hz: Sequence[float], period: float) -> np.ndarray:
    """Evaluate ``num(z^-1) / den(z^-1)`` at ``z = exp(j 2 pi f T)``.

    Parameters
    ----------
    num, den : sequence of float
        Coefficients in ascending powers of ``z**-1`` (``num[0] + num[1] z^-1 + ...``).
    freqs_hz : sequence of float
        Frequencies in Hz.
    period : float
        Sample period ``T`` in s.

    Returns
    -------
    numpy.ndarray of complex
    """
    f = np.asarray(freqs_hz, dtype=float)
    zinv = np.exp(-2j * np.pi * f * period)
    return (np.polyval(np.asarray(num, dtype=float)[::-1], zinv)
            / np.polyval(np.asarray(den, dtype=float)[::-1], zinv))


def _polyadd(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    n = max(len(a), len(b))
    out = np.zeros(n)
    out[:len(a)] += a
    out[:len(b)] += b
    return out


class PID:
    """Discrete PID position controller of Fig. 4, output = motor-current command (A).

    Continuous design law, from error ``e = r - y`` (m) to current (A)::

        C(s) = k_p + k_i / s + k_d s / (1 + s / w_d),   w_d = 2 pi derivative_filter_hz

    Discretisation (defaults): the integral by the trapezoid rule, the filtered derivative by
    Tustin (see the module docstring); ``integrator``, ``derivative_discretisation`` and
    ``derivative_filter_hz = 0`` (no filter) describe other builds.
    With ``derivative_on="measurement"`` the derivative acts on ``-y`` instead of ``e``: a
    step of the reference then produces no derivative kick, while the response to the
    measurement (the feedback path that sets the closed loop) is the same.
    ``derivative_on="error"`` is the textbook form.

    Anti-windup: conditional integration against an externally supplied clamp. ``step`` takes
    the output bounds ``u_min``/``u_max`` that the rest of the controller will enforce (the
    current limit shifted by the DFF term). On a sample where the unclamped output would lie
    beyond a bound and the integral increment pushes it further, the integral only grows as
    far as needed to bring the output to the bound (never backwards), then stays frozen; the
    integral state itself is kept inside ``[u_min, u_max]``. (Plain freezing would leave the
    output up to one increment short of the limit.) With ``anti_windup=False``
    the integrator always integrates (the output is still clamped) - a reference variant for
    tests.

    Parameters
    ----------
    k_p : float
        Proportional gain, A/m.
    k_i : float
        Integral gain, A/(m s).
    k_d : float
        Derivative gain, A s/m.
    period : float
        Sample period ``T``, s.
    derivative_filter_hz : float or None, optional
        Corner of the derivative's first-order filter, Hz (default 1000). ``0`` or ``None``:
        no filter, the derivative is the backward difference ``k_d (x_k - x_{k-1}) / T``
        (the only causal, stable discretisation of a bare ``k_d s``). The filter's discrete
        pole must be positive: ``2 pi f T < 2`` for Tustin, ``< 1`` for forward Euler, any
        ``f`` for backward Euler.
    derivative_on : {"measurement", "error"}, optional
    anti_windup : bool, optional
    integrator : {"tustin", "backward_euler", "forward_euler"}, optional
        Discretisation of ``k_i / s``: increment ``k_i T (e_k + e_{k-1}) / 2`` (default),
        ``k_i T e_k`` or ``k_i T e_{k-1}``.
    derivative_discretisation : {"tustin", "backward_euler", "forward_euler"}, optional
        Discretisation of the filtered derivative ``k_d w_d s / (s + w_d)`` (default Tustin,
        without prewarping); see :func:`first_order_section`.
    """

    def __init__(self, k_p: float, k_i: float, k_d: float, period: float,
                 derivative_filter_hz: float | None = 1000.0,
                 derivative_on: str = "measurement", anti_windup: bool = True,
                 integrator: str = "tustin", derivative_discretisation: str = "tustin"):
        self.k_p = _non_negative("k_p", k_p)
        self.k_i = _non_negative("k_i", k_i)
        self.k_d = _non_negative("k_d", k_d)
        self.period = _positive("period", period)
        self.derivative_filter_hz = 0.0 if derivative_filter_hz is None else \
            _non_negative("derivative_filter_hz", derivative_filter_hz)
        if derivative_on not in DERIVATIVE_CHOICES:
            raise ValueError(f"derivative_on = {derivative_on!r} not one of {DERIVATIVE_CHOICES}")
        self.derivative_on = derivative_on
        self.anti_windup = bool(anti_windup)
        self.integrator = _choice("integrator", integrator, DISCRETISATIONS)
        self.derivative_discretisation = _choice(
            "derivative_discretisation", derivative_discretisation, DISCRETISATIONS)
        w_d = 2.0 * math.pi * self.derivative_filter_hz
        # D(z) = g (1 - z^-1) / (1 - a z^-1)
        if w_d == 0.0:
            self._d_gain = self.k_d / self.period
            self._d_pole = 0.0
        elif self.derivative_discretisation == "tustin":
            c = 2.0 / self.period
            if w_d >= c:
                raise ValueError(f"derivative_filter_hz = {derivative_filter_hz!r} too high "
                                 f"for period {period!r}: need 2 pi f T < 2")
            self._d_gain = self.k_d * w_d * c / (c + w_d)
            self._d_pole = (c - w_d) / (c + w_d)
        else:
            if self.derivative_discretisation == "forward_euler" and w_d * self.period >= 1.0:
                raise ValueError(f"derivative_filter_hz = {derivative_filter_hz!r} too high "
                                 f"for period {period!r} (forward Euler): need 2 pi f T < 1")
            num, den = first_order_section(self.k_d * w_d, 0.0, w_d,
                                           self.derivative_discretisation, self.period)
            self._d_gain = float(num[0])
            self._d_pole = float(-den[1])
        self._half_ki_t = 0.5 * self.k_i * self.period
        self._ki_now, self._ki_prev = _integrator_coefficients(self.integrator, self.k_i,
                                                               self.period)
        self.reset()

    def reset(self, measurement: float = 0.0, reference: float | None = None,
              integral: float = 0.0) -> None:
        """Clear the state as if the loop had been at rest at ``measurement``.

        Parameters
        ----------
        measurement : float, optional
            Last measurement, so the derivative-on-measurement does not kick on the first step.
        reference : float, optional
            Last reference (defaults to ``measurement``: zero last error).
        integral : float, optional
            Preload of the integral term, A (bumpless transfer).
        """
        y = _finite("measurement", measurement)
        r = y if reference is None else _finite("reference", reference)
        self._integral = _finite("integral", integral)
        self._e_prev = r - y
        self._x_prev = self._e_prev if self.derivative_on == "error" else -y
        self._d = 0.0
        self._saturated = False
        self._output = 0.0

    @property
    def integral(self) -> float:
        """Integral term, A."""
        return self._integral

    @property
    def saturated(self) -> bool:
        """Whether the last output was clamped."""
        return self._saturated

    @property
    def output(self) -> float:
        """Last (clamped) output, A."""
        return self._output

    def step(self, reference: float, measurement: float,
             u_min: float = -math.inf, u_max: float = math.inf) -> float:
        """Advance one period and return the clamped current command, A.

        Parameters
        ----------
        reference, measurement : float
            Position command and fed-back position, m. Must be finite.
        u_min, u_max : float, optional
            Output clamp (may be infinite, not NaN); drives the anti-windup.

        Raises
        ------
        NonFiniteInput
            Before any state is changed.
        """
        r = _finite("reference", reference)
        y = _finite("measurement", measurement)
        lo = _not_nan("u_min", u_min)
        hi = _not_nan("u_max", u_max)
        if lo > hi:
            raise ValueError(f"PID: u_min = {lo!r} > u_max = {hi!r}")
        e = r - y
        x = e if self.derivative_on == "error" else -y
        d = self._d_pole * self._d + self._d_gain * (x - self._x_prev)
        p = self.k_p * e
        if self.integrator == "tustin":
            inc = self._half_ki_t * (e + self._e_prev)
        else:
            inc = self._ki_now * e + self._ki_prev * self._e_prev
        integral = self._integral + inc
        if self.anti_windup:
            u_try = p + integral + d
            if u_try > hi and inc > 0.0:           # conditional integration: integrate only
                integral = max(self._integral, hi - p - d)   # up to the limit, then freeze
            elif u_try < lo and inc < 0.0:
                integral = min(self._integral, lo - p - d)
            integral = clip(integral, lo, hi)      # never hold more than the output range
        u = p + integral + d
        out = clip(u, lo, hi)
        self._saturated = out != u
        self._integral = integral
        self._d = d
        self._x_prev = x
        self._e_prev = e
        self._output = out
        return out

    def transfer_function(self) -> Tuple[np.ndarray, np.ndarray]:
        """Discrete linear law from error to output (unsaturated), ascending powers of z^-1.

        With ``derivative_on="measurement"`` this is the law from ``-measurement`` to output.
        """
        a = self._d_pole
        den = np.convolve([1.0, -1.0], [1.0, -a])
        num = self.k_p * den
        if self.integrator == "tustin":
            num = _polyadd(num, self._half_ki_t * np.convolve([1.0, 1.0], [1.0, -a]))
        else:
            num = _polyadd(num, np.convolve([self._ki_now, self._ki_prev], [1.0, -a]))
        num = _polyadd(num, self._d_gain * np.convolve([1.0, -1.0], [1.0, -1.0]))
        return num, den

    def frequency_response(self, freqs_hz: Sequence[float]) -> np.ndarray:
        """Complex response of :meth:`transfer_function` at ``freqs_hz``."""
        return discrete_frequency_response(*self.transfer_function(), freqs_hz, self.period)


class PICurrent:
    """Discrete PI motor-current controller of Fig. 4, output = motor voltage (V).

    Continuous design law ``C(s) = k_pi + k_ii / s`` (V/A), integral by the trapezoid rule.
    Output clamped to ``+/-voltage_limit``. Anti-windup by conditional integration as in
    :class:`PID`: on samples where the unclamped output would be beyond the limit and the
    increment pushes it further, the integral grows only up to the value that puts the output
    at the limit, then stays frozen; the integral state is also clamped to
    ``+/-voltage_limit``. After a long saturation the output leaves the limit as soon as the
    error reverses.

    Parameters
    ----------
    k_pi : float
        Proportional gain, V/A.
    k_ii : float
        Integral gain, V/(A s).
    period : float
        Sample period, s.
    voltage_limit : float
        Output clamp, V (> 0).
    anti_windup : bool, optional
    integrator : {"tustin", "backward_euler", "forward_euler"}, optional
        Discretisation of ``k_ii / s`` (as :class:`PID`'s).
    integrator_rail : float, optional
        Clamp of the integral state, V; ``0`` (default): ``voltage_limit``.

    Attributes
    ----------
    continuous : bool
        False: a plant running this law in the drive calls :meth:`step` once per ``period``
        (see :meth:`tvc_plant_sim.simulator.PlantSimulator.step_drive`).
    """

    continuous = False

    def __init__(self, k_pi: float, k_ii: float, period: float, voltage_limit: float,
                 anti_windup: bool = True, integrator: str = "tustin",
                 integrator_rail: float = 0.0):
        self.k_pi = _non_negative("k_pi", k_pi)
        self.k_ii = _non_negative("k_ii", k_ii)
        self.period = _positive("period", period)
        self.voltage_limit = _positive("voltage_limit", voltage_limit)
        self.anti_windup = bool(anti_windup)
        self.integrator = _choice("integrator", integrator, DISCRETISATIONS)
        rail = _non_negative("integrator_rail", integrator_rail)
        self.integrator_rail = rail if rail > 0.0 else self.voltage_limit
        self._half_ki_t = 0.5 * self.k_ii * self.period
        self._ki_now, self._ki_prev = _integrator_coefficients(self.integrator, self.k_ii,
                                                               self.period)
        self.reset()

    def reset(self, integral: float = 0.0) -> None:
        """Clear the state (last error 0), optionally preloading the integral term (V)."""
        self._integral = _finite("integral", integral)
        self._e_prev = 0.0
        self._saturated = False
        self._output = 0.0

    @property
    def integral(self) -> float:
        """Integral term, V."""
        return self._integral

    @property
    def saturated(self) -> bool:
        """Whether the last output was clamped."""
        return self._saturated

    @property
    def output(self) -> float:
        """Last (clamped) voltage, V."""
        return self._output

    def step(self, reference: float, measurement: float) -> float:
        """Advance one period: current command and measured current (A) -> voltage (V).

        Raises
        ------
        NonFiniteInput
            Before any state is changed.
        """
        r = _finite("reference", reference)
        y = _finite("measurement", measurement)
        lim = self.voltage_limit
        e = r - y
        p = self.k_pi * e
        if self.integrator == "tustin":
            inc = self._half_ki_t * (e + self._e_prev)
        else:
            inc = self._ki_now * e + self._ki_prev * self._e_prev
        integral = self._integral + inc
        if self.anti_windup:
            u_try = p + integral
            if u_try > lim and inc > 0.0:
                integral = max(self._integral, lim - p)
            elif u_try < -lim and inc < 0.0:
                integral = min(self._integral, -lim - p)
            rail = self.integrator_rail
            integral = clip(integral, -rail, rail)
        u = p + integral
        out = clip(u, -lim, lim)
        self._saturated = out != u
        self._integral = integral
        self._e_prev = e
        self._output = out
        return out

    def transfer_function(self) -> Tuple[np.ndarray, np.ndarray]:
        """Discrete linear law from current error to voltage, ascending powers of z^-1."""
        if self.integrator == "tustin":
            h = self._half_ki_t
            num = np.array([self.k_pi + h, -self.k_pi + h])
        else:
            num = np.array([self.k_pi + self._ki_now, -self.k_pi + self._ki_prev])
        den = np.array([1.0, -1.0])
        return num, den

    def frequency_response(self, freqs_hz: Sequence[float]) -> np.ndarray:
        """Complex response of :meth:`transfer_function` at ``freqs_hz``."""
        return discrete_frequency_response(*self.transfer_function(), freqs_hz, self.period)


class AnalogPICurrent:
    """The continuous PI current loop of an analog drive (the paper's transimpedance
    amplifier, Fig. 4), to be integrated by the plant between control samples::

        V = clip(k_pi (I_c - I) + x_i, +/-voltage_limit),   dx_i/dt = k_ii (I_c - I)

    ``x_i`` (V) is held within ``+/-integrator_rail`` (an op-amp integrator saturates at its
    rail) and stops integrating while the output is clamped and the error pushes it further
    (conditional integration, as :class:`PICurrent`). ``I`` is the drive's own current sense
    (the true current): a logged channel's offset is not in this loop.

    The law is linear between the clamps, so the plant integrates it exactly: it closes the
    loop around its state space with :meth:`closed_loop_matrices` (the current command held
    over a sub-step, the integrator appended to the state) and discretises the result by its
    zero-order hold. While clamped the voltage is constant and the open-loop discretisation is
    exact; only the instants of entering and leaving the clamp are resolved to a sub-step,
    whose rate is at least ``rate_hz`` (0: the plant's own sub-steps).

    Parameters
    ----------
    k_pi : float
        Proportional gain, V/A.
    k_ii : float
        Integral gain, V/(A s).
    voltage_limit : float
        Output clamp, V (> 0).
    integrator_rail : float, optional
        Integrator clamp, V; 0 (default): ``voltage_limit``.
    rate_hz : float, optional
        Lowest sub-step rate at which the plant integrates the loop, Hz (0: no minimum).
    """

    continuous = True

    def __init__(self, k_pi: float, k_ii: float, voltage_limit: float,
                 integrator_rail: float = 0.0, rate_hz: float = 0.0):
        self.k_pi = _non_negative("k_pi", k_pi)
        self.k_ii = _non_negative("k_ii", k_ii)
        self.voltage_limit = _positive("voltage_limit", voltage_limit)
        rail = _non_negative("integrator_rail", integrator_rail)
        self.integrator_rail = rail if rail > 0.0 else self.voltage_limit
        self.rate_hz = _non_negative("rate_hz", rate_hz)
        self.reset()

    def reset(self, integral: float = 0.0) -> None:
        """Set the integrator state ``x_i`` (V)."""
        self.integral = _finite("integral", integral)

    def unclamped_voltage(self, reference: float, current: float) -> float:
        """``k_pi (I_c - I) + x_i``, V, before the output clamp."""
        return self.k_pi * (reference - current) + self.integral

    def voltage(self, reference: float, current: float) -> float:
        """The drive's output voltage for command ``reference`` and current ``current``, V."""
        lim = self.voltage_limit
        return clip(self.unclamped_voltage(reference, current), -lim, lim)

    def substeps(self, period: float) -> int:
        """Fewest sub-steps per control period ``period`` the plant must take (>= 1)."""
        return max(1, math.ceil(self.rate_hz * period - 1e-9)) if self.rate_hz else 1

    def integrate_clamped(self, reference: float, current: float, h: float) -> None:
        """Advance ``x_i`` over ``h`` s while the output is clamped: frozen if the error
        pushes further into the clamp, else integrated (explicitly), then held to the rail."""
        e = reference - current
        u = self.unclamped_voltage(reference, current)
        lim = self.voltage_limit
        if not ((u > lim and e > 0.0) or (u < -lim and e < 0.0)):
            rail = self.integrator_rail
            self.integral = clip(self.integral + self.k_ii * e * h, -rail, rail)

    def set_integral(self, value: float) -> None:
        """Store ``x_i`` after an exact (unclamped) sub-step, held to the rail."""
        rail = self.integrator_rail
        self.integral = clip(value, -rail, rail)

    def closed_loop_matrices(self, A: np.ndarray, B: np.ndarray, current_index: int
                             ) -> Tuple[np.ndarray, np.ndarray]:
        """The plant ``x' = A x + B u`` (``u[0]`` the voltage) with this loop closed around it.

        Returns ``(A_c, B_c)`` on the state ``[x, x_i]`` and the input ``u`` with ``u[0]``
        now the current command ``I_c``::

            V = k_pi (I_c - I) + x_i,   x_i' = k_ii (I_c - I)
        """
        n, m = B.shape
        b_v = B[:, 0]
        A_c = np.zeros((n + 1, n + 1))
        A_c[:n, :n] = A
        A_c[:n, current_index] -= self.k_pi * b_v
        A_c[:n, n] = b_v
        A_c[n, current_index] = -self.k_ii
        B_c = np.zeros((n + 1, m))
        B_c[:n, :] = B
        B_c[:n, 0] = self.k_pi * b_v
        B_c[n, 0] = self.k_ii
        return A_c, B_c


class DFFFilter:
    """Dynamic-force-feedback filter ``G_f(s)`` acting on the load-cell force (Fig. 4).

    The controller subtracts its output from the PID current command,
    ``I_c = PID - G_f F_t``, with ``F_t`` the transmitted (load-cell) force, positive in
    compression.

    Forms
    -----
    ``"highpass"`` (default, the washout)::

        G_f(s) = k_f s / (s + p_f)

    Zero gain at DC, so the static stiffness of the position loop is unchanged (a steady
    load - thrust offset, gravity - is not fed back). Below ``p_f`` it is a derivative of the
    transmitted force with gain ``k_f / p_f`` (A s/N); at the ~27 Hz resonance
    ``|G_f| = 0.0227 A/N`` at +84 deg, so it feeds back ``k (dx1/dt - dx2/dt)``: damping of
    the relative motion across the spring, which is what cuts the resonant peak (Fig. 8 vs
    Fig. 11, -20 dB). At 5 Hz ``|G_f| = 0.0042 A/N``, five times less, so the position
    bandwidth barely moves. This is the electromechanical analogue of dynamic pressure
    feedback in hydraulic servos.

    ``"lowpass"`` (for comparison only)::

        G_f(s) = k_f p_f / (s + p_f)

    has its full gain ``k_f`` = 0.219 A/N at DC: every newton of steady load reduces the
    current command, i.e. the actuator yields to a static load (static stiffness changed),
    and it feeds back force, not force rate, at the resonance - no added damping.

    Discretisation: Tustin with prewarping at ``prewarp_hz`` (default 27 Hz, the resonance),
    ``s -> c (1 - z^-1) / (1 + z^-1)``, ``c = w0 / tan(w0 T / 2)`` (``c = 2/T`` if
    ``prewarp_hz`` is 0). Exact at ``prewarp_hz``; within 0.7 % in magnitude and 0.25 deg in
    phase below 200 Hz at 4 kHz.

    Parameters
    ----------
    k_f : float
        Gain, A/N.
    p_f : float
        Break point, 1/s (> 0).
    period : float
        Sample period, s.
    form : {"highpass", "lowpass"}, optional
    prewarp_hz : float, optional
        Frequency of exact match, Hz, ``0 <= prewarp_hz < 1 / (2 T)`` (Tustin only).
    discretisation : {"tustin", "backward_euler", "forward_euler"}, optional
        ``"tustin"`` (default, prewarped as above); the Euler forms substitute
        ``s = (1 - z^-1)/T`` or ``(1 - z^-1)/(T z^-1)`` (:func:`first_order_section`), e.g.
        backward Euler ``y_k = (y_{k-1} + k_f (F_k - F_{k-1})) / (1 + p_f T)``.
    """

    def __init__(self, k_f: float, p_f: float, period: float, form: str = "highpass",
                 prewarp_hz: float = 27.0, discretisation: str = "tustin"):
        self.k_f = _non_negative("k_f", k_f)
        self.p_f = _positive("p_f", p_f)
        self.period = _positive("period", period)
        if form not in DFF_FORMS:
            raise ValueError(f"form = {form!r} not one of {DFF_FORMS}")
        self.form = form
        self.prewarp_hz = _non_negative("prewarp_hz", prewarp_hz)
        if self.prewarp_hz >= 0.5 / self.period:
            raise ValueError(f"prewarp_hz = {prewarp_hz!r} must be below Nyquist "
                             f"{0.5 / self.period:g} Hz")
        self.discretisation = _choice("discretisation", discretisation, DISCRETISATIONS)
        p = self.p_f
        self.dc_gain = 0.0 if form == "highpass" else self.k_f
        if self.discretisation != "tustin":
            b1, b0 = (self.k_f, 0.0) if form == "highpass" else (0.0, self.k_f * p)
            num, den = first_order_section(b1, b0, p, self.discretisation, self.period)
            self._b = (float(num[0]), float(num[1]))
            self._a1 = float(den[1])
            self.reset()
            return
        if self.prewarp_hz > 0.0:
            w0 = 2.0 * math.pi * self.prewarp_hz
            c = w0 / math.tan(0.5 * w0 * self.period)
        else:
            c = 2.0 / self.period
        if form == "highpass":
            b0 = self.k_f * c / (c + p)
            self._b = (b0, -b0)
        else:
            b0 = self.k_f * p / (c + p)
            self._b = (b0, b0)
        self._a1 = (p - c) / (c + p)
        self.reset()

    def reset(self, force: float = 0.0) -> None:
        """Set the filter to its steady state for a constant input ``force`` (N).

        For the high-pass that state has zero output, so switching the DFF on (or entering
        position mode) with a standing load does not kick the current command.
        """
        f = _finite("force", force)
        self._x_prev = f
        self._y_prev = self.dc_gain * f

    @property
    def output(self) -> float:
        """Last output, A."""
        return self._y_prev

    def step(self, force: float) -> float:
        """Advance one period: load-cell force (N) -> DFF current term (A).

        Raises
        ------
        NonFiniteInput
        """
        x = _finite("force", force)
        y = self._b[0] * x + self._b[1] * self._x_prev - self._a1 * self._y_prev
        self._x_prev = x
        self._y_prev = y
        return y

    def transfer_function(self) -> Tuple[np.ndarray, np.ndarray]:
        """Discrete filter in ascending powers of z^-1."""
        return np.array(self._b, dtype=float), np.array([1.0, self._a1])

    def frequency_response(self, freqs_hz: Sequence[float]) -> np.ndarray:
        """Complex response of :meth:`transfer_function` at ``freqs_hz``."""
        return discrete_frequency_response(*self.transfer_function(), freqs_hz, self.period)


class RateLimiter:
    """Limit the change of a signal to ``rate * period`` per step (position command, m).

    Nonlinear; in its linear region (changes smaller than ``rate * T`` per step) it is the
    identity, which is what :meth:`transfer_function` returns.

    Parameters
    ----------
    rate : float
        Maximum rate, units/s (> 0).
    period : float
        Sample period, s.
    """

    def __init__(self, rate: float, period: float):
        self.rate = _positive("rate", rate)
        self.period = _positive("period", period)
        self._max_step = self.rate * self.period
        self.reset()

    def reset(self, value: float = 0.0) -> None:
        """Set the output to ``value``."""
        self._y = _finite("value", value)

    @property
    def output(self) -> float:
        """Last output."""
        return self._y

    def step(self, target: float) -> float:
        """Move the output towards ``target`` by at most ``rate * period``.

        Raises
        ------
        NonFiniteInput
        """
        t = _finite("target", target)
        d = self._max_step
        self._y = clip(t, self._y - d, self._y + d)
        return self._y

    def transfer_function(self) -> Tuple[np.ndarray, np.ndarray]:
        """Small-signal (unlimited) law: the identity."""
        return np.array([1.0]), np.array([1.0])


def _gain_crossover(response, w_lo: float, w_hi: float, n: int = 4001) -> float:
    """Lowest w in [w_lo, w_hi] (rad/s) where |response(w)| falls through 1; NaN if none."""
    w = np.logspace(math.log10(w_lo), math.log10(w_hi), n)
    mag = np.abs(response(w))
    below = np.nonzero((mag[:-1] >= 1.0) & (mag[1:] < 1.0))[0]
    if below.size == 0:
        return math.nan
    lo, hi = math.log(w[below[0]]), math.log(w[below[0] + 1])
    for _ in range(80):
        mid = 0.5 * (lo + hi)
        if abs(response(np.array([math.exp(mid)]))[0]) >= 1.0:
            lo = mid
        else:
            hi = mid
    return math.exp(0.5 * (lo + hi))


def _unwrapped_phase_at(response, w_c: float, w_lo: float, n: int = 4001) -> float:
    """Phase (rad) at w_c, unwrapped continuously from w_lo on a dense log grid."""
    w = np.append(np.logspace(math.log10(w_lo), math.log10(w_c), n)[:-1], w_c)
    return float(np.unwrap(np.angle(response(w)))[-1])


def current_loop_phase_margin(k_pi: float, k_ii: float, R: float, L: float,
                              period: float) -> Dict[str, float]:
    """Phase margin of the PI current loop, analog design vs digital implementation.

    Analog loop (paper Fig. 4, current loop with back-emf neglected)::

        L_a(s) = k_pi (s + k_ii / k_pi) / s * 1 / (L s + R)

    Digital loop in lockstep: the same, times the zero-order-hold lag ``exp(-s T / 2)``.
    Exact sampled-data loop: the Tustin PI of :class:`PICurrent` times the zero-order-hold
    equivalent of the motor, ``(1 - e^{-aT}) / R * z^-1 / (1 - e^{-aT} z^-1)``, ``a = R/L``.
    All three are computed numerically from their frequency responses (crossover by
    bisection on ``|L| = 1``, phase unwrapped from low frequency).

    Parameters
    ----------
    k_pi : float
        Proportional gain, V/A (>= 0).
    k_ii : float
        Integral gain, V/(A s) (>= 0).
    R : float
        Motor resistance, ohm (> 0).
    L : float
        Motor inductance, H (> 0).
    period : float
        Control period, s (> 0).

    Returns
    -------
    dict
        ``analog_pm_deg``, ``analog_crossover_hz``, ``digital_pm_deg``,
        ``digital_crossover_hz``, ``zoh_lag_deg`` (``w_c T / 2`` at the crossover),
        ``digital_exact_pm_deg``, ``digital_exact_crossover_hz``. NaN where the loop has no
        gain crossover (below Nyquist for the exact loop). With the paper's numbers and
        ``T`` = 2.5e-4 s: 90.0 deg / 150.0 Hz analog, 83.25 deg digital, 83.04 deg at
        149.9 Hz exact.
    """
    k_pi = _non_negative("k_pi", k_pi)
    k_ii = _non_negative("k_ii", k_ii)
    R = _positive("R", R)
    L = _positive("L", L)
    T = _positive("period", period)

    def analog(w):
        s = 1j * np.asarray(w, dtype=float)
        return (k_pi * s + k_ii) / s / (L * s + R)

    def digital(w):
        w = np.asarray(w, dtype=float)
        return analog(w) * np.exp(-0.5j * w * T)

    a = R / L
    e = math.exp(-a * T)
    h = 0.5 * k_ii * T

    def exact(w):
        zinv = np.exp(-1j * np.asarray(w, dtype=float) * T)
        c = ((k_pi + h) + (h - k_pi) * zinv) / (1.0 - zinv)
        g = (1.0 - e) / R * zinv / (1.0 - e * zinv)
        return c * g

    w_lo = 1e-3
    out: Dict[str, float] = {}
    w_a = _gain_crossover(analog, w_lo, 1e9)
    if math.isnan(w_a):
        pm_a = math.nan
    else:
        pm_a = 180.0 + math.degrees(_unwrapped_phase_at(analog, w_a, w_lo))
    out["analog_pm_deg"] = pm_a
    out["analog_crossover_hz"] = w_a / (2.0 * math.pi)
    w_d = _gain_crossover(digital, w_lo, 1e9)
    if math.isnan(w_d):
        pm_d = lag = math.nan
    else:
        pm_d = 180.0 + math.degrees(_unwrapped_phase_at(digital, w_d, w_lo))
        lag = math.degrees(0.5 * w_d * T)
    out["digital_pm_deg"] = pm_d
    out["digital_crossover_hz"] = w_d / (2.0 * math.pi)
    out["zoh_lag_deg"] = lag
    w_nyq = math.pi / T
    w_x = _gain_crossover(exact, w_lo, w_nyq * (1.0 - 1e-9))
    if math.isnan(w_x):
        pm_x = math.nan
    else:
        pm_x = 180.0 + math.degrees(_unwrapped_phase_at(exact, w_x, w_lo))
    out["digital_exact_pm_deg"] = pm_x
    out["digital_exact_crossover_hz"] = w_x / (2.0 * math.pi)
    return out
