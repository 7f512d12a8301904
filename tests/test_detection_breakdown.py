"""studies/detection_breakdown.py: its own helpers against hand computations, and its step
records as evaluate.run_episode's steps (the study is built on the evaluator, not a copy)."""
import os
import sys

import numpy as np
import pytest
import torch
from hypothesis import given, strategies as st

import evaluate
import sgf
import train

sys.path.insert(0, os.path.join(os.path.dirname(os.path.abspath(__file__)), "..", "studies"))
import detection_breakdown as db  # noqa: E402

D = torch.float64
TASK = "open_drawer"


def cloud(seed, n, spread=0.05):
    return torch.from_numpy(np.random.default_rng(seed).normal(size=(n, 3)) * spread).to(D)


clouds = dict(seed=st.integers(0, 2 ** 32 - 1), n=st.integers(1, 12), m=st.integers(1, 12))


@given(**clouds)
def test_chamfer_or_missing_is_eq8_when_both_clouds_exist(seed, n, m):
    x, y = cloud(seed, n), cloud(seed + 1, m)
    assert db.chamfer_or_missing(x, y) == pytest.approx(float(sgf.chamfer_distance(x, y)), rel=1e-12)


def test_chamfer_or_missing_empty_sides():
    x = cloud(0, 5)
    assert db.chamfer_or_missing(x[:0], x[:0]) == 0.0
    assert db.chamfer_or_missing(x, x[:0]) == db.chamfer_or_missing(x[:0], x) == db.MISSING_M2
    with pytest.raises(ValueError):
        db.chamfer_or_missing(x[:, :2], x)


@pytest.mark.parametrize("info, expected", [
    ({"events": [{"type": "slip", "phase": "grasp"}], "grasp_lost": True}, ["slip at grasp"]),
    ({"events": [{"type": "slip", "phase": "move"}], "grasp_lost": True}, ["slip during a move"]),
    ({"events": [{"type": "disturbance", "offset": [0.03, 0, 0]}], "grasp_lost": False}, ["disturbance"]),
    ({"events": [{"type": "pose_noise", "offset": [0.02, 0, 0]}]}, ["pose noise"]),
    ({"events": [{"type": "pose_noise", "offset": [0.001, 0, 0]}]}, []),
    ({"events": [], "grasp_lost": True}, ["carried lost grasp"]),
    ({"events": [{"type": "pose_noise", "offset": [0.001, 0, 0]}], "grasp_lost": True}, ["carried lost grasp"]),
    ({"events": [{"type": "disturbance"}, {"type": "slip", "phase": "grasp"}], "grasp_lost": True},
     ["slip at grasp", "disturbance"]),
    ({"events": []}, []),
])
def test_failure_categories(info, expected):
    assert db.failure_categories(info) == expected
    assert bool(expected) == db.tasks.step_failed(info)


def test_the_step_records_are_run_episodes_steps_and_a_clean_run_is_its_own_counterfactual(tiny_checkpoint):
    """Each record is a step of evaluate.run_episode's own record of the same job: the same
    failure flags and the same logged d's; measured against the same clean run's post clouds,
    the counterfactual of a clean run is 0 at every step."""
    model = train.load_checkpoint(tiny_checkpoint)[0].eval()
    args = evaluate.parse_args(["--checkpoint", str(tiny_checkpoint), "--set", "split=val", "--workers", "1"])
    job = {**evaluate.make_jobs("breakdown", [TASK], [0], 1, ["expert-off"], None, args,
                                injection={**evaluate.CLEAN, "disturbance_prob": 1.0})[0], "every_detector": True}
    record, steps, posts = db.measured_episode(job, model)
    assert len(steps) == len(record["steps"]) == len(posts) > 0 and any(r["failure"] for r in steps)
    for mine, theirs in zip(steps, record["steps"]):
        assert mine["failure"] == theirs["failure"]
        assert {k: mine[k] for k in ("eq8", "d_free", "object_outliers")} == {
            k: theirs[k] for k in ("eq8", "d_free", "object_outliers")}
    _, again, _ = db.measured_episode(job, model, clean_posts=posts)  # the same seed and injection
    assert [r["cf_objects"] for r in again] == [0.0] * len(again)
