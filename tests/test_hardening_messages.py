"""Broken or hostile records and outputs that cannot be written give one line naming the file
and the problem: state.json, checkpoint index.json, policy.json, metrics.jsonl and eval.json,
generate's inputs and sizes, eval's arguments, and outputs in unwritable places."""
from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
import torch
from test_eval import make_micro_run
from train_standin import StandInModel, make_trainer, standin_config

from lpwm.cli import main as lpwm_main
from lpwm.data.generators.balls import tiny_dataset
from lpwm.train.checkpoint import CheckpointError, find_checkpoint

torch.set_num_threads(1)


def _cli(argv, capsys) -> tuple[int, str]:
    rc = lpwm_main(argv)
    out = capsys.readouterr()
    return rc, out.out + out.err


def _one_error(text: str) -> str:
    lines = [line for line in text.splitlines() if "error" in line]
    assert len(lines) == 1 and "Traceback" not in text, text
    return lines[0]


@pytest.fixture(scope="module")
def micro(tmp_path_factory):
    """(a run folder of the micro model, a dataset it fits with train and test splits)."""
    base = tmp_path_factory.mktemp("messages")
    data = tiny_dataset(base / "data", episodes=4, frames=12, image_size=32,
                        split_fracs=(0.5, 0, 0.5))
    return make_micro_run(base / "run"), data


def _copy_run(run: Path, to: Path) -> Path:
    import shutil

    shutil.copytree(run, to)
    return to


def _edit_state(run: Path, edit) -> Path:
    state_path = find_checkpoint(run) / "state.json"
    state = json.loads(state_path.read_text())
    edit(state)
    state_path.write_text(json.dumps(state))
    return state_path


# ------------------------------------------------------------------------ 10. state.json

STATE_EDITS = {
    "step is text": (lambda s: s.update(step="abc"), "field 'step': expected an integer"),
    "no step": (lambda s: s.pop("step"), "field 'step' is missing"),
    "no files": (lambda s: s.pop("files"), "field 'files' is missing"),
    "no sha": (lambda s: s["files"]["model.safetensors"].pop("sha256"),
               "field 'files.model.safetensors.sha256' is missing"),
    "config is text": (lambda s: s.update(config="x"), "field 'config': expected an object"),
    "config of a wrong type": (lambda s: s["config"]["model"]["particles"].update(image_size="x"),
                               "model.particles.image_size: expected an integer"),
}


@pytest.mark.parametrize("case", sorted(STATE_EDITS))
def test_a_broken_state_json_is_named_by_eval_generate_viz_and_init_from(micro, tmp_path, case,
                                                                         capsys):
    edit, expected = STATE_EDITS[case]
    run, data = micro
    run = _copy_run(run, tmp_path / "run")
    state_path = _edit_state(run, edit)
    out = tmp_path / "out"
    for argv in (["eval", str(run), "--data", str(data), "--cond", "2", "--pred", "2", "--no-lpips"],
                 ["generate", str(run), "--data", str(data), "--cond", "2", "--horizon", "2",
                  "--out", str(out / "v.gif")],
                 ["viz", str(run), "--data", str(data), "--out", str(out / "v.png")]):
        rc, text = _cli(argv, capsys)
        line = _one_error(text)
        assert rc == 2 and str(state_path) in line and expected in line, (argv[0], line)
    if not case.startswith("config"):  # train.init_from reads the weights, not the config
        with pytest.raises(CheckpointError, match=expected.split(":")[0]):
            make_trainer(tmp_path / "new", standin_config(steps=2, init_from=str(run)))


def test_a_state_json_that_is_not_utf8_is_named(micro, tmp_path, capsys):
    run, data = micro
    run = _copy_run(run, tmp_path / "run")
    (find_checkpoint(run) / "state.json").write_bytes(b'{"step": "\xff\xfe"}')
    rc, text = _cli(["eval", str(run), "--data", str(data), "--cond", "2", "--pred", "2"], capsys)
    assert rc == 2 and "state.json: not UTF-8 text" in _one_error(text)


RESUME_EDITS = {
    "no data position": (lambda s: s.pop("data"), "field 'data' is missing"),
    "data index is text": (lambda s: s["data"].update(index="x"), "field 'index': expected an integer"),
    "rng is text": (lambda s: s.update(rng="x"), "field 'rng': expected a list"),
    "optimizer structure": (lambda s: s.update(optim_structure={"state": {"__tensor__": "t999"}}),
                            "missing tensor 't999'"),
}


@pytest.mark.parametrize("case", sorted(RESUME_EDITS))
def test_a_broken_state_json_is_named_by_train_resume(tmp_path, case, capsys, monkeypatch):
    edit, expected = RESUME_EDITS[case]
    run = tmp_path / "run"
    make_trainer(run, standin_config(steps=2)).fit()
    state_path = _edit_state(run, edit)
    monkeypatch.setattr("lpwm.models.build_model", lambda cfg: StandInModel())
    monkeypatch.setattr("lpwm.train.trainer.Trainer._datasets",
                        lambda self, *a: (_tiny_windows(), None, _tiny_collate()))
    monkeypatch.setattr("lpwm.train.trainer.Trainer._check_data_fits", lambda self, frames: None)
    rc, text = _cli(["train", "--resume", str(run), "--steps", "4", "--no-progress"], capsys)
    line = _one_error(text)
    assert rc == 2 and str(state_path) in line and expected in line


def _tiny_windows():
    from train_standin import TinyWindows

    return TinyWindows()


def _tiny_collate():
    from train_standin import tiny_collate

    return tiny_collate


# ------------------------------------------------------------------- checkpoints/index.json


@pytest.mark.parametrize("index, expected", [
    ('{"last": "x"}', "field 'last': expected an object"),
    ('{"last": {"dir": 3, "step": 1}}', "last.dir: expected a relative path"),
    ('{"last": {"dir": "step_1"}}', "field 'step' is missing"),
    ('{"last": ', "not valid JSON"),
    ('[1, 2]', "expected a JSON object"),
])
def test_a_broken_checkpoint_index_is_named(micro, tmp_path, index, expected, capsys):
    run, data = micro
    run = _copy_run(run, tmp_path / "run")
    (run / "checkpoints" / "index.json").write_text(index)
    rc, text = _cli(["eval", str(run), "--data", str(data), "--cond", "2", "--pred", "2"], capsys)
    line = _one_error(text)
    assert rc == 2 and "checkpoints/index.json" in line and expected in line
    rc, text = _cli(["policy", "train", str(run), "--data", str(data), "--out",
                     str(tmp_path / "policy")], capsys)
    assert rc == 2 and expected in _one_error(text)


# ------------------------------------------------------------------------ policy.json


def _policy(folder: Path) -> Path:
    from lpwm.policy.store import save_policy

    fields = {"gcbc": {}, "image_size": 8, "n_views": 1, "action_dim": 2, "train": {},
              "optim": {"loss": "mse"}}
    save_policy(folder, "gcbc", {"gcbc": {"w": torch.ones(2)}}, fields)
    return folder / "policy.json"


@pytest.mark.parametrize("edit, expected", [
    (lambda m: m.pop("files"), "field 'files' is missing"),
    (lambda m: m["files"].update(gcbc="x"), "files.gcbc: expected an object, got a string"),
    (lambda m: m.pop("train"), "field 'train' is missing"),
    (lambda m: m.update(image_size="8"), "field 'image_size': expected an integer"),
    (lambda m: m.pop("gcbc"), "field 'gcbc' is missing"),
])
def test_a_broken_policy_json_is_named(tmp_path, edit, expected, capsys):
    path = _policy(tmp_path / "policy")
    meta = json.loads(path.read_text())
    edit(meta)
    path.write_text(json.dumps(meta))
    rc, text = _cli(["policy", "eval", str(path.parent), "--env", "pusher", "--episodes", "1"],
                    capsys)
    line = _one_error(text)
    assert rc == 2 and str(path) in line and expected in line
    path.write_bytes(b"\xff{")
    rc, text = _cli(["policy", "eval", str(path.parent), "--env", "pusher", "--episodes", "1"],
                    capsys)
    assert rc == 2 and "policy.json: not UTF-8 text" in _one_error(text)


# ----------------------------------------------------------- metrics.jsonl and eval.json


def test_report_survives_broken_metrics_and_eval_files_and_lists_them(tmp_path, capsys):
    run = tmp_path / "run"
    run.mkdir()
    with open(run / "metrics.jsonl", "wb") as f:
        f.write(b'{"kind": "train", "step": 1, "loss": 2.0}\n')
        f.write(b'{"kind": "train", "step": 2, "loss": \xff\xfe}\n')  # not UTF-8
        f.write(b'{"kind": "train", "step": "abc", "loss": 1.0}\n')
        f.write(b'{"kind": "train", "step": true, "loss": 1.0}\n')
        f.write(b'["not", "an", "object"]\n')
        f.write(b'{"kind": "train", "step": 3, "loss": 1.5}\n')
        f.write(b'{"kind": "train", "st')  # a line being written
    for name, res in (("eval.json", {"lpwm_eval": 1, "cond": "x"}),
                      ("eval2.json", {"lpwm_eval": 1, "clips": 1, "cond": 2, "pred": 1,
                                      "predicted_frames": 1, "model": {"psnr": {"mean": "x"}},
                                      "copy_last": {}})):
        (run / name).write_text(json.dumps(res))
    rc, text = _cli(["report", str(run)], capsys)
    assert rc == 0 and "Traceback" not in text
    page = (run / "report.html").read_text()
    for expected in ("line 2: not UTF-8 text", "step &#x27;abc&#x27;, not an integer",
                     "step True, not an integer", "line 5: expected a JSON object",
                     "line 7: not valid JSON", "eval.json: field &#x27;cond&#x27;: expected an integer",
                     "eval2.json: field &#x27;model.psnr.mean&#x27;: expected a number"):
        assert expected in page, expected
    assert page.count("<polyline") >= 1  # the good records (steps 1 and 3) are still drawn


# ------------------------------------------------------------------------ 8. generate


def _action_run(tmp_path: Path) -> tuple[Path, Path]:
    from lpwm.data.format import Episode, write_dataset
    from lpwm.data.generators.balls import tiny_episodes

    rng = np.random.default_rng(0)
    eps = [Episode(frames=ep.frames, actions=rng.normal(size=(12, 2)).astype(np.float32))
           for ep in tiny_episodes(3, 12, 32, seed=2)]
    data = write_dataset(tmp_path / "data", {"train": eps[:1], "test": eps[1:]})
    return make_micro_run(tmp_path / "run", world={"action_dim": 2}), data


@pytest.mark.parametrize("value", [np.nan, np.inf])
def test_generate_refuses_non_finite_actions(tmp_path, value, capsys):
    run, data = _action_run(tmp_path)
    acts = np.ones((9, 2), np.float32)
    acts[4, 1] = value
    np.save(tmp_path / "a.npy", acts)
    out = tmp_path / "v.gif"
    rc, text = _cli(["generate", str(run), "--data", str(data), "--cond", "2", "--horizon", "8",
                     "--actions", str(tmp_path / "a.npy"), "--out", str(out)], capsys)
    line = _one_error(text)
    assert rc == 2 and "non-finite" in line and "row 4, column 1" in line and not out.exists()


def test_generate_refuses_a_runaway_horizon_before_loading_anything(tmp_path, capsys):
    rc, text = _cli(["generate", str(tmp_path / "no-run"), "--cond", "1", "--horizon", "100000",
                     "--out", str(tmp_path / "v.gif")], capsys)
    line = _one_error(text)
    assert rc == 2 and "--horizon 100000" in line and "--force" in line


def test_generate_estimates_the_video_size(micro, tmp_path, capsys, monkeypatch):
    import lpwm.eval.cli as eval_cli
    from lpwm.eval.generate import video_bytes

    run, data = micro
    monkeypatch.setattr(eval_cli, "MAX_VIDEO_GIB", video_bytes(10, 3, 32) / 2 ** 30 / 2)
    argv = ["generate", str(run), "--data", str(data), "--cond", "2", "--horizon", "8",
            "--out", str(tmp_path / "v.gif")]
    rc, text = _cli(argv, capsys)
    assert rc == 2 and "--force" in _one_error(text) and not (tmp_path / "v.gif").exists()
    rc, text = _cli(argv + ["--force"], capsys)
    assert rc == 0 and (tmp_path / "v.gif").is_file()
    # the estimate covers what the composed video really takes
    from PIL import Image

    with Image.open(tmp_path / "v.gif") as im:
        width, height = im.size
    assert 10 * width * height * 3 <= video_bytes(10, 3, 32)


# ------------------------------------------------------------------------ 14. eval --cond 0


@pytest.mark.parametrize("flag", ["--cond", "--pred"])
def test_eval_says_which_argument_is_too_small(micro, flag, capsys):
    run, data = micro
    argv = {"--cond": "2", "--pred": "2"}
    argv[flag] = "0"
    rc, text = _cli(["eval", str(run), "--data", str(data), "--cond", argv["--cond"],
                     "--pred", argv["--pred"]], capsys)
    line = _one_error(text)
    assert rc == 2 and f"{flag} 0: must be >= 1" in line and "1000000000" not in line


# ------------------------------------------------------------- 12. outputs that cannot be written


def test_outputs_in_unwritable_places_are_refused_before_the_work(micro, tmp_path, capsys,
                                                                   monkeypatch):
    import lpwm.eval.protocol as protocol

    run, data = micro
    blocker = tmp_path / "a-file"
    blocker.write_text("not a folder")  # what is inside it cannot be created (as read-only)

    def must_not_run(*args, **kwargs):
        raise AssertionError("evaluated although the output cannot be written")

    monkeypatch.setattr(protocol, "evaluate", must_not_run)
    for argv in (["eval", str(run), "--data", str(data), "--cond", "2", "--pred", "2",
                  "--out", str(blocker / "eval.json")],
                 ["generate", str(run), "--data", str(data), "--cond", "2", "--horizon", "2",
                  "--out", str(blocker / "v.gif")],
                 ["viz", str(run), "--data", str(data), "--out", str(blocker / "v.png")],
                 ["report", str(run), "--out", str(blocker / "report.html")]):
        rc, text = _cli(argv, capsys)
        line = _one_error(text)
        assert rc == 2 and str(blocker) in line and "cannot write there" in line, (argv[0], line)


def test_a_full_disk_while_writing_a_video_or_report_is_one_line(micro, tmp_path, capsys,
                                                                  monkeypatch):
    import errno

    import lpwm.utils

    run, data = micro
    real = lpwm.utils.atomic_write_bytes

    def full(path, data_bytes):
        raise OSError(errno.ENOSPC, "No space left on device", str(path))

    monkeypatch.setattr("lpwm.viz.report.atomic_write_bytes", full)
    rc, text = _cli(["report", str(run)], capsys)
    assert rc == 2 and "No space left on device" in _one_error(text)
    monkeypatch.setattr("lpwm.viz.report.atomic_write_bytes", real)

    import imageio.v3 as iio

    def full_imwrite(path, *args, **kwargs):
        Path(path).write_bytes(b"GIF89a")  # part of the file, then the disk is full
        raise OSError(errno.ENOSPC, "No space left on device")

    monkeypatch.setattr(iio, "imwrite", full_imwrite)
    out = tmp_path / "v.gif"
    rc, text = _cli(["generate", str(run), "--data", str(data), "--cond", "2", "--horizon", "2",
                     "--out", str(out)], capsys)
    assert rc == 2 and "No space left on device" in _one_error(text)
    assert not out.exists() and not list(tmp_path.glob(".v.tmp*"))
