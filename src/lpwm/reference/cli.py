"""`lpwm reference-check` and `lpwm convert-reference` sub-commands."""
from __future__ import annotations

from pathlib import Path


def register(sub) -> None:
    p = sub.add_parser("reference-check", help="reproduce a golden fixture of the reference implementation",
                       description="Load a reference case folder (config.json, state_dict.npz, inputs.npz, "
                                   "outputs.npz ...), run it through lpwm and print the largest difference "
                                   "per recorded output. Exit status 1 when any exceeds its tolerance.")
    p.add_argument("case", help="case folder, e.g. tests/golden/lpwm")
    p.add_argument("--json", action="store_true", help="print the results as JSON")
    p.set_defaults(func=_check)
    c = sub.add_parser("convert-reference", help="convert a reference checkpoint (.pth + hparams.json)",
                       description="Convert the authors' checkpoint (a torch state dict, read with "
                                   "weights_only=True) and its hparams.json into an lpwm checkpoint folder.")
    c.add_argument("checkpoint", help="reference .pth file")
    c.add_argument("hparams", help="reference hparams.json (keys of configs/*.json)")
    c.add_argument("--out", required=True, help="output folder (model.safetensors + config.json)")
    c.set_defaults(func=_convert)


def _check(args) -> int:
    from lpwm.reference.check import main_check
    if not Path(args.case, "config.json").is_file():
        raise FileNotFoundError(f"{args.case}: not a reference case folder (no config.json)")
    return main_check(args.case, args.json)


def _convert(args) -> int:
    from safetensors.torch import save_file

    from lpwm.reference.convert import load_reference_checkpoint
    out = Path(args.out)
    if out.exists() and any(out.iterdir()):
        raise FileExistsError(f"{out}: exists and is not empty")
    try:
        model, cfg = load_reference_checkpoint(args.checkpoint, args.hparams)
    except KeyError as e:  # a state-dict key the converter does not know
        raise ValueError(f"{args.checkpoint}: {e.args[0] if e.args else e}") from None
    out.mkdir(parents=True, exist_ok=True)
    save_file({k: v.contiguous() for k, v in model.state_dict().items()}, str(out / "model.safetensors"))
    cfg.to_json(out / "config.json")
    print(f"wrote {out / 'model.safetensors'} and {out / 'config.json'}")
    return 0
