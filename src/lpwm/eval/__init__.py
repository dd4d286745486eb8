"""Evaluation and generation from trained checkpoints (docs/reference.md §6).

- `lpwm.eval.protocol`: the paper's video-prediction protocol (PSNR / SSIM / LPIPS on the
  predicted frames, FVD of sampled clips) and the copy-last-frame baseline; `lpwm eval`.
- `lpwm.eval.generate`: rollout videos with ground-truth, latent-action and sampled panels;
  `lpwm generate`.
- `lpwm.eval.loading`: a checkpoint (or run folder) -> (model, config).
- `lpwm.eval.cli`: the commands `lpwm eval`, `lpwm generate`, `lpwm viz` and `lpwm report`.
"""
