"""Speed and memory benchmarks of the world model (the project's benchmark protocol).

    .venv/bin/python benchmarks/bench.py NAME [--preset bench-small] [--mode fp32|fast]
                                              [--batch B] [--repeats N] [--device auto|cpu|cuda]

NAME is one of

- ``train-step``: forward, backward and an Adam step on a random uint8 batch of T+1 frames,
  ``model.compute_loss(Batch(frames), cfg.loss)`` (train mode, dropout on);
- ``rollout-policy``: 16 frames from 1 conditioning frame, latent actions from the policy;
- ``rollout-gt``: the same with latent actions inferred from a 17-frame ground-truth clip
  (``mode="latent_action"``);
- ``rollout-scaling``: policy rollouts of 16, 32 and 64 frames; time per frame at each horizon
  and whether the cost is linear in the horizon;
- ``encode-decode``: posterior means of B clips of T+1 frames and their reconstruction
  (no gradients);
- ``all``: every benchmark above (rollouts at batch 1 and 4), one JSON line each.

Each measurement runs in a fresh Python subprocess (so peak memory is that measurement's own),
with ``torch.set_num_threads(--threads)`` (2 by default), ``--warmup`` untimed runs and then
``--repeats`` timed runs, and prints one JSON line: median_s, min_s, max_s, mean_s, times_s, the
process CPU time per run (cpu_median_s: on a shared machine, wall time grows with other people's
load, CPU time much less), peak_rss_mb (ru_maxrss of the subprocess: model, data and the
measurement itself), base_rss_mb (resident size before the first run), on CUDA peak_cuda_mb
(torch.cuda.max_memory_allocated) and, for bench-small, the reference's figure and the speedup
over it. ``--mode fast`` is fast mode's precision (``TrainConfig.fast``, ``lpwm.perf.fast_autocast``:
bf16 autocast where the device runs bf16 natively, float32 elsewhere; the JSON line names it as
``fast_dtype``); ``--compile`` also runs the training loss under ``torch.compile``
(``TrainConfig.compile``) in either mode; see benchmarks/README.md.
"""
from __future__ import annotations

import argparse
import contextlib
import inspect
import json
import os
import resource
import statistics
import subprocess
import sys
import time
from pathlib import Path

BENCHES = ("train-step", "rollout-policy", "rollout-gt", "rollout-scaling", "encode-decode")

# The reference implementation on a 2-core CPU with 2 torch threads, bench-small (docs/performance.md).
REFERENCE = {
    ("train-step", 4): dict(median_s=3.5, peak_rss_mb=4.4 * 1024),
    ("rollout-policy", 1): dict(median_s=0.74),
    ("rollout-policy", 4): dict(median_s=2.7),
    ("rollout-gt", 1): dict(median_s=2.9),
    ("rollout-gt", 4): dict(median_s=12.4),
}
TARGET_SPEEDUP = {("train-step", "fp32"): 2.0, ("train-step", "fast"): 4.0,
                  "rollout-policy": 3.0, "rollout-gt": 8.0}


def _rss_mb() -> float:
    """Current resident set size in MiB (Linux /proc; 0 where unavailable)."""
    try:
        with open("/proc/self/statm") as f:
            return int(f.read().split()[1]) * os.sysconf("SC_PAGE_SIZE") / 2 ** 20
    except (OSError, ValueError):
        return 0.0


def _peak_rss_mb() -> float:
    """Peak resident set size of this process in MiB (psutil when present, else getrusage)."""
    try:
        import psutil  # noqa: F401  (peak_wset exists only on Windows; Linux uses ru_maxrss)
        info = psutil.Process().memory_info()
        if hasattr(info, "peak_wset"):
            return info.peak_wset / 2 ** 20
    except ImportError:
        pass
    peak = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
    return peak / 2 ** 20 if sys.platform == "darwin" else peak / 1024


def _device(name: str):
    import torch
    if name == "auto":
        return torch.device("cuda" if torch.cuda.is_available() else "cpu")
    if name == "cuda" and not torch.cuda.is_available():
        raise SystemExit("bench: --device cuda but torch.cuda.is_available() is False")
    return torch.device(name)


def _sync(device) -> None:
    import torch
    if device.type == "cuda":
        torch.cuda.synchronize(device)


def _autocast(device, mode: str):
    """Fast mode's precision (what the trainer does with train.fast=true): bf16 autocast where
    the device runs bf16 natively, float32 elsewhere (`lpwm.perf.fast_autocast`; an lpwm older
    than lpwm.perf gets bf16 autocast, as its train.bf16 did); nothing in fp32 mode."""
    import torch
    if mode != "fast":
        return contextlib.nullcontext()
    try:
        from lpwm.perf import fast_autocast
    except ImportError:
        return torch.autocast(device_type=device.type, dtype=torch.bfloat16)
    return fast_autocast(device)


def _fast_dtype(device) -> str:
    """The name of fast mode's compute dtype on `device` ("bfloat16" for an older lpwm)."""
    try:
        from lpwm.perf import fast_dtype
    except ImportError:
        return "bfloat16"
    return str(fast_dtype(device)).removeprefix("torch.")


def _timed(fn, device, warmup: int, repeats: int) -> dict:
    """Run fn warmup + repeats times; wall and process-CPU seconds of the timed runs."""
    for _ in range(warmup):
        fn()
    _sync(device)
    walls, cpus = [], []
    for _ in range(repeats):
        c0, t0 = time.process_time(), time.perf_counter()
        fn()
        _sync(device)
        walls.append(time.perf_counter() - t0)
        cpus.append(time.process_time() - c0)
    return dict(median_s=statistics.median(walls), min_s=min(walls), max_s=max(walls),
                mean_s=statistics.fmean(walls), times_s=[round(t, 4) for t in walls],
                cpu_median_s=statistics.median(cpus))


def _random_frames(b: int, f: int, pcfg, device, seed: int = 0):
    """Random uint8 frames [B, F, V, H, W, 3] (content does not change the work done)."""
    import torch
    g = torch.Generator().manual_seed(seed)
    fr = torch.randint(0, 256, (b, f, pcfg.n_views, pcfg.image_size, pcfg.image_size,
                                pcfg.channels), generator=g, dtype=torch.uint8)
    if device.type == "cuda":
        fr = fr.pin_memory()
    return fr


def _clip(b: int, f: int, pcfg, device):
    """A float clip [B*V, F, C, H, W] in [0, 1] on the device (views folded, as the model)."""
    fr = _random_frames(b, f, pcfg, device).to(device, non_blocking=True)
    x = fr.permute(0, 2, 1, 5, 3, 4).float() / 255.0  # [B, V, F, C, H, W]
    return x.flatten(0, 1)


def _rollout_fn(model, clip, horizon: int, mode: str, device, run_mode: str, use_cache):
    """A closure running one rollout; use_cache None keeps `model.rollout`'s default, else the
    library's `lpwm.rollout.rollout(..., use_cache=...)` is called."""
    if use_cache is None:
        def call():
            return model.rollout(clip, cond=1, horizon=horizon, mode=mode, deterministic=True)
    else:
        from lpwm import rollout as lr
        if "use_cache" not in inspect.signature(lr.rollout).parameters:
            raise SystemExit("bench: this lpwm has no rollout(use_cache=...) switch")

        def call():
            return lr.rollout(model, clip, 1, horizon, mode, True, None, None, None,
                              use_cache=use_cache)

    def run():
        with _autocast(device, run_mode):
            return call().frames
    return run


def measure(args) -> dict:
    """One measurement in this process (the subprocess side of `main`)."""
    import torch
    try:
        from lpwm.models import build_model
        from lpwm.presets import get_preset
    except ImportError:  # an older lpwm (PYTHONPATH at an export of an earlier commit)
        from lpwm.config import get_preset  # type: ignore[no-redef]
        from lpwm.world_model import build_model  # type: ignore[no-redef]
    from lpwm.types import Batch

    torch.set_num_threads(args.threads)
    torch.manual_seed(0)
    device = _device(args.device)
    cfg = get_preset(args.preset)
    cfg.train.compile = bool(args.compile)
    pcfg, T = cfg.model.particles, cfg.model.world.horizon
    model = build_model(cfg.model).to(device)
    res_extra = {}
    if args.render != "default":
        model.decoder.render_mode = args.render
        res_extra["render"] = args.render
    if args.recompute:
        from lpwm.particles.spatial import set_cnn_recompute
        res_extra["recompute_cnns"] = set_cnn_recompute(model, True)
    # auto: what the trainer does (train.cnn_memory=auto: keep in fast mode, else the
    # library's default) unless --recompute said otherwise; an lpwm without memory modes is
    # left as it is
    memory = args.cnn_memory
    if memory == "auto":
        memory = "keep" if args.mode == "fast" and not args.recompute else ""
    if memory:
        try:
            from lpwm.particles.spatial import set_cnn_memory
        except ImportError:
            if args.cnn_memory != "auto":
                raise SystemExit("bench: this lpwm has no set_cnn_memory (--cnn-memory)") from None
        else:
            set_cnn_memory(model, memory)
            res_extra["cnn_memory"] = memory
    # auto: what lpwm does, i.e. the trainer's default on the CPU (rollouts and evaluation
    # leave glibc's settings alone); retain: for every benchmark
    if args.malloc == "retain" or (args.malloc == "auto" and device.type == "cpu"
                                   and args.name == "train-step"):
        try:
            from lpwm.perf import retain_freed_memory
        except ImportError:  # an lpwm older than lpwm.perf: glibc's defaults
            if args.malloc == "retain":
                raise SystemExit("bench: this lpwm has no lpwm.perf (--malloc retain)") from None
        else:
            res_extra["malloc_retain"] = retain_freed_memory(True)
    n_params = sum(p.numel() for p in model.parameters())
    batch = args.batch or (cfg.data.batch_size if args.name in ("train-step", "encode-decode") else 1)
    use_cache = None if args.cache == "default" else args.cache == "on"
    res = dict(bench=args.name, preset=args.preset, mode=args.mode, batch=batch,
               device=str(device), threads=torch.get_num_threads(), params=n_params,
               torch=torch.__version__, warmup=args.warmup, repeats=args.repeats)
    res.update(res_extra)
    if args.mode == "fast":
        res["fast_dtype"] = _fast_dtype(device)
    if args.compile:
        res["compile"] = True
    if use_cache is not None:
        res["use_cache"] = use_cache
    if device.type == "cuda":
        res["gpu"] = torch.cuda.get_device_name(device)
        torch.cuda.reset_peak_memory_stats(device)

    if args.name == "train-step":
        model.train()
        opt = torch.optim.Adam(model.parameters(), lr=cfg.train.lr, betas=cfg.train.adam_betas,
                               eps=cfg.train.adam_eps)
        frames = _random_frames(batch, T + 1, pcfg, device)

        def loss_of(b):
            return model.compute_loss(b, cfg.loss)[0]
        loss_fn = torch.compile(loss_of) if cfg.train.compile else loss_of
        last = {}

        def step():
            b = Batch(frames=frames).to(device, non_blocking=True)
            opt.zero_grad(set_to_none=True)
            with _autocast(device, args.mode):
                loss = loss_fn(b)
            loss.backward()
            opt.step()
            last["loss"] = loss.detach()
        fn = step
    elif args.name == "encode-decode":
        model.eval()
        x = _clip(batch, T + 1, pcfg, device)

        @torch.no_grad()
        def fn():
            with _autocast(device, args.mode):
                e = model.encode(x, deterministic=True)
                if hasattr(e, "state"):  # trees with lpwm.types.ParticleState
                    r = model.decode_selected(e.state, e.render_idx)
                else:  # older trees take the six tensors in the decoder's order
                    r = model.decode_selected(e.z_pos, e.z_scale, e.z_feat, e.z_transp,
                                              e.z_depth, e.z_bg, e.render_idx)
            return r.rec
    elif args.name in ("rollout-policy", "rollout-gt"):
        model.eval()
        h = args.horizon
        gt = args.name == "rollout-gt"
        clip = _clip(batch, 1 + h if gt else 1, pcfg, device)
        fn = _rollout_fn(model, clip, h, "latent_action" if gt else "policy", device, args.mode,
                         use_cache)
        res.update(horizon=h, cond=1)
    elif args.name == "rollout-scaling":
        model.eval()
        horizons = [int(v) for v in args.horizons.split(",")]
        mode = args.rollout_mode
        clip = _clip(batch, 1 + max(horizons), pcfg, device)
        res.update(cond=1, rollout_mode=mode, base_rss_mb=round(_rss_mb(), 1))
        rows = []
        for h in horizons:
            t = _timed(_rollout_fn(model, clip[:, :1 + h] if mode == "latent_action" else clip[:, :1],
                                   h, mode, device, args.mode, use_cache),
                       device, args.warmup, args.repeats)
            rows.append(dict(horizon=h, median_s=t["median_s"], min_s=t["min_s"],
                             max_s=t["max_s"], cpu_median_s=t["cpu_median_s"],
                             per_frame_s=t["median_s"] / h, times_s=t["times_s"]))
        # Linear growth: the time per frame at the longest horizon is at most 1.5x the time per
        # frame at the shortest (a cost quadratic in the horizon would make it 4x from 16 to 64).
        # Judged on CPU time on a CPU, which a shared machine's load disturbs less than wall
        # time. The least-squares line t = intercept + slope * horizon is reported beside it.
        def marginal(key):
            return [(b[key] - a[key]) / (b["horizon"] - a["horizon"]) for a, b in zip(rows, rows[1:], strict=False)]

        key = "cpu_median_s" if device.type == "cpu" else "median_s"
        per_frame = [r[key] / r["horizon"] for r in rows]
        growth = per_frame[-1] / max(per_frame[0], 1e-12)
        hs = [float(r["horizon"]) for r in rows]
        ts = [r[key] for r in rows]
        mh, mt = statistics.fmean(hs), statistics.fmean(ts)
        slope = (sum((h - mh) * (t - mt) for h, t in zip(hs, ts, strict=True))
                 / max(sum((h - mh) ** 2 for h in hs), 1e-12))
        res.update(horizons=rows, marginal_per_frame_s=marginal("median_s"),
                   marginal_cpu_per_frame_s=marginal("cpu_median_s"), judged_on=key,
                   per_frame_growth=round(growth, 3), fit_slope_s_per_frame=round(slope, 5),
                   fit_intercept_s=round(mt - slope * mh, 4), linear=bool(growth <= 1.5),
                   median_s=rows[-1]["median_s"], min_s=rows[-1]["min_s"],
                   max_s=rows[-1]["max_s"], cpu_median_s=rows[-1]["cpu_median_s"])
        res["peak_rss_mb"] = round(_peak_rss_mb(), 1)
        if device.type == "cuda":
            res["peak_cuda_mb"] = round(torch.cuda.max_memory_allocated(device) / 2 ** 20, 1)
        return res
    else:
        raise SystemExit(f"bench: unknown benchmark {args.name!r}; expected one of {BENCHES}")

    res["base_rss_mb"] = round(_rss_mb(), 1)
    res.update(_timed(fn, device, args.warmup, args.repeats))
    res["peak_rss_mb"] = round(_peak_rss_mb(), 1)
    if device.type == "cuda":
        res["peak_cuda_mb"] = round(torch.cuda.max_memory_allocated(device) / 2 ** 20, 1)
    if args.name == "train-step":
        res["last_loss"] = float(last["loss"])
    ref = REFERENCE.get((args.name, batch)) if args.preset == "bench-small" else None
    if ref is not None and device.type == "cpu" and args.threads == 2:
        res["reference_median_s"] = ref["median_s"]
        res["speedup_vs_reference"] = round(ref["median_s"] / res["median_s"], 2)
        target = TARGET_SPEEDUP.get((args.name, args.mode), TARGET_SPEEDUP.get(args.name))
        if target is not None:
            res["target_speedup"] = target
            res["target_met"] = bool(res["speedup_vs_reference"] >= target)
        if "peak_rss_mb" in ref:
            res["reference_peak_rss_mb"] = ref["peak_rss_mb"]
            res["peak_rss_fraction_of_reference"] = round(res["peak_rss_mb"] / ref["peak_rss_mb"], 3)
    return res


def _child_argv(args, name: str, batch: int | None) -> list[str]:
    argv = [sys.executable, str(Path(__file__).resolve()), name, "--in-process",
            "--preset", args.preset, "--mode", args.mode, "--repeats", str(args.repeats),
            "--warmup", str(args.warmup), "--threads", str(args.threads), "--device", args.device,
            "--horizon", str(args.horizon), "--horizons", args.horizons,
            "--rollout-mode", args.rollout_mode, "--cache", args.cache,
            "--render", args.render]
    if batch:
        argv += ["--batch", str(batch)]
    if args.compile:
        argv.append("--compile")
    if args.recompute:
        argv.append("--recompute")
    argv += ["--cnn-memory", args.cnn_memory, "--malloc", args.malloc]
    return argv


def _run_child(args, name: str, batch: int | None) -> dict:
    proc = subprocess.run(_child_argv(args, name, batch), stdout=subprocess.PIPE, text=True)
    lines = [ln for ln in proc.stdout.splitlines() if ln.startswith("{")]
    if proc.returncode != 0 or not lines:
        raise SystemExit(f"bench: {name} (batch {batch}) failed with exit code {proc.returncode}")
    return json.loads(lines[-1])


def parse_args(argv=None):
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0],
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("name", choices=BENCHES + ("all",))
    p.add_argument("--preset", default="bench-small")
    p.add_argument("--mode", choices=("fp32", "fast"), default="fp32")
    p.add_argument("--compile", action="store_true",
                   help="train-step: torch.compile the training loss (train.compile)")
    p.add_argument("--batch", type=int, default=0,
                   help="batch size (default: the preset's data.batch_size for train-step and "
                        "encode-decode, 1 for rollouts; 'all' runs rollouts at 1 and 4)")
    p.add_argument("--repeats", type=int, default=5)
    p.add_argument("--warmup", type=int, default=1)
    p.add_argument("--threads", type=int, default=2)
    p.add_argument("--device", choices=("auto", "cpu", "cuda"), default="auto")
    p.add_argument("--horizon", type=int, default=16, help="generated frames (rollouts)")
    p.add_argument("--horizons", default="16,32,64", help="rollout-scaling horizons")
    p.add_argument("--rollout-mode", choices=("policy", "latent_action"), default="policy",
                   help="rollout-scaling: where the latent actions come from")
    p.add_argument("--cache", choices=("default", "on", "off"), default="default",
                   help="rollouts: model.rollout(use_cache=...) (default: the library's default)")
    p.add_argument("--render", choices=("default", "box", "canvas"), default="default",
                   help="decoder placement: per-particle boxes or the plain full canvas")
    p.add_argument("--recompute", action="store_true",
                   help="train-step: recompute the CNN activations in backward (less memory)")
    p.add_argument("--cnn-memory", choices=("auto", "lean", "keep", "recompute"),
                   default="auto", help="what the CNN stacks keep for backward "
                                        "(lpwm.particles.spatial.set_cnn_memory; auto: as "
                                        "train.cnn_memory=auto, keep in fast mode)")
    p.add_argument("--malloc", choices=("auto", "retain", "glibc"), default="auto",
                   help="retain: glibc keeps freed memory for the next run "
                        "(lpwm.perf.retain_freed_memory); glibc: its defaults; auto: retain "
                        "for train-step on the CPU (the trainer's default) where lpwm.perf exists")
    p.add_argument("--out", default="", help="also append the JSON lines to this file")
    p.add_argument("--in-process", action="store_true",
                   help="measure in this process instead of a fresh subprocess")
    args = p.parse_args(argv)
    if args.repeats < 1 or args.warmup < 0 or args.threads < 1:
        p.error("--repeats and --threads must be >= 1, --warmup >= 0")
    return args


def main(argv=None) -> int:
    args = parse_args(argv)
    if args.name == "all":
        if args.in_process:
            raise SystemExit("bench: 'all' runs each benchmark in its own subprocess")
        plan = [("train-step", args.batch or None), ("encode-decode", args.batch or None)]
        for b in ((args.batch,) if args.batch else (1, 4)):
            plan += [("rollout-policy", b), ("rollout-gt", b)]
        plan.append(("rollout-scaling", args.batch or 1))
    else:
        plan = [(args.name, args.batch or None)]
    for name, b in plan:
        r = measure(args) if args.in_process else _run_child(args, name, b)
        line = json.dumps(r)
        print(line, flush=True)
        if args.out:
            with open(args.out, "a") as f:
                f.write(line + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
