"""The pure candidate-detector helpers of benchmarks/detection_breakdown.py against slow oracles."""
import os
import sys

import numpy as np
import pytest
import torch
from hypothesis import given, strategies as st

import sgf
import synthetic

sys.path.insert(0, os.path.join(os.path.dirname(os.path.abspath(__file__)), "..", "benchmarks"))
import detection_breakdown as db  # noqa: E402

D = torch.float64


def cloud(seed, n, spread=0.05):
    return torch.from_numpy(np.random.default_rng(seed).normal(size=(n, 3)) * spread).to(D)


def camera(size=8):
    return synthetic.look_at((1.0, 0.0, 0.5), (0.4, 0.0, 0.0), width=size, height=size, dtype=D)


def outlier_share_loop(x, y, radius):
    """O(NM) oracle: per point, the distance to the nearest point of the other cloud."""
    def share(a, b):
        return sum(min(float(((p - q) ** 2).sum()) for q in b) > radius ** 2 for p in a) / len(a)
    return 0.5 * (share(x, y) + share(y, x))


clouds = dict(seed=st.integers(0, 2 ** 32 - 1), n=st.integers(1, 12), m=st.integers(1, 12))


@given(**clouds)
def test_outlier_share_matches_loop_and_is_symmetric(seed, n, m):
    x, y = cloud(seed, n), cloud(seed + 1, m) + 0.01
    ours = float(sgf.outlier_share(x, y, 0.03))
    assert ours == pytest.approx(outlier_share_loop(x, y, 0.03), abs=1e-12)
    assert ours == pytest.approx(float(sgf.outlier_share(y, x, 0.03)), abs=1e-12)
    assert 0.0 <= ours <= 1.0


def test_outlier_share_bounds():
    x = cloud(0, 10)
    assert float(sgf.outlier_share(x, x)) == 0.0
    assert float(sgf.outlier_share(x, x + 1.0)) == 1.0
    assert float(sgf.outlier_share(x[:0], x[:0])) == 0.0 and float(sgf.outlier_share(x, x[:0])) == 1.0


@given(**clouds)
def test_chamfer_or_missing_is_eq8_when_both_clouds_exist(seed, n, m):
    x, y = cloud(seed, n), cloud(seed + 1, m)
    assert db.chamfer_or_missing(x, y) == pytest.approx(float(sgf.chamfer_distance(x, y)), rel=1e-12)


def test_chamfer_or_missing_empty_sides():
    x = cloud(0, 5)
    assert db.chamfer_or_missing(x[:0], x[:0]) == 0.0
    assert db.chamfer_or_missing(x, x[:0]) == db.chamfer_or_missing(x[:0], x) == db.MISSING_M2
    with pytest.raises(ValueError):
        db.chamfer_or_missing(x[:, :2], x)


@given(seed=st.integers(0, 2 ** 32 - 1))
def test_pixel_of_inverts_depth_to_points(seed):
    cam = camera()
    depth = torch.from_numpy(np.random.default_rng(seed).uniform(0.3, 2.0, (8, 8)))
    points = sgf.depth_to_points(depth, cam)  # [64,3], row-major pixel order
    assert torch.equal(sgf.pixel_of(points, cam), torch.arange(64))


def test_pixel_of_behind_or_outside_is_minus_one():
    cam = camera()
    behind = torch.tensor([[2.0, 0.0, 0.6]], dtype=D)  # beyond the eye, looking away from it
    aside = sgf.transform_points(cam.camera_to_world, torch.tensor([[10.0, 0.0, 1.0]], dtype=D))
    assert sgf.pixel_of(torch.cat([behind, aside]), cam).tolist() == [-1, -1]


def test_dilate_grows_a_square_clipped_at_the_border():
    mask = torch.zeros(8, 8, dtype=torch.bool)
    mask[0, 4] = True
    grown = db.dilate(mask, 2)
    expected = torch.zeros(8, 8, dtype=torch.bool)
    expected[0:3, 2:7] = True
    assert torch.equal(grown, expected)
    assert torch.equal(db.dilate(mask, 0), mask)


def test_on_visible_pixels():
    hidden = torch.zeros(2, 3, dtype=torch.bool)
    hidden[1, 2] = True
    keep = db.on_visible_pixels(torch.tensor([0, 5, -1, 4]), hidden)
    assert keep.tolist() == [True, False, False, True]


@pytest.mark.parametrize("info, expected", [
    ({"events": [{"type": "slip", "phase": "grasp"}], "grasp_lost": True}, ["slip at grasp"]),
    ({"events": [{"type": "slip", "phase": "move"}], "grasp_lost": True}, ["slip during a move"]),
    ({"events": [{"type": "disturbance", "offset": [0.03, 0, 0]}], "grasp_lost": False}, ["disturbance"]),
    ({"events": [{"type": "pose_noise", "offset": [0.02, 0, 0]}]}, ["pose noise"]),
    ({"events": [{"type": "pose_noise", "offset": [0.001, 0, 0]}]}, []),
    ({"events": [], "grasp_lost": True}, ["carried lost grasp"]),
    ({"events": [{"type": "pose_noise", "offset": [0.001, 0, 0]}], "grasp_lost": True}, ["carried lost grasp"]),
    ({"events": [{"type": "disturbance"}, {"type": "slip", "phase": "grasp"}], "grasp_lost": True},
     ["slip at grasp", "disturbance"]),
    ({"events": []}, []),
])
def test_failure_categories(info, expected):
    assert db.failure_categories(info) == expected
    assert bool(expected) == db.tasks.step_failed(info)


def test_per_object_outliers_is_the_worst_objects_share_and_skips_small_and_static_classes():
    """Two task objects and the table: only the object that moved counts, at the share the
    loop oracle gives it; an object below min_points and the static classes never count."""
    cam = camera(64)
    block, lid, table = 3, 8, db.TABLE
    rng = np.random.default_rng(0)
    base = torch.tensor([0.4, 0.0, 0.05], dtype=D)
    part = lambda n, at: base + torch.tensor(at, dtype=D) + torch.from_numpy(rng.uniform(-0.02, 0.02, (n, 3)))  # noqa: E731
    pre_block, pre_lid, pre_table = part(30, (0, -0.1, 0)), part(25, (0, 0.1, 0)), part(40, (0.05, 0, -0.04))
    moved_lid = pre_lid + torch.tensor([0.0, 0.03, 0.0], dtype=D)
    x = torch.cat([pre_block, pre_lid, pre_table])
    x_labels = torch.tensor([block] * 30 + [lid] * 25 + [table] * 40)
    post_points = torch.cat([pre_block, moved_lid, pre_table + 0.5])  # the table "moves" too: static, ignored
    nothing = torch.zeros(64, 64, dtype=torch.bool)
    post = db.LabelledCloud(points=post_points, labels=x_labels.clone(), pixels=torch.zeros(95, dtype=torch.long),
                            robot=nothing)
    got = db.per_object_outliers(x, x_labels, post, cam, nothing, min_points=20)
    assert got == pytest.approx(outlier_share_loop(pre_lid, moved_lid, db.OUTLIER_M), abs=1e-12)
    assert got > 0.5
    assert db.per_object_outliers(x, x_labels, post, cam, nothing, min_points=26) == 0.0  # the lid is too small now
