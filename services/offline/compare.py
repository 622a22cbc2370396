"""``adaptlab compare EXP.toml``: an emulated-chip path next to the same program in float64.

The experiment names the emulated path (``arith = "c31"`` ...); its twin is the same program,
same constants and units, in IEEE double (the registry's twin). Both run the one-process simulation of
the same loop, so the printed differences (max and RMS of u and of the adapted parameters)
are what the chip's arithmetic alone changes.

An experiment whose ``[precomp]`` runs ``arith = "hc11"`` compares the precompensator instead
(its twin: the 68HC11 program in float64, same converters), with the experiment's
controller in both runs: rows ``rf`` and ``bhat`` (the precompensator's) and ``u``.
"""

from __future__ import annotations

import argparse
from collections.abc import Callable
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

from services.algorithms.registry import PRECOMPS, controller_twin, emulated_paths, precomp_twin
from services.core.experiment import Experiment
from services.offline.simulate import SimResult, simulate

if TYPE_CHECKING:
    from matplotlib.figure import Figure

COMPARED = ("u", "theta1", "theta2", "ym", "bhat", "rf")
PRECOMP_COMPARED = ("rf", "bhat", "u")  # rf and bhat are the precompensator's (precomp.<field>)


def emulated(exp: Experiment) -> tuple[str, str]:
    """What ``compare`` compares: ("precomp", arith) or ("controller", arith)."""
    pspec = exp.precomp_on
    if pspec is not None and PRECOMPS[pspec.arith].twin is not None:
        return "precomp", pspec.arith
    return "controller", exp.controller.arith


def twin_of(exp: Experiment) -> dict[str, Any]:
    """``simulate``'s keyword that runs the experiment's emulated path on its float64 twin."""
    what, arith = emulated(exp)
    if what == "precomp":
        pspec = exp.precomp_on
        assert pspec is not None
        return {"precomp": precomp_twin(arith, pspec.params, exp.ts)}
    spec = exp.controller
    twin = controller_twin(spec.algorithm, spec.arith, exp.ts, spec.params)
    if twin is None:
        have = ", ".join(emulated_paths())
        raise ValueError(f"{exp.path}: controller {spec.name!r} runs {spec.algorithm}/"
                         f"{spec.arith}; a float64 twin needs an emulated path ({have})")
    return {"controller": twin}


def compare(exp: Experiment, progress: Callable[[int, int], None] | None = None
            ) -> tuple[SimResult, SimResult, dict[str, dict[str, float]]]:
    twin = twin_of(exp)
    emu = simulate(exp, progress=progress)
    ref = simulate(exp, progress=progress, **twin)
    compared, prefix = (PRECOMP_COMPARED, "precomp.") if "precomp" in twin else (COMPARED, "")
    stats = {}
    for f in compared:
        a = emu.u if f == "u" else emu.outputs.get(prefix + f)
        b = ref.u if f == "u" else ref.outputs.get(prefix + f)
        if a is None or b is None:
            continue
        d = np.asarray(a, dtype=float) - np.asarray(b, dtype=float)
        stats[f] = {"max_abs": float(np.max(np.abs(d))), "rms": float(np.sqrt(np.mean(d * d))),
                    "scale": float(np.max(np.abs(b))) or 1.0}
    return emu, ref, stats


def plot(emu: SimResult, ref: SimResult, arith: str, out: Path, title: str) -> Figure:
    """The three panels (y, u, the parameters' difference) written to ``out``; returns the
    figure (the tests read what it plots)."""
    from matplotlib.figure import Figure

    fig = Figure(figsize=(9, 8), layout="constrained")
    fig.suptitle(title)
    axes = fig.subplots(3, 1, sharex=True)
    axes[0].plot(ref.t, ref.y, label="y, float64")
    axes[0].plot(emu.t, emu.y, "--", label=f"y, {arith}")
    axes[0].set_ylabel("output [V]")
    axes[1].plot(ref.t, ref.u, label="u, float64")
    axes[1].plot(emu.t, emu.u, "--", label=f"u, {arith}")
    axes[1].set_ylabel("control [V]")
    for f in ("theta1", "theta2", "precomp.bhat"):
        if f in emu.outputs:
            d = emu.outputs[f] - ref.outputs[f]
            axes[2].plot(emu.t, d, label=f"{f.removeprefix('precomp.')}: {arith} − float64")
    axes[2].set_ylabel("parameter difference [-]")
    axes[2].set_xlabel("time t [s]")
    for ax in axes:
        ax.grid(True, alpha=0.3)
        ax.legend(loc="best", fontsize="small")
    out.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(out, dpi=100)
    return fig


def main(exp: Experiment, args: argparse.Namespace) -> int:
    from services.cliutil import progress_printer

    emu, ref, stats = compare(exp, progress_printer("compare"))
    what, arith = emulated(exp)
    pspec = exp.precomp_on
    name = f"precomp {pspec.name}" if what == "precomp" and pspec else exp.controller.algorithm
    if getattr(args, "json", False):
        import json

        print(json.dumps({"experiment": str(exp.path), "what": what, "name": name, "arith": arith,
                          "ticks": exp.ticks, "stats": stats}))
        return 0
    print(f"\n{exp.path}: {name}, {arith} against the same program in float64"
          f" ({exp.ticks} ticks of {exp.ts} s)")
    print(f"  {'signal':<8} {'max |diff|':>12} {'RMS diff':>12} {'max |float64|':>14}")
    for f, s in stats.items():
        print(f"  {f:<8} {s['max_abs']:>12.4g} {s['rms']:>12.4g} {s['scale']:>14.4g}")
    prefix = "precomp." if what == "precomp" else ""
    for f in ("cycles", "utilization"):
        if prefix + f in emu.outputs:
            v = emu.outputs[prefix + f]
            unit = " of the sample period" if f == "utilization" else " per sample"
            print(f"  {f}: max {np.max(v):.4g}{unit}")
    if args.plot:
        plot(emu, ref, arith, Path(args.plot), f"{exp.path.stem}: {arith} vs float64")
        print(f"plot: {args.plot}")
    return 0
