"""Mixed precision in training (Config.bfloat16): f_sem and f_action under bfloat16 autocast,
everything the paper computes after them (Eq. 2-8, the losses) and the optimiser in float32."""
import pytest
import torch

import sgf
import synthetic
import train


def gaussians(n: int = 12, seed: int = 0) -> dict:
    g = torch.Generator().manual_seed(seed)
    return {"means": torch.rand(n, 3, generator=g) * 0.2 + torch.tensor([0.35, -0.1, 0.05]),
            "quats": torch.randn(n, 4, generator=g),
            "scales": torch.rand(n, 3, generator=g) * 0.02 + 0.01,
            "opacities": torch.rand(n, generator=g) * 0.8 + 0.1,
            "colors": torch.rand(n, 3, generator=g)}


def test_render_gaussians_under_autocast_is_its_float32_output():
    camera = synthetic.look_at((0.9, 0.0, 0.5), (0.45, 0.0, 0.1), width=12, height=10)
    g = gaussians()
    features = torch.rand(12, 4, generator=torch.Generator().manual_seed(1))
    plain = sgf.render_gaussians(**g, camera=camera, features=features)
    with torch.autocast("cpu", dtype=torch.bfloat16):
        mixed = sgf.render_gaussians(**g, camera=camera, features=features)
    for key in plain:
        assert mixed[key].dtype == torch.float32, key
        assert torch.equal(mixed[key], plain[key]), key


def test_chamfer_distance_under_autocast_is_its_float32_value():
    g = torch.Generator().manual_seed(2)
    x, y = torch.rand(40, 3, generator=g) * 0.1, torch.rand(30, 3, generator=g) * 0.1
    plain = sgf.chamfer_distance(x, y)
    with torch.autocast("cpu", dtype=torch.bfloat16):
        mixed = sgf.chamfer_distance(x, y)
    assert mixed.dtype == torch.float32 and torch.equal(mixed, plain)


@pytest.mark.parametrize("phase", [1, 2])
def test_a_bfloat16_step_keeps_float32_weights_and_optimizer_state(phase):
    vocab, demo = synthetic.vocabulary(), synthetic.make_demo()
    results = {}
    for bf16 in (False, True):
        cfg = synthetic.tiny_config(bfloat16=bf16)
        batch = synthetic.batch_of(demo, cfg, vocab)
        torch.manual_seed(0)
        model = sgf.ForesightPolicy(cfg, vocab)
        optimizer = train.make_optimizer(model, cfg)
        losses = train.train_step(train.PolicyLoss(model), optimizer, batch, phase, lr=1e-3, grad_clip=1.0)
        assert all(p.dtype == torch.float32 for p in model.parameters())
        state = [t for s in optimizer.state.values() for t in s.values() if torch.is_tensor(t) and t.is_floating_point()]
        assert state and all(t.dtype == torch.float32 for t in state)
        assert all(v.dtype == torch.float32 for v in losses.values())
        results[bf16] = losses["total"]
    # the forward really ran in bfloat16: the loss moves, but by little
    assert results[True] != results[False]
    assert abs(results[True] - results[False]) < 0.05 * abs(results[False])


def test_f_action_logits_are_float32_after_the_bfloat16_forward():
    vocab, demo = synthetic.vocabulary(), synthetic.make_demo()
    cfg = synthetic.tiny_config(bfloat16=True)
    batch = synthetic.batch_of(demo, cfg, vocab)
    torch.manual_seed(0)
    terms = sgf.ForesightPolicy(cfg, vocab).losses(batch, phase=2)
    assert all(v.dtype == torch.float32 for v in terms.values())


def test_a_checkpoint_trained_in_bfloat16_loads_and_acts_in_float32(tmp_path):
    vocab, demo = synthetic.vocabulary(), synthetic.make_demo()
    cfg = synthetic.tiny_config(bfloat16=True)
    batch = synthetic.batch_of(demo, cfg, vocab)
    torch.manual_seed(0)
    model = sgf.ForesightPolicy(cfg, vocab)
    optimizer = train.make_optimizer(model, cfg)
    train.train_step(train.PolicyLoss(model), optimizer, batch, 2, lr=1e-3)
    args = train.parse_args(["--out", str(tmp_path)])
    train.save_checkpoint(tmp_path / "checkpoint.pt", model, optimizer, 1, cfg, vocab, args)
    loaded, loaded_cfg, _, _ = train.load_checkpoint(tmp_path / "checkpoint.pt")
    assert loaded_cfg.bfloat16
    assert all(p.dtype == torch.float32 for p in loaded.parameters())
    loaded.eval()
    a, z = loaded.act(batch)
    assert z.dtype == torch.float32 and a["position"].dtype == torch.float32
    model.eval()
    expected, _ = model.act(batch)
    assert torch.equal(a["trans_index"], expected["trans_index"])


def test_a_machine_without_bfloat16_units_trains_in_float32_and_says_so(monkeypatch, capsys):
    monkeypatch.setattr(train, "has_bfloat16_units", lambda device: False)
    cfg = train.make_config(train.parse_args(["--set", "bfloat16=true"]))
    assert cfg.bfloat16 is False
    assert "training in float32" in capsys.readouterr().out
    monkeypatch.setenv(train.LAUNCHED_ENV, "1")  # a rank that launch_ranks started: the launcher said it already
    assert train.make_config(train.parse_args(["--set", "bfloat16=true"])).bfloat16 is False
    assert "float32" not in capsys.readouterr().out
    monkeypatch.delenv(train.LAUNCHED_ENV)
    monkeypatch.setattr(train, "has_bfloat16_units", lambda device: True)
    assert train.make_config(train.parse_args(["--set", "bfloat16=true"])).bfloat16 is True


# ----------------------------------------------------------------------------------------------
# The stand-in for CLIP's colour knowledge (Config.color_prior)
# ----------------------------------------------------------------------------------------------

def test_colour_words_carry_their_palette_value_in_fixed_dimensions():
    vocab = sgf.Vocabulary(["push the red button", "the navy block", "open the drawer"])
    cfg = synthetic.tiny_config(color_prior=True)
    torch.manual_seed(0)
    language = sgf.LanguageEncoder(vocab, cfg)
    tokens = vocab.encode("push the navy red button", cfg.max_tokens)[None]
    seen = {}
    language.block.register_forward_pre_hook(lambda module, inputs: seen.update(x=inputs[0]))
    language(tokens)
    words = (seen["x"] - language.position[: tokens.shape[1]])[0, :, : sgf.COLOR_DIMS]
    close = lambda row, value: torch.allclose(row, torch.tensor(value), atol=1e-6)  # up to the positions' round-off
    assert close(words[2], [0.0, 0.0, 0.5, 1.0])  # navy
    assert close(words[3], [1.0, 0.0, 0.0, 1.0])  # red
    assert close(words[0], [0.0] * 4) and close(words[4], [0.0] * 4)  # push, button
    # the fixed dimensions are not learned: no gradient reaches them
    language(tokens)[0].sum().backward()
    grad = language.embed.weight.grad
    assert grad[:, : sgf.COLOR_DIMS].abs().sum() == 0 and grad[:, sgf.COLOR_DIMS:].abs().sum() > 0


def test_without_the_colour_prior_every_dimension_is_learned():
    vocab = sgf.Vocabulary(["push the red button"])
    cfg = synthetic.tiny_config(color_prior=False)
    torch.manual_seed(0)
    language = sgf.LanguageEncoder(vocab, cfg)
    language(vocab.encode("push the red button", cfg.max_tokens)[None])[0].sum().backward()
    assert language.embed.weight.grad[:, : sgf.COLOR_DIMS].abs().sum() > 0


def test_colour_match_scores_each_voxel_against_the_named_paints_under_any_shade():
    voxels = torch.zeros(1, sgf.VOXEL_CHANNELS, 3, 1, 1)
    voxels[0, 9, :2] = 1  # two occupied voxels, one empty
    voxels[0, 3:6, 0, 0, 0] = torch.tensor([0.75, 0.0, 0.0])  # red paint at shade 0.75
    voxels[0, 3:6, 1, 0, 0] = torch.tensor([0.4, 0.0, 0.0])  # maroon (0.5, 0, 0) at shade 0.8
    words = torch.zeros(1, 5, sgf.COLOR_DIMS)  # "x red x maroon x": colour words at 1 and 3
    words[0, 1] = torch.tensor([*sgf.PALETTE["red"], 1.0])
    words[0, 3] = torch.tensor([*sgf.PALETTE["maroon"], 1.0])
    match = sgf.color_match(voxels, words)[0, :, :, 0, 0]  # [3 words, 3 voxels]
    s = sgf.COLOR_MATCH_SIGMA
    # the maroon voxel against red paint: the best shade is the lowest, 0.55 -> (0.55, 0, 0)
    expected = torch.tensor([[1.0, torch.exp(torch.tensor(-(0.15 ** 2) / (2 * s * s))), 0.0],
                             # the red voxel against maroon paint: the highest shade, 0.95 -> (0.475, 0, 0)
                             [torch.exp(torch.tensor(-(0.275 ** 2) / (2 * s * s))), 1.0, 0.0],
                             [0.0, 0.0, 0.0]])  # no third colour word
    assert torch.allclose(match, expected, atol=1e-6)


def test_with_the_colour_prior_the_observation_holds_the_matches_beside_the_voxels():
    vocab = sgf.Vocabulary(["pick up the red box"])
    demo = synthetic.make_demo()
    plain = synthetic.batch_of(demo, synthetic.tiny_config(color_prior=False), vocab)
    cfg = synthetic.tiny_config(color_prior=True)
    batch = synthetic.batch_of(demo, cfg, vocab)
    words = sgf.word_colors(vocab)[batch["tokens"]]
    assert torch.equal(batch["voxels"], torch.cat([plain["voxels"], sgf.color_match(plain["voxels"], words)], 1))
    # the box's paint (210, 40, 40) is red (1, 0, 0) at shade 210/255 plus 40/255 in green and blue
    box = torch.exp(torch.tensor(-2 * (40 / 255) ** 2 / (2 * sgf.COLOR_MATCH_SIGMA ** 2)))
    assert torch.allclose(batch["voxels"][:, sgf.VOXEL_CHANNELS].max(), box)
    assert batch["voxels"][:, sgf.VOXEL_CHANNELS + 1:].abs().sum() == 0  # one colour word only
    torch.manual_seed(0)
    model = sgf.ForesightPolicy(cfg, vocab)
    assert model.f_sem.stem[0].in_channels == sgf.VOXEL_CHANNELS + sgf.COLOR_MATCH_WORDS
    model(batch)
