"""The `covert` command line: one entry point, sub-commands discovered in `covert.commands`."""
from __future__ import annotations

import argparse
import importlib
import pkgutil
import sys

import covert.commands as _commands


class CliError(Exception):
    """A user error: printed as one line, exit status 2."""


class _Parser(argparse.ArgumentParser):
    """Bad options are one line (with a pointer to --help), not argparse's usage block."""

    def error(self, message: str):
        self.exit(2, f"{self.prog}: error: {message} (see '{self.prog} --help')\n")


def _modules():
    mods = []
    for info in sorted(pkgutil.iter_modules(_commands.__path__), key=lambda i: i.name):
        if info.name.startswith("_"):
            continue
        mods.append(importlib.import_module(f"covert.commands.{info.name}"))
    order = ["demo", "sim", "run", "replay", "evaluate", "train", "reproduce", "recover", "node"]
    mods.sort(key=lambda m: order.index(m.NAME) if m.NAME in order else len(order))
    return mods


def build_parser() -> argparse.ArgumentParser:
    parser = _Parser(
        prog="covert",
        description="Ground central unit for predictive covert communication under UAV surveillance.",
    )
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")
    for mod in _modules():
        p = sub.add_parser(mod.NAME, help=mod.HELP, description=mod.HELP)
        mod.add_arguments(p)
        p.set_defaults(_run=mod.run)
    return parser


def main(argv: list[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    if not getattr(args, "_run", None):
        parser.print_help()
        return 2
    try:
        return int(args._run(args) or 0)
    except (CliError, ValueError, FileNotFoundError) as e:
        print(f"covert {args.command}: error: {e}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print(f"covert {args.command}: interrupted", file=sys.stderr)
        return 130


if __name__ == "__main__":
    sys.exit(main())
