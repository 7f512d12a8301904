"""The model side of sgf.py: f_sem, f_action, f_reg, psi, f_predict, the losses, the policy and
the data preparation (make_example with SE(3) augmentation, collate), on a tiny synthetic demo."""
import math

import numpy as np
import pytest
import torch
from hypothesis import assume, given, strategies as st

import oracles
import sgf
import synthetic
import train


@pytest.fixture(scope="module")
def cfg():
    return synthetic.tiny_config()


@pytest.fixture(scope="module")
def vocab():
    return synthetic.vocabulary()


@pytest.fixture(scope="module")
def demo():
    return synthetic.make_demo()


@pytest.fixture(scope="module")
def batch(demo, cfg, vocab):
    return synthetic.batch_of(demo, cfg, vocab, ks=(0, 1))


def policy_for(cfg, vocab, seed=0) -> sgf.ForesightPolicy:
    torch.manual_seed(seed)
    return sgf.ForesightPolicy(cfg, vocab)


def expert_action(batch) -> dict:
    return {"position": batch["action_position"], "quaternion": batch["action_quaternion"],
            "gripper_open": batch["grip"].float()}


def random_unit_quats(g: torch.Generator, n: int, dtype=torch.float64) -> torch.Tensor:
    q = torch.randn(n, 4, generator=g, dtype=dtype)
    return q / q.norm(dim=-1, keepdim=True)


# ----------------------------------------------------------------------------------------------
# Shapes and ranges of every part
# ----------------------------------------------------------------------------------------------

def test_f_sem_and_f_action_shapes(cfg, vocab, batch):
    policy = policy_for(cfg, vocab)
    B, C, R = 2, cfg.encoder_channels, cfg.voxel_resolution
    z = policy.f_sem(batch["voxels"])
    assert z.shape == (B, C, R, R, R)
    outputs = {}
    for name, index in (("teacher", batch["trans_index"]), ("argmax", None)):
        logits = policy.f_action(z, batch["tokens"], batch["proprio"], index)
        assert logits["translation"].shape == (B, R ** 3)
        assert logits["rotation"].shape == (B, 3, cfg.rotation_bins)
        assert logits["gripper"].shape == (B, 2)
        assert logits["collision"].shape == (B, 2)
        assert all(bool(torch.isfinite(v).all()) for v in logits.values())
        outputs[name] = logits
    # the heatmap does not depend on the voxel chosen for the heads; the heads do
    torch.testing.assert_close(outputs["teacher"]["translation"], outputs["argmax"]["translation"])
    other = (batch["trans_index"] + 5) % R
    moved = policy.f_action(z, batch["tokens"], batch["proprio"], other)
    assert not torch.allclose(moved["rotation"], outputs["teacher"]["rotation"])


@pytest.mark.parametrize("patch", [(0, 0, 0), (1, 2, 3), (3, 0, 2)])
def test_a_patch_token_changes_the_heatmap_only_inside_its_own_patch(cfg, vocab, batch, patch):
    """Eq. (10)'s heatmap: the decoded token of patch P = (a, b, c) scores the p^3 voxels
    (i, j, k) with (i // p, j // p, k // p) = P and no other (the reshape of the local logits and
    the broadcast of the token term put them there): a change to that one token changes exactly
    those voxels' logits."""
    policy = policy_for(cfg, vocab, seed=2)
    f, R, p = policy.f_action, cfg.voxel_resolution, cfg.patch_size
    g = R // p
    with torch.no_grad():
        z = policy.f_sem(batch["voxels"])
        base = f(z, batch["tokens"], batch["proprio"], batch["trans_index"])["translation"]
        flat = (patch[0] * g + patch[1]) * g + patch[2]
        bump = lambda module, inputs, out: out.index_add(1, torch.tensor([flat]), torch.ones_like(out[:, :1]))
        handle = f.decode.register_forward_hook(bump)
        moved = f(z, batch["tokens"], batch["proprio"], batch["trans_index"])["translation"]
        handle.remove()
    changed = ((moved - base).abs() > 0).reshape(-1, R, R, R)  # [B,R,R,R]
    i, j, k = torch.meshgrid(torch.arange(R), torch.arange(R), torch.arange(R), indexing="ij")
    inside = (i // p == patch[0]) & (j // p == patch[1]) & (k // p == patch[2])  # [R,R,R]
    for b in range(changed.shape[0]):
        assert torch.equal(changed[b], inside)


def test_another_rotation_bin_count_reaches_the_targets_the_heads_and_decode(demo, vocab):
    """Config.rotation_bins is the one bin count: with 36 bins of 10 degrees the example's target
    bins, the rotation head's width and decode's bin centres all use 36."""
    cfg36 = synthetic.tiny_config(rotation_bins=36)
    ex = train.make_example(demo, 1, cfg36, vocab)
    assert ex["rot_bins"].tolist() == sgf.discretize_rotation(ex["action_quaternion"], 36).tolist()
    policy = policy_for(cfg36, vocab)
    batch = train.collate([ex])
    logits = policy.f_action(policy.f_sem(batch["voxels"]), batch["tokens"], batch["proprio"], batch["trans_index"])
    assert logits["rotation"].shape == (1, 3, 36)
    one_hot = torch.full((1, 3, 36), -10.0).scatter(2, batch["rot_bins"][..., None], 10.0)
    a = policy.decode({**logits, "rotation": one_hot})
    angle = torch.rad2deg(2 * torch.acos((a["quaternion"] * batch["action_quaternion"]).sum(-1).abs().clamp(max=1)))
    assert float(angle) <= 15.0 + 1e-4  # three Euler angles, each within half a 10-degree bin
    assert sgf.action_loss(logits, batch, cfg36)["rot"].isfinite()


def test_heatmap_index_order_matches_voxel_axes_in_decode_and_loss(cfg, vocab):
    """A heatmap peaked at voxel (i, j, k) decodes to that voxel's centre and is the minimum of
    the translation cross-entropy for the target (i, j, k): one flattening order everywhere."""
    policy = policy_for(cfg, vocab)
    R = cfg.voxel_resolution
    target = torch.tensor([[3, 11, 6], [14, 0, 9]])
    heatmap = torch.zeros(2, R ** 3)
    for b, (i, j, k) in enumerate(target.tolist()):
        heatmap.view(2, R, R, R)[b, i, j, k] = 50.0
    bins = torch.tensor([[0, 35, 71], [12, 0, 40]])
    rotation = torch.full((2, 3, cfg.rotation_bins), -10.0).scatter(2, bins[..., None], 10.0)
    logits = {"translation": heatmap, "rotation": rotation,
              "gripper": torch.tensor([[0.0, 3.0], [3.0, 0.0]]), "collision": torch.tensor([[3.0, 0.0], [0.0, 3.0]])}
    a = policy.decode(logits)
    assert torch.equal(a["trans_index"], target)
    lo, hi = np.array(cfg.bounds[:3]), np.array(cfg.bounds[3:])
    centre = lo + (target.numpy() + 0.5) * (hi - lo) / R
    np.testing.assert_allclose(a["position"].numpy(), centre, atol=1e-6)
    assert torch.equal(a["rot_bins"], bins)
    torch.testing.assert_close(a["quaternion"], sgf.undiscretize_rotation(bins, cfg.rotation_bins))
    assert a["gripper_open"].tolist() == [1.0, 0.0]
    assert a["avoid_collisions"].tolist() == [False, True]
    one_hot = synthetic.tiny_config(trans_sigma=0.0, rot_sigma=0.0)
    terms = sgf.action_loss(logits, {"trans_index": target, "rot_bins": bins,
                                     "grip": torch.tensor([1, 0]), "coll": torch.tensor([0, 1])}, one_hot)
    assert terms["trans"].item() < 1e-6
    wrong = sgf.action_loss(logits, {"trans_index": target.flip(1), "rot_bins": bins,
                                     "grip": torch.tensor([1, 0]), "coll": torch.tensor([0, 1])}, one_hot)
    assert wrong["trans"].item() > 40.0


def test_nearest_upsampling_path_equals_the_concatenation_it_replaces(vocab):
    """f_sem splits its 1x1 fuse conv and broadcasts the coarse half; it must equal
    fuse(cat(fine, each coarse voxel copied to its 2^3 fine voxels))."""
    torch.manual_seed(0)
    enc = sgf.VoxelEncoder(synthetic.tiny_config()).double()
    voxels = torch.randn(2, sgf.observation_channels(synthetic.tiny_config()), 16, 16, 16, dtype=torch.float64)
    fine = enc.stem(voxels)
    coarse = enc.down(fine)
    copied = coarse.repeat_interleave(2, 2).repeat_interleave(2, 3).repeat_interleave(2, 4)
    want = enc.fuse(torch.cat([fine, copied], 1))
    torch.testing.assert_close(enc(voxels), want, rtol=1e-12, atol=1e-12)


def test_f_sem_of_one_example_is_its_row_of_a_batch():
    """At evaluation f_sem sees one observation: it computes, to the bit, what a training batch
    computes for that example (sgf.Conv3d keeps batch 1 on the batches' kernel), at the default
    grid, where PyTorch would otherwise pick another kernel for one example; with gradients too."""
    torch.manual_seed(0)
    cfg = sgf.Config()
    enc = sgf.VoxelEncoder(cfg)
    R = cfg.voxel_resolution
    voxels = torch.rand(3, sgf.observation_channels(cfg), R, R, R) * (torch.rand(3, 1, R, R, R) < 0.05)
    with torch.no_grad():
        batch = enc(voxels)
        for i in range(3):
            assert torch.equal(enc(voxels[i:i + 1]), batch[i:i + 1])
    one = voxels[:1].clone().requires_grad_()
    enc(one).square().sum().backward()
    rows = voxels.clone().requires_grad_()
    enc.zero_grad()
    enc(rows)[:1].square().sum().backward()
    torch.testing.assert_close(one.grad, rows.grad[:1], rtol=1e-5, atol=1e-7)


def test_conditioned_patches_tell_every_voxel_the_instruction_and_the_stage(cfg, vocab, batch):
    """The instruction and proprioception reach each patch token directly: with the latents'
    cross-attention cut (its output zeroed), the heatmap still changes with the words and with
    the timestep; with the conditioning MLP's output zeroed too, it does not."""
    def heatmaps(conditioned: bool, tokens, proprio):
        policy = policy_for(cfg, vocab)
        if not conditioned:
            with torch.no_grad():
                policy.f_action.condition[-1].weight.zero_()
                policy.f_action.condition[-1].bias.zero_()
        for block in [policy.f_action.encode, *policy.f_action.process]:
            block.forward = lambda q, context=None, padding_mask=None: torch.zeros_like(q)
        z = policy.f_sem(batch["voxels"])
        return policy.f_action(z, tokens, proprio, batch["trans_index"])["translation"]

    other_words = torch.roll(batch["tokens"], 1, dims=1)
    later = batch["proprio"].clone()
    later[:, 3] += 0.3  # three key poses further on
    for conditioned in (False, True):
        same = heatmaps(conditioned, batch["tokens"], batch["proprio"])
        words = heatmaps(conditioned, other_words, batch["proprio"])
        stage = heatmaps(conditioned, batch["tokens"], later)
        assert torch.allclose(same, words) != conditioned
        assert torch.allclose(same, stage) != conditioned


@pytest.mark.parametrize("gain", [0.0, 1.0, 4.0])
def test_f_reg_gaussians_have_valid_parameters(cfg, batch, gain):
    """Positive scales within [min_scale, max_scale], unit quaternions, opacities and colours in
    (0, 1), means within cfg.max_offset of their points on every axis; with a zero last layer
    each Gaussian starts at its point, with its pixel's colour and no rotation."""
    torch.manual_seed(4)
    reg = sgf.GaussianRegressor(cfg)
    with torch.no_grad():
        last = reg.mlp[-1]
        last.weight.copy_(torch.randn_like(last.weight) * gain)
        last.bias.copy_(torch.randn_like(last.bias) * gain)
    B, N, R = 2, cfg.n_gaussians, cfg.voxel_resolution
    z = torch.randn(B, cfg.encoder_channels, R, R, R)
    g = reg(z, batch["points"], batch["point_colors"])
    shapes = {"means": (B, N, 3), "scales": (B, N, 3), "quats": (B, N, 4), "colors": (B, N, 3),
              "opacities": (B, N), "features": (B, N, cfg.feature_dim)}
    assert {k: tuple(v.shape) for k, v in g.items()} == shapes
    assert bool((g["scales"] > 0).all())
    assert bool((g["scales"] >= cfg.min_scale).all()) and bool((g["scales"] <= cfg.max_scale).all())
    torch.testing.assert_close(g["quats"].norm(dim=-1), torch.ones(B, N))
    assert bool((g["opacities"] > 0).all()) and bool((g["opacities"] < 1).all())
    assert bool((g["colors"] > 0).all()) and bool((g["colors"] < 1).all())
    assert (g["means"] - batch["points"]).abs().max().item() <= cfg.max_offset + 1e-6
    if gain == 0.0:
        torch.testing.assert_close(g["means"], batch["points"])
        torch.testing.assert_close(g["colors"], batch["point_colors"].clamp(0.02, 0.98))
        torch.testing.assert_close(g["quats"], torch.tensor([1.0, 0, 0, 0]).expand(B, N, 4))
    else:
        assert (g["means"] - batch["points"]).abs().max().item() > 0.1 * cfg.max_offset


@pytest.mark.parametrize("logit", [-30.0, 30.0])
def test_f_reg_offsets_reach_max_offset_and_no_further(cfg, batch, logit):
    """Large offset outputs put every mean max_offset from its point along each axis, on the
    side of the output's sign: the bound of the test above is the one f_reg reaches."""
    torch.manual_seed(5)
    reg = sgf.GaussianRegressor(cfg)
    with torch.no_grad():
        reg.mlp[-1].weight.zero_()
        reg.mlp[-1].bias.zero_()
        reg.mlp[-1].bias[:3] = logit  # the offset's three outputs
    R = cfg.voxel_resolution
    g = reg(torch.randn(2, cfg.encoder_channels, R, R, R), batch["points"], batch["point_colors"])
    offset = (g["means"] - batch["points"]).double()
    torch.testing.assert_close(offset, torch.full_like(offset, math.copysign(cfg.max_offset, logit)),
                               rtol=0.0, atol=1e-6)


def test_psi_is_a_fixed_unit_embedding_of_labels(cfg):
    psi = sgf.SegmentationFeatures(cfg.n_semantic_classes, cfg.feature_dim, seed=3)
    seg = torch.tensor([[0, 1, 2], [2, 1, 0]])
    h = psi(seg)
    assert h.shape == (2, 3, cfg.feature_dim)
    torch.testing.assert_close(h.norm(dim=-1), torch.ones(2, 3))
    torch.testing.assert_close(h[0, 1], h[1, 1])
    assert not torch.allclose(h[0, 1], h[0, 2])
    torch.testing.assert_close(sgf.SegmentationFeatures(cfg.n_semantic_classes, cfg.feature_dim, seed=3)(seg), h)


# ----------------------------------------------------------------------------------------------
# f_predict, Eq. (5)-(6)
# ----------------------------------------------------------------------------------------------

def random_scene(g: torch.Generator, cfg, N: int) -> tuple:
    """N Gaussians inside the bounds (float64), a gripper pose (p0, q0) and an action (pa, qa)."""
    lo, hi = torch.tensor(cfg.bounds[:3], dtype=torch.float64), torch.tensor(cfg.bounds[3:], dtype=torch.float64)
    inside = lambda n: lo + (hi - lo) * torch.rand(n, 3, generator=g, dtype=torch.float64)
    p0, pa = inside(1), inside(1)
    q0, qa = random_unit_quats(g, 1), random_unit_quats(g, 1)
    means = torch.cat([inside(N - 1), p0])  # the last Gaussian sits at the gripper
    gaussians = {"means": means[None], "quats": random_unit_quats(g, N)[None],
                 "scales": torch.rand(1, N, 3, generator=g, dtype=torch.float64) * 0.02 + 0.005,
                 "colors": torch.rand(1, N, 3, generator=g, dtype=torch.float64),
                 "opacities": torch.rand(1, N, generator=g, dtype=torch.float64),
                 "features": torch.randn(1, N, cfg.feature_dim, generator=g, dtype=torch.float64)}
    return gaussians, p0, q0, pa, qa


def predictor_with_weights(cfg, g: torch.Generator, std: float = 0.5) -> sgf.ForesightPredictor:
    predictor = sgf.ForesightPredictor(cfg).double()
    with torch.no_grad():
        for p in predictor.parameters():
            p.copy_(torch.randn(p.shape, generator=g, dtype=p.dtype) * std)
    return predictor


def run_predictor(predictor, gaussians, p0, q0, pa, qa, open_now=1.0, open_after=0.0):
    """-> (output dict, the MLP's input [N,n_in], the MLP's raw output [N,8]) as numpy."""
    seen = {}
    hook = predictor.mlp.register_forward_hook(lambda m, i, o: seen.update(x=i[0][0].numpy(), y=o[0].numpy()))
    with torch.no_grad():
        out = predictor(gaussians, torch.cat([p0, q0], 1), torch.tensor([open_now], dtype=torch.float64),
                        pa, qa, torch.tensor([open_after], dtype=torch.float64))
    hook.remove()
    return out, seen["x"], seen["y"]


def nlerp_from_identity_np(q: np.ndarray, m: np.ndarray) -> np.ndarray:
    """[N] weights m -> [N,4] unit quaternions normalise((1 - m) (1,0,0,0) + m q), q on the short arc."""
    q = -q if q[0] < 0 else q
    blend = (1 - m)[:, None] * np.array([1.0, 0.0, 0.0, 0.0]) + m[:, None] * q
    return blend / np.linalg.norm(blend, axis=1, keepdims=True)


@given(seed=st.integers(0, 2 ** 31 - 1))
def test_f_predict_is_eq_5_6_for_any_gate_and_residual(seed):
    """Random weights, the last layer too: from the MLP's raw output (gate logit, delta, rho) the
    moved means and rotations are Eq. (5)-(6) computed in numpy, with 0 < m < 1 and a residual
    that is not zero: m = sigmoid(raw + GATE_START_LOGIT), delta = residual_bound tanh(raw)."""
    cfg = synthetic.tiny_config()
    g = torch.Generator().manual_seed(seed)
    predictor = predictor_with_weights(cfg, g)
    with torch.no_grad():  # a gate about half-open, with a spread over the Gaussians
        predictor.mlp[-1].weight.mul_(0.1)
        predictor.mlp[-1].bias[0] = -sgf.GATE_START_LOGIT
    gaussians, p0, q0, pa, qa = random_scene(g, cfg, 16)
    out, _, raw = run_predictor(predictor, gaussians, p0, q0, pa, qa)
    m = 1 / (1 + np.exp(-(raw[:, 0] + sgf.GATE_START_LOGIT)))
    delta = cfg.residual_bound * np.tanh(raw[:, 1:4])
    assume(((m > 0.001) & (m < 0.999)).any() and np.abs(delta).max() > 1e-4)  # a draw of the general case
    mu = gaussians["means"][0].numpy()
    R0, Ra = oracles.quat_to_matrix_np(q0[0].numpy()), oracles.quat_to_matrix_np(qa[0].numpy())
    follow = (mu - p0.numpy()) @ (Ra @ R0.T).T + pa.numpy()
    np.testing.assert_allclose(out["means"][0].numpy(), mu + m[:, None] * (follow - mu) + delta, atol=1e-12)
    np.testing.assert_allclose(out["gate"][0].numpy(), m, atol=1e-12)
    np.testing.assert_allclose(out["residual"][0].numpy(), delta, atol=1e-12)
    q_rel = oracles.hamilton_np(qa[0].numpy(), (q0[0].numpy() * np.array([1.0, -1.0, -1.0, -1.0]))[None])[0]
    rho = np.array([1.0, 0.0, 0.0, 0.0]) + raw[:, 4:]
    rho = rho / np.linalg.norm(rho, axis=1, keepdims=True)
    for i in range(16):
        dr = oracles.hamilton_np(nlerp_from_identity_np(q_rel, m)[i], rho[i][None])[0]
        expected = oracles.quat_to_matrix_np(dr) @ oracles.quat_to_matrix_np(gaussians["quats"][0, i].numpy())
        np.testing.assert_allclose(oracles.quat_to_matrix_np(out["quats"][0, i].numpy()), expected, atol=1e-10)
    assert np.abs(out["residual"][0].numpy()).max() <= cfg.residual_bound


@given(seed=st.integers(0, 2 ** 31 - 1))
def test_f_predict_reads_each_gaussian_in_the_grippers_frame(seed):
    """f_predict's last six inputs are tanh(R0^T (mu - p0) / HAND_SCALE) and the same at
    the action (pa, qa): the Gaussian's place in the hand, now and after."""
    cfg = synthetic.tiny_config()
    g = torch.Generator().manual_seed(seed)
    gaussians, p0, q0, pa, qa = random_scene(g, cfg, 8)
    _, x, _ = run_predictor(predictor_with_weights(cfg, g), gaussians, p0, q0, pa, qa)
    mu = gaussians["means"][0].numpy()
    R0, Ra = oracles.quat_to_matrix_np(q0[0].numpy()), oracles.quat_to_matrix_np(qa[0].numpy())
    np.testing.assert_allclose(x[:, -6:-3], np.tanh((mu - p0.numpy()) @ R0 / sgf.HAND_SCALE), atol=1e-12)
    np.testing.assert_allclose(x[:, -3:], np.tanh((mu - pa.numpy()) @ Ra / sgf.HAND_SCALE), atol=1e-12)


def test_foresee_moves_only_the_means_and_rotations(cfg, vocab, batch):
    """Omega+ = f_predict(f_reg(z), a) on a batch, with random weights (the last layer too): Eq. (6)
    changes each Gaussian's mean and rotation only, so scale, colour, opacity and h are Omega's own,
    the rotations stay unit quaternions, and `motion` is exactly mu+ - mu."""
    policy = policy_for(cfg, vocab)
    with torch.no_grad():
        policy.f_predict.mlp[-1].weight.normal_(0.0, 0.05)
        policy.f_predict.mlp[-1].bias.normal_(0.0, 0.05)
    z = policy.f_sem(batch["voxels"])
    current, future = policy.foresee(z, batch, expert_action(batch))
    B, N = batch["points"].shape[:2]
    assert future["means"].shape == (B, N, 3) and future["gate"].shape == (B, N)
    for key in ("scales", "colors", "opacities", "features"):
        assert torch.equal(future[key], current[key]), key
    assert (future["means"] - current["means"]).abs().max() > 1e-3  # the foresight moved something
    assert not torch.allclose(future["quats"], current["quats"])
    torch.testing.assert_close(future["quats"].norm(dim=-1), torch.ones(B, N, dtype=future["quats"].dtype))
    torch.testing.assert_close(future["motion"], future["means"] - current["means"], rtol=0, atol=1e-7)


def test_f_predict_with_zero_output_barely_follows(vocab, batch):
    """With a zero last layer (its initial state) f_predict has no residual and a gate of
    sigmoid(GATE_START_LOGIT) = 0.007 on every Gaussian, which stays a gate with a gradient."""
    cfg = synthetic.tiny_config()
    policy = policy_for(cfg, vocab, seed=5)
    z = policy.f_sem(batch["voxels"])
    action = expert_action(batch)
    current, future = policy.foresee(z, batch, action)  # zero-initialised last layer
    m0 = 1 / (1 + math.exp(-sgf.GATE_START_LOGIT))
    torch.testing.assert_close(future["gate"], torch.full_like(future["gate"], m0), rtol=0.0, atol=1e-7)
    assert torch.equal(future["residual"], torch.zeros_like(future["residual"]))
    for key in ("scales", "colors", "opacities", "features"):
        assert torch.equal(future[key], current[key]), key
    moved = (future["means"] - current["means"]).norm(dim=-1)
    assert 0 < moved.max() < 0.01 * (cfg.bounds[3] - cfg.bounds[0])
    future["gate"].sum().backward()
    assert policy.f_predict.mlp[-1].bias.grad[0] > 0  # sigmoid: never a dead gate


@given(seed=st.integers(0, 2 ** 31 - 1))
def test_f_predict_with_gate_one_moves_gaussians_rigidly_with_the_gripper(seed):
    """Gate m = 1, no residual: every Gaussian moves by the gripper's rigid motion from its pose
    (p0, q0) to the action's (pa, qa): mu+ = Ra R0^T (mu - p0) + pa, R(r+) = Ra R0^T R(r)."""
    cfg = synthetic.tiny_config()
    g = torch.Generator().manual_seed(seed)
    predictor = predictor_with_weights(cfg, g)
    with torch.no_grad():
        predictor.mlp[-1].weight.zero_()
        predictor.mlp[-1].bias.zero_()
        predictor.mlp[-1].bias[0] = 60.0  # output 0 is the gate: sigmoid(60 - 5) = 1
    N = 12
    gaussians, p0, q0, pa, qa = random_scene(g, cfg, N)
    means = gaussians["means"][0]
    out, _, _ = run_predictor(predictor, gaussians, p0, q0, pa, qa)
    R_rel = oracles.quat_to_matrix_np(qa[0].numpy()) @ oracles.quat_to_matrix_np(q0[0].numpy()).T
    expected = (means.numpy() - p0.numpy()) @ R_rel.T + pa.numpy()
    np.testing.assert_allclose(out["means"][0].numpy(), expected, atol=1e-10)
    np.testing.assert_allclose(out["means"][0, -1].numpy(), pa[0].numpy(), atol=1e-10)
    for i in range(N):
        R_new = oracles.quat_to_matrix_np(out["quats"][0, i].numpy())
        R_old = oracles.quat_to_matrix_np(gaussians["quats"][0, i].numpy())
        np.testing.assert_allclose(R_new, R_rel @ R_old, atol=1e-10)
    np.testing.assert_allclose(out["gate"].numpy(), 1.0)
    for key in ("scales", "colors", "opacities", "features"):
        assert torch.equal(out[key], gaussians[key])


# ----------------------------------------------------------------------------------------------
# Losses
# ----------------------------------------------------------------------------------------------

def test_action_loss_is_the_sum_of_the_four_cross_entropies(vocab, batch):
    """With trans_sigma = rot_sigma = 0 the targets are PerAct's one-hot ones."""
    cfg = synthetic.tiny_config(trans_sigma=0.0, rot_sigma=0.0)
    policy = policy_for(cfg, vocab)
    _, logits = policy(batch)
    terms = sgf.action_loss(logits, batch, cfg)
    R = cfg.voxel_resolution
    i, j, k = batch["trans_index"].unbind(1)
    log_p = torch.log_softmax(logits["translation"].view(2, R, R, R).flatten(1), 1).view(2, R, R, R)
    trans = -log_p[torch.arange(2), i, j, k].mean()
    log_rot = torch.log_softmax(logits["rotation"], -1)  # [B,3,72]
    rot = -log_rot.gather(2, batch["rot_bins"][..., None]).mean(0).sum()  # summed over the 3 axes
    grip = -torch.log_softmax(logits["gripper"], 1)[torch.arange(2), batch["grip"]].mean()
    coll = -torch.log_softmax(logits["collision"], 1)[torch.arange(2), batch["coll"]].mean()
    for name, value in (("trans", trans), ("rot", rot), ("grip", grip), ("coll", coll)):
        torch.testing.assert_close(terms[name], value)
    torch.testing.assert_close(terms["action"], trans + rot + grip + coll)


def test_smoothed_targets_against_a_hand_computation():
    """The translation target is exp(-|v - t|^2 / 2 sigma^2) over voxels v, normalised; the
    rotation target the same over circular bin distances (bin 71 is next to bin 0)."""
    R, sigma = 5, 0.8
    t = torch.tensor([[1, 4, 0]])
    target = sgf.translation_target(t, R, sigma).view(R, R, R)
    hand = torch.zeros(R, R, R)
    for i in range(R):
        for j in range(R):
            for k in range(R):
                hand[i, j, k] = math.exp(-((i - 1) ** 2 + (j - 4) ** 2 + k ** 2) / (2 * sigma ** 2))
    torch.testing.assert_close(target, hand / hand.sum())
    assert sgf.translation_target(t, R, 0.0).view(R, R, R)[1, 4, 0] == 1.0
    assert sgf.translation_target(t, R, 0.0).sum() == 1.0

    rot = sgf.rotation_target(torch.tensor([[0, 35, 71]]), 72, 1.0)[0]  # [3,72]
    torch.testing.assert_close(rot.sum(-1), torch.ones(3))
    torch.testing.assert_close(rot[0, 71], rot[0, 1])  # circular: 71 and 1 are both one bin from 0
    torch.testing.assert_close(rot[2, 0], rot[2, 70])
    assert rot[0, 71] / rot[0, 0] == pytest.approx(math.exp(-0.5), rel=1e-5)
    assert torch.equal(sgf.rotation_target(torch.tensor([[3, 4, 5]]), 72, 0.0)[0].argmax(-1), torch.tensor([3, 4, 5]))


def test_smoothed_action_loss_is_minimal_at_the_target_distribution(vocab, batch):
    """l_trans with a smoothed target is the cross-entropy against it: its value at logits equal
    to the target's log is the target's entropy, and any other heatmap costs more."""
    cfg = synthetic.tiny_config(trans_sigma=1.0, rot_sigma=1.0)
    R = cfg.voxel_resolution
    p = sgf.translation_target(batch["trans_index"], R, 1.0)
    q = sgf.rotation_target(batch["rot_bins"], cfg.rotation_bins, 1.0)
    tiny = 1e-30  # far from the target p underflows to 0
    logits = {"translation": (p + tiny).log(), "rotation": (q + tiny).log(), "gripper": torch.zeros(2, 2),
              "collision": torch.zeros(2, 2)}
    best = sgf.action_loss(logits, batch, cfg)
    torch.testing.assert_close(best["trans"], -torch.special.xlogy(p, p).sum(-1).mean())  # the entropy
    torch.testing.assert_close(best["rot"], -torch.special.xlogy(q, q).sum(-1).mean(0).sum())
    shifted = dict(logits, translation=(sgf.translation_target(batch["trans_index"] + 1, R, 1.0) + tiny).log())
    assert sgf.action_loss(shifted, batch, cfg)["trans"] > best["trans"] + 0.1


@given(st.floats(-180.0, 179.9), st.floats(-60.0, 60.0))
def test_canonical_grasp_keeps_labels_on_one_side_of_the_half_turn(yaw_deg, aug_deg):
    """A top-down grasp turned by an augmentation yaw is labelled with its Euler yaw in [-90, 90)
    and is the same gripper pose up to the half turn about its approach axis."""
    q = sgf.euler_to_quat(torch.tensor([180.0, 0.0, yaw_deg], dtype=torch.float64))
    turned = sgf.quat_multiply(sgf.euler_to_quat(torch.tensor([0.0, 0.0, aug_deg], dtype=torch.float64)), q)
    c = train.canonical_grasp(turned)
    yaw = float(sgf.quat_to_euler(c)[2])
    assert -90.0 - 1e-6 <= yaw < 90.0 + 1e-6
    R, R0 = sgf.quat_to_matrix(c), sgf.quat_to_matrix(turned)
    torch.testing.assert_close(R[:, 2], R0[:, 2])  # the same approach axis
    assert abs(float(R[:, 1] @ R0[:, 1])) == pytest.approx(1.0, abs=1e-9)  # closing axis up to sign


def test_color_error_with_a_mask_averages_over_the_masked_pixels():
    out = {"rgb": torch.zeros(2, 2, 3), "coverage": torch.zeros(2, 2)}  # renders the background only
    image = torch.tensor([[[1.0, 1, 1], [0.0, 0, 0]], [[0.5, 1, 1], [1.0, 0, 1]]])
    mask = torch.tensor([[False, True], [True, False]])
    # pixel (0,1): error 3 (white against black); pixel (1,0): 0.25
    assert sgf.color_error(out, image, 1.0, mask).item() == pytest.approx((3.0 + 0.25) / 2)
    assert sgf.color_error(out, image, 1.0).item() == pytest.approx((0.0 + 3.0 + 0.25 + 1.0) / 4)


def test_supervision_masks_are_the_pixels_inside_the_workspace(demo, cfg, vocab):
    """sup_mask marks the supervision pixels whose depth unprojects inside the bounds (after the
    augmentation), the same test front_cloud applies to the front camera's points."""
    ex = train.make_example(demo, 0, cfg, vocab)
    cam = sgf.Camera(K=torch.as_tensor(demo["intrinsics"][1], dtype=torch.float32),
                     world_to_camera=torch.as_tensor(demo["world_to_camera"][1], dtype=torch.float32),
                     width=cfg.image_size, height=cfg.image_size)
    points = sgf.depth_to_points(torch.as_tensor(demo["depth"][0, 1], dtype=torch.float32), cam)
    expected = sgf.in_bounds(points, cfg.bounds).reshape(cfg.image_size, cfg.image_size)
    assert torch.equal(ex["sup_mask"][0], expected)
    assert 0 < int(expected.sum()) < expected.numel()  # the synthetic scene has misses (far depth)


def test_phase_one_is_action_only_and_phase_two_is_eq_11(vocab, batch):
    """Phase 1 is l_action alone and trains nothing but f_sem and f_action; phase 2's total is
    Eq. (11), linear in the two lambdas with l_cur and l_pre as its slopes: the slopes are read
    off totals at other lambdas (not recomputed by the same functions) and must be the terms the
    losses report, the foresight's expert-driven ones."""
    def losses(phase, cur, pre):
        policy = policy_for(synthetic.tiny_config(lambda_cur=cur, lambda_pre=pre), vocab)
        return policy, policy.losses(batch, phase=phase)

    policy, one = losses(1, 0.3, 2.5)
    assert set(one) == {"trans", "rot", "grip", "coll", "action", "total"}
    torch.testing.assert_close(one["total"], one["action"])
    one["total"].backward()  # phase 1 trains f_sem and f_action only
    assert all(p.grad is None for m in (policy.f_reg, policy.f_predict) for p in m.parameters())
    total = {(c, p): losses(2, c, p)[1]["total"].item() for c, p in ((1e-9, 1e-9), (1.0, 1e-9), (1e-9, 1.0), (0.3, 2.5))}
    slope_cur = total[(1.0, 1e-9)] - total[(1e-9, 1e-9)]
    slope_pre = total[(1e-9, 1.0)] - total[(1e-9, 1e-9)]
    two = losses(2, 0.3, 2.5)[1]
    assert total[(1e-9, 1e-9)] == pytest.approx(one["action"].item(), rel=1e-6)  # the same weights: l_action alone
    assert slope_cur == pytest.approx(two["cur"].item(), rel=1e-4) and slope_cur > 0
    assert slope_pre == pytest.approx(two["pre"].item(), rel=1e-4) and slope_pre > 0
    assert total[(0.3, 2.5)] == pytest.approx(one["action"].item() + 0.3 * slope_cur + 2.5 * slope_pre, rel=1e-5)
    assert two["total"].item() == total[(0.3, 2.5)]


# after 20 Adam steps (lr 1e-3) the term is at most this share of its start; measured over seeds
# 6, 0, 1: action 0.74 / 0.69 / 0.68, cur 0.54 / 0.47 / 0.48, pre 0.92 / 0.94 / 0.93
DECREASE = {"action": 0.8, "cur": 0.6, "pre": 0.96}


@pytest.mark.parametrize("term", ["action", "cur", "pre"])
def test_each_loss_term_decreases_under_its_own_gradient(cfg, vocab, batch, term):
    policy = policy_for(cfg, vocab, seed=6)
    opt = torch.optim.Adam(policy.parameters(), lr=1e-3)
    values = []
    for _ in range(20):
        loss = policy.losses(batch, phase=2)[term]
        values.append(loss.item())
        opt.zero_grad()
        loss.backward()
        opt.step()
    final = policy.losses(batch, phase=2)[term].item()
    assert final < DECREASE[term] * values[0], (term, values, final)


@pytest.mark.slow
def test_overfits_a_few_transitions(demo, cfg, vocab):
    """Phase-2 training (Eq. 11) on two transitions: the action is reproduced exactly and l_cur
    falls at least 10x. Checked every 10 Adam steps; with this seed and lr it gets there in 90
    steps (~6 s on one core; 140 at lr 3e-3)."""
    batch = synthetic.batch_of(demo, cfg, vocab, ks=(0, 1))
    policy = policy_for(cfg, vocab, seed=0)
    opt = torch.optim.Adam(policy.parameters(), lr=6e-3)
    first_cur = policy.losses(batch, phase=2)["cur"].item()
    history = []
    for step in range(501):
        terms = policy.losses(batch, phase=2)
        if step % 10 == 0:
            accuracy = policy.action_accuracy(batch)
            history.append((step, round(terms["cur"].item(), 5), accuracy))
            if min(accuracy.values()) == 1.0 and terms["cur"].item() <= first_cur / 10:
                break
        opt.zero_grad()
        terms["total"].backward()
        opt.step()
    accuracy = policy.action_accuracy(batch)
    cur = policy.losses(batch, phase=2)["cur"].item()
    assert min(accuracy.values()) == 1.0, history[-5:]
    assert cur <= first_cur / 10, (first_cur, history[-5:])


# ----------------------------------------------------------------------------------------------
# Data: make_example, augmentation, collate
# ----------------------------------------------------------------------------------------------

EXAMPLE_SHAPES = {
    "voxels": (sgf.observation_channels(synthetic.tiny_config()), 16, 16, 16), "points": (96, 3), "point_colors": (96, 3),
    "point_labels": (96,), "tokens": (20,), "proprio": (4,), "gripper_pose": (7,), "next_points": (96, 3),
    "trans_index": (3,), "rot_bins": (3,), "grip": (), "coll": (), "action_position": (3,),
    "action_quaternion": (4,), "sup_K": (1, 3, 3), "sup_T": (1, 4, 4), "sup_rgb": (1, 16, 16, 3),
    "sup_seg": (1, 16, 16), "next_sup_rgb": (1, 16, 16, 3), "next_sup_seg": (1, 16, 16),
    "sup_mask": (1, 16, 16), "next_sup_mask": (1, 16, 16),
    "next_point_labels": (96,), "front_K": (3, 3), "front_T": (4, 4), "robot_pixels": (16, 16),
    "next_robot_pixels": (16, 16),
}


def matched(points: np.ndarray, reference: np.ndarray, tol: float) -> bool:
    """Every point lies within tol of some reference point."""
    d = np.linalg.norm(points[:, None] - reference[None], axis=-1).min(1)
    return bool((d < tol).all())


def in_workspace(points: np.ndarray, bounds) -> np.ndarray:
    return ((points >= np.array(bounds[:3])) & (points < np.array(bounds[3:]))).all(-1)


@pytest.mark.parametrize("k", [0, 2])
def test_each_point_keeps_its_pixels_segmentation_label(demo, cfg, vocab, k):
    ex = train.make_example(demo, k, cfg, vocab)
    cloud = synthetic.camera_points(demo["depth"][k, 0], demo["intrinsics"][0], demo["world_to_camera"][0])
    kept = np.flatnonzero(in_workspace(cloud, cfg.bounds))  # pixel indices, row-major
    pick = np.linspace(0, len(kept) - 1, cfg.n_gaussians).round().astype(int)
    expected = demo["seg"][k, 0].reshape(-1)[kept[pick]]
    np.testing.assert_array_equal(ex["point_labels"].numpy(), expected)
    np.testing.assert_allclose(ex["points"].numpy(), cloud[kept[pick]], atol=1e-5)
    assert len(np.unique(expected)) > 1  # the scene shows more than one class


@pytest.mark.parametrize("k", [0, 2])
def test_make_example_keys_shapes_and_values(demo, cfg, vocab, k):
    ex = train.make_example(demo, k, cfg, vocab)
    assert {key: tuple(v.shape) for key, v in ex.items()} == EXAMPLE_SHAPES
    bounds = cfg.bounds
    cloud = synthetic.camera_points(demo["depth"][k, 0], demo["intrinsics"][0], demo["world_to_camera"][0])
    cloud = cloud[in_workspace(cloud, bounds)]
    nxt = synthetic.camera_points(demo["depth"][k + 1, 0], demo["intrinsics"][0], demo["world_to_camera"][0])
    nxt = nxt[in_workspace(nxt, bounds)]
    assert matched(ex["points"].numpy(), cloud, 1e-4) and matched(ex["next_points"].numpy(), nxt, 1e-4)
    assert not matched(ex["next_points"].numpy(), cloud, 1e-3)  # the gripper moved
    R = cfg.voxel_resolution
    cells = np.floor((cloud - np.array(bounds[:3])) / (np.array(bounds[3:]) - np.array(bounds[:3])) * R)
    assert ex["voxels"][9].sum().item() == len(np.unique(cells.astype(int), axis=0))
    assert torch.equal(ex["tokens"], vocab.encode(synthetic.INSTRUCTION, cfg.max_tokens))
    np.testing.assert_allclose(ex["proprio"].numpy(), np.append(demo["proprio"][k], k * cfg.timestep_scale), atol=1e-7)
    np.testing.assert_allclose(ex["gripper_pose"].numpy(), demo["gripper_pose"][k], atol=1e-6)
    np.testing.assert_allclose(ex["action_position"].numpy(), demo["action_position"][k], atol=1e-7)
    lo, hi = np.array(bounds[:3]), np.array(bounds[3:])
    target = np.floor((demo["action_position"][k] - lo) / (hi - lo) * R).astype(int)
    assert ex["trans_index"].tolist() == target.tolist()
    assert ex["grip"].item() == int(demo["action_gripper_open"][k])
    assert ex["coll"].item() == int(demo["action_avoid_collisions"][k])
    np.testing.assert_allclose(ex["sup_K"][0].numpy(), demo["intrinsics"][1])
    np.testing.assert_allclose(ex["sup_T"][0].numpy(), demo["world_to_camera"][1], atol=1e-7)
    np.testing.assert_allclose(ex["sup_rgb"][0].numpy(), demo["rgb"][k, 1] / 255.0, atol=1e-7)
    np.testing.assert_allclose(ex["next_sup_rgb"][0].numpy(), demo["rgb"][k + 1, 1] / 255.0, atol=1e-7)
    assert ex["sup_seg"][0].tolist() == demo["seg"][k, 1].tolist()
    assert ex["next_sup_seg"][0].tolist() == demo["seg"][k + 1, 1].tolist()
    # phase 3's privileged extras: each next point's label, the front camera, the arm's pixels
    every = synthetic.camera_points(demo["depth"][k + 1, 0], demo["intrinsics"][0], demo["world_to_camera"][0])
    inside = in_workspace(every, bounds)
    pick = np.linspace(0, inside.sum() - 1, cfg.n_gaussians).round().astype(int)
    np.testing.assert_allclose(ex["next_points"].numpy(), every[inside][pick], atol=1e-5)
    assert ex["next_point_labels"].tolist() == demo["seg"][k + 1, 0].reshape(-1)[inside][pick].tolist()
    np.testing.assert_allclose(ex["front_K"].numpy(), demo["intrinsics"][0])
    np.testing.assert_allclose(ex["front_T"].numpy(), demo["world_to_camera"][0], atol=1e-7)
    for key, frame in (("robot_pixels", k), ("next_robot_pixels", k + 1)):
        assert ex[key].dtype == torch.bool
        assert ex[key].tolist() == (demo["seg"][frame, 0] == synthetic.GRIPPER).tolist()
    assert ex["robot_pixels"].any() and not torch.equal(ex["robot_pixels"], ex["next_robot_pixels"])


POLICY_INPUTS = ("voxels", "points", "point_colors", "point_labels", "tokens", "proprio", "gripper_pose")


@pytest.mark.parametrize("k", [0, 1])
def test_policy_inputs_of_make_example_and_of_a_live_observation_are_the_front_cameras(demo, cfg, vocab, k):
    """make_example (training) and observation_tensors on the same frame (evaluate.policy_input
    at run time) give the policy inputs computed here in numpy from the demo's arrays: the front
    camera's in-workspace pixels, `n_gaussians` of them spread evenly, their colours and labels,
    PerAct's voxel grid of all of them (oracles.voxelize_loop), the words' ids, proprio with the
    scaled timestep and the gripper pose."""
    depth, rgb, seg = demo["depth"][k, 0], demo["rgb"][k, 0], demo["seg"][k, 0]
    cloud = synthetic.camera_points(depth, demo["intrinsics"][0], demo["world_to_camera"][0])  # [H*W,3]
    kept = np.flatnonzero(in_workspace(cloud, cfg.bounds))  # pixel indices, row-major
    pick = kept[np.linspace(0, len(kept) - 1, cfg.n_gaussians).round().astype(int)]
    colors = rgb.reshape(-1, 3).astype(np.float64) / 255.0
    words = [vocab.index[w] for w in synthetic.INSTRUCTION.split()]
    expected = {
        "points": cloud[pick], "point_colors": colors[pick], "point_labels": seg.reshape(-1)[pick],
        "voxels": oracles.voxelize_loop(torch.from_numpy(cloud[kept]), torch.from_numpy(colors[kept]),
                                        cfg.bounds, cfg.voxel_resolution).numpy(),
        "tokens": np.array(words + [sgf.PAD] * (cfg.max_tokens - len(words))),
        "proprio": np.append(demo["proprio"][k], k * cfg.timestep_scale),
        "gripper_pose": demo["gripper_pose"][k],
    }
    if cfg.color_prior:  # the colour matches of the oracle's grid (color_match is pinned by hand elsewhere)
        grid = torch.from_numpy(expected["voxels"]).float()[None]
        match = sgf.color_match(grid, sgf.word_colors(vocab)[torch.from_numpy(expected["tokens"])][None])[0]
        expected["voxels"] = np.concatenate([expected["voxels"], match.numpy()])
    example = train.make_example(demo, k, cfg, vocab)
    live = train.observation_tensors(rgb, depth, demo["intrinsics"][0], demo["world_to_camera"][0], demo["proprio"][k],
                                   demo["gripper_pose"][k], k, synthetic.INSTRUCTION, cfg, vocab, seg=seg)
    assert set(live) == set(POLICY_INPUTS)
    for inputs in (example, live):
        for key in POLICY_INPUTS:
            assert inputs[key].shape == expected[key].shape, key
            np.testing.assert_allclose(inputs[key].numpy(), expected[key], rtol=0, atol=1e-5, err_msg=key)
    assert len(np.unique(expected["point_labels"])) > 1 and expected["voxels"][9].sum() > cfg.n_gaussians / 4


AUG = {"translation": torch.tensor([0.04, -0.03, 0.0]), "yaw": 25.0, "views": torch.tensor([1])}


def test_augmentation_moves_scene_action_and_cameras_together(demo, cfg, vocab):
    k = 1
    base = train.make_example(demo, k, cfg, vocab, {"translation": torch.zeros(3), "yaw": 0.0, "views": AUG["views"]})
    aug = train.make_example(demo, k, cfg, vocab, AUG)
    bounds = cfg.bounds
    lo, hi = np.array(bounds[:3]), np.array(bounds[3:])
    Rz = synthetic.rotation_z(AUG["yaw"])
    centre = (lo + hi) / 2
    move = lambda p: (p - centre) @ Rz.T + centre + AUG["translation"].numpy()
    # the action, its voxel label and its rotation
    a = move(demo["action_position"][k].astype(np.float64))
    np.testing.assert_allclose(aug["action_position"].numpy(), a, atol=1e-6)
    assert aug["trans_index"].tolist() == np.floor((a - lo) / (hi - lo) * cfg.voxel_resolution).astype(int).tolist()
    R_action = oracles.quat_to_matrix_np(demo["action_quaternion"][k].astype(np.float64))
    np.testing.assert_allclose(oracles.quat_to_matrix_np(aug["action_quaternion"].numpy().astype(np.float64)),
                               Rz @ R_action, atol=1e-6)
    assert aug["rot_bins"].tolist() == sgf.discretize_rotation(aug["action_quaternion"], cfg.rotation_bins).tolist()
    # the gripper pose
    np.testing.assert_allclose(aug["gripper_pose"][:3].numpy(), move(demo["gripper_pose"][k, :3]), atol=1e-6)
    np.testing.assert_allclose(oracles.quat_to_matrix_np(aug["gripper_pose"][3:].numpy().astype(np.float64)),
                               Rz @ oracles.quat_to_matrix_np(demo["gripper_pose"][k, 3:].astype(np.float64)), atol=1e-6)
    # the clouds: the front camera's pixels, moved, cropped to the workspace
    for key, frame in (("points", k), ("next_points", k + 1)):
        cloud = synthetic.camera_points(demo["depth"][frame, 0], demo["intrinsics"][0], demo["world_to_camera"][0])
        moved = move(cloud)
        assert matched(aug[key].numpy(), moved[in_workspace(moved, bounds)], 1e-4), key
    # the label still sits where the augmented cloud puts the target: moved back, the cloud's red
    # points lie on the box and the action keeps its place above the box top
    back = lambda p: (p - centre - AUG["translation"].numpy()) @ Rz + centre
    red = np.isclose(aug["point_colors"].numpy(), np.array(synthetic.COLORS[synthetic.BOX]) / 255.0, atol=1e-6).all(1)
    assert red.sum() >= 3
    on_box = back(aug["points"].numpy()[red].astype(np.float64))
    assert bool(((on_box > synthetic.BOX_MIN - 1e-4) & (on_box < synthetic.BOX_MAX + 1e-4)).all())
    a_back = back(aug["action_position"].numpy().astype(np.float64))
    np.testing.assert_allclose(a_back, demo["action_position"][k], atol=1e-6)
    assert synthetic.BOX_MIN[0] < a_back[0] < synthetic.BOX_MAX[0] and a_back[2] > synthetic.BOX_MAX[2]
    # images are unchanged; cameras moved with the scene
    assert torch.equal(aug["sup_rgb"], base["sup_rgb"])
    torch.manual_seed(7)
    g = sgf.GaussianRegressor(cfg)(torch.randn(1, cfg.encoder_channels, *(3 * [cfg.voxel_resolution])),
                                   base["points"][None], base["point_colors"][None])
    g = {key: v[0].detach() for key, v in g.items()}
    T = train.yaw_transform(AUG["translation"], AUG["yaw"], bounds)
    q_yaw = sgf.euler_to_quat(torch.tensor([0.0, 0.0, AUG["yaw"]]))
    g_moved = dict(g, means=sgf.transform_points(T, g["means"]),
                   quats=sgf.quat_multiply(q_yaw.expand_as(g["quats"]), g["quats"]))
    size = cfg.image_size
    before = sgf.render_in_views(g, base["sup_K"], base["sup_T"], size, features=True)[0]
    after = sgf.render_in_views(g_moved, aug["sup_K"], aug["sup_T"], size, features=True)[0]
    assert before["coverage"].max() > 0.5
    for key in ("rgb", "coverage", "depth", "features"):
        torch.testing.assert_close(after[key], before[key], atol=2e-4, rtol=1e-3)


def test_augmentation_is_skipped_when_it_would_push_the_action_out(demo, cfg, vocab):
    far = {"translation": torch.tensor([0.5, 0.0, 0.0]), "yaw": 10.0, "views": torch.tensor([0])}
    base = train.make_example(demo, 0, cfg, vocab)
    ex = train.make_example(demo, 0, cfg, vocab, far)
    for key in base:
        torch.testing.assert_close(ex[key], base[key])


@given(seed=st.integers(0, 2 ** 31 - 1))
def test_sample_augmentation_ranges(seed):
    cfg = synthetic.tiny_config()
    a = train.sample_augmentation(torch.Generator().manual_seed(seed), cfg)
    assert a["translation"][2].item() == 0.0
    assert a["translation"][:2].abs().max().item() <= cfg.aug_translation
    assert abs(a["yaw"]) <= cfg.aug_yaw
    views = a["views"].tolist()
    assert len(views) == cfg.render_views and len(set(views)) == len(views)
    assert all(0 <= v < cfg.n_views for v in views)
    b = train.sample_augmentation(torch.Generator().manual_seed(seed), cfg)
    assert torch.equal(a["translation"], b["translation"]) and a["yaw"] == b["yaw"]


@pytest.mark.parametrize("frame", ["current", "next"])
def test_make_example_without_points_in_bounds_raises(demo, cfg, vocab, frame):
    empty = dict(demo, depth=demo["depth"].copy())
    empty["depth"][0 if frame == "current" else 1, 0] = synthetic.FAR_DEPTH
    with pytest.raises(ValueError, match="no points"):
        train.make_example(empty, 0, cfg, vocab)


# ----------------------------------------------------------------------------------------------
# Vocabulary
# ----------------------------------------------------------------------------------------------

def test_vocabulary_pads_truncates_and_maps_unknown_words_to_one():
    vocab = sgf.Vocabulary(["Pick up the red box.", "open the drawer"])
    assert len(vocab) == len({"pick", "up", "the", "red", "box", "open", "drawer"}) + 2
    ids = vocab.encode("pick up the red box", 8)
    assert ids.dtype == torch.long and ids.shape == (8,)
    assert ids[5:].tolist() == [sgf.PAD] * 3 and bool((ids[:5] > sgf.UNKNOWN).all())
    assert [vocab.words[i - 2] for i in ids[:5].tolist()] == ["pick", "up", "the", "red", "box"]
    assert torch.equal(vocab.encode("PICK up, the RED box!", 8), ids)
    assert vocab.encode("pick up the purple box", 8).tolist()[:5] == ids[:3].tolist() + [sgf.UNKNOWN, ids[4].item()]
    assert vocab.encode("pick up the red box", 3).tolist() == ids[:3].tolist()
    assert vocab.encode("", 4).tolist() == [sgf.PAD] * 4
    assert len(set(vocab.index.values())) == len(vocab) - 2 and min(vocab.index.values()) == 2
