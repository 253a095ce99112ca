"""One module per `covert` sub-command. Each defines NAME, HELP, add_arguments(parser) and
run(args) -> int; `covert.cu.cli` discovers them, so adding a command touches no other file.

The two errors every command may end with (`covert` prints the message as one line, exit 2):
"""
from __future__ import annotations

import os
from pathlib import Path


class CliError(Exception):
    """A user error: printed as one line, exit status 2."""


class RunStopped(CliError):
    """The run stops early as configured: a publish failed with `--on-publish-error stop`, or a log
    write failed with `--on-log-error stop`. Raised where it happens (covert.cu.loop, covert.cu.sinks)
    and caught once, by covert.cu.session.run_session, which records `tick` (the tick that failed,
    when there is one), finishes the log, prints the summary, sets `summary` and raises it again.
    """

    def __init__(self, reason: str, tick=None):
        super().__init__(reason)
        self.reason = reason
        self.tick = tick
        self.summary: dict = {}


def check_writable_file(path, flag: str, what: str = "") -> Path:
    """Probe, before any work, that a file can be written at `path` (`flag` names the option, `what`
    the file in the message, e.g. "the checkpoint "): its folder is made, the file opened for append
    (an existing file keeps its bytes), a new file or a device (/dev/full) written one byte, and a
    file that did not exist removed again. CliError in one line if not."""
    p = Path(path)
    try:
        if p.is_dir():
            raise IsADirectoryError(21, "is a folder, expected a file path")
        for up in p.parents:
            if up.exists() and not up.is_dir():
                raise NotADirectoryError(20, f"{str(up)!r} is a file, not a folder")
        os.makedirs(p.parent if str(p.parent) else ".", exist_ok=True)
        existed = p.exists()
        with open(p, "ab") as f:
            if not existed or not p.is_file():  # a real write shows whether it takes data
                f.write(b"\n")
                f.flush()
        if not existed and p.is_file():
            p.unlink()
    except OSError as e:
        raise CliError(f"{flag} {str(path)!r}: cannot write {what}there ({e.strerror or e})") from None
    return p
