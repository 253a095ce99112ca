"""`covert node`: a reference ground node that receives and verifies its power limits.

It prints one line per mode change (active / fallback and why) and per rejected frame (at most
`REJECT_LINES_PER_S` a second; the counters keep the rest), a status line every
`--status-every` seconds and a summary at exit (SIGTERM and Ctrl-C stop it cleanly). `--log PATH`
also writes the events as JSON lines: accepts included, rejections past the rate limit only as
counts in the status and summary lines. A log that cannot be opened is an error at start; one
that fails later (disk full) is reported loudly once and dropped, and the node carries on
protecting its radio.
"""
from __future__ import annotations

import argparse
import json
import math
import os
import signal
import sys
import time
from typing import TextIO

from covert.cu.cli import CliError
from covert.cu.node import GroundNode, NodeConfig, NodeEvent
from covert.power import P_MAX_W
from link.connection import MavlinkReceiver, check_connection_string
from link.signing import PASSPHRASE_ENV, key_file_warning, key_from_passphrase, load_key_file

NAME = "node"
HELP = "a reference ground node: receives, verifies and applies its power limits"
REJECT_LINES_PER_S = 5


def _number(lo: float, lo_ok: bool, unit: str):
    """An argparse type: a finite float >= lo (lo_ok) or > lo, else one line naming what is expected."""
    def parse(text: str) -> float:
        try:
            v = float(text)
        except ValueError:
            v = math.nan
        if not math.isfinite(v) or not (v >= lo if lo_ok else v > lo):
            raise argparse.ArgumentTypeError(f"{text!r}: expected a finite number {'>=' if lo_ok else '>'} {lo:g} {unit}")
        return v
    return parse


def _integer(lo: int, hi: int):
    def parse(text: str) -> int:
        try:
            v = int(text)
        except ValueError:
            v = lo - 1
        if not lo <= v <= hi:
            raise argparse.ArgumentTypeError(f"{text!r}: expected an integer in {lo}..{hi}")
        return v
    return parse


def add_arguments(parser) -> None:
    parser.add_argument("--listen", required=True, metavar="CONN",
                        help="connection string to receive on, e.g. udpin:0.0.0.0:14601")
    parser.add_argument("--id", type=_integer(0, 0xFFFF), required=True, metavar="N",
                        help="this node's id (0..65535; with the default sysid 0..154)")
    k = parser.add_mutually_exclusive_group()
    k.add_argument("--key", metavar="FILE", help="signing key file (32 raw bytes or 64 hex digits)")
    k.add_argument("--passphrase", metavar="P",
                   help=f"signing passphrase (key = sha256(P), as MAVProxy); or set {PASSPHRASE_ENV}, "
                        "which keeps it out of the process list")
    parser.add_argument("--sysid", type=_integer(1, 254), default=None,
                        help="this node's MAVLink sysid (default 100 + id)")
    parser.add_argument("--safe-min-w", type=_number(0, True, "W"), default=0.0, metavar="W",
                        help="power used when no valid limit applies, W (default 0: silent)")
    parser.add_argument("--max-w", type=_number(0, False, "W"), default=P_MAX_W, metavar="W",
                        help=f"the most this node transmits: higher limits are clamped to it, W (default {P_MAX_W:g}, the paper's P_max)")
    parser.add_argument("--quiet-s", type=_number(0, False, "s"), default=1.0, metavar="S",
                        help="fall back when no limit was accepted for this long, s (default 1)")
    parser.add_argument("--max-age-s", type=_number(0, False, "s"), default=2.0, metavar="S",
                        help="reject limits issued more than this before/after arrival, s (default 2)")
    parser.add_argument("--log", metavar="PATH", help="also write every event to PATH as JSON lines")
    parser.add_argument("--duration", type=_number(0, True, "s"), default=0.0, metavar="S",
                        help="stop after S seconds (0: run until interrupted)")
    parser.add_argument("--status-every", type=_number(0, False, "s"), default=5.0, metavar="S",
                        help="status line period, s (default 5)")


def node_key(args, env=os.environ) -> bytes:
    """The signing key from --key FILE, --passphrase P or $COVERT_PASSPHRASE; CliError if none.
    A key file that others can read is used, with a warning on stderr."""
    if args.key:
        key = load_key_file(args.key)
        warning = key_file_warning(args.key)
        if warning:
            print(f"covert node: WARNING: {warning}", file=sys.stderr, flush=True)
        return key
    passphrase = args.passphrase if args.passphrase is not None else env.get(PASSPHRASE_ENV)
    if not passphrase:
        raise CliError(f"a signing key is needed: --key FILE, --passphrase P or {PASSPHRASE_ENV} in the environment")
    return key_from_passphrase(passphrase)


class NodeLog:
    """Event lines to stdout and (optionally) JSON lines to a file; see the module doc."""

    def __init__(self, node_id: int, path: str | None, out=None, err=None):
        self.node_id = node_id
        self.out = sys.stdout if out is None else out  # looked up now: a redirected stdout is honoured
        self.err = sys.stderr if err is None else err
        self.file: TextIO | None = None
        self.path = path
        self.failed: str | None = None
        self._second = 0
        self._printed = 0
        if path:
            try:
                self.file = open(path, "a", buffering=1, encoding="utf-8")
            except OSError as e:
                raise CliError(f"cannot open node log {path!r} for writing: {e.strerror or e}") from None

    def line(self, text: str) -> None:
        print(f"node {self.node_id}: {text}", file=self.out, flush=True)

    def event(self, ev: NodeEvent) -> None:
        d = ev.to_json()
        if ev.event != "accept":
            if ev.event != "reject" or self._allow(ev.t_ns):
                self.line(f"{ev.event} " + " ".join(f"{k}={v}" for k, v in d.items() if k not in ("t_ns", "event")))
            elif ev.event == "reject":
                return  # counted by the node; the status line shows it
        self.write(d)

    def _allow(self, t_ns: int) -> bool:
        s = t_ns // 1_000_000_000
        if s != self._second:
            self._second, self._printed = s, 0
        self._printed += 1
        return self._printed <= REJECT_LINES_PER_S

    def write(self, d: dict) -> None:
        if self.file is None:
            return
        try:
            self.file.write(json.dumps(d) + "\n")
        except OSError as e:
            self.failed = f"{e.strerror or e}"
            print(f"node {self.node_id}: WARNING: node log {self.path!r} failed ({self.failed}); "
                  "logging to stdout only from now on", file=self.err, flush=True)
            try:
                self.file.close()
            except OSError:
                pass  # the same failure again on close; already reported above
            self.file = None

    def close(self) -> None:
        if self.file is not None:
            try:
                self.file.close()
            except OSError as e:
                print(f"node {self.node_id}: WARNING: closing node log failed: {e}", file=self.err)
            self.file = None


def _stats_line(node: GroundNode, t_ns: int) -> dict:
    st = node.state(t_ns)
    nonzero = {k: v for k, v in node.stats.items() if v}
    return {"t_ns": t_ns, "event": "status", "mode": st.mode, "reason": st.reason,
            "power_w": st.power_w, "plans_held": node.plans_held, "stats": nonzero}


def run(args) -> int:
    check_connection_string(args.listen)  # a bad string is one line before anything opens
    key = node_key(args)
    cfg = NodeConfig(node_id=args.id, key=key, sysid=args.sysid, safe_min_w=args.safe_min_w,
                     max_w=args.max_w, quiet_s=args.quiet_s, max_age_s=args.max_age_s)
    node = GroundNode(cfg)
    log = NodeLog(args.id, args.log)
    try:
        rx = MavlinkReceiver(args.listen)
    except (OSError, ValueError) as e:
        log.close()
        raise CliError(f"cannot listen on {args.listen!r}: {getattr(e, 'strerror', None) or e}") from None
    stop: list = []
    previous = signal.signal(signal.SIGTERM, lambda *_: stop.append(1))  # SIGTERM: stop cleanly
    t_end = time.monotonic() + args.duration if args.duration > 0 else float("inf")
    next_status = time.monotonic() + args.status_every
    try:
        log.line(f"listening on {args.listen} as sysid {cfg.sysid}; safe minimum {cfg.safe_min_w} W, "
                 f"at most {cfg.max_w} W, falls back {cfg.quiet_s} s after the last accepted limit")
        for ev in node.poll(time.time_ns()):
            log.event(ev)
        while not stop and time.monotonic() < t_end:
            for dg in rx.recv(timeout_s=0.02):
                for ev in node.feed(dg.data, dg.t_ns):
                    log.event(ev)
            for ev in node.poll(time.time_ns()):
                log.event(ev)
            if time.monotonic() >= next_status:
                next_status += args.status_every
                d = _stats_line(node, time.time_ns())
                log.line(f"status mode={d['mode']} reason={d['reason']} power_w={d['power_w']:.4g} "
                         f"plans_held={d['plans_held']} {json.dumps(d['stats'])}")
                log.write(d)
    except KeyboardInterrupt:
        pass
    finally:
        signal.signal(signal.SIGTERM, previous)
        rx.close()
        d = _stats_line(node, time.time_ns())
        d["event"] = "summary"
        log.line("summary " + json.dumps(d["stats"]))
        log.write(d)
        log.close()
    return 0
