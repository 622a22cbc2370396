"""One resolved experiment for the whole loop (issue 23): `up` applies its flags once and writes
the result next to the log; every service reads that file, announces its hash, and the plant
refuses a loop whose services disagree."""

from __future__ import annotations

import re
import subprocess
import tomllib
from pathlib import Path

import pytest
from conftest import EXPERIMENTS, REPO, adaptlab, spawn, terminate_all

from services.core.experiment import digest, disagreeing, dumps, load, loads, resolved

SERVICES = ("plant", "reference", "logger", "controller_slow", "controller_fast")


@pytest.mark.parametrize("path", sorted(EXPERIMENTS.glob("*.toml")), ids=lambda p: p.stem)
def test_the_resolved_file_reads_back_as_the_same_document(path: Path) -> None:
    doc = tomllib.loads(path.read_text())
    assert tomllib.loads(dumps(doc)) == doc


def test_the_hash_follows_the_run_not_the_spelling() -> None:
    text = (EXPERIMENTS / "mrac_swap.toml").read_text()
    exp = loads(text, "a.toml")
    # the same run: another file name, timing lockstep written out or left to its default
    assert loads(text, "b.toml").digest() == exp.digest() == exp.digest("lockstep")
    assert loads(text.replace('owner = "slow"', 'owner = "slow"\ntiming = "lockstep"', 1),
                 "a.toml").digest() == exp.digest()
    # another run: the timing (a flag or the file), any --set
    assert exp.digest("realtime") != exp.digest()
    assert loads(text, "a.toml", {"controller.fast.gamma": 2.5}).digest() != exp.digest()
    doc = resolved(exp, "realtime", "x.mcap")
    assert doc["loop"]["timing"] == "realtime" and doc["logger"]["out"] == "x.mcap"
    assert loads(dumps(doc), "r.toml").digest() == digest(doc, "realtime") == \
        loads(dumps(resolved(exp, None, "x.mcap")), "r.toml").digest("realtime")


def test_a_service_of_another_experiment_is_named() -> None:
    needed = {"controller/slow", "reference"}
    assert disagreeing("aa", {"controller/slow": {"aa"}, "reference": {"aa"}}, needed) is None
    why = disagreeing("aa", {"controller/slow": {"bb"}, "reference": {"aa"}}, needed)
    assert why is not None and "controller/slow runs bb" in why and "reference" not in why
    why = disagreeing("aa", {"controller/slow": {"aa", "bb"}}, needed)  # two of one name; none
    assert "controller/slow runs aa, bb" in why and "reference runs no announced experiment" in why


def _hashes(logs: Path) -> dict[str, tuple[str, str]]:
    """Service -> (hash, timing) from the line each logs at start."""
    out = {}
    for svc in SERVICES:
        m = re.search(r"experiment ([0-9a-f]{16}): .*, loop 'mrac_swap', (\w+),",
                      (logs / f"{svc}.log").read_text())
        assert m, (svc, (logs / f"{svc}.log").read_text()[-2000:])
        out[svc] = (m.group(1), m.group(2))
    return out


def test_every_service_of_up_runs_the_experiment_its_flags_make(tmp_path: Path) -> None:
    """--timing, --set and --out change the experiment: each service reports the same hash and
    timing, that of the file with those flags applied, which the resolved file holds."""
    out = tmp_path / "r.mcap"
    adaptlab("up", "experiments/mrac_swap.toml", "--timing", "realtime", "--set", "loop.duration=0.5",
             "--set", "controller.fast.gamma=3.5", "--port", "0", "--out", str(out), timeout=180)
    logs = tmp_path / "r.logs"
    want = load(EXPERIMENTS / "mrac_swap.toml", {"loop.duration": 0.5, "controller.fast.gamma": 3.5})
    want_hash = digest(resolved(want, "realtime", str(out)), "realtime")
    assert set(_hashes(logs).values()) == {(want_hash, "realtime")}
    run = load(logs / "experiment.toml")
    assert run.mode == "realtime" and run.ticks == 50 and run.logger_out == str(out)
    assert {c.name: c.params["gamma"] for c in run.controllers} == {"slow": 0.5, "fast": 3.5}


def test_the_plant_refuses_a_controller_of_another_experiment(tmp_path: Path, router: str) -> None:
    exp = str(EXPERIMENTS / "mrac_demo.toml")
    common = ["-c", str(REPO / "deploy" / "service.json5"), "-e", router]
    procs = [spawn("reference", exp, *common, stderr=subprocess.DEVNULL),
             spawn("controller", exp, *common, "--set", "controller.params.gamma=123.0",
                   stderr=subprocess.DEVNULL)]
    try:
        plant = spawn("plant", exp, *common, stderr=subprocess.PIPE, text=True)
        _, err = plant.communicate(timeout=120)
    finally:
        terminate_all(procs)
    assert plant.returncode == 2, err
    mine = load(exp).digest()
    line = err.strip().splitlines()[-1]
    assert line.startswith(f"adaptlab: refused: the plant runs experiment {mine}, but "
                           "controller/mrac runs "), err
    assert "reference" not in line and "Traceback" not in err
