"""One module per `covert` sub-command. Each defines NAME, HELP, add_arguments(parser) and
run(args) -> int; `covert.cu.cli` discovers them, so adding a command touches no other file.

The two errors every command may end with (`covert` prints the message as one line, exit 2):
"""
from __future__ import annotations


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
