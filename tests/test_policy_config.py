"""The policy training configs (lpwm.policy.config) and how `lpwm policy` builds them: every
field has its option (GCBC's network widths excepted), the options' defaults are the configs',
and the mapping network's shape defaults are `MappingConfig`'s."""
from __future__ import annotations

import dataclasses

import pytest

from lpwm.cli import build_parser
from lpwm.policy.cli import train_config
from lpwm.policy.config import GCBCTrainConfig, GroundingConfig, MappingTrainConfig
from lpwm.policy.mapping import MappingConfig

COMMANDS = {  # command line -> (config class, fields without an option)
    ("policy", "train", "RUN"): (MappingTrainConfig, set()),
    ("policy", "ground", "POLICY"): (GroundingConfig, set()),
    ("policy", "train-gcbc"): (GCBCTrainConfig, {"channels", "hidden"}),
}


def _parse(argv):
    return build_parser().parse_args(list(argv) + ["--data", "D", "--out", "O"])


@pytest.mark.parametrize("argv", list(COMMANDS), ids=lambda a: a[1])
def test_each_field_has_its_option_and_the_config_defaults(argv):
    cls, without = COMMANDS[argv]
    args = _parse(argv)
    names = {f.name for f in dataclasses.fields(cls)}
    assert names - set(vars(args)) == without
    assert train_config(cls, args) == cls()


def test_options_land_in_their_fields():
    args = _parse(["policy", "train", "RUN", "--steps", "7", "--val-split", "", "--no-token-embed",
                   "--no-progress", "--window-stride", "3", "--pairs-cache", "C", "--with-state",
                   "--device", "cpu", "--overwrite", "--loss", "mse", "--dim", "32"])
    c = train_config(MappingTrainConfig, args)
    assert c == MappingTrainConfig(steps=7, val_split=None, token_embed=False, progress=False,
                                   window_stride=3, pairs_cache="C", with_state=True,
                                   device="cpu", overwrite=True, loss="mse", dim=32)
    g = train_config(GroundingConfig, _parse(["policy", "ground", "P", "--goal-attention",
                                              "--sample", "--kl-weight", "0.5"]))
    assert (g.goal_attention, g.sample, g.kl_weight, g.lr, g.window_stride) == (1, True, 0.5, 3e-3, 4)
    b = train_config(GCBCTrainConfig, _parse(["policy", "train-gcbc", "--no-augment", "--goal",
                                              "future", "--max-goal-dist", "5"]))
    assert (b.augment, b.goal, b.max_goal_dist, b.steps, b.batch_size) == (False, "future", 5, 5000, 64)


def test_the_mapping_shape_defaults_are_the_networks():
    net = MappingConfig(context_dim=1, n_tokens=1, action_dim=1)
    assert MappingTrainConfig().network() == {k: getattr(net, k) for k in MappingTrainConfig().network()}
