"""Typed configuration tree for lpwm, with strict parsing and a JSON round trip (named configs:
`lpwm.presets`).

Every component has one dataclass. Unknown keys and values of the wrong type are rejected with
a message that names the full dotted key, so a misspelt option can never silently disable a
feature (the reference's `ep_done_mask` bug).

    cfg = LpwmConfig()                   # or lpwm.presets.get_preset("tiny")
    cfg = apply_overrides(cfg, ["model.particles.patch_size=8", "train.steps=100"])
    LpwmConfig.from_dict(json.loads(Path("config.json").read_text()))
"""
from __future__ import annotations

import dataclasses
import json
import typing
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any


class ConfigError(ValueError):
    """A configuration key or value is invalid. The message names the dotted key."""


def _decoder_levels(prefix: str, kind: str, res: int, side: int, what: str) -> None:
    """A CNN decoder upsamples res x res to side x side by doubling: side / res must be a power
    of 2 (1 included)."""
    ratio = side // res if res > 0 else 0
    if ratio < 1 or ratio * res != side or ratio & (ratio - 1):
        raise ConfigError(f"{prefix}.{kind}_res_from_fc={res} must be {what} divided by a "
                          "power of 2 (1, 2, 4, ...)")


@dataclass
class ParticleConfig:
    """DLPv3 particles (paper Sec. 3 and Appendix "Encoder"/"Decoder"; docs/reference.md §2).

    Names follow the paper; the reference's keyword is given in brackets where it differs.
    """

    image_size: int = 64
    channels: int = 3  # [cdim]
    patch_size: int = 8  # P, keypoint-proposal patch side
    n_particles: int = 64  # M = (H/P)^2 [n_kp_prior]
    n_render: int = 16  # L, particles kept (DLP) / rendered (LPWM) [n_kp_enc]
    # an encoded frame's L particles chosen with non-maximum suppression: none within this
    # many pixels of a lower-V one while others are left (lpwm.particles.selection; an lpwm
    # option). 0 = the L smallest V (the reference)
    render_nms: float = 0.0
    # which L particles an encoded frame renders: "variance", the L smallest V (the
    # reference), or "transparency", the L most opaque by mean z_t (the rule the reference
    # applies to generated frames; an lpwm option)
    render_by: str = "variance"
    anchor_s: float = 0.25  # glimpse side as a fraction of the image
    # the glimpse decoder renders glimpses of this many times S pixels a side (1, 2 or 4; one more
    # upsampling level per doubling, widths from obj_ch_mult), placed on the same window, so that
    # an object's edges land between pixels instead of on an S x S grid resampled at sub-pixel
    # offsets (an lpwm option; 1 = the reference, where the decoded glimpse is S x S)
    glimpse_decode_scale: int = 1
    # how the glimpse decoder reaches that side: "conv", more upsampling levels; "shuffle", the
    # S-px CNN's last convolution gives k x k sub-pixels per pixel (pixel shuffle: no
    # convolution runs above S px)
    glimpse_upsample: str = "conv"
    feat_dim: int = 4  # d_obj [learned_feature_dim]
    bg_feat_dim: int = 4  # d_bg [learned_bg_feature_dim]
    obj_res_from_fc: int = 4
    obj_ch_mult_prior: tuple[int, ...] = (1, 2)
    obj_ch_mult: tuple[int, ...] = (1, 2, 2)
    obj_base_ch: int = 32
    obj_final_cnn_ch: int = 32
    bg_res_from_fc: int = 8
    bg_ch_mult: tuple[int, ...] = (1, 1, 2, 2)
    bg_base_ch: int = 32
    bg_final_cnn_ch: int = 32
    mlp_hidden_dim: int = 256  # D_e
    enc_layers: int = 1  # [pint_enc_layers]
    enc_heads: int = 1  # [pint_enc_heads]
    pad_mode: str = "zeros"
    # True: the model maps its input frames from [0, 1] to [-1, 1] and renders in [-1, 1] (tanh
    # glimpse and background colours); losses compare in [-1, 1], rollout frames come back in
    # [0, 1] (clamped)
    normalize_rgb: bool = False
    # CNN blocks (docs/reference.md §2.1; the paper's configs: plain blocks, one per level, no middle)
    use_resblock: bool = False  # pre-activation residual blocks instead of conv-GN-GELU
    num_res_blocks: int = 1  # blocks per encoder level (the decoders have one more)
    cnn_mid_blocks: bool = False  # two more blocks at the CNNs' lowest resolution
    # latent <-> feature-map projections of the glimpse and background encoders and decoders
    # (docs/reference.md §2.1): "mlp" always uses the two-layer MLP; "reference" uses a
    # 1x1 conv (encoders) or a plain reshape (decoders) when the latent size is a multiple of the
    # feature map's cells, else the MLP. (The image-context token of the particle attention
    # always follows the reference's rule.)
    latent_projection: str = "mlp"
    # the background latent: "vector" (the reference: projected through `latent_projection`'s
    # rule) or "map" (a lpwm option): a coarse spatial map, bg_feat_dim = c * r * r for the
    # background encoder's output side r (`bg_map_side`) and bg_res_from_fc = r, met by a 1x1
    # conv and a reshape, so that a textured background is
    # decoded from local latents instead of one global vector
    bg_latent: str = "vector"
    # linear colour paths around the glimpse and background CNNs, whose GroupNorm hides a
    # colour's level (lpwm.particles.rgb_skip; an lpwm option, off in the reference): "none",
    # "zero" (every path starts at zero) or "identity" (a background map of 3 values per cell
    # starts as the cells' colours, encoded and decoded; the glimpse paths start at zero)
    rgb_skip: str = "none"
    # cells of the background encoder's colour path (rgb_skip != "none", bg_latent="map"): the
    # masked image's mean colour over side x side cells, repeated onto the map's cells; 0 = the
    # map's own side. A coarser side keeps objects smaller than a cell out of that path
    rgb_skip_bg_side: int = 0
    # the background encoder sees the image with the S x S squares of the rendered particles
    # whose z_t exceeds this masked out (the reference: 0.2; 0 masks every rendered particle)
    bg_mask_threshold: float = 0.2
    # side in pixels of those squares, centred on each particle; 0 = S (the reference). A side
    # smaller than S hides an object's core from the background without blinding it under
    # every rendered particle's whole window (an lpwm option)
    bg_mask_side: int = 0
    scale_std: float = 0.3
    offset_std: float = 0.2
    obj_on_alpha: float = 0.01
    obj_on_beta: float = 0.01
    obj_on_min: float = 1e-4
    obj_on_max: float = 100.0
    n_views: int = 1
    # "reference": one logit, geometric interpolation (a*b constant); "paper": two logits, linear.
    transparency_param: str = "reference"
    embed_init_std: float = 0.02
    # initial conv weights when training from scratch: "reference" (N(0, 0.02) foreground,
    # N(0, 0.005) background, lpwm.particles.init) or "torch" (PyTorch's default)
    init: str = "reference"

    def validate(self, prefix: str) -> None:
        _positive(self, prefix, ["image_size", "channels", "patch_size", "n_particles", "n_render",
                                 "feat_dim", "bg_feat_dim", "mlp_hidden_dim", "n_views"])
        if self.image_size % self.patch_size:
            raise ConfigError(f"{prefix}.patch_size={self.patch_size} must divide "
                              f"{prefix}.image_size={self.image_size}")
        max_m = (self.image_size // self.patch_size) ** 2
        if self.n_particles > max_m:
            raise ConfigError(f"{prefix}.n_particles={self.n_particles} exceeds the number of "
                              f"patches (image_size/patch_size)^2 = {max_m}")
        if self.n_render > self.n_particles:
            raise ConfigError(f"{prefix}.n_render={self.n_render} must be <= "
                              f"{prefix}.n_particles={self.n_particles}")
        if self.render_nms < 0:
            raise ConfigError(f"{prefix}.render_nms={self.render_nms} must be >= 0 (pixels; 0 = off)")
        if not 0.0 <= self.bg_mask_threshold < 1.0:
            raise ConfigError(f"{prefix}.bg_mask_threshold={self.bg_mask_threshold} must be in [0, 1)")
        if not 0 <= self.bg_mask_side <= self.image_size:
            raise ConfigError(f"{prefix}.bg_mask_side={self.bg_mask_side} must be in [0, "
                              f"image_size={self.image_size}] pixels (0 = the glimpse side)")
        if self.rgb_skip_bg_side:
            side = self.bg_map_side
            if (self.rgb_skip_bg_side < 0 or side % self.rgb_skip_bg_side
                    or self.bg_latent != "map" or self.rgb_skip == "none"):
                raise ConfigError(
                    f"{prefix}.rgb_skip_bg_side={self.rgb_skip_bg_side} needs rgb_skip 'zero' or "
                    f"'identity', bg_latent='map' and a side that divides the background map's "
                    f"side {side} (0 = that side); got rgb_skip={self.rgb_skip!r}, "
                    f"bg_latent={self.bg_latent!r}")
        if not 0.0 < self.anchor_s <= 1.0:
            raise ConfigError(f"{prefix}.anchor_s={self.anchor_s} must be in (0, 1]")
        _choice(self, prefix, "pad_mode", ["zeros", "replicate", "reflect", "circular"])
        _choice(self, prefix, "transparency_param", ["reference", "paper"])
        _choice(self, prefix, "latent_projection", ["mlp", "reference"])
        _choice(self, prefix, "bg_latent", ["vector", "map"])
        _choice(self, prefix, "init", ["reference", "torch"])
        _choice(self, prefix, "rgb_skip", ["none", "zero", "identity"])
        _choice(self, prefix, "render_by", ["variance", "transparency"])
        if self.num_res_blocks < 1:
            raise ConfigError(f"{prefix}.num_res_blocks={self.num_res_blocks} must be >= 1")
        if self.glimpse_decode_scale not in (1, 2, 4):
            raise ConfigError(f"{prefix}.glimpse_decode_scale={self.glimpse_decode_scale} must be "
                              "1, 2 or 4")
        _choice(self, prefix, "glimpse_upsample", ["conv", "shuffle"])
        _decoder_levels(prefix, "obj", self.obj_res_from_fc, self.glimpse_size,
                        f"the glimpse side (anchor_s * image_size = {self.glimpse_size} px)")
        if self.glimpse_decode_scale > 1 and self.glimpse_upsample == "conv":
            side = self.glimpse_size * self.glimpse_decode_scale
            if self.glimpse_cnn_side < side:  # obj_ch_mult is too short to reach it
                levels = (side // self.obj_res_from_fc).bit_length()
                raise ConfigError(
                    f"{prefix}.obj_ch_mult={list(self.obj_ch_mult)} has {len(self.obj_ch_mult)} "
                    f"levels; decoding {side}-px glimpses (glimpse_decode_scale="
                    f"{self.glimpse_decode_scale}) from obj_res_from_fc={self.obj_res_from_fc} "
                    f"needs at least {levels}")
        _decoder_levels(prefix, "bg", self.bg_res_from_fc, self.image_size,
                        f"image_size={self.image_size}")
        if self.bg_latent == "map":
            side = self.bg_map_side
            if self.bg_res_from_fc != side or self.bg_feat_dim % (side * side):
                raise ConfigError(
                    f"{prefix}.bg_latent='map' needs {prefix}.bg_res_from_fc equal to the background "
                    f"encoder's output side image_size / 2^(len(bg_ch_mult) - 1) = {side} and "
                    f"{prefix}.bg_feat_dim a multiple of {side * side} (channels per cell); got "
                    f"bg_res_from_fc={self.bg_res_from_fc}, bg_feat_dim={self.bg_feat_dim}")

    def cnn_blocks(self) -> dict:
        """Keyword arguments of `lpwm.nn.cnn.CNNEncoder` / `CNNDecoder` for the block options."""
        return dict(num_res_blocks=self.num_res_blocks, residual=self.use_resblock,
                    mid_blocks=self.cnn_mid_blocks)

    def map_projection(self, latent_dim: int, cells: int, background: bool = False) -> bool:
        """Whether a glimpse/background latent of size latent_dim meets a feature map of `cells`
        cells through a 1x1 conv or a reshape (True) instead of the MLP (`latent_projection`,
        and `bg_latent` for the background's)."""
        if background and self.bg_latent == "map":
            return True
        return self.latent_projection == "reference" and latent_dim % cells == 0

    @property
    def glimpse_size(self) -> int:
        """S = round(anchor_s * (H - 1)) pixels, as the reference computes it."""
        return int(round(self.anchor_s * (self.image_size - 1)))

    @property
    def glimpse_cnn_side(self) -> int:
        """Side of the glimpse decoder CNN's output: obj_res_from_fc doubled once per level it
        has. The levels are obj_ch_mult's first log2(S' / obj_res_from_fc) + 1 (S' = S, or
        S * glimpse_decode_scale with glimpse_upsample="conv"); as in the reference, an
        obj_ch_mult with fewer levels gives a coarser glimpse, placed on the same S-px window."""
        target = self.glimpse_size
        if self.glimpse_upsample == "conv":
            target *= self.glimpse_decode_scale
        n_up = max(0, target.bit_length() - self.obj_res_from_fc.bit_length())
        return self.obj_res_from_fc * 2 ** min(n_up, len(self.obj_ch_mult) - 1)

    @property
    def glimpse_decode_size(self) -> int:
        """Side of a decoded glimpse: `glimpse_cnn_side`, times glimpse_decode_scale with
        glimpse_upsample="shuffle"."""
        shuffle = self.glimpse_decode_scale if self.glimpse_upsample == "shuffle" else 1
        return self.glimpse_cnn_side * shuffle

    @property
    def glimpse_map_side(self) -> int:
        """Side of the glimpse CNN's output map: S / 2^(len(obj_ch_mult) - 1) (each level after
        the first halves it)."""
        return self.glimpse_size // 2 ** (len(self.obj_ch_mult) - 1)

    @property
    def bg_map_side(self) -> int:
        """Side of the background (and image-context) CNN's output map:
        image_size / 2^(len(bg_ch_mult) - 1)."""
        return self.image_size // 2 ** (len(self.bg_ch_mult) - 1)


@dataclass
class WorldConfig:
    """LPWM context and dynamics modules (paper Sec. 4; docs/reference.md §3)."""

    horizon: int = 4  # T [timestep_horizon]; a training clip has T+1 frames. 1 = single-image DLP
    context_dim: int = 7  # d_c, per-particle latent action size
    dim: int = 128  # D [pint_dim]
    ctx_layers: int = 2
    ctx_heads: int = 4
    dyn_layers: int = 2
    dyn_heads: int = 4
    dropout: float = 0.1
    # latent-action pooling: "none" = per particle (paper default), "mean"/"attn" = global ablation
    ctx_pool: str = "none"
    # "adaln" (reference) or "additive" positional embeddings (ablation)
    pos_embed: str = "adaln"
    predict_delta: bool = False
    # the dynamics predicts position, scale, depth, features and background as the previous
    # frame's value plus a change, its heads starting at zero ("nothing moves" before
    # training; the transparency stays absolute; predict_delta then adds nothing); not in the
    # reference, whose prior is absolute (position = patch origin + tanh(raw))
    prior_residual: bool = False
    # what the change of the residual prior (and predict_delta's position) is added to in
    # teacher-forced training: "sample" (the previous frame's posterior sample, which the
    # dynamics also reads) or "mean" (its posterior mean; the prior then need not be broader
    # than the posterior by the sample's noise). Rollouts always continue from means.
    prior_base: str = "sample"
    action_dim: int = 0  # 0 = no action conditioning
    language_dim: int = 0  # 0 = no language conditioning
    language_max_len: int = 32
    goal_condition: bool = False
    # > 0: the latent policy's head first passes that many GoalAttention blocks, which attend to
    # the goal's particle tokens (lpwm.nn.goal_attention; not in the reference, whose goal
    # enters only as a per-index AdaLN condition)
    policy_goal_layers: int = 0
    # key padding mask on the language tokens (padded tokens cannot influence particle tokens);
    # False reproduces the reference, which has no mask
    language_padding_mask: bool = True
    # where token embeddings of instructions come from (lpwm.conditioning.text): "minilm" (the
    # offline default), "t5" (local weights in text_encoder_path) or "precomputed" (the dataset's
    # text_embed, never encoded on the fly)
    text_encoder: str = "minilm"
    text_encoder_path: str = ""

    def validate(self, prefix: str) -> None:
        _positive(self, prefix, ["horizon", "dim", "ctx_layers", "ctx_heads", "dyn_layers",
                                 "dyn_heads", "language_max_len"])
        if self.context_dim < 0 or self.action_dim < 0 or self.language_dim < 0:
            raise ConfigError(f"{prefix}: context_dim, action_dim and language_dim must be >= 0")
        for heads in ("ctx_heads", "dyn_heads"):
            if self.dim % getattr(self, heads):
                raise ConfigError(f"{prefix}.{heads}={getattr(self, heads)} must divide "
                                  f"{prefix}.dim={self.dim}")
        if not 0.0 <= self.dropout < 1.0:
            raise ConfigError(f"{prefix}.dropout={self.dropout} must be in [0, 1)")
        _choice(self, prefix, "ctx_pool", ["none", "mean", "attn"])
        if self.policy_goal_layers < 0:
            raise ConfigError(f"{prefix}.policy_goal_layers={self.policy_goal_layers} must be >= 0")
        if self.policy_goal_layers and (not self.goal_condition or self.ctx_pool != "none"):
            raise ConfigError(f"{prefix}.policy_goal_layers > 0 needs {prefix}.goal_condition=true "
                              f"and {prefix}.ctx_pool=none (per-particle latent actions)")
        _choice(self, prefix, "pos_embed", ["adaln", "additive"])
        _choice(self, prefix, "prior_base", ["sample", "mean"])
        _choice(self, prefix, "text_encoder", ["minilm", "t5", "precomputed"])


# the model kinds `lpwm.models.MODELS` builds
MODEL_KINDS = ("lpwm", "dvae")


@dataclass
class ModelConfig:
    """Which model and its components. `kind` is "lpwm" (particles) or "dvae" (patch baseline)."""

    kind: str = "lpwm"
    particles: ParticleConfig = field(default_factory=ParticleConfig)
    world: WorldConfig = field(default_factory=WorldConfig)

    def validate(self, prefix: str) -> None:
        _choice(self, prefix, "kind", list(MODEL_KINDS))
        self.particles.validate(prefix + ".particles")
        self.world.validate(prefix + ".world")
        if self.kind == "dvae" and self.world.prior_residual:
            raise ConfigError(f"{prefix}.world.prior_residual=true is for particles; the DVAE's "
                              f"patch prior is made residual by {prefix}.world.predict_delta")

    @property
    def is_dynamic(self) -> bool:
        return self.world.horizon > 1


@dataclass
class LossConfig:
    """ELBO weights (paper Appendix "Loss"; docs/reference.md §4). Defaults follow the reference."""

    recon: str = "mse"  # "mse" or "vgg" (MSE + 0.1 * perceptual)
    beta_rec: float = 1.0
    beta_kl: float = 0.08
    beta_dyn: float = 0.2  # dynamics KL and context KL
    beta_obj: float = 0.08  # transparency regulariser (paper beta_reg)
    kl_balance: float = 0.01  # weight of the static feature KL (paper beta_f)
    beta_dyn_rec: float = 1.0
    # multiplier of the context KL's weight (beta_dyn * ctx_kl_scale); 1.0 = the reference. Lower
    # values let the latent actions carry more information (not in the paper or the reference)
    ctx_kl_scale: float = 1.0
    n_static_frames: int = 1
    # True (set by the trainer during train.static_dynamics): the dynamics and context losses
    # also run on frames 1..T, on detached particles (their inputs and the posteriors they are
    # compared with), so they learn without moving the particle encoder (not in the reference)
    dyn_detached: bool = False
    # True (set by the trainer during train.static_background): each clip's frames are rendered
    # on the mean of their background latents (not in the reference)
    bg_clip_mean: bool = False
    # "reference": (sum_m z_t)^2 ; "paper": sum_m z_t^2
    obj_reg: str = "reference"
    # the dynamics KL of each particle's position, scale, depth and features is weighted by its
    # transparency z_t. True (the reference): that weight carries a gradient, so a particle can
    # lower the KL by switching off; False: the weight is a constant (detached), the KL still
    # pulls the posterior towards the prior but no longer pushes z_t down (not in the reference)
    dyn_kl_transp_grad: bool = True
    # The correct behaviour (mask padded frames) is on; False reproduces the reference's runs.
    use_done_mask: bool = True
    vgg_weights: str = ""  # local file for the perceptual trunk (recon="vgg")

    def validate(self, prefix: str) -> None:
        _choice(self, prefix, "recon", ["mse", "vgg"])
        _choice(self, prefix, "obj_reg", ["reference", "paper"])
        if self.n_static_frames < 1:
            raise ConfigError(f"{prefix}.n_static_frames must be >= 1")


@dataclass
class DataConfig:
    path: str = ""
    batch_size: int = 4
    num_workers: int = 0
    # goal image of each training window (goal-conditioned models): "episode" = the episode's
    # stored goal; "future" = a random real frame after the window, at most max_goal_dist frames
    # after it (0 = up to the episode's last real frame): the reference's goals for PandaPush and
    # OGBench, which sample at most 70 frames ahead
    goal: str = "episode"
    max_goal_dist: int = 0

    def validate(self, prefix: str) -> None:
        _positive(self, prefix, ["batch_size"])
        _choice(self, prefix, "goal", ["episode", "future"])
        if self.max_goal_dist < 0:
            raise ConfigError(f"{prefix}.max_goal_dist={self.max_goal_dist} must be >= 0 "
                              "(0: no limit)")


@dataclass
class TrainConfig:
    steps: int = 1000
    lr: float = 8e-5
    adam_betas: tuple[float, float] = (0.9, 0.999)
    adam_eps: float = 1e-6
    weight_decay: float = 0.0
    grad_accum: int = 1
    warmup_steps: int = 0  # steps trained with the reference's warmup split (n_s = T-1)
    log_every: int = 10
    ckpt_every: int = 200
    eval_every: int = 0
    seed: int = 0
    device: str = "auto"
    # fast mode (lpwm.perf.fast_autocast): bf16 autocast where the device runs bf16 natively
    # (AMX/AVX512-BF16 CPUs, CUDA GPUs with bf16), float32 elsewhere, where emulated bf16 is
    # several times slower than float32; bf16 forces bf16 autocast on every device
    fast: bool = False
    bf16: bool = False
    compile: bool = False
    # on the CPU, glibc keeps the memory each step frees for the next one instead of returning
    # it to the kernel (lpwm.perf.retain_freed_memory): about a fifth less CPU time per step at
    # bench-small (no page faults) for a resident size that stays at its peak
    retain_freed_memory: bool = True
    # what the particle CNNs keep for backward (lpwm.particles.spatial.set_cnn_memory; every
    # mode gives bit-identical gradients): "lean" (a third of the activations, the element-wise
    # work once more in backward), "keep" (everything: the fastest), "recompute" (the least
    # memory, one more CNN forward); "auto" = keep in fast mode, lean otherwise
    cnn_memory: str = "auto"
    max_minutes: float = 0.0  # 0 = no time limit
    # the last fraction of the run over which the learning rate falls linearly from train.lr
    # to 0 (lpwm.train.recipe.lr_factor); the run ends at train.steps or, when it is set, after
    # train.max_minutes of this `fit`, whichever comes first. 0 = a constant learning rate (the
    # reference)
    lr_decay: float = 0.0
    # initial weights (fine-tuning): a run folder, a checkpoint folder or a .safetensors file of
    # this model's state dict; "" = random initialisation. Not used when a run is resumed.
    init_from: str = ""
    # optimizer steps at the start of a run in which the final layer of the encoder's
    # transparency head (zero-initialised) gets no update, so that every particle stays
    # half-transparent while the particles learn to render; 0 = off
    transparency_warmup: int = 0
    # the same hold-back for as long as the static stage lasts (train.static_steps and
    # train.static_share), on top of train.transparency_warmup: with a time budget it scales
    # with the run. Against a background that explains the frames before the particles do
    # (model.particles.rgb_skip=identity) and switches them off. Without a static stage: nothing
    transparency_static: bool = False
    # during the static stage, the frames of each clip are rendered on one background, the mean
    # of their background latents (loss.bg_clip_mean): an object that moves cannot be drawn
    # into the background, so the particles have to take it (for videos whose camera stands
    # still; an lpwm option). Without a static stage: nothing
    static_background: bool = False
    # optimizer steps at the start of a run over which the context KL's weight rises linearly
    # (in ten stages) from 0 to beta_dyn * ctx_kl_scale, against an early collapse of the latent
    # actions onto the latent policy's prior; 0 = off
    context_kl_warmup: int = 0
    # optimizer steps at the start of a run in which every frame of a clip gets the static ELBO
    # (loss.n_static_frames = T + 1): the particles, background and appearance learn as in
    # single-image DLP before the dynamics and context losses start; 0 = off
    static_steps: int = 0
    # the same static stage for the first share of the run, measured as train.lr_decay measures
    # it (its steps, or train.max_minutes when that ends it first), on top of train.static_steps:
    # with a time budget the stage scales with what the machine can do. Once over, it stays
    # over when the run is resumed. 0 = off
    static_share: float = 0.0
    # during the static stage, the dynamics and context modules learn too (loss.dyn_detached:
    # their KL terms on every transition, on detached particles), so that the dynamic ELBO
    # does not start from an untrained prior
    static_dynamics: bool = False

    def validate(self, prefix: str) -> None:
        _positive(self, prefix, ["steps", "grad_accum", "log_every", "ckpt_every"])
        for name in ("transparency_warmup", "context_kl_warmup", "static_steps"):
            if getattr(self, name) < 0:
                raise ConfigError(f"{prefix}.{name} must be >= 0")
        if self.lr <= 0:
            raise ConfigError(f"{prefix}.lr must be > 0")
        if not 0.0 <= self.static_share < 1.0:
            raise ConfigError(f"{prefix}.static_share={self.static_share} must be in [0, 1) (a "
                              "fraction of the run; 0 = off)")
        if not 0.0 <= self.lr_decay <= 1.0:
            raise ConfigError(f"{prefix}.lr_decay={self.lr_decay} must be in [0, 1] (a fraction "
                              "of the run)")
        _choice(self, prefix, "cnn_memory", ["auto", "lean", "keep", "recompute"])


@dataclass
class LpwmConfig:
    model: ModelConfig = field(default_factory=ModelConfig)
    loss: LossConfig = field(default_factory=LossConfig)
    data: DataConfig = field(default_factory=DataConfig)
    train: TrainConfig = field(default_factory=TrainConfig)

    def validate(self) -> LpwmConfig:
        self.model.validate("model")
        self.loss.validate("loss")
        self.data.validate("data")
        self.train.validate("train")
        if self.model.kind == "dvae" and (self.train.static_background or self.loss.bg_clip_mean):
            raise ConfigError("train.static_background (loss.bg_clip_mean) needs a particle "
                              "model's background latent; model.kind='dvae' has none")
        return self

    def to_dict(self) -> dict[str, Any]:
        return _to_jsonable(dataclasses.asdict(self))

    def to_json(self, path: str | Path | None = None) -> str:
        text = json.dumps(self.to_dict(), indent=2, sort_keys=False)
        if path is not None:
            Path(path).write_text(text + "\n")
        return text

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> LpwmConfig:
        if not isinstance(d, dict):
            raise ConfigError(f"expected a config object, got {type(d).__name__}")
        return _from_dict(cls, d, "").validate()

    @classmethod
    def from_json(cls, path: str | Path) -> LpwmConfig:
        path = Path(path)
        try:
            data = json.loads(path.read_text())
        except (OSError, json.JSONDecodeError, UnicodeDecodeError) as e:
            raise ConfigError(f"{path}: cannot read a JSON config ({e})") from e
        try:
            return cls.from_dict(data)
        except ConfigError as e:
            raise ConfigError(f"{path}: {e}") from e


# ---------------------------------------------------------------------------------------------
# strict (de)serialisation


def _to_jsonable(x: Any) -> Any:
    if isinstance(x, dict):
        return {k: _to_jsonable(v) for k, v in x.items()}
    if isinstance(x, (list, tuple)):
        return [_to_jsonable(v) for v in x]
    return x


def _coerce(value: Any, tp: Any, key: str) -> Any:
    origin = typing.get_origin(tp)
    if dataclasses.is_dataclass(tp):
        if not isinstance(value, dict):
            raise ConfigError(f"{key}: expected a mapping, got {type(value).__name__}")
        return _from_dict(tp, value, key + ".")
    if origin is tuple:
        if not isinstance(value, (list, tuple)):
            raise ConfigError(f"{key}: expected a list, got {value!r}")
        args = typing.get_args(tp)
        if len(args) == 2 and args[1] is Ellipsis:
            return tuple(_coerce(v, args[0], f"{key}[{i}]") for i, v in enumerate(value))
        if len(args) != len(value):
            raise ConfigError(f"{key}: expected {len(args)} values, got {len(value)}")
        return tuple(_coerce(v, a, f"{key}[{i}]") for i, (v, a) in enumerate(zip(value, args, strict=True)))
    if tp is bool:
        if not isinstance(value, bool):
            raise ConfigError(f"{key}: expected true/false, got {value!r}")
        return value
    if tp is int:
        if isinstance(value, bool) or not isinstance(value, int):
            raise ConfigError(f"{key}: expected an integer, got {value!r}")
        return value
    if tp is float:
        if isinstance(value, bool) or not isinstance(value, (int, float)):
            raise ConfigError(f"{key}: expected a number, got {value!r}")
        return float(value)
    if tp is str:
        if not isinstance(value, str):
            raise ConfigError(f"{key}: expected a string, got {value!r}")
        return value
    return value


def _from_dict(cls: Any, d: dict[str, Any], prefix: str) -> Any:
    hints = typing.get_type_hints(cls)
    names = {f.name for f in dataclasses.fields(cls)}
    unknown = sorted(set(d) - names)
    if unknown:
        raise ConfigError(f"unknown key(s) {', '.join(prefix + u for u in unknown)}; "
                          f"valid keys here: {', '.join(sorted(names))}")
    kwargs = {k: _coerce(v, hints[k], prefix + k) for k, v in d.items()}
    return cls(**kwargs)


def apply_overrides(cfg: LpwmConfig, overrides: list[str]) -> LpwmConfig:
    """Apply `dotted.key=value` overrides (values parsed as JSON, else as a plain string)."""
    d = cfg.to_dict()
    for item in overrides:
        if "=" not in item:
            raise ConfigError(f"override {item!r}: expected key=value")
        key, raw = item.split("=", 1)
        parts = key.strip().split(".")
        node = d
        for i, p in enumerate(parts[:-1]):
            if not isinstance(node.get(p), dict):
                raise ConfigError(f"override {key!r}: {'.'.join(parts[:i + 1])} is not a section")
            node = node[p]
        if parts[-1] not in node:
            raise ConfigError(f"override {key!r}: unknown key; valid keys here: "
                              f"{', '.join(sorted(node))}")
        try:
            value = json.loads(raw)
        except json.JSONDecodeError:
            value = raw
        if isinstance(node[parts[-1]], float) and isinstance(value, int):
            value = float(value)
        node[parts[-1]] = value
    return LpwmConfig.from_dict(d)


def _positive(obj: Any, prefix: str, names: list[str]) -> None:
    for n in names:
        if getattr(obj, n) <= 0:
            raise ConfigError(f"{prefix}.{n}={getattr(obj, n)} must be > 0")


def _choice(obj: Any, prefix: str, name: str, options: list[str]) -> None:
    if getattr(obj, name) not in options:
        raise ConfigError(f"{prefix}.{name}={getattr(obj, name)!r}: expected one of {options}")
