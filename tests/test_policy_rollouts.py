"""Self-correction on the learned policy's own states: phase 3 also fits the policy's rollouts
(tasks.record_episode, train.policy_rollout), tau comes from the clean steps of the actor that d
judges, and the main command reports the learned policy under injected failures as its own table."""
import json
import math
import sys
from pathlib import Path

import numpy as np
import pytest
import torch
from hypothesis import given, settings, strategies as st

import evaluate
import synthetic
import tasks
import train

sys.path.insert(0, str(Path(__file__).resolve().parent.parent / "studies"))
import failure_detection  # noqa: E402

TASK = "open_drawer"


@pytest.mark.parametrize("knock", [0.0, 1.0])
def test_a_recorded_episode_marks_exactly_the_steps_with_an_injected_failure(knock):
    """Every step knocks an object (disturbance 1) or none does (0): step_failed is all ones or
    all zeros, one per recorded action, beside the true motion of each step."""
    env = tasks.make(TASK, image_size=16, n_views=1, disturbance_prob=knock)
    try:
        obs = env.reset(3)
        plan = env.expert()
        episode = tasks.record_episode(env, obs, lambda o, k: next(plan, None))
    finally:
        env.close()
    K = len(episode["action_position"])
    assert K >= 2 and episode["step_failed"].shape == (K,) and episode["front_flow"].shape[0] == K
    assert episode["step_failed"].tolist() == [int(knock)] * K


def test_record_episode_stops_when_the_chooser_does_and_at_max_steps():
    env = tasks.make(TASK, image_size=16, n_views=1, max_steps=2)
    try:
        obs = env.reset(0)
        plan = env.expert()
        assert len(tasks.record_episode(env, obs, lambda o, k: next(plan))["action_position"]) == 2
        obs = env.reset(0)
        episode = tasks.record_episode(env, obs, lambda o, k: None)
    finally:
        env.close()
    assert len(episode["action_position"]) == 0 and len(episode["rgb"]) == 1  # the first observation alone


def test_phase_3_leaves_out_the_steps_with_an_injected_failure():
    demos = [synthetic.make_demo(), synthetic.make_demo()]
    demos[1]["step_failed"] = np.array([0, 1, 0], np.uint8)
    assert train.foresight_transitions(demos) == [(0, 0), (0, 1), (0, 2), (1, 0), (1, 2)]
    assert train.transition_index(demos) == [(i, k) for i in range(2) for k in range(3)]  # the policy's data: all


def test_a_rollout_is_the_policys_own_episode_recorded_as_a_demo(tiny_checkpoint):
    """train.policy_rollout's actions are what the checkpoint's policy decodes from each recorded
    observation, and the episode is a demo that phase 3's cache reads."""
    seed = tasks.SPLIT_SEEDS["train"] + train.ROLLOUT_SEED_OFFSET
    episode = train.policy_rollout((str(tiny_checkpoint), TASK, seed, {}))
    model, cfg, vocab, _ = train.load_checkpoint(tiny_checkpoint)
    model.eval()
    env = tasks.make(TASK, image_size=cfg.image_size, n_views=cfg.n_views)
    try:
        env.reset(seed)
        for k in range(len(episode["action_position"])):
            obs = {key: episode[key][k] for key in ("rgb", "depth", "seg", "proprio", "gripper_pose")}
            obs["instruction"] = str(episode["instruction"])
            a, _ = model.act(train.policy_batch(obs, env.cameras[0], cfg, vocab, k))
            np.testing.assert_allclose(episode["action_position"][k], a["position"][0].numpy(), atol=1e-6)
            assert bool(episode["action_gripper_open"][k]) == bool(a["gripper_open"][0] > 0.5)
    finally:
        env.close()
    assert len(episode["action_position"]) >= 1 and not episode["step_failed"].any()  # clean: no injected failure
    assert len(train.cache_gaussians(model, [episode], cfg, vocab, torch.device("cpu"))) == len(episode["step_failed"])


def test_iterations_scale_phase_3_unless_set():
    def config(*argv):
        return train.make_config(train.parse_args(list(argv)))
    default = config()
    assert (default.foresight_iterations, default.foresight_rollouts) == (4500, 10)
    tiny = config("--iterations", "24")
    assert (tiny.foresight_iterations, tiny.foresight_rollouts) == (14, 1)  # 24/8000 of the default, at least 1
    given_ = config("--iterations", "24", "--set", "foresight_iterations=5", "--set", "foresight_rollouts=0")
    assert (given_.foresight_iterations, given_.foresight_rollouts) == (5, 0)


@settings(max_examples=25, deadline=None)
@given(st.lists(st.tuples(st.floats(0, 1), st.booleans(), st.booleans()), min_size=1, max_size=30),
       st.floats(0.5, 0.99))
def test_the_tau_rule_reads_no_failure_label(steps, quantile):
    """choose_tau reads d alone: flipping every failure label leaves it unchanged, and it is the
    observed d whose false-alarm rate is closest to 1 - quantile (the larger on a tie), by brute force."""
    logged = [{"d": d, "failure": f, "policy_failure": p} for d, f, p in steps]
    flipped = [{**s, "failure": not s["failure"], "policy_failure": not s["policy_failure"]} for s in logged]
    tau = evaluate.choose_tau(logged, quantile)
    ds = [d for d, _, _ in steps]
    best, gap = None, math.inf
    for v in sorted(set(ds), reverse=True):  # the larger first: a later value must be strictly closer
        above = sum(d > v for d in ds)
        if abs(above - (1.0 - quantile) * len(ds)) < gap:
            best, gap = v, abs(above - (1.0 - quantile) * len(ds))
    assert tau == evaluate.choose_tau(flipped, quantile) == best


def test_a_saturated_tail_still_gives_a_threshold_that_can_fire():
    """6 % of the clean steps at the share's maximum 1: the 95 % quantile is 1, which no step can
    pass; the rule takes the largest d below it, whose false-alarm rate (6 %) is the closest to 5 %."""
    steps = [{"d": d} for d in [0.01 * k for k in range(94)] + [1.0] * 6]
    assert float(np.quantile([s["d"] for s in steps], 0.95)) == 1.0
    tau = evaluate.choose_tau(steps, 0.95)
    assert tau == pytest.approx(0.93) and sum(s["d"] > tau for s in steps) == 6


def test_the_main_command_reports_the_learned_policy_under_injected_failures(tiny_checkpoint, tmp_path, capsys):
    """A clean run with --injected-episodes: tau from the learned policy's own clean validation
    steps, then the extra table (no correction, Algorithm 1, the simulator's truth) under
    tasks.INJECTED_FAILURES on the same test seeds, in its own report and in results.md; no
    detection table (studies/failure_detection.py prints it from the same episodes, none run again)."""
    out = tmp_path / "eval"
    report = evaluate.main(["--checkpoint", str(tiny_checkpoint), "--tasks", TASK, "--episodes", "1", "--seeds", "0",
                            "--set", "val_episodes=1", "--set", "sweep=none", "--perturbations", "none",
                            "--set", "injected_episodes=2", "--workers", "1", "--out", str(out)])
    records = [json.loads(line) for line in (out / "episodes.jsonl").read_text().splitlines()]
    val = [r for r in records if r["phase"] == "val"]
    assert [r["condition"] for r in val] == ["off"]  # run once, shared by both reports
    injected = [r for r in records if r["phase"] == "test" and "|0.3|0.0|0.1|" in r["key"]]
    assert sorted(r["condition"] for r in injected) == ["off"] * 2 + ["on"] * 2 + ["oracle"] * 2

    text = (out / "results_injected.md").read_text()
    tables = [t for t in text.split("\n\n") if t.startswith("|")]
    table1 = [row.strip("|").split("|") for row in tables[0].splitlines()]
    assert [row[0].strip() for row in table1[2:]] == ["off", "on", "oracle"]
    for row in table1[2:]:
        condition = row[0].strip()
        want = 100.0 * np.mean([r["success"] for r in injected if r["condition"] == condition])
        assert float(row[1]) == pytest.approx(want, abs=0.05)
    assert "Failure detection" not in text and "AUROC" not in text
    assert set(report["injected"]) >= {"off", "on", "oracle"} and "auroc" not in report["injected"]
    assert "slip 0.3, pose noise 0.0 m, disturbance 0.1" in text
    main = (out / "results.md").read_text()
    assert main.index("failure injection: slip 0.0") < main.index("# An extra experiment beside the paper's protocol")
    assert "Failure detection" not in main

    study = failure_detection.main(["--checkpoint", str(tiny_checkpoint), "--tasks", TASK, "--episodes", "2",
                                    "--seeds", "0", "--set", "val_episodes=1", "--workers", "1", "--out", str(out)])
    assert (out / "episodes.jsonl").read_text().splitlines() == [json.dumps(r) for r in records]  # nothing ran again
    detection = (out / "failure_detection.md").read_text()
    assert "## Failure detection, learned policy without correction" in detection
    assert [study[k] for k in ("off", "on", "oracle")] == [report["injected"][k] for k in ("off", "on", "oracle")]
    assert 0.0 <= study["auroc"] <= 1.0 or math.isnan(study["auroc"])


def test_a_results_folder_never_reports_another_checkpoints_episodes(tiny_checkpoint, tmp_path, monkeypatch):
    """The resume key names the checkpoint by content: another checkpoint into the same --out runs
    its own episodes; the same content again (even at another path) skips what it finished."""
    other = tmp_path / "other.pt"
    payload = torch.load(tiny_checkpoint, weights_only=True)
    payload["model"] = {k: v + 1.0 if v.is_floating_point() else v for k, v in payload["model"].items()}
    torch.save(payload, other)
    same = tmp_path / "same.pt"
    same.write_bytes(tiny_checkpoint.read_bytes())
    ran = []
    monkeypatch.setattr(evaluate, "run_episode", lambda job: ran.append(job["checkpoint"]) or {
        "key": job["key"], "phase": job["phase"], "success": False})
    path, done = str(tmp_path / "episodes.jsonl"), {}
    for checkpoint in (tiny_checkpoint, other, same):
        args = evaluate.parse_args(["--checkpoint", str(checkpoint), "--workers", "1", "--out", str(tmp_path / "e")])
        evaluate.run_jobs(evaluate.make_jobs("test", [TASK], [0], 2, ["off"], None, args), args, path, done)
    assert ran == [str(tiny_checkpoint)] * 2 + [str(other)] * 2  # same.pt found its episodes done


def test_another_checkpoints_default_folder_is_beside_it():
    assert evaluate.parse_args([]).out == "runs/reference/eval"
    assert evaluate.parse_args(["--checkpoint", "runs/default/weights.pt"]).out == "runs/default/eval"
    assert evaluate.parse_args(["--checkpoint", "runs/default/weights.pt", "--quick"]).out == "runs/default/eval_quick"
