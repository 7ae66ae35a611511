"""The one GNMap model/training configuration, saved with every checkpoint and in the ONNX metadata.

This module imports no torch: the production side (ONNX Runtime) may read a config too.
Sizes are in pixels of the tile raster (``_px``); the raster is the tile plus its halo
(:attr:`pipeline.core.tiles.TileGrid.raster_size_px`, 256 + 2 * 16 = 288 px at 0.2 m/px by default).
"""

from __future__ import annotations

import dataclasses
import json
import math
from dataclasses import dataclass, field
from typing import Any

CONFIG_FORMAT = "gnmap-config/1"
#: Values of :attr:`GNMapConfig.pretrain_input`.
PRETRAIN_INPUTS: tuple[str, ...] = ("tour_encoder", "patch_embed")


@dataclass(frozen=True, slots=True)
class GNMapConfig:
    """Architecture and training hyper-parameters of the GNMap fusion network.

    Class weighting (``class_weights``, cross-entropy over (background, ped_crossing, divider,
    boundary)): background covers ~90-95 % of a tile's pixels and a 3 px divider ~1 %, so an
    unweighted loss learns "all background" first and then thins lines. The default fixed weights
    down-weight background to 0.2 and keep the element classes at 1.0, roughly the square root of
    the inverse frequency ratio; :func:`models.train.median_frequency_weights` computes the
    median-frequency alternative from class pixel counts of a training set.
    """

    # --- geometry of the input/output rasters ---
    #: Edge of the square input/output raster in pixels (tile + halo on both sides).
    image_size_px: int = 288
    #: Edge of one transformer patch (token) in pixels; a power of two dividing ``image_size_px``.
    patch_size_px: int = 16
    #: Channels per tour raster: ped_crossing, divider, boundary, footprint.
    in_channels: int = 4
    #: Output classes: background, ped_crossing, divider, boundary.
    num_classes: int = 4

    # --- transformer autoencoder (shared by pretraining and finetuning) ---
    #: Token width D; divisible by ``num_heads`` and by 4 (2-D sin-cos positional embedding).
    embed_dim: int = 128
    #: M, number of post-LN blocks in the encoder.
    encoder_depth: int = 4
    #: N, number of post-LN blocks in the decoder.
    decoder_depth: int = 2
    #: Attention heads per block.
    num_heads: int = 4
    #: Hidden width of each block's MLP as a multiple of D.
    mlp_ratio: float = 4.0
    #: Dropout on attention weights and on the residual branches (0 = off).
    dropout: float = 0.0

    # --- convolutional parts ---
    #: Output channels of the tour encoder's stages: the stem, then one stride-2 3x3 conv per
    #: further halving, so its length is 1 + log2(patch_size_px / stem_stride). A 1x1 conv then
    #: projects to D.
    cnn_channels: tuple[int, ...] = (16, 32, 64, 96)
    #: Stride of the tour encoder's first conv (the stem). 2: a 3x3 conv at stride 2, like every
    #: later stage. 4: a 4x4 conv at stride 4 in place of the first two halvings; kernel = stride,
    #: so every pixel lies in exactly one window and no line falls between samples, and the
    #: largest activation of the network shrinks 4x (a leaner full-resolution path, for speed).
    stem_stride: int = 2
    #: Width of the full-resolution 3x3 refinement convs after the patch-wise segmentation head.
    refine_channels: int = 16
    #: Number of those 3x3 convs (1 or 2), each followed by GELU, before the 1x1 output conv.
    refine_depth: int = 2
    #: The full-resolution output path: the consensus prior of the tours plus the refinement convs
    #: (:class:`models.gnmap_net.Refiner`). ``False`` is the paper's output, the patch-wise
    #: linear head alone: an ablation, to see what the transformer (and its pretraining) does
    #: when nothing else carries the tours' own evidence to the output.
    consensus_refiner: bool = True

    # --- losses ---
    #: Fraction of ground-truth patches hidden from the encoder in MAE pretraining.
    mask_ratio: float = 0.75
    #: How pretraining turns a ground-truth tile into tokens. ``"tour_encoder"``: the GT drawn as
    #: a clean tour (category channels, footprint 1 on the visible patches, everything zero on
    #: the masked ones) through the shared CNN and the tour fusion, which are then pretrained
    #: with the autoencoder and also initialise finetuning. ``"patch_embed"``: the paper's
    #: linear embedding of the single-channel GT patches, used in pretraining only.
    pretrain_input: str = "tour_encoder"
    #: Weight of element pixels (target 1) against background pixels (weight 1) in the
    #: pretraining MSE. Elements cover ~3-5 % of a tile, so with an unweighted MSE the
    #: all-background image already scores ~0.03 and the autoencoder learns to draw nothing.
    pretrain_element_weight: float = 10.0
    #: Cross-entropy weight per class (background, ped_crossing, divider, boundary); see above.
    class_weights: tuple[float, ...] = (0.2, 1.0, 1.0, 1.0)
    #: Most tours per tile the training batches carry (the model itself accepts any T >= 1).
    max_tours: int = 8

    # --- training ---
    #: Tiles per optimisation step (pretraining and finetuning).
    batch_size: int = 4
    #: Optimiser steps of MAE pretraining on ground-truth tiles.
    pretrain_steps: int = 4000
    #: Optimiser steps of segmentation finetuning on tour stacks.
    finetune_steps: int = 2000
    #: Peak AdamW learning rate (after warmup), both phases.
    lr: float = 1e-3
    #: AdamW decoupled weight decay (not applied to biases, norms, embeddings).
    weight_decay: float = 0.05
    #: Finetuning data. 0: fresh simulated tours every step (unlimited data, the default).
    #: N > 0: a fixed set of N batches (N * batch_size tiles) cycled under random square
    #: symmetries, a stand-in for a small set of real tours with ground truth (the paper's
    #: setting, in which pretraining is meant to pay off). The validation set is unchanged.
    finetune_pool_batches: int = 0
    #: Learning-rate multiplier, in finetuning, for the parts initialised from pretraining
    #: (1 = the same rate as the fresh parts; < 1 keeps more of what pretraining learned).
    pretrained_lr_scale: float = 1.0
    #: Linear warmup steps before the cosine decay to 0, per phase.
    warmup_steps: int = 100
    #: Gradient clipping threshold on the global L2 norm.
    grad_clip_norm: float = 1.0
    #: Write a checkpoint every this many steps (and always after the last step).
    checkpoint_every: int = 200
    #: Evaluate on the validation batches every this many finetuning steps (and after the last).
    val_every: int = 200
    #: Seed for torch (parameter init, masking noise, dropout).
    seed: int = 0

    #: Training noise: ``randomized`` (every error knob times a log-uniform factor in
    #: [1/2, 2], :meth:`pipeline.sim.config.SimulatorConfig.randomized`; the shipped models) or
    #: ``families`` (every noise family of :mod:`pipeline.sim.families` drawn wide).
    training_noise: str = "randomized"
    #: With ``training_noise = "families"``: the family left out of training ("" for none), the
    #: protocol of the held-out-family benchmark (``gnmap bench families``).
    held_out_family: str = ""

    #: Free-form label of the preset this config came from (informational).
    preset: str = field(default="custom")

    def __post_init__(self) -> None:
        from pipeline.sim.families import FAMILIES

        if self.training_noise not in ("randomized", "families"):
            raise ValueError(f"training_noise must be 'randomized' or 'families', got {self.training_noise!r}")
        if self.held_out_family and (self.training_noise != "families" or self.held_out_family not in FAMILIES):
            raise ValueError(f"held_out_family needs training_noise 'families' and one of {', '.join(FAMILIES)}")
        p = self.patch_size_px
        if p < 2 or p & (p - 1):
            raise ValueError(f"patch_size_px must be a power of two >= 2, got {p}")
        if self.image_size_px <= 0 or self.image_size_px % p:
            raise ValueError(f"image_size_px {self.image_size_px} must be a positive multiple of patch {p}")
        if self.stem_stride not in (2, 4) or self.stem_stride > p:
            raise ValueError(f"stem_stride must be 2 or 4 (and at most patch {p}), got {self.stem_stride}")
        stages = 1 + int(math.log2(p // self.stem_stride))
        if len(self.cnn_channels) != stages:
            raise ValueError(
                f"cnn_channels needs 1 + log2({p} / {self.stem_stride}) = {stages} stages, got {len(self.cnn_channels)}"
            )
        if self.refine_depth not in (1, 2):
            raise ValueError(f"refine_depth must be 1 or 2, got {self.refine_depth}")
        if self.embed_dim % self.num_heads or self.embed_dim % 4:
            raise ValueError(f"embed_dim {self.embed_dim} must be divisible by num_heads and by 4")
        if not 0.0 <= self.mask_ratio < 1.0 or int(self.num_patches * (1.0 - self.mask_ratio)) < 1:
            raise ValueError(f"mask_ratio {self.mask_ratio} must keep at least one of {self.num_patches} patches")
        if self.pretrain_input not in PRETRAIN_INPUTS:
            raise ValueError(f"pretrain_input must be one of {PRETRAIN_INPUTS}, got {self.pretrain_input!r}")
        if self.pretrained_lr_scale <= 0.0:
            raise ValueError("pretrained_lr_scale must be > 0")
        if self.pretrain_element_weight < 1.0:
            raise ValueError("pretrain_element_weight must be >= 1")
        if len(self.class_weights) != self.num_classes or min(self.class_weights) < 0:
            raise ValueError(f"class_weights needs {self.num_classes} non-negative entries")
        if self.encoder_depth < 1 or self.decoder_depth < 1:
            raise ValueError("encoder_depth and decoder_depth must be >= 1")
        positive = ("batch_size", "max_tours", "checkpoint_every", "val_every", "in_channels", "num_classes")
        for name in positive:
            if getattr(self, name) < 1:
                raise ValueError(f"{name} must be >= 1")
        if self.finetune_pool_batches < 0:
            raise ValueError("finetune_pool_batches must be >= 0")
        if self.pretrain_steps < 0 or self.finetune_steps < 0 or self.warmup_steps < 0:
            raise ValueError("step counts must be >= 0")
        if not 0.0 <= self.dropout < 1.0:
            raise ValueError("dropout must be in [0, 1)")

    @property
    def grid_size(self) -> int:
        """Patches per image edge (h = w = image_size_px / patch_size_px)."""
        return self.image_size_px // self.patch_size_px

    @property
    def num_patches(self) -> int:
        """Tokens per image, N = grid_size ** 2."""
        return self.grid_size**2

    def to_dict(self) -> dict[str, Any]:
        """Plain JSON-able dict (tuples as lists), with a ``format`` tag."""
        out: dict[str, Any] = {"format": CONFIG_FORMAT}
        for f in dataclasses.fields(self):
            value = getattr(self, f.name)
            out[f.name] = list(value) if isinstance(value, tuple) else value
        return out

    def to_json(self) -> str:
        """Deterministic JSON (sorted keys) of :meth:`to_dict`."""
        return json.dumps(self.to_dict(), sort_keys=True)

    @classmethod
    def from_dict(cls, data: dict[str, Any]) -> GNMapConfig:
        """Inverse of :meth:`to_dict`; unknown keys or a foreign ``format`` are rejected, missing
        ones take their defaults (the shipped model without pretraining, ``pretrain_steps`` 0, has
        no pretraining fields: they do not apply to it)."""
        data = dict(data)
        fmt = data.pop("format", CONFIG_FORMAT)
        if fmt != CONFIG_FORMAT:
            raise ValueError(f"unsupported config format {fmt!r}, expected {CONFIG_FORMAT!r}")
        names = {f.name for f in dataclasses.fields(cls)}
        unknown = set(data) - names
        if unknown:
            raise ValueError(f"unknown GNMapConfig fields: {sorted(unknown)}")
        for key in ("cnn_channels", "class_weights"):
            if key in data:
                data[key] = tuple(data[key])
        return cls(**data)

    @classmethod
    def from_json(cls, text: str) -> GNMapConfig:
        """Inverse of :meth:`to_json`."""
        return cls.from_dict(json.loads(text))


#: Named presets. ``tiny``: unit tests (64 px, trains in seconds). ``small``: quick full-size
#: experiments. ``default``: the shipped model, pretraining + finetuning in about an hour on 2 CPU
#: cores (see docs/model.md for the measured step times), ONNX file ~5 MB.
PRESETS: dict[str, GNMapConfig] = {
    "tiny": GNMapConfig(
        image_size_px=64,
        patch_size_px=8,
        embed_dim=32,
        encoder_depth=1,
        decoder_depth=1,
        num_heads=2,
        mlp_ratio=2.0,
        cnn_channels=(8, 16, 32),
        refine_channels=8,
        max_tours=4,
        batch_size=2,
        pretrain_steps=20,
        finetune_steps=20,
        lr=3e-3,
        warmup_steps=2,
        checkpoint_every=5,
        val_every=5,
        preset="tiny",
    ),
    "small": GNMapConfig(
        embed_dim=64,
        encoder_depth=2,
        decoder_depth=1,
        num_heads=4,
        cnn_channels=(8, 16, 32, 64),
        refine_channels=8,
        batch_size=4,
        pretrain_steps=500,
        finetune_steps=300,
        warmup_steps=20,
        checkpoint_every=50,
        val_every=50,
        preset="small",
    ),
    "default": GNMapConfig(preset="default"),
}


def model_name(preset_name: str, pretraining: bool = True) -> str:
    """File stem of a trained model: ``gnmap-<preset>``, ``-nopretrain`` for the ablation."""
    return f"gnmap-{preset_name}" + ("" if pretraining else "-nopretrain")


def preset(name: str) -> GNMapConfig:
    """A named preset; raises ``KeyError`` listing the known names."""
    try:
        return PRESETS[name]
    except KeyError:
        raise KeyError(f"unknown preset {name!r}; known: {sorted(PRESETS)}") from None
