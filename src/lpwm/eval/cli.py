"""`lpwm eval`, `lpwm generate`, `lpwm viz` and `lpwm report` (`lpwm demo`: lpwm.demo).

    lpwm eval runs/tiny --data data/balls --cond 4 --pred 6 --out runs/tiny/eval.json
    lpwm generate runs/tiny --data data/balls --cond 4 --horizon 20 --sample --samples 2 \\
        --overlay --out runs/tiny/videos/rollout.mp4
    lpwm viz runs/tiny --data data/balls --out runs/tiny/viz/decomposition.png
    lpwm report runs/tiny

Bad arguments exit with code 2 and a one-line message (the dispatcher in lpwm.cli prints
ValueError / FileNotFoundError messages).
"""
from __future__ import annotations

import argparse
import sys
from pathlib import Path

from lpwm.safety import check_writable
from lpwm.utils import resolve_device, wrap

CKPT_HELP = "a run folder (its checkpoint chosen by --which) or a checkpoint folder"
MAX_FRAMES = 1000  # `lpwm generate` refuses longer videos without --force
MAX_VIDEO_GIB = 2


def _common(p: argparse.ArgumentParser, data_required: bool = True) -> None:
    p.add_argument("checkpoint", type=Path, metavar="CHECKPOINT", help=CKPT_HELP)
    p.add_argument("--data", type=Path, metavar="DIR", required=data_required, help="dataset folder")
    p.add_argument("--split", default="test", help="dataset split (default: test)")
    p.add_argument("--which", default="last", choices=["last", "best_elbo", "best_lpips"],
                   help="checkpoint of a run folder (default: last)")
    p.add_argument("--device", default="auto", help="auto (default), cpu, cuda, cuda:1, ...")


def register(subparsers: argparse._SubParsersAction) -> None:
    """Add the evaluation, generation, visualisation and report commands."""
    raw = argparse.RawDescriptionHelpFormatter

    p = subparsers.add_parser(
        "eval", help="video-prediction metrics of a checkpoint (PSNR, SSIM, LPIPS, FVD)",
        formatter_class=raw, description=wrap(
            "The paper's protocol (docs/reference.md §6): latent-action-conditioned prediction of the "
            "first COND+PRED frames of every episode of the split; PSNR, SSIM and LPIPS over the "
            "PRED predicted frames (mean ± std over all frames), beside the copy-last-frame "
            "baseline; with --fvd, the FVD of N sampled rollouts per clip (clips of >= 10 frames)."),
        epilog="example:\n  lpwm eval runs/tiny --data data/balls --cond 4 --pred 6 --out runs/tiny/eval.json")
    _common(p)
    p.add_argument("--cond", type=int, required=True, metavar="C", help="conditioning frames (1..T+1)")
    p.add_argument("--pred", type=int, required=True, metavar="P", help="predicted frames")
    p.add_argument("--fvd", action="store_true", help="also compute FVD (I3D; slow on a CPU)")
    p.add_argument("--samples", type=int, default=1, metavar="N",
                   help="FVD: sampled rollouts per test clip (default 1; the paper used 100)")
    p.add_argument("--out", type=Path, metavar="FILE", help="write the results as JSON")
    p.add_argument("--batch-size", type=int, default=8, metavar="B", help="clips per forward pass")
    p.add_argument("--max-episodes", type=int, default=0, metavar="N",
                   help="evaluate only the first N usable episodes (default: all)")
    p.add_argument("--no-lpips", action="store_true", help="skip LPIPS")
    p.add_argument("--lpips-trunk", metavar="FILE",
                   help="torchvision VGG16 weights for LPIPS (default: $LPWM_LPIPS_TRUNK or the torch hub "
                        "cache, downloaded there when missing and online)")
    p.add_argument("--seed", type=int, default=0, help="seed of the FVD samples")
    p.add_argument("--discovery", action="store_true",
                   help="also measure object discovery (generated data whose generator can redraw "
                        "its objects: balls, sprites, physics2d, obj3d; lpwm.eval.discovery)")
    p.add_argument("--no-progress", action="store_true", help="no progress bars")
    p.set_defaults(func=run_eval)

    p = subparsers.add_parser(
        "generate", help="rollout video: ground truth | latent-action conditioned | sampled",
        formatter_class=raw, description=wrap(
            "Roll the world model out from the first COND frames of an episode (or from one "
            "image) for HORIZON frames and save a video with the ground truth, the "
            "latent-action-conditioned prediction and the policy rollout(s) side by side."),
        epilog="examples:\n"
               "  lpwm generate runs/tiny --data data/balls --cond 4 --horizon 20 --out out.mp4\n"
               "  lpwm generate runs/tiny --data data/balls --cond 4 --horizon 20 --sample --samples 3 "
               "--overlay --out out.gif\n"
               "  lpwm generate runs/tiny --image frame.png --cond 1 --horizon 20 --sample --out out.gif")
    _common(p, data_required=False)
    p.add_argument("--cond", type=int, required=True, metavar="C", help="conditioning frames (1..T+1)")
    p.add_argument("--horizon", type=int, required=True, metavar="H", help="frames to generate")
    p.add_argument("--sample", action="store_true",
                   help="sample the policy's latent actions (default: its means)")
    p.add_argument("--samples", type=int, default=1, metavar="K", help="sampled panels (with --sample)")
    p.add_argument("--episode", type=int, default=0, metavar="I", help="episode index in the split")
    p.add_argument("--image", type=Path, metavar="PNG", help="start from this image instead of an episode")
    p.add_argument("--actions", type=Path, metavar="FILE.npy", help="actions [N, A] for an action-conditioned model")
    p.add_argument("--goal", type=Path, metavar="PNG", help="goal image for a goal-conditioned model")
    p.add_argument("--instruction", metavar="TEXT", help="instruction for a language-conditioned model")
    p.add_argument("--overlay", action="store_true", help="draw the particles on the panels")
    p.add_argument("--fps", type=float, default=8.0, help="frames per second (default 8)")
    p.add_argument("--seed", type=int, default=0, help="seed of the sampled rollouts")
    p.add_argument("--out", type=Path, required=True, metavar="FILE", help="output video (.mp4 or .gif)")
    p.add_argument("--force", action="store_true",
                   help=f"generate more than {MAX_FRAMES} frames or a video of more than "
                        f"{MAX_VIDEO_GIB} GiB in memory (refused otherwise)")
    p.set_defaults(func=run_generate)

    p = subparsers.add_parser(
        "viz", help="decomposition picture of a DLP or LPWM checkpoint",
        description=wrap("One PNG: input, keypoint proposals, particles, reconstruction, boxes from "
                    "scales and from masks, segmentation, foreground and background (rows) for "
                    "frames of the split (columns): frame 0 of successive episodes for a DLP "
                    "model, the first T+1 frames of an episode for LPWM."),
        epilog="example:\n  lpwm viz runs/tiny --data data/balls --out runs/tiny/viz/decomposition.png",
        formatter_class=raw)
    _common(p)
    p.add_argument("--out", type=Path, required=True, metavar="PNG", help="output picture")
    p.add_argument("--episode", type=int, default=0, metavar="I", help="first episode shown")
    p.add_argument("--count", type=int, default=8, metavar="N", help="columns (frames) at most")
    p.add_argument("--topk", type=int, default=10, help="boxes per frame at most (default 10)")
    p.add_argument("--iou", type=float, default=0.2, help="NMS IoU threshold of the boxes (default 0.2)")
    p.set_defaults(func=run_viz)

    p = subparsers.add_parser(
        "report", help="self-contained HTML report of a run folder",
        description=wrap("Write RUN/report.html: loss curves (inline SVG), evaluation tables, "
                         "pictures and videos, embedded so that the page opens offline."),
        epilog="example:\n  lpwm report runs/tiny", formatter_class=raw)
    p.add_argument("run", type=Path, metavar="RUN", help="run folder")
    p.add_argument("--out", type=Path, metavar="FILE", help="output file (default RUN/report.html)")
    p.add_argument("--link-videos", action="store_true",
                   help="link videos by relative path instead of embedding them")
    p.set_defaults(func=run_report)


# ------------------------------------------------------------------------------- eval


def run_eval(args: argparse.Namespace) -> int:
    """`lpwm eval`: evaluate, print the table, write the JSON."""
    from lpwm.eval.loading import checkpoint_info, load_checkpoint_model
    from lpwm.eval.protocol import EvalSettings, evaluate, format_table, save_results

    if not args.data.is_dir():
        raise FileNotFoundError(f"--data {args.data}: no such folder")
    if args.out is not None and args.out.suffix.lower() != ".json":
        raise ValueError(f"--out {args.out}: the results file must end in .json")
    if args.samples != 1 and not args.fvd:
        raise ValueError("--samples is the number of FVD samples per clip; it needs --fvd")
    settings = EvalSettings(cond=args.cond, pred=args.pred, split=args.split, fvd=args.fvd,
                            samples=args.samples, batch_size=args.batch_size,
                            lpips=not args.no_lpips, lpips_trunk=args.lpips_trunk, seed=args.seed,
                            max_episodes=args.max_episodes)
    for flag, value in (("--cond", args.cond), ("--pred", args.pred)):
        if value < 1:  # said before the checkpoint is read
            raise ValueError(f"{flag} {value}: must be >= 1")
    if args.out is not None:
        check_writable(args.out, "--out")  # before the work, not after it
    device = resolve_device(args.device)
    model, _ = load_checkpoint_model(args.checkpoint, args.which, device)
    results = evaluate(model, args.data, settings, device=device, progress=not args.no_progress,
                       log=lambda s: print(s, file=sys.stderr))
    results = {**checkpoint_info(args.checkpoint, args.which), **results}
    if args.discovery:
        from lpwm.eval.discovery import object_discovery

        found = object_discovery(model, args.data, split=args.split,
                                 max_episodes=args.max_episodes, device=device)
        results["discovery"] = found.to_dict()
    print(format_table(results))
    if args.out is not None:
        print(f"results written to {save_results(results, args.out)}")
    return 0


# ------------------------------------------------------------------------------- generate


def _read_image(path: Path, size: int):
    """A PNG/JPEG -> uint8 [size, size, 3] (resized, with a note, when its size differs)."""
    import numpy as np
    from PIL import Image, UnidentifiedImageError

    if not path.is_file():
        raise FileNotFoundError(f"{path}: no such image")
    try:
        img = Image.open(path).convert("RGB")
    except (UnidentifiedImageError, OSError) as e:
        raise ValueError(f"{path}: not an image ({e})") from None
    if img.size != (size, size):
        print(f"note: {path} is {img.size[0]}x{img.size[1]}; resized to the model's {size}x{size}",
              file=sys.stderr)
        img = img.resize((size, size), Image.BILINEAR)
    return np.array(img, dtype=np.uint8)  # a writable copy


def _read_actions(path: Path, action_dim: int, need: int):
    """--actions FILE.npy -> float32 [N, A], N >= need (cond + horizon - 1 transitions), all
    finite (a NaN action would roll out black frames)."""
    import numpy as np

    try:
        acts = np.load(path, allow_pickle=False)
    except (OSError, ValueError) as e:
        raise ValueError(f"--actions {path}: cannot read a .npy array ({e})") from None
    if not isinstance(acts, np.ndarray) or acts.dtype.kind not in "fiu":
        raise ValueError(f"--actions {path}: expected a numeric array, got "
                         f"{getattr(acts, 'dtype', type(acts).__name__)}")
    if acts.ndim != 2 or acts.shape[1] != action_dim or acts.shape[0] < need:
        raise ValueError(f"--actions {path}: expected an array [>= {need}, {action_dim}] "
                         f"(cond + horizon - 1 actions), got {list(acts.shape)}")
    acts = acts.astype(np.float32)
    bad = np.argwhere(~np.isfinite(acts))
    if len(bad):
        row, col = bad[0]
        raise ValueError(f"--actions {path}: {len(bad)} non-finite value(s) (NaN or inf), the "
                         f"first at row {row}, column {col}; actions must be finite numbers")
    return acts


def _generation_inputs(args, model, cfg, device):
    """(ModelInputs of one clip, have_gt) from --data/--episode or --image, with --actions,
    --goal and --instruction replacing the episode's own conditioning."""
    import torch

    from lpwm.eval.protocol import check_data_fits, model_inputs
    from lpwm.types import Batch

    w, p = cfg.model.world, cfg.model.particles
    if p.n_views > 1:
        raise ValueError(f"generate shows single-view models; this one has {p.n_views} views")
    for flag, given, built, what in (("--actions", args.actions, w.action_dim > 0, "action"),
                                     ("--instruction", args.instruction, w.language_dim > 0, "language"),
                                     ("--goal", args.goal, w.goal_condition, "goal")):
        if given is not None and not built:
            raise ValueError(f"{flag}: the model is not {what}-conditioned")
    if args.image is not None:
        if args.cond != 1:
            raise ValueError(f"--image gives one frame, so --cond must be 1 (got {args.cond})")
        frame = torch.from_numpy(_read_image(args.image, p.image_size))
        batch, have_gt = Batch(frames=frame[None, None, None]), False
    else:
        if args.data is None:
            raise ValueError("give --data DIR (an episode of its split) or --image PNG")
        if not args.data.is_dir():
            raise FileNotFoundError(f"--data {args.data}: no such folder")
        from lpwm.data.dataset import EpisodeDataset, collate

        check_data_fits(args.data, args.split, cfg.model)
        ds = EpisodeDataset(args.data, args.split)
        if not 0 <= args.episode < len(ds):
            raise ValueError(f"--episode {args.episode}: the {args.split} split has {len(ds)} episodes")
        item = ds[args.episode]
        real = int(item["valid"].sum())
        if real < args.cond:
            raise ValueError(f"--cond {args.cond}: episode {args.episode} has only {real} frames")
        batch = collate([{k: (v[:real] if k in ("frames", "done", "valid", "actions", "states") else v)
                          for k, v in item.items()}])
        have_gt = True
    actions = None
    if args.actions is not None:
        actions = _read_actions(args.actions, w.action_dim, args.cond + args.horizon - 1)
    goal = _read_image(args.goal, p.image_size) if args.goal is not None else None
    return model_inputs(model, batch, device, actions=actions, instruction=args.instruction,
                        goal=goal), have_gt


def run_generate(args: argparse.Namespace) -> int:
    """`lpwm generate`: roll out and write the video."""
    from lpwm.eval.generate import rollout_video, write_video
    from lpwm.eval.loading import load_checkpoint_model

    if args.out.suffix.lower() not in (".mp4", ".gif"):
        raise ValueError(f"--out {args.out}: the video must end in .mp4 or .gif")
    if args.horizon < 1:
        raise ValueError(f"--horizon {args.horizon}: must be >= 1")
    if args.samples < 1:
        raise ValueError(f"--samples {args.samples}: must be >= 1")
    if args.samples > 1 and not args.sample:
        raise ValueError(f"--samples {args.samples} without --sample would show identical policy "
                         "rollouts (the policy means); add --sample")
    if args.image is not None and args.data is not None:
        raise ValueError("give either --data (an episode) or --image, not both")
    if args.horizon > MAX_FRAMES and not args.force:
        raise ValueError(f"--horizon {args.horizon}: more than {MAX_FRAMES} frames; pass --force "
                         "to generate them anyway (memory and time grow with the horizon)")
    check_writable(args.out, "--out")  # before the work, not after it
    device = resolve_device(args.device)
    model, cfg = load_checkpoint_model(args.checkpoint, args.which, device)
    if not cfg.model.is_dynamic:
        raise ValueError("this checkpoint is a single-image DLP model (horizon 1): it cannot roll "
                         "out; use `lpwm viz` for its decomposition")
    T = cfg.model.world.horizon
    if not 1 <= args.cond <= T + 1:
        raise ValueError(f"--cond {args.cond}: must be in [1, T+1] = [1, {T + 1}] for this model")
    _check_video_size(args, cfg)
    inp, have_gt = _generation_inputs(args, model, cfg, device)
    if inp.actions is not None and inp.actions.shape[1] < args.cond + args.horizon - 1:
        print(f"note: the episode has {inp.actions.shape[1]} actions; the last one is repeated for "
              f"the remaining {args.cond + args.horizon - 1 - inp.actions.shape[1]} steps", file=sys.stderr)
    n = args.cond + args.horizon
    print(f"generating {n} frames ...", file=sys.stderr)
    video = rollout_video(model, inp, args.cond, args.horizon, have_gt=have_gt, sample=args.sample,
                          samples=args.samples, overlay=args.overlay, seed=args.seed,
                          progress=n > 100)
    for note in video.notes:
        print(f"note: {note}", file=sys.stderr)
    write_video(args.out, video.frames, args.fps)
    print(f"wrote {args.out}: {len(video.frames)} frames, panels: {', '.join(video.titles)}")
    return 0


def _check_video_size(args, cfg) -> None:
    """Refuse, before the rollout, a video whose frames would not fit the stated budget."""
    from lpwm.eval.generate import video_bytes
    from lpwm.safety import check_budget

    panels = 2 + (args.samples if args.sample else 1)  # ground truth, latent actions, policy
    size = cfg.model.particles.image_size
    need = video_bytes(args.cond + args.horizon, panels, size)
    check_budget(f"a video of {args.cond + args.horizon} frames of {panels} panels", need,
                 MAX_VIDEO_GIB * 2 ** 30, args.force)


# ------------------------------------------------------------------------------- viz, report


def viz_frames(data: Path, split: str, cfg, episode: int, count: int):
    """The frames `lpwm viz` shows: x [B, F, 3, H, W] (see its help)."""
    import torch

    from lpwm.data.dataset import EpisodeDataset, collate
    from lpwm.eval.protocol import check_data_fits

    check_data_fits(data, split, cfg.model)
    ds = EpisodeDataset(data, split)
    if not 0 <= episode < len(ds):
        raise ValueError(f"--episode {episode}: the {split} split has {len(ds)} episodes")
    if count < 1:
        raise ValueError(f"--count {count}: must be >= 1")
    if cfg.model.is_dynamic:
        item = ds[episode]
        n = min(count, cfg.model.world.horizon + 1, int(item["valid"].sum()))
        x = collate([item]).images()[:, :n]  # [1, n, V, 3, H, W]
        return x.transpose(1, 2).flatten(0, 1)
    frames, e = [], episode
    while len(frames) * cfg.model.particles.n_views < count and e < len(ds):
        frames.append(collate([ds[e]]).images()[0, 0])  # [V, 3, H, W]: the first frame, all views
        e += 1
    return torch.cat(frames)[:, None]  # [N*V, 1, 3, H, W]


def run_viz(args: argparse.Namespace) -> int:
    """`lpwm viz`: the decomposition picture."""
    from lpwm.eval.loading import load_checkpoint_model
    from lpwm.viz.decompose import decompose, decomposition_grid
    from lpwm.viz.draw import save_png

    if args.out.suffix.lower() != ".png":
        raise ValueError(f"--out {args.out}: the picture must end in .png")
    if not args.data.is_dir():
        raise FileNotFoundError(f"--data {args.data}: no such folder")
    if args.topk < 1 or not 0 <= args.iou <= 1:
        raise ValueError("--topk must be >= 1 and --iou in [0, 1]")
    check_writable(args.out, "--out")  # before the work, not after it
    device = resolve_device(args.device)
    model, cfg = load_checkpoint_model(args.checkpoint, args.which, device)
    x = viz_frames(args.data, args.split, cfg, args.episode, args.count).to(device)
    grid = decomposition_grid(decompose(model, x), topk=args.topk, iou=args.iou)
    save_png(grid, args.out)
    print(f"wrote {args.out} ({grid.shape[1]}x{grid.shape[0]})")
    return 0


def run_report(args: argparse.Namespace) -> int:
    """`lpwm report`: the HTML page."""
    from lpwm.viz.report import EMBED_LIMIT, write_report

    if not args.run.is_dir():
        raise FileNotFoundError(f"{args.run}: no such run folder")
    out = write_report(args.run, args.out, embed_limit=0 if args.link_videos else EMBED_LIMIT)
    print(f"report: {out.resolve()}")
    return 0
