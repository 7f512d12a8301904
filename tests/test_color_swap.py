"""The red-blue colour swap (Config.aug_red_blue): a palette symmetry applied to the painted
objects' pixels and to the instruction's colour words, so that a swapped training example is
another scene of the same task with the same expert actions."""
import numpy as np
import torch

import sgf
import synthetic
import tasks
import train

SWAPPED_BOX = tuple(synthetic.COLORS[synthetic.BOX][::-1])  # (40, 40, 210): the red box painted blue


def vocab() -> sgf.Vocabulary:
    return sgf.Vocabulary([synthetic.INSTRUCTION, "pick up the blue box"])


def no_motion(red_blue: bool) -> dict:
    return {"translation": torch.zeros(3), "yaw": 0.0, "views": torch.tensor([0]), "red_blue": red_blue}


def test_the_word_map_is_the_palettes_red_blue_symmetry():
    for word, other in train.RED_BLUE_WORDS.items():
        assert sgf.PALETTE[other] == sgf.PALETTE[word][::-1], word
        assert train.RED_BLUE_WORDS[other] == word  # swapping twice gives the word back
    moved = {w for w, o in train.RED_BLUE_WORDS.items() if o != w}
    assert moved == {"red", "blue", "maroon", "navy", "yellow", "cyan", "orange", "azure", "rose", "violet",
                     "olive", "teal"}
    assert tasks.COLORS is sgf.PALETTE  # the simulator paints with the same table


def test_swapped_words_keep_the_rest_of_the_instruction():
    assert train.swap_red_blue_words("push the red button, then press the navy button") == \
        "push the blue button, then press the maroon button"
    assert train.swap_red_blue_words("close the green jar") == "close the green jar"


def test_a_swapped_example_names_the_colour_its_object_now_has():
    """The synthetic scene: a red box (a painted block), a blue gripper (the robot, not painted)
    and the table. Swapped, the box is blue in every image and cloud the example holds, the
    instruction says blue, and nothing else changes."""
    cfg, v, demo = synthetic.tiny_config(), vocab(), synthetic.make_demo()
    plain = train.make_example(demo, 1, cfg, v, no_motion(False))
    swapped = train.make_example(demo, 1, cfg, v, no_motion(True))
    assert torch.equal(swapped["tokens"], v.encode("pick up the blue box", cfg.max_tokens))
    assert not torch.equal(plain["tokens"], swapped["tokens"])

    for rgb, seg in (("sup_rgb", "sup_seg"), ("next_sup_rgb", "next_sup_seg")):
        box = swapped[seg] == synthetic.BOX
        assert box.any() and (~box).any()
        assert torch.allclose(swapped[rgb][box], torch.tensor(SWAPPED_BOX, dtype=torch.float32) / 255)
        assert torch.equal(swapped[rgb][~box], plain[rgb][~box])  # the table and the gripper as they were

    box = swapped["point_labels"] == synthetic.BOX
    assert box.any()
    assert torch.allclose(swapped["point_colors"][box], torch.tensor(SWAPPED_BOX, dtype=torch.float32) / 255)
    assert torch.equal(swapped["point_colors"][~box], plain["point_colors"][~box])
    # the voxel grid: red and blue exchanged in the voxels that only box points fill, unchanged in
    # those no box point falls in
    points, _, keep = train.front_cloud(demo["depth"][1, 0], demo["rgb"][1, 0], demo["intrinsics"][0],
                                        demo["world_to_camera"][0], cfg.bounds, torch.eye(4))
    is_box = torch.as_tensor(demo["seg"][1, 0]).reshape(-1)[keep] == synthetic.BOX
    ones = torch.ones_like(points)
    with_box = sgf.voxelize(points[is_box], ones[is_box], cfg.bounds, cfg.voxel_resolution)[9] > 0
    with_other = sgf.voxelize(points[~is_box], ones[~is_box], cfg.bounds, cfg.voxel_resolution)[9] > 0
    only_box, no_box = with_box & ~with_other, ~with_box
    assert only_box.any() and (with_box & with_other).sum() < only_box.sum()
    assert torch.equal(swapped["voxels"][3:6][:, only_box], plain["voxels"][[5, 4, 3]][:, only_box])
    assert not torch.equal(swapped["voxels"][3:6][:, only_box], plain["voxels"][3:6][:, only_box])
    assert torch.equal(swapped["voxels"][3:6][:, no_box], plain["voxels"][3:6][:, no_box])

    for key in plain:  # the geometry and every label: the expert's action is still the right one
        if key not in ("tokens", "sup_rgb", "next_sup_rgb", "point_colors", "voxels"):
            assert torch.equal(plain[key], swapped[key]), key
    assert torch.equal(plain["voxels"][[0, 1, 2, 6, 7, 8, 9]], swapped["voxels"][[0, 1, 2, 6, 7, 8, 9]])


def test_the_swap_leaves_the_demo_it_reads_alone():
    demo = synthetic.make_demo()
    before = demo["rgb"].copy()
    train.make_example(demo, 0, synthetic.tiny_config(), vocab(), no_motion(True))
    assert np.array_equal(demo["rgb"], before) and str(demo["instruction"]) == synthetic.INSTRUCTION


def test_the_swap_is_drawn_only_when_configured_and_after_the_other_augmentations():
    off, on, always = (synthetic.tiny_config(aug_red_blue=p) for p in (0.0, 0.5, 1.0))
    a = train.sample_augmentation(torch.Generator().manual_seed(4), off)
    assert "red_blue" not in a
    for cfg in (on, always):
        b = train.sample_augmentation(torch.Generator().manual_seed(4), cfg)
        assert torch.equal(a["translation"], b["translation"]) and a["yaw"] == b["yaw"]
        assert torch.equal(a["views"], b["views"])
    g = torch.Generator().manual_seed(5)
    draws = [train.sample_augmentation(g, on)["red_blue"] for _ in range(400)]
    assert 0.4 < sum(draws) / len(draws) < 0.6
    assert all(train.sample_augmentation(g, always)["red_blue"] for _ in range(20))


def test_the_swap_is_off_for_held_out_measures_and_live_observations():
    cfg, v, demo = synthetic.tiny_config(aug_red_blue=1.0), vocab(), synthetic.make_demo()
    red = v.encode(synthetic.INSTRUCTION, cfg.max_tokens)
    for batch in train.accuracy_batches([demo], cfg, v):
        assert all(torch.equal(t, red) for t in batch["tokens"])
    camera = train.float_camera(demo["intrinsics"][0], demo["world_to_camera"][0], demo["rgb"][0, 0])
    obs = {"rgb": demo["rgb"][0], "depth": demo["depth"][0], "seg": demo["seg"][0], "proprio": demo["proprio"][0],
           "gripper_pose": demo["gripper_pose"][0], "instruction": synthetic.INSTRUCTION}
    live = train.policy_batch(obs, camera, cfg, v, 0)
    assert torch.equal(live["tokens"][0], red)
    assert torch.equal(live["voxels"][0], train.make_example(demo, 0, cfg, v)["voxels"])
