"""The PHYRE side of the `phyre` generator: run by a Python 3.8 interpreter that has `phyre`.

This file is executed as a script (``python3.8 -I phyre_worker.py SPEC.json``) by
`lpwm.data.generators.phyre_real`, never imported by lpwm. It therefore imports neither torch
nor lpwm, only the standard library, numpy, PIL and phyre, and keeps to Python 3.8 syntax.

    python3.8 -I phyre_worker.py --check       print a hello line (versions) and exit
    python3.8 -I phyre_worker.py SPEC.json     make the episodes SPEC.json asks for

SPEC.json (written by the parent): ``protocol`` (1), ``out_dir`` (where the episode files go),
``eval_setup`` (e.g. "ball_within_template"), ``fold``, ``templates`` (list of 5-digit template
ids; empty = all), ``counts`` ([[split, n], ...] in order; split is train, val or test, drawn from
the fold's train, dev and test task lists), ``n_tasks`` (distinct tasks per split; 0 = one task
per episode), ``seed``, ``stride``, ``image_size``, ``max_attempts``, ``states`` (bool), and
optionally ``cache_dir`` (a folder where the fold's task lists are kept between runs).

For each episode the worker draws uniform random actions in [0, 1]^d (d = 3 for the ball tier)
for its task until one solves it (a simulation without images), simulates that action again with
images every ``stride`` steps (and the featurized objects), renders each observation to RGB with
phyre's palette, resizes it to ``image_size`` (PIL, bicubic) and writes
``out_dir/ep_<index>.npz`` (uncompressed): ``frames`` uint8 [T, S, S, 3], ``features`` float32
[T, N, 14] (phyre's featurized objects; absent when states is false), ``task`` (str),
``action`` float32 [d], ``attempts`` (int). When a task is not solved within max_attempts, the
episode moves to another task of the same split (same template first). Nothing is downloaded:
phyre's solution cache is never used.

Protocol: every line meant for the parent is ``@lpwm `` followed by one JSON object with an
``event`` field; other stdout lines are ignored by the parent. Events, in order:
``hello`` (protocol, python, phyre), ``start`` (total, tasks per split, action_dim, seconds
since the worker started),
``search`` (episode, task, attempts; every 250 attempts of a long search),
``skip`` (episode, task, attempts, next: a task given up for another),
``episode`` (episode, split, file, task, attempts, frames, seconds, render_seconds) once the
file is complete,
``done`` (episodes, attempts, seconds); or ``error`` (message) and a non-zero exit code.
"""
import json
import os
import platform
import sys
import time
import traceback

T_IMPORT = time.time()
PROTOCOL = 1
PREFIX = "@lpwm "
SEARCH_STRIDE = 100000  # simulator steps between frames while searching: no frames are kept
REPORT_EVERY = 250      # attempts between two `search` lines


class WorkerError(Exception):
    """A problem to report to the parent as an `error` line (exit code 1)."""


def emit(event, **fields):
    fields["event"] = event
    sys.stdout.write(PREFIX + json.dumps(fields) + "\n")
    sys.stdout.flush()


def import_phyre():
    try:
        import phyre
    except ImportError as e:
        raise WorkerError(f"cannot import phyre with {sys.executable} ({type(e).__name__}: {e})") from e
    return phyre


def phyre_version(phyre):
    try:
        from importlib import metadata
        return metadata.version("phyre")
    except Exception:
        return str(getattr(phyre, "__version__", "unknown"))


def hello(phyre):
    emit("hello", protocol=PROTOCOL, python=platform.python_version(), phyre=phyre_version(phyre),
         executable=sys.executable)


def ordered_tasks(task_ids, templates, rng):
    """The tasks of one split, filtered to `templates` and interleaved across templates in a
    random order (template A's first task, template B's first, ..., then the second ones)."""
    by_template = {}
    for task in task_ids:
        tpl = task.split(":")[0]
        if templates and tpl not in templates:
            continue
        by_template.setdefault(tpl, []).append(task)
    names = sorted(by_template)
    names = [names[k] for k in rng.permutation(len(names))]
    lists = []
    for name in names:
        tasks = sorted(by_template[name])
        lists.append([tasks[k] for k in rng.permutation(len(tasks))])
    out = []
    for depth in range(max((len(x) for x in lists), default=0)):
        out.extend(x[depth] for x in lists if depth < len(x))
    return out


def fold_tasks(phyre, eval_setup, fold, cache_dir):
    """phyre.get_fold(eval_setup, fold) (train, dev, test task ids), kept as JSON in cache_dir
    when one is given: phyre computes a fold in about 10 s, reading it back takes milliseconds."""
    path = None
    if cache_dir:
        path = os.path.join(cache_dir, f"fold_{eval_setup}_{fold}_phyre-{phyre_version(phyre)}.json")
        try:
            with open(path) as f:
                lists = json.load(f)
            if isinstance(lists, list) and len(lists) == 3:
                return tuple(tuple(x) for x in lists)
        except (OSError, ValueError):
            pass
    lists = phyre.get_fold(eval_setup, fold)
    if path:
        try:
            os.makedirs(cache_dir, exist_ok=True)
            tmp = f"{path}.{os.getpid()}.tmp"
            with open(tmp, "w") as f:
                json.dump([list(x) for x in lists], f)
            os.replace(tmp, path)
        except OSError:
            pass  # a cache that cannot be written only costs time
    return lists


class Resizer:
    """RGB uint8 [H, W, 3] -> [S, S, 3] with PIL's bicubic filter (as the reference loader's
    Image.resize); identity when the size already matches."""

    def __init__(self, size):
        try:
            from PIL import Image
        except ImportError as e:
            raise WorkerError(f"PIL (pillow) is not importable by {sys.executable} ({e}); install it "
                              f"into that environment: {sys.executable} -m pip install pillow") from e
        self.image = Image
        self.filter = getattr(Image, "Resampling", Image).BICUBIC
        self.size = int(size)

    def __call__(self, rgb):
        import numpy as np

        if rgb.shape[0] == self.size and rgb.shape[1] == self.size:
            return rgb
        img = self.image.fromarray(np.ascontiguousarray(rgb))
        return np.asarray(img.resize((self.size, self.size), self.filter), dtype=np.uint8)


class Simulators:
    """One phyre ActionSimulator per split for its chosen tasks, plus one per fallback task."""

    def __init__(self, phyre, tier):
        self.phyre = phyre
        self.tier = tier
        self.where = {}

    def add(self, tasks):
        tasks = [t for t in tasks if t not in self.where]
        if tasks:
            sim = self.phyre.initialize_simulator(tasks, self.tier)
            for k, task in enumerate(tasks):
                self.where[task] = (sim, k)

    def get(self, task):
        if task not in self.where:
            self.add([task])
        return self.where[task]


def search(sims, task, rng, max_attempts, episode):
    """Random actions until one solves `task`: (action, attempts), or (None, attempts)."""
    sim, idx = sims.get(task)
    dim = sim.action_space_dim
    for attempt in range(1, max_attempts + 1):
        action = rng.random(dim)
        res = sim.simulate_action(idx, action, need_images=False, stride=SEARCH_STRIDE)
        if res.status.is_solved():
            return action, attempt
        if attempt % REPORT_EVERY == 0:
            emit("search", episode=episode, task=task, attempts=attempt)
    return None, max_attempts


def next_task(fallbacks, task):
    """Take the next fallback task, one of `task`'s template when there is one."""
    tpl = task.split(":")[0]
    for k, cand in enumerate(fallbacks):
        if cand.split(":")[0] == tpl:
            return fallbacks.pop(k)
    return fallbacks.pop(0) if fallbacks else None


def render(phyre, sim, idx, action, stride, resize, states):
    """Simulate a solving action with frames: (frames uint8 [T, S, S, 3], features or None), or
    None when this run does not solve the task."""
    import numpy as np

    res = sim.simulate_action(idx, action, need_images=True, need_featurized_objects=bool(states),
                              stride=stride)
    if not res.status.is_solved():
        return None
    # observations_to_float_rgb is observations_to_uint8_rgb / 255; the uint8 one is used
    # directly (same pixels, no float round trip, and it works with any numpy version)
    frames = np.stack([resize(phyre.observations_to_uint8_rgb(obs)) for obs in res.images])
    feats = None
    if states:
        feats = np.asarray(res.featurized_objects.features, dtype=np.float32)
    return frames, feats


def run(spec):
    import numpy as np

    phyre = import_phyre()
    hello(phyre)
    if int(spec.get("protocol", -1)) != PROTOCOL:
        raise WorkerError("spec protocol {} but this worker speaks {}".format(spec.get("protocol"), PROTOCOL))
    eval_setup = spec["eval_setup"]
    if eval_setup not in phyre.MAIN_EVAL_SETUPS:
        raise WorkerError("eval setup {!r} is not one of phyre's: {}".format(
            eval_setup, ", ".join(phyre.MAIN_EVAL_SETUPS)))
    tier = phyre.eval_setup_to_action_tier(eval_setup)
    train, dev, test = fold_tasks(phyre, eval_setup, int(spec["fold"]), spec.get("cache_dir"))
    lists = {"train": train, "val": dev, "test": test}
    counts = [(str(s), int(n)) for s, n in spec["counts"]]
    templates = set(spec.get("templates") or [])
    total = sum(n for _, n in counts)
    seed = int(spec["seed"])
    order_rng = np.random.default_rng(np.random.SeedSequence(seed, spawn_key=(2 ** 31,)))
    ep_rngs = [np.random.default_rng(s) for s in np.random.SeedSequence(seed).spawn(total)]

    plan = []
    for split, n in counts:
        if split not in lists:
            raise WorkerError(f"unknown split {split!r} (expected train, val or test)")
        order = ordered_tasks(lists[split], templates, order_rng)
        if not order:
            raise WorkerError("the {} tasks of {} fold {} ({}) include none of templates {}".format(
                split, eval_setup, spec["fold"], "dev" if split == "val" else split, sorted(templates)))
        k = n if int(spec["n_tasks"]) <= 0 else min(n, int(spec["n_tasks"]))
        plan.append((split, n, order[:k], order[k:]))

    sims = Simulators(phyre, tier)
    for _, _, chosen, _ in plan:
        sims.add(chosen)
    emit("start", total=total, action_dim=int(sims.get(plan[0][2][0])[0].action_space_dim),
         tasks={split: list(chosen) for split, _, chosen, _ in plan}, tier=tier,
         seconds=round(time.time() - T_IMPORT, 3))

    resize = Resizer(spec["image_size"])
    stride = int(spec["stride"])
    max_attempts = int(spec["max_attempts"])
    out_dir = spec["out_dir"]
    t_start = time.time()
    index = 0
    all_attempts = 0
    for split, n, chosen, fallbacks in plan:
        for j in range(n):
            t0 = time.time()
            slot = j % len(chosen)
            rng = ep_rngs[index]
            attempts = 0
            result = None
            render_s = 0.0
            while result is None:
                task = chosen[slot]
                action, used = search(sims, task, rng, max_attempts, index)
                attempts += used
                if action is not None:
                    sim, idx = sims.get(task)
                    t1 = time.time()
                    result = render(phyre, sim, idx, action, stride, resize, spec.get("states", True))
                    render_s += time.time() - t1
                    if result is not None:
                        break
                    continue  # not solved when simulated again: keep searching the same task
                repl = next_task(fallbacks, task)
                emit("skip", episode=index, task=task, attempts=used, next=repl)
                if repl is None:
                    raise WorkerError(f"no random action solved task {task} in {max_attempts} attempts "
                                      f"(max_attempts) and no other {split} task is left (templates, "
                                      "n_tasks)")
                chosen[slot] = repl
            frames, feats = result
            name = f"ep_{index:06d}.npz"
            arrays = {"frames": frames, "task": np.array(task), "action": np.asarray(action, dtype=np.float32),
                      "attempts": np.array(attempts)}
            if feats is not None:
                arrays["features"] = feats
            tmp = os.path.join(out_dir, name + ".part")
            with open(tmp, "wb") as f:
                np.savez(f, **arrays)
            os.replace(tmp, os.path.join(out_dir, name))
            all_attempts += attempts
            emit("episode", episode=index, split=split, file=name, task=task, attempts=attempts,
                 frames=int(frames.shape[0]), seconds=round(time.time() - t0, 4), render_seconds=round(render_s, 4))
            index += 1
    emit("done", episodes=index, attempts=all_attempts, seconds=round(time.time() - t_start, 3))


def main(argv):
    try:
        if len(argv) == 2 and argv[1] == "--check":
            hello(import_phyre())
            return 0
        if len(argv) != 2:
            raise WorkerError(f"usage: {argv[0]} SPEC.json | --check")
        with open(argv[1]) as f:
            spec = json.load(f)
        run(spec)
        return 0
    except WorkerError as e:
        emit("error", message=str(e))
        return 1
    except Exception as e:
        traceback.print_exc()
        emit("error", message=f"{type(e).__name__}: {e}")
        return 1


if __name__ == "__main__":
    sys.exit(main(sys.argv))
