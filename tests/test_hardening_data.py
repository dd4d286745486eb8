"""Datasets: 16-bit images keep their grey levels, the loaders check episodes as `data info`
does (naming the file), misfit episodes are named, reader options are typed, sizes are
estimated before anything is allocated, and a full disk leaves no temporary files."""
from __future__ import annotations

import errno
import json
import shutil
from pathlib import Path

import numpy as np
import pytest
from PIL import Image

from lpwm.cli import main as lpwm_main
from lpwm.data.dataset import EpisodeDataset, WindowDataset
from lpwm.data.format import DataError, load_episode, validate_dataset
from lpwm.data.generators.balls import tiny_dataset


def _cli(argv, capsys) -> tuple[int, str]:
    rc = lpwm_main(argv)
    out = capsys.readouterr()
    return rc, out.out + out.err


def _one_error(text: str) -> str:
    lines = [line for line in text.splitlines() if "error" in line]
    assert len(lines) == 1 and "Traceback" not in text, text
    return lines[0]


# ------------------------------------------------------------------------ 6. 16-bit PNGs


def test_import_scales_16_bit_frames_by_the_format_range(tmp_path):
    from lpwm.data.importers import import_folder

    levels = np.array([0, 4096, 30000, 65535], np.uint16)  # one grey level per frame
    for ep in ("a", "b"):
        folder = tmp_path / "src" / ep
        folder.mkdir(parents=True)
        for t, level in enumerate(levels):
            Image.fromarray(np.full((8, 8), level, np.uint16)).save(folder / f"{t}.png")
    assert Image.open(tmp_path / "src" / "a" / "1.png").mode.startswith("I;16")
    import_folder(tmp_path / "src", tmp_path / "out", size=8, split_fracs=(1, 0, 0),
                  progress=False)
    index = json.loads((tmp_path / "out" / "index.json").read_text())
    frames = load_episode(tmp_path / "out" / index["splits"]["train"]["episodes"][0]["file"]).frames
    expected = np.round(levels.astype(np.float64) * 255 / 65535).astype(np.uint8)  # 0, 16, 117, 255
    np.testing.assert_array_equal(frames[:, 0, 0, 0, 0], expected)
    assert len(np.unique(frames)) == 4


def test_images_without_a_stated_range_are_refused(tmp_path):
    from lpwm.data.images import load_image

    Image.fromarray(np.full((4, 4), 0.5, np.float32)).save(tmp_path / "f.tiff")
    with pytest.raises(DataError, match="f.tiff: F images"):
        load_image(tmp_path / "f.tiff")


# ----------------------------------------------------------- 7 and 13. episodes the loaders read


def _replace_episode(data: Path, split: str, k: int, **arrays) -> Path:
    """Overwrite episode k of a split with `arrays` (bypassing the writer's checks)."""
    index = json.loads((data / "index.json").read_text())
    path = data / index["splits"][split]["episodes"][k]["file"]
    ep = load_episode(path)
    fields = {"frames": ep.frames, "meta": np.array(json.dumps(ep.meta))}
    if ep.states is not None:
        fields["states"] = ep.states
    fields.update(arrays)
    np.savez(path, **fields)
    return path


@pytest.fixture
def data(tmp_path):
    return tiny_dataset(tmp_path / "data", episodes=4, frames=6, image_size=16,
                        split_fracs=(1, 0, 0))


def _bad_frames(frames: np.ndarray) -> dict:
    return {"float in [0, 1]": {"frames": frames.astype(np.float32) / 255},
            "grayscale": {"frames": frames[..., :1]},
            "RGBA": {"frames": np.concatenate([frames, frames[..., :1]], -1)},
            "no view axis": {"frames": frames[:, 0]},
            "64x64 in a 16x16 split": {"frames": np.zeros((6, 1, 64, 64, 3), np.uint8)}}


@pytest.mark.parametrize("kind", ["float in [0, 1]", "grayscale", "RGBA", "no view axis",
                                  "64x64 in a 16x16 split", "NaN states"])
def test_loaders_refuse_what_data_info_refuses_and_name_the_file(data, kind):
    frames = load_episode(next((data / "train").glob("ep_*.npz"))).frames
    cases = dict(_bad_frames(frames))
    cases["NaN states"] = {"states": np.full((6, 3, 4), np.nan, np.float32)}
    if kind == "NaN states" and load_episode(next((data / "train").glob("ep_*.npz"))).states is None:
        pytest.skip("the tiny dataset has no states")
    path = _replace_episode(data, "train", 1, **cases[kind])
    report = validate_dataset(data)
    assert not report.ok and any(str(path) in e for e in report.errors)
    for load in (lambda: WindowDataset(data, "train", 3),
                 lambda: WindowDataset(data, "train", 3, in_memory=False),
                 lambda: EpisodeDataset(data, "train")):
        with pytest.raises(DataError) as err:
            load()
        assert str(path) in str(err.value) and "broadcast" not in str(err.value)


def test_the_memory_mapped_cache_does_not_hide_bad_side_data(data):
    WindowDataset(data, "train", 3, in_memory=False)  # builds the cache from good files
    ep = load_episode(next((data / "train").glob("ep_*.npz")))
    if ep.states is None:
        pytest.skip("the tiny dataset has no states")
    path = _replace_episode(data, "train", 0, states=np.full(ep.states.shape, np.inf, np.float32))
    with pytest.raises(DataError, match="states: contains NaN or inf"):
        WindowDataset(data, "train", 3, in_memory=False)
    assert path.is_file()


def test_train_refuses_a_dataset_that_data_info_rejects(data, tmp_path, capsys):
    frames = load_episode(next((data / "train").glob("ep_*.npz"))).frames
    path = _replace_episode(data, "train", 2, frames=frames.astype(np.float32) / 255)
    sets = ["model.particles.image_size=16", "model.particles.n_particles=4",
            "model.particles.n_render=4", "model.world.horizon=2", "train.device=cpu"]
    rc, text = _cli(["train", "--preset", "tiny-v1", "--data", str(data), "--out",
                     str(tmp_path / "run"), "--no-progress"]
                    + [a for s in sets for a in ("--set", s)], capsys)
    line = _one_error(text)
    assert rc == 2 and str(path) in line and "frames: expected dtype uint8, got float32" in line
    assert not (tmp_path / "run").exists()


def test_index_entries_with_missing_or_wrong_fields_are_named(data):
    index = json.loads((data / "index.json").read_text())
    for mutate, expected in (
            (lambda e: e.pop("length"), "episode 1: length: expected an integer >= 1, got None"),
            (lambda e: e.update(length="6"), "episode 1: length: expected an integer >= 1, got '6'"),
            (lambda e: e.update(file=3), "episode 1: file: expected a relative path")):
        broken = json.loads(json.dumps(index))
        mutate(broken["splits"]["train"]["episodes"][1])
        (data / "index.json").write_text(json.dumps(broken))
        with pytest.raises(DataError, match="index.json: split 'train': episode 1: "):
            WindowDataset(data, "train", 3)
        assert any(expected in e for e in validate_dataset(data).errors)
    broken = json.loads(json.dumps(index))
    del broken["splits"]["train"]["conditioning"]
    (data / "index.json").write_text(json.dumps(broken))
    with pytest.raises(DataError, match="split 'train': conditioning: expected an object"):
        EpisodeDataset(data, "train")


# ------------------------------------------------------------------------ 14. the messages


def test_short_episodes_and_empty_splits_say_what_can_be_done(data):
    with pytest.raises(DataError) as err:
        WindowDataset(data, "train", 20)
    assert "model.world.horizon" in str(err.value) and "pass short=" not in str(err.value)
    with pytest.raises(DataError, match="all 4 are shorter than the window of 20 frames"):
        WindowDataset(data, "train", 20, short="skip")
    index = json.loads((data / "index.json").read_text())
    index["splits"]["empty"] = dict(index["splits"]["train"], episodes=[])
    (data / "index.json").write_text(json.dumps(index))
    with pytest.raises(DataError, match="split 'empty' has no episodes$"):
        WindowDataset(data, "empty", 3)


# ------------------------------------------------------------------------ 13. reader options


def test_reader_options_are_checked_against_their_types(tmp_path, capsys):
    (tmp_path / "phyre" / "train" / "0").mkdir(parents=True)
    for opt, expected in (("ep_len=abc", "option ep_len='abc': expected int"),
                          ("invert=maybe", "option invert='maybe': expected true or false"),
                          ("ep_len=[1]", "option ep_len=[1]: expected int")):
        rc, text = _cli(["data", "convert", "phyre", str(tmp_path / "phyre"), "--out",
                         str(tmp_path / "out"), "--opt", opt], capsys)
        assert rc == 2 and expected in _one_error(text)


def test_reference_check_names_a_truncated_fixture(tmp_path, capsys):
    from lpwm.reference.fixtures import default_reference_dir

    case = default_reference_dir() / "dlp"
    if not case.is_dir():
        pytest.skip("reference fixtures not found")
    copy = tmp_path / "dlp"
    copy.mkdir()
    for name in ("config.json", "inputs.npz"):
        shutil.copy(case / name, copy / name)
    (copy / "outputs.npz").write_bytes((case / "outputs.npz").read_bytes()[:5000])
    rc, text = _cli(["reference-check", str(copy)], capsys)
    assert rc == 2 and "outputs.npz: unreadable or truncated fixture file" in _one_error(text)


# ------------------------------------------------------------------------ 15. sizes first


def test_data_make_refuses_absurd_sizes_before_allocating(tmp_path, capsys, monkeypatch):
    import lpwm.data.cli as data_cli

    out = tmp_path / "huge"
    rc, text = _cli(["data", "make", "balls", "--out", str(out), "--episodes", "10",
                     "--frames", "100000", "--size", "4096"], capsys)
    line = _one_error(text)
    assert rc == 2 and "GiB" in line and "--force" in line and not out.exists()
    rc, text = _cli(["data", "make", "balls", "--out", str(out), "--episodes", "0",
                     "--frames", "4"], capsys)
    assert rc == 2 and "--episodes 0: must be >= 1" in text
    # past a (lowered) limit, --force goes ahead and writes the dataset
    monkeypatch.setattr(data_cli, "MAX_DATASET_GIB", 1e-6)
    argv = ["data", "make", "balls", "--out", str(out), "--episodes", "3", "--frames", "4",
            "--size", "16"]
    rc, text = _cli(argv, capsys)
    assert rc == 2 and "--force" in text
    rc, text = _cli(argv + ["--force"], capsys)
    assert rc == 0 and validate_dataset(out).ok


# ------------------------------------------------------------------------ 12. a full disk


@pytest.mark.parametrize("command", ["make", "import"])
def test_a_full_disk_while_writing_a_dataset_leaves_no_temporary_files(tmp_path, capsys,
                                                                       monkeypatch, command):
    real = np.lib.format.write_array
    calls = {"n": 0}

    def full_disk(f, array, *args, **kwargs):
        calls["n"] += 1
        if calls["n"] > 4:  # a few arrays fit, then the disk is full
            raise OSError(errno.ENOSPC, "No space left on device")
        return real(f, array, *args, **kwargs)

    if command == "import":
        for ep in ("a", "b", "c"):
            (tmp_path / "src" / ep).mkdir(parents=True)
            for t in range(3):
                Image.fromarray(np.full((8, 8, 3), t, np.uint8)).save(tmp_path / "src" / ep / f"{t}.png")
        argv = ["data", "import", str(tmp_path / "src"), "--out", str(tmp_path / "out"), "--size", "8"]
    else:
        argv = ["data", "make", "balls", "--out", str(tmp_path / "out"), "--episodes", "6",
                "--frames", "4", "--size", "16"]
    monkeypatch.setattr(np.lib.format, "write_array", full_disk)
    rc, text = _cli(argv, capsys)
    assert rc == 2 and "No space left on device" in _one_error(text)
    left = [p.name for p in (tmp_path / "out").rglob("*") if p.is_file()]
    assert not [n for n in left if n.endswith(".tmp")] and "index.json" not in left, left
