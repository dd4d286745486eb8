"""The training product: DDP on CPU, exact resume (also after SIGKILL), the NaN guard,
atomic checkpoints and the `lpwm train` command. The trainer's mechanics run on the small
stand-in model and data of tests/train_standin.py (fast, and with the same RNG use as a VAE);
`lpwm train` itself trains the real model on a generated dataset."""
from __future__ import annotations

import json
import os
import pickle
import random
import signal
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import torch
from safetensors.torch import load_file
from train_standin import (
    KILL_STEP,
    StandInModel,
    TinyWindows,
    make_trainer,
    standin_config,
    tiny_collate,
)

import lpwm.train.checkpoint as ck
from lpwm.cli import main as lpwm_main
from lpwm.config import ConfigError
from lpwm.train.trainer import NonFiniteLossError

HERE = Path(__file__).parent
torch.set_num_threads(1)


def _env() -> dict[str, str]:
    # tests/ first, then whatever put the lpwm under test on the path
    path = os.pathsep.join(p for p in (str(HERE), os.environ.get("PYTHONPATH", "")) if p)
    env = dict(os.environ, OMP_NUM_THREADS="1", PYTHONPATH=path)
    for name in ("RANK", "WORLD_SIZE", "LOCAL_RANK", "MASTER_ADDR", "MASTER_PORT"):
        env.pop(name, None)
    return env


def _assert_same_state(a: dict, b: dict) -> None:
    assert a.keys() == b.keys()
    for k in a:
        assert torch.equal(a[k], b[k]), f"{k} differs"


def _assert_same_optim(a: torch.optim.Optimizer, b: torch.optim.Optimizer) -> None:
    sa, sb = a.state_dict(), b.state_dict()
    assert sa["param_groups"] == sb["param_groups"]
    for i in sa["state"]:
        _assert_same_state(sa["state"][i], sb["state"][i])


def _uninterrupted(tmp_path: Path, **train):
    trainer = make_trainer(tmp_path / "reference", standin_config(**train))
    trainer.fit()
    return trainer


# --------------------------------------------------------------------------------------- DDP


def test_ddp_two_cpu_processes_keep_identical_replicas(tmp_path):
    cmd = [sys.executable, "-m", "torch.distributed.run", "--standalone", "--nproc_per_node",
           "2", str(HERE / "train_standin.py"), "ddp", str(tmp_path)]
    proc = subprocess.run(cmd, env=_env(), capture_output=True, text=True, timeout=120)
    assert proc.returncode == 0, proc.stdout[-3000:] + proc.stderr[-3000:]
    info = [json.loads((tmp_path / f"rank{r}.json").read_text()) for r in (0, 1)]
    assert [i["world_size"] for i in info] == [2, 2] and [i["step"] for i in info] == [4, 4]
    assert not set(info[0]["shard"]) & set(info[1]["shard"])  # each process its own windows
    w0, w1 = (load_file(str(tmp_path / f"rank{r}.safetensors")) for r in (0, 1))
    _assert_same_state(w0, w1)
    # rank 0 wrote the run folder, with one RNG state per process in the checkpoint
    last = ck.CheckpointManager(tmp_path / "run" / "checkpoints").load("last")
    assert last.step == 4 and len(last.meta["rng"]) == 2
    _assert_same_state(last.model_state, w0)


# ------------------------------------------------------------------------------------ resume


def test_stop_and_resume_is_exact(tmp_path):
    train = dict(grad_accum=2, warmup_steps=2)
    reference = _uninterrupted(tmp_path, steps=6, **train)

    first = make_trainer(tmp_path / "run", standin_config(steps=3, **train))
    assert first.fit().step == 3  # stopped mid-epoch (6 of 5+5 batches), after the warmup
    resumed = make_trainer(tmp_path / "run", resume=True, steps=6)
    assert resumed.step == 3 and resumed.stream.state_dict() == {"epoch": 1, "index": 2}
    result = resumed.fit()

    assert result.step == 6 and result.reason == "done"
    _assert_same_state(reference.model.state_dict(), resumed.model.state_dict())
    _assert_same_optim(reference.optimizer, resumed.optimizer)
    assert reference.model.warmup_calls == first.model.warmup_calls == 4
    assert resumed.model.warmup_calls == 0
    run = tmp_path / "run"
    assert json.loads((run / "config.json").read_text())["train"]["steps"] == 6
    notes = [json.loads(line) for line in (run / "metrics.jsonl").read_text().splitlines()]
    assert any("train.steps: 3 -> 6" in n.get("message", "") for n in notes)


def test_sigkill_during_checkpoint_then_resume_is_exact(tmp_path):
    run = tmp_path / "run"
    proc = subprocess.run([sys.executable, str(HERE / "train_standin.py"), "kill", str(run)],
                          env=_env(), capture_output=True, text=True, timeout=120)
    assert proc.returncode == -9, proc.stderr[-3000:]
    ckpts = run / "checkpoints"
    assert ck.CheckpointManager(ckpts).index()["last"]["step"] == KILL_STEP - 2
    assert any(p.name.startswith(".tmp-") for p in ckpts.iterdir())  # the half-written one

    resumed = make_trainer(run, resume=True)
    assert resumed.step == KILL_STEP - 2
    resumed.fit()
    reference = _uninterrupted(tmp_path, steps=6)
    _assert_same_state(reference.model.state_dict(), resumed.model.state_dict())
    _assert_same_optim(reference.optimizer, resumed.optimizer)
    assert not any(p.name.startswith(".tmp-") for p in ckpts.iterdir())


# ---------------------------------------------------------------------------------- NaN guard


def test_nan_guard_stops_at_the_step_naming_the_terms(tmp_path):
    trainer = make_trainer(tmp_path / "run", standin_config(steps=10),
                           model=StandInModel(nan_at_call=5))
    with pytest.raises(NonFiniteLossError) as err:
        trainer.fit()
    message = str(err.value)
    assert "step 5" in message and "kl" in message and "(step 4)" in message
    assert err.value.step == 5 and err.value.terms["kl"] == float("inf")
    last = ck.CheckpointManager(tmp_path / "run" / "checkpoints").load("last")
    assert last.step == 4
    assert all(torch.isfinite(t).all() for t in last.model_state.values())
    records = [json.loads(line) for line in (tmp_path / "run" / "metrics.jsonl").read_text().split("\n")
               if line]
    assert records[-1]["kind"] == "nonfinite" and records[-1]["step"] == 5


def test_nan_in_the_loss_alone_is_caught_at_the_next_sync(tmp_path):
    # logs stay finite, so only the device-side check (at log step 6) can see step 5; the
    # per-step check before backward is off, as on a GPU
    cfg = standin_config(steps=10, log_every=3, ckpt_every=4)
    trainer = make_trainer(tmp_path / "run", cfg,
                           model=StandInModel(nan_at_call=5, nan_in_logs=False))
    trainer._check_each_step = False
    with pytest.raises(NonFiniteLossError, match=r"step 5: .*loss=nan.*\(step 4\)"):
        trainer.fit()
    assert trainer.step == 6
    assert ck.CheckpointManager(tmp_path / "run" / "checkpoints").index()["last"]["step"] == 4


# --------------------------------------------------------------------------- stop requests


def test_time_limit_and_sigterm_stop_after_a_checkpoint(tmp_path):
    trainer = make_trainer(tmp_path / "a", standin_config(steps=10, max_minutes=1e-9))
    result = trainer.fit()
    assert (result.step, result.reason) == (1, "time limit (train.max_minutes)")
    assert ck.CheckpointManager(tmp_path / "a" / "checkpoints").index()["last"]["step"] == 1

    previous = signal.getsignal(signal.SIGTERM)
    trainer = make_trainer(tmp_path / "b", standin_config(steps=10),
                           model=StandInModel(sigterm_at_call=3))
    result = trainer.fit()
    assert (result.step, result.reason) == (3, "SIGTERM")
    assert ck.CheckpointManager(tmp_path / "b" / "checkpoints").index()["last"]["step"] == 3
    assert signal.getsignal(signal.SIGTERM) is previous


# ------------------------------------------------------------------------------- checkpoints


def _trained_pair(steps: int = 2):
    torch.manual_seed(0)
    model = StandInModel()
    opt = torch.optim.Adam(model.parameters(), lr=1e-2, betas=(0.9, 0.999), eps=1e-6)
    cfg = standin_config()
    batch = tiny_collate([TinyWindows()[i] for i in range(2)])
    for _ in range(steps):
        opt.zero_grad()
        model.compute_loss(batch, cfg.loss)[0].backward()
        opt.step()
    return model, opt, cfg, batch


def test_checkpoint_round_trip_without_pickle(tmp_path, monkeypatch):
    model, opt, cfg, batch = _trained_pair()
    manager = ck.CheckpointManager(tmp_path / "ckpts")
    rng = ck.capture_rng()
    path = manager.save(2, model.state_dict(), opt.state_dict(),
                        {"config": cfg.to_dict(), "rng": [rng]})
    for name in (ck.MODEL_FILE, ck.OPTIM_FILE):  # safetensors: u64 header length, then JSON
        assert (path / name).read_bytes()[8:9] == b"{"

    def refuse(*args, **kwargs):
        raise AssertionError("a checkpoint was unpickled")

    monkeypatch.setattr(torch, "load", refuse)
    monkeypatch.setattr(pickle, "load", refuse)
    monkeypatch.setattr(pickle, "loads", refuse)
    back = manager.load("last")
    monkeypatch.undo()

    assert back.step == 2 and back.config == cfg.to_dict()
    _assert_same_state(model.state_dict(), back.model_state)
    model2 = StandInModel()
    opt2 = torch.optim.Adam(model2.parameters(), lr=1.0)
    model2.load_state_dict(back.model_state)
    opt2.load_state_dict(back.optim_state)
    _assert_same_optim(opt, opt2)
    assert opt2.param_groups[0]["betas"] == (0.9, 0.999)
    for m, o in ((model, opt), (model2, opt2)):  # both continue identically
        torch.manual_seed(1)
        o.zero_grad()
        m.compute_loss(batch, cfg.loss)[0].backward()
        o.step()
    _assert_same_state(model.state_dict(), model2.state_dict())


def test_rng_states_round_trip():
    state = ck.capture_rng()
    draws = (random.random(), np.random.rand(), torch.rand(3))
    ck.restore_rng(json.loads(json.dumps(state)))
    again = (random.random(), np.random.rand(), torch.rand(3))
    assert draws[:2] == again[:2] and torch.equal(draws[2], again[2])


def test_failed_save_leaves_previous_checkpoint_and_no_debris(tmp_path, monkeypatch):
    model, opt, cfg, _ = _trained_pair(1)
    manager = ck.CheckpointManager(tmp_path / "ckpts")
    first = manager.save(1, model.state_dict(), opt.state_dict(), {"config": {}})

    def crash(tmp, final):
        raise OSError("disk full")

    monkeypatch.setattr(ck, "_publish", crash)
    with pytest.raises(OSError, match="disk full"):
        manager.save(2, model.state_dict(), opt.state_dict(), {"config": {}})
    monkeypatch.undo()
    assert manager.path("last") == first and manager.load("last").step == 1
    assert {p.name for p in manager.root.iterdir()} == {first.name, ck.INDEX_FILE}

    # a folder published just before a crash (never named by the index) is removed later
    orphan = manager.root / "step_00000003-dead00"
    orphan.mkdir()
    manager.save(4, model.state_dict(), opt.state_dict(), {"config": {}})
    assert not orphan.exists() and not first.exists()

    # a flipped byte is detected
    target = manager.path("last") / ck.MODEL_FILE
    data = bytearray(target.read_bytes())
    data[-1] ^= 0xFF
    target.write_bytes(bytes(data))
    with pytest.raises(ck.CheckpointError, match="SHA-256"):
        manager.load("last")


def test_last_best_elbo_and_best_lpips_slots(tmp_path):
    model, opt, _, _ = _trained_pair(1)
    manager = ck.CheckpointManager(tmp_path / "ckpts")
    save = lambda step, **m: manager.save(step, model.state_dict(), opt.state_dict(),  # noqa
                                          {"config": {}}, **m)
    a = save(1, val_loss=2.0, lpips=0.5)
    b = save(2, val_loss=1.0, lpips=0.6)
    c = save(3, val_loss=3.0)
    index = manager.index()
    assert index["last"]["dir"] == c.name and index["best_elbo"]["dir"] == b.name
    assert index["best_lpips"]["dir"] == a.name and index["best_elbo"]["value"] == 1.0
    save(4, lpips=0.1)
    assert not a.exists() and b.exists() and not c.exists()


# --------------------------------------------------------------------------------------- CLI


def _cli(argv, capsys) -> tuple[int, str]:
    rc = lpwm_main(["train", *argv])
    out = capsys.readouterr()
    return rc, out.out + out.err


def test_cli_help_and_bad_arguments(tmp_path, capsys):
    with pytest.raises(SystemExit) as e:
        lpwm_main(["train", "--help"])
    assert e.value.code == 0 and "--resume" in capsys.readouterr().out
    data = tmp_path / "data"
    data.mkdir()
    out = tmp_path / "busy"
    out.mkdir()
    (out / "notes.txt").write_text("mine")
    cases = [
        (["--preset", "nope", "--data", str(data), "--out", str(tmp_path / "r")],
         "unknown preset"),
        (["--preset", "tiny", "--data", str(tmp_path / "missing"), "--out", str(out)],
         "no such folder"),
        (["--preset", "tiny", "--data", str(data), "--out", str(out)], "exists and is not empty"),
        (["--preset", "tiny", "--data", str(data), "--out", str(out), "--overwrite"],
         "does not look like an lpwm run"),
        (["--preset", "tiny", "--data", str(data)], "--out"),
        (["--resume", str(out), "--preset", "tiny"], "cannot be combined"),
        (["--resume", str(out)], "not a run folder"),
        (["--preset", "tiny", "--data", str(data), "--out", str(tmp_path / "r"),
          "--set", "train.stepz=3"], "train.stepz"),
    ]
    for argv, expected in cases:
        rc, text = _cli(argv, capsys)
        assert rc != 0 and expected in text, (argv, rc, text)
    assert (out / "notes.txt").read_text() == "mine"


def test_cli_train_then_resume_on_a_real_dataset(tmp_path, capsys):
    from lpwm.data.generators.balls import tiny_dataset

    data = tiny_dataset(tmp_path / "data", episodes=10, frames=6, image_size=16)
    run = tmp_path / "run"
    sets = ["model.particles.image_size=16", "model.particles.n_particles=4",
            "model.particles.n_render=4", "model.world.horizon=2", "data.batch_size=2",
            "train.device=cpu", "train.ckpt_every=2", "train.eval_every=2", "train.log_every=1"]
    argv = ["--preset", "tiny-v1", "--data", str(data), "--out", str(run), "--steps", "4",
            "--no-progress"] + [a for s in sets for a in ("--set", s)]
    rc, text = _cli(argv, capsys)
    assert rc == 0, text
    for name in ("config.json", "run.json", "metrics.jsonl", "checkpoints/index.json",
                 "samples/data_00000000.png", "samples/model_00000004.png"):
        assert (run / name).is_file(), name
    assert any((run / "tb").iterdir())
    index = json.loads((run / "checkpoints" / "index.json").read_text())
    assert index["last"]["step"] == 4 and "best_elbo" in index
    rc, text = _cli(["--resume", str(run), "--steps", "6", "--no-progress"], capsys)
    assert rc == 0, text
    assert json.loads((run / "checkpoints" / "index.json").read_text())["last"]["step"] == 6
    rc, text = _cli(["--resume", str(run)], capsys)
    assert rc == 0 and "already at step 6" in text
    # data that does not fit the model config is refused before anything is written
    rc, text = _cli(argv[:-2 * len(sets)] + ["--out", str(tmp_path / "r2")], capsys)
    assert rc == 2 and "16x16" in text and not (tmp_path / "r2").exists()


# --------------------------------------------------------------------------- train.init_from


def test_init_from_starts_from_given_weights_and_rejects_misfits(tmp_path):
    from safetensors.torch import save_file

    first = _uninterrupted(tmp_path, steps=2)
    trained = {k: v.clone() for k, v in first.model.state_dict().items()}
    torch.manual_seed(123)
    fresh = StandInModel()  # other random weights: init_from must replace them
    assert any(not torch.equal(fresh.state_dict()[k], trained[k]) for k in trained)
    cfg = standin_config(steps=1, init_from=str(tmp_path / "reference"))
    # the weights right after construction, before any step
    trainer = make_trainer(tmp_path / "b", cfg, model=fresh)
    _assert_same_state(trainer.model.state_dict(), trained)

    file = tmp_path / "w.safetensors"  # a bare weights file works the same
    save_file({k: v.contiguous() for k, v in trained.items()}, str(file))
    torch.manual_seed(7)
    trainer = make_trainer(tmp_path / "c", standin_config(init_from=str(file)), model=StandInModel())
    _assert_same_state(trainer.model.state_dict(), trained)

    bad = dict(trained)
    bad.pop(next(iter(bad)))
    save_file({k: v.contiguous() for k, v in bad.items()}, str(tmp_path / "bad.safetensors"))
    with pytest.raises(ck.CheckpointError, match="train.init_from=.*1 missing"):
        make_trainer(tmp_path / "d", standin_config(init_from=str(tmp_path / "bad.safetensors")))
    with pytest.raises(ck.CheckpointError, match="no such"):
        make_trainer(tmp_path / "e", standin_config(init_from=str(tmp_path / "nowhere.safetensors")))


# ------------------------------------------------------------------ train.transparency_warmup


def test_progress_bar_shows_the_time_left_under_a_time_limit(tmp_path):
    import time

    from lpwm.train.monitor import RunMonitor

    mon = RunMonitor(tmp_path, enabled=True, start_step=0, total_steps=100_000, progress=True,
                     tensorboard=False)
    try:
        mon.show({"loss": 1.0})
        assert "time_left" not in (mon._bar.postfix or "")  # no limit: steps only
        mon.time_limit(time.monotonic(), 150.0)
        mon.show({"loss": 1.0})
        assert "time_left=2:2" in mon._bar.postfix  # 2:30 or 2:29 left
    finally:
        mon.close()


def test_data_goal_future_gives_the_training_windows_later_frames_as_goals(tmp_path):
    """data.goal=future / data.max_goal_dist reach the trainer's WindowDatasets (the reference's
    goal sampling for PandaPush and OGBench); bad values are refused by name."""
    from lpwm.data.generators.balls import tiny_dataset

    data = tiny_dataset(tmp_path / "data", episodes=10, frames=8, image_size=16)
    for goal, dist, want in (("future", 2, 2), ("future", 0, None), ("episode", 0, None)):
        cfg = standin_config(eval_every=2)
        cfg.data.path, cfg.data.goal, cfg.data.max_goal_dist = str(data), goal, dist
        trainer = make_trainer(tmp_path / f"run-{goal}-{dist}", cfg.validate(), train_data=None,
                               collate_fn=None)
        assert (trainer.val_data.goal_mode, trainer.val_data.max_goal_dist) == (goal, want)
        train = trainer.stream.loader.dataset
        assert (train.goal_mode, train.max_goal_dist) == (goal, want)
    cfg = standin_config()
    cfg.data.goal = "last"
    with pytest.raises(ConfigError, match="data.goal"):
        cfg.validate()
    cfg.data.goal, cfg.data.max_goal_dist = "future", -1
    with pytest.raises(ConfigError, match="data.max_goal_dist"):
        cfg.validate()


# ------------------------------------------------------------------ train.fast / train.bf16
