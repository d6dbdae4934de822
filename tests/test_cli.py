import subprocess
import sys

from drivebet.cli import COMMANDS, main


def test_top_level_help_lists_every_command(capsys):
    assert main(["--help"]) == 0
    out = capsys.readouterr().out
    for key in COMMANDS:
        assert " ".join(key) in out


def test_unknown_command_exits_nonzero(capsys):
    assert main(["frobnicate"]) == 2
    assert "unknown command" in capsys.readouterr().err


def test_every_subcommand_has_help():
    for key in COMMANDS:
        r = subprocess.run([sys.executable, "-m", "drivebet.cli", *key, "--help"], capture_output=True, text=True)
        assert r.returncode == 0, (key, r.stderr[-2000:])
        assert "usage: drivebet " + " ".join(key) in r.stdout
