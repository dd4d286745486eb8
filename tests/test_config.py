import json

import pytest

from lpwm.config import ConfigError, LpwmConfig, apply_overrides
from lpwm.presets import get_preset


def test_presets_round_trip_json():
    for name in ("tiny", "tiny-dlp", "tiny-reference", "small", "small-dlp", "small-reference",
                 "bench-small"):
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


@pytest.mark.parametrize("sets, match", [
    (["model.particles.obj_res_from_fc=16"], r"obj_res_from_fc=16 must be the glimpse side .*8 px"),
    (["model.particles.obj_res_from_fc=3"], r"obj_res_from_fc=3 must be"),
    (["model.particles.bg_res_from_fc=64"], r"bg_res_from_fc=64 must be image_size=32 divided"),
])
def test_decoder_sizes_that_cannot_be_built_are_named(sets, match):
    """The glimpse and background decoders upsample from *_res_from_fc by powers of 2 (tiny:
    8-px glimpses from 8x8, the 32x32 background from 16x16)."""
    with pytest.raises(ConfigError, match=match):
        apply_overrides(get_preset("tiny"), sets)
    for name in ("tiny", "small", "bench-small", "tiny-reference"):  # the presets are buildable
        cfg = get_preset(name).model.particles
        assert cfg.obj_res_from_fc <= cfg.glimpse_size and cfg.bg_res_from_fc <= cfg.image_size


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
