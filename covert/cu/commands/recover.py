"""`covert recover LOG [--out OUT]`: salvage every good chunk of a torn or damaged log."""
from __future__ import annotations

import argparse
from pathlib import Path

from link.mcap_io import recover

NAME = "recover"
HELP = ("salvage a log whose writer was killed or whose file is damaged (every good chunk, skipping "
        "bad ones) into a finished MCAP file")


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("log", metavar="LOG", help="the torn or damaged MCAP file")
    parser.add_argument("--out", default=None, metavar="OUT",
                        help="the file to write (default LOG with .recovered.mcap; never LOG itself)")


def run(args) -> int:
    src = Path(args.log)
    if not src.exists():
        raise FileNotFoundError(f"no log at {str(src)!r}")
    out = Path(args.out) if args.out else src.with_suffix(".recovered.mcap")
    c = recover(src, args.out if args.out else out)  # the raw --out text: a trailing "/" means a folder
    span = ""
    if c["first_t_ns"] is not None:
        span = f", {(c['last_t_ns'] - c['first_t_ns']) / 1e9:.1f} s of log time"
    if not c["truncated"]:
        state = " (the file was complete)"
    else:
        inner = c["damaged"] - int(c["torn_tail"])
        parts = []
        if inner:
            parts.append(f"skipped {inner} damaged stretch{'es' if inner > 1 else ''}")
        if c["torn_tail"]:
            parts.append("torn tail dropped")
        state = f" ({', '.join(parts)}: {c['skipped_bytes']} bytes; first: {c['error']})"
    print(f"covert recover: {c['messages']} messages{span} -> {out}{state}")
    if c["orphans"]:
        print(f"  {c['orphans']} messages lost with their channel (its definition was in a damaged chunk)")
    for topic, n in sorted(c["per_topic"].items()):
        print(f"  {topic:<24} {n}")
    return 0
