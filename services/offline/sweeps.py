"""Parameter sweeps of the MRAC experiments (paper section IV, "overshoot under 20% for bm 0.3b-4b").

``bm_sweep(exp, ratios)`` runs ``simulate`` once per ``b_m = ratio * b`` (b of the experiment's
first-order plant) and reports, per run, the overshoot of ``y`` and ``y_m`` after every reference
step relative to the signal's *own* steady value (the model's DC gain ``b_m/a_m`` need not be 1,
so overshoot past the reference would be meaningless), the IAE of ``e = y - y_m``, and the final
θ against the perfect-following values ``(b_m/b, (a_m - a)/b)``.

CLI: ``adaptlab sweep EXP.toml --ratios 0.3,0.5,1,1.5,2,3,4 [--plot FIG.png]``; with ``--vary``
the general sweep over any field (services/offline/sweep_exec.py, docs/sweeps.md).
"""

from __future__ import annotations

import argparse
import math
import sys
from collections.abc import Sequence
from dataclasses import replace
from typing import Any

import numpy as np

from services.algorithms.controllers.mrac import MracParams, continuous_ideal, discrete_ideal
from services.algorithms.registry import build_plant
from services.core.experiment import Experiment, ExperimentError, load
from services.offline.metrics import finite_max, iae, step_overshoots, step_windows
from services.offline.simulate import SimResult, simulate

DEFAULT_RATIOS = (0.3, 0.5, 1.0, 1.5, 2.0, 3.0, 4.0)


def own_overshoots(x: np.ndarray, r: np.ndarray) -> list[float]:
    """Overshoot [%] of ``x`` past its own settled value after every step of ``r``, the start
    counting as a step from 0 (the loop starts at rest); nan where ``x`` did not move."""
    t = np.arange(len(x), dtype=float)
    return [s["overshoot_pct"] for s in step_overshoots(t, x, r, initial_from=0.0)]


def sign_changes(x: np.ndarray, rel_floor: float = 0.01) -> int:
    """Sign changes of ``x``, ignoring samples below ``rel_floor`` of max |x| (ringing count)."""
    x = np.asarray(x, dtype=float)
    x = x[np.isfinite(x)]
    if not x.size:
        return 0
    big = x[np.abs(x) > rel_floor * float(np.max(np.abs(x)))]
    return int(np.sum(np.diff(np.sign(big)) != 0))


def plant_ab(exp: Experiment) -> tuple[float, float]:
    """Nominal (a, b) of the experiment's first-order plant."""
    p = build_plant(exp.plant_model, exp.ts, exp.plant_params).params()
    if "a" not in p or "b" not in p:
        raise ValueError(f"{exp.path}: sweeps need a first-order plant with a and b, "
                         f"got model {exp.plant_model!r}")
    return float(p["a"]), float(p["b"])


def with_controller_params(exp: Experiment, **changes: Any) -> Experiment:
    """A copy of ``exp`` whose owner controller has ``changes`` applied to its params."""
    ctrls = tuple(replace(c, params={**c.params, **changes}) if c.name == exp.owner else c
                  for c in exp.controllers)
    return replace(exp, controllers=ctrls)


def metrics(exp: Experiment, res: SimResult | None = None, late_steps: int = 2) -> dict[str, float]:
    """Tracking and adaptation metrics of one run (simulated here unless ``res`` is given).

    ``os_y_pct``: max overshoot of y over all steps (includes the adaptation transient);
    ``os_y_late_pct``: max over the last ``late_steps`` steps (after adaptation);
    ``os_ym_pct``: max overshoot of the model output; ``iae``: ∫|y - y_m| dt [V s];
    ``e_sign_changes``: ringing of e in the first step window; ``theta1_max``, ``u_max`` (peak |u|);
    θ finals and the continuous and exact-discrete ideal values.
    """
    if res is None:
        res = simulate(exp)
    a, b = plant_ab(exp)
    params = MracParams(ts=exp.ts, **{k: v for k, v in exp.controller.params.items()
                                      if k in ("am", "bm")})
    th1_c, th2_c = continuous_ideal(a, b, params.am, params.bm)
    th1_d, th2_d = discrete_ideal(a, b, params)
    ym = res.outputs["ym"]
    os_y = own_overshoots(res.y, res.r)
    wins = step_windows(res.r, initial_from=0.0)
    first = slice(*wins[0][:2]) if wins else slice(None)
    return {
        "am": params.am, "bm": params.bm, "bm_over_b": params.bm / b,
        "iae": iae(res.t, res.y, ym),
        "os_y_pct": finite_max(os_y),
        "os_y_late_pct": finite_max(os_y[-late_steps:]),
        "os_ym_pct": finite_max(own_overshoots(ym, res.r)),
        "e_sign_changes": sign_changes(res.outputs["e"][first]),
        "theta1_max": float(np.max(res.outputs["theta1"])), "u_max": float(np.max(np.abs(res.u))),
        "theta1": float(res.outputs["theta1"][-1]), "theta1_ideal": th1_c,
        "theta2": float(res.outputs["theta2"][-1]), "theta2_ideal": th2_c,
        "theta1_ideal_discrete": th1_d, "theta2_ideal_discrete": th2_d,
    }


def bm_sweep(base_exp: Experiment, ratios: Sequence[float] = DEFAULT_RATIOS) -> list[dict[str, float]]:
    """One ``metrics`` row per ``b_m = ratio * b`` (b: the plant's nominal gain)."""
    _, b = plant_ab(base_exp)
    return [metrics(with_controller_params(base_exp, bm=float(q) * b)) for q in ratios]


_COLS = (("bm_over_b", "bm/b", "{:5.2f}"), ("bm", "bm", "{:6.3f}"), ("iae", "IAE", "{:7.3f}"),
         ("os_y_pct", "OS y %", "{:7.1f}"), ("os_y_late_pct", "OS y late %", "{:11.1f}"),
         ("os_ym_pct", "OS ym %", "{:7.1f}"), ("theta1", "θ1", "{:7.3f}"),
         ("theta1_ideal", "θ1*", "{:7.3f}"), ("theta2", "θ2", "{:7.3f}"),
         ("theta2_ideal", "θ2*", "{:7.3f}"))


def format_table(rows: Sequence[dict[str, float]], markdown: bool = False) -> str:
    heads = [h for _, h, _ in _COLS]
    cells = [[f.format(row[k]).strip() for k, _, f in _COLS] for row in rows]
    if markdown:
        lines = ["| " + " | ".join(heads) + " |", "|" + "---:|" * len(heads)]
        lines += ["| " + " | ".join(c) + " |" for c in cells]
        return "\n".join(lines)
    widths = [max(len(h), *(len(c[i]) for c in cells)) for i, h in enumerate(heads)]
    fmt = "  ".join(f"{{:>{w}}}" for w in widths)
    return "\n".join([fmt.format(*heads)] + [fmt.format(*c) for c in cells])


def plot_sweep(rows: Sequence[dict[str, float]], out_png: str, limit_pct: float = 20.0,
               title: str | None = None,
               extra: dict[str, Sequence[dict[str, float]]] | None = None) -> None:
    """Overshoot vs b_m/b; ``extra`` adds the all-steps overshoot of other sweeps by label."""
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    q = [r["bm_over_b"] for r in rows]
    fig = Figure(figsize=(6.0, 3.6))
    FigureCanvasAgg(fig)
    ax = fig.add_subplot()
    ax.plot(q, [r["os_y_pct"] for r in rows], "o-", label="y, all steps (adaptation transient)")
    ax.plot(q, [r["os_y_late_pct"] for r in rows], "s--", label="y, last steps (adapted)")
    ax.plot(q, [r["os_ym_pct"] for r in rows], "^:", label="$y_m$")
    for label, other in (extra or {}).items():
        ax.plot([r["bm_over_b"] for r in other], [r["os_y_pct"] for r in other], "x-", lw=0.8,
                label=label)
    ax.axhline(limit_pct, color="k", lw=0.8, ls="--", label=f"{limit_pct:g}% (paper)")
    ax.set_xscale("log")
    ax.set_xticks(q, [f"{v:g}" for v in q])
    ax.set_xlabel("$b_m / b$")
    ax.set_ylabel("overshoot past own steady value [%]")
    ax.set_title(title or "overshoot vs $b_m/b$")
    ax.grid(True, alpha=0.3)
    ax.legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(out_png, dpi=80)


EPILOG = """\
any field, on every core (docs/sweeps.md):
  adaptlab sweep experiments/mrac_demo.toml --vary controller.mrac.gamma=log:0.1:1e4:40 \\
      --vary reference.signal.0.high=list:1,2,4 --out runs/gamma.csv
  adaptlab sweep experiments/mrac_demo.toml --vary plant.b=normal:1.01:0.1 --samples 500 \\
      --seed 7 --out runs/mc.csv --workers 2
  adaptlab sweep ... --dask tcp://HOST:8786        the same runs on a Dask cluster
  adaptlab plot runs/gamma.csv -o gamma.png        maps and curves of the table

  FIELD: plant.b, controller.NAME.PARAM, reference.signal.0.high, loop.ts, ... (as --set)
  SPEC: lin:A:B:N  log:A:B:N  range:A:B[:STEP]  list:V1,V2,...       (grids)
        uniform:A:B  loguniform:A:B  normal:MU:SIGMA  lognormal:MU:SIGMA  (one draw per sample)
  Ctrl-C keeps the rows done; the same command again resumes. Exit 2: a bad field, spec or
  experiment, named; a run that raises is a row with its error.

the paper's table (section IV), without --vary:
  adaptlab sweep experiments/mrac_bm_1p5b.toml --ratios 0.3,0.5,1,2,4 [--plot FIG.png]
"""


def main(argv: Sequence[str] | None = None) -> int:
    import os

    from services.offline.sweep_run import DEFAULT_BOUND, METRICS

    p = argparse.ArgumentParser(prog="adaptlab sweep", epilog=EPILOG,
                                description="Sweeps and Monte Carlo runs of an experiment in "
                                            "simulate mode, one row of metrics per run.",
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("experiment", help="base experiment TOML")
    p.add_argument("--vary", action="append", metavar="FIELD=SPEC",
                   help="a field and its grid or distribution; repeatable (see below)")
    p.add_argument("--samples", type=int, default=1, help="Monte Carlo samples per grid point "
                   "(draws: one per sample; default %(default)s)")
    p.add_argument("--seed", type=int, default=0, help="seed of the draws (default %(default)s)")
    p.add_argument("--out", metavar="SWEEP.csv", help="the result table (with --vary)")
    p.add_argument("--metric", metavar="M,M,...",
                   help=f"print these columns' summary ({', '.join(METRICS)}, final.FIELD; "
                        "overshoot, rise, settling for short)")
    p.add_argument("--bound", type=float, default=DEFAULT_BOUND,
                   help="|y| or |u| beyond this, or non-finite: diverged, the run stops "
                        "(default %(default)g)")
    p.add_argument("--workers", type=int, default=os.cpu_count() or 1,
                   help="local worker processes (default: the cores, %(default)s; 1 = this process)")
    p.add_argument("--dask", metavar="tcp://HOST:8786", help="run on this Dask scheduler instead")
    p.add_argument("--chunk", type=int, help="runs per task (default: about 0.25 s of work, "
                   "and at least 4 tasks per worker)")
    p.add_argument("--quiet", action="store_true", help="no progress bar")
    p.add_argument("--twin", action="store_true", help="run an emulated chip's program (arith "
                   "c31, hc11) on its float64 twin, as adaptlab compare does")
    p.add_argument("--ratios", help="the paper's bm/b table instead: comma-separated bm/b "
                   f"values (default {','.join(f'{q:g}' for q in DEFAULT_RATIOS)})")
    p.add_argument("--plot", metavar="FIG.png", help="with --ratios: plot overshoot vs bm/b")
    p.add_argument("--set", action="append", metavar="KEY=VALUE",
                   help="override a field of the base experiment (as for simulate); repeatable")
    p.add_argument("--markdown", action="store_true", help="with --ratios: a Markdown table")
    args = p.parse_args(argv)
    from services.cliutil import parse_assignments
    base = parse_assignments(args.set or [], "--set")
    if args.vary:
        return _general(args, base)
    if args.out or args.samples != 1:
        print("adaptlab sweep: --out and --samples go with --vary FIELD=SPEC", file=sys.stderr)
        return 2
    return _ratios(args, base)


def _general(args: argparse.Namespace, base: dict[str, Any]) -> int:
    from pathlib import Path

    from services.offline.sweep_exec import run_sweep
    from services.offline.sweep_space import Space, SpaceError, parse_axis
    from services.offline.sweep_table import TableError

    if not args.out:
        print("adaptlab sweep: --out SWEEP.csv is needed with --vary", file=sys.stderr)
        return 2
    _stop_on_signals()
    if args.workers < 1 or (args.chunk is not None and args.chunk < 1):
        print("adaptlab sweep: --workers and --chunk must be positive", file=sys.stderr)
        return 2
    try:
        space = Space(tuple(parse_axis(v) for v in args.vary), args.samples, args.seed)
        wanted = _metric_names(args.metric, space.fields) if args.metric else []
        res = run_sweep(args.experiment, space, Path(args.out), base=base, bound=args.bound,
                        workers=args.workers, dask=args.dask, chunk=args.chunk,
                        progress=not args.quiet, twin=args.twin)
    except (SpaceError, TableError, ExperimentError, ValueError) as exc:
        print(f"adaptlab sweep: {exc}", file=sys.stderr)
        return 2
    where = f"Dask at {args.dask}" if args.dask else f"{res.workers} local worker(s)"
    rate = res.ran / res.seconds if res.seconds > 0 else math.inf
    print(f"{res.ran} runs in {res.seconds:.1f} s ({rate:.1f} runs/s) on {where}: "
          f"{res.diverged} diverged, {res.errors} raised; {res.done} of {res.runs} in {args.out}",
          file=sys.stderr)
    if res.first_error:
        print(f"first error: {res.first_error}", file=sys.stderr)
    if res.interrupted:
        print(f"interrupted: {res.runs - res.done} runs to go; the same command resumes",
              file=sys.stderr)
        return 130
    if wanted:
        return _print_metrics(Path(args.out), wanted)
    return 0


METRIC_ALIASES = {"overshoot": "overshoot_pct", "overshoot_last": "overshoot_last_pct",
                  "rise": "rise_s", "settling": "settling_s"}


def _metric_names(text: str, fields: Sequence[str]) -> list[str]:
    """--metric's columns, checked before any run (a typo must not cost a sweep); the short
    names overshoot, rise, settling stand for their columns. final.* is checked after the run,
    when the controller's outputs are known."""
    from services.offline.sweep_run import METRICS

    names = [METRIC_ALIASES.get(m.strip(), m.strip()) for m in text.split(",") if m.strip()]
    known = ("run", "sample", *fields, *METRICS)
    bad = [m for m in names if m not in known and not (m.startswith("final.") and len(m) > 6)]
    if bad or not names:
        raise ValueError(f"--metric: no column {', '.join(bad) or repr(text)}; one of "
                         f"{', '.join(METRICS)}, final.OUTPUT or a varied field (short names: "
                         f"{', '.join(METRIC_ALIASES)})")
    return names


def _stop_on_signals() -> None:
    """Ctrl-C and SIGTERM stop the sweep, keeping its rows. Set explicitly: a process started in
    the background of a non-interactive shell inherits SIGINT ignored, and Python keeps it so."""
    import signal

    def stop(signum: int, frame: Any) -> None:
        raise KeyboardInterrupt

    signal.signal(signal.SIGINT, stop)
    signal.signal(signal.SIGTERM, stop)


def _print_metrics(out: Any, wanted: list[str]) -> int:
    from services.offline.sweep_table import read_rows

    rows = read_rows(out)
    missing = [m for m in wanted if rows and m not in rows[0]]
    if missing:
        print(f"adaptlab sweep: --metric: no column {', '.join(missing)} (have "
              f"{', '.join(rows[0])})", file=sys.stderr)
        return 2
    for m in wanted:
        vals = np.array([r[m] for r in rows if isinstance(r[m], int | float)], dtype=float)
        fin = vals[np.isfinite(vals)]
        print(f"{m:>20}: " + (f"min {fin.min():.6g}  median {np.median(fin):.6g}  max {fin.max():.6g}"
                              if fin.size else "no finite value") + f"  ({fin.size} of {len(rows)})")
    return 0


def _ratios(args: argparse.Namespace, base: dict[str, Any]) -> int:
    ratios_text = args.ratios or ",".join(f"{q:g}" for q in DEFAULT_RATIOS)
    try:
        ratios = [float(v) for v in ratios_text.split(",") if v.strip()]
    except ValueError:
        print(f"--ratios: expected comma-separated numbers, got {ratios_text!r}", file=sys.stderr)
        return 2
    if not ratios or not all(math.isfinite(q) and q > 0 for q in ratios):
        print(f"--ratios: expected positive numbers, got {ratios_text!r}", file=sys.stderr)
        return 2
    try:
        exp = load(args.experiment, base)
        rows = bm_sweep(exp, ratios)
    except (ExperimentError, ValueError) as exc:
        print(exc, file=sys.stderr)
        return 2
    print(format_table(rows, markdown=args.markdown))
    if args.plot:
        plot_sweep(rows, args.plot, title=f"overshoot vs $b_m/b$ ({exp.path.name})")
        print(f"wrote {args.plot}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
