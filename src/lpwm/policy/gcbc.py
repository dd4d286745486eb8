"""Goal-conditioned behaviour cloning (GCBC, the simplest baseline of OGBench's tables): a small
CNN maps the (observation, goal image) pair to the action, trained on the same (video, action)
data as the mapping network with an L1 (or MSE) loss.

Input: observation and goal, uint8 [V, H, W, 3] each, stacked on channels ([6V, H, W] in
[0, 1]); stride-2 conv blocks (conv3x3 -> GroupNorm -> GELU) down to at most 4x4, then
Linear -> GELU -> Linear(A). Training pairs are the frames t of `WindowDataset` windows of two
frames whose frame t+1 is real (so action t is a real action), with the episode's goal image
("episode") or a later frame of the episode ("future", OGBench's hindsight relabelling);
`augment` shifts the stacked images randomly by up to H/16 pixels (replicate padding).
"""
from __future__ import annotations

import dataclasses
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Optional

import numpy as np
import torch
import torch.nn.functional as F
from torch import nn

from lpwm.nn.cnn import ConvBlock
from lpwm.policy.config import GCBCTrainConfig
from lpwm.policy.loop import FitResult, action_loss, fit, optimizer_step
from lpwm.policy.pairs import goal_images_of
from lpwm.policy.store import check_new_folder, load_policy, save_policy
from lpwm.utils import resolve_device


@dataclass
class GCBCConfig:
    image_size: int
    n_views: int
    action_dim: int
    channels: tuple[int, ...] = (32, 64, 128, 128)
    hidden: int = 256

    def to_dict(self) -> dict[str, Any]:
        return dataclasses.asdict(self)

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> GCBCConfig:
        d = dict(d)
        if "channels" in d:
            d["channels"] = tuple(d["channels"])
        return cls(**d)


class GCBCNet(nn.Module):
    """(obs, goal) float [B, V, 3, H, W] each -> action [B, A]."""

    def __init__(self, cfg: GCBCConfig):
        super().__init__()
        self.cfg = cfg
        layers, c_in, size = [], 6 * cfg.n_views, cfg.image_size
        for c in cfg.channels:
            layers += [ConvBlock(c_in, c), nn.Conv2d(c, c, 3, 2, 1)]
            c_in, size = c, (size + 1) // 2
            if size <= 4:
                break
        self.cnn = nn.Sequential(*layers)
        self.head = nn.Sequential(nn.Flatten(), nn.Linear(c_in * size * size, cfg.hidden), nn.GELU(),
                                  nn.Linear(cfg.hidden, cfg.action_dim))

    def forward(self, obs: torch.Tensor, goal: torch.Tensor) -> torch.Tensor:
        x = torch.cat([obs.flatten(1, 2), goal.flatten(1, 2)], dim=1)  # [B, 6V, H, W]
        return self.head(self.cnn(x))


def random_shift(x: torch.Tensor, pad: int, gen: torch.Generator) -> torch.Tensor:
    """Shift each image of x [B, C, H, W] by up to `pad` pixels (replicate padding, then a
    random crop of the original size)."""
    if pad <= 0:
        return x
    b, _, h, w = x.shape
    xp = F.pad(x, (pad, pad, pad, pad), mode="replicate")
    dy, dx = (torch.randint(0, 2 * pad + 1, (2, b), generator=gen)).tolist()
    return torch.stack([xp[i, :, dy[i]:dy[i] + h, dx[i]:dx[i] + w] for i in range(b)])


def _pairs(batch):
    """A collated Batch of 2-frame windows -> obs, goal float [B, V, 3, H, W], actions [B, A],
    mask [B] (frame t+1 real)."""
    obs = batch.images()[:, 0]
    goal = batch.goal_images()
    return obs, goal, batch.actions[:, 0].float(), batch.valid[:, 1]


def train_gcbc(data_dir, out, config: Optional[GCBCTrainConfig] = None) -> FitResult:
    """Train GCBC on `data_dir` as `config` says (default `GCBCTrainConfig()`) and write the
    policy folder `out` (see the module docstring)."""
    from lpwm.data.dataset import WindowDataset, collate

    c = config or GCBCTrainConfig()
    out = check_new_folder(out, c.overwrite)
    dev = resolve_device(c.device)
    torch.manual_seed(c.seed)
    kw = dict(window=2, short="skip", goal=c.goal, max_goal_dist=c.max_goal_dist)
    train = WindowDataset(data_dir, c.split, **kw)
    first = collate(train.__getitems__([0]))
    if first.actions is None:
        raise ValueError(f"{data_dir}: split {c.split!r} has no actions")
    if first.goal is None:
        raise ValueError(f"{data_dir}: split {c.split!r} has no goal images; use goal='future'")
    val = None
    if c.val_split:
        try:
            val = WindowDataset(data_dir, c.val_split, **kw)
        except (FileNotFoundError, ValueError, KeyError) as e:
            print(f"no validation ({e})")
    _, _, V, H, W, _ = first.frames.shape
    if H != W:
        raise ValueError(f"{data_dir}: GCBC expects square images, got {H}x{W}")
    cfg = GCBCConfig(image_size=int(H), n_views=int(V), action_dim=int(first.actions.shape[-1]),
                     channels=tuple(c.channels), hidden=c.hidden)
    net = GCBCNet(cfg).to(dev)
    opt = torch.optim.AdamW(net.parameters(), lr=c.lr, weight_decay=c.weight_decay)
    gen = torch.Generator().manual_seed(c.seed)
    pad = H // 16 if c.augment else 0

    def step_fn(step: int) -> float:
        net.train()
        idx = torch.randint(0, len(train), (c.batch_size,), generator=gen).tolist()
        obs, g, a, m = _pairs(collate(train.__getitems__(idx)))
        x = random_shift(torch.cat([obs, g], 1).flatten(1, 2), pad, gen).view(len(idx), 2 * V, 3, H, W)
        obs, g = x[:, :V].to(dev), x[:, V:].to(dev)
        return optimizer_step(opt, action_loss(net(obs, g), a.to(dev), m.to(dev), kind=c.loss))

    @torch.no_grad()
    def val_fn() -> Optional[float]:
        if val is None:
            return None
        net.eval()
        vgen = torch.Generator().manual_seed(c.seed + 1)  # the same validation windows every time
        idx = torch.randint(0, len(val), (min(2048, len(val)),), generator=vgen).tolist()
        num = den = 0.0
        for s in range(0, len(idx), 256):
            obs, g, a, m = _pairs(collate(val.__getitems__(idx[s:s + 256])))
            n = float(m.sum())
            if n:
                err = action_loss(net(obs.to(dev), g.to(dev)), a.to(dev), m.to(dev), kind=c.loss)
                num += err.item() * n
                den += n
        return num / den if den else None

    meta = {
        "gcbc": cfg.to_dict(), "action_dim": cfg.action_dim, "image_size": cfg.image_size,
        "n_views": cfg.n_views,
        "data": {"path": str(Path(data_dir).resolve()), "split": c.split, "val_split": c.val_split,
                 "windows": len(train), "goal": c.goal, "max_goal_dist": c.max_goal_dist},
        "optim": {"steps": c.steps, "batch_size": c.batch_size, "lr": c.lr,
                  "weight_decay": c.weight_decay, "loss": c.loss, "augment": c.augment,
                  "seed": c.seed},
    }

    def save_fn(step: int, record: dict) -> None:
        save_policy(out, "gcbc", {"gcbc": net.state_dict()}, dict(meta, train=record))

    return fit(step_fn, c.steps, save_fn=save_fn, val_fn=val_fn, ckpt_every=c.ckpt_every,
               progress=c.progress, desc="gcbc")


class GCBCPolicy:
    """The trained GCBC network as a closed-loop policy (one action per observation)."""

    name = "gcbc"

    def __init__(self, net: GCBCNet, device="cpu"):
        self.net = net.eval()
        self.device = torch.device(device)
        self.image_size, self.n_views = net.cfg.image_size, net.cfg.n_views
        self.goal = None

    def reset(self, goal: np.ndarray, seed: Optional[int] = None) -> None:
        self.goal = goal_images_of(np.asarray(goal)[None], self.device)[None]  # [1, V, 3, H, W]

    @torch.no_grad()
    def act(self, obs: np.ndarray) -> np.ndarray:
        if self.goal is None:
            raise RuntimeError("GCBCPolicy.act called before reset(goal)")
        x = goal_images_of(np.asarray(obs)[None], self.device)[None]
        if x.shape != self.goal.shape:
            raise ValueError(f"observation of shape {list(np.asarray(obs).shape)} does not match the "
                             f"policy's {self.n_views} view(s) of {self.image_size}x{self.image_size}")
        return self.net(x, self.goal)[0].cpu().numpy().astype(np.float32)

    @classmethod
    def load(cls, folder, device="cpu") -> GCBCPolicy:
        meta, weights = load_policy(folder, kind="gcbc", device=device)
        net = GCBCNet(GCBCConfig.from_dict(meta["gcbc"]))
        net.load_state_dict(weights["gcbc"])
        return cls(net.to(device), device)
