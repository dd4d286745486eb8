"""`lpwm demo --out DIR` (what `make demo` runs): data -> training -> evaluation -> pictures.

1. DIR/data: the built-in stochastic bouncing-balls dataset (`balls-stochastic`, at the preset's
   image size), reused when a previous demo made the same one;
2. DIR/run: a model trained on the CPU by `lpwm.train.trainer.Trainer` for a bounded time
   (`train.max_minutes`; the run folder of a previous demo is replaced). By default it starts
   from the weights that ship with the package (`lpwm/assets/demo-tiny`, the `tiny-v1`
   architecture, made by the project's own `lpwm train` command on this very dataset, see its
   README) and fine-tunes them for DEMO_MINUTES; `--from-scratch` trains the `tiny` preset
   from random weights instead (SCRATCH_MINUTES);
3. DIR/run/eval.json: the evaluation protocol (latent-action-conditioned prediction, PSNR/SSIM
   over the predicted frames) beside the copy-last-frame baseline;
4. DIR/run/viz/decomposition.png, DIR/run/videos/rollout.{gif,mp4} and DIR/run/report.html.

With the defaults the whole demo takes about 3.5 minutes on a 2-core machine, plus the time
`make demo` needs to create the virtual environment the first time. `--quick` swaps in a micro
model and a handful of steps (a smoke test, seconds).
"""
from __future__ import annotations

import argparse
import sys
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Optional

from lpwm.config import LpwmConfig
from lpwm.presets import get_preset
from lpwm.utils import wrap

GENERATOR = "balls-stochastic"
COND, PRED = 4, 8  # evaluation: 4 conditioning frames (T = 4 allows up to 5), 8 predicted
DEMO_MINUTES = 3.0  # fine-tuning the shipped weights
SCRATCH_MINUTES = 13.0  # --from-scratch
PRETRAINED = "demo-tiny"  # lpwm/assets/<name>/model.safetensors: weights of PRETRAINED_PRESET
PRETRAINED_PRESET = "tiny-v1"  # the architecture of the shipped weights
FINETUNE_LR = 2e-4  # the weights were trained at 1e-3; a fresh Adam at that rate would first
# undo part of what they learned


def pretrained_weights(name: str = PRETRAINED) -> Path:
    """The weights file of a model that ships with the package (lpwm/assets/NAME)."""
    path = Path(__file__).parent / "assets" / name / "model.safetensors"
    if not path.is_file():
        raise FileNotFoundError(f"{path}: the packaged demo weights are missing from this "
                                "installation; reinstall lpwm or run `lpwm demo --from-scratch`")
    return path


@dataclass
class DemoPlan:
    """The sizes of one demo run."""

    episodes: int = 240
    frames: int = 24
    preset: str = "tiny"
    minutes: float = DEMO_MINUTES
    steps: int = 100_000  # the time limit ends training first
    seed: int = 0
    quick: bool = False
    pretrained: bool = True  # fine-tune the shipped weights (tiny preset only)


@dataclass
class DemoResult:
    """What the demo made: the folders and files, the evaluation results and the time taken."""

    data: Path
    run: Path
    report: Path
    eval_json: Path
    picture: Path
    videos: list
    results: dict
    train_steps: int
    seconds: dict = field(default_factory=dict)


def micro_config() -> LpwmConfig:
    """A very small LPWM (about 0.25M parameters) on 32x32 frames, for smoke tests: the
    `tiny-v1` preset with M = 16 proposals (8-pixel patches), L = 4 rendered, 8-channel CNNs, D = 32."""
    cfg = get_preset("tiny-v1")
    p, w = cfg.model.particles, cfg.model.world
    p.image_size, p.patch_size, p.n_particles, p.n_render, p.bg_res_from_fc = 32, 8, 16, 4, 4
    p.obj_base_ch = p.obj_final_cnn_ch = p.bg_base_ch = p.bg_final_cnn_ch = 8
    p.mlp_hidden_dim = 32
    w.dim, w.ctx_layers, w.dyn_layers = 32, 1, 1
    cfg.data.batch_size = 4
    return cfg.validate()


def demo_config(plan: DemoPlan, data: Path) -> LpwmConfig:
    """The training config of the demo: the plan's preset (`micro_config` with --quick),
    time-limited."""
    if plan.quick:
        cfg = micro_config()
    else:
        cfg = get_preset(PRETRAINED_PRESET if uses_pretrained(plan) else plan.preset)
    cfg.data.path = str(data)
    cfg.train.steps = plan.steps
    cfg.train.max_minutes = plan.minutes
    cfg.train.ckpt_every = 250  # and at the stop
    cfg.train.log_every = 5 if plan.quick else 10
    cfg.train.eval_every = 0
    cfg.train.seed = plan.seed
    if uses_pretrained(plan):
        cfg.train.init_from = str(pretrained_weights())
        cfg.train.lr = FINETUNE_LR
    return cfg.validate()


def uses_pretrained(plan: DemoPlan) -> bool:
    """Whether the plan fine-tunes the shipped weights: the default plan, whose preset "tiny"
    then trains with the architecture of the weights (PRETRAINED_PRESET); --from-scratch
    trains "tiny" itself."""
    return plan.pretrained and not plan.quick and plan.preset in ("tiny", PRETRAINED_PRESET)


def choose_threads(log: Callable[[str], None]) -> int:
    """CPU threads for training: torch's default, fewer when other processes keep cores busy.

    On an oversubscribed machine torch's threads wait for one another: a training step of the
    tiny preset took 60 s with 2 threads and 3.5 s with 1 under a load of 11 on 2 cores. So the
    demo leaves busy cores alone: threads = cores - round(1-minute load average), at least 1.
    """
    import os

    import torch

    threads = torch.get_num_threads()
    try:
        load = os.getloadavg()[0]
    except (AttributeError, OSError):  # not on this platform
        return threads
    cores = os.cpu_count() or threads
    free = max(1, min(threads, cores - int(round(load))))
    if free < threads:
        log(f"      the machine is busy (load {load:.1f} on {cores} cores): training with {free} "
            f"thread(s) instead of {threads}")
        torch.set_num_threads(free)
    return free


def _make_data(plan: DemoPlan, data: Path, image_size: int, log: Callable[[str], None]) -> None:
    """Generate the dataset (frames of image_size pixels) unless `data` already holds this
    very one."""
    from lpwm.data.format import DataError, read_index
    from lpwm.data.generators import generate

    try:
        meta = read_index(data).get("meta", {})
        same = (meta.get("generator") == GENERATOR and meta.get("seed") == plan.seed
                and meta.get("image_size") == image_size and meta.get("frames") == plan.frames
                and sum(len(s["episodes"]) for s in read_index(data)["splits"].values()) == plan.episodes)
    except (DataError, FileNotFoundError, OSError, KeyError):
        same = False
    if same:
        log(f"[1/5] reusing the dataset in {data}")
        return
    log(f"[1/5] generating {plan.episodes} {GENERATOR} episodes of {plan.frames} frames "
        f"({image_size}x{image_size}) in {data}")
    generate(GENERATOR, data, episodes=plan.episodes, frames=plan.frames, image_size=image_size,
             seed=plan.seed, overwrite=True, progress=False)


def run_demo(out, plan: Optional[DemoPlan] = None, progress: bool = True,
             log: Callable[[str], None] = print) -> DemoResult:
    """Run the whole demo into folder `out` (see the module docstring)."""
    import torch

    from lpwm.eval.generate import rollout_video, write_video
    from lpwm.eval.loading import load_checkpoint_model
    from lpwm.eval.protocol import (
        EvalSettings,
        clip_batches,
        evaluate,
        format_table,
        model_inputs,
        save_results,
    )
    from lpwm.train.trainer import Trainer
    from lpwm.viz.decompose import decompose, decomposition_grid
    from lpwm.viz.draw import save_png
    from lpwm.viz.report import write_report

    plan = plan or DemoPlan()
    if plan.frames < COND + PRED:
        raise ValueError(f"the demo evaluates {COND} + {PRED} frames; episodes need at least "
                         f"{COND + PRED} frames, got {plan.frames}")
    out = Path(out)
    data, run = out / "data", out / "run"
    seconds, t0 = {}, time.monotonic()
    cfg = demo_config(plan, data)
    _make_data(plan, data, cfg.model.particles.image_size, log)
    seconds["data"] = time.monotonic() - t0

    t = time.monotonic()
    what = "a micro model" if plan.quick else f"the {plan.preset} preset"
    if uses_pretrained(plan):
        what = f"the {PRETRAINED_PRESET} preset from its shipped weights ({PRETRAINED})"
    log(f"[2/5] training {what} for at most {plan.minutes:g} min / {plan.steps} steps in {run}")
    if cfg.train.device in ("auto", "cpu") and not torch.cuda.is_available():
        choose_threads(log)
    trainer = Trainer(cfg, run, overwrite=True, progress=progress, tensorboard=False)
    result = trainer.fit()
    seconds["train"] = time.monotonic() - t
    log(f"      {result.reason}: {result.step} steps in {seconds['train']:.0f} s")

    t = time.monotonic()
    model, cfg = load_checkpoint_model(run, "last", "cpu")
    settings = EvalSettings(cond=COND, pred=PRED, split="test", batch_size=8)
    log(f"[3/5] evaluating on the test split (cond {COND}, pred {PRED})")
    results = evaluate(model, data, settings, progress=progress)
    results = {"checkpoint": str(run), "step": result.step, **results}
    eval_json = save_results(results, run / "eval.json")
    seconds["eval"] = time.monotonic() - t

    t = time.monotonic()
    log("[4/5] pictures and videos")
    batches, _, _ = clip_batches(data, "test", plan.frames, 1)
    batch, _ = next(batches)
    inp = model_inputs(model, batch, next(model.parameters()).device)
    picture = run / "viz" / "decomposition.png"
    save_png(decomposition_grid(decompose(model, inp.x[:, :cfg.model.world.horizon + 1])), picture)
    video = rollout_video(model, inp, COND, plan.frames - COND, sample=True, samples=2, overlay=True,
                          seed=plan.seed)
    videos = [write_video(run / "videos" / f"rollout{ext}", video.frames, fps=6) for ext in (".gif", ".mp4")]
    seconds["pictures"] = time.monotonic() - t

    log("[5/5] report")
    report = write_report(run)
    seconds["total"] = time.monotonic() - t0
    log("")
    log(format_table(results))
    log("")
    log(f"demo finished in {seconds['total'] / 60:.1f} min; report: {report.resolve()}")
    return DemoResult(data, run, report, eval_json, picture, videos, results, result.step, seconds)


def register(subparsers: argparse._SubParsersAction) -> None:
    """Add `lpwm demo`."""
    p = subparsers.add_parser(
        "demo", help="make data, train the tiny preset on the CPU, evaluate, write a report",
        description=wrap("The end-to-end demo: the balls-stochastic dataset, a preset (tiny) trained "
                         "for --minutes, the evaluation against the copy-last-frame baseline, the "
                         "decomposition picture, a rollout video and the HTML report "
                         "(DIR/run/report.html). By default the tiny preset starts from weights "
                         "that ship with lpwm (trained by `lpwm train` on the same data) and is "
                         f"fine-tuned for {DEMO_MINUTES:g} minutes: about {DEMO_MINUTES + 0.5:g} "
                         "minutes on a 2-core CPU."),
        epilog=("examples:\n  lpwm demo --out runs/demo\n  lpwm demo --out runs/demo-scratch --from-scratch\n"
                "  lpwm demo --out /tmp/demo --quick"),
        formatter_class=argparse.RawDescriptionHelpFormatter)
    d = DemoPlan()
    p.add_argument("--out", type=Path, required=True, metavar="DIR", help="demo folder (data/ and run/)")
    p.add_argument("--preset", default=d.preset, help=f"model preset (default {d.preset})")
    p.add_argument("--minutes", type=float, default=None,
                   help=f"training time limit in minutes (default {DEMO_MINUTES:g}, "
                        f"{SCRATCH_MINUTES:g} with --from-scratch)")
    p.add_argument("--from-scratch", action="store_true",
                   help="train from random weights instead of fine-tuning the shipped ones")
    p.add_argument("--steps", type=int, default=None, help="training steps at most (default: the time decides)")
    p.add_argument("--episodes", type=int, default=None, help=f"episodes to generate (default {d.episodes})")
    p.add_argument("--frames", type=int, default=None, help=f"frames per episode (default {d.frames})")
    p.add_argument("--seed", type=int, default=0, help="seed of the data and the training")
    p.add_argument("--quick", action="store_true",
                   help=f"micro model, 12 episodes of {COND + PRED} frames, 3 steps: a smoke test")
    p.add_argument("--no-progress", action="store_true", help="no progress bars")
    p.set_defaults(func=run_demo_cli)


def run_demo_cli(args: argparse.Namespace) -> int:
    """Entry point of `lpwm demo`."""
    if args.minutes is None:
        args.minutes = SCRATCH_MINUTES if args.from_scratch else DEMO_MINUTES
    if args.minutes <= 0:
        raise ValueError(f"--minutes {args.minutes}: must be > 0")
    if args.steps is not None and args.steps < 1:
        raise ValueError(f"--steps {args.steps}: must be >= 1")
    if args.episodes is not None and args.episodes < 10:
        raise ValueError(f"--episodes {args.episodes}: need at least 10 (so that the test split has one)")
    plan = DemoPlan(preset=args.preset, minutes=args.minutes, seed=args.seed, quick=args.quick,
                    pretrained=not args.from_scratch)
    if args.quick:
        plan.episodes, plan.steps, plan.frames = 12, 3, COND + PRED
    for name in ("episodes", "steps", "frames"):
        if getattr(args, name) is not None:
            setattr(plan, name, getattr(args, name))
    run_demo(args.out, plan, progress=not args.no_progress,
             log=lambda s: print(s, file=sys.stdout, flush=True))
    return 0
