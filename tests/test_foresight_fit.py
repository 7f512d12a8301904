"""Phase 3 (not in the paper): train.foresight_fit_loss, Eq. (7)'s Chamfer term on what failure
detection compares (the scene without the robot, where the front camera sees it before and after),
per semantic class, checked against a brute-force numpy Chamfer."""
import dataclasses

import numpy as np
import pytest
import torch
from hypothesis import given, strategies as st

import oracles
import sgf
import synthetic
import tasks
import train

H = W = 16
ROBOT = train.ROBOT_LABEL


def chamfer_config():
    """The tiny config without the flow term (tests/test_flow.py checks that one)."""
    return dataclasses.replace(synthetic.tiny_config(), lambda_flow=0.0)


def scene(seed: int, n: int = 40, m: int = 36, classes=(1, 3, 5)):
    """A batch of one: predicted means near the front camera's target, observed next points,
    labels drawn from `classes` and the robot, nothing hidden."""
    g = torch.Generator().manual_seed(seed)
    cam = synthetic.cameras(H)[0]
    centre = torch.tensor([0.47, 0.0, 0.03], dtype=torch.float64)
    near = lambda k: centre + 0.4 * (torch.rand(k, 3, generator=g, dtype=torch.float64) - 0.5)
    pick = torch.tensor(list(classes) + [ROBOT])
    labels = pick[torch.randint(len(pick), (n,), generator=g)]
    next_labels = pick[torch.randint(len(pick), (m,), generator=g)]
    predicted = {"means": near(n)[None], "residual": 0.01 * torch.randn(1, n, 3, generator=g, dtype=torch.float64)}
    batch = {"point_labels": labels[None], "next_points": near(m)[None], "next_point_labels": next_labels[None],
             "front_K": cam.K[None], "front_T": cam.world_to_camera[None],
             "robot_pixels": torch.zeros(1, H, W, dtype=torch.bool),
             "next_robot_pixels": torch.zeros(1, H, W, dtype=torch.bool)}
    return predicted, batch, cam


def expected_chamfer(predicted, batch) -> float:
    mu, lab = predicted["means"][0].numpy(), batch["point_labels"][0].numpy()
    obs, olab = batch["next_points"][0].numpy(), batch["next_point_labels"][0].numpy()
    terms = [oracles.chamfer_np(mu[lab == c], obs[olab == c]) for c in sorted(set(lab) - {ROBOT}) if (olab == c).any()]
    return float(np.mean(terms)) if terms else 0.0


@given(seed=st.integers(0, 2 ** 31 - 1))
def test_loss_is_the_mean_over_classes_of_each_class_chamfer_without_the_robot(seed):
    predicted, batch, _ = scene(seed)
    cfg = chamfer_config()
    out = train.foresight_fit_loss(predicted, batch, cfg)
    assert out["fit_chamfer"].item() == pytest.approx(expected_chamfer(predicted, batch), rel=1e-9)
    scene_mask = batch["point_labels"][0] != ROBOT
    still = (predicted["residual"][0][scene_mask] ** 2).sum(-1).mean().item()
    assert out["fit_still"].item() == pytest.approx(still, rel=1e-9)
    assert out["fit"].item() == pytest.approx(cfg.lambda_p * (out["fit_chamfer"].item() + cfg.lambda_still * still),
                                              rel=1e-9)


def test_the_robots_gaussians_and_a_class_seen_on_one_side_only_do_not_count():
    predicted, batch, _ = scene(1)
    cfg = chamfer_config()
    before = train.foresight_fit_loss(predicted, batch, cfg)
    moved = {k: v.clone() for k, v in predicted.items()}
    robot = batch["point_labels"][0] == ROBOT
    assert robot.any()
    moved["means"][0, robot] += 0.3  # the arm's own Gaussians anywhere
    moved["residual"][0, robot] += 1.0
    after = train.foresight_fit_loss(moved, batch, cfg)
    for k in before:
        assert after[k].item() == before[k].item(), k
    only_here = dict(batch, point_labels=batch["point_labels"].clone())
    only_here["point_labels"][0, :5] = 7  # a class the observation does not have: skipped
    assert train.foresight_fit_loss(predicted, only_here, cfg)["fit_chamfer"].item() == pytest.approx(
        expected_chamfer(predicted, only_here), rel=1e-9)
    wrong = dict(batch, next_point_labels=batch["next_point_labels"].flip(1))  # classes matched to other points
    assert train.foresight_fit_loss(predicted, wrong, cfg)["fit_chamfer"].item() == pytest.approx(
        expected_chamfer(predicted, wrong), rel=1e-9)


def test_what_lies_on_the_arms_pixels_before_or_after_does_not_count():
    """A foresight Gaussian (or an observed point) on a pixel the arm covers in either frame is
    left out, as visible_outlier_distance leaves it out at detection."""
    predicted, batch, cam = scene(2)
    cfg = chamfer_config()
    far = predicted["means"].clone()
    i = int(torch.nonzero(batch["point_labels"][0] != ROBOT)[0])
    far[0, i] = far[0, i] + torch.tensor([0.0, 0.0, 0.002], dtype=far.dtype)  # stays on its pixel
    pixel = int(sgf.pixel_of(far[0, i:i + 1], cam)[0])
    assert pixel >= 0
    for key in ("robot_pixels", "next_robot_pixels"):
        hidden = dict(batch)
        hidden[key] = torch.zeros(1, H, W, dtype=torch.bool)
        hidden[key].view(1, -1)[0, pixel] = True
        keep = sgf.visible_points(far[0], cam, hidden["robot_pixels"][0] | hidden["next_robot_pixels"][0])
        obs_keep = sgf.visible_points(batch["next_points"][0], cam, hidden["robot_pixels"][0] | hidden["next_robot_pixels"][0])
        assert not keep[i]
        dropped = {"means": far[:, keep], "residual": predicted["residual"]}
        reduced = dict(batch, point_labels=batch["point_labels"][:, keep], next_points=batch["next_points"][:, obs_keep],
                       next_point_labels=batch["next_point_labels"][:, obs_keep])
        got = train.foresight_fit_loss({"means": far, "residual": predicted["residual"]}, hidden, cfg)["fit_chamfer"]
        assert got.item() == pytest.approx(expected_chamfer(dropped, reduced), rel=1e-9), key


def test_the_loss_pulls_a_left_behind_object_onto_where_it_went():
    """The gradient of the Chamfer term moves a class's Gaussians towards that class's observed
    points, not towards the nearest points of another class."""
    predicted, batch, _ = scene(3, classes=(3, 5))
    means = predicted["means"].clone().requires_grad_(True)
    train.foresight_fit_loss({"means": means, "residual": predicted["residual"]}, batch,
                             chamfer_config())["fit"].backward()
    stepped = means.detach() - 1e-3 * means.grad
    before = expected_chamfer(predicted, batch)
    assert expected_chamfer({"means": stepped, "residual": predicted["residual"]}, batch) < before


def test_synthetic_scenes_label_their_gripper_as_the_tasks_robot():
    assert synthetic.GRIPPER == train.ROBOT_LABEL
