"""Every script's --help: it exits 0 at once (a benchmark must not start), and every flag says
what it does and its default."""
import json
import re
import subprocess
import sys
from pathlib import Path

import pytest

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


# `python SCRIPT --help` for every script in one interpreter, so that torch and pybullet load once
# (about 3 s a script otherwise). Each script runs as a fresh `__main__` as Python would run it:
# sys.argv and sys.path as for `python SCRIPT` (its folder first, not the repository root, not the
# current folder), the project's own modules imported anew, its file descriptors 1 and 2 captured,
# and the exit status the interpreter would give for what it raised.
RUN_EACH = r"""
import contextlib, json, os, runpy, sys, tempfile, traceback
root, scripts, result = sys.argv[1], sys.argv[2:-1], sys.argv[-1]
base = [p for p in sys.path if p not in ("", root)]
out = {}
for script in scripts:
    path = os.path.join(root, script)
    sys.argv, sys.path[:] = [path, "--help"], [os.path.dirname(path)] + base
    for name, module in list(sys.modules.items()):
        if os.path.abspath(getattr(module, "__file__", None) or "/").startswith(root + os.sep):
            del sys.modules[name]
    captured, saved = [tempfile.TemporaryFile("w+") for _ in (1, 2)], [os.dup(1), os.dup(2)]
    for fd, f in zip((1, 2), captured):
        os.dup2(f.fileno(), fd)
    try:
        runpy.run_path(path, run_name="__main__")
        code = 0
    except SystemExit as e:
        code = e.code if isinstance(e.code, int) else (0 if e.code is None else 1)
        if not isinstance(e.code, (int, type(None))):
            print(e.code, file=sys.stderr)
    except BaseException:
        traceback.print_exc()
        code = 1
    finally:
        sys.stdout.flush()
        sys.stderr.flush()
        for fd, copy in zip((1, 2), saved):
            os.dup2(copy, fd)
            os.close(copy)
    texts = []
    for f in captured:
        f.seek(0)
        texts.append(f.read())
        f.close()
    out[script] = {"returncode": code, "stdout": texts[0], "stderr": texts[1]}
with open(result, "w") as f:
    json.dump(out, f)
"""


@pytest.fixture(scope="module")
def runs(tmp_path_factory) -> dict:
    """{script: its returncode, stdout and stderr} of `python SCRIPT --help`."""
    result = tmp_path_factory.mktemp("help") / "runs.json"
    r = subprocess.run([sys.executable, "-c", RUN_EACH, str(ROOT), *SCRIPTS, str(result)], cwd=ROOT,
                       capture_output=True, text=True, timeout=300)
    assert r.returncode == 0, r.stderr[-2000:]
    return json.loads(result.read_text())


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
