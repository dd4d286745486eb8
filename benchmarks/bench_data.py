"""Data throughput: balls generation (frames/s, written to disk) and training windows/s.

    .venv/bin/python benchmarks/bench_data.py [--episodes 40] [--frames 100] [--size 64] [--window 21]

Generates a balls dataset in a temporary folder, then iterates a DataLoader over WindowDataset
(in RAM and memory-mapped), batch 32, num_workers 0, collate -> Batch, and prints the rates.
"""
from __future__ import annotations

import argparse
import tempfile
import time

import torch

from lpwm.data.dataset import WindowDataset, collate
from lpwm.data.generators import balls


def windows_per_s(ds, batch: int, limit: int) -> float:
    dl = torch.utils.data.DataLoader(ds, batch_size=batch, shuffle=True, collate_fn=collate, drop_last=True)
    n, t0 = 0, time.perf_counter()
    while n < limit:
        for b in dl:
            n += b.frames.shape[0]
            if n >= limit:
                break
    return n / (time.perf_counter() - t0)


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--episodes", type=int, default=40)
    p.add_argument("--frames", type=int, default=100)
    p.add_argument("--size", type=int, default=64)
    p.add_argument("--window", type=int, default=21, help="T+1 frames per training window")
    p.add_argument("--batch", type=int, default=32)
    p.add_argument("--windows", type=int, default=20000, help="windows to draw per measurement")
    a = p.parse_args()
    with tempfile.TemporaryDirectory() as d:
        for name, stochastic in (("balls", False), ("balls-stochastic", True)):
            rep = balls.generate(f"{d}/{name}", a.episodes, a.frames, image_size=a.size, progress=False,
                                 stochastic=stochastic)
            print(f"{name} {a.size}x{a.size}: {rep['frames_per_s']:.0f} frames/s generated and written "
                  f"({rep['frames']} frames)")
        for in_memory in (True, False):
            t0 = time.perf_counter()
            ds = WindowDataset(f"{d}/balls", "train", a.window, in_memory=in_memory)
            load = time.perf_counter() - t0
            rate = windows_per_s(ds, a.batch, a.windows)
            print(f"WindowDataset {'in RAM' if in_memory else 'memmap'} {a.size}x{a.size}, window {a.window}, "
                  f"batch {a.batch}: {rate:.0f} windows/s (load {load:.2f} s, {len(ds)} windows)")


if __name__ == "__main__":
    main()
