"""Lagrange interpolation controller design (thesis ch. II, eqs. 2.12-2.55), pure functions.

Unity feedback ``e = r - y``, ``u = G_c(q) e``, plant ``G_p = q^-n_p B(q^-1)/A(q^-1)``. Given a desired
closed loop ``G_d`` (same form) at ``Ω = {0, ω_1, ..., ω_L}`` rad/s, the design makes
``G_p G_c = G_o = G_d/(1 - G_d)`` (thesis eq. 2.15) at every ``ω_k``, i.e. the controller's response
there is ``C(k) + jD(k) = G_o/G_p`` (eq. 2.19; eq. 2.16 prints the product, a typo), and interpolates
between them with a Lagrange filter (section 2.3.3.1):

* points ``z_k = e^{jθ_k}`` with ``θ_k = ω_k Ts`` and their conjugates ``z_{N-k}``, ``N = 2L + 1``
  (eq. 2.27; the thesis writes ``e^{jω_k}`` with ``Ts`` folded in);
* Lagrange weights ``α(k) + jβ(k) = (1/N) Π_{m≠k} (1 - z_m/z_k)`` (eq. 2.28) and their closed form
  (eq. 2.29); both print the product over all m, which would make them zero: m = k is excluded;
* comb ``H_c(z) = (1/N)(1 - z^-1) Π_m (1 - 2cos θ_m z^-1 + z^-2)`` (eq. 2.32);
* band filters (eq. 2.38) ``H_0 = H_c/(α(0)(1 - z^-1))``,
  ``H_k = H_c/((α²+β²)(1 - 2cos θ_k z^-1 + z^-2))``. These carry the normalization ``1/N`` and
  ``1/(α²+β²)``; the issue calls them the *normalized* band filters and ``c, d`` below are theirs;
* coefficients (eqs. 2.34, 2.37): ``C' + jD' = (α - jβ)(C + jD)``, ``c(k) = 2C'``,
  ``d(k) = -2(C' cos θ_k + D' sin θ_k)``, ``c(0) = C(0)``, ``d(0) = 0``; then
  ``G^I(z) = Σ_k (c(k) + d(k) z^-1) H_k(z)`` (eqs. 2.36, 2.50) interpolates: ``G^I(z_k) = C + jD``.
  It is a polynomial in ``z^-1`` of degree ``N - 1`` (Proposition 2.1 i): an FIR of N taps;
* the thesis's *interpolating* filters ``H'_k = f_k H_k`` (eqs. 2.42-2.44), ``H'_k(z_j) = δ_kj``,
  ``H'_k = I_k + I_{N-k}``. (They are what the thesis calls "normalized"; ``(c + d z^-1) H_k`` is
  ``C H'_k`` plus ``D`` times the quadrature pair ``j(I_k - I_{N-k})``, which is why the
  coefficients multiply ``H_k`` and not ``H'_k``.)

μ < 1 (Note 2.2, eqs. 2.47-2.52) substitutes ``z -> z/μ`` in the comb, the band filters and the
``d(k) z^-1`` term (hence the ``μ`` in ``d`` of eq. 2.53), so the pole-zero cancellations of the
recursive band filters happen on ``|z| = μ``. What is realized is exactly ``G^I(q/μ)``: the FIR whose
taps are ``g_i μ^i``, ``g`` the taps of the ``μ = 1`` interpolant. Interpolation is then exact only
at μ = 1; the error at ``ω_k`` is ``|Σ g_i (μ^i - 1) z_k^-i| <= Σ |g_i| (1 - μ^i)
<= (1 - μ) Σ i |g_i|`` (``1 - μ^i <= i (1 - μ)`` for ``0 < μ <= 1``), reported as ``mu_error_bound``.

Conventions. ``"first-principles"`` (default) is the above. ``"thesis"`` uses the sign of eq. 2.53's
D term as printed, ``d(k) = -2μ(C' cos θ_k - D' sin θ_k)`` (with the factor 2 and the normalization
of eq. 2.37, which eq. 2.53 also lacks). It is the only way the table of section 2.3.5 comes out to
its printed digits, and it interpolates ``((α + jβ)/(α - jβ)) conj(C + jD)`` instead of ``C + jD``:
harmless there (``D`` and ``β`` are tiny), wrong elsewhere. Use it only to reproduce that table.

The unnormalized filters of eqs. 2.51/2.52 as printed (comb without ``1/N``, band filters without
``1/(α²+β²)``) need ``c/(N(α²+β²))`` and ``d/(N(α²+β²))`` (``k = 0``: ``C(0)/(N α(0))``, which is
eq. 2.53's ``c(0) = C(0)/α(0)`` with eq. 2.54's ``α = N α_{2.29}``): ``unnormalized_coefficients``.

Closed loop (Corollary 2.1 says only that enough frequencies make it stable): its poles are the
roots of ``A(z^-1) + z^-n_p B(z^-1) G_c(z^-1)``; the design is stable when all lie inside the unit
circle. See docs/lagrange.md for the derivations and the 2.3.5 table under both conventions.
"""

from __future__ import annotations

import json
import math
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np

CONVENTIONS = ("first-principles", "thesis")
DEFAULT_GAIN_FLOOR = 1e-6


def _finite(value: Any, what: str) -> float:
    if isinstance(value, bool) or not isinstance(value, (int, float, np.integer, np.floating)):
        raise ValueError(f"{what} = {value!r}: must be a number")
    v = float(value)
    if not math.isfinite(v):
        raise ValueError(f"{what} = {v!r}: must be finite (NaN and inf are refused)")
    return v


def _poly(values: Any, what: str) -> tuple[float, ...]:
    if isinstance(values, (str, bytes)) or not isinstance(values, (Sequence, np.ndarray)):
        raise ValueError(f"{what} = {values!r}: must be a list of numbers (coefficients of q^-1)")
    if len(values) == 0:
        raise ValueError(f"{what} is empty: a polynomial needs at least one coefficient")
    out = []
    for i, v in enumerate(values):
        if isinstance(v, (Sequence, np.ndarray)) and not isinstance(v, str):
            raise ValueError(f"{what}[{i}] = {v!r}: must be a flat list of numbers")
        out.append(_finite(v, f"{what}[{i}]"))
    return tuple(out)


def _delay(value: Any, what: str) -> int:
    ok = not isinstance(value, bool) and isinstance(value, (int, float, np.integer, np.floating))
    if not ok or not math.isfinite(float(value)) or float(value) < 0 or float(value) != int(value):
        raise ValueError(f"{what} = {value!r}: must be a whole number of samples >= 0")
    return int(value)


@dataclass(frozen=True)
class DiscreteTF:
    """``q^-delay B(q^-1)/A(q^-1)`` with ``B = num[0] + num[1] q^-1 + ...``, ``A`` likewise."""

    num: tuple[float, ...]
    den: tuple[float, ...]
    delay: int = 0
    name: str = "plant"

    def __post_init__(self) -> None:
        object.__setattr__(self, "num", _poly(self.num, f"{self.name}_num"))
        object.__setattr__(self, "den", _poly(self.den, f"{self.name}_den"))
        object.__setattr__(self, "delay", _delay(self.delay, f"{self.name}_delay"))
        if self.den[0] == 0.0:
            raise ValueError(f"{self.name}_den[0] = 0: the leading denominator coefficient must be "
                             f"nonzero (A(q^-1) = a0 + a1 q^-1 + ..., a0 != 0)")
        if all(b == 0.0 for b in self.num):
            raise ValueError(f"{self.name}_num = {list(self.num)} is identically zero: "
                             f"the transfer function has no response")

    def num_with_delay(self) -> np.ndarray:
        return np.concatenate([np.zeros(self.delay), np.asarray(self.num)])

    def response(self, theta: np.ndarray) -> np.ndarray:
        """``G(e^{jθ})`` at normalized frequencies ``θ = ω Ts`` (rad/sample)."""
        from scipy.signal import freqz  # 0.8 s to import: not in services that never design

        _, h = freqz(self.num_with_delay(), np.asarray(self.den), worN=np.asarray(theta, dtype=float))
        return np.asarray(h, dtype=complex)


def check_omega(omega: Any, ts: float) -> tuple[float, ...]:
    """Validate the frequency set (thesis eq. 2.13): starts at 0, increasing, below ``π/Ts``.

    Unsorted sets are refused rather than sorted, so that band ``k`` of every output is the
    ``k``-th frequency as the user listed it.
    """
    if isinstance(omega, (str, bytes)) or not isinstance(omega, (Sequence, np.ndarray)):
        raise ValueError(f"omega = {omega!r}: must be a list of frequencies in rad/s")
    w = [_finite(v, f"omega[{i}]") for i, v in enumerate(omega)]
    if len(w) < 2:
        raise ValueError(f"omega = {w}: needs 0 and at least one more frequency (L >= 1)")
    if w[0] != 0.0:
        raise ValueError(f"omega[0] = {w[0]!r} rad/s: the frequency set must start at 0 "
                         f"(thesis eq. 2.13, ω_0 = 0)")
    nyq = math.pi / ts
    for i in range(1, len(w)):
        if w[i] == w[i - 1]:
            raise ValueError(f"omega[{i}] = {w[i]!r} repeats omega[{i - 1}]: the frequencies "
                             f"must be distinct")
        if w[i] < w[i - 1]:
            raise ValueError(f"omega[{i}] = {w[i]!r} comes after omega[{i - 1}] = {w[i - 1]!r}: "
                             f"list the frequencies in increasing order")
        if w[i] >= nyq:
            raise ValueError(f"omega[{i}] = {w[i]!r} rad/s is >= π/ts = {nyq:.6g} rad/s: design "
                             f"frequencies must lie below the Nyquist frequency (thesis eq. 2.13)")
    return tuple(w)


def lagrange_weights(theta: Sequence[float] | np.ndarray) -> np.ndarray:
    """``α(k) + jβ(k)``, k = 0..L, by the closed form (thesis eq. 2.29, product over m ≠ k).

    ``α(k) + jβ(k) = (2^L/N) e^{-jNθ_k/2} [cos(3θ_k/2) - cos(θ_k/2)] Π_{m≠k} (cos θ_k - cos θ_m)``;
    ``α(0) = (2^L/N) Π_m (1 - cos θ_m)``, ``β(0) = 0``.
    """
    th = np.asarray(theta, dtype=float)
    L = th.size - 1
    N = 2 * L + 1
    cth = np.cos(th[1:])
    out = np.empty(L + 1, dtype=complex)
    out[0] = 2.0**L / N * np.prod(1.0 - cth)
    diff = cth[:, None] - cth[None, :]
    np.fill_diagonal(diff, 1.0)  # the m = k factor is excluded, not zero
    t = th[1:]
    amp = 2.0**L / N * (np.cos(1.5 * t) - np.cos(0.5 * t)) * np.prod(diff, axis=1)
    out[1:] = amp * np.cos(N * t / 2) - 1j * amp * np.sin(N * t / 2)
    return out


def lagrange_weights_product(theta: Sequence[float] | np.ndarray) -> np.ndarray:
    """``α(k) + jβ(k) = (1/N) Π_{m≠k} (1 - z_m z_k^-1)`` over all N points (thesis eq. 2.28)."""
    th = np.asarray(theta, dtype=float)
    N = 2 * th.size - 1
    z = np.exp(1j * th)
    pts = np.concatenate([z, np.conj(z[1:])])
    return np.array([np.prod(np.delete(1.0 - pts / z[k], k)) / N for k in range(th.size)])


def _section(theta: float, mu: float) -> np.ndarray:
    """``1 - 2μ cos θ z^-1 + μ² z^-2`` (``1 - μ z^-1`` for θ = 0): the z_k, z_{N-k} pair at radius μ."""
    if theta == 0.0:
        return np.array([1.0, -mu])
    return np.array([1.0, -2.0 * mu * math.cos(theta), mu * mu])


def _product(polys: Sequence[np.ndarray]) -> np.ndarray:
    out = np.ones(1)
    for p in polys:
        out = np.convolve(out, p)
    return out


def _leave_one_out(polys: Sequence[np.ndarray]) -> list[np.ndarray]:
    """``Π_{m≠k} polys[m]`` for every k, by prefix and suffix products (3n convolutions, not n²)."""
    n = len(polys)
    pre = [np.ones(1)]
    for p in polys[:-1]:
        pre.append(np.convolve(pre[-1], p))
    suf = [np.ones(1)] * (n + 1)
    for m in range(n - 1, 0, -1):
        suf[m] = np.convolve(polys[m], suf[m + 1])
    return [np.convolve(pre[k], suf[k + 1]) for k in range(n)]


def _pad(p: np.ndarray, n: int) -> np.ndarray:
    return np.concatenate([p, np.zeros(n - p.size)])


def _freeze(a: np.ndarray) -> np.ndarray:
    a = np.array(a)
    a.setflags(write=False)
    return a


@dataclass(frozen=True, eq=False)
class LagrangeDesign:
    """Everything a Lagrange design computes; arrays are read-only, index k = 0..L.

    Polynomials are coefficient arrays in ascending powers of ``z^-1``. The ``*_mu`` filters and
    ``controller_num`` are the realized ones (``z -> z/μ``); ``interpolant`` is the μ = 1 polynomial.
    """

    ts: float
    omega: tuple[float, ...]
    mu: float
    convention: str
    plant: DiscreteTF
    desired: DiscreteTF
    gain_floor: float
    theta: np.ndarray  # ω_k Ts
    plant_response: np.ndarray  # A(k) + jB(k) (eq. 2.17)
    desired_response: np.ndarray  # G_d(e^{jθ_k})
    open_loop: np.ndarray  # G_o = G_d/(1 - G_d) (eq. 2.15)
    controller_response: np.ndarray  # C(k) + jD(k) = G_o/G_p (eq. 2.19)
    weights: np.ndarray  # α(k) + jβ(k) (eq. 2.29)
    c: np.ndarray  # eq. 2.37 (2.53 with the thesis convention), for the band filters of eq. 2.38
    d: np.ndarray  # includes the factor μ of z -> z/μ
    comb: np.ndarray  # H_c (eq. 2.32), μ = 1
    comb_mu: np.ndarray  # H_c(z/μ) (eq. 2.52 with 1/N)
    band_filters: tuple[tuple[np.ndarray, np.ndarray], ...]  # H_k(z/μ) as (b, a), recursive (2.51)
    band_fir: tuple[np.ndarray, ...]  # the same H_k(z/μ) with the cancellation done: FIR polynomials
    interp_filters: tuple[np.ndarray, ...]  # H'_k(z/μ) = f_k H_k (eqs. 2.42-2.44), FIR
    interpolant: np.ndarray  # G^I(z) at μ = 1 (eq. 2.36): N taps
    controller_num: np.ndarray  # the realized G_c(q) = G^I(q/μ): taps g_i μ^i
    closed_loop_den: np.ndarray  # A + q^-n_p B G_c
    poles: np.ndarray
    max_pole_radius: float
    stable: bool
    sigma: float  # min_k |G_p(e^{jθ_k})| (the thesis's σ, section 2.3.4.1)
    mu_error_bound: float  # (1 - μ) Σ i |g_i| >= |G_c(e^{jθ_k}) - G^I(e^{jθ_k})|

    @property
    def L(self) -> int:
        return len(self.omega) - 1

    @property
    def N(self) -> int:
        return 2 * self.L + 1

    def unnormalized_coefficients(self) -> tuple[np.ndarray, np.ndarray]:
        """``c, d`` for the band filters of eqs. 2.51/2.52 as printed (no ``1/N``, no ``1/(α²+β²)``)."""
        w = self.weights
        scale = self.N * np.where(np.arange(w.size) == 0, w.real, np.abs(w) ** 2)
        return self.c / scale, self.d / scale

    def controller_response_at(self, omega: Sequence[float] | np.ndarray) -> np.ndarray:
        """The realized controller's ``G_c(e^{jωTs})``."""
        from scipy.signal import freqz

        _, h = freqz(self.controller_num, [1.0], worN=np.asarray(omega, dtype=float) * self.ts)
        return np.asarray(h, dtype=complex)

    def to_dict(self) -> dict[str, Any]:
        """The issue's JSON object: bands (plant A+jB, controller C+jD, weights, c, d) and the loop."""
        bands = []
        for k in range(self.L + 1):
            g, cd, w = self.plant_response[k], self.controller_response[k], self.weights[k]
            bands.append({"k": k, "omega": self.omega[k],
                          "A": float(g.real), "B": float(g.imag) + 0.0,
                          "C": float(cd.real), "D": float(cd.imag) + 0.0,
                          "alpha": float(w.real), "beta": float(w.imag) + 0.0,
                          "c": float(self.c[k]), "d": float(self.d[k]) + 0.0})
        return {"bands": bands, "stable": bool(self.stable),
                "max_pole_radius": float(self.max_pole_radius),
                "controller_num": [float(v) for v in self.controller_num],
                "sigma": float(self.sigma)}

    def to_json(self, indent: int | None = None) -> str:
        return json.dumps(self.to_dict(), indent=indent)


def closed_loop(plant: DiscreteTF, controller_num: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Characteristic polynomial ``A + q^-n_p B G_c`` (ascending ``z^-1``) and its roots in z.

    Raises ValueError when the loop is algebraic and ill-posed (``1 + G_p(∞) G_c(∞) = 0``).
    """
    loop = np.convolve(plant.num_with_delay(), controller_num)
    den = np.asarray(plant.den)
    n = max(loop.size, den.size)
    char = _pad(den, n) + _pad(loop, n)
    if abs(char[0]) <= 1e-12 * max(1.0, float(np.max(np.abs(char)))):
        raise ValueError("the loop is ill-posed: plant and controller both feed through and "
                         "1 + G_p G_c = 0 at z = ∞ (give the plant a delay of at least one sample)")
    return char, np.roots(char)


def _checked_args(ts: float, mu: float, convention: str, gain_floor: float
                  ) -> tuple[float, float, float]:
    ts = _finite(ts, "ts")
    if not ts > 0.0:
        raise ValueError(f"ts = {ts!r}: the sample time must be > 0")
    mu = _finite(mu, "mu")
    if not 0.0 < mu <= 1.0:
        raise ValueError(f"mu = {mu!r}: must be in (0, 1] (thesis Note 2.2, eq. 2.47)")
    if convention not in CONVENTIONS:
        raise ValueError(f"convention = {convention!r}: must be one of {', '.join(CONVENTIONS)}")
    gain_floor = _finite(gain_floor, "gain_floor")
    if not gain_floor > 0.0:
        raise ValueError(f"gain_floor = {gain_floor!r}: must be > 0")
    return ts, mu, gain_floor


def _check_gains(gp: np.ndarray, gd: np.ndarray, w: Sequence[float], gain_floor: float) -> None:
    for k in range(len(gp)):
        if abs(gp[k]) < gain_floor:
            raise ValueError(f"|G_p| = {abs(gp[k]):.3g} at omega[{k}] = {w[k]!r} rad/s is below "
                             f"gain_floor = {gain_floor:g}: C + jD = G_o/G_p (thesis eq. 2.19) needs "
                             f"the plant response away from 0 at every design frequency")
        if abs(1.0 - gd[k]) < gain_floor:
            raise ValueError(f"|1 - G_d| = {abs(1.0 - gd[k]):.3g} at omega[{k}] = {w[k]!r} rad/s is "
                             f"below gain_floor = {gain_floor:g}: G_o = G_d/(1 - G_d) (thesis eq. "
                             f"2.15) is infinite there; an FIR interpolation controller has no "
                             f"integrator, so ask for G_d != 1 at the design frequencies")


def _realize(c: np.ndarray, dk: np.ndarray, firs: tuple[np.ndarray, ...], n: int) -> np.ndarray:
    """The N-tap FIR sum_k (c_k + d_k z^-1) H_k(z): the interpolant's realization."""
    g = np.zeros(n)
    for k in range(len(firs)):
        term = np.convolve([c[k], dk[k]], firs[k])
        g += term[:n]  # k = 0: d(0) = 0, so the (N+1)-th tap is zero
    return g


def _bands(th: np.ndarray, wts: np.ndarray, mu: float) -> tuple[Any, ...]:
    """The comb (at z and z/μ) and each band's filter H_k, as an FIR (at z and z/μ) and as the
    comb over its own section (a recursive realization)."""
    n = 2 * (th.size - 1) + 1
    sections1 = [_section(t, 1.0) for t in th]
    sections = [_section(t, mu) for t in th]
    comb1 = _product(sections1) / n
    comb = _product(sections) / n
    norm = np.concatenate([[wts[0].real], np.abs(wts[1:]) ** 2])  # α(0), α²+β² (eq. 2.38)
    # H_k with the cancellation done exactly: the comb's other sections, not a division
    band_fir = tuple(p / (n * norm[k]) for k, p in enumerate(_leave_one_out(sections)))
    band_fir1 = band_fir if mu == 1.0 else tuple(
        p / (n * norm[k]) for k, p in enumerate(_leave_one_out(sections1)))
    band_rec = tuple((comb / norm[k], sections[k]) for k in range(th.size))
    return comb1, comb, band_fir1, band_fir, band_rec


def design_lagrange(plant: DiscreteTF, desired: DiscreteTF, omega: Sequence[float], ts: float,
                    mu: float = 1.0, convention: str = "first-principles",
                    gain_floor: float = DEFAULT_GAIN_FLOOR) -> LagrangeDesign:
    """Design the Lagrange interpolation controller (thesis section 2.3.4.1, module docstring).

    ``gain_floor``: refuse a design frequency where ``|G_p| < gain_floor`` (``C + jD = G_o/G_p``
    would be huge: the thesis's lower bound σ on the plant response that limits the control
    signal) or where ``|1 - G_d| < gain_floor`` (``G_o`` infinite: an FIR has no integrator).
    Raises ValueError naming the offending value and the rule.
    """
    ts, mu, gain_floor = _checked_args(ts, mu, convention, gain_floor)
    w = check_omega(omega, ts)
    th = np.asarray(w) * ts
    L = th.size - 1
    N = 2 * L + 1

    gp = plant.response(th)
    gd = desired.response(th)
    _check_gains(gp, gd, w, gain_floor)
    go = gd / (1.0 - gd)
    gc = go / gp
    gc[0] = gc[0].real  # real coefficients: D(0) = 0 (eq. 2.20)
    wts = lagrange_weights(th)

    # eqs. 2.34, 2.37 (2.53 for the thesis's sign): C' + jD' = (α - jβ)(C + jD)
    cp = np.conj(wts) * gc
    sign = 1.0 if convention == "first-principles" else -1.0
    c = 2.0 * cp.real
    d1 = -2.0 * (cp.real * np.cos(th) + sign * cp.imag * np.sin(th))
    c[0], d1[0] = gc[0].real, 0.0
    d = mu * d1  # the z^-1 of c + d z^-1 becomes μ z^-1 too (eq. 2.53)

    comb1, comb, band_fir1, band_fir, band_rec = _bands(th, wts, mu)
    # f_k (eq. 2.43) at z/μ
    fk = [np.ones(1)] + [2.0 * np.array([wts[k].real, -mu * (wts[k].real * math.cos(th[k])
                                                              - wts[k].imag * math.sin(th[k]))])
                         for k in range(1, L + 1)]
    interp = tuple(np.convolve(fk[k], band_fir[k]) for k in range(L + 1))

    interpolant = _realize(c, d1, band_fir1, N)
    ctrl = _realize(c, d, band_fir, N)
    char, poles = closed_loop(plant, ctrl)
    radius = float(np.max(np.abs(poles))) if poles.size else 0.0
    i = np.arange(N)
    return LagrangeDesign(
        ts=ts, omega=w, mu=mu, convention=convention, plant=plant, desired=desired,
        gain_floor=gain_floor, theta=_freeze(th), plant_response=_freeze(gp),
        desired_response=_freeze(gd), open_loop=_freeze(go), controller_response=_freeze(gc),
        weights=_freeze(wts), c=_freeze(c), d=_freeze(d), comb=_freeze(comb1), comb_mu=_freeze(comb),
        band_filters=tuple((_freeze(b), _freeze(a)) for b, a in band_rec),
        band_fir=tuple(_freeze(b) for b in band_fir), interp_filters=tuple(_freeze(h) for h in interp),
        interpolant=_freeze(interpolant), controller_num=_freeze(ctrl), closed_loop_den=_freeze(char),
        poles=_freeze(poles), max_pole_radius=radius, stable=radius < 1.0,
        sigma=float(np.min(np.abs(gp))),
        mu_error_bound=float((1.0 - mu) * np.sum(i * np.abs(interpolant))),
    )


def design_from_params(ts: float, plant_num: Sequence[float], plant_den: Sequence[float],
                       desired_num: Sequence[float], desired_den: Sequence[float],
                       omega: Sequence[float], plant_delay: int = 0, desired_delay: int = 0,
                       mu: float = 1.0, convention: str = "first-principles",
                       gain_floor: float = DEFAULT_GAIN_FLOOR) -> LagrangeDesign:
    """``design_lagrange`` from plain numbers and lists (experiment parameters, CLI flags)."""
    return design_lagrange(DiscreteTF(plant_num, plant_den, plant_delay, "plant"),
                           DiscreteTF(desired_num, desired_den, desired_delay, "desired"),
                           omega, ts, mu=mu, convention=convention, gain_floor=gain_floor)


def filter_bank_output(design: LagrangeDesign, e: Sequence[float] | np.ndarray) -> np.ndarray:
    """``u`` by the filter bank of eq. 2.55 with the recursive band filters of eq. 2.51 (normalized).

    ``u_t = Σ_k c(k) e_t(k) + d(k) e_{t-1}(k)``, ``e_t(k) = H_k(q/μ) e_t``, zero initial states.
    Equal to ``lfilter(controller_num, 1, e)`` up to rounding (the bank's modes sit on |z| = μ, so
    at μ = 1 rounding errors do not decay; the controller service steps the polynomial).
    """
    from scipy.signal import lfilter

    x = np.asarray(e, dtype=float)
    u = np.zeros_like(x)
    for k, (b, a) in enumerate(design.band_filters):
        ek = lfilter(b, a, x)
        u += design.c[k] * ek
        u[1:] += design.d[k] * ek[:-1]
    return u
