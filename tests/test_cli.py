"""The `rubik` entry point: every subcommand has --help, usage errors exit 2."""
import subprocess
import sys

import pytest

from rubik_dataset.cli import COMMANDS, main


def test_no_command_prints_help_and_exits_2(capsys):
    assert main([]) == 2
    assert "synth" in capsys.readouterr().out


def test_unknown_option_is_a_usage_error():
    with pytest.raises(SystemExit) as e:
        main(["synth", "--definitely-not-an-option"])
    assert e.value.code == 2


@pytest.mark.parametrize("command", sorted(COMMANDS))
def test_every_subcommand_has_help(command, capsys):
    with pytest.raises(SystemExit) as e:
        main([command, "--help"])
    assert e.value.code == 0
    out = capsys.readouterr().out
    assert "usage: rubik " + command in out
    assert len(out.splitlines()) > 3  # options are documented, not just the usage line


def test_console_script_is_installed():
    r = subprocess.run([sys.executable, "-m", "rubik_dataset.cli", "--help"], capture_output=True, text=True)
    assert r.returncode == 0 and "import-official" in r.stdout
