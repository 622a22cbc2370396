"""Small commands: simulate, set/get of a running service's parameters, summary of a log."""

from __future__ import annotations

import argparse
import sys
from pathlib import Path
from typing import Any

from services.cliutil import progress_printer
from services.core.experiment import Experiment


def simulate_cmd(exp: Experiment, args: argparse.Namespace) -> int:
    from services.offline.simulate import simulate, simulate_to_mcap

    show = progress_printer("simulate")
    tmp = None
    if args.plot and not args.out:  # the plot is drawn from a log: write one beside the figure
        tmp = Path(args.plot).with_suffix(".mcap")
        args.out = str(tmp)
    if args.out:
        res = simulate_to_mcap(exp, Path(args.out), show)
    else:
        res = simulate(exp, None, show)
    print(f"simulate: done ({exp.ticks} ticks)", file=sys.stderr)
    ym = res.outputs.get("ym")
    if ym is not None:
        iae = float(abs(res.y - ym).sum() * exp.ts)
        print(f"IAE |y - y_m| = {iae:.6g} V·s")
    for f in ("theta1", "theta2", "bhat", "precomp.bhat"):
        if f in res.outputs:
            print(f"final {f} = {res.outputs[f][-1]:.6g}")
    if args.out:
        print(f"log: {args.out}")
        if args.plot:
            from services.offline.plot import plot_run
            plot_run(Path(args.out), Path(args.plot), title=exp.path.stem)
            print(f"plot: {args.plot}")
    return 0


def config_cmd(args: argparse.Namespace) -> int:
    """``get``/``set``: one reply per answering service, each on its own key; ``--json`` prints
    ``{key: reply}`` with the msgpack types kept (a value read can be written back)."""
    import json

    import zenoh

    from services.cliutil import parse_assignments
    from services.core import bus, codec
    from services.core.keys import Keys

    key = Keys(args.loop).config(args.service)
    payload = codec.encode(parse_assignments(args.assign, "set")) if args.command == "set" else None
    conf = bus.config_from_args(args)
    got: dict[str, Any] = {}
    status = 1
    with bus.session(conf, "adaptlab " + args.command, args.connect_timeout) as s:
        for reply in s.get(key, payload=payload, timeout=5.0, target=zenoh.QueryTarget.ALL):
            if reply.ok is not None:
                got[str(reply.ok.key_expr)] = codec.decode_any(reply.ok.payload.to_bytes())
                status = 0 if status != 2 else 2
                continue
            err = reply.err.payload.to_bytes()
            try:
                msg = codec.decode_any(err)
                print(f"adaptlab {args.command}: {msg.get('key', key)}: {msg.get('error')}",
                      file=sys.stderr)
            except codec.Reject:
                print(f"adaptlab {args.command}: {err!r}", file=sys.stderr)
            status = 2
    if getattr(args, "json", False):
        print(json.dumps(got, allow_nan=False))
    elif len(got) == 1 and "*" not in key:
        print(_fmt(next(iter(got.values()))))
    else:
        for k, v in got.items():
            print(f"{k}:\n{_fmt(v, '  ')}")
    if status == 1:
        print(f"adaptlab {args.command}: no service answered on {key}", file=sys.stderr)
    return status


def _fmt(d: dict[str, Any], indent: str = "") -> str:
    lines = []
    for k, v in d.items():
        if isinstance(v, dict):
            lines.append(f"{indent}{k}:")
            lines.append(_fmt(v, indent + "  "))
        else:
            lines.append(f"{indent}{k} = {v}")
    return "\n".join(lines)


def summary_cmd(path: Path, as_json: bool = False, bound: float | None = None,
                theta_bound: float | None = None) -> int:
    from services.offline.diverged import BOUND, THETA_BOUND
    from services.offline.summary import summarize

    s = summarize(path, None, BOUND if bound is None else bound,
                  THETA_BOUND if theta_bound is None else theta_bound)
    if as_json:
        import json

        print(json.dumps(s, allow_nan=False))
    else:
        print(format_summary(s))
    return 0


def _num(v: Any, unit: str = "") -> str:  # a forged timing field may be anything
    ok = isinstance(v, int | float) and not isinstance(v, bool)
    return f"{v:.4g}{unit}" if ok else "n/a" if v is None else repr(v)[:20]


def format_summary(s: dict[str, Any]) -> str:
    """The launcher's end-of-run summary, from ``services.offline.summary.summarize``."""
    num = _num

    root = f"adaptlab/{s.get('loop')}/"
    from services.offline.diverged import headline

    cut = s.get("truncated")
    lines = [f"log {cut['note']}"] if cut else []
    if s.get("diverged"):
        lines.insert(0, headline(s["diverged"]))
    lines += [f"loop {s.get('loop')}: {s.get('n_ticks')} ticks over {num(s.get('duration_s'), ' s')}",
             f"  IAE of y - y_m      {num(s.get('iae'), ' V·s')}",
             f"  overshoot y / y_m   {num(s.get('overshoot_y_pct'), ' %')} / "
             f"{num(s.get('overshoot_ym_pct'), ' %')}  (largest over {len(s.get('steps', []))} "
             "reference steps)",
             f"  settling y / y_m    {num(s.get('settling_y_s'), ' s')} / "
             f"{num(s.get('settling_ym_s'), ' s')}  (2 % of each move, longest)",
             f"  rise time y         {num(s.get('rise_y_s'), ' s')}  (10-90 % of each move, longest)",
             f"  ISE of y - y_m      {num(s.get('ise'), ' V²·s')}"]
    lines += _step_lines(s)
    return "\n".join(lines + _tail_lines(s, root))


def _step_lines(s: dict[str, Any]) -> list[str]:
    """Per reference step, the final values and the realtime figures."""
    num, lines = _num, []
    steps = s.get("steps", [])
    if steps:
        lines.append(f"  per reference step  {'t [s]':>8} {'r':>13} {'rise [s]':>9} {'settle [s]':>10} "
                     f"{'overshoot':>10} {'IAE':>9} {'ISE':>9}")
        lines += [f"  {'':<19} {num(st.get('t')):>8} {num(st.get('r_from')):>6}->{num(st.get('r_to')):<6} "
                  f"{num(st.get('rise_y_s')):>9} {num(st.get('settling_y_s')):>10} "
                  f"{num(st.get('overshoot_y_pct'), ' %'):>10} {num(st.get('iae')):>9} "
                  f"{num(st.get('ise')):>9}" for st in steps[:20]]
        if len(steps) > 20:
            lines.append(f"    ... {len(steps) - 20} more (--json lists them all)")
    final = s.get("final", {})
    if final:
        lines.append("  final               " + ", ".join(f"{k} = {num(v)}" for k, v in final.items()))
    tm = s.get("timing")
    if tm:
        lines.append(
            f"  realtime            {tm.get('overruns', 0)} overruns ({tm.get('skipped', 0)} periods "
            f"skipped), {tm.get('late', 0)} late u; lateness p50/p99/max "
            f"{num(tm.get('lateness_p50_us'))}/{num(tm.get('lateness_p99_us'))}/"
            f"{num(tm.get('lateness_max_us'))} µs; period jitter p50/p99/max "
            f"{num(tm.get('jitter_p50_us'))}/{num(tm.get('jitter_p99_us'))}/"
            f"{num(tm.get('jitter_max_us'))} µs")
    return lines


def _tail_lines(s: dict[str, Any], root: str) -> list[str]:
    """Handovers, plateaus, ignored messages, and the messages per topic."""
    num, lines = _num, []
    hand = s.get("handovers", [])
    if hand:
        lines.append(f"  handovers           {len(hand)} (tick, from -> to, why; ticks the old owner's "
                     "u was missing before it, ticks until the new owner's u)")
        lines += [f"    {h['k']:>8}  {h['from'] or '(none)'} -> {h['to'] or '(none: fallback)'}  "
                  f"{h['why']}; silent {num(h['silent'])}, held {num(h['held'])}"
                  for h in hand[:20]]
        if len(hand) > 20:
            lines.append(f"    ... {len(hand) - 20} more (--json lists them all)")
    if s.get("iae") is None and s.get("plateaus"):  # loops that track r itself (P, PI, precomp)
        lines.append("  steady-state error r - y per reference plateau:")
        lines += [f"    {p['t_start']:7.2f} .. {p['t_end']:7.2f} s  r = {p['r']:<8.4g} "
                  f"e_ss = {p['e_ss']:+.4f}" for p in s["plateaus"]]
    ignored = s.get("ignored", {})
    if ignored:
        lines.append(f"  ignored             {sum(sum(c.values()) for c in ignored.values())} messages "
                     "whose tick is no tick of the run (forged or repeated; not read):")
        lines += [f"    {key.removeprefix(root):<38} " + ", ".join(f"{n} {why}" for why, n in c.items())
                  for key, c in ignored.items()]
    gaps = s.get("gaps", {})
    lines.append(f"  {'topic':<40} {'messages':>9} {'missing':>8}")
    for key, n in s.get("counts", {}).items():
        miss = gaps.get(key, {}).get("missing", "")
        lines.append(f"  {key.removeprefix(root):<40} {n:>9} {miss!s:>8}")
    return lines

