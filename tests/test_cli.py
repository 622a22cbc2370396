"""CLI conventions (issue 21, item 4; issue 22): --version, bad arguments exit 2 in one line with
no traceback, and the command line is one table whose functions stay short."""

from __future__ import annotations

import pytest
from conftest import EXPERIMENTS, adaptlab

import services
from services import cli


@pytest.mark.parametrize("flag", ["--version", "-V"])
def test_version_prints_the_version_and_exits_0(flag: str) -> None:
    p = adaptlab(flag, check=False)
    assert p.returncode == 0, p.stderr
    assert p.stdout.strip() == f"adaptlab {services.__version__}"


@pytest.mark.parametrize("args", [
    ["simulate", str(EXPERIMENTS / "mrac_demo.toml"), "--set", "loop.duration"],
    ["simulate", str(EXPERIMENTS / "mrac_demo.toml"), "--set", "=5"],
    ["set", "mrac", "plant", "b"],  # refused before any bus is asked
    ["simulate"],
    ["no-such-command"],
    ["summary"],
])
def test_every_bad_argument_exits_2_in_one_line(args: list[str]) -> None:
    p = adaptlab(*args, check=False)
    assert p.returncode == 2, (args, p.returncode, p.stderr)
    assert "Traceback" not in p.stderr
    last = p.stderr.strip().splitlines()[-1]  # argparse prints its usage first, then the line
    assert last.startswith("adaptlab"), p.stderr


def test_the_commands_are_one_table() -> None:
    """Every command the parser knows is in COMMANDS and runs through it (issue 22; the length
    of its functions is test_imports' rule for all of services/)."""
    names = {c.name for c in cli.COMMANDS}
    sub = next(a for a in cli.build_parser()._actions if a.dest == "command")  # noqa: SLF001
    assert set(sub.choices) == names
    assert all((c.run is None) != (not c.own) for c in cli.COMMANDS)


def test_one_commands_parser_is_that_command_of_the_whole_one() -> None:
    """main() declares only the command it runs (build_parser(only=...)): each command's
    arguments, help and defaults are those of the whole parser's."""
    def subparsers(ap) -> dict:
        return next(a for a in ap._actions if a.dest == "command").choices  # noqa: SLF001

    whole = subparsers(cli.build_parser())
    for c in cli.COMMANDS:
        (name, one), = subparsers(cli.build_parser(c.name)).items()
        assert name == c.name
        assert one.format_help() == whole[name].format_help(), name
        assert [(a.dest, a.option_strings, a.default, a.nargs, a.choices, a.required)
                for a in one._actions] == [  # noqa: SLF001
                (a.dest, a.option_strings, a.default, a.nargs, a.choices, a.required)
                for a in whole[name]._actions], name  # noqa: SLF001


def test_ups_progress_shows_the_rate_of_the_last_second(monkeypatch: pytest.MonkeyPatch,
                                                       capsys: pytest.CaptureFixture[str]) -> None:
    """100 ticks/s for 10 s, then 1000 ticks/s: the line says 1000, not the mean since launch."""
    from services import launcher

    clock = [0.0]
    monkeypatch.setattr(launcher.time, "monotonic", lambda: clock[0])
    last: list = [-1.0, 0.0]
    done = 0
    for i in range(25):
        clock[0] = i * 0.5
        done = 50 * i if i <= 20 else 1000 + 500 * (i - 20)
        launcher._progress(done, 4000, 0.0, last)
    lines = [ln for ln in capsys.readouterr().err.splitlines() if "ticks/s" in ln]
    assert lines and lines[-1].split()[-2] == "1000", lines  # the mean since launch: 250
