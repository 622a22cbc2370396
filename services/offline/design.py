"""``adaptlab design KIND``: controller design from the command line; KIND = ``lagrange`` for now.

``adaptlab design lagrange`` prints the Lagrange interpolation design of thesis section 2.3.4.1
(services/algorithms/design/lagrange.py, docs/lagrange.md): a table like the one of section 2.3.5
(k, ω, plant response A + jB, controller response C + jD, coefficients c, d) and the closed-loop
stability verdict, or with ``--json`` one JSON object. Bad input: a message naming the value and
the rule on stderr, exit 2. An unstable design is a result, not an error: exit 0, the verdict says
so (and an experiment with it is refused at load unless it sets ``allow_unstable``).
"""

from __future__ import annotations

import argparse
import sys
from typing import Any

from services.algorithms.design.lagrange import (
    CONVENTIONS,
    DEFAULT_GAIN_FLOOR,
    LagrangeDesign,
    design_from_params,
)

EPILOG = """\
example (thesis section 2.3.5: FOPDT K_p = 1, T_p = 2 s, tau = 1 s with ZOH at Ts = 0.25 s):
  adaptlab design lagrange --ts 0.25 --omega 0,5.0265,10.0531 \\
      --plant-num 0.1175 --plant-den 1,-0.8825 --plant-delay 5 \\
      --desired-num 0.1106 --desired-den 1,-0.7788 --desired-delay 5
add --convention thesis --mu 0.99 to get the thesis's printed table (its sign of eq. 2.53);
the default, first principles with mu = 1, interpolates G_o/G_p exactly (docs/lagrange.md).

Polynomials are comma-separated coefficients of q^-1, leading coefficient first:
G_p = q^-N (b0 + b1 q^-1 + ...)/(a0 + a1 q^-1 + ...). A list that starts with a minus sign
needs '=' so it is not taken for an option: --plant-num=-0.5,0.2."""


class _Usage(ValueError):
    pass


def add_args(p: argparse.ArgumentParser) -> None:
    """Add the design kinds (subparsers) to the ``design`` parser."""
    sub = p.add_subparsers(dest="kind", required=True, metavar="KIND")
    q = sub.add_parser(
        "lagrange", help="Lagrange interpolation controller (thesis ch. II)",
        description="Design the Lagrange interpolation controller u = G_c(q) e that makes "
                    "G_p G_c/(1 + G_p G_c) = G_d at the frequencies of --omega (thesis eqs. "
                    "2.15-2.55) and check the closed loop's stability (Corollary 2.1).",
        epilog=EPILOG, formatter_class=argparse.RawDescriptionHelpFormatter)
    q.add_argument("--ts", required=True, metavar="TS", help="sample time in s")
    q.add_argument("--omega", required=True, metavar="W0,W1,...",
                   help="design frequencies in rad/s: 0 first, increasing, below pi/TS")
    for who, what in (("plant", "plant G_p"), ("desired", "desired closed loop G_d")):
        q.add_argument(f"--{who}-num", required=True, metavar="B0,B1,...", help=f"{what} numerator")
        q.add_argument(f"--{who}-den", required=True, metavar="1,A1,...", help=f"{what} denominator")
        q.add_argument(f"--{who}-delay", default="0", metavar="N",
                       help=f"{what} delay in samples (default 0)")
    q.add_argument("--mu", default="1", metavar="MU",
                   help="filter radius in (0, 1], thesis Note 2.2 (default 1: exact interpolation)")
    q.add_argument("--convention", default="first-principles", choices=CONVENTIONS,
                   help="sign of the D term of eq. 2.53: first-principles (default) or thesis "
                        "(only to reproduce the table of section 2.3.5)")
    q.add_argument("--gain-floor", default=str(DEFAULT_GAIN_FLOOR), metavar="F",
                   help=f"refuse |G_p| or |1 - G_d| below F at a design frequency "
                        f"(default {DEFAULT_GAIN_FLOOR:g})")
    q.add_argument("--digits", type=int, default=3, metavar="D",
                   help="decimals in the table (default 3, as the thesis prints)")
    q.add_argument("--json", action="store_true", help="print one JSON object instead of the table")


def _number(text: str, flag: str) -> float:
    try:
        return float(text)
    except ValueError:
        raise _Usage(f"{flag} {text!r}: not a number") from None


def _list(text: str, flag: str) -> list[float]:
    items = [s.strip() for s in text.split(",")]
    if items == [""]:
        raise _Usage(f"{flag} is empty: give comma-separated numbers")
    if "" in items:
        raise _Usage(f"{flag} {text!r}: an empty item between commas")
    return [_number(s, flag) for s in items]


def _int(text: str, flag: str) -> int:
    try:
        return int(text)
    except ValueError:
        raise _Usage(f"{flag} {text!r}: must be a whole number of samples >= 0") from None


def design_from_args(args: argparse.Namespace) -> LagrangeDesign:
    """The design the flags describe; ValueError on bad input."""
    return design_from_params(
        ts=_number(args.ts, "--ts"), omega=_list(args.omega, "--omega"),
        plant_num=_list(args.plant_num, "--plant-num"), plant_den=_list(args.plant_den, "--plant-den"),
        plant_delay=_int(args.plant_delay, "--plant-delay"),
        desired_num=_list(args.desired_num, "--desired-num"),
        desired_den=_list(args.desired_den, "--desired-den"),
        desired_delay=_int(args.desired_delay, "--desired-delay"),
        mu=_number(args.mu, "--mu"), convention=args.convention,
        gain_floor=_number(args.gain_floor, "--gain-floor"))


def format_table(des: LagrangeDesign, digits: int = 3) -> str:
    """The section 2.3.5 table plus C + jD, the realized taps and the stability line."""
    dig = max(0, min(digits, 12))
    heads = ("k", "ω_k rad/s", "A(k)", "B(k)", "C(k)", "D(k)", "c(k)", "d(k)")
    rows: list[list[str]] = []
    for b in des.to_dict()["bands"]:
        rows.append([str(b["k"])] + [f"{b[key]:.{dig}f}" for key in
                                     ("omega", "A", "B", "C", "D", "c", "d")])
    width = [max(len(h), *(len(r[i]) for r in rows)) for i, h in enumerate(heads)]
    fmt = "  ".join(f"{{:>{w}}}" for w in width)
    lines = [
        f"Lagrange interpolation design: L + 1 = {des.L + 1} frequencies, N = {des.N} taps, "
        f"mu = {des.mu:g}, convention {des.convention}, Ts = {des.ts:g} s",
        "A + jB: plant response; C + jD = G_o/G_p: controller response; c, d: eq. 2.37 "
        "coefficients of the band filters (2.38)",
        fmt.format(*heads),
        *(fmt.format(*r) for r in rows),
        "G_c(q) = " + " ".join(f"{'+' if g >= 0 else '-'} {abs(g):.6g} q^-{i}" if i else f"{g:.6g}"
                              for i, g in enumerate(des.controller_num)),
        f"sigma = min |G_p| over omega = {des.sigma:.6g}",
    ]
    if des.mu < 1.0:
        lines.append(f"mu < 1: realized G_c(q) = G^I(q/mu) misses C + jD by at most "
                     f"{des.mu_error_bound:.3g} at each omega_k")
    verdict = "stable" if des.stable else "UNSTABLE (thesis Corollary 2.1: add design frequencies)"
    lines.append(f"closed loop: {verdict}, max pole radius {des.max_pole_radius:.6f}")
    return "\n".join(lines)


def run(args: argparse.Namespace) -> int:
    """``adaptlab design KIND ...``: 0 on a design (stable or not), 2 on bad input."""
    try:
        if args.kind != "lagrange":
            raise _Usage(f"unknown design kind {args.kind!r}; known: lagrange")
        des = design_from_args(args)
    except ValueError as exc:
        print(f"adaptlab design: error: {exc}", file=sys.stderr)
        return 2
    print(des.to_json() if args.json else format_table(des, args.digits))
    return 0


def main(argv: list[str] | None = None) -> int:
    """``adaptlab design ...`` (services/cli.py hands it the words after ``design``)."""
    ap = argparse.ArgumentParser(prog="adaptlab design", description="controller design")
    add_args(ap)
    args: Any = ap.parse_args(argv)
    return run(args)


if __name__ == "__main__":
    raise SystemExit(main())
