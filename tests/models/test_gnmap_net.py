"""GNMapNet: shapes, invariances, masking, the post-LN block, losses, pretrained init, config, FLOPs."""

from __future__ import annotations

import dataclasses

import pytest
import torch

from models.config import PRESETS, GNMapConfig, preset
from models.flops import count_flops
from models.gnmap_net import GNMapNet, PostLNBlock, mask_from_noise, patchify, random_masking, unpatchify
from models.train import gt_rasters_from_classes

TINY = PRESETS["tiny"]
H = TINY.image_size_px
ATOL = 1e-5  # float32 reductions over tours in a different order


def _model(seed: int = 0, config: GNMapConfig = TINY) -> GNMapNet:
    torch.manual_seed(seed)
    return GNMapNet(config).eval()


def _tours(batch: int, n_tours: int, seed: int = 1) -> torch.Tensor:
    g = torch.Generator().manual_seed(seed)
    return (torch.rand(batch, n_tours, 4, H, H, generator=g) < 0.2).float()


# ----------------------------------------------------------------------------- shapes


def test_finetune_path_shapes_and_probabilities() -> None:
    model = _model()
    tours, mask = _tours(2, 3), torch.ones(2, 3)
    logits = model(tours, mask)
    assert logits.shape == (2, TINY.num_classes, H, H)
    probs = model.predict_proba(tours, mask)
    torch.testing.assert_close(probs.sum(dim=1), torch.ones(2, H, H), atol=1e-5, rtol=0)


def test_without_the_consensus_refiner_the_output_is_the_patch_head_alone() -> None:
    config = dataclasses.replace(TINY, consensus_refiner=False)
    model = _model(config=config)
    assert not any(k.startswith("refiner.") for k in model.state_dict())
    tours, mask = _tours(2, 3), torch.ones(2, 3)
    logits = model(tours, mask)
    assert logits.shape == (2, TINY.num_classes, H, H)
    with torch.no_grad():  # the paper's output path, spelled out
        x = model.embed_norm(model.forward_tours(tours, mask) + model.pos_embed)
        decoded = model.forward_decoder(model.forward_encoder(x))
        g = config.grid_size
        expected = unpatchify(model.seg_head(decoded), config.patch_size_px, g, g)
    torch.testing.assert_close(logits, expected, atol=0, rtol=0)
    # a pretraining state of the full network initialises it (the refiner is never pretrained)
    assert model.initialize_from_pretrained(_model(seed=3).state_dict())


def test_coarse_logits_are_the_unpatchified_patch_head() -> None:
    """The channel-major product (a faster graph) computes exactly ``unpatchify(seg_head(x))``."""
    model = _model()
    decoded = torch.randn(2, TINY.num_patches, TINY.embed_dim, generator=torch.Generator().manual_seed(3))
    with torch.no_grad():
        expected = unpatchify(model.seg_head(decoded), TINY.patch_size_px, TINY.grid_size, TINY.grid_size)
        got = model.coarse_logits(decoded)
    torch.testing.assert_close(got, expected, atol=1e-6, rtol=0)  # the same products, reordered


def test_lean_path_stem_stride_4_and_one_refine_conv() -> None:
    """The leaner full-resolution path: a 4x4 stem at stride 4 and one 3x3 refinement conv."""
    lean = dataclasses.replace(TINY, stem_stride=4, cnn_channels=TINY.cnn_channels[1:], refine_depth=1)
    model = _model(config=lean)
    stem = model.tour_encoder.stages[0]
    assert stem.kernel_size == (4, 4) and stem.stride == (4, 4) and stem.padding == (0, 0)
    assert model.refiner.conv2 is None
    tours, mask = _tours(2, 3), torch.ones(2, 3)
    with torch.no_grad():
        probs = model.predict_proba(tours, mask)
    assert probs.shape == (2, TINY.num_classes, H, H)
    torch.testing.assert_close(probs.sum(dim=1), torch.ones(2, H, H), atol=1e-5, rtol=0)
    # kernel = stride: every pixel lies in exactly one stem window, so a 1-px line at any offset
    # reaches the features
    with torch.no_grad():
        stem.weight.fill_(1.0)
        stem.bias.zero_()
        for offset in range(4):
            line = torch.zeros(1, 4, H, H)
            line[0, 1, :, offset] = 1.0
            assert stem(line)[0, :, :, 0].min() > 0


def test_pretrain_path_shapes() -> None:
    model = _model().train()
    gt = (torch.rand(3, 3, H, H) < 0.1).float()
    out = model.forward_pretrain(gt)
    p, N = TINY.patch_size_px, TINY.num_patches
    assert out.pred.shape == (3, N, p * p)
    assert out.mask.shape == (3, N)
    assert out.loss.ndim == 0 and out.loss_all.ndim == 0
    assert torch.all(out.mask.sum(dim=1) == N - int(N * (1 - TINY.mask_ratio)))


def test_patchify_roundtrip_and_order() -> None:
    imgs = torch.arange(2 * 3 * 8 * 8, dtype=torch.float32).reshape(2, 3, 8, 8)
    x = patchify(imgs, 4)
    assert x.shape == (2, 4, 4 * 4 * 3)
    # patch 1 is the top-right one (row-major); its first entry is pixel (0, 4) of channel 0
    assert x[0, 1, 0] == imgs[0, 0, 0, 4]
    torch.testing.assert_close(unpatchify(x, 4, 2, 2), imgs, atol=0, rtol=0)


@pytest.mark.parametrize("n_tours", [1, 2, 5, 16])
def test_any_number_of_tours(n_tours: int) -> None:
    logits = _model()(_tours(1, n_tours), torch.ones(1, n_tours))
    assert logits.shape == (1, 4, H, H)
    assert torch.isfinite(logits).all()


def test_tile_without_tours_is_finite() -> None:
    logits = _model()(_tours(1, 2), torch.zeros(1, 2))
    assert torch.isfinite(logits).all()


# ----------------------------------------------------------------------------- invariances


@torch.no_grad()
def test_tour_order_invariance() -> None:
    model = _model()
    tours, mask = _tours(2, 6), torch.ones(2, 6)
    perm = torch.tensor([3, 0, 5, 1, 4, 2])
    torch.testing.assert_close(model(tours[:, perm], mask[:, perm]), model(tours, mask), atol=ATOL, rtol=0)


@torch.no_grad()
def test_padding_invariance_with_garbage_padding() -> None:
    model = _model()
    tours = _tours(1, 3)
    reference = model(tours, torch.ones(1, 3))
    garbage = torch.rand(1, 4, 4, H, H)  # padded slots may hold anything
    padded = torch.cat([tours[:, :1], garbage[:, :2], tours[:, 1:], garbage[:, 2:]], dim=1)
    mask = torch.tensor([[1.0, 0.0, 0.0, 1.0, 1.0, 0.0, 0.0]])
    torch.testing.assert_close(model(padded, mask), reference, atol=ATOL, rtol=0)


@torch.no_grad()
def test_tiles_in_a_batch_are_independent() -> None:
    model = _model()
    tours = _tours(3, 4)
    mask = torch.tensor([[1.0, 1, 1, 1], [1, 1, 0, 0], [1, 0, 0, 0]])
    batched = model(tours, mask)
    alone = model(tours[1:2, :2], torch.ones(1, 2))
    torch.testing.assert_close(batched[1:2], alone, atol=ATOL, rtol=0)


# ----------------------------------------------------------------------------- masking


def test_random_masking_keeps_exact_count_and_visible_tokens() -> None:
    torch.manual_seed(0)
    B, N, D = 5, 64, 3
    x = torch.randn(B, N, D)
    kept, mask, ids_restore = random_masking(x, 0.75)
    n_keep = int(N * 0.25)
    assert kept.shape == (B, n_keep, D)
    assert torch.all(mask.sum(dim=1) == N - n_keep)
    for b in range(B):  # kept tokens are exactly the unmasked ones
        visible = x[b][mask[b] == 0]
        assert torch.equal(torch.sort(kept[b], dim=0).values, torch.sort(visible, dim=0).values)
    # ids_restore is a permutation per row
    assert torch.equal(torch.sort(ids_restore, dim=1).values, torch.arange(N).expand(B, N))


def test_random_masking_is_uniform_over_patches() -> None:
    torch.manual_seed(0)
    draws, N = 4000, 64
    _, mask, _ = random_masking(torch.zeros(draws, N, 1), 0.75)
    freq = mask.mean(dim=0)  # per patch; binomial std ~0.007
    assert torch.all((freq - 0.75).abs() < 0.04), freq


def test_random_masking_edge_ratios() -> None:
    x = torch.randn(2, 10, 4)
    kept, mask, _ = random_masking(x, 0.0)
    assert kept.shape == (2, 10, 4) and mask.sum() == 0
    kept, mask, _ = random_masking(x, 0.999)  # always keeps one token
    assert kept.shape == (2, 1, 4) and torch.all(mask.sum(dim=1) == 9)


# ----------------------------------------------------------------------------- the block


@torch.no_grad()
def test_post_ln_block_is_exactly_the_paper_block() -> None:
    torch.manual_seed(0)
    block = PostLNBlock(16, 2, 2.0, 0.0).eval()
    u = torch.randn(2, 7, 16)
    u_prime = block.attn(u) + u  # U' = MSA(U) + U
    expected = block.norm(block.mlp(u_prime) + u_prime)  # U = LN(MLP(U') + U')
    torch.testing.assert_close(block(u), expected, atol=0, rtol=0)
    # the attention is a real multi-head softmax attention: compare with a naive implementation
    B, L, D = u.shape
    q, k, v = block.attn.qkv(u).reshape(B, L, 3, 2, 8).permute(2, 0, 3, 1, 4)
    att = torch.softmax(q @ k.transpose(-1, -2) / 8**0.5, dim=-1) @ v
    naive = block.attn.proj(att.transpose(1, 2).reshape(B, L, D))
    torch.testing.assert_close(block.attn(u), naive, atol=1e-5, rtol=1e-5)


# ----------------------------------------------------------------------------- losses decrease


def _toy_scene(batch: int, seed: int = 0) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """GT class maps with a horizontal divider and a vertical boundary; tours = GT + footprint."""
    g = torch.Generator().manual_seed(seed)
    target = torch.zeros(batch, H, H, dtype=torch.int64)
    for b in range(batch):
        r, c = (int(v) for v in torch.randint(8, H - 8, (2,), generator=g))
        target[b, r - 1 : r + 2, :] = 2
        target[b, :, c - 1 : c + 2] = 3
    tours = torch.zeros(batch, 3, 4, H, H)
    for ch in range(3):
        tours[:, :, ch] = (target == ch + 1).float()[:, None]
    tours[:, :, 3] = 1.0
    return tours, torch.ones(batch, 3), target


def test_pretrain_mse_decreases_on_a_fixed_batch() -> None:
    model = _model().train()
    _, _, target = _toy_scene(2)
    gt = gt_rasters_from_classes(target)
    opt = torch.optim.AdamW(model.parameters(), lr=3e-3)
    losses = []
    for _ in range(40):
        loss = model.forward_pretrain(gt).loss
        opt.zero_grad()
        loss.backward()
        opt.step()
        losses.append(loss.item())
    assert sum(losses[-5:]) / 5 < 0.5 * sum(losses[:5]) / 5, losses


def test_finetune_cross_entropy_decreases_on_a_fixed_batch() -> None:
    model = _model().train()
    tours, mask, target = _toy_scene(2)
    opt = torch.optim.AdamW(model.parameters(), lr=3e-3)
    losses = []
    for _ in range(25):
        loss = model.forward_seg_loss(model(tours, mask), target)
        opt.zero_grad()
        loss.backward()
        opt.step()
        losses.append(loss.item())
    assert losses[-1] < 0.5 * losses[0], losses


def test_seg_loss_uses_class_weights_and_ignore_index() -> None:
    model = _model()
    logits = torch.zeros(1, 4, 2, 2)
    target = torch.tensor([[[0, 1], [-100, 2]]])
    # uniform logits: every pixel's CE is log(4), so any weighting gives log(4)
    torch.testing.assert_close(model.forward_seg_loss(logits, target), torch.tensor(1.3862944), atol=1e-6, rtol=0)
    assert torch.allclose(model.class_weights, torch.tensor(TINY.class_weights))


# ----------------------------------------------------------------------------- pretrained init


@pytest.mark.parametrize(
    ("pretrain_input", "shared"),
    [
        ("tour_encoder", ("embed_norm.", "encoder_blocks.", "decoder_", "tour_encoder.", "tour_fusion.")),
        ("patch_embed", ("embed_norm.", "encoder_blocks.", "decoder_")),
    ],
)
def test_initialize_from_pretrained_copies_pretrained_modules_only(pretrain_input: str, shared: tuple[str]) -> None:
    cfg = dataclasses.replace(TINY, pretrain_input=pretrain_input)
    torch.manual_seed(1)
    pre = GNMapNet(cfg)
    torch.manual_seed(2)
    fine = GNMapNet(cfg)
    copied = fine.initialize_from_pretrained(pre.state_dict())
    assert all(k.startswith(shared) for k in copied)
    assert all(any(k.startswith(p) for k in copied) for p in shared)
    state_pre, state_fine = pre.state_dict(), fine.state_dict()
    for k in copied:
        assert torch.equal(state_fine[k], state_pre[k])
    for k in ("seg_head.weight", "refiner.conv1.weight"):
        assert not torch.equal(state_fine[k], state_pre[k])
    assert ("gt_embed.weight" in state_pre) == (pretrain_input == "patch_embed")


def test_tour_encoder_pretraining_hides_masked_patches_from_the_encoder() -> None:
    """With ``tour_encoder`` input, changing the GT inside masked patches changes no visible token."""
    model = _model().eval()
    p, g = TINY.patch_size_px, TINY.grid_size
    gt = (torch.rand(2, 3, H, H, generator=torch.Generator().manual_seed(0)) < 0.2).float()
    mask = mask_from_noise(torch.rand(2, TINY.num_patches, generator=torch.Generator().manual_seed(1)), 0.75)
    hidden_px = unpatchify(mask[:, :, None].expand(-1, -1, p * p), p, g, g)  # (B, 1, H, W)
    other = torch.where(hidden_px > 0, 1.0 - gt, gt)  # flip every hidden pixel
    a, b = model.embed_ground_truth(gt, mask), model.embed_ground_truth(other, mask)
    visible = mask == 0
    torch.testing.assert_close(a[visible], b[visible], atol=0, rtol=0)


@pytest.mark.parametrize("pretrain_input", ["tour_encoder", "patch_embed"])
def test_forward_pretrain_never_sees_hidden_pixels(pretrain_input: str) -> None:
    """End to end: with the same masking noise, flipping every hidden pixel leaves the prediction
    unchanged (only the target changes), in both pretraining input modes."""
    cfg = dataclasses.replace(TINY, pretrain_input=pretrain_input)
    model = _model(config=cfg).train()
    p, g = cfg.patch_size_px, cfg.grid_size
    gt = (torch.rand(2, 3, H, H, generator=torch.Generator().manual_seed(0)) < 0.2).float()
    torch.manual_seed(5)
    first = model.forward_pretrain(gt)
    hidden_px = unpatchify(first.mask[:, :, None].expand(-1, -1, p * p), p, g, g)
    flipped = torch.where(hidden_px > 0, 1.0 - gt, gt)
    torch.manual_seed(5)
    second = model.forward_pretrain(flipped)
    torch.testing.assert_close(second.mask, first.mask, atol=0, rtol=0)
    torch.testing.assert_close(second.pred, first.pred, atol=0, rtol=0)
    assert second.loss.item() != first.loss.item()  # the targets did change
    assert second.pred.shape == (2, cfg.num_patches, p * p)


def test_a_config_without_pretraining_fields_reads_their_defaults() -> None:
    data = TINY.to_dict()
    del data["pretrain_input"], data["pretrain_element_weight"]
    assert GNMapConfig.from_dict(data) == TINY  # TINY keeps the defaults of both
    with pytest.raises(ValueError, match="pretrain_input"):
        dataclasses.replace(TINY, pretrain_input="pixels")


def test_forward_loss_weights_element_pixels() -> None:
    cfg = dataclasses.replace(TINY, pretrain_element_weight=4.0)
    model = GNMapNet(cfg)
    p, N = cfg.patch_size_px, cfg.num_patches
    imgs = torch.zeros(1, 1, H, H)
    imgs[0, 0, :p, :2] = 1.0  # patch 0: 2 * p element pixels out of p * p
    mask = torch.zeros(1, N)
    mask[0, 0] = 1.0
    blank = torch.zeros(1, N, p * p)
    loss, _, loss_blank = model.forward_loss(imgs, blank, mask)
    n_elem, n_bg = 2 * p, p * p - 2 * p
    expected = 4.0 * n_elem / (4.0 * n_elem + n_bg)  # tolerance: float32 sums, 1e-6
    assert loss.item() == pytest.approx(expected, abs=1e-6)
    assert loss_blank.item() == pytest.approx(expected, abs=1e-6)
    perfect = patchify(imgs, p)
    loss, loss_all, _ = model.forward_loss(imgs, perfect, mask)
    assert loss.item() == 0.0 and loss_all.item() == 0.0


def test_mask_from_noise_matches_random_masking() -> None:
    noise = torch.rand(3, 20, generator=torch.Generator().manual_seed(4))
    x = torch.randn(3, 20, 8)
    _, mask, _ = random_masking(x, 0.75, noise)
    torch.testing.assert_close(mask_from_noise(noise, 0.75), mask, atol=0, rtol=0)
    assert torch.all(mask.sum(dim=1) == 15)


def test_initialize_from_pretrained_rejects_other_architectures() -> None:
    other = GNMapNet(dataclasses.replace(TINY, embed_dim=16))
    with pytest.raises(ValueError, match="shapes"):
        _model().initialize_from_pretrained(other.state_dict())
    with pytest.raises(ValueError, match="lacks"):
        _model().initialize_from_pretrained({})


# ----------------------------------------------------------------------------- config and FLOPs


def test_config_json_roundtrip_and_presets() -> None:
    for name, cfg in PRESETS.items():
        assert GNMapConfig.from_json(cfg.to_json()) == cfg
        assert preset(name) is cfg
    default = PRESETS["default"]
    assert default.image_size_px == 288 and default.num_patches == 18 * 18
    n_params = sum(p.numel() for p in GNMapNet(default).parameters())
    assert n_params * 4 <= 20e6  # float32 model file <= 20 MB


@pytest.mark.parametrize(
    "changes",
    [
        {"patch_size_px": 6},
        {"image_size_px": 60},
        {"cnn_channels": (8, 16)},
        {"embed_dim": 30},
        {"mask_ratio": 1.0},
        {"class_weights": (1.0, 1.0)},
        {"batch_size": 0},
        {"encoder_depth": 0},
        {"stem_stride": 3},
        {"stem_stride": 4},  # the stem replaces two halvings: cnn_channels must lose a stage
        {"refine_depth": 3},
    ],
)
def test_invalid_configs_are_rejected(changes: dict[str, object]) -> None:
    with pytest.raises(ValueError):
        dataclasses.replace(TINY, **changes)


def test_config_from_json_rejects_unknown_fields_and_formats() -> None:
    data = TINY.to_dict()
    with pytest.raises(ValueError, match="unknown"):
        GNMapConfig.from_dict({**data, "bogus": 1})
    with pytest.raises(ValueError, match="format"):
        GNMapConfig.from_dict({**data, "format": "other/9"})
    with pytest.raises(KeyError, match="known"):
        preset("huge")


def test_flops_scale_with_tours() -> None:
    model = _model()
    one, four = count_flops(model, 1), count_flops(model, 4)
    assert one.total_flops > 0 and sum(one.by_module.values()) == one.total_flops
    assert four.by_module["tour_encoder"] == 4 * one.by_module["tour_encoder"]
    assert four.by_module["encoder_blocks"] == one.by_module["encoder_blocks"]
    assert count_flops(model, 2, batch_size=3).flops_per_tile == pytest.approx(count_flops(model, 2).flops_per_tile)
    with pytest.raises(ValueError):
        count_flops(model, 0)
