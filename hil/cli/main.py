"""The ``hil`` command line: one entry point, a sub-command per job.

Only the invoked command's module is imported and its parser built (``hil.cli.common.GROUPS``);
the others are listed with their one-line help. So ``hil --help`` imports none of numpy,
Pinocchio, Zenoh, python-can or mcap, and ``hil logs info`` does not import the controller.
"""
from __future__ import annotations

import argparse
import importlib
import sys

from hil.cli.common import EXIT_USAGE, GROUPS, HELP
from hil.errors import HilError

def _invoked(argv: list[str]) -> str | None:
    """The sub-command ``argv`` names: its first word that is not an option."""
    return next((a for a in argv if not a.startswith("-")), None)


def build_parser(argv: list[str] | None = None) -> argparse.ArgumentParser:
    """``hil``'s parser: every command's full parser with ``argv=None``; else only the invoked
    one's (the rest listed by their help)."""
    p = argparse.ArgumentParser(prog="hil", description="HIL CAN impedance controller (Hogan 1985).")
    sub = p.add_subparsers(dest="command", required=True, metavar="COMMAND")
    command = None if argv is None else _invoked(argv)
    for module, register, names in GROUPS:
        if argv is None or command in names:
            getattr(importlib.import_module(module), register)(sub)
        else:
            for name in names:
                sub.add_parser(name, help=HELP[name], add_help=False)
    return p


def main(argv=None) -> int:
    argv = sys.argv[1:] if argv is None else list(argv)
    parser = build_parser(argv)
    args = parser.parse_args(argv)
    try:
        return args.func(args)
    except HilError as exc:
        print(f"hil {args.command}: error: {exc}", file=sys.stderr)
        return EXIT_USAGE
    except ValueError as exc:
        print(f"hil {args.command}: error: {exc}", file=sys.stderr)
        return EXIT_USAGE
    except KeyboardInterrupt:
        return 130
    except BrokenPipeError:
        # `hil logs info FILE | head`: the reader left; say nothing more, like other tools.
        import os

        devnull = os.open(os.devnull, os.O_WRONLY)
        os.dup2(devnull, sys.stdout.fileno())
        return 141


if __name__ == "__main__":
    raise SystemExit(main())
