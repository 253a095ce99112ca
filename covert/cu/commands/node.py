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

import json
import signal
import sys
import time

from covert.cu.cli import CliError
from covert.cu.node import GroundNode, NodeConfig, NodeEvent
from link.connection import MavlinkReceiver
from link.signing import key_from_passphrase, load_key_file

NAME = "node"
HELP = "a reference ground node: receives, verifies and applies its power limits"
REJECT_LINES_PER_S = 5


def add_arguments(parser) -> None:
    parser.add_argument("--listen", required=True, metavar="CONN",
                        help="connection string to receive on, e.g. udpin:0.0.0.0:14601")
    parser.add_argument("--id", type=int, required=True, metavar="N", help="this node's id")
    k = parser.add_mutually_exclusive_group(required=True)
    k.add_argument("--key", metavar="FILE", help="signing key file (32 raw bytes or 64 hex digits)")
    k.add_argument("--passphrase", metavar="P", help="signing passphrase (key = sha256(P), as MAVProxy)")
    parser.add_argument("--sysid", type=int, default=None, help="this node's MAVLink sysid (default 100 + id)")
    parser.add_argument("--safe-min-w", type=float, default=0.0, metavar="W",
                        help="power used when no valid limit applies, W (default 0: silent)")
    parser.add_argument("--quiet-s", type=float, default=1.0, metavar="S",
                        help="fall back when no limit was accepted for this long, s (default 1)")
    parser.add_argument("--max-age-s", type=float, default=2.0, metavar="S",
                        help="reject limits issued more than this before/after arrival, s (default 2)")
    parser.add_argument("--log", metavar="PATH", help="also write every event to PATH as JSON lines")
    parser.add_argument("--duration", type=float, default=0.0, metavar="S", help="stop after S seconds (0: run until interrupted)")
    parser.add_argument("--status-every", type=float, default=5.0, metavar="S", help="status line period, s")


class NodeLog:
    """Event lines to stdout and (optionally) JSON lines to a file; see the module doc."""

    def __init__(self, node_id: int, path: str | None, out=sys.stdout, err=sys.stderr):
        self.node_id = node_id
        self.out, self.err = out, err
        self.file = None
        self.path = path
        self.failed = None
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
            "power_w": st.power_w, "stats": nonzero}


def run(args) -> int:
    if args.key:
        key = load_key_file(args.key)
    else:
        key = key_from_passphrase(args.passphrase)
    cfg = NodeConfig(node_id=args.id, key=key, sysid=args.sysid, safe_min_w=args.safe_min_w,
                     quiet_s=args.quiet_s, max_age_s=args.max_age_s)
    node = GroundNode(cfg)
    log = NodeLog(args.id, args.log)
    try:
        rx = MavlinkReceiver(args.listen)
    except OSError as e:
        log.close()
        raise CliError(f"cannot listen on {args.listen!r}: {e.strerror or e}") from None
    stop: list = []
    previous = signal.signal(signal.SIGTERM, lambda *_: stop.append(1))  # SIGTERM: stop cleanly
    t_end = time.monotonic() + args.duration if args.duration > 0 else float("inf")
    next_status = time.monotonic() + args.status_every
    try:
        log.line(f"listening on {args.listen} as sysid {cfg.sysid}; safe minimum {cfg.safe_min_w} W, "
                 f"falls back {cfg.quiet_s} s after the last accepted limit")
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
                log.line(f"status mode={d['mode']} power_w={d['power_w']:.4g} {json.dumps(d['stats'])}")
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
