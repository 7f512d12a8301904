"""sgf.ForesightPolicy.key_pose_hits and action_accuracy on hand-made key poses: the model's
forward pass and decode are replaced by the decoded key poses a case writes out, so each metric's
hits, and their shares, are compared with what the case writes out by hand."""
import pytest
import torch

import sgf
import synthetic

N_BINS = 72  # sgf.Config's rotation_bins: 5 degree Euler bins, so bin 71 is next to bin 0


def pose(trans=(5, 5, 5), rot=(0, 0, 0), grip=1, coll=1) -> dict:
    """One key pose: its voxel index, its Euler bins and its gripper and collision flags (0 or 1)."""
    return {"trans": trans, "rot": rot, "grip": grip, "coll": coll}


@pytest.fixture(scope="module")
def model():
    torch.manual_seed(0)
    model = sgf.ForesightPolicy(synthetic.tiny_config(), synthetic.vocabulary()).eval()
    assert model.cfg.rotation_bins == N_BINS
    return model


def decode_as(model, predicted: list[dict], labels: list[dict]) -> dict:
    """Make `model` decode `predicted` for any batch and return the batch of `labels`, in the
    dtypes decode and train.py's batches have."""
    decoded = {"trans_index": torch.tensor([p["trans"] for p in predicted]),  # [B,3]
               "rot_bins": torch.tensor([p["rot"] for p in predicted]),  # [B,3]
               "gripper_open": torch.tensor([float(p["grip"]) for p in predicted]),  # [B]
               "avoid_collisions": torch.tensor([bool(p["coll"]) for p in predicted])}  # [B]
    model.forward = lambda batch, teacher=True: (None, None)  # nn.Module.__call__ calls self.forward
    model.decode = lambda logits: decoded
    return {"trans_index": torch.tensor([p["trans"] for p in labels]),  # [B,3]
            "rot_bins": torch.tensor([p["rot"] for p in labels]),  # [B,3]
            "grip": torch.tensor([p["grip"] for p in labels]),  # [B]
            "coll": torch.tensor([p["coll"] for p in labels])}  # [B]


def hits(model, predicted: list[dict], labels: list[dict]) -> dict:
    """key_pose_hits of `predicted` against `labels`: {metric: [bool per key pose]}."""
    per_metric, _ = model.key_pose_hits(decode_as(model, predicted, labels))
    return {metric: v.tolist() for metric, v in per_metric.items()}


def test_translation_exact_within_one_voxel_on_every_axis_and_two_off_on_one_axis(model):
    predicted = [pose(trans=(5, 5, 5)),  # exact
                 pose(trans=(6, 5, 5)),  # one voxel off on one axis
                 pose(trans=(6, 4, 6)),  # one voxel off on every axis
                 pose(trans=(7, 5, 5)),  # two off on x only: the other two axes are exact
                 pose(trans=(5, 5, 9))]  # four off on z only
    assert hits(model, predicted, [pose()] * 5) == {
        "trans": [True, False, False, False, False],
        "trans_1": [True, True, True, False, False],
        "rot": [True] * 5, "rot_1": [True] * 5, "grip": [True] * 5, "coll": [True] * 5}


def test_rotation_bins_exact_within_one_and_across_the_wrap_around(model):
    predicted = [pose(rot=(0, 0, 0)),  # exact
                 pose(rot=(71, 1, 71)),  # bin 71 is next to bin 0 on two axes, one bin up on the other
                 pose(rot=(70, 0, 0)),  # two bins below 0 across the wrap
                 pose(rot=(2, 0, 0)),  # two bins above 0
                 pose(rot=(0, 36, 71))]  # labelled (71, 36, 71)
    labels = [pose(rot=(0, 0, 0))] * 4 + [pose(rot=(71, 36, 71))]  # bin 0 next to bin 71, the other way round
    assert hits(model, predicted, labels) == {
        "trans": [True] * 5, "trans_1": [True] * 5,
        "rot": [True, False, False, False, False],
        "rot_1": [True, True, False, False, True],
        "grip": [True] * 5, "coll": [True] * 5}


def test_rotation_with_one_axis_wrong_is_no_rotation_hit(model):
    predicted = [pose(rot=(10, 20, 35)),  # two axes exact, the third five bins off
                 pose(rot=(10, 21, 30)),  # two axes exact, the other one bin off
                 pose(rot=(40, 20, 30))]  # two axes exact, the first 30 bins off
    assert hits(model, predicted, [pose(rot=(10, 20, 30))] * 3) == {
        "trans": [True] * 3, "trans_1": [True] * 3,
        "rot": [False, False, False],
        "rot_1": [False, True, False],
        "grip": [True] * 3, "coll": [True] * 3}


def test_gripper_and_collision_flags_are_scored_each_against_its_own_label(model):
    predicted = [pose(grip=1, coll=1),  # both right
                 pose(grip=1, coll=1),  # the gripper right, the collision flag wrong
                 pose(grip=1, coll=0),  # the gripper wrong, the collision flag right
                 pose(grip=0, coll=1)]  # both wrong
    labels = [pose(grip=1, coll=1), pose(grip=1, coll=0), pose(grip=0, coll=0), pose(grip=1, coll=0)]
    assert hits(model, predicted, labels) == {
        "trans": [True] * 4, "trans_1": [True] * 4, "rot": [True] * 4, "rot_1": [True] * 4,
        "grip": [True, True, False, False],
        "coll": [True, False, True, False]}


def test_action_accuracy_is_each_metrics_share_of_the_key_poses(model):
    predicted = [pose(trans=(5, 5, 5), rot=(0, 0, 0), grip=1, coll=1),  # every metric hits
                 pose(trans=(6, 5, 4), rot=(71, 0, 0), grip=0, coll=1),  # within one only; the gripper wrong
                 pose(trans=(5, 5, 7), rot=(0, 0, 0), grip=1, coll=0),  # translation two off; the collision flag wrong
                 pose(trans=(4, 4, 4), rot=(0, 3, 0), grip=1, coll=0)]  # rotation three off; the collision flag wrong
    batch = decode_as(model, predicted, [pose(trans=(5, 5, 5), rot=(0, 0, 0), grip=1, coll=1)] * 4)
    assert model.action_accuracy(batch) == {"trans": 1 / 4, "trans_1": 3 / 4, "rot": 2 / 4, "rot_1": 3 / 4,
                                            "grip": 3 / 4, "coll": 2 / 4}
