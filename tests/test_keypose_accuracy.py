"""benchmarks/keypose_accuracy.py: the sorting of a missed key pose against hand-made cases, and its
one pass of the model against the training metric."""
import os
import sys

import torch

sys.path.insert(0, os.path.join(os.path.dirname(os.path.abspath(__file__)), "..", "benchmarks"))
import keypose_accuracy as ka  # noqa: E402

TARGETS = torch.tensor([[5, 5, 5], [20, 5, 5], [20, 20, 10]])  # three key poses of one demo


def kind(predicted_first):
    predicted = TARGETS.clone()
    predicted[0] = torch.tensor(predicted_first)
    return ka.miss_kind(predicted, TARGETS, 0)


def test_within_one_voxel_on_every_axis_is_no_miss():
    assert kind([5, 5, 5]) is None and kind([6, 4, 6]) is None


def test_a_prediction_on_another_key_poses_target_is_the_wrong_stage():
    assert kind([21, 5, 4]) == "another key pose of the demo"  # one voxel from key pose 1's target
    assert kind([20, 20, 10]) == "another key pose of the demo"


def test_two_or_three_voxels_off_is_a_near_miss_and_further_is_elsewhere():
    assert kind([7, 5, 5]) == "2-3 voxels off"
    assert kind([5, 2, 8]) == "2-3 voxels off"
    assert kind([5, 5, 9]) == "elsewhere"  # four voxels off, near no other target
    assert kind([12, 12, 12]) == "elsewhere"
    assert kind([30, 30, 30]) == "elsewhere"


def test_the_choosing_key_poses_are_split_from_the_rest_by_task_and_index():
    hit, miss = {m: True for m in ka.METRICS}, {m: False for m in ka.METRICS}
    results = [(0, miss, "elsewhere"), (1, hit, None), (2, hit, None), (3, miss, "elsewhere"), (6, hit, None)]
    chosen, rest = ka.split_choosing("stack_blocks", results)  # its reaches: key poses 0, 3 and 6
    assert [k for k, _, _ in chosen] == [0, 3, 6] and [k for k, _, _ in rest] == [1, 2]
    assert ka.shares(chosen)["trans_1"] == 1 / 3 and ka.shares(rest)["trans_1"] == 1.0
    chosen, rest = ka.split_choosing("reach_and_drag", results)  # its drag: key pose 2
    assert [k for k, _, _ in chosen] == [2] and len(rest) == 4
    assert ka.split_choosing("close_jar", results) == ([], results)  # no choice by colour


def test_one_pass_gives_the_training_metric_and_sorts_each_miss():
    """key_poses' shares over two synthetic demos equal train.measure_accuracy on the same key
    poses, and every key pose that is not within one voxel carries a miss kind."""
    import synthetic
    import train
    cfg, vocab = synthetic.tiny_config(), synthetic.vocabulary()
    demos = [synthetic.make_demo(), synthetic.make_demo()]
    torch.manual_seed(0)
    model = train.sgf.ForesightPolicy(cfg, vocab).eval()
    results = ka.key_poses(model, demos, cfg, vocab)
    assert len(results) == len(train.transition_index(demos))
    expected = train.measure_accuracy(model, train.accuracy_batches(demos, cfg, vocab), torch.device("cpu"))
    for m in ka.METRICS:  # as counts: the training metric averages in float32
        assert sum(hit[m] for _, hit, _ in results) == round(expected[m] * len(results)), m
        assert ka.shares(results)[m] == sum(hit[m] for _, hit, _ in results) / len(results)
    assert all((miss is None) == hit["trans_1"] for _, hit, miss in results)
    assert [k for k, _, _ in results] == [k for d in demos for k in range(len(d["action_position"]))]
