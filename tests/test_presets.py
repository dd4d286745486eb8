"""The paper presets (`paper/<name>`): one per shipped reference configuration, converted by the
converter when asked for, and reachable from `lpwm train --preset`."""
import json

import pytest

from lpwm.config import ConfigError, LpwmConfig
from lpwm.presets import PAPER_DIR, get_preset, paper_config_files, paper_preset_names
from lpwm.train.cli import build_config

# the reference's configs/*.json at its commit 4cf53c4 (src/lpwm/presets/paper/README.md)
REFERENCE_CONFIGS = {"bair", "bair64", "balls", "balls_occlusion", "bridge", "langtable",
                     "langtable_action", "mario", "obj3d128", "obj3d128_img", "ogbench", "panda",
                     "phyre", "shapes", "sketchy", "sketchy_action", "traffic"}


def test_every_reference_config_is_a_preset():
    assert {f.stem for f in paper_config_files()} == REFERENCE_CONFIGS
    assert paper_preset_names() == sorted("paper/" + n for n in REFERENCE_CONFIGS)
    assert (PAPER_DIR / "README.md").is_file()


@pytest.mark.parametrize("name", sorted(REFERENCE_CONFIGS))
def test_preset_carries_the_reference_values(name, tmp_path):
    """Through the CLI's config builder; every value checked against the JSON file itself."""
    h = json.loads((PAPER_DIR / f"{name}.json").read_text())
    cfg = build_config(f"paper/{name}", None, tmp_path, 7, [])
    p, w, loss = cfg.model.particles, cfg.model.world, cfg.loss
    assert (p.image_size, p.patch_size, p.n_particles, p.n_render, p.anchor_s) == (
        h["image_size"], h["patch_size"], h["n_kp_prior"], h["n_kp_enc"], h["anchor_s"])
    assert (p.feat_dim, p.bg_feat_dim, p.mlp_hidden_dim) == (
        h["learned_feature_dim"], h["learned_bg_feature_dim"], h["mlp_hidden_dim"])
    assert list(p.obj_ch_mult) == h["obj_ch_mult"] and list(p.bg_ch_mult) == h["bg_ch_mult"]
    assert p.n_views == h.get("n_views", 1)
    assert w.horizon == h["timestep_horizon"]
    if w.horizon > 1:
        assert (w.dim, w.ctx_layers, w.ctx_heads, w.dyn_layers, w.dyn_heads) == (
            h["pint_dim"], h["pint_ctx_layers"], h["pint_ctx_heads"], h["pint_dyn_layers"],
            h["pint_dyn_heads"])
        assert w.context_dim == h["context_dim"]
    assert w.action_dim == (h["action_dim"] if h.get("action_condition") else 0)
    assert (w.language_dim > 0) == bool(h.get("language_condition"))
    assert w.goal_condition == bool(h.get("image_goal_condition"))
    assert loss.recon == h["recon_loss_type"] and loss.beta_kl == h["beta_kl"]
    assert loss.kl_balance == h["kl_balance"] and loss.use_done_mask is False
    assert cfg.train.lr == h["lr"] and cfg.data.batch_size == h["batch_size"]
    assert cfg.data.path == str(tmp_path) and cfg.train.steps == 7  # the command line still applies
    assert LpwmConfig.from_dict(json.loads(cfg.to_json())) == cfg


def test_presets_are_converted_when_asked_for(monkeypatch):
    """A preset is the converter's output at the time it is asked for, not a frozen copy."""
    import lpwm.reference.convert as convert
    seen = []
    real = convert.config_from_hparams

    def spy(h, source="hparams"):
        seen.append((dict(h), source))
        return real(h, source)

    monkeypatch.setattr(convert, "config_from_hparams", spy)
    cfg = get_preset("paper/balls")
    assert len(seen) == 1
    h, source = seen[0]
    assert h == json.loads((PAPER_DIR / "balls.json").read_text())
    assert "paper/balls" in source and "balls.json" in source
    assert cfg == real(h)


def test_unknown_paper_preset_is_named():
    with pytest.raises(ConfigError, match="paper/obj3d.*available: .*paper/obj3d128"):
        get_preset("paper/obj3d")


def _doc_commands(text: str) -> list[list[str]]:
    """The shell commands of docs/reproduce.md's bash blocks, continuation lines joined, comments
    dropped (including commented-out alternatives)."""
    import re
    import shlex
    blocks = re.findall(r"```bash\n(.*?)```", text, flags=re.S)
    joined = "\n".join(b.replace("\\\n", " ") for b in blocks)
    return [shlex.split(line, comments=True) for line in joined.splitlines()
            if line.strip() and not line.strip().startswith("#")]


def _option(args: list[str], name: str):
    return args[args.index(name) + 1] if name in args else None


def test_reproduce_doc_commands_use_valid_presets_and_settings(tmp_path):
    """Every preset, --set and reader named in docs/reproduce.md exists, and every evaluation
    conditions on at most T+1 frames of the run it evaluates."""
    from pathlib import Path

    from lpwm.data import readers
    doc = (Path(__file__).resolve().parents[1] / "docs" / "reproduce.md").read_text()
    horizons, trained, evaluated, converted = {}, 0, 0, 0
    for cmd in _doc_commands(doc):
        if "train" in cmd and "--preset" in cmd:
            sets = [cmd[i + 1] for i, a in enumerate(cmd) if a == "--set"]
            sets = [s for s in sets if not s.endswith("=W")]  # placeholders for the reader's own count
            cfg = build_config(_option(cmd, "--preset"), None, tmp_path, 10, sets)
            horizons[_option(cmd, "--out")] = cfg.model.world.horizon
            trained += 1
        elif cmd[:2] == ["lpwm", "eval"]:
            assert int(_option(cmd, "--cond")) <= horizons[cmd[2]] + 1, cmd
            evaluated += 1
        elif cmd[:3] == ["lpwm", "data", "convert"]:
            assert cmd[3] in readers.names(), cmd
            converted += 1
    assert (trained, evaluated, converted) == (13, 10, 10)  # all of them were read
