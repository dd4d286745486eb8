"""The `phyre` generator: parent <-> worker protocol, venv setup and errors, the worker itself.

Runs without phyre: a fake interpreter script (written here) stands in for the Python 3.8 venv's
python. It either plays the worker (protocol tests: good runs, crashes, errors, missing files) or
runs the real phyre_worker.py against a small fake `phyre` module (the worker's own logic). The
test marked slow uses the real Python 3.8 venv with phyre and skips when there is none.
"""
from __future__ import annotations

import json
import stat
import sys
import textwrap
from pathlib import Path

import numpy as np
import pytest

from lpwm.cli import main
from lpwm.data.format import DataError, load_episode, read_index, validate_dataset
from lpwm.data.generators import phyre_real
from lpwm.data.generators.phyre_real import PhyreError

# A stand-in for VENV/bin/python. argv: -I WORKER (--check | SPEC) | -m pip install ...
# Behaviour from $FAKE_MODE: ok | crash | error | missing | noise-only | bad-protocol | bad-exit.
FAKE_WORKER = r'''
import json, os, sys
import numpy as np

PREFIX = "@lpwm "
LOG = os.environ.get("FAKE_LOG")

def log(entry):
    if LOG:
        with open(LOG, "a") as f:
            f.write(json.dumps(entry) + "\n")

def emit(event, **kw):
    kw["event"] = event
    print(PREFIX + json.dumps(kw), flush=True)

args = sys.argv[1:]
log({"argv": args})
if args[:3] == ["-m", "pip", "install"]:
    print("Successfully installed phyre (fake)")
    open(os.path.join(os.path.dirname(os.path.abspath(__file__)), "..", "phyre-installed"), "w").close()
    sys.exit(0)
assert args[0] == "-I" and args[1].endswith("phyre_worker.py"), args
mode = os.environ.get("FAKE_MODE", "ok")
needs_install = os.path.exists(os.path.join(os.path.dirname(os.path.abspath(__file__)), "..", "needs-install"))
installed = os.path.exists(os.path.join(os.path.dirname(os.path.abspath(__file__)), "..", "phyre-installed"))
if needs_install and not installed:
    emit("error", message="cannot import phyre (fake)")
    sys.exit(1)
if args[2] == "--check":
    emit("hello", protocol=1, python="3.8.99", phyre="0.0-fake", executable=sys.executable)
    sys.exit(0)
spec = json.load(open(args[2]))
log({"spec": spec})
print("some line phyre prints that is not protocol", flush=True)
emit("hello", protocol=2 if mode == "bad-protocol" else 1, python="3.8.99", phyre="0.0-fake")
total = sum(n for _, n in spec["counts"])
emit("start", total=total, action_dim=3, tasks={}, tier="ball", seconds=0.1)
if mode == "noise-only":
    sys.exit(0)
S = spec["image_size"]
i = 0
for split, n in spec["counts"]:
    for j in range(n):
        if mode == "crash" and i == 1:
            sys.stderr.write("Traceback: boom in the simulator\n")
            sys.exit(3)
        if mode == "error" and i == 1:
            emit("error", message="no random action solved task 00001:002")
            sys.exit(1)
        emit("search", episode=i, task="00000:%03d" % i, attempts=250)
        T = 40 + 5 * i  # frames simulated
        frames = np.zeros((T, S, S, 3), np.uint8)
        frames[:] = np.arange(T, dtype=np.uint8)[:, None, None, None]  # frame t holds the value t
        feats = np.zeros((T, 3, 14), np.float32)
        feats[:, :, 0] = np.arange(T)[:, None]
        name = "ep_%06d.npz" % i
        if mode != "missing":
            np.savez(os.path.join(spec["out_dir"], name), frames=frames, features=feats,
                     task=np.array("00000:%03d" % i), action=np.array([0.1, 0.2, 0.3], np.float32),
                     attempts=np.array(7 + i))
        emit("episode", episode=i, split=split, file=name, task="00000:%03d" % i, attempts=7 + i,
             frames=T, seconds=0.01, render_seconds=0.005)
        i += 1
emit("done", episodes=i, attempts=0, seconds=0.1)
sys.exit(2 if mode == "bad-exit" else 0)
'''

# A stand-in for a base Python 3.8 (setup): answers the version probe and `-m venv DIR`.
FAKE_BASE = r'''
import os, shutil, sys
args = sys.argv[1:]
if args[:1] == ["-c"]:
    print("3.8")
    sys.exit(0)
assert args[:2] == ["-m", "venv"], args
venv = args[2]
os.makedirs(os.path.join(venv, "bin"), exist_ok=True)
shutil.copy(os.environ["FAKE_WORKER_SRC"], os.path.join(venv, "bin", "python"))
os.chmod(os.path.join(venv, "bin", "python"), 0o755)
open(os.path.join(venv, "needs-install"), "w").close()
'''

# A fake `phyre` package for the real worker: 3 templates; template 00002's tasks are never solved.
FAKE_PHYRE = r'''
import numpy as np

MAIN_EVAL_SETUPS = ("ball_within_template", "ball_cross_template")
CALLS = {"init": []}

def eval_setup_to_action_tier(setup):
    return setup.split("_")[0]

def get_fold(setup, fold):
    tasks = ["%05d:%03d" % (t, k) for k in range(10) for t in range(3)]  # every split has every template
    return tasks[:18], tasks[18:24], tasks[24:]

class _Status:
    def __init__(self, solved):
        self.solved = solved
    def is_solved(self):
        return self.solved

class _Objects:
    def __init__(self, features):
        self.features = features

class _Result:
    def __init__(self, solved, images, features):
        self.status = _Status(solved)
        self.images = images
        self.featurized_objects = _Objects(features) if features is not None else None

class _Sim:
    action_space_dim = 3
    def __init__(self, tasks):
        self.tasks = list(tasks)
    def simulate_action(self, idx, action, need_images=True, need_featurized_objects=False, stride=60):
        task = self.tasks[idx]
        solved = action[0] < 0.3 and not task.startswith("00002")
        steps = 300 + int(100 * action[1])
        n = len(range(0, steps, stride))
        images = None
        if need_images:
            images = np.zeros((n, 256, 256), np.uint8)
            for t in range(n):
                images[t, 10 + t % 200, :] = 1 + int(task[-1]) % 6
        feats = np.zeros((n, 4, 14), np.float32) if need_featurized_objects else None
        if feats is not None:
            feats[:, :, 0] = np.arange(n)[:, None] / n
        return _Result(solved, images, feats)

def initialize_simulator(tasks, tier):
    CALLS["init"].append(list(tasks))
    return _Sim(tasks)

PALETTE = np.array([[255, 255, 255], [243, 79, 70], [107, 206, 187], [24, 119, 242], [75, 74, 164],
                    [185, 202, 210], [0, 0, 0], [252, 223, 227]], np.uint8)

def observations_to_uint8_rgb(scene):
    return PALETTE[scene][::-1]
'''

# Runs the real worker with the fake phyre under this Python; fails if the worker imports torch/lpwm.
FAKE_RUNNER = r'''
import os, runpy, sys
args = sys.argv[1:]
assert args[0] == "-I", args
sys.path.insert(0, os.environ["FAKE_PHYRE_DIR"])
sys.argv = args[1:]
try:
    runpy.run_path(args[1], run_name="__main__")
except SystemExit as e:
    code = e.code
else:
    code = 0
bad = [m for m in ("torch", "lpwm") if m in sys.modules]
if bad:
    sys.stderr.write("worker imported %s\n" % bad)
    sys.exit(9)
sys.exit(code)
'''


def _script(path: Path, body: str) -> Path:
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(f"#!{sys.executable}\n" + textwrap.dedent(body))
    path.chmod(path.stat().st_mode | stat.S_IXUSR | stat.S_IXGRP | stat.S_IXOTH)
    return path


@pytest.fixture
def fake_venv(tmp_path, monkeypatch):
    venv = tmp_path / "venv"
    _script(venv / "bin" / "python", FAKE_WORKER)
    monkeypatch.setenv("FAKE_LOG", str(tmp_path / "calls.jsonl"))
    monkeypatch.delenv("FAKE_MODE", raising=False)
    return venv


def _calls(tmp_path) -> list[dict]:
    p = tmp_path / "calls.jsonl"
    return [json.loads(x) for x in p.read_text().splitlines()] if p.exists() else []


def test_protocol_cut_pad_invert_states(tmp_path, fake_venv, capsys):
    out = tmp_path / "data"
    rep = phyre_real.generate(out, episodes=6, frames=15, image_size=16, seed=3, venv=str(fake_venv),
                              templates="2,0", n_tasks=2)
    assert rep["splits"] == {"train": 4, "val": 1, "test": 1} and rep["frames"] == 6 * 15
    assert rep["attempts"] == 0 and rep["python"] == "3.8.99"
    assert rep["simulated_frames"] == sum(40 + 5 * i for i in range(6))
    spec = next(c["spec"] for c in _calls(tmp_path) if "spec" in c)
    assert spec["counts"] == [["train", 4], ["val", 1], ["test", 1]]
    assert spec["eval_setup"] == "ball_within_template" and spec["templates"] == ["00000", "00002"]
    assert (spec["stride"], spec["image_size"], spec["n_tasks"], spec["seed"]) == (6, 16, 2, 3)
    assert not Path(spec["out_dir"]).exists()  # the temporary folder is removed
    assert validate_dataset(out).ok
    index = read_index(out)
    assert index["meta"]["pipeline"]["cutoff"] == 30 and index["meta"]["fps"] == 10.0
    assert index["meta"]["options"]["templates"] == "2,0" and "venv" not in index["meta"]["options"]
    ep = load_episode(out / "train" / "ep_000000.npz")  # 40 simulated: 10 left after the cut, padded to 15
    assert ep.frames.shape == (15, 1, 16, 16, 3)
    assert ep.frames[:, 0, 0, 0, 0].tolist() == [255 - t for t in range(10)] + [255 - 9] * 5
    assert ep.done.tolist() == [False] * 9 + [True] * 6 and ep.meta["real_length"] == 10
    assert ep.meta["task"] == "00000:000" and ep.meta["action"] == pytest.approx([0.1, 0.2, 0.3])
    assert ep.meta["attempts"] == 7 and ep.meta["frames_simulated"] == 40
    assert ep.states.shape == (15, 64, 15) and ep.states[:, :3, -1].all() and not ep.states[:, 3:].any()
    assert ep.states[:10, 0, 0].tolist() == list(range(10)) and ep.states[14, 0, 0] == 9
    last = load_episode(out / "test" / "ep_000000.npz")  # 65 simulated: 35 left, first 15 kept
    assert last.meta["real_length"] == 15 and not last.done[:-1].any()
    err = capsys.readouterr().err
    assert "6/6" in err and "phyre" in err  # the progress bar


def test_cutting_everything_is_a_clear_error(tmp_path, fake_venv):
    # stride 3: the 3 s solution hold is 60 frames, more than the 40 the fake simulates
    with pytest.raises(DataError, match="none left after start_idx=0 and cutting the last 60"):
        phyre_real.generate(tmp_path / "d", episodes=1, frames=12, image_size=8, split_fracs=(1, 0, 0),
                            venv=str(fake_venv), stride=3)
    spec = next(c["spec"] for c in _calls(tmp_path) if "spec" in c)
    assert spec["stride"] == 3
    assert not (tmp_path / "d" / "index.json").exists()


def test_explicit_cutoff_start_and_no_invert(tmp_path, fake_venv):
    out = tmp_path / "data"
    phyre_real.generate(out, episodes=1, frames=50, image_size=8, split_fracs=(1, 0, 0), venv=str(fake_venv),
                        cutoff=0, start_idx=5, invert=False, states=False)
    ep = load_episode(out / "train" / "ep_000000.npz")  # 40 simulated, frames 5..39, padded to 50
    assert ep.frames[:, 0, 0, 0, 0].tolist() == list(range(5, 40)) + [39] * 15
    assert ep.states is None and ep.meta["real_length"] == 35
    assert read_index(out)["meta"]["pipeline"]["inverted"] is False


@pytest.mark.parametrize("mode, message", [
    ("crash", r"exited \(code 3\) before finishing(.|\n)*boom in the simulator"),
    ("error", "no random action solved task 00001:002"),
    ("missing", "does not exist"),
    ("noise-only", r"exited \(code 0\) before finishing(.|\n)*not protocol"),
    ("bad-protocol", "speaks protocol 2"),
    ("bad-exit", "exited with code 2 after its last episode"),
])
def test_worker_failures_are_clear_and_leave_nothing(tmp_path, fake_venv, monkeypatch, mode, message):
    monkeypatch.setenv("FAKE_MODE", mode)
    out = tmp_path / "data"
    with pytest.raises(PhyreError, match=message):
        phyre_real.generate(out, episodes=4, frames=8, image_size=8, venv=str(fake_venv))
    assert not (out / "index.json").exists() and not list(out.glob("*/ep_*.npz"))


def test_missing_venv_tells_to_pass_setup(tmp_path, monkeypatch, capsys):
    monkeypatch.setenv("LPWM_PHYRE_VENV", str(tmp_path / "nothing-here"))
    with pytest.raises(PhyreError, match=r"no Python 3.8 environment with phyre at .*nothing-here.*--opt setup=true"):
        phyre_real.generate(tmp_path / "d", episodes=2, frames=8)
    assert main(["data", "make", "phyre", "--out", str(tmp_path / "d"), "--episodes", "2", "--frames", "8",
                 "--opt", f"venv={tmp_path / 'other'}"]) == 2
    err = capsys.readouterr().err
    assert "lpwm data make: error: phyre: no Python 3.8 environment" in err and "option venv" in err
    assert "--opt setup=true" in err


def test_broken_venv_is_reported(tmp_path, monkeypatch, fake_venv):
    (fake_venv / "needs-install").touch()  # the fake python cannot import phyre until pip install ran
    with pytest.raises(PhyreError, match="cannot run the worker with phyre; repair it with --opt setup=true"):
        phyre_real.generate(tmp_path / "d", episodes=2, frames=8, venv=str(fake_venv))


def test_setup_without_python38_names_what_is_missing(tmp_path, monkeypatch):
    empty = tmp_path / "empty-bin"
    empty.mkdir()
    monkeypatch.setenv("PATH", str(empty))
    monkeypatch.setenv("HOME", str(tmp_path / "home"))
    monkeypatch.delenv("PYENV_ROOT", raising=False)
    with pytest.raises(PhyreError, match=r"needs a Python 3.8 interpreter(.|\n)*versions/3.8\*(.|\n)*python3.8 on PATH"
                                         r"(.|\n)*--opt python="):
        phyre_real.generate(tmp_path / "d", episodes=2, frames=8, setup=True, venv=str(tmp_path / "v"))
    with pytest.raises(PhyreError, match="option python=.* is not a working Python 3.8"):
        phyre_real.find_python38(str(tmp_path / "no-such-python"))


def test_setup_creates_the_venv_once(tmp_path, monkeypatch):
    worker_src = _script(tmp_path / "src" / "fake_worker.py", FAKE_WORKER)
    base = _script(tmp_path / "py38" / "python3.8", FAKE_BASE)
    monkeypatch.setenv("FAKE_WORKER_SRC", str(worker_src))
    monkeypatch.setenv("FAKE_LOG", str(tmp_path / "calls.jsonl"))
    monkeypatch.setenv("XDG_CACHE_HOME", str(tmp_path / "cache"))
    monkeypatch.delenv("LPWM_PHYRE_VENV", raising=False)
    venv = tmp_path / "cache" / "lpwm" / "phyre-py38"
    assert phyre_real.default_venv() == venv
    rep = phyre_real.generate(tmp_path / "d", episodes=2, frames=8, image_size=8, setup=True, python=str(base))
    assert rep["splits"] == {"train": 2} and (venv / "phyre-installed").exists()
    pip = [c["argv"] for c in _calls(tmp_path) if c.get("argv", [""])[:1] == ["-m"]]
    assert pip == [["-m", "pip", "install", "--disable-pip-version-check", *phyre_real.PIP_PACKAGES]]
    assert "numpy<1.24" in phyre_real.PIP_PACKAGES and (venv / "lpwm-setup.log").exists()
    phyre_real.generate(tmp_path / "d", episodes=2, frames=8, image_size=8, setup=True, python=str(base),
                        overwrite=True)
    assert len([c for c in _calls(tmp_path) if c.get("argv", [""])[:1] == ["-m"]]) == 1  # not installed again


def test_option_errors(tmp_path, fake_venv):
    for bad, match in [(dict(tier="three_balls"), "option tier='three_balls'"),
                       (dict(protocol="across"), "option protocol"),
                       (dict(fold=10), r"option fold=10: expected an integer in \[0, 9\]"),
                       (dict(templates="a,b"), "option templates='a,b'"),
                       (dict(stride=0), "option stride=0"),
                       (dict(colour=1), "unknown option")]:
        with pytest.raises(ValueError, match=match):
            phyre_real.generate(tmp_path / "d", episodes=2, frames=8, venv=str(fake_venv), **bad)
    assert phyre_real.resolve_options({"templates": [3, "00012"]})["template_ids"] == ["00003", "00012"]
    assert phyre_real.resolve_options({"stride": "2"})["cutoff_frames"] == 90
    with pytest.raises(ValueError, match="frames must be >= 2"):
        phyre_real.generate(tmp_path / "d", episodes=2, frames=1, venv=str(fake_venv))


def test_existing_dataset_refused_before_the_worker_starts(tmp_path, fake_venv):
    out = tmp_path / "data"
    phyre_real.generate(out, episodes=1, frames=8, image_size=8, split_fracs=(1, 0, 0), venv=str(fake_venv))
    n_calls = len(_calls(tmp_path))
    with pytest.raises(FileExistsError, match="already exists"):
        phyre_real.generate(out, episodes=1, frames=8, image_size=8, venv=str(fake_venv))
    assert len(_calls(tmp_path)) == n_calls


# --------------------------------------------------------------------------------------------
# The real worker script, with a fake phyre
# --------------------------------------------------------------------------------------------

@pytest.fixture
def fake_phyre_venv(tmp_path, monkeypatch):
    pkg = tmp_path / "fakephyre" / "phyre"
    pkg.mkdir(parents=True)
    (pkg / "__init__.py").write_text(FAKE_PHYRE)
    venv = tmp_path / "venv-fake-phyre"
    _script(venv / "bin" / "python", FAKE_RUNNER)
    monkeypatch.setenv("FAKE_PHYRE_DIR", str(tmp_path / "fakephyre"))
    return venv


def test_real_worker_with_fake_phyre(tmp_path, fake_phyre_venv):
    pytest.importorskip("PIL")
    out = tmp_path / "a"
    rep = phyre_real.generate(out, episodes=5, frames=20, image_size=32, seed=1, venv=str(fake_phyre_venv),
                              split_fracs=(0.6, 0.2, 0.2), max_attempts=60)
    assert rep["splits"] == {"train": 3, "val": 1, "test": 1} and validate_dataset(out).ok
    assert rep["worker_seconds"]["worker_startup_s"] >= 0 and rep["attempts"] > 0
    eps = [load_episode(p) for p in sorted(out.glob("*/ep_*.npz"))]
    tasks = [e.meta["task"] for e in eps]
    assert len(set(tasks)) == 5  # one task per episode
    for e in eps:
        assert e.frames.shape == (20, 1, 32, 32, 3)
        assert e.meta["action"][0] < 0.3 and not e.meta["task"].startswith("00002")  # solving actions only
        assert e.states.shape == (20, 64, 15) and e.states[0, :4, -1].all()
        assert (e.frames[0, 0, 0, 0] == 0).all()  # white background, inverted
    # template 00002 is never solved: its episodes moved to another task of the same split
    skipped = [s for s in rep["skipped_tasks"] if s["task"].startswith("00002")]
    assert skipped and all(s["attempts"] == 60 for s in skipped)
    # deterministic for a seed, different for another
    phyre_real.generate(tmp_path / "b", episodes=5, frames=20, image_size=32, seed=1, venv=str(fake_phyre_venv),
                        split_fracs=(0.6, 0.2, 0.2), max_attempts=60)
    phyre_real.generate(tmp_path / "c", episodes=5, frames=20, image_size=32, seed=2, venv=str(fake_phyre_venv),
                        split_fracs=(0.6, 0.2, 0.2), max_attempts=60)
    a, b, c = (load_episode(tmp_path / d / "train" / "ep_000001.npz") for d in "abc")
    assert a.meta["action"] == b.meta["action"] and a.meta["task"] == b.meta["task"]
    np.testing.assert_array_equal(a.frames, b.frames)
    assert a.meta["action"] != c.meta["action"]


def test_real_worker_templates_and_n_tasks(tmp_path, fake_phyre_venv):
    pytest.importorskip("PIL")
    out = tmp_path / "a"
    phyre_real.generate(out, episodes=4, frames=10, image_size=16, venv=str(fake_phyre_venv),
                        split_fracs=(1, 0, 0), templates="1", n_tasks=2, states=False)
    eps = [load_episode(p) for p in sorted((out / "train").glob("ep_*.npz"))]
    tasks = [e.meta["task"] for e in eps]
    assert all(t.startswith("00001:") for t in tasks) and len(set(tasks)) == 2
    assert tasks[0] == tasks[2] and tasks[1] == tasks[3] and eps[0].states is None
    with pytest.raises(PhyreError, match="include none of templates"):
        phyre_real.generate(tmp_path / "b", episodes=2, frames=10, image_size=16, venv=str(fake_phyre_venv),
                            templates="7")
    with pytest.raises(PhyreError, match=r"no random action solved task 00002:.* in 5 attempts"):
        phyre_real.generate(tmp_path / "c", episodes=2, frames=10, image_size=16, venv=str(fake_phyre_venv),
                            templates="2", max_attempts=5, split_fracs=(1, 0, 0))


def test_worker_script_is_python38_syntax():
    try:
        python = phyre_real.find_python38()
    except PhyreError as e:
        pytest.skip(f"no Python 3.8 here: {str(e)[:80]}")
    import subprocess

    code = f"import ast; ast.parse(open({str(phyre_real.WORKER)!r}).read(), feature_version=(3, 8))"
    subprocess.run([python, "-c", code], check=True)
    src = phyre_real.WORKER.read_text()
    assert "import torch" not in src and "import lpwm" not in src and "from lpwm" not in src


# --------------------------------------------------------------------------------------------
# The real thing
# --------------------------------------------------------------------------------------------

@pytest.mark.slow
def test_real_phyre_end_to_end(tmp_path):
    venv = phyre_real.default_venv()
    hello = phyre_real.check_worker(phyre_real.venv_python(venv))
    if not hello:
        pytest.skip(f"no Python 3.8 venv with phyre at {venv} (make one: lpwm data make phyre ... --opt setup=true)")
    out = tmp_path / "phyre"
    rep = phyre_real.generate(out, episodes=2, frames=20, image_size=32, seed=0, split_fracs=(1, 0, 0),
                              templates="0,2")
    assert rep["splits"] == {"train": 2} and validate_dataset(out).ok
    for p in sorted((out / "train").glob("ep_*.npz")):
        ep = load_episode(p)
        assert ep.frames.shape == (20, 1, 32, 32, 3) and ep.meta["template"] in ("00000", "00002")
        assert ep.meta["frames_simulated"] > 30 and len(ep.meta["action"]) == 3
        assert ep.frames[0, 0, :2, :2].max() < 40  # the white background inverted to black
        present = ep.states[0, :, -1] > 0
        assert present.sum() >= 2 and (ep.states[0, present, 4:14].sum(1) == 2).all()  # shape + colour one-hots
    assert read_index(out)["meta"]["phyre"] == hello["phyre"]
