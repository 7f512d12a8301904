"""The true motion of the front camera's points from one key pose to the next (tasks.scene_flow,
privileged: from the simulator's link poses, for training only) and phase 3's loss term on it."""
import dataclasses

import numpy as np
import pytest
import torch
from hypothesis import given, strategies as st

import sgf
import synthetic
import tasks
import train
from test_foresight_fit import scene

ROBOT = train.ROBOT_LABEL


def rotation(axis_angle) -> np.ndarray:
    """Rodrigues' formula, [3] -> [3,3]."""
    v = np.asarray(axis_angle, np.float64)
    angle = np.linalg.norm(v)
    if angle == 0:
        return np.eye(3)
    k = v / angle
    K = np.array([[0, -k[2], k[1]], [k[2], 0, -k[0]], [-k[1], k[0], 0]])
    return np.eye(3) + np.sin(angle) * K + (1 - np.cos(angle)) * K @ K


def frame(axis_angle, origin) -> np.ndarray:
    T = np.eye(4)
    T[:3, :3], T[:3, 3] = rotation(axis_angle), origin
    return T


vectors = st.lists(st.floats(-1.0, 1.0), min_size=3, max_size=3)


@given(seed=st.integers(0, 2 ** 31 - 1), a=vectors, b=vectors, o=vectors, q=vectors)
def test_a_points_flow_is_its_links_motion_and_off_every_link_nothing_moves(seed, a, b, o, q):
    """A point fixed in its link's frame at k stays at the same link coordinates at k+1."""
    rng = np.random.default_rng(seed)
    points = rng.uniform(-0.5, 0.5, (30, 3))
    ids = rng.choice([-1, 7, 7 + (2 << 24)], 30)  # background, a base, a link of that body
    frames = {7: frame(a, o), 7 + (2 << 24): frame(b, q)}
    next_frames = {7: frame(b, o), 7 + (2 << 24): frame(a, np.add(q, 0.1))}
    flow = tasks.scene_flow(points, ids, frames, next_frames)
    for i, link in enumerate(ids):
        if link == -1:
            assert np.array_equal(flow[i], np.zeros(3))
            continue
        T0, T1 = frames[int(link)], next_frames[int(link)]
        local = T0[:3, :3].T @ (points[i] - T0[:3, 3])  # the point in its link's frame
        np.testing.assert_allclose(points[i] + flow[i], T1[:3, :3] @ local + T1[:3, 3], atol=1e-12)


@pytest.fixture(scope="module")
def stack_demo():
    env = tasks.make("stack_blocks", image_size=64, n_views=1)
    try:
        return tasks.run_expert_episode(env, 0), env.cameras[0]
    finally:
        env.close()


def test_a_carried_blocks_points_land_on_the_next_depth_and_the_table_stays(stack_demo):
    """Where a moved block's point lands at k+1 (point + flow), the next frame's depth sees the
    block's surface within a few millimetres (the renderer checks the flow); the table and the
    robot's base never move."""
    demo, cam = stack_demo
    flow, seg = demo["front_flow"], demo["seg"][:, 0]
    assert flow.shape == demo["depth"][:-1, 0].shape + (3,) and flow.dtype == np.float32
    table, block = tasks.SEMANTIC_CLASSES.index("table"), tasks.SEMANTIC_CLASSES.index("block")
    carried = 0
    for k in range(len(flow)):
        assert not flow[k][seg[k] == table].any()
        moving = (seg[k] == block) & (np.linalg.norm(flow[k], axis=-1) > 0.05)
        if not moving.any():
            continue
        carried += 1
        points = sgf.depth_to_points(torch.from_numpy(demo["depth"][k, 0]), cam).numpy()[moving.reshape(-1)]
        landed = points + flow[k][moving]
        pixels = sgf.pixel_of(torch.from_numpy(landed), cam).numpy()
        z = landed @ cam.world_to_camera[:3, :3].numpy().T + cam.world_to_camera[:3, 3].numpy()
        seen = pixels >= 0
        error = np.abs(demo["depth"][k + 1, 0].reshape(-1)[pixels[seen]] - z[seen, 2])
        assert np.median(error) < 0.005, (k, np.median(error))
    assert carried >= 2  # the expert carries a block at least twice


def test_make_example_turns_the_flow_with_the_augmentation(stack_demo):
    """Each picked point's flow is its pixel's flow, turned by the augmentation's rotation."""
    demo, cam = stack_demo
    cfg = dataclasses.replace(sgf.Config(), n_gaussians=256)
    vocab = sgf.Vocabulary(["stack", "blocks"])
    k = int(np.argmax([np.abs(f).max() for f in demo["front_flow"]]))
    aug = {"translation": torch.tensor([0.02, -0.03, 0.01]), "yaw": 30.0}
    example = train.make_example(demo, k, cfg, vocab, augment=aug)
    T = train.yaw_transform(aug["translation"], aug["yaw"], cfg.bounds)
    back = sgf.transform_points(torch.linalg.inv(T), example["points"]).numpy()  # the demo's own points
    turned_back = example["point_flow"].numpy() @ T[:3, :3].numpy()  # R^T v for every row v
    pixels = sgf.depth_to_points(torch.from_numpy(demo["depth"][k, 0]), cam).numpy()
    nearest = ((back[:, None] - pixels[None]) ** 2).sum(-1).argmin(1)
    np.testing.assert_allclose(back, pixels[nearest], atol=1e-5)
    np.testing.assert_allclose(turned_back, demo["front_flow"][k].reshape(-1, 3)[nearest], atol=1e-5)
    assert np.abs(turned_back).max() > 0.05  # the step checked moves something


def with_flow(seed: int):
    predicted, batch, cam = scene(seed)
    g = torch.Generator().manual_seed(seed + 1)
    n = predicted["means"].shape[1]
    batch["point_flow"] = 0.01 * torch.randn(1, n, 3, generator=g, dtype=torch.float64)  # some beyond 1.5 cm
    predicted["motion"] = batch["point_flow"].clone()
    return predicted, batch


def expected_flow(predicted, batch) -> float:
    """The flow term by numpy: each class's moving (> OUTLIER_RADIUS) and still points are a
    group of their own; the mean squared error of each group, averaged over groups."""
    error = ((predicted["motion"][0] - batch["point_flow"][0]).numpy() ** 2).sum(-1)
    labels = batch["point_labels"][0].numpy()
    moving = np.linalg.norm(batch["point_flow"][0].numpy(), axis=-1) > sgf.OUTLIER_RADIUS
    groups = [error[(labels == c) & (moving == m)] for c in set(labels.tolist()) - {ROBOT} for m in (False, True)]
    return float(np.mean([g.mean() for g in groups if len(g)]))


@given(seed=st.integers(0, 2 ** 31 - 1), shift=st.floats(0.001, 0.1))
def test_the_flow_term_averages_each_class_moving_and_still_parts_squared_motion_error(seed, shift):
    predicted, batch = with_flow(seed)
    cfg = dataclasses.replace(synthetic.tiny_config(), lambda_flow=2.0)
    exact = train.foresight_fit_loss(predicted, batch, cfg)
    assert exact["fit_flow"].item() == 0.0
    labels = batch["point_labels"][0]
    classes = sorted(set(labels.tolist()) - {ROBOT})
    still = batch["point_flow"][0].norm(dim=-1) <= sgf.OUTLIER_RADIUS
    assert still.any() and (~still).any()  # both kinds of group are drawn
    off = {k: v.clone() for k, v in predicted.items()}
    off["motion"][0, labels == classes[0], 0] += shift  # one class moves `shift` too far
    off["motion"][0, still & (labels == classes[-1]), 1] -= 2 * shift  # another class's still points drift
    off["motion"][0, labels == ROBOT] += 1.0  # the robot's Gaussians are not judged
    out = train.foresight_fit_loss(off, batch, cfg)
    assert out["fit_flow"].item() == pytest.approx(expected_flow(off, batch), rel=1e-9)
    assert out["fit_flow"].item() > 0
    assert out["fit"].item() == pytest.approx(cfg.lambda_p * (out["fit_chamfer"].item() + cfg.lambda_still *
                                                              out["fit_still"].item() + 2.0 * out["fit_flow"].item()),
                                              rel=1e-9)


def test_a_flow_weight_without_flow_in_the_batch_is_refused_by_name():
    predicted, batch = with_flow(0)
    del batch["point_flow"]
    cfg = dataclasses.replace(synthetic.tiny_config(), lambda_flow=1.0)
    with pytest.raises(ValueError, match="point_flow"):
        train.foresight_fit_loss(predicted, batch, cfg)
    without = dataclasses.replace(synthetic.tiny_config(), lambda_flow=0.0)
    assert train.foresight_fit_loss(predicted, batch, without)["fit_flow"].item() == 0.0
    with pytest.raises(ValueError, match="lambda_flow"):
        sgf.Config(lambda_flow=-1.0)


def test_f_predicts_motion_is_the_change_of_the_means():
    cfg = synthetic.tiny_config()
    torch.manual_seed(0)
    f = sgf.ForesightPredictor(cfg)
    for p in f.mlp[-1].parameters():
        torch.nn.init.normal_(p, std=0.5)
    n = 20
    g = {"means": torch.rand(1, n, 3) * 0.3 + torch.tensor([0.3, -0.1, 0.0]), "quats": sgf.quat_normalize(torch.randn(1, n, 4)),
         "scales": torch.full((1, n, 3), 0.01), "opacities": torch.rand(1, n), "colors": torch.rand(1, n, 3),
         "features": torch.randn(1, n, cfg.feature_dim)}
    pose = torch.tensor([[0.4, 0.0, 0.2, 0.0, 1.0, 0.0, 0.0]])
    out = f(g, pose, torch.ones(1), torch.tensor([[0.45, 0.05, 0.1]]), torch.tensor([[0.0, 1.0, 0.0, 0.0]]), torch.zeros(1))
    torch.testing.assert_close(out["motion"], out["means"] - g["means"], rtol=0.0, atol=1e-7)
    assert out["motion"].abs().max() > 1e-3
