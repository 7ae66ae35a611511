"""GNMap: fuse many tours' tile rasters into one per-pixel class map (Fan et al., arXiv 2409.03445).

Shapes: B tiles, T tours per tile, C_in = 4 tour channels (ped_crossing, divider, boundary,
footprint), H = W = ``image_size_px`` raster pixels (tile + halo), p = ``patch_size_px``,
h = w = H / p patches per edge, N = h * w tokens, D = ``embed_dim``, C = 4 classes
(background, ped_crossing, divider, boundary). Tokens are in row-major patch order.

Two paths share one transformer autoencoder (``embed_norm``, ``encoder_blocks``,
``decoder_embed``, ``decoder_blocks``):

* pretraining (MAE): GT rasters (B, 3, H, W) -> ``embed_ground_truth`` (the visible patches as
  a clean tour through the shared CNN, or the paper's ``gt_embed`` of the single-channel image;
  ``config.pretrain_input``) -> ``random_masking`` -> ``forward_encoder`` (visible tokens)
  -> ``forward_decoder`` (mask tokens restored) -> ``pretrain_head`` -> ``forward_loss`` (MSE on
  the masked patches of the single-channel image, element pixels 1);
* finetuning / inference: tours (B, T, 4, H, W) + tour_mask (B, T) -> ``forward_tours`` (shared
  CNN per tour, order-invariant masked mean+max pooling over T) -> ``forward_encoder`` (all
  tokens) -> ``forward_decoder`` -> ``forward_segmentation`` (patch head + full-resolution
  refinement) -> logits (B, C, H, W).

Every transformer block is the paper's post-LN block: ``U' = MSA(U) + U; U = LN(MLP(U') + U')``.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from typing import Any, NamedTuple

import torch
import torch.nn.functional as F  # noqa: N812 (the PyTorch idiom)
from torch import Tensor, nn

from models.config import GNMapConfig

#: State-dict prefixes of the shared autoencoder, copied by
#: :meth:`GNMapNet.initialize_from_pretrained`. Positional embeddings are fixed sin-cos buffers
#: computed from the config, identical in both phases, so they need no copying.
SHARED_PREFIXES: tuple[str, ...] = ("embed_norm.", "encoder_blocks.", "decoder_embed.", "decoder_blocks.")
#: Also copied when pretraining fed the ground truth through the tour path (``"tour_encoder"``).
TOUR_PATH_PREFIXES: tuple[str, ...] = ("tour_encoder.", "tour_fusion.")


def pretrained_prefixes(config: GNMapConfig) -> tuple[str, ...]:
    """State-dict prefixes that pretraining trains and finetuning starts from."""
    return SHARED_PREFIXES + (TOUR_PATH_PREFIXES if config.pretrain_input == "tour_encoder" else ())


# ----------------------------------------------------------------------------- patch helpers


def patchify(imgs: Tensor, p: int) -> Tensor:
    """(B, C, H, W) -> (B, N, p*p*C) patches, row-major over the patch grid, (p, p, C) inside."""
    B, C, H, W = imgs.shape
    h, w = H // p, W // p
    x = imgs.reshape(B, C, h, p, w, p)
    x = x.permute(0, 2, 4, 3, 5, 1)  # (B, h, w, p, p, C)
    return x.reshape(B, h * w, p * p * C)


def unpatchify(x: Tensor, p: int, h: int, w: int) -> Tensor:
    """(B, N = h*w, p*p*C) -> (B, C, h*p, w*p); inverse of :func:`patchify`."""
    B = x.shape[0]
    C = x.shape[2] // (p * p)
    x = x.reshape(B, h, w, p, p, C)
    x = x.permute(0, 5, 1, 3, 2, 4)  # (B, C, h, p, w, p)
    return x.reshape(B, C, h * p, w * p)


def random_masking(x: Tensor, mask_ratio: float, noise: Tensor | None = None) -> tuple[Tensor, Tensor, Tensor]:
    """Per-sample uniform masking without replacement, by argsort of uniform noise (as in MAE).

    Args:
        x: (B, N, D) tokens.
        mask_ratio: fraction of tokens to hide; ``max(1, int(N * (1 - mask_ratio)))`` are kept.
        noise: (B, N) uniform noise deciding the mask (small = kept); drawn when ``None``. The
            same noise always gives the same mask (see :func:`mask_from_noise`).

    Returns:
        x_kept: (B, N_keep, D) the visible tokens (in shuffled order).
        mask: (B, N) float, 0 = kept, 1 = masked, in the original token order.
        ids_restore: (B, N) int64, the permutation that un-shuffles [kept, masked] to token order.
    """
    B, N, D = x.shape
    len_keep = max(1, int(N * (1.0 - mask_ratio)))
    if noise is None:
        noise = torch.rand(B, N, device=x.device)  # (B, N) in [0, 1)
    ids_shuffle = torch.argsort(noise, dim=1)  # ascending: small noise is kept
    ids_restore = torch.argsort(ids_shuffle, dim=1)
    ids_keep = ids_shuffle[:, :len_keep]  # (B, N_keep)
    x_kept = torch.gather(x, 1, ids_keep.unsqueeze(-1).expand(-1, -1, D))
    mask = torch.ones(B, N, device=x.device)
    mask[:, :len_keep] = 0.0
    mask = torch.gather(mask, 1, ids_restore)  # (B, N) in token order
    return x_kept, mask, ids_restore


def mask_from_noise(noise: Tensor, mask_ratio: float) -> Tensor:
    """(B, N) noise -> (B, N) float mask, 1 = masked: the mask :func:`random_masking` makes from it."""
    N = noise.shape[1]
    len_keep = max(1, int(N * (1.0 - mask_ratio)))
    ranks = torch.argsort(torch.argsort(noise, dim=1), dim=1)  # (B, N) rank of each token's noise
    return (ranks >= len_keep).to(noise.dtype)


def sincos_pos_embed_2d(embed_dim: int, grid_size: int) -> Tensor:
    """(1, grid_size**2, embed_dim) fixed 2-D sin-cos embedding (MAE's), row-major patch order.

    Half of the channels encode the row, half the column; each half is [sin, cos] over
    ``embed_dim / 4`` geometric frequencies.
    """
    quarter = embed_dim // 4
    omega = 1.0 / 10000 ** (torch.arange(quarter, dtype=torch.float64) / quarter)  # (D/4,)
    coords = torch.arange(grid_size, dtype=torch.float64)
    rows, cols = torch.meshgrid(coords, coords, indexing="ij")  # (h, w) each

    def encode(pos: Tensor) -> Tensor:  # (N,) -> (N, D/2)
        angles = pos.reshape(-1, 1) * omega.reshape(1, -1)
        return torch.cat([torch.sin(angles), torch.cos(angles)], dim=1)

    emb = torch.cat([encode(rows), encode(cols)], dim=1)  # (N, D)
    return emb.float().unsqueeze(0)


def check_weights(found: Mapping[str, Any], expected: Mapping[str, Tensor], keys: Sequence[str], source: str) -> None:
    """Raise ``ValueError`` when one of ``keys`` is missing from ``found`` or has another shape
    than in ``expected`` (a different architecture), so a partial copy cannot leave random weights.
    ``found`` holds tensors or arrays (anything with a ``shape``); ``source`` names it in the message."""
    missing = [k for k in keys if k not in found]
    if missing:
        raise ValueError(f"{source} lacks {len(missing)} weights, e.g. {missing[:3]}")
    wrong = [k for k in keys if tuple(found[k].shape) != tuple(expected[k].shape)]
    if wrong:
        raise ValueError(f"{source} has other shapes for {wrong[:3]} (a different config?)")


# ----------------------------------------------------------------------------- building blocks


class Attention(nn.Module):
    """Multi-head self-attention over (B, L, D) via ``scaled_dot_product_attention``."""

    def __init__(self, dim: int, num_heads: int, dropout: float) -> None:
        super().__init__()
        self.num_heads = num_heads
        self.qkv = nn.Linear(dim, 3 * dim)
        self.proj = nn.Linear(dim, dim)
        self.dropout = dropout
        self.resid_dropout = nn.Dropout(dropout)

    def forward(self, x: Tensor) -> Tensor:
        """(B, L, D) -> (B, L, D)."""
        B, L, D = x.shape
        qkv = self.qkv(x).reshape(B, L, 3, self.num_heads, D // self.num_heads)
        q, k, v = qkv.permute(2, 0, 3, 1, 4).unbind(0)  # each (B, heads, L, D / heads)
        y = F.scaled_dot_product_attention(q, k, v, dropout_p=self.dropout if self.training else 0.0)
        y = y.transpose(1, 2).reshape(B, L, D)
        return self.resid_dropout(self.proj(y))


class Mlp(nn.Module):
    """Linear -> GELU -> Linear over the last axis (B, L, D) -> (B, L, D)."""

    def __init__(self, dim: int, hidden: int, dropout: float) -> None:
        super().__init__()
        self.fc1 = nn.Linear(dim, hidden)
        self.fc2 = nn.Linear(hidden, dim)
        self.dropout = nn.Dropout(dropout)

    def forward(self, x: Tensor) -> Tensor:
        return self.dropout(self.fc2(F.gelu(self.fc1(x))))


class PostLNBlock(nn.Module):
    """The paper's block, exactly: ``U' = MSA(U) + U;  U = LN(MLP(U') + U')`` on (B, L, D)."""

    def __init__(self, dim: int, num_heads: int, mlp_ratio: float, dropout: float) -> None:
        super().__init__()
        self.attn = Attention(dim, num_heads, dropout)
        self.mlp = Mlp(dim, round(dim * mlp_ratio), dropout)
        self.norm = nn.LayerNorm(dim)

    def forward(self, u: Tensor) -> Tensor:
        u = self.attn(u) + u  # U' = MSA(U) + U
        return self.norm(self.mlp(u) + u)  # U = LN(MLP(U') + U')


class TourEncoder(nn.Module):
    """Shared CNN applied to every tour: (B*T, C_in, H, W) -> (B*T, N, D) patch features.

    A stem conv at ``stem_stride``, then stride-2 3x3 convs (each followed by GELU), bring H down
    to h = H / p; a 1x1 conv projects to D. A 3x3 kernel at stride 2 overlaps its neighbours and
    the 4x4 stem at stride 4 tiles the image, so no 1-px line falls between samples.
    """

    def __init__(self, in_channels: int, channels: tuple[int, ...], embed_dim: int, stem_stride: int = 2) -> None:
        super().__init__()
        layers: list[nn.Module] = []
        c = in_channels
        for i, c_out in enumerate(channels):
            if i == 0 and stem_stride == 4:
                conv = nn.Conv2d(c, c_out, kernel_size=4, stride=4)
            else:
                conv = nn.Conv2d(c, c_out, kernel_size=3, stride=2, padding=1)
            layers += [conv, nn.GELU()]
            c = c_out
        self.stages = nn.Sequential(*layers)
        self.proj = nn.Conv2d(c, embed_dim, kernel_size=1)

    def forward(self, x: Tensor) -> Tensor:
        x = self.proj(self.stages(x))  # (B*T, D, h, w)
        return x.flatten(2).transpose(1, 2)  # (B*T, N, D)


class TourFusion(nn.Module):
    """Order- and padding-invariant pooling over tours: [masked mean, masked max] -> Linear -> LN.

    A tile with no real tour (all-zero mask row) pools to zeros instead of NaN / -inf.
    """

    def __init__(self, dim: int) -> None:
        super().__init__()
        self.proj = nn.Linear(2 * dim, dim)
        self.norm = nn.LayerNorm(dim)

    def forward(self, feats: Tensor, tour_mask: Tensor) -> Tensor:
        """feats (B, T, N, D), tour_mask (B, T) in {0, 1} -> (B, N, D)."""
        m = tour_mask.to(feats.dtype)[:, :, None, None]  # (B, T, 1, 1)
        count = m.sum(dim=1)  # (B, 1, 1)
        mean = (feats * m).sum(dim=1) / count.clamp_min(1.0)  # (B, N, D)
        lowest = torch.finfo(feats.dtype).min
        peak = torch.where(m > 0, feats, torch.full_like(feats, lowest)).amax(dim=1)  # (B, N, D)
        peak = torch.where(count > 0, peak, torch.zeros_like(peak))
        return self.norm(self.proj(torch.cat([mean, peak], dim=-1)))


#: Initial slope of the consensus prior: support 1 -> +4 logits, support 0 -> -4 (see Refiner).
PRIOR_SCALE_INIT = 8.0


def summarize_tours(tours: Tensor, tour_mask: Tensor) -> Tensor:
    """Full-resolution, order-invariant summary of the tour rasters for the refinement convs.

    Args:
        tours: (B, T, 4, H, W) {0, 1}; channels ped_crossing, divider, boundary, footprint.
        tour_mask: (B, T), 1 = real tour.

    Returns:
        (B, 7, H, W): masked mean over tours of the 4 channels (fraction of tours that drew the
        pixel / sensed it), then per category the fraction of *sensing* tours that drew it, in [0, 1].
    """
    m = tour_mask.to(tours.dtype)  # (B, T)
    # The masked sum over T as one contraction: ONNX Runtime runs it as one kernel, a few per cent
    # faster than a Mul and a ReduceSum over a middle axis of the largest tensor (docs/model.md).
    total = torch.einsum("bt,btchw->bchw", m, tours)  # (B, 4, H, W)
    count = m.sum(dim=1).clamp_min(1.0)[:, None, None, None]  # (B, 1, 1, 1)
    mean = total / count
    support = (total[:, :3] / total[:, 3:4].clamp_min(1.0)).clamp(0.0, 1.0)  # (B, 3, H, W)
    return torch.cat([mean, support], dim=1)


class Refiner(nn.Module):
    """Residual full-resolution refinement: [coarse logits (C), tour summary (7)] -> logits (C).

    ``logits = coarse + prior + out(conv(conv([coarse, summary])))`` (one conv with ``depth`` 1),
    where ``prior`` is the per-pixel consensus of the tours as a logit: for each element class c, ``scale_c *
    (support_c - 0.5) + bias_c`` (support = fraction of sensing tours that drew c; background 0).
    The learnable scale starts at :data:`PRIOR_SCALE_INIT`, so an untrained network already votes
    like the classic per-pixel fusion, and training learns the *corrections* (completion of what
    few tours saw, ghost removal by context, class confusion) instead of re-deriving the vote.
    The 1x1 output conv is zero-initialised; thin (3 px) lines get their edges from the
    full-resolution tour rasters.
    """

    def __init__(self, num_classes: int, channels: int, summary_channels: int = 7, depth: int = 2) -> None:
        super().__init__()
        self.conv1 = nn.Conv2d(num_classes + summary_channels, channels, kernel_size=3, padding=1)
        self.conv2 = nn.Conv2d(channels, channels, kernel_size=3, padding=1) if depth == 2 else None
        self.out = nn.Conv2d(channels, num_classes, kernel_size=1)
        nn.init.zeros_(self.out.weight)
        nn.init.zeros_(self.out.bias)
        n_elem = num_classes - 1
        self.prior_scale = nn.Parameter(torch.full((1, n_elem, 1, 1), PRIOR_SCALE_INIT))
        self.prior_bias = nn.Parameter(torch.zeros(1, n_elem, 1, 1))

    def forward(self, coarse: Tensor, summary: Tensor) -> Tensor:
        """coarse (B, C, H, W), summary (B, 7, H, W) -> (B, C, H, W) logits."""
        support = summary[:, 4:]  # (B, C-1, H, W) per-class fraction of sensing tours
        prior = self.prior_scale * (support - 0.5) + self.prior_bias
        prior = torch.cat([torch.zeros_like(prior[:, :1]), prior], dim=1)  # background logit 0
        x = F.gelu(self.conv1(torch.cat([coarse, summary], dim=1)))
        if self.conv2 is not None:
            x = F.gelu(self.conv2(x))
        return coarse + prior + self.out(x)


class PretrainOutput(NamedTuple):
    """Result of :meth:`GNMapNet.forward_pretrain`."""

    loss: Tensor  #: scalar, weighted MSE over masked patches (the training loss)
    loss_all: Tensor  #: scalar, weighted MSE over all patches (reported only)
    loss_blank: Tensor  #: scalar, ``loss`` of an all-background prediction (reported only)
    pred: Tensor  #: (B, N, p*p) predicted pixels per patch
    mask: Tensor  #: (B, N) 1 = masked


# ----------------------------------------------------------------------------- the network


class GNMapNet(nn.Module):
    """The GNMap fusion network; see the module docstring for the two paths and all shapes."""

    def __init__(self, config: GNMapConfig) -> None:
        super().__init__()
        self.config = config
        p, D = config.patch_size_px, config.embed_dim
        # --- pretraining-only parts
        if config.pretrain_input == "patch_embed":
            self.gt_embed = nn.Linear(p * p, D)  # patchified 1-channel GT image -> tokens
        self.mask_token = nn.Parameter(torch.zeros(1, 1, D))
        self.pretrain_head = nn.Linear(D, p * p)  # tokens -> p*p pixels
        # --- finetuning-only parts
        self.tour_encoder = TourEncoder(config.in_channels, config.cnn_channels, D, config.stem_stride)
        self.tour_fusion = TourFusion(D)
        self.seg_head = nn.Linear(D, p * p * config.num_classes)  # tokens -> p*p*C logits
        if config.consensus_refiner:
            self.refiner = Refiner(config.num_classes, config.refine_channels, depth=config.refine_depth)
        # --- the shared autoencoder
        pos = sincos_pos_embed_2d(D, config.grid_size)  # (1, N, D)
        self.register_buffer("pos_embed", pos, persistent=False)
        self.register_buffer("decoder_pos_embed", pos.clone(), persistent=False)
        self.embed_norm = nn.LayerNorm(D)  # BERT-style LN(tokens + pos) before post-LN blocks
        self.encoder_blocks = nn.ModuleList(
            [PostLNBlock(D, config.num_heads, config.mlp_ratio, config.dropout) for _ in range(config.encoder_depth)]
        )
        self.decoder_embed = nn.Linear(D, D)
        self.decoder_blocks = nn.ModuleList(
            [PostLNBlock(D, config.num_heads, config.mlp_ratio, config.dropout) for _ in range(config.decoder_depth)]
        )
        self.register_buffer("class_weights", torch.tensor(config.class_weights, dtype=torch.float32), persistent=False)
        self._init_weights()

    def _init_weights(self) -> None:
        """MAE-style: xavier-uniform linears, zero biases, unit LayerNorms, N(0, 0.02) mask token."""
        nn.init.normal_(self.mask_token, std=0.02)
        for m in self.modules():
            if isinstance(m, nn.Linear):
                nn.init.xavier_uniform_(m.weight)
                nn.init.zeros_(m.bias)
            elif isinstance(m, nn.LayerNorm):
                nn.init.ones_(m.weight)
                nn.init.zeros_(m.bias)

    # ------------------------------------------------------------------ shared autoencoder

    def forward_encoder(self, x: Tensor) -> Tensor:
        """(B, L, D) normalised tokens (all N, or the N_keep visible ones) -> (B, L, D) latent."""
        for block in self.encoder_blocks:
            x = block(x)
        return x

    def forward_decoder(self, latent: Tensor, ids_restore: Tensor | None = None) -> Tensor:
        """(B, L, D) latent -> (B, N, D) decoded tokens.

        With ``ids_restore`` (B, N) (pretraining), L = N_keep and mask tokens fill the N - N_keep
        hidden positions before un-shuffling to token order; without it (finetuning) L = N.
        """
        x = self.decoder_embed(latent)  # (B, L, D)
        if ids_restore is not None:
            B, L, D = x.shape
            mask_tokens = self.mask_token.expand(B, ids_restore.shape[1] - L, D)
            x = torch.cat([x, mask_tokens], dim=1)  # (B, N, D) in shuffled order
            x = torch.gather(x, 1, ids_restore.unsqueeze(-1).expand(-1, -1, D))  # token order
        x = x + self.decoder_pos_embed
        for block in self.decoder_blocks:
            x = block(x)
        return x

    # ------------------------------------------------------------------ pretraining path

    def forward_loss(self, imgs: Tensor, pred: Tensor, mask: Tensor) -> tuple[Tensor, Tensor, Tensor]:
        """Pixel-weighted MSE between predicted and true pixels: (masked patches, all patches,
        masked patches for an all-zero prediction).

        imgs (B, 1, H, W) in [0, 1]; pred (B, N, p*p); mask (B, N) with 1 = masked. Each pixel
        weighs ``1 + (pretrain_element_weight - 1) * target``, and the sums are divided by the
        summed weights: a weighted mean of squared errors (in [0, 1] for predictions in [0, 1]).
        """
        target = patchify(imgs, self.config.patch_size_px)  # (B, N, p*p)
        weight = 1.0 + (self.config.pretrain_element_weight - 1.0) * target  # (B, N, p*p)

        def weighted(err: Tensor, patches: Tensor) -> Tensor:  # err (B, N, p*p), patches (B, N)
            w = weight * patches[:, :, None]
            return (w * err).sum() / w.sum().clamp_min(1e-12)

        err = (pred - target) ** 2
        return weighted(err, mask), weighted(err, torch.ones_like(mask)), weighted(target**2, mask)

    def embed_ground_truth(self, gt: Tensor, mask: Tensor) -> Tensor:
        """GT rasters (B, 3, H, W) {0, 1} and the patch mask (B, N), 1 = masked -> tokens (B, N, D).

        ``"tour_encoder"``: the masked patches are blanked (all four channels 0, i.e. not sensed)
        before the shared CNN, so no visible token sees a hidden patch through the CNN's receptive
        field; the visible ones carry the categories and footprint 1, like a perfect tour.
        ``"patch_embed"``: ``gt_embed`` of the single-channel image's patches (masking happens on
        the tokens only, as in MAE).
        """
        p, g = self.config.patch_size_px, self.config.grid_size
        if self.config.pretrain_input == "patch_embed":
            return self.gt_embed(patchify(gt.amax(dim=1, keepdim=True), p))
        visible = (1.0 - mask)[:, :, None].expand(-1, -1, p * p)  # (B, N, p*p)
        visible_px = unpatchify(visible, p, g, g)  # (B, 1, H, W)
        tour = torch.cat([gt * visible_px, visible_px], dim=1)  # (B, 4, H, W)
        return self.forward_tours(tour[:, None], torch.ones_like(mask[:, :1]))  # (B, N, D)

    def forward_pretrain(self, gt: Tensor, mask_ratio: float | None = None) -> PretrainOutput:
        """MAE pretraining step on ground-truth rasters (B, 3, H, W) {0, 1}, one channel per
        category; the reconstruction target is the single-channel image (element pixels 1)."""
        ratio = self.config.mask_ratio if mask_ratio is None else mask_ratio
        B, N = gt.shape[0], self.config.num_patches
        noise = torch.rand(B, N, device=gt.device, dtype=gt.dtype)  # (B, N): decides the mask
        x = self.embed_ground_truth(gt, mask_from_noise(noise, ratio))  # (B, N, D)
        x = self.embed_norm(x + self.pos_embed)
        x, mask, ids_restore = random_masking(x, ratio, noise)  # (B, N_keep, D)
        imgs = gt.amax(dim=1, keepdim=True)  # (B, 1, H, W) target
        latent = self.forward_encoder(x)  # (B, N_keep, D)
        decoded = self.forward_decoder(latent, ids_restore)  # (B, N, D)
        pred = self.pretrain_head(decoded)  # (B, N, p*p)
        loss, loss_all, loss_blank = self.forward_loss(imgs, pred, mask)
        return PretrainOutput(loss, loss_all, loss_blank, pred, mask)

    # ------------------------------------------------------------------ finetuning path

    def forward_tours(self, tours: Tensor, tour_mask: Tensor) -> Tensor:
        """tours (B, T, C_in, H, W), tour_mask (B, T) -> fused tokens (B, N, D)."""
        B, T, C_in, H, W = tours.shape
        feats = self.tour_encoder(tours.reshape(B * T, C_in, H, W))  # (B*T, N, D)
        feats = feats.reshape(B, T, feats.shape[1], feats.shape[2])  # (B, T, N, D)
        return self.tour_fusion(feats, tour_mask)

    def forward_segmentation(self, decoded: Tensor, tours: Tensor, tour_mask: Tensor) -> Tensor:
        """decoded (B, N, D) -> per-pixel logits (B, C, H, W): patch head, unpatchify, refine
        (the refinement only with ``config.consensus_refiner``)."""
        coarse = self.coarse_logits(decoded)  # (B, C, H, W)
        if not self.config.consensus_refiner:  # the paper's output path (an ablation)
            return coarse
        return self.refiner(coarse, summarize_tours(tours, tour_mask))

    def coarse_logits(self, decoded: Tensor) -> Tensor:
        """decoded (B, N, D) -> patch-wise logits (B, C, H, W): ``unpatchify(seg_head(decoded))``.

        ``seg_head`` lays each token's outputs out as (p, p, C). Its rows are reordered to (C, p, p)
        before the product, so that placing the pixels moves runs of p contiguous values instead
        of gathering every C-th one: the same numbers, and ONNX Runtime's transpose of the largest
        token tensor gets cheaper (docs/model.md, "Inference graph").
        """
        p, g, C = self.config.patch_size_px, self.config.grid_size, self.config.num_classes
        D = decoded.shape[2]
        weight = self.seg_head.weight.view(p, p, C, D).permute(2, 0, 1, 3).reshape(C * p * p, D)
        bias = self.seg_head.bias.view(p, p, C).permute(2, 0, 1).reshape(C * p * p)
        x = F.linear(decoded, weight, bias)  # (B, N, C*p*p), (C, p, p) inside
        B = x.shape[0]
        x = x.reshape(B, g, g, C, p, p).permute(0, 3, 1, 4, 2, 5)  # (B, C, h, p, w, p)
        return x.reshape(B, C, g * p, g * p)

    def forward(self, tours: Tensor, tour_mask: Tensor) -> Tensor:
        """tours (B, T, 4, H, W) float {0, 1}, tour_mask (B, T) -> logits (B, C, H, W)."""
        tokens = self.forward_tours(tours, tour_mask)  # (B, N, D)
        x = self.embed_norm(tokens + self.pos_embed)
        latent = self.forward_encoder(x)  # (B, N, D)
        decoded = self.forward_decoder(latent)  # (B, N, D)
        return self.forward_segmentation(decoded, tours, tour_mask)

    def forward_seg_loss(self, logits: Tensor, target: Tensor) -> Tensor:
        """Class-weighted cross-entropy: logits (B, C, H, W), target (B, H, W) int64 (-100 ignored)."""
        return F.cross_entropy(logits, target, weight=self.class_weights, ignore_index=-100)

    def predict_proba(self, tours: Tensor, tour_mask: Tensor) -> Tensor:
        """Softmax of :meth:`forward` over the class axis: (B, C, H, W), sums to 1."""
        return torch.softmax(self(tours, tour_mask), dim=1)

    # ------------------------------------------------------------------ pretrained weights

    def initialize_from_pretrained(self, state: Mapping[str, Tensor]) -> list[str]:
        """Copy what pretraining trained (:func:`pretrained_prefixes`: the shared autoencoder, and
        with ``"tour_encoder"`` the shared CNN and tour fusion) from a pretraining state dict.

        Returns the copied keys. Raises ``ValueError`` when a shared key is missing or has another
        shape (a different architecture), so a wrong file cannot silently leave random weights.
        """
        own = self.state_dict()
        keys = [k for k in own if k.startswith(pretrained_prefixes(self.config))]
        check_weights(state, own, keys, "pretrained state")
        with torch.no_grad():
            for k in keys:
                own[k].copy_(state[k])
        return keys
