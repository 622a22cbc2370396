"""The ``adaptlab`` command: services, launcher, simulation and log tools in one entry point."""

from __future__ import annotations

import argparse
import sys
from pathlib import Path
from typing import Any

from services.cliutil import parse_assignments
from services.core.errors import NotALog
from services.core.experiment import Experiment, ExperimentError, load

DESCRIPTION = """\
adaptlab: a distributed adaptive-control laboratory over Eclipse Zenoh.

Each service is its own process; `up` starts a router and all of them for one experiment file.
  adaptlab up experiments/mrac_demo.toml            run the loop, log to MCAP, print a summary
  adaptlab simulate experiments/mrac_demo.toml      the same step functions in one process
  adaptlab plot runs/demo.mcap -o demo.png          plant vs model, u and the adapted θ
Run `adaptlab COMMAND --help` for the options of each command."""


def load_experiment(args: argparse.Namespace) -> Experiment:
    return load(args.experiment, parse_assignments(args.set or [], "--set"))


def _exp_args(p: argparse.ArgumentParser) -> None:
    p.add_argument("experiment", metavar="EXP.toml", help="experiment file (see docs/experiments.md)")
    p.add_argument("--set", action="append", metavar="KEY=VALUE",
                   help="override a field of the experiment, e.g. --set loop.duration=5 "
                        "(dotted TOML path; repeatable)")


def _service_parser(sub: Any, name: str, helptext: str, add: Any) -> None:
    from services.core import bus

    p = sub.add_parser(name, help=helptext, description=helptext)
    _exp_args(p)
    bus.add_bus_flags(p)
    p.add_argument("-v", "--verbose", action="store_true", help="debug logging")
    add(p)


def build_parser() -> argparse.ArgumentParser:
    from services import launcher, router
    from services.controller import service as controller
    from services.logger import service as logger
    from services.plant import service as plant
    from services.precomp import service as precomp
    from services.reference import service as reference

    ap = argparse.ArgumentParser(prog="adaptlab", description=DESCRIPTION,
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    sub = ap.add_subparsers(dest="command", required=True, metavar="COMMAND")

    p = sub.add_parser("router", help="run the embedded Zenoh router")
    router.add_args(p)

    _service_parser(sub, "plant", "the plant emulator (the loop's timekeeper)", plant.add_args)
    _service_parser(sub, "reference", "the reference generator", reference.add_args)
    _service_parser(sub, "controller", "a controller (MRAC, ...)", controller.add_args)
    _service_parser(sub, "logger", "the MCAP logger", logger.add_args)
    _service_parser(sub, "precomp", "the adaptive static-gain precompensator (thesis ch. IV)",
                    precomp.add_args)

    p = sub.add_parser("up", help="start a router and every service; run the experiment",
                       description="Start the router (unless --router) and every service as child "
                                   "processes, show progress, stop all of them at the end or on "
                                   "Ctrl-C, and print a summary.")
    _exp_args(p)
    launcher.add_args(p)

    from services import secure
    p = sub.add_parser("certs", help="a lab CA and one certificate per service and the operator "
                                     "(secure mode, docs/deploy.md)",
                       description="Write a lab CA and an mTLS certificate per identity into DIR; "
                                   "with --experiment also the router's config with the access control.")
    secure.add_args(p)

    p = sub.add_parser("simulate", help="run the experiment in one process, no bus")
    _exp_args(p)
    p.add_argument("--out", metavar="RUN.mcap", help="write the same log the bus run would")
    p.add_argument("--plot", metavar="FIG.png", help="plot the run")

    p = sub.add_parser("compare", help="an emulated chip path (arith = c31 | hc11) against the same "
                                        "program in float64", description="Run the experiment's "
                       "emulated-arithmetic controller and its float64 twin side by side (no bus); "
                       "print max and RMS differences of u and of the adapted parameters.")
    _exp_args(p)
    p.add_argument("--json", action="store_true", help="print the differences as one JSON object")
    p.add_argument("--plot", metavar="FIG.png", help="plot both runs and their difference")

    for name, helptext in (("set", "change parameters of a running service"),
                           ("get", "read the parameters of a running service")):
        p = sub.add_parser(name, help=helptext, description=helptext +
                           ". SERVICE is plant, reference, controller/<name> or precomp/<name>.")
        p.add_argument("loop", help="loop name ([loop].name of the experiment)")
        p.add_argument("service", help="plant | reference | controller/<name> | precomp/<name>")
        if name == "set":
            p.add_argument("assign", nargs="+", metavar="KEY=VALUE")
        else:
            p.add_argument("--json", action="store_true",
                           help="print {key: parameters} as JSON (numbers stay numbers)")
        from services.core import bus
        bus.add_bus_flags(p)

    p = sub.add_parser("export", help="CSV of an MCAP log: one file per topic (--csv DIR) or one "
                                       "time-aligned table of a loop (--wide FILE.csv)")
    p.add_argument("mcap", metavar="RUN.mcap")
    g = p.add_mutually_exclusive_group(required=True)
    g.add_argument("--csv", metavar="DIR", help="one CSV per topic in DIR")
    g.add_argument("--wide", metavar="FILE.csv", help="one row per tick: k, t, y, u, r, ym, θ, ...")
    p.add_argument("--loop", help="with --wide: which loop of the log (default the first)")

    p = sub.add_parser("plot", help="plot a run like the paper's Figs. 12-15, or a sweep table "
                                     "(SWEEP.csv) as a map or curves")
    p.add_argument("mcap", metavar="RUN.mcap|SWEEP.csv", nargs="+")
    p.add_argument("-o", "--out", required=True, metavar="FIG.png")
    p.add_argument("--title")
    p.add_argument("--x", help="sweep: the field across (default the first grid field)")
    p.add_argument("--y", help="sweep: the field up (default the second grid field; none: curves)")
    p.add_argument("--z", help="sweep: the metric coloured or drawn (default overshoot_pct; "
                               "diverged: the fraction of samples that diverged)")

    p = sub.add_parser("sweep", help="sweeps and Monte Carlo over any field, on every core or a "
                                      "Dask cluster; adaptlab sweep --help", add_help=False)
    p.add_argument("rest", nargs=argparse.REMAINDER)

    p = sub.add_parser("summary", help="IAE, overshoot, final θ and per-topic counts of a log")
    p.add_argument("mcap", metavar="RUN.mcap")
    p.add_argument("--json", action="store_true", help="print the summary as one JSON object")

    # its own parser, like sweep: the design library needs scipy, which every other command
    # (and every service process) would otherwise import at start-up
    p = sub.add_parser("design", help="controller design: the Lagrange interpolation controller "
                                      "(thesis ch. II); adaptlab design lagrange --help", add_help=False)
    p.add_argument("rest", nargs=argparse.REMAINDER)

    p = sub.add_parser("recover", help="a complete copy of a log its logger could not close: adaptlab "
                                       "recover RUN.mcap -o OUT.mcap", add_help=False)
    p.add_argument("rest", nargs=argparse.REMAINDER)

    p = sub.add_parser("identify", help="frequency-response identification (thesis ch. III) of a "
                                        "plant or a logged run; adaptlab identify --help", add_help=False)
    p.add_argument("rest", nargs=argparse.REMAINDER)

    for name, helptext in (("reproduce", "run every experiment that reproduces a seed figure or table; one "
                                         "self-contained HTML page (adaptlab reproduce --help)"),
                           ("report", "one self-contained HTML report of a logged run: adaptlab report "
                                      "RUN.mcap -o R.html")):
        p = sub.add_parser(name, help=helptext, add_help=False)  # their own parsers (plotly on demand)
        p.add_argument("rest", nargs=argparse.REMAINDER)

    p = sub.add_parser("foxglove", help="live view: bridge a running loop to Foxglove / Lichtblick "
                                        "(WebSocket); adaptlab foxglove --help", add_help=False)
    p.add_argument("rest", nargs=argparse.REMAINDER)
    return ap


def main(argv: list[str] | None = None) -> int:
    argv = sys.argv[1:] if argv is None else argv
    if argv[:1] == ["sweep"]:  # its own parser, with its own --help
        from services.offline import sweeps
        return sweeps.main(argv[1:])
    if argv[:1] == ["design"]:
        from services.offline import design
        return design.main(argv[1:])
    if argv[:1] == ["recover"]:
        from services.logger import recover
        return recover.main(argv[1:])
    if argv[:1] == ["identify"]:
        from services.offline import identify
        return identify.main(argv[1:])
    if argv[:1] == ["reproduce"]:
        from services.offline import reproduce
        return reproduce.main(argv[1:])
    if argv[:1] == ["report"]:
        from services.offline import report
        return report.main(argv[1:])
    if argv[:1] == ["foxglove"]:
        from services.foxglove import bridge
        return bridge.main(argv[1:])
    args = build_parser().parse_args(argv)
    from services.core.bus import BusFlagError, SecureModeError
    try:
        return _dispatch(args)
    except ExperimentError as exc:
        print(f"adaptlab: {exc}", file=sys.stderr)
        return 2
    except BrokenPipeError:  # `summary X | head`: the reader left; quiet (before ConnectionError)
        import os

        os.dup2(os.open(os.devnull, os.O_WRONLY), sys.stdout.fileno())
        return 141
    except ConnectionError as exc:
        print(f"adaptlab: {exc}", file=sys.stderr)
        return 3
    except (SecureModeError, BusFlagError) as exc:
        print(f"adaptlab: {exc}", file=sys.stderr)
        return 2
    except NotALog as exc:
        print(f"adaptlab: {exc}", file=sys.stderr)
        return 2
    except OSError as exc:  # an output the user named cannot be written (after ConnectionError)
        where = f"{exc.filename}: " if exc.filename else ""
        print(f"adaptlab: {where}{exc.strerror or exc}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        return 130


def _dispatch(args: argparse.Namespace) -> int:
    cmd = args.command
    if cmd == "router":
        from services import router
        return router.main(args)
    if cmd in ("plant", "reference", "controller", "logger", "precomp"):
        from importlib import import_module

        from services.core.runtime import Stop, install_stop_handlers
        exp = load_experiment(args)
        install_stop_handlers()
        try:
            return import_module(f"services.{cmd}.service").main(exp, args)
        except Stop:
            return 0
    if cmd == "up":
        from services import launcher
        return launcher.main(load_experiment(args), args)
    if cmd == "certs":
        from services import secure
        return secure.main(args, load(args.experiment) if args.experiment else None)
    if cmd == "simulate":
        from services import tools
        return tools.simulate_cmd(load_experiment(args), args)
    if cmd == "compare":
        from services.offline import compare
        try:
            return compare.main(load_experiment(args), args)
        except ValueError as exc:
            print(f"adaptlab: {exc}", file=sys.stderr)
            return 2
    if cmd in ("set", "get"):
        from services import tools
        return tools.config_cmd(args)
    if cmd == "export":
        if args.wide:
            from services.offline.runs import write_wide_csv
            print(write_wide_csv(Path(args.mcap), Path(args.wide), args.loop))
            return 0
        from services.logger.export import export_csv
        for path in export_csv(Path(args.mcap), Path(args.csv)):
            print(path)
        return 0
    if cmd == "plot":
        from services.offline.plot import plot_compare, plot_run
        if len(args.mcap) == 1 and args.mcap[0].endswith(".csv"):
            from services.offline.sweep_plot import PlotError, plot_table
            try:
                drawn = plot_table(Path(args.mcap[0]), Path(args.out), args.x, args.y, args.z,
                                   args.title)
            except (PlotError, OSError) as exc:
                print(f"adaptlab plot: {exc}", file=sys.stderr)
                return 2
            print(f"{args.out}: {drawn}")
            return 0
        if len(args.mcap) == 1:
            plot_run(Path(args.mcap[0]), Path(args.out), title=args.title)
        else:
            plot_compare([Path(m) for m in args.mcap], [Path(m).stem for m in args.mcap], Path(args.out),
                         title=args.title)
        print(args.out)
        return 0
    if cmd == "summary":
        from services import tools
        return tools.summary_cmd(Path(args.mcap), args.json)
    raise AssertionError(cmd)


if __name__ == "__main__":
    sys.exit(main())
