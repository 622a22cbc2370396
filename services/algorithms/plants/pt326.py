"""The PT326 process trainer (thesis section 3.4.1, ref. [23]) as a Hammerstein-Wiener plant.

Air from a centrifugal fan, its inlet narrowed by a throttle, is blown over a heater grid and down a
plastic tube to a bead thermistor; a thyristor stage drives the heater. The thesis identifies an
FOPDT (eq. 2.56) with ``K_p = 1, T_p = 2 s, τ = 1 s`` (eq. 2.57) and reports that actuator and sensor
non-linearities make the static gain depend on the operating range (3.4.1, 3.4.3, Ilustr. 9).
docs/pt326.md states every assumption below with its source. The chain, one block per line::

    x  = clip(u, 0, 10 V) / 10                                 heater command, saturated
    p  = x - a sin(2πx)/(2π)                                   thyristor power fraction, 0..1
    ΔΘ = K_th(θ) e^{-τ(θ) s}/(T(θ) s + 1) p                    grid + air lag, tube transport
    y  = 10 V (v(Θ_amb + ΔΘ) - v(Θ_0))/(v(Θ_1) - v(Θ_0))       thermistor divider, amplified
    v(Θ) = 1/(1 + exp(B (1/Θ - 1/Θ_m)))                        Θ in kelvin, Θ_m = (Θ_0 + Θ_1)/2

The throttle angle θ sets the air flow q, relative to the flow at θ = 90°::

    A(θ) = (θ + leak)/180,  s(θ) = A/sqrt(A² + knee²),  q(θ) = s(θ)/s(90°)
    K_th(θ) = K_th90 (1 + λ)/(q + λ)                           steady rise per watt falls with flow
    T(θ)    = T90 (σ (1 + λ)/(q + λ) + 1 - σ)                  the flow-dependent share σ of the lag
    τ(θ)    = τ90 / q                                          transport delay = length / air speed

The linear part is the exact ZOH of the FOPDT with fractional dead time (fopdt.py in this package,
modified z-transform); both static maps act outside it, so the sampled model is exact at the
sampling instants. The delay line holds past heater powers ``p`` (not volts): a throttle change
re-pads or trims it with its oldest value, as fopdt.py does, and the lag state ΔΘ is kept, so the
output stays continuous and the new flow acts from the next sample.

The default ``heater_gain`` is the one ``calibrate_heater_gain()`` solves for: at θ = 90° and
u0 = 5 V the small-signal model is the thesis's nominal FOPDT (eq. 2.57); ``small_signal`` gives
(K, T, τ) at any throttle and input.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import NamedTuple

import numpy as np

from services.algorithms.plants.fopdt import fopdt_coefficients
from services.algorithms.shapes import Field, Params

# what plant/truth carries besides its own fields (docs/topics.md)
FIELDS: tuple[Field, ...] = (
    Field("throttle", "num", "degrees"), Field("flow", "num", "the air flow at that throttle"),
    Field("K", "num", "V/V, the gain at the present operating point"), Field("T", "num", "s, time constant"),
    Field("tau", "num", "s, dead time"), Field("static_gain", "num", "V/V, K"),
    Field("temperature", "num", "°C"), Field("u_eq", "num", "V, the heater command holding it"))

U_MAX = 10.0  # V, heater command range 0..U_MAX (thyristor input)
Y_SPAN = 10.0  # V, bridge amplifier output between sensor_zero and sensor_full
THROTTLE_REF = 90.0  # degrees: relative flow 1; T_ref and tau_ref hold here
THROTTLE_MAX = 180.0  # degrees, end of the throttle scale
KELVIN = 273.15

# Calibration point (docs/pt326.md): throttle 90°, u0 = 5 V, small-signal K = 1 (eq. 2.57).
CAL_THROTTLE = 90.0
CAL_U0 = 5.0
CAL_K = 1.0


# ---- static maps and flow curves: pure functions of plain numbers ----

def heater_power(u: float, act_curve: float) -> float:
    """Heater power fraction 0..1 for a command ``u`` in volts, saturated at 0 and U_MAX.

    ``act_curve = 1`` is the phase-angle law of a thyristor on a resistive heater whose firing
    angle is linear in the command, α = π (1 - x): ``P/P_max = 1 - α/π + sin(2α)/(2π)``;
    ``act_curve = 0`` is a linear power stage; values between model a partly linearized firing circuit.
    """
    x = min(max(u, 0.0), U_MAX) / U_MAX
    return x - act_curve * math.sin(2.0 * math.pi * x) / (2.0 * math.pi)


def heater_slope(u: float, act_curve: float) -> float:
    """d(power fraction)/du in 1/V of the unsaturated curve, evaluated at ``clip(u, 0, U_MAX)``."""
    x = min(max(u, 0.0), U_MAX) / U_MAX
    return (1.0 - act_curve * math.cos(2.0 * math.pi * x)) / U_MAX


def heater_command(p: float, act_curve: float) -> float:
    """Command in volts giving power fraction ``p`` (clipped to 0..1): the inverse of heater_power."""
    p = min(max(p, 0.0), 1.0)
    lo, hi, x = 0.0, 1.0, p
    for _ in range(60):  # safeguarded Newton: p(x) is monotone but flat at the ends when act_curve = 1
        f = x - act_curve * math.sin(2.0 * math.pi * x) / (2.0 * math.pi) - p
        if abs(f) < 1e-15:
            break
        if f > 0.0:
            hi = x
        else:
            lo = x
        d = 1.0 - act_curve * math.cos(2.0 * math.pi * x)
        x_new = x - f / d if d > 0.0 else -1.0
        x = x_new if lo < x_new < hi else 0.5 * (lo + hi)
    return x * U_MAX


def _divider(theta_c: float, sensor_B: float, theta_mid_c: float) -> float:
    # NTC bead R = R_m exp(B (1/Θ - 1/Θ_m)) below a fixed R_m: v = R_m/(R_m + R), rising with Θ
    return 1.0 / (1.0 + math.exp(sensor_B * (1.0 / (theta_c + KELVIN) - 1.0 / (theta_mid_c + KELVIN))))


def _span(sensor_B: float, sensor_zero: float, sensor_full: float) -> tuple[float, float, float]:
    mid = 0.5 * (sensor_zero + sensor_full)
    return mid, _divider(sensor_zero, sensor_B, mid), _divider(sensor_full, sensor_B, mid)


def sensor_volts(theta_c: float, sensor_B: float, sensor_zero: float, sensor_full: float) -> float:
    """Bridge output in volts at air temperature ``theta_c`` (°C): 0 at sensor_zero, Y_SPAN at sensor_full."""
    mid, vz, vf = _span(sensor_B, sensor_zero, sensor_full)
    return Y_SPAN * (_divider(theta_c, sensor_B, mid) - vz) / (vf - vz)


def sensor_slope(theta_c: float, sensor_B: float, sensor_zero: float, sensor_full: float) -> float:
    """dy/dΘ in V/°C: ``dv/dΘ = v (1 - v) B/Θ²``, scaled as in sensor_volts."""
    mid, vz, vf = _span(sensor_B, sensor_zero, sensor_full)
    v = _divider(theta_c, sensor_B, mid)
    return Y_SPAN / (vf - vz) * v * (1.0 - v) * sensor_B / (theta_c + KELVIN) ** 2


def relative_flow(throttle: float, leak_deg: float, flow_knee: float) -> float:
    """Air flow relative to the flow at THROTTLE_REF: the throttle's orifice in series with the tube.

    A fan of fixed pressure against ``Δp = (R_tube + k/A²) Q²`` gives ``Q ∝ A/sqrt(A² + knee²)``:
    proportional to the opening A while the throttle dominates, saturating once the tube does.
    """
    def s(theta: float) -> float:
        a = (theta + leak_deg) / THROTTLE_MAX
        return a / math.hypot(a, flow_knee)

    return s(throttle) / s(THROTTLE_REF)


def thermal_params(
    throttle: float, heater_gain: float, T_ref: float, tau_ref: float, lag_flow_share: float,
    wall_loss: float, leak_deg: float, flow_knee: float,
) -> tuple[float, float, float, float]:
    """``(q, K_th, T, τ)``: relative flow, °C per unit power fraction, time constant and dead time (s)."""
    q = relative_flow(throttle, leak_deg, flow_knee)
    carried = (1.0 + wall_loss) / (q + wall_loss)  # heat leaves with the air and through the wall
    return q, heater_gain * carried, T_ref * (lag_flow_share * carried + 1.0 - lag_flow_share), tau_ref / q


# ---- the plant ----

_FLOATS = (
    "ts", "throttle", "u0", "ambient", "heater_gain", "T_ref", "tau_ref", "lag_flow_share", "wall_loss",
    "leak_deg", "flow_knee", "act_curve", "sensor_B", "sensor_zero", "sensor_full", "noise_std",
)


class SmallSignal(NamedTuple):
    """Linearization at a steady state: ``ΔY(s)/ΔU(s) = K e^{-τ s}/(T s + 1)`` around (u0, y0)."""

    K: float  # V/V
    T: float  # s
    tau: float  # s
    u0: float  # V
    y0: float  # V


@dataclass(frozen=True, slots=True)
class Pt326State:
    dtheta: float = 0.0  # air temperature rise over ambient at the sensor, °C (the lag's output)
    p_past: tuple[float, ...] = ()  # heater power fractions (p_{k-1}, ..., p_{k-d-1}) in the tube


@dataclass(frozen=True, slots=True)
class Pt326Plant(Params):
    """PT326 thermal process; parameters and units as in docs/pt326.md ("Parameters").

    ``with_params``/``params`` come from ``Params`` (services/algorithms/shapes.py): a change is
    validated by ``__post_init__`` like a new plant and keeps the state meaningful (module docstring).
    """

    ts: float
    throttle: float = 90.0  # degrees, 0..180 (thesis 3.4 and 4.6 use 20, 40, 60, 90, 120, 170)
    u0: float = 0.0  # V, heater command held before t = 0; the plant starts at its steady state
    ambient: float = 20.0  # °C, inlet air temperature
    heater_gain: float = 30.545418173766  # °C rise at full power at 90° (calibrate_heater_gain())
    T_ref: float = 2.0  # s, time constant at 90° (eq. 2.57)
    tau_ref: float = 1.0  # s, dead time at 90° (eq. 2.57)
    lag_flow_share: float = 0.5  # share of T_ref that scales like the heat carried away
    wall_loss: float = 0.1  # wall heat loss as an equivalent air flow, relative to the flow at 90°
    leak_deg: float = 5.0  # degrees of opening a closed throttle still leaks
    flow_knee: float = 0.5  # opening (fraction of 180°) where throttle and tube resistances are equal
    act_curve: float = 0.5  # thyristor curvature: 0 linear power, 1 phase-angle law
    sensor_B: float = 3500.0  # K, thermistor B constant
    sensor_zero: float = 20.0  # °C where the bridge reads 0 V
    sensor_full: float = 70.0  # °C where the bridge reads Y_SPAN
    noise_std: float = 0.0  # V, measurement noise
    seed: int = 0
    kind: str = "pt326"
    _q: float = field(init=False, repr=False, compare=False)
    _kth: float = field(init=False, repr=False, compare=False)
    _T: float = field(init=False, repr=False, compare=False)
    _tau: float = field(init=False, repr=False, compare=False)
    _phi: float = field(init=False, repr=False, compare=False)
    _b1: float = field(init=False, repr=False, compare=False)
    _b2: float = field(init=False, repr=False, compare=False)
    _d: int = field(init=False, repr=False, compare=False)

    def __post_init__(self) -> None:
        for name in _FLOATS:
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, int | float):
                raise ValueError(f"{name} must be a number, got {v!r}")
            if not math.isfinite(v):
                raise ValueError(f"{name} must be finite, got {v!r}")
            object.__setattr__(self, name, float(v))  # params() stays plain floats
        if isinstance(self.seed, bool) or not isinstance(self.seed, int) or self.seed < 0:
            raise ValueError(f"seed must be an integer >= 0, got {self.seed!r}")
        _check_ranges(self)
        q, kth, T, tau = thermal_params(self.throttle, self.heater_gain, self.T_ref, self.tau_ref,
                                        self.lag_flow_share, self.wall_loss, self.leak_deg, self.flow_knee)
        phi, b1, b2, d = fopdt_coefficients(kth, T, tau, self.ts)
        for name, v in (("_q", q), ("_kth", kth), ("_T", T), ("_tau", tau), ("_phi", phi),
                        ("_b1", b1), ("_b2", b2), ("_d", d)):
            object.__setattr__(self, name, v)

    # ---- static curves with this plant's parameters ----
    def _y(self, dtheta: float) -> float:
        return sensor_volts(self.ambient + dtheta, self.sensor_B, self.sensor_zero, self.sensor_full)

    def _gain(self, dtheta: float, u: float) -> float:
        # chain rule through the three blocks: dy/dΘ * dΘ/dp * dp/du
        h = sensor_slope(self.ambient + dtheta, self.sensor_B, self.sensor_zero, self.sensor_full)
        return h * self._kth * heater_slope(u, self.act_curve)

    def steady_output(self, u: float) -> float:
        """Noise-free output in volts after holding ``u`` for ever (the static curve of Ilustr. 9)."""
        return self._y(self._kth * heater_power(u, self.act_curve))

    def steady_command(self, y: float) -> float:
        """The command (V) whose steady state reads ``y`` (V): the inverse of steady_output."""
        lo, hi = self.steady_output(0.0), self.steady_output(U_MAX)
        if not (math.isfinite(y) and lo <= y <= hi):
            raise ValueError(f"y must be in [{lo:.6g}, {hi:.6g}] V (reachable at throttle "
                             f"{self.throttle:g}°), got {y!r}")
        mid, vz, vf = _span(self.sensor_B, self.sensor_zero, self.sensor_full)
        v = vz + y * (vf - vz) / Y_SPAN
        theta_k = 1.0 / (1.0 / (mid + KELVIN) + math.log(1.0 / v - 1.0) / self.sensor_B)
        return heater_command((theta_k - KELVIN - self.ambient) / self._kth, self.act_curve)

    def small_signal(self, u0: float) -> SmallSignal:
        """(K, T, τ) of the linearization at the steady state of the command ``u0`` (0..10 V)."""
        if not (math.isfinite(u0) and 0.0 <= u0 <= U_MAX):
            raise ValueError(f"u0 must be in [0, {U_MAX:g}] V, got {u0!r}")
        dtheta = self._kth * heater_power(u0, self.act_curve)
        return SmallSignal(self._gain(dtheta, u0), self._T, self._tau, u0, self._y(dtheta))

    @property
    def delay_samples(self) -> int:
        return self._d

    def coefficients(self) -> tuple[float, float, float, int]:
        """``(φ, b1, b2, d)`` of the linear part, heater power fraction -> temperature rise (fopdt.py)."""
        return self._phi, self._b1, self._b2, self._d

    # ---- PlantModel ----
    @property
    def input_range(self) -> tuple[float | None, float | None]:
        """The thyristor stage's heater command, 0..10 V (``U_MAX``; thesis §3.4)."""
        return 0.0, U_MAX

    def initial_state(self) -> Pt326State:
        p0 = heater_power(self.u0, self.act_curve)
        return Pt326State(self._kth * p0, (p0,) * (self._d + 1))

    def output(self, state: Pt326State, k: int) -> float:
        y = self._y(state.dtheta)
        if self.noise_std == 0.0:
            return y
        # counter-based: the noise of tick k does not depend on how many ticks ran before
        return y + self.noise_std * float(np.random.default_rng([self.seed, k]).standard_normal())

    def step(self, state: Pt326State, u: float, k: int) -> Pt326State:
        line = (heater_power(float(u), self.act_curve), *state.p_past)
        need = self._d + 2  # p_k ... p_{k-d-1}
        if len(line) < need:  # the delay grew (throttle closed): hold the oldest air longer
            line = line + (line[-1],) * (need - len(line))
        dtheta = self._phi * state.dtheta + self._b1 * line[self._d] + self._b2 * line[self._d + 1]
        return Pt326State(dtheta, line[: self._d + 1])

    def truth(self, state: Pt326State) -> dict[str, float]:
        # the operating point is the steady state through the present temperature
        u_eq = heater_command(state.dtheta / self._kth, self.act_curve)
        k = self._gain(state.dtheta, u_eq)
        return {"throttle": self.throttle, "flow": self._q, "K": k, "T": self._T, "tau": self._tau,
                "static_gain": k, "temperature": self.ambient + state.dtheta, "u_eq": u_eq}


def _check_ranges(p: Pt326Plant) -> None:
    rules: list[tuple[str, bool, str]] = [
        ("ts", p.ts > 0.0, "> 0 s"),
        ("throttle", 0.0 <= p.throttle <= THROTTLE_MAX, f"in [0, {THROTTLE_MAX:g}] degrees"),
        ("u0", 0.0 <= p.u0 <= U_MAX, f"in [0, {U_MAX:g}] V"),
        ("ambient", p.ambient > -KELVIN, "> -273.15 °C"),
        ("heater_gain", p.heater_gain > 0.0, "> 0 °C"),
        ("T_ref", p.T_ref > 0.0, "> 0 s"),
        ("tau_ref", p.tau_ref >= 0.0, ">= 0 s"),
        ("lag_flow_share", 0.0 <= p.lag_flow_share <= 1.0, "in [0, 1]"),
        ("wall_loss", p.wall_loss >= 0.0, ">= 0"),
        ("leak_deg", p.leak_deg > 0.0, "> 0 degrees (a closed throttle still passes some air)"),
        ("flow_knee", p.flow_knee > 0.0, "> 0"),
        ("act_curve", 0.0 <= p.act_curve <= 1.0, "in [0, 1]"),
        ("sensor_B", p.sensor_B > 0.0, "> 0 K"),
        ("sensor_zero", p.sensor_zero > -KELVIN, "> -273.15 °C"),
        ("sensor_full", p.sensor_full > p.sensor_zero, f"> sensor_zero ({p.sensor_zero!r} °C)"),
        ("noise_std", p.noise_std >= 0.0, ">= 0 V"),
    ]
    for name, ok, rule in rules:
        if not ok:
            raise ValueError(f"{name} must be {rule}, got {getattr(p, name)!r}")


# ---- calibration and the small-signal table ----

def small_signal(throttle: float, u0: float, **params: float) -> SmallSignal:
    """(K, T, τ, u0, y0) of the PT326 at ``throttle`` (degrees) and steady command ``u0`` (V)."""
    params.setdefault("ts", 0.25)  # the sample time does not enter the continuous model
    return Pt326Plant(throttle=throttle, **params).small_signal(u0)


def calibrate_heater_gain(
    K: float = CAL_K, throttle: float = CAL_THROTTLE, u0: float = CAL_U0, **params: float
) -> float:
    """The ``heater_gain`` (°C) giving small-signal gain ``K`` at ``(throttle, u0)``, other params fixed.

    ``K(g) = h'(Θ_amb + K_th p(u0)) K_th p'(u0)`` with ``K_th ∝ g`` rises from 0, peaks where the
    thermistor flattens and falls again; the smaller root is the physical one. A geometric scan
    brackets it and brentq refines it.
    """
    from scipy.optimize import brentq  # 0.45 s to import: only when a gain is asked for

    def gap(g: float) -> float:
        return small_signal(throttle, u0, heater_gain=g, **params).K - K

    lo, prev = 1e-6, gap(1e-6)
    while True:
        hi = lo * 1.25
        now = gap(hi)
        if now > 0.0:
            return float(brentq(gap, lo, hi, xtol=1e-14, rtol=1e-15))
        if now < prev or hi > 1e6:
            raise ValueError(f"K must be at most the peak small-signal gain at throttle {throttle!r}, "
                             f"u0 {u0!r} (about {prev + K:.4g}), got {K!r}")
        lo, prev = hi, now
