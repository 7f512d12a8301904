"""Failure detection: pixel_of, visible_points, outlier_share and visible_outlier_distance (the
visibility-aware, robust variant of Eq. 8), against hand-built scenes; and Algorithm 1 with a
given `distance`: a perfect foresight never rolls back, a foresight that moved an object the
observation left behind (or the reverse) does."""
import math

import numpy as np
import pytest
import torch
from hypothesis import given, settings, strategies as st

import evaluate
import sgf
import synthetic
import tasks
import train

SIZE = 16
NOT_OBJECTS = evaluate.NOT_OBJECTS  # background, table (label 1 here), robot


def camera() -> sgf.Camera:
    return synthetic.look_at((1.0, 0.0, 0.8), (0.45, 0.0, 0.0), fov_deg=60.0, width=SIZE, height=SIZE,
                              dtype=torch.float64)


def unproject(cam: sgf.Camera, r: float, c: float, depth: float) -> torch.Tensor:
    """The world point at camera depth `depth` on image coordinates (c, r)."""
    K = cam.K
    x = torch.tensor([(c - K[0, 2]) / K[0, 0] * depth, (r - K[1, 2]) / K[1, 1] * depth, depth, 1.0], dtype=torch.float64)
    return (cam.camera_to_world @ x)[:3]


def test_pixel_of_inverts_unprojection_and_marks_points_off_the_image():
    cam = camera()
    pts = torch.stack([unproject(cam, r + 0.5, c + 0.5, 0.9) for r, c in ((0, 0), (3, 7), (15, 15))])
    assert sgf.pixel_of(pts, cam).tolist() == [0, 3 * SIZE + 7, 15 * SIZE + 15]
    off = torch.stack([unproject(cam, -2.0, 5.0, 0.9), unproject(cam, 5.0, SIZE + 1.0, 0.9),
                       sgf.transform_points(cam.camera_to_world, torch.tensor([[0.0, 0.0, -0.5]], dtype=torch.float64))[0]])
    assert sgf.pixel_of(off, cam).tolist() == [-1, -1, -1]


def test_visible_points_drops_points_on_hidden_pixels_grown_by_the_dilation():
    cam = camera()
    pts = torch.stack([unproject(cam, r + 0.5, c + 0.5, 0.9) for r, c in ((8, 8), (8, 10), (8, 12), (0, 0))])
    hidden = torch.zeros(SIZE, SIZE, dtype=torch.bool)
    hidden[8, 8] = True
    assert sgf.visible_points(pts, cam, hidden, dilation=0).tolist() == [False, True, True, True]
    assert sgf.visible_points(pts, cam, hidden, dilation=2).tolist() == [False, False, True, True]
    with pytest.raises(ValueError, match="hidden must have shape"):
        sgf.visible_points(pts, cam, hidden[:4])


@pytest.mark.parametrize("call,name", [
    (lambda c, p, m: sgf.pixel_of(p, None), "camera"),
    (lambda c, p, m: sgf.pixel_of(p.long(), c), "points"),
    (lambda c, p, m: sgf.visible_points(p, None, m), "camera"),
    (lambda c, p, m: sgf.visible_points(p, c, m.long(), dilation=0), "hidden"),  # ~1 = -2 would count as hidden
    (lambda c, p, m: sgf.outlier_share(p, p.float()), "y"),  # float64 against float32
    (lambda c, p, m: sgf.outlier_share(p.long(), p.long()), "x"),
    (lambda c, p, m: sgf.visible_outlier_distance(p, p, c, None, m), "robot_before"),
    (lambda c, p, m: sgf.visible_outlier_distance(p, p, c, m, m[:4]), "robot_after"),
    (lambda c, p, m: sgf.visible_outlier_distance(p, p.float(), c, m, m), "y"),
])
def test_bad_clouds_cameras_and_masks_are_refused_by_name(call, name):
    cam = camera()
    points = torch.stack([unproject(cam, 8.5, 8.5, 0.9), unproject(cam, 2.5, 3.5, 0.8)])  # float64
    mask = torch.zeros(SIZE, SIZE, dtype=torch.bool)
    with pytest.raises(ValueError, match=rf"^{name}\b"):
        call(cam, points, mask)


def test_outlier_share_by_hand():
    x = torch.tensor([[0.0, 0, 0], [1.0, 0, 0], [2.0, 0, 0], [3.0, 0, 0]])
    y = torch.tensor([[0.0, 0, 0.01], [1.0, 0, 0.01]])  # 1 cm above the first two points of x
    # x -> y: 2 of 4 points farther than 1.5 cm; y -> x: none
    assert sgf.outlier_share(x, y).item() == pytest.approx(0.5 * (2 / 4 + 0))
    assert sgf.outlier_share(x, x).item() == 0.0
    assert sgf.outlier_share(x, x + torch.tensor([0.0, 0.0, 0.02])).item() == 1.0
    assert sgf.outlier_share(x[:0], y[:0]).item() == 0.0 and sgf.outlier_share(x, y[:0]).item() == 1.0


@settings(max_examples=25, deadline=None)
@given(seed=st.integers(0, 2 ** 31 - 1), n=st.integers(1, 27), k=st.integers(0, 27), extra=st.integers(0, 10),
       above=st.booleans())
def test_outlier_share_counts_exactly_the_points_moved_beyond_the_radius(seed, n, k, extra, above):
    """x: n points 10 cm apart; y: the same points, k of them moved by 1 + 1e-6 (or, when not
    `above`, 1 - 1e-6) times OUTLIER_RADIUS in a random direction, the others by a fifth of it,
    plus `extra` points 5 cm from everything. A moved point is far in both directions, an extra
    one in y -> x only, so the share is (k/n + (k + extra)/(n + extra)) / 2 just above the radius
    and extra/(n + extra) / 2 just below it."""
    k = min(k, n)
    rng = np.random.default_rng(seed)
    lattice = 0.1 * np.stack(np.meshgrid(*[np.arange(3.0)] * 3, indexing="ij"), -1).reshape(-1, 3)
    x = rng.permutation(lattice)[:n]
    direction = rng.normal(size=(n, 3))
    direction /= np.linalg.norm(direction, axis=1, keepdims=True)
    length = np.where(np.arange(n) < k, 1 + 1e-6 if above else 1 - 1e-6, 0.2) * sgf.OUTLIER_RADIUS
    y = np.concatenate([x + length[:, None] * direction, 0.05 + 0.1 * rng.integers(0, 3, (extra, 3))])
    far = k if above else 0
    expected = 0.5 * (far / n + (far + extra) / (n + extra))
    x, y = torch.from_numpy(x), torch.from_numpy(y)
    assert sgf.outlier_share(x, y).item() == pytest.approx(expected, rel=1e-12)
    assert sgf.outlier_share(y, x).item() == pytest.approx(expected, rel=1e-12)


def table_and_box(cam: sgf.Camera, box_rows, box_cols, table_depth=1.0, box_depth=0.9) -> torch.Tensor:
    """A cloud of one point per pixel: a far 'table' everywhere, nearer 'box' pixels in a block."""
    pts = []
    for r in range(SIZE):
        for c in range(SIZE):
            box = r in box_rows and c in box_cols
            pts.append(unproject(cam, r + 0.5, c + 0.5, box_depth if box else table_depth))
    return torch.stack(pts)


def test_the_arm_revealing_the_table_costs_nothing_and_a_moved_object_costs_its_share():
    cam = camera()
    scene = table_and_box(cam, range(6, 10), range(6, 10))
    arm_before = torch.zeros(SIZE, SIZE, dtype=torch.bool)
    arm_before[:, 12:] = True  # the arm hid columns 12-15 before the action
    arm_after = torch.zeros(SIZE, SIZE, dtype=torch.bool)  # and is gone after it
    observed = scene
    foresight = scene[sgf.visible_points(scene, cam, arm_before, dilation=0)]  # it never saw what the arm hid
    assert sgf.chamfer_distance(foresight, observed) > 0  # Eq. (8) counts the revealed table
    assert sgf.visible_outlier_distance(foresight, observed, cam, arm_before, arm_after).item() == 0.0
    moved = table_and_box(cam, range(6, 10), range(1, 5))  # the box is elsewhere in the observation
    d = sgf.visible_outlier_distance(foresight, moved, cam, arm_before, arm_after).item()
    assert d > 0.05


def box_labels(box_rows, box_cols, box: int, table: int = 1) -> torch.Tensor:
    """table_and_box's labels, pixel by pixel: `box` on the block, `table` elsewhere."""
    return torch.tensor([box if (r in box_rows and c in box_cols) else table for r in range(SIZE) for c in range(SIZE)])


def test_the_per_object_detector_is_the_worst_objects_own_share():
    """A 5x5 box moved across a 16x16 table: a small share of the scene's points, most of its
    own. The largest per-object share is that object's visible_outlier_distance; the table
    (static) never counts, an object below min_points is skipped, and labels must fit the clouds."""
    cam = camera()
    nothing = torch.zeros(SIZE, SIZE, dtype=torch.bool)
    here, there = (range(5, 10), range(6, 11)), (range(5, 10), range(0, 5))
    P_tilde, tilde_labels = table_and_box(cam, *here), box_labels(*here, box=3)
    P_plus, plus_labels = table_and_box(cam, *there), box_labels(*there, box=3)
    flat = torch.tensor([r >= 11 and c >= 11 for r in range(SIZE) for c in range(SIZE)])
    tilde_labels[flat], plus_labels[flat] = 5, 5  # a flat object on the table that stays (25 points)
    box_alone = sgf.visible_outlier_distance(P_tilde[tilde_labels == 3], P_plus[plus_labels == 3], cam, nothing, nothing)
    d = sgf.object_outlier_distance(P_tilde, tilde_labels, P_plus, plus_labels, cam, nothing, nothing, NOT_OBJECTS)
    assert d.item() == box_alone.item() > 0.9  # the box moved by more than its width
    scene_share = sgf.visible_outlier_distance(P_tilde, P_plus, cam, nothing, nothing).item()
    assert scene_share < 0.2 < d.item()
    still = sgf.object_outlier_distance(P_tilde, tilde_labels, P_tilde + 0.5 * (tilde_labels == 1)[:, None],
                                        tilde_labels, cam, nothing, nothing, NOT_OBJECTS)
    assert still.item() == 0.0  # only the table moved: not an object
    assert sgf.object_outlier_distance(P_tilde, tilde_labels, P_plus, plus_labels, cam, nothing, nothing, NOT_OBJECTS,
                                       min_points=26).item() == 0.0  # 25 box points on each side
    with pytest.raises(ValueError, match="plus_labels"):
        sgf.object_outlier_distance(P_tilde, tilde_labels, P_plus, plus_labels[:-1], cam, nothing, nothing, NOT_OBJECTS)


def setup_policy():
    cfg = synthetic.tiny_config()
    torch.manual_seed(0)
    policy = sgf.ForesightPolicy(cfg, synthetic.vocabulary())
    o = train.collate([train.make_example(synthetic.make_demo(), 0, cfg, synthetic.vocabulary())])
    return policy, o


@pytest.mark.parametrize("distance", [None, "outliers"])
def test_an_object_moved_on_either_side_alone_rolls_back(distance):
    """Both directions: the foresight moved an object the observation left where it was, and the
    observation moved an object the foresight left behind; tau = the outlier share of a third of
    the points (or, for Eq. 8, (1 cm)^2)."""
    policy, o = setup_policy()
    a, z = policy.act(o)
    with torch.no_grad():
        _, future = policy.foresee(z, o, a)
    predicted = future["means"][0]
    box = predicted[:, 2] > predicted[:, 2].median()  # the upper half of the points: "the object"
    lifted = predicted.clone()
    lifted[box] += torch.tensor([0.0, 0.0, 0.1])
    fn = None if distance is None else (lambda P, Q, _: sgf.outlier_share(P, Q))
    tau = 1e-4 if distance is None else 1 / 3

    def step(cloud_after):
        outcome = sgf.self_correcting_step(policy, o, {"position": torch.tensor([0.4, 0.0, 0.3]),
                                                       "quaternion": torch.tensor([0.0, 1.0, 0.0, 0.0]),
                                                       "gripper_open": True, "avoid_collisions": False},
                                           lambda action: "obs", lambda obs: cloud_after, tau,
                                           torch.Generator().manual_seed(0), distance=fn)
        return outcome

    assert step(lifted).rolled_back  # the observation moved what the foresight kept in place
    with torch.no_grad():  # the foresight moved what the observation kept: swap the roles
        policy.f_predict.mlp[-1].bias[0] = 60.0  # gate 1: every Gaussian follows the gripper to a
        _, far = policy.foresee(z, o, a)
    assert (far["means"][0] - predicted).norm(dim=1).min() > 0.05
    assert step(predicted).rolled_back
