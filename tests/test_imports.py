"""Every module of ``services`` imports on its own, no two modules import each other in a circle,
and no layer imports one above it (docs/architecture.md).

The import graph is read from the source (ast), so an import inside a function counts as much as
one at the top: a circle closed through a lazy import still ties the two modules together, it
only hides until the function runs. ``importlib.import_module`` with a literal (or an f-string,
matched against the module names) counts too. Left out are the ``__main__`` shims
(``python -m services...``), which only call the CLI.
"""

from __future__ import annotations

import ast
import json
import pkgutil
import re
import subprocess
import sys
from pathlib import Path

import services

ROOT = Path(services.__file__).resolve().parent

# run in a fresh interpreter: for each module, forget every services module imported so far and
# import it anew, so each one is the first import of its process (its own imports must suffice)
_IMPORT_EACH = """
import importlib, json, sys, traceback
failed = {}
for name in json.loads(sys.argv[1]):
    for m in [m for m in sys.modules if m == "services" or m.startswith("services.")]:
        del sys.modules[m]
    try:
        importlib.import_module(name)
    except BaseException:
        failed[name] = traceback.format_exc(limit=-3)
print(json.dumps(failed))
"""


def modules() -> dict[str, Path]:
    """Every module under services/ by dotted name (packages as their __init__.py)."""
    out = {"services": ROOT / "__init__.py"}
    for info in pkgutil.walk_packages([str(ROOT)], prefix="services."):
        if info.name.rsplit(".", 1)[-1] == "__main__":
            continue
        rel = Path(*info.name.split(".")[1:])
        path = ROOT / rel / "__init__.py" if info.ispkg else (ROOT / rel).with_suffix(".py")
        if path.exists():  # the cffi extension (services.kernels._ckernels) has no source
            out[info.name] = path
    return out


def _resolve(name: str, node: ast.ImportFrom) -> str:
    if node.level == 0:
        return node.module or ""
    is_pkg = MODULES[name].name == "__init__.py"
    base = name.split(".")
    base = base[: len(base) - node.level + (1 if is_pkg else 0)]
    return ".".join(base + ([node.module] if node.module else []))


def _targets(name: str, tree: ast.AST) -> set[str]:
    """The services modules that ``name``'s import statements (anywhere in the file) load."""
    found: set[str] = set()
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            found.update(a.name for a in node.names)
        elif isinstance(node, ast.ImportFrom):
            mod = _resolve(name, node)
            for a in node.names:  # `from pkg import sub` loads pkg.sub when that is a module
                found.add(f"{mod}.{a.name}" if f"{mod}.{a.name}" in MODULES else mod)
        elif (isinstance(node, ast.Call) and node.args
              and getattr(node.func, "attr", getattr(node.func, "id", None)) == "import_module"):
            arg = node.args[0]
            if isinstance(arg, ast.Constant) and isinstance(arg.value, str):
                found.add(arg.value)
            elif isinstance(arg, ast.JoinedStr):  # f"services.{cmd}.service": every match
                pat = "".join(re.escape(v.value) if isinstance(v, ast.Constant) else r"[^.]+"
                              for v in arg.values)
                found.update(m for m in MODULES if re.fullmatch(pat, m))
    return {m for m in found if m in MODULES and m != name}


def graph() -> dict[str, set[str]]:
    return {name: _targets(name, ast.parse(path.read_text(), str(path)))
            for name, path in MODULES.items()}


def cycles(g: dict[str, set[str]]) -> list[list[str]]:
    """The strongly connected components of more than one module (Tarjan), each as one circle
    through its modules (a path that comes back to its start)."""
    index: dict[str, int] = {}
    low: dict[str, int] = {}
    stack: list[str] = []
    on: set[str] = set()
    comps: list[set[str]] = []

    def visit(v: str) -> None:
        index[v] = low[v] = len(index)
        stack.append(v)
        on.add(v)
        for w in sorted(g[v]):
            if w not in index:
                visit(w)
                low[v] = min(low[v], low[w])
            elif w in on:
                low[v] = min(low[v], index[w])
        if low[v] == index[v]:
            comp = set()
            while True:
                w = stack.pop()
                on.discard(w)
                comp.add(w)
                if w == v:
                    break
            if len(comp) > 1:
                comps.append(comp)

    sys.setrecursionlimit(max(sys.getrecursionlimit(), 10 * len(g)))
    for v in sorted(g):
        if v not in index:
            visit(v)
    return [_circle(g, comp) for comp in comps]


def _circle(g: dict[str, set[str]], comp: set[str]) -> list[str]:
    """A shortest path from the component's first module back to itself, inside the component."""
    start = min(comp)
    prev: dict[str, str] = {}
    frontier = [start]
    while frontier:
        nxt = []
        for v in frontier:
            for w in sorted(g[v] & comp):
                if w == start:
                    path = [v]
                    while path[-1] != start:
                        path.append(prev[path[-1]])
                    return [start, *reversed(path[:-1]), start]
                if w not in prev:
                    prev[w] = v
                    nxt.append(w)
        frontier = nxt
    raise AssertionError(f"{sorted(comp)} is no cycle")


MODULES = modules()


def test_the_walk_finds_the_modules():
    # the walk reaches every layer (else the tests below would pass on nothing)
    for name in ("services", "services.cli", "services.cliutil", "services.algorithms.registry",
                 "services.algorithms.chips.c31_mrac", "services.kernels.c31",
                 "services.controller.service", "services.offline.simulate",
                 "services.logger.mcap_io"):
        assert name in MODULES, name
    assert not any(n.endswith("__main__") for n in MODULES)
    n_files = sum(1 for p in ROOT.rglob("*.py") if p.name != "__main__.py")
    assert len(MODULES) == n_files


def test_every_module_imports_first_in_a_fresh_interpreter():
    p = subprocess.run([sys.executable, "-c", _IMPORT_EACH, json.dumps(sorted(MODULES))],
                       capture_output=True, text=True, timeout=600, cwd=ROOT.parent)
    assert p.returncode == 0, p.stderr
    failed = json.loads(p.stdout.strip().splitlines()[-1])
    assert not failed, "\n".join(f"{name}:\n{tb}" for name, tb in failed.items())


def test_no_import_cycle():
    found = cycles(graph())
    assert not found, "import cycles:\n" + "\n".join(" -> ".join(c) for c in found)


LAYERS = {"kernels": 0, "algorithms": 1, "core": 2}  # docs/architecture.md; the rest is 3


def _layer(name: str) -> int:
    parts = name.split(".")
    return LAYERS.get(parts[1], 3) if len(parts) > 1 else 3


def test_no_module_imports_a_layer_above_its_own():
    """kernels < algorithms < core < services and tools (docs/architecture.md)."""
    up = [f"{a} -> {b}" for a, targets in sorted(graph().items()) for b in sorted(targets)
          if _layer(b) > _layer(a)]
    assert not up, "imports of a higher layer:\n" + "\n".join(up)


def test_the_cycle_finder_finds_a_lazy_circle():
    # a -> b at the top, b -> c -> a inside functions; d -> a only leads into it
    g = {"a": {"b"}, "b": {"c"}, "c": {"a"}, "d": {"a"}, "e": set()}
    assert cycles(g) == [["a", "b", "c", "a"]]
    assert cycles({"a": {"b"}, "b": set()}) == []
    tree = ast.parse("def f():\n    from services.cli import main\n")
    assert _targets("services.tools", tree) == {"services.cli"}


def private_reads(tree: ast.AST) -> list[tuple[int, str]]:
    """``x._name`` where ``x`` is not ``self`` or ``cls``: a read of another object's private
    attribute (dunders are Python's, not private)."""
    return sorted((n.lineno, ast.unparse(n)) for n in ast.walk(tree)
                  if isinstance(n, ast.Attribute) and n.attr.startswith("_")
                  and not n.attr.startswith("__")
                  and not (isinstance(n.value, ast.Name) and n.value.id in ("self", "cls")))


def test_no_module_reads_another_objects_private_attribute():
    """A module uses what another offers publicly (services/ and bench/, docs/architecture.md)."""
    files = [*MODULES.values(), *sorted((ROOT.parent / "bench").glob("*.py"))]
    found = [f"{p.relative_to(ROOT.parent)}:{line}: {text}" for p in files
             for line, text in private_reads(ast.parse(p.read_text(), str(p)))]
    assert not found, "private attributes read from outside:\n" + "\n".join(found)


def test_the_private_read_finder_finds_one():
    tree = ast.parse("self._a\ncls._b\nx.__dict__\nchip()._m\nobj._s.ram\n")
    assert private_reads(tree) == [(4, "chip()._m"), (5, "obj._s")]


# The metrics the code once held twice or more have one home each (docs/architecture.md: "A
# metric: services/offline/metrics.py, once"); elsewhere a function of such a name may only wrap it.
METRIC_HOMES = {
    r"overshoot|plateau|ffill|forward_fill|_hold$|nanmax|finite_max|static_gain|bstar":
        "services.offline.metrics",
    r"zoh": "services.algorithms.discretize",
}


def _home_functions(home: str) -> set[str]:
    tree = ast.parse(MODULES[home].read_text())
    return {n.name for n in tree.body if isinstance(n, ast.FunctionDef)}


def test_each_metric_is_written_once():
    copies = []
    for pattern, home in METRIC_HOMES.items():
        own = _home_functions(home)
        for name, path in MODULES.items():
            if name == home:
                continue
            for node in ast.parse(path.read_text()).body:
                if not (isinstance(node, ast.FunctionDef) and re.search(pattern, node.name)):
                    continue
                called = {c.func.id if isinstance(c.func, ast.Name) else getattr(c.func, "attr", "")
                          for c in ast.walk(node) if isinstance(c, ast.Call)}
                if not called & own:
                    copies.append(f"{name}.{node.name} (its home: {home})")
    assert not copies, "a metric computed again instead of called:\n" + "\n".join(copies)


MAX_FUNCTION_LINES = 60  # issue 22: a function a reader takes in at once
MAX_PLANT_SERVICE_LINES = 250  # issue 22: the loop's service a thin shell around the kernel


def long_functions(tree: ast.AST, limit: int) -> list[tuple[int, str, int]]:
    """(line, name, length) of every function or method longer than ``limit`` lines."""
    return sorted((n.lineno, n.name, n.end_lineno - n.lineno + 1) for n in ast.walk(tree)
                  if isinstance(n, (ast.FunctionDef, ast.AsyncFunctionDef))
                  and n.end_lineno - n.lineno + 1 > limit)


def test_no_function_in_services_is_over_60_lines():
    found = [f"{p.relative_to(ROOT.parent)}:{line}: {name} ({n} lines)"
             for p in sorted(ROOT.rglob("*.py"))
             for line, name, n in long_functions(ast.parse(p.read_text(), str(p)),
                                                 MAX_FUNCTION_LINES)]
    assert not found, "functions over 60 lines:\n" + "\n".join(found)


def test_the_long_function_finder_finds_one():
    body = "\n".join(f"        x{i} = {i}" for i in range(60))
    tree = ast.parse(f"def short():\n    pass\n\nclass C:\n    def long(self):\n{body}\n")
    assert long_functions(tree, MAX_FUNCTION_LINES) == [(5, "long", 61)]


def test_the_plant_service_is_a_thin_shell():
    text = (ROOT / "plant" / "service.py").read_text()
    assert len(text.splitlines()) < MAX_PLANT_SERVICE_LINES
    # the kernel decides: the plant service imports it and never moves the owner's epoch itself
    assert re.search(r"^from services\.core import .*\bloop\b", text, re.M), "no kernel import"


def test_the_owners_epoch_moves_in_the_kernel_only():
    """One file advances the epoch (services/core/loop.py); the executors read what it decides."""
    moves = re.compile(r"epoch\s*(\+=|=\s*[\w.]*epoch\s*\+)")
    where = sorted(str(p.relative_to(ROOT.parent)) for p in ROOT.rglob("*.py")
                   if moves.search(p.read_text()))
    assert where == ["services/core/loop.py"], where
