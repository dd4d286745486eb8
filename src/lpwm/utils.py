"""Small helpers shared across lpwm, with no lpwm imports: every module may use them.

- `resolve_device`: a device name ("auto", "cpu", "cuda", "cuda:N", ...) -> `torch.device`;
- `sample_gauss`: a reparameterised draw from a diagonal Gaussian (or its mean);
- `atomic_write_bytes`, `atomic_write_json`, `fsync_dir`: files replaced so that a reader (or a
  crash) sees the old or the new content, never a mix;
- `wrap`: a command's help description wrapped for the terminal.

torch is imported by the helpers that use it, when they run, so that the command line can build
its help from modules that import this one without loading torch.
"""
from __future__ import annotations

import json
import os
import tempfile
import textwrap
from pathlib import Path
from typing import TYPE_CHECKING, Any, Optional

if TYPE_CHECKING:
    import torch

# ---------------------------------------------------------------------------------------------
# devices


def resolve_device(spec: str | torch.device = "auto", what: str = "--device",
                   local_rank: Optional[int] = None, world_size: int = 1) -> torch.device:
    """The device `spec` names, checked against this machine.

    "auto": CUDA when available, else the CPU. "cuda" without an index: GPU `local_rank` when
    given (the process's GPU under torchrun), else torch's current CUDA device. Any other name
    as torch spells it ("cpu", "cuda:1", "mps", or a `torch.device`). Raises ValueError naming
    `what` (the option that gave the name: "--device", "train.device") when torch does not know
    the name, when CUDA is asked for but absent, when the GPU index is not visible, or when
    one GPU is named for `world_size` > 1 processes.
    """
    import torch

    text = str(spec).strip().lower()
    if text == "auto":
        text = "cuda" if torch.cuda.is_available() else "cpu"
    try:
        device = torch.device(text)
    except RuntimeError as e:
        raise ValueError(f"{what} {str(spec)!r}: not a device ({e}); expected auto, cpu, cuda "
                         "or cuda:N") from None
    if device.type != "cuda":
        return device
    if not torch.cuda.is_available():
        raise ValueError(f"{what} {str(spec)!r}: this PyTorch sees no CUDA device; use cpu")
    if device.index is None:
        if local_rank is None:
            return device
        index = local_rank
    else:
        if world_size > 1:
            raise ValueError(f"{what} {str(spec)!r} names one GPU, but torchrun started "
                             f"{world_size} processes; use cuda (one GPU per process, chosen "
                             "by LOCAL_RANK)")
        index = device.index
    if index >= torch.cuda.device_count():
        raise ValueError(f"{what} {str(spec)!r}: CUDA device {index} requested but only "
                         f"{torch.cuda.device_count()} visible (check CUDA_VISIBLE_DEVICES and "
                         "--nproc_per_node)")
    return torch.device("cuda", index)


# ---------------------------------------------------------------------------------------------
# sampling


def sample_gauss(mu: torch.Tensor, logvar: torch.Tensor, deterministic: bool) -> torch.Tensor:
    """mu + eps * exp(logvar / 2), eps ~ N(0, I) of mu's shape; mu itself when deterministic
    (the paper's reparameterisation, Appendix "Encoder"). Any shape; mu and logvar match."""
    if deterministic:
        return mu
    import torch

    return mu + torch.randn_like(mu) * torch.exp(0.5 * logvar)


# ---------------------------------------------------------------------------------------------
# atomic files


def fsync_dir(path: str | Path) -> None:
    """Make a rename or file creation inside `path` durable (no-op where unsupported)."""
    try:
        fd = os.open(path, os.O_RDONLY)
    except OSError:
        return
    try:
        os.fsync(fd)
    except OSError:
        pass
    finally:
        os.close(fd)


def atomic_write_bytes(path: str | Path, data: bytes) -> None:
    """Replace `path` with `data` so that readers see the old or the new content, never a mix."""
    path = Path(path)
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent)
    try:
        with os.fdopen(fd, "wb") as f:
            f.write(data)
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise
    fsync_dir(path.parent)


def atomic_write_json(path: str | Path, obj: Any) -> None:
    """`atomic_write_bytes` of `obj` as JSON (indent 2, a final newline)."""
    atomic_write_bytes(path, (json.dumps(obj, indent=2) + "\n").encode())


# ---------------------------------------------------------------------------------------------
# command line


def wrap(text: str) -> str:
    """A help description wrapped to 88 columns (the raw formatter keeps the examples' layout)."""
    return textwrap.fill(text, 88)
