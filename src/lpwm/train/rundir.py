"""The run folder: checked by rank 0 before anything is built, written once the model and data are.

    RUN/
      run.json          the run's marker ("format": "lpwm-run"): when and how the run was
                        started, and each resume
      config.json       the resolved LpwmConfig (rewritten, with a note, if a resume changes it)
      metrics.jsonl     one JSON object per log, evaluation, checkpoint, note or stop
      tb/               TensorBoard events (when tensorboard is installed)
      samples/          data_<step>.png (the first training windows), model_<step>.png
      checkpoints/      index.json and one folder per kept checkpoint (see checkpoint.py)
      .lock             locked (flock) by the one process that writes the run, while it runs

Nothing is overwritten silently: an existing non-empty folder is refused unless the caller
resumes it or asks for `overwrite`, and `overwrite` empties only a folder whose run.json marks it
as an lpwm run. One process at a time writes a run: rank 0 takes the lock before it checks or
writes anything, holds it for the run's life, and the kernel drops it when the process ends in
any way; a second writer (a second `lpwm train --out RUN` or `--resume RUN`) is refused.
"""
from __future__ import annotations

import json
import shutil
import sys
import time
from pathlib import Path
from typing import Any

import torch

import lpwm
from lpwm.config import ConfigError, LpwmConfig
from lpwm.safety import LOCK_FILE, FolderBusyError, FolderLock, os_error_message
from lpwm.train import distributed as dist_utils
from lpwm.train.checkpoint import CheckpointError, CheckpointManager
from lpwm.utils import atomic_write_json

RUN_FORMAT = "lpwm-run"
RUN_FILE = "run.json"


class RunDirError(ValueError):
    """The run folder cannot be used as asked (exists, is not a run, has no checkpoint, is busy)."""


def is_run(path: Path) -> bool:
    """Whether `path` holds an lpwm run: its run.json carries "format": "lpwm-run" (runs started
    before that marker existed: their run.json records the lpwm and torch versions)."""
    try:
        record = json.loads((Path(path) / RUN_FILE).read_text(encoding="utf-8"))
    except (OSError, ValueError):
        return False
    if not isinstance(record, dict):
        return False
    started = record.get("started")
    legacy = isinstance(started, dict) and {"lpwm", "torch", "argv"} <= set(started)
    return record.get("format") == RUN_FORMAT or legacy


def _contents(run: Path) -> list[Path]:
    """What the folder holds besides its lock file."""
    return [c for c in run.iterdir() if c.name != LOCK_FILE] if run.is_dir() else []


class RunLock:
    """The lock of a run folder held by rank 0 (see the module docstring). `abandon` releases
    it and, when this process created the folder and nothing but the lock file is in it,
    removes the folder again (a run refused after the check leaves nothing behind)."""

    def __init__(self, run: Path, created: bool):
        self.run, self.created = run, created
        self._lock = FolderLock(run)

    def acquire(self) -> RunLock:
        try:
            self._lock.acquire("run")
        except FolderBusyError as e:
            raise RunDirError(str(e)) from None
        except OSError as e:
            raise RunDirError(f"cannot lock {self.run} ({os_error_message(e)})") from None
        return self

    @property
    def held(self) -> bool:
        return self._lock.held

    def release(self) -> None:
        self._lock.release()

    def abandon(self) -> None:
        self.release()
        if self.created and self.run.is_dir() and not _contents(self.run):
            try:
                (self.run / LOCK_FILE).unlink(missing_ok=True)
                self.run.rmdir()
            except OSError:
                pass


def config_changes(old: dict[str, Any], new: dict[str, Any], prefix: str = "") -> list[str]:
    """Dotted keys whose values differ, as "key: old -> new"."""
    out = []
    for k in sorted(set(old) | set(new)):
        a, b = old.get(k), new.get(k)
        if isinstance(a, dict) and isinstance(b, dict):
            out += config_changes(a, b, f"{prefix}{k}.")
        elif a != b:
            out.append(f"{prefix}{k}: {a!r} -> {b!r}")
    return out


def _run_record(cfg: LpwmConfig, info: dist_utils.DistInfo) -> dict[str, Any]:
    return {"time": time.strftime("%Y-%m-%dT%H:%M:%S"), "argv": sys.argv,
            "world_size": info.world_size, "device": cfg.train.device,
            "lpwm": lpwm.__version__, "torch": torch.__version__}


def _check_new(run: Path, overwrite: bool) -> RunLock:
    if run.exists() and not run.is_dir():
        raise RunDirError(f"{run} exists and is not a folder")
    if (run / LOCK_FILE).is_file():  # a run: first of all, is another process writing it?
        RunLock(run, created=False).acquire().release()
    _refuse_unusable(run, overwrite)
    created = not run.exists()
    try:
        run.mkdir(parents=True, exist_ok=True)
    except OSError as e:
        raise RunDirError(f"cannot create the run folder {run} ({os_error_message(e)})") from None
    lock = RunLock(run, created).acquire()
    try:
        _refuse_unusable(run, overwrite)  # again under the lock: another run may have started
    except RunDirError:
        lock.abandon()
        raise
    return lock


def _refuse_unusable(run: Path, overwrite: bool) -> None:
    if _contents(run):
        if not overwrite:
            raise RunDirError(f"{run} exists and is not empty; continue that run with "
                              f"`lpwm train --resume {run}` or pass --overwrite to delete it "
                              "and start again")
        if not is_run(run):
            raise RunDirError(f"refusing to delete {run}: it does not look like an lpwm run "
                              f"folder (no {RUN_FILE} marking it as one); --overwrite deletes "
                              "only run folders, so choose another --out")


def _check_resumable(run: Path) -> RunLock:
    if not (run / "config.json").is_file():
        raise RunDirError(f"{run} is not a run folder (no config.json)")
    lock = RunLock(run, created=False).acquire()
    try:
        manager = CheckpointManager(run / "checkpoints")
        last = manager.path("last")
        LpwmConfig.from_json(run / "config.json")
    except (CheckpointError, ConfigError) as e:
        lock.release()
        raise RunDirError(f"cannot resume {run}: {e}") from e
    if last is None:
        lock.release()
        raise RunDirError(no_checkpoint_message(run))
    return lock


def no_checkpoint_message(run: Path) -> str:
    """Why a run has no checkpoint to resume from, and what to do."""
    ckpts = run / "checkpoints"
    debris = sorted(p.name for p in ckpts.iterdir()) if ckpts.is_dir() else []
    if debris:
        return (f"{run} has no complete checkpoint to resume from ({ckpts} holds "
                f"{', '.join(debris[:3])}{' ...' if len(debris) > 3 else ''}, none of them a "
                "readable checkpoint folder); start it again with --overwrite")
    return (f"{run} has no checkpoint yet, so there is nothing to resume; start it again with "
            "--overwrite")


def _create(run: Path, cfg: LpwmConfig, info: dist_utils.DistInfo) -> list[str]:
    notes = []
    old = _contents(run)
    if old:  # _check_new allowed it: --overwrite of a run (the lock file stays: it is held)
        for child in old:
            if child.is_dir() and not child.is_symlink():
                shutil.rmtree(child)
            else:
                child.unlink()
        notes.append(f"deleted the previous run in {run} (--overwrite)")
    run.mkdir(parents=True, exist_ok=True)
    atomic_write_json(run / RUN_FILE, {"format": RUN_FORMAT, "started": _run_record(cfg, info),
                                       "resumes": []})
    atomic_write_json(run / "config.json", cfg.to_dict())
    return notes


def _record_resume(run: Path, cfg: LpwmConfig, info: dist_utils.DistInfo) -> list[str]:
    notes = []
    changes = config_changes(LpwmConfig.from_json(run / "config.json").to_dict(), cfg.to_dict())
    if changes:
        atomic_write_json(run / "config.json", cfg.to_dict())
        notes.append("config changed on resume: " + "; ".join(changes))
    record_path = run / RUN_FILE
    try:
        record = json.loads(record_path.read_text(encoding="utf-8"))
    except (OSError, ValueError):
        record = None
    if not isinstance(record, dict) or not isinstance(record.get("resumes", []), list):
        notes.append(f"{record_path} was unreadable or malformed; it is started again")
        record = {"resumes": []}
    record["format"] = RUN_FORMAT  # runs made before the marker existed get it now
    record.setdefault("resumes", []).append(_run_record(cfg, info))
    atomic_write_json(record_path, record)
    return notes


def _on_main(info: dist_utils.DistInfo, fn, *args) -> Any:
    """Run fn on rank 0; every process raises the same RunDirError if it failed."""
    error, result = None, None
    if info.is_main:
        try:
            result = fn(*args)
        except RunDirError as e:
            error = str(e)
        except OSError as e:
            error = os_error_message(e)
    error = dist_utils.broadcast_object(error)
    if error:
        raise RunDirError(error)
    return result


def check_run_dir(run: Path, info: dist_utils.DistInfo, resume: bool,
                  overwrite: bool) -> RunLock | None:
    """Refuse early (before anything is built or written) a folder that cannot be used, and
    take its lock (rank 0; the other processes get None)."""
    if resume:
        lock = _on_main(info, _check_resumable, run)
        if not (run / "config.json").is_file():
            raise RunDirError(f"rank {info.rank} cannot see {run}: multi-node training needs "
                              "the run folder on a filesystem shared by all nodes")
        return lock
    return _on_main(info, _check_new, run, overwrite)


def write_run_dir(run: Path, cfg: LpwmConfig, info: dist_utils.DistInfo,
                  resume: bool) -> list[str]:
    """Create RUN (emptying an old run that --overwrite allowed), or record a resume in it.
    Returns notes for the run's log (rank 0; empty elsewhere)."""
    if resume:
        return _on_main(info, _record_resume, run, cfg, info) or []
    return _on_main(info, _create, run, cfg, info) or []
