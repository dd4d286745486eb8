"""`lpwm data import`: videos written by the test with imageio, frame folders, side files, errors."""
import json

import imageio.v3 as iio
import numpy as np
import pytest
from PIL import Image

from lpwm.cli import main
from lpwm.data.format import DataError, load_episode, read_index, validate_dataset
from lpwm.data.importers import import_folder, read_instructions


@pytest.fixture()
def src(tmp_path):
    d = tmp_path / "src"
    d.mkdir()
    rng = np.random.default_rng(0)
    for i, T in enumerate((6, 8)):  # two tiny mp4 files
        base = rng.integers(0, 256, (1, 32, 48, 3), dtype=np.uint8)
        iio.imwrite(d / f"clip{i}.mp4", np.repeat(base, T, 0), fps=10, macro_block_size=16)
    (d / "frames3").mkdir()
    for t in range(5):  # a folder of PNG frames, numbered so that natural order matters
        Image.fromarray(np.full((20, 20, 3), 10 * t, np.uint8)).save(d / "frames3" / f"f{t * 5}.png")
    return d


def test_import_videos_and_frame_folder(src, tmp_path):
    rep = import_folder(src, tmp_path / "out", size=16, split_fracs=(0.34, 0.33, 0.33), progress=False)
    idx = read_index(tmp_path / "out")
    assert sum(s["num_episodes"] for s in idx["splits"].values()) == 3 and rep.frames == 6 + 8 + 5
    assert validate_dataset(tmp_path / "out").ok
    eps = {e["name"]: (tmp_path / "out" / e["file"]) for s in idx["splits"].values() for e in s["episodes"]}
    assert set(eps) == {"clip0", "clip1", "frames3"}
    vid = load_episode(eps["clip1"])
    assert vid.frames.shape == (8, 1, 16, 16, 3)
    fr = load_episode(eps["frames3"]).frames[:, 0, 0, 0, 0]
    assert fr.tolist() == [0, 10, 20, 30, 40]  # f0, f5, f10, f15, f20 in natural order


def test_import_with_actions_and_instructions(src, tmp_path):
    acts = tmp_path / "acts"
    acts.mkdir()
    np.save(acts / "clip0.npy", np.ones((5, 2)))  # per transition: padded with a zero row
    np.savetxt(acts / "clip1.csv", np.ones((8, 2)), delimiter=",")
    np.save(acts / "frames3.npy", np.ones((5, 2)))
    instr = tmp_path / "instr.csv"
    instr.write_text("name,instruction\nclip0,go left\nclip1,go right\nframes3,stay\nghost,unused\n")
    rep = import_folder(src, tmp_path / "out", size=16, actions=acts, instructions=instr, progress=False)
    assert any("ghost" in n for n in rep.notes)
    idx = read_index(tmp_path / "out")
    (e,) = [e for e in idx["splits"]["train"]["episodes"] if e["name"] == "clip0"]
    ep = load_episode(tmp_path / "out" / e["file"])
    assert ep.instruction == "go left" and ep.actions.shape == (6, 2) and ep.actions[-1].tolist() == [0, 0]
    np.save(acts / "clip0.npy", np.ones((3, 2)))
    with pytest.raises(DataError, match=r"clip0.npy: actions of shape \[3, 2\]"):
        import_folder(src, tmp_path / "out2", size=16, actions=acts, progress=False)
    assert not (tmp_path / "out2" / "index.json").exists()  # nothing half-written is left


def test_bad_video_error_or_excluded(src, tmp_path, capsys):
    (src / "broken.mp4").write_bytes(b"not a video")
    (src / "readme.txt").write_text("hello")
    with pytest.raises(DataError, match="broken.mp4: cannot read video"):
        import_folder(src, tmp_path / "out", size=16, progress=False)
    rc = main(["data", "import", str(src), "--out", str(tmp_path / "out"), "--size", "16", "--skip-bad"])
    out = capsys.readouterr().out
    assert rc == 0 and "excluded 1 episodes" in out and "broken.mp4" in out and "readme.txt" in out
    rc = main(["data", "import", str(tmp_path / "missing"), "--out", str(tmp_path / "o")])
    assert rc == 2 and "missing: not a folder" in capsys.readouterr().err


def test_instruction_files(tmp_path):
    j = tmp_path / "i.json"
    j.write_text(json.dumps({"a": "x"}))
    assert read_instructions(j) == {"a": "x"}
    j.write_text(json.dumps(["a"]))
    with pytest.raises(DataError, match="i.json: expected a JSON object"):
        read_instructions(j)
    c = tmp_path / "i.csv"
    c.write_text("a,one\nb,two\n")
    assert read_instructions(c) == {"a": "one", "b": "two"}
