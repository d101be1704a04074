"""The ``dsmc-esr`` console script: every command reaches its module's main."""

import importlib

import pytest

from experiments import cli


def test_every_command_has_a_main_and_the_help_lists_it(capsys):
    for module, _ in cli.COMMANDS.values():
        assert callable(importlib.import_module(module).main)
    assert cli.main(["--help"]) == 0
    out = capsys.readouterr().out
    assert all(name in out for name in cli.COMMANDS)


def test_a_command_gets_its_arguments_and_bad_ones_exit_2(capsys):
    assert cli.main([]) == 2
    assert cli.main(["swep"]) == 2
    assert "error: unknown command 'swep'" in capsys.readouterr().err
    assert cli.main(["start-cells", "no-such-folder"]) == 2
    assert capsys.readouterr().err.startswith("error:")
    with pytest.raises(SystemExit) as stop:
        cli.main(["sweep", "--help"])
    assert stop.value.code == 0 and "--preset" in capsys.readouterr().out


@pytest.mark.parametrize("command", sorted(cli.COMMANDS))
def test_no_command_takes_an_abbreviated_flag(command, capsys):
    # argparse would read "--hel" as --help and exit 0: every parser refuses abbreviations
    module = importlib.import_module(cli.COMMANDS[command][0])
    with pytest.raises(SystemExit) as stopped:
        module.main(["--hel"])
    assert stopped.value.code == 2, command
