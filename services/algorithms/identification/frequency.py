"""Frequency-response identifier of thesis section 3.2 (eqs. 3.5, 3.21-3.24), a pure step.

The plant is described at the frequencies ``Ω = {0, ω_1, ..., ω_L}`` by its response
``A(k) + jB(k) = G_p(e^{jθ_k})``, ``θ_k = ω_k Ts`` (eq. 2.17), through the interpolation model of
chapter II, ``G^I(z) = Σ_k (c(k) + d(k) z^-1) H_k(z)`` (eqs. 2.36, 2.38, 2.32). Per band k the
identifier estimates ``ζ(k) = [c(k), d(k)]`` (eq. 3.20) by the normalized gradient (eq. 3.21)::

    φ_t(k) = [u_t(k), u_{t-1}(k)],   u_t(k) = H_k(q) u_t                  (3.22, the regressor)
    ε_t(k) = y_t(k) - φ_t(k)ᵀ ζ_t(k), y_t(k) = H'_k(q) y_t                  (3.23, 3.24, the error)
    ζ_{t+1}(k) = ζ_t(k) + γ(k) φ_t(k) ε_t(k) / (1 + φ_t(k)ᵀ φ_t(k)),  0 < γ(k) < 2

with ``H'_k = f_k H_k`` the interpolating filters of eqs. 2.42-2.43 (``H'_k(z_j) = δ_kj``; the
thesis calls them "normalized", Note 3.1). The printed (3.22) and (3.24) mix indices and swap the
words "regresor" and "error"; the above is the reading that makes Theorem 3.1 hold. Band 0 is
scalar: ``φ_t(0) = u_t(0)``, ``ζ(0) = c(0)``, ``d(0) = 0``. The estimate is mapped to the response
by eq. 3.5, the inverse of eqs. 2.34 + 2.37::

    A(0) = c(0), B(0) = 0
    [A; B] = 1/(2(α² + β²)) [α + β cot θ,  β csc θ;  β - α cot θ,  -α csc θ] [c; d]

Why it works (Theorem 3.1 ii): at ``z_k`` the band model ``(c + d z^-1) H_k`` of the plant's
coefficients equals ``A + jB`` (Proposition 2.1 ii, band by band) while ``H'_k(z_k) = 1``; both
filters vanish at the other ``z_j``. So for sinusoids at the design frequencies the regression is
exact once the FIR filters' transients have passed and the estimates converge to the plant's
``c(k), d(k)``. For a broadband input the other frequencies leak through both filters differently
and the estimates are biased (docs/afrc.md measures it).

The filters are those of services/algorithms/design/lagrange.py (chapter II) as FIR polynomials
(the comb's cancellations done exactly), so at ``μ = 1`` nothing sits on the unit circle. ``μ < 1``
(Note 2.2) substitutes ``z -> z/μ`` in them; the comb's zeros then sit at radius μ, other bands leak
into band k by O(1 - μ), and eq. 3.5 is applied as printed.

Samples whose input is not the one the plant received (a controller in standby does not see the
owner's u) are pushed with ``u_known=False``: they fill the windows but stop the updates until
the regressor window of ``N + 1`` inputs holds only applied ones again.

Robust options (thesis ch. V, first item; all off by default, and off the update above is the
same bits). Following Ioannou and Sun, *Robust Adaptive Control*, ch. 8 (robust adaptive laws:
dynamic normalization, leakage, dead zone, persistent excitation) and Åström and Wittenmark,
*Adaptive Control* (the thesis's ref. [1]: estimator windup under poor excitation), per band k::

    m_t(k)²  = m0(k) + φ_t(k)ᵀ φ_t(k) + κ(k) P_off,t(k)                 (dynamic normalization)
    g_t(k)   = dead_zone(k) m_t(k) + 3 noise_std ||H'_k||₂              (the dead zone, in V of ε)
    ε_dz     = 0 if |ε| <= g, else ε - g sign(ε)                        (continuous dead zone)
    ζ_{t+1}  = ζ_t + γ (φ ε_dz / m² - σ (ζ_t - ζ°))   if band k is excited, else ζ_t

with the excitation monitor (Definition 3.1 measured online), λ = 1 - 1/excitation_window::

    z1_t(k)  = λ z1_{t-1}(k) + (1 - λ) u_t e^{-jθ_k t},  z2_t(k) = λ z2_{t-1}(k) + (1 - λ) z1_t(k)
    a_t(k)   = |z2_t(k)| (times 2 for k >= 1)            u's amplitude at ω_k (band 0: its mean)
    P_t      = u_t² through the same two windows         u's power
    P_off(k) = P_t - a_t(k)² (band 0) or P_t - a_t(k)²/2  u's power away from ω_k
    excited  = a_t(k) >= excitation_min(k)  and  a_t(k)² >= share(k) P_t (x2 for k >= 1)

``m0 = 1``, ``κ = 0`` is eq. 3.21's normalization. ``κ P_off`` is the normalizing signal Ioannou
and Sun add against unmodelled dynamics: band k's regression ``H'_k y = (c + d q^-1) H_k u`` holds
for the plant only at ω_k, and the N-tap model misses the PT326's delay and lag, so whatever u
does away from ω_k (a transient, an oscillation of the loop) is error the estimate must not chase;
normalizing by that power slows the update exactly then and leaves it at γ while u sits at the
band. ``dead_zone`` acts on the normalized error (a relative dead zone for errors that grow with
the signals); ``3 noise_std ||H'_k||₂`` is three standard deviations of white sensor noise through
the target's filter, the part of ε the noise alone makes whatever the signals' size, so on pure
noise below it the estimate does not move. ``ζ°`` is the initial (nominal) estimate (``leak_to =
"initial"``) or the last trusted one (``"trusted"``: the estimate at the last sample whose error was
inside the dead zone, i.e. that the data did not contradict). With ``φ = 0`` the leakage alone
makes ``ζ - ζ°`` decay as ``(1 - γσ)^t``; with bounded data ``|ζ - ζ°|`` stays below
``sup |ε°| |φ| / (σ m²)``, ``ε°`` the error of ``ζ°`` (bounded drift; both tested).

``prefilter = p`` passes u and y both through the same unit-gain low-pass ``F = (1 - p)/(1 - p
q^-1)`` before the band filters: both sides of the regression are multiplied by ``F(z_k)`` at every
design frequency, so the identity (and the limit on sines at Ω) is unchanged, while sensor noise,
which the loop's controller puts on u as well, is cut on both sides; that noise, correlated
between ``H_0 u`` and ``H'_0 y`` through the feedback, is what biases A(0) in closed loop.

``bandpass = ρ`` (per band, k >= 1) passes band k's regressor ``H_k u`` and target ``H'_k y``
both through the same resonator ``F_k = g_k (1 - q^-2)/(1 - 2ρ cos θ_k q^-1 + ρ² q^-2)``, unit gain
at ω_k (``g_k``): the same real filter on both sides of a linear parametric model leaves its
parameters unchanged (Ioannou and Sun, ch. 4, filtered parametric models), so the identity and the
limit on sines at Ω are kept (tested), while the estimate's bias distribution, which for a
prediction-error fit is weighted by ``|F|² Φ_u`` (Ljung, *System Identification*, ch. 8 and 14), is
confined to ω_k ± (1 - ρ)/Ts: the band filter's gain away from ω_k (``|H_1|`` is 1.7 at the
section 3.4 reference's 0.0628 rad/s, 44.9 at its peak) no longer brings the slow reference and
the loop's own transients into band k's regression. ``F_k(q^-1 x) = q^-1 F_k(x)``, so the delayed
regressor is the previous filtered one; the resonators start at rest when the windows are full
(at the start, and again after a take-over); ``noise_std``'s threshold is sized on ``F_k H'_k``.

``lag0 = δ`` makes band 0 regress ``H'_0 y_t`` on ``H_0 u_{t-δ}``. At ω = 0 the delay is 1, so
the identity at DC and the limit for a constant input (or sines at Ω, which ``H_0`` nulls) are
unchanged; but band 0 is fed the slow reference as well, and there a plant with low-frequency
behaviour ``G(e^{jω}) ≈ G(1) e^{-jω T_g}`` (``T_g`` its group delay at DC) makes the undelayed
regression wrong to first order in ω: y answers u ``T_g`` later, and the fast normalized gradient
reads the lag as a gain change. With ``δ = T_g/Ts`` the regression is exact to first order (for a
pure delay of δ samples, exactly: tested). The nominal model gives ``T_g``: for ``b q^-d/(1 - a
q^-1)``, ``d + a/(1 - a)`` samples.

The monitor measures the input's amplitude at ω_k (a demodulation over two first-order windows in
cascade, so that the input's mean and the slow reference leak into the bands at -40 dB/decade,
not -20), in volts. A regressor power would not do: the band filters pass other frequencies
(``|H_1|`` is 1.7 at the reference's 0.0628 rad/s, 25 at its own 1 rad/s), so a band's regressor
carries energy the band cannot identify from. A frozen band keeps its estimate bit for bit (a
constant input leaves every band k >= 1 without energy, ``H_k(1) = 0``). The monitor starts as if
u had been at its first value for ever.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field, replace
from typing import Any

import numpy as np
from scipy.signal import lfilter

from services.algorithms.design.lagrange import DiscreteTF, check_omega, design_lagrange

_NUMBER = (int, float, np.integer, np.floating)


def _gain(label: str, g: Any) -> float:
    """One γ(k) in (0, 2) (eqs. 3.19, 3.21)."""
    if isinstance(g, bool) or not isinstance(g, _NUMBER):
        raise ValueError(f"{label} = {g!r}: must be a number in (0, 2)")
    g = float(g)
    if not (math.isfinite(g) and 0.0 < g < 2.0):
        raise ValueError(f"{label} = {g!r}: must be in (0, 2) (thesis eqs. 3.19, 3.21: the "
                         f"normalized gradient converges only for 0 < γ(k) < 2)")
    return g


def _non_negative(label: str, v: Any) -> float:
    if isinstance(v, bool) or not isinstance(v, _NUMBER):
        raise ValueError(f"{label} = {v!r}: must be a number >= 0")
    if not (math.isfinite(float(v)) and float(v) >= 0.0):
        raise ValueError(f"{label} = {v!r}: must be a finite number >= 0")
    return float(v)


def _per_band(value: Any, name: str, n_bands: int,
              check: Callable[[str, Any], float] = _non_negative,
              each: str = "one per band") -> tuple[float, ...]:
    """One checked number for every band, from one number or a list of one per band (a finite
    number >= 0 unless ``check`` says otherwise)."""
    many = isinstance(value, (list, tuple, np.ndarray))
    values = list(value) if many else [value]
    if many and len(values) != n_bands:
        raise ValueError(f"{name} has {len(values)} values but omega has {n_bands} bands (k = 0.."
                         f"{n_bands - 1}): give {each} or a single number")
    out = [check(f"{name}[{i}]" if many else name, v) for i, v in enumerate(values)]
    return tuple(out) if many else tuple(out * n_bands)


def _gammas(gamma: Any, n_bands: int) -> tuple[float, ...]:
    """γ(k) for k = 0..L from one number or one per band, each in (0, 2) (eqs. 3.19, 3.21)."""
    return _per_band(gamma, "gamma", n_bands, _gain, "one gain per band")


LEAK_TO = ("initial", "trusted")


@dataclass(frozen=True, eq=False)
class BandFilters:
    """Chapter II's filters for one (Ts, Ω, μ), as FIR polynomials in ascending powers of q^-1."""

    ts: float
    omega: tuple[float, ...]
    mu: float
    theta: np.ndarray  # θ_k = ω_k Ts
    weights: np.ndarray  # α(k) + jβ(k) (eq. 2.29)
    band: tuple[np.ndarray, ...]  # H_k(q/μ) (eq. 2.38)
    interp: tuple[np.ndarray, ...]  # H'_k(q/μ) = f_k H_k (eqs. 2.42, 2.43)
    band1: tuple[np.ndarray, ...]  # H_k(q) at μ = 1, for the exact interpolation model

    @property
    def L(self) -> int:
        return len(self.omega) - 1

    @property
    def N(self) -> int:
        return 2 * self.L + 1


def band_filters(ts: float, omega: Sequence[float], mu: float = 1.0) -> BandFilters:
    """The filters of a chapter II design; they depend on Ts, Ω and μ only, so a design on a unit
    plant with a constant spec provides them (and validates ts, omega and mu on the way)."""
    unit, spec = DiscreteTF((1.0,), (1.0,), 0, "plant"), DiscreteTF((0.5,), (1.0,), 0, "desired")
    des = design_lagrange(unit, spec, omega, ts, mu=mu)
    des1 = des if des.mu == 1.0 else design_lagrange(unit, spec, omega, ts, mu=1.0)
    return BandFilters(des.ts, des.omega, des.mu, des.theta, des.weights, des.band_fir,
                       des.interp_filters, des1.band_fir)


def coefficients_from_response(response: Sequence[complex] | np.ndarray, weights: np.ndarray,
                               theta: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """``c(k), d(k)`` of ``G^I`` from ``A(k) + jB(k)`` (eqs. 2.34 and 2.37 at μ = 1).

    ``C + jD = (α - jβ)(A + jB)``, ``c = 2C``, ``d = -2(C cos θ + D sin θ)``; ``c(0) = A(0)``, ``d(0) = 0``.
    """
    g = np.asarray(response, dtype=complex)
    cd = np.conj(weights) * g
    c = 2.0 * cd.real
    d = -2.0 * (cd.real * np.cos(theta) + cd.imag * np.sin(theta))
    c[0], d[0] = g[0].real, 0.0
    return c, d


def response_matrix(weights: np.ndarray, theta: np.ndarray) -> np.ndarray:
    """Eq. 3.5 as an array ``M[k] = [[m11, m12], [m21, m22]]``: ``[A; B] = M[k] [c; d]``."""
    a, b = weights.real, weights.imag
    m = np.zeros((theta.size, 2, 2))
    m[0, 0, 0] = 1.0  # A(0) = c(0), B(0) = 0
    t = theta[1:]
    s = 2.0 * (a[1:] ** 2 + b[1:] ** 2)
    cot, csc = np.cos(t) / np.sin(t), 1.0 / np.sin(t)
    m[1:, 0, 0] = (a[1:] + b[1:] * cot) / s
    m[1:, 0, 1] = b[1:] * csc / s
    m[1:, 1, 0] = (b[1:] - a[1:] * cot) / s
    m[1:, 1, 1] = -a[1:] * csc / s
    return m


def response_from_coefficients(c: Sequence[float] | np.ndarray, d: Sequence[float] | np.ndarray,
                               weights: np.ndarray, theta: np.ndarray) -> np.ndarray:
    """``A(k) + jB(k)`` from ``c(k), d(k)`` by eq. 3.5 (the inverse of eqs. 2.34 + 2.37)."""
    m = response_matrix(weights, theta)
    c, d = np.asarray(c, dtype=float), np.asarray(d, dtype=float)
    return (m[:, 0, 0] * c + m[:, 0, 1] * d) + 1j * (m[:, 1, 0] * c + m[:, 1, 1] * d)


def interpolation_taps(response: Sequence[complex] | np.ndarray, filters: BandFilters) -> np.ndarray:
    """The N taps of ``G^I = Σ (c + d z^-1) H_k`` (μ = 1) through ``response`` at Ω (Prop. 2.1)."""
    c, d = coefficients_from_response(response, filters.weights, filters.theta)
    g = np.zeros(filters.N)
    for k, h in enumerate(filters.band1):
        g += np.convolve([c[k], d[k]], h)[: filters.N]  # k = 0: d(0) = 0, the extra tap is zero
    return g


@dataclass(frozen=True, slots=True)
class IdentifierState:
    c: tuple[float, ...]  # ζ(k)[0], k = 0..L
    d: tuple[float, ...]  # ζ(k)[1]; d[0] = 0 (band 0 is scalar)
    u_win: tuple[float, ...]  # (u_t, u_{t-1}, ..., u_{t-N}): N + 1 inputs, newest first
    y_win: tuple[float, ...]  # (y_t, ..., y_{t-N+1}): N outputs
    known: int  # how many of the newest samples are applied inputs (saturates at N + 1)
    updates: int = 0  # samples at which ζ was updated
    monitor: tuple[float, ...] = ()  # (P1_t, P2_t, z1_t(0..L), z2_t(0..L)), (re, im) pairs; robust
    anchor: tuple[tuple[float, ...], tuple[float, ...]] | None = None  # ζ° = (c°, d°); None: initial
    frozen: int = 0  # samples at which at least one band was frozen by the excitation monitor
    pre: tuple[float, float] | None = None  # the prefilter's last (u, y) (robust option only)
    bp: tuple[float, ...] = ()  # the band-pass filters' states, 8 per band (robust option only)
    h0: tuple[float, ...] = ()  # band 0's last regressors H_0 u, newest first (``lag0`` only)


# the robust identifier's options, off at their defaults (a controller passes them on by name)
ROBUST_OPTIONS = ("dead_zone", "noise_std", "leakage", "leak_to", "excitation_window",
                  "excitation_min", "excitation_share", "normalization", "m0", "prefilter",
                  "bandpass", "lag0")


@dataclass(frozen=True, slots=True)
class FrequencyIdentifier:
    """Parameters: ``ts`` (s), ``omega`` (rad/s, 0 first, increasing, below π/ts), ``gamma``
    (one number or one per band, each in (0, 2)), ``mu`` (filter radius, (0, 1], default 1).

    Robust options (module docstring; all off by default): ``dead_zone`` (V, one or per band,
    on the normalized error), ``noise_std`` (V, the sensor noise the dead zone is sized from),
    ``leakage`` (σ >= 0, with γσ < 1), ``leak_to`` (``"initial"`` or ``"trusted"``),
    ``normalization`` (κ >= 0, one or per band: ``m² = 1 + φᵀφ + κ P_off(k)``, P_off the power of u
    away from ω_k over the monitor's window; needs the monitor), ``m0`` (> 0, one or per band,
    the constant of ``m²``; eq. 3.21 has 1), ``prefilter`` (p in [0, 1): u and y both through
    ``(1 - p)/(1 - p q^-1)`` before the band filters), ``bandpass`` (ρ in [0, 1), one or per
    band, 0 for band 0: band k's regressor and target both through a resonator at ω_k with poles
    of radius ρ, unit gain there), ``lag0`` (δ samples, 0: none: band 0's regressor is
    ``H_0 u_{t-δ}``, the same at DC, the plant's low-frequency lag taken out of the fit),
    ``excitation_window`` (samples, 0: no monitor), ``excitation_min`` (V, one or per band: the
    least amplitude of u at ω_k) and ``excitation_share`` (0..1, one or per band: the least share
    of u's power at ω_k).
    """

    ts: float
    omega: Sequence[float]
    gamma: float | Sequence[float] = 0.1
    mu: float = 1.0
    # the robust options (ROBUST_OPTIONS below; the AFRC controller takes them by these names)
    dead_zone: float | Sequence[float] = 0.0
    noise_std: float = 0.0
    leakage: float = 0.0
    leak_to: str = "initial"
    excitation_window: int = 0
    excitation_min: float | Sequence[float] = 0.0
    excitation_share: float | Sequence[float] = 0.0
    normalization: float | Sequence[float] = 0.0
    m0: float | Sequence[float] = 1.0
    prefilter: float = 0.0
    bandpass: float | Sequence[float] = 0.0
    lag0: int = 0
    thresholds: np.ndarray = field(init=False, repr=False, compare=False)  # g(k), on |ε|/m
    noise_thresholds: np.ndarray = field(init=False, repr=False, compare=False)  # 3σ||H'_k||₂, on |ε|
    _amin: np.ndarray = field(init=False, repr=False, compare=False)
    _kappa: np.ndarray = field(init=False, repr=False, compare=False)
    _m0: np.ndarray = field(init=False, repr=False, compare=False)
    _share: np.ndarray = field(init=False, repr=False, compare=False)
    filters: BandFilters = field(init=False, repr=False, compare=False)
    gammas: np.ndarray = field(init=False, repr=False, compare=False)
    _f0: np.ndarray = field(init=False, repr=False, compare=False)
    _f1: np.ndarray = field(init=False, repr=False, compare=False)
    _g: np.ndarray = field(init=False, repr=False, compare=False)
    _m: np.ndarray = field(init=False, repr=False, compare=False)
    _bp: tuple = field(init=False, repr=False, compare=False)  # (on, gain, a1, a2) per band

    def __post_init__(self) -> None:
        if isinstance(self.omega, (list, np.ndarray)):
            object.__setattr__(self, "omega", tuple(float(w) for w in self.omega))
        if isinstance(self.gamma, (list, np.ndarray)):
            object.__setattr__(self, "gamma", tuple(self.gamma))
        ts = self.ts
        if isinstance(ts, bool) or not isinstance(ts, (int, float)) or not (math.isfinite(ts) and ts > 0):
            raise ValueError(f"ts = {ts!r}: the sample time must be a finite number of seconds > 0")
        w = check_omega(self.omega, float(ts))
        gam = np.array(_gammas(self.gamma, len(w)))
        fl = band_filters(self.ts, w, self.mu)
        n_b, W = fl.L + 1, fl.N + 1
        f0, f1, g = np.zeros((n_b, W)), np.zeros((n_b, W)), np.zeros((n_b, fl.N))
        for k in range(n_b):
            h = fl.band[k]
            f0[k, : h.size] = h
            if k > 0:  # the delayed regressor u_{t-1}(k); band 0 is scalar
                f1[k, 1: h.size + 1] = h
            g[k, : fl.interp[k].size] = fl.interp[k]
        for name, v in (("filters", fl), ("gammas", gam), ("_f0", f0), ("_f1", f1), ("_g", g),
                        ("_m", response_matrix(fl.weights, fl.theta))):
            object.__setattr__(self, name, v)
        self._check_robust(n_b)

    def _check_bandpass(self, n_b: int) -> None:
        rho = np.array(_per_band(self.bandpass, "bandpass", n_b))
        if not isinstance(self.bandpass, tuple):  # one number: the bands k >= 1
            rho[0] = 0.0
        if np.any(rho >= 1.0) or rho[0] != 0.0:
            raise ValueError(f"bandpass = {self.bandpass!r}: the resonators' pole radius, each in "
                             f"[0, 1) (0: none), and 0 for band 0 (the resonator has no DC gain)")
        th = self.filters.theta
        a1, a2 = 2.0 * rho * np.cos(th), -rho * rho  # out = g (in - in_2) + a1 out_1 + a2 out_2
        z = np.exp(-1j * th)
        with np.errstate(divide="ignore", invalid="ignore"):
            gain = np.where(rho > 0.0, np.abs((1.0 - a1 * z - a2 * z * z) / (1.0 - z * z)), 0.0)
        object.__setattr__(self, "_bp", (rho > 0.0, gain, a1, a2))

    def _check_robust(self, n_b: int) -> None:
        for name in ("dead_zone", "excitation_min", "excitation_share", "normalization", "m0",
                     "bandpass"):  # per-band lists held as tuples, like omega and gamma
            if isinstance(getattr(self, name), (list, np.ndarray)):
                object.__setattr__(self, name, tuple(getattr(self, name)))
        self._check_bandpass(n_b)
        noise, sigma = self._check_robust_scalars()
        dz = np.array(_per_band(self.dead_zone, "dead_zone", n_b))
        kappa = np.array(_per_band(self.normalization, "normalization", n_b))
        if np.any(kappa > 0.0) and self.excitation_window == 0:
            raise ValueError("normalization > 0 needs excitation_window > 0 (the window over which "
                             "the input's power away from each band is measured)")
        m0 = np.array(_per_band(self.m0, "m0", n_b))
        if not np.all(m0 > 0.0):
            raise ValueError(f"m0 = {self.m0!r}: the normalization's constant must be > 0 (eq. "
                             f"3.21 has 1: m² = m0 + φᵀφ)")
        amin = np.array(_per_band(self.excitation_min, "excitation_min", n_b))
        share = np.array(_per_band(self.excitation_share, "excitation_share", n_b))
        if np.any(share > 1.0):
            raise ValueError(f"excitation_share = {self.excitation_share!r}: a share of the input's "
                             f"power, each in [0, 1]")
        object.__setattr__(self, "_kappa", kappa)
        object.__setattr__(self, "_m0", m0)
        object.__setattr__(self, "noise_std", noise)
        object.__setattr__(self, "leakage", sigma)
        object.__setattr__(self, "thresholds", dz)
        object.__setattr__(self, "noise_thresholds", 3.0 * noise * self._noise_norms())
        object.__setattr__(self, "_amin", amin)
        object.__setattr__(self, "_share", share * np.where(np.arange(n_b) == 0, 1.0, 2.0))

    def _check_robust_scalars(self) -> tuple[float, float]:
        """The robust options that are one number each: (noise_std, leakage) as floats."""
        lag = self.lag0
        if isinstance(lag, bool) or not isinstance(lag, (int, np.integer)) or lag < 0:
            raise ValueError(f"lag0 = {lag!r}: band 0's regressor delay, a whole number of samples "
                             f">= 0 (0: none)")
        many = (list, tuple, np.ndarray)
        if isinstance(self.noise_std, many):
            raise ValueError(f"noise_std = {self.noise_std!r}: must be one number >= 0 (V)")
        noise = _non_negative("noise_std", self.noise_std)
        sigma = None if isinstance(self.leakage, many) else _non_negative("leakage", self.leakage)
        if sigma is None or float(np.max(self.gammas)) * sigma >= 1.0:
            raise ValueError(f"leakage = {self.leakage!r}: must be one number >= 0 with gamma * "
                             f"leakage < 1 (the σ-modification must contract, not overshoot)")
        pf = self.prefilter
        if isinstance(pf, bool) or not isinstance(pf, (int, float)) or not (math.isfinite(pf)
                                                                          and 0.0 <= pf < 1.0):
            raise ValueError(f"prefilter = {pf!r}: the pole of the unit-gain low-pass on u and y, "
                             f"in [0, 1) (0: none)")
        object.__setattr__(self, "prefilter", float(pf))
        if self.leak_to not in LEAK_TO:
            raise ValueError(f"leak_to = {self.leak_to!r}: must be one of {', '.join(LEAK_TO)}")
        w = self.excitation_window
        if isinstance(w, bool) or not isinstance(w, (int, np.integer)) or w < 0:
            raise ValueError(f"excitation_window = {w!r}: must be a whole number of samples >= 0 "
                             f"(0: no excitation monitor)")
        return float(noise), float(sigma)

    def _noise_norms(self) -> np.ndarray:
        """||H'_k||₂ per band, white noise's gain through it (through the resonator as well
        where a band has one: ||F_k H'_k||₂)."""
        norms = np.sqrt(np.sum(self._g ** 2, axis=1))
        on, gain, a1, a2 = self._bp
        for k in np.flatnonzero(on):
            imp = lfilter([gain[k], 0.0, -gain[k]], [1.0, -a1[k], -a2[k]],
                          np.concatenate([self._g[k], np.zeros(4000)]))
            norms[k] = float(np.sqrt(np.sum(imp ** 2)))
        return norms

    @property
    def robust(self) -> bool:
        """Whether any robust option is on (off: the plain update of eq. 3.21, bit for bit)."""
        return bool(np.any(self.thresholds > 0.0) or self.noise_std > 0.0 or self.leakage > 0.0
                    or self.excitation_window > 0
                    or bool(np.any(self._kappa > 0.0)) or bool(np.any(self._m0 != 1.0))
                    or self.prefilter > 0.0 or bool(np.any(self._bp[0])) or self.lag0 > 0)

    @property
    def n_bands(self) -> int:
        return self.filters.L + 1

    @property
    def window(self) -> int:
        """Inputs the regressor spans: ``u_t .. u_{t-N}`` (H_k has up to N taps, plus the delay)."""
        return self.filters.N + 1

    def coefficients(self, response: Sequence[complex] | np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """``ζ(k)`` that eq. 3.5 maps to ``response`` (eqs. 2.34, 2.37)."""
        g = np.asarray(response, dtype=complex)
        if g.shape != (self.n_bands,):
            raise ValueError(f"the response has {g.size} values but omega has {self.n_bands} bands")
        return coefficients_from_response(g, self.filters.weights, self.filters.theta)

    def initial_state(self, response: Sequence[complex] | np.ndarray | None = None,
                      at_rest: bool = True) -> IdentifierState:
        """Start from ``response`` (A + jB at Ω; None: zero estimates).

        ``at_rest``: the plant was at rest with u = y = 0 before t = 0, so the zero history in the
        filter windows is the true one and updates start at once; otherwise they start when the
        windows hold N + 1 real samples.
        """
        n = self.n_bands
        if response is None:
            c, d = np.zeros(n), np.zeros(n)
        else:
            c, d = self.coefficients(response)
        W = self.window
        cs, ds = tuple(float(v) for v in c), tuple(float(v) for v in d)
        return IdentifierState(cs, ds, (0.0,) * W, (0.0,) * (W - 1), W if at_rest else 0,
                               anchor=(cs, ds) if self.robust else None)

    def advance(self, state: IdentifierState, u: float, y: float,
                u_known: bool = True) -> IdentifierState:
        """Push the pair ``(u_t, y_t)`` (``y_t`` the output with ``u_t`` held, i.e. ``y = G_p(q) u``)
        and update ζ by eq. 3.21 when the regressor window holds only applied inputs."""
        u, y, pre = float(u), float(y), state.pre
        if self.prefilter > 0.0:  # the same unit-gain low-pass on both: eq. 3.21's identity holds
            p = self.prefilter
            pre = (u, y) if pre is None else (p * pre[0] + (1.0 - p) * u, p * pre[1] + (1.0 - p) * y)
            u, y = pre
        uw = (u, *state.u_win[:-1])
        yw = (y, *state.y_win[:-1])
        W = len(uw)
        known = min(state.known + 1, W) if u_known else 0
        if known < W:
            return replace(state, u_win=uw, y_win=yw, known=known, pre=pre, bp=(), h0=())
        ua = np.array(uw)
        p0 = self._f0 @ ua  # u_t(k)
        p1 = self._f1 @ ua  # u_{t-1}(k), 0 for band 0
        c, d = np.array(state.c), np.array(state.d)
        target = self._g @ np.array(yw)
        bp = state.bp
        if np.any(self._bp[0]):  # the same resonator on both sides of band k's regression
            p0, p1, target, bp = self._bandpass(bp, p0, p1, target)
        h0 = state.h0
        if self.lag0 > 0:  # band 0 regresses H'_0 y_t on H_0 u_{t-δ} (no update before δ samples)
            h0 = (float(p0[0]), *h0)[: self.lag0 + 1]
            p0 = p0.copy()
            p0[0] = h0[-1] if len(h0) > self.lag0 else 0.0
        eps = target - (p0 * c + p1 * d)  # ε_t(k), eq. 3.23
        if self.robust:
            return replace(self._robust_update(state, uw, yw, known, p0, p1, c, d, eps), pre=pre,
                           bp=bp, h0=h0)
        gain = self.gammas * eps / (1.0 + p0 * p0 + p1 * p1)
        c += gain * p0
        d += gain * p1
        return IdentifierState(tuple(c.tolist()), tuple(d.tolist()), uw, yw, known, state.updates + 1)

    def _bandpass(self, bp: tuple[float, ...], p0: np.ndarray, p1: np.ndarray, target: np.ndarray
                  ) -> tuple[np.ndarray, np.ndarray, np.ndarray, tuple[float, ...]]:
        """``F_k`` on band k's regressor and target, ``F_k = g_k (1 - q^-2)/(1 - 2ρ cos θ_k q^-1 +
        ρ² q^-2)``; ``F_k(q^-1 p0) = q^-1 F_k(p0)``, so the delayed regressor is the last output."""
        on, gain, a1, a2 = self._bp
        n = self.n_bands
        st = np.array(bp).reshape(n, 8) if len(bp) == 8 * n else np.zeros((n, 8))
        # per band: p0 in_1, in_2, out_1, out_2; target in_1, in_2, out_1, out_2
        f0 = gain * (p0 - st[:, 1]) + a1 * st[:, 2] + a2 * st[:, 3]
        ft = gain * (target - st[:, 5]) + a1 * st[:, 6] + a2 * st[:, 7]
        new = np.column_stack([p0, st[:, 0], f0, st[:, 2], target, st[:, 4], ft, st[:, 6]])
        return (np.where(on, f0, p0), np.where(on, st[:, 2], p1), np.where(on, ft, target),
                tuple(new.ravel().tolist()))

    def _robust_update(self, state: IdentifierState, uw: tuple[float, ...], yw: tuple[float, ...],
                       known: int, p0: np.ndarray, p1: np.ndarray, c: np.ndarray, d: np.ndarray,
                       eps: np.ndarray) -> IdentifierState:
        """Eq. 3.21 with the dead zone, σ-modification and excitation monitor (module docstring)."""
        monitor = self._monitor(state, uw[0])
        excited = self._excited(monitor)
        m = np.sqrt(self._m0 + p0 * p0 + p1 * p1 + self._kappa * self.off_band(monitor))
        thr = self.thresholds * m + self.noise_thresholds  # in volts of ε
        inside = np.abs(eps) <= thr
        e_dz = np.where(inside, 0.0, eps - thr * np.sign(eps))
        c_a, d_a = (np.array(x) for x in (state.anchor or (state.c, state.d)))
        if self.leak_to == "trusted":  # the data did not contradict ζ_t: it is the anchor from now
            trust = inside & excited
            c_a, d_a = np.where(trust, c, c_a), np.where(trust, d, d_a)
        g = self.gammas
        nc = c + g * (e_dz * p0 / (m * m) - self.leakage * (c - c_a))
        nd = d + g * (e_dz * p1 / (m * m) - self.leakage * (d - d_a))
        nc, nd = np.where(excited, nc, c), np.where(excited, nd, d)
        return IdentifierState(tuple(nc.tolist()), tuple(nd.tolist()), uw, yw, known,
                               state.updates + 1, monitor,
                               (tuple(c_a.tolist()), tuple(d_a.tolist())),
                               state.frozen + int(not bool(np.all(excited))))

    def _monitor(self, state: IdentifierState, u: float) -> tuple[float, ...]:
        """The excitation monitor's next ``(P1, P2, z1(0..L), z2(0..L))`` (re, im pairs): two
        exponential windows in cascade on ``u e^{-jθ_k t}`` (module docstring); () when off."""
        if self.excitation_window == 0:
            return ()
        n = self.n_bands
        if len(state.monitor) != 2 + 4 * n:  # the first sample: as if u had been here for ever
            z = np.where(np.arange(n) == 0, u, 0.0)
            pairs = np.column_stack([z, np.zeros(n)]).ravel().tolist()
            return (u * u, u * u, *pairs, *pairs)
        lam = 1.0 - 1.0 / self.excitation_window
        mon = np.array(state.monitor)
        z1 = mon[2:2 + 2 * n:2] + 1j * mon[3:3 + 2 * n:2]
        z2 = mon[2 + 2 * n::2] + 1j * mon[3 + 2 * n::2]
        z1 = lam * z1 + (1.0 - lam) * u * np.exp(-1j * self.filters.theta * state.updates)
        z2 = lam * z2 + (1.0 - lam) * z1
        p1 = lam * mon[0] + (1.0 - lam) * u * u
        p2 = lam * mon[1] + (1.0 - lam) * p1  # the same two windows: P2 >= |z2(0)|² (Cauchy-Schwarz)
        out = [float(p1), float(p2)]
        for z in (z1, z2):
            out += np.column_stack([z.real, z.imag]).ravel().tolist()
        return tuple(out)

    def amplitudes(self, state: IdentifierState) -> np.ndarray:
        """The monitor's amplitude of u at each ω_k (V; band 0: its mean); zeros without one."""
        return self._amplitudes(state.monitor)

    def _amplitudes(self, monitor: tuple[float, ...]) -> np.ndarray:
        n = self.n_bands
        if len(monitor) != 2 + 4 * n:
            return np.zeros(n)
        mon = np.array(monitor)
        z2 = mon[2 + 2 * n::2] + 1j * mon[3 + 2 * n::2]
        return np.abs(z2) * np.where(np.arange(n) == 0, 1.0, 2.0)

    def _excited(self, monitor: tuple[float, ...]) -> np.ndarray:
        n = self.n_bands
        if len(monitor) != 2 + 4 * n:
            return np.ones(n, dtype=bool)
        a = self._amplitudes(monitor)
        return (a >= self._amin) & (a * a >= self._share * monitor[1])

    def off_band(self, monitor: tuple[float, ...]) -> np.ndarray:
        """Per band: the power of u away from ω_k over the monitor's window, ``P - a(k)²`` (band
        0) or ``P - a(k)²/2``: what the band's regression cannot explain (zeros without one)."""
        n = self.n_bands
        if len(monitor) != 2 + 4 * n:
            return np.zeros(n)
        a = self._amplitudes(monitor)
        return np.maximum(monitor[1] - a * a * np.where(np.arange(n) == 0, 1.0, 0.5), 0.0)

    def excited(self, state: IdentifierState) -> np.ndarray:
        """Per band: whether the monitor lets it update (all True without a monitor)."""
        return self._excited(state.monitor)

    def response(self, state: IdentifierState) -> tuple[np.ndarray, np.ndarray]:
        """``(A(k), B(k))`` by eq. 3.5."""
        m = self._m
        c, d = np.array(state.c), np.array(state.d)
        return m[:, 0, 0] * c + m[:, 0, 1] * d, m[:, 1, 0] * c + m[:, 1, 1] * d

    def step(self, state: IdentifierState, u: float, y: float,
             u_known: bool = True) -> tuple[IdentifierState, dict[str, float]]:
        """``advance`` plus flat outputs ``A{k}, B{k}, c{k}, d{k}`` and ``updated`` (0/1)."""
        nxt = self.advance(state, u, y, u_known)
        a, b = self.response(nxt)
        out: dict[str, float] = {"updated": float(nxt.updates != state.updates)}
        for k in range(self.n_bands):
            out[f"A{k}"], out[f"B{k}"] = float(a[k]), float(b[k]) + 0.0
            out[f"c{k}"], out[f"d{k}"] = nxt.c[k], nxt.d[k] + 0.0
        return nxt, out
