"""Fréchet Video Distance with the reference protocol (docs/reference.md §6).

The reference runs the StyleGAN-V FVD of `common_metrics_on_video_quality` (`method='styleganv'`,
`only_final=True`): each video [T, 3, H, W] in [0, 1] has its short side resized to 224 (bilinear,
align_corners=False, long side rounded up), is centre-cropped to 224x224 and mapped to [-1, 1]; the
I3D Kinetics-400 network gives 400-d features (its time-averaged logits, `return_features=True`)
in batches of 10; and the Fréchet distance between the two Gaussians fitted to the features is

    ||mu_r - mu_f||^2 + tr(S_r + S_f - 2 sqrtm(S_r S_f))     (np.cov, unbiased; scipy sqrtm).

Both sets hold whole clips (conditioning frames included, reconstructed in the generated set).
Clips need at least 10 frames. When several samples are generated per test video, the real set
is repeated to the same size (`real.repeat(k, ...)` in the reference); here the real features are
computed once and tiled, which gives the same statistics.

The feature network is `lpwm.metrics.i3d.load_i3d()` unless `feature_fn` is given: any callable
mapping [B, 3, T, 224, 224] in [-1, 1] to [B, D] (tests inject a tiny random network).
"""
from __future__ import annotations

import math
from collections.abc import Callable
from typing import Optional

import numpy as np
import torch
import torch.nn.functional as F
from scipy.linalg import sqrtm

FeatureFn = Callable[[torch.Tensor], torch.Tensor]
FVD_RESOLUTION = 224
FVD_BATCH = 10
MIN_FRAMES = 10


def preprocess_videos(videos: torch.Tensor, resolution: int = FVD_RESOLUTION) -> torch.Tensor:
    """[N, T, C, H, W] in [0, 1] (C = 1 or 3) -> [N, 3, T, resolution, resolution] in [-1, 1].

    Short side to `resolution` by bilinear interpolation (no antialiasing, as the reference), the
    long side to ceil(long * scale), then a centre crop (offset rounded down). Grey videos are
    repeated to 3 channels.
    """
    if videos.dim() != 5 or videos.shape[2] not in (1, 3):
        raise ValueError(f"expected videos [N, T, C, H, W] with C in (1, 3), got {tuple(videos.shape)}")
    n, t, c, h, w = videos.shape
    frames = videos.reshape(n * t, c, h, w).float()
    if c == 1:
        frames = frames.expand(-1, 3, -1, -1)
    scale = resolution / min(h, w)
    size = (resolution, math.ceil(w * scale)) if h < w else (math.ceil(h * scale), resolution)
    frames = F.interpolate(frames, size=size, mode="bilinear", align_corners=False)
    top, left = (size[0] - resolution) // 2, (size[1] - resolution) // 2
    frames = frames[:, :, top:top + resolution, left:left + resolution]
    frames = (frames - 0.5) * 2.0
    return frames.reshape(n, t, 3, resolution, resolution).permute(0, 2, 1, 3, 4).contiguous()


def default_feature_fn(device: Optional[torch.device] = None) -> FeatureFn:
    """The I3D Kinetics-400 FVD features (see `lpwm.metrics.i3d`) on `device`; loads the weights."""
    from .i3d import load_i3d

    model = load_i3d()
    return (model.to(device) if device is not None else model).fvd_features


@torch.no_grad()
def video_features(videos: torch.Tensor, feature_fn: Optional[FeatureFn] = None,
                   batch_size: int = FVD_BATCH, resolution: int = FVD_RESOLUTION,
                   device: Optional[torch.device] = None) -> np.ndarray:
    """FVD features of videos [N, T, C, H, W] in [0, 1] -> float64 array [N, D].

    Videos are preprocessed and run through `feature_fn` `batch_size` at a time (on `device` when
    given, else where they are). Requires T >= 10.
    """
    if videos.dim() != 5:
        raise ValueError(f"expected videos [N, T, C, H, W], got {tuple(videos.shape)}")
    if videos.shape[1] < MIN_FRAMES:
        raise ValueError(f"FVD needs clips of at least {MIN_FRAMES} frames, got {videos.shape[1]}")
    fn = feature_fn if feature_fn is not None else default_feature_fn(device)
    out = []
    for i in range(0, videos.shape[0], batch_size):
        batch = preprocess_videos(videos[i:i + batch_size], resolution)
        if device is not None:
            batch = batch.to(device)
        out.append(fn(batch).detach().double().cpu().numpy())
    return np.concatenate(out, axis=0)


def gaussian_stats(feats: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Mean [D] and unbiased covariance [D, D] of features [N, D]."""
    feats = np.asarray(feats, dtype=np.float64)
    return feats.mean(axis=0), np.atleast_2d(np.cov(feats, rowvar=False))


def frechet_distance(feats_a: np.ndarray, feats_b: np.ndarray) -> float:
    """Fréchet distance between Gaussians fitted to features [N_a, D] and [N_b, D].

    ||mu_a - mu_b||^2 + tr(S_a + S_b - 2 sqrtm(S_a S_b)); the real part is kept (sqrtm may return
    tiny imaginary parts). With a single sample (no covariance) only the mean term is used, as the
    reference does.
    """
    feats_a, feats_b = np.asarray(feats_a, np.float64), np.asarray(feats_b, np.float64)
    if feats_a.ndim != 2 or feats_b.ndim != 2 or feats_a.shape[1] != feats_b.shape[1]:
        raise ValueError(f"features must be [N, D] with the same D, got {feats_a.shape} and {feats_b.shape}")
    mu_a, mu_b = feats_a.mean(axis=0), feats_b.mean(axis=0)
    mean_term = float(np.square(mu_a - mu_b).sum())
    if feats_a.shape[0] < 2 or feats_b.shape[0] < 2:
        return mean_term
    _, sigma_a = gaussian_stats(feats_a)
    _, sigma_b = gaussian_stats(feats_b)
    root = sqrtm(sigma_a @ sigma_b)
    if isinstance(root, tuple):  # older scipy with disp=False semantics
        root = root[0]
    return float(np.real(mean_term + np.trace(sigma_a + sigma_b - 2.0 * root)))


def fvd(real: torch.Tensor, fake: torch.Tensor, feature_fn: Optional[FeatureFn] = None,
        batch_size: int = FVD_BATCH, device: Optional[torch.device] = None) -> float:
    """FVD between real videos [N, T, C, H, W] and generated videos [N', T, C, H, W], both in [0, 1].

    N' must be a multiple of N (k samples per real clip, ordered as k passes over the real set);
    the real features are tiled k times. Values are clamped to [0, 1]. T >= 10.
    """
    if real.shape[1:] != fake.shape[1:]:
        raise ValueError(f"real {tuple(real.shape)} and fake {tuple(fake.shape)} differ beyond the count")
    if fake.shape[0] % real.shape[0]:
        raise ValueError(f"{fake.shape[0]} generated videos are not a multiple of {real.shape[0]} real ones")
    fn = feature_fn if feature_fn is not None else default_feature_fn(device)
    real_feats = video_features(real.clamp(0, 1), fn, batch_size, device=device)
    fake_feats = video_features(fake.clamp(0, 1), fn, batch_size, device=device)
    real_feats = np.tile(real_feats, (fake.shape[0] // real.shape[0], 1))
    return frechet_distance(real_feats, fake_feats)
