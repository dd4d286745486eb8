"""Stand-ins for the model and data contracts, shared by tests/test_train.py and its subprocesses.

The stand-in model honours the contract of the models lpwm.models builds
(compute_loss(batch, loss_cfg, warmup) -> (scalar loss, float logs)) and, like a VAE, draws
noise and dropout masks from the torch RNG, so that exact resumption is really tested. Run as a
script it is the worker of the subprocess tests:

    python -m torch.distributed.run --standalone --nproc_per_node 2 tests/train_standin.py ddp OUT
    python tests/train_standin.py kill RUN     # SIGKILLs itself while writing a checkpoint
"""
from __future__ import annotations

import json
import os
import signal
import sys
from pathlib import Path

import torch
from torch import nn
from torch.utils.data import Dataset

from lpwm.config import LpwmConfig
from lpwm.presets import get_preset
from lpwm.types import Batch

IMAGE = 8
FRAMES = 3
KILL_STEP = 4


class StandInModel(nn.Module):
    """A noisy auto-encoder over flattened frames. nan_at_call: from that call on the loss is
    NaN (and, if nan_in_logs, the "kl" log is infinite); sigterm_at_call: the process sends
    itself SIGTERM during that call."""

    def __init__(self, hidden: int = 16, nan_at_call: int | None = None,
                 nan_in_logs: bool = True, sigterm_at_call: int | None = None,
                 image: int = IMAGE):
        super().__init__()
        d = 3 * image * image
        self.enc = nn.Linear(d, hidden)
        self.drop = nn.Dropout(0.2)
        self.dec = nn.Linear(hidden, d)
        self.nan_at_call, self.nan_in_logs = nan_at_call, nan_in_logs
        self.sigterm_at_call = sigterm_at_call
        self.calls = 0
        self.warmup_calls = 0

    def compute_loss(self, batch: Batch, loss_cfg, warmup: bool = False):
        x = batch.images().flatten(3)  # [B, T+1, V, 3*H*W]
        h = torch.tanh(self.enc(x))
        z = self.drop(h + 0.1 * torch.randn_like(h))
        rec = ((self.dec(z) - x) ** 2).sum(-1).mean()
        kl = (h ** 2).sum(-1).mean()
        loss = loss_cfg.beta_rec * rec + loss_cfg.beta_kl * kl
        self.calls += 1
        self.warmup_calls += int(warmup)
        if self.calls == self.sigterm_at_call:
            os.kill(os.getpid(), signal.SIGTERM)
        if self.nan_at_call is not None and self.calls >= self.nan_at_call:
            loss = loss * float("nan")
            if self.nan_in_logs:
                kl = kl * float("inf")
        return loss, {"rec": float(rec.detach()), "kl": float(kl.detach()),
                      "active_particles": 3.0}

    def sample_images(self, batch: Batch) -> torch.Tensor:
        return batch.frames[:, :, 0]


class TinyWindows(Dataset):
    """n windows of FRAMES random uint8 frames (one view), each a function of its index."""

    def __init__(self, n: int = 10):
        self.n = n

    def __len__(self) -> int:
        return self.n

    def __getitem__(self, i: int) -> dict:
        g = torch.Generator().manual_seed(i)
        frames = torch.randint(0, 256, (FRAMES, 1, IMAGE, IMAGE, 3), generator=g,
                               dtype=torch.uint8)
        return {"frames": frames}


def tiny_collate(items: list[dict]) -> Batch:
    return Batch(frames=torch.stack([it["frames"] for it in items]))


def standin_config(steps: int = 6, **train) -> LpwmConfig:
    """The tiny preset with a 2-window batch, on the CPU, checkpointing every 2 steps, without
    the preset's static stage, transparency warm-up and CNN memory mode (the stand-in has no
    particles) and with a constant learning rate (runs of different lengths then take the same
    steps); `train` sets TrainConfig fields."""
    cfg = get_preset("tiny")
    cfg.data.batch_size = 2
    cfg.train.steps, cfg.train.lr, cfg.train.device = steps, 1e-2, "cpu"
    cfg.train.static_steps = cfg.train.transparency_warmup = 0
    cfg.train.static_share = 0.0
    cfg.train.transparency_static = False
    cfg.train.lr_decay = 0.0
    cfg.train.cnn_memory = "auto"
    cfg.train.ckpt_every, cfg.train.log_every = 2, 1
    for k, v in train.items():
        setattr(cfg.train, k, v)
    return cfg.validate()


def make_trainer(run: Path, cfg: LpwmConfig | None = None, resume: bool = False,
                 model: nn.Module | None = None, **kwargs):
    """A Trainer on the stand-ins (no progress bar, no TensorBoard unless asked)."""
    from lpwm.train.trainer import Trainer

    if model is None:
        torch.manual_seed(0)  # the same initial weights in every run being compared
        model = StandInModel()
    options = dict(model=model,
                   train_data=TinyWindows(), collate_fn=tiny_collate, progress=False,
                   tensorboard=False)
    options.update(kwargs)
    if resume:
        return Trainer.resume(run, **options)
    return Trainer(cfg, run, **options)


def _ddp(out: Path) -> None:
    from safetensors.torch import save_file

    from lpwm.train.distributed import shutdown_distributed

    trainer = make_trainer(out / "run", standin_config(steps=4, grad_accum=2))
    rank = trainer.info.rank
    shard = list(trainer.stream.sampler)  # this process's share of epoch 0
    result = trainer.fit()
    weights = {k: v.contiguous() for k, v in trainer.model.state_dict().items()}
    save_file(weights, str(out / f"rank{rank}.safetensors"))
    (out / f"rank{rank}.json").write_text(json.dumps(
        {"shard": shard, "world_size": trainer.info.world_size, "step": result.step}))
    shutdown_distributed()


def _kill(run: Path) -> None:
    import lpwm.train.checkpoint as ck

    real_save = ck.save_file

    def dying_save(tensors, filename, metadata=None):
        if f"step_{KILL_STEP:08d}" in filename and filename.endswith(ck.OPTIM_FILE):
            os.kill(os.getpid(), signal.SIGKILL)  # model.safetensors is already written
        return real_save(tensors, filename, metadata=metadata)

    ck.save_file = dying_save
    make_trainer(run, standin_config(steps=6)).fit()


if __name__ == "__main__":
    torch.set_num_threads(1)
    mode, where = sys.argv[1], Path(sys.argv[2])
    {"ddp": _ddp, "kill": _kill}[mode](where)
