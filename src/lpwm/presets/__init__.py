"""Named configurations, all registered here: `get_preset(name)` and `PRESETS`.

- the presets written in code (`lpwm.presets.builtin`): "tiny", "tiny-dlp", "small",
  "small-dlp" (the default training recipe, docs/training.md), "tiny-reference",
  "small-reference" (the same sizes with the reference's architecture choices and recipe),
  "tiny-v1" (the tiny preset of earlier versions), "bench-small", and the DVAE baseline's
  "dvae-tiny", "dvae-small";
- the paper's per-dataset configurations, `paper/<name>`.

`paper/*.json` are the reference implementation's `configs/*.json`, unchanged (its keys; see
paper/README.md). Each paper preset is converted when it is asked for, by the same converter that
reads the authors' checkpoints (`lpwm.reference.convert.config_from_hparams`), so the preset
always means what the converter says that file means:

    lpwm train --preset paper/obj3d128 --data data/obj3d --out runs/obj3d

    from lpwm.presets import get_preset
    cfg = get_preset("tiny")

What the JSON files do not hold (the number of steps, the warmup steps, where goals come from)
is set on the command line; docs/reproduce.md gives it per dataset.
"""
from __future__ import annotations

import copy
import json
import typing
from pathlib import Path

from lpwm.config import ConfigError, LpwmConfig
from lpwm.presets.builtin import BUILTIN_PRESETS

PAPER_DIR = Path(__file__).resolve().parent / "paper"
PREFIX = "paper/"


def paper_config_files() -> list[Path]:
    """The shipped reference configurations, sorted by name."""
    return sorted(PAPER_DIR.glob("*.json"))


def paper_preset_names() -> list[str]:
    """`paper/<stem>` for every shipped configuration file."""
    return [PREFIX + f.stem for f in paper_config_files()]


def _stem(name: str) -> str:
    return name[len(PREFIX):] if name.startswith(PREFIX) else name


def paper_hparams(name: str) -> dict:
    """The reference's own keys of preset `name` (`paper/<stem>` or `<stem>`)."""
    path = PAPER_DIR / f"{_stem(name)}.json"
    if not path.is_file():
        raise ConfigError(f"unknown paper preset {name!r}; available: {', '.join(paper_preset_names())}")
    try:
        h = json.loads(path.read_text())
    except json.JSONDecodeError as e:
        raise ConfigError(f"{path}: not valid JSON ({e})") from e
    if not isinstance(h, dict):
        raise ConfigError(f"{path}: expected a JSON object of reference keys")
    return h


def paper_preset(name: str) -> LpwmConfig:
    """Preset `name` converted now from its JSON file (errors name the preset and the file)."""
    from lpwm.reference.convert import config_from_hparams  # the converter imports lpwm.config
    stem = _stem(name)
    return config_from_hparams(paper_hparams(stem), f"preset {PREFIX}{stem} ({PAPER_DIR / stem}.json)")


def _factory(stem: str) -> typing.Callable[[], LpwmConfig]:
    return lambda: paper_preset(stem)


# every named configuration: name -> a function that makes it
PRESETS: dict[str, typing.Callable[[], LpwmConfig]] = {
    **BUILTIN_PRESETS,
    **{PREFIX + f.stem: _factory(f.stem) for f in paper_config_files()},
}


def get_preset(name: str) -> LpwmConfig:
    """A fresh, validated copy of the named preset (`PRESETS`). ConfigError lists the names."""
    if name not in PRESETS:
        raise ConfigError(f"unknown preset {name!r}; available: {', '.join(sorted(PRESETS))}")
    return copy.deepcopy(PRESETS[name]().validate())
