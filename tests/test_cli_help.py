"""The command line as users expect it: every option of every ``viola-rl`` command and example script has help,
each command's example line parses, ``--help`` ends with it, robosuite's notices stay out unless ``--verbose``,
the command table (docs/cli.md) names the real commands, and a user error is one line.

Nothing here runs a simulator or trains: a command's parser is taken from the function that builds it by
stopping ``argparse`` at its first ``parse_args`` / ``parse_known_args`` call.
"""

from __future__ import annotations

import argparse
import importlib
import os
import re
import shlex
import subprocess
import sys
from collections.abc import Callable, Iterator
from pathlib import Path

import pytest

from viola_rl import cli

REPO = Path(__file__).resolve().parents[1]
EXAMPLES = sorted(str(p.relative_to(REPO)) for p in (REPO / "examples").glob("*.py"))


class _Stop(Exception):
    """Raised in place of parsing, once the parser has been recorded."""


def capture_parser(monkeypatch: pytest.MonkeyPatch, call: Callable[[], object]) -> argparse.ArgumentParser:
    """The first parser ``call()`` asks to parse anything (``call`` stops there: nothing else runs)."""
    seen: list[argparse.ArgumentParser] = []

    def record(self: argparse.ArgumentParser, *args: object, **kwargs: object) -> None:
        seen.append(self)
        raise _Stop

    with monkeypatch.context() as m:
        m.setattr(argparse.ArgumentParser, "parse_args", record)
        m.setattr(argparse.ArgumentParser, "parse_known_args", record)
        with pytest.raises(_Stop):
            call()
    return seen[0]


def parser_of(monkeypatch: pytest.MonkeyPatch, name: str) -> argparse.ArgumentParser:
    module_name, func_name, *_ = cli.COMMANDS[name]
    func = getattr(importlib.import_module(module_name), func_name)
    return capture_parser(monkeypatch, lambda: func([]))


def example_parser(monkeypatch: pytest.MonkeyPatch, load_script, path: str) -> argparse.ArgumentParser:
    module = load_script(path)
    return capture_parser(monkeypatch, lambda: module.main([]))


def walk(parser: argparse.ArgumentParser) -> Iterator[argparse.ArgumentParser]:
    """``parser`` and its subcommands' parsers (``viola-rl initial-states generate`` ...), depth first."""
    yield parser
    for action in parser._actions:
        if isinstance(action, argparse._SubParsersAction):
            for sub in action.choices.values():
                yield from walk(sub)


def without_help(parser: argparse.ArgumentParser) -> list[str]:
    """Every option, positional and subcommand of ``parser`` (and below) whose help is missing or blank."""
    missing = []
    for p in walk(parser):
        p.format_help()  # renders: a stray % in a help text fails here, not in front of a user
        for action in p._actions:
            if action.help is argparse.SUPPRESS:
                continue
            name = "/".join(action.option_strings) or action.metavar or action.dest
            if not str(action.help or "").strip():
                missing.append(f"{p.prog}: {name}")
            if isinstance(action, argparse._SubParsersAction):
                missing += [
                    f"{p.prog}: {c.dest}" for c in action._choices_actions if not (c.help or "").strip()
                ]
    return missing


# ------------------------------------------------------------------------------------ help on every option
@pytest.mark.parametrize("name", sorted(cli.COMMANDS))
def test_every_option_of_every_command_has_help(name, monkeypatch):
    parser = parser_of(monkeypatch, name)
    assert parser.prog == f"viola-rl {name}"
    assert without_help(parser) == []


@pytest.mark.parametrize("path", EXAMPLES)
def test_every_option_of_every_example_has_help(path, monkeypatch, load_script):
    assert without_help(example_parser(monkeypatch, load_script, path)) == []


# ------------------------------------------------------------------------------------ example lines
@pytest.mark.parametrize("name", sorted(cli.COMMANDS))
def test_each_commands_example_line_parses(name, monkeypatch):
    example = cli.COMMANDS[name][3]
    words = shlex.split(example)
    assert words[: 1 + len(name.split())] == ["viola-rl", *name.split()], example
    parser = parser_of(monkeypatch, name)
    parser.parse_args(words[1 + len(name.split()) :])  # parse only: a usage error exits 2 and fails the test


@pytest.mark.parametrize("path", EXAMPLES)
def test_each_examples_example_line_parses(path, monkeypatch, load_script):
    parser = example_parser(monkeypatch, load_script, path)
    lines = (parser.epilog or "").splitlines()
    assert lines and lines[0] == "example:", f"{path}: no example line in its --help"
    words = shlex.split(lines[1])
    assert words[:2] == ["python", path]
    parser.parse_args(words[2:])


@pytest.mark.parametrize(
    "argv", [["collect", "--help"], ["dataset", "info", "--help"], ["initial-states", "-h"]]
)
def test_help_ends_with_the_example_line(argv, capsys):
    name = cli._resolve(argv)[0]
    assert cli.main(argv) == 0
    out = capsys.readouterr().out
    example = cli.COMMANDS[name][3]
    assert out.rstrip().endswith(f"example:\n  {example}") and out.count(example) == 1
    assert "--help" in out  # the command's own help came first


# ------------------------------------------------------------------------------------ subprocesses
def _run(*argv: str) -> subprocess.CompletedProcess:
    env = {k: v for k, v in os.environ.items() if k != "VIOLA_RL_VERBOSE"}
    return subprocess.run(
        [sys.executable, "-m", "viola_rl", *argv],
        cwd=REPO,
        env=env,
        capture_output=True,
        text=True,
        timeout=120,
    )


def _notices(proc: subprocess.CompletedProcess) -> list[str]:
    return [line for line in (proc.stdout + proc.stderr).splitlines() if "[robosuite" in line]


def test_dataset_info_prints_no_robosuite_notice(tmp_path):
    from viola_rl.data import write_synthetic

    path = write_synthetic(tmp_path / "tiny.hdf5", [3, 4], image_size=8)
    proc = _run("dataset", "info", "--dataset", str(path))
    assert proc.returncode == 0, proc.stderr
    assert "demos: 2" in proc.stdout and _notices(proc) == []


def test_robosuite_notices_only_with_verbose():
    """``dataset info`` never imports robosuite, so the notices are checked on ``scenes``, which imports
    viola_envs (and with it robosuite) before it parses ``--help``."""
    quiet = _run("scenes", "--help")
    assert quiet.returncode == 0 and _notices(quiet) == [], quiet.stderr
    loud = _run("--verbose", "scenes", "--help")
    assert loud.returncode == 0 and _notices(loud), loud.stderr


def test_a_user_error_is_one_line_and_debug_shows_the_traceback():
    proc = _run("train", "--dataset", "/nonexistent.hdf5")
    assert proc.returncode == 1
    lines = proc.stderr.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("viola-rl train: error:"), proc.stderr
    assert "/nonexistent.hdf5" in lines[0] and "Traceback" not in proc.stderr
    debug = _run("--debug", "train", "--dataset", "/nonexistent.hdf5")
    assert debug.returncode != 0 and "Traceback" in debug.stderr and "FileNotFoundError" in debug.stderr


def test_an_unknown_task_is_refused_by_argparse(tmp_path, capsys):
    assert cli.main(["collect", "--task", "nosuch", "--dataset", str(tmp_path / "d.hdf5")]) == 2
    err = capsys.readouterr().err
    assert "invalid choice: 'nosuch'" in err and "sorting" in err
    assert not (tmp_path / "d.hdf5").exists()


# ------------------------------------------------------------------------------------ the command table
def _readme_commands() -> list[str]:
    """The command of every ``viola-rl ...`` in the first column of the command table (docs/cli.md, which the
    README links to)."""
    assert "docs/cli.md" in (REPO / "README.md").read_text()
    text = (REPO / "docs" / "cli.md").read_text()
    rows = [line for line in text.splitlines() if line.startswith("| `viola-rl")]
    assert rows, "no command table in docs/cli.md"
    names = []
    for row in rows:
        first = re.split(r"(?<!\\)\|", row)[1]
        for snippet in re.findall(r"`(viola-rl [^`]*)`", first):
            resolved = cli._resolve(snippet.split()[1:])
            assert resolved is not None, f"docs/cli.md names no real command: {snippet!r}"
            names.append(resolved[0])
    return names


def test_command_table_matches_the_commands(capsys):
    names = _readme_commands()
    assert sorted(set(names)) == sorted(cli.COMMANDS)
    assert cli.main(["--help"]) == 0
    out = capsys.readouterr().out
    assert all(name in out for name in names)


# ------------------------------------------------------------------------------------ one vocabulary
SHARED = (
    "--task",
    "--variant",
    "--dataset",
    "--out",
    "--workers",
    "--threads",
    "--seed",
    "--device",
    "--preset",
)


def test_shared_options_have_one_kind_everywhere(monkeypatch, load_script):
    """The same option name means the same kind of value in every command and example: its type, and its
    choices where it has them (a default may differ where the thing differs, e.g. the folder --out names)."""
    parsers = [parser_of(monkeypatch, name) for name in cli.COMMANDS]
    parsers += [example_parser(monkeypatch, load_script, path) for path in EXAMPLES]
    kinds: dict[str, set] = {flag: set() for flag in SHARED}
    choices: dict[str, set] = {flag: set() for flag in SHARED}
    for parser in parsers:
        for p in walk(parser):
            for action in p._actions:
                for flag in set(action.option_strings) & set(SHARED):
                    kinds[flag].add(getattr(action.type, "__name__", "str") if action.type else "str")
                    if action.choices:  # "all" is the several-valued form's extra (initial-states)
                        choices[flag].add(frozenset(action.choices) - {"all"})
    assert {flag: k for flag, k in kinds.items() if len(k) > 1} == {}
    assert {flag: c for flag, c in choices.items() if len(c) > 1} == {}
    for flag in ("--dataset", "--task"):
        assert kinds[flag], f"no command takes {flag}"
