"""README.md's two commands, as a new user pastes them: there are exactly two; the test command is
the one .ci/run runs, and the main command's set-up is the same; the main command, run literally in
a fresh clone (its environment seeded with this suite's packages), gets past its argument checks,
loads the committed reference and runs episodes, and stops cleanly on Ctrl-C (exit 130, no
traceback, the finished episodes kept)."""
from __future__ import annotations

import os
import re
import signal
import subprocess
import sys
from pathlib import Path

import pytest

from run_scripts import wait_or_stop

ROOT = Path(__file__).resolve().parent.parent
EVAL_OUT = Path("runs/reference/eval")  # evaluate.py's default --out


def readme_commands() -> list[str]:
    text = (ROOT / "README.md").read_text()
    section = text.split("## The two commands", 1)[1].split("\n## ", 1)[0]
    return re.findall(r"```bash\n(.*?)\n```", section, re.S)


def test_the_readme_gives_two_commands_and_ci_runs_the_test_command():
    commands = readme_commands()
    assert len(commands) == 2, commands
    main, tests = (c.strip() for c in commands)
    ci = [line.strip().replace("pip install -q ", "pip install ") for line in (ROOT / ".ci" / "run").read_text().splitlines()
          if line.strip() and not line.startswith(("#", "set ", "cd "))]
    assert ci == tests.split(" && ")
    assert main.split(" && ")[:2] == tests.split(" && ")[:2]  # the same set-up


def seed_environment(clone: Path) -> None:
    """clone/.venv made as the main command makes it and, when its Python is this suite's, seeing
    the packages of the environment the suite runs in through a .pth file: the pasted command's pip
    then finds every requirement satisfied (~5 s) instead of unpacking torch again (~40
    core-seconds). The install from nothing is what .ci/run does before this suite, with the same
    two set-up commands (checked above)."""
    venv_python = clone / ".venv" / "bin" / "python"
    subprocess.run(["python3", "-m", "venv", str(clone / ".venv")], check=True, timeout=120)
    version, purelib = subprocess.run(
        [str(venv_python), "-c", "import sys, sysconfig; print(sys.version_info[:2]); print(sysconfig.get_paths()['purelib'])"],
        check=True, capture_output=True, text=True, timeout=60).stdout.split("\n")[:2]
    if version == str(sys.version_info[:2]):
        ours = [p for p in sys.path if p.endswith(("site-packages", "dist-packages")) and os.path.isdir(p)]
        Path(purelib, "sgf_test_suite.pth").write_text("".join(p + "\n" for p in ours))


def main_command_in_a_fresh_clone(folder: Path, stop) -> dict:
    """The README's main command pasted into a fresh clone (its environment seeded), stopped by
    Ctrl-C to its process group (as a terminal sends it) once two episodes are kept; started when
    the suite is collected (conftest.py's starts_early)."""
    clone = folder / "sgf"
    subprocess.run(["git", "clone", "-q", str(ROOT), str(clone)], check=True, timeout=120)
    seed_environment(clone)
    episodes = clone / EVAL_OUT / "episodes.jsonl"
    kept = lambda: episodes.exists() and len(episodes.read_text().splitlines()) >= 2  # noqa: E731
    with open(folder / "stdout", "w") as out, open(folder / "stderr", "w") as err:
        proc = subprocess.Popen(["bash", "-c", readme_commands()[0].strip()], cwd=clone, stdout=out, stderr=err,
                                start_new_session=True,
                                env={k: v for k, v in os.environ.items() if k != "VIRTUAL_ENV"})
        before = wait_or_stop(proc, stop, timeout=600, until=kept)  # None: still running, two episodes kept
        rc = None
        if before is None:
            os.killpg(proc.pid, signal.SIGINT)
            rc = wait_or_stop(proc, stop, timeout=30)  # -9 if it had to be killed
    return {"exit_before_ctrl_c": before, "rc": rc, "stderr": (folder / "stderr").read_text()[-3000:],
            "kept": episodes.read_text().splitlines() if episodes.exists() else []}


@pytest.mark.starts_early(body=main_command_in_a_fresh_clone, seconds=20)
def test_the_main_command_runs_as_pasted_in_a_fresh_clone(started):
    err = started["stderr"]
    assert started["exit_before_ctrl_c"] is None, (started["exit_before_ctrl_c"], err)  # no usage error, no
    # crash, two episodes within 10 minutes
    assert started["rc"] == 130, err
    assert "Traceback" not in err and "error:" not in err, err
    assert len(started["kept"]) >= 2 and all(line.startswith("{") for line in started["kept"])


def test_every_test_the_readme_names_exists():
    """The equation table says which test pins each row: `tests/FILE.py::NAME` must be a test."""
    named = re.findall(r"`(tests/\w+\.py)::(\w+)`", (ROOT / "README.md").read_text())
    assert len(named) >= 10, named
    for path, name in named:
        source = (ROOT / path).read_text()
        assert re.search(rf"^def {name}\(", source, re.M), f"{path}::{name} is not a test"
