"""Files from others run no code, inject no HTML and point nowhere outside their folder: BAIR
pickles, weight files, report inputs, dataset, checkpoint and policy indexes."""
from __future__ import annotations

import json
import os
import pickle
from pathlib import Path

import numpy as np
import pytest
import torch
from PIL import Image

from lpwm.cli import main as lpwm_main
from lpwm.data.dataset import WindowDataset
from lpwm.data.format import DataError, validate_dataset
from lpwm.data.generators.balls import tiny_dataset
from lpwm.safety import UnsafeInputError, path_inside, restricted_unpickle
from lpwm.train.checkpoint import CheckpointError, CheckpointManager, find_checkpoint

torch.set_num_threads(1)


class _Shell:
    """Unpickling this runs `touch MARKER` (what a hostile pickle does)."""

    def __init__(self, marker: Path):
        self.marker = marker

    def __reduce__(self):
        return os.system, (f"touch {self.marker}",)


def _cli(argv, capsys) -> tuple[int, str]:
    rc = lpwm_main(argv)
    out = capsys.readouterr()
    return rc, out.out + out.err


def _one_error(text: str) -> str:
    """The one error line of a command's output (progress bars aside); no traceback."""
    lines = [line for line in text.splitlines() if "error" in line]
    assert len(lines) == 1 and "Traceback" not in text, text
    return lines[0]


def _bair_episode(folder: Path, frames: int = 3) -> None:
    folder.mkdir(parents=True)
    for t in range(frames):
        Image.fromarray(np.full((8, 8, 3), 40 * t, np.uint8)).save(folder / f"{t}.png")


# --------------------------------------------------------------------------- 1. pickles


def test_bair_reader_refuses_a_pickle_that_runs_code(tmp_path, capsys):
    src, marker = tmp_path / "bair", tmp_path / "MARKER"
    _bair_episode(src / "train" / "0")
    (src / "train" / "0" / "actions.pkl").write_bytes(pickle.dumps(_Shell(marker)))
    rc, text = _cli(["data", "convert", "bair", str(src), "--out", str(tmp_path / "out"),
                     "--size", "8"], capsys)
    assert rc == 2 and not marker.exists()
    line = _one_error(text)
    assert "actions.pkl: refused" in line and "system" in line and ".npy" in line
    assert not (tmp_path / "out" / "index.json").exists()


def test_bair_reader_still_reads_pickles_of_arrays_and_prefers_npy(tmp_path):
    from lpwm.data.format import load_episode
    from lpwm.data.readers import convert

    src = tmp_path / "bair"
    for ep in ("0", "1"):
        _bair_episode(src / "train" / ep)
    rng = np.random.default_rng(0)
    actions = [rng.normal(size=4).astype(np.float32) for _ in range(2)]  # per transition
    (src / "train" / "0" / "actions.pkl").write_bytes(pickle.dumps(actions, protocol=2))
    (src / "train" / "0" / "dones.pkl").write_bytes(pickle.dumps([0, 0, 1]))
    npy = rng.normal(size=(3, 4)).astype(np.float32)
    np.save(src / "train" / "1" / "actions.npy", npy)
    np.save(src / "train" / "1" / "dones.npy", np.zeros(3, bool))
    (src / "train" / "1" / "actions.pkl").write_bytes(pickle.dumps(_Shell(tmp_path / "M")))
    convert("bair", src, tmp_path / "out", image_size=8, progress=False)
    index = json.loads((tmp_path / "out" / "index.json").read_text())
    eps = {e["name"]: load_episode(tmp_path / "out" / e["file"])
           for e in index["splits"]["train"]["episodes"]}
    expected = np.concatenate([np.stack(actions), np.zeros((1, 4), np.float32)])
    np.testing.assert_array_equal(eps["train/0"].actions, expected)
    np.testing.assert_array_equal(eps["train/0"].done, [False, False, True])
    np.testing.assert_array_equal(eps["train/1"].actions, npy)
    assert not (tmp_path / "M").exists()


@pytest.mark.parametrize("protocol", [2, 3, 4, 5])
def test_restricted_unpickler_builds_arrays_and_containers_only(protocol):
    obj = {"a": np.arange(6, dtype=np.float32).reshape(2, 3), "b": [np.int64(3), (1.5, "x")],
           "c": {1, 2}, "d": b"bytes", "e": np.zeros(2, dtype=[("p", "<f4"), ("q", "<i2")])}
    back = restricted_unpickle(pickle.dumps(obj, protocol=protocol), "test")
    assert back["a"].dtype == np.float32 and np.array_equal(back["a"], obj["a"])
    assert back["b"] == [3, (1.5, "x")] and back["c"] == {1, 2} and back["d"] == b"bytes"
    assert back["e"].dtype == obj["e"].dtype
    for hostile in (_Shell(Path("/nonexistent/M")), torch.nn.Linear(1, 1)):
        with pytest.raises(UnsafeInputError, match="refused"):
            restricted_unpickle(pickle.dumps(hostile, protocol=protocol), "test")
    with pytest.raises(UnsafeInputError, match="not a readable pickle"):
        restricted_unpickle(pickle.dumps(obj, protocol=protocol)[:40], "test")


# ------------------------------------------------------------------------- 2. HTML report


def test_report_escapes_every_string_from_the_run_folder(tmp_path, capsys):
    run = tmp_path / "run"
    run.mkdir()
    evil = "<script>alert(1)</script>"
    (run / "config.json").write_text(json.dumps({"data": {"path": evil}}))
    lines = [{"kind": "train", "step": 1, "loss": 2.0, evil: 1.0},
             {"kind": "train", "step": evil, "loss": 1.0},
             {"kind": "note", "step": 2, "message": evil},
             {"kind": "stop", "step": 3, "reason": evil}]
    (run / "metrics.jsonl").write_text("\n".join(json.dumps(r) for r in lines) + "\n")
    entry = {"mean": 1.0, "std": 0.0, "per_step": [1.0]}
    good = {"lpwm_eval": 1, "split": evil, "clips": 1, "cond": 2, "pred": 1,
            "predicted_frames": 1, "model": {"psnr": entry}, "copy_last": {"psnr": entry},
            "notes": [evil]}
    (run / "eval.json").write_text(json.dumps(good))
    (run / "eval2.json").write_text(json.dumps(dict(good, clips=evil)))
    rc, text = _cli(["report", str(run)], capsys)
    assert rc == 0, text
    page = (run / "report.html").read_text()
    assert "<script" not in page.lower()
    escaped = "&lt;script&gt;alert(1)&lt;/script&gt;"
    assert page.count(escaped) >= 5  # split, note, the eval note, the chart title, the stop
    assert "eval2.json: field &#x27;clips&#x27;: expected an integer" in page
    assert "metrics.jsonl" in page and "not an integer" in page
    assert "warning:" in text and "eval2.json" in text


# ------------------------------------------------------------------ 3. paths inside a folder


@pytest.mark.parametrize("bad", ["../../x.npz", "/etc/passwd", "train/../../x.npz", "C:\\x.npz"])
def test_path_inside_refuses_paths_that_leave_the_folder(tmp_path, bad):
    with pytest.raises(UnsafeInputError):
        path_inside(tmp_path, bad, "index.json: episode 0")
    assert path_inside(tmp_path, "train/ep_000000.npz", "x") == tmp_path / "train/ep_000000.npz"


@pytest.fixture
def escaping_dataset(tmp_path):
    """A dataset whose index names an episode outside its folder (a real episode file there)."""
    data = tiny_dataset(tmp_path / "data", episodes=4, frames=6, image_size=16)
    outside = tmp_path / "x.npz"
    index = json.loads((data / "index.json").read_text())
    first = index["splits"]["train"]["episodes"][0]
    outside.write_bytes((data / first["file"]).read_bytes())
    return data, index, outside


@pytest.mark.parametrize("how", ["relative", "absolute"])
def test_dataset_index_entries_outside_the_folder_are_refused(escaping_dataset, how, capsys):
    data, index, outside = escaping_dataset
    index["splits"]["train"]["episodes"][0]["file"] = \
        "../x.npz" if how == "relative" else str(outside)
    (data / "index.json").write_text(json.dumps(index))
    rep = validate_dataset(data)
    assert not rep.ok and any("outside" in e or "absolute" in e for e in rep.errors)
    with pytest.raises(DataError, match="index.json: split 'train': episode 0: file"):
        WindowDataset(data, "train", 3)
    rc, text = _cli(["data", "info", str(data)], capsys)
    assert rc == 1 and "INVALID" in text


def test_split_names_in_an_index_stay_inside_the_folder(escaping_dataset):
    data, index, _ = escaping_dataset
    index["splits"]["../victim"] = index["splits"]["train"]
    (data / "index.json").write_text(json.dumps(index))
    with pytest.raises(DataError, match="split name '../victim'"):
        WindowDataset(data, "train", 3)


def _eval_data(tmp_path: Path) -> Path:
    """4 episodes of 12 frames, 32x32, in train and test."""
    return tiny_dataset(tmp_path / "data", episodes=4, frames=12, image_size=32,
                        split_fracs=(0.5, 0, 0.5))


def _micro_run(tmp_path: Path) -> Path:
    from test_eval import make_micro_run

    return make_micro_run(tmp_path / "run")


@pytest.mark.parametrize("target", ["/other/run/checkpoints/step_1", "../../other/step_1",
                                    "sub/step_1"])
def test_checkpoint_index_cannot_point_at_another_run(tmp_path, target, capsys):
    run = _micro_run(tmp_path)
    other = tmp_path / "other"
    other.mkdir()
    index_path = run / "checkpoints" / "index.json"
    index = json.loads(index_path.read_text())
    index["last"]["dir"] = target
    index_path.write_text(json.dumps(index))
    with pytest.raises(CheckpointError, match="index.json: last.dir"):
        find_checkpoint(run)
    with pytest.raises(CheckpointError):
        CheckpointManager(run / "checkpoints").cleanup()  # and nothing outside is touched
    assert other.is_dir()
    data = _eval_data(tmp_path)
    rc, text = _cli(["eval", str(run), "--data", str(data), "--cond", "2", "--pred", "2",
                     "--no-lpips"], capsys)
    assert rc == 2 and "last.dir" in _one_error(text)


def test_policy_files_cannot_point_outside_the_policy_folder(tmp_path):
    from lpwm.policy.store import PolicyError, load_policy, save_policy

    fields = {"gcbc": {}, "image_size": 8, "n_views": 1, "action_dim": 2, "train": {},
              "optim": {"loss": "mse"}}
    save_policy(tmp_path / "p", "gcbc", {"gcbc": {"w": torch.ones(2)}}, fields)
    meta_path = tmp_path / "p" / "policy.json"
    meta = json.loads(meta_path.read_text())
    for bad in ("../x.safetensors", str(tmp_path / "x.safetensors")):
        meta["files"]["gcbc"]["file"] = bad
        meta_path.write_text(json.dumps(meta))
        with pytest.raises(PolicyError, match="files.gcbc.file"):
            load_policy(tmp_path / "p")


# ----------------------------------------------------------------- 11. weight files


def _weight_files(tmp_path: Path) -> dict[str, Path]:
    """A torch file that runs a command when unpickled, a raw pickle and a truncated torch
    file, each standing where a state dict is expected."""
    files = {"malicious": tmp_path / "evil.pth", "raw": tmp_path / "raw.pth",
             "truncated": tmp_path / "cut.pth"}
    torch.save({"w": _Shell(tmp_path / "MARKER")}, files["malicious"])
    files["raw"].write_bytes(pickle.dumps({"features.0.weight": np.zeros(3)}))
    torch.save({"w": torch.ones(100)}, tmp_path / "full.pth")
    files["truncated"].write_bytes((tmp_path / "full.pth").read_bytes()[:300])
    return files


def _assert_safe_refusal(text: str, path: Path, tmp_path: Path) -> None:
    assert str(path) in text and "weights_only" not in text
    assert "not a plain state dict" in text or "not a readable torch weights file" in text
    assert not (tmp_path / "MARKER").exists() and "Traceback" not in text


def test_convert_reference_refuses_unsafe_and_broken_weight_files(tmp_path, capsys):
    from lpwm.presets import PAPER_DIR

    hparams = PAPER_DIR / "balls.json"  # one of the reference's configs, shipped as a preset
    for kind, path in _weight_files(tmp_path).items():
        rc, text = _cli(["convert-reference", str(path), str(hparams), "--out",
                         str(tmp_path / f"o-{kind}")], capsys)
        assert rc == 2, (kind, text)
        _assert_safe_refusal(_one_error(text), path, tmp_path)
        assert not (tmp_path / f"o-{kind}").exists()


def test_lpips_trunk_and_vgg_weights_refuse_unsafe_files(tmp_path, capsys):
    from lpwm.metrics.lpips import PerceptualLoss
    from lpwm.metrics.vgg import load_torchvision_vgg16

    run = _micro_run(tmp_path)
    data = _eval_data(tmp_path)
    for path in _weight_files(tmp_path).values():
        with pytest.raises(ValueError) as err:
            load_torchvision_vgg16(path)
        _assert_safe_refusal(str(err.value), path, tmp_path)
        with pytest.raises(ValueError) as err:  # what loss.vgg_weights builds
            PerceptualLoss(trunk_path=path)
        _assert_safe_refusal(str(err.value), path, tmp_path)
        rc, text = _cli(["eval", str(run), "--data", str(data), "--cond", "2", "--pred", "2",
                         "--lpips-trunk", str(path), "--no-progress"], capsys)
        assert rc == 2
        _assert_safe_refusal(text, path, tmp_path)


def test_a_pickle_saved_as_safetensors_is_refused(tmp_path, capsys):
    from lpwm.train.checkpoint import load_weights, read_checkpoint

    fake = tmp_path / "w.safetensors"
    fake.write_bytes(pickle.dumps(_Shell(tmp_path / "MARKER")))
    with pytest.raises(CheckpointError, match="w.safetensors: not a readable safetensors file"):
        load_weights(fake)
    run = _micro_run(tmp_path)
    folder = find_checkpoint(run)
    (folder / "model.safetensors").write_bytes(fake.read_bytes())
    state = json.loads((folder / "state.json").read_text())
    import hashlib

    state["files"]["model.safetensors"]["sha256"] = hashlib.sha256(fake.read_bytes()).hexdigest()
    (folder / "state.json").write_text(json.dumps(state))
    with pytest.raises(CheckpointError, match="model.safetensors: not a readable safetensors"):
        read_checkpoint(folder)
    rc, text = _cli(["viz", str(run), "--data", str(tmp_path), "--out", str(tmp_path / "v.png")],
                    capsys)
    assert rc == 2 and "not a readable safetensors file" in _one_error(text)
    assert not (tmp_path / "MARKER").exists()
