"""The reference's configuration files (configs/*.json, a run's hparams.json) -> `LpwmConfig`.

A reference run reads its config in its training script: train_lpwm.py for dynamic models
(timestep_horizon > 1), train_dlp.py for single-image DLP (it builds timestep_horizon=1 and
reads fewer keys); the accelerate variants read the same keys. Each script reads a key either
as ``config[key]`` (the run fails without it) or as ``config.get(key, default)``, and passes it
to `models.DLP` or to the loss. `SCRIPT_KEYS` records, for every key either script reads (and
the one more key the official configs carry), exactly that, and where it goes in lpwm:

- ``model``: a `models.DLP` keyword, handed on to `lpwm.reference.options` (its values are
  checked there);
- ``loss`` / ``train`` / ``data``: a field of `LossConfig` / `TrainConfig` / `DataConfig`;
- ``ignore``: it changes nothing lpwm builds (paths, logging, evaluation, the schedule), with
  the reason.

`config_from_hparams` requires the keys the script requires (except ignored ones), fills the
others with the script's defaults, and refuses unknown keys and unsupported values by name.
"""
from __future__ import annotations

import json
from collections.abc import Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from lpwm.config import ConfigError, DataConfig, LossConfig, LpwmConfig, ModelConfig, TrainConfig
from lpwm.reference.options import configs_from_model_kwargs, refusal

REQUIRED = object()  # the script reads the key as config[key]


@dataclass(frozen=True)
class Same:
    """A default that is another key's value (``config.get(key, config[other])``)."""

    key: str


@dataclass(frozen=True)
class ScriptKey:
    """A key of the reference's training scripts.

    default: REQUIRED, a value, or Same(other key). target: "model:<DLP keyword>",
    "loss:<LossConfig field>", "train:<field>", "data:<field>" or "ignore". lpwm_only: read by
    train_lpwm.py only (train_dlp.py, for single-image models, does not read it). why: the
    reason an ignored key is ignored.
    """

    default: Any
    target: str
    lpwm_only: bool = False
    why: str = ""


_RUN = "where and how a run is stored or started; not part of the model"
_EVAL = "the reference's evaluation and plotting during training"
_SCHEDULE = ("the reference's training schedule (epochs, its unused LR scheduler, its warmup "
             "epoch); lpwm's trainer is configured in train.* (train.warmup_steps for the warmup)")

def _model_keys(names: str, lpwm_only: bool = False) -> dict[str, ScriptKey]:
    """Keys read as config[key] and passed to models.DLP as the keyword of the same name."""
    return {k: ScriptKey(REQUIRED, "model:" + k, lpwm_only) for k in names.split()}


def _ignored(names: str, why: str, default=REQUIRED, lpwm_only: bool = False) -> dict[str, ScriptKey]:
    return {k: ScriptKey(default, "ignore", lpwm_only, why) for k in names.split()}


SCRIPT_KEYS: dict[str, ScriptKey] = {
    # the model (both scripts, then train_lpwm.py only)
    "ch": ScriptKey(REQUIRED, "model:cdim"),
    **_model_keys("image_size pad_mode n_kp_per_patch n_kp_prior n_kp_enc patch_size anchor_s "
                  "learned_feature_dim dropout use_resblock num_res_blocks scale_std offset_std "
                  "obj_on_alpha obj_on_beta pint_enc_layers pint_enc_heads normalize_rgb "
                  "obj_res_from_fc obj_ch_mult obj_base_ch obj_final_cnn_ch bg_res_from_fc "
                  "bg_ch_mult bg_base_ch bg_final_cnn_ch"),
    **_model_keys("timestep_horizon context_dim pint_ctx_layers pint_ctx_heads pint_dyn_layers "
                  "pint_dyn_heads pint_dim predict_delta", lpwm_only=True),
    "features_dist": ScriptKey("gauss", "model:features_dist"),
    "learned_bg_feature_dim": ScriptKey(Same("learned_feature_dim"), "model:learned_bg_feature_dim"),
    "obj_ch_mult_prior": ScriptKey(Same("obj_ch_mult"), "model:obj_ch_mult_prior"),
    "cnn_mid_blocks": ScriptKey(False, "model:cnn_mid_blocks"),
    "mlp_hidden_dim": ScriptKey(256, "model:mlp_hidden_dim"),
    "n_fg_categories": ScriptKey(8, "model:n_fg_categories"),
    "n_fg_classes": ScriptKey(4, "model:n_fg_classes"),
    "n_bg_categories": ScriptKey(4, "model:n_bg_categories"),
    "n_bg_classes": ScriptKey(4, "model:n_bg_classes"),
    "n_views": ScriptKey(1, "model:n_views", lpwm_only=True),
    "context_dist": ScriptKey("gauss", "model:ctx_dist", lpwm_only=True),
    "ctx_pool_mode": ScriptKey("none", "model:ctx_pool_mode", lpwm_only=True),
    "n_ctx_categories": ScriptKey(8, "model:n_ctx_categories", lpwm_only=True),
    "n_ctx_classes": ScriptKey(4, "model:n_ctx_classes", lpwm_only=True),
    # conditioning (train_lpwm.py only)
    **{k: ScriptKey(d, "model:" + k, lpwm_only=True) for k, d in (
        ("action_condition", False), ("action_dim", 0), ("null_action_embed", False),
        ("random_action_condition", False), ("random_action_dim", 0),
        ("language_condition", False), ("language_embed_dim", 0), ("language_max_len", 32))},
    "image_goal_condition": ScriptKey(False, "model:img_goal_condition", lpwm_only=True),
    # the loss
    "recon_loss_type": ScriptKey(REQUIRED, "loss:recon"),
    **{k: ScriptKey(REQUIRED, "loss:" + k) for k in ("beta_kl", "beta_rec", "kl_balance")},
    **{k: ScriptKey(REQUIRED, "loss:" + k, lpwm_only=True) for k in ("beta_dyn", "beta_dyn_rec")},
    "beta_obj": ScriptKey(0.0, "loss:beta_obj"),
    "num_static_frames": ScriptKey(REQUIRED, "loss:n_static_frames", lpwm_only=True),
    "ep_done_mask": ScriptKey(False, "loss:use_done_mask", lpwm_only=True),
    "use_ep_done_mask": ScriptKey(False, "ignore", why=(
        "the training scripts never read it (they read ep_done_mask; docs/reference.md §4), so the "
        "reference's runs applied no done mask")),
    # optimisation
    "batch_size": ScriptKey(REQUIRED, "data:batch_size"),
    **{k: ScriptKey(REQUIRED, "train:" + k) for k in ("lr", "adam_betas", "adam_eps", "weight_decay")},
    # ignored: run bookkeeping, schedule, evaluation
    "ds": ScriptKey(REQUIRED, "ignore", why="the dataset's name; lpwm reads data.path"),
    "root": ScriptKey(REQUIRED, "ignore", why="the authors' dataset path"),
    "device": ScriptKey(REQUIRED, "ignore", why="the device; lpwm's is train.device"),
    **_ignored("run_prefix load_model pretrained_path", _RUN),
    **_ignored("num_epochs use_scheduler scheduler_gamma warmup_epoch", _SCHEDULE),
    **_ignored("start_epoch", _SCHEDULE, default=0),
    **_ignored("eval_epoch_freq eval_im_metrics iou_thresh topk", _EVAL),
    **_ignored("cond_steps animation_horizon", _EVAL, lpwm_only=True),
    **_ignored("ctx_for_eval", _EVAL, default=False, lpwm_only=True),
    "animation_fps": ScriptKey(None, "ignore", why=(
        "in the official configs, but no training script reads it (evaluation videos only)")),
}


def _is_dynamic(h: Mapping) -> bool:
    """train_lpwm.py (dynamic) when the config asks for timestep_horizon > 1, else train_dlp.py."""
    t = h.get("timestep_horizon", 1)
    return not isinstance(t, bool) and isinstance(t, int) and t > 1


def read_script_keys(h: Mapping, source: str) -> dict[str, Any]:
    """Every key the config's training script reads, with the script's defaults filled in
    (ignored keys and keys that script does not read are left out). Raises ConfigError for
    unknown keys and for missing required ones."""
    unknown = sorted(set(h) - set(SCRIPT_KEYS))
    if unknown:
        raise ConfigError(f"{source}: unknown reference key(s) {unknown}")
    dynamic = _is_dynamic(h)
    read = {k: s for k, s in SCRIPT_KEYS.items()
            if s.target != "ignore" and (dynamic or not s.lpwm_only)}
    missing = [k for k, s in read.items() if s.default is REQUIRED and k not in h]
    if missing:
        script = "train_lpwm.py" if dynamic else "train_dlp.py"
        raise ConfigError(f"{source}: missing key(s) {missing}, which the reference's {script} "
                          f"requires")
    values = {}
    for k, s in read.items():
        if k in h:
            values[k] = h[k]
        elif isinstance(s.default, Same):
            values[k] = h[s.default.key]
        else:
            values[k] = s.default
    if not dynamic:
        for k in ("n_views", "timestep_horizon"):  # train_dlp.py builds both at 1
            if k in h and h[k] != 1:
                raise refusal(source, k, h[k], (
                    "in a single-image config (timestep_horizon 1): the reference's "
                    f"train_dlp.py does not read {k} and builds {k}=1"))
    return values


def _section(v: Mapping, section: str) -> dict[str, Any]:
    """The values read for one lpwm section ("loss", "train", "data"), by lpwm field name."""
    out = {}
    for k, value in v.items():
        target = SCRIPT_KEYS[k].target
        if target.startswith(section + ":"):
            out[target[len(section) + 1:]] = value
    return out


def _loss_config(v: Mapping, source: str) -> LossConfig:
    fields = _section(v, "loss")
    if fields["recon"] not in ("mse", "vgg"):
        raise refusal(source, "recon_loss_type", fields["recon"], (
            "the reference reconstructs with MSE and scales the loss by 0.01 for any value other "
            "than 'mse' and 'vgg'; lpwm implements those two"))
    fields["use_done_mask"] = bool(fields.get("use_done_mask", False))
    if fields["use_done_mask"] and v.get("n_views", 1) > 1:
        raise refusal(source, "ep_done_mask", True, (
            "the episode done mask together with n_views > 1, where the reference's "
            "train_lpwm.py does not fold the mask over the views (a no-op typo in its "
            "multi-view branch), so its loss does not apply it per view"))
    for k in ("beta_rec", "beta_kl", "beta_dyn", "beta_obj", "kl_balance", "beta_dyn_rec"):
        if k in fields:
            fields[k] = float(fields[k])
    if "n_static_frames" in fields:
        fields["n_static_frames"] = int(fields["n_static_frames"])
    return LossConfig(**fields)


def config_from_hparams(h: Mapping, source: str = "hparams") -> LpwmConfig:
    """Reference config dict (configs/*.json keys) -> LpwmConfig. Unknown keys, missing required
    keys and values lpwm does not reproduce raise ConfigError naming the key. Keys the script
    does not read keep lpwm's defaults (for a single-image model: the dynamics' loss weights)."""
    v = read_script_keys(h, source)
    kwargs, names = {}, {}
    for k, value in v.items():
        target = SCRIPT_KEYS[k].target
        if target.startswith("model:"):
            kwargs[target[6:]] = value
            names[target[6:]] = k
    kwargs.setdefault("timestep_horizon", 1)  # train_dlp.py
    particles, world = configs_from_model_kwargs(kwargs, source, names)
    t = _section(v, "train")
    train = TrainConfig(lr=float(t["lr"]), adam_betas=tuple(float(b) for b in t["adam_betas"]),
                        adam_eps=float(t["adam_eps"]), weight_decay=float(t["weight_decay"]))
    cfg = LpwmConfig(model=ModelConfig(particles=particles, world=world),
                     loss=_loss_config(v, source),
                     data=DataConfig(batch_size=int(_section(v, "data")["batch_size"])), train=train)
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
    if not isinstance(h, dict):
        raise ConfigError(f"{path}: expected a JSON object of reference config keys")
    return config_from_hparams(h, str(path))
