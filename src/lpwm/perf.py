"""Process-level performance switches (docs/performance.md): where bf16 is native, what fast
mode runs in, and how the C allocator keeps freed memory.

- `native_bf16(device)`: whether bf16 matrix products and convolutions run on dedicated units
  (CUDA devices that report bf16 support; CPUs with AMX-BF16 or AVX512-BF16). Elsewhere torch
  emulates bf16 through float32 conversions: on an AVX2-only CPU the bf16 convolutions of the
  benchmark ran 8x and its matrix products 30x slower than float32.
- `fast_autocast(device)`: the precision of fast mode (`TrainConfig.fast`, `bench.py --mode
  fast`): bf16 autocast where bf16 is native, float32 elsewhere (fast mode owes training as
  good as float32's; on a CPU without native bf16 float32 is the fastest way to get it).
- `retain_freed_memory()`: glibc returns every block above 32 MB to the kernel when it is
  freed and trims the heap's top, so each training step maps its largest activations again
  and the kernel zeroes every page on first touch (at bench-small about 10% of a CPU step went
  to page faults). After this call, big blocks come from the heap and the heap is never
  trimmed: freed memory is reused by the next step. The resident size then stays at its peak
  (measured 5-7% above the peak without it). Meant for a process that trains.
"""
from __future__ import annotations

import contextlib
import ctypes
import ctypes.util
import functools
import sys

import torch

# glibc's mallopt parameters (malloc.h)
_M_TRIM_THRESHOLD = -1
_M_MMAP_MAX = -4
_M_MMAP_MAX_DEFAULT = 65536
_M_TRIM_THRESHOLD_DEFAULT = 128 * 1024


@functools.cache
def cpu_flags() -> frozenset[str]:
    """The CPU feature flags of /proc/cpuinfo (empty off Linux or when unreadable)."""
    try:
        with open("/proc/cpuinfo") as f:
            for line in f:
                if line.startswith("flags"):
                    return frozenset(line.split(":", 1)[1].split())
    except OSError:
        pass
    return frozenset()


def native_bf16(device: torch.device | str) -> bool:
    """Whether `device` runs bf16 matrix products on dedicated units (module docstring)."""
    device = torch.device(device)
    if device.type == "cuda":
        return bool(torch.cuda.is_available() and torch.cuda.is_bf16_supported())
    if device.type == "cpu":
        return bool({"amx_bf16", "avx512_bf16"} & cpu_flags())
    return False


def fast_dtype(device: torch.device | str) -> torch.dtype:
    """The compute precision of fast mode on `device`: bf16 where native, else float32."""
    return torch.bfloat16 if native_bf16(device) else torch.float32


def fast_autocast(device: torch.device | str):
    """The autocast context of fast mode on `device` (bf16 where native, else none)."""
    device = torch.device(device)
    if fast_dtype(device) == torch.bfloat16:
        return torch.autocast(device_type=device.type, dtype=torch.bfloat16)
    return contextlib.nullcontext()


def _libc():
    if not sys.platform.startswith("linux"):
        return None
    name = ctypes.util.find_library("c") or "libc.so.6"
    try:
        libc = ctypes.CDLL(name)
        return libc if hasattr(libc, "mallopt") else None
    except OSError:
        return None


def retain_freed_memory(on: bool = True) -> bool:
    """Keep freed memory in the process for reuse (module docstring), or give glibc its
    defaults back with on=False. Returns whether glibc accepted the settings (False off glibc
    Linux, where nothing changes)."""
    libc = _libc()
    if libc is None:
        return False
    if on:
        ok = libc.mallopt(_M_MMAP_MAX, 0) and libc.mallopt(_M_TRIM_THRESHOLD, -1)
    else:
        ok = libc.mallopt(_M_MMAP_MAX, _M_MMAP_MAX_DEFAULT) and \
            libc.mallopt(_M_TRIM_THRESHOLD, _M_TRIM_THRESHOLD_DEFAULT)
    return bool(ok)
