"""A false alarm must leave the task recoverable.

Algorithm 1 rolls back after a step that its detector flags: the arm goes to the previous key pose
a^- plus noise (sgf.rollback_target, executed as evaluate.run_episode executes it), then the expert
plans afresh from the live state. When the step was in fact fine, the task must still succeed
within evaluate.py's budget. Every case below failed before the experts planned from the live state
(benchmarks/false_alarm_recovery.py measures all tasks, seeds and rollback positions).
"""
import math
import os
import subprocess
import sys

import numpy as np
import pytest
import torch

import evaluate
import sgf
import tasks

FAST = dict(image_size=16, n_views=0)  # rendering is not under test here
SEED = tasks.SPLIT_SEEDS["test"]
ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))


def run_with_false_alarms(name: str, seed: int, alarm) -> dict:
    """evaluate.run_episode's loop (condition expert-on) over the clean expert, with a detector
    that fires where alarm(kept, env) says: kept is the number of key poses kept before this one,
    env the world right after it. Every step it flags went fine, so every rollback is a false alarm.
    A rollback is allowed as in run_episode: fewer than Config.max_rollbacks so far, budget left."""
    cfg = sgf.Config()
    env = tasks.make(name, **FAST)
    try:
        obs = env.reset(seed)
        budget = math.ceil(evaluate.Args.budget_factor * sum(1 for _ in env.expert()))  # expert_keyframes
        obs = env.reset(seed)
        generator = torch.Generator().manual_seed(seed)
        pose = np.asarray(obs["gripper_pose"], dtype=np.float64)
        a_prev = {"position": torch.tensor(pose[:3], dtype=torch.float32),
                  "quaternion": torch.tensor(pose[3:], dtype=torch.float32),
                  "gripper_open": bool(obs["proprio"][0] > 0.5), "avoid_collisions": True}
        plan = env.expert()
        executed, kept, rollbacks, errors, after_rollback = 0, 0, 0, [], []
        while executed < budget and not env.success():
            try:
                a = next(plan)
            except StopIteration:
                break
            action = {"position": torch.tensor([a.position], dtype=torch.float32)[0],
                      "quaternion": torch.tensor([a.quaternion], dtype=torch.float32)[0],
                      "gripper_open": bool(a.gripper_open), "avoid_collisions": bool(a.avoid_collisions)}
            allow = rollbacks < cfg.max_rollbacks and executed + 1 < budget
            _, info = env.step(evaluate.to_env_action(action))
            executed += 1
            errors += [] if info["ok"] else [info["error"]]
            if allow and alarm(kept, env):
                _, info = env.step(evaluate.to_env_action(
                    sgf.rollback_target(a_prev, cfg.rollback_noise, cfg.bounds, generator)))
                executed += 1
                rollbacks += 1
                errors += [] if info["ok"] else ["rollback: " + info["error"]]
                after_rollback.append({b: (env.position(b), env.tilt(b)) for b in env.bodies.values()})
                plan = env.expert()  # the arm is back at a^-: replan from there
            else:
                a_prev = action
                kept += 1
        return {"success": bool(env.success()), "rollbacks": rollbacks, "key_poses": executed, "budget": budget,
                "errors": errors, "after_rollback": after_rollback}
    finally:
        env.close()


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


def test_false_alarm_benchmark_runs():
    out = subprocess.run([sys.executable, os.path.join(ROOT, "benchmarks", "false_alarm_recovery.py"),
                          "--tasks", "open_drawer", "--seeds", "1"], capture_output=True, text=True, timeout=120,
                         env={**os.environ, "OMP_NUM_THREADS": "1"})
    assert out.returncode == 0, out.stderr
    assert "| open_drawer | 100% | 100% |" in out.stdout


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
