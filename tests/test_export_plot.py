"""CSV export equals what was written; plots are real PNGs and tolerate missing topics."""

from __future__ import annotations

import csv
import json
import math
import struct
from pathlib import Path

import pytest

from services.logger.export import csv_name, export_csv
from services.logger.mcap_io import McapLog
from services.offline.plot import plot_compare, plot_run

B = "adaptlab/l1/"
PNG_MAGIC = b"\x89PNG\r\n\x1a\n"


def _png_size(path: Path) -> tuple[int, int]:
    data = path.read_bytes()
    assert data[:8] == PNG_MAGIC and data[12:16] == b"IHDR"
    w, h = struct.unpack(">II", data[16:24])
    return w, h


def test_export_csv_round_trip(tmp_path: Path) -> None:
    p = tmp_path / "run.mcap"
    y_msgs = [
        {"k": 0, "t": 0.0, "y": 0.1},
        {"k": 1, "t": 0.01, "y": math.nan, "note": 'a,"quoted"\nline'},  # new field later
        {"k": 2, "y": 1 / 3},  # t missing
    ]
    st = {"k": 0, "theta1": 1e-300, "ok": True, "d": {"a": [1, 2]}, "l": [0.5]}
    with McapLog(p) as log:
        for i, m in enumerate(y_msgs):
            log.write(B + "plant/y", m, i)
        log.write(B + "controller/mit/state", st, 5)
        log.write(B + "rejects/plant", {"bad_type": 3, "too_big": 1}, 6)
    paths = export_csv(p, tmp_path / "csv")
    assert [x.name for x in paths] == [
        "adaptlab__l1__plant__y.csv",
        "adaptlab__l1__controller__mit__state.csv",
        "adaptlab__l1__rejects__plant.csv",
    ]
    with open(paths[0], newline="") as f:
        rows = list(csv.reader(f))
    assert rows[0] == ["k", "t", "y", "note"]  # union, first-seen order
    assert rows[1] == ["0", "0.0", "0.1", ""]
    assert rows[2][:3] == ["1", "0.01", ""] and rows[2][3] == 'a,"quoted"\nline'
    assert int(rows[3][0]) == 2 and rows[3][1] == "" and float(rows[3][2]) == 1 / 3  # exact
    with open(paths[1], newline="") as f:
        hdr, row = list(csv.reader(f))
    rec = dict(zip(hdr, row, strict=True))
    assert float(rec["theta1"]) == 1e-300 and rec["ok"] == "true"
    assert json.loads(rec["d"]) == {"a": [1, 2]} and json.loads(rec["l"]) == [0.5]
    with open(paths[2], newline="") as f:
        assert list(csv.reader(f)) == [["bad_type", "too_big"], ["3", "1"]]


def test_csv_name_is_a_plain_file_name() -> None:
    assert csv_name("adaptlab/l1/plant/y") == "adaptlab__l1__plant__y.csv"
    assert "/" not in csv_name("_malformed/adaptlab/x y/*") and " " not in csv_name("a b")


def _write_run(p: Path, *, precomp: bool = False, n: int = 300) -> None:
    with McapLog(p) as log:
        for k in range(n):
            t = 0.01 * k
            r = 1.0 if k < n // 2 else -1.0
            log.write(B + "plant/y", {"k": k, "t": t, "y": r * (1 - math.exp(-t))}, k)
            log.write(B + "reference/r", {"k": k, "t": t, "r": r}, k)
            log.write(B + "plant/u", {"k": k, "t": t, "u": r, "controller": "mit",
                                      "epoch": 0}, k)
            log.write(B + "plant/applied", {"k": k, "t": t, "u": r, "source": "mit"}, k)
            th1 = 1 - 1 / (k + 1)
            st = {"k": k, "t": t, "u": r, "theta1": th1, "theta2": 0.2, "ym": r, "e": 0.0,
                  "clamps": 0}
            log.write(B + "controller/mit/state", st, k)
            if precomp:
                bhat = 2.0 - 1 / (k + 1)
                pc = {"k": k, "t": t, "rf": r, "bhat": bhat, "e": 0.0}
                log.write(B + "precomp/pc/state", pc, k)
                log.write(B + "plant/truth", {"k": k, "t": t, "a": 1.0, "b": 2.0,
                                              "static_gain": 2.0}, k)


def test_plot_run_png_and_panel_skipping(tmp_path: Path) -> None:
    full = tmp_path / "full.mcap"
    _write_run(full, precomp=True)
    out = plot_run(full, tmp_path / "figs" / "full.png", title="MRAC γ=1")
    w, h_full = _png_size(out)
    assert out.stat().st_size > 10_000 and w == 9 * 120
    assert h_full == round((1.2 + 4 * 2.3) * 120)  # output, control, θ, b̂ panels

    only_y = tmp_path / "y.mcap"
    with McapLog(only_y) as log:
        for k in range(50):
            log.write(B + "plant/y", {"k": k, "t": 0.01 * k, "y": float(k)}, k)
    assert _png_size(plot_run(only_y, tmp_path / "y.png"))[1] == round((1.2 + 2.3) * 120)

    no_loop = tmp_path / "status.mcap"
    with McapLog(no_loop) as log:  # nothing plottable: still a (placeholder) PNG
        log.write(B + "run/status", {"state": "idle", "k": 0}, 0)
        log.write("other/key", {"x": 1}, 1)
    assert _png_size(plot_run(no_loop, tmp_path / "none.png"))[0] == 9 * 120


def test_plot_compare(tmp_path: Path) -> None:
    runs = [tmp_path / "g1.mcap", tmp_path / "g2.mcap"]
    _write_run(runs[0])
    _write_run(runs[1], precomp=True)
    out = plot_compare(runs, ["γ=1", "γ=2"], tmp_path / "cmp.png")
    assert _png_size(out) == (9 * 120, round(6.5 * 120))
    assert _png_size(plot_compare(runs, None, tmp_path / "cmp2.png"))[0] == 9 * 120
    with pytest.raises(ValueError):
        plot_compare(runs, ["only one"], tmp_path / "bad.png")
