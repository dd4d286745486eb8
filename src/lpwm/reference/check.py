"""`lpwm reference-check CASE`: reproduce a golden fixture of the reference implementation.

Loads the case's weights through the converter, runs the recorded forward (deterministic, eval
mode), both losses, the gradient check and both rollouts, and compares every recorded output.
Tolerances: tensors 1e-4 absolute (float32, docs/reference.md §11), rollout latents
included; the frames *rendered* from a 10-step rollout 3e-4: they are drawn from latents that
match to about 2e-6, but placing a glimpse divides positions by the particle's scale, so a small
generated particle turns a 2e-6 position difference into ~1e-4 in pixels (measured 0.2-1.8e-4
depending on the thread count); scalar losses 1e-5 relative (they are float32 sums of up to
1e4 terms, whose rounding alone exceeds 1e-4 absolute); gradients 1e-4 + 1e-4 * max|g_ref| per
tensor, the fixtures' own suggestion (float32 sums in a thread-dependent order move a gradient
entry of size ~4 by ~1e-4; docs/reference.md, "Tolerances").

Two quantities get the same relative precision as the losses because their rounding grows with
their size. The Beta concentrations of the transparency (`*transp_a*`, `*transp_b*`) are
exponentials of the transparency logit (up to r_max = 100): each element within
max(1e-4, 1e-5 |ref|). `loss_obj_reg` = (sum_m z_t)^2 is a square, which doubles the relative
error of the sum: 2e-5 relative. (Measured on lpwm_normrgb, where b reaches 79: the reference
implementation itself, run on another CPU than the one that recorded the fixture, is 1.5e-4
off in b and 1.2e-5 relative off in loss_obj_reg; lpwm is within 1.2e-5 and 1e-7 of that run.)
"""
from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path

import torch

from lpwm.config import LossConfig, ModelConfig
from lpwm.objective import elbo
from lpwm.reference.convert import load_reference_weights
from lpwm.reference.fixtures import ReferenceCase, load_case, read_npz
from lpwm.reference.world_keys import configs_from_model_kwargs
from lpwm.safety import get_field, read_json_file
from lpwm.world_model import WorldModel

TOL_ABS = 1e-4
TOL_ROLLOUT_FRAMES = 3e-4
TOL_LOSS_REL = 1e-5
TOL_OBJ_REG_REL = 2e-5  # (sum z)^2 doubles the relative error of the sum


@dataclass
class Check:
    name: str
    diff: float
    tol: float
    kind: str = "abs"

    @property
    def ok(self) -> bool:
        return self.diff <= self.tol


def build_from_case(case: ReferenceCase) -> WorldModel:
    p, w = configs_from_model_kwargs(case.config["model_kwargs"])
    model = WorldModel(ModelConfig(particles=p, world=w)).eval()
    load_reference_weights(model, case.state_dict)
    return model


def _loss_cfg(case: ReferenceCase) -> LossConfig:
    lc = case.config["loss_kwargs"]
    return LossConfig(recon=lc.get("recon_loss_type", "mse"), beta_rec=lc["beta_rec"], beta_kl=lc["beta_kl"],
                      beta_dyn=lc["beta_dyn"], beta_obj=lc["beta_obj"], kl_balance=lc["kl_balance"],
                      beta_dyn_rec=lc["beta_dyn_rec"], use_done_mask=False)


def _cond(case: ReferenceCase):
    get = case.inp
    has = case.inputs
    return dict(actions=get("actions") if "actions" in has else None,
                lang=get("lang_embed") if "lang_embed" in has else None,
                goal=get("x_goal") if "x_goal" in has else None)


def _forward_map(out, model: WorldModel | None = None) -> dict[str, torch.Tensor]:
    """Our tensors under the fixture's names. The reference records the decoder's pixels in
    the model's range, except the foreground, which it maps back to [0, 1] (`model.to_rgb`, a
    no-op unless normalize_rgb)."""
    p = out.post
    fg = out.render.fg if model is None else model.to_rgb(out.render.fg)
    m = {"prop/kp": p.kp, "prop/var": p.kp_var, "prop/heatmap": p.heatmap,
         "post/z_anchor": p.anchor, "post/offset_mu": p.offset_mu, "post/offset_logvar": p.offset_logvar,
         "post/pos_mu": p.pos_mu, "post/z_pos": p.z_pos, "post/scale_mu": p.scale_mu,
         "post/scale_logvar": p.scale_logvar, "post/z_scale": p.z_scale, "post/depth_mu": p.depth_mu,
         "post/depth_logvar": p.depth_logvar, "post/z_depth": p.z_depth, "post/transp_a": p.transp_a,
         "post/transp_b": p.transp_b, "post/z_transp": p.z_transp, "post/feat_mu": p.feat_mu,
         "post/feat_logvar": p.feat_logvar, "post/z_feat": p.z_feat, "post/bg_mu": p.bg_mu,
         "post/bg_logvar": p.bg_logvar, "post/z_bg": p.z_bg, "post/feat_glimpse_mu": p.feat_glimpse_mu,
         "post/bg_enc_mu": p.bg_enc_mu, "post/bg_enc_mask": p.bg_enc_mask, "post/app_glimpses": p.app_glimpses,
         "attr/glimpses": p.attr_glimpses, "filter/V": p.V, "filter/V_parts": p.V_parts,
         "dec/rec": out.rec, "dec/glimpses_rgba": out.render.glimpses, "dec/alpha_masks": out.render.alpha_masks,
         "dec/bg_mask": out.render.bg_mask, "dec/fg": fg,
         "dec/bg_rec": out.render.bg}
    if p.enc_idx is not None:
        m["filter/enc_idx"] = p.enc_idx[:, 0]
    else:
        m["filter/render_idx"] = p.render_idx
    if out.ctx is not None:
        c, d = out.ctx, out.dyn
        m.update({"ctx/post_mu": c.post_mu, "ctx/post_logvar": c.post_logvar, "ctx/z_post": out.z_context,
                  "ctx/prior_mu": c.prior_mu, "ctx/prior_logvar": c.prior_logvar, "ctx/z_prior": c.prior_mu})
        for k in ("pos_mu", "pos_logvar", "scale_mu", "scale_logvar", "depth_mu", "depth_logvar",
                  "transp_a", "transp_b", "feat_mu", "feat_logvar", "bg_mu", "bg_logvar"):
            m["dyn/" + k] = getattr(d, k)
        if out.goal_proj is not None:
            m["ctx/goal_proj"] = out.goal_proj
    return m


def _cmp(name: str, ours: torch.Tensor, ref: torch.Tensor, n_frames: int | None = None,
         tol: float = TOL_ABS) -> Check:
    ours = ours.detach()
    if n_frames is not None and ref.dim() > 2 and ours.dim() > 1 and ref.shape[1] == n_frames + 1 \
            and ours.shape[1] == n_frames:
        ref = ref[:, :n_frames]  # goal cases record the goal frame last; it is checked via goal_proj
    if ours.numel() != ref.numel():
        return Check(name, float("inf"), tol, "shape")
    diff = (ours.reshape(ref.shape).double() - ref.double()).abs()
    if "transp_a" in name or "transp_b" in name:  # exponentials: elementwise relative floor
        tols = torch.clamp(TOL_LOSS_REL * ref.double().abs(), min=tol)
        worst = int(torch.argmax(diff / tols))
        return Check(name, diff.flatten()[worst].item(), tols.flatten()[worst].item())
    return Check(name, diff.max().item(), tol)


def run_checks(path: str | Path) -> list[Check]:
    case = load_case(path)
    torch.manual_seed(0)
    model = build_from_case(case)
    x = case.inp("x")
    if x.dim() == 4:
        x = x[:, None]
    cond = _cond(case)
    checks = []
    for mode in ("normal", "warmup"):
        out = model(x, deterministic=True, **cond)
        if mode == "normal":
            for k, v in _forward_map(out, model).items():
                if k in case.outputs:
                    checks.append(_cmp(k, v, case.out(k), x.shape[1]))
        loss, logs = elbo(out, x, model.cfg.particles, _loss_cfg(case), warmup=(mode == "warmup"))
        for k, v in logs.items():
            key = f"loss/{mode}/{k}"
            if key in case.outputs:
                r = float(case.outputs[key])
                tol = TOL_OBJ_REG_REL if k == "loss_obj_reg" else TOL_LOSS_REL
                checks.append(Check(key, abs(float(v) - r) / max(abs(r), 1e-6), tol, "rel"))
        if mode == "normal" and (case.path / "grads.npz").is_file():
            checks += _grad_checks(model, loss, case)
    if case.rollout is not None:
        checks += _rollout_checks(model, case)
    return checks


def _grad_checks(model: WorldModel, loss: torch.Tensor, case: ReferenceCase) -> list[Check]:
    from lpwm.reference.convert import convert_key
    model.zero_grad()
    loss.backward()
    params = dict(model.named_parameters())
    out = []
    grads = read_npz(case.path / "grads.npz")
    for ref_key, ref_grad in grads.items():
        nk = convert_key(ref_key)
        if nk is None or nk not in params:
            continue
        ref = torch.from_numpy(ref_grad).double()
        ours = params[nk].grad
        if ours is None:
            out.append(Check(f"grad/{ref_key}", float("inf"), 0.0))
            continue
        tol = TOL_ABS + TOL_ABS * ref.abs().max().item()
        out.append(Check(f"grad/{ref_key}", (ours.double() - ref).abs().max().item(), tol))
    info = read_json_file(case.path / "grads.json", ValueError)
    total = sum(float(p.grad.double().pow(2).sum()) for p in model.parameters() if p.grad is not None) ** 0.5
    ref_total = get_field(info, "total_grad_norm_unique_params", float, str(case.path / "grads.json"),
                      ValueError)
    out.append(Check("grad/total_norm", abs(total - ref_total) / ref_total, TOL_LOSS_REL, "rel"))
    model.zero_grad()
    return out


def _rollout_checks(model: WorldModel, case: ReferenceCase) -> list[Check]:
    r = case.rollout
    clip = case.inp("clip")
    if "clip_views" in case.inputs:
        cv = case.inp("clip_views")  # [S, F, V, C, H, W] -> [S*V, F, C, H, W]
        clip = cv.transpose(1, 2).flatten(0, 1)
    acts = case.inp("actions_clip") if "actions_clip" in case.inputs else None
    cond = _cond(case)
    roll_cfg = case.config.get("rollout", {})
    c = int(roll_cfg.get("cond_steps", 2))
    h = int(roll_cfg.get("generated", clip.shape[1] - c))
    out = []
    for tag in ("policy", "latent_action"):
        inp = clip if tag == "latent_action" else clip[:, :c]
        roll = model.rollout(inp, c, h, mode=tag, deterministic=True, actions=acts,
                             lang=cond["lang"], goal=cond["goal"])
        ours = {"frames": roll.frames,  # then z_pos, ..., z_bg: the fixtures' names
                **{f"z_{f}": getattr(roll.state, f) for f in roll.state.FIELDS},
                "z_context": roll.z_context, "render_idx_generated": roll.render_idx_generated,
                "goal_proj": roll.goal_proj}
        for k, value in ours.items():
            key = f"{tag}/{k}"
            if key in r:
                tol = TOL_ROLLOUT_FRAMES if k == "frames" else TOL_ABS
                out.append(_cmp("rollout/" + key, value, torch.from_numpy(r[key]), tol=tol))
    return out


def main_check(path: str, as_json: bool = False) -> int:
    checks = run_checks(path)
    bad = [c for c in checks if not c.ok]
    if as_json:
        print(json.dumps([dict(name=c.name, diff=c.diff, tol=c.tol, ok=c.ok) for c in checks], indent=1))
    else:
        width = max(len(c.name) for c in checks)
        for c in checks:
            print(f"{c.name:<{width}}  {c.kind:>3} {c.diff:9.2e}  tol {c.tol:.0e}  {'ok' if c.ok else 'FAIL'}")
        print(f"{Path(path).name}: {len(checks) - len(bad)} passed, {len(bad)} failed")
    return 1 if bad else 0
