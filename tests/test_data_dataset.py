"""WindowDataset / EpisodeDataset / collate: window counts, padding, masks, caches."""
import numpy as np
import pytest
import torch

from lpwm.data.dataset import EpisodeDataset, WindowDataset, collate
from lpwm.data.format import DataError, Episode, write_dataset


def _ep(T, i, V=2, K=2):
    rng = np.random.default_rng(i)
    done = np.zeros(T, bool)
    if i == 1:
        done[T - 3:] = True  # the file carries 2 padded frames
    return Episode(frames=rng.integers(0, 256, (T, V, 8, 8, 3), dtype=np.uint8),
                   actions=np.arange(T * 2, dtype=np.float32).reshape(T, 2) + 100 * i, instruction=f"task {i}",
                   text_embed=np.ones((K + i, 4), np.float32), goal=np.full((V, 8, 8, 3), i, np.uint8), done=done,
                   states=np.full((T, 3, 2), i, np.float32), meta={"name": f"e{i}"})


@pytest.fixture()
def root(tmp_path):
    write_dataset(tmp_path, {"train": [_ep(10, 0), _ep(8, 1), _ep(4, 2)], "val": [_ep(6, 3), _ep(9, 4)]})
    return tmp_path


def test_window_count_is_ep_len_minus_T(root):
    T = 4  # window = T + 1 frames
    ds = WindowDataset(root, "val", T + 1)
    assert list(ds.windows_per_episode) == [6 - T, 9 - T] and len(ds) == (6 - T) + (9 - T)
    item = ds[len(ds) - 1]  # last window of the 9-frame episode
    assert item["frames"].shape == (T + 1, 2, 8, 8, 3) and item["frames"].dtype == np.uint8
    assert int(item["offset"]) == 9 - (T + 1) and item["done"][-1] and item["valid"].all()


def test_short_episodes_error_skip_pad(root):
    with pytest.raises(DataError, match=r"ep_000002.npz \(e2\): 4 frames, shorter than the window of 5"):
        WindowDataset(root, "train", 5)
    with pytest.warns(UserWarning, match="1 episodes shorter"):
        ds = WindowDataset(root, "train", 5, short="skip")
    assert ds.excluded == [("e2", 4)] and len(ds) == 6 + 4
    ds = WindowDataset(root, "train", 5, short="pad", views=[1])
    it = ds[len(ds) - 1]
    assert it["frames"].shape == (5, 1, 8, 8, 3)
    assert it["valid"].tolist() == [True] * 4 + [False] and it["done"].tolist() == [False] * 3 + [True] * 2
    assert it["actions"][-1].tolist() == [0, 0] and np.array_equal(it["frames"][-1], it["frames"][-2])


def test_collate_batch_and_file_padding(root):
    ds = WindowDataset(root, "train", 5, short="pad")
    b = collate([ds[0], ds[9]])  # episode 0 offset 0; episode 1 offset 3 (frames 3..7, 6 and 7 padded)
    assert b.frames.shape == (2, 5, 2, 8, 8, 3) and b.frames.dtype == torch.uint8
    assert b.actions.shape == (2, 5, 2) and b.actions.dtype == torch.float32
    assert b.text_embed.shape == (2, 3, 4) and b.text_mask.tolist() == [[True, True, False], [True, True, True]]
    assert b.instruction == ["task 0", "task 1"] and b.goal.shape == (2, 2, 8, 8, 3) and b.goal[1].max() == 1
    assert b.valid[1].tolist() == [True, True, True, False, False]
    assert b.done[1].tolist() == [False, False, True, True, True] and not b.done[0].any()
    assert b.states.shape == (2, 5, 3, 2)
    fast = collate(ds.__getitems__([0, 9]))
    for f in ("frames", "actions", "text_embed", "text_mask", "goal", "done", "valid", "states"):
        assert torch.equal(getattr(b, f), getattr(fast, f)), f
    assert b.images().shape == (2, 5, 2, 3, 8, 8)


def test_dataloader_and_memmap_cache(root, tmp_path_factory):
    ram = WindowDataset(root, "val", 3)
    cache = tmp_path_factory.mktemp("cache")
    mm = WindowDataset(root, "val", 3, in_memory=False, cache_dir=cache)
    mm2 = WindowDataset(root, "val", 3, in_memory=False, cache_dir=cache)  # reuses the cache
    assert isinstance(mm2.store.frames, np.memmap) and list(cache.glob("*.npy"))
    for i in (0, 5, len(ram) - 1):
        assert np.array_equal(ram[i]["frames"], mm2[i]["frames"])
        assert np.array_equal(ram[i]["actions"], mm[i]["actions"])
    dl = torch.utils.data.DataLoader(ram, batch_size=4, shuffle=True, collate_fn=collate, drop_last=True)
    shapes = [b.frames.shape for b in dl]
    assert shapes == [(4, 3, 2, 8, 8, 3)] * (len(ram) // 4)


def test_episode_dataset_pads_to_longest(root):
    ds = EpisodeDataset(root, "val", views=[0])
    assert len(ds) == 2 and ds[1]["frames"].shape == (9, 1, 8, 8, 3)
    b = collate([ds[0], ds[1]])
    assert b.frames.shape == (2, 9, 1, 8, 8, 3)
    assert b.valid[0].tolist() == [True] * 6 + [False] * 3 and b.done[0, 5:].all() and not b.done[0, :5].any()
    assert b.actions[0, 6:].abs().sum() == 0


def test_future_goal_is_after_the_window(root):
    torch.manual_seed(0)
    ds = WindowDataset(root, "val", 3, goal="future", max_goal_dist=2)
    frames = EpisodeDataset(root, "val")[1]["frames"]
    for _ in range(20):
        it = ds[4]  # episode 1 (9 frames; episode 0 gives 6 - 2 windows), offset 0: goal in frames 3..5
        assert any(np.array_equal(it["goal"], frames[k]) for k in (3, 4, 5))
    last = ds[len(ds) - 1]  # the window reaches the end: the last frame
    assert np.array_equal(last["goal"], frames[8])


def test_bad_arguments(root):
    with pytest.raises(ValueError, match="short"):
        WindowDataset(root, "val", 3, short="drop")
    with pytest.raises(DataError, match="views"):
        WindowDataset(root, "val", 3, views=[2])
    with pytest.raises(DataError, match="no split 'test'"):
        WindowDataset(root, "test", 3)


def test_other_collate_functions_still_see_items(root):
    ds = WindowDataset(root, "val", 3)
    batch = next(iter(torch.utils.data.DataLoader(ds, batch_size=4)))  # torch's default_collate
    assert batch["frames"].shape == (4, 3, 2, 8, 8, 3) and batch["instruction"] == ["task 3"] * 4
    items = ds.__getitems__([0, 1, 2])
    assert len(items) == 3 and np.array_equal(items[2]["frames"], ds[2]["frames"]) and len(items[1:]) == 2
