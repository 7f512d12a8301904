"""Eq. (4) and Eq. (7) pinned on a 4x4 example: each term against a per-pixel hand computation in
plain Python, zero loss for a perfect render / perfect features, pre_chamfer = the Chamfer of the
foresight means, and phase 2's Gaussian terms reaching f_sem."""
from __future__ import annotations

import dataclasses
import math

import pytest
import torch

import oracles
import sgf
import synthetic

H = 4  # image side


@pytest.fixture(scope="module")
def cfg():
    return dataclasses.replace(synthetic.tiny_config(), image_size=H, lambda_sem=0.7, lambda_p=3.0)


def camera_batch(V: int, B: int):
    """V views of a camera at the origin looking down +z (pixel centres at +-0.5, +-1.5 / 4)."""
    K = torch.tensor([[4.0, 0.0, 2.0], [0.0, 4.0, 2.0], [0.0, 0.0, 1.0]], dtype=torch.float64)
    shifts = [torch.eye(4, dtype=torch.float64) for _ in range(V)]
    for v, T in enumerate(shifts):
        T[0, 3] = 0.05 * v  # the views differ a little
    return K.expand(B, V, 3, 3).clone(), torch.stack(shifts).expand(B, V, 4, 4).clone()


def gaussians(B: int, N: int, F: int, seed: int) -> dict:
    g = torch.Generator().manual_seed(seed)
    means = torch.cat([0.3 * (torch.rand(B, N, 2, generator=g, dtype=torch.float64) - 0.5),
                       1.0 + 0.2 * torch.rand(B, N, 1, generator=g, dtype=torch.float64)], -1)
    quats = torch.randn(B, N, 4, generator=g, dtype=torch.float64)
    return {"means": means, "quats": quats / quats.norm(dim=-1, keepdim=True),
            "scales": 0.05 + 0.1 * torch.rand(B, N, 3, generator=g, dtype=torch.float64),
            "opacities": 0.3 + 0.6 * torch.rand(B, N, generator=g, dtype=torch.float64),
            "colors": torch.rand(B, N, 3, generator=g, dtype=torch.float64),
            "features": torch.randn(B, N, F, generator=g, dtype=torch.float64)}


def scene_batch(cfg, B=2, V=2, seed=1) -> dict:
    g = torch.Generator().manual_seed(seed)
    Ks, Ts = camera_batch(V, B)
    return {"sup_K": Ks, "sup_T": Ts,
            "sup_rgb": torch.rand(B, V, H, H, 3, generator=g, dtype=torch.float64),
            "sup_seg": torch.randint(0, 3, (B, V, H, H), generator=g),
            "sup_mask": torch.rand(B, V, H, H, generator=g) > 0.3,
            "next_sup_rgb": torch.rand(B, V, H, H, 3, generator=g, dtype=torch.float64),
            "next_sup_mask": torch.rand(B, V, H, H, generator=g) > 0.3,
            "next_points": torch.rand(B, 7, 3, generator=g, dtype=torch.float64)}


def render(g: dict, b: int, K, T, features=True) -> dict:
    return sgf.render_gaussians(g["means"][b], g["quats"][b], g["scales"][b], g["opacities"][b], g["colors"][b],
                                sgf.Camera(K=K, world_to_camera=T, width=H, height=H),
                                features=g["features"][b] if features else None)


def hand_color(out: dict, image, mask, background: float) -> float:
    """mean over the mask's pixels of sum_c (C + (1 - alpha) bg - I)_c^2, pixel by pixel."""
    total, count = 0.0, 0
    for r in range(H):
        for c in range(H):
            if not mask[r, c]:
                continue
            a = float(out["coverage"][r, c])
            total += sum((float(out["rgb"][r, c, k]) + (1 - a) * background - float(image[r, c, k])) ** 2
                         for k in range(3))
            count += 1
    return total / max(count, 1)


def hand_semantic(out: dict, target, seg) -> float:
    """mean over the pixels that show an object (label > 0) of 1 - cos(rendered h, psi)."""
    values = []
    for r in range(H):
        for c in range(H):
            if seg[r, c] > 0:
                f, t = out["features"][r, c].tolist(), target[r, c].tolist()
                dot = sum(x * y for x, y in zip(f, t))
                norm = max(math.sqrt(sum(x * x for x in f)), 1e-6) * max(math.sqrt(sum(y * y for y in t)), 1e-6)
                values.append(1 - dot / norm)
    return sum(values) / len(values) if values else 0.0


def test_eq4_against_a_hand_computation(cfg):
    batch = scene_batch(cfg)
    g = gaussians(2, 6, cfg.feature_dim, seed=2)
    psi = sgf.SegmentationFeatures(3, cfg.feature_dim).double()
    terms = sgf.current_scene_loss(g, batch, psi, cfg)
    color = sem = 0.0
    for b in range(2):
        for v in range(2):  # summed over the views, averaged over the batch
            out = render(g, b, batch["sup_K"][b, v], batch["sup_T"][b, v])
            color += hand_color(out, batch["sup_rgb"][b, v], batch["sup_mask"][b, v], cfg.background) / 2
            sem += hand_semantic(out, psi(batch["sup_seg"][b, v]), batch["sup_seg"][b, v]) / 2
    assert terms["cur_color"].item() == pytest.approx(color, rel=1e-9)
    assert terms["cur_sem"].item() == pytest.approx(sem, rel=1e-9)
    assert terms["cur"].item() == pytest.approx(color + 0.7 * sem, rel=1e-9)


def test_eq7_against_a_hand_computation(cfg):
    batch = scene_batch(cfg, seed=3)
    g = gaussians(2, 6, cfg.feature_dim, seed=4)
    terms = sgf.future_scene_loss(g, batch, cfg)
    color, chamfer = 0.0, 0.0
    for b in range(2):
        for v in range(2):
            out = render(g, b, batch["sup_K"][b, v], batch["sup_T"][b, v], features=False)
            color += hand_color(out, batch["next_sup_rgb"][b, v], batch["next_sup_mask"][b, v], cfg.background) / 2
        P, Q = g["means"][b].tolist(), batch["next_points"][b].tolist()

        def nearest(p, cloud):
            return min(sum((x - y) ** 2 for x, y in zip(p, q)) for q in cloud)
        chamfer += (sum(nearest(p, Q) for p in P) / len(P) + sum(nearest(q, P) for q in Q) / len(Q)) / 2
    assert terms["pre_color"].item() == pytest.approx(color, rel=1e-9)
    assert terms["pre_chamfer"].item() == pytest.approx(chamfer, rel=1e-9)
    assert terms["pre"].item() == pytest.approx(color + 3.0 * chamfer, rel=1e-9)
    # and pre_chamfer is Eq. (8)'s D of the same means, batch-averaged
    same = sum(sgf.chamfer_distance(g["means"][b], batch["next_points"][b]) for b in range(2)) / 2
    assert terms["pre_chamfer"].item() == pytest.approx(same.item(), rel=1e-12)


def test_a_perfect_render_and_perfect_features_give_zero_eq4(cfg):
    """Target images from the per-pixel loop oracle (tests/oracles.render_loop, not sgf's
    renderer), composited over the background here; every Gaussian carries psi's feature of the
    one object class, which labels exactly the pixels the Gaussians cover. Eq. (4) and, for a
    foresight that renders the next images and sits on the next cloud, Eq. (7) are zero."""
    batch = scene_batch(cfg, seed=5)
    g = gaussians(2, 6, cfg.feature_dim, seed=6)
    psi = sgf.SegmentationFeatures(3, cfg.feature_dim).double()
    g["features"] = psi.table[2].expand_as(g["features"]).clone()
    for b in range(2):
        for v in range(2):
            camera = sgf.Camera(K=batch["sup_K"][b, v], world_to_camera=batch["sup_T"][b, v], width=H, height=H)
            loop = oracles.render_loop(g["means"][b], g["quats"][b], g["scales"][b], g["opacities"][b],
                                       g["colors"][b], camera)
            image = loop["rgb"] + (1 - loop["coverage"])[..., None] * cfg.background
            batch["sup_rgb"][b, v] = batch["next_sup_rgb"][b, v] = image
            batch["sup_seg"][b, v] = torch.where(loop["coverage"] > 1e-3, 2, 0)
    assert int((batch["sup_seg"] > 0).sum()) > 0
    terms = sgf.current_scene_loss(g, batch, psi, cfg)
    assert terms["cur_color"].item() == pytest.approx(0.0, abs=1e-20)
    assert terms["cur_sem"].item() == pytest.approx(0.0, abs=1e-12)
    batch["next_points"] = g["means"].clone()
    assert sgf.future_scene_loss(g, batch, cfg)["pre"].item() == pytest.approx(0.0, abs=1e-20)


def test_phase_two_gaussian_terms_reach_f_sem():
    cfg, vocab = synthetic.tiny_config(), synthetic.vocabulary()
    batch = synthetic.batch_of(synthetic.make_demo(), cfg, vocab, ks=(0, 1))
    torch.manual_seed(0)
    policy = sgf.ForesightPolicy(cfg, vocab)
    terms = policy.losses(batch, phase=2)
    for name in ("cur", "pre"):
        policy.zero_grad()
        terms[name].backward(retain_graph=True)
        grads = [p.grad for p in policy.f_sem.parameters() if p.grad is not None]
        assert grads and sum(float(gr.abs().sum()) for gr in grads) > 0, name
        assert all(p.grad is None or float(p.grad.abs().sum()) == 0 for p in policy.f_action.parameters()), name
