"""Converter from the reference implementation's checkpoints and configs to lpwm.

- `convert_state_dict(ref_sd)`: reference `models.DLP.state_dict()` keys -> `WorldModel` keys.
  Alias copies (the context module under three names, the proposal CNN under three) are read
  once; constant buffers (priors, patch centres) are rebuilt from the config.
- `config_from_hparams(h)`: a reference `hparams.json` / `configs/*.json` dict -> `LpwmConfig`.
  Every key is either mapped, known to be irrelevant here (paths, devices, logging), or rejected
  with an error naming it.
- `load_reference_checkpoint(pth, hparams)`: both, for the authors' released `.pth` files,
  read with `torch.load(weights_only=True)`.
"""
from __future__ import annotations

import json
from pathlib import Path
from typing import Mapping

import torch

from lpwm.config import (ConfigError, DataConfig, LossConfig, LpwmConfig, ModelConfig,
                         TrainConfig)
from lpwm.reference.world_keys import configs_from_model_kwargs, is_world_key, map_world_key

_SKIP_EXACT = {"logvar_kp", "mu_scale_prior", "logvar_scale_p", "logvar_offset_p", "obj_on_a_p",
               "obj_on_b_p", "encoder_module.scale_anchor", "encoder_module.patch_centers",
               "encoder_module.particle_enc.patch_centers", "encoder_module.particle_enc.mu_scale_prior",
               "encoder_module.particle_inter_enc.particles_anchor"}
_SKIP_PREFIX = ("prior_module.", "encoder_module.prior_encoder.", "encoder_module.ctx_enc.",
                "dyn_module.context_decoder.")
_RENAMES = (("encoder_module.particle_enc.", "encoder."), ("encoder_module.bg_encoder.", "encoder.bg_encoder."),
            ("encoder_module.particle_inter_enc.", "encoder.particle_inter_enc."),
            ("decoder_module.", "decoder."))


def convert_key(key: str) -> str | None:
    """One reference key -> the lpwm key, or None when it is an alias or a rebuilt constant."""
    if key in _SKIP_EXACT or key.startswith(_SKIP_PREFIX) or key.endswith(".attn.mask"):
        return None
    if is_world_key(key):
        mapped = map_world_key(key)
        if mapped is None:
            return None
        return ("context." if mapped[0] == "ctx" else "dynamics.") + mapped[1]
    for old, new in _RENAMES:
        if key.startswith(old):
            return new + key[len(old):]
    raise KeyError(f"{key}: unknown reference state-dict key")


def convert_state_dict(ref: Mapping[str, torch.Tensor]) -> dict[str, torch.Tensor]:
    out = {}
    for k, v in ref.items():
        nk = convert_key(k)
        if nk is not None:
            out[nk] = torch.as_tensor(v).float() if torch.as_tensor(v).is_floating_point() else torch.as_tensor(v)
    return out


def load_reference_weights(model: torch.nn.Module, ref: Mapping[str, torch.Tensor]) -> None:
    """Load a reference state dict into `model` (strict both ways, with a clear message)."""
    sd = convert_state_dict(ref)
    own = model.state_dict()
    missing = sorted(set(own) - set(sd))
    extra = sorted(set(sd) - set(own))
    if missing or extra:
        raise ValueError(f"reference weights do not fit this model: missing {missing[:8]}"
                         f"{'...' if len(missing) > 8 else ''}, unexpected {extra[:8]}"
                         f"{'...' if len(extra) > 8 else ''}")
    for k, v in sd.items():
        if own[k].shape != v.shape:
            raise ValueError(f"{k}: reference shape {tuple(v.shape)} != model shape {tuple(own[k].shape)}")
    model.load_state_dict(sd, strict=True)


# ------------------------------------------------------------------------------ configs
# hparams keys that do not describe the model or its training here
_IGNORED = {"ds", "root", "device", "run_prefix", "load_model", "pretrained_path", "start_epoch",
            "num_epochs", "eval_epoch_freq", "topk", "animation_horizon", "cond_steps",
            "eval_im_metrics", "ctx_for_eval", "animation_fps", "iou_thresh", "use_scheduler",
            "scheduler_gamma", "n_fg_categories", "n_fg_classes", "n_bg_categories",
            "n_bg_classes", "n_ctx_categories", "n_ctx_classes", "random_action_dim", "ch",
            "warmup_epoch", "cnn_mid_blocks", "num_res_blocks", "use_resblock"}
_MODEL_KEYS = {"image_size", "patch_size", "n_kp_per_patch", "n_kp_prior", "n_kp_enc", "anchor_s",
               "scale_std", "offset_std", "obj_on_alpha", "obj_on_beta", "normalize_rgb",
               "learned_feature_dim", "learned_bg_feature_dim", "context_dim", "ctx_pool_mode",
               "action_condition", "action_dim", "null_action_embed", "image_goal_condition",
               "language_condition", "language_embed_dim", "language_max_len",
               "obj_res_from_fc", "obj_ch_mult_prior", "obj_ch_mult", "obj_base_ch",
               "obj_final_cnn_ch", "bg_res_from_fc", "bg_ch_mult", "bg_base_ch", "bg_final_cnn_ch",
               "pad_mode", "mlp_hidden_dim", "timestep_horizon", "predict_delta", "dropout",
               "pint_enc_layers", "pint_enc_heads", "pint_ctx_layers", "pint_ctx_heads",
               "pint_dyn_layers", "pint_dyn_heads", "pint_dim", "n_views", "features_dist",
               "context_dist", "random_action_condition"}
_LOSS_KEYS = {"recon_loss_type", "beta_kl", "beta_rec", "kl_balance", "beta_obj", "beta_dyn",
              "beta_dyn_rec", "num_static_frames", "use_ep_done_mask"}
_TRAIN_KEYS = {"batch_size", "lr", "adam_betas", "adam_eps", "weight_decay"}


def config_from_hparams(h: Mapping, source: str = "hparams") -> LpwmConfig:
    """Reference config dict (configs/*.json keys) -> LpwmConfig. Unknown keys and unsupported
    values raise ConfigError naming the key."""
    unknown = sorted(set(h) - _IGNORED - _MODEL_KEYS - _LOSS_KEYS - _TRAIN_KEYS)
    if unknown:
        raise ConfigError(f"{source}: unknown reference key(s) {unknown}")
    for key, ok in (("features_dist", "gauss"), ("context_dist", "gauss")):
        if h.get(key, ok) != ok:
            raise ConfigError(f"{source}: {key}={h[key]!r} is not supported (only {ok!r})")
    for key in ("random_action_condition", "null_action_embed"):
        if h.get(key, False):
            raise ConfigError(f"{source}: {key}=true is not supported")
    if h.get("use_resblock", False) or h.get("cnn_mid_blocks", False) or h.get("num_res_blocks", 1) != 1:
        raise ConfigError(f"{source}: use_resblock/cnn_mid_blocks/num_res_blocks other than the "
                          f"paper's (false, false, 1) are not supported")
    kw = dict(h)
    kw.setdefault("cdim", h.get("ch", 3))
    if int(h.get("timestep_horizon", 1)) <= 1:  # single-image DLP: no transformers to size
        for k, v in (("pint_dim", 128), ("pint_ctx_layers", 1), ("pint_ctx_heads", 1),
                     ("pint_dyn_layers", 1), ("pint_dyn_heads", 1)):
            kw.setdefault(k, v)
    kw["img_goal_condition"] = h.get("image_goal_condition", False)
    missing = [k for k in ("image_size", "patch_size", "n_kp_prior", "n_kp_enc", "anchor_s",
                           "learned_feature_dim", "pint_dim", "mlp_hidden_dim") if k not in kw]
    if missing:
        raise ConfigError(f"{source}: missing required key(s) {missing}")
    try:
        particles, world = configs_from_model_kwargs(kw)
    except KeyError as e:
        raise ConfigError(f"{source}: missing key {e.args[0]!r}") from e
    if "language_max_len" not in h:
        world.language_max_len = 32
    loss = LossConfig(recon=h.get("recon_loss_type", "mse"), beta_rec=float(h.get("beta_rec", 1.0)),
                      beta_kl=float(h.get("beta_kl", 0.08)), beta_dyn=float(h.get("beta_dyn", 0.2)),
                      beta_obj=float(h.get("beta_obj", 0.08)), kl_balance=float(h.get("kl_balance", 0.01)),
                      beta_dyn_rec=float(h.get("beta_dyn_rec", 1.0)),
                      n_static_frames=int(h.get("num_static_frames", 1)),
                      # the reference never applied the done mask (docs/reference.md §4)
                      use_done_mask=False)
    train = TrainConfig(lr=float(h.get("lr", 8e-5)),
                        adam_betas=tuple(float(b) for b in h.get("adam_betas", (0.9, 0.999))),
                        adam_eps=float(h.get("adam_eps", 1e-6)),
                        weight_decay=float(h.get("weight_decay", 0.0)))
    cfg = LpwmConfig(model=ModelConfig(particles=particles, world=world), loss=loss,
                     data=DataConfig(batch_size=int(h.get("batch_size", 4))), train=train)
    try:
        return cfg.validate()
    except ConfigError as e:
        raise ConfigError(f"{source}: {e}") from e


def config_from_hparams_file(path: str | Path) -> LpwmConfig:
    path = Path(path)
    try:
        h = json.loads(path.read_text())
    except (OSError, json.JSONDecodeError) as e:
        raise ConfigError(f"{path}: cannot read ({e})") from e
    return config_from_hparams(h, str(path))


def load_reference_checkpoint(pth: str | Path, hparams: str | Path):
    """(model, config) from a reference checkpoint `.pth` and its `hparams.json`."""
    from lpwm.world_model import build_model
    cfg = config_from_hparams_file(hparams)
    obj = torch.load(pth, map_location="cpu", weights_only=True)
    if isinstance(obj, dict) and "model" in obj and isinstance(obj["model"], dict):
        obj = obj["model"]
    if not isinstance(obj, dict):
        raise ValueError(f"{pth}: expected a state dict (a mapping of tensors)")
    model = build_model(cfg.model)
    load_reference_weights(model, obj)
    return model, cfg
