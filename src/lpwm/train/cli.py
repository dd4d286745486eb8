"""`lpwm train`: start a run from a preset or a JSON config, or resume one.

    lpwm train --preset tiny --data data/balls --out runs/tiny --steps 2000 --set train.lr=5e-4
    lpwm train --resume runs/tiny --steps 4000 --lr 2e-4
    torchrun --nproc_per_node 4 -m lpwm.cli train --preset obj3d128 --data ... --out ...

Exit codes: 0 trained (or stopped by the time limit / SIGTERM after a checkpoint), 2 bad
arguments, a busy run folder (another process writes it) or an output that cannot be written,
3 a non-finite loss stopped the run.
"""
from __future__ import annotations

import argparse
import json
import math
import sys
from pathlib import Path
from typing import Any

from lpwm.config import ConfigError, LpwmConfig, apply_overrides
from lpwm.presets import get_preset

EXAMPLES = """examples:
  lpwm train --preset tiny --data data/balls --out runs/tiny
  lpwm train --preset tiny --data data/balls --out runs/tiny --steps 500 \\
      --set train.lr=5e-4 --set data.batch_size=16
  lpwm train --config my.json --data data/balls --out runs/mine
  lpwm train --resume runs/tiny --steps 4000
  lpwm train --resume runs/tiny --lr 1e-4        # continue with a lower learning rate
  torchrun --nproc_per_node 2 -m lpwm.cli train --preset tiny --data data/balls --out runs/ddp
"""


class UsageError(ValueError):
    """A bad combination of command-line arguments."""


def register(subparsers: argparse._SubParsersAction) -> None:
    p = subparsers.add_parser(
        "train", help="train a model (CPU, one GPU, or many processes under torchrun)",
        description="Train an LPWM/DLP model, writing a run folder with config.json, "
                    "metrics.jsonl, TensorBoard events, samples and checkpoints.",
        epilog=EXAMPLES, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--preset", help="named configuration (e.g. tiny, tiny-dlp, bench-small, or the paper's "
                                    "paper/obj3d128, paper/bair, ...: docs/reproduce.md)")
    p.add_argument("--config", type=Path, metavar="FILE",
                   help="JSON config; with --preset, its keys replace the preset's")
    p.add_argument("--data", type=Path, metavar="DIR", help="dataset folder (sets data.path)")
    p.add_argument("--out", type=Path, metavar="RUN", help="run folder to create")
    p.add_argument("--resume", type=Path, metavar="RUN",
                   help="continue this run from its last checkpoint, exactly")
    p.add_argument("--steps", type=int, metavar="N",
                   help="total optimizer steps (sets train.steps; with --resume, the new total)")
    p.add_argument("--lr", type=float, metavar="RATE",
                   help="learning rate (sets train.lr; with --resume, replaces the saved "
                        "optimizer's rate and is recorded in config.json)")
    p.add_argument("--set", dest="overrides", action="append", default=[],
                   metavar="KEY=VALUE", help="override a config value, e.g. train.bf16=true "
                                             "(repeatable)")
    p.add_argument("--overwrite", action="store_true",
                   help="delete an existing run folder at --out and start again")
    p.add_argument("--deterministic", action="store_true",
                   help="deterministic kernels (bitwise-equal resumes on CUDA; slower)")
    p.add_argument("--no-progress", action="store_true", help="no progress bar")
    p.set_defaults(func=run_train)


def _merge(base: dict[str, Any], update: dict[str, Any], prefix: str = "") -> dict[str, Any]:
    out = dict(base)
    for k, v in update.items():
        if isinstance(v, dict) and isinstance(base.get(k), dict):
            out[k] = _merge(base[k], v, f"{prefix}{k}.")
        elif isinstance(base.get(k), dict):
            raise ConfigError(f"{prefix}{k}: expected a mapping (a config section)")
        else:
            out[k] = v
    return out


def build_config(preset: str | None, config: Path | None, data: Path | None,
                 steps: int | None, overrides: list[str]) -> LpwmConfig:
    """The resolved config: preset, then the JSON file, then --data/--steps, then --set."""
    if preset is None and config is None:
        raise UsageError("give --preset NAME or --config FILE (or --resume RUN)")
    d = get_preset(preset).to_dict() if preset else LpwmConfig().to_dict()
    if config is not None:
        if not config.is_file():
            raise UsageError(f"--config {config}: no such file")
        try:
            update = json.loads(config.read_text())
        except json.JSONDecodeError as e:
            raise UsageError(f"--config {config}: not valid JSON ({e})") from e
        if not isinstance(update, dict):
            raise UsageError(f"--config {config}: expected a JSON object")
    try:
        cfg = LpwmConfig.from_dict(_merge(d, update) if config is not None else d)
    except ConfigError as e:
        raise ConfigError(f"--config {config}: {e}" if config else str(e)) from e
    if data is not None:
        cfg.data.path = str(data)
    if steps is not None:
        cfg.train.steps = steps
    return apply_overrides(cfg, overrides)


def _check_args(args: argparse.Namespace) -> None:
    if args.steps is not None and args.steps <= 0:
        raise UsageError(f"--steps {args.steps}: must be > 0")
    if args.lr is not None and not (math.isfinite(args.lr) and args.lr > 0):
        raise UsageError(f"--lr {args.lr}: must be a finite number > 0")
    if args.resume is not None:
        extra = [f"--{n}" for n in ("preset", "config", "out") if getattr(args, n) is not None]
        extra += ["--set"] * bool(args.overrides) + ["--overwrite"] * args.overwrite
        if extra:
            raise UsageError(f"--resume continues a run with its saved config; it cannot be "
                             f"combined with {', '.join(extra)} (only --steps, --data and "
                             "--lr, the learning rate)")
        if not args.resume.is_dir():
            raise UsageError(f"--resume {args.resume}: no such run folder")
    elif args.out is None:
        raise UsageError("give --out RUN (the run folder to create) or --resume RUN")
    if args.data is not None and not args.data.is_dir():
        raise UsageError(f"--data {args.data}: no such folder")


def _resume_position(run: Path, steps: int | None) -> tuple[int, int]:
    """(step of the last checkpoint, target steps) of a run folder."""
    from lpwm.train.checkpoint import CheckpointError, CheckpointManager
    from lpwm.train.rundir import no_checkpoint_message

    if not (run / "config.json").is_file():
        raise UsageError(f"--resume {run}: not a run folder (no config.json)")
    try:
        last = CheckpointManager(run / "checkpoints").index().get("last")
    except CheckpointError as e:
        raise UsageError(f"--resume {run}: {e}") from e
    if last is None:
        raise UsageError(f"--resume {run}: {no_checkpoint_message(run)}")
    target = steps if steps is not None else LpwmConfig.from_json(run / "config.json").train.steps
    return int(last["step"]), target


def run_train(args: argparse.Namespace) -> int:
    """Entry point of `lpwm train` (returns the exit code)."""
    from lpwm.train.distributed import dist_info_from_env, shutdown_distributed
    from lpwm.train.trainer import NonFiniteLossError, Trainer

    _check_args(args)
    options = {"progress": not args.no_progress, "deterministic": args.deterministic}
    if args.resume is None:
        cfg = build_config(args.preset, args.config, args.data, args.steps, args.overrides)
        if args.lr is not None:
            cfg.train.lr = args.lr
        if not cfg.data.path:
            raise UsageError("no data folder: give --data DIR (or data.path in the config)")
        if not Path(cfg.data.path).is_dir():
            raise UsageError(f"data.path {cfg.data.path}: no such folder")
    else:
        done, target = _resume_position(args.resume, args.steps)
        if done >= target:
            print(f"{args.resume} is already at step {done} of {target}; pass --steps N "
                  "to train further")
            return 0
    main = dist_info_from_env().is_main
    together = False  # True when every process ends here alike (then they meet at a barrier)
    try:
        if args.resume is None:
            trainer = Trainer(cfg, args.out, overwrite=args.overwrite, **options)
        else:
            data = str(args.data) if args.data is not None else None
            trainer = Trainer.resume(args.resume, steps=args.steps, data=data, lr=args.lr,
                                     **options)
        result = trainer.fit()
        together = True
    except NonFiniteLossError as e:  # decided on all-reduced flags, so raised by every process
        together = True
        print(f"lpwm train: {e}", file=sys.stderr)
        return 3
    finally:
        shutdown_distributed(wait=together)
    if main:
        print(f"{result.reason}: step {result.step}, run folder {result.run_dir}, "
              f"last checkpoint {result.checkpoint}")
    return 0
