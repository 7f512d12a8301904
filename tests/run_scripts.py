"""Several `python SCRIPT ARGS...` runs in one interpreter, so that torch and pybullet load once
(about 3 s a run otherwise). Each runs as a fresh `__main__` as Python would run it: sys.argv and
sys.path as for `python SCRIPT` (its folder first, not the repository root, not the current
folder), the project's own modules imported anew, file descriptors 1 and 2 captured, and the exit
status the interpreter would give for what it raised."""
from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent

RUN_EACH = r"""
import json, os, runpy, sys, tempfile, traceback
root, commands, result = sys.argv[1], json.loads(sys.argv[2]), sys.argv[3]
base = [p for p in sys.path if p not in ("", root)]
out = []
for script, *args in commands:
    path = os.path.join(root, script)
    sys.argv, sys.path[:] = [path, *args], [os.path.dirname(path)] + base
    for name, module in list(sys.modules.items()):  # the project's modules, not those of a venv inside it
        file = os.path.abspath(getattr(module, "__file__", None) or "/")
        if file.startswith(root + os.sep) and not file.startswith(os.path.abspath(sys.prefix) + os.sep):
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
    out.append({"returncode": code, "stdout": texts[0], "stderr": texts[1]})
with open(result, "w") as f:
    json.dump(out, f)
"""


def run_scripts(commands: list[list[str]], result: Path, timeout: float = 300) -> list[dict]:
    """[{returncode, stdout, stderr}] of each command [script relative to the root, *args], run in
    order in one interpreter started in the root; result is a scratch file for the answer."""
    r = subprocess.run([sys.executable, "-c", RUN_EACH, str(ROOT), json.dumps(commands), str(result)], cwd=ROOT,
                       capture_output=True, text=True, timeout=timeout)
    assert r.returncode == 0, r.stderr[-2000:]
    return json.loads(result.read_text())


def wait_or_stop(proc: subprocess.Popen, stop, timeout: float, until=None, poll: float = 0.5) -> int | None:
    """Wait for proc (started with start_new_session=True) to exit, or for until() to be true,
    within timeout seconds, looking every `poll` seconds; on stop.set() or the timeout its whole
    process group is killed. Returns its exit status, or None when until() came first (proc still
    running)."""
    deadline = time.monotonic() + timeout
    while proc.poll() is None:
        if until is not None and until():
            return None
        if stop.is_set() or time.monotonic() > deadline:
            os.killpg(proc.pid, signal.SIGKILL)
            proc.wait()
            break
        time.sleep(poll)
    return proc.returncode


def run_until_stopped(command: list, stop, timeout: float = 600, cwd=ROOT, env=None) -> subprocess.CompletedProcess:
    """subprocess.run(command, capture_output=True, text=True) for a test's early work: killed when
    `stop` is set (the session ended) or after timeout seconds (returncode then -9)."""
    with tempfile.TemporaryFile("w+") as out, tempfile.TemporaryFile("w+") as err:
        proc = subprocess.Popen(command, cwd=cwd, stdout=out, stderr=err, text=True, start_new_session=True,
                                env=env)
        code = wait_or_stop(proc, stop, timeout)
        out.seek(0)
        err.seek(0)
        return subprocess.CompletedProcess(command, code, out.read(), err.read())


# A model small enough for a few steps a second on two cores.
TINY = ["image_size=16", "n_views=1", "voxel_resolution=16", "n_gaussians=128", "encoder_channels=8",
        "n_latents=8", "latent_dim=32", "n_layers=1", "n_heads=2", "hidden_dim=16", "phase1_fraction=0.5",
        "foresight_iterations=2", "foresight_batch=2"]
SCRATCH = []  # folders made here, removed when the session ends (conftest.py)
_TINY = {}
_TINY_LOCK = threading.Lock()


def tiny_checkpoint_path() -> Path:
    """checkpoint.pt of `train.py` at TINY (4 iterations and phase 3's 2, two open_drawer demos),
    trained in a subprocess by the first caller of the session; later callers, in any thread,
    wait for it and get the same file."""
    with _TINY_LOCK:
        if "path" not in _TINY:
            folder = Path(tempfile.mkdtemp(prefix="sgf_tiny_"))
            SCRATCH.append(folder)
            argv = ["--tasks", "open_drawer", "--demos-per-task", "2", "--iterations", "4", "--cache",
                    str(folder / "demos"), "--out", str(folder / "out"), "--log-every", "2", "--workers", "1",
                    "--processes", "1"]
            for item in TINY:
                argv += ["--set", item]
            run = subprocess.run([sys.executable, str(ROOT / "train.py"), *argv], cwd=ROOT, capture_output=True,
                                 text=True, timeout=600)
            if run.returncode != 0:
                raise RuntimeError(f"the tiny checkpoint did not train:\n{run.stderr[-3000:]}")
            _TINY["path"] = folder / "out" / "checkpoint.pt"
        return _TINY["path"]
