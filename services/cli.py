"""The ``adaptlab`` command: services, launcher, simulation and log tools in one entry point.

One table, ``COMMANDS``: each command's name, help, how its arguments are declared and what
runs it. A command with its own parser (``own``: sweep, design, ...) gets the rest of the line
as it is, so its heavy imports (scipy, plotly) happen only when it runs."""

from __future__ import annotations

import argparse
import contextlib
import sys
from collections.abc import Callable
from dataclasses import dataclass
from importlib import import_module
from pathlib import Path

from services import __version__
from services.cliutil import parse_assignments, quiet_numpy
from services.core.errors import NotALog
from services.core.experiment import Experiment, ExperimentError, load

DESCRIPTION = """\
adaptlab: a distributed adaptive-control laboratory over Eclipse Zenoh.

Each service is its own process; `up` starts a router and all of them for one experiment file.
  adaptlab up experiments/mrac_demo.toml            run the loop, log to MCAP, print a summary
  adaptlab simulate experiments/mrac_demo.toml      the same step functions in one process
  adaptlab plot runs/demo.mcap -o demo.png          plant vs model, u and the adapted θ
Run `adaptlab COMMAND --help` for the options of each command."""

SERVICES = ("plant", "reference", "controller", "logger", "precomp")


@dataclass(frozen=True)
class Command:
    name: str
    help: str
    add: Callable[[argparse.ArgumentParser], None] | None = None  # declares its arguments
    run: Callable[[argparse.Namespace], int] | None = None
    own: str = ""  # a module whose main(argv) parses the rest of the line itself
    description: str = ""
    quiet: bool = False  # an analysis: numpy's RuntimeWarnings stay off the terminal


def load_experiment(args: argparse.Namespace) -> Experiment:
    return load(args.experiment, parse_assignments(args.set or [], "--set"))


# ---------------------------------------------------------------- arguments
def _exp_args(p: argparse.ArgumentParser) -> None:
    p.add_argument("experiment", metavar="EXP.toml", help="experiment file (see docs/experiments.md)")
    p.add_argument("--set", action="append", metavar="KEY=VALUE",
                   help="override a field of the experiment, e.g. --set loop.duration=5 "
                        "(dotted TOML path; repeatable)")


def _service_args(name: str) -> Callable[[argparse.ArgumentParser], None]:
    def add(p: argparse.ArgumentParser) -> None:
        from services.core import bus

        _exp_args(p)
        bus.add_bus_flags(p)
        p.add_argument("-v", "--verbose", action="store_true", help="debug logging")
        import_module(f"services.{name}.service").add_args(p)

    return add


def _module_args(module: str) -> Callable[[argparse.ArgumentParser], None]:
    return lambda p: import_module(module).add_args(p)


def _up_args(p: argparse.ArgumentParser) -> None:
    _exp_args(p)
    import_module("services.launcher").add_args(p)


def _simulate_args(p: argparse.ArgumentParser) -> None:
    _exp_args(p)
    p.add_argument("--out", metavar="RUN.mcap", help="write the same log the bus run would")
    p.add_argument("--plot", metavar="FIG.png", help="plot the run")


def _compare_args(p: argparse.ArgumentParser) -> None:
    _exp_args(p)
    p.add_argument("--json", action="store_true", help="print the differences as one JSON object")
    p.add_argument("--plot", metavar="FIG.png", help="plot both runs and their difference")


def _config_args(setting: bool) -> Callable[[argparse.ArgumentParser], None]:
    def add(p: argparse.ArgumentParser) -> None:
        from services.core import bus

        p.add_argument("loop", help="loop name ([loop].name of the experiment)")
        p.add_argument("service", help="plant | reference | controller/<name> | precomp/<name>")
        if setting:
            p.add_argument("assign", nargs="+", metavar="KEY=VALUE")
        else:
            p.add_argument("--json", action="store_true",
                           help="print {key: parameters} as JSON (numbers stay numbers)")
        bus.add_bus_flags(p)

    return add


def _export_args(p: argparse.ArgumentParser) -> None:
    p.add_argument("mcap", metavar="RUN.mcap")
    g = p.add_mutually_exclusive_group(required=True)
    g.add_argument("--csv", metavar="DIR", help="one CSV per topic in DIR")
    g.add_argument("--wide", metavar="FILE.csv", help="one row per tick: k, t, y, u, r, ym, θ, ...")
    p.add_argument("--loop", help="with --wide: which loop of the log (default the first)")


def _plot_args(p: argparse.ArgumentParser) -> None:
    p.add_argument("mcap", metavar="RUN.mcap|SWEEP.csv", nargs="+")
    p.add_argument("-o", "--out", required=True, metavar="FIG.png")
    p.add_argument("--title")
    p.add_argument("--x", help="sweep: the field across (default the first grid field)")
    p.add_argument("--y", help="sweep: the field up (default the second grid field; none: curves)")
    p.add_argument("--z", help="sweep: the metric coloured or drawn (default overshoot_pct; "
                               "diverged: the fraction of samples that diverged)")


def _summary_args(p: argparse.ArgumentParser) -> None:
    p.add_argument("mcap", metavar="RUN.mcap")
    p.add_argument("--json", action="store_true", help="print the summary as one JSON object")
    p.add_argument("--bound", type=_positive, metavar="V",
                   help="|y| or |u| beyond V: diverged (default 1e6, as sweeps)")
    p.add_argument("--theta-bound", type=_positive, metavar="X",
                   help="|θ1|, |θ2| or |b̂| beyond X: diverged (default 1e6)")


def _positive(text: str) -> float:
    import math

    try:
        v = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a positive number, got {text!r}") from None
    if not (math.isfinite(v) and v > 0):
        raise argparse.ArgumentTypeError(f"expected a positive number, got {text!r}")
    return v


# ---------------------------------------------------------------- what runs
def _run_service(args: argparse.Namespace) -> int:
    from services.core.runtime import Stop, install_stop_handlers

    exp = load_experiment(args)
    install_stop_handlers()
    try:
        return import_module(f"services.{args.command}.service").main(exp, args)
    except Stop:
        return 0


def _run_router(args: argparse.Namespace) -> int:
    return import_module("services.router").main(args)


def _run_up(args: argparse.Namespace) -> int:
    return import_module("services.launcher").main(load_experiment(args), args)


def _run_certs(args: argparse.Namespace) -> int:
    return import_module("services.secure").main(args, load(args.experiment) if args.experiment else None)


def _run_simulate(args: argparse.Namespace) -> int:
    from services import tools
    return tools.simulate_cmd(load_experiment(args), args)


def _run_compare(args: argparse.Namespace) -> int:
    from services.offline import compare
    try:
        return compare.main(load_experiment(args), args)
    except ValueError as exc:
        print(f"adaptlab: {exc}", file=sys.stderr)
        return 2


def _run_config(args: argparse.Namespace) -> int:
    from services import tools
    return tools.config_cmd(args)


def _run_export(args: argparse.Namespace) -> int:
    if args.wide:
        from services.offline.runs import write_wide_csv
        print(write_wide_csv(Path(args.mcap), Path(args.wide), args.loop))
        return 0
    from services.logger.export import export_csv
    for path in export_csv(Path(args.mcap), Path(args.csv)):
        print(path)
    return 0


def _run_plot(args: argparse.Namespace) -> int:
    from services.offline.plot import plot_compare, plot_run
    if len(args.mcap) == 1 and args.mcap[0].endswith(".csv"):
        from services.offline.sweep_plot import PlotError, plot_table
        try:
            drawn = plot_table(Path(args.mcap[0]), Path(args.out), args.x, args.y, args.z, args.title)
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


def _run_summary(args: argparse.Namespace) -> int:
    from services import tools
    return tools.summary_cmd(Path(args.mcap), args.json, args.bound, args.theta_bound)


_UP = ("Start the router (unless --router) and every service as child processes, show progress, "
       "stop all of them at the end or on Ctrl-C, and print a summary.")
_COMPARE = ("Run the experiment's emulated-arithmetic controller and its float64 twin side by side "
            "(no bus); print max and RMS differences of u and of the adapted parameters.")
_CONFIG = ". SERVICE is plant, reference, controller/<name> or precomp/<name>."

COMMANDS: tuple[Command, ...] = (
    Command("router", "run the embedded Zenoh router", _module_args("services.router"), _run_router),
    Command("plant", "the plant emulator (the loop's timekeeper)", _service_args("plant"), _run_service),
    Command("reference", "the reference generator", _service_args("reference"), _run_service),
    Command("controller", "a controller (MRAC, ...)", _service_args("controller"), _run_service),
    Command("logger", "the MCAP logger", _service_args("logger"), _run_service),
    Command("precomp", "the adaptive static-gain precompensator (thesis ch. IV)",
            _service_args("precomp"), _run_service),
    Command("up", "start a router and every service; run the experiment", _up_args, _run_up,
            description=_UP, quiet=True),  # its summary at the end: an analysis too
    Command("certs", "a lab CA and one certificate per service and the operator (secure mode, "
            "docs/deploy.md)", _module_args("services.secure"), _run_certs,
            description="Write a lab CA and an mTLS certificate per identity into DIR; with "
                        "--experiment also the router's config with the access control."),
    Command("simulate", "run the experiment in one process, no bus", _simulate_args, _run_simulate,
            quiet=True),
    Command("compare", "an emulated chip path (arith = c31 | hc11) against the same program in "
            "float64", _compare_args, _run_compare, description=_COMPARE,
            quiet=True),
    Command("set", "change parameters of a running service", _config_args(True), _run_config,
            description="change parameters of a running service" + _CONFIG),
    Command("get", "read the parameters of a running service", _config_args(False), _run_config,
            description="read the parameters of a running service" + _CONFIG),
    Command("export", "CSV of an MCAP log: one file per topic (--csv DIR) or one time-aligned table "
            "of a loop (--wide FILE.csv)", _export_args, _run_export, quiet=True),
    Command("plot", "plot a run like the paper's Figs. 12-15, or a sweep table (SWEEP.csv) as a map "
            "or curves", _plot_args, _run_plot, quiet=True),
    Command("sweep", "sweeps and Monte Carlo over any field, on every core or a Dask cluster; "
            "adaptlab sweep --help", own="services.offline.sweeps", quiet=True),
    Command("summary", "IAE, overshoot, final θ and per-topic counts of a log", _summary_args, _run_summary,
            quiet=True),
    # own parsers: the design library needs scipy, the reports plotly, which every other command
    # (and every service process) would otherwise import at start-up
    Command("design", "controller design: the Lagrange interpolation controller (thesis ch. II); "
            "adaptlab design lagrange --help", own="services.offline.design"),
    Command("recover", "a complete copy of a log its logger could not close: adaptlab recover "
            "RUN.mcap -o OUT.mcap", own="services.logger.recover"),
    Command("identify", "frequency-response identification (thesis ch. III) of a plant or a logged "
            "run; adaptlab identify --help", own="services.offline.identify", quiet=True),
    Command("reproduce", "run every experiment that reproduces a seed figure or table; one "
            "self-contained HTML page (adaptlab reproduce --help)", own="services.offline.reproduce",
            quiet=True),
    Command("report", "one self-contained HTML report of a logged run: adaptlab report RUN.mcap -o "
            "R.html", own="services.offline.report", quiet=True),
    Command("foxglove", "live view: bridge a running loop to Foxglove / Lichtblick (WebSocket); "
            "adaptlab foxglove --help", own="services.foxglove.bridge"),
)
BY_NAME = {c.name: c for c in COMMANDS}


def build_parser(only: str | None = None) -> argparse.ArgumentParser:
    """The whole command line; with ``only`` (a command's name), just that command's arguments:
    declaring every command imports every service's module (0.15 s of CPU in each process
    started), and a line that starts with a command's name is parsed by its subparser alone."""
    ap = argparse.ArgumentParser(prog="adaptlab", description=DESCRIPTION,
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("-V", "--version", action="version", version=f"adaptlab {__version__}")
    sub = ap.add_subparsers(dest="command", required=True, metavar="COMMAND")
    for c in COMMANDS:
        if only is not None and c.name != only:
            continue
        if c.own:  # listed in --help; the rest of the line goes to its own parser
            p = sub.add_parser(c.name, help=c.help, add_help=False)
            p.add_argument("rest", nargs=argparse.REMAINDER)
            continue
        p = sub.add_parser(c.name, help=c.help, description=c.description or c.help)
        assert c.add is not None
        c.add(p)
    return ap


def main(argv: list[str] | None = None) -> int:
    argv = sys.argv[1:] if argv is None else argv
    c = BY_NAME.get(argv[0]) if argv else None
    if c is not None and c.own:
        with quiet_numpy() if c.quiet else contextlib.nullcontext():
            return import_module(c.own).main(argv[1:])
    args = build_parser(argv[0] if c is not None else None).parse_args(argv)
    c = BY_NAME[args.command]
    assert c.run is not None
    with quiet_numpy() if c.quiet else contextlib.nullcontext():
        return _guarded(c.run, args)


def _guarded(run: Callable[[argparse.Namespace], int], args: argparse.Namespace) -> int:
    """Run a command; what the user can fix is one line on stderr and an exit status (2: bad
    input, 3: the bus unreachable), never a traceback."""
    from services.core.bus import BusFlagError, SecureModeError
    try:
        return run(args)
    except (ExperimentError, SecureModeError, BusFlagError, NotALog) as exc:
        print(f"adaptlab: {exc}", file=sys.stderr)
        return 2
    except BrokenPipeError:  # `summary X | head`: the reader left; quiet (before ConnectionError)
        import os

        os.dup2(os.open(os.devnull, os.O_WRONLY), sys.stdout.fileno())
        return 141
    except ConnectionError as exc:
        print(f"adaptlab: {exc}", file=sys.stderr)
        return 3
    except OSError as exc:  # an output the user named cannot be written (after ConnectionError)
        where = f"{exc.filename}: " if exc.filename else ""
        print(f"adaptlab: {where}{exc.strerror or exc}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        return 130


if __name__ == "__main__":
    sys.exit(main())
