"""The committed reference run (reference/): its weights load as evaluate.py loads them, it is
one full run of `python train.py` with today's defaults, and the default command's first 50
iterations repeat its metrics.jsonl, so the checkpoint is what the default command produces."""
from __future__ import annotations

import dataclasses
import json
import math
import os
import sys
from pathlib import Path

import pytest
import torch

import sgf
import train
from run_scripts import run_until_stopped

ROOT = Path(__file__).resolve().parent.parent
REFERENCE = ROOT / "reference"
TIMING = ("it_per_s", "eta_s", "elapsed_s")
MAX_WEIGHTS_BYTES = 10 * 2 ** 20


def records(path: Path) -> list[dict]:
    return [json.loads(line) for line in path.read_text().splitlines() if line.strip()]


def test_weights_are_weights_only_small_and_load_for_evaluation():
    path = REFERENCE / train.WEIGHTS_NAME
    assert path.stat().st_size <= MAX_WEIGHTS_BYTES
    payload = torch.load(path, map_location="cpu", weights_only=True)
    assert "optimizer" not in payload
    assert payload["iteration"] == payload["config"]["iterations"] + payload["config"]["foresight_iterations"]
    model, cfg, _, _ = train.load_checkpoint(path)
    assert isinstance(model, sgf.ForesightPolicy) and cfg.iterations == train.DEFAULT_ITERATIONS


def test_the_reference_is_one_full_run_of_the_default_command():
    """reference/ is `python train.py` of this commit run once, all phases: config.json holds
    today's Config and every default argument (no --resume, no --branch-from, no phase 3 from
    another run); metrics.jsonl logs phases 1-2 every log_every iterations from one start (its
    clock never goes back) and then phase 3 to its end; weights.pt carries the same config and
    arguments."""
    saved = json.loads((REFERENCE / "config.json").read_text())
    defaults = train.parse_args([])
    assert saved["config"] == json.loads(json.dumps(dataclasses.asdict(train.make_config(defaults))))
    assert saved["args"] == json.loads(json.dumps(dataclasses.asdict(defaults)))
    assert saved["world_size"] == defaults.processes
    logged = records(REFERENCE / "metrics.jsonl")
    policy = [r for r in logged if r["phase"] in (1, 2)]
    switch = round(sgf.Config.phase1_fraction * sgf.Config.iterations)
    assert [r["iteration"] for r in policy] == list(range(defaults.log_every, sgf.Config.iterations + 1,
                                                          defaults.log_every))
    assert [r["phase"] for r in policy] == [1 if r["iteration"] <= switch else 2 for r in policy]
    assert all(a["elapsed_s"] < b["elapsed_s"] for a, b in zip(policy, policy[1:]))
    assert logged[:len(policy)] == policy and {r["phase"] for r in logged[len(policy):]} == {3}
    assert logged[-1]["iteration"] == sgf.Config.iterations + sgf.Config.foresight_iterations
    payload = torch.load(REFERENCE / train.WEIGHTS_NAME, map_location="cpu", weights_only=True)
    assert json.loads(json.dumps(payload["args"])) == saved["args"]
    assert json.loads(json.dumps(payload["config"])) == saved["config"]


LOSS_RTOL = 1e-4  # torch's CPU kernels differ by instruction set: ~1e-6 relative at iteration 50
# between two 2-core machines; any change of the recipe (lr, seed, a layer, the data) moves a loss
# at iteration 50 by far more than 1e-4
STOP_AT = 50  # the first metrics.jsonl record (log_every); the suite's costliest work: 200 demos
# generated (~140 core-seconds in a fresh clone), then two ranks of one thread


def default_run(folder: Path, stop) -> dict:
    """`python train.py --stop-at 50 --val-demos 0` into folder (its demos generated there too, as
    on a fresh clone), started when the suite is collected (conftest.py's starts_early). The
    validation demos are not read before iteration eval_every (500), so leaving them out changes
    nothing logged by then and saves generating 20 demos."""
    assert train.parse_args([]).eval_every > STOP_AT
    out = folder / "default"
    env = {k: v for k, v in os.environ.items() if k != "OMP_NUM_THREADS"}
    run = run_until_stopped([sys.executable, str(ROOT / "train.py"), "--stop-at", str(STOP_AT), "--val-demos", "0",
                             "--out", str(out)], stop, timeout=900, env=env)
    metrics = out / "metrics.jsonl"
    return {"rc": run.returncode, "log": run.stderr[-3000:], "records": records(metrics) if metrics.exists() else []}


@pytest.mark.starts_early(body=default_run, seconds=100)
def test_default_command_repeats_the_first_50_iterations(started):
    """`python train.py` stopped after 50 iterations (same demos, two processes of one thread):
    every iteration, phase and learning rate logged so far equals the reference run's, every
    accuracy too, and every loss within LOSS_RTOL (bit for bit on the machine that trained it)."""
    assert started["rc"] == 0, started["log"]
    got = [{k: v for k, v in r.items() if k not in TIMING} for r in started["records"]]
    want = [{k: v for k, v in r.items() if k not in TIMING} for r in records(REFERENCE / "metrics.jsonl")
            if r["iteration"] <= STOP_AT]
    assert len(got) == len(want) == 1
    for g, w in zip(got, want):
        assert g.keys() == w.keys()
        exact = {k: g[k] for k in g if not k.startswith("loss_")}
        assert exact == {k: w[k] for k in exact}
        for k in g:
            if k.startswith("loss_"):
                assert math.isclose(g[k], w[k], rel_tol=LOSS_RTOL), (g["iteration"], k, g[k], w[k])
