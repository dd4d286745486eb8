"""benchmarks/time_to_quality.py: its options, recipes and verdict (the benchmark itself trains for
minutes and is not run here)."""
import pytest
from policy_micro import load_script

from lpwm.presets import get_preset


@pytest.fixture(scope="module")
def ttq():
    return load_script("time_to_quality", "benchmarks")


def test_every_recipe_names_a_preset_of_its_image_size(ttq):
    for recipe, by_size in ttq.RECIPES.items():
        for size, name in by_size.items():
            assert get_preset(name).model.particles.image_size == size, (recipe, size, name)
    assert ttq.RECIPES["default"] == {32: "tiny", 64: "small"}


def test_options_are_checked(ttq, capsys):
    args = ttq.parse_args(["--steps", "700", "--points", "2"])
    assert args.steps == 700 and args.points == 2 and args.recipe == "default"
    for bad, says in ((["--steps", "1", "--points", "2"], "fewer than --points"),
                      (["--worlds", "sprites,nope"], "unknown nope"),
                      (["--minutes", "0"], "--minutes must be > 0")):
        with pytest.raises(SystemExit):
            ttq.parse_args(bad)
        assert says in capsys.readouterr().err


def test_met_needs_both_metrics_above_copy_last_and_nine_tenths_found(ttq):
    row = dict(psnr=20.0, copy_psnr=19.0, ssim=0.6, copy_ssim=0.5, found=0.9)
    assert ttq.met(row)
    assert not ttq.met({**row, "ssim": 0.4})
    assert not ttq.met({**row, "psnr": 18.0})
    assert not ttq.met({**row, "found": 0.89})
    assert not ttq.met({**row, "found": None})  # a model without particles
    old_row = {**row, "world": "sprites", "size": 32, "step": 700, "train_min": 10.0,
               "cpu_min": 16.0, "val_elbo": 6.2, "active": 4.8, "objects": 3.9, "fg_iou": 0.43}
    line = ttq.format_row({**old_row, "kept": 0.63})
    assert line.startswith("| sprites | 32 | 700 |") and "90%" in line and line.endswith("| yes |")
    assert line.count("|") == ttq.HEADER.count("|") and "| 90% | 63% | 4.8 / 3.9 |" in line
    # rows written before the kept and ctx KL columns existed still print
    assert "| 90% | n/a | 4.8 / 3.9 | 0.43 | n/a | yes |" in ttq.format_row(old_row)
    assert "| 0.43 | 0.012 | yes |" in ttq.format_row({**old_row, "ctx_kl": 0.0123})


def test_last_train_value_reads_the_last_train_record(ttq, tmp_path):
    import json
    lines = [{"kind": "train", "step": 10, "loss_kl_context": 3.0},
             {"kind": "val", "step": 10, "loss_kl_context": 9.0},
             {"kind": "train", "step": 20, "loss_kl_context": 0.01}]
    (tmp_path / "metrics.jsonl").write_text("\n".join(json.dumps(r) for r in lines)
                                            + '\n{"kind": "tra')  # cut short by a crash
    assert ttq.last_train_value(tmp_path, "loss_kl_context") == 0.01
    assert ttq.last_train_value(tmp_path, "nope") is None
    assert ttq.last_train_value(tmp_path / "missing", "loss_kl_context") is None


def test_reconstruction_scores_are_those_of_the_predicted_frames(ttq, tmp_path):
    """The ceiling column: encode and render frames cond..cond+pred-1 of each test clip, scored
    by hand (numpy PSNR) against the same frames."""
    import numpy as np
    import torch
    from test_eval import load_micro, make_micro_run, split_clips

    from lpwm.data.generators.balls import tiny_dataset

    data = tiny_dataset(tmp_path / "data", episodes=6, frames=12, image_size=32, seed=3,
                        split_fracs=(0.5, 0.0, 0.5))
    model, _ = load_micro(make_micro_run(tmp_path / "run"))
    p, s = ttq.reconstruction_scores(model, data, eval_episodes=0, cond=2, pred=10)
    x = split_clips(data, 12)[:, 2:12]
    with torch.no_grad():
        enc = model.encode(x, deterministic=True)
        rec = model.to_rgb(model.decode_selected(enc.state, enc.render_idx).rec)
    a, b = rec.flatten(0, 1).numpy(), x.flatten(0, 1).numpy()
    mse = ((np.clip(a, 0, 1) - b) ** 2).reshape(len(a), -1).mean(1)
    assert p == pytest.approx(float((10 * np.log10(1 / (mse + 1e-8))).mean()), abs=1e-3)
    assert 0 < s < 1
    assert ttq.reconstruction_scores(object(), data, 0) == (None, None)  # no particles: no ceiling
