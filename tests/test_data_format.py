"""The episode format: round trip, index, overwrite refusal, validation errors naming files."""
import json

import numpy as np
import pytest

from lpwm.data.format import (
    DataError,
    DatasetWriter,
    Episode,
    load_episode,
    read_index,
    validate_dataset,
    write_dataset,
)


def _ep(T=6, V=1, size=8, seed=0, **kw):
    rng = np.random.default_rng(seed)
    return Episode(frames=rng.integers(0, 256, (T, V, size, size, 3), dtype=np.uint8), **kw)


def _full(T=6, seed=0):
    rng = np.random.default_rng(seed)
    return _ep(T, V=2, seed=seed, actions=rng.normal(size=(T, 3)), instruction="push the red block",
               text_embed=rng.normal(size=(4, 5)), goal=np.full((2, 8, 8, 3), 7, np.uint8),
               done=np.arange(T) >= T - 2, states=rng.normal(size=(T, 2, 4)), meta={"name": f"ep{seed}", "k": [1, 2]})


def test_round_trip_all_fields(tmp_path):
    eps = [_full(6, 0), _full(5, 1)]
    write_dataset(tmp_path, {"train": eps, "val": [_full(4, 2)]}, meta={"generator": "test"})
    index = read_index(tmp_path)
    tr = index["splits"]["train"]
    assert [e["length"] for e in tr["episodes"]] == [6, 5] and tr["num_frames"] == 11
    assert tr["views"] == 2 and tr["height"] == 8 and tr["action_dim"] == 3 and tr["text_embed_dim"] == 5
    assert tr["state_shape"] == [2, 4] and all(tr["conditioning"].values())
    assert index["meta"]["generator"] == "test" and index["version"] == 1
    back = load_episode(tmp_path / tr["episodes"][1]["file"])
    ref = eps[1]
    assert np.array_equal(back.frames, ref.frames) and back.frames.dtype == np.uint8
    assert back.actions.dtype == np.float32 and np.allclose(back.actions, ref.actions)
    assert back.instruction == ref.instruction and back.meta == ref.meta
    assert np.array_equal(back.done, ref.done) and back.done.dtype == np.bool_
    assert np.array_equal(back.goal, ref.goal) and np.allclose(back.states, ref.states)
    assert validate_dataset(tmp_path).ok


def test_optional_fields_absent_and_partial_load(tmp_path):
    write_dataset(tmp_path, {"train": [_ep()]})
    ep = load_episode(tmp_path / "train" / "ep_000000.npz")
    assert ep.actions is None and ep.instruction is None and ep.goal is None and ep.meta == {}
    only = load_episode(tmp_path / "train" / "ep_000000.npz", fields=["actions"])
    assert only.frames.shape == (0, 1, 8, 8, 3)


@pytest.mark.parametrize("kw, field", [
    (dict(frames=np.zeros((4, 8, 8, 3), np.uint8)), "frames"),
    (dict(frames=np.zeros((4, 1, 8, 8, 3), np.float32)), "frames"),
    (dict(actions=np.zeros((3, 2))), "actions"),
    (dict(actions=np.full((4, 2), np.nan)), "actions"),
    (dict(done=np.array([1, 0, 0, 0])), "done"),
    (dict(goal=np.zeros((1, 4, 4, 3), np.uint8)), "goal"),
    (dict(states=np.zeros((4, 2))), "states"),
    (dict(text_embed=np.zeros(5)), "text_embed"),
    (dict(meta={"x": object()}), "meta"),
])
def test_add_rejects_bad_fields_naming_them(tmp_path, kw, field):
    base = dict(frames=np.zeros((4, 1, 8, 8, 3), np.uint8))
    base.update(kw)
    with DatasetWriter(tmp_path, "train") as w, pytest.raises(DataError, match=rf"train episode 0.*{field}:"):
        w.add(Episode(**base))


def test_split_must_be_consistent(tmp_path):
    with pytest.raises(DataError, match="action_dim"):
        with DatasetWriter(tmp_path, "train") as w:
            w.add(_ep(actions=np.zeros((6, 2))))
            w.add(_ep(actions=np.zeros((6, 3))))
    assert not (tmp_path / "index.json").exists() and not list((tmp_path / "train").glob("*.npz"))


def test_refuses_to_overwrite(tmp_path):
    write_dataset(tmp_path, {"train": [_ep()]})
    with pytest.raises(FileExistsError, match="overwrite"):
        write_dataset(tmp_path, {"train": [_ep()]})
    with pytest.raises(FileExistsError, match="split 'train' already exists"):
        DatasetWriter(tmp_path, "train")
    write_dataset(tmp_path, {"train": [_ep(T=3), _ep(T=3)]}, overwrite=True)
    assert read_index(tmp_path)["splits"]["train"]["num_episodes"] == 2


def test_validation_names_file_and_problem(tmp_path):
    write_dataset(tmp_path, {"train": [_ep(seed=i) for i in range(3)], "val": [_ep()]})
    f0, f1 = tmp_path / "train" / "ep_000000.npz", tmp_path / "train" / "ep_000001.npz"
    data = f0.read_bytes()
    f0.write_bytes(data[: len(data) // 2])  # truncated
    f1.unlink()  # missing
    np.savez(tmp_path / "train" / "ep_000002.npz", frames=np.zeros((6, 1, 4, 4, 3), np.uint8))  # wrong size
    (tmp_path / "val" / "ep_000009.npz").write_bytes(b"")  # orphan
    rep = validate_dataset(tmp_path)
    text = "\n".join(rep.errors)
    assert not rep.ok and len(rep.errors) == 3
    assert f"{f0}: unreadable or truncated" in text and f"{f1}: episode file is missing" in text
    assert "ep_000002.npz: height is 4 but split 'train' has 8" in text
    assert "not in the index" in rep.warnings[0]
    with pytest.raises(DataError, match="invalid dataset"):
        rep.raise_if_invalid()


def test_validation_empty_split_and_bad_index(tmp_path):
    DatasetWriter(tmp_path, "test").close()
    rep = validate_dataset(tmp_path)
    assert any("split 'test' has no episodes" in e for e in rep.errors)
    (tmp_path / "index.json").write_text("{not json")
    assert "not valid JSON" in validate_dataset(tmp_path).errors[0]
    (tmp_path / "index.json").write_text(json.dumps({"format": "lpwm-episodes", "version": 99, "splits": {}}))
    assert "version 99" in validate_dataset(tmp_path).errors[0]
    assert "no dataset index" in validate_dataset(tmp_path / "nope").errors[0]
