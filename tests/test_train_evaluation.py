"""lpwm.train.evaluation: the validation means and the side streams they draw from (how the
trainer uses them: tests/test_train.py)."""
from __future__ import annotations

import contextlib
import random

import numpy as np
import pytest
import torch
from torch import nn

from lpwm.config import LossConfig
from lpwm.train.distributed import DistInfo
from lpwm.train.evaluation import side_rng, validation_means


class _Batch:
    def __init__(self, x: torch.Tensor):
        self.x = x

    def to(self, device, non_blocking=False):
        return _Batch(self.x.to(device))


class _Mean(nn.Module):
    """compute_loss: the batch's mean; its one log counts the batch's windows."""

    def compute_loss(self, batch, loss_cfg, warmup=False):
        return batch.x.mean(), {"windows": float(batch.x.shape[0])}


def _collate(items):
    return _Batch(torch.stack(items))


def test_validation_means_average_over_batches_and_stop_at_max_batches():
    data = [torch.full((2,), float(i)) for i in range(10)]  # window i has mean i
    kw = dict(collate_fn=_collate, info=DistInfo(), device=torch.device("cpu"))
    val = validation_means(_Mean(), data, LossConfig(), batch_size=4, max_batches=20, **kw)
    # batches of 4, 4 and 2 windows: means 1.5, 5.5 and 8.5, averaged per batch (not per window)
    assert val["val_loss"] == pytest.approx((1.5 + 5.5 + 8.5) / 3)
    assert val["val_windows"] == pytest.approx(10 / 3)
    assert "val_batches" not in val
    two = validation_means(_Mean(), data, LossConfig(), batch_size=4, max_batches=2, **kw)
    assert two["val_loss"] == pytest.approx((1.5 + 5.5) / 2)


def test_side_rng_restores_the_streams_and_the_mode_and_seeds_its_own():
    model = nn.Linear(2, 2).train()
    seen = []
    for _ in range(2):
        torch.manual_seed(123)
        random.seed(5)
        np.random.seed(6)
        with side_rng(model, torch.device("cpu"), 42, contextlib.nullcontext):
            assert not model.training and not torch.is_grad_enabled()
            seen.append(torch.rand(3))
        assert model.training and torch.is_grad_enabled()
        after = (torch.rand(3), random.random(), np.random.rand())
        torch.manual_seed(123)
        random.seed(5)
        np.random.seed(6)
        assert torch.equal(after[0], torch.rand(3))  # the training streams did not move
        assert after[1] == random.random() and after[2] == np.random.rand()
    torch.manual_seed(42)
    assert torch.equal(seen[0], seen[1]) and torch.equal(seen[0], torch.rand(3))


def test_side_rng_restores_the_mode_when_the_block_raises():
    model = nn.Linear(2, 2).train()
    with pytest.raises(RuntimeError, match="boom"):
        with side_rng(model, torch.device("cpu"), 0, contextlib.nullcontext):
            raise RuntimeError("boom")
    assert model.training
