"""The README's command reference and the command line cannot drift: every flag of every `shoreline`
command's --help is in the README's "## Commands" block on that command's lines, and every flag written
there exists."""
from __future__ import annotations

import re
from pathlib import Path

import pytest

from deploy.cli import main

ROOT = Path(__file__).resolve().parents[3]
COMMANDS = ("run", "study", "hosts", "scenarios", "check", "router", "record", "plot", "replay", "bench", "world",
            "agent", "keygen", "soak")
FLAG = re.compile(r"(?<![\w-])(--?[a-z][a-z0-9-]*)")


def readme_flags() -> dict[str, set[str]]:
    """Flags per command in the README's "## Commands" code block (a line starting "shoreline CMD" and
    its indented continuation lines)."""
    text = (ROOT / "README.md").read_text(encoding="utf-8")
    block = text.split("## Commands", 1)[1].split("```", 2)[1]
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
def test_every_flag_of_the_help_is_in_the_readme_command_reference_and_back(cmd, capsys):
    documented = readme_flags()
    assert cmd in documented, f"`shoreline {cmd}` is not in the README's command reference"
    flags = help_flags(cmd, capsys)
    assert flags - documented[cmd] == set(), f"shoreline {cmd}: in --help, not in the README"
    assert documented[cmd] - flags == set(), f"shoreline {cmd}: in the README, not in --help"
