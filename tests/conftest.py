"""Hypothesis profiles, one torch thread per test, the task tests' envs fixture, a tiny trained
checkpoint, and slow subprocess work started early. `ci` (the default profile) is derandomised
and small, so every run checks the same examples; `dev` (HYPOTHESIS_PROFILE=dev) draws new, more
examples on every run."""
import os
import shutil
import tempfile
import threading
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

import pytest
import torch
from hypothesis import HealthCheck, settings

from run_scripts import SCRATCH, tiny_checkpoint_path

settings.register_profile("ci", derandomize=True, max_examples=25, deadline=None,
                          suppress_health_check=[HealthCheck.too_slow])
settings.register_profile("dev", max_examples=50, deadline=None,
                          suppress_health_check=[HealthCheck.too_slow])
settings.load_profile(os.environ.get("HYPOTHESIS_PROFILE", "ci"))


@pytest.fixture(autouse=True)
def one_thread():
    """Every test starts on one torch thread: the tests' tensors are tiny and the machine's two
    cores are shared, so two threads fighting over them are several times slower (3x for the
    renderer's and the geometry's tests). train.main and the scripts set their own count."""
    torch.set_num_threads(1)


@pytest.fixture(scope="module")
def envs():
    """envs(name): one fast env per task (16 px, no supervision views: rendering is not under
    test), shared by the tests of a module (reset gives a fresh world)."""
    import tasks
    made = {}

    def get(name):
        if name not in made:
            made[name] = tasks.make(name, image_size=16, n_views=0)
        return made[name]

    yield get
    for env in made.values():
        env.close()


@pytest.fixture(scope="session")
def tiny_checkpoint():
    """checkpoint.pt of train.py at run_scripts.TINY: 4 iterations (and phase 3's 2) on two
    open_drawer demos, trained once per session for the tests that evaluate a checkpoint (its
    weights are not under test there), by whichever asks first: this fixture or a test's early
    work (run_scripts.tiny_checkpoint_path)."""
    return tiny_checkpoint_path()


# Slow subprocess work started early. The tests run one at a time on one thread, so one of the
# machine's two cores idles; a test marked starts_early(body=FUNCTION, seconds=ESTIMATE) has its
# body(folder, stop) -- a training, train.py's two ranks stopped by Ctrl-C, the README's command in
# a fresh clone, evaluate.py runs: work that only waits on subprocesses -- started in a thread as
# soon as the suite is collected. The test itself runs last and checks what body returned (the
# `started` fixture). `stop` is set when the session ends, so an unfinished body stops its
# subprocess rather than outlive the run.
_EARLY = {}  # test node id -> (future of body's result, its folder)
_STOP = threading.Event()
_POOL = None


@pytest.hookimpl(trylast=True)  # after -k / -m deselected what will not run
def pytest_collection_modifyitems(session, config, items):
    global _POOL
    early = [item for item in items if item.get_closest_marker("starts_early")]
    if not early:
        return
    _POOL = ThreadPoolExecutor(max_workers=2, thread_name_prefix="starts_early")  # two at a time, the longest first
    for item in sorted(early, key=lambda i: -i.get_closest_marker("starts_early").kwargs.get("seconds", 0)):
        folder = Path(tempfile.mkdtemp(prefix="sgf_early_"))
        body = item.get_closest_marker("starts_early").kwargs["body"]
        _EARLY[item.nodeid] = (_POOL.submit(body, folder, _STOP), folder)
    items[:] = [i for i in items if i not in early] + early  # last: their work ran beside the others


def pytest_unconfigure(config):
    _STOP.set()
    if _POOL is not None:
        _POOL.shutdown(wait=True)
    for folder in [f for _, f in _EARLY.values()] + SCRATCH:
        shutil.rmtree(folder, ignore_errors=True)


@pytest.fixture
def started(request):
    """What this test's starts_early body returned (it re-raises what the body raised)."""
    future, _ = _EARLY[request.node.nodeid]
    return future.result()
