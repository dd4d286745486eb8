"""`lpwm policy`: train the mapping network or the GCBC baseline, and evaluate policies in
closed loop.

    lpwm policy train runs/pusher --data data/pusher --out policies/pusher
    lpwm policy train-gcbc --data data/pusher --out policies/pusher-gcbc
    lpwm policy eval policies/pusher --env pusher --episodes 20 --seeds 0 1 2 --out eval.json
    lpwm policy eval --baseline random --env pusher --episodes 20 --seeds 0 1 2
    lpwm policy diagnose policies/pusher --data data/pusher
    lpwm policy ground policies/pusher --data data/pusher --out policies/pusher-grounded
"""
from __future__ import annotations

import argparse
import dataclasses
import json
import sys
from pathlib import Path

from lpwm.policy.config import (
    GCBCTrainConfig,
    GroundingConfig,
    MappingTrainConfig,
    PairsTrainConfig,
    PolicyTrainConfig,
)

EXAMPLES = """examples:
  lpwm policy train runs/pusher --data data/pusher --out policies/pusher --steps 2000
  lpwm policy train-gcbc --data data/pusher --out policies/gcbc --steps 5000
  lpwm policy eval policies/pusher --env pusher --episodes 20 --seeds 0 1 2 --out out/lpwm.json
  lpwm policy eval policies/gcbc --baseline gcbc --env pusher --episodes 20 --seeds 0 1 2
  lpwm policy eval --baseline random --env pusher --episodes 20 --env-opt image_size=32
  lpwm policy diagnose policies/pusher --data data/pusher --episodes 100
  lpwm policy ground policies/pusher --data data/pusher --out policies/pusher-grounded --steps 2000
"""


def _common(p: argparse.ArgumentParser) -> None:
    p.add_argument("--device", default="auto", help="auto (cuda if available), cpu, cuda, cuda:1")
    p.add_argument("--threads", type=int, metavar="N", help="torch CPU threads (torch.set_num_threads)")
    p.add_argument("--no-progress", dest="progress", action="store_false", help="no progress bars")


def _training(p: argparse.ArgumentParser, d: PolicyTrainConfig) -> None:
    """The options of every trainer, with the defaults of its config `d` (the option's dest is
    the config field's name: `train_config` reads them back)."""
    p.add_argument("--data", type=Path, required=True, metavar="DIR", help="dataset folder (video, actions, goals)")
    p.add_argument("--out", type=Path, required=True, metavar="POLICY", help="policy folder to write")
    p.add_argument("--steps", type=int, default=d.steps)
    p.add_argument("--batch-size", type=int, default=d.batch_size)
    p.add_argument("--lr", type=float, default=d.lr)
    p.add_argument("--weight-decay", type=float, default=d.weight_decay)
    p.add_argument("--loss", choices=("l1", "mse"), default=d.loss)
    p.add_argument("--split", default=d.split)
    p.add_argument("--val-split", type=lambda s: s or None, default=d.val_split,
                   help="validation split ('' for none)")
    p.add_argument("--seed", type=int, default=d.seed)
    p.add_argument("--ckpt-every", type=int, default=d.ckpt_every, metavar="N",
                   help="validate and update the policy folder every N steps")
    p.add_argument("--overwrite", action="store_true", help="replace an existing policy in --out")
    if isinstance(d, PairsTrainConfig):
        p.add_argument("--window-stride", type=int, default=d.window_stride, metavar="S",
                       help="use every S-th window offset when computing the latent-action pairs")
        p.add_argument("--pairs-cache", metavar="DIR",
                       help="folder caching the latent-action pairs per world model, data and "
                            "settings: later runs (policy train and ground) read them instead of "
                            "encoding the data again")
    _common(p)


def train_config(cls: type, args: argparse.Namespace):
    """The training config `cls` (a `PolicyTrainConfig`) of parsed options: each field from the
    option of the same name; fields without an option (GCBC's network widths) keep their
    defaults."""
    return cls(**{f.name: getattr(args, f.name) for f in dataclasses.fields(cls)
                  if hasattr(args, f.name)})


def register(subparsers: argparse._SubParsersAction) -> None:
    top = subparsers.add_parser(
        "policy", help="policies from a trained LPWM: mapping network, GCBC baseline, evaluation",
        description="Goal-conditioned imitation with a pre-trained LPWM (paper Sec. 5.2).",
        epilog=EXAMPLES, formatter_class=argparse.RawDescriptionHelpFormatter)
    sub = top.add_subparsers(dest="policy_command", metavar="ACTION")
    top.set_defaults(func=lambda args: (top.print_help(), 2)[1])

    t = sub.add_parser("train", help="train the mapping network on a frozen LPWM",
                       description="Latent actions of a frozen LPWM -> real actions (L1).")
    t.add_argument("checkpoint", type=Path, metavar="CHECKPOINT",
                   help="an `lpwm train` run folder or checkpoint folder (a goal-conditioned LPWM)")
    t.add_argument("--which", default="last", choices=("last", "best_elbo", "best_lpips"),
                   help="checkpoint slot of a run folder")
    m = MappingTrainConfig()
    _training(t, m)
    t.add_argument("--dim", type=int, default=m.dim, help="mapping transformer width D")
    t.add_argument("--layers", type=int, default=m.layers)
    t.add_argument("--heads", type=int, default=m.heads)
    t.add_argument("--dropout", type=float, default=m.dropout)
    t.add_argument("--no-token-embed", dest="token_embed", action="store_false",
                   help="no learned per-particle-index embedding (plain attention pooling)")
    t.add_argument("--probe-particles", action="store_true",
                   help="also train the same network on the encoder's particle changes and report "
                        "its val loss (val_particle_loss): what the particles show of the action")
    t.add_argument("--with-state", action="store_true",
                   help="the mapping network also reads each particle's position and transparency "
                        "at t beside its latent action (not in the paper; docs/policy.md)")
    t.set_defaults(func=run_train)

    g = sub.add_parser("train-gcbc", help="train the goal-conditioned behaviour-cloning baseline")
    gc = GCBCTrainConfig()
    _training(g, gc)
    g.add_argument("--goal", choices=("episode", "future"), default=gc.goal,
                   help="goal image: the episode's stored goal, or a later frame (hindsight)")
    g.add_argument("--max-goal-dist", type=int, metavar="N", help="with --goal future: at most N frames ahead")
    g.add_argument("--no-augment", dest="augment", action="store_false",
                   help="no random-shift augmentation")
    g.set_defaults(func=run_train_gcbc)

    e = sub.add_parser("eval", help="closed-loop success rates in an environment",
                       description="Success rate per task over EPISODES episodes per task and seed; "
                                   "writes a JSON report.")
    e.add_argument("policy", type=Path, nargs="?", metavar="POLICY",
                   help="policy folder (optional with --baseline random/expert, where it only "
                        "sets the image size and views)")
    e.add_argument("--env", required=True, help="lpwm/Pusher-v0 (pusher), or an OGBench visual task "
                                                "(cube, scene, visual-cube-single-v0, ...)")
    e.add_argument("--episodes", type=int, required=True, help="episodes per task and seed")
    e.add_argument("--seeds", type=int, nargs="+", default=[0], help="evaluation seeds")
    e.add_argument("--tasks", nargs="+", help="only these tasks (pusher: objects=N; OGBench: task1 ...)")
    e.add_argument("--baseline", choices=("random", "gcbc", "expert"),
                   help="random actions; POLICY is a GCBC policy (checked); or the pusher's "
                        "scripted expert (reads the simulator state; an upper reference)")
    e.add_argument("--max-steps", type=int, metavar="N", help="cut episodes after N steps")
    e.add_argument("--env-opt", action="append", default=[], metavar="KEY=VALUE",
                   help="environment keyword argument, value parsed as JSON (repeatable)")
    e.add_argument("--out", type=Path, metavar="JSON", help="report file (default: POLICY/eval-ENV.json, "
                                                            "or eval-BASELINE-ENV.json here)")
    c = e.add_argument_group("LPWM controller")
    c.add_argument("--horizon", type=int, metavar="K", help="actions per plan (default T+1-history)")
    c.add_argument("--execute", type=int, metavar="E", help="actions executed per plan (default K)")
    c.add_argument("--history", type=int, default=2, help="real frames conditioning each rollout")
    c.add_argument("--candidates", type=int, default=1, help="sampled plans per step, best kept")
    c.add_argument("--mean", action="store_true", help="latent-policy means instead of samples")
    c.add_argument("--latent", choices=("inverse", "policy", "particles"), default="inverse",
                   help="map the inverse head's latents on the imagined particles (paper), the "
                        "policy's samples, or the imagined particles' changes (the particle probe "
                        "of `policy train --probe-particles`; not in the paper)")
    c.add_argument("--score", choices=("particles", "pixels"), default="particles",
                   help="how candidates are ranked against the goal")
    _common(e)
    e.set_defaults(func=run_eval)

    d = sub.add_parser("diagnose", help="offline: which stage of the LPWM controller loses the action",
                       description="Action errors of the controller's stages on recorded episodes: "
                                   "the mapping on real transitions, on the dynamics' rollouts with "
                                   "the true latent actions, and on the latent policy's plans, next "
                                   "to a constant action and the previous action.")
    d.add_argument("policy", type=Path, metavar="POLICY", help="an lpwm policy folder (`lpwm policy train`)")
    d.add_argument("--data", type=Path, required=True, metavar="DIR", help="dataset folder (video, actions, goals)")
    d.add_argument("--split", default="val")
    d.add_argument("--episodes", type=int, metavar="N", help="at most N episodes of the split (default all)")
    d.add_argument("--every", type=int, default=4, metavar="S", help="a window every S frames")
    d.add_argument("--samples", type=int, default=4, help="latent-policy samples per window")
    d.add_argument("--gcbc", type=Path, metavar="GCBC_POLICY",
                   help="also score a GCBC policy (`policy train-gcbc`) on the same windows")
    d.add_argument("--horizon", type=int, metavar="K", help="actions per window (default T+1-history)")
    d.add_argument("--history", type=int, default=2, help="real frames conditioning each rollout")
    d.add_argument("--seed", type=int, default=0)
    d.add_argument("--out", type=Path, metavar="JSON", help="report file (default POLICY/diagnose-SPLIT.json)")
    _common(d)
    d.set_defaults(func=run_diagnose)

    r = sub.add_parser("ground", help="fine-tune the latent policy's head through the frozen mapping",
                       description="Not in the paper: fine-tune the latent policy's head of an LPWM "
                                   "policy so that its latent actions decode to the data's actions "
                                   "through the policy's frozen mapping network (plus the context "
                                   "KL); writes a new policy folder (lpwm.policy.grounding).")
    r.add_argument("policy", type=Path, metavar="POLICY", help="an lpwm policy folder (`lpwm policy train`)")
    gr = GroundingConfig()
    _training(r, gr)
    r.add_argument("--kl-weight", type=float, default=gr.kl_weight,
                   help="weight of the context KL to the inverse head's posterior")
    r.add_argument("--sample", action="store_true",
                   help="decode reparameterised samples of the latent policy (default: its means, "
                        "for `policy eval --mean`)")
    r.add_argument("--goal-attention", type=int, nargs="?", const=1, default=gr.goal_attention,
                   metavar="N",
                   help="not in the reference: put N (default 1) GoalAttention blocks (the goal's "
                        "particle tokens as attention keys) in front of the head and train them "
                        "too (lpwm.nn.goal_attention)")
    r.set_defaults(func=run_ground)


def _setup(args) -> None:
    if args.threads:
        import torch

        torch.set_num_threads(args.threads)


def run_train(args) -> int:
    from lpwm.policy.mapping import train_mapping
    from lpwm.policy.pairs import check_world_model
    from lpwm.train.checkpoint import CheckpointError, find_checkpoint, load_model

    _setup(args)
    if not args.data.is_dir():
        raise ValueError(f"--data {args.data}: no such folder")
    try:
        path = find_checkpoint(args.checkpoint, args.which)
        world, cfg = load_model(path, device="cpu")
    except CheckpointError as e:
        raise ValueError(str(e)) from e
    check_world_model(world)
    if not cfg.model.world.goal_condition:
        print("note: the world model is not goal-conditioned; the controller will then steer "
              "towards goals only by choosing among candidate plans", file=sys.stderr)
    r = train_mapping(world, cfg, args.data, args.out, train_config(MappingTrainConfig, args),
                      world_source={"checkpoint": str(Path(path).resolve())})
    val = f", val {r.val_loss:.4f}" if r.val_loss is not None else ""
    if "val_policy_loss" in r.extra:
        val += (f" (best constant action {r.extra['val_const_loss']:.4f}; on the latent policy's "
                f"means {r.extra['val_policy_loss']:.4f}"
                + (f"; particle probe {r.extra['val_particle_loss']:.4f}" if "val_particle_loss" in r.extra
                   else "") + ")")
    print(f"mapping network: {r.steps} steps, train {args.loss} {r.train_loss:.4f}{val}; policy in {args.out}")
    return 0


def run_ground(args) -> int:
    from lpwm.policy.grounding import ground_latent_policy

    _setup(args)
    if not args.data.is_dir():
        raise ValueError(f"--data {args.data}: no such folder")
    if args.loss != "l1":
        raise ValueError("--loss: grounding uses the policy's own mapping loss; leave it at l1")
    r = ground_latent_policy(args.policy, args.data, args.out, train_config(GroundingConfig, args))
    x = r.extra
    if "val_means" in x:
        print(f"latent policy, val action error through the mapping: means {x['before_means']:.4f} -> "
              f"{x['val_means']:.4f}, samples {x['before_samples']:.4f} -> {x['val_samples']:.4f} "
              f"(context KL {x['before_kl']:.4f} -> {x['val_kl']:.4f})")
    print(f"grounding: {r.steps} steps, train loss {r.train_loss:.4f}; policy in {args.out}")
    return 0


def run_train_gcbc(args) -> int:
    from lpwm.policy.gcbc import train_gcbc

    _setup(args)
    if not args.data.is_dir():
        raise ValueError(f"--data {args.data}: no such folder")
    r = train_gcbc(args.data, args.out, train_config(GCBCTrainConfig, args))
    val = f", val {r.val_loss:.4f}" if r.val_loss is not None else ""
    print(f"gcbc: {r.steps} steps, train {args.loss} {r.train_loss:.4f}{val}; policy in {args.out}")
    return 0


def _env_kwargs(items: list[str]) -> dict:
    out = {}
    for item in items:
        if "=" not in item:
            raise ValueError(f"--env-opt {item!r}: expected KEY=VALUE")
        k, v = item.split("=", 1)
        try:
            out[k] = json.loads(v)
        except json.JSONDecodeError:
            out[k] = v
    return out


def build_policy(args):
    """(policy object or "random", description dict) for `lpwm policy eval`."""
    from lpwm.policy.store import read_policy_meta
    from lpwm.utils import resolve_device

    device = resolve_device(args.device)
    if args.baseline in ("random", "expert"):
        desc = {"kind": args.baseline}
        if args.policy is not None:
            meta = read_policy_meta(args.policy)
            desc.update(image_size=meta["image_size"], n_views=meta["n_views"])
        return args.baseline, desc
    if args.policy is None:
        raise ValueError("give POLICY (a policy folder), or --baseline random")
    meta = read_policy_meta(args.policy)
    desc = {"kind": meta["kind"], "path": str(args.policy.resolve()), "train": {
        k: meta["train"].get(k) for k in ("step", "train_loss", "val_loss")}}
    if args.baseline == "gcbc" or meta["kind"] == "gcbc":
        from lpwm.policy.gcbc import GCBCPolicy

        if meta["kind"] != "gcbc":
            raise ValueError(f"--baseline gcbc: {args.policy} holds a {meta['kind']!r} policy, not "
                             "a GCBC one (train it with `lpwm policy train-gcbc`)")
        return GCBCPolicy.load(args.policy, device), desc
    from lpwm.policy.controller import ControllerConfig, LPWMController
    from lpwm.policy.mapping import load_lpwm_policy, load_particle_mapping

    world, mapping, _ = load_lpwm_policy(args.policy, device)
    ccfg = ControllerConfig(horizon=args.horizon, execute=args.execute, history=args.history,
                            candidates=args.candidates, sample=not args.mean, latent=args.latent,
                            score=args.score)
    probe = load_particle_mapping(args.policy, device) if args.latent == "particles" else None
    ctrl = LPWMController(world, mapping, ccfg, device=device, particle_mapping=probe)
    desc["controller"] = dataclasses.asdict(ctrl.cfg)
    return ctrl, desc


def baseline_env_kwargs(env_kwargs: dict, desc: dict) -> dict:
    """Random/expert baselines given a POLICY: the environment renders at that policy's image
    size and views (pusher and OGBench alike), so that every row of a table runs in the same
    environment; --env-opt values win."""
    out = dict(env_kwargs)
    for key, kw in (("image_size", "image_size"), ("n_views", "views")):
        if key in desc:
            out.setdefault(kw, desc[key])
    return out


def run_eval(args) -> int:
    from lpwm.policy.evaluate import evaluate, format_report, write_report

    _setup(args)
    policy, desc = build_policy(args)
    env_kwargs = _env_kwargs(args.env_opt)
    if isinstance(policy, str):
        env_kwargs = baseline_env_kwargs(env_kwargs, desc)
    report = evaluate(policy, args.env, args.episodes, seeds=args.seeds, tasks=args.tasks,
                      max_steps=args.max_steps, env_kwargs=env_kwargs,
                      progress=args.progress, describe=desc)
    safe_env = args.env.replace("/", "_")
    out = args.out
    if out is None:
        out = (args.policy / f"eval-{safe_env}.json" if args.policy is not None and not isinstance(policy, str)
               else Path(f"eval-{desc['kind']}-{safe_env}.json"))
    write_report(report, out)
    print(format_report(report))
    print(f"report: {out}")
    return 0


def run_diagnose(args) -> int:
    from lpwm.policy.diagnose import diagnose
    from lpwm.policy.evaluate import write_report
    from lpwm.policy.gcbc import GCBCPolicy
    from lpwm.policy.mapping import load_lpwm_policy, load_particle_mapping
    from lpwm.policy.store import read_policy_meta
    from lpwm.utils import resolve_device

    _setup(args)
    if not args.data.is_dir():
        raise ValueError(f"--data {args.data}: no such folder")
    meta = read_policy_meta(args.policy)
    if meta["kind"] != "lpwm":
        raise ValueError(f"{args.policy} holds a {meta['kind']!r} policy; diagnose needs an lpwm "
                         "policy (`lpwm policy train`)")
    device = resolve_device(args.device)
    world, mapping, _ = load_lpwm_policy(args.policy, device)
    probe = load_particle_mapping(args.policy, device) if "particle_mapping" in meta else None
    gcbc = GCBCPolicy.load(args.gcbc, device).net if args.gcbc else None
    result = diagnose(world, mapping, args.data, args.split, particle_mapping=probe, gcbc=gcbc,
                      horizon=args.horizon, history=args.history, samples=args.samples,
                      every=args.every, episodes=args.episodes, loss=meta["optim"]["loss"],
                      seed=args.seed, device=device, progress=args.progress)
    out = args.out or args.policy / f"diagnose-{args.split}.json"
    write_report({"policy": str(args.policy.resolve()), "data": str(args.data.resolve()),
                  **result.to_dict()}, out)
    print(result.format())
    print(f"report: {out}")
    return 0
