"""Baselines of the paper re-created from its description (docs/reference.md §10).

- `lpwm.baselines.dvae`: the patch-based dynamics VAE (``model.kind="dvae"``; presets
  "dvae-tiny", "dvae-small", registered when this package is imported).
"""
from lpwm.baselines import dvae  # noqa: F401  (registers the DVAE presets)
