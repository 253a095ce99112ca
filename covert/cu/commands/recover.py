"""`covert recover LOG [--out OUT]`: salvage the complete chunks of a log whose writer was killed."""
from __future__ import annotations

import argparse
from pathlib import Path

from link.mcap_io import recover

NAME = "recover"
HELP = "salvage a log whose writer was killed (every complete chunk) into a finished MCAP file"


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("log", metavar="LOG", help="the torn MCAP file")
    parser.add_argument("--out", default=None, metavar="OUT", help="where to write (default LOG with .recovered.mcap)")


def run(args) -> int:
    src = Path(args.log)
    if not src.is_file():
        raise FileNotFoundError(f"no log at {str(src)!r}")
    out = Path(args.out) if args.out else src.with_suffix(".recovered.mcap")
    c = recover(src, out)
    span = ""
    if c["first_t_ns"] is not None:
        span = f", {(c['last_t_ns'] - c['first_t_ns']) / 1e9:.1f} s of log time"
    print(f"covert recover: {c['messages']} messages{span} -> {out}"
          + (f" (torn tail dropped: {c['error']})" if c["truncated"] else " (the file was complete)"))
    for topic, n in sorted(c["per_topic"].items()):
        print(f"  {topic:<24} {n}")
    return 0
