"""The `lpwm` command line. Each sub-command lives beside the code it drives and registers here."""
from __future__ import annotations

import argparse
import sys

from lpwm import demo
from lpwm.data import cli as data_cli
from lpwm.eval import cli as eval_cli
from lpwm.policy import cli as policy_cli
from lpwm.reference import cli as reference_cli
from lpwm.train import cli as train_cli

# each adds its commands to the sub-parsers object, in this order in `lpwm --help`
_REGISTRARS = (data_cli.register, reference_cli.register, train_cli.register,
               policy_cli.register, eval_cli.register, demo.register)


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="lpwm", description="Latent Particle World Models")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")
    for register in _REGISTRARS:
        register(sub)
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
