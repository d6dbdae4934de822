"""README.md and docs/ say what runs: the README's quick blocks (fenced blocks whose first line is
``# tiny``) run as written on the tiny configs, every other ``drivebet`` command line of the README and
docs/ parses with its subcommand's own argument parser, the scripts they name exist, and every relative
link points at a file."""

from __future__ import annotations

import argparse
import importlib
import re
import shlex
import textwrap
from pathlib import Path

import pytest

from drivebet.cli import COMMANDS, main

ROOT = Path(__file__).resolve().parents[1]
README = ROOT / "README.md"
PAGES = [README, *sorted((ROOT / "docs").rglob("*.md"))]
QUICK = "# tiny"
MAX_README_LINES = 300


def fenced_blocks(text: str, lang: str) -> list[str]:
    """The bodies of the ```lang fenced blocks of a markdown text (also those indented in a list), in order."""
    return [textwrap.dedent(body) for body in re.findall(rf"^[ \t]*```{lang}\n(.*?)^[ \t]*```", text, re.S | re.M)]


def command_lines(block: str) -> list[list[str]]:
    """A bash block's commands as argument lists: continuations joined, comments and blank lines dropped."""
    lines = (shlex.split(line, comments=True) for line in block.replace("\\\n", " ").splitlines())
    return [words for words in lines if words]


def drivebet_argv(words: list[str]) -> list[str] | None:
    """The arguments after ``drivebet`` (or torchrun's ``-m drivebet``), None for another program."""
    if Path(words[0]).name == "drivebet":
        return words[1:]
    if words[0] == "torchrun" and "drivebet" in words:
        return words[words.index("drivebet") + 1:]
    return None


def quick_blocks(lang: str) -> list[str]:
    return [b for b in fenced_blocks(README.read_text(), lang) if b.startswith(QUICK)]


def parse(argv: list[str]) -> argparse.Namespace:
    """``argv`` parsed as ``drivebet.cli.main`` parses it, without running the command."""
    key = next(tuple(argv[:n]) for n in (2, 1) if tuple(argv[:n]) in COMMANDS)
    module_name, text = COMMANDS[key]
    parser = argparse.ArgumentParser(prog="drivebet " + " ".join(key), description=text)
    importlib.import_module(module_name).add_arguments(parser)
    return parser.parse_args(argv[len(key):])


def all_commands() -> list[tuple[str, list[str]]]:
    return [(page.relative_to(ROOT).as_posix(), words) for page in PAGES
            for block in fenced_blocks(page.read_text(), "bash") for words in command_lines(block)]


def test_readme_is_a_short_guide_with_quick_blocks_for_the_four_jobs():
    text = README.read_text()
    assert len(text.splitlines()) <= MAX_README_LINES
    quick = {" ".join(argv[:2]) for block in quick_blocks("bash") for argv in map(drivebet_argv, command_lines(block))}
    for job in ("data record-highway", "data build", "eval open-loop", "eval closed-loop"):
        assert job in quick, job
    assert any(job.startswith("train ") for job in quick)


def test_every_drivebet_command_of_readme_and_docs_parses():
    commands = [(page, argv) for page, words in all_commands() if (argv := drivebet_argv(words)) is not None]
    assert len(commands) >= 20
    for page, argv in commands:
        assert any(tuple(argv[:n]) in COMMANDS for n in (2, 1)), f"{page}: unknown command: drivebet {shlex.join(argv)}"
        try:
            parse(argv)
        except SystemExit as e:
            pytest.fail(f"{page}: drivebet {shlex.join(argv)} does not parse (exit {e.code})")


def test_every_script_readme_and_docs_run_exists():
    scripts = [(page, words[1]) for page, words in all_commands()
               if words[0] in ("bash", "python") and len(words) > 1 and words[1].startswith("scripts/")]
    assert ("README.md", "scripts/setup.sh") in scripts and ("README.md", "scripts/test.sh") in scripts
    for page, script in scripts:
        assert (ROOT / script).is_file(), f"{page}: {script} does not exist"


def test_every_relative_link_in_readme_and_docs_points_at_a_file():
    assert ROOT / "docs" / "results" in {p.parent for p in PAGES}
    link = re.compile(r"\[[^\]]*\]\(([^)\s]+)\)")
    for page in PAGES:
        prose = re.sub(r"^```.*?^```", "", page.read_text(), flags=re.S | re.M)
        for target in link.findall(prose):
            if re.match(r"[a-z]+:", target) or target.startswith("#"):
                continue
            path = (page.parent / target.split("#")[0]).resolve()
            assert path.exists(), f"{page.relative_to(ROOT)}: link {target} points at nothing"


def test_readme_quick_blocks_run_as_written_on_the_tiny_configs(tmp_path, monkeypatch):
    """From a folder that holds the repository's configs/ as the repository root does: every quick
    command exits 0 and writes its --out folder, then the quick Python blocks plan with what they made."""
    (tmp_path / "configs").symlink_to(ROOT / "configs")
    monkeypatch.chdir(tmp_path)
    commands = [drivebet_argv(words) for block in quick_blocks("bash") for words in command_lines(block)]
    assert commands and None not in commands, "a quick block runs only drivebet commands"
    for argv in commands:
        assert main(argv) == 0, f"drivebet {shlex.join(argv)}"
        if "--out" in argv:
            assert (tmp_path / argv[argv.index("--out") + 1]).is_dir(), f"drivebet {shlex.join(argv)}: no --out"
    namespace: dict = {}
    for code in quick_blocks("python"):
        exec(compile(code, "README.md", "exec"), namespace)
    assert namespace["plan"].trajectories.shape == (8, 4, 12, 3)
    assert namespace["greedy"].trajectories.shape == (8, 1, 12, 3)
