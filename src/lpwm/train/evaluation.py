"""What the trainer measures between training steps: the validation loss (`validation_means`),
and the seeded side streams (`side_rng`) that it and the trainer's sample images draw from.

Because of those streams an evaluation neither depends on nor moves the training's random
streams: a run with evaluations every 50 steps trains on the same noise as one without them,
and an exact resume stays exact.
"""
from __future__ import annotations

import contextlib
import random
from collections.abc import Callable, Iterator
from typing import Any

import numpy as np
import torch
from torch import nn
from torch.utils.data import DataLoader, Dataset
from torch.utils.data.distributed import DistributedSampler

from lpwm.config import LossConfig
from lpwm.train import distributed as dist_utils
from lpwm.train.checkpoint import capture_rng, restore_rng


def seed_all(seed: int) -> None:
    """Seed Python's, NumPy's and torch's global generators with one number."""
    random.seed(seed)
    np.random.seed(seed % 2 ** 32)
    torch.manual_seed(seed)


def as_float(v: Any) -> float:
    """A float from a Python number or a one-element tensor (read back from its device)."""
    return float(v.detach().float().item()) if isinstance(v, torch.Tensor) else float(v)


@contextlib.contextmanager
def side_rng(model: nn.Module, device: torch.device, seed: int,
             autocast: Callable[[], contextlib.AbstractContextManager]) -> Iterator[None]:
    """Run the block with `model` in eval mode, without gradients, under `autocast()`, on
    global generators seeded with `seed`; afterwards the model's mode and every generator's
    state are as they were."""
    state = capture_rng(device)
    was_training = model.training
    try:
        seed_all(seed)
        model.eval()
        with torch.no_grad(), autocast():
            yield
    finally:
        model.train(was_training)
        restore_rng(state, device)


def validation_means(model: nn.Module, data: Dataset, loss_cfg: LossConfig, *, batch_size: int,
                     collate_fn: Callable, max_batches: int, info: dist_utils.DistInfo,
                     device: torch.device, pin_memory: bool = False) -> dict[str, float]:
    """Mean loss and logs of `model.compute_loss` over up to `max_batches` batches of `data`
    per process (each process its own shard; summed over processes): {"val_loss": ...,
    "val_<log>": ...}. Call it inside `side_rng`."""
    sampler = DistributedSampler(data, num_replicas=info.world_size, rank=info.rank,
                                 shuffle=False)
    loader = DataLoader(data, batch_size=batch_size, sampler=sampler, collate_fn=collate_fn,
                        pin_memory=pin_memory)
    sums: dict[str, Any] = {}
    for i, batch in enumerate(loader):
        if i >= max_batches:
            break
        loss, logs = model.compute_loss(batch.to(device, non_blocking=True), loss_cfg,
                                        warmup=False)
        for k, v in [("loss", loss.detach().float()), ("batches", 1.0), *logs.items()]:
            sums[k] = sums.get(k, 0.0) + v
    keys = sorted(sums)
    totals = torch.tensor([as_float(sums[k]) for k in keys], device=device)
    totals = dict(zip(keys, dist_utils.all_reduce_sum(totals).tolist(), strict=True))
    count = totals.pop("batches")
    return {f"val_{k}": v / count for k, v in totals.items()}
