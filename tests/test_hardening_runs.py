"""Run folders: --overwrite deletes only runs, one writer at a time, a diverged run falls back to
its last good checkpoint and resumes with a new learning rate, the loss is checked before the
backward pass, a lost checkpoint index is rebuilt, and a full disk stops a run in one line."""
from __future__ import annotations

import errno
import json
import os
import signal
import subprocess
import sys
import textwrap
from pathlib import Path

import pytest
import torch
from train_standin import StandInModel, make_trainer, standin_config

import lpwm.train.checkpoint as ck
from lpwm.cli import main as lpwm_main
from lpwm.train.rundir import RunDirError
from lpwm.train.trainer import NonFiniteLossError

HERE = Path(__file__).parent
torch.set_num_threads(1)


def _cli(argv, capsys) -> tuple[int, str]:
    rc = lpwm_main(["train", *argv])
    out = capsys.readouterr()
    return rc, out.out + out.err


def _env() -> dict[str, str]:
    env = dict(os.environ, OMP_NUM_THREADS="1",
               PYTHONPATH=os.pathsep.join([str(HERE), os.environ.get("PYTHONPATH", "")]))
    for name in ("RANK", "WORLD_SIZE", "LOCAL_RANK", "MASTER_ADDR", "MASTER_PORT"):
        env.pop(name, None)
    return env


def _last_step(run: Path) -> int:
    return ck.CheckpointManager(run / "checkpoints").index()["last"]["step"]


# ------------------------------------------------------------------------- 4. --overwrite


def test_overwrite_refuses_a_folder_that_is_not_a_run(tmp_path, capsys):
    data = tmp_path / "data"
    data.mkdir()
    project = tmp_path / "project"
    (project / "src").mkdir(parents=True)
    (project / "config.json").write_text("{}")  # a config.json, but not a run's
    (project / "src" / "main.py").write_text("print('mine')")
    rc, text = _cli(["--preset", "tiny-v1", "--data", str(data), "--out", str(project),
                     "--overwrite"], capsys)
    assert rc == 2 and "does not look like an lpwm run" in text and "run.json" in text
    assert (project / "src" / "main.py").read_text() == "print('mine')"
    assert sorted(p.name for p in project.iterdir()) == ["config.json", "src"]  # no lock file


def test_overwrite_empties_a_run_and_starts_again(tmp_path):
    run = tmp_path / "run"
    make_trainer(run, standin_config(steps=2)).fit()
    marker = json.loads((run / "run.json").read_text())
    assert marker["format"] == "lpwm-run"
    (run / "eval.json").write_text("{}")  # what a user may have added to the run
    trainer = make_trainer(run, standin_config(steps=4), overwrite=True)
    assert not (run / "eval.json").exists() and not (run / "checkpoints").exists()
    trainer.fit()
    assert _last_step(run) == 4
    records = [json.loads(line) for line in (run / "metrics.jsonl").read_text().splitlines()]
    assert any("deleted the previous run" in r.get("message", "") for r in records)


# --------------------------------------------------------------------------- 5. the lock


def test_a_second_writer_of_a_run_is_refused(tmp_path):
    run = tmp_path / "run"
    first = make_trainer(run, standin_config(steps=2))  # holds the run's lock until fit ends
    before = (run / "config.json").read_text()
    for kwargs in ({}, {"overwrite": True}):
        with pytest.raises(RunDirError, match="another lpwm process .*pid"):
            make_trainer(run, standin_config(steps=2), **kwargs)
    assert (run / "config.json").read_text() == before and (run / "run.json").is_file()
    first.fit()
    with pytest.raises(RunDirError, match="exists and is not empty"):  # finished: not busy
        make_trainer(run, standin_config(steps=2))
    resumer = make_trainer(run, resume=True, steps=4)
    with pytest.raises(RunDirError, match="another lpwm process"):  # two resumes of one run
        make_trainer(run, resume=True)
    resumer.fit()
    assert _last_step(run) == 4


def test_the_lock_is_released_when_its_holder_is_killed(tmp_path, capsys):
    run = tmp_path / "run"
    make_trainer(run, standin_config(steps=2)).fit()
    holder = subprocess.Popen(
        [sys.executable, "-c", textwrap.dedent(f"""
            import sys, time
            from lpwm.safety import FolderLock
            lock = FolderLock({str(run)!r}).acquire()
            print("locked", flush=True)
            time.sleep(120)
        """)], env=_env(), stdout=subprocess.PIPE, text=True)
    try:
        assert holder.stdout.readline().strip() == "locked"
        rc, text = _cli(["--resume", str(run), "--steps", "4"], capsys)
        assert rc == 2 and f"pid {holder.pid}" in text and "another lpwm process" in text
    finally:
        holder.send_signal(signal.SIGKILL)
        holder.wait(timeout=30)
    make_trainer(run, resume=True, steps=4).fit()  # the kernel dropped the lock
    assert _last_step(run) == 4


# ------------------------------------------------------------------- 9. the NaN guard


class _Exploding(StandInModel):
    """At call `explode_at` its weights blow up (as after a huge learning rate) and from call
    `nan_at` on its loss is NaN."""

    def __init__(self, explode_at: int, nan_at: int):
        super().__init__()
        self.explode_at, self.nan_at_call = explode_at, nan_at

    def compute_loss(self, batch, loss_cfg, warmup=False):
        if self.calls + 1 == self.explode_at:
            with torch.no_grad():
                for p in self.parameters():
                    p.mul_(1e5)
        return super().compute_loss(batch, loss_cfg, warmup)


def test_a_diverged_run_falls_back_to_its_last_good_checkpoint(tmp_path):
    run = tmp_path / "run"
    trainer = make_trainer(run, standin_config(steps=10), model=_Exploding(explode_at=3, nan_at=7))
    with pytest.raises(NonFiniteLossError) as err:
        trainer.fit()
    message = str(err.value)
    assert "step 7" in message and "(step 2)" in message and "--lr" in message
    assert "after step 2 hold diverged weights" in message
    manager = ck.CheckpointManager(run / "checkpoints")
    assert manager.index()["last"]["step"] == 2 == manager.index()["good"]["step"]
    good = manager.load("last")
    assert max(t.abs().max().item() for t in good.model_state.values()) < 10
    assert good.meta["health"]["good"] is True
    # the set-aside checkpoint (step 6, still on disk) was judged by its own weights
    bad = [ck.read_checkpoint(p) for p in (run / "checkpoints").glob("step_00000006-*")]
    assert bad and bad[0].meta["health"]["good"] is False
    assert max(t.abs().max().item() for t in bad[0].model_state.values()) > 1e3

    resumed = make_trainer(run, resume=True, lr=1e-3)
    assert resumed.step == 2
    assert all(g["lr"] == 1e-3 for g in resumed.optimizer.param_groups)
    torch.testing.assert_close(resumed.model.state_dict(), good.model_state, rtol=0, atol=0)
    assert json.loads((run / "config.json").read_text())["train"]["lr"] == 1e-3
    records = [json.loads(line) for line in (run / "metrics.jsonl").read_text().splitlines()]
    notes = " ".join(r.get("message", "") for r in records if r["kind"] == "note")
    assert "train.lr: 0.01 -> 0.001" in notes and "train.lr is now 0.001" in notes
    resumed.close()


def test_a_learning_rate_edited_into_config_json_is_what_the_optimizer_uses(tmp_path):
    run = tmp_path / "run"
    make_trainer(run, standin_config(steps=2)).fit()
    cfg = json.loads((run / "config.json").read_text())
    cfg["train"]["lr"] = 5e-4
    (run / "config.json").write_text(json.dumps(cfg))
    resumed = make_trainer(run, resume=True)
    assert all(g["lr"] == 5e-4 for g in resumed.optimizer.param_groups)
    records = [json.loads(line) for line in (run / "metrics.jsonl").read_text().splitlines()]
    assert any("train.lr is now 0.0005 (the checkpoint's optimizer had 0.01)"
               in r.get("message", "") for r in records)
    resumed.close()


def test_resume_takes_lr_and_says_so_for_set(tmp_path, capsys):
    run = tmp_path / "run"
    make_trainer(run, standin_config(steps=2)).fit()
    rc, text = _cli(["--resume", str(run), "--set", "train.lr=1e-4"], capsys)
    assert rc == 2 and "--lr" in text
    for bad in ("-1", "nan", "0"):
        rc, text = _cli(["--resume", str(run), "--lr", bad], capsys)
        assert rc == 2 and f"--lr {float(bad)}" in text


_CRASH_SCRIPT = """
import os, sys
import torch
from train_standin import StandInModel

class CrashIfNonFinite(torch.autograd.Function):
    # the backward of an op that indexes with values computed from the weights: on NaN it
    # reads out of bounds and the process dies (here: on purpose, with the segfault's status)
    @staticmethod
    def forward(ctx, x):
        ctx.save_for_backward(x)
        return x.clone()

    @staticmethod
    def backward(ctx, grad):
        (x,) = ctx.saved_tensors
        if not torch.isfinite(x).all():
            os._exit(139)
        return grad

class Fragile(StandInModel):
    def compute_loss(self, batch, loss_cfg, warmup=False):
        loss, logs = super().compute_loss(batch, loss_cfg, warmup)
        if self.enc.weight.abs().max() > 1e4:  # exploded weights give a NaN loss
            loss = loss * float("nan")
        return CrashIfNonFinite.apply(loss), logs

import lpwm.models
from lpwm.cli import main

lpwm.models.build_model = lambda cfg: Fragile(image=cfg.particles.image_size)
sys.exit(main(sys.argv[1:]))
"""


def test_a_huge_learning_rate_stops_before_the_backward_that_would_crash(tmp_path):
    from lpwm.data.generators.balls import tiny_dataset

    data = tiny_dataset(tmp_path / "data", episodes=4, frames=6, image_size=16)
    sets = ["model.particles.image_size=16", "model.particles.n_particles=4",
            "model.particles.n_render=4", "model.world.horizon=2", "data.batch_size=2",
            "train.device=cpu", "train.eval_every=0", "train.log_every=5", "train.lr=1e8"]
    argv = ["train", "--preset", "tiny-v1", "--data", str(data), "--out", str(tmp_path / "run"),
            "--steps", "5", "--no-progress"] + [a for s in sets for a in ("--set", s)]
    proc = subprocess.run([sys.executable, "-c", _CRASH_SCRIPT, *argv], env=_env(),
                          capture_output=True, text=True, timeout=120)
    assert proc.returncode == 3, (proc.returncode, proc.stderr[-2000:])
    assert "non-finite loss at step 2" in proc.stderr and "Training stopped" in proc.stderr
    assert "Traceback" not in proc.stderr


# ------------------------------------------------------------------ 14. a lost index


def test_a_lost_checkpoint_index_is_rebuilt_and_the_resume_stays_exact(tmp_path, capsys):
    run = tmp_path / "run"
    make_trainer(run, standin_config(steps=4)).fit()
    (run / "checkpoints" / "index.json").unlink()
    assert ck.find_checkpoint(run).name.startswith("step_00000004-")
    resumed = make_trainer(run, resume=True, steps=6)
    assert resumed.step == 4
    resumed.fit()
    reference = make_trainer(tmp_path / "reference", standin_config(steps=6))
    reference.fit()
    for k, v in reference.model.state_dict().items():
        assert torch.equal(v, resumed.model.state_dict()[k]), k
    records = [json.loads(line) for line in (run / "metrics.jsonl").read_text().splitlines()]
    assert any("rebuilt from the checkpoint folders" in r.get("message", "") for r in records)

    broken = tmp_path / "broken"
    make_trainer(broken, standin_config(steps=2)).fit()
    for child in (broken / "checkpoints").iterdir():  # nothing usable left
        if child.is_dir():
            (child / "state.json").write_text("{")
    (broken / "checkpoints" / "index.json").unlink()
    rc, text = _cli(["--resume", str(broken)], capsys)
    assert rc == 2 and "no complete checkpoint" in text and "step_00000002" in text


# ------------------------------------------------------------------ 12. a full disk


def test_a_full_disk_during_a_checkpoint_stops_in_one_line(tmp_path, monkeypatch, capsys):
    from lpwm.data.generators.balls import tiny_dataset

    monkeypatch.setattr("lpwm.models.build_model",
                        lambda cfg: StandInModel(image=cfg.particles.image_size))
    data = tiny_dataset(tmp_path / "data", episodes=4, frames=6, image_size=16)
    real_save = ck.save_file

    def full_disk(tensors, filename, metadata=None):
        if "step_00000004" in filename:
            raise OSError(errno.ENOSPC, "No space left on device", filename)
        return real_save(tensors, filename, metadata=metadata)

    monkeypatch.setattr(ck, "save_file", full_disk)
    run = tmp_path / "run"
    sets = ["model.particles.image_size=16", "model.particles.n_particles=4",
            "model.particles.n_render=4", "model.world.horizon=2", "data.batch_size=2",
            "train.device=cpu", "train.eval_every=0", "train.ckpt_every=2"]
    rc, text = _cli(["--preset", "tiny-v1", "--data", str(data), "--out", str(run), "--steps", "6",
                     "--no-progress"] + [a for s in sets for a in ("--set", s)], capsys)
    errors = [line for line in text.splitlines() if "error" in line]
    assert rc == 2 and len(errors) == 1 and "Traceback" not in text
    assert "step_00000004" in errors[0] and "No space left on device" in errors[0]
    assert _last_step(run) == 2  # the previous checkpoint stays in force
    assert not [p for p in (run / "checkpoints").iterdir() if p.name.startswith(".tmp-")]
    from lpwm.safety import FolderLock

    FolderLock(run).acquire().release()  # and the lock was released


_DDP_NAN_SCRIPT = """
import sys
from pathlib import Path
import torch
from train_standin import StandInModel, make_trainer, standin_config
from lpwm.train.distributed import shutdown_distributed
from lpwm.train.trainer import NonFiniteLossError

torch.set_num_threads(1)
out = Path(sys.argv[1])
torch.manual_seed(0)
# NaN from call 7 on: the first micro-batch of step 4 (two per step), on both processes
trainer = make_trainer(out / "run", standin_config(steps=8, grad_accum=2),
                       model=StandInModel(nan_at_call=7, nan_in_logs=False))
try:
    trainer.fit()
    result = "finished"
except NonFiniteLossError as e:
    result = f"stopped at {e.step}, after step {trainer.step}, good {e.checkpoint.name}"
(out / f"rank{trainer.info.rank}.txt").write_text(result)
shutdown_distributed(wait=True)
"""


def test_ddp_processes_stop_together_before_a_non_finite_backward(tmp_path):
    script = tmp_path / "ddp_nan.py"
    script.write_text(_DDP_NAN_SCRIPT)
    cmd = [sys.executable, "-m", "torch.distributed.run", "--standalone", "--nproc_per_node",
           "2", str(script), str(tmp_path)]
    proc = subprocess.run(cmd, env=_env(), capture_output=True, text=True, timeout=180)
    assert proc.returncode == 0, proc.stdout[-3000:] + proc.stderr[-3000:]
    results = [(tmp_path / f"rank{r}.txt").read_text() for r in (0, 1)]
    assert results[0] == results[1]  # no process hangs in a backward the other skipped
    assert results[0].startswith("stopped at 4, after step 3, good step_00000002-")
