"""Real PHYRE episodes (the paper's ball-within-template data), made in a separate Python 3.8.

The `phyre` package only ships wheels for Python 3.6-3.8, so it runs in its own venv: this module
(in lpwm's Python) starts ``VENV/bin/python -I phyre_worker.py SPEC.json``, reads the worker's
progress lines from its stdout (see `lpwm.data.generators.phyre_worker` for the protocol), turns
the episode files it writes into a temporary folder into lpwm episodes and writes the dataset
with `lpwm.data.format.DatasetWriter` (through `lpwm.data.build.build_dataset`).

The venv: option ``venv=PATH``, else the environment variable ``LPWM_PHYRE_VENV``, else
``~/.cache/lpwm/phyre-py38`` (``$XDG_CACHE_HOME/lpwm/phyre-py38`` when that is set). It is made
only when asked, with ``--opt setup=true``: a Python 3.8 interpreter (option ``python=``, else
``$(pyenv root)/versions/3.8*/bin/python3.8``, ``~/.pyenv/versions/3.8*/bin/python3.8``,
``python3.8`` on PATH) creates the venv and pip installs `PIP_PACKAGES` from the package index.
That install is the only download; generating data downloads nothing (phyre's solution cache is
not used: the worker searches random actions for solving ones).

Episodes follow the reference loader (`PhyreDataset` of the DDLP code, which the paper's PHYRE
experiments use): simulate a solving action with a frame every `stride` = 6 simulator steps
(phyre runs 60 steps per second, so 10 fps, the rate that loader assumes), cut the last `cutoff`
= 30 frames (the 3 s for which a solution must hold, 180 steps), start at `start_idx`, keep at
most `frames` frames and pad a shorter episode with its last kept frame (``done`` True from the
last real frame, ``meta["real_length"]``), and invert the colours (255 - x, the loader's 1 - img;
the background becomes black). Frames are resized from phyre's 256 x 256 with PIL's bicubic
filter before the inversion (the loader resizes the stored 256 x 256 PNGs with PIL's default).

``states`` [T, max_objects, 15] hold phyre's featurized objects (x and y of the centre of mass
divided by the scene size, y up; angle / 2 pi; diameter / scene width; one-hot shape ball, bar,
jar, standing sticks; one-hot colour red, green, blue, purple, gray, black) and ``present``;
absent objects are zero. The placed (user) ball is the last present object. Each episode's meta
holds its task id, template, action (x, y, radius in [0, 1]), the number of random actions tried
and the frames simulated before the cut.
"""
from __future__ import annotations

import glob
import json
import os
import shutil
import subprocess
import sys
import tempfile
import time
from collections import deque
from pathlib import Path
from typing import Optional

import numpy as np

from lpwm.data.build import build_dataset, plan_from_function
from lpwm.data.format import INDEX_FILE, DataError, Episode, as_views
from lpwm.data.generators._sim import check_sizes, public_options, resolve
from lpwm.data.generators.common import split_counts

NAME = "phyre"
PROTOCOL = 1
PREFIX = "@lpwm "
WORKER = Path(__file__).with_name("phyre_worker.py")
PIP_PACKAGES = ["phyre==0.2.2", "numpy<1.24", "pillow"]  # numpy 1.24 removed np.float, which phyre uses
VENV_ENV = "LPWM_PHYRE_VENV"
SIM_FPS = 60            # phyre simulator steps per second
SOLUTION_STEPS = 180    # steps a solution must hold (phyre.simulator.STEPS_FOR_SOLUTION)
FEATURE_FIELDS = ["x", "y", "angle", "diameter", "shape_ball", "shape_bar", "shape_jar",
                  "shape_standing_sticks", "color_red", "color_green", "color_blue", "color_purple",
                  "color_gray", "color_black"]
STATE_FIELDS = FEATURE_FIELDS + ["present"]
TIERS = ("ball", "two_balls")
PROTOCOLS = ("within", "cross")
DEFAULTS = dict(
    setup=False,         # create the Python 3.8 venv with phyre when it is missing (pip download)
    venv="",             # the venv; "" = $LPWM_PHYRE_VENV or ~/.cache/lpwm/phyre-py38
    python="",           # the Python 3.8 that creates the venv (setup); "" = look in pyenv, PATH
    tier="ball",         # phyre action tier: ball | two_balls
    protocol="within",   # within | cross (template): eval setup <tier>_<protocol>_template
    fold=0,              # phyre fold 0-9: its train / dev / test tasks make train / val / test
    templates="",        # template ids to use (e.g. "0,1,2" or "00000,00001"); "" = all 25
    n_tasks=0,           # distinct tasks per split (episodes cycle over them); 0 = one per episode
    max_attempts=5000,   # random actions tried per task before moving to another task
    stride=6,            # simulator steps per frame (60 per second: 6 = 10 fps)
    cutoff=-1,           # frames cut from the end; -1 = the 3 s solution hold (180 // stride)
    start_idx=0,         # first frame kept
    invert=True,         # 255 - x, as the reference loader (1 - img)
    states=True,         # store the featurized objects as states
    max_objects=64,      # object slots of states (the ball tier has at most 62 objects with the ball)
)


class PhyreError(ValueError):
    """A setup or worker problem (a ValueError, so that `lpwm data make` prints it as one line)."""


# --------------------------------------------------------------------------------------------
# The Python 3.8 environment
# --------------------------------------------------------------------------------------------

def default_venv() -> Path:
    """$LPWM_PHYRE_VENV, else $XDG_CACHE_HOME/lpwm/phyre-py38, else ~/.cache/lpwm/phyre-py38."""
    if os.environ.get(VENV_ENV):
        return Path(os.environ[VENV_ENV]).expanduser()
    cache = os.environ.get("XDG_CACHE_HOME") or str(Path.home() / ".cache")
    return Path(cache).expanduser() / "lpwm" / "phyre-py38"


def venv_python(venv: Path) -> Path:
    return venv / "bin" / "python"


def _version_key(path: str) -> tuple:
    name = Path(path).parents[1].name  # .../versions/3.8.18/bin/python3.8
    parts = []
    for p in name.split("."):
        parts.append(int(p) if p.isdigit() else -1)
    return tuple(parts)


def _python_version(python: str) -> Optional[str]:
    """'3.8' for an interpreter that runs, else None."""
    try:
        out = subprocess.run([python, "-c", "import sys; print('%d.%d' % sys.version_info[:2])"],
                             capture_output=True, text=True, timeout=60)
    except (OSError, subprocess.SubprocessError):
        return None
    return out.stdout.strip() if out.returncode == 0 else None


def find_python38(explicit: str = "") -> str:
    """A Python 3.8 interpreter: `explicit`, else pyenv's 3.8.x (newest first), else python3.8 on
    PATH. PhyreError listing where it looked when there is none."""
    if explicit:
        version = _python_version(explicit)
        if version != "3.8":
            raise PhyreError(f"{NAME}: option python={explicit!r} is not a working Python 3.8 interpreter "
                             f"(it reports {version or 'nothing: it does not run'})")
        return explicit
    roots, looked = [], []
    pyenv = shutil.which("pyenv")
    if pyenv:
        try:
            out = subprocess.run([pyenv, "root"], capture_output=True, text=True, timeout=60)
            if out.returncode == 0 and out.stdout.strip():
                roots.append(out.stdout.strip())
        except (OSError, subprocess.SubprocessError):
            pass
    if os.environ.get("PYENV_ROOT"):
        roots.append(os.environ["PYENV_ROOT"])
    roots.append(str(Path.home() / ".pyenv"))
    candidates = []
    for root in dict.fromkeys(roots):
        pattern = os.path.join(root, "versions", "3.8*", "bin", "python3.8")
        looked.append(pattern)
        candidates += sorted(glob.glob(pattern), key=_version_key, reverse=True)
    on_path = shutil.which("python3.8")
    looked.append("python3.8 on PATH")
    if on_path:
        candidates.append(on_path)
    for cand in dict.fromkeys(candidates):
        if _python_version(cand) == "3.8":
            return cand
    found = f" (found {', '.join(candidates)}, none of which runs as 3.8)" if candidates else ""
    raise PhyreError(f"{NAME}: setup needs a Python 3.8 interpreter (phyre's wheels are for Python 3.6-3.8 "
                     f"only) and none was found{found}; looked in: {'; '.join(looked)}. Install one "
                     "(e.g. `pyenv install 3.8`) or name it with --opt python=/path/to/python3.8")


def check_worker(python: Path) -> Optional[dict]:
    """The worker's hello (python, phyre versions) when `python` runs it with phyre, else None."""
    if not python.exists():
        return None
    try:
        out = subprocess.run([str(python), "-I", str(WORKER), "--check"], capture_output=True, text=True,
                             timeout=300)
    except (OSError, subprocess.SubprocessError):
        return None
    for line in out.stdout.splitlines():
        ev = _parse_line(line)
        if ev and ev.get("event") == "hello" and out.returncode == 0:
            return ev
    return None


def _run_logged(cmd: list, log: Path, what: str) -> None:
    """Run a setup command, echoing its output to stderr and into `log`; PhyreError with the last
    lines of its output when it fails."""
    print(f"{NAME}: {what}: {' '.join(cmd)}", file=sys.stderr, flush=True)
    tail: deque = deque(maxlen=25)
    with open(log, "a") as f:
        f.write(f"$ {' '.join(cmd)}\n")
        try:
            proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
        except OSError as e:
            raise PhyreError(f"{NAME}: {what} failed to start ({e})") from None
        for line in proc.stdout:
            f.write(line)
            sys.stderr.write(line)
            tail.append(line.rstrip())
        rc = proc.wait()
    if rc != 0:
        raise PhyreError(f"{NAME}: {what} failed (exit code {rc}; full log {log}):\n  " + "\n  ".join(tail))


def setup_venv(venv: Path, python: str = "") -> dict:
    """Create `venv` with a Python 3.8 and pip install phyre into it, unless it already runs the
    worker with phyre. Returns the worker's hello."""
    hello = check_worker(venv_python(venv))
    if hello:
        return hello
    venv.mkdir(parents=True, exist_ok=True)
    log = venv / "lpwm-setup.log"
    if not venv_python(venv).exists():
        base = find_python38(python)
        _run_logged([base, "-m", "venv", str(venv)], log, f"creating the Python 3.8 venv {venv}")
    _run_logged([str(venv_python(venv)), "-m", "pip", "install", "--disable-pip-version-check", *PIP_PACKAGES],
                log, f"installing phyre into {venv} (a few minutes)")
    hello = check_worker(venv_python(venv))
    if not hello:
        raise PhyreError(f"{NAME}: {venv} was set up but `{venv_python(venv)} -I {WORKER} --check` still "
                         f"cannot import phyre; see {log}")
    return hello


def resolve_venv(opts: dict) -> tuple[Path, dict]:
    """(venv python, worker hello), setting the venv up when opts['setup']; PhyreError saying
    what to do otherwise."""
    venv = Path(opts["venv"]).expanduser() if opts["venv"] else default_venv()
    where = ("option venv" if opts["venv"] else f"${VENV_ENV}" if os.environ.get(VENV_ENV)
             else "the default location")
    if opts["setup"]:
        return venv_python(venv), setup_venv(venv, opts["python"])
    if not venv_python(venv).exists():
        raise PhyreError(f"{NAME}: no Python 3.8 environment with phyre at {venv} ({where}); create it once "
                         "with --opt setup=true (pip installs phyre into a new Python 3.8 venv there), or "
                         f"point --opt venv=PATH / ${VENV_ENV} at an existing one")
    hello = check_worker(venv_python(venv))
    if not hello:
        raise PhyreError(f"{NAME}: {venv_python(venv)} ({where}) cannot run the worker with phyre; repair it "
                         "with --opt setup=true (pip installs phyre into it) or choose another --opt venv=PATH")
    return venv_python(venv), hello


# --------------------------------------------------------------------------------------------
# Options
# --------------------------------------------------------------------------------------------

def _templates(value) -> list[str]:
    """'0,1', '00000', 3, [0, '00001'] -> ['00000', '00001', ...]; ValueError naming the option."""
    if value in ("", None):
        return []
    items = value if isinstance(value, (list, tuple)) else str(value).split(",")
    out = []
    for item in items:
        text = str(item).strip()
        if not text.isdigit() or int(text) > 99999:
            raise ValueError(f"{NAME}: option templates={value!r}: expected template numbers such as 0,1,2 "
                             "or 00000,00001")
        out.append(f"{int(text):05d}")
    return sorted(set(out))


def resolve_options(options: dict) -> dict:
    """The generator options with defaults filled in and values checked."""
    opts = resolve(NAME, options, DEFAULTS)
    if opts["tier"] not in TIERS:
        raise ValueError(f"{NAME}: option tier={opts['tier']!r}: choose one of {', '.join(TIERS)}")
    if opts["protocol"] not in PROTOCOLS:
        raise ValueError(f"{NAME}: option protocol={opts['protocol']!r}: choose one of {', '.join(PROTOCOLS)}")
    opts["eval_setup"] = f"{opts['tier']}_{opts['protocol']}_template"
    opts["template_ids"] = _templates(opts["templates"])
    for key, lo, hi in (("fold", 0, 9), ("n_tasks", 0, None), ("max_attempts", 1, None), ("stride", 1, None),
                        ("start_idx", 0, None), ("max_objects", 1, None), ("cutoff", -1, None)):
        v = opts[key]
        if isinstance(v, bool) or not isinstance(v, int) or v < lo or (hi is not None and v > hi):
            bound = f"in [{lo}, {hi}]" if hi is not None else f">= {lo}"
            raise ValueError(f"{NAME}: option {key}={v!r}: expected an integer {bound}")
    for key in ("setup", "invert", "states"):
        if not isinstance(opts[key], bool):
            raise ValueError(f"{NAME}: option {key}={opts[key]!r}: expected true or false")
    opts["cutoff_frames"] = SOLUTION_STEPS // opts["stride"] if opts["cutoff"] < 0 else opts["cutoff"]
    return opts


# --------------------------------------------------------------------------------------------
# The worker process
# --------------------------------------------------------------------------------------------

def _parse_line(line: str) -> Optional[dict]:
    """A protocol line's event dict, or None for any other line."""
    if not line.startswith(PREFIX):
        return None
    try:
        ev = json.loads(line[len(PREFIX):])
    except json.JSONDecodeError:
        return None
    return ev if isinstance(ev, dict) and isinstance(ev.get("event"), str) else None


class WorkerRun:
    """One worker process: started on the first `episode_file` call, read line by line.

    Progress events update `bar` (a tqdm); `episode_file(i)` blocks until the worker reports
    episode i and returns (path, event). A worker that exits, reports an error or breaks the
    protocol raises PhyreError with its message and the last lines of its output.
    """

    def __init__(self, python: Path, spec: dict, tmp: Path, bar=None):
        self.python, self.spec, self.tmp, self.bar = python, spec, tmp, bar
        self.proc: Optional[subprocess.Popen] = None
        self.events: dict = {}
        self.other: deque = deque(maxlen=20)
        self.hello: Optional[dict] = None
        self.done: Optional[dict] = None
        self.skips: list = []
        self.timing = {"worker_startup_s": 0.0, "episode_s": 0.0, "render_s": 0.0}
        self.stderr_path = tmp / "worker.stderr"

    def start(self) -> None:
        spec_path = self.tmp / "spec.json"
        spec_path.write_text(json.dumps(self.spec))
        cmd = [str(self.python), "-I", str(WORKER), str(spec_path)]
        self._stderr = open(self.stderr_path, "w")
        try:
            self.proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=self._stderr, text=True,
                                         cwd=str(self.tmp))
        except OSError as e:
            raise PhyreError(f"{NAME}: cannot start the worker {' '.join(cmd)} ({e})") from None

    def _fail(self, message: str) -> PhyreError:
        self.close()
        err = (self.stderr_path.read_text(errors="replace").strip().splitlines()[-15:]
               if self.stderr_path.exists() else [])
        extra = list(self.other) + err
        more = ("\n  worker output:\n    " + "\n    ".join(extra)) if extra else ""
        return PhyreError(f"{NAME}: worker {self.python}: {message}{more}")

    def _next_event(self) -> dict:
        while True:
            line = self.proc.stdout.readline()
            if not line:
                rc = self.proc.wait()
                raise self._fail(f"exited (code {rc}) before finishing")
            ev = _parse_line(line.rstrip("\n"))
            if ev is None:
                if line.strip():
                    self.other.append(line.rstrip())
                continue
            return ev

    def _handle(self, ev: dict) -> None:
        kind = ev["event"]
        if kind == "error":
            raise self._fail(str(ev.get("message")))
        if kind == "hello":
            if ev.get("protocol") != PROTOCOL:
                raise self._fail(f"speaks protocol {ev.get('protocol')!r}, this lpwm {PROTOCOL} "
                                 f"(worker file {WORKER})")
            self.hello = ev
        elif kind == "start":
            self.timing["worker_startup_s"] = float(ev.get("seconds") or 0.0)
        elif kind == "search" and self.bar is not None:
            self.bar.set_postfix(task=ev.get("task"), tries=ev.get("attempts"), refresh=True)
        elif kind == "skip":
            self.skips.append({k: ev.get(k) for k in ("episode", "task", "attempts", "next")})
            if self.bar is not None:
                self.bar.write(f"{NAME}: no solving action for task {ev.get('task')} in {ev.get('attempts')} tries; "
                               f"episode {ev.get('episode')} moves to task {ev.get('next')}")
        elif kind == "episode":
            if not isinstance(ev.get("episode"), int) or not isinstance(ev.get("file"), str):
                raise self._fail(f"malformed episode line {ev!r}")
            self.events[ev["episode"]] = ev
            self.timing["episode_s"] += float(ev.get("seconds") or 0.0)
            self.timing["render_s"] += float(ev.get("render_seconds") or 0.0)
            if self.bar is not None:
                self.bar.set_postfix(task=ev.get("task"), tries=ev.get("attempts"), refresh=False)
                self.bar.update(1)
        elif kind == "done":
            self.done = ev

    def episode_file(self, i: int) -> tuple[Path, dict]:
        if self.proc is None:
            self.start()
        while i not in self.events:
            if self.done is not None:
                raise self._fail(f"finished without episode {i}")
            self._handle(self._next_event())
        ev = self.events.pop(i)
        path = self.tmp / Path(ev["file"]).name
        if not path.is_file():
            raise self._fail(f"reported episode {i} as {path}, which does not exist")
        return path, ev

    def finish(self) -> dict:
        """Wait for the `done` line and a zero exit code."""
        while self.done is None:
            self._handle(self._next_event())
        rc = self.proc.wait()
        if rc != 0:
            raise self._fail(f"exited with code {rc} after its last episode")
        self.close()
        return self.done

    def close(self) -> None:
        if self.proc is not None and self.proc.poll() is None:
            self.proc.terminate()
            try:
                self.proc.wait(10)
            except subprocess.TimeoutExpired:
                self.proc.kill()
                self.proc.wait()
        if getattr(self, "_stderr", None) is not None and not self._stderr.closed:
            self._stderr.close()


# --------------------------------------------------------------------------------------------
# Episodes
# --------------------------------------------------------------------------------------------

def episode_from_file(path: Path, ev: dict, ep_len: int, opts: dict) -> Episode:
    """A worker's episode file -> an lpwm Episode with the reference loader's cut, pad and
    inversion (see the module docstring)."""
    from lpwm.data.readers.common import pad_to

    try:
        with np.load(path, allow_pickle=False) as z:
            frames = z["frames"]
            feats = z["features"] if "features" in z.files else None
            task = str(z["task"])
            action = [float(a) for a in np.asarray(z["action"]).ravel()]
            attempts = int(z["attempts"])
    except (OSError, KeyError, ValueError) as e:
        raise DataError(f"{path}: unreadable worker episode file ({type(e).__name__}: {e})") from None
    if frames.dtype != np.uint8 or frames.ndim != 4 or frames.shape[-1] != 3:
        raise DataError(f"{path}: frames: expected uint8 [T, H, W, 3], got {frames.dtype} {list(frames.shape)}")
    total = int(frames.shape[0])
    start, cutoff = opts["start_idx"], opts["cutoff_frames"]
    end = max(total - cutoff, 0)
    kept = frames[start:end][:ep_len]
    if len(kept) == 0:
        raise DataError(f"{path}: task {task}: {total} frames simulated, none left after start_idx={start} "
                        f"and cutting the last {cutoff} (options start_idx, cutoff, stride)")
    if opts["invert"]:
        kept = 255 - kept
    states = None
    if opts["states"]:
        if feats is None or feats.ndim != 3 or feats.shape[0] != total or feats.shape[2] != len(FEATURE_FIELDS):
            raise DataError(f"{path}: features: expected [{total}, N, {len(FEATURE_FIELDS)}], got "
                            f"{None if feats is None else list(feats.shape)}")
        n_obj = int(feats.shape[1])
        if n_obj > opts["max_objects"]:
            raise DataError(f"{path}: task {task} has {n_obj} objects, more than max_objects={opts['max_objects']} "
                            "(raise the option)")
        f = feats[start:end][:ep_len]
        states = np.zeros((len(f), opts["max_objects"], len(STATE_FIELDS)), dtype=np.float32)
        states[:, :n_obj, :-1] = f
        states[:, :n_obj, -1] = 1.0
    meta = {"name": f"{task}#{ev.get('episode')}", "task": task, "template": task.split(":")[0],
            "action": action, "attempts": attempts, "frames_simulated": total}
    if opts["states"]:
        meta["state_fields"] = STATE_FIELDS
    ep = Episode(frames=as_views(np.ascontiguousarray(kept)), states=states, meta=meta)
    return pad_to(ep, ep_len)


def generate(out_dir, episodes, frames, image_size=64, seed=0, split_fracs=(0.8, 0.1, 0.1),
             overwrite=False, **options):
    """Write a dataset of real PHYRE episodes to `out_dir` (train/val/test); returns a summary.

    `frames` is the stored episode length (the reference loader's ep_len). Options (defaults in
    `DEFAULTS`): setup, venv, python, tier, protocol, fold, templates, n_tasks, max_attempts,
    stride, cutoff, start_idx, invert, states, max_objects. Raises PhyreError (a ValueError) when
    the Python 3.8 environment is missing or the worker fails.
    """
    check_sizes(NAME, frames, image_size)
    opts = resolve_options(options)
    counts = split_counts(int(episodes), split_fracs)
    out = Path(out_dir)
    if (out / INDEX_FILE).exists() and not overwrite:
        raise FileExistsError(f"{out}: a dataset already exists here; pass --overwrite (overwrite=True) to replace it")
    t_setup = time.perf_counter()
    python, hello = resolve_venv(opts)
    setup_s = time.perf_counter() - t_setup

    from lpwm.progress import progress_bar

    ep_len = int(frames)
    t0 = time.perf_counter()
    with tempfile.TemporaryDirectory(prefix="lpwm-phyre-") as tmp:
        spec = {"protocol": PROTOCOL, "out_dir": tmp, "eval_setup": opts["eval_setup"], "fold": opts["fold"],
                "templates": opts["template_ids"], "counts": [[s, n] for s, n in counts.items()],
                "n_tasks": opts["n_tasks"], "seed": int(seed), "stride": opts["stride"],
                "image_size": int(image_size), "max_attempts": opts["max_attempts"], "states": opts["states"],
                "cache_dir": str(python.parent.parent / "lpwm-cache")}
        with progress_bar(total=sum(counts.values()), desc=NAME, unit="ep") as bar:
            worker = WorkerRun(python, spec, Path(tmp), bar)
            simulated = [0]
            last = sum(counts.values()) - 1
            done: dict = {}

            def make(i: int) -> Episode:
                path, ev = worker.episode_file(i)
                ep = episode_from_file(path, ev, ep_len, opts)
                path.unlink()
                simulated[0] += ep.meta["frames_simulated"]
                ep.meta.update(generator=NAME, index=i)
                if i == last:  # the worker must also end well, or nothing is kept
                    done.update(worker.finish())
                return ep

            meta = {"generator": NAME, "seed": int(seed), "frames": ep_len, "image_size": int(image_size),
                    "options": public_options({k: v for k, v in opts.items() if k not in ("setup", "venv", "python")},
                                              DEFAULTS),
                    "eval_setup": opts["eval_setup"], "fps": SIM_FPS / opts["stride"],
                    "pipeline": {"ep_len": ep_len, "cutoff": opts["cutoff_frames"], "start_idx": opts["start_idx"],
                                 "inverted": opts["invert"], "resize": "PIL bicubic from 256x256, before inverting",
                                 "pad": "last kept frame, done=True from the last real frame",
                                 "reference": "DDLP PhyreDataset: paths[start_idx:-cutoff][:ep_len], padded, 1 - img"},
                    "state_fields": STATE_FIELDS if opts["states"] else None,
                    "phyre": hello.get("phyre"), "python": hello.get("python"),
                    "search": "uniform random actions until one solves the task (no solution cache)"}
            try:
                rep = build_dataset(out, plan_from_function(counts, make), overwrite=overwrite, meta=meta,
                                    desc=NAME, progress=False)
            finally:
                worker.close()
    seconds = time.perf_counter() - t0
    attempts = int(done.get("attempts", 0))
    return {"out_dir": str(out), "splits": rep.splits, "episodes": rep.splits, "frames": rep.frames,
            "simulated_frames": simulated[0], "seconds": seconds, "frames_per_s": rep.frames / max(seconds, 1e-9),
            "setup_seconds": setup_s, "attempts": attempts,
            "worker_seconds": {k: round(v, 3) for k, v in worker.timing.items()}, "skipped_tasks": worker.skips,
            "phyre": hello.get("phyre"), "python": hello.get("python")}
