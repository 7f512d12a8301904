"""The studies built on evaluate.py's protocol, each on a tiny checkpoint: the scripted expert's plan
in Algorithm 1 (studies/expert_plan.py) and Table 5's rule for tau (studies/tau_rules.py)."""
from __future__ import annotations

import json
import sys
from pathlib import Path

import numpy as np
import pytest

import evaluate
from run_scripts import run_until_stopped, tiny_checkpoint_path
from test_evaluate import TASK, parse_markdown_tables

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT / "studies"))
import tau_rules  # noqa: E402


def run_study(stop, script: str, *argv: str):
    return run_until_stopped([sys.executable, str(ROOT / "studies" / script), *argv], stop)


def expert_run(folder: Path, stop) -> dict:
    out = folder / "expert"
    run = run_study(stop, "expert_plan.py", "--checkpoint", str(tiny_checkpoint_path()), "--tasks", TASK,
                    "--episodes", "1", "--seeds", "0", "--set", "val_episodes=1", "--workers", "1", "--out", str(out))
    return {"out": out, "run": run}


@pytest.mark.starts_early(body=expert_run, seconds=12)
def test_the_expert_plan_runs_its_rows_with_tau_from_its_own_clean_validation_steps(started):
    """The expert's plan without correction, with Algorithm 1 and with the simulator's truth, under
    the injected failures by default; tau from the expert's clean validation episode; the report
    scores the detectors on its uncorrected steps."""
    out, run = started["out"], started["run"]
    assert run.returncode == 0, run.stderr[-2000:]
    records = [json.loads(line) for line in (out / "episodes.jsonl").read_text().splitlines()]
    assert {(r["phase"], r["condition"]) for r in records} == {
        ("val", "expert-off"), ("test", "expert-off"), ("test", "expert-on"), ("test", "expert-oracle")}
    val = next(r for r in records if r["phase"] == "val")
    assert "|0.0|0.0|0.0|" in val["key"]  # clean
    test = next(r for r in records if r["phase"] == "test")
    assert "|0.3|0.0|0.1|" in test["key"]  # tasks.INJECTED_FAILURES
    text = (out / "results.md").read_text()
    assert [row[0] for row in parse_markdown_tables(text)[0][2:]] == ["expert-off", "expert-on", "expert-oracle"]
    assert "Self-correction adds" in text and "to the scripted expert's plan" in text
    assert "of the scripted expert without correction" in text  # where tau came from
    assert ("## Failure detection, scripted expert without correction" in text
            or "No failure was injected into the scripted expert's" in text)  # one episode may see none


def test_best_tau_takes_the_best_success_and_of_ties_the_largest_tau():
    assert tau_rules.best_tau([0.1, 0.2, 0.3], [50.0, 60.0, 55.0]) == 0.2
    assert tau_rules.best_tau([0.1, 0.2, 0.3], [60.0, 50.0, 60.0]) == 0.3


def val_sweep_run(folder: Path, stop) -> dict:
    out = folder / "eval"
    run = run_study(stop, "tau_rules.py", "--checkpoint", str(tiny_checkpoint_path()), "--tasks", TASK, "--episodes",
                    "1", "--seeds", "0", "--set", "val_episodes=1", "--set", "sweep=none", "--perturbations", "none",
                    "--self-correction", "on", "--workers", "1", "--out", str(out))
    return {"out": out, "run": run}


@pytest.mark.starts_early(body=val_sweep_run, seconds=9)
def test_the_val_sweep_rule_picks_tau_by_validation_success(started):
    """Table 5's rule runs the corrected condition on validation episodes (never test) at each
    candidate tau and the protocol runs at the tau whose success was best."""
    out, run = started["out"], started["run"]
    assert run.returncode == 0, run.stderr[-2000:]
    records = [json.loads(line) for line in (out / "episodes.jsonl").read_text().splitlines()]
    swept = [r for r in records if r["phase"] == "valsweep"]
    assert swept and all(r["condition"] == "on" and r["env_seed"] >= evaluate.tasks.SPLIT_SEEDS["val"] for r in swept)
    assert all(r["env_seed"] < evaluate.tasks.SPLIT_SEEDS["test"] for r in swept)
    taus = sorted({r["tau"] for r in swept})
    success = [100.0 * np.mean([r["success"] for r in swept if r["tau"] == t]) for t in taus]
    used = {r["tau"] for r in records if r["phase"] == "test"}
    assert used == {tau_rules.best_tau(taus, success)}
    assert "the best success of on on 1 validation episodes" in (out / "results.md").read_text()
