"""The command reference and the command line cannot drift: every flag of every `shoreline` command's
--help is in the synopsis block of docs/guide/commands.md on that command's lines, and every flag
written there exists; the README's table of commands names every command."""
from __future__ import annotations

import re
from pathlib import Path

import pytest

from deploy.cli import main

ROOT = Path(__file__).resolve().parents[3]
REFERENCE = ROOT / "docs" / "guide" / "commands.md"
COMMANDS = ("run", "study", "hosts", "scenarios", "check", "router", "record", "plot", "replay", "bench", "world",
            "agent", "keygen", "soak")
FLAG = re.compile(r"(?<![\w-])(--?[a-z][a-z0-9-]*)")


def reference_flags() -> dict[str, set[str]]:
    """Flags per command in the command reference's "## Synopsis" code block (a line starting
    "shoreline CMD" and its indented continuation lines)."""
    text = REFERENCE.read_text(encoding="utf-8")
    block = text.split("## Synopsis", 1)[1].split("```", 2)[1]
    flags: dict[str, set[str]] = {}
    cmd = None
    for line in block.splitlines():
        if line.startswith("shoreline "):
            cmd = line.split()[1]
            flags.setdefault(cmd, set())
        elif not line.startswith(" "):
            cmd = None
        if cmd is not None:
            usage = line.split("  (")[0]          # (a remark after the usage, e.g. "(root: ...)", is not usage)
            flags[cmd] |= set(FLAG.findall(usage))
    return flags


def help_flags(cmd: str, capsys) -> set[str]:
    with pytest.raises(SystemExit) as done:
        main([cmd, "--help"])
    assert done.value.code == 0
    text = capsys.readouterr().out
    options = text.split("options:", 1)[1] if "options:" in text else text
    return set(FLAG.findall(options)) - {"-h", "--help"}


@pytest.mark.parametrize("cmd", COMMANDS)
def test_every_flag_of_the_help_is_in_the_command_reference_and_back(cmd, capsys):
    documented = reference_flags()
    assert cmd in documented, f"`shoreline {cmd}` is not in {REFERENCE.relative_to(ROOT)}"
    flags = help_flags(cmd, capsys)
    assert flags - documented[cmd] == set(), f"shoreline {cmd}: in --help, not in the command reference"
    assert documented[cmd] - flags == set(), f"shoreline {cmd}: in the command reference, not in --help"


def test_the_readme_table_of_commands_names_every_command():
    text = (ROOT / "README.md").read_text(encoding="utf-8")
    table = text.split("## Commands", 1)[1].split("\n## ", 1)[0]
    named = set(re.findall(r"`shoreline ([a-z]+)", table))
    assert set(COMMANDS) - named == set(), "commands missing from the README's table"
    assert named - set(COMMANDS) == set(), "the README's table names a command this test does not know"


def test_this_test_knows_every_command_of_the_cli(capsys):
    with pytest.raises(SystemExit):
        main(["--help"])
    choices = re.search(r"\{([a-z,]+)\}", capsys.readouterr().out)
    assert choices is not None, "no {command,...} list in `shoreline --help`"
    assert set(choices.group(1).split(",")) == set(COMMANDS)
