"""``adaptlab plot SWEEP.csv``: a sweep table as a map over two varied fields, or as curves.

The map's colour is a metric's mean over the Monte Carlo samples of each grid cell (``diverged``
becomes the fraction of samples that diverged); the line drawn on it is the divergence boundary,
where half the samples diverge. One varied field gives a curve per value of a second field, if
any, with the samples' min-max band. Axes are logarithmic where the sweep's spec was log.
"""

from __future__ import annotations

import json
import math
from collections import defaultdict
from pathlib import Path
from typing import Any

import numpy as np
from matplotlib.backends.backend_agg import FigureCanvasAgg
from matplotlib.figure import Figure

from services.offline.sweep_table import meta_path, read_rows


class PlotError(ValueError):
    pass


def _num(v: Any) -> float:
    return float(v) if isinstance(v, int | float) else math.nan


def grid_of(rows: list[dict[str, Any]], x: str, y: str, z: str
            ) -> tuple[list[Any], list[Any], np.ndarray]:
    """(x values, y values, Z) with Z[i, j] the mean of ``z`` over the rows at (x_j, y_i)."""
    cells: dict[tuple[Any, Any], list[float]] = defaultdict(list)
    for r in rows:
        cells[(r[x], r[y])].append(_num(r.get(z)))
    xs = sorted({k[0] for k in cells}, key=_sort_key)
    ys = sorted({k[1] for k in cells}, key=_sort_key)
    zz = np.full((len(ys), len(xs)), math.nan)
    for (a, b), vals in cells.items():
        fin = [v for v in vals if math.isfinite(v)]
        zz[ys.index(b), xs.index(a)] = float(np.mean(fin)) if fin else math.nan
    return xs, ys, zz


def _sort_key(v: Any) -> tuple[int, Any]:
    return (0, v) if isinstance(v, int | float) else (1, str(v))


def _log_fields(meta: dict[str, Any]) -> set[str]:
    out = set()
    for v in meta.get("vary", []):
        field, _, spec = v.partition("=")
        if spec.split(":")[0] in ("log", "loguniform", "lognormal"):
            out.add(field)
    return out


def _draw_map(fig: Figure, ax: Any, rows: list[dict[str, Any]], x: str, y: str, z: str,
              ylog: bool) -> str:
    """z over a grid of x and y, the divergence boundary drawn over it."""
    xs, ys, zz = grid_of(rows, x, y, z)
    mesh = ax.pcolormesh(xs, ys, zz, shading="nearest", cmap="viridis")
    fig.colorbar(mesh, ax=ax, label=z if z != "diverged" else "fraction diverged")
    if z != "diverged" and "diverged" in rows[0]:
        _, _, div = grid_of(rows, x, y, "diverged")
        if np.nanmax(div) >= 0.5 > np.nanmin(div) and len(xs) > 1 and len(ys) > 1:
            ax.contour(xs, ys, div, levels=[0.5], colors="w", linewidths=1.5)
            ax.plot([], [], color="w", lw=1.5, label="divergence boundary")
            ax.legend(loc="upper right", fontsize=8, facecolor="0.3", labelcolor="w")
        ax.pcolormesh(xs, ys, np.ma.masked_where(div < 0.5, div), shading="nearest",
                      cmap="Greys", vmin=0, vmax=4, alpha=0.6)
    ax.set_ylabel(y)
    if ylog:
        ax.set_yscale("log")
    return f"map of {z} over {x} × {y}"


def _draw_curves(ax: Any, rows: list[dict[str, Any]], x: str, y: str | None, z: str) -> str:
    """z against x, one curve per value of y, the spread of repeated runs shaded."""
    groups: dict[Any, list[dict[str, Any]]] = defaultdict(list)
    for r in rows:
        groups[r[y] if y is not None else None].append(r)
    for key, grp in sorted(groups.items(), key=lambda kv: _sort_key(kv[0])):
        per_x: dict[Any, list[float]] = defaultdict(list)
        for r in grp:
            per_x[r[x]].append(_num(r.get(z)))
        xv = sorted(per_x, key=_sort_key)
        mean = [np.nanmean(per_x[v]) if any(map(math.isfinite, per_x[v])) else math.nan
                for v in xv]
        line = ax.plot(xv, mean, "o-", ms=3, label=f"{y} = {key}" if y is not None else None)
        if any(len(per_x[v]) > 1 for v in xv):
            lo = [np.nanmin(per_x[v]) for v in xv]
            hi = [np.nanmax(per_x[v]) for v in xv]
            ax.fill_between(xv, lo, hi, color=line[0].get_color(), alpha=0.2)
    if y is not None:
        ax.legend(fontsize=8)
    ax.set_ylabel(z)
    return f"{z} against {x}" + (f", one curve per {y}" if y is not None else "")


def plot_table(csv: Path, out_png: Path, x: str | None = None, y: str | None = None,
               z: str | None = None, title: str | None = None) -> str:
    """Draw ``csv`` to ``out_png``; returns what was drawn, for the command's message."""
    meta_file = meta_path(csv)
    if not meta_file.exists():
        raise PlotError(f"{csv}: no {meta_file.name} beside it: not a sweep table")
    meta = json.loads(meta_file.read_text())
    rows = [r for r in read_rows(csv) if not r.get("error")]
    if not rows:
        raise PlotError(f"{csv}: no run without an error to plot")
    fields = [v.partition("=")[0] for v in meta["vary"]]
    grids = [f for f, v in zip(fields, meta["vary"], strict=True)
             if v.partition("=")[2].split(":")[0] in ("lin", "log", "range", "list")]
    x = x or (grids[0] if grids else fields[0])
    y = y if y is not None else next((f for f in grids if f != x), None)
    z = z or "overshoot_pct"
    for name, col in (("--x", x), ("--y", y), ("--z", z)):
        if col is not None and col not in rows[0]:
            raise PlotError(f"{name} {col}: no such column (have {', '.join(rows[0])})")
    logs = _log_fields(meta)
    fig = Figure(figsize=(6.4, 4.4))
    FigureCanvasAgg(fig)
    ax = fig.add_subplot()
    if y is not None and all(isinstance(r[x], int | float) and isinstance(r[y], int | float)
                             for r in rows):
        drawn = _draw_map(fig, ax, rows, x, y, z, y in logs)
    else:
        drawn = _draw_curves(ax, rows, x, y, z)
    ax.set_xlabel(x)
    if x in logs:
        ax.set_xscale("log")
    ax.set_title(title or f"{Path(meta['experiment']).name}: {drawn}", fontsize=9)
    ax.grid(True, alpha=0.3)
    fig.tight_layout()
    fig.savefig(out_png, dpi=90)
    return drawn
