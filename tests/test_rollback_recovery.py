"""A false alarm must leave the task recoverable.

Algorithm 1 rolls back after a step that its detector flags: the arm goes to the previous key pose
a^- plus noise (sgf.rollback_target), then the expert plans afresh from the live state. When the
step was in fact fine, the task must still succeed within evaluate.py's budget. Each case runs
evaluate.run_episode itself, with line 15's test scripted to fire on chosen steps. Every case below
failed before the experts planned from the live state (studies/false_alarm_recovery.py measures
all tasks, seeds and rollback positions).
"""
import functools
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

FAST = dict(image_size=16, n_views=0)  # the tests that step an env themselves: rendering is not under test
SEED = tasks.SPLIT_SEEDS["test"]
MODEL = "untrained tiny policy"  # train._MODELS key (with the device): the expert acts, so no weights are needed


@functools.lru_cache(maxsize=None)
def untrained_model():
    """(policy, cfg, vocab) as train.cached_model returns them: 16 px images, one supervision
    view (what run_episode's env renders), the rollback settings of sgf.Config."""
    cfg, vocab = synthetic.tiny_config(n_views=1), synthetic.vocabulary()
    torch.manual_seed(0)
    return sgf.ForesightPolicy(cfg, vocab).eval(), cfg, vocab


def run_with_false_alarms(name: str, seed: int, alarm) -> dict:
    """evaluate.run_episode (condition expert-on: the clean expert acts) with a detector that fires
    where alarm(kept, env) says: kept is the number of key poses kept before this one, env the
    world right after it. It is asked where run_episode allows a rollback (it passes a finite tau:
    fewer than Config.max_rollbacks so far, budget left), as line 14's d (1 or 0, against tau =
    0.5). Every step it flags went fine, so every rollback is a false alarm."""
    made, errors, after_rollback, kept = [], [], [], [0]
    make, step = tasks.make, sgf.self_correcting_step

    def recording_make(*args, **kwargs):  # the episode's env, every refused step recorded
        env = make(*args, **kwargs)
        env_step = env.step

        def checked_step(action):
            o, info = env_step(action)
            errors.extend([] if info["ok"] else [info["error"]])
            return o, info
        env.step = checked_step
        made.append(env)
        return env

    def scripted(policy, o, a_prev, execute, observe_cloud, tau, generator, **kwargs):
        env = made[-1]
        if math.isfinite(tau):
            kwargs["distance"], tau = (lambda P_tilde, P_plus, o_plus: float(alarm(kept[0], env))), 0.5
        else:
            kwargs["distance"] = lambda P_tilde, P_plus, o_plus: 0.0
        outcome = step(policy, o, a_prev, execute, observe_cloud, tau, generator, **kwargs)
        if outcome.rolled_back:
            after_rollback.append({b: (env.position(b), env.tilt(b)) for b in env.bodies.values()})
        else:
            kept[0] += 1
        return outcome

    job = {"key": "k", "phase": "test", "condition": "expert-on", "task": name, "seed": 0, "episode": 0,
           "env_seed": seed, "tau": 0.0, "perturbation": None, "checkpoint": MODEL, "device": "cpu",
           "slip_prob": 0.0, "pose_noise": 0.0, "disturbance_prob": 0.0, "budget_factor": evaluate.Args.budget_factor,
           "ignore_robot": True, "detector": "visible-outliers"}
    with pytest.MonkeyPatch.context() as patch:
        patch.setattr(tasks, "make", recording_make)
        patch.setattr(sgf, "self_correcting_step", scripted)
        patch.setitem(train._MODELS, (MODEL, "cpu"), untrained_model())
        result = expert_plan.episode(job)
    return {"success": result["success"], "rollbacks": result["rollbacks"], "key_poses": result["key_poses"],
            "budget": result["budget"], "errors": errors, "after_rollback": after_rollback}


def once(condition):
    """A detector that fires once, on the first step after which condition(kept, env) holds."""
    fired = []

    def alarm(kept, env):
        if not fired and condition(kept, env):
            fired.append(kept)
            return True
        return False
    return alarm


# ----------------------------------------------------------------------------------------------
# A rolled-back grasp puts the object down where it lay (it used to drop from the start pose)
# ----------------------------------------------------------------------------------------------

GRASPS = [("sweep_to_dustpan", "broom", SEED), ("reach_and_drag", "stick", SEED), ("close_jar", "lid", SEED + 1),
          ("meat_off_grill", "meat", SEED)]  # task, its object in task.state, a seed that failed


@pytest.mark.parametrize("name, key, seed", GRASPS)
def test_a_false_alarm_after_a_grasp_is_recoverable(name, key, seed):
    env = tasks.make(name, **FAST)
    env.reset(seed)
    body = env.task.state[key]
    start = env.position(body)
    env.close()
    r = run_with_false_alarms(name, seed, once(lambda kept, env: env.held() == body))
    assert r["rollbacks"] == 1
    position, tilt = r["after_rollback"][0][body]
    assert np.linalg.norm(position[:2] - start[:2]) < 0.02 and tilt < 0.1  # put down, not dropped
    assert r["success"] and r["key_poses"] <= r["budget"], r["errors"]


# ----------------------------------------------------------------------------------------------
# open_drawer: a rolled-back pull pushes the drawer shut; the re-plan pulls again from the hook
# ----------------------------------------------------------------------------------------------

def test_a_rolled_back_pull_is_followed_by_the_pull_alone():
    r = run_with_false_alarms("open_drawer", SEED, once(lambda kept, env: env.success()))
    assert r["rollbacks"] == 1 and r["success"], r["errors"]
    assert r["key_poses"] == 3 + 1 + 1  # the plan, the rollback, the pull from where the fingers are hooked


def test_open_drawer_survives_a_detector_that_always_fires():
    r = run_with_false_alarms("open_drawer", SEED, lambda kept, env: True)
    assert r["rollbacks"] == sgf.Config.max_rollbacks
    assert r["success"] and not r["errors"], r["errors"]  # the env never refuses a step within the budget


# ----------------------------------------------------------------------------------------------
# push_buttons: rolling back to a press pose presses that button again
# ----------------------------------------------------------------------------------------------

THREE_BUTTONS = SEED + 3  # its variation pushes three buttons


@pytest.mark.parametrize("j", [2, 4])  # after the second press (re-presses the first), after the lift
def test_push_buttons_recovers_from_a_rollback_to_a_press(j):
    r = run_with_false_alarms("push_buttons", THREE_BUTTONS, once(lambda kept, env: kept == j))
    assert r["rollbacks"] == 1 and r["success"] and r["key_poses"] <= r["budget"], r["errors"]


def test_push_buttons_counts_presses_in_order_as_rlbench_does():
    env = tasks.make("push_buttons", **FAST)
    env.reset(THREE_BUTTONS)
    a, b, c = env.task.state["sequence"]
    for presses, done in (([a, b, c], True), ([a, b, a, c], True), ([a, a, b, b, c], True), ([a, c, b], False),
                          ([b, c], False), ([c, b, a], False)):
        env.task.state["presses"] = presses
        assert env.success() == done, presses
    env.close()


# ----------------------------------------------------------------------------------------------
# stack_blocks: a rolled-back place; the re-plan goes on from the live tower
# ----------------------------------------------------------------------------------------------

def test_stack_blocks_recovers_from_a_rollback_after_a_place():
    def placed(kept, env):  # the first block stands on the target
        first, target = env.position(env.task.state["blocks"][0]), env.position(env.task.state["target"])
        return env.held() is None and np.linalg.norm(first[:2] - target[:2]) < tasks.TARGET_SIZE / 2
    r = run_with_false_alarms("stack_blocks", SEED + 6, once(placed))
    assert r["rollbacks"] == 1 and r["success"] and r["key_poses"] <= r["budget"], r["errors"]


# ----------------------------------------------------------------------------------------------
# Every task: a detector that always fires, and an env that never ends an episode before its budget
# ----------------------------------------------------------------------------------------------

@pytest.mark.parametrize("name", tasks.TASK_NAMES)
def test_every_task_survives_a_detector_that_always_fires(name):
    r = run_with_false_alarms(name, SEED, lambda kept, env: True)
    assert r["rollbacks"] == sgf.Config.max_rollbacks
    assert r["success"] and r["key_poses"] <= r["budget"], r["errors"]


@pytest.mark.parametrize("name", tasks.TASK_NAMES)
def test_the_env_allows_the_whole_evaluation_budget(name):
    env = tasks.make(name, **FAST)
    for seed in range(SEED, SEED + 5):
        env.reset(seed)
        keyframes = sum(1 for _ in env.expert())  # as evaluate.expert_keyframes counts them
        assert env.max_steps >= math.ceil(evaluate.Args.budget_factor * keyframes), (seed, keyframes)
    env.close()


@pytest.mark.parametrize("name", tasks.TASK_NAMES)
def test_the_plan_counted_at_reset_is_the_plan_executed(name):
    """evaluate.expert_keyframes counts the plan without stepping it: an expert that reads the live
    state must still plan the same number of key poses from a fresh reset."""
    env = tasks.make(name, **FAST)
    for seed in (SEED, SEED + 1):
        env.reset(seed)
        counted = sum(1 for _ in env.expert())
        env.reset(seed)
        executed = 0
        for action in env.expert():
            env.step(action)
            executed += 1
        assert counted == executed and env.success(), (seed, counted, executed)
    env.close()
