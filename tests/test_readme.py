"""README.md's two commands, as a new user pastes them: there are exactly two; the test command is
the one .ci/run runs; the main command, run literally in a fresh clone, installs, gets past its
argument checks, loads the committed reference and runs episodes, and stops cleanly on Ctrl-C
(exit 130, no traceback, the finished episodes kept)."""
from __future__ import annotations

import os
import re
import signal
import subprocess
import time
from pathlib import Path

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


def test_the_main_command_runs_as_pasted_in_a_fresh_clone(tmp_path):
    clone = tmp_path / "sgf"
    subprocess.run(["git", "clone", "-q", str(ROOT), str(clone)], check=True, timeout=120)
    main = readme_commands()[0].strip()
    log_out, log_err = open(tmp_path / "stdout", "w"), open(tmp_path / "stderr", "w")
    proc = subprocess.Popen(["bash", "-c", main], cwd=clone, stdout=log_out, stderr=log_err,
                            start_new_session=True, env={k: v for k, v in os.environ.items() if k != "VIRTUAL_ENV"})
    episodes = clone / EVAL_OUT / "episodes.jsonl"
    deadline = time.monotonic() + 600
    try:
        while time.monotonic() < deadline and proc.poll() is None:
            if episodes.exists() and len(episodes.read_text().splitlines()) >= 2:
                break
            time.sleep(1)
        assert proc.poll() is None, (tmp_path / "stderr").read_text()[-3000:]  # still running: no usage error
        assert episodes.exists(), "no episode finished within 10 minutes"
        os.killpg(proc.pid, signal.SIGINT)  # Ctrl-C in the terminal reaches the whole group
        rc = proc.wait(timeout=30)
    finally:
        if proc.poll() is None:
            os.killpg(proc.pid, signal.SIGKILL)
        log_out.close()
        log_err.close()
    err = (tmp_path / "stderr").read_text()
    assert rc == 130, err[-3000:]
    assert "Traceback" not in err and "error:" not in err, err[-3000:]
    kept = episodes.read_text().splitlines()
    assert len(kept) >= 2 and all(line.startswith("{") for line in kept)


def test_every_test_the_readme_names_exists():
    """The equation table says which test pins each row: `tests/FILE.py::NAME` must be a test."""
    named = re.findall(r"`(tests/\w+\.py)::(\w+)`", (ROOT / "README.md").read_text())
    assert len(named) >= 10, named
    for path, name in named:
        source = (ROOT / path).read_text()
        assert re.search(rf"^def {name}\(", source, re.M), f"{path}::{name} is not a test"
