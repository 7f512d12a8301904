"""Tests of tasks.py: the PyBullet suite, its experts, failure injection, perturbations, demos."""
import math
import os
import re

import numpy as np
import pytest
import torch

import sgf
import tasks

EXPERT_SEEDS = range(5)
FAST = dict(image_size=16, n_views=0)  # rendering is not under test here


def run_expert(env, seed, **reset):
    env.reset(seed, **reset)
    infos = [env.step(a)[1] for a in env.expert()]
    return env.success(), infos


# ----------------------------------------------------------------------------------------------
# The suite's fixed interface
# ----------------------------------------------------------------------------------------------

def test_names_categories_and_variations():
    assert tasks.TASK_NAMES == ("close_jar", "open_drawer", "sweep_to_dustpan", "meat_off_grill", "turn_tap",
                                "slide_block_to_target", "put_item_in_drawer", "reach_and_drag",
                                "push_buttons", "stack_blocks")
    assert set(tasks.CATEGORIES) == set(tasks.TASK_NAMES)
    assert tasks.CATEGORIES["push_buttons"] == "Planning" and tasks.CATEGORIES["close_jar"] == "Screw"
    assert set(tasks.CATEGORIES.values()) == {"Planning", "Long", "Tools", "Motion", "Screw", "Occlusion"}
    assert sum(tasks.TASKS[n].n_variations for n in tasks.TASK_NAMES) > 100
    lo, hi = np.array(tasks.WORKSPACE_BOUNDS)
    np.testing.assert_allclose(hi - lo, 0.64)


def test_unknown_task_is_a_clear_error():
    with pytest.raises(ValueError, match="valid tasks: close_jar"):
        tasks.make("fold_laundry")
    with pytest.raises(ValueError, match="valid tasks"):
        tasks.list_demos("/nonexistent", ["fold_laundry"], "train")


def test_top_down_quaternion_points_the_gripper_down():
    for yaw in (-1.0, 0.0, 0.7):
        R = sgf.quat_to_matrix(torch.tensor(tasks.top_down(yaw), dtype=torch.float64))
        np.testing.assert_allclose(R[:, 2], [0, 0, -1], atol=1e-12)  # approach axis down
        np.testing.assert_allclose(R[:2, 1], [math.sin(yaw), -math.cos(yaw)], atol=1e-12)  # closing axis


@pytest.mark.parametrize("name", tasks.TASK_NAMES)
def test_observation_layout(name):
    env = tasks.make(name, image_size=32, n_views=2)
    obs = env.reset(3)
    V, H = 3, 32
    assert obs["rgb"].shape == (V, H, H, 3) and obs["rgb"].dtype == np.uint8
    assert obs["depth"].shape == (V, H, H) and obs["depth"].dtype == np.float32
    assert obs["seg"].shape == (V, H, H) and obs["seg"].dtype == np.int16
    assert obs["seg"].max() < len(tasks.SEMANTIC_CLASSES)
    assert obs["points"].dtype == np.float32 and obs["points"].shape[1] == 3 and len(obs["points"]) > 100
    assert obs["colors"].shape == obs["points"].shape and 0 <= obs["colors"].min() and obs["colors"].max() <= 1
    assert bool(sgf.in_bounds(torch.from_numpy(obs["points"]), tasks.WORKSPACE_BOUNDS).all())
    assert obs["proprio"].shape == (3,) and obs["proprio"][0] == 1.0  # starts open
    assert obs["gripper_pose"].shape == (7,) and obs["timestep"] == 0
    assert obs["instruction"] == env.instruction and env.instruction in env.task.templates(env.variation)
    assert len(env.cameras) == V and all(isinstance(c, sgf.Camera) for c in env.cameras)
    seen = {tasks.SEMANTIC_CLASSES[i] for i in np.unique(obs["seg"][0])}
    assert {"table", "robot"} <= seen and len(seen) >= 3  # the task's own objects show in the front view
    env.close()


@pytest.mark.parametrize("name", tasks.TASK_NAMES)
def test_task_objects_inside_the_workspace(name, envs):
    env = envs(name)
    lo, hi = np.array(tasks.WORKSPACE_BOUNDS)
    for seed in range(3):
        env.reset(seed)
        for body_name, body in env.bodies.items():
            if body_name == "table":
                continue
            for link in range(-1, env.p.getNumJoints(body)):
                a, b = np.array(env.p.getAABB(body, link))
                assert np.all(a >= lo - 0.02) and np.all(b <= hi + 0.02), (body_name, link, a, b)


def test_instruction_vocabulary_covers_every_instruction(envs):
    vocab = set(tasks.instruction_vocabulary())
    assert all(w == w.lower() and w.isalpha() for w in vocab)
    for name in tasks.TASK_NAMES:
        env = envs(name)
        for seed in range(3):
            env.reset(seed)
            assert set(tasks._words(env.instruction)) <= vocab


# ----------------------------------------------------------------------------------------------
# Experts, success checks, determinism
# ----------------------------------------------------------------------------------------------

@pytest.mark.parametrize("name", tasks.TASK_NAMES)
def test_expert_succeeds(name, envs):
    env = envs(name)
    lo, hi = np.array(tasks.WORKSPACE_BOUNDS)
    for seed in EXPERT_SEEDS:
        success, infos = run_expert(env, seed)
        assert success, (name, seed, env.variation, [i["error"] for i in infos])
        assert 2 <= len(infos) <= env.max_steps
        assert all(i["ok"] and i["events"] == [] for i in infos), [i["error"] for i in infos]
        assert infos[-1]["success"] and infos[-1]["done"]


@pytest.mark.parametrize("name", tasks.TASK_NAMES)
def test_same_seed_same_bytes(name):
    a, b = tasks.make(name, image_size=32, n_views=1), tasks.make(name, image_size=32, n_views=1)
    obs_a, obs_b = a.reset(11), b.reset(11)
    first = next(b.expert())
    b.step(first)
    obs_b = b.reset(11)  # a used world reset again gives the same bytes too
    for key in ("rgb", "depth", "seg", "points", "colors", "proprio", "gripper_pose"):
        assert obs_a[key].tobytes() == obs_b[key].tobytes(), key
    assert obs_a["instruction"] == obs_b["instruction"]
    step_a, step_b = a.step(next(a.expert()))[0], b.step(next(b.expert()))[0]
    assert step_a["rgb"].tobytes() == step_b["rgb"].tobytes()
    assert step_a["depth"].tobytes() == step_b["depth"].tobytes()
    a.close()
    b.close()


def test_different_seeds_differ(envs):
    env = envs("stack_blocks")
    assert env.reset(0)["depth"].tobytes() != env.reset(1)["depth"].tobytes()
    env.reset(5, variation=3)
    assert env.variation == 3


@pytest.mark.parametrize("name", tasks.TASK_NAMES)
def test_not_solved_at_reset_nor_by_a_wrong_action(name, envs):
    env = envs(name)
    env.reset(2)
    assert not env.success()
    wrong = tasks.Action((0.2, 0.28, 0.3), tasks.top_down(0.0), False, True)  # a far corner, closed
    _, info = env.step(wrong)
    assert info["ok"] and not info["success"] and not env.success()


# ----------------------------------------------------------------------------------------------
# Geometry: the point cloud matches PyBullet
# ----------------------------------------------------------------------------------------------

def test_point_cloud_lies_on_the_objects():
    env = tasks.make("stack_blocks", image_size=64, n_views=1)
    obs = env.reset(4)
    depth = torch.from_numpy(obs["depth"][0])
    points = sgf.depth_to_points(depth, env.cameras[0]).numpy().reshape(64, 64, 3)
    block_class = tasks.SEMANTIC_CLASSES.index("block")
    table_class = tasks.SEMANTIC_CLASSES.index("table")
    block_points = points[obs["seg"][0] == block_class]
    assert len(block_points) > 20
    blocks = [b for n, b in env.bodies.items() if n.startswith("block")]
    half = tasks.BLOCK / 2
    for p in block_points:  # every block pixel lies on some block's box (PyBullet's pose)
        outside = min(np.abs(env.to_local(b, p)).max() - half for b in blocks)
        assert outside < 0.005, outside
    table_points = points[obs["seg"][0] == table_class]
    np.testing.assert_allclose(table_points[:, 2], 0.0, atol=0.005)
    env.close()


# ----------------------------------------------------------------------------------------------
# Failure injection
# ----------------------------------------------------------------------------------------------

def test_slip_injection_makes_the_expert_fail_and_is_recorded():
    env = tasks.make("meat_off_grill", slip_prob=0.5, **FAST)
    failures, slips = 0, 0
    for seed in range(8):
        success, infos = run_expert(env, seed)
        events = [e for i in infos for e in i["events"]]
        slips += sum(e["type"] == "slip" for e in events)
        failures += not success
        if not success:
            assert any(e["type"] == "slip" for e in events)  # every failure has its label
    assert slips >= 2 and failures >= 2
    env.close()


def test_slip_is_recoverable_by_retrying():
    env = tasks.make("meat_off_grill", slip_prob=1.0, **FAST)
    env.reset(0)
    grasp = next(a for a in env.expert() if not a.gripper_open)  # the first closing key pose
    _, info = env.step(grasp)
    assert [e["type"] for e in info["events"]] == ["slip"] and env.held() is None
    env.slip_prob = 0.0
    for action in env.expert():  # the expert re-plans from where the meat lies now
        env.step(action)
    assert env.success()
    env.close()


def test_a_slip_leaves_the_hand_closed_on_nothing_and_a_closing_pose_grasps_again():
    env = tasks.make("meat_off_grill", slip_prob=1.0, **FAST)
    env.reset(0)
    grasp = next(a for a in env.expert() if not a.gripper_open)  # the first closing key pose
    obs, info = env.step(grasp)
    assert info["grasp_lost"] and env.held() is None
    assert obs["proprio"][0] == 0.0  # the controller still believes the hand is closed
    lift = tasks.Action(np.add(grasp.position, (0, 0, 0.1)), grasp.quaternion, False, False)
    _, info = env.step(lift)
    assert info["grasp_lost"] and env.held() is None  # nothing came up with the hand
    env.slip_prob = 0.0
    _, info = env.step(grasp)  # the same closing key pose again: the fingers reopen on the way
    assert env.held() is not None and not info["grasp_lost"]
    env.close()


def test_a_step_that_carried_a_lost_object_is_labelled_even_if_it_ends_with_a_release():
    env = tasks.make("meat_off_grill", slip_prob=1.0, **FAST)
    env.reset(0)
    grasp = next(a for a in env.expert() if not a.gripper_open)  # the first closing key pose
    env.step(grasp)
    carry_and_release = tasks.Action(np.add(grasp.position, (0.05, 0, 0.1)), grasp.quaternion, True, True)
    _, info = env.step(carry_and_release)
    assert info["grasp_lost"]  # it carried nothing, though it ends with an open hand
    _, info = env.step(carry_and_release)
    assert not info["grasp_lost"]
    env.close()


def test_pose_noise_and_disturbance_are_recorded():
    env = tasks.make("slide_block_to_target", pose_noise=0.01, disturbance_prob=1.0, **FAST)
    env.reset(1)
    block = env.position(env.task.state["block"])
    _, info = env.step(tasks.Action((0.3, 0.2, 0.2), tasks.top_down(0.0), True, True))
    kinds = [e["type"] for e in info["events"]]
    assert kinds == ["pose_noise", "disturbance"]
    noise = np.array(info["events"][0]["offset"])
    assert 0 < np.linalg.norm(noise) < 0.06
    moved = env.position(env.task.state["block"]) - block
    assert 0.015 < np.linalg.norm(moved[:2]) < 0.05
    np.testing.assert_allclose(moved[:2], info["events"][1]["offset"][:2], atol=0.01)
    env.close()


def test_injection_off_by_default_and_reproducible():
    plain = tasks.make("stack_blocks", **FAST)
    assert all(not i["events"] for seed in (7, 8, 9) for i in run_expert(plain, seed)[1])
    plain.close()
    env = tasks.make("stack_blocks", slip_prob=0.3, pose_noise=0.005, **FAST)
    runs = [run_expert(env, 7) for _ in range(2)]
    assert any(i["events"] for i in runs[0][1])  # injection does act on this seed
    assert [i["events"] for i in runs[0][1]] == [i["events"] for i in runs[1][1]]
    env.close()


# ----------------------------------------------------------------------------------------------
# Malformed and unreachable actions
# ----------------------------------------------------------------------------------------------

BAD_ACTIONS = [
    tasks.Action((float("nan"), 0.0, 0.2), tasks.top_down(0.0), True, True),
    tasks.Action((0.4, 0.0), tasks.top_down(0.0), True, True),
    tasks.Action((0.4, 0.0, 0.2), (0.0, 0.0, 0.0, 0.0), True, True),
    tasks.Action((0.4, 0.0, 0.2), (1.0, float("inf"), 0.0, 0.0), True, True),
    tasks.Action((3.0, 0.0, 0.2), tasks.top_down(0.0), True, True),
    tasks.Action("here", tasks.top_down(0.0), True, True),
    None,
]


def test_malformed_actions_are_failed_steps(envs):
    env = envs("stack_blocks")
    env.reset(0)
    for bad in BAD_ACTIONS:
        obs, info = env.step(bad)
        assert info["ok"] is False and isinstance(info["error"], str), bad
        assert np.isfinite(obs["depth"]).all() and np.isfinite(obs["gripper_pose"]).all()
    assert env.timestep == 0  # refused actions do not count as keyframes
    for action in env.expert():  # the simulation is still usable
        env.step(action)
    assert env.success()


LIFECYCLE_CALLS = {
    "reset": lambda env: env.reset(0),
    "step": lambda env: env.step(tasks.Action((0.4, 0.0, 0.2), tasks.top_down(0.0), True, True)),
    "observe": lambda env: env.observe(),
    "render": lambda env: env.render(),
    "success": lambda env: env.success(),
    "expert": lambda env: env.expert(),
}


@pytest.mark.parametrize("call", ["step", "observe", "render", "success", "expert"])
def test_a_call_before_reset_says_to_reset_first(call):
    env = tasks.make("open_drawer", **FAST)
    try:
        with pytest.raises(RuntimeError, match=rf"^call reset\(\) before {call}\(\)$"):
            LIFECYCLE_CALLS[call](env)
    finally:
        env.close()


@pytest.mark.parametrize("call", LIFECYCLE_CALLS)
def test_a_call_after_close_says_to_make_a_new_environment(call):
    env = tasks.make("open_drawer", **FAST)
    env.reset(0)
    env.close()
    env.close()  # closing twice is harmless
    with pytest.raises(RuntimeError, match=rf"^{call}\(\): the environment is closed; make a new one"):
        LIFECYCLE_CALLS[call](env)


def test_unreachable_pose_is_reported():
    env = tasks.make("stack_blocks", **FAST)
    env.reset(0)
    below_table = tasks.Action((0.45, 0.0, -0.05), tasks.top_down(0.0), True, False)
    obs, info = env.step(below_table)
    assert not info["ok"] and "unreachable" in info["error"]
    assert np.isfinite(obs["gripper_pose"]).all()
    env.close()


def test_max_steps_ends_the_episode():
    env = tasks.make("open_drawer", max_steps=1, **FAST)
    env.reset(0)
    action = tasks.Action((0.4, 0.0, 0.3), tasks.top_down(0.0), True, True)
    assert env.step(action)[1]["done"]
    _, info = env.step(action)
    assert not info["ok"] and "max_steps" in info["error"]
    env.close()


# ----------------------------------------------------------------------------------------------
# Visual perturbations
# ----------------------------------------------------------------------------------------------

@pytest.mark.parametrize("perturbation", tasks.PERTURBATIONS)
def test_perturbation_changes_colours_not_geometry(perturbation):
    env = tasks.make("open_drawer", image_size=32, n_views=1)
    plain = env.reset(3)
    perturbed = env.reset(3, perturbation=perturbation)
    assert perturbed["depth"].tobytes() == plain["depth"].tobytes()
    assert perturbed["seg"].tobytes() == plain["seg"].tobytes()
    assert perturbed["points"].tobytes() == plain["points"].tobytes()
    assert np.abs(perturbed["rgb"].astype(int) - plain["rgb"]).mean() > 1.0
    assert env.reset(3, perturbation=perturbation)["rgb"].tobytes() == perturbed["rgb"].tobytes()
    env.close()


def test_unknown_perturbation_is_rejected(envs):
    with pytest.raises(ValueError, match="light_color"):
        envs("open_drawer").reset(0, perturbation="fog")


# ----------------------------------------------------------------------------------------------
# Demo cache
# ----------------------------------------------------------------------------------------------

def test_generate_load_and_skip_demos(tmp_path):
    cache = str(tmp_path)
    counts = tasks.generate_demos(["open_drawer"], 2, cache, split="val", workers=1, image_size=16, n_views=2)
    assert counts["kept"] == 2 and counts["skipped"] == 0
    paths = tasks.list_demos(cache, ["open_drawer"], "val")
    assert [os.path.basename(p) for p in paths] == ["val_100000.npz", "val_100001.npz"]
    assert tasks.list_demos(cache, ["open_drawer"], "train") == []
    demo = tasks.load_demo(paths[0])
    assert set(demo) == set(tasks.DEMO_KEYS)  # what load_demo requires is what a demo holds
    K = len(demo["action_position"])
    assert demo["rgb"].shape == (K + 1, 3, 16, 16, 3) and demo["depth"].shape == (K + 1, 3, 16, 16)
    assert demo["seg"].dtype == np.int16 and demo["timestep"].tolist() == list(range(K + 1))
    assert demo["action_quaternion"].shape == (K, 4) and demo["intrinsics"].shape == (3, 3, 3)
    assert demo["world_to_camera"].shape == (3, 4, 4)
    assert demo["task"] == "open_drawer" and demo["seed"] == 100_000 and isinstance(demo["instruction"], str)
    env = tasks.make("open_drawer", image_size=16, n_views=2)  # the stored episode is the live one
    assert env.reset(100_000)["rgb"].tobytes() == demo["rgb"][0].tobytes()
    env.close()
    again = tasks.generate_demos(["open_drawer"], 2, cache, split="val", workers=1, image_size=16, n_views=2)
    assert again["kept"] == 0 and again["skipped"] == 2
    assert not any(".tmp" in f for f in os.listdir(os.path.join(cache, "open_drawer")))


def cut(data: bytes) -> bytes:
    return data[: len(data) // 2]  # a kill or a full disk mid-write


def flip_a_byte(data: bytes) -> bytes:
    """The middle byte of the first array's compressed data flipped (not a byte of a zip header)."""
    import io
    import struct
    import zipfile
    first = zipfile.ZipFile(io.BytesIO(data)).infolist()[0]
    name_length, extra_length = struct.unpack("<HH", data[first.header_offset + 26:first.header_offset + 30])
    start = first.header_offset + 30 + name_length + extra_length  # after the local file header
    broken = bytearray(data)
    broken[start + first.compress_size // 2] ^= 0xFF
    return bytes(broken)


def without_seg(data: bytes) -> bytes:
    import io
    with np.load(io.BytesIO(data)) as d:
        arrays = {k: d[k] for k in d.files if k != "seg"}
    out = io.BytesIO()
    np.savez_compressed(out, **arrays)
    return out.getvalue()


BROKEN_DEMOS = {"empty": lambda data: b"", "cut": cut, "garbage": lambda data: b"not an npz file" * 8,
                "flipped byte": flip_a_byte, "missing key": without_seg}


@pytest.fixture(scope="module")
def one_demo(tmp_path_factory):
    """The bytes and arrays of one tiny validation demo."""
    cache = str(tmp_path_factory.mktemp("demo"))
    tasks.generate_demos(["open_drawer"], 1, cache, split="val", workers=1, image_size=16, n_views=1)
    path = tasks.list_demos(cache, ["open_drawer"], "val")[0]
    return open(path, "rb").read(), tasks.load_demo(path)


@pytest.mark.parametrize("kind", BROKEN_DEMOS)
def test_a_broken_cached_demo_is_named_and_generated_again(kind, one_demo, tmp_path, capsys):
    data, demo = one_demo
    path = tasks.demo_path(str(tmp_path), "open_drawer", "val", tasks.SPLIT_SEEDS["val"])
    os.makedirs(os.path.dirname(path))
    with open(path, "wb") as f:
        f.write(BROKEN_DEMOS[kind](data))
    with pytest.raises(tasks.BrokenDemo, match=rf"^{re.escape(path)} is not a readable demo \(.+\); delete it"):
        tasks.load_demo(path)
    assert tasks.demo_problem(path) is not None

    counts = tasks.generate_demos(["open_drawer"], 1, str(tmp_path), split="val", workers=1, image_size=16, n_views=1)
    assert counts["kept"] == 1 and counts["skipped"] == 0
    assert f"{path} is not a readable demo" in capsys.readouterr().err  # named, then written again
    again = tasks.load_demo(path)
    assert tasks.demo_problem(path) is None
    assert all(np.array_equal(again[k], demo[k]) for k in tasks.DEMO_KEYS)


def test_split_seeds_never_overlap():
    n_max = 3 * 1000 + 10  # generate_demos tries at most 3 n + 10 seeds per split
    starts = sorted(tasks.SPLIT_SEEDS.values())
    assert all(b - a > n_max for a, b in zip(starts, starts[1:]))
