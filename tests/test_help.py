"""Every script's --help: it exits 0 at once (a benchmark must not start), and every flag says
what it does and its default."""
import re
from pathlib import Path

import pytest

from run_scripts import run_scripts

ROOT = Path(__file__).resolve().parent.parent
SCRIPTS = ["train.py", "evaluate.py"] + sorted(str(p.relative_to(ROOT)) for p in (ROOT / "benchmarks").glob("*.py"))
NO_DEFAULT = {("benchmarks/bench_foundations.py", "--only"),  # absent: every case
              ("benchmarks/bench_foundations.py", "--case")}  # internal: one case in a subprocess


def flag_helps(text: str) -> dict:
    """{flag: its help text} from argparse's help output (an entry's first line holds the flags,
    then two or more spaces and the help, which may go on in more deeply indented lines)."""
    helps, current = {}, None
    for line in text.split("options:", 1)[1].splitlines():
        if re.match(r"^  -", line):
            invocation, _, rest = line.strip().partition("  ")
            current = re.findall(r"--[\w-]+", invocation)[-1]
            helps[current] = rest.strip()
        elif current and line.startswith("    "):
            helps[current] = (helps[current] + " " + line.strip()).strip()
    return helps


@pytest.fixture(scope="module")
def runs(tmp_path_factory) -> dict:
    """{script: the returncode, stdout and stderr of `python SCRIPT --help`}, all in one interpreter."""
    result = run_scripts([[script, "--help"] for script in SCRIPTS], tmp_path_factory.mktemp("help") / "runs.json")
    return dict(zip(SCRIPTS, result))


@pytest.mark.parametrize("script", SCRIPTS)
def test_help_lists_every_flag_with_its_meaning_and_default(script, runs):
    r = runs[script]
    assert r["returncode"] == 0, r["stderr"][-2000:]
    assert r["stdout"].startswith("usage:"), r["stdout"][:500]  # the help, and nothing run before it
    helps = flag_helps(r["stdout"])
    helps.pop("--help")
    assert helps, r["stdout"]
    for flag, text in helps.items():
        assert text, f"{script} {flag} has no help text"
        assert "default" in text or (script, flag) in NO_DEFAULT, f"{script} {flag} does not show its default: {text}"
