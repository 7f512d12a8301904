"""Tests of Table 2's six tasks (tasks.TABLE2_TASK_NAMES): the --tasks specs, Table 1's names and
vocabulary kept for the reference run, and per task the expert, the success check, the
variations and a false alarm's rollback after every key pose (test_rollback_recovery's loop)."""
import json
import math
from pathlib import Path

import numpy as np
import pytest

import evaluate
import sgf
import tasks
from test_rollback_recovery import once, run_with_false_alarms

FAST = dict(image_size=16, n_views=0)  # rendering is not under test here
ROOT = Path(__file__).resolve().parent.parent
SEED = tasks.SPLIT_SEEDS["test"]
TABLE1_CLASSES = ("background", "table", "robot", "block", "target", "drawer", "handle", "jar", "lid", "tap",
                  "button", "broom", "dustpan", "dirt", "meat", "grill", "stick", "item", "cabinet")
OWN_CLASS = {"basketball_in_hoop": "ball", "change_clock": "clock", "phone_on_base": "phone",
             "put_rubbish_in_bin": "bin", "stack_wine": "bottle", "turn_oven_on": "oven"}


# ----------------------------------------------------------------------------------------------
# The suite: specs, names, vocabulary, semantic classes
# ----------------------------------------------------------------------------------------------

def test_task_specs_resolve_to_names():
    ten, six = list(tasks.TASK_NAMES), list(tasks.TABLE2_TASK_NAMES)
    assert tasks.resolve_tasks("all") == tasks.resolve_tasks("") == ten
    assert tasks.resolve_tasks("table2") == six and tasks.resolve_tasks("all16") == ten + six
    assert tasks.resolve_tasks(" stack_wine, open_drawer ") == ["stack_wine", "open_drawer"]
    for bad in ("nope", "stack_wine,nope", ",", "table3"):
        with pytest.raises(ValueError, match="valid: all, table2, all16") as e:
            tasks.resolve_tasks(bad)
        assert "close_jar" in str(e.value) and "turn_oven_on" in str(e.value)


def test_table1_stays_the_reference_runs_names_vocabulary_and_classes():
    saved = json.loads((ROOT / "reference" / "config.json").read_text())
    assert len(tasks.TASK_NAMES) == 10 and saved["args"]["tasks"] == "all"
    assert set(tasks.TASKS) == set(tasks.TASK_NAMES) | set(tasks.TABLE2_TASK_NAMES) and len(tasks.TASKS) == 16
    assert tasks.instruction_vocabulary() == saved["vocab"]  # what a model trained on the ten reads
    new = set(tasks.instruction_vocabulary(tasks.TABLE2_TASK_NAMES)) - set(saved["vocab"])
    assert {"hoop", "clock", "phone", "bin", "wine", "oven"} <= new
    assert evaluate.unknown_words(tasks.TASK_NAMES, sgf.Vocabulary(saved["vocab"])) == []
    assert evaluate.unknown_words(["stack_wine"], sgf.Vocabulary(saved["vocab"])) == sorted(
        set(tasks.instruction_vocabulary(["stack_wine"])) - set(saved["vocab"]))
    vocab = sgf.Vocabulary(saved["vocab"])  # and those words are read as the unknown token
    assert vocab.encode("put the wine bottle in the left slot", 8).tolist()[2] == sgf.UNKNOWN
    assert tasks.SEMANTIC_CLASSES[:len(TABLE1_CLASSES)] == TABLE1_CLASSES  # appended, never reordered
    assert len(tasks.SEMANTIC_CLASSES) <= saved["config"]["n_semantic_classes"] == sgf.Config.n_semantic_classes


# ----------------------------------------------------------------------------------------------
# Per task: expert, success check, variations, scene
# ----------------------------------------------------------------------------------------------

@pytest.mark.parametrize("name", tasks.TABLE2_TASK_NAMES)
def test_expert_succeeds_with_the_plan_counted_at_reset(name, envs):
    env = envs(name)
    for seed in range(3):
        env.reset(seed)
        counted = sum(1 for _ in env.expert())  # evaluate.expert_keyframes counts without stepping
        assert env.max_steps >= math.ceil(evaluate.Args.budget_factor * counted)
        env.reset(seed)
        infos = [env.step(a)[1] for a in env.expert()]
        assert env.success() and infos[-1]["success"], (name, seed, [i["error"] for i in infos])
        assert len(infos) == counted and all(i["ok"] and i["events"] == [] for i in infos), [i["error"] for i in infos]


@pytest.mark.parametrize("name", tasks.TABLE2_TASK_NAMES)
def test_not_solved_at_reset_nor_by_a_wrong_action(name, envs):
    env = envs(name)
    for seed in range(3):
        env.reset(seed)
        assert not env.success()
    wrong = tasks.Action((0.2, 0.28, 0.3), tasks.top_down(0.0), False, True)  # a far corner, closed
    _, info = env.step(wrong)
    assert info["ok"] and not info["success"] and not env.success()


@pytest.mark.parametrize("name", tasks.TABLE2_TASK_NAMES)
def test_variations_give_different_instructions(name, envs):
    env = envs(name)
    templates = [set(env.task.templates(v)) for v in range(env.n_variations)]
    assert env.n_variations >= 3
    assert all(not a & b for i, a in enumerate(templates) for b in templates[i + 1:])  # no instruction is shared
    for v in range(env.n_variations):
        env.reset(0, variation=v)
        assert env.instruction in templates[v]


@pytest.mark.parametrize("name", tasks.TABLE2_TASK_NAMES)
def test_scene_inside_the_workspace_and_seen_by_the_front_camera(name):
    env = tasks.make(name, image_size=32, n_views=1)
    obs = env.reset(3)
    seen = {tasks.SEMANTIC_CLASSES[i] for i in np.unique(obs["seg"][0])}
    assert {"table", "robot", OWN_CLASS[name]} <= seen, seen
    lo, hi = np.array(tasks.WORKSPACE_BOUNDS)
    for body_name, body in env.bodies.items():
        for link in range(-1, env.p.getNumJoints(body)) if body_name != "table" else ():
            a, b = np.array(env.p.getAABB(body, link))
            assert np.all(a >= lo - 0.02) and np.all(b <= hi + 0.02), (body_name, link, a, b)
    env.close()


# ----------------------------------------------------------------------------------------------
# A false alarm after any key pose leaves the task recoverable (Algorithm 1's rollback)
# ----------------------------------------------------------------------------------------------

@pytest.mark.parametrize("name", tasks.TABLE2_TASK_NAMES)
def test_a_false_alarm_after_any_key_pose_is_recoverable(name):
    env = tasks.make(name, **FAST)
    env.reset(SEED)
    n = 0  # the key poses an evaluation runs: it stops at success (before a lift or a release)
    for action in env.expert():
        n += 1
        if env.step(action)[1]["success"]:
            break
    env.close()
    for j in range(n):  # j = n - 1: after the step that succeeded
        r = run_with_false_alarms(name, SEED, once(lambda kept, env: kept == j))
        assert r["rollbacks"] == 1 and r["success"] and r["key_poses"] <= r["budget"], (j, r["errors"])
    r = run_with_false_alarms(name, SEED, lambda kept, env: True)
    assert r["rollbacks"] == sgf.Config.max_rollbacks
    assert r["success"] and r["key_poses"] <= r["budget"], r["errors"]


@pytest.mark.parametrize("name, key", [("basketball_in_hoop", "ball"), ("phone_on_base", "phone"),
                                       ("put_rubbish_in_bin", "piece"), ("stack_wine", "bottle")])
def test_a_rolled_back_grasp_puts_the_object_down_where_it_lay(name, key):
    env = tasks.make(name, **FAST)
    env.reset(SEED)
    body = env.task.state[key]
    start = env.position(body)
    env.close()
    r = run_with_false_alarms(name, SEED, once(lambda kept, env: env.held() == body))
    position, tilt = r["after_rollback"][0][body]
    # let go 5 cm up at the pre-grasp: a standing can or bottle may still rock by 8 deg when the
    # step ends (env._settle waits for the bodies' linear speed only), but it stands
    assert r["rollbacks"] == 1 and np.linalg.norm(position[:2] - start[:2]) < 0.02 and tilt < 0.3
    assert r["success"], r["errors"]


# ----------------------------------------------------------------------------------------------
# Built from the same parts: failure injection, perturbations, the demo cache
# ----------------------------------------------------------------------------------------------

def test_a_slip_is_recorded_and_the_expert_retries_from_where_the_ball_fell():
    env = tasks.make("basketball_in_hoop", slip_prob=1.0, **FAST)
    env.reset(0)
    grasp = next(a for a in env.expert() if not a.gripper_open)
    _, info = env.step(grasp)
    assert [e["type"] for e in info["events"]] == ["slip"] and env.held() is None
    env.slip_prob = 0.0
    for action in env.expert():
        env.step(action)
    assert env.success()
    env.close()


def test_a_disturbance_nudges_a_hinged_fixture_and_the_expert_follows_it():
    env = tasks.make("turn_oven_on", disturbance_prob=1.0, **FAST)
    env.reset(1)
    oven = env.position(env.task.state["oven"])
    _, info = env.step(next(env.expert()))
    nudge = [e for e in info["events"] if e["type"] == "disturbance"]
    assert nudge and nudge[0]["body"] == "oven" and np.linalg.norm(env.position(env.task.state["oven"]) - oven) > 0.015
    env.disturbance_prob = 0.0
    for action in env.expert():
        env.step(action)
    assert env.success()
    env.close()


def test_perturbations_change_colours_not_geometry():
    env = tasks.make("stack_wine", image_size=32, n_views=1)
    plain = env.reset(3)
    for perturbation in tasks.PERTURBATIONS:
        perturbed = env.reset(3, perturbation=perturbation)
        assert perturbed["depth"].tobytes() == plain["depth"].tobytes()
        assert perturbed["seg"].tobytes() == plain["seg"].tobytes()
        assert np.abs(perturbed["rgb"].astype(int) - plain["rgb"]).mean() > 1.0, perturbation
    env.close()


def test_a_demo_is_cached_and_replays_the_live_episode(tmp_path):
    counts = tasks.generate_demos(["change_clock"], 1, str(tmp_path), split="val", workers=1, image_size=16, n_views=1)
    assert counts["kept"] == 1
    demo = tasks.load_demo(tasks.list_demos(str(tmp_path), ["change_clock"], "val")[0])
    assert demo["task"] == "change_clock" and demo["seed"] == tasks.SPLIT_SEEDS["val"]
    env = tasks.make("change_clock", image_size=16, n_views=1)
    assert env.reset(demo["seed"])["rgb"].tobytes() == demo["rgb"][0].tobytes()
    assert demo["instruction"] == env.instruction and len(demo["action_position"]) == sum(1 for _ in env.expert())
    env.close()
