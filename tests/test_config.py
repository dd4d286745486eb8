import json

import pytest

from lpwm.config import ConfigError, LpwmConfig, apply_overrides
from lpwm.presets import get_preset


def test_presets_round_trip_json():
    for name in ("tiny", "tiny-dlp", "small", "small-dlp", "bench-small"):
        cfg = get_preset(name)
        again = LpwmConfig.from_dict(json.loads(cfg.to_json()))
        assert again == cfg


def test_unknown_key_is_named():
    d = get_preset("tiny").to_dict()
    d["model"]["particles"]["patch_sise"] = 8
    with pytest.raises(ConfigError, match="model.particles.patch_sise"):
        LpwmConfig.from_dict(d)


def test_bad_type_and_value_rejected():
    d = get_preset("tiny").to_dict()
    d["train"]["steps"] = "many"
    with pytest.raises(ConfigError, match="train.steps"):
        LpwmConfig.from_dict(d)
    with pytest.raises(ConfigError, match="patch_size"):
        apply_overrides(get_preset("tiny"), ["model.particles.patch_size=7"])


def test_overrides_apply():
    cfg = apply_overrides(get_preset("tiny"), ["train.lr=0.01", "model.world.horizon=6"])
    assert cfg.train.lr == 0.01 and cfg.model.world.horizon == 6
    with pytest.raises(ConfigError, match="unknown key"):
        apply_overrides(cfg, ["train.nope=1"])


def test_every_model_kind_the_config_accepts_is_built():
    from lpwm.config import MODEL_KINDS
    from lpwm.models import MODELS, build_model

    assert set(MODELS) == set(MODEL_KINDS)
    with pytest.raises(ConfigError, match="model.kind"):
        apply_overrides(get_preset("tiny"), ["model.kind=vqvae"])
    for kind, preset in (("lpwm", "tiny"), ("dvae", "dvae-tiny")):
        cfg = get_preset(preset)
        assert cfg.model.kind == kind
        assert type(build_model(cfg.model)).__name__ == {"lpwm": "WorldModel", "dvae": "DVAEWorldModel"}[kind]
