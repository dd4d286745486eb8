"""The run folder: checked by rank 0 before anything is built, written once the model and data are.

    RUN/
      config.json       the resolved LpwmConfig (rewritten, with a note, if a resume changes it)
      run.json          when and how the run was started, and each resume
      metrics.jsonl     one JSON object per log, evaluation, checkpoint, note or stop
      tb/               TensorBoard events (when tensorboard is installed)
      samples/          data_<step>.png (the first training windows), model_<step>.png
      checkpoints/      index.json and one folder per kept checkpoint (see checkpoint.py)

Nothing is overwritten silently: an existing non-empty folder is refused unless the caller
resumes it or asks for `overwrite`, and `overwrite` deletes only folders that look like runs.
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
from lpwm.train import distributed as dist_utils
from lpwm.train.checkpoint import CheckpointError, CheckpointManager, atomic_write_json


class RunDirError(ValueError):
    """The run folder cannot be used as asked (exists, is not a run, has no checkpoint)."""


def looks_like_run(path: Path) -> bool:
    return (path / "config.json").is_file() or (path / "checkpoints").is_dir()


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


def _check_new(run: Path, overwrite: bool) -> None:
    if run.exists() and not run.is_dir():
        raise RunDirError(f"{run} exists and is not a folder")
    if run.is_dir() and any(run.iterdir()):
        if not overwrite:
            raise RunDirError(f"{run} exists and is not empty; continue that run with "
                              f"`lpwm train --resume {run}` or pass --overwrite to delete it "
                              "and start again")
        if not looks_like_run(run):
            raise RunDirError(f"refusing to delete {run}: it does not look like an lpwm run "
                              "folder (no config.json or checkpoints/)")


def _check_resumable(run: Path) -> None:
    if not (run / "config.json").is_file():
        raise RunDirError(f"{run} is not a run folder (no config.json)")
    try:
        last = CheckpointManager(run / "checkpoints").path("last")
        LpwmConfig.from_json(run / "config.json")
    except (CheckpointError, ConfigError) as e:
        raise RunDirError(f"cannot resume {run}: {e}") from e
    if last is None:
        raise RunDirError(f"{run} has no checkpoint yet, so there is nothing to resume; start "
                          "it again with --overwrite")


def _create(run: Path, cfg: LpwmConfig, info: dist_utils.DistInfo) -> list[str]:
    notes = []
    if run.is_dir() and any(run.iterdir()):  # _check_new allowed it: --overwrite of a run
        shutil.rmtree(run)
        notes.append(f"deleted the previous run in {run} (--overwrite)")
    run.mkdir(parents=True, exist_ok=True)
    atomic_write_json(run / "config.json", cfg.to_dict())
    atomic_write_json(run / "run.json", {"started": _run_record(cfg, info), "resumes": []})
    return notes


def _record_resume(run: Path, cfg: LpwmConfig, info: dist_utils.DistInfo) -> list[str]:
    notes = []
    changes = config_changes(LpwmConfig.from_json(run / "config.json").to_dict(), cfg.to_dict())
    if changes:
        atomic_write_json(run / "config.json", cfg.to_dict())
        notes.append("config changed on resume: " + "; ".join(changes))
    record_path = run / "run.json"
    try:
        record = json.loads(record_path.read_text())
    except (OSError, json.JSONDecodeError):
        record = {"resumes": []}
    record.setdefault("resumes", []).append(_run_record(cfg, info))
    atomic_write_json(record_path, record)
    return notes


def _on_main(info: dist_utils.DistInfo, fn, *args) -> Any:
    """Run fn on rank 0; every process raises the same RunDirError if it failed."""
    error, result = None, None
    if info.is_main:
        try:
            result = fn(*args)
        except (RunDirError, OSError) as e:
            error = str(e)
    error = dist_utils.broadcast_object(error)
    if error:
        raise RunDirError(error)
    return result


def check_run_dir(run: Path, info: dist_utils.DistInfo, resume: bool, overwrite: bool) -> None:
    """Refuse early (before anything is built or written) a folder that cannot be used."""
    if resume:
        _on_main(info, _check_resumable, run)
        if not (run / "config.json").is_file():
            raise RunDirError(f"rank {info.rank} cannot see {run}: multi-node training needs "
                              "the run folder on a filesystem shared by all nodes")
    else:
        _on_main(info, _check_new, run, overwrite)


def write_run_dir(run: Path, cfg: LpwmConfig, info: dist_utils.DistInfo,
                  resume: bool) -> list[str]:
    """Create RUN (deleting an old run that --overwrite allowed), or record a resume in it.
    Returns notes for the run's log (rank 0; empty elsewhere)."""
    if resume:
        return _on_main(info, _record_resume, run, cfg, info) or []
    return _on_main(info, _create, run, cfg, info) or []
