"""The pairs cache of `lpwm policy train/ground --pairs-cache` (lpwm.policy.pairs_cache): it
returns what `latent_action_pairs` computes, reads it back for the same key only, and the CLI
uses it."""
from __future__ import annotations

import json

import pytest
import torch
from policy_micro import micro_world, write_micro_dataset

import lpwm.policy.pairs_cache as pc
from lpwm.cli import main as lpwm_main
from lpwm.policy.pairs import latent_action_pairs

torch.set_num_threads(1)


@pytest.fixture(scope="module")
def dataset(tmp_path_factory):
    return write_micro_dataset(tmp_path_factory.mktemp("pairs") / "data")


def _fail(*a, **k):
    raise AssertionError("the pairs should have come from the cache")


def test_cache_returns_the_pairs_and_reads_them_back_for_the_same_key_only(dataset, tmp_path, monkeypatch):
    world, _ = micro_world()
    want = latent_action_pairs(world, dataset, "train", 2, progress=False, state=True)
    cache = tmp_path / "cache"
    logs = []
    got = pc.cached_pairs(cache, world, dataset, "train", 2, log=logs.append, progress=False, state=True)
    assert set(got.tensors()) == set(want.tensors()) == {"z", "actions", "state"}
    for k in want.tensors():
        torch.testing.assert_close(getattr(got, k), getattr(want, k))
    files = sorted(cache.glob("pairs-*.safetensors"))
    assert len(files) == 1 and "cached in" in logs[-1]

    monkeypatch.setattr(pc, "latent_action_pairs", _fail)
    again = pc.cached_pairs(cache, world, dataset, "train", 2, log=logs.append, progress=False, state=True)
    assert "read from the cache" in logs[-1]
    for k in want.tensors():
        torch.testing.assert_close(getattr(again, k), getattr(want, k))

    # another stride, other weights, another split: other keys, so computed (here: refused)
    for kwargs, w in (({"window_stride": 1}, world), ({}, None), ({"split": "val"}, world)):
        if w is None:
            w, _ = micro_world()
            with torch.no_grad():
                next(w.parameters()).add_(1e-3)
        args = {"split": "train", "window_stride": 2, **kwargs}
        with pytest.raises(AssertionError, match="from the cache"):
            pc.cached_pairs(cache, w, dataset, args["split"], args["window_stride"], log=logs.append,
                            progress=False, state=True)
    # progress and the device index do not change the pairs, so they do not change the key
    assert pc.pairs_key(world, dataset, "train", 2, device="cpu", progress=True, state=True) == \
        pc.pairs_key(world, dataset, "train", 2, device="cpu", progress=False, state=True)


def test_a_file_with_another_stored_key_is_recomputed(dataset, tmp_path):
    world, _ = micro_world()
    cache = tmp_path / "cache"
    pc.cached_pairs(cache, world, dataset, "val", 1, log=lambda m: None, progress=False)
    (path,) = cache.glob("pairs-*.safetensors")
    from safetensors.torch import load_file, save_file

    tensors = load_file(str(path))
    tensors["z"] = tensors["z"] + 1.0
    key = pc.pairs_key(world, dataset, "val", 1)
    key["split"] = "elsewhere"
    save_file(tensors, str(path), metadata={"key": json.dumps(key, sort_keys=True)})
    logs = []
    got = pc.cached_pairs(cache, world, dataset, "val", 1, log=logs.append, progress=False)
    assert "made for another key" in logs[0]
    torch.testing.assert_close(got.z, latent_action_pairs(world, dataset, "val", 1, progress=False).z)


def test_changed_data_index_changes_the_key(dataset, tmp_path):
    world, _ = micro_world()
    copy = tmp_path / "data"
    import shutil

    shutil.copytree(dataset, copy)
    before = pc.pairs_key(world, copy, "train", 1)
    index = copy / "index.json"
    index.write_text(index.read_text() + "\n")
    assert pc.pairs_key(world, copy, "train", 1)["data_index"] != before["data_index"]
    with pytest.raises(FileNotFoundError, match="index.json"):
        pc.pairs_key(world, tmp_path, "train", 1)
    (tmp_path / "file").write_text("x")
    with pytest.raises(NotADirectoryError, match="not a folder"):
        pc.cached_pairs(tmp_path / "file", world, copy, "train", 1, progress=False)


def test_cli_policy_train_and_ground_share_a_cache_folder(dataset, tmp_path, capsys):
    from lpwm.train.checkpoint import CheckpointManager

    world, cfg = micro_world()
    CheckpointManager(tmp_path / "run" / "checkpoints").save(
        1, world.state_dict(), None, {"config": cfg.to_dict()})
    cache = tmp_path / "cache"
    common = ["--data", str(dataset), "--steps", "2", "--batch-size", "4", "--no-progress",
              "--pairs-cache", str(cache)]
    net = ["--dim", "32", "--heads", "2", "--with-state"]
    assert lpwm_main(["policy", "train", str(tmp_path / "run"), "--out", str(tmp_path / "p1"), *common, *net]) == 0
    first = capsys.readouterr().out
    assert first.count("cached in") == 2  # train and val
    assert lpwm_main(["policy", "train", str(tmp_path / "run"), "--out", str(tmp_path / "p2"), *common, *net]) == 0
    assert capsys.readouterr().out.count("read from the cache") == 2
    assert lpwm_main(["policy", "ground", str(tmp_path / "p1"), "--out", str(tmp_path / "g1"), *common]) == 0
    assert capsys.readouterr().out.count("cached in") == 2  # grounding's pairs have another key
    assert lpwm_main(["policy", "ground", str(tmp_path / "p1"), "--out", str(tmp_path / "g2"), *common]) == 0
    assert capsys.readouterr().out.count("read from the cache") == 2
    assert len(list(cache.glob("pairs-*.safetensors"))) == 4


def test_the_config_part_of_the_key_ignores_fields_at_their_defaults(dataset):
    """Fields at their defaults (as a field added to lpwm later would be) leave the key alone;
    a field that differs from its default, nested or a list, changes it."""
    from dataclasses import dataclass, field

    @dataclass
    class Inner:
        a: int = 1
        b: list = field(default_factory=lambda: [1, 2])

    @dataclass
    class Outer:
        inner: Inner = field(default_factory=Inner)
        c: str = "x"

    assert pc.non_default_fields(Outer()) == {}
    assert pc.non_default_fields(Outer(Inner(b=[3]), c="y")) == {"inner": {"b": [3]}, "c": "y"}
    world, _ = micro_world()
    key = pc.pairs_key(world, dataset, "train", 1)
    assert "policy_goal_layers" not in json.dumps(pc.non_default_fields(world.cfg))
    world.cfg.world.dropout += 0.05  # the same weights under another config
    assert pc.pairs_key(world, dataset, "train", 1)["world_config"] != key["world_config"]
