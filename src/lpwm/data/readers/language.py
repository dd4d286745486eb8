"""Readers of the language-conditioned robot datasets: Bridge and LanguageTable.

Layout of both preprocessed releases (written by the reference's bridge_preparation.py and
langtable_preparation.py from the TFDS/RLDS datasets)::

    root/{train,valid,test}/<episode>/frame_<t:04d>.png
                                     metadata_<t:04d>.pt   {"action": float [A], "is_terminal", ...}
                                     instruction.pt        {"raw_instruction": str,
                                                            "instruction_embedding": [32, 1024],
                                                            "instruction_embedding_t5": [32, 1024] (Bridge)}

Bridge: action = rotation_delta (3-d), text_embed = instruction_embedding_t5 (T5-large tokens, the
paper's; "instruction_embedding" there is a 512-d sentence embedding). LanguageTable: action 2-d,
text_embed = instruction_embedding (T5-large tokens). The embedding keeps all 32 padded token
positions, as the reference feeds them (no mask). Frames: shorter side to `image_size` and a
centre crop, bilinear (torchvision Resize + CenterCrop in the reference). Episodes are stored
whole; short ones are padded at training time (WindowDataset(short="pad")).
"""
from __future__ import annotations

from pathlib import Path
from typing import Optional

import numpy as np

from lpwm.data.build import BuildReport
from lpwm.data.format import DataError, Episode
from lpwm.data.readers.common import (
    episode_dirs,
    frames_of,
    load_pt,
    pt_field,
    require_dir,
    run,
    sorted_files,
    split_dirs,
    stack_field,
)


def _t(p: Path) -> int:
    return int(p.stem.split("_")[-1])


def _instructed_episode(d: Path, size: int, embedding_key: Optional[str]) -> Episode:
    frames = sorted_files(d, "*.png", _t)
    metas = sorted_files(d, "metadata_*.pt", _t)
    if len(metas) != len(frames):
        raise DataError(f"{d}: {len(frames)} frames but {len(metas)} metadata_*.pt files")
    inst_path = d / "instruction.pt"
    inst = load_pt(inst_path)
    text = str(pt_field(inst, "raw_instruction", inst_path))
    emb = None
    if embedding_key:
        emb = np.asarray(pt_field(inst, embedding_key, inst_path), np.float32)
        if emb.ndim == 3 and emb.shape[0] == 1:
            emb = emb[0]
        if emb.ndim != 2:
            raise DataError(f"{inst_path}: {embedding_key} has shape {list(emb.shape)}, expected [K, E] token "
                            "embeddings (choose another with --opt embedding=KEY)")
    return Episode(frames=frames_of(frames, size, "center", "bilinear", d), actions=stack_field(metas, "action"),
                   instruction=text, text_embed=emb, meta={"name": d.name, "source": str(d)})


def _convert(kind: str, root, out_dir, image_size, overwrite, skip_bad, progress, embedding,
             max_episodes) -> BuildReport:
    root = require_dir(root, kind)
    rep = BuildReport(str(out_dir))
    plan = {}
    for split, folder in split_dirs(root).items():
        dirs = episode_dirs(folder, str, rep)
        if max_episodes:
            dirs = dirs[: int(max_episodes)]
        plan[split] = [(f"{split}/{d.name}", str(d), (lambda d=d: _instructed_episode(d, image_size, embedding)))
                       for d in dirs]
    meta = {"image_size": image_size, "text_embed": embedding or None}
    return run(kind, root, out_dir, plan, rep, overwrite, skip_bad, progress, meta)


def convert_bridge(root, out_dir, image_size=128, overwrite=False, skip_bad=False, progress=True,
                   embedding: str = "instruction_embedding_t5", max_episodes: int = 0) -> BuildReport:
    """Bridge -> lpwm dataset (3-d actions, instruction, T5 token embeddings). max_episodes > 0
    keeps the first n episodes (by name) of each split (the reference used 21000 train, 100 val)."""
    return _convert("bridge", root, out_dir, image_size, overwrite, skip_bad, progress, embedding, max_episodes)


def convert_langtable(root, out_dir, image_size=128, overwrite=False, skip_bad=False, progress=True,
                      embedding: str = "instruction_embedding", max_episodes: int = 0) -> BuildReport:
    """LanguageTable -> lpwm dataset (2-d actions, instruction, T5 token embeddings)."""
    return _convert("langtable", root, out_dir, image_size, overwrite, skip_bad, progress, embedding, max_episodes)
