"""Every configuration key the reference reads is mapped by the converter with the reference's
own default, ignored for a stated reason, or refused, so that no key falls back to a wrong
default silently.

The keys and their defaults come from the reference's source (`models.DLP.__init__` and the
training scripts' ``config[...]`` / ``config.get(..., default)`` reads), recorded in
tests/assets/reference_keys.json by scripts/reference_keys.py; the converter's tables are
`lpwm.reference.options.CONSTRUCTOR` and `lpwm.reference.hparams.SCRIPT_KEYS`.
"""
import json
from pathlib import Path

import pytest

from lpwm.config import ConfigError
from lpwm.reference.hparams import REQUIRED, SCRIPT_KEYS, Same, config_from_hparams
from lpwm.reference.options import CONSTRUCTOR, configs_from_model_kwargs

KEYS = json.loads((Path(__file__).parent / "assets" / "reference_keys.json").read_text())
LPWM_SCRIPTS = ("train_lpwm.py", "train_lpwm_accelerate.py")
DLP_SCRIPTS = ("train_dlp.py", "train_dlp_accelerate.py")

# a small dynamic config with every key train_lpwm.py requires (32x32, M = 16, L = 8)
LPWM_BASE = {
    "ds": "balls", "root": "/data", "device": "cpu", "run_prefix": "", "load_model": False,
    "pretrained_path": None, "num_epochs": 10, "eval_epoch_freq": 1, "eval_im_metrics": False,
    "cond_steps": 2, "iou_thresh": 0.2, "topk": 4, "animation_horizon": 10,
    "use_scheduler": False, "scheduler_gamma": 0.95, "warmup_epoch": 1,
    "ch": 3, "image_size": 32, "timestep_horizon": 4, "pad_mode": "zeros", "n_kp_per_patch": 1,
    "n_kp_prior": 16, "n_kp_enc": 8, "patch_size": 8, "anchor_s": 0.25, "learned_feature_dim": 4,
    "context_dim": 7, "dropout": 0.1, "use_resblock": False, "num_res_blocks": 1,
    "scale_std": 0.3, "offset_std": 0.2, "obj_on_alpha": 0.01, "obj_on_beta": 0.01,
    "pint_enc_layers": 1, "pint_enc_heads": 1, "pint_ctx_layers": 1, "pint_ctx_heads": 2,
    "pint_dyn_layers": 1, "pint_dyn_heads": 2, "pint_dim": 64, "predict_delta": False,
    "normalize_rgb": False, "obj_res_from_fc": 4, "obj_ch_mult": [1, 2], "obj_base_ch": 16,
    "obj_final_cnn_ch": 16, "bg_res_from_fc": 8, "bg_ch_mult": [1, 1, 2], "bg_base_ch": 16,
    "bg_final_cnn_ch": 16, "recon_loss_type": "mse", "beta_kl": 0.08, "beta_rec": 1.0,
    "beta_dyn": 0.2, "beta_dyn_rec": 1.0, "kl_balance": 0.01, "num_static_frames": 1,
    "batch_size": 4, "lr": 8e-5, "adam_betas": [0.9, 0.999], "adam_eps": 1e-6,
    "weight_decay": 0.0,
}
# the single-image config train_dlp.py reads: the same without the keys only train_lpwm.py reads
DLP_BASE = {k: v for k, v in LPWM_BASE.items()
            if k not in KEYS["scripts"]["train_lpwm.py"] or k in KEYS["scripts"]["train_dlp.py"]}

# alternative values for the behaviour walk, where the generic rule (flip a bool, add to a
# number) would not give a valid different configuration of the base
ALT = {"pad_mode": "replicate", "features_dist": "categorical", "context_dist": "beta",
       "ctx_pool_mode": "mean", "recon_loss_type": "vgg", "obj_ch_mult": [1, 1],
       "obj_ch_mult_prior": [1, 1], "bg_ch_mult": [1, 2, 2], "patch_size": 4, "image_size": 64,
       "pint_dim": 32, "pint_ctx_heads": 4, "pint_dyn_heads": 4, "anchor_s": 0.5,
       "obj_res_from_fc": 2, "bg_res_from_fc": 4, "n_kp_enc": 4,
       "timestep_horizon": 6, "adam_betas": [0.5, 0.9], "n_kp_prior": 8, "ch": 1}
# keys that matter only together with others: the walk sets these in the base first
DEPENDS = {"action_dim": {"action_condition": True, "action_dim": 3},
           "action_condition": {"action_dim": 3},
           "language_embed_dim": {"language_condition": True, "language_embed_dim": 8},
           "language_max_len": {"language_condition": True, "language_embed_dim": 8},
           "language_condition": {"language_embed_dim": 8},
           "patch_size": {"n_kp_prior": 64}, "image_size": {"n_kp_prior": 64}}
# a small dynamic models.DLP kwargs dict (the constructor's defaults: 64x64, 16 px patches, D = 512)
KW_BASE = {"image_size": 32, "patch_size": 8, "n_kp_prior": 16, "n_kp_enc": 8, "timestep_horizon": 4,
           "pint_dim": 64, "pint_ctx_heads": 2, "pint_dyn_heads": 2, "obj_ch_mult": (1, 2),
           "obj_ch_mult_prior": (1, 2), "bg_ch_mult": (1, 1, 2), "obj_res_from_fc": 4,
           "use_resblock": False, "num_res_blocks": 1, "learned_feature_dim": 4, "context_dim": 7}


def _reference_default(entry: dict, config: dict):
    d = entry["default"]
    return config[d["same_as"]] if isinstance(d, dict) and "same_as" in d else d


def _same_value(a, b) -> bool:
    if isinstance(a, (list, tuple)) and isinstance(b, (list, tuple)):
        return list(a) == list(b)
    return a == b and type(a) is type(b) or (a is None and b is None)


def _alternative(key: str, value):
    if key in ALT:
        return ALT[key]
    if isinstance(value, bool):
        return not value
    if isinstance(value, int):
        return value + 1
    if isinstance(value, float):
        return value * 0.5 + 0.01
    if value is None or isinstance(value, str):
        return f"{value}-other"
    raise AssertionError(f"no alternative value for {key}={value!r}; add one to ALT")


def _names_a_refusal(msg: str, key: str) -> bool:
    """A refusal names the key and says lpwm does not implement the value, or that the
    reference itself rejects it."""
    return key in msg and ("is not implemented in lpwm: " in msg
                           or "is not a value the reference's models.DLP accepts" in msg)


def _convert(h: dict) -> dict:
    return config_from_hparams(h, "test").to_dict()


# --------------------------------------------------------------------- the tables vs the source
def test_constructor_keywords_and_defaults_are_the_references():
    ref = KEYS["constructor"]
    assert set(CONSTRUCTOR) == set(ref)
    wrong = {k: (CONSTRUCTOR[k].default, e["default"]) for k, e in ref.items()
             if not _same_value(CONSTRUCTOR[k].default, e["default"])
             and not (isinstance(e["default"], float) and CONSTRUCTOR[k].default == e["default"])}
    assert not wrong, f"defaults that differ from models.DLP.__init__: {wrong}"
    for name, spec in CONSTRUCTOR.items():
        assert spec.fate in ("map", "ignore"), name
        if spec.fate == "ignore" or spec.supported is not None:
            assert len(spec.why) > 20, f"{name}: no reason given"


@pytest.mark.parametrize("script", sorted(KEYS["scripts"]))
def test_script_keys_and_defaults_are_the_references(script):
    for key, entry in KEYS["scripts"][script].items():
        assert key in SCRIPT_KEYS, f"{script} reads {key!r}, which the converter does not know"
        spec = SCRIPT_KEYS[key]
        if entry["required"]:
            assert spec.default is REQUIRED, f"{script} requires {key!r}"
        elif isinstance(entry["default"], dict):
            assert spec.default == Same(entry["default"]["same_as"]), key
        else:
            assert _same_value(spec.default, entry["default"]), \
                f"{key}: converter default {spec.default!r}, {script} {entry['default']!r}"
        if script in DLP_SCRIPTS:
            assert not spec.lpwm_only, f"{key} is read by {script} too"
    if script in LPWM_SCRIPTS:  # lpwm_only: exactly the keys train_dlp.py does not read
        dlp = set(KEYS["scripts"]["train_dlp.py"])
        for key in KEYS["scripts"][script]:
            assert SCRIPT_KEYS[key].lpwm_only == (key not in dlp), key


@pytest.mark.parametrize("script", sorted(KEYS["model_call"]))
def test_keys_reach_the_constructor_keyword_the_script_passes_them_to(script):
    call = KEYS["model_call"][script]
    passed = {src["key"]: kwarg for kwarg, src in call.items() if "key" in src}
    for key, kwarg in passed.items():
        if key == "num_static_frames":  # the constructor keeps it only as the loss's default
            assert SCRIPT_KEYS[key].target == "loss:n_static_frames"
            assert CONSTRUCTOR["n_static_frames"].fate == "ignore"
        else:
            assert SCRIPT_KEYS[key].target == f"model:{kwarg}", key
    for key, spec in SCRIPT_KEYS.items():
        if spec.target.startswith("model:") and key in KEYS["scripts"][script]:
            assert passed.get(key) == spec.target[6:], f"{script} does not pass {key} to {spec.target}"
    literal = {kwarg: src["value"] for kwarg, src in call.items() if "value" in src}
    assert literal == ({} if script in LPWM_SCRIPTS else {"timestep_horizon": 1})


def test_every_converter_key_is_read_by_the_reference_or_explained():
    read = set().union(*KEYS["scripts"].values())
    for key, spec in SCRIPT_KEYS.items():
        if spec.target == "ignore":
            assert len(spec.why) > 20, f"{key}: ignored without a reason"
        else:
            assert key in read, f"{key} is mapped but no training script reads it"
        if spec.target.startswith("model:"):
            assert spec.target[6:] in CONSTRUCTOR, key
    assert {k for k in SCRIPT_KEYS if k not in read} == {"use_ep_done_mask", "animation_fps"}


# --------------------------------------------------------------------- behaviour, key by key
def _defaulted(script: str):
    return sorted(k for k, e in KEYS["scripts"][script].items()
                  if not e["required"] and SCRIPT_KEYS[k].target != "ignore")


@pytest.mark.parametrize("base_name,script", [("lpwm", "train_lpwm.py"), ("dlp", "train_dlp.py")])
def test_every_script_default_is_applied(base_name, script):
    """Leaving a key out converts exactly like writing the reference's default for it."""
    base = LPWM_BASE if base_name == "lpwm" else DLP_BASE
    for key in _defaulted(script):
        h = {k: v for k, v in base.items() if k != key}
        explicit = {**h, key: _reference_default(KEYS["scripts"][script][key], h)}
        assert _convert(h) == _convert(explicit), key


def test_missing_required_keys_are_named():
    for key in ("lr", "context_dim", "learned_feature_dim"):
        h = {k: v for k, v in LPWM_BASE.items() if k != key}
        with pytest.raises(ConfigError, match=f"missing key.*'{key}'.*train_lpwm.py"):
            config_from_hparams(h)
    # ignored keys are never required
    config_from_hparams({k: v for k, v in LPWM_BASE.items() if SCRIPT_KEYS[k].target != "ignore"})


@pytest.mark.parametrize("key", sorted(k for k in SCRIPT_KEYS if k in KEYS["scripts"]["train_lpwm.py"]))
def test_every_key_changes_the_config_is_ignored_or_is_refused(key):
    spec = SCRIPT_KEYS[key]
    start = {**LPWM_BASE, **DEPENDS.get(key, {})}
    base = _convert(start)
    value = start[key] if key in start else _reference_default(KEYS["scripts"]["train_lpwm.py"][key], start)
    h = {**start, key: _alternative(key, value)}
    target = spec.target.split(":", 1)
    ignored = spec.target == "ignore" or (target[0] == "model" and CONSTRUCTOR[target[1]].fate == "ignore")
    try:
        out = _convert(h)
    except ConfigError as e:
        assert not ignored, f"{key} is ignored but its value was refused: {e}"
        assert _names_a_refusal(str(e), key), str(e)
        return
    assert (out == base) == ignored, f"{key}: ignored={ignored} but the config " \
        f"{'did not change' if out == base else 'changed'}"


@pytest.mark.parametrize("name", sorted(n for n, s in CONSTRUCTOR.items() if s.supported is not None))
def test_unsupported_constructor_values_are_refused_by_name(name):
    spec = CONSTRUCTOR[name]
    value = spec.default
    bad = {"pad_mode": "wrap", "features_dist": "categorical", "attn_norm_type": "ln",
           "filtering_heuristic": "variance", "ctx_dist": "beta", "ctx_pool_mode": "last",
           "n_kp_per_patch": 2, "warmup_n_kp_ratio": 0.35}.get(name, not value)
    with pytest.raises(ConfigError, match=f"{name}={bad!r} is not implemented in lpwm: ."):
        configs_from_model_kwargs({**KW_BASE, name: bad})


@pytest.mark.parametrize("name", sorted(n for n, s in CONSTRUCTOR.items() if s.fate == "map"))
def test_every_constructor_default_is_applied(name):
    """A model_kwargs dict without a keyword means the constructor's default."""
    h = {k: v for k, v in KW_BASE.items() if k != name}
    explicit = {**h, name: KEYS["constructor"][name]["default"]}
    assert _outcome(h) == _outcome(explicit)


def _outcome(kw):
    try:
        return configs_from_model_kwargs(kw)
    except ConfigError as e:  # e.g. the default image_size leaves fewer proposals than patches
        return str(e)


def test_ignored_keys_and_the_done_mask():
    assert _convert({**LPWM_BASE, "use_ep_done_mask": True}) == _convert(LPWM_BASE)
    assert _convert({**LPWM_BASE, "animation_fps": 4}) == _convert(LPWM_BASE)
    assert config_from_hparams({**LPWM_BASE, "ep_done_mask": True}).loss.use_done_mask
    assert not config_from_hparams(LPWM_BASE).loss.use_done_mask
    with pytest.raises(ConfigError, match="ep_done_mask=True is not implemented in lpwm"):
        config_from_hparams({**LPWM_BASE, "ep_done_mask": True, "n_views": 2})


def test_single_image_configs_follow_train_dlp():
    cfg = config_from_hparams(DLP_BASE)
    assert cfg.model.world.horizon == 1 and cfg.model.world.context_dim == 0
    # keys only train_lpwm.py reads do not change a single-image model
    assert _convert({**DLP_BASE, "context_dim": 3, "beta_dyn": 0.5}) == _convert(DLP_BASE)
    with pytest.raises(ConfigError, match="n_views=2 is not implemented in lpwm: .*train_dlp.py"):
        config_from_hparams({**DLP_BASE, "n_views": 2})


KW_ALT = {"learned_bg_feature_dim": 5, "context_dim": 5, "cdim": 1, "n_kp_prior": 8,
          "pad_mode": "replicate", "ctx_pool_mode": "mean", "image_size": 64, "patch_size": 4,
          "anchor_s": 0.5, "obj_res_from_fc": 2, "bg_res_from_fc": 4, "n_kp_enc": 4,
          "obj_ch_mult": (1, 1), "obj_ch_mult_prior": (1, 1), "bg_ch_mult": (1, 2, 2),
          "pint_dim": 32, "pint_ctx_heads": 4, "pint_dyn_heads": 4, "timestep_horizon": 6,
          "global_local_fuse_mode": "concat", "embed_init_std": 0.1}


@pytest.mark.parametrize("name", sorted(CONSTRUCTOR))
def test_every_constructor_keyword_changes_the_model_is_ignored_or_is_refused(name):
    start = {**KW_BASE, **DEPENDS.get(name, {})}
    base = configs_from_model_kwargs(start)
    value = start.get(name, CONSTRUCTOR[name].default)
    alt = KW_ALT[name] if name in KW_ALT else _alternative(name, value)
    try:
        out = configs_from_model_kwargs({**start, name: alt})
    except ConfigError as e:
        assert CONSTRUCTOR[name].fate == "map", f"{name} is ignored but was refused: {e}"
        assert _names_a_refusal(str(e), name), str(e)
        return
    ignored = CONSTRUCTOR[name].fate == "ignore"
    assert (out == base) == ignored, f"{name}: ignored={ignored}, the config " \
        f"{'did not change' if out == base else 'changed'}"
