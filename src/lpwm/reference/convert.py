"""Converter from the reference implementation's checkpoints and configs to lpwm.

- `convert_state_dict(ref_sd)`: reference `models.DLP.state_dict()` keys -> `WorldModel` keys.
  Alias copies (the context module under three names, the proposal CNN under three) are read
  once; constant buffers (priors, patch centres) are rebuilt from the config.
- `config_from_hparams(h)` (`lpwm.reference.hparams`): a reference `hparams.json` /
  `configs/*.json` dict -> `LpwmConfig`. Every key is mapped with the training script's default,
  ignored for a stated reason (paths, devices, logging), or refused with an error naming it.
- `load_reference_checkpoint(pth, hparams)`: both, for the authors' released `.pth` files,
  read with `torch.load(weights_only=True)`.
"""
from __future__ import annotations

from collections.abc import Mapping
from pathlib import Path

import torch

from lpwm.reference.hparams import config_from_hparams, config_from_hparams_file  # noqa: F401
from lpwm.reference.world_keys import is_world_key, map_world_key
from lpwm.safety import load_torch_state_dict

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


def load_reference_checkpoint(pth: str | Path, hparams: str | Path):
    """(model, config) from a reference checkpoint `.pth` and its `hparams.json`."""
    from lpwm.models import build_model
    cfg = config_from_hparams_file(hparams)
    obj = load_torch_state_dict(pth, "reference checkpoint", ValueError)
    if isinstance(obj, dict) and "model" in obj and isinstance(obj["model"], dict):
        obj = obj["model"]
    if not isinstance(obj, dict):
        raise ValueError(f"{pth}: expected a state dict (a mapping of tensors)")
    model = build_model(cfg.model)
    load_reference_weights(model, obj)
    return model, cfg
