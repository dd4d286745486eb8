"""A resumable, sharded stream of training batches.

The data order is a function of (seed, epoch) only: each epoch is one permutation drawn by
`DistributedSampler` (seeded with seed + epoch) and split across processes. The stream's
position (epoch, samples consumed on this rank in that epoch) is saved in every checkpoint, so a
resumed run sees exactly the batches the uninterrupted run would have seen next.

Items must be a function of their index (the window datasets are): the position is counted in
samples handed to the trainer, not in what loader workers prefetched.
"""
from __future__ import annotations

from collections.abc import Callable, Iterator
from typing import Any

import torch
from torch.utils.data import DataLoader, Dataset
from torch.utils.data.distributed import DistributedSampler

from lpwm.train.distributed import DistInfo


class ResumableSampler(DistributedSampler):
    """`DistributedSampler` (shuffled, drop_last) that can begin an epoch part-way through."""

    def __init__(self, dataset: Dataset, info: DistInfo, seed: int):
        super().__init__(dataset, num_replicas=info.world_size, rank=info.rank, shuffle=True,
                         seed=seed, drop_last=True)
        self.start = 0

    def set_position(self, epoch: int, start: int) -> None:
        """Iterate epoch `epoch` from its `start`-th sample (of this rank's share) onwards."""
        self.set_epoch(epoch)
        self.start = start

    def __iter__(self) -> Iterator[int]:
        return iter(list(super().__iter__())[self.start:])

    def __len__(self) -> int:
        return max(self.num_samples - self.start, 0)


class BatchStream:
    """Endless iterator of collated batches for one process, with `state_dict()` for resume.

    dataset: a map-style Dataset; collate_fn: list of items -> Batch.
    Every process consumes the same number of samples per step, so rank 0's position is the
    position of all of them.
    """

    def __init__(self, dataset: Dataset, collate_fn: Callable[[list], Any], batch_size: int,
                 info: DistInfo, seed: int, num_workers: int = 0, pin_memory: bool = False):
        n = len(dataset)  # type: ignore[arg-type]
        if n < batch_size * info.world_size:
            raise ValueError(f"the training set has {n} items, fewer than one batch per process "
                             f"(data.batch_size={batch_size} x {info.world_size} processes)")
        self.batch_size = batch_size
        self.seed = seed
        self.sampler = ResumableSampler(dataset, info, seed)
        # A private generator: creating a DataLoader iterator otherwise draws its worker base
        # seed from the global torch RNG, which would shift the model's noise after a resume.
        self._generator = torch.Generator()
        self.loader = DataLoader(dataset, batch_size=batch_size, sampler=self.sampler,
                                 collate_fn=collate_fn, num_workers=num_workers,
                                 pin_memory=pin_memory, drop_last=True,
                                 generator=self._generator)
        self.epoch = 0
        self.index = 0
        self._it: Iterator[Any] | None = None

    @property
    def batches_per_epoch(self) -> int:
        return self.sampler.num_samples // self.batch_size

    def state_dict(self) -> dict[str, int]:
        return {"epoch": self.epoch, "index": self.index}

    def load_state_dict(self, state: dict[str, int]) -> None:
        epoch, index = state.get("epoch"), state.get("index")
        if not isinstance(epoch, int) or not isinstance(index, int) or epoch < 0 or index < 0:
            raise ValueError(f"bad data-stream position in checkpoint: {state!r}")
        self.epoch, self.index = epoch, index
        self._it = None

    def _start_epoch(self) -> None:
        self.sampler.set_position(self.epoch, self.index)
        self._generator.manual_seed(self.seed * 1_000_003 + self.epoch)
        self._it = iter(self.loader)

    def __iter__(self) -> BatchStream:
        return self

    def __next__(self) -> Any:
        if self._it is None:
            self._start_epoch()
        try:
            batch = next(self._it)  # type: ignore[arg-type]
        except StopIteration:
            self.epoch += 1
            self.index = 0
            self._start_epoch()
            batch = next(self._it)  # type: ignore[arg-type]
        self.index += self.batch_size
        return batch
