"""Baselines of the paper re-created from its description (docs/reference.md §10).

- `lpwm.baselines.dvae`: the patch-based dynamics VAE (``model.kind="dvae"``, built by
  `lpwm.models.build_model`; presets "dvae-tiny", "dvae-small" in `lpwm.presets`).
"""
