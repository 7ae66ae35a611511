"""Plain PyTorch training loops: MAE pretraining on GT tiles, then segmentation finetuning on tours.

Batch sources. A phase does not take an iterator but a *restartable* batch source,
``batches_from(step) -> Iterator``, that yields the batches for steps ``step, step + 1, ...``
deterministically (e.g. seeded by ``(seed, step)``). After a kill the loop resumes from its latest
checkpoint at step k and asks ``batches_from(k)`` for the rest, so an interrupted run reaches the
same weights as an uninterrupted one.

* pretraining batches: ``gt`` (B, 3, H, W) float32 {0, 1} — the GT tile's raster per category
  (ped_crossing, divider, boundary), e.g. :func:`gt_rasters_from_classes` of the class map;
* finetuning batches: ``(tours (B, T, 4, H, W) float32 {0, 1}, tour_mask (B, T) float32,
  target (B, H, W) int64 class indices, -100 = ignore)``.

Checkpoints (``<ckpt_dir>/<phase>_step<k>.pt``, written atomically, the last
:data:`KEEP_CHECKPOINTS` kept) hold the model, optimizer, scheduler, step, torch RNG states and
the config JSON; a checkpoint made with another config is refused.
"""

from __future__ import annotations

import logging
import math
import os
import re
import statistics
import time
from collections.abc import Callable, Iterator, Mapping, Sequence
from pathlib import Path
from typing import Any, TypeVar

import torch
from torch import Tensor, nn

from models.config import GNMapConfig
from models.gnmap_net import GNMapNet, pretrained_prefixes
from pipeline.core.environment import cpu_threads
from pipeline.core.files import atomic_write

BatchT = TypeVar("BatchT")
#: A restartable, deterministic batch source: ``batches_from(step)`` yields batch ``step`` first.
BatchSource = Callable[[int], Iterator[BatchT]]
FinetuneBatch = tuple[Tensor, Tensor, Tensor]
#: Receives one record per log event: ``{"phase", "step", "loss", "lr", ...}``.
LogFn = Callable[[dict[str, Any]], None]

CHECKPOINT_FORMAT = "gnmap-ckpt/1"
KEEP_CHECKPOINTS = 2
LOG_EVERY = 10
_CKPT_RE = re.compile(r"^(?P<phase>[a-z]+)_step(?P<step>\d+)\.pt$")

_log = logging.getLogger(__name__)


# ----------------------------------------------------------------------------- small helpers


def resolve_device(device: str | torch.device | None = None) -> torch.device:
    """``cuda`` when available (and none was asked for), else ``cpu``."""
    if device is not None:
        return torch.device(device)
    return torch.device("cuda" if torch.cuda.is_available() else "cpu")


def configure_threads() -> int:
    """Use every CPU thread this process may run on (affinity / cgroup aware); returns the count."""
    n = cpu_threads()
    torch.set_num_threads(n)
    return n


def _default_log(record: dict[str, Any]) -> None:
    _log.info(" ".join(f"{k}={v:.5g}" if isinstance(v, float) else f"{k}={v}" for k, v in record.items()))


def gt_rasters_from_classes(target: Tensor, num_classes: int = 4) -> Tensor:
    """(B, H, W) int64 class map -> (B, C - 1, H, W) float32 {0, 1} pretraining rasters.

    Channel c - 1 is 1 where the class is c (ped_crossing, divider, boundary); background and
    ignored pixels (< 0) are 0 in every channel.
    """
    classes = torch.arange(1, num_classes, device=target.device)[None, :, None, None]
    return (target.unsqueeze(1) == classes).float()


def median_frequency_weights(class_pixel_counts: Sequence[int]) -> tuple[float, ...]:
    """Median-frequency class weights ``median(f) / f_c`` (Eigen & Fergus) from pixel counts.

    A class with no pixels gets weight 0 (it cannot contribute to the loss anyway).
    """
    counts = [float(c) for c in class_pixel_counts]
    total = sum(counts)
    if not counts or total <= 0 or min(counts) < 0:
        raise ValueError("class_pixel_counts must be non-negative and contain some pixels")
    freq = [c / total for c in counts]
    median = statistics.median(f for f in freq if f > 0)
    weights = [median / f if f > 0 else 0.0 for f in freq]
    return tuple(float(w) for w in weights)


def warmup_cosine(warmup_steps: int, total_steps: int) -> Callable[[int], float]:
    """LR multiplier: linear warmup 1/w ... 1 over ``warmup_steps``, then cosine decay to 0."""

    def factor(step: int) -> float:
        if step < warmup_steps:
            return (step + 1) / warmup_steps
        span = max(1, total_steps - warmup_steps)
        progress = min(1.0, (step - warmup_steps) / span)
        return 0.5 * (1.0 + math.cos(math.pi * progress))

    return factor


def make_optimizer(model: nn.Module, config: GNMapConfig, scaled_prefixes: tuple[str, ...] = ()) -> torch.optim.AdamW:
    """AdamW (betas 0.9, 0.95); no weight decay on biases, norms and other 1-D parameters.

    Parameters under ``scaled_prefixes`` (finetuning from a pretraining) learn at
    ``config.pretrained_lr_scale * lr``; the groups are the same on a fresh start and on resume.
    """

    def is_pretrained(name: str) -> bool:
        return bool(scaled_prefixes) and name.startswith(scaled_prefixes)

    groups = []
    for pretrained in (False, True):
        lr = config.lr * (config.pretrained_lr_scale if pretrained else 1.0)
        for decay in (True, False):
            chosen = [
                p
                for name, p in model.named_parameters()
                if p.requires_grad and is_pretrained(name) == pretrained and (p.ndim >= 2) == decay
            ]
            if chosen:
                groups.append({"params": chosen, "weight_decay": config.weight_decay if decay else 0.0, "lr": lr})
    return torch.optim.AdamW(groups, lr=config.lr, betas=(0.9, 0.95))


# ----------------------------------------------------------------------------- checkpoints


def checkpoint_path(ckpt_dir: Path, phase: str, step: int) -> Path:
    return ckpt_dir / f"{phase}_step{step:07d}.pt"


def latest_checkpoint(ckpt_dir: str | os.PathLike[str], phase: str) -> Path | None:
    """The phase's checkpoint with the highest step (partial ``.tmp`` writes are ignored)."""
    d = Path(ckpt_dir)
    if not d.is_dir():
        return None
    found: list[tuple[int, Path]] = []
    for path in d.iterdir():
        m = _CKPT_RE.match(path.name)
        if m and m["phase"] == phase:
            found.append((int(m["step"]), path))
    return max(found)[1] if found else None


def load_checkpoint(path: str | os.PathLike[str], map_location: str | torch.device = "cpu") -> dict[str, Any]:
    """Read a checkpoint (``weights_only``: tensors and plain containers only, no pickled code)."""
    ckpt: dict[str, Any] = torch.load(path, map_location=map_location, weights_only=True)
    if ckpt.get("format") != CHECKPOINT_FORMAT:
        raise ValueError(f"{path}: not a {CHECKPOINT_FORMAT} checkpoint")
    return ckpt


def load_model(path: str | os.PathLike[str]) -> GNMapNet:
    """Rebuild a :class:`GNMapNet` (eval mode, CPU) from a checkpoint, with its saved config."""
    ckpt = load_checkpoint(path)
    model = GNMapNet(GNMapConfig.from_json(ckpt["config_json"]))
    model.load_state_dict(ckpt["model"])
    return model.eval()


class _Run:
    """One phase's model, optimizer, scheduler and checkpointing (shared by both phases)."""

    def __init__(
        self,
        phase: str,
        config: GNMapConfig,
        total_steps: int,
        ckpt_dir: str | os.PathLike[str],
        device: torch.device,
        pretrained_state: Mapping[str, Tensor] | None = None,
    ) -> None:
        self.phase, self.config, self.total_steps, self.device = phase, config, total_steps, device
        self.ckpt_dir = Path(ckpt_dir)
        self.ckpt_dir.mkdir(parents=True, exist_ok=True)
        torch.manual_seed(config.seed)  # also seeds every CUDA device
        self.model = GNMapNet(config).to(device)
        if pretrained_state is not None:
            self.model.initialize_from_pretrained(pretrained_state)
        from_pretraining = phase == "finetune" and config.pretrain_steps > 0
        self.optimizer = make_optimizer(self.model, config, pretrained_prefixes(config) if from_pretraining else ())
        self.scheduler = torch.optim.lr_scheduler.LambdaLR(
            self.optimizer, warmup_cosine(config.warmup_steps, total_steps)
        )
        self.step = 0
        latest = latest_checkpoint(self.ckpt_dir, phase)
        if latest is not None:
            self._restore(load_checkpoint(latest, map_location=device))

    def _restore(self, ckpt: dict[str, Any]) -> None:
        if ckpt["config_json"] != self.config.to_json():
            raise ValueError(f"checkpoint in {self.ckpt_dir} was made with another config; use a fresh ckpt_dir")
        self.model.load_state_dict(ckpt["model"])
        self.optimizer.load_state_dict(ckpt["optimizer"])
        self.scheduler.load_state_dict(ckpt["scheduler"])
        self.step = int(ckpt["step"])
        torch.set_rng_state(ckpt["rng_cpu"].cpu())
        if torch.cuda.is_available() and ckpt.get("rng_cuda"):
            torch.cuda.set_rng_state_all([s.cpu() for s in ckpt["rng_cuda"]])

    def save(self) -> Path:
        path = checkpoint_path(self.ckpt_dir, self.phase, self.step)
        state = {
            "format": CHECKPOINT_FORMAT,
            "phase": self.phase,
            "step": self.step,
            "config_json": self.config.to_json(),
            "model": self.model.state_dict(),
            "optimizer": self.optimizer.state_dict(),
            "scheduler": self.scheduler.state_dict(),
            "rng_cpu": torch.get_rng_state(),
            "rng_cuda": torch.cuda.get_rng_state_all() if torch.cuda.is_available() else [],
        }
        with atomic_write(path) as tmp:  # a kill mid-save leaves the previous checkpoints intact
            torch.save(state, tmp)
        older = sorted(
            (p for p in self.ckpt_dir.glob(f"{self.phase}_step*.pt") if _CKPT_RE.match(p.name)),
            key=lambda p: int(_CKPT_RE.match(p.name)["step"]),  # type: ignore[index]
        )
        for old in older[:-KEEP_CHECKPOINTS]:
            old.unlink(missing_ok=True)
        return path

    def optimize(self, loss: Tensor) -> float:
        """One AdamW step with gradient clipping; returns the pre-clipping gradient norm."""
        self.optimizer.zero_grad(set_to_none=True)
        loss.backward()
        grad_norm = nn.utils.clip_grad_norm_(self.model.parameters(), self.config.grad_clip_norm)
        self.optimizer.step()
        self.scheduler.step()
        self.step += 1
        return float(grad_norm)

    def should_checkpoint(self) -> bool:
        return self.step % self.config.checkpoint_every == 0 or self.step == self.total_steps

    def state_dict_cpu(self) -> dict[str, Tensor]:
        return {k: v.detach().cpu().clone() for k, v in self.model.state_dict().items()}


def _next_batch(it: Iterator[BatchT], step: int) -> BatchT:
    try:
        return next(it)
    except StopIteration:
        raise RuntimeError(f"batch source exhausted at step {step}") from None


# ----------------------------------------------------------------------------- phases


def pretrain(
    config: GNMapConfig,
    batches_from: BatchSource[Tensor],
    ckpt_dir: str | os.PathLike[str],
    device: str | torch.device | None = None,
    log_fn: LogFn | None = None,
) -> dict[str, Tensor]:
    """MAE pretraining for ``config.pretrain_steps`` steps; resumes from ``ckpt_dir`` if possible.

    Args:
        config: hyper-parameters (``mask_ratio``, ``lr``, ``warmup_steps``, ...).
        batches_from: restartable source of GT rasters (B, 3, H, W) float32 {0, 1}.
        ckpt_dir: checkpoint directory of this phase (created when missing).
        device: torch device; default cuda when available else cpu.
        log_fn: receives ``{"phase", "step", "loss", "loss_all", "loss_blank", "lr", "grad_norm",
            "s_per_step"}`` (``loss_blank``: the loss of drawing nothing, the bar to beat).

    Returns:
        The trained model's state dict (CPU tensors), input to :func:`finetune`.
    """
    log = log_fn or _default_log
    dev = resolve_device(device)
    configure_threads()
    run = _Run("pretrain", config, config.pretrain_steps, ckpt_dir, dev)
    it = batches_from(run.step) if run.step < run.total_steps else iter(())
    t0, step0 = time.perf_counter(), run.step
    while run.step < run.total_steps:
        imgs = _next_batch(it, run.step).to(dev, non_blocking=True)
        run.model.train()
        out = run.model.forward_pretrain(imgs)
        lr = run.scheduler.get_last_lr()[0]
        grad_norm = run.optimize(out.loss)
        if run.step % LOG_EVERY == 0 or run.step == run.total_steps:
            elapsed = (time.perf_counter() - t0) / max(1, run.step - step0)
            log(
                {
                    "phase": "pretrain",
                    "step": run.step,
                    "loss": out.loss.item(),
                    "loss_all": out.loss_all.item(),
                    "loss_blank": out.loss_blank.item(),
                    "lr": lr,
                    "grad_norm": grad_norm,
                    "s_per_step": elapsed,
                }
            )
            t0, step0 = time.perf_counter(), run.step
        if run.should_checkpoint():
            run.save()
    return run.state_dict_cpu()


@torch.no_grad()
def evaluate(model: GNMapNet, val_batches: Sequence[FinetuneBatch], device: torch.device) -> dict[str, float]:
    """Mean weighted CE, pixel accuracy and per-class IoU over fixed validation batches.

    Keys: ``val_loss``, ``val_pixel_acc`` (ignored pixels excluded), ``val_iou_<c>`` for classes
    1..C-1 and ``val_miou`` (mean over those element classes).
    """
    was_training = model.training
    model.eval()
    C = model.config.num_classes
    loss_sum, n_batches = 0.0, 0
    correct, valid = 0, 0
    inter = torch.zeros(C, dtype=torch.float64)
    union = torch.zeros(C, dtype=torch.float64)
    for tours, tour_mask, target in val_batches:
        tours, tour_mask, target = tours.to(device), tour_mask.to(device), target.to(device)
        logits = model(tours, tour_mask)
        loss_sum += float(model.forward_seg_loss(logits, target))
        n_batches += 1
        pred = logits.argmax(dim=1)
        ok = target >= 0
        correct += int((pred[ok] == target[ok]).sum())
        valid += int(ok.sum())
        for c in range(1, C):
            p, t = (pred == c) & ok, (target == c) & ok
            inter[c] += float((p & t).sum())
            union[c] += float((p | t).sum())
    model.train(was_training)
    if n_batches == 0:
        return {}
    out = {"val_loss": loss_sum / n_batches, "val_pixel_acc": correct / max(1, valid)}
    ious = [float(inter[c] / union[c]) if union[c] > 0 else float("nan") for c in range(1, C)]
    for c, iou in enumerate(ious, start=1):
        out[f"val_iou_{c}"] = iou
    finite = [v for v in ious if not math.isnan(v)]
    out["val_miou"] = sum(finite) / len(finite) if finite else float("nan")
    return out


def finetune(
    config: GNMapConfig,
    batches_from: BatchSource[FinetuneBatch],
    ckpt_dir: str | os.PathLike[str],
    pretrained_state: Mapping[str, Tensor] | None = None,
    val_batches: Sequence[FinetuneBatch] = (),
    device: str | torch.device | None = None,
    log_fn: LogFn | None = None,
) -> dict[str, Tensor]:
    """Segmentation finetuning for ``config.finetune_steps`` steps; resumes from ``ckpt_dir``.

    Args:
        config: hyper-parameters (``class_weights``, ``lr``, ...); must equal the pretraining one
            in architecture fields for ``pretrained_state`` to load.
        batches_from: restartable source of ``(tours, tour_mask, target)`` batches.
        ckpt_dir: checkpoint directory of this phase (use another one than pretraining's).
        pretrained_state: :func:`pretrain`'s result; its shared autoencoder initialises the
            model on a fresh start (ignored on resume: the checkpoint has the finetuned weights).
            ``None`` trains from scratch (the paper's "w/o pretraining" ablation).
        val_batches: fixed validation batches, evaluated every ``config.val_every`` steps and at
            the end (see :func:`evaluate`).
        device: torch device; default cuda when available else cpu.
        log_fn: receives the training records and, at validation steps, the ``val_*`` metrics.

    Returns:
        The trained model's state dict (CPU tensors).
    """
    log = log_fn or _default_log
    dev = resolve_device(device)
    configure_threads()
    resuming = latest_checkpoint(ckpt_dir, "finetune") is not None
    run = _Run("finetune", config, config.finetune_steps, ckpt_dir, dev, None if resuming else pretrained_state)
    it = batches_from(run.step) if run.step < run.total_steps else iter(())
    t0, step0 = time.perf_counter(), run.step
    while run.step < run.total_steps:
        tours, tour_mask, target = (t.to(dev, non_blocking=True) for t in _next_batch(it, run.step))
        run.model.train()
        loss = run.model.forward_seg_loss(run.model(tours, tour_mask), target)
        lr = run.scheduler.get_last_lr()[0]
        grad_norm = run.optimize(loss)
        if run.step % LOG_EVERY == 0 or run.step == run.total_steps:
            elapsed = (time.perf_counter() - t0) / max(1, run.step - step0)
            log(
                {
                    "phase": "finetune",
                    "step": run.step,
                    "loss": loss.item(),
                    "lr": lr,
                    "grad_norm": grad_norm,
                    "s_per_step": elapsed,
                }
            )
            t0, step0 = time.perf_counter(), run.step
        if val_batches and (run.step % config.val_every == 0 or run.step == run.total_steps):
            log({"phase": "finetune", "step": run.step, **evaluate(run.model, val_batches, dev)})
        if run.should_checkpoint():
            run.save()
    return run.state_dict_cpu()
