"""Algorithm 1 after the rollback, in evaluate.run_episode's closed loop: a rolled-back step keeps
a^- and the timestep, the next step starts from the same pose; a kept step advances both; a
rollback right after a kept step goes back to that step's action; the per-episode cap on
rollbacks holds; the scripted expert re-plans after each rollback; and the oracle condition rolls
back through the same sgf.self_correcting_step as the foresight does."""
from __future__ import annotations

import math
import sys
from pathlib import Path

import numpy as np
import pytest
import torch

import evaluate
import sgf
import synthetic
import tasks
import train

sys.path.insert(0, str(Path(__file__).resolve().parent.parent / "studies"))
import expert_plan  # noqa: E402

TASK = "open_drawer"


@pytest.fixture(scope="module")
def checkpoint(tiny_checkpoint):
    return str(tiny_checkpoint)  # an open_drawer policy: the expert acts, so its weights do not matter here


def job(checkpoint, condition, tau=-1.0, disturbance_prob=0.0, task=TASK, env_seed=tasks.SPLIT_SEEDS["test"]):
    return {"key": "k", "phase": "test", "condition": condition, "task": task, "seed": 0, "episode": 0,
            "env_seed": env_seed, "tau": tau, "perturbation": None, "checkpoint": checkpoint, "device": "cpu",
            "slip_prob": 0.0, "pose_noise": 0.0, "disturbance_prob": disturbance_prob, "budget_factor": 3.0,
            "ignore_robot": True, "detector": "visible-outliers"}


@pytest.fixture
def recorded(monkeypatch):
    """Run run_episode with every call of Algorithm 1's step, its a^-, timestep and outcome, and
    every expert plan recorded."""
    calls, timesteps, plans = [], [], []
    step, policy_input, make = sgf.self_correcting_step, evaluate.policy_input, tasks.make

    def recording_step(policy, o, a_prev, *args, **kwargs):
        outcome = step(policy, o, a_prev, *args, **kwargs)
        calls.append({"a_prev": {k: torch.as_tensor(v).clone() for k, v in a_prev.items()}, "outcome": outcome})
        return outcome

    def recording_input(obs, env, cfg, vocab, timestep, ignore_robot):
        timesteps.append(timestep)
        return policy_input(obs, env, cfg, vocab, timestep, ignore_robot)

    def counting_make(*args, **kwargs):
        env = make(*args, **kwargs)
        expert = env.expert

        def counted_expert():
            plans.append(1)
            return expert()
        env.expert = counted_expert
        return env

    monkeypatch.setattr(sgf, "self_correcting_step", recording_step)
    monkeypatch.setattr(evaluate, "policy_input", recording_input)
    monkeypatch.setattr(tasks, "make", counting_make)
    monkeypatch.setattr(train, "_MODELS", {})
    evaluate.expert_keyframes.cache_clear()  # so that every run counts the plan at reset once
    return calls, timesteps, plans


def same(a: dict, b: dict) -> bool:
    return all(torch.equal(torch.as_tensor(a[k]).float(), torch.as_tensor(b[k]).float())
               for k in ("position", "quaternion", "gripper_open", "avoid_collisions"))


def test_a_rollback_keeps_a_prev_and_the_timestep_and_a_kept_step_advances_both(checkpoint, recorded):
    calls, timesteps, _ = recorded
    result = expert_plan.episode(job(checkpoint, "expert-on", tau=-1.0))  # fires while it may
    flags = [c["outcome"].rolled_back for c in calls]
    assert any(flags) and not all(flags), flags  # both branches ran
    for i in range(len(calls) - 1):
        if flags[i]:
            assert same(calls[i + 1]["a_prev"], calls[i]["a_prev"]), i
            assert timesteps[i + 1] == timesteps[i], i
        else:
            assert same(calls[i + 1]["a_prev"], calls[i]["outcome"].action), i
            assert timesteps[i + 1] == timesteps[i] + 1, i
    assert result["rollbacks"] == sum(flags)
    assert [s["rolled_back"] for s in result["steps"]] == flags


def test_a_rollback_right_after_a_kept_step_goes_back_to_that_step(recorded, monkeypatch):
    """Kept and rolled-back steps alternate (line 15's d > tau scripted: tau = -inf on every
    second step where run_episode allows a rollback, +inf otherwise), so each rollback follows a
    kept step. At every step a^- is the action of the last kept step (the start pose before any)
    and the timestep counts the kept steps; each rollback executes a^- + eps for that action, eps
    drawn from the loop's generator. An untrained tiny policy: the scripted expert acts and tau
    decides, so nothing here needs trained weights."""
    calls, timesteps, _ = recorded
    cfg, vocab = synthetic.tiny_config(n_views=1), synthetic.vocabulary()
    torch.manual_seed(0)
    monkeypatch.setitem(train._MODELS, ("untrained", "cpu"), (sgf.ForesightPolicy(cfg, vocab).eval(), cfg, vocab))
    step, generator_states = sgf.self_correcting_step, []  # the recording step

    def alternating(policy, o, a_prev, execute, observe_cloud, tau, generator, **kwargs):
        generator_states.append(generator.get_state())
        fire = math.isfinite(tau) and len(calls) % 2 == 1
        return step(policy, o, a_prev, execute, observe_cloud, -math.inf if fire else math.inf, generator, **kwargs)

    monkeypatch.setattr(sgf, "self_correcting_step", alternating)
    result = expert_plan.episode(job("untrained", "expert-on", tau=0.0))
    flags = [c["outcome"].rolled_back for c in calls]
    rollbacks = sum(flags)
    assert rollbacks >= 2 and flags[:2 * rollbacks] == [False, True] * rollbacks, flags
    last_kept, kept = calls[0]["a_prev"], 0  # a^- at reset: the start pose
    for i, call in enumerate(calls):
        assert same(call["a_prev"], last_kept), i
        assert timesteps[i] == kept, i
        if call["outcome"].rolled_back:
            eps_from = torch.Generator().set_state(generator_states[i])
            target = sgf.rollback_target(last_kept, cfg.rollback_noise, cfg.bounds, eps_from)
            assert same(call["outcome"].rollback_action, target), i
            assert not same(call["outcome"].rollback_action, call["outcome"].action), i
        else:
            last_kept, kept = call["outcome"].action, kept + 1
    assert result["rollbacks"] == rollbacks and result["key_poses"] == len(calls) + rollbacks


def test_rollbacks_stop_at_the_cap_and_each_costs_a_key_pose(checkpoint, recorded):
    calls, _, _ = recorded
    cap = train.load_checkpoint(checkpoint)[1].max_rollbacks
    result = expert_plan.episode(job(checkpoint, "expert-on", tau=-1.0))
    assert result["rollbacks"] == cap
    assert sum(c["outcome"].rolled_back for c in calls) == cap
    assert result["key_poses"] == len(calls) + cap  # a rolled-back step executes a and a^- + eps
    assert result["key_poses"] <= result["budget"]


def test_the_expert_replans_after_every_rollback(checkpoint, recorded):
    calls, _, plans = recorded
    result = expert_plan.episode(job(checkpoint, "expert-on", tau=-1.0))
    assert result["rollbacks"] > 0
    assert len(plans) == 1 + result["rollbacks"] + 1  # + 1: expert_keyframes counts the plan at reset


def test_no_rollback_without_the_detector_firing(checkpoint, recorded):
    calls, _, plans = recorded
    result = expert_plan.episode(job(checkpoint, "expert-on", tau=np.inf))
    assert result["rollbacks"] == 0 and not any(c["outcome"].rolled_back for c in calls)
    assert result["success"]  # the clean expert plan, untouched


def test_a_step_logs_every_detector_only_when_the_job_asks(checkpoint):
    """every_detector (runs that score the detectors) logs all six distances per step; without
    it only Algorithm 1's d, the same value, and the same episode."""
    every = expert_plan.episode(job(checkpoint, "expert-on", tau=np.inf))
    alone = expert_plan.episode({**job(checkpoint, "expert-on", tau=np.inf), "every_detector": False})
    keys = {"d_free", "eq8", "visible_outliers", "visible_outliers_free", "object_outliers", "object_outliers_free"}
    assert all(keys <= set(s) and s["d"] == s["visible_outliers"] for s in every["steps"])
    assert all(not keys & set(s) for s in alone["steps"])
    assert [s["d"] for s in alone["steps"]] == [s["d"] for s in every["steps"]]
    assert alone["success"] == every["success"] and alone["key_poses"] == every["key_poses"]


def test_the_oracle_rolls_back_through_algorithm_1_exactly_on_failed_steps(checkpoint, recorded):
    calls, _, _ = recorded
    result = expert_plan.episode(job(checkpoint, "expert-oracle", disturbance_prob=1.0, task="slide_block_to_target"))
    steps = result["steps"]
    assert any(s["failure"] for s in steps)
    allowed = 0
    for call, s in zip(calls, steps):
        assert s["rolled_back"] == call["outcome"].rolled_back  # the loop adds no rollback of its own
        if call["outcome"].rolled_back:
            assert s["failure"]
            allowed += 1
    assert allowed == result["rollbacks"] > 0
    first_failure = next(i for i, s in enumerate(steps) if s["failure"])
    assert steps[first_failure]["rolled_back"]  # nothing used up the cap before it


def test_the_oracle_never_rolls_back_a_clean_run(checkpoint, recorded):
    calls, _, _ = recorded
    result = expert_plan.episode(job(checkpoint, "expert-oracle"))
    assert len(calls) > 0 and not any(s["failure"] for s in result["steps"])
    assert result["rollbacks"] == 0 and result["success"]


def test_the_per_object_detector_is_line_14s_d_and_fires_on_a_nudged_object(checkpoint):
    """--detector object-outliers: Algorithm 1 thresholds sgf.object_outlier_distance (the step's
    d is the logged object_outliers), and with a nudge after every step it rolls back at tau 0.1
    where the clean run of the same seed does not (the tiny camera sees few points per object)."""
    nudged = expert_plan.episode({**job(checkpoint, "expert-on", tau=0.1, disturbance_prob=1.0,
                                         task="slide_block_to_target"), "detector": "object-outliers"})
    assert all(s["d"] == s["object_outliers"] for s in nudged["steps"])
    assert nudged["rollbacks"] > 0
    clean = expert_plan.episode({**job(checkpoint, "expert-on", tau=0.1, task="slide_block_to_target"),
                                  "detector": "object-outliers"})
    assert clean["rollbacks"] == 0 and clean["success"]


def test_step_distances_are_the_sgf_detectors_on_the_observed_clouds():
    """StepDistances keeps the last observation's cloud and labels for the per-object share: its
    d equals sgf.object_outlier_distance on scene_cloud of that observation, also when another
    observation's cloud was asked for in between."""
    env = tasks.make("slide_block_to_target", image_size=64, n_views=0, disturbance_prob=1.0)
    try:
        obs = env.reset(tasks.SPLIT_SEEDS["test"])
        camera, plan = env.cameras[0], env.expert()
        distances = evaluate.StepDistances(camera, obs, {"point_labels": torch.zeros(1, 1)}, True)
        after, _ = env.step(next(plan))
        later, _ = env.step(next(plan))
        ds = []
        for o_plus, other in ((after, later), (later, after)):
            P_plus = distances.cloud_of(o_plus)
            distances.cloud_of(other)
            cloud, labels = evaluate.scene_cloud(o_plus, camera, True, labels=True)
            want = sgf.object_outlier_distance(distances.before, distances.before_labels, cloud, labels, camera,
                                               distances.robot_before, evaluate.robot_pixels(o_plus), evaluate.NOT_OBJECTS)
            got = distances.object_outliers(distances.before, P_plus, o_plus, distances.before_labels)
            assert torch.equal(P_plus, cloud) and float(got) == float(want)
            ds.append(float(want))
        assert ds[0] != ds[1]  # two nudges, two different d: a stale cloud would give the first twice
    finally:
        env.close()
