"""Reference state-dict keys of the context (`ctx_module.*`) and dynamics (`dyn_module.*`)
modules -> parameter names of `lpwm.context.ContextModule` and `lpwm.dynamics.DynamicsModule`.

Leaf names are kept, so the map is mostly a prefix map:

| reference | lpwm |
|---|---|
| `ctx_module.<name>` | `ContextModule.<name>` (same names) |
| `ctx_module.posterior_decoder.context_head.1.*` | `posterior_head.*` (index 0: identity pool) |
| `ctx_module.prior_decoder.context_head.1.*` | `prior_head.*` |
| `ctx_module.{posterior,prior}_decoder.context_head.0.*` | `{posterior,prior}_pool.*` (see below) |
| `dyn_module.particle_projection.bg_features_projection.*` | `tokens.bg_projection.*` |
| `dyn_module.particle_projection.{particle,bg}_embedding` | `{particle,bg}_embedding` |
| `dyn_module.particle_projection.*` | `tokens.*` |
| `dyn_module.particle_transformer.*` | `transformer.*` |
| `dyn_module.particle_decoder.*` | `heads.*` |

The pool keys belong to the pooling ablation; no fixture checks their leaf names. Not mapped
(None): the causal-mask buffers `*.attn.mask` (SDPA masks itself) and
`particles_anchor` (the patch centres, derived from the configuration). The alias copies of the
context module (`encoder_module.ctx_enc.*`, `dyn_module.context_decoder.*`) and every other
prefix are not world-model keys (`map_world_key` raises KeyError for them).
"""
from __future__ import annotations

from collections.abc import Mapping
from typing import Optional

import torch

from lpwm.reference.options import configs_from_model_kwargs  # noqa: F401 (re-exported)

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
