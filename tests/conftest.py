"""Fixtures that start real parts: a Zenoh router on a free loopback port, service processes."""

from __future__ import annotations

import os
import shutil
import socket
import subprocess
import sys
import time
from collections.abc import Iterable, Iterator
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]
EXPERIMENTS = REPO / "experiments"


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def adaptlab(*args: str, timeout: float = 120, check: bool = True,
             **kw) -> subprocess.CompletedProcess:
    """Run the real command line (a separate process, as a user would)."""
    p = subprocess.run([sys.executable, "-m", "services", *args], cwd=REPO, capture_output=True,
                       text=True, timeout=timeout, **kw)
    if check and p.returncode != 0:
        raise AssertionError(f"adaptlab {' '.join(args)} exited {p.returncode}\n"
                             f"stdout:\n{p.stdout}\nstderr:\n{p.stderr}")
    return p


def spawn(*args: str, **kw) -> subprocess.Popen:
    return subprocess.Popen([sys.executable, "-m", "services", *args], cwd=REPO,
                            stdin=subprocess.DEVNULL, **kw)


def start_router(endpoint: str) -> subprocess.Popen:
    """A real embedded router listening on ``endpoint``, once it says it is ready."""
    p = spawn("router", "-l", endpoint, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    line = p.stdout.readline() if p.stdout else ""
    assert line.startswith("READY"), p.stderr.read() if p.stderr else line
    return p


def terminate_all(procs: Iterable[subprocess.Popen], timeout: float = 30.0) -> None:
    """SIGTERM every one still running, then wait for each (a test's or a bench's teardown)."""
    procs = list(procs)
    for p in procs:
        if p.poll() is None:
            p.terminate()
    for p in procs:
        p.wait(timeout)


@pytest.fixture
def router() -> Iterator[str]:
    """A real embedded router on 127.0.0.1:<free port>; yields its endpoint."""
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    p = start_router(endpoint)
    yield endpoint
    p.terminate()
    try:
        p.wait(10)
    except subprocess.TimeoutExpired:
        p.kill()
        raise AssertionError("router did not stop on SIGTERM") from None


@pytest.fixture
def short_exp(tmp_path: Path):
    """Write a copy of an experiment with overrides; returns the path."""

    def make(name: str = "mrac_demo.toml", **sections: dict) -> Path:
        import tomllib

        doc = tomllib.loads((EXPERIMENTS / name).read_text())
        for sec, vals in sections.items():
            node = doc
            for part in sec.split("__"):
                node = node.setdefault(part, {})
            node.update(vals)
        path = tmp_path / name
        path.write_text(_dump(doc))
        return path

    return make


def _dump(doc: dict) -> str:
    """Tiny TOML writer for the experiment shapes used in tests (tables, arrays of tables)."""
    lines: list[str] = []

    def val(v) -> str:
        if isinstance(v, bool):
            return "true" if v else "false"
        if isinstance(v, str):
            return '"' + v.replace("\\", "\\\\").replace('"', '\\"') + '"'
        if isinstance(v, float):
            return repr(v)
        if isinstance(v, list):
            return "[" + ", ".join(val(x) for x in v) + "]"
        if isinstance(v, dict):
            return "{" + ", ".join(f"{k} = {val(x)}" for k, x in v.items()) + "}"
        return str(v)

    def table(prefix: str, d: dict) -> None:
        scalars = {k: v for k, v in d.items()
                   if not isinstance(v, dict) and not (isinstance(v, list) and v and isinstance(v[0], dict))}
        if prefix:
            lines.append(f"[{prefix}]")
        lines.extend(f"{k} = {val(v)}" for k, v in scalars.items())
        for k, v in d.items():
            name = f"{prefix}.{k}" if prefix else k
            if isinstance(v, dict):
                table(name, v)
            elif isinstance(v, list) and v and isinstance(v[0], dict):
                for item in v:
                    lines.append(f"[[{name}]]")
                    lines.extend(f"{a} = {val(b)}" for a, b in item.items())

    table("", doc)
    return "\n".join(lines) + "\n"


def client_session(endpoint: str):
    """A plain Zenoh client of the router at ``endpoint`` (the tests' own probe on the bus)."""
    import json

    import zenoh

    conf = zenoh.Config()
    conf.insert_json5("mode", '"client"')
    conf.insert_json5("connect/endpoints", json.dumps([endpoint]))
    conf.insert_json5("scouting/multicast/enabled", "false")
    return zenoh.open(conf)


RESENT = ("plant/y", "plant/u")  # a u_k later than the plant's --resend: y_k again, the same u_k


def assert_every_tick(msgs: list[dict], n: int, key: str) -> None:
    """Ticks 0..n-1 of the loop topic ``key`` are all in ``msgs``, each once; on a topic in
    RESENT a tick may come again, as an identical repeat (the plant's resend and the
    controller's cached answer to it)."""
    assert sorted({m["k"] for m in msgs}) == list(range(n)), f"{key}: ticks missing"
    first: dict[int, dict] = {}
    repeats = [m for m in msgs if first.setdefault(m["k"], m) is not m]
    assert all(m == first[m["k"]] for m in repeats), (key, "a repeat differs", repeats[:3])
    assert key in RESENT or not repeats, (key, "a tick came twice", repeats[:3])


def wait_past_tick(session, loop_root: str, k: int, timeout: float) -> None:
    """Block until the live loop's plant has published a ``y`` beyond tick ``k``."""
    wait_for_message(session, f"{loop_root}/plant/y",
                     lambda m: isinstance(m.get("k"), int) and m["k"] > k, timeout,
                     f"the loop did not pass tick {k}")


def wait_for_message(session, key: str, pred, timeout: float, what: str = "") -> dict:
    """Block until a message on ``key`` (msgpack map) satisfies ``pred``; returns the first."""
    import threading

    import msgpack

    got: list[dict] = []
    seen = threading.Event()

    def on_msg(sample) -> None:
        msg = msgpack.unpackb(sample.payload.to_bytes())
        if isinstance(msg, dict) and not seen.is_set() and pred(msg):
            got.append(msg)
            seen.set()

    sub = session.declare_subscriber(key, on_msg)
    try:
        if not seen.wait(timeout):
            raise AssertionError(f"{what or f'no such message on {key}'} within {timeout} s")
    finally:
        sub.undeclare()
    return got[0]


def set_live(session, loop: str, service: str, **values) -> dict:
    """What `adaptlab set LOOP SERVICE k=v` does, from the test's own session: the request lands
    within a tick or two, not the seconds a new CLI process takes on a loaded machine."""
    import msgpack

    key = f"adaptlab/{loop}/{service}/config"
    (reply,) = list(session.get(key, payload=msgpack.packb(values), timeout=10.0))
    assert reply.ok is not None, msgpack.unpackb(reply.err.payload.to_bytes())
    return msgpack.unpackb(reply.ok.payload.to_bytes())


def wait_until(pred, timeout: float = 10.0, what: str = "condition") -> None:
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        if pred():
            return
        time.sleep(0.05)
    raise AssertionError(f"timed out waiting for {what}")


def _cmdlines() -> Iterator[tuple[int, str]]:
    for pid in os.listdir("/proc"):
        if not pid.isdigit() or int(pid) == os.getpid():
            continue
        try:
            yield int(pid), Path(f"/proc/{pid}/cmdline").read_bytes().replace(b"\0", b" ").decode()
        except OSError:
            continue


def have_procs_matching(text: str) -> list[str]:
    """Command lines of live processes containing ``text`` (for the no-orphans checks)."""
    return [cmd for _, cmd in _cmdlines() if text in cmd]


def pids_matching(*texts: str) -> list[int]:
    """Live processes whose command line holds every one of ``texts`` (a service under `up`)."""
    return [pid for pid, cmd in _cmdlines() if all(t in cmd for t in texts)]


__all__ = ["adaptlab", "spawn", "free_port", "wait_until", "have_procs_matching", "shutil"]


def compare_figure_shows(png: Path, exp_path: Path, fields: tuple[str, ...]) -> dict[str, float]:
    """What `compare --plot` drew: the PNG is, pixel for pixel, compare.plot's figure of the
    experiment, three panels whose lines are y and u of both runs (the emulated one is
    `simulate`'s) and the difference of each field in ``fields``; returns each difference line's
    max |value| (what the printed table's max |diff| says)."""
    import numpy as np
    from matplotlib.image import imread

    from services.core.experiment import load
    from services.offline.compare import compare, emulated, plot
    from services.offline.simulate import simulate

    exp = load(exp_path)
    emu, ref, _ = compare(exp)
    arith = emulated(exp)[1]
    again = png.with_name("again.png")
    fig = plot(emu, ref, arith, again, f"{exp.path.stem}: {arith} vs float64")
    assert np.array_equal(imread(png), imread(again))  # what the CLI wrote is this figure
    assert imread(png).shape[:2] == (800, 900)  # 9 x 8 in at 100 dpi
    assert fig.get_suptitle() == f"{exp.path.stem}: {arith} vs float64"
    axes = fig.axes
    assert [ax.get_ylabel() for ax in axes] == ["output [V]", "control [V]",
                                                "parameter difference [-]"]
    assert axes[2].get_xlabel() == "time t [s]"
    sim = simulate(exp)
    (y_ref, y_emu), (u_ref, u_emu) = axes[0].get_lines(), axes[1].get_lines()
    for line, t, data in ((y_ref, ref.t, ref.y), (y_emu, sim.t, sim.y), (u_ref, ref.t, ref.u),
                          (u_emu, sim.t, sim.u)):
        assert np.array_equal(line.get_xdata(), t) and np.array_equal(line.get_ydata(), data)
    assert [ln.get_label() for ln in (y_ref, y_emu)] == ["y, float64", f"y, {arith}"]
    diffs = axes[2].get_lines()
    assert [ln.get_label() for ln in diffs] == [f"{f.removeprefix('precomp.')}: {arith} − float64"
                                                for f in fields]
    for line, f in zip(diffs, fields, strict=True):
        assert np.array_equal(line.get_ydata(), sim.outputs[f] - ref.outputs[f]), f
    return {f.removeprefix("precomp."): float(np.max(np.abs(ln.get_ydata())))
            for ln, f in zip(diffs, fields, strict=True)}
