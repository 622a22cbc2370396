"""``adaptlab identify``: the frequency-response identifier of thesis section 3.2 run offline.

Against a discrete plant given by its polynomials (the input generated here, the plant started
from rest) or on the u and y of a logged run (``--mcap``), it runs the identifier step of
services/algorithms/identification/frequency.py (eqs. 3.5, 3.21-3.24) from zero estimates and
prints per band the final ``A(k), B(k)``, their mean over the second half of the run and, when
the plant is known, its true response and when the estimates converged. Bad input: a message
naming the value on stderr, exit 2 (argparse's own errors too), never a traceback.
"""

from __future__ import annotations

import argparse
import json
import math
import sys
from pathlib import Path
from typing import Any

import numpy as np

EPILOG = """\
examples (the thermal specification's frequencies of thesis section 3.4, the nominal FOPDT of eq. 2.58):
  adaptlab identify --ts 0.25 --omega 0,1,5,10 --plant-num 0.1175 --plant-den 1,-0.8825 \\
      --plant-delay 5 --input sines --samples 8000
  adaptlab identify --ts 0.25 --omega 0,1,5,10 --plant-num 0.1175 --plant-den 1,-0.8825 \\
      --plant-delay 5 --input uniform --dc 3 --seed 1 --samples 8000 --json
  adaptlab identify --omega 0,1,5,10 --mcap runs/afrc_pt326_throttle.mcap

Inputs: sines is u_t = D + A sum_{k>=1} sin(omega_k Ts t) with D = 1, A = 1 unless given (zero
phase); uniform is u_t = D + A U[0,1) from numpy's default_rng(S), D = 0, A = 1 unless given.
Sinusoids at the band frequencies converge to the true response (Theorem 3.1); a broadband input
gives biased estimates (docs/afrc.md); a constant input is not rich in the bands k >= 1
(Definition 3.1) and is refused. --mcap reads u (as applied) and y of the run's first loop; the
plant flags are then optional and only give the true response to compare with.
converged_X is the last sample (0-based) after whose update max_k |G^(k) - G(k)|/|G(k)| was still
>= X, -1 if none was, null if the last one is (it never settled below X); a band whose true
response is 0 (a plant zero at omega_k) counts with its absolute error |G^(k)|.
Polynomials: comma-separated coefficients of q^-1, leading first; a list starting with a minus
sign needs '=': --plant-den=1,-0.8825 is fine as is, --plant-num=-0.5,0.2 needs it."""


class _Usage(ValueError):
    pass


def _parser() -> argparse.ArgumentParser:
    ap = argparse.ArgumentParser(
        prog="adaptlab identify", epilog=EPILOG, formatter_class=argparse.RawDescriptionHelpFormatter,
        description="Identify a plant's frequency response at the frequencies of --omega with the "
                    "normalized-gradient band estimators of thesis section 3.2 (eqs. 3.5, 3.21-3.24).")
    ap.add_argument("--ts", metavar="TS", help="sample time in s (with --mcap: from the log if absent)")
    ap.add_argument("--omega", required=True, metavar="W0,W1,...",
                    help="frequencies in rad/s: 0 first, increasing, below pi/TS")
    ap.add_argument("--plant-num", metavar="B0,B1,...", help="plant numerator")
    ap.add_argument("--plant-den", metavar="1,A1,...", help="plant denominator")
    ap.add_argument("--plant-delay", default="0", metavar="N", help="plant delay in samples (default 0)")
    ap.add_argument("--input", choices=("sines", "uniform"), help="the input generated for the plant")
    ap.add_argument("--dc", metavar="D", help="input offset (default 1 for sines, 0 for uniform)")
    ap.add_argument("--amplitude", metavar="A", help="input amplitude (default 1)")
    ap.add_argument("--seed", default="0", metavar="S", help="seed of the uniform input (default 0)")
    ap.add_argument("--samples", metavar="N", help="samples to run (with --mcap: at most N of the log)")
    ap.add_argument("--gamma", default="0.1", metavar="G",
                    help="adaptation gain in (0, 2), one or one per band (default 0.1, thesis 3.4)")
    ap.add_argument("--mu", default="1", metavar="MU",
                    help="filter radius in (0, 1], thesis Note 2.2 (default 1)")
    ap.add_argument("--mcap", metavar="RUN.mcap", help="identify from a logged run's u and y")
    ap.add_argument("--json", action="store_true", help="print one JSON object instead of the table")
    return ap


def _number(text: str, flag: str) -> float:
    try:
        v = float(text)
    except ValueError:
        raise _Usage(f"{flag} {text!r}: not a number") from None
    if not math.isfinite(v):
        raise _Usage(f"{flag} {text!r}: must be finite")
    return v


def _list(text: str, flag: str) -> list[float]:
    items = [s.strip() for s in text.split(",")]
    if "" in items:
        raise _Usage(f"{flag} {text!r}: give comma-separated numbers (an item is empty)")
    return [_number(s, flag) for s in items]


def _count(text: str, flag: str, low: int) -> int:
    try:
        v = int(text)
    except ValueError:
        raise _Usage(f"{flag} {text!r}: must be a whole number >= {low}") from None
    if v < low:
        raise _Usage(f"{flag} {v}: must be >= {low}")
    return v


def _plant(args: argparse.Namespace) -> Any:
    from services.algorithms.design.lagrange import DiscreteTF

    given = [f for f in ("plant_num", "plant_den") if getattr(args, f) is not None]
    if not given:
        return None
    if len(given) == 1:
        missing = "--plant-den" if given == ["plant_num"] else "--plant-num"
        raise _Usage(f"{missing} is missing: give both polynomials of the plant")
    plant = DiscreteTF(_list(args.plant_num, "--plant-num"), _list(args.plant_den, "--plant-den"),
                       _count(args.plant_delay, "--plant-delay", 0), "plant")
    radius = float(np.max(np.abs(np.roots(plant.den)))) if len(plant.den) > 1 else 0.0
    if radius >= 1.0:
        raise _Usage(f"--plant-den {args.plant_den}: the plant is not asymptotically stable (pole "
                     f"radius {radius:.6g} >= 1); the identifier assumes a stable plant (thesis eq. 3.1)")
    return plant


def _generated_input(args: argparse.Namespace, ts: float, omega: list[float], n: int) -> np.ndarray:
    amp = 1.0 if args.amplitude is None else _number(args.amplitude, "--amplitude")
    t = np.arange(n)
    if args.input == "sines":
        dc = 1.0 if args.dc is None else _number(args.dc, "--dc")
        return dc + amp * np.sum([np.sin(w * ts * t) for w in omega[1:]], axis=0)
    dc = 0.0 if args.dc is None else _number(args.dc, "--dc")
    seed = _count(args.seed, "--seed", 0)
    return dc + amp * np.random.default_rng(seed).random(n)


def _logged(path: str, limit: int | None) -> tuple[np.ndarray, np.ndarray, float]:
    from services.offline.runs import loop_arrays

    p = Path(path)
    if not p.is_file():
        raise _Usage(f"--mcap {path}: no such file")
    try:
        a = loop_arrays(p)
    except Exception as exc:  # a damaged or foreign file: say so, no traceback
        raise _Usage(f"--mcap {path}: cannot read it as an adaptlab log ({exc})") from None
    if "y" not in a or ("u" not in a and "u_applied" not in a):
        raise _Usage(f"--mcap {path}: the log has no plant/y and no u of a loop")
    u = a["u_applied"] if "u_applied" in a else a["u"]
    if "u" in a:  # the applied u where logged, else the owner's
        u = np.where(np.isfinite(u), u, a["u"])
    y, t = a["y"], a["t"]
    if limit is not None:
        u, y, t = u[:limit], y[:limit], t[:limit]
    bad = ~(np.isfinite(u) & np.isfinite(y))
    if bad.any():
        raise _Usage(f"--mcap {path}: u or y is missing at {int(bad.sum())} of {u.size} ticks "
                     f"(first at tick {int(np.argmax(bad))}); the identifier needs every sample")
    if u.size < 2:
        raise _Usage(f"--mcap {path}: only {u.size} samples")
    dt = np.diff(t)
    ts = float(np.median(dt)) if dt.size and np.all(np.isfinite(dt)) else math.nan
    return u, y, ts


def _check_rich(u: np.ndarray) -> None:
    lo, hi = float(np.min(u)), float(np.max(u))
    if hi - lo <= 1e-12 * max(1.0, abs(hi), abs(lo)):
        raise _Usage(f"the input is constant (u = {lo:.6g} at all {u.size} samples): it is rich only "
                     f"at omega = 0, not in the bands k >= 1 (thesis Definition 3.1), so A(k), B(k) "
                     f"cannot be identified there; use --input sines or a nonzero --amplitude")


def _last_at_least(err: np.ndarray, x: float) -> int | None:
    idx = np.nonzero(err >= x)[0]
    if idx.size == 0:
        return -1
    return None if idx[-1] == err.size - 1 else int(idx[-1])


def identify(args: argparse.Namespace) -> dict[str, Any]:
    """The result object the flags describe; _Usage/ValueError on bad input."""
    from scipy.signal import lfilter

    from services.algorithms.identification.frequency import FrequencyIdentifier, response_matrix

    omega = _list(args.omega, "--omega")
    gamma: Any = _list(args.gamma, "--gamma")
    gamma = gamma[0] if len(gamma) == 1 else gamma
    mu = _number(args.mu, "--mu")
    plant = _plant(args)
    if args.mcap is not None:
        if args.input is not None:
            raise _Usage("--input and --mcap exclude each other: the log's u is the input")
        limit = None if args.samples is None else _count(args.samples, "--samples", 1)
        u, y, log_ts = _logged(args.mcap, limit)
        ts = log_ts if args.ts is None else _number(args.ts, "--ts")
        if not math.isfinite(ts):
            raise _Usage(f"--mcap {args.mcap}: no sample time in the log; give --ts")
    else:
        if args.ts is None:
            raise _Usage("--ts is required (or --mcap RUN.mcap)")
        if plant is None:
            raise _Usage("--plant-num and --plant-den are required (or --mcap RUN.mcap)")
        if args.input is None:
            raise _Usage("--input sines|uniform is required (or --mcap RUN.mcap)")
        if args.samples is None:
            raise _Usage("--samples N is required")
        ts = _number(args.ts, "--ts")
        n = _count(args.samples, "--samples", 1)
        FrequencyIdentifier(ts, omega, gamma, mu)  # bad ts, omega, gamma, mu: before the input's flags
        u = _generated_input(args, ts, omega, n)
        y = lfilter(plant.num_with_delay(), plant.den, u)  # from rest: u = y = 0 before t = 0
    ident = FrequencyIdentifier(ts, omega, gamma, mu)
    _check_rich(u)
    # a logged run did not start from rest: let the windows fill with its samples first
    s = ident.initial_state(at_rest=args.mcap is None)
    n = u.size
    cs, ds = np.empty((n, ident.n_bands)), np.empty((n, ident.n_bands))
    for i in range(n):
        s = ident.advance(s, u[i], y[i])
        cs[i], ds[i] = s.c, s.d
    m = response_matrix(ident.filters.weights, ident.filters.theta)
    a_hist = m[:, 0, 0] * cs + m[:, 0, 1] * ds
    b_hist = m[:, 1, 0] * cs + m[:, 1, 1] * ds
    g_true = None if plant is None else plant.response(ident.filters.theta)
    return {**_bands(ident.filters.omega, a_hist, b_hist, g_true),
            "_meta": {"samples": n, "updates": s.updates, "ts": ts}}


def _bands(omega: Any, a_hist: np.ndarray, b_hist: np.ndarray, g_true: np.ndarray | None
           ) -> dict[str, Any]:
    """Each band's final and second-half mean estimate beside the truth, and when the worst
    band last erred by 1 % and 5 %."""
    half = a_hist.shape[0] // 2
    bands = []
    for k in range(a_hist.shape[1]):
        bands.append({
            "k": k, "omega": omega[k], "A": float(a_hist[-1, k]),
            "B": float(b_hist[-1, k]) + 0.0,
            "A_true": None if g_true is None else float(g_true[k].real),
            "B_true": None if g_true is None else float(g_true[k].imag) + 0.0,
            "A_avg": float(a_hist[half:, k].mean()), "B_avg": float(b_hist[half:, k].mean()) + 0.0})
    conv: dict[str, int | None] = {"converged_1pct": None, "converged_5pct": None}
    if g_true is not None:
        # a band where the true response is 0 has no relative error: its absolute one counts
        scale = np.where(np.abs(g_true) > 0.0, np.abs(g_true), 1.0)
        err = np.max(np.abs(a_hist + 1j * b_hist - g_true) / scale, axis=1)
        conv = {"converged_1pct": _last_at_least(err, 0.01), "converged_5pct": _last_at_least(err, 0.05)}
    return {"bands": bands, **conv}


def format_table(res: dict[str, Any]) -> str:
    heads = ("k", "ω_k rad/s", "A", "B", "A_true", "B_true", "A_avg", "B_avg")
    rows = []
    for b in res["bands"]:
        rows.append([str(b["k"])] + ["-" if b[f] is None else f"{b[f]:.6f}" for f in
                                     ("omega", "A", "B", "A_true", "B_true", "A_avg", "B_avg")])
    width = [max(len(h), *(len(r[i]) for r in rows)) for i, h in enumerate(heads)]
    fmt = "  ".join(f"{{:>{w}}}" for w in width)
    meta = res["_meta"]
    lines = [f"frequency-response identification (thesis eqs. 3.5, 3.21-3.24): {meta['samples']} "
             f"samples at Ts = {meta['ts']:g} s, {meta['updates']} updates",
             fmt.format(*heads), *(fmt.format(*r) for r in rows)]
    if res["bands"][0]["A_true"] is not None:
        for key, pct in (("converged_1pct", "1 %"), ("converged_5pct", "5 %")):
            v = res[key]
            lines.append(f"within {pct} of the true response: " + (
                "not at the end of the run" if v is None else f"from sample {v + 1} on"))
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    """``adaptlab identify ...`` (services/cli.py hands it the words after ``identify``)."""
    ap = _parser()
    args = ap.parse_args(argv)  # argparse's errors: "adaptlab identify: error: ...", exit 2
    try:
        res = identify(args)
    except ValueError as exc:
        print(f"adaptlab identify: error: {exc}", file=sys.stderr)
        return 2
    if args.json:
        print(json.dumps({k: v for k, v in res.items() if not k.startswith("_")}))
    else:
        print(format_table(res))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
