"""`lpwm data ...`: make (generate), import, convert (the paper's datasets), info (validate), list."""
from __future__ import annotations

import argparse
import functools
import json
import os
import sys

from lpwm.data.format import DataError
from lpwm.safety import os_error_message

_ERRORS = (DataError, ValueError, OSError, KeyError)  # OSError: missing files, full disks, ...


def _parse_opts(pairs) -> dict:
    """['k=v', ...] -> {k: v}; values are read as JSON when they parse (3, 0.5, true, [2, 4]),
    else kept as strings."""
    out = {}
    for p in pairs or []:
        key, sep, val = p.partition("=")
        if not sep or not key:
            raise ValueError(f"--opt {p!r}: expected key=value")
        try:
            out[key] = json.loads(val)
        except json.JSONDecodeError:
            out[key] = val
    return out


def _guard(name: str):
    """Turn the expected errors of a command into a one-line message and exit code 2."""
    def deco(fn):
        @functools.wraps(fn)
        def run(args) -> int:
            try:
                return int(fn(args) or 0)
            except _ERRORS as e:
                msg = e.args[0] if isinstance(e, KeyError) and e.args else e
                if isinstance(e, OSError):
                    msg = os_error_message(e)
                print(f"lpwm data {name}: error: {msg}", file=sys.stderr)
                return 2
        return run
    return deco


@_guard("make")
def cmd_make(args) -> int:
    from lpwm.data.generators import get
    from lpwm.data.generators.common import parse_split

    _check_make_size(args)
    gen = get(args.name)
    rep = gen(args.out, args.episodes, args.frames, image_size=args.size, seed=args.seed,
              split_fracs=parse_split(args.split), overwrite=args.overwrite, **_parse_opts(args.opt))
    counts = rep.get("splits") or rep.get("episodes") or {}  # generators report one or the other
    splits = ", ".join(f"{k} {v}" for k, v in counts.items() if v) if isinstance(counts, dict) else str(counts)
    fps = rep.get("frames_per_s")
    print(f"wrote {args.out}: {splits} episodes, {rep.get('frames')} frames"
          + (f" ({fps:.0f} frames/s)" if fps else ""))
    return 0


MAX_EPISODE_GIB = 1  # `lpwm data make` refuses larger episodes (in memory) without --force
MAX_DATASET_GIB = 50  # and larger datasets (uncompressed frames)


def _check_make_size(args) -> None:
    """Positive sizes, and an estimate of the memory and disk a generated dataset needs, refused
    past the limits above unless --force (checked before anything is allocated or written)."""
    from lpwm.safety import check_budget

    for flag, value in (("--episodes", args.episodes), ("--frames", args.frames), ("--size", args.size)):
        if value < 1:
            raise ValueError(f"{flag} {value}: must be >= 1")
    episode = args.frames * args.size * args.size * 3  # uint8 frames of one view
    check_budget(f"one episode of {args.frames} frames of {args.size}x{args.size}", episode,
                 MAX_EPISODE_GIB * 2 ** 30, args.force)
    check_budget(f"{args.episodes} such episodes (uncompressed)", episode * args.episodes,
                 MAX_DATASET_GIB * 2 ** 30, args.force)


@_guard("import")
def cmd_import(args) -> int:
    from lpwm.data.generators.common import parse_split
    from lpwm.data.importers import import_folder

    rep = import_folder(args.src, args.out, size=args.size, split_fracs=parse_split(args.split), seed=args.seed,
                        actions=args.actions, instructions=args.instructions, overwrite=args.overwrite,
                        crop=args.crop, every=args.every, max_frames=args.max_frames,
                        min_frames=args.min_frames, skip_bad=args.skip_bad)
    print(rep.format())
    return 0


@_guard("convert")
def cmd_convert(args) -> int:
    from lpwm.data import readers

    src = args.src or os.environ.get(readers.env_var(args.kind))
    if not src:
        raise ValueError(f"no source for {args.kind!r}: give SRC or set {readers.env_var(args.kind)}")
    rep = readers.convert(args.kind, src, args.out, image_size=args.size, overwrite=args.overwrite,
                          skip_bad=args.skip_bad, **_parse_opts(args.opt))
    print(rep.format())
    return 0


@_guard("info")
def cmd_info(args) -> int:
    from lpwm.data.format import validate_dataset

    rep = validate_dataset(args.dir, check_files=not args.quick)
    print(rep.format())
    if rep.meta:
        print("  meta: " + json.dumps(rep.meta)[:400])
    return 0 if rep.ok else 1


@_guard("list")
def cmd_list(args) -> int:
    from lpwm.data import generators, readers

    print("generators (lpwm data make NAME):")
    for n in generators.names():
        print(f"  {n:18s} {generators.module_name(n)}")
    print("readers (lpwm data convert KIND SRC, or SRC from the environment variable):")
    for n in readers.names():
        print(f"  {n:12s} {readers.env_var(n):22s} {readers.describe(n)}")
    return 0


def register(subparsers) -> None:
    """Add `lpwm data {make,import,convert,info,list}`."""
    p = subparsers.add_parser("data", help="make, import, convert and check datasets",
                              description="Datasets in the lpwm episode format (docs/data.md).")
    sub = p.add_subparsers(dest="data_command", metavar="SUBCOMMAND")
    p.set_defaults(func=lambda a: (p.print_help(), 2)[1])

    m = sub.add_parser("make", help="generate a dataset (balls, balls-stochastic, physics2d, obj3d, ...)")
    m.add_argument("name", help="generator name (see `lpwm data list`)")
    m.add_argument("--out", required=True, help="output dataset folder")
    m.add_argument("--episodes", type=int, required=True)
    m.add_argument("--frames", type=int, required=True, help="frames per episode")
    m.add_argument("--size", type=int, default=64, help="image size in pixels (default 64)")
    m.add_argument("--seed", type=int, default=0)
    m.add_argument("--split", default="0.8,0.1,0.1", help="train,val,test fractions (default 0.8,0.1,0.1)")
    m.add_argument("--overwrite", action="store_true", help="replace an existing dataset in --out")
    m.add_argument("--force", action="store_true",
                   help=f"make episodes of more than {MAX_EPISODE_GIB} GiB or datasets of more than "
                        f"{MAX_DATASET_GIB} GiB of frames (refused otherwise)")
    m.add_argument("--opt", action="append", metavar="KEY=VALUE", help="generator option (repeatable)")
    m.set_defaults(func=cmd_make)

    i = sub.add_parser("import", help="import a folder of videos or frame folders")
    i.add_argument("src", help="folder with videos (mp4/gif/webm) and/or folders of frames (png/jpg)")
    i.add_argument("--out", required=True)
    i.add_argument("--size", type=int, default=64)
    i.add_argument("--split", default="0.8,0.1,0.1")
    i.add_argument("--seed", type=int, default=0, help="seed of the split shuffle")
    i.add_argument("--actions", help="folder of <episode>.npy / <episode>.csv action files")
    i.add_argument("--instructions", help="JSON {episode: text} or CSV name,instruction file")
    i.add_argument("--crop", choices=("center", "none"), default="center")
    i.add_argument("--every", type=int, default=1, help="keep every k-th frame")
    i.add_argument("--max-frames", type=int, default=None)
    i.add_argument("--min-frames", type=int, default=2)
    i.add_argument("--skip-bad", action="store_true", help="exclude unreadable episodes (reported) instead of failing")
    i.add_argument("--overwrite", action="store_true")
    i.set_defaults(func=cmd_import)

    c = sub.add_parser("convert", help="convert a published dataset (obj3d, phyre, bair, ...) to lpwm's format")
    c.add_argument("kind", help="dataset kind (see `lpwm data list`)")
    c.add_argument("src", nargs="?", help="dataset root (default: $LPWM_<KIND>_ROOT)")
    c.add_argument("--out", required=True)
    c.add_argument("--size", type=int, default=None, help="image size (default: the paper's for that dataset)")
    c.add_argument("--skip-bad", action="store_true", help="exclude unreadable episodes (reported) instead of failing")
    c.add_argument("--overwrite", action="store_true")
    c.add_argument("--opt", action="append", metavar="KEY=VALUE", help="reader option (repeatable)")
    c.set_defaults(func=cmd_convert)

    n = sub.add_parser("info", help="validate a dataset and print its contents; exit 1 when invalid")
    n.add_argument("dir")
    n.add_argument("--quick", action="store_true", help="check the index and that files exist, without reading them")
    n.set_defaults(func=cmd_info)

    ls = sub.add_parser("list", help="list generators and readers")
    ls.set_defaults(func=cmd_list)


if __name__ == "__main__":  # python -m lpwm.data.cli ...
    _p = argparse.ArgumentParser(prog="lpwm")
    register(_p.add_subparsers(dest="command"))
    _a = _p.parse_args()
    sys.exit(_a.func(_a) if getattr(_a, "func", None) else 2)
