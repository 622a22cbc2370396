"""The Python API (issue 21, item 6): `import adaptlab` from any folder, and every docstring
example of adaptlab/__init__.py run as written (doctest)."""

from __future__ import annotations

import doctest
import os
import subprocess
import sys
from pathlib import Path

import pytest
from conftest import EXPERIMENTS

import adaptlab


def test_import_from_another_folder_gives_the_version_and_simulate(tmp_path: Path) -> None:
    code = ("import adaptlab, services; print(adaptlab.__version__ == services.__version__, "
            "callable(adaptlab.simulate), adaptlab.__file__)")
    env = {k: v for k, v in os.environ.items() if k != "PYTHONPATH"}
    p = subprocess.run([sys.executable, "-c", code], cwd=tmp_path, env=env, capture_output=True,
                       text=True, timeout=120, check=True)
    same, has_sim, where = p.stdout.split()
    assert (same, has_sim) == ("True", "True") and Path(where).parent.name == "adaptlab"


def test_the_docstring_examples_run(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    (tmp_path / "experiments").symlink_to(EXPERIMENTS)
    (tmp_path / "runs").mkdir()
    monkeypatch.chdir(tmp_path)
    res = doctest.testmod(adaptlab, optionflags=doctest.ELLIPSIS)
    assert res.attempted >= 10 and res.failed == 0
    assert (tmp_path / "runs" / "api_lagrange.png").stat().st_size > 0
