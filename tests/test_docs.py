"""The documentation cannot drift: the site builds with `mkdocs build --strict` (every page in the nav,
every link and anchor resolves), the README stays short and links only to files that exist, its two
set-up commands are CI's, and every command the README shows is run here and must succeed.

What "run" means for the set-up lines: CI (`.ci/run`) has just executed their shared install prefix
`python3 -m venv .venv && .venv/bin/pip install -e '.[test]'` in order to run this very test, so the
test checks that the prefix is exactly CI's and runs what follows it: the paper demo
`.venv/bin/shoreline run` as written (the full 30 s plan, in a scratch folder so its run directory
lands there; its truth.csv must be byte-identical to the suite's own run of the paper demo, a rerun with the
same seed). The test command `.venv/bin/python -m pytest -q` is the one line not run: it is the suite
this test is part of; it is checked to be CI's line to the letter instead."""
from __future__ import annotations

import os
import re
import shlex
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
README = ROOT / "README.md"
MKDOCS_YML = ROOT / "docs" / "mkdocs" / "mkdocs.yml"
INSTALL = "python3 -m venv .venv && .venv/bin/pip install -e '.[test]'"
TEST_COMMAND = ".venv/bin/python -m pytest -q"


def ci_line() -> str:
    """The command line of .ci/run (its one line that is not a comment or shell set-up)."""
    lines = [ln.strip() for ln in (ROOT / ".ci" / "run").read_text(encoding="utf-8").splitlines()]
    cmds = [ln for ln in lines if ln and not ln.startswith("#") and not ln.startswith(("set ", "cd "))]
    assert len(cmds) == 1, f".ci/run: expected one command line, got {cmds}"
    return cmds[0]


def readme_commands() -> list[str]:
    """Every command line of the README's ```bash blocks (comments and blank lines left out)."""
    text = README.read_text(encoding="utf-8")
    cmds = []
    for block in re.findall(r"```bash\n(.*?)```", text, flags=re.S):
        cmds += [ln.strip() for ln in block.splitlines() if ln.strip() and not ln.strip().startswith("#")]
    return cmds


def venv_bin() -> Path:
    """The `.venv/bin` the README's commands mean: the repository's, or else the one running the tests."""
    own = ROOT / ".venv" / "bin"
    return own if (own / "shoreline").exists() else Path(sys.executable).parent


def run_shown(cmd: str, cwd: Path, timeout_s: float) -> subprocess.CompletedProcess:
    argv = shlex.split(cmd)
    if argv[0].startswith(".venv/bin/"):
        argv[0] = str(venv_bin() / argv[0].removeprefix(".venv/bin/"))
    env = dict(os.environ, PYTHONUNBUFFERED="1")
    return subprocess.run(argv, cwd=cwd, env=env, capture_output=True, text=True, timeout=timeout_s)


def test_the_site_builds_strictly(tmp_path):
    try:
        import material  # noqa: F401
        import mkdocs  # noqa: F401
    except ImportError as e:  # pragma: no cover - the test extra installs both
        pytest.fail(f"mkdocs-material is not installed ({e}): pip install -e '.[test]'")
    out = subprocess.run([sys.executable, "-m", "mkdocs", "build", "--strict", "-f", str(MKDOCS_YML),
                          "-d", str(tmp_path / "site")], capture_output=True, text=True, timeout=300)
    assert out.returncode == 0, out.stdout + out.stderr
    assert (tmp_path / "site" / "index.html").exists()


def test_the_readme_is_short():
    n = len(README.read_text(encoding="utf-8").splitlines())
    assert n <= 150, f"README.md has {n} lines; the user guide and the design belong in docs/"


def test_every_relative_link_of_the_readme_exists():
    text = README.read_text(encoding="utf-8")
    links = re.findall(r"\]\(([^)#\s]+)(?:#[^)]*)?\)", text)
    missing = [ln for ln in links if "://" not in ln and not (ROOT / ln).exists()]
    assert links and missing == [], f"README links to missing files: {missing}"


def test_the_setup_commands_are_the_demo_and_cis_test_line():
    cmds = readme_commands()
    assert cmds[:2] == [f"{INSTALL} && .venv/bin/shoreline run", f"{INSTALL} && {TEST_COMMAND}"]
    assert cmds[1] == ci_line(), "the README's test command is not .ci/run's"


@pytest.mark.system       # (the README's commands run the product: the paper demo, a run, a study)
@pytest.mark.parametrize("cmd", readme_commands())
def test_every_command_the_readme_shows_runs(cmd, tmp_path, request):
    if cmd == f"{INSTALL} && {TEST_COMMAND}":
        assert cmd == ci_line()      # this suite itself: not re-run from inside it (see the docstring)
        return
    if cmd.startswith(INSTALL + " && "):
        assert cmd.startswith(ci_line().removesuffix(" && " + TEST_COMMAND) + " && ")   # CI ran the install
        cmd = cmd.removeprefix(INSTALL + " && ")
    assert "&&" not in cmd and "|" not in cmd, f"one command a line, please: {cmd}"
    done = run_shown(cmd, tmp_path, timeout_s=900)
    assert done.returncode == 0, f"`{cmd}` exited {done.returncode}\n{done.stdout[-3000:]}\n{done.stderr[-3000:]}"
    if cmd.split()[0].endswith("shoreline") and cmd.split()[1:2] == ["run"]:
        assert "PLAN MET" in done.stdout, done.stdout[-3000:]
    if cmd == ".venv/bin/shoreline run":
        # the demo run again with the same seed: byte-identical truth to the suite's own paper run (asked for
        # only now, so that a worker making it meanwhile is not waited for)
        (run,) = (tmp_path / "runs").iterdir()
        again = request.getfixturevalue("paper_lockstep_run")
        assert (run / "truth.csv").read_bytes() == (again / "truth.csv").read_bytes()


def test_every_performance_table_is_dated_and_says_how_to_regenerate_it():
    """A section of the performance page with a table names the commit measured, the date, the machine
    and the command that regenerates it."""
    text = (ROOT / "docs" / "performance" / "index.md").read_text(encoding="utf-8")
    sections = re.split(r"\n(?=#{2,3} )", text)
    tables = [s for s in sections if re.search(r"^\|.*\|\s*$", s, flags=re.M)]
    assert tables, "no tables on the performance page"
    for s in tables:
        title = s.splitlines()[0]
        assert re.search(r"[Cc]ommit `[0-9a-f]{7,40}`", s), f"{title}: no commit named"
        assert re.search(r"\b20\d\d-\d\d-\d\d\b", s), f"{title}: no date"
        assert "machine" in s, f"{title}: no machine named"
        assert re.search(r"`(shoreline|python -m) [^`]+`", s), f"{title}: no command that regenerates it"
