"""Interleaved before/after timing of `bench.py` on one machine (the project's way of comparing
two versions of lpwm on a shared, noisy machine).

    .venv/bin/python benchmarks/compare.py train-step --src base=/tmp/old/src --src new=src \
        [--rounds 3] [--args "--threads 2 --repeats 3"] [--env new:LPWM_X=1] \
        [--tree-args new:--compile] [--out FILE]

Each round runs `bench.py NAME --in-process` once for every source tree, in the order given
(base, new, base, new, ...), each in a fresh subprocess with ``PYTHONPATH`` pointing at that
tree (make one with ``git archive REV src | tar -x -C /tmp/old``) and the load average
recorded before it starts. One tree may be listed twice under two labels, with different
``--tree-args`` or ``--env``, to time two options of one version. The same `bench.py` (this
folder's) measures every tree, so the trees must offer the API it calls. The summary gives,
per tree, the median over rounds of the wall and CPU medians, and the median over rounds of
the per-round ratio to the first tree (first / this: above 1 means faster than the first),
which cancels most of a slow drift in the machine's load. Every run's JSON line (with
``src``, ``round`` and ``load1``) goes to --out when given.
"""
from __future__ import annotations

import argparse
import json
import os
import shlex
import statistics
import subprocess
import sys
from pathlib import Path

HERE = Path(__file__).resolve().parent


def parse_args(argv=None):
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("name", help="a bench.py benchmark (train-step, rollout-policy, ...)")
    p.add_argument("--src", action="append", required=True, metavar="LABEL=PATH",
                   help="a source tree to time (its src folder); repeat, the first is the base")
    p.add_argument("--rounds", type=int, default=3)
    p.add_argument("--args", default="", help="more bench.py arguments, one quoted string")
    p.add_argument("--env", action="append", default=[], metavar="LABEL:KEY=VALUE",
                   help="an environment variable for one tree's runs")
    p.add_argument("--tree-args", action="append", default=[], metavar="LABEL:ARGS",
                   help="more bench.py arguments for one tree's runs (e.g. new:--compile)")
    p.add_argument("--out", default="", help="append every run's JSON line to this file")
    args = p.parse_args(argv)
    if args.rounds < 1:
        p.error("--rounds must be >= 1")
    trees = []
    for s in args.src:
        label, sep, path = s.partition("=")
        if not sep or not label or not path:
            p.error(f"--src {s!r}: expected LABEL=PATH")
        if not Path(path).is_dir():
            p.error(f"--src {s!r}: {path} is not a folder")
        trees.append((label, str(Path(path).resolve())))
    if len({t[0] for t in trees}) != len(trees):
        p.error("--src labels must differ")
    envs: dict[str, dict[str, str]] = {t[0]: {} for t in trees}
    for e in args.env:
        label, sep, kv = e.partition(":")
        key, sep2, value = kv.partition("=")
        if not sep or not sep2 or label not in envs or not key:
            p.error(f"--env {e!r}: expected LABEL:KEY=VALUE with LABEL one of {sorted(envs)}")
        envs[label][key] = value
    tree_args: dict[str, list[str]] = {t[0]: [] for t in trees}
    for a in args.tree_args:
        label, sep, more = a.partition(":")
        if not sep or label not in tree_args:
            p.error(f"--tree-args {a!r}: expected LABEL:ARGS with LABEL one of {sorted(envs)}")
        tree_args[label] += shlex.split(more)
    return args, trees, envs, tree_args


def run_once(name: str, path: str, extra: list[str], env_extra: dict[str, str]) -> dict:
    env = dict(os.environ, PYTHONPATH=path, **env_extra)
    cmd = [sys.executable, str(HERE / "bench.py"), name, "--in-process", *extra]
    proc = subprocess.run(cmd, stdout=subprocess.PIPE, text=True, env=env)
    lines = [ln for ln in proc.stdout.splitlines() if ln.startswith("{")]
    if proc.returncode != 0 or not lines:
        raise SystemExit(f"compare: {' '.join(cmd)} with PYTHONPATH={path} failed "
                         f"(exit code {proc.returncode})")
    return json.loads(lines[-1])


def main(argv=None) -> int:
    args, trees, envs, tree_args = parse_args(argv)
    extra = shlex.split(args.args)
    runs: dict[str, list[dict]] = {label: [] for label, _ in trees}
    for r in range(args.rounds):
        for label, path in trees:
            load1 = os.getloadavg()[0]
            res = run_once(args.name, path, extra + tree_args[label], envs[label])
            res.update(src=label, path=path, round=r, load1=round(load1, 2))
            runs[label].append(res)
            line = json.dumps(res)
            print(line, flush=True)
            if args.out:
                with open(args.out, "a") as f:
                    f.write(line + "\n")
    base = trees[0][0]
    summary = {}
    for label, _ in trees:
        rs = runs[label]
        summary[label] = dict(
            median_s=round(statistics.median(r["median_s"] for r in rs), 4),
            cpu_median_s=round(statistics.median(r["cpu_median_s"] for r in rs), 4),
            peak_rss_mb=round(statistics.median(r["peak_rss_mb"] for r in rs), 1),
            speedup_wall=round(statistics.median(
                b["median_s"] / r["median_s"] for b, r in zip(runs[base], rs, strict=True)), 3),
            speedup_cpu=round(statistics.median(
                b["cpu_median_s"] / r["cpu_median_s"] for b, r in zip(runs[base], rs, strict=True)), 3),
            load1=[r["load1"] for r in rs])
    print(json.dumps(dict(summary=summary, bench=args.name, base=base, rounds=args.rounds,
                          args=args.args)), flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
