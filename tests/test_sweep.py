"""Sweeps and Monte Carlo (docs/sweeps.md): the space, the MIT rule's own scaling law, the local
pool and Dask (in-process and real scheduler/worker processes on loopback) against the serial
table, resume after Ctrl-C, divergence, bad input."""

from __future__ import annotations

import math
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
from conftest import EXPERIMENTS, adaptlab, free_port, wait_until
from hypothesis import given, settings
from hypothesis import strategies as st

from services.algorithms.controllers.mrac import MracParams, discrete_ideal
from services.core.experiment import load
from services.offline.sweep_exec import run_sweep
from services.offline.sweep_plot import grid_of
from services.offline.sweep_run import Job, run_point
from services.offline.sweep_space import Space, SpaceError, parse_axis
from services.offline.sweep_table import read_rows

DEMO = EXPERIMENTS / "mrac_demo.toml"
GAMMA = "controller.mrac.gamma"
AMP = "reference.signal.0.high"
VENV_BIN = Path(sys.executable).parent


# -- the space -------------------------------------------------------------------------------

@given(st.floats(-1e3, 1e3), st.floats(-1e3, 1e3), st.integers(2, 200))
def test_lin_grid_has_n_values_from_a_to_b(a: float, b: float, n: int) -> None:
    v = parse_axis(f"plant.b=lin:{a!r}:{b!r}:{n}").values()
    assert len(v) == n and v[0] == a and v[-1] == pytest.approx(b, abs=1e-9)
    assert np.all(np.diff(v) >= -1e-9) if b >= a else np.all(np.diff(v) <= 1e-9)


@given(st.floats(1e-6, 1e6), st.floats(1e-6, 1e6), st.integers(2, 100))
def test_log_grid_has_a_constant_ratio(a: float, b: float, n: int) -> None:
    v = np.array(parse_axis(f"x.y=log:{a!r}:{b!r}:{n}").values())
    assert len(v) == n and v[0] == pytest.approx(a) and v[-1] == pytest.approx(b)
    ratios = v[1:] / v[:-1]
    assert np.allclose(ratios, (b / a) ** (1 / (n - 1)), rtol=1e-9)


@given(st.integers(-50, 50), st.integers(-50, 50), st.integers(-7, 7).filter(bool))
def test_range_is_pythons_range(a: int, b: int, step: int) -> None:
    if not range(a, b, step):
        with pytest.raises(SpaceError, match="empty"):
            parse_axis(f"plant.noise_seed=range:{a}:{b}:{step}")
    else:
        assert parse_axis(f"plant.noise_seed=range:{a}:{b}:{step}").values() == list(range(a, b, step))


@given(st.lists(st.integers(1, 5), min_size=1, max_size=3), st.integers(1, 4), st.integers(0, 2**32))
@settings(max_examples=40)
def test_points_are_the_product_times_the_samples(sizes: list[int], samples: int, seed: int) -> None:
    axes = [parse_axis(f"f{i}.x=lin:0:{n - 1}:{n}") for i, n in enumerate(sizes)]
    space = Space((*axes, parse_axis("d.x=uniform:2:3")), samples, seed)
    pts = space.points()
    assert len(pts) == len(space) == math.prod(sizes) * samples
    assert len({tuple(p.values()) for p in pts}) == len(pts)  # all distinct
    assert all(2 <= p["d.x"] < 3 for p in pts)
    # the first --vary varies slowest; the samples fastest; sample j has the same draw everywhere
    assert [p["f0.x"] for p in pts] == sorted(p["f0.x"] for p in pts)
    assert {p["d.x"] for p in pts[::samples]} == {pts[0]["d.x"]}


def test_draws_do_not_depend_on_the_grid_and_follow_their_distribution() -> None:
    small = Space((parse_axis("a.b=list:1"), parse_axis("plant.b=normal:1:0.1")), 4000, 7)
    big = Space((parse_axis("a.b=list:1,2,3"), parse_axis("plant.b=normal:1:0.1")), 4000, 7)
    d_small = [p["plant.b"] for p in small.points()]
    assert d_small == [p["plant.b"] for p in big.points()][:4000]  # a grid value added: same draws
    assert np.mean(d_small) == pytest.approx(1.0, abs=4 * 0.1 / math.sqrt(4000))
    assert np.std(d_small) == pytest.approx(0.1, rel=0.05)
    other = Space((parse_axis("plant.b=normal:1:0.1"),), 4000, 8)
    assert [p["plant.b"] for p in other.points()] != d_small  # another seed, other draws


@pytest.mark.parametrize("text, says", [
    ("plant.b", "expected FIELD=SPEC"),
    ("plant.b=lin:1:2", "lin needs A:B:N"),
    ("plant.b=lin:1:2:0", "N must be a positive integer"),
    ("plant.b=lin:1:x:3", "not all numbers"),
    ("plant.b=log:-1:2:3", "positive ends"),
    ("plant.b=range:1:1", "empty"),
    ("plant.b=range:0:5:0", "step cannot be 0"),
    ("plant.b=range:0:2.5", "integers"),
    ("plant.b=list:", "list needs values"),
    ("plant.b=gauss:0:1", "unknown kind 'gauss'"),
    ("plant.b=normal:1:0", "sigma must be positive"),
    ("plant.b=uniform:2:1", "A < B"),
    ("plant.b=lin:nan:1:3", "finite"),
])
def test_a_malformed_spec_is_named(text: str, says: str) -> None:
    with pytest.raises(SpaceError, match=says):
        parse_axis(text)


# -- first principles ------------------------------------------------------------------------

def test_mit_rule_scaling_law_gamma_times_amplitude_squared(tmp_path: Path) -> None:
    """The MIT rule (paper eqs. 24-26) on a linear plant from rest: scaling r by A scales y, y_m,
    e and u by A, so θ moves at γ·A². A run at (γ, A = 2) is the run at (4γ, A = 1) with every
    signal doubled; doubling is exact in binary floating point, so the final θ agree to the bit,
    and both diverge or neither. The sweep also finds the instability large γ·u_c² brings."""
    gammas = "log:1:1e5:21"
    at2 = run_sweep(DEMO, Space((parse_axis(f"{GAMMA}={gammas}"), parse_axis(f"{AMP}=list:2"))),
                    tmp_path / "a2.csv", progress=False)
    four = [4 * g for g in parse_axis(f"{GAMMA}={gammas}").values()]
    at1 = run_sweep(DEMO, Space((parse_axis(f"{GAMMA}=list:{','.join(map(repr, four))}"),)),
                    tmp_path / "a1.csv", bound=5e5, progress=False)  # the bound, in units of A
    assert at2.done == at1.done == 21 and at2.errors == at1.errors == 0
    r2, r1 = read_rows(tmp_path / "a2.csv"), read_rows(tmp_path / "a1.csv")
    assert [r["diverged"] for r in r2] == [r["diverged"] for r in r1]
    assert [r["diverged_at_s"] for r in r2 if r["diverged"]] == \
        [r["diverged_at_s"] for r in r1 if r["diverged"]]
    for a, b in zip(r2, r1, strict=True):
        if not a["diverged"]:
            assert (a["final.theta1"], a["final.theta2"]) == (b["final.theta1"], b["final.theta2"])
            assert a["y_peak"] == 2 * b["y_peak"] and a["iae"] == pytest.approx(2 * b["iae"])
    div = [r[GAMMA] for r in r2 if r["diverged"]]
    calm = [r[GAMMA] for r in r2 if not r["diverged"]]
    assert calm and div and max(calm) < min(div)  # one boundary: large γ·u_c² diverges
    # where it adapts fast enough to converge in 60 s, θ goes to the perfect-following values
    exp = load(DEMO)
    th1, th2 = discrete_ideal(exp.plant_params["a"], exp.plant_params["b"],
                              MracParams(ts=exp.ts, **exp.controller.params))
    fast = [r for r in r2 if not r["diverged"] and r[GAMMA] * 2.0**2 >= 40]
    assert len(fast) >= 5
    assert all(abs(r["final.theta1"] - th1) < 0.01 and abs(r["final.theta2"] - th2) < 0.01
               for r in fast), [(r[GAMMA], r["final.theta1"], r["final.theta2"]) for r in fast]
    stopped = [r["diverged_at_s"] for r in r2 if r["diverged"]]
    assert max(stopped) < 60.0 / 2  # a diverging run stops early, not at the end of the run


@pytest.mark.parametrize("bound", [1e6, math.inf])
def test_divergence_stops_the_c_loop_at_the_tick_the_step_by_step_loop_stops(bound: float) -> None:
    """A diverging run stops at its first tick with y or u beyond the bound or non-finite (an
    infinite bound: non-finite only), on the C batch loop as on the step-by-step one, with the
    same bits and the same outputs (the projection's clamp count included)."""
    from services.algorithms.registry import build_controller, build_plant
    from services.kernels.f64 import mrac_loop
    from services.offline.simulate import simulate

    exp = load(DEMO, {"controller.params.gamma": 3e5})
    # the algorithm's own divergence, as a sweep studies it: the drive's declared range left out
    fast = simulate(exp, bound=bound, declared_range=False)
    slow = simulate(exp, log=lambda key, msg: None, bound=bound, declared_range=False)  # the Python loop
    assert fast.diverged_at is not None and fast.diverged_at == slow.diverged_at
    assert len(fast.y) == fast.diverged_at + 1 < exp.ticks
    assert sorted(fast.outputs) == sorted(slow.outputs)
    for f in fast.outputs:
        assert np.array_equal(fast.outputs[f], slow.outputs[f], equal_nan=True), f
    assert np.array_equal(fast.y, slow.y, equal_nan=True)
    assert np.array_equal(fast.u, slow.u, equal_nan=True)
    last_bad = not (abs(fast.y[-1]) <= bound and abs(fast.u[-1]) <= bound)
    assert last_bad and np.all(np.abs(fast.y[:-1]) <= bound) and np.all(np.abs(fast.u[:-1]) <= bound)
    if bound == math.inf:
        assert not (np.isfinite(fast.y[-1]) and np.isfinite(fast.u[-1]))
    # the kernel itself stops there: it writes no tick after it
    plant = build_plant(exp.plant_model, exp.ts, exp.plant_params)
    ctrl = build_controller("mrac", exp.ts, exp.controller.params)
    r = exp.reference_signal().series(exp.ticks)
    o = mrac_loop(ctrl, plant.phi, plant.gam, plant.load, plant.y0, r, bound)
    assert all(len(v) == fast.diverged_at + 1 for v in o.values())
    assert len(mrac_loop(ctrl, plant.phi, plant.gam, plant.load, plant.y0, r)["y"]) == exp.ticks


@pytest.mark.parametrize("noise", ["list:0,0.01", "list:0.01,0"])
def test_every_row_has_every_final_whichever_loop_ran_it(tmp_path: Path, noise: str) -> None:
    """Noise-free runs take the C batch loop, noisy ones the step-by-step loop: both rows carry
    the same final.* columns, whichever comes first."""
    out = tmp_path / "n.csv"
    run_sweep(DEMO, Space((parse_axis(f"plant.noise_std={noise}"),)), out, progress=False,
              base={"loop.duration": 2.0})
    rows = read_rows(out)
    assert len(rows) == 2 and "final.clamps" in rows[0]
    assert all(r["error"] == "" and r["final.clamps"] == 0 for r in rows), rows


def test_a_run_that_raises_is_a_row_and_the_sweep_goes_on(tmp_path: Path) -> None:
    # each value loads alone; the pair ts = 0.5, duration = 0.2 is no experiment
    out = tmp_path / "e.csv"
    res = run_sweep(DEMO, Space((parse_axis("loop.ts=list:0.01,0.5"),
                                 parse_axis("loop.duration=list:0.2,60"))), out, progress=False)
    rows = read_rows(out)
    assert res.done == 4 and res.errors == 1
    (bad,) = [r for r in rows if r["error"]]
    assert bad["loop.ts"] == 0.5 and bad["loop.duration"] == 0.2
    assert "ExperimentError" in bad["error"] and "at least one sample time" in bad["error"]
    assert all(r["diverged"] == 0 for r in rows if not r["error"])


def test_twin_runs_the_chips_program_in_float64(tmp_path: Path) -> None:
    """`--twin`: the C31 listing on its IEEE-double twin (as `adaptlab compare`). Same program,
    other arithmetic: the θ differ in the digits float32 cannot hold, not more; the twin has
    no cycle model, so no chip counters."""
    sp = Space((parse_axis("controller.mrac.gama=list:3e-14,3e-12"),))
    base = {"loop.duration": 2.0}
    c31 = tmp_path / "c31.csv"
    run_sweep(EXPERIMENTS / "mrac_c31.toml", sp, c31, base=base, progress=False)
    twin = tmp_path / "twin.csv"
    run_sweep(EXPERIMENTS / "mrac_c31.toml", sp, twin, base=base, progress=False, twin=True)
    for a, b in zip(read_rows(c31), read_rows(twin), strict=True):
        assert a["error"] == b["error"] == "" and a["final.theta1"] != b["final.theta1"]
        assert a["final.theta1"] == pytest.approx(b["final.theta1"], rel=3e-3)
        assert "final.cycles" in a and "final.cycles" not in b
    p = adaptlab("sweep", str(DEMO), "--vary", f"{GAMMA}=list:1", "--twin", "--out",
                 str(tmp_path / "x.csv"), check=False)
    assert p.returncode == 2 and "a float64 twin needs an emulated path" in p.stderr


# -- one table whoever runs it ---------------------------------------------------------------

SPACE_ARGS = (f"{GAMMA}=log:0.3:3e4:9", f"{AMP}=list:1,3", "plant.b=normal:1.01:0.1")


def _space() -> Space:
    return Space(tuple(parse_axis(a) for a in SPACE_ARGS), samples=3, seed=11)


@pytest.fixture(scope="module")
def serial_csv(tmp_path_factory: pytest.TempPathFactory) -> Path:
    out = tmp_path_factory.mktemp("serial") / "s.csv"
    res = run_sweep(DEMO, _space(), out, workers=1, progress=False)
    assert res.done == 54 and res.diverged > 0 and res.errors == 0
    return out


@pytest.fixture
def serial(serial_csv: Path) -> bytes:
    return serial_csv.read_bytes()


def test_local_pool_equals_serial(tmp_path: Path, serial: bytes) -> None:
    out = tmp_path / "p.csv"
    res = run_sweep(DEMO, _space(), out, workers=2, chunk=5, progress=False)
    assert res.workers == 2 and out.read_bytes() == serial


def test_dask_local_cluster_in_process_equals_serial(tmp_path: Path, serial: bytes) -> None:
    from distributed import LocalCluster

    # threads in this process, talking over inproc://: no socket at all
    with LocalCluster(n_workers=2, threads_per_worker=1, processes=False,
                      dashboard_address=None) as cluster:
        res = run_sweep(DEMO, _space(), tmp_path / "d.csv", dask=cluster.scheduler_address,
                        chunk=4, progress=False)
    assert res.workers == 2 and (tmp_path / "d.csv").read_bytes() == serial


def test_dask_scheduler_and_two_worker_processes_on_loopback(tmp_path: Path, serial: bytes) -> None:
    port = free_port()
    addr = f"tcp://127.0.0.1:{port}"
    logs = [(tmp_path / f"{n}.log").open("w") for n in ("scheduler", "w1", "w2")]
    procs = [subprocess.Popen([str(VENV_BIN / "dask"), "scheduler", "--host", "127.0.0.1",
                               "--port", str(port), "--no-dashboard"], stdout=logs[0],
                              stderr=subprocess.STDOUT, cwd=tmp_path)]
    try:
        for log in logs[1:]:
            procs.append(subprocess.Popen(
                [str(VENV_BIN / "dask"), "worker", addr, "--nthreads", "1", "--nworkers", "1",
                 "--no-dashboard", "--host", "127.0.0.1", "--death-timeout", "60"],
                stdout=log, stderr=subprocess.STDOUT, cwd=tmp_path))  # cwd: not the repo's
        from distributed import Client
        with Client(addr, timeout="60s") as c:
            wait_until(lambda: len(c.nthreads()) == 2, 90, "two Dask workers")
        p = adaptlab("sweep", str(DEMO), *[a for v in SPACE_ARGS for a in ("--vary", v)],
                     "--samples", "3", "--seed", "11", "--dask", addr, "--chunk", "3",
                     "--out", str(tmp_path / "w.csv"))
        assert f"on Dask at {addr}" in p.stderr and "54 of 54" in p.stderr
    finally:
        for pr in reversed(procs):
            pr.terminate()
        for pr in procs:
            try:
                pr.wait(30)
            except subprocess.TimeoutExpired:
                pr.kill()
                pr.wait()
    assert (tmp_path / "w.csv").read_bytes() == serial


# -- Ctrl-C and resume -----------------------------------------------------------------------

def test_ctrl_c_keeps_the_rows_and_the_same_command_resumes(tmp_path: Path) -> None:
    # the step-by-step loop (u limits) at 20000 ticks a run: ~0.2 s each, 40 runs
    out = tmp_path / "r.csv"
    args = ["sweep", str(DEMO), "--vary", f"{GAMMA}=log:0.1:100:40", "--set", "plant.u_max=50",
            "--set", "loop.duration=200", "--workers", "1", "--chunk", "1", "--out", str(out)]
    cmd = [str(VENV_BIN / "adaptlab"), *args]
    p = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    wait_until(lambda: out.exists() and len(out.read_text().splitlines()) >= 1 + 3, 120, "3 rows")
    p.send_signal(signal.SIGINT)
    _, err = p.communicate(timeout=60)
    assert p.returncode == 130, err
    assert "interrupted" in err and "the same command resumes" in err
    kept = out.read_text().splitlines()
    assert 1 + 3 <= len(kept) < 1 + 40
    t0 = time.monotonic()
    again = adaptlab(*args[:-6], "--workers", "2", "--chunk", "1", "--out", str(out))
    assert f"resuming {out}: {len(kept) - 1} of 40 runs already done" in again.stderr
    assert f"{40 - (len(kept) - 1)} runs in" in again.stderr, again.stderr
    rows = read_rows(out)
    assert [r["run"] for r in rows] == list(range(40))  # each once, in run order
    print(f"interrupted after {len(kept) - 1} rows; resumed the rest in {time.monotonic() - t0:.1f} s")
    job = Job(DEMO.read_text(), str(DEMO), {"plant.u_max": 50, "loop.duration": 200}, 1e6, ())
    for r in (rows[0], rows[len(kept) - 2], rows[-1]):  # before and after the interruption
        direct = run_point(job, r["run"], 0, {GAMMA: r[GAMMA]})
        assert {k: v for k, v in r.items() if isinstance(v, float) and not math.isnan(v)} == \
            {k: float(direct[k]) for k, v in r.items() if isinstance(v, float) and not math.isnan(v)}
    other = adaptlab(*args[:2], "--vary", f"{GAMMA}=log:0.1:100:41", "--out", str(out), check=False)
    assert other.returncode == 2 and "holds a different sweep" in other.stderr


# -- bad input -------------------------------------------------------------------------------

@pytest.mark.parametrize("vary, says", [
    ("plant.bb=lin:1:2:3", "bb"),  # unknown field, named
    ("controller.pid.kp=lin:1:2:3", "no controller named 'pid'"),
    ("loop.ts=normal:0.01:0.005", "mu - 6 sigma"),  # a sample time drawn below 0
    (f"{GAMMA}=lin:-1:1:3", "the first value (-1.0) is refused"),
    ("plant.b=range:5:1", "empty"),
])
def test_bad_sweeps_exit_2_naming_the_field(tmp_path: Path, vary: str, says: str) -> None:
    p = adaptlab("sweep", str(DEMO), "--vary", vary, "--out", str(tmp_path / "x.csv"), check=False)
    assert p.returncode == 2 and says in p.stderr, p.stderr
    assert not (tmp_path / "x.csv").exists()  # refused before any run


def test_the_table_plots_as_a_map_with_the_divergence_fraction(tmp_path: Path, serial_csv: Path
                                                               ) -> None:
    out = serial_csv
    rows = read_rows(out)
    xs, ys, div = grid_of(rows, GAMMA, AMP, "diverged")
    assert len(xs) == 9 and ys == [1, 3]
    for j, g in enumerate(xs):  # each cell: the fraction of its 3 samples that diverged
        for i, a in enumerate(ys):
            cell = [r["diverged"] for r in rows if r[GAMMA] == g and r[AMP] == a]
            assert len(cell) == 3 and div[i, j] == pytest.approx(sum(cell) / 3)
    assert div[1, -1] == 1.0 and div[0, 0] == 0.0  # large γ·A² diverges, small does not
    p = adaptlab("plot", str(out), "-o", str(tmp_path / "m.png"), "--z", "final.theta1")
    assert "map of final.theta1" in p.stdout
    assert (tmp_path / "m.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    bad = adaptlab("plot", str(out), "-o", str(tmp_path / "n.png"), "--z", "nope", check=False)
    assert bad.returncode == 2 and "--z nope: no such column" in bad.stderr


def test_metric_names_are_checked_before_any_run_and_short_names_work(tmp_path: Path) -> None:
    args = ("sweep", str(DEMO), "--vary", f"{GAMMA}=list:1,2", "--set", "loop.duration=2",
            "--workers", "1", "--quiet")
    bad = adaptlab(*args, "--metric", "iae,overshot", "--out", str(tmp_path / "b.csv"),
                   check=False)
    assert bad.returncode == 2 and "--metric: no column overshot" in bad.stderr, bad.stderr
    assert not (tmp_path / "b.csv").exists()  # refused before any run
    ok = adaptlab(*args, "--metric", "overshoot,iae,settling,final.theta1",
                  "--out", str(tmp_path / "g.csv"))
    names = [line.split(":")[0].strip() for line in ok.stdout.splitlines()]
    assert names == ["overshoot_pct", "iae", "settling_s", "final.theta1"], ok.stdout
    assert "(2 of 2)" in ok.stdout.splitlines()[1]


def test_the_saturation_count_is_the_ticks_the_actuator_clipped(tmp_path: Path) -> None:
    """`saturated`: ticks whose commanded u differs from the u the plant applied (counted here
    from the logged messages, not from the count under test); none without limits."""
    from services.core.keys import Keys
    from services.offline.simulate import simulate

    out = tmp_path / "s.csv"
    run_sweep(DEMO, Space((parse_axis("plant.u_max=list:0.8,1e9"),)), out, progress=False,
              base={"loop.duration": 20.0, "controller.params.gamma": 5.0})
    rows = read_rows(out)
    exp = load(DEMO, {"loop.duration": 20.0, "controller.params.gamma": 5.0, "plant.u_max": 0.8})
    keys, logged = Keys(exp.loop), {}
    simulate(exp, log=lambda key, msg: logged.setdefault(key, []).append(msg["u"])
             if key in (keys.u("mrac"), keys.applied) else None)
    clipped = sum(c != a for c, a in zip(logged[keys.u("mrac")], logged[keys.applied], strict=True))
    assert clipped > 0 and rows[0]["saturated"] == clipped, (clipped, rows[0]["saturated"])
    assert rows[1]["saturated"] == 0 and rows[1]["error"] == ""


def test_an_unreachable_dask_scheduler_exits_2_before_anything_is_written(tmp_path: Path) -> None:
    """Nothing listens on the port: exit 2 naming the address, and no table or meta file left
    behind (they were written, empty, before the scheduler was tried)."""
    addr = f"tcp://127.0.0.1:{free_port()}"
    out = tmp_path / "sub" / "d.csv"
    # Dask's own connect timeout (30 s by default) is the wait before giving up: 2 s here
    env = {**os.environ, "DASK_DISTRIBUTED__COMM__TIMEOUTS__CONNECT": "2s"}
    p = adaptlab("sweep", str(DEMO), "--vary", f"{GAMMA}=list:1,2", "--out", str(out),
                 "--dask", addr, "--quiet", check=False, env=env)
    assert p.returncode == 2, p.stderr
    assert f"--dask {addr}: cannot reach the scheduler" in p.stderr
    assert list(tmp_path.rglob("*")) == []
