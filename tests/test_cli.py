from __future__ import annotations

import importlib

import pytest

from viola_rl import cli


def test_help_lists_every_command(capsys):
    assert cli.main(["--help"]) == 0
    out = capsys.readouterr().out
    for name in cli.COMMANDS:
        assert name in out


def test_unknown_command_names_valid_ones(capsys):
    assert cli.main(["frobnicate"]) == 2
    err = capsys.readouterr().err
    assert "frobnicate" in err and "collect" in err and "rpn" in err


@pytest.mark.parametrize("name", sorted(cli.COMMANDS))
def test_every_command_resolves_to_a_function(name):
    module_name, func_name, *_ = cli.COMMANDS[name]
    module = importlib.import_module(module_name)
    assert callable(getattr(module, func_name))


def test_two_word_commands_are_resolved_before_one_word():
    assert cli._resolve(["rpn", "recall", "--k", "20"]) == ("rpn recall", ["--k", "20"])
    assert cli._resolve(["collect", "--n", "3"]) == ("collect", ["--n", "3"])
    assert cli._resolve(["rpn"]) is None
