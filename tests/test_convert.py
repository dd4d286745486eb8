"""The converter reads every reference config and rejects bad keys by name."""
import json

import pytest
import torch

from lpwm.config import ConfigError
from lpwm.reference.convert import config_from_hparams, convert_key, load_reference_checkpoint
from lpwm.presets import PAPER_DIR
from lpwm.reference.fixtures import reference_case_dir

CONFIGS = PAPER_DIR  # the reference's configs/*.json, shipped as the paper presets


def _configs():
    return sorted(CONFIGS.glob("*.json")) if CONFIGS.is_dir() else []


@pytest.mark.skipif(not _configs(), reason="reference configs not found")
@pytest.mark.parametrize("path", _configs(), ids=lambda p: p.stem)
def test_every_reference_config_converts(path):
    h = json.loads(path.read_text())
    cfg = config_from_hparams(h, path.name)
    p = cfg.model.particles
    assert p.image_size == h["image_size"] and p.patch_size == h["patch_size"]
    assert p.n_render == h["n_kp_enc"] and cfg.model.world.horizon == h["timestep_horizon"]
    assert cfg.loss.use_done_mask is False  # the reference's runs never applied it
    assert cfg.train.lr == pytest.approx(h["lr"])


def test_unknown_and_unsupported_keys_are_named():
    if not _configs():
        pytest.skip("reference configs not found")
    h = json.loads(_configs()[0].read_text())
    with pytest.raises(ConfigError, match="bogus_key"):
        config_from_hparams({**h, "bogus_key": 1})
    with pytest.raises(ConfigError, match="features_dist"):
        config_from_hparams({**h, "features_dist": "categorical"})
    h2 = dict(h)
    del h2["image_size"]
    with pytest.raises(ConfigError, match="image_size"):
        config_from_hparams(h2)


def test_key_mapping():
    assert convert_key("encoder_module.particle_enc.prior_encoder.enc.conv_in.weight") == \
        "encoder.prior_encoder.enc.conv_in.weight"
    assert convert_key("prior_module.enc.conv_in.weight") is None  # alias
    assert convert_key("decoder_module.bg_dec.cnn.conv_out.bias") == "decoder.bg_dec.cnn.conv_out.bias"
    with pytest.raises(KeyError):
        convert_key("something.else")


def test_pth_checkpoint_round_trip(tmp_path):
    case = reference_case_dir("dlp")
    from lpwm.reference.fixtures import load_state_dict_npz
    sd = load_state_dict_npz(case)
    torch.save(sd, tmp_path / "model.pth")
    kw = json.loads((case / "config.json").read_text())["model_kwargs"]
    hp = {k: v for k, v in kw.items() if k not in ("cdim", "n_views", "obj_on_min", "obj_on_max",
                                                 "n_static_frames", "ctx_dist", "causal_ctx")}
    hp["context_dist"] = "gauss"
    (tmp_path / "hparams.json").write_text(json.dumps(hp))
    model, cfg = load_reference_checkpoint(tmp_path / "model.pth", tmp_path / "hparams.json")
    got = model.state_dict()["encoder.particle_attribute_enc.xy_head.0.weight"]
    ref = sd["encoder_module.particle_enc.particle_attribute_enc.xy_head.0.weight"]
    assert torch.equal(got, ref)
