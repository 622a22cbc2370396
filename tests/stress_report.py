"""The junit side of tests/stress.sh.

    stress_report.py collect RUN_DIR    write RUN_DIR/failures/<test>.txt for each failed test
    stress_report.py table OUT N        the per-test failure table over OUT/1..N and run times
"""

from __future__ import annotations

import re
import sys
import xml.etree.ElementTree as ET
from pathlib import Path


def test_id(case: ET.Element) -> str:
    cls, name = case.get("classname", ""), case.get("name", "")
    parts = cls.split(".")
    # classname "tests.test_x" or "tests.test_x.TestClass" -> tests/test_x.py[::TestClass]
    for j in range(len(parts), 0, -1):
        if Path(*parts[:j]).with_suffix(".py").exists():
            return "::".join(["/".join(parts[:j]) + ".py", *parts[j:], name])
    return f"{cls}::{name}"


def failed(junit: Path) -> list[tuple[str, str, ET.Element, ET.Element]]:
    """(test id, "failure" or "error", the testcase, its failure/error element) per problem."""
    out = []
    for case in ET.parse(junit).getroot().iter("testcase"):
        for tag in ("failure", "error"):
            for el in case.findall(tag):
                out.append((test_id(case), tag, case, el))
    return out


def first_line(el: ET.Element) -> str:
    msg = (el.get("message") or (el.text or "").strip() or "?").strip()
    line = msg.splitlines()[0] if msg else "?"
    return line if len(line) <= 150 else line[:147] + "..."


def collect(run: Path) -> None:
    junit = run / "junit.xml"
    if not junit.exists():
        return
    fdir = run / "failures"
    for tid, tag, case, el in failed(junit):
        fdir.mkdir(exist_ok=True)
        name = re.sub(r"[^\w.-]+", "_", tid)
        parts = [f"{tid}  ({tag}, {case.get('time')} s)", f"message: {el.get('message')}", "",
                 el.text or ""]
        for sect in ("system-out", "system-err"):
            for s in case.findall(sect):
                parts += [f"----- {sect} -----", s.text or ""]
        (fdir / f"{name}.{tag}.txt").write_text("\n".join(parts))


def table(out: Path, n: int) -> None:
    counts: dict[str, int] = {}
    first: dict[str, str] = {}
    runs: list[str] = []
    for i in range(1, n + 1):
        run = out / str(i)
        res = (run / "result").read_text().split() if (run / "result").exists() else ["?", "0"]
        rc, wall = res[0], float(res[1])
        junit = run / "junit.xml"
        problems = failed(junit) if junit.exists() else []
        tests = ""
        if junit.exists():
            root = ET.parse(junit).getroot()
            suite = root if root.tag == "testsuite" else root.find("testsuite")
            if suite is not None:
                tests = (f"{suite.get('tests')} tests, {suite.get('failures')} failed, "
                         f"{suite.get('errors')} errors, {suite.get('skipped')} skipped")
        else:
            tests = "no junit.xml"
        runs.append(f"  run {i:>3}: {wall:7.1f} s  exit {rc:>3}  {tests}")
        seen = set()
        for tid, tag, _case, el in problems:
            key = tid if tag == "failure" else f"{tid} [{tag}]"
            if key in seen:
                continue
            seen.add(key)
            counts[key] = counts.get(key, 0) + 1
            first.setdefault(key, f"run {i}: {first_line(el)}")
    if counts:
        w = max(len(k) for k in counts)
        print(f"{'test':<{w}}  fails  first failure")
        for key in sorted(counts, key=lambda k: (-counts[k], k)):
            print(f"{key:<{w}}  {counts[key]:>2}/{n:<2}  {first[key]}")
    else:
        print(f"no test failed in {n} runs")
    print("runs:")
    print("\n".join(runs))
    walls = [float((out / str(i) / "result").read_text().split()[1])
             for i in range(1, n + 1) if (out / str(i) / "result").exists()]
    if walls:
        print(f"wall time: min {min(walls):.1f} s, mean {sum(walls) / len(walls):.1f} s, "
              f"max {max(walls):.1f} s")


def main(argv: list[str]) -> int:
    if len(argv) == 2 and argv[0] == "collect":
        collect(Path(argv[1]))
    elif len(argv) == 3 and argv[0] == "table":
        table(Path(argv[1]), int(argv[2]))
    else:
        print(__doc__, file=sys.stderr)
        return 2
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
