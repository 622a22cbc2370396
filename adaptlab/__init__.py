"""adaptlab for notebooks and scripts: load an experiment, simulate it, read a log, summarize, plot.

The laboratory's code lives in the ``services`` package (the layout of docs/architecture.md); this
module is the small, stable face of it for Python users. Every function has a runnable example::

    >>> import adaptlab
    >>> exp = adaptlab.load_experiment("experiments/mrac_demo.toml", loop={"duration": 2.0})
    >>> run = adaptlab.simulate(exp, out="runs/api_demo.mcap")
    >>> log = adaptlab.read_log("runs/api_demo.mcap")
    >>> round(float(log["t"][-1]), 2), adaptlab.summary("runs/api_demo.mcap")["n_ticks"]
    (1.99, 200)

Paths are taken relative to the working directory, as the ``adaptlab`` command takes them.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np

from services import __version__
from services.core.experiment import Experiment
from services.offline.simulate import SimResult

__all__ = ["Experiment", "SimResult", "__version__", "load_experiment", "plot", "read_log",
           "read_topics", "simulate", "summary"]


def load_experiment(path: str | Path, overrides: dict[str, Any] | None = None,
                    **tables: dict[str, Any]) -> Experiment:
    """An experiment file (docs/experiments.md), with fields overridden as ``--set`` does:
    ``overrides`` by dotted path, or one keyword per table.

    >>> exp = load_experiment("experiments/mrac_demo.toml", {"loop.duration": 1.0})
    >>> exp.loop, exp.ticks
    ('mrac', 100)
    >>> load_experiment("experiments/mrac_demo.toml", controller={"mrac": {"gamma": 3.0}}).ticks
    6000
    """
    from services.core.experiment import load

    flat: dict[str, Any] = dict(overrides or {})
    for table, fields in tables.items():
        flat.update(_dotted(table, fields))
    return load(Path(path), flat)


def _dotted(prefix: str, fields: dict[str, Any]) -> dict[str, Any]:
    out: dict[str, Any] = {}
    for name, v in fields.items():
        if isinstance(v, dict):
            out.update(_dotted(f"{prefix}.{name}", v))
        else:
            out[f"{prefix}.{name}"] = v
    return out


def simulate(exp: Experiment | str | Path, out: str | Path | None = None) -> SimResult:
    """Run an experiment in this process (the same step functions as the bus, no services):
    arrays ``t, y, u, r``, the controller's ``outputs`` (``theta1``, ``ym``, ...), the plant's
    ``truth``; with ``out``, also the MCAP log a bus run would write.

    >>> run = simulate(load_experiment("experiments/mrac_demo.toml", {"loop.duration": 1.0}))
    >>> run.y.shape, sorted(run.outputs)[:3]
    ((100,), ['clamps', 'e', 'theta1'])
    """
    from services.offline import simulate as sim

    if not isinstance(exp, Experiment):
        exp = load_experiment(exp)
    if out is None:
        return sim.simulate(exp)
    return sim.simulate_to_mcap(exp, Path(out))


def read_log(path: str | Path, loop: str | None = None) -> dict[str, np.ndarray]:
    """One loop of an MCAP log as numpy arrays aligned on its ticks: ``k``, ``t`` and whatever it
    has of ``y u u_applied r ym e theta1 theta2 bhat rf static_gain`` (nan where a topic has no
    message). ``pandas.DataFrame(read_log(p))`` makes it a table.

    >>> simulate("experiments/lagrange_2_3_5.toml", out="runs/api_lagrange.mcap").y.size
    160
    >>> a = read_log("runs/api_lagrange.mcap")
    >>> a["k"][:3].tolist(), bool(np.isfinite(a["y"]).all())
    ([0, 1, 2], True)
    """
    from services.offline.runs import loop_arrays

    return loop_arrays(Path(path), loop=loop)


def read_topics(path: str | Path) -> dict[str, list[dict[str, Any]]]:
    """Every message of a log, per topic (the bus key), as the dicts that were published.

    >>> _ = simulate("experiments/lagrange_2_3_5.toml", out="runs/api_lagrange.mcap")
    >>> msgs = read_topics("runs/api_lagrange.mcap")
    >>> msgs["adaptlab/lagrange/plant/y"][0]["k"]
    0
    """
    from services.logger.mcap_io import read_mcap

    return read_mcap(Path(path))


def summary(path: str | Path, loop: str | None = None, bound: float = 1e6,
            theta_bound: float = 1e6) -> dict[str, Any]:
    """What ``adaptlab summary --json`` prints: IAE, overshoot, settling, final θ, counts, gaps,
    and ``diverged`` (None, or ``{k, t, why}`` where y or u first left ``[-bound, bound]``, an
    adapted parameter ``[-theta_bound, theta_bound]``, or a value stopped being finite).

    >>> _ = simulate("experiments/lagrange_2_3_5.toml", out="runs/api_lagrange.mcap")
    >>> s = summary("runs/api_lagrange.mcap")
    >>> s["n_ticks"], s["diverged"]
    (160, None)
    """
    from services.offline.summary import summarize

    return summarize(Path(path), loop, bound, theta_bound)


def plot(path: str | Path, out: str | Path, title: str | None = None) -> Path:
    """A figure of a run like the paper's Figs. 12-15 (y against y_m, u, the adapted θ), as PNG.

    >>> _ = simulate("experiments/lagrange_2_3_5.toml", out="runs/api_lagrange.mcap")
    >>> plot("runs/api_lagrange.mcap", "runs/api_lagrange.png").suffix
    '.png'
    """
    from services.offline.plot import plot_run

    return plot_run(Path(path), Path(out), title=title)
