"""Model construction: one factory per ``model.kind``, above every model class.

    from lpwm.models import build_model
    model = build_model(cfg.model)

`MODELS` maps each kind to the factory that builds it from a `ModelConfig`:

| kind   | model                                                                               |
|--------|-------------------------------------------------------------------------------------|
| "lpwm" | `lpwm.world_model.WorldModel` (paper Sec. 4); with language conditioning            |
|        | `lpwm.conditioning.model.LanguageWorldModel`, which embeds instructions and keeps   |
|        | the padding mask                                                                    |
| "dvae" | the patch baseline `lpwm.baselines.dvae.DVAEWorldModel` (paper Sec. 5 "Baselines")  |

Every model has ``compute_loss(batch, loss_cfg, warmup)`` and ``rollout(...)``. The kinds are
the values `lpwm.config.ModelConfig` accepts (`lpwm.config.MODEL_KINDS`). Only this module
imports the model classes to choose between them; they never import it.
"""
from __future__ import annotations

from collections.abc import Callable

from torch import nn

from lpwm.baselines.dvae import DVAEWorldModel
from lpwm.conditioning.model import LanguageWorldModel
from lpwm.config import ModelConfig
from lpwm.world_model import WorldModel


def _lpwm(cfg: ModelConfig) -> WorldModel:
    if cfg.world.language_dim > 0 and cfg.world.horizon > 1:
        return LanguageWorldModel(cfg)
    return WorldModel(cfg)


MODELS: dict[str, Callable[[ModelConfig], nn.Module]] = {
    "lpwm": _lpwm,
    "dvae": DVAEWorldModel,
}


def build_model(cfg: ModelConfig) -> nn.Module:
    """The model `cfg` describes, with freshly initialised weights (`MODELS`)."""
    factory = MODELS.get(cfg.kind)
    if factory is None:
        raise ValueError(f"model.kind={cfg.kind!r}: expected one of {sorted(MODELS)}")
    return factory(cfg)
