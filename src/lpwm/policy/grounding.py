"""Action-grounded latent policy (not in the paper): fine-tune the latent policy's head of a
trained LPWM so that its latent actions decode, through the policy's frozen mapping network, to
the expert's actions.

Why. The controller of the paper (`lpwm.policy.controller`) samples latent actions from the
latent policy p(z_c^t | z^<=t, goal), imagines with them and maps the re-inferred latent actions
to actions. The latent policy is trained inside the world model's ELBO only, by the KL to the
inverse head's posterior. On the pusher this prior keeps what is common to all moves and loses
which way the stick goes: its means decode no better than a constant action (`lpwm policy
diagnose`, rows "latent policy means/samples"; docs/policy.md).

What. Everything but the prior head (and, with `goal_attention`, the goal-attention blocks
in front of it) stays frozen: encoder, dynamics, the context backbone and the
inverse head (so the mapping network's inputs do not change) and the mapping network. The
prior head (the Linear that reads the backbone's token h_t and gives the mean and log-variance
of z_c^t per particle) is trained on the (video, action) pairs of the mapping network with

    loss = ||a_t - mapping(z, s_t)||_1 + kl_weight * mean_tokens KL(q(z_c^t | z^<=t+1) || p(z_c^t | z^<=t))

where z = the prior mean (default; the controller then runs with `--mean`) or z ~ p
(reparameterised, `sample=True`), s_t the particle states of a
state-aware mapping, and KL the world model's own context KL (summed over d_c, averaged over
tokens), which keeps the proposals where the dynamics and the inverse head were trained. The
result is a policy folder like the input one whose world weights carry the new prior head; the
controller, `policy eval` and `diagnose` use it unchanged.

goal_attention = N > 0 (not in the reference; `lpwm policy ground --goal-attention N`): the head
first refines h_t with N `lpwm.nn.goal_attention.GoalAttention` blocks, which attend to the goal
image's projected particle tokens and to the other tokens of the frame. Their residual branches
start at zero, so training starts from the input policy exactly; the folder written records
`model.world.policy_goal_layers=N` in its world config, and the controller builds the world
model with the blocks.
"""
from __future__ import annotations

import copy
from dataclasses import dataclass
from pathlib import Path
from typing import Optional

import torch

from lpwm.nn.goal_attention import GoalAttentionStack
from lpwm.policy.config import GroundingConfig
from lpwm.policy.loop import FitResult, action_loss, fit, optimizer_step
from lpwm.policy.mapping import lpwm_policy_from
from lpwm.policy.pairs import LatentActionPairs
from lpwm.policy.pairs_cache import cached_pairs
from lpwm.policy.store import check_new_folder, load_policy, save_policy
from lpwm.utils import resolve_device


def gaussian_kl(mu_q: torch.Tensor, logvar_q: torch.Tensor, mu_p: torch.Tensor,
                logvar_p: torch.Tensor) -> torch.Tensor:
    """KL(N(mu_q, e^logvar_q) || N(mu_p, e^logvar_p)) of diagonal Gaussians, summed over the
    last axis: [...]."""
    return 0.5 * (logvar_p - logvar_q + (logvar_q.exp() + (mu_q - mu_p).pow(2)) / logvar_p.exp()
                  - 1.0).sum(-1)


class PriorHead(torch.nn.Module):
    """The latent policy's head as grounding trains it, on pairs' view-major tokens.

    linear: the world's `prior_head`; goal_attn: its `prior_goal_attn` (a
    `GoalAttentionStack`) or None. h [S, V*n, D], goal tokens [S, V*n, D] and particle states
    [S, V*n, 3] (each or None) -> [S, V*n, 2 d_c], as `LatentActionModule.prior` gives per
    view."""

    def __init__(self, linear: torch.nn.Module, goal_attn: Optional[torch.nn.Module] = None,
                 n_views: int = 1):
        super().__init__()
        self.linear, self.goal_attn, self.n_views = linear, goal_attn, n_views

    def forward(self, h: torch.Tensor, goal: Optional[torch.Tensor] = None,
                state: Optional[torch.Tensor] = None) -> torch.Tensor:
        if self.goal_attn is not None:
            s, n, d = h.shape

            def per_view(x):  # [S, V*n, .] (views major) -> [S*V, 1, n, .]
                return None if x is None else x.reshape(s * self.n_views, 1, n // self.n_views, -1)

            h = self.goal_attn(per_view(h), per_view(goal), per_view(state)).reshape(s, n, d)
        return self.linear(h)

    def world_state(self) -> dict[str, torch.Tensor]:
        """The head's weights under the world model's parameter names."""
        sd = {f"context.prior_head.{k}": v for k, v in self.linear.state_dict().items()}
        if self.goal_attn is not None:
            sd.update({f"context.prior_goal_attn.{k}": v
                       for k, v in self.goal_attn.state_dict().items()})
        return sd


@dataclass
class PriorBatch:
    """Pairs of `latent_action_pairs(..., prior_inputs=True)` on one device (`batch_of`): h
    [S, N, D], z / z_logvar [S, N, d_c], actions [S, A], the particle states [S, N, 3] when
    the pairs carry them, and each pair's goal tokens goal [S, N, D] for a goal-conditioned
    world model."""

    h: torch.Tensor
    z: torch.Tensor
    z_logvar: torch.Tensor
    actions: torch.Tensor
    state: Optional[torch.Tensor] = None
    goal: Optional[torch.Tensor] = None


class PriorObjective:
    """The grounding loss of a prior head on cached pairs (module docstring).

    head: a `PriorHead` (or a module h -> [S, N, 2 d_c], such as the world's `prior_head`),
    evaluated on `PriorBatch`es."""

    def __init__(self, head: torch.nn.Module, mapping, kl_weight: float, loss: str = "l1"):
        self.head, self.mapping, self.kl_weight, self.loss = head, mapping, kl_weight, loss

    def proposals(self, h: torch.Tensor, goal: Optional[torch.Tensor] = None,
                  state: Optional[torch.Tensor] = None) -> tuple[torch.Tensor, torch.Tensor]:
        """Prior mean and log-variance [S, N, d_c] of backbone tokens h [S, N, D] (with the goal
        tokens and particle states [S, N, 3] for a goal-attention head)."""
        out = self.head(h, goal, state) if isinstance(self.head, PriorHead) else self.head(h)
        mu, logvar = out.chunk(2, dim=-1)
        return mu, logvar

    def decode(self, z: torch.Tensor, state: Optional[torch.Tensor]) -> torch.Tensor:
        """Actions [S, A] of latent actions z [S, N, d_c] through the mapping network."""
        return self.mapping(z[:, None], None if state is None else state[:, None])[:, 0]

    def __call__(self, batch: PriorBatch, sample: bool = True,
                 gen: Optional[torch.Generator] = None) -> tuple[torch.Tensor, dict[str, float]]:
        """(loss, {"action": its action error, "kl": its mean context KL}) on a batch of pairs;
        sample: decode one reparameterised sample per pair (drawn with `gen`), else the means."""
        mu, logvar = self.proposals(batch.h, batch.goal, batch.state)
        z = mu
        if sample:
            eps = torch.randn(mu.shape, generator=gen, device="cpu").to(mu.device)
            z = mu + (0.5 * logvar).exp() * eps
        state = batch.state if self.mapping.cfg.state_dim else None
        act = action_loss(self.decode(z, state), batch.actions, kind=self.loss)
        kl = gaussian_kl(batch.z, batch.z_logvar, mu, logvar).mean()
        return act + self.kl_weight * kl, {"action": act.item(), "kl": kl.item()}


def batch_of(pairs: LatentActionPairs, idx: torch.Tensor, dev) -> PriorBatch:
    """The pairs idx [S] of `latent_action_pairs(..., prior_inputs=True)` on `dev`, with each
    pair's goal tokens when the pairs carry them."""
    if pairs.h is None:
        raise ValueError("grounding needs the pairs of latent_action_pairs(..., prior_inputs=True)")

    def rows(t: Optional[torch.Tensor]) -> Optional[torch.Tensor]:
        return None if t is None else t[idx].to(dev)

    goal = pairs.goal_tokens(idx)
    return PriorBatch(rows(pairs.h), rows(pairs.z), rows(pairs.z_logvar), rows(pairs.actions),
                      rows(pairs.state), None if goal is None else goal.to(dev))


@torch.no_grad()
def evaluate_prior(objective: PriorObjective, pairs: LatentActionPairs, dev, seed: int = 0,
                   chunk: int = 2048) -> dict[str, float]:
    """Mean over `pairs` of the action error of the prior's means ("means") and of one sample
    per pair ("samples"), and of the context KL ("kl")."""
    objective.head.eval()
    gen = torch.Generator().manual_seed(seed)
    tot = {"means": 0.0, "samples": 0.0, "kl": 0.0}
    for s in range(0, len(pairs), chunk):
        b = batch_of(pairs, torch.arange(s, min(s + chunk, len(pairs))), dev)
        n = len(b.h)
        _, m = objective(b, sample=False)
        _, r = objective(b, sample=True, gen=gen)
        tot["means"] += m["action"] * n
        tot["samples"] += r["action"] * n
        tot["kl"] += m["kl"] * n
    return {k: v / len(pairs) for k, v in tot.items()}


def ground_latent_policy(policy, data_dir, out, config: Optional[GroundingConfig] = None
                         ) -> FitResult:
    """Fine-tune the prior head of the LPWM policy folder `policy` on `data_dir` and write the
    grounded policy to `out` (module docstring), as `config` (default `GroundingConfig()`)
    says. Returns the `FitResult`, whose `extra` holds the validation errors before
    ("before_*") and after grounding. config.pairs_cache: a folder where the pairs are read
    from or written to (`lpwm.policy.pairs_cache`). config.goal_attention: the number of
    goal-attention blocks to add in front of the head (module docstring); a policy that has
    them keeps them (0 or the same number)."""
    c = config or GroundingConfig()
    if Path(out).resolve() == Path(policy).resolve():
        raise ValueError(f"--out {out} is the input policy; write the grounded policy elsewhere")
    out = check_new_folder(out, c.overwrite)
    if c.kl_weight < 0:
        raise ValueError(f"kl_weight={c.kl_weight}: must be >= 0")
    dev = resolve_device(c.device)
    torch.manual_seed(c.seed)
    meta, weights = load_policy(policy, kind="lpwm", device="cpu")  # the CPU copy is saved back
    world, mapping, _ = lpwm_policy_from(meta, weights, dev)
    if world.cfg.world.ctx_pool != "none":
        raise ValueError(f"{policy}: the world model has one global latent action per frame "
                         f"(model.world.ctx_pool={world.cfg.world.ctx_pool}); grounding fine-tunes "
                         "the per-particle latent policy head (ctx_pool=none)")
    w = world.cfg.world
    if c.goal_attention < 0:
        raise ValueError(f"goal_attention={c.goal_attention}: must be >= 0")
    if c.goal_attention and not w.goal_condition:
        raise ValueError(f"{policy}: --goal-attention needs a goal-conditioned world model "
                         "(model.world.goal_condition=true)")
    if c.goal_attention and w.policy_goal_layers not in (0, c.goal_attention):
        raise ValueError(f"{policy}: its latent policy already has {w.policy_goal_layers} "
                         f"goal-attention blocks; --goal-attention {c.goal_attention} differs")
    for p in list(world.parameters()) + list(mapping.parameters()):
        p.requires_grad_(False)
    # particle states: for a state-aware mapping, and for the goal-attention head
    state = (bool(mapping.cfg.state_dim) or bool(c.goal_attention)
             or world.context.prior_goal_attn is not None)
    kw = dict(device=dev, progress=c.progress, state=state, prior_inputs=True)
    train = cached_pairs(c.pairs_cache, world, data_dir, c.split, c.window_stride, **kw)
    val = None
    if c.val_split:
        try:
            val = cached_pairs(c.pairs_cache, world, data_dir, c.val_split, c.window_stride, **kw)
        except (FileNotFoundError, ValueError, KeyError) as e:
            print(f"no validation ({e})")
    loss_kind = meta["optim"]["loss"]
    ctx = world.context
    goal_attn = copy.deepcopy(ctx.prior_goal_attn)
    if goal_attn is None and c.goal_attention:
        goal_attn = GoalAttentionStack(w.dim, w.ctx_heads, c.goal_attention)
    head = PriorHead(copy.deepcopy(ctx.prior_head), goal_attn, world.cfg.particles.n_views).to(dev)
    for p in head.parameters():
        p.requires_grad_(True)
    objective = PriorObjective(head, mapping, c.kl_weight, loss_kind)
    extra: dict = {}
    if val is not None:
        before = evaluate_prior(PriorObjective(PriorHead(ctx.prior_head, ctx.prior_goal_attn,
                                                         world.cfg.particles.n_views),
                                               mapping, c.kl_weight, loss_kind), val, dev, c.seed)
        extra.update({f"before_{k}": v for k, v in before.items()})
        print(f"latent policy before grounding: val {loss_kind} means {before['means']:.4f}, samples "
              f"{before['samples']:.4f}, context KL {before['kl']:.4f}", flush=True)
    opt = torch.optim.AdamW(head.parameters(), lr=c.lr, weight_decay=c.weight_decay)
    gen = torch.Generator().manual_seed(c.seed)

    def step_fn(step: int) -> float:
        head.train()
        idx = torch.randint(0, len(train), (c.batch_size,), generator=gen)
        loss, _ = objective(batch_of(train, idx, dev), sample=c.sample, gen=gen)
        return optimizer_step(opt, loss)

    def val_fn() -> Optional[float]:
        if val is None:
            return None
        r = evaluate_prior(objective, val, dev, c.seed)
        extra.update(val_means=r["means"], val_samples=r["samples"], val_kl=r["kl"])
        return r["samples" if c.sample else "means"] + c.kl_weight * r["kl"]

    if goal_attn is not None:  # the folder's world model is built with the module
        world_meta = copy.deepcopy(meta["world"])
        world_meta["config"]["model"]["world"]["policy_goal_layers"] = len(goal_attn.blocks)
        meta = {**meta, "world": world_meta}
    grounded = {**meta, "grounding": {
        "from": str(Path(policy).resolve()), "data": str(Path(data_dir).resolve()),
        "split": c.split, "val_split": c.val_split, "pairs": len(train),
        "window_stride": c.window_stride, "steps": c.steps, "batch_size": c.batch_size,
        "lr": c.lr, "kl_weight": c.kl_weight, "sample": c.sample,
        "weight_decay": c.weight_decay, "seed": c.seed,
        "goal_attention": 0 if goal_attn is None else len(goal_attn.blocks)}}

    def save_fn(step: int, record: dict) -> None:
        world_sd = {**weights["world"], **{k: v.detach().cpu() for k, v in head.world_state().items()}}
        new = {**weights, "world": world_sd}
        save_policy(out, "lpwm", new, dict(grounded, grounding_train={**record, **extra}))

    result = fit(step_fn, c.steps, save_fn=save_fn, val_fn=val_fn, ckpt_every=c.ckpt_every,
                 progress=c.progress, desc="grounding")
    result.extra = dict(extra)
    return result
