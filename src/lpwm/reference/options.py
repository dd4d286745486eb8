"""Every keyword of the reference's model constructor, and what lpwm does with it.

The reference builds its model as `models.DLP(**kwargs)` (models.py:22-134, 82 keywords). Each
keyword here has the constructor's default (so a kwargs dict that leaves it out means what it
means to the reference) and one of three fates:

- "map": lpwm reproduces it, for every value or for the values `supported` accepts (any other
  value is refused with `why`);
- "ignore": it cannot change what lpwm builds (`why` says why: initialisation only, or options
  of a branch that another keyword refuses);
- a few combinations are refused by `check_combinations` (each with its reason).

`configs_from_model_kwargs` turns such a dict into `ParticleConfig` and `WorldConfig`. The
training scripts' own keys (configs/*.json, hparams.json) are in `lpwm.reference.hparams`.
"""
from __future__ import annotations

from collections.abc import Callable, Mapping
from dataclasses import dataclass
from typing import Any, Optional

from lpwm.config import ConfigError, ParticleConfig, WorldConfig


@dataclass(frozen=True)
class Kwarg:
    """One keyword of `models.DLP.__init__`: its default there, its fate (module docstring),
    for "map" the values lpwm reproduces (None: all), and the reason for anything else."""

    default: Any
    fate: str = "map"
    supported: Optional[Callable[[Any], bool]] = None
    why: str = ""


def _only(*values) -> Callable[[Any], bool]:
    return lambda v: v in values


_INIT = "initialisation only: converted weights replace it"
_CATEGORICAL = "sizes categorical latents, which features_dist / ctx_dist refuse"
_GLOBAL = "an option of global_ctx_pool (refused)"
_RANDOM = "an option of random_action_condition (refused)"

CONSTRUCTOR: dict[str, Kwarg] = {
    "cdim": Kwarg(3),
    "image_size": Kwarg(64),
    "normalize_rgb": Kwarg(False),
    "n_views": Kwarg(1),
    "n_kp_per_patch": Kwarg(1, supported=_only(1), why=(
        "the number of keypoint proposals per patch (the proposal CNN would output that many "
        "heatmaps per patch); lpwm proposes one per patch, as every configuration of the paper "
        "does")),
    "patch_size": Kwarg(16),
    "anchor_s": Kwarg(0.25),
    "n_kp_enc": Kwarg(20),
    "n_kp_prior": Kwarg(64),
    "warmup_n_kp_ratio": Kwarg(1.0, supported=_only(1.0, 1), why=(
        "the fraction of particles decoded during the warmup epoch; lpwm's warmup decodes all "
        "of them (the reference's models.DLP default, 1.0)")),
    "mask_bg_in_enc": Kwarg(True, supported=_only(True), why=(
        "False encodes the background from the unmasked image; lpwm always masks the "
        "particles out first")),
    "pad_mode": Kwarg("zeros", supported=_only("zeros", "replicate", "reflect", "circular"),
                      why="the CNNs' padding mode, one of torch's 'zeros', 'replicate', "
                          "'reflect' and 'circular'"),
    "dropout": Kwarg(0.1),
    "features_dist": Kwarg("gauss", supported=_only("gauss"), why=(
        "the distribution of the particles' and background's visual features; lpwm "
        "implements 'gauss' (Gaussian features), not 'categorical'")),
    "learned_feature_dim": Kwarg(16),
    "learned_bg_feature_dim": Kwarg(None),
    "n_fg_categories": Kwarg(8, "ignore", why=_CATEGORICAL),
    "n_fg_classes": Kwarg(4, "ignore", why=_CATEGORICAL),
    "n_bg_categories": Kwarg(4, "ignore", why=_CATEGORICAL),
    "n_bg_classes": Kwarg(4, "ignore", why=_CATEGORICAL),
    "scale_std": Kwarg(0.3),
    "offset_std": Kwarg(0.2),
    "obj_on_alpha": Kwarg(0.01),
    "obj_on_beta": Kwarg(0.01),
    "obj_on_min": Kwarg(1e-4),
    "obj_on_max": Kwarg(100),
    "obj_res_from_fc": Kwarg(8),
    "obj_ch_mult_prior": Kwarg((1, 2, 3)),
    "obj_ch_mult": Kwarg((1, 2, 3)),
    "obj_base_ch": Kwarg(32),
    "obj_final_cnn_ch": Kwarg(32),
    "bg_res_from_fc": Kwarg(8),
    "bg_ch_mult": Kwarg((1, 2, 3)),
    "bg_base_ch": Kwarg(32),
    "bg_final_cnn_ch": Kwarg(32),
    "use_resblock": Kwarg(True),
    "num_res_blocks": Kwarg(2),
    "cnn_mid_blocks": Kwarg(False),
    "mlp_hidden_dim": Kwarg(256),
    "attn_norm_type": Kwarg("rms", supported=_only("rms"), why=(
        "the normalisation of the transformers; lpwm implements RMSNorm ('rms'), not "
        "LayerNorm ('ln')")),
    "pint_enc_layers": Kwarg(1),
    "pint_enc_heads": Kwarg(1),
    "embed_init_std": Kwarg(0.02),
    "particle_positional_embed": Kwarg(True, supported=_only(True), why=(
        "False shares one embedding among the particles of the encoder's attention when all "
        "proposals are kept; lpwm gives each its own there (single-image models, which filter "
        "proposals, share one either way)")),
    "use_z_orig": Kwarg(True, supported=_only(True), why=(
        "False drops the patch-centre input of the particle tokens when all proposals are "
        "kept; lpwm always feeds it there")),
    "particle_score": Kwarg(False, supported=_only(False), why=(
        "an extra per-particle score latent in the context and dynamics modules")),
    "filtering_heuristic": Kwarg("none", supported=_only("none"), why=(
        "how the proposal stage pre-filters keypoints ('distance', 'variance', 'random'); "
        "lpwm keeps every proposal, as 'none' does")),
    "timestep_horizon": Kwarg(10),
    "n_static_frames": Kwarg(1, "ignore", why=(
        "the number of static frames of the loss: LossConfig.n_static_frames, set from the "
        "training script's num_static_frames")),
    "predict_delta": Kwarg(False),
    "context_dim": Kwarg(None),
    "ctx_dist": Kwarg("gauss", supported=_only("gauss"), why=(
        "the distribution of the latent actions; lpwm implements 'gauss', not 'beta' or "
        "'categorical'")),
    "n_ctx_categories": Kwarg(8, "ignore", why=_CATEGORICAL),
    "n_ctx_classes": Kwarg(4, "ignore", why=_CATEGORICAL),
    "causal_ctx": Kwarg(True, supported=_only(True), why=(
        "False lets the context transformer attend to future frames; lpwm's is causal")),
    "ctx_pool_mode": Kwarg("none", supported=_only("none", "mean"), why=(
        "how the context module pools its output tokens into latent actions: lpwm implements "
        "'none' (per particle) and 'mean'; 'last' and 'token' (a single token's output, "
        "repeated for every particle) and 'mlp' (an MLP over all tokens) it does not")),
    "global_ctx_pool": Kwarg(False, supported=_only(False), why=(
        "an experimental global latent action beside the per-particle ones (not in the "
        "paper)")),
    "pool_ctx_dim": Kwarg(7, "ignore", why=_GLOBAL),
    "n_pool_ctx_categories": Kwarg(8, "ignore", why=_GLOBAL),
    "n_pool_ctx_classes": Kwarg(4, "ignore", why=_GLOBAL),
    "global_local_fuse_mode": Kwarg("none", "ignore", why=_GLOBAL),
    "condition_local_on_global": Kwarg(True, "ignore", why=_GLOBAL),
    "pint_dyn_layers": Kwarg(6),
    "pint_dyn_heads": Kwarg(8),
    "pint_dim": Kwarg(512),
    "pint_ctx_layers": Kwarg(4),
    "pint_ctx_heads": Kwarg(8),
    "action_condition": Kwarg(False),
    "action_dim": Kwarg(0),
    "null_action_embed": Kwarg(False, supported=_only(False), why=(
        "a learned embedding standing in for the actions of clips without them")),
    "random_action_condition": Kwarg(False, supported=_only(False), why=(
        "an ablation that feeds uniform noise as actions")),
    "random_action_dim": Kwarg(0, "ignore", why=_RANDOM),
    "action_in_ctx_module": Kwarg(True, supported=_only(True), why=(
        "False routes the actions to the dynamics instead of the context module; lpwm "
        "conditions the context module, as every configuration of the paper")),
    "language_condition": Kwarg(False),
    "language_embed_dim": Kwarg(0),
    "language_max_len": Kwarg(64),
    "img_goal_condition": Kwarg(False),
    "init_zero_bias": Kwarg(True, "ignore", why=_INIT),
    "init_ssm_last_layer": Kwarg(True, "ignore", why=_INIT),
    "init_conv_layers": Kwarg(True, "ignore", why=_INIT),
    "init_conv_fg_std": Kwarg(0.02, "ignore", why=_INIT),
    "init_conv_bg_std": Kwarg(0.005, "ignore", why=_INIT),
}


def complete_kwargs(kw: Mapping, source: str = "model_kwargs") -> dict:
    """kw with every missing keyword at the constructor's default; unknown keywords raise."""
    unknown = sorted(set(kw) - set(CONSTRUCTOR))
    if unknown:
        raise ConfigError(f"{source}: {unknown} are not keywords of the reference's models.DLP")
    return {name: kw.get(name, spec.default) for name, spec in CONSTRUCTOR.items()}


def refusal(source: str, key: str, value: Any, why: str) -> ConfigError:
    """The error for a reference option lpwm does not implement: names the key and the value,
    says what the option does (`why`) and that lpwm does not implement it."""
    return ConfigError(f"{source}: {key}={value!r} is not implemented in lpwm: {why}")


def check_supported(k: Mapping, source: str, names: Optional[Mapping[str, str]] = None) -> None:
    """Refuse every value lpwm does not reproduce (k: complete constructor kwargs). `names`
    maps a keyword to the key the user wrote (e.g. ctx_dist -> context_dist), for messages."""
    names = names or {}
    dynamic = k["timestep_horizon"] > 1
    for name, accepted in _REFERENCE_ACCEPTS.items():
        if k[name] not in accepted:
            raise ConfigError(f"{source}: {names.get(name, name)}={k[name]!r} is not a value the "
                              f"reference's models.DLP accepts (it asserts one of {list(accepted)})")
    for name, spec in CONSTRUCTOR.items():
        if spec.supported is not None and not spec.supported(k[name]):
            if not dynamic and name in _DYNAMIC_ONLY:
                continue  # a single-image model has no context or dynamics module
            raise refusal(source, names.get(name, name), k[name], spec.why)
    check_combinations(k, source, names)


# values models.DLP.__init__ asserts (models.py:322-330), single-image models included
_REFERENCE_ACCEPTS = {"ctx_dist": ("gauss", "beta", "categorical"),
                      "ctx_pool_mode": ("none", "token", "mlp", "mean", "last"),
                      "filtering_heuristic": ("distance", "variance", "random", "none")}
# keywords that only configure the context / dynamics modules (built when timestep_horizon > 1)
_DYNAMIC_ONLY = {"ctx_dist", "causal_ctx", "ctx_pool_mode", "global_ctx_pool", "particle_score",
                 "null_action_embed", "random_action_condition", "action_in_ctx_module"}


def check_combinations(k: Mapping, source: str, names: Mapping[str, str]) -> None:
    """The refusals that depend on more than one keyword."""
    n = names.get
    patches = (k["image_size"] // k["patch_size"]) ** 2 * k["n_kp_per_patch"]
    dynamic = k["timestep_horizon"] > 1
    if dynamic and k["n_kp_prior"] < patches:
        raise refusal(source, n("n_kp_prior", "n_kp_prior"), k["n_kp_prior"], (
            f"fewer than the {patches} patches: the reference's proposal stage keeps every "
            "patch's keypoint whatever n_kp_prior says, and its dynamic model then does not fit "
            "together"))
    if not dynamic and k["n_kp_enc"] >= min(patches, k["n_kp_prior"]):
        raise refusal(source, n("n_kp_enc", "n_kp_enc"), k["n_kp_enc"], (
            "a single-image model that keeps every proposal: the reference then also feeds "
            "patch centres and per-particle embeddings to its particle attention, which lpwm's "
            "single-image model does not build (keep n_kp_enc below n_kp_prior)"))
    for flag, dim in (("action_condition", "action_dim"), ("language_condition", "language_embed_dim")):
        if dynamic and k[flag] and k[dim] < 1:
            raise refusal(source, n(dim, dim), k[dim], f"with {n(flag, flag)}=true the "
                          "conditioning needs a positive size")
    if dynamic and k["context_dim"] == 0:
        raise refusal(source, n("context_dim", "context_dim"), 0, (
            "no latent actions: the reference then builds no context module and an "
            "unconditioned dynamics; lpwm's world model always has latent actions"))
    if dynamic and k["normalize_rgb"] and k["img_goal_condition"]:
        raise refusal(source, n("normalize_rgb", "normalize_rgb"), True, (
            "together with a goal image: the reference's rollouts (sample_from_x) encode the "
            "goal without the [-1, 1] mapping its training forward applies to it; lpwm maps it "
            "in both"))


def configs_from_model_kwargs(kw: Mapping, source: str = "model_kwargs",
                              names: Optional[Mapping[str, str]] = None
                              ) -> tuple[ParticleConfig, WorldConfig]:
    """ParticleConfig and WorldConfig from a reference `models.DLP(**kwargs)` dict
    (`<case>/config.json -> model_kwargs`). Missing keywords take the constructor's defaults
    (`CONSTRUCTOR`); unknown keywords and values lpwm does not reproduce raise ConfigError."""
    k = complete_kwargs(kw, source)
    check_supported(k, source, names)
    horizon = k["timestep_horizon"]
    dynamic = horizon > 1
    n_patches = k["n_kp_per_patch"] * (k["image_size"] // k["patch_size"]) ** 2
    feat = k["learned_feature_dim"]
    particles = ParticleConfig(
        image_size=k["image_size"], channels=k["cdim"], patch_size=k["patch_size"],
        n_particles=min(n_patches, k["n_kp_prior"]), n_render=k["n_kp_enc"],
        anchor_s=k["anchor_s"], feat_dim=feat,
        bg_feat_dim=feat if k["learned_bg_feature_dim"] is None else k["learned_bg_feature_dim"],
        obj_res_from_fc=k["obj_res_from_fc"], obj_ch_mult_prior=tuple(k["obj_ch_mult_prior"]),
        obj_ch_mult=tuple(k["obj_ch_mult"]), obj_base_ch=k["obj_base_ch"],
        obj_final_cnn_ch=k["obj_final_cnn_ch"], bg_res_from_fc=k["bg_res_from_fc"],
        bg_ch_mult=tuple(k["bg_ch_mult"]), bg_base_ch=k["bg_base_ch"],
        bg_final_cnn_ch=k["bg_final_cnn_ch"], mlp_hidden_dim=k["mlp_hidden_dim"],
        enc_layers=k["pint_enc_layers"], enc_heads=k["pint_enc_heads"], pad_mode=k["pad_mode"],
        normalize_rgb=bool(k["normalize_rgb"]), use_resblock=bool(k["use_resblock"]),
        num_res_blocks=k["num_res_blocks"], cnn_mid_blocks=bool(k["cnn_mid_blocks"]),
        latent_projection="reference", scale_std=k["scale_std"], offset_std=k["offset_std"],
        obj_on_alpha=k["obj_on_alpha"], obj_on_beta=k["obj_on_beta"],
        obj_on_min=float(k["obj_on_min"]), obj_on_max=float(k["obj_on_max"]),
        n_views=k["n_views"], embed_init_std=float(k["embed_init_std"]))
    context_dim = (feat if k["context_dim"] is None else k["context_dim"]) if dynamic else 0
    world = WorldConfig(
        horizon=horizon, context_dim=context_dim, dim=k["pint_dim"],
        ctx_layers=k["pint_ctx_layers"], ctx_heads=k["pint_ctx_heads"],
        dyn_layers=k["pint_dyn_layers"], dyn_heads=k["pint_dyn_heads"], dropout=k["dropout"],
        ctx_pool=k["ctx_pool_mode"] if dynamic else "none", predict_delta=bool(k["predict_delta"]),
        # a single-image model has no context module to condition
        action_dim=k["action_dim"] if dynamic and k["action_condition"] else 0,
        language_dim=k["language_embed_dim"] if dynamic and k["language_condition"] else 0,
        language_max_len=k["language_max_len"],
        goal_condition=dynamic and bool(k["img_goal_condition"]),
        language_padding_mask=False, text_encoder="precomputed")  # the reference: no mask
    return particles, world
