"""The `covert` command line: one entry point, sub-commands discovered in `covert.cu.commands`."""
from __future__ import annotations

import argparse
import importlib
import os
import pkgutil
import sys

import covert.cu.commands as _commands
from covert.cu.commands import CliError

__all__ = ["CliError", "build_parser", "main"]


class _Parser(argparse.ArgumentParser):
    """Bad options are one line (with a pointer to --help), not argparse's usage block."""

    def error(self, message: str):
        for flag, form in (("--origin", "--origin=LAT,LON,ALT"),):
            if f"argument {flag}" in message and "expected one argument" in message:
                message += f" (write {form}, with '=', when the value starts with '-')"
        self.exit(2, f"{self.prog}: error: {message} (see '{self.prog} --help')\n")


_ORDER = ["demo", "sim", "run", "replay", "evaluate", "train", "reproduce", "recover", "node"]
# the per-tick commands work on arrays of a few UAVs: OpenBLAS's threads only spin against the
# loop on a busy machine (the guard took 3x as long in one measured stretch), so one thread unless
# the environment says otherwise (set before numpy is first imported)
_ONE_BLAS_THREAD = ("demo", "sim", "run", "replay", "node")


def _command_names() -> list[str]:
    """Sub-command module names (each module's file name is its NAME)."""
    names = [i.name for i in pkgutil.iter_modules(_commands.__path__) if not i.name.startswith("_")]
    return sorted(names, key=lambda n: (_ORDER.index(n) if n in _ORDER else len(_ORDER), n))


def build_parser(only: str | None = None) -> argparse.ArgumentParser:
    """The full parser, or with `only` just that sub-command's module imported: commands import
    heavy stages (torch, scipy), and `covert node` should not wait for the GKAE's imports."""
    parser = _Parser(
        prog="covert",
        description="Ground central unit for predictive covert communication under UAV surveillance.",
    )
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")
    for name in _command_names():
        if only is not None and name != only:
            continue
        mod = importlib.import_module(f"covert.cu.commands.{name}")
        p = sub.add_parser(mod.NAME, help=mod.HELP, description=mod.HELP)
        mod.add_arguments(p)
        p.set_defaults(_run=mod.run)
    return parser


def main(argv: list[str] | None = None) -> int:
    argv = sys.argv[1:] if argv is None else list(argv)
    first = next((a for a in argv if not a.startswith("-")), None)
    if first in _ONE_BLAS_THREAD and "numpy" not in sys.modules:
        os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")
    parser = build_parser(only=first if first in _command_names() else None)
    args = parser.parse_args(argv)
    if not getattr(args, "_run", None):
        parser.print_help()
        return 2
    try:
        return int(args._run(args) or 0)
    except (CliError, ValueError, FileNotFoundError, IsADirectoryError, PermissionError) as e:
        print(f"covert {args.command}: error: {e}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print(f"covert {args.command}: interrupted", file=sys.stderr)
        return 130


if __name__ == "__main__":
    sys.exit(main())
