"""Training loops: schedules, weights, checkpoints, kill-and-resume equivalence, validation logs."""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import pytest
import torch

from models.config import PRESETS
from models.gnmap_net import GNMapNet
from models.train import (
    evaluate,
    finetune,
    gt_rasters_from_classes,
    latest_checkpoint,
    load_checkpoint,
    load_model,
    median_frequency_weights,
    pretrain,
    warmup_cosine,
)

CFG = dataclasses.replace(PRESETS["tiny"], pretrain_steps=6, finetune_steps=6, checkpoint_every=2, val_every=3)
H = CFG.image_size_px
RESUME_ATOL = 1e-6  # same ops, same order, same RNG: equal up to float noise


class KilledError(Exception):
    """Stands in for the process dying in the middle of a step."""


def _finetune_batch(step: int) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    g = torch.Generator().manual_seed(1000 + step)
    B, T = CFG.batch_size, 3
    target = torch.randint(0, 4, (B, H, H), generator=g)
    tours = (torch.rand(B, T, 4, H, H, generator=g) < 0.3).float()
    mask = torch.tensor([[1.0, 1.0, 1.0], [1.0, 1.0, 0.0]])[:B]
    return tours, mask, target


def _pretrain_batch(step: int) -> torch.Tensor:
    g = torch.Generator().manual_seed(step)
    return gt_rasters_from_classes(torch.randint(0, 4, (CFG.batch_size, H, H), generator=g))


def _source(make: Any, kill_at: int | None = None) -> Any:
    """A restartable source ``batches_from(step)``; raises :class:`KilledError` when reaching ``kill_at``."""

    def batches_from(step: int) -> Iterator[Any]:
        while True:
            if kill_at is not None and step == kill_at:
                raise KilledError
            yield make(step)
            step += 1

    return batches_from


def _assert_same_state(a: dict[str, torch.Tensor], b: dict[str, torch.Tensor]) -> None:
    assert a.keys() == b.keys()
    for k in a:
        torch.testing.assert_close(a[k], b[k], atol=RESUME_ATOL, rtol=0, msg=k)


# ----------------------------------------------------------------------------- helpers


def test_warmup_cosine_schedule() -> None:
    f = warmup_cosine(warmup_steps=4, total_steps=14)
    assert [f(s) for s in range(4)] == [0.25, 0.5, 0.75, 1.0]
    assert f(9) == pytest.approx(0.5, abs=1e-12)  # halfway through the cosine
    assert f(14) == pytest.approx(0.0, abs=1e-12) and f(100) == pytest.approx(0.0, abs=1e-12)
    assert warmup_cosine(0, 10)(0) == 1.0


def test_median_frequency_weights() -> None:
    w = median_frequency_weights([900, 50, 40, 10])
    freqs = [0.9, 0.05, 0.04, 0.01]
    median = (0.05 + 0.04) / 2
    assert w == pytest.approx(tuple(median / f for f in freqs), rel=1e-9)
    assert median_frequency_weights([10, 0, 10, 10])[1] == 0.0
    with pytest.raises(ValueError):
        median_frequency_weights([0, 0])


def test_gt_rasters_from_classes() -> None:
    gt = gt_rasters_from_classes(torch.tensor([[[0, 1], [2, 3]], [[-100, 3], [3, 0]]]))
    assert gt.shape == (2, 3, 2, 2) and gt.dtype == torch.float32
    assert torch.equal(gt[0, :, 0, 1], torch.tensor([1.0, 0.0, 0.0]))  # ped_crossing
    assert torch.equal(gt[0, :, 1, 1], torch.tensor([0.0, 0.0, 1.0]))  # boundary
    assert torch.equal(gt[1, :, 0, 0], torch.zeros(3)) and torch.equal(gt[0, :, 0, 0], torch.zeros(3))


# ----------------------------------------------------------------------------- pretraining


def test_pretrain_checkpoints_and_resume_after_kill(tmp_path: Path) -> None:
    logs: list[dict[str, Any]] = []
    reference = pretrain(CFG, _source(_pretrain_batch), tmp_path / "a", device="cpu", log_fn=logs.append)
    assert logs and logs[-1]["step"] == CFG.pretrain_steps and math.isfinite(logs[-1]["loss"])
    assert logs[-1]["loss_blank"] > 0  # the all-background bar is logged
    ckpts = sorted(p.name for p in (tmp_path / "a").iterdir())
    assert ckpts == ["pretrain_step0000004.pt", "pretrain_step0000006.pt"]  # the last two kept, no .tmp

    with pytest.raises(KilledError):  # dies while fetching the batch of step 3 (after 3 steps)
        pretrain(CFG, _source(_pretrain_batch, kill_at=3), tmp_path / "b", device="cpu", log_fn=lambda r: None)
    latest = latest_checkpoint(tmp_path / "b", "pretrain")
    assert latest is not None and load_checkpoint(latest)["step"] == 2
    resumed = pretrain(CFG, _source(_pretrain_batch), tmp_path / "b", device="cpu", log_fn=lambda r: None)
    _assert_same_state(resumed, reference)

    # a finished run resumes to its end without asking for batches
    again = pretrain(CFG, _source(_pretrain_batch, kill_at=0), tmp_path / "a", device="cpu", log_fn=lambda r: None)
    _assert_same_state(again, reference)


def test_resume_refuses_another_config(tmp_path: Path) -> None:
    pretrain(CFG, _source(_pretrain_batch, kill_at=None), tmp_path, device="cpu", log_fn=lambda r: None)
    with pytest.raises(ValueError, match="another config"):
        pretrain(dataclasses.replace(CFG, lr=1e-4), _source(_pretrain_batch), tmp_path, device="cpu")


def test_exhausted_batch_source_is_an_error(tmp_path: Path) -> None:
    def two_batches(step: int) -> Iterator[torch.Tensor]:
        yield from (_pretrain_batch(s) for s in range(step, 2))

    with pytest.raises(RuntimeError, match="exhausted at step 2"):
        pretrain(CFG, two_batches, tmp_path, device="cpu", log_fn=lambda r: None)


# ----------------------------------------------------------------------------- finetuning


def test_finetune_from_pretrained_resumes_after_kill_and_logs_validation(tmp_path: Path) -> None:
    pre_cfg = dataclasses.replace(CFG, pretrain_steps=2)
    pretrained = pretrain(pre_cfg, _source(_pretrain_batch), tmp_path / "pre", device="cpu", log_fn=lambda r: None)
    val = [_finetune_batch(10_000)]
    logs: list[dict[str, Any]] = []
    reference = finetune(
        CFG, _source(_finetune_batch), tmp_path / "a", pretrained, val, device="cpu", log_fn=logs.append
    )
    val_logs = [r for r in logs if "val_loss" in r]
    assert [r["step"] for r in val_logs] == [3, 6]
    assert 0.0 <= val_logs[-1]["val_pixel_acc"] <= 1.0 and math.isfinite(val_logs[-1]["val_loss"])

    with pytest.raises(KilledError):
        finetune(CFG, _source(_finetune_batch, kill_at=5), tmp_path / "b", pretrained, val, "cpu", lambda r: None)
    resumed = finetune(CFG, _source(_finetune_batch), tmp_path / "b", pretrained, val, "cpu", lambda r: None)
    _assert_same_state(resumed, reference)

    # the checkpoint rebuilds the same model
    model = load_model(latest_checkpoint(tmp_path / "a", "finetune"))  # type: ignore[arg-type]
    _assert_same_state(model.state_dict(), reference)
    assert not model.training


def test_pretraining_changes_the_finetuning_start(tmp_path: Path) -> None:
    one_step = dataclasses.replace(CFG, finetune_steps=1)
    pretrained = pretrain(CFG, _source(_pretrain_batch), tmp_path / "pre", device="cpu", log_fn=lambda r: None)
    with_pre = finetune(one_step, _source(_finetune_batch), tmp_path / "f1", pretrained, (), "cpu", lambda r: None)
    scratch = finetune(one_step, _source(_finetune_batch), tmp_path / "f2", None, (), "cpu", lambda r: None)
    torch.manual_seed(CFG.seed)  # the init pretraining started from
    untouched = GNMapNet(CFG).state_dict()
    for key in ("encoder_blocks.0.attn.qkv.weight", "tour_encoder.stages.0.weight", "tour_fusion.proj.weight"):
        assert not torch.allclose(with_pre[key], scratch[key]), key
        # pretraining trained it (tiny lr steps: finetuning alone moves it by ~lr * steps)
        assert not torch.allclose(pretrained[key], untouched[key]), key
        torch.testing.assert_close(with_pre[key], pretrained[key], atol=5 * CFG.lr, rtol=0)


def test_evaluate_metrics_on_a_perfect_and_an_empty_set() -> None:
    from models.gnmap_net import GNMapNet

    model = GNMapNet(CFG)
    assert evaluate(model, [], torch.device("cpu")) == {}
    tours, mask, target = _finetune_batch(0)
    metrics = evaluate(model, [(tours, mask, target)], torch.device("cpu"))
    assert set(metrics) >= {"val_loss", "val_pixel_acc", "val_miou", "val_iou_1", "val_iou_2", "val_iou_3"}
    assert model.training  # evaluate restores the mode


def test_optimizer_groups_scale_the_pretrained_parts_only() -> None:
    from models.gnmap_net import pretrained_prefixes
    from models.train import make_optimizer

    cfg = dataclasses.replace(CFG, pretrained_lr_scale=0.25)
    model = GNMapNet(cfg)
    prefixes = pretrained_prefixes(cfg)
    opt = make_optimizer(model, cfg, prefixes)
    by_param = {id(p): g["lr"] for g in opt.param_groups for p in g["params"]}
    for name, p in model.named_parameters():
        expected = cfg.lr * (0.25 if name.startswith(prefixes) else 1.0)
        assert by_param[id(p)] == pytest.approx(expected, rel=1e-12), name
    assert len(by_param) == len(list(model.parameters()))  # every parameter exactly once
    assert len(make_optimizer(model, cfg).param_groups) == 2  # no prefixes: decay / no decay


def test_scale_one_groups_train_exactly_like_one_group() -> None:
    """AdamW is elementwise: splitting parameters into more groups at the same rate changes nothing."""
    from models.gnmap_net import pretrained_prefixes
    from models.train import make_optimizer

    states = []
    for prefixes in ((), pretrained_prefixes(CFG)):
        torch.manual_seed(0)
        model = GNMapNet(CFG)
        opt = make_optimizer(model, CFG, prefixes)
        tours, mask, target = _finetune_batch(0)
        for _ in range(2):
            opt.zero_grad()
            model.forward_seg_loss(model(tours, mask), target).backward()
            opt.step()
        states.append(model.state_dict())
    _assert_same_state(states[0], states[1])
