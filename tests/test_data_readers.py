"""Each reader of a published dataset, on tiny files the test writes in that layout."""
import pickle

import h5py
import numpy as np
import pytest
import torch
from PIL import Image

from lpwm.cli import main
from lpwm.data import readers
from lpwm.data.dataset import EpisodeDataset
from lpwm.data.format import DataError, load_episode, read_index, validate_dataset


def png(path, value, size=12):
    path.parent.mkdir(parents=True, exist_ok=True)
    Image.fromarray(np.full((size, size, 3), value, np.uint8)).save(path)


def episodes(out):
    idx = read_index(out)
    assert validate_dataset(out).ok
    return {s: [load_episode(out / e["file"]) for e in v["episodes"]] for s, v in idx["splits"].items()}


def test_obj3d(tmp_path):
    for split, n in (("train", 2), ("val", 1), ("test", 1)):
        for e in range(n):
            for t in range(12):
                png(tmp_path / "obj3d" / split / str(e) / f"test_{t}.png", t)
    (tmp_path / "obj3d" / "train" / "not_a_number").mkdir()
    rep = readers.convert("obj3d", tmp_path / "obj3d", tmp_path / "out", image_size=8, progress=False)
    eps = episodes(tmp_path / "out")
    assert rep.splits == {"train": 2, "val": 1, "test": 1} and any("not_a_number" in n for n in rep.notes)
    assert eps["train"][0].frames.shape == (12, 1, 8, 8, 3)
    assert eps["train"][0].frames[:, 0, 0, 0, 0].tolist() == list(range(12))  # test_10 after test_9


def test_phyre_cut_pad_invert(tmp_path):
    for split, ep, T in (("train", 0, 40), ("valid", 1, 35), ("test", 2, 20)):
        for t in range(T):
            png(tmp_path / "phyre" / split / str(ep) / f"{t}.png", t)
    with pytest.raises(DataError, match="none left"):
        readers.convert("phyre", tmp_path / "phyre", tmp_path / "out", image_size=8, progress=False, ep_len=12)
    rep = readers.convert("phyre", tmp_path / "phyre", tmp_path / "out", image_size=8, progress=False,
                          skip_bad=True, ep_len=12)
    assert rep.splits == {"train": 1, "val": 1} and len(rep.excluded) == 1
    eps = episodes(tmp_path / "out")
    tr, va = eps["train"][0], eps["val"][0]
    assert tr.frames.shape == (12, 1, 8, 8, 3) and tr.frames[0, 0, 0, 0, 0] == 255 and tr.frames[9, 0, 0, 0, 0] == 246
    assert tr.frames[11, 0, 0, 0, 0] == 246 and tr.done.tolist() == [False] * 9 + [True] * 3  # 10 real frames
    assert va.meta["real_length"] == 5 and va.done.sum() == 8


def test_mario(tmp_path):
    for split in ("train", "val"):
        for t in range(6):
            png(tmp_path / "mario" / split / "3" / f"{t}.png", t)
    rep = readers.convert("mario", tmp_path / "mario", tmp_path / "out", image_size=8, progress=False)
    assert rep.splits == {"train": 1, "val": 1} and any("evaluates Mario on val" in n for n in rep.notes)


def test_sketchy(tmp_path):
    root = tmp_path / "sk"
    for group, name, T in (("demos", "ep1", 5), ("rollouts", "ep2", 3)):
        for t in range(T):
            png(root / "train" / group / name / f"rgb_t{t}.png", t)
            torch.save({"actions": torch.full((7,), float(t))}, root / "train" / group / name / f"act_t{t}.pt")
    rep = readers.convert("sketchy", root, tmp_path / "out", image_size=8, progress=False, skip_bad=True, ep_len=4)
    assert rep.splits == {"train": 1} and "fewer than ep_len=4" in rep.excluded[0][1]
    ep = episodes(tmp_path / "out")["train"][0]
    assert ep.actions.shape == (4, 7) and ep.actions[:, 0].tolist() == [0, 1, 2, 3]


def test_bair_and_bair64(tmp_path):
    d = tmp_path / "bair" / "train" / "0"
    for t in range(5):
        png(d / f"{t}.png", t)
    pickle.dump([np.full(4, t, np.float32) for t in range(4)], open(d / "actions.pkl", "wb"))
    pickle.dump([False, False, False, True, True], open(d / "dones.pkl", "wb"))
    pickle.dump([0.0, 0, 0, 1, 0], open(d / "rewards.pkl", "wb"))
    readers.convert("bair", tmp_path / "bair", tmp_path / "o1", image_size=8, progress=False)
    ep = episodes(tmp_path / "o1")["train"][0]
    assert ep.actions.shape == (5, 4) and ep.actions[-1].tolist() == [0] * 4 and ep.done.tolist() == [0, 0, 0, 1, 1]
    assert ep.meta["rewards"] == [0, 0, 0, 1, 0]
    d = tmp_path / "b64" / "test" / "traj_0_to_255" / "7"
    for t in range(5):
        png(d / f"{t}.png", t)
    np.savetxt(d / "endeffector_positions.csv", np.arange(15).reshape(5, 3), delimiter=",")
    readers.convert("bair64", tmp_path / "b64", tmp_path / "o2", image_size=8, progress=False)
    ep = episodes(tmp_path / "o2")["test"][0]
    assert ep.states.shape == (5, 1, 3) and ep.states[4, 0].tolist() == [12, 13, 14]


@pytest.mark.parametrize("kind, key, A", [("bridge", "instruction_embedding_t5", 3),
                                          ("langtable", "instruction_embedding", 2)])
def test_language_datasets(tmp_path, kind, key, A):
    for split, n in (("train", 2), ("valid", 1)):
        for e in range(n):
            d = tmp_path / kind / split / f"ep{e}"
            d.mkdir(parents=True)
            for t in range(4):  # non-square frames: shorter side + centre crop
                Image.fromarray(np.full((12, 16, 3), t, np.uint8)).save(d / f"frame_{t:04d}.png")
                torch.save({"action": torch.full((A,), float(t)), "is_terminal": torch.tensor(t == 3)},
                           d / f"metadata_{t:04d}.pt")
            torch.save({"raw_instruction": f"move block {e}", key: torch.ones(6, 5) * e}, d / "instruction.pt")
    rep = readers.convert(kind, tmp_path / kind, tmp_path / "out", image_size=8, progress=False)
    assert rep.splits == {"train": 2, "val": 1}
    ep = episodes(tmp_path / "out")["train"][1]
    assert ep.frames.shape == (4, 1, 8, 8, 3) and ep.actions.shape == (4, A)
    assert ep.instruction == "move block 1" and ep.text_embed.shape == (6, 5) and ep.text_embed.max() == 1


def test_panda_two_views(tmp_path):
    for task, view, shade in (("1C", "view1", 0), ("1C", "view2", 100), ("1T", "view1", 0), ("1T", "view2", 100)):
        for e in range(2):
            d = tmp_path / "panda" / task / view / f"episode_{e:04d}"
            for t in range(26 if task == "1C" else 21):  # one frame over each task's limit
                png(d / f"rgb_{t:04d}.png", shade + t)
                torch.save({"action": torch.full((3,), float(t)), "is_terminal": torch.tensor(t >= 20)},
                           d / f"metadata_{t:04d}.pt")
            png(d / "goal_0000.png", 250)
    rep = readers.convert("panda", tmp_path / "panda", tmp_path / "out", image_size=8, progress=False,
                          valid_ratio=0.5)
    assert rep.splits == {"train": 2, "val": 2}
    ep, ep_t = episodes(tmp_path / "out")["train"]
    assert ep.frames.shape == (25, 2, 8, 8, 3) and ep_t.length == 20  # cut at 25 (1C) and 20 (1T) frames
    assert ep.frames[3, 1, 0, 0, 0] == 103 and ep.actions.shape == (25, 3)
    assert ep.done.tolist() == [False] * 20 + [True] * 5 and ep.goal[1, 0, 0, 0] == 120  # last real frame
    b = EpisodeDataset(tmp_path / "out", "train")[0]
    assert b["valid"].sum() == 21


def test_ogbench_npz(tmp_path):
    rng = np.random.default_rng(0)
    term = np.zeros(10, np.float32)
    term[[3, 9]] = 1
    obs = rng.integers(0, 256, (10, 8, 8, 3), dtype=np.uint8)
    np.savez_compressed(tmp_path / "visual-scene-play-v0.npz", observations=obs,
                        actions=rng.normal(size=(10, 5)).astype(np.float32), terminals=term)
    np.savez(tmp_path / "visual-scene-play-v0-val.npz", observations=obs[:4], actions=np.zeros((4, 5)),
             terminals=np.array([0, 0, 0, 0]))
    rep = readers.convert("ogbench", tmp_path, tmp_path / "out", progress=False)
    assert rep.splits == {"train": 2, "val": 1} and any("after the last terminal" in n for n in rep.notes)
    eps = episodes(tmp_path / "out")
    a, b = eps["train"]
    assert a.length == 4 and b.length == 6 and np.array_equal(b.frames[:, 0], obs[4:])
    assert np.array_equal(b.goal[0], obs[9]) and b.done.tolist() == [False] * 5 + [True]


def test_balls_h5(tmp_path):
    rng = np.random.default_rng(0)
    with h5py.File(tmp_path / "train.hdf5", "w") as h:
        h["imgs"] = rng.integers(0, 256, (2, 5, 8, 8, 3), dtype=np.uint8)
        h["positions"] = rng.normal(size=(2, 5, 3, 2))
        h["sizes"] = rng.normal(size=(2, 5, 3))
        h["ids"] = np.ones((2, 5, 3))
        h["in_camera"] = np.ones((2, 5, 3))
    rep = readers.convert("balls-h5", tmp_path, tmp_path / "out", progress=False)
    ep = episodes(tmp_path / "out")["train"][1]
    assert rep.splits == {"train": 2} and ep.states.shape == (5, 3, 5)
    assert ep.meta["state_fields"] == ["positions_0", "positions_1", "sizes", "ids", "in_camera"]


def test_convert_cli_env_and_errors(tmp_path, monkeypatch, capsys):
    for t in range(3):
        png(tmp_path / "m" / "train" / "0" / f"{t}.png", t)
    monkeypatch.setenv("LPWM_MARIO_ROOT", str(tmp_path / "m"))
    assert main(["data", "convert", "mario", "--out", str(tmp_path / "o"), "--size", "8"]) == 0
    assert main(["data", "convert", "mario", "--out", str(tmp_path / "o"), "--opt", "bogus=1"]) == 2
    assert "unknown option(s) bogus" in capsys.readouterr().err
    monkeypatch.delenv("LPWM_MARIO_ROOT")
    assert main(["data", "convert", "mario", "--out", str(tmp_path / "o2")]) == 2
    assert "LPWM_MARIO_ROOT" in capsys.readouterr().err
    assert main(["data", "convert", "obj3d", str(tmp_path / "nowhere"), "--out", str(tmp_path / "o3")]) == 2
    assert "nowhere: OBJ3D root folder not found" in capsys.readouterr().err
