"""The `lpwm` command line. Each sub-command lives beside the code it drives and registers here."""
from __future__ import annotations

import argparse
import importlib
import sys

# (module, function) pairs; each function takes the sub-parsers object and adds its commands.
_REGISTRARS = [
    ("lpwm.data.cli", "register"),
    ("lpwm.reference.cli", "register"),
    ("lpwm.train.cli", "register"),
    ("lpwm.policy.cli", "register"),
    ("lpwm.eval.cli", "register"),
    ("lpwm.demo", "register"),
]


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="lpwm", description="Latent Particle World Models")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")
    for mod_name, fn_name in _REGISTRARS:
        try:
            mod = importlib.import_module(mod_name)
        except ModuleNotFoundError as e:
            if e.name == mod_name:
                continue  # that part of the library is not installed yet
            raise
        getattr(mod, fn_name)(sub)
    return parser


def main(argv: list[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    if not getattr(args, "func", None):
        parser.print_help()
        return 2
    try:
        rc = args.func(args)
    except KeyboardInterrupt:
        print("interrupted", file=sys.stderr)
        return 130
    except (ValueError, FileNotFoundError) as e:  # clear, user-facing errors
        print(f"lpwm {args.command}: error: {e}", file=sys.stderr)
        return 2
    except OSError as e:  # a full disk, a read-only folder: one line naming the file
        from lpwm.safety import os_error_message

        print(f"lpwm {args.command}: error: {os_error_message(e)}", file=sys.stderr)
        return 2
    return int(rc or 0)


if __name__ == "__main__":
    sys.exit(main())
