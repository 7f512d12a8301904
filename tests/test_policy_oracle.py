"""The policy-failure oracle (studies/policy_oracle.py): the world saved and put back (tasks'
snapshot / restore), the scripted expert tried from a state (expert_probe), the verdict on one step
(policy_failure) and its use as line 14's d (the 'policy-oracle' row)."""
import sys
from pathlib import Path

import numpy as np
import pytest

import evaluate
import tasks

sys.path.insert(0, str(Path(__file__).resolve().parent.parent / "studies"))
import policy_oracle  # noqa: E402

FAST = dict(image_size=16, n_views=0)


def world(env) -> dict:
    """What a step can change: every body's pose, every joint, the grasp, the hand's belief."""
    p = env.p
    bodies = range(p.getNumBodies())
    return {"poses": np.concatenate([np.concatenate(p.getBasePositionAndOrientation(b)) for b in bodies]),
            "joints": np.array([s[0] for b in bodies if p.getNumJoints(b)
                                for s in p.getJointStates(b, range(p.getNumJoints(b)))]),
            "held": env.held(), "gripper_open": env.robot.gripper_open, "timestep": env.timestep,
            "task_state": repr(env.task.state)}


def assert_same_world(a: dict, b: dict, atol: float):
    np.testing.assert_allclose(a["poses"], b["poses"], atol=atol)
    np.testing.assert_allclose(a["joints"], b["joints"], atol=atol)
    assert [a[k] for k in ("held", "gripper_open", "timestep", "task_state")] == \
           [b[k] for k in ("held", "gripper_open", "timestep", "task_state")]


@pytest.mark.parametrize("name, slip", [("stack_blocks", 0.0), ("push_buttons", 0.0), ("stack_blocks", 0.5)])
def test_a_restored_world_is_the_saved_one_and_the_same_step_repeats(name, slip):
    """At every key pose of the expert's episode: restore gives back the saved world exactly,
    and the step run again from it ends where the first run did (within 1 mm: PyBullet's warm
    start differs in the last digits). This needs the motors' targets re-applied, a grasp
    constraint removed or made again by hand (stack blocks grasps and releases; push buttons
    latches presses in the task's state) and, with slips injected, the injection's stream."""
    env = tasks.make(name, **FAST, slip_prob=slip)
    try:
        env.reset(0)
        plan, grasps, releases = env.expert(), 0, 0
        while not env.success() and env.timestep < 12:
            action = next(plan, None)
            if action is None:  # a slip can end the plan early
                break
            saved, snap = world(env), env.snapshot()
            env.step(action)
            first = world(env)
            grasps += first["held"] is not None and saved["held"] is None
            releases += first["held"] is None and saved["held"] is not None
            env.restore(snap)
            assert_same_world(world(env), saved, atol=0.0)
            env.step(action)
            assert_same_world(world(env), first, atol=1e-3)
            env.forget(snap)
        assert name != "stack_blocks" or grasps >= 2 and releases >= 2  # both constraint paths were taken
    finally:
        env.close()


def test_a_restored_world_stands_still():
    """Left to settle after a restore, nothing moves: the motors hold the saved pose, not the
    targets of the steps that were undone (PyBullet's restoreState keeps those)."""
    env = tasks.make("stack_blocks", **FAST)
    try:
        env.reset(0)
        plan = env.expert()
        env.step(next(plan))
        saved, snap = world(env), env.snapshot()
        env.step(next(plan))
        env.step(next(plan))  # grasped and lifted: the arm's and the fingers' targets changed
        env.restore(snap)
        env._settle()
        assert_same_world(world(env), saved, atol=1e-3)
    finally:
        env.close()


def test_probing_the_expert_leaves_the_episode_as_it_would_have_been():
    """An episode with expert_probe before every step ends as one without (the same success,
    injected events and timestep, the last depth image within 1 mm: PyBullet's warm start after a
    restore differs in the last digits): the probe's world is put back, random streams included."""
    ends = []
    for probe in (False, True):
        env = tasks.make("put_item_in_drawer", **FAST, slip_prob=0.3)  # the injection's stream must be put back too
        try:
            obs = env.reset(3)
            events = []
            for action in env.expert():
                if probe:
                    env.expert_probe()
                obs, info = env.step(action)
                events.append([e["type"] for e in info["events"]])
            ends.append((obs["depth"], events, env.success(), env.timestep))
        finally:
            env.close()
    assert ends[0][1:] == ends[1][1:] and any(ends[0][1])  # a slip was drawn: the stream was exercised
    np.testing.assert_allclose(ends[0][0], ends[1][0], atol=1e-3)


def test_the_expert_finishes_from_reset_and_not_from_a_ruined_scene():
    env = tasks.make("stack_blocks", **FAST)
    try:
        env.reset(0)
        first = env.expert_probe()
        assert first == {"finishes": True, "steps": first["steps"], "first_grasps": False}  # a pre-grasp first
        assert 2 <= first["steps"] <= tasks.EXPERT_PROBE_STEPS and not env.success() and env.timestep == 0
        block = env.task.state["blocks"][0]
        env.p.resetBasePositionAndOrientation(block, (0.3, 0.6, 0.03), (0, 0, 0, 1))  # off the arm's reach
        assert env.expert_probe()["finishes"] is False
    finally:
        env.close()


def test_first_grasps_is_true_just_before_the_expert_closes_on_a_block():
    env = tasks.make("stack_blocks", **FAST)
    try:
        env.reset(0)
        plan = env.expert()
        env.step(next(plan))  # the pre-grasp: the next key pose closes the hand on the block
        assert env.expert_probe()["first_grasps"] is True and env.held() is None
    finally:
        env.close()


PROBE = lambda finishes, grasps=False: {"finishes": finishes, "steps": 3, "first_grasps": grasps}  # noqa: E731


@pytest.mark.parametrize("before, after, nothing, failed", [
    (PROBE(True), PROBE(True), False, False),         # still on course
    (PROBE(True), PROBE(False), False, True),         # the step ruined a finishable scene
    (PROBE(False), PROBE(False), False, False),       # lost already before it: not this step's failure
    (PROBE(False), PROBE(True), False, False),        # it mended things
    (PROBE(True, True), PROBE(True), True, True),     # closed on nothing where the expert would grasp
    (PROBE(True, False), PROBE(True), True, False),   # closed on nothing where the expert would not (a push)
])
def test_the_policy_failure_verdict(before, after, nothing, failed):
    assert policy_oracle.policy_failure(before, {"probe": after, "closed_on_nothing": nothing}) is failed


@pytest.fixture(scope="module")
def scripted(tiny_checkpoint, tmp_path_factory):
    """The tiny checkpoint's episodes with the expert's verdict scripted: the expert can finish
    from every state but the one after the second executed key pose, so step 2 (index 1) fails."""
    out = tmp_path_factory.mktemp("policy_oracle")
    args = evaluate.parse_args(["--checkpoint", str(tiny_checkpoint), "--workers", "1", "--out", str(out)])
    calls = []

    def probe(env, max_steps=tasks.EXPERT_PROBE_STEPS):
        calls.append(env.timestep)
        return {"finishes": env.timestep != 2, "steps": 1, "first_grasps": False}

    mp = pytest.MonkeyPatch()
    mp.setattr(tasks._Env, "expert_probe", probe)
    try:
        jobs = policy_oracle.labelled(evaluate.make_jobs("test", ["open_drawer"], [0], 1, ["off", "policy-oracle"], 0.1,
                                                         args))
        yield {j["condition"]: policy_oracle.episode(j) for j in jobs}, jobs, calls
    finally:
        mp.undo()


def test_every_labelled_step_logs_the_verdict_and_every_detector(scripted):
    results, jobs, _ = scripted
    assert all(j["label_policy"] and j["every_detector"] and j["key"].endswith("|policy-labels") for j in jobs)
    steps = results["off"]["steps"]
    assert [s["policy_failure"] for s in steps] == [i == 1 for i in range(len(steps))]
    assert [s["expert_could_finish"] for s in steps][:3] == [True, True, False]
    assert all("object_outliers" in s and "d_free" in s for s in steps)


def test_the_policy_oracle_row_rolls_back_where_the_verdict_says_failed(scripted):
    """Line 14 with the verdict as d: the failed step is rolled back, and the step after the
    rollback starts from the state the rollback left (probed again: the timestep is 3 there)."""
    results, _, calls = scripted
    steps = results["policy-oracle"]["steps"]
    assert [s["rolled_back"] for s in steps][:3] == [False, True, False]
    assert results["policy-oracle"]["rollbacks"] == 1
    assert steps[2]["expert_could_finish"] is True  # after the rollback (timestep 3), not after the failed step


def test_evaluate_py_labels_nothing(tiny_checkpoint, tmp_path):
    args = evaluate.parse_args(["--checkpoint", str(tiny_checkpoint), "--out", str(tmp_path)])
    jobs = evaluate.make_jobs("test", ["open_drawer"], [0], 1, ["off", "on"], 0.1, args)
    assert not any("label_policy" in j for j in jobs) and not any(j["key"].endswith("labels") for j in jobs)
    record = evaluate.run_episode(jobs[0])
    assert record["steps"] and not any("policy_failure" in s for s in record["steps"])


def test_the_report_scores_the_detectors_against_the_verdict_and_has_the_row(tiny_checkpoint, tmp_path, monkeypatch):
    monkeypatch.setattr(tasks._Env, "expert_probe", lambda env, max_steps=20: {
        "finishes": env.timestep != 2, "steps": 1, "first_grasps": False})
    out = tmp_path / "eval"
    summary = policy_oracle.main(["--checkpoint", str(tiny_checkpoint), "--tasks", "open_drawer", "--episodes", "1",
                             "--seeds", "0", "--set", "val_episodes=0", "--tau", "0.5", "--set", "sweep=none",
                             "--perturbations", "none", "--workers", "1",
                             "--set", "injected_episodes=0", "--out", str(out)])
    text = (out / "results.md").read_text()
    assert "| policy-oracle |" in text and "`policy-oracle` rolled back 1 times in 1 test episodes" in text
    title = next(line for line in text.splitlines() if line.startswith("## Detecting the learned policy's own"))
    n = len(next(r for r in evaluate.load_done(str(out / "episodes.jsonl")).values() if r["condition"] == "off")["steps"])
    assert f"1 of {n} key-pose steps failed; after 1 the expert could no longer finish, 0 closed" in title
    assert 0.0 <= summary["policy_auroc"] <= 1.0 and "auroc" not in summary  # no injected label, no such table
