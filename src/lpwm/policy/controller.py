"""Goal-conditioned control with a pre-trained LPWM and the mapping network (paper Appendix
"Policy Learning with Latent Particle World Models", "Inference and planning" and the inference
loop of its pseudocode figure; docs/reference.md §10).

Each plan, from the last observed frames and the goal image:

1. unroll the goal-conditioned LPWM: the first `history` (<= T+1) real frames are encoded,
   then k = `horizon` new particle states are generated, each by sampling a latent action from
   the latent policy p(z_c^t | z^<=t, c = z_g) and applying the dynamics (k+1 particle states
   counting the current one);
2. re-run the latent inverse-dynamics head on the imagined particle trajectory, giving k latent
   actions (the paper found the inverse latents map better than the policy's own samples:
   they match what the mapping network was trained on; `latent="policy"` uses the samples;
   `latent="particles"`, not in the paper, maps the imagined particles' own changes with the
   particle probe of `lpwm policy train --probe-particles` instead of latent actions);
3. map them to k real actions and execute the first `execute` (default all k) of them, then
   observe and plan again, until the episode ends.

Batched candidates: with `candidates` = N > 1 the rollout is run once for N copies of the
observation (N sampled latent-action sequences) and the plan whose imagined final state is
closest to the goal is kept: a transparency-weighted Chamfer distance between the final
particles and the goal image's particles in (position, features) ("particles"), or the
squared error between the decoded final frame and the goal image ("pixels").
"""
from __future__ import annotations

from collections import deque
from dataclasses import dataclass, field
from typing import Optional

import numpy as np
import torch

from lpwm.policy.pairs import (
    check_world_model,
    encode_states,
    goal_images_of,
    images_of,
    inverse_latent_actions,
    particle_changes,
    particle_state,
    view_major,
)

LATENTS = ("inverse", "policy", "particles")  # what the controller maps to actions


@dataclass
class ControllerConfig:
    """horizon: k actions per plan (None: T+1-history, so that the plan fits one context
    window); execute: actions executed before replanning (None: all k); history: real frames
    conditioning each rollout (1 <= history <= T+1); candidates: latent-action sequences sampled
    per plan (in one batched rollout); sample: sample latent actions from the latent policy (the
    paper) or take its means; latent: "inverse" (paper), "policy" or "particles" (the imagined
    particle changes through the particle probe, not in the paper); score: "particles" or
    "pixels" (how candidates are ranked); feat_weight: weight of the feature distance in the
    particle score."""

    horizon: Optional[int] = None
    execute: Optional[int] = None
    history: int = 2
    candidates: int = 1
    sample: bool = True
    latent: str = "inverse"
    score: str = "particles"
    feat_weight: float = 0.1

    def validate(self, T: int) -> ControllerConfig:
        if not 1 <= self.history <= T + 1:
            raise ValueError(f"controller history={self.history} must be in [1, T+1={T + 1}]")
        k = self.horizon if self.horizon is not None else max(T + 1 - self.history, 1)
        if k < 1:
            raise ValueError(f"controller horizon={self.horizon} must be >= 1")
        e = self.execute if self.execute is not None else k
        if not 1 <= e <= k:
            raise ValueError(f"controller execute={self.execute} must be in [1, horizon={k}]")
        if self.candidates < 1:
            raise ValueError(f"controller candidates={self.candidates} must be >= 1")
        if self.latent not in LATENTS:
            raise ValueError(f"controller latent={self.latent!r}: expected one of {', '.join(LATENTS)}")
        if self.score not in ("particles", "pixels"):
            raise ValueError(f"controller score={self.score!r}: expected 'particles' or 'pixels'")
        return ControllerConfig(k, e, self.history, self.candidates, self.sample, self.latent,
                                self.score, self.feat_weight)


def particle_goal_distance(pos, feat, transp, goal_pos, goal_feat, goal_transp,
                           feat_weight: float = 0.1, threshold: float = 0.5) -> torch.Tensor:
    """Symmetric Chamfer distance between particle sets, weighted by transparency.

    pos [N, M, 2], feat [N, M, d], transp [N, M, 1] (candidates); goal_* [1 or N, M, ·].
    The cost of a pair is |p_i - p_j|^2 + feat_weight * |f_i - f_j|^2 / d; particles more
    transparent than `threshold` cannot be matched (cost + 1e3). Returns [N].
    """
    d = feat.shape[-1]
    cost = (torch.cdist(pos, goal_pos.expand_as(pos)) ** 2
            + feat_weight * torch.cdist(feat, goal_feat.expand_as(feat)) ** 2 / d)  # [N, M, M]
    w, wg = transp[..., 0], goal_transp.expand_as(transp)[..., 0]
    to_goal = (cost + 1e3 * (wg < threshold).float()[:, None, :]).min(-1).values  # [N, M]
    to_cand = (cost + 1e3 * (w < threshold).float()[:, :, None]).min(-2).values  # [N, M]
    return ((w * to_goal).sum(-1) / w.sum(-1).clamp_min(1e-6)
            + (wg * to_cand).sum(-1) / wg.sum(-1).clamp_min(1e-6))


@torch.no_grad()
def rollout_actions(world, roll, cond: int, latent: str, net) -> torch.Tensor:
    """The actions a plan maps from a rollout: [B, k, A] for a `lpwm.rollout.Rollout` (or any
    object with its `state`, `goal_proj` and `z_context`) of B*V sequences whose first
    `cond` frames are real and whose last k transitions are the plan's.

    latent "inverse": the inverse head re-run on the imagined particles (the paper); "policy":
    the rollout's own latent actions; "particles": the imagined particle changes
    (`particle_changes`). net: the mapping network for that input (the particle probe for
    "particles"); a state-aware one (`state_dim` > 0, `lpwm policy train --with-state`) also
    gets the rollout's particle states at the start of each transition (`particle_state`).
    """
    if latent == "inverse":
        z = inverse_latent_actions(world, roll.state, roll.goal_proj, first=cond - 1)
    elif latent == "policy":
        z = roll.z_context[:, cond - 1:]
    elif latent == "particles":  # the transitions' own particle changes, from the last real frame on
        z = particle_changes(roll.state.pos[:, cond - 1:], roll.state.transp[:, cond - 1:])
    else:
        raise ValueError(f"latent={latent!r}: expected one of {', '.join(LATENTS)}")
    V = world.cfg.particles.n_views
    state = None
    if net.cfg.state_dim:
        past = roll.state[:, cond - 1:-1]
        state = view_major(particle_state(past.pos, past.transp), V)
    return net(view_major(z, V), state)


@dataclass
class Plan:
    """One plan: actions [k, A] (the chosen candidate), the candidates' scores [N], the chosen
    index, and the imagined frames of the chosen candidate [V, history + k, 3, H, W]."""

    actions: np.ndarray
    scores: np.ndarray
    chosen: int
    frames: torch.Tensor = field(repr=False)


class LPWMController:
    """The closed-loop policy: `reset(goal)` once per episode, then `act(obs)` every step.

    world: a goal-conditioned LPWM (frozen, eval mode; an unconditional one also runs, and then
    the goal acts only through the choice among candidates); mapping: a trained MappingNetwork;
    particle_mapping: the policy's particle probe (`load_particle_mapping`), needed for
    `latent="particles"`. Observations and goals are uint8 [V, H, W, 3].
    """

    name = "lpwm"

    def __init__(self, world, mapping, config: Optional[ControllerConfig] = None,
                 device="cpu", seed: int = 0, particle_mapping=None):
        check_world_model(world)
        self.world, self.mapping = world.eval(), mapping.eval()
        self.T = world.cfg.world.horizon
        self.cfg = (config or ControllerConfig()).validate(self.T)
        if self.cfg.latent == "particles" and particle_mapping is None:
            raise ValueError("controller latent='particles' needs the policy's particle mapping "
                             "(train it with `lpwm policy train ... --probe-particles`)")
        self.particle_mapping = None if particle_mapping is None else particle_mapping.eval()
        self.device = torch.device(device)
        p = world.cfg.particles
        self.image_size, self.n_views = p.image_size, p.n_views
        self.gen = torch.Generator(device="cpu").manual_seed(seed)
        self.history: deque = deque(maxlen=self.T + 1)
        self.queue: list[np.ndarray] = []
        self.goal = None
        self.plans = 0
        self.last_plan: Optional[Plan] = None

    def _check_image(self, img: np.ndarray, what: str) -> np.ndarray:
        img = np.asarray(img)
        want = (self.n_views, self.image_size, self.image_size, 3)
        if img.shape != want or img.dtype != np.uint8:
            raise ValueError(f"{what}: expected uint8 {list(want)} (the world model's views and "
                             f"image size), got {img.dtype} {list(img.shape)}")
        return img

    @torch.no_grad()
    def reset(self, goal: np.ndarray, seed: Optional[int] = None) -> None:
        """Start an episode towards `goal` uint8 [V, H, W, 3]."""
        self.goal = goal_images_of(self._check_image(goal, "goal")[None], self.device)  # [V, 3, H, W]
        self.goal_state = encode_states(self.world, self.goal[:, None])  # [V, 1, M, ·]
        self.history.clear()
        self.queue = []
        self.plans = 0
        if seed is not None:
            self.gen.manual_seed(int(seed))

    def act(self, obs: np.ndarray) -> np.ndarray:
        """The next action (float32 [A]) for observation `obs` uint8 [V, H, W, 3]."""
        if self.goal is None:
            raise RuntimeError("LPWMController.act called before reset(goal)")
        self.history.append(self._check_image(obs, "observation"))
        if not self.queue:
            plan = self.plan()
            self.queue = list(plan.actions[: self.cfg.execute])
        return self.queue.pop(0)

    @torch.no_grad()
    def plan(self) -> Plan:
        """Imagine `candidates` futures from the current history and return the best plan."""
        cfg, V, N = self.cfg, self.n_views, self.cfg.candidates
        frames = list(self.history)[-cfg.history:]
        clip = images_of(np.stack(frames)[None], self.device)  # [V, c, 3, H, W]
        cond = clip.shape[1]
        clip = clip.repeat(N, 1, 1, 1, 1)  # [N*V, ...], view inner
        goal = self.goal.repeat(N, 1, 1, 1) if self.world.cfg.world.goal_condition else None
        seed = int(torch.randint(0, 2**62, (1,), generator=self.gen))
        # The sampling follows the controller's generator and leaves the caller's RNG alone.
        devices = [torch.cuda.current_device()] if self.device.type == "cuda" else []
        with torch.random.fork_rng(devices=devices):
            torch.manual_seed(seed)
            roll = self.world.rollout(clip, cond=cond, horizon=cfg.horizon, mode="policy",
                                      deterministic=not cfg.sample, goal=goal)
        net = self.particle_mapping if cfg.latent == "particles" else self.mapping
        actions = rollout_actions(self.world, roll, cond, cfg.latent, net).cpu().numpy()  # [N, k, A]
        scores = self._scores(roll) if N > 1 else np.zeros(1)
        best = int(np.argmin(scores))
        self.plans += 1
        self.last_plan = Plan(actions[best].astype(np.float32), scores, best,
                              roll.frames.view(N, V, *roll.frames.shape[1:])[best].cpu())
        return self.last_plan

    def _scores(self, roll) -> np.ndarray:
        """Distance of each candidate's imagined final state to the goal: [N] (lower is closer)."""
        N, V = self.cfg.candidates, self.n_views
        if self.cfg.score == "pixels":
            err = (roll.frames[:, -1] - self.goal.repeat(N, 1, 1, 1)).pow(2).flatten(1).mean(1)
        else:
            last, g = roll.state[:, -1], self.goal_state[:, 0]  # [N*V, M, ·], [V, M, ·]
            err = particle_goal_distance(
                last.pos, last.feat, last.transp,
                g.pos.repeat(N, 1, 1), g.feat.repeat(N, 1, 1), g.transp.repeat(N, 1, 1),
                self.cfg.feat_weight)
        return err.view(N, V).sum(1).cpu().numpy()

