"""`lpwm demo --quick`: the whole chain (data, training through the Trainer, evaluation against
the copy-last baseline, pictures, videos, report) runs and leaves every file it promises."""
from __future__ import annotations

import json

import pytest
import torch

from lpwm.cli import main as lpwm_main
from lpwm.demo import DemoPlan, _make_data

torch.set_num_threads(1)


def test_quick_demo_end_to_end(tmp_path, capsys):
    out = tmp_path / "demo"
    rc = lpwm_main(["demo", "--out", str(out), "--quick", "--steps", "2", "--no-progress"])
    assert rc == 0
    printed = capsys.readouterr().out
    run = out / "run"
    report = run / "report.html"
    assert f"report: {report.resolve()}" in printed and "copy last frame" in printed
    res = json.loads((run / "eval.json").read_text())
    assert res["step"] == 2 and res["cond"] == 4 and res["pred"] == 8
    for method in ("model", "copy_last"):
        assert res[method]["psnr"]["frames"] == res["predicted_frames"] > 0
    for path in (run / "viz" / "decomposition.png", run / "videos" / "rollout.gif",
                 run / "videos" / "rollout.mp4", run / "checkpoints" / "index.json"):
        assert path.is_file() and path.stat().st_size > 0, path
    page = report.read_text()
    assert "<svg" in page and "copy last frame" in page and "data:image/gif;base64," in page


def test_demo_reuses_its_dataset(tmp_path):
    plan = DemoPlan(episodes=10, frames=12)
    said = []
    _make_data(plan, tmp_path / "data", 32, said.append)
    _make_data(plan, tmp_path / "data", 32, said.append)
    assert said[0].startswith("[1/5] generating") and said[1].startswith("[1/5] reusing")
    _make_data(plan, tmp_path / "data", 16, said.append)
    assert said[2].startswith("[1/5] generating")  # another image size: made again


@pytest.mark.parametrize("args, message", [
    (["--minutes", "0"], "--minutes 0"),
    (["--episodes", "3"], "at least 10"),
    (["--steps", "0"], "--steps 0"),
    (["--frames", "5"], "at least 12 frames"),
    (["--preset", "nope"], "unknown preset 'nope'"),
])
def test_demo_bad_arguments(tmp_path, capsys, args, message):
    assert lpwm_main(["demo", "--out", str(tmp_path / "d")] + args) == 2
    assert message in capsys.readouterr().err


def test_demo_help(capsys):
    with pytest.raises(SystemExit) as e:
        lpwm_main(["demo", "--help"])
    assert e.value.code == 0 and "--minutes" in capsys.readouterr().out


def test_busy_machine_trains_with_fewer_threads(monkeypatch):
    from lpwm.demo import choose_threads

    before = torch.get_num_threads()
    monkeypatch.setattr("os.cpu_count", lambda: 4)
    try:
        torch.set_num_threads(4)
        monkeypatch.setattr("os.getloadavg", lambda: (2.6, 0.0, 0.0))
        said = []
        assert choose_threads(said.append) == 1 and torch.get_num_threads() == 1
        assert "busy" in said[0]
        torch.set_num_threads(4)
        monkeypatch.setattr("os.getloadavg", lambda: (0.2, 0.0, 0.0))
        assert choose_threads(said.append) == 4 and len(said) == 1  # idle: unchanged, silent
    finally:
        torch.set_num_threads(before)


def test_default_demo_fine_tunes_the_shipped_weights(tmp_path):
    """The default plan starts from lpwm/assets/demo-tiny, which fits the tiny-v1 preset exactly
    and is a trained model (its weights are not the random initialisation)."""
    from safetensors.torch import load_file

    from lpwm.demo import FINETUNE_LR, demo_config, pretrained_weights
    from lpwm.models import build_model
    from lpwm.presets import get_preset

    cfg = demo_config(DemoPlan(), tmp_path / "data")
    assert cfg.train.init_from == str(pretrained_weights()) and cfg.train.lr == FINETUNE_LR
    state = load_file(cfg.train.init_from)
    torch.manual_seed(cfg.train.seed)
    model = build_model(get_preset("tiny-v1").model)
    own = {k: v.clone() for k, v in model.state_dict().items()}  # the random initialisation
    assert set(state) == set(own) and all(state[k].shape == own[k].shape for k in own)
    model.load_state_dict(state)  # strict
    assert any(not torch.equal(state[k], own[k]) for k in own)
    scratch = demo_config(DemoPlan(pretrained=False), tmp_path / "data")
    assert scratch.train.init_from == "" and scratch.train.lr == get_preset("tiny").train.lr
    quick = demo_config(DemoPlan(quick=True), tmp_path / "data")
    assert quick.train.init_from == ""  # the micro model has no shipped weights
