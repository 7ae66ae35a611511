"""Count the fusion network's FLOPs per tile (for the speed benchmark), with torch's FlopCounterMode.

``FlopCounterMode`` counts matrix products, convolutions and attention (2 FLOPs per
multiply-add); element-wise ops, norms and softmax are not counted (a few % here).
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
from torch.utils.flop_counter import FlopCounterMode

from models.gnmap_net import GNMapNet


@dataclass(frozen=True, slots=True)
class FlopReport:
    """FLOPs of one inference forward pass.

    Attributes:
        n_tours: T used for the count.
        batch_size: tiles in the counted batch.
        total_flops: FLOPs for the whole batch.
        by_module: FLOPs per top-level submodule of :class:`GNMapNet` (whole batch), and under
            ``"net"`` what the network's own methods compute outside them (the patch head's
            product in :meth:`GNMapNet.coarse_logits`, the tours' masked sum).
    """

    n_tours: int
    batch_size: int
    total_flops: int
    by_module: dict[str, int]

    @property
    def flops_per_tile(self) -> float:
        """FLOPs per tile (total / batch_size)."""
        return self.total_flops / self.batch_size

    @property
    def gflops_per_tile(self) -> float:
        return self.flops_per_tile / 1e9


def count_flops(model: GNMapNet, n_tours: int, batch_size: int = 1) -> FlopReport:
    """FLOPs of ``model(tours, tour_mask)`` (eval mode, no grad) for ``batch_size`` tiles of T tours.

    The count depends only on shapes, so the inputs are zeros on the model's device.
    """
    if n_tours < 1 or batch_size < 1:
        raise ValueError("n_tours and batch_size must be >= 1")
    cfg = model.config
    param = next(model.parameters())
    H = cfg.image_size_px
    tours = torch.zeros(batch_size, n_tours, cfg.in_channels, H, H, device=param.device, dtype=param.dtype)
    tour_mask = torch.ones(batch_size, n_tours, device=param.device, dtype=param.dtype)
    was_training = model.training
    model.eval()
    counter = FlopCounterMode(display=False, depth=3)
    try:
        with torch.no_grad(), counter:
            model(tours, tour_mask)
    finally:
        model.train(was_training)
    # Sum each top-level component at its shallowest tracked depth (a ModuleList itself is never
    # called, so ``encoder_blocks`` appears only as ``encoder_blocks.0``, ``encoder_blocks.1``...).
    shallowest: dict[str, int] = {}
    entries: list[tuple[str, int, int]] = []
    for name, ops in counter.get_flop_counts().items():
        parts = name.split(".")
        if len(parts) < 2:
            continue
        entries.append((parts[1], len(parts), int(sum(ops.values()))))
        shallowest[parts[1]] = min(shallowest.get(parts[1], len(parts)), len(parts))
    by_module: dict[str, int] = {}
    for key, depth, flops in entries:
        if depth == shallowest[key]:
            by_module[key] = by_module.get(key, 0) + flops
    total = int(counter.get_total_flops())
    by_module["net"] = total - sum(by_module.values())
    return FlopReport(n_tours, batch_size, total, by_module)
