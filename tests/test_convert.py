"""The converter reads every reference config, fills what the reference's training script fills,
rejects bad keys by name, and loads reference checkpoints (the key walk: test_convert_keys.py)."""
import json

import pytest
import torch

from lpwm.config import ConfigError
from lpwm.presets import PAPER_DIR
from lpwm.reference.convert import config_from_hparams, convert_key, load_reference_checkpoint
from lpwm.reference.fixtures import load_state_dict_npz, reference_case_dir
from lpwm.reference.hparams import REQUIRED, SCRIPT_KEYS
from lpwm.reference.options import configs_from_model_kwargs

CONFIGS = PAPER_DIR  # the reference's configs/*.json, shipped as the paper presets
TRAINING = {"recon_loss_type": "mse", "beta_kl": 0.08, "beta_rec": 1.0, "beta_dyn": 0.2,
            "beta_dyn_rec": 1.0, "kl_balance": 0.01, "num_static_frames": 1, "batch_size": 2,
            "lr": 8e-5, "adam_betas": [0.9, 0.999], "adam_eps": 1e-6, "weight_decay": 0.0}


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
    # train_lpwm.py / train_dlp.py read beta_obj as config.get('beta_obj', 0.0)
    assert cfg.loss.beta_obj == h.get("beta_obj", 0.0)
    assert (p.use_resblock, p.num_res_blocks, p.cnn_mid_blocks) == (False, 1, False)


@pytest.mark.parametrize("name", ["balls", "balls_occlusion"])
def test_configs_without_beta_obj_have_no_transparency_regulariser(name):
    path = CONFIGS / f"{name}.json"
    if not path.is_file():
        pytest.skip("reference configs not found")
    h = json.loads(path.read_text())
    assert "beta_obj" not in h
    assert config_from_hparams(h).loss.beta_obj == 0.0


def test_unknown_keys_and_bad_values_are_named():
    if not _configs():
        pytest.skip("reference configs not found")
    h = json.loads((CONFIGS / "ogbench.json").read_text())
    with pytest.raises(ConfigError, match="bogus_key"):
        config_from_hparams({**h, "bogus_key": 1})
    h2 = dict(h)
    del h2["image_size"]
    with pytest.raises(ConfigError, match="missing key.*image_size"):
        config_from_hparams(h2)


# each refused option: its key and value, what it is, and that lpwm does not implement it
REFUSED = [("ctx_pool_mode", "last", "pools its output tokens"),
           ("ctx_pool_mode", "token", "a single token's output"),
           ("ctx_pool_mode", "mlp", "an MLP over all tokens"),
           ("context_dist", "beta", "distribution of the latent actions"),
           ("context_dist", "categorical", "distribution of the latent actions"),
           ("features_dist", "categorical", "distribution of the particles' and background's"),
           ("n_kp_per_patch", 2, "keypoint proposals per patch"),
           ("recon_loss_type", "l1", "for any value other than 'mse' and 'vgg'"),
           ("null_action_embed", True, "clips without them"),
           ("random_action_condition", True, "uniform noise as actions")]


@pytest.mark.skipif(not _configs(), reason="reference configs not found")
@pytest.mark.parametrize("key,value,what", REFUSED, ids=lambda v: str(v)[:12])
def test_refused_options_say_what_they_are(key, value, what):
    h = json.loads((CONFIGS / "ogbench.json").read_text())
    with pytest.raises(ConfigError) as e:
        config_from_hparams({**h, key: value}, "ogbench.json")
    msg = str(e.value)
    assert msg.startswith(f"ogbench.json: {key}={value!r} is not implemented in lpwm: ")
    assert what in msg


@pytest.mark.skipif(not _configs(), reason="reference configs not found")
@pytest.mark.parametrize("value", ["max", "attn"])  # attn: lpwm's own pooling ablation
def test_values_the_reference_rejects_are_refused(value):
    h = json.loads((CONFIGS / "ogbench.json").read_text())
    msg = f"ctx_pool_mode='{value}' is not a value the reference's models.DLP accepts"
    with pytest.raises(ConfigError, match=msg):
        config_from_hparams({**h, "ctx_pool_mode": value})
    with pytest.raises(ConfigError, match=msg):  # models.DLP asserts it in single-image models too
        configs_from_model_kwargs({"timestep_horizon": 1, "ctx_pool_mode": value})


@pytest.mark.skipif(not _configs(), reason="reference configs not found")
def test_refused_combinations():
    h = json.loads((CONFIGS / "ogbench.json").read_text())  # goal-conditioned
    with pytest.raises(ConfigError, match="normalize_rgb=True is not implemented.*goal"):
        config_from_hparams({**h, "normalize_rgb": True})
    with pytest.raises(ConfigError, match="context_dim=0 is not implemented.*no latent actions"):
        config_from_hparams({**h, "context_dim": 0})
    with pytest.raises(ConfigError, match="n_kp_prior=16 is not implemented.*patches"):
        config_from_hparams({**h, "n_kp_prior": 16})


def test_key_mapping():
    assert convert_key("encoder_module.particle_enc.prior_encoder.enc.conv_in.weight") == \
        "encoder.prior_encoder.enc.conv_in.weight"
    assert convert_key("prior_module.enc.conv_in.weight") is None  # alias
    assert convert_key("decoder_module.bg_dec.cnn.conv_out.bias") == "decoder.bg_dec.cnn.conv_out.bias"
    with pytest.raises(KeyError):
        convert_key("something.else")


def hparams_for_case(kw: dict) -> dict:
    """The training-script config that builds a fixture's `models.DLP(**kwargs)`."""
    dynamic = kw.get("timestep_horizon", 10) > 1
    h = {}
    for key, spec in SCRIPT_KEYS.items():
        if spec.target.startswith("model:") and (dynamic or not spec.lpwm_only) \
                and spec.target[6:] in kw:
            h[key] = kw[spec.target[6:]]
    h.update({k: v for k, v in TRAINING.items() if dynamic or not SCRIPT_KEYS[k].lpwm_only})
    missing = [k for k, s in SCRIPT_KEYS.items() if s.default is REQUIRED and s.target != "ignore"
               and (dynamic or not s.lpwm_only) and k not in h]
    assert not missing, missing
    return h


@pytest.mark.parametrize("name", ["dlp", "lpwm_resblock", "lpwm_fc_proj", "lpwm_normrgb"])
def test_pth_checkpoint_round_trip(tmp_path, name):
    case = reference_case_dir(name)
    sd = load_state_dict_npz(case)
    torch.save(sd, tmp_path / "model.pth")
    kw = json.loads((case / "config.json").read_text())["model_kwargs"]
    (tmp_path / "hparams.json").write_text(json.dumps(hparams_for_case(kw)))
    model, cfg = load_reference_checkpoint(tmp_path / "model.pth", tmp_path / "hparams.json")
    p = cfg.model.particles
    assert (p.use_resblock, p.num_res_blocks, p.cnn_mid_blocks, p.normalize_rgb) == \
        (kw["use_resblock"], kw["num_res_blocks"], kw["cnn_mid_blocks"], kw["normalize_rgb"])
    got = model.state_dict()["encoder.particle_attribute_enc.xy_head.0.weight"]
    ref = sd["encoder_module.particle_enc.particle_attribute_enc.xy_head.0.weight"]
    assert torch.equal(got, ref)
