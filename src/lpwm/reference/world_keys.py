"""Reference state-dict keys of the context (`ctx_module.*`) and dynamics (`dyn_module.*`)
modules -> parameter names of `lpwm.context.ContextModule` and `lpwm.dynamics.DynamicsModule`.

Leaf names are kept, so the map is mostly a prefix map:

| reference | lpwm |
|---|---|
| `ctx_module.<name>` | `ContextModule.<name>` (same names) |
| `ctx_module.posterior_decoder.context_head.1.*` | `posterior_head.*` (index 0: identity pool) |
| `ctx_module.prior_decoder.context_head.1.*` | `prior_head.*` |
| `ctx_module.{posterior,prior}_decoder.context_head.0.*` | `{posterior,prior}_pool.*` (pooling ablation; no fixture checks the leaf names) |
| `dyn_module.particle_projection.bg_features_projection.*` | `tokens.bg_projection.*` |
| `dyn_module.particle_projection.{particle,bg}_embedding` | `{particle,bg}_embedding` |
| `dyn_module.particle_projection.*` | `tokens.*` |
| `dyn_module.particle_transformer.*` | `transformer.*` |
| `dyn_module.particle_decoder.*` | `heads.*` |

Not mapped (None): the causal-mask buffers `*.attn.mask` (SDPA masks itself) and
`particles_anchor` (the patch centres, derived from the configuration). The alias copies of the
context module (`encoder_module.ctx_enc.*`, `dyn_module.context_decoder.*`) and every other
prefix are not world-model keys (`map_world_key` raises KeyError for them).
"""
from __future__ import annotations

from typing import Mapping, Optional

import torch

from lpwm.config import ParticleConfig, WorldConfig

_CTX_RENAMES = (("posterior_decoder.context_head.1.", "posterior_head."),
                ("prior_decoder.context_head.1.", "prior_head."),
                ("posterior_decoder.context_head.0.", "posterior_pool."),
                ("prior_decoder.context_head.0.", "prior_pool."))
_DYN_RENAMES = (("particle_projection.bg_features_projection.", "tokens.bg_projection."),
                ("particle_projection.particle_embedding", "particle_embedding"),
                ("particle_projection.bg_embedding", "bg_embedding"),
                ("particle_projection.", "tokens."),
                ("particle_transformer.", "transformer."),
                ("particle_decoder.", "heads."))
_ALIAS_PREFIXES = ("encoder_module.ctx_enc.", "dyn_module.context_decoder.")


def is_world_key(key: str) -> bool:
    """True for canonical `ctx_module.*` / `dyn_module.*` keys (not the alias copies)."""
    return key.startswith(("ctx_module.", "dyn_module.")) and not key.startswith(_ALIAS_PREFIXES)


def map_world_key(key: str) -> Optional[tuple[str, str]]:
    """`ctx_module.pte.head.head.weight` -> ("ctx", "pte.head.head.weight"); None for keys that
    have no lpwm parameter (module docstring). KeyError for keys outside the world model."""
    if not is_world_key(key):
        raise KeyError(f"{key}: not a ctx_module/dyn_module key of the reference")
    module, rest = key.split(".", 1)
    if rest == "particles_anchor" or rest.endswith(".attn.mask"):
        return None
    for old, new in (_CTX_RENAMES if module == "ctx_module" else _DYN_RENAMES):
        if rest.startswith(old):
            rest = new + rest[len(old):]
            break
    return ("ctx" if module == "ctx_module" else "dyn"), rest


def world_state_dicts(reference: Mapping[str, torch.Tensor]
                      ) -> tuple[dict[str, torch.Tensor], dict[str, torch.Tensor]]:
    """Split a full reference state dict into (context, dynamics) state dicts with lpwm names."""
    out: dict[str, dict[str, torch.Tensor]] = {"ctx": {}, "dyn": {}}
    for key, value in reference.items():
        if not is_world_key(key):
            continue
        mapped = map_world_key(key)
        if mapped is not None:
            out[mapped[0]][mapped[1]] = torch.as_tensor(value)
    return out["ctx"], out["dyn"]


def load_world_weights(ctx: torch.nn.Module, dyn: torch.nn.Module,
                       reference: Mapping[str, torch.Tensor]) -> None:
    """Load the reference's context and dynamics weights (strict: every parameter and
    persistent buffer must be covered, and nothing may be left over)."""
    ctx_sd, dyn_sd = world_state_dicts(reference)
    ctx.load_state_dict(ctx_sd, strict=True)
    dyn.load_state_dict(dyn_sd, strict=True)


def configs_from_model_kwargs(kw: Mapping) -> tuple[ParticleConfig, WorldConfig]:
    """ParticleConfig and WorldConfig from a reference `models.DLP(**model_kwargs)` dict
    (`<case>/config.json -> model_kwargs`). Missing keys take the reference's defaults."""
    image_size, patch_size = kw["image_size"], kw["patch_size"]
    n_patches = kw.get("n_kp_per_patch", 1) * (image_size // patch_size) ** 2
    horizon = kw.get("timestep_horizon", 1)
    particles = ParticleConfig(
        image_size=image_size, channels=kw.get("cdim", 3), patch_size=patch_size,
        n_particles=min(n_patches, kw["n_kp_prior"]), n_render=kw["n_kp_enc"],
        anchor_s=kw["anchor_s"], feat_dim=kw["learned_feature_dim"],
        bg_feat_dim=kw.get("learned_bg_feature_dim") or kw["learned_feature_dim"],
        obj_res_from_fc=kw["obj_res_from_fc"], obj_ch_mult_prior=tuple(kw["obj_ch_mult_prior"]),
        obj_ch_mult=tuple(kw["obj_ch_mult"]), obj_base_ch=kw["obj_base_ch"],
        obj_final_cnn_ch=kw["obj_final_cnn_ch"], bg_res_from_fc=kw["bg_res_from_fc"],
        bg_ch_mult=tuple(kw["bg_ch_mult"]), bg_base_ch=kw["bg_base_ch"],
        bg_final_cnn_ch=kw["bg_final_cnn_ch"], mlp_hidden_dim=kw["mlp_hidden_dim"],
        enc_layers=kw.get("pint_enc_layers", 1), enc_heads=kw.get("pint_enc_heads", 1),
        pad_mode=kw.get("pad_mode", "zeros"), normalize_rgb=kw.get("normalize_rgb", False),
        scale_std=kw.get("scale_std", 0.3), offset_std=kw.get("offset_std", 0.2),
        obj_on_alpha=kw.get("obj_on_alpha", 0.01), obj_on_beta=kw.get("obj_on_beta", 0.01),
        obj_on_min=float(kw.get("obj_on_min", 1e-4)), obj_on_max=float(kw.get("obj_on_max", 100)),
        n_views=kw.get("n_views", 1))
    world = WorldConfig(
        horizon=horizon, context_dim=kw.get("context_dim", 7) if horizon > 1 else 0,
        dim=kw["pint_dim"], ctx_layers=kw["pint_ctx_layers"], ctx_heads=kw["pint_ctx_heads"],
        dyn_layers=kw["pint_dyn_layers"], dyn_heads=kw["pint_dyn_heads"],
        dropout=kw.get("dropout", 0.1), ctx_pool=kw.get("ctx_pool_mode", "none"),
        predict_delta=kw.get("predict_delta", False),
        action_dim=kw.get("action_dim", 0) if kw.get("action_condition") else 0,
        language_dim=kw.get("language_embed_dim", 0) if kw.get("language_condition") else 0,
        language_max_len=kw.get("language_max_len", 64),
        goal_condition=bool(kw.get("img_goal_condition", False)),
        language_padding_mask=False, text_encoder="precomputed")  # the reference: no mask
    return particles, world
